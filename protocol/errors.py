"""The small error set of cpf. Each also subclasses the built-in a caller would expect.

Messages say what to fix, in one line, naming the file and key where there is one.
"""


class CpfError(Exception):
    """Base of every error cpf raises on purpose."""


class ConfigError(CpfError, ValueError):
    """A mission, fleet or agent file (or a command-line value) is wrong."""


class ProtocolError(CpfError, ValueError):
    """A datagram or bus message could not be decoded or authenticated."""


class LinkLost(CpfError, ConnectionError):
    """The vehicle link or the bus stopped answering."""
