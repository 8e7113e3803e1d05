"""The agent's pre-flight against the autopilot's own velocity limits (MPC_*), pure."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from agent.core.coordination import CoordinatorParams
from agent.core.envelope import plan_peaks
from agent.runtime.preflight import autopilot_check, autopilot_refusal, read_autopilot_limits
from agent.runtime.vehicle import VehicleRefused
from protocol.mission import load_mission

PAIR = Path(__file__).parent / "missions" / "pair.toml"
PX4 = {"MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5}


def _peaks(vid: int = 1):
    params = CoordinatorParams.from_mission(load_mission(PAIR), vid)
    return plan_peaks(params.trajectory, params.pace)


def test_pair_fits_px4_defaults():
    assert autopilot_refusal(1, _peaks(), PX4) is None


def test_horizontal_limit_below_the_plan_at_its_highest_pace():
    # pair.toml: 30 m in 10 s (3 m/s), pace up to 1.2 → 3.6 m/s.
    line = autopilot_refusal(2, _peaks(2), PX4 | {"MPC_XY_VEL_MAX": 3.0})
    assert line == (
        "vehicle 2: refusing to arm: the plan needs 3.6 m/s horizontally at pace 1.2, "
        "above the autopilot's MPC_XY_VEL_MAX = 3 m/s"
    )


def test_vertical_limits_name_their_parameter():
    peaks = _peaks()._replace(speed_up_m_s=3.4, speed_down_m_s=2.4)
    assert "3.4 m/s climbing" in autopilot_refusal(1, peaks, PX4)
    line = autopilot_refusal(1, peaks, PX4 | {"MPC_Z_VEL_MAX_UP": 4.0})
    assert line.endswith("needs 2.4 m/s descending at pace 1.2, above the autopilot's "
                         "MPC_Z_VEL_MAX_DN = 1.5 m/s")  # fmt: skip


class _Vehicle:
    def __init__(self, values: dict[str, float], fail: str = "") -> None:
        self.values, self.fail = values, fail

    async def get_param_float(self, name: str) -> float:
        if name == self.fail:
            raise VehicleRefused(f"{name}: Param error: timeout")
        return self.values[name]


def test_reads_the_three_limits():
    limits, why = asyncio.run(read_autopilot_limits(_Vehicle(PX4), 1))
    assert why is None and limits == PX4


@pytest.mark.parametrize("missing", ["MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_DN"])
def test_an_unreadable_limit_refuses_in_one_line(missing):
    _, why = asyncio.run(read_autopilot_limits(_Vehicle(PX4, fail=missing), 4))
    assert why.startswith(f"vehicle 4: refusing to arm: cannot read the autopilot's {missing} (")
    assert "\n" not in why


def test_autopilot_check_logs_limits_and_peaks_and_refuses():
    params = CoordinatorParams.from_mission(load_mission(PAIR), 1)
    slow = _Vehicle(PX4 | {"MPC_XY_VEL_MAX": 3.0})
    fields, why = asyncio.run(autopilot_check(slow, 1, params.trajectory, params.pace))
    assert fields["MPC_XY_VEL_MAX"] == 3.0 and abs(fields["plan_speed_h_m_s"] - 3.6) < 1e-9
    assert fields["pace"] == 1.2 and "MPC_XY_VEL_MAX = 3 m/s" in why
    _, why = asyncio.run(autopilot_check(_Vehicle(PX4), 1, params.trajectory, params.pace))
    assert why is None
