// Verify benchmark: `compass-rig verify --trust` over a generated store of many signed
// certificates.
//
//   verify_benchmark [--dir DIR] [--units N] [--samples-per-position K] [--keep] [--reuse]
//
// Generates N units (default 10,000; db/bench/generated_store.hpp: paper46 calibration and
// level36+tilt30 verification sweeps, K = 10 samples per position, readings from calib's
// forward model, each run with its own calibration and a certificate signed as a station signs
// it) into DIR/signed.db with a station key in DIR/bench.key / bench.pub, or with --reuse takes
// the ones already there; then times `compass-rig verify --db DIR/signed.db --trust
// DIR/bench.pub` through run_cli() (integrity check, every run's samples hashed, every payload
// rebuilt and compared, every signature checked; its 10,000 lines go to DIR/verify.out) and
// checks that every certificate came out OK. For scale it also times the parts alone: the
// samples digests of every run, and 10,000 Ed25519 verifications of a payload.
#include <fcntl.h>
#include <sys/resource.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "compass/db/run_store.hpp"
#include "compass/db/signing.hpp"
#include "compass/rig/cli.hpp"
#include "generated_store.hpp"

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

/// CPU time of this process so far (every thread, user + system): on a shared machine the wall
/// time says as much about the others as about this program.
double cpu_seconds() {
  rusage u {};
  ::getrusage(RUSAGE_SELF, &u);
  const auto s = [](const timeval& t) { return static_cast<double>(t.tv_sec) + 1e-6 * static_cast<double>(t.tv_usec); };
  return s(u.ru_utime) + s(u.ru_stime);
}

std::string slurp(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

/// run_cli(args) with stdout on `out` (fd 1 redirected: the 10,000 lines are written as a user
/// would have them written to a file). Returns the exit code.
int run_cli_to(std::vector<std::string> args, const fs::path& out) {
  std::fflush(stdout);
  const int saved = ::dup(1);
  const int fd = ::open(out.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (saved < 0 || fd < 0) throw std::runtime_error("cannot redirect stdout to " + out.string());
  ::dup2(fd, 1);
  ::close(fd);
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  const int rc = compass::rig::run_cli(static_cast<int>(argv.size()), argv.data());
  ::dup2(saved, 1);
  ::close(saved);
  return rc;
}

}  // namespace

int main(int argc, char** argv) {
  using namespace compass;
  std::setvbuf(stdout, nullptr, _IOLBF, 0);
  db::bench::GeneratedStoreOptions o;
  CLI::App app{"verify_benchmark: compass-rig verify --trust over a generated store of signed certificates"};
  db::bench::add_generated_store_options(app, o, "compass-verify-bench");
  CLI11_PARSE(app, argc, argv);
  try {
    fs::create_directories(o.dir);
    const fs::path file = o.dir / "signed.db", key_file = o.dir / "bench.key", pub_file = o.dir / "bench.pub";
    std::printf("directory %s\n", o.dir.c_str());
    if (!(o.reuse && fs::exists(file) && fs::exists(key_file))) {
      const db::SigningKey key = db::SigningKey::generate();
      std::ofstream(key_file) << key.pem();
      std::ofstream(pub_file) << key.public_key().pem();
      db::bench::generate_store(file, o.units, o.samples_per_position, &key);
    }
    const db::SigningKey key = db::SigningKey::load(key_file);

    const auto store = db::RunStore::open_read_only(file);
    const auto runs = store.runs();
    auto t0 = Clock::now();
    double c0 = cpu_seconds();
    for (const auto& r : runs) (void)store.samples_digests(r.id);
    const double hashing = seconds_since(t0), hashing_cpu = cpu_seconds() - c0;
    std::string payload;
    std::string signature;
    for (const auto& r : runs)
      if (auto c = store.run_certificate(r.id); c && c->payload && c->signature) {
        payload = *c->payload;
        signature = *c->signature;
        break;
      }
    constexpr int kSignatures = 10000;
    t0 = Clock::now();
    c0 = cpu_seconds();
    int good = 0;
    for (int k = 0; k < kSignatures; ++k) good += key.public_key().verify(payload, signature);
    const double ed25519 = seconds_since(t0), ed25519_cpu = cpu_seconds() - c0;
    std::printf("parts, one thread: samples digests of %zu runs %.2f s (CPU %.2f s); %d Ed25519 verifications of a "
                "%zu-byte payload %.3f s (CPU %.3f s: %.0f us each; %d valid)\n",
                runs.size(), hashing, hashing_cpu, kSignatures, payload.size(), ed25519, ed25519_cpu,
                1e6 * ed25519_cpu / kSignatures, good);

    const fs::path out = o.dir / "verify.out";
    t0 = Clock::now();
    c0 = cpu_seconds();
    const int rc = run_cli_to({"compass-rig", "verify", "--db", file.string(), "--trust", pub_file.string()}, out);
    const double s = seconds_since(t0), s_cpu = cpu_seconds() - c0;
    const std::string text = slurp(out);
    const auto last = text.rfind('\n', text.size() >= 2 ? text.size() - 2 : 0);
    const std::string summary = text.substr(last == std::string::npos ? 0 : last + 1);
    std::printf("compass-rig verify --trust of %zu signed certificates: %.2f s elapsed, %.0f certificates/s; CPU %.2f s "
                "(all threads); exit %d\n  %s",
                runs.size(), s, static_cast<double>(runs.size()) / s, s_cpu, rc, summary.c_str());
    if (rc != 0) std::fprintf(stderr, "verify_benchmark: verify did not find every certificate OK (see %s)\n", out.c_str());
    if (!o.keep && !o.reuse) fs::remove_all(o.dir);
    return rc == 0 ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "verify_benchmark: %s\n", e.what());
    return 1;
  }
}
