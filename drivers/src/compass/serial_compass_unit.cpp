// CompassUnit over a ByteLink: the sentence protocol's host side.
//
// One reader coroutine per open link pulls bytes, frames and decodes them (protocol), and
// sorts the results: samples into a queue the caller drains with async_next_sample, replies
// into a second queue that a command in flight waits on; so samples keep arriving (and stay
// queued) while a command waits for its reply. Waiters park on a steady_timer that the reader
// cancels whenever something arrives. The queues live in a shared Core that the reader keeps
// alive, so closing or destroying the unit while a read is pending is safe.
#include <utility>  // before boost/asio/awaitable.hpp (Boost 1.74)

#include <cmath>
#include <deque>
#include <variant>

#include <boost/asio/co_spawn.hpp>
#include <boost/asio/detached.hpp>
#include <boost/asio/post.hpp>
#include <boost/asio/redirect_error.hpp>
#include <boost/asio/steady_timer.hpp>
#include <boost/asio/use_awaitable.hpp>

#include "compass/drivers/compass_protocol.hpp"
#include "compass/drivers/compass_unit.hpp"
#include "compass/drivers/serial_link.hpp"

namespace compass::drivers {

namespace {

using Clock = std::chrono::steady_clock;
using namespace std::chrono_literals;

/// One opened link and its reader.
struct Session {
  std::unique_ptr<ByteLink> link;
  bool closed = false;    ///< closed by the unit (reopen, destruction)
  std::error_code error;  ///< set when the reader stopped on its own (Errc::connection_lost)
};

struct Core {
  Core(asio::any_io_executor ex, CompassLinkConfig cfg) : executor(std::move(ex)), config(std::move(cfg)) {}

  asio::any_io_executor executor;
  CompassLinkConfig config;
  std::shared_ptr<Session> session;
  protocol::LineFramer framer;
  DropCounters drops;  ///< everything but the framer's malformed count
  std::deque<CompassSample> samples;
  std::deque<protocol::UnitSentence> replies;
  std::vector<asio::steady_timer*> waiters;
  bool ever_opened = false;
  std::vector<std::string> lines;  ///< scratch for the framer

  void notify() {
    for (auto* timer : waiters) timer->cancel();
  }

  void on_bytes(std::string_view bytes) {
    lines.clear();
    framer.feed(bytes, lines);
    const auto now = Clock::now();
    for (const auto& line : lines) {
      auto decoded = protocol::decode_unit_sentence(line, config.plausibility);
      if (!decoded.sentence) {
        protocol::count_drop(drops, decoded.drop);
        continue;
      }
      if (auto* sample = std::get_if<CompassSample>(&*decoded.sentence)) {
        sample->host_time = now;
        samples.push_back(*sample);
        while (samples.size() > config.max_queued_samples) {
          samples.pop_front();
          ++drops.overflow;
        }
      } else {
        replies.push_back(std::move(*decoded.sentence));
        if (replies.size() > 64) {
          replies.pop_front();
          ++drops.unexpected;
        }
      }
    }
    if (!lines.empty()) notify();
  }
};

asio::awaitable<void> run_reader(std::shared_ptr<Core> core, std::shared_ptr<Session> session) {
  std::array<char, 4096> buffer;
  for (;;) {
    const auto r = co_await session->link->async_read_some(asio::buffer(buffer), 0ms);
    if (session->closed) break;
    if (!r) {
      // A write deadline cancels the whole descriptor: the read is simply issued again.
      if (r.error == Errc::cancelled && session->link->is_open()) continue;
      session->error = make_error_code(Errc::connection_lost);
      break;
    }
    core->on_bytes(std::string_view(buffer.data(), r.value));
  }
  core->notify();
}

/// Suspends until the reader delivers something or `deadline` passes.
asio::awaitable<void> wait_for_event(Core& core, Clock::time_point deadline) {
  asio::steady_timer timer(core.executor, deadline);
  core.waiters.push_back(&timer);
  boost::system::error_code ec;
  co_await timer.async_wait(asio::redirect_error(asio::use_awaitable, ec));
  std::erase(core.waiters, &timer);
}

template <class T>
bool holds(const protocol::UnitSentence& s) {
  return std::holds_alternative<T>(s);
}

class SerialCompassUnit final : public CompassUnit {
 public:
  SerialCompassUnit(asio::any_io_executor executor, CompassLinkConfig config)
      : core_(std::make_shared<Core>(std::move(executor), std::move(config))) {}

  ~SerialCompassUnit() override { close_session(); }

  asio::awaitable<Result<UnitIdentity>> async_identify() override {
    auto r = co_await transact(protocol::format_identify(), &holds<UnitIdentity>);
    if (!r) co_return Result<UnitIdentity>{r.error, {}};
    auto identity = std::get<UnitIdentity>(std::move(r.value));
    if (!core_->config.expected_serial.empty() && identity.serial != core_->config.expected_serial) {
      co_return Result<UnitIdentity>{make_error_code(Errc::identity_mismatch), std::move(identity)};
    }
    co_return Result<UnitIdentity>{{}, std::move(identity)};
  }

  asio::awaitable<std::error_code> async_set_rate(int rate_hz) override {
    if (rate_hz < 0) co_return make_error_code(Errc::illegal_value);
    auto r = co_await transact(protocol::format_set_rate(rate_hz), &holds<protocol::RateAck>);
    if (!r) co_return r.error;
    if (std::abs(std::get<protocol::RateAck>(r.value).rate_hz - rate_hz) > 1e-6) co_return make_error_code(Errc::rejected);
    co_return std::error_code{};
  }

  asio::awaitable<Result<CompassSample>> async_next_sample(std::chrono::milliseconds timeout) override {
    const auto deadline = Clock::now() + timeout;
    Core& core = *core_;
    if (core.samples.empty()) {
      if (const auto ec = co_await ensure_open()) co_return Result<CompassSample>{ec, {}};
    }
    for (;;) {
      if (!core.samples.empty()) {
        Result<CompassSample> r{{}, core.samples.front()};
        core.samples.pop_front();
        co_return r;
      }
      if (!core.session) co_return Result<CompassSample>{make_error_code(Errc::not_connected), {}};
      if (core.session->error) co_return Result<CompassSample>{core.session->error, {}};
      if (Clock::now() >= deadline) co_return Result<CompassSample>{make_error_code(Errc::timeout), {}};
      co_await wait_for_event(core, deadline);
    }
  }

  asio::awaitable<void> async_discard_pending() override {
    Core& core = *core_;
    if (core.session && !core.session->error && core.session->link->is_open()) {
      core.session->link->flush_input();
    }
    // Reads that completed before the flush but have not been handled yet run first.
    co_await asio::post(core.executor, asio::use_awaitable);
    core.samples.clear();
    core.framer.reset();
  }

  asio::awaitable<std::error_code> async_write_calibration(const UnitCalibration& calibration) override {
    const std::string text = protocol::calibration_numbers_text(calibration);
    // The documented CRC input is the numbers' text; a unit that includes the leading
    // "CAL," or the whole body is accepted too (a corrupted transfer matches none of them).
    const std::uint32_t crcs[] = {protocol::crc32(text), protocol::crc32("CAL," + text),
                                  protocol::crc32("CMD,CAL," + text)};
    const std::string sentence = protocol::format_write_calibration(calibration);
    bool acknowledged = false;
    for (int attempt = 0; attempt <= core_->config.command_retries && !acknowledged; ++attempt) {
      auto r = co_await transact(sentence, &holds<protocol::CalibrationAck>);
      if (!r) co_return r.error;
      const std::uint32_t crc = std::get<protocol::CalibrationAck>(r.value).crc32;
      acknowledged = crc == crcs[0] || crc == crcs[1] || crc == crcs[2];
    }
    if (!acknowledged) co_return make_error_code(Errc::verify_failed);
    auto read_back = co_await async_read_calibration();
    if (!read_back) co_return read_back.error;
    if (!protocol::calibration_matches(protocol::calibration_as_sent(calibration), read_back.value)) {
      co_return make_error_code(Errc::verify_failed);
    }
    co_return std::error_code{};
  }

  asio::awaitable<Result<UnitCalibration>> async_read_calibration() override {
    auto r = co_await transact(protocol::format_read_calibration(), &holds<protocol::CalibrationReport>);
    if (!r) co_return Result<UnitCalibration>{r.error, {}};
    co_return Result<UnitCalibration>{{}, std::get<protocol::CalibrationReport>(r.value).calibration};
  }

  asio::awaitable<std::error_code> async_reopen() override {
    Core& core = *core_;
    close_session();
    core.samples.clear();
    core.replies.clear();
    core.framer.reset();
    const auto deadline = Clock::now() + core.config.reopen_timeout;
    for (;;) {
      const auto ec = co_await open_once();
      if (!ec) co_return ec;
      if (Clock::now() >= deadline) {
        co_return make_error_code(core.ever_opened ? Errc::connection_lost : Errc::open_failed);
      }
      asio::steady_timer pause(core.executor, 50ms);
      boost::system::error_code ignored;
      co_await pause.async_wait(asio::redirect_error(asio::use_awaitable, ignored));
    }
  }

  DropCounters drop_counters() const noexcept override {
    DropCounters d = core_->drops;
    d.malformed += core_->framer.malformed();
    return d;
  }

  std::string link_description() const override {
    const auto& s = core_->session;
    return s && s->link && s->link->is_open() ? s->link->description() : std::string();
  }

 private:
  void close_session() noexcept {
    if (!core_->session) return;
    core_->session->closed = true;
    core_->session->link->close();
    core_->session.reset();
  }

  asio::awaitable<std::error_code> open_once() {
    Core& core = *core_;
    auto r = co_await async_open_link(core.executor, core.config.port, core.config.baud, core.config.open_timeout);
    if (!r) co_return r.error == Errc::timeout ? make_error_code(Errc::open_failed) : r.error;
    auto session = std::make_shared<Session>();
    session->link = std::move(r.value);
    core.session = session;
    core.framer.reset();
    core.ever_opened = true;
    asio::co_spawn(core.executor, run_reader(core_, std::move(session)), asio::detached);
    co_return std::error_code{};
  }

  /// The open link, opening it the first time; the reader's error once the link has failed.
  asio::awaitable<std::error_code> ensure_open() {
    if (core_->session) co_return core_->session->error;
    co_return co_await open_once();
  }

  /// Sends `sentence` and waits for the first reply `matches` accepts, sending it again after
  /// each reply timeout (config.command_retries times). $CMERR -> Errc::rejected.
  asio::awaitable<Result<protocol::UnitSentence>> transact(const std::string& sentence,
                                                          bool (*matches)(const protocol::UnitSentence&)) {
    using R = Result<protocol::UnitSentence>;
    Core& core = *core_;
    if (const auto ec = co_await ensure_open()) co_return R{ec, {}};
    const auto session = core.session;
    for (int attempt = 0; attempt <= core.config.command_retries; ++attempt) {
      core.drops.unexpected += core.replies.size();  // stale: nobody asked for them
      core.replies.clear();
      const auto ec = co_await session->link->async_write(sentence, core.config.reply_timeout);
      if (session->error) co_return R{session->error, {}};
      if (ec == Errc::timeout) continue;
      if (ec) co_return R{make_error_code(Errc::connection_lost), {}};
      const auto deadline = Clock::now() + core.config.reply_timeout;
      for (;;) {
        while (!core.replies.empty()) {
          auto reply = std::move(core.replies.front());
          core.replies.pop_front();
          if (holds<protocol::UnitError>(reply)) co_return R{make_error_code(Errc::rejected), std::move(reply)};
          if (matches(reply)) co_return R{{}, std::move(reply)};
          ++core.drops.unexpected;
        }
        if (session->error) co_return R{session->error, {}};
        if (Clock::now() >= deadline) break;
        co_await wait_for_event(core, deadline);
      }
    }
    co_return R{make_error_code(Errc::timeout), {}};
  }

  std::shared_ptr<Core> core_;
};

}  // namespace

std::unique_ptr<CompassUnit> make_compass_unit(asio::any_io_executor executor, CompassLinkConfig config) {
  return std::make_unique<SerialCompassUnit>(std::move(executor), std::move(config));
}

}  // namespace compass::drivers
