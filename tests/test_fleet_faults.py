"""Real processes (`cpf fleet --sim`: simulator, router, one agent each, real Zenoh and MAVLink),
two faults in one flight of the trio (plus an edge: vehicle 3 also hears vehicle 2):

1. SIGSTOP agent 2 for 2 s: the others mark it silent within `faults.silent_after_s` (+ a
   status period) and vehicle 3 stops using its estimate (its `gamma_hat_2` column turns NaN);
   after SIGCONT its own watchdog has held it, it aborts, and the others lose it ("aborted")
   and, a spanning tree being left (1 → 3), go on coordinating;
2. then kill -9 the router: every agent still coordinating logs the loss of the bus within
   3 s (Zenoh drops a client's remote liveliness tokens with its router), goes on on its
   estimates for `faults.bus_lost_s` (2 s here, not the default 5: the flight ends sooner),
   then holds and lands; the simulator's own truth ends with every vehicle landed and
   disarmed."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from agent_util import QUICK, children, variant

from agent.supervise import CPF
from protocol.mission import load_mission

TRIO = Path(__file__).parent / "missions" / "trio.toml"
STAR, STAR_AND_TWO_TO_THREE = ((2, 1), (3, 1)), ((2, 1), (3, 1), (3, 2))


def _events(out: Path, vid: int, name: str | None = None) -> list[dict]:
    path = out / f"events-{vid}.jsonl"
    if not path.exists():
        return []
    evs = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [e for e in evs if name is None or e["event"] == name]


def _estimates(out: Path, receiver: int, sender: int) -> list[tuple[float, float]]:
    """(t_s, γ̂ of `sender`) from `receiver`'s flight log."""
    with (out / f"flight-{receiver}.csv").open() as f:
        return [(float(r["t_s"]), float(r[f"gamma_hat_{sender}"])) for r in csv.DictReader(f)]


@pytest.mark.e2e
def test_sigstop_an_agent_then_kill_9_the_router(tmp_path):
    assert load_mission(TRIO).edges == STAR
    faults = dataclasses.replace(load_mission(TRIO).faults, bus_lost_s=2.0)
    mission = variant(TRIO, tmp_path, edges=STAR_AND_TWO_TO_THREE, faults=faults)
    out = tmp_path / "fleet"
    proc = subprocess.Popen([*CPF, "fleet", str(mission), "--sim", "--out", str(out), *QUICK],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    frozen = None
    try:
        deadline = time.monotonic() + 150

        def wait_until(what) -> None:
            while not what():
                assert time.monotonic() < deadline and proc.poll() is None
                time.sleep(0.1)

        coordinating = lambda v: any(e["to"] == "COORDINATING"  # noqa: E731
                                     for e in _events(out, v, "transition"))  # fmt: skip
        wait_until(lambda: all(coordinating(v) for v in (1, 2, 3)))
        (epoch_s,) = {e["epoch_s"] for e in _events(out, 2, "transition") if "epoch_s" in e}
        time.sleep(max(0.0, epoch_s + 0.3 - time.time()))  # vehicle 3 uses 2's γ̂ for a while
        (frozen,) = [pid for pid, cmd in children(proc.pid).items() if "agent-2.toml" in cmd]
        os.kill(frozen, signal.SIGSTOP)
        stopped_wall_s = time.time()
        time.sleep(2.0)
        os.kill(frozen, signal.SIGCONT)
        frozen = None
        wait_until(lambda: all(_events(out, v, "vehicle_lost") for v in (1, 3)))
        (router,) = [pid for pid, cmd in children(proc.pid).items() if " router " in cmd]
        os.kill(router, signal.SIGKILL)
        killed_wall_s = time.time()
        proc.wait(150)
    finally:
        if frozen is not None:
            os.kill(frozen, signal.SIGCONT)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(90)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    # 1. The frozen agent: silent within the window, its estimate dropped, then lost for good.
    (abort2,) = [e for e in _events(out, 2, "transition") if e["to"] == "ABORT"]
    print(f"agent 2 after SIGCONT: ABORT kind {abort2['kind']}")
    assert abort2["wall_s"] > stopped_wall_s + 2.0 - 0.1  # it could not act while stopped
    for vid in (1, 3):
        (silent,) = _events(out, vid, "vehicle_silent")
        assert silent["peer"] == 2 and silent["in_neighbour"] == (vid == 3)
        print(f"vehicle {vid} marked 2 silent {silent['wall_s'] - stopped_wall_s:.2f} s after "
              "SIGSTOP")  # fmt: skip
        assert 0.0 < silent["wall_s"] - stopped_wall_s <= faults.silent_after_s + 1.0
        (lost,) = _events(out, vid, "vehicle_lost")
        assert lost["peer"] == 2 and lost["how"] == "aborted" and lost["action"] == "continue"
        assert silent["wall_s"] < lost["wall_s"]
        back = _events(out, vid, "vehicle_back")  # if its first STATUS after SIGCONT came first
        assert all(silent["wall_s"] < e["wall_s"] <= lost["wall_s"] for e in back)
    (silent,), (lost,) = _events(out, 3, "vehicle_silent"), _events(out, 3, "vehicle_lost")
    rows = _estimates(out, 3, 2)  # vehicle 3 hears vehicle 2
    until = min([e["t_s"] for e in _events(out, 3, "vehicle_back")] or [lost["t_s"]])
    stopped_t_s = stopped_wall_s - (silent["wall_s"] - silent["t_s"])  # mission time
    used = [t for t, g in rows if t < until and not math.isnan(g)]
    # Used up to the freeze and on (propagated) until marked silent, no longer (an event
    # carries the mission time, to 0.1 ms, of the tick before the check that wrote it).
    assert stopped_t_s - 0.1 <= max(used) <= silent["t_s"] + 0.001
    assert all(math.isnan(g) for t, g in rows if silent["t_s"] + 0.001 < t < until)
    assert all(math.isnan(g) for t, g in rows if t > lost["t_s"] + 0.001)  # and never again
    # Resumed, agent 2 aborts on whichever its first check sees: the watchdog that fired while
    # it was stopped (stall: it holds, then lands), its telemetry, frozen with it for 2 s
    # (link: it holds, and lands once telemetry is heard again, `link_back`; if none came
    # back, the autopilot's offboard-loss failsafe lands it), or, if a fresh sample came in
    # first, its path-following error: the mission clock ran on for 2 s while the autopilot
    # held the vehicle (safety, at the e_PF limit: it holds, then lands). Either way it ends
    # on the ground: the simulator's truth is checked below.
    if abort2["kind"] == "safety":
        assert "max_e_pf_m" in abort2["why"], abort2
    back = bool(_events(out, 2, "link_back"))
    ends = {"stall": ["LAND", "DONE"], "link": ["LAND" if back else "ABORT", "DONE"],
            "safety": ["LAND", "DONE"]}[abort2["kind"]]  # fmt: skip
    assert [e["to"] for e in _events(out, 2, "transition")][-2:] == ends
    # 2. The router: the two still coordinating lose the bus, fly on their estimates, land.
    for vid in (1, 3):
        evs = _events(out, vid)
        (bus,) = [e for e in evs if e["event"] == "bus_lost"]
        assert bus["wall_s"] - killed_wall_s <= 3.0
        abort = next(e for e in evs if e["event"] == "transition" and e["to"] == "ABORT")
        assert abort["kind"] == "bus" and abort["wall_s"] - bus["wall_s"] >= faults.bus_lost_s - 0.1
        assert [e["to"] for e in evs if e["event"] == "transition"][-2:] == ["LAND", "DONE"]
    with (out / "sim-truth.csv").open() as f:
        last: dict[str, dict] = {}
        for row in csv.DictReader(f):
            last[row["sysid"]] = row
    assert sorted(last) == ["1", "2", "3"]
    assert all(r["armed"] == "0" and r["landed_state"] == "1" for r in last.values())
