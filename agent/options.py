"""Command-line options whose names changed: the new name in the help, the old spellings still
accepted so no user's script breaks, each use of one saying so in one line on stderr.

    add_renamed(parser, "--start-in-s", "--start-in", type=float, default=3.0, help="...")

adds `--start-in-s` as usual and `--start-in` (hidden from --help, same dest) that stores into
the same attribute after a `cpf fleet: warning: --start-in is deprecated; use --start-in-s`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


class _Deprecated(argparse.Action):
    """Store like the new option's action, after one warning line naming the new spelling."""

    def __init__(self, option_strings, dest, new: str = "", **kwargs) -> None:
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(
            f"{parser.prog}: warning: {option_string} is deprecated; use {self.new}",
            file=sys.stderr,
            flush=True,
        )
        setattr(namespace, self.dest, values)


def add_renamed(
    parser: argparse.ArgumentParser | Any, new: str, *old: str, **kwargs: Any
) -> argparse.Action:
    """`new` with `kwargs` (a store option taking one value), and `old` as deprecated aliases.
    `parser` may be an argument group."""
    action = parser.add_argument(new, **kwargs)
    if old:
        same = {k: kwargs[k] for k in ("type", "choices", "metavar") if k in kwargs}
        parser.add_argument(
            *old,
            dest=action.dest,
            **same,
            default=argparse.SUPPRESS,  # the new option's default stands
            action=_Deprecated,
            new=new,
            help=argparse.SUPPRESS,
        )
    return action
