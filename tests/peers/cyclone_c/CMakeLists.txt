# The Cyclone DDS C peer of tests/interop.rs: idlc-generated C types from tests/peers/idl/ and
# peer.c, against Debian's cyclonedds-dev. Built by .ci/run into target/peers/.
cmake_minimum_required(VERSION 3.16)
project(sight_peer_cyclone C)
find_package(CycloneDDS REQUIRED)
set(IDL_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../idl)
set(PKGS builtin_interfaces std_msgs geometry_msgs geometry_msgs_stamped sensor_msgs visualization_msgs diagnostic_msgs sight_msgs)
set(GEN)
foreach(p ${PKGS})
  add_custom_command(
    OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/${p}.c ${CMAKE_CURRENT_BINARY_DIR}/${p}.h
    COMMAND idlc -x final -I ${IDL_DIR} ${IDL_DIR}/${p}.idl
    DEPENDS ${IDL_DIR}/${p}.idl
    WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
  list(APPEND GEN ${CMAKE_CURRENT_BINARY_DIR}/${p}.c)
endforeach()
add_executable(sight_peer_cyclone peer.c ${GEN})
target_include_directories(sight_peer_cyclone PRIVATE ${CMAKE_CURRENT_BINARY_DIR})
target_compile_options(sight_peer_cyclone PRIVATE -Wall -Wextra -O2)
target_link_libraries(sight_peer_cyclone CycloneDDS::ddsc m)

# The parameter services, /rosout and /diagnostics as rmw_cyclonedds clients see them
# (tests/ros_params.rs): rcl_interfaces from tests/peers/idl/, the services' requests and
# replies in rmw_cyclonedds's layout (a request header first) from this directory.
set(PARAMS_GEN)
foreach(p rcl_interfaces)
  if(NOT ";${PKGS};" MATCHES ";${p};")
    add_custom_command(
      OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/${p}.c ${CMAKE_CURRENT_BINARY_DIR}/${p}.h
      COMMAND idlc -x final -I ${IDL_DIR} ${IDL_DIR}/${p}.idl
      DEPENDS ${IDL_DIR}/${p}.idl
      WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
  endif()
  list(APPEND PARAMS_GEN ${CMAKE_CURRENT_BINARY_DIR}/${p}.c)
endforeach()
add_custom_command(
  OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/rcl_interfaces_srv.c ${CMAKE_CURRENT_BINARY_DIR}/rcl_interfaces_srv.h
  COMMAND idlc -x final -I ${IDL_DIR} ${CMAKE_CURRENT_SOURCE_DIR}/rcl_interfaces_srv.idl
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/rcl_interfaces_srv.idl ${IDL_DIR}/rcl_interfaces.idl
  WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
add_executable(sight_peer_cyclone_params params.c ${PARAMS_GEN} ${CMAKE_CURRENT_BINARY_DIR}/rcl_interfaces_srv.c
  ${CMAKE_CURRENT_BINARY_DIR}/builtin_interfaces.c ${CMAKE_CURRENT_BINARY_DIR}/std_msgs.c
  ${CMAKE_CURRENT_BINARY_DIR}/diagnostic_msgs.c)
target_include_directories(sight_peer_cyclone_params PRIVATE ${CMAKE_CURRENT_BINARY_DIR})
target_compile_options(sight_peer_cyclone_params PRIVATE -Wall -Wextra -O2)
target_link_libraries(sight_peer_cyclone_params CycloneDDS::ddsc)
