"""Cells of the disk schemes: power diagram (5) and AWGV (13), full and r-limited.

Floor frame, metres.  All cells are computed by the polar envelope engine of
common.coverage.disk.envelope: each cell, seen from its own agent q_i, is on every ray one segment
[t_lo, t_hi] whose bounds are sinusoids in the inverse radius, so corners are found in
closed form and cell masses / boundary integrals are Gauss sums over angular pieces.

Neighbour pruning: j can change i's r-limited cell only if ‖q_i − q_j‖ < R_i + R_j
(spec §2); candidate pairs come from a uniform bucket grid (numpy), so one agent's cost
depends on its neighbours, not on n.  Full cells (before the r-limit) need farther agents;
they are found with a growing search radius that is verified per cell.

Degenerate cases (each tested against a brute-force grid):
- coincident agents (closer than 1 nm): the larger (guaranteed) radius wins the whole
  cell; exact ties (equal radii and r_i + r_j = 0) go to the lower index, so cells never
  double count; AWGV a_ij = 0 without a tie (r_i + r_j > 0) keeps the exact answer, the
  bisector half-plane of the two points (a straight row at slack c_ij), unless they are
  the same point;
- AWGV |a_ij| ≥ c_ij: a_ij ≥ c_ij > 0 makes H_ij (hence G_i) empty, a_ij ≤ −c_ij makes H_ij
  the whole plane; a_ij < 0 with |a_ij| < c_ij is the non-convex side of the branch;
- an agent on ∂Ω, outside Ω or outside its own power cell: the ray segments get a lower
  bound t_lo > 0 (the cell may not contain q_i), handled by the same engine; such cells
  can come in several pieces (MultiPolygon).  An agent exactly on an edge line sees that
  line moved 1 nm outwards.

The polygons returned are for display, clipping and tests: straight edges exact, arcs
inscribed, branches polygonised from the correct side.  Masses, H and the laws never use
them (DiskCells.masses and common.coverage.laws integrate on the exact curves).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np
from shapely.geometry.base import BaseGeometry

from common.coverage.disk import envelope as geo
from common.coverage.neighbours import neighbour_pairs, neighbours_of  # noqa: F401  (neighbours_of: the cells' own)
from common.coverage.region import Region, clip_convex
from common.coverage.types import Agent, DiskScheme

_EPS_SLACK = 1e-9      # m: a half-plane through q_i is moved 1 nm outwards (a sinusoid needs s ≠ 0)
_EPS_COINCIDENT = 1e-9  # m: agents closer than 1 nm are at the same point


# ---------------------------------------------------------------------------------------
# Constraint tables
# ---------------------------------------------------------------------------------------
def _halfplane_rows(owner, normal, slack, kind, other) -> geo.PolarConstraints:
    """Rows for n·(q − q_owner) ≤ slack: upper (slack > 0) or lower (slack < 0) bounds."""
    s = np.where(np.abs(slack) < _EPS_SLACK, _EPS_SLACK, slack)
    return geo.PolarConstraints.make(owner, s < 0, 0.0, normal[:, 0] / s, normal[:, 1] / s, kind, other)


def _edge_rows(region: Region, q: np.ndarray, radius: np.ndarray) -> geo.PolarConstraints:
    """Rows for the region's edges that come within `radius` of each agent (or lie behind it)."""
    normals, offsets = region.halfplanes
    slack = offsets[None, :] - q @ normals.T  # (n, m): distance from q_i to edge line k, + inside
    ii, kk = np.nonzero(slack < radius[:, None])
    return _halfplane_rows(ii, normals[kk], slack[ii, kk], geo.EDGE, kk)


def _power_rows(q, R, pairs, empty: np.ndarray, directed: bool = False) -> geo.PolarConstraints:
    """Power half-planes ‖x−q_i‖² − R_i² ≤ ‖x−q_j‖² − R_j² for both orders of each pair.
    In x = q − q_i: n·x ≤ (d² + R_i² − R_j²)/(2d), n = (q_j − q_i)/d."""
    pi, pj = pairs
    own, oth = (pi, pj) if directed else (np.r_[pi, pj], np.r_[pj, pi])
    diff = q[oth] - q[own]
    d = np.hypot(diff[:, 0], diff[:, 1])
    coincident = d < _EPS_COINCIDENT
    # Coincident: the larger radius dominates everywhere; ties go to the lower index.
    loses = coincident & ((R[own] < R[oth]) | ((R[own] == R[oth]) & (own > oth)))
    empty[own[loses]] = True
    ok = ~coincident
    own, oth, diff, d = own[ok], oth[ok], diff[ok], d[ok]
    slack = (d * d + R[own] ** 2 - R[oth] ** 2) / (2.0 * d)
    return _halfplane_rows(own, diff / d[:, None], slack, geo.POWER, oth)


def awgv_semi_axis(Rg_i, r_i, Rg_j, r_j):
    """a_ij = (r_i + r_j − R_i^g + R_j^g)/2 (m): ∂H_ij is ‖q−q_j‖ − ‖q−q_i‖ = 2 a_ij."""
    return 0.5 * (r_i + r_j - Rg_i + Rg_j)


def _hyperbola_rows(q, Rg, r, pairs, empty: np.ndarray, reach: np.ndarray, directed: bool = False) -> geo.PolarConstraints:
    """Rows for the AWGV half-spaces H_ij (owner i) of both orders of each pair.

    About the focus q_i the branch is t = (c² − a²)/(a + c cos(ψ − ψ_j)), c = ‖q_j − q_i‖/2.
    Rows whose branch stays beyond `reach` of q_i (closest point c − a) are dropped."""
    pi, pj = pairs
    own, oth = (pi, pj) if directed else (np.r_[pi, pj], np.r_[pj, pi])
    diff = q[oth] - q[own]
    c = 0.5 * np.hypot(diff[:, 0], diff[:, 1])
    a = awgv_semi_axis(Rg[own], r[own], Rg[oth], r[oth])
    p = c * c - a * a
    # |a| >= c (or a branch so thin it is numerically a ray): H_ij is empty or the whole plane.
    coincident = 2 * c < _EPS_COINCIDENT
    a = np.where(coincident & (np.abs(a) < 1e-15), 0.0, a)
    degenerate = coincident | (np.abs(a) >= c) | (p <= 1e-14 * np.maximum(c * c, 1e-300))
    # an exact tie needs a_ij = a_ji = 0, i.e. also r_i + r_j = 0 (a_ij + a_ji = r_i + r_j);
    # below 1e-15 m both count as zero
    tie = degenerate & (a == 0.0) & (r[own] + r[oth] < 1e-15)
    loses = degenerate & ((a > 0) | (tie & (own > oth)))
    empty[own[loses]] = True
    ok = ~degenerate & (c - a < reach[own])
    # Coincident agents with a_ij = 0 but no tie (r_i + r_j > 0): ∂H_ij is still the
    # perpendicular bisector (‖q−q_j‖ = ‖q−q_i‖, a line for every c > 0), so H_ij is the
    # half-plane n·x ≤ c, n = (q_j − q_i)/2c, not the whole plane: a straight row at slack c
    # (moved out to 1 nm by _halfplane_rows like any line through q_i).  Its partner row
    # (a_ji = r_i + r_j > 0 ≥ c) is empty, as above.
    bisector = coincident & (a == 0.0) & ~tie & (c > 0)
    rows = geo.PolarConstraints.make(own[ok], False, a[ok] / p[ok], 0.5 * diff[ok, 0] / p[ok],
                                     0.5 * diff[ok, 1] / p[ok], geo.HYPERBOLA, oth[ok])
    if not bisector.any():
        return rows
    half = _halfplane_rows(own[bisector], diff[bisector] / (2.0 * c[bisector])[:, None], c[bisector],
                           geo.POWER, oth[bisector])
    return geo.PolarConstraints.concat([rows, half])


@dataclass
class DiskCells:
    """Result of the disk-scheme cell computation (all agents at once)."""

    scheme: DiskScheme
    limited: bool                 # True: r-limited cells (P_i^R, G_i^R); False: full cells
    positions: np.ndarray         # (n, 2) q_i
    radii: np.ndarray             # (n,) disk radius bounding each cell (R_i, R_i^g, or a far radius)
    pieces: geo.PolarPieces
    pairs: tuple[np.ndarray, np.ndarray]
    empty: np.ndarray             # (n,) bool: cells known empty from degenerate pairs
    uncertainty: np.ndarray       # (n,) r_i (m)
    # each agent's neighbours, ascending: neighbours_of(n, pairs), when the builder made them on
    # the way (_python_rows does, in Python, cheaper than from the arrays); None: not made
    neighbour_lists: list[list[int]] | None = None

    @property
    def n(self) -> int:
        return len(self.positions)

    def polygons(self, max_step: float = geo.TWO_PI / 64, owners: Sequence[int] | None = None) -> list[BaseGeometry]:
        """The cells as shapely polygons (n,); with `owners`, only those agents' (the rest empty)."""
        pieces = self.pieces
        if owners is not None:
            chosen = np.zeros(self.n, bool)   # (a lookup table: np.isin costs ~20 numpy calls)
            chosen[np.asarray(owners, np.int64)] = True
            keep = chosen[pieces.owner]
            pieces = geo.PolarPieces(pieces.owner[keep], pieces.psi0[keep], pieces.psi1[keep], pieces.hi[keep],
                                     pieces.lo[keep], pieces.constraints)
        return geo.pieces_to_cells(pieces, self.positions, self.n, max_step)

    def star_rings(self, max_step: float = geo.TWO_PI / 64) -> list:
        """The cells that are one star-shaped ring about their agent as vertex arrays, without
        shapely (envelope.pieces_to_rings): (exterior, area), [] if empty, None otherwise."""
        return geo.pieces_to_rings(self.pieces, self.positions, self.n, max_step)

    def masses(self, density) -> np.ndarray:
        return geo.piece_masses(self.pieces, self.positions, self.n, density)


def _arrays(agents: Sequence[Agent]):
    """Positions (n, 2), radii and uncertainties (n,), validated: a bad agent raises
    ValueError naming the agent, the field and the value."""
    n = len(agents)
    try:  # one buffer for the usual, valid team (views of it); anything odd is checked field by field below
        flat: list = []
        for a in agents:
            x, y = a.position
            flat += (x, y)
        flat += [a.sensing_radius for a in agents]
        flat += [a.uncertainty for a in agents]
        # (struct packs a flat list of numbers ~4x cheaper than np.array converts a list of tuples)
        table = np.frombuffer(bytearray(struct.pack(f"{4 * n}d", *flat)), float)
    except (TypeError, ValueError, struct.error):
        table = None
    if table is not None and n:
        values = table.tolist()
        # (a sum is finite only if every entry is; an overflowing sum of finite values just takes
        # the field-by-field path, which accepts it)
        if math.isfinite(sum(values)) and min(values[2 * n:3 * n]) > 0 and min(values[3 * n:]) >= 0:
            return table[:2 * n].reshape(n, 2), table[2 * n:3 * n], table[3 * n:]
    try:
        q = np.array([a.position for a in agents], float).reshape(-1, 2)
        R = np.array([a.sensing_radius for a in agents], float)
        r = np.array([a.uncertainty for a in agents], float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"agents: positions must be (x, y) pairs and radii numbers ({exc})") from None
    bad = ~np.isfinite(q).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"agent {agents[k].id!r}: position must be finite, got {agents[k].position!r}")
    bad = ~np.isfinite(R) | (R <= 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"agent {agents[k].id!r}: sensing_radius must be a positive number, got {agents[k].sensing_radius!r}")
    bad = ~np.isfinite(r) | (r < 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"agent {agents[k].id!r}: uncertainty must be >= 0, got {agents[k].uncertainty!r}")
    return q, R, r


def disk_cells(scheme: DiskScheme, region: Region, agents: Sequence[Agent], *, limited: bool = True,
               samples: int = 8, small: bool | None = None) -> DiskCells:
    """Power (scheme="power") or AWGV (scheme="awgv") cells of all agents.

    limited=True gives P_i^R = P_i ∩ S_i or G_i^R = G_i ∩ S_i^g (what H and the laws use);
    limited=False gives the full P_i or G_i.  `samples` rays per agent locate the corners
    (which are then exact); raise it only to resolve cells with many tiny edges.
    small: None takes the small-team path (_solve_small) for r-limited cells of at most
    _SMALL_TEAM agents, False forces the general path (what the tests compare with)."""
    q, R, r = _arrays(agents)
    n = len(q)
    if n == 0:
        empty_cons = geo.PolarConstraints.make(np.zeros(0, int), False, 0, 0, 0, 0, -1)
        return DiskCells(scheme, limited, q, R, geo.PolarPieces(*(np.zeros(0, int),) * 5, empty_cons),
                         (np.zeros(0, int), np.zeros(0, int)), np.zeros(0, bool), r)
    Rg = R - r if scheme == "awgv" else R
    if limited:
        radius = Rg   # (read, never written, by both paths: no copy)
        if small is not False and n <= _SMALL_TEAM:
            cells = _solve_small(scheme, region, q, R, r, Rg, radius, samples)
            if cells is not None:
                return cells
        pairs = neighbour_pairs(q, R)
        return _solve(scheme, region, q, R, r, Rg, radius, pairs, samples, limited)
    # Full cells, in two passes.  Pass 1: the nearest agents only, and a disk past the whole
    # region (never binds) -> a cell containing the true one, whose farthest point ρ_i from
    # q_i bounds the true cell.  Pass 2: every agent that could still cut it, i.e.
    # (power) (d−ρ)² − R_j² < ρ² − R_i²  =>  d < ρ + sqrt(ρ² + R_max² − R_i²),
    # (AWGV)  d − 2ρ < 2a_ij ≤ r_i + r_max + R^g_max − R^g_i,
    # with the disk shrunk to ρ_i so far constraints are pruned before any pairing.
    far = np.array([region.diameter + max(0.0, -region.signed_distance(p)) for p in q]) * 2.0 + 1.0
    reach = np.full(n, 0.75 * np.sqrt(region.area / n) + 0.5 * (Rg.max() - Rg.min()) + r.max())
    radius = far
    while True:
        cells = _solve(scheme, region, q, R, r, Rg, radius, neighbour_pairs(q, reach), samples, limited, reach)
        rho = farthest_reach(cells.pieces, n) * (1.0 + 1e-7) + 1e-12
        rho[cells.empty] = 0.0
        if scheme == "power":
            need = rho + np.sqrt(np.maximum(rho**2 + R.max() ** 2 - R**2, 0.0))
        else:
            need = 2 * rho + r + r.max() + Rg.max() - Rg
        grow = need > reach
        if not grow.any():
            return cells
        reach = np.where(grow, np.minimum(need, 2.0 * reach), reach)
        radius = np.minimum(radius, np.where(cells.empty, radius, rho))


def farthest_reach(pieces: geo.PolarPieces, n: int) -> np.ndarray:
    """Largest distance (m) from each q_i to its cell (n,), 0 for an empty cell.

    On a piece the upper boundary is a disk arc (constant t), an edge or a hyperbola branch,
    whose distance from q_i is monotone away from its closest point, so the largest t is at
    an end of the piece; the midpoint is sampled as well, as a margin."""
    rho = np.zeros(n)
    if len(pieces.owner):
        for psi in (pieces.psi0, pieces.psi1, 0.5 * (pieces.psi0 + pieces.psi1)):
            t, _ = geo.piece_radii(pieces, psi[:, None])
            np.maximum.at(rho, pieces.owner, t[:, 0])
    return rho


def _solve(scheme, region, q, R, r, Rg, radius, pairs, samples, limited, within=None) -> DiskCells:
    """Cells bounded by disks of `radius` around each q_i, against the agents in `pairs`
    (for owner i only partners closer than within[i], if given)."""
    n = len(q)
    if within is not None and len(pairs[0]):
        d = np.hypot(*(q[pairs[0]] - q[pairs[1]]).T)
        pairs_i = (pairs[0], pairs[1])
        keep_fwd = d < within[pairs[0]]
        keep_bwd = d < within[pairs[1]]
        pairs = (np.r_[pairs_i[0][keep_fwd], pairs_i[1][keep_bwd]], np.r_[pairs_i[1][keep_fwd], pairs_i[0][keep_bwd]])
        directed = True
    else:
        directed = False
    empty = radius <= 0
    parts = [_edge_rows(region, q, np.where(empty, 0.0, radius))]
    if scheme == "power":
        parts.append(_power_rows(q, R, pairs, empty, directed))
    elif scheme == "awgv":
        parts.append(_hyperbola_rows(q, Rg, r, pairs, empty, radius, directed))
    else:
        raise ValueError(f"scheme must be 'power' or 'awgv', got {scheme!r}")
    owners = np.arange(n)
    parts.append(geo.PolarConstraints.make(owners, False, 1.0 / np.where(radius > 0, radius, 1.0), 0.0, 0.0,
                                           geo.DISK, -1))
    cons = geo.PolarConstraints.concat(parts)
    if empty.any():
        cons = cons.take(~empty[cons.owner])
    cons = _shrink_crowded(cons, n, samples)
    pieces = geo.polar_envelope(cons, n, samples)
    return DiskCells(scheme, limited, q, radius, pieces, pairs, empty, r)


_SMALL_TEAM = 16  # disk_cells' small-team path: at most this many agents (r-limited cells)


@lru_cache(maxsize=64)
def _small_layout(n: int, m: int, pair_kind: int):
    """Column layout of _solve_small's (n, m + n) row tables (cached, read-only): for owner i
    the m region edges, then the other agents j > i ascending and j < i ascending (the order
    the general path gives after its stable sort by owner), then the disk.  Returns
    (partner (n, n − 1) agent index, kind (m + n,), other (n, m + n), upper (n, n − 1) bool:
    the partner has a larger index, owner (n, n − 1): i, template (n, 3, m + n): α, β, γ with
    the entries no step writes already set: α = 0 on the edges, β = γ = 0 on the disk)."""
    idx = np.arange(n)
    partner = (idx[:, None] + 1 + np.arange(n - 1)[None, :]) % n
    kind = np.concatenate((np.full(m, geo.EDGE), np.full(n - 1, pair_kind), [geo.DISK])).astype(np.int64)
    other = np.concatenate((np.broadcast_to(np.arange(m), (n, m)), partner, np.full((n, 1), -1)), axis=1)
    upper = partner > idx[:, None]
    owner = np.broadcast_to(idx[:, None], partner.shape).copy()
    template = np.zeros((n, 3, m + n))
    for a in (partner, kind, other, upper, owner, template):
        a.setflags(write=False)
    return partner, kind, other, upper, owner, template


_PYTHON_ROWS = 96  # candidate rows n (m + n) up to which _solve_small builds them in plain Python (n ≤ 6 in a 9-gon: measured faster)


@lru_cache(maxsize=64)
def _pair_order(n: int) -> tuple[tuple[int, int], ...]:
    """Every ordered pair (i, j ≠ i) in _small_layout's partner order: for each owner i the
    agents j > i ascending, then j < i ascending (cached)."""
    return tuple((i, (i + t) % n) for i in range(n) for t in range(1, n))


def _python_rows(scheme: DiskScheme, normals: np.ndarray, offsets: np.ndarray, q: np.ndarray, R: np.ndarray,
                 r: np.ndarray, Rg: np.ndarray, radius: np.ndarray, edges: tuple | None = None):
    """_solve_small's rows for a very small team, one candidate at a time in Python floats:
    the same rows in the same order with bit-identical values (the same IEEE operations in the
    same order; the two numpy reductions whose rounding Python's math would not reproduce, the
    edge slacks q @ n and the pair distances hypot, stay in numpy).  At n = 3 (36 candidates)
    this is ~50 µs against ~130 µs for the ~45 numpy calls of the tables.

    Returns (constraints (α, β, γ in 1/m), row count per owner (n,), pairs i < j of
    neighbours, empty (n,) bool, each owner's first row (n,), the largest row count K (int),
    envelope._dense_envelope's padded (n, 3, K) α β γ table, whether every owner has rows, each
    agent's neighbours ascending (neighbours_of of the pairs)), or None for coincident agents
    (the general path's rules).  edges: the region's edge_lines (n_x, n_y, c per edge, the
    same floats as normals and offsets), if the caller has them (else converted here).
    The constraints carry `_branch_rows` (C + 1, 8): per row ex (unit, q_j towards q_i), α, β,
    γ, c = ‖q_i − q_j‖/2, a, b = √(c² − a²) (ex, c, a, b: per AWGV branch row the pair's frame it
    was computed from, m; zeros on other rows), and the padding row last, which
    envelope._branch_data reads instead of recovering the frame from α, β, γ."""
    n = len(q)
    along = (q @ normals.T).tolist()   # (n, m) n_k·q_i (numpy's product: the tables' rounding)
    if edges is None:
        off = offsets.tolist()
        nx, ny = normals.T.tolist()   # (one conversion each)
    else:
        nx, ny, off = zip(*edges)
    qx, qy = q.T.tolist()
    order = _pair_order(n)
    dxs = [qx[j] - qx[i] for i, j in order]
    dys = [qy[j] - qy[i] for i, j in order]
    dist = np.hypot(dxs, dys).tolist() if order else []
    if dist and min(dist) < _EPS_COINCIDENT:
        return None
    Rl, rl, Rgl = R.tolist(), r.tolist(), Rg.tolist()
    rad = Rgl if radius is Rg else radius.tolist()   # (the r-limited disk is R^g itself: read only)
    R2 = [x * x for x in Rl]
    power = scheme == "power"
    pair_kind = geo.POWER if power else geo.HYPERBOLA
    # per row owner, lower (0 / 1), kind, other, and the branch frame's ex (x, y), α, β, γ, then
    # the frame's c, a, b (ex first: a complex column of the table for _branch_data), flat: one
    # conversion each (numpy converts a list of tuples ~4x slower than struct packs a flat
    # list), one extend per row
    ints: list[int] = []
    abc: list[float] = []
    count: list[int] = []
    first: list[int] = []   # each owner's first row
    pi: list[int] = []
    pj: list[int] = []
    # (the pairs come in order, i ascending, then j > i ascending, so each list is sorted)
    adjacent: list[list[int]] = [[] for _ in range(n)]
    empty = [x <= 0 for x in rad]
    at = 0  # index into order / dist
    for i in range(n):
        start = len(ints)
        rad_i = rad[i]
        for k, dot in enumerate(along[i]):   # region edges n·x ≤ slack (as _solve_small)
            s = off[k] - dot   # the slack (m, + inside): the tables' subtraction, in Python floats
            if s < rad_i:
                if abs(s) < _EPS_SLACK:
                    s = _EPS_SLACK
                ints += (i, s < 0.0, geo.EDGE, k)
                abc += (0.0, 0.0, 0.0, nx[k] / s, ny[k] / s, 0.0, 0.0, 0.0)
        for _ in range(n - 1):
            j = order[at][1]
            dx, dy, d = dxs[at], dys[at], dist[at]
            at += 1
            close = d < Rl[i] + Rl[j]
            if close and j > i:
                pi.append(i), pj.append(j)
                adjacent[i].append(j), adjacent[j].append(i)
            if power:
                ps = (d * d + R2[i] - R2[j]) / (2.0 * d)
                if abs(ps) < _EPS_SLACK:
                    ps = _EPS_SLACK
                if close and ps < rad_i:
                    scale = d * ps
                    ints += (i, ps < 0.0, pair_kind, j)
                    abc += (0.0, 0.0, 0.0, dx / scale, dy / scale, 0.0, 0.0, 0.0)
                continue
            c = 0.5 * d
            a = 0.5 * (rl[i] + rl[j] - Rgl[i] + Rgl[j])   # awgv_semi_axis, same order
            cc = c * c
            p = cc - a * a
            # |a| ≥ c and max(c², 1e-300) without the calls (c ≥ 0: -a ≥ c only for a < 0;
            # NaN fails every test, as there)
            if a >= c or -a >= c or p <= 1e-14 * (1e-300 if 1e-300 > cc else cc):
                if a > 0 and close:
                    empty[i] = True   # H_ij empty, hence G_i
                continue
            if close and c - a < rad_i:
                scale = 0.5 / p
                ints += (i, False, pair_kind, j)
                # (ex = (q_i − q_j)/‖q_i − q_j‖: the negations are exact, so these equal the
                # reference's (q_i − q_j)/hypot; a and b are the exact ones, not α/β-recovered)
                abc += (-dx / d, -dy / d, a * (2.0 * scale), dx * scale, dy * scale, c, a, math.sqrt(p))
        if empty[i]:   # (an empty cell has no rows, not even its disk)
            del ints[start:], abc[2 * start:]
        else:
            ints += (i, False, geo.DISK, -1)
            abc += (0.0, 0.0, 1.0 / rad_i, 0.0, 0.0, 0.0, 0.0, 0.0)
        count.append((len(ints) - start) // 4)
        first.append(start // 4)
    C = len(ints) // 4
    # and one padding row α = −1, β = γ = 0 (never active) for _dense_envelope's padded table
    abc += (0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    table = np.frombuffer(bytearray(struct.pack(f"{8 * C + 8}d", *abc)), float).reshape(C + 1, 8)
    fields = table[:, 2:5].T.copy()   # (3, C + 1): contiguous fields for the laws' gathers, the padding row last
    packed = np.frombuffer(bytearray(struct.pack(f"{4 * C + 2 * n + 2 * len(pi)}q", *ints, *count, *first, *pi, *pj)),
                           np.int64)
    per_row = packed[:4 * C].reshape(C, 4).T.copy()   # (contiguous fields)
    abg = fields[:, :C]
    cons = geo.PolarConstraints(per_row[0], per_row[1].astype(bool), abg[0], abg[1], abg[2], per_row[2], per_row[3])
    # (α, β, γ as one table: one gather for w(ψ); the contiguous field table itself, whose last
    # column, the padding row, no piece has: gathers from a strided (3, C) view copy it first)
    cons._abg = fields  # type: ignore[attr-defined]
    if not power:
        # (the whole contiguous table, not its frame columns' view: np.take copies a strided
        # source first; _branch_data reads ex, c, a, b of the rows it gathers)
        cons._branch_rows = table  # type: ignore[attr-defined]
    at = 4 * C + 2 * n
    # _dense_envelope's padded (n, 3, K) table, owner by owner: α, β, γ of its rows, then the
    # padding row, by one gather whose index depends on the row counts only (cached)
    index, K = _padded_index(tuple(count), C)
    return (cons, packed[4 * C:4 * C + n], (packed[at:at + len(pi)], packed[at + len(pi):]),
            np.array(empty, bool),   # (a few bools: cheaper than through bytes and a buffer)
            packed[4 * C + n:at], K, fields.reshape(-1)[index], min(count, default=0) > 0, adjacent)


@lru_cache(maxsize=256)
def _padded_index(count: tuple[int, ...], C: int) -> tuple[np.ndarray, int]:
    """The gather that makes _dense_envelope's padded (n, 3, K) table from _python_rows' (3, C + 1)
    field table (its C rows owner by owner, `count` each, then one padding row), flattened: per
    owner and field its rows' entries, then the padding row's up to K = max(count) (cached,
    read-only: the counts change only when a row comes or goes).  Returns (index, K)."""
    n, K = len(count), max(count, default=0)
    field = np.arange(3)[:, None] * (C + 1)
    index = np.empty((n, 3, K), np.int64)
    index[...] = field + C   # the padding row
    start = 0
    for i, k in enumerate(count):
        index[i, :, :k] = field + start + np.arange(k)
        start += k
    index.setflags(write=False)
    return index, K


def _solve_small(scheme, region, q, R, r, Rg, radius, samples, python: bool | None = None) -> DiskCells | None:
    """The r-limited cells of a few agents from (n, m + n) tables: every edge and every other
    agent is a column of each owner's row table (masked where it cannot bind), so the rows
    cost a fixed few dozen numpy calls instead of _solve's pair lists, concatenations and sort.
    The same rows in the same order as _solve with neighbour_pairs (the test compares them).
    None where the general path is needed: coincident agents (their special rules), or more
    rows per agent than the dense envelope takes.

    python: None builds the rows in plain Python (_python_rows) for at most _PYTHON_ROWS
    candidates, True always, False never (the tables below, which the test compares it with)."""
    n = len(q)
    normals, offsets = region.halfplanes
    m = len(offsets)
    if scheme == "power":
        pair_kind = geo.POWER
    elif scheme == "awgv":
        pair_kind = geo.HYPERBOLA
    else:
        raise ValueError(f"scheme must be 'power' or 'awgv', got {scheme!r}")
    if python or (python is None and n * (m + n) <= _PYTHON_ROWS):
        built = _python_rows(scheme, normals, offsets, q, R, r, Rg, radius, region.edge_lines)
        if built is None:
            return None
        cons, row_count, pairs, empty, row_start, K, table, every_owner, adjacent = built
        if K > geo._DENSE_ROWS:
            return None
        if len(cons.owner):   # (the dense table given: its (C, 3) rows are not read)
            pieces = geo._dense_envelope(cons, n, samples, row_count, row_start, K, None, True, table, every_owner)
        else:
            pieces = geo.polar_envelope(cons, n, samples)
        return DiskCells(scheme, True, q, radius, pieces, pairs, empty, r, adjacent)
    partner, kind_col, other_tab, upper, owner_tab, template = _small_layout(n, m, pair_kind)
    qx, qy = q[:, 0], q[:, 1]
    dx = qx[partner] - qx[:, None]            # (n, n − 1): q_j − q_i, partner j of owner i
    dy = qy[partner] - qy[:, None]
    d = np.hypot(dx, dy)
    if n > 1 and np.minimum.reduce(d, axis=None) < _EPS_COINCIDENT:
        return None
    empty = radius <= 0
    F = template.copy()                       # (n, 3, m + n): α, β, γ of every candidate row
    lower = np.zeros((n, m + n), bool)
    valid = np.empty((n, m + n), bool)
    E, P = slice(0, m), slice(m, m + n - 1)   # the edge and the partner columns
    # region edges: n·(q − q_i) ≤ slack, rows for the edges within the disk (or behind q_i)
    slack = offsets[None, :] - q @ normals.T  # (n, m), + inside
    np.less(slack, radius[:, None], out=valid[:, E])
    slack = np.where(np.abs(slack) < _EPS_SLACK, _EPS_SLACK, slack)
    np.divide(normals[:, 0], slack, out=F[:, 1, E])
    np.divide(normals[:, 1], slack, out=F[:, 2, E])
    np.less(slack, 0.0, out=lower[:, E])
    close = d < R[:, None] + R[partner]       # neighbour pairs (spec §2)
    if scheme == "power":
        # power half-planes n·x ≤ (d² + R_i² − R_j²)/(2d), n = (q_j − q_i)/d
        R2 = R * R
        ps = (d * d + R2[:, None] - R2[partner]) / (2.0 * d)
        ps = np.where(np.abs(ps) < _EPS_SLACK, _EPS_SLACK, ps)
        scale = d * ps
        np.divide(dx, scale, out=F[:, 1, P])
        np.divide(dy, scale, out=F[:, 2, P])
        np.less(ps, 0.0, out=lower[:, P])
        # (a row can bind only where 1/|ps| > 1/R_i: drop_slack_rows' test against the disk,
        # which is every owner's largest floor: half-planes have α − |(β, γ)| ≤ 0)
        np.less(ps, radius[:, None], out=valid[:, P])
        valid[:, P] &= close
    else:
        # AWGV branches: 1/t ≥ (a + c cos(ψ − ψ_j))/(c² − a²), c = d/2
        c = 0.5 * d
        a = awgv_semi_axis(Rg[:, None], r[:, None], Rg[partner], r[partner])
        p = c * c - a * a
        degenerate = (np.abs(a) >= c) | (p <= 1e-14 * np.maximum(c * c, 1e-300))
        loses = degenerate & (a > 0) & close  # H_ij empty, hence G_i
        if loses.any():
            empty = empty | loses.any(axis=1)
        p[degenerate] = 1.0
        scale = 0.5 / p
        np.multiply(a, 2.0 * scale, out=F[:, 0, P])
        np.multiply(dx, scale, out=F[:, 1, P])
        np.multiply(dy, scale, out=F[:, 2, P])
        # c − a < R^g_i: the branch comes inside the disk (_hyperbola_rows' reach test, which is
        # also drop_slack_rows' test (a + c)/(c² − a²) > 1/R^g_i)
        np.less(c - a, radius[:, None], out=valid[:, P])
        valid[:, P] &= close & ~degenerate
    np.divide(1.0, radius, out=F[:, 0, -1], where=radius > 0)  # (an empty disk's row is dropped)
    valid[:, -1] = True
    if empty.any():
        valid &= ~empty[:, None]
    ii, jj = valid.nonzero()
    row_count = np.bincount(ii, minlength=n)
    K = int(np.maximum.reduce(row_count))
    if K > geo._DENSE_ROWS:
        return None
    rows = F[ii, :, jj]                       # (C, 3): α, β, γ of the kept rows, owner-sorted
    abc = rows.T.copy()                       # (contiguous fields for the laws' gathers)
    cons = geo.PolarConstraints(ii, lower[ii, jj], abc[0], abc[1], abc[2], kind_col[jj], other_tab[ii, jj])
    row_start = row_count.cumsum() - row_count
    if len(ii):
        pieces = geo._dense_envelope(cons, n, samples, row_count, row_start, K, rows, True)
    else:
        pieces = geo.polar_envelope(cons, n, samples)
    up = close & upper
    return DiskCells(scheme, True, q, radius, pieces, (owner_tab[up], partner[up]), empty, r)


_CROWDED = 32   # constraints per agent beyond which a bounding pass runs first
_NEAREST = 12   # upper constraints kept per agent in that pass


def _shrink_crowded(cons: geo.PolarConstraints, n: int, samples: int) -> geo.PolarConstraints:
    """Keep the envelope's O(k²) crossings affordable for agents with very many constraints
    (a dense cluster): solve their cells first with only the disk, the lower rows and the
    _NEAREST upper rows that come closest to q_i.  That cell contains the true one, so its
    farthest point ρ_i bounds it; the disk row is shrunk to ρ_i (it then never binds) and
    every row that cannot come within ρ_i is pruned before the real pass."""
    count = np.bincount(cons.owner, minlength=n)
    if len(count) == 0 or count.max() <= _CROWDED:
        return cons
    crowded = count > _CROWDED
    if not (cons.kind == geo.HYPERBOLA).any():
        return _polygon_edges_only(cons, n, crowded)
    amp = np.hypot(cons.beta, cons.gamma)
    closest = 1.0 / np.maximum(cons.alpha + amp, 1e-300)  # nearest approach of each row (m)
    upper = ~cons.lower & (cons.kind != geo.DISK)
    order = np.lexsort((closest, ~upper, cons.owner))  # per owner: upper rows nearest first
    rank = np.empty(len(order), np.int64)
    starts = np.r_[0, np.cumsum(count)[:-1]]
    rank[order] = np.arange(len(order)) - starts[cons.owner[order]]
    keep = ~upper | (rank < _NEAREST) | ~crowded[cons.owner]
    first = geo.polar_envelope(cons.take(keep), n, samples)
    rho = farthest_reach(first, n)
    # a crowded agent whose bounding cell is already empty has an empty cell: drop its rows
    gone = crowded & (rho <= 0)
    shrink = crowded & (rho > 0)
    disk = cons.kind == geo.DISK
    limit = 1.0 / (rho * (1.0 + 1e-7) + 1e-12)
    alpha = cons.alpha.copy()
    sel = disk & shrink[cons.owner]
    alpha[sel] = np.maximum(alpha[sel], limit[cons.owner[sel]])
    out = geo.PolarConstraints(cons.owner, cons.lower, alpha, cons.beta, cons.gamma, cons.kind, cons.other)
    if gone.any():
        out = out.take(~gone[out.owner])
    out = geo.drop_slack_rows(out, n)
    count = np.bincount(out.owner, minlength=n)
    if count.max() > _CROWDED:
        out = _active_rows_only(out, n, count > _CROWDED)
    return out


def _polygon_edges_only(cons: geo.PolarConstraints, n: int, crowded: np.ndarray) -> geo.PolarConstraints:
    """Power cells of crowded agents: P_i ∩ box(S_i) is a convex polygon, so clip it exactly
    (numpy Sutherland–Hodgman over the owner's half-planes) and keep only the half-planes
    that carry one of its edges (and the disk).  Exact, and the envelope then sees ≤ ~10 rows."""
    keep = ~crowded[cons.owner]
    keep |= cons.kind == geo.DISK
    order = np.flatnonzero(crowded[cons.owner])
    order = order[np.argsort(cons.owner[order], kind="stable")]
    owners = cons.owner[order]
    bounds = np.flatnonzero(np.r_[True, owners[1:] != owners[:-1], True])
    empty = np.zeros(n, bool)
    for s, e in zip(bounds[:-1], bounds[1:]):
        rows = order[s:e]
        disk = rows[cons.kind[rows] == geo.DISK]
        planes = rows[cons.kind[rows] != geo.DISK]
        R = 1.0 / cons.alpha[disk[0]] if len(disk) else 1.0
        amp = np.hypot(cons.beta[planes], cons.gamma[planes])
        slack = np.where(cons.lower[planes], -1.0, 1.0) / amp           # s of n·x ≤ s (x = q − q_i)
        normal = np.stack([cons.beta[planes], cons.gamma[planes]], 1) * slack[:, None]
        poly = np.array([[-R, -R], [R, -R], [R, R], [-R, R]]) * 1.001
        for nrm, off in zip(normal, slack):
            poly = clip_convex(poly, nrm, off)
            if len(poly) < 3:
                break
        if len(poly) < 3:
            empty[owners[s]] = True  # P_i misses the disk's box: the cell is empty
            continue
        resid = np.abs(poly @ normal.T - slack[None, :])                 # (vertices, planes)
        on_edge = (resid <= 1e-9 * (1.0 + np.abs(slack))[None, :]).sum(axis=0) >= 2
        keep[planes[on_edge]] = True
    keep &= ~empty[cons.owner]  # no rows at all: no pieces, an empty cell
    return cons.take(keep)


_ACTIVE_SAMPLES = 256  # rays per agent when a still-crowded agent's rows are screened


def _active_rows_only(cons: geo.PolarConstraints, n: int, crowded: np.ndarray) -> geo.PolarConstraints:
    """For agents that still have more than _CROWDED constraints (the dominant agent of a
    tight cluster), keep only the rows that are the active upper or lower bound on at
    least one of 256 rays.  This bounds the crossing count; a constraint active only inside
    a window narrower than 2π/256 (about 1.4°) between two rays is lost for those agents,
    which is the price of not letting a pathological cluster exhaust memory."""
    rows = np.flatnonzero(crowded[cons.owner])
    rows = rows[np.argsort(cons.owner[rows], kind="stable")]
    keep = np.ones(len(cons.owner), bool)
    keep[rows] = False
    psi = np.linspace(0.0, geo.TWO_PI, _ACTIVE_SAMPLES, endpoint=False)
    cos_p, sin_p = np.cos(psi), np.sin(psi)
    owners = cons.owner[rows]
    bounds = np.flatnonzero(np.r_[True, owners[1:] != owners[:-1], True])
    # chunks of whole owners, about 2 M values each
    chunk_rows = max(1, 2_000_000 // _ACTIVE_SAMPLES)
    s = 0
    while s < len(bounds) - 1:
        e = s + 1
        while e < len(bounds) - 1 and bounds[e + 1] - bounds[s] <= chunk_rows:
            e += 1
        sel = rows[bounds[s]:bounds[e]]
        own = cons.owner[sel]
        w = cons.alpha[sel, None] + cons.beta[sel, None] * cos_p + cons.gamma[sel, None] * sin_p
        low = cons.lower[sel]
        starts = np.flatnonzero(np.r_[True, own[1:] != own[:-1]])
        group = np.cumsum(np.r_[False, own[1:] != own[:-1]])
        w_up = np.where(low[:, None], -np.inf, w)
        top = np.maximum.reduceat(w_up, starts, axis=0)[group]
        w_dn = np.where(low[:, None], w, np.inf)
        bottom = np.minimum.reduceat(w_dn, starts, axis=0)[group]
        active = ((w_up == top) & ~low[:, None]).any(axis=1) | ((w_dn == bottom) & low[:, None]).any(axis=1)
        keep[sel] = active | (cons.kind[sel] == geo.DISK)
        s = e
    return cons.take(keep)


# ---------------------------------------------------------------------------------------
# The interface others call
# ---------------------------------------------------------------------------------------
def power_cells(region: Region, agents: Sequence[Agent]) -> list[BaseGeometry]:
    """Power cells P_i (5): Ω ∩ {‖q−q_i‖² − R_i² ≤ ‖q−q_j‖² − R_j² ∀j}; they tile Ω (polygons, exact)."""
    return disk_cells("power", region, agents, limited=False).polygons()


def power_r_limited_cells(region: Region, agents: Sequence[Agent]) -> list[BaseGeometry]:
    """r-limited power cells P_i^R = P_i ∩ S_i (arcs inscribed as polygons)."""
    return disk_cells("power", region, agents, limited=True).polygons()


def awgv_cells(region: Region, agents: Sequence[Agent]) -> list[BaseGeometry]:
    """AWGV cells G_i (13) = Ω ∩ ∩_j H_ij (pairwise disjoint; the rest of Ω is the neutral region)."""
    return disk_cells("awgv", region, agents, limited=False).polygons()


def awgv_r_limited_cells(region: Region, agents: Sequence[Agent]) -> list[BaseGeometry]:
    """r-limited AWGV cells G_i^R = G_i ∩ disk(q_i, R_i − r_i)."""
    return disk_cells("awgv", region, agents, limited=True).polygons()
