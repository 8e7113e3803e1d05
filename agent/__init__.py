"""The per-vehicle agent: pure coordination core in `agent.core`, asyncio runtime beside it."""
