"""`cpf router`: a Zenoh router in this process, so a field deployment needs no `zenohd`.

Agents in client mode (or peers that cannot reach each other directly) connect to it. Listen
endpoints come from `--listen` or from a Zenoh JSON5 file (`--config`, e.g.
`configs/zenoh/router.json5`); the command-line endpoints win. Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading

from agent.runtime.bus import TlsFiles, ZenohSettings, endpoints, open_session, zenoh_config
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


def _settings(args: argparse.Namespace) -> ZenohSettings:
    tls = None
    if args.tls_root_ca:
        tls = TlsFiles(args.tls_root_ca, args.tls_certificate, args.tls_private_key)
    return ZenohSettings(
        mode="router",
        listen=endpoints(args.listen or []),
        connect=endpoints(args.connect),
        tls=tls,
    )


def open_router(args: argparse.Namespace):
    settings = _settings(args)
    if not args.config:
        if not settings.listen:
            raise ConfigError("cpf router needs --listen ENDPOINT or --config FILE")
        return open_session(settings), settings.listen
    import zenoh

    try:
        config = zenoh.Config.from_file(args.config)
    except (zenoh.ZError, OSError) as exc:
        raise ConfigError(f"{args.config}: not a usable Zenoh configuration ({exc})") from None
    config.insert_json5("mode", json.dumps("router"))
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
    return session, listen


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
