#!/usr/bin/env bash
# Sets up, builds and runs the whole test suite. With --sanitize: the ASan+UBSan build.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bash "$root/scripts/setup.sh"
build_dir="$root/build"
if [ "${1:-}" = "--sanitize" ]; then
  bash "$root/scripts/build.sh" --sanitize
  build_dir="$root/build-asan"
  export ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
else
  bash "$root/scripts/build.sh"
fi
ctest --test-dir "$build_dir" --output-on-failure -j2 --timeout 600
