"""The asyncio runtime of one agent: vehicle link, bus, clock, log, state machine."""
