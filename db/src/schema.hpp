// Schema of the run store and its migrations (PRAGMA user_version), private to db/.
#pragma once

#include <string>
#include <vector>

#include "compass/db/run_store.hpp"
#include "sqlite_handle.hpp"

namespace compass::db::detail {

/// Column names of the 24 calibration coefficients, in the order of Calibration's arrays:
/// mag_m00..mag_m22, mag_offset_{x,y,z}_uT, accel_m00..accel_m22, accel_offset_{x,y,z}_mps2.
const std::vector<std::string>& calibration_coefficient_columns();

/// Tables a store of schema `version` must hold (checked on open).
std::vector<std::string> required_tables(int version);

/// A random (version 4) UUID in its 36-character text form: a new store's identity.
std::string new_store_uuid();

/// Brings the schema from `from_version` to `to_version` (kSchemaVersion; an older one only in
/// tests that make stores of an earlier version), each step in the caller's transaction; sets
/// application_id and user_version.
void migrate(const Connection& connection, int from_version, int to_version = kSchemaVersion);

}  // namespace compass::db::detail
