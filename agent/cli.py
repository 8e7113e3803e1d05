"""The `cpf` console command: a thin dispatcher over sub-command modules.

Each sub-command lives in its own module exposing ``configure(parser)`` and ``run(args) -> int``.
Modules are imported only when their command is chosen, so `cpf check` does not pay for Zenoh
or MAVSDK. Every `CpfError` ends the process with one line on stderr and exit code 2; so does
a usage error (no command, an unknown one, a bad option: argparse's usage and error on
stderr), while `cpf --help` and `cpf COMMAND --help` print to stdout and exit 0. These final
lines are written to stderr directly, not logged: they are the command's answer, shown whatever
`--log-level` says. Logging is set up here (`agent.logs`) with the command's `--log-level`.
A command whose standard output is closed under it (`cpf simulate ... | head -1`) stops with
exit code 141, as one killed by SIGPIPE, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from protocol.errors import CpfError

# The optional part of cpf that brings each import (pyproject.toml's extras).
EXTRAS = {"pymavlink": "sim", "scipy": "plan", "matplotlib": "report"}


def missing_extra(exc: ModuleNotFoundError) -> str | None:
    """`pip install 'cpf[EXTRA]'` advice for an optional dependency that is not installed."""
    top = (exc.name or "").split(".")[0]
    extra = EXTRAS.get(top)
    return None if extra is None else f"needs {top}: pip install 'cpf[{extra}]' (or 'cpf[all]')"


@dataclass(frozen=True)
class Command:
    module: str
    summary: str


COMMANDS: dict[str, Command] = {
    "check": Command("agent.commands.check", "check a mission file and print its graph spectrum"),
    "plan": Command("agent.commands.plan", "plan collision-free Bezier trajectories"),
    "simulate": Command("agent.commands.simulate", "fly a mission headless, faster than real time"),
    "sweep": Command("agent.commands.sweep", "Monte Carlo and parameter sweeps, every core"),
    "sim": Command("sim.cli", "run the bundled MAVLink quadrotor simulator"),
    "agent": Command("agent.runtime.cli", "run the agent of one vehicle"),
    "fleet": Command("agent.fleet", "fly a whole mission: simulator, agents, Zenoh, report"),
    "report": Command("agent.commands.report", "summary and figures from agents' flight logs"),
    "mission": Command(
        "agent.commands.mission", "operator commands: start, abort or watch a mission"
    ),
    "router": Command("agent.commands.router", "run a Zenoh router for field deployments"),
    "certs": Command("agent.commands.certs", "make the CA and TLS certificates of a deployment"),
    "keygen": Command("agent.commands.keygen", "make a pre-shared mission key file (0600)"),
}


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = ["usage: cpf COMMAND [options]   (cpf COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {cmd.summary}" for name, cmd in COMMANDS.items()]
    return "\n".join(lines)


# One BLAS thread, set before numpy loads (as the test suite runs): `cpf plan`'s optimiser took
# 8.3-10.2 s of CPU for 4.5-5.6 s of wall time with OpenBLAS's threads spinning on two cores,
# 4.3-5.1 s for the same wall time with one, and its last digits no longer depend on the
# machine's core count. The agent's and the simulator's arrays are too small for threads.
# An explicit setting in the environment wins.
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def main(argv: Sequence[str] | None = None) -> int:
    for var in BLAS_THREADS:
        os.environ.setdefault(var, "1")
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:  # a usage error: usage on stderr, exit 2, as argparse does
        print(_usage(), file=sys.stderr)
        print("cpf: error: give a command", file=sys.stderr)
        return 2
    if args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        from importlib.metadata import version

        print(f"cpf {version('cpf')}")
        return 0
    name, rest = args[0], args[1:]
    command = COMMANDS.get(name)
    if command is None:
        print(f"cpf: error: unknown command {name!r}; see `cpf --help`", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(command.module)
    except ModuleNotFoundError as exc:
        advice = missing_extra(exc)
        if advice:
            print(f"cpf {name}: error: {advice}", file=sys.stderr)
            return 2
        if exc.name and command.module.startswith(exc.name):
            print(f"cpf: error: `cpf {name}` is not available in this build", file=sys.stderr)
            return 2
        raise
    parser = argparse.ArgumentParser(prog=f"cpf {name}", description=command.summary)
    module.configure(parser)
    parsed = parser.parse_args(rest)
    from agent import logs

    logs.setup(getattr(parsed, "log_level", "info"))
    try:
        return int(module.run(parsed) or 0)
    except CpfError as exc:
        print(f"cpf {name}: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        advice = missing_extra(exc)
        if advice is None:
            raise
        print(f"cpf {name}: error: {advice}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cpf {name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout's reader is gone (`| head`): no traceback, the shell's
        # code for a write to a closed pipe; stdout pointed at /dev/null so that the flush at
        # exit does not raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
