// Errors of the run store.
//
// Every failure of the store throws DbError: its message names the database file and says what
// to do; kind() classifies it for callers that react differently (e.g. a refused file versus a
// duplicate position); sqlite_code() carries the SQLite (extended) result code when SQLite
// reported the failure, 0 otherwise. A message is always one printable line: whatever a damaged
// or hostile file puts into it (control characters, bytes that are not UTF-8) is escaped.
// <sqlite3.h> stays out of this header.
#pragma once

#include <stdexcept>
#include <string>
#include <string_view>

namespace compass::db {

enum class DbErrorKind {
  sqlite,               ///< SQLite reported an error (I/O, full disk, busy, ...): see sqlite_code()
  not_a_database,       ///< the file is not an SQLite database at all (text, garbage, truncated)
  foreign_database,     ///< an SQLite database, but not a compass-rig run store (application_id)
  schema_too_new,       ///< a run store written by a newer compass-rig (user_version too high)
  damaged,              ///< a run store that fails its integrity/quick check or has missing tables
  read_only,            ///< a write was attempted on a store opened read-only
  not_found,            ///< a run, unit, station, calibration the call refers to does not exist
  duplicate_position,   ///< (run, phase, index) already recorded: a position is never stored twice
  duplicate_record,     ///< a run's own (source run) calibration or certificate exists already
  invalid_state,        ///< e.g. recording into a run that is no longer running
  invalid_argument,     ///< a record that cannot be stored (NaN in a field that must be finite, ...)
};

/// Short stable name of a kind, e.g. "foreign_database".
const char* to_string(DbErrorKind kind) noexcept;

/// `text` as one printable line: valid UTF-8 is kept; tab, CR and LF become \t, \r, \n; other
/// control characters, DEL and bytes that are not valid UTF-8 become \xHH.
std::string printable_one_line(std::string_view text);

class DbError : public std::runtime_error {
 public:
  /// `message` is stored as printable_one_line(message).
  DbError(DbErrorKind kind, const std::string& message, int sqlite_code = 0);

  DbErrorKind kind() const noexcept { return kind_; }
  /// SQLite extended result code (e.g. 2067 SQLITE_CONSTRAINT_UNIQUE), 0 when not from SQLite.
  int sqlite_code() const noexcept { return sqlite_code_; }

 private:
  DbErrorKind kind_;
  int sqlite_code_;
};

}  // namespace compass::db
