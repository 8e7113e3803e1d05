"""The whole simulated fleet in one single-threaded asyncio process.

Physics runs at a fixed step (default 1/250 s of simulation time); seeded gusts change every
GUST_STEP_S of simulation time inside that step loop, so a seed gives one flight however the
wall clock slices it. The loop wakes every
`tick_s` of wall time, reads the datagrams that have come in since the last tick, steps every
vehicle until simulation time catches up with `speed × wall time` (skipping ahead, and
counting it, if the CPU falls behind), then sends the telemetry that is due.

Datagrams are read at the tick, not as they come: simulation time moves only in the tick, so
a datagram read as it came (between two ticks) was stamped with the same time and acted from
the same physics step as it is now, but each cost the process a wake-up of its own (0.1-0.2
ms of CPU on the machine measured), and a fleet's agents send 50-70 a second each at
unrelated phases. A reply (COMMAND_ACK, PARAM_VALUE, ...) now leaves 0 to `tick_s` after its
request (PX4 answered an arm in 3 ms: px4-reference summary.json, arm_call_to_ack_s).

Faults (from the fleet file or the control channel) act on one vehicle:
push (external force), gust (extra wind), link_outage (both links silent both ways),
motor_failure (one rotor, or all four with motor = 0), gps_noise (reported position only).
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import random
import selectors
import socket
from dataclasses import dataclass, replace
from typing import TextIO

from protocol.errors import ConfigError
from protocol.frames import Geodetic
from protocol.validate import Problems
from sim.config import Fault, FleetConfig, parse_fault
from sim.link import (
    GCS_DEFAULT_HZ,
    GCS_RATES_HZ,
    OFFBOARD_DEFAULT_HZ,
    OFFBOARD_RATES_HZ,
    Endpoint,
    Link,
)
from sim.model import Vec3
from sim.vehicle import Vehicle

GUST_STEP_S = 0.05  # gusts are redrawn on this simulation-time grid


@dataclass
class _Active:
    fault: Fault
    until_s: float


class Fleet:
    """Vehicles, their endpoints, the fault schedule, and the loop that runs them."""

    def __init__(
        self,
        cfg: FleetConfig,
        speed: float = 1.0,
        tick_s: float = 0.01,
        log: TextIO | None = None,
        log_rate_hz: float = 50.0,
    ) -> None:
        self.cfg = cfg
        self.speed = speed
        self.tick_s = tick_s
        self.dt = 1.0 / cfg.physics_rate_hz
        self.t_s = 0.0
        self.steps = 0
        self.overruns = 0
        self.endpoints: list[Endpoint] = []
        self._owned: list[socket.socket] = []  # closed by close(), even if __init__ fails
        self.control_sock: socket.socket | None = None
        self._socks: list[tuple[socket.socket, Endpoint, Link]] = []
        for k, spec in enumerate(cfg.vehicles):
            vehicle = Vehicle(spec.sysid, yaw_rad=math.radians(spec.yaw_deg),
                              airframe=cfg.airframe_of(spec))  # fmt: skip
            off_local, gcs_local = (
                0 if base is None else base + k
                for base in (cfg.offboard_local_base_port, cfg.gcs_local_base_port)
            )
            dest = cfg.send_to or cfg.bind  # until a client speaks valid MAVLink (then: it)
            links = [
                Link("offboard", self._socket(off_local),
                     (dest, cfg.offboard_base_port + k), dict(OFFBOARD_RATES_HZ),
                     defaults_hz=dict(OFFBOARD_DEFAULT_HZ)),
                Link("gcs", self._socket(gcs_local), (dest, cfg.gcs_port),
                     dict(GCS_RATES_HZ), defaults_hz=dict(GCS_DEFAULT_HZ)),
            ]  # fmt: skip
            ep = Endpoint(vehicle, spec.home, links, cfg.seed)
            self.endpoints.append(ep)
            self._socks += [(link.sock, ep, link) for link in links]
        self._by_sysid = {ep.vehicle.sysid: ep for ep in self.endpoints}
        self._pending = sorted(cfg.faults, key=lambda f: f.t_s)
        self._active: list[_Active] = []
        self._rng = random.Random(cfg.seed)
        self._gust = {ep.vehicle.sysid: (0.0, 0.0, 0.0) for ep in self.endpoints}
        self._gust_every = max(1, round(GUST_STEP_S / self.dt))  # physics steps
        # (vehicle, wind, force) in the endpoints' order (`_vehicle_airs`); None: work out again
        self._air: list[tuple[Vehicle, Vec3, Vec3]] | None = None
        self._log = csv.writer(log) if log is not None else None
        self._log_period = 1.0 / log_rate_hz
        self._log_next = 0.0
        if self._log is not None:
            self._log.writerow(
                ["t_s", "sysid", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s",
                 "roll_deg", "pitch_deg", "yaw_deg", "armed", "mode", "landed_state",
                 "lat_deg", "lon_deg", "alt_m"]
            )  # fmt: skip
        self.control_errors = 0

    def _socket(self, port: int) -> socket.socket:
        """A non-blocking UDP socket bound on `port` of the bind address (0: ephemeral)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind((self.cfg.bind, port))
        except OSError:
            sock.close()
            self.close()
            raise
        self._owned.append(sock)
        return sock

    def endpoint(self, sysid: int) -> Endpoint:
        return self._by_sysid[sysid]

    # --- faults -----------------------------------------------------------------------

    def inject(self, fault: Fault) -> None:
        """Start a fault now (its t_s is ignored)."""
        ep = self._by_sysid[fault.sysid]
        until = self.t_s + fault.duration_s
        if fault.kind == "link_outage":
            ep.outage_until_s = max(ep.outage_until_s, until)
        elif fault.kind == "motor_failure":
            ep.vehicle.fail_motor(fault.motor)
        elif fault.kind == "gps_noise":
            ep.gps_noise_m = fault.sigma_m
        self._active.append(_Active(fault, until))
        self._air = None
        ep.counters[f"fault_{fault.kind}"] += 1

    def _faults_now(self) -> None:
        while self._pending and self._pending[0].t_s <= self.t_s:
            self.inject(self._pending.pop(0))
        if not self._active or all(self.t_s < a.until_s for a in self._active):
            return  # (no generator made a step when no fault acts)
        still = []
        for a in self._active:
            if self.t_s < a.until_s:
                still.append(a)
            elif a.fault.kind == "gps_noise":
                self._by_sysid[a.fault.sysid].gps_noise_m = 0.0
        self._active, self._air = still, None

    def _airs(self) -> dict[int, tuple[Vec3, Vec3]]:
        """(wind, external force) on each vehicle: the steady wind, its gust, its gust and
        push faults."""
        sn, se, sd = self.cfg.wind.steady_ned_m_s
        out = {}
        for sysid, (gn, ge, gd) in self._gust.items():
            wind: Vec3 = (sn + gn, se + ge, sd + gd)
            force: Vec3 = (0.0, 0.0, 0.0)
            for a in self._active:
                if a.fault.sysid != sysid:
                    continue
                if a.fault.kind == "push":
                    fn, fe, fd = a.fault.force_ned_n
                    force = (force[0] + fn, force[1] + fe, force[2] + fd)
                elif a.fault.kind == "gust":
                    wn, we, wd = a.fault.wind_ned_m_s
                    wind = (wind[0] + wn, wind[1] + we, wind[2] + wd)
            out[sysid] = (wind, force)
        return out

    def _vehicle_airs(self) -> list[tuple[Vehicle, Vec3, Vec3]]:
        """(vehicle, wind, external force) in the endpoints' order. The wind and pushes change
        only with the gusts (every GUST_STEP_S) and the faults, so they are worked out then
        (`_air`, None when they changed), not in every step."""
        if self._air is None:
            air = self._airs()
            self._air = [(ep.vehicle, *air[ep.vehicle.sysid]) for ep in self.endpoints]
        return self._air

    def _update_gusts(self, dt: float) -> None:
        w = self.cfg.wind
        if w.gust_sigma_m_s <= 0.0:
            return
        a = math.exp(-dt / w.gust_tau_s)
        b = w.gust_sigma_m_s * math.sqrt(1.0 - a * a)
        g = self._rng.gauss
        for sysid, (x, y, z) in self._gust.items():
            gx, gy, gz = g(0.0, 1.0), g(0.0, 1.0), g(0.0, 1.0)
            self._gust[sysid] = (a * x + b * gx, a * y + b * gy, a * z + 0.3 * b * gz)
        self._air = None

    # --- running ----------------------------------------------------------------------

    def advance(self, until_s: float) -> None:
        """Step every vehicle until simulation time reaches `until_s` (no I/O but logging).
        Depends only on the seed and the simulation time reached, not on how it is sliced."""
        dt = self.dt
        while self.t_s + dt <= until_s + 1e-12:
            if self.steps % self._gust_every == 0:
                self._update_gusts(self._gust_every * dt)
            if self._pending or self._active:
                self._faults_now()
            t_s = self.t_s
            for vehicle, wind, force in self._vehicle_airs():
                # the vehicle's Env with this step's wind and pushes: the one it has, unless
                # they changed (no new Env per vehicle per step)
                env = vehicle.env
                if env.wind_ned_m_s is not wind or env.force_ned_n is not force:
                    env = replace(env, wind_ned_m_s=wind, force_ned_n=force)
                vehicle.tick(t_s, dt, env)
            self.t_s += dt
            self.steps += 1
            if self._log is not None and self.t_s >= self._log_next:
                self._log_next += self._log_period
                self._write_log()

    def _write_log(self) -> None:
        assert self._log is not None
        for ep in self.endpoints:
            v = ep.vehicle
            s = v.state
            saved, ep.gps_noise_m = ep.gps_noise_m, 0.0
            noise, ep._noise = ep._noise, (0.0, 0.0, 0.0)
            g = ep.geodetic()
            ep.gps_noise_m, ep._noise = saved, noise
            r, p, y = (math.degrees(a) for a in s.euler_rad())
            self._log.writerow(
                [f"{self.t_s:.3f}", v.sysid, *(f"{c:.4f}" for c in s.pos_ned_m),
                 *(f"{c:.4f}" for c in s.vel_ned_m_s), f"{r:.2f}", f"{p:.2f}", f"{y:.2f}",
                 int(v.armed), v.mode.name, v.landed_state, f"{g.lat_deg:.8f}",
                 f"{g.lon_deg:.8f}", f"{g.alt_m:.3f}"]
            )  # fmt: skip

    def send_due(self) -> None:
        for ep in self.endpoints:
            ep.send_due(self.t_s)

    def _on_readable(self, sock: socket.socket, ep: Endpoint, link: Link) -> None:
        """At most 64 datagrams a tick from one socket: a flood cannot hold up the tick (the
        kernel drops what does not fit in the socket's buffer, as it would for PX4)."""
        for _ in range(64):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                ep.counters["rx_errors"] += 1
                return
            ep.receive(link, data, addr, self.t_s)

    def stats(self) -> dict:
        return {
            "t_s": round(self.t_s, 3),
            "steps": self.steps,
            "overruns": self.overruns,
            "control_errors": self.control_errors,
            "vehicles": {
                str(ep.vehicle.sysid): dict(ep.counters) | {
                    "armed": ep.vehicle.armed,
                    "mode": ep.vehicle.mode.name,
                    "pos_ned_m": [round(c, 3) for c in ep.vehicle.state.pos_ned_m],
                    "vel_ned_m_s": [round(c, 3) for c in ep.vehicle.state.vel_ned_m_s],
                }
                for ep in self.endpoints
            },
        }

    def _on_control(self) -> None:
        """Answer each datagram on the control channel with one JSON datagram."""
        assert self.control_sock is not None
        while True:
            try:
                data, addr = self.control_sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, OSError):
                return
            try:
                self.control_sock.sendto(json.dumps(self.control_reply(data)).encode(), addr)
            except OSError:
                pass

    def control_reply(self, data: bytes) -> dict:
        """One control request → its reply; never raises. Requests are JSON objects:
        {"cmd": "stats"}, or {"cmd": "fault", "kind": ..., "vehicle": id, ...} with the fields
        of a fleet file's [[faults]] except t_s (it starts now). A bad request gets
        {"ok": false, "error": "..."} and is counted in control_errors."""
        try:
            try:
                req = json.loads(data.decode("utf-8"))
            except ValueError as exc:  # also UnicodeDecodeError
                raise ConfigError(f"control: not a JSON request in UTF-8 ({exc})") from None
            return self._control(req)
        except ConfigError as exc:
            self.control_errors += 1
            return {"ok": False, "error": "; ".join(str(exc).splitlines())}
        except Exception as exc:  # noqa: BLE001 - one bad request must not stop the fleet
            self.control_errors += 1
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def _control(self, req) -> dict:
        if not isinstance(req, dict):
            raise ConfigError('control: expected a JSON object {"cmd": "stats" | "fault", ...}')
        cmd = req.get("cmd")
        if cmd == "stats":
            return {"ok": True, **self.stats()}
        if cmd == "fault":
            p = Problems("control")
            raw = {k: v for k, v in req.items() if k != "cmd"}
            fault = parse_fault(p, "fault", raw, self._by_sysid, now_s=self.t_s)
            p.raise_if_any()
            assert fault is not None, "parse_fault gives a fault or a problem line"
            self.inject(fault)
            return {"ok": True, "t_s": round(self.t_s, 3)}
        raise ConfigError(f"control: cmd: expected 'stats' or 'fault', got {cmd!r}")

    def open_control(self, port: int) -> None:
        """Bind the JSON control channel (before announcing readiness, so no request is lost)."""
        self.control_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.control_sock.setblocking(False)
        self.control_sock.bind((self.cfg.bind, port))

    async def run(self, stop: asyncio.Event) -> None:
        """Tick every `tick_s` of wall time until `stop` is set. Each tick is a timer callback
        that schedules the next (`loop.call_at`), not a task awaiting asyncio.sleep: that
        costs the loop one pass a tick instead of two (the timer, then the task's wake-up),
        0.5-0.7 % of a core (one vehicle in bench-sim: 3.7-4.2 % before, 3.2-3.5 % after).
        An exception in a tick stops the run and is raised here."""
        loop = asyncio.get_running_loop()
        waiting = selectors.DefaultSelector()  # the links' sockets, asked once a tick
        for sock, ep, link in self._socks:
            waiting.register(sock, selectors.EVENT_READ, (sock, ep, link))
        if self.control_sock is not None:
            loop.add_reader(self.control_sock.fileno(), self._on_control)
        wall0 = loop.time()
        sim0 = self.t_s
        next_wake = wall0
        max_lag_s = 0.25 * self.speed
        failed: list[Exception] = []
        handle: asyncio.Handle | None = None

        def tick() -> None:
            nonlocal sim0, next_wake, handle
            try:
                for key, _ in waiting.select(0):
                    self._on_readable(*key.data)
                target = sim0 + (loop.time() - wall0) * self.speed
                if target - self.t_s > max_lag_s:  # fell behind: skip ahead, count it
                    self.overruns += 1
                    sim0 -= target - self.t_s - max_lag_s
                    target = self.t_s + max_lag_s
                self.advance(target)
                self.send_due()
            except Exception as exc:  # noqa: BLE001 - raised by run, not lost in the loop
                failed.append(exc)
                stop.set()
                return
            next_wake += self.tick_s
            if next_wake < loop.time():
                next_wake = loop.time()
            handle = loop.call_at(next_wake, tick)

        handle = loop.call_soon(tick)
        try:
            await stop.wait()
        finally:
            if handle is not None:
                handle.cancel()
            waiting.close()
            if self.control_sock is not None:
                loop.remove_reader(self.control_sock.fileno())
            self.close()
        if failed:
            raise failed[0]

    def close(self) -> None:
        for sock in self._owned:
            sock.close()
        if self.control_sock is not None:
            self.control_sock.close()

    def home(self, sysid: int) -> Geodetic:
        return self._by_sysid[sysid].home
