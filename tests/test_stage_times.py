"""StageTimes: the recent durations per stage that the tracker and the bridges report."""
from __future__ import annotations

from services.stage_times import StageTimes


def test_stage_times_keep_the_newest_per_stage_and_report_their_percentiles_in_us():
    times = StageTimes(keep=100)
    assert times.latest("detect") == 0.0 and times.counters() == {}
    for k in range(250):
        times.add("detect", k * 1e-6)
        if k % 2:
            times.add("render", 5e-3)
    assert len(times.samples["detect"]) == 100 and times.latest("detect") == 249e-6
    assert len(times.samples["render"]) == 100 and times.latest("render") == 5e-3
    c = times.counters()
    assert c["detect_us_p50"] == 199 and c["detect_us_p99"] == 248  # the newest 100: 150..249 us
    assert c["render_us_p50"] == 5000 and set(c) == {"detect_us_p50", "detect_us_p99", "render_us_p50",
                                                     "render_us_p99"}
    timed = times.timed("sum", lambda a, b: a + b)
    assert timed(2, 3) == 5 and len(times.samples["sum"]) == 1
