"""deploy/README.md followed on network namespaces (issue 15): separate machines, each with its
own install folder made by deploy/install.sh, mutual TLS with `covfleet certs`, the router's
generated ACL, `covfleet doctor` on every machine, and a trial started as the page says.

    hub  10.199.0.1   the planner computer: install.sh router + planner (--operator)
    cam  10.199.0.2   the camera computer:  install.sh camera (+ the emulated world, `covfleet sim`)
    r1   10.199.0.11  a robot host with two adapters: install.sh robot-host --robot r1 --robot r2

Every service is started from its installed unit's ExecStart line (with the install root in
front of /opt and /etc: no systemd runs here), as the `ip netns exec` of its machine. The
stand-in for the real world is the loopback lab's simulator (emulated AmigoBots on ptys and
the truth the synthetic camera renders); it is the only process of the repository's own venv,
and the only reason the router's ACL is regenerated with `--sim` and a `sim` certificate made.
Skipped, with the reason, where namespaces cannot be made (not root, no `ip`).
"""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from test_netns import HOSTS, SUBNET, LabNetwork, namespaces_unavailable, remove_leftover_namespaces

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
REPO = Path(__file__).resolve().parents[1]
PORT = 7447
MACHINES = {"hub": "hub", "cam": "cam", "r1": "r1"}  # install root -> namespace host


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    res = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout,
                         env={**os.environ, "RUST_LOG": "error"})
    assert res.returncode == 0, f"{' '.join(args)}\n{res.stdout}\n{res.stderr}"
    return res


def throwaway_root(path: Path) -> Path:
    (path / "etc").mkdir(parents=True)
    for name in ("passwd", "group", "shadow", "gshadow", "login.defs"):
        if Path("/etc", name).exists():
            shutil.copy2(Path("/etc", name), path / "etc" / name)
    return path


def unit_argv(root: Path, unit: str, instance: str | None = None) -> list[str]:
    """The installed unit's ExecStart, with the install root in front of its paths."""
    text = (root / "etc" / "systemd" / "system" / unit).read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
    cmd = line.removeprefix("ExecStart=").replace("%i", instance or "")
    cmd = cmd.replace("/opt/covfleet/", f"{root}/opt/covfleet/").replace("/etc/covfleet/", f"{root}/etc/covfleet/")
    return shlex.split(cmd)


class Machine:
    """One process in one namespace, run as its unit would run it: the installed venv's own
    `covfleet` (no PYTHONPATH, so the install is what runs, not this checkout)."""

    def __init__(self, name: str, ns: str, argv: list[str], log: Path, cwd: Path) -> None:
        self.name = name
        self.log_path = log
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        env.update(PYTHONUNBUFFERED="1", RUST_LOG="error")
        with open(log, "wb") as out:
            self.popen = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdout=out, stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL, env=env, cwd=cwd, start_new_session=True)

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()

    def tail(self) -> str:
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-15:])


def test_the_operators_page_on_network_namespaces(tmp_path):
    reason = namespaces_unavailable()
    if reason:
        pytest.skip(f"namespaces: {reason}")
    if shutil.which("useradd") is None or shutil.which("systemctl") is None:
        pytest.skip("needs useradd (passwd) and systemctl (systemd) for install.sh --root")
    from services.lab.labfile import dumps_toml, write_sim_lab

    # -- section 2: the lab file (the sample's [network] on the lab's address), certificates
    sim_lab_path, sim_lab = write_sim_lab(tmp_path / "world", robots=2, name="deploylab")
    doc = tomllib.loads(sim_lab_path.read_text())
    sample = tomllib.loads((REPO / "deploy" / "lab.toml").read_text())["network"]
    endpoint = f"tls/{SUBNET}.{HOSTS['hub']}:{PORT}"
    doc["network"] = {**sample, "connect": [endpoint], "router_listen": [endpoint]}
    doc["tracker"]["camera"] = "camera.yaml"   # placed next to the lab file by install.sh camera
    doc["recorder"]["directory"] = str(tmp_path / "runs")
    lab = tmp_path / "lab.toml"
    lab.write_text(dumps_toml(doc))
    certs = tmp_path / "certs"
    python = sys.executable
    res = run(python, "-m", "services.cli", "certs", "--config", str(lab), "--out", str(certs), "--sim")
    assert "10.199.0.1" in res.stdout

    # -- section 3: install, in the page's order
    roots = {m: throwaway_root(tmp_path / f"root-{m}") for m in MACHINES}
    install = ["bash", str(REPO / "deploy" / "install.sh")]
    common = ["--lab", str(lab), "--certs", str(certs)]
    t0 = time.monotonic()
    run(*install, "router", "--root", str(roots["hub"]), *common)
    run(*install, "planner", "--root", str(roots["hub"]), *common, "--operator")
    run(*install, "camera", "--root", str(roots["cam"]), *common, "--camera", str(sim_lab_path.parent / "camera.yaml"))
    run(*install, "robot-host", "--root", str(roots["r1"]), *common, "--robot", "r1", "--robot", "r2")
    print(f"\nfour installs: {time.monotonic() - t0:.0f} s")
    etc = {m: roots[m] / "etc" / "covfleet" for m in MACHINES}
    # the world's stand-in: the simulator's role, admitted by the router only for this test
    run(f"{roots['hub']}/opt/covfleet/venv/bin/covfleet", "acl", "--config", str(etc["hub"] / "lab.toml"), "--sim",
        "--out", str(etc["hub"] / "zenoh" / "router.json5"))
    for name in ("sim.pem", "sim.key"):
        shutil.copy2(certs / name, etc["cam"] / "certs" / name)
    assert sorted(p.name for p in (etc["r1"] / "certs").iterdir()) == [
        "bridge-r1.key", "bridge-r1.pem", "bridge-r2.key", "bridge-r2.pem", "ca.pem"]

    remove_leftover_namespaces()
    net = LabNetwork(f"{os.getpid()}d")
    procs: list[Machine] = []
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        net.create()

        def start(name: str, machine: str, argv: list[str], cwd: Path = tmp_path) -> Machine:
            p = Machine(name, net.ns(MACHINES[machine]), argv, logs / f"{name}.log", cwd)
            procs.append(p)
            return p

        def in_ns(machine: str, *argv: str) -> subprocess.CompletedProcess:
            return subprocess.run(["ip", "netns", "exec", net.ns(MACHINES[machine]), *argv], capture_output=True,
                                  text=True, timeout=120, env={**os.environ, "RUST_LOG": "error", "PYTHONPATH": ""})

        def check() -> None:
            for p in procs:
                if p.popen.poll() is not None:
                    raise AssertionError(f"{p.name} exited with {p.popen.returncode}:\n{p.tail()}")

        def wait(pred, timeout: float, what: str) -> None:
            deadline = time.monotonic() + timeout
            while not pred():
                check()
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                time.sleep(0.2)

        covfleet = {m: str(roots[m] / "opt" / "covfleet" / "venv" / "bin" / "covfleet") for m in MACHINES}
        # section 6: router and recorder first
        start("router", "hub", unit_argv(roots["hub"], "covfleet-router.service"))
        wait(lambda: "listening on" in (logs / "router.log").read_text(), 60, "the router")
        start("recorder", "hub", unit_argv(roots["hub"], "covfleet-recorder.service"))
        # the world (emulated robots on ptys + the camera's truth), on the camera computer
        start("sim", "cam", [python, "-m", "services.cli", "sim", "--config", str(etc["cam"] / "lab.toml")], cwd=REPO)
        wait(lambda: all(Path(r.port).exists() for r in sim_lab.robots), 60, "the emulated robots' ptys")
        start("tracker", "cam", unit_argv(roots["cam"], "covfleet-tracker.service"))
        for rid in ("r1", "r2"):
            start(f"bridge-{rid}", "r1", unit_argv(roots["r1"], "covfleet-bridge@.service", rid))

        # section 3's check on every machine
        for machine, role in (("hub", "router"), ("hub", "planner"), ("cam", "camera"), ("r1", "robot-host")):
            res = in_ns(machine, covfleet[machine], "doctor", "--config", str(etc[machine] / "lab.toml"),
                        "--role", role)
            print(f"--- doctor --role {role}\n{res.stdout}")
            assert res.returncode == 0, res.stdout + res.stderr
            assert "router reachable at tls/10.199.0.1:7447" in res.stdout and "clock offset" in res.stdout

        status = lambda: in_ns("hub", covfleet["hub"], "status", "--json", "--timeout", "2",  # noqa: E731
                               "--config", str(etc["hub"] / "lab.toml"))
        needed = {"router/main", "recorder/main", "sim/main", "tracker/main", "bridge/r1", "bridge/r2"}

        def alive() -> set[str]:
            res = status()
            return {"/".join(k.split("/")[-2:]) for k in json.loads(res.stdout)["alive"]} if res.returncode == 0 else set()
        wait(lambda: needed <= alive(), 90, f"{needed} alive")

        # the e-stop check before the trial (the operator's certificate, on the planner computer)
        res = in_ns("hub", covfleet["hub"], "estop", "--reason", "pre-trial check", "--config", str(etc["hub"] / "lab.toml"))
        assert res.returncode == 0 and "confirmed by r1, r2" in res.stdout, res.stdout + res.stderr
        res = in_ns("hub", covfleet["hub"], "estop", "--release", "--config", str(etc["hub"] / "lab.toml"))
        assert res.returncode == 0, res.stderr

        # the trial: the planner's unit (installed, not enabled) started by hand
        start("planner", "hub", unit_argv(roots["hub"], "covfleet-planner.service"))

        def bridges_drive() -> bool:
            res = status()
            if res.returncode != 0:
                return False
            counters = {(s["service"], s["instance"]): s["counters"] for s in json.loads(res.stdout)["status"]}
            return all(counters.get(("bridge", r), {}).get("reason_drive", 0) > 20 for r in ("r1", "r2"))
        wait(bridges_drive, 90, "both bridges driving their robots")
        check()
    finally:
        for p in reversed(procs):
            p.stop()
        net.delete()
    codes = {p.name: p.popen.returncode for p in procs}
    assert all(code == 0 for code in codes.values()), codes
    recordings = list((tmp_path / "runs").rglob("*.mcap"))
    assert recordings and sum(p.stat().st_size for p in recordings) > 10_000, recordings
