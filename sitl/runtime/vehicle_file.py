"""Airplanes as data: load and validate a vehicle TOML file into a kernel Model.

Schema (SI; every dimensional key carries its unit; body axes FRD, positions relative to
the body reference point, seed 1.2.1)::

    name = "..."                      # required
    description = "..."               # optional
    [mass]                            # without the fuel in the tanks
    mass_kg = 1043.0                  # > 0
    cg_m = [x, y, z]                  # CG in body axes, m
    [mass.inertia_kgm2]               # about the CG, body axes; the tensor must be
    ixx = ...; iyy = ...; izz = ...   # positive definite. Products are +integral(xy dm)
    ixy = 0.0; ixz = 0.0; iyz = 0.0   # (optional, default 0).
    [reference]
    wing_area_m2 = ...; span_m = ...; chord_m = ...
    aero_reference_m = [x, y, z]      # where the aerodynamic moments are given
    [aerodynamics]
    model = "polynomial"
    rate_convention = "b/2V"          # or "b/V": how p, q, r, alpha_dot are made
                                      # nondimensional (seed eq. 50-53)
    rates_relative_to = "air"         # or "inertial" (as the NESC check cases' tools)
    compressibility = "none"          # or "prandtl_glauert" (seed eq. 60), with
    mach_limit = 0.7                  #   M limited to this value
    unusual_signs = []                # e.g. ["C_m_alpha"]: a positive C_m_alpha, C_l_p,
                                      # C_m_q, C_n_r or C_l_beta, or a negative
                                      # C_n_beta, is an error unless listed here
    [[aerodynamics.terms]]
    output = "C_D"                    # one of sitl.physics.aero.polynomial.OUTPUTS
    coef = 0.1
    factors = ["alpha", "alpha"]      # of sitl.physics.aero.polynomial.VARIABLES; [] = constant
    [controls.elevator]               # optional; likewise aileron and rudder. The file
    convention = "..."                # states what a positive deflection is,
    positive_deg = 23.0               # the largest positive and negative deflections,
    negative_deg = 28.0               # and which way the pilot input moves it:
    pilot_sign = -1                   # pitch +1 (stick back) -> trailing edge up
    [controls.elevator.free]          # optional: fly stick-free (seed 1.2.4): the elevator
    hinge_inertia_kgm2, hinge_damping_nmps, area_m2, chord_m,  # is a state driven by
    c_h0, c_h_alpha, c_h_delta, c_h_tab,  # its hinge moment (per rad) and the stick:
    stick_hinge_moment_max_nm, tab_travel_deg  # pitch +1 = the largest pull
    [controls.flaps]
    max_deg = 30.0; rate_dps = 5.0    # full deflection and actuator rate
    [[tank]]                          # optional, up to 4 fuel tanks (point masses)
    position_m = [x, y, z]; capacity_kg = 84.0; fuel_kg = 45.4
    [propulsion]                      # optional: piston engine and propeller, keys in
                                      # sitl/physics/propulsion.py (load_engine)
    [[gear]]                          # optional: ground contacts, keys in sitl/physics/gear.py,
                                      # plus retractable = true for gear that retracts
                                      # (loaded after the fixed contacts: weight-on-
                                      # wheels bit k is the k-th contact so ordered)
    [landing_gear]                    # with retractable gear: transition_s = 6.0, the
                                      # time the gear takes up or down
    [[aerodynamics.surfaces]]         # optional multipoint surfaces,
                                      # sitl/physics/aero/multipoint.py
    [[geometry.parts]]                # optional outlines for the view, body FRD m:
    name = "wing"; color = "#d8d8d0"  # a name or #rrggbb
    points_m = [[x, y, z], ...]       # a planar polygon, 3 or more points
    moves = "elevator"                # optional: elevator | aileron | aileron_right |
    hinge_m = [[x, y, z], [x, y, z]]  #   rudder | flap, turning about this hinge line
    [thrust_standin]                  # optional, until an engine exists:
    max_n = 2000.0                    # throttle times max_n along body x
    point_m = [x, y, z]               # at this point
    [initial]                         # optional: the flight condition to trim to by
    kcas = 90.0                       # default (level flight), calibrated airspeed, kt,
    alt_ft = 4000.0                   # and altitude MSL, ft
    [autopilot.ardupilot]             # optional: ArduPilot servo outputs (bridge/ardupilot.py)
    outputs = [[1, "roll", "centred"], ...]  # [channel 1..32, control, "centred" for
                                      # (pwm - 1500) / 500 | "range" for (pwm - 1000) / 1000];
                                      # control: roll pitch yaw throttle flaps brakes
    params = "c172.arduplane.parm"    # optional: ArduPlane parameter file beside this one
                                      # or in vehicles/ (default <stem>.arduplane.parm)
    [autopilot.px4]                   # optional: PX4 actuator mix (bridge/px4.py)
    airframe = "1030_gazebo-classic_plane"  # the PX4 airframe the mix is for (printed)
    params = "c172.px4.params"        # optional: PX4 parameter file (default <stem>.px4.params)
    mix = { roll = [[5, -0.5], [6, 0.5]], ... }  # control = sum(w c[i]) / sum(|w|) over
                                      # [HIL_ACTUATOR_CONTROLS index 0..15, weight w]
Without ``[autopilot]`` the bridges use ArduPlane's default outputs and PX4's 1030_plane.
"""

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import vehicles
from sitl.physics import dynamics, gear, propulsion, state
from sitl.physics import mass as mass_mod
from sitl.physics.aero import multipoint, tables
from sitl.physics.aero import polynomial as aero
from sitl.physics.environment.atmosphere import H_MAX_M, H_MIN_M
from sitl.physics.units import FT_M
from sitl.runtime.config import ConfigError, Section, load_toml, set_key

VEHICLE_DIR = vehicles.FOLDER


@dataclass
class InitialTrim:
    """A vehicle file's ``[initial]``: level flight at ``kcas`` (kt) and ``alt_ft`` (ft MSL)."""

    kcas: float
    alt_ft: float


GEOMETRY_COLORS = {
    "white": "#f2f2ee",
    "grey": "#9a9a9a",
    "red": "#c0392b",
    "blue": "#2e5fa8",
    "black": "#202020",
    "yellow": "#e0b020",
}
MOVING_SURFACES = ("elevator", "aileron", "aileron_right", "rudder", "flap")


@dataclass
class Part:
    """One outline of the vehicle's geometry: a planar polygon in body axes (m)."""

    name: str
    color: str
    points_m: np.ndarray
    moves: str | None = None
    hinge_m: np.ndarray | None = None


@dataclass
class Vehicle:
    """A loaded vehicle: its name, file, the kernel model built from it and its
    ``[initial]`` trim condition (None when the file has none)."""

    name: str
    file: Path
    model: dynamics.Model
    initial: InitialTrim | None = None
    geometry: list = field(default_factory=list)
    """Outlines for the view (:class:`Part`), empty when the file has none."""
    ardupilot_outputs: tuple | None = None
    """((servo channel, control name, "centred" | "range"), ...); None: the bridge's default."""
    px4_airframe: str | None = None
    px4_mix: dict | None = None
    """{control name: ((HIL_ACTUATOR_CONTROLS index, weight), ...)}; None: the default."""
    params_files: dict = field(default_factory=dict)
    """{"arduplane" | "px4": absolute Path of that autopilot's parameter file}."""

    def autopilot_params(self, autopilot="arduplane"):
        """The autopilot's parameter file the vehicle file names or keeps beside it
        (absolute Path), None if there is none."""
        return self.params_files.get(autopilot)


def resolve(name_or_path, relative_to=None):
    """Path of a vehicle given by file path or by the name of a file in ``vehicles/``."""
    p = Path(name_or_path)
    candidates = []
    if relative_to is not None:
        candidates.append(Path(relative_to).parent / p)
    candidates += [p, VEHICLE_DIR / p, VEHICLE_DIR / f"{name_or_path}.toml"]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise ConfigError(
        relative_to or "(command line)",
        "vehicle",
        str(name_or_path),
        f"no vehicle file; known vehicles: {', '.join(available())}",
    )


def available():
    """Names of the vehicle files shipped in ``vehicles/``."""
    return sorted(p.stem for p in VEHICLE_DIR.glob("*.toml"))


def _inertia(sec, params):
    names = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
    slots = (
        dynamics.VP_IXX,
        dynamics.VP_IYY,
        dynamics.VP_IZZ,
        dynamics.VP_IXY,
        dynamics.VP_IXZ,
        dynamics.VP_IYZ,
    )
    for n, slot in zip(names, slots, strict=True):
        default = 0.0 if n in ("ixy", "ixz", "iyz") else None
        params[slot] = (
            sec.number(n, lo=0.0, lo_open=True) if default is None else sec.number(n, default)
        )
    ixx, iyy, izz, ixy, ixz, iyz = (float(params[s]) for s in slots)
    j = np.array([[ixx, -ixy, -ixz], [-ixy, iyy, -iyz], [-ixz, -iyz, izz]])
    eig = np.linalg.eigvalsh(j)
    if eig.min() <= 0.0:
        raise sec.error(
            "(tensor)",
            [ixx, iyy, izz, ixy, ixz, iyz],
            f"inertia tensor is not positive definite (eigenvalues {eig})",
        )
    if eig[0] + eig[1] < eig[2] * (1.0 - 1e-9):
        raise sec.error(
            "(tensor)",
            [ixx, iyy, izz, ixy, ixz, iyz],
            "principal moments violate the triangle inequality (not a real body)",
        )
    sec.close()


def _terms(sec):
    """Polynomial terms -> (factors int64 (n, MAX_FACTORS), coef (n,), out (n,))."""
    rows = sec.sections("terms")
    factors = np.full((max(len(rows), 1), aero.MAX_FACTORS), -1, dtype=np.int64)
    coef = np.zeros(max(len(rows), 1))
    out = np.zeros(max(len(rows), 1), dtype=np.int64)
    for i, t in enumerate(rows):
        out[i] = aero.OUTPUTS[t.choice("output", aero.OUTPUTS)]
        coef[i] = t.number("coef")
        fs = t.raw("factors", [])
        if not isinstance(fs, list) or len(fs) > aero.MAX_FACTORS:
            raise t.error("factors", fs, f"expected a list of up to {aero.MAX_FACTORS} names")
        for k, f in enumerate(fs):
            if f not in aero.VARIABLES:
                raise t.error(
                    "factors", fs, f"unknown variable {f!r}; known: {', '.join(aero.VARIABLES)}"
                )
            factors[i, k] = aero.VARIABLES[f]
        t.close()
    # The kernel's order: terms with a C_L or C_Z factor last (its second pass), each
    # pass by output, each output's terms in file order (a stable sort).
    late = np.isin(factors, (aero.VAR_CL, aero.VAR_CZ)).any(axis=1)
    order = np.lexsort((np.arange(len(out)), out, late))
    return factors[order], coef[order], out[order]


_UNITS = {"": 1.0, "_rad": 1.0, "_deg": math.pi / 180.0, "_radps": 1.0, "_dps": math.pi / 180.0}
_ANGLES = ("alpha", "beta", "elevator", "aileron", "rudder", "flap", "phi")
_RATES = ("p", "q", "r", "alpha_dot")


def _variable_with_unit(key):
    """('alpha_deg') -> (variable id, factor to the model's units); KeyError if unknown.

    Angles take _rad or _deg, rates _radps or _dps, the others no unit; C_L and C_Z,
    computed from the model itself, have no domain."""
    for suffix in sorted(_UNITS, key=len, reverse=True):
        if suffix and key.endswith(suffix):
            name = key[: -len(suffix)]
            kinds = _ANGLES if suffix in ("_rad", "_deg") else _RATES
            if name in kinds:
                return aero.VARIABLES[name], _UNITS[suffix]
    if key in aero.VARIABLES and key not in _ANGLES + _RATES + ("C_L", "C_Z"):
        return aero.VARIABLES[key], 1.0
    raise KeyError(key)


def _domain(sec):
    """[aerodynamics.domain]: variable ranges, e.g. alpha_deg = [-10, 25], mach = [0, 0.3].

    Angles take _deg or _rad, rates _dps or _radps (rad/s as the model sees them)."""
    domain = np.empty((aero.N_VARS, 2))
    domain[:, 0], domain[:, 1] = -np.inf, np.inf
    for key in list(sec.data):
        try:
            j, k = _variable_with_unit(key)
        except KeyError:
            raise sec.error(
                key,
                sec.data[key],
                f"unknown variable or unit; known: angles {', '.join(_ANGLES)} with _deg or "
                f"_rad, rates {', '.join(_RATES)} with _dps or _radps, and "
                f"{', '.join(k for k in _TABLE_VARIABLES if k not in _ANGLES + _RATES)}",
            ) from None
        lo, hi = sec.vector(key, 2)
        if not lo < hi:
            raise sec.error(key, [lo, hi], "the range must have lo < hi")
        domain[j] = (lo * k, hi * k)
    sec.close()
    return domain


_TABLE_VARIABLES = {k: v for k, v in aero.VARIABLES.items() if v not in (aero.VAR_CL, aero.VAR_CZ)}
"""Variables a table may use as an axis or factor: C_L and C_Z are only known after the
tables have been evaluated."""


def read_csv_numbers(path):
    """The numbers of a CSV file as a (rows, columns) float array: comma-separated, '#'
    starting a comment, blank lines skipped. ValueError names the file's line (from 1)
    and column of a value that is not a number, or a line whose count of values differs
    from the first line's."""
    rows, width, first_line = [], None, None
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f, start=1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            cells = text.split(",")
            row = []
            for col, cell in enumerate(cells, start=1):
                try:
                    row.append(float(cell))
                except ValueError:
                    raise ValueError(
                        f"line {line_no}, column {col}: {cell.strip()!r} is not a number"
                    ) from None
            if width is None:
                width, first_line = len(row), line_no
            elif len(row) != width:
                raise ValueError(
                    f"line {line_no} has {len(row)} values, line {first_line} has {width}"
                )
            rows.append(row)
    if not rows:
        raise ValueError("no numbers in it")
    return np.array(rows, dtype=np.float64)


def _tables(sec, path, params):
    """[[aerodynamics.tables]] -> the packed arrays of sitl.physics.aero.tables and the table terms.

    Each table: output (C_L, C_m, ...), axes = [{variable = "alpha", unit = "deg",
    breakpoints = [...]}, ...], values (nested lists, first axis outermost) or
    values_csv (a CSV beside the vehicle file: one row per breakpoint of the first axis,
    one column per breakpoint of the second; 1-D: one column), optional factor (a
    variable multiplying the table; rates nondimensional), scale (default 1), method
    (linear | smooth), extrapolation (clamp | linear)."""
    ts = tables.TableSet()
    rows = []
    for t in sec.sections("tables"):
        out = aero.OUTPUTS[t.choice("output", aero.OUTPUTS)]
        axes = []
        axes_raw = t.raw("axes")
        if not isinstance(axes_raw, list):
            raise t.error("axes", axes_raw, "expected a list of {variable, unit, breakpoints}")
        for a, ax in enumerate(axes_raw):
            if not isinstance(ax, dict):
                raise t.error("axes", ax, "each axis is a table {variable, unit, breakpoints}")
            axs = Section(ax, t.file, f"{t.key('axes')}[{a}]")
            var = axs.choice("variable", _TABLE_VARIABLES)
            unit = axs.choice("unit", ("rad", "deg", "1"), "1")
            k = math.pi / 180.0 if unit == "deg" else 1.0
            bp_raw = axs.raw("breakpoints")
            if not isinstance(bp_raw, list):
                raise axs.error("breakpoints", bp_raw, "expected a list of numbers")
            bp = [v * k for v in axs.vector("breakpoints", len(bp_raw))]
            axes.append((aero.VARIABLES[var], bp))
            axs.close()
        values_key = t.exclusive("values", "values_csv")
        if values_key == "values_csv":
            csv_path = Path(path).parent / t.string("values_csv")
            try:
                values = read_csv_numbers(csv_path)
            except OSError as e:
                raise t.error("values_csv", str(csv_path), f"cannot read: {e}") from None
            except ValueError as e:
                raise t.error("values_csv", str(csv_path), f"not a CSV of numbers: {e}") from None
            if len(axes) == 1 and values.shape[1] == 1:
                values = values.reshape(-1)
        else:
            values = t.raw("values")
        try:
            idx = ts.add(
                axes,
                values,
                t.choice("method", ("linear", "smooth"), "linear"),
                t.choice("extrapolation", ("clamp", "linear"), "clamp"),
            )
        except ValueError as e:
            shown = t.data[values_key] if values_key == "values_csv" else "(table)"
            raise t.error(values_key, shown, str(e)) from None
        factor = t.raw("factor", None)
        if factor is not None and (not isinstance(factor, str) or factor not in _TABLE_VARIABLES):
            raise t.error(
                "factor", factor, f"unknown variable; known: {', '.join(_TABLE_VARIABLES)}"
            )
        fid = aero.VARIABLES[factor] if factor is not None else -1
        rows.append((idx, fid, t.number("scale", 1.0), out))
        t.close()
    _ground_effect(sec.section("ground_effect", {}), ts, params)
    if not rows:
        rows.append((ts.add([(0, [0.0, 1.0])], np.zeros(2)), -1, 0.0, 0))
    meta, bp, val = ts.arrays()
    terms = np.array([(r[0], r[1]) for r in rows], dtype=np.int64)
    scale = np.array([r[2] for r in rows], dtype=np.float64)
    outs = np.array([r[3] for r in rows], dtype=np.int64)
    return meta, bp, val, terms, scale, outs


def _ground_effect(sec, ts, params):
    """[aerodynamics.ground_effect]: empirical factors on C_L and C_D (seed 3.1.5), each
    a list of [h_over_b, factor] pairs (h: height of the aerodynamic reference point
    above ground, b: span), linear between points, held beyond them."""
    for key, slot in (
        ("lift_factor", dynamics.VP_GE_LIFT_TABLE),
        ("drag_factor", dynamics.VP_GE_DRAG_TABLE),
    ):
        params[slot] = -1.0
        if not sec.has(key):
            continue
        pairs = sec.raw(key)
        try:
            arr = np.array(pairs, dtype=float)
            if arr.ndim != 2 or arr.shape[1] != 2:
                raise ValueError("expected a list of [h_over_b, factor] pairs")
            params[slot] = ts.add([(aero.VAR_H_OVER_B, arr[:, 0])], arr[:, 1])
        except ValueError as e:
            raise sec.error(key, pairs, str(e)) from None
    sec.close()


def _compressibility(sec, params):
    """compressibility = "none" | "prandtl_glauert", with mach_limit (default 0.7)."""
    kind = sec.choice("compressibility", ("none", "prandtl_glauert"), "none")
    limit = sec.number("mach_limit", 0.7, lo=0.0, lo_open=True, hi=0.95)
    params[dynamics.VP_PG_MACH_LIMIT] = limit if kind == "prandtl_glauert" else 0.0


SIGN_CHECKS = {
    "C_l_p": ("C_l", ("p",), -1.0, "roll damping"),
    "C_m_q": ("C_m", ("q",), -1.0, "pitch damping"),
    "C_m_alpha": ("C_m", ("alpha",), -1.0, "static pitch stability"),
    "C_n_r": ("C_n", ("r",), -1.0, "yaw damping"),
    "C_n_beta": ("C_n", ("beta",), 1.0, "weathercock stability"),
    "C_l_beta": ("C_l", ("beta",), -1.0, "dihedral effect"),
}
"""Derivatives whose sign is physically implausible the other way, by name: (output,
factors, expected sign, meaning). A file that means it lists the name in
``[aerodynamics] unusual_signs = [...]``."""


def _check_signs(sec, factors, coef, out):
    allowed = sec.raw("unusual_signs", [])
    if not isinstance(allowed, list) or any(a not in SIGN_CHECKS for a in allowed):
        raise sec.error("unusual_signs", allowed, f"expected names from {', '.join(SIGN_CHECKS)}")
    for name, (output, fs, sign, meaning) in SIGN_CHECKS.items():
        ids = sorted(aero.VARIABLES[f] for f in fs)
        total = 0.0
        for i in range(coef.shape[0]):
            row = sorted(int(v) for v in factors[i] if v >= 0)
            if out[i] == aero.OUTPUTS[output] and row == ids:
                total += coef[i]
        if total * sign < 0.0 and name not in allowed:
            raise sec.error(
                "terms",
                f"{name} = {total:g}",
                f"implausible sign for {meaning}; list {name!r} in unusual_signs if meant",
            )


OUTPUT_KINDS = ("centred", "range")
AUTOPILOT_CONTROLS = ("roll", "pitch", "yaw", "throttle", "flaps", "brakes")
"""The controls an autopilot's outputs may drive: ``sitl.physics.controls`` names, and "brakes",
both wheel brakes at once (neither autopilot has a wheel-brake output: ArduPlane's
airbrake output, applied fully from the flare on when THR_MIN < 0, and PX4's spoilers,
FW_SPOILERS_LND during the landing, serve)."""


AUTOPILOT_PARAMS = {"arduplane": ".arduplane.parm", "px4": ".px4.params"}
"""Autopilot -> the suffix of its parameter file's default name, ``<vehicle stem><suffix>``."""


def _params_file(sec, path, autopilot):
    """The parameter file named by ``sec``'s ``params`` key (a file name, looked up beside
    the vehicle file, then in ``vehicles/``, so that a copy of a vehicle file elsewhere
    keeps its file), else ``<stem><suffix>`` beside it when that exists; absolute Path
    or None."""
    name = sec.raw("params", None) if sec is not None else None
    if name is None:
        default = path.with_name(path.stem + AUTOPILOT_PARAMS[autopilot])
        return default.resolve() if default.is_file() else None
    plain = isinstance(name, str) and name.strip() and "/" not in name and "\\" not in name
    for folder in (path.parent, VEHICLE_DIR) if plain else ():
        if (folder / name).is_file():
            return (folder / name).resolve()
    raise sec.error(
        "params", name, f"expected the name of a file beside {path.name} or in {VEHICLE_DIR}"
    )


def _autopilot(sec, path):
    """[autopilot] -> (ardupilot outputs, px4 airframe, px4 mix, {autopilot: parameter
    file}), None for each missing."""
    outputs = airframe = mix = None
    ap = sec.section("ardupilot") if sec.has("ardupilot") else None
    px = sec.section("px4") if sec.has("px4") else None
    files = {"arduplane": _params_file(ap, path, "arduplane"), "px4": _params_file(px, path, "px4")}
    if ap is not None:
        raw = ap.raw("outputs")
        if not isinstance(raw, list) or not raw:
            raise ap.error("outputs", raw, "expected a list of [channel, control, kind]")
        outputs, seen = [], set()
        for item in raw:
            ok = isinstance(item, list) and len(item) == 3
            ch, control, kind = item if ok else (None, None, None)
            if not (ok and isinstance(ch, int) and 1 <= ch <= 32) or ch in seen:
                raise ap.error("outputs", item, "expected [channel 1..32 (each once), ...]")
            if control not in AUTOPILOT_CONTROLS:
                raise ap.error("outputs", item, f"control must be one of {AUTOPILOT_CONTROLS}")
            if kind not in OUTPUT_KINDS:
                raise ap.error("outputs", item, f"kind must be one of {OUTPUT_KINDS}")
            seen.add(ch)
            outputs.append((ch, control, kind))
        outputs = tuple(outputs)
        ap.close()
    if px is not None:
        airframe = px.string("airframe")
        table = px.section("mix")
        mix = {}
        for control in list(table.data):
            terms = table.raw(control)
            if control not in AUTOPILOT_CONTROLS:
                raise table.error(control, terms, f"control must be one of {AUTOPILOT_CONTROLS}")
            good = isinstance(terms, list) and terms
            for t in terms if good else ():
                good = good and isinstance(t, list) and len(t) == 2
                good = good and isinstance(t[0], int) and 0 <= t[0] <= 15
                good = good and isinstance(t[1], (int, float)) and math.isfinite(t[1])
                good = good and t[1] != 0
            if not good:
                raise table.error(control, terms, "expected [[index 0..15, weight != 0], ...]")
            mix[control] = tuple((int(i), float(w)) for i, w in terms)
        if not mix:
            raise px.error("mix", table.data, "expected at least one control")
        table.close()
        px.close()
    sec.close()
    return outputs, airframe, mix, {k: v for k, v in files.items() if v is not None}


def _geometry(sec):
    """[[geometry.parts]] -> list of Part; errors name the part and the key."""
    parts = []
    for part in sec.sections("parts"):
        name = part.string("name")
        color = part.string("color", "white")
        if color in GEOMETRY_COLORS:
            color = GEOMETRY_COLORS[color]
        elif not (len(color) == 7 and color[0] == "#" and _is_hex(color[1:])):
            raise part.error(
                "color", color, f"a #rrggbb colour or one of {', '.join(GEOMETRY_COLORS)}"
            )
        raw = part.raw("points_m")
        try:
            pts = np.array(raw, dtype=float)
        except (TypeError, ValueError):
            raise part.error("points_m", raw, "expected a list of [x, y, z] points") from None
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3:
            raise part.error("points_m", raw, "expected 3 or more [x, y, z] points")
        if not np.all(np.isfinite(pts)):
            raise part.error("points_m", raw, "points must be finite")
        moves = part.raw("moves", None)
        hinge = None
        if moves is not None:
            if moves not in MOVING_SURFACES:
                raise part.error("moves", moves, f"one of {', '.join(MOVING_SURFACES)}")
            raw = part.raw("hinge_m")
            try:
                h = np.array(raw, dtype=float)
            except (TypeError, ValueError):
                h = np.zeros(0)
            if h.shape != (2, 3) or not np.all(np.isfinite(h)) or np.allclose(h[0], h[1]):
                raise part.error("hinge_m", raw, "two distinct [x, y, z] points")
            hinge = h
        part.close()
        parts.append(Part(name, color, pts, moves, hinge))
    sec.close()
    return parts


def _is_hex(text):
    return all(c in "0123456789abcdefABCDEF" for c in text)


def _tanks(sections):
    """[[tank]]: position_m, capacity_kg, fuel_kg (initial contents) -> (tanks, fuel)."""
    if len(sections) > mass_mod.MAX_TANKS:
        raise sections[mass_mod.MAX_TANKS].error(
            "(table)", len(sections), f"at most {mass_mod.MAX_TANKS} tanks"
        )
    tanks = np.zeros((mass_mod.MAX_TANKS, mass_mod.N_TANK_FIELDS))
    for i, t in enumerate(sections):
        t.string("name", f"tank{i}")
        tanks[i, mass_mod.T_POS_B_M : mass_mod.T_POS_B_M + 3] = t.vector("position_m", 3)
        cap = t.number("capacity_kg", lo=0.0, lo_open=True)
        tanks[i, mass_mod.T_CAPACITY_KG] = cap
        tanks[i, mass_mod.T_INITIAL_KG] = t.number("fuel_kg", lo=0.0, hi=cap)
        t.close()
    return tanks, len(sections)


def _free_elevator(sec, params):
    """[controls.elevator.free]: fly stick-free (seed 1.2.4), the elevator a state."""
    k = dynamics.VP_FREE_ELEVATOR
    params[k] = 1.0
    params[k + 1] = sec.number("hinge_inertia_kgm2", lo=0.0, lo_open=True)
    params[k + 2] = sec.number("hinge_damping_nmps", lo=0.0)
    params[k + 3] = sec.number("area_m2", lo=0.0, lo_open=True)
    params[k + 4] = sec.number("chord_m", lo=0.0, lo_open=True)
    params[k + 5] = sec.number("c_h0", 0.0)
    params[k + 6] = sec.number("c_h_alpha")
    params[k + 7] = sec.number("c_h_delta", hi=0.0)
    params[k + 8] = sec.number("c_h_tab")
    params[k + 9] = sec.number("stick_hinge_moment_max_nm", lo=0.0, lo_open=True)
    params[k + 10] = math.radians(sec.number("tab_travel_deg", 0.0, lo=0.0, hi=45.0))
    sec.close()


def _controls(sec, params):
    """Surface deflection limits and pilot signs; flap travel and rate."""
    for name, slot in (
        ("elevator", dynamics.VP_ELEVATOR),
        ("aileron", dynamics.VP_AILERON),
        ("rudder", dynamics.VP_RUDDER),
    ):
        if not sec.has(name):
            continue
        s = sec.section(name)
        s.string("convention")
        params[slot] = math.radians(s.number("positive_deg", lo=0.0, hi=90.0))
        params[slot + 1] = math.radians(s.number("negative_deg", lo=0.0, hi=90.0))
        sign = s.integer("pilot_sign")
        if sign not in (-1, 1):
            raise s.error("pilot_sign", sign, "must be +1 or -1")
        params[slot + 2] = float(sign)
        if name == "elevator" and s.has("free"):
            _free_elevator(s.section("free"), params)
        s.close()
    if sec.has("flaps"):
        f = sec.section("flaps")
        params[dynamics.VP_FLAP_MAX_RAD] = math.radians(f.number("max_deg", lo=0.0, hi=90.0))
        params[dynamics.VP_FLAP_RATE_RADPS] = math.radians(
            f.number("rate_dps", lo=0.0, lo_open=True)
        )
        f.close()
    sec.close()


def load(name_or_path, relative_to=None, overrides=None):
    """Load and validate a vehicle file; raises ConfigError naming file, key and value.

    ``overrides`` {dotted key: value} replace the file's values before it is checked
    (``config.set_key``), as if the file said them."""
    path = resolve(name_or_path, relative_to)
    data = load_toml(path)
    for key, value in (overrides or {}).items():
        set_key(data, key, value, path)
    top = Section(data, path)
    name = top.string("name")
    top.raw("description", "")
    params = np.zeros(dynamics.N_VP)

    mass = top.section("mass")
    params[dynamics.VP_MASS_KG] = mass.number("mass_kg", lo=0.0, lo_open=True)
    params[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3] = mass.vector("cg_m", 3)
    _inertia(mass.section("inertia_kgm2"), params)
    mass.close()

    ref = top.section("reference")
    params[dynamics.VP_S_M2] = ref.number("wing_area_m2", lo=0.0, lo_open=True)
    params[dynamics.VP_B_M] = ref.number("span_m", lo=0.0, lo_open=True)
    params[dynamics.VP_C_M] = ref.number("chord_m", lo=0.0, lo_open=True)
    params[dynamics.VP_AERO_REF_B_M : dynamics.VP_AERO_REF_B_M + 3] = ref.vector(
        "aero_reference_m", 3, [0.0, 0.0, 0.0]
    )
    ref.close()

    ae = top.section("aerodynamics")
    ae.choice("model", ("polynomial", "tabular", "multipoint"))
    conv = ae.choice("rate_convention", ("b/2V", "b/V"))
    params[dynamics.VP_RATE_LENGTH_FACTOR] = 0.5 if conv == "b/2V" else 1.0
    rates = ae.choice("rates_relative_to", ("air", "inertial"), "air")
    params[dynamics.VP_AERO_RATES_INERTIAL] = 1.0 if rates == "inertial" else 0.0
    factors, coef, out = _terms(ae)
    _check_signs(ae, factors, coef, out)
    _compressibility(ae, params)
    tabs = _tables(ae, path, params)
    domain = _domain(ae.section("domain", {}))
    if ae.has("surfaces"):
        surfaces, _surface_names = multipoint.load_multipoint(ae)
    else:
        surfaces = np.zeros((0, multipoint.N_SURF_FIELDS))
    ae.close()
    tanks, n_tanks = _tanks(top.sections("tank"))
    if top.has("propulsion"):
        eng_params, eng_tables = propulsion.load_engine(top.section("propulsion"))
        if int(eng_params[propulsion.EP_FEED_TANK_MASK]) >> n_tanks > 0:
            raise top.error(
                "propulsion.feed_tanks",
                top.data["propulsion"]["feed_tanks"],
                f"the file has {n_tanks} tank(s)",
            )
    else:
        eng_params, eng_tables = np.zeros(0), np.zeros(0)
    gear_sections = top.sections("gear")
    if len(gear_sections) > state.MAX_CONTACTS:
        raise top.error("gear", len(gear_sections), f"at most {state.MAX_CONTACTS} contacts")
    # Retractable contacts go last, so that with the gear up the fixed ones are a prefix.
    retracts = [sec.boolean("retractable", False) for sec in gear_sections]
    for sec in gear_sections:
        sec.data.pop("retractable", None)
    gear_sections = [s for s, r in zip(gear_sections, retracts, strict=True) if not r] + [
        s for s, r in zip(gear_sections, retracts, strict=True) if r
    ]
    params[dynamics.VP_N_FIXED_CONTACTS] = len(retracts) - sum(retracts)
    system = top.section("landing_gear", {})
    if any(retracts):
        params[dynamics.VP_GEAR_RATE_PER_S] = 1.0 / system.number(
            "transition_s", lo=0.0, lo_open=True
        )
    system.close()
    contacts = gear.load_gear(
        gear_sections, tuple(params[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3])
    ).contacts
    params[dynamics.VP_N_CONTACTS] = contacts.shape[0]
    if contacts.shape[0] == 0:
        contacts = np.zeros((1, gear.N_GEAR_FIELDS))
    _controls(top.section("controls", {}), params)
    thrust = top.section("thrust_standin", {})
    params[dynamics.VP_THRUST_MAX_N] = thrust.number("max_n", 0.0, lo=0.0)
    params[dynamics.VP_THRUST_POINT_B_M : dynamics.VP_THRUST_POINT_B_M + 3] = thrust.vector(
        "point_m", 3, [0.0, 0.0, 0.0]
    )
    thrust.close()
    initial = None
    if top.has("initial"):
        ini = top.section("initial")
        initial = InitialTrim(
            ini.number("kcas", lo=0.0, lo_open=True, hi=1000.0),
            ini.number("alt_ft", lo=H_MIN_M / FT_M, hi=H_MAX_M / FT_M),
        )
        ini.close()
    geometry = _geometry(top.section("geometry", {}))
    ap_outputs, px4_airframe, px4_mix, params_files = _autopilot(top.section("autopilot", {}), path)
    top.close()
    model = dynamics.Model(
        params,
        factors,
        coef,
        out,
        *tabs,
        domain,
        surfaces,
        tanks,
        eng_params,
        eng_tables,
        contacts,
    )
    return Vehicle(
        name, path, model, initial, geometry, ap_outputs, px4_airframe, px4_mix, params_files
    )
