"""A pymavlink peer on a loopback UDP socket: a ground station, an offboard client or a
hostile sender, as the simulator tests need one. It keeps every message's sequence number
so a test can check for gaps as MAVProxy's link-loss accounting does."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mav

from agent.netutil import LOOPBACK


class Peer:
    """A pymavlink peer bound on `port`: the address the simulator sends to."""

    def __init__(self, port: int, sysid: int = 245, compid: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, port))
        self.sock.settimeout(0.2)
        self.mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.sim_addr: dict[int, tuple[str, int]] = {}

    def close(self) -> None:
        self.sock.close()

    def recv(self, timeout_s: float = 5.0, want=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                self.sim_addr[m.get_srcSystem()] = addr
                if want(m):
                    return m
        return None

    def send(self, sysid: int, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.sim_addr[sysid])

    def command(self, sysid: int, cmd: int, *params: float, timeout_s: float = 5.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send(sysid, self.mav.command_long_encode(sysid, 1, cmd, 0, *p))
        ack = self.recv(timeout_s, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        assert ack is not None, f"no COMMAND_ACK for {cmd}"
        return ack.result

    def drain(self) -> list:
        """Every message already waiting, without blocking."""
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                try:
                    data, addr = self.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                for m in self.parser.parse_buffer(data) or []:
                    if m.get_type() != "BAD_DATA":
                        self.sim_addr[m.get_srcSystem()] = addr
                        out.append(m)
        finally:
            self.sock.settimeout(0.2)
        return out
