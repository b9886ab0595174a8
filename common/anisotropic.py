"""Anisotropic, tessellation-free coverage (chapter §2.4; spec coverage-math.md §3).

Agents have poses (q_i, θ_i) and sensing patterns S_i = q_i + R(θ_i) S_i^b (eq. 20).
- Cells (24): W_i = Ω ∩ S_i \\ ∪_{j≠i} S_j (sensed by i alone; may be empty or several pieces),
  common region W_c = Ω ∩ ∪S_i \\ ∪W_i (sensed by two or more).
- Objective (25): H = Σ_i ∫_{W_i} φ + ∫_{W_c} φ = ∫_{Ω ∩ ∪S_i} φ.
- Laws (26), (27): u_i = α_{i,u} ∫_{∂W_i ∩ ∂S_i} n_i φ dq,
  ω_i = α_{i,ω} ∫_{∂W_i ∩ ∂S_i} n_i · R(π/2)(q − q_i) φ dq,
  i.e. α ∂H/∂q_i and α ∂H/∂θ_i. The integration set is the part of the exact sensing boundary
  strictly inside Ω and outside every other S_j.

Units: metres, radians, seconds; positions and cells in the floor frame; pattern data in the
agent's body frame. All functions are pure (no I/O) and never raise on degenerate poses
(coincident agents, identical patterns, patterns outside Ω or inside another pattern).

How the boundary integral is computed: each pattern's boundary is cut into `samples`
parameter intervals (cached in the body frame). For every constraint (Ω and each neighbour j)
the smooth level function is evaluated at the interval ends; where it changes sign the crossing
is located by linear interpolation (error O(h²)), so each interval's free part is an exact
sub-interval [lo, hi] and is integrated by the midpoint rule with the exact normal there.
Only neighbours (patterns that intersect S_i) are consulted, so one agent's cost depends on
its neighbours, not on n; neighbour pairs come from an STR-tree of the placed polygons, pruned
by ‖q_i − q_j‖ < R_i + R_j, then an exact polygon intersection test.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from common.density import UNIFORM, Density
from common.patterns import SensingPattern, disk

if TYPE_CHECKING:  # pragma: no cover
    from common.laws import CoverageState
    from common.region import Region

# A boundary point whose level is within this of a constraint's boundary counts as blocked, so
# two identical coincident patterns block each other instead of flipping on rounding noise.
_BLOCK_EPS = 1e-12


def agent_pattern(agent: Any) -> SensingPattern:
    """The agent's sensing pattern; agents without one sense a disk of their sensing_radius."""
    pattern = getattr(agent, "pattern", None)
    if pattern is not None:
        return pattern
    return disk(float(getattr(agent, "sensing_radius", 0.3)))


@dataclass(frozen=True)
class PlacedPatterns:
    """The agents' patterns placed by pose (eq. 20) and their neighbour structure."""

    patterns: list[SensingPattern]
    positions: np.ndarray      # (n, 2) q_i, floor frame (m)
    headings: np.ndarray       # (n,) θ_i (rad)
    polygons: np.ndarray       # (n,) object array of shapely Polygons S_i, floor frame
    radii: np.ndarray          # (n,) R_i (m)
    pairs: np.ndarray          # (p, 2) i < j with S_i ∩ S_j ≠ ∅
    neighbours: list[list[int]]


def place_patterns(agents: Sequence[Any]) -> PlacedPatterns:
    """Place every agent's pattern and find the intersecting pairs (pruned, then exact)."""
    n = len(agents)
    patterns = [agent_pattern(a) for a in agents]
    positions = np.array([[float(a.position[0]), float(a.position[1])] for a in agents], dtype=float).reshape(n, 2)
    headings = np.array([float(getattr(a, "heading", 0.0)) for a in agents], dtype=float)
    radii = np.array([p.max_radius for p in patterns], dtype=float)
    polygons = _placed_polygons(patterns, positions, headings)
    pairs = _intersecting_pairs(polygons, positions, radii)
    neighbours: list[list[int]] = [[] for _ in range(n)]
    for i, j in pairs.tolist():
        neighbours[i].append(j)
        neighbours[j].append(i)
    for lst in neighbours:
        lst.sort()
    return PlacedPatterns(patterns, positions, headings, polygons, radii, pairs, neighbours)


def anisotropic_cells(region: "Region", agents: Sequence[Any]) -> tuple[list[BaseGeometry], BaseGeometry]:
    """(W_i list, W_c) of (24) in the floor frame. W_i may be empty or a MultiPolygon."""
    placed = place_patterns(agents)
    cells = _cells(region.polygon, placed)
    return list(cells), _common_region(region.polygon, placed)


def anisotropic_objective(region: "Region", agents: Sequence[Any], density: Density = UNIFORM) -> float:
    """H (25) computed directly as ∫_{Ω ∩ ∪S_i} φ (independent of the cells; for checks)."""
    if len(agents) == 0:
        return 0.0
    placed = place_patterns(agents)
    covered = _safe_binary(shapely.intersection, shapely.union_all(placed.polygons), region.polygon)
    return float(density.mass(covered))


def anisotropic_laws(
    region: "Region", agents: Sequence[Any], density: Density = UNIFORM, placed: PlacedPatterns | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Raw laws (26), (27) with the agents' gains: u (n, 2) m/s and ω (n,) rad/s."""
    if placed is None:
        placed = place_patterns(agents)
    n = len(agents)
    u = np.zeros((n, 2))
    omega = np.zeros(n)
    normals, offsets = _region_halfplanes(region)
    for i in range(n):
        grad_q, grad_theta = _boundary_gradient(i, placed, normals, offsets, density)
        u[i] = float(getattr(agents[i], "gain", 1.0)) * grad_q
        omega[i] = float(getattr(agents[i], "rotation_gain", 1.0)) * grad_theta
    return u, omega


def anisotropic_state(region: "Region", agents: Sequence[Any], density: Density = UNIFORM) -> "CoverageState":
    """Cells W_i and W_c (24), laws (26)(27) and H (25), H_r, H_a (8) as a CoverageState."""
    from common.laws import CoverageState  # lazy: laws.py builds on this module

    n = len(agents)
    placed = place_patterns(agents)
    cells = _cells(region.polygon, placed)
    common = _common_region(region.polygon, placed)
    cell_mass = density.mass_many(list(cells)) if n else np.zeros(0)
    H = float(cell_mass.sum()) + float(density.mass(common))
    u, omega = anisotropic_laws(region, agents, density, placed)
    region_mass = _region_mass(region, density)
    pattern_area = float(sum(p.area for p in placed.patterns))
    return CoverageState(
        scheme="anisotropic",
        cells=list(cells),
        full_cells=None,
        common_region=common,
        cell_mass=np.asarray(cell_mass, dtype=float),
        u=u,
        omega=omega,
        H=H,
        Hr=100.0 * H / region_mass if region_mass > 0 else 0.0,
        Ha=100.0 * H / pattern_area if pattern_area > 0 else 0.0,
        neighbours=placed.neighbours,
    )


# ---------------------------------------------------------------------------------------
# Geometry (vectorised shapely 2).

def _rotations(headings: np.ndarray) -> np.ndarray:
    c, s = np.cos(headings), np.sin(headings)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)


def _placed_polygons(patterns: list[SensingPattern], positions: np.ndarray, headings: np.ndarray) -> np.ndarray:
    n = len(patterns)
    if n == 0:
        return np.empty(0, dtype=object)
    rots = _rotations(headings)
    rings = [patterns[i].body_vertices @ rots[i].T + positions[i] for i in range(n)]
    counts = np.array([len(r) for r in rings])
    coords = np.concatenate(rings)
    ring_ids = np.repeat(np.arange(n), counts)
    # Close each ring explicitly (shapely.linearrings with indices closes automatically).
    lr = shapely.linearrings(coords, indices=ring_ids)
    return shapely.polygons(lr)


def _intersecting_pairs(polygons: np.ndarray, positions: np.ndarray, radii: np.ndarray) -> np.ndarray:
    if len(polygons) < 2:
        return np.zeros((0, 2), dtype=int)
    tree = shapely.STRtree(polygons)
    a, b = tree.query(polygons)            # envelopes overlap
    keep = a < b
    a, b = a[keep], b[keep]
    d = np.hypot(*(positions[a] - positions[b]).T)
    keep = d < radii[a] + radii[b]         # necessary for S_i ∩ S_j ≠ ∅
    a, b = a[keep], b[keep]
    if len(a):
        keep = shapely.intersects(polygons[a], polygons[b])
        a, b = a[keep], b[keep]
    order = np.lexsort((b, a))
    return np.stack([a[order], b[order]], axis=1).astype(int)


def _safe_binary(op, a, b):
    """A shapely overlay that never raises: retry on a fine precision grid, then repair inputs."""
    try:
        return op(a, b)
    except shapely.errors.GEOSException:
        pass
    try:
        return op(a, b, grid_size=1e-9)
    except shapely.errors.GEOSException:
        return op(shapely.make_valid(a), shapely.make_valid(b), grid_size=1e-7)


def _cells(omega_poly: Polygon, placed: PlacedPatterns) -> np.ndarray:
    """W_i = (Ω ∩ S_i) minus each neighbour's S_j, one vectorised round per neighbour rank."""
    n = len(placed.patterns)
    if n == 0:
        return np.empty(0, dtype=object)
    cells = _safe_binary(shapely.intersection, placed.polygons, omega_poly)
    deg = np.array([len(nb) for nb in placed.neighbours])
    max_deg = int(deg.max()) if n else 0
    nbr = np.full((n, max(max_deg, 1)), -1)
    for i, nb in enumerate(placed.neighbours):
        nbr[i, : len(nb)] = nb
    for r in range(max_deg):
        idx = np.nonzero((deg > r) & ~shapely.is_empty(cells))[0]
        if len(idx) == 0:
            break
        cells[idx] = _safe_binary(shapely.difference, cells[idx], placed.polygons[nbr[idx, r]])
    return cells


def _common_region(omega_poly: Polygon, placed: PlacedPatterns) -> BaseGeometry:
    """W_c = Ω ∩ ∪_{i<j} (S_i ∩ S_j): the points two or more agents sense."""
    if len(placed.pairs) == 0:
        return Polygon()
    a, b = placed.pairs[:, 0], placed.pairs[:, 1]
    lenses = _safe_binary(shapely.intersection, placed.polygons[a], placed.polygons[b])
    return _safe_binary(shapely.intersection, shapely.union_all(lenses), omega_poly)


@lru_cache(maxsize=64)
def _region_halfplanes(region: "Region") -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals n_k and offsets c_k with Ω = {q : n_k·q <= c_k ∀k} (Ω convex, CCW)."""
    v = np.asarray(region.vertices, dtype=float)
    e = np.roll(v, -1, axis=0) - v
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n, (n * v).sum(axis=1)


@lru_cache(maxsize=64)
def _region_mass(region: "Region", density: Density) -> float:
    return float(density.mass(region.polygon))


# ---------------------------------------------------------------------------------------
# Boundary integrals (26), (27).

@dataclass(frozen=True)
class _Intervals:
    """A pattern's boundary cut into parameter intervals [t_k, t_k + dt_k], body frame."""

    t0: np.ndarray        # (m,)
    dt: np.ndarray        # (m,)
    ends: np.ndarray      # (m, 2) boundary points at t_k (interval k runs from ends[k] to ends[k+1])
    mid_pts: np.ndarray   # (m, 2) exact boundary at interval midpoints
    mid_nrm: np.ndarray   # (m, 2) outward unit normals there
    mid_w: np.ndarray     # (m,) speed * dt: arc length of the whole interval (midpoint rule)


_INTERVAL_CACHE: dict[int, tuple[SensingPattern, _Intervals]] = {}


def _intervals(pattern: SensingPattern) -> _Intervals:
    hit = _INTERVAL_CACHE.get(id(pattern))
    if hit is not None and hit[0] is pattern:
        return hit[1]
    t0 = np.asarray(pattern.knots, dtype=float)
    dt = np.diff(np.append(t0, 1.0 + t0[0]))
    ends = pattern.boundary_param(t0)[0]
    mp, mn, ms = pattern.boundary_param(t0 + dt / 2)
    iv = _Intervals(t0, dt, ends, mp, mn, ms * dt)
    if len(_INTERVAL_CACHE) > 4096:
        _INTERVAL_CACHE.clear()
    _INTERVAL_CACHE[id(pattern)] = (pattern, iv)
    return iv


def _free_parts(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """f (C, m): free-ness of each constraint at each interval start (> 0 free).

    Returns (lo, hi) (m,) fractions of each interval that are free of every constraint,
    the crossing of each sign change located by linear interpolation of f."""
    f0 = f
    f1 = np.roll(f, -1, axis=1)
    free0, free1 = f0 > 0, f1 > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.clip(np.where(free0 != free1, f0 / (f0 - f1), 0.0), 0.0, 1.0)
    lo = np.where(free0, 0.0, np.where(free1, s, 1.0))
    hi = np.where(free1, 1.0, np.where(free0, s, 0.0))
    return lo.max(axis=0), hi.min(axis=0)


def _boundary_gradient(
    i: int, placed: PlacedPatterns, normals: np.ndarray, offsets: np.ndarray, density: Density
) -> tuple[np.ndarray, float]:
    """(∂H/∂q_i (2,), ∂H/∂θ_i) as boundary integrals over the free part of ∂S_i."""
    pattern = placed.patterns[i]
    iv = _intervals(pattern)
    q = placed.positions[i]
    rot = _rotations(placed.headings[i : i + 1])[0]
    ends = iv.ends @ rot.T + q
    nb = placed.neighbours[i]
    f = np.empty((1 + len(nb), len(iv.t0)))
    # Ω: free strictly inside every edge half-plane.
    f[0] = -(ends @ normals.T - offsets).max(axis=1) - _BLOCK_EPS
    for r, j in enumerate(nb):
        rot_j = _rotations(placed.headings[j : j + 1])[0]
        body_j = (ends - placed.positions[j]) @ rot_j        # R_j^T (p − q_j), row-wise
        f[1 + r] = placed.patterns[j].level(body_j) - _BLOCK_EPS
    lo, hi = _free_parts(f)
    frac = hi - lo
    use = frac > 0
    if not use.any():
        return np.zeros(2), 0.0
    full = use & (lo <= 0.0) & (hi >= 1.0)
    part = use & ~full
    pts_b = iv.mid_pts[use].copy()
    nrm_b = iv.mid_nrm[use].copy()
    w = iv.mid_w[use].copy()
    if part.any():
        # Partly free interval: midpoint of its free sub-interval, exact point and normal there.
        k = np.nonzero(part)[0]
        t = iv.t0[k] + iv.dt[k] * (lo[k] + hi[k]) / 2
        p, nrm, spd = pattern.boundary_param(t)
        sel = part[use]
        pts_b[sel] = p
        nrm_b[sel] = nrm
        w[sel] = spd * iv.dt[k] * frac[k]
    phi = density(pts_b @ rot.T + q)
    wphi = w * phi
    grad_q = rot @ (wphi @ nrm_b)
    # n·R(π/2)(p − q_i) is rotation invariant: in the body frame it is p_b × n_b.
    grad_theta = float(wphi @ (pts_b[:, 0] * nrm_b[:, 1] - pts_b[:, 1] * nrm_b[:, 0]))
    return grad_q, grad_theta
