"""The fleet's fault policy (`protocol.mission.Faults`) as pure decisions.

`on_vehicle_lost(faults, ids, edges, lost)` says what every agent does once the vehicles in
`lost` no longer fly the mission: "continue" (coordinate with the rest), "land_all" or
"abort_all" (hold and land; abort_all also sends ABORT on the command key), with the reason.
"continue" holds only while the remaining digraph has a directed spanning tree, decided by
the graph code `cpf check` uses (`agent.core.graph.remaining_has_spanning_tree`); else the
policy's `fallback`. Every agent runs it on the same facts (each watches every vehicle's
token and STATUS), so the fleet decides alike without a vote. `describe(faults)` is the
policy in words, for `cpf check` and the agent's `fleet_policy` event. No clock, no I/O.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

from agent.core.graph import remaining_has_spanning_tree
from protocol.mission import Faults

CONTINUE = "continue"


class Decision(NamedTuple):
    action: str  # "continue", "land_all" or "abort_all"
    why: str


def on_vehicle_lost(
    faults: Faults, ids: Iterable[int], edges: Iterable[tuple[int, int]], lost: Iterable[int]
) -> Decision:
    """What to do with the vehicles in `lost` gone (module docstring)."""
    gone = sorted(set(lost))
    ids, edges = tuple(ids), tuple(edges)
    rest = [i for i in ids if i not in gone]
    if faults.on_vehicle_lost != CONTINUE:
        return Decision(faults.on_vehicle_lost, f"faults.on_vehicle_lost = "
                        f"{faults.on_vehicle_lost!r}: vehicles {gone} lost")  # fmt: skip
    if remaining_has_spanning_tree(ids, edges, gone):
        return Decision(CONTINUE, f"vehicles {rest} still have a directed spanning tree without "
                        f"{gone}: coordinating with them")  # fmt: skip
    why = (f"without vehicles {gone} the remaining digraph of {rest} has no directed spanning "
           f"tree: faults.fallback = {faults.fallback!r}")  # fmt: skip
    return Decision(faults.fallback, why)


def describe(faults: Faults) -> str:
    """The policy in one line of words."""
    if faults.on_vehicle_lost == CONTINUE:
        lost = (f"continue with the rest while the remaining digraph has a directed spanning "
                f"tree, else {faults.fallback}")  # fmt: skip
    else:
        lost = faults.on_vehicle_lost
    return (f"a vehicle lost (token gone, aborted, or silent {faults.silent_after_s:g} s): {lost};"
            f" the bus lost (nothing from anyone for {faults.silent_after_s:g} s): continue on "
            f"estimates for {faults.bus_lost_s:g} s, then hold and land")  # fmt: skip
