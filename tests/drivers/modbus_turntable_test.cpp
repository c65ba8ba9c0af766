// The Modbus turntable and encoder drivers against the simulated table over real loopback TCP:
// motion, the command mailbox, travel refusal, heartbeat, e-stop, and every injected
// communication fault mapped to the right error and recovered from.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <optional>
#include <string>
#include <thread>

#include "compass/drivers/register_codec.hpp"
#include "modbus_test_support.hpp"

namespace compass::drivers {
namespace {

using test::run;
using test::Station;
using namespace std::chrono_literals;

bool in_position(const TableStatus& s) { return s.in_position; }

TEST(ModbusTurntable, MovesToSetpointAndEncoderReadsItWithinQuantisation) {
  Station st(Station::stepped_world());  // "not yet in position" right after the move holds under any load
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());  // same port, unit 2

  const AxisAngles goal{123.456, -30.0, 0.0};
  ASSERT_FALSE(run(st.io, table->async_move_to(goal)));
  auto moving = run(st.io, table->async_read_status());
  ASSERT_TRUE(moving);
  EXPECT_FALSE(moving.value.in_position);
  EXPECT_EQ(moving.value.command_counter, 1);

  auto status = st.wait_status(*table, in_position);
  ASSERT_TRUE(status);
  ASSERT_TRUE(status.value.in_position);
  EXPECT_FALSE(status.value.moving);
  EXPECT_FALSE(status.value.fault);
  EXPECT_NEAR(status.value.motor.heading_deg, goal.heading_deg, 0.006);
  EXPECT_NEAR(status.value.motor.pitch_deg, goal.pitch_deg, 0.006);

  auto reading = run(st.io, encoder->async_read());
  ASSERT_TRUE(reading) << reading.error.message();
  const AxisAngles truth = st.world.true_angles();
  const double count_deg = 360.0 / kDefaultCountsPerRev;
  EXPECT_LE(std::abs(reading.value.angles.heading_deg - truth.heading_deg), count_deg);
  EXPECT_LE(std::abs(reading.value.angles.pitch_deg - truth.pitch_deg), count_deg);
  EXPECT_NEAR(reading.value.angles.heading_deg, goal.heading_deg, 0.006);
  EXPECT_NEAR(reading.value.angles.pitch_deg, -30.0, 0.006);  // mapped to (-180, 180]
  EXPECT_TRUE(reading.value.valid);
}

TEST(ModbusTurntable, HeadingTakesTheShortWayAcrossZero) {
  sim::SimWorldConfig w = Station::stepped_world();
  w.start_angles.heading_deg = 350.0;
  Station st(w);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  ASSERT_FALSE(run(st.io, table->async_move_to({370.0, 0.0, 0.0})));  // = 10 deg
  // the long way (340 deg) would spend many sim seconds between 20 and 340 deg; every 5 ms of
  // the way is looked at (the table turns at most 0.1 deg in that time)
  double farthest_from_zero = 0.0;
  while (!st.world.table_status().in_position && st.world.sim_time().count() < 60.0) {
    st.world.advance(5ms);
    const double h = st.world.true_angles().heading_deg;
    farthest_from_zero = std::max(farthest_from_zero, std::abs(wrap_deg_pm180(h)));
  }
  EXPECT_TRUE(st.world.table_status().in_position);
  EXPECT_GT(farthest_from_zero, 10.0);  // it did arrive, with its overshoot
  EXPECT_NEAR(st.world.true_angles().heading_deg, 10.0, 0.006);
  EXPECT_LT(farthest_from_zero, 10.5);  // 350 -> 0 -> 10, a little overshoot at most
}

TEST(ModbusTurntable, SetpointOutsideTravelIsRefusedBeforeAnythingIsSent) {
  Station st;
  TurntableConfig c = st.turntable_config();
  c.travel.pitch_min_deg = -45.0;
  c.travel.pitch_max_deg = 45.0;
  auto table = make_modbus_turntable(st.io.get_executor(), c);
  ASSERT_TRUE(run(st.io, table->async_read_status()));  // connected, so a write would show
  const auto before = st.server.counters();
  EXPECT_EQ(run(st.io, table->async_move_to({10.0, 46.0, 0.0})), Errc::out_of_travel);
  EXPECT_EQ(run(st.io, table->async_move_to({10.0, -45.5, 0.0})), Errc::out_of_travel);
  EXPECT_EQ(run(st.io, table->async_move_to({10.0, 0.0, 1.0})), Errc::out_of_travel);  // two-axis: roll 0
  EXPECT_EQ(run(st.io, table->async_move_to({std::nan(""), 0.0, 0.0})), Errc::out_of_travel);
  EXPECT_EQ(run(st.io, table->async_move_to({INFINITY, 0.0, 0.0})), Errc::out_of_travel);
  const auto after = st.server.counters();
  EXPECT_EQ(after.requests, before.requests);
  EXPECT_EQ(after.writes, before.writes);
  EXPECT_FALSE(is_retryable(make_error_code(Errc::out_of_travel)));
  // the edge of travel is inside
  EXPECT_FALSE(run(st.io, table->async_move_to({10.0, 45.0, 0.0})));
  EXPECT_EQ(st.server.counters().commands, 1u);
}

TEST(ModbusTurntable, TableRefusesOutOfRangeSetpointWithFaultOne) {
  // A controller whose travel is wider than the table's: the table latches fault 1.
  sim::SimWorldConfig w = Station::quiet_world();
  w.travel.pitch_min_deg = -30.0;
  w.travel.pitch_max_deg = 30.0;
  Station st(w);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  EXPECT_EQ(run(st.io, table->async_move_to({0.0, 60.0, 0.0})), Errc::device_fault);
  auto status = run(st.io, table->async_read_status());
  EXPECT_TRUE(status.value.fault);
  EXPECT_EQ(status.value.fault_code, TableFault::setpoint_out_of_range);
  EXPECT_FALSE(run(st.io, table->async_clear_fault()));
  EXPECT_FALSE(run(st.io, table->async_read_status()).value.fault);
}

bool eventually(const std::function<bool()>& done, std::chrono::milliseconds timeout = 30000ms) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (!done()) {
    if (std::chrono::steady_clock::now() > deadline) return false;
    std::this_thread::sleep_for(2ms);
  }
  return true;
}

TEST(ModbusTurntable, CommandIsWrittenOnlyIntoAFreeMailbox) {
  // A slow PLC cycle on the stepped clock: the table takes a command only when the test has
  // advanced 600 ms of sim time, so "not taken yet" holds however long the driver waits.
  sim::SimWorldConfig w = Station::stepped_world();
  w.command_latency_ms = 600;
  Station st(w);
  TurntableConfig c = st.turntable_config();
  c.command_timeout_ms = 100;
  auto table = make_modbus_turntable(st.io.get_executor(), c);

  EXPECT_EQ(run(st.io, table->async_move_to({20.0, 0.0, 0.0})), Errc::timeout);  // not taken in 100 ms
  EXPECT_EQ(st.server.counters().commands, 1u);
  EXPECT_EQ(st.world.commands_taken(), 0u);
  // the move still occupies the slot: the stop is held back, not written over it
  EXPECT_EQ(run(st.io, table->async_stop()), Errc::timeout);
  EXPECT_EQ(st.server.counters().commands, 1u);
  st.world.advance(600ms);
  EXPECT_EQ(st.world.commands_taken(), 1u);
  // the slot is free once the counter moved
  EXPECT_EQ(run(st.io, table->async_stop()), Errc::timeout);
  EXPECT_EQ(st.server.counters().commands, 2u);
  st.world.advance(600ms);
  EXPECT_EQ(st.world.commands_taken(), 2u);

  // A patient controller waits for the counter while the table's cycle comes round.
  TurntableConfig patient = st.turntable_config();
  patient.command_timeout_ms = 20000;
  auto table2 = make_modbus_turntable(st.io.get_executor(), patient);
  std::optional<std::error_code> homed;
  boost::asio::co_spawn(st.io, table2->async_home(), [&](std::exception_ptr e, std::error_code ec) {
    homed = e ? make_error_code(Errc::protocol_error) : ec;
  });
  st.io.restart();
  bool advanced = false;
  const auto deadline = std::chrono::steady_clock::now() + 60s;
  while (!homed && std::chrono::steady_clock::now() < deadline) {
    st.io.run_for(5ms);
    if (!advanced && st.server.counters().commands == 3u) {  // written: now the cycle comes round
      EXPECT_EQ(st.world.commands_taken(), 2u);
      st.world.advance(600ms);
      advanced = true;
    }
  }
  ASSERT_TRUE(homed.has_value());
  EXPECT_FALSE(*homed) << homed->message();
  EXPECT_EQ(st.world.commands_taken(), 3u);  // every command written was taken, none lost
  EXPECT_EQ(st.server.counters().commands, 3u);
}

TEST(ModbusTurntable, HeartbeatLossLatchesFaultFiveAndStopsTheTable) {
  // On the stepped clock the watchdog runs on sim time: no stall of the machine can starve the
  // heartbeat, and the timeout is checked to the millisecond from both sides.
  sim::SimWorldConfig w = Station::stepped_world();
  w.heartbeat_timeout_ms = 1000;  // the default is 2000; the rule is the same
  Station st(w);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  ASSERT_FALSE(run(st.io, table->async_heartbeat()));
  ASSERT_FALSE(run(st.io, table->async_move_to({180.0, 0.0, 0.0})));  // ~10 s of motion
  // keep the heartbeat for twice the timeout: no fault
  for (int i = 0; i < 20; ++i) {
    st.world.advance(100ms);
    ASSERT_FALSE(run(st.io, table->async_heartbeat()));
  }
  auto alive = run(st.io, table->async_read_status());
  EXPECT_FALSE(alive.value.fault);
  EXPECT_TRUE(alive.value.moving);
  // then the controller goes silent: nothing happens until the timeout has passed ...
  st.world.advance(990ms);
  auto not_yet = run(st.io, table->async_read_status());
  EXPECT_FALSE(not_yet.value.fault);
  EXPECT_FALSE(not_yet.value.heartbeat_lost);
  // ... and then the table trips
  st.world.advance(20ms);
  auto lost = run(st.io, table->async_read_status());
  ASSERT_TRUE(lost.value.heartbeat_lost);
  EXPECT_TRUE(lost.value.fault);
  EXPECT_EQ(lost.value.fault_code, TableFault::heartbeat_lost);
  auto stopped = st.wait_status(*table, [](const TableStatus& s) { return !s.moving; }, 5.0);
  EXPECT_FALSE(stopped.value.moving);
  EXPECT_FALSE(stopped.value.in_position);
  const double heading_stopped = st.world.true_angles().heading_deg;
  EXPECT_LT(heading_stopped, 90.0);  // far from 180: it stopped, it did not arrive
  // a move is refused while the fault is latched
  EXPECT_EQ(run(st.io, table->async_move_to({180.0, 0.0, 0.0})), Errc::device_fault);
  // clearing the fault recovers
  EXPECT_FALSE(run(st.io, table->async_clear_fault()));
  EXPECT_FALSE(run(st.io, table->async_read_status()).value.fault);
}

TEST(ModbusTurntable, WritingTheSameHeartbeatValueCountsAsLoss) {
  sim::SimWorldConfig w = Station::stepped_world();
  w.heartbeat_timeout_ms = 200;
  Station st(w);
  auto link = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  ASSERT_FALSE(run(st.io, link->async_heartbeat()));  // the driver's first value: 1
  sim::SimWorld& world = st.world;
  // a changing value every 40 ms keeps it alive ...
  for (std::uint16_t v = 2; v < 12; ++v) {
    world.advance(40ms);
    world.write_heartbeat(v);
  }
  EXPECT_FALSE(world.table_status().heartbeat_lost);
  // ... the same value written every 40 ms does not
  for (int i = 0; i < 10; ++i) {
    world.advance(40ms);
    world.write_heartbeat(11);
  }
  EXPECT_TRUE(world.table_status().heartbeat_lost);
}

TEST(ModbusTurntable, EstopIsReportedAndBlocksMotionUntilReleasedAndCleared) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  ASSERT_FALSE(run(st.io, table->async_move_to({90.0, 0.0, 0.0})));
  st.world.set_estop(true);
  auto status = run(st.io, table->async_read_status());
  ASSERT_TRUE(status);
  EXPECT_TRUE(status.value.estop);
  EXPECT_TRUE(status.value.fault);
  EXPECT_EQ(status.value.fault_code, TableFault::estop);
  EXPECT_FALSE(status.value.moving);  // stopped at once
  EXPECT_EQ(run(st.io, table->async_move_to({10.0, 0.0, 0.0})), Errc::device_fault);
  EXPECT_FALSE(run(st.io, table->async_clear_fault()));  // taken, but cannot clear while pressed
  EXPECT_TRUE(run(st.io, table->async_read_status()).value.fault);
  st.world.set_estop(false);
  EXPECT_TRUE(run(st.io, table->async_read_status()).value.fault);  // latched until cleared
  EXPECT_FALSE(run(st.io, table->async_clear_fault()));
  EXPECT_FALSE(run(st.io, table->async_move_to({10.0, 0.0, 0.0})));
  EXPECT_TRUE(st.wait_status(*table, in_position).value.in_position);
}

TEST(ModbusTurntable, StalledTableLatchesFollowingError) {
  Station st(Station::stepped_world());  // no motion between the test's steps
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  st.world.set_stall(true);
  ASSERT_FALSE(run(st.io, table->async_move_to({45.0, 10.0, 0.0})));
  auto status = st.wait_status(*table, [](const TableStatus& s) { return s.fault; });
  EXPECT_EQ(status.value.fault_code, TableFault::following_error);
  EXPECT_LT(st.world.true_angles().heading_deg, 1.0);
  // a small move short of the limit is caught too (the axis never gets there)
  st.world.set_stall(false);
  ASSERT_FALSE(run(st.io, table->async_clear_fault()));
  st.world.set_stall(true);
  ASSERT_FALSE(run(st.io, table->async_move_to({st.world.true_angles().heading_deg + 0.5, 0.0, 0.0})));
  status = st.wait_status(*table, [](const TableStatus& s) { return s.fault; });
  EXPECT_EQ(status.value.fault_code, TableFault::following_error);
}

TEST(ModbusTurntable, InjectedFollowingErrorIsReported) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  st.world.inject_following_error();
  auto status = run(st.io, table->async_read_status());
  EXPECT_TRUE(status.value.fault);
  EXPECT_EQ(status.value.fault_code, TableFault::following_error);
}

TEST(ModbusTurntable, MoveBeforeHomingIsRefusedThenHomingEnablesIt) {
  sim::SimWorldConfig w = Station::quiet_world();
  w.start_homed = false;
  w.start_angles = {200.0, 5.0, 0.0};
  Station st(w);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  EXPECT_FALSE(run(st.io, table->async_read_status()).value.homed);
  EXPECT_EQ(run(st.io, table->async_move_to({10.0, 0.0, 0.0})), Errc::device_fault);
  EXPECT_EQ(run(st.io, table->async_read_status()).value.fault_code, TableFault::not_homed);
  ASSERT_FALSE(run(st.io, table->async_clear_fault()));
  ASSERT_FALSE(run(st.io, table->async_home()));
  auto homed = st.wait_status(*table, [](const TableStatus& s) { return s.homed; });
  ASSERT_TRUE(homed.value.homed);
  EXPECT_NEAR(st.world.true_angles().pitch_deg, 0.0, 0.006);
  ASSERT_FALSE(run(st.io, table->async_move_to({10.0, 0.0, 0.0})));
  EXPECT_TRUE(st.wait_status(*table, in_position).value.in_position);
}

TEST(ModbusTurntable, MaxRateLimitsTheAxisSpeed) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  ASSERT_FALSE(run(st.io, table->async_set_max_rate(2.5)));
  const double t0 = st.world.sim_time().count();
  ASSERT_FALSE(run(st.io, table->async_move_to({10.0, 0.0, 0.0})));
  ASSERT_TRUE(st.wait_status(*table, in_position).value.in_position);
  EXPECT_GT(st.world.sim_time().count() - t0, 10.0 / 2.5);  // slower than 2.5 deg/s allows
  EXPECT_EQ(run(st.io, table->async_set_max_rate(-1.0)), Errc::illegal_value);
  EXPECT_EQ(run(st.io, table->async_set_max_rate(1e6)), Errc::illegal_value);
}

// ---- communication faults ----

TEST(ModbusFaults, NoReplyTimesOutAndTheNextRequestSucceeds) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  st.server.set_no_reply(1);
  const auto t0 = std::chrono::steady_clock::now();
  auto status = run(st.io, table->async_read_status());
  EXPECT_EQ(status.error, Errc::timeout);
  EXPECT_TRUE(is_retryable(status.error));
  EXPECT_GE(std::chrono::steady_clock::now() - t0, 290ms);  // the 300 ms response timeout
  EXPECT_TRUE(run(st.io, table->async_read_status()));
  EXPECT_EQ(st.server.counters().ignored, 1u);
}

TEST(ModbusFaults, NoReplyForADurationThenRecovers) {
  Station st;
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());
  st.server.set_no_reply_for(600ms);
  const auto t0 = std::chrono::steady_clock::now();
  EXPECT_EQ(run(st.io, encoder->async_read()).error, Errc::timeout);
  Result<EncoderReading> r;
  do {
    r = run(st.io, encoder->async_read());
  } while (r.error == Errc::timeout && std::chrono::steady_clock::now() - t0 < 5s);
  EXPECT_TRUE(r) << r.error.message();
  EXPECT_GE(std::chrono::steady_clock::now() - t0, 550ms);
}

TEST(ModbusFaults, LateReplyIsNeverTakenForTheNextAnswer) {
  // Margins of seconds both ways, which a busy machine does not use up: a reply 50 ms late is
  // within a 2 s timeout, one 3 s late is far beyond the 300 ms of the table checked after.
  Station st;
  TurntableConfig patient = st.turntable_config();
  patient.endpoint.response_timeout_ms = 2000;
  auto patient_table = make_modbus_turntable(st.io.get_executor(), patient);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());
  st.server.set_reply_delay(50ms);  // within the timeout
  EXPECT_TRUE(run(st.io, patient_table->async_read_status()));
  st.server.set_reply_delay(3000ms);  // beyond it
  EXPECT_EQ(run(st.io, table->async_read_status()).error, Errc::timeout);
  st.server.set_reply_delay(0ms);
  // the late status reply (9 registers) must not be read as the encoder's or the next status
  for (int i = 0; i < 5; ++i) {
    auto status = run(st.io, table->async_read_status());
    ASSERT_TRUE(status) << status.error.message();
    EXPECT_EQ(status.value.command_counter, 0);
  }
  EXPECT_TRUE(run(st.io, encoder->async_read()));
}

TEST(ModbusFaults, ExceptionCodesMapToTheirErrors) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  struct Case {
    std::uint8_t code;
    Errc expected;
    bool retryable;
  };
  for (const Case c : {Case{1, Errc::illegal_function, false}, Case{2, Errc::illegal_address, false},
                       Case{3, Errc::illegal_value, false}, Case{4, Errc::device_failure, false},
                       Case{5, Errc::busy, true}, Case{6, Errc::busy, true},
                       Case{10, Errc::gateway_failure, true}, Case{11, Errc::gateway_failure, true}}) {
    st.server.set_exception(c.code, 1);
    auto status = run(st.io, table->async_read_status());
    EXPECT_EQ(status.error, c.expected) << "exception " << int(c.code);
    EXPECT_EQ(is_retryable(status.error), c.retryable) << "exception " << int(c.code);
    EXPECT_TRUE(run(st.io, table->async_read_status())) << "after exception " << int(c.code);
  }
}

TEST(ModbusFaults, ExceptionOnOneRegisterHitsOnlyRequestsTouchingIt) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  st.server.set_exception_on_register(1, st.turntable_config().registers.heartbeat, 4);
  EXPECT_EQ(run(st.io, table->async_heartbeat()), Errc::device_failure);
  EXPECT_TRUE(run(st.io, table->async_read_status()));
  EXPECT_FALSE(run(st.io, table->async_move_to({1.0, 0.0, 0.0})));
  st.server.clear_faults();
  EXPECT_FALSE(run(st.io, table->async_heartbeat()));
  // an input register of the encoder
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());
  st.server.set_exception_on_register(2, 6, 2, sim::RegisterKind::input);
  EXPECT_EQ(run(st.io, encoder->async_read()).error, Errc::illegal_address);
  EXPECT_TRUE(run(st.io, table->async_read_status()));  // unit 1's input register 6 is fine
}

TEST(ModbusFaults, UnknownUnitIdGetsGatewayTargetFailed) {
  Station st;
  TurntableConfig c = st.turntable_config();
  c.endpoint.unit_id = 9;
  auto table = make_modbus_turntable(st.io.get_executor(), c);
  EXPECT_EQ(run(st.io, table->async_read_status()).error, Errc::gateway_failure);
}

TEST(ModbusFaults, DroppedConnectionIsReportedThenTheDriverReconnects) {
  Station st;
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());
  ASSERT_TRUE(run(st.io, table->async_read_status()));
  ASSERT_TRUE(run(st.io, encoder->async_read()));
  EXPECT_EQ(st.server.counters().connections_accepted, 2u);
  st.server.drop_connection_after(2);
  EXPECT_TRUE(run(st.io, table->async_read_status()));
  EXPECT_TRUE(run(st.io, encoder->async_read()));
  auto dropped = run(st.io, table->async_read_status());
  EXPECT_EQ(dropped.error, Errc::connection_lost);
  EXPECT_TRUE(is_retryable(dropped.error));
  EXPECT_TRUE(run(st.io, encoder->async_read()));  // the other connection is untouched
  auto again = run(st.io, table->async_read_status());
  EXPECT_TRUE(again) << again.error.message();
  EXPECT_EQ(st.server.counters().connections_accepted, 3u);
  EXPECT_EQ(st.server.counters().dropped_connections, 1u);
  // an explicit reconnect works as well
  EXPECT_FALSE(run(st.io, table->async_reconnect()));
  EXPECT_TRUE(run(st.io, table->async_read_status()));
}

TEST(ModbusFaults, ServerAbsentIsConnectionLostAndRecoversWhenItAppears) {
  sim::SimWorld world(Station::quiet_world());
  std::uint16_t port = 0;
  {
    sim::SimModbusServer probe({}, world);
    probe.start();
    port = probe.port();
  }  // closed again: nothing listens on `port` now
  boost::asio::io_context io;
  TurntableConfig c;
  c.endpoint.port = port;
  c.endpoint.response_timeout_ms = 200;
  auto table = make_modbus_turntable(io.get_executor(), c);
  auto status = run(io, table->async_read_status());
  EXPECT_EQ(status.error, Errc::connection_lost);
  sim::SimServerConfig sc;
  sc.port = port;
  sim::SimModbusServer server(sc, world);
  server.start();
  EXPECT_TRUE(run(io, table->async_read_status()));
}

TEST(ModbusEncoder, InvalidFlagIsReportedWithTheReading) {
  Station st;
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());
  st.world.set_encoder_invalid(true);
  auto r = run(st.io, encoder->async_read());
  EXPECT_EQ(r.error, Errc::invalid_reading);
  EXPECT_FALSE(is_retryable(r.error));
  EXPECT_FALSE(r.value.valid);
  st.world.set_encoder_invalid(false);
  st.world.set_encoder_battery_low(true);
  r = run(st.io, encoder->async_read());
  EXPECT_TRUE(r);
  EXPECT_TRUE(r.value.battery_low);
}

TEST(ModbusEncoder, ZeroOffsetsAndResolutionAreApplied) {
  sim::SimWorldConfig w = Station::quiet_world();
  w.encoder.counts_per_rev = 36000;
  w.encoder.zero_offset_deg = {12.5, -3.0, 0.0};  // how the encoder is mounted
  w.start_angles = {100.0, -20.0, 0.0};
  Station st(w);
  EncoderConfig c = st.encoder_config();
  c.counts_per_rev = 36000;
  c.zero_offset_deg = {12.5, -3.0, 0.0};
  auto encoder = make_modbus_encoder(st.io.get_executor(), c);
  auto r = run(st.io, encoder->async_read());
  ASSERT_TRUE(r);
  EXPECT_NEAR(r.value.angles.heading_deg, 100.0, 0.01);
  EXPECT_NEAR(r.value.angles.pitch_deg, -20.0, 0.01);
  // without the offsets the reading is off by them
  c.zero_offset_deg = {};
  auto raw = make_modbus_encoder(st.io.get_executor(), c);
  r = run(st.io, raw->async_read());
  EXPECT_NEAR(r.value.angles.heading_deg, 112.5, 0.01);
  EXPECT_NEAR(r.value.angles.pitch_deg, -23.0, 0.01);
}

TEST(ModbusTurntable, LowWordFirstAndMovedRegistersWorkEndToEnd) {
  sim::SimServerConfig sc;
  sc.turntable_registers.word_order = WordOrder::low_word_first;
  sc.turntable_registers.heading_setpoint = 100;
  sc.turntable_registers.pitch_setpoint = 110;
  sc.turntable_registers.roll_setpoint = 120;
  sc.turntable_registers.heading = 20;
  sc.encoder_registers.word_order = WordOrder::low_word_first;
  Station st(Station::quiet_world(), sc);
  auto table = make_modbus_turntable(st.io.get_executor(), st.turntable_config());
  auto encoder = make_modbus_encoder(st.io.get_executor(), st.encoder_config());
  ASSERT_FALSE(run(st.io, table->async_move_to({-25.0, -12.0, 0.0})));  // heading 335
  auto status = st.wait_status(*table, in_position);
  ASSERT_TRUE(status.value.in_position);
  EXPECT_NEAR(status.value.motor.heading_deg, 335.0, 0.006);
  EXPECT_NEAR(status.value.motor.pitch_deg, -12.0, 0.006);
  auto r = run(st.io, encoder->async_read());
  EXPECT_NEAR(r.value.angles.heading_deg, 335.0, 0.006);
  EXPECT_NEAR(r.value.angles.pitch_deg, -12.0, 0.006);
}

TEST(ModbusFactories, RefuseUnusableConfiguration) {
  boost::asio::io_context io;
  TurntableConfig c;
  c.endpoint.unit_id = 300;
  EXPECT_THROW(make_modbus_turntable(io.get_executor(), c), std::invalid_argument);
  c = {};
  c.endpoint.transport = ModbusTransport::rtu;
  EXPECT_THROW(make_modbus_turntable(io.get_executor(), c), std::invalid_argument);
  c.travel.pitch_min_deg = 10.0;
  c.travel.pitch_max_deg = -10.0;
  EXPECT_THROW(make_modbus_turntable(io.get_executor(), TurntableConfig{c}), std::invalid_argument);
  EncoderConfig e;
  e.counts_per_rev = 0;
  EXPECT_THROW(make_modbus_encoder(io.get_executor(), e), std::invalid_argument);
}

TEST(ModbusRtu, MissingDeviceIsOpenFailed) {
  boost::asio::io_context io;
  EncoderConfig e;
  e.endpoint.transport = ModbusTransport::rtu;
  e.endpoint.device = "/dev/does-not-exist-compass";
  auto encoder = make_modbus_encoder(io.get_executor(), e);
  auto r = run(io, encoder->async_read());
  EXPECT_EQ(r.error, Errc::open_failed);
  EXPECT_FALSE(is_retryable(r.error));
}

// ---- a third-party client: mbpoll ----

std::string capture(const std::string& command) {
  std::string out;
  if (FILE* p = ::popen(command.c_str(), "r")) {
    char buf[512];
    while (std::fgets(buf, sizeof buf, p) != nullptr) out += buf;
    ::pclose(p);
  }
  return out;
}

TEST(Mbpoll, DrivesTheSimulatedTable) {
  if (std::system("command -v mbpoll > /dev/null 2>&1") != 0) GTEST_SKIP() << "mbpoll is not installed";
  Station st;
  // -o 10: mbpoll waits up to 10 s for a reply, as long as a busy machine may need
  const std::string base = "mbpoll -m tcp -p " + std::to_string(st.server.port()) + " -0 -1 -o 10 ";
  // setpoints: heading 45.000, pitch -10.000 deg as int32, high word first (-B)
  capture(base + "-a 1 -t 4:int -B -r 0 127.0.0.1 -- 45000 -10000");
  capture(base + "-a 1 -t 4 -r 7 127.0.0.1 1");  // command 1: move
  EXPECT_TRUE(eventually([&] { return st.world.commands_taken() == 1; }));
  const auto deadline = std::chrono::steady_clock::now() + 20s;
  while (!st.world.table_status().in_position && std::chrono::steady_clock::now() < deadline) {
    std::this_thread::sleep_for(20ms);
  }
  const std::string status = capture(base + "-a 1 -t 3 -r 0 -c 3 127.0.0.1");
  EXPECT_NE(status.find("[0]: \t5"), std::string::npos) << status;  // homed + in position
  const std::string pos = capture(base + "-a 1 -t 3:int -B -r 3 -c 2 127.0.0.1");
  EXPECT_NE(pos.find("45000"), std::string::npos) << pos;
  EXPECT_NE(pos.find("-10000"), std::string::npos) << pos;
}

}  // namespace
}  // namespace compass::drivers
