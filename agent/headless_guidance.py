"""The agent's guidance around the core, over the arrays of a whole fleet, and its flight logs.

What `agent.runtime.guidance` does for one vehicle, here for N at once with the same formulae
in the same order: the run-up before t = 0 (`vehicle_run_up` itself builds each vehicle's
segment once), the e_PF integral correction (`pf_integral`), and after arrival the braking
(`arrival_brake` builds each segment once; `braking_tick`'s setpoint, e_PF and fading
correction are evaluated here on arrays). `write_logs` writes each vehicle's flight-<id>.csv
with `agent.flightlog.FlightLogWriter`'s columns and text (shortest repr of every value), so a
vectorised run's logs read back exactly as a per-vehicle run's. Each tick keeps references to
its arrays (never changed in place); `table` assembles the rows of all ticks at once.

Public API:
    FleetGuidance(missions, params, tuning, period_s): .run_up_start_enu_m, .run_up_s,
        .run_ups(K times) -> (pos, vel, acc) of the run-up, (K, N, 3) each,
        .tick(fleet_tick, pos, inbox, first, dt_s)
        -> (pos, vel, acc) for the models, .done(t_s) -> per fleet of the batch, .any_done(t_s),
        .table() -> ((K, N, columns) log values, (K, E) γ̂ per edge) of the ticks so far
    fleet_logs(mission, params, mats, hats) -> {id: FlightLog}   (one fleet's part of `table`;
        in memory, as read back)
    write_logs(out_dir, mission, params, mats, hats),  write_flight_logs(out_dir, logs)
"""

from __future__ import annotations

import operator
from collections import Counter
from pathlib import Path

import numpy as np

from agent.core.coordination import CoordinatorParams
from agent.core.fleetcore import FleetParams, FleetTick, Received
from agent.core.fleetlanes import ahead_times
from agent.core.maneuvers import segment_arrays, staging_point
from agent.core.npcalls import count_nonzero as _count
from agent.core.npcalls import einsum
from agent.flightlog import BASE_COLUMNS, FLAGS, FlightLog, log_path
from agent.runtime.config import FlightTuning
from agent.runtime.coordinate import EXTRA_COLUMNS
from agent.runtime.guidance import arrival_brake, vehicle_run_up
from protocol.mission import Mission

_N_BASE = len(BASE_COLUMNS)  # ..., sent, arrived are the last two
# Keepalives sent so far (cumulative, as tx_messages; not in `sent`, which marks events): the
# agent's flight log gains it when its runtime sends keepalives.
KEEPALIVE_COLUMN = "tx_keepalives"
LOG_EXTRA_COLUMNS = EXTRA_COLUMNS  # the agent's columns, tx_keepalives last


_max = np.maximum.reduce  # ndarray.max without its Python wrapper
_dtype_of = operator.attrgetter("dtype")
# Braking setpoints computed at once, vehicle-ticks (16 ticks of 5 vehicles, 4 of 50: a large
# fleet's braking set changes at most ticks while its vehicles arrive).
_BRAKE_TICKS = 240


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(einsum("nd,nd->n", v, v))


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
            segs.append(vehicle_run_up(p, staging_point(p.trajectory, off),
                                       tuning.run_up_accel_m_s2, period_s))  # fmt: skip
        self.run_up_s = np.array([s.duration_s for s in segs])
        self._ru = [np.array([getattr(s, f) for s in segs]) for f in
                    ("start_enu_m", "v0_enu_m_s", "acc_enu_m_s2")]  # fmt: skip
        self.run_up_start_enu_m = self._ru[0].copy()
        n = params.n
        self.correction = np.zeros((n, 3))  # replaced, never changed in place: rows keep it
        self.gamma_dot = np.zeros(n)  # the agent's γ̇ before the tick (its brake's pace)
        self.braking = np.zeros(n, bool)
        self._all_braking = False
        self.brake_t0_s = np.zeros(n)
        self._br = [np.zeros((n, 3)) for _ in range(3)] + [np.zeros(n)]
        self.arrived_s = np.full(n, np.nan)
        self._ends: list[float | None] = [None] * len(self.runs)  # per fleet, once all arrived
        self._first_end: float | None = None
        self.rx = np.zeros(n)  # counters, replaced when they change (rows keep them)
        self.tx = np.zeros(n)
        self.keepalives = np.zeros(n)
        self.setpoints = 0
        self._pf_steps: dict[float, np.ndarray] = {}  # the integral's gain·dt per dt
        self._corr_bound = 0.0  # ≥ every vehicle's ‖correction‖
        self._pf_band_m = np.array(tuning.pf_integral_band_m)  # 0-d: faster than a float
        self._rows: list[tuple] = []  # per tick, the arrays of its log rows (`table`)
        self.period_s = period_s
        self._brakes: dict = {}  # {t_s: (rows, j)} of `_braking`, while the braking set holds

    def run_ups(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """run_up_tick of every vehicle at K mission times ≤ 0 at once, (K, N, 3) each:
        segment_arrays of the K·N (segment, τ) pairs."""
        k, n = len(t_s), self.params.n
        tau = np.maximum(np.asarray(t_s)[:, None] + self.run_up_s, 0.0).ravel()
        start, v0, acc = (np.tile(a, (k, 1)) for a in self._ru)
        pos, vel, acc_out, _ = segment_arrays(start, v0, acc, np.tile(self.run_up_s, k), tau)
        return pos.reshape(k, n, 3), vel.reshape(k, n, 3), acc_out.reshape(k, n, 3)

    def any_done(self, t_s: float) -> bool:
        """Whether `done` says True for any fleet of the batch."""
        return self._first_end is not None and t_s >= self._first_end - 1e-9

    def done(self, t_s: float) -> list[bool]:
        """Per fleet of the batch: every vehicle has held `arrival_hold_s` (or its braking,
        if longer) after its arrival."""
        return [end is not None and t_s >= end - 1e-9 for end in self._ends]

    def _arrive(self, tick: FleetTick, pace_before: np.ndarray) -> None:
        """The braking segments of the vehicles that arrived at this tick, and the end of
        each fleet whose vehicles have all arrived."""
        if self._all_braking:  # arrival is for good: nobody new
            return
        new = np.flatnonzero(tick.arrived & ~self.braking)
        if not new.size:
            return
        for n in new:
            seg = arrival_brake(self._scalar[n].trajectory, pace_before[n], self.envelope)
            br = self._br
            br[0][n], br[1][n], br[2][n] = seg.start_enu_m, seg.v0_enu_m_s, seg.acc_enu_m_s2
            br[3][n] = seg.duration_s
            self.braking[n], self.brake_t0_s[n], self.arrived_s[n] = True, tick.t_s, tick.t_s
        self._brakes.clear()
        for r, sl in enumerate(self.runs):
            if self._ends[r] is None and not np.isnan(self.arrived_s[sl]).any():
                ends = self.arrived_s[sl] + np.maximum(self.tuning.arrival_hold_s, self._br[3][sl])
                self._ends[r] = float(ends.max())
        self._all_braking = False not in self.braking.tolist()
        known = [e for e in self._ends if e is not None]
        self._first_end = min(known) if known else None

    def _braking(self, t_s: float, b) -> tuple:
        """(position, velocity, acceleration setpoints, (·, 1) correction fade) of the braking
        vehicles `b` at t_s, and at the next ticks too when t_s is one (k·period_s, as the
        loop computes t): `segment_arrays` of every (segment, τ) pair at once, element by
        element what each tick would compute; remembered until the braking set changes."""
        got = self._brakes.get(t_s)
        if got is not None:
            return got
        times = ahead_times(t_s, self.period_s, _BRAKE_TICKS, len(self.brake_t0_s[b]))
        tau = np.array(times)[:, None] - self.brake_t0_s[b]  # (K, B)
        dur, br, m = self._br[3][b], self._br, len(times)
        start, v0, a0 = (np.tile(br[i][b], (m, 1)) for i in range(3))
        pos, vel, acc, done = segment_arrays(start, v0, a0, np.tile(dur, m), tau.ravel())
        shape = tau.shape + (3,)
        vel = np.where(done[:, None], 0.0, vel)
        safe = np.where(dur > 0, dur, 1.0)
        fade = np.where(dur > 0, np.maximum(0.0, 1.0 - tau / safe), 0.0)[..., None]
        rows = (pos.reshape(shape), vel.reshape(shape), acc.reshape(shape), fade)
        self._brakes = {t: (rows, j) for j, t in enumerate(times)}
        return rows, 0

    def _pf_integral(self, tick: FleetTick, dt_s: float) -> None:
        tu = self.tuning
        if tu.pf_integral_per_s <= 0:
            return
        on = tick.e_pf_m < self._pf_band_m
        if tick.any_arrived:
            on &= ~tick.arrived
        count = _count(on)  # (not `on.tolist()` searched: a search compares each flag)
        if not count:
            return
        every = count == on.size
        step = self._pf_steps.get(dt_s)
        if step is None:  # 0-d: numpy's fast scalar
            step = self._pf_steps[dt_s] = np.array(tu.pf_integral_per_s * dt_s)
        c = self.correction - step * tick.e_pf_enu_m if every \
            else self.correction[on] - step * tick.e_pf_enu_m[on]  # fmt: skip
        # ‖c‖ <= ‖correction‖ + gain·dt·‖e_PF‖ < bound + gain·dt·band: the norms are needed
        # only when that may reach the clamp (rounding well inside the 0.1 % margin).
        top_m = tu.pf_integral_max_m
        bound = self._corr_bound + float(step) * tu.pf_integral_band_m * (1.0 + 1e-9)
        if bound < 0.999 * top_m:
            self._corr_bound = bound
        else:
            norm = _norm(c)
            big = norm > top_m
            if True in big.tolist():
                c[big] = c[big] * (top_m / norm[big])[:, None]
                norm = np.minimum(norm, top_m)  # the clamped ones' norm, to rounding
            most = float(_max(norm, None)) * (1.0 + 1e-9)
            self._corr_bound = most if every else max(most, self._corr_bound)
        if not every:
            c, part = self.correction.copy(), c
            c[on] = part
        self.correction = c

    def tick(self, tick: FleetTick, pos: np.ndarray, inbox: Received | None, first: bool,
             dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """(position, velocity, acceleration setpoints); the log rows are kept (`table`)."""
        p = self.params
        if inbox is not None:
            self.rx = self.rx + np.bincount(p.recv[inbox.edge], minlength=p.n)
        fired = first or tick.fired
        if fired:
            self.tx = self.tx + tick.fire + (1 if first else 0)
        if tick.sent_keepalive:
            self.keepalives = self.keepalives + tick.keepalive
        pace_before, self.gamma_dot = self.gamma_dot, tick.gamma_dot
        self._pf_integral(tick, 0.0 if first else dt_s)
        sp_pos, sp_vel, sp_acc = tick.sp_pos_enu_m, tick.sp_vel_enu_m_s, tick.sp_acc_enu_m_s2
        e_pf_m, corr = tick.e_pf_m, self.correction
        if tick.any_arrived:
            self._arrive(tick, pace_before)
            # The braking vehicles (arrival is for good: the arrived ones); all of them: views,
            # not gathers.
            b: np.ndarray | slice = slice(None) if self._all_braking else tick.arrived
            rows, j = self._braking(tick.t_s, b)
            bpos, bvel, bacc, fade = (a[j] for a in rows)
            if self._all_braking:  # every row replaced: the braking arrays themselves
                sp_pos, sp_vel, sp_acc = bpos, bvel, bacc
                e_pf_m, corr = _norm(pos - bpos), corr * fade
            else:
                sp_pos, sp_vel, sp_acc = sp_pos.copy(), sp_vel.copy(), sp_acc.copy()
                sp_pos[b], sp_vel[b], sp_acc[b] = bpos, bvel, bacc
                e_pf_m = e_pf_m.copy()
                e_pf_m[b] = _norm(pos[b] - bpos)
                corr = corr.copy()
                corr[b] = corr[b] * fade
        self.setpoints += 1
        self._rows.append((tick, e_pf_m, pos, sp_pos, sp_vel, sp_acc, corr, self.rx, self.tx,
                           self.keepalives))  # fmt: skip
        return sp_pos + corr, sp_vel, sp_acc

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """The log rows of every tick so far: (K, N, columns) and γ̂ per edge (K, E)."""
        rows, n = self._rows, self.params.n
        k = len(rows)
        out = np.zeros((k, n, _N_BASE + len(LOG_EXTRA_COLUMNS)))
        if not rows:
            return out, np.zeros((0, self.params.recv.size))
        per_row = list(zip(*rows, strict=True))  # each element of the rows over the ticks
        per_tick = dict(zip(FleetTick._fields, zip(*per_row[0], strict=True), strict=True))

        def ticks(arrays, shape=()):  # (K, N, *shape) from K arrays of (N, *shape)
            return _joined(arrays).reshape(k, n, *shape)

        def held(arrays):  # ticks() of arrays that ticks share while their values hold
            return _held(arrays).reshape(k, n)

        for col, name in ((0, "t_s"), (4, "gamma_dot_d"), (19, "h")):
            v = np.array(per_tick[name], dtype=float)
            out[:, :, col] = v[:, None] if v.ndim == 1 else v
        for col, name in ((1, "gamma"), (2, "gamma_dot"), (3, "gamma_ddot"), (18, "alpha"),
                          (20, "self_error")):  # fmt: skip
            out[:, :, col] = ticks(per_tick[name])
        for col, name in ((21, "fire"), (22, "arrived")):  # shared by the ticks they hold for
            out[:, :, col] = held(per_tick[name])
        out[0, :, 21] = 1.0  # the first tick sends every vehicle's initial sample
        out[:, :, 5] = ticks(per_row[1])
        for col, r in ((23, 7), (25, 8), (_N_BASE + LOG_EXTRA_COLUMNS.index(KEEPALIVE_COLUMN), 9)):
            out[:, :, col] = held(per_row[r])  # the counters, replaced when they change
        # The (N, 3) ones (and the position again at 32) a component at a time: numpy copies
        # into the table's strided (K, N, 3) slots three values a loop, into (K, N) ones N.
        for at, r in ((6, 2), (9, 3), (12, 4), (15, 5), (29, 6)):
            vec = ticks(per_row[r], (3,))
            for j in range(3):
                out[:, :, at + j] = vec[:, :, j]
        for j in range(3):
            out[:, :, 32 + j] = out[:, :, 6 + j]
        out[:, :, 28] = np.arange(1, k + 1)[:, None]  # setpoints (rx_dropped, late_ticks,
        # telemetry_age_s stay 0)
        return out, _joined(per_tick["gamma_hat"]).reshape(k, -1)


def _held(arrays) -> np.ndarray:
    """`_joined` of arrays that the ticks share while their values hold (a counter replaced
    when it changes, a flag array kept while nobody's flag changes): each array joined once
    and repeated over its ticks, if that is fewer than half of them."""
    changed = np.flatnonzero(list(map(operator.is_not, arrays[1:], arrays[:-1]))) + 1
    if 2 * changed.size >= len(arrays):
        return _joined(arrays)
    starts = [0, *changed.tolist()]
    firsts = _joined([arrays[s] for s in starts]).reshape(len(starts), -1)
    return np.repeat(firsts, np.diff([*starts, len(arrays)]), axis=0).ravel()


def _joined(arrays) -> np.ndarray:
    """np.concatenate of the ticks' arrays (each of one dtype by construction: float, or bool
    for the flags) at half its cost: their bytes joined, read back (read-only). The join takes
    each contiguous array's buffer as it is (a strided one: its bytes copied first)."""
    first = arrays[0]
    try:
        data = b"".join(arrays)
    except TypeError:  # a strided array has no simple buffer
        data = b"".join(map(np.ndarray.tobytes, arrays))
    dtype = first.dtype
    # Every one of that dtype (list.count tries `is` first: the ticks' arrays share it).
    if len(data) != first.nbytes * len(arrays) \
            or list(map(_dtype_of, arrays)).count(dtype) != len(arrays):  # fmt: skip
        return np.concatenate(arrays)  # not all alike after all: concatenate promotes
    return np.frombuffer(data, first.dtype)


def fleet_tables(mission: Mission, params: FleetParams, mats: np.ndarray,
                 hats: np.ndarray) -> dict:  # fmt: skip
    """{vehicle id: (columns, (K, C) values)} of every vehicle's flight log, from
    `FleetGuidance.table`'s (K, N, columns) and (K, E) of this fleet."""
    out = {}
    for n, vid in enumerate(params.ids):
        nbs = mission.in_neighbours(vid)
        cols = BASE_COLUMNS + tuple(f"gamma_hat_{j}" for j in nbs) + LOG_EXTRA_COLUMNS
        m = mats[:, n, :]
        table = np.hstack([m[:, :_N_BASE], hats[:, params.edges_of_receiver(n)], m[:, _N_BASE:]])
        out[vid] = (cols, table)
    return out


def fleet_logs(mission: Mission, params: FleetParams, mats: np.ndarray,
               hats: np.ndarray) -> dict[int, FlightLog]:  # fmt: skip
    """The flight logs in memory, as `read_flight_log` would read the written files."""
    tables = fleet_tables(mission, params, mats, hats)
    return {vid: FlightLog(vid, {c: table[:, k] for k, c in enumerate(cols)})
            for vid, (cols, table) in tables.items()}  # fmt: skip


def write_flight_logs(out_dir: Path, logs: dict[int, FlightLog]) -> None:
    """flight-<id>.csv of every log, as FlightLogWriter writes them row by row (each float's
    shortest repr, FLAGS as integers). Built column by column: a column that comes
    again (the time, the pace and every counter column several vehicles share) is written
    again from its strings, kept only until its last use (a fleet's text is never all held at
    once), and one of few distinct values (bit for bit) reprs each once."""
    uses: Counter = Counter()  # how often each column's (kind, hash of its bytes) comes
    for log in logs.values():
        for c, a in log.columns.items():
            uses[_column_key(a, c in FLAGS)[0]] += 1
    memo: dict = {}
    for vid, log in logs.items():
        cols = tuple(log.columns)
        arrays = [np.asarray(log.columns[c]) for c in cols]
        text = ",".join(cols) + "\n"
        if cols and arrays[0].size:
            if np.result_type(*arrays) != np.float64:  # not the logs' floats: row by row
                table = np.column_stack(arrays).tolist()
                fmt = ",".join("%d" if c in FLAGS else "%r" for c in cols)
                text += "\n".join(fmt % tuple(r) for r in table) + "\n"
            else:
                strs = [_column_text(a, c in FLAGS, uses, memo)
                        for c, a in zip(cols, arrays, strict=True)]  # fmt: skip
                text += "\n".join(map(",".join, zip(*strs, strict=True))) + "\n"
        log_path(out_dir, vid).write_text(text, encoding="utf-8")


def _column_key(a: np.ndarray, as_int: bool) -> tuple[tuple[bool, int], bytes]:
    data = np.ascontiguousarray(a, dtype=np.float64).tobytes()
    return (as_int, hash(data)), data


def _column_text(a: np.ndarray, as_int: bool, uses: Counter, memo: dict) -> list[str]:
    """The strings of a float64 column ("%d" or repr of each value): those of an equal column
    (the same bytes) made before, if it is remembered; remembered while it is to come again."""
    key, data = _column_key(a, as_int)
    held = memo.get(key)
    if held is not None and held[0] == data:
        got = held[1]
    else:
        a = np.frombuffer(data, dtype=np.float64)
        write = "%d".__mod__ if as_int else repr
        values, at = np.unique(a.view(np.int64), return_inverse=True)  # bit patterns: ±0.0
        if 2 * values.size <= a.size:
            words = list(map(write, values.view(np.float64).tolist()))
            got = list(map(words.__getitem__, at.tolist()))
        else:
            got = list(map(write, a.tolist()))
    uses[key] -= 1
    if uses[key] > 0:
        memo[key] = (data, got)
    else:
        memo.pop(key, None)
    return got


def write_logs(out_dir: Path, mission: Mission, params: FleetParams, mats: np.ndarray,
               hats: np.ndarray) -> None:  # fmt: skip
    """flight-<id>.csv of every vehicle, as FlightLogWriter writes them row by row."""
    write_flight_logs(out_dir, fleet_logs(mission, params, mats, hats))
