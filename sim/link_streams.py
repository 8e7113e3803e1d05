"""Telemetry of one simulated vehicle as PX4 streams it: which messages at which default
rates on each link, and one function per message giving its field values; mixed into
`sim.link.Endpoint` (which holds `vehicle`, `home`, `_t_s` and `_noise`)."""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mav

from protocol.frames import Geodetic, px4_local_to_geodetic
from sim.link_frames import framer
from sim.link_host import LinkHost
from sim.vehicle import Mode

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
    | mav.MAV_SYS_STATUS_PREARM_CHECK
)
_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
# HEARTBEAT base_mode bits per mode, as PX4 sets them for a multicopter: auto modes have
# AUTO | GUIDED | STABILIZE, manual ones MANUAL_INPUT (+ STABILIZE), offboard position,
# velocity, acceleration or attitude control STABILIZE only.
_AUTO_FLAGS = (mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
               | mav.MAV_MODE_FLAG_STABILIZE_ENABLED)  # fmt: skip
_MANUAL_FLAGS = mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
_MODE_FLAGS = {
    Mode.TAKEOFF: _AUTO_FLAGS, Mode.HOLD: _AUTO_FLAGS, Mode.MISSION: _AUTO_FLAGS,
    Mode.RTL: _AUTO_FLAGS, Mode.LAND: _AUTO_FLAGS, Mode.MANUAL: _MANUAL_FLAGS,
    Mode.STABILIZED: _MANUAL_FLAGS, Mode.ALTCTL: _MANUAL_FLAGS, Mode.POSCTL: _MANUAL_FLAGS,
    Mode.ACRO: mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    Mode.OFFBOARD: mav.MAV_MODE_FLAG_STABILIZE_ENABLED,
    Mode.ORBIT: mav.MAV_MODE_FLAG_STABILIZE_ENABLED,
}  # fmt: skip
_PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0, official

# What PX4 SITL streams by default, Hz of simulation time, for the messages simulated here.
# px4-rc.mavlink (ROMFS/px4fmu_common/init.d-posix) starts the API/offboard link (UDP
# 14540 + k) with `mavlink start ... -m onboard` and the GCS link (14550) in the default
# "normal" mode, then raises LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE and
# ATTITUDE_QUATERNION to 50 Hz on the GCS link (`mavlink stream -r 50 -s ...`).
# mavlink_main.cpp: HEARTBEAT at 1 Hz on every link (Mavlink::task_main), the rest from the
# mode's table in configure_streams_to_default (streams_mode_onboard / streams_mode_normal).
# GPS_RAW_INT is "unlimited" on onboard links: every GPS sample, and SITL's simulated GPS
# (sensor_gps_sim, SensorGpsSim::init) samples at 8 Hz. MISSION_CURRENT comes from the
# mission manager (1 Hz, and at once on a change), not from the stream tables.
# The recorded reference (px4-reference/) holds no per-message rates on these links.
STREAMS = (
    "HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION", "GPS_RAW_INT", "HOME_POSITION",
    "BATTERY_STATUS", "VFR_HUD", "MISSION_CURRENT",
)  # fmt: skip
OFFBOARD_RATES_HZ = dict(zip(STREAMS, (1, 5, 5, 30, 50, 100, 50, 8, 0.5, 0.5, 10, 1), strict=True))
GCS_RATES_HZ = dict(zip(STREAMS, (1, 1, 1, 50, 50, 50, 50, 5, 0.5, 0.5, 4, 1), strict=True))
# What SET_MESSAGE_INTERVAL with interval 0 restores on each link: PX4's "default rate" is the
# link mode's table, not what px4-rc.mavlink's `mavlink stream -r 50` set at boot
# (mavlink_receiver.cpp MavlinkReceiver::set_message_interval: interval 0 → rate -2;
# mavlink_main.cpp Mavlink::check_requested_subscriptions → configure_streams_to_default(name)).
# The onboard link had no such boot-time change; the GCS link gets streams_mode_normal's.
OFFBOARD_DEFAULT_HZ = OFFBOARD_RATES_HZ
GCS_DEFAULT_HZ = GCS_RATES_HZ | {"LOCAL_POSITION_NED": 1, "GLOBAL_POSITION_INT": 5,
                                 "ATTITUDE": 15, "ATTITUDE_QUATERNION": 10}  # fmt: skip
_MSG_IDS = {getattr(mav, f"MAVLINK_MSG_ID_{name}"): name for name in STREAMS}
FRAMERS = {name: framer(name) for name in STREAMS}


class Streams(LinkHost):
    """The streams: `_v_<message name in lower case>()` → the message's field values, in
    pymavlink's `*_encode` argument order (packed by `FRAMERS`, or encoded on request)."""

    def _bind_streams(self) -> None:
        """Look the value functions up once (called by the endpoint's constructor)."""
        self._values = {name: getattr(self, "_v_" + name.lower()) for name in STREAMS}
        self._geodetic_at: tuple[tuple[float, float, float], Geodetic] | None = None
        # this tick's payloads, by stream name (_stream_parts)
        self._stream_payloads: dict[str, tuple[int, bytes, bytes]] = {}

    def _stream_values(self, name: str) -> tuple[Any, ...]:
        return self._values[name]()

    def _stream(self, name: str, enc: Any) -> Any:
        """Stream `name` as a pymavlink message (for REQUEST_MESSAGE)."""
        return getattr(enc, name.lower() + "_encode")(*self._stream_values(name))

    def _stream_parts(self, name: str) -> tuple[int, bytes, bytes]:
        """Stream `name`'s payload as `sim.link_frames.assemble` takes it, packed once per
        tick (`_stream_payloads`, emptied by `send_due`): both links send most streams in
        the same tick, with the same values."""
        parts = self._stream_payloads.get(name)
        if parts is None:
            parts = self._stream_payloads[name] = FRAMERS[name].parts(self._values[name]())
        return parts

    def _boot_ms(self) -> int:
        return int(self._t_s * 1000) & 0xFFFFFFFF

    def _v_heartbeat(self) -> tuple[Any, ...]:
        """base_mode and system_status as PX4's HEARTBEAT stream derives them from its
        vehicle_control_mode and vehicle_status (HEARTBEAT.hpp, control_mode.cpp)."""
        v = self.vehicle
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _MODE_FLAGS.get(v.mode, 0)
        if v.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            status = mav.MAV_STATE_CRITICAL if getattr(v, "failsafe", False) else (
                mav.MAV_STATE_ACTIVE
            )
        else:
            status = mav.MAV_STATE_STANDBY
        if v.killed:
            status = mav.MAV_STATE_FLIGHT_TERMINATION
        return (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, v.custom_mode, status, 3)

    def _v_sys_status(self) -> tuple[Any, ...]:
        health = _SENSORS
        if any(h <= 0.0 for h in self.vehicle.env.rotor_health):
            health &= ~(mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_PREARM_CHECK)
        remaining = self._battery_remaining()
        return (_SENSORS, _SENSORS, health, 200, int(self._battery_mv()), -1, remaining,
                0, 0, 0, 0, 0, 0)  # fmt: skip

    def _battery_remaining(self) -> int:
        return max(5, 100 - int(self._t_s / 36.0))  # about an hour of flight

    def _battery_mv(self) -> float:
        return 16800.0 - 16.0 * (100 - self._battery_remaining())

    def _v_battery_status(self) -> tuple[Any, ...]:
        cells = [int(self._battery_mv())] + [0xFFFF] * 9
        return (0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells, 1000,
                -1, -1, self._battery_remaining())  # fmt: skip

    def _v_extended_sys_state(self) -> tuple[Any, ...]:
        return (mav.MAV_VTOL_STATE_UNDEFINED, self.vehicle.landed_state)

    def _reported_pos(self) -> tuple[float, float, float]:
        p = self.vehicle.state.pos_ned_m
        n = self._noise
        return (p[0] + n[0], p[1] + n[1], p[2] + n[2])

    def _v_local_position_ned(self) -> tuple[Any, ...]:
        s = self.vehicle.state
        return (self._boot_ms(), *self._reported_pos(), *s.vel_ned_m_s)

    def geodetic(self) -> Geodetic:
        """The reported position as latitude, longitude, altitude (computed once per
        position: several streams on two links send it in the same tick)."""
        pos = self._reported_pos()
        if self._geodetic_at is None or self._geodetic_at[0] != pos:
            self._geodetic_at = (pos, px4_local_to_geodetic(pos, self.home))
        return self._geodetic_at[1]

    def _v_global_position_int(self) -> tuple[Any, ...]:
        s = self.vehicle.state
        g = self.geodetic()
        hdg = int(round(math.degrees(s.yaw_rad) * 100)) % 36000
        vn, ve, vd = s.vel_ned_m_s
        return (
            self._boot_ms(), int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
            int(round(g.alt_m * 1000)), int(round((g.alt_m - self.home.alt_m) * 1000)),
            int(vn * 100), int(ve * 100), int(vd * 100), hdg,
        )  # fmt: skip

    def _v_gps_raw_int(self) -> tuple[Any, ...]:
        s = self.vehicle.state
        g = self.geodetic()
        vn, ve, _ = s.vel_ned_m_s
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000
        return (
            int(self._t_s * 1e6), mav.GPS_FIX_TYPE_3D_FIX, int(round(g.lat_deg * 1e7)),
            int(round(g.lon_deg * 1e7)), int(round(g.alt_m * 1000)), 80, 120,
            int(math.hypot(vn, ve) * 100), cog, 12, int(round(g.alt_m * 1000)),
            int(300 + 1000 * self.gps_noise_m), int(500 + 1000 * self.gps_noise_m), 200, 0,
        )  # fmt: skip

    def _v_home_position(self) -> tuple[Any, ...]:
        h = self.home
        return (
            int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), int(round(h.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self._t_s * 1e6),
        )  # fmt: skip

    def _v_attitude(self) -> tuple[Any, ...]:
        s = self.vehicle.state
        return (self._boot_ms(), *s.euler_rad(), *s.omega_frd_rad_s)

    def _v_attitude_quaternion(self) -> tuple[Any, ...]:
        s = self.vehicle.state
        return (self._boot_ms(), *s.q, *s.omega_frd_rad_s)

    def _v_vfr_hud(self) -> tuple[Any, ...]:
        s = self.vehicle.state
        vn, ve, vd = s.vel_ned_m_s
        alt = self.home.alt_m - s.pos_ned_m[2]
        hdg = int(round(math.degrees(s.yaw_rad))) % 360
        thr = int(100 * sum(s.rotor_rad_s) / (4 * self.vehicle.model_params.rotor_speed_max_rad_s))
        return (math.hypot(vn, ve), math.hypot(vn, ve), hdg, thr, alt, -vd)

    def _autopilot_version(self, enc: Any) -> Any:
        sysid = self.vehicle.sysid
        return enc.autopilot_version_encode(
            _CAPABILITIES, _PX4_VERSION, _PX4_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0x26AC, 0x0011, 0x4350460000000000 + sysid,
        )  # fmt: skip
