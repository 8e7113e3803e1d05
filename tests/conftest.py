"""Shared helpers: small missions built in code, and the bundled test mission."""

from pathlib import Path

import pytest

from protocol.frames import Geodetic
from protocol.mission import Gains, Mission, PaceSpec, PaceStep, Trigger, VehicleSpec

MISSIONS = Path(__file__).parent / "missions"


def line_mission(
    n: int = 3,
    *,
    edges=None,
    offsets=None,
    gains=(3.75, 4.82, 1.5, 12.0),
    trigger=("event", 0.03, 0.0, 0.0),
    steps=((6.0, 1.4),),
    ramp=None,
    t_f: float = 12.0,
) -> Mission:
    """n vehicles flying parallel straight lines north, 10 m apart, 60 m in t_f seconds."""
    offsets = offsets or {}
    vehicles = tuple(
        VehicleSpec(
            i,
            ((10.0 * i, 0.0, 10.0), (10.0 * i, 30.0, 10.0), (10.0 * i, 60.0, 10.0)),
            tuple(float(c) for c in offsets.get(i, (0.0, 0.0, 0.0))),
        )
        for i in range(1, n + 1)
    )
    if edges is None:
        edges = tuple((i % n + 1, i) for i in range(1, n + 1)) if n > 1 else ()
    return Mission(
        name="line",
        duration_s=t_f,
        rate_hz=50.0,
        origin=Geodetic(47.0, 8.0, 400.0),
        gains=Gains(*gains),
        trigger=Trigger(*trigger),
        pace=PaceSpec(1.0, tuple(PaceStep(t, r) for t, r in steps), ramp),
        edges=tuple(edges),
        vehicles=vehicles,
    )


@pytest.fixture
def five_mission_path() -> Path:
    return MISSIONS / "five.toml"
