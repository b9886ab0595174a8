"""Bad input on every key the services subscribe to (issue 7, "Bad input").

One running loopback lab (router, recorder, sim, tracker, 2 bridges as separate processes on
127.0.0.1) is shared by the whole file. The planner is stopped once the lab is up, so the lab
has NO valid target: from then on any motion command could only come from the garbage. The
garbage is published from the test's own session (the `up` monitor's bus, itself the lab's
consumer of planner/cells and robot/*/cmd) on every key that something subscribes to:

    robot/<id>/target   bridges             robot/<id>/pose   bridges, planner
    fleet/estop         bridges             sim/truth         tracker
    planner/cells, robot/*/cmd              the monitor (and the recorder records everything)

For each key: malformed JSON, wrong schema (missing, extra and mistyped fields, a negative
stamp, a top-level array, a pose sent before its capture stamp), NaN and infinite numbers, an oversized payload, the wrong message
type, a DELETE, a message naming another robot on one robot's key, and, where it means
something, poses outside Ω, targets outside Ω ⊖ r, and keys of robots the lab does not have.
Every variant is sent twice. What must hold:
- each one is dropped and counted: the service's status queryable shows the exact counts per kind;
- logged once per kind: its log holds exactly one "#1" line per (key, kind) and no "#2";
- never a crash: every process is still running;
- never a motion command: no WheelCommand with reason "drive", and the emulated robots' TRUE
  poses (sim/truth) do not move;
- at the end, the planner is started again and gets garbage poses with the tracker stopped (so
  no valid pose either): it publishes no target at all; then the tracker comes back and the
  robots drive again, so the lab survived all of it.
"""
from __future__ import annotations

import json
import math
import re
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import pytest
import zenoh

from common.wire.keys import all_robots_key, cells_key, estop_key, pose_key, status_key, target_key, truth_key
from common.wire.messages import (MAX_PAYLOAD_BYTES, CoverageSnapshot, EStop, RobotPose, RobotState, Target,
                             TruePoses, WheelCommand, encoding_of, now_ns)
from tests.cli_helpers import covfleet_in_process  # status: judged by exit status and output, no interpreter start-up each

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

LAB = "badin"
ROBOTS = ("r1", "r2")
STILL = 0.01      # m: a robot moving less than this over the garbage window has not moved
DRIVE_WAIT = 3.0  # s after the last garbage during which a drive command would still count


# ----------------------------------------------------------------------------- garbage
def _valid(kind: str, robot: str = "r1") -> dict:
    """A schema-valid message body of each kind, placed where it CANNOT cause motion when the
    robot ids and positions are right: callers break it (or move it out of Ω) before sending."""
    now = now_ns()
    if kind == "target":
        return {"stamp": now, "seq": 1, "robot": robot, "x": 0.0, "y": 0.0, "valid_until": now + 10**10}
    if kind == "pose":
        return {"stamp": now, "seq": 1, "robot": robot, "x": 0.0, "y": 0.0, "theta": 0.0, "uncertainty": 0.032,
                "marker": 10}
    if kind == "estop":
        return {"stamp": now, "engaged": True, "reason": "garbage", "source": "test"}
    if kind == "truth":
        return {"stamp": now, "poses": [{"robot": "r1", "x": 0.0, "y": 0.0, "theta": 0.0}]}
    if kind == "cells":
        return {"stamp": now, "seq": 1, "scheme": "awgv", "robots": [], "H": 0.0, "Hr": 0.0, "Ha": 0.0,
                "step_duration": 0.0}
    if kind == "cmd":
        return {"stamp": now, "robot": robot, "v": 0.0, "omega": 0.0, "left": 0.0, "right": 0.0, "reason": "drive"}
    raise ValueError(kind)


MODEL = {"target": Target, "pose": RobotPose, "estop": EStop, "truth": TruePoses, "cells": CoverageSnapshot,
         "cmd": WheelCommand, "state": RobotState}
FLOAT_FIELD = {"target": "x", "pose": "x", "truth": None, "cells": "H", "cmd": "v", "estop": None}


def garbage(kind: str, robot: str = "r1", other_robot: str = "r2") -> list[tuple[str, bytes | None, str, str]]:
    """(label, payload or None for a DELETE, encoding, expected drop kind) for one key kind."""
    enc = encoding_of(MODEL[kind])
    wrong_enc = encoding_of(RobotPose if kind != "pose" else Target)
    body = _valid(kind, robot)
    dumps = lambda d: json.dumps(d).encode()  # noqa: E731
    field = FLOAT_FIELD[kind]
    out = [
        ("truncated JSON", dumps(body)[:-7], enc, "not_json"),
        ("binary", b"\xff\xfe\x00garbage\x80", enc, "not_json"),
        ("missing fields", b'{"stamp": 1}', enc, "schema"),
        ("extra field", dumps({**body, "evil": 1}), enc, "schema"),
        ("negative stamp", dumps({**body, "stamp": -5}), enc, "schema"),
        ("top-level array", b"[1, 2, 3]", enc, "schema"),
        ("mistyped stamp", dumps({**body, "stamp": "yesterday"}), enc, "schema"),
        ("wrong type", dumps(body), wrong_enc, "unknown_type"),
        ("plain text encoding", dumps(body), "text/plain", "unknown_type"),
        ("unknown model", dumps(body), "application/json;Teleport", "unknown_type"),
        ("oversized", dumps(body)[:-1] + b" " * (MAX_PAYLOAD_BYTES + 16) + b"}", enc, "too_large"),
        ("delete", None, enc, "delete"),
        ("NaN stamp", dumps(body).replace(b'"stamp": %d' % body["stamp"], b'"stamp": NaN', 1), enc, "schema"),
    ]
    if field is not None:
        text = dumps(body).decode()
        for literal in ("NaN", "Infinity", "-Infinity", "1e999"):
            out.append((f"{literal} number", re.sub(rf'"{field}": [-0-9.e]+', f'"{field}": {literal}', text).encode(),
                        enc, "schema"))
        out.append(("mistyped number", dumps({**body, field: "far"}), enc, "schema"))
    elif kind == "truth":
        for literal in ("NaN", "Infinity", "1e999"):
            out.append((f"{literal} number", dumps(body).replace(b'"x": 0.0', f'"x": {literal}'.encode()), enc,
                        "schema"))
        out.append(("too many poses", dumps({**body, "poses": body["poses"] * 300}), enc, "schema"))
    if kind in ("target", "pose", "cmd"):
        out.append(("names another robot", dumps(_valid(kind, other_robot)), enc, "schema"))
    if kind == "pose":  # published (sent) before its frame was captured (stamp): one clock cannot say that
        out.append(("sent before its stamp", dumps({**body, "sent": body["stamp"] - 10**6}), enc, "schema"))
    return out


class Observer:
    """Commands, targets and true poses seen on the bus (receive time = time.monotonic())."""

    def __init__(self, bus) -> None:
        self.lock = threading.Lock()
        self.cmds: list[tuple[float, WheelCommand]] = []
        self.targets: list[tuple[float, Target]] = []
        self.truth: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
        bus.subscribe(all_robots_key(LAB, "cmd"), WheelCommand, self._on_cmd)
        bus.subscribe(all_robots_key(LAB, "target"), Target, self._on_target)
        bus.subscribe(truth_key(LAB), TruePoses, self._on_truth)

    def _on_cmd(self, cmd: WheelCommand, _key: str) -> None:
        with self.lock:
            self.cmds.append((time.monotonic(), cmd))

    def _on_target(self, target: Target, _key: str) -> None:
        with self.lock:
            self.targets.append((time.monotonic(), target))

    def _on_truth(self, msg: TruePoses, _key: str) -> None:
        t = time.monotonic()
        with self.lock:
            for p in msg.poses:
                self.truth[p.robot].append((t, p.x, p.y))

    def drives_since(self, t0: float) -> list[WheelCommand]:
        with self.lock:
            return [c for t, c in self.cmds if t >= t0 and (c.reason == "drive" or c.v != 0.0 or c.omega != 0.0)]

    def cmds_since(self, t0: float) -> list[WheelCommand]:
        with self.lock:
            return [c for t, c in self.cmds if t >= t0]

    def targets_since(self, t0: float) -> list[Target]:
        with self.lock:
            return [g for t, g in self.targets if t >= t0]

    def travel_since(self, robot: str, t0: float) -> float:
        """Largest distance (m) of the robot's true position from where it was at t0."""
        with self.lock:
            samples = [(x, y) for t, x, y in self.truth[robot] if t >= t0]
        if not samples:
            return math.nan
        x0, y0 = samples[0]
        return max(math.hypot(x - x0, y - y0) for x, y in samples)


class GarbageLab:
    def __init__(self, out_dir: Path) -> None:
        from services.lab.up import LoopbackLab

        self.lab = LoopbackLab(out_dir, robots=len(ROBOTS), lab_name=LAB)
        try:
            self.lab.start()
        except BaseException:
            self.lab.fleet.stop()
            raise
        self.bus = self.lab.monitor.bus
        self.session: zenoh.Session = self.bus.session
        self.observer = Observer(self.bus)
        self.sent: dict[str, Counter] = defaultdict(Counter)  # subscribed key -> drop kind -> count
        # The lab has no valid target from here on.
        self.lab.fleet.stop(["planner"])
        self.wait_no_drive()

    def wait_no_drive(self, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            t0 = time.monotonic()
            time.sleep(1.5)
            cmds = self.observer.cmds_since(t0)
            if {c.robot for c in cmds} >= set(ROBOTS) and not self.observer.drives_since(t0):
                return
        raise AssertionError("the bridges still drive without a planner")

    def put(self, key: str, payload: bytes | None, encoding: str) -> None:
        if payload is None:
            self.session.delete(key, congestion_control=zenoh.CongestionControl.BLOCK)
        else:
            self.session.put(key, payload, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK)

    def send(self, key: str, items, *, counted_as: str | None = None, times: int = 2) -> None:
        """Send every item `times` times on `key`; count what the subscriber of `counted_as`
        (default: the same key) must drop."""
        for _ in range(times):
            for _label, payload, encoding, kind in items:
                self.put(key, payload, encoding)
                self.sent[counted_as or key][kind] += 1
                time.sleep(0.002)  # a burst, but not one Zenoh's queues drop

    def status(self, service: str, instance: str) -> dict[str, int]:
        answers = self.bus.query_status(status_key(LAB, service, instance), timeout=2.0)
        assert answers, f"{service}/{instance} does not answer its status query"
        return dict(answers[0].counters)

    def log(self, process: str) -> str:
        return (self.lab.out_dir / "logs" / f"{process}.log").read_text(errors="replace")

    def assert_alive(self) -> None:
        dead = {p.name: p.popen.returncode for p in self.lab.fleet.procs
                if p.name != "planner" and p.popen.poll() is not None}
        assert not dead, f"processes exited: {dead}\n" + "\n".join(
            f"{p.name}:\n{p.log_tail()}" for p in self.lab.fleet.procs if p.name in dead)

    def close(self) -> None:
        if self.lab.monitor is not None:
            self.lab.monitor.close()
            self.lab.monitor = None
        self.lab.exit_codes = self.lab.fleet.stop()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    g = GarbageLab(tmp_path_factory.mktemp("bad-input"))
    try:
        yield g
    finally:
        g.close()


def wait_counters(lab: GarbageLab, service: str, instance: str, expected: dict[str, int],
                  timeout: float = 10.0) -> dict[str, int]:
    """Poll the status until every expected counter has its value; the last status."""
    deadline = time.monotonic() + timeout
    while True:
        counters = lab.status(service, instance)
        if all(counters.get(k, 0) == v for k, v in expected.items()) or time.monotonic() > deadline:
            return counters
        time.sleep(0.3)


def check_counted(counters: dict[str, int], expected: dict[str, int], who: str) -> None:
    wrong = {k: (counters.get(k, 0), v) for k, v in expected.items() if counters.get(k, 0) != v}
    assert not wrong, f"{who}: counters (got, expected): {wrong}"


def check_logged_once(log: str, key: str, kinds, who: str) -> None:
    for kind in kinds:
        first = log.count(f"subscriber {key}: dropped {kind} message #1 on")
        second = log.count(f"subscriber {key}: dropped {kind} message #2 on")
        assert (first, second) == (1, 0), f"{who}: {kind} drops on {key} logged {first}x #1, {second}x #2"


def check_rejection_logged_once(log: str, counter: str, who: str) -> None:
    """A well-formed message refused by a service's own rules is logged once, naming its counter."""
    lines = [line for line in log.splitlines() if "logged once" in line and f"counts {counter}" in line]
    assert len(lines) == 1, f"{who}: {len(lines)} log lines for {counter}"


def check_no_motion(lab: GarbageLab, t0: float) -> None:
    time.sleep(DRIVE_WAIT)
    drives = lab.observer.drives_since(t0)
    assert not drives, f"motion commands after garbage: {drives[:3]}"
    assert lab.observer.cmds_since(t0), "no command at all was observed (are the bridges running?)"
    for robot in ROBOTS:
        travel = lab.observer.travel_since(robot, t0)
        assert travel < STILL, f"{robot} moved {travel:.3f} m while the lab got garbage"


# ----------------------------------------------------------------------------- tests
def test_garbage_targets_are_dropped_counted_and_never_drive(lab):
    t0 = time.monotonic()
    for robot, other in (("r1", "r2"), ("r2", "r1")):
        key = target_key(LAB, robot)
        lab.send(key, garbage("target", robot, other))
    # well-formed targets a bridge must refuse: outside Ω ⊖ r (far away, and on a vertex of Ω,
    # which is inside Ω but closer than r to its boundary), and one already expired
    region_vertex = lab.lab.lab.region.vertices[0]
    refused = [("far outside", json.dumps({**_valid("target"), "x": 5.0, "y": 5.0}).encode()),
               ("on a vertex of Ω", json.dumps({**_valid("target"), "x": region_vertex[0],
                                                "y": region_vertex[1]}).encode())]
    t_refused = time.monotonic()
    for _ in range(2):
        for _label, payload in refused:
            lab.put(target_key(LAB, "r1"), payload, encoding_of(Target))
    time.sleep(0.6)  # a few safety ticks with the refused target held
    expired = {**_valid("target"), "x": 0.1, "y": 0.1, "stamp": now_ns() - 5 * 10**9, "valid_until": now_ns() - 10**9}
    lab.put(target_key(LAB, "r1"), json.dumps(expired).encode(), encoding_of(Target))
    # targets for a robot the lab does not have: nobody may act on them
    for _ in range(2):
        lab.put(target_key(LAB, "r9"), json.dumps(_valid("target", "r9")).encode(), encoding_of(Target))
    for robot in ROBOTS:
        expected = {f"target_dropped_{kind}": n for kind, n in lab.sent[target_key(LAB, robot)].items()}
        counters = wait_counters(lab, "bridge", robot, expected)
        check_counted(counters, expected, f"bridge {robot}")
        # the bridge's own per-key totals agree
        assert counters["dropped"] >= sum(expected.values())
    r1 = lab.status("bridge", "r1")
    # refused by the safety rules (counted per decision refused, not per message): zero velocity
    assert r1.get("rejected_target_outside_region", 0) >= 1, r1
    assert "region" in {c.reason for c in lab.observer.cmds_since(t_refused) if c.robot == "r1"}
    check_no_motion(lab, t0)
    check_rejection_logged_once(lab.log("bridge-r1"), "rejected_target_outside_region", "bridge r1")
    for robot in ROBOTS:
        check_logged_once(lab.log(f"bridge-{robot}"), target_key(LAB, robot),
                          set(lab.sent[target_key(LAB, robot)]), f"bridge {robot}")
    lab.assert_alive()


def test_garbage_poses_are_dropped_counted_and_never_drive(lab):
    t0 = time.monotonic()
    for robot, other in (("r1", "r2"), ("r2", "r1")):
        lab.send(pose_key(LAB, robot), garbage("pose", robot, other))
    outside = [json.dumps({**_valid("pose"), "x": 50.0, "y": -3.0}).encode(),
               json.dumps({**_valid("pose"), "x": 0.0, "y": 1.5}).encode()]
    for payload in outside * 2:
        lab.put(pose_key(LAB, "r1"), payload, encoding_of(RobotPose))
    for _ in range(2):  # a robot the lab does not have
        lab.put(pose_key(LAB, "r9"), json.dumps(_valid("pose", "r9")).encode(), encoding_of(RobotPose))
    for robot in ROBOTS:
        expected = {f"pose_dropped_{kind}": n for kind, n in lab.sent[pose_key(LAB, robot)].items()}
        check_counted(wait_counters(lab, "bridge", robot, expected), expected, f"bridge {robot}")
    r1 = lab.status("bridge", "r1")
    assert r1.get("rejected_pose_outside_region", 0) == 4, r1
    check_no_motion(lab, t0)
    check_rejection_logged_once(lab.log("bridge-r1"), "rejected_pose_outside_region", "bridge r1")
    for robot in ROBOTS:
        check_logged_once(lab.log(f"bridge-{robot}"), pose_key(LAB, robot),
                          set(lab.sent[pose_key(LAB, robot)]), f"bridge {robot}")
    lab.assert_alive()


def test_garbage_estops_are_dropped_and_counted(lab):
    t0 = time.monotonic()
    key = estop_key(LAB)
    lab.send(key, garbage("estop"))
    expected = {f"estop_dropped_{kind}": n for kind, n in lab.sent[key].items()}
    for robot in ROBOTS:
        counters = wait_counters(lab, "bridge", robot, expected)
        check_counted(counters, expected, f"bridge {robot}")
        assert counters.get("estops", 0) == 0, "a malformed e-stop was acted on"
        check_logged_once(lab.log(f"bridge-{robot}"), key, set(lab.sent[key]), f"bridge {robot}")
    check_no_motion(lab, t0)
    reasons = {c.reason for c in lab.observer.cmds_since(t0)}
    assert "estop" not in reasons, reasons
    lab.assert_alive()


def test_garbage_truth_is_dropped_by_the_tracker(lab):
    t0 = time.monotonic()
    key = truth_key(LAB)
    before = lab.status("tracker", "main")
    lab.send(key, garbage("truth"))
    expected = {f"truth_dropped_{kind}": before.get(f"truth_dropped_{kind}", 0) + n for kind, n in lab.sent[key].items()}
    counters = wait_counters(lab, "tracker", "main", expected)
    check_counted(counters, expected, "tracker")
    # it goes on seeing the robots from the simulator's real truth
    frames = counters.get("frames", 0)
    time.sleep(1.0)
    after = lab.status("tracker", "main")
    assert after.get("frames", 0) > frames and after.get("poses_published", 0) > counters.get("poses_published", 0)
    check_logged_once(lab.log("tracker"), key, set(lab.sent[key]), "tracker")
    check_no_motion(lab, t0)
    lab.assert_alive()


def test_garbage_cells_and_commands_are_dropped_by_their_consumers(lab):
    """The monitor of `covfleet up` consumes planner/cells and robot/*/cmd; the recorder
    records everything raw and must survive it."""
    monitor = lab.lab.monitor
    snapshot_before = monitor.snapshot
    lab.send(cells_key(LAB), garbage("cells"))
    for robot, other in (("r1", "r2"), ("r2", "r1")):
        lab.send(all_robots_key(LAB, "cmd").replace("*", robot), garbage("cmd", robot, other),
                 counted_as=all_robots_key(LAB, "cmd"))
    time.sleep(1.0)
    monitor.take()  # the monitor decodes what waits in Zenoh when it is read (drained delivery)
    counters = monitor.bus.counters()
    prefix = f"covfleet/{LAB}/"
    for key in (cells_key(LAB), all_robots_key(LAB, "cmd")):
        short = key.removeprefix(prefix)
        for kind, n in lab.sent[key].items():
            # each garbage message reached the monitor's subscriber (and the test's own
            # observer on robot/*/cmd, which validates the same way)
            assert counters.get(f"{short} dropped_{kind}", 0) >= n, (short, kind, counters)
    assert monitor.snapshot is snapshot_before, "a malformed snapshot replaced the monitor's"
    assert not [r for r in monitor.reasons.values() if r not in
                ("drive", "arrived", "region", "stale_target", "stale_pose", "no_target", "no_pose", "connect",
                 "estop", "link_lost", "shutdown")]
    recorder = lab.status("recorder", "main")
    assert recorder.get("write_errors", 0) == 0, recorder
    lab.assert_alive()


def test_every_service_still_answers_with_its_drop_counts(lab):
    """After all of it, every service answers its status and reports the drops in its totals."""
    for service, instance in (("bridge", "r1"), ("bridge", "r2"), ("tracker", "main"), ("sim", "main"),
                              ("recorder", "main"), ("router", "main")):
        counters = lab.status(service, instance)
        if service in ("bridge", "tracker"):
            assert counters.get("dropped", 0) > 0, (service, counters)
    lab.assert_alive()


def test_bogus_liveliness_tokens_and_queries_crash_nothing(lab):
    """Liveliness tokens no service declares (a robot the lab does not have, odd chunks) and
    status queries with garbage parameters and payloads: every service still answers, and the
    planner (started in the next test) sees the bogus bridge token without acting on it."""
    prefix = f"covfleet/{LAB}/alive"
    lab.tokens = [lab.session.liveliness().declare_token(f"{prefix}/{tail}")
                  for tail in ("bridge/r9", "bridge/x y", "bridge/ü", "a/b/c/d", "bridge", "planner/fake")]
    replies = list(lab.session.get(f"covfleet/{LAB}/svc/*/*/status?evil=1;x=%00", payload=b"\xff{not json",
                                   timeout=3.0))
    services = set()
    for reply in replies:
        assert reply.ok is not None, reply.err.payload.to_string()
        services.add(str(reply.ok.key_expr).split("/")[3])
    assert services >= {"bridge", "tracker", "sim", "recorder", "router"}, services
    time.sleep(1.0)
    for robot in ROBOTS:
        lab.status("bridge", robot)
    lab.assert_alive()


def test_covfleet_status_survives_garbage_status_replies(lab):
    """`covfleet status` (the operator's view) with bogus tokens alive and queryables answering
    garbage, an error, a NaN counter and another model: it still lists the real services."""
    from common.wire.messages import ServiceStatus

    def replier(payload: bytes | None, encoding: str):
        def on_query(query: zenoh.Query) -> None:
            if payload is None:
                query.reply_err("evil error")
            else:
                query.reply(query.key_expr, payload, encoding=encoding)
        return on_query

    good = {"stamp": now_ns(), "service": "evil", "instance": "x", "version": "1", "started": 0, "lab": LAB}
    status_enc = encoding_of(ServiceStatus)
    replies = {"not-json": (b"{]", status_enc), "error": (None, status_enc),
               "nan": (json.dumps({**good, "counters": {"x": 1}}).replace('"x": 1', '"x": NaN').encode(), status_enc),
               "huge": (b" " * (MAX_PAYLOAD_BYTES + 10), status_enc),
               "wrong-model": (json.dumps(_valid("target")).encode(), encoding_of(Target))}
    queryables = [lab.session.declare_queryable(status_key(LAB, "evil", name), replier(payload, enc))
                  for name, (payload, enc) in replies.items()]
    try:
        time.sleep(0.5)
        res = covfleet_in_process("status", "--config", str(lab.lab.lab_path), "--json", "--timeout", "2")
        assert res.returncode == 0, res.stderr
        out = json.loads(res.stdout)
        listed = {(s["service"], s["instance"]) for s in out["status"]}
        assert {("bridge", "r1"), ("bridge", "r2"), ("tracker", "main"), ("recorder", "main")} <= listed
        assert not [s for s in listed if s[0] == "evil"], listed
        # the human-readable listing copes with the bogus tokens too
        res = covfleet_in_process("status", "--config", str(lab.lab.lab_path), "--timeout", "2")
        assert res.returncode == 0, res.stderr
        assert "bridge/r1: pid" in res.stdout and "a/b/c/d" in res.stdout, res.stdout
    finally:
        for q in queryables:
            q.undeclare()
    lab.assert_alive()


def test_planner_publishes_no_target_from_garbage_poses(lab):
    """The planner, started again with the tracker stopped (no valid pose anywhere), gets every
    kind of bad pose: it drops and counts them and publishes no target; then the tracker comes
    back and the robots drive again."""
    lab.lab.fleet.stop(["tracker"])
    lab.lab.fleet.procs = [p for p in lab.lab.fleet.procs if p.name != "tracker"]  # stopped on purpose
    lab.lab.start_service("planner")
    time.sleep(1.0)
    t0 = time.monotonic()
    pose_expr = all_robots_key(LAB, "pose")
    for robot, other in (("r1", "r2"), ("r2", "r1")):
        lab.send(pose_key(LAB, robot), garbage("pose", robot, other), counted_as=pose_expr)
    outside = json.dumps({**_valid("pose"), "x": 50.0, "y": -3.0}).encode()
    unknown = json.dumps(_valid("pose", "r9")).encode()
    for _ in range(3):
        lab.put(pose_key(LAB, "r1"), outside, encoding_of(RobotPose))
        lab.put(pose_key(LAB, "r9"), unknown, encoding_of(RobotPose))
    short = pose_expr.removeprefix(f"covfleet/{LAB}/")[:40]
    expected = {f"{short} dropped_{kind}": n for kind, n in lab.sent[pose_expr].items()}
    expected.update({"poses_outside_region": 3, "poses_unknown_robot": 3, "poses": 0})
    counters = wait_counters(lab, "planner", "main", expected)
    check_counted(counters, expected, "planner")
    assert counters.get("steps", 0) > 0, "the planner is not stepping"
    check_no_motion(lab, t0)
    targets = lab.observer.targets_since(t0)
    assert not targets, f"the planner published targets from garbage: {targets[:3]}"
    check_logged_once(lab.log("planner"), pose_expr, set(lab.sent[pose_expr]), "planner")
    for counter in ("poses_outside_region", "poses_unknown_robot"):
        check_rejection_logged_once(lab.log("planner"), counter, "planner")
    assert lab.lab.fleet.get("planner").popen.poll() is None
    lab.assert_alive()
    # the lab is still whole: with the tracker back the robots are driven again
    lab.lab.start_service("tracker")
    t1 = time.monotonic()
    deadline = t1 + 30.0
    while time.monotonic() < deadline and not [c for c in lab.observer.drives_since(t1) if c.reason == "drive"]:
        time.sleep(0.2)
    assert [c for c in lab.observer.drives_since(t1) if c.reason == "drive"], "the robots did not drive again"
    assert {g.robot for g in lab.observer.targets_since(t1)} <= set(ROBOTS)


def test_the_recorder_kept_the_garbage_readable(lab):
    """The recorder records what was on the bus, garbage included (that is the evidence), and
    its file stays a valid MCAP the mcap library reads back."""
    from mcap.reader import make_reader

    recorder = lab.status("recorder", "main")
    assert recorder.get("write_errors", 0) == 0 and recorder.get("deletes", 0) > 0, recorder
    codes = lab.lab.fleet.stop(["recorder"])
    assert codes == {"recorder": 0}, codes
    path = lab.lab.out_dir / "run.mcap"
    per_topic: Counter = Counter()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages():
            topic = channel.topic.lstrip("/")
            per_topic[topic] += 1
            assert len(message.data) <= 2 * MAX_PAYLOAD_BYTES
    key = target_key(LAB, "r1")
    sent_puts = sum(n for kind, n in lab.sent[key].items() if kind != "delete")
    assert per_topic[key] >= sent_puts, (per_topic[key], sent_puts)
    assert per_topic[target_key(LAB, "r9")] >= 2  # a robot the lab does not have: recorded, not acted on
    assert per_topic[truth_key(LAB)] > 0 and per_topic[cells_key(LAB)] > 0
