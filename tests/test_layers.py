"""Layers point one way (DESIGN.md, "Layers"): protocol ← agent/core ← agent/runtime, and sim
beside them; only the commands, the fleet supervisor and the reports combine them.

- sim/ is the vehicle (what PX4 would be) and protocol/ the contract between processes: neither
  imports the agent, and protocol/ imports the simulator neither;
- agent/core is the pure law: stdlib, numpy, scipy and protocol/ (its data types, the mission
  among them) and nothing else — no runtime, no commands, no simulator, no I/O libraries;
- agent/runtime, the agent of one vehicle, never reaches up into the commands, the fleet
  supervisor or the reports, nor into the simulator.

Checked by parsing every module without importing anything: imports inside functions,
relative imports (resolved against the module's package) and `import_module("…")` calls count.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


def imported_modules(source: str, package: str = "") -> list[tuple[int, str]]:
    """(line, dotted module) of every import in `source`, a module of `package`. For
    `from X import a, b` both `X.a` and `X.b` are listed (a may be a submodule); relative
    imports are resolved against `package`."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".") if package else []
                base = parts[: len(parts) - (node.level - 1)] if node.level > 1 else parts
                module = ".".join([*base, *([node.module] if node.module else [])])
            else:
                module = node.module or ""
            if module == "__future__":
                continue
            found += [(node.lineno, f"{module}.{a.name}" if a.name != "*" else module)
                      for a in node.names]  # fmt: skip
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None))
            in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            found.append((node.lineno, node.args[0].value))
    return found


def within(module: str, prefix: str) -> bool:
    """`module` is `prefix` or inside it (agent.fleet, not agent.fleetx)."""
    return module == prefix or module.startswith(prefix + ".")


def forbids(*prefixes: str) -> Callable[[str], bool]:
    return lambda module: any(within(module, p) for p in prefixes)


CORE_MAY_IMPORT = ("agent.core", "protocol", "numpy", "scipy")


def core_forbidden(module: str) -> bool:
    top = module.split(".")[0]
    return not (top in sys.stdlib_module_names or any(within(module, p) for p in CORE_MAY_IMPORT))


RUNTIME_MAY_NOT = ("agent.commands", "agent.fleet", "agent.fleetdir", "agent.fleetopts",
                   "agent.report", "sim")  # fmt: skip

# (folder, what it must not import, rule) — one test each.
RULES = {
    "sim-not-agent": ("sim", forbids("agent")),
    "protocol-not-agent": ("protocol", forbids("agent")),
    "protocol-not-sim": ("protocol", forbids("sim")),
    "core-only-protocol-numpy-scipy": ("agent/core", core_forbidden),
    "runtime-not-commands-fleet-report-sim": ("agent/runtime", forbids(*RUNTIME_MAY_NOT)),
}


def violations(folder: str, forbidden: Callable[[str], bool]) -> list[str]:
    files = sorted((ROOT / folder).rglob("*.py"))
    assert files, f"no modules under {folder}/"
    out = []
    for path in files:
        rel = path.relative_to(ROOT)
        package = ".".join(rel.parts[:-1])  # of a module and of an __init__ alike
        for line, module in imported_modules(path.read_text(encoding="utf-8"), package):
            if forbidden(module):
                out.append(f"{rel}:{line} imports {module}")
    return out


def test_the_check_sees_every_form_of_import():
    src = (
        "import agent\nimport numpy, agent.core.coordination as c\n"
        "from agent.flightlog import log_path\n"
        "def f():\n    from agent import headless\n"
        "importlib.import_module('agent.report')\n"
        "from . import agentish\nfrom sim import agent_like\nimport agents\n"
        "from .. import commands\nfrom ..runtime.bus import Bus\n"
    )
    agent = forbids("agent")
    found = [m for _, m in sorted(imported_modules(src, "agent.core")) if agent(m)]
    assert found == [
        "agent", "agent.core.coordination", "agent.flightlog.log_path", "agent.headless",
        "agent.report", "agent.core.agentish", "agent.commands", "agent.runtime.bus.Bus",
    ]  # fmt: skip
    assert not forbids("agent.fleet")("agent.fleetx") and forbids("agent.fleet")("agent.fleet.a")


def test_the_core_rule_allows_only_the_stdlib_numpy_scipy_and_protocol():
    allowed = ["math", "collections.abc.Iterable", "numpy", "scipy.optimize.minimize",
               "protocol.mission.Mission", "agent.core.bezier"]  # fmt: skip
    refused = ["agent.runtime.guidance", "agent.flightlog", "sim.model", "mavsdk", "zenoh",
               "matplotlib.pyplot"]  # fmt: skip
    assert [m for m in allowed if core_forbidden(m)] == []
    assert [m for m in refused if core_forbidden(m)] == refused


@pytest.mark.parametrize("rule", sorted(RULES))
def test_layer_rule(rule):
    folder, forbidden = RULES[rule]
    offenders = violations(folder, forbidden)
    assert offenders == [], f"{rule}:\n" + "\n".join(offenders)
