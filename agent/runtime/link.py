"""What the agent needs from a vehicle: one telemetry snapshot type and the `VehicleLink` protocol.

Two implementations: `agent.runtime.vehicle.MavsdkVehicle` (MAVLink through MAVSDK, a real PX4
or the bundled simulator on UDP) and the in-process link of `agent.inprocess` (the bundled
simulator's vehicle stepped on a virtual clock, with PX4's behaviour). The agent cannot tell
them apart.

Telemetry is an immutable `VehicleState` snapshot. A link replaces its snapshot as a whole
(under its own lock when library threads deliver the fields), so `link.state` is one
consistent sample: a reader never sees a new position with an old time stamp. Every stamp is
taken from the agent's injected clock (`agent.runtime.clock.Clock`), so ages compare times
of one clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from protocol.errors import CpfError, LinkLost
from protocol.frames import Geodetic, px4_local_to_geodetic


class VehicleRefused(CpfError, RuntimeError):
    """The autopilot refused or did not acknowledge a command."""


class VehicleDenied(VehicleRefused):
    """The autopilot answered the command with a refusal: it did not take effect."""


@dataclass(frozen=True)
class VehicleState:
    """One telemetry snapshot: the newest value of each field and when it arrived."""

    pos_ned_m: np.ndarray | None = None
    vel_ned_m_s: np.ndarray | None = None
    pos_monotonic_s: float = -math.inf  # when the newest position sample arrived
    pos_samples: int = 0
    home: Geodetic | None = None
    home_local_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    local_position_ok: bool = False
    global_position_ok: bool = False
    home_position_ok: bool = False
    armable: bool = False
    landed: str = "unknown"  # on_ground, in_air, taking_off, landing, unknown
    landed_monotonic_s: float = -math.inf  # when each of these three last arrived
    armed: bool = False
    armed_monotonic_s: float = -math.inf  # PX4: from its 1 Hz HEARTBEAT
    flight_mode: str = "unknown"
    mode_monotonic_s: float = -math.inf
    connected: bool = False

    @property
    def healthy(self) -> bool:
        return (
            self.local_position_ok
            and self.global_position_ok
            and self.home_position_ok
            and self.home is not None
            and self.pos_ned_m is not None
        )

    def with_position(
        self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, monotonic_s: float
    ) -> VehicleState:
        """This snapshot with one more position-velocity sample, arrived at `monotonic_s`:
        `dataclasses.replace(...)` without its per-field bookkeeping (~15 µs; a link calls
        this at the control rate from a library thread). `__init__` computes nothing, so a
        copy of the fields with these four replaced is the same snapshot: a copy of the
        instance dict given to a new instance (half the instructions of filling the new
        instance's own dict from this one)."""
        fields = vars(self).copy()
        fields["pos_ned_m"], fields["vel_ned_m_s"] = pos_ned_m, vel_ned_m_s
        fields["pos_monotonic_s"], fields["pos_samples"] = monotonic_s, self.pos_samples + 1
        new = object.__new__(VehicleState)
        object.__setattr__(new, "__dict__", fields)
        return new

    def age_s(self, now_monotonic_s: float) -> float:
        """Seconds since the newest position sample, on the clock that stamped it."""
        return now_monotonic_s - self.pos_monotonic_s

    def local_origin(self) -> Geodetic:
        """The geodetic point where the vehicle's local NED frame is zero.

        PX4 reports home both as a geodetic point and in local NED; the local origin is home
        moved back by home's local position, through PX4's own local/global projection.
        """
        if self.home is None:
            raise LinkLost("no home position received yet")
        home_local = np.nan_to_num(self.home_local_ned_m)
        if not np.any(home_local):
            return self.home
        return px4_local_to_geodetic(-home_local, self.home)


# Position-velocity NED is asked of the autopilot at half the control rate, within these
# bounds. The loop carries the newest sample forward by its age (position + velocity × age) at
# every tick, and PX4 closes its own position loop on its estimator, so a sample every other
# tick is enough: flown in-process, the paper mission's arrival times, spread and messages came
# out the same to the digit and its path-following error within 1 mm, while MAVSDK parses half
# as many datagrams and the agent cost a quarter less of a core (`scripts/bench-agent`). At most
# 50 Hz; at least 20 Hz, so that a sample is never older at a tick than the 0.1 s the loop
# carries one forward (`agent.runtime.coordinate.MAX_EXTRAPOLATION_S`) by the sampling alone.
POSITION_RATE_HZ = 50.0
MIN_POSITION_RATE_HZ = 20.0


def position_rate_hz(control_rate_hz: float) -> float:
    """The position-velocity rate a link asks for a control loop at `control_rate_hz`."""
    return min(max(control_rate_hz / 2.0, MIN_POSITION_RATE_HZ), POSITION_RATE_HZ)


# MAVSDK's landed-state enum values, by name (both links report these names).
LANDED_NAMES = {0: "unknown", 1: "on_ground", 2: "in_air", 3: "taking_off", 4: "landing"}


class VehicleLink(Protocol):
    """What the agent needs from a vehicle. Every `async` call is bounded by the link and
    raises `VehicleRefused` (or `VehicleDenied`, the autopilot's own "no") when the command
    is not acknowledged. `hold_now()` is synchronous and safe from any thread (the
    watchdog's path when the event loop is stalled)."""

    @property
    def state(self) -> VehicleState: ...

    @property
    def setpoints_sent(self) -> int: ...

    async def connect(self, timeout_s: float, position_hz: float = POSITION_RATE_HZ) -> None:
        """Connect and ask for position-velocity NED at `position_hz`."""
        ...

    async def arm(self) -> None: ...

    async def takeoff(self, altitude_m: float) -> None: ...

    async def start_offboard(self, pos_ned_m: np.ndarray, yaw_deg: float) -> None: ...

    def send_setpoint(
        self,
        pos_ned_m: np.ndarray,
        vel_ned_m_s: np.ndarray,
        acc_ned_m_s2: np.ndarray,
        yaw_deg: float,
    ) -> None: ...

    async def stop_offboard(self) -> None: ...

    async def hold(self) -> None: ...

    def hold_now(self) -> bool: ...

    async def land(self) -> None: ...

    async def get_param_float(self, name: str) -> float: ...

    async def get_param_int(self, name: str) -> int: ...

    async def set_param_int(self, name: str, value: int) -> None: ...

    async def close(self) -> None: ...
