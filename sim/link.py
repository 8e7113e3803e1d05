"""MAVLink 2 endpoint of one simulated vehicle: two UDP links like PX4 SITL instance k.

Each link owns a socket bound on the bind address (ephemeral port), a default remote
(offboard link: offboard_base + k; ground-station link: gcs_port), its own sequence numbers
and stream rates, and it replies to whichever address last talked to it. Datagrams that are
not valid MAVLink 2 for this system are counted (`counters`) and dropped; nothing a peer sends
can raise out of `receive`.
"""

from __future__ import annotations

import math
import random
import socket
import struct
from collections import Counter
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav

from protocol.frames import Geodetic, geodetic_to_px4_local, px4_local_to_geodetic
from sim.model import Setpoint
from sim.vehicle import (
    FORCE_MAGIC,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_UNSUPPORTED,
    Mode,
    Vehicle,
)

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
}  # fmt: skip
_PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0, official

# Streams and their default rates (Hz of simulation time) on each link.
STREAMS = (
    "HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION", "GPS_RAW_INT", "HOME_POSITION",
    "BATTERY_STATUS", "VFR_HUD",
)  # fmt: skip
OFFBOARD_RATES_HZ = dict(zip(STREAMS, (1, 1, 5, 30, 10, 20, 20, 2, 0.5, 1, 0), strict=True))
GCS_RATES_HZ = dict(zip(STREAMS, (1, 1, 1, 5, 5, 10, 0, 1, 0.5, 1, 4), strict=True))
_MSG_IDS = {getattr(mav, f"MAVLINK_MSG_ID_{name}"): name for name in STREAMS}


def _valid(msg) -> bool:
    """A message whose CRC pymavlink could check: a known id (the CRC needs the message's
    CRC_EXTRA, so an "UNKNOWN_<id>" is unverified) and not BAD_DATA."""
    return (
        not isinstance(msg, mav.MAVLink_bad_data)
        and msg.get_msgId() in mav.mavlink_map
        and msg.get_type() != "BAD_DATA"
    )


def encode_param(value: float, is_int: bool) -> tuple[float, int]:
    """PX4 puts an INT32 parameter's bytes in the float field (byte-wise encoding)."""
    if is_int:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mav.MAV_PARAM_TYPE_INT32
    return float(value), mav.MAV_PARAM_TYPE_REAL32


def decode_param(value: float, param_type: int) -> float:
    if param_type in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT32):
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


@dataclass
class Link:
    name: str
    sock: socket.socket
    remote: tuple[str, int]
    rates_hz: dict[str, float]
    encoder: mav.MAVLink = field(init=False)
    parser: mav.MAVLink = field(init=False)
    next_due: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.defaults_hz = dict(self.rates_hz)
        self.next_due = {name: 0.0 for name in self.rates_hz}

    def bind_codec(self, sysid: int) -> None:
        self.encoder = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.robust_parsing = True


class Endpoint:
    """MAVLink for one vehicle. `receive` on a datagram, `send_due` every tick."""

    def __init__(
        self,
        vehicle: Vehicle,
        home: Geodetic,
        links: list[Link],
        seed: int = 0,
    ) -> None:
        self.vehicle = vehicle
        self.home = home
        self.links = links
        for link in links:
            link.bind_codec(vehicle.sysid)
        self.counters: Counter[str] = Counter()
        self.outage_until_s = -math.inf
        self.gps_noise_m = 0.0
        self._rng = random.Random(seed * 1000 + vehicle.sysid)
        self._noise = (0.0, 0.0, 0.0)
        self._t_s = 0.0

    # --- output -----------------------------------------------------------------------

    def _send(self, link: Link, msg: mav.MAVLink_message) -> None:
        if self._t_s < self.outage_until_s:
            return
        enc = link.encoder
        data = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256  # PX4 counts every message on a link, sent or not
        try:
            link.sock.sendto(data, link.remote)
            self.counters["tx"] += 1
        except OSError:
            self.counters["tx_errors"] += 1

    def _send_all(self, msg_factory) -> None:
        for link in self.links:
            self._send(link, msg_factory(link.encoder))

    def send_due(self, t_s: float) -> None:
        """Send what is due at time `t_s`: STATUSTEXT, then the streams. The HEARTBEAT is a
        stream like any other (1 Hz): PX4 never sends an extra one on a change."""
        self._t_s = t_s
        v = self.vehicle
        if self.gps_noise_m > 0.0:
            g = self._rng.gauss
            self._noise = (g(0, self.gps_noise_m), g(0, self.gps_noise_m), g(0, self.gps_noise_m))
        else:
            self._noise = (0.0, 0.0, 0.0)
        v.changed = False  # consumed here: a change shows in the next periodic heartbeat
        while v.status:
            st = v.status.popleft()
            text = st.text.encode()[:50]
            self._send_all(lambda enc, st=st, text=text: enc.statustext_encode(st.severity, text))
        for link in self.links:
            for name, rate in link.rates_hz.items():
                if rate <= 0.0 or t_s < link.next_due[name]:
                    continue
                link.next_due[name] = max(link.next_due[name] + 1.0 / rate, t_s)
                self._send(link, self._stream(name, link.encoder))

    def _stream(self, name: str, enc: mav.MAVLink) -> mav.MAVLink_message:
        return getattr(self, "_" + name.lower())(enc)

    def _boot_ms(self) -> int:
        return int(self._t_s * 1000) & 0xFFFFFFFF

    def _heartbeat(self, enc):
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
        return enc.heartbeat_encode(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, v.custom_mode, status
        )

    def _sys_status(self, enc):
        health = _SENSORS
        if any(h <= 0.0 for h in self.vehicle.env.rotor_health):
            health &= ~(mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_PREARM_CHECK)
        remaining = self._battery_remaining()
        return enc.sys_status_encode(
            _SENSORS, _SENSORS, health, 200, int(self._battery_mv()), -1, remaining,
            0, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def _battery_remaining(self) -> int:
        return max(5, 100 - int(self._t_s / 36.0))  # about an hour of flight

    def _battery_mv(self) -> float:
        return 16800.0 - 16.0 * (100 - self._battery_remaining())

    def _battery_status(self, enc):
        cells = [int(self._battery_mv())] + [0xFFFF] * 9
        return enc.battery_status_encode(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells, 1000, -1, -1,
            self._battery_remaining(),
        )  # fmt: skip

    def _extended_sys_state(self, enc):
        landed = self.vehicle.landed_state
        return enc.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, landed)

    def _reported_pos(self) -> tuple[float, float, float]:
        p = self.vehicle.state.pos_ned_m
        n = self._noise
        return (p[0] + n[0], p[1] + n[1], p[2] + n[2])

    def _local_position_ned(self, enc):
        s = self.vehicle.state
        p = self._reported_pos()
        return enc.local_position_ned_encode(self._boot_ms(), *p, *s.vel_ned_m_s)

    def geodetic(self) -> Geodetic:
        return px4_local_to_geodetic(self._reported_pos(), self.home)

    def _global_position_int(self, enc):
        s = self.vehicle.state
        g = self.geodetic()
        hdg = int(round(math.degrees(s.yaw_rad) * 100)) % 36000
        vn, ve, vd = s.vel_ned_m_s
        return enc.global_position_int_encode(
            self._boot_ms(), int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
            int(round(g.alt_m * 1000)), int(round((g.alt_m - self.home.alt_m) * 1000)),
            int(vn * 100), int(ve * 100), int(vd * 100), hdg,
        )  # fmt: skip

    def _gps_raw_int(self, enc):
        s = self.vehicle.state
        g = self.geodetic()
        vn, ve, _ = s.vel_ned_m_s
        cog = int(round(math.degrees(math.atan2(ve, vn)) * 100)) % 36000
        return enc.gps_raw_int_encode(
            int(self._t_s * 1e6), mav.GPS_FIX_TYPE_3D_FIX, int(round(g.lat_deg * 1e7)),
            int(round(g.lon_deg * 1e7)), int(round(g.alt_m * 1000)), 80, 120,
            int(math.hypot(vn, ve) * 100), cog, 12, int(round(g.alt_m * 1000)),
            int(300 + 1000 * self.gps_noise_m), int(500 + 1000 * self.gps_noise_m), 200, 0,
        )  # fmt: skip

    def _home_position(self, enc):
        h = self.home
        return enc.home_position_encode(
            int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), int(round(h.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self._t_s * 1e6),
        )  # fmt: skip

    def _attitude(self, enc):
        s = self.vehicle.state
        return enc.attitude_encode(self._boot_ms(), *s.euler_rad(), *s.omega_frd_rad_s)

    def _attitude_quaternion(self, enc):
        s = self.vehicle.state
        return enc.attitude_quaternion_encode(self._boot_ms(), *s.q, *s.omega_frd_rad_s)

    def _vfr_hud(self, enc):
        s = self.vehicle.state
        vn, ve, vd = s.vel_ned_m_s
        alt = self.home.alt_m - s.pos_ned_m[2]
        hdg = int(round(math.degrees(s.yaw_rad))) % 360
        thr = int(100 * sum(s.rotor_rad_s) / (4 * self.vehicle.model_params.rotor_speed_max_rad_s))
        return enc.vfr_hud_encode(math.hypot(vn, ve), math.hypot(vn, ve), hdg, thr, alt, -vd)

    def _autopilot_version(self, enc):
        sysid = self.vehicle.sysid
        return enc.autopilot_version_encode(
            _CAPABILITIES, _PX4_VERSION, _PX4_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0x26AC, 0x0011, 0x4350460000000000 + sysid,
        )  # fmt: skip

    # --- input ------------------------------------------------------------------------

    def receive(self, link: Link, data: bytes, addr: tuple[str, int], t_s: float) -> None:
        """One datagram from `addr` on `link`. Never raises."""
        self._t_s = t_s
        if t_s < self.outage_until_s:
            self.counters["rx_dropped_outage"] += 1
            return
        parser = link.parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a peer's bytes must never stop the simulator
            msgs = None
        if msgs is None or parser.buf_len() > 0:
            # A torn frame must not swallow the next datagram.
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mav.HEADER_LEN_V1 + 2
            parser.have_prefix_error = False
            self.counters["rx_garbage"] += 1
            msgs = msgs or []
        for msg in msgs:
            if not _valid(msg):
                self.counters["rx_garbage"] += 1
                continue
            if link.remote != addr:
                link.remote = addr  # reply to whoever spoke valid MAVLink last
                self.counters["remote_changes"] += 1
            self.counters["rx"] += 1
            try:
                self._dispatch(link, msg, t_s)
            except Exception:  # noqa: BLE001 - a malformed but CRC-valid message
                self.counters["rx_errors"] += 1

    def _for_us(self, msg) -> bool:
        ok = getattr(msg, "target_system", 0) in (0, self.vehicle.sysid) and getattr(
            msg, "target_component", 0
        ) in (0, 1)
        if not ok:
            self.counters["rx_foreign"] += 1
        return ok

    def _dispatch(self, link: Link, msg, t_s: float) -> None:
        kind = msg.get_type()
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.counters["rx_ignored"] += 1
            return
        handler(self, link, msg, t_s)

    def _ack(self, link: Link, msg, command: int, result: int) -> None:
        self.counters[f"ack_{result}"] += 1
        self._send(
            link,
            link.encoder.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
        )

    def _on_command(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        if msg.get_type() == "COMMAND_INT":
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
            frame = msg.frame
        else:
            params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7]  # fmt: skip
            frame = None
        result = self._command(link, msg.command, params, frame, t_s)
        self._ack(link, msg, msg.command, result)

    def _amsl_m(self, alt_m: float, frame: int | None) -> float | None:
        """A command's altitude as AMSL: COMMAND_LONG and the GLOBAL frames give AMSL, the
        GLOBAL_RELATIVE_ALT frames height above home. None for any other frame."""
        if frame in (None, mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            return alt_m
        if frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return alt_m + self.home.alt_m
        return None

    def _command(self, link: Link, cmd: int, p: list[float], frame: int | None,
                 t_s: float) -> int:  # fmt: skip
        """`frame` is the COMMAND_INT frame, None for COMMAND_LONG."""
        v = self.vehicle
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(p[1])) == FORCE_MAGIC if math.isfinite(p[1]) else False
            if p[0] == 1.0:
                return v.arm(t_s, force)
            if p[0] == 0.0:
                if force and v.in_air:
                    v.kill()
                    return MAV_RESULT_ACCEPTED
                return v.disarm(t_s, force)
            return MAV_RESULT_DENIED
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return MAV_RESULT_DENIED
            main = int(p[1]) if math.isfinite(p[1]) else 0
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            return v.request_mode(Mode.from_main_sub(main, sub), t_s)
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            amsl = self._amsl_m(p[6], frame)
            if amsl is None:
                return MAV_RESULT_DENIED
            return v.takeoff(t_s, amsl - self.home.alt_m if math.isfinite(amsl) else math.nan)
        if cmd == mav.MAV_CMD_NAV_LAND:
            return v.land(t_s)
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return v.return_to_launch(t_s)
        if cmd == mav.MAV_CMD_DO_FLIGHTTERMINATION:
            if p[0] > 0.5 and v.armed:
                v.kill()
                return MAV_RESULT_ACCEPTED
            return MAV_RESULT_DENIED
        if cmd == mav.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, frame, t_s)
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, p[0], p[1])
        if cmd in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = int(p[0]) if cmd == mav.MAV_CMD_REQUEST_MESSAGE and math.isfinite(p[0]) else (
                mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            )
            if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._send(link, self._autopilot_version(link.encoder))
                return MAV_RESULT_ACCEPTED
            if msg_id in _MSG_IDS:
                self._send(link, self._stream(_MSG_IDS[msg_id], link.encoder))
                return MAV_RESULT_ACCEPTED
            return MAV_RESULT_UNSUPPORTED
        return MAV_RESULT_UNSUPPORTED

    def _set_interval(self, link: Link, msg_id_f: float, interval_us: float) -> int:
        if not math.isfinite(msg_id_f) or int(msg_id_f) not in _MSG_IDS:
            return MAV_RESULT_UNSUPPORTED
        name = _MSG_IDS[int(msg_id_f)]
        if not math.isfinite(interval_us) or interval_us == 0:
            link.rates_hz[name] = link.defaults_hz[name]
        elif interval_us < 0:
            link.rates_hz[name] = 0.0
        else:
            link.rates_hz[name] = min(250.0, 1e6 / interval_us)
        link.next_due[name] = self._t_s
        return MAV_RESULT_ACCEPTED

    def _reposition(self, p: list[float], frame: int | None, t_s: float) -> int:
        """DO_REPOSITION: hold at lat/lon (degrees, ×1e7 in COMMAND_INT), altitude per the
        frame (NaN: the current one), yaw param4 in degrees (NaN: keep)."""
        v = self.vehicle
        lat = p[4] * 1e-7 if frame is not None else p[4]
        lon = p[5] * 1e-7 if frame is not None else p[5]
        amsl = self._amsl_m(p[6], frame)
        if amsl is None or not (math.isfinite(lat) and math.isfinite(lon)) or not v.armed:
            return MAV_RESULT_DENIED
        if not math.isfinite(amsl):
            amsl = self.home.alt_m - v.state.pos_ned_m[2]
        result = v.request_mode(Mode.HOLD, t_s)
        if result != MAV_RESULT_ACCEPTED:
            return result
        pos_ned_m = geodetic_to_px4_local(Geodetic(lat, lon, amsl), self.home)
        yaw_rad = math.radians(p[3]) if math.isfinite(p[3]) else math.nan
        v.hold_at(tuple(float(c) for c in pos_ned_m), yaw_rad)
        return MAV_RESULT_ACCEPTED

    def _on_setpoint_local(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        ok = self.vehicle.offboard_local(
            t_s, msg.type_mask, msg.coordinate_frame, (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate,
        )  # fmt: skip
        if not ok:
            self.counters["rx_bad_setpoint"] += 1

    def _on_setpoint_global(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        if msg.type_mask & 0x7 == 0x7:
            pos = (math.nan, math.nan, math.nan)
        else:
            alt = msg.alt
            if msg.coordinate_frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                        mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):  # fmt: skip
                alt += self.home.alt_m
            if not math.isfinite(alt):
                self.counters["rx_bad_setpoint"] += 1
                return
            target = Geodetic(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt)
            pos = tuple(float(c) for c in geodetic_to_px4_local(target, self.home))
        self.vehicle.offboard_local(
            t_s, msg.type_mask, 1, pos, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
            msg.yaw, msg.yaw_rate,
        )  # fmt: skip

    def _param_value(self, link: Link, name: str) -> None:
        names = list(self.vehicle.params)
        value, ptype = encode_param(self.vehicle.params[name], self.vehicle.param_is_int(name))
        self._send(
            link,
            link.encoder.param_value_encode(
                name.encode(), value, ptype, len(names), names.index(name)
            ),
        )

    def _on_param_request_list(self, link: Link, msg, t_s: float) -> None:
        if self._for_us(msg):
            for name in self.vehicle.params:
                self._param_value(link, name)

    def _on_param_request_read(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        names = list(self.vehicle.params)
        name = msg.param_id if msg.param_index < 0 else (
            names[msg.param_index] if msg.param_index < len(names) else ""
        )
        if name in self.vehicle.params:
            self._param_value(link, name)
        else:
            self.counters["param_unknown"] += 1

    def _on_param_set(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        name = msg.param_id
        if name not in self.vehicle.params:
            self.counters["param_unknown"] += 1
            return
        self.vehicle.set_param(name, decode_param(msg.param_value, msg.param_type))
        self._param_value(link, name)

    def _on_set_mode(self, link: Link, msg, t_s: float) -> None:
        if msg.target_system != self.vehicle.sysid:
            self.counters["rx_foreign"] += 1
            return
        cm = msg.custom_mode
        self.vehicle.request_mode(Mode.from_main_sub((cm >> 16) & 0xFF, (cm >> 24) & 0xFF), t_s)

    def _on_ping(self, link: Link, msg, t_s: float) -> None:
        if msg.target_system == 0:
            self._send(
                link,
                link.encoder.ping_encode(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                ),
            )

    def _on_mission_request_list(self, link: Link, msg, t_s: float) -> None:
        """No missions here: answer "0 items" so ground stations finish their handshake."""
        if self._for_us(msg):
            self._send(
                link,
                link.encoder.mission_count_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                ),
            )

    def _on_timesync(self, link: Link, msg, t_s: float) -> None:
        if msg.tc1 == 0:
            self._send(link, link.encoder.timesync_encode(int(t_s * 1e9), msg.ts1))


_HANDLERS = {
    "COMMAND_LONG": Endpoint._on_command,
    "COMMAND_INT": Endpoint._on_command,
    "SET_POSITION_TARGET_LOCAL_NED": Endpoint._on_setpoint_local,
    "SET_POSITION_TARGET_GLOBAL_INT": Endpoint._on_setpoint_global,
    "PARAM_REQUEST_LIST": Endpoint._on_param_request_list,
    "PARAM_REQUEST_READ": Endpoint._on_param_request_read,
    "PARAM_SET": Endpoint._on_param_set,
    "SET_MODE": Endpoint._on_set_mode,
    "PING": Endpoint._on_ping,
    "TIMESYNC": Endpoint._on_timesync,
    "MISSION_REQUEST_LIST": Endpoint._on_mission_request_list,
}


__all__ = ["Endpoint", "Link", "OFFBOARD_RATES_HZ", "GCS_RATES_HZ", "Setpoint"]
