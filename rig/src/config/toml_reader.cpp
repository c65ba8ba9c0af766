#include "config/toml_reader.hpp"

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>

#include <fmt/format.h>
#include <toml++/toml.h>

namespace compass::rig::config {

namespace {

std::string describe(const toml::node& node) {
  if (auto s = node.as_string()) return "\"" + message_text(s->get()) + "\"";
  if (auto i = node.as_integer()) return std::to_string(i->get());
  if (auto f = node.as_floating_point()) return fmt::format("{}", f->get());
  if (auto b = node.as_boolean()) return b->get() ? "true" : "false";
  if (node.is_array()) return "an array";
  if (node.is_table()) return "a table";
  if (node.is_date() || node.is_time() || node.is_date_time()) return "a date/time";
  return "a value of another type";
}

std::string section_label(const std::string& name) { return name.empty() ? std::string{} : "[" + name + "] "; }

/// Length of the UTF-8 sequence at text[i] and its code point; 0 when it is not valid UTF-8.
std::size_t utf8_at(std::string_view text, std::size_t i, char32_t& cp) {
  const auto b = [&](std::size_t k) { return static_cast<unsigned char>(text[k]); };
  const unsigned char c = b(i);
  const std::size_t n = c >= 0xF5 ? 0 : c >= 0xF0 ? 4 : c >= 0xE0 ? 3 : c >= 0xC2 ? 2 : 0;
  if (n == 0 || i + n > text.size()) return 0;
  cp = n == 2 ? c & 0x1Fu : n == 3 ? c & 0x0Fu : c & 0x07u;
  for (std::size_t k = 1; k < n; ++k) {
    if ((b(i + k) & 0xC0) != 0x80) return 0;
    cp = (cp << 6) | (b(i + k) & 0x3Fu);
  }
  const bool overlong = (n == 3 && cp < 0x800) || (n == 4 && cp < 0x10000);
  return overlong || cp > 0x10FFFF || (cp >= 0xD800 && cp <= 0xDFFF) ? 0 : n;
}

/// The text toml++ is given. toml++ 3.3 (Debian 12) classifies a non-ASCII character wherever
/// whitespace may stand (between keys and values, after a line-ending backslash in a multi-line
/// string) with a table that reaches __builtin_unreachable for most of U+00A1..U+FEFE
/// (marzer/tomlplusplus#190, #295): undefined behaviour, found by fuzzing, on a file with, say,
/// a Cyrillic letter after a value. TOML allows non-ASCII text only in strings and comments, so
/// a non-ASCII character anywhere else is refused here, as the syntax error it is, and one in a
/// basic string ("..." or """...""") is handed over as its \u escape, the same string.
/// Comments and literal strings ('...') pass as they are (toml++ does not classify them); so
/// does a leading byte order mark.
std::string guard_non_ascii(std::string_view text, const std::string& source_name) {
  enum class In { toml, comment, basic, multi_basic, literal, multi_literal };
  In in = In::toml;
  std::string out;
  out.reserve(text.size());
  std::size_t line = 1;
  std::size_t i = 0;
  if (text.substr(0, 3) == "\xEF\xBB\xBF") {
    out.append(text.substr(0, 3));
    i = 3;
  }
  const auto starts = [&](std::string_view what) { return text.substr(i, what.size()) == what; };
  const auto refuse = [&](std::string_view what) {
    throw ConfigError(fmt::format("{}:{}: TOML syntax error: {}", source_name, line, what));
  };
  // A closing """ or ''' takes up to two more quotes before it into the string.
  const auto close_multi = [&](char quote) {
    std::size_t quotes = 3;
    while (quotes < 5 && i + quotes < text.size() && text[i + quotes] == quote) ++quotes;
    out.append(quotes, quote);
    i += quotes;
    in = In::toml;
  };
  while (i < text.size()) {
    const char c = text[i];
    if (static_cast<unsigned char>(c) >= 0x80) {
      char32_t cp = 0;
      const std::size_t n = utf8_at(text, i, cp);
      if (in == In::toml) refuse(n == 0 ? "invalid UTF-8" : "a non-ASCII character outside a string or comment");
      if (in == In::basic || in == In::multi_basic) {
        if (n == 0) refuse("invalid UTF-8 in a string");
        out += cp <= 0xFFFF ? fmt::format("\\u{:04X}", static_cast<unsigned>(cp))
                            : fmt::format("\\U{:08X}", static_cast<unsigned>(cp));
      } else {
        out.append(text.substr(i, n == 0 ? 1 : n));
      }
      i += n == 0 ? 1 : n;
      continue;
    }
    if (c == '\n') ++line;
    switch (in) {
      case In::toml:
        if (starts("\"\"\"")) {
          out += "\"\"\"";
          i += 3;
          in = In::multi_basic;
          continue;
        }
        if (starts("'''")) {
          out += "'''";
          i += 3;
          in = In::multi_literal;
          continue;
        }
        in = c == '#' ? In::comment : c == '"' ? In::basic : c == '\'' ? In::literal : In::toml;
        break;
      case In::comment:
        if (c == '\n') in = In::toml;
        break;
      case In::basic:
      case In::multi_basic:
        if (c == '\\' && i + 1 < text.size()) {
          // An escape: the next character is part of it (a non-ASCII one makes it invalid).
          if (static_cast<unsigned char>(text[i + 1]) >= 0x80) refuse("an escape of a non-ASCII character");
          if (text[i + 1] == '\n') ++line;
          out.append(text.substr(i, 2));
          i += 2;
          continue;
        }
        if (in == In::multi_basic && starts("\"\"\"")) {
          close_multi('"');
          continue;
        }
        if (in == In::basic && (c == '"' || c == '\n')) in = In::toml;
        break;
      case In::literal:
        if (c == '\'' || c == '\n') in = In::toml;
        break;
      case In::multi_literal:
        if (starts("'''")) {
          close_multi('\'');
          continue;
        }
        break;
    }
    out += c;
    ++i;
  }
  return out;
}

}  // namespace

std::string toml_quote(std::string_view text) {
  std::string out = "\"";
  for (char c : text) {
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\n': out += "\\n"; break;
      case '\r': out += "\\r"; break;
      case '\t': out += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20 || c == 0x7f) {
          out += fmt::format("\\u{:04x}", static_cast<unsigned>(static_cast<unsigned char>(c)));
        } else {
          out += c;
        }
    }
  }
  out += '"';
  return out;
}

std::string message_text(std::string_view text, std::size_t max_bytes) {
  std::size_t cut = text.size();
  if (cut > max_bytes) {
    cut = max_bytes;
    while (cut > 0 && (static_cast<unsigned char>(text[cut]) & 0xC0) == 0x80) --cut;  // not inside a character
  }
  std::string out;
  for (char c : text.substr(0, cut)) {
    switch (c) {
      case '\n': out += "\\n"; break;
      case '\r': out += "\\r"; break;
      case '\t': out += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20 || c == 0x7f) {
          out += fmt::format("\\u{:04x}", static_cast<unsigned>(static_cast<unsigned char>(c)));
        } else {
          out += c;
        }
    }
  }
  if (cut < text.size()) out += "...";
  return out;
}

std::string key_text(std::string_view key) {
  const bool bare = !key.empty() && std::all_of(key.begin(), key.end(), [](char c) {
    return (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z') || (c >= '0' && c <= '9') || c == '_' || c == '-';
  });
  return bare ? std::string(key) : "\"" + message_text(key) + "\"";
}

// ---- TomlSection ----

void TomlSection::fail(std::string_view key, std::string_view what) const {
  std::string where;
  if (table_ != nullptr && !key.empty()) {
    if (const toml::node* node = table_->get(key)) {
      if (node->source().begin.line > 0) where = fmt::format(" (line {})", node->source().begin.line);
    }
  }
  throw ConfigError(fmt::format("{}: {}{}: {}{}", document_->source_name(), section_label(name_), key, what, where));
}

const toml::node* TomlSection::find(std::string_view key) {
  known_.emplace(key);
  if (table_ == nullptr) return nullptr;
  return table_->get(key);
}

bool TomlSection::has(std::string_view key) { return find(key) != nullptr; }

std::string TomlSection::get_string(std::string_view key, std::string_view default_value) {
  const toml::node* node = find(key);
  if (node == nullptr) return std::string(default_value);
  if (auto s = node->as_string()) return s->get();
  fail(key, "expected a string, got " + describe(*node));
}

std::optional<std::string> TomlSection::get_optional_string(std::string_view key) {
  const toml::node* node = find(key);
  if (node == nullptr) return std::nullopt;
  if (auto s = node->as_string()) return s->get();
  fail(key, "expected a string, got " + describe(*node));
}

std::string TomlSection::get_choice(std::string_view key, std::string_view default_value,
                                    std::initializer_list<std::string_view> allowed) {
  std::string value = get_string(key, default_value);
  for (std::string_view a : allowed) {
    if (value == a) return value;
  }
  std::string list;
  for (std::string_view a : allowed) {
    if (!list.empty()) list += ", ";
    list += toml_quote(a);
  }
  fail(key, fmt::format("expected one of {}, got {}", list, "\"" + message_text(value) + "\""));
}

std::int64_t TomlSection::get_int(std::string_view key, std::int64_t default_value, std::int64_t min_value,
                                  std::int64_t max_value) {
  const toml::node* node = find(key);
  if (node == nullptr) return default_value;
  const std::string expected = fmt::format("expected an integer in {}..{}", min_value, max_value);
  auto i = node->as_integer();
  if (!i) fail(key, expected + ", got " + describe(*node));
  const std::int64_t v = i->get();
  if (v < min_value || v > max_value) fail(key, expected + ", got " + describe(*node));
  return v;
}

double TomlSection::get_double(std::string_view key, double default_value, double min_value, double max_value) {
  const toml::node* node = find(key);
  if (node == nullptr) return default_value;
  const std::string expected = fmt::format("expected a number in {}..{}", min_value, max_value);
  double v = 0.0;
  if (auto f = node->as_floating_point()) {
    v = f->get();
  } else if (auto i = node->as_integer()) {
    v = static_cast<double>(i->get());
  } else {
    fail(key, expected + ", got " + describe(*node));
  }
  if (!std::isfinite(v) || v < min_value || v > max_value) fail(key, expected + ", got " + describe(*node));
  return v;
}

bool TomlSection::get_bool(std::string_view key, bool default_value) {
  const toml::node* node = find(key);
  if (node == nullptr) return default_value;
  if (auto b = node->as_boolean()) return b->get();
  fail(key, "expected true or false, got " + describe(*node));
}

std::vector<double> TomlSection::get_double_array(std::string_view key, const std::vector<double>& default_value,
                                                  double min_value, double max_value) {
  const toml::node* node = find(key);
  if (node == nullptr) return default_value;
  const std::string expected = fmt::format("expected an array of numbers in {}..{}", min_value, max_value);
  const toml::array* array = node->as_array();
  if (array == nullptr) fail(key, expected + ", got " + describe(*node));
  std::vector<double> out;
  for (std::size_t k = 0; k < array->size(); ++k) {
    const toml::node& element = *array->get(k);
    double v = 0.0;
    if (auto f = element.as_floating_point()) {
      v = f->get();
    } else if (auto i = element.as_integer()) {
      v = static_cast<double>(i->get());
    } else {
      fail(key, fmt::format("{}, got {} at element {}", expected, describe(element), k));
    }
    if (!std::isfinite(v) || v < min_value || v > max_value) {
      fail(key, fmt::format("{}, got {} at element {}", expected, describe(element), k));
    }
    out.push_back(v);
  }
  return out;
}

TomlSection TomlSection::subsection(std::string_view key) {
  known_subsections_.emplace(key);
  known_.emplace(key);
  const std::string child = name_.empty() ? std::string(key) : name_ + "." + std::string(key);
  if (table_ == nullptr) return TomlSection(document_, child, nullptr);
  const toml::node* node = table_->get(key);
  if (node == nullptr) return TomlSection(document_, child, nullptr);
  if (const toml::table* t = node->as_table()) return TomlSection(document_, child, t);
  fail(key, "expected a table [" + child + "], got " + describe(*node));
}

void TomlSection::check_unknown() const {
  if (table_ == nullptr) return;
  for (const auto& [key, node] : *table_) {
    if (known_.find(key.str()) == known_.end()) {
      std::string where;
      if (node.source().begin.line > 0) where = fmt::format(" (line {})", node.source().begin.line);
      throw ConfigError(fmt::format("{}: {}{}: unknown key{}", document_->source_name(), section_label(name_),
                                    key_text(key.str()), where));
    }
  }
}

// ---- TomlDocument ----

TomlDocument::TomlDocument(std::string source_name, std::string text)
    : source_name_(std::move(source_name)), text_(std::move(text)) {}
TomlDocument::TomlDocument(TomlDocument&&) noexcept = default;
TomlDocument& TomlDocument::operator=(TomlDocument&&) noexcept = default;
TomlDocument::~TomlDocument() = default;

std::string read_config_file(const std::filesystem::path& path) {
  // An ifstream opens a directory and reads it as empty: it would pass as an empty (all
  // defaults) configuration.
  std::error_code ec;
  const auto status = std::filesystem::status(path, ec);
  if (std::filesystem::is_directory(status))
    throw ConfigError(fmt::format("{}: is a directory, not a configuration file", path.string()));
  if (std::filesystem::exists(status) && !std::filesystem::is_regular_file(status))
    throw ConfigError(fmt::format("{}: not a regular file, not a configuration file", path.string()));
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    throw ConfigError(fmt::format("{}: cannot open the configuration file ({})", path.string(),
                                  std::strerror(errno)));
  }
  std::ostringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) throw ConfigError(fmt::format("{}: cannot read the configuration file", path.string()));
  return buffer.str();
}

TomlDocument TomlDocument::parse_file(const std::filesystem::path& path) {
  return parse_string(read_config_file(path), path.string());
}

TomlDocument TomlDocument::parse_string(std::string_view text, std::string source_name) {
  TomlDocument doc(std::move(source_name), std::string(text));
  try {
    doc.root_ = std::make_unique<toml::table>(toml::parse(guard_non_ascii(doc.text_, doc.source_name_), doc.source_name_));
  } catch (const toml::parse_error& e) {
    std::string description(e.description());
    for (char& c : description) {
      if (c == '\n' || c == '\r') c = ' ';
    }
    throw ConfigError(fmt::format("{}:{}: TOML syntax error: {}", doc.source_name_, e.source().begin.line,
                                  message_text(description, 300)));
  }
  return doc;
}

TomlSection TomlDocument::section(std::string_view name) {
  known_.emplace(name);
  const toml::node* node = root_->get(name);
  if (node == nullptr) return TomlSection(this, std::string(name), nullptr);
  if (const toml::table* t = node->as_table()) return TomlSection(this, std::string(name), t);
  throw ConfigError(fmt::format("{}: {}: expected a section [{}], got {}", source_name_, name, name, describe(*node)));
}

void TomlDocument::check_unknown() const {
  for (const auto& [key, node] : *root_) {
    if (known_.find(key.str()) == known_.end()) {
      std::string where;
      if (node.source().begin.line > 0) where = fmt::format(" (line {})", node.source().begin.line);
      const char* what = node.is_table() ? "unknown section" : "unknown key";
      const std::string name = key_text(key.str());
      throw ConfigError(fmt::format("{}: {}: {}{}", source_name_, node.is_table() ? "[" + name + "]" : name, what, where));
    }
  }
}

}  // namespace compass::rig::config
