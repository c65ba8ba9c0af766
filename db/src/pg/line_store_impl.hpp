// The state behind a LineStore, private to db/: its connection, and how rows are read out of
// binary results. Shared by line_store.cpp and replicator.cpp.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "compass/db/pg/line_store.hpp"
#include "libpq.hpp"

namespace compass::db::pg {

struct LineStore::Impl {
  detail::Connection conn;
  int schema_version = 0;
};

namespace detail {

/// Reads the columns of one row of a binary-format result in order.
class RowReader {
 public:
  RowReader(const Result& r, int row) : r_(r), row_(row) {}
  bool null() const { return r_.is_null(row_, col_); }
  void skip() { ++col_; }
  std::int64_t i64() { return r_.binary_int64(row_, col_++); }
  std::int32_t i32() { return r_.binary_int32(row_, col_++); }
  double f64() { return r_.binary_real(row_, col_++); }
  std::string text() { return r_.text(row_, col_++); }
  std::optional<std::int64_t> opt_i64() { return null() ? (++col_, std::optional<std::int64_t>()) : i64(); }
  std::optional<double> opt_f64() { return null() ? (++col_, std::optional<double>()) : f64(); }
  std::optional<std::string> opt_text() { return null() ? (++col_, std::optional<std::string>()) : text(); }

 private:
  const Result& r_;
  int row_;
  int col_ = 0;
};

/// The 24 coefficient columns as the line store names them (the station store's, lower case).
const std::vector<std::string>& pg_coefficient_columns();
/// "mag_m00, mag_m01, ..." with an optional table prefix ("k.").
std::string coefficient_list(const std::string& prefix = {});

}  // namespace detail
}  // namespace compass::db::pg
