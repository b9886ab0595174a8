"""Sensing patterns: shapes, placement by pose (eq. 20), boundary parametrisations, level sets."""
from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from common.coverage.patterns import PatternError, disk, ellipse, pattern_from_spec, polygon, rotation
from common.files.specs import DiskPattern, EllipsePattern, PolygonPattern

ARROW = [[0.3, 0.0], [0.0, 0.15], [-0.05, 0.05], [-0.1, 0.1], [-0.1, -0.1], [0.0, -0.15]]  # non-convex


def patterns():
    return [disk(0.25), ellipse(0.3, 0.1), ellipse(0.2, 0.12, (0.08, -0.03)), polygon(ARROW)]


@pytest.mark.parametrize("resolution", [8, 16, 96, 400])
def test_placed_curved_patterns_have_the_exact_area(resolution):
    e = ellipse(0.3, 0.1, (0.1, 0.02), resolution=resolution)
    assert e.placed((1.0, -2.0), 0.7).area == pytest.approx(math.pi * 0.03, rel=1e-12)
    assert e.area == pytest.approx(math.pi * 0.03)
    assert disk(0.2, resolution).placed((0, 0)).area == pytest.approx(math.pi * 0.04, rel=1e-12)


def test_max_radius_and_inscribed_radius():
    assert disk(0.3).max_radius == 0.3 and disk(0.3).inscribed_radius == 0.3
    assert ellipse(0.3, 0.1, (0.1, 0.0)).max_radius == pytest.approx(0.4, abs=1e-7)   # a + dx
    assert ellipse(0.3, 0.1).inscribed_radius == pytest.approx(0.1, abs=1e-6)
    p = polygon(ARROW)
    assert p.max_radius == pytest.approx(0.3)
    assert p.inscribed_radius == pytest.approx(0.05 * math.sqrt(2), abs=1e-12)   # the notch vertex (-0.05, 0.05)
    for pat in patterns():
        pts = pat.boundary(2000)
        assert np.linalg.norm(pts, axis=1).max() <= pat.max_radius + 1e-9


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-5, 5), y=st.floats(-5, 5), heading=st.floats(-7, 7), which=st.integers(0, 3))
def test_placed_is_translation_and_rotation_of_body_pattern(x, y, heading, which):
    pat = patterns()[which]
    placed = pat.placed((x, y), heading)
    expected = pat.body_vertices @ rotation(heading).T + np.array([x, y])
    np.testing.assert_allclose(np.asarray(placed.exterior.coords)[:-1], expected, atol=1e-12)
    assert placed.is_valid and placed.area == pytest.approx(pat.body_polygon.area, rel=1e-9)
    assert placed.contains(shapely.Point(x, y))   # the agent senses where it stands


def test_heading_turns_the_long_axis():
    placed = ellipse(0.3, 0.1).placed((1.0, 2.0), math.pi / 2)
    x0, y0, x1, y1 = placed.bounds
    assert (x1 - x0) == pytest.approx(0.2, rel=1e-2) and (y1 - y0) == pytest.approx(0.6, rel=1e-2)


@pytest.mark.parametrize("which", range(4))
def test_boundary_param_normals_speeds_and_orientation(which):
    pat = patterns()[which]
    t = (np.arange(997) + 0.37) / 997
    pts, nrm, spd = pat.boundary_param(t)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    # Points lie on the exact boundary (level 0), the normal points out.
    np.testing.assert_allclose(pat.level(pts), 0.0, atol=1e-9)
    assert (pat.level(pts + 1e-4 * nrm) > 0).all() and (pat.level(pts - 1e-4 * nrm) < 0).all()
    # Speed is |dp/dt| and the tangent is perpendicular to the normal, CCW (normal = tangent turned right).
    h = 1e-7
    tangent = (pat.boundary_param(t + h)[0] - pat.boundary_param(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(np.linalg.norm(tangent, axis=1), spd, rtol=1e-5)
    right = np.stack([tangent[:, 1], -tangent[:, 0]], 1) / spd[:, None]
    np.testing.assert_allclose(right, nrm, atol=1e-5)
    # The knots cover [0, 1) and the perimeter adds up.
    k = pat.knots
    assert k[0] == 0.0 and (np.diff(k) > 0).all() and k[-1] < 1.0


def test_perimeters_from_the_parametrisation():
    def perimeter(pat, m=20000):
        t = (np.arange(m) + 0.5) / m
        return pat.boundary_param(t)[2].sum() / m
    assert perimeter(disk(0.2)) == pytest.approx(2 * math.pi * 0.2, rel=1e-10)
    a, b = 0.3, 0.1
    h = ((a - b) / (a + b)) ** 2
    ramanujan = math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
    assert perimeter(ellipse(a, b, (0.05, 0.0))) == pytest.approx(ramanujan, rel=1e-6)
    p = polygon(ARROW)
    assert perimeter(p) == pytest.approx(p.body_polygon.length, rel=1e-12)


def test_polygon_knots_include_every_vertex():
    p = polygon(ARROW, samples=40)
    pts = p.boundary_param(p.knots)[0]
    for v in p.vertices:
        assert np.min(np.linalg.norm(pts - v, axis=1)) < 1e-12


@settings(max_examples=40, deadline=None)
@given(which=st.integers(0, 3), seed=st.integers(0, 2**31 - 1))
def test_level_sign_matches_the_shape(which, seed):
    pat = patterns()[which]
    fine = shapely.Polygon(pat.boundary(4000))
    pts = np.random.default_rng(seed).uniform(-0.45, 0.45, size=(300, 2))
    near = fine.exterior.distance(shapely.points(pts)) < 1e-4   # too close to tell from the polygonisation
    inside = shapely.contains_xy(fine, pts[:, 0], pts[:, 1])
    level = pat.level(pts)
    assert ((level < 0) == inside)[~near].all()
    np.testing.assert_array_equal(pat.contains(pts)[~near], inside[~near])


def test_polygon_is_reoriented_counter_clockwise():
    p = polygon(ARROW[::-1])
    v = p.vertices
    signed = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    assert signed > 0 and p.area == pytest.approx(shapely.Polygon(ARROW).area)


def test_bad_patterns_are_refused_with_the_field_and_value():
    with pytest.raises(PatternError, match=r"a must be a positive finite number \(m\), got -1.0"):
        ellipse(-1.0, 0.1)
    with pytest.raises(PatternError, match="radius must be a positive finite number"):
        disk(0.0)
    with pytest.raises(PatternError, match=r"offset \[0.2, 0.0\] puts the agent outside"):
        ellipse(0.1, 0.1, (0.2, 0.0))
    # found by test_file_properties: a semi-axis of 1e-300 under an offset was an OverflowError
    with pytest.raises(PatternError, match=r"offset \[0.3, 0.0\] puts the agent outside"):
        ellipse(1e-300, 0.18, (0.3, 0.0))
    with pytest.raises(PatternError, match="agent \\(body origin\\) must lie strictly inside"):
        polygon([[1, 1], [2, 1], [2, 2]])
    with pytest.raises(PatternError, match="do not form a simple polygon"):
        polygon([[-1, -1], [1, 1], [1, -1], [-1, 1]])
    with pytest.raises(PatternError, match="needs at least 3 vertices, got 2"):
        polygon([[0, 1], [1, 0]])
    with pytest.raises(PatternError, match="resolution must be an integer >= 8, got 3"):
        ellipse(0.2, 0.1, resolution=3)


def test_pattern_from_spec():
    assert pattern_from_spec(DiskPattern(radius=0.2)).max_radius == 0.2
    e = pattern_from_spec(EllipsePattern(a=0.3, b=0.1, offset=(0.05, 0.0)))
    assert e.kind == "ellipse" and e.offset == (0.05, 0.0) and e.area == pytest.approx(math.pi * 0.03)
    p = pattern_from_spec(PolygonPattern(vertices=[(0.2, 0.0), (-0.1, 0.1), (-0.1, -0.1)]))
    assert p.kind == "polygon" and p.area == pytest.approx(0.03)


def test_equal_arguments_share_one_pattern_so_caches_stay_warm():
    assert ellipse(0.2, 0.1) is ellipse(0.2, 0.1, [0.0, 0.0])
    assert polygon(ARROW) is polygon([tuple(v) for v in ARROW])
    assert disk(0.3) is disk(0.3)
    assert ellipse(0.2, 0.1) is not ellipse(0.2, 0.1, (0.01, 0.0))
    spec = EllipsePattern(a=0.3, b=0.1, offset=(0.05, 0.0))
    assert pattern_from_spec(spec) is pattern_from_spec(spec)


@pytest.mark.parametrize("pattern", patterns(), ids=repr)
def test_pruning_radii_bound_the_exact_pattern_and_its_polygon(pattern):
    outer, inner = pattern.pruning_radii
    exact = pattern.boundary(4096)
    assert np.linalg.norm(exact, axis=1).max() <= outer + 1e-9
    assert np.linalg.norm(pattern.body_vertices, axis=1).max() <= outer + 1e-12
    assert 0 < inner <= np.linalg.norm(exact, axis=1).min() + 1e-9
    circle = shapely.Point(0.0, 0.0).buffer(inner * (1 - 1e-9), 256)
    assert pattern.body_polygon.covers(circle)
