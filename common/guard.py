"""The collision guard: a bridge's (v, ω) filtered so that its robot's BODY never reaches another
robot's body or the wall. Pure: no I/O; one small QP per command, solved by DAQP.

Model (floor frame, metres, radians, seconds). The robot is a unicycle at pose (x, y, θ) with a
convex footprint (common.bodies.Body). A material point w of the body moves at
    ẇ = v·e_θ + ω·J(w − q),   e_θ = (cos θ, sin θ),   J(a, b) = (−b, a),
which is linear in u = (v, ω). Each constraint is a control barrier function on one distance h
with the class-K bound σ(h): closing at speed s for one period T and then braking at `decel`
covers s·T + s²/(2·decel) ≤ h, i.e. σ(h) = decel·(√(T² + 2h/decel) − T); inside the margin
(h < 0) σ(h) = h/(2T) < 0, the gap must open (if that is impossible, pinned between two, the
margins may at least not shrink):
- walls: for every footprint corner c and edge k of Ω (outward normal n_k, offset b_k),
  h = b_k − n_k·c − r_i − margin and n_k·ċ ≤ σ(h);
- robots: for every neighbour j, with a on the own body and b on j's body the closest points,
  n = (a − b)/‖a − b‖, h = ‖a − b‖ − (r_i + r_j + travel_j + margin) and n·ȧ ≥ −σ(h/2): each
  robot of a pair takes half the gap (the neighbours run the same guard); travel_j is how far j
  can have moved since its pose's capture stamp (its uncertainty r_j is added too).

The QP: minimise (u − u_d)ᵀ W (u − u_d) under those rows and |v| ≤ v_max, |ω| ≤ ω_max, where u_d is
the feedback law's command with one deliberate asymmetry to break the symmetric deadlock of
barrier filters (two robots meeting head on both slow to zero and stay): when a neighbour lies
ahead within KEEP_RIGHT_RANGE, u_d turns right (clockwise) in proportion to how close it is, so
both robots of a swap veer to their own right and pass each other.

Compared with the Robotarium's create_unicycle_barrier_certificate_with_boundary (rps/utilities/
barrier_certificates.py: one centralised QP over every robot's projected single-integrator
point, discs of a safety radius, a rectangular boundary, gain·h³): here every bridge filters
its own command from the poses it has (decentralised), the true footprints are used against the
wall and each other, neighbours are inflated by their pose age and uncertainty, the bound σ(h)
respects the robot's braking distance over one command period, and the swap deadlock is broken.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import daqp
import numpy as np

from common.bodies import Body, corners_many
from common.coverage.region import Region

DEEP_INSIDE = 0.12         # m: h below −this is beyond every margin (0.1 m here): only a neighbour's unknown travel explains it
CREEP = 0.01               # m/s a corner may still approach at the margin (see sigma)
CREEP_BAND = 0.015         # m of the margin across which that creep fades to zero (< GUARD_MARGIN)
GUARD_MARGIN = 0.02        # m of floor kept free beyond every uncertainty and travel bound
OMEGA_WEIGHT = 0.5         # W = diag(1, this) (m² per rad²): the keep-right turn must outweigh the braking it costs
# W's ω weight for a turn in place (nominal v = 0: a pose target's align and turn phases): far
# below the body's reach² (≈ 0.05 m² for the AmigoBot), so the guard slows the turn rather than
# adds a drive to it. A robot at its point that the guard made back away while it turned drove
# back and turned again, round after round (the loopback lab's anisotropic run under load).
# Only the choice among safe commands changes: a gap that must open still moves the robot.
TURN_OMEGA_WEIGHT = 1e-3
KEEP_RIGHT_RANGE = 0.35    # m: a neighbour this close ahead makes the robot veer right
KEEP_RIGHT_GAIN = 0.6      # fraction of ω_max of that veer at zero gap
KEEP_RIGHT_CONE = math.radians(70)  # half-angle of "ahead" about the direction of travel
STOPPED_V = 1e-3           # m/s: a filtered |v| below this with a moving nominal = stopped by the guard


@dataclass(frozen=True)
class Neighbour:
    """Another robot as the guard sees it: its body at its newest pose (floor frame) and how far
    beyond that body it may be now (m): its uncertainty bound plus its travel since capture."""

    id: str
    body: Body
    pose: tuple[float, float, float]
    inflation: float
    speed: float = 0.0      # m/s: its recent speed (estimated from its poses)


@dataclass(frozen=True)
class GuardLimits:
    v_max: float            # m/s
    omega_max: float        # rad/s
    period: float           # s: how long one command holds (the bridge period)
    decel: float            # m/s²: the robot's braking deceleration
    margin: float = GUARD_MARGIN
    # s: the camera-to-wheels delay and the robot's speed ramp, during which the old command
    # still acts; added to the period in σ
    latency: float = 0.1


@dataclass
class GuardResult:
    v: float
    omega: float
    status: str             # "free" (nothing near), "filtered", "stopped" (no safe motion), "infeasible"
    active: int = 0         # constraints within reach this command
    closest: float = math.inf  # m: smallest margin h over the constraints (negative: already too close)
    reason: str = ""        # for a stop: what blocked it
    extra: dict = field(default_factory=dict)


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


DETOUR_RANGE = 0.6          # m of gap: a neighbour in the way this close is passed by a detour point
DETOUR_CLEARANCE = 0.03     # m beyond the bodies, inflations and margin at which the detour passes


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


# m of gap inside which a robot makes way for a MOVING robot of higher priority before a jam forms;
# 0 = off: measured worse than the tangent detour alone (two-robot swap, four-way crossing)
YIELD_RANGE = 0.0
MOVING = 0.02              # m/s: a neighbour faster than this is moving
YIELD_SIDESTEP = math.radians(60)  # the way made is away from it, turned this much to the right
USE_DETOUR = True
KEEP_RIGHT = False        # the in-QP veer (superseded by detour_point; kept switchable for experiments)
HELD_V = 0.02              # m/s: slower than this, a robot that wants to travel is held
YIELD_COOLDOWN = 8.0       # s before it makes way for the same robot again (a parked one is gone round)
STUCK_AFTER = 1.5          # s the guard has held a robot that wants to move before it counts as stuck
YIELD_FOR = 2.0            # s a stuck robot backs away from the higher-priority robots near it
WALL = "wall"              # yield_from entry: backing off from the wall
WALL_NEAR = 0.1            # m of body clearance from the wall within which a held robot backs off it
YIELD_SPEED = 0.15         # m/s of that retreat


class CollisionGuard:
    """One robot's guard across commands: filter_command plus the deadlock rule that needs
    memory. A robot the guard has kept from moving for STUCK_AFTER s (a gridlock of three or
    more, which the keep-right turn alone does not resolve) yields for YIELD_FOR s: it backs
    away from every stuck-close neighbour that has priority over it (smaller id), so the
    highest-priority robot of a jam always gets through first. Times in seconds, caller's clock."""

    def __init__(self, robot_id: str, body: Body, region: Region | None, limits: GuardLimits) -> None:
        self.robot_id = robot_id
        self.body = body
        self.region = region
        self.limits = limits
        self.held_since: float | None = None
        self.yield_until = -math.inf
        self.yield_from: tuple[str, ...] = ()
        self.half_width = float(np.abs(body.array[:, 1]).max())  # m: its extent to the side of travel
        self.yielded_to: dict[str, float] = {}  # neighbour -> when this robot last made way for it
        self.counters = {"guard_filtered": 0, "guard_stopped": 0, "guard_infeasible": 0, "guard_yields": 0,
                         "guard_yield_commands": 0, "guard_detours": 0}

    def command(self, now: float, pose: Sequence[float], uncertainty: float, nominal: tuple[float, float],
                neighbours: Sequence[Neighbour], target: Sequence[float] | None = None,
                law: Callable[[Sequence[float], Sequence[float]], tuple[float, float]] | None = None) -> GuardResult:
        """The guarded command for now. With `target` and `law` (the feedback law, pose and
        point -> (v, ω)) a neighbour in the way is passed through detour_point."""
        nominal = (float(nominal[0]), float(nominal[1]))
        if target is not None and law is not None and USE_DETOUR:
            w = detour_point(pose, target, self.body.reach, neighbours, self.region, self.limits.margin,
                             self.half_width)
            if w is not None:
                nominal = law(pose, w)
                self.counters["guard_detours"] += 1
        if now >= self.yield_until:
            # make way for a moving robot of higher priority before a jam forms
            self.yield_from = self._priority_near(pose, neighbours, moving=True) if YIELD_RANGE > 0 else ()
        res = None
        if self.yield_from:
            retreat = self._retreat(pose, neighbours)
            if retreat is not None:
                res = filter_command(self.body, pose, uncertainty, retreat, neighbours, self.region, self.limits,
                                     keep_right=False)
                if abs(res.v) < 0.2 * abs(retreat[0]) and abs(res.omega) < 0.2 * abs(retreat[1]):  # no room: carry on
                    res = None
                    self.yield_until = now
                    self.yield_from = ()
                else:
                    self.counters["guard_yield_commands"] += 1
                    return res
        res = filter_command(self.body, pose, uncertainty, nominal, neighbours, self.region, self.limits,
                             keep_right=KEEP_RIGHT)
        # held: it wants to travel and the guard lets it barely creep
        held = abs(nominal[0]) > 10 * STOPPED_V and abs(res.v) < HELD_V
        if not held:
            self.held_since = None
        elif self.held_since is None:
            self.held_since = now
        elif now - self.held_since >= STUCK_AFTER and now >= self.yield_until:
            ahead = tuple(i for i in self._priority_near(pose, neighbours, moving=False)
                          if now >= self.yielded_to.get(i, -math.inf) + YIELD_COOLDOWN)
            wedged = self._near_wall(pose) and any(
                math.dist(nb.pose[:2], pose[:2]) - self.body.reach - nb.body.reach - nb.inflation < KEEP_RIGHT_RANGE
                for nb in neighbours)
            if not ahead and wedged and now >= self.yielded_to.get(WALL, -math.inf) + YIELD_COOLDOWN:
                ahead = (WALL,)  # wedged between the wall and a robot (no turn is free): back off both
            if ahead:
                self.yielded_to.update({i: now for i in ahead})
                self.yield_from = ahead
                self.yield_until = now + YIELD_FOR
                self.held_since = None
                self.counters["guard_yields"] += 1
        if res.status != "free":
            self.counters[f"guard_{res.status}"] += 1
        return res

    def _priority_near(self, pose: Sequence[float], neighbours: Sequence[Neighbour], *, moving: bool) -> tuple[str, ...]:
        """Neighbours of higher priority (smaller id) near this robot: within YIELD_RANGE and
        moving (moving=True), or within KEEP_RIGHT_RANGE whatever they do (moving=False)."""
        reach = self.body.reach
        limit = YIELD_RANGE if moving else KEEP_RIGHT_RANGE
        return tuple(nb.id for nb in neighbours if nb.id < self.robot_id and (not moving or nb.speed > MOVING) and
                     math.dist(nb.pose[:2], pose[:2]) - reach - nb.body.reach - nb.inflation < limit)

    def _near_wall(self, pose: Sequence[float]) -> bool:
        if self.region is None:
            return False
        from common.bodies import wall_depth
        return -wall_depth(self.body, pose, self.region) < WALL_NEAR

    def _retreat(self, pose: Sequence[float], neighbours: Sequence[Neighbour]) -> tuple[float, float] | None:
        """(v, ω) backing away from the neighbours yielded to: along the away direction, forwards
        or backwards, whichever needs the smaller turn."""
        away = np.zeros(2)
        wedged = WALL in self.yield_from
        if wedged and self.region is not None:
            normals, offsets = self.region.halfplanes
            clear = (offsets[None, :] - self.body.corners(pose) @ normals.T).min(axis=0)   # per edge
            for k in np.nonzero(clear < WALL_NEAR)[0]:
                away -= normals[k]                                        # inwards from every near edge
        reach = self.body.reach
        for nb in neighbours:
            # wedged against the wall: away from every robot near too; else from those yielded to
            near = math.dist(nb.pose[:2], pose[:2]) - reach - nb.body.reach - nb.inflation < KEEP_RIGHT_RANGE
            if nb.id in self.yield_from or (wedged and near):
                d = np.asarray(pose[:2], dtype=float) - np.asarray(nb.pose[:2], dtype=float)
                away += d / max(float(np.hypot(*d)), 1e-9)
        if not away.any():
            return None
        side = YIELD_SIDESTEP if WALL not in self.yield_from else 0.0
        phi = math.atan2(away[1], away[0]) - side - float(pose[2])
        phi = math.atan2(math.sin(phi), math.cos(phi))
        sign = 1.0
        if abs(phi) > math.pi / 2:  # backwards is closer
            sign = -1.0
            phi = math.atan2(math.sin(phi + math.pi), math.cos(phi + math.pi))
        v = sign * YIELD_SPEED * max(0.0, math.cos(phi))
        w = max(-self.limits.omega_max, min(self.limits.omega_max, phi / self.limits.period))
        return v, w
