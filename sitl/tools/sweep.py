"""Monte-Carlo sweeps: one scenario, distributions over its keys, N runs, one row each.

A sweep file (TOML) says what to fly, what to vary and what to measure::

    name = "C172 take-off distance"
    scenario = "default"            # scenario name or file (relative to this file)
    vehicle = "c172"                # optional: replaces the scenario's vehicle
    start = "runway"                # optional: runway | air (as sitl run --start)
    runs = 1000
    seed = 1                        # the sweep's seed; run k's seeds derive from (seed, k)
    duration_s = 60.0               # simulated time of a run, at most
    stop = "h_agl_m > 20"           # optional: a run ends when this holds
    batch_size = 500                # runs stepped together (arrays: ~5 kB a run)

    [controls]                      # pilot inputs from t = 0 (sitl.physics.controls names)
    throttle = 1.0
    parking_brake = 0.0

    [[pilot]]                       # a control law, applied every step once `when` held
    control = "pitch"
    when = "airspeed_mps > 28"      # optional; latched: from the first time it holds
    value = 0.0                     # u = value + gain (target - hold) - damp_gain damp
    hold = "pitch_deg"              # optional, with target and gain
    target = 8.0
    gain = 0.06
    damp = "q_radps"                # optional, with damp_gain
    damp_gain = 0.3

    manoeuvres = ["3211-elevator,amplitude=0.1,start_s=5"]   # optional, added to the
                                    # controls (sitl.tools.manoeuvre: doublet | 3211 on
                                    # elevator | aileron | rudder | throttle)
    [fail]
    engine_s = 30.0                 # optional: the engine fails at this time (magnetos off)

    [[vary]]                        # one per varied input
    key = "vehicle.controls.payload_kg"
    dist = "uniform"                # uniform (low, high) | normal (mean, std, min?, max?)
    low = 0.0                       #   | choice (values, weights?) | grid (values)
    high = 200.0

    [[metric]]
    name = "takeoff_distance_m"
    event = "h_agl_m > 15"          # first time this holds (VAR OP NUMBER [and ...])
    value = "dist_m"                # what is recorded then (default t_s)
    after = "liftoff_s"             # optional: only after that event metric happened
    [[metric]]
    name = "max_load_factor"
    max = "load_factor"             # or min = VAR, or end = VAR (at the run's end)

Keys: ``model.<key>`` is a key of the vehicle file (``model.mass.cg_m[0]``);
``controls.<name>``, ``fail.engine_s``, ``pilot[i].<field>`` (value, target, gain,
damp_gain) and ``manoeuvre[i].<field>`` (amplitude, pulse_s, start_s) are the sweep's own;
any other key is the scenario file's (``wind.speed_mps``, ``wind.from_deg``,
``turbulence.w20_mps``, ``atmosphere.temperature_offset_K``, ``origin.ground_slope_deg``,
``vehicle.initial.yaw_deg``, ``vehicle.controls.payload_kg``...). Grid axes form their
Cartesian product; run k takes grid point k mod its size. A run's random draws and its
scenario seed (turbulence, sensors) come from (sweep seed, k) alone, and a run's
arithmetic does not depend on the batch (``sitl.runtime.batch``), so run k is bit for bit
the same flown alone, in any batch or on any worker.

Variables (per step): the log's outputs (``dynamics.OUTPUT_COLUMNS``: airspeed_mps,
alpha_deg, wow, n_m, ...) and ``t_s``; ``h_agl_m`` (height above the ground plane, flat
Earth); ``dist_m`` (horizontal distance from the start), ``along_m`` and ``cross_m``
(along the start heading and to its right); ``heading_change_deg`` (heading minus the
start heading, -180..180, positive to the right); ``load_factor`` (-az/g, g units);
``sink_mps`` (the vertical speed, positive down, m/s); ``scrapes`` (how many times a
contact other than a wheel touched the ground); ``prop_strike`` (1 once the propeller has
struck the ground, else 0).
"""

import argparse
import dataclasses
import functools
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl.physics import controls, dynamics, gear
from sitl.physics import state as S
from sitl.physics.units import G0_MPS2
from sitl.runtime import batch as batch_mod
from sitl.runtime import scenario as scenario_mod
from sitl.runtime import vehicle_file
from sitl.runtime.config import ConfigError, Section, load_toml
from sitl.tools import manoeuvre

DISTRIBUTIONS = ("uniform", "normal", "choice", "grid")
OPS = {">": np.greater, ">=": np.greater_equal, "<": np.less, "<=": np.less_equal}
DERIVED = (
    "t_s",
    "h_agl_m",
    "dist_m",
    "along_m",
    "cross_m",
    "heading_change_deg",
    "load_factor",
    "sink_mps",
    "scrapes",
    "prop_strike",
)
VARIABLES = tuple(dynamics.OUTPUT_COLUMNS) + DERIVED
_OUT_INDEX = {name: i for i, name in enumerate(dynamics.OUTPUT_COLUMNS)}
SWEEP_DIR = Path(__file__).resolve().parents[1] / "sweeps"
SEED_BITS = 53
"""A run's scenario seed is an integer below 2**53 (a scenario's seed is held in a float)."""


@dataclass
class Vary:
    key: str
    dist: str
    args: dict


@dataclass
class Condition:
    """``VAR OP NUMBER`` terms joined by ``and``."""

    text: str
    terms: list

    def holds(self, values):
        ok = None
        for var, op, number in self.terms:
            t = OPS[op](values[var], number)
            ok = t if ok is None else ok & t
        return ok


@dataclass
class Pilot:
    control: int
    when: Condition | None
    value: float = 0.0
    hold: str | None = None
    target: float = 0.0
    gain: float = 0.0
    damp: str | None = None
    damp_gain: float = 0.0


@dataclass
class Metric:
    name: str
    kind: str  # event | max | min | end
    var: str
    event: Condition | None = None
    after: str | None = None


@dataclass
class Sweep:
    """A sweep file, read and checked (see the module's docstring)."""

    file: Path
    name: str
    scenario: str
    vehicle: str | None
    start: str | None
    runs: int
    seed: int
    duration_s: float
    stop: Condition | None
    batch_size: int
    controls: dict
    pilots: list
    fail_engine_s: float | None
    manoeuvres: list = field(default_factory=list)
    vary: list = field(default_factory=list)
    metrics: list = field(default_factory=list)

    @property
    def grid_size(self):
        """Points of the grid axes' Cartesian product (1 without grid axes)."""
        return math.prod(len(v.args["values"]) for v in self.vary if v.dist == "grid")

    def grid_point(self, k):
        """{key: value} of the grid axes at point k mod grid_size, in the order of
        itertools.product over the axes in file order (the last axis fastest)."""
        index = k % self.grid_size
        point = {}
        for v in reversed([v for v in self.vary if v.dist == "grid"]):
            index, i = divmod(index, len(v.args["values"]))
            point[v.key] = v.args["values"][i]
        return point


def _condition(sec, name):
    text = sec.string(name)
    terms = []
    for part in text.split(" and "):
        words = part.split()
        if len(words) == 3 and words[0] not in VARIABLES:
            raise sec.error(
                name, text, f"unknown variable {words[0]!r}; known: {', '.join(VARIABLES)}"
            )
        if len(words) != 3 or words[1] not in OPS:
            raise sec.error(
                name,
                text,
                "expected VAR OP NUMBER [and VAR OP NUMBER ...] with OP one of "
                f"{' '.join(OPS)} and VAR a variable (e.g. h_agl_m, airspeed_mps, wow)",
            )
        try:
            number = float(words[2])
        except ValueError:
            raise sec.error(name, text, f"{words[2]!r} is not a number") from None
        terms.append((words[0], words[1], number))
    return Condition(text, terms)


def _variable(sec, name):
    var = sec.string(name)
    if var not in VARIABLES:
        raise sec.error(name, var, f"unknown variable; known: {', '.join(VARIABLES)}")
    return var


NORMAL_MASS_MIN = 0.01
"""A truncated normal must keep at least this share of its draws (they are redrawn)."""


def _normal_mass(mean, std, lo, hi):
    """Probability that a normal (mean, std) draw lies in lo..hi (std 0: the mean's)."""
    if std == 0.0:
        return 1.0 if lo <= mean <= hi else 0.0

    def cdf(x):
        return 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))

    return cdf(hi) - cdf(lo)


def _vary(sec):
    key = sec.string("key")
    dist = sec.choice("dist", DISTRIBUTIONS)
    if dist == "uniform":
        args = {"low": sec.number("low"), "high": sec.number("high")}
        if not args["low"] <= args["high"]:
            raise sec.error("high", args["high"], f"below low = {args['low']}")
    elif dist == "normal":
        args = {"mean": sec.number("mean"), "std": sec.number("std", lo=0.0)}
        args["min"] = sec.number("min") if sec.has("min") else -math.inf
        args["max"] = sec.number("max") if sec.has("max") else math.inf
        if not args["min"] < args["max"]:
            raise sec.error("max", args["max"], f"not above min = {args['min']}")
        kept = _normal_mass(args["mean"], args["std"], args["min"], args["max"])
        if kept < NORMAL_MASS_MIN:
            raise sec.error(
                "min" if args["min"] > args["mean"] else "max",
                args["min"] if args["min"] > args["mean"] else args["max"],
                f"min..max keeps {kept:.2g} of the normal's draws (mean {args['mean']:g}, "
                f"std {args['std']:g}): widen min..max or move the mean",
            )
    else:
        values = sec.raw("values")
        if not isinstance(values, list) or not values:
            raise sec.error("values", values, "expected a non-empty list")
        args = {"values": values}
        if dist == "choice" and sec.has("weights"):
            w = sec.vector("weights", len(values))
            if min(w) < 0.0 or not sum(w) > 0.0:
                raise sec.error("weights", w, "expected weights >= 0 with a positive sum")
            args["weights"] = [x / sum(w) for x in w]
    sec.close()
    return Vary(key, dist, args)


def _pilot(sec):
    name = sec.choice("control", tuple(controls.NAMES))
    p = Pilot(controls.NAMES[name], _condition(sec, "when") if sec.has("when") else None)
    p.value = sec.number("value", 0.0)
    if sec.has("hold"):
        p.hold, p.target, p.gain = _variable(sec, "hold"), sec.number("target"), sec.number("gain")
    if sec.has("damp"):
        p.damp, p.damp_gain = _variable(sec, "damp"), sec.number("damp_gain")
    sec.close()
    return p


def _metric(sec, names, varied):
    name = sec.string("name")
    if name in names or name in ("run", "seed", "status", "t_end_s"):
        raise sec.error("name", name, "a metric of that name (or a result column) exists")
    if name in varied:
        raise sec.error("name", name, "a varied key has that name: its inputs' column")
    kind = sec.exclusive("event", "max", "min", "end")
    if kind == "event":
        m = Metric(name, "event", "t_s", _condition(sec, "event"))
        if sec.has("value"):
            m.var = _variable(sec, "value")
    else:
        m = Metric(name, kind, _variable(sec, kind))
    if sec.has("after"):
        after = sec.string("after")
        if names.get(after) != "event":
            raise sec.error("after", after, "expected the name of an event metric above")
        m.after = after
    sec.close()
    return m


def load(path):
    """Read and check a sweep file; ConfigError names the file, key and value."""
    path = Path(path).resolve()
    top = Section(load_toml(path), path)
    scenario = top.string("scenario")
    here = path.parent / scenario
    sw = Sweep(
        file=path,
        name=top.string("name", path.stem),
        scenario=str(here) if here.is_file() else scenario,
        vehicle=top.string("vehicle") if top.has("vehicle") else None,
        start=top.choice("start", ("runway", "air")) if top.has("start") else None,
        runs=top.integer("runs", 0, lo=0, hi=10**9),
        seed=top.integer("seed", 1, lo=0, hi=2**63 - 1),
        duration_s=top.number("duration_s", lo=0.0, lo_open=True),
        stop=_condition(top, "stop") if top.has("stop") else None,
        batch_size=top.integer("batch_size", 500, lo=1, hi=10**6),
        controls={},
        pilots=[],
        fail_engine_s=None,
    )
    ctl = top.section("controls", {})
    for name in list(ctl.data):
        if name not in controls.NAMES:
            raise ctl.error(
                name, ctl.data[name], f"unknown control; known: {', '.join(controls.NAMES)}"
            )
        lo, hi = controls.RANGES[controls.NAMES[name]]
        sw.controls[name] = ctl.number(name, lo=float(lo), hi=float(hi))
    ctl.close()
    sw.pilots = [_pilot(s) for s in top.sections("pilot")]
    if top.has("manoeuvres"):
        specs = top.raw("manoeuvres")
        if not isinstance(specs, list) or not all(isinstance(x, str) for x in specs):
            raise top.error("manoeuvres", specs, "expected a list of strings")
        try:
            sw.manoeuvres = manoeuvre.schedule(specs)
        except ValueError as e:
            raise top.error("manoeuvres", specs, str(e)) from None
    fail = top.section("fail", {})
    if fail.has("engine_s"):
        sw.fail_engine_s = fail.number("engine_s", lo=0.0)
    fail.close()
    for s in top.sections("vary"):
        v = _vary(s)
        if any(v.key == w.key for w in sw.vary):
            raise s.error("key", v.key, "varied twice")
        sw.vary.append(v)
    for v in sw.vary:
        _check_own_key(sw, v.key, v.args)
    names = {}
    for s in top.sections("metric"):
        m = _metric(s, names, {v.key for v in sw.vary})
        names[m.name] = m.kind
        sw.metrics.append(m)
    if not sw.metrics:
        raise top.error("metric", None, "a sweep needs at least one [[metric]]")
    top.close()
    if sw.runs == 0:
        if not any(v.dist == "grid" for v in sw.vary):
            raise ConfigError(path, "runs", 0, "give runs (or grid axes to count them)")
        sw.runs = sw.grid_size
    # The first run's scenario, to find a bad key, vehicle or scenario now, not per run;
    # then each varied key at its distribution's extremes (every value of a list), so
    # that a value the scenario or vehicle refuses is found before anything flies.
    first = inputs(sw, 0)
    cache = _VehicleCache()
    try:
        _scenario_of(sw, first, cache)
    except ConfigError as e:
        if e.file == str(path):
            raise
        raise ConfigError(path, "(run 0)", first, f"its scenario is refused: {e}") from None
    for i, v in enumerate(sw.vary):
        for value in _extremes(v):
            try:
                _check_value(sw, v.key, value)
                _scenario_of(sw, {**first, v.key: value}, cache)
            except ConfigError as e:
                raise ConfigError(
                    path,
                    f"vary[{i}] (key {v.key!r})",
                    value,
                    f"a value its {v.dist} distribution gives is refused: {e.problem}",
                ) from None
    return sw


EXTREME_STD = 6.0
"""An unbounded normal's extremes checked at load: mean +- this many std."""


def _extremes(v):
    """The values of a varied key checked before a sweep flies: a list's every value,
    a uniform's ends, a normal's bounds (or mean +- EXTREME_STD std where unbounded)."""
    a = v.args
    if v.dist in ("grid", "choice"):
        return list(a["values"])
    if v.dist == "uniform":
        return [a["low"], a["high"]]
    lo = max(a["min"], a["mean"] - EXTREME_STD * a["std"])
    hi = min(a["max"], a["mean"] + EXTREME_STD * a["std"])
    return [lo, hi]


def _check_value(sweep, key, value):
    """ConfigError for a value of one of the sweep's own keys that is not a number (or
    a control's beyond its range)."""
    if not key.startswith(("controls.", "fail.", *INDEXED_PREFIXES)):
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(sweep.file, key, value, "expected a finite number")
    if key.startswith("controls."):
        lo, hi = controls.RANGES[controls.NAMES[key[len("controls.") :]]]
        if not lo <= value <= hi:
            raise ConfigError(sweep.file, key, value, f"outside {lo:g}..{hi:g}")
    elif key == "fail.engine_s" and value < 0.0:
        raise ConfigError(sweep.file, key, value, "must be >= 0")


def run_seed(sweep_seed, k):
    """Run k's scenario seed, from the sweep's seed and k only (below 2**SEED_BITS)."""
    state = np.random.SeedSequence([int(sweep_seed), int(k), 0]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(64 - SEED_BITS))


def inputs(sweep, k):
    """Run k's varied inputs {key: value}: grid point k mod the grid's size, and one
    draw of every random distribution from run k's own stream."""
    rng = np.random.default_rng(np.random.SeedSequence([int(sweep.seed), int(k), 1]))
    point = sweep.grid_point(k)
    values = {}
    for v in sweep.vary:
        a = v.args
        if v.dist == "grid":
            values[v.key] = point[v.key]
        elif v.dist == "uniform":
            values[v.key] = float(rng.uniform(a["low"], a["high"]))
        elif v.dist == "normal":
            # Truncated by redrawing (at most 1000 tries, then clipped).
            for _ in range(1000):
                x = float(rng.normal(a["mean"], a["std"]))
                if a["min"] <= x <= a["max"]:
                    break
            values[v.key] = min(max(x, a["min"]), a["max"])
        else:
            i = int(rng.choice(len(a["values"]), p=a.get("weights")))
            values[v.key] = a["values"][i]
    return values


class _VehicleCache:
    """Vehicle files loaded once per (file, overrides)."""

    def __init__(self):
        self.loaded = {}

    def load(self, name, relative_to=None, overrides=None):
        """``vehicle_file.load`` of name with overrides {dotted key: value}, cached."""
        path = vehicle_file.resolve(name, relative_to)
        key = (str(path), tuple(sorted((overrides or {}).items())))
        if key not in self.loaded:
            self.loaded[key] = vehicle_file.load(path, overrides=overrides)
        return self.loaded[key]


INDEXED = {
    "pilot": ("value", "target", "gain", "damp_gain"),
    "manoeuvre": ("amplitude", "pulse_s", "start_s"),
}
"""The sweep's own lists whose entries' fields can be varied: ``pilot[i].gain``..."""
INDEXED_PREFIXES = tuple(f"{name}[" for name in INDEXED)


OWN_PREFIXES = ("model.", "controls.", "fail.", *INDEXED_PREFIXES)
"""Keys that are not the scenario file's: the vehicle file's (``model.``) and the sweep's."""


def _check_own_key(sweep, key, value):
    """ConfigError naming the sweep file for a sweep key (controls., fail., pilot[i].,
    manoeuvre[i].) that names nothing; scenario and vehicle keys are checked by loading."""
    if key.startswith(INDEXED_PREFIXES):
        _indexed(sweep, key, value)
    elif key.startswith("controls.") and key[len("controls.") :] not in controls.NAMES:
        raise ConfigError(
            sweep.file, key, value, f"unknown control; known: {', '.join(controls.NAMES)}"
        )
    elif key.startswith("fail.") and key != "fail.engine_s":
        raise ConfigError(sweep.file, key, value, "the failure keys are: fail.engine_s")


def _scenario_of(sweep, values, cache, seed=None):
    """A run's one-vehicle scenario, with the scenario and vehicle keys of ``values``
    and its scenario seed (``simulation.seed``) when given."""
    scen = {k: v for k, v in values.items() if not k.startswith(OWN_PREFIXES)}
    if seed is not None:
        scen["simulation.seed"] = seed
    model = {k[len("model.") :]: v for k, v in values.items() if k.startswith("model.")}
    return scenario_mod.load(
        sweep.scenario,
        vehicle=sweep.vehicle,
        start=sweep.start,
        vehicles=1,
        overrides=scen,
        load_vehicle=functools.partial(cache.load, overrides=model),
    )


def _indexed(sweep, key, value):
    """(list name, index, field) of a key such as ``pilot[0].target``; ConfigError
    naming the sweep file when there is no such entry or field."""
    name, _, rest = key.partition("[")
    i, _, fld = rest.partition("].")
    entries = sweep.pilots if name == "pilot" else sweep.manoeuvres
    if not i.isdigit() or int(i) >= len(entries) or fld not in INDEXED[name]:
        fields = "|".join(INDEXED[name])
        raise ConfigError(
            sweep.file, key, value, f"expected {name}[i].{fields}, i below {len(entries)}"
        )
    return name, int(i), fld


@dataclass
class RunPlan:
    """What run k flies: its inputs, scenario seed, controls, pilots and failure time."""

    k: int
    values: dict
    seed: int
    controls: dict
    pilots: list
    fail_engine_s: float | None
    manoeuvres: list


def plan(sweep, k):
    """Run k's :class:`RunPlan`: the sweep's controls, pilots, manoeuvres and failure
    time with run k's varied values in them."""
    values = inputs(sweep, k)
    ctl = dict(sweep.controls)
    pilots = [Pilot(**vars(p)) for p in sweep.pilots]
    mans = list(sweep.manoeuvres)
    fail_s = sweep.fail_engine_s
    for key, v in values.items():
        if key.startswith("controls."):
            ctl[key[len("controls.") :]] = float(v)
        elif key == "fail.engine_s":
            fail_s = float(v)
        elif key.startswith(INDEXED_PREFIXES):
            name, i, fld = _indexed(sweep, key, v)
            if name == "pilot":
                setattr(pilots[i], fld, float(v))
            else:
                mans[i] = dataclasses.replace(mans[i], **{fld: float(v)})
    return RunPlan(k, values, run_seed(sweep.seed, k), ctl, pilots, fail_s, mans)


def _manoeuvre_input(kind, amplitude, pulse_s, start_s, t_s):
    """(N,) input of one manoeuvre per lane (arrays of its amplitude, pulse and start,
    s) at times t_s (N,), as ``manoeuvre.Manoeuvre.value``."""
    s = t_s - start_s
    out = np.zeros_like(t_s)
    edge = 0
    for n, sign in manoeuvre.PATTERNS[kind]:
        inside = (s >= edge * pulse_s) & (s < (edge + n) * pulse_s)
        out = np.where(inside, sign * amplitude, out)
        edge += n
    return out


def _variables(b, out, x, origin):
    """{name: (N,) array} of every variable of batch b's lanes at states x (N, NX) with
    outputs out (N, N_OUT); ``origin`` (N, 3) the start's north, east (m) and heading (rad)."""
    vals = {name: out[:, i] for name, i in _OUT_INDEX.items()}
    vals["t_s"] = x[:, S.TIME]
    g = b.ground[:, 0, :]
    n, e = out[:, dynamics.O_N_M], out[:, dynamics.O_E_M]
    h_ground = (
        g[:, gear.GR_H_MSL_M]
        + (
            g[:, gear.GR_NORMAL_N] * (n - g[:, gear.GR_POINT_N_M])
            + g[:, gear.GR_NORMAL_N + 1] * (e - g[:, gear.GR_POINT_E_M])
        )
        / g[:, gear.GR_NORMAL_N + 2]
    )
    vals["h_agl_m"] = out[:, dynamics.O_H_MSL_M] - h_ground
    dn, de = n - origin[:, 0], e - origin[:, 1]
    vals["dist_m"] = np.hypot(dn, de)
    c, s = np.cos(origin[:, 2]), np.sin(origin[:, 2])
    vals["along_m"] = dn * c + de * s
    vals["cross_m"] = -dn * s + de * c
    dpsi = np.radians(out[:, dynamics.O_YAW_DEG]) - origin[:, 2]
    vals["heading_change_deg"] = np.degrees(np.arctan2(np.sin(dpsi), np.cos(dpsi)))
    vals["load_factor"] = -out[:, dynamics.O_AZ_B_MPS2] / G0_MPS2
    vals["sink_mps"] = out[:, dynamics.O_VD_MPS]
    vals["scrapes"] = x[:, S.SCRAPE_EVENTS]
    vals["prop_strike"] = S.flagged(x, S.STATUS_PROP_STRIKE) * 1.0
    return vals


def fly_batch(sweep, ks, progress=None):
    """Fly runs ``ks`` (run indices) of ``sweep``; returns their result rows (dicts), in
    the order of ks. Runs whose vehicle tables differ fly in batches of their own."""
    cache = _VehicleCache()
    plans = [plan(sweep, k) for k in ks]
    starts = []
    for p in plans:
        try:
            sc = _scenario_of(sweep, p.values, cache, p.seed)
        except ConfigError as e:
            raise ConfigError(
                sweep.file, f"(run {p.k})", p.values, f"its scenario is refused: {e}"
            ) from None
        spec = sc.vehicles[0]
        spec.initial.controls = {**spec.initial.controls, **p.controls}
        st = batch_mod.Start(sc)
        for name, value in p.controls.items():  # also over a trimmed start's controls
            st.u[controls.NAMES[name]] = value
        starts.append(st)
    rows = {}
    groups = []
    for i, st in enumerate(starts):
        for grp in groups:
            if batch_mod.same_structure(starts[grp[0]], st):
                grp.append(i)
                break
        else:
            groups.append([i])
    for grp in groups:
        for i, row in zip(
            grp,
            _fly(sweep, [plans[i] for i in grp], [starts[i] for i in grp], progress),
            strict=True,
        ):
            rows[i] = row
    return [rows[i] for i in range(len(plans))]


def _fly(sweep, plans, starts, progress):
    b = batch_mod.Batch(starts)
    n = len(b)
    out = b.outputs()
    origin = np.column_stack(
        [out[:, dynamics.O_N_M], out[:, dynamics.O_E_M], np.radians(out[:, dynamics.O_YAW_DEG])]
    )
    steps = max(1, round(sweep.duration_s / b.dt_s))
    latched = [np.zeros(n, dtype=bool) for _ in plans[0].pilots]
    fail_s = np.array([math.inf if p.fail_engine_s is None else p.fail_engine_s for p in plans])
    par = {
        f: np.array(
            [[getattr(p.pilots[j], f) for j in range(len(p.pilots))] for p in plans]
        ).reshape(n, -1)
        for f in ("value", "target", "gain", "damp_gain")
    }
    result = {m.name: np.full(n, np.nan) for m in sweep.metrics}
    happened = {m.name: np.zeros(n, dtype=bool) for m in sweep.metrics if m.kind == "event"}
    status = np.zeros(n, dtype=np.int64)
    t_end = np.zeros(n)

    def observe(vals, live):
        for m in sweep.metrics:
            v = vals[m.var]
            ok = live.copy()
            if m.after is not None:
                ok &= happened[m.after]
            if m.kind == "event":
                new = ok & ~happened[m.name] & m.event.holds(vals)
                result[m.name][new] = v[new]
                happened[m.name] |= new
            elif m.kind in ("max", "min"):
                r = result[m.name]
                better = np.greater if m.kind == "max" else np.less
                upd = ok & (np.isnan(r) | better(v, r))
                r[upd] = v[upd]
            else:
                result[m.name][live] = v[live]

    # Each step's own first evaluation gives the outputs of the state it starts from
    # (b.out): the metrics see every state; the pilot acts on the state one step before,
    # as a controller sampled at the physics rate would.
    vals = _variables(b, out, b.x, origin)
    base = b.u.copy()  # the controls before the manoeuvres are added
    mans = []  # (kind, control index, (N,) amplitude, pulse_s, start_s) each
    for j, m in enumerate(plans[0].manoeuvres):
        fields = ("amplitude", "pulse_s", "start_s")
        per_lane = [np.array([getattr(p.manoeuvres[j], f) for p in plans]) for f in fields]
        mans.append((m.kind, manoeuvre.AXES[m.axis], *per_lane))
    for _ in range(steps):
        live = b.active.copy()
        for j, p in enumerate(plans[0].pilots):
            latched[j] |= live & (True if p.when is None else p.when.holds(vals))
            u = par["value"][:, j].copy()
            if p.hold is not None:
                u += par["gain"][:, j] * (par["target"][:, j] - vals[p.hold])
            if p.damp is not None:
                u -= par["damp_gain"][:, j] * vals[p.damp]
            on = latched[j] & live
            base[on, p.control] = u[on]
        cmd = base.copy()
        for kind, j, amplitude, pulse_s, start_s in mans:
            cmd[:, j] += _manoeuvre_input(kind, amplitude, pulse_s, start_s, b.x[:, S.TIME])
        for j in {p.control for p in plans[0].pilots} | {m[1] for m in mans}:
            lo, hi = controls.RANGES[j]
            b.u[live, j] = np.clip(cmd[live, j], lo, hi)
        failed = b.x[:, S.TIME] >= fail_s
        b.u[failed, controls.U_MAGNETOS] = 0.0
        b.u[failed, controls.U_STARTER] = 0.0
        x_before = b.x.copy()
        b.step(1)
        status |= b.x[:, S.STATUS].astype(np.int64)
        vals = _variables(b, b.out, x_before, origin)
        observe(vals, live)
        t_end[live] = vals["t_s"][live]
        stopped = (status & S.STATUS_NONFINITE) != 0
        if sweep.stop is not None:
            stopped |= sweep.stop.holds(vals)
        b.active &= ~stopped
        if progress is not None:
            progress(int((live & ~b.active).sum()))
        if not b.active.any():
            break
    if b.active.any():  # the runs that flew their whole duration: their last state
        live = b.active.copy()
        vals = _variables(b, b.outputs(), b.x, origin)
        observe(vals, live)
        t_end[live] = vals["t_s"][live]
        if progress is not None:
            progress(int(live.sum()))
    rows = []
    for i, p in enumerate(plans):
        row = {"run": p.k, "seed": p.seed}
        row.update(p.values)
        for m in sweep.metrics:
            row[m.name] = float(result[m.name][i])
        row["t_end_s"] = float(t_end[i])
        row["status"] = "nonfinite" if status[i] & S.STATUS_NONFINITE else "ok"
        rows.append(row)
    return rows


def batches(sweep, runs=None):
    """The run indices of each batch: consecutive runs, batch_size at a time."""
    n = sweep.runs if runs is None else runs
    return [list(range(a, min(a + sweep.batch_size, n))) for a in range(0, n, sweep.batch_size)]


def same_row(a, b):
    """True when two result rows have the same columns and values, NaN equal to NaN
    (an event that never happened): what "bit for bit the same run" means for rows."""
    return a.keys() == b.keys() and all(
        x == y
        or (isinstance(x, float) and math.isnan(x) and isinstance(y, float) and math.isnan(y))
        for x, y in zip(a.values(), b.values(), strict=True)
    )


def columns(sweep):
    """The result table's columns, in order: run, seed, the varied keys, the metrics,
    t_end_s (simulated time flown, s) and status (ok | nonfinite)."""
    return [
        "run",
        "seed",
        *(v.key for v in sweep.vary),
        *(m.name for m in sweep.metrics),
        "t_end_s",
        "status",
    ]


def write_parquet(sweep, rows, path):
    """Rows (dicts, any order) to a Parquet file, one row per run in run order; the
    file's metadata keeps the sweep file's name and text."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r["run"])
    cols = columns(sweep)
    arrays = {}
    for c in cols:
        values = [r[c] for r in rows]
        if c in ("run", "seed"):
            arrays[c] = pa.array(values, pa.int64())
        elif c == "status":
            arrays[c] = pa.array(values, pa.string())
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            arrays[c] = pa.array([float(v) for v in values], pa.float64())
        else:
            arrays[c] = pa.array([str(v) for v in values], pa.string())
    meta = {"sitl.sweep": sweep.name, "sitl.sweep_file": Path(sweep.file).read_text()}
    table = pa.table(arrays).replace_schema_metadata(meta)
    pq.write_table(table, path)
    return table


def summary(sweep, rows):
    """Text table: per metric, how many runs have it, mean, std, min, p5, p50, p95, max."""
    names = ("mean", "std", "min", "p5", "p50", "p95", "max")
    lines = [f"{'metric':<28} {'runs':>6} " + " ".join(f"{n:>11}" for n in names)]
    for m in sweep.metrics:
        v = np.array([r[m.name] for r in rows], dtype=float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            lines.append(f"{m.name:<28} {0:>6}")
            continue
        q = np.percentile(v, [5, 50, 95])
        stats = (v.mean(), v.std(), v.min(), *q, v.max())
        lines.append(f"{m.name:<28} {v.size:>6} " + " ".join(f"{x:>11.4g}" for x in stats))
    bad = sum(r["status"] != "ok" for r in rows)
    lines.append(f"{len(rows)} runs, {bad} stopped for a non-finite state")
    return "\n".join(lines)


def _finish(plt, fig, ax, path):
    """Grid, legend and layout of one plot, written to path; returns path."""
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _file_part(name):
    """A metric's or key's name as part of a file name (what is not a letter, digit,
    '.', '-' or '_' becomes '_')."""
    return re.sub(r"[^\w.-]", "_", name)


def plot(sweep, rows, folder):
    """PNGs in ``folder``: a histogram of each metric (hist_<metric>.png) and a scatter
    of each metric against each numeric varied input (<metric>_vs_<key>.png). Returns
    the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    numeric = [v.key for v in sweep.vary if all(isinstance(r[v.key], (int, float)) for r in rows)]
    for m in sweep.metrics:
        y = np.array([r[m.name] for r in rows], dtype=float)
        ok = np.isfinite(y)
        fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
        ax.hist(
            y[ok],
            bins=min(50, max(5, int(np.sqrt(ok.sum())))),
            color="tab:blue",
            label=f"{ok.sum()} runs",
        )
        ax.set_xlabel(m.name)
        ax.set_ylabel("runs")
        ax.set_title(f"{sweep.name}: {m.name}", fontsize=10)
        paths.append(_finish(plt, fig, ax, folder / f"hist_{_file_part(m.name)}.png"))
        for key in numeric:
            x = np.array([r[key] for r in rows], dtype=float)
            fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
            ax.scatter(x[ok], y[ok], s=6, alpha=0.5, label=f"{ok.sum()} runs")
            ax.set_xlabel(key)
            ax.set_ylabel(m.name)
            ax.set_title(f"{sweep.name}:\n{m.name} against {key}", fontsize=10)
            path = folder / f"{_file_part(m.name)}_vs_{_file_part(key)}.png"
            paths.append(_finish(plt, fig, ax, path))
    return paths


class Progress:
    """A progress bar on stderr: runs done of N, runs per second, time to go."""

    def __init__(self, total, stream=None):
        from tqdm import tqdm

        self.bar = tqdm(
            total=total, unit="run", file=stream or sys.stderr, dynamic_ncols=True, mininterval=0.5
        )

    def __call__(self, n):
        if n:
            self.bar.update(n)

    def close(self):
        self.bar.close()


def run_local(sweep, runs=None, progress=None):
    """Every run of the sweep in this process, batch after batch; their rows."""
    rows = []
    for ks in batches(sweep, runs):
        rows.extend(fly_batch(sweep, ks, progress))
    return rows


def _ray_batch(sweep, ks):
    """A Ray task: one batch of runs, on one core of the worker."""
    import numba

    numba.set_num_threads(1)
    return fly_batch(sweep, ks)


def _check_reachable(address):
    """A HOST:PORT address must accept a TCP connection (Ray itself retries for minutes);
    ConfigError naming it otherwise. "auto" and ray:// addresses are left to Ray."""
    import socket

    if address == "auto" or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError("(command line)", "--ray", address, "expected auto, HOST:PORT or local:N")
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except OSError as e:
        raise ConfigError(
            "(command line)", "--ray", address, f"no Ray cluster answers: {e}"
        ) from None


def run_ray(sweep, address, runs=None, progress=None, max_retries=3):
    """Every run of the sweep as Ray tasks (one per batch) on the Ray cluster at
    ``address`` ("auto", "ray://host:port", "host:port", or "local:N" for a local
    cluster of N CPUs started here). A task whose worker dies is retried (up to
    max_retries). The sweep travels with the tasks; a scenario or vehicle it names by
    path must be at that path on every node. Returns the rows."""
    import ray

    if address.startswith("local:"):
        cpus = address.split(":", 1)[1]
        if not cpus.isdigit() or int(cpus) < 1:
            raise ConfigError("(command line)", "--ray", address, "expected local:N, N >= 1")
        ray.init(num_cpus=int(cpus), include_dashboard=False, log_to_driver=False)
    else:
        _check_reachable(address)
        ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_ray_batch)
        shared = ray.put(sweep)
        pending = {task.remote(shared, ks): len(ks) for ks in batches(sweep, runs)}
        rows = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                try:
                    rows.extend(ray.get(ref))
                except ray.exceptions.RayTaskError as e:
                    if isinstance(e.cause, ConfigError):  # a run's scenario refused
                        raise e.cause from None
                    raise
                n = pending.pop(ref)
                if progress is not None:
                    progress(n)
        return rows
    finally:
        ray.shutdown()


def _add_arguments(ap):
    ap.add_argument("file", help="sweep file (TOML), or a name in sitl/sweeps/")
    ap.add_argument("--runs", type=int, help="fly the first N runs (default: the file's runs)")
    ap.add_argument("--out", default="sweep.parquet", help="results (Parquet), one row per run")
    ap.add_argument("--png", metavar="FOLDER", help="histograms and scatter plots here")
    ap.add_argument("--batch-size", type=int, help="runs stepped together (default: the file's)")
    ap.add_argument(
        "--ray", metavar="ADDRESS", help="run the batches on Ray: auto, HOST:PORT or local:N"
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.set_defaults(func=cmd_sweep)


def add_command(sub):
    """``sitl sweep`` on the CLI's subcommands."""
    _add_arguments(sub.add_parser("sweep", help="Monte-Carlo sweep of a scenario (Parquet)"))


def resolve(name_or_path):
    """A sweep file given by path or by name in ``sitl/sweeps``."""
    for c in (Path(name_or_path), SWEEP_DIR / name_or_path, SWEEP_DIR / f"{name_or_path}.toml"):
        if c.is_file():
            return c.resolve()
    known = ", ".join(sorted(p.stem for p in SWEEP_DIR.glob("*.toml")))
    raise ConfigError(
        "(command line)", "sweep", str(name_or_path), f"no sweep file; known: {known}"
    )


def cmd_sweep(args):
    try:
        sweep = load(resolve(args.file))
    except ConfigError as e:
        print(f"sitl sweep: {e}", file=sys.stderr)
        return 2
    if args.batch_size is not None:
        if args.batch_size < 1:
            print(
                f"sitl sweep: --batch-size {args.batch_size}: expected 1 or more", file=sys.stderr
            )
            return 2
        sweep.batch_size = args.batch_size
    n = sweep.runs if args.runs is None else args.runs
    if n < 1:
        print(f"sitl sweep: --runs {n}: expected 1 or more", file=sys.stderr)
        return 2
    for option, target, made in (("--out", args.out, False), ("--png", args.png, True)):
        if target is None:
            continue
        where = Path(target) if made else Path(target).parent
        while made and not where.exists() and where != where.parent:  # made with parents
            where = where.parent
        if not (where.is_dir() and os.access(where, os.W_OK)):
            print(f"sitl sweep: {option} {target}: no writable folder {where}", file=sys.stderr)
            return 2
    progress = None if args.quiet else Progress(n)
    t0 = time.monotonic()
    try:
        rows = run_ray(sweep, args.ray, n, progress) if args.ray else run_local(sweep, n, progress)
    except ConfigError as e:
        print(f"sitl sweep: {e}", file=sys.stderr)
        return 2
    finally:
        if progress is not None:
            progress.close()
    wall = time.monotonic() - t0
    write_parquet(sweep, rows, args.out)
    print(summary(sweep, rows))
    print(
        f"sitl sweep: {len(rows)} runs in {wall:.1f} s ({len(rows) / wall:.1f} runs/s): {args.out}"
    )
    if args.png:
        paths = plot(sweep, rows, args.png)
        print(f"sitl sweep: {len(paths)} plots in {args.png}")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="sitl sweep", description=__doc__.split("\n")[0])
    _add_arguments(ap)
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
