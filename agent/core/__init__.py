"""Pure coordination math: step functions of explicit state and parameters, no I/O, no clock.

Modules:
    bezier        Bezier curves p_d,i(t) on [0, t_f] and their derivatives
    vec3          3-vectors as tuples of plain floats (the per-tick arithmetic of one vehicle)
    pace          the desired pace γ̇_d(t) and the exact propagation of γ̈ = −b(γ̇ − γ̇_d) + u
    coordination  one vehicle's coordinator: law, ᾱ, estimators, trigger, arrival, setpoints
                  (VehicleCoordinator / coordinator_start / coordinator_step)
    graph         Laplacian, Q matrix, spectrum, spanning-tree and strong-connectivity checks
    planner       collision-free trajectory planning within the envelope (`cpf plan`)
    planstack     the planner's constraints as one SLSQP inequality, its Jacobian written in place
    envelope      a plan's peak speeds and accelerations at the highest pace vs the envelope
    maneuvers     the run-up before t = 0 and the brake after arrival, as uniform segments
    flown         the whole flight (hover, run-up, coordination, braking) for separation checks
The same objects run in an agent process, in `cpf simulate`, and in tests.
"""
