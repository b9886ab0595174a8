"""The lab's target protocol (chapter §2.5): coverage laws turned into target points.

Each planning round computes the coverage state from the robots' latest poses, turns each
robot's law u_i into a target q_i^t = q_i + step·u_i kept inside Ω_i^s (17), and hands the
targets to the robots' feedback controllers. In the chapter's experiment mode a new round
starts only when every robot is within d_t of its target; in continuous mode every period.
A round belongs to the robots it was planned for: one that is held for a moment (a stale pose,
its bridge's token lost) and back within hold_grace keeps its target and the round goes on; one
held longer has left, and the others' next round is planned without it (a robot that joins
starts a round at once).

Schemes with a rotation law (the anisotropic one, (27)) also give each robot a target heading
θ_i^t = θ_i + step·ω_i, capped at max_rotation like the position at max_displacement; a round
is then reached when every robot is within d_t of its point and d_θ of its heading.

Robots with bodies (docs/bodies.md) add one step rule, BodyRule, applied last: the round's
targets are moved the least so that the bodies standing on them keep their clearance apart and
off the wall (a pose target stood on in its heading). The planner applies it to every round,
and `covfleet simulate` of a scenario whose agents have bodies applies the same rule to every
step (common.coverage.simulate), so the lab and its simulation follow the same targets.

Pure: positions in the floor frame (m), headings in rad, times in seconds supplied by the caller.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterable, Literal, Mapping, Sequence

import numpy as np

from common.angles import wrap_angle
from common.bodies import BODY_CLEARANCE, Body, separate_targets
from common.coverage.region import Region

PlanMode = Literal["experiment", "continuous"]
# schemes whose law also turns the robots (ω_i, law (27)): their targets carry a heading
ROTATION_SCHEMES = ("anisotropic",)

# m: a bridge commands zero within this distance of its target ("arrived"); the planner's
# convergence test uses the same distance, since smaller target moves move no robot
ARRIVAL_TOLERANCE = 0.005
# rad: a bridge stops turning within this of a target heading (the Target's heading_tolerance);
# the convergence test uses it too. About 2°: above the synthetic camera's heading noise.
HEADING_ARRIVAL_TOLERANCE = 0.035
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
    # s a robot of the round may be held (stale pose, no bridge) and still be one of it: back
    # sooner, the round goes on; held longer, it has left and the next round is planned without
    # it. A tracker that misses frames under load holds robots for a few tenths of a second; a
    # round restarted from there would start from wherever the robots were on the way.
    hold_grace: float = 1.0
    # m: a round whose targets all lie this close to their robots is "converged": no robot
    # will move for it (a bridge calls a target this close "arrived"), so the run is at rest
    converged_displacement: float = ARRIVAL_TOLERANCE
    heading_tolerance: float = 0.05   # d_θ (rad): a robot this close to its target heading has reached it
    max_rotation: float = 0.5         # rad: a target heading is never further than this from the robot's
    converged_rotation: float = HEADING_ARRIVAL_TOLERANCE  # rad, as converged_displacement


def reference_headings(measured: Mapping[str, float], commanded: Mapping[str, float],
                       tolerance: float) -> dict[str, float]:
    """The heading (rad) at which each robot's rotation law is evaluated for its next target:
    the measured one, except while the robot is more than `tolerance` (rad) away from the
    heading it was last sent; then that one.

    In the chapter's kinematics θ̇_i = ω_i only the law turns an agent. A unicycle also turns
    to face each point it drives to, and a round can start mid-manoeuvre (a replan timeout, or
    robots held for a moment and released); a law evaluated at such a passing heading, and a
    target heading built on it, would make the robots' headings wander with their driving
    (seen in the loopback lab: one robot ended 128° off the simulation's heading)."""
    out = {}
    for rid, theta in measured.items():
        sent = commanded.get(rid)
        out[rid] = float(sent) if sent is not None and abs(wrap_angle(theta - sent)) > tolerance else float(theta)
    return out


def heading_targets(headings: np.ndarray, omega: np.ndarray, settings: PlanSettings) -> np.ndarray:
    """Target headings (n,) in (−π, π]: θ_i + step·ω_i with the turn capped at ±max_rotation (rad).

    The cap plays the role of max_displacement: a round asks for a turn the robot finishes
    quickly, and the next round's law is evaluated at the heading actually reached."""
    turn = np.clip(settings.step * np.asarray(omega, dtype=float), -settings.max_rotation, settings.max_rotation)
    return np.array([wrap_angle(float(h) + float(t)) for h, t in zip(np.asarray(headings, dtype=float), turn)])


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


@dataclass(frozen=True)
class BodyRule:
    """The step rule robot bodies add to a round of targets, the same for the lab's planner and
    for `covfleet simulate` of a scenario whose agents have bodies: every target is moved the
    least (common.bodies.separate_targets) so that robots standing on their targets keep their
    bodies `clearance` (m) + their uncertainty bounds (m) apart and off the wall.

    Under a scheme with a rotation law (ROTATION_SCHEMES) a robot's target comes with its heading
    and is stood on in it, so its body is its footprint there; under a disk scheme it may be stood
    on in any heading, so its body is the disc of its reach. Against the wall every body is its
    reach disc. `fixed` robots (the planner's held ones, where they were seen) are never moved."""

    bodies: Mapping[str, Body]
    uncertainty: Mapping[str, float]   # m, r_i
    clearance: float = BODY_CLEARANCE  # m of floor between bodies beyond the uncertainty bounds

    @cached_property
    def reach(self) -> dict[str, float]:
        return {k: b.reach for k, b in self.bodies.items()}

    def apply(self, region: Region, scheme: str, targets: Mapping[str, Sequence[float]],
              headings: Mapping[str, float] | None = None,
              fixed: Iterable[str] = ()) -> tuple[dict[str, tuple[float, float]], bool]:
        """(targets (m) moved apart, limited): limited is True when some target had to move, i.e.
        the bodies keep the fleet from the coverage optimum this round. `headings` (rad): the
        robots' target headings; used only under a scheme with a rotation law."""
        posed = {k: float(h) for k, h in (headings or {}).items()} if scheme in ROTATION_SCHEMES else {}
        moved, limited = separate_targets(region, targets, self.reach, self.uncertainty, clearance=self.clearance,
                                          fixed=fixed, headings=posed, bodies=self.bodies)
        return {k: (float(v[0]), float(v[1])) for k, v in moved.items()}, limited


@dataclass
class TargetProtocol:
    """Decides when a new planning round starts (stateful, no I/O)."""

    settings: PlanSettings = field(default_factory=PlanSettings)
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # the round's robots and their targets
    headings: dict[str, float] = field(default_factory=dict)  # target headings (rad) of pose targets
    round_started: float | None = None
    rounds: int = 0
    absent: dict[str, float] = field(default_factory=dict)  # robots of the round not active now: since (s)
    left: bool = False  # a robot of the round was held longer than hold_grace: replan without it

    def reached(self, positions: Mapping[str, Sequence[float]]) -> dict[str, bool]:
        """Per robot with a target: is it within d_t of it (and, for a pose target, within d_θ
        of its heading)? positions: (x, y) or (x, y, θ); a pose target needs θ."""
        out = {}
        for rid, tgt in self.targets.items():
            if rid in positions:
                ok = float(np.hypot(*(np.asarray(positions[rid][:2]) - tgt))) <= self.settings.tolerance
                if ok and rid in self.headings:
                    p = positions[rid]
                    ok = len(p) > 2 and abs(wrap_angle(self.headings[rid] - float(p[2]))) <= self.settings.heading_tolerance
                out[rid] = ok
        return out

    def seen(self, active: Iterable[str], now: float) -> None:
        """Which robots are active (not held) at `now` (s): a robot of the round that has been
        away longer than hold_grace has left it. Called every period, also when none is active."""
        active = set(active)
        for rid in self.targets:
            if rid in active:
                self.absent.pop(rid, None)
            else:
                since = self.absent.setdefault(rid, now)
                if now - since >= self.settings.hold_grace:
                    self.left = True

    def due(self, positions: Mapping[str, Sequence[float]], now: float) -> bool:
        """True when a new round should start now for the robots in `positions` (the active ones)."""
        if self.settings.mode == "continuous" or self.round_started is None:
            return True
        self.seen(positions, now)
        if set(positions) - set(self.targets) or self.left:  # a robot joined or left: replan for the new fleet
            return True
        if now - self.round_started >= self.settings.replan_timeout:
            return True
        if self.absent:  # held for a moment: the round goes on when it is back
            return False
        return all(self.reached(positions).values())

    def start_round(self, targets: Mapping[str, Sequence[float]], now: float,
                    headings: Mapping[str, float] | None = None) -> None:
        self.targets = {rid: np.asarray(t, dtype=float)[:2] for rid, t in targets.items()}
        self.headings = {rid: float(h) for rid, h in (headings or {}).items()}
        self.round_started = now
        self.rounds += 1
        self.absent, self.left = {}, False


def round_displacement(positions: Mapping[str, Sequence[float]], targets: Mapping[str, Sequence[float]]) -> float:
    """Largest distance (m) between a robot and its new target: small means converged."""
    d = [float(np.hypot(*(np.asarray(targets[k][:2]) - np.asarray(positions[k][:2])))) for k in targets if k in positions]
    return max(d, default=0.0)


def round_rotation(headings: Mapping[str, float], targets: Mapping[str, float]) -> float:
    """Largest turn (rad) between a robot's heading and its new target heading: small means converged."""
    return max((abs(wrap_angle(targets[k] - headings[k])) for k in targets if k in headings), default=0.0)
