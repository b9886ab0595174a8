"""Small statistics of a run's streams: percentiles, rates, gaps, path lengths, stopped time.
Times in seconds unless a name says ns; positions in metres (floor frame)."""
from __future__ import annotations

import math
import statistics
from typing import Sequence

STOP_SPEED = 1e-9         # |v|, |ω| below this: the command is a stop


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0-100) by linear interpolation; NaN for no values."""
    if not values:
        return math.nan
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def summary_stats(values: Sequence[float], scale: float = 1.0, digits: int = 3) -> dict:
    """count, mean, median, p90, p99, max of values*scale (None entries when empty)."""
    if not values:
        return {"count": 0, "mean": None, "median": None, "p90": None, "p99": None, "max": None}
    v = [x * scale for x in values]
    r = lambda x: round(float(x), digits)  # noqa: E731
    return {"count": len(v), "mean": r(statistics.fmean(v)), "median": r(percentile(v, 50)),
            "p90": r(percentile(v, 90)), "p99": r(percentile(v, 99)), "max": r(max(v))}


def rate_hz(stamps_ns: Sequence[int]) -> float:
    """Messages per second over the span of the stamps (0 for fewer than two)."""
    if len(stamps_ns) < 2 or stamps_ns[-1] <= stamps_ns[0]:
        return 0.0
    return (len(stamps_ns) - 1) / ((stamps_ns[-1] - stamps_ns[0]) / 1e9)


def gaps(stamps_ns: Sequence[int], threshold: float, t0_ns: int) -> list[tuple[float, float]]:
    """(start s from t0, length s) of every interval between consecutive stamps longer than threshold s."""
    out = []
    for a, b in zip(stamps_ns, stamps_ns[1:]):
        dt = (b - a) / 1e9
        if dt > threshold:
            out.append((round((a - t0_ns) / 1e9, 3), round(dt, 3)))
    return out


def path_length(points: Sequence[tuple[float, float]]) -> float:
    """Sum of the straight segments between consecutive points (m)."""
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(points, points[1:])))


def stopped_time(commands, cap: float) -> dict[str, float]:
    """Seconds spent under zero-velocity commands, by reason.

    Each command holds until the next one (at most `cap` s: the bridge's watchdog would have
    stopped the robot anyway, and a gap is not time the bridge chose to stop)."""
    out: dict[str, float] = {}
    for a, b in zip(commands, commands[1:]):
        if abs(a.v) <= STOP_SPEED and abs(a.omega) <= STOP_SPEED:
            out[a.reason] = out.get(a.reason, 0.0) + min((b.stamp - a.stamp) / 1e9, cap)
    return {k: round(v, 3) for k, v in sorted(out.items(), key=lambda kv: -kv[1])}
