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

Blocking: a callback blocks the loop (and so every agent on it) when it keeps the thread
for longer than a limit, and what counts is what the callback did, not what the machine did
to it. A callback counts as blocking when its thread's CPU time exceeds the limit (a runaway
computation), or when its real time does and the thread gave up the CPU of its own accord
during it (a voluntary context switch: a blocking sleep, recv, fsync or lock); a callback
that only waited for the CPU because the operating system ran someone else (involuntary
switches alone) does not, so a loaded machine does not fail the check. The measurement
reads `perf_counter` and one `getrusage(RUSAGE_THREAD)` around every callback, and a second
`getrusage` only for the few that took `LOOK_S` of real time (about 1.5 µs a callback);
`blocking` records the worst of each kind. Time the garbage collector spends inside a
callback is left out (and recorded as `gc_worst_s`): a full collection scans the whole heap of
the process, 40 ms of CPU in a test process that has imported matplotlib and scipy, whatever the
callback did. `assert_not_blocked(loop, 0.05)` is the check tests make. Without RUSAGE_THREAD
(not Linux) real time alone decides, as a fallback.

`VirtualClock` is the `agent.runtime.clock.Clock` of this loop: monotonic = virtual seconds,
wall = a fixed recorded epoch + virtual seconds.
"""

from __future__ import annotations

import asyncio
import gc
import selectors
import threading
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
    """What the loop's callbacks did to it (module docstring), each worst with what ran."""

    worst_s: float = 0.0  # the longest callback that blocked (CPU, or real time with a wait)
    worst: str = ""
    cpu_worst_s: float = 0.0  # the most CPU time of one callback
    cpu_worst: str = ""
    waited_worst_s: float = 0.0  # the longest real time of one that waited voluntarily
    waited_worst: str = ""
    # the longest real time of one that never waited of its own accord: its CPU time plus
    # the time the operating system ran others (not blocking, shown for what the machine did)
    descheduled_worst_s: float = 0.0
    descheduled_worst: str = ""
    gc_worst_s: float = 0.0  # the longest garbage collection within one callback (not counted)
    gc_worst: str = ""
    callbacks: int = 0
    looked_at: int = 0  # callbacks that took LOOK_S of real time or more

    def record(self, callback: Callable[..., Any], wall_s: float, cpu_s: float,
               voluntary: int, gc_s: float = 0.0) -> None:  # fmt: skip
        """One callback that took `wall_s` of real time and `cpu_s` of its thread's CPU
        (both without the `gc_s` the garbage collector took within it), with `voluntary`
        context switches (-1: unknown, real time decides)."""
        self.looked_at += 1
        if gc_s > self.gc_worst_s:
            self.gc_worst_s, self.gc_worst = gc_s, _describe(callback)
        if voluntary < 0:
            cpu_s, waited_s = wall_s, wall_s
        else:
            waited_s = wall_s if voluntary > 0 else 0.0
        if cpu_s > self.cpu_worst_s:
            self.cpu_worst_s, self.cpu_worst = cpu_s, _describe(callback)
        if waited_s > self.waited_worst_s:
            self.waited_worst_s, self.waited_worst = waited_s, _describe(callback)
        if not waited_s and wall_s > self.descheduled_worst_s:
            self.descheduled_worst_s, self.descheduled_worst = wall_s, _describe(callback)
        blocked_s = max(cpu_s, waited_s)
        if blocked_s > self.worst_s:
            kind = "waiting" if waited_s >= cpu_s else "computing"
            self.worst_s, self.worst = blocked_s, f"{_describe(callback)}, {kind}"


try:
    import resource

    _RUSAGE_THREAD: int | None = resource.RUSAGE_THREAD
except (ImportError, AttributeError):  # not Linux
    _RUSAGE_THREAD = None

LOOK_S = 0.001  # callbacks shorter than this in real time cannot have blocked for longer


class _GcTime(threading.local):
    """CPU seconds this thread has spent in the garbage collector (`gc.callbacks`)."""

    total_s = 0.0
    started_s = 0.0


_GC = _GcTime()


def _on_gc(phase: str, info: dict[str, int]) -> None:
    if phase == "start":
        _GC.started_s = time.thread_time()
    else:
        _GC.total_s += time.thread_time() - _GC.started_s


if _on_gc not in gc.callbacks:
    gc.callbacks.append(_on_gc)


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

    # Every callback runs inside `_timed`, which measures what it did (module docstring).
    def _timed(self, callback: Callable[..., Any], *args: Any) -> None:
        usage = _rusage()
        gc0 = _GC.total_s
        t0 = time.perf_counter()
        try:
            callback(*args)
        finally:
            wall_s = time.perf_counter() - t0
            self.blocking.callbacks += 1
            if wall_s >= LOOK_S:
                gc_s = _GC.total_s - gc0
                if usage is None:
                    self.blocking.record(callback, wall_s - gc_s, wall_s - gc_s, -1, gc_s)
                else:
                    after = _rusage()
                    assert after is not None
                    cpu_s = (after.ru_utime + after.ru_stime) - (usage.ru_utime + usage.ru_stime)
                    self.blocking.record(callback, wall_s - gc_s, cpu_s - gc_s,
                                         after.ru_nvcsw - usage.ru_nvcsw, gc_s)  # fmt: skip

    def call_soon(self, callback, *args, context=None):
        return super().call_soon(self._timed, callback, *args, context=context)

    def call_at(self, when, callback, *args, context=None):
        return super().call_at(when, self._timed, callback, *args, context=context)

    def call_soon_threadsafe(self, callback, *args, context=None):
        return super().call_soon_threadsafe(self._timed, callback, *args, context=context)

    def run_in_executor(self, executor, func, *args):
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


def _rusage() -> Any:
    """This thread's resource usage (CPU time, context switches), or None off Linux."""
    return None if _RUSAGE_THREAD is None else resource.getrusage(_RUSAGE_THREAD)


def assert_not_blocked(loop: VirtualTimeLoop, limit_s: float = 0.05) -> None:
    """AssertionError if one callback of `loop` blocked it (module docstring) for longer
    than `limit_s`: computed for longer, or waited voluntarily within a longer real time."""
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
    "DEFAULT_EPOCH_WALL_S", "LOOK_S", "Blocking", "VirtualClock", "VirtualDeadlock",
    "VirtualTimeLoop", "assert_not_blocked", "run_virtual",
]  # fmt: skip
