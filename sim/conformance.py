"""The PX4 reference scenarios, flown by the bundled simulator the way they were recorded.

Each `fly_*` function drives a pure `sim.vehicle.Vehicle` in simulation time (= PX4 time)
exactly as ../shared/px4-reference/README.md says PX4 was driven (MAVSDK resends the last
setpoint at 20 Hz; the trajectory scenarios replay the recorded 50 Hz setpoint stream at the
PX4 time PX4 received it) and returns what the reference derives, under the reference's
names. `sim.conformance_table` compares them with PX4's figures; the test
tests/test_px4_conformance.py and `scripts/px4-conformance` use both.

    ref = Reference(path_to_px4_reference)
    figures = fly_velocity_horizontal(ref)      # {"north_12.achieved_max_m_s": 9.80, ...}
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.model import Setpoint
from sim.vehicle import Mode, Vehicle

DT = 1.0 / 250.0
SAMPLE_S = 0.02  # the reference's 50 Hz grid
NAN3 = (math.nan, math.nan, math.nan)
BOOT = {"takeoff": "A", "offboard_entry": "A", "position_step": "A",
        "velocity_horizontal": "A", "velocity_vertical": "A", "land": "A",
        "abort_after_takeoff": "B", "trajectory_line_6": "B", "trajectory_line_9": "B",
        "trajectory_line_11": "B", "trajectory_circle_6": "B", "offboard_loss": "B",
        "offboard_1hz_stream": "C"}  # fmt: skip


class Reference:
    """The recorded PX4 reference: JSON figures, CSV traces, the clock rate of each boot."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not (self.path / "summary.json").is_file():
            raise FileNotFoundError(
                f"PX4 reference not found at {self.path} (expected summary.json there: put "
                "shared/px4-reference beside the repository)"
            )
        self.summary = json.loads((self.path / "summary.json").read_text())

    def json(self, scenario: str) -> dict:
        return json.loads((self.path / f"{scenario}.json").read_text())

    def csv(self, scenario: str) -> list[dict[str, str]]:
        with open(self.path / f"{scenario}.csv", newline="") as f:
            return list(csv.DictReader(f))

    def wall_per_px4(self, scenario: str) -> float:
        return self.summary["timebase"][f"boot_{BOOT[scenario]}"]["wall_seconds_per_px4_second"]


@dataclass
class Sample:
    t: float
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    mode: Mode
    armed: bool


@dataclass
class Rig:
    """One vehicle on simulated time, with MAVSDK's habit of resending the last setpoint."""

    airframe: str | None = None
    v: Vehicle = field(init=False)
    t: float = 0.0
    log: list[Sample] = field(default_factory=list)
    resend: Setpoint | None = None  # what "MAVSDK" resends at 20 Hz
    _next_resend: float = 0.0
    _next_sample: float = 0.0
    events: list[tuple[float, str]] = field(default_factory=list)
    _last: tuple = ()

    def __post_init__(self) -> None:
        self.v = Vehicle(airframe=self.airframe)

    def send(self, sp: Setpoint, resend: bool = True) -> None:
        self.v.offboard_setpoint(self.t, sp)
        self.resend = sp if resend else None
        self._next_resend = self.t + 0.05

    def run(self, seconds: float, feed=None) -> None:
        """Advance `seconds`; `feed(t)` may send setpoints itself (then no resend)."""
        end = self.t + seconds - 1e-9
        while self.t < end:
            if feed is not None:
                feed(self.t)
            elif self.resend is not None and self.t >= self._next_resend:
                self.v.offboard_setpoint(self.t, self.resend)
                self._next_resend += 0.05
            self._note()
            self.v.tick(self.t, DT)
            self.t += DT
            self._note()
            if self.t >= self._next_sample - 1e-9:
                s = self.v.state
                v = self.v
                self.log.append(Sample(self.t, s.pos_ned_m, s.vel_ned_m_s, v.mode, v.armed))
                self._next_sample = self.t + SAMPLE_S

    def _note(self) -> None:
        now = (self.v.mode, self.v.armed)
        if now != self._last:
            self._last = now
            self.events.append((self.t, f"{now[0].name} {'armed' if now[1] else 'disarmed'}"))

    def mode_cmd(self, mode: Mode) -> str:
        r = self.v.request_mode(mode, self.t)
        return ("ACCEPTED", "TEMPORARILY_REJECTED", "DENIED", "UNSUPPORTED", "FAILED")[r]

    def texts(self) -> list[str]:
        out = [s.text for s in self.v.status]
        self.v.status.clear()
        return out

    def since(self, t0: float) -> list[Sample]:
        return [s for s in self.log if s.t >= t0 - 1e-9]

    def hover_offboard(self, pos: tuple[float, float, float], settle_s: float = 25.0) -> None:
        """Arm, climb in OFFBOARD to `pos` and settle there (the state each recorded
        offboard scenario started from)."""
        self.v.arm(self.t)
        self.run(1.2)
        self.send(Setpoint(pos_ned_m=pos, yaw_rad=0.0))
        self.mode_cmd(Mode.OFFBOARD)
        self.run(settle_s)


def _first(samples, pred):
    return next((s for s in samples if pred(s)), None)


def _t_first(samples, pred, t0: float) -> float | None:
    s = _first(samples, pred)
    return None if s is None else s.t - t0


def _mean(xs) -> float:
    xs = list(xs)
    return sum(xs) / len(xs) if xs else math.nan


# --- scenarios ----------------------------------------------------------------------------


def fly_takeoff(ref: Reference, airframe: str | None = None, hold_after_s: float | None = None):
    """arm, 1.5 s later takeoff() at the default altitude (abort: HOLD `hold_after_s` later)."""
    r = Rig(airframe)
    r.run(1.0)
    r.v.arm(r.t)
    r.run(1.5)
    t0 = r.t
    r.v.takeoff(r.t)
    if hold_after_s is not None:
        r.run(hold_after_s)
        hold = r.mode_cmd(Mode.HOLD)
    r.run(15.0 if hold_after_s is not None else 14.0)
    after = r.since(t0)
    out = {
        "takeoff_call_to_climb_start_s": _t_first(after, lambda s: -s.vel[2] > 0.15, t0),
        "max_climb_rate_m_s": max(-s.vel[2] for s in after),
        "max_altitude_m": max(-s.pos[2] for s in after),
        "final_altitude_m": -after[-1].pos[2],
        "modes": [e for _, e in r.events],
        "final_mode_armed": f"{r.v.mode.name} {'armed' if r.v.armed else 'disarmed'}",
        "texts": r.texts(),
    }
    end = next((t for t, e in r.events if t > t0 and e.startswith("HOLD")), None)
    if hold_after_s is None and end is not None:
        out["takeoff_call_to_takeoff_end_s"] = end - t0
        out["altitude_at_takeoff_end_m"] = -_first(after, lambda s: s.t >= end).pos[2]
    else:
        out["hold_ack"] = hold
    return out


def fly_abort_after_takeoff(ref: Reference, airframe: str | None = None):
    return fly_takeoff(ref, airframe, hold_after_s=0.2)


def fly_offboard_entry(ref: Reference, airframe: str | None = None):
    """(b2) DO_SET_MODE OFFBOARD without any setpoint; (c) raw setpoints at 1 Hz for 3 s,
    DO_SET_MODE 0.1 s after the last, then Hold; (a) one setpoint, start at once."""
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -2.5))
    r.mode_cmd(Mode.HOLD)
    r.resend, r.v._sp = None, None  # a fresh client: no setpoint ever sent
    r.run(3.0)
    r.texts()
    out: dict[str, Any] = {"b2_ack": r.mode_cmd(Mode.OFFBOARD), "b2_text": r.texts()[-1:]}
    here = r.v.state.pos_ned_m
    t_last = 0.0
    for _ in range(3):
        r.send(Setpoint(pos_ned_m=here), resend=False)
        t_last = r.t
        r.run(1.0 if _ < 2 else 0.1)
    out["c_ack"] = r.mode_cmd(Mode.OFFBOARD)
    r.run(0.5)
    out["c_mode_0.6s_after"] = r.v.mode.name
    r.run(2.0)
    lost = next((t for t, e in r.events if t > t_last and e.startswith("POSCTL")), None)
    out["c_loss_after_last_setpoint_s"] = None if lost is None else lost - t_last
    out["c_failsafe_text"] = [t for t in r.texts() if "Failsafe" in t][:1]
    out["c_hold_ack"] = r.mode_cmd(Mode.HOLD)
    r.run(3.0)
    r.send(Setpoint(pos_ned_m=r.v.state.pos_ned_m))
    out["a_ack"] = r.mode_cmd(Mode.OFFBOARD)
    r.run(1.0)
    out["a_mode_1s_after"] = r.v.mode.name
    return out


def fly_position_step(ref: Reference, airframe: str | None = None):
    step = ref.json("position_step")["step_m"]
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -10.0))
    t0, x0 = r.t, r.v.state.pos_ned_m[0]
    r.send(Setpoint(pos_ned_m=(x0 + step, 0.0, -10.0), yaw_rad=0.0))
    r.run(20.0)
    after = r.since(t0)
    prog = [(s.t - t0, (s.pos[0] - x0) / step) for s in after]
    speeds = [math.hypot(*s.vel[:2]) for s in after]
    outside = [t for t, f in prog if abs(f - 1.0) > 0.02]
    return {
        "max_speed_m_s": max(speeds),
        "overshoot_m": max(0.0, max(f for _, f in prog) - 1.0) * step,
        "t_63pct_s": next(t for t, f in prog if f >= 0.63),
        "t_90pct_s": next(t for t, f in prog if f >= 0.90),
        "settle_time_2pct_band_s": outside[-1] if outside else 0.0,
    }


def _segments(r: Rig, plan, axis: int, sign: float):
    out = {}
    for name, cmd, seconds in plan:
        t0 = r.t
        v = [0.0, 0.0, 0.0]
        v[axis] = cmd * (1 if axis == 2 else sign)
        r.send(Setpoint(vel_ned_m_s=(v[0], v[1], v[2]), yaw_rad=0.0))
        r.run(seconds)
        seg = r.since(t0)
        out[name] = (t0, seg)
    return out


def fly_velocity_horizontal(ref: Reference, airframe: str | None = None):
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -10.0))
    plan = [
        ("north_5", 5.0, 8.0),
        ("stop_from_5", 0.0, 9.0),
        ("north_8", 8.0, 8.0),
        ("stop_from_8", 0.0, 10.0),
        ("north_12", 12.0, 10.0),
        ("stop_from_12", 0.0, 10.0),
    ]
    segs = _segments(r, plan, 0, 1.0)
    out = {}
    for name, cmd, seconds in plan:
        t0, seg = segs[name]
        vn = [(s.t - t0, s.vel[0]) for s in seg]
        if cmd > 0:
            out[f"{name}.achieved_max_m_s"] = max(v for _, v in vn)
            out[f"{name}.achieved_mean_last_2s_m_s"] = _mean(v for t, v in vn if t >= seconds - 2)
            out[f"{name}.t_to_50pct_s"] = next(t for t, v in vn if v >= 0.5 * cmd)
        else:
            out[f"{name}.v_at_1s_m_s"] = next(v for t, v in vn if t >= 1.0)
            out[f"{name}.v_at_3s_m_s"] = next(v for t, v in vn if t >= 3.0)
    return out


def fly_velocity_vertical(ref: Reference, airframe: str | None = None):
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -10.0))
    plan = [
        ("climb_3", -3.0, 4.0),
        ("stop_climb_3", 0.0, 3.0),
        ("climb_5", -5.0, 4.0),
        ("stop_climb_5", 0.0, 3.0),
        ("descend_1.5", 1.5, 4.0),
        ("stop_descend_1.5", 0.0, 3.0),
        ("descend_3", 3.0, 4.0),
        ("stop_descend_3", 0.0, 3.0),
    ]
    segs = _segments(r, plan, 2, 1.0)
    out = {}
    for name, cmd, seconds in plan:
        if cmd == 0.0:
            continue
        t0, seg = segs[name]
        vd = [(s.t - t0, s.vel[2]) for s in seg]
        out[f"{name}.achieved_vd_mean_last_1p5s_m_s"] = _mean(
            v for t, v in vd if t >= seconds - 1.5
        )
        if name in ("climb_3", "descend_1.5"):
            out[f"{name}.t_to_90pct_s"] = next(t for t, v in vd if v / cmd >= 0.9)
    return out
