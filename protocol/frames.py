"""Frames and units: the one module that converts between the mission frame and vehicle frames.

- Mission frame: local ENU (east, north, up) in metres about the mission origin.
- Vehicle frame: PX4 local NED (north, east, down) in metres about the vehicle's own local
  origin (where its estimator started: the spawn point in SITL, power-on point in the field).
- Geodetic: WGS-84 latitude/longitude in degrees, altitude in metres (AMSL).

The mission frame is a true tangent plane: geodetic ↔ mission ENU goes through ECEF (WGS-84),
exact for vehicles kilometres apart. A PX4 vehicle's local NED frame is NOT a tangent plane:
PX4 maps local (x, y) to latitude/longitude with an azimuthal-equidistant projection on a
sphere of radius 6 371 km about its origin, and altitude = origin altitude − z. `VehicleFrame`
uses PX4's projection on the vehicle side and ECEF on the mission side, so positions agree with
what a real PX4 vehicle reports however far it flies (a tangent plane would put it d²/2R too
high: 8 cm at 1 km, 2 m at 5 km). Vectors (velocity, acceleration) only need the axis swap plus
the small rotation between the two tangent planes at the origins.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

_A = 6378137.0  # WGS-84 semi-major axis, m
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)

# ENU ↔ NED swaps north and east and flips the vertical; the matrix is its own inverse.
_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class Geodetic:
    lat_deg: float
    lon_deg: float
    alt_m: float


def enu_to_ned(vec_enu: npt.ArrayLike) -> np.ndarray:
    """(e, n, u) → (n, e, d); works on (3,) and (..., 3) arrays."""
    return np.asarray(vec_enu, dtype=float) @ _ENU_NED.T


def ned_to_enu(vec_ned: npt.ArrayLike) -> np.ndarray:
    """(n, e, d) → (e, n, u); works on (3,) and (..., 3) arrays."""
    return np.asarray(vec_ned, dtype=float) @ _ENU_NED.T


def geodetic_to_ecef_m(point: Geodetic) -> np.ndarray:
    lat, lon = math.radians(point.lat_deg), math.radians(point.lon_deg)
    n = _A / math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
    return np.array(
        [
            (n + point.alt_m) * math.cos(lat) * math.cos(lon),
            (n + point.alt_m) * math.cos(lat) * math.sin(lon),
            (n * (1.0 - _E2) + point.alt_m) * math.sin(lat),
        ]
    )


def ecef_to_geodetic(ecef_m: np.ndarray) -> Geodetic:
    """Bowring's iteration; converges to sub-millimetre in a few steps anywhere near the surface."""
    x, y, z = (float(c) for c in ecef_m)
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - _E2))
    alt = 0.0
    for _ in range(8):
        n = _A / math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
        alt = (
            p / math.cos(lat) - n
            if abs(lat) < math.radians(89.0)
            else z / math.sin(lat) - n * (1.0 - _E2)
        )
        lat = math.atan2(z, p * (1.0 - _E2 * n / (n + alt)))
    return Geodetic(math.degrees(lat), math.degrees(lon), alt)


def _ecef_to_enu_rotation(origin: Geodetic) -> np.ndarray:
    lat, lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    sl, cl, sp, cp = math.sin(lon), math.cos(lon), math.sin(lat), math.cos(lat)
    return np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])


def geodetic_to_enu_m(point: Geodetic, origin: Geodetic) -> np.ndarray:
    """Position of `point` in the local ENU frame about `origin`, metres."""
    delta = geodetic_to_ecef_m(point) - geodetic_to_ecef_m(origin)
    return _ecef_to_enu_rotation(origin) @ delta


def enu_to_geodetic(pos_enu_m: np.ndarray, origin: Geodetic) -> Geodetic:
    """Inverse of `geodetic_to_enu_m`."""
    ecef = geodetic_to_ecef_m(origin) + _ecef_to_enu_rotation(origin).T @ np.asarray(pos_enu_m)
    return ecef_to_geodetic(ecef)


PX4_EARTH_RADIUS_M = 6371000.0  # the sphere of PX4's local ↔ global projection


def px4_local_to_geodetic(pos_ned_m: Sequence[float] | np.ndarray, origin: Geodetic) -> Geodetic:
    """Where PX4 says a vehicle is, given its local NED position about `origin`."""
    x, y, z = (float(c) for c in pos_ned_m)
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    xr, yr = x / PX4_EARTH_RADIUS_M, y / PX4_EARTH_RADIUS_M
    c = math.hypot(xr, yr)
    if c == 0.0:
        return Geodetic(origin.lat_deg, origin.lon_deg, origin.alt_m - z)
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + xr * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(
        yr * sin_c, c * math.cos(lat0) * cos_c - xr * math.sin(lat0) * sin_c
    )
    return Geodetic(math.degrees(lat), math.degrees(lon), origin.alt_m - z)


def geodetic_to_px4_local(point: Geodetic, origin: Geodetic) -> np.ndarray:
    """PX4's local NED position (metres about `origin`) of a geodetic point."""
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    lat, lon = math.radians(point.lat_deg), math.radians(point.lon_deg)
    cos_dlon = math.cos(lon - lon0)
    arg = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_dlon
    c = math.acos(min(max(arg, -1.0), 1.0))
    k = c / math.sin(c) if c != 0.0 else 1.0
    x = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_dlon)
    y = k * math.cos(lat) * math.sin(lon - lon0)
    return np.array([x * PX4_EARTH_RADIUS_M, y * PX4_EARTH_RADIUS_M, origin.alt_m - point.alt_m])


def xyz(v: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Three plain floats of a (3,) array (`tolist`: one C call, whose float64 values are
    floats already) or of any three numbers. Called several times a tick by the agent."""
    if type(v) is _ND and v.dtype is _F8:  # (`is`: an equal dtype not the singleton goes below)
        x, y, z = v.tolist()
        return x, y, z
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v
    return float(x), float(y), float(z)


_F8 = np.dtype(np.float64)
_ND = np.ndarray


@dataclass(frozen=True)
class VehicleFrame:
    """Converts between the mission ENU frame and one vehicle's local NED frame.

    `local_origin` is the geodetic point where the vehicle's local NED frame has its zero
    (PX4 publishes it as the EKF global origin / home at power-on).

    The conversions are the same geodetic round trips as the module's functions
    (`px4_local_to_geodetic` → `geodetic_to_enu_m` and back), but with everything that depends
    only on the two origins computed once here — their sines and cosines, the mission origin
    in ECEF, the ECEF → mission-ENU rotation, the vector rotation — and evaluated on plain
    floats, so a call costs a few microseconds instead of tens of small-array operations. No
    affine map can replace them: PX4's projection keeps altitude on a sphere, so a point d
    away lies d²/2R below any plane (8 cm at 1 km); `tests/test_frames_fast.py` holds these
    to the reference functions on random points over ±20 km.
    """

    mission_origin: Geodetic
    local_origin: Geodetic

    def __post_init__(self) -> None:
        m, o = self.mission_origin, self.local_origin
        offset = geodetic_to_enu_m(o, m)
        r_mission = _ecef_to_enu_rotation(m)
        # Rotation from the vehicle's ENU tangent plane to the mission's ENU tangent plane.
        rot = r_mission @ _ecef_to_enu_rotation(o).T
        lat0, lon0 = math.radians(o.lat_deg), math.radians(o.lon_deg)
        consts = {
            "_offset_enu_m": offset,
            "_rot": rot,
            # NED vector → mission ENU vector, and back (the axis swap folded in), row-major.
            "_vec_to_enu": tuple((rot @ _ENU_NED).ravel().tolist()),
            "_vec_to_ned": tuple((_ENU_NED @ rot.T).ravel().tolist()),
            "_r_mission": tuple(r_mission.ravel().tolist()),
            "_ecef0": tuple(geodetic_to_ecef_m(m).tolist()),
            "_local0": (lat0, lon0, math.sin(lat0), math.cos(lat0), o.alt_m),
        }
        for name, value in consts.items():
            object.__setattr__(self, name, value)
        # The exact map's derivative at the local origin (central differences over ±1 m: its
        # second derivative is ~1/R, so they are exact to ~1e-13): not a rotation, as PX4's
        # sphere and WGS-84 differ in scale (east by 0.3 % at 47°).
        h = 1.0
        cols = [(self.mission_pos_from_ned(d) - self.mission_pos_from_ned(-d)) / (2.0 * h)
                for d in np.eye(3) * h]  # fmt: skip
        object.__setattr__(self, "_carry", tuple(np.column_stack(cols).ravel().tolist()))

    @property
    def local_origin_enu_m(self) -> np.ndarray:
        """Where the vehicle's local origin sits in the mission frame, metres."""
        return np.array(self._offset_enu_m)  # type: ignore[attr-defined]

    def mission_vector_from_ned(self, vec_ned: np.ndarray) -> np.ndarray:
        if _ndim(vec_ned) != 1:
            return ned_to_enu(vec_ned) @ self._rot.T  # type: ignore[attr-defined]
        return _mat3(self._vec_to_enu, xyz(vec_ned))  # type: ignore[attr-defined]

    def ned_vector_from_mission(self, vec_enu: np.ndarray) -> np.ndarray:
        if _ndim(vec_enu) != 1:
            return enu_to_ned(np.asarray(vec_enu, dtype=float) @ self._rot)  # type: ignore[attr-defined]
        return _mat3(self._vec_to_ned, xyz(vec_enu))  # type: ignore[attr-defined]

    def carried_forward(
        self, pos_enu_m: Sequence[float] | np.ndarray, vel_ned_m_s: Sequence[float] | np.ndarray,
        dt_s: float,
    ) -> np.ndarray:  # fmt: skip
        """Mission ENU (m) of `pos_enu_m` moved `dt_s` at the local NED velocity
        `vel_ned_m_s`: pos + J·v·dt, J the derivative of `mission_pos_from_ned` at the local
        origin, where `mission_pos_from_ned(ned + v·dt)` is a second geodetic round trip a
        tick. J at a point d from the origin differs by up to about d/R (the sphere's drop,
        for a step towards or away from the origin), so the two differ by at most about
        |v·dt|·d/R: for 1.5 m, 0.02 mm at 100 m, 0.24 mm at 1 km, 4.7 mm at 20 km, and 7 µm
        for a step across (`tests/test_frames_fast.py`)."""
        e, n_, u = xyz(pos_enu_m)
        a, b, c = xyz(vel_ned_m_s)
        a, b, c = a * dt_s, b * dt_s, c * dt_s
        m = self._carry  # type: ignore[attr-defined]
        return np.array((e + m[0] * a + m[1] * b + m[2] * c, n_ + m[3] * a + m[4] * b + m[5] * c,
                         u + m[6] * a + m[7] * b + m[8] * c))  # fmt: skip

    def mission_pos_from_ned(self, pos_ned_m: Sequence[float] | np.ndarray) -> np.ndarray:
        """Mission ENU (m) of a local NED position: PX4's inverse projection about the local
        origin, then WGS-84 geodetic → ECEF → the mission's tangent plane."""
        x, y, z = xyz(pos_ned_m)
        lat0, lon0, sin_lat0, cos_lat0, alt0 = self._local0  # type: ignore[attr-defined]
        xr, yr = x / PX4_EARTH_RADIUS_M, y / PX4_EARTH_RADIUS_M
        c = math.hypot(xr, yr)
        if c == 0.0:
            lat, lon = lat0, lon0
        else:
            sin_c, cos_c = math.sin(c), math.cos(c)
            lat = math.asin(cos_c * sin_lat0 + xr * sin_c * cos_lat0 / c)
            lon = lon0 + math.atan2(yr * sin_c, c * cos_lat0 * cos_c - xr * sin_lat0 * sin_c)
        alt = alt0 - z
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        n = _A / math.sqrt(1.0 - _E2 * sin_lat * sin_lat)
        x0, y0, z0 = self._ecef0  # type: ignore[attr-defined]
        dx = (n + alt) * cos_lat * math.cos(lon) - x0
        dy = (n + alt) * cos_lat * math.sin(lon) - y0
        dz = (n * (1.0 - _E2) + alt) * sin_lat - z0
        return _mat3(self._r_mission, (dx, dy, dz))  # type: ignore[attr-defined]

    def ned_pos_from_mission(self, pos_enu_m: np.ndarray) -> np.ndarray:
        """Local NED (m) of a mission ENU position: mission tangent plane → ECEF → WGS-84
        geodetic (Bowring's iteration) → PX4's projection about the local origin."""
        e, n_, u = xyz(pos_enu_m)
        r = self._r_mission  # type: ignore[attr-defined]
        x0, y0, z0 = self._ecef0  # type: ignore[attr-defined]
        x = x0 + r[0] * e + r[3] * n_ + r[6] * u
        y = y0 + r[1] * e + r[4] * n_ + r[7] * u
        z = z0 + r[2] * e + r[5] * n_ + r[8] * u
        lat, lon, alt = _ecef_to_geodetic_rad(x, y, z)
        lat0, lon0, sin_lat0, cos_lat0, alt0 = self._local0  # type: ignore[attr-defined]
        sin_lat, cos_lat = math.sin(lat), math.cos(lat)
        cos_dlon = math.cos(lon - lon0)
        arg = sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_dlon
        c = math.acos(min(max(arg, -1.0), 1.0))
        k = c / math.sin(c) if c != 0.0 else 1.0
        north = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_dlon)
        east = k * cos_lat * math.sin(lon - lon0)
        return np.array([north * PX4_EARTH_RADIUS_M, east * PX4_EARTH_RADIUS_M, alt0 - alt])


def _ndim(v: npt.ArrayLike) -> int:
    """`np.ndim`, without its dispatch for the (3,) arrays of the per-tick path."""
    return v.ndim if isinstance(v, np.ndarray) else np.ndim(v)


def _mat3(m: tuple[float, ...], v: tuple[float, float, float]) -> np.ndarray:
    """Row-major 3×3 `m` times `v` (written out, no helper call: several a tick)."""
    a, b, c = v
    return np.array((m[0] * a + m[1] * b + m[2] * c, m[3] * a + m[4] * b + m[5] * c,
                     m[6] * a + m[7] * b + m[8] * c))  # fmt: skip


_POLAR_RAD = math.radians(89.0)
_1_MINUS_E2 = 1.0 - _E2


def _ecef_to_geodetic_rad(x: float, y: float, z: float) -> tuple[float, float, float]:
    """`ecef_to_geodetic` in radians, stopping once the latitude no longer moves (about six
    rounds)."""
    sin, cos, sqrt, atan2 = math.sin, math.cos, math.sqrt, math.atan2  # per tick: locals
    lon = atan2(y, x)
    p = math.hypot(x, y)
    lat = atan2(z, p * _1_MINUS_E2)
    alt = 0.0
    for _ in range(8):
        sin_lat = sin(lat)
        n = _A / sqrt(1.0 - _E2 * sin_lat * sin_lat)
        alt = p / cos(lat) - n if abs(lat) < _POLAR_RAD else z / sin_lat - n * _1_MINUS_E2
        new = atan2(z, p * (1.0 - _E2 * n / (n + alt)))
        if new == lat:
            break
        lat = new
    return lat, lon, alt
