"""`cpf certs init DIR`: the mission's CA and every certificate a TLS deployment needs.

Made with the `openssl` command (no Python dependency); ECDSA P-256 keys, X.509 v3:

    ca.pem, ca-key.pem                  the mission's CA (keep ca-key.pem off the aircraft)
    router.pem, router-key.pem          CN router: server and client; a SAN for every
                                        --router-host (Zenoh checks the endpoint's host against
                                        it: `tls/192.168.10.1:7447` needs IP:192.168.10.1)
    vehicle-<id>.pem, vehicle-<id>-key.pem
                                        CN vehicle-<id>: client *and* server, since peers
                                        connect to each other's listeners; SANs from
                                        --vehicle-host templates (`{id}` is the vehicle id)
    operator.pem, operator-key.pem      CN operator: client only, for `cpf mission`

The CA's name has a random suffix, so two deployments' CAs never share a name (a client of
the other would be refused as "bad signature" instead of "unknown CA"). The common names are
the subjects of `cpf router --acl-mission` (`agent.runtime.acl`). Private
keys are written 0600. `make_certificates` is the same for `cpf fleet`'s throw-away set.
`cpf keygen FILE` writes a fresh pre-shared HMAC key (32 random bytes as hex, mode 0600).
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import re
import secrets
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from agent.runtime.acl import OPERATOR_NAME, ROUTER_NAME, vehicle_name
from agent.runtime.bus import TlsFiles
from protocol.errors import ConfigError

MAX_VEHICLE_ID = 250  # as the agent file's vehicle_id
MAX_DAYS = 3650
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")
_DNS = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?\.?)+$")


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    init = sub.add_parser("init", help="make a CA and the router's, vehicles', operator's certs")
    init.add_argument("dir", metavar="DIR", help="where to write them (created)")
    init.add_argument(
        "--router-host",
        action="append",
        metavar="HOST",
        help="address or name the agents and the operator use for the router (repeatable; "
        "default 127.0.0.1 and localhost)",
    )
    init.add_argument("--vehicles", metavar="IDS", help="vehicle ids, e.g. 1-5 or 1,2,7")
    init.add_argument("--mission", metavar="FILE", help="or: every vehicle of this mission")
    init.add_argument(
        "--vehicle-host",
        action="append",
        metavar="TEMPLATE",
        help="address or name of vehicle {id}'s listener, e.g. 192.168.10.1{id} (repeatable; "
        "default 127.0.0.1 and localhost)",
    )
    init.add_argument(
        "--operator",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the operator's client certificate (default: yes)",
    )
    init.add_argument("--days", type=int, default=365, help="validity (default 365)")
    init.add_argument("--force", action="store_true", help="overwrite existing files")


def configure_keygen(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="where to write the key (mode 0600)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")


def parse_ids(text: str) -> tuple[int, ...]:
    """'1-5' or '1,3,7' or '1-3,7' as sorted ids in 1..250; one error line otherwise."""
    ids: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ConfigError(f"--vehicles: {part!r} is not an id or a range like 1-5") from None
        if not (1 <= a <= b <= MAX_VEHICLE_ID):
            raise ConfigError(f"--vehicles: {part!r}: ids go from 1 to {MAX_VEHICLE_ID}, low-high")
        ids.update(range(a, b + 1))
    return tuple(sorted(ids))


def san(hosts: list[str]) -> str:
    """subjectAltName for `hosts`: IP:... for addresses, DNS:... for names."""
    out = []
    for host in hosts:
        try:
            out.append(f"IP:{ipaddress.ip_address(host)}")
        except ValueError:
            if not _DNS.match(host):
                raise ConfigError(f"{host!r} is neither an IP address nor a host name") from None
            out.append(f"DNS:{host}")
    return ",".join(dict.fromkeys(out))


@dataclass(frozen=True)
class Certificates:
    """Where `make_certificates` wrote everything."""

    dir: Path
    vehicles: tuple[int, ...]

    @property
    def ca(self) -> Path:
        return self.dir / "ca.pem"

    def tls(self, name: str) -> TlsFiles:
        """The TLS files of `name` (router, operator, vehicle-<id>)."""
        return TlsFiles(
            str(self.ca), str(self.dir / f"{name}.pem"), str(self.dir / f"{name}-key.pem")
        )

    def vehicle(self, vehicle_id: int) -> TlsFiles:
        return self.tls(vehicle_name(vehicle_id))

    def argv(self, name: str) -> list[str]:
        """The `--tls-*` options of `name` for `cpf router`, `cpf mission`, `cpf agent`."""
        return tls_argv(self.tls(name))



def tls_argv(files: TlsFiles) -> list[str]:
    """`files` as the command-line options every cpf command takes."""
    argv = ["--tls-root-ca", files.root_ca]
    if files.certificate and files.private_key:
        argv += ["--tls-certificate", files.certificate, "--tls-private-key", files.private_key]
    return argv


def throwaway(out: str | Path, vehicles: tuple[int, ...]) -> Certificates:
    """A fresh set for one loopback run (`cpf fleet`): hosts 127.0.0.1 and localhost, valid
    two days, replacing whatever set was there."""
    return make_certificates(out, vehicles, days=2, force=True)


def _openssl(*args: str, cwd: Path) -> None:
    try:
        subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)
    except subprocess.CalledProcessError as exc:
        why = exc.stderr.decode(errors="replace").strip().splitlines()[-1:] or ["?"]
        raise ConfigError(f"openssl {args[0]} failed: {why[0]}") from None


def _key(path: Path, cwd: Path) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-out", str(path), cwd=cwd)  # fmt: skip
    path.chmod(0o600)


def _issue(out: Path, name: str, hosts: list[str], usage: str, days: int, tmp: Path) -> None:
    key, cert = out / f"{name}-key.pem", out / f"{name}.pem"
    _key(key, tmp)
    csr, ext = tmp / f"{name}.csr", tmp / f"{name}.ext"
    _openssl("req", "-new", "-key", str(key), "-subj", f"/CN={name}", "-out", str(csr), cwd=tmp)
    lines = [
        "basicConstraints=critical,CA:FALSE",
        "keyUsage=critical,digitalSignature",
        f"extendedKeyUsage={usage}",
    ]
    if hosts:
        lines.append(f"subjectAltName={san(hosts)}")
    ext.write_text("\n".join(lines) + "\n")
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(out / "ca.pem"),
             "-CAkey", str(out / "ca-key.pem"), "-set_serial", f"0x{secrets.token_hex(16)}",
             "-days", str(days), "-extfile", str(ext), "-out", str(cert), cwd=tmp)  # fmt: skip


def make_certificates(
    out: str | Path,
    vehicles: tuple[int, ...],
    *,
    router_hosts: list[str] | None = None,
    vehicle_hosts: list[str] | None = None,
    operator: bool = True,
    days: int = 365,
    force: bool = False,
) -> Certificates:
    """A CA and the certificates of the module docstring in `out`."""
    if shutil.which("openssl") is None:
        raise ConfigError("cpf certs needs the openssl command (e.g. apt install openssl)")
    if not (1 <= days <= MAX_DAYS):
        raise ConfigError(f"--days must be from 1 to {MAX_DAYS}, got {days}")
    router_hosts = list(router_hosts or LOOPBACK_HOSTS)
    templates = list(vehicle_hosts or LOOPBACK_HOSTS)
    san(router_hosts)  # refuse a bad host before writing anything
    for v in vehicles:
        san([t.replace("{id}", str(v)) for t in templates])
    out = Path(out).resolve()  # openssl runs in a scratch directory
    names = ["ca", ROUTER_NAME, *(vehicle_name(v) for v in vehicles)]
    names += [OPERATOR_NAME] if operator else []
    existing = [p for n in names for p in (out / f"{n}.pem", out / f"{n}-key.pem") if p.exists()]
    if existing and not force:
        raise ConfigError(f"{existing[0]} exists; use --force to replace the whole set")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{out}: cannot create it ({exc.strerror})") from None
    with tempfile.TemporaryDirectory(prefix="cpf-certs-") as tmp_name:
        tmp = Path(tmp_name)
        _key(out / "ca-key.pem", tmp)
        ca_name = f"/CN=cpf mission CA {secrets.token_hex(4)}"  # unique: never two CAs of a name
        _openssl("req", "-x509", "-new", "-key", str(out / "ca-key.pem"), "-subj", ca_name,
                 "-days", str(days), "-out", str(out / "ca.pem"),
                 "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=tmp)  # fmt: skip
        both = "serverAuth,clientAuth"
        _issue(out, ROUTER_NAME, router_hosts, both, days, tmp)
        for v in vehicles:
            hosts = [t.replace("{id}", str(v)) for t in templates]
            _issue(out, vehicle_name(v), hosts, both, days, tmp)
        if operator:
            _issue(out, OPERATOR_NAME, [], "clientAuth", days, tmp)
    return Certificates(out, vehicles)


def run(args: argparse.Namespace) -> int:
    if args.vehicles and args.mission:
        raise ConfigError("give --vehicles or --mission, not both")
    if args.mission:
        from protocol.mission import load_mission

        vehicles = tuple(load_mission(args.mission).ids)
    else:
        vehicles = parse_ids(args.vehicles) if args.vehicles else ()
    certs = make_certificates(
        args.dir,
        vehicles,
        router_hosts=args.router_host,
        vehicle_hosts=args.vehicle_host,
        operator=args.operator,
        days=args.days,
        force=args.force,
    )
    d = certs.dir
    print(f"cpf certs: CA {d / 'ca.pem'} (its key ca-key.pem stays on the ground station)")
    print(f"  router:   {d / 'router.pem'} {d / 'router-key.pem'}")
    for v in vehicles:
        print(f"  vehicle {v}: {d / f'vehicle-{v}.pem'} {d / f'vehicle-{v}-key.pem'}")
    if args.operator:
        print(f"  operator: {d / 'operator.pem'} {d / 'operator-key.pem'}")
    print("  every node also needs ca.pem; private keys are mode 0600")
    return 0


def run_keygen(args: argparse.Namespace) -> int:
    path = Path(args.file)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if args.force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise ConfigError(f"{path} exists; use --force to replace it") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write it ({exc.strerror})") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write("# cpf mission key (HMAC-SHA256); the same file on every vehicle and the\n")
        f.write("# ground station, readable only by its owner\n")
        f.write(secrets.token_hex(32) + "\n")
    print(f"cpf keygen: wrote a 256-bit key to {path} (mode 0600)")
    return 0
