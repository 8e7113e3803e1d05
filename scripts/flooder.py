"""A hostile client for flood tests: joins a Zenoh router and publishes junk at a fixed rate.

Round-robin over the mission's real keys (every vehicle's state and status, the command key),
and a `--junk-share` of the records over `--junk-keys` distinct made-up keys under the mission
(`cpf/<m>/junk<k>/state`), so per-key coalescing and exact subscriptions are both exercised.
Each record is 59 bytes (the size of a tagged record) of seeded random bytes behind the real
magic, version and mission id, so only the tag tells it from a genuine one; with
`--replay-key-hex`, a genuine record signed once with that key is replayed (a captured record)
on the first vehicle's state key, every other time that key is flooded.

Prints one JSON line when done: {"published": N, "seconds": S, "rate": N/S}.
Usage: python scripts/flooder.py --connect tcp/127.0.0.1:PORT --mission-id HEX --vehicles 1,2
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import time

import numpy as np

from agent.runtime.bus import ZenohSettings, open_session
from protocol import keys
from protocol.wire import MAGIC, VERSION, Kind, Sender


def records(mid: int, count: int, seed: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    head = struct.pack("<2sBBBHQ", MAGIC, VERSION, int(Kind.ABORT), 0, 0, mid)
    return [head + rng.bytes(59 - len(head)) for _ in range(count)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--mission-id", required=True, help="16 hex digits")
    ap.add_argument("--vehicles", required=True, help="comma-separated vehicle ids")
    ap.add_argument("--rate", type=float, default=20_000.0, help="records per second")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--junk-keys", type=int, default=500)
    ap.add_argument("--junk-share", type=float, default=0.2, help="share on the made-up keys")
    ap.add_argument("--replay-key-hex", help="also replay one genuine record signed with this")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    mid = int(args.mission_id, 16)
    vids = [int(v) for v in args.vehicles.split(",")]
    names = [keys.state(mid, v) for v in vids] + [keys.status(mid, v) for v in vids]
    names += [keys.cmd(mid)]
    made_up = [f"{keys.ROOT}/{keys.mission_segment(mid)}/junk{k}/state"
               for k in range(args.junk_keys)]  # fmt: skip
    session = open_session(ZenohSettings(mode="client", connect=(args.connect,)))
    real = [session.declare_publisher(name) for name in names]
    fake = [session.declare_publisher(name) for name in made_up]
    every = max(1, round(1.0 / args.junk_share)) if args.junk_share > 0 and fake else 0
    junk = records(mid, 256, args.seed)
    replay = None
    if args.replay_key_hex:
        replay = Sender(mid, vids[0], key=bytes.fromhex(args.replay_key_hex)).encode(
            Kind.EVENT, 0.0, 0.0, 1.0
        )
    sent = on_real = 0
    batch = max(1, int(args.rate / 100))
    t0 = time.monotonic()
    next_s = t0
    try:
        while time.monotonic() - t0 < args.seconds:
            for _ in range(batch):
                data = junk[sent % 256]
                if every and sent % every == 0:
                    pub = fake[(sent // every) % len(fake)]
                else:
                    pub = real[on_real % len(real)]
                    if replay is not None and on_real % (2 * len(real)) == 0:
                        data = replay
                    on_real += 1
                pub.put(data)
                sent += 1
            next_s += 0.01
            time.sleep(max(0.0, next_s - time.monotonic()))
    finally:
        elapsed = time.monotonic() - t0
        for pub in (*real, *fake):
            pub.undeclare()
        session.close()
    print(json.dumps({"published": sent, "seconds": round(elapsed, 3),
                      "rate": round(sent / elapsed)}))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
