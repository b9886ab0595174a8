"""covfleet messages -> Foxglove well-known messages: what the live view serves and the recorder
writes beside the raw channels, so Foxglove's 3D, Image, Plot and Table panels show a run.

Channels (VIEW_CHANNELS), frames: `floor` (the lab's floor frame, m) and `robot/<id>` (a robot's
tracked pose), `camera` (the overhead camera's optical frame):

    /floor                SceneUpdate   region outline; per robot its cell filled in its colour,
                                        sensing and guaranteed circles, target, fading trail,
                                        a held/stopped label; robot bodies follow /tf
    /tf                   FrameTransforms  floor -> robot/<id> for every tracked pose, and
                                        floor -> camera from the tracker's floor calibration
    /robots/<id>/pose     PoseInFrame   the tracked pose in `floor`
    /coverage             JSON (CoverageView)  H, H_r, H_a, plan round, and per robot its last
                                        command reason (for the Plot and Table panels)
    /camera/image         CompressedImage  the tracker's low-rate JPEG
    /camera/markers       ImageAnnotations detected markers (robots green, references orange)
    /camera/calibration   CameraCalibration

SceneBuilder is pure (no I/O, no clock): feed it decoded messages with their key and log time,
it returns (topic, message) pairs. The `info` it needs is the `covfleet.lab` document that
recordings carry (region vertices, robots' radii, scheme: services.view.labinfo).
"""
from __future__ import annotations

import collections
import functools
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from foxglove import messages as fg
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from common.coverage.patterns import pattern_from_spec
from common.files.specs import SensingPatternSpec
from common.wire.keys import KeyFormatError, parse_key
from common.wire.messages import (CameraFrame, CoverageSnapshot, EStop, Message, PolygonRings, RobotPose, Target,
                             WheelCommand)

FLOOR = "floor"
CAMERA = "camera"
FLOOR_TOPIC = "/floor"
TF_TOPIC = "/tf"
COVERAGE_TOPIC = "/coverage"
IMAGE_TOPIC = "/camera/image"
MARKERS_TOPIC = "/camera/markers"
CALIBRATION_TOPIC = "/camera/calibration"

# Command reasons under which a robot is standing still on purpose or by a fault (marked red).
STOP_REASONS = frozenset({"stale_target", "stale_pose", "no_target", "no_pose", "estop", "region",
                          "link_lost", "shutdown"})
ROBOT_RADIUS = 0.14        # m, drawn body (an AmigoBot is ~0.28 m across)
CIRCLE_POINTS = 72
TRAIL_SECONDS = 30.0       # s of trail kept per robot
TRAIL_STEP = 0.005         # m: a new trail point once the robot moved this far
FLOOR_MIN_INTERVAL = 0.2   # s between /floor updates driven by poses (snapshots always update)

# tab10: the same colours matplotlib gives the figures' agents (services.figures.agent_colours uses tab20)
PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


def robot_frame(robot: str) -> str:
    """The Foxglove frame id of a robot's tracked pose."""
    return f"robot/{robot}"


def pose_topic(robot: str) -> str:
    return f"/robots/{robot}/pose"


class RobotRow(BaseModel):
    """One robot's line in /coverage (the Table panel)."""

    model_config = ConfigDict(extra="forbid")

    id: str
    reason: str = ""                 # last WheelCommand reason ("" before the first command)
    held: bool = False               # left out of the planner's last step
    x: float | None = None           # last tracked position (m, floor frame)
    y: float | None = None
    target_distance: float | None = None  # m from the last pose to the last target


class CoverageView(BaseModel):
    """`/coverage`: the planner's metrics for the Plot panel and a row per robot for the Table panel."""

    model_config = ConfigDict(extra="forbid", title="covfleet.CoverageView")

    stamp: int = Field(description="ns since the UTC epoch of the planner step")
    seq: int = 0
    H: float = 0.0
    Hr: float = 0.0                  # percent
    Ha: float = 0.0                  # percent
    plan_round: int = 0
    converged: bool = False
    estop: bool = False
    robots: list[RobotRow] = Field(default_factory=list)


def timestamp(ns: int) -> fg.Timestamp:
    return fg.Timestamp(sec=int(ns // 1_000_000_000), nsec=int(ns % 1_000_000_000))


def colour(k: int, alpha: float = 1.0) -> fg.Color:
    r, g, b = PALETTE[k % len(PALETTE)]
    return fg.Color(r=r, g=g, b=b, a=alpha)


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> fg.Color:
    return fg.Color(r=r, g=g, b=b, a=a)


def _p3(x: float, y: float, z: float = 0.0) -> fg.Point3:
    return fg.Point3(x=float(x), y=float(y), z=float(z))


def _yaw(theta: float) -> fg.Quaternion:
    return fg.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> fg.Pose:
    return fg.Pose(position=fg.Vector3(x=float(x), y=float(y), z=float(z)), orientation=_yaw(theta))


def _loop(points, c: fg.Color, thickness: float = 0.008, z: float = 0.0) -> fg.LinePrimitive:
    z, point = float(z), fg.Point3  # what _p3 makes, without a call of it per point (most of a floor update)
    return fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineLoop, pose=_pose(0, 0), thickness=thickness,
                            scale_invariant=False, points=[point(x=float(x), y=float(y), z=z) for x, y in points],
                            color=c)


@functools.lru_cache(maxsize=8)
def _unit_circle(n: int) -> tuple[tuple[float, float], ...]:
    return tuple((math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n)) for k in range(n))


def circle(cx: float, cy: float, radius: float, n: int = CIRCLE_POINTS) -> list[tuple[float, float]]:
    """n points on the circle (m), counter-clockwise from +x."""
    return [(cx + radius * c, cy + radius * s) for c, s in _unit_circle(n)]


def _circle_loop(cx: float, cy: float, radius: float, c: fg.Color, thickness: float, z: float,
                 n: int = CIRCLE_POINTS) -> fg.LinePrimitive:
    """_loop(circle(cx, cy, radius, n), ...) with the points made straight from the unit
    circle: no list of tuples and no float() per coordinate (the same floats)."""
    cx, cy, radius, z, point = float(cx), float(cy), float(radius), float(z), fg.Point3
    return fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineLoop, pose=_pose(0, 0), thickness=thickness,
                            scale_invariant=False,
                            points=[point(x=cx + radius * u, y=cy + radius * v, z=z) for u, v in _unit_circle(n)],
                            color=c)


_chain = itertools.chain.from_iterable


def cells_triangle_coords(cells: list[list[PolygonRings]]) -> list[np.ndarray]:
    """Each cell's area as triangle vertices, an (n, 2) array (m; every 3 rows a triangle):
    constrained Delaunay of each piece, holes respected, in shapely's order of the triangles and
    the pieces' order. One shapely call per step for all the cells of a snapshot: shapely's
    per-call cost was as much as the triangulation itself."""
    rings, ring_piece, piece_cell = [], [], []
    for k, pieces in enumerate(cells):
        for piece in pieces:
            ring_piece.extend([len(piece_cell)] * (1 + len(piece.holes)))
            piece_cell.append(k)
            rings.append(piece.exterior)
            rings.extend(piece.holes)
    if not rings:
        return [np.empty((0, 2)) for _ in cells]
    counts = [len(ring) for ring in rings]
    # one array of all the rings' points (fromiter: no list of tuples), each ring closed as
    # Polygon(exterior, holes) closes it; a piece is its first ring, its holes the others
    points = np.fromiter(_chain(_chain(rings)), dtype=float, count=2 * sum(counts)).reshape(-1, 2)
    linear = shapely.linearrings(points, indices=np.repeat(np.arange(len(rings)), counts))
    polys = shapely.polygons(linear) if len(rings) == len(piece_cell) else shapely.polygons(linear, indices=ring_piece)
    invalid = ~shapely.is_valid(polys)
    if invalid.any():
        polys[invalid] = shapely.make_valid(polys[invalid])
    drawn = ~shapely.is_empty(polys) & (shapely.area(polys) > 0)
    # each triangle a closed 4-point ring: the first 3 are its vertices
    coords, piece = shapely.get_coordinates(shapely.constrained_delaunay_triangles(polys[drawn]), return_index=True)
    owner = np.asarray(piece_cell)[drawn][piece[::4]].repeat(3)
    coords = coords.reshape(-1, 4, 2)[:, :3].reshape(-1, 2)
    return [coords[owner == k] for k in range(len(cells))]


def triangles(pieces: list[PolygonRings]) -> list[tuple[float, float]]:
    """The cell's area as a flat list of triangle vertices (constrained Delaunay, holes respected)."""
    return list(map(tuple, cells_triangle_coords([pieces])[0].tolist()))


def pattern_outline(spec: dict | None, n: int = CIRCLE_POINTS) -> list[tuple[float, float]] | None:
    """Body-frame outline (m, counter-clockwise) of a lab robot's sensing pattern given as its
    JSON spec; None for no pattern or a disk (drawn as the sensing circle in the floor frame)."""
    if not spec or spec.get("kind") == "disk":
        return None
    pattern = pattern_from_spec(TypeAdapter(SensingPatternSpec).validate_python(spec))
    return [(float(x), float(y)) for x, y in pattern.boundary(n)]


def robot_index(info: dict) -> dict[str, int]:
    """Each robot's colour index: its place in the lab's robot list."""
    return {str(r["id"]): k for k, r in enumerate(info.get("robots", []))}


@dataclass
class _Robot:
    index: int
    sensing_radius: float = 0.0
    uncertainty: float = 0.0
    pose: RobotPose | None = None
    target: Target | None = None
    reason: str = ""
    trail: collections.deque = field(default_factory=collections.deque)  # (stamp ns, x, y)
    # the trail's points as drawn (foxglove.Point3, z 3 mm), made once when a point is added:
    # a trail holds up to 30 s of points and each scene draws them all
    trail_points: collections.deque = field(default_factory=collections.deque)
    pattern_outline: list[tuple[float, float]] | None = None  # body frame (m): a non-disk sensing pattern


class SceneBuilder:
    """Keeps the lab's state and turns each covfleet message into Foxglove messages.

    info: the `covfleet.lab` document (services.view.labinfo.lab_info): region, robots, scheme.
    feed(key, message, log_time_ns) -> [(topic, message)], where message is a foxglove.messages
    object or a CoverageView (JSON). Unknown keys and models give []."""

    def __init__(self, info: dict, *, trail_seconds: float = TRAIL_SECONDS) -> None:
        self.region = [tuple(map(float, v)) for v in info.get("region") or []]
        self.scheme = str(info.get("scheme", ""))
        self.trail_ns = int(trail_seconds * 1e9)
        self.robots: dict[str, _Robot] = {}
        for k, r in enumerate(info.get("robots", [])):
            self.robots[str(r["id"])] = _Robot(k, float(r.get("sensing_radius", 0.0)), float(r.get("uncertainty", 0.0)),
                                               pattern_outline=pattern_outline(r.get("pattern")))
        self.snapshot: CoverageSnapshot | None = None
        self.estop = False
        self._last_floor = -math.inf
        # the floor scene's parts that do not change from one scene to the next, made once
        # (foxglove objects: a scene built from them copies them in Rust, with no Python object
        # per point): the region's outline, each robot's body, trail colours, and the cells of
        # the newest snapshot (drawn again by the scenes poses and commands make)
        self._region_parts: dict[bool, tuple[list, list]] = {}
        self._bodies: dict[tuple[str, bool], dict[str, list]] = {}
        self._fades: dict[tuple[int, int], list[fg.Color]] = {}
        self._cells_of: CoverageSnapshot | None = None
        self._cell_coords: dict[str, np.ndarray] = {}
        self._cell_parts: dict[str, tuple[int, list, list]] = {}

    def _robot(self, rid: str) -> _Robot:
        r = self.robots.get(rid)
        if r is None:  # a robot the lab file does not list: drawn anyway, in the next colour
            r = self.robots[rid] = _Robot(len(self.robots))
        return r

    # -- input -------------------------------------------------------------------------------
    def feed(self, key: str, message: Message, log_time: int) -> list[tuple[str, Any]]:
        if isinstance(message, RobotPose):
            return self._on_pose(message, log_time)
        if isinstance(message, CoverageSnapshot):
            self.snapshot = message
            self._last_floor = log_time / 1e9
            return [(FLOOR_TOPIC, self.floor(message.stamp)), (COVERAGE_TOPIC, self.coverage(message.stamp))]
        if isinstance(message, Target):
            self._robot(message.robot).target = message
            return self._maybe_floor(log_time)
        if isinstance(message, WheelCommand):
            r = self._robot(message.robot)
            changed = r.reason != message.reason
            r.reason = message.reason
            return self._maybe_floor(log_time, force=changed)
        if isinstance(message, EStop):
            self.estop = message.engaged
            return [(FLOOR_TOPIC, self.floor(message.stamp)), (COVERAGE_TOPIC, self.coverage(message.stamp))]
        if isinstance(message, CameraFrame):
            return camera_messages(message)
        return []

    def _on_pose(self, pose: RobotPose, log_time: int) -> list[tuple[str, Any]]:
        r = self._robot(pose.robot)
        r.pose = pose
        if not pose.predicted:
            trail = r.trail
            if not trail or math.hypot(pose.x - trail[-1][1], pose.y - trail[-1][2]) >= TRAIL_STEP:
                trail.append((pose.stamp, pose.x, pose.y))
                r.trail_points.append(_p3(pose.x, pose.y, 0.003))
            while trail and pose.stamp - trail[0][0] > self.trail_ns:
                trail.popleft()
                r.trail_points.popleft()
        tf = fg.FrameTransform(timestamp=timestamp(pose.stamp), parent_frame_id=FLOOR,
                               child_frame_id=robot_frame(pose.robot),
                               translation=fg.Vector3(x=pose.x, y=pose.y, z=0.0), rotation=_yaw(pose.theta))
        out: list[tuple[str, Any]] = [
            (TF_TOPIC, fg.FrameTransforms(transforms=[tf])),
            (pose_topic(pose.robot), fg.PoseInFrame(timestamp=timestamp(pose.stamp), frame_id=FLOOR,
                                                     pose=_pose(pose.x, pose.y, 0.0, pose.theta))),
        ]
        return out + self._maybe_floor(log_time)

    def _maybe_floor(self, log_time: int, force: bool = False) -> list[tuple[str, Any]]:
        # without a planner there are no snapshots: keep the floor (trails, targets) moving anyway
        t = log_time / 1e9
        if force or t - self._last_floor >= FLOOR_MIN_INTERVAL and (
                self.snapshot is None or t - self._last_floor >= 1.0):
            self._last_floor = t
            return [(FLOOR_TOPIC, self.floor(log_time))]
        return []

    # -- output ------------------------------------------------------------------------------
    def coverage(self, stamp: int) -> CoverageView:
        snap = self.snapshot
        held = {c.robot for c in snap.robots if c.held} if snap else set()
        rows = []
        for rid, r in sorted(self.robots.items(), key=lambda kv: kv[1].index):
            p, t = r.pose, r.target
            rows.append(RobotRow(id=rid, reason=r.reason, held=rid in held,
                                 x=round(p.x, 4) if p else None, y=round(p.y, 4) if p else None,
                                 target_distance=round(math.hypot(t.x - p.x, t.y - p.y), 4) if p and t else None))
        if snap is None:
            return CoverageView(stamp=stamp, estop=self.estop, robots=rows)
        return CoverageView(stamp=stamp, seq=snap.seq, H=snap.H, Hr=snap.Hr, Ha=snap.Ha, plan_round=snap.plan_round,
                            converged=snap.converged, estop=self.estop, robots=rows)

    def floor(self, stamp: int) -> fg.SceneUpdate:
        """The whole floor scene at `stamp` (ns): one entity per robot plus the region's."""
        ts = timestamp(stamp)
        entities = []
        if self.region:
            lines, texts = self._region()
            entities.append(fg.SceneEntity(timestamp=ts, frame_id=FLOOR, id="region", lines=lines, texts=texts))
        cells = {c.robot: c for c in self.snapshot.robots} if self.snapshot else {}
        for rid, r in self.robots.items():
            entities.append(self._robot_entity(rid, r, cells.get(rid), ts))
            entities.append(self._body_entity(rid, r, ts))
        return fg.SceneUpdate(entities=entities)

    def _region(self) -> tuple[list, list]:
        """The region entity's lines and texts: its outline, and E-STOP while engaged (made once each)."""
        parts = self._region_parts.get(self.estop)
        if parts is None:
            texts = []
            if self.estop:
                cx = sum(x for x, _ in self.region) / len(self.region)
                cy = max(y for _, y in self.region)
                texts.append(fg.TextPrimitive(pose=_pose(cx, cy + 0.1, 0.05), billboard=True, font_size=18,
                                              scale_invariant=True, color=_rgba(0.9, 0, 0), text="E-STOP"))
            parts = self._region_parts[self.estop] = ([_loop(self.region, _rgba(0, 0, 0), 0.015)], texts)
        return parts

    def _cell(self, rid: str, r: _Robot, cell) -> tuple[list, list]:
        """([TriangleListPrimitive], [outline LinePrimitive]) of a robot's cell in the newest
        snapshot: the fill (constrained Delaunay, grey while held) and each piece's exterior.
        A new snapshot's cells are triangulated at once, each robot's primitives made once."""
        if self.snapshot is not self._cells_of:
            self._cells_of, self._cell_parts = self.snapshot, {}
            with_area = {c.robot: c for c in self.snapshot.robots if c.cell}
            self._cell_coords = dict(zip(with_area, cells_triangle_coords([c.cell for c in with_area.values()])))
        parts = self._cell_parts.get(rid)
        if parts is None or parts[0] != r.index:
            xy = self._cell_coords[rid]
            tris = []
            if len(xy):
                point = fg.Point3
                tris.append(fg.TriangleListPrimitive(
                    pose=_pose(0, 0, -0.002), points=[point(x=x, y=y, z=0.0) for x, y in xy.tolist()],
                    color=_rgba(0.6, 0.6, 0.6, 0.3) if cell.held else colour(r.index, 0.35)))
            parts = self._cell_parts[rid] = (r.index, tris, [_loop(piece.exterior, _rgba(0, 0, 0), 0.006)
                                                             for piece in cell.cell])
        return parts[1], parts[2]

    def _fade(self, index: int, n: int) -> list[fg.Color]:
        """A trail's colours for n points: the robot's colour, oldest faint (one list per length)."""
        key = (index % len(PALETTE), n)
        colours = self._fades.get(key)
        if colours is None:
            if len(self._fades) >= 4096:  # trails of every length seen: start again, still right
                self._fades.clear()
            base = PALETTE[key[0]]
            colours = self._fades[key] = [fg.Color(r=base[0], g=base[1], b=base[2], a=0.1 + 0.9 * k / (n - 1))
                                          for k in range(n)]
        return colours

    def _robot_entity(self, rid: str, r: _Robot, cell, ts: fg.Timestamp) -> fg.SceneEntity:
        c_line = colour(r.index)
        lines, tris, spheres, texts = [], [], [], []
        if cell is not None:
            cx, cy, g = cell.x, cell.y, cell.guaranteed_radius
            if cell.cell:
                tris, outlines = self._cell(rid, r, cell)
                lines.extend(outlines)
        elif r.pose is not None:
            cx, cy = r.pose.x, r.pose.y
            g = max(0.0, r.sensing_radius - (r.uncertainty if self.scheme == "awgv" else 0.0))
        else:
            return fg.SceneEntity(timestamp=ts, frame_id=FLOOR, id=f"robot/{rid}")
        if r.sensing_radius > 0:
            lines.append(_circle_loop(cx, cy, r.sensing_radius, c_line, 0.004, 0.001))
        if g > 0:
            lines.append(_circle_loop(cx, cy, g, c_line, 0.012, 0.002))
        if r.uncertainty > 0:
            lines.append(_circle_loop(cx, cy, r.uncertainty, _rgba(0, 0, 0), 0.003, 0.003, 24))
        if r.target is not None:
            t = r.target
            spheres.append(fg.SpherePrimitive(pose=_pose(t.x, t.y, 0.01), size=fg.Vector3(x=0.04, y=0.04, z=0.01),
                                              color=c_line))
            lines.append(fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=0.004,
                                          points=[_p3(cx, cy, 0.004), _p3(t.x, t.y, 0.004)], color=c_line))
        if len(r.trail) >= 2:
            lines.append(fg.LinePrimitive(type=fg.LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=0.008,
                                          points=list(r.trail_points), colors=self._fade(r.index, len(r.trail))))
        label = rid
        if cell is not None and cell.held:
            label += f" (held: {cell.held_because})" if cell.held_because else " (held)"
        if r.reason in STOP_REASONS:
            label += f" stopped: {r.reason}"
        texts.append(fg.TextPrimitive(pose=_pose(cx, cy + 0.2, 0.2), billboard=True, font_size=14,
                                      scale_invariant=True,
                                      color=_rgba(0.85, 0, 0) if label != rid else _rgba(0, 0, 0), text=label))
        return fg.SceneEntity(timestamp=ts, frame_id=FLOOR, id=f"robot/{rid}", lines=lines, triangles=tris,
                              spheres=spheres, texts=texts,
                              metadata=[fg.KeyValuePair(key="reason", value=r.reason),
                                        fg.KeyValuePair(key="x", value=f"{cx:.4f}"),
                                        fg.KeyValuePair(key="y", value=f"{cy:.4f}"),
                                        fg.KeyValuePair(key="held", value=str(bool(cell is not None and cell.held))),
                                        fg.KeyValuePair(key="held_because",
                                                        value=(cell.held_because or "") if cell is not None else "")])

    def _body_entity(self, rid: str, r: _Robot, ts: fg.Timestamp) -> fg.SceneEntity:
        """The robot's body and heading arrow in its own frame, so it moves with /tf at pose rate
        (its primitives made once per robot and state: stopped or not)."""
        if r.pose is None:
            return fg.SceneEntity(timestamp=ts, frame_id=robot_frame(rid), id=f"body/{rid}", frame_locked=True)
        stopped = r.reason in STOP_REASONS
        parts = self._bodies.get((rid, stopped))
        if parts is None:
            body = _rgba(0.85, 0.1, 0.1, 0.9) if stopped else colour(r.index, 0.9)
            # an anisotropic pattern turns with the robot: drawn in its frame, at its heading
            parts = self._bodies[(rid, stopped)] = dict(
                lines=[] if r.pattern_outline is None else [_loop(r.pattern_outline, colour(r.index), 0.006, 0.004)],
                cylinders=[fg.CylinderPrimitive(pose=_pose(0, 0, 0.05),
                                                size=fg.Vector3(x=2 * ROBOT_RADIUS, y=2 * ROBOT_RADIUS, z=0.1),
                                                bottom_scale=1.0, top_scale=1.0, color=body)],
                arrows=[fg.ArrowPrimitive(pose=_pose(0, 0, 0.11), shaft_length=ROBOT_RADIUS, shaft_diameter=0.02,
                                          head_length=0.06, head_diameter=0.05, color=_rgba(0, 0, 0))])
        return fg.SceneEntity(timestamp=ts, frame_id=robot_frame(rid), id=f"body/{rid}", frame_locked=True, **parts)


# -- camera ------------------------------------------------------------------------------------
ROBOT_MARKER_COLOUR = (0.1, 0.85, 0.1)
REFERENCE_MARKER_COLOUR = (1.0, 0.55, 0.0)
UNKNOWN_MARKER_COLOUR = (0.6, 0.6, 0.6)


def camera_messages(frame: CameraFrame) -> list[tuple[str, Any]]:
    """/camera/image, /camera/markers and (when the frame carries K) /camera/calibration."""
    ts = timestamp(frame.stamp)
    out: list[tuple[str, Any]] = [
        (IMAGE_TOPIC, fg.CompressedImage(timestamp=ts, frame_id=CAMERA, data=frame.jpeg, format="jpeg"))]
    points, texts = [], []
    for m in frame.markers:
        rgb = {"robot": ROBOT_MARKER_COLOUR, "reference": REFERENCE_MARKER_COLOUR}.get(m.role, UNKNOWN_MARKER_COLOUR)
        c = _rgba(*rgb)
        # ImageAnnotations put the origin at the top-left *corner* of the top-left pixel; OpenCV at its centre
        pts = [fg.Point2(x=x + 0.5, y=y + 0.5) for x, y in m.corners]
        points.append(fg.PointsAnnotation(timestamp=ts, type=fg.PointsAnnotationType.LineLoop, points=pts,
                                          outline_color=c, thickness=2.0))
        points.append(fg.PointsAnnotation(timestamp=ts, type=fg.PointsAnnotationType.Points, points=pts[:1],
                                          outline_color=_rgba(1, 0, 0), thickness=5.0))
        cx = sum(x for x, _ in m.corners) / 4 + 0.5
        cy = sum(y for _, y in m.corners) / 4 + 0.5
        label = f"{m.robot} ({m.id})" if m.robot else str(m.id)
        texts.append(fg.TextAnnotation(timestamp=ts, position=fg.Point2(x=cx, y=cy), text=label, font_size=14,
                                       text_color=_rgba(1, 1, 1), background_color=_rgba(*rgb, 0.8)))
    out.append((MARKERS_TOPIC, fg.ImageAnnotations(points=points, texts=texts)))
    if frame.camera_pose is not None:  # floor -> camera: the 3D panel shows the camera, the Image panel the floor
        x, y, z, qx, qy, qz, qw = frame.camera_pose
        out.append((TF_TOPIC, fg.FrameTransforms(transforms=[fg.FrameTransform(
            timestamp=ts, parent_frame_id=FLOOR, child_frame_id=CAMERA, translation=fg.Vector3(x=x, y=y, z=z),
            rotation=fg.Quaternion(x=qx, y=qy, z=qz, w=qw))])))
    if frame.K is not None:
        K = [float(v) for v in frame.K]
        D = [float(v) for v in frame.D]
        model = "rational_polynomial" if len(D) > 5 else "plumb_bob"
        D = (D + [0.0] * 8)[:8] if model == "rational_polynomial" else (D + [0.0] * 5)[:5]
        P = [K[0], K[1], K[2], 0.0, K[3], K[4], K[5], 0.0, K[6], K[7], K[8], 0.0]
        out.append((CALIBRATION_TOPIC, fg.CameraCalibration(
            timestamp=ts, frame_id=CAMERA, width=frame.width, height=frame.height, distortion_model=model,
            D=D, K=K, R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P)))
    return out


def view_key(key: str) -> bool:
    """True for a covfleet key the view turns into well-known messages (robot, planner, fleet, camera)."""
    try:
        return parse_key(key).kind in ("pose", "target", "cmd", "cells", "estop", "frame")
    except KeyFormatError:
        return False


def is_view_topic(topic: str) -> bool:
    """The derived channels start with '/'; covfleet's own keys never do (Zenoh forbids it)."""
    return topic.startswith("/")
