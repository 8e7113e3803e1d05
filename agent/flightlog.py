"""Per-vehicle flight log: one CSV row per control tick, each row one unbuffered write.

A killed process loses at most the row being written. The file is `flight-<id>.csv`; the
first row of a flight carries the initial transmission (`sent` = 1 at the start time), so
"events" are the sent rows after the first. Columns (units in the names):

    t_s, gamma, gamma_dot, gamma_ddot, gamma_dot_d, e_pf_m, pos_e_m, pos_n_m, pos_u_m,
    sp_pos_e_m, sp_pos_n_m, sp_pos_u_m, sp_vel_e_m_s, sp_vel_n_m_s, sp_vel_u_m_s,
    sp_acc_e_m_s2, sp_acc_n_m_s2, sp_acc_u_m_s2, alpha, h, self_error, sent, arrived,
    then `gamma_hat_<j>` for each in-neighbour j, then any extra columns the caller names
    (e.g. rx_messages, late_ticks).

Public API:
    FlightLogWriter(path, neighbours=(), extra_columns=()) — context manager;
        .write_tick(tick, pos_enu_m, sent: bool, extra: dict | sequence | None = None), .close()
    read_flight_log(path) -> FlightLog (column name → float numpy array, .vehicle_id)
    log_path(out_dir, vehicle_id) -> Path
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path

import numpy as np

from agent.core.coordination import Tick
from protocol.errors import ConfigError
from protocol.frames import xyz

BASE_COLUMNS = (
    "t_s",
    "gamma",
    "gamma_dot",
    "gamma_ddot",
    "gamma_dot_d",
    "e_pf_m",
    "pos_e_m",
    "pos_n_m",
    "pos_u_m",
    "sp_pos_e_m",
    "sp_pos_n_m",
    "sp_pos_u_m",
    "sp_vel_e_m_s",
    "sp_vel_n_m_s",
    "sp_vel_u_m_s",
    "sp_acc_e_m_s2",
    "sp_acc_n_m_s2",
    "sp_acc_u_m_s2",
    "alpha",
    "h",
    "self_error",
    "sent",
    "arrived",
)


FLAGS = ("sent", "arrived")  # written as integers, the rest as floats
_VEHICLE_ID, _GAMMA_HAT = attrgetter("vehicle_id"), attrgetter("gamma_hat")  # of an estimate


def log_path(out_dir: str | Path, vehicle_id: int) -> Path:
    return Path(out_dir) / f"flight-{vehicle_id}.csv"


class FlightLogWriter:
    def __init__(
        self,
        path: str | Path,
        neighbours: Iterable[int] = (),
        extra_columns: Iterable[str] = (),
    ) -> None:
        self.path = Path(path)
        self.neighbours = tuple(neighbours)
        self.extra_columns = tuple(extra_columns)
        self.columns = (
            BASE_COLUMNS + tuple(f"gamma_hat_{j}" for j in self.neighbours) + self.extra_columns
        )
        # One row is one `%` format of the row's values (shortest round-trip repr of each float,
        # the two flags as integers) and one unbuffered write: nothing waits in a buffer of
        # this process, so a killed process loses at most the row being written.
        self._row = ",".join("%d" if c in FLAGS else "%r" for c in self.columns) + "\n"
        self._neighbour_list = list(self.neighbours)
        self._file = self.path.open("wb", buffering=0)
        self._write((",".join(self.columns) + "\n").encode("utf-8"))

    def _write(self, data: bytes) -> None:
        """All of `data` in one write (a regular file takes it whole), more if it does not."""
        written = self._file.write(data)
        while written < len(data):
            data = data[written:]
            written = self._file.write(data)

    def write_tick(
        self,
        tick: Tick,
        pos_enu_m: np.ndarray,
        sent: bool,
        extra: Mapping[str, float] | Sequence[float] | None = None,
    ) -> None:
        """One row; `extra` by column name, or as values in `extra_columns`' order (the
        agent's per-tick path: no dictionary to build); a missing one is NaN."""
        sp = tick.setpoint
        row = [tick.t_s, tick.gamma, tick.gamma_dot, tick.gamma_ddot, tick.gamma_dot_d,
               tick.e_pf_m, *xyz(pos_enu_m), *xyz(sp.pos_enu_m),
               *xyz(sp.vel_enu_m_s), *xyz(sp.acc_enu_m_s2), tick.alpha, tick.h,
               tick.self_error, 1 if sent else 0, 1 if tick.arrived else 0]  # fmt: skip
        estimates = tick.neighbours
        if list(map(_VEHICLE_ID, estimates)) == self._neighbour_list:  # the core's order
            row += map(_GAMMA_HAT, estimates)
        else:
            est = {n.vehicle_id: n.gamma_hat for n in estimates}
            row += [est.get(j, math.nan) for j in self.neighbours]
        # (a tuple is no Mapping: the agent's per-tick path skips the ABC's instance check)
        if extra is None or (type(extra) is not tuple and isinstance(extra, Mapping)):
            extra = extra or {}
            row += [extra.get(c, math.nan) for c in self.extra_columns]
        elif len(extra) == len(self.extra_columns):
            row += extra
        else:
            raise ValueError(f"{len(extra)} extra values for columns {self.extra_columns}")
        self._write((self._row % tuple(map(float, row))).encode("ascii"))

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class FlightLog:
    vehicle_id: int
    columns: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.columns["t_s"])

    def pos_enu_m(self) -> np.ndarray:
        return np.column_stack([self["pos_e_m"], self["pos_n_m"], self["pos_u_m"]])


def read_flight_log(path: str | Path) -> FlightLog:
    """Read a flight log; a truncated last row (killed writer) is dropped."""
    path = Path(path)
    m = re.fullmatch(r"flight-(\d+)\.csv", path.name)
    if not m:
        raise ConfigError(f"{path}: flight logs are named flight-<id>.csv")
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ConfigError(f"{path}: empty flight log (no header)")
    header = rows[0]
    missing = [c for c in ("t_s", "gamma", "gamma_dot", "e_pf_m", "sent") if c not in header]
    if missing:
        raise ConfigError(f"{path}: not a cpf flight log, missing columns {missing}")
    data = []
    for r in rows[1:]:
        if len(r) != len(header):
            break
        try:
            data.append([float(c) for c in r])
        except ValueError:
            break
    arr = np.array(data, dtype=float).reshape(-1, len(header))
    return FlightLog(int(m.group(1)), {c: arr[:, k] for k, c in enumerate(header)})
