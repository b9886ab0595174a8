"""The `covfleet.trial` metadata records of a recording: one per trial, so a recording says which
trials it holds without a pass over its messages (`covfleet analyze` and `covfleet replay` list
them; `analyze --trial NAME` cuts one out by its markers).

The recorder follows the planner's trial markers as it writes them (TrialEvent on
covfleet/<lab>/trial/event, TrialSummary on covfleet/<lab>/trial/summary) and adds a record when
a trial closes (its summary), or, for a trial still open when the recording ends, as the last
segment is finished. An MCAP metadata record is a map of strings:

    trial       the trial's name (its id: unique within a planner's session)
    scenario    what it ran: the planner's lab file (path as the planner was given it), else "lab <name>"
    lab, scheme the lab's name and coverage scheme
    who         who started it (user@host, or "planner (trial.autostart)")
    robots      the robots in it, comma-separated
    start_ns    its start marker's stamp (ns, the planner's clock)
    stop_ns     its stop marker's stamp, "" while open
    duration_s  stop - start (s), "" while open
    outcome     "closed" (stopped: `covfleet trial stop` or the planner stopping; `reason` says which),
                "open" (the recording ended first), "restarted" (a new trial of the same name
                began before this one closed: a restarted planner)
    reason      why it closed (the summary's reason)
    Ha_start, Ha_end, plan_rounds   from the summary ("" when unknown)
    json        all of the above plus the start poses and each robot's stops, as one JSON object
"""
from __future__ import annotations

import json
import logging

from common.wire.messages import DecodeError, TrialEvent, TrialSummary, decode

log = logging.getLogger("covfleet.recorder.trials")

TRIAL_METADATA = "covfleet.trial"
FIELDS = ("trial", "scenario", "lab", "scheme", "who", "robots", "start_ns", "stop_ns", "duration_s", "outcome",
          "reason", "Ha_start", "Ha_end", "plan_rounds")


def _text(value) -> str:
    return "" if value is None else str(value)


class TrialRecords:
    """Trials seen in the stream being recorded; feed() returns the records to write now."""

    def __init__(self, lab: str, *, scheme: str = "", lab_file: str = "") -> None:
        self.lab = lab
        self.scheme = scheme
        self.lab_file = lab_file
        self.event_topic = f"covfleet/{lab}/trial/event"
        self.summary_topic = f"covfleet/{lab}/trial/summary"
        self._open: dict[str, dict] = {}  # trial name -> what is known of it so far
        self.written = 0

    def feed(self, topic: str, encoding: str, payload: bytes) -> list[dict[str, str]]:
        if topic != self.event_topic and topic != self.summary_topic:
            return []
        try:
            msg = decode(encoding, payload)
        except DecodeError:
            return []  # the raw channel has it; a marker nobody can read marks no trial
        out = []
        if isinstance(msg, TrialEvent) and msg.event == "start":
            if msg.trial in self._open:
                out.append(self._record(self._open.pop(msg.trial), outcome="restarted"))
            self._open[msg.trial] = {
                "trial": msg.trial, "who": msg.who, "robots": list(msg.robots), "start_ns": msg.stamp,
                "scenario": msg.lab_file or self.lab_file or f"lab {msg.lab or self.lab}", "lab": msg.lab or self.lab,
                "start_poses": {p.robot: [p.x, p.y, p.theta] for p in msg.poses}}
        elif isinstance(msg, TrialEvent) and msg.event == "stop" and msg.trial in self._open:
            self._open[msg.trial].update(stop_ns=msg.stamp, reason=msg.reason)
        elif isinstance(msg, TrialSummary):
            info = self._open.pop(msg.trial, None) or {"trial": msg.trial, "start_ns": msg.started, "lab": self.lab,
                                                        "scenario": self.lab_file or f"lab {self.lab}"}
            info.update(stop_ns=msg.ended, reason=msg.reason, Ha_start=msg.Ha_start, Ha_end=msg.Ha_end,
                        plan_rounds=msg.plan_rounds,
                        stops={r.robot: dict(r.stops) for r in msg.robots},
                        contacts={r.robot: r.contacts for r in msg.robots})
            out.append(self._record(info, outcome="closed"))
        return out

    def unfinished(self) -> list[dict[str, str]]:
        """Records of the trials still open (the recording ends): outcome "open" (or "closed"
        when the stop marker came but its summary did not)."""
        out = [self._record(info, outcome="closed" if info.get("stop_ns") else "open") for info in self._open.values()]
        self._open.clear()
        return out

    def _record(self, info: dict, *, outcome: str) -> dict[str, str]:
        doc = {"scheme": self.scheme, **info, "outcome": outcome}
        start, stop = doc.get("start_ns"), doc.get("stop_ns")
        doc["duration_s"] = round((stop - start) / 1e9, 3) if start is not None and stop is not None else None
        record = {k: _text(doc.get(k)) for k in FIELDS}
        record["robots"] = ",".join(doc.get("robots", []))
        record["json"] = json.dumps(doc)
        self.written += 1
        log.info("trial %s: %s", record["trial"], outcome)
        return record


def trials_from_metadata(records) -> list[dict]:
    """The trials a file's `covfleet.trial` records describe, in the order written: each the
    record's JSON (the FIELDS, start_poses, stops) with start_ns/stop_ns as ints."""
    out = []
    for name, md in records:
        if name != TRIAL_METADATA:
            continue
        try:
            doc = json.loads(md["json"])
        except (KeyError, ValueError):
            doc = {k: md.get(k, "") for k in FIELDS}  # a record without its JSON: the strings
            for k in ("start_ns", "stop_ns"):
                doc[k] = int(doc[k]) if str(doc.get(k, "")).isdigit() else None
            doc["robots"] = [r for r in str(doc.get("robots", "")).split(",") if r]
        out.append(doc)
    return out


def trials_text(trials: list[dict]) -> list[str]:
    """One line per trial for a command's output."""
    lines = []
    for t in trials:
        span = f"{t['duration_s']:.1f} s" if isinstance(t.get("duration_s"), (int, float)) else "no stop"
        ha = (f", H_a {t.get('Ha_start')} -> {t.get('Ha_end')} %" if t.get("Ha_end") not in (None, "") else "")
        reason = f" ({t['reason']})" if t.get("reason") else ""
        lines.append(f"trial {t.get('trial')}: {t.get('outcome')}{reason}, {span}{ha}; "
                     f"{t.get('scenario', '')}, by {t.get('who') or '?'}")
    return lines
