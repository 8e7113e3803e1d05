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

Blocking (`agent.inprocess.blocking`): every callback runs inside `blocking.timed`, which
records how long it held the loop's thread, computing or waiting of its own accord, but not
the time the operating system ran someone else; `loop.blocking` keeps the worst of each kind,
and `assert_not_blocked(loop, 0.05)` is the check tests make.

`VirtualClock` is the `agent.runtime.clock.Clock` of this loop: monotonic = virtual seconds,
wall = a fixed recorded epoch + virtual seconds.
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from agent.inprocess.blocking import LOOK_S, Blocking, check, timed

T = TypeVar("T")

# A fixed wall-clock epoch for virtual runs (2026-01-01T00:00:00Z), so event logs and START
# epochs are the same from run to run; recorded in the report.
DEFAULT_EPOCH_WALL_S = 1767225600.0


class VirtualDeadlock(RuntimeError):
    """Nothing is scheduled and nothing can wake the loop: the virtual world is stuck."""


class _VirtualSelector(selectors.DefaultSelector):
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

    def __init__(self, start_s: float = 0.0, idle_real_s: float = 5.0) -> None:
        self._virtual_s = float(start_s)
        self.idle_real_s = idle_real_s
        self.blocking = Blocking()
        super().__init__(_VirtualSelector(self))

    def time(self) -> float:
        return self._virtual_s

    def advance_to(self, t_s: float) -> None:
        """Virtual time never goes back."""
        if t_s > self._virtual_s:
            self._virtual_s = t_s

    def call_soon(self, callback, *args, context=None):
        return super().call_soon(timed, self.blocking, callback, *args, context=context)

    def call_at(self, when, callback, *args, context=None):
        return super().call_at(when, timed, self.blocking, callback, *args, context=context)

    def call_soon_threadsafe(self, callback, *args, context=None):
        return super().call_soon_threadsafe(timed, self.blocking, callback, *args, context=context)

    def run_in_executor(self, executor, func, *args):
        """Run `func(*args)` now, on this thread (module docstring); the future is done."""
        future: asyncio.Future = self.create_future()
        try:
            future.set_result(func(*args))
        except BaseException as exc:  # handed to whoever awaits it
            future.set_exception(exc)
        return future


def assert_not_blocked(loop: VirtualTimeLoop, limit_s: float = 0.05) -> None:
    """AssertionError if one callback of `loop` held its thread (computing, or waiting of its
    own accord) for longer than `limit_s` (`agent.inprocess.blocking`)."""
    check(loop.blocking, limit_s)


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
    "DEFAULT_EPOCH_WALL_S", "LOOK_S", "Blocking", "VirtualClock", "VirtualDeadlock",
    "VirtualTimeLoop", "assert_not_blocked", "run_virtual",
]  # fmt: skip
