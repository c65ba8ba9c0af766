// Strict, typed reading of TOML configuration files.
//
// A TomlDocument is parsed from a file or a string; each [section] is read through a
// TomlSection with typed getters that take the default used when the key is absent and the
// range a present value must lie in. Every key a getter asks for is remembered, so that
// check_unknown() can reject whatever the program never asked for (a misspelt key must not be
// silently ignored on a production line). Every failure throws ConfigError with one line that
// names the file, the section and the key:
//
//   config.toml: [turntable] port: expected an integer in 1..65535, got "abc"
//
// Thread safety: none; a document is read by one thread, then dropped.
#pragma once

#include <cstdint>
#include <filesystem>
#include <initializer_list>
#include <memory>
#include <optional>
#include <set>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

namespace toml {
inline namespace v3 {
class table;
class node;
}  // namespace v3
}  // namespace toml

namespace compass::rig::config {

/// Bad configuration: the message is one line naming the file, section and key.
class ConfigError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

class TomlDocument;

/// One [section] of a document (possibly absent: then every getter returns its default).
/// Valid while its document lives.
class TomlSection {
 public:
  /// Section name as written in messages, e.g. "turntable" or "sim.compass".
  const std::string& name() const noexcept { return name_; }
  /// True when the section appears in the file.
  bool present() const noexcept { return table_ != nullptr; }
  /// True when the key appears in the section (marks it known).
  bool has(std::string_view key);

  std::string get_string(std::string_view key, std::string_view default_value);
  /// A string that must be one of `allowed`.
  std::string get_choice(std::string_view key, std::string_view default_value,
                         std::initializer_list<std::string_view> allowed);
  std::int64_t get_int(std::string_view key, std::int64_t default_value, std::int64_t min_value,
                       std::int64_t max_value);
  /// A number (integer or float, finite) in [min_value, max_value].
  double get_double(std::string_view key, double default_value, double min_value, double max_value);
  bool get_bool(std::string_view key, bool default_value);
  /// An optional string: std::nullopt when absent.
  std::optional<std::string> get_optional_string(std::string_view key);
  /// An array of numbers, each in [min_value, max_value]; `default_value` when absent.
  std::vector<double> get_double_array(std::string_view key, const std::vector<double>& default_value,
                                       double min_value, double max_value);

  /// A nested table [name.sub]; absent sub-tables are returned as absent sections.
  TomlSection subsection(std::string_view key);

  /// Throws ConfigError for the first key of the section no getter asked for.
  void check_unknown() const;

  /// Throws ConfigError "<file>: [section] key: <what>" (for checks spanning several keys).
  [[noreturn]] void fail(std::string_view key, std::string_view what) const;

 private:
  friend class TomlDocument;
  TomlSection(const TomlDocument* document, std::string name, const toml::table* table)
      : document_(document), name_(std::move(name)), table_(table) {}
  const toml::node* find(std::string_view key);

  const TomlDocument* document_;
  std::string name_;
  const toml::table* table_;
  std::set<std::string, std::less<>> known_;
  std::set<std::string, std::less<>> known_subsections_;
};

class TomlDocument {
 public:
  /// Parses a file; a missing file or a syntax error throws ConfigError naming the file and line.
  static TomlDocument parse_file(const std::filesystem::path& path);
  /// Parses text; `source_name` stands for the file in messages.
  static TomlDocument parse_string(std::string_view text, std::string source_name);

  TomlDocument(TomlDocument&&) noexcept;
  TomlDocument& operator=(TomlDocument&&) noexcept;
  ~TomlDocument();

  /// The name used in messages (the path as given).
  const std::string& source_name() const noexcept { return source_name_; }
  /// The text as read (recorded with a run).
  const std::string& text() const noexcept { return text_; }

  /// A top-level [section]; asking marks it known. The section must be a table.
  TomlSection section(std::string_view name);
  /// Throws ConfigError for the first top-level key or section nobody asked for.
  void check_unknown() const;

 private:
  TomlDocument(std::string source_name, std::string text);
  std::string source_name_;
  std::string text_;
  std::unique_ptr<toml::table> root_;
  std::set<std::string, std::less<>> known_;
};

/// Quotes and escapes a string for a TOML document (basic string).
std::string toml_quote(std::string_view text);

/// Text from a file (a key, a value, a path) for a one-line message: control characters
/// escaped as in a TOML string, at most `max_bytes` of it (cut at a character boundary, "..."
/// after the cut). Nothing is quoted.
std::string message_text(std::string_view text, std::size_t max_bytes = 80);
/// A key as a message names it: as written when it is a bare key, else quoted (a quoted key
/// may hold anything, line breaks included).
std::string key_text(std::string_view key);

/// The whole text of a configuration file. Throws ConfigError (one line) for a path that is
/// missing, a directory or anything else that is not a regular file, or cannot be read.
std::string read_config_file(const std::filesystem::path& path);

}  // namespace compass::rig::config
