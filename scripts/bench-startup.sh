#!/usr/bin/env bash
# Start-up time of compass-rig: the default build (libraries linked in, docs/cli-packaging.md,
# "Start-up") against the same sources linked dynamically (-DCOMPASS_STATIC_DEPS=OFF, built in
# build-dynamic/), measured side by side in one run: `compass-rig --version` RUNS times per
# round, the two binaries alternating round by round; the figures are the fastest round's mean
# (the least disturbed by other load) and the median round, in milliseconds per start: CPU time
# (user + system of the processes) and wall time, the bash loop's own fork and exec included
# (the same for both). /bin/true, a C program on libc alone, is measured the same way as the
# floor: what any process costs to start here.
# Usage: scripts/bench-startup.sh [--runs N] [--rounds R] [--no-build] [--baseline BINARY]
#   --baseline BINARY  compare with this binary (e.g. a kept build of an older revision) instead
#                      of building build-dynamic/
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
runs=100
rounds=7
build=1
baseline=""
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) runs=$2; shift 2 ;;
    --rounds) rounds=$2; shift 2 ;;
    --no-build) build=0; shift ;;
    --baseline) baseline=$2; shift 2 ;;
    *) echo "usage: $0 [--runs N] [--rounds R] [--no-build] [--baseline BINARY]" >&2; exit 2 ;;
  esac
done

fast="$root/build/rig/compass-rig"
dynamic="${baseline:-$root/build-dynamic/rig/compass-rig}"
dynamic_label="dynamic (-DCOMPASS_STATIC_DEPS=OFF)"
[ -n "$baseline" ] && dynamic_label="baseline ($baseline)"
if [ "$build" -eq 1 ]; then
  launcher=()
  command -v ccache >/dev/null && launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache)
  [ -f "$root/build/CMakeCache.txt" ] || cmake -S "$root" -B "$root/build" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo "${launcher[@]}" >/dev/null
  [ -n "$baseline" ] || [ -f "$root/build-dynamic/CMakeCache.txt" ] || cmake -S "$root" -B "$root/build-dynamic" -G Ninja \
    -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCOMPASS_STATIC_DEPS=OFF -DCOMPASS_BUILD_TESTS=OFF \
    -DCOMPASS_BUILD_BENCHMARKS=OFF "${launcher[@]}" >/dev/null
  cmake --build "$root/build" -j2 --target compass-rig >/dev/null
  [ -n "$baseline" ] || cmake --build "$root/build-dynamic" -j2 --target compass-rig >/dev/null
fi
for b in "$fast" "$dynamic"; do [ -x "$b" ] || { echo "bench-startup: $b missing (build it, or drop --no-build)" >&2; exit 1; }; done

# One round: `runs` starts; prints the mean wall time and the mean CPU time (user + system,
# what the processes themselves used, which other load on the machine hardly changes) of one
# start, in microseconds.
round() {
  local bin=$1
  local t0 t1 cpu
  t0=$(date +%s%N)
  cpu=$( (for ((i = 0; i < runs; i++)); do "$bin" --version >/dev/null; done; times) | tail -1)
  t1=$(date +%s%N)
  # `times`, second line: the children's user and system time, as 0m0.123s 0m0.045s.
  local user=${cpu%% *} sys=${cpu##* }
  to_us() { local m=${1%%m*} s=${1#*m}; s=${s%s}; echo $(((10#$m * 60000000) + 10#${s%.*} * 1000000 + 10#${s#*.} * 1000)); }
  echo "$(((t1 - t0) / runs / 1000)):$((($(to_us "$user") + $(to_us "$sys")) / runs))"
}

declare -A wall cpu
for ((r = 0; r < rounds; r++)); do
  for mode in dynamic fast floor; do
    bin=$dynamic
    [ "$mode" = fast ] && bin=$fast
    [ "$mode" = floor ] && bin=/bin/true
    result=$(round "$bin")
    wall[$mode]+="${result%%:*} "
    cpu[$mode]+="${result##*:} "
  done
done

ms() { printf '%d.%02d' $(($1 / 1000)) $((($1 % 1000) / 10)); }
libs() { ldd "$1" | grep -vc 'linux-vdso' || true; }
relocs() { LD_DEBUG=statistics "$1" --version 2>&1 >/dev/null | awk '/number of relocations:/ {print $NF; exit}'; }

sorted() { printf '%s\n' $1 | sort -n | tr '\n' ' '; }
echo "compass-rig --version: ${rounds} rounds of ${runs} starts, the builds alternating; ms per start"
printf '%-44s %9s %9s %9s %9s %7s %12s\n' "build" "cpu min" "cpu med" "wall min" "wall med" "shared" "relocations"
for mode in dynamic fast floor; do
  bin=$dynamic
  label=$dynamic_label
  if [ "$mode" = fast ]; then bin=$fast; label="default (libraries linked in)"; fi
  if [ "$mode" = floor ]; then bin=/bin/true; label="floor: /bin/true"; fi
  read -r -a c <<<"$(sorted "${cpu[$mode]}")"
  read -r -a w <<<"$(sorted "${wall[$mode]}")"
  printf '%-44s %9s %9s %9s %9s %7s %12s\n' "$label" "$(ms "${c[0]}")" "$(ms "${c[$((rounds / 2))]}")" \
    "$(ms "${w[0]}")" "$(ms "${w[$((rounds / 2))]}")" "$(libs "$bin")" "$(relocs "$bin")"
done
echo "(cpu: user + system time of the processes; wall includes waiting for a core; load average $(cut -d' ' -f1-3 /proc/loadavg), $(nproc) cores)"
