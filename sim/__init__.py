"""The bundled quadrotor simulator: pure physics and PX4-like modes, MAVLink endpoints over UDP.

In-process use (no sockets, no clock), e.g. for the headless `cpf simulate`:

    from sim.model import QuadModel, Setpoint, Env, initial_state
    model = QuadModel()                       # QuadParams(): PX4's SIH quad, PX4 gains
    state = initial_state(yaw_rad=0.0)        # on the ground at the local NED origin
    sp = Setpoint(pos_ned_m=(5.0, 0.0, -10.0), vel_ned_m_s=(1.0, 0.0, 0.0),
                  acc_ned_m_s2=(0.0, 0.0, 0.0), yaw_rad=0.0)   # NaN = "not given"
    state = model.step(state, sp, 1 / 250)    # == sim.model.step(params, state, sp, dt, env)

`Env(wind_ned_m_s, force_ned_n, rotor_health, motors_on)` carries disturbances and failures.
`sim.rigidbody.RigidBodyModel` is the same model behind the `VehicleModel` protocol of
`sim.pointmass` (mission ENU), which the headless fleet (`agent.headless`) flies:
`run_fleet(mission, out, model=RigidBodyModel())`. Nothing in sim/ imports agent/.
`sim.vehicle.Vehicle` adds PX4 modes (arm, takeoff, offboard with loss failsafe, land, RTL)
and PX4's parameters (sim.params) around the same model; airframes are named (sim.airframe:
px4-sih-quad, the default, lowdrag, large-quad; `Vehicle(airframe=...)`, `cpf sim --airframe`);
sim.conformance* fly PX4's recorded reference scenarios (scripts/px4-conformance);
`sim.fleet.Fleet` runs many vehicles with their MAVLink endpoints;
`cpf sim` (sim/cli.py) is the command. See sim/MAVSDK_NOTES.md for what MAVSDK needs.
"""
