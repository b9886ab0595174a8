"""The lab's target protocol (chapter §2.5): coverage laws turned into target points.

Each planning round computes the coverage state from the robots' latest poses, turns each
robot's law u_i into a target q_i^t = q_i + step·u_i kept inside Ω_i^s (17), and hands the
targets to the robots' feedback controllers. In the chapter's experiment mode a new round
starts only when every robot is within d_t of its target; in continuous mode every period.

Pure: positions in the floor frame (m), times in seconds supplied by the caller.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence

import numpy as np

from common.coverage.region import Region

PlanMode = Literal["experiment", "continuous"]

# m: a bridge commands zero within this distance of its target ("arrived"); the planner's
# convergence test uses the same distance, since smaller target moves move no robot
ARRIVAL_TOLERANCE = 0.005
# m beyond ∂Ω a reported pose may lie (tracker noise) before planner and bridges refuse it
POSE_OUTSIDE_TOLERANCE = 0.05


@dataclass(frozen=True)
class PlanSettings:
    """How laws become targets (chapter §2.5): metres and seconds; the lab file's [planner]."""

    mode: PlanMode = "experiment"
    tolerance: float = 0.02       # d_t (m): a robot this close to its target has reached it
    step: float = 0.1             # s of the law integrated into one target
    max_displacement: float = 0.10  # m: a target is never further than this from its robot
    replan_timeout: float = 5.0   # s: replan anyway when a robot cannot reach its target
    # m: a round whose targets all lie this close to their robots is "converged": no robot
    # will move for it (a bridge calls a target this close "arrived"), so the run is at rest
    converged_displacement: float = ARRIVAL_TOLERANCE


def law_targets(region: Region, positions: np.ndarray, u: np.ndarray, uncertainty: np.ndarray,
                settings: PlanSettings) -> np.ndarray:
    """Targets (n,2): q_i + step·u_i, capped at max_displacement, kept in Ω ⊖ disk(r_i).

    The cap keeps the feedback law's straight-line assumption valid; the region constraint
    is applied last so no target is ever outside Ω_i^s."""
    disp = settings.step * np.asarray(u, dtype=float)
    norm = np.linalg.norm(disp, axis=1, keepdims=True)
    scale = np.minimum(1.0, settings.max_displacement / np.maximum(norm, 1e-300))
    proposed = np.asarray(positions, dtype=float) + disp * scale
    return np.array([project_into(region, p, r) for p, r in zip(proposed, uncertainty)])


def project_into(region: Region, point: Sequence[float], margin: float) -> np.ndarray:
    """The point itself if it lies in Ω ⊖ disk(margin), else the nearest point of that set,
    nudged 1 nm inwards so rounding cannot put it back outside (m). Ω's centroid when the
    set is empty (margin beyond Ω's inradius)."""
    nearest = region.nearest_point(point, margin)
    if nearest is None:
        c = region.polygon.centroid
        return np.array([c.x, c.y])
    if nearest[0] == float(point[0]) and nearest[1] == float(point[1]):
        return nearest
    c = region.shrunk(margin).centroid
    return nearest + 1e-9 * (np.array([c.x, c.y]) - nearest)


@dataclass
class TargetProtocol:
    """Decides when a new planning round starts (stateful, no I/O)."""

    settings: PlanSettings = field(default_factory=PlanSettings)
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    round_started: float | None = None
    rounds: int = 0

    def reached(self, positions: Mapping[str, Sequence[float]]) -> dict[str, bool]:
        """Per robot with a target: is it within d_t of it?"""
        out = {}
        for rid, tgt in self.targets.items():
            if rid in positions:
                out[rid] = float(np.hypot(*(np.asarray(positions[rid][:2]) - tgt))) <= self.settings.tolerance
        return out

    def due(self, positions: Mapping[str, Sequence[float]], now: float) -> bool:
        """True when a new round should start now for the robots in `positions`."""
        if self.settings.mode == "continuous" or self.round_started is None:
            return True
        if set(positions) != set(self.targets):  # a robot joined or left: replan for the new fleet
            return True
        if now - self.round_started >= self.settings.replan_timeout:
            return True
        return all(self.reached(positions).values())

    def start_round(self, targets: Mapping[str, Sequence[float]], now: float) -> None:
        self.targets = {rid: np.asarray(t, dtype=float)[:2] for rid, t in targets.items()}
        self.round_started = now
        self.rounds += 1


def round_displacement(positions: Mapping[str, Sequence[float]], targets: Mapping[str, Sequence[float]]) -> float:
    """Largest distance (m) between a robot and its new target: small means converged."""
    d = [float(np.hypot(*(np.asarray(targets[k][:2]) - np.asarray(positions[k][:2])))) for k in targets if k in positions]
    return max(d, default=0.0)
