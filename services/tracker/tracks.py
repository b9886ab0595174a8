"""Per-robot tracks: accept or reject each marker measurement, coast briefly when a marker is
lost, then report the robot absent.

Pure logic, no I/O: times are the frames' capture times (s, any monotonic clock), positions
in the floor frame (m), headings in rad wrapped to (-π, π].

Rules
- A measurement outside the region by more than the robot's uncertainty r (plus a small
  margin) is rejected (`rejected_outside`).
- A measurement farther from the track's prediction than max_speed · dt + jump_margin is
  physically impossible and rejected (`rejected_jump`). A robot that really was carried
  elsewhere is re-acquired once its track has expired (coast_time without an accepted
  measurement), so a rejection never locks a robot out for good.
- A robot without an accepted measurement is predicted at constant velocity for coast_time
  seconds (predicted=True, quality falling linearly to 0), then omitted (absent).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable, Iterable, NamedTuple, Sequence

from common.files.lab import RobotSection
from common.coverage.region import Region
from common.angles import wrap_angle


def _outside_more_than(lines, x: float, y: float, margin: float) -> bool:
    """Whether the point is more than margin (m) beyond its farthest edge line (the lines'
    max(n·q − c) > margin, answered at the first line beyond it). For a convex polygon that
    distance never exceeds the true one, so gating with it never over-rejects. A loop, not a
    generator: the gate runs for every robot marker of every frame."""
    for nx, ny, c in lines:
        if nx * x + ny * y - c > margin:
            return True
    return False


class TrackedPose(NamedTuple):
    """A robot's pose in the floor frame at a frame's capture time.

    x, y (m), theta (rad, (-π, π]); capture_time (s) and seq of the frame it comes from;
    uncertainty: the robot's bound r from the lab (m); quality in [0, 1]; predicted: True
    when no accepted measurement of the robot was in this frame (coasting).
    (A NamedTuple: immutable and several times cheaper to build than a frozen dataclass.)"""

    robot_id: str
    marker: int
    x: float
    y: float
    theta: float
    capture_time: float
    seq: int
    uncertainty: float
    quality: float
    predicted: bool


class Measurement(NamedTuple):
    """One detected robot pose before gating: floor frame (m, rad), quality in [0, 1]."""

    robot_id: str
    x: float
    y: float
    theta: float
    quality: float = 1.0


@dataclass
class _Track:
    x: float
    y: float
    theta: float
    t: float                # capture time of the last accepted measurement (s)
    vx: float = 0.0         # m/s
    vy: float = 0.0
    omega: float = 0.0      # rad/s
    quality: float = 1.0

    def predict(self, t: float) -> tuple[float, float, float]:
        dt = t - self.t
        return self.x + self.vx * dt, self.y + self.vy * dt, wrap_angle(self.theta + self.omega * dt)


@dataclass
class TrackCounters:
    measurements: int = 0
    accepted: int = 0
    rejected_jump: int = 0
    rejected_outside: int = 0
    predicted: int = 0
    lost: int = 0           # tracks that went from present to absent
    reacquired: int = 0


class RobotTracks:
    """Tracks of the lab's robots.

    coast_time (s): how long a lost robot is predicted; max_speed (m/s): fastest plausible
    motion; jump_margin (m): measurement noise allowance added to max_speed · dt;
    region: poses outside it (by more than the robot's r + outside_margin) are rejected;
    velocity_smoothing in (0, 1]: weight of the newest finite-difference velocity."""

    def __init__(self, robots: Sequence[RobotSection], *, coast_time: float = 0.3, max_speed: float = 1.5,
                 region: Region | None = None, jump_margin: float = 0.05, outside_margin: float = 0.02,
                 velocity_smoothing: float = 0.5, max_omega: float = 2 * math.pi) -> None:
        self.robots = {r.id: r for r in robots}
        self.coast_time, self.max_speed = float(coast_time), float(max_speed)
        self.region, self.jump_margin, self.outside_margin = region, jump_margin, outside_margin
        self.alpha, self.max_omega = velocity_smoothing, max_omega
        # the region's edges as plain floats: gating runs for every robot in every frame
        self._edges = () if region is None else region.edge_lines
        self._tracks: dict[str, _Track] = {}
        self.last_rejected: dict[str, str] = {}   # robot id → why, for the last update
        self._seen: set[str] = set()
        self.counters = TrackCounters()

    def _expired(self, track: _Track, t: float) -> bool:
        return t - track.t > self.coast_time

    def gate(self, m: Measurement, t: float) -> str | None:
        """Why the measurement is rejected ("outside", "jump"), or None if it is acceptable."""
        robot = self.robots[m.robot_id]
        if self._edges and _outside_more_than(self._edges, m.x, m.y, robot.uncertainty + self.outside_margin):
            return "outside"
        track = self._tracks.get(m.robot_id)
        if track is not None:
            dt = t - track.t
            if not dt > self.coast_time:  # not expired: _Track.predict's position, inline (no heading)
                px, py = track.x + track.vx * dt, track.y + track.vy * dt
                if math.hypot(m.x - px, m.y - py) > self.max_speed * max(dt, 0.0) + self.jump_margin:
                    return "jump"
        return None

    def update(self, t: float, seq: int, measurements: Iterable[Measurement],
               emit: Callable[[TrackedPose], None] | None = None) -> list[TrackedPose]:
        """Fold one frame's measurements (capture time t, s) in; the robots' poses at t,
        measured or predicted, absent robots omitted, in lab order.

        emit(pose), when given, is called with each pose the moment it is known, in the same
        order: the tracker publishes it then, and the tracks' own bookkeeping (velocities,
        expiry, counters) waits until every pose of the frame is out."""
        by_robot: dict[str, list[Measurement]] = {}
        for m in measurements:
            if m.robot_id in self.robots:  # another lab's robot: not ours to track
                by_robot.setdefault(m.robot_id, []).append(m)
        return self.update_each(t, seq, by_robot.get, emit)

    def update_each(self, t: float, seq: int, measurements_of: Callable[[str], Sequence[Measurement] | None],
                    emit: Callable[[TrackedPose], None] | None = None) -> list[TrackedPose]:
        """update, with each robot's measurements asked for just before its pose is made:
        measurements_of(robot id) gives that robot's measurements of this frame (None or empty:
        none), called once per robot in lab order, each after the previous robot's pose went to
        emit. FloorTracker maps a robot's marker only then, so the frame's first pose is on the
        bus before the next robot's marker is looked at (a robot's pose depends on its own
        measurements and track alone)."""
        measured: dict[str, Measurement] = {}
        self.last_rejected: dict[str, str] = {}
        counters = self.counters
        out: list[TrackedPose] = []
        expired: list[str] = []
        for rid, robot in self.robots.items():
            best = None
            for m in measurements_of(rid) or ():
                counters.measurements += 1
                why = self.gate(m, t)
                if why is None:
                    if best is None or m.quality > best.quality:
                        best = m
                    continue
                self.last_rejected[rid] = why
                if why == "outside":
                    counters.rejected_outside += 1
                else:
                    counters.rejected_jump += 1
            if best is not None:
                measured[rid] = best
                pose = TrackedPose(rid, robot.marker, best.x, best.y, wrap_angle(best.theta), t, seq,
                                   robot.uncertainty, best.quality, False)
            else:
                track = self._tracks.get(rid)
                if track is None:
                    continue
                if self._expired(track, t):
                    expired.append(rid)
                    continue
                x, y, th = track.predict(t)
                fade = max(0.0, 1.0 - (t - track.t) / self.coast_time) if self.coast_time > 0 else 0.0
                pose = TrackedPose(rid, robot.marker, x, y, th, t, seq, robot.uncertainty,
                                   track.quality * fade, True)
            out.append(pose)
            if emit is not None:
                emit(pose)
        # bookkeeping, after the poses are out: nothing above depends on it within this frame
        for rid in expired:
            del self._tracks[rid]
            counters.lost += 1
        counters.predicted += len(out) - len(measured)
        counters.accepted += len(measured)
        for rid, m in measured.items():
            self._accept(rid, m, t, self._tracks.get(rid))
        return out

    def _accept(self, rid: str, m: Measurement, t: float, track: _Track | None) -> None:
        if track is None or self._expired(track, t):
            if track is not None:      # expired while unseen: it was lost before this frame
                self.counters.lost += 1
            if rid in self._seen:
                self.counters.reacquired += 1
            self._seen.add(rid)
            self._tracks[rid] = _Track(m.x, m.y, m.theta, t, quality=m.quality)
            return
        dt = t - track.t
        if dt > 1e-6:
            a = self.alpha
            vx, vy = (m.x - track.x) / dt, (m.y - track.y) / dt
            w = wrap_angle(m.theta - track.theta) / dt
            track.vx, track.vy = (1 - a) * track.vx + a * vx, (1 - a) * track.vy + a * vy
            track.omega = (1 - a) * track.omega + a * w
            speed = math.hypot(track.vx, track.vy)
            if speed > self.max_speed:  # noise must not make a prediction run off
                track.vx, track.vy = track.vx * self.max_speed / speed, track.vy * self.max_speed / speed
            track.omega = max(-self.max_omega, min(self.max_omega, track.omega))
        track.x, track.y, track.theta, track.t, track.quality = m.x, m.y, m.theta, t, m.quality

    def forget(self) -> None:
        """Drop every track (e.g. after the camera moved)."""
        self._tracks.clear()

    def counters_dict(self) -> dict[str, int]:
        return asdict(self.counters)
