#!/usr/bin/env bash
# Runs the fault matrix (tests/rig/fault_matrix_test.cpp) and writes docs/fault-matrix.md from
# its outcome. Every fault of the simulators at three moments of a run, the compass-rig binary
# against an in-process simulated rig; a few minutes. Fails when a cell fails (the page is
# written all the same, with the failed cells marked).
# Usage: scripts/fault-matrix.sh [--build-dir DIR] [--jobs N] [--rows TEXT]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
build_dir="$root/build"
while [ $# -gt 0 ]; do
  case "$1" in
    --build-dir) build_dir=$2; shift 2 ;;
    --jobs) export COMPASS_FAULT_MATRIX_JOBS=$2; shift 2 ;;
    --rows) export COMPASS_FAULT_MATRIX_ROWS=$2; shift 2 ;;
    *) echo "usage: $0 [--build-dir DIR] [--jobs N] [--rows TEXT]" >&2; exit 2 ;;
  esac
done
if [ ! -f "$build_dir/CMakeCache.txt" ]; then
  cmake -S "$root" -B "$build_dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo
fi
cmake --build "$build_dir" -j2 --target compass-rig test_fault_matrix
page="$root/docs/fault-matrix.md"
[ -z "${COMPASS_FAULT_MATRIX_ROWS:-}" ] || page="$build_dir/fault-matrix-rows.md"  # a partial run leaves the page alone
COMPASS_FAULT_MATRIX_DOC="$page" "$build_dir/tests/test_fault_matrix"
echo "wrote $page"
