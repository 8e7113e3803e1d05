"""Helpers shared by the agent, bus and fleet tests."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


async def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Poll `predicate` on the loop until it holds; TimeoutError after `timeout_s`."""
    for _ in range(int(timeout_s / 0.02) + 1):
        if predicate():
            return
        await asyncio.sleep(0.02)
    raise TimeoutError(f"condition not met within {timeout_s} s")
