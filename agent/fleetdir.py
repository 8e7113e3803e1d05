"""What a fleet run writes into its output directory before anything flies: the key, the
throw-away TLS certificates (DIR/tls, `agent.commands.certs.throwaway`), the simulator's fleet
file and one agent file per vehicle; a previous run there is moved aside (never deleted) or
refused. Then the processes started from them (router, simulator)."""

from __future__ import annotations

import argparse
import os
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, TypeVar

from agent import logs
from agent.commands.certs import Certificates, throwaway
from agent.netutil import free_udp_block
from agent.rigprocs import Child as RigChild
from agent.runtime.bus import TlsFiles, ZenohSettings
from agent.runtime.config import AgentConfig, BusFaults, format_agent_config
from agent.sitl import sitl_instances
from agent.supervise import CPF, Child
from protocol.errors import ConfigError, CpfError
from sim.config import FleetConfig, format_fleet, mission_fleet

RUN_FILES = ("summary.json", "flight-*.csv", "events-*.jsonl", "*.png", "agents", "logs",
             "sim-truth.csv", "tls")


def fleet_file(mission, base_port: int, gcs_port: int, seed: int, vehicles=None) -> str:
    """The simulator's fleet file: one vehicle per mission vehicle (or per id in `vehicles`),
    at the home `protocol.homes` gives it (on the ground under its staging point, so staging
    is a vertical climb), system id = vehicle id; the k-th vehicle of the file talks to UDP
    base_port + k."""
    cfg = FleetConfig(mission_fleet(mission, vehicles), origin=mission.origin, seed=seed,
                      offboard_base_port=base_port, gcs_port=gcs_port)  # fmt: skip
    return format_fleet(cfg)


def agent_file(
    mission_path: Path,
    vid: int,
    port: int,
    router: str,
    key: Path | None,
    out: Path,
    host: str = "127.0.0.1",
    tls: TlsFiles | None = None,
    mavsdk_url: str | None = None,
    bus_faults: BusFaults | None = None,
) -> str:
    """The agent file of vehicle `vid`: MAVLink from its autopilot on UDP host:port (or at
    `mavsdk_url`), a client session to `router`, the key (None: none, the agent then needs
    --insecure), logs in out; `tls`: its certificates (`Certificates.vehicle`), for a `tls/`
    router; `bus_faults`: loss and delay injected at its receiving side (--loss, --delay-s)."""
    cfg = AgentConfig(
        path="",
        vehicle_id=vid,
        mission=str(mission_path),
        mavsdk_url=mavsdk_url or f"udpin://{host}:{port}",
        log_dir=str(out),
        key_file=None if key is None else str(key),
        zenoh=ZenohSettings("client", connect=(router,), tls=tls),
        bus_faults=bus_faults or BusFaults(),
    )
    return format_agent_config(cfg, "Written by cpf fleet.")


@dataclass(frozen=True)
class Plan:
    """Key and output directories of one fleet run, prepared before any process starts."""

    fleet_path: Path
    gcs_port: int
    key: bytes | None
    key_path: Path | None
    instances: dict[int, int] = field(default_factory=dict)  # --sitl: vehicle id → instance
    certs: Certificates | None = None  # throw-away TLS set in DIR/tls; None: --plain-tcp


def previous_run(out: Path) -> list[Path]:
    """What a previous fleet (or simulate) run left in `out`: summary, logs, figures."""
    found: set[Path] = set()
    for pattern in RUN_FILES:
        found.update(out.glob(pattern))
    return sorted(found)


def prepare(args: argparse.Namespace, mission, out: Path) -> Plan:
    """Directories and key of a fresh run in `out`. A previous run there is never deleted:
    without --force it is refused (a failed run must not look finished thanks to an old
    summary.json), with --force it is moved into out/previous-<UTC time>/ and that is said."""
    old = previous_run(out)
    if old:
        names = ", ".join(p.name for p in old[:4]) + (", ..." if len(old) > 4 else "")
        if not args.force:
            raise ConfigError(
                f"--out {out}: holds a previous run ({names}); give a new directory, "
                "or --force to move the old run aside"
            )
        aside = out / time.strftime("previous-%Y%m%dT%H%M%SZ", time.gmtime())
        n = 1
        while aside.exists():
            n += 1
            aside = aside.with_name(aside.name.split("+")[0] + f"+{n}")
        aside.mkdir()
        for path in old:
            path.rename(aside / path.name)
        logs.get("fleet").info(f"moved the previous run in {out} ({names}) to {aside}")
    (out / "agents").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    key = key_path = None
    if not args.no_auth:
        key = secrets.token_bytes(32)
        key_path = out / "agents" / "mission.key"
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(key.hex() + "\n")
    instances = sitl_instances(args, mission) if getattr(args, "sitl", False) else {}
    certs = None
    if not getattr(args, "plain_tcp", False):
        certs = throwaway(out / "tls", tuple(mission.ids))
    return Plan(out / "agents" / "fleet.toml", free_udp_block(1), key, key_path, instances, certs)


def _router_argv(certs: Certificates | None, acl_missions: tuple[Path, ...], level: str):
    argv = [*CPF, "router", "--ready-json", "--log-level", level]
    if certs is None:
        return [*argv, "--listen", "tcp/127.0.0.1:0"]
    acl = [a for m in acl_missions for a in ("--acl-mission", str(m))]
    return [*argv, "--listen", "tls/127.0.0.1:0", *certs.argv("router"), *acl]


C = TypeVar("C", Child, RigChild)
C_co = TypeVar("C_co", Child, RigChild, covariant=True)


class Starter(Protocol[C_co]):
    """What starts a child and waits for its ready line: `Supervisor`, or `Processes` (rigs)."""

    async def start_ready(
        self, name: str, argv: list[str], *, ready: str, timeout_s: float = 60.0
    ) -> C_co: ...


async def start_router(
    procs: Starter[C],
    certs: Certificates | None = None,
    acl_missions: tuple[Path, ...] = (),
    log_level: str = "info",
) -> tuple[C, str]:
    """A `cpf router` on a loopback TCP port the system picks (port 0, read back from its
    ready line); returns it and its endpoint. With `certs`: a `tls/` listener with the router's
    certificate (mutual TLS: only holders of a certificate of that CA get in) and Zenoh access
    control for `acl_missions`."""
    argv = _router_argv(certs, acl_missions, log_level)
    child = await procs.start_ready("router", argv, ready="router", timeout_s=30.0)
    assert child.ready is not None
    scheme = "tcp/" if certs is None else "tls/"
    endpoint = next((e for e in child.ready.get("listen", []) if e.startswith(scheme)), None)
    if endpoint is None or endpoint.endswith(":0"):
        raise CpfError(f"router: its ready line names no {scheme} endpoint: {child.ready}")
    return child, endpoint


def _write(path: Path, text: str) -> None:
    path.write_text(text)  # a few hundred bytes: not worth a thread


def sim_ports(ready: dict) -> dict[int, int]:
    """Vehicle id → the UDP port the simulator sends that vehicle's MAVLink to until a client
    speaks to it (where the home check listens), from the simulator's ready line."""
    return {
        int(sysid): int(v["sends_to"].rsplit(":", 1)[1]) for sysid, v in ready["vehicles"].items()
    }


def sim_urls(ready: dict) -> dict[int, str]:
    """Vehicle id → the MAVSDK URL of the socket the simulator bound for that vehicle's
    offboard link (port 0: the system's pick): the agent speaks first (`udpout://`), and
    the simulator answers whoever spoke last, as PX4 does, so the agent binds no fixed port."""
    return {
        int(sysid): "udpout://" + v["mavlink"].removeprefix("udp://")
        for sysid, v in ready["vehicles"].items()
    }


async def start_sim(
    procs: Starter[C],
    mission,
    fleet_path: Path,
    gcs_port: int,
    seed: int,
    vehicles=None,
    extra: tuple[str, ...] = (),
    base: int | None = None,
) -> tuple[C, int]:
    """The bundled simulator for `mission`, its own sockets on ports the system picks, sending
    vehicle k's MAVLink to first + k of a free block (where vehicle k's agent listens; `base`:
    that block's first port, already chosen by the caller); returns it and that first port
    (`sim_ports(child.ready)` maps each vehicle). `extra`: more `cpf sim` arguments (e.g. a
    control port for tests)."""
    count = len(vehicles) if vehicles is not None else len(mission.vehicles)
    base = free_udp_block(count) if base is None else base
    _write(fleet_path, fleet_file(mission, base, gcs_port, seed, vehicles))
    argv = [*CPF, "sim", "--fleet", str(fleet_path), "--ready-json", *extra]
    child = await procs.start_ready("sim", argv, ready="sim", timeout_s=60.0)
    return child, base
