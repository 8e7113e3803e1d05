"""Free ports: under pytest-xdist each worker picks from its own block, never a bound port."""

import socket

from agent import netutil
from agent.netutil import LOOPBACK, free_port, free_tcp_port, free_udp_block


def test_without_xdist_the_kernel_picks(monkeypatch):
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((LOOPBACK, port))  # it was free


def test_each_xdist_worker_picks_in_its_own_block_and_skips_bound_ports(monkeypatch):
    blocks = {}
    for worker in ("gw0", "gw1", "gw3"):
        monkeypatch.setenv("PYTEST_XDIST_WORKER", worker)
        blocks[worker] = netutil._worker_block()
        picked = [free_port() for _ in range(20)] + [free_tcp_port()]
        assert all(p in blocks[worker] for p in picked)
        assert len(set(picked[:20])) == 20  # no port twice before the block is used up
        base = free_udp_block(5)
        assert base in blocks[worker] and base + 4 in blocks[worker]
    assert len({(b.start, b.stop) for b in blocks.values()}) == 3
    assert max(b.stop for b in blocks.values()) <= 32768  # below the ephemeral range
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw2")
    nxt = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind((LOOPBACK, nxt + 1))  # the next one in turn is taken by someone else
        assert free_port() not in (nxt, nxt + 1)
