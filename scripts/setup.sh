#!/usr/bin/env bash
# Installs every build, test and station dependency of compass-rig from Debian 12 packages.
# This is the only place the list lives: .ci/run, README.md and docker/Dockerfile call it.
set -euo pipefail

packages=(
  # toolchain
  build-essential cmake ninja-build pkg-config git
  # libraries
  libeigen3-dev libmodbus-dev libserialport-dev libboost-dev libsqlite3-dev libssl-dev
  libtomlplusplus-dev libcli11-dev nlohmann-json3-dev libfmt-dev libspdlog-dev
  # tests
  libgtest-dev libgmock-dev
  # station tools: a Modbus client the project did not write, the sqlite shell
  mbpoll sqlite3
)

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
