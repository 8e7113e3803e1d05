"""Writing a mission back as TOML: `format_mission(mission, header)` (re-exported by
protocol.mission), so that `parse_mission(text.encode())` gives back an equal Mission."""

from __future__ import annotations

from typing import TYPE_CHECKING

from protocol.envelope import format_envelope
from protocol.validate import Vec3

if TYPE_CHECKING:
    from protocol.mission import Mission


def _f(x: float) -> str:
    return repr(float(x))


def _escape(c: str) -> str:
    return f"\\u{ord(c):04x}" if ord(c) < 0x10000 else f"\\U{ord(c):08x}"


def _toml_str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"')
    out = "".join(c if c.isprintable() else _escape(c) for c in out)
    return f'"{out}"'


def _v(x: Vec3) -> str:
    return "[" + ", ".join(_f(c) for c in x) + "]"


def format_mission(mission: Mission, header: str = "") -> str:
    """TOML text of `mission`; `parse_mission(text.encode())` gives back an equal Mission.

    `header` (any number of lines) is written first as `#` comments, e.g. how it was made.
    """
    m, g, t, pc = mission, mission.gains, mission.trigger, mission.pace
    o = m.origin
    lines = [f"# {line}".rstrip() for line in header.splitlines()] + ([""] if header else [])
    lines += [
        "[mission]",
        f"name = {_toml_str(m.name)}",
        f"duration_s = {_f(m.duration_s)}",
        f"rate_hz = {_f(m.rate_hz)}",
        f"origin = {{ lat_deg = {_f(o.lat_deg)}, lon_deg = {_f(o.lon_deg)}, "
        f"alt_m = {_f(o.alt_m)} }}",
        "",
        "[gains]",
        f"a = {_f(g.a)}",
        f"b = {_f(g.b)}",
        f"k_pf = {_f(g.k_pf)}",
        f"eta = {_f(g.eta)}",
        "",
        "[trigger]",
        f"kind = {_toml_str(t.kind)}",
        f"c1 = {_f(t.c1)}",
        f"c2 = {_f(t.c2)}",
        f"c3 = {_f(t.c3)}",
        "",
        "[pace]",
        f"initial = {_f(pc.initial)}",
        "steps = ["
        + ", ".join(f"{{ t_s = {_f(s.t_s)}, rate = {_f(s.rate)} }}" for s in pc.steps)
        + "]",
    ]
    if pc.ramp_per_s2 is not None:
        lines.append(f"ramp_per_s2 = {_f(pc.ramp_per_s2)}")
    lines += ["", *format_envelope(m.envelope)]
    lines += [
        "",
        "[topology]",
        "edges = [" + ", ".join(f"[{i}, {j}]" for i, j in m.edges) + "]",
    ]
    for v in m.vehicles:
        lines += [
            "",
            "[[vehicles]]",
            f"id = {v.id}",
            "control_points_enu_m = [",
            *(f"    {_v(q)}," for q in v.control_points_enu_m),
            "]",
            f"initial_offset_enu_m = {_v(v.initial_offset_enu_m)}",
        ]
    return "\n".join(lines) + "\n"
