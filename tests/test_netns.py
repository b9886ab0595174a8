"""The lab split across network namespaces (issue 7, last fault): cutting a robot host's link
stops that robot within the lease and watchdog bounds, and restoring it resumes the run.

The test builds its own little lab network and removes it afterwards:

    hub (planner host: router, planner, an observer)      10.199.0.1
    cam (camera host: sim = the robots' world + their ptys, tracker)  10.199.0.2
    r1, r2, r3 (robot hosts: bridge-<id>)                  10.199.0.11..13
    sw  (the lab switch: a Linux bridge; each host's eth0 is a veth whose peer is a port here)

Every process runs as `ip netns exec NS python -m services.cli ...` with one lab file whose
network section connects to the router at 10.199.0.1 (client mode, scouting off). No address
outside those namespaces is ever configured or contacted; the veths are created directly in
them. The robots' serial ports are ptys (files), so a robot host keeps its serial link while
its network is cut, exactly as a bridge on a laptop strapped to the robot would.

"Cut the link" = the switch port of that host goes down (an unplugged cable). The observer in
hub prints what the bus carries as JSON lines; test_faults.FaultWatch analyses them.
Skipped, with the reason, where namespaces cannot be made (not root, no `ip`, no veth/bridge).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from common.wire.messages import CoverageSnapshot, RobotState, TruePoses, WheelCommand
from test_faults import MOVING_V, NORMAL, SENSING_RADIUS, SLOW_V_MAX, FaultWatch, slow_lab_file, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

# Zenoh lease: a link whose keep-alives (lease/4 apart) stop for this long is closed and its
# liveliness tokens go. 2 s makes "the planner leaves a cut-off robot out" a 2-3 s bound; a
# shorter lease would also drop sessions on a brief Wi-Fi outage or a process stalled by a busy
# CPU (every drop means reconnecting and re-declaring). The robot's own safety does not wait for
# the lease: its bridge commands zero 0.5 s after the last pose, whatever the network does.
LEASE_MS = 2000
SUBNET = "10.199.0"
HOSTS = {"hub": 1, "cam": 2, "r1": 11, "r2": 12, "r3": 13}
PORT = 7447  # fixed: the router's namespace is this run's own, so parallel runs cannot clash

OBSERVER = r"""
import json, sys, threading, time
from common.bus import open_bus
from common.wire.keys import all_robots_key, alive_all, cells_key, truth_key
from common.files.lab import load_lab
from common.wire.messages import CoverageSnapshot, RobotState, TruePoses, WheelCommand

lab = load_lab(sys.argv[1])
bus = open_bus(lab, retry_for=20.0)
# Zenoh calls back on several threads; unlocked, two long lines (a snapshot is about 4 KB) were
# spliced into one unparseable line
lock = threading.Lock()
def line(text):
    with lock:
        sys.stdout.write(text)
def out(kind):
    def cb(msg, key):
        line(f"{kind}\t{time.monotonic()!r}\t{msg.model_dump_json()}\n")
    return cb
bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, out("cmd"))
bus.subscribe(all_robots_key(lab.name, "state"), RobotState, out("state"))
bus.subscribe(truth_key(lab.name), TruePoses, out("truth"))
bus.subscribe(cells_key(lab.name), CoverageSnapshot, out("snap"))
bus.subscribe_alive(alive_all(lab.name), lambda key, alive: line(
    f"alive\t{time.monotonic()!r}\t{json.dumps([key, alive])}\n"))
line("ready\t0\t{}\n")
while True:
    with lock:
        sys.stdout.flush()
    time.sleep(0.05)
"""


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, check=check, timeout=20)


class LabNetwork:
    """Namespaces joined by veths to a Linux bridge; created and deleted by this object."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.names = {h: f"cf{tag}{h}" for h in [*HOSTS, "sw"]}
        self.made: list[str] = []

    def ns(self, host: str) -> str:
        return self.names[host]

    def create(self) -> None:
        sw = self.ns("sw")
        self._add(sw)
        sh("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", sw, "link", "set", "br0", "up")
        for host, octet in HOSTS.items():
            ns = self.ns(host)
            self._add(ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
            # created inside the namespaces: no interface ever exists in the test's own namespace
            sh("ip", "-n", sw, "link", "add", f"p-{host}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            sh("ip", "-n", sw, "link", "set", f"p-{host}", "master", "br0")
            sh("ip", "-n", sw, "link", "set", f"p-{host}", "up")
            sh("ip", "-n", ns, "addr", "add", f"{SUBNET}.{octet}/24", "dev", "eth0")
            sh("ip", "-n", ns, "link", "set", "eth0", "up")

    def _add(self, ns: str) -> None:
        sh("ip", "netns", "add", ns)
        self.made.append(ns)

    def cut(self, host: str) -> None:
        sh("ip", "-n", self.ns("sw"), "link", "set", f"p-{host}", "down")

    def restore(self, host: str) -> None:
        sh("ip", "-n", self.ns("sw"), "link", "set", f"p-{host}", "up")

    def delete(self) -> None:
        for ns in reversed(self.made):
            sh("ip", "netns", "del", ns, check=False)
        self.made.clear()


def addresses_here() -> set[tuple[str, str]]:
    """(interface, address) of every address in the test's own network namespace."""
    return {(i["ifname"], a["local"]) for i in json.loads(sh("ip", "-j", "addr", "show").stdout)
            for a in i.get("addr_info", [])}


def remove_leftover_namespaces() -> None:
    """Namespaces an earlier run of this test left behind (it was killed before its clean-up):
    removed when the process that made them is gone and nothing runs inside them any more."""
    import re

    for line in sh("ip", "netns", "list", check=False).stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.fullmatch(r"cf(\d+)(hub|cam|sw|r\d+)", name)
        if m is None or Path(f"/proc/{m.group(1)}").exists():
            continue
        if not sh("ip", "netns", "pids", name, check=False).stdout.strip():
            sh("ip", "netns", "del", name, check=False)


def namespaces_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (run as root or in a privileged container)"
    probe = LabNetwork(f"{os.getpid()}probe")
    try:
        sh("ip", "netns", "add", probe.ns("sw"))
        probe.made.append(probe.ns("sw"))
        sh("ip", "-n", probe.ns("sw"), "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", probe.ns("sw"), "link", "add", "probe0", "type", "veth", "peer", "name", "probe1")
    except subprocess.CalledProcessError as exc:
        return f"cannot make namespaces, bridges or veths here: {' '.join(exc.cmd)}: {exc.stderr.strip()}"
    finally:
        probe.delete()
    return None


class Host:
    """One process in one namespace; its output goes to a log file (the observer's is parsed)."""

    def __init__(self, name: str, ns: str, args: list[str], log: Path, *, stdout=None) -> None:
        self.name = name
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "RUST_LOG": os.environ.get("RUST_LOG", "error"),
               "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        self.log_path = log
        log_f = open(log, "wb")
        self.popen = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args],
                                      stdout=stdout or log_f, stderr=log_f, stdin=subprocess.DEVNULL, env=env,
                                      start_new_session=True)
        log_f.close()

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()

    def tail(self) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-10:])
        except OSError:
            return ""


@pytest.fixture(scope="module")
def netns_lab(tmp_path_factory):
    reason = namespaces_unavailable()
    if reason:
        pytest.skip(f"lab split across network namespaces: {reason}")
    from services.lab.labfile import write_sim_lab

    tmp_path = tmp_path_factory.mktemp("netns")

    remove_leftover_namespaces()
    net = LabNetwork(f"{os.getpid()}")
    procs: list[Host] = []
    lab_path, lab = write_sim_lab(tmp_path, robots=3, name="netns", sensing_radius=SENSING_RADIUS)
    endpoint = f"tcp/{SUBNET}.{HOSTS['hub']}:{PORT}"
    slow_lab_file(lab_path, bridge={"v_max": SLOW_V_MAX},
                  network={"mode": "client", "connect": [endpoint], "router_listen": [endpoint],
                           "lease_ms": LEASE_MS, "multicast_scouting": False})
    logs = tmp_path / "logs"
    logs.mkdir()
    watch = FaultWatch()
    alive: set[str] = set()
    own_addresses = addresses_here()
    try:
        net.create()
        assert addresses_here() == own_addresses, "an address appeared in the test's namespace"

        def start(name: str, host: str, *args: str, stdout=None) -> Host:
            p = Host(name, net.ns(host), list(args), logs / f"{name}.log", stdout=stdout)
            procs.append(p)
            return p

        def cli(name: str, host: str, *args: str) -> Host:
            return start(name, host, "-m", "services.cli", *args, "--config", str(lab_path))

        cli("router", "hub", "router")
        observer = start("observer", "hub", "-c", OBSERVER, str(lab_path), stdout=subprocess.PIPE)

        unreadable: list[str] = []

        def read_observer() -> None:
            for line in observer.popen.stdout:
                try:
                    read_line(line.decode().rstrip("\n"))
                except Exception as exc:  # a verdict must not rest on a reader that died quietly
                    unreadable.append(f"{exc!r} in {line[:120]!r}")

        def read_line(line: str) -> None:
            kind, t, body = line.split("\t", 2)
            t = float(t)
            if kind == "cmd":
                watch.on_cmd(WheelCommand.model_validate_json(body), t=t)
            elif kind == "state":
                watch.on_state(RobotState.model_validate_json(body), t=t)
            elif kind == "truth":
                watch.on_truth(TruePoses.model_validate_json(body), t=t)
            elif kind == "snap":
                watch.on_snapshot(CoverageSnapshot.model_validate_json(body), t=t)
            elif kind == "alive":
                key, up = json.loads(body)
                watch.on_alive(key, up, t=t)
                token = "/".join(key.split("/")[-2:])
                (alive.add if up else alive.discard)(token)
            watch.read_until = max(getattr(watch, "read_until", 0.0), t)  # after it was taken in
        threading.Thread(target=read_observer, daemon=True).start()

        def check() -> None:
            assert not unreadable, f"the observer's stream had unreadable lines: {unreadable[:3]}"
            for p in procs:
                if p.popen.poll() is not None:
                    raise AssertionError(f"{p.name} exited with {p.popen.returncode}:\n{p.tail()}")

        cli("sim", "cam", "sim")
        wait_until(lambda: check() or all(Path(r.port).exists() for r in lab.robots), 30, "the emulated robots")
        cli("tracker", "cam", "tracker")
        for r in lab.robots:
            cli(f"bridge-{r.id}", r.id, "bridge", "--robot", r.id)
        needed = {"sim/main", "tracker/main", *(f"bridge/{r.id}" for r in lab.robots)}
        wait_until(lambda: check() or needed <= alive, 60, "sim, tracker and bridges on the bus")
        cli("planner", "hub", "planner")
        wait_until(lambda: check() or "planner/main" in alive, 30, "the planner")
        assert addresses_here() == own_addresses
        yield net, watch, alive, [r.id for r in lab.robots], check
    finally:
        for p in reversed(procs):
            p.stop()
        net.delete()
        left = sh("ip", "netns", "list", check=False).stdout
        assert f"cf{net.tag}" not in left, f"namespaces left behind: {left}"


def read_up_to(watch, check, t: float, timeout: float = 15.0) -> None:
    """Wait until the observer's lines stamped up to `t` are parsed: on a loaded machine its
    stream runs seconds behind, and a verdict on what had not been read yet is no verdict."""
    wait_until(lambda: check() or getattr(watch, "read_until", 0.0) >= t, timeout, "the observer's stream read up to now")
    check()


def healthy(watch, check, robots, timeout):
    """Every robot under normal control and in the planner's newest round (none held): a test
    after a restore starts from a lab that has truly taken the restored host back."""
    def ok() -> bool:
        with watch.lock:
            snaps = watch.snaps[-1:]
        return (all((c := watch.last_cmd(r)) is not None and c.reason in NORMAL for r in robots)
                and bool(snaps) and {c.robot for c in snaps[0][1].robots if not c.held} >= set(robots))
    wait_until(lambda: check() or ok(), timeout, "every robot under normal control and planned")


def test_cut_robot_host_stops_that_robot_and_restore_resumes(netns_lab):
    net, watch, alive, ids, check = netns_lab
    healthy(watch, check, ids, 30)
    victim = wait_until(lambda: max(ids, key=watch.true_speed_now) if max(map(watch.true_speed_now, ids)) > MOVING_V
                        else None, 20, "a robot in motion")
    others = [r for r in ids if r != victim]
    v0 = watch.true_speed_now(victim)

    t_cut, t_cut_ns = time.monotonic(), time.time_ns()
    net.cut(victim)
    try:
        cut_robot_host(net, watch, check, ids, victim, others, v0, t_cut, t_cut_ns)
    finally:  # a failed verdict must not leave the host cut for the next test
        net.restore(victim)


# s without any snapshot reaching the observer: the router stalled. Zenoh's router closes a
# silently dead peer's TCP link at lease expiry with SO_LINGER (10 s, zenoh-link-tcp), and that
# close can stall its forwarding for everyone (eclipse-zenoh/zenoh#2718, #1101): seen here once
# in a few runs, snapshots stopped 1.93 s after the cut, as the lease ran out
ROUTER_STALL = 1.0


def cut_robot_host(net, watch, check, ids, victim, others, v0, t_cut, t_cut_ns):
    lease = LEASE_MS / 1000
    time.sleep(lease + 2.0)
    t_end = time.monotonic()
    read_up_to(watch, check, t_end)

    stop = watch.stopped_since(victim, t_cut, t_end)
    assert stop is not None, f"{victim} still moving {t_end - t_cut:.1f} s after its host was cut off"
    print(f"\ncut {victim}'s host (robot at {v0:.3f} m/s): robot truly stopped after {stop - t_cut:.2f} s")
    # its bridge sees no pose for 0.5 s and commands zero; the robot's watchdog (2 s) is the backstop
    assert stop - t_cut <= 2.5

    gone = next((t for t, key, up in watch.alive if t >= t_cut and not up and key.endswith(f"bridge/{victim}")),
                None)

    def first_held():
        return next(((t, s) for t, s in watch.snaps_since(t_cut) if any(c.robot == victim and c.held for c in s.robots)),
                    None)
    # the planner's verdict by its own stamp: a router stall may deliver it late (up to its 10 s linger)
    held = wait_until(lambda: check() or first_held(), 15, f"a snapshot holding {victim}")
    snaps = watch.snaps_since(t_cut, t_end)
    received = [t_cut] + [t for t, _ in watch.snaps_since(t_cut, held[0] + 0.01)]
    stall = max(b - a for a, b in zip(received, received[1:]))
    assert gone is not None, (
        f"{victim}'s token never went: {len(snaps)} snapshots in the {t_end - t_cut:.1f} s "
        f"(received at {[round(t - t_cut, 2) for t, _ in snaps]} s after the cut)")
    held_by_stamp = (held[1].stamp - t_cut_ns) / 1e9
    print(f"  token gone after {gone - t_cut:.2f} s (lease {lease:g} s), planner held it after {held_by_stamp:.2f} s "
          f"(received after {held[0] - t_cut:.2f} s; longest wait for a snapshot {stall:.2f} s)")
    assert held_by_stamp <= lease + 1.5
    router_stalled = stall > ROUTER_STALL
    # the others go on undisturbed; while the router stalls nothing reaches anyone, and they stop
    # on stale poses (safe, and the planner holds them for it) until it forwards again
    allowed = NORMAL | ({"stale_pose"} if router_stalled else set())
    if router_stalled:
        print(f"  the router stalled {stall:.2f} s after the cut (zenoh#2718): the others stopped on stale poses")
    for o in others:
        reasons = {c.reason for _, c in watch.cmds_since(o, t_cut, t_end)}
        assert reasons <= allowed, f"{o} was disturbed by {victim}'s cut: {reasons}"
    assert all(not c.held or (router_stalled and c.held_because == "stale_pose")
               for _, s in snaps for c in s.robots if c.robot in others)

    t_restore = time.monotonic()
    net.restore(victim)
    back = wait_until(lambda: next((t for t, key, up in watch.alive
                                    if t >= t_restore and up and key.endswith(f"bridge/{victim}")), None),
                      20, f"{victim}'s bridge back on the bus")
    rejoined = wait_until(lambda: next((t for t, s in watch.snaps_since(t_restore)
                                        if any(c.robot == victim and not c.held for c in s.robots)), None),
                          10, f"the planner taking {victim} back")
    healthy(watch, check, ids, 10)
    print(f"  restored: bridge back after {back - t_restore:.2f} s, planned again after {rejoined - t_restore:.2f} s")
    p0 = watch.true_position(victim)
    wait_until(lambda: check() or math.dist(p0, watch.true_position(victim)) > 0.01, 20, f"{victim} moving again")


def test_cut_camera_host_stops_every_robot_and_restore_resumes(netns_lab):
    net, watch, alive, ids, check = netns_lab
    healthy(watch, check, ids, 30)
    t_cut = time.monotonic()
    net.cut("cam")  # sim (and with it sim/truth) and tracker: no pose reaches anyone
    try:
        cut_camera_host(net, watch, check, ids, t_cut)
    finally:
        net.restore("cam")


def cut_camera_host(net, watch, check, ids, t_cut):
    time.sleep(LEASE_MS / 1000 + 1.0)
    t_end = time.monotonic()
    read_up_to(watch, check, t_end)
    first = {r: watch.first_cmd(r, t_cut, {"stale_pose"}) for r in ids}
    assert all(first.values()), (f"a bridge never saw its pose go stale: {first}; last reasons "
                                 f"{ {r: [c.reason for _, c in watch.cmds_since(r, t_cut, t_end)][-3:] for r in ids} }")
    delays = {r: t - t_cut for r, t in first.items()}
    print("\ncut the camera host -> stale_pose: " + ", ".join(f"{r} {d:.2f} s" for r, d in delays.items()))
    assert max(delays.values()) <= 1.0
    for r in ids:  # the bridges, still on the bus, report zero commands and still wheels
        after = watch.cmds_since(r, first[r], t_end)
        assert after and all(c.reason == "stale_pose" and c.v == 0 and c.omega == 0 for _, c in after)
        assert watch.wheels_stopped(r, first[r] + 0.5, t_end), f"{r}'s wheels turned without a pose"
    snaps = watch.snaps_since(t_cut + 1.0, t_end)
    assert snaps and all(all(c.held for c in s.robots) for _, s in snaps), "the planner planned on stale poses"

    t_restore = time.monotonic()
    net.restore("cam")
    healthy(watch, check, ids, 20)
    print(f"  restored: every robot under normal control after {time.monotonic() - t_restore:.2f} s")
