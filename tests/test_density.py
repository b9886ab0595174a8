"""Density φ: values, masses against analytic integrals, and clear errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st
from shapely import affinity

from common.coverage.density import (
    UNIFORM,
    DensityError,
    density_from_spec,
    from_callable,
    from_grid,
    gaussian_mixture,
    uniform,
)
from common.coverage.region import CHAPTER_REGION_VERTICES, make_region
from common.files.specs import GaussianBump, GaussianDensity, UniformDensity


def gaussian_box_mass(mean, sigma, weight, box):
    """Exact ∫_box w exp(−‖q−μ‖²/(2σ²)) dq via erf (box = x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box
    k = math.sqrt(2.0) * sigma
    fx = math.erf((x1 - mean[0]) / k) - math.erf((x0 - mean[0]) / k)
    fy = math.erf((y1 - mean[1]) / k) - math.erf((y0 - mean[1]) / k)
    return weight * 2 * math.pi * sigma**2 * fx * fy / 4


def test_uniform_mass_is_exact_area_for_any_geometry():
    region = make_region(CHAPTER_REGION_VERTICES)
    assert UNIFORM.mass(region.polygon) == pytest.approx(0.8514, abs=5e-5)
    holed = shapely.box(0, 0, 2, 2).difference(shapely.box(0.5, 0.5, 1.0, 1.0))
    assert UNIFORM.mass(holed) == pytest.approx(3.75, rel=1e-14)
    assert uniform(2.5).mass(holed) == pytest.approx(9.375, rel=1e-14)
    assert UNIFORM.mass(shapely.Polygon()) == 0.0
    assert UNIFORM.mass(None) == 0.0
    assert UNIFORM.is_uniform and not gaussian_mixture([((0, 0), 1.0, 1.0)]).is_uniform
    np.testing.assert_array_equal(UNIFORM(np.zeros((3, 2))), np.ones(3))
    np.testing.assert_allclose(UNIFORM.mass_many([holed, shapely.Polygon(), None]), [3.75, 0.0, 0.0])


@settings(max_examples=40, deadline=None)
@given(
    mx=st.floats(-1, 1), my=st.floats(-1, 1), sigma=st.floats(0.01, 1.0), weight=st.floats(0.1, 5.0),
    x0=st.floats(-1.5, 0.5), y0=st.floats(-1.5, 0.5), w=st.floats(0.05, 2.0), h=st.floats(0.05, 2.0),
)
def test_gaussian_mass_over_boxes_matches_erf(mx, my, sigma, weight, x0, y0, w, h):
    phi = gaussian_mixture([((mx, my), sigma, weight)])
    box = (x0, y0, x0 + w, y0 + h)
    exact = gaussian_box_mass((mx, my), sigma, weight, box)
    peak_scale = weight * 2 * math.pi * sigma**2  # the whole bump: the error budget's natural unit
    assert phi.mass(shapely.box(*box)) == pytest.approx(exact, rel=1e-6, abs=1e-9 * peak_scale)


@settings(max_examples=25, deadline=None)
@given(angle=st.floats(0, math.pi), sigma=st.floats(0.02, 0.5), half=st.floats(0.05, 1.0))
def test_gaussian_mass_is_rotation_invariant_about_its_mean(angle, sigma, half):
    # An isotropic bump over a square centred on its mean: rotating the square changes the
    # triangulation completely but not the integral.
    mean = (0.3, -0.2)
    phi = gaussian_mixture([(mean, sigma, 1.0)])
    square = shapely.box(mean[0] - half, mean[1] - half, mean[0] + half, mean[1] + half)
    exact = gaussian_box_mass(mean, sigma, 1.0, square.bounds)
    rotated = affinity.rotate(square, angle, origin=mean, use_radians=True)
    assert phi.mass(rotated) == pytest.approx(exact, rel=1e-6)


def test_gaussian_mixture_with_base_over_holed_and_multi_polygons():
    bumps = [((0.2, 0.1), 0.05, 2.0), ((-0.3, 0.3), 0.15, 0.5)]
    phi = gaussian_mixture(bumps, base=0.25)
    outer, inner = (-1.0, -1.0, 1.0, 1.0), (0.0, 0.0, 0.4, 0.3)
    holed = shapely.box(*outer).difference(shapely.box(*inner))
    def exact(box):
        area = (box[2] - box[0]) * (box[3] - box[1])
        return 0.25 * area + sum(gaussian_box_mass(m, s, w, box) for m, s, w in bumps)
    assert phi.mass(holed) == pytest.approx(exact(outer) - exact(inner), rel=1e-7)
    multi = shapely.MultiPolygon([shapely.box(*inner), shapely.box(2, 2, 3, 3)])
    assert phi.mass(multi) == pytest.approx(exact(inner) + exact((2, 2, 3, 3)), rel=1e-7)
    # Values: base plus the bumps.
    v = phi(np.array([[0.2, 0.1], [50.0, 50.0]]))
    assert v[0] == pytest.approx(0.25 + 2.0 + 0.5 * math.exp(-(0.5**2 + 0.2**2) / (2 * 0.15**2)))
    assert v[1] == pytest.approx(0.25)


def test_narrow_bump_inside_a_large_cell_is_not_missed():
    # σ is 1/200 of the cell: a Gauss rule on the bare triangulation would miss it entirely.
    phi = gaussian_mixture([((0.123, -0.271), 0.005, 1.0)])
    region = make_region(CHAPTER_REGION_VERTICES)
    assert phi.mass(region.polygon) == pytest.approx(2 * math.pi * 0.005**2, rel=1e-6)


def test_callable_density_mass_and_validation():
    phi = from_callable(lambda xy: 1.0 + xy[:, 0] ** 2)
    # ∫_{[0,1]x[0,2]} 1 + x² = 2 + 2/3
    assert phi.mass(shapely.box(0, 0, 1, 2)) == pytest.approx(2 + 2 / 3, rel=1e-9)
    bad = from_callable(lambda xy: xy[:, 0] - 10.0)
    with pytest.raises(DensityError, match="must be finite and >= 0"):
        bad(np.array([[0.0, 0.0]]))
    wrong_shape = from_callable(lambda xy: np.ones((len(xy), 2)))
    with pytest.raises(DensityError, match="expected shape"):
        wrong_shape(np.zeros((4, 2)))
    with pytest.raises(DensityError, match="expected a function"):
        from_callable(3.0)  # type: ignore[arg-type]


def test_grid_density_is_bilinear_and_exact_on_linear_data():
    xs = np.array([-1.0, -0.2, 0.5, 1.0])
    ys = np.array([-1.0, 0.0, 1.0])
    X, Y = np.meshgrid(xs, ys)
    phi = from_grid(xs, ys, 5.0 + X + 3.0 * Y)  # linear: bilinear interpolation reproduces it
    pts = np.array([[0.1, 0.3], [-0.7, -0.9], [0.99, 0.5]])
    np.testing.assert_allclose(phi(pts), 5.0 + pts[:, 0] + 3.0 * pts[:, 1], atol=1e-12)
    tri = shapely.Polygon([(-0.9, -0.8), (0.8, -0.3), (0.1, 0.9)])
    c = tri.centroid
    assert phi.mass(tri) == pytest.approx(tri.area * (5.0 + c.x + 3.0 * c.y), rel=1e-6)
    # Outside the grid: the nearest edge value (clamped), never extrapolated below zero.
    assert phi(np.array([[5.0, 0.0]]))[0] == pytest.approx(5.0 + 1.0)
    # Grid nodes reproduce the samples exactly.
    V = np.arange(12.0).reshape(3, 4)
    g = from_grid(xs, ys, V)
    np.testing.assert_allclose(g(np.stack([X.ravel(), Y.ravel()], 1)), V.ravel(), atol=1e-12)


def test_grid_density_errors_name_the_field():
    xs, ys = np.array([0.0, 1.0]), np.array([0.0, 1.0, 2.0])
    with pytest.raises(DensityError, match=r"values must have shape \(len\(ys\), len\(xs\)\) = \(3, 2\)"):
        from_grid(xs, ys, np.ones((2, 3)))
    with pytest.raises(DensityError, match="xs must be finite and strictly increasing"):
        from_grid(np.array([0.0, 0.0]), ys, np.ones((3, 2)))
    with pytest.raises(DensityError, match=r"values\[1, 0\] = -1.0"):
        from_grid(xs, ys, np.array([[1.0, 1.0], [-1.0, 1.0], [1.0, 1.0]]))


def test_gaussian_errors_name_the_field_and_value():
    with pytest.raises(DensityError, match=r"bumps\[1\].sigma must be > 0, got -0.1"):
        gaussian_mixture([((0, 0), 0.1, 1.0), ((0, 0), -0.1, 1.0)])
    with pytest.raises(DensityError, match="base must be a finite number >= 0, got -1"):
        gaussian_mixture([((0, 0), 0.1, 1.0)], base=-1)
    with pytest.raises(DensityError, match=r"bumps\[0\] must be \(\(mx, my\), sigma, weight\)"):
        gaussian_mixture([(0.0, 0.1)])  # type: ignore[list-item]
    with pytest.raises(DensityError, match="φ would be 0 everywhere"):
        gaussian_mixture([])


def test_density_from_spec():
    assert density_from_spec(None) is UNIFORM
    assert density_from_spec(UniformDensity()) is UNIFORM
    spec = GaussianDensity(base=0.1, bumps=[GaussianBump(mean=(0.1, 0.2), sigma=0.3, weight=2.0)])
    phi = density_from_spec(spec)
    assert phi(np.array([[0.1, 0.2]]))[0] == pytest.approx(2.1)
    box = (-0.2, -0.3, 0.4, 0.5)
    exact = 0.1 * 0.6 * 0.8 + gaussian_box_mass((0.1, 0.2), 0.3, 2.0, box)
    assert phi.mass(shapely.box(*box)) == pytest.approx(exact, rel=1e-7)


def test_monte_carlo_mass_agrees_with_quadrature():
    rng = np.random.default_rng(7)
    region = make_region(CHAPTER_REGION_VERTICES)
    phi = gaussian_mixture([((0.1, 0.1), 0.1, 3.0), ((-0.3, -0.2), 0.2, 1.0)], base=0.2)
    x0, y0, x1, y1 = region.bounds
    pts = rng.uniform([x0, y0], [x1, y1], size=(400_000, 2))
    inside = shapely.contains_xy(region.polygon, pts[:, 0], pts[:, 1])
    samples = np.where(inside, phi(pts), 0.0) * (x1 - x0) * (y1 - y0)
    estimate, stderr = samples.mean(), samples.std() / math.sqrt(len(samples))
    assert abs(phi.mass(region.polygon) - estimate) < 4 * stderr


def test_mass_many_matches_mass_one_by_one():
    phi = gaussian_mixture([((0.1, 0.1), 0.05, 2.0), ((-0.4, 0.2), 0.3, 1.0)], base=0.1)
    geoms = [
        shapely.box(0, 0, 0.3, 0.2),
        None,
        shapely.Polygon(),
        shapely.box(-1, -1, 1, 1).difference(shapely.box(-0.2, -0.2, 0.2, 0.2)),
        shapely.MultiPolygon([shapely.box(2, 2, 3, 3), shapely.box(0.05, 0.05, 0.15, 0.15)]),
        shapely.GeometryCollection([shapely.box(0, 0, 0.1, 0.1), shapely.LineString([(0, 0), (1, 1)])]),
        shapely.Point(0.0, 0.0).buffer(1e-6),   # tiny next to large ones: its own error budget
    ]
    many = phi.mass_many(geoms)
    one = [phi.mass(g) for g in geoms]
    np.testing.assert_allclose(many, one, rtol=1e-7)
    assert many[1] == 0.0 and many[2] == 0.0
    assert many[6] == pytest.approx(phi(np.array([[0.0, 0.0]]))[0] * geoms[6].area, rel=1e-6)
    np.testing.assert_allclose(UNIFORM.mass_many(geoms), [0 if g is None else g.area for g in geoms])
