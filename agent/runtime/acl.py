"""Zenoh access control for a mission: who may publish on `cpf/<mission>/...`.

With mutual TLS every session that reaches the router holds a certificate of the mission's CA,
and Zenoh knows its common name. `mission_acl` builds Zenoh's `access_control` settings from
the mission file, with the names `cpf certs init` gives: `vehicle-<id>` may publish only its
own state, status and liveliness (`cpf/<m>/<id>/...`) and the command key (`--auto-start`);
`operator` only the command key; anyone of the CA may subscribe and receive. Everything else
is denied, other missions' keys included. The HMAC key still authenticates every record; the
ACL adds that one vehicle's certificate cannot speak for another vehicle, and that a
certificate of the CA that is neither cannot publish at all.

The router enforces it on the sessions connected to it (`cpf router --acl-mission`). Peers
that link to each other directly (peer mode) exchange samples without passing the router; an
agent enforces the same rules on its own links with `cpf agent --acl` (or `acl = true` in
`[zenoh]`), trusting what a `router` certificate relays.
"""

from __future__ import annotations

from typing import Any

from protocol import keys

OPERATOR_NAME = "operator"
ROUTER_NAME = "router"


def vehicle_name(vehicle_id: int) -> str:
    """The certificate common name of vehicle `vehicle_id`."""
    return f"vehicle-{vehicle_id}"


_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_DELIVER = ["put", "delete", "liveliness_token", "reply"]


def mission_acl(
    mission_files: list[str], relays: tuple[str, ...] = (ROUTER_NAME,)
) -> dict[str, Any]:
    """Zenoh's `access_control` object for the missions in `mission_files`. Sessions whose
    certificate names one of `relays` (routers) may forward anything of the mission: they
    carry every vehicle's samples, and check their own clients."""
    from protocol.mission import load_mission
    from protocol.wire import mission_id_of_file

    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]  # mutual TLS: anyone of the CA
    policies: list[dict[str, Any]] = []
    names: set[str] = set()

    def subject(name: str) -> str:
        if name not in names:
            names.add(name)
            subjects.append({"id": name, "cert_common_names": [name]})
        return name

    for n, path in enumerate(mission_files):
        _, mid = mission_id_of_file(path)
        ids = load_mission(path).ids
        root = f"{keys.ROOT}/{keys.mission_segment(mid)}"
        rules += [
            {"id": f"m{n}-read", "messages": _READ, "flows": ["ingress", "egress"],
             "permission": "allow", "key_exprs": [f"{root}/**"]},
            {"id": f"m{n}-deliver", "messages": _DELIVER, "flows": ["egress"],
             "permission": "allow", "key_exprs": [f"{root}/**"]},
            {"id": f"m{n}-cmd", "messages": ["put"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [keys.cmd(mid)]},
        ]  # fmt: skip
        if relays:
            rules.append({"id": f"m{n}-relay", "messages": ["put", "delete", "liveliness_token"],
                          "flows": ["ingress"], "permission": "allow",
                          "key_exprs": [f"{root}/**"]})  # fmt: skip
            policies.append({"rules": [f"m{n}-relay"], "subjects": [subject(r) for r in relays]})
        policies += [
            {"rules": [f"m{n}-read", f"m{n}-deliver"], "subjects": ["anyone"]},
            {
                "rules": [f"m{n}-cmd"],
                "subjects": [subject(OPERATOR_NAME)] + [subject(vehicle_name(v)) for v in ids],
            },
        ]
        for v in ids:
            rules.append(
                {
                    "id": f"m{n}-v{v}",
                    "messages": ["put", "liveliness_token"],
                    "flows": ["ingress"],
                    "permission": "allow",
                    "key_exprs": [keys.state(mid, v), keys.status(mid, v), keys.alive(mid, v)],
                }
            )
            policies.append({"rules": [f"m{n}-v{v}"], "subjects": [subject(vehicle_name(v))]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
