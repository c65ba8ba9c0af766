#!/usr/bin/env bash
# Renders a report page (compass-rig report --output FILE.html) to a PNG with Debian's headless
# chromium, as a person sees it in a browser; with --pdf, to a PDF as it prints (A4, the print
# rules, the serial and page numbers in the page margins).
#
# Usage: scripts/screenshot.sh [--width PX] [--height PX] [--pdf] REPORT.html OUTPUT.png|OUTPUT.pdf
#   --width   viewport width in CSS pixels (default 1280)
#   --height  viewport height: the part of the page captured (default 2000)
#   --pdf     print to PDF instead of a screenshot
# $COMPASS_CHROMIUM names the browser (default: chromium on PATH). The browser gets a scratch
# profile that is removed afterwards, fetches nothing (the report is self-contained) and runs
# without its sandbox, which needs user namespaces a container or root does not have.
#
# The docs' pictures: scripts/screenshot.sh --docs regenerates docs/images/report-*.png from a
# demo run (build/rig/compass-rig, or $COMPASS_RIG) and a replay with the ellipsoid method.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
width=1280
height=2000
pdf=0
docs=0
while [ $# -gt 0 ]; do
  case "$1" in
    --width) width="$2"; shift 2 ;;
    --height) height="$2"; shift 2 ;;
    --pdf) pdf=1; shift ;;
    --docs) docs=1; shift ;;
    -h|--help) sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    --) shift; break ;;
    -*) echo "screenshot: unknown option $1 (see --help)" >&2; exit 2 ;;
    *) break ;;
  esac
done

browser="${COMPASS_CHROMIUM:-$(command -v chromium || true)}"
if [ -z "$browser" ] || [ ! -x "$browser" ]; then
  echo "screenshot: chromium is not installed (scripts/setup.sh installs it; or set COMPASS_CHROMIUM)" >&2
  exit 1
fi

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT

# render INPUT.html OUTPUT
render() {
  local input output
  input=$(realpath "$1")
  output=$(realpath -m "$2")
  if [ ! -f "$input" ]; then
    echo "screenshot: $1: no such file" >&2
    exit 1
  fi
  mkdir -p "$(dirname "$output")"
  rm -f "$output"
  local common=(--headless=new --no-sandbox --disable-gpu --disable-dev-shm-usage --no-first-run
    --no-default-browser-check --disable-extensions --disable-background-networking
    --disable-component-update --disable-sync --mute-audio --hide-scrollbars
    "--user-data-dir=$scratch/profile")
  if [ "$pdf" = 1 ]; then
    "$browser" "${common[@]}" --no-pdf-header-footer "--print-to-pdf=$output" "file://$input" \
      >"$scratch/chromium.log" 2>&1 || true
  else
    "$browser" "${common[@]}" "--window-size=$width,$height" "--screenshot=$output" "file://$input" \
      >"$scratch/chromium.log" 2>&1 || true
  fi
  if [ ! -s "$output" ]; then
    echo "screenshot: chromium wrote no $output; its log:" >&2
    tail -n 20 "$scratch/chromium.log" >&2
    exit 1
  fi
  echo "$output"
}

if [ "$docs" = 1 ]; then
  rig="${COMPASS_RIG:-$root/build/rig/compass-rig}"
  if [ ! -x "$rig" ]; then
    echo "screenshot: $rig is not built (cmake --build build --target compass-rig)" >&2
    exit 1
  fi
  # A small line: SIM-0001 tested twice (the second run signed), two more units, a replay of
  # SIM-0001's last run with the ellipsoid method; the store named as the station names it.
  (
    cd "$scratch"
    "$rig" keygen --out st1 >/dev/null
    "$rig" demo --db line1.db --unit SIM-0001 --time-scale 200 -q >/dev/null 2>&1
    "$rig" demo --db line1.db --unit SIM-0001 --time-scale 200 -q --signing-key st1.key >/dev/null
    "$rig" demo --db line1.db --unit SIM-0002 --time-scale 200 -q --signing-key st1.key >/dev/null
    "$rig" demo --db line1.db --unit SIM-0003 --time-scale 200 -q --signing-key st1.key >/dev/null
    "$rig" replay --db line1.db --unit SIM-0001 --method ellipsoid >/dev/null
    "$rig" report --db line1.db --unit SIM-0001 --output unit.html
    "$rig" report --db line1.db --output line.html
  )
  images="$root/docs/images"
  # The top of the page (badge, result, limits), the before-and-after charts, the ellipse to
  # circle and the traceability tables: each the page from that heading on (a style hides what
  # comes before it), cut to the window's height.
  height=1000
  render "$scratch/unit.html" "$images/report-unit.png"
  for part in before-and-after ellipse-to-circle traceability; do
    sed "s|</head>|<style>body > :not(#$part):not(#$part ~ *) { display: none; }</style></head>|" \
      "$scratch/unit.html" >"$scratch/$part.html"
    render "$scratch/$part.html" "$images/report-$part.png"
  done
  height=1400
  render "$scratch/line.html" "$images/report-line.png"
  exit 0
fi

if [ $# -ne 2 ]; then
  echo "usage: scripts/screenshot.sh [--width PX] [--height PX] [--pdf] REPORT.html OUTPUT.png|OUTPUT.pdf" >&2
  exit 2
fi
render "$1" "$2"
