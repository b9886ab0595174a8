"""The simulator's contact model: robot bodies on the floor, checked at every integration step.

Each emulated robot asks `blocked()` before it takes a physics sub-step (common/bodies.py gives
the footprints and distances). A step that would bring its body into another robot's body, or
further across the wall, is not taken: the robot stops there and stalls, as a real AmigoBot
pushing an obstacle does (its motor current rises and the firmware sets the stall flags the
emulator reports in its SIPs). Touching is a contact as well as pushing.

Every contact is kept as an event: which bodies, where, the deepest penetration the refused
steps would have made, and how long it lasted; drain() hands the simulator what to publish
(start, every CONTACT_REPORT_PERIOD s while it lasts, end). Poses in the floor frame (m, rad).
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from common.bodies import Body, body_gap, wall_depth
from common.wire.messages import Contact, now_ns
from common.coverage.region import Region

CONTACT_GAP = 1e-4          # m: bodies closer than this touch
CONTACT_HOLD = 0.25         # s without a refused step or a touch before a contact counts as over
CONTACT_REPORT_PERIOD = 0.5  # s between reports of a contact that lasts
WALL = "wall"


@dataclass
class _Event:
    a: str
    b: str
    started: float           # monotonic s
    started_ns: int
    last: float
    x: float
    y: float
    depth: float = 0.0
    reported: float = -math.inf
    number: int = 0


@dataclass
class ContactModel:
    """Bodies by emulator label, the robot ids they stand for, and the wall (Ω)."""

    bodies: Mapping[str, Body]
    ids: Mapping[str, str]
    region: Region | None = None
    poses: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    count: int = 0                    # contacts so far
    refused_steps: int = 0

    def __post_init__(self) -> None:
        # Ω's edge lines as floats (outward unit normal, offset), for the wall's quick reject
        self._edges: tuple[tuple[float, float, float], ...] = () if self.region is None else tuple(
            (float(n[0]), float(n[1]), float(c)) for n, c in zip(*self.region.halfplanes))
        self._lock = threading.Lock()
        self._open: dict[tuple[str, str], _Event] = {}
        self._ended: list[_Event] = []

    def set_pose(self, label: str, pose: Sequence[float]) -> None:
        with self._lock:
            self.poses[label] = (float(pose[0]), float(pose[1]), float(pose[2]))

    def blocked(self, label: str, old: Sequence[float], new: Sequence[float], t: float) -> bool:
        """True when the step old -> new of robot `label` at monotonic time t must not be taken."""
        body = self.bodies[label]
        refuse = False
        with self._lock:
            others = [(k, p) for k, p in self.poses.items() if k != label]
        for other, pose in others:
            ob = self.bodies[other]
            if math.dist(new[:2], pose[:2]) > body.reach + ob.reach + CONTACT_GAP:
                continue
            gap_new = body_gap(body, new, ob, pose)
            if gap_new > CONTACT_GAP:
                continue
            gap_old = body_gap(body, old, ob, pose)
            closer = gap_new < gap_old - 1e-12
            self._note(self.ids[label], self.ids[other], body, new, ob, pose, max(0.0, -gap_new), t)
            refuse |= closer
        if self.region is not None and not self._clear_of_wall(body, new):
            d_new = wall_depth(body, new, self.region)
            if d_new > -CONTACT_GAP:
                d_old = wall_depth(body, old, self.region)
                self._note_wall(self.ids[label], body, new, max(0.0, d_new), t)
                refuse |= d_new > d_old + 1e-12
        if refuse:
            with self._lock:
                self.refused_steps += 1
        return refuse

    def _clear_of_wall(self, body: Body, pose: Sequence[float]) -> bool:
        """True when no part of the body at `pose` comes within CONTACT_GAP of the wall, from
        its robot point alone: every corner is within body.reach of it, so a point more than
        reach + CONTACT_GAP inside every edge line (unit normals) puts the body's wall_depth
        below -CONTACT_GAP, where blocked() neither notes nor refuses anything. Most steps are
        far from the wall, and this skips wall_depth's footprint arrays (numpy, ~10 µs a step,
        ~5 steps a camera frame per robot in the loopback lab)."""
        x, y = float(pose[0]), float(pose[1])
        margin = -(body.reach + CONTACT_GAP + 1e-9)  # 1e-9 m: float rounding of the two sums
        return all(nx * x + ny * y - c < margin for nx, ny, c in self._edges)

    def _note(self, a: str, b: str, body: Body, pose: Sequence[float], ob: Body, opose: Sequence[float],
              depth: float, t: float) -> None:
        key = (a, b) if a < b else (b, a)
        pa, pb = body.polygon(pose), ob.polygon(opose)
        inter = pa.intersection(pb)
        where = inter.centroid if not inter.is_empty else None
        if where is None or where.is_empty:
            import shapely
            line = shapely.shortest_line(pa, pb)
            where = line.centroid
        self._touch(key, where.x, where.y, depth, t)

    def _note_wall(self, a: str, body: Body, pose: Sequence[float], depth: float, t: float) -> None:
        corners = body.corners(pose)
        normals, offsets = self.region.halfplanes
        k = int((corners @ normals.T - offsets).max(axis=1).argmax())  # the corner deepest across
        self._touch((a, WALL), float(corners[k, 0]), float(corners[k, 1]), depth, t)

    def _touch(self, key: tuple[str, str], x: float, y: float, depth: float, t: float) -> None:
        with self._lock:
            ev = self._open.get(key)
            if ev is None:
                self.count += 1
                ev = self._open[key] = _Event(key[0], key[1], t, now_ns(), t, x, y, depth, number=self.count)
            ev.last = t
            ev.x, ev.y = x, y
            ev.depth = max(ev.depth, depth)

    def drain(self, t: float) -> list[Contact]:
        """Contact messages due at monotonic time t: new ones, lasting ones every
        CONTACT_REPORT_PERIOD s, and the ones that ended (ended=True)."""
        out = []
        stamp = now_ns()
        with self._lock:
            for key, ev in list(self._open.items()):
                over = t - ev.last > CONTACT_HOLD
                if over or t - ev.reported >= CONTACT_REPORT_PERIOD:
                    ev.reported = t
                    end = ev.last if over else t
                    out.append(Contact(stamp=stamp, a=ev.a, b=ev.b, x=ev.x, y=ev.y, depth=ev.depth,
                                       duration=max(0.0, end - ev.started), started=ev.started_ns, ended=over,
                                       count=self.count))
                if over:
                    del self._open[key]
        return out

    @property
    def open_contacts(self) -> int:
        with self._lock:
            return len(self._open)
