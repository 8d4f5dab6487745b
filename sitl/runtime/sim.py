"""A running simulation: the vehicles of a scenario, grouped into fleets, stepped together.

A :class:`Fleet` is N vehicles that share one vehicle model; its state is an (N, NX)
array (``sitl.physics.state``). Vehicles of different models form separate fleets. Stepping is
pure: no clock, no I/O, no hidden randomness (random streams come from the scenario
seed, the vehicle id and the step number).
"""

import math
from dataclasses import dataclass

import numpy as np

from sitl.physics import (
    controls,
    dynamics,
    environment,
    frames,
    gear,
    integrators,
    jit,
    mass,
    propulsion,
)
from sitl.physics import state as S
from sitl.physics.environment import (
    E_A_M,
    E_EARTH,
    E_F,
    E_H0_M,
    E_LAT0_RAD,
    E_LON0_RAD,
    E_OMEGA_RADPS,
    E_POSITION,
    EARTH_ROUND,
    geodesy,
)
from sitl.runtime.config import ConfigError


def initial_state(initial, env_params, vehicle_id, vehicle=None, throttle=0.0):
    """State row (NX,) for one ``scenario.Initial`` in the scenario's Earth model; with
    a ``sitl.runtime.vehicle_file.Vehicle``, its tanks full as the file says and its engine
    running or off as the initial condition says (at ``throttle``)."""
    ep = env_params
    x = np.zeros(S.NX)
    x[S.AERO_DOMAIN_VAR] = -1.0
    x[S.GEAR_POS] = 1.0
    if vehicle is not None:
        _initial_systems(x, initial, ep, vehicle, throttle)
    a, f = ep[E_A_M], ep[E_F]
    lat0, lon0, h0 = ep[E_LAT0_RAD], ep[E_LON0_RAD], ep[E_H0_M]
    pos_kind, *pos = initial.position
    if pos_kind == "geodetic":
        lat, lon, h = pos
        r_e = geodesy.geodetic_to_ecef(lat, lon, h, a, f)
    else:
        n, e, h = pos
        x0, y0, z0 = geodesy.geodetic_to_ecef(lat0, lon0, h0, a, f)
        dx, dy, dz = geodesy.ned_to_ecef_vec(n, e, h0 - h, lat0, lon0)
        r_e = (x0 + dx, y0 + dy, z0 + dz)
        lat, lon, _ = geodesy.ecef_to_geodetic(*r_e, a, f)

    att_kind, *att = initial.attitude
    if att_kind == "euler":
        q_b2n = frames.euler_to_quat(*att)
    else:
        q_b2n = tuple(att)
    c_b2n = frames.quat_to_dcm(*q_b2n)

    vel_kind, *vel = initial.velocity
    v_b = frames.mat_t_vec(c_b2n, *vel) if vel_kind == "ned" else tuple(vel)

    round_earth = ep[E_EARTH] == EARTH_ROUND
    if round_earth:
        c_e2n = geodesy.dcm_ecef_to_ned(lat, lon)
        c_b2e = frames.mat_mul(frames.mat_transpose(c_e2n), c_b2n)
        q = frames.dcm_to_quat(c_b2e)
        if ep[E_POSITION] == environment.POSITION_SPHERICAL:
            x[S.POS : S.POS + 3] = geodesy.ecef_to_spherical(*r_e)
        else:
            x[S.POS : S.POS + 3] = r_e
        w_ie_b = frames.mat_t_vec(c_b2e, 0.0, 0.0, ep[E_OMEGA_RADPS])
    else:
        x0, y0, z0 = geodesy.geodetic_to_ecef(lat0, lon0, h0, a, f)
        x[S.POS : S.POS + 3] = geodesy.ecef_to_ned_vec(
            r_e[0] - x0, r_e[1] - y0, r_e[2] - z0, lat0, lon0
        )
        x[S.POS + 2] = h0 - h  # on the flat Earth, down measures height exactly
        q = q_b2n
        w_ie_b = (0.0, 0.0, 0.0)
    if ep[environment.E_ATTITUDE] == environment.ATTITUDE_EULER:
        x[S.ATT : S.ATT + 4] = (*frames.dcm_to_euler(c_b2n), 0.0)
    else:
        x[S.ATT : S.ATT + 4] = q
    x[S.VEL : S.VEL + 3] = v_b
    rates = initial.rates_radps
    if initial.rates_inertial:
        x[S.OMEGA : S.OMEGA + 3] = rates
    else:
        x[S.OMEGA : S.OMEGA + 3] = [rates[i] + w_ie_b[i] for i in range(3)]
    x[S.VEHICLE_ID] = float(vehicle_id)
    return x


def initial_controls(spec):
    """Controls (NU,) a ``scenario.VehicleSpec`` starts with: the defaults and its
    ``[vehicle.controls]``."""
    u = controls.DEFAULTS.copy()
    controls.sanitize(u, spec.initial.controls, controls.Counters())
    return u


def _initial_systems(x, initial, ep, vehicle, throttle):
    x[S.FUEL : S.FUEL + mass.MAX_TANKS] = vehicle.model.tanks[:, mass.T_INITIAL_KG]
    eng, tables = vehicle.model.eng_params, vehicle.model.eng_tables
    if eng.shape[0] > 0:
        T_K, p_pa, *_ = environment.air(initial.position[3], ep)
        cont, disc = propulsion.initial_engine_state(
            eng, tables, p_pa, T_K, running=initial.engine_running, throttle=throttle
        )
        x[S.ENGINE : S.ENGINE + propulsion.N_ENGINE_CONT] = cont
        x[S.ENGINE_MODE : S.ENGINE_MODE + propulsion.N_ENGINE_DISC] = disc


def trimmed_start(x, u, model, env, initial, file, key):
    """(x, u) for a start in trimmed level flight at initial.trim_kcas, in still air,
    at x's position and the initial yaw (flat Earth). A condition that cannot be
    trimmed is a ConfigError naming ``file`` and ``key`` (where trim_kcas was given)."""
    from sitl.runtime import trim

    if env.params[environment.E_EARTH] != environment.EARTH_FLAT:
        raise ConfigError(file, key, initial.trim_kcas, "a trimmed start needs a flat Earth")
    h = initial.position[3]
    still = environment.make_env(env.params, np.zeros_like(env.wind), env.thermals[:0])
    try:
        t = trim.trim_kcas(model, still, initial.trim_kcas, h, u0=u)
    except RuntimeError as e:
        raise ConfigError(
            file, key, initial.trim_kcas, f"no trimmed level flight at {h:g} m MSL: {e}"
        ) from None
    out = t.x.copy()
    out[S.POS : S.POS + 3] = x[S.POS : S.POS + 3]
    psi = initial.attitude[3] if initial.attitude[0] == "euler" else 0.0
    q_yaw = (math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi))
    out[S.ATT : S.ATT + 4] = frames.quat_mul(*q_yaw, *t.x[S.ATT : S.ATT + 4])
    out[S.VEHICLE_ID] = x[S.VEHICLE_ID]
    # Trimmed relative to the air: over the ground it also moves with the mean wind.
    c_b2n = frames.quat_to_dcm(*out[S.ATT : S.ATT + 4])
    n, e, d = out[S.POS : S.POS + 3]
    wind_b = frames.mat_t_vec(c_b2n, *environment.mean_wind_ned(n, e, h, 0.0, env))
    out[S.VEL : S.VEL + 3] += wind_b
    return out, t.u


SETTLE_S = 8.0
"""How long a vehicle starting on the ground settles on its gear before t = 0."""


def settle_on_ground(x, u, model, env, dt_s):
    """The state row x at rest on its gear: dropped from just above the ground with the
    controls u but the parking brake on and the stick and pedals centred, settled for
    SETTLE_S (the engine, if running, settles to its speed at u's throttle), then put
    back at its horizontal position and heading with zero velocity, time 0 and its fuel
    as it was. (Full power with the stick forward would stand the airplane on its nose
    before t = 0; the controls as given act from t = 0.)"""
    drop = settle_drop(x, u, model, env)
    xs, us = drop.x[None, :].copy(), drop.u[None, :].copy()
    dx_prev = np.zeros_like(xs)
    integrators.advance(xs, us, dx_prev, model, env, dt_s, settle_steps(dt_s), integrators.RK4, 1)
    return settle_finish(xs[0], drop, env)


def settle_steps(dt_s):
    """Steps of dt_s the settling of :func:`settle_on_ground` takes (RK4)."""
    return round(SETTLE_S / dt_s)


@dataclass
class Drop:
    """A state row about to settle on its gear: ``x`` dropped 2 cm above the ground,
    ``u`` the controls with the parking brake on and the stick and pedals centred,
    ``keep`` the row as given, and where it was (``n0_m``, ``e0_m``, the body -> NED
    matrix ``c_b2n``), for :func:`settle_finish`."""

    x: np.ndarray
    u: np.ndarray
    keep: np.ndarray
    n0_m: float
    e0_m: float
    c_b2n: tuple
    n_contacts: int


def settle_drop(x, u, model, env):
    """First part of :func:`settle_on_ground`: the :class:`Drop` of row x, controls u."""
    n_contacts = int(model.params[dynamics.VP_N_CONTACTS])
    if n_contacts == 0:
        raise ValueError("on_ground needs a vehicle with [[gear]] contacts")
    keep = x.copy()
    dropped = x.copy()
    _, c_b2n, n0, e0, d0, *_ = dynamics.kinematics(dropped, env)
    # Tilted with the ground plane (turned as the local vertical is to its normal), so
    # that it lands on a slope as on level ground, its lowest contact 2 cm above it.
    up = env.ground[0, gear.GR_NORMAL_N : gear.GR_NORMAL_N + 3]
    tilted = frames.mat_mul(_vertical_to(up), c_b2n)
    _set_attitude_ned(dropped, env, tilted)
    cg = model.params[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3]
    ground_d = env.params[environment.E_H0_M] - env.params[environment.E_GROUND_H_M]
    clearance = math.inf  # of the lowest contact, along the plane's normal
    for k in range(n_contacts):
        pn, pe, pd = frames.mat_vec(tilted, *(model.contacts[k, :3] - cg))
        above = up[0] * (n0 + pn) + up[1] * (e0 + pe) + up[2] * (d0 + pd - ground_d)
        clearance = min(clearance, above)
    _shift_down(dropped, env, (clearance - 0.02) / -up[2])
    dropped[S.STATUS] = float(int(dropped[S.STATUS]) | S.STATUS_SETTLING)
    braked = np.array(u, dtype=np.float64)
    braked[controls.U_PARKING_BRAKE] = 1.0
    for j in (controls.U_ROLL, controls.U_PITCH, controls.U_YAW):
        braked[j] = 0.0
    return Drop(dropped, braked, keep, n0, e0, c_b2n, n_contacts)


def settle_finish(out, drop, env):
    """Last part of :func:`settle_on_ground`: the settled row ``out`` (changed in place
    and returned) put back where ``drop`` was, at rest, at time 0."""
    keep, n0, e0, c_b2n = drop.keep, drop.n0_m, drop.e0_m, drop.c_b2n
    c_b2p1, c_b2n1, n1, e1, _d1, *_ = dynamics.kinematics(out, env)
    _shift_horizontal(out, env, n0 - n1, e0 - e1)
    # The heading back where it was asked (on a side slope settling turns it a little).
    dpsi = frames.dcm_to_euler(c_b2n)[2] - frames.dcm_to_euler(c_b2n1)[2]
    c_p2n = frames.mat_mul(c_b2n1, frames.mat_transpose(c_b2p1))
    rz = (math.cos(dpsi), -math.sin(dpsi), 0.0, math.sin(dpsi), math.cos(dpsi), 0.0, 0, 0, 1.0)
    c_new = frames.mat_mul(frames.mat_transpose(c_p2n), frames.mat_mul(rz, c_b2n1))
    _write_attitude(out, env, c_new)
    out[S.VEL : S.VEL + 3] = 0.0
    out[S.OMEGA : S.OMEGA + 3] = keep[S.OMEGA : S.OMEGA + 3]
    out[S.FUEL : S.FUEL + mass.MAX_TANKS] = keep[S.FUEL : S.FUEL + mass.MAX_TANKS]
    for j in (S.TIME, S.STEP, S.HAS_PREV, S.STATUS, S.ALPHA_DOT_RADPS):
        out[j] = keep[j]
    # Anchors re-centred under the moved contacts, their preload kept: the state is
    # shifted rigidly, so each anchor moves with it.
    n_state = drop.n_contacts * S.N_GEAR_STATE_PER_CONTACT
    for k in range(0, n_state, S.N_GEAR_STATE_PER_CONTACT):
        out[S.GEAR + k] += n0 - n1
        out[S.GEAR + k + 1] += e0 - e1
    return out


def _write_attitude(x, env, c_b2p):
    """Write the body -> P rotation c_b2p into the state row in env's attitude layout."""
    if env.params[environment.E_ATTITUDE] == environment.ATTITUDE_EULER:
        x[S.ATT : S.ATT + 4] = (*frames.dcm_to_euler(c_b2p), 0.0)
    else:
        x[S.ATT : S.ATT + 4] = frames.dcm_to_quat(c_b2p)


def _set_attitude_ned(x, env, c_b2n):
    """Turn the state row to the body -> local NED rotation c_b2n (its position kept)."""
    c_b2p, c_b2n_now, *_ = dynamics.kinematics(x, env)
    c_p2n = frames.mat_mul(c_b2n_now, frames.mat_transpose(c_b2p))
    _write_attitude(x, env, frames.mat_mul(frames.mat_transpose(c_p2n), c_b2n))


def _vertical_to(up):
    """The rotation (NED, 9-tuple) that turns the local vertical (0, 0, -1) to the unit
    vector ``up`` (NED) about their common perpendicular (Rodrigues)."""
    ax, ay = up[1], -up[0]  # (0, 0, -1) x up
    s = math.hypot(ax, ay)
    c = -up[2]
    if s < 1e-15:
        return (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    kx, ky = ax / s, ay / s
    t = 1.0 - c
    return (
        c + kx * kx * t, kx * ky * t, ky * s,
        kx * ky * t, c + ky * ky * t, -kx * s,
        -ky * s, kx * s, c,
    )  # fmt: skip


def _shift_down(x, env, dd_m):
    """Move the state row's CG down by dd_m along the local vertical."""
    _shift_local(x, env, 0.0, 0.0, dd_m)


def _shift_horizontal(x, env, dn_m, de_m):
    _shift_local(x, env, dn_m, de_m, 0.0)


def _shift_local(x, env, dn, de, dd):
    ep = env.params
    if ep[environment.E_EARTH] == environment.EARTH_ROUND:
        lat0, lon0 = ep[environment.E_LAT0_RAD], ep[environment.E_LON0_RAD]
        dx, dy, dz = geodesy.ned_to_ecef_vec(dn, de, dd, lat0, lon0)
        if ep[environment.E_POSITION] == environment.POSITION_SPHERICAL:
            r = geodesy.spherical_to_ecef(*x[S.POS : S.POS + 3])
            x[S.POS : S.POS + 3] = geodesy.ecef_to_spherical(r[0] + dx, r[1] + dy, r[2] + dz)
        else:
            x[S.POS : S.POS + 3] += (dx, dy, dz)
    else:
        x[S.POS : S.POS + 3] += (dn, de, dd)


class Fleet:
    """N vehicles of one model: state (N, NX), AB2 memory (N, NX), names."""

    def __init__(self, model, names, x0, u0=None):
        self.model = model
        self.names = list(names)
        self.x0 = np.array(x0, dtype=np.float64).reshape(len(self.names), S.NX)
        self.x = self.x0.copy()
        if u0 is None:
            u0 = np.tile(controls.DEFAULTS, (len(self.names), 1))
        self.u0 = np.array(u0, dtype=np.float64).reshape(len(self.names), controls.NU)
        self.u = self.u0.copy()
        self.dx_prev = np.zeros_like(self.x)
        self.advance = None  # the compiled step for these arrays (jit.bind), on first use
        self.outputs = None
        self.last_out = None  # (N, N_OUT) outputs of the last evaluation, read-only
        self.last_inputs = None  # copies of what they were evaluated from (x, u, params)

    def reset(self):
        self.x[:] = self.x0
        self.u[:] = self.u0
        self.dx_prev[:] = 0.0


class Simulation:
    """Every vehicle of a scenario, advanced in fixed steps of ``dt_s``."""

    def __init__(self, scenario):
        self.scenario = scenario
        self.env = scenario.env
        self.dt_s = scenario.dt_s
        self.method = integrators.METHODS[scenario.integrator]
        self.normalize_every = scenario.normalize_every
        self.fleets = []
        groups = {}
        for index, spec in enumerate(scenario.vehicles):
            vid = index if spec.vehicle_id is None else spec.vehicle_id
            key = str(spec.vehicle.file)
            groups.setdefault(key, (spec.vehicle.model, [], [], []))
            u0 = initial_controls(spec)
            groups[key][1].append(spec.name)
            x0 = initial_state(
                spec.initial, self.env.params, vid, spec.vehicle, u0[controls.U_THROTTLE]
            )
            if spec.initial.on_ground:
                x0 = settle_on_ground(x0, u0, spec.vehicle.model, self.env, self.dt_s)
            if spec.initial.trim_kcas is not None:
                where = f"vehicle[{index}].initial.trim_kcas"
                x0, u0 = trimmed_start(
                    x0, u0, spec.vehicle.model, self.env, spec.initial, scenario.file, where
                )
            groups[key][2].append(x0)
            groups[key][3].append(u0)
        for model, names, rows, u0 in groups.values():
            self.fleets.append(Fleet(model, names, rows, u0))
        self.steps = 0
        self._env_seen = None  # copies of the environment the last outputs were evaluated in
        self.recorder = None
        """A :class:`sitl.runtime.replay.Recorder` told of every step call, or None."""
        self.failures = [{} for _ in scenario.vehicles]
        """Per vehicle k (:meth:`vehicles` order): the failures injected (the Zenoh
        bridge's ``cmd/fail``; ``{"engine": True, "surface": {...}, "sensor": {name:
        "dead" | "frozen"}}``), honoured by every bridge that carries that sensor."""

    @property
    def t_s(self):
        return self.steps * self.dt_s

    def step(self, n_steps=1):
        """Advance every vehicle by n_steps physics steps; returns the OR of status bits."""
        if self.recorder is not None:
            self.recorder.before_step(self, n_steps)
        status = 0
        args = (
            self.env,
            float(self.dt_s),
            int(n_steps),
            int(self.method),
            int(self.normalize_every),
        )
        for fleet in self.fleets:
            if fleet.advance is None:
                big = fleet.x.shape[0] >= integrators.PARALLEL_MIN_VEHICLES
                kernel = integrators.advance_parallel if big else integrators.advance
                fleet.advance = jit.bind(
                    kernel, fleet.x, fleet.u, fleet.dx_prev, fleet.model, *args
                )
            status |= fleet.advance(fleet.x, fleet.u, fleet.dx_prev, fleet.model, *args)
        self.steps += n_steps
        if self.recorder is not None:
            self.recorder.after_step(self)
        return status

    def stepped(self, n_steps):
        """Count n_steps that a compiled frame took for every vehicle itself (a bridge's
        :meth:`sitl.runtime.loop.Loop.advance_compiled`; never while a recorder listens)."""
        self.steps += n_steps

    def reset(self):
        for fleet in self.fleets:
            fleet.reset()
        self.steps = 0
        for f in self.failures:
            f.clear()

    def outputs(self):
        """List of (fleet, out), out (N, dynamics.N_OUT) read-only, for the current state.

        Evaluated once per state: while a fleet's state, controls and parameters and the
        environment are bit for bit what the last evaluation saw, the same arrays come
        back, so the consumers of one frame (log, MAVLink, Zenoh, view) share one model
        evaluation."""
        env_now = tuple(self.env)
        env_same = self._env_seen is not None and all(
            np.array_equal(a, b) for a, b in zip(env_now, self._env_seen, strict=True)
        )
        result = []
        for fleet in self.fleets:
            now = (fleet.x, fleet.u, fleet.model.params)
            seen = fleet.last_inputs
            if not (
                env_same
                and seen is not None
                and all(np.array_equal(a, b) for a, b in zip(now, seen, strict=True))
            ):
                out = np.empty((fleet.x.shape[0], dynamics.N_OUT))
                if fleet.outputs is None:
                    args = (fleet.x, fleet.u, fleet.model, self.env, out)
                    fleet.outputs = jit.bind(integrators.outputs, *args)
                fleet.outputs(fleet.x, fleet.u, fleet.model, self.env, out)
                out.setflags(write=False)
                fleet.last_out = out
                fleet.last_inputs = tuple(a.copy() for a in now)
            result.append((fleet, fleet.last_out))
        if not env_same:
            self._env_seen = tuple(a.copy() for a in env_now)
        return result

    def vehicles(self):
        """(name, fleet, index) of every vehicle, in scenario order of their ids."""
        rows = []
        for fleet in self.fleets:
            for i, name in enumerate(fleet.names):
                rows.append((int(fleet.x[i, S.VEHICLE_ID]), name, fleet, i))
        return [(name, fleet, i) for _, name, fleet, i in sorted(rows, key=lambda r: r[0])]
