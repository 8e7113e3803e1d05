"""`cpf mission` with nobody listening: it must not claim success."""

from __future__ import annotations

import subprocess
import time

import pytest
from agent_util import cpf_here, stop_process

from agent.fleet import CPF

PAIR = "tests/missions/pair.toml"


@pytest.mark.integration
@pytest.mark.parametrize("action", ["abort", "start"])
def test_command_that_reached_no_agent_fails_with_one_line(action, tmp_path):
    router = subprocess.Popen(
        [*CPF, "router", "--listen", "tcp/127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        endpoint = router.stdout.readline().split("listening on ", 1)[1].strip()
        proc = subprocess.run(
            [
                *CPF,
                "mission",
                action,
                PAIR,
                "--connect",
                endpoint,
                "--repeat-s",
                "0.2",
                "--alive-wait-s",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        stop_process(router)
    assert proc.returncode == 1
    assert "no agent of it was seen alive" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert proc.stdout == ""


def _fly_up(sim, height_m: float) -> None:
    """Arm and take off vehicle 1 as its agent would on the offboard port, then go silent
    there (the agent is gone): the vehicle hovers in HOLD."""
    from mav_peer import Peer
    from pymavlink.dialects.v20 import common as mav

    peer = Peer(sim.port(0))
    try:
        assert peer.recv(5.0, lambda m: m.get_type() == "HEARTBEAT") is not None
        home_alt_m = sim.homes[1][2]
        deadline = time.monotonic() + 20.0
        while peer.command(1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            assert time.monotonic() < deadline, "not armable"
            time.sleep(0.5)
        nan = float("nan")
        assert peer.command(1, mav.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan,
                            home_alt_m + height_m) == 0  # fmt: skip
        while -sim.control({"cmd": "stats"})["vehicles"]["1"]["pos_ned_m"][2] < height_m - 0.5:
            assert time.monotonic() < deadline + 30.0, "takeoff did not climb"
            time.sleep(0.2)
    finally:
        peer.close()


@pytest.mark.integration
def test_mission_land_lands_a_vehicle_over_mavlink_and_follows_it_down(tmp_path):
    from sim_process import run_sim

    from agent.netutil import free_port

    # Four times real time: the climb and PX4's own LAND (no offboard stream to keep up),
    # followed by the command in simulation time through the telemetry it reads.
    with run_sim("--speed", "4", vehicles=1) as sim:
        _fly_up(sim, 5.0)
        t0 = time.monotonic()
        proc = subprocess.run(
            [*CPF, "mission", "land", PAIR, "--vehicle", "1", "--mavlink",
             f"udpin://127.0.0.1:{sim.gcs_port}", "--land-timeout-s", "60"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        took_s = time.monotonic() - t0
        truth = sim.control({"cmd": "stats"})["vehicles"]["1"]
    lines = proc.stdout.strip().splitlines()
    print(proc.stdout, proc.stderr, f"{took_s:.1f} s")
    assert proc.returncode == 0, proc.stderr
    assert lines[0].startswith("cpf mission land: vehicle 1: LAND; now in the air")
    assert lines[-1] == "cpf mission land: vehicle 1: landed and disarmed per telemetry"
    assert not truth["armed"] and -truth["pos_ned_m"][2] < 0.5  # the simulator agrees
    # and again, speaking first to the autopilot's ground-station port: already down, nothing
    # sent; and vehicle 2 of the pair is not there at all
    gcs_local = free_port()
    with run_sim("--speed", "4", "--gcs-local-base-port", str(gcs_local), vehicles=1):
        url = f"udp://127.0.0.1:{gcs_local}"
        again = subprocess.run([*CPF, "mission", "land", PAIR, "--all", "--mavlink", url],
                               capture_output=True, text=True, timeout=60)  # fmt: skip
    assert again.returncode == 1
    assert again.stdout.strip().splitlines() == [
        "cpf mission land: vehicle 1: already landed and disarmed per telemetry; nothing sent"
    ]
    assert again.stderr.strip().splitlines() == [
        f"cpf mission land: vehicle 2: no MAVLink heard from system id 2 within 5 s on {url}"
    ]


@pytest.mark.parametrize(
    ("argv", "error"),
    [
        (["--mavlink", "udp://127.0.0.1:18570"], "needs --vehicle ID (repeatable) or --all"),
        (["--vehicle", "7", "--mavlink", "udp://127.0.0.1:18570"], "--vehicle 7: not a vehicle"),
        (["--vehicle", "1"], "needs --mavlink URL"),
        (["--vehicle", "1", "--mavlink", "serial:///dev/ttyACM0"], "expected udp://HOST:PORT"),
        (["--vehicle", "1", "--mavlink", "udp://127.0.0.1:18570", "--land-timeout-s", "-1"],
         "--land-timeout-s -1: must be in (0, 3600]"),
    ],
)
def test_mission_land_bad_input_is_one_line(argv, error):
    proc = cpf_here("mission", "land", PAIR, *argv)
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1 and error in proc.stderr
