"""The whole flight the separation check covers: run-up, coordinated flight, braking, at rest.

What `cpf check` and `cpf plan` check for separation is the fleet as the agents fly it, not
only the planned curves p_d,i on [0, t_f]:

- before the run-up (t < −T_i): hovering at the run-up start (agent.core.maneuvers.run_up,
  at the agent's run_up_accel_m_s2, default 3.0 m/s²);
- run-up (−T_i ≤ t < 0): accelerating from rest onto the staging point p_d,i(0) + offset_i,
  reached at t = 0 with the velocity ṗ_d,i(0)·γ̇_d(0);
- coordinated (0 ≤ t < arrival): every vehicle's coordination law, all N stepped at once by
  its vectorised form (agent.core.fleetcore, held to the per-vehicle `coordinator_step` the
  agent flies to 1e-12 by tests/test_fleetcore.py), over an ideal network (each vehicle's
  initial sample delivered at t = 0, each event at the next tick), the vehicle tracking its
  setpoint as PX4's position loop does with velocity feed-forward: the error to the setpoint
  decays as e^(−K·t), K = MPC_XY_P 0.95 horizontally and MPC_Z_P 1.0 vertically, so the staging
  offset converges onto p_d,i(γ_i) as it is flown, while γ_i reacts to it through ᾱ_i;
- braking (after the vehicle's arrival): the brake segment (agent.core.maneuvers.brake) from
  p_d,i(t_f) at ṗ_d,i(t_f)·γ̇_d, within the envelope's accelerations, then at rest.

    fl = flown(mission, run_up_accel_m_s2=3.0)
    fl.t_s (T,), fl.pos_enu_m (n, T, 3), fl.phase (n, T) of PHASES indices, fl.arrival_s (n,)
    c = fl.closest()                     # agent.core.planner.Closest, pair as 0-based indices
    fl.closest(t_lo_s, t_hi_s), fl.windows() -> [(name, t_lo_s, t_hi_s)] run-up / coord / brake
    fl.where(c) -> "vehicles 1 and 5 at t = 10.90 s (coordinated / coordinated), (x, y, z) m"

Units: metres, seconds of mission time (t = 0 is the coordinated start), mission ENU frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.core.fleetcore import FleetParams, Received, fleet_start, fleet_step
from agent.core.maneuvers import (
    Segment,
    brake,
    brake_setpoint,
    flying_start,
    segment_arrays,
    staging_point,
)
from agent.core.planner import Closest, closest_approach
from protocol.errors import ConfigError
from protocol.mission import Mission

PHASES = ("hover", "run-up", "coordinated", "braking", "at rest")
HOVER, RUN_UP, COORDINATED, BRAKING, AT_REST = range(5)
K_POS_XY_PER_S, K_POS_Z_PER_S = 0.95, 1.0  # PX4 MPC_XY_P, MPC_Z_P defaults

_NO_SEGMENT = Segment(0.0, np.zeros(3), np.zeros(3), np.zeros(3))  # a vehicle that never arrived


@dataclass(frozen=True)
class Flown:
    ids: tuple[int, ...]
    t_s: np.ndarray  # (T,)
    pos_enu_m: np.ndarray  # (n, T, 3)
    phase: np.ndarray  # (n, T) indices into PHASES
    arrival_s: np.ndarray  # (n,) mission time of each vehicle's arrival (nan: never)
    run_ups: tuple[Segment, ...]
    brakes: tuple[Segment, ...]

    def closest(self, t_lo_s: float = -math.inf, t_hi_s: float = math.inf) -> Closest:
        """Closest approach over the samples with t_lo_s ≤ t < t_hi_s."""
        k = (self.t_s >= t_lo_s) & (self.t_s < t_hi_s)
        if not k.any():
            return Closest(math.inf, 0.0, (0, 0))
        return closest_approach(self.pos_enu_m[:, k], self.t_s[k])

    def windows(self) -> list[tuple[str, float, float]]:
        """(name, t_lo_s, t_hi_s): before t = 0 (hover and run-up), the coordinated flight
        until the first arrival, and from the first arrival on (braking, at rest)."""
        first = float(np.nanmin(self.arrival_s)) if np.isfinite(self.arrival_s).any() else math.inf
        return [
            ("run-up (t < 0)", -math.inf, 0.0),
            ("coordinated (0 ≤ t < first arrival)", 0.0, first),
            ("braking (after the first arrival)", first, math.inf),
        ]

    def where(self, c: Closest) -> str:
        a, b = c.pair
        k = int(np.argmin(np.abs(self.t_s - c.t_s)))
        p = self.pos_enu_m[a, k]
        return (
            f"vehicles {self.ids[a]} and {self.ids[b]} at t = {c.t_s:.2f} s "
            f"({PHASES[self.phase[a, k]]} / {PHASES[self.phase[b, k]]}), "
            f"near ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m ENU"
        )


def _sampled(seg: Segment, tau_s: np.ndarray) -> np.ndarray:
    """(K, 3) positions τ into the segment (`run_up_setpoint`'s and `brake_setpoint`'s)."""
    return segment_arrays(seg.start_enu_m, seg.v0_enu_m_s, seg.acc_enu_m_s2, seg.duration_s,
                          tau_s)[0]  # fmt: skip


def flown(
    mission: Mission, run_up_accel_m_s2: float = 3.0, max_time_factor: float = 2.0
) -> Flown:
    """The fleet's flight from the earliest run-up start until every vehicle is at rest."""
    dt = 1.0 / mission.rate_hz
    env = mission.envelope
    fp = FleetParams.from_mission(mission)
    curves = fp.trajectories.trajectories
    n, edges = fp.n, fp.recv.size
    staging = [
        staging_point(c, mission.vehicle(i).initial_offset_enu_m)
        for c, i in zip(curves, fp.ids, strict=True)
    ]
    run_ups = tuple(
        flying_start(c, s, fp.gamma_dot0, run_up_accel_m_s2, dt)
        for s, c in zip(staging, curves, strict=True)
    )
    k_pre = int(round(max(ru.duration_s for ru in run_ups) / dt))
    t_pre = np.arange(-k_pre, 0) * dt  # before t = 0: hover, then run-up
    pre = [t_pre + ru.duration_s for ru in run_ups]  # τ into each run-up
    pre_pos = np.stack([_sampled(ru, np.maximum(tau, 0.0))
                        for ru, tau in zip(run_ups, pre, strict=True)])  # fmt: skip
    pre_phase = np.where(np.array(pre).reshape(n, -1) >= 0, RUN_UP, HOVER)

    # Coordinated flight: the coordination law of every vehicle (agent.core.fleetcore), an
    # ideal network (each vehicle's initial sample delivered at t = 0, each event at the next
    # tick; nothing from a vehicle once it has arrived: it brakes, no longer coordinating),
    # first-order tracking. Once all have arrived only their braking is left to sample.
    decay = np.exp(-np.array([K_POS_XY_PER_S, K_POS_XY_PER_S, K_POS_Z_PER_S]) * dt)
    state = fleet_start(fp, 0.0)
    rx: Received | None = Received(np.arange(edges), np.zeros(edges, int), np.zeros(edges),
                                   np.full(edges, fp.gamma0),
                                   np.full(edges, fp.gamma_dot0))  # fmt: skip
    pos = np.array(staging)
    arrival = np.full(n, math.nan)
    brakes: list[Segment | None] = [None] * n
    times: list[float] = []
    rows: list[np.ndarray] = []
    phases: list[list[int]] = []
    k_max = int(math.ceil(max_time_factor * mission.duration_s / dt))
    k = 0
    while k <= k_max:
        t = k * dt
        was = state.arrived
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging law: refused below
            state, tick = fleet_step(fp, state, t, pos, rx)
        if not np.isfinite(tick.gamma_dot).all():
            bad = fp.ids[int(np.flatnonzero(~np.isfinite(tick.gamma_dot))[0])]
            raise ConfigError(
                f"{mission.name}: the coordination diverges when flown (vehicle {bad}'s γ̇ "
                f"overflows at t = {t:.2f} s): its gains, pace and topology give no stable flight"
            )
        here, ph = pos.copy(), [COORDINATED] * n
        if tick.any_arrived:
            for a in np.flatnonzero(tick.arrived).tolist():
                seg = brakes[a]
                if seg is None:  # arrived now: it brakes from p_d(t_f) at the arrival velocity
                    arrival[a] = t
                    v_end = curves[a].velocity(fp.t_f_s) * fp.pace.rate(t)
                    seg = brakes[a] = brake(curves[a].position(fp.t_f_s), v_end,
                                            env.max_accel_h_m_s2, env.max_accel_v_m_s2)  # fmt: skip
                    here[a], ph[a] = seg.start_enu_m, BRAKING
                    continue
                tau = t - arrival[a]
                here[a] = brake_setpoint(seg, tau)[0]
                ph[a] = BRAKING if tau < seg.duration_s else AT_REST
        times.append(t)
        rows.append(here)
        phases.append(ph)
        if None not in brakes:  # all braking: the last has only just begun
            break
        k += 1
        fire = tick.fire & ~was if tick.fired else None  # what went out (none once arrived)
        rx = None
        if fire is not None and True in fire.tolist():
            e = np.flatnonzero(fire[fp.send])  # each edge of a sender that fired
            s = fp.send[e]
            rx = Received(e, tick.seq[s], np.full(e.size, t), tick.gamma[s], tick.gamma_dot[s])
        # to the next tick: the setpoint moves with its velocity, the error decays
        sp = tick.sp_pos_enu_m
        new = sp + tick.sp_vel_enu_m_s * dt + 0.5 * tick.sp_acc_enu_m_s2 * dt * dt \
            + (pos - sp) * decay  # fmt: skip
        pos = np.where(tick.arrived[:, None], pos, new) if tick.any_arrived else new
    segs = [b if b is not None else _NO_SEGMENT for b in brakes]
    t_end = np.arange(k + 1, k_max + 1) * dt if None not in brakes else np.zeros(0)
    tau_end = t_end[None, :] - arrival[:, None]  # (n, K) braking, then at rest: until all are
    at_rest = tau_end >= np.array([b.duration_s for b in segs])[:, None]
    last = np.flatnonzero(at_rest.all(axis=0))
    keep = slice(0, last[0] + 1 if last.size else t_end.size)
    end_pos = np.stack([_sampled(b, tau[keep]) for b, tau in zip(segs, tau_end, strict=True)])
    return Flown(
        ids=mission.ids,
        t_s=np.concatenate([t_pre, times, t_end[keep]]),
        pos_enu_m=np.concatenate([pre_pos, np.stack(rows, axis=1), end_pos], axis=1),
        phase=np.concatenate([pre_phase, np.array(phases, dtype=int).T,
                              np.where(at_rest[:, keep], AT_REST, BRAKING)], axis=1),  # fmt: skip
        arrival_s=arrival,
        run_ups=run_ups,
        brakes=tuple(segs),
    )
