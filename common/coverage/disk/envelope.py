"""Geometry helpers for the disk schemes: polar cell envelopes, disks, hyperbola branches.

Floor frame, metres, angles in radians (counter-clockwise from +x).

The key fact used by the fast path (derived in this project, checked by the tests):
every constraint that bounds a power or AWGV cell, written in polar coordinates (t, ψ)
about the agent's own position q_i, has an *inverse radius* that is linear in cos ψ, sin ψ:

- the sensing disk ‖x‖ ≤ R:                      1/t ≥ 1/R
- a half-plane n·x ≤ s (x = q − q_i, ‖n‖ = 1):   1/t ≥ (n·u)/s   (s > 0; s < 0 gives 1/t ≤ (n·u)/s)
- an AWGV half-space H_ij (one hyperbola branch with focus q_i, semi-axes a, c = ‖q_j − q_i‖/2):
  t ≤ (c² − a²) / (a + c cos(ψ − ψ_j))  ⇔  1/t ≥ (a + c cos(ψ − ψ_j)) / (c² − a²)

with u = (cos ψ, sin ψ).  So on each ray from q_i the cell is one interval [t_lo, t_hi] with
1/t_hi = max of the "upper" sinusoids and 1/t_lo = min of the "lower" ones, and every corner
of the cell is where two sinusoids w_A(ψ) = w_B(ψ) cross: A cos ψ + B sin ψ = C, solved in
closed form.  `polar_envelope` finds the pieces (angular intervals with one active upper and
one active lower constraint) for many agents at once with numpy, so a cell costs O(its
constraints), and boundary integrals / masses are Gauss–Legendre sums over the pieces.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
import math

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

TWO_PI = 2.0 * np.pi
EMPTY = Polygon()  # shared empty cell (shapely geometries are immutable)


# Constraint kinds (rows of a PolarConstraints table).
DISK = 0        # sensing (or guaranteed) circle of the agent: moves rigidly with q_i
EDGE = 1        # an edge of the region Ω: fixed
POWER = 2       # a power-diagram half-plane against agent `other`
HYPERBOLA = 3   # an AWGV branch ∂H_ij against agent `other`


def _scalar(value) -> np.ndarray:
    """value as a read-only 0-d array, for the hot paths' ufunc operands: a Python number costs
    each call its conversion (x * 0.5 on 24 floats ~6.1k instructions, x * _scalar(0.5) ~4.4k,
    callgrind), with the same IEEE result on float64, complex128 and int64 arrays."""
    out = np.array(value)
    out.setflags(write=False)
    return out


_S_ZERO, _S_HALF, _S_ONE, _S_NEG_ONE = _scalar(0.0), _scalar(0.5), _scalar(1.0), _scalar(-1.0)
_S_NEG_HALF = _scalar(-0.5)
_S_J, _S_NEG_J = _scalar(1j), _scalar(-1j)
_S_TWO_PI = _scalar(TWO_PI)
_S_INT_ZERO, _S_INT_THREE, _S_DISK, _S_HYPERBOLA = _scalar(0), _scalar(3), _scalar(DISK), _scalar(HYPERBOLA)
_S_INT_TWO = _scalar(2)
_S_INT_ONE = _scalar(1)

# np.clip's ufunc (numpy's own: np.clip calls it through a Python wrapper): one call for
# maximum-then-minimum, the same values for every non-NaN input (NaN stays NaN in both). It is
# not public API, so a numpy without it gets np.clip itself (the same values, a call slower)
_CLIP = getattr(getattr(getattr(np, "_core", None), "umath", None), "clip", None)  # numpy 2
if _CLIP is None:
    try:
        _CLIP = np.core.umath.clip   # numpy 1.17–1.26
    except AttributeError:
        _CLIP = np.clip


# ---------------------------------------------------------------------------------------
# Small shapes
# ---------------------------------------------------------------------------------------
@lru_cache(maxsize=32)
def unit_circle(n: int) -> np.ndarray:
    """(n, 2) counter-clockwise points on the unit circle, first at angle 0 (cached, read-only)."""
    a = np.linspace(0.0, TWO_PI, n, endpoint=False)
    pts = np.stack([np.cos(a), np.sin(a)], axis=1)
    pts.setflags(write=False)
    return pts


def disk_polygon(center, radius: float, n: int = 128) -> Polygon:
    """The disk {q : ‖q − center‖ ≤ radius} as an inscribed n-gon (metres). radius ≤ 0 -> empty."""
    if radius <= 0:
        return Polygon()
    return Polygon(np.asarray(center, float) + radius * unit_circle(n))


def hyperbola_branch_polygon(q_i, q_j, a: float, reach: float, n: int = 256) -> Polygon:
    """H_ij = {q : ‖q − q_j‖ − ‖q − q_i‖ ≥ 2a} intersected with the disk(q_i, reach), as a polygon.

    Built in polar coordinates about the focus q_i (H_ij is star-shaped about q_i because
    ‖q − q_j‖ − ‖q − q_i‖ never increases along a ray from q_i), so it is correct for both
    signs of a: for a < 0 the polygon is the non-convex side of the branch.  Pick `reach`
    larger than the distance from q_i to any point of interest (e.g. past the whole region).
    Degenerate cases: a ≥ c (= ‖q_i − q_j‖/2, a > 0) -> empty; a ≤ −c -> the whole disk;
    a = c = 0 (coincident identical agents) -> the whole disk.
    """
    qi, qj = np.asarray(q_i, float), np.asarray(q_j, float)
    c = 0.5 * float(np.hypot(*(qj - qi)))
    thin = c * c - a * a <= 1e-12 * c * c  # numerically a ray (or the whole plane minus one)
    if a <= -c or (a == 0.0 and c == 0.0) or (thin and a < 0):
        return disk_polygon(qi, reach, n)
    if a >= c or thin:
        return Polygon()
    psi = np.linspace(0.0, TWO_PI, n, endpoint=False)
    psi_j = np.arctan2(qj[1] - qi[1], qj[0] - qi[0])
    den = a + c * np.cos(psi - psi_j)
    with np.errstate(divide="ignore"):
        t = np.where(den > 0, (c * c - a * a) / np.maximum(den, 1e-300), np.inf)
    t = np.minimum(t, reach)
    pts = qi + t[:, None] * np.stack([np.cos(psi), np.sin(psi)], axis=1)
    poly = Polygon(pts)
    return poly if poly.is_valid else shapely.make_valid(poly).buffer(0)


# ---------------------------------------------------------------------------------------
# Polar envelope engine
# ---------------------------------------------------------------------------------------
@dataclass
class PolarConstraints:
    """Rows of inverse-radius sinusoids w(ψ) = alpha + beta cos ψ + gamma sin ψ (1/m), one per
    constraint, about the position of agent `owner`.  `lower` rows bound t from below
    (t ≥ 1/w, infeasible where w ≤ 0); the others bound it from above (t ≤ 1/w where w > 0).
    Every owner needs at least one upper row (its disk)."""

    owner: np.ndarray   # (C,) int
    lower: np.ndarray   # (C,) bool
    alpha: np.ndarray   # (C,) 1/m
    beta: np.ndarray
    gamma: np.ndarray
    kind: np.ndarray    # (C,) int: DISK, EDGE, POWER, HYPERBOLA
    other: np.ndarray   # (C,) int: the other agent (POWER/HYPERBOLA), edge index (EDGE), -1 (DISK)

    @staticmethod
    def concat(parts: list["PolarConstraints"]) -> "PolarConstraints":
        return PolarConstraints(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                                  ("owner", "lower", "alpha", "beta", "gamma", "kind", "other")))

    @staticmethod
    def make(owner, lower, alpha, beta, gamma, kind, other) -> "PolarConstraints":
        k = len(np.atleast_1d(owner))

        def b(x, dt):  # a (k,) array of dtype dt; scalars are filled (cheaper than broadcast_to)
            if type(x) is np.ndarray and x.dtype == dt and x.shape == (k,):
                return x  # the callers pass freshly computed arrays: no copy
            x = np.asarray(x, dt)
            return np.full(k, x, dt) if x.ndim == 0 else np.broadcast_to(x, (k,)).copy()
        return PolarConstraints(b(owner, np.int64), b(lower, bool), b(alpha, float), b(beta, float),
                                b(gamma, float), b(kind, np.int64), b(other, np.int64))

    def take(self, idx) -> "PolarConstraints":
        return PolarConstraints(*(getattr(self, f)[idx] for f in
                                  ("owner", "lower", "alpha", "beta", "gamma", "kind", "other")))

    def w(self, rows: np.ndarray, psi: np.ndarray) -> np.ndarray:
        """Inverse radius of `rows` at angles `psi` (same shape, broadcast)."""
        return self.alpha[rows] + self.beta[rows] * np.cos(psi) + self.gamma[rows] * np.sin(psi)


@dataclass
class PolarPieces:
    """The cells as angular pieces: on [psi0, psi1] of agent `owner` the cell is the ray segment
    t ∈ [1/w_lo, 1/w_hi] with w_hi from row `hi` and w_lo from row `lo` (−1: t_lo = 0).
    Only feasible pieces (non-empty ray segments) are kept; sorted by (owner, psi0).

    Two optional fields let a builder that knows more hand it on (the dense envelope does):
    `ends`, ψ0 and ψ1 as the rows of one (2, P) table (rad; psi0 and psi1 are then its rows),
    which the integrals read at once; `no_lower`, True when no piece has a lower row (lo ≡ −1),
    so the integrals and the ring vertices skip their lower-row tests.  The defaults (None,
    False) mean "not known": the readers then build the table or test lo themselves."""

    owner: np.ndarray
    psi0: np.ndarray
    psi1: np.ndarray
    hi: np.ndarray
    lo: np.ndarray
    constraints: PolarConstraints
    ends: np.ndarray | None = None   # (2, P) rad: rows ψ0, ψ1 (the same values as psi0, psi1), or None
    no_lower: bool = False           # True: lo is −1 on every piece (False: not known)


def _pair_roots(cons: PolarConstraints, ra: np.ndarray, rb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles in [0, 2π) where rows ra and rb have equal inverse radius (two per pair, NaN if none).

    Solves (α_a − α_b) + (β_a − β_b) cos ψ + (γ_a − γ_b) sin ψ = 0 in closed form."""
    da = cons.alpha[ra] - cons.alpha[rb]
    db = cons.beta[ra] - cons.beta[rb]
    dg = cons.gamma[ra] - cons.gamma[rb]
    amp = np.hypot(db, dg)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = -da / amp
    ok = np.isfinite(ratio) & (np.abs(ratio) <= 1.0)
    base = np.arctan2(dg, db)
    delta = np.arccos(np.clip(ratio, -1.0, 1.0))
    r1 = np.where(ok, np.mod(base + delta, TWO_PI), np.nan)
    r2 = np.where(ok, np.mod(base - delta, TWO_PI), np.nan)
    return r1, r2


def _segments(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For groups of sizes `counts`: (group index, position inside the group) of every element."""
    total = int(counts.sum())
    group = np.repeat(np.arange(len(counts)), counts)
    pos = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    return group, pos


@lru_cache(maxsize=64)
def _even_angles(samples: int, agents: int) -> np.ndarray:
    """The even angles 0, 2π/samples, ..., 2π repeated for `agents` agents (cached, read-only)."""
    out = np.tile(np.linspace(0.0, TWO_PI, samples + 1), agents)
    out.setflags(write=False)
    return out


_DENSE_AGENTS = 16  # polar_envelope's dense path: at most this many agents ...
_DENSE_ROWS = 16    # ... with at most this many rows each


def polar_envelope(cons: PolarConstraints, n: int, samples: int = 8, dense: bool | None = None) -> PolarPieces:
    """The pieces of the cells of n agents described by `cons` (see module docstring).

    dense: None picks the dense small-n path (_dense_envelope) for at most 16 agents of at most
    16 rows each, False forces the flat reference path below (what the tests compare with).

    Exact: every change of the active constraints (a corner of a cell, or an end of a
    feasible angular window) is a crossing of two of the owner's sinusoids, so all pairwise
    crossings (closed form) plus `samples` evenly spaced angles cut [0, 2π) into pieces on
    which the state is constant; it is evaluated at each piece's midpoint.  The even angles
    only bound the piece width (≤ 2π/samples) for the Gauss sums and the polygons.
    Cost per agent: O(k²) crossings and O(k·(k² + samples)) evaluations for k constraints."""
    cons = drop_slack_rows(cons, n)
    if len(cons.owner) > 1 and (cons.owner[1:] < cons.owner[:-1]).any():
        cons = cons.take(np.argsort(cons.owner, kind="stable"))
    owner = cons.owner
    C = len(owner)
    row_count = np.bincount(owner, minlength=n) if C else np.zeros(n, np.int64)
    row_start = (np.cumsum(row_count) - row_count).astype(np.int64)
    if dense is not False and C and n <= _DENSE_AGENTS:
        rows_max = int(row_count.max())
        if rows_max <= _DENSE_ROWS:
            return _dense_envelope(cons, n, samples, row_count, row_start, rows_max)
    return _flat_envelope(cons, n, samples, row_count, row_start)


def _flat_envelope(cons: PolarConstraints, n: int, samples: int, row_count: np.ndarray,
                   row_start: np.ndarray) -> PolarPieces:
    """polar_envelope's flat reference path, on owner-sorted rows (row_count / row_start per owner)."""
    owner = cons.owner
    C = len(owner)
    # All pairs of rows of the same owner: a < b.
    later = (row_start[owner] + row_count[owner] - np.arange(C) - 1) if C else np.zeros(0, np.int64)
    ra, k = _segments(later)
    rb = ra + 1 + k
    r1, r2 = _pair_roots(cons, ra, rb)
    # A crossing matters only where both rows can be on the envelope: w_hi ≥ the owner's
    # largest constant floor (its disk, 1/R), and w_lo > w_hi there too.
    floor = np.full(n, -np.inf)
    up = ~cons.lower
    np.maximum.at(floor, owner[up], (cons.alpha - np.hypot(cons.beta, cons.gamma))[up])
    # (rounding of w grows with the row's amplitude, e.g. an edge passing 1 nm from q_i)
    tol = 1e-9 * (np.abs(floor[owner[ra]]) + np.abs(cons.alpha[ra]) + np.hypot(cons.beta[ra], cons.gamma[ra]))
    keep1 = np.isfinite(r1) & (cons.w(ra, r1) >= floor[owner[ra]] - tol)
    keep2 = np.isfinite(r2) & (cons.w(ra, r2) >= floor[owner[ra]] - tol)
    active = np.flatnonzero(row_count > 0)
    own = np.concatenate([np.repeat(active, samples + 1), owner[ra[keep1]], owner[ra[keep2]]])
    ang = np.concatenate([_even_angles(samples, len(active)), r1[keep1], r2[keep2]])
    srt = np.lexsort((ang, own))
    own, ang = own[srt], ang[srt]
    same = own[1:] == own[:-1]
    p_owner, p0, p1 = own[:-1][same], ang[:-1][same], ang[1:][same]
    wide = p1 - p0 > 1e-12
    p_owner, p0, p1 = p_owner[wide], p0[wide], p1[wide]
    # Evaluate every row of the owner at each piece's midpoint (flat, grouped by piece).
    piece_of, kk = _segments(row_count[p_owner])
    rows = row_start[p_owner][piece_of] + kk
    mid = 0.5 * (p0 + p1)
    w = cons.alpha[rows] + cons.beta[rows] * np.cos(mid)[piece_of] + cons.gamma[rows] * np.sin(mid)[piece_of]
    low = cons.lower[rows]
    per_piece = row_count[p_owner]
    starts = (np.cumsum(per_piece) - per_piece).astype(np.int64)
    if len(p_owner) == 0:
        empty = np.zeros(0, np.int64)
        return PolarPieces(empty, np.zeros(0), np.zeros(0), empty, empty, cons)
    w_up = np.where(low, -np.inf, w)
    w_hi = np.maximum.reduceat(w_up, starts)
    big = np.iinfo(np.int64).max
    hi = np.minimum.reduceat(np.where(w_up == w_hi[piece_of], rows, big), starts)
    w_dn = np.where(low, w, np.inf)
    w_lo = np.minimum.reduceat(w_dn, starts)
    lo = np.minimum.reduceat(np.where(low & (w_dn == w_lo[piece_of]), rows, big), starts)
    lo = np.where(lo == big, -1, lo)
    feasible = (w_hi > 0) & (hi != big) & (w_lo > w_hi)
    return _merge_pieces(p_owner[feasible], p0[feasible], p1[feasible], hi[feasible], lo[feasible], cons, samples)


_S_TINY_AMP = _scalar(1e-250)       # the dense envelope's crossing amplitudes' floor
_S_SLIVER = _scalar(1e-12)          # rad: pieces this narrow are dropped; ends this close meet
_S_ROUNDING_SLIVER = _scalar(4e-15)  # rad: slivers above this send the dense envelope to the flat path


@lru_cache(maxsize=64)
def _row_pairs(n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """All column pairs a < b of k columns, as flat indices into an (n, 3, k) table, laid out
    (3, n, pairs): field, owner, pair (cached, read-only; `T.take(a)` then gives each field's
    (n, pairs) block contiguous, where `T.take(cols, axis=2)` gave (n, 3, pairs), whose field
    views are strided and cost their ufuncs ~2x at this size).  Field 0 (α) with a and b
    swapped: T[ia] − T[ib] there is α_b − α_a = −Δα, the negated difference _dense_envelope's
    ratio needs (b − a is exactly −(a − b), a zero's sign apart, which arccos does not see)."""
    a, b = np.triu_indices(k, 1)
    at = (np.arange(n)[None, :, None] * 3 + np.arange(3)[:, None, None]) * k
    a, b = at + a, at + b
    a[0], b[0] = b[0].copy(), a[0].copy()
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


@lru_cache(maxsize=64)
def _even_grid(samples: int, agents: int) -> np.ndarray:
    """The even angles 0, 2π/samples, ..., 2π as an (agents, samples + 1) table (cached, read-only)."""
    out = np.tile(np.linspace(0.0, TWO_PI, samples + 1), (agents, 1))
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _trig_template(L: int) -> np.ndarray:
    """(L, 3) with column 0 all ones (cached, read-only; copied, then cos and sin written):
    one copy instead of an empty table and a strided fill per step."""
    out = np.zeros((L, 3))
    out[:, 0] = 1.0
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _pad_table(n: int, K: int) -> np.ndarray:
    """(n, 3, K) padding rows α = −1, β = γ = 0 (cached, read-only; copied before filling)."""
    out = np.zeros((n, 3, K))
    out[:, 0] = -1.0
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _piece_keys(n: int, K: int, samples: int, cuts: int):
    """Per (owner, piece column) the owner's part of _dense_envelope's merge key, flat (n · cuts,),
    and (as 0-d arrays) the bins per radian, the bin's factor K(K+1), the owner's K(K+1)·samples
    and K (cached, read-only): key = owner·K(K+1)·samples + bin·K(K+1) + (lo + 1)·K + hi, so
    equal keys mean the same owner, rows and bin.  (cuts columns per owner: the dense envelope's
    last piece of a row is the junk one that joins it to the next owner's first cut.)"""
    out = np.broadcast_to((np.arange(n) * (K * (K + 1) * samples))[:, None], (n, cuts)).reshape(-1).copy()
    out.setflags(write=False)
    return out, _scalar(samples / TWO_PI), _scalar(K * (K + 1)), _scalar(K * (K + 1) * samples), _scalar(K)


def _dense_envelope(cons: PolarConstraints, n: int, samples: int, row_count: np.ndarray, row_start: np.ndarray,
                    K: int, rows: np.ndarray | None = None, floored: bool = False, table: np.ndarray | None = None,
                    every_owner: bool | None = None) -> PolarPieces:
    """polar_envelope for a few agents with few rows: the same pieces from (n, K) tables (rows
    padded per agent) instead of flat segment bookkeeping, so a step costs a fixed few dozen numpy
    calls whatever the row counts.  Differences from the flat path, none in the result: every
    pair's two crossing angles cut (no pruning of crossings that cannot be on the envelope, and
    pairs with no crossing or with a padding row give harmless extra cuts), since extra cuts
    only split pieces that the merge below joins again (same rows, same even-angle bin) — unless
    they cut slivers of 4e-15 to 1e-12 rad (degenerate teams, see below): the flat path then.
    rows: optionally cons' (α, β, γ) as one (C, 3) table (the caller's, saves two scatters).
    floored: the caller knows every owner with rows has its disk row (α = 1/R > 0, β = γ = 0),
    so without lower rows every ray of such an owner is feasible (w_hi ≥ 1/R > 0): no max.
    table: optionally the padded (n, 3, K) table itself (the caller's, built with its rows: no
    scatter); every_owner: whether every owner has rows, if the caller knows (None: counted)."""
    owner = cons.owner
    col = None
    if table is not None:
        T = table
    else:
        col = np.arange(len(owner)) - row_start[owner]
        # padding rows: upper, w ≡ −1 < 1/R of the disk row every agent with rows has, so never active
        T = _pad_table(n, K).copy()   # (n, 3, K): α, β, γ of each owner's rows
        if rows is not None:
            T[owner, :, col] = rows
        else:
            T[owner, 0, col] = cons.alpha
            T[owner, 1, col] = cons.beta
            T[owner, 2, col] = cons.gamma
    ia, ib = _row_pairs(n, K)
    flat_T = T.reshape(-1)
    D = flat_T[ia] - flat_T[ib]   # (3, n, pairs): −Δα, Δβ, Δγ (an index, not take: ~40 % cheaper for a 3-D index)
    db, dg = D[1], D[2]
    amp = np.hypot(db, dg)
    np.maximum(amp, _S_TINY_AMP, out=amp)  # (no overflow for |Δα| < 1e58)
    ratio = np.divide(D[0], amp, out=amp)   # −Δα / amp (see _row_pairs: no negation)
    _CLIP(ratio, _S_NEG_ONE, _S_ONE, out=ratio)
    delta = np.arccos(ratio, out=ratio)
    base = np.arctan2(dg, db)
    # the two cuts of every pair in one contiguous (2, n, pairs) buffer, each owner's even angles
    # and cuts then joined into its row of `ang` (ufuncs on a strided (n, 2·pairs) part of `ang`
    # cost ~2x: the wrap below 30k -> 15k instructions at n = 3; the order of a row's entries
    # before its sort does not matter)
    cuts = np.empty((2,) + base.shape)
    np.add(base, delta, out=cuts[0])
    np.subtract(base, delta, out=cuts[1])
    # into [0, 2π): the cuts are in [−2π, 2π] (arctan2 ± arccos), where np.mod gives x + 2π below
    # 0 and x above (2π itself stays, a duplicate of the last even angle): the same values, ~3x
    # cheaper (putmask: ~20 % cheaper again than a masked add, whose inner loop runs per run of True)
    np.putmask(cuts, cuts < _S_ZERO, cuts + _S_TWO_PI)
    per_owner = samples + 1 + 2 * cuts.shape[2]   # cuts per owner
    # the rows of `ang` are one flat buffer with one entry past the end: piece j of the flat
    # sequence is (flat[j], flat[j + 1]), contiguous 1-D views (no strided (n, A − 1) ones); the
    # last piece of each row joins its 2π to the next row's 0 (or to the trailing 0): negative
    # width, never kept — a junk column per owner (its w is computed, never read)
    flat = np.empty(n * per_owner + 1)
    flat[-1] = 0.0
    ang = flat[:-1].reshape(n, per_owner)
    np.concatenate((_even_grid(samples, n), cuts[0], cuts[1]), axis=1, out=ang)
    ang.sort(axis=1)
    p0, p1 = flat[:-1], flat[1:]
    width = p1 - p0
    wide = width > _S_SLIVER
    # Pieces of at most 1e-12 rad are dropped, as in the flat path.  In degenerate teams the extra
    # cuts cluster (an agent 1e-13 m off the line of four coincident ones: near-parallel lines
    # crossing far outside the disk, seven cuts within 1.2e-12 rad): dropping those slivers
    # leaves a gap that splits a piece, or moves a piece's end off the flat path's cut (by up to
    # 9e-13 rad seen, 1e-13 m² of a cell's mass).  Any sliver above 4e-15 rad (a few ulps of 2π,
    # the rounding slivers usual teams have; 241 cuts of them span < 1e-12): the flat path.
    # (the count of pieces above 4e-15 rad is compared with that of the wide ones; where every
    # wide piece is kept (no lower rows, every owner floored) with the kept count below instead)
    rounding = np.count_nonzero(width > _S_ROUNDING_SLIVER)
    flat_mid = p0 + p1
    flat_mid *= _S_HALF
    mid = flat_mid.reshape(n, per_owner)   # (owner, piece): the last column the junk piece
    lower = cons.lower
    no_gaps = False
    kept_all = False   # feasible is `wide` itself: the sliver test on the kept count
    if np.count_nonzero(lower):  # (count_nonzero: no Python-level wrapper, unlike .any())
        if rounding != np.count_nonzero(wide):
            return _flat_envelope(cons, n, samples, row_count, row_start)
        # w as (n, K, pieces): the masks and reductions over an owner's rows then run along long
        # contiguous rows of pieces (over a short last axis numpy pays per element of the other two)
        A, Bc, Gc = T[:, 0, :, None], T[:, 1, :, None], T[:, 2, :, None]
        w = A + Bc * np.cos(mid)[:, None, :]   # summed in the flat path's order
        w += Gc * np.sin(mid)[:, None, :]
        if col is None:
            col = np.arange(len(owner)) - row_start[owner]
        low = np.zeros((n, K, 1), bool)
        low[owner, col, 0] = lower
        w_up = np.where(low, -np.inf, w)
        w_dn = np.where(low, w, np.inf)
        w_hi, w_lo = np.maximum.reduce(w_up, axis=1), np.minimum.reduce(w_dn, axis=1)
        feasible = (w_hi > _S_ZERO) & (w_lo > w_hi)
        hi_col = w_up.argmax(axis=1)   # first maximum: the lowest row, as the flat path
        lo_col = np.where(w_lo < np.inf, w_dn.argmin(axis=1), -1)
        feasible &= wide.reshape(n, per_owner)
    else:  # no lower rows (the usual case): t_lo = 0 on every piece
        # w as (n, pieces, K) = [1, cos, sin] at each midpoint times the (3, K) row table: one
        # batched matmul (the broadcast products and sums were 4 calls of ~25k instructions at
        # n = 3), whose argmax over an owner's rows runs along the contiguous last axis (over a
        # middle one numpy copies the table first).  (α + β cos + γ sin summed as BLAS does: the
        # rounding can differ from the flat path's order, which only matters where two rows tie
        # to 1e-16 at a piece's midpoint, i.e. on a sliver the merge drops or the flat path takes.)
        # (the table's columns written as 1-D views of its flat (pieces, 3) form: numpy's fast
        # path, where (n, pieces) column views are strided 2-D ones and take its general iterator)
        trig = _trig_template(len(flat_mid)).copy()   # (column 0 the ones)
        np.cos(flat_mid, out=trig[:, 1])
        np.sin(flat_mid, out=trig[:, 2])
        w = np.matmul(trig.reshape(n, per_owner, 3), T)
        hi_col = w.argmax(axis=2)
        lo_col = None
        if not floored:
            if rounding != np.count_nonzero(wide):
                return _flat_envelope(cons, n, samples, row_count, row_start)
            feasible = np.maximum.reduce(w, axis=2) > _S_ZERO
            feasible &= wide.reshape(n, per_owner)
        elif every_owner if every_owner is not None else np.minimum.reduce(row_count) > 0:
            feasible = wide   # (every owner has rows, so its disk; flat, as below)
            kept_all = True
            # then only slivers lie between kept pieces, each ≤ 4e-15 rad (else the flat path
            # above), so at most 241 cuts per owner leave gaps < 1e-12: no gap test below
            no_gaps = ang.shape[1] <= 241
        else:
            if rounding != np.count_nonzero(wide):
                return _flat_envelope(cons, n, samples, row_count, row_start)
            feasible = wide.reshape(n, per_owner) & (row_count > 0)[:, None]
    # Merge neighbouring feasible pieces with the same rows inside one even-angle bin (as
    # _merge_pieces, on one integer key per piece: owner, bin, lo, hi).
    base_key, per_rad, bin_factor, owner_factor, K_ = _piece_keys(n, K, samples, per_owner)
    key = flat_mid * per_rad   # the bin (mid ≥ 0: truncation is the floor)
    key = key.astype(np.int64)
    key *= bin_factor
    key += hi_col.reshape(-1)
    if lo_col is not None:
        key += ((lo_col + 1) * K).reshape(-1)
    key += base_key
    if feasible.ndim == 2:
        feasible = feasible.reshape(-1)
    sel = feasible.nonzero()[0]   # the feasible pieces' flat indices
    key = key[sel]
    L = len(key)
    if kept_all and L != rounding:   # (a sliver of 4e-15 to 1e-12 rad: see above)
        return _flat_envelope(cons, n, samples, row_count, row_start)
    if L == 0:
        empty = np.zeros(0, np.int64)
        return PolarPieces(empty, np.zeros(0), np.zeros(0), empty, empty, cons)
    # first (a merged piece starts) and last (one ends) as two views of one buffer: last[k] is
    # first[k + 1], and both ends True
    edge = np.empty(L + 1, bool)
    edge[0] = edge[L] = True
    first, last = edge[:L], edge[1:]
    np.not_equal(key[1:], key[:-1], out=edge[1:L])
    if not no_gaps:   # (sorted: f0[k + 1] ≥ f1[k])
        f0, f1 = p0[sel], p1[sel]
        edge[1:L] |= np.abs(f0[1:] - f1[:-1]) > _S_SLIVER
    # owner, lo and hi of the kept pieces read back from their keys (cheaper than the 2-D
    # masks of the tables): key = owner·K(K+1)·samples + bin·K(K+1) + (lo + 1)·K + hi
    kept = key[first]
    p_owner = kept // owner_factor
    # hi written twice into one (2 P,) buffer (pieces.hi its first half): _piece_kinds reads the
    # rows at both ends of every piece at once, on 1-D arrays (see there)
    P_kept = len(kept)
    hi_twice = np.empty(2 * P_kept, np.int64)
    hi = hi_twice[:P_kept]
    np.add(row_start[p_owner], kept % K_, out=hi)
    hi_twice[P_kept:] = hi
    if lo_col is None:
        lo = _no_rows(len(p_owner))   # (cached −1s: pieces are read, never written)
    else:
        lo = kept // K % (K + 1) - 1
        lo = np.where(lo >= 0, row_start[p_owner] + lo, -1)
    ends = np.empty((2, len(kept)))   # ψ0, ψ1 as the rows of one table (the integrals read both at once)
    psi0, psi1 = ends[0], ends[1]
    # (the merged pieces' ends taken straight from the cut angles by their flat indices, into
    # the table: one call each, not a gather of the feasible pieces and then of the merged)
    p0.take(sel[first], out=psi0, mode="clip")   # (clip: indices in range; "raise" buffers out)
    p1.take(sel[last], out=psi1, mode="clip")
    # (no lower rows: lo ≡ −1, so the integrals and the ring vertices skip their lower-row tests)
    pieces = PolarPieces(p_owner, psi0, psi1, hi, lo, cons, ends, lo_col is None)
    pieces._hi_twice = hi_twice  # type: ignore[attr-defined]
    return pieces


def _merge_pieces(p_owner, p0, p1, hi, lo, cons: PolarConstraints, samples: int) -> PolarPieces:
    """Merge neighbouring feasible pieces (sorted by owner, angle) with the same rows inside one
    even-angle bin (fewer Gauss nodes; bins keep every piece narrower than 2π/samples)."""
    if len(p_owner) == 0:
        empty = np.zeros(0, np.int64)
        return PolarPieces(empty, np.zeros(0), np.zeros(0), empty, empty, cons)
    bin_ = np.floor(0.5 * (p0 + p1) / (TWO_PI / samples)).astype(np.int64)
    cont = np.concatenate(([False], (p_owner[1:] == p_owner[:-1]) & (np.abs(p0[1:] - p1[:-1]) <= 1e-12)
                           & (hi[1:] == hi[:-1]) & (lo[1:] == lo[:-1]) & (bin_[1:] == bin_[:-1])))
    first = np.flatnonzero(~cont)
    last = np.concatenate((first[1:] - 1, [len(p_owner) - 1]))
    return PolarPieces(p_owner[first], p0[first], p1[last], hi[first], lo[first], cons)


def drop_slack_rows(cons: PolarConstraints, n: int) -> PolarConstraints:
    """Drop upper rows that can never be the largest: max_ψ w ≤ some row's min_ψ w (the disk)."""
    if len(cons.owner) == 0:
        return cons
    amp = np.hypot(cons.beta, cons.gamma)
    floor = np.full(n, -np.inf)
    up = ~cons.lower
    np.maximum.at(floor, cons.owner[up], (cons.alpha - amp)[up])
    keep = cons.lower | (cons.alpha + amp > floor[cons.owner]) | (cons.kind == DISK)
    return cons if keep.all() else cons.take(keep)


def uniform_value(density) -> float:
    """φ of a uniform density (its `value`, else φ at the origin)."""
    value = getattr(density, "value", None)
    return float(value) if isinstance(value, (int, float)) else float(density(np.zeros((1, 2)))[0])


# ---------------------------------------------------------------------------------------
# Quadrature on pieces
# ---------------------------------------------------------------------------------------
@lru_cache(maxsize=8)
def gauss_legendre(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(k)
    return 0.5 * (x + 1.0), 0.5 * w


def piece_radii(pieces: PolarPieces, psi: np.ndarray):
    """t_hi, t_lo (m) of the pieces at angles psi (P, k); t_lo = 0 where there is no lower row."""
    cons = pieces.constraints
    hi, lo = pieces.hi, pieces.lo
    t_hi = 1.0 / cons.w(hi[:, None], psi)
    has_lo = lo >= 0
    w_lo = cons.w(np.where(has_lo, lo, 0)[:, None], psi)
    t_lo = np.where(has_lo[:, None], 1.0 / np.where(has_lo[:, None], w_lo, 1.0), 0.0)
    return t_hi, t_lo


_TURN = np.array([-1.0, 1.0])       # (y, x) * _TURN = (−y, x): a vector turned by +90°
_TURN_BACK = np.array([1.0, -1.0])  # (y, x) * _TURN_BACK = (y, −x): turned by −90°


def _unit(ang: np.ndarray) -> np.ndarray:
    """(cos ψ, sin ψ) stacked on a new last axis (fewer numpy calls than np.stack)."""
    out = np.empty(np.shape(ang) + (2,))
    np.cos(ang, out=out[..., 0])
    np.sin(ang, out=out[..., 1])
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def upper_curve(pieces: PolarPieces, origins: np.ndarray, idx: np.ndarray, v: np.ndarray):
    """Smooth parametrisation of the upper boundary of pieces `idx` by v ∈ [0, 1].

    Returns B (P, k, 2), the boundary point minus q_i (m), and dB/dv (P, k, 2).  Disk arcs
    are parametrised by angle, straight edges linearly, hyperbola branches by the
    hyperbolic parameter τ (x = a cosh τ, y = b sinh τ in the pair's frame), which stays
    smooth near the asymptotes where the angle about the focus does not."""
    cons = pieces.constraints
    rows = pieces.hi[idx]
    kind = cons.kind[rows]
    psi0, psi1 = pieces.psi0[idx], pieces.psi1[idx]
    v = np.asarray(v, float)
    P, k = len(idx), v.shape[-1]
    vs = (lambda m: v[None, :]) if v.ndim == 1 else (lambda m: v[m])  # noqa: E731  (per-piece v)
    B = np.zeros((P, k, 2))
    dB = np.zeros((P, k, 2))
    # Disk: B = R u(ψ).
    m = kind == DISK
    if m.any():
        R = 1.0 / cons.alpha[rows[m]]
        psi = psi0[m, None] + (psi1 - psi0)[m, None] * vs(m)
        u = _unit(psi)
        B[m] = R[:, None, None] * u
        dB[m] = (R * (psi1 - psi0)[m])[:, None, None] * u[..., ::-1] * _TURN
    # Straight edge: chord between the exact end points.
    m = (kind == EDGE) | (kind == POWER)
    if m.any():
        ends = []
        for ang in (psi0[m], psi1[m]):
            t = 1.0 / cons.w(rows[m], ang)
            ends.append(t[:, None] * _unit(ang))
        B[m] = ends[0][:, None, :] + (ends[1] - ends[0])[:, None, :] * vs(m)[..., None]
        dB[m] = np.broadcast_to((ends[1] - ends[0])[:, None, :], (int(m.sum()), k, 2))
    m = kind == HYPERBOLA
    if m.any():
        centre, ex, ey, a, b, tau0, tau1, qi = _branch_frame(pieces, origins, idx[m])
        tau = tau0[:, None] + (tau1 - tau0)[:, None] * vs(m)
        ch, sh = np.cosh(tau), np.sinh(tau)
        pts = centre[:, None, :] + (a[:, None] * ch)[..., None] * ex[:, None, :] + (b[:, None] * sh)[..., None] * ey[:, None, :]
        B[m] = pts - qi[:, None, :]
        dtau = (tau1 - tau0)[:, None, None]
        dB[m] = ((a[:, None] * sh)[..., None] * ex[:, None, :] + (b[:, None] * ch)[..., None] * ey[:, None, :]) * dtau
    return B, dB


def _branch_frame(pieces: PolarPieces, origins: np.ndarray, idx: np.ndarray):
    """Frame of the hyperbola pieces idx: centre (q_i+q_j)/2, ex (towards q_i), ey, signed
    semi-axis a, b = sqrt(c² − a²), and the τ of the piece ends (x = a cosh τ, y = b sinh τ).
    Computed once for all hyperbola pieces and cached on `pieces` (for these origins)."""
    cache = getattr(pieces, "_frames", None)
    if cache is None or cache[0] is not origins:
        every = np.flatnonzero(pieces.constraints.kind[pieces.hi] == HYPERBOLA)
        cache = (origins, None, _branch_frame_uncached(pieces, origins, every), every)
        pieces._frames = cache  # type: ignore[attr-defined]
    every = cache[3]
    if len(idx) == len(every) and (idx == every).all():
        return cache[2]  # all the hyperbola pieces, in order (the usual call): no gathers
    if cache[1] is None:  # the frames' index per piece (-1: not a branch), made on first need
        slot = np.full(len(pieces.owner), -1, np.int64)
        slot[every] = np.arange(len(every))
        cache = (cache[0], slot, cache[2], every)
        pieces._frames = cache  # type: ignore[attr-defined]
    slot = cache[1][idx]
    return tuple(part[slot] for part in cache[2])


def _branch_frame_uncached(pieces: PolarPieces, origins: np.ndarray, idx: np.ndarray):
    """_branch_frame without the cache: the pieces' end points, then _frames_from_ends."""
    cons = pieces.constraints
    r = pieces.hi[idx]
    psi = np.concatenate((pieces.psi0[idx], pieces.psi1[idx])).reshape(2, len(idx))
    cs, sn = np.cos(psi), np.sin(psi)
    w = cons.alpha[r] + cons.beta[r] * cs + cons.gamma[r] * sn
    return _frames_from_ends(pieces, origins, idx, cs, sn, w)[0]


_MAX_TAU_STEP = 0.6  # hyperbola pieces are split so each Gauss panel spans at most this Δτ (5 nodes: ~1e-12)


def piece_panels(pieces: PolarPieces, origins: np.ndarray, idx: np.ndarray, nodes: int):
    """Gauss–Legendre panels on the pieces idx: (piece of each panel (Q,), v nodes (Q, nodes),
    weights (Q, nodes)) with v ∈ [0, 1] the piece's own parameter.

    Disk arcs and edges get one panel; a hyperbola piece gets ceil(Δτ / 0.3) panels so long,
    thin branches (|a| close to c) are integrated as accurately as the rest (5 nodes per
    panel of Δτ ≤ 0.6 reproduce 8-node panels of Δτ ≤ 0.05 to ~1e-12 on the benchmark teams).  Panels are a
    flat list, so one thin branch does not widen the arrays of every other piece."""
    x, wq = gauss_legendre(nodes)
    idx = np.asarray(idx, np.int64)
    hyp = pieces.constraints.kind[pieces.hi[idx]] == HYPERBOLA
    if not hyp.any():  # one panel per piece (power cells, or no branch on the boundary)
        return idx, np.broadcast_to(x, (len(idx), nodes)), np.broadcast_to(wq, (len(idx), nodes))
    panels = np.ones(len(idx), np.int64)
    _, _, _, _, _, t0, t1, _ = _branch_frame(pieces, origins, idx[hyp])
    panels[hyp] = np.maximum(1, np.ceil(np.abs(t1 - t0) / _MAX_TAU_STEP)).astype(np.int64)
    which, k = _segments(panels)
    K = panels[which].astype(float)
    v = (k[:, None] + x[None, :]) / K[:, None]
    w = np.broadcast_to(wq, v.shape) / K[:, None]
    return idx[which], v, w


def _lower_chord(pieces: PolarPieces, idx: np.ndarray):
    """End points (P, 2) each, relative to q_i, of the lower (straight) boundary of pieces idx."""
    cons = pieces.constraints
    rows = pieces.lo[idx]
    ends = []
    for ang in (pieces.psi0[idx], pieces.psi1[idx]):
        t = 1.0 / cons.w(rows, ang)
        ends.append(t[:, None] * _unit(ang))
    return ends


def _sector_mass(origin: np.ndarray, B: np.ndarray, dB: np.ndarray, wv: np.ndarray, x: np.ndarray, ws: np.ndarray,
                 density) -> np.ndarray:
    """∫ φ over the sectors {q_i + s B(v)}, s, v ∈ [0, 1] (P,): Jacobian s |B × B'|.
    wv (P, k): weights of the v nodes; x, ws: Gauss nodes/weights in s."""
    jac = np.abs(_cross(B, dB))  # (P, k)
    if getattr(density, "is_uniform", False):
        value = uniform_value(density)
        return 0.5 * value * (jac * wv).sum(axis=1)
    pts = origin[:, None, None, :] + x[None, None, :, None] * B[:, :, None, :]  # (P, kv, ks, 2)
    phi = np.asarray(density(pts.reshape(-1, 2)), float).reshape(pts.shape[:-1])
    inner = (phi * x[None, None, :]) @ ws  # ∫ φ s ds
    return (inner * jac * wv).sum(axis=1)


def piece_areas(pieces: PolarPieces, origins: np.ndarray) -> np.ndarray:
    """Area (m²) of every piece in closed form: the sector under its upper boundary seen from
    q_i minus the triangle under its lower one.  Sectors: a disk arc ½R²Δψ; a straight edge
    ½|E0 × E1| (its end points from q_i); a hyperbola branch, with P(τ) = centre + a cosh τ ex +
    b sinh τ ey and the focus q_i = centre + c ex, ½|∫(P − q_i) × P' dτ| = ½|ab Δτ − bc Δsinh τ|
    (the integrand b(a − c cosh τ) never changes sign, as c > |a|)."""
    cons = pieces.constraints
    hi = pieces.hi
    kind = cons.kind[hi]
    psi0, psi1 = pieces.psi0, pieces.psi1
    area = np.empty(len(hi))
    disk = kind == DISK
    area[disk] = 0.5 * (psi1 - psi0)[disk] / cons.alpha[hi[disk]] ** 2
    flat = (kind == EDGE) | (kind == POWER)
    if flat.any():
        e0, e1 = _chord_ends(cons, hi[flat], psi0[flat], psi1[flat])
        area[flat] = 0.5 * np.abs(_cross(e0, e1))
    hyp = kind == HYPERBOLA
    if hyp.any():
        _, _, _, a, b, tau0, tau1, _ = _branch_frame(pieces, origins, np.flatnonzero(hyp))
        c = np.sqrt(a * a + b * b)
        area[hyp] = 0.5 * np.abs(a * b * (tau1 - tau0) - b * c * (np.sinh(tau1) - np.sinh(tau0)))
    low = pieces.lo >= 0
    if low.any():
        l0, l1 = _chord_ends(cons, pieces.lo[low], psi0[low], psi1[low])
        area[low] -= 0.5 * np.abs(_cross(l0, l1))
    return area


def _sinh_minus_x(x: np.ndarray, sinh_x: np.ndarray | None = None, nonnegative: bool = False) -> np.ndarray:
    """sinh x − x without cancellation for small |x| (a new array).  sinh_x: sinh x, if the
    caller has it (saves the call where some |x| ≥ 0.5); nonnegative: the caller knows x ≥ 0
    (saves the |x|).

    |x| < 0.5: the Taylor series x³/3! + x⁵/5! + … + x¹⁵/15! (Horner in x²), whose first
    omitted term x¹⁷/17! is below 1.1e-18 of the sum there (through x⁹/9! only, as before,
    it was 5.8e-10 at |x| = 0.5); elsewhere sinh x − x directly (the cancellation there loses
    at most a factor 0.5/(sinh 0.5 − 0.5) ≈ 24: ~5e-15 relative).
    tests/test_disk_fast.py checks both against the exact value."""
    x2 = x * x
    series = x2 * _SINH_SERIES[0]
    for coef in _SINH_SERIES[1:]:
        series += coef
        series *= x2
    series *= x
    far = x if nonnegative else np.abs(x)
    far = far >= _S_HALF
    if not np.count_nonzero(far):  # (the usual case: short pieces; a count: cheaper than a max)
        return series
    # (putmask takes direct[i] for series[i]: cheaper than a ufunc's where=)
    np.putmask(series, far, np.subtract(np.sinh(x) if sinh_x is None else sinh_x, x))
    return series


# 1/15!, 1/13!, ..., 1/3!: _sinh_minus_x's series, highest term first
_SINH_SERIES = tuple(_scalar(1.0 / math.factorial(k)) for k in range(15, 2, -2))


def branch_flux(pieces: PolarPieces, origins: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """∫ e_i / ‖e_j − e_i‖ ds and ∫ e_j / ‖e_j − e_i‖ ds (m, floor frame, (k, 2) each) over the
    hyperbola pieces idx (∂H_ij, owner i, other j), in closed form (the constant-φ laws).

    In the pair's frame (centre (q_i + q_j)/2, ex towards q_i = centre + c ex) the branch is
    P(τ) = (a cosh τ, b sinh τ) with b² = c² − a², so d_i = ‖P − q_i‖ = c cosh τ − a,
    d_j = c cosh τ + a, ds = √(d_i d_j) dτ and ‖e_j − e_i‖ = 2b / √(d_i d_j): the weight
    ds / ‖e_j − e_i‖ is d_i d_j / (2b) dτ and
      e_i ds/‖·‖ = ((ac sinh²τ − b² cosh τ) / (2b),  (c sinh τ cosh τ + a sinh τ) / 2) dτ,
      e_j ds/‖·‖ = ((ac sinh²τ + b² cosh τ) / (2b),  (c sinh τ cosh τ − a sinh τ) / 2) dτ,
    integrated over τ in increasing order (ds > 0), with differences written without cancellation."""
    _, ex, _, a, b, tau0, tau1, _ = _branch_frame(pieces, origins, idx)
    ti, tj, _ = _branch_flux_terms(np.ascontiguousarray(ex).view(complex)[:, 0], a, b, np.sqrt(a * a + b * b), tau0,
                                   tau1, np.sinh(tau0), np.sinh(tau1))
    return ti.view(float).reshape(-1, 2), tj.view(float).reshape(-1, 2)


_PAIR_TIE = 1e-15  # m: r_i + r_j below this: the pair's two branch terms cancel (skipped)
_HALF_PAIR_TIE = 0.5 * _PAIR_TIE  # (2 min r < 1e-15 ⇔ min r < 5e-16: halving is exact)


def _piece_kinds(pieces: PolarPieces):
    """Per piece its upper row's kind (P,), whether that is not a disk arc (a straight edge or a
    branch: what the ring vertices and the integrals select on, no negation per step) and a
    hyperbola branch (P,) bool, the branch pieces' indices (H,), the pieces' widths ψ1 − ψ0 (P,)
    rad, and the end points, flat: e = exp(iψ) at ψ0 (the first P) and ψ1 (the last P) (2 P,)
    and 1/t_hi there (2 P,) 1/m: what uniform_integrals and the ring vertices both read first;
    then, for _branch_data, the branch pieces' indices into those (2 H,: the ψ0 ends, then the
    ψ1 ends) and the upper rows at both ends (2 P,: hi twice) (cached on `pieces`: computed
    once; the ring vertices' ray points are t = 1/w at ψ0 of their piece, see there).

    The rows are taken twice (the dense envelope's `_hi_twice`, else a concatenate), so the
    row-by-end products run on 1-D arrays: against the (2, P) tables a (P,) row broadcasts,
    which costs a numpy call about twice as much at this size."""
    cache = getattr(pieces, "_kinds", None)
    if cache is None:
        hi = pieces.hi
        P = len(hi)
        cons = pieces.constraints
        twice = getattr(pieces, "_hi_twice", None)
        if twice is None:
            twice = np.concatenate((hi, hi))
        kind_twice = cons.kind[twice]
        kind = kind_twice[:P]
        hyp_twice = kind_twice == _S_HYPERBOLA
        hyp = hyp_twice[:P]
        hyp_ends = hyp_twice.nonzero()[0]   # (2 H,): each branch piece's index, then P + it
        ends = pieces.ends   # (the dense envelope's (2, P) table of ψ0, ψ1)
        if ends is None:
            ends = np.concatenate((pieces.psi0, pieces.psi1)).reshape(2, P)
        # exp(iψ) from iψ written into a complex array's parts (0 + iψ: the product i·ψ's values
        # for ψ ≥ 0), not i·ψ, whose real-to-complex cast costs ~5k instructions more here
        e_flat = np.zeros(2 * P, complex)
        e_flat.imag = ends.reshape(-1)
        np.exp(e_flat, out=e_flat)
        w_flat = _inverse_radius(cons, twice, e_flat)
        cache = (kind, kind != _S_DISK, hyp, hyp_ends[:len(hyp_ends) // 2], pieces.psi1 - pieces.psi0,
                 e_flat, w_flat, hyp_ends, twice)
        pieces._kinds = cache  # type: ignore[attr-defined]
    return cache


def uniform_integrals(pieces: PolarPieces, origins: np.ndarray, n: int,
                      uncertainty: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The constant-φ (φ ≡ 1) integrals of every cell in one pass over the pieces:
    (area (n,) in m², flux (n, 2) in m, floor frame).

    area is piece_areas summed per owner.  flux is ∫ n_i ds over the owner's disk arcs, and,
    with `uncertainty` (the AWGV r_i, m) given, the branch terms of law (15): + branch_flux's
    ∫ e_i/‖e_j − e_i‖ ds to the owner i and − ∫ e_j/‖e_j − e_i‖ ds to the other agent j for
    every branch piece whose pair has r_i + r_j ≥ 1e-15 (below, the pair's terms cancel).
    Without `uncertainty` flux is the arc term only.

    Same closed forms as piece_areas and branch_flux, from one evaluation of the pieces' end
    points (cos, sin and 1/t at ψ0 and ψ1), and one bincount per sum (area, flux x, flux y): at
    small n a step's cost is its number of numpy calls.  Cached on `pieces` (per origins and
    uncertainty), and so is the branch data (_branch_data) it computes, which the ring
    vertices use too."""
    cache = getattr(pieces, "_uniform", None)
    if cache is not None and cache[0] is origins and cache[1] is uncertainty:
        return cache[2]
    P = len(pieces.owner)
    if P == 0:
        out = (np.zeros(n), np.zeros((n, 2)))
        pieces._uniform = (origins, uncertainty, out)  # type: ignore[attr-defined]
        return out
    cons = pieces.constraints
    lo, owner = pieces.lo, pieces.owner
    # end points as complex numbers: e = exp(iψ) at ψ0 (the first P) and ψ1 (the last P), w (2 P,)
    # 1/t_hi there
    _, not_disk, _, hyp, dpsi, e, w = _piece_kinds(pieces)[:7]
    # sectors under the upper boundary: a disk arc ½R²Δψ (w0 = w1 = 1/R), a straight edge
    # ½ t0 t1 sin Δψ (Im(e1 ē0) = sin Δψ); hyperbola pieces are replaced below
    e0, e1, w0 = e[:P], e[P:], w[:P]
    sin_d = (e1 * e0.conj()).imag
    area = np.where(not_disk, sin_d, dpsi)
    area *= _S_HALF   # (in place: the same operations, no temporaries)
    area /= w0 * w[P:]
    # arc term ∫ n ds = R (sin ψ1 − sin ψ0, cos ψ0 − cos ψ1) = −iR (e1 − e0) on disk pieces
    # (with the branch terms, flux and the −∫e_j/‖·‖ of every branch piece to its other agent share
    # one buffer: no concatenate below)
    H = len(hyp) if uncertainty is not None else 0
    both = np.empty(P + H, complex)
    flux = both[:P] if H else both
    # −i/w0 on the disk pieces, 0 on the others: −1/w0 written into a zero complex array's
    # imaginary part (the complex division's values and no real-to-complex casts; its real part
    # was −0, now +0: a zero's sign, which the products and the bincounts' sums from +0 drop)
    arc = np.zeros(P, complex)
    np.divide(_S_NEG_ONE, w0, out=arc.imag)
    np.putmask(arc, not_disk, _S_ZERO)
    np.multiply(e1 - e0, arc, out=flux)
    to_other = None
    if len(hyp):
        _, ex, a, b, c, tau, sinh_tau, rows_hyp, _, hm = _branch_data(pieces, origins)
        tau0, tau1 = tau[0], tau[1]   # (indexing: unpacking an array's rows costs ~3x more)
        sinh0, sinh1 = sinh_tau[0], sinh_tau[1]
        # (r_i + r_j ≥ 2 min r: one reduction decides for every pair in the usual team)
        # (in Python floats: a numpy reduction and comparison on a few values cost more)
        some_tie = uncertainty is not None and min(uncertainty.tolist(), default=1.0) < _HALF_PAIR_TIE
        if uncertainty is None or some_tie:
            area[hyp] = _S_HALF * b * np.abs(a * (tau1 - tau0) - c * (sinh1 - sinh0))
        if uncertainty is not None:
            other = cons.other[rows_hyp]
            every = True
            if some_tie:
                on = uncertainty[owner[hyp]] + uncertainty[other] >= _PAIR_TIE
                if np.count_nonzero(on) < len(on):
                    every = False
                    hm = None   # (the subset's own, computed there)
                    on = on.nonzero()[0]
                    hyp, other, ex, a, b, c, tau0, tau1, sinh0, sinh1 = (
                        x[on] for x in (hyp, other, ex, a, b, c, tau0, tau1, sinh0, sinh1))
            if len(hyp):
                ti, tj, sector = _branch_flux_terms(ex, a, b, c, tau0, tau1, sinh0, sinh1, hm)
                flux[hyp] = ti
                if len(hyp) == H:
                    np.negative(tj, out=both[P:])
                    to_other = (other, both)
                else:
                    to_other = (other, np.concatenate((flux, -tj)))
                if every:   # (else the sectors were summed above, for every branch piece)
                    area[hyp] = sector
    low = None if pieces.no_lower else (lo >= _S_INT_ZERO).nonzero()[0]
    if low is not None and len(low):  # minus the triangle under the lower (straight) boundary
        rl = lo[low]
        el = e.reshape(2, P).take(low, axis=1)
        wl = cons.alpha[rl] + cons.beta[rl] * el.real + cons.gamma[rl] * el.imag
        area[low] -= _S_HALF * np.abs((el[1] * el[0].conj()).imag) / (wl[0] * wl[1])
    if to_other is not None:
        target, flux = np.concatenate((owner, to_other[0])), to_other[1]
    else:
        target = owner
    # one bincount per component (each bin sums its pieces in order, as one interleaved bincount
    # did, but without building the (2 × pieces) slot table)
    grad = np.empty((n, 2))
    grad[:, 0] = np.bincount(target, weights=flux.real, minlength=n)
    grad[:, 1] = np.bincount(target, weights=flux.imag, minlength=n)
    out = (np.bincount(owner, weights=area, minlength=n), grad)
    pieces._uniform = (origins, uncertainty, out)  # type: ignore[attr-defined]
    return out


def _inverse_radius(cons: PolarConstraints, rows: np.ndarray, e: np.ndarray) -> np.ndarray:
    """w = α + β cos ψ + γ sin ψ (1/m) of `rows` at e = exp(iψ) (rows broadcast against e's
    last axis; _piece_kinds passes both flat, of one shape), term by term in real arithmetic:
    each value is then the same whatever else the arrays hold (numpy's complex products are not: its vector and scalar loops round apart, so
    a cell's vertices would differ by 1e-17 m between the whole team's pass and one cell's).

    With the rows' (3, C + 1) table of α, β, γ at hand (`_abg`, cells._python_rows: the fields'
    own buffer) one gather serves the three (the same sums: x + α rounds as α + x)."""
    table = getattr(cons, "_abg", None)
    if table is None:
        return cons.alpha.take(rows) + cons.beta.take(rows) * e.real + cons.gamma.take(rows) * e.imag
    abg = table.take(rows, axis=1)
    out = abg[1] * e.real
    out += abg[0]
    out += abg[2] * e.imag
    return out


def _frames_from_ends(pieces: PolarPieces, origins: np.ndarray, idx: np.ndarray, cs: np.ndarray, sn: np.ndarray,
                      w: np.ndarray):
    """_branch_frame_uncached of the hyperbola pieces idx from their end points already
    evaluated: cs, sn (2, k) cos, sin of ψ0 (row 0) and ψ1 (row 1), w (2, k) 1/t there.
    Returns (the frame, c = ‖q_i − q_j‖/2 (k,) m).

    With the focus q_i = centre + c ex, a ray point q_i + t u is at (q_i + t u − centre)·ey
    = t (u·ey) across the axis (ex ⊥ ey), so τ = arcsinh(t (u·ey) / b)."""
    cons = pieces.constraints
    r = pieces.hi[idx]
    qi = origins[pieces.owner[idx]]
    qj = origins[cons.other[r]]
    d = qi - qj
    dist = np.hypot(d[:, 0], d[:, 1])
    c = 0.5 * dist
    p = c / np.hypot(cons.beta[r], cons.gamma[r])  # p = c² − a² = b²
    a = cons.alpha[r] * p
    b = np.sqrt(p)
    ex = d / dist[:, None]
    ey = ex[:, ::-1] * _TURN
    tau = np.arcsinh((ex[:, 0] * sn - ex[:, 1] * cs) / (w * b))  # (2, k): t (u·ey) / b
    return (0.5 * (qi + qj), ex, ey, a, b, tau[0], tau[1], qi), c


def _branch_data(pieces: PolarPieces, origins: np.ndarray):
    """What the constant-φ integrals and the ring vertices need of every hyperbola piece (in
    piece order): (their piece index (H,), ex as complex numbers (H,) (unit, q_j towards q_i),
    signed semi-axis a, b = sqrt(c² − a²), c = ‖q_i − q_j‖/2 (H,) m, τ of the ends (2, H) and
    sinh τ there (2, H), their upper rows (H,), Δτ = τ1 − τ0 (H,) and _half_widths (3, H)), the
    pair's frame as _branch_frame's (Δτ and |Δτ| shared by the flux terms and the ring vertices),
    from _piece_kinds' end points.  Cached on `pieces` (per origins).

    The per-row a, b, c, ex come from the rows' own table when the row builder left one
    (cells._python_rows: `_branch_rows` on the constraints, the values it computed the rows
    from), else from the rows and positions as _frames_from_ends (the reference; the test
    compares the two).  Both ends' values are gathered as one (2 H,) run (rows twice), so the
    products with the ends run on 1-D arrays, not (H,) against (2, H) (see _piece_kinds)."""
    cache = getattr(pieces, "_branch", None)
    if cache is not None and cache[0] is origins:
        return cache[1]
    cons = pieces.constraints
    kinds = _piece_kinds(pieces)
    hyp, e_flat, w_flat, hyp_ends, twice = kinds[3], kinds[5], kinds[6], kinds[7], kinds[8]
    H = len(hyp)
    r_ends = twice[hyp_ends]   # (2 H,): the branch rows, twice
    r = r_ends[:H]
    e, w = e_flat[hyp_ends], w_flat[hyp_ends]   # (2 H,): at ψ0, then at ψ1
    table = getattr(cons, "_branch_rows", None)
    if table is not None:   # (C + 1, 8): ex (x, y) first (a complex column), α, β, γ, c, a, b per row
        F_ends = table.take(r_ends, axis=0)
        ex_ends = F_ends.view(complex)[:, 0]
        b_ends = F_ends[:, 7]
        F = F_ends[:H]
        ex = ex_ends[:H]
        c, a, b = F[:, 5], F[:, 6], F[:, 7]
    else:
        d = origins.take(pieces.owner[hyp], axis=0) - origins.take(cons.other[r], axis=0)
        dist = np.hypot(d[:, 0], d[:, 1])
        c = 0.5 * dist
        p = c / np.hypot(cons.beta[r], cons.gamma[r])  # p = c² − a² = b²
        a = cons.alpha[r] * p
        b = np.sqrt(p)
        ex = (d / dist[:, None]).view(complex)[:, 0]
        ex_ends, b_ends = np.concatenate((ex, ex)), np.concatenate((b, b))
    # τ = arcsinh(t (u·ey) / b), ey = i ex: u·ey = Im(conj(ex) u) (see _frames_from_ends)
    # (into a new contiguous array: divided in place, the strided .imag view and then
    # arcsinh of it went through numpy's general iterator, ~4.6k instructions more)
    sinh_tau = np.divide((ex_ends.conj() * e).imag, w * b_ends).reshape(2, H)
    tau = np.arcsinh(sinh_tau)
    tau0, tau1 = tau[0], tau[1]
    dtau = tau1 - tau0
    hm = _half_widths(dtau, tau0, tau1)
    out = (hyp, ex, a, b, c, tau, sinh_tau, r, dtau, hm)
    pieces._branch = (origins, out)  # type: ignore[attr-defined]
    return out


def _half_widths(dtau: np.ndarray, tau0: np.ndarray, tau1: np.ndarray) -> np.ndarray:
    """(3, H): per branch piece h = |τ1 − τ0|/2, −m = −(τ0 + τ1)/2 and 2h = |τ1 − τ0| (its mid
    τ negated, see _branch_flux_terms), from dtau = τ1 − τ0: one table for the flux terms'
    single sinh, whose last row the ring vertices read too (a new array)."""
    hm = np.empty((3, len(dtau)))
    half, neg_mean, two_h = hm[0], hm[1], hm[2]
    np.abs(dtau, out=two_h)
    np.multiply(two_h, _S_HALF, out=half)
    np.add(tau0, tau1, out=neg_mean)
    neg_mean *= _S_NEG_HALF
    return hm


def _branch_flux_terms(ex, a, b, c, tau0, tau1, sinh0, sinh1, hm=None):
    """branch_flux's closed forms (see there) from the frame (ex as complex numbers) and sinh
    of the τ ends: (∫ e_i/‖e_j − e_i‖ ds, ∫ e_j/‖e_j − e_i‖ ds) as complex numbers x + iy (m),
    and the sector under each piece seen from q_i (m², piece_areas' closed form).

    Over τ in increasing order, with h the half width and m the mid τ of the piece:
    Δsinh = 2 cosh m sinh h, Δcosh = 2 sinh m sinh h, ∫sinh² = ½(sinh 2h − 2h) + sinh 2h sinh² m
    (no cancellation).  In the frame (ex, ey = i ex) the two integrals are common ∓ pm, common
    = a c ∫sinh²/(2b) + i c Δsinh (sinh τ0 + sinh τ1)/4 and pm = b Δsinh/2 − i a Δcosh/2, summed
    before the one product with ex (each numpy call here is ~5k instructions at small n).
    hm: _half_widths of these pieces, if the caller has it (_branch_data's), else computed."""
    # half, minus the mean and 2·half as the rows of one table: one sinh for the three (the same
    # values) (2·half is |τ1 − τ0| itself: halving and doubling are exact; the mean is negated
    # (exact), so sinh gives −sinh m (sinh is odd, cosh even, bit for bit): pm's −a Δcosh/2 then
    # needs no negation)
    if hm is None:
        hm = _half_widths(tau1 - tau0, tau0, tau1)
    half, neg_mean, two_h = hm[0], hm[1], hm[2]
    sh = np.sinh(hm)   # (rows indexed: unpacking an array iterates it, ~2x the cost)
    sh_half, sh_mean, sh_two = sh[0], sh[1], sh[2]   # (sh_mean: −sinh m)
    ch_mean = np.cosh(neg_mean)
    d_sq = _sinh_minus_x(two_h, sh_two, nonnegative=True)  # then ∫sinh² over the piece
    d_sq *= _S_HALF
    sm2 = sh_mean * sh_mean
    sm2 *= sh_two
    d_sq += sm2
    cs = ch_mean * sh_half            # Δsinh / 2
    # the sector under the branch ½ b |a Δτ − c Δsinh| (piece_areas) = b |a h − c |Δsinh|/2|
    c_cs = c * cs                     # (shared by the sector and Im common)
    sector = a * half
    sector -= c_cs
    np.abs(sector, out=sector)
    sector *= b
    # common = re + i im and d = pr − i pi as complex numbers, written part by part: then the two
    # integrals are (common ∓ d) ex, two complex sums instead of four real ones (the same values)
    H = len(half)
    common, d = np.empty(H, complex), np.empty(H, complex)
    re = common.real                  # Re common = a c ∫sinh² / (2b)
    np.multiply(a, c, out=re)
    re *= d_sq
    re /= b
    im = common.imag                  # Im common = c (Δsinh/2)(sinh τ0 + sinh τ1)/2
    np.multiply(c_cs, sinh0 + sinh1, out=im)
    common *= _S_HALF                 # (both parts' halving at once: exact, the same values)
    np.multiply(b, cs, out=d.real)    # Re pm = b Δsinh/2
    pi = d.imag                       # −Im pm = −a Δcosh/2 = a (−sinh m) sinh h
    np.multiply(a, sh_mean, out=pi)
    pi *= sh_half
    out = np.empty((2, H), complex)
    np.subtract(common, d, out=out[0])
    np.add(common, d, out=out[1])
    out *= ex
    return out[0], out[1], sector


def _chord_ends(cons: PolarConstraints, rows: np.ndarray, psi0: np.ndarray, psi1: np.ndarray):
    """End points (relative to q_i) of the straight rows `rows` at angles psi0 and psi1."""
    return ((1.0 / cons.w(rows, psi0))[:, None] * _unit(psi0), (1.0 / cons.w(rows, psi1))[:, None] * _unit(psi1))


def piece_masses(pieces: PolarPieces, origins: np.ndarray, n: int, density, nodes: int = 5) -> np.ndarray:
    """∫ φ over each agent's cell (n,), in (φ units)·m².

    Each piece is the sector under its upper boundary minus the triangle under its lower
    one (both seen from q_i).  Constant φ: φ times the closed-form areas of piece_areas.
    Otherwise sectors are integrated with Gauss–Legendre in the smooth boundary parameter and
    in s along the rays (Jacobian s |B × B'|)."""
    if len(pieces.owner) == 0:
        return np.zeros(n)
    if getattr(density, "is_uniform", False):
        cache = getattr(pieces, "_uniform", None)  # the laws' pass has the areas too
        area = cache[2][0] if cache is not None and cache[0] is origins else uniform_integrals(pieces, origins, n)[0]
        value = uniform_value(density)
        return area.copy() if value == 1.0 else value * area   # (the integrals are cached: a copy)
    x, wq = gauss_legendre(nodes)
    piece, v, wv, B, dB = upper_nodes(pieces, origins, nodes)
    if not getattr(density, "is_uniform", False):
        # Radial panels no longer than φ's length scale (σ of its narrowest bump, grid step).
        reach = float(np.sqrt((B**2).sum(-1)).max()) if B.size else 0.0
        scale = getattr(density, "length_scale", None) or max(reach, 1e-12) / 2
        panels = int(min(16, max(2, np.ceil(reach / scale))))
        x = ((np.arange(panels)[:, None] + x[None, :]) / panels).ravel()
        wq = np.tile(wq / panels, panels)
    per_panel = _sector_mass(origins[pieces.owner[piece]], B, dB, wv, x, wq, density)
    per = np.bincount(piece, weights=per_panel, minlength=len(pieces.owner))
    low = np.flatnonzero(pieces.lo >= 0)
    if len(low):
        L0, L1 = _lower_chord(pieces, low)
        xl, wl = gauss_legendre(nodes)
        Bl = L0[:, None, :] + (L1 - L0)[:, None, :] * xl[None, :, None]
        dBl = np.broadcast_to((L1 - L0)[:, None, :], Bl.shape)
        per[low] -= _sector_mass(origins[pieces.owner[low]], Bl, dBl, np.broadcast_to(wl, (len(low), nodes)), x, wq, density)
    return np.bincount(pieces.owner, weights=per, minlength=n)


_POLY_TAU_STEP = 0.08  # hyperbola pieces: polygon vertices at most this Δτ apart
_RING_MERGE = 1e-12    # m: ring vertices closer than this to the next one are one vertex
_S_PER_TAU_STEP = _scalar(1.0 / _POLY_TAU_STEP)
_S_SPAN_SLACK = _scalar(1e-9)             # an arc of k max steps (to rounding) has k vertices, not k + 1
_S_FULL_TURN = _scalar(TWO_PI - 1e-12)   # the owner's pieces' widths summing to a full turn


@lru_cache(maxsize=64)
def _count(n: int) -> np.ndarray:
    """np.arange(n) as int64 (cached, read-only: the ring vertices' indices, whose sizes repeat)."""
    out = np.arange(n, dtype=np.int64)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _no_rows(n: int) -> np.ndarray:
    """n row indices −1 (int64; cached, read-only): the dense envelope's lo where no piece has a
    lower row."""
    out = np.full(n, -1, np.int64)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _successor(n: int) -> np.ndarray:
    """np.arange(1, n + 1) as int64 (cached, read-only: each ring vertex's next, before the
    rings close; a slice of _count would cost a view per call)."""
    out = np.arange(1, n + 1, dtype=np.int64)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=8)
def _per_step(max_step: float) -> np.ndarray:
    """1 / max_step as a read-only 0-d array (rad⁻¹; cached: a Python operand costs each call)."""
    return _scalar(1.0 / max_step)


def _upper_vertices(pieces: PolarPieces, origins: np.ndarray, max_step: float):
    """The cells' upper-chain vertices (floor frame, m) and how they group, shared by
    pieces_to_cells and pieces_to_rings: (which piece each vertex is on, the vertices (V, 2),
    the vertices minus their agent's position, vertices per piece, the first / end piece of
    each owner, whether consecutive owners change, which owners' cells are one star-shaped
    ring about the agent: no gap, no lower chain, the full turn, ≥ 3 vertices, the
    vertices per owner, the vertices minus their agent's position as complex numbers x + iy
    (V,), a view of the same memory: the star check's, and each owner's first vertex and the
    end of its vertices (vfirst + vcount)).

    Arcs and straight edges: vertices on the rays ψ = ψ0 + k Δψ/m (k < m; straight pieces
    m = 1, their start), at t = 1/w_hi(ψ).  Branches: every Δτ ≤ 0.08 in the hyperbolic
    parameter, as chords on their convex side and as intersections of consecutive tangents
    on the non-convex side (a < 0).

    Cached on `pieces` (per origins and max_step; the arrays are read, never written): the
    rings, the run rings and the polygons of the same step share one pass."""
    cache = getattr(pieces, "_upper", None)
    if cache is not None and cache[0] is origins and cache[1] == max_step:
        return cache[2]
    out = _upper_vertices_uncached(pieces, origins, max_step)
    pieces._upper = (origins, max_step, out)  # type: ignore[attr-defined]
    return out


def _upper_vertices_uncached(pieces: PolarPieces, origins: np.ndarray, max_step: float):
    P = len(pieces.owner)
    _, not_disk, hyp, hyp_idx, dpsi, _, w_ends = _piece_kinds(pieces)[:7]
    any_hyp = len(hyp_idx) > 0
    psi0 = pieces.psi0
    # vertices per piece: arcs every max_step rad, edges one, branches every Δτ ≤ 0.08
    span = dpsi * _per_step(max_step)
    span -= _S_SPAN_SLACK
    np.putmask(span, not_disk, _S_ONE)   # (putmask: cheaper than np.where's three-way select here)
    if any_hyp:
        _, E, a, b, c, tau, _, _, dtau, hm = _branch_data(pieces, origins)
        t0 = tau[0]
        span[hyp_idx] = hm[2] * _S_PER_TAU_STEP   # (hm[2]: |Δτ|)
    np.ceil(span, out=span)
    np.maximum(span, _S_ONE, out=span)
    splits = span.astype(np.int64)
    # (span holds the same whole numbers as floats: dividing by it rounds as by splits, no cast)
    # Every vertex is start + k step in its piece's own parameter (k < its count): ψ on arcs and
    # edges, τ on branches.  Vertex 0 of every piece is the ray point at ψ0 (on a branch piece
    # that is P(τ0)).  A concave branch piece (a < 0) has one vertex more: for k ≥ 1 the meet of
    # the tangents at τ_(k−1) and τ_k, i.e. (a cosh m, b sinh m)/cosh h about the centre, m their
    # mid τ (k − ½ steps on), h half a step (exact, never parallel); a convex one the branch
    # points P(τ_k).
    start = psi0.copy()
    step = dpsi / span
    if any_hyp:
        concave = a < _S_ZERO
        splits_h = splits[hyp_idx]
        samples_h = splits_h + concave   # (the branch pieces' vertices: one more where concave)
        samples = splits.copy()
        samples[hyp_idx] = samples_h
        step_h = dtau / splits_h
        step[hyp_idx] = step_h
        half = concave * _S_HALF   # (½ or 0: exact)
        half *= step_h
        start[hyp_idx] = t0 - half
        scale_h = _S_ONE / np.cosh(half)   # 1 on convex pieces (cosh 0 = 1 exactly)
    else:
        samples = splits
    # (the methods, not np.repeat / np.cumsum: those add a Python-level wrapper per call; 1-D
    # gathers by an index array, x[idx], not x.take(idx): ~1k instructions cheaper each here)
    which = _count(P).repeat(samples)
    # each piece's first vertex, and the vertex count after the last piece (one buffer: the
    # owners' first vertices and ends are then one gather at the run bounds below)
    vs = np.empty(P + 1, np.int64)
    vs[0] = 0
    samples.cumsum(out=vs[1:])
    vstart = vs[:P]
    k = _count(len(which)) - vstart[which]
    param = step[which]
    param *= k
    param += start[which]
    if any_hyp:  # a branch piece's vertex 0 is a ray point: its parameter is ψ0, not τ
        param[vstart[hyp_idx]] = psi0[hyp_idx]
    rel = np.empty((len(which), 2))
    relc = rel.view(complex)[:, 0]   # (1-D complex stores: rel[idx] = ... costs ~4x more)
    if any_hyp:
        on_branch = hyp[which]
        on_branch &= k > _S_INT_ZERO
        ray = (~on_branch).nonzero()[0]
        on = on_branch.nonzero()[0]
    else:
        ray = None
    # ray points t = 1/w(ψ), t e^{iψ} (exact for arcs and edges; P(τ0) for branch pieces' first).
    # Every one is vertex 0 (ψ0) of its piece or on a disk arc, where w ≡ α (β = γ = 0: α + 0 cos ψ
    # + 0 sin ψ rounds to α), so t is 1/w at its piece's ψ0, the integrals' end point: the same bits
    u = np.zeros(len(param) if ray is None else len(ray), complex)   # iψ, then exp(iψ) (as _piece_kinds)
    u.imag = param if ray is None else param[ray]
    np.exp(u, out=u)
    u *= (_S_ONE / w_ends[:P])[which if ray is None else which[ray]]
    if ray is None:
        relc[:] = u
    else:
        relc[ray] = u
        # branch vertices as complex numbers, ey = i ex: B(τ) = (centre − q_i) + s (a cosh τ + i b
        # sinh τ) ex with centre − q_i = −c ex and s the concave pieces' 1/cosh h, i.e. ex times
        # (s a cosh τ − c) + i (s b sinh τ): the per-piece coefficients as one real table, one
        # repeat, and a single complex product
        # (each branch piece's values once per vertex after its first, in vertex order: `on`'s
        # pieces; repeated, not gathered by a repeated index: one call fewer)
        after_first = samples_h - _S_INT_ONE
        coef = np.empty((3, len(E)))
        np.multiply(a, scale_h, out=coef[0])
        np.multiply(b, scale_h, out=coef[1])
        coef[2] = c
        per_vertex = coef.repeat(after_first, axis=1)
        tau = param[on]
        z = np.empty(len(on), complex)
        x, y = z.real, z.imag
        np.cosh(tau, out=x)
        x *= per_vertex[0]
        x -= per_vertex[2]
        np.sinh(tau, out=y)
        y *= per_vertex[1]
        z *= E.repeat(after_first)
        relc[on] = z
    own = pieces.owner
    edge = np.empty(P + 1, bool)   # True where an owner's run starts or ends (no concatenate)
    edge[0] = edge[P] = True
    change = edge[1:P]
    np.not_equal(own[1:], own[:-1], out=change)
    bounds = edge.nonzero()[0]
    first, stop = bounds[:-1], bounds[1:]
    vbounds = vs[bounds]   # each owner's first vertex, then the next owner's
    vfirst, vend = vbounds[:-1], vbounds[1:]
    vcount = vend - vfirst
    # every agent with pieces (the usual team: one run per agent, in order): each origin repeated
    # over its vertices, one call instead of the vertices' owners and a gather by them
    verts = origins.repeat(vcount, axis=0) if len(first) == len(origins) else origins.take(own[which], axis=0)
    verts += rel
    # one star ring: the owner's pieces cover the whole turn (their widths sum to 2π: no gap,
    # none at ψ = 0; pieces never overlap), no lower chain, ≥ 3 vertices
    simple = np.add.reduceat(dpsi, first) >= _S_FULL_TURN
    if not pieces.no_lower:   # (the dense envelope's pieces without lower rows: lo ≡ −1)
        has_lo = pieces.lo >= _S_INT_ZERO
        if np.count_nonzero(has_lo):
            simple &= np.add.reduceat(has_lo.astype(np.int64), first) == 0
    simple &= vcount >= _S_INT_THREE  # fewer vertices: no area
    return which, verts, rel, samples, first, stop, change, simple, vcount, relc, vfirst, vend


def pieces_to_cells(pieces: PolarPieces, origins: np.ndarray, n: int, max_step: float = TWO_PI / 64) -> list[BaseGeometry]:
    """Polygons (shapely) of the cells: the upper chain of every run of pieces (and the lower
    chain back, or the agent's position when t_lo = 0).  Straight edges are exact; arcs are
    inscribed with vertices at most `max_step` rad apart; branches get vertices every
    Δτ = 0.08 — as chords on their convex side, and as intersections of consecutive tangents
    on the non-convex side (a < 0), so the polygon never cuts into the neighbour's cell."""
    cells: list[BaseGeometry] = [EMPTY] * n
    P = len(pieces.owner)
    if P == 0:
        return cells
    which, verts, _, samples, first, stop, change, simple = _upper_vertices(pieces, origins, max_step)[:8]
    vstart = np.cumsum(samples) - samples
    own = pieces.owner
    # Star-shaped cells around their agent (the usual case): one ring each, built vectorised.
    simple_owner = own[first[simple]]
    if len(simple_owner):
        if simple.all():  # every piece's owner is simple: rings are the owner runs in order
            pts = verts
            ring_index = np.concatenate(([0], np.cumsum(change)))[which]
        else:
            take = np.isin(own[which], simple_owner)
            pts = verts[take]
            _, ring_index = np.unique(own[which][take], return_inverse=True)
        try:
            polys = shapely.polygons(shapely.linearrings(pts, indices=ring_index))
        except shapely.errors.GEOSException:  # a degenerate ring (all points equal): one by one
            polys = np.array([Polygon(pts[ring_index == j]) if np.ptp(pts[ring_index == j], axis=0).max() > 0 else EMPTY
                              for j in range(len(simple_owner))], dtype=object)
        good = shapely.is_valid(polys) & (shapely.area(polys) > 0)
        for i, poly, ok in zip(simple_owner.tolist(), polys, good.tolist()):
            cells[i] = poly if ok else _clean(poly)
    if simple.all():
        return cells
    # Lower chain (straight within a piece): its points at the piece starts and ends (both
    # ends of every piece in one evaluation: column 0 the start ψ0, column 1 the end ψ1).
    ends = np.empty((P, 2))
    ends[:, 0] = pieces.psi0
    ends[:, 1] = pieces.psi1
    t_hi, t_lo = piece_radii(pieces, ends)
    u = _unit(ends)                                   # (P, 2 ends, 2)
    q0 = origins[pieces.owner]
    lo_start, lo_end = q0 + t_lo[:, :1] * u[:, 0], q0 + t_lo[:, 1:] * u[:, 1]
    hi_end = q0 + t_hi[:, 1:] * u[:, 1]
    for s, e in zip(first[~simple].tolist(), stop[~simple].tolist()):
        i = int(pieces.owner[s])
        p0, p1 = pieces.psi0[s:e], pieces.psi1[s:e]
        # Runs of contiguous pieces (a gap means an infeasible angular interval).
        gap = (p0[1:] - p1[:-1] > 1e-9).nonzero()[0] + (s + 1)  # tinier gaps are rounding at a vertex
        cuts = [s, *gap.tolist(), e]
        runs = [np.arange(a, b) for a, b in zip(cuts[:-1], cuts[1:])]
        full_turn = len(runs) == 1 and p0[0] <= 1e-12 and p1[-1] >= TWO_PI - 1e-12
        if len(runs) > 1 and p0[0] <= 1e-12 and p1[-1] >= TWO_PI - 1e-12:
            runs = [np.concatenate((runs[-1], runs[0]))] + runs[1:-1]  # the run across ψ = 0 is one run
        polys = []
        for run in runs:
            a, b = int(run[0]), int(run[-1])
            if b - a == len(run) - 1:  # consecutive pieces: their vertices are one slice
                upper = verts[vstart[a]:vstart[b] + samples[b]]
            else:
                upper = np.concatenate([verts[vstart[j]:vstart[j] + samples[j]] for j in run])
            if full_turn and (pieces.lo[run] < 0).all():
                ring = upper
            else:
                # upper chain, its end, then the lower chain back (its end, then the piece starts)
                ring = np.concatenate((upper, hi_end[run[-1:]], lo_end[run[-1:]], lo_start[run[::-1]]))
                # where the chains meet (t_lo = t_hi at a window's end) their two end points differ
                # by rounding only; such a 1e-17 m edge makes the ring self-intersect (and
                # make_valid costs milliseconds), so points that close to the next are dropped
                step = np.abs(ring - np.concatenate((ring[1:], ring[:1]))).max(axis=1)
                ring = ring[step > _RING_MERGE]
            if len(ring) >= 3:
                poly = _clean(shapely.polygons(ring))  # (as Polygon(ring), without its Python checks)
                if not poly.is_empty:
                    polys.append(poly)
        if len(polys) == 1:
            cells[i] = polys[0]
        elif polys:
            merged = shapely.union_all(polys)
            cells[i] = merged if merged.geom_type in ("Polygon", "MultiPolygon") else MultiPolygon(
                [g for g in merged.geoms if g.geom_type == "Polygon"])
    return cells


_STAR_MIN_TURN = 1e-7    # rad: consecutive ring vertices at least this far apart in angle about q_i
_S_MIN_TURN = _scalar(_STAR_MIN_TURN)
_STAR_MIN_RADIUS = 1e-6  # m: and at least this far from q_i, for a ring to be taken as simple unchecked


def pieces_to_rings(pieces: PolarPieces, origins: np.ndarray, n: int, max_step: float = TWO_PI / 64):
    """The star-shaped cells' boundaries as vertex arrays, without building shapely geometry:
    a list of n entries, each (exterior (k, 2) counter-clockwise, not closed, floor frame m;
    area m²) for a cell that is one ring about its agent, [] for an empty cell, or None for a
    cell that needs pieces_to_cells (gaps, a lower chain, several parts, or a ring this check
    cannot prove simple).

    The vertices are pieces_to_cells' (so the coordinates equal its polygons' exactly).  The
    ring is known simple when, seen from q_i, every vertex is ≥ 1 µm away and the polar angle
    strictly increases from vertex to vertex (by 1e-7 to π − 1e-7 rad, far above the rounding
    of the coordinates: the sine of each step, from the cross product) through exactly one turn
    (the ring crosses the +x axis upwards once): each edge then lies inside its own wedge, so no
    two edges can meet except at a shared vertex (a valid polygon, of positive area)."""
    out: list = [[] for _ in range(n)]
    if len(pieces.owner) == 0:
        return out
    which, verts, rel, samples, first, stop, change, simple, vcount, relc, vfirst, vend = _upper_vertices(
        pieces, origins, max_step)
    owners = pieces.owner[first]
    if np.count_nonzero(simple) < len(simple):
        for k in (~simple).nonzero()[0].tolist():
            out[int(owners[k])] = _lower_chain_ring(pieces, origins, which, verts, rel, int(first[k]), int(stop[k]),
                                                    int(vfirst[k]), int(vcount[k]))
        if not simple.any():
            return out
        take = np.repeat(simple, vcount)
        verts, relc, vcount, owners = verts[take], relc[take], vcount[simple], owners[simple]
        vend = vcount.cumsum()
        vfirst = vend - vcount
    nxt = _successor(len(relc)).copy()   # (the cached index, written below)
    nxt[vend - _S_INT_ONE] = vfirst  # each ring closes on its first vertex
    # as complex numbers z: z_next conj(z) = (x x' + y y') + i (x y' − y x'), the dot and cross
    # (relc: _upper_vertices' complex view of rel, or a fancy-indexed copy of it)
    after = relc[nxt]
    turns = after * relc.conj()
    cross = turns.imag
    # a step turns by an angle in (1e-7, π − 1e-7) iff its sine cross / (|z| |z'|) is above 1e-7
    # (sin 1e-7 = 1e-7 to 2e-22), no arctan2 (~180 instructions a vertex)
    margin = cross - _S_MIN_TURN * np.abs(turns)
    radius = np.abs(relc)   # (hypot of the parts, as np.hypot)
    # and with every step in (0, π) a ring turns once iff it crosses the +x axis upwards once
    # (from y < 0 to y ≥ 0; the signs are exact): one crossing per ring in all (≥ 1 each)
    up = relc.imag < _S_ZERO
    up &= after.imag >= _S_ZERO
    if (np.minimum.reduce(margin) > 0.0 and np.minimum.reduce(radius) > _STAR_MIN_RADIUS
            and np.count_nonzero(up) == len(vfirst)):
        ok = None   # (every ring passes: the usual case)
    else:
        ok = np.minimum.reduceat(margin, vfirst) > 0
        ok &= np.minimum.reduceat(radius, vfirst) > _STAR_MIN_RADIUS
        ok &= np.add.reduceat(up, vfirst, dtype=np.int64) == 1
        ok = ok.tolist()
    twice = np.add.reduceat(cross, vfirst).tolist()  # twice the shoelace area about q_i (translation-free)
    if ok is None:
        for i, s, c, a in zip(owners.tolist(), vfirst.tolist(), vcount.tolist(), twice):
            out[i] = (verts[s:s + c], 0.5 * a)
    else:
        for i, good, s, c, a in zip(owners.tolist(), ok, vfirst.tolist(), vcount.tolist(), twice):
            out[i] = (verts[s:s + c], 0.5 * a) if good else None
    return out


_LOWER_MARGIN = 1e-9  # upper vertices at least this far (in w·t) beyond their piece's lower line


def _lower_chain_ring(pieces: PolarPieces, origins: np.ndarray, which: np.ndarray, verts: np.ndarray, rel: np.ndarray,
                      s: int, e: int, v0: int, vn: int):
    """pieces_to_rings for a cell that is one run of pieces over less than a full turn with a
    lower row on every piece (an agent outside its own power cell: a cap of its disk beyond a
    half-plane line): (the ring pieces_to_cells builds, floor frame m; area m²), or None where
    this check cannot prove the ring simple (pieces_to_cells and shapely decide).

    The ring is the upper chain, then the lower chain back.  It is simple when, seen from q_i,
    both chains turn strictly one way (each a radial graph over the same angles; every edge
    lies within one piece's wedge) and every upper vertex but the first lies strictly beyond
    its piece's lower line (β x + γ y > 1 + 1e-9 about q_i), so each upper edge is beyond the
    lower segment of its wedge: the chains meet at most at the run's two ends."""
    p0, p1, lo = pieces.psi0[s:e], pieces.psi1[s:e], pieces.lo[s:e]
    if np.minimum.reduce(lo) < 0 or (e - s > 1 and np.maximum.reduce(p0[1:] - p1[:-1]) > 1e-9) or (
            p0[0] <= 1e-12 and p1[-1] >= TWO_PI - 1e-12):
        return None
    cons = pieces.constraints
    hi = pieces.hi[s:e, None]
    lo = lo[:, None]
    # piece_radii and _unit at both ends of every piece, as pieces_to_cells (identical values)
    ends = np.empty((e - s, 2))
    ends[:, 0] = p0
    ends[:, 1] = p1
    cos_e, sin_e = np.cos(ends), np.sin(ends)
    t_hi = 1.0 / (cons.alpha[hi] + cons.beta[hi] * cos_e + cons.gamma[hi] * sin_e)
    t_lo = 1.0 / (cons.alpha[lo] + cons.beta[lo] * cos_e + cons.gamma[lo] * sin_e)
    qi = origins[pieces.owner[s]]
    n_lo = e - s + 1
    ring = np.empty((vn + 2 + (e - s), 2))
    ring[:vn] = verts[v0:v0 + vn]
    ring[vn, 0] = qi[0] + t_hi[-1, 1] * cos_e[-1, 1]      # hi_end of the last piece
    ring[vn, 1] = qi[1] + t_hi[-1, 1] * sin_e[-1, 1]
    low = np.empty((n_lo, 2))                             # lo_start of every piece, lo_end of the last
    low[:-1, 0] = qi[0] + t_lo[:, 0] * cos_e[:, 0]
    low[:-1, 1] = qi[1] + t_lo[:, 0] * sin_e[:, 0]
    low[-1, 0] = qi[0] + t_lo[-1, 1] * cos_e[-1, 1]
    low[-1, 1] = qi[1] + t_lo[-1, 1] * sin_e[-1, 1]
    ring[vn + 1:] = low[::-1]
    step = np.abs(ring - np.concatenate((ring[1:], ring[:1]))).max(axis=1)
    ring = ring[step > _RING_MERGE]
    if len(ring) < 3:
        return None
    # both chains forwards about q_i: the upper one (to hi_end), then the lower one (to lo_end)
    chains = np.empty((vn + 1 + n_lo, 2))
    chains[:vn] = rel[v0:v0 + vn]
    chains[vn] = (t_hi[-1, 1] * cos_e[-1, 1], t_hi[-1, 1] * sin_e[-1, 1])
    chains[vn + 1:] = low - qi
    x, y = chains[:, 0], chains[:, 1]
    turn = np.arctan2(x[:-1] * y[1:] - y[:-1] * x[1:], x[:-1] * x[1:] + y[:-1] * y[1:])
    turn[vn] = np.inf  # (from the upper chain's end to the lower chain's start: not an edge)
    if np.minimum.reduce(turn) <= _STAR_MIN_TURN or np.minimum.reduce(np.hypot(x, y)) <= _STAR_MIN_RADIUS:
        return None
    if np.add.reduce(turn[:vn]) >= np.pi or np.add.reduce(turn[vn + 1:]) >= np.pi:
        return None
    row = pieces.lo[which[v0 + 1:v0 + vn]]
    beyond = cons.beta[row] * rel[v0 + 1:v0 + vn, 0] + cons.gamma[row] * rel[v0 + 1:v0 + vn, 1]
    if vn > 1 and np.minimum.reduce(beyond) <= 1.0 + _LOWER_MARGIN:
        return None
    rx, ry = ring[:, 0] - qi[0], ring[:, 1] - qi[1]
    area = 0.5 * float(np.add.reduce(rx * np.concatenate((ry[1:], ry[:1])) - ry * np.concatenate((rx[1:], rx[:1]))))
    return (ring, area) if area > 0 else None


def _clean(poly: Polygon) -> BaseGeometry:
    """A valid (Multi)Polygon from a ring that may touch itself by rounding where the upper
    and lower chains meet; slivers below 1e-12 of the largest part are dropped."""
    if poly.is_valid:
        return poly if poly.area > 0 else Polygon()
    fixed = shapely.make_valid(poly)
    parts = [g for g in shapely.get_parts(shapely.get_parts(fixed)) if g.geom_type == "Polygon"]
    if not parts:
        return Polygon()
    biggest = max(g.area for g in parts)
    parts = [g for g in parts if g.area > 1e-12 * biggest]
    return parts[0] if len(parts) == 1 else shapely.union_all(parts)


def upper_nodes(pieces: PolarPieces, origins: np.ndarray, nodes: int = 5):
    """Gauss panels on the upper boundary of every piece: (piece of each panel (Q,), v (Q, k),
    weights (Q, k), B (Q, k, 2), dB (Q, k, 2)), see piece_panels and upper_curve.

    Computed once per pieces, origins and node count and cached on `pieces`: the masses and
    both terms of the laws integrate over the same nodes, so one step evaluates the curves once
    (at small n the cost of a step is the number of numpy calls, not their size)."""
    cache = getattr(pieces, "_nodes", None)
    if cache is not None and cache[0] is origins and cache[1] == nodes:
        return cache[2]
    piece, v, wq = piece_panels(pieces, origins, np.arange(len(pieces.owner)), nodes)
    B, dB = upper_curve(pieces, origins, piece, v)
    out = (piece, v, wq, B, dB)
    pieces._nodes = (origins, nodes, out)  # type: ignore[attr-defined]
    return out


def boundary_nodes(pieces: PolarPieces, origins: np.ndarray, select: np.ndarray, nodes: int = 5):
    """Gauss nodes on the upper boundary of the selected pieces, in panels.

    Returns (piece of each panel (Q,), q (Q, k, 2) floor points, outward normal × ds
    weights (Q, k, 2) [m], ds weights (Q, k) [m]) for ∫ f n ds ≈ Σ f·(n ds), ∫ f ds ≈ Σ f·ds."""
    cache = getattr(pieces, "_nodes", None)
    if cache is not None and cache[0] is origins and cache[1] == nodes:
        piece, _, wq, B, dB = cache[2]  # the masses' nodes (non-uniform φ): take the selected ones
        keep = np.asarray(select, bool)[piece]
        if not keep.all():
            piece, wq, B, dB = piece[keep], wq[keep], B[keep], dB[keep]
    else:
        piece, v, wq = piece_panels(pieces, origins, np.flatnonzero(select), nodes)
        B, dB = upper_curve(pieces, origins, piece, v)
    q = origins[pieces.owner[piece]][:, None, :] + B
    # Outward normal of a counter-clockwise (in ψ) boundary is the tangent turned by −90°;
    # the parameter may run against ψ (hyperbola τ), so orient by the radial direction.
    nrm = dB[..., ::-1] * _TURN_BACK
    flip = np.sign((nrm * B).sum(axis=-1, keepdims=True))
    flip[flip == 0] = 1.0
    nds = nrm * flip * wq[..., None]
    ds = np.hypot(dB[..., 0], dB[..., 1]) * wq
    return piece, q, nds, ds
