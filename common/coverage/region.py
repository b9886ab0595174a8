"""The coverage region Ω: a convex polygon in the floor frame (metres).

The chapter assumes Ω is compact and convex; every scheme relies on it (the power and
AWGV cells are intersections with Ω, and the region constraint (17) shrinks Ω by r_i).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon

from common.errors import CovfleetError



def clip_convex(poly: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Clip a convex polygon (k, 2) by the half-plane normal·q ≤ offset (Sutherland–Hodgman, numpy).

    Returns the clipped polygon's vertices (possibly fewer than 3 when the result is empty)."""
    if len(poly) == 0:
        return poly
    s = poly @ normal - offset
    inside = s <= 0
    if inside.all():
        return poly
    if not inside.any():
        return np.zeros((0, 2))
    nxt = np.roll(np.arange(len(poly)), -1)
    crossing = inside != inside[nxt]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(crossing, s / np.where(crossing, s - s[nxt], 1.0), 0.0)
    cross_pts = poly + (poly[nxt] - poly) * frac[:, None]
    # Keep each inside vertex, then the crossing point on its outgoing edge if there is one.
    out = np.empty((2 * len(poly), 2))
    keep = np.zeros(2 * len(poly), bool)
    out[0::2], keep[0::2] = poly, inside
    out[1::2], keep[1::2] = cross_pts, crossing
    return out[keep]


class RegionError(CovfleetError, ValueError):
    """The region's vertices do not describe a valid convex polygon."""


@dataclass(frozen=True, eq=False)
class Region:
    """A validated convex polygon, vertices counter-clockwise, metres in the floor frame."""

    vertices: np.ndarray  # (m, 2), counter-clockwise, not closed

    @cached_property
    def polygon(self) -> Polygon:
        poly = Polygon(self.vertices)
        shapely.prepare(poly)
        return poly

    @property
    def area(self) -> float:
        return float(self.polygon.area)

    @cached_property
    def diameter(self) -> float:
        """Largest distance between two vertices (m)."""
        d = self.vertices[:, None, :] - self.vertices[None, :, :]
        return float(np.sqrt((d**2).sum(-1)).max())

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(float(v) for v in self.polygon.bounds)  # type: ignore[return-value]

    @cached_property
    def halfplanes(self) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals n_k (m, 2) and offsets c_k (m,) (metres): Ω = {q : n_k·q ≤ c_k ∀k}.

        Read-only; the one place the core gets Ω's edge lines from (cells, laws, constraint)."""
        v = self.vertices
        e = np.roll(v, -1, axis=0) - v
        normals = np.stack([e[:, 1], -e[:, 0]], axis=1)  # outward for a CCW polygon
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        offsets = (normals * v).sum(axis=1)
        normals.setflags(write=False)
        offsets.setflags(write=False)
        return normals, offsets

    def contains(self, point: Sequence[float], tolerance: float = 1e-12) -> bool:
        """True when the point lies in Ω (boundary included, within tolerance metres)."""
        return self.signed_distance(point) >= -tolerance

    @cached_property
    def edge_lines(self) -> tuple[tuple[float, float, float], ...]:
        """halfplanes as plain floats (n_x, n_y, c_k), a point q inside edge k when
        n_x·q_x + n_y·q_y ≤ c_k: one point against a handful of edges is cheaper in Python than
        as arrays (a bridge asks per pose, the tracker per marker)."""
        normals, offsets = self.halfplanes
        return tuple((float(n[0]), float(n[1]), float(c)) for n, c in zip(normals, offsets))

    def signed_distance(self, point: Sequence[float]) -> float:
        """Distance from the point to ∂Ω, positive inside, negative outside (m)."""
        x, y = float(point[0]), float(point[1])
        inside_margin = min([c - (nx * x + ny * y) for nx, ny, c in self.edge_lines])
        if inside_margin >= 0:
            return inside_margin
        return -float(self.polygon.exterior.distance(shapely.Point(x, y)))

    @cached_property
    def _shrunk_by(self) -> dict[float, Polygon]:
        return {}

    @cached_property
    def _mass_by(self) -> dict[object, float]:
        return {}

    def mass(self, density) -> float:
        """∫_Ω φ for a common.coverage.density.Density (φ units · m²), remembered per density: both are
        immutable and the planner's H_r needs it every period (non-uniform quadrature is not free)."""
        cache = self._mass_by
        total = cache.get(density)
        if total is None:
            if len(cache) >= 16:
                cache.clear()
            total = cache[density] = float(density.mass(self.polygon))
        return total

    def shrunk(self, margin: float) -> Polygon:
        """Ω ⊖ disk(0, margin): the region an agent with uncertainty `margin` (m) may occupy (17).

        For a convex polygon the Minkowski difference with a disk is the intersection of the
        edge half-planes moved inwards by `margin`, so it stays an exact polygon (no arcs).
        Remembered per margin: a planner asks for the same few margins every period."""
        if margin <= 0:
            return self.polygon
        cache = self._shrunk_by
        hit = cache.get(margin)
        if hit is None:
            if len(cache) >= 64:  # many distinct margins (tests, sweeps): start over
                cache.clear()
            normals, offsets = self.halfplanes
            hit = cache[margin] = _halfplane_polygon(normals, offsets - margin, self.bounds)
            shapely.prepare(hit)
        return hit

    def nearest_point(self, point: Sequence[float], margin: float = 0.0) -> np.ndarray | None:
        """The point of Ω ⊖ disk(margin) nearest to `point` (the point itself when inside), in
        metres; None when that set is empty (margin beyond Ω's inradius)."""
        allowed = self.shrunk(margin)
        if allowed.is_empty:
            return None
        p = shapely.Point(float(point[0]), float(point[1]))
        if allowed.covers(p):
            return np.array([p.x, p.y])
        ring = allowed.exterior
        nearest = ring.interpolate(ring.project(p))
        return np.array([nearest.x, nearest.y])


def _halfplane_polygon(normals: np.ndarray, offsets: np.ndarray, bounds) -> Polygon:
    """Intersection of half-planes n_k·q <= c_k, clipped from a box around `bounds`."""
    x0, y0, x1, y1 = bounds
    pad = 1.0 + (x1 - x0) + (y1 - y0)
    cur = np.array([[x0 - pad, y0 - pad], [x1 + pad, y0 - pad], [x1 + pad, y1 + pad], [x0 - pad, y1 + pad]])
    for n, c in zip(normals, offsets):
        cur = clip_convex(cur, n, c)
        if len(cur) < 3:
            return Polygon()
    return Polygon(cur)


def make_region(vertices: Sequence[Sequence[float]], *, field: str = "region") -> Region:
    """Validate polygon vertices (either orientation) and return a counter-clockwise Region.

    Raises RegionError naming `field` and the problem: fewer than 3 vertices, non-finite
    coordinates, repeated vertices, self-intersection, zero area, or non-convexity."""
    try:
        v = np.asarray(vertices, dtype=float)
    except (TypeError, ValueError) as exc:
        raise RegionError(f"{field}: vertices must be a list of [x, y] numbers ({exc})") from None
    if v.ndim != 2 or v.shape[1] != 2:
        raise RegionError(f"{field}: vertices must be a list of [x, y] pairs, got shape {v.shape}")
    if len(v) >= 2 and np.allclose(v[0], v[-1]):
        v = v[:-1]  # accept an explicitly closed ring
    if len(v) < 3:
        raise RegionError(f"{field}: needs at least 3 vertices, got {len(v)}")
    if not np.isfinite(v).all():
        raise RegionError(f"{field}: vertices must be finite numbers, got {v.tolist()}")
    edges = np.roll(v, -1, axis=0) - v
    if (np.linalg.norm(edges, axis=1) == 0).any():
        k = int(np.argmin(np.linalg.norm(edges, axis=1)))
        raise RegionError(f"{field}: vertex {k} {v[k].tolist()} is repeated")
    signed_area = 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    scale = max(float(np.ptp(v[:, 0])), float(np.ptp(v[:, 1])), 1e-300)
    poly = Polygon(v)
    if np.linalg.matrix_rank(v - v[0], tol=1e-12 * scale) < 2:
        raise RegionError(f"{field}: the polygon has zero area (its vertices are collinear)")
    if not poly.is_valid:
        raise RegionError(f"{field}: the polygon is not simple ({shapely.is_valid_reason(poly)})")
    if abs(signed_area) <= 1e-12 * scale**2:
        raise RegionError(f"{field}: the polygon has zero area")
    if signed_area < 0:
        v = v[::-1].copy()
        edges = np.roll(v, -1, axis=0) - v
    cross = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
    tol = 1e-12 * scale**2
    if (cross < -tol).any():
        k = (int(np.argmax(cross < -tol)) + 1) % len(v)
        raise RegionError(f"{field}: the polygon is not convex (reflex angle at vertex {v[k].tolist()})")
    keep = cross > tol  # drop collinear vertices; they carry no information
    v = v[np.roll(keep, 1)]
    return Region(vertices=np.ascontiguousarray(v))


# The chapter's region (§4 of the spec): convex, area 0.8514 m², diameter 1.2956 m.
CHAPTER_REGION_VERTICES: list[list[float]] = [
    [-0.5, -0.43], [-0.5, 0.2], [-0.45, 0.3], [0.4, 0.5], [0.46, 0.44],
    [0.5, 0.1], [0.48, -0.37], [0.34, -0.47], [-0.05, -0.5],
]
