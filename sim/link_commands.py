"""Commands and setpoints of one simulated vehicle, answered as PX4's commander and MAVLink
receiver answer them: COMMAND_LONG/COMMAND_INT (always a COMMAND_ACK, never silence),
SET_POSITION_TARGET_*, SET_MODE, PING, TIMESYNC. Mixed into `sim.link.Endpoint`."""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mav

from protocol.frames import Geodetic, geodetic_to_px4_local
from sim import auto
from sim.link_host import LinkHost
from sim.link_streams import _MSG_IDS
from sim.model import Setpoint
from sim.px4modes import (
    FORCE_MAGIC,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    Mode,
    StatusText,
)

# SET_ATTITUDE_TARGET needs the model's attitude setpoint form (att_q, thrust_frac, ...)
ATTITUDE_FORM = "att_q" in {f.name for f in dataclasses.fields(Setpoint)}
_RATE_IGNORE = (mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
                mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)  # fmt: skip

# Modes that need manual control input; PX4's names for them in its refusals.
_NEEDS_RC = (Mode.MANUAL, Mode.STABILIZED, Mode.ALTCTL, Mode.POSCTL, Mode.ACRO)
_PX4_MODE_NAMES = {Mode.POSCTL: "Position", Mode.ALTCTL: "Altitude", Mode.MANUAL: "Manual",
                   Mode.STABILIZED: "Stabilized", Mode.ACRO: "Acro"}  # fmt: skip

_BROADCAST_COMMANDS = (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                       mav.MAV_CMD_REQUEST_PROTOCOL_VERSION)  # fmt: skip

if TYPE_CHECKING:
    from sim.link import Link


class Commands(LinkHost):
    def _on_command(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        if msg.target_system == 0 and msg.command not in _BROADCAST_COMMANDS:
            # PX4 takes a command only addressed to its own system id, bar these two
            # (mavlink_receiver.cpp evaluate_target_ok); a broadcast one is answered FAILED and
            # not carried out (handle_message_command_both).
            self.counters["rx_broadcast_command"] += 1
            self._ack(link, msg, msg.command, mav.MAV_RESULT_FAILED)
            return
        if msg.get_type() == "COMMAND_INT":
            unset = (0x7FFFFFFF, -0x80000000)  # INT32_MAX (MAVLink: "not given") or MIN
            x, y = (math.nan if c in unset else c for c in (msg.x, msg.y))
            params = [msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z]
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
            return self._request_mode(Mode.from_main_sub(main, sub), t_s)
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
        if cmd == mav.MAV_CMD_DO_ORBIT:
            return self._orbit(p, frame, t_s)
        if cmd == mav.MAV_CMD_INJECT_FAILURE:
            return self._inject_failure(p)
        if cmd in (mav.MAV_CMD_DO_SET_MISSION_CURRENT, mav.MAV_CMD_MISSION_START):
            return self._mission_command(link, cmd, p, t_s)
        if cmd == mav.MAV_CMD_PREFLIGHT_CALIBRATION:
            self._tell(mav.MAV_SEVERITY_CRITICAL, "[cal] calibration is not simulated")
            return MAV_RESULT_UNSUPPORTED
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

    def _tell(self, severity: int, text: str) -> None:
        self.vehicle.status.append(StatusText(severity, text))

    def _request_mode(self, mode: Mode | None, t_s: float) -> int:
        """PX4 refuses the modes that need manual control input while there is none (no RC,
        no joystick: COM_RC_IN_MODE with nothing connected), like any unavailable mode."""
        if mode in _NEEDS_RC and mode != self.vehicle.mode:
            name = _PX4_MODE_NAMES.get(mode, mode.name.title())
            self._tell(mav.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not available")
            return MAV_RESULT_TEMPORARILY_REJECTED
        return self.vehicle.request_mode(mode, t_s)

    def _orbit(self, p: list[float], frame: int | None, t_s: float) -> int:
        """DO_ORBIT: radius (sign: direction), tangential speed, centre lat/lon, altitude;
        NaN keeps PX4's default (radius MC_ORBIT_RAD_MAX-limited, 1 m/s, the current
        position and altitude)."""
        v = self.vehicle
        s = v.state
        radius = p[0] if math.isfinite(p[0]) and p[0] != 0 else 10.0
        speed = abs(p[1]) if math.isfinite(p[1]) and p[1] != 0 else 1.0
        if abs(radius) > 1000.0 or not 1.0 <= abs(radius) or speed > 10.0:
            return MAV_RESULT_DENIED
        lat = p[4] * 1e-7 if frame is not None else p[4]
        lon = p[5] * 1e-7 if frame is not None else p[5]
        amsl = self._amsl_m(p[6], frame)
        if amsl is None:
            return MAV_RESULT_DENIED
        down = s.pos_ned_m[2] if not math.isfinite(amsl) else self.home.alt_m - amsl
        if math.isfinite(lat) and math.isfinite(lon) and (lat, lon) != (0.0, 0.0):
            c = geodetic_to_px4_local(Geodetic(lat, lon, self.home.alt_m), self.home)
            center = (float(c[0]), float(c[1]))
        else:
            center = (s.pos_ned_m[0], s.pos_ned_m[1])
        dn, de = s.pos_ned_m[0] - center[0], s.pos_ned_m[1] - center[1]
        bearing = math.atan2(de, dn) if math.hypot(dn, de) > 0.1 else 0.0
        return v.start_orbit(t_s, auto.Orbit(center, radius, speed, down, t_s, bearing))

    def _inject_failure(self, p: list[float]) -> int:
        """MAV_CMD_INJECT_FAILURE as PX4: DENIED while SYS_FAILURE_EN is 0; with it on, a
        motor off is simulated, anything else (sensors, ...) is UNSUPPORTED."""
        v = self.vehicle
        if not v.params.get("SYS_FAILURE_EN", 0):
            self._tell(mav.MAV_SEVERITY_CRITICAL, "Failure injection disabled")
            return MAV_RESULT_DENIED
        unit = int(p[0]) if math.isfinite(p[0]) else -1
        kind = int(p[1]) if math.isfinite(p[1]) else -1
        instance = int(p[2]) if math.isfinite(p[2]) else 0
        if unit == mav.FAILURE_UNIT_SYSTEM_MOTOR and kind == mav.FAILURE_TYPE_OFF:
            if 0 <= instance <= 4:
                v.fail_motor(instance)
                return MAV_RESULT_ACCEPTED
            return MAV_RESULT_DENIED
        if kind == mav.FAILURE_TYPE_OK:
            return MAV_RESULT_ACCEPTED  # nothing simulated is failed but motors, for good
        self._tell(mav.MAV_SEVERITY_WARNING, "Failure injection: not simulated")
        return MAV_RESULT_UNSUPPORTED

    def _set_interval(self, link: Link, msg_id_f: float, interval_us: float) -> int:
        """SET_MESSAGE_INTERVAL as PX4's MavlinkReceiver::set_message_interval: interval < 0
        stops the stream, 0 (or NaN) restores the link's default, > 0 sets it (µs); HEARTBEAT
        cannot be changed and a message without a stream is refused, both FAILED."""
        msg_id = round(msg_id_f) if math.isfinite(msg_id_f) else -1
        if msg_id not in _MSG_IDS or msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return MAV_RESULT_FAILED
        name = _MSG_IDS[msg_id]
        if not math.isfinite(interval_us) or interval_us == 0:
            hz = link.defaults_hz[name]
        elif interval_us < 0:
            hz = 0.0
        else:
            hz = min(250.0, 1e6 / interval_us)
        link.set_rate(name, hz, self._t_s)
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
        v.hold_at((float(pos_ned_m[0]), float(pos_ned_m[1]), float(pos_ned_m[2])), yaw_rad)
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

    def _on_attitude_target(self, link: Link, msg, t_s: float) -> None:
        """SET_ATTITUDE_TARGET (MAVSDK's set_attitude / set_attitude_rate): quaternion body →
        NED, body rates, collective thrust 0..1, each unless its type_mask bit says ignore."""
        if not self._for_us(msg):
            return
        if not ATTITUDE_FORM:
            self.counters["rx_unsupported_attitude"] += 1
            return
        m, nan = msg.type_mask, math.nan
        q: tuple[float, float, float, float] = (
            (nan, nan, nan, nan) if m & mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
            else (msg.q[0], msg.q[1], msg.q[2], msg.q[3])
        )  # fmt: skip
        given = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        r = [nan if m & bit else c for bit, c in zip(_RATE_IGNORE, given, strict=True)]
        rates = (r[0], r[1], r[2])
        thrust = nan if m & mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE else msg.thrust
        norm = math.sqrt(sum(c * c for c in q))
        if any(math.isinf(c) for c in (*q, *rates, thrust)) or not (
            (math.isnan(norm) or norm > 0.5) and (math.isnan(thrust) or 0.0 <= thrust <= 1.0)
        ):
            self.counters["rx_bad_setpoint"] += 1
            return
        if math.isfinite(norm):
            q = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
        fields: dict[str, Any] = {"att_q": q, "thrust_frac": thrust, "body_rate_rad_s": rates}
        self.vehicle.offboard_setpoint(t_s, Setpoint(**fields))

    def _on_setpoint_global(self, link: Link, msg, t_s: float) -> None:
        if not self._for_us(msg):
            return
        pos: tuple[float, float, float]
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
            c = geodetic_to_px4_local(target, self.home)
            pos = (float(c[0]), float(c[1]), float(c[2]))
        self.vehicle.offboard_local(
            t_s, msg.type_mask, 1, pos, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
            msg.yaw, msg.yaw_rate,
        )  # fmt: skip

    def _on_set_mode(self, link: Link, msg, t_s: float) -> None:
        if msg.target_system != self.vehicle.sysid:
            self.counters["rx_foreign"] += 1
            return
        cm = msg.custom_mode
        self._request_mode(Mode.from_main_sub((cm >> 16) & 0xFF, (cm >> 24) & 0xFF), t_s)

    def _on_ping(self, link: Link, msg, t_s: float) -> None:
        if msg.target_system == 0:
            self._send(
                link,
                link.encoder.ping_encode(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                ),
            )

    def _on_timesync(self, link: Link, msg, t_s: float) -> None:
        if msg.tc1 == 0:
            self._send(link, link.encoder.timesync_encode(int(t_s * 1e9), msg.ts1))


HANDLERS = {
    "COMMAND_LONG": Commands._on_command,
    "COMMAND_INT": Commands._on_command,
    "SET_POSITION_TARGET_LOCAL_NED": Commands._on_setpoint_local,
    "SET_POSITION_TARGET_GLOBAL_INT": Commands._on_setpoint_global,
    "SET_ATTITUDE_TARGET": Commands._on_attitude_target,
    "SET_MODE": Commands._on_set_mode,
    "PING": Commands._on_ping,
    "TIMESYNC": Commands._on_timesync,
}
