# The `riskstar` command: main.cpp plus one cmd_*.cpp per subcommand (each registers itself).
file(GLOB COMMAND_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_executable(riskstar ${COMMAND_SOURCES})
target_compile_options(riskstar PRIVATE ${RISKSTAR_WARNINGS})
target_compile_definitions(riskstar PRIVATE RISKSTAR_VERSION="${PROJECT_VERSION}")
target_link_libraries(riskstar PRIVATE riskstar_engine riskstar_kernels CLI11::CLI11)
if(TARGET riskstar_cuda)
  target_link_libraries(riskstar PRIVATE riskstar_cuda)
endif()
