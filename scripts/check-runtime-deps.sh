#!/usr/bin/env bash
# Checks that the runtime package list of scripts/setup.sh (what the station image installs)
# provides every shared library the compass-rig binary loads: each library `ldd` resolves is
# mapped to its Debian package with `dpkg -S` and must be in `setup.sh --list-runtime` (libc6,
# in every Debian system, aside). Also reports listed library packages the binary no longer
# needs. Exit 0 when the list is right, 1 otherwise, 77 when dpkg or ldd is not available.
# Usage: scripts/check-runtime-deps.sh [BINARY]   (default build/rig/compass-rig)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
binary="${1:-$root/build/rig/compass-rig}"
command -v dpkg >/dev/null && command -v ldd >/dev/null || { echo "check-runtime-deps: needs dpkg and ldd" >&2; exit 77; }
[ -x "$binary" ] || { echo "check-runtime-deps: $binary: no such executable" >&2; exit 1; }

mapfile -t listed < <(bash "$root/scripts/setup.sh" --list-runtime)
base=(libc6)
# Loaded with dlopen when first used (the line store's libpq), so ldd never lists them.
loaded_at_first_use=(libpq5)

if ! ldd_out=$(ldd "$binary" 2>&1); then
  echo "check-runtime-deps: ldd $binary failed: $ldd_out" >&2
  exit 1
fi
if grep -q "not found" <<<"$ldd_out"; then
  echo "check-runtime-deps: $binary: unresolved libraries:" >&2
  grep "not found" <<<"$ldd_out" >&2
  exit 1
fi

status=0
needed=()
while read -r lib; do
  [ -n "$lib" ] || continue
  # dpkg knows the path it installed, which may differ from ldd's by the /usr merge.
  real=$(readlink -f "$lib")
  owner=""
  for candidate in "$lib" "$real" "${lib#/usr}" "/usr$lib" "${real#/usr}" "/usr$real"; do
    if out=$(dpkg -S "$candidate" 2>/dev/null); then owner=${out%%:*}; break; fi
  done
  if [ -z "$owner" ]; then
    echo "check-runtime-deps: $lib belongs to no Debian package" >&2
    status=1
    continue
  fi
  owner=${owner%%,*}
  needed+=("$owner")
  if [[ " ${base[*]} ${listed[*]} " != *" $owner "* ]]; then
    echo "check-runtime-deps: $binary needs $lib from package $owner, which is not in setup.sh's runtime list" >&2
    status=1
  fi
done < <(awk '/=>/ {print $3; next} /^\s*\/.* \(0x/ {print $1}' <<<"$ldd_out")

for p in "${listed[@]}"; do
  case "$p" in
    lib*) [[ " ${needed[*]} ${loaded_at_first_use[*]} " == *" $p "* ]] || echo "check-runtime-deps: note: $p is listed but $binary does not load it" ;;
  esac
done
[ "$status" -eq 0 ] && echo "check-runtime-deps: every shared library of $binary comes from the runtime list (${needed[*]})"
exit "$status"
