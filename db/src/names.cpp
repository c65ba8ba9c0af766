// Stored names of the store's enumerations ("running", "calibration", "replay", ...) and the
// store's clock.
#include <array>
#include <chrono>
#include <string>
#include <string_view>

#include <nlohmann/json.hpp>

#include "compass/db/run_store.hpp"

namespace compass::db {

namespace {

template <typename E, std::size_t N>
E from_name(std::string_view name, const std::array<E, N>& values, const char* what) {
  for (E v : values)
    if (name == to_string(v)) return v;
  throw DbError(DbErrorKind::invalid_argument,
                std::string("unknown ") + what + " '" + std::string(name) + "' in the run store");
}

constexpr std::array kRunStates{RunState::running, RunState::interrupted, RunState::completed,
                                RunState::failed, RunState::aborted};
constexpr std::array kPhases{Phase::calibration, Phase::verification};
constexpr std::array kSources{Source::run, Source::replay};
constexpr std::array kLevels{EventLevel::debug, EventLevel::info, EventLevel::warning,
                             EventLevel::error};
constexpr std::array kVerdicts{Verdict::pass, Verdict::fail};

}  // namespace

const char* to_string(RunState s) noexcept {
  switch (s) {
    case RunState::running: return "running";
    case RunState::interrupted: return "interrupted";
    case RunState::completed: return "completed";
    case RunState::failed: return "failed";
    case RunState::aborted: return "aborted";
  }
  return "unknown";
}
const char* to_string(Phase p) noexcept {
  return p == Phase::calibration ? "calibration" : "verification";
}
const char* to_string(Source s) noexcept { return s == Source::run ? "run" : "replay"; }
const char* to_string(EventLevel l) noexcept {
  switch (l) {
    case EventLevel::debug: return "debug";
    case EventLevel::info: return "info";
    case EventLevel::warning: return "warning";
    case EventLevel::error: return "error";
  }
  return "unknown";
}
const char* to_string(Verdict v) noexcept { return v == Verdict::pass ? "pass" : "fail"; }

RunState run_state_from_string(std::string_view n) { return from_name(n, kRunStates, "run state"); }
Phase phase_from_string(std::string_view n) { return from_name(n, kPhases, "phase"); }
Source source_from_string(std::string_view n) { return from_name(n, kSources, "source"); }
EventLevel event_level_from_string(std::string_view n) { return from_name(n, kLevels, "event level"); }
Verdict verdict_from_string(std::string_view n) { return from_name(n, kVerdicts, "verdict"); }

const char* grade(const Certificate& c) noexcept {
  if (c.verdict != Verdict::pass) return "fail";
  return c.guard_band_deg && c.marginal ? "marginal" : "pass";
}

std::vector<LimitOutcome> limit_outcomes(const Certificate& c) {
  std::vector<LimitOutcome> out;
  const nlohmann::json detail = nlohmann::json::parse(c.detail_json, nullptr, false);
  if (!detail.is_object() || !detail.contains("limits") || !detail["limits"].is_array()) return out;
  for (const nlohmann::json& l : detail["limits"]) {
    if (!l.is_object() || !l.contains("key") || !l["key"].is_string() || !l.contains("limit") ||
        !l["limit"].is_number() || !l.contains("pass") || !l["pass"].is_boolean())
      continue;
    LimitOutcome o;
    o.key = l["key"].get<std::string>();
    if (l.contains("name") && l["name"].is_string()) o.name = l["name"].get<std::string>();
    if (l.contains("unit") && l["unit"].is_string()) o.unit = l["unit"].get<std::string>();
    o.limit = l["limit"].get<double>();
    if (l.contains("value") && l["value"].is_number()) o.value = l["value"].get<double>();
    o.pass = l["pass"].get<bool>();
    out.push_back(std::move(o));
  }
  return out;
}

std::int64_t now_utc_ms() {
  using namespace std::chrono;
  return duration_cast<milliseconds>(system_clock::now().time_since_epoch()).count();
}

}  // namespace compass::db
