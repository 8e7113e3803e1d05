"""`cpf router`: a Zenoh router in this process, so a field deployment needs no `zenohd`.

Agents in client mode (or peers that cannot reach each other directly) connect to it. Listen
endpoints come from `--listen` or from a Zenoh JSON5 file (`--config`, e.g.
`configs/zenoh/router.json5`); the command-line endpoints win. It prints the locators it
actually listens on (`tcp/127.0.0.1:0` becomes the port the system gave), read from the
router's own admin space, which is enabled read-only as `zenohd` does.

TLS (`agent.runtime.tls`, files from `cpf certs init`): a `tls/` listener needs the mission's
CA, the router's certificate and its key, and then requires mutual TLS: a client without a
certificate signed by that CA is refused, and the refusal is logged with its reason on stderr
(`cpf router: zenoh WARN ...: peer sent no certificates`). `--acl-mission MISSION` adds Zenoh
access control by certificate name (`agent.runtime.acl`). Half a TLS setup is refused.
Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from agent import logs
from agent.runtime.acl import ROUTER_NAME
from agent.runtime.bus import ZenohSettings, endpoints, open_config, zenoh_config
from agent.runtime.tls import (
    add_tls_options,
    check_certificate,
    check_tls,
    route_log,
    with_mission_acl,
    with_tls,
)
from protocol.errors import ConfigError

log = logs.get("router")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="where to accept sessions, e.g. tls/192.168.10.1:7447 or tcp/127.0.0.1:7447 "
        "(repeatable; an address, not 0.0.0.0, so only that interface is served)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to join (repeatable)",
    )
    parser.add_argument("--config", metavar="FILE", help="a Zenoh JSON5 configuration file")
    add_tls_options(parser)
    logs.add_log_level_option(parser)
    parser.add_argument(
        "--acl-mission",
        action="append",
        default=[],
        metavar="MISSION",
        help="with mutual TLS: only this mission's vehicles (certificate names vehicle-<id>) "
        "and the operator may publish on its keys, each vehicle only on its own (repeatable)",
    )
    parser.add_argument(
        "--ready-json",
        action="store_true",
        help='print the ready line as JSON: {"ready": "router", "listen": [locators]}',
    )


def _settings(args: argparse.Namespace) -> ZenohSettings:
    return with_tls(
        ZenohSettings(
            mode="router",
            listen=endpoints(args.listen or []),
            connect=endpoints(args.connect),
        ),
        args,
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
        check_tls(settings)
        warnings = check_certificate(settings.tls, ROUTER_NAME)
        if settings.tls is not None:
            warnings += [f"{e} accepts anyone, without TLS or a certificate"
                         for e in settings.listen if not e.startswith("tls/")]  # fmt: skip
        for warning in warnings:
            log.warning(f"warning: {warning}")
        config = zenoh_config(settings)
        listen = settings.listen
    else:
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
        listen = tuple(json.loads(config.get_json("listen/endpoints")))
    config.insert_json5("adminspace", _ADMIN_READ_ONLY)
    if args.acl_mission:
        for key, value in with_mission_acl(settings, *args.acl_mission).extra:
            config.insert_json5(key, value)
    what = "a Zenoh router" + (f" from {args.config}" if args.config else "")
    session = open_config(config, settings, what)
    return session, listening_locators(session, listen)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    route_log("cpf router")
    try:
        session, listen = open_router(args)
        # Machine-read: printed whatever --log-level says.
        human = f"cpf router: listening on {', '.join(listen) or '(no endpoints)'}"
        if getattr(args, "ready_json", False):
            print(json.dumps({"ready": "router", "listen": list(listen)}), flush=True)
            print(human, file=sys.stderr, flush=True)
        else:
            print(human, flush=True)
        try:
            # With a timeout: a signal the kernel hands to one of Zenoh's threads does not
            # interrupt an untimed wait, and its Python handler would never run (a router
            # stuck after SIGTERM, seen under load).
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    log.info("stopped")
    return 0
