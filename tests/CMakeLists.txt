# One GoogleTest executable per component; ctest runs them all (tests are discovered).
include(GoogleTest)

function(compass_add_test name)
  cmake_parse_arguments(T "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${T_SOURCES})
  target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gtest_main compass_warnings)
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 300)
endfunction()

compass_add_test(test_calib
  SOURCES
    calib/attitude_test.cpp
  LIBS compass::calib)
