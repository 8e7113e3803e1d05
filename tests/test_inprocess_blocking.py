"""The virtual-time loop's blocking check (`agent.inprocess.loop`), which every in-process agent
test makes after its flight: a callback that sleeps or computes past the limit fails it, one
that the operating system only kept off the CPU (a loaded machine) does not."""

from __future__ import annotations

import asyncio
import gc
import os
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import pytest

from agent.inprocess import blocking
from agent.inprocess.blocking import Blocking, measure
from agent.inprocess.loop import assert_not_blocked, run_virtual


def _cpu_for(seconds: float) -> None:
    t0 = time.thread_time()
    while time.thread_time() - t0 < seconds:
        pass


def test_a_callback_that_sleeps_80_ms_blocks_the_loop():
    async def sleeps(loop):
        await asyncio.sleep(1.0)
        time.sleep(0.08)  # noqa: ASYNC251  (the blocking call the check must catch)

    _, loop = run_virtual(sleeps)
    with pytest.raises(AssertionError, match=r"blocked for \d+ ms by task .*sleeps.*waiting"):
        assert_not_blocked(loop, 0.05)
    assert loop.blocking.worst_s >= 0.08 and loop.blocking.waited_worst_s > 0.05
    if os.path.exists(blocking.SCHEDSTAT):  # Linux: it went through schedstat and the switches
        assert type(blocking.sample()) is tuple


def test_a_callback_that_computes_80_ms_blocks_the_loop():
    async def computes(loop):
        await asyncio.sleep(1.0)
        _cpu_for(0.08)

    _, loop = run_virtual(computes)
    with pytest.raises(AssertionError, match=r"blocked for \d+ ms by task .*computes.*computing"):
        assert_not_blocked(loop, 0.05)
    assert loop.blocking.worst_s >= 0.08 and loop.blocking.cpu_worst_s > 0.05


def test_short_sleeps_and_computations_pass():
    async def brief(loop):
        for _ in range(20):
            time.sleep(0.002)  # noqa: ASYNC251  (short: allowed)
            _cpu_for(0.002)
            await asyncio.sleep(0.1)

    _, loop = run_virtual(brief)
    assert_not_blocked(loop, 0.05)
    assert loop.blocking.callbacks > 20 and loop.blocking.looked_at >= 20


def test_time_in_the_garbage_collector_is_not_counted():
    heap = [[] for _ in range(300_000)]  # a full collection has these to scan

    async def collects(loop):
        await asyncio.sleep(1.0)
        gc.collect()

    _, loop = run_virtual(collects)
    b = loop.blocking
    assert b.gc_worst_s > 0.0 and "collects" in b.gc_worst
    assert_not_blocked(loop, b.gc_worst_s / 2)  # the collection is not the callback's work
    del heap


def test_held_time_leaves_out_the_time_spent_waiting_for_a_cpu():
    # schedstat: "cpu_ns run_delay_ns timeslices"; 200 ms of real time, 190 ms of it runnable
    # but not running, 10 ms on the CPU: held 10 ms, computing.
    held_s, cpu_s = measure(b"1000000 5000 3\n", b"11000000 190005000 9\n", 0.2)
    assert held_s == pytest.approx(0.01) and cpu_s == pytest.approx(0.01)
    # 60 ms of real time, 1 ms of CPU, never runnable-but-waiting: it slept 59 ms.
    held_s, cpu_s = measure(b"0 0 1\n", b"1000000 0 2\n", 0.06)
    assert held_s == pytest.approx(0.06) and cpu_s == pytest.approx(0.001)


def test_with_schedstat_time_neither_running_nor_runnable_counts_only_if_the_thread_slept():
    # 60 ms of real time, 1 ms of CPU, never runnable-but-waiting. With a voluntary switch it
    # slept 59 ms (held); without one, the hypervisor stopped the virtual CPU (not held).
    assert measure((b"0 0 1\n", 3), (b"1000000 0 2\n", 4), 0.06) == pytest.approx((0.06, 0.001))
    assert measure((b"0 0 1\n", 3), (b"1000000 0 2\n", 3), 0.06) == pytest.approx((0.001, 0.001))
    # Descheduled 190 ms, on the CPU 10 ms: 10 ms either way.
    assert measure((b"1000000 5000 3\n", 1), (b"11000000 190005000 9\n", 2), 0.2) == \
        pytest.approx((0.01, 0.01))  # fmt: skip


def test_without_schedstat_real_time_counts_only_with_a_voluntary_switch():
    def usage(cpu_s: float, voluntary: int) -> SimpleNamespace:
        return SimpleNamespace(ru_utime=cpu_s, ru_stime=0.0, ru_nvcsw=voluntary)

    assert measure(usage(1.0, 5), usage(1.01, 5), 0.2) == pytest.approx((0.01, 0.01))
    assert measure(usage(1.0, 5), usage(1.001, 6), 0.06) == pytest.approx((0.06, 0.001))
    assert measure(None, None, 0.07) == (0.07, 0.07)  # neither: real time


def test_the_worst_of_each_kind_is_kept_apart():
    b = Blocking()
    b.record(_cpu_for, wall_s=0.2, held_s=0.01, cpu_s=0.01)  # descheduled for 190 ms
    assert b.worst_s == 0.01 and b.descheduled_worst_s == pytest.approx(0.19)
    b.record(_cpu_for, wall_s=0.06, held_s=0.06, cpu_s=0.001)  # a 59 ms blocking recv
    assert b.worst_s == 0.06 and b.worst.endswith("waiting")
    b.record(_cpu_for, wall_s=0.3, held_s=0.07, cpu_s=0.07)  # computing, and descheduled
    assert b.worst_s == 0.07 and b.worst.endswith("computing")
    b.record(_cpu_for, wall_s=0.5, held_s=0.5, cpu_s=0.5, gc_s=0.45)  # mostly the collector
    assert b.worst_s == 0.07 and b.gc_worst_s == 0.45 and b.looked_at == 4


_DESCHEDULED = textwrap.dedent(
    """
    import asyncio, os, subprocess, sys, time
    from agent.inprocess import blocking
    from agent.inprocess.loop import assert_not_blocked, run_virtual

    cpu = {int(sys.argv[1])}
    if sys.argv[2] == "getrusage":  # as where /proc/thread-self/schedstat cannot be read
        blocking._THREAD.fd = -1
    os.sched_setaffinity(0, cpu)
    spin = f"import os; os.sched_setaffinity(0, {cpu}); print('spinning', flush=True)"
    hog = subprocess.Popen([sys.executable, "-c", spin + "\\nwhile True: pass"],
                           stdout=subprocess.PIPE, text=True)
    try:
        assert hog.stdout.readline() == "spinning\\n"
        os.nice(19)  # the hog, on the same CPU, gets almost all of it

        async def spins(loop):
            await asyncio.sleep(1.0)
            time.sleep(0.0001)  # noqa: ASYNC251  a nap in the callback just before
            await asyncio.sleep(0)
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 0.15:  # never sleeps: only descheduled
                pass

        _, loop = run_virtual(spins)
    finally:
        hog.kill()
        hog.wait()
    b = loop.blocking
    if sys.argv[2] == "schedstat":  # the nap's wait for the CPU after it woke is run_delay
        assert_not_blocked(loop, 0.05)
    # (with getrusage, the napping callback is held for all its real time, waiting behind the
    # hog after it woke included: the rule of thumb's known cost, since it did sleep)
    assert b.descheduled_worst_s >= 0.1 and b.cpu_worst_s < 0.05, b  # off the CPU, not held
    print("ok", b.cpu_worst_s, b.descheduled_worst_s)
    """
)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux CPU affinity")
@pytest.mark.parametrize("counters", ["schedstat", "getrusage"])
def test_a_callback_the_os_kept_off_the_cpu_does_not_block_the_loop(counters):
    """A callback that spins 150 ms of real time while a busier process has its CPU (pinned
    to one CPU beside a spinning process, at nice 19) used little CPU and never waited: it is
    not counted as holding the loop (the real time it took would fail the check), also right
    after a callback that napped (without schedstat, the nap's voluntary switch must not count
    for the spinning one; the napping callback itself then counts its real time, and waiting
    for the CPU after its nap can make that more than 50 ms, so only schedstat's run holds the
    whole check). In a child process, so the test's own process keeps its CPUs and priority."""
    cpu = min(os.sched_getaffinity(0))
    proc = subprocess.run([sys.executable, "-c", _DESCHEDULED, str(cpu), counters],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok ")
