"""Time and trust: how a receiver judges the stamps of what it is sent (pure, no I/O).

Every stamp is ns since the UTC epoch by the SENDER's wall clock; every `receive_ns` and
`now_ns` below is ns by the RECEIVER's wall clock. The two clocks may differ by an unknown
offset δ = receiver clock − sender clock (a camera computer that runs 2 s fast has δ = −2 s).

The rules (docs/time-and-trust.md):

1. `check_stamp`: a stamp outside the int64 ns range, or further in the future than
   `future_tolerance` s by the receiver's clock, is refused.
2. `OffsetEstimator`: per sender, δ̂ = the lower envelope of (receive − stamp) over a window.
   As receive − stamp = δ + delivery delay, δ̂ = δ + the window's fastest delivery ≥ δ. How well
   δ̂ is known (`spread`): how far the envelope lies below the median sub-window's minimum (a
   clock that steps, or a forged stamp, shows there until most of the window agrees; a few
   congested sub-windows do not); no sample or too large a spread: the offset is not bounded.
3. `origin_ns`: when a message was made, by the receiver's clock: stamp + δ̂, never later than
   its receive time. Age = now − origin: it grows with the receiver's clock from the moment the
   message arrived, whatever the stamp said, so a future stamp is never fresh for ever, and
   neither a fast nor a slow sender's clock keeps old data alive. Because δ̂ includes the
   fastest delivery, this age can be short of the true age by that delivery delay; the
   bridge's pose rule leaves `latency_floor` for it. A sender that also says when it SENT a
   message (RobotPose.sent) has its offset taken from that: its delivery floor is the bus
   alone (well under a millisecond on loopback), not the camera pipeline's 0.1 s.
4. `EStopLatch`: engage always wins; a release needs an engaged state and an origin (by the
   receiver's clock) after the engage's arrival.
5. `RateGate`: at most one message per period on average (a token bucket of `burst`).
   `EStopGate`: the e-stop key's pre-decode gate: what surely is no engage (a release, garbage)
   is rate-gated, anything that may be an engage is never cut. Every gate a subscription uses is
   a `SampleGate`: `admit_sample(key, payload, now)`, judged before decoding (common/bus.py).
6. `ByteBudget`: bytes per second a serial link carries (8N1: baud/10), as a token bucket.
"""
from __future__ import annotations

import re
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

NS_PER_S = 1_000_000_000
INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1

# Refusal kinds of check_stamp (the services count them as `refused_<kind>_<message>`).
OUT_OF_RANGE = "stamp_out_of_range"
FUTURE = "stamp_future"


def check_stamp(stamp: int, receive_ns: int, future_tolerance: float) -> str | None:
    """None if `stamp` (sender ns) is usable at `receive_ns` (receiver ns), else why not:
    OUT_OF_RANGE (outside int64 ns) or FUTURE (more than `future_tolerance` s ahead)."""
    # a plain int first, the usual case (every pose, target and record of a bridge comes here,
    # on cold caches): one type test instead of two isinstance calls
    if type(stamp) is not int and (not isinstance(stamp, int) or isinstance(stamp, bool)):
        return OUT_OF_RANGE
    if not INT64_MIN <= stamp <= INT64_MAX:
        return OUT_OF_RANGE
    if stamp - receive_ns > future_tolerance * NS_PER_S:
        return FUTURE
    return None


@dataclass(frozen=True)
class OffsetEstimate:
    """A sender's clock offset as the receiver sees it (ns; None: no sample yet).

    offset: δ̂ = lower envelope of receive − stamp (receiver clock − sender clock + fastest delivery).
    spread: how far the envelope lies below the median sub-window minimum (None: no sample).
    samples: how many samples the window holds."""

    offset: int | None
    spread: int | None
    samples: int

    def bounded(self, max_spread: float, min_samples: int) -> bool:
        """True when the estimate is good enough to judge ages: enough samples, spread ≤ max_spread s."""
        return (self.offset is not None and self.samples >= min_samples
                and self.spread is not None and self.spread <= max_spread * NS_PER_S)


class OffsetEstimator:
    """Lower envelope of receive − stamp over the last `window` s, in `buckets` sub-windows.

    O(1) per sample and O(buckets) memory: each sub-window keeps its minimum and count only,
    so a flood costs nothing but the additions."""

    def __init__(self, window: float = 10.0, buckets: int = 5) -> None:
        if not window > 0 or buckets < 2:
            raise ValueError(f"window {window!r} s must be > 0 and buckets {buckets!r} >= 2")
        self.bucket_ns = max(1, int(window * NS_PER_S / buckets))
        self.buckets = buckets
        self._b: deque[list[int]] = deque()  # [bucket index, min delta, count], oldest first
        # (sub-window index, estimate): the estimate changes only with a sample or when a
        # sub-window expires, and a bridge asks for it ~7 times per pose (cleared by add)
        self._memo: tuple[int, OffsetEstimate] | None = None

    def add(self, receive_ns: int, stamp: int) -> None:
        """One message of this sender received at receive_ns (receiver ns) with `stamp` (sender ns)."""
        delta = receive_ns - stamp
        idx = receive_ns // self.bucket_ns
        b = self._b
        memo, self._memo = self._memo, None
        if b and b[-1][0] == idx:
            last = b[-1]
            if delta < last[1]:
                last[1] = delta
            elif memo is not None and memo[0] == idx:
                # no minimum moved and the same sub-windows are alive: the estimate is the memo's
                # with one sample more (what estimate(idx) would compute; most samples of a stream
                # are no new minimum, and the receiver asks for the estimate right after)
                est = memo[1]
                self._memo = (idx, OffsetEstimate(est.offset, est.spread, est.samples + 1))
            last[2] += 1
        elif not b or idx > b[-1][0]:
            b.append([idx, delta, 1])
        else:  # the receiver's clock went back: start again rather than keep a wrong envelope
            b.clear()
            b.append([idx, delta, 1])
        self._expire(idx)

    def _expire(self, idx: int) -> None:
        while self._b and self._b[0][0] <= idx - self.buckets:
            self._b.popleft()

    def estimate(self, now_ns: int) -> OffsetEstimate:
        idx = now_ns // self.bucket_ns
        memo = self._memo
        if memo is not None and memo[0] == idx:
            return memo[1]   # no sample since, and the same sub-windows alive at idx
        self._expire(idx)
        if not self._b:
            est = OffsetEstimate(None, None, 0)
        else:
            mins = sorted([m for _, m, _ in self._b])
            # how far the envelope sits below the typical sub-window's: a sender whose clock stepped
            # (or a stream someone fed a forged stamp) shows here until most of the window agrees;
            # a few congested sub-windows (higher minima) do not
            spread = mins[(len(mins) - 1) // 2] - mins[0]
            est = OffsetEstimate(mins[0], spread, sum([c for _, _, c in self._b]))
        self._memo = (idx, est)
        return est


def origin_ns(stamp: int, receive_ns: int, offset: int | None) -> int:
    """When the message was made, by the receiver's clock (ns): stamp + δ̂, never after receipt.
    Without an offset estimate: the receive time (the message is at least that old)."""
    if offset is None:
        return receive_ns
    return min(receive_ns, stamp + offset)


def age_s(now_ns: int, origin: int) -> float:
    """Seconds since `origin` (receiver ns); never negative."""
    return max(0, now_ns - origin) / NS_PER_S


class EStopLatch:
    """The fleet e-stop by the receiver's clock.

    on_engage: always engages (engaged_at = its arrival). on_release(origin): releases only an
    engaged latch, and only when the release was made after the engage arrived; otherwise
    returns why not (`release_not_engaged`, `release_not_newer`)."""

    def __init__(self) -> None:
        self.engaged = False
        self.engaged_at: int | None = None  # receiver ns of the engage's arrival

    def on_engage(self, receive_ns: int) -> None:
        if not self.engaged:
            self.engaged_at = receive_ns
        self.engaged = True

    def on_release(self, origin: int) -> str | None:
        if not self.engaged:
            return "release_not_engaged"
        if self.engaged_at is not None and origin <= self.engaged_at:
            return "release_not_newer"
        self.engaged = False
        return None


class SampleGate(Protocol):
    """The one admission hook of a subscription (common.bus.TypedSubscriber's `gate`): called for
    every sample before it is decoded, with its key, its raw payload bytes and the receiver's
    monotonic time (s); False drops it (counted `dropped_rate`). A flood then costs the receiver
    a check, not a decode, and Zenoh's thread, which also delivers the e-stop, never backs up."""

    def admit_sample(self, key: str, payload: bytes, now: float) -> bool: ...


class RateGate:
    """Admit at most one event per `period` s on average, `burst` in a row (token bucket; times
    in s of any monotonic clock). As a SampleGate: every sample of the subscription, whatever
    its key and payload."""

    def __init__(self, period: float, burst: float = 2.0) -> None:
        if not period > 0 or burst < 1:
            raise ValueError(f"period {period!r} s must be > 0 and burst {burst!r} >= 1")
        self.period = float(period)
        self.burst = float(burst)
        self._tokens = float(burst)
        self._t: float | None = None

    def admit(self, now: float) -> bool:
        if self._t is not None:
            self._tokens = min(self.burst, self._tokens + max(0.0, now - self._t) / self.period)
        self._t = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    def admit_sample(self, key: str, payload: bytes, now: float) -> bool:
        return self.admit(now)


class KeyedRateGate:
    """One RateGate per known key (a wildcard subscription's robots), so that a flood on one key
    never starves the others. Every other key shares one more gate: what arrives on a key of no
    known robot is still let through at one robot's rate (its receiver refuses and counts it as
    an unknown robot), a flood of such keys costs no more than one robot's, and no key can take
    a known robot's place (a first-come table of keys let a rogue robot id shut a real one out)."""

    def __init__(self, period: float, burst: float = 2.0, keys: Iterable[str] = ()) -> None:
        self._gates = {key: RateGate(period, burst) for key in keys}
        self._other = RateGate(period, burst)  # also checks the arguments

    def admit(self, key: str, now: float) -> bool:
        return self._gates.get(key, self._other).admit(now)

    def admit_sample(self, key: str, payload: bytes, now: float) -> bool:
        return self.admit(key, now)


_RELEASE = re.compile(rb'"engaged"\s*:\s*false')


def surely_not_an_engage(payload: bytes) -> bool:
    """True only when `payload` cannot decode to an EStop with engaged = true, judged from its
    bytes without parsing: no backslash (so no key is spelled with escapes and no quote sits
    inside a string), and the bytes `engaged` appear at most once, as the key `"engaged": false`
    (a release) or not at all (engaged is a required field: garbage). Anything else, however
    odd, may be an engage (the model reads 1, "yes" or "on" as true) and must be decoded."""
    if b"\\" in payload:
        return False
    n = payload.count(b"engaged")
    return n == 0 or (n == 1 and _RELEASE.search(payload) is not None)


class EStopGate:
    """The e-stop key's gate before decoding. Any e-stop may be the engage, so nothing that may
    be one is ever cut; what surely is none (surely_not_an_engage: releases, garbage) is let
    through at one per `period` s on average with a burst of `burst`, so a flood of releases or
    garbage costs each receiver a byte scan per message, not a decode, and the engage never
    waits behind it. An honest release (the operator's, a few a minute) is far inside the rate;
    under such a flood one may be cut, and the robots stay stopped (the CLI says it saw no
    confirmation, and the operator sends it again)."""

    def __init__(self, period: float = 0.01, burst: float = 64.0) -> None:
        self._gate = RateGate(period, burst)

    def admit(self, payload: bytes, now: float) -> bool:
        return not surely_not_an_engage(payload) or self._gate.admit(now)

    def admit_sample(self, key: str, payload: bytes, now: float) -> bool:
        return self.admit(payload, now)


def link_bytes_per_s(baud: int) -> float:
    """Bytes per second an 8N1 serial link carries (10 bits per byte)."""
    return baud / 10.0


class ByteBudget:
    """Bytes a link may be given: `rate` B/s with `capacity` B of burst (times in s, monotonic)."""

    def __init__(self, rate: float, capacity: float) -> None:
        if not rate > 0 or not capacity > 0:
            raise ValueError(f"rate {rate!r} B/s and capacity {capacity!r} B must be > 0")
        self.rate = float(rate)
        self.capacity = float(capacity)
        self._tokens = float(capacity)
        self._t: float | None = None

    def _refill(self, now: float) -> None:
        if self._t is not None:
            self._tokens = min(self.capacity, self._tokens + max(0.0, now - self._t) * self.rate)
        self._t = now

    def allows(self, now: float, nbytes: int) -> bool:
        """Whether nbytes can be written now without exceeding the budget (nothing is spent)."""
        self._refill(now)
        return self._tokens >= nbytes

    def spend(self, now: float, nbytes: int) -> None:
        """Account for nbytes written (may go negative: a must-send stop borrows from the future)."""
        self._refill(now)
        self._tokens -= nbytes


class StampChannel:
    """One sender's stream as a receiver judges it: stamp checks, then its offset estimate.

    accept() refuses an unusable stamp (check_stamp) and feeds the estimator with the others;
    origin() is when a message of this stream was made, by the receiver's clock."""

    def __init__(self, future_tolerance: float = 1.0, window: float = 5.0, buckets: int = 10) -> None:
        self.future_tolerance = float(future_tolerance)
        self.estimator = OffsetEstimator(window, buckets)

    def accept(self, stamp: int, receive_ns: int, sent: int | None = None) -> str | None:
        """Refusal kind or None. sent: when the sender says it sent the message (its clock; None:
        the stamp is the send time), checked too and used for the offset: its delivery floor is
        the transport alone, not whatever happened between the stamp and the sending."""
        why = check_stamp(stamp, receive_ns, self.future_tolerance)
        if why is None and sent is not None:
            why = check_stamp(sent, receive_ns, self.future_tolerance)
        if why is None:
            self.estimator.add(receive_ns, stamp if sent is None else sent)
        return why

    def estimate(self, now_ns: int) -> OffsetEstimate:
        return self.estimator.estimate(now_ns)

    def origin(self, stamp: int, receive_ns: int, now_ns: int) -> int:
        return origin_ns(stamp, receive_ns, self.estimate(now_ns).offset)
