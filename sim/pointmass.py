"""A translational quadrotor model that tracks position/velocity/acceleration setpoints.

It imitates PX4's multicopter position controller in offboard mode, without attitude:
    vel_cmd = vel_sp + K_pos ⊙ (pos_sp − pos)                 limited to the speed limits
    acc_cmd = acc_sp + K_vel ⊙ (vel_cmd − vel) + K_int ⊙ ∫(vel_cmd − vel) dt
              (horizontal norm limited to g·tan(tilt_max), vertical to the thrust margin)
    ȧ = (acc_cmd − a) / lag_s                                  thrust/attitude response lag
    v̇ = a − drag·v,  ṗ = v
Gains and limits default to PX4's parameters (MPC_XY_P 0.95, MPC_Z_P 1.0, MPC_XY_VEL_P_ACC
1.8, MPC_XY_VEL_I_ACC 0.4, MPC_Z_VEL_P_ACC 4.0, MPC_Z_VEL_I_ACC 2.0, MPC_XY_VEL_MAX 12 m/s,
MPC_Z_VEL_MAX_UP 3 m/s, MPC_Z_VEL_MAX_DN 1.5 m/s, MPC_TILTMAX_AIR 45°) and the envelope to
the default airframe (PX4's SIH quad, sim.airframe): drag SIH_KDV / SIH_MASS = 1/s against at
most g·tan 45° of horizontal acceleration tops out near 9.8 m/s as PX4 does, and the vertical
acceleration is what the thrust margin allows. `PointMassParams.for_airframe(name)` gives
another airframe's envelope. Frame: mission ENU.

Public API:
    VehicleModel (Protocol): initial_state(pos_enu_m, vel_enu_m_s) -> state,
        step(state, setpoint, dt_s) -> state, position_enu_m(state), velocity_enu_m_s(state)
    EnuSetpoint (Protocol): anything with pos_enu_m, vel_enu_m_s, acc_enu_m_s2 (the
        coordinator's Setpoint is one; sim/ does not import agent/)
    PointMassParams (frozen), PointMassState (frozen), PointMass(params) implementing it;
        PointMass.step_arrays(state, sp_pos, sp_vel, sp_acc, dt_s): step given the three arrays.
Pure: state in, new state out. One implementation for one vehicle and for a fleet: the state's
arrays are (3,) or (N, 3), and so are the setpoint's (`PointMass.vectorised` says so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sim.params import quad_params_for

G_M_S2 = 9.80665
try:  # "any of these?" at a tenth of ndarray.max's or .any's cost (np.count_nonzero is this
    from numpy._core.multiarray import count_nonzero as _count  # C function behind a wrapper)
except ImportError:  # pragma: no cover - another numpy layout
    _count = np.count_nonzero
_new, _set = object.__new__, object.__setattr__


def _xy_scale(xy: np.ndarray, over: np.ndarray, limit: float) -> np.ndarray:
    """The horizontal factor of a limited vector: limit / xy where over, exactly 1.0
    elsewhere (a NaN xy is never over). With a finite limit other than 0 that is limit /
    max(xy, limit), in one ufunc less; a limit of 0 (or ±inf) would give 0 / 0 (inf / inf)
    where a vector is within."""
    if limit != 0.0 and math.isfinite(limit):
        return limit / np.fmax(xy, limit)
    return np.where(over, limit / np.where(over, xy, 1.0), 1.0)


class EnuSetpoint(Protocol):
    """What a model tracks: any object with these (agent.core.coordination.Setpoint has them)."""

    @property
    def pos_enu_m(self) -> np.ndarray: ...
    @property
    def vel_enu_m_s(self) -> np.ndarray: ...
    @property
    def acc_enu_m_s2(self) -> np.ndarray: ...


class VehicleModel(Protocol):
    def initial_state(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> Any: ...

    def step(self, state: Any, setpoint: EnuSetpoint, dt_s: float) -> Any: ...

    def position_enu_m(self, state: Any) -> np.ndarray: ...

    def velocity_enu_m_s(self, state: Any) -> np.ndarray: ...


_AF = quad_params_for()  # the default airframe with PX4's default tuning


def _vertical_acc_max(qp) -> float:
    """The vertical acceleration the thrust margin allows (full thrust less hover)."""
    return (qp.mpc_thr_max * qp.thrust_max_n / qp.mass_kg) - G_M_S2


@dataclass(frozen=True)
class PointMassParams:
    k_pos_xy: float = _AF.mpc_xy_p
    k_pos_z: float = _AF.mpc_z_p
    k_vel_xy: float = _AF.mpc_xy_vel_p_acc
    k_vel_z: float = _AF.mpc_z_vel_p_acc
    k_int_xy: float = _AF.mpc_xy_vel_i_acc
    k_int_z: float = _AF.mpc_z_vel_i_acc
    vel_max_xy_m_s: float = _AF.mpc_xy_vel_max_m_s
    vel_max_up_m_s: float = _AF.mpc_z_vel_max_up_m_s
    vel_max_down_m_s: float = _AF.mpc_z_vel_max_dn_m_s
    tilt_max_deg: float = _AF.mpc_tiltmax_air_deg
    acc_max_up_m_s2: float = _vertical_acc_max(_AF)
    lag_s: float = 0.08
    drag_per_s: float = _AF.drag_linear_n_s_m / _AF.mass_kg
    substeps: int = 2

    @classmethod
    def for_airframe(cls, name: str | None) -> PointMassParams:
        """The envelope of a named airframe (sim.airframe); None: the default."""
        qp = quad_params_for(name)
        return cls(qp.mpc_xy_p, qp.mpc_z_p, qp.mpc_xy_vel_p_acc, qp.mpc_z_vel_p_acc,
                   qp.mpc_xy_vel_i_acc, qp.mpc_z_vel_i_acc, qp.mpc_xy_vel_max_m_s,
                   qp.mpc_z_vel_max_up_m_s, qp.mpc_z_vel_max_dn_m_s, qp.mpc_tiltmax_air_deg,
                   _vertical_acc_max(qp), drag_per_s=qp.drag_linear_n_s_m / qp.mass_kg)  # fmt: skip

    @property
    def top_speed_xy_m_s(self) -> float:
        """Where drag balances the tilt-limited acceleration (or MPC_XY_VEL_MAX if lower)."""
        a = G_M_S2 * math.tan(math.radians(self.tilt_max_deg))
        return min(self.vel_max_xy_m_s, a / self.drag_per_s if self.drag_per_s > 0 else math.inf)


@dataclass(frozen=True)
class PointMassState:
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray
    vel_int_m_s: np.ndarray  # integral of the velocity error, m
    # [vel_enu_m_s, vel_int_m_s] as one (2, ...) array, whose rows those two are: set by
    # step_arrays for its next step (None: built there from the two).
    _stack: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)


class PointMass:
    vectorised = True  # step() takes the (N, 3) states and setpoints of a whole fleet

    def __init__(self, params: PointMassParams | None = None) -> None:
        self.p = params or PointMassParams()
        p = self.p
        self._k_pos = np.array([p.k_pos_xy, p.k_pos_xy, p.k_pos_z])
        self._k_vel = np.array([p.k_vel_xy, p.k_vel_xy, p.k_vel_z])
        self._k_int = np.array([p.k_int_xy, p.k_int_xy, p.k_int_z])
        self._acc_xy_max = G_M_S2 * math.tan(math.radians(p.tilt_max_deg))
        # Boxes about 0 well inside the limits (by 0.1 %, so rounding cannot matter): a vector
        # in them needs no limiting, which three array operations tell (the common case).
        side = 0.999 * p.vel_max_xy_m_s / math.sqrt(2.0)
        self._vel_box = np.array([side, side, 0.999 * min(p.vel_max_up_m_s, p.vel_max_down_m_s)])
        side = 0.999 * self._acc_xy_max / math.sqrt(2.0)
        self._acc_box = np.array([side, side, 0.999 * p.acc_max_up_m_s2])
        self._tiled: dict = {}
        self._last: tuple = (None, None)  # the last (key, constants) of _consts
        self._substeps = p.substeps

    def _consts(self, shape: tuple, dt_s: float) -> tuple:
        """step's constants as arrays of the state's shape and 0-d arrays (numpy multiplies
        those faster than broadcast rows and Python floats, to the same values), and its
        scratch arrays (`_scratch`), per shape and period."""
        key = (shape, dt_s)
        if key == self._last[0]:  # the fleet's every step: one comparison, no hashing
            return self._last[1]
        if key not in self._tiled:
            h = dt_s / self.p.substeps
            rows = (self._k_pos, self._k_vel, self._k_int, self._vel_box, self._acc_box)
            tiled = tuple(np.broadcast_to(r, shape).copy() for r in rows)
            zero_d = tuple(np.array(x) for x in (h, math.exp(-h / self.p.lag_s),
                                                 self.p.drag_per_s))  # fmt: skip
            circle = np.array((0.999 * self._acc_xy_max) ** 2)
            self._tiled[key] = tiled[:2] + zero_d + _scratch(shape, tiled[2:], zero_d, circle)
        self._last = (key, self._tiled[key])
        return self._last[1]

    def initial_state(self, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> PointMassState:
        z = np.zeros(np.shape(pos_enu_m))
        return PointMassState(np.array(pos_enu_m, float), np.array(vel_enu_m_s, float), z, z)

    def position_enu_m(self, state: PointMassState) -> np.ndarray:
        return state.pos_enu_m

    def velocity_enu_m_s(self, state: PointMassState) -> np.ndarray:
        return state.vel_enu_m_s

    def _limit_vel(self, v: np.ndarray) -> np.ndarray:
        p = self.p
        xy = np.hypot(v[..., 0], v[..., 1])
        over = xy > p.vel_max_xy_m_s
        z = v[..., 2]
        z_over = (z > p.vel_max_up_m_s) | (z < -p.vel_max_down_m_s)
        horizontal, vertical = _count(over), _count(z_over)
        if not (horizontal or vertical):  # the common case: nothing to limit
            return v
        out = v.copy()  # below, each part only if limited (else ×1.0 and a clamp within: as is)
        if horizontal:
            out[..., :2] *= _xy_scale(xy, over, p.vel_max_xy_m_s)[..., None]
        if vertical:
            out[..., 2] = np.minimum(np.maximum(z, -p.vel_max_down_m_s), p.vel_max_up_m_s)
        return out

    def _limit_acc(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(the limited acceleration, whether it was limited per vehicle; None: none was)."""
        top = self.p.acc_max_up_m_s2
        xy = np.hypot(a[..., 0], a[..., 1])
        over = xy > self._acc_xy_max
        z_over = np.abs(a[..., 2]) > top
        # Flying near top speed, the command is often near the tilt limit but within it.
        horizontal, vertical = _count(over), _count(z_over)
        if not (horizontal or vertical):  # (NaN is within: nothing to limit)
            return a, None
        out = a.copy()  # below, each part only if limited (else ×1.0 and a clamp within: as is)
        if horizontal:
            out[..., :2] *= _xy_scale(xy, over, self._acc_xy_max)[..., None]
        if vertical:
            out[..., 2] = np.minimum(np.maximum(a[..., 2], -top), top)
        return out, over | z_over

    def step(self, state: PointMassState, setpoint: EnuSetpoint, dt_s: float) -> PointMassState:
        """One control period; the arrays may be (3,) for one vehicle or (N, 3) for a fleet."""
        return self.step_arrays(state, np.asarray(setpoint.pos_enu_m),
                                np.asarray(setpoint.vel_enu_m_s),
                                np.asarray(setpoint.acc_enu_m_s2), dt_s)  # fmt: skip

    def step_arrays(self, state: PointMassState, sp_pos: np.ndarray, sp_vel: np.ndarray,
                    sp_acc: np.ndarray, dt_s: float) -> PointMassState:  # fmt: skip
        """`step` given the setpoint's three arrays (float64 or narrower; the headless fleet's
        every tick). Velocity and velocity integral are one (2, ...) array (`_stack`), so
        their products, their steps and both box tests are each one numpy call over stacked
        arrays (`_scratch`): the same operations, element by element, in 18 ufunc calls and a
        count a substep instead of 23 and two."""
        pos, acc = state.pos_enu_m, state.acc_enu_m_s2
        vel, vv = state.vel_enu_m_s, state._stack  # vv: [vel, vel_int]
        if vv is None:
            vv = np.stack([vel, state.vel_int_m_s])
        (k_pos, k_vel, h, keep, _, m_state, boxes, w, w0, w1, mag, over, d, d0, d1, q, q0, err,
         r, x, x0, mag1, over_z, sq, sq_x, sq_y, hz, circle) = \
            self._consts(pos.shape, dt_s)  # fmt: skip
        for _ in range(self._substeps):
            np.add(sp_vel, k_pos * (sp_pos - pos), w0)  # vel_sp = vel_ff + K_pos·(p_sp − p)
            np.multiply(vv, m_state, d)  # [drag·vel, K_int·vel_int]
            np.subtract(w0, vel, err)  # err = vel_sp − vel (q's second row)
            np.add(sp_acc + k_vel * err, d1, w1)  # acc_raw = acc_sp + K_vel·err + K_int·vel_int
            # Inside the boxes (see __init__) nothing is limited (NaN is inside, as it is
            # within the limits): both asked at once.
            saturated = None
            if _count(np.greater(np.absolute(w, mag), boxes, over)):
                if _count(over[0]):  # the velocity may be over its limit: limit, then again
                    np.subtract(self._limit_vel(w0), vel, err)
                    acc_cmd = sp_acc + k_vel * err + d1
                    if _count(np.absolute(acc_cmd) > boxes[1]):
                        acc_cmd, saturated = self._limit_acc(acc_cmd)
                else:  # the acceleration's box: within the tilt circle (0.1 % inside) and up/down?
                    np.multiply(mag1, mag1, sq)  # (flying near top speed, a quarter of them)
                    # (not all <=: a NaN sum, from NaN and ±inf, goes to the exact test)
                    if _count(over_z) or _count(np.add(sq_x, sq_y, hz) <= circle) != hz.size:
                        acc_cmd, saturated = self._limit_acc(w1)
                    else:
                        acc_cmd = w1
            else:
                acc_cmd = w1
            acc = acc_cmd + (acc - acc_cmd) * keep
            np.subtract(acc, d0, q0)
            np.multiply(q, h, r)  # [(acc − drag·vel)·h, err·h]
            new = vv + r  # [vel + (acc − drag·vel)·h, vel_int + err·h]
            if saturated is not None:  # anti-windup: integrate only when not saturated
                new[1] = np.where(saturated[..., None], vv[1], new[1])
            vv, vel = new, new[0]
            np.multiply(vv, h, x)
            pos = pos + x0  # p + vel·h
        s = _new(PointMassState)  # PointMassState(...) without five object.__setattr__ calls
        _set(s, "__dict__", {"pos_enu_m": pos, "vel_enu_m_s": vel, "acc_enu_m_s2": acc,
                             "vel_int_m_s": vv[1], "_stack": vv})  # fmt: skip
        return s


def _scratch(shape: tuple, tiled: tuple, zero_d: tuple, circle: np.ndarray) -> tuple:
    """step_arrays' stacked constants ([drag, K_int], [vel box, acc box]) and scratch arrays
    with their rows (views made once): w (vel_sp, acc_raw), mag and over (the box test), d
    (the state's products), q (acc − drag·vel, err), r (q·h: the state's steps), x (the new
    [vel, vel_int]·h), sq and hz (acc_raw's squares, the horizontal sum: a test within the
    tilt circle, `circle` its radius² less 0.1 %, before the exact one). Scratch, never
    returned: a state's arrays are new every step.
    (Stacked operands have one shape: numpy broadcasts a row against (2, ...) at over twice
    the cost of a call.)"""
    (k_int, vel_box, acc_box), drag = tiled, zero_d[2]
    m_state = np.stack([np.broadcast_to(drag, shape), k_int])
    boxes = np.stack([vel_box, acc_box])
    w, mag, d, q, r, x = (np.zeros((2, *shape)) for _ in range(6))
    over = np.zeros((2, *shape), bool)
    sq, hz = np.zeros(shape), np.zeros(shape[:-1])
    return (m_state, boxes, w, w[0], w[1], mag, over, d, d[0], d[1], q, q[0], q[1], r, x, x[0],
            mag[1], over[1][..., 2], sq, sq[..., 0], sq[..., 1], hz, circle)  # fmt: skip
