"""The contract between cpf processes: messages, codec, key expressions, mission schema."""

from protocol.errors import ConfigError, CpfError, LinkLost, ProtocolError

__all__ = ["ConfigError", "CpfError", "LinkLost", "ProtocolError"]
