"""Mission files: round trip, mission id, and one clear line per problem in a bad file."""

import dataclasses
from pathlib import Path

import pytest
from agent_util import cpf_here
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.coordination import vehicle_trajectory
from protocol.errors import ConfigError
from protocol.frames import Geodetic
from protocol.mission import (
    Envelope,
    Gains,
    Mission,
    PaceSpec,
    PaceStep,
    Trigger,
    VehicleSpec,
    format_mission,
    load_mission,
    parse_mission,
)

FIVE = Path(__file__).parent / "missions" / "five.toml"


def five_text() -> str:
    return FIVE.read_text()


def test_loads_the_test_mission():
    m = load_mission(FIVE)
    assert m.ids == (1, 2, 3, 4, 5)
    assert m.in_neighbours(3) == (1, 2)
    assert m.out_neighbours(1) == (2, 3)
    assert m.vehicle(4).initial_offset_enu_m == (0.0, -4.0, 0.0)
    assert m.pace.steps == (PaceStep(11.58, 1.4),)
    assert vehicle_trajectory(m, 1).position(0.0).tolist() == [-20.0, 0.0, 20.0]


def test_mission_id_is_64_bit_and_follows_the_bytes():
    data = FIVE.read_bytes()
    a = parse_mission(data, "a.toml")
    assert 0 <= a.mission_id < 2**64
    assert parse_mission(data, "b.toml").mission_id == a.mission_id
    changed = parse_mission(data + b"\n# a comment\n", "a.toml")
    assert changed == a and changed.mission_id != a.mission_id


finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
pos = st.floats(1e-3, 1e2, allow_nan=False)  # within every gain's and trigger's bounds
pace = st.floats(0.05, 5.0)
vec = st.tuples(finite, finite, finite)
offset = st.tuples(*(st.floats(-1e3, 1e3),) * 3)


@st.composite
def missions(draw):
    n = draw(st.integers(1, 5))
    vehicles = tuple(
        VehicleSpec(i, tuple(draw(st.lists(vec, min_size=2, max_size=6))), draw(offset))
        for i in range(1, n + 1)
    )
    edges = tuple((i + 1, i) for i in range(1, n))  # a chain from vehicle 1
    times = sorted(set(draw(st.lists(st.floats(0, 100), max_size=3))))
    steps = tuple(PaceStep(t, draw(pace)) for t in times)
    return Mission(
        name=draw(st.text(min_size=1, max_size=12).filter(str.strip)),
        duration_s=draw(st.floats(1.0, 3600.0)),
        rate_hz=draw(st.floats(5.0, 500.0)),
        origin=Geodetic(
            draw(st.floats(-90, 90)), draw(st.floats(-180, 180)), draw(st.floats(-500, 9000))
        ),
        gains=Gains(draw(pos), draw(pos), draw(pos), draw(pos)),
        trigger=Trigger(
            draw(st.sampled_from(["event", "periodic"])), draw(st.floats(1e-3, 10.0)), 0.0,
            draw(pos),
        ),
        pace=PaceSpec(draw(pace), steps, draw(st.none() | pos)),
        edges=edges,
        vehicles=vehicles,
        envelope=Envelope(*(draw(st.floats(0.1, 20.0)) for _ in range(5))),
    )


@settings(max_examples=80, deadline=None)
@given(missions())
def test_format_mission_loads_back_equal(mission):
    again = parse_mission(format_mission(mission).encode(), "x.toml")
    assert again == mission


def test_envelope_defaults_to_the_sih_quad_with_margin_and_is_part_of_the_id():
    m = load_mission(FIVE)
    # below PX4's SIH quad: ~9.8 m/s top speed, ~2.85 climb, MPC_Z_VEL_MAX_DN 1.5
    assert m.envelope == Envelope(8.5, 2.5, 1.2, 3.0, 2.0)
    text = five_text() + "\n[envelope]\nmax_speed_down_m_s = 2.5\n"
    faster = parse_mission(text.encode(), "f.toml")
    assert faster.envelope.max_speed_down_m_s == 2.5
    assert faster.envelope.max_speed_h_m_s == 8.5  # the keys not given keep their defaults
    assert faster.mission_id != m.mission_id
    assert "[envelope]\nmax_speed_h_m_s = 8.5\n" in format_mission(m)


def test_format_mission_header_is_a_comment():
    m = load_mission(FIVE)
    text = format_mission(m, header="made by a test\nsecond line")
    assert text.startswith("# made by a test\n# second line\n")
    assert parse_mission(text.encode(), "h.toml") == m


def replace_line(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


BAD = [
    # (what the user did, edit of five.toml, the key the one line must name, a phrase in it)
    ("typo in a key", lambda t: replace_line(t, "k_pf =", "kpf ="), "gains.kpf", "unknown key"),
    ("missing gain", lambda t: replace_line(t, "eta = 12.0\n", ""), "gains.eta", "missing"),
    ("string gain", lambda t: replace_line(t, "a = 3.75", 'a = "3.75"'), "gains.a", "number"),
    ("negative gain", lambda t: replace_line(t, "b = 4.82", "b = -4.82"), "gains.b",
     "within (0, 100]"),
    ("zero duration", lambda t: replace_line(t, "duration_s = 21.1", "duration_s = 0"),
     "mission.duration_s", "within [1, 3600] s"),
    ("nan", lambda t: replace_line(t, "eta = 12.0", "eta = nan"), "gains.eta", "finite"),
    ("inf point", lambda t: replace_line(t, "[-20.0, 40.0, 20.0]", "[-20.0, inf, 20.0]"),
     "vehicles[0].control_points_enu_m[1]", "finite"),
    ("2-d point", lambda t: replace_line(t, "[-20.0, 40.0, 20.0]", "[-20.0, 40.0]"),
     "vehicles[0].control_points_enu_m[1]", "[x, y, z]"),
    ("huge id", lambda t: replace_line(t, "id = 5", "id = 1000000000000"), "vehicles[4].id",
     "within [1, 250]"),
    ("id beyond a float", lambda t: replace_line(t, "id = 5", "id = " + "9" * 400),
     "vehicles[4].id", "an integer of 400 digits"),
    ("gain beyond a float", lambda t: replace_line(t, "a = 3.75", "a = " + "9" * 400),
     "gains.a", "number too large"),
    ("duration of 1e9 s", lambda t: replace_line(t, "duration_s = 21.1", "duration_s = 1e9"),
     "mission.duration_s", "within [1, 3600] s"),
    ("absurd pace step", lambda t: replace_line(t, "rate = 1.4", "rate = 1e9"),
     "pace.steps[0].rate", "within [0.05, 5]"),
    ("point at 1e300", lambda t: replace_line(t, "[-20.0, 40.0, 20.0]", "[-20.0, 1e300, 20.0]"),
     "vehicles[0].control_points_enu_m[1]", "±20000 m"),
    ("origin in orbit", lambda t: replace_line(t, "alt_m = 488.0", "alt_m = 1e18"),
     "mission.origin.alt_m", "m AMSL"),
    ("k_pf of 1e308", lambda t: replace_line(t, "k_pf = 1.5", "k_pf = 1e308"), "gains.k_pf",
     "within (0, 100]"),
    ("bad offset", lambda t: replace_line(t, "initial_offset_enu_m = [0.0, 4.0, 0.0]",
                                          "initial_offset_enu_m = 4.0"),
     "vehicles[2].initial_offset_enu_m", "[x, y, z]"),
    ("duplicate id", lambda t: replace_line(t, "id = 2", "id = 1"), "vehicles[1].id", "duplicate"),
    ("gap in ids", lambda t: replace_line(t, "id = 5", "id = 7"), "vehicles", "missing [5, 6]"),
    ("unknown vehicle in edge", lambda t: replace_line(t, "[3, 1]]", "[3, 9]]"),
     "topology.edges[5]", "unknown vehicle"),
    ("self-loop", lambda t: replace_line(t, "[3, 1]]", "[3, 3]]"), "topology.edges[5]",
     "self-loop"),
    ("unknown trigger", lambda t: replace_line(t, 'kind = "event"', 'kind = "sometimes"'),
     "trigger.kind", '"periodic"'),
    ("unknown table", lambda t: t + "\n[wind]\nspeed = 3\n", "wind", "unknown table"),
    ("absurd control rate", lambda t: replace_line(t, "rate_hz = 50.0", "rate_hz = 1e6"),
     "mission.rate_hz", "within [5, 500] Hz"),
    ("steps out of order", lambda t: replace_line(
        t, "steps = [{ t_s = 11.58, rate = 1.4 }]",
        "steps = [{ t_s = 11.58, rate = 1.4 }, { t_s = 5.0, rate = 1.0 }]"),
     "pace.steps[1].t_s", "increasing"),
    ("envelope typo", lambda t: t + "\n[envelope]\nmax_speed_dwn_m_s = 1.0\n",
     "envelope.max_speed_dwn_m_s", "did you mean 'max_speed_down_m_s'?"),
    ("envelope zero", lambda t: t + "\n[envelope]\nmax_accel_v_m_s2 = 0\n",
     "envelope.max_accel_v_m_s2", "positive"),
    ("envelope absurd", lambda t: t + "\n[envelope]\nmax_speed_h_m_s = 85\n",
     "envelope.max_speed_h_m_s", "at most 50"),
    ("envelope string", lambda t: t + '\n[envelope]\nmax_speed_up_m_s = "fast"\n',
     "envelope.max_speed_up_m_s", "number"),
    ("envelope not a table", lambda t: "envelope = 3\n" + t, "envelope", "expected a table"),
]


@pytest.mark.parametrize("what,edit,key,phrase", BAD, ids=[b[0] for b in BAD])
def test_bad_mission_gives_one_line_naming_file_and_key(tmp_path, what, edit, key, phrase):
    path = tmp_path / "bad.toml"
    path.write_text(edit(five_text()))
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    lines = str(info.value).splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"bad.toml: {key}: "), lines[0]
    assert phrase in lines[0]


def test_no_spanning_tree_names_the_unreachable_vehicles(tmp_path):
    path = tmp_path / "split.toml"
    path.write_text(replace_line(five_text(), "edges = [[2, 1], [3, 2], [4, 3], [5, 4], [1, 5], "
                                 "[3, 1]]", "edges = [[2, 1], [3, 2], [5, 4]]"))
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    (line,) = str(info.value).splitlines()
    assert line.startswith("split.toml: topology.edges: no directed spanning tree")
    assert "[4, 5] cannot be reached" in line


def test_every_problem_gets_its_own_line(tmp_path):
    text = replace_line(five_text(), "a = 3.75", "a = 0")
    text = replace_line(text, "rate_hz = 50.0", "rate_hz = -1")
    text = replace_line(text, "[3, 1]]", "[3, 3]]")
    path = tmp_path / "many.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    lines = str(info.value).splitlines()
    keys = sorted(line.split(": ")[1] for line in lines)
    assert keys == ["gains.a", "mission.rate_hz", "topology.edges[5]"]


def test_not_toml_is_one_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[mission\nname = 1\n")
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    assert str(info.value).startswith("broken.toml: not valid TOML")


@pytest.mark.parametrize("command", ["check", "simulate"])
def test_cpf_exits_2_without_traceback_on_a_bad_mission(tmp_path, command):
    path = tmp_path / "bad.toml"
    path.write_text(replace_line(five_text(), "k_pf =", "kpf ="))
    args = [command, str(path)]
    if command == "simulate":
        args += ["--out", str(tmp_path / "out")]
    proc = cpf_here(*args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"cpf {command}: error: bad.toml: gains.kpf: unknown key; did you mean 'k_pf'? "
        "(allowed: a, b, k_pf, eta)"
    ]


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read mission file"):
        load_mission(tmp_path / "nope.toml")


def test_vehicle_lookup_of_unknown_id_fails_loudly():
    m = load_mission(FIVE)
    with pytest.raises(KeyError):
        m.vehicle(6)
    assert dataclasses.replace(m, name="other") != m
