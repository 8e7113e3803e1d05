"""What the protocol mixins of `sim.link.Endpoint` may use of it, declared once for the type
checker: the mixins (`sim.link_streams`, `link_commands`, `link_params`, `link_mission`) each
speak one part of MAVLink and share the endpoint's vehicle, home, counters and send paths.

Only declarations: at run time `LinkHost` adds nothing to the endpoint (the methods are
defined by `Endpoint` and the mixins themselves, which come first in its MRO).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from protocol.frames import Geodetic
    from sim.link import Link
    from sim.vehicle import Vehicle


class LinkHost:
    vehicle: Vehicle
    home: Geodetic
    links: list[Link]
    counters: Counter[str]
    outage_until_s: float
    gps_noise_m: float
    _t_s: float
    _noise: tuple[float, float, float]

    if TYPE_CHECKING:
        # pymavlink is untyped: its messages and encoders are Any here.
        def _send(self, link: Link, msg: Any) -> None: ...
        def _send_all(self, msg_factory: Callable[[Any], Any]) -> None: ...
        def _for_us(self, msg: Any) -> bool: ...
        def _ack(self, link: Link, msg: Any, command: int, result: int) -> None: ...
        def _stream(self, name: str, enc: Any) -> Any: ...
        def _autopilot_version(self, enc: Any) -> Any: ...
        def _mission_command(self, link: Link, cmd: int, p: list[float], t_s: float) -> int: ...
