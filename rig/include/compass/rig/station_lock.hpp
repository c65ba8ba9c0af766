// Exclusive claims on what a run drives: its turntable, its compass port and the unit's record.
//
// Two controllers commanding one table would fight over it (and each would keep the other's
// heartbeat alive), two readers of one serial port steal each other's bytes, and a second run
// of the same unit in the same store would mark the first one interrupted. run_station() takes
// these claims before it opens the store or touches a device and refuses to start when one is
// held, naming the holder.
//
// A claim is an flock(2) on a small file per resource in the lock directory
// ($COMPASS_RIG_LOCK_DIR, else /run/lock/compass-rig when /run/lock is writable, else
// <temp>/compass-rig-locks; the directory is shared by every user, like /tmp). The kernel drops
// it when the process ends in any way, SIGKILL included, so a crashed run never leaves a stale
// claim behind. The file holds a line describing the holder, for the refusal message.
//
// A claim names what is driven, not how the configuration spells it: a TCP host is resolved
// (`localhost`, `127.0.0.01` and `2130706433` are 127.0.0.1), every address of this host
// (loopback or one of its interfaces) is one "local" endpoint, since a server listening on the
// wildcard address answers on all of them, and a remote host is claimed at every address it
// resolves to, so that a name and one of its addresses collide. A store is claimed by its
// file's (device, inode), which hard links and symlinks share, and by its directory's (device,
// inode) and its name, which also holds for a store that `run` is about to create.
#pragma once

#include <filesystem>
#include <stdexcept>
#include <string>
#include <vector>

#include "compass/rig/station_config.hpp"

namespace compass::rig {

/// The resource is claimed by another process (what() names it and the holder).
class ResourceBusy : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

/// One held claim; released on destruction.
class ResourceLock {
 public:
  /// Claims `resource` (any text, e.g. "turntable tcp 127.0.0.1:1502 unit 1") for this process,
  /// describing the holder as `holder`. Throws ResourceBusy when another open claim holds it,
  /// std::runtime_error when the lock file cannot be created.
  static ResourceLock acquire(const std::string& resource, const std::string& holder);
  /// Same, with the lock named by `id` and the resource described as `description` in a refusal.
  static ResourceLock acquire(const std::string& id, const std::string& holder, const std::string& description);

  ResourceLock(ResourceLock&& other) noexcept;
  ResourceLock& operator=(ResourceLock&& other) noexcept;
  ResourceLock(const ResourceLock&) = delete;
  ResourceLock& operator=(const ResourceLock&) = delete;
  ~ResourceLock();

  const std::filesystem::path& file() const noexcept { return file_; }

 private:
  ResourceLock(int fd, std::filesystem::path file) : fd_(fd), file_(std::move(file)) {}
  int fd_ = -1;
  std::filesystem::path file_;
};

/// The lock directory in use (created if missing).
std::filesystem::path lock_directory();

/// One thing a run claims: `id` names it canonically (the lock), `description` the way this
/// configuration reaches it (the refusal message).
struct StationResource {
  std::string id;
  std::string description;
};

/// The resources a run of `unit_serial` with `config` claims, in a fixed order: the turntable's
/// Modbus endpoint (TCP: one claim per resolved address and port, with the unit id, an address
/// of this host as "local"; RTU: the line as a whole), the compass port (symlinks resolved) and
/// the unit in its store (by the file's device and inode when it exists, and by its directory's
/// device and inode and its name).
std::vector<StationResource> station_resources(const StationConfig& config, const std::string& unit_serial);

/// The canonical addresses of a TCP host: numeric forms, "local" for any address of this host
/// (loopback or an interface's), sorted and unique; the host's own text when it cannot be
/// resolved (the connection will fail and say so).
std::vector<std::string> canonical_host_addresses(const std::string& host);

/// Claims every resource of station_resources(), or none (ResourceBusy for the first one held).
/// A store file with more than one hard link is refused (std::runtime_error) before any claim.
std::vector<ResourceLock> claim_station(const StationConfig& config, const std::string& unit_serial);

}  // namespace compass::rig
