#!/usr/bin/env bash
# The bad-input catalogue (docs/bad-input.md): runs every bad input of the catalogue against the
# built compass-rig and records the exit code and the exact message each gets.
#   scripts/bad-input-catalogue.sh --write [--binary PATH]   regenerate docs/bad-input.md
#   scripts/bad-input-catalogue.sh --check [--binary PATH]   fail if the page and the binary differ
# Either fails when a message is not exactly one line on stderr, or when a bad input exits 0.
# Needs the sqlite3 shell (setup.sh's runtime list) for the database fixtures; without it
# --check exits 77 (skipped). ctest runs --check (test bad_input_catalogue).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
mode=""
bin="$root/build/rig/compass-rig"
while [ $# -gt 0 ]; do
  case "$1" in
    --write|--check) mode=$1; shift ;;
    --binary) bin=$2; shift 2 ;;
    *) echo "usage: $0 --write|--check [--binary PATH]" >&2; exit 2 ;;
  esac
done
[ -n "$mode" ] || { echo "usage: $0 --write|--check [--binary PATH]" >&2; exit 2; }
[ -x "$bin" ] || { echo "bad-input-catalogue: $bin is not an executable (build compass-rig first)" >&2; exit 2; }
bin=$(cd "$(dirname "$bin")" && pwd)/$(basename "$bin")
if ! command -v sqlite3 >/dev/null; then
  echo "bad-input-catalogue: the sqlite3 shell is missing (scripts/setup.sh installs it)" >&2
  exit 77
fi
page="$root/docs/bad-input.md"

DIR=$(mktemp -d "${TMPDIR:-/tmp}/compass-bad-input.XXXXXX")
export COMPASS_RIG_LOCK_DIR="$DIR/locks"
sims=()
cleanup() {
  for p in "${sims[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
  chmod -R u+w "$DIR" 2>/dev/null || true
  rm -rf "$DIR"
}
trap cleanup EXIT
cd "$DIR"

# ---- fixtures ----
"$bin" calibrate --generate-example good.csv >/dev/null 2>&1
head -1 good.csv > header-only.csv
printf '' > empty.csv
{ head -1 good.csv | sed 's/,mz//'; sed -n '2,30p' good.csv | cut -d, -f1-5,7-; } > missing-column.csv
{ echo "heading_deg,pitch_deg,roll_deg,mx,my,mz,ax,ay,az,mx"; sed -n '2,30p' good.csv | sed 's/$/,1/'; } > duplicate-column.csv
{ head -21 good.csv; sed -n '22p' good.csv | awk -F, -v OFS=, '{$4="12,5"; print}'; } > extra-cell.csv
{ head -21 good.csv; sed -n '22p' good.csv | awk -F, -v OFS=, '{$5="abc"; print}'; sed -n '23,40p' good.csv; } > not-a-number.csv
{ head -21 good.csv; sed -n '22p' good.csv | awk -F, -v OFS=, '{$6="nan"; print}'; sed -n '23,40p' good.csv; } > nan.csv
{ head -21 good.csv; sed -n '22p' good.csv | awk -F, -v OFS=, '{$7="1e999"; print}'; sed -n '23,40p' good.csv; } > out-of-range.csv
{ head -21 good.csv; sed -n '22p' good.csv | awk -F, -v OFS=, '{$2="95"; print}'; sed -n '23,40p' good.csv; } > pitch-95.csv
head -6 good.csv > too-few-rows.csv
{ head -1 good.csv; sed -n '2,21p' good.csv | cut -d, -f4- | sed 's/^/,,,/'; sed -n '22,40p' good.csv; } > mixed-truth.csv
{ head -21 good.csv; printf '6,-90,0,\x1b[31m27.3\x1b[0m,15.8,-40.5,-9.98,0.03,0.02\n'; } > control-characters.csv
head -c 3000 /dev/zero | tr '\0' '\377' > binary.csv
mkdir -p a-directory.csv out-dir

# Station configurations: the example station's, with one thing wrong in each. Its positions
# file is copied here: the cases run as nobody read it, and the checkout's own directory (e.g. a
# mktemp -d clone, mode 0700) need not be readable by nobody.
cp "$root/docs/examples/verify-positions.csv" verify-positions.csv
station() {  # station NAME [sed-expression] : the example station, edited
  sed -e "s|^file = \"verify-positions.csv\"|file = \"$DIR/verify-positions.csv\"|" \
      -e "s|^db = \"station.db\"|db = \"$DIR/station.db\"|" -e 's|^report_dir = "reports"|report_dir = ""|' \
      ${2:+-e "$2"} "$root/docs/examples/station.toml" > "$1"
}
station ok.toml
station unknown-key.toml 's/^unit_id = 1$/unit_id = 1\nprot = 1502/'
station unknown-section.toml
printf '\n[extras]\nx = 1\n' >> unknown-section.toml
station wrong-type.toml 's/^max_heading_error_deg = 0.5/max_heading_error_deg = "tight"/'
station out-of-range.toml 's/^port = 1502$/port = 70000/'
station bad-choice.toml 's/^transport = "tcp"$/transport = "udp"/'
station bad-preset.toml 's/^preset = "paper46"/preset = "paper64"/'
station positions-missing.toml "s|^file = .*|file = \"no-such-positions.csv\"|"
station positions-dev-zero.toml 's|^file = .*|file = "/dev/zero"|'
printf 'heading_deg,pitch_deg,roll_deg\n15,0,0\n45,abc,0\n' > bad-positions.csv
station positions-bad-number.toml "s|^file = .*|file = \"bad-positions.csv\"|"
printf 'heading_deg,pitch_deg,roll_deg\n15,0,0\n45,75,0\n' > steep-positions.csv
station outside-travel.toml "s|^file = .*|file = \"steep-positions.csv\"|;s/^pitch_max_deg = 90.0/pitch_max_deg = 60.0/"
printf 'heading_deg,pitch_deg,roll_deg\n6,-90,0\n' > calibration-positions.csv
station verify-reuses-calibration.toml "s|^file = .*|file = \"calibration-positions.csv\"|"
station same-unit-id.toml 's/^unit_id = 2$/unit_id = 1/'
station syntax-error.toml 's/^port = 1502$/port = = 1502/'
station quoted-key-newline.toml 's/^unit_id = 1$/unit_id = 1\n"a\\nb" = 2/'
station non-ascii.toml 's/^unit_id = 1$/unit_id = 1 \xd0\x99/'
station heartbeat-too-slow.toml 's/^port = 1502$/port = 1502\nheartbeat_period_ms = 2000/'
printf 'not = [toml\n' > broken.toml

# Simulated rigs (compass-rig sim) for the device faults, each on a free port, its compass behind
# a link in DIR. start_sim NAME SERIAL 'more TOML'; sets $port.
start_sim() {
  printf '[sim]\ntime_scale = 40.0\n[server]\nport = 0\n[compass]\nserial = "%s"\nlink_path = "%s"\n%s\n' \
    "$2" "$DIR/$1-compass" "$3" > "$1-sim.toml"
  "$bin" sim --config "$1-sim.toml" --print-json > "$1-sim.json" 2> "$1-sim.err" &
  sims+=($!)
  for _ in $(seq 1 500); do
    [ -s "$1-sim.json" ] && break
    sleep 0.02
  done
  port=$(sed -n 's/.*"port": *\([0-9]*\).*/\1/p' "$1-sim.json")
  [ -n "$port" ] || { echo "bad-input-catalogue: the simulator did not start: $(cat "$1-sim.err")" >&2; exit 1; }
}
sim_station() {  # sim_station NAME PORT [sed-expression]: the example station on this simulator
  station "$1.toml" "s/^port = 1502$/port = $2/;s|^port = \"/tmp/compass-rig-example-compass\"|port = \"$DIR/$1-compass\"|;s/^reconnect_timeout_s = .*//${3:+;$3}"
  sed -i "s/^\[turntable\]$/[turntable]\nreconnect_timeout_s = 2\nfault_abort_after_s = 2/;s/^sample_timeout_ms = 1000$/sample_timeout_ms = 500\nreopen_timeout_s = 1/" "$1.toml"
}

# A store with one complete run of SIM-0001, and damaged ones.
"$bin" demo --db good.db --time-scale 100 --quiet >/dev/null 2>&1
printf 'this is not an SQLite database\n%.0s' $(seq 1 200) > not-a-database.db
sqlite3 foreign.db 'CREATE TABLE t(x); INSERT INTO t VALUES (1);'
cp good.db newer.db && sqlite3 newer.db 'PRAGMA user_version = 999;'
cp good.db truncated.db && truncate -s 8192 truncated.db
cp good.db linked.db && ln linked.db linked-too.db
# Read-only stores: a file without write permission, and a directory without it (where SQLite
# cannot make the store's -wal and -shm). Root ignores permissions, so as root these cases run
# as nobody, which owns them (with a copy of the binary nobody can reach).
mkdir ro-file ro-dir
cp good.db ro-file/good.db
cp good.db ro-dir/good.db
as_user=()
if [ "$(id -u)" -eq 0 ]; then
  chmod 755 "$DIR"
  cp "$bin" "$DIR/compass-rig-copy"
  chown -R nobody:nogroup ro-file ro-dir
  as_user=(setpriv --reuid=nobody --regid=nogroup --clear-groups)
fi
chmod 444 ro-file/good.db
chmod 555 ro-dir

# ---- the cases ----
cases=()   # "category<TAB>what<TAB>command<TAB>exit<TAB>message"
failures=0
normalise() {
  sed -e "s|$DIR|DIR|g" -e "s|$root|SRC|g" -e 's/pid [0-9]*/pid N/g' \
      -e 's/since [0-9T:.-]*Z/since TIME/g' -e 's/[0-9]* connection attempts/N connection attempts/g' \
      ${port:+-e "s/:$port\\b/:PORT/g" -e "s/port $port\\b/port PORT/g"}
}
case_() {  # case_ CATEGORY WHAT ARGS... (run in DIR)
  local category=$1 what=$2
  shift 2
  local code=0
  local run=("$bin")
  [ -z "${CASE_AS_USER:-}" ] || [ ${#as_user[@]} -eq 0 ] || run=("${as_user[@]}" "$DIR/compass-rig-copy")
  rm -f out.txt err.txt
  "${run[@]}" "$@" > "${CASE_STDOUT:-out.txt}" 2> err.txt < /dev/null || code=$?
  local lines
  lines=$(awk 'END { print NR }' err.txt)
  local message
  message=$(normalise < err.txt)
  local shown=""
  for a in "$@"; do
    if [ -z "$a" ] || [[ "$a" =~ [^A-Za-z0-9_./=:,+@%-] ]]; then shown+=" $(printf '%q' "$a")"; else shown+=" $a"; fi
  done
  shown="compass-rig$(printf '%s' "$shown" | normalise)"
  if [ "$code" -eq 0 ]; then
    echo "bad-input-catalogue: $what: exit 0 ($shown)" >&2
    failures=$((failures + 1))
  fi
  if [ "$lines" -ne 1 ] || [ "$(tail -c 1 err.txt | od -An -c | tr -d ' ')" != '\n' ]; then
    echo "bad-input-catalogue: $what: $lines lines on stderr, not one ($shown):" >&2
    sed 's/^/  | /' err.txt >&2
    failures=$((failures + 1))
  fi
  cases+=("$category"$'\t'"$what"$'\t'"$shown"$'\t'"$code"$'\t'"$message")
}

C="Command line"
case_ "$C" "no subcommand"
case_ "$C" "unknown subcommand" frobnicate
case_ "$C" "unknown option" calibrate --frob
case_ "$C" "an option with a line break in it" calibrate $'--x\ny'
case_ "$C" "missing required option" run --config ok.toml
case_ "$C" "unknown method" calibrate --input good.csv --method magic --output cal.json
case_ "$C" "option value out of range" demo --time-scale 0
case_ "$C" "option value not a number" sim --port abc
case_ "$C" "port out of range" sim --port 70000

C="Unit serial (--unit)"
case_ "$C" "empty" run --config ok.toml --unit ''
case_ "$C" "a path" run --config ok.toml --unit ../../x
case_ "$C" "a space" run --config ok.toml --unit 'SN 1'
case_ "$C" "starts with a dot" run --config ok.toml --unit .hidden
case_ "$C" "a line break" run --config ok.toml --unit $'SN\n1'
case_ "$C" "not ASCII" run --config ok.toml --unit $'SN\xc3\x841'
case_ "$C" "65 characters" run --config ok.toml --unit "$(printf 'A%.0s' $(seq 1 65))"

C="Samples CSV (calibrate --input)"
case_ "$C" "no such file" calibrate --input missing.csv --output cal.json
case_ "$C" "a directory" calibrate --input a-directory.csv --output cal.json
case_ "$C" "empty file" calibrate --input empty.csv --output cal.json
case_ "$C" "header only" calibrate --input header-only.csv --output cal.json
case_ "$C" "binary bytes" calibrate --input binary.csv --output cal.json
case_ "$C" "missing column" calibrate --input missing-column.csv --output cal.json
case_ "$C" "duplicate column" calibrate --input duplicate-column.csv --output cal.json
case_ "$C" "a row with an extra cell" calibrate --input extra-cell.csv --output cal.json
case_ "$C" "a cell that is not a number" calibrate --input not-a-number.csv --output cal.json
case_ "$C" "nan" calibrate --input nan.csv --output cal.json
case_ "$C" "1e999" calibrate --input out-of-range.csv --output cal.json
case_ "$C" "terminal escapes in a cell" calibrate --input control-characters.csv --output cal.json
case_ "$C" "pitch 95" calibrate --input pitch-95.csv --method reference --output cal.json
case_ "$C" "angles on some rows only" calibrate --input mixed-truth.csv --output cal.json
case_ "$C" "too few rows" calibrate --input too-few-rows.csv --output cal.json
case_ "$C" "the reference fit without angles" calibrate --input missing-column.csv --method reference --output cal.json

C="Station configuration (run --config)"
case_ "$C" "no such file" run --config missing.toml --unit SN1
case_ "$C" "a directory" run --config out-dir --unit SN1
case_ "$C" "not a regular file" run --config /dev/null --unit SN1
case_ "$C" "TOML syntax error" run --config syntax-error.toml --unit SN1
case_ "$C" "not TOML at all" run --config broken.toml --unit SN1
case_ "$C" "unknown key" run --config unknown-key.toml --unit SN1
case_ "$C" "unknown section" run --config unknown-section.toml --unit SN1
case_ "$C" "a quoted key with a line break" run --config quoted-key-newline.toml --unit SN1
case_ "$C" "a non-ASCII character outside a string" run --config non-ascii.toml --unit SN1
case_ "$C" "wrong type" run --config wrong-type.toml --unit SN1
case_ "$C" "value out of range" run --config out-of-range.toml --unit SN1
case_ "$C" "heartbeat slower than the watchdog allows" run --config heartbeat-too-slow.toml --unit SN1
case_ "$C" "not one of the choices" run --config bad-choice.toml --unit SN1
case_ "$C" "unknown preset" run --config bad-preset.toml --unit SN1
case_ "$C" "positions file missing" run --config positions-missing.toml --unit SN1
case_ "$C" "positions file /dev/zero" run --config positions-dev-zero.toml --unit SN1
case_ "$C" "positions file with a bad number" run --config positions-bad-number.toml --unit SN1
case_ "$C" "a position outside the travel" run --config outside-travel.toml --unit SN1
case_ "$C" "verification on a calibration position" run --config verify-reuses-calibration.toml --unit SN1
case_ "$C" "table and encoder on one unit id" run --config same-unit-id.toml --unit SN1

C="Run store (--db)"
case_ "$C" "no such store (read)" export --db missing.db --unit SIM-0001 --format csv
case_ "$C" "no such store (replay)" replay --db typo.db
case_ "$C" "a directory" verify --db out-dir
case_ "$C" "not a database" verify --db not-a-database.db
case_ "$C" "another application's SQLite file" export --db foreign.db --unit SIM-0001 --format csv
case_ "$C" "a newer schema" report --db newer.db --output report.html
case_ "$C" "truncated" verify --db truncated.db
case_ "$C" "two hard links" run --config ok.toml --unit SIM-0001 --db linked.db
CASE_AS_USER=1 case_ "$C" "a read-only file (run)" run --config ok.toml --unit SIM-0001 --db ro-file/good.db
CASE_AS_USER=1 case_ "$C" "in a read-only directory (run)" run --config ok.toml --unit SIM-0001 --db ro-dir/good.db
case_ "$C" "unknown unit" export --db good.db --unit SIM-9999 --format csv
case_ "$C" "unknown run" export --db good.db --unit SIM-0001 --run 99 --format csv
case_ "$C" "unknown format" export --db good.db --unit SIM-0001 --format xml

C="Output targets (-o / --output)"
case_ "$C" "a directory that does not exist" calibrate --input good.csv --output no-such-dir/cal.json
case_ "$C" "a directory" calibrate --input good.csv --output out-dir
case_ "$C" "a full device" export --db good.db --unit SIM-0001 --format json --output /dev/full
CASE_STDOUT=/dev/full case_ "$C" "a full standard output (> /dev/full)" export --db good.db --unit SIM-0001 --format csv --output -
case_ "$C" "report into a directory" report --db good.db --unit SIM-0001 --output out-dir

C="Devices (run against compass-rig sim)"
station refused.toml 's/^port = 1502$/port = 9/'
case_ "$C" "nothing listening on the table's port" run --config refused.toml --unit SIM-0001 --db "$DIR/refused.db"
start_sim wrong-unit SIM-0042 ''
sim_station wrong-unit "$port"
case_ "$C" "another unit on the port" run --config wrong-unit.toml --unit SIM-0001 --db "$DIR/wrong-unit.db"
start_sim exception4 SIM-0001 $'[faults.modbus]\nexception_code = 4\nexception_address = 6\nexception_unit_id = 2\nexception_register = "input"'
sim_station exception4 "$port"
case_ "$C" "Modbus exception 4 on every encoder read" run --config exception4.toml --unit SIM-0001 --db "$DIR/e4.db"
start_sim exception6 SIM-0001 $'[faults.modbus]\nexception_code = 6\nexception_requests = 100000000'
sim_station exception6 "$port"
case_ "$C" "Modbus exception 6 (busy) on every request" run --config exception6.toml --unit SIM-0001 --db "$DIR/e6.db"
start_sim timeout SIM-0001 $'[faults.modbus]\nno_reply_for_ms = 3600000'
sim_station timeout "$port"
case_ "$C" "Modbus requests never answered" run --config timeout.toml --unit SIM-0001 --db "$DIR/timeout.db"
start_sim closing SIM-0001 $'[faults.modbus]\naccept_and_close = -1'
sim_station closing "$port"
case_ "$C" "a peer that accepts and closes every connection" run --config closing.toml --unit SIM-0001 --db "$DIR/closing.db"
start_sim garbage SIM-0001 $'[compass.faults]\ngarbage_rate = 1.0\nbad_checksum_rate = 1.0'
sim_station garbage "$port"
case_ "$C" "serial garbage on every sentence" run --config garbage.toml --unit SIM-0001 --db "$DIR/garbage.db"
start_sim absurd SIM-0001 $'[compass.faults]\nabsurd_rate = 1.0'
sim_station absurd "$port"
case_ "$C" "absurd values in every sample" run --config absurd.toml --unit SIM-0001 --db "$DIR/absurd.db"
station no-port.toml 's|^port = "/tmp/compass-rig-example-compass"|port = "/dev/no-such-port"|'
start_sim noport SIM-0001 ''
sed -i "s/^port = 1502$/port = $port/" no-port.toml
case_ "$C" "no such serial port" run --config no-port.toml --unit SIM-0001 --db "$DIR/noport.db"
station silent-port.toml 's|^port = "/tmp/compass-rig-example-compass"|port = "/dev/null"|'
sed -i "s/^port = 1502$/port = $port/" silent-port.toml
case_ "$C" "a serial port where nothing answers" run --config silent-port.toml --unit SIM-0001 --db "$DIR/silent.db"

C="Simulator configuration (sim --config)"
printf '[table]\nmax_rate = 10\n' > sim-unknown-key.toml
case_ "$C" "unknown key" sim --config sim-unknown-key.toml --port 0
printf '[sim]\ntime_scale = -1\n' > sim-out-of-range.toml
case_ "$C" "value out of range" sim --config sim-out-of-range.toml --port 0
printf '[compass.faults]\ngarbage_rate = 2\n' > sim-bad-rate.toml
case_ "$C" "a probability above 1" sim --config sim-bad-rate.toml --port 0
case_ "$C" "a port in use" sim --port "$port"

# ---- the page ----
render() {
  cat <<'EOF'
# Bad input: what each one gets

Every bad input compass-rig has been tried with, and the exact message it gets: one line on
stderr, and a non-zero exit (1 bad input or a device or store refused, 3 a fit that cannot
succeed, 4 a run stopped resumable; [station.md](station.md#exit-codes)). Nothing is sent to a
device and no store is opened before the command line and the configuration passed; no bad input
leaves a partial output file or loses recorded data.

This page is generated: `scripts/bad-input-catalogue.sh --write` runs each case against the built
`compass-rig` and writes it; `--check` (the ctest test `bad_input_catalogue`) runs them again
and fails when a message differs from this page, is not exactly one line, or a bad input exits 0.
In the commands and messages, `DIR` is the scratch directory the cases run in, `SRC` the source
tree, `PORT` the port of the simulator a case runs against, `pid N` and `since TIME` what
differs between runs, and `N connection attempts` a count that depends on timing. Device cases
run against `compass-rig sim` with the fault in its configuration ([simulator.md](simulator.md))
and a station with short bounds (`reconnect_timeout_s = 2`, `fault_abort_after_s = 2`,
`reopen_timeout_s = 1`).

The read-only stores are run as `nobody` when the catalogue runs as root (root ignores
permissions); `verify`, `export` and `report` read such stores (`tests/db/read_only_test.cpp`).
Not here, because they cannot be made the same on every machine: a disk that fills up during a
run, and signals (`tests/rig/cli_process_test.cpp`). Faults during a run are in
[fault-matrix.md](fault-matrix.md).
EOF
  local current=""
  for c in "${cases[@]}"; do
    IFS=$'\t' read -r category what shown code message <<<"$c"
    if [ "$category" != "$current" ]; then
      current=$category
      printf '\n## %s\n\n| input | command | exit | message |\n|---|---|---|---|\n' "$category"
    fi
    printf '| %s | `%s` | %s | `%s` |\n' "$what" "${shown//|/\\|}" "$code" "${message//|/\\|}"
  done
}

if [ "$mode" = "--write" ]; then
  render > "$page"
  echo "wrote $page (${#cases[@]} cases)"
else
  if ! render | diff -u "$page" - > catalogue.diff; then
    echo "bad-input-catalogue: docs/bad-input.md differs from what compass-rig says now (--write regenerates it):" >&2
    cat catalogue.diff >&2
    failures=$((failures + 1))
  else
    echo "bad-input-catalogue: ${#cases[@]} cases, every message as in docs/bad-input.md"
  fi
fi
[ "$failures" -eq 0 ]
