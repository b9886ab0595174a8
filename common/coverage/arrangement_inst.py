"""The anisotropic scheme's cells W_i and common region W_c (24) by walking the pattern
boundaries: numpy only, no polygon overlay (spec coverage-math.md §3; the anisotropic module's
GEOS arrangement is the reference this is tested against, and the fallback).

Floor frame, metres. Input: every agent's placed polygon S_i as a counter-clockwise ring of
vertices (concatenated, `starts` offsets), Ω's counter-clockwise vertices, which patterns may
reach ∂Ω, and the intersecting pattern pairs.

1. Crossings. The edges of all rings are put in a uniform bucket grid (cell ≈ twice the mean
   edge extent); edges of different rings sharing a bucket are tested exactly (each pair once,
   in the first bucket both touch). Ω's few long edges are tested against every edge of the
   patterns that reach ∂Ω. At a proper crossing of two counter-clockwise rings one of them
   enters the other and the other one leaves: the sign of the edges' cross product says which.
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
from shapely.geometry import MultiPolygon, Polygon

_T_EPS = 1e-9         # crossing parameters this close to an edge's end: a vertex on a boundary
_PARALLEL = 1e-7      # |sin| of the angle between two edges below which they count as parallel
_POS_EPS = 1e-9       # two crossings this close along a ring (in edge units): one point


import time as _time
_TICKS=[]
def _tick(name):
    _TICKS.append((name,_time.thread_time()))


def walk_cells(vertices: np.ndarray, starts: np.ndarray, omega: np.ndarray, reach: np.ndarray,
               pairs: np.ndarray, frames: "Frames") -> tuple[np.ndarray, object, np.ndarray] | None:
    """(W_i (n,) object array, W_c, areas (n + 1,): |W_i| then |W_c|) or None (not in general
    position: use the overlay). vertices (T, 2): the patterns' CCW rings, ring i is
    vertices[starts[i]:starts[i+1]]; omega (k, 2) CCW; reach (n,) bool: S_i may leave Ω (the
    others lie strictly inside it); pairs (p, 2) i < j with S_i ∩ S_j ≠ ∅."""
    n = len(starts) - 1
    T = int(starts[-1])
    k = len(omega)
    # Ω is ring n, its vertices after the patterns'.
    pts = np.concatenate([vertices, omega])
    starts_all = np.append(starts, T + k)
    size = np.diff(starts_all)
    ring_of = np.repeat(np.arange(n + 1), size)
    local = np.arange(T + k) - starts_all[ring_of]
    nxt = np.arange(1, T + k + 1)
    nxt[starts_all[1:] - 1] = starts_all[:-1]

    _tick('ea, eb = _candidate_edges(pt')
    ea, eb = _candidate_edges(pts, nxt, ring_of, starts, T, k, reach, pairs, frames)
    _tick('# --- exact crossing tests')
    # --- exact crossing tests
    p = pts[ea]
    r = pts[nxt[ea]] - p
    q = pts[eb]
    s = pts[nxt[eb]] - q
    w = q - p
    d = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
    tn = w[:, 0] * s[:, 1] - w[:, 1] * s[:, 0]
    un = w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]
    lr = np.hypot(r[:, 0], r[:, 1])
    ls = np.hypot(s[:, 0], s[:, 1])
    par = np.abs(d) <= _PARALLEL * lr * ls
    with np.errstate(divide="ignore", invalid="ignore"):
        t = tn / d
        u = un / d
    lo, hi = -_T_EPS, 1.0 + _T_EPS
    touch = ~par & (t >= lo) & (t <= hi) & (u >= lo) & (u <= hi)
    proper = touch & (t > _T_EPS) & (t < 1.0 - _T_EPS) & (u > _T_EPS) & (u < 1.0 - _T_EPS)
    if (touch & ~proper).any():
        return None                                     # a vertex on (or next to) another edge
    if par.any():
        # (Nearly) parallel: degenerate when (nearly) collinear and overlapping.
        pi = np.nonzero(par)[0]
        near_line = np.abs(un[pi]) <= _PARALLEL * lr[pi] * np.maximum(lr[pi], ls[pi]) + 1e-300
        if near_line.any():
            pi = pi[near_line]
            rr = lr[pi] ** 2
            t0 = (w[pi, 0] * r[pi, 0] + w[pi, 1] * r[pi, 1]) / rr
            t1 = t0 + (s[pi, 0] * r[pi, 0] + s[pi, 1] * r[pi, 1]) / rr
            if (np.maximum(np.minimum(t0, t1), 0.0) <= np.minimum(np.maximum(t0, t1), 1.0) + _T_EPS).any():
                return None
    c = np.nonzero(proper)[0]
    ea, eb, t, u, d = ea[c], eb[c], t[c], u[c], d[c]
    cross_pts = p[c] + t[:, None] * r[c]
    nc = len(c)

    _tick('# --- events: each crossing ')
    # --- events: each crossing on both rings (node id = crossing index)
    ev_ring = np.concatenate([ring_of[ea], ring_of[eb]])
    ev_other = np.concatenate([ring_of[eb], ring_of[ea]])
    ev_pos = np.concatenate([local[ea] + t, local[eb] + u])
    ev_enter = np.concatenate([d < 0, d > 0])           # moving along ring: entering the other
    ev_node = np.concatenate([np.arange(nc), np.arange(nc)])
    order = np.lexsort((ev_pos, ev_ring))
    ev_ring, ev_other, ev_pos, ev_enter, ev_node = (ev_ring[order], ev_other[order], ev_pos[order],
                                                    ev_enter[order], ev_node[order])
    E = len(ev_ring)
    same_ring = ev_ring[1:] == ev_ring[:-1]
    if (same_ring & (ev_pos[1:] - ev_pos[:-1] < _POS_EPS)).any():
        return None                                     # three boundaries through one point

    _tick("# --- cover at each ring's f")
    # --- cover at each ring's first vertex
    key = ev_ring * (n + 1) + ev_other
    by_key = np.argsort(key, kind="stable")             # events per (ring, other), in ring order
    key_k = key[by_key]
    enter_k = ev_enter[by_key]
    first = np.r_[True, key_k[1:] != key_k[:-1]]
    gsize = np.diff(np.r_[np.nonzero(first)[0], E])
    if (gsize % 2).any() or (~first[1:] & (enter_k[1:] == enter_k[:-1])).any():
        return None                                     # crossings that do not alternate in/out
    # inside the other at the first vertex when the first crossing with it leaves it
    f_ring, f_other = ev_ring[by_key][first], ev_other[by_key][first]
    inside0 = ~enter_k[first]
    start_c = np.zeros(n + 1, dtype=np.int64)           # covering patterns at vertex 0
    start_s = np.zeros(n + 1, dtype=np.int64)           # their index sum
    start_in = np.zeros(n + 1, dtype=bool)              # pattern rings: inside Ω at vertex 0
    sel = inside0 & (f_other < n)
    np.add.at(start_c, f_ring[sel], 1)
    np.add.at(start_s, f_ring[sel], f_other[sel])
    start_in[f_ring[inside0 & (f_other == n)]] = True
    has_key = np.zeros(0, dtype=np.int64) if E == 0 else key_k[first]
    # Pairs without crossings: one pattern inside the other (or disjoint polygons' envelopes).
    qi, qj = [], []
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        for x, y in ((a, b), (b, a)):
            m = ~np.isin(x * (n + 1) + y, has_key)
            qi.append(x[m])
            qj.append(y[m])
    # Ω and the patterns that reach it without crossing ∂Ω: one inside the other, or apart.
    ro = np.nonzero(reach)[0]
    ro = ro[~np.isin(ro * (n + 1) + n, has_key)]
    qi += [ro, np.full(len(ro), n)]
    qj += [np.full(len(ro), n), ro]
    qi, qj = np.concatenate(qi).astype(np.int64), np.concatenate(qj).astype(np.int64)
    if len(qi):
        inside = _inside(pts[starts_all[qi]], qj, pts, nxt, starts_all, size)
        sel = inside & (qj < n)
        np.add.at(start_c, qi[sel], 1)
        np.add.at(start_s, qi[sel], qj[sel])
        start_in[qi[inside & (qj == n)]] = True
    start_in[:n][~reach] = True

    _tick('# --- cover along each arc (')
    # --- cover along each arc (from an event to the next one on its ring)
    pat = ev_other < n
    dc = np.where(pat, np.where(ev_enter, 1, -1), 0)
    ds = dc * ev_other
    dw = np.where(pat, 0, np.where(ev_enter, 1, -1))
    ring_first = np.r_[True, ~same_ring] if E else np.zeros(0, dtype=bool)
    first_idx = np.maximum.accumulate(np.where(ring_first, np.arange(E), 0)) if E else np.zeros(0, dtype=np.int64)
    cc = _segment_cumsum(dc, first_idx) + start_c[ev_ring]
    cs = _segment_cumsum(ds, first_idx) + start_s[ev_ring]
    cw = _segment_cumsum(dw, first_idx) + start_in[ev_ring]
    last = np.r_[~same_ring, True] if E else np.zeros(0, dtype=bool)
    to_ev = np.arange(1, E + 1)
    to_ev[last] = first_idx[last]

    _tick('# --- directed cell arcs: (a')
    # --- directed cell arcs: (arc = event index, cell, forward?)
    is_pat = ev_ring < n
    own = is_pat & (cw > 0) & (cc == 0)
    om_one = ~is_pat & (cc == 1)
    om_many = ~is_pat & (cc >= 2)
    pat_one = is_pat & (cw > 0) & (cc == 1)
    arc = np.concatenate([np.nonzero(own)[0], np.nonzero(pat_one)[0], np.nonzero(pat_one)[0],
                          np.nonzero(om_one)[0], np.nonzero(om_many)[0]])
    cell = np.concatenate([ev_ring[own], cs[pat_one], np.full(int(pat_one.sum()), n),
                           cs[om_one], np.full(int(om_many.sum()), n)])
    fwd = np.concatenate([np.ones(int(own.sum()), bool), np.zeros(int(pat_one.sum()), bool),
                          np.ones(int(pat_one.sum()), bool), np.ones(int(om_one.sum() + om_many.sum()), bool)])
    if len(cell) and (cell.min() < 0 or cell.max() > n):
        return None
    node_from, node_to = ev_node[arc], ev_node[to_ev[arc]]
    start_node = np.where(fwd, node_from, node_to)
    end_node = np.where(fwd, node_to, node_from)
    A = len(arc)
    nxt_arc = np.zeros(0, dtype=np.int64)
    if A:
        skey = cell * nc + start_node
        ekey = cell * nc + end_node
        so = np.argsort(skey)
        sk = skey[so]
        if (sk[1:] == sk[:-1]).any():
            return None
        hit = np.searchsorted(sk, ekey)
        if (hit >= A).any() or (sk[np.minimum(hit, A - 1)] != ekey).any():
            return None
        nxt_arc = so[hit]
        if (np.bincount(nxt_arc, minlength=A) != 1).any():
            return None
    label, rank = _cycles(nxt_arc)

    _tick('# --- rings with no crossing')
    # --- rings with no crossing at all: one whole-ring arc each, by its cover at vertex 0
    crossed = np.zeros(n + 1, dtype=bool)
    crossed[ev_ring] = True
    whole = np.nonzero(~crossed)[0]
    wc, ws, wi = start_c[whole], start_s[whole], start_in[whole]
    wp = whole < n
    w_own = wp & wi & (wc == 0)
    w_one = wp & wi & (wc == 1)
    w_om1 = ~wp & (wc == 1)
    w_omm = ~wp & (wc >= 2)
    w_ring = np.concatenate([whole[w_own], whole[w_one], whole[w_one], whole[w_om1], whole[w_omm]])
    w_cell = np.concatenate([whole[w_own], ws[w_one], np.full(int(w_one.sum()), n), ws[w_om1],
                             np.full(int(w_omm.sum()), n)])
    w_fwd = np.concatenate([np.ones(int(w_own.sum()), bool), np.zeros(int(w_one.sum()), bool),
                            np.ones(int(w_one.sum() + w_om1.sum() + w_omm.sum()), bool)])

    _tick('# --- coordinates of every r')
    # --- coordinates of every ring: arcs in cycle order, each as its first point + inner vertices
    ncyc_arc = int(label.max()) + 1 if A else 0
    o = np.lexsort((-rank, label)) if A else np.zeros(0, dtype=np.int64)
    a_ev, a_fwd = arc[o], fwd[o]
    a_cyc = label[o]
    a_to = to_ev[a_ev]
    a_ring = ev_ring[a_ev]
    m = size[a_ring]
    e_from = np.floor(ev_pos[a_ev]).astype(np.int64)
    e_to = np.floor(ev_pos[a_to]).astype(np.int64)
    n_int = np.mod(e_to - e_from, m)
    n_int[(n_int == 0) & (ev_pos[a_to] <= ev_pos[a_ev])] = m[(n_int == 0) & (ev_pos[a_to] <= ev_pos[a_ev])]
    first_pt = np.where(a_fwd, ev_node[a_ev], ev_node[a_to]) + (T + k)   # crossing points follow the vertices
    lens = 1 + n_int
    total = int(lens.sum())
    rep = np.repeat(np.arange(A), lens)
    off = np.cumsum(lens) - lens
    i_in = np.arange(total) - off[rep]
    base = starts_all[a_ring][rep]
    mm = m[rep]
    vert = np.where(a_fwd[rep], base + np.mod(e_from[rep] + i_in, mm),
                    base + np.mod(e_to[rep] - i_in + 1, mm))
    idx = np.where(i_in == 0, first_pt[rep], vert)
    cyc = a_cyc[rep]
    # whole rings
    wm = size[w_ring]
    wrep = np.repeat(np.arange(len(w_ring)), wm)
    woff = np.cumsum(wm) - wm
    wi_in = np.arange(int(wm.sum())) - woff[wrep]
    widx = starts_all[w_ring][wrep] + np.where(w_fwd[wrep], wi_in, wm[wrep] - 1 - wi_in)
    idx = np.concatenate([idx, widx])
    cyc = np.concatenate([cyc, ncyc_arc + wrep])
    cyc_cell = np.concatenate([np.zeros(ncyc_arc, dtype=np.int64), w_cell]).astype(np.int64)
    if A:
        cyc_cell[label[o]] = cell[o]
    ncyc = len(cyc_cell)
    table = np.concatenate([pts, cross_pts])
    xy = table[idx]
    # signed area per ring (shoelace, closed within each ring)
    cyc_len = np.bincount(cyc, minlength=ncyc)
    if (cyc_len < 3).any():
        return None
    cyc_start = np.cumsum(cyc_len) - cyc_len
    nxt_xy = np.arange(1, len(idx) + 1)
    nxt_xy[cyc_start + cyc_len - 1] = cyc_start
    x, y = xy[:, 0], xy[:, 1]
    # relative to each ring's first point: no cancellation far from the origin
    x0 = np.repeat(x[cyc_start], cyc_len)
    y0 = np.repeat(y[cyc_start], cyc_len)
    xr, yr = x - x0, y - y0
    area2 = np.add.reduceat(xr * yr[nxt_xy] - xr[nxt_xy] * yr, cyc_start) if ncyc else np.zeros(0)
    area = 0.5 * area2
    if (area == 0).any():
        return None
    _tick('rings = shapely.linearrings(')
    rings = shapely.linearrings(xy, indices=cyc) if ncyc else np.empty(0, dtype=object)
    cells_area = np.bincount(cyc_cell, weights=area, minlength=n + 1)
    _tick('cells, common = _assemble(ri')
    cells, common = _assemble(rings, cyc_cell, area, xy[cyc_start], n)
    if cells is None:
        return None
    _tick('return cells, common, cells_')
    return cells, common, cells_area


@dataclass(frozen=True)
class Frames:
    """Per agent: the pattern's placement and, for ellipse polygons, their shape, so that the
    crossing search can work in each ellipse's normalised frame, where its polygon is regular."""

    positions: np.ndarray   # (n, 2) q_i
    cos: np.ndarray         # (n,) cos θ_i
    sin: np.ndarray         # (n,) sin θ_i
    ellipse: np.ndarray     # (n,) bool: polygon vertex k at offset + s (a cos, b sin)(2πk/res)
    axes: np.ndarray        # (n, 2) a, b (ellipses; 1 otherwise)
    offset: np.ndarray      # (n, 2) body-frame centre (ellipses)
    rho: np.ndarray         # (n, 2) inner, outer normalised radius of the polygon's boundary
    radii: np.ndarray       # (n, 2) outer, inner distance of the polygon's boundary from q_i


def _candidate_edges(pts, nxt, ring_of, starts, T, k, reach, pairs, frames: Frames):
    """(edge, edge) index pairs that may cross or touch, for the exact test.

    For each intersecting pair, the edges of one pattern that meet the other's boundary band:
    an ellipse polygon lies between normalised radii ρ_in and ρ_out and its edge m spans the
    angles [2πm, 2π(m+1)]/res there, so only the edges in the angular span of such an edge are
    tested; a polygon pattern lies between its inner and outer radius about q_j, and all its
    (few) edges are tested. For Ω: the edges of the patterns that reach ∂Ω whose end points
    are not strictly on one side of an edge's line."""
    n = len(starts) - 1
    out_a, out_b = [], []
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        # j: the ellipse of the pair when there is one (i's edges are searched against it)
        swap = ~frames.ellipse[b] & frames.ellipse[a]
        i = np.where(swap, b, a)
        j = np.where(swap, a, b)
        m_i = starts[i + 1] - starts[i]
        rows = np.repeat(np.arange(len(i)), m_i)
        v = _ranges(starts[i], starts[i + 1])                 # i's vertices, pair by pair
        succ = np.arange(1, len(v) + 1)
        block_end = np.cumsum(m_i)
        succ[block_end - 1] = block_end - m_i
        jr = j[rows]
        dx = pts[v, 0] - frames.positions[jr, 0]
        dy = pts[v, 1] - frames.positions[jr, 1]
        c, sn = frames.cos[jr], frames.sin[jr]
        bx = c * dx + sn * dy                                 # R_j^T (p − q_j)
        by = c * dy - sn * dx
        ell_j = frames.ellipse[jr]
        ux = np.where(ell_j, (bx - frames.offset[jr, 0]) / frames.axes[jr, 0], bx)
        uy = np.where(ell_j, (by - frames.offset[jr, 1]) / frames.axes[jr, 1], by)
        Bx, By = ux[succ], uy[succ]
        Dx, Dy = Bx - ux, By - uy
        dd = Dx * Dx + Dy * Dy
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.clip(-(ux * Dx + uy * Dy) / dd, 0.0, 1.0)
        tt = np.where(dd > 0, tt, 0.0)
        px, py = ux + tt * Dx, uy + tt * Dy
        rmin2 = px * px + py * py
        rmax2 = np.maximum(ux * ux + uy * uy, Bx * Bx + By * By)
        band = np.where(ell_j[:, None], frames.rho[jr], frames.radii[jr][:, ::-1])  # (inner, outer)
        lo_r = band[:, 0] * (1 - 1e-7)
        hi_r = band[:, 1] * (1 + 1e-7)
        cand = np.nonzero((rmax2 >= lo_r * lo_r) & (rmin2 <= hi_r * hi_r))[0]
        jc = jr[cand]
        m_j = starts[jc + 1] - starts[jc]
        first = np.zeros(len(cand), dtype=np.int64)
        count = m_j.copy()
        ell = frames.ellipse[jc]
        if ell.any():
            e = np.nonzero(ell)[0]
            ce = cand[e]
            ta = np.arctan2(uy[ce], ux[ce])
            tb = np.arctan2(By[ce], Bx[ce])
            delta = np.mod(tb - ta + np.pi, 2 * np.pi) - np.pi
            sector = 2 * np.pi / m_j[e]
            k0 = np.floor((ta + np.minimum(delta, 0.0)) / sector).astype(np.int64) - 1
            k1 = np.floor((ta + np.maximum(delta, 0.0)) / sector).astype(np.int64) + 1
            cnt = k1 - k0 + 1
            deep = rmin2[ce] < 0.25 * lo_r[ce] ** 2           # passes near the centre: all edges
            full = deep | (cnt >= m_j[e])
            first[e] = np.where(full, 0, k0)
            count[e] = np.where(full, m_j[e], cnt)
        ri = np.repeat(np.arange(len(cand)), count)
        kk = np.arange(len(ri)) - np.repeat(np.cumsum(count) - count, count)
        out_a.append(v[cand][ri])
        out_b.append(starts[jc][ri] + np.mod(first[ri] + kk, m_j[ri]))
    _tick('r = np.nonzero(reach)[0]')
    r = np.nonzero(reach)[0]
    if len(r) and k:
        e = _ranges(starts[r], starts[r + 1])
        omega = pts[T:]
        d = omega[np.r_[1:k, 0]] - omega
        nrm = np.stack([d[:, 1], -d[:, 0]], axis=1)
        f = (pts[e] @ nrm.T) - (omega * nrm).sum(axis=1)        # (edges, k): > 0 outside edge line
        f1 = (pts[nxt[e]] @ nrm.T) - (omega * nrm).sum(axis=1)
        tol = 1e-9 * np.hypot(nrm[:, 0], nrm[:, 1]) * (1.0 + np.abs(pts[e]).max())
        ee, mm = np.nonzero((np.minimum(f, f1) <= tol) & (np.maximum(f, f1) >= -tol))
        out_a.append(e[ee])
        out_b.append(T + mm)
    if not out_a:
        z = np.zeros(0, dtype=np.int64)
        return z, z
    return np.concatenate(out_a).astype(np.int64), np.concatenate(out_b).astype(np.int64)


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
    _, dense = np.unique(lab, return_inverse=True)
    return dense.astype(np.int64), rank


def _assemble(rings, ring_cell, area, first_xy, n):
    """Polygons from rings (CCW shells, CW holes) grouped by cell; None if a hole has no shell."""
    R = len(rings)
    cells = np.full(n, _EMPTY, dtype=object)
    if R == 0:
        return cells, Polygon()
    shell = area > 0
    # the shell of every hole: the cell's only shell, else its smallest shell containing the hole
    owner = np.arange(R)
    holes = np.nonzero(~shell)[0]
    if len(holes):
        n_shells = np.bincount(ring_cell[shell], minlength=n + 1)
        one = n_shells[ring_cell[holes]] == 1
        if (n_shells[ring_cell[holes]] == 0).any():
            return None, None
        shell_idx = np.nonzero(shell)[0]
        only = np.full(n + 1, -1)
        only[ring_cell[shell_idx]] = shell_idx          # right where the cell has one shell
        owner[holes[one]] = only[ring_cell[holes[one]]]
        for h in holes[~one]:
            cand = shell_idx[ring_cell[shell_idx] == ring_cell[h]]
            polys = shapely.polygons(rings[cand])
            inside = shapely.contains_xy(polys, first_xy[h, 0], first_xy[h, 1])
            if not inside.any():
                return None, None
            c = cand[inside]
            owner[h] = c[np.argmin(area[c])]
    # polygons: shell first, then its holes
    order = np.lexsort((~shell, owner))
    poly_of = owner[order]
    polys = shapely.polygons(rings[order], indices=np.unique(poly_of, return_inverse=True)[1])
    poly_shell = np.unique(poly_of)
    poly_cell = ring_cell[poly_shell]
    per_cell = np.bincount(poly_cell, minlength=n + 1)
    single = per_cell[poly_cell] == 1
    common = Polygon()
    for pc, pg in zip(poly_cell[single], polys[single]):
        if pc == n:
            common = pg
        else:
            cells[pc] = pg
    multi = ~single
    if multi.any():
        mc = poly_cell[multi]
        o = np.argsort(mc, kind="stable")
        mc = mc[o]
        uc, inv = np.unique(mc, return_inverse=True)
        mp = shapely.multipolygons(polys[multi][o], indices=inv)
        for c_, g in zip(uc, mp):
            if c_ == n:
                common = g
            else:
                cells[c_] = g
    return cells, common


_EMPTY = Polygon()
