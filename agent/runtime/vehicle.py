"""The link to one PX4 vehicle: a `VehicleLink` protocol and its MAVSDK 4.1 adapter.

MAVSDK 4.x on PyPI is a ctypes binding; its asyncio wrappers run every call in the event
loop's default thread pool, where a few slow commands (arm, takeoff, a parameter read) were
measured to stall the offboard setpoints behind them for seconds. So this adapter uses the
synchronous plugin objects and two threads of its own:

- `cpf-setpoint`: sends offboard setpoints. `send_setpoint` never blocks: it stores the newest
  setpoint and wakes the thread, which always sends the latest one (older ones are dropped).
- `cpf-command`: arm, takeoff, offboard start/stop, hold, land, rate requests, one at a time.

Every `set_*` makes MAVSDK resend that setpoint at 20 Hz from its own thread until
`offboard.stop()`, and a `set_*` after `stop()` starts the resending again. So
`stop_offboard()` (and the watchdog's `hold_now()`) first closes the gate for new setpoints,
drops the pending one, waits for a send in flight, and only then calls `offboard.stop()`,
which ends the resending and asks HOLD; `start_offboard()` opens the gate again.

Telemetry subscriptions (position-velocity NED, home, health, landed state, armed, flight mode,
connection) run on MAVSDK's threads; each replaces the immutable `VehicleState` snapshot
(`agent.runtime.link`) as a whole under a lock, stamped with the injected clock, so the loop
reads one consistent snapshot; the time of the newest position sample tells the agent whether
the link is alive. The watchdog alone measures real time: it exists to catch the event loop
itself stalling. `hold_now()` is synchronous and safe from any thread, for the watchdog that
catches a stalled event loop (MAVSDK would otherwise keep resending the last setpoint at 20 Hz).

One `Mavsdk` instance per process, with the agent's own MAVLink system id.
"""

from __future__ import annotations

import asyncio
import dataclasses
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any

import numpy as np

from agent.runtime.clock import Clock, WallClock
from agent.runtime.link import LANDED_NAMES, VehicleLink, VehicleState
from protocol.errors import CpfError, LinkLost
from protocol.frames import Geodetic

__all__ = [
    "MavsdkVehicle", "VehicleDenied", "VehicleLink", "VehicleRefused", "VehicleState", "Watchdog",
]


class VehicleRefused(CpfError, RuntimeError):
    """The autopilot refused or did not acknowledge a command."""


class VehicleDenied(VehicleRefused):
    """The autopilot answered the command with a refusal: it did not take effect."""


# MAVSDK ActionResults that are the autopilot's own "no" (a COMMAND_ACK with a failure result);
# the others (TIMEOUT, NO_SYSTEM, CONNECTION_ERROR, UNKNOWN) leave open whether it acted.
_DENIED = frozenset({
    "BUSY", "COMMAND_DENIED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN", "COMMAND_DENIED_NOT_LANDED",
    "UNSUPPORTED", "FAILED", "INVALID_ARGUMENT", "PARAMETER_ERROR",
})  # fmt: skip


class _CommandThread(Executor):
    """One daemon thread running calls in order. Not a ThreadPoolExecutor: its threads are
    joined at interpreter exit, so one MAVSDK call that never returns (a command in flight
    when the link died) would keep the process from exiting."""

    def __init__(self, name: str) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        self._queue.put((future, fn, args, kwargs))
        return future

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            future, fn, args, kwargs = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # handed to the awaiting side
                future.set_exception(exc)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if cancel_futures:
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    item[0].cancel()
        self._queue.put(None)
        if wait:
            self.join()

    def join(self, timeout_s: float | None = None) -> None:
        self._thread.join(timeout_s)


def _in_daemon_thread(fn: Callable[[], Any]) -> asyncio.Future:
    """Run `fn` in a fresh daemon thread; the future may be abandoned (a timeout) without
    keeping the process alive, unlike `asyncio.to_thread`."""
    loop = asyncio.get_running_loop()
    future = loop.create_future()

    def settle(result: Any, error: BaseException | None) -> None:
        if future.done():
            return
        if error is None:
            future.set_result(result)
        else:
            future.set_exception(error)

    def run() -> None:
        try:
            outcome: tuple[Any, BaseException | None] = (fn(), None)
        except BaseException as exc:
            outcome = (None, exc)
        try:
            loop.call_soon_threadsafe(settle, *outcome)
        except RuntimeError:  # the loop is closed: nobody waits any more
            pass

    threading.Thread(target=run, name="cpf-close", daemon=True).start()
    return future


def _route_mavsdk_log(sink: Callable[[str, str], None] | None, least: str = "warn") -> None:
    from mavsdk.logging import LogLevel, log_subscribe

    threshold = LogLevel.DEBUG if least == "debug" else LogLevel.WARN

    def on_log(level: Any, message: str, _file: Any, _line: int) -> bool:
        if sink is not None and level >= threshold:
            sink(level.name.lower(), message)
        return True  # never MAVSDK's own printing to stdout

    log_subscribe(on_log)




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
        self._state = VehicleState()
        self._state_lock = threading.Lock()
        self.setpoints_sent = 0
        self.setpoint_errors = 0
        self.last_setpoint_error = ""
        self._mavsdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._param: Any = None
        self._commands = _CommandThread("cpf-command")
        self._pending: tuple[Any, ...] | None = None
        self._pending_lock = threading.Condition()
        self._setpoint_thread: threading.Thread | None = None
        self._closing = False
        self._gate_closed = False  # set by stop_offboard: no setpoint reaches MAVSDK any more
        self._sending = False  # the worker is inside a set_* call

    # --- connection and telemetry ------------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        """The newest telemetry snapshot (replaced whole from MAVSDK's threads)."""
        return self._state

    def _update(self, **fields: Any) -> None:
        with self._state_lock:
            self._state = dataclasses.replace(self._state, **fields)

    async def connect(self, timeout_s: float) -> None:
        """Open the MAVLink connection, wait for the autopilot, subscribe to telemetry."""
        from mavsdk.asyncio import Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.component_type import ComponentType

        _route_mavsdk_log(self._log, self._log_least)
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
        await self._run_command(self._attach)
        self._setpoint_thread = threading.Thread(
            target=self._setpoint_worker, name="cpf-setpoint", daemon=True
        )
        self._setpoint_thread.start()

    def _attach(self) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        self._action = Action(self._system)
        self._offboard = Offboard(self._system)
        self._telemetry = tel = Telemetry(self._system)
        now = self.clock.monotonic_s
        self._update(connected=True)

        def on_pv(pv: Any, _ud: Any) -> None:
            p, v = pv.position, pv.velocity
            with self._state_lock:
                st = self._state
                self._state = dataclasses.replace(
                    st,
                    pos_ned_m=np.array([p.north_m, p.east_m, p.down_m]),
                    vel_ned_m_s=np.array([v.north_m_s, v.east_m_s, v.down_m_s]),
                    pos_monotonic_s=now(),
                    pos_samples=st.pos_samples + 1,
                )

        def on_home(home: Any, _ud: Any) -> None:
            local = [home.local_north_m, home.local_east_m, home.local_down_m]
            self._update(
                home_local_ned_m=np.nan_to_num(np.array(local, dtype=float)),
                home=Geodetic(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m),
            )

        def on_health(h: Any, _ud: Any) -> None:
            self._update(
                local_position_ok=bool(h.is_local_position_ok),
                global_position_ok=bool(h.is_global_position_ok),
                home_position_ok=bool(h.is_home_position_ok),
                armable=bool(h.is_armable),
            )

        def on_landed(value: Any, _ud: Any) -> None:
            name = LANDED_NAMES.get(int(value), "unknown")
            self._update(landed=name, landed_monotonic_s=now())

        def on_armed(value: Any, _ud: Any) -> None:
            self._update(armed=bool(value), armed_monotonic_s=now())

        def on_mode(value: Any, _ud: Any) -> None:
            self._update(flight_mode=getattr(value, "name", str(value)), mode_monotonic_s=now())

        def on_connected(connected: bool, _ud: Any) -> None:
            self._update(connected=bool(connected))

        tel.subscribe_position_velocity_ned(on_pv)
        tel.subscribe_home(on_home)
        tel.subscribe_health(on_health)
        tel.subscribe_landed_state(on_landed)
        tel.subscribe_armed(on_armed)
        tel.subscribe_flight_mode(on_mode)
        self._system.subscribe_is_connected(on_connected)
        for setter in (tel.set_rate_position_velocity_ned,):
            try:
                setter(50.0)
            except Exception:  # an autopilot may refuse rate requests
                pass

    # --- commands (cpf-command thread) -------------------------------------------------------

    async def _run_command(self, fn: Callable[[], Any]) -> Any:
        loop = asyncio.get_running_loop()
        future = loop.run_in_executor(self._commands, fn)
        try:
            async with asyncio.timeout(self.command_timeout_s):
                return await future
        except TimeoutError:
            raise VehicleRefused(
                f"{getattr(fn, '__name__', 'command')} not acknowledged within "
                f"{self.command_timeout_s:g} s"
            ) from None

    async def _action_call(self, name: str, *args: Any) -> None:
        from mavsdk.plugins.action import ActionError

        def call() -> None:
            try:
                getattr(self._action, name)(*args)
            except ActionError as exc:
                denied = getattr(exc.result, "name", "") in _DENIED
                raise (VehicleDenied if denied else VehicleRefused)(f"{name}: {exc}") from None

        call.__name__ = name
        await self._run_command(call)

    async def arm(self) -> None:
        await self._action_call("arm")

    async def takeoff(self, altitude_m: float) -> None:
        await self._action_call("set_takeoff_altitude", float(altitude_m))
        await self._action_call("takeoff")

    async def start_offboard(self, pos_ned_m: np.ndarray, yaw_deg: float) -> None:
        """Stream a hold-here setpoint for a second (PX4 enters OFFBOARD only while setpoints
        have been arriving at more than 2 Hz), then switch to OFFBOARD."""
        from mavsdk.plugins.offboard import OffboardError

        with self._pending_lock:
            self._gate_closed = False
        zero = np.zeros(3)
        for _ in range(25):
            self.send_setpoint(pos_ned_m, zero, zero, yaw_deg)
            await asyncio.sleep(0.05)

        def start() -> None:
            try:
                self._offboard.start()
            except OffboardError as exc:
                raise VehicleRefused(f"offboard start: {exc}") from None

        await self._run_command(start)

    def _close_gate(self, wait_s: float = 1.0) -> None:
        """No more setpoints to MAVSDK: drop the pending one, wait for a send in flight."""
        with self._pending_lock:
            self._gate_closed = True
            self._pending = None
            self._pending_lock.wait_for(lambda: not self._sending, wait_s)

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
        self._close_gate(0.0)  # at once, even if the command thread is busy
        await self._run_command(self._stop_stream_and_hold)

    async def hold(self) -> None:
        await self._action_call("hold")

    def hold_now(self) -> bool:
        """Stop the setpoint stream and command HOLD from the calling thread, bypassing the
        command thread and the event loop (the watchdog's path). True if acked."""
        if self._action is None:
            return False
        try:
            self._stop_stream_and_hold()
            return True
        except Exception:  # last-resort path, report and carry on
            return False

    async def land(self) -> None:
        await self._action_call("land")

    async def get_param_float(self, name: str) -> float:
        """One autopilot parameter through MAVSDK's param plugin, on the command thread (so
        bounded by `command_timeout_s`); VehicleRefused if it cannot be read."""
        from mavsdk.plugins.param import Param, ParamError

        def get() -> float:
            if self._param is None:
                self._param = Param(self._system)
            try:
                return float(self._param.get_param_float(name))
            except ParamError as exc:
                raise VehicleRefused(f"{name}: {exc}") from None

        get.__name__ = f"reading {name}"
        return await self._run_command(get)

    async def get_param_int(self, name: str) -> int:
        """`get_param_float` for an integer parameter (PX4's INT32 ones, e.g. COM_OBL_RC_ACT)."""
        from mavsdk.plugins.param import Param, ParamError

        def get() -> int:
            if self._param is None:
                self._param = Param(self._system)
            try:
                return int(self._param.get_param_int(name))
            except ParamError as exc:
                raise VehicleRefused(f"{name}: {exc}") from None

        get.__name__ = f"reading {name}"
        return await self._run_command(get)

    async def set_param_int(self, name: str, value: int) -> None:
        """Set an integer autopilot parameter, acknowledged by the autopilot's PARAM_VALUE."""
        from mavsdk.plugins.param import Param, ParamError

        def put() -> None:
            if self._param is None:
                self._param = Param(self._system)
            try:
                self._param.set_param_int(name, int(value))
            except ParamError as exc:
                raise VehicleRefused(f"{name} = {value}: {exc}") from None

        put.__name__ = f"setting {name}"
        await self._run_command(put)

    # --- setpoints (cpf-setpoint thread) -----------------------------------------------------

    def send_setpoint(
        self,
        pos_ned_m: np.ndarray,
        vel_ned_m_s: np.ndarray,
        acc_ned_m_s2: np.ndarray,
        yaw_deg: float,
    ) -> None:
        """Queue the newest position-velocity-acceleration NED setpoint; never blocks. Dropped
        after `stop_offboard()` until the next `start_offboard()`."""
        with self._pending_lock:
            if self._gate_closed:
                return
            self._pending = (
                tuple(float(x) for x in pos_ned_m),
                tuple(float(x) for x in vel_ned_m_s),
                tuple(float(x) for x in acc_ned_m_s2),
                float(yaw_deg),
            )
            self._pending_lock.notify_all()

    def _setpoint_worker(self) -> None:
        from mavsdk.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw

        while True:
            with self._pending_lock:
                while self._pending is None and not self._closing:
                    self._pending_lock.wait()
                if self._closing:
                    return
                (pn, pe, pd), (vn, ve, vd), (an, ae, ad), yaw = self._pending
                self._pending = None
                self._sending = True
            try:
                self._offboard.set_position_velocity_acceleration_ned(
                    PositionNedYaw(pn, pe, pd, yaw),
                    VelocityNedYaw(vn, ve, vd, yaw),
                    AccelerationNed(an, ae, ad),
                )
                self.setpoints_sent += 1
            except Exception as exc:  # counted; the agent watches the link
                self.setpoint_errors += 1
                self.last_setpoint_error = str(exc)
            finally:
                with self._pending_lock:
                    self._sending = False
                    self._pending_lock.notify_all()

    # --- shutdown ----------------------------------------------------------------------------

    async def close(self, timeout_s: float = 15.0) -> None:
        """Stop the threads and release MAVSDK, within `timeout_s`. Does not command the
        vehicle. A command still in flight (MAVSDK times out its retries by itself) ends
        before MAVSDK is destroyed under it."""
        with self._pending_lock:
            self._closing = True
            self._pending_lock.notify_all()
        self._commands.shutdown(wait=False, cancel_futures=True)
        mavsdk, self._mavsdk = self._mavsdk, None
        try:
            async with asyncio.timeout(timeout_s):
                if self._setpoint_thread is not None:
                    await _in_daemon_thread(lambda: self._setpoint_thread.join(2.0))
                await _in_daemon_thread(self._commands.join)
                if mavsdk is not None:
                    await _in_daemon_thread(mavsdk.destroy)
        except TimeoutError:
            if self._log is not None:
                self._log("error", f"MAVSDK did not shut down within {timeout_s:g} s")


class Watchdog:
    """A thread that calls `on_stall` once if `kick()` is not called for `timeout_s`.

    The control loop kicks it every tick; if the event loop stalls (a blocking call, a
    runaway computation), the vehicle would keep flying the last setpoint that MAVSDK keeps
    resending, so the watchdog stops that stream and commands HOLD from its own thread.
    """

    def __init__(self, timeout_s: float, on_stall: Callable[[float], None]) -> None:
        self.timeout_s = timeout_s
        self._on_stall = on_stall
        self._last = time.monotonic()
        self._stop = threading.Event()
        self.fired_after_s: float | None = None
        self._thread = threading.Thread(target=self._run, name="cpf-watchdog", daemon=True)

    def start(self) -> None:
        self._last = time.monotonic()
        self._thread.start()

    def kick(self) -> None:
        self._last = time.monotonic()

    def stop(self) -> None:
        """Never blocks (it is called on the event loop); `join` waits for a hold in flight."""
        self._stop.set()

    def join(self, timeout_s: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        period = self.timeout_s / 4
        while not self._stop.wait(period):
            silent = time.monotonic() - self._last
            if silent > self.timeout_s:
                self.fired_after_s = silent
                self._on_stall(silent)
                return
