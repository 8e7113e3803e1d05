"""Shared helpers: small missions built in code, and the bundled test mission; how the suite
runs side by side (`scripts/test` runs it under pytest-xdist) and hypothesis's settings."""

import os
from pathlib import Path

# One BLAS thread per process, set before numpy loads here and inherited by every process a
# test starts: side by side, OpenBLAS's own threads only spin against each other (one plan of
# the planner's crossing: 1.0 s of CPU alone, 3.1 s with its threads on a loaded machine).
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _var in BLAS_THREADS:
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

from protocol.frames import Geodetic  # noqa: E402
from protocol.mission import Gains, Mission, PaceSpec, PaceStep, Trigger, VehicleSpec  # noqa: E402

MISSIONS = Path(__file__).parent / "missions"

# Every property test the same on every run and every worker (the project's rule: seeds for
# every random choice), and no per-example deadline: on a loaded 2-core machine with four
# workers an example can take longer than hypothesis's 200 ms without anything being wrong.
# A test's own @settings (max_examples, ...) still applies on top.
settings.register_profile("cpf", derandomize=True, deadline=None, database=None)
settings.load_profile("cpf")


@pytest.hookimpl(trylast=True)  # after hypothesis's own: its initialization is then over
def pytest_sessionstart(session: pytest.Session) -> None:
    """Outside the xdist workers (in scripts/test: its collection run beside ruff and mypy),
    have hypothesis tabulate which characters its text strategies may draw: it caches that
    table in .hypothesis/ (absent from a fresh clone), 1.9 s of CPU to build, 0.02 s to read,
    so the workers that fuzz with text (test_fuzz_files, test_mission) read it, not build it."""
    if not hasattr(session.config, "workerinput"):
        from hypothesis import strategies as st

        st.text().validate()


def line_mission(
    n: int = 3,
    *,
    edges=None,
    offsets=None,
    gains=(3.75, 4.82, 1.5, 12.0),
    trigger=("event", 0.03, 0.0, 0.0),
    steps=((6.0, 1.4),),
    ramp=None,
    t_f: float = 12.0,
) -> Mission:
    """n vehicles flying parallel straight lines north, 10 m apart, 60 m in t_f seconds."""
    offsets = offsets or {}
    vehicles = tuple(
        VehicleSpec(
            i,
            ((10.0 * i, 0.0, 10.0), (10.0 * i, 30.0, 10.0), (10.0 * i, 60.0, 10.0)),
            tuple(float(c) for c in offsets.get(i, (0.0, 0.0, 0.0))),
        )
        for i in range(1, n + 1)
    )
    if edges is None:
        edges = tuple((i % n + 1, i) for i in range(1, n + 1)) if n > 1 else ()
    return Mission(
        name="line",
        duration_s=t_f,
        rate_hz=50.0,
        origin=Geodetic(47.0, 8.0, 400.0),
        gains=Gains(*gains),
        trigger=Trigger(*trigger),
        pace=PaceSpec(1.0, tuple(PaceStep(t, r) for t, r in steps), ramp),
        edges=tuple(edges),
        vehicles=vehicles,
    )


@pytest.fixture
def five_mission_path() -> Path:
    return MISSIONS / "five.toml"


@pytest.fixture
def cpf_here():
    """`cpf ARGS` run in this process (`agent_util.cpf_here`): its exit code and output."""
    from agent_util import cpf_here as run_here

    return run_here


# Under xdist (`--dist loadgroup`) each test is its own unit of work, handed to whichever
# worker is free, except that tests sharing a module- or session-scoped fixture (one flight,
# one simulator, one PKI) stay on one worker, so the fixture is set up once. Units go out
# longest first, so the run does not end waiting for one that started last: those named below
# (a test, or a module for its grouped tests; the longest of the last serial run, longest
# first: only the order of the work depends on this list, a stale entry costs nothing), then
# the other e2e tests, then integration, then the rest. Each worker is handed its next unit
# before it finishes the current one, so that second round is made of the cheapest tests.
# (scripts/test passes --no-loadscope-reorder: xdist would otherwise queue the units by their
# number of tests, whatever this order.)
LONGEST_FIRST = (
    "tests/test_fleet_e2e.py::test_fleet_flies_the_paper_mission",  # 86 s
    "tests/test_fleet_sitl.py::test_fleet_sitl_flies",  # 40 s
    "tests/test_fleet_run.py::test_one_agent_stopped_and_one_killed",  # 39 s
    "tests/test_fleet_faults.py::test_sigstop_an_agent_then_kill_9_the_router",  # 39 s
    "tests/test_sim_mavsdk.py::test_mavsdk_flies_every_ned_offboard_call_and_fails_safe",  # 38 s
    "tests/test_fleet_e2e.py::test_interrupted_fleet_lands_and_stops_everything",  # 26 s
    "tests/test_agent_e2e.py",  # one flight shared by its tests, 26 s
    "tests/test_tls.py",  # its tests share one PKI and one router: one unit, 26 s
    "tests/test_fleet_run.py::test_simulator_killed_mid_flight",  # 22 s
    "tests/test_sim_mavsdk_examples.py::test_offboard_examples_start_from_the_ground",  # 17 s
    "tests/test_sim_mavsdk_examples.py::test_offboard_attitude_example",  # 15 s
    "tests/test_sim_mavsdk_examples.py::test_takeoff_goto_orbit",  # 15 s
    "tests/test_sim_mavsdk.py::test_three_vehicles_each_flown_by_its_own_mavsdk_process",  # 15 s
    "tests/test_mission_cmd.py::test_mission_land_lands_a_vehicle",  # 13 s
    "tests/test_plan_command.py::test_shipped_mission_is_what_its_spec_plans[paper]",  # 12 s
    "tests/test_sim_mavsdk_examples.py::test_mission_upload_download_fly_and_return",  # 11 s
    "tests/test_sim_px4_link.py::test_heartbeat_is_strictly_1_hz",  # 11 s
    "tests/test_gcs_rates.py::test_the_link_carries_only_what_it_reads_and_px4s",  # 11 s
    "tests/test_inprocess.py::test_paper_mission_in_process",  # 10 s
    "tests/test_figures.py",  # its drawing tests share one matplotlib import: one unit, 10 s
    "tests/test_fuzz_files.py::test_cpf_check_on_mutated_missions",  # 10 s
    "tests/test_headless_vector.py::test_a_batch_of_fleets_flies_each_exactly_as_alone",  # 9 s
    "tests/test_fleet_run.py::test_second_ctrl_c_stops_everything_without_a_traceback",  # 8 s
    "tests/test_inprocess.py::test_one_seed_gives_the_same_flight_twice",  # 7 s
    "tests/test_fleetcore.py::test_vectorised_step_equals_the_scalar_reference",  # 7 s
    "tests/test_sim_mavsdk_examples.py::test_mission_raw_takeoff_waypoint_land",  # 7 s
)


def _shared_fixture_group(item: pytest.Item) -> str | None:
    info = getattr(item, "_fixtureinfo", None)
    for name in getattr(item, "fixturenames", ()):
        for fixturedef in (info.name2fixturedefs.get(name, ()) if info else ()):
            if fixturedef.scope in ("module", "package", "session") and fixturedef.baseid:
                return item.nodeid.split("::", 1)[0]  # the module's path
    return None


def _rank(item: pytest.Item) -> int:
    for k, nodeid in enumerate(LONGEST_FIRST):
        if item.nodeid.startswith(nodeid):
            return k
    if item.get_closest_marker("e2e"):
        return len(LONGEST_FIRST)
    if item.get_closest_marker("integration"):
        return len(LONGEST_FIRST) + 1
    return len(LONGEST_FIRST) + 2


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    workers = int(getattr(config, "workerinput", {}).get("workercount", 0))
    if not workers:
        return  # one process (`-n 0`, plain pytest): the files' own order
    units: dict[str, list[pytest.Item]] = {}  # unit of work → its tests, in collection order
    for item in items:
        mark = item.get_closest_marker("xdist_group")
        group = str(mark.args[0]) if mark and mark.args else _shared_fixture_group(item)
        if group is not None and not mark:
            item.add_marker(pytest.mark.xdist_group(group))
        units.setdefault(group or item.nodeid, []).append(item)
    ordered = sorted(units.values(), key=lambda unit: min(_rank(item) for item in unit))
    if len(ordered) > 2 * workers:  # the second round: the cheapest single tests
        cheap = [unit for unit in ordered[-workers:] if len(unit) == 1]
        rest = [unit for unit in ordered[workers:] if not any(unit is c for c in cheap)]
        ordered = ordered[:workers] + cheap + rest
    items[:] = [item for unit in ordered for item in unit]
