"""The sweep file: a base scenario and the parameters to vary, for `covfleet sweep`.

    scenario = "study2_awgv.json"          # base scenario (JSON), relative to this file
    steps = 1000                           # optional: override the scenario's steps / dt / tolerance
    [vary]                                 # every combination of these is one run
    sensing_radius = [0.14, 0.16, 0.18]    # R_i of every agent (m)
    uncertainty = {start = 0.0, stop = 0.03, num = 4}   # r_i of every agent (m), 4 values, ends included
    gain = {start = 0.5, stop = 2.0, step = 0.5}        # α_i of every agent; stop included when on the step
    seed = {start = 0, stop = 100}         # random start positions, seeds 0..99 (stop excluded, like range)
    scheme = ["power", "awgv"]

A run's parameters override the base scenario's agents (all of them); `seed` draws every
agent's start position uniformly in Ω shrunk by the agent's uncertainty (plus 1 mm), with numpy's
default_rng(seed), so a seed gives the same positions on every machine. Every run's scenario is
built and validated when the file is read, so a bad value or a bad combination (an uncertainty
not below the radius, a scheme the agents' patterns cannot use) is refused before anything
runs: SweepError names the file, the field and the value.
"""
from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from common.errors import CovfleetError, describe_field_errors
from common.files.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from common.files.specs import UNION_TAGS, read_file_text

PARAMETERS = ("sensing_radius", "uncertainty", "gain", "rotation_gain", "seed", "scheme")
"""What a sweep can vary, in the order of the table's columns."""

MAX_RUNS = 100_000


class SweepError(CovfleetError, ValueError):
    """The sweep file cannot be used; the message names the file, the field and the value."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class FloatRange(_Strict):
    """start..stop in `num` values (ends included) or by `step` (stop included when on the step)."""

    start: float
    stop: float
    num: int | None = Field(default=None, ge=1, le=MAX_RUNS)
    step: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _one_spacing(self) -> "FloatRange":
        if (self.num is None) == (self.step is None):
            raise ValueError("give exactly one of num (how many values) or step (their spacing)")
        if self.step is not None and self.stop < self.start:
            raise ValueError(f"stop {self.stop} is below start {self.start}")
        if self.step is not None and (self.stop - self.start) / self.step >= MAX_RUNS:
            raise ValueError(f"step {self.step} gives more than {MAX_RUNS} values")
        return self

    def values(self) -> list[float]:
        if self.num is not None:
            if self.num == 1:
                return [self.start]
            return [self.start + (self.stop - self.start) * k / (self.num - 1) for k in range(self.num)]
        assert self.step is not None
        count = int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1
        return [round(self.start + k * self.step, 12) for k in range(count)]


class SeedRange(_Strict):
    """Seeds start, start + 1, ..., stop − 1 (like Python's range)."""

    start: int = Field(default=0, ge=0)
    stop: int = Field(ge=1)

    @model_validator(mode="after")
    def _ordered(self) -> "SeedRange":
        if self.stop <= self.start:
            raise ValueError(f"stop {self.stop} must be above start {self.start}")
        if self.stop - self.start > MAX_RUNS:
            raise ValueError(f"more than {MAX_RUNS} seeds")
        return self

    def values(self) -> list[int]:
        return list(range(self.start, self.stop))


class Vary(_Strict):
    """The parameters to vary (each a list of values or a range); at least one."""

    sensing_radius: Union[list[float], FloatRange] | None = None
    uncertainty: Union[list[float], FloatRange] | None = None
    gain: Union[list[float], FloatRange] | None = None
    rotation_gain: Union[list[float], FloatRange] | None = None
    seed: Union[list[int], SeedRange] | None = None
    scheme: list[Literal["power", "awgv", "anisotropic"]] | None = None

    @model_validator(mode="after")
    def _something(self) -> "Vary":
        given = {k: v for k, v in self if v is not None}
        if not given:
            raise ValueError(f"nothing to vary: give at least one of {', '.join(PARAMETERS)}")
        for name, spec in given.items():
            values = spec if isinstance(spec, list) else spec.values()
            if not values:
                raise ValueError(f"{name}: no values")
            if len(set(values)) != len(values):
                raise ValueError(f"{name}: a value is listed twice ({values})")
        return self

    def grid(self) -> dict[str, list]:
        """Each varied parameter's values, in PARAMETERS order."""
        out = {}
        for name in PARAMETERS:
            spec = getattr(self, name)
            if spec is not None:
                out[name] = list(spec) if isinstance(spec, list) else spec.values()
        return out


class SweepFile(_Strict):
    scenario: str = Field(min_length=1)
    steps: int | None = Field(default=None, ge=0)
    dt: float | None = Field(default=None, gt=0)
    tolerance: float | None = Field(default=None, ge=0)
    vary: Vary


@dataclass(frozen=True)
class SweepRun:
    """One run: its key (the table's `run` column), its parameters and its validated scenario."""

    key: str
    params: dict[str, Any]
    scenario: Scenario


@dataclass(frozen=True)
class Sweep:
    source: str
    base: Scenario
    varied: tuple[str, ...]
    runs: list[SweepRun]


def run_key(params: dict[str, Any]) -> str:
    """`name=value;...` in PARAMETERS order (repr of floats: exact, so a resumed sweep matches)."""
    return ";".join(f"{k}={params[k]!r}" if not isinstance(params[k], str) else f"{k}={params[k]}"
                    for k in PARAMETERS if k in params)


def random_positions(region_vertices, margins: list[float], seed: int) -> list[tuple[float, float]]:
    """Start positions drawn uniformly in Ω shrunk by each margin (m), by rejection from Ω's box
    with numpy's default_rng(seed); SweepError if Ω shrunk by a margin is (nearly) empty."""
    import numpy as np
    import shapely

    from common.coverage.region import make_region

    region = make_region(region_vertices)
    rng = np.random.default_rng(seed)
    out = []
    for k, margin in enumerate(margins):
        allowed = region.shrunk(margin)
        if allowed.is_empty or allowed.area < 1e-9:
            raise SweepError(f"seed {seed}: agent {k} has no room: the region shrunk by {margin} m is empty")
        x0, y0, x1, y1 = allowed.bounds
        for _ in range(10_000):
            p = rng.uniform([x0, y0], [x1, y1])
            if allowed.contains(shapely.Point(p)):
                out.append((float(p[0]), float(p[1])))
                break
        else:
            raise SweepError(f"seed {seed}: no start position found for agent {k}")
    return out


def apply_params(base: Scenario, params: dict[str, Any]) -> dict[str, Any]:
    """The base scenario's document with a run's parameters applied to every agent."""
    doc = base.model_dump(mode="json", exclude_none=True)
    scheme = params.get("scheme", doc["scheme"])
    doc["scheme"] = scheme
    for agent in doc["agents"]:
        if "sensing_radius" in params:
            agent["sensing_radius"] = float(params["sensing_radius"])
            if isinstance(agent.get("pattern"), dict) and agent["pattern"].get("kind") == "disk":
                agent.pop("pattern")  # the disk pattern would say the old radius
        if "uncertainty" in params:
            agent["uncertainty"] = float(params["uncertainty"])
        if "gain" in params:
            agent["gain"] = float(params["gain"])
        if "rotation_gain" in params:
            agent["rotation_gain"] = float(params["rotation_gain"])
    if "seed" in params:
        margins = [float(a.get("uncertainty", 0.0)) + 1e-3 for a in doc["agents"]]
        for agent, pos in zip(doc["agents"], random_positions(doc["region"], margins, int(params["seed"]))):
            agent["position"] = list(pos)
    return doc


def parse_sweep(data: Any, *, source: str = "sweep", base_dir: Path | None = None) -> Sweep:
    """Validate a decoded sweep document and build every run's scenario (SweepError on any problem)."""
    try:
        spec = SweepFile.model_validate(data)
    except ValidationError as exc:
        lines = describe_field_errors(exc.errors(), skip=UNION_TAGS)
        raise SweepError("\n".join(f"{source}: {line}" for line in lines)) from None
    path = Path(spec.scenario)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    try:
        base = load_scenario(path)
    except ScenarioError as exc:
        raise SweepError(f"{source}: scenario = {spec.scenario!r}: {exc}") from None
    overrides = {k: v for k, v in (("steps", spec.steps), ("dt", spec.dt), ("tolerance", spec.tolerance))
                 if v is not None}
    if overrides:
        base = parse_scenario({**base.model_dump(mode="json", exclude_none=True), **overrides}, source=str(path))
    grid = spec.vary.grid()
    total = math.prod(len(v) for v in grid.values())
    if total > MAX_RUNS:
        raise SweepError(f"{source}: vary: {total} combinations, more than {MAX_RUNS}")
    runs = []
    for combo in itertools.product(*grid.values()):
        params = dict(zip(grid, combo))
        key = run_key(params)
        try:
            scenario = parse_scenario(apply_params(base, params), source="run")
        except ScenarioError as exc:
            field = ", ".join(f"vary.{k} = {params[k]!r}" for k in params)
            raise SweepError(f"{source}: {field}: {str(exc).removeprefix('run: ')}") from None
        runs.append(SweepRun(key, params, scenario))
    return Sweep(source=source, base=base, varied=tuple(grid), runs=runs)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep TOML file and every run it describes."""
    p = Path(path)
    text = read_file_text(p, "sweep file", SweepError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: not valid TOML ({exc})") from None
    return parse_sweep(data, source=str(p), base_dir=p.resolve().parent)
