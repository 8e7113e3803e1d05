"""TLS for every cpf command that opens a Zenoh session, in one place.

`cpf mission`, `cpf router` and `cpf agent` take the same three PEM files (`add_tls_options`):
the mission's root CA, this node's certificate and its private key; the agent file's
`[zenoh] tls = { root_ca, certificate, private_key }` says the same. `zenoh_config` in
`agent.runtime.bus` turns them into Zenoh's `transport/link/tls` settings (mutual TLS when a
certificate is given), so no command builds its own. `cpf certs init` makes the files.

`check_tls` refuses the combinations that cannot work before any socket is opened: a `tls/`
endpoint without a root CA (Zenoh would check the other side against the public WebPKI roots and
refuse it), TLS files without any `tls/` endpoint (they would silently do nothing), a listener
without a certificate. `refused_at_start` makes a peer whose certificates are wrong fail at
start-up with the reason, instead of opening a session that keeps retrying in the background and
hovering in READY for ever. `tls/` endpoints must use the host name or address the other side's
certificate names (an IP SAN when reached by address).
"""

from __future__ import annotations

import argparse
import asyncio
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from agent.runtime import zenoh_log
from agent.runtime.bus import TlsFiles, ZenohSettings
from protocol.errors import ConfigError


def add_tls_options(parser: argparse.ArgumentParser) -> None:
    """`--tls-root-ca`, `--tls-certificate`, `--tls-private-key`, the same for every command."""
    group = parser.add_argument_group("TLS (for tls/ endpoints; files from `cpf certs init`)")
    group.add_argument(
        "--tls-root-ca",
        metavar="PEM",
        help="the mission's CA certificate: the other side must hold a certificate it signed",
    )
    group.add_argument(
        "--tls-certificate",
        metavar="PEM",
        help="this node's certificate, signed by that CA (with --tls-private-key: mutual TLS)",
    )
    group.add_argument(
        "--tls-private-key", metavar="PEM", help="the private key of --tls-certificate (chmod 600)"
    )


def tls_from_args(args: argparse.Namespace) -> TlsFiles | None:
    """The TLS files given on the command line, None if none; half a setup is refused."""
    root = getattr(args, "tls_root_ca", None)
    cert = getattr(args, "tls_certificate", None)
    key = getattr(args, "tls_private_key", None)
    if (cert or key) and not root:
        given = "--tls-certificate" if cert else "--tls-private-key"
        raise ConfigError(f"{given} needs --tls-root-ca PEM too (TLS is off without)")
    if bool(cert) != bool(key):
        missing = "--tls-private-key" if cert else "--tls-certificate"
        raise ConfigError(f"mutual TLS needs {missing} PEM as well")
    if not root:
        return None
    for option, path in (("--tls-root-ca", root), ("--tls-certificate", cert),
                         ("--tls-private-key", key)):  # fmt: skip
        if path is not None and not Path(path).is_file():
            raise ConfigError(f"{option}: no such file {path!r}")
    def resolve(path: str | None) -> str | None:
        return None if path is None else str(Path(path).resolve())

    return TlsFiles(str(Path(root).resolve()), resolve(cert), resolve(key))


def with_tls(settings: ZenohSettings, args: argparse.Namespace) -> ZenohSettings:
    """`settings` with the command line's TLS files, if any were given."""
    tls = tls_from_args(args)
    return settings if tls is None else replace(settings, tls=tls)


def with_mission_acl(settings: ZenohSettings, *mission_files: str) -> ZenohSettings:
    """`settings` enforcing the missions' access control (`agent.runtime.acl`); needs mutual
    TLS, since the rules name certificates."""
    import json

    from agent.runtime.acl import mission_acl

    if settings.tls is None or not settings.tls.certificate:
        raise ConfigError("access control needs mutual TLS (a root CA, a certificate and a key)")
    acl = json.dumps(mission_acl(list(mission_files)))
    return replace(settings, extra=(*settings.extra, ("access_control", acl)))


def check_tls(settings: ZenohSettings, where: str = "") -> None:
    """Refuse TLS settings that cannot work (module docstring), in one line."""
    at = f"{where}: " if where else ""
    tls_endpoints = [e for e in settings.listen + settings.connect if e.startswith("tls/")]
    if tls_endpoints and settings.tls is None:
        raise ConfigError(
            f"{at}{tls_endpoints[0]} needs the mission's CA: give --tls-root-ca PEM (and, for "
            "mutual TLS, --tls-certificate and --tls-private-key), or [zenoh] tls in the "
            "agent file"
        )
    if settings.tls is not None and not tls_endpoints:
        raise ConfigError(f"{at}TLS files given but no tls/ endpoint (use tls/HOST:PORT, not tcp/)")
    listening = [e for e in settings.listen if e.startswith("tls/")]
    if listening and settings.tls is not None and not settings.tls.certificate:
        raise ConfigError(
            f"{at}listening on {listening[0]} needs this node's certificate and key "
            "(--tls-certificate, --tls-private-key)"
        )


@dataclass(frozen=True)
class CertificateFacts:
    common_name: str | None
    not_before_s: float  # Unix seconds
    not_after_s: float


def certificate_facts(path: str) -> CertificateFacts | None:
    """Subject name and validity of a PEM certificate, read with the openssl command; None if
    openssl is missing or cannot read it (then Zenoh will say so)."""
    import calendar
    import re
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        return None
    try:
        out = subprocess.run(
            ["openssl", "x509", "-in", path, "-noout", "-subject", "-startdate", "-enddate",
             "-nameopt", "multiline"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout  # fmt: skip
        when = {k: v for k, _, v in (line.partition("=") for line in out.splitlines())}
        stamp = lambda text: calendar.timegm(time.strptime(text, "%b %d %H:%M:%S %Y %Z"))  # noqa: E731
        cn = re.search(r"commonName\s*=\s*(.+)", out)
        return CertificateFacts(
            cn.group(1).strip() if cn else None, stamp(when["notBefore"]), stamp(when["notAfter"])
        )
    except (OSError, subprocess.SubprocessError, KeyError, ValueError):
        return None


def check_certificate(tls: TlsFiles | None, expected_name: str | None = None) -> list[str]:
    """Refuse (ConfigError) this node's own certificate if it is expired or not yet valid by
    this computer's clock (a companion computer without GNSS time may boot in 1970); return
    warnings, e.g. a common name other than `expected_name` (`--acl-mission` would drop it)."""
    if tls is None or not tls.certificate:
        return []
    facts = certificate_facts(tls.certificate)
    if facts is None:
        return []
    now = time.time()
    stamp = lambda t: time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t))  # noqa: E731
    if now > facts.not_after_s:
        raise ConfigError(
            f"{tls.certificate}: expired on {stamp(facts.not_after_s)} (this clock: "
            f"{stamp(now)}); make a new one with cpf certs init, or fix the clock"
        )
    if now < facts.not_before_s:
        raise ConfigError(
            f"{tls.certificate}: not valid before {stamp(facts.not_before_s)} but this clock "
            f"says {stamp(now)}: set the clock (GNSS/NTP) before starting"
        )
    if expected_name and facts.common_name != expected_name:
        return [
            f"{tls.certificate} names {facts.common_name!r}, not {expected_name!r}: a router "
            "with --acl-mission will drop what this node publishes"
        ]
    return []


def route_log(prefix: str) -> zenoh_log.ZenohLog | None:
    """Zenoh's log on stderr as `<prefix>: zenoh WARN ...` (TLS refusals with their reason)."""
    return zenoh_log.install(zenoh_log.stderr_sink(prefix))


def _outgoing_refusals(log: zenoh_log.ZenohLog) -> list[str]:
    """TLS refusals of links this process opened (not of clients refused by its listener)."""
    prefixes = ("Unable to connect to tls/", "Unable to connect to configured peer tls/")
    return [r for r in log.tls_refusals() if r.startswith(prefixes)]


async def refused_at_start(session: Any, settings: ZenohSettings, wait_s: float = 3.0) -> None:
    """For a peer (its session opens whatever happens to its links): wait until one link is
    up or `wait_s` passed; a TLS refusal of one of our links meanwhile raises ConfigError
    with its reason. Without Zenoh's log (not installed) or a tls/ endpoint: returns."""
    log = zenoh_log.installed()
    if log is None or not any(e.startswith("tls/") for e in settings.connect):
        return
    if settings.mode == "client":
        return  # a client's session does not open at all when its link is refused
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        refusals = _outgoing_refusals(log)
        if refusals:
            raise ConfigError(f"TLS refused: {refusals[-1]}")
        info = session.info
        if list(info.routers_zid()) or list(info.peers_zid()):
            await asyncio.sleep(0.2)  # a refusal of a second endpoint is logged right after
            refusals = _outgoing_refusals(log)
            if refusals:
                raise ConfigError(f"TLS refused: {refusals[-1]}")
            return
        await asyncio.sleep(0.05)


def failure_reason() -> str:
    """The latest TLS refusal Zenoh logged, with what it means, or ''."""
    log = zenoh_log.installed()
    if log is None:
        return ""
    refusals = _outgoing_refusals(log) or log.tls_refusals()
    return f"TLS refused: {refusals[-1]}" if refusals else ""


async def open_agent_bus(settings: ZenohSettings, events: Any, vehicle_id: int = 0) -> Any:
    """The agent's Zenoh bus, with Zenoh's log in its event log (`zenoh` events) and a peer
    whose TLS links are refused failing now, with the reason, instead of hovering in READY.
    Its own certificate is checked first (`check_certificate`; warnings are `tls_warning`)."""
    from agent.runtime.acl import vehicle_name
    from agent.runtime.bus import open_bus

    for warning in check_certificate(settings.tls, vehicle_name(vehicle_id)):
        events.write("tls_warning", why=warning)

    loop = asyncio.get_running_loop()

    def sink(line: zenoh_log.LogLine) -> None:  # the log reader's thread
        text = zenoh_log.tls_reason(line.text) or line.text
        try:
            loop.call_soon_threadsafe(
                lambda: events.write("zenoh", level=line.level, target=line.target, text=text)
            )
        except RuntimeError:  # the loop is closed: the agent is exiting
            pass

    zenoh_log.install(sink)
    bus = await open_bus(settings, loop)
    try:
        await refused_at_start(bus.session, settings)
    except ConfigError:
        await bus.aclose()
        raise
    return bus
