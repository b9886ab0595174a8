"""Sensing patterns S_i^b: the region an agent senses, in its BODY frame (metres, origin = agent).

The chapter's §2.4 (spec coverage-math.md §3): S_i(q_i, θ_i) = q_i + R(θ_i) S_i^b (eq. 20),
R_i = max_{q ∈ S_i^b} ‖q‖. Three kinds: disk, ellipse (semi-axes a along body +x, b along
body +y, centre offset in the body frame), and simple polygon; each contains the origin.

A pattern offers three views, each cached on the (immutable) pattern:
- `placed(q, θ)`: a shapely Polygon in the floor frame (cells, H, plotting). Curved patterns are
  polygonised with `resolution` vertices scaled so the polygon's area equals the exact area.
- `boundary_param(t)`: exact boundary points, outward unit normals and speed |dp/dt| for a
  parameter t ∈ [0, 1) running counter-clockwise; `knots()` the sampling parameters used by
  the boundary-integral laws (26)(27) (polygon vertices are always knots).
- `level(xy)`: a smooth function, < 0 strictly inside, 0 on, > 0 outside the exact pattern;
  the laws use it to locate where another agent's pattern crosses this boundary.
"""
from __future__ import annotations

import math
from functools import cached_property, lru_cache
from typing import Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon

from common.errors import CovfleetError
from common.angles import rotation

DEFAULT_RESOLUTION = 64   # polygon vertices of a placed disk/ellipse (sagitta 0.12 % of the radius)
DEFAULT_SAMPLES = 256     # boundary intervals for the laws' boundary integrals


class PatternError(CovfleetError, ValueError):
    """A sensing pattern was specified with invalid values; the message names the field and value."""


class SensingPattern:
    """Base pattern S_i^b in the body frame (origin = agent, which lies inside)."""

    kind: str = "pattern"
    max_radius: float          # R_i = max ‖q‖ over S_i^b (m)
    area: float                # exact |S_i^b| (m²)
    resolution: int = DEFAULT_RESOLUTION
    samples: int = DEFAULT_SAMPLES

    # --- to be provided by each kind -----------------------------------------------------
    def boundary_param(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact boundary at parameters t ∈ [0, 1) (CCW): points (k,2), outward unit normals (k,2),
        speed |dp/dt| (k,) in metres per unit t. Body frame."""
        raise NotImplementedError

    def level(self, xy: np.ndarray) -> np.ndarray:
        """(k,2) body-frame points -> (k,): < 0 inside, 0 on the boundary, > 0 outside."""
        raise NotImplementedError

    def _body_vertices(self) -> np.ndarray:
        raise NotImplementedError

    def _knots(self) -> np.ndarray:
        return np.arange(self.samples) / self.samples

    # --- shared --------------------------------------------------------------------------
    @cached_property
    def body_vertices(self) -> np.ndarray:
        """(m,2) CCW vertices of the polygon `placed` uses, body frame (read-only)."""
        v = np.ascontiguousarray(self._body_vertices(), dtype=float)
        v.setflags(write=False)
        return v

    @cached_property
    def body_polygon(self) -> Polygon:
        """S_i^b as a shapely Polygon in the body frame."""
        return Polygon(self.body_vertices)

    @cached_property
    def knots(self) -> np.ndarray:
        """Sampling parameters t_k (increasing in [0, 1)) for the boundary integrals."""
        k = np.asarray(self._knots(), dtype=float)
        k.setflags(write=False)
        return k

    def boundary(self, n: int | None = None) -> np.ndarray:
        """(m,2) CCW body-frame boundary points: n points on the exact curve, or by default the
        vertices of the polygon `placed` uses (for curved patterns scaled so its area is exact,
        i.e. up to ~0.2 % of the radius outside the curve at 64 vertices)."""
        if n is None:
            return np.array(self.body_vertices)
        if n < 3:
            raise PatternError(f"boundary: n must be >= 3, got {n}")
        return self.boundary_param(np.arange(n) / n)[0]

    def placed(self, position: Sequence[float], heading: float = 0.0) -> Polygon:
        """S_i = q_i + R(θ_i) S_i^b (eq. 20) as a floor-frame Polygon (position m, heading rad)."""
        q = np.asarray(position, dtype=float)
        return Polygon(self.body_vertices @ rotation(heading).T + q)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(k,2) body-frame points -> bool (k,): inside or on the exact pattern."""
        return self.level(np.asarray(xy, dtype=float).reshape(-1, 2)) <= 0.0

    @cached_property
    def pruning_radii(self) -> tuple[float, float]:
        """(outer, inner) in metres: every point of S_i^b and of its polygon lies within `outer`
        of the agent, and the disk of radius `inner` about it lies inside both (the neighbour
        search prunes by the first and accepts overlaps by the second)."""
        polygon_outer = float(np.linalg.norm(self.body_vertices, axis=1).max())
        polygon_inner = float(self.body_polygon.exterior.distance(shapely.Point(0.0, 0.0)))
        return max(self.max_radius, polygon_outer), min(self.inscribed_radius, polygon_inner)

    @cached_property
    def inscribed_radius(self) -> float:
        """Largest r with disk(0, r) ⊆ S_i^b (m): distance from the agent to the boundary."""
        if self.kind == "polygon":
            return float(self.body_polygon.exterior.distance(shapely.Point(0.0, 0.0)))
        # Curved boundary: coarse sweep, then a fine sweep around the nearest sample.
        n = 4096
        k = int(np.argmin(np.linalg.norm(self.boundary(n), axis=1)))
        t = (k + np.linspace(-1.0, 1.0, 2001)) / n
        return float(np.linalg.norm(self.boundary_param(np.mod(t, 1.0))[0], axis=1).min())


class Ellipse(SensingPattern):
    """Ellipse ((x−dx)/a)² + ((y−dy)/b)² ≤ 1 in the body frame (a, b, dx, dy in metres)."""

    kind = "ellipse"

    def __init__(self, a: float, b: float, offset: Sequence[float] = (0.0, 0.0),
                 resolution: int = DEFAULT_RESOLUTION, samples: int = DEFAULT_SAMPLES) -> None:
        a, b = _positive("a", a), _positive("b", b)
        dx, dy = _point("offset", offset)
        if math.hypot(dx / a, dy / b) >= 1.0:  # (dx/a)² overflows (an OverflowError) for a = 1e-300
            raise PatternError(f"ellipse: offset {[dx, dy]} puts the agent outside its own ellipse (a={a}, b={b})")
        self.a, self.b, self.offset = a, b, (dx, dy)
        self.resolution = _count("resolution", resolution, 8)
        self.samples = _count("samples", samples, 16)
        self.area = math.pi * a * b
        # Farthest point from the agent: maximise over a dense parameter sweep (exact to ~1e-7 m).
        t = np.linspace(0.0, 2 * math.pi, 20001)
        self.max_radius = float(np.hypot(dx + a * np.cos(t), dy + b * np.sin(t)).max())

    def boundary_param(self, t):
        ang = 2 * math.pi * np.asarray(t, dtype=float)
        c, s = np.cos(ang), np.sin(ang)
        pts = np.stack([self.offset[0] + self.a * c, self.offset[1] + self.b * s], axis=1)
        g = np.hypot(self.b * c, self.a * s)   # |(b cos, a sin)| = |dp/dangle|
        normals = np.stack([self.b * c, self.a * s], axis=1) / g[:, None]
        return pts, normals, 2 * math.pi * g

    def level(self, xy):
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        u = (xy[:, 0] - self.offset[0]) / self.a
        v = (xy[:, 1] - self.offset[1]) / self.b
        return u * u + v * v - 1.0

    def _body_vertices(self):
        n = self.resolution
        ang = 2 * math.pi * np.arange(n) / n
        scale = math.sqrt(2 * math.pi / (n * math.sin(2 * math.pi / n)))  # polygon area = π a b
        return np.stack(
            [self.offset[0] + scale * self.a * np.cos(ang), self.offset[1] + scale * self.b * np.sin(ang)], axis=1
        )

    def __repr__(self) -> str:
        return f"ellipse(a={self.a}, b={self.b}, offset={self.offset})"


class Disk(Ellipse):
    """Disk of `radius` metres centred on the agent."""

    kind = "disk"

    def __init__(self, radius: float, resolution: int = DEFAULT_RESOLUTION, samples: int = DEFAULT_SAMPLES) -> None:
        radius = _positive("radius", radius)
        super().__init__(radius, radius, (0.0, 0.0), resolution, samples)
        self.radius = radius
        self.max_radius = radius

    @property
    def inscribed_radius(self) -> float:  # type: ignore[override]
        return self.radius

    def __repr__(self) -> str:
        return f"disk({self.radius})"


class PolygonPattern(SensingPattern):
    """Simple polygon (convex or not) in the body frame with the agent (origin) strictly inside."""

    kind = "polygon"

    def __init__(self, vertices: Sequence[Sequence[float]], samples: int = DEFAULT_SAMPLES) -> None:
        try:
            v = np.asarray(vertices, dtype=float)
        except (TypeError, ValueError):
            raise PatternError(f"polygon: vertices must be a list of [x, y] numbers, got {vertices!r}") from None
        if v.ndim != 2 or v.shape[1] != 2:
            raise PatternError(f"polygon: vertices must be a list of [x, y] pairs, got shape {v.shape}")
        if len(v) >= 2 and np.allclose(v[0], v[-1]):
            v = v[:-1]
        if len(v) < 3:
            raise PatternError(f"polygon: needs at least 3 vertices, got {len(v)}")
        if not np.isfinite(v).all():
            raise PatternError(f"polygon: vertices must be finite, got {v.tolist()}")
        if (np.linalg.norm(np.roll(v, -1, 0) - v, axis=1) == 0).any():
            raise PatternError(f"polygon: repeated consecutive vertex in {v.tolist()}")
        poly = Polygon(v)
        if not poly.is_valid or poly.area <= 0:
            raise PatternError(f"polygon: vertices {v.tolist()} do not form a simple polygon ({shapely.is_valid_reason(poly)})")
        signed = 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
        if signed < 0:
            v = v[::-1].copy()
            poly = Polygon(v)
        if not poly.contains(shapely.Point(0.0, 0.0)):
            raise PatternError(f"polygon: the agent (body origin) must lie strictly inside, vertices {v.tolist()}")
        self.vertices = v
        self.area = float(poly.area)
        self.max_radius = float(np.linalg.norm(v, axis=1).max())
        self.resolution = len(v)
        edges = np.roll(v, -1, 0) - v
        self._edge_len = np.linalg.norm(edges, axis=1)
        self._perimeter = float(self._edge_len.sum())
        self._cum = np.concatenate([[0.0], np.cumsum(self._edge_len)])[:-1] / self._perimeter  # t at each vertex
        self._dir = edges / self._edge_len[:, None]
        self._normal = np.stack([self._dir[:, 1], -self._dir[:, 0]], axis=1)  # outward for CCW
        self.samples = max(_count("samples", samples, 3), len(v))
        shapely.prepare(self.body_polygon)

    def _body_vertices(self):
        return self.vertices

    def _knots(self):
        # Intervals per edge in proportion to its length, at least one, vertices included.
        share = self._edge_len / self._perimeter
        per_edge = np.maximum(1, np.round(share * self.samples)).astype(int)
        return np.concatenate(
            [self._cum[e] + share[e] * np.arange(per_edge[e]) / per_edge[e] for e in range(len(self.vertices))]
        )

    def boundary_param(self, t):
        t = np.mod(np.asarray(t, dtype=float), 1.0)
        e = np.clip(np.searchsorted(self._cum, t, side="right") - 1, 0, len(self.vertices) - 1)
        s = (t - self._cum[e]) * self._perimeter
        pts = self.vertices[e] + s[:, None] * self._dir[e]
        return pts, self._normal[e].copy(), np.full(len(t), self._perimeter)

    def level(self, xy):
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        a = self.vertices[None, :, :]
        d = self._dir[None, :, :]
        rel = xy[:, None, :] - a                                      # (k, E, 2)
        s = np.clip((rel * d).sum(-1), 0.0, self._edge_len[None, :])  # projection onto each edge
        dist = np.linalg.norm(rel - s[..., None] * d, axis=-1).min(axis=1)
        inside = shapely.contains_xy(self.body_polygon, xy[:, 0], xy[:, 1])
        return np.where(inside, -dist, dist)   # signed distance

    def __repr__(self) -> str:
        return f"polygon({self.vertices.tolist()})"


@lru_cache(maxsize=256)
def disk(radius: float, resolution: int = DEFAULT_RESOLUTION, samples: int = DEFAULT_SAMPLES) -> Disk:
    """A sensing disk of `radius` m centred on the agent (cached: equal radii share caches)."""
    return Disk(radius, resolution, samples)


def ellipse(a: float, b: float, offset: Sequence[float] = (0.0, 0.0),
            resolution: int = DEFAULT_RESOLUTION, samples: int = DEFAULT_SAMPLES) -> Ellipse:
    """Ellipse with semi-axes a (body +x) and b (body +y) m, centred at `offset` (body frame, m).

    Equal arguments return the same (immutable) object, so a planner that rebuilds its agents
    from specs every step keeps the boundary caches warm."""
    try:
        key = (float(a), float(b), tuple(float(c) for c in offset), resolution, samples)
        hash(key)
    except (TypeError, ValueError):
        return Ellipse(a, b, offset, resolution, samples)   # let the constructor name the problem
    return _ellipse_cached(*key)


@lru_cache(maxsize=256)
def _ellipse_cached(a, b, offset, resolution, samples) -> Ellipse:
    return Ellipse(a, b, offset, resolution, samples)


def polygon(vertices: Sequence[Sequence[float]], samples: int = DEFAULT_SAMPLES) -> PolygonPattern:
    """Simple polygon (body frame, m) containing the agent; either orientation accepted.

    Equal vertex lists return the same (immutable) object (see `ellipse`)."""
    try:
        key = (tuple(tuple(float(c) for c in v) for v in vertices), samples)
        hash(key)
    except (TypeError, ValueError):
        return PolygonPattern(vertices, samples)
    return _polygon_cached(*key)


@lru_cache(maxsize=256)
def _polygon_cached(vertices, samples) -> PolygonPattern:
    return PolygonPattern(vertices, samples)


def pattern_from_spec(spec) -> SensingPattern:
    """Build a pattern from a common.files.specs.SensingPatternSpec (DiskPattern | EllipsePattern | PolygonPattern)."""
    kind = getattr(spec, "kind", None)
    if kind == "disk":
        return disk(float(spec.radius))
    if kind == "ellipse":
        return ellipse(spec.a, spec.b, spec.offset)
    if kind == "polygon":
        return polygon(spec.vertices)
    raise PatternError(f"pattern: unknown kind {kind!r} (expected 'disk', 'ellipse' or 'polygon')")


def _positive(name: str, x) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise PatternError(f"{name} must be a number, got {x!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise PatternError(f"{name} must be a positive finite number (m), got {x!r}")
    return x


def _point(name: str, p) -> tuple[float, float]:
    try:
        x, y = (float(c) for c in p)
    except (TypeError, ValueError):
        raise PatternError(f"{name} must be [x, y], got {p!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise PatternError(f"{name} must be finite, got {[x, y]}")
    return x, y


def _count(name: str, n, lo: int) -> int:
    if not isinstance(n, (int, np.integer)) or n < lo:
        raise PatternError(f"{name} must be an integer >= {lo}, got {n!r}")
    return int(n)
