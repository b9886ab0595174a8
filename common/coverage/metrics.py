"""Coverage metrics (8): H_r and H_a, in percent.

H is the φ-weighted covered area ((6), (14), (25)); H_r compares it with the φ-mass of Ω,
H_a with the total sensed area of the agents (guaranteed disks for AWGV; for φ ≢ 1 H_a mixes
units and is only indicative, as the chapter notes).
"""
from __future__ import annotations

import math
from typing import Sequence

from common.coverage.density import Density
from common.coverage.region import Region
from common.coverage.types import Agent


def coverage_ratio(H: float, region: Region, density: Density) -> float:
    """H_r = 100 H / ∫_Ω φ (percent). 0 when Ω carries no mass."""
    total = region.mass(density)
    return 100.0 * H / total if total > 0 else 0.0


def sensed_area(agent: Agent, scheme: str) -> float:
    """|S_i^g| (m²): πR_i² (power), π(R_i − r_i)² (AWGV), the pattern's area (anisotropic)."""
    if scheme == "anisotropic":
        pattern = agent.pattern
        if pattern is not None:
            area = getattr(pattern, "area", None)
            return float(area) if area is not None else float(pattern.placed((0.0, 0.0), 0.0).area)
        return math.pi * agent.sensing_radius**2
    radius = agent.sensing_radius - (agent.uncertainty if scheme == "awgv" else 0.0)
    return math.pi * max(radius, 0.0) ** 2


def area_efficiency(H: float, agents: Sequence[Agent], scheme: str) -> float:
    """H_a = 100 H / Σ_i |S_i^g| (percent; |S_i| when there is no uncertainty). 0 with no agents."""
    total = sum(sensed_area(a, scheme) for a in agents)
    return 100.0 * H / total if total > 0 else 0.0


def disk_area_efficiency(H: float, radii: Sequence[float]) -> float:
    """area_efficiency of a disk scheme from the sensed disks' radii ρ_i (m: R_i for power,
    R_i − r_i for AWGV): 100 H / Σ_i π max(ρ_i, 0)², the same sum in the same order, without
    reading the agents again."""
    total = 0   # (sum()'s start and order; a loop: no generator to resume per radius)
    pi = math.pi
    for x in radii:   # (max(x, 0.0) as a test: the same values for the finite radii; no call)
        total += pi * (x ** 2 if x > 0.0 else 0.0)
    return 100.0 * H / total if total > 0 else 0.0
