"""`covfleet doctor` (issue 15): it names what is wrong on a machine, and passes a good one.

Real parts: the command as a process, a real `covfleet router` over mutual TLS with the
certificates and ACL `covfleet certs` / `covfleet acl` made from the test's lab file, and a
pseudo-terminal standing in for the robot's serial adapter (a character device, like
/dev/ttyUSB0). All endpoints are 127.0.0.1.
"""
from __future__ import annotations

import grp
import os
import pwd
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.lab.labfile import free_port
from tests.cli_helpers import covfleet_in_process

pytestmark = pytest.mark.timeout(180)
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "RUST_LOG": "error", "PYTHONUNBUFFERED": "1"}


def cli(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=ENV)


def doctor(lab: Path, role: str, *extra: str, process: bool = False) -> subprocess.CompletedProcess:
    """`covfleet doctor` through services.cli.main in this process (tests/cli_helpers.py: the same
    checks, output and exit status without a fresh interpreter's imports); process=True runs it
    as the operator does, a process of its own."""
    args = ("doctor", "--config", str(lab), "--role", role, "--timeout", "2", *extra)
    res = cli(*args) if process else covfleet_in_process(*args, timeout=90)
    print(res.stdout, res.stderr)
    return res


def lab_file(path: Path, *, port: int, tls: bool = False, robot_port: str = "/dev/ttyUSB0") -> Path:
    proto = "tls" if tls else "tcp"
    text = f'''name = "doc"
[region]
vertices = [[0, 0], [1, 0], [1, 1], [0, 1]]
[[robots]]
id = "r1"
marker = 10
port = "{robot_port}"
[network]
connect = ["{proto}/127.0.0.1:{port}"]
router_listen = ["{proto}/127.0.0.1:{port}"]
'''
    if tls:
        text += f'''config_file = "{REPO / "deploy" / "zenoh" / "client.json5"}"
router_config_file = "router.json5"
[network.tls]
root_ca_certificate = "certs/ca.pem"
certificate = "certs/{{role}}.pem"
private_key = "certs/{{role}}.key"
'''
    path.write_text(text)
    return path


@pytest.fixture
def pty_port(tmp_path):
    """A pseudo-terminal: a real character device, named like a by-id symlink to the adapter."""
    master, slave = os.openpty()
    link = tmp_path / "usb-covfleet-robot-r1"
    link.symlink_to(os.ttyname(slave))
    yield link
    os.close(master)
    os.close(slave)


def line_of(out: str, status: str, *words: str) -> str:
    hits = [ln for ln in out.splitlines() if ln.startswith(status) and all(w in ln for w in words)]
    assert hits, f"no {status} line with {words} in:\n{out}"
    return hits[0]


def test_doctor_names_a_missing_serial_port(tmp_path):
    lab = lab_file(tmp_path / "lab.toml", port=free_port(), robot_port="/dev/ttyUSB-covfleet-missing")
    res = doctor(lab, "robot-host")
    assert res.returncode == 1
    line_of(res.stdout, "FAIL", "robots[r1].port", "/dev/ttyUSB-covfleet-missing", "no such device")
    assert "plug in the robot's USB serial adapter" in res.stdout


@pytest.mark.skipif(os.geteuid() != 0, reason="changes a pty's group (needs root)")
def test_doctor_names_a_wrong_group_and_accepts_the_right_one(tmp_path, pty_port):
    nobody = pwd.getpwnam("nobody")
    lab = lab_file(tmp_path / "lab.toml", port=free_port(), robot_port=str(pty_port))
    device = pty_port.resolve()
    dialout = grp.getgrnam("dialout").gr_gid
    os.chown(device, -1, dialout)
    os.chmod(device, 0o660)
    res = doctor(lab, "robot-host", "--user", "nobody")
    assert res.returncode == 1
    line = line_of(res.stdout, "FAIL", "robots[r1].port", str(device), "group dialout", "nobody is not in it")
    assert "usermod -a -G dialout nobody" in res.stdout, line
    # the device in a group of the user, read+write for the group: that check passes
    os.chown(device, -1, nobody.pw_gid)
    res = doctor(lab, "robot-host", "--user", "nobody")
    line_of(res.stdout, "ok", "robots[r1].port", "nobody may read and write it")
    # the right group without write permission is named as such
    os.chmod(device, 0o640)
    res = doctor(lab, "robot-host", "--user", "nobody")
    line_of(res.stdout, "FAIL", "robots[r1].port", "the group may not read and write it")


def test_doctor_names_an_unreachable_router(tmp_path, pty_port):
    port = free_port()  # nothing listens there
    lab = lab_file(tmp_path / "lab.toml", port=port, robot_port=str(pty_port))
    res = doctor(lab, "robot-host")
    assert res.returncode == 1
    line_of(res.stdout, "FAIL", "router not reachable", f"tcp/127.0.0.1:{port}")
    line_of(res.stdout, "ok", "robots[r1].port")  # the rest was still checked


@pytest.mark.parametrize("text,says", [
    ('[region]\nvertices = [[0, 0], [1, 0], [0.5, 0.2], [1, 1], [0, 1]]\n', "region.vertices"),
    ("this is [not toml", "not valid TOML"),
    ('[network]\nconnect = ["127.0.0.1:7447"]\n', "network.connect"),
])
def test_doctor_names_a_bad_lab_file(tmp_path, text, says):
    lab = tmp_path / "lab.toml"
    lab.write_text(text)
    res = doctor(lab, "planner")
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    line_of(res.stdout, "FAIL", "lab file", says)


def test_doctor_names_a_missing_lab_file(tmp_path):
    res = doctor(tmp_path / "none.toml", "router", process=True)
    assert res.returncode == 1
    line_of(res.stdout, "FAIL", "lab file", "cannot read the lab file")


def start_tls_router(tmp_path: Path, env: dict[str, str] = ENV):
    port = free_port()
    lab = lab_file(tmp_path / "lab.toml", port=port, tls=True)
    for args in (("certs", "--config", str(lab), "--out", str(tmp_path / "certs")),
                 ("acl", "--config", str(lab), "--out", str(tmp_path / "router.json5"))):
        res = covfleet_in_process(*args)
        assert res.returncode == 0, res.stderr
    log = open(tmp_path / "router.log", "wb")
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", str(lab)], stdout=log,
                              stderr=subprocess.STDOUT, env=env, cwd=REPO, start_new_session=True)
    deadline = time.monotonic() + 30
    while "listening on" not in (tmp_path / "router.log").read_text():
        assert router.poll() is None and time.monotonic() < deadline, (tmp_path / "router.log").read_text()
        time.sleep(0.1)
    return lab, router, log


def stop(router, log) -> None:
    router.terminate()
    router.wait(10)
    log.close()


@pytest.fixture
def tls_router(tmp_path):
    """The lab's router over mutual TLS with the generated ACL, as the router machine runs it."""
    lab, router, log = start_tls_router(tmp_path)
    yield lab
    stop(router, log)


def test_doctor_names_a_clock_off_from_the_routers(tmp_path):
    """The router's machine 0.3 s ahead (trust's test-only clock shift of that process)."""
    lab, router, log = start_tls_router(tmp_path, {**ENV, "COVFLEET_TEST_CLOCK_OFFSET": "+0.3"})
    try:
        res = doctor(lab, "planner")
    finally:
        stop(router, log)
    assert res.returncode == 1
    line = line_of(res.stdout, "FAIL", "clock offset to the router", "more than 50 ms")
    offset_ms = float(line.split("router ")[1].split(" ms")[0])
    assert 250 < offset_ms < 350, line
    assert "chronyc tracking" in res.stdout


def test_doctor_passes_a_good_planner_machine_through_the_tls_router(tls_router):
    res = doctor(tls_router, "planner")
    assert res.returncode == 0, res.stdout
    line_of(res.stdout, "ok", "router reachable", "as planner", "mutual TLS")
    line = line_of(res.stdout, "ok", "clock offset to the router")
    offset_ms = float(line.split("router ")[1].split(" ms")[0])
    assert abs(offset_ms) < 20.0  # one machine: one clock
    for role in ("planner", "recorder"):
        line_of(res.stdout, "ok", f"network.tls.private_key ({role})")
    assert "covfleet doctor: all checks passed" in res.stdout


def test_doctor_on_the_router_machine_checks_its_acl_is_this_lab_files(tls_router):
    res = doctor(tls_router, "router")
    assert res.returncode == 0, res.stdout
    line_of(res.stdout, "ok", "router ACL", "roles of this lab file")
    # a robot added to the lab file, the ACL not regenerated: the router would refuse its bridge
    text = tls_router.read_text().replace("[network]", '[[robots]]\nid = "r2"\nmarker = 11\n[network]')
    tls_router.write_text(text)
    res = doctor(tls_router, "router")
    assert res.returncode == 1
    line_of(res.stdout, "FAIL", "router.json5", "are not this lab file's")
    assert "covfleet acl --config" in res.stdout


def test_doctor_names_a_certificate_the_router_does_not_accept(tls_router, tmp_path):
    """A machine whose certificate is of another CA (e.g. an old lab's): the TLS session fails."""
    other = tmp_path / "other"
    res = cli("certs", "--config", str(tls_router), "--out", str(other))
    assert res.returncode == 0, res.stderr
    certs = tls_router.parent / "certs"
    for name in ("planner.pem", "planner.key"):
        (certs / name).write_bytes((other / name).read_bytes())
    res = doctor(tls_router, "planner")
    assert res.returncode == 1
    line_of(res.stdout, "FAIL", "router not reachable", "as planner")
