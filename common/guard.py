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

import bisect
import collections
import math
import weakref
from dataclasses import dataclass, field
from typing import Callable, Mapping, NamedTuple, Sequence

import daqp
import numpy as np
import shapely

from common.bodies import Body, body_gap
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


class Neighbour(NamedTuple):
    """Another robot as the guard sees it: its body at its newest pose (floor frame) and how far
    beyond that body it may be now (m): its uncertainty bound plus its travel since capture.
    Immutable (a named tuple: made for every neighbour on every command, it must be cheap)."""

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
    # "free" (nothing near), "filtered", "stopped" (no safe motion), "infeasible", "blocked" (held
    # short of a target within a neighbour's clearance: CollisionGuard, counted guard_target_blocked)
    status: str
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


DETOUR_RANGE = 0.6          # m of gap: a neighbour in the way this close is passed by a detour point
DETOUR_CLEARANCE = 0.03     # m beyond the bodies, inflations and margin at which the detour passes
# a robot that has gone this far round a neighbour whose clearance disc holds its target, and
# come no DETOUR_PROGRESS m nearer the target meanwhile, is orbiting it: its detours are given up
DETOUR_PROGRESS = 0.01      # m
ORBIT_SWEEP = math.pi / 2   # rad


def reachable_gap(fastest: float, period: float, decel: float) -> float:
    """The gap h* (m) below which sigma(h) < `fastest` (m/s), sigma increasing in h: a
    constraint on a gap of at least h* is kept by every command whose points move no faster
    than `fastest`, so it constrains nothing (the cheap test before any geometry)."""
    if fastest > CREEP:
        return fastest * period + fastest * fastest / (2.0 * decel)   # brake(h*) = fastest
    return CREEP_BAND * (fastest / CREEP - 1.0)                        # on the creep ramp, h* ≤ 0


def _lower(h: np.ndarray, half: bool, period: float, decel: float, h_min: float) -> np.ndarray:
    """−sigma(h/2) (half) or −sigma(h) for a float array h whose minimum is h_min: the rows'
    lower bounds, in few numpy operations. The same function as sigma, rearranged:
    decel·(√(T² + 2h⁺/decel) − T) = √((decel·T)² + 2·decel·h⁺) − decel·T, at least CREEP;
    the branches for h < 0 only when there is such an h."""
    td = period * decel
    s = np.maximum(h, 0.0)
    s *= decel if half else 2.0 * decel         # 2·decel·(h/2) or 2·decel·h
    s += td * td
    np.sqrt(s, out=s)
    np.subtract(td, s, out=s)
    np.minimum(s, -CREEP, out=s)
    if h_min < 0:
        # inside the margin, x = h + CREEP_BAND: the creep ramp CREEP·x/CREEP_BAND for x > 0
        # (in (0, CREEP), where sigma's clip does nothing), x/(2·period) for x ≤ 0; both lines
        # pass through x = 0, so sigma on each side is the smaller (the larger) of the two when
        # the ramp is the shallower (the steeper), and −sigma the larger (the smaller) of their
        # negatives. No np.where: it costs five ufuncs.
        inside = h < 0
        x = h[inside] * 0.5 + CREEP_BAND if half else h[inside] + CREEP_BAND
        ramp, deep = x * (-CREEP / CREEP_BAND), x / (-2.0 * period)
        s[inside] = np.maximum(ramp, deep) if CREEP / CREEP_BAND <= 1.0 / (2.0 * period) else np.minimum(ramp, deep)
    return s


_HALFPLANES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _region_table(region: Region) -> tuple[tuple[tuple[complex, float], ...], complex, float]:
    """Once per region: Ω's edges as (outward unit normal as a complex number, offset m), a
    point c inside (the vertices' mean) and its distance from the nearest edge line (m), so
    that every point q has every edge at least that − |q − c| away. Plain Python numbers: a
    handful of edges and corners cost less so than as arrays, most of all on a bridge's
    path between frames, where numpy's dispatch runs on cold caches."""
    t = _HALFPLANES.get(region)
    if t is None:
        normals, offsets = region.halfplanes
        nc = normals[:, 0] + 1j * normals[:, 1]
        cx, cy = (float(v) for v in region.vertices.mean(axis=0))
        t = _HALFPLANES[region] = (tuple(zip(nc.tolist(), offsets.tolist())), complex(cx, cy),
                                   float((offsets - normals @ (cx, cy)).min()))
    return t


def _lower_one(h: float, half: bool, period: float, decel: float) -> float:
    """_lower for one float h: the same operations in the same order (tests/test_bodies.py
    compares the guard with its reference)."""
    td = period * decel
    s = (h if h > 0.0 else 0.0) * (decel if half else 2.0 * decel)
    s = td - math.sqrt(s + td * td)
    s = s if s < -CREEP else -CREEP
    if h < 0:
        x = h * 0.5 + CREEP_BAND if half else h + CREEP_BAND
        ramp, deep = x * (-CREEP / CREEP_BAND), x / (-2.0 * period)
        s = max(ramp, deep) if CREEP / CREEP_BAND <= 1.0 / (2.0 * period) else min(ramp, deep)
    return s


def _padded(body: Body, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """body.outline as k ≥ its vertex count entries: the last vertex repeated (a zero-length
    edge changes neither the outline nor the inside test; a repeated corner repeats its rows)."""
    v, vc, e, e2 = body.outline
    extra = k - len(v)
    if extra <= 0:
        return v, vc, e, e2
    # the last real edge now ends at the repeated vertex and the padding edges are zero-length,
    # closing back to the first vertex from the last copy: the same outline
    v = np.concatenate([v, np.repeat(v[-1:], extra)])
    ep = np.roll(v, -1) - v
    return v, v.conj(), ep, np.maximum(ep.real * ep.real + ep.imag * ep.imag, 1e-18)


_ARANGE: dict[int, np.ndarray] = {}
_UPPER: dict[tuple[int, float, float], np.ndarray] = {}
_SENSE: dict[int, np.ndarray] = {}
_H = np.diag([1.0, OMEGA_WEIGHT])
_H_TURN = np.diag([1.0, TURN_OMEGA_WEIGHT])


def _arange(n: int) -> np.ndarray:
    a = _ARANGE.get(n)
    if a is None:
        if len(_ARANGE) > 256:
            _ARANGE.clear()
        a = _ARANGE[n] = np.arange(n)
        a.setflags(write=False)
    return a


def _upper(n: int, v_max: float, w_max: float) -> np.ndarray:
    """The QP's upper bounds: |v| ≤ v_max, |ω| ≤ ω_max, then none for the n − 2 rows."""
    u = _UPPER.get((n, v_max, w_max))
    if u is None:
        if len(_UPPER) > 256:
            _UPPER.clear()
        u = _UPPER[(n, v_max, w_max)] = np.full(n, 1e30)
        u[0], u[1] = v_max, w_max
        # DAQP does not write into its inputs (it refuses read-only arrays, so this one stays writable)
    return u


def _sense(n: int) -> np.ndarray:
    s = _SENSE.get(n)
    if s is None:
        if len(_SENSE) > 256:
            _SENSE.clear()
        s = _SENSE[n] = np.zeros(n, dtype=np.int32)   # DAQP does not write into it
    return s


class _Table(NamedTuple):
    """The neighbours of one command as arrays, made once per command: floor-frame centres
    (complex), headings e^{iθ_j} (complex), own reach + theirs (m), inflation + the own
    uncertainty + margin (m), and those two summed: the floor two robots' reach discs and
    margins need; `body`: the one Body they all share, else None."""

    centres: np.ndarray
    headings: np.ndarray
    reaches: np.ndarray
    inflations: np.ndarray
    clear: np.ndarray
    body: Body | None


def _table(neighbours: Sequence[Neighbour], reach: float, uncertainty: float, margin: float) -> _Table:
    b0 = neighbours[0].body
    same = True
    flat: list[float] = []              # one flat list: numpy makes it an array fastest
    cos, sin = math.cos, math.sin
    for _id, b, (x, y, th), inflation, _speed in neighbours:
        if same and b is not b0 and b.vertices != b0.vertices:
            same = False
        r, i = reach + b.reach, inflation + uncertainty + margin
        flat.extend((x, y, cos(th), sin(th), r, i, r + i))
    t = np.array(flat, dtype=float).reshape(-1, 7)
    c = t[:, 0:4].view(complex)        # (n, 2): x + iy, cos θ + i sin θ
    return _Table(c[:, 0], c[:, 1], t[:, 4], t[:, 5], t[:, 6], b0 if same else None)


_CONJUGATES: dict[int, tuple[Body, tuple[complex, ...]]] = {}


def _corner_conjugates(body: Body) -> tuple[complex, ...]:
    """body.outline's conjugated vertices as Python complex numbers, once per body."""
    hit = _CONJUGATES.get(id(body))
    if hit is None or hit[0] is not body:
        if len(_CONJUGATES) > 256:
            _CONJUGATES.clear()
        hit = _CONJUGATES[id(body)] = (body, tuple(body.outline[1].tolist()))
    return hit[1]


# per body and batch size: arrays repeated once per row of a batch, so that numpy's operations on
# them run over one flat array (over a short row at a time, a broadcast costs twice as much)
_TILES: dict[tuple[int, str, int, int], tuple[Body, object]] = {}


def _tiled(body: Body, kind: str, k: int, rows: int):
    key = (id(body), kind, k, rows)
    hit = _TILES.get(key)
    if hit is None or hit[0] is not body:
        if len(_TILES) > 256:
            _TILES.clear()
        if kind == "vertices":      # the footprint padded to k vertices, once per row: (rows·k,) complex
            t = np.tile(_padded(body, k)[0], rows)
        else:                       # a rectangle's (x_min, y_min), (x_max, y_max) per corner: (rows, 2k) floats
            x0, x1, y0, y1 = body.box
            t = (np.tile([x0, y0], (rows, k)), np.tile([x1, y1], (rows, k)))
        hit = _TILES[key] = (body, t)
    return hit[1]


def detour_point(pose: Sequence[float], target: Sequence[float], reach: float, neighbours: Sequence[Neighbour],
                 region: Region | None, margin: float = GUARD_MARGIN, half_width: float | None = None
                 ) -> tuple[float, float] | None:
    """Where to aim instead of `target` (floor frame, m) when the nearest neighbour lies in the
    straight way to it: along the tangent that passes it on this robot's right-hand side at the
    clearance its body needs (keep right: two robots meeting head on both swerve to their own
    right and pass; a parked robot is gone round), the left tangent only when the right one
    leaves Ω. None when the way is free."""
    qx, qy = float(pose[0]), float(pose[1])
    tx, ty = float(target[0]) - qx, float(target[1]) - qy
    dist_t = math.hypot(tx, ty)
    if dist_t < 1e-9:
        return None
    ax, ay = tx / dist_t, ty / dist_t
    side_extent = reach if half_width is None else half_width
    best = None
    # plain floats: a handful of neighbours, most behind or beside the way, is cheaper so than
    # as arrays
    for _id, body, (x, y, _th), inflation, _speed in neighbours:
        ux, uy = x - qx, y - qy
        along = ux * ax + uy * ay
        if along <= 0:
            continue
        r_j = body.reach
        d = math.hypot(ux, uy)
        width = side_extent + r_j + inflation + margin + DETOUR_CLEARANCE
        if along > dist_t + r_j or d - width > DETOUR_RANGE:
            continue
        if abs(ax * uy - ay * ux) >= width:
            continue  # beside the way, not in it
        if best is None or d < best[0]:
            best = (d, ux, uy, width)
    if best is None:
        return None
    d, ux, uy, width = best
    sight = math.atan2(uy, ux)
    alpha = math.asin(min(1.0, width / max(d, 1e-9)))
    step = max(0.05, min(dist_t, d * math.cos(alpha)))
    clearance = reach + margin
    if region is not None:
        normals, offsets = region.halfplanes
    for sign in (-1.0, 1.0):  # right tangent first
        a = sight + sign * alpha
        wx, wy = qx + step * math.cos(a), qy + step * math.sin(a)
        # inside Ω ⊖ disc(reach + margin): every edge at least that far (no shapely: a point
        # outside Ω fails the test whatever its distance)
        if region is None or (float((offsets - normals @ (wx, wy)).min()) if clearance > 0
                              else region.signed_distance((wx, wy))) >= clearance:
            return wx, wy
    return None  # no room on either side: the guard alone (and the priority rule) decide


def filter_command(body: Body, pose: Sequence[float], uncertainty: float, nominal: tuple[float, float],
                   neighbours: Sequence[Neighbour], region: Region | None, limits: GuardLimits,
                   *, keep_right: bool = True, table: _Table | None = None) -> GuardResult:
    """The command closest to `nominal` (v m/s, ω rad/s) that keeps this robot's body out of
    every neighbour's inflated body and inside Ω (see the module docstring). `table`: the
    neighbours as _table(neighbours, body.reach, uncertainty, limits.margin), when the caller
    has made it already.

    Computed in the robot's body frame with complex numbers x + iy (a rotation is one
    multiplication), every neighbour, corner and edge at once, edges on the first axis (numpy
    reduces over a short last axis slowly): the own corners in each neighbour's frame against
    its outline and each neighbour's corners in the own frame against the own outline, one
    batch of point-to-edge distances (for a rectangle along the body axes, the AmigoBot's, the
    nearest point is a clamp). The row r·u ≥ −σ of a material point a along a unit normal n
    (both in the body frame) is r = (n_x, a_x·n_y − a_y·n_x): n·ẇ = v·n·e_θ + ω·n·J(w − q).
    Neighbours and walls out of reach (a gap of at least reachable_gap) are skipped first, from
    their centres alone. So is the neighbours' geometry when their centres alone show that the
    nominal command keeps every row of theirs (no point of the body moves faster than
    |v| + |ω|·reach, and every margin is at least the reach discs' gap) and the wall rows hold
    too: the command is then "free" as the full computation finds it, with the same `active`
    count (the rows are counted, not built), but `closest` is the centre bound, a lower bound
    of the true margin (exact whenever it is below 2·reachable_gap of the nominal's speed).
    The same commands as the floor-frame implementation it replaced (tests/guard_reference.py,
    compared in tests/test_bodies.py); docs/bodies.md, Benchmark."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    v_d, w_d = float(nominal[0]), float(nominal[1])
    T, dec, margin = limits.period + limits.latency, limits.decel, limits.margin
    v_max, w_max = limits.v_max, limits.omega_max
    reach = body.reach
    fastest = v_max + w_max * reach      # m/s: no point of the body moves faster
    h_far = reachable_gap(fastest, T, dec)
    q = complex(x, y)
    back = complex(math.cos(th), -math.sin(th))   # floor -> body frame: times e^{−iθ}
    own_v = body.outline[0]
    rows: list[np.ndarray] = []          # complex r_v + i·r_ω per constraint: r·u ≥ lower
    lower: list[np.ndarray] = []
    closest = math.inf
    veer = 0.0
    v_c = max(-v_max, min(v_max, v_d))
    # the neighbours' rows cannot bind the nominal command when every margin of theirs is above
    # this (m; see the docstring); not with the in-QP keep-right turn, which needs their margins
    clear_above = None if keep_right and v_d != 0.0 else \
        max(0.0, 2.0 * reachable_gap(abs(v_c) + abs(max(-w_max, min(w_max, w_d))) * reach, T, dec)) + 1e-9

    if region is not None:
        edges, centre, inradius = _region_table(region)
        # every corner is at most `reach` nearer to an edge than the robot point: first from the
        # centre alone (far from every wall, the usual case in a large room), then edge by edge,
        # in plain Python (a few edges times a few corners)
        um = uncertainty + margin
        if inradius - abs(q - centre) - um - reach < h_far:
            qc = q.conjugate()
            gaps = [(n, off - (n * qc).real - um) for n, off in edges]   # per edge, at the robot point
            if min([g for _n, g in gaps]) - reach < h_far:
                corners = _corner_conjugates(body)
                hs: list[float] = []
                rs: list[complex] = []
                for n, g in gaps:
                    nb_ = n * back                           # the edge normal in the body frame
                    for cc in corners:
                        w_ = nb_ * cc                        # Re = n·c, Im = r_ω
                        hs.append(g - w_.real)
                        rs.append(complex(-nb_.real, -w_.imag))   # n·ċ ≤ σ  ⇔  −n·ċ ≥ −σ
                h_min = min(hs)
                if h_min < h_far:                            # some corner is within reach of a wall
                    keep_r: list[complex] = []
                    keep_lo: list[float] = []
                    for h_, r_ in zip(hs, rs):
                        lo_ = _lower_one(h_, False, T, dec)
                        # a row binds only if some command in the box could break it
                        if abs(r_.real) * v_max + abs(r_.imag) * w_max + lo_ > 0:
                            keep_r.append(r_)
                            keep_lo.append(lo_)
                    rows.append(np.array(keep_r, dtype=complex))
                    lower.append(np.array(keep_lo, dtype=float))
                    closest = h_min

    if neighbours:
        tab = _table(neighbours, reach, uncertainty, margin) if table is None else table
        rel = tab.centres - q                                 # floor frame: to each centre
        dist = np.abs(rel)
        h_lb = dist - tab.clear                               # a lower bound of every margin h
        shared = tab.body
        reaches, zj, infl = tab.reaches, tab.headings, tab.inflations
        # σ(h/2) < fastest for some h ≥ h_lb: within reach (h_lb/2 < h_far, exactly h_lb < 2·h_far)
        if float(np.maximum.reduce(h_lb)) < 2.0 * h_far:
            sel: Sequence[Neighbour] = neighbours
        else:
            idx = np.nonzero(h_lb < 2.0 * h_far)[0]
            sel = [neighbours[k] for k in idx]
            rel, dist, reaches, zj, infl = rel[idx], dist[idx], reaches[idx], zj[idx], infl[idx]
            if shared is None and sel:
                b0 = sel[0].body
                shared = b0 if all(nb.body is b0 or nb.body.vertices == b0.vertices for nb in sel) else None
        if sel:
            m = len(sel)
            k_nb = len(shared.vertices) if shared is not None else max(len(nb.body.vertices) for nb in sel)
            k = max(len(own_v), k_nb)
            h_sel = float(np.minimum.reduce(h_lb if m == len(neighbours) else h_lb[idx])) if clear_above is not None else 0.0
            if clear_above is not None and h_sel > clear_above:
                # the nominal command keeps every neighbour row: "free" unless a wall row binds it
                w_c = max(-w_max, min(w_max, w_d))
                walls = rows[0] if rows else None
                if walls is None or not len(walls) or \
                        float(np.minimum.reduce((walls * complex(v_c, -w_c)).real - lower[0])) >= -1e-12:
                    return GuardResult(v_c, w_c, "free", (0 if walls is None else len(walls)) + 2 * m * k,
                                       min(closest, h_sel))
            mk = m * k
            z = zj * back                                     # e^{i(θ_j − θ)}
            zr = z.repeat(k)                                  # per point of each neighbour: flat (m·k,)
            c = rel * back                                    # centres in the body frame
            cr = c.repeat(k)
            ov, _ovc, oe, oe2 = _padded(body, k)
            # P[:m]: own corners in each neighbour's frame; P[m:]: its corners in the own frame
            P = np.empty((2 * m, k), dtype=complex)
            flat = P.reshape(-1)
            np.multiply(_tiled(body, "vertices", k, m) - cr, zr.conj(), out=flat[:mk])
            if shared is not None:
                nv, _nvc, ne, ne2 = _padded(shared, k)
                np.add(cr, zr * _tiled(shared, "vertices", k, m), out=flat[mk:])
            else:
                tabs = [_padded(nb.body, k) for nb in sel]
                nv = np.stack([t[0] for t in tabs])
                ne = np.stack([t[2] for t in tabs])
                ne2 = np.stack([t[3] for t in tabs])
                np.add(cr, zr * nv.reshape(-1), out=flat[mk:])
            one = shared is not None and (shared is body or shared.vertices == body.vertices)   # one outline for both halves
            best = inside = None
            box = body.box if one else None
            if box is not None:
                # a rectangle along the body axes (the AmigoBot's): the nearest point of it is the
                # point clamped into it, unless the point is on or inside it (then: below)
                low, high = _tiled(body, "box", k, 2 * m)
                foot = np.maximum(P.view(np.float64), low)     # x, y of each point, clamped
                np.minimum(foot, high, out=foot)
                best = P - foot.view(complex)                  # nearest point -> point
                d = np.abs(best)
                d_min = float(np.minimum.reduce(d, axis=None))
                if d_min <= 1e-9:
                    best = None
            if best is None:
                # polygon tables with the edge on the first axis: (k, 1, 1) shared, (k, 2m, 1) per row
                if one:
                    V, E, E2 = ov[:, None, None], oe[:, None, None], oe2[:, None, None]
                else:
                    V, E, E2 = (np.concatenate([np.broadcast_to(a_, (m, k)), np.broadcast_to(b_, (m, k))]).T[:, :, None]
                                for a_, b_ in ((nv, ov), (ne, oe), (ne2, oe2)))
                # every point against every edge of its outline: the foot, clamped to the edge
                rel_v = P[None, :, :] - V                     # (k edges, 2m, k points)
                pr = rel_v * E.conj()                         # Re: along the edge, Im: cross (≥ 0 inside)
                t = pr.real / E2
                np.maximum(t, 0.0, out=t)
                np.minimum(t, 1.0, out=t)
                off = rel_v - t * E                           # foot -> point
                span = np.abs(off)
                j = span.argmin(axis=0)                       # (2m, k): the nearest edge
                pick = j.ravel() * (2 * m * k) + _arange(2 * m * k)
                best = off.reshape(-1)[pick].reshape(2 * m, k)   # nearest foot -> point
                d = np.abs(best)
                d_min = float(np.minimum.reduce(d, axis=None))
                if float(np.minimum.reduce(dist - reaches)) <= 1e-9:   # reach discs overlap: a point may be inside the other body
                    inside = np.minimum.reduce(pr.imag, axis=0) >= 0
            # the lever of each row, the material point of the own body (body frame): the own
            # corner for P[:m], the own foot P − best for P[m:]
            if d_min > 1e-9:
                # back in the body frame, pointing from the neighbour's body to the own body:
                # own corner − its foot turned back by e^{iφ}; the own foot − its corner
                n = best / d
                nf = n.reshape(-1)
                nf[:mk] *= zr
                np.negative(nf[mk:], out=nf[mk:])
                lever = P   # P[m:]: Im(conj(best)·n) = 0 as n ∥ best, so the corner stands in for the foot
            else:   # a point on the outline: away from the neighbour's centre
                turn = np.concatenate([z, -np.ones(m)])
                n = best * (turn[:, None] / np.maximum(d, 1e-12))
                away = -c / np.maximum(np.abs(c), 1e-9)
                n = np.where(d > 1e-9, n, np.concatenate([away, away])[:, None])
                lever = P - best
            lever.reshape(-1)[:mk] = _tiled(body, "vertices", k, m)   # P[:m] is not needed any more
            if inside is not None and float(np.maximum.reduce(inside, axis=None)):
                d = np.where(inside, -d, d)
                n = np.where(d < 0, -n, n)                    # a point inside: its way out is the other way
            h = (d.reshape(2, m, k) - infl[:, None]).reshape(2 * m, k)
            h_min = float(np.minimum.reduce(h, axis=None))
            if h_min < -DEEP_INSIDE:
                # its worst-case reach covers this body (a stale or fast neighbour): no motion
                # is known to be safe, opening the gap included
                return GuardResult(0.0, 0.0, "infeasible", 0, h_min, "inside a neighbour's worst-case reach")
            r = np.empty((2 * m, k), dtype=complex)
            r.real = n.real
            r.imag = (lever.conj() * n).imag                  # a_x·n_y − a_y·n_x
            rows.append(r.reshape(-1))
            lower.append(_lower(h, True, T, dec, h_min).reshape(-1))
            closest = min(closest, h_min)
            # keep right: the nearest neighbour ahead of the direction of travel
            if keep_right and v_d != 0.0:
                sgn = math.copysign(1.0, v_d)
                towards = c / np.maximum(np.abs(c), 1e-9)
                ahead = towards.real * sgn >= math.cos(KEEP_RIGHT_CONE)
                if ahead.any():
                    # per neighbour: its rows' smallest margin (points on the first axis, where numpy reduces fast)
                    h_pair = np.minimum.reduce(np.ascontiguousarray(np.minimum(h[:m], h[m:]).T), axis=0)
                    h_ahead = float(np.minimum.reduce(h_pair[ahead]))
                    if h_ahead < KEEP_RIGHT_RANGE:
                        veer = min(1.0, 1.0 - h_ahead / KEEP_RIGHT_RANGE)

    # the law's turn fades out as the neighbour ahead comes close, the right turn fades in: the
    # law pulling back towards the target must not balance the veer (a deadlock of its own)
    w_k = (1.0 - veer) * w_d - veer * KEEP_RIGHT_GAIN * w_max
    w_c = max(-w_max, min(w_max, w_k))
    rc = rows[0] if len(rows) == 1 else np.concatenate(rows) if rows else None
    if rc is None or not len(rc):
        return GuardResult(v_c, w_c, "free", 0, closest)
    lo = lower[0] if len(lower) == 1 else np.concatenate(lower)
    A = rc.view(np.float64).reshape(-1, 2)                   # rows (r_v, r_ω), C-contiguous
    nrow = len(lo)
    if veer == 0.0:
        slack = (rc * complex(v_c, -w_c)).real                # r·u = Re(r·conj(u)) for r, u as complex
        if float(np.minimum.reduce(slack - lo)) >= -1e-12:
            return GuardResult(v_c, w_c, "free", nrow, closest)
    turning = v_d == 0.0  # a turn in place: slowed, not turned into a drive (TURN_OMEGA_WEIGHT)
    H = _H_TURN if turning else _H
    f = np.array((-v_c, -(TURN_OMEGA_WEIGHT if turning else OMEGA_WEIGHT) * w_c))   # −H·u_d
    upper = _upper(nrow + 2, v_max, w_max)
    blower = np.empty(nrow + 2)
    blower[0], blower[1] = -v_max, -w_max
    blower[2:] = lo
    sense = _sense(nrow + 2)
    xstar, _fval, exitflag, _info = daqp.solve(H, f, A, upper, blower, sense)
    if exitflag < 1:
        # cannot open every violated margin at once (pinned): then at least close none of them
        np.minimum(lo, 0.0, out=blower[2:])
        xstar, _fval, exitflag, _info = daqp.solve(H, f, A, upper, blower, sense)
    v, w = float(xstar[0]), float(xstar[1])
    if exitflag < 1 or not (math.isfinite(v) and math.isfinite(w)):
        return GuardResult(0.0, 0.0, "infeasible", nrow, closest, "no (v, ω) keeps every margin")
    if abs(v) < STOPPED_V and abs(v_d) > 10 * STOPPED_V:
        return GuardResult(0.0, w, "stopped", nrow, closest, "the way ahead is blocked")
    return GuardResult(v, w, "filtered", nrow, closest)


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
# s without coming DETOUR_PROGRESS m nearer its target before a robot that is not held (it shuttles
# to and fro between detours round different neighbours, at full speed) counts as stuck too
STALLED_AFTER = 3.0
STALL_NEAR = 0.25          # m: within this of its target a robot that makes no progress waits (it is beside a parked one)
YIELD_FOR = 2.0            # s a stuck robot backs away from the higher-priority robots near it
WALL = "wall"              # yield_from entry: backing off from the wall
WALL_NEAR = 0.1            # m of body clearance from the wall within which a held robot backs off it
YIELD_SPEED = 0.15         # m/s of that retreat
ALONG_AXIS_ROOM = 0.01     # m/s: slower than this along its axis, a robot making way for a pinned one has no room

# Making way from a parked robot (CollisionGuard.make_way). A robot at its target commands zero
# and runs no guard, so a neighbour pinned against it (its margins the parked body's, and no
# command of its own frees it) stayed pinned: in the four-way crossing r4, sandwiched between r1
# and the parked r2, could not back out of r1's margins, and r1 could not turn: neither moved
# for 200 s. A neighbour is pinned when its own bridge has commanded it (almost) still although
# its law wants it to move (HeldClocks, from its published commands) for PINNED_AFTER s.
# a command that wants motion (or has no safe one); not "make_way": a robot standing aside is not pinned
HELD_REASONS = frozenset({"drive", "turn", "collision_guard"})
HELD_OMEGA = 0.1           # rad/s: slower turning than this (and |v| < HELD_V) is standing
HELD_FRESH = 1.0           # s: a held robot whose last command is older than this is not known to be held
PINNED_AFTER = 3.0         # s a neighbour must have been held before a parked robot makes way for it
MAKE_WAY_RANGE = 0.03      # m of body gap beyond the guard's margins (own uncertainty, its inflation, GUARD_MARGIN)
MAKE_WAY_CLEAR = 0.15      # m of that gap it keeps backing off to, once it makes way for a neighbour still held
MAKE_WAY_FOR = 3.0         # s it stays aside after the last time a neighbour it makes way for was pinned
MAKE_WAY_DISTANCE = 0.3    # m from its target it may go, at most
MAKE_WAY_MAX = 20.0        # s at most per making way (a neighbour held for another reason does not keep it away)
MAKE_WAY_COOLDOWN = 10.0   # s after it last made way for a neighbour before it makes way for that one again
ARRIVED_NEAR = 0.01        # m: back at its target (a bridge calls 5 mm arrived)
MAKE_WAY_SPEED = 0.05      # m/s of the backing off (below the fleet's cap; slow, it only has to open a margin)


# A neighbour whose bridge is known to hold it still (held_travel): its records must come at least this
# often (s, by the receiving clock; a bridge sends a command at every pose and at least every
# bridge.period), each the next of its sender's sequence (WheelCommand.seq), or its stream is
# not known and its reach is the full worst case
HELD_RECORD_GAP = 0.25
# s: the fastest delivery of a cmd record, which its origin by the receiver's clock may hide
# (common/trust/clock.py: origin = stamp + the envelope of receive − stamp, that envelope the
# sender's offset plus the fastest delivery). A record is stamped as it is made, so that is the
# bus alone: well under a millisecond on loopback (docs/time-and-trust.md); ten times that here
RECORD_FLOOR = 0.01
# the records whose command reached the robot (a record is made as the command is sent): not
# link_lost (nothing was sent; the robot keeps its last command until its watchdog) nor shutdown
# (the bridge is going; the link's close stops the robot after it)
SENT_REASONS = frozenset({"drive", "turn", "arrived", "stale_target", "stale_pose", "clock_offset", "no_target",
                          "no_pose", "estop", "region", "collision_guard", "make_way", "connect", "keepalive",
                          "battery_low", "stalled", "motors_disabled", "teleop", "teleop_deadman"})


def held_travel(age: float, held: float, record_age: float, reach: float, *, v_max: float, accel: float,
                rot_accel: float, settle: float, floor: float, v_held: float = HELD_V,
                omega_held: float = HELD_OMEGA) -> float | None:
    """How far (m) any point of a neighbour's body can be from where its pose put it, `age` s
    after the pose's capture, when its bridge is known to hold it still; None when it is not
    known to (then only the full worst case, services.robot_bridge.guard.neighbour_travel,
    bounds it). Times in s of the receiving bridge's clock; distances in the floor frame.

    Known from its bridge's records (robot/<id>/cmd, HeldClocks.steady): every command it sent
    for the last `held` s stood (|v| ≤ v_held m/s, |ω| ≤ omega_held rad/s, the run's largest,
    each below HELD_V and HELD_OMEGA; whatever its reason: held by its guard, parked, stopped;
    SENT_REASONS, the records of commands sent), the records without a gap (each the next of
    its sequence, none more than HELD_RECORD_GAP s after the one before), the newest made
    `record_age` s ago (its origin by this clock, common/trust/clock.py: that may be up to
    `floor` s, the fastest delivery, after it was truly made).

    Derivation. A bridge records a command as it sends it, in the order its robot gets them
    (services/robot_bridge/service.py, under its lock), and the serial link keeps that order:
    (1) the first still command was made before its record arrived, `held` s ago; it reached
        the robot, and the robot had slowed to it, within `settle` s after (the serial delay
        and cycle, then braking from any speed: latency + v_max/decel + ω_max/rot_decel). Every
        command after it up to the newest record stood too (no record missing). So the robot
        has stood since held − settle s ago at the latest;
    (2) no other command can have reached the robot before the newest record was made, at most
        record_age + floor s ago: every later command is made after it.
    So if held ≥ age + settle, from the capture until tail = min(age, record_age + floor) s ago
    the robot drove at most v_held and turned at most omega_held: a point of its body (at most
    `reach` m from its robot point) moved at most v_held + omega_held·reach m/s. In the last
    `tail` s it may have started anything: its speed up from v_held at `accel` m/s² (at most
    v_max m/s), its turn up from omega_held at `rot_accel` rad/s², which moves a point at most
    `reach` times the angle. Summed:
        (v_held + omega_held·reach)·(age − tail)
        + min(v_max·tail, v_held·tail + accel·tail²/2) + reach·(omega_held·tail + rot_accel·tail²/2).
    Its pose's own uncertainty is not in it (the caller adds it, as to the full bound).
    Assumed, as the full bound assumes them: the neighbour's bridge runs these rules and
    records every command it sends (a bridge that died keeps no such stream: its records stop,
    and HeldClocks.steady says nothing after HELD_RECORD_GAP s)."""
    if held < age + settle:
        return None
    tail = min(age, max(0.0, record_age) + floor)
    still = (v_held + omega_held * reach) * (age - tail)
    drive = min(v_max * tail, v_held * tail + 0.5 * accel * tail * tail)
    turn = reach * (omega_held * tail + 0.5 * rot_accel * tail * tail)
    return still + drive + turn


# records of a neighbour's gapless run kept for commanded_reach (HeldClocks.trail): a bridge
# records a command at each pose (10-30 Hz) and at least every period, so 4-12 s of them, more
# than the 2 s its speed bound takes to fall from v_max = 1 m/s at 0.5 m/s²; a pose older than
# that is bounded from the oldest kept (the bound only loosens)
TRAIL = 128


class CommandedReach(NamedTuple):
    """What a neighbour's commands bound of its motion from its pose's capture until now
    (commanded_reach): its robot point drove at most `distance` m (path length), at most
    `forward` m forward and `back` m backward (signed along its heading as it went), and its
    heading turned within [−cw, ccw] rad (counter-clockwise positive)."""

    distance: float
    forward: float
    back: float
    ccw: float
    cw: float


def commanded_reach(now: float, capture: float, trail: Sequence[tuple[float, float, float]], *, v_max: float,
                    omega_max: float, accel: float, rot_accel: float, decel: float, rot_decel: float,
                    pose_timeout: float, floor: float, latency: float) -> CommandedReach:
    """How far a neighbour can have driven and turned from its pose's capture (`capture` s) until
    `now` s (CommandedReach: m, rad), bounded by the commands its bridge sent it: `trail` =
    HeldClocks.trail, its records of a gapless run, oldest first, each (made s, v m/s, ω rad/s,
    signed: forward, counter-clockwise positive); `made` its origin by this clock, at most
    `floor` s after it was truly made (common/trust/clock.py). Times in s of the receiving
    bridge's clock. An empty trail knows nothing: v_max and omega_max times (now − capture).

    Derivation (the counter-clockwise turn; the clockwise one is the same with −ω, the forward
    and backward drive with ±v, v_max, accel, decel, the path length with |v|). A bridge records
    every command as it sends it, in the order its robot gets them (held_travel), and a command
    reaches the robot at most `latency` s after it was made (the serial delay and the robot's
    cycle). So at time t the command acting on the robot is
    (a) one of the trail's records i whose window [made_i − floor, made_{i+1} + latency] holds t
        (it was made by t at the earliest, and i+1, made by made_{i+1}, has reached the robot
        by made_{i+1} + latency; the newest record's window has no end), or
    (b) one made before the trail's first record, only while t < made_1 + latency, or
    (c) one made after the newest record, only from t ≥ made_n − floor: anything up to
        omega_max until its bridge finds that pose stale (capture + pose_timeout, the
        stale-pose rule the full bound assumes) and its stop has reached the robot (+ latency),
        zero after.
    Let c(t) ≥ 0 be the largest counter-clockwise rate max(ω_c, 0) of these (omega_max for (b)
    and (c)). The robot's rate moves toward its command: away from zero at most at `rot_accel`
    rad/s² (twice the AmigoBot's ROTACC), toward zero at least at `rot_decel` (its ROTDECEL,
    which the full bound's braking assumes too), never beyond omega_max. So its
    counter-clockwise part ω⁺ = max(ω, 0) moves toward max(ω_c, 0) ≤ c(t), rising at most at
    rot_accel and, above it, falling at least at rot_decel; hence ω⁺(t) ≤ u(t), the envelope
    that starts at omega_max (true of any robot) at
    s0 = min(capture, max(made_1 + latency, capture − max(v_max/decel, omega_max/rot_decel)))
    (before (a) covers t it stands at omega_max; any start is sound, an earlier one can only
    lower it, and from omega_max it falls to the commands in omega_max/rot_decel s, so earlier
    would buy little for the work) and moves toward c(t), rising at rot_accel, falling at
    rot_decel: ω⁺ cannot cross u from below while u ≥ c (it only grows while below its
    command), nor outrun u's rise while u < c. So Δθ = ∫ω dt ≤ ∫ω⁺ dt ≤ ∫_capture^now u dt =
    ccw: c is piecewise constant between the windows' ends, and u is integrated exactly on each
    piece (a ramp, then holding c). No rule here assumes how fast the robot speeds up, only at
    most how fast: a robot that lags its commands (or is blocked) is inside the bounds.
    Assumed, as held_travel and the full bound assume them: the neighbour's bridge runs these
    rules and records every command it sends; a bridge whose records stop leaves (c) from its
    newest record on."""
    span = now - capture
    n = len(trail)
    if n == 0 or span <= 0.0:
        span = max(0.0, span)
        return CommandedReach(v_max * span, v_max * span, v_max * span, omega_max * span, omega_max * span)
    # per piece each envelope moves toward its command: a ramp at its rise or fall, then holding
    # it. Inlined (this runs per neighbour and command), the same arithmetic as the reference's
    # _follow per envelope and piece (tests/reach_reference.py; compared exactly in
    # tests/test_guard_crossing.py). Measured: a _follow call per envelope and piece made two
    # near neighbours' bounds 300 -> 440 µs per command at v_max, one loop for the pieces before
    # and after the capture 300 -> 350 (`bench/bridge_path.py --bounds 1000 --neighbours near`)
    first = trail[0][0] + latency          # from here the robot acts on the trail's commands
    after = trail[-1][0] - floor           # from here a command made after the newest may act
    stale = capture + pose_timeout + latency   # from here an unknown command is a stop
    start = min(capture, max(first, capture - max(v_max / decel, omega_max / rot_decel)))
    # the first record whose window reaches past start (made + latency rises along the trail)
    lo = max(0, bisect.bisect_right(trail, start, key=lambda r: r[0] + latency) - 1)
    rec = trail[lo:] if lo else trail
    begins = [r[0] - floor for r in rec]  # when each may act at the earliest
    ends = [r[0] + latency for r in rec]  # when each has reached the robot (the window before ends)
    # the cuts from start to now, in order; one twice makes a piece of 0 s, which changes nothing
    ts = [start, capture, now, first, after, stale, *begins, *ends[1:]]
    ts.sort()
    ts = ts[bisect.bisect_left(ts, start):bisect.bisect_right(ts, now)]
    last = len(rec) - 1
    lo = hi = 0                           # the records that may act in a piece: rec[lo:hi]
    # envelopes of |v|, v⁺, v⁻, ω⁺, ω⁻ and their integrals since the capture
    u_a = u_f = u_b = v_max
    u_l = u_r = omega_max
    dist = fwd = back = ccw = cw = 0.0
    cap = ts.index(capture)   # the pieces before it only move the envelopes: no integrals there
    a = ts[0]
    for b in ts[1:cap + 1]:
        m = 0.5 * (a + b)
        if m < first or (after <= m < stale):
            cf = cb = v_max
            cl = cr = omega_max
        else:
            while lo < last and ends[lo + 1] <= m:   # record lo's window ended
                lo += 1
            while hi <= last and begins[hi] <= m:     # record hi's has begun
                hi += 1
            cf = cb = cl = cr = 0.0
            for _, v, w in rec[lo:hi]:
                if v > cf:
                    cf = v
                elif -v > cb:
                    cb = -v
                if w > cl:
                    cl = w
                elif -w > cr:
                    cr = -w
        ca = cf if cf >= cb else cb
        h = b - a
        if u_a < ca:
            t = (ca - u_a) / accel
            if h <= t:
                u_a = u_a + accel * h
            else:
                u_a = ca
        elif u_a > ca:
            t = (u_a - ca) / decel
            if h <= t:
                u_a = u_a - decel * h
            else:
                u_a = ca
        else:
            pass
        if u_f < cf:
            t = (cf - u_f) / accel
            if h <= t:
                u_f = u_f + accel * h
            else:
                u_f = cf
        elif u_f > cf:
            t = (u_f - cf) / decel
            if h <= t:
                u_f = u_f - decel * h
            else:
                u_f = cf
        else:
            pass
        if u_b < cb:
            t = (cb - u_b) / accel
            if h <= t:
                u_b = u_b + accel * h
            else:
                u_b = cb
        elif u_b > cb:
            t = (u_b - cb) / decel
            if h <= t:
                u_b = u_b - decel * h
            else:
                u_b = cb
        else:
            pass
        if u_l < cl:
            t = (cl - u_l) / rot_accel
            if h <= t:
                u_l = u_l + rot_accel * h
            else:
                u_l = cl
        elif u_l > cl:
            t = (u_l - cl) / rot_decel
            if h <= t:
                u_l = u_l - rot_decel * h
            else:
                u_l = cl
        else:
            pass
        if u_r < cr:
            t = (cr - u_r) / rot_accel
            if h <= t:
                u_r = u_r + rot_accel * h
            else:
                u_r = cr
        elif u_r > cr:
            t = (u_r - cr) / rot_decel
            if h <= t:
                u_r = u_r - rot_decel * h
            else:
                u_r = cr
        else:
            pass
        a = b
    for b in ts[cap + 1:]:
        m = 0.5 * (a + b)
        if m < first or (after <= m < stale):
            cf = cb = v_max
            cl = cr = omega_max
        else:
            while lo < last and ends[lo + 1] <= m:   # record lo's window ended
                lo += 1
            while hi <= last and begins[hi] <= m:     # record hi's has begun
                hi += 1
            cf = cb = cl = cr = 0.0
            for _, v, w in rec[lo:hi]:
                if v > cf:
                    cf = v
                elif -v > cb:
                    cb = -v
                if w > cl:
                    cl = w
                elif -w > cr:
                    cr = -w
        ca = cf if cf >= cb else cb
        h = b - a
        if u_a < ca:
            t = (ca - u_a) / accel
            if h <= t:
                da = (u_a + 0.5 * accel * h) * h
                u_a = u_a + accel * h
            else:
                da = 0.5 * (u_a + ca) * t + ca * (h - t)
                u_a = ca
        elif u_a > ca:
            t = (u_a - ca) / decel
            if h <= t:
                da = (u_a - 0.5 * decel * h) * h
                u_a = u_a - decel * h
            else:
                da = 0.5 * (u_a + ca) * t + ca * (h - t)
                u_a = ca
        else:
            da = u_a * h
        if u_f < cf:
            t = (cf - u_f) / accel
            if h <= t:
                df = (u_f + 0.5 * accel * h) * h
                u_f = u_f + accel * h
            else:
                df = 0.5 * (u_f + cf) * t + cf * (h - t)
                u_f = cf
        elif u_f > cf:
            t = (u_f - cf) / decel
            if h <= t:
                df = (u_f - 0.5 * decel * h) * h
                u_f = u_f - decel * h
            else:
                df = 0.5 * (u_f + cf) * t + cf * (h - t)
                u_f = cf
        else:
            df = u_f * h
        if u_b < cb:
            t = (cb - u_b) / accel
            if h <= t:
                db = (u_b + 0.5 * accel * h) * h
                u_b = u_b + accel * h
            else:
                db = 0.5 * (u_b + cb) * t + cb * (h - t)
                u_b = cb
        elif u_b > cb:
            t = (u_b - cb) / decel
            if h <= t:
                db = (u_b - 0.5 * decel * h) * h
                u_b = u_b - decel * h
            else:
                db = 0.5 * (u_b + cb) * t + cb * (h - t)
                u_b = cb
        else:
            db = u_b * h
        if u_l < cl:
            t = (cl - u_l) / rot_accel
            if h <= t:
                dl = (u_l + 0.5 * rot_accel * h) * h
                u_l = u_l + rot_accel * h
            else:
                dl = 0.5 * (u_l + cl) * t + cl * (h - t)
                u_l = cl
        elif u_l > cl:
            t = (u_l - cl) / rot_decel
            if h <= t:
                dl = (u_l - 0.5 * rot_decel * h) * h
                u_l = u_l - rot_decel * h
            else:
                dl = 0.5 * (u_l + cl) * t + cl * (h - t)
                u_l = cl
        else:
            dl = u_l * h
        if u_r < cr:
            t = (cr - u_r) / rot_accel
            if h <= t:
                dr = (u_r + 0.5 * rot_accel * h) * h
                u_r = u_r + rot_accel * h
            else:
                dr = 0.5 * (u_r + cr) * t + cr * (h - t)
                u_r = cr
        elif u_r > cr:
            t = (u_r - cr) / rot_decel
            if h <= t:
                dr = (u_r - 0.5 * rot_decel * h) * h
                u_r = u_r - rot_decel * h
            else:
                dr = 0.5 * (u_r + cr) * t + cr * (h - t)
                u_r = cr
        else:
            dr = u_r * h
        dist += da
        fwd += df
        back += db
        ccw += dl
        cw += dr
        a = b
    return CommandedReach(dist, fwd, back, ccw, cw)


class HeldClocks:
    """Since when each robot has been held, from the commands its bridge publishes
    (robot/<id>/cmd, WheelCommand): held while a command's reason wants motion (HELD_REASONS)
    and its |v| < HELD_V m/s and |ω| < HELD_OMEGA rad/s. Times in seconds of the caller's clock
    (the receiving bridge's, not the stamps: another machine's clock). Pure, no I/O.

    Besides (steady): since when its records have been still ones (a command that stands,
    whatever its reason, SENT_REASONS) without a gap, for held_travel: each record's `seq` the next of the one before (a record lost on the bus, or a
    bridge that restarted, breaks the run), none more than HELD_RECORD_GAP s after the one
    before by receipt, and when the newest was made (`made`: its origin by the caller's clock,
    common/trust/clock.py; default its receipt). And (trail) the newest records of its gapless
    run of sent commands, moving or not, for commanded_reach."""

    def __init__(self) -> None:
        self.since: dict[str, float] = {}     # robot -> when its current run of held commands began
        self.last: dict[str, float] = {}      # robot -> its newest held command
        self.steady_since: dict[str, float] = {}   # robot -> receipt of the first record of its gapless still run
        self.made: dict[str, float] = {}      # robot -> when the newest record of that run was made
        self.seq: dict[str, int | None] = {}  # robot -> its newest record's seq (any record)
        self.received: dict[str, float] = {}  # robot -> receipt of its newest record (any)
        self.peak: dict[str, tuple[float, float]] = {}  # robot -> largest |v| m/s, |ω| rad/s of that run
        # robot -> its newest records of a gapless run of sent ones (made s, v, ω), for commanded_reach
        self.trails: dict[str, collections.deque[tuple[float, float, float]]] = {}

    def on_command(self, robot: str, now: float, v: float, omega: float, reason: str, *,
                   seq: int | None = None, made: float | None = None) -> None:
        held = reason in HELD_REASONS and abs(v) < HELD_V and abs(omega) < HELD_OMEGA
        if held:
            self.since.setdefault(robot, now)
            self.last[robot] = now
        else:
            self.since.pop(robot, None)
            self.last.pop(robot, None)
        # still (held_travel): any command the robot got that (almost) stands, whatever its reason
        still = reason in SENT_REASONS and abs(v) < HELD_V and abs(omega) < HELD_OMEGA
        prev_seq, prev_at = self.seq.get(robot), self.received.get(robot)
        gapless = (seq is not None and prev_seq is not None and seq == prev_seq + 1
                   and prev_at is not None and now - prev_at <= HELD_RECORD_GAP)
        # another thread may read steady() between these writes (a bridge's Zenoh thread writes,
        # its act reads): each is one dict operation, ordered so that what it reads is a whole run
        # or an older, more cautious view of it (an older `made`, a run that has not begun)
        self.seq[robot], self.received[robot] = seq, now
        at = now if made is None else min(now, made)
        if still and seq is not None and gapless and robot in self.steady_since:
            pv, pw = self.peak[robot]
            self.peak[robot] = (max(pv, abs(v)), max(pw, abs(omega)))
            self.made[robot] = at
        elif still and seq is not None:             # a run starts (again) with this record
            self.steady_since.pop(robot, None)
            self.peak[robot] = (abs(v), abs(omega))
            self.made[robot] = at
            self.steady_since[robot] = now
        else:                                       # moving, or not known to follow the one before
            self.steady_since.pop(robot, None)
        # the trail (commanded_reach): every sent record of the run, moving or not. Its `made`
        # never before the one before: the records were made in order, so that only moves a
        # record's known bounds (made − floor, made) to ones that still hold
        trail = self.trails.get(robot)
        if reason in SENT_REASONS and seq is not None and gapless and trail is not None:
            trail.append((max(at, trail[-1][0]), v, omega))
        elif reason in SENT_REASONS and seq is not None:
            self.trails[robot] = collections.deque([(at, v, omega)], maxlen=TRAIL)
        else:                                       # not sent, or not known to follow: nothing known
            self.trails.pop(robot, None)

    def trail(self, robot: str) -> Sequence[tuple[float, float, float]]:
        """The robot's newest records of a gapless run of sent commands, oldest first, each (made
        s by the caller's clock, v m/s, ω rad/s), for commanded_reach; empty when none is
        known. A stream that stopped needs no check here: commanded_reach takes anything as
        possible from the newest record on. A copy (one C call: whole, though another thread
        appends to the run)."""
        trail = self.trails.get(robot)
        return () if trail is None else tuple(trail)

    def held_for(self, robot: str, now: float) -> float:
        """s the robot has been held until now; 0 when it is not (or its commands stopped coming)."""
        since = self.since.get(robot)
        if since is None or now - self.last[robot] > HELD_FRESH:
            return 0.0
        return max(0.0, now - since)

    def all_held(self, now: float) -> dict[str, float]:
        return {r: self.held_for(r, now) for r in self.since}

    def steady(self, robot: str, now: float) -> tuple[float, float, float, float] | None:
        """(s its gapless run of still records has lasted since the first one arrived, s since the
        newest was made, the run's largest |v| m/s and |ω| rad/s) for held_travel; None when
        there is no such run or its newest record arrived more than HELD_RECORD_GAP s ago (a
        stream that stopped: nothing is known)."""
        since = self.steady_since.get(robot)
        if since is None or now - self.received.get(robot, -math.inf) > HELD_RECORD_GAP:
            return None
        return (now - since, now - self.made[robot], *self.peak[robot])


class CollisionGuard:
    """One robot's guard across commands: filter_command plus the deadlock rule that needs
    memory. A robot the guard has kept from moving for STUCK_AFTER s (a gridlock of three or
    more, which the keep-right turn alone does not resolve), or that has driven for
    STALLED_AFTER s without coming DETOUR_PROGRESS m nearer its target while farther than
    STALL_NEAR from it (a livelock: it shuttles
    between detours round different neighbours and is never held), yields for YIELD_FOR s: it
    backs away from every stuck-close neighbour that has priority over it (smaller id), so the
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
        # progress towards the current target while detouring (_detour_allowed)
        self.progress_target: tuple[float, float] | None = None
        self.nearest = math.inf          # m: the nearest it has been to that target
        self.progress_at = -math.inf     # s: when it last came DETOUR_PROGRESS m nearer (or got that target)
        # (neighbour, the robot's bearing from it, rad swept round it since the last progress)
        self.orbit: tuple[str, float, float] | None = None
        self.detour_given_up = False
        # making way from a parked robot (make_way): for whom, until when, since when, for which target
        self.yield_pinned: str | None = None     # the pinned neighbour holding its target it makes way for
        self.make_way_from: tuple[str, ...] = ()
        self.make_way_until = -math.inf
        self.make_way_since = -math.inf
        self.make_way_target: tuple[float, float] | None = None
        self.made_way_for: dict[str, float] = {}   # neighbour -> when it was last made way for
        self.counters = {"guard_filtered": 0, "guard_stopped": 0, "guard_infeasible": 0, "guard_yields": 0,
                         "guard_yield_commands": 0, "guard_detours": 0, "guard_target_blocked": 0, "guard_detours_given_up": 0,
                         "guard_make_way": 0, "guard_make_way_commands": 0}

    def command(self, now: float, pose: Sequence[float], uncertainty: float, nominal: tuple[float, float],
                neighbours: Sequence[Neighbour], target: Sequence[float] | None = None,
                law: Callable[[Sequence[float], Sequence[float]], tuple[float, float]] | None = None,
                held_for: Mapping[str, float] | None = None) -> GuardResult:
        """The guarded command for now. With `target` and `law` (the feedback law, pose and
        point -> (v, ω)) a neighbour in the way is passed through detour_point. `held_for`: per
        neighbour, s its bridge has held it (HeldClocks; None: not known, as 0): a robot held
        short of a target within a neighbour's clearance makes way for that neighbour all the
        same when it is pinned too (held PINNED_AFTER s), as a parked one is not."""
        nominal = (float(nominal[0]), float(nominal[1]))
        if target is not None:
            self._track_progress(now, pose, target)
        if target is not None and law is not None and USE_DETOUR and self._detour_allowed(now, pose, target, neighbours):
            w = detour_point(pose, target, self.body.reach, neighbours, self.region, self.limits.margin,
                             self.half_width)
            if w is not None:
                nominal = law(pose, w)
                self.counters["guard_detours"] += 1
        if self.yield_pinned is not None:
            # making way for a pinned neighbour that holds its target: until that one is free
            # (no longer held) or this body is out of its turning disc, however long that takes
            nb = next((n for n in neighbours if n.id == self.yield_pinned), None)
            if (nb is not None and held_for is not None and held_for.get(nb.id, 0.0) > 0.0
                    and self._in_turning_disc(pose, uncertainty, nb)):
                self.yield_until = max(self.yield_until, now + self.limits.period)
            else:
                self.yield_pinned = None
        if now >= self.yield_until:
            # make way for a moving robot of higher priority before a jam forms
            self.yield_from = self._priority_near(pose, neighbours, moving=True) if YIELD_RANGE > 0 else ()
        res = None
        # the neighbours as arrays once for both filters below
        table = _table(neighbours, self.body.reach, uncertainty, self.limits.margin) if neighbours else None
        if self.yield_from:
            retreat = self._retreat(pose, neighbours)
            if retreat is not None:
                res = filter_command(self.body, pose, uncertainty, retreat, neighbours, self.region, self.limits,
                                     keep_right=False, table=table)
                if abs(res.v) < 0.2 * abs(retreat[0]) and abs(res.omega) < 0.2 * abs(retreat[1]):  # no room
                    if self.yield_pinned is not None:
                        # making way for a pinned neighbour that holds its target: along its own
                        # axis, or standing (a robot of the lab parked behind makes way, make_way)
                        self.counters["guard_yield_commands"] += 1
                        return self._along_own_axis(pose, uncertainty, neighbours, table)
                    res = None          # carry on
                    self.yield_until = now
                    self.yield_from = ()
                else:
                    self.counters["guard_yield_commands"] += 1
                    return res
        res = filter_command(self.body, pose, uncertainty, nominal, neighbours, self.region, self.limits,
                             keep_right=KEEP_RIGHT, table=table)
        # held: it wants to travel and the guard lets it barely creep
        held = abs(nominal[0]) > 10 * STOPPED_V and abs(res.v) < HELD_V
        # (no safe command at all stays "infeasible": the bridge stops with collision_guard)
        blocker = (self._blocker(target, neighbours)
                   if held and target is not None and res.status != "infeasible" else None)
        if blocker is not None:
            # its target lies within a neighbour's clearance: it stays as near as the barrier lets
            # it (creeping on where the footprints allow) and says so, until that neighbour leaves
            self.counters["guard_target_blocked"] += 1
            res = GuardResult(res.v, res.omega, "blocked", res.active, res.closest,
                              f"the target is within {blocker}'s clearance")
        if not held:
            self.held_since = None
        elif self.held_since is None:
            self.held_since = now
        # stuck: held for STUCK_AFTER s, or driving without getting nearer for STALLED_AFTER s (a
        # four-way jam shuttles: every robot backs and fills between detours, none is ever held)
        stalled = (target is not None and abs(nominal[0]) > 10 * STOPPED_V
                   and now - self.progress_at >= STALLED_AFTER and self.nearest > STALL_NEAR)
        if ((self.held_since is not None and now - self.held_since >= STUCK_AFTER) or stalled) and now >= self.yield_until:
            # never for a parked neighbour that holds the target: backing off to come back changes
            # nothing (it made r2 dance in and out by r1 for a minute); it waits, blocked. But a
            # neighbour that holds the target and is pinned itself (wants to move, held) leaves
            # once it can: in the four-way crossing r1, side by side with r4 and inside its
            # margins, could not turn to its target, and r4, waiting for r1, never made way
            def held_long(i: str) -> bool:
                return held_for is not None and held_for.get(i, 0.0) >= PINNED_AFTER
            ahead = tuple(i for i in self._priority_near(pose, neighbours, moving=False)
                          if now >= self.yielded_to.get(i, -math.inf) + YIELD_COOLDOWN
                          and (i != blocker or held_long(i)))
            wedged = self._near_wall(pose) and any(
                math.dist(nb.pose[:2], pose[:2]) - self.body.reach - nb.body.reach - nb.inflation < KEEP_RIGHT_RANGE
                for nb in neighbours)
            if not ahead and wedged and blocker is None and now >= self.yielded_to.get(WALL, -math.inf) + YIELD_COOLDOWN:
                ahead = (WALL,)  # wedged between the wall and a robot (no turn is free): back off both
            if ahead:
                self.yield_pinned = blocker if blocker in ahead else None
                self.yielded_to.update({i: now for i in ahead})
                self.yield_from = ahead
                self.yield_until = now + YIELD_FOR
                self.held_since = None
                self.progress_at = self.yield_until   # its stall clock restarts once it has made way
                self.counters["guard_yields"] += 1
        if res.status not in ("free", "blocked"):  # blocked: counted above
            self.counters[f"guard_{res.status}"] += 1
        return res

    def jammed(self, still: float, still_for: float) -> bool:
        """In a jam: its own commands have stood `still` ≥ `still_for` s (the caller's count), or
        it is making way for a pinned neighbour (rule 3's exception) or from a parked spot (rule 4).
        Then a neighbour that stands may be bounded by its bridge's records
        (services.robot_bridge.guard.known_travel)."""
        return still >= still_for or self.yield_pinned is not None or bool(self.make_way_from)

    def away_for(self, target: Sequence[float]) -> bool:
        """True while this robot has left `target` (floor frame, m) to make way and is not back:
        its bridge then asks make_way before it drives back."""
        return self.make_way_target == (float(target[0]), float(target[1]))

    def ignores(self, rid: str, pose: Sequence[float], uncertainty: float, target: Sequence[float] | None,
                centre: Sequence[float], radius: float) -> bool:
        """True when neighbour `rid`, known to lie within `radius` m of `centre` (floor frame, m:
        every point of its body grown by its inflation, wherever its Neighbour places it),
        changes nothing of this guard's next command at `pose` with `uncertainty` (m) toward
        `target` (floor frame, m; None: none) and nothing of its state: every rule here reads a
        neighbour only inside a range of its body grown by its inflation, and this one is beyond
        all of them. So two Neighbours of it that both lie in that disc (the full bound at its
        pose and the records' tighter one placed elsewhere: the bridge's known_travel) give the
        same commands (tests/test_guard_crossing.py compares every command of four robots
        driving corner to corner). With d the centre's distance − radius, a lower bound of its
        grown body's distance from the robot point, the ranges (m):
        - filter_command: a margin lower bound of d − reach − uncertainty − margin at least
          2·reachable_gap of the limits' fastest point (then its rows are not built);
        - detour_point: d beyond DETOUR_RANGE + the half width + margin + DETOUR_CLEARANCE;
        - _priority_near, the wedged test, _retreat: d − reach at least KEEP_RIGHT_RANGE
          (YIELD_RANGE if larger); _within_margins (make_way): d − reach beyond uncertainty +
          margin + MAKE_WAY_CLEAR; _in_turning_disc: d − reach at least uncertainty + margin;
        - _blocker (and _detour_allowed by it): the centre's distance from the target − radius
          at least the half width + margin + DETOUR_CLEARANCE;
        and never a neighbour the guard's state names (made way for, yielding to, orbiting):
        _retreat and _along_own_axis read those wherever they are. The limits are the ones the
        command will run with (the caller sets its speed cap first)."""
        if rid in self.yield_from or rid == self.yield_pinned or rid in self.make_way_from or \
                (self.orbit is not None and self.orbit[0] == rid):
            return False
        lim, reach, eps = self.limits, self.body.reach, 1e-6   # eps: the sums' rounding
        d = math.hypot(centre[0] - pose[0], centre[1] - pose[1]) - radius
        h_far = reachable_gap(lim.v_max + lim.omega_max * reach, lim.period + lim.latency, lim.decel)
        near = max(reach + uncertainty + lim.margin + 2.0 * h_far,
                   DETOUR_RANGE + self.half_width + lim.margin + DETOUR_CLEARANCE,
                   reach + max(KEEP_RIGHT_RANGE, YIELD_RANGE),
                   reach + uncertainty + lim.margin + max(MAKE_WAY_RANGE, MAKE_WAY_CLEAR))
        if d <= near + eps:
            return False
        return target is None or (math.hypot(centre[0] - target[0], centre[1] - target[1]) - radius
                                  > self.half_width + lim.margin + DETOUR_CLEARANCE + eps)

    def make_way(self, now: float, pose: Sequence[float], uncertainty: float, target: Sequence[float],
                 neighbours: Sequence[Neighbour], held_for: Mapping[str, float]) -> GuardResult | None:
        """The command of a robot parked at `target` (or away from it making way): None to keep
        its own (zero when parked: nothing is pinned against it, it does not move), else a
        guarded command. `held_for`: per neighbour, s its bridge has held it (HeldClocks). Floor
        frame, m, rad; now in s.

        A neighbour is pinned against this robot when it has been held PINNED_AFTER s and its
        body is within MAKE_WAY_RANGE of this body's margins (the gap its guard keeps from this
        one: own uncertainty + its inflation + the margin). This robot then makes way: it backs
        away from the pinned neighbours (forwards or backwards, whichever needs the smaller turn)
        at MAKE_WAY_SPEED, every command through filter_command (never into a body or out of
        Ω), while one is still pinned and until it is MAKE_WAY_DISTANCE from its target; it stays
        aside until none of them has been pinned for MAKE_WAY_FOR s (at most MAKE_WAY_MAX s),
        then its own law drives it back (its ordinary guarded drive). For each neighbour once
        per MAKE_WAY_COOLDOWN s: two robots whose targets cannot both be stood on would
        otherwise take turns for ever (the planner keeps targets further apart than the guard's
        margins, so in a lab they can). A new target ends it."""
        key = (float(target[0]), float(target[1]))
        if self.make_way_target is not None and self.make_way_target != key:
            self.make_way_from, self.make_way_until, self.make_way_target = (), -math.inf, None
        pinned = tuple(nb.id for nb in neighbours
                       if held_for.get(nb.id, 0.0) >= PINNED_AFTER and self._within_margins(pose, uncertainty, nb))
        if now >= self.make_way_until:
            fresh = tuple(i for i in pinned if now >= self.made_way_for.get(i, -math.inf) + MAKE_WAY_COOLDOWN)
            if not fresh:
                self.make_way_from = ()
                if math.hypot(key[0] - float(pose[0]), key[1] - float(pose[1])) <= ARRIVED_NEAR:
                    self.make_way_target = None       # back (or never left)
                return None
            self.make_way_from, self.make_way_since, self.make_way_target = fresh, now, key
            self.counters["guard_make_way"] += 1
        # once making way, a neighbour still held, or moving (on its way out), counts until it
        # is MAKE_WAY_CLEAR off the margins: a few cm do not free a pinned robot
        still = tuple(nb.id for nb in neighbours if nb.id in self.make_way_from
                      and (held_for.get(nb.id, 0.0) > 0.0 or nb.speed > MOVING)
                      and self._within_margins(pose, uncertainty, nb, MAKE_WAY_CLEAR))
        if still and now - self.make_way_since < MAKE_WAY_MAX:
            self.make_way_until = now + MAKE_WAY_FOR
            self.made_way_for.update({i: now for i in still})
        self.counters["guard_make_way_commands"] += 1
        stand = GuardResult(0.0, 0.0, "filtered", 0, math.inf, "making way")
        if not still or math.hypot(key[0] - float(pose[0]), key[1] - float(pose[1])) >= MAKE_WAY_DISTANCE:
            return stand
        speed = min(MAKE_WAY_SPEED, self.limits.v_max)
        away = self._away(pose, [nb for nb in neighbours if nb.id in still], speed)
        if away is None:
            return stand
        res = filter_command(self.body, pose, uncertainty, away, neighbours, self.region, self.limits, keep_right=False)
        if res.status == "infeasible":
            return stand
        return res

    def _within_margins(self, pose: Sequence[float], uncertainty: float, nb: Neighbour,
                        beyond: float = MAKE_WAY_RANGE) -> bool:
        """nb's body within `beyond` m of the margin the guards keep from this body (m)."""
        keep = uncertainty + nb.inflation + self.limits.margin + beyond
        if math.dist(nb.pose[:2], pose[:2]) - self.body.reach - nb.body.reach > keep:
            return False          # their reach discs are further apart: no need for the polygons
        return body_gap(self.body, pose, nb.body, nb.pose) < keep

    def _in_turning_disc(self, pose: Sequence[float], uncertainty: float, nb: Neighbour) -> bool:
        """This body within the disc nb's body sweeps turning in place about its robot point,
        grown by the margins the guards keep (its inflation, own uncertainty, GUARD_MARGIN)."""
        keep = nb.body.reach + nb.inflation + uncertainty + self.limits.margin
        return shapely.distance(self.body.polygon(pose), shapely.Point(nb.pose[0], nb.pose[1])) < keep

    def _away(self, pose: Sequence[float], from_: Sequence[Neighbour], speed: float) -> tuple[float, float] | None:
        """(v, ω) off the lines the neighbours `from_` can drive along: a unicycle moves only along
        its heading, so a pinned one is freed by the floor ahead of and behind it (in the
        crossing r2 backed straight away from r4 and so along r4's way out, and stood in it again).
        Per neighbour the unit vector from its axis to this robot (its right-hand normal when
        this robot is on the axis); their sum, forwards or backwards, whichever needs the smaller
        turn. Floor frame, m, rad; speed m/s."""
        ax = ay = 0.0
        qx, qy = float(pose[0]), float(pose[1])
        for nb in from_:
            ex, ey = math.cos(nb.pose[2]), math.sin(nb.pose[2])
            dx, dy = qx - nb.pose[0], qy - nb.pose[1]
            along = dx * ex + dy * ey
            px, py = dx - along * ex, dy - along * ey      # off its axis
            d = math.hypot(px, py)
            if d < 1e-6:
                px, py, d = ey, -ex, 1.0                     # on its axis: to its right
            ax, ay = ax + px / d, ay + py / d
        if math.hypot(ax, ay) < 1e-9:
            return None
        return self._along(math.atan2(ay, ax), float(pose[2]), speed)

    def _detour_allowed(self, now: float, pose: Sequence[float], target: Sequence[float],
                        neighbours: Sequence[Neighbour]) -> bool:
        """False once the robot has gone ORBIT_SWEEP rad round a neighbour whose clearance disc
        holds its target without coming DETOUR_PROGRESS m nearer to the target than it ever
        was: detour_point aims along the tangent of that disc, which never reaches a point
        inside it, so the robot went round and round (r2 circled a parked r1 for 60 s in
        test_lab_session's `trial home`, its home 7 cm away and 0.44 m from r1's, inside the
        0.45 m disc). It then goes straight, as near as the barrier allows, until the target
        changes or no disc holds it (counted guard_detours_given_up). Robots passing each
        other, or jammed far from their targets, keep their detours.

        Also False while the robot is nearer its target than any point of that neighbour's body
        can be (‖q − t‖ < ‖c − t‖ − its reach): every point of the straight way is then nearer
        the target than the body, so the body is not in it, and the tangent (the right-hand
        one, wherever the target is) only leads round the neighbour, away from the target.
        `trial home` in test_lab_session: r2, 6 cm from its home and facing away, was pushed 3 cm
        further by the barrier while it turned, then detoured round r1 (its home 0.43 m from
        r1, inside the 0.44 m disc) until the quarter turn gave up, 0.65 m off and wedged by
        the wall, where it stood for the rest of the test (tests/test_guard_homing.py)."""
        blocker = self._blocker(target, neighbours)
        if blocker is None:
            self.orbit = None
            return True
        nb = next(n for n in neighbours if n.id == blocker)
        bearing = math.atan2(float(pose[1]) - nb.pose[1], float(pose[0]) - nb.pose[0])
        if self.orbit is None or self.orbit[0] != blocker:
            self.orbit = (blocker, bearing, 0.0)
        else:
            turn = bearing - self.orbit[1]
            turn = math.atan2(math.sin(turn), math.cos(turn))
            self.orbit = (blocker, bearing, self.orbit[2] + turn)
        if abs(self.orbit[2]) >= ORBIT_SWEEP and not self.detour_given_up:
            self.detour_given_up = True
            self.counters["guard_detours_given_up"] += 1
        tx, ty = float(target[0]), float(target[1])
        on_its_side = (math.hypot(tx - float(pose[0]), ty - float(pose[1]))
                       < math.hypot(tx - nb.pose[0], ty - nb.pose[1]) - nb.body.reach)
        return not (self.detour_given_up or on_its_side)

    def _track_progress(self, now: float, pose: Sequence[float], target: Sequence[float]) -> None:
        """The nearest the robot has come to `target` (floor frame, m) and when (s) it last came
        DETOUR_PROGRESS m nearer; a new target starts afresh (and ends an orbit and a given-up
        detour, _detour_allowed)."""
        key = (float(target[0]), float(target[1]))
        dist = math.hypot(key[0] - float(pose[0]), key[1] - float(pose[1]))
        if key != self.progress_target:
            self.progress_target, self.nearest, self.detour_given_up = key, dist, False
            self.orbit = None
            self.progress_at = now
        if dist < self.nearest - DETOUR_PROGRESS:
            self.nearest, self.orbit = dist, None
            self.progress_at = now

    def _blocker(self, target: Sequence[float], neighbours: Sequence[Neighbour]) -> str | None:
        """The nearest neighbour whose clearance disc (the one detour_point goes round: this
        body's half width, its reach and inflation, the margin and DETOUR_CLEARANCE) holds the
        target point (floor frame, m), or None."""
        best = None
        tx, ty = float(target[0]), float(target[1])
        for nb in neighbours:
            d = math.hypot(nb.pose[0] - tx, nb.pose[1] - ty)
            if d < self.half_width + nb.body.reach + nb.inflation + self.limits.margin + DETOUR_CLEARANCE and (
                    best is None or d < best[0]):
                best = (d, nb.id)
        return None if best is None else best[1]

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

    def _along_own_axis(self, pose: Sequence[float], uncertainty: float, neighbours: Sequence[Neighbour],
                    table: _Table | None) -> GuardResult:
        """The command of a robot making way for the pinned neighbour yield_pinned (rule 3's
        exception) whose retreat (_retreat: away from it turned YIELD_SIDESTEP right) has no
        room: straight along its own axis, no turn, at up to YIELD_SPEED, first the way that
        takes it further from that neighbour along its axis (forwards if it is ahead of it),
        else the other way; standing (zero, reason "making way") when neither gives it
        ALONG_AXIS_ROOM m/s. Every command through filter_command. Floor frame, m, rad, m/s.

        Why along the axis: a pinned neighbour is one that cannot turn, and a robot beside it
        frees it by the floor ahead of or behind itself (a unicycle moves only along its heading;
        _away says the same of a parked one), while the retreat asks for a turn the margins
        forbid beside it. In the late four-way jam with poses 0.2 s late r4 was allowed 2.7 cm/s
        straight back, below a fifth of its turning retreat, counted that as no room and stood,
        while r1 beside it followed it back a few mm/s (its QP buying a sliver of turn with a
        little reverse): neither arrived in 120 s (tests/test_guard_crossing.py, docs/bodies.md
        rule 3). Only where the retreat has no room: the pure crossing's arrival times are the
        same as before at every pose delay 0-0.5 s."""
        nb = next(n for n in neighbours if n.id == self.yield_pinned)
        th = float(pose[2])
        along = (float(pose[0]) - nb.pose[0]) * math.cos(th) + (float(pose[1]) - nb.pose[1]) * math.sin(th)
        speed = min(YIELD_SPEED, self.limits.v_max)
        for sign in ((1.0, -1.0) if along >= 0.0 else (-1.0, 1.0)):
            res = filter_command(self.body, pose, uncertainty, (sign * speed, 0.0), neighbours, self.region,
                                 self.limits, keep_right=False, table=table)
            if res.status != "infeasible" and res.v * sign >= ALONG_AXIS_ROOM:
                return res
        return GuardResult(0.0, 0.0, "filtered", 0, math.inf, "making way")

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
        return self._along(math.atan2(away[1], away[0]) - side, float(pose[2]), YIELD_SPEED)

    def _along(self, direction: float, heading: float, speed: float) -> tuple[float, float]:
        """(v, ω) that drive a unicycle at `heading` along `direction` (floor frame, rad) at up
        to `speed` m/s, forwards or backwards, whichever needs the smaller turn; slower the
        further it must turn (cos of the heading error), ω capped at omega_max."""
        phi = math.atan2(math.sin(direction - heading), math.cos(direction - heading))
        sign = 1.0
        if abs(phi) > math.pi / 2:  # backwards is closer
            sign = -1.0
            phi = math.atan2(math.sin(phi + math.pi), math.cos(phi + math.pi))
        v = sign * speed * max(0.0, math.cos(phi))
        w = max(-self.limits.omega_max, min(self.limits.omega_max, phi / self.limits.period))
        return v, w
