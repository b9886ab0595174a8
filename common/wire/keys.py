"""The key-expression layout of the bus, under `covfleet/<lab>/`:

    robot/<id>/pose | target | cmd | state     RobotPose | Target | WheelCommand | RobotState
    planner/cells                              CoverageSnapshot
    sim/truth                                  TruePoses
    sim/contact                                Contact
    fleet/estop                                EStop
    tracker/frame                               CameraFrame (low-rate JPEG + detections)
    alive/<service>/<instance>                 liveliness tokens (no payload)
    robot/<id>/teleop                          TeleopCommand (covfleet teleop -> that bridge)
    trial/event | summary                      TrialEvent | TrialSummary (the planner)
    trial/control                              trial queryable of the planner: TrialRequest -> TrialReply
    svc/<service>/<instance>/status            status queryable -> ServiceStatus

Build keys with the functions below (they validate every id) and read a received key back
with parse_key. Pure: no Zenoh import.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from common.errors import CovfleetError
from common.wire.messages import (AliveChange, CameraFrame, Contact, CoverageSnapshot, EStop, Message, RobotPose,
                                  RobotState, ServiceStatus, Target, TeleopCommand, TrialEvent, TrialReply, TrialSummary,
                                  TruePoses, WheelCommand)

ROOT = "covfleet"
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

ROBOT_KINDS = ("pose", "target", "cmd", "state", "teleop")

# The model each kind of key carries; a payload of another model on that key is dropped.
MODEL_FOR_KIND: dict[str, type[Message]] = {
    "pose": RobotPose,
    "target": Target,
    "cmd": WheelCommand,
    "state": RobotState,
    "cells": CoverageSnapshot,
    "truth": TruePoses,
    "contact": Contact,
    "estop": EStop,
    "status": ServiceStatus,
    "alive": AliveChange,  # only as the recorder's liveliness channel
    "frame": CameraFrame,
    "teleop": TeleopCommand,
    "trial_event": TrialEvent,
    "trial_summary": TrialSummary,
    "trial_control": TrialReply,  # what the queryable answers
}


class KeyFormatError(CovfleetError, ValueError):
    """An id or key does not fit the layout; the message names the field and the value."""


def check_id(value: str, field: str = "id") -> str:
    """Return `value` if it is a valid id chunk (1-64 of A-Z a-z 0-9 _ -), else KeyFormatError."""
    if not isinstance(value, str) or not _ID.match(value):
        raise KeyFormatError(f"{field} {value!r} is not a valid id: use 1-64 characters of A-Z a-z 0-9 _ -")
    return value


def lab_prefix(lab: str) -> str:
    """`covfleet/<lab>`."""
    return f"{ROOT}/{check_id(lab, 'lab name')}"


def lab_all(lab: str) -> str:
    """Everything of one lab: `covfleet/<lab>/**`."""
    return f"{lab_prefix(lab)}/**"


def _check_robot_kind(kind: str) -> str:
    if kind not in ROBOT_KINDS:
        raise KeyFormatError(f"robot key kind {kind!r} is not one of {', '.join(ROBOT_KINDS)}")
    return kind


def robot_key(lab: str, robot: str, kind: str) -> str:
    """`covfleet/<lab>/robot/<id>/<kind>`; kind is pose, target, cmd or state."""
    _check_robot_kind(kind)
    return f"{lab_prefix(lab)}/robot/{check_id(robot, 'robot id')}/{kind}"


def pose_key(lab: str, robot: str) -> str:
    return robot_key(lab, robot, "pose")


def target_key(lab: str, robot: str) -> str:
    return robot_key(lab, robot, "target")


def cmd_key(lab: str, robot: str) -> str:
    return robot_key(lab, robot, "cmd")


def state_key(lab: str, robot: str) -> str:
    return robot_key(lab, robot, "state")


def all_robots_key(lab: str, kind: str) -> str:
    """Wildcard over every robot's key of one kind: `covfleet/<lab>/robot/*/<kind>`."""
    _check_robot_kind(kind)
    return f"{lab_prefix(lab)}/robot/*/{kind}"


def cells_key(lab: str) -> str:
    return f"{lab_prefix(lab)}/planner/cells"


def truth_key(lab: str) -> str:
    return f"{lab_prefix(lab)}/sim/truth"


def contact_key(lab: str) -> str:
    return f"{lab_prefix(lab)}/sim/contact"


def estop_key(lab: str) -> str:
    return f"{lab_prefix(lab)}/fleet/estop"


def camera_frame_key(lab: str) -> str:
    """The tracker's low-rate camera frames: `covfleet/<lab>/tracker/frame`."""
    return f"{lab_prefix(lab)}/tracker/frame"


def alive_key(lab: str, service: str, instance: str) -> str:
    """Liveliness token of one service instance: `covfleet/<lab>/alive/<service>/<instance>`."""
    return f"{lab_prefix(lab)}/alive/{check_id(service, 'service')}/{check_id(instance, 'instance')}"


def alive_all(lab: str, service: str | None = None) -> str:
    """Wildcard over liveliness tokens: all of the lab, or all instances of one service."""
    if service is None:
        return f"{lab_prefix(lab)}/alive/**"
    return f"{lab_prefix(lab)}/alive/{check_id(service, 'service')}/*"


def status_key(lab: str, service: str, instance: str) -> str:
    """Status queryable of one instance: `covfleet/<lab>/svc/<service>/<instance>/status`."""
    return f"{lab_prefix(lab)}/svc/{check_id(service, 'service')}/{check_id(instance, 'instance')}/status"


def status_all(lab: str, service: str | None = None) -> str:
    """Selector for the status of every service (or every instance of one service)."""
    svc = "*" if service is None else check_id(service, "service")
    return f"{lab_prefix(lab)}/svc/{svc}/*/status"


def teleop_key(lab: str, robot: str) -> str:
    return robot_key(lab, robot, "teleop")


def trial_event_key(lab: str) -> str:
    return f"{lab_prefix(lab)}/trial/event"


def trial_summary_key(lab: str) -> str:
    return f"{lab_prefix(lab)}/trial/summary"


def trial_control_key(lab: str) -> str:
    """The planner's trial queryable (start, stop, home, state)."""
    return f"{lab_prefix(lab)}/trial/control"


@dataclass(frozen=True)
class KeyInfo:
    """A parsed key: its lab, its kind (pose, target, cmd, state, cells, truth, estop, alive,
    status) and, where the key has them, the robot id or the service and instance."""

    lab: str
    kind: str
    robot: str | None = None
    service: str | None = None
    instance: str | None = None

    @property
    def model(self) -> type[Message]:
        return MODEL_FOR_KIND[self.kind]


def parse_key(key: str) -> KeyInfo:
    """Read a concrete key back into a KeyInfo; KeyFormatError when it is not in the layout."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise KeyFormatError(f"key {key!r} does not start with {ROOT}/<lab>/")
    lab, rest = parts[1], parts[2:]
    if not _ID.match(lab):
        raise KeyFormatError(f"key {key!r}: lab name {lab!r} is not a valid id")
    bad = next((p for p in rest[1:] if not _ID.match(p)), None)
    if bad is not None:
        raise KeyFormatError(f"key {key!r}: chunk {bad!r} is not a valid id")
    match rest:
        case ["robot", robot, kind] if kind in ROBOT_KINDS:
            return KeyInfo(lab, kind, robot=robot)
        case ["planner", "cells"]:
            return KeyInfo(lab, "cells")
        case ["sim", "truth"]:
            return KeyInfo(lab, "truth")
        case ["sim", "contact"]:
            return KeyInfo(lab, "contact")
        case ["fleet", "estop"]:
            return KeyInfo(lab, "estop")
        case ["tracker", "frame"]:
            return KeyInfo(lab, "frame")
        case ["trial", ("event" | "summary" | "control") as what]:
            return KeyInfo(lab, f"trial_{what}")
        case ["alive", service, instance]:
            return KeyInfo(lab, "alive", service=service, instance=instance)
        case ["svc", service, instance, "status"]:
            return KeyInfo(lab, "status", service=service, instance=instance)
    raise KeyFormatError(f"key {key!r} is not in the covfleet layout")
