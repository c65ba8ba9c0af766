# Fuzz targets (libFuzzer): the parsers of everything that comes from outside. Each target is
# one LLVMFuzzerTestOneInput in <target>_fuzzer.cpp, with a seed corpus in corpus/<target>/ and,
# where the input has a vocabulary, a dictionary <target>.dict (docs/fuzzing.md).
#
# Two builds use them:
# - the normal build (tests on): fuzz_replay_<target> feeds every file of the seed corpus to the
#   target once (corpus_main.cpp), a ctest test `fuzz_corpus.<target>` (label fuzz-corpus), so
#   every build checks the seeds and the inputs of the bugs found;
# - the fuzz build (-DCOMPASS_FUZZ=ON, clang, its own build directory; scripts/fuzz.sh):
#   fuzz_<target> is a libFuzzer binary with ASan and UBSan, built from the sources of the code
#   under test, which are all the clang build compiles with instrumentation. calib, which the
#   parsers use for method names and schedule presets only, is compiled plain at -O0: Eigen
#   under ASan and coverage takes minutes per file.
set(COMPASS_FUZZ_TARGETS compass_sentence modbus_registers samples_csv station_config)

if(COMPASS_FUZZ)
  target_compile_options(compass_calib PRIVATE -O0 -g0)
  set(root ${PROJECT_SOURCE_DIR})
  set(compass_sentence_SOURCES ${root}/drivers/src/compass/protocol.cpp)
  set(modbus_registers_SOURCES ${root}/drivers/src/modbus/register_codec.cpp ${root}/drivers/src/modbus/register_blocks.cpp)
  set(samples_csv_SOURCES ${root}/rig/src/calibration_io.cpp)
  set(station_config_SOURCES ${root}/rig/src/config/station_config.cpp ${root}/rig/src/config/toml_reader.cpp)
  foreach(target IN LISTS COMPASS_FUZZ_TARGETS)
    add_executable(fuzz_${target} ${target}_fuzzer.cpp ${${target}_SOURCES})
    target_include_directories(fuzz_${target} PRIVATE ${root}/drivers/include ${root}/rig/include ${root}/rig/src)
    target_link_libraries(fuzz_${target} PRIVATE compass::calib Boost::headers nlohmann_json::nlohmann_json fmt::fmt
                                                 tomlplusplus::tomlplusplus compass_warnings)
    target_compile_options(fuzz_${target} PRIVATE -fsanitize=fuzzer,address,undefined -fno-omit-frame-pointer
                                                   -fno-sanitize-recover=undefined)
    # NDEBUG as in the shipped build: toml++ 3.3's debug assertions fire on inputs (such as "[:")
    # that its release build reports as syntax errors, as compass-rig does.
    target_compile_definitions(fuzz_${target} PRIVATE NDEBUG)
    target_link_options(fuzz_${target} PRIVATE -fsanitize=fuzzer,address,undefined)
  endforeach()
  list(TRANSFORM COMPASS_FUZZ_TARGETS PREPEND fuzz_ OUTPUT_VARIABLE binaries)
  add_custom_target(fuzzers DEPENDS ${binaries})
  return()
endif()

set(compass_sentence_LIBS compass::drivers)
set(modbus_registers_LIBS compass::drivers)
set(samples_csv_LIBS compass::station)
set(station_config_LIBS compass::station)
foreach(target IN LISTS COMPASS_FUZZ_TARGETS)
  add_executable(fuzz_replay_${target} ${target}_fuzzer.cpp corpus_main.cpp)
  target_include_directories(fuzz_replay_${target} PRIVATE ${PROJECT_SOURCE_DIR}/rig/src)
  target_link_libraries(fuzz_replay_${target} PRIVATE ${${target}_LIBS} compass_warnings)
  add_test(NAME fuzz_corpus.${target} COMMAND fuzz_replay_${target} ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${target})
  set_tests_properties(fuzz_corpus.${target} PROPERTIES LABELS fuzz-corpus TIMEOUT 120)
endforeach()
