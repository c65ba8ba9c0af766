// The line service's sync thread: station stores -> Replicator -> line store (line_sync.hpp).
#include "serve/line_sync.hpp"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <atomic>
#include <condition_variable>
#include <iostream>
#include <mutex>
#include <thread>

#include <fmt/format.h>

#include "compass/db/error.hpp"
#include "compass/db/pg/replicator.hpp"
#include "compass/db/run_store.hpp"

namespace compass::rig {

using Json = nlohmann::json;

namespace {

/// Below the stations' thread: on a busy machine a sync pass takes the time a station leaves.
constexpr int kSyncNice = 10;

std::int64_t utc_now_ms() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::string one_line(std::string text) {
  for (char& c : text)
    if (c == '\n' || c == '\r') c = ' ';
  while (!text.empty() && text.back() == ' ') text.pop_back();
  return text;
}

}  // namespace

Json LineSyncStatus::to_json() const {
  Json stores_json = Json::array();
  for (const auto& s : stores)
    stores_json.push_back(Json{{"path", s.path.string()},
                               {"store_id", s.store_id.empty() ? Json(nullptr) : Json(s.store_id)},
                               {"in_line_store", s.in_line_store},
                               {"waiting", s.waiting},
                               {"error", s.error.empty() ? Json(nullptr) : Json(s.error)}});
  Json last = nullptr;
  if (last_copied)
    last = Json{{"station", last_copied->station_id},
                {"unit", last_copied->unit},
                {"run_id", last_copied->run_id},
                {"line_run_id", last_copied->line_run_id},
                {"samples", last_copied->samples}};
  return Json{{"enabled", true},
              {"state", state},
              {"message", message},
              {"runs_copied", runs_copied},
              {"samples_copied", samples_copied},
              {"failures", failures},
              {"retry_in_s", retry_in_s ? Json(*retry_in_s) : Json(nullptr)},
              {"last_success_utc_ms", last_success_utc_ms ? Json(*last_success_utc_ms) : Json(nullptr)},
              {"last_copied", last},
              {"stores", stores_json}};
}

struct LineSync::Shared {
  std::string conninfo;
  Options options;
  mutable std::mutex mutex;
  std::condition_variable wake;
  bool kicked = true;
  bool stopping = false;
  bool exited = false;
  std::atomic<bool> stop_flag{false};
  LineSyncStatus status;
  std::string logged;  ///< the state last logged ("" before the first pass)
  std::thread thread;

  void log(const std::string& line) const {
    if (options.log) {
      options.log(line);
    } else {
      std::cerr << "compass-rig serve: line sync: " << line << std::endl;
    }
  }
  void changed() { ++status.generation; }
  void run();
};

void LineSync::Shared::run() {
  // Per-thread on Linux; the replicator's reader thread inherits it. Failing to lower it is harmless.
  (void)::setpriority(PRIO_PROCESS, static_cast<id_t>(::syscall(SYS_gettid)), kSyncNice);
  db::pg::Replicator replicator(conninfo);
  Backoff backoff(options.retry);
  auto next_pass = SteadyClock::now();
  bool failing = false;
  for (;;) {
    {
      std::unique_lock lock(mutex);
      // While failing, a kick waits for the backoff: a burst of finished runs is not a burst of attempts.
      wake.wait_until(lock, next_pass, [&] { return stopping || (kicked && !failing); });
      if (stopping) break;
      kicked = false;
      if (status.state == "idle") {
        status.state = "syncing";
        changed();
      }
    }
    std::string failure;
    bool retryable = true;
    std::size_t copied_this_pass = 0, already_there = 0;
    for (std::size_t i = 0; i < status.stores.size() && !stop_flag.load(); ++i) {
      std::filesystem::path path;
      {
        std::lock_guard lock(mutex);
        path = status.stores[i].path;
      }
      db::pg::Replicator::Options opts;
      opts.stop = &stop_flag;
      opts.on_copied = [&](const db::pg::CopiedRun& r) {
        std::lock_guard lock(mutex);
        ++status.runs_copied;
        ++copied_this_pass;
        status.samples_copied += r.samples;
        status.last_copied = LineSyncStatus::Copied{r.station_id, r.unit_serial, r.run_id, r.line_run_id,
                                                    static_cast<std::int64_t>(r.samples)};
        ++status.stores[i].in_line_store;
        changed();
      };
      try {
        const db::pg::SyncReport report = replicator.sync_once(path, opts);
        std::lock_guard lock(mutex);
        auto& s = status.stores[i];
        s.store_id = report.store_id;
        s.in_line_store = report.already_there + report.copied.size();
        s.waiting = report.waiting.size();
        s.error.clear();
        already_there += report.already_there;
        changed();
      } catch (const db::pg::PgError& e) {
        // The line store's trouble concerns every store: the pass ends here.
        failure = one_line(e.what());
        retryable = e.retryable();
        break;
      } catch (const std::exception& e) {
        // One station store that cannot be read: the others go on.
        const std::string what = one_line(e.what());
        std::lock_guard lock(mutex);
        if (status.stores[i].error != what) log(fmt::format("{}: {}", path.string(), what));
        status.stores[i].error = what;
        if (failure.empty()) {
          failure = what;
          retryable = true;
        }
        changed();
      }
    }
    std::lock_guard lock(mutex);
    if (stopping) break;
    const std::string before = logged;
    if (failure.empty()) {
      backoff.reset();
      failing = false;
      status.state = "idle";
      status.message.clear();
      status.failures = 0;
      status.retry_in_s.reset();
      status.last_success_utc_ms = utc_now_ms();
      next_pass = SteadyClock::now() + options.poll;
      if (before.empty())
        log(fmt::format("copying finished runs into the line store: {} run(s) copied, {} already there",
                        copied_this_pass, already_there));
      else if (before != "idle")
        log(fmt::format("the line store is reachable again: {} run(s) copied", copied_this_pass));
      logged = "idle";
    } else {
      backoff.failed();
      const auto delay = backoff.next_delay();
      failing = true;
      status.state = retryable ? "unreachable" : "error";
      status.message = failure;
      ++status.failures;
      status.retry_in_s = std::chrono::duration<double>(delay).count();
      next_pass = SteadyClock::now() + delay;
      if (before != status.state)
        log(fmt::format("{}; {}retrying with backoff, up to every {} s (the stations go on recording; runs are "
                        "copied once it is back)",
                        failure, retryable ? "" : "this needs fixing; ",
                        std::chrono::duration<double>(options.retry.max).count()));
      logged = status.state;
    }
    changed();
  }
  std::lock_guard lock(mutex);
  exited = true;
  wake.notify_all();
}

LineSync::LineSync(std::string conninfo, std::vector<std::filesystem::path> stores, Options options)
    : shared_(std::make_shared<Shared>()) {
  shared_->conninfo = std::move(conninfo);
  shared_->options = std::move(options);
  shared_->status.state = "syncing";  // the first pass starts at once
  for (auto& p : stores) shared_->status.stores.push_back(StoreSyncStatus{std::move(p), {}, 0, 0, {}});
  // The thread owns the shared state too: one left behind in a connection attempt outlives us.
  shared_->thread = std::thread([s = shared_] { s->run(); });
}

LineSync::~LineSync() { stop(); }

void LineSync::kick() {
  {
    std::lock_guard lock(shared_->mutex);
    shared_->kicked = true;
  }
  shared_->wake.notify_all();
}

LineSyncStatus LineSync::status() const {
  std::lock_guard lock(shared_->mutex);
  return shared_->status;
}

void LineSync::stop(std::chrono::milliseconds wait) {
  std::unique_lock lock(shared_->mutex);
  if (!shared_->thread.joinable()) return;
  shared_->stopping = true;
  shared_->stop_flag = true;
  shared_->wake.notify_all();
  const bool ended = shared_->wake.wait_for(lock, wait, [&] { return shared_->exited; });
  std::thread thread = std::move(shared_->thread);
  lock.unlock();
  if (ended) {
    thread.join();
  } else {
    shared_->log("a connection attempt to the line store is still under way; not waiting for it");
    thread.detach();
  }
}

}  // namespace compass::rig
