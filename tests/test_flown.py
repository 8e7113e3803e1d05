"""The flight the separation check covers: run-up onto the staging points, the coordinated
flight from the staging offsets, braking after arrival, at rest."""

from pathlib import Path

import numpy as np
import pytest

from agent.core.coordination import vehicle_trajectory
from agent.core.flown import AT_REST, BRAKING, COORDINATED, HOVER, RUN_UP, flown
from protocol.mission import load_mission

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


@pytest.fixture(scope="module")
def paper():
    return load_mission(PAPER)


@pytest.fixture(scope="module")
def fl(paper):
    return flown(paper)


def test_every_vehicle_is_at_its_staging_point_at_t_0_after_a_run_up_from_rest(paper, fl):
    k0 = int(np.argmin(np.abs(fl.t_s)))
    assert fl.t_s[k0] == pytest.approx(0.0, abs=1e-9)
    dt = 1.0 / paper.rate_hz
    for a, i in enumerate(paper.ids):
        staging = vehicle_trajectory(paper, i).position(0.0) + paper.vehicle(i).initial_offset_enu_m
        assert np.allclose(fl.pos_enu_m[a, k0], staging, atol=1e-9)
        ru = fl.run_ups[a]
        assert ru.duration_s > 1.0  # a flying start at 3 m/s² onto ≥ 4.5 m/s
        before = fl.t_s < -ru.duration_s - 1e-9
        assert np.all(fl.phase[a, before] == HOVER)
        assert np.allclose(fl.pos_enu_m[a, before], ru.start_enu_m)
        assert np.all(fl.phase[a, (fl.t_s >= -ru.duration_s + 1e-9) & (fl.t_s < 0)] == RUN_UP)
        # from rest: it covers the run-up at mean speed v0/2
        v0 = vehicle_trajectory(paper, i).velocity(0.0)
        assert ru.distance_m == pytest.approx(0.5 * np.linalg.norm(v0) * ru.duration_s)
        steps = np.linalg.norm(np.diff(fl.pos_enu_m[a, fl.t_s <= 0], axis=0), axis=1)
        assert steps.max() <= np.linalg.norm(v0) * dt * 1.001  # never faster than it arrives


def test_the_staging_offsets_converge_back_into_the_fleet_as_flown(paper, fl):
    """Vehicles 3 and 5 start 6 and 5 m ahead, 4 is 6 m behind: measured against where the
    undisturbed schedule (γ = t until the pace step) puts them, the lead shrinks within seconds."""
    for a, i in enumerate(paper.ids):
        traj = vehicle_trajectory(paper, i)
        lead_0 = paper.vehicle(i).initial_offset_enu_m[1]

        def lead(t, a=a, traj=traj):
            k = int(np.argmin(np.abs(fl.t_s - t)))
            return fl.pos_enu_m[a, k, 1] - traj.position(fl.t_s[k])[1]

        assert lead(0.0) == pytest.approx(lead_0)
        if lead_0:
            assert abs(lead(1.0)) > 0.3 * abs(lead_0)  # not a jump: it is flown
        assert abs(lead(8.0)) < 1.0
        assert np.all(fl.phase[a, (fl.t_s >= 0) & (fl.t_s < fl.arrival_s[a])] == COORDINATED)


def test_fleet_arrives_together_then_brakes_along_the_tangent_to_rest(paper, fl):
    assert np.all(np.isfinite(fl.arrival_s))
    assert 18.0 <= fl.arrival_s.mean() <= 18.8 and np.ptp(fl.arrival_s) <= 0.1
    env = paper.envelope
    for a, i in enumerate(paper.ids):
        traj = vehicle_trajectory(paper, i)
        end, tangent = traj.position(paper.duration_s), traj.velocity(paper.duration_s)
        br = fl.brakes[a]
        assert np.allclose(br.start_enu_m, end)
        ahead = br.end_enu_m - end
        assert np.allclose(np.cross(ahead, tangent), 0.0, atol=1e-6) and ahead @ tangent > 0
        assert np.hypot(*br.acc_enu_m_s2[:2]) <= env.max_accel_h_m_s2 + 1e-9
        assert abs(br.acc_enu_m_s2[2]) <= env.max_accel_v_m_s2 + 1e-9
        assert fl.phase[a, -1] == AT_REST and np.allclose(fl.pos_enu_m[a, -1], br.end_enu_m)
        assert np.any(fl.phase[a] == BRAKING)


def test_flown_separation_of_the_paper_mission_is_at_least_9_m(fl):
    c = fl.closest()
    assert 9.0 <= c.distance_m < 12.0
    for _, lo, hi in fl.windows():
        assert fl.closest(lo, hi).distance_m >= c.distance_m


def test_a_mission_whose_coordination_diverges_is_refused_in_one_line_without_warnings():
    # A random mission of the vectorised core's tests whose law overflows when flown: the
    # separation check must neither print figures of that flight nor overflow warnings.
    import warnings

    from test_fleetcore import random_mission

    from protocol.errors import ConfigError

    mission = random_mission(np.random.default_rng(25))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ConfigError, match="the coordination diverges when flown") as err:
            flown(mission)
    assert "\n" not in str(err.value) and "vehicle 1's γ̇ overflows" in str(err.value)
