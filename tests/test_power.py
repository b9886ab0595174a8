"""Power-diagram cells (5) and r-limited cells P_i^R against independent references."""
from __future__ import annotations

import itertools

import numpy as np
import shapely
from hypothesis import HealthCheck, given, settings

from common.coverage.disk.cells import disk_cells, neighbour_pairs, power_cells, power_r_limited_cells
from common.coverage.types import Agent
from common.coverage.density import UNIFORM, gaussian_mixture
from common.coverage.disk.envelope import disk_polygon
from tests.disk_reference import (
    REGION,
    disk_team,
    exact_power_cell,
    grid_points,
    mismatches_away_from_boundary,
    power_limited_owner,
    power_owner,
)

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(disk_team(min_n=1, max_n=9, uncertainty=False))
def test_power_cells_tile_the_region(agents):
    cells = power_cells(REGION, agents)
    assert all(c.is_valid for c in cells)
    # 1e-7 m²: an agent exactly on an edge line sees that line moved 1 nm outwards (cells.py)
    assert abs(sum(c.area for c in cells) - REGION.area) < 1e-7
    for a, b in itertools.combinations(cells, 2):
        assert a.intersection(b).area < 1e-7
    assert abs(shapely.union_all(cells).area - REGION.area) < 1e-7


@SETTINGS
@given(disk_team(min_n=2, max_n=8, uncertainty=False))
def test_power_cells_equal_halfplane_clipping(agents):
    """Each P_i equals Ω clipped by all n−1 power half-planes (corners are exact)."""
    cells = power_cells(REGION, agents)
    for i, cell in enumerate(cells):
        ref = exact_power_cell(REGION, agents, i)
        assert cell.symmetric_difference(ref).area < 1e-7, i


@SETTINGS
@given(disk_team(min_n=2, max_n=8, uncertainty=False))
def test_r_limited_cells_agree_with_brute_force_grid(agents):
    pts = grid_points(REGION, 0.02)
    cells = power_r_limited_cells(REGION, agents)
    owner = power_limited_owner(pts, agents)
    # arcs are inscribed polygons with 64 vertices per turn: sagitta ≤ R (1 − cos(π/64)) < 0.5 mm
    assert mismatches_away_from_boundary(cells, owner, pts, tol=5e-4) == 0
    full_owner = power_owner(pts, agents)
    assert mismatches_away_from_boundary(power_cells(REGION, agents), full_owner, pts, tol=1e-9) == 0


@SETTINGS
@given(disk_team(min_n=2, max_n=8, uncertainty=False))
def test_cell_mass_is_exact(agents):
    """Masses from the arc quadrature equal shapely areas of P_i ∩ (4096-gon), which are
    within πR²(2π/4096)²/6 below the exact areas; H is the area of Ω ∩ ∪S_i."""
    mass = disk_cells("power", REGION, agents).masses(UNIFORM)
    for i, a in enumerate(agents):
        ref = exact_power_cell(REGION, agents, i).intersection(disk_polygon(a.position, a.sensing_radius, 4096))
        slack = np.pi * a.sensing_radius**2 * (2 * np.pi / 4096) ** 2 / 6 + 1e-12
        assert ref.area - 1e-12 <= mass[i] <= ref.area + slack
    union = shapely.union_all([disk_polygon(a.position, a.sensing_radius, 4096) for a in agents])
    assert abs(mass.sum() - union.intersection(REGION.polygon).area) < 1e-6


@settings(max_examples=8, deadline=None)
@given(disk_team(min_n=2, max_n=6, uncertainty=False))
def test_cell_mass_with_gaussian_density(agents):
    """φ-weighted masses agree with Density.mass (adaptive triangle quadrature) on P_i ∩ 512-gon,
    within φ_max times the polygon's missing area."""
    bump = gaussian_mixture([((0.1, -0.1), 0.15, 2.0)], base=0.3)
    mass = disk_cells("power", REGION, agents).masses(bump)
    for i, a in enumerate(agents):
        ref = exact_power_cell(REGION, agents, i).intersection(disk_polygon(a.position, a.sensing_radius, 512))
        slack = 2.3 * np.pi * a.sensing_radius**2 * (2 * np.pi / 512) ** 2 / 6 + 1e-9
        assert abs(mass[i] - bump.mass(ref)) <= slack


def test_equal_radii_give_the_voronoi_diagram():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.4, 0.4, (7, 2))
    agents = [Agent(f"a{k}", tuple(p), sensing_radius=0.2) for k, p in enumerate(pts)]
    cells = power_cells(REGION, agents)
    vor = shapely.voronoi_polygons(shapely.MultiPoint(pts), extend_to=REGION.polygon)
    for g in shapely.get_parts(vor):
        g = g.intersection(REGION.polygon)
        k = [i for i, p in enumerate(pts) if g.contains(shapely.Point(p))][0]
        assert cells[k].symmetric_difference(g).area < 1e-10


def test_neighbour_pairs_match_all_pairs():
    rng = np.random.default_rng(5)
    for n, spread in ((60, 1.0), (300, 3.0)):
        pts = rng.uniform(0, spread, (n, 2))
        reach = rng.uniform(0.02, 0.15, n)
        reach[:3] = 2.0  # a few agents with a huge reach are paired directly
        i, j = neighbour_pairs(pts, reach)
        got = set(zip(i.tolist(), j.tolist()))
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        want = {(a, b) for a in range(n) for b in range(a + 1, n) if d[a, b] < reach[a] + reach[b]}
        assert got == want
