"""Looking at the bus, like `ros2 topic list/echo/hz`: short-lived clients of the lab's bus.

    topics(lab, seconds)        every key seen in `seconds`: message type, rate, last stamp age
    echo(lab, KEY, ...)         messages on a key expression as they arrive
    hz(lab, KEY, ...)           the arrival rate per key and its spread

KEY is a full key expression (`covfleet/sim/robot/r1/pose`, Zenoh globs `*` and `**`
allowed) or the same relative to `covfleet/<lab>/` (`robot/*/pose`). Rates and ages use the
receive time of this process (monotonic s for intervals, wall clock for stamp ages).
"""
from __future__ import annotations

import json
import math
import re
import statistics
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from common.errors import CovfleetError
from common.wire.keys import ROOT, lab_all, lab_prefix
from common.wire.messages import DecodeError, decode, model_name_of, now_ns

_STAMP = re.compile(rb'^\{\s*"stamp"\s*:\s*(\d{1,20})')


class IntrospectError(CovfleetError, ValueError):
    """A KEY or option that cannot be used; the message names it."""


def resolve_key(lab_name: str, key: str) -> str:
    """The full key expression of KEY: as given when it starts with `covfleet/`, else under
    `covfleet/<lab>/`. IntrospectError naming KEY when Zenoh refuses it."""
    import zenoh

    key = key.strip()
    if not key:
        raise IntrospectError("KEY '': give a key expression such as robot/r1/pose or covfleet/sim/**")
    full = key if key == ROOT or key.startswith(ROOT + "/") or key.startswith("**") else f"{lab_prefix(lab_name)}/{key}"
    try:
        zenoh.KeyExpr(full)
    except Exception as exc:
        reason = re.sub(r" at \S+\.rs:\d+\.?", "", str(exc)).strip()
        raise IntrospectError(f"KEY {key!r}: not a valid key expression ({reason})") from None
    return full


def stamp_of(payload: bytes) -> int | None:
    """The top-level `stamp` (ns) of a covfleet JSON payload (our models put it first), or None."""
    m = _STAMP.match(payload)
    return int(m.group(1)) if m else None


@dataclass
class KeyStats:
    """What one key carried while we listened: receive times (monotonic s) of the last
    `window` messages, the type, the newest stamp."""

    key: str
    encoding: str = ""
    count: int = 0
    first: float = 0.0
    last: float = 0.0
    last_stamp: int | None = None
    times: deque = field(default_factory=lambda: deque(maxlen=1000))

    def add(self, t: float, encoding: str, payload: bytes) -> None:
        if self.count == 0:
            self.first = t
        self.count += 1
        self.last = t
        self.encoding = encoding
        self.times.append(t)
        stamp = stamp_of(payload)
        if stamp is not None:
            self.last_stamp = stamp

    @property
    def type_name(self) -> str:
        return model_name_of(self.encoding) or self.encoding or "?"

    def rate(self, seconds: float) -> float:
        """Messages per second: from the spread of arrivals when there are several, else count / seconds."""
        if self.count >= 2 and self.last > self.first:
            return (self.count - 1) / (self.last - self.first)
        return self.count / seconds if seconds > 0 else 0.0

    def intervals(self) -> list[float]:
        t = list(self.times)
        return [b - a for a, b in zip(t, t[1:])]


def _open(lab):
    from common.bus import open_bus
    return open_bus(lab, retry_for=2.0)


def topics(lab, *, seconds: float = 2.0) -> list[dict]:
    """Every key of the lab seen in `seconds` (plus the liveliness tokens alive now):
    key, type, count, rate (Hz), age of the newest stamp (s)."""
    from common.wire.keys import alive_all

    stats: dict[str, KeyStats] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        t = time.monotonic()
        with lock:
            stats.setdefault(str(sample.key_expr), KeyStats(str(sample.key_expr))).add(
                t, str(sample.encoding), sample.payload.to_bytes())

    with _open(lab) as bus:
        bus.subscribe_raw(lab_all(lab.name), on_sample)
        time.sleep(seconds)
        tokens = bus.alive_keys(alive_all(lab.name), timeout=1.0)
    now = now_ns()
    rows = []
    with lock:
        for key in sorted(stats):
            s = stats[key]
            rows.append({"key": key, "type": s.type_name, "count": s.count, "rate_hz": round(s.rate(seconds), 2),
                         "stamp_age_s": None if s.last_stamp is None else round((now - s.last_stamp) / 1e9, 3)})
    rows += [{"key": k, "type": "liveliness", "count": 0, "rate_hz": 0.0, "stamp_age_s": None}
             for k in tokens if k not in stats]
    return rows


def print_topics(rows: list[dict], seconds: float, out=None) -> None:
    out = out if out is not None else sys.stdout  # the stream of the call, not of the import
    if not rows:
        print(f"no message in {seconds:g} s and no liveliness token (is anything running on this lab?)", file=out)
        return
    width = max(len(r["key"]) for r in rows)
    print(f"{'KEY':<{width}}  {'TYPE':<18} {'RATE Hz':>8}  {'STAMP AGE':>9}", file=out)
    for r in rows:
        age = "-" if r["stamp_age_s"] is None else f"{r['stamp_age_s']:.3f} s"
        rate = "-" if r["type"] == "liveliness" else f"{r['rate_hz']:.2f}"
        print(f"{r['key']:<{width}}  {r['type']:<18} {rate:>8}  {age:>9}", file=out)


def describe(key: str, encoding: str, payload: bytes) -> dict:
    """One received sample as a JSON-able dict: key, type and the decoded message (or the
    reason it does not decode and its size)."""
    out: dict = {"key": key, "type": model_name_of(encoding) or encoding, "received_ns": now_ns()}
    try:
        out["message"] = decode(encoding, payload).model_dump(mode="json")
    except DecodeError as exc:
        out["error"] = str(exc)
        out["bytes"] = len(payload)
        try:
            out["payload"] = json.loads(payload)
        except ValueError:
            out["payload"] = payload[:200].decode("utf-8", "replace")
    return out


def echo(lab, key_expr: str, *, once: bool = False, as_json: bool = False, seconds: float | None = None,
         count: int | None = None, out=None) -> int:
    """Print messages on key_expr as they arrive. once: the first one as JSON, then return.
    Returns how many were printed (stops after `seconds` or `count`, or on Ctrl-C)."""
    import queue as _queue

    out = out if out is not None else sys.stdout  # the stream of the call, not of the import

    q: _queue.Queue = _queue.Queue(maxsize=10000)

    def on_sample(sample) -> None:
        try:
            q.put_nowait((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))
        except _queue.Full:
            pass  # a terminal cannot keep up with a flood: skip, never block Zenoh

    printed = 0
    limit = 1 if once else count
    deadline = None if seconds is None else time.monotonic() + seconds
    with _open(lab) as bus:
        bus.subscribe_raw(key_expr, on_sample)
        while limit is None or printed < limit:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            try:
                key, encoding, payload = q.get(timeout=0.2 if remaining is None else min(0.2, remaining))
            except _queue.Empty:
                continue
            item = describe(key, encoding, payload)
            if once or as_json:
                print(json.dumps(item), file=out, flush=True)
            else:
                print(_pretty(item), file=out, flush=True)
            printed += 1
    return printed


def _pretty(item: dict) -> str:
    head = f"--- {item['key']}  [{item['type']}]"
    msg = item.get("message")
    if msg is None:
        return f"{head}  NOT A COVFLEET MESSAGE ({item.get('error')}):\n{json.dumps(item.get('payload'), indent=2)}"
    stamp = msg.get("stamp") if isinstance(msg, dict) else None
    if isinstance(stamp, int):
        head += f"  stamp age {(now_ns() - stamp) / 1e9:.3f} s"
    return head + "\n" + json.dumps(msg, indent=2)


def hz_rows(stats: dict[str, KeyStats], seconds: float) -> list[dict]:
    rows = []
    for key in sorted(stats):
        s = stats[key]
        iv = s.intervals()
        rows.append({"key": key, "count": s.count, "rate_hz": round(s.rate(seconds), 3),
                     "min_s": round(min(iv), 4) if iv else None, "max_s": round(max(iv), 4) if iv else None,
                     "std_s": round(statistics.pstdev(iv), 4) if len(iv) >= 2 else None,
                     "window": len(iv)})
    return rows


def hz(lab, key_expr: str, *, seconds: float | None = None, every: float = 1.0, as_json: bool = False,
       out=None) -> list[dict]:
    """Print the rate of every key under key_expr each `every` s (as ros2 topic hz), until
    `seconds` pass (or Ctrl-C); returns the last rows."""
    out = out if out is not None else sys.stdout  # the stream of the call, not of the import
    stats: dict[str, KeyStats] = {}
    lock = threading.Lock()
    t0 = time.monotonic()

    def on_sample(sample) -> None:
        t = time.monotonic()
        with lock:
            stats.setdefault(str(sample.key_expr), KeyStats(str(sample.key_expr))).add(
                t, str(sample.encoding), sample.payload.to_bytes())

    rows: list[dict] = []
    with _open(lab) as bus:
        bus.subscribe_raw(key_expr, on_sample)
        end = math.inf if seconds is None else t0 + seconds
        try:
            while time.monotonic() < end:
                time.sleep(max(0.0, min(every, end - time.monotonic())))
                with lock:
                    rows = hz_rows(stats, time.monotonic() - t0)
                if not as_json:
                    if not rows:
                        print(f"{time.monotonic() - t0:5.1f} s  no message on {key_expr} yet", file=out, flush=True)
                    for r in rows:
                        spread = ("" if r["std_s"] is None else
                                  f"  min {r['min_s']:.3f} s  max {r['max_s']:.3f} s  std dev {r['std_s']:.4f} s")
                        print(f"{r['key']}: average rate {r['rate_hz']:.3f} Hz{spread}  window {r['window']}",
                              file=out, flush=True)
        except KeyboardInterrupt:
            pass
    if as_json:
        print(json.dumps(rows, indent=2), file=out)
    return rows
