"""MAVSDK's telemetry as one immutable snapshot, and MAVSDK's log routed to ours.

`TelemetryFeed.subscribe` registers callbacks for position-velocity NED, home, health, landed
state, armed, flight mode and connection; they run on MAVSDK's threads, and each replaces the
`VehicleState` snapshot (`agent.runtime.link`) as a whole under a lock, stamped with the
injected clock, so a reader of `state` sees one consistent sample.

`request_stream_rates` then asks the autopilot (MAVSDK's `set_rate_*`, i.e.
SET_MESSAGE_INTERVAL on this link only) for what the agent reads at the rate it reads it —
LOCAL_POSITION_NED at the rate the agent asks (`agent.runtime.link.position_rate_hz`) — and
stops the streams PX4 sends an onboard link by default that MAVSDK would parse on its threads
for nobody (`STOPPED_STREAMS`: ATTITUDE alone is 100 Hz). Health comes from SYS_STATUS,
landed state from EXTENDED_SYS_STATE, armed and flight mode from HEARTBEAT, home from
HOME_POSITION: those keep PX4's rates.
"""

from __future__ import annotations

import ctypes
import dataclasses
import struct
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from agent.runtime.clock import Clock
from agent.runtime.link import LANDED_NAMES, POSITION_RATE_HZ, VehicleState
from agent.runtime.threads import keep_thread_state, name_os_thread
from protocol.frames import Geodetic

# MAVSDK setters (a negative rate: interval −1, "stop the stream") for the onboard-link streams
# of PX4 (mavlink_main.cpp streams_mode_onboard) that the agent never reads, with the message
# and PX4's default rate. Order matters: MAVSDK sends GLOBAL_POSITION_INT at the larger of the
# position and velocity rates, GPS_RAW_INT at the larger of gps-info and raw-gps, and the
# untouched one counts as 0 (= "PX4's default"), so both of a pair are set, velocity and
# gps-info first.
STOPPED_STREAMS = (
    ("set_rate_attitude_euler", "ATTITUDE", 100.0),
    ("set_rate_attitude_quaternion", "ATTITUDE_QUATERNION", 50.0),
    ("set_rate_velocity_ned", "GLOBAL_POSITION_INT", 50.0),
    ("set_rate_position", "GLOBAL_POSITION_INT", 50.0),
    ("set_rate_imu", "HIGHRES_IMU", 50.0),
    ("set_rate_odometry", "ODOMETRY", 30.0),
    ("set_rate_fixedwing_metrics", "VFR_HUD", 10.0),
    ("set_rate_altitude", "ALTITUDE", 10.0),
    ("set_rate_gps_info", "GPS_RAW_INT", 8.0),
    ("set_rate_raw_gps", "GPS_RAW_INT", 8.0),
)
STOP_HZ = -1.0


class TelemetryFeed:
    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._state = VehicleState()
        self._lock = threading.Lock()
        self._callback_thread_named = False

    @property
    def state(self) -> VehicleState:
        return self._state

    def update(self, **fields: Any) -> None:
        with self._lock:
            self._state = dataclasses.replace(self._state, **fields)

    def on_position_velocity(self, pv: Any, _ud: Any = None) -> None:
        """A position-velocity NED sample as the binding's `PositionVelocityNed`."""
        p, v = pv.position, pv.velocity
        self.on_ned(p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)

    def on_ned(self, pn: float, pe: float, pd: float, vn: float, ve: float, vd: float) -> None:
        """A position-velocity NED sample (m, m/s), on MAVSDK's callback thread."""
        if not self._callback_thread_named:  # MAVSDK's callback thread (all its callbacks)
            self._callback_thread_named = True
            name_os_thread("mavsdk-callback")  # for per-thread CPU
            keep_thread_state()  # ~54 mmap/munmap pairs a second fewer: 0.1-0.5 % of a core
        pos, vel = np.array((pn, pe, pd)), np.array((vn, ve, vd))
        now = self.clock.monotonic_s()
        with self._lock:
            self._state = self._state.with_position(pos, vel, now)

    def subscribe(self, tel: Any, system: Any) -> None:
        """Every subscription on MAVSDK's `Telemetry` plugin `tel` and its `system`."""
        now = self.clock.monotonic_s
        update = self.update

        def on_home(home: Any, _ud: Any) -> None:
            local = [home.local_north_m, home.local_east_m, home.local_down_m]
            update(
                home_local_ned_m=np.nan_to_num(np.array(local, dtype=float)),
                home=Geodetic(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m),
            )

        def on_health(h: Any, _ud: Any) -> None:
            update(
                local_position_ok=bool(h.is_local_position_ok),
                global_position_ok=bool(h.is_global_position_ok),
                home_position_ok=bool(h.is_home_position_ok),
                armable=bool(h.is_armable),
            )

        def on_landed(value: Any, _ud: Any) -> None:
            update(landed=LANDED_NAMES.get(int(value), "unknown"), landed_monotonic_s=now())

        def on_armed(value: Any, _ud: Any) -> None:
            update(armed=bool(value), armed_monotonic_s=now())

        def on_mode(value: Any, _ud: Any) -> None:
            update(flight_mode=getattr(value, "name", str(value)), mode_monotonic_s=now())

        def on_connected(connected: bool, _ud: Any) -> None:
            update(connected=bool(connected))

        subscribe_position_velocity(tel, self.on_ned, self.on_position_velocity)
        tel.subscribe_home(on_home)
        tel.subscribe_health(on_health)
        tel.subscribe_landed_state(on_landed)
        tel.subscribe_armed(on_armed)
        tel.subscribe_flight_mode(on_mode)
        system.subscribe_is_connected(on_connected)


def subscribe_position_velocity(
    tel: Any, on_ned: Callable[..., None], fallback: Callable[[Any, Any], None]
) -> None:
    """`on_ned(pn, pe, pd, vn, ve, vd)` for every position-velocity NED sample, called by a
    ctypes trampoline of our own on the C function's subscription: the binding's (at the
    position rate, on MAVSDK's callback thread) built three Python objects per sample from the
    C structure and called a C destructor on its by-value copy, which holds only floats. The
    six C floats are read in one `struct` call (widened to float exactly as ctypes does). The
    trampoline is kept in the plugin's own table, which releases it when the plugin is
    destroyed. A binding without these internals gets `fallback` through its public
    subscription."""
    from mavsdk.plugins.telemetry import telemetry as binding

    try:
        c_subscribe = tel._lib.mavsdk_telemetry_subscribe_position_velocity_ned
        c_unsubscribe = tel._lib.mavsdk_telemetry_unsubscribe_position_velocity_ned
        callback_t = binding.PositionVelocityNedCallback
        struct_t = binding.PositionVelocityNedCStruct
        handle, table = tel._require_handle(), tel._subscriptions
        six_floats = [(n, t) for part in ("position", "velocity")
                      for n, t in dict(struct_t._fields_)[part]._fields_]  # fmt: skip
    except (AttributeError, KeyError, TypeError):
        six_floats = []
    if len(six_floats) != 6 or any(t is not ctypes.c_float for _, t in six_floats):
        tel.subscribe_position_velocity_ned(fallback)
        return
    unpack = struct.Struct("=6f").unpack_from

    def trampoline(c_data: Any, _ud: Any) -> None:
        on_ned(*unpack(c_data))

    cb = callback_t(trampoline)
    table[c_subscribe(handle, cb, None)] = (cb, c_unsubscribe)


def request_stream_rates(tel: Any, position_hz: float = POSITION_RATE_HZ) -> dict[str, str]:
    """Position-velocity NED at `position_hz`, the `STOPPED_STREAMS` stopped, through
    MAVSDK's `Telemetry` plugin `tel` (each call waits for the autopilot's COMMAND_ACK).
    Returns setter → "ok" or the refusal; a refusal is not an error (an autopilot may not
    have that stream, or refuse rate requests: the agent then gets PX4's defaults)."""
    calls = [("set_rate_position_velocity_ned", position_hz)]
    calls += [(setter, STOP_HZ) for setter, _, _ in STOPPED_STREAMS]
    out = {}
    for setter, rate_hz in calls:
        try:
            getattr(tel, setter)(rate_hz)
            out[setter] = "ok"
        except Exception as exc:  # TelemetryError: the autopilot's answer, reported
            out[setter] = getattr(getattr(exc, "result", None), "name", None) or str(exc)
    return out


def route_mavsdk_log(sink: Callable[[str, str], None] | None, least: str = "warn") -> None:
    from mavsdk.logging import LogLevel, log_subscribe

    threshold = LogLevel.DEBUG if least == "debug" else LogLevel.WARN

    def on_log(level: Any, message: str, _file: Any, _line: int) -> bool:
        if sink is not None and level >= threshold:
            sink(level.name.lower(), message)
        return True  # never MAVSDK's own printing to stdout

    log_subscribe(on_log)
