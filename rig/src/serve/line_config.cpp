// The line file of `serve`: [serve] listen and token_file, [[station]] config (line_service.hpp).
#include <algorithm>
#include <fstream>
#include <set>
#include <sstream>

#include <boost/asio/ip/address.hpp>
#include <fmt/format.h>
#include <toml++/toml.h>

#include "compass/rig/line_service.hpp"
#include "config/toml_reader.hpp"

namespace compass::rig {

namespace {

using config::ConfigError;
using config::message_text;

[[noreturn]] void fail(const std::string& source, const std::string& where, const std::string& what) {
  throw ConfigError(fmt::format("{}: {}: {}", source, where, what));
}

std::string type_name(const toml::node& node) {
  switch (node.type()) {
    case toml::node_type::string: return "a string";
    case toml::node_type::integer: return "an integer";
    case toml::node_type::floating_point: return "a number";
    case toml::node_type::boolean: return "a boolean";
    case toml::node_type::table: return "a table";
    case toml::node_type::array: return "an array";
    default: return "a date or time";
  }
}

std::string string_value(const std::string& source, const std::string& where, const toml::node& node) {
  const auto* s = node.as_string();
  if (s == nullptr) fail(source, where, "expected a string, got " + type_name(node));
  if (s->get().empty()) fail(source, where, "must not be empty");
  return s->get();
}

void check_keys(const std::string& source, const std::string& section, const toml::table& table,
                std::initializer_list<std::string_view> known) {
  for (const auto& [key, node] : table) {
    if (std::find(known.begin(), known.end(), key.str()) == known.end())
      fail(source, fmt::format("[{}] {}", section, config::key_text(key.str())), "unknown key");
  }
}

/// "host:port" or "[v6]:port", the host a numeric address.
void parse_listen(const std::string& source, const std::string& text, LineConfig& line) {
  const std::string where = "[serve] listen";
  const auto colon = text.rfind(':');
  if (colon == std::string::npos)
    fail(source, where, fmt::format("expected \"address:port\", got \"{}\"", message_text(text)));
  std::string host = text.substr(0, colon);
  const std::string port = text.substr(colon + 1);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') host = host.substr(1, host.size() - 2);
  boost::system::error_code ec;
  const auto address = boost::asio::ip::make_address(host, ec);
  if (ec || host.empty())
    fail(source, where, fmt::format("\"{}\" is not a numeric IP address", message_text(host)));
  int value = -1;
  if (!port.empty() && port.size() <= 5 && std::all_of(port.begin(), port.end(), [](char c) { return c >= '0' && c <= '9'; }))
    value = std::stoi(port);
  if (value < 0 || value > 65535)
    fail(source, where, fmt::format("the port must be an integer in 0..65535, got \"{}\"", message_text(port)));
  line.listen_host = address.to_string();
  line.listen_port = value;
  if (!address.is_loopback() && line.token_file.empty())
    fail(source, where,
         fmt::format("{} is not a loopback address: listening on it needs [serve] token_file", line.listen_host));
}

std::string read_token(const std::string& source, const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::error_code ec;
  if (!in || std::filesystem::is_directory(path, ec))
    fail(source, "[serve] token_file", fmt::format("cannot read {}", message_text(path.string())));
  std::stringstream buffer;
  buffer << in.rdbuf();
  std::string token = buffer.str();
  const auto first = token.find_first_not_of(" \t\r\n");
  const auto last = token.find_last_not_of(" \t\r\n");
  token = first == std::string::npos ? std::string() : token.substr(first, last - first + 1);
  if (token.size() < 16) fail(source, "[serve] token_file", fmt::format("{} holds no token of at least 16 characters", message_text(path.string())));
  for (const char c : token) {
    if (static_cast<unsigned char>(c) <= 0x20 || static_cast<unsigned char>(c) >= 0x7f)
      fail(source, "[serve] token_file", fmt::format("the token in {} must be one line of printable ASCII", message_text(path.string())));
  }
  return token;
}

}  // namespace

LineConfig parse_line_config(std::string_view text, const std::string& source_name, const std::filesystem::path& base_dir) {
  toml::table root;
  try {
    root = toml::parse(text, source_name);
  } catch (const toml::parse_error& e) {
    std::string description(e.description());
    std::replace(description.begin(), description.end(), '\n', ' ');
    throw ConfigError(fmt::format("{}:{}: TOML syntax error: {}", source_name, e.source().begin.line,
                                  message_text(description, 300)));
  }
  for (const auto& [key, node] : root) {
    const std::string_view k = key.str();
    if (k != "serve" && k != "line" && k != "station")
      fail(source_name, fmt::format("[{}]", config::key_text(k)), "unknown section (known: [serve], [line], [[station]])");
  }
  LineConfig line;
  line.source_name = source_name;
  std::string listen = "127.0.0.1:8080";
  if (const toml::node* serve_node = root.get("serve")) {
    const toml::table* serve = serve_node->as_table();
    if (serve == nullptr) fail(source_name, "[serve]", "must be a table");
    check_keys(source_name, "serve", *serve, {"listen", "token_file"});
    if (const toml::node* n = serve->get("token_file"))
      line.token_file = base_dir / string_value(source_name, "[serve] token_file", *n);
    if (const toml::node* n = serve->get("listen")) listen = string_value(source_name, "[serve] listen", *n);
  }
  parse_listen(source_name, listen, line);
  if (!line.token_file.empty()) line.token = read_token(source_name, line.token_file);
  if (const toml::node* line_node = root.get("line")) {
    const toml::table* t = line_node->as_table();
    if (t == nullptr) fail(source_name, "[line]", "must be a table");
    check_keys(source_name, "line", *t, {"pg"});
    if (const toml::node* n = t->get("pg")) line.pg_conninfo = string_value(source_name, "[line] pg", *n);
  }
  const toml::node* stations_node = root.get("station");
  const toml::array* stations = stations_node != nullptr ? stations_node->as_array() : nullptr;
  if (stations_node != nullptr && (stations == nullptr || !stations->is_array_of_tables()))
    fail(source_name, "[[station]]", "must be an array of tables ([[station]] with config = \"st1.toml\")");
  if (stations == nullptr || stations->empty()) fail(source_name, "[[station]]", "the line names no station");
  std::set<std::string> ids;
  for (std::size_t i = 0; i < stations->size(); ++i) {
    const toml::table& t = *stations->get(i)->as_table();
    const std::string section = fmt::format("station #{}", i + 1);
    check_keys(source_name, section, t, {"config"});
    const toml::node* c = t.get("config");
    if (c == nullptr) fail(source_name, fmt::format("[{}] config", section), "missing (the station's configuration file)");
    const std::filesystem::path path = base_dir / string_value(source_name, fmt::format("[{}] config", section), *c);
    StationConfig station = load_station_config(path);
    if (station.station_id.empty() || station.station_id.size() > 64 ||
        !std::all_of(station.station_id.begin(), station.station_id.end(), [](char ch) {
          return (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') || ch == '-' ||
                 ch == '_' || ch == '.';
        }))
      fail(source_name, fmt::format("[{}] config", section),
           fmt::format("{}: [station] id \"{}\" must be 1 to 64 of A-Z a-z 0-9 - _ . to name the station in the API",
                       message_text(path.string()), message_text(station.station_id)));
    if (!ids.insert(station.station_id).second)
      fail(source_name, fmt::format("[{}] config", section),
           fmt::format("{} has [station] id \"{}\", which an earlier station has already", message_text(path.string()),
                       message_text(station.station_id)));
    line.stations.push_back(std::move(station));
  }
  return line;
}

LineConfig load_line_config(const std::filesystem::path& path) {
  const std::string text = config::read_config_file(path);
  return parse_line_config(text, path.string(), path.parent_path());
}

}  // namespace compass::rig
