"""The scenario file: one JSON document that says which region, scheme and agents to simulate.

A scenario is what `covfleet evaluate` and `covfleet simulate` read, and what the chapter's
studies ship as (scenarios/*.json). Units: metres and radians, floor frame for positions and
the region, body frame for sensing patterns.

    {"description": "...", "scheme": "awgv",
     "region": [[x, y], ...],
     "agents": [{"id": "a1", "position": [x, y], "heading": 0.0, "sensing_radius": 0.3,
                 "uncertainty": 0.03, "pattern": {"kind": "ellipse", "a": 0.3, "b": 0.1},
                 "gain": 1.0, "rotation_gain": 1.0, "body": {"radius": 0.2}}, ...],
     "density": {"kind": "uniform"}, "dt": 0.05, "steps": 300, "separate_bodies": true}

Bodies (docs/bodies.md) are optional: agents without a `body` are the chapter's points; when
every agent has one (the lab file's `body`: a footprint, a radius, or {} for the AmigoBot),
the start poses must keep the bodies apart and inside Ω, and `covfleet simulate` keeps them
apart after every step by the lab planner's own rule (common.coverage.planning.BodyRule), unless
`separate_bodies` is false, as the lab file's `planner.separate_bodies`.

A bad file raises ScenarioError naming the field and the value; unknown keys are refused.
`Scenario.build()` turns the validated model into the core's (Region, [Agent], Density),
`Scenario.body_rule()` gives the bodies' rule (None for point agents).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common.errors import CovfleetError, describe_field_errors
from common.coverage.region import Region, make_region
from common.coverage.types import Scheme
from common.files.specs import (MAX_AGENTS, MAX_VERTICES, UNION_TAGS, AgentSpec, DensitySpec, DiskPattern, Int, Point,
                                Real, UniformDensity, file_region, read_file_text)

MAX_STEPS = 100_000   # a few minutes of the core at most; 10^12 would run for ever


class ScenarioError(CovfleetError, ValueError):
    """The scenario cannot be used; the message names the file, the field and the value."""


class Scenario(BaseModel):
    """A validated scenario: region Ω, scheme, agents, density φ, integration step and length."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    description: str = Field(default="", max_length=10_000)
    region: list[Point] = Field(min_length=3, max_length=MAX_VERTICES)
    scheme: Scheme
    agents: list[AgentSpec] = Field(min_length=1, max_length=MAX_AGENTS)
    density: DensitySpec = UniformDensity()
    dt: Real = Field(default=0.05, ge=1e-6, le=10.0)          # s per integration step
    steps: Int = Field(default=200, ge=0, le=MAX_STEPS)       # maximum number of steps
    tolerance: Real = Field(default=1e-4, ge=0, le=1e3)       # stop when every ‖u_i‖ and |ω_i| is below this
    # with bodies: keep them apart after every step as the lab's planner keeps its targets apart
    # (the lab file's planner.separate_bodies); unset: true when the agents have bodies
    separate_bodies: bool | None = None

    @model_validator(mode="after")
    def _consistent(self) -> "Scenario":
        region = file_region(self.region, field="region")
        seen: set[str] = set()
        for k, agent in enumerate(self.agents):
            where = f"agents[{k}] (id {agent.id!r})"
            if agent.id in seen:
                raise ValueError(f"{where}: id {agent.id!r} is used by two agents")
            seen.add(agent.id)
            if not region.contains(agent.position, tolerance=1e-9):
                raise ValueError(f"{where}: position {list(agent.position)} is outside the region")
            if self.scheme != "anisotropic":
                if agent.pattern is not None and not isinstance(agent.pattern, DiskPattern):
                    raise ValueError(
                        f"{where}: pattern kind {agent.pattern.kind!r} needs scheme 'anisotropic', "
                        f"not {self.scheme!r} (the {self.scheme} scheme uses sensing disks)"
                    )
                radius = _disk_radius(agent)
                if agent.uncertainty >= radius:
                    raise ValueError(
                        f"{where}: uncertainty {agent.uncertainty} must be smaller than the sensing radius {radius}"
                    )
        with_body = [a.id for a in self.agents if a.body is not None]
        if with_body and len(with_body) != len(self.agents):
            k, agent = next((k, a) for k, a in enumerate(self.agents) if a.body is None)
            raise ValueError(f"agents[{k}] (id {agent.id!r}): no body, but agents {with_body} have one "
                             f"(give every agent a body or none)")
        if self.separate_bodies and not with_body:
            raise ValueError("separate_bodies: true needs the agents' bodies (give each agent a body)")
        if with_body:
            from common.bodies import pose_problems  # as a lab file's sim.initial_poses

            poses = {a.id: (*a.position, a.heading) for a in self.agents}
            problems = pose_problems(poses, {a.id: a.body.body() for a in self.agents}, region)
            if problems:
                raise ValueError("agents: start poses: " + "; ".join(problems))
        return self

    @property
    def has_bodies(self) -> bool:
        return all(a.body is not None for a in self.agents)

    def body_rule(self):
        """The rule that keeps the agents' bodies apart after every simulated step
        (common.coverage.planning.BodyRule: the agents' footprints and uncertainty bounds, the
        planner's clearance), or None: point agents, or separate_bodies is false."""
        if not self.has_bodies or self.separate_bodies is False:
            return None
        from common.coverage.planning import BodyRule

        return BodyRule(bodies={a.id: a.body.body() for a in self.agents},
                        uncertainty={a.id: float(a.uncertainty) for a in self.agents})

    def build(self) -> tuple[Region, list[Any], Any]:
        """(Region, [common.coverage.types.Agent], common.coverage.density.Density) for the core."""
        # Imported here so a scenario can be validated without loading the geometry core.
        from common.coverage.density import density_from_spec
        from common.files.agents import build_agent

        region = make_region(self.region, field="region")
        agents = [build_agent(spec, self.scheme, spec.position, spec.heading) for spec in self.agents]
        return region, agents, density_from_spec(self.density)


def _disk_radius(agent: AgentSpec) -> float:
    """R_i of a disk-scheme agent: sensing_radius, or the radius of its disk pattern (m)."""
    if agent.sensing_radius is not None:
        return float(agent.sensing_radius)
    assert isinstance(agent.pattern, DiskPattern)
    return float(agent.pattern.radius)


def parse_scenario(data: Any, *, source: str = "scenario") -> Scenario:
    """Validate a decoded JSON document; ScenarioError names `source`, the field and the value."""
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        lines = describe_field_errors(exc.errors(), skip=UNION_TAGS)
        raise ScenarioError("\n".join(f"{source}: {line}" for line in lines)) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario JSON file; ScenarioError on any problem (file, JSON or field)."""
    p = Path(path)
    text = read_file_text(p, "scenario file", ScenarioError)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{p}: not valid JSON at line {exc.lineno} column {exc.colno} ({exc.msg})") from None
    if not isinstance(data, dict):
        raise ScenarioError(f"{p}: a scenario is a JSON object, got {type(data).__name__}")
    return parse_scenario(data, source=str(p))
