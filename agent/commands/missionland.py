"""`cpf mission land MISSION --vehicle ID --mavlink URL`: the operator lands a vehicle over its
autopilot's ground-station MAVLink link, whatever its agent is doing (dead, frozen, or never
started), and follows it until telemetry says landed and disarmed.

    cpf mission land M --vehicle 3 --mavlink udp://127.0.0.1:18572    # PX4 SITL instance 2
    cpf mission land M --all --mavlink udpin://0.0.0.0:14550          # every vehicle heard there

`udp://HOST:PORT` speaks first to an autopilot's ground-station port (PX4 SITL instance k:
18570 + k; `cpf sim --ready-json` names each vehicle's "gcs" socket); `udpin://HOST:PORT`
listens where autopilots send (PX4: 14550) and answers each from where it came. `--mavlink`
may be repeated. A vehicle's MAVLink system id is its vehicle id (as `cpf sim` and `cpf fleet
--sitl` lay them out). One line when LAND is accepted (where the vehicle is and its mode), a
progress line every 5 s, one outcome line per vehicle; exit 0 when every one was seen landed
and disarmed, 1 otherwise. A vehicle already landed and disarmed is only reported. Bad input is
one line and exit 2.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from agent.gcs import ON_GROUND, GroundStation, Seen, land_and_follow, parse_url
from protocol.errors import ConfigError

HEAR_WAIT_S = 5.0  # for the first word from each vehicle


def configure(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("land (over MAVLink, not the bus)")
    group.add_argument("--vehicle", type=int, action="append", metavar="ID",
                       help="land: this vehicle (repeatable)")  # fmt: skip
    group.add_argument("--all", action="store_true", help="land: every vehicle of the mission")
    group.add_argument("--mavlink", action="append", metavar="URL",
                       help="land: udp://HOST:PORT (an autopilot's ground-station port) or "
                            "udpin://HOST:PORT (where autopilots send); repeatable")  # fmt: skip
    group.add_argument("--land-timeout-s", type=float, default=120.0, metavar="S",
                       help="land: follow each vehicle at most this long (default 120)")


def _vehicles(args: argparse.Namespace, mission) -> list[int]:
    if bool(args.vehicle) == bool(args.all):
        raise ConfigError("cpf mission land needs --vehicle ID (repeatable) or --all")
    if args.all:
        return list(mission.ids)
    unknown = [v for v in args.vehicle if v not in mission.ids]
    if unknown:
        raise ConfigError(f"--vehicle {unknown[0]}: not a vehicle of {args.mission} "
                          f"(its vehicles: {', '.join(map(str, mission.ids))})")  # fmt: skip
    return list(dict.fromkeys(args.vehicle))


def run(args: argparse.Namespace) -> int:
    from protocol.mission import load_mission

    mission = load_mission(args.mission)
    vids = _vehicles(args, mission)
    if not args.mavlink:
        raise ConfigError("cpf mission land needs --mavlink URL (udp://HOST:PORT of the "
                          "autopilot's ground-station port, or udpin://HOST:PORT)")  # fmt: skip
    urls = [parse_url(u) for u in args.mavlink]
    if sum(kind == "in" for kind, _, _ in urls) > 1:
        raise ConfigError("--mavlink: at most one udpin:// URL")
    if not 0 < args.land_timeout_s <= 3600:
        raise ConfigError(f"--land-timeout-s {args.land_timeout_s:g}: must be in (0, 3600]")
    return asyncio.run(_land(vids, urls, args.land_timeout_s, ", ".join(args.mavlink)))


def _say(line: str) -> None:
    print(f"cpf mission land: {line}", flush=True)


async def _land(
    vids: list[int], urls: list[tuple[str, str, int]], timeout_s: float, where: str
) -> int:
    listen = next(((h, p) for kind, h, p in urls if kind == "in"), ("0.0.0.0", 0))
    async with GroundStation(listen) as gcs:
        for kind, host, port in urls:
            if kind == "to":
                gcs.wake((host, port))
        heard = await asyncio.gather(*(gcs.wait_heard(v, HEAR_WAIT_S) for v in vids))
        silent = [v for v, ok in zip(vids, heard, strict=True) if not ok]
        for vid in silent:
            print(f"cpf mission land: vehicle {vid}: no MAVLink heard from system id {vid} "
                  f"within {HEAR_WAIT_S:g} s on {where}", file=sys.stderr, flush=True)
        results = await asyncio.gather(*(_one(gcs, v, timeout_s) for v in vids if v not in silent))
    return 0 if not silent and all(results) else 1


async def _one(gcs: GroundStation, vid: int, timeout_s: float) -> bool:
    seen = gcs.seen[vid]
    await gcs.wait_heartbeat(vid, 2.0)
    if seen.armed is False and seen.landed_state == ON_GROUND:
        _say(f"vehicle {vid}: already landed and disarmed per telemetry; nothing sent")
        return True

    def progress(s: Seen) -> None:
        _say(f"vehicle {vid}: landing: {s.describe(gcs.now())}")

    _say(f"vehicle {vid}: LAND; now {seen.describe(gcs.now())}")
    down, line = await land_and_follow(gcs, vid, timeout_s, progress)
    (_say if down else lambda t: print(f"cpf mission land: {t}", file=sys.stderr, flush=True))(
        f"vehicle {vid}: {line}")
    return down
