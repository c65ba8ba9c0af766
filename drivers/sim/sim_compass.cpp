// The simulated compass unit (sim_compass.hpp): one thread owns the pty master, synthesises
// $CMPS samples on a sim-time schedule, answers $CMD sentences and injects the configured
// faults. Shared state (faults, counters, calibration, rate, paths) sits behind one mutex; the
// thread sleeps in poll() on the master and a wake-up pipe.
#include "compass/drivers/sim/sim_compass.hpp"

#include <fcntl.h>
#include <poll.h>
#include <termios.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <mutex>
#include <numbers>
#include <optional>
#include <random>
#include <stdexcept>
#include <system_error>
#include <thread>
#include <variant>

#include "compass/calib/heading.hpp"
#include "compass/drivers/compass_protocol.hpp"

namespace compass::drivers::sim {

namespace {

using Clock = std::chrono::steady_clock;

constexpr double kMaxRateHz = 1000.0;

}  // namespace

struct SimCompass::Impl {
  Impl(SimCompassConfig cfg, TrueAnglesAgo angles)
      : config(std::move(cfg)),
        true_table_angles(std::move(angles)),
        faults(config.faults),
        rate_hz(config.rate_hz),
        noise_rng(config.seed),
        fault_rng(config.seed ^ 0x9E3779B97F4A7C15ULL) {}

  ~Impl() { stop(); }

  // ---- configuration (immutable after construction) ----
  const SimCompassConfig config;
  const TrueAnglesAgo true_table_angles;

  /// Held while a sentence is sent: silence_for() waits on it, so that nothing is sent once it
  /// has returned. Taken before `mutex`, never while holding it.
  std::mutex emit_mutex;
  // ---- shared, guarded by mutex ----
  mutable std::mutex mutex;
  mutable std::condition_variable changed;
  SimCompassFaults faults;
  SimCompassCounters counters;
  std::string pty_path;
  std::optional<SimStoredCalibration> calibration;
  double rate_hz;
  bool silent_forever = false;
  Clock::time_point silent_until{};
  bool silence_triggered = false;
  bool disconnect_requested = false;
  bool pty_open = false;

  // ---- the simulator thread only ----
  std::thread thread;
  std::atomic<bool> stop_requested{false};
  int master = -1;
  int slave = -1;
  int wake_read = -1;
  int wake_write = -1;
  std::mt19937_64 noise_rng;
  std::mt19937_64 fault_rng;
  protocol::LineFramer framer;
  std::uint64_t sequence = 0;
  std::uint64_t absurd_turn = 0;
  std::uint64_t sentences_since_open = 0;
  std::uint64_t generation = 0;  ///< +1 for every pty opened
  Clock::time_point wall_start{};

  double sim_seconds() const {
    return std::chrono::duration<double>(Clock::now() - wall_start).count() * config.time_scale;
  }

  void wake() const {
    if (wake_write >= 0) {
      const char byte = 1;
      [[maybe_unused]] const auto n = ::write(wake_write, &byte, 1);
    }
  }

  void start() {
    if (thread.joinable()) return;
    int fds[2];
    if (::pipe2(fds, O_CLOEXEC | O_NONBLOCK) != 0) throw std::system_error(errno, std::generic_category(), "pipe");
    wake_read = fds[0];
    wake_write = fds[1];
    open_pty();  // throws
    wall_start = Clock::now();
    stop_requested = false;
    thread = std::thread([this] { run(); });
  }

  void stop() {
    if (thread.joinable()) {
      stop_requested = true;
      wake();
      thread.join();
    }
    close_pty();
    if (!config.link_path.empty()) ::unlink(config.link_path.c_str());
    for (int* fd : {&wake_read, &wake_write}) {
      if (*fd >= 0) ::close(*fd);
      *fd = -1;
    }
  }

  void open_pty() {
    const int m = ::posix_openpt(O_RDWR | O_NOCTTY | O_CLOEXEC);
    if (m < 0) throw std::system_error(errno, std::generic_category(), "posix_openpt");
    char name[128];
    if (::grantpt(m) != 0 || ::unlockpt(m) != 0 || ::ptsname_r(m, name, sizeof name) != 0) {
      const int e = errno;
      ::close(m);
      throw std::system_error(e, std::generic_category(), "pty setup");
    }
    // The simulator keeps a slave descriptor of its own: it puts the line in raw mode (no echo,
    // no CR/LF translation) and keeps the master from seeing a hang-up whenever the host
    // closes its side.
    const int s = ::open(name, O_RDWR | O_NOCTTY | O_CLOEXEC);
    termios tio{};
    if (s < 0 || ::tcgetattr(s, &tio) != 0) {
      const int e = errno;
      if (s >= 0) ::close(s);
      ::close(m);
      throw std::system_error(e, std::generic_category(), "pty slave");
    }
    ::cfmakeraw(&tio);
    ::cfsetispeed(&tio, B115200);
    ::cfsetospeed(&tio, B115200);
    ::tcsetattr(s, TCSANOW, &tio);
    ::fcntl(m, F_SETFL, ::fcntl(m, F_GETFL) | O_NONBLOCK);
    master = m;
    slave = s;
    if (!config.link_path.empty()) {
      const std::string temporary = config.link_path + ".new";
      ::unlink(temporary.c_str());
      if (::symlink(name, temporary.c_str()) != 0 || ::rename(temporary.c_str(), config.link_path.c_str()) != 0) {
        const int e = errno;
        close_pty();
        throw std::system_error(e, std::generic_category(), "symlink " + config.link_path);
      }
    }
    framer.reset();
    sentences_since_open = 0;
    ++generation;
    {
      std::lock_guard lock(mutex);
      pty_path = name;
      pty_open = true;
    }
    changed.notify_all();
  }

  void close_pty() {
    for (int* fd : {&master, &slave}) {
      if (*fd >= 0) ::close(*fd);
      *fd = -1;
    }
    std::lock_guard lock(mutex);
    pty_open = false;
  }

  void disconnect() {
    close_pty();
    // The port is gone, and so is its stable name (as /dev/serial/by-id links vanish with a
    // USB device): nobody opens a stale /dev/pts/N that may meanwhile belong to another pty.
    if (!config.link_path.empty()) ::unlink(config.link_path.c_str());
    SimCompassFaults f;
    {
      std::lock_guard lock(mutex);
      disconnect_requested = false;
      f = faults;
    }
    // The port is away for the downtime; stop() still interrupts it.
    pollfd p{wake_read, POLLIN, 0};
    const auto until = Clock::now() + f.disconnect_downtime;
    while (!stop_requested && Clock::now() < until) {
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(until - Clock::now()).count();
      ::poll(&p, 1, static_cast<int>(std::max<long long>(left, 1)));
      drain_wake();
    }
    if (stop_requested) return;
    try {
      open_pty();
    } catch (const std::exception&) {
      return;  // no pty: the unit stays disconnected
    }
    {
      std::lock_guard lock(mutex);
      ++counters.disconnects;
    }
    changed.notify_all();
  }

  void drain_wake() const {
    char buffer[64];
    while (::read(wake_read, buffer, sizeof buffer) > 0) {
    }
  }

  bool silent_now() {
    std::lock_guard lock(mutex);
    return silent_forever || Clock::now() < silent_until;
  }

  bool chance(double rate) {
    if (rate <= 0.0) return false;
    return std::uniform_real_distribution<double>(0.0, 1.0)(fault_rng) < rate;
  }

  bool disconnect_pending() {
    std::lock_guard lock(mutex);
    return disconnect_requested;
  }

  void write_bytes(const std::string& bytes) {
    std::size_t done = 0;
    while (done < bytes.size() && master >= 0) {
      const ssize_t n = ::write(master, bytes.data() + done, bytes.size() - done);
      if (n > 0) {
        done += static_cast<std::size_t>(n);
      } else if (n < 0 && errno == EINTR) {
        continue;
      } else if (n < 0 && errno == EAGAIN && config.wait_for_reader && !stop_requested && !silent_now() &&
                 !disconnect_pending()) {
        pollfd p{master, POLLOUT, 0};  // flow control: wait until the host has read
        ::poll(&p, 1, 100);
      } else {
        break;  // nobody is reading: a unit's UART does not wait either
      }
    }
    std::lock_guard lock(mutex);
    counters.bytes_written += done;
    counters.output_overruns += bytes.size() - done;
  }

  /// Sends one framed sentence, with the faults that apply to it.
  /// A sample measured at `measured_at` whose sentence would leave later than kFreshness after
  /// it (this thread was preempted, or waited for the lock) is not sent: false, and the caller
  /// measures again. At a time scale of 50 a 4 ms stall is 200 ms of table motion, so a sample
  /// measured on the move would otherwise reach a host that has seen the table settle since.
  static constexpr auto kFreshness = std::chrono::microseconds(200);
  bool emit(std::string sentence, bool is_sample, bool absurd = false,
            std::optional<Clock::time_point> measured_at = std::nullopt) {
    std::unique_lock emitting(emit_mutex);
    if (master < 0 || silent_now()) return true;
    SimCompassFaults f;
    {
      std::lock_guard lock(mutex);
      f = faults;
    }
    const bool corruptible = is_sample || f.corrupt_replies;
    std::string out;
    bool garbage = false, bad_checksum = false, truncated = false;
    if (corruptible && chance(f.garbage_rate)) {
      garbage = true;
      const int length = std::uniform_int_distribution<int>(1, 24)(fault_rng);
      for (int i = 0; i < length; ++i) {
        char c;
        do {
          c = static_cast<char>(std::uniform_int_distribution<int>(0, 255)(fault_rng));
        } while (c == '$' || c == '*');  // never the start of a sentence or of a checksum
        out += c;
      }
    }
    if (corruptible && chance(f.bad_checksum_rate)) {
      bad_checksum = true;
      const std::size_t star = sentence.rfind('*');
      const int wrong = std::stoi(sentence.substr(star + 1, 2), nullptr, 16) ^
                        std::uniform_int_distribution<int>(1, 255)(fault_rng);
      static constexpr char kHex[] = "0123456789ABCDEF";
      sentence[star + 1] = kHex[(wrong >> 4) & 0xF];
      sentence[star + 2] = kHex[wrong & 0xF];
    } else if (corruptible && chance(f.truncated_rate)) {
      truncated = true;
      const std::size_t cut =
          std::uniform_int_distribution<std::size_t>(1, sentence.size() - 3)(fault_rng);  // no terminator
      sentence.resize(cut);
    }
    out += sentence;
    if (measured_at && Clock::now() - *measured_at > kFreshness) return false;
    write_bytes(out);
    bool go_away = false;
    {
      std::lock_guard lock(mutex);
      ++counters.sentences_sent;
      counters.garbage_bursts += garbage;
      counters.bad_checksums += bad_checksum;
      counters.truncated += truncated;
      if (is_sample) {
        ++counters.samples_sent;
        counters.absurd_samples += absurd;
        if (!bad_checksum && !truncated && !absurd) ++counters.good_samples_sent;
        if (faults.silence_from_sample && !silence_triggered && counters.samples_sent >= *faults.silence_from_sample) {
          silence_triggered = true;
          if (faults.silence_duration.count() > 0) {
            silent_until = Clock::now() + faults.silence_duration;
          } else {
            silent_forever = true;
          }
        }
      }
      ++sentences_since_open;
      if (faults.disconnect_after_sentences && sentences_since_open >= *faults.disconnect_after_sentences) {
        faults.disconnect_after_sentences.reset();  // one shot
        go_away = true;
      }
    }
    emitting.unlock();
    changed.notify_all();
    if (go_away) disconnect();
    return true;
  }

  void send_sample(double sim_time_s) {
    // Measured and sent at once, like a unit; a try that went stale is measured again.
    for (int attempt = 0;; ++attempt) {
      const auto measured_at = Clock::now();
      if (try_send_sample(sim_time_s, attempt < kSampleAttempts ? std::optional(measured_at) : std::nullopt)) return;
    }
  }
  static constexpr int kSampleAttempts = 50;

  /// False when the sample went stale before it left (nothing was sent).
  bool try_send_sample(double sim_time_s, std::optional<Clock::time_point> measured_at) {
    AxisAngles table;
    try {
      table = true_table_angles ? true_table_angles(std::chrono::duration<double>(config.latency_ms / 1000.0))
                                : AxisAngles{};
    } catch (...) {
      return true;  // no truth, no sample
    }
    const calib::Attitude truth{calib::wrap_deg_360(table.heading_deg + config.north_offset_deg), table.pitch_deg,
                                table.roll_deg};
    const auto& t = config.temperature;
    const double temperature_c =
        t.period_s > 0.0 ? t.base_c + t.amplitude_c * std::sin(2.0 * std::numbers::pi * sim_time_s / t.period_s)
                         : t.base_c;
    const calib::RawReading raw = calib::simulate_reading(config.errors, config.field, truth, &noise_rng, temperature_c);
    CompassSample s;
    s.sequence = sequence;
    s.device_time_ms = static_cast<std::uint64_t>(std::llround(sim_time_s * 1000.0));
    s.mag_raw_uT = {raw.mag_uT.x(), raw.mag_uT.y(), raw.mag_uT.z()};
    s.accel_raw_mps2 = {raw.accel_mps2.x(), raw.accel_mps2.y(), raw.accel_mps2.z()};
    s.temperature_c = temperature_c;
    std::optional<SimStoredCalibration> cal;
    {
      std::lock_guard lock(mutex);
      cal = calibration;
    }
    if (cal) {
      const auto c = protocol::calibration_from_numbers([&] {
        std::array<double, protocol::kCalibrationNumbers> n{};
        std::copy(std::begin(cal->numbers), std::end(cal->numbers), n.begin());
        return n;
      }());
      const Eigen::Matrix3d q = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(c.mag_matrix.data());
      const Eigen::Matrix3d u = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(c.accel_matrix.data());
      const Eigen::Vector3d b(c.mag_offset_uT[0], c.mag_offset_uT[1], c.mag_offset_uT[2]);
      const Eigen::Vector3d ba(c.accel_offset_mps2[0], c.accel_offset_mps2[1], c.accel_offset_mps2[2]);
      s.unit_heading_deg = calib::tilt_compensated_heading_deg(q * (raw.mag_uT - b), u * (raw.accel_mps2 - ba));
    }
    bool absurd = false;
    {
      double rate = 0.0;
      {
        std::lock_guard lock(mutex);
        rate = faults.absurd_rate;
      }
      if (chance(rate)) {  // the quantity in turn, each axis in turn
        absurd = true;
        const std::uint64_t turn = absurd_turn++;
        const std::size_t axis = (turn / 3) % 3;
        switch (turn % 3) {
          case 0: s.mag_raw_uT[axis] = 1e30; break;
          case 1: s.accel_raw_mps2[axis] = -1e30; break;
          default: s.temperature_c = 1e300; break;
        }
      }
    }
    if (!emit(protocol::format_sample(s), true, absurd, measured_at)) return false;
    ++sequence;
    return true;
  }

  void on_command(const std::string& line) {
    {
      std::lock_guard lock(mutex);
      ++counters.commands_received;
    }
    if (silent_now()) return;
    const auto decoded = protocol::decode_host_command(line);
    if (!decoded.command) {
      {
        std::lock_guard lock(mutex);
        ++counters.errors_sent;
      }
      emit(protocol::format_error(decoded.error.empty() ? protocol::to_string(decoded.drop) : decoded.error), false);
      return;
    }
    std::visit([this](const auto& command) { answer(command); }, *decoded.command);
  }

  void answer(const protocol::IdentifyCommand&) {
    std::string serial;
    {
      std::lock_guard lock(mutex);
      serial = faults.wrong_serial.value_or(config.serial);
    }
    emit(protocol::format_identity({serial, config.model, config.firmware}), false);
  }

  void answer(const protocol::SetRateCommand& command) {
    if (command.rate_hz > kMaxRateHz) {
      {
        std::lock_guard lock(mutex);
        ++counters.errors_sent;
      }
      emit(protocol::format_error("rate out of range"), false);
      return;
    }
    {
      std::lock_guard lock(mutex);
      rate_hz = command.rate_hz;
    }
    emit(protocol::format_rate_ack(command.rate_hz), false);
  }

  void answer(const protocol::WriteCalibrationCommand& command) {
    SimStoredCalibration stored;
    std::copy(command.numbers.begin(), command.numbers.end(), std::begin(stored.numbers));
    stored.crc32 = protocol::crc32(command.numbers_text);
    std::uint32_t acknowledged = stored.crc32;
    {
      std::lock_guard lock(mutex);
      if (faults.corrupt_stored_calibration) stored.numbers[0] = stored.numbers[0] * 1.001 + 0.001;
      if (faults.wrong_calibration_crc) acknowledged ^= 0x00010000U;
      calibration = stored;
    }
    emit(protocol::format_calibration_ack(acknowledged), false);
  }

  void answer(const protocol::ReadCalibrationCommand&) {
    std::optional<SimStoredCalibration> cal;
    {
      std::lock_guard lock(mutex);
      cal = calibration;
    }
    if (!cal) {
      {
        std::lock_guard lock(mutex);
        ++counters.errors_sent;
      }
      emit(protocol::format_error("no calibration stored"), false);
      return;
    }
    std::array<double, protocol::kCalibrationNumbers> n{};
    std::copy(std::begin(cal->numbers), std::end(cal->numbers), n.begin());
    emit(protocol::format_calibration_report(n, 17), false);
  }

  void read_commands() {
    char buffer[1024];
    for (;;) {
      const ssize_t n = ::read(master, buffer, sizeof buffer);
      if (n <= 0) return;
      std::vector<std::string> lines;
      framer.feed(std::string_view(buffer, static_cast<std::size_t>(n)), lines);
      const std::uint64_t opened = generation;
      for (const auto& line : lines) {
        on_command(line);
        if (generation != opened || master < 0) return;  // a disconnect fired while answering
      }
    }
  }

  void run() {
    double current_rate = -1.0;
    double next_sample_s = 0.0;
    while (!stop_requested) {
      bool go_away = false;
      double rate = 0.0;
      {
        std::lock_guard lock(mutex);
        go_away = disconnect_requested;
        rate = rate_hz;
      }
      if (go_away) {
        disconnect();
        continue;
      }
      const double now_s = sim_seconds();
      if (rate != current_rate) {
        current_rate = rate;
        next_sample_s = now_s;
      }
      if (rate > 0.0 && now_s >= next_sample_s) {
        send_sample(next_sample_s);
        next_sample_s += 1.0 / rate;
        if (now_s - next_sample_s > 1.0) next_sample_s = now_s;  // fell behind: skip, don't burst
        continue;
      }
      int timeout_ms = 100;
      if (rate > 0.0) {
        const double wall_s = (next_sample_s - now_s) / config.time_scale;
        timeout_ms = static_cast<int>(std::clamp(std::ceil(wall_s * 1000.0), 0.0, 100.0));
      }
      pollfd fds[2] = {{master, POLLIN, 0}, {wake_read, POLLIN, 0}};
      const int ready = ::poll(fds, master >= 0 ? 2 : 1, timeout_ms);
      if (ready <= 0) continue;
      if (fds[1].revents) drain_wake();
      if (master >= 0 && (fds[0].revents & POLLIN)) read_commands();
    }
  }
};

SimCompass::SimCompass(SimCompassConfig config, TrueAnglesAgo true_table_angles_ago)
    : impl_(std::make_unique<Impl>(std::move(config), std::move(true_table_angles_ago))) {
  if (!(impl_->config.time_scale > 0.0)) throw std::invalid_argument("SimCompass: time_scale must be > 0");
  if (!(impl_->config.rate_hz >= 0.0)) throw std::invalid_argument("SimCompass: rate_hz must be >= 0");
  if (impl_->config.latency_ms < 0) throw std::invalid_argument("SimCompass: latency_ms must be >= 0");
}

SimCompass::SimCompass(SimCompassConfig config, std::function<AxisAngles()> true_table_angles)
    : SimCompass(std::move(config), [angles = std::move(true_table_angles)](std::chrono::duration<double>) {
        return angles ? angles() : AxisAngles{};
      }) {
  if (impl_->config.latency_ms > 0)
    throw std::invalid_argument("SimCompass: latency_ms needs the true angles of the past (a TrueAnglesAgo)");
}

SimCompass::~SimCompass() = default;

void SimCompass::start() { impl_->start(); }
void SimCompass::stop() { impl_->stop(); }

std::string SimCompass::pty_path() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->pty_path;
}

std::string SimCompass::port_path() const {
  return impl_->config.link_path.empty() ? pty_path() : impl_->config.link_path;
}

const SimCompassConfig& SimCompass::config() const noexcept { return impl_->config; }

void SimCompass::set_faults(const SimCompassFaults& faults) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults = faults;
  impl_->silence_triggered = false;
}

SimCompassFaults SimCompass::faults() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->faults;
}

void SimCompass::set_garbage_rate(double rate) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.garbage_rate = rate;
}

void SimCompass::set_bad_checksum_rate(double rate) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.bad_checksum_rate = rate;
}

void SimCompass::set_truncated_rate(double rate) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.truncated_rate = rate;
}

void SimCompass::silence_for(std::chrono::milliseconds duration) {
  {
    std::lock_guard lock(impl_->mutex);
    if (duration.count() > 0) {
      impl_->silent_until = Clock::now() + duration;
    } else {
      impl_->silent_forever = true;
    }
  }
  // a sentence being sent finishes (or is cut short, if it waits for the reader) first
  std::lock_guard emitting(impl_->emit_mutex);
}

void SimCompass::clear_silence() {
  std::lock_guard lock(impl_->mutex);
  impl_->silent_forever = false;
  impl_->silent_until = {};
}

void SimCompass::disconnect_now() {
  {
    std::lock_guard lock(impl_->mutex);
    impl_->disconnect_requested = true;
  }
  impl_->wake();
}

void SimCompass::set_wrong_serial(std::optional<std::string> serial) {
  std::lock_guard lock(impl_->mutex);
  impl_->faults.wrong_serial = std::move(serial);
}

SimCompassCounters SimCompass::counters() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->counters;
}

std::optional<SimStoredCalibration> SimCompass::stored_calibration() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->calibration;
}

double SimCompass::rate_hz() const {
  std::lock_guard lock(impl_->mutex);
  return impl_->rate_hz;
}

bool SimCompass::streaming() const {
  std::lock_guard lock(impl_->mutex);
  const bool silent = impl_->silent_forever || Clock::now() < impl_->silent_until;
  return impl_->pty_open && !silent && impl_->rate_hz > 0.0;
}

bool SimCompass::wait_for_samples(std::uint64_t count, std::chrono::milliseconds timeout) const {
  std::unique_lock lock(impl_->mutex);
  return impl_->changed.wait_for(lock, timeout, [&] { return impl_->counters.samples_sent >= count; });
}

bool SimCompass::wait_for_disconnects(std::uint64_t count, std::chrono::milliseconds timeout) const {
  std::unique_lock lock(impl_->mutex);
  return impl_->changed.wait_for(lock, timeout,
                                 [&] { return impl_->counters.disconnects >= count && impl_->pty_open; });
}

}  // namespace compass::drivers::sim
