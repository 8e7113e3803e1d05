"""Writing a mission back as TOML: `format_mission(mission, header)` (re-exported by
protocol.mission), so that `parse_mission(text.encode())` gives back an equal Mission.

The document is the inverse of the schema that reads it (`protocol.schema.to_doc` over the
fields of `Mission`), written by tomli_w: no TOML is formatted by hand."""

from __future__ import annotations

from typing import TYPE_CHECKING

from protocol.schema import to_doc, toml_text

if TYPE_CHECKING:
    from protocol.mission import Mission


def format_mission(mission: Mission, header: str = "") -> str:
    """TOML text of `mission`; `parse_mission(text.encode())` gives back an equal Mission.

    `header` (any number of lines) is written first as `#` comments, e.g. how it was made.
    """
    return toml_text(to_doc(mission), header)
