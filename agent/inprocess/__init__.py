"""The in-process world: every agent of a mission, the bundled simulator's vehicles and an
in-memory bus in one process, on one event loop whose clock is virtual.

- `loop`: `VirtualTimeLoop` (time moves to the next timer instead of sleeping), `VirtualClock`
  (the runtime's `Clock` on it), `run_virtual`;
- `blocking`: how long each callback held the loop's thread (computing, or waiting of its own
  accord; not the time the OS ran others), and the check tests make;
- `world`: the simulator's `Fleet` (physics, gusts, faults, ground truth) without sockets,
  stepped lazily to virtual time, and the telemetry grid PX4 and MAVSDK deliver;
- `link`: `InProcessVehicle`, the `VehicleLink` of one vehicle through the simulator's own
  MAVLink command handling, with MAVSDK's acknowledgements, rates and setpoint resending;
- `watchdog`: the agent's watchdog on the loop's clock (`Agent(..., watchdog_factory=)`);
- `fleet`: `InProcessFleet` and `cpf fleet MISSION --in-process`.

Imports sim, the runtime and protocol; nothing in sim or protocol imports it.
"""
