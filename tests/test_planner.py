"""Trajectory planner: common arrival, separation, limits, determinism."""

import numpy as np
import pytest

from agent.core.planner import PlanRequest, min_pairwise_distance, plan


def crossing_request(**overrides) -> PlanRequest:
    # Four vehicles swapping corners of a square: straight lines all meet in the middle.
    starts = np.array([[-20.0, 0.0, 20.0], [20.0, 0.0, 20.0], [-20.0, 0.0, 30.0], [20.0, 0.0, 30]])
    ends = starts[[1, 0, 3, 2]] + np.array([0.0, 60.0, 0.0])
    args = dict(
        starts_enu_m=starts, ends_enu_m=ends, t_f_s=15.0, min_separation_m=8.0, max_speed_m_s=7.0
    )
    args.update(overrides)
    return PlanRequest(**args)


def test_straight_lines_would_collide_so_the_test_means_something():
    req = crossing_request()
    lines = [
        lambda t, s=s, e=e: s + (e - s) * (t / req.t_f_s)[:, None]
        for s, e in zip(req.starts_enu_m, req.ends_enu_m, strict=True)
    ]
    t = np.linspace(0, req.t_f_s, 301)
    pos = [line(t) for line in lines]
    assert np.linalg.norm(pos[0] - pos[1], axis=1).min() < 1.0


def test_plan_separates_crossing_vehicles_and_keeps_end_points_and_one_seed_one_plan():
    req = crossing_request(seed=3)
    result = plan(req)
    assert result.converged, result.message
    assert result.min_separation_m >= req.min_separation_m
    pts = result.control_points_enu_m
    assert np.allclose(pts[:, 0], req.starts_enu_m)
    assert np.allclose(pts[:, -1], req.ends_enu_m)
    curves = result.curves(req.t_f_s)
    dense = np.linspace(0, req.t_f_s, 3001)
    assert min_pairwise_distance(curves, dense).distance_m >= req.min_separation_m
    speed = max(np.linalg.norm(c.velocity(dense), axis=1).max() for c in curves)
    assert speed <= req.max_speed_m_s * 1.01
    # Determinism: the same seed plans the same control points, bit for bit.
    assert np.array_equal(plan(crossing_request(seed=3)).control_points_enu_m, pts)


def test_start_at_rest_means_zero_initial_velocity():
    req = crossing_request(start_at_rest=True, max_speed_m_s=10.0)
    result = plan(req)
    for curve in result.curves(req.t_f_s):
        assert np.allclose(curve.velocity(0.0), 0.0)


def test_infeasible_speed_limit_is_reported_not_hidden():
    # Two vehicles of the crossing (they still have to keep apart): 72 m in 15 s needs at least
    # 4.8 m/s on average, so a 2 m/s limit cannot be met. (All four take SLSQP ten times longer
    # to give up, for the same answer; degree 4 curves, a third of the default 7's time, too:
    # not converged, 5.6 m/s at the fastest instead of 5.7.)
    two = crossing_request().starts_enu_m[:2], crossing_request().ends_enu_m[:2]
    req = crossing_request(starts_enu_m=two[0], ends_enu_m=two[1], max_speed_m_s=2.0, degree=4)
    result = plan(req)
    assert not result.converged or result.max_speed_m_s > req.max_speed_m_s * 1.01


@pytest.mark.parametrize("degree", [2, 1])
def test_degree_too_low_is_rejected(degree):
    with pytest.raises(ValueError, match="degree"):
        plan(crossing_request(degree=degree))


def test_envelope_at_the_highest_pace_holds_the_descent_the_optimiser_would_exceed():
    # Two pairs swap corners and descend 12 m: 1.12 m/s at pace 1.4 on a straight line, but
    # separating the pairs makes an unconstrained plan dip faster than PX4 descends.
    from protocol.envelope import Envelope

    ends = np.array([[20.0, 60.0, 8.0], [-20.0, 60.0, 8.0], [20.0, 60.0, 18.0],
                     [-20.0, 60.0, 18.0]])
    wide = plan(crossing_request(ends_enu_m=ends, pace=1.4,
                                 envelope=Envelope(20.0, 20.0, 20.0, 20.0, 20.0)))
    assert max(p.speed_down_m_s for p in wide.peaks) > 1.3  # the test means something
    sih = plan(crossing_request(ends_enu_m=ends, pace=1.4))
    assert sih.converged and sih.min_separation_m >= 8.0
    for p in sih.peaks:
        assert p.pace == 1.4
        assert p.speed_down_m_s <= 1.2 * 1.01 and p.speed_up_m_s <= 2.5 * 1.01
        assert p.speed_h_m_s <= 8.5 * 1.01
        assert p.accel_h_m_s2 <= 3.0 * 1.01 and p.accel_v_m_s2 <= 2.0 * 1.01

