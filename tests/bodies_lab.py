"""A loopback lab for the bodies tests: router, recorder, sim, tracker and bridges as real
processes on 127.0.0.1, the robots placed where a test wants them, targets published by the
test itself (no planner unless asked), and everything judged from the simulator's true poses
(sim/truth) and its contacts (sim/contact)."""
from __future__ import annotations

import math
import threading
import time
import tomllib
from collections import defaultdict
from pathlib import Path

from common.bodies import body_gap, wall_depth
from common.wire.keys import all_robots_key, contact_key, status_key, target_key, truth_key
from common.wire.messages import Contact, Target, TruePoses, WheelCommand, now_ns


class BodiesLab:
    """with BodiesLab(tmp, poses={...}, guard=True) as lab: lab.drive({...}); lab.wait_arrived(...)"""

    def __init__(self, out: Path, poses: dict[str, tuple[float, float, float]], *, robots: int | None = None,
                 guard: bool = True, name: str = "bodies", planner: bool = False, bridge: dict | None = None,
                 **lab_options) -> None:
        from common.files.lab import load_lab
        from services.lab.labfile import dumps_toml
        from services.lab.up import LoopbackLab

        self.loop = LoopbackLab(out, robots=robots or len(poses), lab_name=name, **lab_options)
        doc = tomllib.loads(self.loop.lab_path.read_text())
        ids = [r["id"] for r in doc["robots"]]
        if poses:
            doc["sim"] = {**doc.get("sim", {}), "initial_poses": {rid: list(poses[rid]) for rid in ids if rid in poses}}
        doc["bridge"] = {**doc.get("bridge", {}), "collision_guard": guard, **(bridge or {})}
        self.loop.lab_path.write_text("# covfleet bodies tests\n" + dumps_toml(doc))
        self.loop.lab = load_lab(self.loop.lab_path)
        self.lab = self.loop.lab
        self.ids = ids
        self.bodies = {r.id: r.body.body() for r in self.lab.robots}
        self.region = self.lab.region_polygon()
        self.planner = planner
        self.lock = threading.Lock()
        self.truth: list[tuple[float, dict[str, tuple[float, float, float]]]] = []
        self.last: dict[str, tuple[float, float, float]] = {}   # newest true pose per robot
        self.contacts: list[Contact] = []
        self.cmds: dict[str, list[WheelCommand]] = defaultdict(list)
        self.targets: dict[str, tuple[float, float]] = {}
        self.closest = math.inf          # m: smallest gap between two true bodies
        self.closest_pair: tuple[str, str] | None = None
        self.wall_closest = math.inf     # m: smallest clearance of a true body from the wall
        self._stop = threading.Event()
        self._publisher: threading.Thread | None = None
        self.killed: set[str] = set()

    # -- life cycle ------------------------------------------------------------
    def __enter__(self) -> "BodiesLab":
        try:  # LoopbackLab's start, the planner only if asked, the test's subscriptions first
            self.loop.start(planner=self.planner, on_bus=self._subscribe)
            self._publisher = threading.Thread(target=self._publish_targets, daemon=True)
            self._publisher.start()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _subscribe(self, bus) -> None:
        name = self.lab.name
        bus.subscribe(truth_key(name), TruePoses, self._on_truth)
        bus.subscribe(contact_key(name), Contact, self._on_contact)
        bus.subscribe(all_robots_key(name, "cmd"), WheelCommand, self._on_cmd)
        self.pubs = {rid: bus.publisher(target_key(name, rid), Target) for rid in self.ids}

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._publisher is not None:  # done with its publishers before the bus closes them
            self._publisher.join(5.0)
        if self.loop.monitor is not None:
            self.loop.monitor.close()
            self.loop.monitor = None
        self.loop.exit_codes = self.loop.fleet.stop()

    def recording(self) -> Path:
        """run.mcap, once the lab has stopped: the recorder must have finished it itself (exit 0;
        killed at the supervisor's stop time it leaves run.mcap.part), said with its log if not."""
        path = self.loop.out_dir / "run.mcap"
        proc = self.loop.fleet.get("recorder")
        assert self.loop.exit_codes.get("recorder") == 0 and path.exists(), (
            f"the recorder exited with {self.loop.exit_codes.get('recorder')} and run.mcap "
            f"{'exists' if path.exists() else 'is missing'}; its log ends:\n{proc.log_tail()}")
        return path

    # -- feeding -------------------------------------------------------------------
    def _on_truth(self, msg: TruePoses, _key: str) -> None:
        poses = {p.robot: (p.x, p.y, p.theta) for p in msg.poses}
        ids = sorted(poses)
        with self.lock:
            self.truth.append((time.monotonic(), poses))
            self.last.update(poses)
            for k, a in enumerate(ids):
                w = -wall_depth(self.bodies[a], poses[a], self.region)
                self.wall_closest = min(self.wall_closest, w)
                for b in ids[k + 1:]:
                    # each body lies within its reach of its robot point, so the gap is at least
                    # the centres' distance less both reaches: a pair that cannot beat the
                    # closest so far is not measured (at 50 Hz, 28 shapely gaps for eight robots)
                    apart = math.dist(poses[a][:2], poses[b][:2]) - self.bodies[a].reach - self.bodies[b].reach
                    if apart > 0.5 or apart >= self.closest:
                        continue
                    g = body_gap(self.bodies[a], poses[a], self.bodies[b], poses[b])
                    if g < self.closest:
                        self.closest, self.closest_pair = g, (a, b)

    def _on_contact(self, msg: Contact, _key: str) -> None:
        with self.lock:
            self.contacts.append(msg)

    def _on_cmd(self, msg: WheelCommand, _key: str) -> None:
        with self.lock:
            self.cmds[msg.robot].append(msg)

    def _publish_targets(self) -> None:
        seq = 0
        while not self._stop.wait(0.1):
            with self.lock:
                targets = dict(self.targets)
            seq += 1
            now = now_ns()
            for rid, (x, y) in targets.items():
                self.pubs[rid].put(Target(stamp=now, seq=seq, robot=rid, x=x, y=y, valid_until=now + 900_000_000))

    # -- use -------------------------------------------------------------------------
    def drive(self, targets: dict[str, tuple[float, float]]) -> None:
        with self.lock:
            self.targets.update(targets)

    def wait_tracked(self, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                if self.truth and set(self.truth[-1][1]) >= set(self.ids):
                    return
            time.sleep(0.05)
        raise AssertionError("the simulator's true poses did not arrive")

    def pose(self, rid: str) -> tuple[float, float, float]:
        with self.lock:
            return self.truth[-1][1][rid]

    def distance_to_target(self, rid: str) -> float:
        x, y, _ = self.pose(rid)
        tx, ty = self.targets[rid]
        return math.hypot(tx - x, ty - y)

    def wait_arrived(self, rids, tolerance: float, timeout: float) -> dict[str, float | None]:
        """Seconds until each robot was within `tolerance` m of its target (None: never)."""
        t0 = time.monotonic()
        arrived: dict[str, float | None] = {r: None for r in rids}
        while time.monotonic() - t0 < timeout and any(v is None for v in arrived.values()):
            self.check()
            for r in rids:
                if arrived[r] is None and self.distance_to_target(r) <= tolerance:
                    arrived[r] = time.monotonic() - t0
            time.sleep(0.05)
        return arrived

    def check(self) -> None:
        """Every service still runs (but the ones a test killed)."""
        for p in self.loop.fleet.procs:
            if p.name not in self.killed and p.popen.poll() is not None:
                raise AssertionError(f"{p.name} exited with status {p.popen.returncode}: {p.log_tail()}")

    def kill(self, name: str) -> None:
        self.killed.add(name)
        p = self.loop.fleet.get(name)
        p.popen.kill()
        p.popen.wait(10)

    def fault(self, **params) -> str:
        """Ask the simulator's fault queryable (robot=..;hide=.. etc., services/sim/service.py)."""
        key = status_key(self.lab.name, "sim", "main").rsplit("/", 1)[0] + "/fault"
        selector = key + "?" + ";".join(f"{k}={v}" for k, v in params.items())
        # one query, not retried (a fault is an action); its time is not what is tested: 10 s under load
        replies = list(self.loop.monitor.bus.session.get(selector, timeout=10.0))
        assert replies, f"no reply from {key}"
        r = replies[0]
        if r.ok is None:
            raise AssertionError(f"fault {params}: {r.err.payload.to_string()}")
        return r.ok.payload.to_string()

    def last_pose(self, rid: str) -> tuple[float, float, float]:
        """The newest true pose of a robot, also while its marker is hidden (sim/truth then
        leaves it out: the camera does not see it)."""
        with self.lock:
            return self.last[rid]

    def gap(self, a: str, b: str) -> float:
        """Floor between the true bodies of robots a and b (m), at their newest true poses."""
        with self.lock:
            pa, pb = self.last[a], self.last[b]
        return body_gap(self.bodies[a], pa, self.bodies[b], pb)

    def status(self, service: str, instance: str = "main", *, attempts: int = 4, timeout: float = 5.0):
        """The service's status. Asked again when no reply came within `timeout` s: under load
        (2 cores at load 9-13) the simulator's eight emulator threads and its truth loop hold the
        GIL and its reply once took over 3 s; what a test asserts is the counters, not how soon
        they come."""
        key = status_key(self.lab.name, service, instance)
        for _ in range(attempts):
            got = self.loop.monitor.bus.query_status(key, timeout=timeout)
            if got:
                return got[0]
            self.check()   # a service that died is said as such, not as a missing reply
        raise AssertionError(f"no status from {service}/{instance} in {attempts} queries of {timeout:.0f} s")

    def contact_count(self) -> int:
        """Contacts the simulator counted (its status), which every Contact message also carries."""
        return int(self.status("sim").counters.get("contacts", 0))
