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
