"""The coordination core of one vehicle: law, estimators, trigger, arrival, setpoints."""

import dataclasses
import math

import numpy as np
import pytest
from conftest import line_mission

from agent.core.coordination import (
    CoordinatorParams,
    Sample,
    VehicleCoordinator,
    alpha_bar,
    coordinator_start,
    coordinator_step,
    estimate,
    vehicle_trajectory,
)
from agent.core.pace import propagate
from sim.pointmass import PointMass


def fly(mission, ticks, *, model=None, order=None):
    """Step every vehicle's coordinator with a point-mass model and a zero-delay bus.

    Returns per-tick records: {vehicle: tick} and the true (γ, γ̇) of every vehicle.
    """
    model = model or PointMass()
    coords = {i: VehicleCoordinator(mission, i) for i in mission.ids}
    states, outbox, inbox = {}, [], {i: [] for i in mission.ids}
    for i, c in coords.items():
        p = c.params.trajectory
        off = np.array(mission.vehicle(i).initial_offset_enu_m)
        states[i] = model.initial_state(p.position(0.0) + off, p.velocity(0.0))
        outbox.append(c.start(0.0))
    dt = 1.0 / mission.rate_hz
    history = []
    for k in range(ticks):
        t = k * dt
        for s in outbox:
            for i in mission.out_neighbours(s.vehicle_id):
                inbox[i].append(s)
        outbox = []
        record = {}
        for i in order or mission.ids:
            tick = coords[i].step(t, model.position_enu_m(states[i]), inbox[i])
            inbox[i] = []
            if tick.event:
                outbox.append(tick.event)
            record[i] = tick
        for i in mission.ids:
            states[i] = model.step(states[i], record[i].setpoint, dt)
        history.append(record)
    return history


def test_class_and_functional_form_agree_exactly():
    m = line_mission(3, offsets={2: (0, 3, 0)})
    cls = VehicleCoordinator(m, 2)
    params = CoordinatorParams.from_mission(m, 2)
    state, first = coordinator_start(params, 0.0)
    assert cls.start(0.0) == first
    rng = np.random.default_rng(7)
    for k in range(200):
        t = 0.02 * k + 0.003 * rng.random()
        pos = np.array([20.0, 6.0 * t + 3.0, 10.0]) + rng.normal(0, 0.5, 3)
        rx = [Sample(1, k + 1, t - 0.01, t * 1.01, 1.02)] if k % 7 == 0 else []
        a = cls.step(t, pos, rx)
        state, b = coordinator_step(params, state, t, pos, rx)
        assert (a.gamma, a.gamma_dot, a.gamma_ddot, a.event) == (b.gamma, b.gamma_dot,
                                                                 b.gamma_ddot, b.event)
        assert np.array_equal(a.setpoint.acc_enu_m_s2, b.setpoint.acc_enu_m_s2)


def test_a_vehicle_on_its_path_at_the_desired_pace_stays_silent():
    m = line_mission(1)
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    traj = c.params.trajectory
    pace = c.params.pace
    b = m.gains.b
    for k in range(500):  # through the pace step at 6 s
        t = 0.02 * k
        expected, _ = propagate(pace, b, 0.0, 1.0, 0.0, t)
        tick = c.step(t, traj.position(expected))
        assert tick.event is None
        assert math.isclose(tick.gamma, expected, abs_tol=1e-9)
        assert tick.e_pf_m < 1e-9


def test_setpoint_is_the_chain_rule_of_the_virtual_target():
    m = line_mission(1, offsets={1: (0, 5, 0)})
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    traj = c.params.trajectory
    tick = c.step(0.5, np.array([10.0, 8.0, 10.0]))
    assert np.allclose(tick.setpoint.pos_enu_m, traj.position(tick.gamma))
    assert np.allclose(tick.setpoint.vel_enu_m_s, traj.velocity(tick.gamma) * tick.gamma_dot)
    assert np.allclose(
        tick.setpoint.acc_enu_m_s2,
        traj.acceleration(tick.gamma) * tick.gamma_dot**2
        + traj.velocity(tick.gamma) * tick.gamma_ddot,
    )


# One seed per degree of vehicle 1's curve, 1 to 7 (it was 15 hypothesis-drawn seeds, about
# two per degree): of seeds 0-299 the one with that degree and the shortest flight (so t_f is
# 4.0-4.5 s of the drawn 4-10 s); their pace steps go up (1.01-1.59) and down (0.64, 0.84),
# their gains across the drawn ranges.
@pytest.mark.parametrize("seed", [5, 162, 54, 25, 92, 253, 115])
def test_the_float_step_is_the_law_in_array_form_on_random_missions(seed):
    """The per-tick step runs on plain floats; on random curves (degree 1 to 7), gains,
    positions and deliveries each tick equals the paper's law written with arrays (the
    Bernstein evaluation of `Bezier`, `@`, `np.linalg.norm`) to 1e-12, through arrival."""
    rng = np.random.default_rng(seed)
    gains = (rng.uniform(0.5, 6), rng.uniform(1, 8), rng.uniform(0.5, 3), rng.uniform(1, 15))
    m = line_mission(
        3,
        gains=tuple(map(float, gains)),
        t_f=float(rng.uniform(4, 10)),
        steps=((float(rng.uniform(1, 3)), float(rng.uniform(0.6, 1.6))),),
    )
    curves = [np.cumsum(rng.uniform(-5, 15, (int(rng.integers(2, 9)), 3)), axis=0)
              for _ in m.ids]  # fmt: skip
    m = dataclasses.replace(m, vehicles=tuple(
        dataclasses.replace(v, control_points_enu_m=tuple(map(tuple, c.tolist())))
        for v, c in zip(m.vehicles, curves, strict=True)))  # fmt: skip
    params = CoordinatorParams.from_mission(m, 1)
    state, _ = coordinator_start(params, 0.0)
    traj, g = params.trajectory, m.gains
    bias = rng.normal(0, 0.3, 3)
    for k in range(int(m.duration_s * 100)):  # past arrival
        t = 0.02 * k + 0.003 * rng.random()
        pos = traj.position(state.gamma) + bias + rng.normal(0, 0.3, 3)
        rx = [Sample(j, k, t - 0.01, rng.uniform(0.97, 1.03) * state.gamma, state.gamma_dot)
              for j in params.neighbours if rng.random() < 0.2]  # fmt: skip
        state, tick = coordinator_step(params, state, t, pos, rx)
        gam = np.array([tick.gamma])
        pd, pd_dot, pd_ddot = (traj.position(gam)[0], traj.velocity(gam)[0],
                               traj.acceleration(gam)[0])  # fmt: skip
        e_pf = pos - pd
        alpha = g.k_pf * float(pd_dot @ e_pf) / (float(np.linalg.norm(pd_dot)) + g.eta)
        scale = 1.0 + np.abs(pd_dot).max() + np.abs(pd_ddot).max()
        assert np.abs(tick.e_pf_enu_m - e_pf).max() <= 1e-12 * (1 + np.abs(pos).max())
        assert abs(tick.e_pf_m - float(np.linalg.norm(e_pf))) <= 1e-12 * (1 + tick.e_pf_m)
        assert abs(tick.alpha - alpha) <= 1e-12 * scale * (1 + tick.e_pf_m)
        assert np.abs(tick.setpoint.pos_enu_m - pd).max() <= 1e-12 * (1 + np.abs(pd).max())
        if tick.arrived:
            assert not tick.setpoint.vel_enu_m_s.any() and not tick.setpoint.acc_enu_m_s2.any()
            continue
        coupling = sum(tick.gamma - n.gamma_hat for n in tick.neighbours)
        gamma_ddot = -g.b * (tick.gamma_dot - tick.gamma_dot_d) - g.a * coupling + alpha
        assert abs(tick.gamma_ddot - gamma_ddot) <= 1e-12 * scale * (1 + abs(gamma_ddot))
        vel = pd_dot * tick.gamma_dot
        acc = pd_ddot * tick.gamma_dot**2 + pd_dot * tick.gamma_ddot
        assert np.abs(tick.setpoint.vel_enu_m_s - vel).max() <= 1e-12 * scale
        assert np.abs(tick.setpoint.acc_enu_m_s2 - acc).max() <= 1e-12 * scale
    assert tick.arrived


def test_alpha_pulls_the_virtual_target_towards_the_vehicle():
    v = np.array([0.0, 6.0, 0.0])
    assert alpha_bar(1.5, 12.0, v, np.array([0.0, 4.0, 0.0])) == pytest.approx(1.5 * 24 / 18)
    assert alpha_bar(1.5, 12.0, v, np.array([0.0, -4.0, 0.0])) < 0
    assert alpha_bar(1.5, 12.0, v, np.array([3.0, 0.0, 0.0])) == 0.0


def test_ahead_vehicle_speeds_up_and_behind_vehicle_slows_down():
    m = line_mission(3, offsets={1: (0, 4, 0), 3: (0, -4, 0)})
    history = fly(m, 50)
    t1 = history[-1]
    assert t1[1].gamma > t1[2].gamma > t1[3].gamma


def test_gamma_holds_t_f_after_arrival():
    # 60 m in 8 s: within the default airframe's envelope (PX4's SIH quad tops out near
    # 9.8 m/s, so the 20 m/s of a 3 s line can never arrive).
    m = line_mission(2, t_f=8.0, steps=())
    history = fly(m, 600)
    final = [r[1] for r in history if r[1].arrived]
    assert final, "vehicle 1 never arrived"
    assert all(t.gamma == 8.0 and t.gamma_dot == 0.0 and t.gamma_ddot == 0.0 for t in final)
    end = vehicle_trajectory(m, 1).position(8.0)
    assert all(np.array_equal(t.setpoint.pos_enu_m, end) for t in final)
    assert all(not t.setpoint.vel_enu_m_s.any() for t in final)
    # Once both have arrived nobody keeps transmitting.
    both = [r for r in history if r[1].arrived and r[2].arrived]
    assert all(r[1].event is None and r[2].event is None for r in both[3:])


def test_received_samples_are_propagated_from_their_own_time():
    m = line_mission(2)
    sample = Sample(2, 1, 1.0, 1.2, 1.3)
    params = CoordinatorParams.from_mission(m, 1)
    # Receiver A gets it at once, receiver B 0.3 s late: at 1.5 s both estimate the same.
    a, b = VehicleCoordinator(m, 1), VehicleCoordinator(m, 1)
    for c in (a, b):
        c.start(0.0)
    pos = vehicle_trajectory(m, 1).position(0.0)
    a.step(1.0, pos, [sample])
    b.step(1.0, pos)
    b.step(1.3, pos, [sample])
    ea, eb = a.step(1.5, pos).neighbours[0], b.step(1.5, pos).neighbours[0]
    assert ea == eb
    assert (ea.gamma_hat, ea.gamma_dot_hat) == estimate(params, sample, 1.5)
    assert ea.heard and ea.sample_t_s == 1.0


def test_older_samples_and_strangers_are_ignored_and_counted():
    m = line_mission(3, edges=((1, 2), (2, 1), (3, 1)))
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    pos = vehicle_trajectory(m, 1).position(0.0)
    c.step(0.5, pos, [Sample(2, 3, 0.5, 0.6, 1.1)])
    tick = c.step(0.6, pos, [Sample(2, 2, 0.4, 9.0, 9.0), Sample(3, 1, 0.6, 9.0, 9.0),
                             Sample(2, 4, float("nan"), 1.0, 1.0)])
    assert tick.ignored_stale == 1 and tick.ignored_non_neighbour == 1
    assert tick.ignored_malformed == 1
    junk = [(2,), ("x", 1, 0.7, 1.0, 1.0), (2, 5, 0.7, 1.0, 1.0, 9), None, (2, 5, 0.7, "a", 1.0)]
    tick = c.step(0.7, pos, junk)
    assert tick.ignored_malformed == 6 and tick.neighbours[0].sample_t_s == 0.5
    assert tick.neighbours[0].sample_t_s == 0.5


@pytest.mark.parametrize(
    "sample",
    [
        Sample(2, 7, 1e6, 0.5, 1.0),  # stamped far in the future: would overflow exp(b·τ)
        Sample(2, 7, 0.55, -1e300, 1.0),  # finite but absurd γ: would overflow γ̇²
        Sample(2, 7, 0.55, 0.5, 1e200),
        Sample(2, 7, -1e9, 0.5, 1.0),
    ],
)
def test_absurd_but_finite_samples_are_dropped_not_fatal(sample):
    m = line_mission(2, edges=((1, 2), (2, 1)))
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    pos = vehicle_trajectory(m, 1).position(0.0)
    tick = c.step(0.5, pos, [sample])
    assert tick.ignored_malformed == 1 and not tick.neighbours[0].heard
    # The neighbour is not poisoned: its next genuine sample is used.
    tick = c.step(0.6, pos, [Sample(2, 1, 0.6, 0.62, 1.05)])
    assert tick.neighbours[0].heard and tick.neighbours[0].gamma_hat == pytest.approx(0.62)
    assert math.isfinite(tick.gamma) and math.isfinite(tick.gamma_ddot)


def test_periodic_baseline_transmits_every_tick():
    m = line_mission(3, trigger=("periodic", 0.03, 0.0, 0.0))
    history = fly(m, 100)
    assert all(r[i].event is not None for r in history[1:] for i in m.ids)


def test_time_going_backwards_is_refused():
    m = line_mission(1)
    c = VehicleCoordinator(m, 1)
    c.start(0.0)
    c.step(1.0, vehicle_trajectory(m, 1).position(1.0))
    with pytest.raises(ValueError):
        c.step(0.5, vehicle_trajectory(m, 1).position(1.0))


# Six of the twelve examples hypothesis drew here (a within [1, 6], b within [2, 8], h within
# [0.01, 0.1], offsets within ±6 m, the vehicles' stepping order): every range's least value,
# gains and thresholds across their ranges, offsets of zero, of ±6 m and tiny ones down to
# the least normal double (2.2e-308), and five stepping orders.
@pytest.mark.parametrize(
    ("a", "b", "h", "offs", "order"),
    [
        (1.0, 2.0, 0.01, [0.0, 0.0, 0.0, 0.0], (1, 2, 3, 4)),
        (1.9878543577310397, 7.185212288111354, 0.09968519650198075,
         [4.931527837175366, 4.553290721282984, -2.873442442026249, 2.3147056778223227],
         (1, 3, 4, 2)),
        (1.5, 5.381159591747023, 0.01881946592195572,
         [-1.175494351e-38, -2.2250738585072014e-308, 3.4805876281602953e-276,
          4.77132510562469], (4, 1, 2, 3)),
        (4.344554264705733, 3.0, 0.08012696145784663,
         [0.23236408703642653, -3.412466716801048, -0.5044893949126816,
          -1.4345153426390333e-11], (1, 3, 4, 2)),
        (4.7784573429320485, 7.983152119343376, 0.09296365838502053,
         [-5.18680194135158, -4.982233910029713e-145, 3.836543195329167, -5.32278664625845],
         (1, 4, 2, 3)),
        (2.9346508426035975, 6.187274065746361, 0.01,
         [0.9167085107537112, 4.044334340678584e-119, 7.972639094207752e-213,
          3.395503664509075], (2, 4, 1, 3)),
    ],
)  # fmt: skip
def test_estimate_error_stays_within_h_plus_one_tick_of_growth(a, b, h, offs, order):
    """What a receiver believes of j is never further from γ_j than h plus one tick's growth.

    The growth is measured on j's own estimator error between consecutive ticks, so the bound
    holds whatever the gains; a receiver hears j one tick late on this zero-delay bus.
    """
    m = line_mission(
        4,
        edges=((2, 1), (3, 2), (4, 3), (1, 4), (3, 1)),
        offsets={i + 1: (0.0, o, 0.0) for i, o in enumerate(offs)},
        gains=(a, b, 1.5, 12.0),
        trigger=("event", h, 0.0, 0.0),
    )
    history = fly(m, 400, order=list(order))
    growth = {j: 0.0 for j in m.ids}
    for prev, cur in zip(history, history[1:], strict=False):
        for j in m.ids:
            after = 0.0 if prev[j].event else prev[j].self_error
            growth[j] = max(growth[j], abs(cur[j].self_error - after))
    for rec in history[1:]:
        for i in m.ids:
            for est in rec[i].neighbours:
                j = est.vehicle_id
                err = abs(est.gamma_hat - rec[j].gamma)
                assert err <= h + growth[j] + 1e-9, (i, j, rec[i].t_s, err)
