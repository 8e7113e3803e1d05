"""cpf's log through stdlib `logging` (`agent.logs`): what a user sees on the terminal, the JSON
lines a command with a log directory writes, and that a user's own logging configuration can
take the records."""

from __future__ import annotations

import json
import logging

from agent_util import cpf_here

from agent import logs
from agent.runtime.events import EventLog, read_events


def test_terminal_lines_keep_their_text_info_on_stdout_warnings_on_stderr(capsys):
    logs.setup("info")
    logs.get("fleet").info("report in /tmp/x")
    logs.get("agent.3").info("transition from=READY to=STAGING")
    logs.get("mavsdk").warning("mavsdk WARN: no heartbeat", extra={"prog": "cpf agent 2"})
    logs.get("fleet").debug("not shown at info")
    out, err = capsys.readouterr()
    assert out.splitlines() == [
        "cpf fleet: report in /tmp/x",
        "cpf agent 3: transition from=READY to=STAGING",
    ]
    assert err.splitlines() == ["cpf agent 2: mavsdk WARN: no heartbeat"]


def test_log_level_filters_and_a_users_handler_receives_the_records(capsys):
    seen: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record)

    keep = Keep()
    logging.getLogger("cpf").addHandler(keep)
    try:
        logs.setup("warning")
        logs.get("fleet").info("quiet now")
        logs.get("fleet").warning("interrupted; landing every vehicle")
    finally:
        logging.getLogger("cpf").removeHandler(keep)
        logs.setup("info")
    out, err = capsys.readouterr()
    assert out == "" and err == "cpf fleet: interrupted; landing every vehicle\n"
    assert [(r.name, r.levelname) for r in seen] == [("cpf.fleet", "WARNING")]


def test_json_lines_while_inside_only(tmp_path, capsys):
    path = tmp_path / "fleet.jsonl"
    logs.setup("info")
    with logs.json_lines(path):
        logs.get("fleet").info("all READY")
        logs.get("fleet").error("failed: boom")
    logs.get("fleet").info("after")
    records = [json.loads(x) for x in path.read_text().splitlines()]
    assert [(r["level"], r["logger"], r["prog"], r["message"]) for r in records] == [
        ("INFO", "cpf.fleet", "cpf fleet", "all READY"),
        ("ERROR", "cpf.fleet", "cpf fleet", "failed: boom"),
    ]
    assert all(isinstance(r["wall_s"], float) for r in records)
    capsys.readouterr()


def test_the_agents_event_log_is_its_json_log_and_echoes_through_logging(tmp_path, capsys):
    logs.setup("info")
    events = EventLog(tmp_path / "events-4.jsonl", 4)
    events.write("transition", **{"from": "READY", "to": "STAGING"})
    events.write("hold_failed", why="not acknowledged")
    events.write("mavsdk", echo=False, level="warn", text="in the file only")
    events.close()
    out, err = capsys.readouterr()
    assert out == "cpf agent 4: transition from=READY to=STAGING\n"
    assert err == "cpf agent 4: hold_failed why=not acknowledged\n"
    assert [e["event"] for e in read_events(tmp_path / "events-4.jsonl")] == [
        "transition", "hold_failed", "mavsdk",
    ]  # fmt: skip


def test_log_level_option_of_the_long_running_commands():
    for name in ("fleet", "agent", "router", "mission"):
        proc = cpf_here(name, "--help")
        assert proc.returncode == 0 and "--log-level" in proc.stdout, name
