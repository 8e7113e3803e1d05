"""Fleet files, fault injection and the `cpf sim` command line."""

from __future__ import annotations

import argparse
import csv
import math
import signal
import textwrap

import pytest
from agent_util import cpf_here
from sim_process import run_sim

from protocol.errors import ConfigError
from protocol.frames import Geodetic, geodetic_to_enu_m
from sim import cli as sim_cli
from sim.config import Fault, load_fleet
from sim.fleet import Fleet
from sim.vehicle import Mode

FLEET = """
[sim]
seed = 3
origin = { lat_deg = 47.0, lon_deg = 8.0, alt_m = 400.0 }
[[vehicles]]
offset_enu_m = [0.0, 0.0, 0.0]
[[vehicles]]
offset_enu_m = [10.0, 20.0, 0.0]
yaw_deg = 90.0
[[vehicles]]
sysid = 7
spawn = { lat_deg = 47.001, lon_deg = 8.0, alt_m = 401.0 }
[[faults]]
kind = "push"
vehicle = 2
t_s = 14.0
force_ned_n = [20.0, 0.0, 0.0]
duration_s = 0.5
[[faults]]
kind = "motor_failure"
vehicle = 7
t_s = 14.0
"""


def write(tmp_path, text: str, name: str = "fleet.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_fleet_file_spawns_each_vehicle_at_its_own_home(tmp_path):
    cfg = load_fleet(write(tmp_path, FLEET))
    assert [v.sysid for v in cfg.vehicles] == [1, 2, 7]
    east, north, _ = geodetic_to_enu_m(cfg.vehicles[1].home, cfg.origin)
    assert (east, north) == pytest.approx((10.0, 20.0), abs=1e-6)
    assert cfg.vehicles[2].home == Geodetic(47.001, 8.0, 401.0)
    assert cfg.vehicles[1].yaw_deg == 90.0


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[sim]\nspeed = 2\n[[vehicles]]\n", "sim.speed"),
        ("[[vehicles]]\nsysid = 1\n[[vehicles]]\nsysid = 1\n", "vehicles"),
        ("[[vehicles]]\noffset_enu_m = [1, 2]\n", "vehicles[0].offset_enu_m"),
        ("[[vehicles]]\n[[faults]]\nkind = 'meteor'\nvehicle = 1\nt_s = 1\n", "faults[0].kind"),
        ("[[vehicles]]\n[[faults]]\nkind = 'push'\nvehicle = 4\nt_s = 1\nduration_s = 1\n"
         "force_ned_n = [1, 0, 0]\n",
         "faults[0].vehicle"),
        ("[sim]\nphysics_rate_hz = 5\n[[vehicles]]\n", "sim.physics_rate_hz"),
        ("[sim\n", "not valid TOML"),
    ],
)  # fmt: skip
def test_bad_fleet_files_name_file_and_key(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_fleet(path)
    assert str(path) in str(err.value) and key in str(err.value)
    assert "\n" not in str(err.value)


def test_a_fleet_file_reports_every_problem_one_line_each(tmp_path):
    path = write(tmp_path, """
        [sim]
        seed = -1
        physics_rate_hz = "fast"
        gcs_local_base_port = 70000
        origin = { lat_deg = 91.0, lon_deg = 8.0, alt_m = nan }
        [[vehicles]]
        yaw_deg = 720.0
        [[vehicles]]
        sysid = 300
        offset_enu_m = [1.0, 2.0]
        [[faults]]
        kind = "motor_failure"
        vehicle = 1
        t_s = 1.0
        motor = -1
        [[faults]]
        kind = "push"
        vehicle = 1
        t_s = -2.0
        force_ned_n = [1.0, 0.0, 0.0]
        duration_s = -1.0
        sigma_m = 1.0
    """)
    with pytest.raises(ConfigError) as err:
        load_fleet(path)
    lines = str(err.value).splitlines()
    keys = [line.split(": ")[1] for line in lines]
    assert all(line.startswith(f"{path}: ") for line in lines), lines
    assert sorted(keys) == sorted([
        "sim.seed", "sim.physics_rate_hz", "sim.gcs_local_base_port", "sim.origin.lat_deg",
        "sim.origin.alt_m",
        "vehicles[0].yaw_deg", "vehicles[1].sysid", "vehicles[1].offset_enu_m",
        "faults[0].motor", "faults[1].t_s", "faults[1].duration_s", "faults[1].sigma_m",
    ]), lines


def test_bad_fleet_file_is_one_line_and_exit_2(tmp_path):
    path = write(tmp_path, "[[vehicles]]\ncolour = 'red'\n")
    proc = cpf_here("sim", "--fleet", str(path))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "vehicles[0].colour" in proc.stderr
    assert "Traceback" not in proc.stderr


def _sim_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sim_cli.configure(parser)
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    "argv",
    [
        ("--origin", "nan,nan,nan"), ("--origin", "47,8"), ("--origin", "95,8,400"),
        ("--log-rate", "0"), ("--log-rate", "nan"), ("--control-port", "70000"),
        ("--control-port", "0"), ("--vehicles", "0"), ("--vehicles", "-3"), ("--seed", "-1"),
        ("--speed", "0"), ("--speed", "-1"), ("--speed", "inf"), ("--physics-rate", "0"),
        ("--physics-rate", "-250"), ("--gcs-port", "70000"),
        ("--vehicles", "3", "--offboard-base-port", "65534"),
    ],
)  # fmt: skip
def test_bad_sim_options_are_one_line_naming_the_option(argv):
    with pytest.raises(ConfigError) as err:
        sim_cli.build_config(_sim_args(*argv))
    assert str(err.value).startswith(argv[-2]) and "\n" not in str(err.value), err.value


def test_sim_options_make_the_fleet_they_say():
    cfg = sim_cli.build_config(_sim_args("--vehicles", "2", "--origin", "47.0,8.0,400",
                                         "--seed", "9", "--physics-rate", "500"))  # fmt: skip
    assert [v.sysid for v in cfg.vehicles] == [1, 2]
    assert cfg.vehicles[0].home == Geodetic(47.0, 8.0, 400.0)
    assert (cfg.seed, cfg.physics_rate_hz) == (9, 500.0)


def test_bad_sim_option_exits_2_without_traceback():
    proc = cpf_here("sim", "--control-port", "70000")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "--control-port 70000" in proc.stderr
    assert "Traceback" not in proc.stderr


def _hover_all(fleet: Fleet, alt: float = 3.0) -> None:
    for ep in fleet.endpoints:
        ep.vehicle.set_param("MIS_TAKEOFF_ALT", alt)
        ep.vehicle.arm(fleet.t_s)
        ep.vehicle.takeoff(fleet.t_s)
    fleet.advance(12.0)  # PX4: ~3.3 s of takeoff ramp, then at most ~1 m/s, then settled


def test_faults_from_the_fleet_file_hit_only_their_vehicle(tmp_path):
    fleet = Fleet(load_fleet(write(tmp_path, FLEET)))
    try:
        _hover_all(fleet)
        before = {ep.vehicle.sysid: ep.vehicle.state.pos_ned_m for ep in fleet.endpoints}
        fleet.advance(16.0)
        moved = {
            ep.vehicle.sysid: math.dist(ep.vehicle.state.pos_ned_m, before[ep.vehicle.sysid])
            for ep in fleet.endpoints
        }
        assert moved[2] > 0.3  # pushed
        assert moved[1] < 0.05
        assert fleet.endpoint(7).vehicle.state.on_ground  # motors failed: fell
        assert not fleet.endpoint(7).vehicle.armed
        fleet.advance(29.0)
        v2 = fleet.endpoint(2).vehicle
        assert math.dist(v2.state.pos_ned_m, before[2]) < 0.1  # and recovered its hold
        assert v2.mode is Mode.HOLD
    finally:
        fleet.close()


def test_gps_noise_and_link_outage_at_run_time(tmp_path):
    fleet = Fleet(load_fleet(write(tmp_path, FLEET)))
    try:
        _hover_all(fleet)
        ep = fleet.endpoint(1)
        truth = ep.geodetic()
        fleet.inject(Fault("gps_noise", 1, 0.0, duration_s=2.0, sigma_m=2.0))
        fleet.inject(Fault("link_outage", 1, 0.0, duration_s=2.0))
        fleet.advance(fleet.t_s + 0.1)
        fleet.send_due()
        noisy = ep.geodetic()
        assert math.dist(geodetic_to_enu_m(noisy, truth), (0, 0, 0)) > 0.05
        assert ep.counters["tx"] == 0  # nothing left during the outage
        fleet.advance(fleet.t_s + 2.5)
        fleet.send_due()
        assert ep.gps_noise_m == 0.0 and ep.counters["tx"] > 0
    finally:
        fleet.close()


@pytest.mark.integration
def test_sigterm_ends_cleanly_and_ground_truth_is_logged(tmp_path):
    log = tmp_path / "truth.csv"
    with run_sim("--fleet", str(write(tmp_path, FLEET)), "--log", str(log), "--speed", "4",
                 "--seed", "11") as sim:  # fmt: skip
        reply = sim.control({"cmd": "fault", "kind": "gust", "vehicle": 2, "duration_s": 1.0,
                             "wind_ned_m_s": [3.0, 0.0, 0.0]})  # fmt: skip
        assert reply["ok"]
        bad = sim.control({"cmd": "fault", "kind": "meteor", "vehicle": 2})
        assert not bad["ok"] and "kind" in bad["error"]
        assert not sim.control([1, 2])["ok"]  # not even a request: answered, counted
        bad = sim.control({"cmd": "fault", "kind": "motor_failure", "vehicle": 2, "motor": 7})
        assert not bad["ok"] and "fault.motor" in bad["error"]
        bad = sim.control(b'{"cmd": "fault", "kind": "link_outage", "vehicle": 1e999}')
        assert not bad["ok"] and "fault.vehicle" in bad["error"]
        assert sim.wait_sim_time(2.0)["control_errors"] == 4
        sim.proc.send_signal(signal.SIGTERM)
        assert sim.proc.wait(timeout=10) == 0
    with log.open() as f:
        rows = list(csv.DictReader(f))
    assert {r["sysid"] for r in rows} == {"1", "2", "7"}
    assert rows[0]["north_m"] and float(rows[-1]["t_s"]) > 0.0


PUSH = b'"kind": "push", "force_ned_n": [1, 0, 0]'


@pytest.mark.parametrize(
    ("request_", "key"),
    [
        (b'{"cmd": "fault", "kind": "motor_failure", "vehicle": 1, "motor": 7}', "fault.motor"),
        (b'{"cmd": "fault", "kind": "motor_failure", "vehicle": 1, "motor": -1}', "fault.motor"),
        (b'{"cmd": "fault", ' + PUSH + b', "vehicle": 1e999, "duration_s": 1}', "fault.vehicle"),
        (b'{"cmd": "fault", ' + PUSH + b', "vehicle": 2.0, "duration_s": 1}', "fault.vehicle"),
        (b'{"cmd": "fault", ' + PUSH + b', "vehicle": 3, "duration_s": 1}', "fault.vehicle"),
        (b'{"cmd": "fault", ' + PUSH + b', "vehicle": 1, "duration_s": -1}', "fault.duration_s"),
        (b'{"cmd": "fault", ' + PUSH + b', "vehicle": 1, "duration_s": 1e999}',
         "fault.duration_s"),
        (b'{"cmd": "fault", ' + PUSH + b', "vehicle": 1, "duration_s": 1, "t_s": 5}',
         "fault.t_s"),
        (b'{"cmd": "fault", "kind": "gust", "vehicle": 1, "wind_ned_m_s": [1, 0, 0]}',
         "fault.duration_s"),
        (b'{"cmd": "fault", "kind": "gps_noise", "vehicle": 1, "duration_s": 1, "sigma_m": 1e6}',
         "fault.sigma_m"),
        (b"[1, 2]", "JSON object"),
        (b"\xff\x00 not json", "not a JSON request"),
        (b'{"cmd": "fault", "kind": ', "not a JSON request"),
        (b"[" * 100000 + b"]" * 100000, "RecursionError"),
        (b'{"cmd": "launch"}', "cmd"),
    ],
)  # fmt: skip
def test_bad_control_requests_are_answered_counted_and_change_nothing(tmp_path, request_, key):
    fleet = Fleet(load_fleet(write(tmp_path, FLEET.split("[[faults]]")[0])))
    try:
        reply = fleet.control_reply(request_)
        assert reply["ok"] is False and key in reply["error"], reply
        assert "\n" not in reply["error"]
        assert fleet.control_errors == 1
        assert all(ep.vehicle.env.rotor_health == (1.0,) * 4 for ep in fleet.endpoints)
        assert all(not ep.counters for ep in fleet.endpoints)  # no fault_* counted
    finally:
        fleet.close()


def test_a_run_time_motor_failure_stops_the_rotor_it_names(tmp_path):
    fleet = Fleet(load_fleet(write(tmp_path, FLEET.split("[[faults]]")[0])))
    try:
        reply = fleet.control_reply(b'{"cmd": "fault", "kind": "motor_failure", "vehicle": 2, '
                                    b'"motor": 4}')  # fmt: skip
        assert reply["ok"], reply
        assert fleet.endpoint(2).vehicle.env.rotor_health == (1.0, 1.0, 1.0, 0.0)
        assert fleet.endpoint(1).vehicle.env.rotor_health == (1.0,) * 4
    finally:
        fleet.close()


def test_same_seed_same_flight_however_the_wall_clock_slices_it(tmp_path):
    """The real loop calls advance() once per wall tick, at whatever simulation time the wall
    clock says: two runs with one seed and different slicing must fly identically."""
    text = FLEET.replace("seed = 3", "seed = 5\nwind = { gust_sigma_m_s = 1.5, gust_tau_s = 1.0 }")
    slicings = [lambda k: 0.04, lambda k: 0.013 + 0.05 * ((k * 7919) % 11) / 11]
    runs = []
    for chunk in slicings:
        fleet = Fleet(load_fleet(write(tmp_path, text)))
        try:
            _hover_all(fleet)
            gusts, k = [], 0
            while fleet.t_s < 16.0 - fleet.dt / 2:
                fleet.advance(min(16.0, fleet.t_s + chunk(k)))
                gusts.append((round(fleet.t_s, 6), dict(fleet._gust)))
                k += 1
            runs.append(([ep.vehicle.state for ep in fleet.endpoints], gusts))
        finally:
            fleet.close()
    (states_a, gusts_a), (states_b, gusts_b) = runs
    assert states_a == states_b
    common = sorted(set(dict(gusts_a)) & set(dict(gusts_b)))
    assert len(common) > 10
    assert [dict(gusts_a)[t] for t in common] == [dict(gusts_b)[t] for t in common]
    assert states_a[0].pos_ned_m != (0.0, 0.0, -3.0)  # the gusts did move it
