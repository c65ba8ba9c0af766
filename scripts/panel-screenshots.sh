#!/usr/bin/env bash
# Screenshots of the operator panel for docs/ (docs/images/panel-{idle,running,pass}.png,
# 1280x800): the panel's browser test (tests/rig/panel_browser_test.cpp) run once with
# COMPASS_PANEL_SCREENSHOTS, so the pictures are of a real run on simulated stations in
# headless chromium. Usage: scripts/panel-screenshots.sh [output directory]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
out="${1:-$root/docs/images}"
build_dir="${BUILD_DIR:-$root/build}"
if ! command -v chromium >/dev/null && [ -z "${COMPASS_CHROMIUM:-}" ]; then
  echo "panel-screenshots: chromium is not installed (scripts/setup.sh installs it)" >&2
  exit 1
fi
if [ ! -f "$build_dir/CMakeCache.txt" ]; then
  cmake -S "$root" -B "$build_dir" -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo
fi
cmake --build "$build_dir" -j2 --target test_panel_browser
mkdir -p "$out"
out=$(cd "$out" && pwd)
COMPASS_PANEL_SCREENSHOTS="$out" "$build_dir/tests/test_panel_browser" \
  --gtest_filter='PanelInBrowser.AUnitStartedFromTheSerialFieldGoesToPassWithoutAReload'
ls -l "$out"/panel-idle.png "$out"/panel-running.png "$out"/panel-pass.png
