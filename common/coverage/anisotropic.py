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
Corners (of a neighbour's polygon, or of Ω) near ∂S_i can poke across it between two samples
and put a kink in a level function; the few intervals next to such a corner that are not
plainly free or blocked are re-integrated with 64 sub-intervals (tested against FD gradients).
Only neighbours (patterns that intersect S_i) are consulted, so one agent's cost depends on
its neighbours, not on n; neighbour pairs come from an STR-tree of the placed polygons, pruned
by ‖q_i − q_j‖ < R_i + R_j, then an exact polygon intersection test (skipped when disks inside
both patterns already overlap). All agents' boundary integrals are evaluated in one vectorised
pass (`anisotropic_gradients_reference` is the plain per-agent version it is tested against).

Cells use polygonised patterns (`SensingPattern.placed`): for n < 8 each Ω ∩ S_i is clipped by
its neighbours (overlay); from n = 8 one planar arrangement of all boundaries is built and its
faces are classified by how many patterns cover them (1 -> W_i, ≥ 2 -> W_c), which is cheaper.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from common.angles import rotation
from common.coverage.density import UNIFORM, Density
from common.coverage.arrangement import Frames, walk_cells
from common.coverage.metrics import area_efficiency, coverage_ratio
from common.coverage.neighbours import neighbours_of
from common.coverage.patterns import Ellipse, SensingPattern, disk
from common.coverage.types import Agent, CoverageState

if TYPE_CHECKING:  # pragma: no cover
    from common.coverage.region import Region

# A boundary point whose level is within this of a constraint's boundary counts as blocked, so
# two identical coincident patterns block each other instead of flipping on rounding noise.
_BLOCK_EPS = 1e-12
_EMPTY = Polygon()  # shared immutable empty cell


def agent_pattern(agent: Agent) -> SensingPattern:
    """The agent's sensing pattern; agents without one sense a disk of their sensing_radius."""
    if agent.pattern is not None:
        return agent.pattern
    return disk(float(agent.sensing_radius))


@dataclass(frozen=True)
class PlacedPatterns:
    """The agents' patterns placed by pose (eq. 20) and their neighbour structure."""

    patterns: list[SensingPattern]
    positions: np.ndarray      # (n, 2) q_i, floor frame (m)
    headings: np.ndarray       # (n,) θ_i (rad)
    polygons: np.ndarray       # (n,) object array of shapely Polygons S_i, floor frame
    radii: np.ndarray          # (n,) R_i (m), at least the polygon's farthest vertex
    pairs: np.ndarray          # (p, 2) i < j with S_i ∩ S_j ≠ ∅
    neighbours: list[list[int]]
    vertices: np.ndarray       # (T, 2) the polygons' CCW vertices, floor frame, concatenated
    starts: np.ndarray         # (n + 1,) polygon i is vertices[starts[i]:starts[i + 1]]


def place_patterns(agents: Sequence[Agent]) -> PlacedPatterns:
    """Place every agent's pattern and find the intersecting pairs (pruned, then exact)."""
    n = len(agents)
    patterns = [agent_pattern(a) for a in agents]
    positions = np.array([[float(a.position[0]), float(a.position[1])] for a in agents], dtype=float).reshape(n, 2)
    headings = np.array([float(a.heading) for a in agents], dtype=float)
    bad = ~(np.isfinite(positions).all(axis=1) & np.isfinite(headings))
    if bad.any():
        k = int(np.argmax(bad))
        a = agents[k]
        raise ValueError(
            f"agent {a.id!r}: position {list(a.position)} and heading "
            f"{a.heading} must be finite numbers (m, rad)"
        )
    # Pruning radius: R_i, or the polygon's farthest vertex when polygonisation pushes it out;
    # inner radius: a disk around the agent inside both the exact pattern and its polygon.
    radii, inner = _pattern_radii(patterns)
    polygons, vertices, starts = _placed_polygons(patterns, positions, headings)
    pairs = _intersecting_pairs(polygons, positions, radii, inner)
    neighbours = neighbours_of(n, (pairs[:, 0], pairs[:, 1]))
    return PlacedPatterns(patterns, positions, headings, polygons, radii, pairs, neighbours, vertices, starts)


def _pattern_radii(patterns: list[SensingPattern]) -> tuple[np.ndarray, np.ndarray]:
    """(outer, inner) radii per agent (m), from each pattern's cached pruning_radii."""
    radii = np.array([p.pruning_radii for p in patterns], dtype=float).reshape(-1, 2)
    return radii[:, 0], radii[:, 1]


def anisotropic_cells(
    region: "Region", agents: Sequence[Agent], method: str = "auto"
) -> tuple[list[BaseGeometry], BaseGeometry]:
    """(W_i list, W_c) of (24) in the floor frame. W_i may be empty or a MultiPolygon.

    method: "walk" (walk the pattern boundaries in numpy, common.coverage.arrangement),
    "arrangement" (node all pattern boundaries with GEOS once, classify the faces by how many
    patterns cover them), "overlay" (clip each pattern by its neighbours) or "auto" (the walk,
    and where the poses are not in general position the GEOS arrangement)."""
    placed = place_patterns(agents)
    cells, common, _ = _cells_and_common(region, placed, method)
    return list(cells), common


_METHODS = ("auto", "walk", "overlay", "arrangement")


def _cells_and_common(region: "Region", placed: PlacedPatterns,
                      method: str = "auto") -> tuple[np.ndarray, BaseGeometry, np.ndarray | None]:
    """(W_i, W_c, areas (n + 1,) of W_i and W_c or None when not at hand)."""
    if method not in _METHODS:
        raise ValueError(f"method must be one of {', '.join(repr(m) for m in _METHODS)}, got {method!r}")
    if len(placed.patterns) == 0:
        return np.empty(0, dtype=object), Polygon(), np.zeros(1)
    if method in ("auto", "walk"):
        walked = walk_cells(placed.vertices, placed.starts, np.asarray(region.vertices, dtype=float),
                            _reaches_boundary(region, placed), placed.pairs, _frames(placed))
        if walked is not None:
            return walked
        if method == "walk":
            raise ValueError("walk: the patterns are not in general position (use 'auto')")
    if method in ("auto", "arrangement"):
        try:
            return (*_arrangement(region.polygon, placed), None)
        except (shapely.errors.GEOSException, ValueError):
            pass  # fall back to the overlays, which retry on a precision grid
    return _cells(region, placed), _common_region(region.polygon, placed), None


def _frames(placed: PlacedPatterns) -> Frames:
    shape = _shape_table(placed.patterns)
    return Frames(placed.positions, np.cos(placed.headings), np.sin(placed.headings), *shape)


_SHAPE_CACHE: dict[tuple[int, ...], tuple[list[SensingPattern], tuple]] = {}


def _shape_table(patterns: list[SensingPattern]) -> tuple:
    """(ellipse (n,), offset (n, 2), scale (n, 2), band (n, 2)) for Frames, cached per team."""
    key = tuple(id(p) for p in patterns)
    hit = _SHAPE_CACHE.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], patterns)):
        return hit[1]
    n = len(patterns)
    ell = np.zeros(n, dtype=bool)
    off = np.zeros((n, 2))
    scale = np.ones((n, 2))
    band = np.empty((n, 2))
    for i, p in enumerate(patterns):
        # the polygon Ellipse._body_vertices builds: vertex k at offset + s (a, b)·(cos, sin)(2πk/res)
        if isinstance(p, Ellipse) and type(p)._body_vertices is Ellipse._body_vertices:
            res = p.resolution
            s = math.sqrt(2 * math.pi / (res * math.sin(2 * math.pi / res)))
            ell[i] = True
            off[i] = p.offset
            scale[i] = 1.0 / p.a, 1.0 / p.b
            band[i] = s * math.cos(math.pi / res), s
        else:
            outer, inner = p.pruning_radii
            band[i] = inner, outer
    table = (ell, off, scale, band)
    if len(_SHAPE_CACHE) > 8:
        _SHAPE_CACHE.clear()
    _SHAPE_CACHE[key] = (list(patterns), table)
    return table


def _reaches_boundary(region: "Region", placed: PlacedPatterns) -> np.ndarray:
    """(n,) bool: S_i may leave Ω; the others lie strictly inside it (q_i deeper than R_i, Ω convex)."""
    normals, offsets = region.halfplanes
    depth = -(placed.positions @ normals.T - offsets).max(axis=1)
    return depth <= placed.radii * (1 + 1e-9)


def _arrangement(omega_poly: Polygon, placed: PlacedPatterns) -> tuple[np.ndarray, BaseGeometry]:
    """W_i and W_c from one planar arrangement of all boundaries (∂S_i and ∂Ω).

    Every face of the arrangement is covered by a fixed set of patterns; a face inside Ω covered
    by exactly one S_i belongs to W_i, by two or more to W_c. Faces of one W_i never share an
    edge (crossing any edge changes the cover), so they form a valid MultiPolygon; the W_c faces
    form an exact coverage and are merged by coverage union."""
    n = len(placed.patterns)
    cells = np.full(n, _EMPTY, dtype=object)
    if n == 0:
        return cells, Polygon()
    lines = np.append(shapely.get_exterior_ring(placed.polygons), omega_poly.exterior)
    noded = shapely.union_all(lines)
    faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
    if len(faces) == 0:
        return cells, Polygon()
    faces = faces[shapely.area(faces) > 0]
    pts = shapely.point_on_surface(faces)
    inside = shapely.contains_xy(omega_poly, shapely.get_x(pts), shapely.get_y(pts))
    tree = shapely.STRtree(placed.polygons)
    fi, si = tree.query(pts, predicate="within")
    count = np.bincount(fi, minlength=len(faces))
    common_faces = faces[(count >= 2) & inside]
    common = shapely.coverage_union_all(common_faces) if len(common_faces) else Polygon()
    single = ((count == 1) & inside)[fi]
    face_idx, owner = fi[single], si[single]
    order = np.argsort(owner, kind="stable")
    face_idx, owner = face_idx[order], owner[order]
    bounds = np.flatnonzero(np.diff(owner)) + 1
    for group, who in zip(np.split(face_idx, bounds), owner[np.r_[0, bounds]] if len(owner) else []):
        cells[who] = faces[group[0]] if len(group) == 1 else shapely.MultiPolygon(list(faces[group]))
    return cells, common


def anisotropic_objective(region: "Region", agents: Sequence[Agent], density: Density = UNIFORM) -> float:
    """H (25) computed directly as ∫_{Ω ∩ ∪S_i} φ (independent of the cells; for checks)."""
    if len(agents) == 0:
        return 0.0
    placed = place_patterns(agents)
    covered = _safe_binary(shapely.intersection, shapely.union_all(placed.polygons), region.polygon)
    return float(density.mass(covered))


def anisotropic_laws(
    region: "Region", agents: Sequence[Agent], density: Density = UNIFORM, placed: PlacedPatterns | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Raw laws (26), (27) with the agents' gains: u (n, 2) m/s and ω (n,) rad/s."""
    if placed is None:
        placed = place_patterns(agents)
    grad_q, grad_theta = _batch_gradients(region, placed, density)
    _poke_corrections(region, placed, density, grad_q, grad_theta)
    gain = np.array([float(a.gain) for a in agents])
    rotation_gain = np.array([float(a.rotation_gain) for a in agents])
    return gain[:, None] * grad_q, rotation_gain * grad_theta


def anisotropic_gradients_reference(
    region: "Region", agents: Sequence[Agent], density: Density = UNIFORM
) -> tuple[np.ndarray, np.ndarray]:
    """∂H/∂q_i (n,2) and ∂H/∂θ_i (n,) one agent at a time (no gains): the plain version the
    vectorised laws are checked against."""
    placed = place_patterns(agents)
    normals, offsets = region.halfplanes
    n = len(agents)
    gq, gt = np.zeros((n, 2)), np.zeros(n)
    for i in range(n):
        gq[i], gt[i] = _boundary_gradient(i, placed, normals, offsets, density)
    _poke_corrections(region, placed, density, gq, gt)
    return gq, gt


def anisotropic_state(region: "Region", agents: Sequence[Agent], density: Density = UNIFORM) -> CoverageState:
    """Cells W_i and W_c (24), laws (26)(27) and H (25), H_r, H_a (8) as a CoverageState."""
    n = len(agents)
    placed = place_patterns(agents)
    cells, common, areas = _cells_and_common(region, placed)
    uniform_value = getattr(density, "value", None) if density.is_uniform else None
    if areas is not None and uniform_value is not None:
        masses = uniform_value * areas       # the walk's shoelace areas: no second pass
    else:
        masses = np.asarray(density.mass_many([*cells, common]), dtype=float)   # one quadrature pass
    cell_mass = masses[:n]
    H = float(cell_mass.sum()) + float(masses[n])
    u, omega = anisotropic_laws(region, agents, density, placed)
    return CoverageState(
        scheme="anisotropic",
        cells=list(cells),
        full_cells=None,
        common_region=common,
        cell_mass=np.asarray(cell_mass, dtype=float),
        u=u,
        omega=omega,
        H=H,
        Hr=coverage_ratio(H, region, density),
        Ha=area_efficiency(H, agents, "anisotropic"),
        neighbours=placed.neighbours,
    )


# ---------------------------------------------------------------------------------------
# Geometry (vectorised shapely 2).

def _rotations(headings: np.ndarray) -> np.ndarray:
    c, s = np.cos(headings), np.sin(headings)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)


def _placed_polygons(patterns: list[SensingPattern], positions: np.ndarray,
                     headings: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(polygons (n,), their vertices (T, 2) concatenated, offsets (n + 1,))."""
    n = len(patterns)
    if n == 0:
        return np.empty(0, dtype=object), np.zeros((0, 2)), np.zeros(1, dtype=np.int64)
    rots = _rotations(headings)
    counts = np.array([len(p.body_vertices) for p in patterns])
    offsets = np.concatenate([[0], np.cumsum(counts)])
    coords = np.empty((int(offsets[-1]), 2))
    # Agents whose polygons have the same vertex count are placed in one batched matmul
    # (eq. 20: q_i + R(θ_i) S_i^b); the stacked body vertices are cached per team.
    for m in np.unique(counts):
        idx = np.nonzero(counts == m)[0]
        body = _stacked_bodies([patterns[i] for i in idx])                    # (k, m, 2)
        placed = body @ np.swapaxes(rots[idx], 1, 2) + positions[idx][:, None, :]
        rows = offsets[idx][:, None] + np.arange(m)[None, :]
        coords[rows.ravel()] = placed.reshape(-1, 2)
    # shapely.linearrings with indices closes each ring itself.
    lr = shapely.linearrings(coords, indices=np.repeat(np.arange(n), counts))
    return shapely.polygons(lr), coords, offsets.astype(np.int64)


_BODY_CACHE: dict[tuple[int, ...], tuple[list[SensingPattern], np.ndarray]] = {}


def _stacked_bodies(patterns: list[SensingPattern]) -> np.ndarray:
    key = tuple(id(p) for p in patterns)
    hit = _BODY_CACHE.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], patterns)):
        return hit[1]
    first = patterns[0]
    if all(p is first for p in patterns):
        stacked = np.broadcast_to(first.body_vertices, (len(patterns), *first.body_vertices.shape))
    else:
        stacked = np.stack([p.body_vertices for p in patterns])
    if len(_BODY_CACHE) > 8:
        _BODY_CACHE.clear()
    _BODY_CACHE[key] = (list(patterns), stacked)
    return stacked


def _intersecting_pairs(polygons: np.ndarray, positions: np.ndarray, radii: np.ndarray, inner: np.ndarray) -> np.ndarray:
    if len(polygons) < 2:
        return np.zeros((0, 2), dtype=int)
    tree = shapely.STRtree(polygons)
    a, b = tree.query(polygons)            # envelopes overlap
    keep = a < b
    a, b = a[keep], b[keep]
    d = np.hypot(*(positions[a] - positions[b]).T)
    keep = d < radii[a] + radii[b]         # necessary for S_i ∩ S_j ≠ ∅
    a, b = a[keep], b[keep]
    # Inner disks overlapping: certainly intersecting. Only the rest needs the exact test.
    unsure = np.nonzero(d[keep] >= inner[a] + inner[b])[0]
    if len(unsure):
        hit = np.ones(len(a), dtype=bool)
        hit[unsure] = shapely.intersects(polygons[a[unsure]], polygons[b[unsure]])
        a, b = a[hit], b[hit]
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


def _cells(region: "Region", placed: PlacedPatterns) -> np.ndarray:
    """W_i = (Ω ∩ S_i) minus each neighbour's S_j, one vectorised round per neighbour rank."""
    n = len(placed.patterns)
    if n == 0:
        return np.empty(0, dtype=object)
    cells = placed.polygons.copy()
    # Only patterns that reach ∂Ω need clipping: S_i ⊂ Ω when q_i is R_i deep inside (Ω convex).
    normals, offsets = region.halfplanes
    depth = -(placed.positions @ normals.T - offsets).max(axis=1)
    reach = np.nonzero(depth <= placed.radii * (1 + 1e-9))[0]
    if len(reach):
        cells[reach] = _safe_binary(shapely.intersection, placed.polygons[reach], region.polygon)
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
    try:
        # Lenses of far-apart clusters never overlap: union each connected subset on its own.
        union = shapely.disjoint_subset_union_all(lenses)
    except (shapely.errors.GEOSException, AttributeError):
        union = shapely.union_all(lenses, grid_size=1e-9)
    return _safe_binary(shapely.intersection, union, omega_poly)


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
    chord: np.ndarray     # (m,) |ends[k+1] − ends[k]| (m)


_INTERVAL_CACHE: dict[int, tuple[SensingPattern, _Intervals]] = {}


def _intervals(pattern: SensingPattern) -> _Intervals:
    hit = _INTERVAL_CACHE.get(id(pattern))
    if hit is not None and hit[0] is pattern:
        return hit[1]
    t0 = np.asarray(pattern.knots, dtype=float)
    dt = np.diff(np.append(t0, 1.0 + t0[0]))
    ends = pattern.boundary_param(t0)[0]
    mp, mn, ms = pattern.boundary_param(t0 + dt / 2)
    iv = _Intervals(t0, dt, ends, mp, mn, ms * dt, np.linalg.norm(np.roll(ends, -1, axis=0) - ends, axis=1))
    if len(_INTERVAL_CACHE) > 4096:
        _INTERVAL_CACHE.clear()
    _INTERVAL_CACHE[id(pattern)] = (pattern, iv)
    return iv


def _free_parts(f0: np.ndarray, f1: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """f0, f1 (C, m): free-ness of each constraint at each interval's start and end (> 0 free);
    without f1 the intervals close the boundary, so each ends where the next starts.

    Returns (lo, hi) (m,) fractions of each interval that are free of every constraint,
    the crossing of each sign change located by linear interpolation."""
    if f1 is None:
        f1 = np.roll(f0, -1, axis=1)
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


def _arc_contributions(
    i: int, placed: PlacedPatterns, normals: np.ndarray, offsets: np.ndarray, density: Density,
    t_start: np.ndarray, t_end: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per parameter interval [t_start, t_end] of ∂S_i: its contributions to ∂H/∂q_i (k, 2) and
    ∂H/∂θ_i (k,), and its free fraction (k,), with the same arithmetic as the full sweep (free
    part by level interpolation, midpoint rule on the free part)."""
    pattern = placed.patterns[i]
    q = placed.positions[i]
    rot = _rotations(placed.headings[i : i + 1])[0]
    k = len(t_start)
    p0 = pattern.boundary_param(t_start)[0] @ rot.T + q
    p1 = pattern.boundary_param(t_end)[0] @ rot.T + q
    both = np.concatenate([p0, p1])
    nb = placed.neighbours[i]
    f = np.empty((1 + len(nb), 2 * k))
    f[0] = -(both @ normals.T - offsets).max(axis=1) - _BLOCK_EPS
    for r, j in enumerate(nb):
        rot_j = _rotations(placed.headings[j : j + 1])[0]
        f[1 + r] = placed.patterns[j].level((both - placed.positions[j]) @ rot_j) - _BLOCK_EPS
    lo, hi = _free_parts(f[:, :k], f[:, k:])
    frac = np.clip(hi - lo, 0.0, 1.0)
    cq, ct = np.zeros((k, 2)), np.zeros(k)
    use = frac > 0
    if use.any():
        dt = (t_end - t_start)[use]
        t = t_start[use] + dt * (lo[use] + hi[use]) / 2
        pts_b, nrm_b, spd = pattern.boundary_param(t)
        wphi = spd * dt * frac[use] * density(pts_b @ rot.T + q)
        cq[use] = (wphi[:, None] * nrm_b) @ rot.T
        ct[use] = wphi * (pts_b[:, 0] * nrm_b[:, 1] - pts_b[:, 1] * nrm_b[:, 0])
    return cq, ct, frac


# Sub-intervals per interval where a corner may poke through the sampled boundary.
_POKE_REFINE = 64


def _poke_corrections(
    region: "Region", placed: PlacedPatterns, density: Density, grad_q: np.ndarray, grad_theta: np.ndarray
) -> None:
    """Re-integrate, finely, the intervals of ∂S_i near a corner of a neighbour's polygon or of Ω.

    A corner can poke across ∂S_i between two samples (both free, middle blocked, or the other
    way round for a corner of Ω) and a level function has a kink there, so linear interpolation
    would be first-order only. Those few intervals are split into _POKE_REFINE parts and, unless
    they are plainly free (or blocked) at both resolutions, the coarse contribution is replaced
    by the fine one. Smooth patterns away from corners need no correction."""
    normals, offsets = region.halfplanes
    region_vertices = np.asarray(region.vertices, dtype=float)
    depth = -(placed.positions @ normals.T - offsets).max(axis=1)
    reach = depth <= placed.radii * (1 + 1e-9)
    has_poly = np.array([p.kind == "polygon" for p in placed.patterns], dtype=bool)
    sub = np.arange(_POKE_REFINE) / _POKE_REFINE
    for i, pattern in enumerate(placed.patterns):
        poly_nb = [j for j in placed.neighbours[i] if has_poly[j]]
        if not (reach[i] or poly_nb):
            continue
        corners = [placed.patterns[j].body_vertices @ rotation(placed.headings[j]).T + placed.positions[j]
                   for j in poly_nb]
        if reach[i]:
            corners.append(region_vertices)
        iv = _intervals(pattern)
        body = ((corners[0] if len(corners) == 1 else np.concatenate(corners)) - placed.positions[i]) @ rotation(
            placed.headings[i])                                                    # corners in i's frame
        diff = body[:, None, :] - iv.mid_pts[None, :, :]
        d2 = np.einsum("cmk,cmk->cm", diff, diff)                                  # (corners, m)
        k = np.argmin(d2, axis=1)
        near = d2[np.arange(len(k)), k] < (3.0 * iv.chord[k]) ** 2
        if not near.any():
            continue
        m = len(iv.t0)
        ks = np.unique(np.concatenate([(k[near] + off) % m for off in (-1, 0, 1)]))
        t0, dt = iv.t0[ks], iv.dt[ks]
        fs = (t0[:, None] + dt[:, None] * sub[None, :]).ravel()
        fe = fs + np.repeat(dt / _POKE_REFINE, _POKE_REFINE)
        # One evaluation for the coarse intervals and their fine parts together.
        cq, ct, frac = _arc_contributions(i, placed, normals, offsets, density,
                                          np.concatenate([t0, fs]), np.concatenate([t0 + dt, fe]))
        nk = len(ks)
        fine_frac = frac[nk:].reshape(nk, -1)
        plain = ((frac[:nk] >= 1.0) & (fine_frac >= 1.0).all(axis=1)) | ((frac[:nk] <= 0.0) & (fine_frac <= 0.0).all(axis=1))
        redo = ~plain
        if not redo.any():
            continue
        fine_q = cq[nk:].reshape(nk, -1, 2)[redo].sum(axis=(0, 1))
        fine_t = ct[nk:].reshape(nk, -1)[redo].sum()
        grad_q[i] += fine_q - cq[:nk][redo].sum(axis=0)
        grad_theta[i] += fine_t - ct[:nk][redo].sum()


@dataclass(frozen=True)
class _Table:
    """Body-frame boundary data of distinct patterns with the same interval count m, stacked."""

    t0: np.ndarray        # (U, m)
    dt: np.ndarray        # (U, m)
    ends: np.ndarray      # (U, m, 2)
    mid_pts: np.ndarray   # (U, m, 2)
    mid_nrm: np.ndarray   # (U, m, 2)
    mid_w: np.ndarray     # (U, m)


_TABLE_CACHE: dict[tuple[int, ...], tuple[list[SensingPattern], _Table]] = {}


def _table(patterns: list[SensingPattern]) -> _Table:
    key = tuple(id(p) for p in patterns)
    hit = _TABLE_CACHE.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], patterns)):
        return hit[1]
    ivs = [_intervals(p) for p in patterns]
    tab = _Table(*(np.stack([getattr(iv, f) for iv in ivs]) for f in ("t0", "dt", "ends", "mid_pts", "mid_nrm", "mid_w")))
    if len(_TABLE_CACHE) > 8:  # a few teams; each entry can be MBs at n = 1000
        _TABLE_CACHE.clear()
    _TABLE_CACHE[key] = (list(patterns), tab)
    return tab


def _ellipse_params(patterns: list[SensingPattern]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(is_ellipse, a, b, offset (U,2)) of distinct patterns; polygons get is_ellipse False, a = b = 1."""
    is_ell = np.array([isinstance(p, Ellipse) for p in patterns], dtype=bool)
    a = np.array([p.a if isinstance(p, Ellipse) else 1.0 for p in patterns])
    b = np.array([p.b if isinstance(p, Ellipse) else 1.0 for p in patterns])
    off = np.array([p.offset if isinstance(p, Ellipse) else (0.0, 0.0) for p in patterns], dtype=float).reshape(-1, 2)
    return is_ell, a, b, off


def _batch_gradients(region: "Region", placed: PlacedPatterns, density: Density) -> tuple[np.ndarray, np.ndarray]:
    """All agents' (∂H/∂q_i, ∂H/∂θ_i) at once; the same arithmetic as _boundary_gradient.

    Agents are grouped by their number of boundary intervals m so each group's boundaries
    stack into (g, m) arrays; every (agent, constraint) pair is a row of free-ness values.
    Only the few intervals where some row changes sign need the crossing arithmetic."""
    n = len(placed.patterns)
    grad_q = np.zeros((n, 2))
    grad_theta = np.zeros(n)
    if n == 0:
        return grad_q, grad_theta
    normals, offsets = region.halfplanes
    rots = _rotations(placed.headings)
    # Distinct patterns (agents usually share a few) and each agent's index among them.
    index: dict[int, int] = {}
    distinct: list[SensingPattern] = []
    pid = np.empty(n, dtype=int)
    for i, p in enumerate(placed.patterns):
        k = index.get(id(p))
        if k is None:
            k = index[id(p)] = len(distinct)
            distinct.append(p)
        pid[i] = k
    is_ell_u, a_u, b_u, off_u = _ellipse_params(distinct)
    m_u = np.array([len(p.knots) for p in distinct])
    sizes = m_u[pid]
    if len(placed.pairs):
        own = np.concatenate([placed.pairs[:, 0], placed.pairs[:, 1]])
        oth = np.concatenate([placed.pairs[:, 1], placed.pairs[:, 0]])
    else:
        own = oth = np.zeros(0, dtype=int)
    uniform_value = getattr(density, "value", None) if density.is_uniform else None
    for m in np.unique(sizes):
        members = np.nonzero(sizes == m)[0]
        group_u = np.nonzero(m_u == m)[0]
        local_u = np.full(len(distinct), -1)
        local_u[group_u] = np.arange(len(group_u))
        tab = _table([distinct[k] for k in group_u])
        lp = local_u[pid[members]]                       # each member's row in the table
        g = len(members)
        slot = np.full(n, -1)
        slot[members] = np.arange(g)
        R = rots[members]
        q = placed.positions[members]
        ends = tab.ends[lp] @ np.swapaxes(R, 1, 2) + q[:, None, :]                      # (g, m, 2)
        # Ω: only patterns that reach ∂Ω need the test; the rest are free of it everywhere.
        depth = -(q @ normals.T - offsets).max(axis=1)
        reach = np.nonzero(depth <= placed.radii[members] * (1 + 1e-9))[0]
        f_region = np.full((g, m), np.inf)
        if len(reach):
            f_region[reach] = -(ends[reach] @ normals.T - offsets).max(axis=2) - _BLOCK_EPS  # (g, m)
        sel = slot[own] >= 0
        p_own, p_oth = slot[own[sel]], oth[sel]
        order = np.argsort(p_own, kind="stable")
        p_own, p_oth = p_own[order], p_oth[order]
        f_nb = np.empty((len(p_own), m))
        if len(p_own):
            u_oth = pid[p_oth]
            _fill_levels(f_nb, ends, p_own, p_oth, placed, is_ell_u[u_oth], a_u[u_oth], b_u[u_oth], off_u[u_oth])
            f_nb -= _BLOCK_EPS
        # Rows sorted by owner: agent k's rows are its region row, then its neighbour rows.
        counts = np.bincount(p_own, minlength=g) + 1
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rows = np.empty((g + len(p_own), m))
        rows[starts] = f_region
        nb_row = np.ones(len(rows), dtype=bool)
        nb_row[starts] = False
        rows[nb_row] = f_nb
        row_owner = np.repeat(np.arange(g), counts)
        blocked = rows <= 0.0
        blocked_next = np.roll(blocked, -1, axis=1)
        change = blocked != blocked_next
        dead = np.logical_or.reduceat(blocked & blocked_next, starts, axis=0)   # a row blocks the whole interval
        changing = np.logical_or.reduceat(change, starts, axis=0)
        full = ~dead & ~changing
        part = ~dead & changing
        lo = np.zeros((g, m))
        hi = np.where(full | part, 1.0, 0.0)
        if part.any():
            r, k = np.nonzero(change)
            o = row_owner[r]
            keep = part[o, k]
            r, k, o = r[keep], k[keep], o[keep]
            f0 = rows[r, k]
            f1 = rows[r, (k + 1) % m]
            s = np.clip(f0 / (f0 - f1), 0.0, 1.0)
            start_free = f0 > 0.0
            flat = o * m + k
            np.maximum.at(lo.reshape(-1), flat[~start_free], s[~start_free])
            np.minimum.at(hi.reshape(-1), flat[start_free], s[start_free])
        frac = np.clip(hi - lo, 0.0, None)
        use = frac > 0.0
        if not use.any():
            continue
        pts_b = tab.mid_pts[lp]
        nrm_b = tab.mid_nrm[lp]
        w = np.where(full, tab.mid_w[lp], 0.0)
        partial = use & ~full
        if partial.any():
            gi, ki = np.nonzero(partial)
            t = tab.t0[lp[gi], ki] + tab.dt[lp[gi], ki] * (lo[gi, ki] + hi[gi, ki]) / 2
            u_g = pid[members[gi]]
            e = is_ell_u[u_g]
            if e.any():
                a, b, off = a_u[u_g[e]], b_u[u_g[e]], off_u[u_g[e]]
                ang = 2 * math.pi * t[e]
                cs, sn = np.cos(ang), np.sin(ang)
                gnorm = np.hypot(b * cs, a * sn)   # as Ellipse.boundary_param
                pts_b[gi[e], ki[e]] = np.stack([off[:, 0] + a * cs, off[:, 1] + b * sn], axis=1)
                nrm_b[gi[e], ki[e]] = np.stack([b * cs, a * sn], axis=1) / gnorm[:, None]
                w[gi[e], ki[e]] = 2 * math.pi * gnorm * tab.dt[lp[gi[e]], ki[e]] * frac[gi[e], ki[e]]
            for local in np.unique(gi[~e]):
                sel_p = (gi == local) & ~e
                p, nrm, spd = placed.patterns[members[local]].boundary_param(t[sel_p])
                ks = ki[sel_p]
                pts_b[local, ks] = p
                nrm_b[local, ks] = nrm
                w[local, ks] = spd * tab.dt[lp[local], ks] * frac[local, ks]
        if uniform_value is not None:
            wphi = w * uniform_value
        else:
            gi, ki = np.nonzero(use)
            floor_pts = np.einsum("kij,kj->ki", R[gi], pts_b[gi, ki]) + q[gi]
            wphi = np.zeros_like(w)
            wphi[gi, ki] = w[gi, ki] * density(floor_pts)
        body_grad = np.einsum("gm,gmk->gk", wphi, nrm_b)
        grad_q[members] = np.einsum("gij,gj->gi", R, body_grad)
        cross = pts_b[..., 0] * nrm_b[..., 1] - pts_b[..., 1] * nrm_b[..., 0]
        grad_theta[members] = np.einsum("gm,gm->g", wphi, cross)
    return grad_q, grad_theta


def _fill_levels(out, ends, own, oth, placed: PlacedPatterns, is_ell, a, b, off) -> None:
    """out[r] = level of agent oth[r]'s pattern at agent own[r]'s boundary points ends[own[r]].

    Ellipses and disks in one vectorised pass, in Ellipse.level's own order of operations on
    R_j^T (p − q_j): near-coincident boundaries make the crossings ill-conditioned, and the
    same rounding keeps these laws equal to anisotropic_gradients_reference there too."""
    ell = np.nonzero(is_ell)[0]
    if len(ell):
        js = oth[ell]
        rj = _rotations(placed.headings[js])                                   # (D, 2, 2)
        body = (ends[own[ell]] - placed.positions[js][:, None, :]) @ rj        # R_j^T (p − q_j), row-wise
        u = (body[..., 0] - off[ell, 0][:, None]) / a[ell][:, None]
        v = (body[..., 1] - off[ell, 1][:, None]) / b[ell][:, None]
        out[ell] = u * u + v * v - 1.0
    for r in np.nonzero(~is_ell)[0]:
        j = oth[r]
        body = (ends[own[r]] - placed.positions[j]) @ _rotations(placed.headings[j : j + 1])[0]
        out[r] = placed.patterns[j].level(body)
