// `compass-rig keygen --out DIR/NAME`: a station signing key pair (docs/certificates.md).
//
// Writes DIR/NAME.key (the Ed25519 private key, PEM PKCS#8, mode 0600 whatever the umask) and
// DIR/NAME.pub (the public key, PEM SubjectPublicKeyInfo) and prints the key's fingerprint. It
// never overwrites: each file is written and fsynced under a temporary name, then linked to its
// name, which fails if the name exists (also when another process took it meanwhile), so a name
// holds either nothing or a whole key. If the second file cannot be placed, the first is removed
// again: keygen leaves both files or neither.
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <iostream>
#include <memory>
#include <string>

#include <fmt/format.h>

#include "cli/commands.hpp"
#include "compass/db/signing.hpp"

namespace compass::rig::cli {

namespace {

namespace fs = std::filesystem;

struct KeygenOptions {
  std::string out;
};

bool name_taken(const fs::path& path) {
  struct stat st {};
  return ::lstat(path.c_str(), &st) == 0 || errno != ENOENT;  // a dangling symlink is taken too
}

/// Writes `text` into a new temporary file beside `target` with `mode`, fsynced; returns its path.
fs::path write_temporary(const fs::path& target, const std::string& text, mode_t mode) {
  for (int attempt = 0;; ++attempt) {
    const fs::path tmp = target.parent_path() /
                         fmt::format(".{}.keygen-{}-{}", target.filename().string(), ::getpid(), attempt);
    const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, mode);
    if (fd < 0) {
      if (errno == EEXIST && attempt < 100) continue;
      throw UsageError(fmt::format("{}: cannot create the key file ({})", target.string(), std::strerror(errno)));
    }
    const auto fail = [&](const char* what) {
      const int err = errno;
      ::close(fd);
      ::unlink(tmp.c_str());
      throw UsageError(fmt::format("{}: cannot {} the key file ({})", target.string(), what, std::strerror(err)));
    };
    if (::fchmod(fd, mode) != 0) fail("set the mode of");
    std::size_t done = 0;
    while (done < text.size()) {
      const ssize_t n = ::write(fd, text.data() + done, text.size() - done);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) fail("write");
      done += static_cast<std::size_t>(n);
    }
    if (::fsync(fd) != 0) fail("write");
    if (::close(fd) != 0) {
      const int err = errno;
      ::unlink(tmp.c_str());
      throw UsageError(fmt::format("{}: cannot write the key file ({})", target.string(), std::strerror(err)));
    }
    return tmp;
  }
}

/// Gives the temporary file its name; refuses (and removes it) if the name exists.
void place(const fs::path& tmp, const fs::path& target) {
  if (::link(tmp.c_str(), target.c_str()) != 0) {
    const int err = errno;
    ::unlink(tmp.c_str());
    if (err == EEXIST)
      throw UsageError(fmt::format("{} exists: keygen never overwrites a key (choose another name)", target.string()));
    throw UsageError(fmt::format("{}: cannot create the key file ({})", target.string(), std::strerror(err)));
  }
  ::unlink(tmp.c_str());
}

void run_keygen(const KeygenOptions& o) {
  const fs::path out = o.out;
  const std::string name = out.filename().string();
  if (name.empty() || name == "." || name == "..")
    throw UsageError(fmt::format("--out {}: give DIR/NAME, the files are NAME.key and NAME.pub", o.out));
  if (out.extension() == ".key" || out.extension() == ".pub")
    throw UsageError(fmt::format("--out {}: give the name without .key or .pub (keygen adds both)", o.out));
  const fs::path dir = out.has_parent_path() ? out.parent_path() : fs::path(".");
  std::error_code ec;
  if (!fs::is_directory(dir, ec))
    throw UsageError(fmt::format("--out {}: the directory {} does not exist", o.out, dir.string()));
  const fs::path key_file = dir / (name + ".key");
  const fs::path pub_file = dir / (name + ".pub");
  for (const fs::path& f : {key_file, pub_file})
    if (name_taken(f))
      throw UsageError(fmt::format("{} exists: keygen never overwrites a key (choose another name)", f.string()));

  const db::SigningKey key = db::SigningKey::generate();
  const fs::path key_tmp = write_temporary(key_file, key.pem(), 0600);
  fs::path pub_tmp;
  try {
    pub_tmp = write_temporary(pub_file, key.public_key().pem(), 0644);
  } catch (...) {
    ::unlink(key_tmp.c_str());
    throw;
  }
  try {
    place(key_tmp, key_file);
  } catch (...) {
    ::unlink(pub_tmp.c_str());
    throw;
  }
  try {
    place(pub_tmp, pub_file);
  } catch (...) {
    ::unlink(key_file.c_str());  // ours: linked a moment ago
    throw;
  }
  if (const int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC); fd >= 0) {
    ::fsync(fd);
    ::close(fd);
  }
  std::cout << fmt::format("private key  {}  (mode 0600: keep it on the station, [station] signing_key)\n", key_file.string())
            << fmt::format("public key   {}  (for whoever checks the certificates: verify --trust)\n", pub_file.string())
            << fmt::format("fingerprint  {}\n", key.fingerprint());
  finish_stdout();
}

}  // namespace

void add_keygen_command(CLI::App& app, int& exit_code) {
  auto options = std::make_shared<KeygenOptions>();
  auto* sub = app.add_subcommand("keygen", "Write a station signing key pair: NAME.key (Ed25519, mode 0600) and NAME.pub");
  sub->add_option("--out", options->out, "DIR/NAME: writes DIR/NAME.key and DIR/NAME.pub (never overwrites)")->required();
  sub->footer("The fingerprint printed is the SHA-256 of the raw 32-byte public key; certificates name their key by it.");
  sub->callback([options, &exit_code] {
    run_keygen(*options);
    exit_code = 0;
  });
}

}  // namespace compass::rig::cli
