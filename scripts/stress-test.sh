#!/usr/bin/env bash
# The test suite on a loaded machine: two CPU hogs run (and are killed on exit, however the
# script ends) while the whole suite runs once, then the timing-sensitive tests of every test
# binary are repeated until one fails, up to 20 times each. A test that holds only on an idle
# machine fails here. Exit 0 when both phases pass.
#
# Usage: scripts/stress-test.sh [--build-dir DIR] [--repeat N] [--tests REGEX]
#   --build-dir DIR  an existing build tree (default: build/, configured and built if needed)
#   --repeat N       repetitions of each timing-sensitive test (default 20)
#   --tests REGEX    which tests to repeat (ctest -R; default: the suites below)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
build_dir="$root/build"
repeat=20
# Suites that run real time, real sockets, ptys, threads or child processes: the simulator and
# the drivers, the record writer, whole station runs, the command line as a process, the
# station claims, the crash tests, the station engine and its recorder, concurrent store creation.
tests='^(SimWorld|SimRig|SimModbusServer|ModbusTurntable|ModbusFaults|ModbusEncoder|ModbusRtu|Mbpoll|CompassSerial|CompassRoundTrip|RecordWriter|RunStoreCrash|StationRun|CompassRigProcess|SimCommand|LockDir|Recorder|StationEngine|StopToken|RunStoreCreation)\.'

while [ $# -gt 0 ]; do
  case "$1" in
    --build-dir) build_dir=$(cd "$2" && pwd); shift 2 ;;
    --repeat) repeat=$2; shift 2 ;;
    --tests) tests=$2; shift 2 ;;
    -h|--help) sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "stress-test.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
case "$repeat" in
  ''|*[!0-9]*|0) echo "stress-test.sh: --repeat needs a positive integer, got '$repeat'" >&2; exit 2 ;;
esac

# Build first, before the machine is loaded.
if [ "$build_dir" = "$root/build" ]; then
  bash "$root/scripts/build.sh"
elif [ -f "$build_dir/CMakeCache.txt" ]; then
  cmake --build "$build_dir" -j2
else
  echo "stress-test.sh: $build_dir is not a build tree (no CMakeCache.txt)" >&2
  exit 2
fi

hogs=()
stop_hogs() {
  for pid in "${hogs[@]}"; do kill "$pid" 2>/dev/null || true; done
  for pid in "${hogs[@]}"; do wait "$pid" 2>/dev/null || true; done
  hogs=()
}
trap stop_hogs EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
for _ in 1 2; do
  yes > /dev/null &
  hogs+=($!)
done
echo "stress-test.sh: two CPU hogs running (pids ${hogs[*]}); load: $(cut -d' ' -f1-3 /proc/loadavg)"

status=0
echo "stress-test.sh: 1/2 the whole suite under load"
if ! ctest --test-dir "$build_dir" -j2 --timeout 600 --output-on-failure; then
  status=1
fi
echo "stress-test.sh: 2/2 the timing-sensitive tests, until one fails, up to $repeat times each: $tests"
if ! ctest --test-dir "$build_dir" -j2 --timeout 600 --output-on-failure --repeat "until-fail:$repeat" -R "$tests"; then
  status=1
fi
echo "stress-test.sh: load at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
if [ "$status" -eq 0 ]; then
  echo "stress-test.sh: passed (whole suite, then $repeat repeats of the timing-sensitive tests, with two CPU hogs)"
else
  echo "stress-test.sh: FAILED (see the failures above)"
fi
exit "$status"
