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

import pytest

from agent.inprocess.loop import Blocking, assert_not_blocked, run_virtual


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
    assert loop.blocking.waited_worst_s >= 0.08


def test_a_callback_that_computes_80_ms_blocks_the_loop():
    async def computes(loop):
        await asyncio.sleep(1.0)
        _cpu_for(0.08)

    _, loop = run_virtual(computes)
    with pytest.raises(AssertionError, match=r"blocked for \d+ ms by task .*computes.*computing"):
        assert_not_blocked(loop, 0.05)
    assert loop.blocking.cpu_worst_s >= 0.08 and loop.blocking.waited_worst_s == 0.0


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


def test_real_time_counts_only_with_a_voluntary_wait_or_as_cpu():
    b = Blocking()
    b.record(_cpu_for, wall_s=0.2, cpu_s=0.01, voluntary=0)  # descheduled only
    assert b.worst_s == 0.01 and b.descheduled_worst_s == 0.2  # its CPU, not its 200 ms
    b.record(_cpu_for, wall_s=0.06, cpu_s=0.001, voluntary=1)  # a 60 ms blocking recv
    assert b.worst_s == 0.06 and b.worst.endswith("waiting")
    b.record(_cpu_for, wall_s=0.3, cpu_s=0.07, voluntary=0)  # computing, and descheduled
    assert b.worst_s == 0.07 and b.worst.endswith("computing")
    assert b.descheduled_worst_s == 0.3 and b.looked_at == 3


_DESCHEDULED = textwrap.dedent(
    """
    import asyncio, os, subprocess, sys, time
    from agent.inprocess.loop import assert_not_blocked, run_virtual

    cpu = {int(sys.argv[1])}
    os.sched_setaffinity(0, cpu)
    spin = f"import os; os.sched_setaffinity(0, {cpu}); print('spinning', flush=True)"
    hog = subprocess.Popen([sys.executable, "-c", spin + "\\nwhile True: pass"],
                           stdout=subprocess.PIPE, text=True)
    try:
        assert hog.stdout.readline() == "spinning\\n"
        os.nice(19)  # the hog, on the same CPU, gets almost all of it

        async def spins(loop):
            await asyncio.sleep(1.0)
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 0.15:  # never sleeps: only descheduled
                pass

        _, loop = run_virtual(spins)
    finally:
        hog.kill()
        hog.wait()
    b = loop.blocking
    assert_not_blocked(loop, 0.05)
    assert b.descheduled_worst_s >= 0.15 and b.cpu_worst_s < 0.05, b
    print("ok", b.cpu_worst_s, b.descheduled_worst_s)
    """
)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs Linux CPU affinity")
def test_a_callback_the_os_kept_off_the_cpu_does_not_block_the_loop():
    """A callback that spins 150 ms of real time while a busier process has its CPU (pinned
    to one CPU beside a spinning process, at nice 19) used little CPU and never waited: the
    check passes. In a child process, so the test's own process keeps its CPUs and priority."""
    cpu = min(os.sched_getaffinity(0))
    proc = subprocess.run([sys.executable, "-c", _DESCHEDULED, str(cpu)], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ok ")
