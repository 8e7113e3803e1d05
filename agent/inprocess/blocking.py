"""How long each callback of an event loop held the loop's thread, and the check tests make.

A callback blocks the loop (and so every agent on it) when it holds the thread for longer than
a limit: computing (a runaway computation) or waiting of its own accord (a blocking sleep,
recv, fsync or lock). What counts is what the callback did, not what the machine did to it: a
callback that was only kept off the CPU while the operating system ran someone else did not
block anything the agents could have used, so a loaded machine does not fail the check.

    held = real time - time spent runnable, waiting for a CPU - time in the garbage collector
    (only its CPU time if it made no voluntary context switch: it never waited of its own accord)

On Linux `/proc/thread-self/schedstat` gives the thread's CPU time and the time it has waited,
runnable, for a CPU (`run_delay`): one `pread` (2-3 µs on a VM, a third of a short callback's
cost) opens a window, and one after each of the few callbacks that took `LOOK_S` of real time
or more closes it. A window opened less than `REUSE_S` of real time before a callback started
is that callback's too (on virtual time callbacks run back to back, tens of µs apart): what
such a callback is measured by is the window, from its opening to the callback's end, so what
ran in it before the callback (other callbacks, the loop's own work) is counted with it. That
never hides a block and adds at most `REUSE_S` to one. A window in which the thread made no
voluntary context switch (`getrusage`'s `ru_nvcsw`, read beside each schedstat sample) holds
only its CPU time: on a loaded virtual machine the hypervisor can stop the whole virtual CPU
for tens of milliseconds, which the guest sees as real time passing with the thread neither
running, nor runnable, nor asleep (a 16 ms "hold" of `_set_result_unless_cancelled`, with no
switch and no CPU time, under eight spinning processes). The cost: a second system call per
window (about 3 µs here), and a nap of an earlier callback in a reused window makes the
hypervisor's time count again for this one (never less than before). Where that file cannot be read,
`getrusage(RUSAGE_THREAD)` decides as the rule of thumb does, over the callback alone (a window
of its own: another callback's nap must not make this one's descheduled time count): real time
counts if the thread made a voluntary context switch during the callback (`ru_nvcsw`: it
slept), else its CPU time (a callback with involuntary switches alone was descheduled); without
either, real time.

Time the garbage collector spends inside a callback is left out (recorded as `gc_worst_s`): a
full collection scans the whole heap of the process, about 40 ms of CPU in a test process that
has imported matplotlib and scipy, whatever the callback did.
"""

from __future__ import annotations

import asyncio
import gc
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

try:
    import resource

    _RUSAGE_THREAD: int | None = resource.RUSAGE_THREAD
except (ImportError, AttributeError):  # not Linux
    _RUSAGE_THREAD = None

LOOK_S = 0.001  # a callback shorter than this in real time cannot have held the thread longer
REUSE_S = 0.0005  # a window of counters opened less than this before a callback serves it too
SCHEDSTAT = "/proc/thread-self/schedstat"  # "cpu_ns run_delay_ns timeslices" of this thread


class _Fd:
    """A raw descriptor closed when the last reference goes: with its thread's locals."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def __del__(self) -> None:
        os.close(self.fd)


class _Thread(threading.local):
    """Per thread: its schedstat file (opened by the thread itself) and its time in the GC."""

    def __init__(self) -> None:
        self.gc_total_s = 0.0
        self.gc_started_s = 0.0
        # The open window (module docstring): its counters, real time and GC total at opening.
        self.window: Any = None
        self.window_s = -math.inf
        self.window_gc_s = 0.0
        self.fd = -1
        self.rusage = _RUSAGE_THREAD  # getrusage's thread counters, if it gives them here
        if self.rusage is not None:
            try:
                resource.getrusage(self.rusage)
            except OSError:
                self.rusage = None
        try:
            self.holder = _Fd(os.open(SCHEDSTAT, os.O_RDONLY))
            int(os.pread(self.holder.fd, 64, 0).split()[1])
            self.fd = self.holder.fd
        except (OSError, IndexError, ValueError):
            pass


_THREAD = _Thread()


def _on_gc(phase: str, info: dict[str, int]) -> None:
    t = _THREAD
    if phase == "start":
        t.gc_started_s = time.thread_time()
    else:
        t.gc_total_s += time.thread_time() - t.gc_started_s


if _on_gc not in gc.callbacks:
    gc.callbacks.append(_on_gc)


def sample() -> Any:
    """This thread's counters now (schedstat bytes with its voluntary switches, schedstat bytes,
    a struct_rusage, or None)."""
    t = _THREAD
    if t.fd >= 0:
        stat = os.pread(t.fd, 64, 0)
        if t.rusage is None:
            return stat
        return stat, resource.getrusage(t.rusage).ru_nvcsw
    if t.rusage is not None:
        return resource.getrusage(t.rusage)
    return None


def gc_total_s() -> float:
    """CPU seconds this thread has spent in the garbage collector so far."""
    return _THREAD.gc_total_s


def measure(before: Any, after: Any, wall_s: float) -> tuple[float, float]:
    """(held_s, cpu_s) of a callback that took `wall_s` of real time between two samples."""
    if type(before) is tuple:  # schedstat and voluntary switches (a struct_rusage is a tuple too)
        held_s, cpu_s = measure(before[0], after[0], wall_s)
        return (held_s if after[1] > before[1] else cpu_s), cpu_s
    if isinstance(before, bytes):
        b, a = before.split(), after.split()
        cpu_s = (int(a[0]) - int(b[0])) * 1e-9
        runnable_s = (int(a[1]) - int(b[1])) * 1e-9
        return max(wall_s - runnable_s, cpu_s), cpu_s
    if before is not None:
        cpu_s = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
        return (wall_s if after.ru_nvcsw > before.ru_nvcsw else cpu_s), cpu_s
    return wall_s, wall_s


@dataclass
class Blocking:
    """What a loop's callbacks did to it (module docstring), each worst with what ran."""

    worst_s: float = 0.0  # the longest a callback held the thread (computing or waiting)
    worst: str = ""
    cpu_worst_s: float = 0.0  # the most CPU time of one callback
    cpu_worst: str = ""
    waited_worst_s: float = 0.0  # the longest one waited of its own accord (held - CPU)
    waited_worst: str = ""
    # the longest one was kept off the CPU by others (not counted: what the machine did)
    descheduled_worst_s: float = 0.0
    descheduled_worst: str = ""
    gc_worst_s: float = 0.0  # the longest garbage collection within one callback (not counted)
    gc_worst: str = ""
    callbacks: int = 0
    looked_at: int = 0  # callbacks that took LOOK_S of real time or more

    def record(self, callback: Callable[..., Any], wall_s: float, held_s: float, cpu_s: float,
               gc_s: float = 0.0) -> None:  # fmt: skip
        """One callback: `wall_s` of real time, of which it held the thread `held_s` and
        computed `cpu_s` (both including the `gc_s` the garbage collector took in it)."""
        self.looked_at += 1
        held_s, cpu_s = max(0.0, held_s - gc_s), max(0.0, cpu_s - gc_s)
        waited_s = max(0.0, held_s - cpu_s)
        what = _describe(callback)
        for name, value in (("gc", gc_s), ("cpu", cpu_s), ("waited", waited_s),
                            ("descheduled", wall_s - held_s - gc_s)):  # fmt: skip
            if value > getattr(self, f"{name}_worst_s"):
                setattr(self, f"{name}_worst_s", value)
                setattr(self, f"{name}_worst", what)
        if held_s > self.worst_s:
            kind = "waiting" if waited_s > cpu_s else "computing"
            self.worst_s, self.worst = held_s, f"{what}, {kind}"


def _describe(callback: Callable[..., Any]) -> str:
    owner = getattr(callback, "__self__", None)
    if isinstance(owner, asyncio.Task):
        coro = owner.get_coro()
        return f"task {owner.get_name()} ({getattr(coro, '__qualname__', coro)})"
    return getattr(callback, "__qualname__", repr(callback))


def timed(blocking: Blocking, callback: Callable[..., Any], *args: Any) -> None:
    """Run `callback(*args)` and record in `blocking` how long it held the thread (measured
    over the window it falls in: module docstring)."""
    t = _THREAD
    t0 = time.perf_counter()
    if t.fd < 0 or t0 - t.window_s >= REUSE_S:  # getrusage: a window per callback
        t.window, t.window_s, t.window_gc_s = sample(), t0, t.gc_total_s
    try:
        callback(*args)
    finally:
        t1 = time.perf_counter()
        blocking.callbacks += 1
        if t1 - t0 >= LOOK_S:
            after = sample()
            wall_s = t1 - t.window_s
            held_s, cpu_s = measure(t.window, after, wall_s)
            blocking.record(callback, wall_s, held_s, cpu_s, t.gc_total_s - t.window_gc_s)
            t.window, t.window_s, t.window_gc_s = after, time.perf_counter(), t.gc_total_s


def check(blocking: Blocking, limit_s: float = 0.05) -> None:
    """AssertionError if one callback held the thread (computing, or waiting of its own
    accord) for longer than `limit_s`."""
    if blocking.worst_s > limit_s:
        raise AssertionError(
            f"the event loop was blocked for {1000 * blocking.worst_s:.0f} ms by "
            f"{blocking.worst} (limit {1000 * limit_s:.0f} ms)"
        )
