"""`VehicleFrame`'s precomputed conversions equal the geodetic round trips they replace.

The reference is the module's own chain of functions (PX4's projection, WGS-84 geodetic,
ECEF, the tangent plane), evaluated from scratch on each call as the agent used to do every
tick; the frame must agree with it to a micrometre on random points over ±20 km and
altitudes from −500 m to 3 km, for vehicles whose local origins lie up to 20 km from the
mission origin, at several latitudes (seeded).
"""

from __future__ import annotations

import numpy as np
import pytest

from protocol.frames import (
    Geodetic,
    VehicleFrame,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_enu_m,
    geodetic_to_px4_local,
    ned_to_enu,
    px4_local_to_geodetic,
)

TOL_M = 1e-6
ORIGINS = (
    Geodetic(47.397742, 8.545594, 488.0),  # PX4 SITL's Zürich
    Geodetic(-33.8688, 151.2093, 10.0),
    Geodetic(0.0, -0.0001, 0.0),  # the equator, across the prime meridian
    Geodetic(69.6492, 18.9553, 50.0),  # far north: the ellipsoid and the sphere part most
)


def frames(rng: np.random.Generator):
    for mission_origin in ORIGINS:
        for _ in range(4):
            offset = rng.uniform([-20e3, -20e3, -50.0], [20e3, 20e3, 50.0])
            yield VehicleFrame(mission_origin, enu_to_geodetic(offset, mission_origin))


def points(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform([-20e3, -20e3, -500.0], [20e3, 20e3, 3000.0], size=(n, 3))


def reference_mission_pos(frame: VehicleFrame, ned: np.ndarray) -> np.ndarray:
    return geodetic_to_enu_m(px4_local_to_geodetic(ned, frame.local_origin), frame.mission_origin)


def reference_ned_pos(frame: VehicleFrame, enu: np.ndarray) -> np.ndarray:
    point = enu_to_geodetic(enu, frame.mission_origin)
    return geodetic_to_px4_local(point, frame.local_origin)


def test_positions_equal_the_geodetic_round_trip_over_20_km():
    rng = np.random.default_rng(11)
    worst = 0.0
    for frame in frames(rng):
        for p in points(rng, 50):
            ned = p[[1, 0, 2]] * [1.0, 1.0, -1.0]  # a local NED position of the same size
            got = frame.mission_pos_from_ned(ned)
            worst = max(worst, float(np.max(np.abs(got - reference_mission_pos(frame, ned)))))
            got = frame.ned_pos_from_mission(p)
            worst = max(worst, float(np.max(np.abs(got - reference_ned_pos(frame, p)))))
    assert worst < TOL_M


def test_positions_round_trip_and_origins_map_to_each_other():
    rng = np.random.default_rng(12)
    for frame in frames(rng):
        for p in points(rng, 20):
            back = frame.mission_pos_from_ned(frame.ned_pos_from_mission(p))
            assert np.max(np.abs(back - p)) < TOL_M
        assert np.allclose(frame.ned_pos_from_mission(frame.local_origin_enu_m), 0.0, atol=TOL_M)
        assert np.allclose(frame.mission_pos_from_ned(np.zeros(3)), frame.local_origin_enu_m,
                           atol=TOL_M)  # fmt: skip


def test_vectors_equal_the_axis_swap_and_rotation_and_accept_lists_and_batches():
    rng = np.random.default_rng(13)
    for frame in frames(rng):
        rot = frame._rot  # type: ignore[attr-defined]
        vs = rng.normal(size=(10, 3)) * 10.0
        for v in vs:
            assert np.allclose(frame.mission_vector_from_ned(v), ned_to_enu(v) @ rot.T, atol=1e-12)
            assert np.allclose(frame.ned_vector_from_mission(v), enu_to_ned(v @ rot), atol=1e-12)
            assert np.allclose(frame.ned_vector_from_mission(list(v)),
                               frame.ned_vector_from_mission(v), atol=0.0)  # fmt: skip
        batch = frame.ned_vector_from_mission(vs)
        assert batch.shape == (10, 3)
        assert np.allclose(frame.mission_vector_from_ned(batch), vs, atol=1e-9)


def test_results_are_fresh_float_arrays():
    frame = VehicleFrame(ORIGINS[0], ORIGINS[0])
    a = frame.mission_pos_from_ned([1, 2, 3])
    b = frame.mission_pos_from_ned([1, 2, 3])
    assert a.dtype == float and a.shape == (3,) and a is not b
    a += 1.0
    assert np.allclose(frame.mission_pos_from_ned([1, 2, 3]), b)
    assert frame.mission_pos_from_ned([1.0, 2.0, 3.0]) == pytest.approx(b, abs=0.0)


def test_a_sample_converted_again_gives_the_same_position_and_a_changed_one_a_new_one():
    frame = next(frames(np.random.default_rng(3)))
    fresh = lambda p: VehicleFrame(frame.mission_origin, frame.local_origin).mission_pos_from_ned(p)  # noqa: E731
    pos = np.array([120.0, -40.0, -15.0])
    first = frame.mission_pos_from_ned(pos)
    first[:] = 0.0  # a caller changing its result does not change the next one
    again = frame.mission_pos_from_ned(pos)
    assert again.tolist() == fresh(pos).tolist()
    pos[0] = 121.0  # the same array moved in place is converted anew
    assert frame.mission_pos_from_ned(pos).tolist() == fresh(pos).tolist()


def test_a_position_carried_forward_is_the_exact_map_within_its_step_times_d_over_r():
    """What the agent's loop does every tick: the measured position carried forward by its
    age at the measured velocity, on the exact map's derivative at the local origin instead
    of a second geodetic round trip; within about |v·dt|·d/R of the round trip (d the
    distance from the local origin), and not a rotation's 4.5 mm per 1.5 m."""
    rng = np.random.default_rng(11)
    mission = Geodetic(47.397742, 8.545594, 488.0)
    for _ in range(20):
        local = Geodetic(mission.lat_deg + rng.uniform(-0.01, 0.01),
                         mission.lon_deg + rng.uniform(-0.01, 0.01), 488.0 + rng.uniform(-5, 5))
        frame = VehicleFrame(mission, local)
        for _ in range(50):
            ned = rng.uniform(-20_000.0, 20_000.0, 3) * np.array([1.0, 1.0, 0.01])
            vel = rng.uniform(-15.0, 15.0, 3)
            dt = rng.uniform(0.0, 0.1)
            exact = frame.mission_pos_from_ned(ned + vel * dt)
            got = frame.carried_forward(frame.mission_pos_from_ned(ned), vel, dt)
            step = np.linalg.norm(vel * dt)
            bound = (1.5 * step * np.linalg.norm(ned) + 50.0 * step**2) / 6_371_000.0
            assert np.linalg.norm(got - exact) <= bound
        near = frame.carried_forward(frame.mission_pos_from_ned([300.0, -400.0, -30.0]),
                                     [10.0, 10.0, -1.0], 0.1)
        exact = frame.mission_pos_from_ned([301.0, -399.0, -30.1])
        assert np.linalg.norm(near - exact) < 1e-4  # a mission's scale, 500 m out: < 0.1 mm
