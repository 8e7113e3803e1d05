"""The fleet's supervisor (`agent.supervise`) and command repeater (`agent.repeat`) with real
child processes (small Python scripts): readiness from one JSON line, exits awaited, agents
stopped before the rest, SIGKILL for a child that ignores SIGTERM, and no child left behind
when the supervising code fails or is cancelled."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys

import pytest
from agent_util import gone, stop_process

from agent.netutil import free_port
from agent.repeat import repeat_until
from agent.supervise import CPF, Supervisor, first_of, ready_of
from protocol.errors import CpfError

PY = [sys.executable, "-c"]


def script(body: str) -> list[str]:
    return [*PY, "import json, os, signal, sys, time\n" + body]


READY = 'print("booting"); print(json.dumps({"ready": "thing", "port": 4242}), flush=True)\n'


def test_a_ready_line_is_one_json_object_with_a_ready_key():
    assert ready_of(b'{"ready": "sim", "vehicles": {}}') == {"ready": "sim", "vehicles": {}}
    assert ready_of("cpf router: listening on tcp/127.0.0.1:7447") is None
    assert ready_of(b'{"not": "ready"}') is None
    assert ready_of(b"{broken") is None
    assert ready_of(b"[1, 2]") is None


async def test_start_returns_the_ready_line_and_logs_all_output(tmp_path):
    async with Supervisor(tmp_path) as sup:
        child = await sup.start(
            "thing", script(READY + 'print("after", flush=True); time.sleep(30)'), ready="thing"
        )
        assert child.ready == {"ready": "thing", "port": 4242}
        assert child.running()
        for _ in range(100):
            if "after" in (tmp_path / "thing.log").read_text():
                break
            await asyncio.sleep(0.02)
    assert child.returncode == -signal.SIGTERM  # stopped by the supervisor, by its PID
    text = (tmp_path / "thing.log").read_text()
    assert text.startswith("booting\n") and '"port": 4242' in text and "after" in text


async def test_a_child_that_dies_before_it_is_ready_is_named_with_its_log(tmp_path):
    async with Supervisor(tmp_path) as sup:
        with pytest.raises(CpfError, match=r"sim exited with 3 before it was ready:\n.*no socket"):
            await sup.start("sim", script('print("no socket"); sys.exit(3)'), ready="sim")
        with pytest.raises(CpfError, match="expected a 'router' ready line"):
            await sup.start("other", script(READY + "time.sleep(30)"), ready="router")
        with pytest.raises(CpfError, match="printed no ready line within 0.5 s"):
            await sup.start("mute", script("time.sleep(30)"), ready="mute", timeout_s=0.5)
    assert all(gone(pid) for pid in sup.pids())


async def test_the_first_exit_is_awaited_not_polled(tmp_path):
    async with Supervisor(tmp_path) as sup:
        slow = await sup.start("agent-1", script("time.sleep(30)"))
        quick = await sup.start("agent-2", script("sys.exit(7)"))
        first = await asyncio.wait_for(sup.first_exit([slow, quick]), 20)
        assert first is quick and quick.returncode == 7 and slow.running()
    assert not slow.running()


async def test_agents_are_stopped_and_gone_before_the_rest_is_signalled(tmp_path):
    flag = tmp_path / "agent-landed"
    agent = script(
        f"def land(*_):\n    time.sleep(0.3); open({str(flag)!r}, 'w').close(); sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, land)\n" + READY + "time.sleep(30)"
    )
    sim = script(
        "def stop(*_):\n"
        f"    print('agent landed first' if os.path.exists({str(flag)!r}) else 'too early',"
        " flush=True); sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, stop)\n" + READY + "time.sleep(30)"
    )
    async with Supervisor(tmp_path) as sup:
        await sup.start("sim", sim, ready="thing")
        await sup.start("agent-1", agent, ready="thing")
        await sup.stop_all(agent_timeout_s=20)
    assert "agent landed first" in (tmp_path / "sim.log").read_text()


async def test_a_child_that_ignores_sigterm_is_killed_after_the_bound(tmp_path):
    stubborn = script("signal.signal(signal.SIGTERM, signal.SIG_IGN)\n" + READY + "time.sleep(60)")
    async with Supervisor(tmp_path) as sup:
        child = await sup.start("agent-1", stubborn, ready="thing")
        await asyncio.wait_for(sup.stop_all(agent_timeout_s=0.2, escalate_s=0.2), 30)
    assert child.returncode == -signal.SIGKILL and gone(child.pid)


async def test_no_child_outlives_a_failure_or_a_cancellation(tmp_path):
    pids: list[int] = []
    with pytest.raises(RuntimeError, match="supervising code failed"):
        async with Supervisor(tmp_path / "a") as sup:
            (tmp_path / "a").mkdir()
            pids += [(await sup.start(f"agent-{k}", script("time.sleep(60)"))).pid for k in (1, 2)]
            raise RuntimeError("supervising code failed")
    started = asyncio.Event()

    async def supervised() -> None:
        (tmp_path / "b").mkdir()
        async with Supervisor(tmp_path / "b") as sup:
            pids.append((await sup.start("router", script("time.sleep(60)"))).pid)
            started.set()
            await asyncio.sleep(60)

    task = asyncio.create_task(supervised())
    await asyncio.wait_for(started.wait(), 20)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    for _ in range(200):  # SIGKILL was sent on the way out; the kernel reaps asynchronously
        if all(gone(pid) for pid in pids):
            break
        await asyncio.sleep(0.02)
    assert len(pids) == 3 and all(gone(pid) for pid in pids)


async def test_a_command_is_repeated_until_its_effect_is_seen_and_no_longer():
    sent: list[int] = []
    seen = await repeat_until(lambda: sent.append(1), lambda: len(sent) >= 3, max_s=30, every_s=0)
    assert seen and len(sent) == 3
    sent.clear()
    seen = await repeat_until(lambda: sent.append(1), lambda: False, max_s=0.2, every_s=0.01)
    assert not seen and len(sent) >= 2  # bounded: gave up, and said so
    sent.clear()
    stop = asyncio.Event()
    stop.set()
    assert not await repeat_until(lambda: sent.append(1), lambda: False, max_s=30, stop=stop)
    assert len(sent) == 1


async def test_first_of_names_the_winner_and_cancels_the_rest():
    never = asyncio.Event()
    loser = asyncio.ensure_future(never.wait())
    assert await first_of(30, done=asyncio.sleep(0, "yes"), other=loser) == ("done", "yes")
    await asyncio.sleep(0)
    assert loser.cancelled()  # nothing is left waiting behind the fleet's back
    assert await first_of(0.01, other=never.wait()) == ("timeout", None)


def test_ready_lines_of_the_real_router_and_simulator(tmp_path):
    """`cpf router --ready-json` on port 0 and `cpf sim --ready-json` (links on ephemeral
    ports): the sockets they name are the ones they bound."""
    router = subprocess.Popen(
        [*CPF, "router", "--listen", "tcp/127.0.0.1:0", "--ready-json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    sim = subprocess.Popen(
        [*CPF, "sim", "--vehicles", "2", "--ready-json", "--control-port", str(free_port()),
         "--offboard-base-port", "1", "--gcs-port", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        doc = ready_of(router.stdout.readline())
        assert doc is not None and doc["ready"] == "router"
        (endpoint,) = doc["listen"]
        port = int(endpoint.rsplit(":", 1)[1])
        assert endpoint.startswith("tcp/127.0.0.1:") and port != 0
        socket.create_connection(("127.0.0.1", port), timeout=5).close()  # it is listening
        lines = [sim.stdout.readline() for _ in range(3)]
        doc = ready_of(lines[2])
        assert doc is not None and doc["ready"] == "sim" and set(doc["vehicles"]) == {"1", "2"}
        assert doc["vehicles"]["2"]["sends_to"] == "127.0.0.1:2"
        host, control = doc["control"].removeprefix("udp://").rsplit(":", 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(5)
            s.sendto(json.dumps({"cmd": "stats"}).encode(), (host, int(control)))
            assert set(json.loads(s.recv(65535))["vehicles"]) == {"1", "2"}
    finally:
        stop_process(router)
        stop_process(sim)
