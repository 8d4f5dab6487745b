"""Independent runs of one vehicle model stepped together, each in its own world.

A :class:`Batch` holds N runs ("lanes") that share a vehicle model's tables but each has
its own vehicle parameters (mass, CG, inertia: ``dynamics.VP_*``), environment
(``environment.E_*``: temperature, seed...), mean wind and ground plane, and its own
state and controls. It is what a Monte-Carlo sweep and a vectorised Gymnasium
environment step: one compiled call advances every lane (``integrators.advance_lanes``),
and lane i's arithmetic does not depend on the other lanes, so a run gives bit for bit
the same in any batch, of any size, on any machine with the same build.

Arrays (float64): ``x`` (N, NX) states, ``u`` (N, NU) controls, ``vp`` (N, N_VP),
``env_params`` (N, N_ENV), ``wind`` (N, NW), ``ground`` (N, MAX_CONTACTS,
N_GROUND_FIELDS); ``active`` (N,) bool, lanes that move.
"""

import numpy as np

from sitl.physics import controls, dynamics, integrators, jit
from sitl.physics import state as S
from sitl.runtime import sim as sim_mod


class Start:
    """One run's start, from a one-vehicle scenario: its vehicle model and environment,
    its first state row and controls, and whether it settles on its gear first."""

    def __init__(self, scenario):
        if len(scenario.vehicles) != 1:
            raise ValueError(
                f"{scenario.file}: a run flies one vehicle, not {len(scenario.vehicles)}"
            )
        spec = scenario.vehicles[0]
        self.scenario = scenario
        self.model = spec.vehicle.model
        self.env = scenario.env
        self.u = sim_mod.initial_controls(spec)
        vid = 0 if spec.vehicle_id is None else spec.vehicle_id
        self.x = sim_mod.initial_state(
            spec.initial, self.env.params, vid, spec.vehicle, self.u[controls.U_THROTTLE]
        )
        self.on_ground = spec.initial.on_ground
        if spec.initial.trim_kcas is not None:
            self.x, self.u = sim_mod.trimmed_start(
                self.x,
                self.u,
                self.model,
                self.env,
                spec.initial,
                scenario.file,
                "vehicle[0].initial.trim_kcas",
            )


def same_structure(a, b):
    """True when two runs can share a batch: the same model arrays except the
    parameters, the same thermals, integrator and step."""
    return (
        a.scenario.dt_s == b.scenario.dt_s
        and a.scenario.integrator == b.scenario.integrator
        and a.scenario.normalize_every == b.scenario.normalize_every
        and all(
            x is y or (x.shape == y.shape and np.array_equal(x, y))
            for x, y in zip(a.model[1:], b.model[1:], strict=True)
        )
        and np.array_equal(a.env.thermals, b.env.thermals)
    )


class Batch:
    """N runs of one model (see the module's docstring); ``starts`` a list of :class:`Start`
    that are :func:`same_structure` with the first."""

    def __init__(self, starts):
        if not starts:
            raise ValueError("a batch needs at least one run")
        first = starts[0]
        for s in starts[1:]:
            if not same_structure(first, s):
                raise ValueError(
                    f"{s.scenario.file}: this run's vehicle tables, thermals or step differ "
                    "from the batch's first; fly it in a batch of its own"
                )
        self.starts = list(starts)
        self.model = first.model
        self.env = first.env
        self.dt_s = float(first.scenario.dt_s)
        self.method = int(integrators.METHODS[first.scenario.integrator])
        self.normalize = int(first.scenario.normalize_every)
        self.vp = np.array([s.model.params for s in starts])
        self.env_params = np.array([s.env.params for s in starts])
        self.wind = np.array([s.env.wind for s in starts])
        self.ground = np.array([s.env.ground for s in starts])
        self.lanes = (self.vp, self.env_params, self.wind, self.ground)
        self.u0 = np.array([s.u for s in starts])
        self.x0 = np.array([s.x for s in starts])
        self._settle_on_ground()
        self._fresh()

    def _fresh(self):
        """State, controls and scratch from x0 and u0; every lane active."""
        n = self.x0.shape[0]
        self.lanes = (self.vp, self.env_params, self.wind, self.ground)
        self.active = np.ones(n, dtype=np.bool_)
        self.x = self.x0.copy()
        self.u = self.u0.copy()
        self.dx_prev = np.zeros_like(self.x)
        self.out = np.empty((n, dynamics.N_OUT))
        self._advance = None
        self._outputs = None

    @classmethod
    def tiled(cls, start, n):
        """n lanes that all start as ``start`` (settled on the ground once)."""
        b = cls([start])
        b.starts = [start] * n
        for name in ("vp", "env_params", "wind", "ground", "u0", "x0"):
            setattr(b, name, np.repeat(getattr(b, name), n, axis=0))
        b._fresh()
        return b

    def __len__(self):
        return self.x0.shape[0]

    def _settle_on_ground(self):
        """Lanes that start on the ground settle on their gear (as ``sim.settle_on_ground``,
        every lane at once)."""
        ground = [i for i, s in enumerate(self.starts) if s.on_ground]
        if not ground:
            return
        drops = {}
        for i in ground:
            s = self.starts[i]
            drops[i] = sim_mod.settle_drop(self.x0[i], self.u0[i], s.model, s.env)
        xs = self.x0.copy()
        us = self.u0.copy()
        for i, d in drops.items():
            xs[i], us[i] = d.x, d.u
        moving = np.zeros(len(self), dtype=np.bool_)
        moving[ground] = True
        args = (self.model, self.lanes, self.env, moving, self.dt_s)
        steps = sim_mod.settle_steps(self.dt_s)
        no_out = np.empty((len(self), 0))
        advance, _ = self._kernels()
        advance(xs, us, np.zeros_like(xs), *args, steps, integrators.RK4, 1, no_out)
        for i, d in drops.items():
            self.x0[i] = sim_mod.settle_finish(xs[i], d, self.starts[i].env)

    def _kernels(self):
        """(advance, outputs): spread over the cores from PARALLEL_MIN_VEHICLES lanes on
        (the same arithmetic either way)."""
        if len(self) >= integrators.PARALLEL_MIN_VEHICLES:
            return integrators.advance_lanes_parallel, integrators.outputs_lanes_parallel
        return integrators.advance_lanes, integrators.outputs_lanes

    def step(self, n_steps=1):
        """Advance the active lanes by n_steps steps; the OR of their status bits.
        ``self.out`` then holds the outputs of the state each active lane's last step
        started from (free: the step's own first evaluation)."""
        args = (self.model, self.lanes, self.env, self.active, self.dt_s, int(n_steps))
        tail = (self.method, self.normalize, self.out)
        if self._advance is None:
            self._advance = jit.bind(self._kernels()[0], self.x, self.u, self.dx_prev, *args, *tail)
        return self._advance(self.x, self.u, self.dx_prev, *args, *tail)

    def outputs(self):
        """(N, N_OUT) ``dynamics.O_*`` outputs of every lane for the current state."""
        if self._outputs is None:
            self._outputs = jit.bind(
                self._kernels()[1],
                self.x,
                self.u,
                self.model,
                self.lanes,
                self.env,
                self.out,
            )
        self._outputs(self.x, self.u, self.model, self.lanes, self.env, self.out)
        return self.out

    def reset(self, lanes=None):
        """Lanes (indices or a mask; all when None) back to their start, active."""
        sel = slice(None) if lanes is None else lanes
        self.x[sel] = self.x0[sel]
        self.u[sel] = self.u0[sel]
        self.dx_prev[sel] = 0.0
        self.active[sel] = True

    def t_s(self):
        """(N,) simulated time of each lane, s."""
        return self.x[:, S.TIME]
