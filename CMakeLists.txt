cmake_minimum_required(VERSION 3.25)
project(compass-rig VERSION 0.1.0 LANGUAGES CXX
        DESCRIPTION "Controller for turntable rigs that calibrate and certify magnetic compass units")

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()

option(COMPASS_BUILD_TESTS "Build the GoogleTest suites" ON)
option(COMPASS_BUILD_BENCHMARKS "Build the benchmark programs" ON)
option(COMPASS_SANITIZE "Build everything with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)

if(COMPASS_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

# Warnings as errors on the project's own code only; third-party headers come in as SYSTEM.
add_library(compass_warnings INTERFACE)
target_compile_options(compass_warnings INTERFACE -Wall -Wextra -Wpedantic -Werror)
if(COMPASS_SANITIZE)
  # g++ 12 under ASan flags Boost.Asio's awaitable frame allocator as -Wmismatched-new-delete:
  # a false positive (the frame's operator new/delete pair is Asio's own).
  target_compile_options(compass_warnings INTERFACE -Wno-mismatched-new-delete)
endif()

# System packages (Debian 12). scripts/setup.sh installs them.
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(Boost 1.74 REQUIRED)
find_package(Threads REQUIRED)
find_package(SQLite3 REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(tomlplusplus REQUIRED)
find_package(CLI11 REQUIRED)
find_package(nlohmann_json 3.10 REQUIRED)
find_package(fmt REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(libmodbus REQUIRED IMPORTED_TARGET libmodbus)
pkg_check_modules(libserialport REQUIRED IMPORTED_TARGET libserialport)

# Dependencies point one way: rig -> {drivers, db, calib}; drivers (simulators) -> calib.
add_subdirectory(calib)
add_subdirectory(drivers)
add_subdirectory(db)
add_subdirectory(rig)

if(COMPASS_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  add_subdirectory(tests)
endif()
