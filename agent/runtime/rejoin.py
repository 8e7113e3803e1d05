"""Rejoin: an agent restarted mid-mission (same agent file, same mission) takes its vehicle
back and re-enters the coordination where the fleet is.

- HEALTH (`after_health`): armed and in the air (HOLD after the offboard-loss failsafe, or
  LAND descending) → REJOIN, taking the vehicle back in offboard (a hold-here setpoint). On
  the ground while the mission is under way (its epoch known, more than `max_late_start_s`
  old) it says so and does not take off again (Abort of kind rejoin, exit 1).
- REJOIN (`rejoin`): hover and listen until the epoch is known (`start.StartNegotiation.
  under_way`: a START heard, or the authenticated STATUS of vehicles coordinating) and at
  least one coordinating vehicle was heard, or `LISTEN_PERIODS` status periods (+1 s) have
  gone. Then: nothing under way → STAGING (the old in-air start: stage, READY, wait for
  START); the mission over (t ≥ t_f, or every vehicle heard has arrived) or the vehicle more
  than `max_distance_m` from its path → Abort (hold and land); else γ0 is the γ in a window of
  ±`SEARCH_S` around the fleet's γ (the median of the others' STATUS/event estimates carried
  to now, or the nominal γ without them) whose p_d(γ) is nearest the vehicle (the law flies
  p_d(γ): the staging offset is only where the flight began), γ̇0 the mean of the others'
  estimated γ̇ (or the desired pace), and the normal coordination tick runs from there
  (REJOINED → COORDINATING: liveliness token, flight log). One `rejoin` event says what was
  found: mode, γ chosen, distance to the path, epoch and its source.

The first life's flight log is kept as flight-<id>.before-rejoin.csv (the new one starts at
the rejoin). Functions of the agent (typed loosely: no import cycle with `agent.runtime.agent`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from agent.core.bezier import Bezier
from agent.core.coordination import Sample, estimate
from agent.core.pace import propagate
from agent.runtime import guidance
from agent.runtime.clock import MissionClock, Ticker
from agent.runtime.guidance import Guided
from agent.runtime.link import VehicleState
from agent.runtime.safety import Abort
from protocol.lifecycle import AbortKind, Event
from protocol.wire import FLAG_ARRIVED

SEARCH_S = 5.0  # γ is searched this far (mission seconds) either side of the fleet's
SEARCH_STEP_S = 0.01
LISTEN_PERIODS = 3  # status periods (+1 s) to listen before deciding nothing is under way

Outcome = tuple[Event, dict[str, Any]]


def nearest_gamma(traj: Bezier, pos_enu_m: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """The γ in [lo, hi] whose p_d(γ) is nearest `pos_enu_m`, and that distance (m)."""
    n = max(2, math.ceil((hi - lo) / SEARCH_STEP_S) + 1)
    grid = np.linspace(lo, hi, n)
    d = np.linalg.norm(traj.position(grid) - np.asarray(pos_enu_m), axis=1)
    k = int(np.argmin(d))
    fine = np.linspace(grid[max(k - 1, 0)], grid[min(k + 1, n - 1)], 41)
    d_fine = np.linalg.norm(traj.position(fine) - np.asarray(pos_enu_m), axis=1)
    j = int(np.argmin(d_fine))
    return float(fine[j]), float(d_fine[j])


def fleet_estimates(agent: Any, t_s: float) -> dict[int, tuple[float, float]]:
    """(γ̂, γ̂̇) at mission time `t_s` of every vehicle heard coordinating: from its newest
    STATUS, or its newest event if an in-neighbour's is newer, carried forward exactly."""
    params, pending = agent.coordinator.params, agent.inbox.pending
    out = {}
    for j, m in agent.start.peer_clock.items():
        s = Sample(j, 0, m.t_s, m.gamma, m.gamma_dot)
        if (p := pending.get(j)) is not None and p.t_s > s.t_s:
            s = p
        out[j] = estimate(params, s, t_s)
    return out


def max_distance_m(agent: Any) -> float:
    """Farther from its path than half the e_PF abort limit: no rejoin."""
    return agent.cfg.safety.max_e_pf_m / 2.0


async def after_health(agent: Any, st: VehicleState) -> Outcome:
    """HEALTH's ending (module docstring): IN_AIR, ON_GROUND, or Abort on the ground while
    the mission is under way."""
    agent.rejoin_found = {"mode": st.flight_mode, "armed": st.armed, "landed": st.landed}
    if st.armed and st.landed == "in_air":
        return Event.IN_AIR, {}
    others = [v for v in agent.mission.ids if v != agent.vid]
    until = agent.clock.monotonic_s() + agent.tuning.status_period_s + 0.5
    while others and not agent.start.peer_phase and agent.clock.monotonic_s() < until:
        await agent.clock.sleep(0.05)  # someone heard: whether the mission is under way
    under = agent.start.under_way()
    if under is not None:
        t_s = agent.clock.wall_s() - under[0]
        if t_s > agent.tuning.max_late_start_s:
            state = "armed" if st.armed else "disarmed"
            why = (f"vehicle {agent.vid} is on the ground ({st.landed}, {state}) and the "
                   f"mission started {t_s:.1f} s ago (epoch from {under[1]}): not taking off "
                   "again")  # fmt: skip
            agent.events.write("rejoin", refused=why, **agent.rejoin_found, t_s=t_s)
            raise Abort(AbortKind.REJOIN, why)
    return Event.ON_GROUND, {}


async def rejoin(agent: Any) -> Outcome:
    """The REJOIN activity (module docstring)."""
    clock = agent.clock
    ticker = Ticker(clock, agent.period_s, clock.monotonic_s())
    t0 = ticker.origin
    here_ned = np.array(agent.vehicle.state.pos_ned_m)
    hover = guidance.hover(here_ned)
    listen_s = LISTEN_PERIODS * agent.tuning.status_period_s + 1.0
    others = {v for v in agent.mission.ids if v != agent.vid}

    def guide(now: float, st: VehicleState, _pos_enu: np.ndarray | None) -> Guided:
        under = agent.start.under_way()
        heard = set(agent.start.peer_phase)
        waited = now - t0 >= listen_s
        if under is None or under[0] > clock.wall_s():
            if waited or (heard >= others and not agent.start.peer_clock):
                why = "no mission under way heard (no START, no vehicle coordinating)"
                agent.events.write("rejoin", decision="stage", why=why, listened_s=now - t0,
                                   **agent.rejoin_found)  # fmt: skip
                return Guided(hover, event=Event.NOT_STARTED, why={"why": why}, done=True)
            return Guided(hover)
        over = clock.wall_s() - under[0] >= agent.mission.duration_s
        if not agent.start.peer_clock and not waited and not over:
            return Guided(hover)  # nobody heard coordinating yet: wait a little for their γ
        return Guided(hover, event=Event.REJOINED, why=_take_over(agent, st, under), done=True)

    done = await agent.pilot.offboard_loop(guide, ticker)
    assert done.event is not None
    return done.event, done.why


def _take_over(agent: Any, st: VehicleState, under: tuple[float, str]) -> dict[str, Any]:
    """γ0, γ̇0, the mission clock and the neighbours' samples for the first coordinating
    tick; Abort if the mission is over or the vehicle too far from its path."""
    epoch_s, source = under
    clock, params = agent.clock, agent.coordinator.params
    t_s = clock.wall_s() - epoch_s
    t_f = params.t_f_s
    est = fleet_estimates(agent, t_s)
    arrived = [j for j, m in agent.start.peer_clock.items() if m.flags & FLAG_ARRIVED]
    found: dict[str, Any] = {**agent.rejoin_found, "t_s": round(t_s, 4), "epoch_s": epoch_s,
                             "epoch_from": source, "heard": sorted(est)}  # fmt: skip
    if t_s >= t_f or (est and len(arrived) == len(est)):
        why = f"the mission is over (t = {t_s:.2f} s, t_f = {t_f:g} s"
        why += f"; vehicles {sorted(arrived)} arrived): " if arrived else "): "
        why += "not rejoining"
        agent.events.write("rejoin", refused=why, **found)
        raise Abort(AbortKind.REJOIN, why)
    if est:
        centre = float(np.median([g for g, _ in est.values()]))
        paces = [gd for g, gd in est.values() if g < t_f] or [params.pace.rate(t_s)]
        gamma_dot = float(np.mean(paces))
    else:
        centre, _ = propagate(params.pace, params.gains.b, 0.0, params.pace.rate(0.0), 0.0, t_s)
        gamma_dot = params.pace.rate(t_s)
    assert agent.frame is not None and st.pos_ned_m is not None
    pos_enu = agent.frame.mission_pos_from_ned(np.asarray(st.pos_ned_m))
    lo, hi = max(0.0, centre - SEARCH_S), min(t_f, centre + SEARCH_S)
    gamma, distance_m = nearest_gamma(params.trajectory, pos_enu, lo, hi)
    found.update(gamma=round(gamma, 4), gamma_dot=round(gamma_dot, 4),
                 fleet_gamma=round(centre, 4), distance_m=round(distance_m, 3))  # fmt: skip
    if distance_m > (bound := max_distance_m(agent)):
        why = (f"the vehicle is {distance_m:.1f} m from its path (nearest at γ = {gamma:.2f} s), "
               f"more than {bound:g} m (half of safety.max_e_pf_m): not rejoining")  # fmt: skip
        agent.events.write("rejoin", refused=why, **found)
        raise Abort(AbortKind.REJOIN, why)
    agent.coordinator.params = dataclasses.replace(params, gamma0=gamma, gamma_dot0=gamma_dot)
    for j in agent.neighbours:  # the in-neighbours' newest STATUS seeds their estimates
        m = agent.start.peer_clock.get(j)
        held = agent.inbox.pending.get(j)
        if m is not None and (held is None or held.t_s < m.t_s):
            agent.inbox.pending[j] = Sample(j, 0, m.t_s, m.gamma, m.gamma_dot)
    agent.mission_clock = MissionClock.from_epoch(clock, epoch_s)
    agent.run_up_s = 0.0
    _keep_first_log(Path(agent.cfg.log_dir), agent.vid)
    agent.events.write("rejoin", decision="coordinate", **found)
    return {"gamma": gamma, "t_s": t_s}


def _keep_first_log(log_dir: Path, vid: int) -> None:
    from agent.flightlog import log_path

    path = log_path(log_dir, vid)
    if path.exists():
        path.replace(path.with_name(f"flight-{vid}.before-rejoin.csv"))
