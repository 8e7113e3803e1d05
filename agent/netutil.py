"""Free loopback ports for tests and for `cpf fleet`, so runs never clash with each other or
with a PX4 SITL on its default ports (14540+k, 14550).

A port found free is handed to a process that binds it a moment later, so two pickers running
side by side could be handed the same one. Normally the kernel picks (port 0) from its
ephemeral range. Under pytest-xdist (`PYTEST_XDIST_WORKER` = gw0, gw1, ..., inherited by every
process a test starts) each worker instead counts through its own block of `WORKER_SPAN`
ports below the ephemeral range, from `WORKER_BASE` on: workers never pick each other's ports,
nor one the kernel hands out for an outgoing connection, and one process does not pick the same
port twice until it has used its whole block. It counts in steps of `STRIDE`, not 1, so the
ports just above one it handed out (where a simulator given one port for several vehicles
sends the others' traffic) are not the next it hands out. Every candidate is still bound once
to check it is free.
"""

from __future__ import annotations

import itertools
import os
import socket
from collections.abc import Iterator

LOOPBACK = "127.0.0.1"
WORKER_BASE = 20000  # below Linux's default ephemeral range (32768-60999)
WORKER_SPAN = 1000  # ports per xdist worker: gw0 20000-20999, gw1 21000-21999, ...
WORKERS = 12  # blocks below 32000: scripts/test runs at most this many workers; gw12 and on
# get the kernel's ports (sharing a block, a port handed out but not yet bound could be handed
# out again)
STRIDE = 37  # prime to WORKER_SPAN, so the count visits every port of the block once
_PX4_PORTS = range(14500, 14601)


def _worker_block() -> range | None:
    """This process's block of ports under pytest-xdist, or None (the kernel picks)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if not worker.startswith("gw") or not worker[2:].isdigit() or int(worker[2:]) >= WORKERS:
        return None  # beyond the blocks (scripts/test -n 16): the kernel's range, no one's block
    start = WORKER_BASE + int(worker[2:]) * WORKER_SPAN
    return range(start, start + WORKER_SPAN)


_counter: Iterator[int] | None = None
_counter_block: range | None = None


def _next_in_block(block: range) -> int:
    """The next port of `block` for this process, cycling; processes of one worker start at
    different places (by PID) so that a test and the `cpf fleet` it starts rarely meet."""
    global _counter, _counter_block
    if _counter is None or _counter_block != block:
        first = (os.getpid() * 7919) % len(block)
        span = len(block)
        _counter = itertools.cycle([block[(first + STRIDE * k) % span] for k in range(span)])
        _counter_block = block
    return next(_counter)


def _bindable(port: int, kind: int, host: str) -> bool:
    with socket.socket(socket.AF_INET, kind) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
        return True


def free_port(kind: int = socket.SOCK_DGRAM, host: str = LOOPBACK) -> int:
    """One port that is free now on `host` (UDP by default)."""
    block = _worker_block()
    if block is None:
        with socket.socket(socket.AF_INET, kind) as sock:
            sock.bind((host, 0))
            return int(sock.getsockname()[1])
    for _ in range(len(block)):
        port = _next_in_block(block)
        if _bindable(port, kind, host):
            return port
    raise OSError(f"no free port in {block.start}-{block.stop - 1} on {host}")


def free_udp_block(count: int, host: str = LOOPBACK, attempts: int = 200) -> int:
    """The first of `count` consecutive UDP ports that are all free, avoiding 14500-14600."""
    for _ in range(attempts):
        base = free_port(socket.SOCK_DGRAM, host)
        block = _worker_block()
        if block is not None and base + count > block.stop:
            continue  # would run into the next worker's block
        if base + count > 65535 or base + count > _PX4_PORTS.start and base < _PX4_PORTS.stop:
            continue
        socks: list[socket.socket] = []
        try:
            for k in range(count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind((host, base + k))
            return base
        except OSError:
            continue
        finally:
            for sock in socks:
                sock.close()
    raise OSError(f"no block of {count} free UDP ports on {host}")


def free_tcp_port(host: str = LOOPBACK) -> int:
    return free_port(socket.SOCK_STREAM, host)
