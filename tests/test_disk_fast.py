"""The disk engine's fast paths against its reference paths: what the planner publishes from
vertex arrays (no shapely geometry for star-shaped cells) equals polygon_rings of the
shapely cells, coordinate for coordinate."""
from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, example, given, settings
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
    _check_dense_against_flat(agents, scheme)


def _team(x0: float, y0: float, radii) -> list[Agent]:
    """a0 at (x0, y0), a1..a4 and a6.. at the origin, a5 at (0.25, 0): hypothesis' shrunk teams."""
    pos = [(x0, y0)] + [(0.0, 0.0)] * 4 + [(0.25, 0.0)] + [(0.0, 0.0)] * (len(radii) - 6)
    return [Agent(f"a{k}", p, sensing_radius=R) for k, (p, R) in enumerate(zip(pos, radii))]


def test_dense_envelope_gives_the_flat_pieces_where_its_extra_cuts_cluster():
    """Teams found by hypothesis (seed 12): a0 1.9e-13 m off the line of a5 and four agents
    coincident at the origin.  a0's power lines against them are near-parallel with w ≈ 0 near
    ψ = ±π/2 (they cross far outside its disk), so the dense path's unpruned crossings fall
    within a few 1e-12 rad of each other and of the even angle π/2; dropping each sub-1e-12
    sliver once left a 1.2e-12 rad gap that split a piece (owners differed) or moved a piece's
    end by 1.05e-12 / 1.5e-12 rad.  The last team (seed 102, 400 examples): a1 1e-12 m off the
    line of a0 and seven coincident agents, slivers spanning 8.9e-13 rad before ψ = π, so two
    pieces' ends within 1e-12 rad but a8's mass 1.06e-13 m² short.  Slivers above a few ulps
    send the dense path to the flat one."""
    y = 1.93118743232078e-13
    last = [Agent("a0", (0.0, -0.125), sensing_radius=0.3359375), Agent("a1", (1e-12, 0.25), sensing_radius=0.1875)]
    last += [Agent(f"a{k}", (0.0, 0.0), sensing_radius=0.25) for k in range(2, 8)]
    last += [Agent("a8", (0.0, 0.0), sensing_radius=0.34375)]
    for team in (_team(0.0625, -y, [0.25, 0.25, 0.25, 0.25, 0.234375, 0.25, 0.25, 0.25, 0.25, 0.21875]),
                 _team(0.0625, y, [0.25, 0.25, 0.25, 0.25, 0.234375, 0.125]),
                 _team(0.125, y, [0.25, 0.25, 0.25, 0.25, 0.1875, 0.1875]), last):
        _check_dense_against_flat(team, "power")


def _check_dense_against_flat(agents, scheme):
    """The dense and the flat envelope of the agents' cells: the same pieces, masses and laws."""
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
    # what the dense envelope hands on: its (2, P) end table holds psi0 and psi1, and no_lower
    # is said only of pieces without a lower row
    for p in (dense, cells.pieces):
        if p.ends is not None:
            assert p.ends.shape == (2, len(p.owner))
            assert np.array_equal(p.ends[0], p.psi0) and np.array_equal(p.ends[1], p.psi1)
        if p.no_lower:
            assert not (p.lo >= 0).any()
    assert flat.ends is None and not flat.no_lower
    ref = DiskCells(scheme, True, cells.positions, cells.radii, flat, cells.pairs, cells.empty, cells.uncertainty)
    assert np.allclose(cells.masses(UNIFORM), ref.masses(UNIFORM), rtol=0, atol=1e-13)
    assert np.allclose(disk_law(cells, UNIFORM), disk_law(ref, UNIFORM), rtol=0, atol=1e-11)


_NEAR_TWINS = [Agent("a0", (0.0, 1.192092896e-07), sensing_radius=0.25), Agent("a1", (0.0, 0.0), sensing_radius=0.25),
               Agent("a2", (0.0, 0.25), sensing_radius=0.25),
               Agent("a3", (0.002411858899068201, 0.3987264740427531), sensing_radius=0.25),
               Agent("a4", (0.25, 0.0), sensing_radius=0.080078125)]


def _end_tolerance(agents) -> float:
    """How far the two paths' piece ends (rad) may round apart: 1e-12, or more when two distinct
    agents are close.  Their bisector passes d/2 from each, so a row's last-ulp difference moves
    its crossings with the other lines by about eps / (d/2) rad (masses and laws do not feel it)."""
    p = np.array([a.position for a in agents], dtype=float)
    d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    d = d[d > 0]
    return max(1e-12, 1e-15 / d.min()) if d.size else 1e-12


@SETTINGS
@given(disk_team(min_n=1, max_n=16), st.sampled_from(["power", "awgv"]), st.booleans())
@example(_NEAR_TWINS, "power", False)  # a0 1.2e-7 m from a1: ends 3.8e-10 rad apart, masses 7e-18 m²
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
        assert np.allclose(a, b, rtol=1e-12, atol=1e-15), f  # (denormal coordinates round apart)
    for f in ("owner", "hi", "lo"):
        assert np.array_equal(getattr(fast.pieces, f), getattr(ref.pieces, f)), f
    tol = _end_tolerance(agents)
    assert np.abs(fast.pieces.psi0 - ref.pieces.psi0).max(initial=0) <= tol
    assert np.abs(fast.pieces.psi1 - ref.pieces.psi1).max(initial=0) <= tol
    for k in (0, 1):
        assert np.array_equal(fast.pairs[k], ref.pairs[k])
    assert np.array_equal(fast.empty, ref.empty)
    assert np.allclose(fast.masses(UNIFORM), ref.masses(UNIFORM), rtol=0, atol=1e-13)
    assert np.allclose(disk_law(fast, UNIFORM), disk_law(ref, UNIFORM), rtol=0, atol=1e-11)


@SETTINGS
@given(disk_team(min_n=1, max_n=8), st.sampled_from(["power", "awgv"]), st.sampled_from([1.0, 0.2, 0.02]),
       st.booleans())
def test_python_rows_equal_the_numpy_row_tables(agents, scheme, squeeze, twin):
    """_solve_small's plain-Python rows (very small teams) and its (n, m + n) numpy tables give
    bit-identical rows, pieces, pairs and empty cells, and both give up (None) on the same teams.
    squeeze 0.02 empties AWGV cells (|a| ≥ c) and puts agents behind power lines; twin makes
    the first two agents coincide (both must defer to the general path)."""
    from common.coverage.disk.cells import _arrays, _solve_small
    from common.coverage.neighbours import neighbours_of

    agents = [Agent(a.id, (squeeze * a.position[0], squeeze * a.position[1]), sensing_radius=a.sensing_radius,
                    uncertainty=a.uncertainty) for a in agents]
    if twin and len(agents) > 1:
        agents[1] = Agent(agents[1].id, agents[0].position, sensing_radius=agents[1].sensing_radius,
                          uncertainty=agents[1].uncertainty)
    q, R, r = _arrays(agents)
    Rg = R - r if scheme == "awgv" else R
    by_python = _solve_small(scheme, REGION, q, R, r, Rg, Rg.copy(), 8, python=True)
    by_tables = _solve_small(scheme, REGION, q, R, r, Rg, Rg.copy(), 8, python=False)
    assert (by_python is None) == (by_tables is None)
    if twin and len(agents) > 1:
        assert by_python is None
    if by_python is None:
        return
    for f in ("owner", "lower", "alpha", "beta", "gamma", "kind", "other"):
        a, b = getattr(by_python.pieces.constraints, f), getattr(by_tables.pieces.constraints, f)
        assert a.dtype == b.dtype and np.array_equal(a, b), f
    for f in ("owner", "psi0", "psi1", "hi", "lo"):
        assert np.array_equal(getattr(by_python.pieces, f), getattr(by_tables.pieces, f)), f
    for k in (0, 1):
        assert np.array_equal(by_python.pairs[k], by_tables.pairs[k])
    assert np.array_equal(by_python.empty, by_tables.empty)
    # the neighbour lists _python_rows builds on the way are the pairs' adjacency, sorted
    assert by_python.neighbour_lists == neighbours_of(len(agents), by_tables.pairs)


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


@SETTINGS
@given(disk_team(min_n=2, max_n=6))
def test_branch_data_from_the_rows_frames_equals_the_recovered_one(agents):
    """_python_rows leaves each AWGV branch row's frame (ex, c, a, b) on the constraints, and
    _branch_data reads it: the same pieces, ex and c, and a, b, τ, sinh τ within rounding of
    what it recovers from the rows' α, β, γ and the positions without that table."""
    from dataclasses import replace

    from common.coverage.disk import envelope as geo
    from common.coverage.disk.cells import _arrays, _solve_small

    q, R, r = _arrays(agents)
    cells = _solve_small("awgv", REGION, q, R, r, R - r, R - r, 8, python=True)
    if cells is None:  # coincident agents: the general path's rules, no Python rows
        d = np.hypot(*(q[:, None] - q[None, :]).transpose(2, 0, 1)) + np.eye(len(q))
        assert d.min() < 1e-9
        return
    p = cells.pieces
    assert getattr(p.constraints, "_branch_rows", None) is not None
    bare = geo.PolarPieces(p.owner, p.psi0, p.psi1, p.hi, p.lo, replace(p.constraints))  # (no table)
    assert getattr(bare.constraints, "_branch_rows", None) is None
    fast, ref = geo._branch_data(p, q), geo._branch_data(bare, q)
    assert np.array_equal(fast[0], ref[0])
    for x, y in zip(fast[1:], ref[1:]):
        assert np.allclose(x, y, rtol=1e-12, atol=1e-15)
    assert np.array_equal(fast[1], ref[1]) and np.array_equal(fast[4], ref[4])  # ex, c: the same operations


def _check_branch_vertices(agents) -> int:
    """The AWGV cells' upper-chain vertices on hyperbola pieces against the true branches,
    recomputed here from the agents alone (not from envelope's frames or formulas): the pair's
    branch ‖x − q_j‖ − ‖x − q_i‖ = 2a_ij, a_ij = (r_i + r_j − R_i^g + R_j^g)/2, is
    x = a cosh τ, y = b sinh τ about the centre (q_i + q_j)/2 (x towards q_i, b² = c² − a²).
    The piece's τ span comes from where its end rays (ψ0, ψ1 from q_i) meet the branch, and
    its vertices at τ_k = τ0 + k Δτ/s (s splits, Δτ/s ≤ 0.08) must be: on convex pieces
    (a > 0) the branch points P(τ_k), k < s; on concave ones (a < 0) P(τ0), then for k ≥ 1 the
    meeting point of the tangents at τ_(k−1) and τ_k, P(τ_(k−1)) + tanh(h) T(τ_(k−1)) (Cramer's
    rule in closed form), and by a plain 2x2 solve where the tangents turn enough.  Every
    vertex must also lie on the cell's side of the branch (never inside the neighbour's cell),
    and the star rings pieces_to_rings publishes must be exactly these vertices.
    Returns the number of concave pieces checked."""
    from common.coverage.disk import envelope as geo
    from common.coverage.disk.cells import disk_cells

    cells = disk_cells("awgv", REGION, agents)
    p, q = cells.pieces, cells.positions
    R = np.array([a.sensing_radius for a in agents])
    r = np.array([a.uncertainty for a in agents])
    Rg = R - r
    assert np.array_equal(q, np.array([a.position for a in agents]))
    if len(p.owner) == 0:  # every cell empty (e.g. coincident agents): no vertex (the callers' rule too)
        assert all(ring == [] for ring in geo.pieces_to_rings(p, q, len(agents)))
        return 0
    which, verts, _, samples = geo._upper_vertices(p, q, geo.TWO_PI / 64)[:4]
    for i, ring in enumerate(geo.pieces_to_rings(p, q, len(agents))):
        if isinstance(ring, tuple):  # a published star ring: the vertices checked below, as they are
            assert np.array_equal(ring[0], verts[p.owner[which] == i]), i
    start = np.cumsum(samples) - samples
    kind = p.constraints.kind[p.hi]
    concave_count = 0
    for piece in np.flatnonzero(kind == geo.HYPERBOLA):
        i, j = int(p.owner[piece]), int(p.constraints.other[p.hi[piece]])
        a = 0.5 * (r[i] + r[j] - Rg[i] + Rg[j])
        d = q[i] - q[j]
        c = 0.5 * np.hypot(*d)
        b = np.sqrt(c * c - a * a)
        centre, ex = 0.5 * (q[i] + q[j]), d / (2 * c)
        ey = np.array([-ex[1], ex[0]])

        def point(tau):
            return centre + np.multiply.outer(a * np.cosh(tau), ex) + np.multiply.outer(b * np.sinh(tau), ey)

        def tangent(tau):
            return np.multiply.outer(a * np.sinh(tau), ex) + np.multiply.outer(b * np.cosh(tau), ey)

        def excess(v):  # ‖v − q_j‖ − ‖v − q_i‖ − 2a: ≥ 0 on i's side
            return np.hypot(*(v - q[j]).T) - np.hypot(*(v - q[i]).T) - 2 * a

        taus = []
        for psi in (p.psi0[piece], p.psi1[piece]):
            u = np.array([np.cos(psi), np.sin(psi)])
            t = 2 * b * b / (2 * a - d @ u)  # ‖d + t u‖ = t + 2a solved for t
            end = q[i] + t * u
            assert t > 0 and abs(excess(end[None])[0]) <= 1e-9, (piece, t)
            taus.append(np.arcsinh((end - centre) @ ey / b))
        tau0, tau1 = taus
        concave = a < 0
        v = verts[start[piece]:start[piece] + samples[piece]]
        assert (which[start[piece]:start[piece] + samples[piece]] == piece).all()
        s = len(v) - 1 if concave else len(v)
        assert s >= 1 and abs(tau1 - tau0) / s <= 0.08 * (1 + 1e-9), (piece, tau0, tau1, s)
        grid = tau0 + (tau1 - tau0) * np.arange(s + 1) / s
        assert np.abs(v[0] - point(grid[0])).max() <= 1e-9, piece
        assert (excess(v) >= -1e-9).all(), (piece, excess(v).min())
        if not concave:
            assert np.abs(v - point(grid[:-1])).max() <= 1e-9, piece
            continue
        concave_count += 1
        P0, P1, T0, T1 = point(grid[:-1]), point(grid[1:]), tangent(grid[:-1]), tangent(grid[1:])
        # Cramer's rule for P0 + u T0 = P1 + w T1 with its cross products in closed form (the
        # branch's identities: (P1 − P0) × T1 = −2ab sinh² h, T0 × T1 = −ab sinh 2h, h = Δτ/2s)
        # gives u = tanh h: the meet P0 + tanh(h) T0, well conditioned however flat the branch.
        h = 0.5 * (grid[1:] - grid[:-1])
        err = np.abs(v[1:] - (P0 + np.tanh(h)[:, None] * T0)).max()
        assert err <= 1e-9, (piece, err)
        # And the plain 2x2 solve, where it means something.  It is ill-conditioned for nearly
        # parallel tangents: rounding of ~1e-16 m in where each line lies (P0, P1 within 1 m of
        # the origin) moves their meet by ~1e-16 / sin θ along them, θ the angle between them.
        # θ is not Δτ: on a nearly straight branch (|a| ≪ b) the tangent turns by ~(|a|/b) Δτ
        # (seed 36: a = −2 mm, b = 0.16 m, Δτ = 6.4e-9, sin θ = 8e-11, the solve 3.9e-7 m off
        # the vertex, which is the meet to 1e-16 m in float64 and in long double; seed 5: a of
        # 1e-17 m, parallel tangents in floating point, a singular matrix).  So 1e-9 m plus 10x
        # that rounding, ~1e-9 m where the tangents turn by 1e-3 or more, and only where
        # sin θ ≥ 1e-9 (the bound there ≤ 2e-6 m; below it the closed form above checks alone).
        sin_theta = np.abs(T0[:, 0] * T1[:, 1] - T0[:, 1] * T1[:, 0]) / (np.hypot(*T0.T) * np.hypot(*T1.T))
        turns = sin_theta >= 1e-9
        if turns.any():
            M = np.stack([T0[turns], -T1[turns]], axis=-1)               # P0 + u T0 = P1 + w T1
            uw = np.linalg.solve(M, (P1[turns] - P0[turns])[..., None])[..., 0]
            meet = P0[turns] + uw[:, :1] * T0[turns]
            err = np.abs(v[1:][turns] - meet).max(axis=1)
            bound = 1e-9 + 1e-15 / sin_theta[turns]
            assert (err <= bound).all(), (piece, err.max(), sin_theta[turns][np.argmax(err / bound)])
    return concave_count


@SETTINGS
@given(disk_team(min_n=2, max_n=10), st.sampled_from([0.0, 1.0, 4.0]))
def test_branch_ring_vertices_are_the_true_branchs_chords_and_tangent_meets(agents, grow):
    """Every published ring / polygon vertex on an AWGV branch piece, checked against the true
    hyperbola independently of envelope's closed forms (see _check_branch_vertices): the
    rings and polygons both come from _upper_vertices, so the fast-path tests above cannot see
    a wrong vertex.  A piece of i's cell on j's branch is concave when a_ij < 0, i.e.
    R_i > R_j + 2 r_i: `grow` scales the uncertainties (capped at R/2) from 0 (every pair
    has a concave side) to large (mostly convex); `target` steers hypothesis towards teams
    with many concave pieces."""
    from hypothesis import assume, event, target

    # the branch of two coincident foci is no hyperbola (the engine's coincident-agent rules
    # have their own tests): distinct agents only, at least 1 mm apart
    pts = np.array([a.position for a in agents])
    assume(np.min(np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
                  + np.eye(len(agents))) > 1e-3)
    agents = [Agent(a.id, a.position, sensing_radius=a.sensing_radius,
                    uncertainty=min(grow * a.uncertainty, 0.5 * a.sensing_radius)) for a in agents]
    concave = _check_branch_vertices(agents)
    event("concave branch pieces" if concave else "no concave branch piece")
    target(float(concave), label="concave branch pieces")


def test_branch_ring_vertices_on_seeded_awgv_teams_include_concave_pieces():
    """_check_branch_vertices on fixed random AWGV teams (n = 3..20, r_i up to R_i/4: concave
    pieces need R_i > R_j + 2 r_i), asserting that concave pieces do occur, so the
    tangent-meet check is never vacuous."""
    rng = np.random.default_rng(20261217)
    concave = 0
    for n in (3, 3, 3, 3, 5, 5, 8, 8, 12, 20):
        pos = rng.uniform(-0.45, 0.45, (n, 2))
        R = rng.uniform(0.08, 0.35, n)
        r = R * rng.uniform(0.0, 0.25, n)
        agents = [Agent(f"a{k}", (float(x), float(y)), sensing_radius=float(R[k]), uncertainty=float(r[k]))
                  for k, (x, y) in enumerate(pos)]
        agents = [a for a in agents if REGION.signed_distance(a.position) > 0.01]  # inside Ω
        concave += _check_branch_vertices(agents)
    assert concave >= 20, concave


def test_branch_ring_vertices_on_a_nearly_straight_concave_branch():
    """The team hypothesis found (seed 36): a3's concave piece on a0's branch (a = −2 mm,
    b = 0.16 m: nearly straight) spans Δτ = 6.4e-9, so its two tangents differ by 8e-11 rad
    and the reference's plain 2x2 solve lands 3.9e-7 m off their meet; the vertex is the meet
    (to 1e-16 m, against the closed form in long double) and passes the bound scaled by 1/sin θ."""
    agents = [Agent("a0", (-0.40258814110093183, 0.2974764740427531), sensing_radius=0.33203125),
              Agent("a1", (0.0, 0.0), sensing_radius=0.25),
              Agent("a2", (0.002411858899068201, 0.3987264740427531), sensing_radius=0.25),
              Agent("a3", (-0.5, 0.0), sensing_radius=0.3359375)]
    assert _check_branch_vertices(agents) >= 1


def test_branch_ring_vertices_where_the_tangents_are_parallel_in_floating_point():
    """The team hypothesis found (seed 5): a0 and a3's radii differ by one ulp, so their branch
    has a ≈ 1e-17 m (a straight line in all but name) and a concave side whose consecutive
    tangents are parallel in floating point: the plain 2x2 solve raised LinAlgError (singular
    matrix).  The vertices are checked against the closed-form meet (and the cell's side)."""
    agents = [Agent("a0", (0.125, 0.0), sensing_radius=0.08),
              Agent("a1", (0.0, 0.0), sensing_radius=0.09375),
              Agent("a2", (0.002411858899068201, 0.3987264740427531), sensing_radius=0.25),
              Agent("a3", (0.0, 0.0625), sensing_radius=0.08000000000000002)]
    assert _check_branch_vertices(agents) >= 1


def _exact_sinh_minus_x(x: float) -> float:
    """sinh x − x of the float x to ~40 digits (decimal Taylor sum, exact in x)."""
    from decimal import Decimal, localcontext

    with localcontext() as ctx:
        ctx.prec = 60
        X = Decimal(x)
        term, total, k = X * X * X / 6, Decimal(0), 3
        while abs(term) > Decimal(10) ** -50 * abs(total) or total == 0:
            total += term
            term = term * X * X / ((k + 1) * (k + 2))
            k += 2
        return float(total)


def test_sinh_minus_x_is_within_its_error_bound_of_the_exact_value():
    """envelope._sinh_minus_x (the branch flux's ∫sinh²) against sinh x − x summed exactly:
    within 6e-16 relative (rounding: a few ulps) where it takes the series (|x| < 0.5, through the sizes the branch
    pieces have, and at the switch, where the old series through x⁹ was off by 5.8e-10) and
    within 1e-14 on the direct form above (the cancellation bound, ~24 ulps); odd in x; the
    caller's sinh x gives the same values."""
    from common.coverage.disk import envelope as geo

    rng = np.random.default_rng(3)
    x = np.concatenate((np.geomspace(1e-8, 0.4999999, 400), [0.4999999999999999, 0.5, 0.5000000000000001],
                        rng.uniform(0.0, 0.5, 400), rng.uniform(0.5, 4.0, 200)))
    x = np.concatenate((x, -x))
    got = geo._sinh_minus_x(x)
    assert np.array_equal(geo._sinh_minus_x(x, np.sinh(x)), got)
    exact = np.array([_exact_sinh_minus_x(float(v)) for v in x])
    rel = np.abs(got - exact) / np.abs(exact)
    small = np.abs(x) < 0.5
    assert rel[small].max() <= 6e-16, rel[small].max()
    assert rel[~small].max() <= 1e-14, rel[~small].max()
    short = geo._sinh_minus_x(x[small])  # the all-short path (no direct form)
    assert np.array_equal(short, got[small])
    assert np.array_equal(geo._sinh_minus_x(-x), -got)
