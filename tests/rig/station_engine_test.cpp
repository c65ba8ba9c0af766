// The station engine's pieces on their own: the retry schedule, the cooperative stop, the
// classification of what ends a run, the recorder's store access off the I/O thread, and the
// certification rule (including the unit's own heading).
#include <array>
#include <chrono>
#include <cmath>
#include <random>
#include <stdexcept>
#include <thread>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <Eigen/Geometry>
#include <fmt/format.h>
#include <gtest/gtest.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/sensor_model.hpp"
#include "compass/db/certificate_payload.hpp"
#include "compass/db/record_writer.hpp"
#include "compass/rig/station/backoff.hpp"
#include "compass/rig/station/certification.hpp"
#include "compass/rig/station/recorder.hpp"
#include "compass/rig/station/run_errors.hpp"
#include "compass/rig/station/run_log.hpp"
#include "compass/rig/station/unit_serial.hpp"

namespace compass::rig {
namespace {

namespace asio = boost::asio;
using namespace std::chrono_literals;

TEST(Backoff, DoublesFromInitialUpToTheCap) {
  Backoff b(RetryPolicy{20ms, 150ms, -1, 0ms});
  const std::chrono::milliseconds expected[] = {20ms, 40ms, 80ms, 150ms, 150ms, 150ms};
  for (auto e : expected) EXPECT_EQ(b.next_delay(), e);
  b.reset();
  EXPECT_EQ(b.next_delay(), 20ms);
}

TEST(Backoff, RetriesCountFailuresAfterTheFirst) {
  Backoff b(RetryPolicy{1ms, 1ms, 2, 0ms});
  const auto t0 = SteadyClock::now();
  EXPECT_TRUE(b.may_retry(t0));
  b.failed(t0);  // the first failure
  EXPECT_TRUE(b.may_retry(t0));
  b.failed(t0);  // retry 1 failed
  EXPECT_TRUE(b.may_retry(t0));
  b.failed(t0);  // retry 2 failed
  EXPECT_FALSE(b.may_retry(t0));
  EXPECT_EQ(b.failures(), 3);
  b.reset();
  EXPECT_TRUE(b.may_retry(t0));
  EXPECT_EQ(b.failures(), 0);
}

TEST(Backoff, TheDeadlineRunsFromTheFirstFailureUntilASuccess) {
  Backoff b(RetryPolicy{1ms, 1ms, -1, 5000ms});
  const auto t0 = SteadyClock::now();
  EXPECT_FALSE(b.expired(t0 + 1h));  // no failure yet: nothing runs
  b.failed(t0);
  b.failed(t0 + 3s);  // later failures do not move the start
  EXPECT_FALSE(b.expired(t0 + 5s));
  EXPECT_TRUE(b.expired(t0 + 5001ms));
  EXPECT_FALSE(b.may_retry(t0 + 6s));
  ASSERT_TRUE(b.first_failure().has_value());
  EXPECT_EQ(*b.first_failure(), t0);
  b.reset();
  EXPECT_FALSE(b.expired(t0 + 6s));
  Backoff unlimited(RetryPolicy{1ms, 1ms, -1, 0ms});
  unlimited.failed(t0);
  EXPECT_FALSE(unlimited.expired(t0 + 24h));
}

TEST(StopToken, AStopWakesASleepingRunAtOnce) {
  asio::io_context io;
  StopSource source;
  const StopToken token = source.token();
  std::optional<int> interrupted_by;
  auto sleeper = [&]() -> asio::awaitable<void> {
    try {
      co_await token.sleep_for(1h);
    } catch (const Interrupted& i) {
      interrupted_by = i.signal_number;
    }
  };
  asio::co_spawn(io, sleeper(), asio::detached);
  asio::steady_timer later(io, 10ms);
  later.async_wait([&](const boost::system::error_code&) { source.request_stop(StopRequest{15}); });
  const auto t0 = SteadyClock::now();
  io.run();  // returns once the sleeper has ended: it did not sleep for an hour
  EXPECT_LT(SteadyClock::now() - t0, 60s);
  ASSERT_TRUE(interrupted_by.has_value());
  EXPECT_EQ(*interrupted_by, 15);
  EXPECT_THROW(token.check(), Interrupted);
  source.request_stop(StopRequest{2});  // the first request wins
  EXPECT_EQ(token.request()->signal_number, 15);
}

RunEnd classify_thrown(const std::function<void()>& thrower) {
  try {
    thrower();
  } catch (...) {
    return classify(std::current_exception());
  }
  ADD_FAILURE() << "nothing thrown";
  return {};
}

TEST(RunErrors, EveryWayARunEndsHasItsExitCodeAndResumability) {
  auto e = classify_thrown([] { throw Interrupted{2}; });
  EXPECT_EQ(e.exit_code, 130);
  EXPECT_TRUE(e.resumable);
  EXPECT_EQ(e.message, "interrupted by SIGINT");
  EXPECT_EQ(e.interrupted_by, 2);
  e = classify_thrown([] { throw Interrupted{15}; });
  EXPECT_EQ(e.exit_code, 143);
  EXPECT_EQ(e.message, "interrupted by SIGTERM");
  e = classify_thrown([] { throw Aborted("table link lost"); });
  EXPECT_EQ(e.exit_code, kExitAborted);
  EXPECT_TRUE(e.resumable);
  EXPECT_FALSE(e.interrupted_by.has_value());
  e = classify_thrown([] { throw DeviceFailure(make_error_code(drivers::Errc::identity_mismatch), "wrong unit", true); });
  EXPECT_EQ(e.exit_code, kExitError);
  EXPECT_TRUE(e.recorded);
  e = classify_thrown([] { throw FitFailed("degenerate"); });
  EXPECT_EQ(e.exit_code, kExitFail);
  EXPECT_FALSE(e.resumable);
  drivers::TableStatus st;
  st.fault = true;
  st.estop = true;
  st.fault_code = drivers::TableFault::estop;
  e = classify_thrown([&] { throw TableFaulted{st}; });
  EXPECT_EQ(e.exit_code, kExitAborted);
  EXPECT_EQ(e.message, "table fault 3 (e-stop), e-stop pressed");
  e = classify_thrown([] { throw SettleTimeout{2.0}; });
  EXPECT_EQ(e.exit_code, kExitAborted);
  e = classify_thrown([] { throw RestartPosition{"moved"}; });
  EXPECT_EQ(e.exit_code, kExitAborted);
  EXPECT_EQ(e.message, "moved");
  e = classify_thrown([] { throw std::runtime_error("disk full"); });
  EXPECT_EQ(e.exit_code, kExitError);
  EXPECT_EQ(e.message, "disk full");
}

TEST(Recorder, QueriesRunOffTheIoThreadBehindTheQueuedEventsAndCompleteOnIt) {
  db::RunStore store = db::RunStore::open_memory();
  db::RecordWriter writer(store);
  asio::io_context io;
  Recorder recorder(io.get_executor(), store, writer);
  std::thread::id io_thread, query_thread, resumed_on;
  std::size_t events_seen = 0;
  bool threw = false;
  auto body = [&]() -> asio::awaitable<void> {
    io_thread = std::this_thread::get_id();
    for (int k = 0; k < 3; ++k) {
      db::Event e;
      e.kind = "test";
      e.detail = std::to_string(k);
      recorder.event(e);
    }
    events_seen = co_await recorder.query([&](db::RunStore& s) {
      query_thread = std::this_thread::get_id();
      return s.events().size();
    });
    resumed_on = std::this_thread::get_id();
    try {
      (void)co_await recorder.query([](db::RunStore&) -> int { throw std::runtime_error("refused"); });
    } catch (const std::runtime_error& x) {
      threw = std::string(x.what()) == "refused";
    }
  };
  asio::co_spawn(io, body(), asio::detached);
  io.run();
  EXPECT_EQ(events_seen, 3u);  // every event queued before the query is in the store
  EXPECT_NE(query_thread, io_thread);
  EXPECT_EQ(resumed_on, io_thread);
  EXPECT_TRUE(threw);
}

TEST(Recorder, AnEventTheStoreRefusesFailsTheNextCheck) {
  db::RunStore store = db::RunStore::open_memory();
  db::RecordWriter writer(store);
  asio::io_context io;
  Recorder recorder(io.get_executor(), store, writer);
  std::string failure;
  auto body = [&]() -> asio::awaitable<void> {
    db::Event e;
    e.run_id = 4711;  // no such run
    e.kind = "orphan";
    recorder.event(e);
    try {
      co_await recorder.check();
    } catch (const std::runtime_error& x) {
      failure = x.what();
    }
  };
  asio::co_spawn(io, body(), asio::detached);
  io.run();
  EXPECT_NE(failure.find("recording the orphan event failed"), std::string::npos) << failure;
  EXPECT_EQ(recorder.failure(), failure);
  recorder.start_run();
  EXPECT_EQ(recorder.failure(), "");
}

TEST(UnitSerial, SafeFileNameCharactersUpToSixtyFourAreAccepted) {
  const std::string accepted[] = {"SIM-0001", "A.b_c-9", "0", std::string(64, 'x'), "x..y"};
  for (const std::string& ok : accepted) {
    EXPECT_EQ(unit_serial_problem(ok), "") << ok;
    EXPECT_NO_THROW(check_unit_serial(ok));
  }
}

TEST(UnitSerial, PathsControlCharactersLongAndHiddenNamesAreRefusedInOneLine) {
  const std::pair<std::string, std::string> cases[] = {
      {"", "must not be empty"},
      {"../../x", "has '/' at position 3"},
      {"a/b", "has '/' at position 2"},
      {"with space", "has ' ' at position 5"},
      {std::string("ok\x01", 3), "'ok\\x01' has '\\x01' at position 3"},
      {"caf\xc3\xa9", "has '\\xc3' at position 4"},
      {std::string(65, 'x'), "is 65 characters long (at most 64)"},
      {std::string(900, '7'), "is 900 characters long"},
      {".hidden", "must not start with '.'"},
      {"..", "must not start with '.'"},
  };
  for (const auto& [serial, expected] : cases) {
    const std::string problem = unit_serial_problem(serial);
    EXPECT_NE(problem.find(expected), std::string::npos) << problem;
    EXPECT_EQ(problem.find('\n'), std::string::npos);
    EXPECT_LT(problem.size(), 200u);
    try {
      check_unit_serial(serial);
      ADD_FAILURE() << "accepted: " << problem;
    } catch (const std::invalid_argument& e) {
      EXPECT_EQ(std::string(e.what()), "--unit: " + problem);
    }
  }
}

/// Collects what a run shows.
struct SeenEvents final : RunObserver {
  std::vector<std::string> details;
  void event(db::EventLevel, std::string_view, std::string_view detail, EventRole) override {
    details.emplace_back(detail);
  }
  void progress(const ProgressState&) override {}
  void position(const PositionReport&) override {}
  void summary(const RunSummary&) override {}
};

TEST(RunLog, AFloodOfOneKindIsCoalescedIntoACountAndCountedInFull) {
  db::RunStore store = db::RunStore::open_memory();
  db::RecordWriter writer(store);
  asio::io_context io;
  Recorder recorder(io.get_executor(), store, writer);
  SeenEvents seen;
  RunLog log(seen, recorder);
  for (int k = 0; k < 25; ++k) log.event(db::EventLevel::warning, "recheck", "again " + std::to_string(k));
  log.event(db::EventLevel::info, "other", "a different kind is not held back");
  EXPECT_EQ(seen.details.size(), static_cast<std::size_t>(kEventBurst) + 1);
  log.flush();
  ASSERT_EQ(seen.details.size(), static_cast<std::size_t>(kEventBurst) + 2);
  EXPECT_EQ(seen.details.back(), "15 more recheck events");
  EXPECT_EQ(log.warnings(), 25);  // every one counts
  log.flush();  // nothing left
  EXPECT_EQ(seen.details.size(), static_cast<std::size_t>(kEventBurst) + 2);
  writer.flush();
  EXPECT_EQ(store.events().size(), static_cast<std::size_t>(kEventBurst) + 2);
}

// ---- certification ----

/// Verification positions of an ideal unit (no sensor errors), the encoder's zero
/// `north_offset_deg` east of magnetic north; the unit's own heading off by `unit_error_deg`.
std::vector<db::Position> ideal_positions(double north_offset_deg, std::optional<double> unit_error_deg,
                                          bool steep_position = false) {
  const calib::SensorErrorModel model;  // identity, no noise
  const calib::SiteField site;
  std::vector<calib::Attitude> schedule;
  for (int h = 15; h < 360; h += 30) schedule.push_back({static_cast<double>(h), 0.0, 0.0});
  schedule.push_back({45.0, 30.0, 0.0});
  if (steep_position) schedule.push_back({100.0, 85.0, 0.0});
  std::vector<db::Position> out;
  for (std::size_t i = 0; i < schedule.size(); ++i) {
    db::Position p;
    p.phase = db::Phase::verification;
    p.index = static_cast<std::int32_t>(i);
    p.truth_heading_deg = calib::wrap_deg_360(schedule[i].heading_deg - north_offset_deg);
    p.truth_pitch_deg = schedule[i].pitch_deg;
    for (int k = 0; k < 3; ++k) {
      const auto r = calib::simulate_reading(model, site, schedule[i], nullptr);
      db::Sample s;
      s.mag_raw_uT = {r.mag_uT.x(), r.mag_uT.y(), r.mag_uT.z()};
      s.accel_raw_mps2 = {r.accel_mps2.x(), r.accel_mps2.y(), r.accel_mps2.z()};
      // A unit that is steep reports nonsense; the rule must not look at it.
      const double off = steep_position && i + 1 == schedule.size() ? 40.0 : unit_error_deg.value_or(0.0);
      if (unit_error_deg) s.unit_heading_deg = calib::wrap_deg_360(schedule[i].heading_deg + off);
      p.samples.push_back(s);
    }
    out.push_back(p);
  }
  return out;
}

calib::Calibration identity_calibration() {
  calib::Calibration c;
  c.mag.matrix.setIdentity();
  c.mag.offset_uT.setZero();
  c.accel.matrix.setIdentity();
  c.accel.offset_mps2.setZero();
  return c;
}

TEST(Certification, AGoodUnitWhoseOwnHeadingAgreesPasses) {
  const auto positions = ideal_positions(12.5, 0.1, /*steep_position=*/true);
  const CertificationResult r = certify_positions(identity_calibration(), positions, 12.5, 0.5);
  EXPECT_TRUE(r.pass) << r.reason;
  EXPECT_EQ(r.verdict(), db::Verdict::pass);
  EXPECT_LT(r.certificate.errors.peak_abs_deg, 1e-6);
  EXPECT_EQ(r.unit.positions, positions.size() - 1);  // the steep one has no defined heading
  EXPECT_NEAR(r.unit.peak_abs_deg, 0.1, 1e-9);
  EXPECT_NEAR(r.unit.rms_deg, 0.1, 1e-9);
  const auto detail = r.detail();
  EXPECT_EQ(detail.at("north_offset_deg"), 12.5);
  EXPECT_EQ(detail.at("unit_heading").at("positions"), positions.size() - 1);
  const db::Certificate d = to_db(r, 7, 3, "abc", db::Source::replay);
  EXPECT_EQ(d.verdict, db::Verdict::pass);
  EXPECT_EQ(d.limit_deg, 0.5);
  EXPECT_EQ(d.run_id, 7);
  EXPECT_EQ(d.calibration_id, 3);
  EXPECT_EQ(d.samples_sha256, "abc");
  EXPECT_EQ(d.source, db::Source::replay);
}

TEST(Certification, AUnitWhoseOwnHeadingIsOffFailsThoughItsCalibrationIsGood) {
  const auto positions = ideal_positions(0.0, 0.8);
  const CertificationResult r = certify_positions(identity_calibration(), positions, 0.0, 0.5);
  EXPECT_TRUE(r.certificate.pass);
  EXPECT_FALSE(r.pass);
  EXPECT_EQ(r.reason, "the unit's own heading is off by 0.800 deg (limit 0.500)");
}

TEST(Certification, AUnitThatReportsNoHeadingFails) {
  const CertificationResult r = certify_positions(identity_calibration(), ideal_positions(0.0, std::nullopt), 0.0, 0.5);
  EXPECT_FALSE(r.pass);
  EXPECT_EQ(r.reason, "the unit reported no heading after the calibration was written");
  EXPECT_GT(r.unit.missing, 0u);
}

TEST(Certification, ACalibrationOverTheLimitFailsOnItsOwnReason) {
  calib::Calibration off = identity_calibration();
  // A hard-iron offset left uncorrected: headings off by degrees.
  off.mag.offset_uT = Eigen::Vector3d(5.0, 0.0, 0.0);
  const CertificationResult r = certify_positions(off, ideal_positions(0.0, 0.0), 0.0, 0.5);
  EXPECT_FALSE(r.pass);
  EXPECT_FALSE(r.certificate.pass);
  EXPECT_EQ(r.reason, r.certificate.reason);
  EXPECT_GT(r.certificate.errors.peak_abs_deg, 0.5);
}

TEST(Certification, APassingPeakWithinTheGuardBandIsMarginalAndStillPasses) {
  // The unit's own heading is off by 0.45 deg: within 0.1 deg below the 0.5 deg limit.
  const auto positions = ideal_positions(0.0, 0.45);
  const CertificationResult r = certify_positions(identity_calibration(), positions, 0.0, 0.5, 0.1);
  EXPECT_TRUE(r.pass) << r.reason;
  EXPECT_TRUE(r.marginal);
  EXPECT_STREQ(r.grade(), "marginal");
  EXPECT_EQ(r.reason, "peak 0.450 deg within the guard band of 0.100 deg below the limit 0.500 deg");
  const db::Certificate d = to_db(r, 7, 3, "abc", db::Source::run);
  EXPECT_EQ(d.verdict, db::Verdict::pass);
  ASSERT_TRUE(d.guard_band_deg.has_value());
  EXPECT_EQ(*d.guard_band_deg, 0.1);
  EXPECT_TRUE(d.marginal);
  EXPECT_STREQ(db::grade(d), "marginal");
  EXPECT_EQ(r.detail().at("grade"), "marginal");
  EXPECT_EQ(r.detail().at("guard_band_deg"), 0.1);
}

TEST(Certification, APeakBelowTheGuardBandPassesAndWithoutABandNothingIsMarginal) {
  const auto positions = ideal_positions(0.0, 0.35);
  const CertificationResult banded = certify_positions(identity_calibration(), positions, 0.0, 0.5, 0.1);
  EXPECT_TRUE(banded.pass);
  EXPECT_FALSE(banded.marginal);
  EXPECT_STREQ(banded.grade(), "pass");
  const CertificationResult plain = certify_positions(identity_calibration(), ideal_positions(0.0, 0.45), 0.0, 0.5);
  EXPECT_TRUE(plain.pass);
  EXPECT_FALSE(plain.marginal);
  const db::Certificate d = to_db(plain, 7, 3, "abc", db::Source::run);
  EXPECT_FALSE(d.guard_band_deg.has_value());
  EXPECT_STREQ(db::grade(d), "pass");
  EXPECT_FALSE(plain.detail().contains("grade"));
}

TEST(Certification, AFailingUnitIsNeverMarginal) {
  const CertificationResult r = certify_positions(identity_calibration(), ideal_positions(0.0, 0.8), 0.0, 0.5, 0.1);
  EXPECT_FALSE(r.pass);
  EXPECT_FALSE(r.marginal);
  EXPECT_STREQ(r.grade(), "fail");
  EXPECT_EQ(r.reason, "the unit's own heading is off by 0.800 deg (limit 0.500)");
}

TEST(Certification, TheGuardBandIsFixedOrTheFitsPredictedSigmaTimesAFactorAndNeverAboveTheLimit) {
  db::Calibration c;
  c.quality_json = R"({"predicted_heading_sigma_deg": 0.04, "mag_residual_rms": 0.1})";
  GuardBandConfig g;
  EXPECT_FALSE(guard_band_deg(g, c, 0.5).has_value());
  g.kind = GuardBandConfig::Kind::fixed;
  g.fixed_deg = 0.05;
  EXPECT_EQ(guard_band_deg(g, c, 0.5), 0.05);
  EXPECT_EQ(guard_band_deg(g, c, 0.03), 0.03);
  g.kind = GuardBandConfig::Kind::predicted;
  g.sigmas = 3.0;
  EXPECT_NEAR(guard_band_deg(g, c, 0.5).value(), 0.12, 1e-12);
  EXPECT_EQ(guard_band_deg(g, c, 0.1), 0.1);
  c.quality_json = R"({"mag_residual_rms": 0.1})";  // a method that predicts nothing: no band
  EXPECT_EQ(guard_band_deg(g, c, 0.5), 0.0);
}

// ---- limits beyond the peak ----

/// A calibration whose magnetometer matrix turns the field by `deg` about the body z axis: level
/// headings off by that much, well within the 0.5 deg peak limit for small angles.
calib::Calibration turned_calibration(double deg) {
  calib::Calibration c = identity_calibration();
  c.mag.matrix = Eigen::AngleAxisd(deg * M_PI / 180.0, Eigen::Vector3d::UnitZ()).toRotationMatrix();
  return c;
}

db::Calibration fit_record(std::array<double, 3> offset_uT, const char* quality_json) {
  db::Calibration c;
  c.mag_offset_uT = offset_uT;
  c.quality_json = quality_json;
  return c;
}

TEST(Certification, EachLimitBeyondThePeakFailsAPassingUnitWithItsReasonAndValue) {
  const auto positions = ideal_positions(0.0, 0.0);
  const db::Calibration fit = fit_record({3.0, 4.0, 0.0}, R"({"field_magnitude_std_uT": 0.25, "dip_std_deg": 0.05})");
  const CertificationResult base = certify_positions(turned_calibration(0.3), positions, 0.0, 0.5);
  ASSERT_TRUE(base.pass) << base.reason;
  const double rms = base.certificate.errors.rms_deg;
  const double sample_peak = base.certificate.errors.sample_peak_abs_deg;
  ASSERT_GT(rms, 0.2);
  ASSERT_LT(base.certificate.errors.peak_abs_deg, 0.5);

  struct Case {
    const char* key;
    void (*set)(ExtraLimitsConfig&, double);
    double limit;
    double value;
  };
  const Case cases[] = {
      {"max_rms_error_deg", [](ExtraLimitsConfig& l, double v) { l.max_rms_error_deg = v; }, 0.2, rms},
      {"max_sample_error_deg", [](ExtraLimitsConfig& l, double v) { l.max_sample_error_deg = v; }, 0.2, sample_peak},
      {"max_field_residual_uT", [](ExtraLimitsConfig& l, double v) { l.max_field_residual_uT = v; }, 0.2, 0.25},
      {"max_dip_spread_deg", [](ExtraLimitsConfig& l, double v) { l.max_dip_spread_deg = v; }, 0.04, 0.05},
      {"max_hard_iron_uT", [](ExtraLimitsConfig& l, double v) { l.max_hard_iron_uT = v; }, 4.5, 5.0},
  };
  for (const Case& k : cases) {
    SCOPED_TRACE(k.key);
    // Just over: the unit fails, the reason names the limit; a limit at the value passes.
    for (const bool over : {true, false}) {
      CertificationResult r = certify_positions(turned_calibration(0.3), positions, 0.0, 0.5, over ? 0.01 : 0.4);
      ExtraLimitsConfig limits;
      k.set(limits, over ? k.limit : k.value);
      apply_extra_limits(r, limits, fit);
      ASSERT_EQ(r.limits.size(), 1u);
      EXPECT_EQ(r.limits[0].key, k.key);
      ASSERT_TRUE(r.limits[0].value.has_value());
      EXPECT_NEAR(*r.limits[0].value, k.value, 1e-9);
      EXPECT_EQ(r.limits[0].pass, !over);
      EXPECT_EQ(r.pass, !over) << r.reason;
      if (over) {
        EXPECT_FALSE(r.marginal);
        EXPECT_STREQ(r.grade(), "fail");
        EXPECT_NE(r.reason.find(r.limits[0].name + " "), std::string::npos) << r.reason;
        EXPECT_NE(r.reason.find(fmt::format("over the limit {:.4g}", k.limit)), std::string::npos) << r.reason;
      } else {
        // The guard band still applies to the peak: a 0.4 deg band makes this unit marginal.
        EXPECT_TRUE(r.marginal);
        EXPECT_STREQ(r.grade(), "marginal");
      }
      const db::Certificate d = to_db(r, 7, 3, "abc", db::Source::run);
      EXPECT_EQ(d.verdict, over ? db::Verdict::fail : db::Verdict::pass);
      const auto stored = db::limit_outcomes(d);
      ASSERT_EQ(stored.size(), 1u);
      EXPECT_EQ(stored[0].key, k.key);
      EXPECT_EQ(stored[0].limit, over ? k.limit : k.value);
      EXPECT_EQ(stored[0].value, r.limits[0].value);
      EXPECT_EQ(stored[0].pass, !over);
    }
  }
}

TEST(Certification, AUnitOverSeveralLimitsNamesEachAndAFailedPeakKeepsItsReasonFirst) {
  const db::Calibration fit = fit_record({30.0, 40.0, 0.0}, R"({"field_magnitude_std_uT": 0.25})");
  ExtraLimitsConfig limits;
  limits.max_hard_iron_uT = 10.0;
  limits.max_field_residual_uT = 0.1;
  limits.max_dip_spread_deg = 1.0;  // not in the quality document: not reported, fails
  CertificationResult r = certify_positions(identity_calibration(), ideal_positions(0.0, 0.0), 0.0, 0.5);
  ASSERT_TRUE(r.pass);
  apply_extra_limits(r, limits, fit);
  EXPECT_FALSE(r.pass);
  EXPECT_EQ(r.reason,
            "calibrated field magnitude spread (sd) 0.25 uT over the limit 0.1 uT; dip angle spread (sd) not reported by "
            "the fit (limit 1 deg); hard-iron offset magnitude 50 uT over the limit 10 uT");
  ASSERT_EQ(r.limits.size(), 3u);
  EXPECT_FALSE(r.limits[1].value.has_value());
  EXPECT_TRUE(r.detail().at("limits").at(1).at("value").is_null());

  CertificationResult failed = certify_positions(identity_calibration(), ideal_positions(0.0, 0.8), 0.0, 0.5);
  const std::string peak_reason = failed.reason;
  ExtraLimitsConfig hard;
  hard.max_hard_iron_uT = 10.0;
  apply_extra_limits(failed, hard, fit);
  EXPECT_EQ(failed.reason, peak_reason + "; hard-iron offset magnitude 50 uT over the limit 10 uT");
}

TEST(Certification, WithoutLimitsBeyondThePeakTheDetailAndThePayloadAreWhatTheyWere) {
  const db::Calibration fit = fit_record({3.0, 4.0, 0.0}, R"({"field_magnitude_std_uT": 0.25, "dip_std_deg": 0.05})");
  CertificationResult r = certify_positions(turned_calibration(0.3), ideal_positions(0.0, 0.0), 0.0, 0.5);
  const std::string before = r.detail().dump();
  const std::string reason = r.reason;
  apply_extra_limits(r, ExtraLimitsConfig{}, fit);
  EXPECT_TRUE(r.pass);
  EXPECT_EQ(r.reason, reason);
  EXPECT_TRUE(r.limits.empty());
  EXPECT_EQ(r.detail().dump(), before);
  EXPECT_FALSE(r.detail().contains("limits"));

  db::Run run;
  run.id = 1;
  db::Calibration cal = fit;
  cal.id = 3;
  const db::Certificate plain = to_db(r, 1, 3, "abc", db::Source::run);
  EXPECT_TRUE(db::limit_outcomes(plain).empty());
  const std::string plain_payload = db::certificate_payload({"SN", "M", "F", &run, &cal, &plain, {}});
  EXPECT_EQ(plain_payload.find("\"limits\""), std::string::npos);

  ExtraLimitsConfig limits;
  limits.max_rms_error_deg = 0.2;
  limits.max_hard_iron_uT = 6.0;
  apply_extra_limits(r, limits, fit);
  const db::Certificate judged = to_db(r, 1, 3, "abc", db::Source::run);
  const std::string payload = db::certificate_payload({"SN", "M", "F", &run, &cal, &judged, {}});
  EXPECT_NE(payload.find(fmt::format("\"limits\":[{{\"key\":\"max_rms_error_deg\",\"limit\":0.20000000000000001,"
                                     "\"pass\":false,\"value\":{}}},{{\"key\":\"max_hard_iron_uT\",\"limit\":6,"
                                     "\"pass\":true,\"value\":5}}]",
                                     db::canonical_json_number(r.limits[0].value.value()))),
            std::string::npos)
      << payload;
}

}  // namespace
}  // namespace compass::rig
