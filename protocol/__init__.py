"""The contract between cpf processes: messages, codec, key expressions, mission schema.

Other tools can speak to a cpf fleet with three names::

    protocol.encode(message, key=None) -> bytes
    protocol.decode(data, key=None) -> protocol.Message   # raises protocol.ProtocolError
"""

from protocol.errors import ConfigError, CpfError, LinkLost, ProtocolError
from protocol.wire import Kind, Message, Receiver, Sender, decode, encode, mission_id

__all__ = [
    "ConfigError",
    "CpfError",
    "Kind",
    "LinkLost",
    "Message",
    "ProtocolError",
    "Receiver",
    "Sender",
    "decode",
    "encode",
    "mission_id",
]
