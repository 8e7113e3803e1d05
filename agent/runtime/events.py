"""The agent's JSON-lines event log: state transitions, commands, errors, one object a line.

Each line has `wall_s` (Unix seconds, from the injected clock), `t_s` (mission time, null
before START), `vehicle` and `event`, plus fields of that event. Lines are flushed as they are
written, and writes are serialised by a lock because MAVSDK and the watchdog report from their
own threads. This file is the agent's JSON log. Every line is also echoed through `logging`
(logger `cpf.agent.<id>`, `agent.logs`) as `cpf agent <id>: <event> k=v ...`, so an operator
watching a terminal sees it too: failures (`WARNING_EVENTS`, and Zenoh's or MAVSDK's
warnings) at WARNING, the rest at INFO.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from pathlib import Path
from typing import Any

from agent import logs
from agent.runtime.clock import Clock, WallClock

# Events that say something went wrong: logged at WARNING (stderr on the terminal).
WARNING_EVENTS = frozenset(
    {"fatal_error", "hold_failed", "land_failed", "land_not_awaited", "watchdog", "tls_warning"}
)


def event_level(event: str, fields: dict[str, Any]) -> int:
    """The `logging` level of an event's echo."""
    if event in WARNING_EVENTS:
        return logging.WARNING
    if event in ("zenoh", "mavsdk") and "level" in fields:
        return logs.level_of(fields["level"])
    return logging.INFO


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, float):
        return round(value, 4)
    return value


class EventLog:
    def __init__(
        self, path: str | Path, vehicle_id: int, echo: object = True, clock: Clock | None = None
    ):
        """`echo`: falsy for no echo through `logging` (the JSON file is written anyway);
        `clock` stamps `wall_s` (default the real one)."""
        self.clock = clock or WallClock()
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.vehicle_id = vehicle_id
        self._file = self.path.open("a", encoding="utf-8")
        self._echo = logs.get(f"agent.{vehicle_id}") if echo else None
        self._lock = threading.Lock()
        self.mission_t_s: float | None = None  # set by the agent once the mission clock runs

    def write(self, event: str, echo: bool = True, **fields: Any) -> None:
        """One event line; `echo=False`: in the file only (its text is logged elsewhere)."""
        record = {
            "wall_s": round(self.clock.wall_s(), 4),
            "t_s": None if self.mission_t_s is None else round(self.mission_t_s, 4),
            "vehicle": self.vehicle_id,
            "event": event,
        }
        record.update({k: _clean(v) for k, v in fields.items()})
        line = json.dumps(record)
        with self._lock:
            if self._file.closed:
                return
            self._file.write(line + "\n")
            self._file.flush()
            if self._echo is not None and echo:
                details = " ".join(
                    f"{k}={v}"
                    for k, v in record.items()
                    if k not in ("wall_s", "vehicle", "event") and v is not None
                )
                self._echo.log(event_level(event, fields), f"{event} {details}".rstrip())

    def close(self) -> None:
        with self._lock:
            self._file.close()


def read_events(path: str | Path) -> list[dict[str, Any]]:
    """The records of an event log; a truncated last line (killed writer) is skipped."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
