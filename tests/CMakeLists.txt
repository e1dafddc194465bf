# GoogleTest suite: one binary from every tests/*.cpp; golden data under tests/data/.
find_package(GTest REQUIRED)
find_package(Boost 1.74 REQUIRED)   # headers only: r_c_shortest_paths is a test oracle
file(GLOB TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_executable(riskstar_tests ${TEST_SOURCES})
target_compile_options(riskstar_tests PRIVATE ${RISKSTAR_WARNINGS} -Wno-conversion -Wno-shadow)
target_link_libraries(riskstar_tests PRIVATE riskstar_engine riskstar_kernels GTest::gtest GTest::gtest_main Boost::headers)
if(TARGET riskstar_cuda)
  target_link_libraries(riskstar_tests PRIVATE riskstar_cuda)
endif()
target_compile_definitions(riskstar_tests PRIVATE
  RISKSTAR_BINARY="$<TARGET_FILE:riskstar>"
  RISKSTAR_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
  RISKSTAR_TEST_DATA="${CMAKE_CURRENT_SOURCE_DIR}/data")
add_dependencies(riskstar_tests riskstar)
include(GoogleTest)
gtest_discover_tests(riskstar_tests DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 1800)

# Python tests (training, export, C++ round trip) run when a Python with torch is configured.
set(RISKSTAR_PYTHON "" CACHE FILEPATH "Python interpreter with torch for the training tests")
file(GLOB PY_TEST_SCRIPTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/python/test_*.py)
if(RISKSTAR_PYTHON AND PY_TEST_SCRIPTS)
  foreach(script ${PY_TEST_SCRIPTS})
    get_filename_component(name ${script} NAME_WE)
    add_test(NAME python.${name}
      COMMAND ${RISKSTAR_PYTHON} -m pytest -q -x ${script}
      WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
    set_tests_properties(python.${name} PROPERTIES TIMEOUT 1800
      ENVIRONMENT "RISKSTAR_BINARY=$<TARGET_FILE:riskstar>;PYTHONPATH=${PROJECT_SOURCE_DIR}/tools/train:${PROJECT_SOURCE_DIR}/tests/python")
  endforeach()
endif()
