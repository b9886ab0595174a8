"""The one way from a file's robot to the core's Agent: a lab file's [[robots]] entry or a
scenario's agent (or anything with the same fields: id, sensing_radius, uncertainty, pattern,
gain, rotation_gain), at a pose in the floor frame (m, rad)."""
from __future__ import annotations

from typing import Protocol, Sequence

from common.coverage.types import Agent, Scheme
from common.files.specs import DiskPattern, SensingPatternSpec


class AgentFields(Protocol):
    """What a robot of a file says about itself (common.files.lab.RobotSection, common.files.specs.AgentSpec)."""

    id: str
    sensing_radius: float | None
    uncertainty: float
    pattern: SensingPatternSpec | None
    gain: float
    rotation_gain: float


def build_agent(robot: AgentFields, scheme: Scheme, position: Sequence[float] = (0.0, 0.0),
                heading: float = 0.0) -> Agent:
    """The core's Agent for `robot` under `scheme` at (position (m), heading (rad)).

    The sensing pattern is built for the anisotropic scheme only (the disk schemes sense a disk
    of sensing_radius); a robot that gives only a pattern gets its R_i from it (the disk's
    radius, or the pattern's farthest point for the anisotropic scheme)."""
    from common.coverage.patterns import pattern_from_spec  # the geometry core, loaded only when building

    pattern = pattern_from_spec(robot.pattern) if scheme == "anisotropic" and robot.pattern is not None else None
    radius = robot.sensing_radius
    if radius is None:
        if pattern is not None:
            radius = pattern.max_radius
        else:
            assert isinstance(robot.pattern, DiskPattern), "a robot without sensing_radius has a pattern"
            radius = robot.pattern.radius
    return Agent(id=robot.id, position=(float(position[0]), float(position[1])), heading=float(heading),
                 sensing_radius=float(radius), uncertainty=float(robot.uncertainty), pattern=pattern,
                 gain=float(robot.gain), rotation_gain=float(robot.rotation_gain))
