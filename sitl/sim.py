"""A running simulation: the vehicles of a scenario, grouped into fleets, stepped together.

A :class:`Fleet` is N vehicles that share one vehicle model; its state is an (N, NX)
array (``sitl.state``). Vehicles of different models form separate fleets. Stepping is
pure: no clock, no I/O, no hidden randomness (random streams come from the scenario
seed, the vehicle id and the step number).
"""

import numpy as np

from sitl import controls, dynamics, environment, frames, geodesy, integrators, mass, propulsion
from sitl import state as S
from sitl.environment import (
    E_A_M,
    E_EARTH,
    E_F,
    E_H0_M,
    E_LAT0_RAD,
    E_LON0_RAD,
    E_OMEGA_RADPS,
    E_POSITION,
    EARTH_ROUND,
)


def initial_state(initial, env_params, vehicle_id, vehicle=None, throttle=0.0):
    """State row (NX,) for one ``scenario.Initial`` in the scenario's Earth model; with
    a ``vehicles.loader.Vehicle``, its tanks full as the file says and its engine
    running or off as the initial condition says (at ``throttle``)."""
    ep = env_params
    x = np.zeros(S.NX)
    x[S.AERO_DOMAIN_VAR] = -1.0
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
            u0 = controls.DEFAULTS.copy()
            controls.sanitize(u0, spec.initial.controls, controls.Counters())
            groups[key][1].append(spec.name)
            groups[key][2].append(
                initial_state(
                    spec.initial, self.env.params, vid, spec.vehicle, u0[controls.U_THROTTLE]
                )
            )
            groups[key][3].append(u0)
        for model, names, rows, u0 in groups.values():
            self.fleets.append(Fleet(model, names, rows, u0))
        self.steps = 0

    @property
    def t_s(self):
        return self.steps * self.dt_s

    def step(self, n_steps=1):
        """Advance every vehicle by n_steps physics steps; returns the OR of status bits."""
        status = 0
        for fleet in self.fleets:
            status |= integrators.advance(
                fleet.x,
                fleet.u,
                fleet.dx_prev,
                fleet.model,
                self.env,
                self.dt_s,
                n_steps,
                self.method,
                self.normalize_every,
            )
        self.steps += n_steps
        return status

    def reset(self):
        for fleet in self.fleets:
            fleet.reset()
        self.steps = 0

    def outputs(self):
        """List of (fleet, out) with out (N, dynamics.N_OUT) for the current state."""
        result = []
        for fleet in self.fleets:
            out = np.empty((fleet.x.shape[0], dynamics.N_OUT))
            integrators.outputs(fleet.x, fleet.u, fleet.model, self.env, out)
            result.append((fleet, out))
        return result

    def vehicles(self):
        """(name, fleet, index) of every vehicle, in scenario order of their ids."""
        rows = []
        for fleet in self.fleets:
            for i, name in enumerate(fleet.names):
                rows.append((int(fleet.x[i, S.VEHICLE_ID]), name, fleet, i))
        return [(name, fleet, i) for _, name, fleet, i in sorted(rows, key=lambda r: r[0])]
