"""Trials: when the planner's targets reach the robots, and what a trial leaves in the recording.

States of the fleet (the planner computes and publishes cells in every state):

    idle     no trial yet: no target is published, so every bridge commands zero ("no_target")
    running  a trial is open: the coverage targets go out as computed
    holding  the trial was stopped: every robot's target is where it was at the stop
    homing   driving every robot back to the start poses, through the bridges' safety rules
             like any target: its start point, then, once its bridge has stopped there
             ("arrived", within d_t), a pose target (the point and the start heading) so it
             turns in place; -> homed when all are within d_t of their points and d_θ of their
             headings. A robot the collision guard keeps from its turn (TURN_STALL) is homed by
             its point; one it keeps short of its point (within SHORT_RANGE, POINT_STALL) where it
             stands, which the homed event says (a neighbour's body is in the way)
    homed    holding at the start poses (a robot homed short: where it was homed)

`covfleet trial start|stop|home` ask the planner through its queryable
covfleet/<lab>/trial/control (TrialRequest -> TrialReply). Arming is refused, with the reason,
while the e-stop is engaged (seen on fleet/estop or in a bridge's last command), a robot's pose
is stale or a bridge is missing (unless allow_missing: those robots are left out). A trial
publishes TrialEvent markers (start with its metadata: name, who, lab file, start poses; stop;
home; homed) and, when it closes, a TrialSummary (H_a start -> end, duration, stops by reason,
stall contacts, lowest battery), all recorded with everything else.

A robot under `covfleet teleop --take` (TeleopCommands on robot/<id>/teleop) is out of the
trial: the planner holds it (left out of the coverage, like a stale pose) until it is released.

With the lab file's trial.autostart (the generated loopback lab), the planner opens its trial
by itself at once; its start marker goes out when every robot has a pose.

Thread-safety: inputs arrive on Zenoh threads, gate() runs on the planner's loop; one lock.
The bridges' commands and states (every robot's, ~75 a second in the loopback lab) wait in
Zenoh (drained delivery, common/bus.py) and are folded in, in order, by take(): at each
period's gate() and before a request or close() changes the state, so each is counted in the
state it arrived in. As callbacks they woke one of zenoh-python's threads each, beside the
bridges computing their commands on the same cores.
"""
from __future__ import annotations

import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field

from common.files.lab import LabConfig
from common.wire.messages import (TELEOP_HOLD, CoverageSnapshot, EStop, RobotState, RobotTrialStats, Target, TeleopCommand,
                             TrialEvent, TrialReply, TrialRequest, TrialSummary, TruePose, WheelCommand, now_ns)
from common.angles import wrap_angle
from common.coverage.planning import HEADING_ARRIVAL_TOLERANCE, project_into

log = logging.getLogger("covfleet.planner.trial")

# a homing robot at its point is sent its heading unless it drifts this many d_t away while
# turning (as the bridge's pose target law keeps a point reached: services/robot_bridge/feedback.py)
RESUME_FACTOR = 3.0
# s: a homing robot whose heading error has not shrunk by TURN_PROGRESS rad for this long is held
# up by the collision guard (a turn in place it filters to nothing): homed by its point only
TURN_STALL = 5.0
TURN_PROGRESS = 0.05
# s: a homing robot within SHORT_RANGE m of its start point that has come no POINT_PROGRESS m
# nearer for this long is held short by the collision guard (its body, at the heading it has,
# does not fit beside a neighbour already home: seen on a loaded machine, where the neighbours'
# pose ages inflate them): homed where it stands, its shortfall said in the homed event
POINT_STALL = 5.0
POINT_PROGRESS = 0.005
SHORT_RANGE = 0.1
# commands and states Zenoh holds for the planner between two takes (a period, 0.1 s): a full
# channel makes the session's receiving thread wait (the poses too), so it holds a 10 000/s
# flood for 0.4 s, as the pose channel does (services/planner/service.py POSE_CHANNEL)
INPUT_CHANNEL = 4096
STATES = ("idle", "running", "holding", "homing", "homed")  # the status counter trial_state is the index
# Reasons of a bridge command that mean "this robot was made to stop" (a trial's stops).
STOP_REASONS = frozenset({"stale_target", "stale_pose", "no_pose", "estop", "link_lost", "battery_low",
                          "stalled", "motors_disabled", "teleop_deadman", "shutdown"})


@dataclass
class _Homing:
    """One robot's way back to its start pose while homing: since when (monotonic s) it has been
    within d_t of its point, and the best it has done so far with when it last did better (the
    stall rules POINT_STALL and TURN_STALL): its distance (m) while within SHORT_RANGE of the
    point, its heading error (rad) while turning there. A robot gets a fresh one at `trial home`."""

    at_point_since: float | None = None
    nearest: float = math.inf
    nearer_at: float = -math.inf
    smallest_error: float = math.inf
    turned_at: float = -math.inf

    def at_point(self, within: bool, now: float) -> float:
        """s it has been within d_t of its point (0 when it is not)."""
        if not within:
            self.at_point_since = None
            return 0.0
        if self.at_point_since is None:
            self.at_point_since = now
        return now - self.at_point_since

    def point_stalled(self, d: float, now: float) -> bool:
        """True when it has come no POINT_PROGRESS m nearer than `d` (m) for POINT_STALL s."""
        if d < self.nearest - POINT_PROGRESS:
            self.nearest, self.nearer_at = d, now
            return False
        return now - self.nearer_at > POINT_STALL

    def turn_stalled(self, error: float, now: float) -> bool:
        """True when its heading error (rad) has not shrunk by TURN_PROGRESS for TURN_STALL s."""
        if error < self.smallest_error - TURN_PROGRESS:
            self.smallest_error, self.turned_at = error, now
            return False
        return now - self.turned_at > TURN_STALL


@dataclass
class _Stats:
    stops: dict[str, int] = field(default_factory=dict)
    contacts: int = 0
    min_battery: float | None = None
    last_reason: str = ""
    stalled: bool = False


class TrialManager:
    """The trial state of one planner; see the module docstring."""

    def __init__(self, lab: LabConfig, planner, *, lab_file: str = "", publish_event=None,
                 publish_summary=None) -> None:
        self.lab = lab
        self.planner = planner
        self.lab_file = lab_file
        self.publish_event = publish_event or (lambda _e: None)
        self.publish_summary = publish_summary or (lambda _s: None)
        self.lock = threading.Lock()
        self.state = "idle"
        self.trial: str | None = None
        self.used_names: set[str] = set()
        self.robots: list[str] = []           # robots in the current/last trial
        self.start_poses: dict[str, tuple[float, float, float]] = {}
        self.hold: dict[str, tuple[float, float]] = {}
        # headings (rad) of the hold targets: the start headings while homing; none while holding
        # after a stop (any heading will do there). Every robot the bridge drives (a unicycle: the
        # AmigoBot) turns in place to a pose target's heading, so home restores them all. A robot
        # is sent its heading only once its bridge has stopped at its point (`turning`): on the
        # way it drives to the point as to any point target
        self.hold_headings: dict[str, float] = {}
        self.turning: set[str] = set()
        self.homing: dict[str, _Homing] = {}  # robot -> its way back (timers of the stall rules)
        self.short: dict[str, float] = {}     # robot -> how far (m) short of its start point it was homed
        self.started_ns = 0
        self.who = ""
        self.marker_sent = False
        self.Ha_start: float | None = None
        self.Ha_end: float | None = None
        self.rounds_at_start = 0
        self.rounds_now = 0
        self.stats: dict[str, _Stats] = {}
        self.estop: EStop | None = None
        self.last_reason: dict[str, str] = {}   # newest bridge command reason per robot
        self.teleop_seen: dict[str, tuple[float, bool]] = {}  # robot -> (monotonic s, released)
        # drained subscriptions whose samples take() folds in (attach(): the commands and states)
        self.inputs: list = []
        self.counters = {"trials_started": 0, "trials_refused": 0, "trial_requests": 0, "home_headings_abandoned": 0,
                         "home_points_short": 0}
        if lab.trial.autostart:
            self._open(lab.trial.name, who="planner (trial.autostart)", robots=[r.id for r in lab.robots],
                       poses={})

    # -- inputs (Zenoh threads, or take()) -------------------------------------------
    def take(self) -> None:
        """Fold in the commands and states that have arrived (never under self.lock: their
        handlers take it)."""
        for sub in self.inputs:
            sub.drain()

    def on_estop(self, msg: EStop, _key: str = "") -> None:
        with self.lock:
            if self.estop is None or msg.stamp >= self.estop.stamp:
                self.estop = msg

    def on_cmd(self, cmd: WheelCommand, _key: str = "") -> None:
        with self.lock:
            prev = self.last_reason.get(cmd.robot)
            self.last_reason[cmd.robot] = cmd.reason
            if self.state == "running" and cmd.robot in self.stats and cmd.reason in STOP_REASONS and prev != cmd.reason:
                s = self.stats[cmd.robot].stops
                s[cmd.reason] = s.get(cmd.reason, 0) + 1

    def on_teleop(self, cmd: TeleopCommand, _key: str = "") -> None:
        """A robot under `covfleet teleop` is out of the trial: held (left out of the coverage)
        until it is released or TELEOP_HOLD s pass without a command, as its bridge does."""
        with self.lock:
            self.teleop_seen[cmd.robot] = (time.monotonic(), cmd.release)

    def taken(self, now_mono: float) -> set[str]:
        return {r for r, (t, released) in self.teleop_seen.items() if not released and now_mono - t < TELEOP_HOLD}

    def on_state(self, st: RobotState, _key: str = "") -> None:
        with self.lock:
            s = self.stats.get(st.robot)
            if s is None or self.state != "running":
                return
            stalled = st.left_stalled or st.right_stalled
            if stalled and not s.stalled:
                s.contacts += 1
            s.stalled = stalled
            if st.battery > 0:
                s.min_battery = st.battery if s.min_battery is None else min(s.min_battery, st.battery)

    # -- requests (the queryable) ----------------------------------------------------
    def handle(self, req: TrialRequest) -> TrialReply:
        self.take()  # what arrived before the request counts in the state it arrived in
        with self.lock:
            self.counters["trial_requests"] += 1
            try:
                if req.action == "start":
                    return self._start(req)
                if req.action == "stop":
                    return self._stop(req.who or "operator")
                if req.action == "home":
                    return self._home(req)
                return self._reply(True)
            except _Refused as exc:
                self.counters["trials_refused"] += 1
                log.warning("trial %s refused: %s", req.action, exc)
                return self._reply(False, str(exc))

    def _reply(self, ok: bool, reason: str = "") -> TrialReply:
        poses = self.start_poses if self.state != "homing" else {}
        return TrialReply(stamp=now_ns(), ok=ok, state=self.state, trial=self.trial, reason=reason[:256],
                          robots=list(self.robots), teleop=sorted(self.taken(time.monotonic())),
                          poses=[TruePose(robot=r, x=p[0], y=p[1], theta=p[2]) for r, p in sorted(poses.items())])

    def _fleet_ready(self, allow_missing: bool) -> tuple[list[str], dict[str, tuple[float, float, float]]]:
        """(robots that can take part, their current poses); _Refused with the reason otherwise."""
        engaged = self.estop is not None and self.estop.engaged
        by_bridge = sorted(r for r, why in self.last_reason.items() if why == "estop")
        if engaged or by_bridge:
            src = (f" by {self.estop.source}" if engaged and self.estop.source else "")
            why = (f" ({self.estop.reason})" if engaged and self.estop.reason else "")
            seen = f"; bridges of {', '.join(by_bridge)} report it" if by_bridge else ""
            raise _Refused(f"the e-stop is engaged{src}{why}{seen}: release it first (covfleet estop --release)")
        active, held = self.planner.active_and_held(now_ns())
        with self.planner.lock:
            alive = set(self.planner.bridges_alive)
        problems, ok = [], []
        for r in self.lab.robots:
            if r.id not in alive and self.planner.require_bridges:
                problems.append(f"{r.id}: no bridge is alive")
            elif r.id not in active:
                problems.append(f"{r.id}: pose is stale" if r.id in held else f"{r.id}: no pose yet")
            else:
                ok.append(r.id)
        if problems and not allow_missing:
            raise _Refused("; ".join(problems) + " (--allow-missing leaves those robots out)")
        if not ok:
            raise _Refused("no robot can take part: " + "; ".join(problems))
        return ok, {rid: (active[rid].x, active[rid].y, active[rid].theta) for rid in ok}

    def _start(self, req: TrialRequest) -> TrialReply:
        if self.state in ("running",):
            raise _Refused(f"trial {self.trial!r} is running: stop it first (covfleet trial stop)")
        name = req.name or time.strftime("trial-%Y%m%d-%H%M%S", time.gmtime())
        if name in self.used_names:
            raise _Refused(f"trial name {name!r} was used already in this recording session: choose another --name")
        robots, poses = self._fleet_ready(req.allow_missing)
        self._open(name, who=req.who, robots=robots, poses=poses)
        return self._reply(True)

    def _open(self, name: str, *, who: str, robots: list[str], poses: dict) -> None:
        self.state = "running"
        self.trial = name
        self.used_names.add(name)
        self.robots = robots
        self.who = who
        self.start_poses = dict(poses)
        self.started_ns = now_ns()
        self.Ha_start = self.Ha_end = None
        self.rounds_at_start = self.rounds_now
        self.stats = {r: _Stats() for r in robots}
        self.hold = {}
        self.hold_headings = {}
        self.marker_sent = False
        self.counters["trials_started"] += 1
        # the coverage protocol starts a fresh round now, from where the robots are
        self.planner.protocol.round_started = None
        if poses:
            self._send_start()
        log.info("trial %s started by %s with %s", name, who or "?", ", ".join(robots))

    def _send_start(self) -> None:
        self.marker_sent = True
        self.publish_event(TrialEvent(
            stamp=now_ns(), trial=self.trial, event="start", who=self.who[:256], lab_file=self.lab_file[-256:],
            lab=self.lab.name, robots=self.robots,
            poses=[TruePose(robot=r, x=p[0], y=p[1], theta=p[2]) for r, p in sorted(self.start_poses.items())]))

    def _stop(self, why: str) -> TrialReply:
        if self.state == "idle":
            raise _Refused("no trial is running")
        latest = self.planner.latest  # a copy, taken under the planner's lock
        self.hold = {r: (latest[r].x, latest[r].y) for r in self.robots if r in latest}
        self.hold_headings = {}
        was = self.state
        self.state = "holding"
        if was == "running":
            self._close(why)
        return self._reply(True)

    def _close(self, why: str) -> None:
        if not self.marker_sent:
            self._send_start()
        now = now_ns()
        self.publish_event(TrialEvent(stamp=now, trial=self.trial, event="stop", who=why[:256], lab=self.lab.name,
                                      robots=self.robots,
                                      poses=[TruePose(robot=r, x=x, y=y, theta=0.0) for r, (x, y) in sorted(self.hold.items())],
                                      reason=why[:256]))
        self.publish_summary(TrialSummary(
            stamp=now, trial=self.trial, started=self.started_ns, ended=now,
            duration=max(0.0, (now - self.started_ns) / 1e9), Ha_start=self.Ha_start, Ha_end=self.Ha_end,
            plan_rounds=max(0, self.rounds_now - self.rounds_at_start),
            robots=[RobotTrialStats(robot=r, stops=dict(s.stops), contacts=s.contacts, min_battery=s.min_battery)
                    for r, s in sorted(self.stats.items())],
            reason=why[:256]))
        log.info("trial %s closed (%s): H_a %s -> %s", self.trial, why, self.Ha_start, self.Ha_end)

    def _home(self, req: TrialRequest) -> TrialReply:
        if self.state == "running":
            raise _Refused(f"trial {self.trial!r} is running: stop it first (covfleet trial stop)")
        home = {r: p for r, p in self.start_poses.items()}
        if not home:  # no trial yet: the lab file's start poses
            home = {r: tuple(p) for r, p in self.lab.sim.initial_poses.items()}
        if not home:
            raise _Refused("no start poses: no trial ran yet and the lab file has no sim.initial_poses")
        robots, _poses = self._fleet_ready(req.allow_missing)
        region = self.planner.region
        targets = {}
        for r in robots:
            if r in home:
                unc = self.planner.robots[r].uncertainty
                pt = project_into(region, home[r][:2], unc)  # a target the bridges accept (Ω ⊖ r)
                targets[r] = (float(pt[0]), float(pt[1]))
        if not targets:
            raise _Refused("none of the robots that can move has a start pose")
        self.hold = targets
        self.hold_headings = {r: wrap_angle(float(home[r][2])) for r in targets if len(home[r]) > 2}
        self.turning, self.short = set(), {}
        self.homing = {r: _Homing() for r in targets}
        self.state = "homing"
        self.publish_event(TrialEvent(stamp=now_ns(), trial=self.trial or "lab-file", event="home",
                                      who=req.who[:256], lab=self.lab.name, robots=sorted(targets),
                                      poses=[TruePose(robot=r, x=x, y=y, theta=home[r][2])
                                             for r, (x, y) in sorted(targets.items())]))
        return self._reply(True)

    # -- the planner's period ------------------------------------------------------------
    def gate(self, targets: dict[str, Target], snapshot: CoverageSnapshot) -> dict[str, Target]:
        """The targets to publish this period (see the states in the module docstring)."""
        self.take()
        with self.lock:
            self.rounds_now = snapshot.plan_round
            self.planner.excluded = self.taken(time.monotonic())  # from the next step on
            if self.state == "running":
                self._track(snapshot)
                return targets
            if self.state == "idle":
                return {}
            if self.state == "homing":
                self._check_homed()
            now = now_ns()
            until = now + int(self.lab.bridge.target_timeout * 1e9)
            headings = {r: h for r, h in self.hold_headings.items() if r in self.turning}
            return {r: Target(stamp=now, seq=snapshot.seq, robot=r, x=x, y=y, valid_until=until,
                              heading=headings.get(r),
                              heading_tolerance=HEADING_ARRIVAL_TOLERANCE if r in headings else None)
                    for r, (x, y) in self.hold.items()}

    def _track(self, snapshot: CoverageSnapshot) -> None:
        tracked = {c.robot for c in snapshot.robots if not c.held}
        if not self.marker_sent:  # autostart: the start marker once every robot has a pose
            latest = self.planner.latest
            if all(r in latest for r in self.robots):
                self.start_poses = {r: (latest[r].x, latest[r].y, latest[r].theta) for r in self.robots}
                self._send_start()
        if set(self.robots) <= tracked:
            if self.Ha_start is None:
                self.Ha_start = round(snapshot.Ha, 3)
            self.Ha_end = round(snapshot.Ha, 3)

    def _check_homed(self) -> None:
        latest = self.planner.latest  # a copy, taken under the planner's lock
        tol, tol_heading = self.planner.settings.tolerance, self.planner.settings.heading_tolerance

        def home(r: str, x: float, y: float) -> bool:
            if r in self.short:  # homed where it stood (its hold target now): done, nothing to turn
                return True
            d = math.hypot(latest[r].x - x, latest[r].y - y) if r in latest else math.inf
            way = self.homing.setdefault(r, _Homing())
            there_for = way.at_point(d <= tol, now)
            if d <= tol and (self.last_reason.get(r) == "arrived" or there_for > POINT_STALL):
                # its bridge stopped at the point: from now on the pose target, to turn in place there
                # (sent while the robot is still on its way, the pose target law's last centimetres
                # under tracker noise alternate facing the point and driving: seen in the loopback lab).
                # Or it has been within d_t for POINT_STALL s while its bridge still says "drive" (the
                # guard lets it creep beside a neighbour, never to a stop): it turns there too
                self.turning.add(r)
            elif d > RESUME_FACTOR * tol and r in self.turning:
                # pushed off its point while turning: the collision guard found the turn in place
                # unsafe (its corners swing towards a neighbour closer than the bodies' margins, as
                # the bunched start poses of the loopback lab are): home it by its point only
                self._abandon_heading(r, f"pushed {d:.3f} m off its start point while turning")
            if d > tol:
                if d <= SHORT_RANGE and way.point_stalled(d, now):
                    self._home_short(r, d, (latest[r].x, latest[r].y))
                    return True
                return False
            h = self.hold_headings.get(r)
            if h is None:
                return True
            error = abs(wrap_angle(latest[r].theta - h))
            if r in self.turning and error > tol_heading and way.turn_stalled(error, now):
                # the guard filters its turn to nothing
                self._abandon_heading(r, f"no turn towards its start heading for {TURN_STALL:.0f} s "
                                         f"({error:.2f} rad off)")
                return True
            return error <= tol_heading
        now = time.monotonic()
        if all([home(r, x, y) for r, (x, y) in self.hold.items()]):  # a list: every robot's turn is updated
            self.state = "homed"
            self.publish_event(TrialEvent(stamp=now_ns(), trial=self.trial or "lab-file", event="homed",
                                          reason=short_reason(self.short),
                                          lab=self.lab.name, robots=sorted(self.hold),
                                          poses=[TruePose(robot=r, x=latest[r].x, y=latest[r].y, theta=latest[r].theta)
                                                 for r in sorted(self.hold)]))
            log.info("every robot is back within d_t = %.3f m and d_θ = %.3f rad of its start pose", tol, tol_heading)

    def _home_short(self, r: str, d: float, where: tuple[float, float]) -> None:
        """Home r `d` m short of its start point, at `where` (x, y m, floor frame), which becomes
        its hold target: its bridge then arrives and stops there. Left on the start point, the
        guard kept it creeping to and fro at the barrier as its neighbour's pose age (and so
        inflation) changed, and under load it had not stopped 10 s after homed
        (test_lab_session)."""
        self.short[r] = d
        self.turning.discard(r)
        self.hold_headings.pop(r, None)
        pt = project_into(self.planner.region, where, self.planner.robots[r].uncertainty)  # Ω ⊖ r, as at home
        self.hold[r] = (float(pt[0]), float(pt[1]))
        self.counters["home_points_short"] += 1
        log.warning("%s: %.3f m from its start point and no nearer for %.0f s (the collision guard holds it "
                    "beside a neighbour): homed where it stands", r, d, POINT_STALL)

    def _abandon_heading(self, r: str, why: str) -> None:
        self.turning.discard(r)
        self.hold_headings.pop(r, None)
        self.counters["home_headings_abandoned"] += 1
        log.warning("%s: %s (the collision guard holds its turn in place up); homing it by its point only", r, why)

    def close(self, why: str = "planner stopped") -> None:
        """The planner is stopping: close a running trial so its summary is recorded."""
        self.take()
        with self.lock:
            if self.state == "running":
                self._close(why)
                self.state = "holding"

    def status(self) -> dict[str, int]:
        with self.lock:
            return {**self.counters, "trial_state": STATES.index(self.state)}


def short_reason(short: dict[str, float]) -> str:
    """The homed event's reason for the robots homed short of their start points (robot -> m),
    within TrialEvent.reason's 256 characters however many there are ("" for none)."""
    if not short:
        return ""
    head = "short of the start point (the collision guard): "
    parts = [f"{r} {d:.3f} m" for r, d in sorted(short.items())]
    for k in range(len(parts), 0, -1):
        more = f" and {len(parts) - k} more" if k < len(parts) else ""
        text = head + ", ".join(parts[:k]) + more
        if len(text) <= 256:
            return text
    return f"{len(parts)} robots short of their start points (the collision guard)"


class _Refused(Exception):
    """A trial request the fleet's state does not allow; the message says why."""


def who_am_i() -> str:
    import getpass
    try:
        user = getpass.getuser()
    except Exception:
        user = "?"
    return f"{user}@{socket.gethostname()}"


def attach(bus, lab: LabConfig, planner, *, lab_file: str = "") -> TrialManager:
    """A TrialManager wired to the bus: its publishers, its inputs and the trial queryable."""
    from common.wire.keys import all_robots_key, estop_key, trial_control_key, trial_event_key, trial_summary_key
    from common.wire.messages import DecodeError, decode, encode, encoding_of

    events = bus.publisher(trial_event_key(lab.name), TrialEvent)
    summaries = bus.publisher(trial_summary_key(lab.name), TrialSummary)
    manager = TrialManager(lab, planner, lab_file=lab_file, publish_event=events.put, publish_summary=summaries.put)
    bus.subscribe(estop_key(lab.name), EStop, manager.on_estop)
    manager.inputs = [bus.subscribe(all_robots_key(lab.name, "cmd"), WheelCommand, manager.on_cmd,
                                    channel=INPUT_CHANNEL),
                      bus.subscribe(all_robots_key(lab.name, "state"), RobotState, manager.on_state,
                                    channel=INPUT_CHANNEL)]
    bus.subscribe(all_robots_key(lab.name, "teleop"), TeleopCommand, manager.on_teleop)
    key = trial_control_key(lab.name)

    def on_query(query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = decode(str(query.encoding) if query.encoding is not None else "", payload, TrialRequest)
        except DecodeError as exc:
            query.reply_err(f"bad trial request: {exc}")
            return
        reply = manager.handle(req)  # type: ignore[arg-type]
        query.reply(key, encode(reply), encoding=encoding_of(TrialReply))

    bus.declare_queryable(key, on_query)
    return manager
