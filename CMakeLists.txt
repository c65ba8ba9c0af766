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
# The libFuzzer targets of tests/fuzz, in a build of their own (clang; scripts/fuzz.sh): only
# the fuzz targets (with the fuzzer's instrumentation, ASan and UBSan) and calib (plain, -O0,
# for the few names and presets the parsers use) are built.
option(COMPASS_FUZZ "Build the libFuzzer targets only (needs clang; a build directory of its own)" OFF)

if(COMPASS_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "COMPASS_FUZZ needs clang (libFuzzer): configure a build directory of its own with "
                        "-DCMAKE_CXX_COMPILER=clang++, as scripts/fuzz.sh does")
  endif()
  set(COMPASS_BUILD_TESTS OFF)
  set(COMPASS_BUILD_BENCHMARKS OFF)
  # Boost 1.74's Asio finds coroutines in clang only through <experimental/coroutine>, which
  # libstdc++ does not have; the standard ones are there (the driver headers declare awaitables).
  add_compile_definitions(BOOST_ASIO_HAS_CO_AWAIT=1 BOOST_ASIO_HAS_STD_COROUTINE=1)
endif()

if(COMPASS_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  add_link_options(-fsanitize=address,undefined)
endif()

# Warnings as errors on the project's own code only; third-party headers come in as SYSTEM.
# (The fuzz build is clang's, whose warnings differ: there they are warnings.)
add_library(compass_warnings INTERFACE)
if(COMPASS_FUZZ)
  target_compile_options(compass_warnings INTERFACE -Wall -Wextra)
else()
  target_compile_options(compass_warnings INTERFACE -Wall -Wextra -Wpedantic -Werror)
endif()
if(COMPASS_SANITIZE)
  # g++ 12 under ASan flags Boost.Asio's awaitable frame allocator as -Wmismatched-new-delete:
  # a false positive (the frame's operator new/delete pair is Asio's own).
  target_compile_options(compass_warnings INTERFACE -Wno-mismatched-new-delete)
endif()

# Start-up time: a process that starts in a few milliseconds (docs/cli-packaging.md, "Start-up").
# The dynamic loader spent most of `compass-rig --version` binding 11 shared libraries; with
# this on, the libraries Debian ships as archives are linked in (SQLite, OpenSSL's libcrypto,
# libserialport; libstdc++ and libgcc for the executable), toml++ and fmt are compiled in
# header-only, and only libmodbus, libm and libc stay shared. OFF gives the plain dynamic link
# (scripts/bench-startup.sh builds it to compare).
option(COMPASS_STATIC_DEPS "Link the Debian libraries that ship as archives statically (fast start-up)" ON)

# System packages (Debian 12). scripts/setup.sh installs them.
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(Boost 1.74 REQUIRED)
find_package(Threads REQUIRED)
if(COMPASS_STATIC_DEPS)
  # toml++'s package config keeps a target defined beforehand: the header-only build.
  find_path(COMPASS_TOMLPP_INCLUDE_DIR toml++/toml.h REQUIRED)
  add_library(tomlplusplus::tomlplusplus INTERFACE IMPORTED)
  set_target_properties(tomlplusplus::tomlplusplus PROPERTIES
    INTERFACE_INCLUDE_DIRECTORIES "${COMPASS_TOMLPP_INCLUDE_DIR}"
    INTERFACE_COMPILE_DEFINITIONS "TOML_HEADER_ONLY=1")
endif()
find_package(SQLite3 REQUIRED)
find_package(OpenSSL REQUIRED)
find_package(tomlplusplus REQUIRED)
find_package(CLI11 REQUIRED)
find_package(nlohmann_json 3.10 REQUIRED)
if(COMPASS_STATIC_DEPS)
  # fmt's header-only mode under the name the project links (no libfmt.so).
  find_path(COMPASS_FMT_INCLUDE_DIR fmt/format-inl.h REQUIRED)
  add_library(fmt::fmt INTERFACE IMPORTED)
  set_target_properties(fmt::fmt PROPERTIES
    INTERFACE_INCLUDE_DIRECTORIES "${COMPASS_FMT_INCLUDE_DIR}"
    INTERFACE_COMPILE_DEFINITIONS "FMT_HEADER_ONLY=1")
else()
  find_package(fmt REQUIRED)
endif()
find_package(PkgConfig REQUIRED)
pkg_check_modules(libmodbus REQUIRED IMPORTED_TARGET libmodbus)
pkg_check_modules(libserialport REQUIRED IMPORTED_TARGET libserialport)
if(COMPASS_STATIC_DEPS)
  # The archives in place of the shared objects the finders chose, with their own dependencies.
  find_library(COMPASS_SQLITE3_ARCHIVE NAMES libsqlite3.a REQUIRED)
  find_library(COMPASS_CRYPTO_ARCHIVE NAMES libcrypto.a REQUIRED)
  find_library(COMPASS_SERIALPORT_ARCHIVE NAMES libserialport.a HINTS ${libserialport_LIBRARY_DIRS} REQUIRED)
  set_target_properties(SQLite::SQLite3 PROPERTIES IMPORTED_LOCATION "${COMPASS_SQLITE3_ARCHIVE}")
  set_property(TARGET SQLite::SQLite3 APPEND PROPERTY INTERFACE_LINK_LIBRARIES m ${CMAKE_DL_LIBS} Threads::Threads)
  set_target_properties(OpenSSL::Crypto PROPERTIES IMPORTED_LOCATION "${COMPASS_CRYPTO_ARCHIVE}")
  set_property(TARGET OpenSSL::Crypto APPEND PROPERTY INTERFACE_LINK_LIBRARIES ${CMAKE_DL_LIBS} Threads::Threads)
  set_target_properties(PkgConfig::libserialport PROPERTIES INTERFACE_LINK_LIBRARIES "${COMPASS_SERIALPORT_ARCHIVE}")
  # Only what an executable really uses becomes a DT_NEEDED entry.
  add_link_options(LINKER:-O1,--as-needed,--hash-style=gnu)
  # The position-independent executable's ~23,000 relative relocations as a compact bitmap
  # (DT_RELR, glibc >= 2.36): a 560 KB table the loader no longer reads.
  include(CheckLinkerFlag)
  check_linker_flag(CXX "LINKER:-z,pack-relative-relocs" COMPASS_HAVE_RELR)
  if(COMPASS_HAVE_RELR)
    add_link_options(LINKER:-z,pack-relative-relocs)
  endif()
endif()

# Dependencies point one way: rig -> {drivers, db, calib}; drivers (simulators) -> calib.
add_subdirectory(calib)
if(COMPASS_FUZZ)
  add_subdirectory(tests/fuzz)
  return()
endif()
add_subdirectory(drivers)
add_subdirectory(db)
add_subdirectory(rig)

if(COMPASS_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  add_subdirectory(tests)
endif()
