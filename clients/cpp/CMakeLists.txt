# The C++ SDK of the pepnet pose server (docs/CLIENTS.md, "C++"):
#   pepnet_client::windowing  header-only windowing, sampling, input checks, events.txt reader
#   pepnet_client::client     the gRPC client (Predict, GetModelInfo, resumable StreamPoses)
# The gRPC and protobuf stubs are generated from the repository's proto/ at build time (no copy in git).
cmake_minimum_required(VERSION 3.16)
project(pepnet_client VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release)  # the windowing is only fast optimised
endif()

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
include(CTest)

find_package(Threads REQUIRED)
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)

set(PEPNET_PROTO_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../../proto" CACHE PATH "the folder holding pepnet/v1/pose_service.proto")
set(PROTO "${PEPNET_PROTO_DIR}/pepnet/v1/pose_service.proto")
set(GEN "${CMAKE_CURRENT_BINARY_DIR}/gen")
set(GEN_FILES
  "${GEN}/pepnet/v1/pose_service.pb.h" "${GEN}/pepnet/v1/pose_service.pb.cc"
  "${GEN}/pepnet/v1/pose_service.grpc.pb.h" "${GEN}/pepnet/v1/pose_service.grpc.pb.cc")
add_custom_command(
  OUTPUT ${GEN_FILES}
  COMMAND "${CMAKE_COMMAND}" -E make_directory "${GEN}"
  COMMAND protobuf::protoc --proto_path=${PEPNET_PROTO_DIR} --cpp_out=${GEN} --grpc_out=${GEN}
          --plugin=protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin> ${PROTO}
  DEPENDS "${PROTO}"
  COMMENT "stubs from pepnet/v1/pose_service.proto")

add_library(pepnet_windowing INTERFACE)
target_include_directories(pepnet_windowing INTERFACE
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_compile_features(pepnet_windowing INTERFACE cxx_std_17)
set_target_properties(pepnet_windowing PROPERTIES EXPORT_NAME windowing)

add_library(pepnet_client src/client.cpp src/session.cpp src/wire.cpp ${GEN_FILES})
target_include_directories(pepnet_client PUBLIC
  $<BUILD_INTERFACE:${GEN}> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_link_libraries(pepnet_client PUBLIC pepnet_windowing gRPC::grpc++ protobuf::libprotobuf Threads::Threads)
set_target_properties(pepnet_client PROPERTIES EXPORT_NAME client POSITION_INDEPENDENT_CODE ON)
add_library(pepnet_client::windowing ALIAS pepnet_windowing)
add_library(pepnet_client::client ALIAS pepnet_client)

add_executable(stream_file examples/stream_file.cpp)
target_link_libraries(stream_file PRIVATE pepnet_client)

# For bench/bench_windowing.py (the interface is written at the top of the source); not installed.
add_executable(pepnet_window_bench bench/window_bench.cpp)
target_link_libraries(pepnet_window_bench PRIVATE pepnet_client)

install(DIRECTORY include/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES "${GEN}/pepnet/v1/pose_service.pb.h" "${GEN}/pepnet/v1/pose_service.grpc.pb.h"
        DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/pepnet/v1)
install(TARGETS pepnet_windowing pepnet_client EXPORT pepnet_clientTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
set(CONFIG_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/pepnet_client)
install(EXPORT pepnet_clientTargets NAMESPACE pepnet_client:: DESTINATION ${CONFIG_DIR})
configure_package_config_file(cmake/pepnet_clientConfig.cmake.in pepnet_clientConfig.cmake INSTALL_DESTINATION ${CONFIG_DIR})
write_basic_package_version_file(pepnet_clientConfigVersion.cmake COMPATIBILITY SameMinorVersion)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/pepnet_clientConfig.cmake"
              "${CMAKE_CURRENT_BINARY_DIR}/pepnet_clientConfigVersion.cmake" DESTINATION ${CONFIG_DIR})

if(BUILD_TESTING)
  add_subdirectory(tests)
endif()
