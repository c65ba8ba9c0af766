// Sync: finished runs of a station store into the line store, one PostgreSQL transaction per
// run keyed by (store identity, run id), then the rows added to copied runs since (replays),
// keyed by (store identity, their own id). See compass/db/pg/replicator.hpp.
//
// A reader thread reads the next runs from the station store (its own read-only connection)
// while the current one is written, so the station store's reads and PostgreSQL's writes
// overlap. Positions and samples go in with binary COPY.
#include "compass/db/pg/replicator.hpp"

#include <bit>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <exception>
#include <map>
#include <mutex>
#include <set>
#include <thread>

#include <fmt/format.h>

#include "compass/db/run_record.hpp"
#include "line_store_impl.hpp"

namespace compass::db::pg {

using detail::Connection;
using detail::Params;
using detail::Result;

namespace {

/// PostgreSQL's binary COPY format: a header, then per row a field count and each field as a
/// length (-1: NULL) and its bytes in network order, then a trailer.
class BinaryCopy {
 public:
  BinaryCopy() {
    buf_.append("PGCOPY\n\377\r\n\0", 11);
    put<std::int32_t>(0);  // flags
    put<std::int32_t>(0);  // header extension length
  }
  void row(std::int16_t fields) { put(fields); }
  void i64(std::int64_t v) {
    put<std::int32_t>(8);
    put(v);
  }
  void i32(std::int32_t v) {
    put<std::int32_t>(4);
    put(v);
  }
  void f64(double v) {
    put<std::int32_t>(8);
    put(std::bit_cast<std::uint64_t>(v));
  }
  void opt_f64(const std::optional<double>& v) {
    if (v) f64(*v); else put<std::int32_t>(-1);
  }
  void text(std::string_view v) {
    put(static_cast<std::int32_t>(v.size()));
    buf_.append(v);
  }
  const std::string& finish() {
    put<std::int16_t>(-1);
    return buf_;
  }
  void reserve(std::size_t n) { buf_.reserve(n); }

 private:
  template <typename T>
  void put(T v) {
    unsigned char b[sizeof(T)];
    std::memcpy(b, &v, sizeof v);
    if constexpr (std::endian::native == std::endian::little)
      for (std::size_t i = 0; i < sizeof v / 2; ++i) std::swap(b[i], b[sizeof v - 1 - i]);
    buf_.append(reinterpret_cast<const char*>(b), sizeof v);
  }
  std::string buf_;
};

/// Runs read ahead from the station store on a thread of its own (bounded).
class Prefetch {
 public:
  Prefetch(const RunStore& store, std::vector<RunId> runs) : runs_(std::move(runs)) {
    if (runs_.empty()) return;
    reader_ = std::make_unique<RunStore>(store.open_reader());
    thread_ = std::thread([this] { read_all(); });
  }
  ~Prefetch() {
    {
      std::lock_guard lock(mutex_);
      quit_ = true;
    }
    changed_.notify_all();
    if (thread_.joinable()) thread_.join();
  }
  /// The next run's record, in order; rethrows what the reader met.
  RunRecord next() {
    std::unique_lock lock(mutex_);
    changed_.wait(lock, [&] { return !ready_.empty() || error_; });
    if (ready_.empty()) std::rethrow_exception(error_);
    RunRecord r = std::move(ready_.front());
    ready_.pop_front();
    changed_.notify_all();
    return r;
  }

 private:
  static constexpr std::size_t kAhead = 4;
  void read_all() {
    try {
      for (RunId id : runs_) {
        RunRecord r = read_run_record(*reader_, id);
        std::unique_lock lock(mutex_);
        changed_.wait(lock, [&] { return ready_.size() < kAhead || quit_; });
        if (quit_) return;
        ready_.push_back(std::move(r));
        changed_.notify_all();
      }
    } catch (...) {
      std::lock_guard lock(mutex_);
      error_ = std::current_exception();
      changed_.notify_all();
    }
  }
  std::vector<RunId> runs_;
  std::unique_ptr<RunStore> reader_;
  std::thread thread_;
  std::mutex mutex_;
  std::condition_variable changed_;
  std::deque<RunRecord> ready_;
  std::exception_ptr error_;
  bool quit_ = false;
};

std::string calibration_insert_sql() {
  std::string cols = "store_id, local_id, run_id, method, fit_status, " + detail::coefficient_list() +
                     ", lambda, quality_json, calibration_json, source, created_utc_ms";
  std::string vals;
  for (int n = 1; n <= 34; ++n) vals += (n > 1 ? ", $" : "$") + std::to_string(n);
  return "INSERT INTO calibrations (" + cols + ") VALUES (" + vals + ") ON CONFLICT (store_id, local_id) DO NOTHING";
}

// Each insert as a statement (name, SQL, parameters), run alone or in a pipeline.
const char* const kInsertCalibration = "insert_calibration";
const char* const kInsertCertificate = "insert_certificate";
const char* const kInsertEvent = "insert_event";

const char* calibration_sql() {
  static const std::string sql = calibration_insert_sql();
  return sql.c_str();
}

Params calibration_params(std::int64_t store, std::int64_t line_run, const Calibration& k) {
  Params p;
  p.integer(store).integer(k.id).integer(line_run).text(k.method).text(k.fit_status);
  for (double v : k.mag_matrix) p.real(v);
  for (double v : k.mag_offset_uT) p.real(v);
  for (double v : k.accel_matrix) p.real(v);
  for (double v : k.accel_offset_mps2) p.real(v);
  p.optional_real(k.lambda).text(k.quality_json).text(k.calibration_json).text(to_string(k.source)).integer(k.created_utc_ms);
  return p;
}

void insert_calibration(Connection& c, std::int64_t store, std::int64_t line_run, const Calibration& k) {
  c.prepared(kInsertCalibration, calibration_sql(), calibration_params(store, line_run, k));
}

// The calibration a certificate rests on by its natural key: copied with the run, or earlier.
constexpr const char* kCertificateSql =
             "INSERT INTO certificates (store_id, local_id, run_id, calibration_id, verdict, limit_deg, "
             "peak_error_deg, rms_error_deg, mean_error_deg, samples_sha256, detail_json, source, created_utc_ms, "
             "payload, signature, key_fingerprint, guard_band_deg, marginal) SELECT $1::bigint, $2::bigint, $3::bigint, "
             "k.id, $5::verdict, $6::float8, $7::float8, $8::float8, $9::float8, $10::text, $11::text, "
             "$12::record_source, $13::bigint, $14::text, $15::bytea, $16::text, $17::float8, $18::boolean "
             "FROM calibrations k WHERE k.store_id = $1::bigint AND "
             "k.local_id = $4::bigint "
             "ON CONFLICT (store_id, local_id) DO NOTHING";

Params certificate_params(std::int64_t store, std::int64_t line_run, const Certificate& k) {
  return Params()
                 .integer(store)
                 .integer(k.id)
                 .integer(line_run)
                 .integer(k.calibration_id)
                 .text(to_string(k.verdict))
                 .real(k.limit_deg)
                 .real(k.peak_error_deg)
                 .real(k.rms_error_deg)
                 .real(k.mean_error_deg)
                 .text(k.samples_sha256)
                 .text(k.detail_json)
                 .text(to_string(k.source))
                 .integer(k.created_utc_ms)
                 .optional_text(k.payload)
                 .optional_binary(k.signature)
                 .optional_text(k.key_fingerprint)
                 .optional_real(k.guard_band_deg)
                 .optional_text(k.guard_band_deg ? std::optional<std::string>(k.marginal ? "true" : "false")
                                                 : std::nullopt);
}

void insert_certificate(Connection& c, std::int64_t store, std::int64_t line_run, const Certificate& k) {
  c.prepared(kInsertCertificate, kCertificateSql, certificate_params(store, line_run, k));
}

constexpr const char* kEventSql =
    "INSERT INTO events (store_id, local_id, run_id, time_utc_ms, level, kind, detail) VALUES "
    "($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (store_id, local_id) DO NOTHING";

Params event_params(std::int64_t store, std::optional<std::int64_t> line_run, const Event& e) {
  return Params()
                 .integer(store)
                 .integer(e.id)
                 .optional_integer(line_run)
                 .integer(e.time_utc_ms)
                 .text(to_string(e.level))
                 .text(e.kind)
                 .text(e.detail);
}

void insert_event(Connection& c, std::int64_t store, std::optional<std::int64_t> line_run, const Event& e) {
  c.prepared(kInsertEvent, kEventSql, event_params(store, line_run, e));
}

/// Copies one run in one transaction; false if another sync committed it first.
bool copy_run(Connection& c, std::int64_t store, const RunRecord& r, CopiedRun& out) {
  std::size_t samples = 0, encoder_readings = 0;
  for (const auto& p : r.positions) {
    samples += p.samples.size();
    encoder_readings += p.encoder_readings.size();
  }
  // Three round trips in all: BEGIN with the run's row (one pipeline), the COPY streams, then
  // its calibrations, certificates, events and COMMIT (one pipeline).
  //
  // The commit does not wait for the server's WAL flush (synchronous_commit off, this
  // transaction only): the station store stays the journal, so a commit the server loses in a
  // crash (the last few hundred milliseconds of them) only means the run is not there, and the
  // next sync copies it again. PostgreSQL never loses part of a transaction, nor a commit while
  // keeping a later one.
  const Params none;
  std::vector<Connection::Statement> head{{nullptr, "BEGIN", &none},
                                          {nullptr, "SET LOCAL synchronous_commit = off", &none}};
  try {
    const Params station_params = Params().text(r.station.station_id).text(r.station.description);
    head.push_back({"upsert_station",
               "INSERT INTO stations (station_id, description) VALUES ($1, $2) ON CONFLICT (station_id) DO UPDATE "
               "SET description = excluded.description WHERE stations.description IS DISTINCT FROM "
               "excluded.description AND excluded.description <> ''",
               &station_params});
    const Params unit_params = Params()
                   .text(r.unit.serial)
                   .text(r.unit.model)
                   .text(r.unit.firmware)
                   .integer(r.unit.first_seen_utc_ms)
                   .integer(r.unit.last_seen_utc_ms);
    head.push_back({"upsert_unit",
               "INSERT INTO units (serial, model, firmware, first_seen_utc_ms, last_seen_utc_ms) VALUES "
               "($1, $2, $3, $4, $5) ON CONFLICT (serial) DO UPDATE SET "
               "model = CASE WHEN excluded.last_seen_utc_ms >= units.last_seen_utc_ms AND excluded.model <> '' "
               "THEN excluded.model ELSE units.model END, "
               "firmware = CASE WHEN excluded.last_seen_utc_ms >= units.last_seen_utc_ms AND excluded.firmware <> '' "
               "THEN excluded.firmware ELSE units.firmware END, "
               "first_seen_utc_ms = least(units.first_seen_utc_ms, excluded.first_seen_utc_ms), "
               "last_seen_utc_ms = greatest(units.last_seen_utc_ms, excluded.last_seen_utc_ms) "
               "WHERE excluded.last_seen_utc_ms > units.last_seen_utc_ms OR "
               "excluded.first_seen_utc_ms < units.first_seen_utc_ms",
               &unit_params});
    const Run& run = r.run;
    // The run's key decides: a concurrent sync of the same store waits here for the other's
    // transaction and then finds the run there.
    const Params run_params = Params()
            .integer(store)
            .integer(run.id)
            .text(run.unit_serial)
            .text(run.station_id)
            .text(to_string(run.state))
            .text(run.state_detail)
            .integer(run.started_utc_ms)
            .integer(run.ended_utc_ms.value_or(run.started_utc_ms))
            .text(run.software_version)
            .text(run.git_revision)
            .text(run.config_text)
            .text(run.config_sha256)
            .optional_text(run.operator_name.empty() ? std::nullopt : std::optional<std::string>(run.operator_name))
            .text(run.method)
            .real(run.north_offset_deg)
            .real(run.max_heading_error_deg)
            .integer(static_cast<std::int64_t>(r.positions.size()))
            .integer(static_cast<std::int64_t>(samples))
            .integer(now_utc_ms())
            .integer(static_cast<std::int64_t>(encoder_readings));
    head.push_back({
        "insert_run",
        "INSERT INTO runs (store_id, local_run_id, unit_serial, station_id, state, state_detail, started_utc_ms, "
        "ended_utc_ms, software_version, git_revision, config_text, config_sha256, operator_name, method, "
        "north_offset_deg, max_heading_error_deg, position_count, sample_count, synced_utc_ms, "
        "encoder_reading_count) VALUES "
        "($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20) "
        "ON CONFLICT (store_id, local_run_id) DO NOTHING RETURNING id",
        &run_params});
    const std::vector<Result> started = c.pipeline(head);
    const Result& id = started.back();
    if (id.rows() == 0) {
      c.exec("ROLLBACK");
      return false;
    }
    const std::int64_t line_run = id.integer(0, 0);
    {
      BinaryCopy copy;
      for (const auto& p : r.positions) {
        copy.row(12);
        copy.i64(line_run);
        copy.text(to_string(p.phase));
        copy.i32(p.index);
        for (double v : {p.commanded_heading_deg, p.commanded_pitch_deg, p.commanded_roll_deg, p.truth_heading_deg,
                         p.truth_pitch_deg, p.truth_roll_deg, p.settle_time_ms})
          copy.f64(v);
        copy.i64(p.recorded_utc_ms);
        copy.i32(static_cast<std::int32_t>(p.samples.size()));
      }
      c.copy_in("COPY positions (run_id, phase, idx, commanded_heading_deg, commanded_pitch_deg, commanded_roll_deg, "
                "truth_heading_deg, truth_pitch_deg, truth_roll_deg, settle_time_ms, recorded_utc_ms, sample_count) "
                "FROM STDIN (FORMAT binary)",
                copy.finish());
    }
    {
      BinaryCopy copy;
      copy.reserve(samples * 190 + 64);
      for (const auto& p : r.positions) {
        const char* phase = to_string(p.phase);
        std::int32_t ordinal = 0;
        for (const auto& s : p.samples) {
          copy.row(18);
          copy.i64(line_run);
          copy.text(phase);
          copy.i32(p.index);
          copy.i32(ordinal++);
          copy.i64(s.sequence);
          copy.i64(s.device_time_ms);
          copy.i64(s.host_monotonic_ns);
          for (double v : s.mag_raw_uT) copy.f64(v);
          for (double v : s.accel_raw_mps2) copy.f64(v);
          copy.f64(s.temperature_degC);
          copy.opt_f64(s.unit_heading_deg);
          for (std::size_t k = 0; k < 3; ++k)
            copy.opt_f64(s.truth_deg ? std::optional<double>((*s.truth_deg)[k]) : std::nullopt);
        }
      }
      if (samples > 0)
        c.copy_in("COPY samples (run_id, phase, idx, ordinal, sequence, device_time_ms, host_monotonic_ns, mag_x_ut, "
                  "mag_y_ut, mag_z_ut, accel_x_mps2, accel_y_mps2, accel_z_mps2, temperature_degc, unit_heading_deg, "
                  "truth_heading_deg, truth_pitch_deg, truth_roll_deg) FROM STDIN (FORMAT binary)",
                  copy.finish());
    }
    if (encoder_readings > 0) {  // a sweep run's rings
      BinaryCopy copy;
      copy.reserve(encoder_readings * 90 + 64);
      for (const auto& p : r.positions) {
        const char* phase = to_string(p.phase);
        std::int32_t ordinal = 0;
        for (const auto& e : p.encoder_readings) {
          copy.row(8);
          copy.i64(line_run);
          copy.text(phase);
          copy.i32(p.index);
          copy.i32(ordinal++);
          copy.i64(e.host_monotonic_ns);
          copy.f64(e.heading_deg);
          copy.f64(e.pitch_deg);
          copy.f64(e.roll_deg);
        }
      }
      c.copy_in("COPY encoder_readings (run_id, phase, idx, ordinal, host_monotonic_ns, heading_deg, pitch_deg, "
                "roll_deg) FROM STDIN (FORMAT binary)",
                copy.finish());
    }
    std::deque<Params> rows;  // stable addresses for the pipeline
    std::vector<Connection::Statement> tail;
    for (const auto& k : r.calibrations) {
      rows.push_back(calibration_params(store, line_run, k));
      tail.push_back({kInsertCalibration, calibration_sql(), &rows.back()});
    }
    for (const auto& k : r.certificates) {
      rows.push_back(certificate_params(store, line_run, k));
      tail.push_back({kInsertCertificate, kCertificateSql, &rows.back()});
    }
    for (const auto& e : r.events) {
      rows.push_back(event_params(store, line_run, e));
      tail.push_back({kInsertEvent, kEventSql, &rows.back()});
    }
    tail.push_back({nullptr, "COMMIT", &none});
    (void)c.pipeline(tail);
    out = CopiedRun{run.id, line_run, run.unit_serial, run.station_id, run.state, r.positions.size(), samples,
                    r.calibrations.size(), r.certificates.size(), r.events.size()};
    return true;
  } catch (...) {
    c.rollback_quietly();
    throw;
  }
}

/// Opens the station store for reading; an older store without an identity is migrated first
/// (the identity is what every copied row is keyed by).
RunStore open_station_store(const std::filesystem::path& path) {
  RunStore store = RunStore::open_read_only(path);
  if (!store.store_id().empty()) return store;
  try {
    RunStore::open(path);  // migrates, then closes
  } catch (const DbError& e) {
    throw DbError(e.kind(), std::string(e.what()) + " (schema version " + std::to_string(store.schema_version()) +
                                " has no store identity yet: it is added when the store is opened where it can be "
                                "written)");
  }
  return RunStore::open_read_only(path);
}

}  // namespace

Replicator::Replicator(std::string conninfo) : conninfo_(std::move(conninfo)) {}
Replicator::~Replicator() = default;

SyncReport Replicator::sync_once(const std::filesystem::path& path, const Options& options) {
  const auto t0 = std::chrono::steady_clock::now();
  SyncReport report;
  report.store = path;
  const RunStore store = open_station_store(path);
  report.store_id = store.store_id();
  if (!line_) line_ = std::make_unique<LineStore>(LineStore::connect(conninfo_, LineStore::Mode::read_write));
  try {
    Connection& c = line_->impl_->conn;
    const std::int64_t store_key =
        c.prepared("register_store",
                   "INSERT INTO stores (store_uuid, last_path, first_synced_utc_ms, last_synced_utc_ms) VALUES "
                   "($1::uuid, $2, $3, $3) ON CONFLICT (store_uuid) DO UPDATE SET last_path = excluded.last_path, "
                   "last_synced_utc_ms = excluded.last_synced_utc_ms RETURNING id",
                   Params().text(report.store_id).text(std::filesystem::absolute(path).string()).integer(now_utc_ms()))
            .integer(0, 0);

    // What the line store holds of this store already; a run of the same key must be the same
    // run (two stores sharing an identity, a copied file that went its own way, are refused).
    std::map<RunId, std::int64_t> present;  // local run id -> line run id
    {
      const Result r = c.query(
          "SELECT local_run_id, id, unit_serial, started_utc_ms FROM runs WHERE store_id = $1",
          Params().integer(store_key));
      std::map<RunId, std::pair<std::string, std::int64_t>> seen;
      for (int i = 0; i < r.rows(); ++i) {
        present[r.integer(i, 0)] = r.integer(i, 1);
        seen[r.integer(i, 0)] = {r.text(i, 2), r.integer(i, 3)};
      }
      std::vector<RunId> to_copy;
      for (const Run& run : store.runs()) {
        if (!is_final(run.state)) {
          report.waiting.push_back(run.id);
          continue;
        }
        if (const auto it = seen.find(run.id); it != seen.end()) {
          if (it->second.first != run.unit_serial || it->second.second != run.started_utc_ms)
            throw PgError(PgErrorKind::conflict,
                          fmt::format("{}: run {} of store {} ({}) is unit '{}' there but unit '{}' in {}: two different "
                                      "stores share one identity (a copied store file that was written on?); "
                                      "nothing more is copied from it",
                                      line_->name(), run.id, report.store_id, path.string(), it->second.first,
                                      run.unit_serial, path.string()));
          ++report.already_there;
          continue;
        }
        to_copy.push_back(run.id);
      }

      Prefetch ahead(store, to_copy);
      for (std::size_t i = 0; i < to_copy.size(); ++i) {
        if (options.stop && options.stop->load()) {
          report.stopped = true;
          break;
        }
        const RunRecord record = ahead.next();
        CopiedRun copied;
        if (!copy_run(c, store_key, record, copied)) {
          ++report.already_there;  // another sync of this store was first
          continue;
        }
        present[copied.run_id] = copied.line_run_id;
        report.samples += copied.samples;
        report.copied.push_back(copied);
        if (options.on_copied) options.on_copied(copied);
      }
    }

    // Rows added to copied runs since they were copied (a replay's calibration, certificate and
    // event), and station-level events: by their own key.
    if (!report.stopped) {
      const RecordIds ids = store.record_ids();
      auto known = [&](const char* sql) {
        std::set<std::int64_t> out;
        const Result r = c.query(sql, Params().integer(store_key));
        for (int i = 0; i < r.rows(); ++i) out.insert(r.integer(i, 0));
        return out;
      };
      const auto cals = known("SELECT local_id FROM calibrations WHERE store_id = $1");
      const auto certs = known("SELECT local_id FROM certificates WHERE store_id = $1");
      const auto events = known("SELECT local_id FROM events WHERE store_id = $1");
      std::set<RunId> late_runs;
      bool station_events = false;
      for (const auto& [id, run] : ids.calibrations)
        if (!cals.count(id) && present.count(run)) late_runs.insert(run);
      for (const auto& [id, run] : ids.certificates)
        if (!certs.count(id) && present.count(run)) late_runs.insert(run);
      for (const auto& [id, run] : ids.events) {
        if (events.count(id)) continue;
        if (!run) station_events = true;
        else if (present.count(*run)) late_runs.insert(*run);
      }
      for (RunId run : late_runs) {
        const auto run_certs = store.certificates(run);  // before the calibrations they rest on
        const auto run_cals = store.calibrations(run);
        const auto run_events = store.events(run);
        const std::int64_t line_run = present.at(run);
        c.exec("BEGIN");
        try {
          for (const auto& k : run_cals)
            if (!cals.count(k.id)) {
              insert_calibration(c, store_key, line_run, k);
              ++report.late_calibrations;
            }
          for (const auto& k : run_certs)
            if (!certs.count(k.id)) {
              insert_certificate(c, store_key, line_run, k);
              ++report.late_certificates;
            }
          for (const auto& e : run_events)
            if (!events.count(e.id)) {
              insert_event(c, store_key, line_run, e);
              ++report.late_events;
            }
          c.exec("COMMIT");
        } catch (...) {
          c.rollback_quietly();
          throw;
        }
      }
      if (station_events) {
        c.exec("BEGIN");
        try {
          for (const auto& e : store.events())
            if (!e.run_id && !events.count(e.id)) {
              insert_event(c, store_key, std::nullopt, e);
              ++report.late_events;
            }
          c.exec("COMMIT");
        } catch (...) {
          c.rollback_quietly();
          throw;
        }
      }
    }
  } catch (const PgError& e) {
    if (e.kind() == PgErrorKind::connection || e.retryable()) line_.reset();  // reconnect next time
    throw;
  }
  report.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return report;
}

}  // namespace compass::db::pg
