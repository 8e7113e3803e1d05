"""`cpf router`: a Zenoh router in this process, so a field deployment needs no `zenohd`.

Agents in client mode (or peers that cannot reach each other directly) connect to it. Listen
endpoints come from `--listen` or from a Zenoh JSON5 file (`--config`, e.g.
`configs/zenoh/router.json5`); the command-line endpoints win. It prints the locators it
actually listens on (`tcp/127.0.0.1:0` becomes the port the system gave), read from the
router's own admin space, which is enabled read-only as `zenohd` does. TLS: `--tls-root-ca`
alone, or with both `--tls-certificate` and `--tls-private-key` (mutual TLS); any other
combination is refused. Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

from agent.runtime.bus import TlsFiles, ZenohSettings, endpoints, zenoh_config
from protocol.errors import ConfigError


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="where to accept sessions, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    parser.add_argument("--config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    parser.add_argument("--tls-root-ca", metavar="PEM")
    parser.add_argument("--tls-certificate", metavar="PEM")
    parser.add_argument("--tls-private-key", metavar="PEM")


def _tls(args: argparse.Namespace) -> TlsFiles | None:
    cert, key = args.tls_certificate, args.tls_private_key
    if (cert or key) and not args.tls_root_ca:
        given = "--tls-certificate" if cert else "--tls-private-key"
        raise ConfigError(f"{given} needs --tls-root-ca PEM too (TLS is off without)")
    if bool(cert) != bool(key):
        missing = "--tls-private-key" if cert else "--tls-certificate"
        raise ConfigError(f"mutual TLS needs {missing} PEM as well")
    return TlsFiles(args.tls_root_ca, cert, key) if args.tls_root_ca else None


def _settings(args: argparse.Namespace) -> ZenohSettings:
    tls = _tls(args)
    return ZenohSettings(
        mode="router",
        listen=endpoints(args.listen or []),
        connect=endpoints(args.connect),
        tls=tls,
    )


_ADMIN_READ_ONLY = json.dumps({"enabled": True, "permissions": {"read": True, "write": False}})


def listening_locators(session, fallback: tuple[str, ...]) -> tuple[str, ...]:
    """The locators the router really listens on, from its admin space (`@/<zid>/router`);
    `fallback` (what it was asked for) if the admin space does not answer."""
    zid = session.info.zid()
    try:
        for reply in session.get(f"@/{zid}/router", timeout=2.0):
            if reply.ok is not None:
                found = json.loads(reply.ok.payload.to_string()).get("locators") or []
                if found:
                    return tuple(str(x) for x in found)
    except Exception:  # noqa: BLE001 - the printout must not stop a running router
        pass
    return fallback


def open_router(args: argparse.Namespace):
    """The router session and the locators it listens on."""
    import zenoh

    settings = _settings(args)
    if not args.config:
        if not settings.listen:
            raise ConfigError("cpf router needs --listen ENDPOINT or --config FILE")
        config = zenoh_config(settings)
        config.insert_json5("adminspace", _ADMIN_READ_ONLY)
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise ConfigError(
                f"cannot open a Zenoh router on {', '.join(settings.listen)}: {exc}"
            ) from None
        return session, listening_locators(session, settings.listen)
    try:
        config = zenoh.Config.from_file(args.config)
    except (zenoh.ZError, OSError) as exc:
        raise ConfigError(f"{args.config}: not a usable Zenoh configuration ({exc})") from None
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("adminspace", _ADMIN_READ_ONLY)
    base = zenoh_config(settings)
    for key in ("listen/endpoints", "connect/endpoints", "transport/link/tls"):
        if (key.endswith("endpoints") and json.loads(base.get_json(key))) or (
            key.endswith("tls") and settings.tls is not None
        ):
            config.insert_json5(key, base.get_json(key))
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise ConfigError(f"{args.config}: cannot open the router ({exc})") from None
    listen = tuple(json.loads(config.get_json("listen/endpoints")))
    return session, listening_locators(session, listen)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        session, listen = open_router(args)
        print(f"cpf router: listening on {', '.join(listen) or '(no endpoints)'}", flush=True)
        try:
            stop.wait()
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("cpf router: stopped", flush=True)
    return 0
