// `compass-rig ports`: the serial ports the operating system offers (through libserialport),
// with what identifies a unit's adapter: transport, description, USB vendor and product id,
// manufacturer, product and serial number. A table by default, one JSON document with --json.
// ptys are not listed (libserialport does not see them); a pty path, a symlink to one or
// tcp://host:port can still be given as [compass] port.
#include <algorithm>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include <fmt/format.h>
#include <nlohmann/json.hpp>

#include "cli/commands.hpp"
#include "compass/drivers/serial_link.hpp"

namespace compass::rig::cli {

namespace {

std::string usb_id(int id) { return id >= 0 ? fmt::format("{:04x}", id) : std::string("-"); }

std::string or_dash(const std::string& text) { return text.empty() ? std::string("-") : text; }

/// What the device reports, made safe for the terminal.
drivers::SerialPortInfo printable(drivers::SerialPortInfo p) {
  for (std::string* s : {&p.name, &p.description, &p.manufacturer, &p.product, &p.serial_number})
    *s = terminal_safe(*s);
  return p;
}

nlohmann::json to_json(const drivers::SerialPortInfo& p) {
  nlohmann::json j;
  j["port"] = p.name;
  j["transport"] = p.transport;
  j["description"] = p.description;
  auto text_or_null = [](const std::string& s) { return s.empty() ? nlohmann::json(nullptr) : nlohmann::json(s); };
  j["usb_vendor_id"] = p.usb_vendor_id >= 0 ? nlohmann::json(usb_id(p.usb_vendor_id)) : nlohmann::json(nullptr);
  j["usb_product_id"] = p.usb_product_id >= 0 ? nlohmann::json(usb_id(p.usb_product_id)) : nlohmann::json(nullptr);
  j["usb_bus"] = p.usb_bus >= 0 ? nlohmann::json(p.usb_bus) : nlohmann::json(nullptr);
  j["usb_address"] = p.usb_address >= 0 ? nlohmann::json(p.usb_address) : nlohmann::json(nullptr);
  j["manufacturer"] = text_or_null(p.manufacturer);
  j["product"] = text_or_null(p.product);
  j["serial_number"] = text_or_null(p.serial_number);
  if (!p.bluetooth_address.empty()) j["bluetooth_address"] = p.bluetooth_address;
  return j;
}

void print_table(const std::vector<drivers::SerialPortInfo>& ports) {
  if (ports.empty()) {
    std::cout << "No serial ports found. (ptys are not listed; give a pty path or tcp://host:port as [compass] port.)\n";
    return;
  }
  std::size_t name_width = 4, description_width = 11;
  for (const auto& p : ports) {
    name_width = std::max(name_width, p.name.size());
    description_width = std::max(description_width, p.description.size());
  }
  std::cout << fmt::format("{:<{}}  {:<9}  {:<{}}  {:<4}  {:<4}  {}\n", "PORT", name_width, "TRANSPORT", "DESCRIPTION",
                           description_width, "VID", "PID", "MANUFACTURER / PRODUCT / SERIAL");
  for (const auto& p : ports) {
    const std::string usb = p.transport == "usb" ? fmt::format("{} / {} / {}", or_dash(p.manufacturer),
                                                               or_dash(p.product), or_dash(p.serial_number))
                                                 : std::string("-");
    std::cout << fmt::format("{:<{}}  {:<9}  {:<{}}  {:<4}  {:<4}  {}\n", p.name, name_width, p.transport,
                             or_dash(p.description), description_width, usb_id(p.usb_vendor_id),
                             usb_id(p.usb_product_id), usb);
  }
}

}  // namespace

void add_ports_command(CLI::App& app, int& exit_code) {
  auto* sub = app.add_subcommand("ports", "List the serial ports with USB vendor, product and serial number");
  auto json = std::make_shared<bool>(false);
  sub->add_flag("--json", *json, "Print one JSON document: {\"ports\": [...]}");
  sub->callback([&exit_code, json] {
    std::vector<drivers::SerialPortInfo> ports;
    try {
      ports = drivers::list_serial_ports();
    } catch (const std::exception& e) {
      throw UsageError(e.what());
    }
    if (*json) {
      nlohmann::json out;
      out["ports"] = nlohmann::json::array();
      for (const auto& p : ports) out["ports"].push_back(to_json(p));
      std::cout << out.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace) << '\n';
    } else {
      std::vector<drivers::SerialPortInfo> shown;
      for (const auto& p : ports) shown.push_back(printable(p));
      print_table(shown);
    }
    finish_stdout();
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
