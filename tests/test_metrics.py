"""Metrics (8): H_r = 100 H / ∫_Ω φ and H_a = 100 H / Σ|S_i^g|."""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.coverage.types import Agent
from common.coverage.density import UNIFORM, gaussian_mixture, uniform
from common.coverage.laws import coverage_step
from common.coverage.metrics import area_efficiency, coverage_ratio, sensed_area
from common.coverage.patterns import ellipse
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region

REGION = make_region(CHAPTER_REGION_VERTICES)


def test_coverage_ratio_uses_the_density_mass_of_the_region():
    assert coverage_ratio(0.8514 / 2, REGION, UNIFORM) == pytest.approx(50.0)
    assert coverage_ratio(0.8514, REGION, uniform(2.0)) == pytest.approx(50.0)
    bump = gaussian_mixture([((0.0, 0.0), 0.2, 1.0)])
    total = bump.mass(REGION.polygon)
    assert coverage_ratio(total / 4, REGION, bump) == pytest.approx(25.0)


def test_area_efficiency_uses_guaranteed_disks_for_awgv():
    agents = [Agent("a", (0, 0), sensing_radius=0.3, uncertainty=0.05), Agent("b", (0.2, 0), sensing_radius=0.2)]
    assert sensed_area(agents[0], "awgv") == pytest.approx(math.pi * 0.25**2)
    assert sensed_area(agents[0], "power") == pytest.approx(math.pi * 0.3**2)
    total = math.pi * (0.25**2 + 0.2**2)
    assert area_efficiency(total / 2, agents, "awgv") == pytest.approx(50.0)
    assert area_efficiency(1.0, [], "awgv") == 0.0


def test_area_efficiency_anisotropic_uses_the_pattern_area():
    agent = Agent("e", (0, 0), pattern=ellipse(0.3, 0.1))
    assert sensed_area(agent, "anisotropic") == pytest.approx(math.pi * 0.03, rel=1e-9)


@pytest.mark.parametrize("scheme", ["power", "awgv"])
def test_state_metrics_are_consistent(scheme):
    rng = np.random.default_rng(8)
    agents = [Agent(f"a{k}", tuple(rng.uniform(-0.35, 0.35, 2)), sensing_radius=float(rng.uniform(0.12, 0.25)),
                    uncertainty=float(rng.uniform(0, 0.03))) for k in range(8)]
    for density in (UNIFORM, gaussian_mixture([((0.1, 0.2), 0.2, 1.0)], base=0.1)):
        s = coverage_step(scheme, REGION, agents, density)
        assert s.H == pytest.approx(s.cell_mass.sum(), abs=1e-14)
        assert s.Hr == pytest.approx(100 * s.H / density.mass(REGION.polygon), rel=1e-6)
        assert s.Ha == pytest.approx(100 * s.H / sum(sensed_area(a, scheme) for a in agents))
        assert 0 < s.Hr <= 100 + 1e-9
    # isolated agents wholly inside Ω: H_a = 100 %
    lone = [Agent("a", (-0.2, -0.1), sensing_radius=0.15, uncertainty=0.02), Agent("b", (0.2, 0.2), sensing_radius=0.1)]
    assert coverage_step(scheme, REGION, lone).Ha == pytest.approx(100.0, abs=1e-9)
