"""Flight logs: every row is on disk as soon as it is written, and read back faithfully."""

import numpy as np
import pytest
from conftest import line_mission
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.coordination import VehicleCoordinator
from agent.flightlog import BASE_COLUMNS, FlightLogWriter, read_flight_log
from protocol.errors import ConfigError


def test_rows_are_flushed_and_read_back(tmp_path):
    m = line_mission(2)
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    path = tmp_path / "flight-1.csv"
    writer = FlightLogWriter(path, c.params.neighbours, ("rx_messages",))
    ticks = []
    for k in range(5):
        pos = np.array([10.0, 0.3 * k, 10.0])
        tick = c.step(0.02 * k, pos)
        writer.write_tick(tick, pos, sent=k == 0, extra={"rx_messages": k})
        ticks.append(tick)
        # Readable while the writer is still open: nothing waits in a buffer.
        assert len(read_flight_log(path)) == k + 1
    writer.close()
    log = read_flight_log(path)
    assert log.vehicle_id == 1
    assert set(BASE_COLUMNS) <= set(log.columns)
    assert log["gamma"].tolist() == [t.gamma for t in ticks]
    assert log["sent"].tolist() == [1, 0, 0, 0, 0]
    assert log["gamma_hat_2"].tolist() == [t.neighbours[0].gamma_hat for t in ticks]
    assert log["rx_messages"].tolist() == [0, 1, 2, 3, 4]
    assert np.allclose(log.pos_enu_m()[:, 1], [0.0, 0.3, 0.6, 0.9, 1.2])


def test_each_estimate_goes_to_its_own_column_in_any_order_and_an_absent_one_is_nan(tmp_path):
    """The writer's neighbour columns in another order than the tick's estimates, and one
    neighbour the tick has no estimate of: each gamma_hat_j is j's, the absent one NaN."""
    m = line_mission(3, edges=((1, 2), (1, 3)))
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    tick = c.step(0.02, np.array([10.0, 0.0, 10.0]))
    assert [n.vehicle_id for n in tick.neighbours] == [2, 3]
    path = tmp_path / "flight-1.csv"
    with FlightLogWriter(path, (3, 4, 2)) as writer:
        writer.write_tick(tick, np.array([10.0, 0.0, 10.0]), sent=False)
    log = read_flight_log(path)
    hat = {n.vehicle_id: n.gamma_hat for n in tick.neighbours}
    assert log["gamma_hat_3"].tolist() == [hat[3]] and log["gamma_hat_2"].tolist() == [hat[2]]
    assert np.isnan(log["gamma_hat_4"][0])


def test_a_truncated_last_row_is_dropped(tmp_path):
    path = tmp_path / "flight-3.csv"
    m = line_mission(3)
    c = VehicleCoordinator(m, 3)
    c.start(0.0)
    with FlightLogWriter(path) as w:
        for k in range(3):
            w.write_tick(c.step(0.02 * k, np.zeros(3)), np.zeros(3), sent=False)
    text = path.read_text()
    path.write_text(text[: len(text) - 25])  # a process killed mid-row
    assert len(read_flight_log(path)) == 2


def test_a_file_that_is_not_a_flight_log_is_refused(tmp_path):
    path = tmp_path / "flight-1.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(ConfigError, match="missing columns"):
        read_flight_log(path)
    with pytest.raises(ConfigError, match="flight-<id>.csv"):
        read_flight_log(tmp_path / "log.csv")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3))
def test_every_float_reads_back_exactly(tmp_path_factory, values):
    path = tmp_path_factory.mktemp("log") / "flight-1.csv"
    c = VehicleCoordinator(line_mission(2), 1)
    c.start(0.0)
    tick = c.step(0.0, np.zeros(3))
    with FlightLogWriter(path, extra_columns=("a", "b", "c")) as w:
        w.write_tick(tick, np.array([5e-324, -0.0, 1.7976931348623157e308]), sent=True,
                     extra=dict(zip("abc", values, strict=True)))
    log = read_flight_log(path)
    got = [float(log[k][0]) for k in "abc"]
    assert [repr(x) for x in got] == [repr(float(x)) for x in values]
    assert [repr(float(log[k][0])) for k in ("pos_e_m", "pos_n_m", "pos_u_m")] == [
        "5e-324", "-0.0", "1.7976931348623157e+308"]
    assert log["gamma"][0] == tick.gamma and log["sent"][0] == 1
