"""Fixed-step integrators (seed 5.3) and the fleet step.

Methods (``METHODS``; derivative evaluations per step in brackets):
- ``euler`` [1]: explicit Euler, first order; for tests of order only.
- ``ab2`` [1]: Adams-Bashforth 2, seed eq. 100. The first step after a start or reset,
  when no previous derivative exists, is a Heun (RK2) step, so the method stays
  second order from t = 0 instead of assuming a zero or repeated derivative.
- ``pc2`` [2]: AB2 predictor with a trapezoidal corrector,
  s(t+dt) = s(t) + dt/2 (s'(t) + s'_pred(t+dt)). The seed's eq. 101 prints the
  trapezoid with s'(t - dt), which is not the trapezoidal rule.
- ``rk4`` [4]: classical Runge-Kutta 4.

Quaternion policy: after every ``normalize_every`` steps (1 = every step, the default;
0 = never) the attitude quaternion is renormalised to unit length.

Each step also advances the discrete state: time, step counter, Dryden filters.
A step whose derivatives are not finite, or that ends diverged (beyond
``SPEED_LIMIT_MPS`` or ``RATE_LIMIT_RADPS``), is rejected: the vehicle's state is held and
``STATUS_NONFINITE`` is raised, so the state never becomes NaN or absurd.
"""

import math

import numba
import numpy as np

from sitl.physics import controls, dynamics, environment, frames
from sitl.physics import state as S
from sitl.physics.dynamics import N_WORK, evaluate_work
from sitl.physics.environment import E_ATTITUDE, E_GROUND_H_M, E_SEED, wind
from sitl.physics.jit import entry_kernel, inline_kernel, kernel, parallel_kernel

EULER = 0
AB2 = 1
PC2 = 2
RK4 = 3
METHODS = {"euler": EULER, "ab2": AB2, "pc2": PC2, "rk4": RK4}
EVALUATIONS_PER_STEP = {"euler": 1, "ab2": 1, "pc2": 2, "rk4": 4}


@inline_kernel
def _copy(dst, src):
    """dst[:] = src, element by element (a slice assignment would allocate)."""
    for j in range(src.shape[0]):
        dst[j] = src[j]


@kernel
def _stage(x, k, h, tmp):
    """tmp = x with its continuous block advanced by h * k, and its time by h."""
    _copy(tmp, x)
    for j in range(S.N_CONT):
        tmp[j] = x[j] + h * k[j]
    tmp[S.TIME] = x[S.TIME] + h


@kernel
def _finite(a):
    for j in range(S.N_CONT):
        if not math.isfinite(a[j]):
            return False
    return True


SPEED_LIMIT_MPS = 1.0e5
RATE_LIMIT_RADPS = 1.0e3
"""A step that ends beyond these (a velocity or angular rate component: 100 km/s, over
eight times orbital speed, and 1000 rad/s) has diverged, as a start deep in the ground
or a gear far too soft for the mass does: it is rejected as a non-finite one is."""


@kernel
def _sane(a):
    """The continuous block a[:N_CONT] is finite and its speeds and rates are within
    SPEED_LIMIT_MPS and RATE_LIMIT_RADPS."""
    for j in range(3):
        if not abs(a[S.VEL + j]) <= SPEED_LIMIT_MPS:
            return False
        if not abs(a[S.OMEGA + j]) <= RATE_LIMIT_RADPS:
            return False
    return _finite(a)


WORK_ROWS = 7
"""Rows of a step's scratch (NX,): four stage derivatives, two states, one evaluation's."""
assert S.NX >= N_WORK


@kernel
def step_vehicle(x, u, dx_prev, model, env, dt, method, normalize, work, out):
    """Advance one vehicle by dt (s) in place.

    x (NX,) state; u (NU,) controls; dx_prev (NX,) the previous step's derivative (AB2
    memory, valid when x[HAS_PREV] == 1); work (WORK_ROWS, NX) scratch; out (N_OUT,) receives the
    ``dynamics.O_*`` outputs of the state the step starts from (its first evaluation,
    so they cost nothing), or is empty. Returns the status bits.
    """
    k1, k2, k3, k4, tmp, new = work[0], work[1], work[2], work[3], work[4], work[5]
    scratch = work[6, :N_WORK]
    no_out = work[0, :0]
    dynamics.gear_update(x, u, model, env)
    status, v_air_mps, h_m, ua, wa = evaluate_work(x, u, model, env, k1, out, scratch)
    # ``new`` holds the continuous block [0, N_CONT) of the state the step ends at.
    if method == EULER:
        for j in range(S.N_CONT):
            new[j] = x[j] + dt * k1[j]
    elif method == RK4:
        _stage(x, k1, 0.5 * dt, tmp)
        status |= evaluate_work(tmp, u, model, env, k2, no_out, scratch)[0]
        _stage(x, k2, 0.5 * dt, tmp)
        status |= evaluate_work(tmp, u, model, env, k3, no_out, scratch)[0]
        _stage(x, k3, dt, tmp)
        status |= evaluate_work(tmp, u, model, env, k4, no_out, scratch)[0]
        for j in range(S.N_CONT):
            new[j] = x[j] + dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    elif x[S.HAS_PREV] == 1.0:
        for j in range(S.N_CONT):
            new[j] = x[j] + 0.5 * dt * (3.0 * k1[j] - dx_prev[j])
        if method == PC2:
            for j in range(S.N_CONT, S.NX):  # the corrector evaluates the whole state
                new[j] = x[j]
            new[S.TIME] = x[S.TIME] + dt  # the corrector's derivative is at t + dt
            status |= evaluate_work(new, u, model, env, k2, no_out, scratch)[0]
            new[S.TIME] = x[S.TIME]
            for j in range(S.N_CONT):
                new[j] = x[j] + 0.5 * dt * (k1[j] + k2[j])
    else:
        # First step: Heun, second order, with no previous derivative needed.
        _stage(x, k1, dt, tmp)
        status |= evaluate_work(tmp, u, model, env, k2, no_out, scratch)[0]
        for j in range(S.N_CONT):
            new[j] = x[j] + 0.5 * dt * (k1[j] + k2[j])

    if not (_finite(k1) and _sane(new)):
        x[S.STATUS] = float(int(x[S.STATUS]) | S.STATUS_NONFINITE)
        x[S.HAS_PREV] = 0.0
        return status | S.STATUS_NONFINITE

    step = x[S.STEP]
    if normalize > 0 and env.params[E_ATTITUDE] == environment.ATTITUDE_QUATERNION:
        if int(step + 1.0) % normalize == 0:
            q0, q1, q2, q3 = frames.quat_normalize(
                new[S.ATT], new[S.ATT + 1], new[S.ATT + 2], new[S.ATT + 3]
            )
            new[S.ATT], new[S.ATT + 1], new[S.ATT + 2], new[S.ATT + 3] = q0, q1, q2, q3
    for j in range(S.N_CONT):
        dx_prev[j] = k1[j]
        x[j] = new[j]
    x[S.HAS_PREV] = 1.0
    x[S.TIME] += dt
    x[S.STEP] = step + 1.0

    # Discrete states: flap actuator, alpha-dot (seed eq. 99) from this step's start.
    p = model.params
    target = p[dynamics.VP_FLAP_MAX_RAD] * max(0.0, min(1.0, u[controls.U_FLAPS]))
    travel = p[dynamics.VP_FLAP_RATE_RADPS] * dt
    x[S.FLAP_RAD] += max(-travel, min(travel, target - x[S.FLAP_RAD]))
    if k1[S.AERO_OUTSIDE] == 1.0:
        if x[S.AERO_OUTSIDE] == 0.0:
            x[S.AERO_DOMAIN_EVENTS] += 1.0
            x[S.AERO_DOMAIN_VAR] = k1[S.AERO_DOMAIN_VAR]
        x[S.AERO_OUTSIDE] = 1.0
    else:
        x[S.AERO_OUTSIDE] = 0.0
        for j in range(S.AERO_HOLD, S.AERO_HOLD + 9):
            x[j] = k1[j]
    touching = int(k1[S.SCRAPE])
    if touching & ~int(x[S.SCRAPE]):
        x[S.SCRAPE_EVENTS] += 1.0
    x[S.SCRAPE] = float(touching)
    x[S.WOW] = k1[S.WOW]
    status |= dynamics.systems_update(x, u, model, env, dt)
    v2 = ua * ua + wa * wa
    x[S.ALPHA_DOT_RADPS] = (ua * k1[S.VEL + 2] - wa * k1[S.VEL]) / v2 if v2 > 1.0 else 0.0

    w20, sigma = env.wind[wind.W_TURB_W20_MPS], env.wind[wind.W_TURB_SIGMA_HIGH_MPS]
    if w20 > 0.0 or sigma > 0.0:
        # The filters see the airspeed and height at the start of the step.
        wind.dryden_step(
            x[S.TURB : S.TURB + wind.N_TURB_STATES],
            v_air_mps,
            h_m - env.params[E_GROUND_H_M],
            dt,
            w20,
            sigma,
            env.params[E_SEED],
            x[S.VEHICLE_ID],
            step,
        )
    x[S.STATUS] = float(int(x[S.STATUS]) | status)
    return status


@entry_kernel
def advance(xs, us, dx_prev, model, env, dt, n_steps, method, normalize):
    """Advance every vehicle of a fleet by n_steps steps of dt (s), in place.

    xs (N, NX) states; us (N, NU) controls, held over the steps; dx_prev (N, NX) AB2
    memories. Vehicles are independent: each
    gives bit for bit what it gives alone. Returns the OR of all status bits.
    """
    work = np.empty((WORK_ROWS, S.NX))
    return _advance_vehicles(
        xs, us, dx_prev, model, env, dt, n_steps, method, normalize, work, 0, xs.shape[0]
    )


@kernel
def _advance_vehicles(xs, us, dx_prev, model, env, dt, n_steps, method, normalize, work, lo, hi):
    """Vehicles lo..hi-1 of :func:`advance`; the OR of their status bits. A kernel, so
    that its rows are taken without the reference counting of the entry kernels
    (4 % of a fleet's time)."""
    status = 0
    for i in range(lo, hi):
        x, u, d = xs[i], us[i], dx_prev[i]
        for _ in range(n_steps):
            status |= step_vehicle(x, u, d, model, env, dt, method, normalize, work, work[0, :0])
    return status


@parallel_kernel
def advance_parallel(xs, us, dx_prev, model, env, dt, n_steps, method, normalize):
    """:func:`advance` with the vehicles spread over the CPU's cores (numba prange).

    Each vehicle's arithmetic is the same as in :func:`advance`, so the results are bit
    for bit the same; worth it for fleets (tens of vehicles and more), not for one.
    """
    n = xs.shape[0]
    statuses = np.zeros(n, dtype=np.int64)
    for i in numba.prange(n):
        work = np.empty((WORK_ROWS, S.NX))
        statuses[i] = _advance_vehicles(
            xs, us, dx_prev, model, env, dt, n_steps, method, normalize, work, i, i + 1
        )
    status = 0
    for i in range(n):
        status |= statuses[i]
    return status


PARALLEL_MIN_VEHICLES = 32
"""Fleets at least this large step with :func:`advance_parallel`."""


@entry_kernel
def outputs(xs, us, model, env, out):
    """Fill out (N, N_OUT) with the ``sitl.physics.dynamics.O_*`` outputs of every vehicle."""
    dx = np.empty(S.NX)
    scratch = np.empty(N_WORK)
    for i in range(xs.shape[0]):
        evaluate_work(xs[i], us[i], model, env, dx, out[i], scratch)


@inline_kernel
def lane_model(model, lane_vp, i):
    """Lane i's Model: the fleet's arrays with lane i's parameters ``lane_vp[i]`` (VP_*)."""
    m = model
    return dynamics.Model(
        lane_vp[i],
        m.aero_factors,
        m.aero_coef,
        m.aero_out,
        m.tab_meta,
        m.tab_bp,
        m.tab_val,
        m.tab_terms,
        m.tab_scale,
        m.tab_out,
        m.aero_domain,
        m.surfaces,
        m.tanks,
        m.eng_params,
        m.eng_tables,
        m.contacts,
    )


@inline_kernel
def lane_env(env, lane_params, lane_wind, lane_ground, i):
    """Lane i's Env: its own parameters (E_*), mean wind and ground, the shared thermals."""
    return environment.Env(lane_params[i], lane_wind[i], env.thermals, lane_ground[i])


@kernel
def _advance_lane(xs, us, dx_prev, model, lanes, env, i, dt, n_steps, method, normalize, out, work):
    """Lane i of :func:`advance_lanes` by n_steps steps; its status bits."""
    lane_vp, lane_params, lane_wind, lane_ground = lanes
    m = lane_model(model, lane_vp, i)
    e = lane_env(env, lane_params, lane_wind, lane_ground, i)
    st = 0
    for j in range(n_steps):
        # Only the last step's outputs are kept: the others skip computing them.
        o = out[i] if j == n_steps - 1 else out[i, :0]
        st |= step_vehicle(xs[i], us[i], dx_prev[i], m, e, dt, method, normalize, work, o)
    return st


@entry_kernel
def advance_lanes(xs, us, dx_prev, model, lanes, env, active, dt, n_steps, method, normalize, out):
    """Advance independent runs ("lanes") of one vehicle model, each in its own world.

    As :func:`advance`, but lane i flies with its own vehicle parameters and
    environment: ``lanes`` = (vp (N, N_VP), env params (N, N_ENV), mean wind (N, NW),
    ground (N, MAX_CONTACTS, N_GROUND_FIELDS)); the model's other arrays and the thermals
    are shared. Only lanes with ``active[i]`` (N,) true move. ``out`` (N, N_OUT) receives
    the outputs of the state each lane's last step started from (or is (N, 0)). Lane i's
    arithmetic is that of :func:`step_vehicle` alone, so a run is bit for bit the same
    in any batch (and in :func:`advance_lanes_parallel`). Returns the OR of the status
    bits of the lanes that moved.
    """
    work = np.empty((WORK_ROWS, S.NX))
    status = 0
    for i in range(xs.shape[0]):
        if active[i]:
            status |= _advance_lane(
                xs, us, dx_prev, model, lanes, env, i, dt, n_steps, method, normalize, out, work
            )
    return status


@parallel_kernel
def advance_lanes_parallel(
    xs, us, dx_prev, model, lanes, env, active, dt, n_steps, method, normalize, out
):
    """:func:`advance_lanes` with the lanes spread over the CPU's cores."""
    n = xs.shape[0]
    statuses = np.zeros(n, dtype=np.int64)
    for i in numba.prange(n):
        if active[i]:
            work = np.empty((WORK_ROWS, S.NX))
            statuses[i] = _advance_lane(
                xs, us, dx_prev, model, lanes, env, i, dt, n_steps, method, normalize, out, work
            )
    status = 0
    for i in range(n):
        status |= statuses[i]
    return status


@inline_kernel
def _lane_outputs(xs, us, model, lanes, env, out, i, dx, scratch):
    lane_vp, lane_params, lane_wind, lane_ground = lanes
    m = lane_model(model, lane_vp, i)
    e = lane_env(env, lane_params, lane_wind, lane_ground, i)
    evaluate_work(xs[i], us[i], m, e, dx, out[i], scratch)


@entry_kernel
def outputs_lanes(xs, us, model, lanes, env, out):
    """:func:`outputs` for the lanes of :func:`advance_lanes`: out (N, N_OUT)."""
    dx = np.empty(S.NX)
    scratch = np.empty(N_WORK)
    for i in range(xs.shape[0]):
        _lane_outputs(xs, us, model, lanes, env, out, i, dx, scratch)


@parallel_kernel
def outputs_lanes_parallel(xs, us, model, lanes, env, out):
    """:func:`outputs_lanes` with the lanes spread over the CPU's cores."""
    for i in numba.prange(xs.shape[0]):
        _lane_outputs(xs, us, model, lanes, env, out, i, np.empty(S.NX), np.empty(N_WORK))
