"""`VehicleLink` to a vehicle of the in-process `World`, as MAVSDK sees a PX4 on the wire.

Every command goes through the simulator's own MAVLink command handler (`sim.link_commands`,
the code that answers COMMAND_LONG on UDP) with the parameters MAVSDK 4.1 sends, and its
COMMAND_ACK result is mapped as `agent.runtime.vehicle.MavsdkVehicle` maps MAVSDK's:

- `arm()`: ARM_DISARM(1) (after a switch to HOLD from MISSION or RTL, as MAVSDK does);
  `takeoff(alt)`: PARAM_SET MIS_TAKEOFF_ALT, then NAV_TAKEOFF with every parameter NaN;
  `hold()`: DO_SET_MODE AUTO.LOITER; `land()`: NAV_LAND. A refusal is `VehicleDenied`.
- `start_offboard()`: a hold-here setpoint streamed for 1.25 s as the MAVSDK adapter does,
  then DO_SET_MODE OFFBOARD; `stop_offboard()`: the setpoint gate closed, then DO_SET_MODE
  HOLD (once more if refused). A refusal there is `VehicleRefused`, as MAVSDK's OffboardError.
- Setpoints are SET_POSITION_TARGET_LOCAL_NED (type mask 0x800: position, velocity,
  acceleration, yaw) into `Vehicle.offboard_local`; MAVSDK resends the newest one at 20 Hz
  until `stop_offboard`, and stops by itself when the heartbeat has not shown OFFBOARD for
  3 s after the switch, so PX4's COM_OF_LOSS_T failsafe acts exactly as on the wire.
- A command takes `command_latency_s` (the round trip); with the link cut it is not
  acknowledged, and fails after `command_timeout_s` as MAVSDK's does.

Telemetry is one immutable `VehicleState` per sample (`agent.runtime.link`), stamped with the
clock, delivered by the world's grid at PX4's and MAVSDK's rates (`agent.inprocess.world`):
the armed flag and the flight mode only from the 1 Hz HEARTBEAT, so they lag commands as on
PX4. Faults for tests: `cut()` (the link dead both ways: no telemetry, no setpoint, no
command reaches the vehicle; the simulator's link_outage fault does the same), `freeze()`
(telemetry stops, commands still act), `restore()`. `wire`, when a test sets it to a list,
records in order what crossed the link, as a MAVLink tap on the wire would: ("setpoint",
None) for each setpoint that reached the vehicle (sent or resent), ("command", name) for each
command the vehicle handled and ("mode", Mode) for each HEARTBEAT the agent heard.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mav

from agent.inprocess.world import GRID_HZ
from agent.runtime.clock import Clock
from agent.runtime.link import (
    LANDED_NAMES,
    POSITION_RATE_HZ,
    VehicleDenied,
    VehicleRefused,
    VehicleState,
)
from protocol.errors import LinkLost
from protocol.frames import Geodetic, xyz
from sim.link import Link
from sim.px4modes import MAV_RESULT_ACCEPTED, Mode

PVA_TYPE_MASK = 0x800  # MAVSDK's set_position_velocity_acceleration_ned: yaw rate ignored
MAVSDK_OFFBOARD_GIVE_UP_S = 3.0  # heartbeat not OFFBOARD this long after start(): stop
_NAN7 = [math.nan] * 7

# MAVSDK's FlightMode names for PX4's modes (telemetry.flight_mode()).
FLIGHT_MODE_NAMES = {
    Mode.TAKEOFF: "TAKEOFF", Mode.HOLD: "HOLD", Mode.MISSION: "MISSION",
    Mode.RTL: "RETURN_TO_LAUNCH", Mode.LAND: "LAND", Mode.OFFBOARD: "OFFBOARD",
    Mode.MANUAL: "MANUAL", Mode.ALTCTL: "ALTCTL", Mode.POSCTL: "POSCTL", Mode.ACRO: "ACRO",
    Mode.STABILIZED: "STABILIZED", Mode.ORBIT: "UNKNOWN",
}  # fmt: skip


def _float32(values) -> np.ndarray:
    """MAVLink float fields: float32 on the wire."""
    return np.asarray(values, dtype=np.float32).astype(float)


_F6, _F9 = struct.Struct("<6f"), struct.Struct("<9f")


def _float32_floats(values: tuple[float, ...], fmt: struct.Struct) -> tuple[float, ...]:
    """`_float32` of `values` (as many as `fmt` packs) as Python floats: one struct round trip
    instead of numpy conversions (the same IEEE double → float rounding); a value beyond
    float32's range takes numpy's path (inf, as on the wire) instead of struct's OverflowError."""
    try:
        return fmt.unpack(fmt.pack(*values))
    except OverflowError:
        return tuple(_float32(values).tolist())


def _float32_arrays(*values: float) -> tuple[np.ndarray, np.ndarray]:
    """`_float32` of a position and a velocity (six floats) as two (3,) arrays."""
    f = _float32_floats(values, _F6)
    return np.array(f[:3]), np.array(f[3:])


def _float32_setpoint(pos, vel, acc) -> tuple[tuple[float, ...], ...]:
    """A setpoint's three vectors (arrays or three numbers each) as float32 values in Python
    floats (the simulator's pure-Python physics is several times slower on numpy scalars)."""
    f = _float32_floats((*xyz(pos), *xyz(vel), *xyz(acc)), _F9)
    return f[0:3], f[3:6], f[6:9]


def _grid_steps(rate_hz: float) -> int:
    """Steps of the world's telemetry grid between two samples of a stream asked at
    `rate_hz`: the slowest rate of the grid that is not slower than asked (40 Hz: 50 Hz)."""
    return max(1, math.floor(GRID_HZ / rate_hz + 1e-9))


class InProcessVehicle:
    """One vehicle of a `World` behind the `VehicleLink` protocol (module docstring)."""

    def __init__(self, world, sysid: int, clock: Clock, *, command_latency_s: float = 0.005,
                 command_timeout_s: float = 10.0) -> None:  # fmt: skip
        self.world = world
        self.ep = world.endpoint(sysid)
        self.vehicle = self.ep.vehicle
        self.clock = clock
        self.command_latency_s = command_latency_s
        self.command_timeout_s = command_timeout_s
        self._link: Link = self.ep.links[0]  # the offboard link (its socket is a null one)
        self._state = VehicleState()
        self.setpoints_sent = 0
        self.position_every = _grid_steps(POSITION_RATE_HZ)  # set by connect()
        self.commands: list[tuple[float, str, int]] = []  # (sim time, command, MAV_RESULT)
        self._attached = False
        self._heard: asyncio.Event | None = None
        self._cut = False
        self._frozen = False
        self._gate_closed = False
        self._setpoint: tuple | None = None  # the newest one (float32 values), resent at 20 Hz
        self._resending = False
        self._offboard_since: float | None = None  # sim time of the last accepted start()
        self._mode_seen_offboard = -math.inf
        self.wire: list[tuple[str, object]] | None = None  # module docstring
        world.links.append(self)

    # --- faults ------------------------------------------------------------------------

    def cut(self) -> None:
        """The link is dead both ways from now on."""
        self._cut = True

    def freeze(self) -> None:
        """Telemetry stops arriving; commands and setpoints still reach the vehicle."""
        self._frozen = True

    def restore(self) -> None:
        self._cut = self._frozen = False

    def _reachable(self) -> bool:
        return not self._cut and self.world.sim_t_s >= self.ep.outage_until_s

    def _hears(self) -> bool:
        return self._attached and not self._frozen and self._reachable()

    # --- telemetry (called by the world's grid) ---------------------------------------

    @property
    def state(self) -> VehicleState:
        return self._state

    def _update(self, **fields) -> None:
        self._state = dataclasses.replace(self._state, **fields)

    def on_heartbeat(self) -> None:
        if self._heard is not None and self._reachable():
            self._heard.set()
        if not self._hears():
            return
        v = self.vehicle
        now = self.clock.monotonic_s()
        if self.wire is not None:
            self.wire.append(("mode", v.mode))
        if v.mode == Mode.OFFBOARD:
            self._mode_seen_offboard = self.world.sim_t_s
        elif (self._resending and self._offboard_since is not None
              and self.world.sim_t_s - max(self._offboard_since, self._mode_seen_offboard)
              > MAVSDK_OFFBOARD_GIVE_UP_S):  # fmt: skip
            self._resending = False  # MAVSDK gives up streaming by itself
        self._update(armed=bool(v.armed), armed_monotonic_s=now,
                     flight_mode=FLIGHT_MODE_NAMES.get(v.mode, "UNKNOWN"),
                     mode_monotonic_s=now, connected=True)  # fmt: skip

    def on_sys_status(self) -> None:
        if self._hears():
            healthy = all(h > 0.0 for h in self.vehicle.env.rotor_health)
            self._update(local_position_ok=True, global_position_ok=True,
                         armable=healthy)  # fmt: skip

    def on_extended_sys_state(self) -> None:
        if self._hears():
            name = LANDED_NAMES.get(self.vehicle.landed_state, "unknown")
            self._update(landed=name, landed_monotonic_s=self.clock.monotonic_s())

    def on_position(self) -> None:
        if not self._hears():
            return
        s = self.vehicle.state
        x, y, z = s.pos_ned_m
        if self.ep.gps_noise_m > 0.0:  # drawn north, east, down, as one array add did
            g, sigma = self.ep._rng.gauss, self.ep.gps_noise_m
            x, y, z = x + g(0, sigma), y + g(0, sigma), z + g(0, sigma)
        pos, vel = _float32_arrays(x, y, z, *s.vel_ned_m_s)
        st = self._state
        new = st.with_position(pos, vel, self.clock.monotonic_s())
        if not st.local_position_ok:
            new = dataclasses.replace(new, local_position_ok=True)
        self._state = new

    def on_home(self) -> None:
        if self._hears():
            h = self.ep.home  # HOME_POSITION carries 1e-7 degrees and millimetres
            home = Geodetic(round(h.lat_deg * 1e7) / 1e7, round(h.lon_deg * 1e7) / 1e7,
                            round(h.alt_m * 1000) / 1000)  # fmt: skip
            self._update(home=home, home_local_ned_m=np.zeros(3), home_position_ok=True)

    def resend(self) -> None:
        if self._resending and self._setpoint is not None and self._reachable():
            self._apply(self._setpoint)

    # --- commands ----------------------------------------------------------------------

    async def connect(self, timeout_s: float, position_hz: float = POSITION_RATE_HZ) -> None:
        """Wait for the first HEARTBEAT, then MAVSDK's HOME_POSITION request is answered;
        position-velocity from then on at `position_hz` (or the next faster rate of the grid)."""
        self.position_every = _grid_steps(position_hz)
        self._heard = asyncio.Event()
        self.world.start()
        try:
            async with asyncio.timeout(timeout_s):
                await self._heard.wait()
        except TimeoutError:
            raise LinkLost(f"no autopilot heard (in-process vehicle {self.vehicle.sysid}) "
                           f"within {timeout_s:g} s") from None  # fmt: skip
        self._attached = True
        self._update(connected=True)
        await asyncio.sleep(self.command_latency_s)
        self.on_home()

    async def _command(self, name: str, command: int, params: list[float]) -> int:
        """One COMMAND_LONG through the simulator's handler; its MAV_RESULT."""
        await asyncio.sleep(self.command_latency_s)
        if not self._reachable():
            await asyncio.sleep(self.command_timeout_s)
            raise VehicleRefused(f"{name} not acknowledged within {self.command_timeout_s:g} s")
        return self._command_now(name, command, params)

    def _command_now(self, name: str, command: int, params: list[float]) -> int:
        self.world.sync()
        t_s = self.world.sim_t_s
        result = self.ep._command(self._link, command, list(params), None, t_s)
        self.commands.append((t_s, name, result))
        if self.wire is not None:
            self.wire.append(("command", name))
        return result

    async def _action(self, name: str, command: int, params: list[float]) -> None:
        result = await self._command(name, command, params)
        if result != MAV_RESULT_ACCEPTED:
            raise VehicleDenied(f"{name}: command refused (MAV_RESULT {result})")

    @staticmethod
    def _mode_params(mode: Mode) -> list[float]:
        main, sub = mode.value
        return [float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub),
                *_NAN7[:4]]  # fmt: skip

    async def arm(self) -> None:
        if self.vehicle.mode in (Mode.MISSION, Mode.RTL):
            await self._action("hold", mav.MAV_CMD_DO_SET_MODE, self._mode_params(Mode.HOLD))
        await self._action("arm", mav.MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, *_NAN7[:5]])

    async def takeoff(self, altitude_m: float) -> None:
        await self.set_param_float("MIS_TAKEOFF_ALT", float(altitude_m))
        await self._action("takeoff", mav.MAV_CMD_NAV_TAKEOFF, _NAN7)

    async def start_offboard(self, pos_ned_m: np.ndarray, yaw_deg: float) -> None:
        self._gate_closed = False
        zero = np.zeros(3)
        for _ in range(25):
            self.send_setpoint(pos_ned_m, zero, zero, yaw_deg)
            await asyncio.sleep(0.05)
        if self._setpoint is None:
            raise VehicleRefused("offboard start: no setpoint set")
        result = await self._command("offboard start", mav.MAV_CMD_DO_SET_MODE,
                                     self._mode_params(Mode.OFFBOARD))  # fmt: skip
        if result != MAV_RESULT_ACCEPTED:
            raise VehicleRefused(f"offboard start: command denied (MAV_RESULT {result})")
        self._offboard_since = self.world.sim_t_s

    def _stop_stream(self) -> None:
        self._gate_closed = True
        self._resending = False
        self._offboard_since = None

    def _hold_params(self) -> list[float]:
        return self._mode_params(Mode.HOLD)

    async def stop_offboard(self) -> None:
        self._stop_stream()
        result = await self._command("offboard stop", mav.MAV_CMD_DO_SET_MODE, self._hold_params())
        if result != MAV_RESULT_ACCEPTED:
            again = await self._command("hold", mav.MAV_CMD_DO_SET_MODE, self._hold_params())
            if again != MAV_RESULT_ACCEPTED:
                raise VehicleRefused(f"offboard stop: MAV_RESULT {result}; hold: {again}")

    async def hold(self) -> None:
        await self._action("hold", mav.MAV_CMD_DO_SET_MODE, self._hold_params())

    def hold_now(self) -> bool:
        """The watchdog's path: stream stopped and HOLD, synchronously; True if acked."""
        self._stop_stream()
        if not self._reachable():
            return False
        return self._command_now("hold", mav.MAV_CMD_DO_SET_MODE,
                                 self._hold_params()) == MAV_RESULT_ACCEPTED  # fmt: skip

    async def land(self) -> None:
        await self._action("land", mav.MAV_CMD_NAV_LAND, _NAN7)

    # --- parameters --------------------------------------------------------------------

    async def _param(self, name: str, want_int: bool) -> float:
        await asyncio.sleep(self.command_latency_s)
        if not self._reachable():
            await asyncio.sleep(self.command_timeout_s)
            raise VehicleRefused(f"reading {name} not acknowledged")
        params = self.vehicle.params
        if name not in params:
            raise VehicleRefused(f"{name}: DOES_NOT_EXIST")
        if self.vehicle.param_is_int(name) != want_int:
            raise VehicleRefused(f"{name}: WRONG_TYPE")
        return params[name]

    async def get_param_float(self, name: str) -> float:
        return float(await self._param(name, want_int=False))

    async def get_param_int(self, name: str) -> int:
        return int(await self._param(name, want_int=True))

    async def _set(self, name: str, value: float, want_int: bool) -> None:
        await self._param(name, want_int)  # the same checks as a read
        self.world.sync()
        if not self.vehicle.set_param(name, value):
            raise VehicleRefused(f"{name} = {value}: refused")

    async def set_param_int(self, name: str, value: int) -> None:
        await self._set(name, int(value), want_int=True)

    async def set_param_float(self, name: str, value: float) -> None:
        await self._set(name, float(value), want_int=False)

    # --- setpoints ---------------------------------------------------------------------

    def send_setpoint(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray,
                      acc_ned_m_s2: np.ndarray, yaw_deg: float) -> None:  # fmt: skip
        if self._gate_closed:
            return
        # As MAVLink carries it (float32 vectors, yaw as given), converted once for the resends.
        sp = (*_float32_setpoint(pos_ned_m, vel_ned_m_s, acc_ned_m_s2), math.radians(yaw_deg))
        self._setpoint = sp
        self._resending = True
        self.setpoints_sent += 1
        if self._reachable():
            self._apply(sp)

    def _apply(self, sp: tuple) -> None:
        self.world.sync()
        if self.wire is not None:
            self.wire.append(("setpoint", None))
        pos, vel, acc, yaw_rad = sp
        self.vehicle.offboard_local(self.world.sim_t_s, PVA_TYPE_MASK, mav.MAV_FRAME_LOCAL_NED,
                                    pos, vel, acc, yaw_rad, math.nan)  # fmt: skip

    async def close(self) -> None:
        self._stop_stream()
        self._attached = False
