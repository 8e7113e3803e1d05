"""`cpf router` and `cpf mission start|abort` as real processes over real Zenoh on loopback."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
import time

import pytest
from agent_util import cpf_here, stop_process, wait_for

from agent.netutil import free_tcp_port
from agent.runtime.bus import ZenohBus, ZenohSettings
from protocol import Kind, Receiver
from protocol import keys as keyexpr
from protocol.wire import mission_id_of_file

CPF = [sys.executable, "-m", "agent.cli"]
KEY_HEX = "ab" * 32


@pytest.fixture
def router():
    port = free_tcp_port()
    proc = subprocess.Popen(
        [*CPF, "router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert f"listening on tcp/127.0.0.1:{port}" in line, proc.stderr.read()
        yield proc, f"tcp/127.0.0.1:{port}"
    finally:
        stop_process(proc)


@pytest.mark.integration
async def test_mission_start_and_abort_reach_a_subscriber_through_the_router(router, tmp_path):
    proc, endpoint = router
    mission = tmp_path / "m.toml"
    mission.write_text('[mission]\nname = "ops"\nduration_s = 10.0\n')
    (tmp_path / "k.key").write_text(KEY_HEX)
    name, mid = mission_id_of_file(mission)
    rx = Receiver(mid, key=bytes.fromhex(KEY_HEX))
    got = []
    bus = ZenohBus(ZenohSettings(mode="client", connect=(endpoint,)))
    try:
        bus.subscribe(keyexpr.cmd(mid), lambda k, p: got.append(rx.accept(p)))
        bus.declare_alive(keyexpr.alive(mid, 4))
        await asyncio.sleep(0.3)
        t0 = time.time()
        start = await asyncio.create_subprocess_exec(
            *CPF,
            "mission",
            "start",
            str(mission),
            "--in-s",
            "5",
            "--connect",
            endpoint,
            "--key-file",
            str(tmp_path / "k.key"),
            "--repeat-s",
            "0.5",
            stdout=asyncio.subprocess.PIPE,
        )
        out, _ = await start.communicate()
        assert start.returncode == 0
        assert "agents alive: 4" in out.decode()
        await wait_for(lambda: any(m is not None and m.kind is Kind.START for m in got))
        first = next(m for m in got if m is not None)
        assert first.sender == 0 and t0 + 5 <= first.t_s <= time.time() + 5
        abort = await asyncio.create_subprocess_exec(
            *CPF,
            "mission",
            "abort",
            str(mission),
            "--connect",
            endpoint,
            "--key-file",
            str(tmp_path / "k.key"),
            "--repeat-s",
            "0.2",
            stdout=asyncio.subprocess.DEVNULL,
        )
        assert await abort.wait() == 0
        await wait_for(lambda: any(m is not None and m.kind is Kind.ABORT for m in got))
        # An operator without the key is not obeyed.
        rogue = await asyncio.create_subprocess_exec(
            *CPF,
            "mission",
            "abort",
            str(mission),
            "--connect",
            endpoint,
            "--repeat-s",
            "0.2",
            stdout=asyncio.subprocess.DEVNULL,
        )
        assert await rogue.wait() == 0
        await wait_for(lambda: rx.drops["bad_tag"] > 0)
    finally:
        bus.close()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 0
    assert "stopped" in proc.stdout.read()


def test_router_without_endpoints_says_what_to_give():
    proc = cpf_here("router")
    assert proc.returncode == 2
    assert "needs --listen ENDPOINT or --config FILE" in proc.stderr
