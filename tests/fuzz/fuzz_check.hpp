// What the fuzz targets share: a check that stops the process (libFuzzer saves the input that
// broke it, the corpus replay fails the test) and the test of every error message: one line of
// printable text.
#pragma once

#include <cstdio>
#include <cstdlib>
#include <string_view>

namespace compass::fuzz {

[[noreturn]] inline void fail(const char* what, std::string_view detail = {}) {
  std::fprintf(stderr, "fuzz check failed: %s\n", what);
  if (!detail.empty()) std::fprintf(stderr, "  %.*s\n", static_cast<int>(detail.size()), detail.data());
  std::abort();
}

inline void check(bool condition, const char* what, std::string_view detail = {}) {
  if (!condition) fail(what, detail);
}

/// An error message is one line: not empty, no control characters (no CR, LF, tab, escape),
/// no DEL, and not a novel (the longest real one quotes a 40-character excerpt and a path).
inline void check_one_line(std::string_view message) {
  check(!message.empty(), "empty error message");
  check(message.size() <= 4096, "error message longer than 4096 bytes", message.substr(0, 200));
  for (char c : message) {
    const auto b = static_cast<unsigned char>(c);
    check(b >= 0x20 && b != 0x7f, "control character in an error message", message);
  }
}

}  // namespace compass::fuzz
