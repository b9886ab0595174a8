"""The disk engine's fast paths against its reference paths: what the planner publishes from
vertex arrays (no shapely geometry for star-shaped cells) equals polygon_rings of the
shapely cells, coordinate for coordinate."""
from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.coverage.laws import coverage_step
from common.coverage.types import Agent
from common.wire.rings import cells_rings, polygon_rings
from tests.disk_reference import REGION, disk_team

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(disk_team(min_n=1, max_n=10), st.sampled_from(["power", "awgv"]), st.sampled_from([1.0, 0.2]))
def test_published_rings_equal_the_polygons_rings(agents, scheme, squeeze):
    """squeeze 0.2: the team in a 0.2 m square, where many agents lie outside their own power
    cell (cells with a lower chain, sent from vertex arrays when provably simple)."""
    agents = [Agent(a.id, (squeeze * a.position[0], squeeze * a.position[1]), sensing_radius=a.sensing_radius,
                    uncertainty=a.uncertainty) for a in agents]
    fast = coverage_step(scheme, REGION, agents)
    wire = cells_rings(fast.cells)            # vertex arrays; shapely only for non-star cells
    reference = [polygon_rings(c) for c in coverage_step(scheme, REGION, agents).cells]
    assert wire == reference


def test_star_check_sends_the_usual_cells_without_shapely():
    """Spread agents: every cell is one star-shaped ring about its agent, so none is built
    with shapely; an agent outside its own power cell (a lower chain) is, and still matches."""
    agents = [Agent("a", (-0.3, -0.2), sensing_radius=0.2), Agent("b", (0.2, 0.25), sensing_radius=0.22),
              Agent("c", (0.25, -0.3), sensing_radius=0.18)]
    state = coverage_step("power", REGION, agents)
    rings = state.cells.rings()
    assert state.cells._cells is None  # no polygon was built
    assert [len(parts) for parts in rings] == [1, 1, 1]
    # b's power half-plane passes 6.25 cm behind a (slack (d² + R_a² − R_b²)/2d < 0): a's cell
    # is a cap of its disk that misses q_a, with a lower chain; one run whose chains provably do
    # not cross, so it too is sent from the vertex arrays (no shapely), and still matches
    crowded = [Agent("a", (0.0, 0.0), sensing_radius=0.2), Agent("b", (0.1, 0.0), sensing_radius=0.25)]
    state = coverage_step("power", REGION, crowded)
    ring, area = state.cells._star_rings()[0]
    assert abs(ring[:, 0].max() + 0.0625) < 1e-12 and area > 1e-3  # the cap x ≤ −6.25 cm
    assert state.cells.rings()[0][0][2] > 1e-3
    assert state.cells._cells is None  # no polygon was built
    assert cells_rings(state.cells) == [polygon_rings(c) for c in coverage_step("power", REGION, crowded).cells]
    assert np.isfinite(state.u).all()


@SETTINGS
@given(disk_team(min_n=1, max_n=12), st.sampled_from(["power", "awgv"]))
def test_dense_envelope_gives_the_flat_reference_pieces(agents, scheme):
    """polar_envelope's dense small-n path (every crossing cuts, (n, K) tables) and the flat
    reference path (pruned crossings, segment bookkeeping) find the same pieces: same owners
    and rows, corners within 1e-12 rad, so the masses and laws agree to rounding."""
    from common.coverage.density import UNIFORM
    from common.coverage.disk import envelope as geo
    from common.coverage.disk.cells import DiskCells, disk_cells
    from common.coverage.disk.law import disk_law

    cells = disk_cells(scheme, REGION, agents)
    n = len(agents)
    dense = geo.polar_envelope(cells.pieces.constraints, n, 8, dense=True)
    flat = geo.polar_envelope(cells.pieces.constraints, n, 8, dense=False)
    for f in ("owner", "hi", "lo"):
        assert np.array_equal(getattr(dense, f), getattr(flat, f)), f
    assert np.abs(dense.psi0 - flat.psi0).max(initial=0) <= 1e-12
    assert np.abs(dense.psi1 - flat.psi1).max(initial=0) <= 1e-12
    ref = DiskCells(scheme, True, cells.positions, cells.radii, flat, cells.pairs, cells.empty, cells.uncertainty)
    assert np.allclose(cells.masses(UNIFORM), ref.masses(UNIFORM), rtol=0, atol=1e-13)
    assert np.allclose(disk_law(cells, UNIFORM), disk_law(ref, UNIFORM), rtol=0, atol=1e-11)


@SETTINGS
@given(disk_team(min_n=1, max_n=16), st.sampled_from(["power", "awgv"]), st.booleans())
def test_small_team_rows_give_the_general_paths_cells(agents, scheme, crowd):
    """disk_cells' small-team path ((n, m + n) row tables) and the general path (pair lists from
    neighbour_pairs, concatenated and sorted rows) give the same rows in the same order, the
    same pieces, pairs and empty cells, so the masses and laws agree to rounding.  `crowd`
    squeezes the team into a 0.2 m square (many binding pairs, AWGV cells emptied by |a| ≥ c)."""
    from common.coverage.density import UNIFORM
    from common.coverage.disk.cells import disk_cells
    from common.coverage.disk.law import disk_law

    if crowd:
        agents = [Agent(a.id, (0.2 * a.position[0], 0.2 * a.position[1]), sensing_radius=a.sensing_radius,
                        uncertainty=a.uncertainty) for a in agents]
    fast = disk_cells(scheme, REGION, agents)
    ref = disk_cells(scheme, REGION, agents, small=False)
    for f in ("owner", "lower", "kind", "other"):
        assert np.array_equal(getattr(fast.pieces.constraints, f), getattr(ref.pieces.constraints, f)), f
    for f in ("alpha", "beta", "gamma"):
        a, b = getattr(fast.pieces.constraints, f), getattr(ref.pieces.constraints, f)
        assert np.allclose(a, b, rtol=1e-12, atol=0), f
    for f in ("owner", "hi", "lo"):
        assert np.array_equal(getattr(fast.pieces, f), getattr(ref.pieces, f)), f
    assert np.abs(fast.pieces.psi0 - ref.pieces.psi0).max(initial=0) <= 1e-12
    assert np.abs(fast.pieces.psi1 - ref.pieces.psi1).max(initial=0) <= 1e-12
    for k in (0, 1):
        assert np.array_equal(fast.pairs[k], ref.pairs[k])
    assert np.array_equal(fast.empty, ref.empty)
    assert np.allclose(fast.masses(UNIFORM), ref.masses(UNIFORM), rtol=0, atol=1e-13)
    assert np.allclose(disk_law(fast, UNIFORM), disk_law(ref, UNIFORM), rtol=0, atol=1e-11)


@SETTINGS
@given(disk_team(min_n=1, max_n=10), st.sampled_from(["power", "awgv"]))
def test_one_pass_uniform_integrals_equal_the_per_piece_references(agents, scheme):
    """envelope.uniform_integrals (areas, arc and branch fluxes from one evaluation of the
    pieces' ends, one bincount per sum) gives piece_areas summed per agent and the laws that
    branch_flux and the arcs' closed form give piece by piece, and the laws the Gauss
    quadrature gives for the same φ ≡ 1 passed as a non-uniform density."""
    from common.coverage.density import UNIFORM, from_callable
    from common.coverage.disk import envelope as geo
    from common.coverage.disk.cells import disk_cells
    from common.coverage.disk.law import disk_law

    cells = disk_cells(scheme, REGION, agents)
    p, q, n = cells.pieces, cells.positions, len(agents)
    area, flux = geo.uniform_integrals(p, q, n, cells.uncertainty if scheme == "awgv" else None)
    assert np.allclose(area, np.bincount(p.owner, weights=geo.piece_areas(p, q), minlength=n), rtol=0, atol=1e-13)
    kind = p.constraints.kind[p.hi]
    ref = np.zeros((n, 2))
    arcs = np.flatnonzero(kind == geo.DISK)
    R = 1.0 / p.constraints.alpha[p.hi[arcs]]
    np.add.at(ref, p.owner[arcs], R[:, None] * np.stack([np.sin(p.psi1[arcs]) - np.sin(p.psi0[arcs]),
                                                          np.cos(p.psi0[arcs]) - np.cos(p.psi1[arcs])], axis=1))
    if scheme == "awgv":
        other = p.constraints.other[p.hi]
        hyp = np.flatnonzero((kind == geo.HYPERBOLA) & (cells.uncertainty[p.owner] + cells.uncertainty[np.where(
            kind == geo.HYPERBOLA, other, 0)] >= 1e-15))
        if len(hyp):
            ti, tj = geo.branch_flux(p, q, hyp)
            np.add.at(ref, p.owner[hyp], ti)
            np.add.at(ref, other[hyp], -tj)
    assert np.allclose(flux, ref, rtol=0, atol=1e-12)
    assert np.allclose(disk_law(cells, UNIFORM), ref, rtol=0, atol=1e-12)
    quadrature = disk_law(disk_cells(scheme, REGION, agents), from_callable(lambda pts: np.ones(len(pts))))
    assert np.allclose(flux, quadrature, rtol=0, atol=1e-9), np.abs(flux - quadrature).max()
