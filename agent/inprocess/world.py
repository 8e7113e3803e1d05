"""The bundled simulator's fleet stepped on the loop's virtual clock, without sockets.

`World` owns a `sim.fleet.Fleet` built from the same fleet file `cpf fleet --sim` writes (so
the same homes, airframes, physics rate, seeded gusts, scheduled faults and ground-truth log)
but with its UDP sockets replaced by a null socket: nothing is sent, nothing is read. Physics
is stepped lazily: `sync()` advances every vehicle (`Fleet.advance`, at the simulator's
physics rate) to the loop's virtual time, and everything that reads or commands a vehicle
calls it first, so a command or setpoint acts at the virtual time it is given, whatever the
wake-up schedule. A 100 Hz grid of virtual time drives what PX4 streams and MAVSDK delivers
(`InProcessVehicle` in `agent.inprocess.link`): position-velocity at the rate each link asked
on connect (`link.position_every` grid steps: the slowest rate of the grid not slower than
asked, 50 Hz for the paper's control rate), HEARTBEAT (armed, flight mode) and SYS_STATUS
(health) at 1 Hz, EXTENDED_SYS_STATE (landed state) at 1 Hz (MAVSDK's Action plugin sets that
rate on connect), HOME_POSITION at 0.5 Hz, and MAVSDK's 20 Hz resending of the last offboard
setpoint.
"""

from __future__ import annotations

import asyncio
from typing import TextIO

from sim.config import Fault, FleetConfig
from sim.fleet import Fleet
from sim.link import Endpoint

GRID_HZ = 100.0  # the telemetry grid; every stream rate divides it
RESEND_EVERY = 5  # 20 Hz: MAVSDK resends the latest offboard setpoint
SLOW_EVERY = 100  # 1 Hz: HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE
HOME_EVERY = 200  # 0.5 Hz
# The simulator starts this long after the loop: the agents' 50 Hz ticks fall on multiples of
# 10 ms of virtual time, and a grid in phase with them would hand every tick a sample exactly
# one period (20 ms) old; on the wire the two clocks are unrelated and a sample is 0-20 ms old
# (12.5 ms on average measured in `cpf fleet --sim`). So the grid sits 7.5 ms after the ticks.
# (At other control rates a tick's sample age is one constant, set by where the ticks fall on
# the grid, not spread as on the wire.)
PHASE_S = 0.0075


class _NullSocket:
    """Stands in for the simulator's UDP sockets: sends go nowhere."""

    def sendto(self, data: bytes, address: object) -> int:
        return len(data)

    def close(self) -> None:
        pass

    def fileno(self) -> int:
        return -1


class _SocketlessFleet(Fleet):
    def _socket(self, port: int):
        return _NullSocket()


class World:
    """Vehicles, physics and what they stream, on `loop`'s clock (module docstring)."""

    def __init__(
        self,
        cfg: FleetConfig,
        loop: asyncio.AbstractEventLoop,
        truth_log: TextIO | None = None,
        truth_rate_hz: float = 20.0,
        phase_s: float = PHASE_S,
    ) -> None:
        self.loop = loop
        self.fleet = _SocketlessFleet(cfg, log=truth_log, log_rate_hz=truth_rate_hz)
        self.t0_s = loop.time() + phase_s  # virtual time of simulation time 0
        self.links: list = []  # InProcessVehicle, in the fleet file's order
        self._k = 0
        self._timer: asyncio.TimerHandle | None = None

    @property
    def sim_t_s(self) -> float:
        return self.fleet.t_s

    def endpoint(self, sysid: int) -> Endpoint:
        return self.fleet.endpoint(sysid)

    def sync(self) -> None:
        """Step the physics up to now (virtual time)."""
        self.fleet.advance(self.loop.time() - self.t0_s)

    def inject(self, fault: Fault) -> None:
        """A fault from now on (`sim.fleet.Fleet.inject`: push, gust, link_outage, ...)."""
        self.sync()
        self.fleet.inject(fault)

    def start(self) -> None:
        if self._timer is None:
            self._timer = self.loop.call_at(self.t0_s, self._tick)

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def close(self) -> None:
        """Stop streaming and stop writing the truth log (the vehicles can still be stepped)."""
        self.stop()
        self.fleet._log = None

    def _tick(self) -> None:
        k = self._k
        self.sync()
        slow = k % SLOW_EVERY == 0
        home, resend = k % HOME_EVERY == 0, k % RESEND_EVERY == 0
        for link in self.links:
            if slow:
                link.on_heartbeat()
                link.on_sys_status()
                link.on_extended_sys_state()
            if k % link.position_every == 0:
                link.on_position()
            if home:
                link.on_home()
            if resend:
                link.resend()
        self._k = k + 1
        self._timer = self.loop.call_at(self.t0_s + self._k / GRID_HZ, self._tick)
