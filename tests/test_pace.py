"""The pace schedule and the closed-form propagation against fine numerical integration."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.pace import PaceSchedule, propagate

rates = st.floats(0.2, 2.0)


@st.composite
def schedules(draw):
    times = sorted(set(draw(st.lists(st.floats(0.5, 20.0), max_size=4))))
    steps = tuple((t, draw(rates)) for t in times)
    ramp = draw(st.none() | st.floats(0.05, 3.0))
    return PaceSchedule(draw(rates), steps, ramp)


def test_steps_without_ramp_are_steps():
    pace = PaceSchedule(1.0, ((11.58, 1.4),))
    assert pace.rate(11.57) == 1.0 and pace.rate(11.58) == 1.4 and pace.rate(-3.0) == 1.0
    assert math.isclose(pace.integral(0.0, 20.0), 11.58 + 1.4 * (20.0 - 11.58))


def test_ramp_is_rate_limited_and_reaches_the_new_level():
    pace = PaceSchedule(1.0, ((10.0, 1.4),), ramp_per_s2=0.5)
    assert pace.rate(10.0) == 1.0
    assert math.isclose(pace.rate(10.4), 1.2)
    assert pace.rate(10.8) == 1.4 and pace.rate(30.0) == 1.4
    assert math.isclose(pace.accel(10.2), 0.5) and pace.accel(11.0) == 0.0


def test_ramp_interrupted_by_the_next_step_turns_from_where_it_got():
    pace = PaceSchedule(1.0, ((10.0, 2.0), (10.5, 1.0)), ramp_per_s2=1.0)
    assert math.isclose(pace.rate(10.5), 1.5)
    assert math.isclose(pace.rate(10.75), 1.25)
    assert pace.rate(11.5) == 1.0


@settings(max_examples=60, deadline=None)
@given(schedules(), st.floats(0.0, 25.0), st.floats(0.0, 25.0))
def test_integral_matches_quadrature(pace, t0, t1):
    from scipy.integrate import quad  # here, not at collection: 0.4 s of CPU in every worker

    knots = [k for k in pace.knots if min(t0, t1) < k < max(t0, t1)]
    ref, _ = quad(pace.rate, t0, t1, points=knots or None, limit=200, epsabs=1e-11)
    assert math.isclose(pace.integral(t0, t1), ref, rel_tol=1e-8, abs_tol=1e-8)


@settings(max_examples=40, deadline=None)
@given(
    schedules(),
    st.floats(1.0, 8.0),
    st.floats(-5.0, 5.0),
    st.floats(-2.0, 3.0),
    st.floats(-2.0, 2.0),
    st.floats(0.0, 5.0),
    st.floats(0.1, 20.0),
)
def test_exact_propagation_matches_fine_numerical_integration(pace, b, x0, v0, u, t0, span):
    from scipy.integrate import solve_ivp

    t1 = t0 + span
    x, v = propagate(pace, b, x0, v0, t0, t1, u)
    # Integrate segment by segment so the solver never straddles a pace discontinuity.
    cuts = [t0] + [k for k in pace.knots if t0 < k < t1] + [t1]
    y = np.array([x0, v0])
    for a, c in zip(cuts[:-1], cuts[1:], strict=True):
        sol = solve_ivp(
            lambda t, s: [s[1], -b * (s[1] - pace.rate(t)) + u],
            (a, c), y, method="DOP853", rtol=1e-11, atol=1e-12,
        )
        y = sol.y[:, -1]
    assert math.isclose(x, y[0], abs_tol=1e-7) and math.isclose(v, y[1], abs_tol=1e-7)


@settings(max_examples=40, deadline=None)
@given(schedules(), st.floats(1.0, 8.0), st.floats(0.0, 10.0), st.floats(0.0, 10.0),
       st.floats(0.0, 10.0))
def test_propagation_composes(pace, b, t0, d1, d2):
    """Propagating in two hops equals one hop: estimates do not depend on the tick times."""
    once = propagate(pace, b, 0.3, 1.1, t0, t0 + d1 + d2)
    mid = propagate(pace, b, 0.3, 1.1, t0, t0 + d1)
    twice = propagate(pace, b, *mid, t0 + d1, t0 + d1 + d2)
    assert np.allclose(once, twice, atol=1e-9)


def test_an_estimate_at_the_desired_pace_just_follows_it():
    pace = PaceSchedule(1.0, ((11.58, 1.4),))
    x, v = propagate(pace, 4.82, 0.0, 1.0, 0.0, 11.0)
    assert math.isclose(x, 11.0) and math.isclose(v, 1.0)


def test_propagate_within_one_segment_is_the_segment_step_bit_for_bit():
    """propagate's one-segment case is `_segment_step` written out (the coordination step
    calls it four times a tick): the same floats, on flat and ramped segments, with and
    without the coupling term, from a zero interval to one ending on the next knot."""
    from agent.core.pace import _segment_step

    rng = np.random.default_rng(11)
    pace = PaceSchedule(1.0, ((2.0, 1.4), (6.0, 0.8)), ramp_per_s2=0.3)
    knots = pace.knots
    checked = 0
    for _ in range(400):
        t0 = float(rng.uniform(-1.0, 10.0))
        seg = pace._seg(t0)
        after = [k for k in knots if k > t0]
        end = after[0] if after else t0 + 5.0
        t1 = end if rng.random() < 0.2 else (t0 if rng.random() < 0.1 else
                                               float(rng.uniform(t0, end)))  # fmt: skip
        b, u = float(rng.uniform(0.5, 5.0)), float(rng.choice([0.0, rng.normal()]))
        x0, v0 = float(rng.normal()), float(rng.normal())
        want = _segment_step(x0, v0, seg.rate_at(t0) + u / b, seg.slope, b, t1 - t0)
        assert propagate(pace, b, x0, v0, t0, t1, u) == want, (t0, t1, b, u)
        checked += seg.slope != 0.0
    assert checked > 50  # ramped segments among them
