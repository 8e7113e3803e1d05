"""`cpf fleet --sitl`: a fleet of autopilots that are already running (here: `cpf sim` processes
playing PX4 SITL instances, on a free block of ports the test picks), the one home layout of
`protocol.homes` that every command uses, the home check before anything arms; and a fleet
run under injected bus loss."""

from __future__ import annotations

import asyncio
import json
import subprocess
import tomllib
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from agent_util import QUICK, cpf_here, gone
from sim_process import run_sim

from agent.core.bezier import Bezier
from agent.fleet import CPF, fleet_file
from agent.netutil import free_port, free_udp_block
from agent.runtime.events import read_events
from protocol.errors import ConfigError, CpfError
from protocol.frames import Geodetic, enu_to_geodetic
from protocol.homes import format_home, home_error_m, home_of, layout, px4_env
from protocol.mission import load_mission
from sim.config import fleet_from_doc, load_fleet

ROOT = Path(__file__).parents[1]
PAPER = ROOT / "configs" / "missions" / "paper.toml"
PAIR = Path(__file__).parent / "missions" / "pair.toml"


def _close(a: Geodetic, b: tuple[float, float, float] | Geodetic, m: float = 0.02) -> bool:
    b = b if isinstance(b, Geodetic) else Geodetic(*b)
    horizontal, vertical = home_error_m(a, b)
    return horizontal < m and abs(vertical) < m


def _fleet(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CPF, "fleet", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def test_home_is_on_the_ground_under_the_staging_point():
    mission = load_mission(PAIR)
    for v in mission.vehicles:
        start = Bezier(v.control_points_enu_m, mission.duration_s).position(0.0)
        staging = start + np.array(v.initial_offset_enu_m)
        expected = enu_to_geodetic(np.array([staging[0], staging[1], 0.0]), mission.origin)
        assert _close(home_of(mission, v.id), expected, 1e-6)
    # vehicle 2 of the pair starts 2 m behind its path: its home moves with the offset
    assert home_error_m(home_of(mission, 2), enu_to_geodetic(np.array([12.0, 0, 0]),
                                                             mission.origin))[0] > 1.9  # fmt: skip


@pytest.mark.integration
def test_every_world_uses_the_same_homes(tmp_path):
    paper = load_mission(PAPER)
    homes = layout(paper)
    # the shipped fleet file
    shipped = {
        v.sysid: v.home for v in load_fleet(ROOT / "configs" / "fleets" / "paper5.toml").vehicles
    }
    assert shipped.keys() == homes.keys()
    assert all(_close(shipped[v], homes[v]) for v in homes)
    # the fleet file cpf fleet --sim writes for its simulator
    import tomllib

    doc = tomllib.loads(fleet_file(paper, 20000, 20100, 0))
    written = {v.sysid: v.home for v in fleet_from_doc(doc, "fleet.toml").vehicles}
    assert all(_close(written[v], homes[v]) for v in homes)
    # cpf sim --mission, as it reports its vehicles' homes
    with run_sim("--mission", str(PAPER)) as sim:
        assert sim.homes.keys() == homes.keys()
        assert all(_close(homes[v], sim.homes[v]) for v in homes)
    # cpf fleet --print-homes: what a PX4 SITL user gives each instance
    proc = cpf_here("fleet", str(PAPER), "--print-homes")
    assert proc.returncode == 0, proc.stderr
    for vid, home in homes.items():
        line = next(x for x in proc.stdout.splitlines() if x.startswith(f"vehicle {vid}:"))
        assert f"PX4 SITL instance {vid - 1}, UDP {14539 + vid}" in line
        assert format_home(home) in line and px4_env(home) in line


@pytest.mark.integration
def test_a_home_that_does_not_match_is_refused_before_anything_arms(tmp_path):
    mission = load_mission(PAIR)
    expected = home_of(mission, 1)
    wrong = enu_to_geodetic(np.array([20.0, 0.0, 0.0]), expected)  # 20 m east of it
    out = tmp_path / "fleet"
    with run_sim("--origin", f"{wrong.lat_deg!r},{wrong.lon_deg!r},{wrong.alt_m!r}") as sim:
        proc = _fleet(PAIR, "--sitl", "--base-port", sim.port(0), "--out", out)
        stats = sim.control({"cmd": "stats"})
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "refused before arming: vehicle 1 (PX4 SITL instance 0" in lines[0]
    assert format_home(expected) in lines[0] and format_home(wrong) in lines[0]
    assert "20.0 m apart" in lines[0] and "Traceback" not in proc.stderr
    assert stats["vehicles"]["1"]["armed"] is False
    assert not list((out / "agents").glob("agent-*.toml"))  # no agent was started


@pytest.mark.integration
def test_a_silent_autopilot_is_named_after_the_home_timeout(tmp_path):
    base = free_udp_block(2)
    with run_sim("--mission", str(PAIR), "--instance", "0", offboard_base_port=base) as sim:
        assert _close(home_of(load_mission(PAIR), 1), sim.homes[1])
        proc = _fleet(PAIR, "--sitl", "--base-port", base, "--home-timeout-s", "3",
                      "--out", tmp_path / "fleet")  # fmt: skip
    assert proc.returncode == 1
    assert f"vehicle 2 (PX4 SITL instance 1, UDP {base + 1}): no MAVLink at all" in proc.stderr
    assert "vehicle 1 (" not in proc.stderr  # vehicle 1 reported its home
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--instance", "2"], "give VID=K"),
        (["--instance", "9=0"], "has no vehicle 9"),
        (["--instance", "1=1"], "vehicles 1 and 2 are both SITL instance 1"),
        (["--base-port", "65535"], "--base-port 65535"),
        (["--home-tolerance-m", "0"], "--home-tolerance-m"),
        (["--mavlink-host", "nowhere"], "give an IPv4 address"),
        (["--mavlink-host", "0.0.0.0", "--no-auth"], "only allowed with autopilots on loopback"),
    ],
)
def test_bad_sitl_options_are_one_line(tmp_path, args, needle):
    proc = cpf_here("fleet", str(PAIR), "--sitl", "--out", str(tmp_path / "fleet"), *args)
    assert proc.returncode == 2
    assert needle in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "fleet").exists()  # refused before anything was made


def test_fleet_needs_a_world(tmp_path):
    proc = cpf_here("fleet", str(PAIR), "--out", str(tmp_path))
    assert proc.returncode == 2 and "--sim" in proc.stderr and "--sitl" in proc.stderr


def _events(out: Path, vid: int) -> list[dict]:
    return read_events(out / f"events-{vid}.jsonl")


def _transitions(out: Path, vid: int) -> list[str]:
    return [e["to"] for e in _events(out, vid) if e["event"] == "transition"]


@pytest.mark.e2e
def test_fleet_sitl_flies_a_mission_against_simulators_already_running(tmp_path):
    # The pair mission (10 s, two vehicles): test_fleet_e2e flies the paper mission itself;
    # here what --sitl adds is tested: autopilots it did not start, one per instance, each
    # home checked before anything arms, and left running when the fleet is done; and, in
    # the same flight, what --loss does to a real-process fleet.
    mission = load_mission(PAIR)
    homes = layout(mission)
    base, gcs = free_udp_block(len(mission.ids)), free_port()
    out = tmp_path / "fleet"
    with ExitStack() as stack:
        # One `cpf sim` process per vehicle, started one by one like PX4 SITL instances
        # 0, 1, ... (px4 -i k), each sending to base + k, standing at its vehicle's home.
        sims = {
            vid: stack.enter_context(
                run_sim(
                    "--mission",
                    str(PAIR),
                    "--instance",
                    str(vid - 1),
                    offboard_base_port=base,
                    gcs_port=gcs,
                )  # fmt: skip
            )
            for vid in mission.ids
        }
        for vid, sim in sims.items():
            assert list(sim.homes) == [vid] and _close(homes[vid], sim.homes[vid])
        proc = _fleet(PAIR, "--sitl", "--base-port", base, "--out", out, "--quiet", *QUICK,
                      "--loss", "0.3", "--seed", "1", timeout=400)  # figures: test_fleet_e2e
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        after = {vid: sim.control({"cmd": "stats"}) for vid, sim in sims.items()}
        assert all(sim.proc.poll() is None for sim in sims.values())  # not the fleet's to stop
    assert "every autopilot's home is where the mission puts it" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runner"] == "cpf fleet --sitl"
    assert summary["vehicles"] == list(mission.ids)
    assert None not in summary["arrival_s"]  # every vehicle arrived
    assert summary["agent_exit_codes"] == [0] * len(mission.ids)
    for vid, reported in zip(mission.ids, summary["homes_reported"], strict=True):
        assert _close(homes[vid], tuple(reported))
    for vid in mission.ids:
        assert _transitions(out, vid)[-1] == "DONE"
        assert after[vid]["vehicles"][str(vid)]["armed"] is False  # landed and disarmed
    assert len(summary["pids"]) == 1 + len(mission.ids)  # router and agents: all stopped
    assert all(gone(pid) for pid in summary["pids"])
    # Under injected loss (every agent drops 30 % of what it receives, seeded, at its receiving
    # side) the pair still arrives together (the keepalives repair the lost events), and
    # summary.json says the run was lossy. The paper mission's figure under loss is
    # `scripts/bench-fleet`'s: spread 0.031 s at --loss 0.3.
    assert summary["loss"] == 0.3 and summary["delay_s"] == 0.0 and summary["seed"] == 1
    assert summary["arrival_spread_s"] <= 0.1  # issue 10's figure for the real-process fleet
    for vid in summary["vehicles"]:
        faults = tomllib.loads((out / "agents" / f"agent-{vid}.toml").read_text())["bus_faults"]
        assert faults == {"loss": 0.3, "seed": 1 + vid}  # each receiver its own draws
        (lost,) = [e for e in _events(out, vid) if e["event"] == "bus_faults_lost"]
        assert lost["lost"] > 0  # the loss really was applied


@pytest.mark.integration
async def test_the_home_check_drops_garbage_and_reads_a_home_over_real_udp():
    """Random datagrams on the port are counted and dropped; the HOME_POSITION that follows
    is read; a second port that hears only garbage is named as silent."""
    import random
    import socket

    from pymavlink.dialects.v20 import common as mav

    from agent.homecheck import HomeMismatch, check_homes

    mission = load_mission(PAIR)
    home = home_of(mission, 1)
    base = free_udp_block(2)
    rng = random.Random(7)
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    lat, lon, alt = round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), round(home.alt_m * 1e3)
    msg = enc.home_position_encode(lat, lon, alt, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
    valid = msg.pack(enc)

    async def send(port: int, with_home: bool) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(30):
                s.sendto(rng.randbytes(rng.randint(1, 300)), ("127.0.0.1", port))
                if with_home:
                    s.sendto(valid, ("127.0.0.1", port))
                await asyncio.sleep(0.02)

    where = {1: "test", 2: "test"}
    task = asyncio.create_task(send(base, True))
    heard = await check_homes({1: base}, {1: home}, 2.0, 5.0, where)
    await task
    assert heard[1].sysid == 1 and _close(heard[1].home, home, 1e-3)
    # the same home checked against vehicle 2's: refused, naming vehicle 1's port
    task = asyncio.create_task(send(base, True))
    with pytest.raises(HomeMismatch, match=f"vehicle 1 \\(test, UDP {base}\\) reports home"):
        await check_homes({1: base}, {1: home_of(mission, 2)}, 2.0, 5.0, where)
    await task
    task = asyncio.create_task(send(base + 1, False))
    with pytest.raises(CpfError, match=f"vehicle 2 \\(test, UDP {base + 1}\\): no MAVLink at all"):
        await check_homes({2: base + 1}, {2: home}, 2.0, 1.0, where)
    await task


def test_stacked_staging_points_are_warned_about(tmp_path):
    # vehicle 2 staged 2.2 m from vehicle 1 (horizontally): their homes would nearly touch
    text = PAIR.read_text().replace("[12.0, ", "[1.0, ")
    path = tmp_path / "stacked.toml"
    path.write_text(text)
    check = cpf_here("check", str(path))
    assert check.returncode == 0
    assert "warning: homes: vehicles 1 and 2 would stand 2.2 m apart" in check.stdout
    assert "warning: homes:" not in cpf_here("fleet", str(PAIR), "--print-homes").stdout
    warned = cpf_here("fleet", str(path), "--print-homes").stdout
    assert "warning: homes: vehicles 1 and 2" in warned


def test_fleet_file_mission_key_problems_are_one_line_each(tmp_path):
    source = str(tmp_path / "fleet.toml")
    with pytest.raises(ConfigError, match=r"fleet\.toml: sim\.mission: .*nope\.toml"):
        fleet_from_doc({"sim": {"mission": "nope.toml"}}, source)
    doc = {"sim": {"mission": str(PAIR)}, "vehicles": [{}, {"sysid": 9}]}
    with pytest.raises(ConfigError, match=r"vehicles\[1\]\.sysid: mission 'pair' has no vehicle 9"):
        fleet_from_doc(doc, source)
    # an explicit spawn still wins over the layout (the home check then refuses it)
    doc = {"sim": {"mission": str(PAIR)}, "vehicles": [{}, {"offset_enu_m": [50.0, 0.0, 0.0]}]}
    cfg = fleet_from_doc(doc, source)
    assert _close(cfg.vehicles[0].home, home_of(load_mission(PAIR), 1))
    assert home_error_m(cfg.vehicles[1].home, home_of(load_mission(PAIR), 2))[0] > 30
