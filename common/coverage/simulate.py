"""In-process simulator: integrate the chapter's kinematics under a coverage law.

Kinematics: q̇_i = u_i (1) for the disk schemes, and q̇_i = u_i, θ̇_i = ω_i (18)-(19) for the
anisotropic one, integrated with forward Euler steps of dt seconds. Positions go through
common.coverage.laws.constrain_step so each agent stays in Ω_i^s = Ω ⊖ disk(r_i) (17); headings move by
dt·ω_i and are wrapped to (−π, π]. Units: metres, radians, seconds, floor frame.

Agents with bodies (a common.coverage.planning.BodyRule, from a scenario whose agents have a
`body`): after each step the new positions are moved apart by the same rule the lab's planner
applies to each round's targets (the new headings are the pose targets' headings), so a step
of dt = the planner's step is one planning round of robots that reach their targets.

Pure: no files, no printing. Progress goes through an optional per-step callback.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import numpy as np

from common.angles import wrap_angle
from common.coverage.density import UNIFORM, Density
from common.coverage.laws import constrain_step, coverage_step
from common.coverage.planning import BodyRule
from common.coverage.region import Region
from common.coverage.types import Agent, CoverageState, Scheme

StepCallback = Callable[[int, int, CoverageState], None]
"""on_step(step_index, max_steps, state): called after the state of each recorded pose is known."""


@dataclass
class SimulationResult:
    """One simulated run. Index k = 0 is the initial configuration, k = steps is the last.

    poses[k, i] = (x, y, θ) of agent i after k steps (m, m, rad, floor frame); H/Hr/Ha[k] are the
    objective (m² when φ ≡ 1) and the metrics (8) (percent) at poses[k]; states[k] holds the
    cells and the laws there (all steps, or only the first and last with keep="ends")."""

    scheme: Scheme
    region: Region
    agents: list[Agent]               # the initial agents (gains, radii, patterns)
    dt: float                          # s
    times: np.ndarray                  # (T+1,) s
    poses: np.ndarray                  # (T+1, n, 3)
    H: np.ndarray                      # (T+1,)
    Hr: np.ndarray                     # (T+1,) percent
    Ha: np.ndarray                     # (T+1,) percent
    states: list[CoverageState] = field(repr=False)
    state_steps: list[int] = field(default_factory=list)  # step index of each entry of states
    converged: bool = False            # stopped because the laws vanished (or are blocked by ∂Ω_i^s)
    density: Density = UNIFORM         # φ the run was weighted by
    bodies: BodyRule | None = None     # the agents' bodies and the rule that kept them apart, if any
    steps_limited_by_bodies: int = 0   # steps whose new positions the bodies moved

    @property
    def steps(self) -> int:
        return len(self.times) - 1

    @property
    def initial_state(self) -> CoverageState:
        return self.states[0]

    @property
    def final_state(self) -> CoverageState:
        return self.states[-1]

    def agents_at(self, k: int) -> list[Agent]:
        """The agents placed at the poses of step k."""
        return agents_with_poses(self.agents, self.poses[k])


def agents_with_poses(agents: Sequence[Agent], poses: np.ndarray) -> list[Agent]:
    """Copies of `agents` moved to poses (n, 2 or 3): x, y (m) and, if given, heading (rad)."""
    out = []
    for agent, pose in zip(agents, np.asarray(poses, dtype=float)):
        heading = float(pose[2]) if len(pose) > 2 else agent.heading
        out.append(dataclasses.replace(agent, position=(float(pose[0]), float(pose[1])), heading=heading))
    return out


def euler_step(
    scheme: Scheme, region: Region, agents: Sequence[Agent], state: CoverageState, dt: float,
    bodies: BodyRule | None = None,
) -> list[Agent]:
    """One forward-Euler step of dt seconds from `state` (the laws at `agents`): new agents.

    Positions follow (17) through constrain_step; headings move only in the anisotropic scheme;
    with `bodies`, the new positions are then moved apart by that rule (body_step)."""
    return body_step(scheme, region, agents, state, dt, bodies)[0]


def body_step(
    scheme: Scheme, region: Region, agents: Sequence[Agent], state: CoverageState, dt: float,
    bodies: BodyRule | None = None,
) -> tuple[list[Agent], bool]:
    """euler_step and whether the bodies moved the new positions (False without bodies)."""
    positions = constrain_step(region, agents, np.asarray(state.u, dtype=float), dt)
    headings = np.array([a.heading for a in agents], dtype=float)
    if scheme == "anisotropic":
        headings = np.array([wrap_angle(h + dt * float(w)) for h, w in zip(headings, state.omega)])
    limited = False
    if bodies is not None:
        ids = [a.id for a in agents]
        apart, limited = bodies.apply(region, scheme, dict(zip(ids, positions)),
                                      {i: float(h) for i, h in zip(ids, headings)})
        positions = np.array([apart[i] for i in ids], dtype=float).reshape(-1, 2)
    return agents_with_poses(agents, np.column_stack([positions, headings])), limited


def simulate(
    scheme: Scheme,
    region: Region,
    agents: Sequence[Agent],
    density: Density = UNIFORM,
    *,
    dt: float,
    steps: int,
    tolerance: float = 1e-4,
    on_step: StepCallback | None = None,
    keep: Literal["all", "ends"] = "all",
    bodies: BodyRule | None = None,
) -> SimulationResult:
    """Integrate the coverage law of `scheme` from `agents` for at most `steps` steps of dt s.

    Stops early when, for every agent, the speed it actually moves at (‖Δq_i‖/dt after the
    region constraint, and the bodies' rule if given, m/s) and |ω_i| (rad/s, anisotropic) are
    below `tolerance`: the laws have vanished or only push agents against ∂Ω_i^s (or against
    each other's bodies). keep="ends" stores only the first and last CoverageState (for long
    runs of many agents); poses and metrics are always kept per step. `bodies`: every agent's
    body (by id) and the rule that keeps them apart after each step (the lab planner's)."""
    if not dt > 0 or not math.isfinite(dt):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if bodies is not None:
        missing = sorted(a.id for a in agents if a.id not in bodies.bodies or a.id not in bodies.uncertainty)
        if missing:
            raise ValueError(f"bodies: no body (or uncertainty) for agents {missing}")
        if len({a.id for a in agents}) != len(agents):
            raise ValueError("bodies: agent ids must be unique")
    limited_steps = 0
    current = list(agents)
    state = coverage_step(scheme, region, current, density)
    poses = [_poses(current)]
    H, Hr, Ha = [state.H], [state.Hr], [state.Ha]
    states, state_steps = [state], [0]
    if on_step is not None:
        on_step(0, steps, state)
    converged = False
    for k in range(1, steps + 1):
        moved, limited = body_step(scheme, region, current, state, dt, bodies)
        limited_steps += limited
        speed = np.linalg.norm(_poses(moved)[:, :2] - poses[-1][:, :2], axis=1) / dt
        turning = np.abs(np.asarray(state.omega, dtype=float))  # zeros in the disk schemes
        current = moved
        state = coverage_step(scheme, region, current, density)
        poses.append(_poses(current))
        H.append(state.H); Hr.append(state.Hr); Ha.append(state.Ha)
        if keep == "all":
            states.append(state); state_steps.append(k)
        if on_step is not None:
            on_step(k, steps, state)
        if float(speed.max(initial=0.0)) < tolerance and float(turning.max(initial=0.0)) < tolerance:
            converged = True
            break
    if keep == "ends" and state_steps[-1] != len(poses) - 1:
        states.append(state); state_steps.append(len(poses) - 1)
    return SimulationResult(
        scheme=scheme, region=region, agents=list(agents), dt=float(dt),
        times=np.arange(len(poses)) * float(dt), poses=np.stack(poses),
        H=np.asarray(H, dtype=float), Hr=np.asarray(Hr, dtype=float), Ha=np.asarray(Ha, dtype=float),
        states=states, state_steps=state_steps, converged=converged, density=density,
        bodies=bodies, steps_limited_by_bodies=limited_steps,
    )


def _poses(agents: Sequence[Agent]) -> np.ndarray:
    return np.array([[a.position[0], a.position[1], a.heading] for a in agents], dtype=float).reshape(-1, 3)
