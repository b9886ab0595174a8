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
parameter intervals (body frame, tabulated once per team in TeamTable). For every constraint (Ω and each neighbour j)
the smooth level function is evaluated at the interval ends; where it changes sign the crossing
is located by linear interpolation (error O(h²)), so each interval's free part is an exact
sub-interval [lo, hi] and is integrated by the midpoint rule with the exact normal there.
Corners (of a neighbour's polygon, or of Ω) near ∂S_i can poke across it between two samples
and put a kink in a level function; the few intervals next to such a corner that are not
plainly free or blocked are re-integrated with 64 sub-intervals (tested against FD gradients).
Only neighbours (patterns that intersect S_i) are consulted, so one agent's cost depends on
its neighbours, not on n; neighbour pairs come from a bucket grid pruned by ‖q_i − q_j‖ < R_i + R_j,
then an exact test on the polygons (inner disks overlapping; else their edges cross — exact
numpy edge tests, common.coverage.arrangement — or one contains the other; GEOS only for
polygons that touch). All agents' boundary integrals are evaluated in one vectorised pass over
(agent, neighbour) rows (`anisotropic_gradients_reference` is the plain per-agent version it is
tested against; both rotate with the same component-wise helpers, so they round alike).

Cells use polygonised patterns (`SensingPattern.placed`): by default the pattern boundaries are
walked in numpy (common.coverage.arrangement: the crossings found for the neighbour test, the
cover of each arc between crossings, the arcs linked into rings); where the poses are not in
general position (touching or collinear edges, coincident patterns) one GEOS arrangement of all
boundaries is built and its faces are classified by how many patterns cover them (1 -> W_i,
≥ 2 -> W_c); if GEOS fails, each Ω ∩ S_i is clipped by its neighbours (overlay).

Everything that depends on the team's patterns but not on the poses (pruning radii, stacked
body vertices, the crossing search's frames, the boundary intervals) is one immutable
TeamTable, valid for exactly those pattern objects in that order; callers may build it once
(team_table) and pass it in, otherwise it comes from a small lru_cache keyed by the patterns.
The module keeps no other state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import TYPE_CHECKING, Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from common.coverage.density import UNIFORM, Density
from common.coverage.arrangement import Crossings, Frames, _inside, _rings as _rings_of, pattern_crossings, \
    restrict_crossings, walk_cells
from common.coverage.metrics import area_efficiency, coverage_ratio
from common.coverage.neighbours import neighbour_pairs, neighbours_of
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


@dataclass(frozen=True, eq=False)
class TeamTable:
    """What the cells and the laws need about a team's sensing patterns that does not depend
    on the poses, in the agents' order: built once per team, not per step (team_table).

    Valid for exactly these pattern objects in this order (patterns are immutable): another
    pattern object for an agent, another order or another team size needs another table.
    Poses, the region, the density and the gains never enter it. Arrays are read-only."""

    patterns: tuple[SensingPattern, ...]
    radii: np.ndarray          # (n,) pruning radius R_i (m): at least the polygon's farthest vertex
    inner: np.ndarray          # (n,) a disk about the agent inside both the pattern and its polygon (m)
    starts: np.ndarray         # (n + 1,) int64: polygon i's vertices are [starts[i], starts[i + 1])
    bodies: tuple              # per vertex count: (agents (k,), body vertices (k, m, 2), their rows (k, m))
    ellipse: np.ndarray        # (n,) bool: the polygon is Ellipse's regular one (Frames)
    shape_offset: np.ndarray   # (n, 2) Frames.offset
    scale: np.ndarray          # (n, 2) Frames.scale
    band: np.ndarray           # (n, 2) Frames.band
    edge_chord: np.ndarray     # (n,) the polygon's longest edge (m)
    intervals: tuple           # (n,) each pattern's _Intervals (shared by agents with one pattern)
    groups: tuple              # per interval count m: (members (g,), row of each in table (g,), _Table,
                               #   the members' ends (g, m, 2), w_nrm (g, m, 2), w_cross (g, m))
    is_ell: np.ndarray         # (n,) Ellipse (and Disk) level functions: vectorised
    is_polygon: np.ndarray     # (n,) polygon patterns (corners that can poke through)
    a: np.ndarray              # (n,) semi-axes (1 for other patterns)
    b: np.ndarray
    off: np.ndarray            # (n, 2) ellipse centre, body frame
    max_chord: np.ndarray      # (n,) longest interval chord (m)


def team_table(patterns: Sequence[SensingPattern]) -> TeamTable:
    """The TeamTable of these patterns (agent order), from a small cache keyed by the pattern
    objects themselves (identity: patterns are immutable; the cache holds them, so a key cannot
    be reused by another object). Callers that keep their team may build it once and pass it
    to place_patterns / anisotropic_state instead."""
    return _team_table(tuple(patterns))


@lru_cache(maxsize=8)   # a few teams; an entry can be MBs at n = 1000
def _team_table(patterns: tuple[SensingPattern, ...]) -> TeamTable:
    n = len(patterns)
    index: dict[int, int] = {}
    distinct: list[SensingPattern] = []
    pid = np.empty(n, dtype=np.int64)
    for i, p in enumerate(patterns):
        k = index.get(id(p))
        if k is None:
            k = index[id(p)] = len(distinct)
            distinct.append(p)
        pid[i] = k
    radii = np.array([p.pruning_radii for p in distinct], dtype=float).reshape(-1, 2)[pid]
    # Polygons, grouped by vertex count for one batched placement each.
    counts = np.array([len(p.body_vertices) for p in distinct], dtype=np.int64)[pid]
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    bodies = []
    for m in np.unique(counts):
        idx = np.nonzero(counts == m)[0]
        body = np.stack([distinct[k].body_vertices for k in pid[idx]]) if len(index) > 1 else \
            np.broadcast_to(distinct[0].body_vertices, (len(idx), int(m), 2))
        bodies.append((idx, body, starts[idx][:, None] + np.arange(m)[None, :]))
    # Frames: the annulus each polygon's boundary lies in (common.coverage.arrangement).
    ell_u = np.zeros(len(distinct), dtype=bool)
    soff_u = np.zeros((len(distinct), 2))
    scale_u = np.ones((len(distinct), 2))
    band_u = np.empty((len(distinct), 2))
    for k, p in enumerate(distinct):
        # the polygon Ellipse._body_vertices builds: vertex k at offset + s (a, b)·(cos, sin)(2πk/res)
        if isinstance(p, Ellipse) and type(p)._body_vertices is Ellipse._body_vertices:
            res = p.resolution
            sc = math.sqrt(2 * math.pi / (res * math.sin(2 * math.pi / res)))
            ell_u[k] = True
            soff_u[k] = p.offset
            scale_u[k] = 1.0 / p.a, 1.0 / p.b
            band_u[k] = sc * math.cos(math.pi / res), sc
        else:
            outer, inner = p.pruning_radii
            band_u[k] = inner, outer
    edge_chord_u = np.array([float(np.hypot(*(np.roll(v, -1, axis=0) - v).T).max())
                             for v in (p.body_vertices for p in distinct)])
    # The laws: boundary intervals, stacked per interval count.
    ivs = [_intervals(p) for p in distinct]
    m_u = np.array([len(iv.t0) for iv in ivs], dtype=np.int64)
    groups = []
    for m in np.unique(m_u):
        group_u = np.nonzero(m_u == m)[0]
        local_u = np.full(len(distinct), -1)
        local_u[group_u] = np.arange(len(group_u))
        members = np.nonzero(m_u[pid] == m)[0]
        lp = local_u[pid[members]]
        tab = _table([ivs[k] for k in group_u])
        # the members' rows, gathered once (one shared pattern: a broadcast view, no copy)
        rows = tuple(np.broadcast_to(x[0], (len(members), *x.shape[1:])) if len(group_u) == 1 else x[lp]
                     for x in (tab.ends, tab.w_nrm, tab.w_cross))
        groups.append((members, lp, tab, *rows))
    is_ell_u = np.array([isinstance(p, Ellipse) for p in distinct], dtype=bool)
    a_u = np.array([p.a if isinstance(p, Ellipse) else 1.0 for p in distinct])
    b_u = np.array([p.b if isinstance(p, Ellipse) else 1.0 for p in distinct])
    off_u = np.array([p.offset if isinstance(p, Ellipse) else (0.0, 0.0) for p in distinct], dtype=float).reshape(-1, 2)
    table = TeamTable(
        patterns=patterns, radii=radii[:, 0], inner=radii[:, 1], starts=starts, bodies=tuple(bodies),
        ellipse=ell_u[pid], shape_offset=soff_u[pid], scale=scale_u[pid], band=band_u[pid],
        edge_chord=edge_chord_u[pid], intervals=tuple(ivs[k] for k in pid), groups=tuple(groups),
        is_ell=is_ell_u[pid], is_polygon=np.array([p.kind == "polygon" for p in distinct], dtype=bool)[pid],
        a=a_u[pid], b=b_u[pid], off=off_u[pid], max_chord=np.array([float(iv.chord.max()) for iv in ivs])[pid])
    frozen = [getattr(table, f) for f in ("radii", "inner", "starts", "ellipse", "shape_offset", "scale", "band",
                                          "edge_chord", "is_ell", "is_polygon", "a", "b", "off", "max_chord")]
    frozen += [x for entry in (*bodies, *groups) for x in entry if isinstance(x, np.ndarray)]
    frozen += [getattr(x, f) for x in (*ivs, *(g[2] for g in groups)) for f in x.__dataclass_fields__]
    for x in frozen:
        if x.flags.writeable:
            x.setflags(write=False)
    return table


@dataclass(frozen=True)
class PlacedPatterns:
    """The agents' patterns placed by pose (eq. 20) and their neighbour structure."""

    patterns: list[SensingPattern]
    positions: np.ndarray      # (n, 2) q_i, floor frame (m)
    headings: np.ndarray       # (n,) θ_i (rad)
    cos: np.ndarray            # (n,) cos θ_i, computed once: every path rotates with these
    sin: np.ndarray            # (n,) sin θ_i
    radii: np.ndarray          # (n,) R_i (m), at least the polygon's farthest vertex
    pairs: np.ndarray          # (p, 2) i < j with S_i ∩ S_j ≠ ∅
    neighbours: list[list[int]]
    vertices: np.ndarray       # (T, 2) the polygons' CCW vertices, floor frame, concatenated
    starts: np.ndarray         # (n + 1,) polygon i is vertices[starts[i]:starts[i + 1]]
    crossings: Crossings       # where the pairs' polygon boundaries cross (for the cells' walk)
    frames: Frames             # placements and shapes for the crossing search
    team: "TeamTable"          # the patterns' pose-free tables (team_table)

    @cached_property
    def polygons(self) -> np.ndarray:
        """(n,) object array of shapely Polygons S_i, floor frame (built on first use: the walk
        and the laws work on the vertices)."""
        return _polygons_of(self.vertices, self.starts)


def place_patterns(agents: Sequence[Agent], team: "TeamTable | None" = None) -> PlacedPatterns:
    """Place every agent's pattern and find the intersecting pairs (pruned, then exact).

    team: the agents' patterns' TeamTable (team_table); built (or found in its cache) when None."""
    n = len(agents)
    patterns = [agent_pattern(a) for a in agents]
    if team is None:
        team = team_table(patterns)
    elif len(team.patterns) != n or not all(p is q for p, q in zip(team.patterns, patterns)):
        raise ValueError(f"team: a table of {len(team.patterns)} patterns does not match the {n} agents' "
                         "patterns (build it with team_table of the agents' patterns, in order)")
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
    cos, sin = np.cos(headings), np.sin(headings)
    vertices, starts = _placed_vertices(team, positions, cos, sin)
    frames = Frames(positions, cos, sin, team.ellipse, team.shape_offset, team.scale, team.band, team.edge_chord)
    pairs, crossings = _intersecting_pairs(vertices, starts, positions, team.radii, team.inner, frames)
    neighbours = neighbours_of(n, (pairs[:, 0], pairs[:, 1]))
    return PlacedPatterns(patterns, positions, headings, cos, sin, team.radii, pairs, neighbours, vertices, starts,
                          crossings, frames, team)


def anisotropic_cells(
    region: "Region", agents: Sequence[Agent], method: str = "auto"
) -> tuple[list[BaseGeometry], BaseGeometry]:
    """(W_i list, W_c) of (24) in the floor frame. W_i may be empty or a MultiPolygon.

    method: "walk" (walk the pattern boundaries in numpy, common.coverage.arrangement),
    "arrangement" (node all pattern boundaries with GEOS once, classify the faces by how many
    patterns cover them), "overlay" (clip each pattern by its neighbours) or "auto" (the walk
    from _WALK_FROM agents; where it declines (poses not in general position), or below, the GEOS arrangement
    from _ARRANGEMENT_FROM agents, else the overlay)."""
    placed = place_patterns(agents)
    cells, common, _ = _cells_and_common(region, placed, method)
    return list(cells), common


_METHODS = ("auto", "walk", "overlay", "arrangement")
# From this many agents the walk beats the overlays (below, its fixed cost of ~200 numpy calls
# does not pay: measured 1.3 against 0.7 ms at n = 3, 1.2 against 2.1 ms (GEOS) at n = 8);
# where the walk declines, one GEOS arrangement beats per-pair overlays from 8 agents.
_WALK_FROM = 6
_ARRANGEMENT_FROM = 8


def _cells_and_common(region: "Region", placed: PlacedPatterns, method: str = "auto",
                      reach: np.ndarray | None = None) -> tuple[np.ndarray, BaseGeometry, np.ndarray | None]:
    """(W_i, W_c, areas (n + 1,) of W_i and W_c or None when not at hand); reach: _reaches_boundary."""
    if method not in _METHODS:
        raise ValueError(f"method must be one of {', '.join(repr(m) for m in _METHODS)}, got {method!r}")
    if len(placed.patterns) == 0:
        return np.empty(0, dtype=object), Polygon(), np.zeros(1)
    if method == "walk" or (method == "auto" and len(placed.patterns) >= _WALK_FROM):
        walked = walk_cells(placed.vertices, placed.starts, np.asarray(region.vertices, dtype=float),
                            _reaches_boundary(region, placed) if reach is None else reach, placed.pairs,
                            placed.crossings)
        if walked is not None:
            return walked
        if method == "walk":
            raise ValueError("walk: the patterns are not in general position (use 'auto')")
    if method == "arrangement" or (method == "auto" and len(placed.patterns) >= _ARRANGEMENT_FROM):
        try:
            return (*_arrangement(region.polygon, placed), None)
        except (shapely.errors.GEOSException, ValueError):
            pass  # fall back to the overlays, which retry on a precision grid
    return _cells(region, placed), _common_region(region.polygon, placed), None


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
    return _laws(region, agents, density, placed, _reaches_boundary(region, placed))


def _laws(region: "Region", agents: Sequence[Agent], density: Density, placed: PlacedPatterns,
          reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    grad_q, grad_theta = _batch_gradients(region, placed, density, reach)
    _poke_corrections(region, placed, density, grad_q, grad_theta, reach)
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


def anisotropic_state(region: "Region", agents: Sequence[Agent], density: Density = UNIFORM,
                      team: TeamTable | None = None) -> CoverageState:
    """Cells W_i and W_c (24), laws (26)(27) and H (25), H_r, H_a (8) as a CoverageState.

    team: the agents' patterns' TeamTable, if the caller keeps one (else team_table's cache)."""
    n = len(agents)
    placed = place_patterns(agents, team)
    reach = _reaches_boundary(region, placed)
    cells, common, areas = _cells_and_common(region, placed, reach=reach)
    uniform_value = getattr(density, "value", None) if density.is_uniform else None
    if areas is not None and uniform_value is not None:
        masses = uniform_value * areas       # the walk's shoelace areas: no second pass
    else:
        masses = np.asarray(density.mass_many([*cells, common]), dtype=float)   # one quadrature pass
    cell_mass = masses[:n]
    H = float(cell_mass.sum()) + float(masses[n])
    u, omega = _laws(region, agents, density, placed, reach)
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

def _placed_vertices(team: "TeamTable", positions: np.ndarray, cos: np.ndarray,
                     sin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the polygons' vertices (T, 2) concatenated, floor frame; offsets (n + 1,))."""
    starts = team.starts
    if len(positions) == 0:
        return np.zeros((0, 2)), starts
    coords = np.empty((int(starts[-1]), 2))
    # Agents whose polygons have the same vertex count are placed in one batch (eq. 20:
    # q_i + R(θ_i) S_i^b, component-wise); the stacked body vertices are the team table's.
    for idx, body, rows in team.bodies:
        bx, by = body[..., 0], body[..., 1]
        c, s = cos[idx, None], sin[idx, None]
        xy = coords[rows] if len(team.bodies) > 1 else coords.reshape(len(idx), -1, 2)
        xy[..., 0] = c * bx - s * by + positions[idx, 0:1]
        xy[..., 1] = s * bx + c * by + positions[idx, 1:2]
        if len(team.bodies) > 1:
            coords[rows] = xy
    return coords, starts


def _polygons_of(vertices: np.ndarray, starts: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
    """Shapely Polygons of rings starts[i]:starts[i+1] (all, or those in `which`)."""
    n = len(starts) - 1
    if which is None:
        which = np.arange(n)
    if len(which) == 0:
        return np.empty(0, dtype=object)
    cnt = starts[which + 1] - starts[which]
    idx = np.repeat(starts[which] - (np.cumsum(cnt) - cnt), cnt) + np.arange(int(cnt.sum()))
    # shapely.linearrings with indices closes each ring itself.
    return shapely.polygons(shapely.linearrings(vertices[idx], indices=np.repeat(np.arange(len(which)), cnt)))


def _intersecting_pairs(vertices, starts, positions, radii, inner, frames) -> tuple[np.ndarray, Crossings]:
    """(p, 2) pairs i < j whose polygons intersect (as shapely.intersects), and where they cross.

    Pruned by ‖q_i − q_j‖ < R_i + R_j and by bounding boxes; overlapping inner disks intersect; the rest by the
    polygons' boundary crossings (exact edge tests), a point-in-polygon test when they do not
    cross (one inside the other), and GEOS for the few that touch."""
    n = len(positions)
    empty = np.zeros((0, 2), dtype=int)
    z = np.zeros(0)
    if n < 2:
        return empty, Crossings(z.astype(int), z.astype(int), z, z, z, False)
    a, b = neighbour_pairs(positions, radii)
    # polygons whose bounding boxes are apart are apart
    lo = np.minimum.reduceat(vertices, starts[:-1], axis=0)
    hi = np.maximum.reduceat(vertices, starts[:-1], axis=0)
    box = (lo[a, 0] <= hi[b, 0]) & (lo[b, 0] <= hi[a, 0]) & (lo[a, 1] <= hi[b, 1]) & (lo[b, 1] <= hi[a, 1])
    a, b = a[box], b[box]
    order = np.lexsort((b, a))
    cand = np.stack([a[order], b[order]], axis=1).astype(np.int64)
    if len(cand) == 0:
        return empty, Crossings(z.astype(int), z.astype(int), z, z, z, False)
    crossing, touching, found = pattern_crossings(vertices, starts, cand, frames)
    a, b = cand[:, 0], cand[:, 1]
    d = np.hypot(positions[a, 0] - positions[b, 0], positions[a, 1] - positions[b, 1])
    hit = crossing | (d < inner[a] + inner[b])
    # No crossing: intersecting iff one contains the other (test one vertex of it), which
    # needs its inner disk inside the other: ‖q_a − q_b‖ <= R_b − r_a.
    rest = ~hit & ~touching
    ia = np.nonzero(rest & (d <= (radii[b] - inner[a]) * (1 + 1e-9)))[0]      # a inside b?
    ib = np.nonzero(rest & (d <= (radii[a] - inner[b]) * (1 + 1e-9)))[0]      # b inside a?
    if len(ia) or len(ib):
        _, nxt = _rings_of(starts)
        inside = _inside(np.concatenate([vertices[starts[a[ia]]], vertices[starts[b[ib]]]]),
                         np.concatenate([b[ia], a[ib]]), vertices, nxt, starts, np.diff(starts))
        hit[ia] |= inside[: len(ia)]
        hit[ib] |= inside[len(ia):]
    odd = np.nonzero(touching & ~hit)[0]
    if len(odd):
        ab = np.unique(np.concatenate([a[odd], b[odd]]))
        polys = np.empty(n, dtype=object)
        polys[ab] = _polygons_of(vertices, starts, ab)
        hit[odd] = shapely.intersects(polys[a[odd]], polys[b[odd]])
    return cand[hit].astype(int), restrict_crossings(found, hit)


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


def _intervals(pattern: SensingPattern) -> _Intervals:
    """The pattern's boundary intervals (built once per team, in team_table)."""
    t0 = np.asarray(pattern.knots, dtype=float)
    dt = np.diff(np.append(t0, 1.0 + t0[0]))
    ends = pattern.boundary_param(t0)[0]
    mp, mn, ms = pattern.boundary_param(t0 + dt / 2)
    return _Intervals(t0, dt, ends, mp, mn, ms * dt, np.linalg.norm(np.roll(ends, -1, axis=0) - ends, axis=1))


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


def _floor_xy(bx, by, qx, qy, c, s):
    """q + R(θ) b, component-wise (c, s = cos θ, sin θ broadcast against bx): the one rotation
    into the floor frame of the laws, so the batched and the per-agent paths round alike."""
    return c * bx - s * by + qx, s * bx + c * by + qy


def _body_xy(x, y, qx, qy, c, s):
    """R(θ)^T (p − q), component-wise: floor points into an agent's body frame."""
    dx, dy = x - qx, y - qy
    return c * dx + s * dy, c * dy - s * dx


def _region_level(x, y, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Free-ness of floor points with respect to Ω (> 0 strictly inside every edge half-plane)."""
    f = x[..., None] * normals[:, 0] + y[..., None] * normals[:, 1] - offsets
    return -f.max(axis=-1) - _BLOCK_EPS


def _region_levels_near(x, y, normals: np.ndarray, offsets: np.ndarray, q: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """_region_level of agent r's points (x[r], y[r]) (g, m), all within radii[r] of q[r], with the
    same values, from the edges that can give the max only. Over S_r an edge's f = n·p − c
    (unit n) lies within R_r of its value at q_r, so an edge whose highest value there is below
    the best edge's lowest is never the max (1 µm of slack for rounding: keeping more is safe)."""
    fq = q[:, 0:1] * normals[:, 0] + q[:, 1:2] * normals[:, 1] - offsets            # (g, E)
    floor = (fq - radii[:, None]).max(axis=1)
    keep = fq + radii[:, None] >= floor[:, None] - 1e-6
    count = keep.sum(axis=1)
    K = int(count.max())
    if K == len(offsets):
        return _region_level(x, y, normals, offsets)
    order = np.argsort(~keep, axis=1, kind="stable")                               # kept edges first
    f = None
    for k in range(K):
        e = np.where(count > k, order[:, k], order[:, 0])[:, None]                 # repeat one when short
        fk = x * normals[e, 0] + y * normals[e, 1] - offsets[e]
        f = fk if f is None else np.maximum(f, fk, out=f)
    return -f - _BLOCK_EPS


def _level_of(placed: PlacedPatterns, j: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Level of agent j's pattern at floor points (x, y), minus the blocking margin."""
    bx, by = _body_xy(x, y, placed.positions[j, 0], placed.positions[j, 1], placed.cos[j], placed.sin[j])
    return placed.patterns[j].level(np.stack([bx, by], axis=-1)) - _BLOCK_EPS


def _boundary_gradient(
    i: int, placed: PlacedPatterns, normals: np.ndarray, offsets: np.ndarray, density: Density
) -> tuple[np.ndarray, float]:
    """(∂H/∂q_i (2,), ∂H/∂θ_i) as boundary integrals over the free part of ∂S_i."""
    pattern = placed.patterns[i]
    iv = placed.team.intervals[i]
    q = placed.positions[i]
    c, s = placed.cos[i], placed.sin[i]
    rot = np.array([[c, -s], [s, c]])
    ex, ey = _floor_xy(iv.ends[:, 0], iv.ends[:, 1], q[0], q[1], c, s)
    nb = placed.neighbours[i]
    f = np.empty((1 + len(nb), len(iv.t0)))
    # Ω: free strictly inside every edge half-plane.
    f[0] = _region_level(ex, ey, normals, offsets)
    for r, j in enumerate(nb):
        f[1 + r] = _level_of(placed, j, ex, ey)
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
    t_start: np.ndarray, t_end: np.ndarray, reach_i: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per parameter interval [t_start, t_end] of ∂S_i: its contributions to ∂H/∂q_i (k, 2) and
    ∂H/∂θ_i (k,), and its free fraction (k,), with the same arithmetic as the full sweep (free
    part by level interpolation, midpoint rule on the free part). reach_i False: S_i lies
    strictly inside Ω (_reaches_boundary), so Ω blocks nothing and is not evaluated."""
    team = placed.team
    q = placed.positions[i]
    c, s = placed.cos[i], placed.sin[i]
    k = len(t_start)
    agent = np.full(1, i)
    both = _boundary_at(placed, team, agent, np.zeros(2 * k, dtype=np.int64), np.concatenate([t_start, t_end]))[0]
    x, y = _floor_xy(both[:, 0], both[:, 1], q[0], q[1], c, s)
    nb = np.asarray(placed.neighbours[i], dtype=np.int64)
    f = np.empty((int(reach_i) + len(nb), 2 * k))
    if reach_i:
        f[0] = _region_level(x, y, normals, offsets)
    rows = f[int(reach_i):]
    if len(nb):
        e = team.is_ell[nb]
        if e.any():
            out = rows if e.all() else np.empty((int(e.sum()), 2 * k))
            _ellipse_levels(out, x[None, :], y[None, :], np.zeros(len(out), dtype=np.int64), nb[e], placed, team)
            if not e.all():
                rows[e] = out
        for r in np.nonzero(~e)[0]:
            rows[r] = _level_of(placed, int(nb[r]), x, y)
    cq, ct = np.zeros((k, 2)), np.zeros(k)
    if len(f) == 0:
        frac = np.ones(k)
        lo, hi = np.zeros(k), frac
    else:
        lo, hi = _free_parts(f[:, :k], f[:, k:])
        frac = np.clip(hi - lo, 0.0, 1.0)
    use = np.nonzero(frac > 0)[0]
    if len(use):
        dt = (t_end - t_start)[use]
        t = t_start[use] + dt * (lo[use] + hi[use]) / 2
        pts_b, nrm_b, spd = _boundary_at(placed, team, agent, np.zeros(len(use), dtype=np.int64), t)
        wphi = spd * dt * frac[use]
        if density.is_uniform and hasattr(density, "value"):
            wphi = wphi * density.value
        else:
            fx, fy = _floor_xy(pts_b[:, 0], pts_b[:, 1], q[0], q[1], c, s)
            wphi = wphi * density(np.stack([fx, fy], axis=1))
        wx, wy = wphi * nrm_b[:, 0], wphi * nrm_b[:, 1]
        cq[use, 0] = c * wx - s * wy
        cq[use, 1] = s * wx + c * wy
        ct[use] = wphi * (pts_b[:, 0] * nrm_b[:, 1] - pts_b[:, 1] * nrm_b[:, 0])
    return cq, ct, frac


# Sub-intervals per interval where a corner may poke through the sampled boundary.
_POKE_REFINE = 64


def _poke_corrections(
    region: "Region", placed: PlacedPatterns, density: Density, grad_q: np.ndarray, grad_theta: np.ndarray,
    reach: np.ndarray | None = None,
) -> None:
    """Re-integrate, finely, the intervals of ∂S_i near a corner of a neighbour's polygon or of Ω.

    A corner can poke across ∂S_i between two samples (both free, middle blocked, or the other
    way round for a corner of Ω) and a level function has a kink there, so linear interpolation
    would be first-order only. Those few intervals are split into _POKE_REFINE parts and, unless
    they are plainly free (or blocked) at both resolutions, the coarse contribution is replaced
    by the fine one. Smooth patterns away from corners need no correction."""
    normals, offsets = region.halfplanes
    region_vertices = np.asarray(region.vertices, dtype=float)
    if reach is None:
        reach = _reaches_boundary(region, placed)
    team = placed.team
    has_poly = team.is_polygon
    poly_nb_any = np.zeros(len(reach), dtype=bool)
    if len(placed.pairs) and has_poly.any():
        a, b = placed.pairs[:, 0], placed.pairs[:, 1]
        poly_nb_any[a[has_poly[b]]] = True
        poly_nb_any[b[has_poly[a]]] = True
    cand = np.nonzero(reach | poly_nb_any)[0]
    # Agents with only Ω's corners to check: skip, all at once, those whose boundary is plainly
    # farther than 3 of their longest chords from every corner (the loop's criterion is the
    # nearest interval midpoint within 3 chords; midpoints lie on the boundary). A point at
    # normalised radius ρ of an ellipse (centre c, semi-axes a, b) is at least |ρ − 1| min(a, b)
    # from its boundary (convexity); for other patterns, beyond R_i or inside the inner radius.
    test = cand[~poly_nb_any[cand]]
    row_in_test = {}
    if len(test):
        row_in_test = dict(zip(test.tolist(), range(len(test))))
        tbx, tby = bx, by = _body_xy(region_vertices[:, 0], region_vertices[:, 1], placed.positions[test, 0:1],
                          placed.positions[test, 1:2], placed.cos[test, None], placed.sin[test, None])  # (A, C)
        reach3 = 3.0 * team.max_chord[test] * (1 + 1e-6)
        e = team.is_ell[test]
        ea, eb = team.a[test, None], team.b[test, None]
        rho = np.hypot((bx - team.off[test, 0:1]) / ea, (by - team.off[test, 1:2]) / eb)
        gap_e = np.abs(rho - 1.0) * np.minimum(ea, eb)
        d = np.hypot(bx, by)
        gap_o = np.maximum(d - team.radii[test, None], team.inner[test, None] - d)
        gap = np.where(e[:, None], gap_e, gap_o).min(axis=1)
        far = np.zeros(len(reach), dtype=bool)
        far[test[gap >= reach3]] = True
        cand = cand[~far[cand]]
    sub = np.arange(_POKE_REFINE) / _POKE_REFINE
    for i in cand.tolist():
        iv = team.intervals[i]
        r = row_in_test.get(i)
        if r is not None:      # Ω's corners only: in i's frame already (the prefilter's)
            bx, by = tbx[r, :, None], tby[r, :, None]
        else:
            corners = [placed.vertices[placed.starts[j]:placed.starts[j + 1]] for j in placed.neighbours[i]
                       if has_poly[j]]
            if reach[i]:
                corners.append(region_vertices)
            xy = corners[0] if len(corners) == 1 else np.concatenate(corners)
            bx, by = _body_xy(xy[:, 0:1], xy[:, 1:2], placed.positions[i, 0], placed.positions[i, 1],
                              placed.cos[i], placed.sin[i])                           # corners in i's frame
        d2 = (bx - iv.mid_pts[:, 0]) ** 2 + (by - iv.mid_pts[:, 1]) ** 2             # (corners, m)
        k = np.argmin(d2, axis=1)
        near = d2.min(axis=1) < (3.0 * iv.chord[k]) ** 2                                # d2 at k
        if not near.any():
            continue
        m = len(iv.t0)
        kn = k[near]
        ks = np.unique(np.concatenate([kn - 1, kn, kn + 1]) % m)
        t0, dt = iv.t0[ks], iv.dt[ks]
        fs = (t0[:, None] + dt[:, None] * sub[None, :]).ravel()
        fe = fs + np.repeat(dt / _POKE_REFINE, _POKE_REFINE)
        # One evaluation for the coarse intervals and their fine parts together.
        cq, ct, frac = _arc_contributions(i, placed, normals, offsets, density,
                                          np.concatenate([t0, fs]), np.concatenate([t0 + dt, fe]), bool(reach[i]))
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
    chord: np.ndarray     # (U, m)
    w_nrm: np.ndarray     # (U, m, 2) a whole interval's ∫ n ds (midpoint rule), body frame
    w_cross: np.ndarray   # (U, m) its ∫ p × n ds


def _table(ivs: list[_Intervals]) -> _Table:
    t0, dt, ends, mp, mn, mw, ch = (np.stack([getattr(iv, f) for iv in ivs])
                                    for f in ("t0", "dt", "ends", "mid_pts", "mid_nrm", "mid_w", "chord"))
    return _Table(t0, dt, ends, mp, mn, mw, ch, mw[..., None] * mn, mw * (mp[..., 0] * mn[..., 1] - mp[..., 1] * mn[..., 0]))


def _batch_gradients(region: "Region", placed: PlacedPatterns, density: Density,
                     reach: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All agents' (∂H/∂q_i, ∂H/∂θ_i) at once; the same arithmetic as _boundary_gradient.

    Agents are grouped by their number of boundary intervals m so each group's boundaries
    stack into (g, m) arrays; every (agent, constraint) pair is a row of free-ness values at the
    interval ends, each row's constants broadcast along it. A row's state on an interval is
    0 (free at both ends), 1 (changes: a crossing) or 2 (blocked at both ends); an agent's
    interval is whole (max over its rows 0), blocked (2) or partly free (1), and only those
    few get the crossing arithmetic. Whole intervals use the tabulated ∫ n ds and ∫ p × n ds."""
    n = len(placed.patterns)
    grad_q = np.zeros((n, 2))
    grad_theta = np.zeros(n)
    if n == 0:
        return grad_q, grad_theta
    normals, offsets = region.halfplanes
    team = placed.team
    reach_all = _reaches_boundary(region, placed) if reach is None else reach
    if len(placed.pairs):
        own = np.concatenate([placed.pairs[:, 0], placed.pairs[:, 1]])
        oth = np.concatenate([placed.pairs[:, 1], placed.pairs[:, 0]])
        order = np.argsort(own, kind="stable")
        own, oth = own[order], oth[order]
    else:
        own = oth = np.zeros(0, dtype=int)
    uniform_value = getattr(density, "value", None) if density.is_uniform else None
    px, py = placed.positions[:, 0], placed.positions[:, 1]
    for members, lp, tab, ends, w_nrm, w_cross in team.groups:
        g = len(members)
        m = tab.t0.shape[1]
        c, s = placed.cos[members, None], placed.sin[members, None]
        ex, ey = _floor_xy(ends[..., 0], ends[..., 1], px[members, None], py[members, None], c, s)   # (g, m)
        if g < n:
            slot = np.full(n, -1)
            slot[members] = np.arange(g)
            sel = slot[own] >= 0
            po, pj = slot[own[sel]], oth[sel]             # rows sorted by owner
        else:
            po, pj = own, oth
        # Ω: only patterns that reach ∂Ω need the test; the rest are free of it everywhere.
        rr = np.nonzero(reach_all[members])[0]
        # one array of rows: the neighbours' (sorted by owner), then Ω's
        npo = len(po)
        f_all = np.empty((npo + len(rr), m))
        f_nb = f_all[:npo]
        if npo:
            e = team.is_ell[pj]
            if e.all():
                _ellipse_levels(f_nb, ex, ey, po, pj, placed, team)
            else:
                ie = np.nonzero(e)[0]
                if len(ie):
                    out = np.empty((len(ie), m))
                    _ellipse_levels(out, ex, ey, po[ie], pj[ie], placed, team)
                    f_nb[ie] = out
                for r in np.nonzero(~e)[0]:
                    f_nb[r] = _level_of(placed, pj[r], ex[po[r]], ey[po[r]])
        if len(rr):
            f_all[npo:] = _region_levels_near(ex[rr], ey[rr], normals, offsets, placed.positions[members[rr]],
                                              team.radii[members[rr]])
        state = np.zeros((g, m), dtype=np.int8)
        code = _codes(f_all)
        if npo:
            first = np.empty(npo, dtype=bool)
            first[0] = True
            np.not_equal(po[1:], po[:-1], out=first[1:])
            state[po[first]] = np.maximum.reduceat(code[:npo], np.nonzero(first)[0], axis=0)
        if len(rr):
            state[rr] = np.maximum(state[rr], code[npo:])
        full = state == 0
        part = state == 1
        lo = hi = None
        if part.any():
            lo = np.zeros((g, m))
            hi = np.ones((g, m))
            r, k = np.nonzero(code == 1)
            o = np.concatenate((po, rr))[r]
            keep = part[o, k]
            r, k, o = r[keep], k[keep], o[keep]
            f0 = f_all[r, k]
            f1 = f_all[r, (k + 1) % m]
            sc = np.clip(f0 / (f0 - f1), 0.0, 1.0)
            start_free = f0 > 0.0
            flat = o * m + k
            np.maximum.at(lo.reshape(-1), flat[~start_free], sc[~start_free])
            np.minimum.at(hi.reshape(-1), flat[start_free], sc[start_free])
        # whole intervals: tabulated sums
        if uniform_value is not None:
            wf = full.astype(float)
            body = np.einsum("gm,gmk->gk", wf, w_nrm) * uniform_value
            theta = np.einsum("gm,gm->g", wf, w_cross) * uniform_value
        else:
            gi, ki = np.nonzero(full)
            body, theta = _nonuniform_whole(placed, members, lp, tab, gi, ki, density)
        if lo is not None:
            gi, ki = np.nonzero(part)          # the few partly free intervals only
            lo_p, hi_p = lo[gi, ki], hi[gi, ki]
            frac = np.clip(hi_p - lo_p, 0.0, None)
            use = frac > 0.0
            gi, ki, lo_p, hi_p, frac = gi[use], ki[use], lo_p[use], hi_p[use], frac[use]
            if len(gi):
                t = tab.t0[lp[gi], ki] + tab.dt[lp[gi], ki] * (lo_p + hi_p) / 2
                pts_b, nrm_b, spd = _boundary_at(placed, team, members, gi, t)
                wphi = spd * tab.dt[lp[gi], ki] * frac
                if uniform_value is not None:
                    wphi = wphi * uniform_value
                else:
                    fx, fy = _floor_xy(pts_b[:, 0], pts_b[:, 1], px[members[gi]], py[members[gi]],
                                       placed.cos[members[gi]], placed.sin[members[gi]])
                    wphi = wphi * density(np.stack([fx, fy], axis=1))
                body = body + np.stack([np.bincount(gi, wphi * nrm_b[:, 0], g),
                                        np.bincount(gi, wphi * nrm_b[:, 1], g)], axis=1)
                theta = theta + np.bincount(gi, wphi * (pts_b[:, 0] * nrm_b[:, 1] - pts_b[:, 1] * nrm_b[:, 0]), g)
        cg, sg = placed.cos[members], placed.sin[members]
        grad_q[members, 0] = cg * body[:, 0] - sg * body[:, 1]
        grad_q[members, 1] = sg * body[:, 0] + cg * body[:, 1]
        grad_theta[members] = theta
    return grad_q, grad_theta


def _codes(f: np.ndarray) -> np.ndarray:
    """Per row and interval: blocked at the start + blocked at the end (0, 1 or 2), int8."""
    blocked = (f <= 0.0).view(np.int8)
    out = np.empty_like(blocked)
    np.add(blocked[:, :-1], blocked[:, 1:], out=out[:, :-1])
    np.add(blocked[:, -1], blocked[:, 0], out=out[:, -1])
    return out


_BLOCK_ELEMENTS = 16384   # rows per block of the level pass: its temporaries stay in cache


def _ellipse_levels(out, ex, ey, rows, js, placed: PlacedPatterns, team: TeamTable) -> None:
    """out[r] = level of ellipse js[r] at floor points (ex[rows[r]], ey[rows[r]]) minus the margin,
    in _level_of's order of operations (R_j^T (p − q_j), then Ellipse.level): the same rounding.
    In blocks of rows with in-place arithmetic: one pass per operation over cached memory."""
    m = ex.shape[1]
    step = max(1, _BLOCK_ELEMENTS // max(m, 1))
    qx, qy = placed.positions[js, 0:1], placed.positions[js, 1:2]
    c, s = placed.cos[js, None], placed.sin[js, None]
    ox, oy = team.off[js, 0:1], team.off[js, 1:2]
    a, b = team.a[js, None], team.b[js, None]
    for lo in range(0, len(js), step):
        sl = slice(lo, lo + step)
        dx = ex[rows[sl]]
        dx -= qx[sl]
        dy = ey[rows[sl]]
        dy -= qy[sl]
        u = np.multiply(c[sl], dx, out=out[sl])   # built in place in the output rows
        t = s[sl] * dy
        u += t
        v = np.multiply(c[sl], dy, out=dy)
        np.multiply(s[sl], dx, out=t)
        v -= t
        u -= ox[sl]
        u /= a[sl]
        v -= oy[sl]
        v /= b[sl]
        u *= u
        v *= v
        u += v
        u -= 1.0
        u -= _BLOCK_EPS


def _boundary_at(placed: PlacedPatterns, team: TeamTable, members, gi, t):
    """Exact boundary points, normals and speeds of agents members[gi] at parameters t (body frame)."""
    ag = members[gi]
    e = team.is_ell[ag]
    pts = np.empty((len(t), 2))
    nrm = np.empty((len(t), 2))
    if e.all():   # the same arithmetic as below, without the masks
        a, b, off = team.a[ag], team.b[ag], team.off[ag]
        ang = 2 * math.pi * t
        cs, sn = np.cos(ang), np.sin(ang)
        gx, gy = b * cs, a * sn
        gnorm = np.hypot(gx, gy)
        pts[:, 0] = off[:, 0] + a * cs
        pts[:, 1] = off[:, 1] + b * sn
        nrm[:, 0] = gx / gnorm
        nrm[:, 1] = gy / gnorm
        return pts, nrm, 2 * math.pi * gnorm
    spd = np.empty(len(t))
    if e.any():
        a, b, off = team.a[ag[e]], team.b[ag[e]], team.off[ag[e]]
        ang = 2 * math.pi * t[e]
        cs, sn = np.cos(ang), np.sin(ang)
        gnorm = np.hypot(b * cs, a * sn)   # as Ellipse.boundary_param
        pts[e] = np.stack([off[:, 0] + a * cs, off[:, 1] + b * sn], axis=1)
        nrm[e] = np.stack([b * cs, a * sn], axis=1) / gnorm[:, None]
        spd[e] = 2 * math.pi * gnorm
    for agent in np.unique(ag[~e]):
        sel = ag == agent
        pts[sel], nrm[sel], spd[sel] = placed.patterns[agent].boundary_param(t[sel])
    return pts, nrm, spd


def _nonuniform_whole(placed: PlacedPatterns, members, lp, tab: _Table, gi, ki, density):
    """∫ φ n ds and ∫ φ p × n ds over the whole intervals (gi, ki), midpoint rule, body frame."""
    g = len(members)
    mid_pts, mid_nrm, mid_w = tab.mid_pts[lp[gi], ki], tab.mid_nrm[lp[gi], ki], tab.mid_w[lp[gi], ki]
    ag = members[gi]
    fx, fy = _floor_xy(mid_pts[:, 0], mid_pts[:, 1], placed.positions[ag, 0], placed.positions[ag, 1],
                       placed.cos[ag], placed.sin[ag])
    wphi = mid_w * density(np.stack([fx, fy], axis=1))
    body = np.stack([np.bincount(gi, wphi * mid_nrm[:, 0], g), np.bincount(gi, wphi * mid_nrm[:, 1], g)], axis=1)
    theta = np.bincount(gi, wphi * (mid_pts[:, 0] * mid_nrm[:, 1] - mid_pts[:, 1] * mid_nrm[:, 0]), g)
    return body, theta
