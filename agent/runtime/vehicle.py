"""The link to one PX4 vehicle over MAVSDK 4.1: `MavsdkVehicle`, a `VehicleLink`.

MAVSDK 4.x on PyPI is a ctypes binding; its asyncio wrappers run every call in the event
loop's default thread pool, where a few slow commands (arm, takeoff, a parameter read) were
measured to stall the offboard setpoints behind them for seconds. So this adapter uses the
synchronous plugin objects and threads of its own (`agent.runtime.threads`):

- no thread for offboard setpoints: `send_setpoint` calls MAVSDK's `set_*` on the caller's
  thread (the event loop), where it only queues one MAVLink message; handing each setpoint to
  a thread of its own cost ~0.4 % of a core at 50 Hz in wake-ups alone (issue 11). A `set_*`
  that hung would stall the loop, which the watchdog catches (HOLD from its own thread). The
  call is the C function itself, without the binding's per-call objects (`mavsdk_offboard`).
- `cpf-command`: arm, takeoff, offboard start, parameters, one at a time.
- `cpf-urgent`: hold, land and offboard stop, one at a time, on their own path: a call hung on
  `cpf-command` (an arm or a parameter read nobody answers) cannot queue them behind it. The
  call already inside MAVSDK there is not stopped: its own retransmissions may still reach the
  autopilot after the HOLD or LAND (the agent judges the outcome from telemetry, and a landing
  not confirmed in time is reported as such).

Every `set_*` makes MAVSDK resend that setpoint at 20 Hz from its own thread until
`offboard.stop()`, and a `set_*` after `stop()` starts the resending again. So
`stop_offboard()` (and the watchdog's `hold_now()`) first closes the gate for new setpoints,
waits for a send in flight, and only then calls `offboard.stop()`, which ends the resending
and asks HOLD; `start_offboard()` opens the gate again.

Telemetry subscriptions (position-velocity NED, home, health, landed state, armed, flight mode,
connection) run on MAVSDK's threads; position-velocity NED is asked at half the control rate and
the streams nobody reads are stopped (`mavsdk_telemetry.request_stream_rates`). Each sample
replaces the immutable `VehicleState` snapshot (`agent.runtime.link`) as a whole under a lock,
stamped with the injected clock, so the loop reads one consistent snapshot; the time of the
newest position sample tells the agent whether the link is alive. The watchdog alone measures
real time: it exists to catch the event loop itself stalling. `hold_now()` is synchronous and
safe from any thread, for the watchdog that catches a stalled event loop (MAVSDK would
otherwise keep resending the last setpoint at 20 Hz).

One `Mavsdk` instance per process, with the agent's own MAVLink system id.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from agent.runtime.clock import Clock, WallClock
from agent.runtime.link import (
    POSITION_RATE_HZ,
    VehicleDenied,
    VehicleLink,
    VehicleRefused,
    VehicleState,
)
from agent.runtime.mavsdk_offboard import SetpointCall, setpoint_call
from agent.runtime.mavsdk_telemetry import TelemetryFeed, request_stream_rates, route_mavsdk_log
from agent.runtime.threads import CommandThread, Watchdog, in_daemon_thread
from protocol.errors import LinkLost
from protocol.frames import xyz

__all__ = [
    "MavsdkVehicle", "VehicleDenied", "VehicleLink", "VehicleRefused", "VehicleState", "Watchdog",
]


OFFBOARD_PRIME_SETPOINTS = 25  # hold-here setpoints streamed before OFFBOARD is asked ...
OFFBOARD_PRIME_PERIOD_S = 0.05  # ... at 20 Hz (PX4 wants more than 2 Hz)

# MAVSDK ActionResults that are the autopilot's own "no" (a COMMAND_ACK with a failure result);
# the others (TIMEOUT, NO_SYSTEM, CONNECTION_ERROR, UNKNOWN) leave open whether it acted.
_DENIED = frozenset({
    "BUSY", "COMMAND_DENIED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN", "COMMAND_DENIED_NOT_LANDED",
    "UNSUPPORTED", "FAILED", "INVALID_ARGUMENT", "PARAMETER_ERROR",
})  # fmt: skip


class MavsdkVehicle:
    """`VehicleLink` over MAVSDK 4.1 (ctypes), one vehicle per process."""

    def __init__(
        self,
        url: str,
        *,
        own_system_id: int = 245,
        command_timeout_s: float = 10.0,
        log: Callable[[str, str], None] | None = None,
        log_least: str = "warn",
        clock: Clock | None = None,
    ):
        """`log(level, text)` receives MAVSDK's warnings and errors (from its threads);
        its chatter below WARN is dropped unless `log_least` is "debug" (everything)."""
        self.url = url
        self._log = log
        self._log_least = log_least
        self.own_system_id = own_system_id
        self.command_timeout_s = command_timeout_s
        self.clock = clock or WallClock()  # stamps telemetry (thread-safe to read)
        self._tel = TelemetryFeed(self.clock)
        self.setpoints_sent = 0
        self.setpoint_errors = 0
        self.last_setpoint_error = ""
        self.stream_rates: dict[str, str] = {}  # MAVSDK setter → "ok" or the refusal
        self._mavsdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._param: Any = None
        self._commands = CommandThread("cpf-command")
        self._urgent = CommandThread("cpf-urgent")  # hold, land, offboard stop
        self._gate_closed = False  # set by stop_offboard: no setpoint reaches MAVSDK any more
        self._send_lock = threading.Lock()  # held by a send_setpoint: the gate and its set_*
        self._set_setpoint: SetpointCall | None = None  # MAVSDK's set_* (`mavsdk_offboard`)

    # --- connection and telemetry ------------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """The newest telemetry snapshot (replaced whole from MAVSDK's threads)."""
        return self._tel.state

    async def connect(self, timeout_s: float, position_hz: float = POSITION_RATE_HZ) -> None:
        """Open the MAVLink connection, wait for the autopilot, subscribe to telemetry, ask
        for position-velocity NED at `position_hz` (a refused rate is logged as a warning:
        the autopilot's default rate is then what arrives)."""
        from mavsdk.asyncio import Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.component_type import ComponentType

        route_mavsdk_log(self._log, self._log_least)
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        config.system_id = self.own_system_id
        self._mavsdk = Mavsdk(config)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as exc:
            raise LinkLost(f"cannot open MAVLink connection {self.url}: {exc}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise LinkLost(f"no autopilot heard on {self.url} within {timeout_s:g} s")
        self._system = system._system
        await self._run_command(
            lambda: self._attach(position_hz),
            what="attaching the plugins and asking for stream rates",
        )

    def _attach(self, position_hz: float) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        self._action = Action(self._system)
        self._offboard = Offboard(self._system)
        self._set_setpoint = setpoint_call(self._offboard)
        tel = Telemetry(self._system)
        self._tel.update(connected=True)
        self._telemetry = tel
        self._tel.subscribe(tel, self._system)
        self.stream_rates = request_stream_rates(tel, position_hz)
        refused = {setter: why for setter, why in self.stream_rates.items() if why != "ok"}
        if refused and self._log is not None:
            self._log("warn", f"the autopilot refused stream rates (its defaults apply): {refused}")

    # --- commands (cpf-command thread) -------------------------------------------------------

    async def _run_command(
        self, fn: Callable[[], Any], *, urgent: bool = False, what: str | None = None
    ) -> Any:
        """`fn` on the command thread (or the urgent one), bounded by `command_timeout_s`; a
        timeout's error names `what` the command does (`fn`'s name if not given)."""
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(self._urgent if urgent else self._commands, fn)
        try:
            async with asyncio.timeout(self.command_timeout_s):
                return await future
        except TimeoutError:
            raise VehicleRefused(
                f"{what or getattr(fn, '__name__', 'command')} not acknowledged within "
                f"{self.command_timeout_s:g} s"
            ) from None

    async def _action_call(self, name: str, *args: Any, urgent: bool = False) -> None:
        from mavsdk.plugins.action import ActionError

        def call() -> None:
            try:
                getattr(self._action, name)(*args)
            except ActionError as exc:
                denied = getattr(exc.result, "name", "") in _DENIED
                raise (VehicleDenied if denied else VehicleRefused)(f"{name}: {exc}") from None

        await self._run_command(call, urgent=urgent, what=name)

    async def arm(self) -> None:
        await self._action_call("arm")

    async def takeoff(self, altitude_m: float) -> None:
        await self._action_call("set_takeoff_altitude", float(altitude_m))
        await self._action_call("takeoff")

    async def start_offboard(self, pos_ned_m: np.ndarray, yaw_deg: float) -> None:
        """Stream a hold-here setpoint for a second (PX4 enters OFFBOARD only while setpoints
        have been arriving at more than 2 Hz), then switch to OFFBOARD."""
        from mavsdk.plugins.offboard import OffboardError

        self._gate_closed = False
        zero = np.zeros(3)
        for _ in range(OFFBOARD_PRIME_SETPOINTS):
            self.send_setpoint(pos_ned_m, zero, zero, yaw_deg)
            await self.clock.sleep(OFFBOARD_PRIME_PERIOD_S)

        def start() -> None:
            try:
                self._offboard.start()
            except OffboardError as exc:
                raise VehicleRefused(f"offboard start: {exc}") from None

        await self._run_command(start, what="offboard start")

    def _close_gate(self, wait_s: float = 1.0) -> None:
        """No more setpoints to MAVSDK: wait (at most `wait_s`) for a send in flight. A send
        that takes the lock after this looks at the gate under it and finds it closed."""
        self._gate_closed = True
        if self._send_lock.acquire(timeout=wait_s):
            self._send_lock.release()

    def _stop_stream_and_hold(self) -> None:
        """Gate closed, then `offboard.stop()`: MAVSDK stops resending and asks HOLD. If that
        HOLD is refused, `action.hold()` once more. Raises VehicleRefused if neither is acked."""
        from mavsdk.plugins.action import ActionError
        from mavsdk.plugins.offboard import OffboardError

        self._close_gate()
        if self._offboard is None:
            raise VehicleRefused("offboard stop: not connected")
        try:
            self._offboard.stop()
            return
        except OffboardError as exc:
            first = exc
        try:
            self._action.hold()
        except ActionError as exc:
            raise VehicleRefused(f"offboard stop: {first}; hold: {exc}") from None

    async def stop_offboard(self) -> None:
        """Stop the setpoint stream (ours and MAVSDK's 20 Hz resending) and hold."""
        self._close_gate(0.0)  # at once, even if a command thread is busy
        await self._run_command(self._stop_stream_and_hold, urgent=True, what="offboard stop")

    async def hold(self) -> None:
        await self._action_call("hold", urgent=True)

    def systems_heard(self) -> int | None:
        """How many MAVLink systems MAVSDK has discovered on this link (one: the autopilot),
        or None before `connect`. A diagnostic for a lost link: two or more say another
        system's MAVLink reached this agent, one that the autopilot's went quiet."""
        if self._mavsdk is None:
            return None
        try:
            return int(self._mavsdk._mavsdk.system_count())  # the binding's C call, no wait
        except Exception:  # a diagnostic never fails the path that asks for it
            return None

    def hold_now(self) -> bool:
        """Stop the setpoint stream and command HOLD from the calling thread, bypassing the
        command threads and the event loop (the watchdog's path). True if acked."""
        if self._action is None:
            return False
        try:
            self._stop_stream_and_hold()
            return True
        except Exception:  # last-resort path, report and carry on
            return False

    async def land(self) -> None:
        await self._action_call("land", urgent=True)

    async def _param_call(self, label: str, what: str, call: Callable[[Any], Any]) -> Any:
        """`call(param_plugin)` on the command thread (bounded by `command_timeout_s`);
        VehicleRefused naming `what` if the autopilot does not answer it."""
        from mavsdk.plugins.param import Param, ParamError

        def run() -> Any:
            if self._param is None:
                self._param = Param(self._system)
            try:
                return call(self._param)
            except ParamError as exc:
                raise VehicleRefused(f"{what}: {exc}") from None

        return await self._run_command(run, what=label)

    async def get_param_float(self, name: str) -> float:
        """One autopilot parameter through MAVSDK's param plugin."""
        read = lambda p: float(p.get_param_float(name))  # noqa: E731
        return await self._param_call(f"reading {name}", name, read)

    async def get_param_int(self, name: str) -> int:
        """An integer parameter (PX4's INT32 ones, e.g. COM_OBL_RC_ACT)."""
        read = lambda p: int(p.get_param_int(name))  # noqa: E731
        return await self._param_call(f"reading {name}", name, read)

    async def set_param_int(self, name: str, value: int) -> None:
        """Set an integer parameter, acknowledged by the autopilot's PARAM_VALUE."""
        what = f"{name} = {value}"
        await self._param_call(f"setting {name}", what, lambda p: p.set_param_int(name, int(value)))

    # --- setpoints (on the caller's thread) ---------------------------------------------------

    def send_setpoint(
        self,
        pos_ned_m: np.ndarray,
        vel_ned_m_s: np.ndarray,
        acc_ned_m_s2: np.ndarray,
        yaw_deg: float,
    ) -> None:
        """Send a position-velocity-acceleration NED setpoint (MAVSDK queues one MAVLink
        message). Dropped after `stop_offboard()` until the next `start_offboard()`."""
        with self._send_lock:  # (a Condition and a flag cost ~2 µs a tick more)
            if self._gate_closed:
                return
            try:
                if self._set_setpoint is None:
                    raise LinkLost("not connected")
                (pn, pe, pd), (vn, ve, vd), (an, ae, ad) = (
                    xyz(pos_ned_m), xyz(vel_ned_m_s), xyz(acc_ned_m_s2))  # fmt: skip
                self._set_setpoint(pn, pe, pd, vn, ve, vd, an, ae, ad, float(yaw_deg))
                self.setpoints_sent += 1
            except Exception as exc:  # counted; the agent watches the link
                self.setpoint_errors += 1
                self.last_setpoint_error = str(exc)

    # --- shutdown ----------------------------------------------------------------------------

    async def close(self, timeout_s: float = 15.0) -> None:
        """Stop the threads and release MAVSDK, within `timeout_s`. Does not command the
        vehicle. A command still in flight (MAVSDK times out its retries by itself) ends
        before MAVSDK is destroyed under it."""
        self._commands.shutdown(wait=False, cancel_futures=True)
        self._urgent.shutdown(wait=False, cancel_futures=True)
        mavsdk, self._mavsdk = self._mavsdk, None
        try:
            async with asyncio.timeout(timeout_s):
                await in_daemon_thread(self._commands.join)
                await in_daemon_thread(self._urgent.join)
                if mavsdk is not None:
                    await in_daemon_thread(mavsdk.destroy)
        except TimeoutError:
            if self._log is not None:
                self._log("error", f"MAVSDK did not shut down within {timeout_s:g} s")
