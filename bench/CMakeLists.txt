# Google Benchmark suites: one executable per bench/*.cpp.
find_package(benchmark REQUIRED)
find_package(Boost 1.74 REQUIRED)
file(GLOB BENCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench_*.cpp)
foreach(source ${BENCH_SOURCES})
  get_filename_component(name ${source} NAME_WE)
  add_executable(${name} ${source})
  target_compile_options(${name} PRIVATE ${RISKSTAR_WARNINGS} -Wno-conversion)
  target_link_libraries(${name} PRIVATE riskstar_engine riskstar_kernels benchmark::benchmark Boost::headers)
  if(TARGET riskstar_cuda)
    target_link_libraries(${name} PRIVATE riskstar_cuda)
  endif()
  target_compile_definitions(${name} PRIVATE RISKSTAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
endforeach()

# Studies: plain programs that print a table (no timing).
add_executable(study_table_errors study_table_errors.cpp)
target_compile_options(study_table_errors PRIVATE ${RISKSTAR_WARNINGS})
target_link_libraries(study_table_errors PRIVATE riskstar_engine)

# The fused kernel's phase profile (a GPU tool, not a Google Benchmark suite).
if(TARGET riskstar_cuda)
  add_executable(profile_fused_phases profile_fused_phases.cpp)
  target_compile_options(profile_fused_phases PRIVATE ${RISKSTAR_WARNINGS})
  target_link_libraries(profile_fused_phases PRIVATE riskstar_kernels riskstar_cuda CLI11::CLI11
                        nlohmann_json::nlohmann_json)
  target_compile_definitions(profile_fused_phases
                             PRIVATE RISKSTAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
endif()

# The row-block matmul against cuBLASLt op by op, at every tile width (a GPU tool).
if(TARGET riskstar_cuda)
  add_executable(profile_row_block_matmul profile_row_block_matmul.cpp)
  target_compile_options(profile_row_block_matmul PRIVATE ${RISKSTAR_WARNINGS})
  target_link_libraries(profile_row_block_matmul PRIVATE riskstar_kernels riskstar_cuda CLI11::CLI11
                        nlohmann_json::nlohmann_json)
endif()

# What the GPU moves into a multiprocessor and what its barriers cost (a GPU tool, sm_90 only).
if(TARGET riskstar_cuda)
  add_executable(probe_data_movement probe_data_movement.cu)
  set_target_properties(probe_data_movement PROPERTIES CUDA_ARCHITECTURES 90a)
  target_link_libraries(probe_data_movement PRIVATE riskstar_cuda CLI11::CLI11
                        nlohmann_json::nlohmann_json)
endif()
