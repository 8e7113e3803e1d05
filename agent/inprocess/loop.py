"""Virtual time for asyncio: an event loop whose clock only moves when nothing is ready.

`VirtualTimeLoop` is a `SelectorEventLoop` whose `time()` is a virtual number of seconds.
Its selector never sleeps: when no callback is ready and no descriptor is readable, it moves
virtual time forward to the earliest timer instead of waiting for it, so `asyncio.sleep`,
`asyncio.timeout`, `wait_for` and the agent's `Ticker` all run on virtual time, as fast as the
CPU allows. Callbacks run in the order their virtual deadlines and `call_soon` order give,
whatever the real time they take: the same inputs give the same run.

Two things would make a run depend on real time, and are closed off here:
- `run_in_executor` (and so `asyncio.to_thread`) runs the function at once on the loop's own
  thread and returns a finished future: a worker thread's result would otherwise arrive at
  a virtual time decided by the scheduler of the operating system;
- with no timer and nothing ready the loop would wait for a real event that nothing in a
  virtual world can produce: it waits `idle_real_s` of real time for a thread's wake-up, then
  raises `VirtualDeadlock` rather than hang.

Blocking: every callback's REAL duration (perf_counter) is measured; `blocking.worst_s` and
`blocking.worst` (what ran) record the longest. `assert_not_blocked(loop, 0.05)` is the
opt-in check tests can make (a callback that blocks on the real loop blocks every agent).

`VirtualClock` is the `agent.runtime.clock.Clock` of this loop: monotonic = virtual seconds,
wall = a fixed recorded epoch + virtual seconds.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar

T = TypeVar("T")

# A fixed wall-clock epoch for virtual runs (2026-01-01T00:00:00Z), so event logs and START
# epochs are the same from run to run; recorded in the report.
DEFAULT_EPOCH_WALL_S = 1767225600.0


class VirtualDeadlock(RuntimeError):
    """Nothing is scheduled and nothing can wake the loop: the virtual world is stuck."""


@dataclass
class Blocking:
    """The longest real time one callback of the loop took."""

    worst_s: float = 0.0
    worst: str = ""
    callbacks: int = 0


class _VirtualSelector(selectors.DefaultSelector):  # type: ignore[misc,valid-type]
    """The platform selector, polled without waiting; a wait becomes a jump of virtual time."""

    def __init__(self, loop: VirtualTimeLoop) -> None:
        super().__init__()
        self._loop = loop

    def select(self, timeout: float | None = None) -> list[Any]:
        ready = super().select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:  # no timer at all: only a thread or a signal can wake us
            ready = super().select(self._loop.idle_real_s)
            if not ready:
                raise VirtualDeadlock(
                    "virtual-time loop: no timer, nothing ready, nothing readable "
                    f"for {self._loop.idle_real_s:g} s of real time"
                )
            return ready
        self._loop.advance_to(self._loop.time() + timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An asyncio loop on virtual time (module docstring)."""

    def __init__(self, start_s: float = 0.0, idle_real_s: float = 5.0,
                 blocking_clock: Callable[[], float] = time.perf_counter) -> None:  # fmt: skip
        """`blocking_clock`: what a callback's duration is measured on (`time.thread_time`
        leaves out the time another process had the CPU, on a loaded machine)."""
        self._virtual_s = float(start_s)
        self.idle_real_s = idle_real_s
        self.blocking = Blocking()
        self._blocking_clock = blocking_clock
        super().__init__(_VirtualSelector(self))

    def time(self) -> float:
        return self._virtual_s

    def advance_to(self, t_s: float) -> None:
        """Virtual time never goes back."""
        if t_s > self._virtual_s:
            self._virtual_s = t_s

    # Every callback runs inside `_timed`, which measures its real duration.
    def _timed(self, callback: Callable[..., Any], *args: Any) -> None:
        clock = self._blocking_clock
        t0 = clock()
        try:
            callback(*args)
        finally:
            took = clock() - t0
            b = self.blocking
            b.callbacks += 1
            if took > b.worst_s:
                b.worst_s, b.worst = took, _describe(callback)

    def call_soon(self, callback, *args, context=None):  # type: ignore[no-untyped-def]
        return super().call_soon(self._timed, callback, *args, context=context)

    def call_at(self, when, callback, *args, context=None):  # type: ignore[no-untyped-def]
        return super().call_at(when, self._timed, callback, *args, context=context)

    def call_soon_threadsafe(self, callback, *args, context=None):  # type: ignore[no-untyped-def]
        return super().call_soon_threadsafe(self._timed, callback, *args, context=context)

    def run_in_executor(self, executor, func, *args):  # type: ignore[no-untyped-def]
        """Run `func(*args)` now, on this thread (module docstring); the future is done."""
        future: asyncio.Future = self.create_future()
        try:
            future.set_result(func(*args))
        except BaseException as exc:  # handed to whoever awaits it
            future.set_exception(exc)
        return future


def _describe(callback: Callable[..., Any]) -> str:
    owner = getattr(callback, "__self__", None)
    if isinstance(owner, asyncio.Task):
        coro = owner.get_coro()
        return f"task {owner.get_name()} ({getattr(coro, '__qualname__', coro)})"
    return getattr(callback, "__qualname__", repr(callback))


def assert_not_blocked(loop: VirtualTimeLoop, limit_s: float = 0.05) -> None:
    """AssertionError if one callback of `loop` ran longer than `limit_s` of real time."""
    b = loop.blocking
    if b.worst_s > limit_s:
        raise AssertionError(
            f"the event loop was blocked for {1000 * b.worst_s:.0f} ms by {b.worst} "
            f"(limit {1000 * limit_s:.0f} ms)"
        )


class VirtualClock:
    """`agent.runtime.clock.Clock` on a `VirtualTimeLoop`: wall = epoch + virtual time."""

    def __init__(self, loop: asyncio.AbstractEventLoop,
                 epoch_wall_s: float = DEFAULT_EPOCH_WALL_S) -> None:  # fmt: skip
        self.loop = loop
        self.epoch_wall_s = epoch_wall_s

    def wall_s(self) -> float:
        return self.epoch_wall_s + self.loop.time()

    def monotonic_s(self) -> float:
        return self.loop.time()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    async def sleep_until(self, monotonic_s: float) -> None:
        await asyncio.sleep(max(0.0, monotonic_s - self.loop.time()))


def run_virtual(
    main: Callable[[VirtualTimeLoop], Coroutine[Any, Any, T]],
    start_s: float = 0.0,
    **loop_options: Any,
) -> tuple[T, VirtualTimeLoop]:
    """Run `main(loop)` to completion on a fresh `VirtualTimeLoop(start_s, **loop_options)`;
    its result and the loop (closed; `loop.time()` and `loop.blocking` still readable)."""
    loop = VirtualTimeLoop(start_s, **loop_options)
    with asyncio.Runner(loop_factory=lambda: loop) as runner:
        result = runner.run(main(loop))
    return result, loop


__all__ = [
    "DEFAULT_EPOCH_WALL_S", "Blocking", "VirtualClock", "VirtualDeadlock",
    "VirtualTimeLoop", "assert_not_blocked", "run_virtual",
]  # fmt: skip
