"""The agent's guidance around the core, over the arrays of a whole fleet, and its flight logs.

What `agent.runtime.guidance` does for one vehicle, here for N at once with the same formulae
in the same order: the run-up before t = 0 (`vehicle_run_up` itself builds each vehicle's
segment once), the e_PF integral correction (`pf_integral`), and after arrival the braking
(`arrival_brake` builds each segment once; `braking_tick`'s setpoint, e_PF and fading
correction are evaluated here on arrays). `write_logs` writes each vehicle's flight-<id>.csv
with `agent.flightlog.FlightLogWriter`'s columns and text (shortest repr of every value), so a
vectorised run's logs read back exactly as a per-vehicle run's.

Public API:
    FleetGuidance(missions, params, tuning, period_s): .run_up_start_enu_m, .run_up_s,
        .run_up(t_s) -> (pos, vel, acc), .tick(fleet_tick, pos, inbox, first, dt_s)
        -> ((pos, vel, acc) for the models, log row), .done(t_s) -> per fleet of the batch
    fleet_logs(mission, params, rows) -> {id: FlightLog}   (in memory, as read back)
    write_logs(out_dir, mission, params, rows),  write_flight_logs(out_dir, logs)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.core.coordination import CoordinatorParams
from agent.core.fleetcore import FleetParams, FleetTick, Received
from agent.flightlog import BASE_COLUMNS, FlightLog, log_path
from agent.runtime.agent import EXTRA_COLUMNS
from agent.runtime.config import FlightTuning
from agent.runtime.guidance import arrival_brake, vehicle_run_up
from protocol.mission import Mission

_N_BASE = len(BASE_COLUMNS)  # ..., sent, arrived are the last two
# Keepalives sent so far (cumulative, as tx_messages; not in `sent`, which marks events): the
# agent's flight log gains it when its runtime sends keepalives.
KEEPALIVE_COLUMN = "tx_keepalives"
LOG_EXTRA_COLUMNS = EXTRA_COLUMNS  # the agent's columns, tx_keepalives last


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("nd,nd->n", v, v))


def _segment(start, v0, acc, duration, tau_s):
    """maneuvers._setpoint over arrays: (pos, vel, acc, done) τ into each segment."""
    tau = np.minimum(np.maximum(tau_s, 0.0), duration)[:, None]
    vel = v0 + acc * tau
    pos = start + v0 * tau + 0.5 * acc * tau * tau
    done = tau_s >= duration
    return pos, vel, np.where(done[:, None], 0.0, acc), done


class FleetGuidance:
    def __init__(
        self,
        missions: Mission | list[Mission],
        params: FleetParams,
        tuning: FlightTuning,
        period_s: float,
    ) -> None:
        missions = [missions] if isinstance(missions, Mission) else list(missions)
        self.params, self.tuning, self.envelope = params, tuning, missions[0].envelope
        self._scalar = [CoordinatorParams.from_mission(m, i) for m in missions for i in m.ids]
        offsets = [m.vehicle(i).initial_offset_enu_m for m in missions for i in m.ids]
        bounds = np.cumsum([0] + [len(m.ids) for m in missions])
        self.runs = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        segs = []
        for p, off in zip(self._scalar, offsets, strict=True):
            staging = p.trajectory.position(0.0) + np.array(off)
            segs.append(vehicle_run_up(p, staging, tuning.run_up_accel_m_s2, period_s))
        self.run_up_s = np.array([s.duration_s for s in segs])
        self._ru = [np.array([getattr(s, f) for s in segs]) for f in
                    ("start_enu_m", "v0_enu_m_s", "acc_enu_m_s2")]  # fmt: skip
        self.run_up_start_enu_m = self._ru[0].copy()
        n = params.n
        self.correction = np.zeros((n, 3))
        self.gamma_dot = np.zeros(n)  # the agent's γ̇ before the tick (its brake's pace)
        self.braking = np.zeros(n, bool)
        self.brake_t0_s = np.zeros(n)
        self._br = [np.zeros((n, 3)) for _ in range(3)] + [np.zeros(n)]
        self.arrived_s = np.full(n, np.nan)
        self.rx = np.zeros(n)
        self.tx = np.zeros(n)
        self.keepalives = np.zeros(n)
        self.setpoints = 0
        self._chunk = np.empty((0, n, _N_BASE + len(LOG_EXTRA_COLUMNS)))
        self._used = 0

    def _row(self) -> np.ndarray:
        """The next log row of every vehicle, (N, columns), in preallocated chunks."""
        if self._used == len(self._chunk):
            self._chunk = np.empty((256,) + self._chunk.shape[1:])
            self._used = 0
        self._used += 1
        return self._chunk[self._used - 1]

    def run_up(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """run_up_tick of every vehicle at mission time `t_s` ≤ 0."""
        start, v0, acc = self._ru
        tau = np.maximum(t_s + self.run_up_s, 0.0)
        pos, vel, acc_out, _ = _segment(start, v0, acc, self.run_up_s, tau)
        return pos, vel, acc_out

    def done(self, t_s: float) -> list[bool]:
        """Per fleet of the batch: every vehicle has held `arrival_hold_s` (or its braking,
        if longer) after its arrival."""
        out = []
        for sl in self.runs:
            arrived = self.arrived_s[sl]
            if np.isnan(arrived).any():
                out.append(False)
                continue
            ends = arrived + np.maximum(self.tuning.arrival_hold_s, self._br[3][sl])
            out.append(t_s >= float(ends.max()) - 1e-9)
        return out

    def _pf_integral(self, tick: FleetTick, dt_s: float) -> None:
        tu = self.tuning
        if tu.pf_integral_per_s <= 0:
            return
        on = ~tick.arrived & (tick.e_pf_m < tu.pf_integral_band_m)
        if not on.any():
            return
        c = self.correction[on] - tu.pf_integral_per_s * dt_s * tick.e_pf_enu_m[on]
        norm = _norm(c)
        big = norm > tu.pf_integral_max_m
        c[big] = c[big] * (tu.pf_integral_max_m / norm[big])[:, None]
        self.correction[on] = c

    def tick(self, tick: FleetTick, pos: np.ndarray, inbox: Received | None, first: bool,
             dt_s: float) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray],
                                   tuple[np.ndarray, np.ndarray]]:  # fmt: skip
        """(position, velocity, acceleration setpoints), (log row, γ̂ per edge)."""
        p = self.params
        if inbox is not None:
            self.rx += np.bincount(p.recv[inbox.edge], minlength=p.n)
        self.tx += tick.fire + (1 if first else 0)
        self.keepalives += tick.keepalive
        pace_before, self.gamma_dot = self.gamma_dot, tick.gamma_dot
        self._pf_integral(tick, 0.0 if first else dt_s)
        sp_pos, sp_vel, sp_acc = tick.sp_pos_enu_m, tick.sp_vel_enu_m_s, tick.sp_acc_enu_m_s2
        e_pf, e_pf_m, corr = tick.e_pf_enu_m, tick.e_pf_m, self.correction
        for n in np.flatnonzero(tick.arrived & ~self.braking):
            seg = arrival_brake(self._scalar[n].trajectory, pace_before[n], self.envelope)
            br = self._br
            br[0][n], br[1][n], br[2][n] = seg.start_enu_m, seg.v0_enu_m_s, seg.acc_enu_m_s2
            br[3][n] = seg.duration_s
            self.braking[n], self.brake_t0_s[n], self.arrived_s[n] = True, tick.t_s, tick.t_s
        if tick.arrived.any():
            b = tick.arrived
            tau = tick.t_s - self.brake_t0_s[b]
            dur = self._br[3][b]
            br = self._br
            bpos, bvel, bacc, done = _segment(br[0][b], br[1][b], br[2][b], dur, tau)
            bvel = np.where(done[:, None], 0.0, bvel)
            sp_pos, sp_vel, sp_acc = sp_pos.copy(), sp_vel.copy(), sp_acc.copy()
            sp_pos[b], sp_vel[b], sp_acc[b] = bpos, bvel, bacc
            e_pf, e_pf_m = e_pf.copy(), e_pf_m.copy()
            e_pf[b] = pos[b] - bpos
            e_pf_m[b] = _norm(e_pf[b])
            safe = np.where(dur > 0, dur, 1.0)
            fade = np.where(dur > 0, np.maximum(0.0, 1.0 - tau / safe), 0.0)
            corr = corr.copy()
            corr[b] = corr[b] * fade[:, None]
        self.setpoints += 1
        row = self._row()
        row[:, 0] = tick.t_s
        row[:, 1] = tick.gamma
        row[:, 2] = tick.gamma_dot
        row[:, 3] = tick.gamma_ddot
        row[:, 4] = tick.gamma_dot_d
        row[:, 5] = e_pf_m
        row[:, 6:9] = pos
        row[:, 9:12] = sp_pos
        row[:, 12:15] = sp_vel
        row[:, 15:18] = sp_acc
        row[:, 18] = tick.alpha
        row[:, 19] = tick.h
        row[:, 20] = tick.self_error
        row[:, 21] = tick.fire | first
        row[:, 22] = tick.arrived
        row[:, 23] = self.rx
        row[:, 24] = 0.0  # rx_dropped
        row[:, 25] = self.tx
        row[:, 26:28] = 0.0  # late_ticks, telemetry_age_s
        row[:, 28] = self.setpoints
        row[:, 29:32] = corr
        row[:, 32:35] = pos
        row[:, _N_BASE + LOG_EXTRA_COLUMNS.index(KEEPALIVE_COLUMN)] = self.keepalives
        return (sp_pos + corr, sp_vel, sp_acc), (row, tick.gamma_hat)


def fleet_tables(mission: Mission, params: FleetParams, rows: list) -> dict:
    """{vehicle id: (columns, (K, C) values)} of every vehicle's flight log."""
    if rows:
        mats = np.stack([r[0] for r in rows])  # (K, N, columns)
        hats = np.stack([r[1] for r in rows]).reshape(len(rows), -1)  # (K, E)
    out = {}
    for n, vid in enumerate(params.ids):
        nbs = mission.in_neighbours(vid)
        cols = BASE_COLUMNS + tuple(f"gamma_hat_{j}" for j in nbs) + LOG_EXTRA_COLUMNS
        if rows:
            m = mats[:, n, :]
            edges = params.edges_of_receiver(n)
            table = np.hstack([m[:, :_N_BASE], hats[:, edges], m[:, _N_BASE:]])
        else:
            table = np.zeros((0, len(cols)))
        out[vid] = (cols, table)
    return out


def fleet_logs(mission: Mission, params: FleetParams, rows: list) -> dict[int, FlightLog]:
    """The flight logs in memory, as `read_flight_log` would read the written files."""
    return {vid: FlightLog(vid, {c: table[:, k] for k, c in enumerate(cols)})
            for vid, (cols, table) in fleet_tables(mission, params, rows).items()}  # fmt: skip


def write_flight_logs(out_dir: Path, logs: dict[int, FlightLog]) -> None:
    """flight-<id>.csv of every log, as FlightLogWriter writes them row by row."""
    for vid, log in logs.items():
        cols = tuple(log.columns)
        table = np.column_stack([log.columns[c] for c in cols]) if cols else np.zeros((0, 0))
        fmt = ",".join("%d" if c in ("sent", "arrived") else "%r" for c in cols)
        text = ",".join(cols) + "\n"
        if len(table):
            text += "\n".join(fmt % tuple(r) for r in table.tolist()) + "\n"
        log_path(out_dir, vid).write_text(text, encoding="utf-8")


def write_logs(out_dir: Path, mission: Mission, params: FleetParams, rows: list) -> None:
    """flight-<id>.csv of every vehicle, as FlightLogWriter writes them row by row."""
    write_flight_logs(out_dir, fleet_logs(mission, params, rows))
