"""Aerodynamic model identification (seed 3.1.4): polynomial models fitted to flight data.

From logged flight data the six body-axis coefficients are computed as a flight tester
would, from the measured accelerations, rates and mass properties, minus propulsion;
polynomial terms are chosen from a candidate set by multivariate orthogonal functions
with a predicted-squared-error stopping rule (Morelli 1995, the seed's Reference 12);
their coefficients fitted by least squares; and the result written as the
``[[aerodynamics.terms]]`` block of a vehicle file. :func:`fit_multipoint` fits the
section coefficients C_i of the seed's strip form (eq. 61-62) for a multipoint vehicle.

Input: CSV files, one row per sample, units in the column names
------------------------------------------------------------------
The logs of ``sitl run --log`` are in this format (``sitl.runtime.log``), and so are the JSBSim
flights of :func:`sitl.tools.manoeuvre.jsbsim_flight`. Required columns:

=====================================  ================================================
``t_s``                                time, s (uniform steps; a jump starts a segment)
``airspeed_mps``                       true airspeed, m/s
``alpha_deg`` | ``alpha_rad``          angle of attack
``beta_deg`` | ``beta_rad``            sideslip
``p_radps, q_radps, r_radps``          body rates relative to the air (= to the Earth
                                       in still air), rad/s (or ``_dps``)
``ax_b_mps2, ay_b_mps2, az_b_mps2``    specific force (non-gravitational acceleration)
                                       at the CG, body FRD, m/s^2
``qbar_pa`` | ``rho_kgpm3``            dynamic pressure, Pa, or density (qbar = rho V^2/2)
``elevator_deg, aileron_deg,           surface deflections in the vehicle file's sign
rudder_deg``  (or ``_rad``)            convention
=====================================  ================================================

Optional columns (what is used without them in brackets):

- ``flap_deg`` (0); ``mach`` (none: no mach terms); ``qbar_induced_pa`` (the propeller
  slipstream's dynamic pressure: the variable ``slipstream`` = qbar_induced / qbar;
  without it no slipstream terms); ``wow`` (rows with weight on wheels are dropped);
  ``vehicle`` (logs of several vehicles: choose one with ``vehicle_name``);
- ``p_i_radps, q_i_radps, r_i_radps``: rates relative to inertial space, for the
  equations of motion (the rates above);
- ``pdot_radps2, qdot_radps2, rdot_radps2``: angular accelerations relative to
  inertial space, and ``alpha_dot_radps``: without them the rates and alpha are
  differentiated by central differences over ``smooth_s`` (0.2 s by default) and
  every other signal averaged over the same window (consistent filtering, see
  :func:`samples_from_log`); the first and last half-windows of each segment are
  dropped. Log at 50 Hz or more for this (``sitl run --log-rate 50``);
- ``prop_fx_b_n, prop_fy_b_n, prop_fz_b_n, prop_l_b_nm, prop_m_b_nm, prop_n_b_nm``:
  propulsion force and moment about the CG, body axes (``thrust_n`` along the vehicle
  file's thrust axis at its thrust point, with a warning: engine torque, gyroscopic
  moment and p-factor then stay in C_l and C_n; a vehicle with an engine and neither
  is an error). ``sitl run --log`` logs all of these (``sitl.physics.dynamics.OUTPUT_COLUMNS``);
- ``mass_kg`` and ``fuel_kg``; ``ixx_kgm2 .. iyz_kgm2`` (products +integral(x y dm),
  body FRD); ``cg_x_m, cg_y_m, cg_z_m`` (CG about the body reference point, body
  FRD): else the vehicle file's, with ``fuel_kg`` shared over its tanks as loaded.

The coefficients (body FRD, moments about the vehicle's aerodynamic reference point):
F_a = m a_b - F_prop, M_cg = J w' + w x (J w) - M_prop, M_ref = M_cg - (r_ref - r_cg) x
F_a, and C_X = F_ax / (qbar S), C_l = M_x / (qbar S b), C_m = M_y / (qbar S c),
C_n = M_z / (qbar S b). The model variables are those of ``sitl.physics.aero.polynomial``: angles
and surfaces in rad, rates made nondimensional with the vehicle's rate convention
(p b/2V, q c/2V, alpha_dot c/2V for "b/2V"), so a fitted coefficient is what a
``[[aerodynamics.terms]]`` entry means.

Selection (:func:`select_terms`)
--------------------------------
Forward selection by multivariate orthogonal functions: the constant is always in; at
each step every remaining candidate is orthogonalised (modified Gram-Schmidt) against
the chosen ones, and the one that lowers the residual sum of squares most enters. A
candidate with less than ``COLLINEAR_FRACTION`` of its variance left after
orthogonalisation is collinear with the chosen terms: it is dropped with a warning that
names it and them. The number of terms minimises the predicted squared error
PSE = SSE / N + sigma_max^2 p / N, sigma_max^2 = sum (z - mean z)^2 / N (Morelli).
The coefficients of the chosen terms come from ordinary least squares on the original
(polynomial) regressors; standard errors two ways: ``se`` for white residuals
(s^2 (X^T X)^-1, s^2 = SSE / (N - p)) and ``se_coloured`` for coloured residuals (the
sandwich (X^T X)^-1 X^T R X (X^T X)^-1 with the residual autocorrelation R, Bartlett
window, Morelli & Klein's correction; the honest one for modelling error). The
condition number is that of the chosen regressors scaled to unit length.

Bad input raises :class:`FitError` naming the file, the column and the value: missing
columns or columns without a unit, non-finite values, too few samples; constant and
collinear regressors are warnings that name their columns.
"""

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl.physics import dynamics, propulsion
from sitl.physics import mass as mass_mod
from sitl.physics.aero import polynomial as aero
from sitl.runtime import options

OUTPUTS = ("C_X", "C_Y", "C_Z", "C_l", "C_m", "C_n")
"""The body-axis coefficients identified (``sitl.physics.aero.polynomial.OUTPUTS`` names)."""

VARIABLES = (
    "alpha",
    "beta",
    "p",
    "q",
    "r",
    "alpha_dot",
    "elevator",
    "aileron",
    "rudder",
    "flap",
    "slipstream",
    "mach",
)
"""Model variables (``sitl.physics.aero.polynomial.VARIABLES`` names) the candidates may use."""

_LON = [
    "alpha",
    "alpha^2",
    "alpha^3",
    "q",
    "alpha_dot",
    "elevator",
    "elevator*slipstream",
    "alpha*elevator",
    "elevator^2",
    "alpha*q",
    "beta^2",
    "flap",
    "alpha*flap",
]
_LAT = [
    "beta",
    "p",
    "r",
    "aileron",
    "rudder",
    "rudder*slipstream",
    "alpha*beta",
    "alpha*p",
    "alpha*r",
    "alpha*aileron",
    "beta^3",
]
CANDIDATES = {
    "C_X": [c for c in _LON if c not in ("alpha_dot", "elevator*slipstream")],
    "C_Y": [c for c in _LAT if c != "alpha*aileron"],
    "C_Z": [c for c in _LON if c != "elevator*slipstream"],
    "C_l": list(_LAT),
    "C_m": list(_LON),
    "C_n": list(_LAT),
}
"""Default candidate terms per output, besides the constant (always in): a factor list
joined by ``*``, with ``^k`` for powers."""

COLLINEAR_FRACTION = 1e-4
"""A candidate is collinear with the chosen terms when less than this fraction of its
variance (about its mean) is left after orthogonalisation against them."""
CONDITION_WARN = 1e4
"""Condition number of the chosen (unit-scaled) regressors above which a warning names
the two most correlated columns."""
CONDITION_FAIL = 1e10
"""Above this condition number the chosen regressors are dependent in double precision:
the fit is refused (the flight did not excite them)."""
CONSTANT_FRACTION = 1e-12
"""A column whose variance about its mean is below this fraction of its mean square is
constant in the data (to about 1e-6 of its size)."""
MIN_SAMPLES = 50
SAMPLES_PER_CANDIDATE = 5
"""Too few samples: fewer than max(MIN_SAMPLES, this times the candidates)."""
MIN_QBAR_PA = 20.0
"""Rows with less dynamic pressure (about 6 m/s at sea level) are dropped."""
SMOOTH_S = 0.2
"""Default window of the numerical derivatives and of the consistent filtering, s."""


class FitError(ValueError):
    """Bad identification input; the message names the file, the column and the value."""


# ----------------------------------------------------------------------------- terms
def parse_term(text):
    """``"alpha^2*q"`` -> ("alpha", "alpha", "q") (sorted factor names; () for "1")."""
    text = text.strip()
    if text in ("1", ""):
        return ()
    factors = []
    for part in text.split("*"):
        name, _, power = part.strip().partition("^")
        if name not in VARIABLES:
            raise FitError(
                f"term {text!r}: unknown variable {name!r}; known: {', '.join(VARIABLES)}"
            )
        try:
            k = int(power) if power else 1
        except ValueError:
            raise FitError(f"term {text!r}: power {power!r} is not an integer") from None
        if not 1 <= k <= aero.MAX_FACTORS:
            raise FitError(f"term {text!r}: power {k} outside 1..{aero.MAX_FACTORS}")
        factors += [name] * k
    if len(factors) > aero.MAX_FACTORS:
        raise FitError(f"term {text!r}: more than {aero.MAX_FACTORS} factors")
    return tuple(sorted(factors, key=VARIABLES.index))


def term_name(factors):
    """("alpha", "alpha", "q") -> "alpha^2*q"; () -> "1"."""
    if not factors:
        return "1"
    parts = []
    for name in dict.fromkeys(factors):
        k = factors.count(name)
        parts.append(name if k == 1 else f"{name}^{k}")
    return "*".join(parts)


def regressor(factors, variables):
    """Product of the variables (dict name -> (N,)) named in factors; ones for ()."""
    n = len(next(iter(variables.values())))
    x = np.ones(n)
    for f in factors:
        x = x * variables[f]
    return x


# --------------------------------------------------------------------------- reading
@dataclass
class Log:
    """One CSV file: ``columns`` name -> float64 (N,), in file order of rows."""

    path: str
    columns: dict


def read_log(path, vehicle_name=None):
    """Read a CSV log into a :class:`Log`; a ``vehicle`` column selects ``vehicle_name``
    (required when the log holds several). Raises FitError naming file and column."""
    path = str(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise FitError(f"{path}: cannot read: {e.strerror}") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise FitError(f"{path}: not a CSV text file: {e}") from None
    if not rows:
        raise FitError(f"{path}: empty file (expected a header row of column names)")
    head = [h.strip() for h in rows[0]]
    body = []
    for n, r in enumerate(rows[1:], 2):
        if not r:
            continue
        if len(r) != len(head):
            raise FitError(f"{path}: row {n} has {len(r)} fields, the header {len(head)}")
        body.append(r)
    if "vehicle" in head:
        j = head.index("vehicle")
        names = sorted({r[j] for r in body})
        if vehicle_name is None and len(names) > 1:
            raise FitError(
                f"{path}: column vehicle holds {', '.join(names)}: choose one (vehicle_name)"
            )
        chosen = vehicle_name if vehicle_name is not None else (names[0] if names else None)
        if chosen not in names:
            raise FitError(f"{path}: column vehicle has no {chosen!r}; it holds {names}")
        body = [r for r in body if r[j] == chosen]
    cols = {}
    for j, name in enumerate(head):
        if name == "vehicle":
            continue
        values = np.empty(len(body))
        for i, r in enumerate(body):
            try:
                values[i] = float(r[j])
            except ValueError:
                raise FitError(
                    f"{path}: column {name} = {r[j]!r} at row {i + 2}: not a number"
                ) from None
        cols[name] = values
    return Log(path, cols)


_ANGLE_UNITS = {"_deg": math.pi / 180.0, "_rad": 1.0}
_RATE_UNITS = {"_radps": 1.0, "_dps": math.pi / 180.0}


def _column(log, base, units, required=True, what=""):
    """(values in SI, column name) of ``base`` with one of ``units`` ({suffix: factor});
    a column named base without a known unit is an error; None when absent and not
    required."""
    for suffix, k in units.items():
        name = base + suffix
        if name in log.columns:
            return log.columns[name] * k, name
    expected = " or ".join(base + s for s in units)
    for name in log.columns:
        rest = name[len(base) + 1 :] if name.startswith(base + "_") else None
        if name == base or (rest is not None and "_" not in rest):
            raise FitError(
                f"{log.path}: column {name} has no known unit: expected {expected}{what}"
            )
    if required:
        raise FitError(f"{log.path}: missing column {expected}{what}")
    return None


def _missing(log, names, what):
    miss = [n for n in names if n not in log.columns]
    if miss:
        raise FitError(f"{log.path}: missing column(s) {', '.join(miss)}{what}")


# ------------------------------------------------------------------------ vehicle
@dataclass
class Airframe:
    """What the identification needs from a vehicle file (SI, body FRD)."""

    file: str
    name: str
    model: object
    s_m2: float
    b_m: float
    c_m: float
    aero_ref_m: np.ndarray
    rate_length_factor: float
    rates_inertial: bool
    thrust_point_m: np.ndarray
    thrust_axis: np.ndarray
    has_engine: bool

    def mass_properties(self, fuel_total_kg=None):
        """(mass kg, cg (3,), inertia (6,) ixx iyy izz ixy ixz iyz) with the tanks as
        loaded, or with ``fuel_total_kg`` shared over them in that proportion."""
        m = self.model
        fuel = m.tanks[:, mass_mod.T_INITIAL_KG].copy()
        if fuel_total_kg is not None:
            total = fuel.sum()
            share = fuel / total if total > 0.0 else (m.tanks[:, mass_mod.T_CAPACITY_KG] > 0)
            share = share / max(float(np.sum(share)), 1e-300)
            fuel = share * fuel_total_kg
        r = mass_mod.mass_properties(
            m.params[dynamics.VP_MASS_KG : dynamics.VP_MASS_KG + 10], m.tanks, fuel, 0.0
        )
        return float(r[0]), np.array(r[1:4]), np.array(r[4:10])


def airframe(vehicle):
    """:class:`Airframe` of a vehicle name or file (``sitl.runtime.vehicle_file``)."""
    from sitl.runtime import vehicle_file

    v = vehicle_file.load(vehicle)
    p = v.model.params
    eng = v.model.eng_params
    if eng.shape[0] > 0:
        tp = np.array(eng[propulsion.EP_THRUST_POINT_B_M : propulsion.EP_THRUST_POINT_B_M + 3])
        ta = np.array(eng[propulsion.EP_THRUST_AXIS_B : propulsion.EP_THRUST_AXIS_B + 3])
        has_engine = True
    else:
        tp = np.array(p[dynamics.VP_THRUST_POINT_B_M : dynamics.VP_THRUST_POINT_B_M + 3])
        ta = np.array([1.0, 0.0, 0.0])
        has_engine = p[dynamics.VP_THRUST_MAX_N] > 0.0
    return Airframe(
        str(v.file),
        v.name,
        v.model,
        float(p[dynamics.VP_S_M2]),
        float(p[dynamics.VP_B_M]),
        float(p[dynamics.VP_C_M]),
        np.array(p[dynamics.VP_AERO_REF_B_M : dynamics.VP_AERO_REF_B_M + 3]),
        float(p[dynamics.VP_RATE_LENGTH_FACTOR]),
        bool(p[dynamics.VP_AERO_RATES_INERTIAL] == 1.0),
        tp,
        ta,
        bool(has_engine),
    )


# ------------------------------------------------------------------- coefficients
@dataclass
class Samples:
    """Identification data, N samples in rows (SI, body FRD).

    ``variables``: model variable name -> (N,) (angles rad, rates nondimensional,
    ``slipstream`` ratio, ``mach``); ``rates_radps``: p, q, r, alpha_dot -> (N,) rad/s;
    ``coefficients``: C_X .. C_n -> (N,); ``force_n`` (N, 3) aerodynamic force,
    ``moment_nm`` (N, 3) aerodynamic moment about the aerodynamic reference point;
    ``qbar_pa``, ``airspeed_mps``, ``t_s``, ``segment`` (N,) the segment (file and
    stretch of uniform time) each row comes from; ``files``; ``notes`` (warnings)."""

    t_s: np.ndarray
    segment: np.ndarray
    qbar_pa: np.ndarray
    airspeed_mps: np.ndarray
    variables: dict
    rates_radps: dict
    coefficients: dict
    force_n: np.ndarray
    moment_nm: np.ndarray
    files: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def n(self):
        return self.t_s.shape[0]

    def take(self, mask):
        """The samples where ``mask`` (N,) is True."""
        return Samples(
            self.t_s[mask],
            self.segment[mask],
            self.qbar_pa[mask],
            self.airspeed_mps[mask],
            {k: v[mask] for k, v in self.variables.items()},
            {k: v[mask] for k, v in self.rates_radps.items()},
            {k: v[mask] for k, v in self.coefficients.items()},
            self.force_n[mask],
            self.moment_nm[mask],
            list(self.files),
            list(self.notes),
        )


def derivative(t_s, y, window_s=SMOOTH_S):
    """dy/dt of uniformly sampled y (N,): the central difference over +-m samples,
    d_i = (y_(i+m) - y_(i-m)) / (2 m dt), m = max(1, round(window_s / (2 dt))). It is
    exactly the mean of the derivative of the linear interpolant of y over the window
    [t_i - m dt, t_i + m dt], the window :func:`window_mean` averages every other signal
    over. Returns (dydt (N,), m); the first and last m values are NaN."""
    dt = float(np.median(np.diff(t_s))) if t_s.shape[0] > 1 else 1.0
    m = max(1, int(round(0.5 * window_s / dt)))
    d = np.full(y.shape[0], np.nan)
    if y.shape[0] > 2 * m:
        d[m:-m] = (y[2 * m :] - y[: -2 * m]) / (2 * m * dt)
    return d, m


def window_mean(y, m):
    """Mean of the linear interpolant of y (N,) over +-m samples (trapezoid weights
    1/2, 1, .., 1, 1/2 over 2 m), the window of :func:`derivative`; NaN at the ends."""
    w = np.ones(2 * m + 1)
    w[0] = w[-1] = 0.5
    w /= 2 * m
    out = np.full(y.shape[0], np.nan)
    if y.shape[0] > 2 * m:
        out[m:-m] = np.convolve(y, w, mode="valid")
    return out


def _segments(t, path):
    """Segment index (N,) of stretches with uniform time steps (within 1 %)."""
    if t.shape[0] < 2:
        return np.zeros(t.shape[0], dtype=int)
    dt = np.diff(t)
    good = dt[dt > 0.0]
    if good.size == 0:
        raise FitError(f"{path}: column t_s does not increase (t_s = {t[0]:g} throughout)")
    step = float(np.median(good))
    breaks = np.abs(dt - step) > 0.01 * step
    return np.concatenate([[0], np.cumsum(breaks)])


def _first_bad(values):
    bad = np.nonzero(~np.isfinite(values))[0]
    return int(bad[0]) if bad.size else None


_USED_PREFIXES = {
    "t", "airspeed", "alpha", "beta", "p", "q", "r", "ax", "ay", "az", "qbar", "rho",
    "elevator", "aileron", "rudder", "flap", "mach", "pdot", "qdot", "rdot", "prop",
    "thrust", "mass", "fuel", "ixx", "iyy", "izz", "ixy", "ixz", "iyz", "cg", "rpm",
    "shaft", "wow",
}  # fmt: skip
"""First words of the columns that are read (checked for non-finite values)."""


def samples_from_log(log, frame, smooth_s=SMOOTH_S):
    """The :class:`Samples` of one :class:`Log` for the :class:`Airframe` ``frame``.

    Missing angular accelerations and alpha-dot are differentiated (:func:`derivative`)
    and then every other signal is averaged over the same window (:func:`window_mean`):
    consistent filtering, under which the equations of motion still hold for the
    filtered signals, also across the instantaneous steps of a 3-2-1-1."""
    path = log.path
    notes = []
    _missing(log, ["t_s"], "")
    t = log.columns["t_s"]
    n = t.shape[0]
    if n < 3:
        raise FitError(f"{path}: {n} data row(s): too few to fit (at least 3)")
    for name, values in log.columns.items():
        if name.split("_")[0] in _USED_PREFIXES:
            bad = _first_bad(values)
            if bad is not None:
                raise FitError(
                    f"{path}: column {name} = {float(values[bad])!r} at row {bad + 2}: not finite"
                )
    seg = _segments(t, path)
    have_dots = all(f"{c}dot_radps2" in log.columns for c in "pqr")
    numeric = not have_dots or "alpha_dot_radps" not in log.columns
    if numeric:
        longest_s = max(float(np.ptp(t[seg == sg])) for sg in np.unique(seg))
        if smooth_s >= longest_s:
            raise FitError(
                f"{path}: the derivative window {smooth_s:g} s (--smooth-s) is not shorter "
                f"than the log's longest stretch of uniform time steps ({longest_s:g} s)"
            )
    dots = [None, None, None]
    alpha_dot = log.columns.get("alpha_dot_radps")
    if numeric:
        raw_rates = [_column(log, c, _RATE_UNITS, what=" (body rate)")[0] for c in "pqr"]
        raw_in = [log.columns.get(f"{c}_i_radps", raw_rates[i]) for i, c in enumerate("pqr")]
        raw_alpha = _column(log, "alpha", _ANGLE_UNITS)[0]
        wanted = [] if have_dots else list(range(3))
        smoothed = {}
        for k in range(3):
            dots[k] = np.full(n, np.nan)
        if alpha_dot is None:
            alpha_dot = np.full(n, np.nan)
        for sg in np.unique(seg):
            idx = np.nonzero(seg == sg)[0]
            for k in wanted:
                dots[k][idx], m = derivative(t[idx], raw_in[k][idx], smooth_s)
            if "alpha_dot_radps" not in log.columns:
                alpha_dot[idx], m = derivative(t[idx], raw_alpha[idx], smooth_s)
            for name, values in log.columns.items():
                if name in ("t_s", "wow"):
                    continue
                smoothed.setdefault(name, np.full(n, np.nan))[idx] = window_mean(values[idx], m)
        if have_dots:
            dots = [smoothed[f"{c}dot_radps2"] for c in "pqr"]
        if "alpha_dot_radps" in log.columns:
            alpha_dot = smoothed["alpha_dot_radps"]
        log = Log(path, {**log.columns, **smoothed})
        what = "p, q, r and alpha" if not have_dots else "alpha"
        if have_dots and "alpha_dot_radps" in log.columns:
            what = ""
        notes.append(
            f"{path}: no {'pdot_radps2, qdot_radps2, rdot_radps2, ' if not have_dots else ''}"
            f"alpha_dot_radps: {what} differentiated over {smooth_s:g} s and every other "
            "signal averaged over the same window (consistent filtering; the ends of "
            "each segment dropped)"
        )
    else:
        dots = [log.columns[f"{c}dot_radps2"] for c in "pqr"]
    V = _column(log, "airspeed", {"_mps": 1.0})[0]
    alpha = _column(log, "alpha", _ANGLE_UNITS)[0]
    beta = _column(log, "beta", _ANGLE_UNITS)[0]
    rates = [_column(log, c, _RATE_UNITS, what=" (body rate)")[0] for c in "pqr"]
    _missing(log, ["ax_b_mps2", "ay_b_mps2", "az_b_mps2"], " (specific force at the CG)")
    acc = np.column_stack([log.columns[f"a{c}_b_mps2"] for c in "xyz"])
    if "qbar_pa" in log.columns:
        qbar = log.columns["qbar_pa"].copy()
    elif "rho_kgpm3" in log.columns:
        qbar = 0.5 * log.columns["rho_kgpm3"] * V * V
    else:
        raise FitError(f"{path}: missing column qbar_pa or rho_kgpm3 (dynamic pressure)")
    surf = {}
    for name in ("elevator", "aileron", "rudder"):
        surf[name] = _column(log, name, _ANGLE_UNITS, what=" (surface deflection)")[0]
    flap = _column(log, "flap", _ANGLE_UNITS, required=False)
    if flap is None:
        surf["flap"] = np.zeros_like(t)
        notes.append(f"{path}: no flap_deg column: flaps taken as 0")
    else:
        surf["flap"] = flap[0]
    inertial = [log.columns.get(f"{c}_i_radps", rates[i]) for i, c in enumerate("pqr")]  # rad/s
    valid = np.ones(n, dtype=bool)
    for d in (*dots, alpha_dot, V):
        valid &= np.isfinite(d)

    # Mass properties.
    fuel = log.columns.get("fuel_kg")
    m_file, cg_file, inertia_file = frame.mass_properties(
        None if fuel is None else float(np.nanmedian(fuel))
    )
    mass = log.columns.get("mass_kg", np.full(n, m_file))
    inames = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
    if all(f"{c}_kgm2" in log.columns for c in inames):
        inertia = np.column_stack([log.columns[f"{c}_kgm2"] for c in inames])
    else:
        inertia = np.tile(inertia_file, (n, 1))
        notes.append(f"{path}: no ixx_kgm2 .. iyz_kgm2: inertia from {frame.file}")
    if all(f"cg_{c}_m" in log.columns for c in "xyz"):
        cg = np.column_stack([log.columns[f"cg_{c}_m"] for c in "xyz"])
    else:
        cg = np.tile(cg_file, (n, 1))

    # Propulsion.
    pnames = ("prop_fx_b_n", "prop_fy_b_n", "prop_fz_b_n", "prop_l_b_nm", "prop_m_b_nm")
    pnames += ("prop_n_b_nm",)
    if all(c in log.columns for c in pnames):
        f_prop = np.column_stack([log.columns[c] for c in pnames[:3]])
        m_prop = np.column_stack([log.columns[c] for c in pnames[3:]])
    elif "thrust_n" in log.columns:
        thrust = log.columns["thrust_n"]
        f_prop = thrust[:, None] * frame.thrust_axis[None, :]
        m_prop = np.cross(frame.thrust_point_m[None, :] - cg, f_prop)
        spin = ("rpm" in log.columns and "shaft_power_w" in log.columns) and frame.has_engine
        if spin and frame.model.eng_params.shape[0] > 0:
            # As sitl.physics.propulsion: torque reaction -sense Q along the shaft, and the
            # gyroscopic -omega x H, H = sense I_p Omega along it.
            eng = frame.model.eng_params
            sense = float(eng[propulsion.EP_SENSE])
            omega = log.columns["rpm"] / propulsion.RPM_PER_RADPS
            q_shaft = np.where(
                omega > 1.0, log.columns["shaft_power_w"] / np.maximum(omega, 1.0), 0.0
            )
            h = sense * float(eng[propulsion.EP_INERTIA_KGM2]) * omega
            w_i = np.column_stack(
                [log.columns.get(f"{c}_i_radps", rates[i]) for i, c in enumerate("pqr")]
            )
            m_prop = m_prop - (sense * q_shaft)[:, None] * frame.thrust_axis[None, :]
            m_prop = m_prop - np.cross(w_i, h[:, None] * frame.thrust_axis[None, :])
            left = "p-factor stays in the moments"
        else:
            left = "engine torque, gyroscopic moment and p-factor stay in C_l, C_m and C_n"
        if np.any(thrust != 0.0):
            notes.append(
                f"{path}: no {', '.join(pnames)}: propulsion from thrust_n along the thrust "
                "axis at the thrust point of the vehicle file"
                + (
                    ", the torque reaction from shaft_power_w / rpm and the gyroscopic "
                    "moment from rpm and the propeller's inertia"
                    if spin
                    else ""
                )
                + f"; {left}"
            )
    elif frame.has_engine:
        raise FitError(
            f"{path}: missing column(s) {', '.join(pnames)} or thrust_n: the vehicle "
            f"{frame.file} has an engine, whose force must be taken out"
        )
    else:
        f_prop = np.zeros((n, 3))
        m_prop = np.zeros((n, 3))

    # Aerodynamic force and moment.
    force = mass[:, None] * acc - f_prop
    ixx, iyy, izz, ixy, ixz, iyz = inertia.T
    w = np.column_stack(inertial)
    wd = np.column_stack(dots)
    jw = np.column_stack(
        [
            ixx * w[:, 0] - ixy * w[:, 1] - ixz * w[:, 2],
            -ixy * w[:, 0] + iyy * w[:, 1] - iyz * w[:, 2],
            -ixz * w[:, 0] - iyz * w[:, 1] + izz * w[:, 2],
        ]
    )
    jwd = np.column_stack(
        [
            ixx * wd[:, 0] - ixy * wd[:, 1] - ixz * wd[:, 2],
            -ixy * wd[:, 0] + iyy * wd[:, 1] - iyz * wd[:, 2],
            -ixz * wd[:, 0] - iyz * wd[:, 1] + izz * wd[:, 2],
        ]
    )
    m_cg = jwd + np.cross(w, jw) - m_prop
    m_ref = m_cg - np.cross(frame.aero_ref_m[None, :] - cg, force)

    # Rows used: airborne, enough dynamic pressure, derivatives valid.
    if "wow" in log.columns:
        ground = log.columns["wow"] != 0.0
        if ground.any():
            notes.append(f"{path}: {int(ground.sum())} rows with wow != 0 dropped")
        valid &= ~ground
    low = qbar < MIN_QBAR_PA
    if low.any():
        notes.append(f"{path}: {int(low.sum())} rows with qbar_pa < {MIN_QBAR_PA:g} dropped")
    valid &= ~low

    qs = np.where(valid, qbar, 1.0) * frame.s_m2
    vv = np.where(valid, V, 1.0)
    k = frame.rate_length_factor
    air_rates = rates
    if frame.rates_inertial:
        air_rates = inertial
    variables = {
        "alpha": alpha,
        "beta": beta,
        "p": air_rates[0] * k * frame.b_m / vv,
        "q": air_rates[1] * k * frame.c_m / vv,
        "r": air_rates[2] * k * frame.b_m / vv,
        "alpha_dot": alpha_dot * k * frame.c_m / vv,
        **surf,
    }
    if "qbar_induced_pa" in log.columns:
        variables["slipstream"] = log.columns["qbar_induced_pa"] / np.where(valid, qbar, 1.0)
    if "mach" in log.columns:
        variables["mach"] = log.columns["mach"]
    coefficients = {
        "C_X": force[:, 0] / qs,
        "C_Y": force[:, 1] / qs,
        "C_Z": force[:, 2] / qs,
        "C_l": m_ref[:, 0] / (qs * frame.b_m),
        "C_m": m_ref[:, 1] / (qs * frame.c_m),
        "C_n": m_ref[:, 2] / (qs * frame.b_m),
    }
    out = Samples(
        t,
        seg,
        qbar,
        V,
        variables,
        {"p": air_rates[0], "q": air_rates[1], "r": air_rates[2], "alpha_dot": alpha_dot},
        coefficients,
        force,
        m_ref,
        [path],
        notes,
    )
    out = out.take(valid)
    for k, v in out.coefficients.items():
        bad = _first_bad(v)
        if bad is not None:
            raise FitError(
                f"{path}: {k} is not finite at t_s = {out.t_s[bad]:g} (check the inputs)"
            )
    return out


def load_samples(paths, vehicle, vehicle_name=None, smooth_s=SMOOTH_S):
    """:class:`Samples` of several logs together (their segments numbered apart)."""
    frame = vehicle if isinstance(vehicle, Airframe) else airframe(vehicle)
    parts = [samples_from_log(read_log(p, vehicle_name), frame, smooth_s) for p in paths]
    if not parts:
        raise FitError("no data files given")
    offset = 0
    for s in parts:
        s.segment = s.segment + offset
        offset = int(s.segment.max()) + 1 if s.n else offset
    names = set.intersection(*(set(s.variables) for s in parts))
    for s in parts:
        for k in set(s.variables) - names:
            s.notes.append(f"{s.files[0]}: variable {k} is not in every file: not used")
    return Samples(
        np.concatenate([s.t_s for s in parts]),
        np.concatenate([s.segment for s in parts]),
        np.concatenate([s.qbar_pa for s in parts]),
        np.concatenate([s.airspeed_mps for s in parts]),
        {k: np.concatenate([s.variables[k] for s in parts]) for k in sorted(names)},
        {k: np.concatenate([s.rates_radps[k] for s in parts]) for k in parts[0].rates_radps},
        {k: np.concatenate([s.coefficients[k] for s in parts]) for k in OUTPUTS},
        np.concatenate([s.force_n for s in parts]),
        np.concatenate([s.moment_nm for s in parts]),
        [f for s in parts for f in s.files],
        [m for s in parts for m in s.notes],
    )


# ------------------------------------------------------------------------ selection
@dataclass
class OutputFit:
    """The fitted model of one coefficient: ``terms`` (factor tuples, the constant
    first), ``coef``, ``se`` (white residuals), ``se_coloured`` (coloured residuals),
    fit quality on the data it was fitted to, the condition number of the chosen
    regressors, the order of entry with the PSE after each, and warnings."""

    output: str
    terms: list
    coef: np.ndarray
    se: np.ndarray
    se_coloured: np.ndarray
    r2: float
    rms: float
    pse: float
    condition: float
    n: int
    entry: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    measured: np.ndarray | None = None
    fitted: np.ndarray | None = None

    def predict(self, variables):
        x = np.column_stack([regressor(t, variables) for t in self.terms])
        return x @ self.coef

    def as_dict(self):
        return {
            "output": self.output,
            "terms": [
                {
                    "term": term_name(t),
                    "factors": list(t),
                    "coef": float(c),
                    "se": float(s),
                    "se_coloured": float(sc),
                }
                for t, c, s, sc in zip(
                    self.terms, self.coef, self.se, self.se_coloured, strict=True
                )
            ],
            "r2": self.r2,
            "rms": self.rms,
            "pse": self.pse,
            "condition_number": self.condition,
            "n": self.n,
            "entry": self.entry,
            "warnings": self.warnings,
        }


def select_terms(columns, z, forced=1, max_terms=None):
    """Forward selection by multivariate orthogonal functions with the PSE rule.

    ``columns``: list of (name, x (N,)) candidate regressors, the first ``forced`` of
    them always in (in order); z (N,) the measured coefficient. Returns (chosen indices
    in order of entry, [(name, PSE after it enters)], warnings). See the module doc."""
    n = z.shape[0]
    sst = float(np.sum((z - z.mean()) ** 2))
    sigma2_max = sst / n
    orth = []  # chosen orthogonal functions
    chosen = []
    warnings = []
    work = [x.astype(float).copy() for _, x in columns]
    var0 = []
    for _, x in columns:
        v = float(np.sum((x - x.mean()) ** 2))
        var0.append(v if v > CONSTANT_FRACTION * float(x @ x) else 0.0)
    remaining = list(range(len(columns)))
    entry = []
    best_pse, best_len = math.inf, 0
    resid = z.astype(float).copy()
    limit = len(columns) if max_terms is None else min(max_terms, len(columns))

    def take(j):
        pj = work[j]
        pp = float(pj @ pj)
        orth.append(pj / math.sqrt(pp))
        chosen.append(j)
        remaining.remove(j)
        q = orth[-1]
        for k in remaining:
            work[k] = work[k] - (q @ work[k]) * q

    for j in range(min(forced, len(columns))):
        take(j)
        resid = resid - (orth[-1] @ resid) * orth[-1]
        sse = float(resid @ resid)
        pse = sse / n + sigma2_max * len(chosen) / n
        entry.append((columns[j][0], pse))
        best_pse, best_len = pse, len(chosen)
    while remaining and len(chosen) < limit:
        gains = []
        for k in list(remaining):
            pk = work[k]
            pp = float(pk @ pk)
            if var0[k] == 0.0 or pp <= COLLINEAR_FRACTION * var0[k]:
                with_ = ", ".join(columns[c][0] for c in chosen)
                if var0[k] == 0.0:
                    warnings.append(f"candidate {columns[k][0]} is constant in the data: left out")
                else:
                    warnings.append(
                        f"candidate {columns[k][0]} is collinear with {with_} "
                        f"({pp / var0[k]:.2e} of its variance independent): left out"
                    )
                remaining.remove(k)
                continue
            gains.append(((pk @ resid) ** 2 / pp, k))
        if not gains:
            break
        _gain, k = max(gains)
        take(k)
        resid = resid - (orth[-1] @ resid) * orth[-1]
        sse = float(resid @ resid)
        pse = sse / n + sigma2_max * len(chosen) / n
        entry.append((columns[k][0], pse))
        if pse < best_pse:
            best_pse, best_len = pse, len(chosen)
    return chosen[:best_len], entry, warnings


def _coloured_covariance(x, resid, segment, xtx_inv):
    """Morelli & Klein's coloured-residual covariance, (X^T X)^-1 X^T R X (X^T X)^-1,
    with R the pooled within-segment residual autocorrelation, Bartlett-windowed to a
    lag of twice the lag where it first falls below 0.05 R(0) (at most a quarter of
    the longest segment)."""
    segs = [np.nonzero(segment == s)[0] for s in np.unique(segment)]
    longest = max(len(i) for i in segs)
    n = resid.shape[0]
    max_lag = max(1, longest // 4)
    r = np.zeros(max_lag + 1)
    for idx in segs:
        e = resid[idx]
        m = min(max_lag, len(e) - 1)
        for k in range(m + 1):
            r[k] += float(e[: len(e) - k] @ e[k:])
    r /= n
    if r[0] <= 0.0:
        return np.zeros(x.shape[1])
    below = np.nonzero(r < 0.05 * r[0])[0]
    lag = min(max_lag, 2 * int(below[0]) if below.size else max_lag)
    w = 1.0 - np.arange(lag + 1) / (lag + 1.0)
    kern = r[: lag + 1] * w
    kernel = np.concatenate([kern[:0:-1], kern])
    s = np.zeros((x.shape[1], x.shape[1]))
    for idx in segs:
        xs = x[idx]
        # the kernel centred on each sample, however short the segment
        kx = np.column_stack(
            [
                np.convolve(xs[:, c], kernel, mode="full")[lag : lag + len(idx)]
                for c in range(x.shape[1])
            ]
        )
        s += xs.T @ kx
    cov = xtx_inv @ s @ xtx_inv
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def fit_output(samples, output, candidates=None, max_terms=None):
    """Select and fit the terms of one output (``OUTPUTS``) on ``samples``; returns an
    :class:`OutputFit`. ``candidates``: term strings besides the constant (default
    ``CANDIDATES[output]``)."""
    z = samples.coefficients[output]
    cands = CANDIDATES[output] if candidates is None else candidates
    terms = [()]
    warnings = []
    for c in cands:
        t = parse_term(c)
        missing = [f for f in t if f not in samples.variables]
        if missing:
            warnings.append(f"candidate {term_name(t)}: no data for {', '.join(missing)}: left out")
            continue
        if t not in terms:
            terms.append(t)
    need = max(MIN_SAMPLES, SAMPLES_PER_CANDIDATE * len(terms))
    if samples.n < need:
        raise FitError(
            f"{', '.join(samples.files)}: {samples.n} usable samples for {output}, need at "
            f"least {need} ({len(terms)} candidate terms)"
        )
    if float(np.sum((z - z.mean()) ** 2)) <= CONSTANT_FRACTION * float(z @ z):
        raise FitError(
            f"{', '.join(samples.files)}: {output} is constant in the data ({z[0]:.6g}): "
            "nothing to identify; fly manoeuvres (sitl run --manoeuvre) that move it"
        )
    cols = [(term_name(t), regressor(t, samples.variables)) for t in terms]
    chosen, entry, w = select_terms(cols, z, forced=1, max_terms=max_terms)
    warnings += w
    sel = [terms[j] for j in chosen]
    x = np.column_stack([cols[j][1] for j in chosen])
    scale = np.sqrt(np.sum(x * x, axis=0))
    scale[scale == 0.0] = 1.0
    xs = x / scale
    sv = np.linalg.svd(xs, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0.0 else math.inf
    if cond > CONDITION_FAIL:
        names = ", ".join(term_name(t) for t in sel)
        raise FitError(
            f"{', '.join(samples.files)}: {output}: the regressors {names} are dependent in "
            f"the data (condition number {cond:.3g}): the flight does not excite them"
        )
    coef_s, *_ = np.linalg.lstsq(xs, z, rcond=None)
    coef = coef_s / scale
    fitted = x @ coef
    resid = z - fitted
    n, p = x.shape
    sse = float(resid @ resid)
    sst = float(np.sum((z - z.mean()) ** 2))
    s2 = sse / max(n - p, 1)
    xtx_inv = np.linalg.inv(x.T @ x)
    se = np.sqrt(np.maximum(np.diag(xtx_inv) * s2, 0.0))
    se_col = _coloured_covariance(x, resid, samples.segment, xtx_inv)
    if cond > CONDITION_WARN:
        c = np.corrcoef(x[:, 1:].T) if p > 2 else np.ones((1, 1))
        if p > 2:
            np.fill_diagonal(c, 0.0)
            i, j = np.unravel_index(np.argmax(np.abs(c)), c.shape)
            warnings.append(
                f"condition number {cond:.3g} > {CONDITION_WARN:g}: terms {term_name(sel[i + 1])}"
                f" and {term_name(sel[j + 1])} correlate ({c[i, j]:+.4f})"
            )
    return OutputFit(
        output,
        sel,
        coef,
        se,
        se_col,
        1.0 - sse / sst if sst > 0.0 else 0.0,
        math.sqrt(sse / n),
        sse / n + sst / n * p / n,
        cond,
        n,
        [{"term": name, "pse": pse} for name, pse in entry],
        warnings,
        z,
        fitted,
    )


@dataclass
class FitResult:
    """Fits of several outputs on one set of samples, and where the data lie."""

    fits: dict
    samples: Samples
    airframe: Airframe
    ranges: dict

    def predict(self, samples):
        """{output: predicted coefficient (N,)} on other samples."""
        return {k: f.predict(samples.variables) for k, f in self.fits.items()}

    def scores(self, samples):
        """{output: (R^2, residual RMS)} of the fitted models on other samples."""
        out = {}
        for k, f in self.fits.items():
            z = samples.coefficients[k]
            e = z - f.predict(samples.variables)
            sst = float(np.sum((z - z.mean()) ** 2))
            out[k] = (
                1.0 - float(e @ e) / sst if sst > 0.0 else 0.0,
                math.sqrt(float(e @ e) / len(e)),
            )
        return out

    def as_dict(self):
        return {
            "vehicle": self.airframe.file,
            "files": self.samples.files,
            "samples": self.samples.n,
            "ranges": {k: list(v) for k, v in self.ranges.items()},
            "notes": self.samples.notes,
            "outputs": {k: f.as_dict() for k, f in self.fits.items()},
        }


def fit(samples, outputs=OUTPUTS, candidates=None, max_terms=None):
    """Fit every output of ``outputs`` on ``samples`` (a :class:`Samples`); candidates:
    {output: [term, ...]} overriding ``CANDIDATES``. Returns a :class:`FitResult`."""
    candidates = candidates or {}
    fits = {o: fit_output(samples, o, candidates.get(o), max_terms) for o in outputs}
    ranges = {k: (float(np.min(v)), float(np.max(v))) for k, v in samples.variables.items()}
    for k, v in samples.rates_radps.items():
        ranges[f"{k}_radps"] = (float(np.min(v)), float(np.max(v)))
    # The constants left out of the data, and the collinear ones, are reported once.
    return FitResult(fits, samples, None, ranges)


def fit_logs(paths, vehicle, outputs=OUTPUTS, candidates=None, vehicle_name=None, **kw):
    """:func:`load_samples` then :func:`fit`; the result knows its :class:`Airframe`."""
    frame = vehicle if isinstance(vehicle, Airframe) else airframe(vehicle)
    samples = load_samples(paths, frame, vehicle_name, kw.pop("smooth_s", SMOOTH_S))
    result = fit(samples, outputs, candidates, **kw)
    result.airframe = frame
    return result


# ---------------------------------------------------------------------- vehicle file


def _split_tables(text):
    """Lines of a TOML file cut into [(header or None, lines)], the comments and blank
    lines just above a header going with it."""
    lines = text.splitlines()
    blocks = [[None, []]]
    depth = 0  # open brackets of a multi-line value
    for line in lines:
        s = line.strip()
        header = depth == 0 and s.startswith("[")
        depth = 0 if header else max(0, depth + _bracket_delta(line))
        if header:
            head = s.split("#")[0].strip().strip("[]").strip()
            prev = blocks[-1][1]
            cut = len(prev)
            while cut > 0 and (
                prev[cut - 1].strip() == "" or prev[cut - 1].lstrip().startswith("#")
            ):
                cut -= 1
            if blocks[-1][0] is None and all(
                p.strip() == "" or p.lstrip().startswith("#") for p in prev[:cut]
            ):
                cut = len(prev)  # the file's own header comment stays at the top
            blocks.append([head, prev[cut:] + [line]])
            del prev[cut:]
        else:
            blocks[-1][1].append(line)
    return blocks


def _bracket_delta(line):
    """Opened minus closed brackets of a TOML line, outside strings and comments."""
    delta = 0
    quote = None
    for ch in line:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            break
        elif ch == "[":
            delta += 1
        elif ch == "]":
            delta -= 1
    return delta


def _domain_lines(result, margin):
    used = {f for fo in result.fits.values() for t in fo.terms for f in t}
    lines = []
    for var, key, unit_key in (
        ("alpha", "alpha", "alpha_rad"),
        ("beta", "beta", "beta_rad"),
        ("mach", "mach", "mach"),
        ("p", "p_radps", "p_radps"),
        ("q", "q_radps", "q_radps"),
        ("r", "r_radps", "r_radps"),
    ):
        if var not in used or key not in result.ranges:
            continue
        lo, hi = result.ranges[key]
        w = max(hi - lo, 1e-6)
        lines.append(f"{unit_key} = [{lo - margin * w:.6g}, {hi + margin * w:.6g}]")
    return lines


def terms_toml(result, margin=0.25):
    """The ``[aerodynamics]`` block of the fit, as TOML text."""
    frame = result.airframe
    conv = "b/2V" if frame.rate_length_factor == 0.5 else "b/V"
    rel = "inertial" if frame.rates_inertial else "air"
    out = [
        "[aerodynamics]",
        "# Identified by sitl fit (sitl/tools/fit.py) from:",
        *[f"#   {f}" for f in result.samples.files],
        f"# {result.samples.n} samples; body-axis coefficients, moments about the",
        "# aerodynamic reference point; terms chosen by orthogonal functions and PSE.",
        "# Not identified: ground effect, stall, and anything outside the domain below.",
        'model = "polynomial"',
        f'rate_convention = "{conv}"',
        f'rates_relative_to = "{rel}"',
    ]
    unusual = _unusual_signs(result)
    if unusual:
        out.append("# Signs the loader would question, as identified (see the fit report):")
        out.append("unusual_signs = [" + ", ".join(f'"{u}"' for u in unusual) + "]")
    dom = _domain_lines(result, margin)
    out += ["", "[aerodynamics.domain]"]
    out.append(f"# The data's range, widened by {margin:g} of it on each side.")
    out += dom
    ctl = []
    for k in ("elevator", "aileron", "rudder", "flap"):
        if k in result.ranges:
            lo, hi = (math.degrees(v) for v in result.ranges[k])
            ctl.append(f"{k} {lo:+.2f}..{hi:+.2f} deg")
    out.append("# Surfaces in the data (not clamped): " + ", ".join(ctl))
    for o, fo in result.fits.items():
        for t, c, s, sc in zip(fo.terms, fo.coef, fo.se, fo.se_coloured, strict=True):
            out += [
                "",
                f"[[aerodynamics.terms]]  # {o} {term_name(t)}: se {s:.3g}, coloured se {sc:.3g}"
                f" (R^2 {fo.r2:.4f})",
                f'output = "{o}"',
                f"coef = {float(c)!r}",
                "factors = [" + ", ".join(f'"{f}"' for f in t) + "]",
            ]
    return "\n".join(out) + "\n"


def _unusual_signs(result):
    from sitl.runtime import vehicle_file

    names = []
    for name, (output, fs, sign, _meaning) in vehicle_file.SIGN_CHECKS.items():
        fo = result.fits.get(output)
        if fo is None:
            continue
        total = sum(c for t, c in zip(fo.terms, fo.coef, strict=True) if sorted(t) == sorted(fs))
        if total * sign < 0.0:
            names.append(name)
    return names


def write_vehicle(result, base, out_path, name=None, margin=0.25):
    """Write ``base`` (a vehicle name or file) to ``out_path`` with its aerodynamics
    (every ``[aerodynamics*]`` table) replaced by the fitted polynomial block; the
    rest of the file is kept as it is. Returns the path."""
    from sitl.runtime import vehicle_file

    base_path = vehicle_file.resolve(base)
    blocks = _split_tables(base_path.read_text())
    out = []
    placed = False
    for head, lines in blocks:
        if head is not None and (head == "aerodynamics" or head.startswith("aerodynamics.")):
            if not placed:
                out.append(terms_toml(result, margin).rstrip("\n"))
                out.append("")
                placed = True
            continue
        out.extend(lines)
    if not placed:
        out += ["", terms_toml(result, margin)]
    text = "\n".join(out) + "\n"
    vname = name or f"{result.airframe.name} (identified)"
    new = []
    done = False
    for line in text.splitlines():
        if not done and line.startswith("name = "):
            new.append(f"name = {json.dumps(vname)}")
            done = True
        elif line.startswith("description = "):
            new.append(
                "description = "
                + json.dumps(f"{vname}: aerodynamics identified by sitl fit from flight data")
            )
        else:
            new.append(line)
    head = [
        f"# {vname}: vehicle file {base_path.name} with its aerodynamics identified from",
        "# flight data by `sitl fit` (sitl/tools/fit.py); everything else is the base file's.",
    ]
    Path(out_path).write_text("\n".join(head + new) + "\n")
    return Path(out_path)


# --------------------------------------------------------------------------- report
def report_text(result, held_out=None):
    """The fit report as text: per output the chosen terms with coefficients and
    standard errors, R^2, residual RMS, PSE and condition number; warnings and notes;
    held_out: {output: (R^2, rms)} of another data set."""
    lines = [
        f"sitl fit: {result.samples.n} samples from {len(result.samples.files)} file(s); "
        f"vehicle {result.airframe.file if result.airframe else '-'}"
    ]
    for note in dict.fromkeys(result.samples.notes):
        lines.append(f"  note: {note}")
    for o, fo in result.fits.items():
        lines.append(
            f"{o}: R^2 {fo.r2:.5f}  residual RMS {fo.rms:.3g}  PSE {fo.pse:.3g}  "
            f"condition {fo.condition:.3g}  N {fo.n}"
            + (
                f"  held-out R^2 {held_out[o][0]:.5f} RMS {held_out[o][1]:.3g}"
                if held_out and o in held_out
                else ""
            )
        )
        for t, c, s, sc in zip(fo.terms, fo.coef, fo.se, fo.se_coloured, strict=True):
            lines.append(f"    {term_name(t):22s} {c:+12.6g}  se {s:9.3g}  coloured se {sc:9.3g}")
        for w in fo.warnings:
            lines.append(f"    warning: {w}")
    return "\n".join(lines)


MEASURED_RGB = (140, 140, 140)
FITTED_RGB = (200, 30, 30)
"""Colours of the measured and fitted curves in :func:`plot_png`."""


def plot_png(result, directory, width=900, height=420):
    """One PNG per output in ``directory`` (``fit_<output>.png``, width x height px,
    matplotlib): the measured and fitted coefficient against the sample number (the
    logs' samples in order) on the left, fitted against measured with the line of
    equality on the right. Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grey, red = (tuple(c / 255 for c in rgb) for rgb in (MEASURED_RGB, FITTED_RGB))
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    dpi = 100
    for o, fo in result.fits.items():
        z, y = fo.measured, fo.fitted
        n = np.arange(len(z))
        fig, (ax, sx) = plt.subplots(
            1, 2, figsize=(width / dpi, height / dpi), dpi=dpi, width_ratios=(1.7, 1.0)
        )
        ax.plot(n, z, color=grey, lw=1.2, label="measured")
        ax.plot(n, y, color=red, lw=1.2, label=f"fitted ({len(fo.terms)} terms)")
        ax.set_xlabel("sample (the logs' samples in order)")
        ax.set_ylabel(f"{o} (dimensionless)")
        ax.set_title(f"{o}: R^2 {fo.r2:.4f}, rms {fo.rms:.3g}, {fo.n} samples", fontsize=10)
        ax.legend(fontsize=8, loc="best")
        ax.grid(alpha=0.3)
        lo, hi = float(min(z.min(), y.min())), float(max(z.max(), y.max()))
        sx.plot([lo, hi], [lo, hi], color="tab:blue", lw=1.0, label="fitted = measured")
        sx.scatter(z, y, s=3, color=red, alpha=0.5, label="samples")
        sx.set_xlabel(f"measured {o}")
        sx.set_ylabel(f"fitted {o}")
        sx.set_title("fitted against measured", fontsize=10)
        sx.legend(fontsize=8, loc="upper left")
        sx.grid(alpha=0.3)
        fig.tight_layout()
        path = directory / f"fit_{o}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


# ---------------------------------------------------------------- multipoint (61-62)
@dataclass
class StripFit:
    """Section normal-force coefficients C_i of seed eq. 62 for groups of lifting
    surfaces (``coef``, ``se``: {group: (order + 1,)}, per rad^i), the same polynomial
    fitted to the vehicle file's own section c_z over the local alpha the data saw
    (``prior``, ``alpha_range`` rad), and the fit's quality on the Z force."""

    groups: dict
    coef: dict
    se: dict
    prior: dict
    alpha_range: dict
    r2: float
    rms_n: float
    condition: float
    n: int

    def as_dict(self):
        return {
            "groups": self.groups,
            "coef": {k: list(map(float, v)) for k, v in self.coef.items()},
            "se": {k: list(map(float, v)) for k, v in self.se.items()},
            "vehicle_c_z": {k: list(map(float, v)) for k, v in self.prior.items()},
            "alpha_range_rad": {k: list(v) for k, v in self.alpha_range.items()},
            "r2": self.r2,
            "rms_n": self.rms_n,
            "condition_number": self.condition,
            "n": self.n,
        }


def _section_cz_poly(surfaces, i, order, span):
    """The c_z(alpha) = -(k c_l cos a + c_d sin a) of surface i's own section curves as
    a polynomial of ``order`` (least squares over ``span`` rad, the local alpha of the
    data): the C_i the strip fit should find if the vehicle file were the truth."""
    from sitl.physics.aero import multipoint as mp

    a = np.linspace(span[0], span[1], 200)
    cz = []
    for v in a:
        cl, cd, _cm = mp.section_coefficients(surfaces, i, float(v))
        cz.append(-(surfaces[i, mp.F_LIFT_FACTOR] * cl * math.cos(v) + cd * math.sin(v)))
    return np.polyfit(a, np.array(cz), order)[::-1]


def fit_multipoint(paths, vehicle, groups=None, order=2, vehicle_name=None, smooth_s=SMOOTH_S):
    """Fit the seed's strip form (eq. 61-62) to flight data: for each group of lifting
    surfaces (default: surfaces whose names start with "wing" and with "htail"), the
    section normal-force coefficients C_0..C_order of c_z(alpha_local), one set per
    group, such that the body Z force is

        Z = sum_groups sum_i C_i sum_(s in group) n_z,s k_i,s + Z_rest

    with k_i,s the k_i of surface s at each sample (``sitl.physics.aero.multipoint.surface_k``: the
    local alpha and q along the span from the body velocity and rates, the surface's
    incidence, downwash and, added to alpha0, its elevator-type controls that cover its
    whole span), n_z,s the z component of its normal, and Z_rest the Z force of the
    other surfaces and bodies and the chordwise force of the fitted ones, from the
    vehicle file. Together with the pitching moment, whose regressors are the same
    times the arm -(r_root x n)_y, it is one linear least-squares problem. Returns a
    :class:`StripFit`; ``prior`` holds the c_z of the vehicle file's own sections."""
    from sitl.physics.aero import multipoint as mp
    from sitl.runtime import vehicle_file

    frame = airframe(vehicle)
    v = vehicle_file.load(vehicle)
    surf = v.model.surfaces
    if surf.shape[0] == 0:
        raise FitError(f"{frame.file}: no [[aerodynamics.surfaces]]: not a multipoint vehicle")
    names = _surface_names(frame.file)
    if groups is None:
        groups = {
            "wing": [n for n in names if n.startswith("wing")],
            "htail": [n for n in names if n.startswith("htail")],
        }
    index = {}
    for g, members in groups.items():
        if not members:
            raise FitError(f"{frame.file}: surface group {g} is empty (surfaces: {names})")
        for m in members:
            if m not in names:
                raise FitError(f"{frame.file}: no surface {m!r} (surfaces: {', '.join(names)})")
            i = names.index(m)
            if surf[i, mp.F_KIND] != mp.KIND_LIFTING:
                raise FitError(f"{frame.file}: surface {m} is a body, not a lifting surface")
            index.setdefault(g, []).append(i)
    samples = load_samples(paths, frame, vehicle_name, smooth_s)
    fitted = [i for g in index.values() for i in g]
    rest = np.array([j for j in range(surf.shape[0]) if j not in fitted], dtype=int)
    cg = frame.mass_properties()[1]
    n = samples.n
    ncoef = order + 1
    xz = np.zeros((n, len(groups) * ncoef))
    xm = np.zeros((n, len(groups) * ncoef))
    z_rest = np.zeros(n)
    m_rest = np.zeros(n)
    rho = 2.0 * samples.qbar_pa / samples.airspeed_mps**2
    seen = {}
    for row in range(n):
        va = samples.airspeed_mps[row]
        al, be = samples.variables["alpha"][row], samples.variables["beta"][row]
        vel = (
            va * math.cos(al) * math.cos(be),
            va * math.sin(be),
            va * math.sin(al) * math.cos(be),
        )
        om = (
            samples.rates_radps["p"][row],
            samples.rates_radps["q"][row],
            samples.rates_radps["r"][row],
        )
        defl = tuple(
            float(samples.variables[k][row]) for k in ("elevator", "aileron", "rudder", "flap")
        )
        adot = samples.rates_radps["alpha_dot"][row]
        if rest.size:
            f = mp.multipoint_forces(vel, om, rho[row], defl, adot, surf[rest])
            z_rest[row] += f[2]
            m_rest[row] += f[4] - (cg[2] * f[0] - cg[0] * f[2])
        for gi, (_g, members) in enumerate(index.items()):
            for i in members:
                one = surf[i : i + 1].copy()
                shift = _uniform_control_shift(one[0], defl)
                a0, a1, a2, q0, q1, q2 = mp.strip_taylor(vel, om, rho[row], adot, one, 0)
                lo_hi = seen.setdefault(_g, [math.inf, -math.inf])
                lo_hi[0] = min(lo_hi[0], a0 + shift)
                lo_hi[1] = max(lo_hi[1], a0 + shift)
                ks = mp.strip_k(
                    a0 + shift,
                    a1,
                    a2,
                    q0,
                    q1,
                    q2,
                    one[0, mp.F_SPAN_M],
                    one[0, mp.F_CHORD_ROOT_M],
                    one[0, mp.F_CHORD_TIP_M],
                    one[0, mp.F_TIP_LOSS],
                )
                nrm = one[0, mp.F_NORMAL_B : mp.F_NORMAL_B + 3]
                root = one[0, mp.F_ROOT_B_M : mp.F_ROOT_B_M + 3] - cg
                arm_y = root[2] * nrm[0] - root[0] * nrm[2]
                xz[row, gi * ncoef : (gi + 1) * ncoef] += nrm[2] * np.array(ks[:ncoef])
                xm[row, gi * ncoef : (gi + 1) * ncoef] += arm_y * np.array(ks[:ncoef])
                # Chordwise force and section moment of the surface, from the file.
                full = mp.multipoint_forces(vel, om, rho[row], defl, adot, one)
                fz_n = _normal_part(vel, om, rho[row], adot, one, defl)
                z_rest[row] += full[2] - fz_n * nrm[2]
                m_rest[row] += full[4] - (cg[2] * full[0] - cg[0] * full[2]) - fz_n * arm_y
    z_meas = samples.force_n[:, 2]
    # The moment about the CG: the samples hold it about the aerodynamic reference point.
    m_meas = samples.moment_nm[:, 1] + np.cross(frame.aero_ref_m - cg, samples.force_n)[:, 1]
    sz = float(np.std(z_meas)) or 1.0
    sm = float(np.std(m_meas)) or 1.0
    a = np.vstack([xz / sz, xm / sm])
    y = np.concatenate([(z_meas - z_rest) / sz, (m_meas - m_rest) / sm])
    scale = np.sqrt(np.sum(a * a, axis=0))
    scale[scale == 0.0] = 1.0
    svals = np.linalg.svd(a / scale, compute_uv=False)
    cond = float(svals[0] / svals[-1]) if svals[-1] > 0 else math.inf
    c_s, *_ = np.linalg.lstsq(a / scale, y, rcond=None)
    c = c_s / scale
    resid = y - a @ c
    s2 = float(resid @ resid) / max(len(y) - len(c), 1)
    cov = np.linalg.inv(a.T @ a) * s2
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    zfit = xz @ c + z_rest
    e = z_meas - zfit
    r2 = 1.0 - float(e @ e) / float(np.sum((z_meas - z_meas.mean()) ** 2))
    coef = {g: c[gi * ncoef : (gi + 1) * ncoef] for gi, g in enumerate(index)}
    ses = {g: se[gi * ncoef : (gi + 1) * ncoef] for gi, g in enumerate(index)}
    prior = {g: _section_cz_poly(surf, index[g][0], order, seen[g]) for g in index}
    return StripFit(
        {g: list(m) for g, m in groups.items()},
        coef,
        ses,
        prior,
        {g: tuple(seen[g]) for g in index},
        r2,
        math.sqrt(float(e @ e) / n),
        cond,
        n,
    )


def _surface_names(path):
    from sitl.runtime.config import load_toml

    data = load_toml(path)
    return [s.get("name") for s in data.get("aerodynamics", {}).get("surfaces", [])]


def _uniform_control_shift(row, defl):
    """Alpha shift (rad) of the controls that cover a surface's whole span with
    stall_shift 1 (pure effective alpha): tau sign delta; others are not included."""
    from sitl.physics.aero import multipoint as mp

    shift = 0.0
    for slot in range(mp.N_CONTROL_SLOTS):
        base = mp.F_CTRL + slot * mp.N_CTRL_FIELDS
        cid = int(row[base + mp.C_ID])
        if cid == mp.CTRL_NONE:
            continue
        if row[base + mp.C_S0] > 0.0 or row[base + mp.C_S1] < 1.0:
            continue
        if row[base + mp.C_STALL_SHIFT] < 1.0:
            continue
        d = mp._deflection(cid, np.array(defl))
        shift += row[base + mp.C_TAU] * row[base + mp.C_SIGN] * d
    return shift


def _normal_part(vel, om, rho, adot, one, defl):
    """The force along the surface normal of a one-surface array, from the file's own
    sections (to take out the chordwise remainder exactly)."""
    from sitl.physics.aero import multipoint as mp

    f = mp.multipoint_forces(vel, om, rho, defl, adot, one)
    n = one[0, mp.F_NORMAL_B : mp.F_NORMAL_B + 3]
    return f[0] * n[0] + f[1] * n[1] + f[2] * n[2]


def write_multipoint(strip, base, out_path, margin=0.5):
    """Write ``base`` (a multipoint vehicle) to ``out_path`` with each fitted group's
    section lift replaced by what the fitted c_z implies with the file's own drag,
    c_l = -(c_z + c_d sin a) / (k cos a), as a polynomial of the fit's order over the
    local alpha the data saw widened by ``margin`` of it on each side; that span
    becomes the surfaces' ``alpha_poly_deg`` (outside it the model continues linearly
    to its stall limits, sitl.physics.aero.multipoint). Returns the path."""
    from sitl.physics.aero import multipoint as mp
    from sitl.runtime import vehicle_file

    base_path = vehicle_file.resolve(base)
    v = vehicle_file.load(base_path)
    names = _surface_names(base_path)
    text = base_path.read_text()
    for g, members in strip.groups.items():
        lo, hi = strip.alpha_range[g]
        w = max(hi - lo, math.radians(1.0))
        for m in members:
            i = names.index(m)
            row = v.model.surfaces[i]
            s_lo = max(lo - margin * w, row[mp.F_ALPHA_STALL_LO_RAD] + 1e-3)
            s_hi = min(hi + margin * w, row[mp.F_ALPHA_STALL_HI_RAD] - 1e-3)
            a = np.linspace(s_lo, s_hi, 100)
            cz = np.polyval(strip.coef[g][::-1], a)
            cd = np.array([mp.section_coefficients(v.model.surfaces, i, float(x))[1] for x in a])
            cl = -(cz + cd * np.sin(a)) / (row[mp.F_LIFT_FACTOR] * np.cos(a))
            poly = np.polyfit(a, cl, len(strip.coef[g]) - 1)[::-1]
            text = _replace_key(
                text,
                m,
                "cl_poly_rad",
                "[" + ", ".join(repr(float(c)) for c in poly) + "]  # identified (sitl fit)",
            )
            span_deg = f"[{math.degrees(s_lo):.4f}, {math.degrees(s_hi):.4f}]  # the data's"
            text = _replace_key(text, m, "alpha_poly_deg", span_deg, after="cl_poly_rad")
    Path(out_path).write_text(
        f"# {base_path.name} with the section lift of {', '.join(strip.groups)} identified by\n"
        "# sitl fit --multipoint (seed eq. 61-62) from flight data.\n" + text
    )
    return Path(out_path)


def _replace_key(text, surface, key, value, after=None):
    """Set ``key = value`` in the [[aerodynamics.surfaces]] table named ``surface``
    (a multi-line value replaced whole); a missing key goes after the key ``after``."""
    for mode in ("replace", "insert"):
        lines = text.splitlines()
        out = []
        in_surface = False
        depth = 0
        done = False
        pending = False
        for line in lines:
            s = line.strip()
            if depth > 0:
                depth += _bracket_delta(line)
                if mode == "replace":
                    continue
                out.append(line)
                if pending and depth <= 0:
                    out.append(f"{key} = {value}")
                    pending, done = False, True
                continue
            if s.startswith("["):
                in_surface = False
            name = s.split("=", 1)[1].split("#")[0].strip().strip('"') if "=" in s else None
            if s.split("=")[0].strip() == "name" and name == surface:
                in_surface = True
            target = in_surface and not done and s.split("=")[0].strip()
            if mode == "replace" and target == key:
                out.append(f"{key} = {value}")
                depth = max(0, _bracket_delta(line))
                done = True
                continue
            out.append(line)
            if mode == "insert" and after and target == after:
                depth = max(0, _bracket_delta(line))
                if depth > 0:
                    pending = True
                else:
                    out.append(f"{key} = {value}")
                    done = True
        if done:
            return "\n".join(out) + "\n"
        if after is None:
            break
    raise FitError(f"surface {surface}: could not set {key}")


# ----------------------------------------------------------------------------- CLI
def add_command(sub):
    """``sitl fit`` on the ``sitl`` command's subparsers."""
    f = sub.add_parser(
        "fit",
        help="identify a polynomial aerodynamic model from flight data (sitl/tools/fit.py)",
        description="Fit polynomial aerodynamic terms to flight logs (CSV, units in the "
        "column names; format in sitl/tools/fit.py) and write a vehicle file.",
    )
    f.add_argument(
        "--data", action="append", required=True, metavar="LOG", help="CSV log (repeatable)"
    )
    f.add_argument(
        "--vehicle", required=True, help="vehicle whose mass, geometry and other keys the fit uses"
    )
    f.add_argument("--out", help="vehicle file to write (the base with its aerodynamics replaced)")
    f.add_argument("--name", help="name of the written vehicle")
    f.add_argument(
        "--check", action="append", metavar="LOG", help="held-out log to score the fit on"
    )
    f.add_argument(
        "--outputs", default=",".join(OUTPUTS), help="coefficients to fit (default all six)"
    )
    f.add_argument(
        "--candidates",
        action="append",
        metavar="OUT=TERM,TERM",
        help="candidate terms of one output, e.g. C_m=alpha,q,elevator (repeatable)",
    )
    f.add_argument("--max-terms", type=int, help="at most this many terms per output")
    f.add_argument(
        "--smooth-s",
        type=options.positive,
        default=SMOOTH_S,
        help=f"derivative window, s (> 0; default {SMOOTH_S:g})",
    )
    f.add_argument("--vehicle-name", help="the vehicle column's value to use")
    f.add_argument("--report", metavar="FILE.json", help="write the report as JSON")
    f.add_argument("--plots", metavar="DIR", help="write measured-vs-fitted PNGs here")
    f.add_argument(
        "--multipoint",
        action="store_true",
        help="fit the strip form's section C_i (seed eq. 61-62) of a multipoint vehicle",
    )
    f.set_defaults(func=cmd_fit)


def cmd_fit(args):
    try:
        if args.multipoint:
            strip = fit_multipoint(args.data, args.vehicle, vehicle_name=args.vehicle_name)
            print(
                f"sitl fit --multipoint: R^2 {strip.r2:.5f}, Z rms {strip.rms_n:.4g} N, "
                f"condition {strip.condition:.3g}, N {strip.n}"
            )
            for g in strip.coef:
                for i, (c, s, p) in enumerate(
                    zip(strip.coef[g], strip.se[g], strip.prior[g], strict=True)
                ):
                    print(f"  {g:8s} C_{i} {c:+10.5g}  se {s:8.3g}  (vehicle file's c_z {p:+.5g})")
                lo, hi = strip.alpha_range[g]
                print(f"  {g:8s} local alpha {math.degrees(lo):+.2f}..{math.degrees(hi):+.2f} deg")
            if args.report:
                Path(args.report).write_text(json.dumps(strip.as_dict(), indent=1))
            if args.out:
                write_multipoint(strip, args.vehicle, args.out)
                print(f"sitl fit: wrote {args.out}")
            return 0
        outputs = [o.strip() for o in args.outputs.split(",") if o.strip()]
        for o in outputs:
            if o not in OUTPUTS:
                raise FitError(f"--outputs: unknown coefficient {o!r}; known: {', '.join(OUTPUTS)}")
        cands = {}
        for spec in args.candidates or []:
            o, eq, terms = spec.partition("=")
            if not eq or o.strip() not in OUTPUTS:
                raise FitError(
                    f"--candidates {spec!r}: expected OUT=TERM,TERM with OUT one of {OUTPUTS}"
                )
            cands[o.strip()] = [t for t in terms.split(",") if t.strip()]
        result = fit_logs(
            args.data,
            args.vehicle,
            outputs,
            cands,
            vehicle_name=args.vehicle_name,
            max_terms=args.max_terms,
            smooth_s=args.smooth_s,
        )
        held = None
        if args.check:
            held = result.scores(load_samples(args.check, result.airframe, args.vehicle_name))
        print(report_text(result, held))
        if args.report:
            d = result.as_dict()
            if held:
                d["held_out"] = {k: {"r2": v[0], "rms": v[1]} for k, v in held.items()}
            Path(args.report).write_text(json.dumps(d, indent=1))
        if args.plots:
            for p in plot_png(result, args.plots):
                print(f"sitl fit: wrote {p}")
        if args.out:
            write_vehicle(result, args.vehicle, args.out, args.name)
            print(f"sitl fit: wrote {args.out}")
    except FitError as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv=None):
    p = argparse.ArgumentParser(prog="sitl")
    add_command(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
