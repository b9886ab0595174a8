"""`covfleet doctor --config LAB.toml --role ROLE`: is this machine ready for its role?

Each check prints one line, `ok`, `WARN` or `FAIL`, and a FAIL says how to fix it; the exit
status is 1 when any check failed, else 0. The checks:

- Python and the packages the role imports, at the versions pyproject.toml asks for;
- camera: OpenCV's ArUco API (a marker of the lab's dictionary rendered and detected), the
  camera device and the calibration file; robot-host: each robot's serial port;
- device permissions for the user the units run as (`covfleet`; --user for another): the
  device's group must be one of the user's groups (dialout, video) with read+write;
- the lab file valid, and this role's TLS files present and readable by that user;
- the router reachable with the configured TLS (as this role's certificate), and the clock
  offset to the router (its status reply's stamp against the middle of the round trip).
"""
from __future__ import annotations

import grp
import importlib
import os
import pwd
import stat
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.lab.acl import bridge_role
from services.lab.console import CLOCK_WARN

# |clock offset| to the router above this FAILs, the bound at which `covfleet status` warns. The
# receivers estimate each sender's offset (docs/time-and-trust.md), but an unsynchronised clock
# still shows in every recording's stamps and wastes the bridges' clock_bound; chrony or
# systemd-timesyncd on a lab LAN keeps it well under 1 ms.
MAX_CLOCK_OFFSET_S = CLOCK_WARN
# Minimum versions, as pyproject.toml's pins (tests/test_deploy.py checks they agree).
MIN_VERSIONS = {"numpy": "1.24", "shapely": "2.0", "pydantic": "2.6", "zenoh": "1.10", "cv2": "4.6",
                "serial": "3.5", "mcap": "1.2"}
DIST = {"zenoh": "eclipse-zenoh", "cv2": "opencv-python-headless", "serial": "pyserial"}
ROLE_MODULES = {"router": (), "planner": ("mcap",), "camera": ("cv2",), "robot-host": ("serial",), "operator": ()}
ROLE_EXTRA = {"planner": "recorder", "camera": "tracker", "robot-host": "bridge"}
UNIT_USER = "covfleet"


@dataclass
class Report:
    lines: list[tuple[str, str, str]] = field(default_factory=list)  # (status, what, how to fix)

    def ok(self, what: str) -> None:
        self._add("ok", what, "")

    def warn(self, what: str, fix: str = "") -> None:
        self._add("WARN", what, fix)

    def fail(self, what: str, fix: str = "") -> None:
        self._add("FAIL", what, fix)

    def _add(self, status: str, what: str, fix: str) -> None:
        self.lines.append((status, what, fix))
        print(f"{status:4} {what}" + (f"\n     fix: {fix}" if fix else ""), flush=True)

    @property
    def failed(self) -> int:
        return sum(1 for s, _, _ in self.lines if s == "FAIL")


def _version_tuple(v: str) -> tuple[int, ...]:
    out = []
    for part in v.split(".")[:3]:
        digits = "".join(ch for ch in part if ch.isdigit()) or "0"
        out.append(int(digits))
    return tuple(out)


def check_python(report: Report, role: str) -> None:
    if sys.version_info < (3, 11):
        report.fail(f"python {sys.version.split()[0]} is older than 3.11", "install python3 >= 3.11")
    else:
        report.ok(f"python {sys.version.split()[0]} ({sys.executable})")
    from importlib.metadata import PackageNotFoundError, version
    try:
        report.ok(f"covfleet {version('covfleet')}")
    except PackageNotFoundError:
        report.warn("covfleet is not installed as a package (running from a source tree)",
                    "deploy/install.sh ROLE installs it into /opt/covfleet/venv")
    for mod in ("numpy", "shapely", "pydantic", "zenoh", *ROLE_MODULES[role]):
        extra = ROLE_EXTRA.get(role) if mod in ROLE_MODULES[role] else None
        how = f"pip install 'covfleet[{extra}]'" if extra else "pip install covfleet (its dependencies)"
        if mod == "cv2":
            how = "apt-get install python3-opencv (Debian) or pip install 'covfleet[tracker]'"
        try:
            m = importlib.import_module(mod)
        except Exception as exc:  # ImportError, or a broken binary module
            report.fail(f"{mod} cannot be imported ({exc})", how)
            continue
        try:
            v = getattr(m, "__version__", None) or version(DIST.get(mod, mod))
        except PackageNotFoundError:
            v = "?"
        where = str(Path(getattr(m, "__file__", "") or "?").parent.parent)
        if v != "?" and _version_tuple(v) < _version_tuple(MIN_VERSIONS[mod]):
            report.fail(f"{mod} {v} is older than {MIN_VERSIONS[mod]} ({where})", how)
        else:
            report.ok(f"{mod} {v} ({where})")


def check_aruco(report: Report, dictionary: str) -> None:
    """A marker of the lab's dictionary, rendered and detected by this machine's OpenCV."""
    try:
        import cv2
        import numpy as np

        from services.tracker import cvcompat
        from services.tracker.detect import make_detector
        detector = make_detector(dictionary)
        marker = cvcompat.marker_image(cvcompat.predefined_dictionary(dictionary), 7, 120)
        image = np.full((240, 240), 255, np.uint8)
        image[60:180, 60:180] = marker
        _corners, ids, _rejected = detector.detectMarkers(image)
        found = [] if ids is None else [int(i) for i in np.asarray(ids).ravel()]
    except Exception as exc:
        report.fail(f"OpenCV ArUco cannot detect a {dictionary} marker ({type(exc).__name__}: {exc})",
                    "OpenCV >= 4.6 with the aruco module (Debian python3-opencv, or opencv-python-headless)")
        return
    api = "ArucoDetector (>= 4.7)" if cvcompat.NEW_ARUCO_API else "legacy cv2.aruco functions (<= 4.6)"
    if found == [7]:
        report.ok(f"OpenCV {cv2.__version__} ArUco: {api}; a rendered {dictionary} marker is detected")
    else:
        report.fail(f"OpenCV {cv2.__version__} ArUco ({api}) detected {found} in a rendered marker 7",
                    "check the OpenCV install (covfleet tracker check)")


def _user(name: str | None) -> pwd.struct_passwd | None:
    try:
        return pwd.getpwnam(name) if name else pwd.getpwuid(os.getuid())
    except KeyError:
        return None


def _groups_of(user: pwd.struct_passwd) -> set[int]:
    return {user.pw_gid} | {g.gr_gid for g in grp.getgrall() if user.pw_name in g.gr_mem}


def check_device(report: Report, what: str, path: str, user: pwd.struct_passwd | None, fix_missing: str) -> None:
    """The device exists, is a character device, and `user` may read and write it by its group."""
    p = Path(path)
    if not p.exists():
        report.fail(f"{what} {path}: no such device", fix_missing)
        return
    real = p.resolve()
    st = real.stat()
    shown = f"{path}" + (f" -> {real}" if str(real) != path else "")
    if not stat.S_ISCHR(st.st_mode):
        report.fail(f"{what} {shown} is not a character device", fix_missing)
        return
    mode = stat.filemode(st.st_mode)
    try:
        group = grp.getgrgid(st.st_gid).gr_name
    except KeyError:
        group = str(st.st_gid)
    if user is None:
        report.warn(f"{what} {shown} ({mode}, group {group}): user {UNIT_USER} does not exist, permissions not checked",
                    "deploy/install.sh creates it")
        return
    if user.pw_uid == 0:
        report.ok(f"{what} {shown} ({mode}, group {group}); checked as root: the units run as {UNIT_USER}")
        return
    by_owner = st.st_uid == user.pw_uid and st.st_mode & 0o600 == 0o600
    by_group = st.st_gid in _groups_of(user) and st.st_mode & 0o060 == 0o060
    if by_owner or by_group:
        report.ok(f"{what} {shown} ({mode}, group {group}): {user.pw_name} may read and write it")
    elif st.st_gid not in _groups_of(user):
        report.fail(f"{what} {shown} ({mode}) belongs to group {group}, and user {user.pw_name} is not in it",
                    f"usermod -a -G {group} {user.pw_name} (the unit's SupplementaryGroups= must say {group} too)")
    else:
        report.fail(f"{what} {shown} ({mode}, group {group}): the group may not read and write it",
                    f"a udev rule giving MODE=\"0660\" GROUP=\"{group}\"")


def check_readable(report: Report, what: str, path: Path, user: pwd.struct_passwd | None, fix: str) -> bool:
    if not path.is_file():
        report.fail(f"{what} {path}: no such file", fix)
        return False
    st = path.stat()
    if user is not None and user.pw_uid != 0:
        ok = ((st.st_uid == user.pw_uid and st.st_mode & 0o400) or
              (st.st_gid in _groups_of(user) and st.st_mode & 0o040) or st.st_mode & 0o004)
        if not ok:
            report.fail(f"{what} {path} ({stat.filemode(st.st_mode)}) is not readable by {user.pw_name}",
                        f"chgrp {UNIT_USER} {path} && chmod g+r {path}")
            return False
    report.ok(f"{what} {path}")
    return True


def cert_roles(role: str, robots: list[str]) -> list[str]:
    """The certificate roles of a machine role: whose keys this machine holds."""
    return {"router": ["router"], "planner": ["planner", "recorder"], "camera": ["tracker"],
            "operator": ["operator"]}.get(role) or [bridge_role(r) for r in robots]


def check_router(report: Report, lab, tls_role: str, timeout: float) -> None:
    """Open a client session to the router as `tls_role`; measure the clock offset to it."""
    from common.bus import BusError, open_bus
    from common.wire.keys import status_all

    where = ", ".join(lab.network.connect)
    try:
        bus = open_bus(lab, mode="client", retry_for=timeout, role=tls_role)
    except BusError as exc:
        report.fail(f"router not reachable at {where} as {tls_role}: {exc}",
                    "is covfleet-router running there (systemctl status covfleet-router)? is the address in "
                    "network.connect right, and port 7447 open? with TLS: same lab CA, this machine's certificate")
        return
    with bus:
        if not bus.session.info.routers_zid():
            report.fail(f"connected to {where}, but not to a router", "network.connect must name the router")
            return
        report.ok(f"router reachable at {where} as {tls_role}" + (" (mutual TLS)" if lab.network.tls else ""))
        best: tuple[float, float] | None = None  # (round trip, offset) in s
        for _ in range(5):
            t0 = time.time_ns()
            replies = bus.query_status(status_all(lab.name, "router"), timeout=1.0)
            t1 = time.time_ns()
            if not replies:
                continue
            rtt = (t1 - t0) / 1e9
            offset = (replies[0].stamp - (t0 + t1) / 2) / 1e9
            if best is None or rtt < best[0]:
                best = (rtt, offset)
        if best is None:
            report.warn("the router answered no status query: clock offset not measured",
                        "the router's ACL must let every role query svc/router/*/status (covfleet acl)")
            return
        rtt, offset = best
        line = f"clock offset to the router {offset * 1e3:+.1f} ms (± {rtt / 2 * 1e3:.1f} ms, round trip {rtt * 1e3:.1f} ms)"
        if abs(offset) - rtt / 2 > MAX_CLOCK_OFFSET_S:
            report.fail(line + f": more than {MAX_CLOCK_OFFSET_S * 1e3:.0f} ms",
                        "sync the clocks (chrony or systemd-timesyncd against the planner computer); "
                        "check with chronyc tracking / timedatectl timesync-status")
        else:
            report.ok(line)


def run_doctor(config: str, role: str, *, robot: list[str] | None = None, timeout: float = 3.0,
               user: str | None = None) -> int:
    from common.files.lab import LabConfigError, load_lab

    report = Report()
    print(f"covfleet doctor: role {role}, lab file {config}")
    check_python(report, role)
    unit_user = _user(user or UNIT_USER)
    if unit_user is None and user is None:
        unit_user = _user(None)  # no covfleet user (not installed by install.sh): check as myself
        report.warn(f"no user {UNIT_USER}: checking permissions as {unit_user.pw_name if unit_user else '?'}",
                    f"deploy/install.sh {role} creates it")
    elif unit_user is None:
        report.fail(f"--user {user}: no such user")

    try:
        lab = load_lab(config)
    except LabConfigError as exc:
        report.fail(f"lab file: {exc}", "fix the field named above; every service refuses this file (exit 2)")
        lab = None
    if lab is not None:
        report.ok(f"lab file {config}: lab {lab.name!r}, {len(lab.robots)} robot(s), router at "
                  f"{', '.join(lab.network.connect)}")
        robots = robot or [r.id for r in lab.robots]
        if role == "robot-host":
            for rid in robots:
                try:
                    r = lab.robot(rid)
                except LabConfigError as exc:
                    report.fail(str(exc), "--robot names a robot of the lab file")
                    continue
                check_device(report, f"robots[{rid}].port", r.port, unit_user,
                             "plug in the robot's USB serial adapter; prefer /dev/serial/by-id/... in the lab file")
        if role == "camera":
            check_aruco(report, lab.tracker.dictionary)
            source = lab.tracker.source
            if source.startswith("v4l2:") or source.startswith("/dev/video"):
                device = source.removeprefix("v4l2:")
                device = f"/dev/video{device}" if device.isdigit() else device
                check_device(report, "tracker.source", device, unit_user,
                             "plug in the camera (v4l2-ctl --list-devices shows its /dev/video*)")
            else:
                report.warn(f"tracker.source = {source!r} is not a camera", "set tracker.source = \"v4l2:/dev/video0\"")
            if lab.tracker.camera is None:
                report.fail("tracker.camera is not set: no calibration", "covfleet tracker calibrate-camera, then "
                            "tracker.camera = \"camera.yaml\"")
            else:
                check_readable(report, "tracker.camera", lab.resolve(lab.tracker.camera), unit_user,
                               "covfleet tracker calibrate-camera ... and place the YAML there")
        tls = lab.network.tls
        roles = cert_roles(role, robots)
        if tls is None:
            if any(not e.startswith("tcp/127.") for e in lab.network.connect):
                report.warn("network: plain TCP between machines: anyone on the network can publish targets",
                            "use tls/ endpoints and [network.tls] (covfleet certs, covfleet acl)")
        else:
            from common.bus import lab_path
            for r in roles:
                for f in ("root_ca_certificate", "certificate", "private_key"):
                    check_readable(report, f"network.tls.{f} ({r})", lab_path(getattr(tls, f), lab.base_dir, r),
                                   unit_user, f"covfleet certs --config LAB.toml --out DIR on the CA machine, then "
                                              f"deploy/install.sh {role} --certs DIR")
        if role == "router" and lab.network.router_config_file:
            check_router_acl(report, lab)
        if roles:
            check_router(report, lab, roles[0], timeout)
    if report.failed:
        print(f"covfleet doctor: {report.failed} problem(s)")
        return 1
    print("covfleet doctor: all checks passed")
    return 0


def check_router_acl(report: Report, lab) -> None:
    """The router's config file is the one `covfleet acl` makes from this lab file (its robots)."""
    from services.lab.acl import router_config

    path = lab.resolve(lab.network.router_config_file)
    try:
        import json

        import zenoh
        acl = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    except Exception as exc:
        report.fail(f"network.router_config_file {path}: {exc}", "covfleet acl --config LAB.toml --out FILE")
        return
    want = router_config(lab)["access_control"]
    have_subjects = sorted(s["id"] for s in acl.get("subjects", []) if s["id"] != "sim")
    if any(s["id"] == "sim" for s in acl.get("subjects", [])):
        report.warn(f"{path} admits the loopback lab's simulator (role sim): a real lab must not",
                    f"covfleet acl --config LAB.toml --out {path} (without --sim)")
    if not acl.get("enabled") or acl.get("default_permission") != "deny":
        report.fail(f"{path}: access control is not enabled with default deny", "covfleet acl --config LAB.toml --out FILE")
    elif have_subjects != sorted(s["id"] for s in want["subjects"]):
        report.fail(f"{path}: its roles ({', '.join(have_subjects)}) are not this lab file's",
                    f"covfleet acl --config LAB.toml --out {path}, then restart covfleet-router")
    else:
        report.ok(f"router ACL {path}: default deny, roles of this lab file")
