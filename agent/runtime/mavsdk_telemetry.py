"""MAVSDK's telemetry as one immutable snapshot, and MAVSDK's log routed to ours.

`TelemetryFeed.subscribe` registers callbacks for position-velocity NED, home, health, landed
state, armed, flight mode and connection; they run on MAVSDK's threads, and each replaces the
`VehicleState` snapshot (`agent.runtime.link`) as a whole under a lock, stamped with the
injected clock, so a reader of `state` sees one consistent sample.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from agent.runtime.clock import Clock
from agent.runtime.link import LANDED_NAMES, VehicleState
from protocol.frames import Geodetic

POSITION_RATE_HZ = 50.0  # asked of the autopilot for position-velocity NED


class TelemetryFeed:
    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._state = VehicleState()
        self._lock = threading.Lock()

    @property
    def state(self) -> VehicleState:
        return self._state

    def update(self, **fields: Any) -> None:
        with self._lock:
            self._state = dataclasses.replace(self._state, **fields)

    def on_position_velocity(self, pv: Any, _ud: Any = None) -> None:
        p, v = pv.position, pv.velocity
        with self._lock:
            st = self._state
            self._state = dataclasses.replace(
                st,
                pos_ned_m=np.array([p.north_m, p.east_m, p.down_m]),
                vel_ned_m_s=np.array([v.north_m_s, v.east_m_s, v.down_m_s]),
                pos_monotonic_s=self.clock.monotonic_s(),
                pos_samples=st.pos_samples + 1,
            )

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

        tel.subscribe_position_velocity_ned(self.on_position_velocity)
        tel.subscribe_home(on_home)
        tel.subscribe_health(on_health)
        tel.subscribe_landed_state(on_landed)
        tel.subscribe_armed(on_armed)
        tel.subscribe_flight_mode(on_mode)
        system.subscribe_is_connected(on_connected)
        try:
            tel.set_rate_position_velocity_ned(POSITION_RATE_HZ)
        except Exception:  # an autopilot may refuse rate requests
            pass


def route_mavsdk_log(sink: Callable[[str, str], None] | None, least: str = "warn") -> None:
    from mavsdk.logging import LogLevel, log_subscribe

    threshold = LogLevel.DEBUG if least == "debug" else LogLevel.WARN

    def on_log(level: Any, message: str, _file: Any, _line: int) -> bool:
        if sink is not None and level >= threshold:
            sink(level.name.lower(), message)
        return True  # never MAVSDK's own printing to stdout

    log_subscribe(on_log)
