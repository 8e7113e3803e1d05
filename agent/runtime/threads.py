"""Threads of the vehicle link: a serial command thread, daemon-thread calls, the watchdog.

- `CommandThread`: one daemon thread running calls in order (an `Executor`). The MAVSDK
  adapter has two: one for commands that may take long (arm, takeoff, offboard start,
  parameters), and an urgent one for hold, land and offboard stop, so a hung call on the
  first cannot queue them behind it.
- `in_daemon_thread`: run one call in a fresh daemon thread and await it.
- `name_os_thread`: give the calling thread its Python name at the OS level too, so per-thread
  CPU (`/proc/<pid>/task/*/stat`, `top -H`, `scripts/bench-agent`) can tell ours apart from
  MAVSDK's and Zenoh's.
- `keep_thread_state`: a library thread that calls into Python often keeps its Python thread
  state between calls.
- `Watchdog`: a thread that holds the vehicle when the control loop stops kicking it. It
  measures REAL time on purpose: it exists to catch the event loop itself stalling, which a
  clock driven by that loop would not see. An agent on virtual time passes its own factory
  (`Agent(..., watchdog_factory=...)`) for a `WatchdogLike`.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import queue
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any, Protocol

_PR_SET_NAME = 15  # linux/prctl.h
_libc: Any = None


def name_os_thread(name: str | None = None) -> None:
    """Set the OS name of the calling thread to `name` or its Python name (first 15 bytes);
    Linux only, a no-op elsewhere or if libc refuses."""
    global _libc
    if not sys.platform.startswith("linux"):
        return
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        text = threading.current_thread().name if name is None else name
        _libc.prctl(_PR_SET_NAME, ctypes.c_char_p(text.encode("utf-8", "replace")[:15]), 0, 0, 0)
    except (OSError, AttributeError):
        pass


def keep_thread_state() -> None:
    """Keep the Python thread state of the calling thread, one Python did not start, for good.

    A ctypes callback on such a thread (MAVSDK's callback thread) runs between
    `PyGILState_Ensure` and `PyGILState_Release`, which create the thread's state and destroy
    it again on every call, frame stack included (one mmap and munmap per call). One more
    Ensure, never released, keeps it; called from within such a callback. The state is freed
    when the interpreter exits."""
    ctypes.pythonapi.PyGILState_Ensure()


class WatchdogLike(Protocol):
    """What the agent needs from a watchdog (`Watchdog`, or one on virtual time)."""

    fired_after_s: float | None

    def start(self) -> None: ...

    def kick(self) -> None: ...

    def stop(self) -> None: ...

    def join(self, timeout_s: float) -> None: ...


WatchdogFactory = Callable[[float, Callable[[float], None]], WatchdogLike]


class CommandThread(Executor):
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
        name_os_thread()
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


def in_daemon_thread(fn: Callable[[], Any]) -> asyncio.Future:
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
        name_os_thread()
        period = self.timeout_s / 4
        while not self._stop.wait(period):
            silent = time.monotonic() - self._last
            if silent > self.timeout_s:
                self.fired_after_s = silent
                self._on_stall(silent)
                return
