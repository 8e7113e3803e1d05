"""The coordination law vectorised over vehicles equals the per-vehicle reference to 1e-12."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.core.coordination import Sample, VehicleCoordinator
from agent.core.fleetcore import (
    FleetParams,
    Received,
    fleet_start,
    fleet_step,
    propagate_many,
)
from agent.core.pace import PaceSchedule, propagate
from protocol.frames import Geodetic
from protocol.mission import Gains, Mission, PaceSpec, PaceStep, Trigger, VehicleSpec


def random_mission(rng: np.random.Generator) -> Mission:
    n = int(rng.integers(1, 7))
    t_f = float(rng.uniform(4.0, 10.0))
    order = [int(x) + 1 for x in rng.permutation(n)]
    edges = {(order[k], order[int(rng.integers(0, k))]) for k in range(1, n)}  # a spanning tree
    for _ in range(int(rng.integers(0, 2 * n))):
        i, j = (int(x) + 1 for x in rng.integers(0, n, 2))
        if i != j:
            edges.add((i, j))
    vehicles = []
    for i in range(1, n + 1):
        degree = int(rng.integers(1, 8))
        pts = np.cumsum(rng.uniform(-5, 15, (degree + 1, 3)), axis=0)
        off = rng.normal(0, 3, 3) * (rng.random() < 0.7)
        vehicles.append(VehicleSpec(i, tuple(map(tuple, pts)), tuple(map(float, off))))
    times = sorted(float(x) for x in rng.uniform(0.5, t_f, int(rng.integers(0, 3))))
    steps = tuple(PaceStep(t, float(rng.uniform(0.6, 1.6))) for t in times)
    ramp = float(rng.uniform(0.1, 2.0)) if rng.random() < 0.4 else None
    kind = "periodic" if rng.random() < 0.2 else "event"
    trig = Trigger(
        kind,
        float(rng.uniform(0.002, 0.03)),
        float(rng.uniform(0, 0.2)),
        float(rng.uniform(0, 1.0)),
    )
    gains = Gains(
        float(rng.uniform(0.5, 6)),
        float(rng.uniform(1, 8)),
        float(rng.uniform(0.5, 3)),  # k_pf: enough for position errors to fire events
        float(rng.uniform(1, 15)),
    )
    return Mission(
        name="random",
        duration_s=t_f,
        rate_hz=50.0,
        origin=Geodetic(47.0, 8.0, 400.0),
        gains=gains,
        trigger=trig,
        pace=PaceSpec(1.0, steps, ramp),
        edges=tuple(sorted(edges)),
        vehicles=tuple(vehicles),
    )


def assert_within(mine, theirs, atol, what: str) -> None:
    """np.testing.assert_allclose(mine, theirs, rtol=0, atol=atol), at a fraction of its cost
    (it is called for every tick of every mission, and its own bookkeeping dominated the
    test); `atol` may be an array broadcast against the difference (a tolerance per row).
    Anything not within atol of its counterpart, nor NaN beside NaN, goes to assert_allclose
    (which also takes equal infinities as equal, and names the row that differs)."""
    diff = np.abs(np.subtract(mine, theirs, dtype=float))
    close = diff <= atol  # False where either is NaN
    if not close.all():  # NaN against NaN is equal, as for assert_allclose (γ̂ of the unheard)
        close |= np.isnan(np.asarray(mine, float)) & np.isnan(np.asarray(theirs, float))
    if diff.size and not close.all():
        rows = np.broadcast_to(np.asarray(atol, float), diff.shape)
        for n, (m, t, tol) in enumerate(zip(np.atleast_1d(mine), np.atleast_1d(theirs),
                                            np.atleast_1d(rows), strict=True)):  # fmt: skip
            np.testing.assert_allclose(m, t, rtol=0, atol=np.max(tol), err_msg=f"{what}[{n}]")
        np.testing.assert_allclose(mine, theirs, rtol=0, atol=np.max(rows), err_msg=what)


def fly_both(mission: Mission, rng: np.random.Generator, ticks: int, lose: bool = False,
             arrivals: dict[str, int] | None = None):
    """Fly the scalar coordinators and the vectorised fleet on the same positions and the same
    deliveries (random loss, random delays so samples arrive out of order, some absurd ones),
    comparing every tick, every vehicle. `lose`: from random ticks on, random receivers hold
    random in-neighbours lost (left out of the consensus). The comparisons of a tick are made
    over all vehicles at once (arrays of the scalar results), each the same as per vehicle.
    `arrivals`: counts the ticks with some vehicles arrived ("some") and with all ("all")."""
    ids = mission.ids
    fp = FleetParams.from_mission(mission)
    coords = [VehicleCoordinator(mission, i) for i in ids]
    state = fleet_start(fp, 0.0)
    edge_of = {(ids[r], ids[s]): e for e, (r, s) in enumerate(zip(fp.recv, fp.send, strict=True))}
    recv = fp.recv.tolist()
    sender_id = [ids[s] for s in fp.send.tolist()]
    edges_of = [fp.edges_of_receiver(n).tolist() for n in range(len(ids))]
    edge_order = np.array([e for edges in edges_of for e in edges], dtype=int)  # by receiver
    pending: list[tuple[int, int, Sample]] = []  # (deliver tick, edge, sample)

    def publish(sample: Sample, k: int) -> None:
        for i in mission.out_neighbours(sample.vehicle_id):
            if rng.random() < 0.2:
                continue
            pending.append((k + int(rng.integers(1, 4)), edge_of[(i, sample.vehicle_id)], sample))

    for c in coords:
        publish(c.start(0.0), 0)
    dt = 1.0 / mission.rate_hz
    fired = 0
    bias = rng.normal(0, 3.0, (len(ids), 3))  # some vehicles lag, some lead: events
    lost_from = np.where(rng.random(fp.recv.size) < 0.5, rng.integers(0, ticks, fp.recv.size),
                         ticks + 1) if lose else np.full(fp.recv.size, ticks + 1)  # fmt: skip
    # p_d(γ) and its derivatives at the fleet's γ, taken once a tick (after the step, the
    # stack's `all` has them for that γ already when every path has one degree).
    path = fp.trajectories.all(state.gamma)
    for k in range(ticks):
        t = k * dt + float(rng.uniform(0, 0.3 * dt))
        now = [p for p in pending if p[0] <= k]
        pending[:] = [p for p in pending if p[0] > k]
        if rng.random() < 0.05 and now:
            d, e, s = now[0]
            now.append((d, e, s._replace(seq=s.seq + 99, gamma=1e9)))  # unbelievable
        pos = path[0] + bias + rng.normal(0, 1.0, bias.shape)
        fields = np.array([(s.seq, s.t_s, s.gamma, s.gamma_dot) for _, _, s in now]).reshape(-1, 4)
        rx = Received(
            np.array([e for _, e, _ in now], dtype=int),
            fields[:, 0].astype(int),
            fields[:, 1],
            fields[:, 2],
            fields[:, 3],
        )
        lost = lost_from <= k
        state, tick = fleet_step(fp, state, t, pos, rx, lost if lose else None)
        path = fp.trajectories.all(state.gamma)
        scale = 1.0 + sum(np.abs(d).max(axis=1) for d in path[1:])
        inboxes: list[list[Sample]] = [[] for _ in ids]
        for _, e, s in now:
            inboxes[recv[e]].append(s)
        held_lost = lost.tolist()
        refs = [c.step(t, pos[n], inboxes[n], {sender_id[e] for e in edges_of[n] if held_lost[e]})
                for n, c in enumerate(coords)]  # fmt: skip
        for name in ("gamma", "gamma_dot", "gamma_ddot", "alpha", "self_error", "e_pf_m"):
            theirs = np.array([getattr(ref, name) for ref in refs], dtype=float)
            assert (np.abs(getattr(tick, name) - theirs) <= 1e-12).all(), name
        assert all(tick.gamma_dot_d == ref.gamma_dot_d and tick.h == ref.h for ref in refs)
        assert [bool(x) for x in tick.arrived] == [ref.arrived for ref in refs]
        if arrivals is not None and tick.arrived.any():
            which = "all" if tick.arrived.all() else "some"
            arrivals[which] = arrivals.get(which, 0) + 1
        assert [bool(x) for x in tick.fire] == [ref.event is not None for ref in refs]
        assert list(tick.ignored_stale) == [ref.ignored_stale for ref in refs]
        assert list(tick.ignored_malformed) == [ref.ignored_malformed for ref in refs]
        # The chain rule multiplies γ's terms by the path's derivatives (tens of m/s here).
        for what, mine, theirs in (
            ("sp_pos_enu_m", tick.sp_pos_enu_m, [ref.setpoint.pos_enu_m for ref in refs]),
            ("sp_vel_enu_m_s", tick.sp_vel_enu_m_s, [ref.setpoint.vel_enu_m_s for ref in refs]),
            ("sp_acc_enu_m_s2", tick.sp_acc_enu_m_s2, [ref.setpoint.acc_enu_m_s2 for ref in refs]),
        ):
            assert_within(mine, theirs, 1e-12 * scale[:, None], what)
        assert_within(tick.e_pf_enu_m, [ref.e_pf_enu_m for ref in refs], 1e-12, "e_pf_enu_m")
        for sp in (tick.sp_vel_enu_m_s[tick.arrived], tick.sp_acc_enu_m_s2[tick.arrived]):
            assert (sp == 0.0).all() and not np.signbit(sp).any()  # the scalar's +0.0 exactly
        assert [len(ref.neighbours) for ref in refs] == [len(edges) for edges in edges_of]
        assert_within(tick.gamma_hat[edge_order],
                      [x.gamma_hat for ref in refs for x in ref.neighbours], 1e-12, "gamma_hat")
        assert lost[edge_order].tolist() == [x.lost for ref in refs for x in ref.neighbours]
        for ref in refs:
            if ref.event is not None:
                fired += 1
                publish(ref.event, k)
    return fired, coords


# Seeds of random_mission chosen to hold every kind of mission it makes, each kind the 12 (and
# 5) hypothesis-drawn seeds before them held, in a third (a half) of their ticks: 1 to 6
# vehicles, event (9, 106, 22, 86) and periodic (27, 21) triggers, with one or more
# neighbours, pace ramps (27, 21, 22) or none, 0 (27, 86), 1 (106) and 2 (21, 9, 22) pace
# steps, Bézier degrees 1 to 7 mixed within a fleet (one degree per fleet:
# test_one_path_degree_fleets_equal_the_scalar_reference_through_arrival), zero and non-zero
# initial offsets, a bare spanning tree (106) and extra edges.
RANDOM_MISSIONS = (27, 21, 9, 106, 22, 86)
# With neighbours held lost: 4 to 6 vehicles, 0 to 2 pace steps, a ramp, a bare tree, random
# losses.
LOSING_MISSIONS = (106, 22, 72)


@pytest.mark.parametrize("seed", RANDOM_MISSIONS)
def test_vectorised_step_equals_the_scalar_reference_on_random_missions(seed):
    rng = np.random.default_rng(seed)
    mission = random_mission(rng)
    ticks = int(mission.duration_s * mission.rate_hz * 1.2)  # past arrival
    fired, _ = fly_both(mission, rng, ticks)
    assert fired > 0  # the trigger fired, so events, estimates and resets were all compared


@pytest.mark.parametrize("seed", LOSING_MISSIONS)
def test_both_forms_leave_lost_neighbours_out_of_the_consensus_alike(seed):
    rng = np.random.default_rng(seed)
    mission = random_mission(rng)
    ticks = int(mission.duration_s * mission.rate_hz * 1.2)
    fired, _ = fly_both(mission, rng, ticks, lose=True)
    assert fired > 0


@settings(max_examples=50, deadline=None, derandomize=True)
@given(
    st.lists(
        st.tuples(
            st.floats(-2, 12),
            st.floats(-2, 12),
            st.floats(-3, 3),
            st.floats(-1, 1),
        ),
        min_size=1,
        max_size=8,
    ),
    st.floats(-2, 12),
    st.one_of(st.none(), st.floats(0.2, 3.0)),
)
def test_propagate_many_is_propagate_element_by_element(rows, t1, ramp):
    """Samples of any age (across any pace knots, or stamped after t1) to a common time."""
    pace = PaceSchedule(1.0, ((1.0, 1.4), (3.0, 0.7), (3.5, 1.2)), ramp)
    x0, t0, v0, u = (np.array(c) for c in zip(*rows, strict=True))
    x, v = propagate_many(pace, 4.8, x0, v0, t0, t1, u)
    for n in range(len(rows)):
        ref = propagate(pace, 4.8, x0[n], v0[n], t0[n], t1, u[n])
        assert (x[n], v[n]) == pytest.approx(ref, rel=0, abs=1e-12)


def test_time_going_backwards_is_refused():
    rng = np.random.default_rng(3)
    fp = FleetParams.from_mission(random_mission(rng))
    state, _ = fleet_step(fp, fleet_start(fp, 0.0), 1.0, np.zeros((fp.n, 3)))
    with pytest.raises(ValueError, match="backwards"):
        fleet_step(fp, state, 0.5, np.zeros((fp.n, 3)))


# Seeds 100 + k, k = 3, 4, 5: deliveries 1, 2 and 3 ticks late; event (one pace step, and a
# ramp with two) and periodic triggers; mixed degrees and one degree (k = 5). k = 0, 1, 2
# held no other kind (k = 0's periodic trigger with a ramp and mixed degrees is the one
# combination no longer flown here).
@pytest.mark.parametrize("seed", [3, 4, 5])
def test_the_lanes_look_ahead_gives_the_ticks_bit_for_bit(seed):
    """The fixed lanes propagated for the next ticks at once (FleetParams.period_s) give every
    tick's values to the last bit, as the lanes gathered afresh and propagated alone at each
    tick (the state's lanes dropped before every step, period_s None); events are delivered
    one to three ticks after they fire, so the held samples change between batches."""
    import dataclasses

    rng = np.random.default_rng(100 + seed)
    mission = random_mission(rng)
    ahead = FleetParams.from_mission(mission)
    alone = dataclasses.replace(ahead, period_s=None)
    dt = 1.0 / mission.rate_hz
    delay = 1 + seed % 3  # ticks
    runs = []
    for params in (ahead, alone):
        state, ticks, inflight = fleet_start(params, 0.0), [], {}
        pos = params.trajectories.position(np.zeros(params.n)) + 0.5
        for k in range(int(1.3 * mission.duration_s / dt)):
            if params is alone:
                state = state._replace(lanes=None)
            state, tick = fleet_step(params, state, k * dt, pos, inflight.pop(k, None))
            ticks.append(tick)
            pos = tick.sp_pos_enu_m + 0.3 * np.sin(k * dt + np.arange(params.n))[:, None]
            edges = np.flatnonzero(tick.fire[params.send])
            if edges.size:
                inflight[k + delay] = Received(
                    edges, tick.seq[params.send[edges]], np.full(edges.size, k * dt),
                    tick.gamma[params.send[edges]], tick.gamma_dot[params.send[edges]])
        runs.append(ticks)
    for a, b in zip(*runs, strict=True):
        for name, x, y in zip(a._fields, a, b, strict=True):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), name


def test_the_chain_rule_operand_is_the_paths_derivatives_bit_for_bit():
    """BezierStack.all_chain's [ṗ, p̈, ṗ] are `all`'s velocity and acceleration exactly (the
    setpoints' products are taken over it), at γ inside, before and past the path."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        mission = random_mission(rng)
        stack = FleetParams.from_mission(mission).trajectories
        deg = {b.degree for b in stack.trajectories}
        for gamma in (rng.uniform(-1, 1.2 * mission.duration_s, stack.n), np.zeros(stack.n)):
            pos, vel, acc, chain = stack.all_chain(gamma)
            # The same as the per-derivative evaluations (another sum, so to rounding), and
            # read-only: `all` returns them again for the same γ.
            each = (stack.position(gamma), stack.velocity(gamma), stack.acceleration(gamma))
            for got, want in zip((pos, vel, acc), each, strict=True):
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
                assert not got.flags.writeable
            if len(deg) > 1:
                assert chain is None
                continue
            for got, want in zip(chain, (vel, acc, vel), strict=True):
                assert got.tobytes() == want.tobytes()  # the fourth block's sums bit for bit


def test_one_path_degree_fleets_equal_the_scalar_reference_through_arrival():
    """Fleets whose paths share one degree (the paper's kind: BezierStack's one-sum form and
    the setpoints' chain-rule product) equal the scalar reference tick by tick, through the
    ticks where some vehicles have arrived and the rest fly on."""
    rng = np.random.default_rng(21)
    flown = 0
    while flown < 2:
        mission = random_mission(rng)
        if len(mission.ids) < 3:
            continue
        degree = len(mission.vehicles[0].control_points_enu_m)
        mission = dataclasses.replace(mission, vehicles=tuple(
            dataclasses.replace(v, control_points_enu_m=mission.vehicles[0].control_points_enu_m)
            if len(v.control_points_enu_m) != degree else v for v in mission.vehicles))  # fmt: skip
        arrivals: dict[str, int] = {}
        fired, _ = fly_both(mission, rng, int(mission.duration_s * mission.rate_hz * 1.2),
                            arrivals=arrivals)  # fmt: skip
        assert fired > 0
        assert arrivals.get("some", 0) > 0 and arrivals.get("all", 0) > 0, arrivals  # both kinds
        flown += 1


def test_a_copied_or_pickled_fleet_flies_as_the_original():
    """FleetParams and its BezierStack keep scratch arrays that are views of one another;
    a deep copy or a pickle (e.g. to another process) taken after the original has flown
    must fly the same ticks, bit for bit, not one with the views parted (α = 0)."""
    import copy
    import pickle

    mission = random_mission(np.random.default_rng(5))
    params = FleetParams.from_mission(mission)
    state = fleet_start(params, 0.0)
    dt = 1.0 / mission.rate_hz
    state, _ = fleet_step(params, state, dt, params.trajectories.all(np.zeros(params.n))[0])
    copies = [copy.deepcopy(params), pickle.loads(pickle.dumps(params))]
    states = [state] * 3
    for k in range(2, 60):
        pos = params.trajectories.all(np.minimum(state.gamma, params.t_f_s))[0] + 0.3 * np.sin(k)
        ticks = []
        for i, p in enumerate([params, *copies]):
            states[i], tick = fleet_step(p, states[i], k * dt, pos)
            ticks.append(tick)
        state = states[0]
        for tick in ticks[1:]:
            for name in ("alpha", "gamma", "sp_vel_enu_m_s", "fired"):
                assert np.asarray(getattr(tick, name)).tobytes() == \
                    np.asarray(getattr(ticks[0], name)).tobytes(), (k, name)  # fmt: skip
