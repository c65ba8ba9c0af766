// The station engine's pieces on their own: the retry schedule, the cooperative stop, the
// classification of what ends a run, the recorder's store access off the I/O thread, and the
// certification rule (including the unit's own heading).
#include <chrono>
#include <random>
#include <stdexcept>
#include <thread>

#include <utility>  // before asio awaitable (Boost 1.74, g++ 12)

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/io_context.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>
#include <gtest/gtest.h>

#include "compass/calib/attitude.hpp"
#include "compass/calib/sensor_model.hpp"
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

}  // namespace
}  // namespace compass::rig
