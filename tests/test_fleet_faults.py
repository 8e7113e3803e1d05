"""Real processes (`cpf fleet --sim`: simulator, router, one agent each, real Zenoh and MAVLink):
kill -9 the router mid-flight; every agent logs the loss of the bus within 3 s (Zenoh drops a
client's remote liveliness tokens with its router), goes on on its estimates for
`faults.bus_lost_s`, then holds and lands; the simulator's own truth ends with every vehicle
landed and disarmed."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from agent.supervise import CPF

TRIO = Path(__file__).parent / "missions" / "trio.toml"


def _events(out: Path, vid: int) -> list[dict]:
    path = out / f"events-{vid}.jsonl"
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _children(pid: int) -> dict[int, str]:
    """The child processes of `pid` (ours: the fleet's), by PID, with their command lines."""
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    out = {}
    for kid in map(int, kids):
        try:
            out[kid] = Path(f"/proc/{kid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
    return out


@pytest.mark.e2e
def test_kill_9_the_router_every_agent_logs_the_bus_lost_then_lands(tmp_path):
    out = tmp_path / "fleet"
    proc = subprocess.Popen([*CPF, "fleet", str(TRIO), "--sim", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 150
        coordinating = lambda v: any(e["event"] == "transition" and e["to"] == "COORDINATING"  # noqa: E731
                                     for e in _events(out, v))  # fmt: skip
        while not all(coordinating(v) for v in (1, 2, 3)):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.2)
        time.sleep(3.0)
        (router,) = [pid for pid, cmd in _children(proc.pid).items() if " router " in cmd]
        os.kill(router, signal.SIGKILL)
        killed_wall_s = time.time()
        proc.wait(150)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(90)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    for vid in (1, 2, 3):
        evs = _events(out, vid)
        (bus,) = [e for e in evs if e["event"] == "bus_lost"]
        assert bus["wall_s"] - killed_wall_s <= 3.0
        abort = next(e for e in evs if e["event"] == "transition" and e["to"] == "ABORT")
        assert abort["kind"] == "bus" and abort["wall_s"] - bus["wall_s"] >= 5.0 - 0.1
        assert [e["to"] for e in evs if e["event"] == "transition"][-2:] == ["LAND", "DONE"]
    with (out / "sim-truth.csv").open() as f:
        last: dict[str, dict] = {}
        for row in csv.DictReader(f):
            last[row["sysid"]] = row
    assert sorted(last) == ["1", "2", "3"]
    assert all(r["armed"] == "0" and r["landed_state"] == "1" for r in last.values())
