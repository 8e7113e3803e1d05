"""`cpf simulate`'s flight logs are written column by column (`write_flight_logs`: a column
shared by several vehicles, or of few distinct values, has each string made once): the text is
the agent's row by row (the shortest repr of every float, sent and arrived as integers), for
any values, the signed zeros, NaN and infinities included."""

import math

import numpy as np

from agent.flightlog import FlightLog, read_flight_log
from agent.headless_guidance import write_flight_logs


def _row_by_row(log: FlightLog) -> str:
    cols = tuple(log.columns)
    rows = np.column_stack([log.columns[c] for c in cols]).tolist()
    fmt = ",".join("%d" if c in ("sent", "arrived") else "%r" for c in cols)
    return ",".join(cols) + "\n" + "".join(fmt % tuple(r) + "\n" for r in rows)


def test_the_text_is_the_row_by_row_text_for_any_values(tmp_path):
    rng = np.random.default_rng(7)
    k = 400
    odd = np.array([0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 5e-324, -5e-324,
                    1e16, 1e-5, 0.1, 1.0, -1.0])  # fmt: skip
    shared = {
        "t_s": np.arange(k) * 0.02,
        "gamma": rng.normal(size=k) * 10.0,
        "gamma_dot": 1.0 + 0.4 * (np.arange(k) >= k // 3),
        "e_pf_m": np.abs(rng.normal(size=k)),
        "few": rng.choice(odd, size=k),  # few distinct values: each repr made once
        "zeros": np.where(rng.random(k) < 0.5, 0.0, -0.0),  # equal, yet two strings
        "sent": (rng.random(k) < 0.1).astype(float),
        "arrived": np.repeat([0.0, 1.0], k // 2),
    }
    logs = {
        1: FlightLog(1, {**shared, "own": rng.normal(size=k)}),
        2: FlightLog(2, {**shared, "own": shared["gamma"].copy()}),  # another's column again
        3: FlightLog(3, {c: a[:0] for c, a in shared.items()}),  # no rows: the header alone
    }
    write_flight_logs(tmp_path, logs)
    for vid, log in logs.items():
        assert (tmp_path / f"flight-{vid}.csv").read_text() == _row_by_row(log), vid
    back = read_flight_log(tmp_path / "flight-1.csv")
    for c, a in logs[1].columns.items():
        b = back[c]
        num = ~np.isnan(a)  # NaN is written "nan" whatever its sign, as the agent writes it
        assert np.array_equal(np.signbit(a[num]), np.signbit(b[num])), c
        assert np.array_equal(a, b, equal_nan=True), c
