# A project of its own that uses the installed SDK: its program is the C++ example of
# docs/CLIENTS.md, taken from the document, so the example compiles as written.
cmake_minimum_required(VERSION 3.16)
project(pepnet_client_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(pepnet_client 0.1 REQUIRED)

file(READ "${DOC}" doc)
string(REGEX MATCH "```cpp\n([^`]*)```" _ "${doc}")
if(NOT CMAKE_MATCH_1)
  message(FATAL_ERROR "${DOC}: no ```cpp example")
endif()
file(WRITE "${CMAKE_CURRENT_BINARY_DIR}/docs_example.cpp" "${CMAKE_MATCH_1}")
add_executable(docs_example "${CMAKE_CURRENT_BINARY_DIR}/docs_example.cpp")
target_link_libraries(docs_example PRIVATE pepnet_client::client)
