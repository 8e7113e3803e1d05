"""Free loopback ports for tests and for `cpf fleet`, so runs never clash with each other or
with a PX4 SITL on its default ports (14540+k, 14550)."""

from __future__ import annotations

import socket

LOOPBACK = "127.0.0.1"


def free_port(kind: int = socket.SOCK_DGRAM, host: str = LOOPBACK) -> int:
    """One port the kernel says is free now on `host` (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def free_udp_block(count: int, host: str = LOOPBACK, attempts: int = 200) -> int:
    """The first of `count` consecutive UDP ports that are all free, avoiding 14500-14600."""
    for _ in range(attempts):
        base = free_port(socket.SOCK_DGRAM, host)
        if base + count > 65535 or 14500 <= base + count and base <= 14600:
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
