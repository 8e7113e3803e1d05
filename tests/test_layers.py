"""Layers point one way: the simulator and the wire protocol never import the agent.

sim/ is the vehicle (what PX4 would be) and protocol/ the contract between processes; both
must stay usable without agent/, so the agent's packages can depend on them and not the
reverse. Checked by parsing every module (imports inside functions and `import_module("agent
…")` calls count too), without importing anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
FORBIDDEN = "agent"


def agent_imports(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import of `agent` or a submodule in `source`."""

    def bad(name: str | None) -> bool:
        return bool(name) and name.split(".")[0] == FORBIDDEN

    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if bad(a.name)]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and bad(node.module):
            found.append((node.lineno, node.module))
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None))
            in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and bad(node.args[0].value)
        ):
            found.append((node.lineno, node.args[0].value))
    return found


def test_the_check_sees_every_form_of_import():
    src = (
        "import agent\nimport numpy, agent.core.coordination as c\n"
        "from agent.flightlog import log_path\n"
        "def f():\n    from agent import headless\n"
        "importlib.import_module('agent.report')\n"
        "from . import agentish\nfrom sim import agent_like\nimport agents\n"
    )
    assert [m for _, m in agent_imports(src)] == [
        "agent", "agent.core.coordination", "agent.flightlog", "agent", "agent.report",
    ]  # fmt: skip


@pytest.mark.parametrize("package", ["sim", "protocol"])
def test_package_does_not_import_the_agent(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no modules under {package}/"
    offenders = [
        f"{path.relative_to(ROOT)}:{line} imports {module}"
        for path in files
        for line, module in agent_imports(path.read_text(encoding="utf-8"))
    ]
    assert offenders == [], "\n".join(offenders)
