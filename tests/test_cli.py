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
