"""The anisotropic scheme's cells W_i and common region W_c (24) by walking the pattern
boundaries: numpy only, no polygon overlay (spec coverage-math.md §3; the anisotropic module's
GEOS arrangement is the reference this is tested against, and the fallback).

Floor frame, metres. Input: every agent's placed polygon S_i as a counter-clockwise ring of
vertices (concatenated, `starts` offsets), Ω's counter-clockwise vertices, which patterns may
reach ∂Ω, and the intersecting pattern pairs.

1. Crossings. For each candidate pair (pattern_crossings, also the neighbour test of
   place_patterns), the edges of one polygon that meet the band in which the other polygon's
   boundary lies (in the other's normalised frame for an ellipse polygon, where it is regular
   and each edge spans one angular sector: only the sectors an edge spans are tested) are
   tested exactly against the other's edges. Ω's few long edges are tested against the edges of
   the patterns that reach ∂Ω whose ends are not strictly on one side of the edge's line. At a
   proper crossing of two counter-clockwise rings one of them enters the other and the other
   one leaves: the sign of the edges' cross product says which.
2. Cover. Along each ring the crossings are sorted; between two consecutive ones (an arc) the
   set of other patterns containing the arc is constant, and changes by one pattern at each
   crossing. It is known at the ring's first vertex: inside S_j if the first crossing with ∂S_j
   leaves S_j; with no crossing, a point-in-polygon test (containment of one pattern in another,
   or of a pattern in Ω). Only the count c of covering patterns, the sum s of their indices
   (= the one pattern when c = 1) and inside-Ω are carried.
3. Which arcs bound which cell. An arc of ∂S_r inside Ω: c = 0 bounds W_r (forward); c = 1
   separates W_s (the arc reversed: W_s lies outside S_r) from W_c (forward). An arc of ∂Ω:
   c = 1 bounds W_s, c ≥ 2 bounds W_c (forward). At a crossing (in general position) every
   cell has exactly one arc arriving and one leaving, so "the arc of the same cell that starts
   where this one ends" is a permutation; its cycles, found by pointer jumping, are the rings
   (counter-clockwise: shells; clockwise: holes, given to the smallest shell of the cell that
   contains them).

General position is checked, not assumed: a vertex within 1e-9 (relative to the edge) of
another boundary, (nearly) parallel overlapping edges, two crossings at one point, crossings
that do not alternate in/out, a crossing without exactly one successor per cell, or a
degenerate ring make `walk_cells` return None, and the caller uses the GEOS arrangement.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

_T_EPS = 1e-9         # crossing parameters this close to an edge's end: a vertex on a boundary
_PARALLEL = 1e-7      # |sin| of the angle between two edges below which they count as parallel
_POS_EPS = 1e-9       # two crossings this close along a ring (in edge units): one point
_EMPTY = Polygon()    # shared immutable empty cell


@dataclass(frozen=True)
class Crossings:
    """Proper crossings of pattern polygon edges (edge indices into the concatenated vertices)."""

    ea: np.ndarray          # (c,) edge of one ring (from vertex ea to the ring's next vertex)
    eb: np.ndarray          # (c,) edge of another ring
    t: np.ndarray           # (c,) crossing at ea's start + t (ea's end − start), 0 < t < 1
    u: np.ndarray           # (c,) the same along eb
    d: np.ndarray           # (c,) cross(ea's direction, eb's direction): < 0 where ea enters eb's ring
    degenerate: bool        # some edge touches another boundary: the walk is not applicable


def _exact_tests(pts, nxt, ea, eb):
    """(proper (q,) bool, degenerate (q,) bool, t, u, d) for candidate edge pairs: proper
    crossings strictly inside both edges, and degenerate pairs (an end on or within 1e-9 of the
    other edge, or (nearly) collinear overlapping edges)."""
    p = pts[ea]
    r = pts[nxt[ea]] - p
    s = pts[nxt[eb]] - pts[eb]
    w = pts[eb] - p
    d = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    lr = np.hypot(r[:, 0], r[:, 1])
    ls = np.hypot(s[:, 0], s[:, 1])
    un = w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]
    par = np.abs(d) <= _PARALLEL * lr * ls
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * s[:, 1] - w[:, 1] * s[:, 0]) / d
        u = un / d
    lo, hi = -_T_EPS, 1.0 + _T_EPS
    touch = ~par & (t >= lo) & (t <= hi) & (u >= lo) & (u <= hi)
    proper = touch & (t > _T_EPS) & (t < 1.0 - _T_EPS) & (u > _T_EPS) & (u < 1.0 - _T_EPS)
    degenerate = touch != proper                       # a vertex on (or next to) another edge
    pi = np.nonzero(par & (np.abs(un) <= _PARALLEL * lr * np.maximum(lr, ls)))[0]
    if len(pi):
        # (Nearly) parallel: degenerate when (nearly) collinear and overlapping.
        rr = lr[pi] ** 2
        t0 = (w[pi, 0] * r[pi, 0] + w[pi, 1] * r[pi, 1]) / rr
        t1 = t0 + (s[pi, 0] * r[pi, 0] + s[pi, 1] * r[pi, 1]) / rr
        degenerate[pi] |= np.maximum(np.minimum(t0, t1), 0.0) <= np.minimum(np.maximum(t0, t1), 1.0) + _T_EPS
    return proper, degenerate, t, u, d


def _rings(starts: np.ndarray):
    """(ring of each vertex, next vertex of each vertex) for rings starts[i]:starts[i+1]."""
    T = int(starts[-1])
    ring_of = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    nxt = np.arange(1, T + 1)
    nxt[starts[1:] - 1] = starts[:-1]
    return ring_of, nxt


def pattern_crossings(vertices: np.ndarray, starts: np.ndarray, pairs: np.ndarray, frames: "Frames"):
    """For candidate pairs (p, 2) of patterns, i < j, sorted: (crossing (p,) bool: their
    polygons' boundaries cross, touching (p,) bool: they touch or nearly do (decide with
    GEOS), the raw crossings for restrict_crossings).

    Pairs that neither cross nor touch are apart or one polygon contains the other."""
    T = int(starts[-1])
    n = len(starts) - 1
    ring_of, nxt = _rings(starts)
    ea, eb = _candidate_edges(vertices, nxt, starts, T, 0, np.zeros(n, dtype=bool), pairs, frames)
    proper, degenerate, t, u, d = _exact_tests(vertices, nxt, ea, eb)
    keys = pairs[:, 0] * n + pairs[:, 1]
    ra, rb = ring_of[ea], ring_of[eb]
    which = np.searchsorted(keys, np.minimum(ra, rb) * n + np.maximum(ra, rb))
    crossing = np.bincount(which[proper], minlength=len(pairs)) > 0
    touching = np.bincount(which[degenerate], minlength=len(pairs)) > 0
    c = np.nonzero(proper)[0]
    return crossing, touching, (c, which, degenerate, ea, eb, t, u, d)


def restrict_crossings(found, keep_pair: np.ndarray) -> Crossings:
    """The Crossings of the pairs kept (intersecting), from pattern_crossings' raw result."""
    c, which, degenerate, ea, eb, t, u, d = found
    c = c[keep_pair[which[c]]]
    return Crossings(ea[c], eb[c], t[c], u[c], d[c], bool((degenerate & keep_pair[which]).any()))


def walk_cells(vertices: np.ndarray, starts: np.ndarray, omega: np.ndarray, reach: np.ndarray,
               pairs: np.ndarray, crossings: Crossings) -> tuple[np.ndarray, object, np.ndarray] | None:
    """(W_i (n,) object array, W_c, areas (n + 1,): |W_i| then |W_c|) or None (not in general
    position: use the overlay). vertices (T, 2): the patterns' CCW rings, ring i is
    vertices[starts[i]:starts[i+1]]; omega (k, 2) CCW; reach (n,) bool: S_i may leave Ω (the
    others lie strictly inside it); pairs (p, 2) i < j with S_i ∩ S_j ≠ ∅; crossings: those
    pairs' boundary crossings (pattern_crossings)."""
    if crossings.degenerate:
        return None
    n = len(starts) - 1
    T = int(starts[-1])
    k = len(omega)
    # Ω is ring n, its vertices after the patterns'.
    pts = np.concatenate([vertices, omega])
    starts_all = np.append(starts, T + k)
    size = np.diff(starts_all)
    ring_of, nxt = _rings(starts_all)

    # --- Ω's crossings (exact tests), after the patterns' own
    ea, eb = _candidate_edges(pts, nxt, starts, T, k, reach, np.zeros((0, 2), dtype=np.int64), None)
    proper, degenerate, t, u, d = _exact_tests(pts, nxt, ea, eb)
    if degenerate.any():
        return None
    ea = np.concatenate([crossings.ea, ea[proper]])
    eb = np.concatenate([crossings.eb, eb[proper]])
    t = np.concatenate([crossings.t, t[proper]])
    u = np.concatenate([crossings.u, u[proper]])
    d = np.concatenate([crossings.d, d[proper]])
    nc = len(ea)
    ra, rb = ring_of[ea], ring_of[eb]

    # --- events: each crossing on both rings (node = crossing), by (ring, other ring, position)
    ev_ring = np.concatenate([ra, rb])
    ev_other = np.concatenate([rb, ra])
    ev_pos = np.concatenate([ea - starts_all[ra] + t, eb - starts_all[rb] + u])
    ev_enter = np.concatenate([d < 0, d > 0])           # moving along the ring: entering the other
    g = np.lexsort((ev_pos, ev_other, ev_ring))
    g_ring, g_other, g_enter = ev_ring[g], ev_other[g], ev_enter[g]
    key = g_ring * (n + 1) + g_other
    first = _run_starts(key)
    if (~first[1:] & (g_enter[1:] == g_enter[:-1])).any() or \
            (np.diff(np.concatenate((np.nonzero(first)[0], [2 * nc]))) % 2).any():
        return None                                     # crossings that do not alternate in/out
    has_key = key[first]                                # sorted: the (ring, other) pairs that cross

    # --- cover at each ring's vertex 0: inside the other when the first crossing with it leaves it
    f_ring, f_other, inside0 = g_ring[first], g_other[first], ~g_enter[first]
    by_pat = inside0 & (f_other < n)
    start_c = np.bincount(f_ring[by_pat], minlength=n + 1)
    start_s = np.bincount(f_ring[by_pat], weights=f_other[by_pat], minlength=n + 1).astype(np.int64)
    start_in = np.zeros(n + 1, dtype=bool)              # pattern rings: inside Ω at vertex 0
    start_in[f_ring[inside0 & (f_other == n)]] = True
    start_in[:n][~reach] = True
    # Pairs that do not cross: one inside the other (or apart). Ω and the patterns that reach
    # it without crossing ∂Ω likewise.
    ro = np.nonzero(reach)[0]
    qi = np.concatenate([pairs[:, 0], pairs[:, 1], ro, np.full(len(ro), n)]).astype(np.int64)
    qj = np.concatenate([pairs[:, 1], pairs[:, 0], np.full(len(ro), n), ro]).astype(np.int64)
    qk = qi * (n + 1) + qj
    at = np.searchsorted(has_key, qk)
    crossing = (at < len(has_key)) & (has_key[np.minimum(at, len(has_key) - 1)] == qk) if len(has_key) else \
        np.zeros(len(qk), dtype=bool)
    qi, qj = qi[~crossing], qj[~crossing]
    if len(qi):
        inside = _inside(pts[starts_all[qi]], qj, pts, nxt, starts_all, size)
        sel = inside & (qj < n)
        start_c += np.bincount(qi[sel], minlength=n + 1)
        start_s += np.bincount(qi[sel], weights=qj[sel], minlength=n + 1).astype(np.int64)
        start_in[qi[inside & (qj == n)]] = True

    # --- along each ring: events in order; a ring that crosses nothing gets one at vertex 0
    lone = np.ones(n + 1, dtype=bool)
    lone[ev_ring] = False
    lone = np.nonzero(lone)[0]
    nl = len(lone)
    ev_ring = np.concatenate([ev_ring, lone])
    ev_other = np.concatenate([ev_other, np.full(nl, -1)])
    ev_pos = np.concatenate([ev_pos, np.zeros(nl)])
    ev_enter = np.concatenate([ev_enter, np.zeros(nl, dtype=bool)])
    ev_node = np.concatenate([np.arange(nc), np.arange(nc), nc + np.arange(nl)])
    o = np.lexsort((ev_pos, ev_ring))
    ev_ring, ev_other, ev_pos, ev_enter, ev_node = ev_ring[o], ev_other[o], ev_pos[o], ev_enter[o], ev_node[o]
    E = len(ev_ring)
    same = ev_ring[1:] == ev_ring[:-1]
    if (same & (ev_pos[1:] - ev_pos[:-1] < _POS_EPS)).any():
        return None                                     # three boundaries through one point
    ring_first = np.concatenate(([True], ~same))
    first_idx = np.maximum.accumulate(np.where(ring_first, np.arange(E), 0))
    step = np.where(ev_enter, 1, -1)
    pat = (ev_other >= 0) & (ev_other < n)
    dc = np.where(pat, step, 0)
    cc = _segment_cumsum(dc, first_idx) + start_c[ev_ring]      # covering patterns, after each event
    cs = _segment_cumsum(dc * ev_other, first_idx) + start_s[ev_ring]
    cw = _segment_cumsum(np.where(ev_other == n, step, 0), first_idx) + start_in[ev_ring]
    to_ev = np.arange(1, E + 1)                         # the arc after event e ends at the next one
    last = np.concatenate((~same, [True]))
    to_ev[last] = first_idx[last]

    # --- which arcs bound which cell: forward (left side) and reversed (W_s outside S_r)
    is_pat = ev_ring < n
    inner = is_pat & (cw > 0)
    fwd_cell = np.full(E, -1, dtype=np.int64)
    own = inner & (cc == 0)
    fwd_cell[own] = ev_ring[own]
    one = inner & (cc == 1)
    fwd_cell[one | (~is_pat & (cc >= 2))] = n
    om1 = ~is_pat & (cc == 1)
    fwd_cell[om1] = cs[om1]
    fa = np.nonzero(fwd_cell >= 0)[0]
    rv = np.nonzero(one)[0]
    arc = np.concatenate([fa, rv])
    cell = np.concatenate([fwd_cell[fa], cs[rv]])
    fwd = np.arange(len(arc)) < len(fa)
    A = len(arc)
    if A == 0:
        return np.full(n, _EMPTY, dtype=object), _EMPTY, np.zeros(n + 1)
    if cell.min() < 0 or cell.max() > n:
        return None
    nodes = nc + nl
    node_from, node_to = ev_node[arc], ev_node[to_ev[arc]]
    skey = cell * nodes + np.where(fwd, node_from, node_to)
    ekey = cell * nodes + np.where(fwd, node_to, node_from)
    so = np.argsort(skey)
    sk = skey[so]
    if (sk[1:] == sk[:-1]).any():
        return None
    hit = np.minimum(np.searchsorted(sk, ekey), A - 1)
    if (sk[hit] != ekey).any():
        return None
    nxt_arc = so[hit]
    if (np.bincount(nxt_arc, minlength=A) != 1).any():
        return None
    label, rank = _cycles(nxt_arc)

    # --- coordinates of every ring: its arcs in order, each as its first point + inner vertices
    o = np.lexsort((-rank, label))
    a_ev, a_fwd, cyc_of = arc[o], fwd[o], label[o]
    a_to = to_ev[a_ev]
    a_ring = ev_ring[a_ev]
    m = size[a_ring]
    p_from, p_to = ev_pos[a_ev], ev_pos[a_to]
    e_from = p_from.astype(np.int64)                    # floor: positions are >= 0
    e_to = p_to.astype(np.int64)
    n_int = np.mod(e_to - e_from, m)
    around = (n_int == 0) & (p_to <= p_from)
    n_int[around] = m[around]
    pseudo = ev_other[a_ev] < 0                         # whole ring from vertex 0
    n_int -= pseudo
    node_pt = np.concatenate([T + k + np.arange(nc), starts_all[lone]])
    first_pt = node_pt[ev_node[np.where(a_fwd, a_ev, a_to)]]
    lens = 1 + n_int
    rep = np.repeat(np.arange(A), lens)
    off = np.cumsum(lens) - lens
    i_in = np.arange(len(rep)) - off[rep]
    base = starts_all[a_ring]
    vert = np.where(a_fwd[rep], e_from[rep] + i_in, e_to[rep] + (1 - pseudo[rep]) - i_in)
    idx = np.where(i_in == 0, first_pt[rep], base[rep] + np.mod(vert, m[rep]))
    cyc = cyc_of[rep]
    cross_pts = pts[ea] + t[:, None] * (pts[nxt[ea]] - pts[ea])
    xy = np.concatenate([pts, cross_pts])[idx]
    ncyc = int(cyc_of[-1]) + 1
    cyc_cell = np.empty(ncyc, dtype=np.int64)
    cyc_cell[cyc_of] = cell[o]
    cyc_start = np.nonzero(_run_starts(cyc))[0]
    cyc_len = np.diff(np.concatenate((cyc_start, [len(cyc)])))
    if (cyc_len < 3).any():
        return None
    # signed area of each ring (shoelace about its first point: no cancellation far from 0)
    nxt_xy = np.arange(1, len(idx) + 1)
    nxt_xy[cyc_start + cyc_len - 1] = cyc_start
    rel = xy - np.repeat(xy[cyc_start], cyc_len, axis=0)
    area = 0.5 * np.add.reduceat(rel[:, 0] * rel[nxt_xy, 1] - rel[nxt_xy, 0] * rel[:, 1], cyc_start)
    if (area == 0).any():
        return None
    rings = shapely.linearrings(xy, indices=cyc)
    cells, common = _assemble(rings, cyc_cell, area, xy[cyc_start], n)
    if cells is None:
        return None
    return cells, common, np.bincount(cyc_cell, weights=area, minlength=n + 1)


@dataclass(frozen=True)
class Frames:
    """Per agent: the pattern's placement and a frame in which its polygon's boundary lies in an
    annulus about the origin: for an ellipse polygon the normalised frame ((x, y) − offset)/(a, b)
    of the body frame, where the polygon is regular (vertex k at angle 2πk/res); for any other
    polygon the body frame itself, between its inner and outer radius."""

    positions: np.ndarray   # (n, 2) q_i (m)
    cos: np.ndarray         # (n,) cos θ_i
    sin: np.ndarray         # (n,) sin θ_i
    ellipse: np.ndarray     # (n,) bool: a regular polygon in the normalised frame
    offset: np.ndarray      # (n, 2) body-frame centre (0 for other polygons)
    scale: np.ndarray       # (n, 2) 1/a, 1/b (1 for other polygons)
    band: np.ndarray        # (n, 2) inner, outer radius of the polygon's boundary in that frame
    chord: np.ndarray       # (n,) longest edge of the polygon (m)


def _candidate_edges(pts, nxt, starts, T, k, reach, pairs, frames: Frames):
    """(edge, edge) index pairs that may cross or touch, for the exact test.

    For each intersecting pair, the edges of one pattern (i) that meet the band of the other's
    (j) boundary in j's frame; if j is an ellipse polygon, only j's edges in the angular span of
    such an edge (edge m spans the angles [2πm, 2π(m+1)]/res), otherwise all of j's (few)
    edges. For Ω: the edges of the patterns that reach ∂Ω whose ends are not strictly on one
    side of an edge's line."""
    out_a, out_b = [], []
    n = len(starts) - 1
    m0 = int(starts[1] - starts[0]) if n else 0
    # every polygon with m0 vertices: they are the rows of one (n, m0, 2) view, and a row gather
    # costs less than an (P, m) fancy index
    rows = pts[:T].reshape(n, m0, 2) if n and T == n * m0 and (np.diff(starts) == m0).all() else None
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        swap = ~frames.ellipse[b] & frames.ellipse[a]        # j: the ellipse when there is one
        i = np.where(swap, b, a)
        j = np.where(swap, a, b)
        m_i = starts[i + 1] - starts[i]
        sizes = m_i[:1] if (m_i == m_i[0]).all() else np.unique(m_i)
        for m in sizes:
            ig, jg = (i, j) if len(sizes) == 1 else (i[m_i == m], j[m_i == m])
            xy = rows[ig] if rows is not None else pts[starts[ig][:, None] + np.arange(m)]    # (P, m, 2) i's vertices
            q = frames.positions[jg]
            dx = xy[..., 0] - q[:, 0:1]
            dy = xy[..., 1] - q[:, 1:2]
            c, sn = frames.cos[jg][:, None], frames.sin[jg][:, None]
            off, sc = frames.offset[jg], frames.scale[jg]
            ux = (c * dx + sn * dy - off[:, 0:1]) * sc[:, 0:1]  # R_j^T (p − q_j), then normalised
            uy = (c * dy - sn * dx - off[:, 1:2]) * sc[:, 1:2]
            # Stage 1 (every edge, cheap): an edge is within half its length of one of its ends,
            # so it can meet the band only if min(ρ_A, ρ_B) − L/2 <= ρ_out and max >= ρ_in.
            ra2 = ux * ux + uy * uy
            rb2 = np.concatenate([ra2[:, 1:], ra2[:, :1]], axis=1)
            band = frames.band[jg]
            lo_r2 = (band[:, 0:1] * (1 - 1e-7)) ** 2
            reach_r = band[:, 1:2] * (1 + 1e-7) + 0.5 * frames.chord[ig, None] * frames.scale[jg].max(axis=1)[:, None]
            pc, kc = np.nonzero((np.maximum(ra2, rb2) >= lo_r2) & (np.minimum(ra2, rb2) <= reach_r * reach_r))
            # Stage 2 (the few left): the segment's exact distance from the centre.
            k1 = (kc + 1) % m
            Ax, Ay = ux[pc, kc], uy[pc, kc]
            Bx, By = ux[pc, k1], uy[pc, k1]
            Dx, Dy = Bx - Ax, By - Ay
            dd = Dx * Dx + Dy * Dy
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = np.clip((Ax * Dx + Ay * Dy) / -dd, 0.0, 1.0)
            tt[~(dd > 0)] = 0.0
            Px, Py = Ax + tt * Dx, Ay + tt * Dy
            pmin2 = Px * Px + Py * Py
            hi_r = band[pc, 1] * (1 + 1e-7)
            keep = pmin2 <= hi_r * hi_r
            pc, kc, Ax, Ay, Bx, By, pmin2 = pc[keep], kc[keep], Ax[keep], Ay[keep], Bx[keep], By[keep], pmin2[keep]
            jc = jg[pc]
            m_j = starts[jc + 1] - starts[jc]
            first = np.zeros(len(pc), dtype=np.int64)
            count = m_j.copy()
            ell = frames.ellipse[jc]
            if ell.any():
                e = np.nonzero(ell)[0]
                ta = np.arctan2(Ay[e], Ax[e])
                tb = np.arctan2(By[e], Bx[e])
                delta = np.mod(tb - ta + np.pi, 2 * np.pi) - np.pi
                sector = 2 * np.pi / m_j[e]
                k0 = np.floor((ta + np.minimum(delta, 0.0)) / sector).astype(np.int64) - 1
                k1 = np.floor((ta + np.maximum(delta, 0.0)) / sector).astype(np.int64) + 1
                cnt = k1 - k0 + 1
                full = (pmin2[e] < 0.25 * lo_r2[pc[e], 0]) | (cnt >= m_j[e])   # passes near the centre: all edges
                first[e] = np.where(full, 0, k0)
                count[e] = np.where(full, m_j[e], cnt)
            ri = np.repeat(np.arange(len(pc)), count)
            kk = np.arange(len(ri)) - np.repeat(np.cumsum(count) - count, count)
            out_a.append((starts[ig][pc] + kc)[ri])
            out_b.append(starts[jc][ri] + np.mod(first[ri] + kk, m_j[ri]))
    r = np.nonzero(reach)[0]
    if len(r) and k:
        omega = pts[T:]
        d = np.concatenate((omega[1:], omega[:1])) - omega
        nrm = np.stack([d[:, 1], -d[:, 0]], axis=1)
        off = (omega * nrm).sum(axis=1)
        tol = 1e-9 * np.hypot(nrm[:, 0], nrm[:, 1]) * (1.0 + float(np.abs(pts).max()))
        m_r = starts[r + 1] - starts[r]
        for m in (m_r[:1] if (m_r == m_r[0]).all() else np.unique(m_r)):
            rg = r[m_r == m]
            xy = rows[rg] if rows is not None else pts[starts[rg][:, None] + np.arange(m)]
            f = xy @ nrm.T - off                                        # (R, m, k): > 0 outside the line
            f1 = np.concatenate([f[:, 1:], f[:, :1]], axis=1)
            rr, kk, mm = np.nonzero((np.minimum(f, f1) <= tol) & (np.maximum(f, f1) >= -tol))
            out_a.append(starts[rg][rr] + kk)
            out_b.append(T + mm)
    if not out_a:
        z = np.zeros(0, dtype=np.int64)
        return z, z
    return np.concatenate(out_a).astype(np.int64), np.concatenate(out_b).astype(np.int64)


def _run_starts(a: np.ndarray) -> np.ndarray:
    """(len(a),) bool: where a run of equal values starts (np.r_ costs more than the test at small n)."""
    out = np.empty(len(a), dtype=bool)
    if len(a):
        out[0] = True
        np.not_equal(a[1:], a[:-1], out=out[1:])
    return out


def _ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Concatenation of arange(lo[i], hi[i])."""
    cnt = hi - lo
    return np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(int(cnt.sum()))


def _segment_cumsum(d: np.ndarray, first_idx: np.ndarray) -> np.ndarray:
    """Inclusive cumulative sums of d restarting at each segment's first index."""
    if len(d) == 0:
        return np.zeros(0, dtype=np.int64)
    cs = np.cumsum(d)
    before = np.where(first_idx > 0, cs[np.maximum(first_idx - 1, 0)], 0)
    return cs - before


def _inside(points: np.ndarray, rings: np.ndarray, pts, nxt, starts_all, size) -> np.ndarray:
    """points (q, 2) strictly inside ring rings[i] (crossing number; never on a boundary here)."""
    m = size[rings]
    rep = np.repeat(np.arange(len(rings)), m)
    e = _ranges(starts_all[rings], starts_all[rings] + m)
    a, b = pts[e], pts[nxt[e]]
    px, py = points[rep, 0], points[rep, 1]
    straddle = (a[:, 1] > py) != (b[:, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xcross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    hit = straddle & (px < xcross)
    return (np.bincount(rep, weights=hit, minlength=len(rings)) % 2) == 1


def _cycles(nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a permutation: each element's cycle label (dense 0..) and its rank along the cycle
    counted from the end (the cycle's smallest element has the largest rank), by pointer jumping."""
    A = len(nxt)
    if A == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ar = np.arange(A)
    lab = ar.copy()
    p = nxt.copy()
    span = 1
    while span < A:
        lab = np.minimum(lab, lab[p])
        p = p[p]
        span *= 2
    root = lab == ar
    p = nxt.copy()
    p[root[nxt]] = ar[root[nxt]]                # the element before each root ends its list
    rank = (p != ar).astype(np.int64)
    span = 1
    while span < A:
        rank = rank + rank[p]
        p = p[p]
        span *= 2
    dense = np.cumsum(root) - 1
    return dense[lab], rank


def _assemble(rings, ring_cell, area, first_xy, n):
    """(W_i (n,), W_c) from rings (CCW shells, CW holes) by cell; (None, None) if a hole has no shell."""
    shell = area > 0
    if shell.all():
        polys, poly_cell = shapely.polygons(rings), ring_cell
    else:
        # each hole goes to its cell's only shell, else to the smallest shell containing it
        owner = np.arange(len(rings))
        shell_idx = np.nonzero(shell)[0]
        holes = np.nonzero(~shell)[0]
        n_shells = np.bincount(ring_cell[shell_idx], minlength=n + 1)
        only = np.full(n + 1, -1)
        only[ring_cell[shell_idx]] = shell_idx
        one = n_shells[ring_cell[holes]] == 1
        owner[holes[one]] = only[ring_cell[holes[one]]]
        multi = holes[~one]
        if len(multi):
            # candidate (hole, shell) pairs of one cell whose bounding box holds the hole's point
            box = shapely.bounds(rings[shell_idx])
            hc = ring_cell[multi]
            so = np.argsort(ring_cell[shell_idx], kind="stable")
            sc = ring_cell[shell_idx][so]
            lo_, hi_ = np.searchsorted(sc, hc), np.searchsorted(sc, hc, side="right")
            cnt = hi_ - lo_
            hr = np.repeat(np.arange(len(multi)), cnt)
            cand = so[_ranges(lo_, hi_)]
            x, y = first_xy[multi[hr], 0], first_xy[multi[hr], 1]
            b = box[cand]
            ok = (b[:, 0] < x) & (x < b[:, 2]) & (b[:, 1] < y) & (y < b[:, 3])
            hr, cand, x, y = hr[ok], cand[ok], x[ok], y[ok]
            inside = shapely.contains_xy(shapely.polygons(rings[shell_idx[cand]]), x, y)
            hr, cand = hr[inside], cand[inside]
            if len(np.unique(hr)) != len(multi):
                return None, None
            # the smallest containing shell
            o = np.lexsort((area[shell_idx[cand]], hr))
            hr, cand = hr[o], cand[o]
            firsts = _run_starts(hr)
            owner[multi[hr[firsts]]] = shell_idx[cand[firsts]]
        order = np.lexsort((~shell, owner))             # each shell, then its holes
        own = owner[order]
        new = _run_starts(own)
        polys = shapely.polygons(rings[order], indices=np.cumsum(new) - 1)
        poly_cell = ring_cell[own[new]]
    per_cell = np.bincount(poly_cell, minlength=n + 1)
    out = np.full(n + 1, _EMPTY, dtype=object)
    single = per_cell[poly_cell] == 1
    out[poly_cell[single]] = polys[single]
    if not single.all():
        mc = poly_cell[~single]
        o = np.argsort(mc, kind="stable")
        mc = mc[o]
        new = _run_starts(mc)
        out[mc[new]] = shapely.multipolygons(polys[~single][o], indices=np.cumsum(new) - 1)
    return out[:n], out[n]

