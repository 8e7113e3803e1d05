"""Frame conversions: the single place where mission ENU meets each vehicle's local NED."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.frames import (
    Geodetic,
    VehicleFrame,
    enu_to_geodetic,
    enu_to_ned,
    geodetic_to_enu_m,
    ned_to_enu,
)

ORIGIN = Geodetic(47.397742, 8.545594, 488.0)
coord = st.floats(-3000.0, 3000.0, allow_nan=False)


def test_axis_swap_is_its_own_inverse():
    v = np.array([1.0, 2.0, 3.0])
    assert np.allclose(enu_to_ned(v), [2.0, 1.0, -3.0])
    assert np.allclose(ned_to_enu(enu_to_ned(v)), v)


@settings(max_examples=50, deadline=None)
@given(coord, coord, st.floats(-100.0, 500.0))
def test_geodetic_round_trip_is_submillimetre(e, n, u):
    back = geodetic_to_enu_m(enu_to_geodetic(np.array([e, n, u]), ORIGIN), ORIGIN)
    assert np.allclose(back, [e, n, u], atol=1e-3)


def test_one_degree_of_latitude_is_about_111_km_north():
    north = geodetic_to_enu_m(Geodetic(ORIGIN.lat_deg + 1.0, ORIGIN.lon_deg, ORIGIN.alt_m), ORIGIN)
    assert 110_000 < north[1] < 112_500
    assert abs(north[0]) < 1e-6


@settings(max_examples=50, deadline=None)
@given(coord, coord, coord, coord, st.floats(-50.0, 50.0))
def test_vehicle_frame_maps_points_both_ways(oe, on, pe, pn, pu):
    home = enu_to_geodetic(np.array([oe, on, 2.0]), ORIGIN)
    frame = VehicleFrame(ORIGIN, home)
    p = np.array([pe, pn, pu])
    ned = frame.ned_pos_from_mission(p)
    assert np.allclose(frame.mission_pos_from_ned(ned), p, atol=1e-6)
    # The vehicle's own origin is its local zero.
    assert np.allclose(frame.ned_pos_from_mission(frame.local_origin_enu_m), 0.0, atol=1e-6)
    # Vectors rotate only: a velocity keeps its length.
    v = np.array([3.0, -4.0, 1.0])
    assert np.isclose(np.linalg.norm(frame.ned_vector_from_mission(v)), np.linalg.norm(v))


@settings(max_examples=50, deadline=None)
@given(coord, coord, st.floats(-200.0, 50.0))
def test_px4_projection_round_trip(n, e, d):
    from protocol.frames import geodetic_to_px4_local, px4_local_to_geodetic

    point = px4_local_to_geodetic(np.array([n, e, d]), ORIGIN)
    assert np.allclose(geodetic_to_px4_local(point, ORIGIN), [n, e, d], atol=1e-6)


def test_vehicle_frame_follows_px4_not_a_tangent_plane_far_away():
    """5 km north at the vehicle's own altitude: PX4 keeps the altitude, so in the mission's
    tangent plane the point lies d²/2R ≈ 2 m lower. PX4's sphere differs from WGS-84 by a few
    parts per thousand in scale, so near the origin the two agree to that ratio."""
    frame = VehicleFrame(ORIGIN, ORIGIN)
    far = frame.mission_pos_from_ned(np.array([5000.0, 0.0, 0.0]))
    assert far[2] == pytest.approx(-5000.0**2 / (2 * 6371000.0), abs=0.1)
    assert far[1] == pytest.approx(5000.0, abs=5.0)
    near = frame.mission_pos_from_ned(np.array([30.0, -40.0, -20.0]))
    assert np.allclose(near, [-40.0, 30.0, 20.0], rtol=5e-3, atol=1e-6)
