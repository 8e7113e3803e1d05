"""`cpf router` as a real process: it says where it really listens, and refuses half a TLS
setup instead of silently running without TLS."""

from __future__ import annotations

import subprocess

import pytest
from agent_util import cpf_here, stop_process

from agent.fleet import CPF
from agent.runtime.bus import ZenohSettings, open_session


@pytest.mark.integration
def test_router_on_port_zero_prints_the_port_it_got_and_accepts_a_client_there():
    proc = subprocess.Popen(
        [*CPF, "router", "--listen", "tcp/127.0.0.1:0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("cpf router: listening on tcp/127.0.0.1:"), proc.stderr.read()
        endpoint = line.split("listening on ", 1)[1].strip()
        port = int(endpoint.rsplit(":", 1)[1])
        assert port != 0
        session = open_session(ZenohSettings(mode="client", connect=(endpoint,)))  # or raises
        session.close()
    finally:
        stop_process(proc)
    assert proc.returncode == 0


@pytest.mark.parametrize(
    ("given", "says"),
    [
        (["--tls-certificate", "c.pem"], "--tls-certificate needs --tls-root-ca"),
        (["--tls-private-key", "k.pem"], "--tls-private-key needs --tls-root-ca"),
        (["--tls-root-ca", "ca.pem", "--tls-certificate", "c.pem"], "needs --tls-private-key"),
        (["--tls-root-ca", "ca.pem", "--tls-private-key", "k.pem"], "needs --tls-certificate"),
    ],
)
def test_half_a_tls_setup_is_one_line(given, says):
    proc = cpf_here("router", "--listen", "tls/127.0.0.1:0", *given)
    assert proc.returncode == 2
    assert says in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
