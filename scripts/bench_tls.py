"""What TLS costs on loopback: making the certificates, opening a client session to a `cpf
router`, and the latency of one 59-byte record from one client through the router to another,
over plain TCP and over mutual TLS. Prints the figures (median and 99th percentile)."""

from __future__ import annotations

import argparse
import asyncio
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agent.commands.certs import make_certificates
from agent.netutil import free_tcp_port
from agent.runtime.bus import ZenohBus, ZenohSettings, open_session

CPF = [sys.executable, "-m", "agent.cli"]


def router(endpoint: str, tls_argv: list[str]) -> subprocess.Popen:
    argv = [*CPF, "router", "--listen", endpoint, *tls_argv]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert "listening" in proc.stdout.readline()
    return proc


async def latencies(settings: ZenohSettings, samples: int) -> list[float]:
    a, b = ZenohBus(settings), ZenohBus(settings)
    sent: dict[bytes, float] = {}
    got: list[float] = []

    def on_sample(key: str, payload: bytes) -> None:
        t0 = sent.get(payload[:8])
        if t0 is not None:
            got.append(time.perf_counter() - t0)

    b.subscribe("bench/**", on_sample)
    try:
        for i in range(samples + 20):  # the first 20 warm the route up and are not counted
            payload = i.to_bytes(8, "little") + bytes(51)
            if i >= 20:
                sent[payload[:8]] = time.perf_counter()
            a.publish("bench/1/state", payload)
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)
    finally:
        b.close()
        a.close()
    return got


def figures(name: str, values_s: list[float]) -> str:
    ms = sorted(v * 1e3 for v in values_s)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
    return f"{name}: median {statistics.median(ms):.2f} ms, p99 {p99:.2f} ms (n={len(ms)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--vehicles", type=int, default=5)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--opens", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="cpf-bench-tls-") as tmp:
        t0 = time.perf_counter()
        certs = make_certificates(Path(tmp), tuple(range(1, args.vehicles + 1)))
        made_s = time.perf_counter() - t0
        print(f"cpf certs init, CA + router + {args.vehicles} vehicles + operator: {made_s:.2f} s")
        for kind in ("tcp", "tls"):
            endpoint = f"{kind}/127.0.0.1:{free_tcp_port()}"
            tls = certs.tls("operator") if kind == "tls" else None
            proc = router(endpoint, certs.argv("router") if kind == "tls" else [])
            try:
                settings = ZenohSettings(mode="client", connect=(endpoint,), tls=tls)
                opens = []
                for _ in range(args.opens):
                    t0 = time.perf_counter()
                    open_session(settings).close()
                    opens.append(time.perf_counter() - t0)
                print(figures(f"{kind}: open a client session", opens))
                lat = asyncio.run(latencies(settings, args.samples))
                print(figures(f"{kind}: one record via the router", lat))
            finally:
                proc.terminate()
                proc.wait(10)


if __name__ == "__main__":
    main()
