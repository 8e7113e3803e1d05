"""How fast this machine runs Python right now: the benches print it beside their figures.

The load average does not show it. On the project's 2-core VM the same code has run at
different speeds at different times, up to three times slower, while the load average read
0.00 and no steal time was counted. So a bench figure means little without the machine's speed
at the time. `probe_ms()` times a fixed pure-Python float loop (3 M additions, one core) and
returns the best of three, in ms. The VM has read about 75 ms when fast and 200 ms when slow.
The loop does not show everything: an agent's cost has been seen to treble while the loop
slowed by a third, so `roundtrip_us()` also times what an agent does besides computing: a
message to another thread and back over a socket pair (two system calls and two thread wake-ups
each way), as CPU µs per round trip, the best of three runs of 3,000. Neither follows every
slow spell: for the agent, MAVSDK's own floor measured the same way and in the same run
(`scripts/bench-agent --floor`) is the better yardstick. `line()` is the printed form of both.
Run it as a script to print that line alone.
"""

from __future__ import annotations

import os
import socket
import threading
import time

LOOP = 3_000_000


def _loop() -> float:
    s = 0.0
    for i in range(LOOP):
        s += i * 0.5
    return s


def probe_ms(repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        _loop()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def _roundtrips(n: int) -> float:
    """CPU seconds of this process for `n` round trips to an echoing thread."""
    a, b = socket.socketpair()

    def echo() -> None:
        for _ in range(n):
            b.send(b.recv(64))

    t = threading.Thread(target=echo, name="hostspeed-echo")
    t.start()
    c0 = time.process_time()
    for _ in range(n):
        a.send(b"x")
        a.recv(64)
    cpu_s = time.process_time() - c0
    t.join()
    a.close()
    b.close()
    return cpu_s


def roundtrip_us(repeats: int = 3, n: int = 3000) -> float:
    return 1e6 * min(_roundtrips(n) for _ in range(repeats)) / n


def line() -> str:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    return (f"host speed probe {probe_ms():.0f} ms (3 M pure-Python additions, best of 3), "
            f"{roundtrip_us():.1f} µs CPU per thread round trip (lower is faster); load average "
            f"{load}")  # fmt: skip


if __name__ == "__main__":
    print(line())
