"""The collision guard's maths as it was before it was batched in the body frame for issue 12's
benchmark: common/guard.py at commit 7d94434, its functions copied verbatim and its constants
imported. Floor-frame float arrays, rows stacked neighbour after neighbour. A reference for
tests/test_bodies.py only, which checks that common.guard gives the same commands; no service
imports it."""
from __future__ import annotations

import math
from typing import Sequence

import daqp
import numpy as np

from common.bodies import Body, corners_many
from common.coverage.region import Region
from common.guard import (CREEP, CREEP_BAND, DEEP_INSIDE, DETOUR_CLEARANCE, DETOUR_RANGE, GUARD_MARGIN,  # noqa: F401
                          KEEP_RIGHT_CONE, KEEP_RIGHT_GAIN, KEEP_RIGHT_RANGE, OMEGA_WEIGHT, STOPPED_V, TURN_OMEGA_WEIGHT, GuardLimits,
                          GuardResult, Neighbour)


def sigma(h: np.ndarray | float, period: float, decel: float) -> np.ndarray:
    """The approach speed (m/s) a gap of h m allows: close at s for `period` s then brake at
    `decel` m/s² and stop within h; 0 for h ≤ 0."""
    h = np.asarray(h, dtype=float)
    hp = np.maximum(h, 0.0)
    brake = decel * (np.sqrt(period * period + 2.0 * hp / decel) - period)
    # at the margin a corner may still creep closer (CREEP m/s, fading to 0 across the outer
    # CREEP_BAND of the margin), so a body wedged between a wall and a robot can still turn and
    # slide out; deeper inside, the gap must open again, at up to |h| per two periods
    creep = CREEP * np.clip(1.0 + h / CREEP_BAND, 0.0, 1.0)
    return np.where(h >= 0, np.maximum(brake, CREEP), np.where(h > -CREEP_BAND, creep, (h + CREEP_BAND) / (2.0 * period)))


def _rows_for_points(points: np.ndarray, q: np.ndarray, e: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Rows r with r·u = n·ẇ for material points w (m, 2) of the body and unit normals n (m, 2)."""
    lever = points - q                       # w − q
    perp = np.column_stack([-lever[:, 1], lever[:, 0]])
    return np.column_stack([normals @ e, np.einsum("ij,ij->i", normals, perp)])


def _pad(polygon: np.ndarray, k: int) -> np.ndarray:
    """A (j, 2) polygon as k ≥ j vertices: its last vertex repeated (a zero-length edge)."""
    return polygon if len(polygon) >= k else np.vstack([polygon, np.repeat(polygon[-1:], k - len(polygon), 0)])


def _stack(polygons: list[np.ndarray]) -> np.ndarray:
    """Polygons of different vertex counts as one (N, k, 2) array: the short ones repeat their
    last vertex (a zero-length edge changes neither outline nor inside test)."""
    k = max(len(p) for p in polygons)
    return np.stack([p if len(p) == k else np.vstack([p, np.repeat(p[-1:], k - len(p), 0)]) for p in polygons])


def closest_on_outline(points: np.ndarray, polygons: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For points (N, p, 2) and counter-clockwise convex polygons (N, k, 2), pair by pair: the
    closest point of each polygon's outline to each of its points (N, p, 2) and the signed
    distance (N, p) (m), negative for a point inside its polygon."""
    s0 = polygons
    seg = np.roll(polygons, -1, axis=1) - s0                       # (N, k, 2)
    rel = points[:, :, None, :] - s0[:, None, :, :]               # (N, p, k, 2)
    t = np.clip((rel * seg[:, None]).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-18)[:, None], 0.0, 1.0)
    foot = s0[:, None] + t[..., None] * seg[:, None]               # (N, p, k, 2)
    off = points[:, :, None, :] - foot
    dist2 = (off * off).sum(-1)                                    # (N, p, k)
    j = dist2.argmin(axis=2)
    cross = seg[:, None, :, 0] * rel[..., 1] - seg[:, None, :, 1] * rel[..., 0]
    inside = (cross >= 0).all(axis=2)
    n_idx, p_idx = np.indices(j.shape)
    d = np.sqrt(dist2[n_idx, p_idx, j])
    best = foot[n_idx, p_idx, j]
    return best, np.where(inside, -d, d)


def detour_point(pose: Sequence[float], target: Sequence[float], reach: float, neighbours: Sequence[Neighbour],
                 region: Region | None, margin: float = GUARD_MARGIN, half_width: float | None = None
                 ) -> tuple[float, float] | None:
    """Where to aim instead of `target` (floor frame, m) when the nearest neighbour lies in the
    straight way to it: along the tangent that passes it on this robot's right-hand side at the
    clearance its body needs (keep right: two robots meeting head on both swerve to their own
    right and pass; a parked robot is gone round), the left tangent only when the right one
    leaves Ω. None when the way is free."""
    q = np.asarray(pose[:2], dtype=float)
    to_t = np.asarray(target[:2], dtype=float) - q
    dist_t = float(np.hypot(*to_t))
    if dist_t < 1e-9:
        return None
    ahead = to_t / dist_t
    side_extent = reach if half_width is None else half_width
    best = None
    for nb in neighbours:
        u = np.asarray(nb.pose[:2], dtype=float) - q
        d = float(np.hypot(*u))
        along = float(u @ ahead)
        width = side_extent + nb.body.reach + nb.inflation + margin + DETOUR_CLEARANCE
        if along <= 0 or along > dist_t + nb.body.reach or d - width > DETOUR_RANGE:
            continue
        if abs(float(ahead[0] * u[1] - ahead[1] * u[0])) >= width:
            continue  # beside the way, not in it
        if best is None or d < best[0]:
            best = (d, u, width)
    if best is None:
        return None
    d, u, width = best
    sight = math.atan2(u[1], u[0])
    alpha = math.asin(min(1.0, width / max(d, 1e-9)))
    step = max(0.05, min(dist_t, d * math.cos(alpha)))
    for sign in (-1.0, 1.0):  # right tangent first
        a = sight + sign * alpha
        w = q + step * np.array([math.cos(a), math.sin(a)])
        if region is None or region.signed_distance(w) >= reach + margin:
            return float(w[0]), float(w[1])
    return None  # no room on either side: the guard alone (and the priority rule) decide


def filter_command(body: Body, pose: Sequence[float], uncertainty: float, nominal: tuple[float, float],
                   neighbours: Sequence[Neighbour], region: Region | None, limits: GuardLimits,
                   *, keep_right: bool = True) -> GuardResult:
    """The command closest to `nominal` (v m/s, ω rad/s) that keeps this robot's body out of
    every neighbour's inflated body and inside Ω (see the module docstring)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    q = np.array([x, y])
    e = np.array([math.cos(th), math.sin(th)])
    v_d, w_d = float(nominal[0]), float(nominal[1])
    T, dec, margin = limits.period + limits.latency, limits.decel, limits.margin
    reach = body.reach
    fastest = limits.v_max + limits.omega_max * reach   # m/s: no point of the body moves faster
    rows: list[np.ndarray] = []
    lower: list[np.ndarray] = []
    closest = math.inf
    veer = 0.0

    corners = body.corners((x, y, th))
    if region is not None:
        normals, offsets = region.halfplanes
        h = offsets[None, :] - corners @ normals.T - uncertainty - margin      # (k corners, m edges)
        s = sigma(h, T, dec)
        near = s < fastest
        if near.any():
            ci, ek = np.nonzero(near)
            r = _rows_for_points(corners[ci], q, e, normals[ek])
            # a row binds only if some command in the box could break it
            binds = np.abs(r[:, 0]) * limits.v_max + np.abs(r[:, 1]) * limits.omega_max > s[ci, ek]
            if binds.any():
                rows.append(-r[binds])           # n·ċ ≤ σ  ⇔  −n·ċ ≥ −σ
                lower.append(-s[ci, ek][binds])
            closest = min(closest, float(h[near].min()))

    if neighbours:
        centres = np.array([nb.pose[:2] for nb in neighbours], dtype=float)
        reach_j = np.array([nb.body.reach for nb in neighbours])
        infl = np.array([nb.inflation for nb in neighbours]) + uncertainty + margin
        h_lb = np.hypot(*(centres - q).T) - reach - reach_j - infl
        idx = np.nonzero(sigma(h_lb / 2.0, T, dec) < fastest)[0]
        if idx.size:
            sel = [neighbours[k] for k in idx]
            others = corners_many([nb.body for nb in sel], np.array([nb.pose for nb in sel], dtype=float))
            if isinstance(others, list):
                others = _stack(others)
            k = max(len(corners), others.shape[1])
            if others.shape[1] < k:
                others = np.stack([_pad(o, k) for o in others])
            own = np.broadcast_to(_pad(corners, k), others.shape)
            # own corners against each neighbour's outline, and each neighbour's corners against
            # the own outline (one batch): every extreme point of both bodies is watched, so a
            # turn that swings another corner closer is caught too
            m = len(idx)
            foot, dist = closest_on_outline(np.concatenate([own, others]), np.concatenate([others, own]))
            a = np.concatenate([own.reshape(-1, 2), foot[m:].reshape(-1, 2)])
            b = np.concatenate([foot[:m].reshape(-1, 2), others.reshape(-1, 2)])
            d = dist.ravel()
            owner = np.tile(np.repeat(idx, others.shape[1]), 2)
            diff = a - b
            norm = np.hypot(*diff.T)
            n = np.where(norm[:, None] > 1e-9, diff / np.maximum(norm, 1e-12)[:, None],
                         (q - centres[owner]) / np.maximum(np.hypot(*(q - centres[owner]).T), 1e-9)[:, None])
            n = np.where((d < 0)[:, None], -n, n)             # a point inside: its way out is the other way
            h = d - infl[owner]
            if float(h.min()) < -DEEP_INSIDE:
                # its worst-case reach covers this body (a stale or fast neighbour): no motion
                # is known to be safe, opening the gap included
                return GuardResult(0.0, 0.0, "infeasible", 0, float(h.min()), "inside a neighbour's worst-case reach")
            rows.append(_rows_for_points(a, q, e, n))
            lower.append(-sigma(h / 2.0, T, dec))
            closest = min(closest, float(h.min()))
            # keep right: the nearest neighbour ahead of the direction of travel
            if keep_right and v_d != 0.0:
                travel = e * math.copysign(1.0, v_d)
                towards = centres[idx] - q
                towards /= np.maximum(np.hypot(*towards.T), 1e-9)[:, None]
                ahead = towards @ travel >= math.cos(KEEP_RIGHT_CONE)
                if ahead.any():
                    h_pair = np.array([h[owner == k].min() for k in idx])  # per neighbour
                    h_ahead = float(h_pair[ahead].min())
                    if h_ahead < KEEP_RIGHT_RANGE:
                        veer = min(1.0, 1.0 - h_ahead / KEEP_RIGHT_RANGE)

    v_c = max(-limits.v_max, min(limits.v_max, v_d))
    # the law's turn fades out as the neighbour ahead comes close, the right turn fades in: the
    # law pulling back towards the target must not balance the veer (a deadlock of its own)
    w_k = (1.0 - veer) * w_d - veer * KEEP_RIGHT_GAIN * limits.omega_max
    w_c = max(-limits.omega_max, min(limits.omega_max, w_k))
    if not rows:
        return GuardResult(v_c, w_c, "free", 0, closest)
    A = np.vstack(rows)
    lo = np.concatenate(lower)
    if (A @ np.array([v_c, w_c]) >= lo - 1e-12).all() and veer == 0.0:
        return GuardResult(v_c, w_c, "free", len(lo), closest)
    H = np.diag([1.0, TURN_OMEGA_WEIGHT if v_d == 0.0 else OMEGA_WEIGHT])
    f = -H @ np.array([v_c, w_c])
    upper = np.concatenate([[limits.v_max, limits.omega_max], np.full(len(lo), 1e30)])
    blower = np.concatenate([[-limits.v_max, -limits.omega_max], lo])
    sense = np.zeros(len(upper), dtype=np.int32)
    A = np.ascontiguousarray(A)
    xstar, _fval, exitflag, _info = daqp.solve(H, f, A, upper, blower, sense)
    if exitflag < 1:
        # cannot open every violated margin at once (pinned): then at least close none of them
        blower = np.concatenate([[-limits.v_max, -limits.omega_max], np.minimum(lo, 0.0)])
        xstar, _fval, exitflag, _info = daqp.solve(H, f, A, upper, blower, sense)
    if exitflag < 1 or not np.all(np.isfinite(xstar)):
        return GuardResult(0.0, 0.0, "infeasible", len(lo), closest, "no (v, ω) keeps every margin")
    v, w = float(xstar[0]), float(xstar[1])
    if abs(v) < STOPPED_V and abs(v_d) > 10 * STOPPED_V:
        return GuardResult(0.0, w, "stopped", len(lo), closest, "the way ahead is blocked")
    return GuardResult(v, w, "filtered", len(lo), closest)
