"""Free ports: under pytest-xdist each worker picks from its own block, never a bound port."""

import re
import socket
from pathlib import Path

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
    block = netutil._worker_block()
    nxt = free_port()
    in_turn = block[(block.index(nxt) + netutil.STRIDE) % len(block)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind((LOOPBACK, in_turn))  # the next one in turn is taken by someone else
        assert free_port() not in (nxt, in_turn)


def test_every_worker_scripts_test_can_start_has_a_block_of_its_own(monkeypatch):
    # scripts/test starts at most `WORKERS` workers: each gets a block no other worker shares,
    # all below the kernel's ephemeral range (and above PX4 SITL's 18570+k).
    script = (Path(__file__).resolve().parents[1] / "scripts" / "test").read_text()
    (cap,) = re.findall(r"w > (\d+) \? \1 : w", script)
    assert int(cap) == netutil.WORKERS
    blocks = []
    for k in range(netutil.WORKERS):
        monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{k}")
        blocks.append(set(netutil._worker_block()))
    assert sum(len(b) for b in blocks) == len(set().union(*blocks))  # disjoint
    assert min(min(b) for b in blocks) >= 19000 and max(max(b) for b in blocks) < 32768
    monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{netutil.WORKERS}")  # more workers than blocks
    assert netutil._worker_block() is None  # the kernel picks, in no worker's block


def test_the_ports_just_above_a_pick_are_not_the_next_picks(monkeypatch):
    # `cpf sim --fleet` given one port for three vehicles sends to the next two as well: the
    # control port picked right after must not be one of them.
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw1")
    base = free_udp_block(1)
    later = [free_port() for _ in range(10)]
    assert all(not 0 <= p - base < 10 for p in later)
