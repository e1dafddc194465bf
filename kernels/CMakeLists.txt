# The network's inference: Eigen CPU reference and (optionally) the CUDA kernels, op by op.
file(GLOB KERNEL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(riskstar_kernels STATIC ${KERNEL_SOURCES})
target_include_directories(riskstar_kernels PUBLIC ${PROJECT_SOURCE_DIR})
target_compile_options(riskstar_kernels PRIVATE ${RISKSTAR_WARNINGS})
target_link_libraries(riskstar_kernels PUBLIC riskstar_engine Eigen3::Eigen nlohmann_json::nlohmann_json Threads::Threads)

if(RISKSTAR_CUDA)
  file(GLOB CUDA_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cuda/*.cu ${CMAKE_CURRENT_SOURCE_DIR}/cuda/*.cpp)
  if(CUDA_SOURCES)
    add_library(riskstar_cuda STATIC ${CUDA_SOURCES})
    target_include_directories(riskstar_cuda PUBLIC ${PROJECT_SOURCE_DIR})
    # cuBLASLt is opened at run time (cuda/cublas_lt.h), not linked: only its headers are needed here.
    target_link_libraries(riskstar_cuda PUBLIC riskstar_kernels CUDA::cudart ${CMAKE_DL_LIBS})
    set_target_properties(riskstar_cuda PROPERTIES CUDA_SEPARABLE_COMPILATION OFF POSITION_INDEPENDENT_CODE ON)
    target_compile_definitions(riskstar_kernels PUBLIC RISKSTAR_HAVE_CUDA=1)
  endif()
endif()
