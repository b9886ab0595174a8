"""`covfleet analyze RUN.mcap --out DIR` -> DIR/report.html: one self-contained page (figures
embedded as data: URIs, inline CSS, no script, nothing fetched) with the run's summary, the
chapter-style figure, H_a/H_r over time, a per-robot table (distance, stops and why, contacts),
the planner loop's timing, the latencies and every warning the analysis raised.

Built from the analysis report dict (services.recorder.analyze.analyze_run) and the figures
write_figures drew; the RunRecord adds what the report dict does not hold (stall flags)."""
from __future__ import annotations

import base64
import datetime as dt
import html
from pathlib import Path
from typing import Any

from common.wire.messages import RobotState

# stops that mean something went wrong (no_pose/no_target before the planner's first round and
# stale_target after it stopped are how every run starts and ends)
FAULT_REASONS = ("stale_pose", "link_lost", "estop", "region")

CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 24px auto; max-width: 1150px; color: #222; }
h1 { font-size: 22px; margin-bottom: 4px; } h2 { font-size: 17px; margin-top: 28px; border-bottom: 1px solid #ccc; }
.sub { color: #666; font-size: 13px; }
.cards { display: flex; flex-wrap: wrap; gap: 12px; margin: 16px 0; }
.card { border: 1px solid #ddd; border-radius: 6px; padding: 10px 14px; min-width: 140px; background: #fafafa; }
.card .v { font-size: 22px; font-weight: bold; } .card .k { font-size: 12px; color: #666; }
table { border-collapse: collapse; font-size: 13px; margin: 8px 0; }
th, td { border: 1px solid #ddd; padding: 4px 8px; text-align: right; } th { background: #f0f0f0; }
td.l, th.l { text-align: left; }
.warn { background: #fff4e5; border-left: 4px solid #f0a020; padding: 6px 10px; margin: 4px 0; font-size: 13px; }
.ok { background: #eef8ee; border-left: 4px solid #3a3; padding: 6px 10px; font-size: 13px; }
figure { margin: 12px 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 12px; color: #555; }
"""

FIGURES = (("figure.png", "The chapter's four panels: start, trajectories, end, H_a and H_r (recomputed from the "
                          "recorded poses)"),
           ("coverage.png", "H_a and H_r over time: recomputed from poses and as the planner reported them"),
           ("trajectories.png", "Every recorded pose"),
           ("final.png", "Final configuration: cells, sensing and guaranteed disks"))


def _fmt(v: Any, digits: int = 2, unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def _e(text: Any) -> str:
    return html.escape(str(text))


def contacts(run) -> dict[str, int]:
    """Per robot: stall episodes (a wheel stalled against something) in its recorded RobotStates."""
    out: dict[str, int] = {}
    stalled: dict[str, bool] = {}
    for _, msg in run.other:
        if isinstance(msg, RobotState):
            now = msg.left_stalled or msg.right_stalled
            out.setdefault(msg.robot, 0)
            if now and not stalled.get(msg.robot, False):
                out[msg.robot] += 1
            stalled[msg.robot] = now
    return out


def warnings(report: dict, touch: dict[str, int]) -> list[str]:
    """What a reader must not miss, one sentence each."""
    out = []
    if report.get("salvage_warning"):
        out.append(report["salvage_warning"])
    if report.get("undecodable"):
        out.append(f"{report['undecodable']} recorded messages could not be decoded and were left out")
    ag = report.get("agreement")
    if ag and not ag["agree"]:
        out.append(f"recomputed coverage disagrees with the planner's at {ag['disagreements']} of {ag['compared']} "
                   f"instants (tolerance {ag['tolerance']} points)")
    lp = report.get("loop")
    if lp and (lp["overruns"] or lp["late_periods"]):
        out.append(f"planner loop: {lp['overruns']} step(s) longer than the period, {lp['late_periods']} late "
                   f"period(s) ({lp['missed_periods']} missed)")
    for rid, r in report["robots"].items():
        if r["pose_gaps"]["count"]:
            out.append(f"{rid}: {r['pose_gaps']['count']} gaps in its poses longer than {r['pose_gaps']['threshold_s']} s "
                       f"(longest {r['pose_gaps']['longest_s']} s)")
        faults = {k: v for k, v in r["stopped_by_reason_s"].items() if k in FAULT_REASONS and v > 0}
        if faults:
            out.append(f"{rid}: stopped by " + ", ".join(f"{k} for {v:.1f} s" for k, v in faults.items()))
        if touch.get(rid):
            out.append(f"{rid}: {touch[rid]} contact(s): a wheel stalled")
    if report["coverage"]["Ha_final"] is None:
        out.append("no instant had a fresh pose of every robot: no final H_a")
    return out


def _img(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def render(report: dict, figures: dict[str, Path], touch: dict[str, int]) -> str:
    """The page as a string (pure apart from reading the figure files)."""
    c = report["coverage"]
    ctx = report["context"]
    name = Path(report["file"]).name
    robots = report["robots"]
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>covfleet run report: {_e(name)}</title>"
             f"<style>{CSS}</style></head><body>"]
    parts.append(f"<h1>covfleet run report: {_e(name)}</h1>")
    parts.append(f"<div class='sub'>{_e(report['file'])} &middot; {report['messages']} messages &middot; "
                 f"{_fmt(report['duration_s'], 1, ' s')} &middot; scheme {_e(ctx.get('scheme'))} &middot; "
                 f"{len(robots)} robots &middot; lab from {_e(ctx.get('source', ''))}"
                 f"{'' if report['complete'] else ' &middot; <b>UNFINISHED FILE (salvaged)</b>'}</div>")
    cards = [("H_a final (recomputed)", _fmt(c["Ha_final"], 2, " %"), "ha-final"),
             ("H_a initial", _fmt(c["Ha_initial"], 2, " %"), "ha-initial"),
             ("H_r final", _fmt(c["Hr_final"], 2, " %"), "hr-final"),
             ("planner's final H_a", _fmt(c["planner_Ha_final"], 2, " %"), "ha-planner"),
             ("duration", _fmt(report["duration_s"], 1, " s"), "duration")]
    ag = report.get("agreement")
    if ag:
        cards.append(("recomputed vs planner", "agree" if ag["agree"] else f"{ag['disagreements']} disagreements",
                      "agreement"))
    parts.append("<div class='cards'>" + "".join(
        f"<div class='card'><div class='v' id='{i}'>{_e(v)}</div><div class='k'>{_e(k)}</div></div>"
        for k, v, i in cards) + "</div>")

    warns = warnings(report, touch)
    parts.append("<h2>Warnings</h2>")
    parts.append("".join(f"<div class='warn'>{_e(w)}</div>" for w in warns) if warns
                 else "<div class='ok'>none: no gaps, faults, contacts, overruns or disagreements</div>")

    parts.append("<h2>Figures</h2>")
    for fname, caption in FIGURES:
        p = figures.get(fname)
        if p is not None and p.is_file():
            parts.append(f"<figure><img alt='{_e(fname)}' src='{_img(p)}'><figcaption>{_e(caption)}</figcaption></figure>")

    parts.append("<h2>Robots</h2><table><tr><th class='l'>robot</th><th>distance m</th><th>true distance m</th>"
                 "<th>stopped s</th><th class='l'>stopped because</th><th>contacts</th><th>pose Hz</th><th>cmd Hz</th>"
                 "<th>pose gaps</th><th>tracker error mm (median / p99)</th><th>pose&rarr;cmd ms (median / p99)</th></tr>")
    for rid, r in robots.items():
        why = ", ".join(f"{k} {v:.1f} s" for k, v in r["stopped_by_reason_s"].items()) or "-"
        te = r.get("tracking_error_mm") or {}
        lat = r["latency_pose_to_cmd_ms"]
        parts.append(
            f"<tr><td class='l'>{_e(rid)}</td><td>{_fmt(r['distance_m'], 3)}</td><td>{_fmt(r.get('true_distance_m'), 3)}</td>"
            f"<td>{_fmt(r['time_stopped_s'], 1)}</td><td class='l'>{_e(why)}</td>"
            f"<td>{_fmt(touch.get(rid)) if touch else '-'}</td><td>{_fmt(r['pose_rate_hz'], 1)}</td>"
            f"<td>{_fmt(r['command_rate_hz'], 1)}</td><td>{r['pose_gaps']['count']}</td>"
            f"<td>{_fmt(te.get('median'))} / {_fmt(te.get('p99'))}</td>"
            f"<td>{_fmt(lat['median'], 1)} / {_fmt(lat['p99'], 1)}</td></tr>")
    parts.append("</table>")

    parts.append("<h2>Loop timing and latency</h2><table><tr><th class='l'>what</th><th>count</th><th>median</th>"
                 "<th>p90</th><th>p99</th><th>max</th></tr>")
    lp = report.get("loop")
    rows = []
    if lp:
        rows += [("planner step interval (ms)", lp["interval_ms"]), ("planner step duration (ms)", lp["step_duration_ms"])]
    rows += [("pose capture &rarr; wheel command (ms)", report["latency_pose_to_cmd_ms"]),
             ("pose capture &rarr; recorder (ms)", report["latency_capture_to_record_ms"])]
    for label, s in rows:
        parts.append(f"<tr><td class='l'>{label}</td><td>{s['count']}</td><td>{_fmt(s['median'])}</td>"
                     f"<td>{_fmt(s['p90'])}</td><td>{_fmt(s['p99'])}</td><td>{_fmt(s['max'])}</td></tr>")
    parts.append("</table>")
    if lp:
        parts.append(f"<div class='sub'>period {lp['period_s']} s; {lp['snapshots']} steps; {lp['overruns']} overruns; "
                     f"{lp['late_periods']} late periods; {lp['missed_periods']} missed</div>")
    made = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts.append(f"<p class='sub'>Made by <code>covfleet analyze {_e(name)} --out DIR</code> on {made}; the numbers "
                 "are recomputed from the recorded poses with the coverage core.</p></body></html>")
    return "\n".join(parts)


def write_report(out: Path, report: dict, run, figures: list[Path]) -> Path:
    """out/report.html; returns its path."""
    page = render(report, {p.name: p for p in figures}, contacts(run))
    path = Path(out) / "report.html"
    path.write_text(page, encoding="utf-8")
    return path
