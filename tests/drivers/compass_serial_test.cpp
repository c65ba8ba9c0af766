// The real compass driver against the simulated unit over real ptys (and a real loopback TCP
// socket): identity, streaming, faults, calibration write / read-back, reopen.
#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <random>
#include <atomic>
#include <thread>
#include <vector>

#include "compass/calib/sensor_model.hpp"
#include "compass/drivers/compass_protocol.hpp"
#include "compass/drivers/serial_link.hpp"
#include "compass/drivers/sim/sim_compass.hpp"
#include "compass_test_support.hpp"

using namespace std::chrono_literals;
namespace drivers = compass::drivers;
namespace sim = compass::drivers::sim;
namespace calib = compass::calib;
using compass::test::run_op;
using drivers::Errc;

namespace {

/// How long a test waits for something that must come (a sample, a reopened port): as long
/// as a busy machine may need; it costs nothing when the machine is quick.
constexpr auto kPatient = 10000ms;

sim::SimCompassConfig noise_free_config(std::uint64_t seed) {
  sim::SimCompassConfig c;
  std::mt19937_64 rng(seed);
  c.errors = calib::random_error_model(rng);
  c.field = {48.0, 62.0};
  c.north_offset_deg = 7.5;
  c.seed = seed;
  c.rate_hz = 0.0;       // the test starts streaming when the driver is listening
  c.time_scale = 10.0;   // 10 sim Hz -> 100 samples per wall second
  c.wait_for_reader = true;  // the tests count sentences: a host slowed down by a busy machine loses none
  return c;
}

class CompassSerial : public ::testing::Test {
 protected:
  void start(sim::SimCompassConfig config, bool with_link = true) {
    if (with_link) config.link_path = compass::test::temp_link_path(::testing::UnitTest::GetInstance()->current_test_info()->name());
    truth_.set({30.0, 10.0, 0.0});
    sim_ = std::make_unique<sim::SimCompass>(config, [this] { return truth_.get(); });
    sim_->start();
  }

  /// A driver on the simulated unit (or `port`); replies are waited for as long as a busy
  /// machine may need unless a test wants a command to time out.
  std::unique_ptr<drivers::CompassUnit> make_unit(std::string port = {},
                                                  std::chrono::milliseconds reply_timeout = kPatient) {
    drivers::CompassLinkConfig link;
    link.port = port.empty() ? sim_->port_path() : port;
    link.reply_timeout = reply_timeout;
    return drivers::make_compass_unit(io_.get_executor(), link);
  }

  /// The raw reading a noise-free unit gives at the current true angles.
  calib::RawReading expected_reading(double temperature_c) const { return expected_reading(truth_.get(), temperature_c); }

  calib::RawReading expected_reading(const drivers::AxisAngles& t, double temperature_c) const {
    const auto& c = sim_->config();
    return calib::simulate_reading(c.errors, c.field,
                                   {calib::wrap_deg_360(t.heading_deg + c.north_offset_deg), t.pitch_deg, t.roll_deg},
                                   nullptr, temperature_c);
  }

  bool matches(const drivers::CompassSample& s, const drivers::AxisAngles& t) const {
    const auto r = expected_reading(t, s.temperature_c);
    for (int i = 0; i < 3; ++i) {
      if (std::abs(s.mag_raw_uT[i] - r.mag_uT[i]) > 6e-5 || std::abs(s.accel_raw_mps2[i] - r.accel_mps2[i]) > 6e-6) {
        return false;
      }
    }
    return true;
  }

  void expect_matches_truth(const drivers::CompassSample& s) const {
    const auto r = expected_reading(s.temperature_c);
    for (int i = 0; i < 3; ++i) {
      EXPECT_NEAR(s.mag_raw_uT[i], r.mag_uT[i], 6e-5) << "seq " << s.sequence;
      EXPECT_NEAR(s.accel_raw_mps2[i], r.accel_mps2[i], 6e-6) << "seq " << s.sequence;
    }
  }

  void TearDown() override {
    if (sim_) sim_->stop();
  }

  boost::asio::io_context io_;
  compass::test::TrueAngles truth_;
  std::unique_ptr<sim::SimCompass> sim_;
};

}  // namespace

TEST_F(CompassSerial, IdentifiesThroughSymlinkOverTermios) {
  start(noise_free_config(1));
  auto unit = make_unit();
  const auto id = run_op(io_, unit->async_identify());
  ASSERT_FALSE(id.error) << id.error.message();
  EXPECT_EQ(id.value.serial, "SIM-0001");
  EXPECT_EQ(id.value.model, sim_->config().model);
  EXPECT_EQ(id.value.firmware, sim_->config().firmware);
  EXPECT_EQ(unit->link_description(), "termios " + sim_->pty_path());
}

TEST_F(CompassSerial, LinkSelection) {
  start(noise_free_config(1));
  const auto via_link = drivers::select_link(sim_->port_path());
  ASSERT_TRUE(via_link);
  EXPECT_EQ(via_link.value.kind, drivers::LinkKind::termios);
  EXPECT_EQ(via_link.value.device, sim_->pty_path());
  EXPECT_TRUE(drivers::is_pty_device(sim_->port_path()));
  EXPECT_FALSE(drivers::is_pty_device("/dev/null"));
  EXPECT_EQ(drivers::select_link("/dev/null").value.kind, drivers::LinkKind::libserialport);

  const auto tcp = drivers::select_link("tcp://127.0.0.1:4001");
  ASSERT_TRUE(tcp);
  EXPECT_EQ(tcp.value.kind, drivers::LinkKind::tcp);
  EXPECT_EQ(tcp.value.host, "127.0.0.1");
  EXPECT_EQ(tcp.value.service, "4001");
  const auto v6 = drivers::select_link("tcp://[::1]:4001");
  ASSERT_TRUE(v6);
  EXPECT_EQ(v6.value.host, "::1");
  for (const char* bad : {"tcp://host", "tcp://host:0", "tcp://host:70000", "tcp://:1", "tcp://h:12x",
                          "/nonexistent/tty", "", "usb:"}) {
    EXPECT_EQ(drivers::select_link(bad).error, Errc::open_failed) << bad;
  }
}

TEST_F(CompassSerial, OpenFailuresAreReported) {
  start(noise_free_config(1));
  auto missing = make_unit("/nonexistent/ttyCOMPASS");
  EXPECT_EQ(run_op(io_, missing->async_identify()).error, Errc::open_failed);
  // /dev/null is no tty: libserialport refuses it and the termios fallback does too.
  auto not_tty = make_unit("/dev/null");
  EXPECT_EQ(run_op(io_, not_tty->async_next_sample(100ms)).error, Errc::open_failed);
  auto closed_port = make_unit("tcp://127.0.0.1:1");
  EXPECT_EQ(run_op(io_, closed_port->async_identify()).error, Errc::open_failed);
}

TEST_F(CompassSerial, StreamsSamplesThatMatchTheSimulatedTruth) {
  start(noise_free_config(2));
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  EXPECT_DOUBLE_EQ(sim_->rate_hz(), 10.0);
  std::optional<std::uint64_t> previous;
  for (int i = 0; i < 30; ++i) {
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error) << s.error.message();
    expect_matches_truth(s.value);
    EXPECT_FALSE(s.value.unit_heading_deg.has_value());  // no calibration stored yet
    if (previous) {
      EXPECT_EQ(s.value.sequence, *previous + 1);
    }
    previous = s.value.sequence;
  }
  EXPECT_EQ(unit->drop_counters().total(), 0U);
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(0)));
  EXPECT_DOUBLE_EQ(sim_->rate_hz(), 0.0);
}

TEST_F(CompassSerial, ASampleMeasuredBeforeAStallIsMeasuredAgainNotSentStale) {
  // The unit's thread stalls between measuring and sending (a preempted simulator at a time
  // scale is the table moving on meanwhile): the stale sample must not be sent.
  auto config = noise_free_config(4);
  config.link_path = compass::test::temp_link_path("stale-sample");
  const drivers::AxisAngles stalled{123.0, -41.0, 0.0};  // returned once, by the read that stalls
  std::atomic<int> reads{0};
  truth_.set({30.0, 10.0, 0.0});
  sim_ = std::make_unique<sim::SimCompass>(config, [&] {
    if (++reads != 5) return truth_.get();
    truth_.set({200.0, 20.0, 0.0});
    std::this_thread::sleep_for(20ms);
    return stalled;
  });
  sim_->start();
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  std::optional<std::uint64_t> previous;
  for (int i = 0; i < 12; ++i) {
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error) << s.error.message();
    EXPECT_FALSE(matches(s.value, stalled)) << "seq " << s.value.sequence << " was measured before the stall";
    if (previous) {
      EXPECT_EQ(s.value.sequence, *previous + 1);  // a sample measured again keeps its number
    }
    previous = s.value.sequence;
  }
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(0)));
  EXPECT_GE(reads.load(), 5);
}

TEST_F(CompassSerial, NoCorruptedSentenceEverReachesTheCaller) {
  auto config = noise_free_config(3);
  config.faults.garbage_rate = 0.5;
  config.faults.bad_checksum_rate = 0.25;
  config.faults.truncated_rate = 0.25;
  start(config);
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  int received = 0;
  drivers::AxisAngles before = truth_.get();
  bool changed = false;  // samples taken before the change may still be queued (a busy host)
  for (int i = 0; i < 150; ++i) {
    if (i % 50 == 0) {
      before = truth_.get();
      truth_.set({i * 2.3, -20.0 + i * 0.3, 0.0});
      changed = true;
    }
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error) << s.error.message();
    if (changed && !matches(s.value, truth_.get())) {
      EXPECT_TRUE(matches(s.value, before)) << "seq " << s.value.sequence << ": neither the old nor the new truth";
    } else {
      changed = false;  // from the first sample of the new truth on, every one has it
      expect_matches_truth(s.value);
    }
    ++received;
  }
  // Stop the stream: the ack comes after every sample sent before it.
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(0)));
  while (!run_op(io_, unit->async_next_sample(0ms)).error) ++received;

  const auto sent = sim_->counters();
  const auto drops = unit->drop_counters();
  ASSERT_EQ(sent.output_overruns, 0U);
  EXPECT_GT(sent.garbage_bursts, 20U);
  EXPECT_GT(sent.bad_checksums, 10U);
  EXPECT_GT(sent.truncated, 10U);
  EXPECT_EQ(static_cast<std::uint64_t>(received), sent.good_samples_sent);
  EXPECT_EQ(drops.bad_checksum, sent.bad_checksums);
  EXPECT_GE(drops.malformed, sent.truncated);
  EXPECT_LE(drops.malformed, sent.truncated + sent.garbage_bursts);
  EXPECT_EQ(drops.bad_field_count, 0U);
  EXPECT_EQ(drops.non_numeric, 0U);
}

TEST_F(CompassSerial, AbsurdValuesAreDroppedAndCountedNeverDelivered) {
  auto config = noise_free_config(9);
  config.faults.absurd_rate = 0.3;
  start(config);
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  int received = 0;
  for (int i = 0; i < 100; ++i) {
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error) << s.error.message();
    expect_matches_truth(s.value);
    ++received;
  }
  // Stop the stream: the ack comes after every sample sent before it.
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(0)));
  while (!run_op(io_, unit->async_next_sample(0ms)).error) ++received;
  const auto sent = sim_->counters();
  const auto drops = unit->drop_counters();
  ASSERT_EQ(sent.output_overruns, 0U);
  EXPECT_GT(sent.absurd_samples, 15U);
  EXPECT_EQ(static_cast<std::uint64_t>(received), sent.good_samples_sent);
  EXPECT_EQ(drops.implausible, sent.absurd_samples);
  EXPECT_EQ(drops.total(), drops.implausible);
}

TEST_F(CompassSerial, PlausibilityLimitsAreTheLinksToConfigure) {
  // A unit in a strong field: limits tighter than its readings drop every sample.
  start(noise_free_config(10));
  drivers::CompassLinkConfig link;
  link.port = sim_->port_path();
  link.reply_timeout = 300ms;
  link.plausibility.max_abs_mag_uT = 1.0;
  auto unit = drivers::make_compass_unit(io_.get_executor(), link);
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  ASSERT_TRUE(sim_->wait_for_samples(20, kPatient));
  EXPECT_EQ(run_op(io_, unit->async_next_sample(200ms)).error, Errc::timeout);
  EXPECT_GE(unit->drop_counters().implausible, 10U);
}

TEST_F(CompassSerial, CommandRepliesInterleaveWithSamplesWithoutLosingAny) {
  auto config = noise_free_config(4);
  config.time_scale = 20.0;  // 200 samples per wall second
  start(config);
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  auto first = run_op(io_, unit->async_next_sample(kPatient));
  ASSERT_FALSE(first.error);
  std::uint64_t last = first.value.sequence;
  for (int round = 0; round < 5; ++round) {
    ASSERT_FALSE(run_op(io_, unit->async_identify()).error);
    ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
    for (int i = 0; i < 20; ++i) {
      const auto s = run_op(io_, unit->async_next_sample(kPatient));
      ASSERT_FALSE(s.error);
      ASSERT_EQ(s.value.sequence, last + 1) << "a sample was lost around a command";
      last = s.value.sequence;
    }
  }
  EXPECT_EQ(unit->drop_counters().total(), 0U);
}

TEST_F(CompassSerial, SilenceTimesOutAndRecovers) {
  start(noise_free_config(5));
  auto unit = make_unit({}, 300ms);  // commands are to time out here
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  ASSERT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
  sim_->silence_for(0ms);  // until cleared
  run_op(io_, unit->async_discard_pending());
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_EQ(run_op(io_, unit->async_next_sample(250ms)).error, Errc::timeout);
  EXPECT_GE(std::chrono::steady_clock::now() - t0, 240ms);
  // A command is sent 1 + command_retries times, then times out.
  const auto commands_before = sim_->counters().commands_received;
  EXPECT_EQ(run_op(io_, unit->async_identify()).error, Errc::timeout);
  // the unit counts a command when it has read it, which a busy machine may delay
  const auto deadline = std::chrono::steady_clock::now() + kPatient;
  while (sim_->counters().commands_received - commands_before < 3 && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(5ms);
  }
  EXPECT_EQ(sim_->counters().commands_received - commands_before, 3U);
  EXPECT_TRUE(drivers::is_retryable(drivers::make_error_code(Errc::timeout)));
  sim_->clear_silence();
  EXPECT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
  EXPECT_FALSE(run_op(io_, unit->async_identify()).error);
}

TEST_F(CompassSerial, SilenceFromSampleNForADuration) {
  auto config = noise_free_config(6);  // not streaming until the driver sets the rate
  config.faults.silence_from_sample = 20;
  config.faults.silence_duration = 1500ms;
  start(config);
  auto unit = make_unit();
  const auto before_stream = std::chrono::steady_clock::now();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  // The first 20 samples, each waited for as long as a busy machine may need.
  std::vector<std::uint64_t> before_silence;
  while (before_silence.size() < 20) {
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error) << s.error.message() << " after " << before_silence.size() << " samples";
    ASSERT_LT(s.value.sequence, 20U) << "a 21st sample came before the silence";
    before_silence.push_back(s.value.sequence);
  }
  for (std::size_t i = 0; i < before_silence.size(); ++i) EXPECT_EQ(before_silence[i], i);
  // Then the unit is silent: the driver times out (unless this thread was stalled past the
  // silence, when the next sample is the resumed stream, checked below like any other).
  auto next = run_op(io_, unit->async_next_sample(300ms));
  if (next.error) {
    EXPECT_EQ(next.error, Errc::timeout);
    next = run_op(io_, unit->async_next_sample(kPatient));
  }
  ASSERT_FALSE(next.error) << "stream did not resume after the silence";
  EXPECT_GE(next.value.sequence, 20U) << "a sample from before the silence arrived late";
  // The 20th sample leaves no earlier than 19 periods (10 ms of wall time each at 10 sim Hz x
  // 10) after the rate was set, and the silence lasts 1500 ms of wall time from then: a lower
  // bound that a stalled machine can only make later.
  EXPECT_GE(next.value.host_time - before_stream, 1500ms + 190ms);
  EXPECT_TRUE(sim_->wait_for_samples(21, kPatient));
}

TEST_F(CompassSerial, DisconnectGivesConnectionLostThenReopenSucceeds) {
  auto config = noise_free_config(7);
  config.faults.disconnect_after_sentences = 25;
  config.faults.disconnect_downtime = 200ms;
  start(config);
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  std::error_code ec;
  int got = 0;
  while (got < 100 && !(ec = run_op(io_, unit->async_next_sample(kPatient)).error)) ++got;
  EXPECT_EQ(ec, Errc::connection_lost) << ec.message();
  EXPECT_TRUE(drivers::is_retryable(ec));
  // 25 sentences: the rate ack, then 24 samples; like a cable pulled mid-stream, bytes still
  // in flight when the unit goes away may be lost with it.
  EXPECT_GE(got, 20);
  EXPECT_LE(got, 24);
  EXPECT_EQ(run_op(io_, unit->async_identify()).error, Errc::connection_lost);

  ASSERT_FALSE(run_op(io_, unit->async_reopen())) << "reopen through the symlink";
  ASSERT_TRUE(sim_->wait_for_disconnects(1, kPatient));
  EXPECT_EQ(sim_->counters().disconnects, 1U);
  EXPECT_EQ(unit->link_description(), "termios " + sim_->pty_path());
  EXPECT_FALSE(run_op(io_, unit->async_identify()).error);
  const auto s = run_op(io_, unit->async_next_sample(kPatient));
  ASSERT_FALSE(s.error);
  expect_matches_truth(s.value);
}

TEST_F(CompassSerial, ReopenAfterDisconnectNowAndAfterSilence) {
  start(noise_free_config(8));
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  ASSERT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
  sim_->disconnect_now();
  std::error_code ec;
  while (!(ec = run_op(io_, unit->async_next_sample(kPatient)).error)) {
  }
  EXPECT_EQ(ec, Errc::connection_lost);
  ASSERT_FALSE(run_op(io_, unit->async_reopen()));
  EXPECT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
  // Reopening a silent unit works (the port is there) but it stays silent.
  sim_->silence_for(0ms);
  ASSERT_FALSE(run_op(io_, unit->async_reopen()));
  EXPECT_EQ(run_op(io_, unit->async_next_sample(200ms)).error, Errc::timeout);
  sim_->clear_silence();
  EXPECT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
}

TEST_F(CompassSerial, WrongIdentityIsReported) {
  auto config = noise_free_config(10);
  config.faults.wrong_serial = "SIM-9999";
  start(config);
  drivers::CompassLinkConfig link;
  link.port = sim_->port_path();
  link.expected_serial = "SIM-0001";
  auto unit = drivers::make_compass_unit(io_.get_executor(), link);
  const auto id = run_op(io_, unit->async_identify());
  EXPECT_EQ(id.error, Errc::identity_mismatch);
  EXPECT_EQ(id.value.serial, "SIM-9999");
  EXPECT_FALSE(drivers::is_retryable(id.error));
  sim_->set_wrong_serial(std::nullopt);
  EXPECT_FALSE(run_op(io_, unit->async_identify()).error);
}

TEST_F(CompassSerial, UnitErrorsAreRejected) {
  start(noise_free_config(11));
  auto unit = make_unit();
  EXPECT_EQ(run_op(io_, unit->async_read_calibration()).error, Errc::rejected);  // none stored
  EXPECT_EQ(run_op(io_, unit->async_set_rate(5000)), Errc::rejected);            // out of range
  EXPECT_EQ(run_op(io_, unit->async_set_rate(-1)), Errc::illegal_value);
  EXPECT_FALSE(drivers::is_retryable(drivers::make_error_code(Errc::rejected)));
  EXPECT_GE(sim_->counters().errors_sent, 2U);
}

TEST_F(CompassSerial, CalibrationWriteIsCrcCheckedAndReadBack) {
  auto config = noise_free_config(12);
  start(config);
  auto unit = make_unit();
  drivers::UnitCalibration cal;
  std::mt19937_64 rng(99);
  std::uniform_real_distribution<double> small(-0.05, 0.05);
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) {
      cal.mag_matrix[3 * r + c] = (r == c ? 1.0 : 0.0) + small(rng);
      cal.accel_matrix[3 * r + c] = r > c ? 0.0 : (r == c ? 1.0 : 0.0) + small(rng) / 10;
    }
    cal.mag_offset_uT[r] = 40.0 * small(rng) * 20;
    cal.accel_offset_mps2[r] = small(rng);
  }
  ASSERT_FALSE(run_op(io_, unit->async_write_calibration(cal)));
  const auto stored = sim_->stored_calibration();
  ASSERT_TRUE(stored.has_value());
  EXPECT_EQ(stored->crc32, drivers::protocol::calibration_crc32(cal));
  const auto sent = drivers::protocol::calibration_to_numbers(drivers::protocol::calibration_as_sent(cal));
  for (std::size_t i = 0; i < sent.size(); ++i) EXPECT_EQ(stored->numbers[i], sent[i]) << i;

  const auto back = run_op(io_, unit->async_read_calibration());
  ASSERT_FALSE(back.error);
  EXPECT_EQ(drivers::protocol::calibration_to_numbers(back.value), sent);

  // The unit now reports a heading computed with the stored calibration.
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  const auto s = run_op(io_, unit->async_next_sample(kPatient));
  ASSERT_FALSE(s.error);
  EXPECT_TRUE(s.value.unit_heading_deg.has_value());
}

TEST_F(CompassSerial, CalibrationCrcMismatchOrBadReadBackFailsVerification) {
  auto config = noise_free_config(13);
  config.faults.wrong_calibration_crc = true;
  start(config);
  auto unit = make_unit();
  drivers::UnitCalibration cal;
  cal.mag_matrix = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  cal.accel_matrix = cal.mag_matrix;
  const auto commands_before = sim_->counters().commands_received;
  EXPECT_EQ(run_op(io_, unit->async_write_calibration(cal)), Errc::verify_failed);
  EXPECT_EQ(sim_->counters().commands_received - commands_before, 3U) << "written 1 + retries times";

  auto faults = sim_->faults();
  faults.wrong_calibration_crc = false;
  faults.corrupt_stored_calibration = true;
  sim_->set_faults(faults);
  EXPECT_EQ(run_op(io_, unit->async_write_calibration(cal)), Errc::verify_failed);
  faults.corrupt_stored_calibration = false;
  sim_->set_faults(faults);
  EXPECT_FALSE(run_op(io_, unit->async_write_calibration(cal)));
}

TEST_F(CompassSerial, CommandsSurviveCorruptedReplies) {
  auto config = noise_free_config(14);
  config.faults.bad_checksum_rate = 0.3;
  config.faults.corrupt_replies = true;
  start(config);
  drivers::CompassLinkConfig link;
  link.port = sim_->port_path();
  link.reply_timeout = 500ms;
  link.command_retries = 10;  // 0.3^11 ~ 2e-6: a command failing every attempt is negligible
  auto unit = drivers::make_compass_unit(io_.get_executor(), link);
  for (int i = 0; i < 10; ++i) {
    const auto id = run_op(io_, unit->async_identify());
    const auto d = unit->drop_counters();
    const auto c = sim_->counters();
    ASSERT_FALSE(id.error) << i << " " << id.error.message() << " drops: cs " << d.bad_checksum << " mal " << d.malformed
                           << " unexp " << d.unexpected << " sim: cmds " << c.commands_received << " sent "
                           << c.sentences_sent << " bad " << c.bad_checksums;
  }
  EXPECT_GT(unit->drop_counters().bad_checksum, 0U);
}

TEST_F(CompassSerial, DiscardPendingDropsEverythingSentBefore) {
  auto config = noise_free_config(15);
  config.time_scale = 20.0;
  start(config);
  auto unit = make_unit();
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  for (int round = 0; round < 3; ++round) {
    // Let samples pile up, partly in the driver's queue, partly in the pty.
    ASSERT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
    const auto pile = sim_->counters().samples_sent + 40;
    ASSERT_TRUE(sim_->wait_for_samples(pile, kPatient));
    const auto sent_before = sim_->counters().samples_sent;
    run_op(io_, unit->async_discard_pending());
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error);
    EXPECT_GE(s.value.sequence, sent_before) << "a sample from before the discard came through";
  }
}

TEST_F(CompassSerial, WorksThroughATcpSerialDeviceServer) {
  start(noise_free_config(16));
  compass::test::PtyTcpForwarder server(sim_->port_path());
  auto unit = make_unit(server.url());
  const auto id = run_op(io_, unit->async_identify());
  ASSERT_FALSE(id.error) << id.error.message();
  EXPECT_EQ(id.value.serial, "SIM-0001");
  EXPECT_EQ(unit->link_description(), "tcp 127.0.0.1:" + std::to_string(server.port()));
  ASSERT_FALSE(run_op(io_, unit->async_set_rate(10)));
  for (int i = 0; i < 20; ++i) {
    const auto s = run_op(io_, unit->async_next_sample(kPatient));
    ASSERT_FALSE(s.error);
    expect_matches_truth(s.value);
  }
  drivers::UnitCalibration cal;
  cal.mag_matrix = {1.01, 0.02, 0, 0, 0.99, 0, 0, 0, 1};
  cal.accel_matrix = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  cal.mag_offset_uT = {10.5, -3.25, 7};
  EXPECT_FALSE(run_op(io_, unit->async_write_calibration(cal)));

  // Discard drains what the socket holds. The unit falls silent and the device server passes
  // on every byte it sent, until all of it is in the driver's socket (acknowledged: the driver
  // is not reading meanwhile); nothing sent before the discard may come after it.
  ASSERT_TRUE(sim_->wait_for_samples(sim_->counters().samples_sent + 20, kPatient));
  sim_->silence_for(0ms);
  const auto deadline = std::chrono::steady_clock::now() + kPatient;
  while ((server.bytes_to_client() < sim_->counters().bytes_written || server.unacknowledged_bytes() > 0) &&
         std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(5ms);
  }
  ASSERT_EQ(server.bytes_to_client(), sim_->counters().bytes_written);
  ASSERT_EQ(server.unacknowledged_bytes(), 0);
  const auto sent_before = sim_->counters().samples_sent;
  run_op(io_, unit->async_discard_pending());
  sim_->clear_silence();
  const auto after = run_op(io_, unit->async_next_sample(kPatient));
  ASSERT_FALSE(after.error);
  EXPECT_GE(after.value.sequence, sent_before) << "a sample from before the discard came through";

  // The device server drops the connection: connection_lost, then a reconnect works.
  server.drop_client();
  std::error_code ec;
  while (!(ec = run_op(io_, unit->async_next_sample(kPatient)).error)) {
  }
  EXPECT_EQ(ec, Errc::connection_lost);
  ASSERT_FALSE(run_op(io_, unit->async_reopen()));
  EXPECT_FALSE(run_op(io_, unit->async_identify()).error);
  EXPECT_EQ(server.connections(), 2);
  EXPECT_FALSE(run_op(io_, unit->async_next_sample(kPatient)).error);
}

TEST(SerialPorts, ListingNeverFailsAndNamesEveryPort) {
  const auto ports = drivers::list_serial_ports();
  for (const auto& p : ports) {
    EXPECT_FALSE(p.name.empty());
    EXPECT_FALSE(p.transport.empty());
    if (p.transport != "usb") {
      EXPECT_EQ(p.usb_vendor_id, -1);
    }
  }
}
