"""The `cpf` dispatcher: what a user sees before any sub-command runs."""

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

import pytest
from agent_util import cpf_here

from agent.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert f"  {name}" in out


def test_unknown_command_is_one_line_and_exit_2():
    proc = subprocess.run(
        [sys.executable, "-m", "agent.cli", "fly-to-the-moon"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0
    assert "unknown command" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_no_command_is_a_usage_error_on_stderr():
    # main() in this process (the unknown command above goes through a real interpreter)
    proc = cpf_here()
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "usage: cpf COMMAND" in proc.stderr and "give a command" in proc.stderr


def test_help_goes_to_stdout_with_exit_0():
    for argv in (["--help"], ["-h"], ["check", "--help"]):
        proc = cpf_here(*argv)
        assert proc.returncode == 0, argv
        assert "usage: cpf" in proc.stdout and proc.stderr == "", argv


def test_a_bad_option_is_argparse_usage_on_stderr_with_exit_2():
    proc = cpf_here("check", "mission.toml", "--no-such-option")
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "usage: cpf check" in proc.stderr
    assert "unrecognized arguments: --no-such-option" in proc.stderr


def _parser(name: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"cpf {name}")
    importlib.import_module(COMMANDS[name].module).configure(parser)
    return parser


RENAMED = [  # command, new option, old option, the positional arguments it needs
    ("fleet", "--start-in-s", "--start-in", ["m.toml"]),
    ("fleet", "--ready-timeout-s", "--ready-timeout", ["m.toml"]),
    ("mission", "--in-s", "--in", ["start", "m.toml"]),
    ("simulate", "--threshold-s", "--h", ["m.toml", "--out", "d"]),
]


@pytest.mark.parametrize("name,new,old,positional", RENAMED)
def test_old_option_spellings_still_work_with_a_warning(capsys, name, new, old, positional):
    parser = _parser(name)
    dest = new.lstrip("-").replace("-", "_")
    assert getattr(parser.parse_args([*positional, new, "7"]), dest) == 7.0
    assert capsys.readouterr().err == ""
    assert getattr(parser.parse_args([*positional, old, "7"]), dest) == 7.0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"cpf {name}: warning: {old} is deprecated; use {new}"]
    default = parser.parse_args(positional)
    new_action = next(a for a in parser._actions if new in a.option_strings)
    assert getattr(default, dest) == new_action.default
    usage = parser.format_help()
    assert new in usage and f"{old} " not in usage and f"{old}\n" not in usage


def _options(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _options(sub)
        elif action.option_strings:
            yield action


@pytest.mark.parametrize("name", [n for n in COMMANDS if n != "sim"])
def test_every_option_has_a_help_text(name):
    missing = [a.option_strings[0] for a in _options(_parser(name)) if a.help is None]
    assert missing == []


def test_a_closed_standard_output_ends_the_command_without_a_traceback(tmp_path):
    """`cpf simulate ... | head -0`: the reader is gone before the command's last lines; the
    flight's files are written all the same, and the command stops with SIGPIPE's code."""
    out = tmp_path / "run"
    paper = str(Path(__file__).parents[1] / "configs" / "missions" / "paper.toml")
    proc = subprocess.Popen([sys.executable, "-m", "agent.cli", "simulate", paper, "--out",
                             str(out), "--no-figures"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)  # fmt: skip
    proc.stdout.close()  # before it prints anything
    with proc.stderr:
        err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141, err
    assert "Traceback" not in err and err == ""
    assert (out / "summary.json").exists()
