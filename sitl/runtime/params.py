"""The simulator's own parameters (the simulation's, shared by all its vehicles; not a
vehicle's): one table per simulation, which MAVLink (PARAM_REQUEST_LIST / _READ /
PARAM_SET, DO_SET_PARAMETER) and Zenoh (the ``params`` queryable) both serve.

SIM_WIND_SPD (m/s, 0..100), SIM_WIND_DIR (deg true the wind blows FROM), SIM_WIND_UP
(m/s, up), SIM_TURB_W20 and SIM_TURB_SIGMA (Dryden intensities, m/s), SIM_TEMP_OFS (K),
SIM_QNH_HPA (sea-level pressure, hPa), SIM_SPEEDUP (0 = as fast as possible), SIM_PAUSE
(0 or 1), SIM_CTRL_TMO (control-source timeout, s), and read-only SIM_DT (s) and
SIM_RATE_HZ. The wind and atmosphere ones write the environment's arrays in place
(between two physics steps: the caller holds the loop's lock). A value that is not
finite, out of range, not allowed (SIM_SPEEDUP 0 < v < 0.01, SIM_PAUSE other than 0 or
1) or read-only is refused with the reason; :meth:`SimParams.set_many` refuses all of a
set when one is refused.
"""

import math

from sitl.physics.environment import E_DT_K, E_P_RATIO
from sitl.physics.environment import wind as W

PARAM_NAMES = (
    "SIM_WIND_SPD",
    "SIM_WIND_DIR",
    "SIM_WIND_UP",
    "SIM_TURB_W20",
    "SIM_TURB_SIGMA",
    "SIM_TEMP_OFS",
    "SIM_QNH_HPA",
    "SIM_SPEEDUP",
    "SIM_PAUSE",
    "SIM_CTRL_TMO",
    "SIM_DT",
    "SIM_RATE_HZ",
)
"""The parameters, in index order."""

QNH_HPA = 1013.25
"""Standard sea-level pressure, hPa: SIM_QNH_HPA is this times the environment's ratio."""


class Param:
    """One parameter: ``get()`` -> float; ``set(v)`` -> the value now in force (None:
    read-only); ``lo``..``hi`` its range; ``allowed(v)`` -> None or why ``v`` is not."""

    def __init__(self, name, doc, get, set=None, lo=-math.inf, hi=math.inf, allowed=None):
        self.name = name
        self.doc = doc
        self.get = get
        self.set = set
        self.lo = lo
        self.hi = hi
        self.allowed = allowed


class SimParams:
    """The parameter table of ``sim``; ``loop`` (speed-up, pause, frame rate) and
    ``arbiter`` (control timeout) may be None, their parameters then read-only (speed-up
    1, the others 0)."""

    def __init__(self, sim, loop=None, arbiter=None):
        self.sim = sim
        self.loop = loop
        self.arbiter = arbiter if arbiter is not None else getattr(loop, "arbiter", None)
        w = sim.env.wind
        self._wind = {
            "spd": math.hypot(w[W.W_N], w[W.W_E]),
            "dir": math.degrees(math.atan2(-w[W.W_E], -w[W.W_N])) % 360.0,
            "up": -w[W.W_D] + 0.0,
        }
        if self._wind["spd"] == 0.0:
            self._wind["dir"] = 0.0
        self.params = self._table()
        assert tuple(p.name for p in self.params) == PARAM_NAMES
        self._index = {p.name: i for i, p in enumerate(self.params)}

    def index(self, name):
        """The index of parameter ``name``, or None."""
        return self._index.get(name)

    def refusal(self, index, value):
        """None if ``value`` can be set on parameter ``index``, else (reason, why): reason
        "out_of_range" or "bad_value" (the drop reasons of the bridges), why a phrase."""
        p = self.params[index]
        if p.set is None:
            return "bad_value", "read-only"
        v = float(value)
        if not math.isfinite(v):
            return "bad_value", "not a finite number"
        if not p.lo <= v <= p.hi:
            return "out_of_range", f"outside {p.lo:g}..{p.hi:g}"
        why = p.allowed(v) if p.allowed is not None else None
        return None if why is None else ("bad_value", why)

    def set(self, index, value):
        """Set parameter ``index``; returns (ok, value in force, reason)."""
        p = self.params[index]
        refused = self.refusal(index, value)
        if refused is not None:
            return False, p.get(), refused[1]
        return True, p.set(float(value)), ""

    def set_many(self, values):
        """Set {name: value}, all or none: returns {name: value in force}, or raises
        ValueError naming the first parameter refused (and why) with nothing changed."""
        for name, value in values.items():
            i = self.index(name)
            if i is None:
                raise ValueError(f"unknown parameter {name!r} (known: {', '.join(PARAM_NAMES)})")
            refused = self.refusal(i, value)
            if refused is not None:
                raise ValueError(f"{name} = {value!r}: {refused[1]}")
        return {name: self.set(self.index(name), value)[1] for name, value in values.items()}

    # ------------------------------------------------------------------- the table
    def _set_wind(self, which):
        def setter(v):
            self._wind[which] = v % 360.0 if which == "dir" else v
            wn, we, wd = W.wind_from_to_ned(self._wind["spd"], self._wind["dir"], self._wind["up"])
            env = self.sim.env
            env.wind[W.W_N], env.wind[W.W_E], env.wind[W.W_D] = wn, we, wd
            return self._wind[which]

        return setter

    def _table(self):
        env, loop, arbiter = self.sim.env, self.loop, self.arbiter

        def set_env(index, scale=1.0):
            def setter(v):
                env.params[index] = v / scale
                return v

            return setter

        def set_wind_index(index):
            def setter(v):
                env.wind[index] = v
                return v

            return setter

        def get_speedup():
            if loop is None:
                return 1.0
            return 0.0 if math.isinf(loop.speedup) else loop.speedup

        def set_speedup(v):
            loop.set_speedup(math.inf if v == 0.0 else v)
            return v

        def set_pause(v):
            (loop.pause if v else loop.resume)()
            return v

        def set_timeout(v):
            arbiter.timeout_s = v
            return v

        has_loop = loop is not None
        return [
            Param(
                "SIM_WIND_SPD",
                "wind speed, m/s",
                lambda: self._wind["spd"],
                self._set_wind("spd"),
                0.0,
                100.0,
            ),
            Param(
                "SIM_WIND_DIR",
                "direction the wind blows from, deg true",
                lambda: self._wind["dir"],
                self._set_wind("dir"),
                -360.0,
                360.0,
            ),
            Param(
                "SIM_WIND_UP",
                "vertical wind, m/s up",
                lambda: self._wind["up"],
                self._set_wind("up"),
                -50.0,
                50.0,
            ),
            Param(
                "SIM_TURB_W20",
                "Dryden low-altitude intensity (wind at 20 ft), m/s",
                lambda: env.wind[W.W_TURB_W20_MPS],
                set_wind_index(W.W_TURB_W20_MPS),
                0.0,
                50.0,
            ),
            Param(
                "SIM_TURB_SIGMA",
                "Dryden medium/high-altitude sigma, m/s",
                lambda: env.wind[W.W_TURB_SIGMA_HIGH_MPS],
                set_wind_index(W.W_TURB_SIGMA_HIGH_MPS),
                0.0,
                20.0,
            ),
            Param(
                "SIM_TEMP_OFS",
                "temperature offset at every altitude, K",
                lambda: env.params[E_DT_K],
                set_env(E_DT_K),
                -100.0,
                100.0,
            ),
            Param(
                "SIM_QNH_HPA",
                "sea-level pressure, hPa",
                lambda: env.params[E_P_RATIO] * QNH_HPA,
                set_env(E_P_RATIO, QNH_HPA),
                800.0,
                1100.0,
            ),
            Param(
                "SIM_SPEEDUP",
                "times real time (0: as fast as possible)",
                get_speedup,
                set_speedup if has_loop else None,
                0.0,
                1000.0,
                lambda v: (
                    "SIM_SPEEDUP is 0 (as fast as possible) or 0.01..1000"
                    if 0.0 < v < 0.01
                    else None
                ),
            ),
            Param(
                "SIM_PAUSE",
                "1 paused, 0 running",
                lambda: 1.0 if has_loop and loop.paused else 0.0,
                set_pause if has_loop else None,
                0.0,
                1.0,
                lambda v: "SIM_PAUSE is 0 or 1" if v not in (0.0, 1.0) else None,
            ),
            Param(
                "SIM_CTRL_TMO",
                "control source timeout, s",
                lambda: arbiter.timeout_s if arbiter is not None else 0.0,
                set_timeout if arbiter is not None else None,
                0.1,
                60.0,
            ),
            Param("SIM_DT", "physics time step, s", lambda: self.sim.dt_s),
            Param(
                "SIM_RATE_HZ",
                "output frame rate, Hz",
                lambda: loop.rate_hz if has_loop else 0.0,
            ),
        ]
