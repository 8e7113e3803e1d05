"""Mutual TLS end to end on loopback: certificates from `cpf certs init`, a real `cpf router`
with mutual TLS, `cpf mission start|status` with the operator's certificate, real Zenoh
sessions holding vehicle certificates, one real `cpf agent`; refusals named on both sides."""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from agent_util import cpf_here, stop_process, wait_for

from agent.netutil import free_tcp_port, free_udp_block
from agent.runtime.bus import ZenohBus, ZenohSettings, open_session
from protocol import ConfigError, Kind, Receiver, Sender
from protocol import keys as keyexpr
from protocol.wire import mission_id_of_file, with_state

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(shutil.which("openssl") is None, reason="cpf certs needs openssl"),
]

CPF = [sys.executable, "-m", "agent.cli"]
PAIR = Path(__file__).parent / "missions" / "pair.toml"
KEY_HEX = "c3" * 32


def cpf(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*CPF, *args], capture_output=True, text=True, timeout=timeout_s)


def tls_args(d: Path, name: str) -> list[str]:
    return ["--tls-root-ca", str(d / "ca.pem"), "--tls-certificate", str(d / f"{name}.pem"),
            "--tls-private-key", str(d / f"{name}-key.pem")]  # fmt: skip


def settings(d: Path, name: str, endpoint: str) -> ZenohSettings:
    from agent.runtime.bus import TlsFiles

    tls = TlsFiles(str(d / "ca.pem"), str(d / f"{name}.pem"), str(d / f"{name}-key.pem"))
    return ZenohSettings(mode="client", connect=(endpoint,), tls=tls)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """The mission's certificates and, in another directory, those of a stranger's CA."""
    root = tmp_path_factory.mktemp("pki")
    for name, extra in (("mission", ["--vehicles", "1-3"]), ("other", ["--vehicles", "1"])):
        proc = cpf_here("certs", "init", str(root / name), *extra)
        assert proc.returncode == 0, proc.stderr
    # An operator certificate of the mission's CA that expired: `-days -1` ends it before now.
    d = root / "mission"
    run = lambda *a: subprocess.run(["openssl", *a], check=True, capture_output=True, cwd=d)  # noqa: E731
    run("req", "-new", "-key", "operator-key.pem", "-subj", "/CN=operator", "-out", "x.csr")
    (d / "x.ext").write_text("extendedKeyUsage=clientAuth\n")
    run("x509", "-req", "-in", "x.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-set_serial",
        "7", "-days", "-1", "-extfile", "x.ext", "-out", "expired.pem")  # fmt: skip
    key = root / "mission.key"
    assert cpf_here("keygen", str(key)).returncode == 0
    assert os.stat(key).st_mode & 0o777 == 0o600
    return root / "mission", root / "other", key


@dataclass(frozen=True)
class RouterLog:
    """What the shared router wrote to stderr since a test began."""

    path: Path
    start: int

    def read_text(self) -> str:
        return self.path.read_bytes()[self.start :].decode(errors="replace")


@pytest.fixture(scope="module")
def shared_router(pki, tmp_path_factory):
    """`cpf router` with mutual TLS and the pair mission's access control, one for the
    module's tests (a router started and stopped per test cost more than what most of them
    do); every session a test opens is closed before it ends."""
    ca, _, _ = pki
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    err = tmp_path_factory.mktemp("router") / "router.err"
    with err.open("w") as err_file:
        proc = subprocess.Popen(
            [*CPF, "router", "--listen", endpoint, *tls_args(ca, "router"),
             "--acl-mission", str(PAIR)],
            stdout=subprocess.PIPE, stderr=err_file, text=True,
        )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert f"listening on {endpoint}" in line, err.read_text()
        yield endpoint, err, proc
    finally:
        stop_process(proc)


@pytest.fixture
def router(shared_router):
    """The shared router's endpoint and its log from this test's start on (so a test sees
    only the refusals its own clients caused)."""
    endpoint, err, proc = shared_router
    assert proc.poll() is None, f"the shared router exited: {err.read_text()[-2000:]}"
    yield endpoint, RouterLog(err, err.stat().st_size)
    # The router writes a refusal after the fact: its lines about this test's clients land
    # here, not in the next test's window (quiet for 0.3 s, at most 3 s).
    size, quiet_since, deadline = err.stat().st_size, time.monotonic(), time.monotonic() + 3
    while time.monotonic() - quiet_since < 0.3 and time.monotonic() < deadline:
        time.sleep(0.05)
        if err.stat().st_size != size:
            size, quiet_since = err.stat().st_size, time.monotonic()


async def test_mission_start_over_mutual_tls_reaches_the_vehicles(pki, router):
    ca, _, key = pki
    endpoint, _ = router
    _, mid = mission_id_of_file(PAIR)
    got: dict[int, list] = {1: [], 2: []}
    buses = []
    try:
        for vid in (1, 2):
            bus = ZenohBus(settings(ca, f"vehicle-{vid}", endpoint))
            rx = Receiver(mid, key=bytes.fromhex(KEY_HEX))
            bus.subscribe(
                keyexpr.cmd(mid), lambda k, p, rx=rx, vid=vid: got[vid].append(rx.accept(p))
            )
            bus.declare_alive(keyexpr.alive(mid, vid))
            buses.append(bus)
        key.write_text(KEY_HEX)
        proc = await asyncio.create_subprocess_exec(
            *CPF, "mission", "start", str(PAIR), "--in-s", "5", "--connect", endpoint,
            *tls_args(ca, "operator"), "--key-file", str(key), "--repeat-s", "0.5",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        out, err = await proc.communicate()
        assert proc.returncode == 0, err.decode()
        assert "agents alive: 1, 2" in out.decode()
        for vid in (1, 2):
            await wait_for(lambda v=vid: any(m and m.kind is Kind.START for m in got[v]))
            start = next(m for m in got[vid] if m is not None)
            assert start.sender == 0 and start.t_s > time.time()
        for bus in buses:  # the links really are TLS
            assert all(link.dst.startswith("tls/") for link in bus.session.info.links())
    finally:
        for bus in buses:
            bus.close()


@pytest.mark.parametrize(
    ("who", "client_says", "router_says"),
    [
        ("none", "CertificateRequired", "peer sent no certificates"),
        ("other", "UnknownCA", "invalid peer certificate: UnknownIssuer"),
    ],
)
def test_a_client_without_the_missions_certificate_is_refused_and_both_sides_say_why(
    pki, router, who, client_says, router_says
):
    ca, other, key = pki
    endpoint, router_err = router
    creds = ["--tls-root-ca", str(ca / "ca.pem")]
    if who == "other":  # trusts the mission's CA, but holds a stranger's certificate
        creds += tls_args(other, "operator")[2:]
    proc = cpf("mission", "abort", str(PAIR), "--connect", endpoint, *creds,
               "--key-file", str(key), "--repeat-s", "0.2", "--alive-wait-s", "0.2")  # fmt: skip
    assert proc.returncode == 2
    error = proc.stderr.strip().splitlines()[-1]
    assert error.startswith("cpf mission: error: cannot open a Zenoh client session")
    assert "TLS refused" in error and client_says in error, proc.stderr
    deadline = time.monotonic() + 5
    while router_says not in router_err.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert f"cpf router: zenoh WARN zenoh_link_tls::unicast: {router_says}" in (
        router_err.read_text()
    )


def test_an_operator_in_peer_mode_is_refused_with_the_reason_too(pki, router):
    """A peer's session opens whatever happens to its links; the command still fails at once
    with the reason instead of waiting for agents it cannot reach."""
    ca, _, key = pki
    endpoint, _ = router
    proc = cpf("mission", "abort", str(PAIR), "--connect", endpoint, "--mode", "peer",
               "--tls-root-ca", str(ca / "ca.pem"), "--key-file", str(key))  # fmt: skip
    assert proc.returncode == 2
    assert "TLS refused" in proc.stderr and "CertificateRequired" in proc.stderr
    assert "seen alive" not in proc.stderr


def test_an_expired_certificate_is_refused_here_and_by_the_router(pki, router):
    ca, _, key = pki
    endpoint, router_err = router
    creds = ["--tls-root-ca", str(ca / "ca.pem"), "--tls-certificate", str(ca / "expired.pem"),
             "--tls-private-key", str(ca / "operator-key.pem")]  # fmt: skip
    proc = cpf("mission", "abort", str(PAIR), "--connect", endpoint, *creds,
               "--key-file", str(key))  # fmt: skip
    assert proc.returncode == 2
    assert "expired.pem: expired on" in proc.stderr and "make a new one" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    # A session that offers it anyway (no local check in the library): the router refuses it.
    from agent.runtime.bus import TlsFiles

    tls = TlsFiles(str(ca / "ca.pem"), str(ca / "expired.pem"), str(ca / "operator-key.pem"))
    with pytest.raises(ConfigError, match="cannot open a Zenoh client session"):
        open_session(ZenohSettings(mode="client", connect=(endpoint,), tls=tls))
    deadline = time.monotonic() + 5
    while "Expired" not in router_err.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "invalid peer certificate: Expired. (the other side's certificate has expired" in (
        router_err.read_text()
    )


def test_a_router_certificate_without_the_address_as_san_is_refused_by_name(pki, tmp_path):
    _, _, key = pki
    d = tmp_path / "pki"
    assert cpf_here("certs", "init", str(d), "--router-host", "192.0.2.7").returncode == 0
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    argv = [*CPF, "router", "--listen", endpoint, *tls_args(d, "router")]
    router = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert "listening" in router.stdout.readline()
        creds = [*tls_args(d, "operator"), "--key-file", str(key)]
        proc = cpf("mission", "abort", str(PAIR), "--connect", endpoint, *creds)
    finally:
        stop_process(router)
    assert proc.returncode == 2
    assert 'not valid for name "127.0.0.1"' in proc.stderr and "IP SAN" in proc.stderr


async def test_only_the_missions_vehicles_publish_and_each_only_as_itself(pki, router):
    ca, _, _ = pki
    endpoint, _ = router
    _, mid = mission_id_of_file(PAIR)
    heard: list[tuple[str, bytes]] = []
    names = ("operator", "vehicle-1", "vehicle-2", "vehicle-3")  # vehicle 3 is not in "pair"
    buses = {n: ZenohBus(settings(ca, n, endpoint)) for n in names}
    buses["listener"] = ZenohBus(settings(ca, "router", endpoint))  # reads only, via the router
    try:
        buses["listener"].subscribe(f"cpf/{keyexpr.mission_segment(mid)}/**",
                                    lambda k, p: heard.append((k, p)))  # fmt: skip
        attempts = [
            ("vehicle-1", keyexpr.state(mid, 1), b"own"),
            ("vehicle-1", keyexpr.state(mid, 2), b"as-2"),
            ("vehicle-2", keyexpr.status(mid, 2), b"own"),
            ("vehicle-3", keyexpr.state(mid, 3), b"stranger"),
            ("operator", keyexpr.state(mid, 1), b"operator-as-1"),
            ("operator", keyexpr.cmd(mid), b"command"),
        ]
        allowed = {(keyexpr.state(mid, 1), b"own"), (keyexpr.status(mid, 2), b"own"),
                   (keyexpr.cmd(mid), b"command")}  # fmt: skip
        for _ in range(200):
            for name, key, payload in attempts:
                buses[name].publish(key, payload)
            await asyncio.sleep(0.05)
            if allowed <= set(heard):
                break
        await asyncio.sleep(0.3)
        assert set(heard) == allowed
    finally:
        for bus in buses.values():
            bus.close()


async def test_mission_status_shows_phases_and_warns_of_a_vehicle_that_drops_out(pki, router):
    ca, _, key = pki
    endpoint, _ = router
    _, mid = mission_id_of_file(PAIR)
    from protocol.lifecycle import Phase

    buses = {v: ZenohBus(settings(ca, f"vehicle-{v}", endpoint)) for v in (1, 2)}
    senders = {v: Sender(mid, v, key=bytes.fromhex(KEY_HEX)) for v in (1, 2)}
    for v, bus in buses.items():
        bus.declare_alive(keyexpr.alive(mid, v))
    key.write_text(KEY_HEX)
    proc = await asyncio.create_subprocess_exec(
        *CPF, "mission", "status", str(PAIR), "--connect", endpoint, *tls_args(ca, "operator"),
        "--key-file", str(key), "--once", "--watch-s", "6", "--quiet-s", "1.5",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        # Vehicle 2 reports READY for 2 s once the status command says it listens (and at
        # least 8 times: a starved worker may take longer than 0.1 s a round, and a congested
        # link drops STATUS rather than queue it), then is gone: quiet for the rest of the 6 s.
        # (Waiting for its status key to have a subscriber instead was not enough on a loaded
        # machine: the router may still hold one of an earlier test's processes.)
        stdout = proc.stdout
        assert stdout is not None

        async def until_listening() -> bytes:  # its first line on stdout, before the table
            head = b""
            while b"listening for vehicles" not in head and not stdout.at_eof():
                head += await stdout.readline()
            return head

        listening = asyncio.ensure_future(until_listening())
        t0 = time.monotonic()
        listening_at = None
        ready_heard = 0
        while proc.returncode is None and time.monotonic() - t0 < 20:
            t = time.monotonic() - t0
            coordinating = with_state(0, int(Phase.COORDINATING))
            status = senders[1].encode(Kind.STATUS, t, 0.9 * t, 1.25, coordinating)
            buses[1].publish(keyexpr.status(mid, 1), status)
            if listening_at is None and listening.done():
                head = listening.result()
                assert b"cpf mission status: listening for vehicles 1, 2 for 6 s" in head, head
                listening_at = t
            if 2 in buses and (listening_at is None or t < listening_at + 2.0 or ready_heard < 8):
                buses[2].publish(keyexpr.status(mid, 2), senders[2].encode(Kind.READY, -1.0))
                ready_heard += listening_at is not None
            elif 2 in buses:
                buses.pop(2).close()  # vehicle 2's agent is gone
            await asyncio.sleep(0.1)
        listening.cancel()
        out, err = await asyncio.wait_for(proc.communicate(), 15)
    finally:
        for bus in buses.values():
            bus.close()
        if proc.returncode is None:  # a failure above: no session left on the shared router
            proc.kill()
            await proc.wait()
    table = out.decode().splitlines()
    row = {line.split()[0]: line.split() for line in table[2:]}
    assert row["1"][1] == "COORDINATING" and row["1"][-1] == "yes"
    assert row["2"][1] == "READY" and "QUIET" in table[3] and row["2"][-1] == "no"
    assert "vehicle 2 dropped out" in err.decode()
    assert "vehicle 2 quiet for" in err.decode()
    assert proc.returncode == 1  # not every vehicle was heard at the end


def test_real_agent_over_tls_is_seen_and_one_with_another_cas_certificate_fails(
    pki, router, tmp_path
):
    """The agent flies nothing here (no simulator): in CONNECT it already publishes STATUS
    and takes START over mutual TLS; with a stranger's certificate it exits at once."""
    ca, other, key = pki
    endpoint, router_err = router
    key.write_text(KEY_HEX)
    key.chmod(0o600)

    def agent_file(vid: int, d: Path) -> Path:
        path = tmp_path / f"agent-{vid}-{d.name}.toml"
        path.write_text(
            f'[agent]\nvehicle_id = {vid}\nmission = "{PAIR}"\n'
            f'mavsdk_url = "udpin://127.0.0.1:{free_udp_block(1)}"\nkey_file = "{key}"\n'
            f'log_dir = "{tmp_path / d.name}"\n\n[zenoh]\nmode = "peer"\n'
            f'connect = ["{endpoint}"]\ntls = {{ root_ca = "{ca / "ca.pem"}", '
            f'certificate = "{d / f"vehicle-{vid}.pem"}", '
            f'private_key = "{d / f"vehicle-{vid}-key.pem"}" }}\n'
        )
        return path

    rogue = subprocess.run([*CPF, "agent", "--config", str(agent_file(1, other))],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    assert rogue.returncode == 2
    assert "TLS refused" in rogue.stderr and "UnknownCA" in rogue.stderr, rogue.stderr
    from agent.runtime.events import read_events

    logged = [e["text"] for e in read_events(tmp_path / "other" / "events-1.jsonl")
              if e["event"] == "zenoh"]  # fmt: skip
    assert any("UnknownCA" in text for text in logged)  # in the agent's own log too
    _, mid = mission_id_of_file(PAIR)
    agent = subprocess.Popen([*CPF, "agent", "--config", str(agent_file(1, ca))],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        for _ in range(6):  # until the agent is up (a STATUS a second from its start)
            status = cpf("mission", "status", str(PAIR), "--connect", endpoint,
                         *tls_args(ca, "operator"), "--key-file", str(key), "--once",
                         "--watch-s", "2.5")  # fmt: skip
            rows = {line.split()[0]: line.split() for line in status.stdout.splitlines()[2:]}
            if rows["1"][1] != "-":
                break
        assert rows["1"][1] == "CONNECT", status.stdout + status.stderr

        events = tmp_path / "mission" / "events-1.jsonl"
        session = open_session(settings(ca, "vehicle-2", endpoint))  # alive: START goes out
        try:
            token = session.liveliness().declare_token(keyexpr.alive(mid, 2))  # noqa: F841
            start = cpf("mission", "start", str(PAIR), "--in-s", "5", "--connect", endpoint,
                        *tls_args(ca, "operator"), "--key-file", str(key))  # fmt: skip
        finally:
            session.close()
        assert start.returncode == 0, start.stderr
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            if any(e["event"] == "start_received" for e in read_events(events)):
                break
            time.sleep(0.1)
        assert any(e["event"] == "start_received" for e in read_events(events))
    finally:
        agent.send_signal(signal.SIGTERM)
        stop_process(agent, 20)
    assert "invalid peer certificate: UnknownIssuer" in router_err.read_text()


def _loopback_alias_free(host: str) -> bool:
    try:
        free_tcp_port(host)
        return True
    except OSError:
        return False


needs_aliases = pytest.mark.skipif(
    not _loopback_alias_free("127.0.0.12"), reason="needs 127.0.0.0/8 on lo"
)


@pytest.fixture
def start_router():
    """Start `cpf router`s with mutual TLS from a certificate directory; stopped by PID."""
    procs = []

    def start(d: Path) -> str:
        endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
        argv = [*CPF, "router", "--listen", endpoint, *tls_args(d, "router")]
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(proc)
        assert "listening" in proc.stdout.readline()
        return endpoint

    yield start
    for proc in procs:
        stop_process(proc)


def peer_certificates(d: Path, *hosts: str) -> Path:
    extra = [arg for host in hosts for arg in ("--vehicle-host", host)]
    assert cpf_here("certs", "init", str(d), "--vehicles", "1-2", *extra).returncode == 0
    return d


@needs_aliases
@pytest.mark.xdist_group("tls-peers")  # the tests on 127.0.0.11/.12, one after another
async def test_peers_link_directly_when_their_certificates_name_their_listeners(
    tmp_path, start_router
):
    """Vehicle k listens on 127.0.0.1k (as on 192.168.10.1k in the field); peers learn each
    other's listeners from the router and connect there, so a vehicle's certificate is a
    server certificate for its own address: `--vehicle-host 127.0.0.1{id}`."""
    d = peer_certificates(tmp_path / "pki", "127.0.0.1{id}")
    endpoint = start_router(d)
    buses = []
    try:
        for v in (1, 2):
            listen = f"tls/127.0.0.1{v}:{free_tcp_port(f'127.0.0.1{v}')}"
            tls = settings(d, f"vehicle-{v}", endpoint).tls
            buses.append(ZenohBus(ZenohSettings("peer", (listen,), (endpoint,), tls)))
        def direct() -> bool:
            """A peer dialled the other's listener (vehicle 1 to 127.0.0.12, or vehicle 2 to
            127.0.0.11: which side dials first depends on who hears of the other first)."""
            return any(str(x.dst).startswith(f"tls/127.0.0.1{3 - v}:")
                       for v, bus in ((1, buses[0]), (2, buses[1]))
                       for x in bus.session.info.links())  # fmt: skip

        # Peers find each other through the router and retry with back-off: on a loaded
        # machine the first direct TLS link can take longer than 10 s (seen once under -n 4).
        await wait_for(direct, 30)
    finally:
        for bus in buses:
            bus.close()


@needs_aliases
@pytest.mark.xdist_group("tls-peers")  # the tests on 127.0.0.11/.12, one after another
def test_peers_whose_certificates_lack_their_listen_address_are_refused_by_name_and_say_so(
    pki, tmp_path, start_router
):
    """Certificates for 127.0.0.1 only, agents listening on 127.0.0.11 and .12: the direct link
    is refused by name and both real agents log why (the router still relays)."""
    _, _, key = pki
    d = peer_certificates(tmp_path / "pki")
    endpoint = start_router(d)
    logs = tmp_path / "logs"
    agents = []
    try:
        for v in (1, 2):
            path = tmp_path / f"agent-{v}.toml"
            port = free_tcp_port(f"127.0.0.1{v}")
            path.write_text(
                f'[agent]\nvehicle_id = {v}\nmission = "{PAIR}"\n'
                f'mavsdk_url = "udpin://127.0.0.1:{free_udp_block(1)}"\nkey_file = "{key}"\n'
                f'log_dir = "{logs}"\n\n[zenoh]\nmode = "peer"\n'
                f'connect = ["{endpoint}"]\nlisten = ["tls/127.0.0.1{v}:{port}"]\n'
                f'tls = {{ root_ca = "{d / "ca.pem"}", certificate = "{d / f"vehicle-{v}.pem"}", '
                f'private_key = "{d / f"vehicle-{v}-key.pem"}" }}\n'
            )
            argv = [*CPF, "agent", "--config", str(path)]
            agents.append(
                subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            )
        from agent.runtime.events import read_events

        def refusals() -> list[str]:
            paths = [logs / f"events-{v}.jsonl" for v in (1, 2)]
            name = 'not valid for name "127.0.0.1'
            return [e["text"] for p in paths if p.exists() for e in read_events(p)
                    if e["event"] == "zenoh" and name in e["text"]]  # fmt: skip

        deadline = time.monotonic() + 20
        while not refusals() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert refusals() and "IP SAN" in refusals()[0]
        assert all(agent.poll() is None for agent in agents)  # not fatal: the router relays
    finally:
        for agent in agents:
            stop_process(agent, 20)


def test_a_nodes_own_certificate_is_checked_before_it_connects(pki):
    from agent.runtime.bus import TlsFiles
    from agent.runtime.tls import check_certificate

    ca, _, _ = pki
    mine = TlsFiles(str(ca / "ca.pem"), str(ca / "vehicle-1.pem"), str(ca / "vehicle-1-key.pem"))
    assert check_certificate(mine, "vehicle-1") == []
    (warning,) = check_certificate(mine, "vehicle-2")  # a copy-paste slip in an agent file
    assert "names 'vehicle-1', not 'vehicle-2'" in warning and "--acl-mission" in warning
    expired = TlsFiles(mine.root_ca, str(ca / "expired.pem"), str(ca / "operator-key.pem"))
    with pytest.raises(ConfigError, match=r"expired on .*\(this clock"):
        check_certificate(expired)


@needs_aliases
@pytest.mark.xdist_group("tls-peers")  # the tests on 127.0.0.11/.12, one after another
async def test_an_agents_own_access_control_drops_what_a_peer_may_not_publish(tmp_path):
    """Peer links bypass the router, so `cpf agent --acl` applies the same rules on the
    agent's own session: vehicle 2 linked directly to vehicle 1 gets its own state through,
    not a forged state of vehicle 1; a certificate of the CA for a vehicle outside the
    mission gets nothing through."""
    from agent.runtime.tls import with_mission_acl

    d = tmp_path / "pki"
    made = cpf_here("certs", "init", str(d), "--vehicles", "1-3",
                    "--vehicle-host", "127.0.0.1{id}")  # fmt: skip
    assert made.returncode == 0
    _, mid = mission_id_of_file(PAIR)
    listen = f"tls/127.0.0.11:{free_tcp_port('127.0.0.11')}"

    def peer(v: int, **where) -> ZenohBus:
        tls = settings(d, f"vehicle-{v}", "tls/x:1").tls
        return ZenohBus(with_mission_acl(ZenohSettings("peer", tls=tls, **where), str(PAIR)))

    one = peer(1, listen=(listen,))
    others = {v: peer(v, connect=(listen,)) for v in (2, 3)}
    heard: list[tuple[str, bytes]] = []
    one.subscribe(f"cpf/{keyexpr.mission_segment(mid)}/**", lambda k, p: heard.append((k, p)))
    try:
        attempts = [
            (2, keyexpr.state(mid, 2), b"own"),
            (2, keyexpr.state(mid, 1), b"as-1"),
            (3, keyexpr.state(mid, 3), b"stranger"),
            (3, keyexpr.cmd(mid), b"cmd"),
        ]
        for _ in range(200):
            for v, key, payload in attempts:
                others[v].publish(key, payload)
            await asyncio.sleep(0.05)
            if heard:
                break
        await asyncio.sleep(0.3)
        assert set(heard) == {(keyexpr.state(mid, 2), b"own")}
        assert any(x.dst.startswith("tls/127.0.0.11:") for x in others[3].session.info.links())
    finally:
        for bus in (*others.values(), one):
            bus.close()


def test_certs_init_takes_a_relative_dir_and_a_missions_vehicles_and_never_overwrites(
    tmp_path, monkeypatch
):
    args = ["certs", "init", "tls", "--mission", str(PAIR), "--no-operator"]
    monkeypatch.chdir(tmp_path)  # the relative dir is the working directory's (in this process)
    made = cpf_here(*args)
    assert made.returncode == 0, made.stderr
    names = sorted(p.name for p in (tmp_path / "tls").iterdir())
    nodes = ("ca", "router", "vehicle-1", "vehicle-2")
    assert names == sorted(f"{n}{end}" for n in nodes for end in (".pem", "-key.pem"))
    assert all(os.stat(tmp_path / "tls" / n).st_mode & 0o077 == 0 for n in names if "key" in n)
    again = subprocess.run([*CPF, *args], cwd=tmp_path, capture_output=True, text=True,
                           timeout=60)  # fmt: skip
    assert again.returncode == 2 and "exists; use --force" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1


class Tap:
    """A TCP relay on loopback, on its own threads, that keeps every byte it forwards: what an
    eavesdropper on the link between a client and the router would see."""

    def __init__(self, target_port: int) -> None:
        import socket
        import threading

        self.target_port = target_port
        self.seen: dict[int, bytearray] = {}  # per direction of each relayed connection
        self._lock = threading.Lock()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._sockets: list = [self._server]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        import socket
        import threading

        while True:
            try:
                down, _ = self._server.accept()
            except OSError:
                return
            up = socket.create_connection(("127.0.0.1", self.target_port))
            self._sockets += [down, up]
            for src, dst in ((down, up), (up, down)):
                threading.Thread(target=self._pipe, args=(src, dst), daemon=True).start()

    def _pipe(self, src, dst) -> None:
        try:
            while data := src.recv(65536):
                with self._lock:
                    self.seen.setdefault(id(src), bytearray()).extend(data)
                dst.sendall(data)
        except OSError:
            pass

    def captured(self) -> list[bytes]:
        """What went each way, one byte string per direction."""
        with self._lock:
            return [bytes(b) for b in self.seen.values()]

    def close(self) -> None:
        for sock in self._sockets:
            sock.close()


@pytest.mark.parametrize("scheme", ["tcp", "tls"])
async def test_an_eavesdropper_reads_a_start_over_tcp_and_nothing_over_tls(pki, scheme, tmp_path):
    ca, _, _ = pki
    port = free_tcp_port()
    argv = [*CPF, "router", "--listen", f"{scheme}/127.0.0.1:{port}"]
    argv += tls_args(ca, "router") if scheme == "tls" else []
    proc = await asyncio.create_subprocess_exec(*argv, stdout=asyncio.subprocess.PIPE)
    tap = None
    buses = []
    try:
        assert b"listening" in await asyncio.wait_for(proc.stdout.readline(), 30)
        tap = Tap(port)

        def client(name: str, p: int) -> ZenohBus:
            s = settings(ca, name, f"{scheme}/127.0.0.1:{p}")
            return ZenohBus(s if scheme == "tls" else ZenohSettings("client", connect=s.connect))

        _, mid = mission_id_of_file(PAIR)
        got: list[bytes] = []
        receiver = client("vehicle-1", port)
        buses.append(receiver)
        receiver.subscribe(keyexpr.cmd(mid), lambda k, p: got.append(p))
        operator = client("operator", tap.port)  # the operator's link passes the tap
        buses.append(operator)
        record = Sender(mid, 0, key=bytes.fromhex(KEY_HEX)).encode(Kind.START, time.time() + 5)
        for _ in range(200):
            operator.publish(keyexpr.cmd(mid), record)
            await asyncio.sleep(0.05)
            if got:
                break
        assert got and got[0] == record
        assert sum(map(len, tap.captured())) > len(record)
        in_clear = any(record in stream for stream in tap.captured())
        assert in_clear is (scheme == "tcp")  # the key signs; only TLS hides the record
    finally:
        for bus in buses:
            bus.close()
        if tap is not None:
            tap.close()
        proc.terminate()
        try:
            code = await asyncio.wait_for(proc.wait(), 30)
        except TimeoutError:
            proc.kill()
            await proc.wait()
            raise AssertionError("cpf router did not stop on SIGTERM within 30 s") from None
    assert code == 0  # stopped by the signal, cleanly
