"""common.guard.commanded_reach as it was before it was made fast (branch turnreach2 at e36e7e9):
the records' bound piece by piece, one _follow call per envelope and piece. A reference for
tests/test_guard_crossing.py only, which checks that common.guard gives exactly the same
bound; no service imports it."""
from __future__ import annotations

from typing import Sequence

from common.guard import CommandedReach


def _follow_reference(u: float, c: float, rise: float, fall: float, span: float) -> tuple[float, float]:
    """(rate at the end, its integral) of an envelope at `u` that moves toward `c` for `span` s,
    rising at `rise` or falling at `fall` (per s) and then holding `c`."""
    if u < c:
        t = (c - u) / rise
        if span <= t:
            return u + rise * span, (u + 0.5 * rise * span) * span
        return c, 0.5 * (u + c) * t + c * (span - t)
    if u > c:
        t = (u - c) / fall
        if span <= t:
            return u - fall * span, (u - 0.5 * fall * span) * span
        return c, 0.5 * (u + c) * t + c * (span - t)
    return u, u * span


def commanded_reach_reference(now: float, capture: float, trail: Sequence[tuple[float, float, float]], *, v_max: float,
                    omega_max: float, accel: float, rot_accel: float, decel: float, rot_decel: float,
                    pose_timeout: float, floor: float, latency: float) -> CommandedReach:
    """common.guard.commanded_reach as on branch turnreach2 at e36e7e9, verbatim but for its docstring."""
    span = now - capture
    n = len(trail)
    if n == 0 or span <= 0.0:
        span = max(0.0, span)
        return CommandedReach(v_max * span, v_max * span, v_max * span, omega_max * span, omega_max * span)
    first = trail[0][0] + latency          # from here the robot acts on the trail's commands
    after = trail[-1][0] - floor           # from here a command made after the newest may act
    stale = capture + pose_timeout + latency   # from here an unknown command is a stop
    start = min(capture, max(first, capture - max(v_max / decel, omega_max / rot_decel)))
    lo = n - 1                            # the first record whose window reaches past start
    while lo > 0 and trail[lo][0] + latency > start:
        lo -= 1
    cuts = {start, capture, now, first, after, stale}
    for i in range(lo, n):
        made = trail[i][0]
        cuts.add(made - floor)
        if i > lo:
            cuts.add(made + latency)      # record i-1's window ends
    ts = sorted(t for t in cuts if start <= t <= now)
    # envelopes of |v|, v⁺, v⁻, ω⁺, ω⁻ and their integrals since the capture
    u_a, u_f, u_b, u_l, u_r = v_max, v_max, v_max, omega_max, omega_max
    dist = fwd = back = ccw = cw = 0.0
    for a, b in zip(ts, ts[1:]):
        m = 0.5 * (a + b)
        if m < first or (after <= m < stale):
            cf = cb = v_max
            cl = cr = omega_max
        else:
            while lo < n - 1 and trail[lo + 1][0] + latency <= m:   # record lo's window ended
                lo += 1
            cf = cb = cl = cr = 0.0
            i = lo
            while i < n and trail[i][0] - floor <= m:
                _, v, w = trail[i]
                if v > cf:
                    cf = v
                elif -v > cb:
                    cb = -v
                if w > cl:
                    cl = w
                elif -w > cr:
                    cr = -w
                i += 1
        h = b - a
        u_a, da = _follow_reference(u_a, max(cf, cb), accel, decel, h)
        u_f, df = _follow_reference(u_f, cf, accel, decel, h)
        u_b, db = _follow_reference(u_b, cb, accel, decel, h)
        u_l, dl = _follow_reference(u_l, cl, rot_accel, rot_decel, h)
        u_r, dr = _follow_reference(u_r, cr, rot_accel, rot_decel, h)
        if a >= capture:
            dist += da
            fwd += df
            back += db
            ccw += dl
            cw += dr
    return CommandedReach(dist, fwd, back, ccw, cw)
