"""Robot bodies: footprints, where they are on the floor, how far apart two of them are, and
which start poses and targets keep them apart. Pure: no I/O.

Frames and units: a footprint is a convex polygon in the robot's BODY frame (metres, x forward,
y left, origin at the robot point the tracker reports, i.e. the AmigoBot's wheel axle centre,
the ARIA "idealized center of rotation"); a pose is (x m, y m, θ rad) in the floor frame.

The AmigoBot's footprint comes from ARIA's robot parameter files params/amigo.p and
params/amigo-sh.p (identical for both subclasses): RobotWidth 279 mm, RobotLength 330 mm,
RobotLengthFront 160 mm, RobotLengthRear 170 mm (from the centre of rotation), RobotRadius
180 mm. The real shell is rounded; its bounding rectangle about the axle is used, which is
conservative (every point of the robot lies inside it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Iterable, Mapping, Sequence

import numpy as np
import shapely
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.coverage.region import Region

# ARIA params/amigo.p: RobotLengthFront 160, RobotLengthRear 170, RobotWidth 279 (mm)
AMIGO_LENGTH_FRONT = 0.160
AMIGO_LENGTH_REAR = 0.170
AMIGO_WIDTH = 0.279
AMIGO_FOOTPRINT: tuple[tuple[float, float], ...] = (
    (-AMIGO_LENGTH_REAR, -AMIGO_WIDTH / 2), (AMIGO_LENGTH_FRONT, -AMIGO_WIDTH / 2),
    (AMIGO_LENGTH_FRONT, AMIGO_WIDTH / 2), (-AMIGO_LENGTH_REAR, AMIGO_WIDTH / 2),
)
RADIUS_SIDES = 16          # a radius body is the regular 16-gon circumscribing that circle
# m: targets keep this much floor between bodies (beyond the uncertainty bounds): more than the
# guard's margin plus a neighbour's travel over a pose age, so the guard never holds a robot short of one
BODY_CLEARANCE = 0.06


class BodySpec(BaseModel):
    """A robot's body in the lab file: `footprint` (convex polygon, body frame, m) or `radius`
    (m, a disc about the robot point); neither: the AmigoBot footprint."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    footprint: list[tuple[float, float]] | None = Field(default=None, min_length=3, max_length=64)
    radius: float | None = Field(default=None, gt=0, le=5.0)

    @model_validator(mode="after")
    def _one_shape(self) -> "BodySpec":
        if self.footprint is not None and self.radius is not None:
            raise ValueError("give footprint or radius, not both")
        if self.footprint is not None:
            poly = shapely.Polygon(self.footprint)
            if not poly.is_valid or poly.area <= 1e-6:
                raise ValueError(f"footprint {self.footprint} is not a simple polygon with an area")
            if abs(poly.convex_hull.area - poly.area) > 1e-9 * max(1.0, poly.area):
                raise ValueError(f"footprint {self.footprint} is not convex")
            if not poly.buffer(1e-9).covers(shapely.Point(0.0, 0.0)):
                raise ValueError(f"footprint {self.footprint} does not contain the robot point (0, 0)")
            if max(math.hypot(x, y) for x, y in self.footprint) > 5.0:
                raise ValueError(f"footprint {self.footprint} reaches more than 5 m from the robot point")
        return self

    def body(self) -> "Body":
        if self.radius is not None:
            return Body.disc(self.radius)
        return Body(tuple(self.footprint) if self.footprint is not None else AMIGO_FOOTPRINT)


@dataclass(frozen=True)
class Body:
    """A convex footprint, counter-clockwise vertices in the body frame (m)."""

    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
        if area2 < 0:  # keep counter-clockwise: the edge normals below point outwards
            object.__setattr__(self, "vertices", tuple(map(tuple, v[::-1].tolist())))

    @classmethod
    def disc(cls, radius: float) -> "Body":
        """The regular RADIUS_SIDES-gon circumscribing a disc of `radius` (m) about the robot point."""
        k = np.arange(RADIUS_SIDES)
        r = radius / math.cos(math.pi / RADIUS_SIDES)
        a = 2 * math.pi * (k + 0.5) / RADIUS_SIDES
        return cls(tuple((float(r * math.cos(t)), float(r * math.sin(t))) for t in a))

    @cached_property
    def array(self) -> np.ndarray:
        a = np.asarray(self.vertices, dtype=float)
        a.setflags(write=False)
        return a

    @cached_property
    def reach(self) -> float:
        """Largest distance (m) from the robot point to the body: the radius it sweeps turning in place."""
        return float(np.hypot(*self.array.T).max())

    @cached_property
    def outline(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The footprint as complex numbers x + iy (body frame, m), the collision guard's table,
        made once per body: its vertices V (k,), their conjugates, its edges V[i+1] − V[i] (k,),
        and the edges' squared lengths (k,, at least 1e-18 m², so a zero-length edge divides)."""
        a = self.array
        v = a[:, 0] + 1j * a[:, 1]
        e = np.roll(v, -1) - v
        e2 = np.maximum(e.real * e.real + e.imag * e.imag, 1e-18)
        for t in (v, e, e2):
            t.setflags(write=False)
        vc = v.conj()
        vc.setflags(write=False)
        return v, vc, e, e2

    @cached_property
    def box(self) -> tuple[float, float, float, float] | None:
        """(x_min, x_max, y_min, y_max) (body frame, m) when the footprint is a rectangle along
        the body axes (the AmigoBot's), where the nearest point of it is a clamp; else None."""
        xs = sorted({float(x) for x, _ in self.vertices})
        ys = sorted({float(y) for _, y in self.vertices})
        if len(self.vertices) == 4 and len(xs) == 2 and len(ys) == 2:
            return xs[0], xs[1], ys[0], ys[1]
        return None

    def corners(self, pose: Sequence[float]) -> np.ndarray:
        """The footprint's vertices (k, 2) in the floor frame for a pose (x m, y m, θ rad)."""
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        c, s = math.cos(th), math.sin(th)
        v = self.array
        return np.column_stack([x + c * v[:, 0] - s * v[:, 1], y + s * v[:, 0] + c * v[:, 1]])

    def polygon(self, pose: Sequence[float]) -> shapely.Polygon:
        """The body on the floor at `pose` as a shapely polygon (floor frame, m)."""
        return shapely.Polygon(self.corners(pose))


def corners_many(bodies: Sequence[Body], poses: np.ndarray) -> list[np.ndarray] | np.ndarray:
    """Floor-frame footprints of many bodies at poses (n, 3): one (n, k, 2) array when they share
    one footprint (the usual fleet), else a list of (k_i, 2) arrays."""
    poses = np.asarray(poses, dtype=float)
    if all(b.vertices == bodies[0].vertices for b in bodies[1:]):
        v = bodies[0].array                                   # (k, 2)
        c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        return np.stack([poses[:, :1] + c * v[:, 0] - s * v[:, 1], poses[:, 1:2] + s * v[:, 0] + c * v[:, 1]], axis=-1)
    return [b.corners(p) for b, p in zip(bodies, poses)]


def body_gap(a: Body, pose_a: Sequence[float], b: Body, pose_b: Sequence[float]) -> float:
    """Signed distance between two bodies (m): the floor between them when apart, minus the
    penetration depth (the shortest translation that separates them) when they overlap."""
    pa, pb = a.corners(pose_a), b.corners(pose_b)
    d = float(shapely.distance(shapely.Polygon(pa), shapely.Polygon(pb)))
    if d > 0:
        return d
    return -penetration_depth(pa, pb)


def penetration_depth(pa: np.ndarray, pb: np.ndarray) -> float:
    """Minimum translation distance (m) separating two convex polygons (k, 2) given CCW or CW
    (separating axis theorem over both polygons' edge normals); 0 when they only touch or are apart."""
    best = math.inf
    for poly in (pa, pb):
        e = np.roll(poly, -1, axis=0) - poly
        n = np.column_stack([e[:, 1], -e[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        ia, ib = pa @ n.T, pb @ n.T  # (ka, m), (kb, m) projections on each axis
        overlap = np.minimum(ia.max(0), ib.max(0)) - np.maximum(ia.min(0), ib.min(0))
        best = min(best, float(overlap.min()))
    return max(0.0, best)


def wall_depth(body: Body, pose: Sequence[float], region: Region) -> float:
    """How far (m) the body reaches across ∂Ω: max over its corners of their distance outside
    Ω (Ω is convex, so the corners are the body's extreme points); ≤ 0 when inside, where it is
    minus the clearance of the corner nearest to the wall."""
    normals, offsets = region.halfplanes
    outside = body.corners(pose) @ normals.T - offsets  # (k, m): > 0 beyond that edge's line
    return float(outside.max())


def pose_problems(poses: Mapping[str, Sequence[float]], bodies: Mapping[str, Body], region: Region,
                  *, clearance: float = 0.0) -> list[str]:
    """Why these poses cannot be start poses: bodies in contact (closer than `clearance` m) or
    across the wall. Empty when they are fine."""
    out = []
    ids = list(poses)
    for rid in ids:
        d = wall_depth(bodies[rid], poses[rid], region)
        if d > -clearance:
            out.append(f"{rid} at ({poses[rid][0]:.3f}, {poses[rid][1]:.3f}) puts its body {max(d, 0):.3f} m across the wall"
                       if d > 0 else f"{rid} at ({poses[rid][0]:.3f}, {poses[rid][1]:.3f}) has its body touching the wall")
    for k, a in enumerate(ids):
        for b in ids[k + 1:]:
            if math.dist(poses[a][:2], poses[b][:2]) > bodies[a].reach + bodies[b].reach + clearance:
                continue
            gap = body_gap(bodies[a], poses[a], bodies[b], poses[b])
            if gap <= clearance:
                out.append(f"{a} and {b} start with their bodies in contact (gap {gap:.3f} m)")
    return out


def spread_start_poses(region: Region, bodies: Sequence[Body], *, first: Sequence[Sequence[float]] = (),
                       clearance: float = 0.05, grid: float = 0.04) -> list[tuple[float, float, float]]:
    """Start poses for len(bodies) robots, bunched about Ω's centroid without contact: the
    `first` poses as given (the caller checks them), then greedily the free place nearest the
    centroid on a `grid` m lattice, in the first of eight headings (facing away from the
    centroid first) that keeps the body `clearance` m from the wall and from every body
    already placed. Deterministic. ValueError naming the count when Ω cannot hold them."""
    n = len(bodies)
    poses = [tuple(float(v) for v in p) for p in first][:n]
    c = region.polygon.centroid
    xmin, ymin, xmax, ymax = region.bounds
    xs = np.arange(xmin, xmax + grid, grid)
    ys = np.arange(ymin, ymax + grid, grid)
    cand = sorted((math.hypot(x - c.x, y - c.y), float(x), float(y)) for x in xs for y in ys)
    def taken():
        shape = shapely.union_all([bodies[m].polygon(poses[m]).buffer(clearance, quad_segs=4) for m in range(len(poses))])
        shapely.prepare(shape)
        return shape

    occupied = taken() if poses else None
    inner = region.shrunk(clearance)
    for _, x, y in cand:
        if len(poses) >= n:
            break
        body = bodies[len(poses)]
        if region.signed_distance((x, y)) < clearance:
            continue
        if occupied is not None and occupied.contains(shapely.Point(x, y)):
            continue
        away = math.atan2(y - c.y, x - c.x) if math.hypot(x - c.x, y - c.y) > 1e-9 else 0.0
        headings = [math.atan2(math.sin(away + t * math.pi / 4), math.cos(away + t * math.pi / 4)) for t in range(8)]
        polys = [body.polygon((x, y, h)) for h in headings]
        inside = shapely.contains(inner, polys)
        free = ~shapely.intersects(occupied, polys) if occupied is not None else np.ones(8, bool)
        ok = np.nonzero(inside & free)[0]
        if ok.size:
            poses.append((x, y, headings[int(ok[0])]))
            occupied = taken()
    if len(poses) < n:
        raise ValueError(f"robots: the region holds only {len(poses)} of {n} robot bodies without contact "
                         f"({clearance} m apart); use fewer robots or a larger region")
    return poses


def separate_targets(region: Region, targets: Mapping[str, Sequence[float]], reach: Mapping[str, float],
                     uncertainty: Mapping[str, float], *, clearance: float = BODY_CLEARANCE,
                     fixed: Iterable[str] = (), iterations: int = 60,
                     headings: Mapping[str, float] | None = None,
                     bodies: Mapping[str, Body] | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """Targets (floor frame, m) moved the least so that a robot standing on its target keeps its
    body `clearance` + its uncertainty bound (m) away from the wall and from every other robot
    standing on its target.

    A point target (no entry in `headings`) may be stood on in any heading, so its body is the
    disc of its `reach` (m). A pose target (`headings[k]`, rad, floor frame, with `bodies[k]`)
    is stood on in that heading, so its body is its footprint there: the anisotropic optimum
    puts robots side by side closer than two reach discs allow. Against the wall every body is
    still its reach disc (it turns on the way to its heading). A pair too close is pushed apart
    along the line between the targets by the gap's deficit, split between the free ones.

    `fixed` robots (held ones, standing where they are) are never moved. Returns (targets,
    limited): limited is True when some target had to move, i.e. the bodies keep the fleet from
    the coverage optimum this round."""
    fixed = set(fixed)
    out = {k: np.array(v[:2], dtype=float) for k, v in targets.items()}
    ids = sorted(out)
    posed = {k: float(h) for k, h in (headings or {}).items() if k in out}
    missing = sorted(k for k in posed if bodies is None or k not in bodies)
    if missing:
        raise ValueError(f"bodies: no body for the heading targets of {missing}")
    limited = False

    def into_region(k: str) -> bool:
        margin = reach[k] + uncertainty[k] + clearance
        nearest = region.nearest_point(out[k], margin)
        if nearest is None or np.allclose(nearest, out[k], atol=0, rtol=0):
            return False
        c = region.shrunk(margin).centroid
        out[k] = nearest + 1e-9 * (np.array([c.x, c.y]) - nearest)
        return True

    def shape(k: str) -> shapely.Geometry:
        """k's body on its target: the footprint at its heading, or the target point (its disc's centre)."""
        if k in posed:
            return bodies[k].polygon((out[k][0], out[k][1], posed[k]))  # type: ignore[index]
        return shapely.Point(out[k][0], out[k][1])

    def gap(a: str, b: str, dist: float) -> float:
        """Signed floor (m) between a's and b's bodies on their targets (< 0: overlapping)."""
        if a not in posed and b not in posed:
            return dist - reach[a] - reach[b]
        if a in posed and b in posed:
            return body_gap(bodies[a], (*out[a], posed[a]), bodies[b], (*out[b], posed[b]))  # type: ignore[index]
        p, q = (a, b) if a in posed else (b, a)   # p: the posed one, q: a disc
        poly, point = shape(p), shape(q)
        d = float(shapely.distance(poly, point))
        if d == 0.0:  # the disc's centre inside the footprint: minus its depth there
            d = -float(shapely.distance(poly.exterior, point))
        return d - reach[q]

    for k in ids:
        if k not in fixed:
            limited |= into_region(k)
    for _ in range(iterations):
        moved = False
        for a_i, a in enumerate(ids):
            for b in ids[a_i + 1:]:
                need = uncertainty[a] + uncertainty[b] + clearance
                d = out[a] - out[b]
                dist = float(np.hypot(*d))
                if dist >= reach[a] + reach[b] + need - 1e-9:
                    continue  # apart in any headings
                deficit = need - gap(a, b, dist)
                if deficit <= 1e-9:
                    continue
                free = [k for k in (a, b) if k not in fixed]
                if not free:
                    continue
                direction = d / dist if dist > 1e-9 else np.array([1.0, 0.0])
                push = deficit / len(free) + 1e-4
                if a in free:
                    out[a] = out[a] + push * direction
                if b in free:
                    out[b] = out[b] - push * direction
                for k in free:
                    into_region(k)
                moved = limited = True
        if not moved:
            break
    return out, limited
