#!/usr/bin/env bash
# Runs build/rig/bench/line_store_benchmark against a local PostgreSQL server of its own: a new
# cluster in a temporary directory (run as the postgres user when root), on a Unix socket
# there, tuned as a line server would be (docs/line-store.md, "Benchmark"), stopped and removed
# afterwards. Durability is PostgreSQL's default: fsync, full-page writes, synchronous commit.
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
"${as_pg[@]}" "$bin/initdb" -D "$dir/data" -U postgres --auth=trust -E UTF8 --locale=C >/dev/null
"${as_pg[@]}" "$bin/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 120 start -o \
  "-k $dir -c listen_addresses= -c shared_buffers=1GB -c wal_buffers=64MB -c max_wal_size=16GB \
   -c checkpoint_timeout=30min -c checkpoint_completion_target=0.9 -c work_mem=64MB \
   -c maintenance_work_mem=256MB -c effective_cache_size=8GB" >/dev/null
psql="$bin/psql"
[ -x "$psql" ] || psql=$(command -v psql)
"${as_pg[@]}" "$psql" -h "$dir" -U postgres -d postgres -qc "CREATE DATABASE line" >/dev/null
"$bench" --pg "host=$dir user=postgres dbname=line" "$@"
