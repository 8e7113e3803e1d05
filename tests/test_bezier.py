"""Bezier curves: end-point interpolation and derivatives against finite differences."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agent.core.bezier import Bezier

points = st.integers(1, 9).flatmap(
    lambda m: arrays(float, (m + 1, 3), elements=st.floats(-100, 100, allow_nan=False))
)


@settings(max_examples=60, deadline=None)
@given(points, st.floats(1.0, 60.0))
def test_interpolates_first_and_last_control_points(pts, t_f):
    curve = Bezier(pts, t_f)
    assert np.allclose(curve.position(0.0), pts[0])
    assert np.allclose(curve.position(t_f), pts[-1])


@settings(max_examples=60, deadline=None)
@given(points, st.floats(1.0, 60.0), st.floats(0.05, 0.95))
def test_derivatives_match_finite_differences(pts, t_f, frac):
    curve = Bezier(pts, t_f)
    t, h = frac * t_f, 1e-4 * t_f
    fd_vel = (curve.position(t + h) - curve.position(t - h)) / (2 * h)
    fd_acc = (curve.velocity(t + h) - curve.velocity(t - h)) / (2 * h)
    scale = 1.0 + np.abs(pts).max() / t_f**2
    assert np.allclose(curve.velocity(t), fd_vel, atol=1e-5 * scale * t_f)
    assert np.allclose(curve.acceleration(t), fd_acc, atol=1e-5 * scale * t_f)


def test_vectorised_evaluation_has_time_axis_first():
    curve = Bezier(np.array([[0, 0, 0], [1, 2, 3], [4, 4, 4]]), 10.0)
    out = curve.position(np.linspace(0, 10, 7))
    assert out.shape == (7, 3)
    assert np.allclose(out[3], curve.position(5.0))


@settings(max_examples=80, deadline=None)
@given(points, st.floats(1.0, 60.0), st.floats(-0.2, 1.2))
def test_one_time_float_form_equals_the_array_form(pts, t_f, frac):
    """`at` (the per-tick path, plain floats) is the same Bernstein sum as the vectorised
    evaluation, clamped to [0, t_f] the same way."""
    curve = Bezier(pts, t_f)
    t = frac * t_f
    pos, vel, acc = curve.at(t)
    assert all(type(x) is float for x in (*pos, *vel, *acc))
    for mine, theirs in ((pos, curve.position(np.array([t]))[0]),
                         (vel, curve.velocity(np.array([t]))[0]),
                         (acc, curve.acceleration(np.array([t]))[0])):  # fmt: skip
        scale = 1.0 + np.abs(theirs).max()
        assert np.abs(np.subtract(mine, theirs)).max() <= 1e-12 * scale


def test_one_time_float_form_is_for_3d_curves():
    with pytest.raises(ValueError, match="3-D"):
        Bezier(np.array([[0.0, 0.0], [1.0, 2.0]]), 1.0).at(0.5)
