#!/usr/bin/env bash
# `make check-debian`: the camera computer's Debian path (deploy/install.sh --debian), exercised
# on this machine. Not part of `make test` (it installs Debian packages and builds shapely).
#
#   1. apt-get install Debian's python3-opencv, python3-numpy, python3-serial, python3-matplotlib
#      (+ libgeos-dev and a compiler, for shapely 2), as the ODROID-XU4 (armhf) gets them: PyPI
#      has no armv7 wheels of numpy, opencv or shapely;
#   2. `deploy/install.sh camera --debian` into a throwaway root: a venv made by Debian's
#      /usr/bin/python3 with --system-site-packages, and pip for the rest: Debian's numpy pinned
#      (a constraint), shapely 2.0/2.1 built from source against Debian's GEOS (--no-binary
#      shapely; Debian's python3-shapely is 1.8.5 and covfleet needs shapely 2's API; shapely 2.2
#      needs numpy >= 1.26), pydantic 2 and eclipse-zenoh as wheels (both have armv7 ones);
#      then mcap and pytest, for this check's loopback lab and tests;
#   3. prints where every package comes from and its version, checks cv2 and numpy are Debian's;
#   4. runs the tracker tests and a loopback lab (`covfleet up --sim`) against Debian's OpenCV.
#
#   deploy/check-debian.sh [ROOT]      (default build/debian-root: install.sh --root)
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(mkdir -p "${1:-build/debian-root}" && cd "${1:-build/debian-root}" && pwd)
sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"

echo "== check-debian: $(date -u '+%Y-%m-%d %H:%M UTC') on $(uname -m), $(. /etc/os-release && echo "$PRETTY_NAME")"
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends \
    python3-venv python3-opencv python3-numpy python3-serial python3-matplotlib libgeos-dev python3-dev build-essential >/dev/null
dpkg-query -W -f='   debian ${Package} ${Version}\n' python3 python3-opencv python3-numpy python3-serial python3-matplotlib libgeos-dev

# install.sh's own Debian path, into a throwaway root (apt was run above, as install.sh runs it on /)
rm -rf "$root"
mkdir -p "$root/etc"
for f in passwd group shadow gshadow login.defs; do [ ! -e "/etc/$f" ] || cp -p "/etc/$f" "$root/etc/$f"; done
$sudo deploy/install.sh camera --debian --root "$root" | grep -v "^WARNING: Location"
venv="$root/opt/covfleet/venv"
py="$venv/bin/python"
grep -qx "include-system-site-packages = true" "$venv/pyvenv.cfg"
# for this check only: the loopback lab's other roles and the test runner, Debian's numpy kept
constraints="$root/constraints.txt"
printf 'numpy==%s\nshapely>=2.0,<2.2\n' "$(/usr/bin/python3 -c 'import numpy; print(numpy.__version__)')" > "$constraints"
"$py" -m pip install -q --disable-pip-version-check --constraint "$constraints" "mcap>=1.2" "pytest>=8" \
    "hypothesis>=6.100" "pytest-timeout>=2.3"

"$py" - <<'PY'
import sys
from importlib.metadata import version
import cv2, numpy, shapely, pydantic, zenoh, serial
print(f"   python {sys.version.split()[0]} ({sys.executable})")
bad = []
for name, mod, v in (("cv2", cv2, cv2.__version__), ("numpy", numpy, numpy.__version__),
                     ("serial", serial, serial.__version__), ("shapely", shapely, shapely.__version__),
                     ("pydantic", pydantic, pydantic.VERSION), ("zenoh", zenoh, version("eclipse-zenoh"))):
    where = "debian" if "/dist-packages/" in mod.__file__ else "pip"
    print(f"   {where:6} {name} {v}  {mod.__file__}")
    if name in ("cv2", "numpy") and where != "debian":
        bad.append(name)
print(f"   shapely built against GEOS {shapely.geos_version_string}")
if bad:
    sys.exit(f"check-debian: {', '.join(bad)} did not come from Debian's packages")
PY

echo "== tracker tests against Debian's OpenCV"
nice "$py" -m pytest -q -p no:cacheprovider tests/test_tracker.py tests/test_tracker_geometry.py \
    tests/test_tracker_sources.py tests/test_tracker_cli.py tests/test_tracker_service.py 2>&1 | tail -3

echo "== loopback lab (covfleet up --sim) with Debian's OpenCV"
out=$(mktemp -d)
nice "$venv/bin/covfleet" up --sim --seconds 40 --out "$out/run" | tail -4
"$py" - "$out/run/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print("   summary:", {k: s[k] for k in ("messages_recorded", "converged", "exit_codes") if k in s})
if not s.get("messages_recorded") or any(c != 0 for c in s.get("exit_codes", {}).values()):
    sys.exit("check-debian: the loopback lab did not run cleanly")
PY
rm -rf "$out"
echo "== check-debian: passed"
