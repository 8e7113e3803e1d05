"""`cpf keygen FILE`: a fresh pre-shared mission key (see `agent.commands.certs`)."""

from __future__ import annotations

from agent.commands.certs import configure_keygen as configure
from agent.commands.certs import run_keygen as run

__all__ = ["configure", "run"]
