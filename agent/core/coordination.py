"""The event-triggered time-coordination law of one vehicle: estimators, trigger, γ dynamics.

    γ̈_i = −b(γ̇_i − γ̇_d(t)) − a Σ_{j∈N_i} (γ_i − γ̂_j) + ᾱ_i
    ᾱ_i = k_PF ṗ_d,i(γ_i)ᵀ e_PF,i / (‖ṗ_d,i(γ_i)‖ + η),   e_PF,i = p_i − p_d,i(γ_i)

Between events every receiver propagates γ̂̈_j = −b(γ̂̇_j − γ̇_d(t)) from the sample's OWN time
(transport delay compensated), in closed form (agent.core.pace.propagate). Vehicle i runs the
same estimator of itself and transmits (γ_i, γ̇_i) when |γ̂_i − γ_i| > h(t) = c1 + c2·e^(−c3 t)
("event" trigger), or on every tick ("periodic" baseline). Between events it repeats its last
event sample unchanged as a keepalive on the backing-off schedule of `agent.core.keepalive`
(`Tick.keepalive`; densely while this vehicle has recently seen one of its estimates jump by
more than a delivered event explains: it lost one), so a receiver that lost the event is
repaired. A receiver replaces the sample it holds only by one stamped later: a repeat of what
it holds is a no-op, an older sample never replaces a newer one, whatever the sequence
numbers. Between ticks the coupling term u = −a Σ(γ_i − γ̂_j) + ᾱ_i is held and (γ, γ̇) is
advanced exactly, so ticks may be irregular.
γ is clamped at t_f: on reaching it the vehicle is `arrived` for good, holds p_d(t_f) and
γ̇ = γ̈ = 0; estimates of neighbours are clamped at t_f as well. Before anything is heard from a
neighbour its estimate is the mission's initial condition (γ = 0, γ̇ = γ̇_d(0) at t = 0)
propagated. Units: γ in seconds of mission time; t_s in seconds of mission time.

Public API (pure: no clock, no I/O; the runtime and `cpf simulate` call exactly this):
    Sample(vehicle_id, seq, t_s, gamma, gamma_dot)           what goes on the wire
    CoordinatorParams.from_mission(mission, vehicle_id, keepalive=None)   (None: the mission's)
    coordinator_start(params, t_s) -> (CoordinatorState, Sample)      the initial transmission
    coordinator_step(params, state, t_s, pos_enu_m, received, lost=()) -> (CoordinatorState, Tick)
        lost: in-neighbours no longer flying the mission (dead, silent, aborted:
        `agent.runtime.liveness`): left out of the consensus term, their γ̂ reported as NaN
    VehicleCoordinator(mission, vehicle_id, keepalive=...): .start(t_s) -> Sample,
        .step(t_s, pos_enu_m, received: Iterable[Sample], lost=()) -> Tick, .state, .params
    vehicle_trajectory(mission, vehicle_id) -> Bezier
    alpha_bar(k_pf, eta, pd_dot_enu_m_s, e_pf_enu_m) -> float
    threshold(trigger, t_s) -> h(t)
    estimate(params, sample, t_s) -> (gamma_hat, gamma_dot_hat)
The class only holds a CoordinatorState and calls the functions, so both agree exactly.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from agent.core import vec3
from agent.core.bezier import Bezier
from agent.core.keepalive import DEFAULT_KEEPALIVE, KeepaliveSchedule, schedule_for
from agent.core.pace import PaceSchedule, propagate
from agent.core.records import direct_init
from protocol.mission import Gains, Mission, Trigger


class Sample(NamedTuple):
    """(γ_j, γ̇_j) of vehicle j at its mission time t_s; seq counts its transmissions from 0."""

    vehicle_id: int
    seq: int
    t_s: float
    gamma: float
    gamma_dot: float


class NeighbourEstimate(NamedTuple):
    vehicle_id: int
    gamma_hat: float
    gamma_dot_hat: float
    sample_t_s: float  # time of the sample it is propagated from
    heard: bool  # False while it is still the mission's initial condition
    lost: bool = False  # left out of the consensus (γ̂, γ̂̇ NaN): no longer flying the mission


@direct_init  # made every tick: agent.core.records
@dataclass(frozen=True)
class Setpoint:
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray


@direct_init  # made every tick: agent.core.records
@dataclass(frozen=True)
class Tick:
    t_s: float
    gamma: float
    gamma_dot: float
    gamma_ddot: float
    gamma_dot_d: float
    alpha: float
    e_pf_enu_m: np.ndarray
    e_pf_m: float
    h: float  # trigger threshold at t_s
    self_error: float  # |γ̂_i − γ_i| before the trigger check
    event: Sample | None  # to publish now, or None
    setpoint: Setpoint
    neighbours: tuple[NeighbourEstimate, ...]
    arrived: bool
    ignored_non_neighbour: int  # cumulative
    ignored_stale: int  # cumulative: older than (or same as) the sample held
    ignored_malformed: int  # cumulative: not a 5-tuple of numbers, non-finite or unbelievable
    # The last event sample to repeat now as a KEEPALIVE (its own t_s, γ, γ̇; seq counts the
    # keepalives from 0), or None; never on a tick that has an event.
    keepalive: Sample | None = None
    misses_seen: int = 0  # cumulative: new samples whose estimate jump says one was lost


@dataclass(frozen=True)
class CoordinatorParams:
    vehicle_id: int
    neighbours: tuple[int, ...]
    gains: Gains
    trigger: Trigger
    pace: PaceSchedule
    t_f_s: float
    trajectory: Bezier
    gamma0: float = 0.0
    gamma_dot0: float = 1.0
    keepalive: KeepaliveSchedule = DEFAULT_KEEPALIVE

    @classmethod
    def from_mission(
        cls, mission: Mission, vehicle_id: int, keepalive: KeepaliveSchedule | None = None
    ) -> CoordinatorParams:
        pace = PaceSchedule.from_spec(mission.pace)
        return cls(
            vehicle_id=vehicle_id,
            neighbours=mission.in_neighbours(vehicle_id),
            gains=mission.gains,
            trigger=mission.trigger,
            pace=pace,
            t_f_s=mission.duration_s,
            trajectory=vehicle_trajectory(mission, vehicle_id),
            gamma0=0.0,
            gamma_dot0=pace.rate(0.0),
            keepalive=schedule_for(mission.trigger) if keepalive is None else keepalive,
        )


@direct_init  # made every tick: agent.core.records
@dataclass(frozen=True)
class CoordinatorState:
    t_s: float
    gamma: float
    gamma_dot: float
    u: float  # coupling term held until the next tick
    arrived: bool
    seq: int  # of the last own transmission
    own: Sample  # last own transmission (the self-estimator's reset point)
    held: tuple[Sample, ...]  # latest sample per in-neighbour, same order as params.neighbours
    ignored_non_neighbour: int = 0
    ignored_stale: int = 0
    ignored_malformed: int = 0
    keepalive_t_s: float = -math.inf  # of the last keepalive sent (−inf: none yet)
    keepalive_seq: int = -1  # of the last keepalive sent
    loss_seen_t_s: float = -math.inf  # when a new sample last showed that one had been lost
    misses_seen: int = 0


def vehicle_trajectory(mission: Mission, vehicle_id: int) -> Bezier:
    """p_d,i of `vehicle_id` as a Bezier on [0, t_f], mission ENU metres."""
    return Bezier(np.array(mission.vehicle(vehicle_id).control_points_enu_m), mission.duration_s)


def alpha_bar(k_pf: float, eta: float, pd_dot_enu_m_s: vec3.Vec3, e_pf_enu_m: vec3.Vec3) -> float:
    """ᾱ = k_PF ṗ_dᵀ e_PF / (‖ṗ_d‖ + η) of two 3-vectors (floats, or (3,) arrays)."""
    return k_pf * vec3.dot(pd_dot_enu_m_s, e_pf_enu_m) / (vec3.norm(pd_dot_enu_m_s) + eta)


def threshold(trigger: Trigger, t_s: float) -> float:
    return trigger.c1 + trigger.c2 * math.exp(-trigger.c3 * t_s)


def estimate(params: CoordinatorParams, sample: Sample, t_s: float) -> tuple[float, float]:
    """γ̂, γ̂̇ at t_s propagated from `sample` (exact, clamped at t_f)."""
    g, gd = propagate(params.pace, params.gains.b, sample.gamma, sample.gamma_dot, sample.t_s, t_s)
    return (params.t_f_s, 0.0) if g >= params.t_f_s else (g, gd)  # `_clamped`, inline


def coordinator_start(params: CoordinatorParams, t_s: float) -> tuple[CoordinatorState, Sample]:
    """Initial state (γ0, γ̇0) and the initial transmission at `t_s` (normally 0)."""
    own = Sample(params.vehicle_id, 0, float(t_s), params.gamma0, params.gamma_dot0)
    prior = tuple(
        Sample(j, -1, 0.0, params.gamma0, params.gamma_dot0) for j in params.neighbours
    )
    state = CoordinatorState(
        t_s=float(t_s),
        gamma=params.gamma0,
        gamma_dot=params.gamma_dot0,
        u=0.0,
        arrived=False,
        seq=0,
        own=own,
        held=prior,
    )
    return state, own


# A received sample is believable only if it could come from a vehicle flying this mission
# with a clock synchronised to ours: not stamped further ahead than clock skew allows, γ near
# [0, t_f], |γ̇| within a few times any sane pace. Anything else is counted as malformed and
# dropped; a single absurd datagram must neither overflow the closed-form propagation nor
# (stamped in the future) make every later genuine sample of that neighbour look stale.
MAX_CLOCK_SKEW_S = 0.5
MAX_GAMMA_DOT = 10.0


def _believable(params: CoordinatorParams, s: Sample, t_now_s: float) -> bool:
    if not all(math.isfinite(x) for x in (s.t_s, s.gamma, s.gamma_dot)):
        return False
    if s.t_s > t_now_s + MAX_CLOCK_SKEW_S or s.t_s < -MAX_CLOCK_SKEW_S:
        return False
    return -params.t_f_s <= s.gamma <= 2.0 * params.t_f_s and abs(s.gamma_dot) <= MAX_GAMMA_DOT


def _receive(
    params: CoordinatorParams, state: CoordinatorState, received: Iterable[Sample], t_s: float
):
    non_nb, stale, bad = state.ignored_non_neighbour, state.ignored_stale, state.ignored_malformed
    if isinstance(received, (list, tuple)) and not received:  # most ticks: nothing new
        return state.held, non_nb, stale, bad
    held = list(state.held)
    for raw in received:
        try:
            s = Sample(int(raw[0]), int(raw[1]), float(raw[2]), float(raw[3]), float(raw[4]))
            if len(raw) != 5:
                raise ValueError
        except (TypeError, ValueError, IndexError, OverflowError):
            bad += 1
            continue
        if s.vehicle_id not in params.neighbours:
            non_nb += 1
            continue
        k = params.neighbours.index(s.vehicle_id)
        if not _believable(params, s, t_s):
            bad += 1
            continue
        # Only a sample stamped later replaces the held one (a keepalive repeating it is a
        # no-op, an older one never wins), or the first one heard at the prior's time.
        if not (s.t_s > held[k].t_s or (s.t_s == held[k].t_s and held[k].seq < 0)):
            stale += 1
            continue
        held[k] = s
    return tuple(held), non_nb, stale, bad


def coordinator_step(
    params: CoordinatorParams,
    state: CoordinatorState,
    t_s: float,
    pos_enu_m: np.ndarray,
    received: Iterable[Sample] = (),
    lost: Collection[int] = (),
) -> tuple[CoordinatorState, Tick]:
    """Advance to mission time `t_s` (≥ the previous tick) with the vehicle at `pos_enu_m`;
    the in-neighbours in `lost` are left out of the consensus term."""
    t_s = float(t_s)
    if t_s < state.t_s:
        raise ValueError(f"coordinator time went backwards: {t_s} < {state.t_s}")
    g_, b_ = params.gains, params.gains.b
    arrived = state.arrived
    if arrived:
        gamma, gamma_dot = params.t_f_s, 0.0
    else:
        gamma, gamma_dot = propagate(
            params.pace, b_, state.gamma, state.gamma_dot, state.t_s, t_s, state.u
        )
        if gamma >= params.t_f_s:
            gamma, gamma_dot, arrived = params.t_f_s, 0.0, True

    held, non_nb, stale, bad = _receive(params, state, received, t_s)
    h = threshold(params.trigger, t_s)
    ka_params = params.keepalive
    loss_seen, misses = state.loss_seen_t_s, state.misses_seen
    estimates = []
    coupling = 0.0
    for s, old in zip(held, state.held, strict=True):
        gh, gdh = estimate(params, s, t_s)
        if s.vehicle_id in lost:
            estimates.append(NeighbourEstimate(s.vehicle_id, math.nan, math.nan, s.t_s,
                                               s.seq >= 0, True))  # fmt: skip
        else:
            estimates.append(NeighbourEstimate(s.vehicle_id, gh, gdh, s.t_s, s.seq >= 0))
            coupling += gamma - gh
        if s is not old and ka_params.missed(abs(gh - estimate(params, old, t_s)[0]), h):
            loss_seen, misses = t_s, misses + 1

    pd, pd_dot, pd_ddot = params.trajectory.at(gamma)  # p_d, ṗ_d, p̈_d at γ, plain floats
    e_pf = vec3.sub(vec3.xyz(pos_enu_m), pd)
    alpha = alpha_bar(g_.k_pf, g_.eta, pd_dot, e_pf)
    gamma_dot_d = params.pace.rate(t_s)
    if arrived:
        u, gamma_ddot = 0.0, 0.0
    else:
        u = -g_.a * coupling + alpha
        gamma_ddot = -b_ * (gamma_dot - gamma_dot_d) + u

    own, seq = state.own, state.seq
    own_hat, _ = estimate(params, own, t_s)
    self_error = abs(own_hat - gamma)
    if params.trigger.kind == "periodic":
        fire = t_s > own.t_s
    else:
        fire = self_error > h
    event = keepalive = None
    ka_t_s, ka_seq = state.keepalive_t_s, state.keepalive_seq
    if fire:
        seq += 1
        event = own = Sample(params.vehicle_id, seq, t_s, gamma, gamma_dot)
    elif ka_params.due(t_s, own.t_s, ka_t_s, loss_seen):
        ka_t_s, ka_seq = t_s, ka_seq + 1
        keepalive = own._replace(seq=ka_seq)

    if arrived:
        vel = acc = (0.0, 0.0, 0.0)
    else:  # ṗ_d γ̇, and p̈_d γ̇² + ṗ_d γ̈ (`vec3.scaled`, `vec3.add`, written out)
        (dx, dy, dz), (ddx, ddy, ddz), gd, gd2 = pd_dot, pd_ddot, gamma_ddot, gamma_dot**2
        vel = (dx * gamma_dot, dy * gamma_dot, dz * gamma_dot)
        acc = (ddx * gd2 + dx * gd, ddy * gd2 + dy * gd, ddz * gd2 + dz * gd)
    new_state = CoordinatorState(
        t_s=t_s, gamma=gamma, gamma_dot=gamma_dot, u=u, arrived=arrived, seq=seq, own=own,
        held=held, ignored_non_neighbour=non_nb, ignored_stale=stale, ignored_malformed=bad,
        keepalive_t_s=ka_t_s, keepalive_seq=ka_seq, loss_seen_t_s=loss_seen, misses_seen=misses,
    )  # fmt: skip
    tick = Tick(
        t_s=t_s, gamma=gamma, gamma_dot=gamma_dot, gamma_ddot=gamma_ddot,
        gamma_dot_d=gamma_dot_d, alpha=alpha, e_pf_enu_m=np.array(e_pf), e_pf_m=vec3.norm(e_pf),
        h=h, self_error=self_error, event=event,
        setpoint=Setpoint(np.array(pd), np.array(vel), np.array(acc)),
        neighbours=tuple(estimates), arrived=arrived, ignored_non_neighbour=non_nb,
        ignored_stale=stale, ignored_malformed=bad, keepalive=keepalive, misses_seen=misses,
    )  # fmt: skip
    return new_state, tick


class VehicleCoordinator:
    """The coordination core of one vehicle: `start` once, then `step` every control tick."""

    def __init__(
        self, mission: Mission, vehicle_id: int, keepalive: KeepaliveSchedule | None = None
    ) -> None:
        self.params = CoordinatorParams.from_mission(mission, vehicle_id, keepalive)
        self.state: CoordinatorState | None = None

    @property
    def vehicle_id(self) -> int:
        return self.params.vehicle_id

    def start(self, t_s: float = 0.0) -> Sample:
        self.state, sample = coordinator_start(self.params, t_s)
        return sample

    def step(
        self, t_s: float, pos_enu_m: np.ndarray, received: Iterable[Sample] = (),
        lost: Collection[int] = (),
    ) -> Tick:  # fmt: skip
        if self.state is None:
            raise RuntimeError("VehicleCoordinator.step called before start")
        self.state, tick = coordinator_step(self.params, self.state, t_s, pos_enu_m, received,
                                            lost)  # fmt: skip
        return tick
