"""Which running autopilot is which vehicle, and what home each must have (`cpf fleet --sitl`,
`cpf fleet --print-homes`).

PX4 SITL instance k (`px4 -i k`) has MAV_SYS_ID k+1 and sends MAVLink for the offboard API to
UDP 14540 + k; by default it is vehicle k+1 of the mission, `--instance VID=K` maps otherwise.
The homes are `protocol.homes`' layout: PX4 takes them from PX4_HOME_LAT/LON/ALT (SIH, also
jMAVSim and Gazebo Classic), or from the spawn pose in Gazebo (PX4_GZ_MODEL_POSE="east,north"
in a world whose origin is the mission origin).
"""

from __future__ import annotations

import argparse

from protocol.errors import ConfigError
from protocol.homes import format_home, home_enu_m, home_error_m, home_of, homes_warning, px4_env


def sitl_instances(args: argparse.Namespace, mission) -> dict[int, int]:
    """Vehicle id → SITL instance, from `--instance VID=K` (default K = VID - 1), checked:
    each vehicle of the mission once, each instance once, every port within 1..65535."""
    instances = {vid: vid - 1 for vid in mission.ids}
    given: dict[int, str] = {}
    for text in args.instance or []:
        vid_s, sep, k_s = text.partition("=")
        try:
            vid, k = int(vid_s), int(k_s)
        except ValueError:
            vid = k = -1
        if not sep or vid < 0 or k < 0:
            raise ConfigError(f"--instance {text!r}: give VID=K, e.g. --instance 3=0")
        if vid not in mission.ids:
            raise ConfigError(
                f"--instance {text!r}: mission {mission.name!r} has no vehicle {vid} "
                f"(it has {', '.join(map(str, mission.ids))})"
            )
        if vid in given:
            raise ConfigError(f"--instance {text!r}: vehicle {vid} already given as {given[vid]}")
        given[vid] = text
        instances[vid] = k
    seen: dict[int, int] = {}
    for vid, k in instances.items():
        if k in seen:
            raise ConfigError(
                f"--instance: vehicles {seen[k]} and {vid} are both SITL instance {k}; "
                "give each vehicle its own (--instance VID=K)"
            )
        seen[k] = vid
    if not 1 <= args.base_port <= 65535 - max(instances.values()):
        raise ConfigError(
            f"--base-port {args.base_port}: instance {max(instances.values())} would use port "
            f"{args.base_port + max(instances.values())}; give a port so that every one is "
            "within 1..65535"
        )
    return instances


def home_lines(mission, instances: dict[int, int], base_port: int) -> list[str]:
    """One line per vehicle: its instance, port, the home it must have and its PX4 env."""
    lines = []
    for vid, k in instances.items():
        e, n, _ = home_enu_m(mission, vid)
        lines.append(
            f"vehicle {vid}: PX4 SITL instance {k}, UDP {base_port + k}, home "
            f"{format_home(home_of(mission, vid))} (east {e:.2f} m, north {n:.2f} m of the "
            f"origin): {px4_env(home_of(mission, vid))}"
        )
    return lines


def print_homes(mission, instances: dict[int, int], base_port: int) -> None:
    o = mission.origin
    print(
        f"mission {mission.name!r}, origin {format_home(o)}: every vehicle's home is on the "
        "ground under its staging point (protocol.homes)"
    )
    for line in home_lines(mission, instances, base_port):
        print(line)
    if (warning := homes_warning(mission)) is not None:
        print(f"warning: {warning}")
    print(
        "SIH: start instance K with its PX4_HOME_* (and PX4_SIM_MODEL=sihsim_quadx, px4 -i K); "
        'gz: PX4_GZ_MODEL_POSE="east,north" in a world whose origin is the mission origin; '
        "the bundled simulator: cpf sim --mission MISSION --instance K"
    )


def homes_line(mission, heard: dict) -> str:
    """What the home check found, one line: the worst horizontal distance."""
    errors = {vid: home_error_m(h.home, home_of(mission, vid))[0] for vid, h in heard.items()}
    worst = max(errors, key=errors.__getitem__)
    return (
        f"every autopilot's home is where the mission puts it (worst: vehicle {worst}, "
        f"{errors[worst]:.2f} m)"
    )


def heard_home(heard) -> list[float]:
    """A reported home as [lat_deg, lon_deg, alt_m], for summary.json."""
    h = heard.home
    return [h.lat_deg, h.lon_deg, h.alt_m]
