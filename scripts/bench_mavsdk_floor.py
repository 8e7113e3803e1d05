"""MAVSDK's own CPU floor, per thread, under what one agent must do on the wire.

Measured the way `scripts/bench-agent` measures the agent (`bench_agent.thread_cpu_s`, the
same thread groups, `bench_agent.thread_groups`).

For each mode, starts the bundled simulator with the same vehicle bench-agent flies and one
minimal MAVSDK client (this file, `--client MODE`), which connects as the agent does
(`udpin://` on the port the simulator sends to, MAVSDK 4.1's asyncio `Mavsdk`, companion
computer, system id 245, MAVSDK's log routed away from stdout) and then, by mode:

- `connect`: asks the agent's stream rates (LOCAL_POSITION_NED at the rate the agent asks:
  25 Hz at the paper mission's 50 Hz, `agent.runtime.link.position_rate_hz`; the agent's
  `STOPPED_STREAMS` stopped, `request_stream_rates`), then destroys the Telemetry plugin:
  the same MAVLink arrives and MAVSDK parses it, nothing is subscribed, no plugin is alive;
- `telemetry`: Action, Offboard and Telemetry plugins as the agent makes them, the agent's
  subscriptions (position-velocity NED through the agent's own cheap trampoline, home,
  health, landed state, armed, flight mode, connection) and stream rates; each callback only
  stores its value; the vehicle stays on the ground, disarmed, no setpoint;
- `full` (what `scripts/bench-agent --floor` measures): `telemetry`, then arm, take off,
  enter OFFBOARD as the agent does (a second of hold-here setpoints at 20 Hz first) and send
  the agent's setpoint call (`set_position_velocity_acceleration_ned`, one C call,
  `mavsdk_offboard.setpoint_call`) at the mission's control rate (50 Hz; `--rate-hz`) from
  the asyncio loop on the agent's own ticker (`Ticker` on timer callbacks), flying a straight
  line north at 0.5 m/s at constant height.

In `connect` and `telemetry` the client receives the same datagrams (strace, when the
position was asked at the control rate: about 63 a second at 50 Hz: LOCAL_POSITION_NED 50,
SYS_STATUS 5, EXTENDED_SYS_STATE 5, HEARTBEAT and MISSION_CURRENT 1, HOME_POSITION and
BATTERY_STATUS 0.5), so their difference is the cost of the subscriptions' callbacks, and
`connect` is what parsing that traffic costs MAVSDK.

What the floor omits, by design (the project's part): the coordination law, the estimators,
Zenoh and its authenticated messages, the flight log and event log, the agent's telemetry
snapshot (`VehicleState` replaced per sample), its safety checks per tick, the watchdog
thread, and the preflight parameter reads (done before the measured window in the agent).

The measured window starts `SETTLE_S` after the client says it is in its steady state and
lasts `--window-s` (default 20 s, about the agent's coordinating window on the paper
mission). The client counts position samples and setpoints at the window's two ends
(SIGUSR1), so the printed rates are what crossed the wire in the window.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_agent import bench_vehicle, cpu_s, thread_cpu_s, thread_groups, thread_split

from agent.fleet import Processes, start_sim
from agent.netutil import free_udp_block
from agent.supervise import tail
from protocol.mission import load_mission

MODES = ("connect", "telemetry", "full")
SETTLE_S = 2.0
TAKEOFF_M = 5.0
LINE_M_S = 0.5
SELF = Path(__file__).resolve()


# --- the client (a process of its own, so that its CPU is its own) ---------------------------


class Floor:
    """The minimal MAVSDK client of one mode; every MAVSDK call that waits for an answer runs
    in a thread (as the agent's command threads do), never on the loop."""

    def __init__(self, url: str, mode: str, rate_hz: float) -> None:
        from agent.runtime.link import position_rate_hz

        self.url, self.mode, self.rate_hz = url, mode, rate_hz
        self.position_hz = position_rate_hz(rate_hz)  # what the agent asks at this rate
        self.ned: tuple[float, ...] | None = None  # the newest position-velocity sample
        self.samples = 0
        self.setpoints = 0
        self.values: dict[str, Any] = {}  # the other subscriptions' newest values
        self._named = False

    def on_ned(self, pn: float, pe: float, pd: float, vn: float, ve: float, vd: float) -> None:
        if not self._named:  # as the agent does on MAVSDK's callback thread
            from agent.runtime.threads import keep_thread_state, name_os_thread

            self._named = True
            name_os_thread("mavsdk-callback")
            keep_thread_state()
        self.ned = (pn, pe, pd, vn, ve, vd)
        self.samples += 1

    def _on_position_velocity(self, sample: Any, _ud: Any) -> None:
        """The binding's public subscription (a binding without the internals the fast path
        reads), fed to `on_ned` as the agent's TelemetryFeed feeds its own."""
        p, v = sample.position, sample.velocity
        self.on_ned(p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)

    def _store(self, name: str) -> Any:
        def callback(value: Any, _ud: Any) -> None:
            self.values[name] = value

        return callback

    async def connect(self) -> None:
        from mavsdk.asyncio import Configuration, Mavsdk
        from mavsdk.component_type import ComponentType

        from agent.runtime.mavsdk_telemetry import route_mavsdk_log

        route_mavsdk_log(None)  # the agent routes it to its logger; nothing printed either way
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        config.system_id = 245
        self.mavsdk = Mavsdk(config)
        await self.mavsdk.add_any_connection(self.url)
        system = await self.mavsdk.first_autopilot(timeout_s=30.0)
        if system is None:
            raise SystemExit(f"no autopilot on {self.url}")
        self.system = system._system
        await asyncio.to_thread(self._attach)

    def _attach(self) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        from agent.runtime.mavsdk_offboard import setpoint_call
        from agent.runtime.mavsdk_telemetry import request_stream_rates, subscribe_position_velocity

        if self.mode != "connect":
            self.action, self.offboard = Action(self.system), Offboard(self.system)
            self.send = setpoint_call(self.offboard)
        tel = Telemetry(self.system)
        if self.mode != "connect":
            subscribe_position_velocity(tel, self.on_ned, self._on_position_velocity)
            for name in ("home", "health", "landed_state", "armed", "flight_mode"):
                getattr(tel, f"subscribe_{name}")(self._store(name))
            self.system.subscribe_is_connected(self._store("connected"))
        self.rates = request_stream_rates(tel, self.position_hz)
        if self.mode == "connect":
            tel.destroy()
        self.telemetry = tel

    async def until(self, what: str, predicate: Any, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise SystemExit(f"floor client: {what} not within {timeout_s:g} s")
            await asyncio.sleep(0.1)

    def healthy(self) -> bool:
        h = self.values.get("health")
        return bool(h and h.is_local_position_ok and h.is_global_position_ok
                    and h.is_home_position_ok and self.ned is not None)  # fmt: skip

    async def fly(self) -> None:
        """Arm, take off, OFFBOARD; returns once the straight line has begun."""
        from agent.runtime.vehicle import OFFBOARD_PRIME_PERIOD_S, OFFBOARD_PRIME_SETPOINTS

        await self.until("healthy", self.healthy)
        deadline = time.monotonic() + 30.0
        while True:
            try:
                await asyncio.to_thread(self.action.arm)
                break
            except Exception:  # not armable yet: the agent's pre-flight waits for this too
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.5)
        await asyncio.to_thread(self.action.set_takeoff_altitude, TAKEOFF_M)
        await asyncio.to_thread(self.action.takeoff)
        await self.until("takeoff", lambda: self.ned is not None
                         and -self.ned[2] > TAKEOFF_M - 0.5)  # fmt: skip
        assert self.ned is not None
        hold = self.ned[:3]
        for _ in range(OFFBOARD_PRIME_SETPOINTS):
            self.send(*hold, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            self.setpoints += 1
            await asyncio.sleep(OFFBOARD_PRIME_PERIOD_S)
        await asyncio.to_thread(self.offboard.start)

    async def line(self, stop: asyncio.Event) -> None:
        """The setpoint at the control rate, on the agent's ticker, until `stop`; then stop
        OFFBOARD."""
        from agent.runtime.clock import Ticker, WallClock

        assert self.ned is not None
        pn, pe, pd = self.ned[:3]
        ticker = Ticker(WallClock(), 1.0 / self.rate_hz, time.monotonic())
        t0 = ticker.origin

        def tick(now: float) -> bool | None:
            self.send(pn + LINE_M_S * (now - t0), pe, pd, LINE_M_S, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            self.setpoints += 1
            return True if stop.is_set() else None

        await ticker.run(tick)
        self.late_ticks = ticker.late_ticks
        await asyncio.to_thread(self.offboard.stop)

    async def land(self) -> None:
        await asyncio.to_thread(self.action.land)
        await self.until("landed and disarmed", lambda: self.values.get("armed") is False, 40.0)


def mark(floor: Floor) -> None:
    print(json.dumps({"mark": {"t": time.monotonic(), "samples": floor.samples,
                               "setpoints": floor.setpoints}}), flush=True)  # fmt: skip


async def client(url: str, mode: str, rate_hz: float) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    floor = Floor(url, mode, rate_hz)
    loop.add_signal_handler(signal.SIGUSR1, mark, floor)
    await floor.connect()
    if mode == "full":
        await floor.fly()
        flying = asyncio.create_task(floor.line(stop), name="line")
    else:
        if mode == "telemetry":
            await floor.until("healthy", floor.healthy)
        flying = None
    print(json.dumps({"ready": "floor", "mode": mode, "rates": floor.rates}), flush=True)
    await stop.wait()
    if flying is not None:
        await flying
        await floor.land()
    await asyncio.to_thread(floor.mavsdk.destroy)
    print(json.dumps({"floor_done": {"late_ticks": getattr(floor, "late_ticks", 0)}}), flush=True)
    return 0


# --- the measurement -------------------------------------------------------------------------


def marks(log: Path) -> list[dict]:
    out = []
    for line in log.read_text(errors="replace").splitlines():
        if line.startswith('{"mark"'):
            out.append(json.loads(line)["mark"])
    return out


async def measure(
    mission_path: Path, vid: int, mode: str, window_s: float, out: Path, rate_hz: float
) -> dict:
    """One mode's window at control rate `rate_hz`: the client's CPU per thread group
    (`bench_agent.thread_groups`) and what crossed the wire (position samples and setpoints
    per second)."""
    mission = load_mission(mission_path)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    procs = Processes(out / "logs")
    try:
        _, base = await start_sim(procs, mission, out / "fleet.toml", free_udp_block(1), 0, (vid,))
        argv = [sys.executable, str(SELF), "--client", mode,
                "--url", f"udpin://127.0.0.1:{base}", "--rate-hz", str(rate_hz)]  # fmt: skip
        # an "agent-" name: stopped first, while the simulator still runs (it lands)
        child = await procs.start_ready("agent-floor", argv, ready="floor", timeout_s=120.0)
        # refusals as the agent gets them (the simulator has no IMU, odometry or altitude
        # stream to stop); the agent logs them as a warning and flies on
        refused = sorted(k for k, v in (child.ready or {}).get("rates", {}).items() if v != "ok")
        pid = child.proc.pid
        await asyncio.sleep(SETTLE_S)
        os.kill(pid, signal.SIGUSR1)
        threads0, cpu0, wall0 = thread_cpu_s(pid), cpu_s(pid), time.monotonic()
        load0 = os.getloadavg()[0]
        await asyncio.sleep(window_s)
        threads1, cpu1, wall1 = thread_cpu_s(pid), cpu_s(pid), time.monotonic()
        os.kill(pid, signal.SIGUSR1)
        load1 = os.getloadavg()[0]
        await asyncio.sleep(0.2)  # the second mark reaches the log
        if child.proc.poll() is not None:
            raise SystemExit(f"floor client exited early:\n{tail(child.log_path, 15)}")
        procs.stop_all(agent_timeout_s=60)
        text = child.log_path.read_text(errors="replace")
        if child.proc.returncode != 0 or "floor_done" not in text:
            raise SystemExit(f"floor client did not finish cleanly:\n{tail(child.log_path, 15)}")
    finally:
        procs.stop_all(agent_timeout_s=60)
    m0, m1 = marks(child.log_path)[:2]
    span = m1["t"] - m0["t"]
    wall = wall1 - wall0
    return {
        "mode": mode,
        "rate_hz": rate_hz,
        "wall_s": wall,
        "cpu_s": cpu1 - cpu0,
        "groups_pct": thread_groups(thread_split(pid, threads0, threads1), wall),
        "position_hz": (m1["samples"] - m0["samples"]) / span,
        "setpoint_hz": (m1["setpoints"] - m0["setpoints"]) / span,
        "load": (load0, load1),
        "refused": refused,
    }


def describe(r: dict) -> str:
    g = r["groups_pct"]
    pct = 100.0 * r["cpu_s"] / r["wall_s"]
    connect = r["mode"] == "connect"
    position = "n/a (nothing subscribed)" if connect else f"{r['position_hz']:.1f} /s"
    return (
        f"MAVSDK floor [{r['mode']}, {r['rate_hz']:g} Hz]: {pct:.2f} % of one core "
        f"({r['cpu_s']:.2f} s CPU over {r['wall_s']:.1f} s) = main {g[0]:.2f} + MAVSDK "
        f"{g[1]:.2f} + callback {g[2]:.2f} + other {g[3]:.2f}; wire: position {position}"
        f" in, setpoints {r['setpoint_hz']:.1f} /s out; load "
        f"{r['load'][0]:.2f} / {r['load'][1]:.2f}"
    )


async def measure_all(
    mission_path: Path, vid: int, modes: list[str], window_s: float, rate_hz: float | None = None
) -> list:
    """Each mode in turn, each with a simulator of its own; `rate_hz`: the mission's."""
    rate = load_mission(mission_path).rate_hz if rate_hz is None else rate_hz
    results = []
    for mode in modes:
        with tempfile.TemporaryDirectory(prefix=f"cpf-bench-floor-{mode}-") as tmp:
            results.append(await measure(mission_path, vid, mode, window_s, Path(tmp), rate))
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=Path("configs/missions/paper.toml"))
    ap.add_argument("--vehicle", type=int, help="default: bench-agent's choice")
    ap.add_argument("--mode", choices=MODES, action="append",
                    help=f"one of {', '.join(MODES)}; repeatable (default: all three)")  # fmt: skip
    ap.add_argument("--window-s", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float,
                    help="control rate (default: the mission's); position asked as the agent "
                         "asks it at that rate (agent.runtime.link.position_rate_hz)")  # fmt: skip
    ap.add_argument("--client", choices=MODES, help=argparse.SUPPRESS)
    ap.add_argument("--url", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        return asyncio.run(client(args.url, args.client, args.rate_hz))
    mission = load_mission(args.mission)
    vid = args.vehicle or bench_vehicle(mission)
    if args.rate_hz is not None and not args.rate_hz > 0:
        raise SystemExit("--rate-hz must be positive")
    for r in asyncio.run(measure_all(args.mission.resolve(), vid, args.mode or list(MODES),
                                     args.window_s, args.rate_hz)):  # fmt: skip
        print(describe(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
