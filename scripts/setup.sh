#!/usr/bin/env bash
# Installs every build, test and station dependency of compass-rig from Debian 12 packages.
# This is the only place the lists live: .ci/run, README.md and docker/Dockerfile call it.
#   scripts/setup.sh                 everything to build, test and run (a development machine, CI)
#   scripts/setup.sh --runtime       only what the built compass-rig needs to run (the image)
#   scripts/setup.sh --list-runtime  print the runtime list, one package a line, install nothing
# The runtime list is what build/rig/compass-rig links dynamically in the default build (SQLite,
# OpenSSL, libserialport, fmt, toml++ and the C++ runtime are linked in; docs/cli-packaging.md,
# "Start-up") plus the station tools; scripts/check-runtime-deps.sh compares it with `ldd`. libpq5
# is loaded at first use by the line store's commands (sync, --pg), so ldd does not list it.
set -euo pipefail

build_packages=(
  # toolchain
  build-essential cmake ninja-build pkg-config git
  # libraries
  libeigen3-dev libmodbus-dev libserialport-dev libboost-dev libsqlite3-dev libssl-dev
  libtomlplusplus-dev libcli11-dev nlohmann-json3-dev libfmt-dev libspdlog-dev libpq-dev
  # tests (openssl: the command line that checks an exported certificate as a customer would;
  # postgresql: the line store tests start a throwaway PostgreSQL server; chromium: the operator
  # panel's tests drive it headless, and scripts/panel-screenshots.sh)
  libgtest-dev libgmock-dev openssl postgresql chromium
  # fuzzing (scripts/fuzz.sh): clang, and its libFuzzer and sanitizer runtimes
  clang libclang-rt-14-dev
)

runtime_packages=(
  # shared libraries of compass-rig (besides libc6); libpq5 loaded by sync and --pg when used
  libmodbus5 libpq5
  # station tools: a Modbus client the project did not write, the sqlite shell
  mbpoll sqlite3
)

mode="${1:-all}"
case "$mode" in
  all) packages=("${build_packages[@]}" "${runtime_packages[@]}") ;;
  --runtime) packages=("${runtime_packages[@]}") ;;
  --list-runtime) printf '%s\n' "${runtime_packages[@]}"; exit 0 ;;
  *) echo "setup: unknown option '$mode' (use --runtime or --list-runtime)" >&2; exit 2 ;;
esac

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done

if [ "${#missing[@]}" -gt 0 ]; then
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
echo "setup: all ${#packages[@]} packages present"
