# calib: the calibration mathematics. Pure Eigen, no I/O, no devices.
add_library(compass_calib
  src/attitude.cpp
  src/accel.cpp
  src/calibration.cpp
  src/certify.cpp
  src/ellipsoid.cpp
  src/heading.cpp
  src/heading_bound.cpp
  src/schedule.cpp
  src/sensor_model.cpp
  src/cia.cpp
  src/cia_joint.cpp
  src/reference_fit.cpp
)
add_library(compass::calib ALIAS compass_calib)
target_include_directories(compass_calib PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(compass_calib PUBLIC Eigen3::Eigen PRIVATE compass_warnings)

if(COMPASS_BUILD_BENCHMARKS)
  add_subdirectory(bench)
endif()
