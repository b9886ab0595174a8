"""The planner: every T_s it takes the latest pose of each robot, computes the coverage cells,
the laws and the region constraint, and publishes one target per robot plus a snapshot.

Robots with a stale pose (older than planner.pose_timeout) or without a live bridge are held
(their target is where they are) and left out of the coverage computation, so the others
keep covering. Target rounds follow the chapter's experiment protocol by default (new
targets only when every active robot is within d_t of its target), or every period. A robot
held for a moment (less than the protocol's hold_grace) is still one of its round: when it is
back it gets its round target again and the round goes on; held longer, the others' next
round is planned without it (common/coverage/planning.py).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace

import numpy as np

from common.coverage.density import UNIFORM
from common.coverage.laws import coverage_step
from common.coverage.planning import (HEADING_ARRIVAL_TOLERANCE, ROTATION_SCHEMES, BodyRule, PlanSettings,
                                      TargetProtocol, heading_targets, law_targets, reference_headings,
                                      round_displacement, round_rotation)
from common.files.agents import build_agent
from common.files.lab import LabConfig
from common.trust.acceptance import PoseIntake
from common.trust.clock import KeyedRateGate, age_s
from common.wire.keys import all_robots_key, alive_all, cells_key, parse_key, pose_key, target_key
from common.wire.messages import CoverageSnapshot, RobotCell, RobotPose, Target, now_ns
from common.wire.rings import cells_rings


# poses the planner's Zenoh channel holds between two periods (drained delivery, run())
POSE_CHANNEL = 4096


class Planner:
    """The planner's state and one step; the Zenoh wiring is in run()."""

    def __init__(self, lab: LabConfig, *, scheme: str | None = None, mode: str | None = None,
                 require_bridges: bool = True) -> None:
        self.lab = lab
        self.region = lab.region_polygon()
        self.scheme = scheme or lab.planner.scheme
        self.settings = PlanSettings(mode=mode or lab.planner.mode, tolerance=lab.planner.target_tolerance,
                                     step=lab.planner.step)
        self.protocol = TargetProtocol(self.settings)
        self.density = UNIFORM
        self.robots = {r.id: r for r in lab.robots}
        # each robot's Agent (pattern built once); a period only moves it to the newest pose
        self.agents = {r.id: build_agent(r, self.scheme) for r in lab.robots}
        self.require_bridges = require_bridges
        # newest pose per robot, by capture time on this clock; the same checks as the bridges'
        self.intake = PoseIntake(self.robots, self.region, future_tolerance=lab.planner.future_tolerance,
                                 clock_window=lab.planner.clock_window)
        self.bridges_alive: set[str] = set()
        self.excluded: set[str] = set()  # taken out of the trial (teleop): held like a stale pose
        self.lock = threading.Lock()
        self.seq = 0
        self.converged = False
        self.sent_headings: dict[str, float] = {}  # last target heading per robot (kept while it is held)
        self.counters = {"poses": 0, "poses_unknown_robot": 0, "poses_outside_region": 0, "poses_old": 0,
                         "poses_stamp_future": 0, "poses_stamp_out_of_range": 0, "steps": 0,
                         "rounds": 0, "held_robot_steps": 0, "targets_limited_by_bodies": 0}
        # bodies: each round's targets kept apart by the rule `covfleet simulate` applies to a
        # scenario with bodies (common.coverage.planning.BodyRule); off: planner.separate_bodies
        self.body_rule = BodyRule(bodies={r.id: r.body.body() for r in lab.robots},
                                  uncertainty={r.id: r.uncertainty for r in lab.robots}) \
            if lab.planner.separate_bodies else None

    # -- inputs (called from Zenoh's threads) ------------------------------------
    def _refuse(self, counter: str, why: str) -> None:
        self.counters[counter] += 1
        if self.counters[counter] == 1:  # counted always, logged once per kind
            logging.getLogger("covfleet.planner").warning("refused %s (logged once; the status counts %s)", why, counter)

    def on_pose(self, pose: RobotPose, key: str, receive_ns: int | None = None) -> None:
        receive = now_ns() if receive_ns is None else receive_ns
        with self.lock:
            why = self.intake.refusal(pose, receive, receive / 1e9)
        if why is None:
            self.counters["poses"] += 1
        elif why == "unknown_robot":
            self._refuse("poses_unknown_robot", f"a pose of robot {pose.robot!r}, which the lab does not have")
        elif why == "outside_region":
            self._refuse("poses_outside_region", f"a pose of {pose.robot} at ({pose.x:.3f}, {pose.y:.3f}) m, outside the region")
        else:
            self._refuse(f"poses_{why}", f"a pose of {pose.robot}: {why.replace('_', ' ')} (stamp {pose.stamp})")

    @property
    def latest(self) -> dict[str, RobotPose]:
        with self.lock:
            return {r: h.pose for r, h in self.intake.held.items()}

    def on_bridge_alive(self, key: str, alive: bool) -> None:
        robot = parse_key(key).instance  # covfleet/<lab>/alive/bridge/<robot id>
        with self.lock:
            (self.bridges_alive.add if alive else self.bridges_alive.discard)(robot)

    # -- one period --------------------------------------------------------------
    def hold_reasons(self, now_wall_ns: int) -> dict[str, tuple[RobotPose, str | None]]:
        """Every robot with a pose: its newest pose and why it is held this step (None: it takes
        part): "stale_pose" (older than planner.pose_timeout, capture time by this clock,
        wall-clock ns), "no_bridge" (no live bridge, unless require_bridges is off) or "teleop"
        (taken out of the trial by teleop --take)."""
        with self.lock:
            latest = {r: (h.pose, self.intake.origin(r, now_wall_ns)) for r, h in self.intake.held.items()}
            alive = set(self.bridges_alive)
        out: dict[str, tuple[RobotPose, str | None]] = {}
        for rid, (pose, origin) in latest.items():
            # aged by this clock from when it was captured (common/trust/clock.py), never by its stamp alone
            if age_s(now_wall_ns, origin) > self.lab.planner.pose_timeout:
                why = "stale_pose"
            elif self.require_bridges and rid not in alive:
                why = "no_bridge"
            elif rid in self.excluded:
                why = "teleop"
            else:
                why = None
            out[rid] = (pose, why)
        return out

    def active_and_held(self, now_wall_ns: int) -> tuple[dict[str, RobotPose], dict[str, RobotPose]]:
        """(active, held) newest poses by robot (hold_reasons without the reasons)."""
        return _split(self.hold_reasons(now_wall_ns))

    def _apart(self, targets: dict[str, tuple[float, float]], held: dict[str, RobotPose],
               headings: dict[str, float]) -> dict[str, tuple[float, float]]:
        """The round's targets moved the least so no two bodies standing on them touch and none
        crosses the wall (held robots stand where they were seen; a robot with a target heading
        (rad) stands in it, the others in any heading); says so once when the bodies keep the
        fleet from the coverage optimum (counter targets_limited_by_bodies)."""
        if self.body_rule is None:  # planner.separate_bodies = false: the chapter's bare targets
            return targets
        points = {**targets, **{i: (p.x, p.y) for i, p in held.items()}}
        moved, limited = self.body_rule.apply(self.region, self.scheme, points, headings, fixed=held)
        if limited:
            self.counters["targets_limited_by_bodies"] += 1
            if self.counters["targets_limited_by_bodies"] == 1:
                logging.getLogger("covfleet.planner").warning(
                    "the coverage optimum cannot be reached: the robots' bodies keep their targets apart "
                    "(targets moved; the status counts targets_limited_by_bodies)")
        return {i: (float(moved[i][0]), float(moved[i][1])) for i in targets}

    def step(self) -> tuple[dict[str, Target], CoverageSnapshot]:
        """This period's targets (floor frame, m; held robots: where they were last seen) and
        coverage snapshot (cells, H, H_r, H_a) from the latest poses."""
        t0 = time.perf_counter()
        now = now_ns()
        robots = self.hold_reasons(now)
        active, held = _split(robots)
        self.counters["steps"] += 1
        self.counters["held_robot_steps"] += len(held)
        ids = sorted(active)
        targets: dict[str, tuple[float, float]] = {}
        snapshot_cells: list[RobotCell] = []
        H = Hr = Ha = 0.0
        self.protocol.seen(ids, time.monotonic())  # robots of the round held too long have left it
        if ids:
            agents = [replace(self.agents[i], position=(active[i].x, active[i].y), heading=active[i].theta)
                      for i in ids]
            state = coverage_step(self.scheme, self.region, agents, self.density)
            H, Hr, Ha = float(state.H), float(state.Hr), float(state.Ha)
            positions = {i: (active[i].x, active[i].y, active[i].theta) for i in ids}
            if self.protocol.due(positions, time.monotonic()):
                pos = np.array([positions[i][:2] for i in ids])
                unc = np.array([self.robots[i].uncertainty for i in ids])
                new = law_targets(self.region, pos, state.u, unc, self.settings)
                new_headings = None
                if self.scheme in ROTATION_SCHEMES:  # the rotation law's turn becomes a target heading
                    measured = {i: active[i].theta for i in ids}
                    ref = reference_headings(measured, self.sent_headings, self.settings.heading_tolerance)
                    omega = state.omega
                    if any(ref[i] != measured[i] for i in ids):  # mid-turn robots: the law at their sent heading
                        omega = coverage_step(self.scheme, self.region, [replace(a, heading=ref[i]) for i, a in
                                                                         zip(ids, agents)], self.density).omega
                    hs = heading_targets(np.array([ref[i] for i in ids]), omega, self.settings)
                    new_headings = {i: float(h) for i, h in zip(ids, hs)}
                    self.sent_headings.update(new_headings)
                # headings first: robots with one are kept apart by their footprints at it
                new_targets = self._apart({i: (float(t[0]), float(t[1])) for i, t in zip(ids, new)}, held,
                                          new_headings or {})
                self.converged = round_displacement(positions, new_targets) <= self.settings.converged_displacement
                if new_headings is not None:
                    self.converged = self.converged and round_rotation(measured, new_headings) \
                        <= self.settings.converged_rotation
                self.protocol.start_round(new_targets, time.monotonic(), new_headings)
                self.counters["rounds"] += 1
            targets = {i: tuple(self.protocol.targets[i]) for i in ids if i in self.protocol.targets}
            # the cells' coordinates, not shapely geometry (star-shaped disk cells skip it)
            for i, agent, rings in zip(ids, agents, cells_rings(state.cells)):
                snapshot_cells.append(RobotCell(robot=i, cell=rings, x=active[i].x, y=active[i].y,
                                                guaranteed_radius=agent.guaranteed_radius))
        for i, pose in held.items():
            # a held robot is told to stay where it was last seen, never to chase an old target
            # (its round target is kept: back within hold_grace, it is sent that one again)
            targets[i] = (pose.x, pose.y)
            snapshot_cells.append(RobotCell(robot=i, x=pose.x, y=pose.y, held=True, held_because=robots[i][1],
                                            guaranteed_radius=self.agents[i].guaranteed_radius))
        self.seq += 1
        valid_until = now + int(self.lab.bridge.target_timeout * 1e9)
        headings = {i: self.protocol.headings[i] for i in targets if i in self.protocol.headings and i not in held}
        out = {i: Target(stamp=now, seq=self.seq, robot=i, x=t[0], y=t[1], valid_until=valid_until,
                         heading=headings.get(i), heading_tolerance=HEADING_ARRIVAL_TOLERANCE if i in headings else None)
               for i, t in targets.items()}
        snapshot = CoverageSnapshot(stamp=now, seq=self.seq, scheme=self.scheme, robots=snapshot_cells,
                                    H=H, Hr=Hr, Ha=Ha, step_duration=time.perf_counter() - t0,
                                    plan_round=self.protocol.rounds, converged=self.converged and bool(ids))
        return out, snapshot


def _split(robots: dict[str, tuple[RobotPose, str | None]]) -> tuple[dict[str, RobotPose], dict[str, RobotPose]]:
    """hold_reasons' robots as (active, held) poses."""
    return ({r: p for r, (p, why) in robots.items() if why is None},
            {r: p for r, (p, why) in robots.items() if why is not None})


def run(args) -> int:
    from services.planner.trial import attach as attach_trials
    from services.service import Service, load_lab_for, setup_logging

    setup_logging(args.log_level)
    lab = load_lab_for(args.config)
    planner = Planner(lab, scheme=args.scheme, mode=args.mode, require_bridges=not args.no_bridges)
    with Service("planner", "main", lab, config={"scheme": planner.scheme, "mode": planner.settings.mode,
                                                 "period": lab.planner.period}) as svc:
        bus = svc.bus
        pubs = {rid: bus.publisher(target_key(lab.name, rid), Target) for rid in planner.robots}
        cells_pub = bus.publisher(cells_key(lab.name), CoverageSnapshot)
        # each robot's poses at most 10x the camera's rate, cut before decoding: a flood on one
        # robot's pose key neither starves the others nor the 0.1 s step
        gate = KeyedRateGate(0.1 / lab.tracker.fps, burst=64, keys=[pose_key(lab.name, r) for r in planner.robots])
        # drained at each period, just before the step (common/bus.py, SampleChannel): the step
        # needs only each robot's newest pose, and a camera frame's burst of poses then wakes no
        # Python of the planner's while the bridges compute their commands. A pose's receive
        # time is when it is drained (at most one period after its arrival); the clock-offset
        # estimate is the lower envelope over seconds of them, so the drain nearest an arrival
        # sets it. The channel holds POSE_CHANNEL poses: a 10 000/s flood over 0.4 s
        poses = bus.subscribe(all_robots_key(lab.name, "pose"), RobotPose, planner.on_pose,
                              gate=gate, channel=POSE_CHANNEL)
        bus.subscribe_alive(alive_all(lab.name, "bridge"), planner.on_bridge_alive)
        svc.add_counters(lambda: dict(planner.counters))
        svc.add_counters(poses.counters)
        # idle until `covfleet trial start` (or trial.autostart): services/planner/trial.py
        trials = attach_trials(bus, lab, planner, lab_file=str(args.config or ""))
        svc.add_counters(trials.status)
        for what, sub in zip(("cmd", "state"), trials.inputs):  # drained at each period (trial.py)
            svc.add_counters(lambda what=what, sub=sub: {f"{what}_{k}": v for k, v in sub.counters().items()})

        def clock_counters() -> dict[str, int]:
            now = now_ns()
            out = {}
            for rid, ch in planner.intake.channels.items():
                est = ch.estimate(now)
                if est.offset is not None:
                    out[f"clock_offset_pose_{rid}_us"] = est.offset // 1000
            return out
        svc.add_counters(clock_counters)

        def period(_k: int) -> None:
            poses.drain()
            targets, snapshot = planner.step()
            for rid, tgt in trials.gate(targets, snapshot).items():
                pubs[rid].put(tgt)
            cells_pub.put(snapshot)

        svc.run_periodic(lab.planner.period, period)
        trials.close()
    return 0
