"""`cpf mission` with nobody listening: it must not claim success."""

from __future__ import annotations

import subprocess

import pytest
from agent_util import stop_process

from agent.fleet import CPF

PAIR = "tests/missions/pair.toml"


@pytest.mark.integration
@pytest.mark.parametrize("action", ["abort", "start"])
def test_command_that_reached_no_agent_fails_with_one_line(action, tmp_path):
    router = subprocess.Popen(
        [*CPF, "router", "--listen", "tcp/127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        endpoint = router.stdout.readline().split("listening on ", 1)[1].strip()
        proc = subprocess.run(
            [
                *CPF,
                "mission",
                action,
                PAIR,
                "--connect",
                endpoint,
                "--repeat-s",
                "0.2",
                "--alive-wait-s",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        stop_process(router)
    assert proc.returncode == 1
    assert "no agent of it was seen alive" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert proc.stdout == ""
