# ctest: the windowing against the shared vectors, the input checks, the reader (no server needed),
# and find_package(pepnet_client) from an install prefix. The tests against real servers are run
# by pytest (tests/test_client_cpp.py), which starts the servers and runs pepnet_client_e2e and
# pepnet_resume_driver.
find_package(GTest REQUIRED)
include(GoogleTest)
find_package(nlohmann_json 3 REQUIRED)

set(REPO "${CMAKE_CURRENT_SOURCE_DIR}/../../..")
add_executable(pepnet_client_test vectors_test.cpp filter_test.cpp)
target_link_libraries(pepnet_client_test PRIVATE pepnet_client GTest::gtest_main nlohmann_json::nlohmann_json)
target_compile_definitions(pepnet_client_test PRIVATE
  PEPNET_VECTORS="${REPO}/clients/vectors" PEPNET_FIXTURES="${REPO}/tests/fixtures/ijrr")
gtest_discover_tests(pepnet_client_test DISCOVERY_MODE PRE_TEST)

add_executable(pepnet_client_e2e e2e_test.cpp)
target_link_libraries(pepnet_client_e2e PRIVATE pepnet_client GTest::gtest_main nlohmann_json::nlohmann_json)

add_executable(pepnet_resume_driver resume_driver.cpp)
target_link_libraries(pepnet_resume_driver PRIVATE pepnet_client nlohmann_json::nlohmann_json)

# Install into a prefix inside the build tree, then configure and build a project of its own
# against it: the ten-line example of docs/CLIENTS.md (tests/test_client_cpp.py runs the result).
set(PREFIX "${CMAKE_BINARY_DIR}/install-test")
add_test(NAME find_package_consumer
  COMMAND "${CMAKE_COMMAND}"
    -DBUILD_DIR=${CMAKE_BINARY_DIR} -DPREFIX=${PREFIX} -DCONSUMER=${CMAKE_CURRENT_SOURCE_DIR}/consumer
    -DCONSUMER_BUILD=${CMAKE_BINARY_DIR}/consumer -DDOC=${REPO}/docs/CLIENTS.md -DGENERATOR=${CMAKE_GENERATOR}
    -P "${CMAKE_CURRENT_SOURCE_DIR}/consumer/install_and_build.cmake")
