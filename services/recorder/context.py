"""What a recording does not say itself: the region, the robots and the planner's settings of a run
(RunContext), from --config, the file's `covfleet.lab` metadata, or the lab.toml beside it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import CovfleetError
from common.runs import RunRecord, lab_info_metadata

class AnalysisError(CovfleetError, ValueError):
    """The run cannot be analysed (no region, no poses); the message says what is missing."""


@dataclass(frozen=True)
class RobotInfo:
    """A robot as analysis needs it: sensing radius R and uncertainty r (m), pattern, gains."""

    id: str
    sensing_radius: float
    uncertainty: float
    pattern: Any = None        # common.files.specs pattern spec (anisotropic scheme) or None
    gain: float = 1.0
    rotation_gain: float = 1.0


@dataclass
class RunContext:
    """What the recording itself does not say: the region, the robots, the planner's settings."""

    region_vertices: list[tuple[float, float]]
    robots: dict[str, RobotInfo]
    scheme: str = "awgv"
    period: float = 0.1          # s, planner period T_s
    pose_timeout: float = 0.5    # s, a pose older than this is stale (robot held)
    source: str = ""             # where this came from (for the report)
    density_spec: Any = None     # common.files.specs.DensitySpec; None = φ ≡ 1 (what the lab's planner uses)
    bodies: dict | None = None   # robot id -> common.bodies.Body (lab file); None: the AmigoBot's
    # the bridges' acceptance rules (common.trust.acceptance): poses they would have refused are dropped
    future_tolerance: float = 5.0  # s
    clock_window: float = 5.0      # s
    frame_period: float | None = None  # s, at most one pose per robot per frame period (a lab's tracker)

    def density(self):
        from common.coverage.density import density_from_spec

        return density_from_spec(self.density_spec)

    def region(self):
        from common.coverage.region import make_region

        return make_region(self.region_vertices)

    def to_json(self) -> dict:
        doc = {"region": [list(v) for v in self.region_vertices],
               "robots": [{"id": r.id, "sensing_radius": r.sensing_radius, "uncertainty": r.uncertainty,
                           "gain": r.gain, "rotation_gain": r.rotation_gain,
                           **({"body": [list(v) for v in self.bodies[r.id].vertices]}
                              if self.bodies and r.id in self.bodies else {}),
                           **({"pattern": r.pattern.model_dump(mode="json")} if r.pattern is not None else {})}
                          for r in self.robots.values()],
               "scheme": self.scheme, "period": self.period, "pose_timeout": self.pose_timeout,
               # the acceptance rules too: a recording's metadata must analyse as its lab file does
               "future_tolerance": self.future_tolerance, "clock_window": self.clock_window}
        if self.frame_period is not None:
            doc["frame_period"] = self.frame_period
        if self.density_spec is not None:
            doc["density"] = self.density_spec.model_dump(mode="json")
        return doc


def context_from_lab(lab, source: str = "") -> RunContext:
    """A RunContext from a common.files.lab.LabConfig."""
    robots = {r.id: RobotInfo(r.id, r.sensing_radius, r.uncertainty, r.pattern, r.gain, r.rotation_gain)
              for r in lab.robots}
    return RunContext(region_vertices=[tuple(v) for v in lab.region_polygon().polygon.exterior.coords[:-1]],
                      robots=robots, scheme=lab.planner.scheme, period=lab.planner.period,
                      pose_timeout=lab.planner.pose_timeout, source=source,
                      future_tolerance=lab.bridge.future_tolerance, clock_window=lab.bridge.clock_window,
                      frame_period=1.0 / lab.tracker.fps, bodies={r.id: r.body.body() for r in lab.robots})


def _bodies(robots: list[dict]) -> dict | None:
    """The robots' footprints of a covfleet.lab document (None unless every robot has one)."""
    if not robots or not all(r.get("body") for r in robots):
        return None
    from common.bodies import Body

    return {str(r["id"]): Body(tuple((float(x), float(y)) for x, y in r["body"])) for r in robots}


def context_from_metadata(info: dict, source: str = "") -> RunContext:
    """A RunContext from the `covfleet.lab` metadata JSON (see RunContext.to_json)."""
    from pydantic import TypeAdapter

    from common.files.specs import DensitySpec, SensingPatternSpec

    try:
        patterns = TypeAdapter(SensingPatternSpec)
        robots = {str(r["id"]): RobotInfo(str(r["id"]), float(r["sensing_radius"]), float(r.get("uncertainty", 0.0)),
                                          patterns.validate_python(r["pattern"]) if r.get("pattern") else None,
                                          float(r.get("gain", 1.0)), float(r.get("rotation_gain", 1.0)))
                  for r in info["robots"]}
        density = TypeAdapter(DensitySpec).validate_python(info["density"]) if info.get("density") else None
        return RunContext(region_vertices=[(float(x), float(y)) for x, y in info["region"]], robots=robots,
                          scheme=str(info.get("scheme", "awgv")), period=float(info.get("period", 0.1)),
                          pose_timeout=float(info.get("pose_timeout", 0.5)), source=source, density_spec=density,
                          future_tolerance=float(info.get("future_tolerance", 5.0)),
                          clock_window=float(info.get("clock_window", 5.0)),
                          frame_period=float(info["frame_period"]) if info.get("frame_period") is not None else None,
                          bodies=_bodies(info["robots"]))
    except (KeyError, TypeError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
        raise AnalysisError(f"{source}: covfleet.lab metadata is malformed ({exc!r})") from None


def find_context(path: str | Path, run: RunRecord, config: str | None = None) -> RunContext:
    """The run's context: --config, else the file's covfleet.lab metadata, else lab.toml beside it."""
    from common.files.lab import LabConfigError, load_lab

    if config:
        try:
            return context_from_lab(load_lab(config), source=str(config))
        except LabConfigError as exc:
            raise AnalysisError(str(exc)) from None
    info = lab_info_metadata(run)
    if info is not None:
        return context_from_metadata(info, source=f"{path} (covfleet.lab metadata)")
    beside = Path(path).resolve().parent / "lab.toml"
    if beside.exists():
        try:
            return context_from_lab(load_lab(beside), source=str(beside))
        except LabConfigError as exc:
            raise AnalysisError(f"{exc} (pass --config LAB.toml to use another lab file)") from None
    raise AnalysisError(f"{path}: the recording does not say which region and robots it ran on; pass "
                        f"--config LAB.toml (the lab file of the run)")
