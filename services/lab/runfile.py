"""Reading a recorded run back: the messages of an MCAP file as typed models, in log-time order.

Used by `covfleet up` for its summary and figure; replay and analysis build on the same reader.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from common.messages import CoverageSnapshot, DecodeError, Message, RobotPose, WheelCommand, decode


@dataclass
class RecordedMessage:
    topic: str
    log_time: int        # ns, recorder receive time
    publish_time: int    # ns, the message's stamp
    encoding: str
    data: bytes


def iter_recorded(path: str | Path) -> Iterator[RecordedMessage]:
    """Every message of a finished MCAP file in log-time order, with its Zenoh encoding."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            encoding = channel.metadata.get("zenoh_encoding") or channel.metadata.get("encoding") or (
                f"application/json;{schema.name}" if schema is not None and schema.name else "application/json")
            yield RecordedMessage(channel.topic, message.log_time, message.publish_time, encoding, bytes(message.data))


def decoded(path: str | Path) -> Iterator[tuple[RecordedMessage, Message]]:
    """(record, model) for every message whose payload decodes; others are skipped."""
    for rec in iter_recorded(path):
        try:
            yield rec, decode(rec.encoding, rec.data)
        except DecodeError:
            continue


@dataclass
class RunRecord:
    """The parts of a run the lab's summary and figure need."""

    snapshots: list[CoverageSnapshot] = field(default_factory=list)
    poses: dict[str, list[RobotPose]] = field(default_factory=dict)
    commands: dict[str, list[WheelCommand]] = field(default_factory=dict)
    topics: set[str] = field(default_factory=set)
    messages: int = 0


def load_run(path: str | Path) -> RunRecord:
    run = RunRecord()
    for rec, msg in decoded(path):
        run.messages += 1
        run.topics.add(rec.topic)
        if isinstance(msg, CoverageSnapshot):
            run.snapshots.append(msg)
        elif isinstance(msg, RobotPose):
            run.poses.setdefault(msg.robot, []).append(msg)
        elif isinstance(msg, WheelCommand):
            run.commands.setdefault(msg.robot, []).append(msg)
    return run
