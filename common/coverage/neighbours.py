"""Neighbour search shared by every scheme: which agents can change each other's cells.

Floor frame, metres. Pairs come from a uniform bucket grid (numpy), so one agent's cost depends
on its neighbours, not on n."""
from __future__ import annotations

from functools import lru_cache

import numpy as np


_ALL_PAIRS_BELOW = 48  # up to this many agents every pair is tested directly (about the grid's cost at 48)


@lru_cache(maxsize=64)
def _upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All i < j of n (int64, cached, read-only)."""
    i, j = np.triu_indices(n, 1)
    i, j = i.astype(np.int64), j.astype(np.int64)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


def neighbour_pairs(points: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs i < j with ‖p_i − p_j‖ < reach_i + reach_j, by bucketing on a square grid of
    side 2·max(reach) (so only the 3×3 surrounding buckets are searched). O(n + pairs)."""
    pts = np.asarray(points, float).reshape(-1, 2)
    reach = np.asarray(reach, float).reshape(-1)
    n = len(pts)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if n < 2 or not np.isfinite(reach).all():
        if n >= 2:  # infinite reach: every pair
            i, j = np.triu_indices(n, 1)
            return i.astype(np.int64), j.astype(np.int64)
        return empty
    if n <= _ALL_PAIRS_BELOW:
        # few agents: testing all n(n−1)/2 pairs is a handful of numpy calls, the grid dozens
        i, j = _upper_pairs(n)
        d = np.hypot(pts[i, 0] - pts[j, 0], pts[i, 1] - pts[j, 1])
        close = d < reach[i] + reach[j]
        return i[close], j[close]
    # Bucket side from the typical reach; the few agents with a much larger reach are
    # paired with everyone directly (O(n) each) so they cannot coarsen the grid.
    top = float(reach.max())
    typical = float(np.quantile(reach, 0.98))
    side = 2.0 * (top if top <= 2.0 * typical else typical)
    if side <= 0:
        side = 2.0 * float(reach.max())
        if side <= 0:
            return empty
    big = np.flatnonzero(reach > 0.5 * side)
    out_i, out_j = [], []
    for b in big:
        d = np.hypot(*(pts - pts[b]).T)
        hit = np.flatnonzero((d < reach[b] + reach) & (np.arange(n) != b))
        # keep each pair once: skip partners that are also big with a smaller index
        hit = hit[~(np.isin(hit, big) & (hit < b))]
        out_i.append(np.minimum(hit, b))
        out_j.append(np.maximum(hit, b))
    small_mask = np.ones(n, bool)
    small_mask[big] = False
    key = np.floor((pts - pts.min(axis=0)) / side).astype(np.int64)
    width = int(key[:, 1].max()) + 3
    code = (key[:, 0] + 1) * width + (key[:, 1] + 1)
    order = np.argsort(code, kind="stable")
    sorted_code = code[order]
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            target = code + dx * width + dy
            lo = np.searchsorted(sorted_code, target, "left")
            cnt = np.searchsorted(sorted_code, target, "right") - lo
            total = int(cnt.sum())
            if total == 0:
                continue
            ii = np.repeat(np.arange(n), cnt)
            offs = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            jj = order[np.repeat(lo, cnt) + offs]
            keep = (ii < jj) & small_mask[ii] & small_mask[jj]
            ii, jj = ii[keep], jj[keep]
            d = np.hypot(*(pts[ii] - pts[jj]).T)
            close = d < reach[ii] + reach[jj]
            out_i.append(ii[close])
            out_j.append(jj[close])
    if not out_i:
        return empty
    return np.concatenate(out_i), np.concatenate(out_j)


def neighbours_of(n: int, pairs: tuple[np.ndarray, np.ndarray]) -> list[list[int]]:
    """Adjacency lists (sorted) from undirected pairs."""
    adj: list[list[int]] = [[] for _ in range(n)]
    for i, j in zip(pairs[0].tolist(), pairs[1].tolist()):
        adj[i].append(j)
        adj[j].append(i)
    return [sorted(a) for a in adj]
