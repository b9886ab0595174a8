"""Region Ω: its edge half-planes, Ω ⊖ disk(r) against shapely's own inward buffer, the
nearest allowed point, and the per-margin memory of shrunk regions."""
from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from common.coverage.region import CHAPTER_REGION_VERTICES, make_region

REGION = make_region(CHAPTER_REGION_VERTICES)


def test_halfplanes_describe_the_region_and_are_read_only():
    normals, offsets = REGION.halfplanes
    assert normals.shape == (len(REGION.vertices), 2)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # every vertex lies on its own edge line and its predecessor's, and inside the rest
    slack = offsets[None, :] - REGION.vertices @ normals.T
    assert (slack > -1e-12).all()
    assert np.allclose(np.diag(slack), 0.0, atol=1e-12)
    with pytest.raises(ValueError):
        normals[0, 0] = 1.0


@settings(max_examples=40, deadline=None)
@given(st.floats(0.001, 0.3))
def test_shrunk_is_the_inward_buffer(margin):
    exact = REGION.shrunk(margin)
    buffered = REGION.polygon.buffer(-margin, join_style="mitre")
    assert exact.symmetric_difference(buffered).area < 1e-10
    assert REGION.shrunk(margin) is exact  # remembered: the planner asks every period


def test_shrunk_beyond_the_inradius_is_empty():
    assert REGION.shrunk(0.0) is REGION.polygon
    assert REGION.shrunk(2.0).is_empty
    assert REGION.nearest_point((0.0, 0.0), 2.0) is None


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.0, 0.2))
def test_nearest_point_is_the_point_itself_or_on_the_shrunk_boundary(x, y, margin):
    allowed = REGION.shrunk(margin)
    p = shapely.Point(x, y)
    got = REGION.nearest_point((x, y), margin)
    if allowed.covers(p):
        assert tuple(got) == (x, y)
    else:
        assert allowed.distance(shapely.Point(got)) < 1e-12
        assert np.hypot(got[0] - x, got[1] - y) == pytest.approx(allowed.distance(p), abs=1e-9)


@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
def test_signed_distance_matches_shapely(x, y):
    p = shapely.Point(x, y)
    d = REGION.polygon.exterior.distance(p)
    expected = d if REGION.polygon.covers(p) else -d
    assert REGION.signed_distance((x, y)) == pytest.approx(expected, abs=1e-12)


def test_mass_is_the_density_integral_and_is_remembered():
    from common.coverage.density import from_callable, uniform

    calls = []

    def phi(xy):
        calls.append(len(xy))
        return 1.0 + xy[:, 0] ** 2

    density = from_callable(phi)
    total = REGION.mass(density)
    assert total == pytest.approx(density.mass(REGION.polygon), rel=1e-12)
    seen = len(calls)
    assert REGION.mass(density) == total and len(calls) == seen  # no second quadrature
    assert REGION.mass(uniform(2.0)) == pytest.approx(2.0 * REGION.area)
