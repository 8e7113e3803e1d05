"""Hostile input files: mutated mission, agent and fleet files never crash or hang a command.

Each example takes a shipped file, mutates one part of its document (a value replaced by a
hostile one — huge, tiny, non-finite, the wrong type — a key dropped, or an unknown key
added), writes it back as TOML and hands it to what a user runs. The command must either
accept it (exit 0) or refuse it with exit 2 and one line per problem, each naming the file;
never a traceback. Memory stays bounded (an id of 10**12 must not make anyone allocate a range
of that size) and nothing hangs (pytest-timeout). Seeded through hypothesis' database-free
derandomised mode, so CI runs the same examples every time.
"""

import copy
import resource
import tomllib
from pathlib import Path

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.cli import main
from agent.runtime.config import load_agent_config
from protocol.errors import ConfigError
from protocol.mission import load_mission
from sim.config import load_fleet

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "configs" / "missions" / "paper.toml"
AGENT = ROOT / "configs" / "sim" / "paper-3.toml"
FLEET = ROOT / "configs" / "fleets" / "paper5.toml"

HOSTILE = st.one_of(
    st.sampled_from([0, -1, 1, 2**31, 2**63, 10**12, 10**400, -(10**30)]),
    st.sampled_from([0.0, -0.0, 1e-9, -1e-9, 1e9, 1e300, 1e308, -1e308,
                     float("inf"), float("-inf"), float("nan")]),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=20),
    st.just([]),
    st.lists(st.integers(-5, 300), max_size=4),
    st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3),
    st.just({}),
    st.dictionaries(st.text(min_size=1, max_size=8), st.integers(), max_size=2),
)


def _paths(doc, prefix=()):
    """Every place in a document: (path, value) for tables, lists and leaves."""
    yield prefix, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated(draw, original: dict):
    doc = copy.deepcopy(original)
    places = [p for p, _ in _paths(doc) if p]
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(places))
        parent = doc
        try:
            for step in path[:-1]:
                parent = parent[step]
            last = path[-1]
            action = draw(st.sampled_from(["replace", "replace", "drop", "add"]))
            if action == "replace":
                parent[last] = draw(HOSTILE)
            elif action == "drop" and isinstance(parent, dict):
                del parent[last]
            elif isinstance(parent, dict):
                parent[draw(st.text(min_size=1, max_size=10))] = draw(HOSTILE)
        except (KeyError, IndexError, TypeError):
            continue  # an earlier mutation removed or replaced this place
    return doc


def _doc(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _refusal_is_one_line_per_problem(text: str, name: str) -> None:
    lines = text.strip().splitlines()
    assert lines, "a refusal must say why"
    assert all(name in line for line in lines), lines
    assert not any("Traceback" in line for line in lines), text


FUZZ = settings(
    max_examples=150, deadline=None, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@pytest.fixture(scope="module")
def memory_budget():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    yield
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 500, f"fuzzing grew the process by {grown_mb:.0f} MB"


@pytest.mark.timeout(240)
@FUZZ
@given(doc=mutated(_doc(MISSION)))
def test_cpf_check_on_mutated_missions(doc, tmp_path_factory, capsys, memory_budget):
    path = tmp_path_factory.mktemp("m") / "fuzzed.toml"
    path.write_text(tomli_w.dumps(doc))
    capsys.readouterr()
    code = main(["check", str(path)])
    out = capsys.readouterr()
    assert code in (0, 2), out.err
    if code == 2:
        _refusal_is_one_line_per_problem(out.err, "fuzzed.toml")


@pytest.mark.timeout(240)
@FUZZ
@given(doc=mutated(_doc(AGENT)))
def test_agent_files_mutated(doc, tmp_path_factory, memory_budget):
    """What `cpf agent` reads before it connects: its file, then the mission that names."""
    folder = tmp_path_factory.mktemp("a")
    (folder / "sim").mkdir()
    (folder / "missions").mkdir()
    (folder / "missions" / "paper.toml").write_bytes(MISSION.read_bytes())
    path = folder / "sim" / "fuzzed-agent.toml"
    path.write_text(tomli_w.dumps(doc))
    try:
        config = load_agent_config(path)
        load_mission(config.mission)
    except ConfigError as exc:
        _refusal_is_one_line_per_problem(str(exc), "fuzzed")


@pytest.mark.timeout(240)
@FUZZ
@given(doc=mutated(_doc(FLEET)))
def test_fleet_files_mutated(doc, tmp_path_factory, memory_budget):
    path = tmp_path_factory.mktemp("f") / "fuzzed-fleet.toml"
    path.write_text(tomli_w.dumps(doc))
    try:
        load_fleet(path)
    except ConfigError as exc:
        _refusal_is_one_line_per_problem(str(exc), "fuzzed-fleet.toml")


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["vehicles"][0].update(id=10**12), "vehicles[0].id"),
        (lambda d: d["mission"].update(duration_s=1e9), "mission.duration_s"),
        (lambda d: d["gains"].update(k_pf=1e308), "gains.k_pf"),
    ],
)
def test_simulate_refuses_absurd_missions_in_one_line(edit, key, tmp_path, capsys):
    doc = _doc(MISSION)
    edit(doc)
    path = tmp_path / "absurd.toml"
    path.write_text(tomli_w.dumps(doc))
    assert main(["simulate", str(path), "--out", str(tmp_path / "out"), "--no-figures"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"absurd.toml: {key}: " in lines[0], lines
