"""cpf's log through the standard library's `logging`, so a user can route, filter and ship it.

Loggers, all under `cpf`: `cpf.fleet`, `cpf.router`, `cpf.mission`, `cpf.mission.status`,
`cpf.agent.<id>` (the echo of the agent's event log), `cpf.mavsdk` (MAVSDK's own log),
`cpf.zenoh` (Zenoh's log), `cpf` (protocol warnings). On the terminal each record is one human
line, `<prog>: <message>`, where prog is the logger's name with spaces for dots
(`cpf.agent.3` → `cpf agent 3: transition from=READY to=STAGING`) unless the record carries its
own `prog` (MAVSDK's and Zenoh's lines name the command they run in). DEBUG and INFO go to
stdout and WARNING and above to stderr, where cpf's lines went before it used logging.
`json_lines(path)` adds a file of one JSON object per record (wall_s, level, logger, message)
for a command that has a log directory (`cpf fleet`: DIR/logs/fleet.jsonl; the agent's JSON log
is its event log, events-<id>.jsonl, written by `agent.runtime.events`).

`setup(level)` is called by the `cpf` dispatcher with the command's `--log-level` (INFO when it
has none); the console handler is also installed on first use, so a function of cpf called from
a script or a test still shows its lines. It looks up sys.stdout/sys.stderr when it writes.
Anyone may add handlers or levels to these loggers with the usual `logging` configuration.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = "cpf"
LEVELS = ("debug", "info", "warning", "error")


class _Console(logging.StreamHandler):
    """sys.stderr (`err`) or sys.stdout, looked up at each write, so a test's capture or a
    redirected sys.stdout is honoured."""

    def __init__(self, err: bool) -> None:
        self.err = err
        super().__init__()

    @property
    def stream(self):
        return sys.stderr if self.err else sys.stdout

    @stream.setter
    def stream(self, _value) -> None:  # StreamHandler.__init__ sets it
        pass


def _below_warning(record: logging.LogRecord) -> bool:
    return record.levelno < logging.WARNING


def prog(record: logging.LogRecord) -> str:
    """The command a record speaks for: its `prog`, or its logger's name with spaces."""
    return getattr(record, "prog", None) or record.name.replace(".", " ")


class HumanFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = f"{prog(record)}: {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return json.dumps(
            {
                "wall_s": round(record.created, 4),
                "level": record.levelname,
                "logger": record.name,
                "prog": prog(record),
                "message": record.getMessage(),
            }
        )


def _root() -> logging.Logger:
    root = logging.getLogger(ROOT)
    if not any(isinstance(h, _Console) for h in root.handlers):
        out, err = _Console(err=False), _Console(err=True)
        out.addFilter(_below_warning)
        err.setLevel(logging.WARNING)
        for handler in (out, err):
            handler.setFormatter(HumanFormatter())
            root.addHandler(handler)
        if root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
    return root


def get(name: str = "") -> logging.Logger:
    """The logger `cpf.<name>` (`cpf` for ""), with the console handler installed."""
    _root()
    return logging.getLogger(f"{ROOT}.{name}" if name else ROOT)


_FOREIGN_LEVELS = {"trace": logging.DEBUG, "debug": logging.DEBUG, "info": logging.INFO,
                   "warn": logging.WARNING, "warning": logging.WARNING, "err": logging.ERROR,
                   "error": logging.ERROR}  # fmt: skip


def level_of(name: str) -> int:
    """A library's level name (Zenoh's WARN, MAVSDK's err, ...) as a `logging` level."""
    return _FOREIGN_LEVELS.get(str(name).lower(), logging.WARNING)


def setup(level: str | int = "info") -> None:
    """The console handler, and the level of every cpf logger."""
    root = _root()
    root.setLevel(level.upper() if isinstance(level, str) else level)


def add_log_level_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--log-level",
        choices=LEVELS,
        default="info",
        help="the least severe log lines shown (default info; debug adds MAVSDK's details "
        "where the command talks to an autopilot)",
    )


@contextlib.contextmanager
def json_lines(path: Path) -> Iterator[logging.Handler]:
    """Every cpf record also as a JSON line in `path` (appended) while inside."""
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(JsonFormatter())
    root = _root()
    root.addHandler(handler)
    try:
        yield handler
    finally:
        root.removeHandler(handler)
        handler.close()
