#!/usr/bin/env bash
# Install covfleet on one lab machine for one role; run as root from a checkout of the repository.
#
#   deploy/install.sh ROLE [options]          ROLE: router | planner | camera | robot-host
#
#   --certs DIR      the lab's certificates (`covfleet certs --config LAB.toml --out DIR`): ca.pem
#                    and this machine's roles' <role>.pem/.key are copied (never ca.key)
#   --lab FILE       the lab file (default deploy/lab.toml); placed at /etc/covfleet/lab.toml once:
#                    an existing one is kept (a different FILE goes to lab.toml.new, with a warning)
#   --robot ID       robot-host: a robot this host drives (repeatable): its bridge-ID certificate
#                    and its covfleet-bridge@ID unit (enabled, not started)
#   --camera FILE    camera: the calibration (`covfleet tracker calibrate-camera`) -> /etc/covfleet/camera.yaml
#   --operator       also the operator's certificate (the console: covfleet status, estop)
#   --debian         use Debian's python3-opencv/numpy through a venv with --system-site-packages
#                    (default on armhf, where PyPI has no numpy/opencv/shapely wheels)
#   --root DIR       install under DIR instead of / (a throwaway root: tests, images); systemd is
#                    then told with `systemctl --root`, nothing is started
#
# What it does (each step is skipped when already done, so it can run again after an upgrade):
# the `covfleet` system user with the groups the role needs (dialout, video); a venv at
# /opt/covfleet/venv with covfleet and only this role's extras (pyproject.toml); /etc/covfleet
# with the lab file, zenoh/*.json5 (the router's from `covfleet acl`), certs/ and camera.yaml;
# the role's systemd units, enabled but NOT started (deploy/README.md says in which order); the
# planner's unit is installed but never enabled: robots move only when an operator starts a trial.
set -euo pipefail

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d' >&2; exit 2; }
die() { echo "install.sh: $*" >&2; exit 2; }
say() { echo "install.sh: $*"; }

[ $# -ge 1 ] || usage
role=$1; shift
case "$role" in
    router) extras=""; units="covfleet-router.service"; groups=""; cert_roles="router" ;;
    # the planner is what makes robots move: installed, never enabled (a trial starts it)
    planner) extras="recorder"; units="covfleet-recorder.service"; manual="covfleet-planner.service"; groups="";
             cert_roles="planner recorder" ;;
    camera) extras="tracker"; units="covfleet-tracker.service"; groups="video"; cert_roles="tracker" ;;
    robot-host) extras="bridge"; units=""; groups="dialout"; cert_roles="" ;;
    -h|--help) sed -n "2,/^set -euo/p" "$0" | sed "\$d"; exit 0 ;;
    *) die "ROLE '$role' is not one of router, planner, camera, robot-host" ;;
esac

manual=${manual:-}
src=$(cd "$(dirname "$0")/.." && pwd)
root=/ certs="" lab="$src/deploy/lab.toml" camera="" debian="" robots=""
while [ $# -gt 0 ]; do
    case "$1" in
        --root) root=${2:?--root needs a folder}; shift 2 ;;
        --certs) certs=${2:?--certs needs a folder}; shift 2 ;;
        --lab) lab=${2:?--lab needs a file}; shift 2 ;;
        --robot) case "${2:?--robot needs an id}" in
                     *[!A-Za-z0-9_-]*) die "--robot '$2' is not a robot id (A-Z a-z 0-9 _ -)" ;;
                 esac
                 robots="$robots $2"; shift 2 ;;
        --camera) camera=${2:?--camera needs a file}; shift 2 ;;
        --operator) cert_roles="$cert_roles operator"; shift ;;
        --debian) debian=1; shift ;;
        *) die "unknown option '$1' (see --help)" ;;
    esac
done
[ -f "$lab" ] || die "--lab $lab: no such file"
[ -z "$camera" ] || [ -f "$camera" ] || die "--camera $camera: no such file"
[ -z "$certs" ] || [ -f "$certs/ca.pem" ] || die "--certs $certs: no ca.pem there (covfleet certs --out $certs)"
if [ "$role" = robot-host ]; then
    [ -n "$robots" ] || die "robot-host: say which robots this host drives (--robot ID, repeatable)"
    for id in $robots; do
        units="$units covfleet-bridge@$id.service"; cert_roles="$cert_roles bridge-$id"
    done
fi
[ "$(id -u)" -eq 0 ] || die "run as root (it creates a user and writes /etc, /opt)"
root=$(mkdir -p "$root" && cd "$root" && pwd)
R=${root%/}    # "" for /
if [ -z "$debian" ] && command -v dpkg >/dev/null 2>&1 && [ "$(dpkg --print-architecture)" = armhf ]; then
    debian=1
fi

# -- 1. the covfleet user and its groups -------------------------------------------------------
prefix=(); [ -z "$R" ] || prefix=(--prefix "$R")
for g in $groups; do
    grep -q "^$g:" "$R/etc/group" || groupadd "${prefix[@]}" --system "$g"
done
if ! grep -q '^covfleet:' "$R/etc/passwd"; then
    useradd "${prefix[@]}" --system --user-group --home-dir /var/lib/covfleet --no-create-home \
        --shell /usr/sbin/nologin covfleet
    say "user covfleet created"
fi
for g in $groups; do
    grep -q "^$g:.*[:,]covfleet\(,\|$\)" "$R/etc/group" || usermod "${prefix[@]}" -a -G "$g" covfleet
done
# numeric ids: under --root the host may have no covfleet group
gid=$(awk -F: '$1 == "covfleet" { print $3 }' "$R/etc/group")
[ -n "$gid" ] || die "no covfleet group in $R/etc/group"

# -- 2. Python: a venv with this role's extras --------------------------------------------------
venv="$R/opt/covfleet/venv"
pip_extras=$extras
if [ -n "$debian" ]; then
    # Debian's own numpy and OpenCV (python3-opencv 4.6, numpy 1.24 on Debian 12); shapely 2 is
    # built against Debian's GEOS (python3-shapely is 1.8, and covfleet uses shapely 2's API);
    # pydantic 2, zenoh, pyserial, mcap come as wheels (pydantic-core and eclipse-zenoh have armv7 ones).
    pkgs="python3-venv python3-numpy libgeos-dev python3-dev build-essential"
    [ "$role" = camera ] && pkgs="$pkgs python3-opencv"
    if [ -z "$R" ]; then
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $pkgs
    else
        say "--root: not running apt-get; the host needs: $pkgs"
    fi
    python=/usr/bin/python3
    venv_opts=--system-site-packages
    pip_extras=${extras/tracker/}   # cv2 is Debian's python3-opencv, not a wheel
    # keep Debian's numpy (pip must fail rather than build another one), and a shapely 2 that
    # supports it (shapely 2.2 needs numpy >= 1.26; 2.0 and 2.1 run on Debian 12's 1.24)
    constraints=$(mktemp); trap 'rm -f "$constraints"' EXIT
    debian_numpy=$(/usr/bin/python3 -c 'import numpy; print(numpy.__version__)' 2>/dev/null || true)
    { [ -z "$debian_numpy" ] || echo "numpy==$debian_numpy"; echo "shapely>=2.0,<2.2"; } > "$constraints"
    pip_opts=(--no-binary shapely --constraint "$constraints")
else
    python=$(command -v python3)
    venv_opts=""
    pip_opts=()
fi
if [ -x "$venv/bin/python" ] && ! grep -qx "include-system-site-packages = $([ -n "$venv_opts" ] && echo true || echo false)" "$venv/pyvenv.cfg"; then
    say "the venv's system-site-packages setting changed: remaking $venv"
    rm -rf "$venv"
fi
if [ ! -x "$venv/bin/python" ]; then
    mkdir -p "$(dirname "$venv")"
    "$python" -m venv $venv_opts "$venv"
    say "venv $venv made ($("$venv/bin/python" --version)${venv_opts:+, $venv_opts})"
fi
spec="$src"; [ -z "$pip_extras" ] || spec="$src[$(echo $pip_extras | tr ' ' ',')]"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check ${pip_opts[@]+"${pip_opts[@]}"} "$spec"
"$venv/bin/python" - "$role" <<'PY'
import importlib, sys
from importlib.metadata import version
role = sys.argv[1]
mods = {"numpy": "numpy", "shapely": "shapely", "pydantic": "pydantic", "zenoh": "eclipse-zenoh"}
mods.update({"camera": {"cv2": None}, "robot-host": {"serial": "pyserial"}, "planner": {"mcap": "mcap"}}.get(role, {}))
found = []
for mod, dist in mods.items():
    m = importlib.import_module(mod)
    v = getattr(m, "__version__", None) or (version(dist) if dist else "?")
    found.append(f"{mod} {v} ({m.__file__.split('/site-packages/')[0].split('/dist-packages/')[0]})")
print("install.sh: python", sys.version.split()[0], "covfleet", version("covfleet"))
print("install.sh: found " + "; ".join(found))
PY

# -- 3. /etc/covfleet: lab file, Zenoh configs, certificates, calibration ---------------------
etc="$R/etc/covfleet"
install -d -m 0750 -o 0 -g "$gid" "$etc" "$etc/zenoh" "$etc/certs"
if [ ! -f "$etc/lab.toml" ]; then
    install -m 0640 -o 0 -g "$gid" "$lab" "$etc/lab.toml"
    say "placed $etc/lab.toml"
elif ! cmp -s "$lab" "$etc/lab.toml"; then
    install -m 0640 -o 0 -g "$gid" "$lab" "$etc/lab.toml.new"
    say "WARNING: kept the existing $etc/lab.toml; $lab differs: see $etc/lab.toml.new"
fi
install -m 0640 -o 0 -g "$gid" "$src/deploy/zenoh/client.json5" "$etc/zenoh/client.json5"
if [ "$role" = router ]; then
    # the ACL of the lab file in place (its robots), not the sample's
    "$venv/bin/covfleet" acl --config "$etc/lab.toml" --out "$etc/zenoh/router.json5.tmp" >/dev/null
    chown "0:$gid" "$etc/zenoh/router.json5.tmp"; chmod 0640 "$etc/zenoh/router.json5.tmp"
    mv "$etc/zenoh/router.json5.tmp" "$etc/zenoh/router.json5"
    say "wrote $etc/zenoh/router.json5 (covfleet acl)"
fi
if [ -n "$certs" ]; then
    install -m 0644 -o 0 -g "$gid" "$certs/ca.pem" "$etc/certs/ca.pem"
    for r in $cert_roles; do
        [ -f "$certs/$r.pem" ] && [ -f "$certs/$r.key" ] || die "--certs $certs: no $r.pem/$r.key (covfleet certs --config LAB.toml --out $certs)"
        install -m 0644 -o 0 -g "$gid" "$certs/$r.pem" "$etc/certs/$r.pem"
        install -m 0640 -o 0 -g "$gid" "$certs/$r.key" "$etc/certs/$r.key"
    done
    say "certificates: ca.pem $cert_roles"
else
    say "no --certs: copy ca.pem and $cert_roles .pem/.key to $etc/certs/ before starting"
fi
if [ "$role" = camera ]; then
    if [ -n "$camera" ]; then
        install -m 0640 -o 0 -g "$gid" "$camera" "$etc/camera.yaml"
    elif [ ! -f "$etc/camera.yaml" ]; then
        say "no --camera: calibrate (covfleet tracker calibrate-camera) and place $etc/camera.yaml"
    fi
fi

# -- 4. systemd units: installed and enabled, not started ----------------------------------------
install -d -m 0755 "$R/etc/systemd/system"
for unit in $units $manual; do
    file=${unit/@*./@.}
    install -m 0644 "$src/deploy/systemd/$file" "$R/etc/systemd/system/$file"
done
if [ -n "$units" ]; then
    if [ -n "$R" ] || [ ! -d /run/systemd/system ]; then
        # a throwaway root, or a machine not booted with systemd (an image being built): offline
        systemctl --root="${R:-/}" enable $units >/dev/null 2>&1 || systemctl --root="${R:-/}" enable $units
    else
        systemctl daemon-reload
        systemctl enable $units
    fi
    say "enabled (not started): $units"
fi
[ -z "$manual" ] || say "installed, NOT enabled (it moves the robots; start it for a trial): $manual"
say "done: $role. Check it: $R/opt/covfleet/venv/bin/covfleet doctor --config /etc/covfleet/lab.toml --role $role"
