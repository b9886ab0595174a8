"""One trial out of a recording: its markers (TrialEvent), its summary (TrialSummary), and the
run cut to the trial's span, for `covfleet analyze --trial NAME`.

The span is [start marker's stamp, stop marker's stamp] (wall-clock ns, the planner's clock),
or to the end of the file when the trial never closed. Every message is kept by its own stamp
(poses by capture time), as the analysis reads them."""
from __future__ import annotations

from dataclasses import replace

from common.errors import CovfleetError
from common.wire.messages import TrialEvent, TrialSummary


class TrialNotFound(CovfleetError, ValueError):
    """The recording has no trial of that name; the message lists the ones it has."""


def trials_in(run) -> dict[str, dict]:
    """Per trial name: its events (in order) and summary, as recorded."""
    out: dict[str, dict] = {}
    for _rec, msg in run.other:
        if isinstance(msg, TrialEvent):
            out.setdefault(msg.trial, {"events": [], "summary": None})["events"].append(msg)
        elif isinstance(msg, TrialSummary):
            out.setdefault(msg.trial, {"events": [], "summary": None})["summary"] = msg
    return out


def select_trial(run, name: str):
    """(the run cut to trial `name`'s span, a JSON-able description of the trial). The span comes
    from the trial's markers, else from its `covfleet.trial` metadata record."""
    from services.recorder.trial_meta import trials_from_metadata

    found = trials_in(run)
    meta = [t for t in trials_from_metadata(getattr(run, "metadata_records", [])) if t.get("trial") == name]
    info = found.get(name) or {"events": [], "summary": None}
    starts = [e for e in info["events"] if e.event == "start"]
    if starts:
        start = starts[-1]
    elif meta and meta[-1].get("start_ns") is not None:  # markers lost (a cut or salvaged file): the record's span
        m = meta[-1]
        start = TrialEvent(stamp=m["start_ns"], trial=name, event="start", who=m.get("who", "")[:256],
                           lab_file=m.get("scenario", "")[-256:], robots=[r for r in m.get("robots", []) if r])
        if m.get("stop_ns") is not None:
            info["events"] = [start, TrialEvent(stamp=m["stop_ns"], trial=name, event="stop", reason=m.get("reason", ""))]
    else:
        have = {n for n, i in found.items() if any(e.event == "start" for e in i["events"])}
        have |= {t.get("trial") for t in trials_from_metadata(getattr(run, "metadata_records", []))}
        raise TrialNotFound(f"--trial {name!r}: no such trial in the recording "
                            f"(trials: {', '.join(sorted(have)) or 'none'})")
    stops = [e for e in info["events"] if e.event == "stop" and e.stamp >= start.stamp]
    t0 = start.stamp
    t1 = stops[0].stamp if stops else None

    def inside(stamp: int) -> bool:
        return stamp >= t0 and (t1 is None or stamp <= t1)

    def keep(msgs, times):
        pairs = [(m, t) for m, t in zip(msgs, times) if inside(m.stamp)]
        return [m for m, _ in pairs], [t for _, t in pairs]

    poses, pose_times, commands, command_times = {}, {}, {}, {}
    for rid, ps in run.poses.items():
        poses[rid], pose_times[rid] = keep(ps, run.pose_log_times.get(rid, [0] * len(ps)))
    for rid, cs in run.commands.items():
        commands[rid], command_times[rid] = keep(cs, run.command_log_times.get(rid, [0] * len(cs)))
    snaps, snap_times = keep(run.snapshots, run.snapshot_log_times or [0] * len(run.snapshots))
    other = [(rec, m) for rec, m in run.other if inside(getattr(m, "stamp", t0))]
    cut = replace(run, snapshots=snaps, snapshot_log_times=snap_times,
                  poses={k: v for k, v in poses.items() if v}, pose_log_times={k: v for k, v in pose_times.items() if poses[k]},
                  commands={k: v for k, v in commands.items() if v},
                  command_log_times={k: v for k, v in command_times.items() if commands[k]}, other=other)
    summary = info["summary"]
    description = {
        "name": name, "started_ns": t0, "stopped_ns": t1, "closed": t1 is not None,
        "who": start.who, "lab_file": start.lab_file, "robots": list(start.robots),
        "start_poses": {p.robot: [p.x, p.y, p.theta] for p in start.poses},
        "events": [{"event": e.event, "stamp": e.stamp, "reason": e.reason} for e in info["events"]],
        "summary": summary.model_dump(mode="json") if summary is not None else None,
        "metadata": meta[-1] if meta else None,  # its covfleet.trial record
    }
    return cut, description


def trial_text(trial: dict) -> str:
    """Two lines about a selected trial for the text report."""
    s = trial.get("summary") or {}
    span = "still open at the end of the file" if not trial["closed"] else f"{s.get('duration', 0):.1f} s"
    stops = "; ".join(f"{r['robot']}: " + (", ".join(f"{k} x{v}" for k, v in r["stops"].items()) or "none")
                      + (f", {r['contacts']} contacts" if r.get("contacts") else "")
                      for r in s.get("robots", []))
    return (f"trial {trial['name']} by {trial['who'] or '?'} ({', '.join(trial['robots'])}): {span}, "
            f"H_a {s.get('Ha_start')} -> {s.get('Ha_end')} % (planner)" + (f"\n  stops: {stops}" if stops else ""))
