"""Scenario files (TOML): the world, the integrator and the vehicles with their initial
conditions. See ``sitl/scenarios/*.toml`` for examples; the format::

    name = "..."
    [simulation]
    dt_s = 0.01                      # physics step, s
    integrator = "ab2"               # euler | ab2 | pc2 | rk4
    normalize_quaternion_every = 1   # steps; 0 = never
    duration_s = 30.0                # optional default for `sitl run`
    seed = 1                         # random streams (turbulence, sensors)
    aero_domain_policy = "clamp"     # outside a model's domain: clamp | hold | zero | stop
    [earth]
    model = "flat"                   # flat | wgs84 (rotating ellipsoid)
    a_m, f, omega_radps, mu_m3ps2, j2 # planet constants (default WGS-84); j2 = 0 is a
                                     # point mass; f = 0 and omega_radps = 0 give a
                                     # spherical non-rotating Earth
    gravity_mps2 = 9.80665           # flat Earth only
    position = "cartesian"           # or "spherical" (round Earth, seed eq. 36-38)
    attitude = "quaternion"          # or "euler" (flat Earth, seed eq. 17-19)
    [origin]                         # flat-Earth origin; reference of local positions
    lat_deg, lon_deg, h_m            # h_m above the ellipsoid (= MSL here)
    ground_h_m = 0.0                 # ground height above MSL at the origin
    ground_slope_deg = 0.0           # the ground plane's slope (0..10 deg), falling toward
    ground_downhill_deg = 0.0        #   this direction (deg true)
    [atmosphere]
    model = "us1976"                 # us1976 | seed_fit
    temperature_offset_K = 0.0       # added at every altitude
    sea_level_pressure_pa = 101325.0
    hydrostatic_gas_constant_JpmolK = 8.31432  # R* in g0 M0 / R*; the standard's value
    [wind]                           # the wind blows FROM from_deg (true), as pilots say
    speed_mps, from_deg, up_mps      # constant part, at the shear reference height
    shear_per_m = [n, e, d]          # change of the wind vector per metre of height
    shear_reference_h_m = 0.0        #   above ground (1/s); heights are above ground
    [[wind.thermals]]                # north_m, east_m, radius_m, core_up_mps,
                                     # t_start_s, t_end_s, base_m, top_m (above ground)
    [turbulence]                     # Dryden, MIL-F-8785C
    w20_mps = 0.0                    # low altitude: wind speed at 20 ft
    sigma_mps = 0.0                  # medium/high altitude intensity
    [[vehicle]]
    name = "sphere"                  # unique; used by bridges
    id = 0                           # optional, unique: the vehicle's stable id, which
                                     # keys its random streams (default: its index here)
    model = "nesc_sphere"            # file in vehicles/ or a path
    [vehicle.initial]
    lat_deg, lon_deg, h_msl_m        # or n_m, e_m with h_msl_m (local, about origin)
    roll_deg, pitch_deg, yaw_deg     # or quaternion = [q0, q1, q2, q3] (body -> NED)
    v_ned_mps = [n, e, d]            # or v_body_mps = [u, v, w], relative to the Earth
    rates_dps = [p, q, r]            # body rates, deg/s
    rates_relative_to = "earth"      # or "inertial"
    engine = "running"               # or "off"
    on_ground = false                # true: at rest on its gear, the height and pitch
                                     # found by settling (h_msl_m and velocity optional)
    trim_kcas = 100.0                # optional: start trimmed in level flight at this
                                     # calibrated airspeed (flat Earth; attitude, speed
                                     # and controls from the trim, heading from yaw_deg)
    [vehicle.controls]               # optional initial pilot inputs (sitl.physics.controls)
    throttle = 0.6

A quaternion that is not unit length within 1e-6 is rejected (not silently normalised).
"""

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl.physics import controls, dynamics, environment, frames, gear, integrators
from sitl.physics.environment import Env, atmosphere, geodesy, wind
from sitl.physics.units import FT_M, G0_MPS2, P0_PA
from sitl.runtime import vehicle_file
from sitl.runtime.config import ConfigError, Section, load_toml, set_key

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"


@dataclass
class Initial:
    """Initial condition of one vehicle, as given (SI, rad)."""

    position: tuple  # ("geodetic", lat_rad, lon_rad, h_m) or ("local", n_m, e_m, h_m)
    attitude: tuple  # ("euler", phi, theta, psi) or ("quaternion", q0, q1, q2, q3)
    velocity: tuple  # ("ned", vn, ve, vd) or ("body", u, v, w), Earth-relative, m/s
    rates_radps: tuple
    rates_inertial: bool
    engine_running: bool = True
    controls: dict = field(default_factory=dict)
    on_ground: bool = False
    trim_kcas: float | None = None


@dataclass
class VehicleSpec:
    name: str
    vehicle: vehicle_file.Vehicle
    initial: Initial
    vehicle_id: int | None = None  # None: the vehicle's index in the scenario


@dataclass
class Scenario:
    name: str
    file: Path
    env: Env
    dt_s: float
    integrator: str
    normalize_every: int
    duration_s: float | None
    vehicles: list = field(default_factory=list)


def resolve(name_or_path):
    """Path of a scenario given by file path or by name in ``sitl/scenarios``."""
    for c in (
        Path(name_or_path),
        SCENARIO_DIR / name_or_path,
        SCENARIO_DIR / f"{name_or_path}.toml",
    ):
        if c.is_file():
            return c.resolve()
    known = ", ".join(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))
    raise ConfigError(
        "(command line)",
        "scenario",
        str(name_or_path),
        f"no scenario file; known scenarios: {known}",
    )


def _earth(sec, params):
    model = sec.choice("model", environment.EARTH_MODELS, "flat")
    params[environment.E_EARTH] = environment.EARTH_MODELS[model]
    d = geodesy.EARTH_DEFAULTS
    params[environment.E_A_M] = sec.number("a_m", d["a_m"], lo=1.0)
    params[environment.E_F] = sec.number("f", d["f"], lo=0.0, hi=0.5)
    params[environment.E_OMEGA_RADPS] = sec.number("omega_radps", d["omega_radps"])
    params[environment.E_MU_M3PS2] = sec.number("mu_m3ps2", d["mu_m3ps2"], lo=0.0, lo_open=True)
    params[environment.E_J2] = sec.number("j2", d["j2"])
    params[environment.E_G_FLAT_MPS2] = sec.number("gravity_mps2", G0_MPS2, lo=0.0)
    pos = sec.choice("position", environment.POSITION_MODELS, "cartesian")
    att = sec.choice("attitude", environment.ATTITUDE_MODELS, "quaternion")
    if model == "flat" and pos == "spherical":
        raise sec.error("position", pos, "spherical position needs earth.model = wgs84")
    if model != "flat" and att == "euler":
        raise sec.error("attitude", att, "Euler-angle kinematics need earth.model = flat")
    params[environment.E_POSITION] = environment.POSITION_MODELS[pos]
    params[environment.E_ATTITUDE] = environment.ATTITUDE_MODELS[att]
    params[environment.E_THETA0_RAD] = math.radians(sec.number("eci_angle_deg", 0.0))
    sec.close()


def _atmosphere(sec, params):
    model = sec.choice("model", atmosphere.ATMOSPHERE_MODELS, "us1976")
    params[environment.E_ATMOSPHERE] = atmosphere.ATMOSPHERE_MODELS[model]
    params[environment.E_DT_K] = sec.number("temperature_offset_K", 0.0, lo=-100.0, hi=100.0)
    p_sl = sec.number("sea_level_pressure_pa", P0_PA, lo=80000.0, hi=110000.0)
    params[environment.E_P_RATIO] = p_sl / P0_PA
    params[environment.E_R_STAR_JPMOLK] = sec.number(
        "hydrostatic_gas_constant_JpmolK", atmosphere.R_STAR_JPMOLK, lo=8.3, hi=8.33
    )
    sec.close()
    return model


MAX_SHEAR_PER_S = 0.5
"""Largest wind shear component, m/s of wind per m of height (0.5: 15 m/s over 30 m,
beyond any microburst's)."""


def _wind(sec):
    wn, we, wd = wind.wind_from_to_ned(
        sec.number("speed_mps", 0.0, lo=0.0, hi=100.0),
        sec.number("from_deg", 0.0, lo=-360.0, hi=360.0),
        sec.number("up_mps", 0.0, lo=-50.0, hi=50.0),
    )
    shear = sec.vector("shear_per_m", 3, [0.0, 0.0, 0.0])
    if max(abs(v) for v in shear) > MAX_SHEAR_PER_S:
        raise sec.error(
            "shear_per_m", list(shear), f"each component within +-{MAX_SHEAR_PER_S:g} (m/s per m)"
        )
    h_ref = sec.number("shear_reference_h_m", 0.0)
    rows = []
    for t in sec.sections("thermals"):
        row = (
            t.number("north_m"),
            t.number("east_m"),
            t.number("radius_m", lo=0.0, lo_open=True),
            t.number("core_up_mps", lo=-30.0, hi=30.0),
            t.number("t_start_s", 0.0),
            t.number("t_end_s", 1e12),
            t.number("base_m", 0.0),
            t.number("top_m", 3000.0),
        )
        if not row[4] < row[5]:
            raise t.error("t_end_s", row[5], f"not after t_start_s = {row[4]:g}")
        if not row[6] < row[7]:
            raise t.error("top_m", row[7], f"not above base_m = {row[6]:g}")
        rows.append(row)
        t.close()
    sec.close()
    return (wn, we, wd), shear, h_ref, rows


def _initial(sec, ground_h_m):
    on_ground = sec.boolean("on_ground", False)
    trim_kcas = (
        sec.number("trim_kcas", None, lo=0.0, lo_open=True) if sec.has("trim_kcas") else None
    )
    # On the ground the height is found by settling on the gear (sim.settle_on_ground).
    h = sec.number("h_msl_m", ground_h_m) if on_ground else sec.number("h_msl_m")
    which = sec.exclusive("lat_deg", "n_m")
    if which == "lat_deg":
        lat = sec.number("lat_deg", lo=-90.0, hi=90.0)
        lon = sec.number("lon_deg", lo=-180.0, hi=180.0)
        pos = ("geodetic", math.radians(lat), math.radians(lon), h)
    else:
        pos = ("local", sec.number("n_m"), sec.number("e_m"), h)
    if sec.has("quaternion"):
        q = sec.vector("quaternion", 4)
        n = math.sqrt(sum(v * v for v in q))
        if abs(n - 1.0) > 1e-6:
            raise sec.error("quaternion", list(q), f"not unit length (norm {n:.9f})")
        att = ("quaternion", *(v / n for v in q))
    else:
        att = (
            "euler",
            *(math.radians(sec.number(k, 0.0)) for k in ("roll_deg", "pitch_deg", "yaw_deg")),
        )
    if (on_ground or trim_kcas) and not (sec.has("v_ned_mps") or sec.has("v_body_mps")):
        vel = ("ned", 0.0, 0.0, 0.0)
    else:
        vk = sec.exclusive("v_ned_mps", "v_body_mps")
        vel = ("ned" if vk == "v_ned_mps" else "body", *sec.vector(vk, 3))
    rates = tuple(math.radians(v) for v in sec.vector("rates_dps", 3, [0.0, 0.0, 0.0]))
    rel = sec.choice("rates_relative_to", ("earth", "inertial"), "earth")
    engine = sec.choice("engine", ("running", "off"), "running")
    sec.close()
    return Initial(
        pos,
        att,
        vel,
        rates,
        rel == "inertial",
        engine == "running",
        on_ground=on_ground,
        trim_kcas=trim_kcas,
    )


MAX_SLOPE_DEG = 10.0
"""Steepest ground plane: a C172 settles on its gear and stands on its brakes to here,
pitched slope + 2.4 deg plus its struts' give facing uphill (runways slope 2 % at
most); much steeper, it rests on its tail or slides."""


def _check_above_ground(sec, vehicle, initial, env):
    """ConfigError (naming initial.h_msl_m) when a start in the air has its CG or one
    of its ground contacts (at the initial attitude; level for a trimmed
    start) below the ground plane: the gear would start compressed by that depth."""
    kind, a, b, h_m = initial.position
    p = env.params
    if kind == "geodetic":  # north, east of the origin near it (the check needs no more)
        r = geodesy.WGS84_A_M
        a = (a - p[environment.E_LAT0_RAD]) * r
        b = (b - p[environment.E_LON0_RAD]) * r * math.cos(p[environment.E_LAT0_RAD])
    up_n, up_e, up_d = env.ground[0, gear.GR_NORMAL_N : gear.GR_NORMAL_N + 3]
    ground_h_m = p[environment.E_GROUND_H_M] + (up_n * a + up_e * b) / up_d
    if initial.attitude[0] == "euler" and not initial.trim_kcas:
        dcm = frames.euler_to_dcm(*initial.attitude[1:])
    elif initial.attitude[0] == "quaternion":
        dcm = frames.quat_to_dcm(*initial.attitude[1:])
    else:
        dcm = frames.euler_to_dcm(0.0, 0.0, 0.0)
    vp = vehicle.model.params
    cg = vp[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3]
    n = int(vp[dynamics.VP_N_CONTACTS])
    lowest_m = h_m - gear.lowest_contact_m(vehicle.model.contacts, n, cg, dcm)
    if lowest_m < ground_h_m:
        raise sec.error(
            "initial.h_msl_m",
            h_m,
            f"{ground_h_m - lowest_m:.2f} m below the ground ({ground_h_m:.2f} m MSL here) "
            "at the start (its lowest ground contact): start higher, or with on_ground = "
            "true to start at rest on the gear",
        )


def _override(data, path, vehicle, start, load_vehicle):
    if start not in (None, "runway", "air"):
        raise ConfigError("(command line)", "start", start, "expected runway or air")
    ground = float(data.get("origin", {}).get("ground_h_m", 0.0))
    for v in data.get("vehicle", []):
        if vehicle is not None:
            v["model"] = str(vehicle)
        ini = v.setdefault("initial", {})
        keep = {k: ini[k] for k in ("lat_deg", "lon_deg", "n_m", "e_m", "yaw_deg") if k in ini}
        if start == "runway":
            v["initial"] = {**keep, "on_ground": True, "engine": "running"}
            v["controls"] = {"throttle": 0.0, "parking_brake": 1.0}
        elif start == "air":
            trim_at = load_vehicle(v["model"], relative_to=path).initial
            kcas = trim_at.kcas if trim_at else 100.0
            h = max(trim_at.alt_ft * FT_M if trim_at else 0.0, ground + 1000.0)
            v["initial"] = {**keep, "h_msl_m": h, "trim_kcas": kcas, "engine": "running"}
            v.pop("controls", None)
    return data


COPY_SPACING_M = 30.0
"""``vehicles=N``: each copy stands this far behind the one before, along its heading."""
EARTH_RADIUS_M = 6371008.8
"""Mean Earth radius: only for spacing copies given by latitude and longitude."""


def _copies(data, path, n):
    """The scenario's first vehicle N times: names ``<name>_<k>``, ids from the first's,
    each COPY_SPACING_M behind the one before along its initial heading (``yaw_deg``)."""
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 10000:
        raise ConfigError("(command line)", "vehicles", n, "expected a count 1..10000")
    first = (data.get("vehicle") or [None])[0]
    if not isinstance(first, dict):
        raise ConfigError(path, "vehicle", None, "--vehicles needs a [[vehicle]] to copy")
    ini = first.get("initial", {})
    yaw = math.radians(float(ini.get("yaw_deg", 0.0)))
    copies = []
    for k in range(n):
        v = copy.deepcopy(first)
        v["name"] = f"{first.get('name', 'vehicle')}_{k}"
        if "id" in first:
            v["id"] = int(first["id"]) + k
        back_n_m = -k * COPY_SPACING_M * math.cos(yaw)
        back_e_m = -k * COPY_SPACING_M * math.sin(yaw)
        at = v.setdefault("initial", {})
        if "lat_deg" in at:
            lat = math.radians(float(at["lat_deg"]))
            at["lat_deg"] = float(at["lat_deg"]) + math.degrees(back_n_m / EARTH_RADIUS_M)
            at["lon_deg"] = float(at.get("lon_deg", 0.0)) + math.degrees(
                back_e_m / (EARTH_RADIUS_M * max(math.cos(lat), 1e-6))
            )
        else:
            at["n_m"] = float(at.get("n_m", 0.0)) + back_n_m
            at["e_m"] = float(at.get("e_m", 0.0)) + back_e_m
        copies.append(v)
    data["vehicle"] = copies
    return data


def _initial_controls(sec):
    """[vehicle.controls]: initial pilot inputs by name (sitl.physics.controls.NAMES)."""
    values = {}
    for key in list(sec.data):
        if key not in controls.NAMES:
            raise sec.error(
                key, sec.data[key], f"unknown control; known: {', '.join(controls.NAMES)}"
            )
        lo, hi = controls.RANGES[controls.NAMES[key]]
        values[key] = sec.number(key, lo=float(lo), hi=float(hi))
    sec.close()
    return values


def load(name_or_path, vehicle=None, start=None, vehicles=None, overrides=None, load_vehicle=None):
    """Load and validate a scenario file; raises ConfigError naming file, key and value.

    ``vehicles`` (N) replaces the vehicles by N copies of the first (:func:`_copies`);
    ``vehicle`` replaces every vehicle's model (a vehicle name or file); ``start``
    replaces every initial condition: "runway" (at rest on the gear where the scenario
    puts it) or "air" (trimmed level flight at the vehicle file's [initial] KCAS, at
    its altitude or 1000 m above the scenario's ground, whichever is higher).
    ``overrides`` {dotted key: value} then replace the file's values (``config.set_key``;
    ``vehicle.initial.yaw_deg`` sets every vehicle's). ``load_vehicle(name, relative_to)``
    replaces ``vehicle_file.load`` (a sweep's cache of vehicle files)."""
    load_vehicle = load_vehicle or vehicle_file.load
    path = resolve(name_or_path)
    data = load_toml(path)
    if vehicles is not None:
        data = _copies(data, path, vehicles)
    if vehicle is not None or start is not None:
        data = _override(data, path, vehicle, start, load_vehicle)
    for key, value in (overrides or {}).items():
        set_key(data, key, value, path)
    top = Section(data, path)
    name = top.string("name", path.stem)
    top.raw("description", "")
    params = np.zeros(environment.N_ENV)

    sim = top.section("simulation", {})
    dt = sim.number("dt_s", 1.0 / 120.0, lo=0.0, lo_open=True, hi=0.1)
    method = sim.choice("integrator", integrators.METHODS, "ab2")
    norm = sim.integer("normalize_quaternion_every", 1, lo=0)
    duration = sim.number("duration_s", None, lo=0.0) if sim.has("duration_s") else None
    params[environment.E_SEED] = float(sim.integer("seed", 1, lo=0, hi=2**53))
    policy = sim.choice("aero_domain_policy", environment.DOMAIN_POLICIES, "clamp")
    params[environment.E_AERO_DOMAIN_POLICY] = environment.DOMAIN_POLICIES[policy]
    sim.close()

    _earth(top.section("earth", {}), params)
    origin = top.section("origin", {})
    params[environment.E_LAT0_RAD] = math.radians(origin.number("lat_deg", 0.0, lo=-90.0, hi=90.0))
    params[environment.E_LON0_RAD] = math.radians(
        origin.number("lon_deg", 0.0, lo=-180.0, hi=180.0)
    )
    params[environment.E_H0_M] = origin.number("h_m", 0.0)
    params[environment.E_GROUND_H_M] = origin.number("ground_h_m", 0.0)
    slope = math.radians(origin.number("ground_slope_deg", 0.0, lo=0.0, hi=MAX_SLOPE_DEG))
    downhill = math.radians(origin.number("ground_downhill_deg", 0.0, lo=-360.0, hi=360.0))
    origin.close()
    atm_model = _atmosphere(top.section("atmosphere", {}), params)
    wind_ned, shear, h_ref, thermals = _wind(top.section("wind", {}))
    turb = top.section("turbulence", {})
    w20 = turb.number("w20_mps", 0.0, lo=0.0, hi=50.0)
    sigma = turb.number("sigma_mps", 0.0, lo=0.0, hi=20.0)
    turb.close()
    wind_params = wind.make_wind_params(wind_ned, shear, h_ref, w20, sigma)
    env = environment.make_env(
        params, wind_params, wind.make_thermals(thermals), gear.slope_normal(slope, downhill)
    )

    scenario = Scenario(name, path, env, dt, method, norm, duration)
    names = set()
    ids = {}
    lo, hi = (atmosphere.H_MIN_M, atmosphere.H_MAX_M)
    if atm_model == "seed_fit":
        lo, hi = atmosphere.SEED_H_MIN_M, atmosphere.SEED_H_MAX_M
    for index, vs in enumerate(top.sections("vehicle")):
        vname = vs.string("name")
        if vname in names:
            raise vs.error("name", vname, "duplicate vehicle name")
        names.add(vname)
        vid = vs.integer("id", index, lo=0, hi=2**53)
        if vid in ids:
            raise vs.error("id", vid, f"duplicate vehicle id (also vehicle {ids[vid]!r})")
        ids[vid] = vname
        model_name = vs.string("model")
        try:
            vehicle_file.resolve(model_name, relative_to=path)
        except ConfigError as e:
            raise vs.error("model", model_name, e.problem) from None
        vehicle = load_vehicle(model_name, relative_to=path)
        initial = _initial(vs.section("initial"), params[environment.E_GROUND_H_M])
        if initial.trim_kcas and params[environment.E_EARTH] != environment.EARTH_FLAT:
            raise vs.error(
                "initial.trim_kcas",
                initial.trim_kcas,
                "a trimmed start (or --start air) needs a flat Earth; this scenario's "
                "[earth] is round: give the initial velocity instead",
            )
        if initial.on_ground and vehicle.model.params[dynamics.VP_N_CONTACTS] == 0:
            raise ConfigError(
                vehicle.file,
                "[[gear]]",
                0,
                f"no contacts, but vehicle {vname!r} of scenario {path.name} starts on the "
                "ground (initial.on_ground, or --start runway)",
            )
        initial.controls = _initial_controls(vs.section("controls", {}))
        h = initial.position[3]
        if not lo <= h <= hi:
            raise vs.error(
                "initial.h_msl_m",
                h,
                f"outside the {atm_model} atmosphere model ({lo:g} to {hi:g} m)",
            )
        if not initial.on_ground:
            _check_above_ground(vs, vehicle, initial, env)
        vs.close()
        scenario.vehicles.append(VehicleSpec(vname, vehicle, initial, vid))
    if not scenario.vehicles:
        raise top.error("vehicle", None, "a scenario needs at least one [[vehicle]]")
    top.close()
    return scenario
