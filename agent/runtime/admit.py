"""Admission: the cheap checks a sample passes on the bus's receiving thread, before anything
is queued for the event loop, so a flood of junk costs the loop nothing.

A record is admitted when it is exactly one record of this mission (size, magic, mission id),
carries a valid HMAC tag (when there is a key; the tag is checked before any field is trusted),
is newer than the last admitted record of the same sender and kind (a replay of a captured
genuine record is dropped here too), and its key is within its rate bound (`RATE_PER_S`
admitted records per second and key, burst `BURST`: a key holder gone mad cannot flood the
loop either). Everything else is counted by reason (`drops`) and reported as it happens, at
most one report per reason per `REPORT_EVERY_S` with the counts since the last one, on the
event loop (`report(event, fields)`, e.g. the agent's event log).

The full checks (`protocol.wire.Receiver`: command freshness, neighbours, kinds per key) still
run on the loop; this is a pre-filter, never the only one. Thread-safe: Zenoh may call from
several threads at once.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import struct
import threading
import time
from collections.abc import Callable

from protocol.wire import BODY_BYTES, MAGIC, TAG_BYTES, TAGGED_BYTES, VERSION

RATE_PER_S = 500.0  # admitted records per second and key (an agent sends ≤ 50 events/s)
BURST = 100.0
MAX_KEYS = 1024  # distinct keys with a rate bucket (only admitted records make one)
REPORT_EVERY_S = 1.0
_HEAD = struct.Struct("<2sBBBHQQ")  # magic, version, kind, sender, flags, mission, seq

Report = Callable[[str, dict], None]
REASONS = ("size", "tag", "mission", "replay", "rate", "overflow", "keys")


class Admission:
    """The pre-queue gate of one receiver (module docstring); `admit` is called per sample."""

    def __init__(
        self,
        mission_id: int,
        key: bytes | None,
        *,
        report: Report | None = None,
        loop: asyncio.AbstractEventLoop | None = None,
        channel: str = "bus",
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.mission_id = mission_id
        self.key = key
        self.size = BODY_BYTES if key is None else TAGGED_BYTES
        self.report = report
        self.loop = loop
        self.channel = channel
        self.monotonic = monotonic
        self.admitted = 0
        self.drops: dict[str, int] = dict.fromkeys(REASONS, 0)
        self._lock = threading.Lock()
        self._last_seq: dict[tuple[int, int], int] = {}
        self._buckets: dict[str, tuple[float, float]] = {}  # key → (tokens, at)
        self._unreported: dict[str, int] = {}
        self._next_report: dict[str, float] = {}

    @property
    def dropped(self) -> int:
        return sum(self.drops.values())

    def admit(self, key: str, payload: bytes) -> bool:
        """Whether `payload` on `key` may be queued; a refusal is counted (and reported)."""
        if len(payload) != self.size:
            return self.drop("size")
        body = payload[:BODY_BYTES]
        if self.key is not None:
            tag = hmac.new(self.key, body, hashlib.sha256).digest()[:TAG_BYTES]
            if not hmac.compare_digest(tag, payload[BODY_BYTES:]):
                return self.drop("tag")
        magic, version, kind, sender, _flags, mid, seq = _HEAD.unpack_from(body)
        if magic != MAGIC or version != VERSION or mid != self.mission_id:
            return self.drop("mission")
        now = self.monotonic()
        with self._lock:
            stream = (sender, kind)
            last = self._last_seq.get(stream)
            if last is not None and seq <= last:
                return self._drop_locked("replay", now)
            bucket = self._buckets.get(key)
            if bucket is None and len(self._buckets) >= MAX_KEYS:
                return self._drop_locked("keys", now)
            tokens, at = bucket or (BURST, now)
            tokens = min(BURST, tokens + (now - at) * RATE_PER_S)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                return self._drop_locked("rate", now)
            self._buckets[key] = (tokens - 1.0, now)
            self._last_seq[stream] = seq
            self.admitted += 1
        return True

    def drop(self, reason: str) -> bool:
        """Count one drop for `reason` (any thread); False, for `return self.drop(...)`."""
        now = self.monotonic()
        with self._lock:
            return self._drop_locked(reason, now)

    def _drop_locked(self, reason: str, now: float) -> bool:
        self.drops[reason] += 1
        self._unreported[reason] = self._unreported.get(reason, 0) + 1
        if self.report is not None and now >= self._next_report.get(reason, 0.0):
            self._next_report[reason] = now + REPORT_EVERY_S
            count, self._unreported[reason] = self._unreported[reason], 0
            fields = {"channel": self.channel, "reason": reason, "count": count,
                      "total": self.drops[reason]}  # fmt: skip
            self._emit(fields)
        return False

    def _emit(self, fields: dict) -> None:
        report = self.report
        assert report is not None
        if self.loop is None:
            report("bus_dropped", fields)
            return
        try:
            self.loop.call_soon_threadsafe(report, "bus_dropped", fields)
        except RuntimeError:  # the loop is closed: the process is shutting down
            pass
