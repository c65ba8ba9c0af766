# drivers: one interface per device kind (turntable, encoder, compass unit), each with its real
# backend (Modbus via libmodbus, serial via libserialport / termios / TCP) and, under sim/,
# a simulated device that is a real protocol peer.
add_library(compass_drivers
  src/error.cpp
  # --- modbus, turntable, encoder (keep this block together) ---
  # --- end modbus block ---
  # --- compass unit, serial links (keep this block together) ---
  # --- end compass block ---
  # --- simulators (sim/) ---
  # --- end simulators ---
)
add_library(compass::drivers ALIAS compass_drivers)
target_include_directories(compass_drivers PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(compass_drivers
  PUBLIC compass::calib Boost::headers Threads::Threads
  PRIVATE PkgConfig::libmodbus PkgConfig::libserialport compass_warnings)
