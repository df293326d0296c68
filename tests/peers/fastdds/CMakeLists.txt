# The Fast DDS C++ peer of tests/interop.rs: fastddsgen-generated types from tests/peers/idl/ and
# peer.cpp, against Debian's libfastrtps-dev (Fast DDS 2.9). Built by .ci/run into target/peers/.
cmake_minimum_required(VERSION 3.16)
project(sight_peer_fastdds CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(fastcdr REQUIRED)
find_package(fastrtps REQUIRED)
set(IDL_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../idl)
set(PKGS builtin_interfaces std_msgs geometry_msgs sensor_msgs visualization_msgs diagnostic_msgs sight_msgs)
set(GEN)
set(IDLS)
foreach(p ${PKGS})
  list(APPEND GEN ${CMAKE_CURRENT_BINARY_DIR}/gen/${p}.cxx ${CMAKE_CURRENT_BINARY_DIR}/gen/${p}PubSubTypes.cxx)
  list(APPEND IDLS ${IDL_DIR}/${p}.idl)
endforeach()
add_custom_command(
  OUTPUT ${GEN}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${CMAKE_CURRENT_BINARY_DIR}/gen
  COMMAND fastddsgen -replace -d ${CMAKE_CURRENT_BINARY_DIR}/gen -I ${IDL_DIR} ${IDLS}
  DEPENDS ${IDLS})
add_executable(sight_peer_fastdds peer.cpp ${GEN})
target_include_directories(sight_peer_fastdds PRIVATE ${CMAKE_CURRENT_BINARY_DIR}/gen)
target_compile_options(sight_peer_fastdds PRIVATE -Wall -O1)
target_link_libraries(sight_peer_fastdds fastrtps fastcdr)

# The parameter services as rmw_fastrtps clients call them (tests/ros_params.rs): rcl_interfaces
# and its services' requests and replies from tests/peers/idl/.
set(PARAMS_IDLS ${IDL_DIR}/builtin_interfaces.idl ${IDL_DIR}/rcl_interfaces.idl ${IDL_DIR}/rcl_interfaces_srv.idl)
set(PARAMS_GEN)
foreach(p builtin_interfaces rcl_interfaces rcl_interfaces_srv)
  list(APPEND PARAMS_GEN ${CMAKE_CURRENT_BINARY_DIR}/params_gen/${p}.cxx ${CMAKE_CURRENT_BINARY_DIR}/params_gen/${p}PubSubTypes.cxx)
endforeach()
add_custom_command(
  OUTPUT ${PARAMS_GEN}
  COMMAND ${CMAKE_COMMAND} -E make_directory ${CMAKE_CURRENT_BINARY_DIR}/params_gen
  COMMAND fastddsgen -replace -d ${CMAKE_CURRENT_BINARY_DIR}/params_gen -I ${IDL_DIR} ${PARAMS_IDLS}
  DEPENDS ${PARAMS_IDLS})
add_executable(sight_peer_fastdds_params params.cpp ${PARAMS_GEN})
target_include_directories(sight_peer_fastdds_params PRIVATE ${CMAKE_CURRENT_BINARY_DIR}/params_gen)
target_compile_options(sight_peer_fastdds_params PRIVATE -Wall -O1)
target_link_libraries(sight_peer_fastdds_params fastrtps fastcdr)
