"""Zenoh key expressions of cpf, `/`-separated, one mission per `cpf/<mission>` subtree.

`<mission>` is the mission id as 16 hex digits (see `protocol.wire.mission_id`): it cannot
contain Zenoh's reserved characters, and two different mission files never share a subtree.

    cpf/<mission>/<vehicle>/state    event-triggered (γ, γ̇) and keepalives
    cpf/<mission>/<vehicle>/status   low-rate lifecycle state and health, READY
    cpf/<mission>/cmd                operator START / ABORT
    cpf/<mission>/<vehicle>/alive    liveliness token held while the agent runs
"""

from __future__ import annotations

ROOT = "cpf"


def mission_segment(mission_id: int) -> str:
    return f"{mission_id:016x}"


def state(mission_id: int, vehicle: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/{vehicle}/state"


def status(mission_id: int, vehicle: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/{vehicle}/status"


def cmd(mission_id: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/cmd"


def alive(mission_id: int, vehicle: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/{vehicle}/alive"


def is_command(key: str) -> bool:
    """Whether `key` is a mission's command key (`cpf/<mission>/cmd`): delivered reliably and
    never coalesced by the bus, unlike state and status."""
    parts = key.split("/")
    return len(parts) == 3 and parts[0] == ROOT and parts[2] == "cmd"


def is_status(key: str) -> bool:
    """Whether `key` is a vehicle's status key (`cpf/<mission>/<vehicle>/status`)."""
    parts = key.split("/")
    return len(parts) == 4 and parts[0] == ROOT and parts[3] == "status"


def all_states(mission_id: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/*/state"


def all_status(mission_id: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/*/status"


def all_alive(mission_id: int) -> str:
    return f"{ROOT}/{mission_segment(mission_id)}/*/alive"


def vehicle_of(key: str) -> int | None:
    """The vehicle id in a per-vehicle key (`cpf/<m>/<vehicle>/...`), None if there is none."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != ROOT:
        return None
    try:
        return int(parts[2])
    except ValueError:
        return None
