"""What the services would have accepted of a run, and whether the file agrees with itself:
the poses a bridge would have refused (the shared pose intake, the recorder's receive time as
the receive time), and where the file's MCAP statistics and its messages disagree."""
from __future__ import annotations

from pathlib import Path

from common.runs import RunRecord
from services.recorder.context import RunContext


def accepted_poses(run: RunRecord, ctx: RunContext) -> tuple[RunRecord, dict[str, int]]:
    """The run with only the poses a bridge would have taken (common.trust.acceptance.PoseIntake, the
    recorder's receive time as the receive time), and the refused ones counted by kind."""
    from dataclasses import replace

    from common.trust.acceptance import PoseIntake

    intake = PoseIntake(ctx.robots, ctx.region(), future_tolerance=ctx.future_tolerance,
                        clock_window=ctx.clock_window, frame_period=ctx.frame_period)
    merged = sorted(((lt, k, p) for rid, ps in run.poses.items()
                     for k, (p, lt) in enumerate(zip(ps, run.pose_log_times.get(rid, [])))),
                    key=lambda e: (e[0], e[1]))
    poses: dict[str, list] = {}
    times: dict[str, list[int]] = {}
    for lt, _k, p in merged:
        if intake.refusal(p, lt, lt / 1e9) is None:
            poses.setdefault(p.robot, []).append(p)
            times.setdefault(p.robot, []).append(lt)
    dropped = {k: v for k, v in intake.refused.items() if v}
    return replace(run, poses=poses, pose_log_times=times), dropped


def statistics_warnings(path: str | Path, run: RunRecord) -> list[str]:
    """Where the file's own MCAP statistics (message count, per-channel counts, time span) and the
    messages it holds disagree. A salvaged file has no statistics: nothing to compare."""
    if run.salvage is not None and not run.salvage.complete:
        return []
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            counts: dict[int, int] = {}
            first = last = None
            for _schema, channel, message in reader.iter_messages():
                counts[channel.id] = counts.get(channel.id, 0) + 1
                first = message.log_time if first is None else min(first, message.log_time)
                last = message.log_time if last is None else max(last, message.log_time)
    except Exception as exc:  # the file read before; a summary the library cannot parse is itself a finding
        return [f"cannot compare the file's statistics with its messages: {exc}"]
    st = summary.statistics if summary is not None else None
    if st is None:
        return ["the file has no statistics record"]
    out = []
    total = sum(counts.values())
    if st.message_count != total:
        out.append(f"statistics say {st.message_count} messages, the file holds {total}")
    if run.messages + run.undecodable != total:
        out.append(f"{total} messages in the file, {run.messages + run.undecodable} read back")
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    for cid in sorted(set(st.channel_message_counts) | set(counts)):
        said, held = st.channel_message_counts.get(cid, 0), counts.get(cid, 0)
        if said != held:
            out.append(f"channel {topics.get(cid, cid)}: statistics say {said} messages, the file holds {held}")
    if total and (st.message_start_time != first or st.message_end_time != last):
        out.append(f"statistics span {st.message_start_time}..{st.message_end_time} ns, the messages {first}..{last} ns")
    return out
