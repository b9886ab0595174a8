"""Pydantic models of the things a user writes in files: sensing patterns, agents, density.

Shared by the scenario file (common/files/scenario.py) and the lab file (common/files/lab.py), so the
two spell a sensing pattern the same way. Units: metres, radians, floor or body frame as stated.

Every number a user writes has physical bounds and a strict type (the string "0.2" is not a
number, true is not 1), so a file that validates can only produce valid wire messages
(common.wire.messages' ranges) and finite geometry: no 1e300 coordinate reaches the core.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from common.bodies import BodySpec
from common.wire.messages import ANGLE_LIMIT, COORD_LIMIT, RADIUS_LIMIT

# Strict numbers: an int is a float, a string or a bool is neither.
Real = Annotated[float, Field(strict=True)]
Int = Annotated[int, Field(strict=True)]
Coord = Annotated[float, Field(strict=True, ge=-COORD_LIMIT, le=COORD_LIMIT)]  # m
Angle = Annotated[float, Field(strict=True, ge=-ANGLE_LIMIT, le=ANGLE_LIMIT)]  # rad, one turn either way
Length = Annotated[float, Field(strict=True, gt=0, le=RADIUS_LIMIT)]           # m, a radius or semi-axis
Point = tuple[Coord, Coord]
MAX_VERTICES = 4096             # per polygon (the wire's Ring limit)
MAX_AGENTS = 256                # robots of a lab, agents of a scenario: the CoverageSnapshot's limit
MIN_REGION_AREA = 1e-4          # m²: 1 cm²; smaller is a typo (mm for m) and degenerates the cells
MIN_REGION_WIDTH = 1e-3         # m: area / diameter, so a 1 µm sliver is refused too


def file_region(vertices, *, field: str):
    """make_region plus the size bounds of a file's region; ValueError naming `field`."""
    from common.coverage.region import RegionError, make_region

    try:
        region = make_region(vertices, field=field)
    except RegionError as exc:
        raise ValueError(str(exc)) from None
    if region.area < MIN_REGION_AREA or region.area / region.diameter < MIN_REGION_WIDTH:
        raise ValueError(f"{field}: the region ({region.area:.3g} m², {region.diameter:.3g} m across) is too "
                         f"small: at least {MIN_REGION_AREA} m² and {MIN_REGION_WIDTH} m wide (units are metres)")
    return region


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class DiskPattern(_Strict):
    """A sensing disk of `radius` metres centred on the agent."""

    kind: Literal["disk"] = "disk"
    radius: Length


class EllipsePattern(_Strict):
    """An ellipse with semi-axes a (along body +x) and b (body +y), centred at `offset` in the body frame."""

    kind: Literal["ellipse"] = "ellipse"
    a: Length
    b: Length
    offset: Point = (0.0, 0.0)

    @model_validator(mode="after")
    def _agent_inside(self) -> "EllipsePattern":
        from common.coverage.patterns import ellipse  # the geometry core, loaded only when a file has patterns

        return _checked_by_patterns(self, ellipse, self.a, self.b, self.offset)


class PolygonPattern(_Strict):
    """A convex or non-convex simple polygon in the body frame with the agent (origin) inside."""

    kind: Literal["polygon"] = "polygon"
    vertices: list[Point] = Field(min_length=3, max_length=MAX_VERTICES)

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
    sigma: Real = Field(ge=1e-6, le=RADIUS_LIMIT)    # m
    weight: Real = Field(default=1.0, gt=0, le=1e6)


class UniformDensity(_Strict):
    kind: Literal["uniform"] = "uniform"


class GaussianDensity(_Strict):
    """φ(q) = base + Σ_k w_k exp(−‖q − μ_k‖² / (2σ_k²))."""

    kind: Literal["gaussian"] = "gaussian"
    base: Real = Field(default=0.0, ge=0, le=1e6)
    bumps: list[GaussianBump] = Field(min_length=1, max_length=64)


DensitySpec = Annotated[Union[UniformDensity, GaussianDensity], Field(discriminator="kind")]

# the `kind` tags of the unions above: pydantic puts them in an error's field path, the user did not write them
UNION_TAGS = frozenset(m.model_fields["kind"].default for m in (DiskPattern, EllipsePattern, PolygonPattern,
                                                                 UniformDensity, GaussianDensity))


class AgentSpec(_Strict):
    """One agent (robot) of a scenario: pose in the floor frame, sensing, uncertainty, gains."""

    # the wire's Id: every agent becomes a robot key and a RobotPose (`covfleet simulate` records them)
    id: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    position: Point
    heading: Angle = 0.0
    sensing_radius: Length | None = None
    uncertainty: Real = Field(default=0.0, ge=0, le=RADIUS_LIMIT)
    pattern: SensingPatternSpec | None = None
    gain: Real = Field(default=1.0, gt=0, le=1e3)
    rotation_gain: Real = Field(default=1.0, ge=0, le=1e3)
    # the robot's body, as a lab file's [[robots]] body ({} is the AmigoBot's footprint); none:
    # a point agent (the chapter's kinematics). Every agent of a scenario has one or none does.
    body: BodySpec | None = None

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
