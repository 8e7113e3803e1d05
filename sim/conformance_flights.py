"""The rest of the PX4 reference scenarios (see sim.conformance): trajectories replayed from
the recorded setpoint stream, land, offboard loss and the 1 Hz offboard stream."""

from __future__ import annotations

import math

from sim.conformance import Reference, Rig, _first, _mean
from sim.model import Setpoint
from sim.vehicle import Mode


def _f(x: str) -> float:
    return float(x) if x not in ("", "nan") else math.nan


def _row_setpoint(row: dict[str, str]) -> Setpoint:
    pos = (_f(row["sp_north_m"]), _f(row["sp_east_m"]), _f(row["sp_down_m"]))
    vel = (_f(row["sp_vn_m_s"]), _f(row["sp_ve_m_s"]), _f(row["sp_vd_m_s"]))
    acc = (_f(row["sp_an_m_s2"]), _f(row["sp_ae_m_s2"]), _f(row["sp_ad_m_s2"]))
    return Setpoint(pos, vel, acc, yaw_rad=0.0)


def fly_trajectory(ref: Reference, scenario: str, airframe: str | None = None):
    """Replay the recorded 50 Hz pos+vel+acc stream at the PX4 time PX4 received it."""
    rows = [r for r in ref.csv(scenario) if r["sp_north_m"] not in ("", "nan")]
    nominal = ref.json(scenario)["profile"]["V"]
    k = ref.wall_per_px4(scenario)
    r = Rig(airframe)
    first = _row_setpoint(rows[0])
    r.hover_offboard(first.pos_ned_m)
    t0 = r.t
    stream = [(t0 + float(row["t_s"]) / k, _row_setpoint(row)) for row in rows]
    i = 0
    active: list[Setpoint] = [first]

    def feed(t: float) -> None:
        nonlocal i
        while i < len(stream) and stream[i][0] <= t + 1e-9:
            active[0] = stream[i][1]
            r.v.offboard_setpoint(t, active[0])
            i += 1

    along, cross, speeds, all_speeds = [], [], [], []
    end = stream[-1][0] - t0
    steps = int(end / 0.02)
    for _ in range(steps):
        r.run(0.02, feed)
        sp, s = active[0], r.v.state
        all_speeds.append(math.hypot(*s.vel_ned_m_s[:2]))
        v = math.hypot(sp.vel_ned_m_s[0], sp.vel_ned_m_s[1])
        if v >= 0.98 * nominal:
            ux, uy = sp.vel_ned_m_s[0] / v, sp.vel_ned_m_s[1] / v
            ex, ey = s.pos_ned_m[0] - sp.pos_ned_m[0], s.pos_ned_m[1] - sp.pos_ned_m[1]
            along.append(ex * ux + ey * uy)
            cross.append(-ex * uy + ey * ux)
            speeds.append(all_speeds[-1])
    return {
        "cruise_achieved_speed_mean_m_s": _mean(speeds),
        "max_speed_overall_m_s": max(all_speeds),
        "cruise_along_track_error_mean_m": _mean(along),
        "cruise_cross_track_error_rms_m": math.sqrt(_mean(c * c for c in cross)),
    }


def fly_land(ref: Reference, airframe: str | None = None):
    """Hover at 10 m in Hold, then land(): descent profile, land detector, auto-disarm."""
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -10.0))
    r.resend = None
    r.mode_cmd(Mode.HOLD)
    r.run(2.0)
    r.texts()
    t0 = r.t
    r.v.land(r.t)
    landed_t = None
    while r.t - t0 < 40.0 and r.v.armed:
        r.run(0.02)
        if landed_t is None and r.v.landed:
            landed_t = r.t - t0
    after = r.since(t0)
    bands = {"8-10m": (8.0, 10.0), "5-8m": (5.0, 8.0), "3-5m": (3.0, 5.0), "1-3m": (1.0, 3.0)}
    out = {
        "max_descent_rate_m_s": max(s.vel[2] for s in after),
        "t_land_detected_s": landed_t,
        "t_disarm_s": r.t - t0 if not r.v.armed else None,
        "land_detected_to_disarm_s": None
        if landed_t is None or r.v.armed
        else (r.t - t0) - landed_t,
        "modes": [e for t, e in r.events if t >= t0],
        "texts": r.texts(),
    }
    for name, (lo, hi) in bands.items():
        out[f"descent_{name}_m_s"] = _mean(s.vel[2] for s in after if lo <= -s.pos[2] < hi)
    return out


def fly_offboard_loss(ref: Reference, airframe: str | None = None):
    """OFFBOARD hover at 10 m, then the client dies: setpoints stop at once."""
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -10.0))
    r.resend = None
    t0 = r.v._sp_last_t
    landed_t = None
    while r.t - t0 < 60.0 and r.v.armed:
        r.run(0.02)
        if landed_t is None and r.v.landed:
            landed_t = r.t - t0
    after = r.since(t0)
    posctl = next((t for t, e in r.events if t > t0 and e.startswith("POSCTL")), None)
    descending = [s.vel[2] for s in after if s.mode == Mode.POSCTL and -s.pos[2] > 0.5
                  and s.t - t0 > (posctl or 0) - t0 + 3.0]  # fmt: skip
    return {
        "loss_to_nav_state_change_s": None if posctl is None else posctl - t0,
        "mode_entered": _first(after, lambda s: s.mode != Mode.OFFBOARD).mode.name,
        "descent_rate_mean_while_descending_m_s": _mean(descending),
        "t_land_detected_from_loss_s": landed_t,
        "loss_to_disarm_s": None if r.v.armed else r.t - t0,
        "mode_after_disarm": r.v.mode.name,
        "texts": [t for t in r.texts() if "Failsafe" in t][:1],
    }


def fly_offboard_1hz_stream(ref: Reference, airframe: str | None = None):
    """In Hold at 2.5 m: position setpoints at the recorded 1 Hz times, DO_SET_MODE OFFBOARD
    0.1 s after the 4th, no resend; then nothing."""
    doc = ref.json("offboard_1hz_stream")
    k = ref.wall_per_px4("offboard_1hz_stream")
    times = [t / k for t in doc["setpoint_times_s"]]
    r = Rig(airframe)
    r.hover_offboard((0.0, 0.0, -2.5))
    r.resend = None
    r.mode_cmd(Mode.HOLD)
    r.v._sp = None
    r.run(3.0)
    t0, here = r.t, r.v.state.pos_ned_m
    sent = 0
    ack = None
    modes_during = set()

    def feed(t: float) -> None:
        nonlocal sent
        while sent < len(times) and t0 + times[sent] <= t + 1e-9:
            r.v.offboard_setpoint(t, Setpoint(pos_ned_m=here))
            sent += 1

    while r.t < t0 + times[3] + 0.1 / k:
        r.run(0.004, feed)
    ack = r.mode_cmd(Mode.OFFBOARD)
    while r.t < t0 + times[-1]:
        r.run(0.004, feed)
        modes_during.add(r.v.mode.name)
    last = r.t
    r.run(3.0, feed)
    lost = next((t for t, e in r.events if t > last - 0.01 and e.startswith("POSCTL")), None)
    return {
        "ack": ack,
        "modes_while_streaming": sorted(modes_during),
        "loss_after_last_setpoint_s": None if lost is None else lost - (t0 + times[-1]),
    }
