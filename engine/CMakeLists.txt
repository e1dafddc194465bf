# The planning library: maps, ASD A*, heuristics, datasets, evaluation, wind simulator.
file(GLOB ENGINE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(riskstar_engine STATIC ${ENGINE_SOURCES})
target_include_directories(riskstar_engine PUBLIC ${PROJECT_SOURCE_DIR})
target_compile_options(riskstar_engine PRIVATE ${RISKSTAR_WARNINGS})
target_link_libraries(riskstar_engine PUBLIC Threads::Threads nlohmann_json::nlohmann_json)
