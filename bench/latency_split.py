"""Pose put -> command bytes written, split by what a frame's burst holds, from recordings of
bench/latency.py (its run.mcap files stay in /tmp/covfleet-latency-*). Prints a table.

    .venv/bin/python bench/latency_split.py /tmp/covfleet-latency-*/run.mcap

Per pose-driven command ("drive" or "arrived", the commands bench/latency.py counts): cmd.stamp
(taken right after the bytes were written) less its pose's `sent`, grouped by the command's
robot, its reason, the pose's place among its frame's poses by `sent` (a tracker that puts the
frame's poses together gives them one `sent`: all "first"), and whether the tracker's camera tap
published a JPEG of that frame (a CameraFrame with the pose's stamp: the encoder then ran on the
same cores as the frame's control path). Medians and p90 in ms, one column per recording.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def split(path: str) -> dict[str, list[float]]:
    from common.runs import RunFile
    from common.wire.messages import CameraFrame, DecodeError, RobotPose, WheelCommand, decode

    poses: dict[tuple[str, int], RobotPose] = {}
    sents: dict[int, set[int]] = defaultdict(set)
    commands: list[WheelCommand] = []
    jpeg_frames: set[int] = set()
    for rec in RunFile.open(path).messages():
        if rec.topic.startswith("/"):  # the view channels derived from the messages
            continue
        try:
            msg = decode(rec.encoding, rec.data)
        except DecodeError:
            continue
        if isinstance(msg, RobotPose):
            poses[(msg.robot, msg.stamp)] = msg
            if msg.sent is not None:
                sents[msg.stamp].add(msg.sent)
        elif isinstance(msg, WheelCommand):
            commands.append(msg)
        elif isinstance(msg, CameraFrame):
            jpeg_frames.add(msg.stamp)
    groups: dict[str, list[float]] = defaultdict(list)
    places = ("first", "second", "third")
    for c in commands:
        if c.pose_stamp is None or c.reason not in ("drive", "arrived"):
            continue
        p = poses.get((c.robot, c.pose_stamp))
        if p is None or p.sent is None:
            continue
        ms = (c.stamp - p.sent) / 1e6
        place = sorted(sents[p.stamp]).index(p.sent)
        for group in ("all", f"robot {c.robot}", f"reason {c.reason}",
                      f"pose put {places[place] if place < 3 else place + 1} in its frame",
                      "frame with a JPEG" if p.stamp in jpeg_frames else "frame without a JPEG"):
            groups[group].append(ms)
    return groups


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="+", help="run.mcap files of bench/latency.py runs")
    args = ap.parse_args()
    runs = [split(p) for p in args.recordings]
    names = sorted({g for r in runs for g in r}, key=lambda g: (g != "all", g))
    print("| group | " + " | ".join(f"run {k + 1}: n, median, p90 ms" for k in range(len(runs))) + " |")
    print("|---|" + "---|" * len(runs))
    for g in names:
        cells = []
        for r in runs:
            v = sorted(r.get(g, []))
            cells.append(f"{len(v)}, {statistics.median(v):.2f}, {v[int(0.9 * (len(v) - 1))]:.2f}" if v else "")
        print(f"| {g} | " + " | ".join(cells) + " |")
    for k, p in enumerate(args.recordings):
        print(f"run {k + 1}: {p}")


if __name__ == "__main__":
    main()
