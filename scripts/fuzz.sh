#!/usr/bin/env bash
# Builds the libFuzzer targets of tests/fuzz with clang (ASan + UBSan) in build-fuzz/ and runs
# each for a bounded time, starting from its seed corpus (and dictionary). Fails on the first
# target that crashes, leaks, times out or breaks a check; the input that did is left in
# build-fuzz/artifacts/<target>/ (add it to tests/fuzz/corpus/<target>/ once fixed).
# Usage: scripts/fuzz.sh [seconds per target, default 60] [target...]
# Environment: FUZZ_BUILD_DIR (default build-fuzz), FUZZ_JOBS (parallel build jobs, default 2).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
seconds=${1:-60}
shift || true
build_dir=${FUZZ_BUILD_DIR:-$root/build-fuzz}
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(compass_sentence modbus_registers samples_csv station_config)

clang=${CLANGXX:-$(command -v clang++ || command -v clang++-14 || true)}
if [ -z "$clang" ]; then
  echo "fuzz.sh: clang++ not found (Debian: apt-get install clang)" >&2
  exit 1
fi
launcher=()
if command -v ccache >/dev/null; then launcher=(-DCMAKE_CXX_COMPILER_LAUNCHER=ccache); fi
if [ ! -f "$build_dir/CMakeCache.txt" ]; then
  cmake -S "$root" -B "$build_dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo -DCMAKE_CXX_COMPILER="$clang" \
    -DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -g" -DCOMPASS_FUZZ=ON "${launcher[@]}" >/dev/null
fi
binaries=()
for t in "${targets[@]}"; do binaries+=("fuzz_$t"); done
cmake --build "$build_dir" -j"${FUZZ_JOBS:-2}" --target "${binaries[@]}"

export ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1:abort_on_error=1}
export UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}
status=0
for t in "${targets[@]}"; do
  work="$build_dir/corpus/$t"      # what the fuzzer learns goes here, the seeds stay as they are
  artifacts="$build_dir/artifacts/$t/"
  mkdir -p "$work" "$artifacts"
  dict=()
  [ -f "$root/tests/fuzz/$t.dict" ] && dict=(-dict="$root/tests/fuzz/$t.dict")
  log="$build_dir/fuzz-$t.log"
  echo "== fuzz_$t: ${seconds} s"
  if "$build_dir/tests/fuzz/fuzz_$t" "${dict[@]}" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 \
       -max_len=8192 -print_final_stats=1 -artifact_prefix="$artifacts" "$work" "$root/tests/fuzz/corpus/$t" \
       >"$log" 2>&1; then
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log")
    rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log")
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1)
    echo "   ok: ${execs:-?} runs (${rate:-?}/s), ${cov:-cov: ?}, corpus $(ls "$work" | wc -l) files"
  else
    status=1
    echo "   FAILED (log: $log, input: $(ls -t "$artifacts" | head -1)):"
    grep -E -A1 'fuzz check failed|runtime error|Assertion|ERROR: (AddressSanitizer|LeakSanitizer|libFuzzer)' "$log" |
      head -6 | sed 's/^/   /'
  fi
done
exit $status
