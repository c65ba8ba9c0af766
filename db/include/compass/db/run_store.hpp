// The run store: every reading the rig takes, in one SQLite file, so that a unit's certificate
// can always be traced back to its raw data.
//
// Flow: the station controller opens a store, upserts its station and the unit under test,
// begins a run (config text, software version, north offset and limit recorded with it), then
// records each position together with all of its samples in ONE transaction (a position is
// either complete or absent, and (run, phase, index) is unique, so a resumed run never holds a
// position twice), records events as they happen, stores calibrations and certificates and
// finally marks the run's state. export, replay, report and verify read the same records back.
//
// Durability: WAL journal with synchronous=FULL; every write call returns only after its
// transaction is on disk. A crash, power cut or SIGKILL loses at most the write in flight.
// RecordWriter (record_writer.hpp) records positions and events on a thread of its own with
// group commit, under the same guarantees, when one fsync per position is too slow or the
// caller must not wait on the disk.
//
// Safety of foreign files: open() inspects a file read-only before anything writes to it; a file
// that is not a run store, is damaged or was written by a newer schema is refused with a DbError
// naming the file, left byte-for-byte unchanged and with nothing created beside it. A missing or
// empty file is created, exclusively: processes starting together on it all end up in one store.
//
// Evidence: recorded rows are never updated or deleted; a run has at most one calibration and
// one certificate of its own (source run), replays add rows (source replay). A certificate can
// carry the canonical payload a station signed, its Ed25519 signature and the key's fingerprint.
//
// Thread-safety: a RunStore may be shared between threads; every call (and a Transaction, for
// its whole lifetime) holds the store's internal lock. Two processes may open the same file;
// writers then serialize on SQLite's lock (busy timeout 5 s).
//
// Units and frames: angles in degrees (encoder frame: heading from the encoder zero, see
// Run::north_offset_deg), magnetometer in microtesla, accelerometer specific force in m/s^2,
// both raw in the unit's body frame FRD; times in milliseconds (UTC epoch unless named
// otherwise) and nanoseconds for host monotonic clocks.
#pragma once

#include <array>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "compass/db/error.hpp"

namespace compass::db {

using RunId = std::int64_t;
using PositionId = std::int64_t;
using CalibrationId = std::int64_t;
using CertificateId = std::int64_t;
using EventId = std::int64_t;

/// Current schema version (PRAGMA user_version) this build writes; older stores are migrated.
inline constexpr int kSchemaVersion = 5;
/// PRAGMA application_id of a compass-rig run store ("CMPS").
inline constexpr std::int32_t kApplicationId = 0x434D5053;

enum class RunState { running, interrupted, completed, failed, aborted };
enum class Phase { calibration, verification };
enum class Source { run, replay };
enum class EventLevel { debug, info, warning, error };
enum class Verdict { pass, fail };

/// Stable lower-case names ("running", "calibration", "replay", "warning", "pass") as stored.
const char* to_string(RunState state) noexcept;
const char* to_string(Phase phase) noexcept;
const char* to_string(Source source) noexcept;
const char* to_string(EventLevel level) noexcept;
const char* to_string(Verdict verdict) noexcept;
/// Inverse of to_string; throws DbError(invalid_argument) on an unknown name.
RunState run_state_from_string(std::string_view name);
Phase phase_from_string(std::string_view name);
Source source_from_string(std::string_view name);
EventLevel event_level_from_string(std::string_view name);
Verdict verdict_from_string(std::string_view name);

/// A final state (completed, failed, aborted) never changes again.
constexpr bool is_final(RunState state) noexcept {
  return state == RunState::completed || state == RunState::failed || state == RunState::aborted;
}

/// Milliseconds since the UTC epoch, now.
std::int64_t now_utc_ms();

struct Station {
  std::string station_id;  ///< e.g. "line1-st1"; unique
  std::string description;
};

struct Unit {
  std::string serial;  ///< unique
  std::string model;
  std::string firmware;
  std::int64_t first_seen_utc_ms = 0;  ///< filled in by the store
  std::int64_t last_seen_utc_ms = 0;   ///< filled in by the store
};

/// What the controller knows when a run begins.
struct NewRun {
  std::string unit_serial;  ///< must have been upserted
  std::string station_id;   ///< must have been upserted
  std::string software_version;
  std::string git_revision;
  std::string config_text;    ///< the effective configuration (TOML); its SHA-256 is stored
  std::string operator_name;  ///< empty: none given
  std::string method;         ///< calibration method requested ("" = default)
  double north_offset_deg = 0.0;       ///< magnetic heading of the encoder's heading zero
  double max_heading_error_deg = 0.5;  ///< certification limit
  std::int64_t started_utc_ms = 0;     ///< 0: now
};

struct Run {
  RunId id = 0;
  std::string unit_serial;
  std::string station_id;
  RunState state = RunState::running;
  std::string state_detail;  ///< why it failed/was aborted, "" otherwise
  std::int64_t started_utc_ms = 0;
  std::optional<std::int64_t> ended_utc_ms;  ///< set when the state becomes final
  std::string software_version;
  std::string git_revision;
  std::string config_text;
  std::string config_sha256;  ///< lower-case hex SHA-256 of config_text
  std::string operator_name;
  std::string method;
  double north_offset_deg = 0.0;
  double max_heading_error_deg = 0.5;
};

/// One reading of the unit under test, raw.
struct Sample {
  std::int64_t sequence = 0;           ///< the unit's sentence sequence number
  std::int64_t device_time_ms = 0;     ///< the unit's own clock
  std::int64_t host_monotonic_ns = 0;  ///< host steady clock when the sentence arrived
  std::array<double, 3> mag_raw_uT{};      ///< body FRD, microtesla
  std::array<double, 3> accel_raw_mps2{};  ///< body FRD specific force, m/s^2
  double temperature_degC = 0.0;
  std::optional<double> unit_heading_deg;  ///< heading the unit computed itself, if it has a cal
  /// A sample taken on the move (a sweep ring): the encoder attitude at its time of validity
  /// (heading [0, 360), pitch, roll; deg, from the encoder's zero like the position's truth),
  /// interpolated between the encoder readings around it. Empty: the position's truth applies.
  std::optional<std::array<double, 3>> truth_deg;
};

/// One raw encoder reading taken during a sweep ring, on the host's steady clock.
struct EncoderSample {
  std::int64_t host_monotonic_ns = 0;  ///< host steady clock when the reply arrived
  double heading_deg = 0.0;            ///< [0, 360)
  double pitch_deg = 0.0;
  double roll_deg = 0.0;
};

/// One turntable position and every sample taken there. Stored atomically with its samples.
struct Position {
  PositionId id = 0;  ///< filled in by the store
  Phase phase = Phase::calibration;
  std::int32_t index = 0;  ///< index in its phase's schedule, from 0
  double commanded_heading_deg = 0.0;
  double commanded_pitch_deg = 0.0;
  double commanded_roll_deg = 0.0;
  double truth_heading_deg = 0.0;  ///< encoder (truth), from the encoder's zero, [0, 360)
  double truth_pitch_deg = 0.0;    ///< encoder, (-180, 180]
  double truth_roll_deg = 0.0;     ///< encoder, (-180, 180]
  double settle_time_ms = 0.0;     ///< time from the move command to in-position and settled
  std::int64_t recorded_utc_ms = 0;  ///< 0: now
  std::vector<Sample> samples;       ///< in the order they were received
  /// A sweep ring: every encoder reading taken through it, in order (the samples' truths are
  /// interpolated from them); empty for a stop-and-go position.
  std::vector<EncoderSample> encoder_readings;
};

/// Last committed position of each phase of a run: where a resumed run continues.
struct ResumePoint {
  RunId run_id = 0;
  std::optional<std::int32_t> last_calibration_index;   ///< highest committed index, if any
  std::optional<std::int32_t> last_verification_index;  ///< highest committed index, if any
  std::vector<std::int32_t> calibration_indices;   ///< every committed index, ascending
  std::vector<std::int32_t> verification_indices;  ///< every committed index, ascending
};

/// A fitted calibration: m_cal = mag_matrix * (m_raw - mag_offset_uT), likewise for accel.
/// Matrices row-major. calibration_json is the full document (Calibration JSON of interfaces.md)
/// as the producer wrote it; the store keeps it verbatim.
struct Calibration {
  CalibrationId id = 0;  ///< filled in by the store
  RunId run_id = 0;
  std::string method;
  std::string fit_status = "ok";  ///< calib::to_string(FitStatus)
  std::array<double, 9> mag_matrix{1, 0, 0, 0, 1, 0, 0, 0, 1};
  std::array<double, 3> mag_offset_uT{};
  std::array<double, 9> accel_matrix{1, 0, 0, 0, 1, 0, 0, 0, 1};
  std::array<double, 3> accel_offset_mps2{};
  std::optional<double> lambda;  ///< Tikhonov regularisation weight, if the method has one
  std::string quality_json = "{}";
  std::string calibration_json;
  Source source = Source::run;
  std::int64_t created_utc_ms = 0;  ///< 0: now
};

/// Length of an Ed25519 signature (RFC 8032).
inline constexpr std::size_t kEd25519SignatureBytes = 64;

/// The SHA-256 digests (lower-case hex) of a run's raw samples a certificate rests on: both
/// phases (Certificate::samples_sha256) and each phase alone, each in the canonical
/// serialization with its own domain line (RunStore::samples_sha256).
struct SamplesDigests {
  std::string all;
  std::string calibration;
  std::string verification;
  bool operator==(const SamplesDigests&) const = default;
};

/// A unit's verdict on its verification positions, and the hash of the raw data it rests on.
/// A run has at most one certificate of its own (source run), resting on the run's own
/// calibration; replays add rows with source replay.
struct Certificate {
  CertificateId id = 0;  ///< filled in by the store
  RunId run_id = 0;
  CalibrationId calibration_id = 0;
  Verdict verdict = Verdict::fail;
  double limit_deg = 0.0;
  double peak_error_deg = 0.0;  ///< max |heading error| over the verification samples
  double rms_error_deg = 0.0;
  double mean_error_deg = 0.0;  ///< signed mean
  std::string samples_sha256;   ///< RunStore::samples_sha256(run_id) when it was issued
  std::string detail_json = "{}";
  Source source = Source::run;
  std::int64_t created_utc_ms = 0;  ///< 0: now
  /// The exact canonical bytes the signature covers, kept verbatim (none: not recorded).
  std::optional<std::string> payload;
  /// Ed25519 signature over `payload` by the station's key, its 64 raw bytes (none: unsigned).
  /// The store writes only 64-byte signatures, each with `payload` and `key_fingerprint`; it
  /// reads back whatever the file holds (a tampered row may hold another length).
  std::optional<std::string> signature;
  /// Which station key signed: e.g. the lower-case hex SHA-256 of its raw public key; 1 to 128
  /// printable ASCII characters, no spaces.
  std::optional<std::string> key_fingerprint;
  /// The guard band below the limit this certificate was judged with (deg; none: no guard band
  /// was configured, or a store before version 4). With it, `marginal` says whether a passing
  /// unit's peak error lay within the band: PASS, MARGINAL or FAIL (grade()).
  std::optional<double> guard_band_deg;
  bool marginal = false;  ///< only with guard_band_deg and verdict pass
};

/// "pass", "marginal" or "fail": the verdict with the guard band applied (a marginal unit passes).
const char* grade(const Certificate& certificate) noexcept;

/// One limit beyond the peak a certificate was judged on ([limits] max_rms_error_deg, ...:
/// configuration.md), as its detail document records it (the "limits" array of detail_json).
struct LimitOutcome {
  std::string key;   ///< the [limits] key, e.g. "max_rms_error_deg"
  std::string name;  ///< what a person reads, e.g. "RMS heading error"
  std::string unit;  ///< "deg" or "uT"
  double limit = 0.0;
  std::optional<double> value;  ///< none: the fit did not report the figure (the limit fails)
  bool pass = false;
};

/// The limits beyond the peak of `certificate`, in the order they were checked; empty when none
/// was configured (every certificate before them). Entries that do not read as one are skipped.
std::vector<LimitOutcome> limit_outcomes(const Certificate& certificate);

struct Event {
  EventId id = 0;                ///< filled in by the store
  std::optional<RunId> run_id;   ///< none: a station-level event
  std::int64_t time_utc_ms = 0;  ///< 0: now
  EventLevel level = EventLevel::info;
  std::string kind;  ///< "fault", "retry", "reconnect", "operator", "dropped_sentences", ...
  std::string detail;
};

class RunStore;
struct RunRecord;  // compass/db/run_record.hpp

/// Every calibration, certificate and event of a store by id, with the run it belongs to: what
/// sync compares with the line-wide store to find rows added after their run was copied.
struct RecordIds {
  std::vector<std::pair<CalibrationId, RunId>> calibrations;
  std::vector<std::pair<CertificateId, RunId>> certificates;
  std::vector<std::pair<EventId, std::optional<RunId>>> events;  ///< none: a station-level event
};

/// RAII transaction over a store: rolls back on destruction unless commit() was called.
/// Nested use (a Transaction while another is open, or a write call inside one) becomes a
/// savepoint of the outer transaction; only the outermost commit() makes anything durable.
class Transaction {
 public:
  explicit Transaction(RunStore& store);
  ~Transaction();
  Transaction(const Transaction&) = delete;
  Transaction& operator=(const Transaction&) = delete;
  void commit();

 private:
  RunStore& store_;
  bool done_ = false;
  bool outermost_ = false;
  std::int64_t savepoint_ = 0;
};

class RunStore {
 public:
  enum class Mode { read_write, read_only };

  /// Opens (creating it if missing or empty, in read_write mode) the store at `path`; read_write
  /// migrates an older schema. Throws DbError (not_a_database, foreign_database, schema_too_new,
  /// damaged, read_only when this process cannot write the file or its directory, sqlite),
  /// naming the file, without having modified it.
  static RunStore open(const std::filesystem::path& path, Mode mode = Mode::read_write);
  /// Opens an existing store for reading only (export, report, verify): the same checks, and
  /// it also works where this process cannot write the file or its directory (a read-only
  /// mount, another user's store, an archive copy): when the WAL holds nothing, it then reads
  /// the file as immutable, without locks or -wal/-shm files; a WAL with transactions not yet in
  /// the file is read through an existing -shm, and without one there the open fails with
  /// DbError(read_only) saying so, never with stale data. DbError(not_found) if it is missing.
  static RunStore open_read_only(const std::filesystem::path& path);
  /// A private in-memory store (tests).
  static RunStore open_memory();
  /// A second, read-only connection to this store's file, for a reader on another thread (in
  /// WAL mode it reads while this one writes). The file was checked when this store opened
  /// it, so the checks are not repeated. DbError(invalid_argument) for an in-memory store.
  RunStore open_reader() const;

  RunStore(RunStore&&) noexcept;
  RunStore& operator=(RunStore&&) noexcept;
  ~RunStore();

  const std::filesystem::path& path() const noexcept;  ///< ":memory:" for open_memory()
  int schema_version() const;
  /// The store's identity: a random UUID (36 characters, lower-case) drawn when the store was
  /// created or migrated to schema version 3, never changed; a copy of the file shares it.
  /// Empty for an older store read without migrating it.
  std::string store_id() const;

  // ---- writers (each one durable transaction, or part of an open Transaction) ----
  void upsert_station(const Station& station);
  /// Inserts the unit or updates model/firmware and last_seen.
  void upsert_unit(const Unit& unit);
  RunId begin_run(const NewRun& run);
  /// Stores the position row and all its samples atomically; throws
  /// DbError(duplicate_position) if (run, phase, index) exists, DbError(invalid_state) if the
  /// run is not `running`. Returns the position id.
  PositionId record_position(RunId run, const Position& position);
  EventId record_event(const Event& event);
  /// DbError(duplicate_record) for a second source-run calibration of a run (a replay is
  /// stored with source replay), DbError(not_found) for an unknown run.
  CalibrationId store_calibration(const Calibration& calibration);
  /// DbError(duplicate_record) for a second source-run certificate of a run;
  /// DbError(invalid_argument) unless it rests on a calibration of its run (a source-run
  /// certificate on the run's own calibration), its hash is 64 lower-case hex digits and a
  /// signature comes with its payload and key fingerprint.
  CertificateId store_certificate(const Certificate& certificate);
  /// running -> any; interrupted -> running (resume) or a final state; final states never
  /// change (DbError invalid_state). A final state sets ended_utc_ms.
  void set_run_state(RunId run, RunState state, std::string_view detail = {});
  /// Marks every `running` run of the unit (all units if serial empty) `interrupted`: call at
  /// start-up, when no other process is recording for it. Returns how many were marked.
  int mark_running_interrupted(std::string_view unit_serial = {});
  /// Inserts a run recorded elsewhere (the line-wide store) as it is: its run, calibration,
  /// certificate and event ids, times and final state, with its station and unit, so that the
  /// unit's pages and exports read it through the same code as a station's run. In-memory stores
  /// only (DbError invalid_argument otherwise): a station's own evidence is only ever recorded.
  void import_run(const RunRecord& record);

  // ---- readers ----
  std::optional<Station> station(std::string_view station_id) const;
  std::optional<Unit> unit(std::string_view serial) const;
  std::vector<Unit> units() const;  ///< by serial
  std::optional<Run> run(RunId id) const;
  /// Runs of one unit (all units if serial empty), oldest first.
  std::vector<Run> runs(std::string_view unit_serial = {}) const;
  /// Most recent run of the unit in `state` (any state if none given).
  std::optional<Run> latest_run(std::string_view unit_serial,
                                std::optional<RunState> state = std::nullopt) const;
  /// Most recent run of the unit that is `running` or `interrupted` (for --resume).
  std::optional<Run> find_unfinished_run(std::string_view unit_serial) const;
  ResumePoint resume_point(RunId run) const;
  /// Positions of a run (one phase or both), ordered by phase (calibration first) then index,
  /// each with its samples in received order.
  std::vector<Position> positions(RunId run, std::optional<Phase> phase = std::nullopt) const;
  std::size_t sample_count(RunId run) const;
  std::vector<Calibration> calibrations(RunId run) const;  ///< oldest first
  std::optional<Calibration> calibration(CalibrationId id) const;
  std::vector<Certificate> certificates(RunId run) const;  ///< oldest first
  /// The run's own calibration and certificate (source run), if it has one. A store of schema
  /// version 1 may hold more than one (nothing prevented a second INSERT then): the earliest is
  /// the run's own, the others are duplicates (certificates() lists them).
  std::optional<Calibration> run_calibration(RunId run) const;
  std::optional<Certificate> run_certificate(RunId run) const;
  std::vector<Event> events(std::optional<RunId> run = std::nullopt) const;  ///< oldest first
  RecordIds record_ids() const;

  /// SHA-256 (lower-case hex) of the run's raw samples in the canonical serialization of
  /// docs/database.md: every position of both phases (or of `phase` alone) in (phase, index)
  /// order, every sample in received order, one fixed-layout little-endian binary record each,
  /// after a domain line naming what is covered. Certificate::samples_sha256 is that of both
  /// phases. Streamed from the store (no copy of the samples is built).
  std::string samples_sha256(RunId run, std::optional<Phase> phase = std::nullopt) const;
  /// The three digests of samples_sha256(run), samples_sha256(run, calibration) and
  /// samples_sha256(run, verification), from one pass over the run's samples.
  SamplesDigests samples_digests(RunId run) const;
  /// The same of positions in memory (as positions() returns them).
  static SamplesDigests samples_digests(const std::vector<Position>& positions);
  /// The canonical serialization itself (what samples_sha256 hashes), of `positions` or of
  /// those of `phase` among them.
  static std::string canonical_samples_text(const std::vector<Position>& positions,
                                            std::optional<Phase> phase = std::nullopt);
  static std::string sha256_hex(std::string_view bytes);

  /// PRAGMA integrity_check; returns "ok" or the first problems reported.
  std::string integrity_check() const;

 private:
  struct Impl;
  explicit RunStore(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
  friend class Transaction;
};

}  // namespace compass::db
