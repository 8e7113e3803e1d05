"""The `cpf` dispatcher: what a user sees before any sub-command runs."""

import subprocess
import sys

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


def _cpf(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "agent.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_no_command_is_a_usage_error_on_stderr():
    proc = _cpf()
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "usage: cpf COMMAND" in proc.stderr and "give a command" in proc.stderr


def test_help_goes_to_stdout_with_exit_0():
    for argv in (["--help"], ["-h"], ["check", "--help"]):
        proc = _cpf(*argv)
        assert proc.returncode == 0, argv
        assert "usage: cpf" in proc.stdout and proc.stderr == "", argv


def test_a_bad_option_is_argparse_usage_on_stderr_with_exit_2():
    proc = _cpf("check", "mission.toml", "--no-such-option")
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "usage: cpf check" in proc.stderr
    assert "unrecognized arguments: --no-such-option" in proc.stderr
