# drivers: one interface per device kind (turntable, encoder, compass unit), each with its real
# backend (Modbus via libmodbus, serial via libserialport / termios / TCP) and, under sim/,
# a simulated device that is a real protocol peer.
add_library(compass_drivers
  src/error.cpp
  # --- modbus, turntable, encoder (keep this block together) ---
  src/modbus/register_codec.cpp
  src/modbus/register_blocks.cpp
  src/modbus/modbus_link.cpp
  src/modbus/modbus_turntable.cpp
  # --- end modbus block ---
  # --- compass unit, serial links (keep this block together) ---
  src/compass/protocol.cpp
  src/compass/serial_link.cpp
  src/compass/serial_compass_unit.cpp
  # --- end compass block ---
  # --- simulators (sim/) ---
  sim/sim_compass.cpp
  sim/sim_world.cpp
  sim/modbus_server.cpp
  sim/sim_rig.cpp
  # --- end simulators ---
)
add_library(compass::drivers ALIAS compass_drivers)
target_include_directories(compass_drivers PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(compass_drivers
  PUBLIC compass::calib Boost::headers Threads::Threads
  PRIVATE PkgConfig::libmodbus PkgConfig::libserialport compass_warnings)
