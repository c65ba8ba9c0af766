#!/usr/bin/env bash
# Sets up, builds and runs the main job: a whole calibration and certification of a simulated
# unit on the built-in simulated rig. Extra arguments go to `compass-rig demo`.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bash "$root/scripts/setup.sh"
bash "$root/scripts/build.sh"
exec "$root/build/rig/compass-rig" demo "$@"
