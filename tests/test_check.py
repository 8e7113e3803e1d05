"""`cpf check`: what the graph and the gains of a mission imply."""

import re
from pathlib import Path

from agent.cli import main

PAPER = Path(__file__).parents[1] / "configs" / "missions" / "paper.toml"


def test_paper_mission_spectrum_and_connectivity(capsys):
    assert main(["check", str(PAPER)]) == 0
    out = capsys.readouterr().out
    assert "strongly connected: yes" in out
    spectrum = re.search(r"Laplacian spectrum: (.*)", out).group(1).split(", ")
    assert spectrum[0] == "0" and len(spectrum) == 5
    rate = float(re.search(r"slowest disagreement rate: ([0-9.]+)", out).group(1))
    assert 0.0 < rate < 5.0


def test_chain_is_not_strongly_connected_and_bad_gains_are_flagged(tmp_path, capsys):
    text = PAPER.read_text()
    text = re.sub(r"edges = \[.*\]", "edges = [[2, 1], [3, 2], [4, 3], [5, 4]]", text)
    text = text.replace("b = 4.82", "b = 0.5").replace("eta = 12.0", "eta = 0.5")
    path = tmp_path / "weak.toml"
    path.write_text(text)
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "strongly connected: no; spanning-tree roots: [1]" in out
    warnings = [line for line in out.splitlines() if line.startswith("warning: ")]
    assert any("under-damped" in w for w in warnings)
    assert any("stability bound" in w for w in warnings)
    assert any("eta" in w for w in warnings)
