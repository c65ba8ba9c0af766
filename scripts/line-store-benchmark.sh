#!/usr/bin/env bash
# Runs build/rig/bench/line_store_benchmark against a local PostgreSQL server of its own: a new
# cluster in a temporary directory (run as the postgres user when root), on a Unix socket
# there, tuned as a line server would be (docs/line-store.md, "Benchmark"), stopped and removed
# afterwards. Durability is PostgreSQL's default: fsync, full-page writes, synchronous commit.
# The server keeps the heap memory its statements free (glibc's MALLOC_TOP_PAD_,
# MALLOC_TRIM_THRESHOLD_, MALLOC_MMAP_THRESHOLD_; docs/line-store.md, "Benchmark");
# LINE_STORE_PG_ENV="" starts it with glibc's defaults instead, LINE_STORE_PG_ENV="VAR=... ..."
# with other variables.
#   scripts/line-store-benchmark.sh [BENCHMARK OPTIONS]   e.g. --stations 100 --units 100 --jobs 2
# LINE_STORE_BENCHMARK=PATH runs another build of the benchmark (e.g. a copy built before a
# change, for a side-by-side comparison on the same stores with --dir DIR --reuse).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bench="${LINE_STORE_BENCHMARK:-$root/build/rig/bench/line_store_benchmark}"
[ -x "$bench" ] || { echo "line-store-benchmark: build $bench first (scripts/build.sh)" >&2; exit 1; }
# The server binaries: Debian's newest /usr/lib/postgresql/N/bin, else postgres on PATH (links resolved).
bin=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)
if [ -z "$bin" ] && command -v postgres >/dev/null; then bin=$(dirname "$(readlink -f "$(command -v postgres)")"); fi
[ -n "$bin" ] && [ -x "$bin/initdb" ] && [ -x "$bin/pg_ctl" ] ||
  { echo "line-store-benchmark: PostgreSQL is not installed (scripts/setup.sh)" >&2; exit 1; }
dir=$(mktemp -d /tmp/compass-line-bench-pg.XXXXXX)
chmod 755 "$dir"
as_pg=()
if [ "$(id -u)" -eq 0 ]; then chown postgres: "$dir"; as_pg=(runuser -u postgres --); fi
cleanup() {
  "${as_pg[@]}" "$bin/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null 2>&1 || true
  rm -rf "$dir"
}
trap cleanup EXIT
# A sync's COPY of one run allocates its batch of up to 1,000 tuples and their slots and frees
# them at the end of the statement; above 128 kB glibc hands that back to the kernel, so every
# run's COPY faulted the same memory in again (a quarter of the server's CPU in a sync).
read -r -a pg_env <<<"${LINE_STORE_PG_ENV-MALLOC_TOP_PAD_=67108864 MALLOC_TRIM_THRESHOLD_=268435456 MALLOC_MMAP_THRESHOLD_=67108864}"
"${as_pg[@]}" "$bin/initdb" -D "$dir/data" -U postgres --auth=trust -E UTF8 --locale=C >/dev/null
env "${pg_env[@]}" "${as_pg[@]}" "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 120 start -o \
  "-k $dir -c listen_addresses= -c shared_buffers=1GB -c wal_buffers=64MB -c max_wal_size=16GB \
   -c checkpoint_timeout=30min -c checkpoint_completion_target=0.9 -c work_mem=64MB \
   -c maintenance_work_mem=256MB -c effective_cache_size=8GB" >/dev/null
psql="$bin/psql"
[ -x "$psql" ] || psql=$(command -v psql)
"${as_pg[@]}" "$psql" -h "$dir" -U postgres -d postgres -qc "CREATE DATABASE line" >/dev/null
"$bench" --pg "host=$dir user=postgres dbname=line" "$@"
