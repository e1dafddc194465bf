# riskstar: exact risk-constrained path planning (ASD A*) with a learned transformer heuristic.
cmake_minimum_required(VERSION 3.25)
project(riskstar VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

# CUDA is optional: every CPU target builds and passes without nvcc.
include(CheckLanguage)
check_language(CUDA)
if(CMAKE_CUDA_COMPILER)
  set(_cuda_default ON)
else()
  set(_cuda_default OFF)
endif()
option(RISKSTAR_CUDA "Build the CUDA inference kernels" ${_cuda_default})
option(RISKSTAR_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(RISKSTAR_BENCH "Build the Google Benchmark suites" ON)
# Eigen's GEMMs run 4-5x faster with the host's vector units (AVX2/AVX-512) than with the SSE2 baseline
# (docs/inference.md); turn off to build binaries for other machines.
option(RISKSTAR_NATIVE "Optimise host code for this machine (-march=native)" ON)

if(RISKSTAR_CUDA)
  if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
    # 90a: the sm_90 code with its architecture-specific instructions (wgmma, fused_ffn.cu).
    set(CMAKE_CUDA_ARCHITECTURES 80 90a)
  endif()
  enable_language(CUDA)
  # CMake 3.25 knows no C++20 flag for nvcc (CUDA20 then fails at generate time): name it.
  if(NOT CMAKE_CUDA20_STANDARD_COMPILE_OPTION)
    set(CMAKE_CUDA20_STANDARD_COMPILE_OPTION "-std=c++20")
    set(CMAKE_CUDA20_EXTENSION_COMPILE_OPTION "-std=c++20")
  endif()
  set(CMAKE_CUDA_STANDARD 20)
  set(CMAKE_CUDA_STANDARD_REQUIRED ON)
  find_package(CUDAToolkit REQUIRED)
endif()

set(RISKSTAR_WARNINGS -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion)
if(RISKSTAR_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

if(RISKSTAR_NATIVE)
  add_compile_options($<$<COMPILE_LANGUAGE:CXX>:-march=native>)
endif()

find_package(Threads REQUIRED)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(nlohmann_json 3 REQUIRED)
find_package(CLI11 CONFIG REQUIRED)

add_subdirectory(engine)
add_subdirectory(kernels)
add_subdirectory(tools)

include(CTest)
if(BUILD_TESTING)
  add_subdirectory(tests)
endif()
if(RISKSTAR_BENCH)
  add_subdirectory(bench)
endif()
