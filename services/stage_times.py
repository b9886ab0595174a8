"""Recent durations of a service's stages, reported as percentiles on its status queryable.

Used where a benchmark needs to split a path into parts measured inside the same run
(tracker: render, detect, process; bridge: pose received -> command written)."""
from __future__ import annotations

import time
from collections import deque

import numpy as np


class StageTimes:
    """Recent durations (s) per stage; counters() gives their 50th and 99th percentiles in µs."""

    def __init__(self, keep: int = 2000) -> None:
        self.samples: dict[str, deque] = {}
        self.keep = keep

    def add(self, stage: str, seconds: float) -> None:
        # not setdefault(stage, deque(...)): that builds a deque on every call (1.1 against 0.17 us
        # warm), a dozen times per tracker frame, the first right after detection
        d = self.samples.get(stage)
        if d is None:
            d = self.samples[stage] = deque(maxlen=self.keep)
        d.append(seconds)

    def latest(self, stage: str) -> float:
        """The most recent duration of a stage (s), 0 when none yet."""
        d = self.samples.get(stage)
        return d[-1] if d else 0.0

    def timed(self, stage: str, fn):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.add(stage, time.perf_counter() - t0)
        return wrapper

    def counters(self) -> dict[str, int]:
        out = {}
        for stage, d in self.samples.items():
            if d:
                v = np.asarray(d)
                out[f"{stage}_us_p50"] = int(np.percentile(v, 50) * 1e6)
                out[f"{stage}_us_p99"] = int(np.percentile(v, 99) * 1e6)
        return out
