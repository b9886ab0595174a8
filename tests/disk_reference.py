"""Independent references for the disk schemes, used by the power/AWGV/law tests.

Nothing here uses the polar envelope engine of common.coverage.disk.envelope: membership is classified
point by point straight from the definitions (5) and (13), and reference cells are built
with shapely from finely polygonised disks and hyperbola branches.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from hypothesis import assume
from hypothesis import strategies as st
from shapely.geometry import Polygon

from common.coverage.disk.cells import awgv_semi_axis
from common.coverage.types import Agent
from common.coverage.disk.envelope import disk_polygon, hyperbola_branch_polygon
from common.coverage.region import clip_convex
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region

REGION = make_region(CHAPTER_REGION_VERTICES)
COINCIDENT = 1e-9  # m: closer agents are one point (the convention of common.coverage.disk.cells)


def arrays(agents):
    q = np.array([a.position for a in agents], float)
    R = np.array([a.sensing_radius for a in agents], float)
    r = np.array([a.uncertainty for a in agents], float)
    return q, R, r


def grid_points(region, step: float) -> np.ndarray:
    """Points of a square lattice of `step` metres inside the region (boundary excluded)."""
    x0, y0, x1, y1 = region.bounds
    xs, ys = np.meshgrid(np.arange(x0 + step / 3, x1, step), np.arange(y0 + step / 7, y1, step))
    pts = np.c_[xs.ravel(), ys.ravel()]
    return pts[shapely.contains_xy(region.polygon, pts[:, 0], pts[:, 1])]


def power_owner(pts: np.ndarray, agents) -> np.ndarray:
    """Index of the power cell (5) holding each point: argmin ‖x−q_j‖² − R_j² (ties: lowest index)."""
    q, R, _ = arrays(agents)
    power = ((pts[:, None, :] - q[None]) ** 2).sum(-1) - R[None] ** 2
    for i in range(len(agents)):  # coincident agents (< 1 nm): the smaller radius, or the later index, loses
        for j in range(len(agents)):
            if i != j and np.linalg.norm(q[i] - q[j]) < COINCIDENT and (R[i] < R[j] or (R[i] == R[j] and i > j)):
                power[:, i] = np.inf
    return np.argmin(power, axis=1)


def power_limited_owner(pts, agents) -> np.ndarray:
    """Owner of each point in P_i^R = P_i ∩ S_i, or −1 when uncovered."""
    q, R, _ = arrays(agents)
    own = power_owner(pts, agents)
    inside = np.linalg.norm(pts - q[own], axis=1) <= R[own]
    return np.where(inside, own, -1)


def awgv_membership(pts, agents, limited: bool) -> np.ndarray:
    """(k, n) bool: point in G_i (13) (∩ disk(q_i, R_i − r_i) if limited), from the definition
    ‖x−q_j‖ − ‖x−q_i‖ ≥ 2 a_ij for all j ≠ i.  Coincident exact ties (a_ij = 0 = c_ij) go to
    the lower index, and agents closer than 1 nm are coincident: the conventions of common.coverage.disk.cells."""
    q, R, r = arrays(agents)
    Rg = R - r
    dist = np.linalg.norm(pts[:, None, :] - q[None], axis=-1)  # (k, n)
    n = len(agents)
    member = np.ones((len(pts), n), bool)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            a = awgv_semi_axis(Rg[i], r[i], Rg[j], r[j])
            if np.linalg.norm(q[i] - q[j]) < COINCIDENT and abs(a) < 1e-15 and r[i] + r[j] < 1e-15:
                if i > j:
                    member[:, i] = False
                continue
            # ‖x−q_j‖ − ‖x−q_i‖ as (q_i − q_j)·(2x − q_i − q_j) / (‖x−q_i‖ + ‖x−q_j‖): the same
            # number without the cancellation that rounds it to 0 for agents, say, 1e-179 m apart
            total = dist[:, i] + dist[:, j]
            gap = ((2 * pts - q[i] - q[j]) @ (q[i] - q[j])) / np.where(total > 0, total, 1.0)
            member[:, i] &= gap >= 2 * a
        if limited:
            member[:, i] &= dist[:, i] <= Rg[i]
    return member


def exact_power_cell(region, agents, i) -> Polygon:
    """P_i by clipping Ω with every other agent's power half-plane (exact polygon)."""
    q, R, _ = arrays(agents)
    poly = region.vertices.copy()
    for j in range(len(agents)):
        if j == i:
            continue
        d = q[j] - q[i]
        if np.hypot(*d) < COINCIDENT:
            if R[i] < R[j] or (R[i] == R[j] and i > j):
                return Polygon()
            continue
        poly = clip_convex(poly, 2 * d, q[j] @ q[j] - q[i] @ q[i] + R[i] ** 2 - R[j] ** 2)
        if len(poly) < 3:
            return Polygon()
    return Polygon(poly)


def fine_awgv_cell(region, agents, i, limited=True, n=4096) -> Polygon:
    """G_i (or G_i^R) with shapely from polygonised disks and branches of n vertices."""
    q, R, r = arrays(agents)
    Rg = R - r
    reach = 4 * region.diameter
    cell = region.polygon
    if limited:
        cell = cell.intersection(disk_polygon(q[i], Rg[i], n))
    for j in range(len(agents)):
        if j == i:
            continue
        a = awgv_semi_axis(Rg[i], r[i], Rg[j], r[j])
        if np.linalg.norm(q[i] - q[j]) < COINCIDENT and abs(a) < 1e-15 and r[i] + r[j] < 1e-15:
            if i > j:
                return Polygon()
            continue
        cell = cell.intersection(hyperbola_branch_polygon(q[i], q[j], a, reach, n))
    return cell


def mismatches_away_from_boundary(cells, owner_or_member, pts, tol: float) -> int:
    """Grid points classified differently by the cells and by the definition, counted only
    when farther than `tol` from every cell boundary (polygonised arcs sit within tol)."""
    n = len(cells)
    bad = 0
    for i, cell in enumerate(cells):
        inside = shapely.contains_xy(cell, pts[:, 0], pts[:, 1]) if not cell.is_empty else np.zeros(len(pts), bool)
        truth = owner_or_member[:, i] if owner_or_member.ndim == 2 else owner_or_member == i
        diff = np.flatnonzero(inside != truth)
        if len(diff) == 0:
            continue
        if cell.is_empty:
            # nothing to be near: the reference says there is area here
            bad += len(diff)
            continue
        d = shapely.distance(cell.boundary, shapely.points(pts[diff]))
        bad += int((d > tol).sum())
    del n
    return bad


# ---------------------------------------------------------------------------------------
# Hypothesis strategies
# ---------------------------------------------------------------------------------------
def _inside(p, region=REGION, margin=0.0):
    """Pull a point towards the centroid until it is at least `margin` inside Ω."""
    c = np.asarray(region.polygon.centroid.coords[0])
    p = np.asarray(p, float)
    for _ in range(60):
        if region.signed_distance(p) >= margin:
            return p
        p = c + 0.9 * (p - c)
    return c


@st.composite
def disk_team(draw, min_n=2, max_n=7, uncertainty=True, margin=0.0):
    """A heterogeneous team in the chapter region: positions, radii 0.08–0.35 m, r up to 0.06 m."""
    n = draw(st.integers(min_n, max_n))
    agents = []
    for k in range(n):
        x = draw(st.floats(-0.5, 0.5, allow_nan=False))
        y = draw(st.floats(-0.5, 0.5, allow_nan=False))
        R = draw(st.floats(0.08, 0.35))
        r = draw(st.floats(0.0, 0.06)) if uncertainty else 0.0
        p = _inside((x, y), margin=margin)
        agents.append(Agent(f"a{k}", (float(p[0]), float(p[1])), sensing_radius=R, uncertainty=min(r, 0.5 * R)))
    return agents


def generic(agents, scheme: str, region=REGION, gap: float = 2e-3) -> bool:
    """True when no two features of the configuration are within `gap` of a tangency (where
    H is not twice differentiable and finite differences are not a fair judge)."""
    q, R, r = arrays(agents)
    Rg = R - r if scheme == "awgv" else R
    n = len(agents)
    normals = np.stack([np.roll(region.vertices, -1, 0)[:, 1] - region.vertices[:, 1],
                        region.vertices[:, 0] - np.roll(region.vertices, -1, 0)[:, 0]], 1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    off = (normals * region.vertices).sum(1)
    for i in range(n):
        s = off - normals @ q[i]
        if (np.abs(s - Rg[i]) < gap).any() or (s < gap).any():
            return False
        # a region vertex on a sensing circle
        if (np.abs(np.linalg.norm(region.vertices - q[i], axis=1) - Rg[i]) < gap).any():
            return False
        for j in range(i + 1, n):
            d = np.linalg.norm(q[i] - q[j])
            if d < 0.02:
                return False
            if scheme == "power":
                if abs(d - R[i] - R[j]) < gap or abs(d - abs(R[i] - R[j])) < gap:
                    return False
            else:
                a = awgv_semi_axis(Rg[i], r[i], Rg[j], r[j])
                if abs(abs(a) - d / 2) < gap:
                    return False
                # circle of i meets the circle of radius R_j + r_i about q_j (branch end on the arc)
                for (ii, jj) in ((i, j), (j, i)):
                    rho = R[jj] + r[ii]
                    if abs(d - Rg[ii] - rho) < gap or abs(d - abs(Rg[ii] - rho)) < gap:
                        return False
    return True


def assume_generic(agents, scheme):
    assume(generic(agents, scheme))


def moved(agents, i, delta):
    """Copy of the team with agent i moved by delta (m)."""
    out = list(agents)
    x, y = agents[i].position
    out[i] = dataclasses.replace(agents[i], position=(x + float(delta[0]), y + float(delta[1])))
    return out
