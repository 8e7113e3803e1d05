"""Pre-flight: refuse to arm, with one line saying why, a plan the vehicle should not fly.

- `plan_refusal`: the flown points (p_d,i(t) and p_d,i(t) + offset over [0, t_f], the run-up
  start) and home inside the geofence, and at least min_altitude_m above home.
- `autopilot_refusal`: the plan's peak speeds at the schedule's highest pace
  (`agent.core.envelope.plan_peaks`) within the autopilot's own limits MPC_XY_VEL_MAX,
  MPC_Z_VEL_MAX_UP and MPC_Z_VEL_MAX_DN, read from the vehicle before arming. PX4 clamps its
  velocity setpoint to them, so a plan above them lags its schedule for as long as it asks for
  more, and the coordination law turns the lag into a slower fleet.
- `failsafe_check`: what the autopilot does when the agent's setpoints stop (its process died
  or froze): PX4 waits COM_OF_LOSS_T, then acts on COM_OBL_RC_ACT. With no agent and no RC,
  only an action that lands brings the vehicle down: 0-2 (Position/Altitude/Manual: without RC
  PX4 descends at MPC_LAND_SPEED where it is, lands and disarms — the reference trace's
  offboard_loss; an RC pilot gets the sticks), 3 (RTL: lands at home) and 4 (Land, after
  COM_FAIL_ACT_T in Hold). 5 (Hold) hovers until the battery fails, 6 (terminate) and 7
  (disarm) drop it. The agent file's `safety.offboard_loss` decides: "land" (the default)
  sets 4 unless it already is (Land lands where the vehicle is, RC or not, and descends
  faster than Position from altitude); "descend" sets 0; "verify" sets nothing and refuses to
  arm on 5-7. COM_OF_LOSS_T above `OFFBOARD_LOSS_MAX_S` refuses to arm (the vehicle would fly
  its last setpoint that long). One `autopilot_failsafe` event has the values.
- A parameter that cannot be read refuses too: the check is a safety gate, and a gate that
  opens when it cannot see would hide the very link or autopilot problem it ran into. (The
  bundled simulator and PX4 both answer these reads.)
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from agent.core.envelope import Peaks, plan_peaks
from protocol.errors import CpfError

# (parameter, field of Peaks, how the plan moves)
AUTOPILOT_LIMITS = (
    ("MPC_XY_VEL_MAX", "speed_h_m_s", "horizontally"),
    ("MPC_Z_VEL_MAX_UP", "speed_up_m_s", "climbing"),
    ("MPC_Z_VEL_MAX_DN", "speed_down_m_s", "descending"),
)
PARAM_READ_TIMEOUT_S = 5.0  # for all three reads together

# COM_OBL_RC_ACT: PX4's offboard-loss actions (commander's COM_OBL_RC_ACT enum).
OFFBOARD_LOSS_ACTIONS = {0: "Position", 1: "Altitude", 2: "Manual", 3: "Return", 4: "Land",
                         5: "Hold", 6: "Terminate", 7: "Disarm"}  # fmt: skip
LANDS_AN_ORPHAN = frozenset({0, 1, 2, 3, 4})  # without RC or agent the vehicle comes down
OFFBOARD_LOSS_SETS = {"land": 4, "descend": 0, "verify": None}  # safety.offboard_loss
OFFBOARD_LOSS_MAX_S = 5.0  # COM_OF_LOSS_T above this refuses to arm (PX4's default is 1 s)


def planned_points(mission, vehicle_id: int, trajectory) -> np.ndarray:
    """p_d,i(t) and p_d,i(t) + offset at the control rate over [0, t_f] (the vehicle converges
    from one to the other), shape (2N, 3)."""
    t_f = mission.duration_s
    t = np.linspace(0.0, t_f, max(2, int(math.ceil(t_f * mission.rate_hz)) + 1))
    path = np.asarray(trajectory.position(t), dtype=float)
    offset = np.array(mission.vehicle(vehicle_id).initial_offset_enu_m, dtype=float)
    return np.vstack([path, path + offset])


def plan_refusal(
    flown_enu_m: np.ndarray, run_up_start_enu_m: np.ndarray, home_enu_m: np.ndarray, safety
) -> str | None:
    """`flown_enu_m` (N × 3) is the planned trajectory with and without the offset; None if the
    plan, its run-up start and home keep the geofence and min altitude of `safety`."""
    flown = np.vstack([flown_enu_m, np.asarray(run_up_start_enu_m, dtype=float)[None, :]])
    radius = np.hypot(flown[:, 0], flown[:, 1])
    worst = int(np.argmax(radius))
    fence = safety.geofence_radius_m
    if radius[worst] > fence:
        where = "run-up start" if worst == len(flown) - 1 else "planned trajectory"
        return (
            f"refusing to arm: the {where} reaches {radius[worst]:.1f} m from the mission "
            f"origin, outside geofence_radius_m = {fence:g}"
        )
    home_radius = float(np.hypot(home_enu_m[0], home_enu_m[1]))
    if home_radius > fence:
        return (
            f"refusing to arm: home is {home_radius:.1f} m from the mission origin, outside "
            f"geofence_radius_m = {fence:g}"
        )
    lowest = float(np.min(flown[:, 2]) - home_enu_m[2])
    if lowest < safety.min_altitude_m:
        return (
            f"refusing to arm: the planned trajectory goes down to {lowest:.1f} m above "
            f"home, below min_altitude_m = {safety.min_altitude_m:g}"
        )
    return None


def autopilot_refusal(vehicle_id: int, peaks: Peaks, limits: dict[str, float]) -> str | None:
    """The first limit of `limits` (parameter → value) the plan exceeds, as one line; None if
    the autopilot would clamp nothing."""
    for name, field, how in AUTOPILOT_LIMITS:
        need = float(getattr(peaks, field))
        limit = limits[name]
        if need > limit + 1e-6:
            return (
                f"vehicle {vehicle_id}: refusing to arm: the plan needs {need:.1f} m/s {how} "
                f"at pace {peaks.pace:g}, above the autopilot's {name} = {limit:g} m/s"
            )
    return None


async def read_autopilot_limits(vehicle, vehicle_id: int) -> tuple[dict[str, float], str | None]:
    """(parameter → value, None), or what was read and the one line saying what could not be."""
    limits: dict[str, float] = {}
    try:
        async with asyncio.timeout(PARAM_READ_TIMEOUT_S):
            for name, _, _ in AUTOPILOT_LIMITS:
                limits[name] = await vehicle.get_param_float(name)
    except (CpfError, OSError, TimeoutError) as exc:
        missing = next(n for n, _, _ in AUTOPILOT_LIMITS if n not in limits)
        why = str(exc) or f"no answer within {PARAM_READ_TIMEOUT_S:g} s"
        return limits, (
            f"vehicle {vehicle_id}: refusing to arm: cannot read the autopilot's {missing} "
            f"({why}), so the plan cannot be checked against it"
        )
    return limits, None


async def autopilot_check(
    vehicle, vehicle_id: int, trajectory, pace
) -> tuple[dict[str, float], str | None]:
    """(the limits read and the plan's peaks, for the event log; the refusal line or None)."""
    peaks = plan_peaks(trajectory, pace)
    limits, why = await read_autopilot_limits(vehicle, vehicle_id)
    fields = {
        **limits,
        "pace": peaks.pace,
        "plan_speed_h_m_s": peaks.speed_h_m_s,
        "plan_speed_up_m_s": peaks.speed_up_m_s,
        "plan_speed_down_m_s": peaks.speed_down_m_s,
    }
    return fields, why or autopilot_refusal(vehicle_id, peaks, limits)


def _action(value: int) -> str:
    return f"{value} ({OFFBOARD_LOSS_ACTIONS.get(value, 'unknown')})"


async def failsafe_check(vehicle, vehicle_id: int, choice: str) -> tuple[dict, str | None]:
    """Read COM_OF_LOSS_T and COM_OBL_RC_ACT, set COM_OBL_RC_ACT as `choice` (a key of
    `OFFBOARD_LOSS_SETS`) says, read it back: (the values, for the `autopilot_failsafe`
    event; the refusal line or None)."""
    fields: dict = {"choice": choice}
    want = OFFBOARD_LOSS_SETS[choice]
    step = "reading COM_OF_LOSS_T"
    try:
        async with asyncio.timeout(PARAM_READ_TIMEOUT_S):
            loss_s = fields["COM_OF_LOSS_T"] = await vehicle.get_param_float("COM_OF_LOSS_T")
            step = "reading COM_OBL_RC_ACT"
            action = fields["COM_OBL_RC_ACT_found"] = await vehicle.get_param_int("COM_OBL_RC_ACT")
            if want is not None and action != want:
                step = f"setting COM_OBL_RC_ACT = {want}"
                await vehicle.set_param_int("COM_OBL_RC_ACT", want)
                step = "reading COM_OBL_RC_ACT back"
                action = await vehicle.get_param_int("COM_OBL_RC_ACT")
            fields["COM_OBL_RC_ACT"] = action
    except (CpfError, OSError, TimeoutError) as exc:
        why = str(exc) or f"no answer within {PARAM_READ_TIMEOUT_S:g} s"
        return fields, (f"vehicle {vehicle_id}: refusing to arm: {step} failed ({why}), so "
                        "what the autopilot does if this agent dies is unknown")  # fmt: skip
    fields["action"] = OFFBOARD_LOSS_ACTIONS.get(action, "unknown")
    fields["changed"] = action != fields["COM_OBL_RC_ACT_found"]
    if want is not None and action != want:
        return fields, (f"vehicle {vehicle_id}: refusing to arm: COM_OBL_RC_ACT reads "
                        f"{_action(action)} after setting it to {_action(want)}")  # fmt: skip
    if action not in LANDS_AN_ORPHAN:
        return fields, (
            f"vehicle {vehicle_id}: refusing to arm: the autopilot's offboard-loss action "
            f"COM_OBL_RC_ACT = {_action(action)} would not land the vehicle if this agent "
            "died; set COM_OBL_RC_ACT to 4 (Land), or safety.offboard_loss = \"land\" in the "
            "agent file"
        )
    if not 0.0 <= loss_s <= OFFBOARD_LOSS_MAX_S:
        return fields, (
            f"vehicle {vehicle_id}: refusing to arm: the autopilot's COM_OF_LOSS_T = "
            f"{loss_s:g} s, the vehicle would fly its last setpoint that long if this agent "
            f"died; set COM_OF_LOSS_T to at most {OFFBOARD_LOSS_MAX_S:g} s (PX4's default 1 s)"
        )
    return fields, None
