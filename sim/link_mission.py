"""PX4's mission protocol for one simulated vehicle (MavlinkMissionManager). Mixed into
`sim.link.Endpoint`."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sim.link import Link


class Mission:
    def _on_mission_request_list(self, link: Link, msg, t_s: float) -> None:
        """No missions here: answer "0 items" so ground stations finish their handshake."""
        if self._for_us(msg):
            self._send(
                link,
                link.encoder.mission_count_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                ),
            )


HANDLERS = {
    "MISSION_REQUEST_LIST": Mission._on_mission_request_list,
}
