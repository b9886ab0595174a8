"""Pydantic models of the things a user writes in files: sensing patterns, agents, density.

Shared by the scenario file (common/files/scenario.py) and the lab file (common/files/lab.py), so the
two spell a sensing pattern the same way. Units: metres, radians, floor or body frame as stated.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Point = tuple[float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class DiskPattern(_Strict):
    """A sensing disk of `radius` metres centred on the agent."""

    kind: Literal["disk"] = "disk"
    radius: float = Field(gt=0)


class EllipsePattern(_Strict):
    """An ellipse with semi-axes a (along body +x) and b (body +y), centred at `offset` in the body frame."""

    kind: Literal["ellipse"] = "ellipse"
    a: float = Field(gt=0)
    b: float = Field(gt=0)
    offset: Point = (0.0, 0.0)

    @model_validator(mode="after")
    def _agent_inside(self) -> "EllipsePattern":
        from common.coverage.patterns import ellipse  # the geometry core, loaded only when a file has patterns

        return _checked_by_patterns(self, ellipse, self.a, self.b, self.offset)


class PolygonPattern(_Strict):
    """A convex or non-convex simple polygon in the body frame with the agent (origin) inside."""

    kind: Literal["polygon"] = "polygon"
    vertices: list[Point] = Field(min_length=3)

    @model_validator(mode="after")
    def _simple_around_agent(self) -> "PolygonPattern":
        from common.coverage.patterns import polygon

        return _checked_by_patterns(self, polygon, self.vertices)


def _checked_by_patterns(spec, build, *args):
    """Run common.coverage.patterns' own checks by building the pattern (the agent inside it; a simple
    polygon), so a bad file fails validation naming the field, not later when a service builds
    the pattern. Built patterns are cached, so that later build is free."""
    from common.coverage.patterns import PatternError

    try:
        build(*args)
    except PatternError as exc:
        raise ValueError(str(exc).removeprefix(f"{spec.kind}: ")) from None
    return spec


SensingPatternSpec = Annotated[Union[DiskPattern, EllipsePattern, PolygonPattern], Field(discriminator="kind")]


class GaussianBump(_Strict):
    """One term w·exp(−‖q − mean‖² / (2σ²)) of a Gaussian-mixture density."""

    mean: Point
    sigma: float = Field(gt=0)
    weight: float = Field(default=1.0, gt=0)


class UniformDensity(_Strict):
    kind: Literal["uniform"] = "uniform"


class GaussianDensity(_Strict):
    """φ(q) = base + Σ_k w_k exp(−‖q − μ_k‖² / (2σ_k²))."""

    kind: Literal["gaussian"] = "gaussian"
    base: float = Field(default=0.0, ge=0)
    bumps: list[GaussianBump] = Field(min_length=1)


DensitySpec = Annotated[Union[UniformDensity, GaussianDensity], Field(discriminator="kind")]

# the `kind` tags of the unions above: pydantic puts them in an error's field path, the user did not write them
UNION_TAGS = frozenset(m.model_fields["kind"].default for m in (DiskPattern, EllipsePattern, PolygonPattern,
                                                                 UniformDensity, GaussianDensity))


class AgentSpec(_Strict):
    """One agent (robot) of a scenario: pose in the floor frame, sensing, uncertainty, gains."""

    id: str = Field(min_length=1)
    position: Point
    heading: float = 0.0
    sensing_radius: float | None = Field(default=None, gt=0)
    uncertainty: float = Field(default=0.0, ge=0)
    pattern: SensingPatternSpec | None = None
    gain: float = Field(default=1.0, gt=0)
    rotation_gain: float = Field(default=1.0, ge=0)

    @model_validator(mode="after")
    def _radius_known(self) -> "AgentSpec":
        if self.sensing_radius is None and self.pattern is None:
            raise ValueError("give sensing_radius or pattern")
        if self.sensing_radius is not None and self.uncertainty >= self.sensing_radius:
            raise ValueError(
                f"uncertainty {self.uncertainty} must be smaller than sensing_radius {self.sensing_radius}"
            )
        return self

    @field_validator("heading")
    @classmethod
    def _wrap(cls, v: float) -> float:
        return math.atan2(math.sin(v), math.cos(v))


def read_file_text(path: Path, what: str, error: type[Exception]) -> str:
    """The UTF-8 text of a user's file, or `error` naming the file and why it cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
