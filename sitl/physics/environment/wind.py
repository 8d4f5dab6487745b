"""Wind: mean field (constant + linear shear + thermals) and Dryden turbulence.

Frames and units: SI, local NED frame (x north, y east, z down). The wind vector is
the velocity of the air relative to the ground, ``wind_ned_mps = (wn, we, wd)``;
``wd`` is positive DOWN, so an updraft has ``wd < 0``. Heights ``h_m`` are metres
above ground level, positive up.

Wind parameter array ``wind_params`` (float64, length ``N_WIND_PARAMS``)::

    W_N, W_E, W_D               constant wind at the reference height, NED, m/s
    W_SHEAR_N_PER_M, W_SHEAR_E_PER_M, W_SHEAR_D_PER_M
                                shear rate, NED, (m/s) per metre of height
    W_SHEAR_REF_H_M             reference height of the shear, m above ground
    W_TURB_W20_MPS              Dryden low-altitude intensity W20, m/s (see below)
    W_TURB_SIGMA_HIGH_MPS       Dryden medium/high-altitude sigma, m/s (see below)

Mean wind at height ``h_m`` (before thermals), with ``hg = max(h_m, 0)``::

    wind_ned = W + SHEAR * (hg - W_SHEAR_REF_H_M)

i.e. ``W`` is the wind at the reference height and it changes linearly with height,
above and below it, down to the ground (below ground the ground value is used).
The turbulence intensities are not used by :func:`mean_wind_ned`; they are stored
here so that a scenario is one array, and are passed to :func:`dryden_step`.

Thermal array ``thermals`` (float64, shape ``(K, N_THERMAL_FIELDS)``, K may be 0)::

    T_N_M, T_E_M        centre of the thermal column, local frame, m (fixed in space)
    T_RADIUS_M          radius R, m (rows with R <= 0 are ignored: padding)
    T_W_CORE_MPS        updraft at the core, m/s, positive UP (negative: sink)
    T_T_START_S, T_T_END_S   active time window, s (use -inf / inf for "always")
    T_BASE_M, T_TOP_M   active height band, m above ground (use -inf / inf)

Vertical air speed of one thermal (positive up), with r the horizontal distance from
the centre::

    w = w_core * exp(-(r / R)**2) * ramp_t * ramp_h

Gaussian radial profile. ``ramp_t`` rises from 0 at ``t_start`` to 1 at
``t_start + THERMAL_RAMP_S`` and falls back to 0 over the last ``THERMAL_RAMP_S``
before ``t_end`` (smoothstep ``3 s**2 - 2 s**3``, C1); ``ramp_h`` does the same over
``THERMAL_RAMP_M`` above ``base`` and below ``top``. Each ramp is shortened to half
the window when the window is shorter than two ramps. Outside the window or band the
thermal contributes exactly zero. Contributions of several thermals add up.

Dryden turbulence (MIL-F-8785C, translational components only): see
:func:`dryden_params`, :func:`dryden_step`, :func:`dryden_velocity`.
"""

import math

import numpy as np

from sitl.physics import rng
from sitl.physics.jit import kernel
from sitl.physics.units import FT_M

# --- wind parameter array layout -----------------------------------------------------
W_N = 0
W_E = 1
W_D = 2
W_SHEAR_N_PER_M = 3
W_SHEAR_E_PER_M = 4
W_SHEAR_D_PER_M = 5
W_SHEAR_REF_H_M = 6
W_TURB_W20_MPS = 7
W_TURB_SIGMA_HIGH_MPS = 8
N_WIND_PARAMS = 9

# --- thermal array layout (columns) --------------------------------------------------
T_N_M = 0
T_E_M = 1
T_RADIUS_M = 2
T_W_CORE_MPS = 3
T_T_START_S = 4
T_T_END_S = 5
T_BASE_M = 6
T_TOP_M = 7
N_THERMAL_FIELDS = 8

THERMAL_RAMP_S = 20.0
"""Duration of the smooth ramp-in and ramp-out of a thermal in time, s."""
THERMAL_RAMP_M = 50.0
"""Height of the smooth ramp-in above the base and ramp-out below the top, m."""

# --- Dryden turbulence state layout --------------------------------------------------
TS_U = 0  # u filter state, normalised (stationary variance 1)
TS_V1 = 1  # v filter states, normalised time (see dryden_step)
TS_V2 = 2
TS_W1 = 3  # w filter states, normalised time
TS_W2 = 4
TS_U_MPS = 5  # latest turbulence velocity sample, m/s (held over the next step)
TS_V_MPS = 6
TS_W_MPS = 7
N_TURB_STATES = 8

TURB_RNG_K0 = 1000
"""Draw indices used by turbulence: ``dryden_step`` k = K0..K0+4, reset K0+5..K0+9."""

V_MIN_MPS = 1.0
"""Airspeed floor of the Dryden filters, m/s: the filters use ``max(V, V_MIN_MPS)``."""

H_MIN_FT = 10.0  # MIL-F-8785C low-altitude model starts at 10 ft; lower heights use it
H_LOW_FT = 1000.0
H_HIGH_FT = 2000.0
L_HIGH_FT = 1750.0
_SQRT3 = math.sqrt(3.0)


def wind_from_to_ned(speed_mps, from_deg, vertical_mps_up=0.0):
    """Wind given as speed and direction it blows FROM (deg true) -> NED vector, m/s.

    From 270 deg at 10 m/s gives ``(0.0, 10.0, 0.0)`` (air moving east); from 0 deg
    gives a southward vector. ``vertical_mps_up`` is positive up, so the returned
    down component is ``-vertical_mps_up``. Returns ``(wn, we, wd)``; exact at
    multiples of 90 deg.
    """
    a = float(from_deg) % 360.0
    if a % 90.0 == 0.0:
        c, s = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(a // 90.0)]
    else:
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
    speed = float(speed_mps)
    return (-speed * c + 0.0, -speed * s + 0.0, -float(vertical_mps_up) + 0.0)


def make_wind_params(
    wind_ned_mps=(0.0, 0.0, 0.0),
    shear_ned_per_m=(0.0, 0.0, 0.0),
    shear_ref_h_m=0.0,
    w20_mps=0.0,
    sigma_high_mps=0.0,
):
    """Build a ``wind_params`` array (float64, length ``N_WIND_PARAMS``); see module doc."""
    p = np.zeros(N_WIND_PARAMS)
    p[W_N], p[W_E], p[W_D] = wind_ned_mps
    p[W_SHEAR_N_PER_M], p[W_SHEAR_E_PER_M], p[W_SHEAR_D_PER_M] = shear_ned_per_m
    p[W_SHEAR_REF_H_M] = shear_ref_h_m
    p[W_TURB_W20_MPS] = w20_mps
    p[W_TURB_SIGMA_HIGH_MPS] = sigma_high_mps
    return p


def make_thermals(rows=()):
    """Build a ``thermals`` array (float64, shape (K, N_THERMAL_FIELDS)) from row tuples."""
    t = np.zeros((len(rows), N_THERMAL_FIELDS))
    for i, row in enumerate(rows):
        t[i, :] = row
    return t


@kernel
def _window_ramp(x, lo, hi, ramp):
    """Smooth window factor in [0, 1]: 0 outside (lo, hi), 1 inside beyond ``ramp``."""
    if not (x > lo and x < hi):
        return 0.0
    r = min(ramp, 0.5 * (hi - lo))
    s = min(x - lo, hi - x) / r
    if s >= 1.0:
        return 1.0
    return s * s * (3.0 - 2.0 * s)


@kernel
def thermal_updraft_mps(n_m, e_m, h_m, t_s, thermals):
    """Total thermal vertical air speed at a point, m/s, positive UP (see module doc)."""
    w_up = 0.0
    for i in range(thermals.shape[0]):
        r_m = thermals[i, T_RADIUS_M]
        if not (r_m > 0.0):
            continue
        f_t = _window_ramp(t_s, thermals[i, T_T_START_S], thermals[i, T_T_END_S], THERMAL_RAMP_S)
        if f_t == 0.0:
            continue
        f_h = _window_ramp(h_m, thermals[i, T_BASE_M], thermals[i, T_TOP_M], THERMAL_RAMP_M)
        if f_h == 0.0:
            continue
        dn = n_m - thermals[i, T_N_M]
        de = e_m - thermals[i, T_E_M]
        q = (dn * dn + de * de) / (r_m * r_m)
        w_up += thermals[i, T_W_CORE_MPS] * math.exp(-q) * (f_t * f_h)
    return w_up


@kernel
def mean_wind_ned(n_m, e_m, h_m, t_s, wind_params, thermals):
    """Mean (non-turbulent) wind at a point, NED, m/s -> ``(wn, we, wd)``.

    ``n_m, e_m``: local north/east position, m; ``h_m``: height above ground, m (up);
    ``t_s``: simulation time, s. Constant + linear shear + thermals (module doc).
    """
    dh_m = max(h_m, 0.0) - wind_params[W_SHEAR_REF_H_M]
    wn = wind_params[W_N] + wind_params[W_SHEAR_N_PER_M] * dh_m
    we = wind_params[W_E] + wind_params[W_SHEAR_E_PER_M] * dh_m
    wd = wind_params[W_D] + wind_params[W_SHEAR_D_PER_M] * dh_m
    if thermals.shape[0] > 0:
        wd -= thermal_updraft_mps(n_m, e_m, h_m, t_s, thermals)
    return wn, we, wd


@kernel
def _low_alt(h_ft, w20_mps):
    """MIL-F-8785C low altitude -> (sigma_u, sigma_w, L_u_ft, L_w_ft); sigma_v = sigma_u."""
    a = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_mps
    sigma_u = sigma_w / a**0.4
    return sigma_u, sigma_w, h_ft / a**1.2, h_ft


@kernel
def dryden_params(h_m, w20_mps, sigma_high_mps):
    """Dryden intensities and scale lengths at a height (MIL-F-8785C), SI.

    ``h_m``: height above ground, m (clamped to >= 10 ft). ``w20_mps``: mean wind
    speed at 20 ft (6.1 m) above ground, m/s, sets the low-altitude intensity
    (MIL-F-8785C: light 15 kt, moderate 30 kt, severe 45 kt). ``sigma_high_mps``:
    rms turbulence velocity at medium/high altitude, m/s (all three axes).

    Below 1000 ft: ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)**1.2`` (ft),
    ``sigma_w = 0.1 W20``, ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)**0.4``.
    Above 2000 ft: ``L_u = L_v = L_w = 1750 ft``, all sigmas ``sigma_high``. In
    between, each sigma and L is interpolated linearly in height between its
    1000 ft and 2000 ft values. Negative intensities count as zero.

    Returns ``(sigma_u_mps, sigma_v_mps, sigma_w_mps, L_u_m, L_v_m, L_w_m)``.
    """
    w20 = max(w20_mps, 0.0)
    sig_hi = max(sigma_high_mps, 0.0)
    h_ft = max(h_m / FT_M, H_MIN_FT)
    if h_ft <= H_LOW_FT:
        su, sw, lu_ft, lw_ft = _low_alt(h_ft, w20)
    elif h_ft >= H_HIGH_FT:
        su, sw, lu_ft, lw_ft = sig_hi, sig_hi, L_HIGH_FT, L_HIGH_FT
    else:
        su0, sw0, lu0, lw0 = _low_alt(H_LOW_FT, w20)
        f = (h_ft - H_LOW_FT) / (H_HIGH_FT - H_LOW_FT)
        su = su0 + (sig_hi - su0) * f
        sw = sw0 + (sig_hi - sw0) * f
        lu_ft = lu0 + (L_HIGH_FT - lu0) * f
        lw_ft = lw0 + (L_HIGH_FT - lw0) * f
    return su, su, sw, lu_ft * FT_M, lu_ft * FT_M, lw_ft * FT_M


@kernel
def _gamma_tail(n, x):
    """1 - exp(-x) * sum_{j=0..n} x**j / j!  (x >= 0), accurate for small x too.

    For x < 1 the tail series, at most 24 terms, stops at the first term that no longer
    changes the sum: the terms fall, so none after it would (the same bits as all 24;
    at a step's x ~ 1e-3 that is after three)."""
    if x < 1.0:
        term = 1.0
        for j in range(1, n + 2):
            term *= x / j
        acc = 0.0
        j = n + 1
        for _ in range(24):
            if acc + term == acc:
                break
            acc += term
            j += 1
            term *= x / j
        return math.exp(-x) * acc
    term = 1.0
    acc = 1.0
    for j in range(1, n + 1):
        term *= x / j
        acc += term
    return 1.0 - math.exp(-x) * acc


@kernel
def _second_order_step(z1, z2, h, n1, n2):
    """Exact step of z1' = -z1 + eta, z2' = -z2 + z1 (normalised time, unit noise)."""
    e = math.exp(-h)
    x = 2.0 * h
    q11 = -0.5 * math.expm1(-x)
    q12 = 0.25 * _gamma_tail(1, x)
    q22 = 0.25 * _gamma_tail(2, x)
    l11 = math.sqrt(q11)
    l21 = q12 / l11
    l22 = math.sqrt(max(q22 - l21 * l21, 0.0))
    return e * z1 + l11 * n1, e * (h * z1 + z2) + l21 * n1 + l22 * n2


@kernel
def dryden_reset(turb_state, seed, vehicle_id, step):
    """Draw the filter states from their stationary distribution, IN PLACE.

    ``turb_state``: float64 array of length ``N_TURB_STATES`` (caller-owned). The held
    velocity samples are set to 0; the next :func:`dryden_step` produces a stationary
    sample. (An all-zero state is also valid: turbulence then builds up over ~L/V.)
    """
    k0 = TURB_RNG_K0 + 5
    n0 = rng.normal(seed, vehicle_id, step, k0)
    n1 = rng.normal(seed, vehicle_id, step, k0 + 1)
    n2 = rng.normal(seed, vehicle_id, step, k0 + 2)
    n3 = rng.normal(seed, vehicle_id, step, k0 + 3)
    n4 = rng.normal(seed, vehicle_id, step, k0 + 4)
    # stationary covariance of (z1, z2) is [[1/2, 1/4], [1/4, 1/4]]
    c11 = math.sqrt(0.5)
    c21 = 0.25 / c11
    c22 = math.sqrt(0.25 - c21 * c21)
    turb_state[TS_U] = n0
    turb_state[TS_V1] = c11 * n1
    turb_state[TS_V2] = c21 * n1 + c22 * n2
    turb_state[TS_W1] = c11 * n3
    turb_state[TS_W2] = c21 * n3 + c22 * n4
    turb_state[TS_U_MPS] = 0.0
    turb_state[TS_V_MPS] = 0.0
    turb_state[TS_W_MPS] = 0.0


@kernel
def dryden_step(
    turb_state, airspeed_mps, h_m, dt_s, w20_mps, sigma_high_mps, seed, vehicle_id, step
):
    """Advance the Dryden filters by ``dt_s`` IN PLACE and store the new velocity sample.

    ``turb_state``: float64 array, length ``N_TURB_STATES`` (a slice of the vehicle
    state; layout ``TS_*``). ``airspeed_mps``: true airspeed V, m/s (the filters use
    ``max(V, V_MIN_MPS)``). ``h_m``: height above ground, m. ``w20_mps``,
    ``sigma_high_mps``: intensities, see :func:`dryden_params`. White noise from
    ``rng.normal(seed, vehicle_id, step, k)`` with ``k = TURB_RNG_K0 + 0..4``.

    Spectra (MIL-F-8785C, Omega in rad/m):
    ``Phi_u = sigma_u**2 (2 L_u / pi) / (1 + (L_u Omega)**2)`` (first order) and
    ``Phi_v = sigma_v**2 (L_v / pi) (1 + 3 (L_v Omega)**2) / (1 + (L_v Omega)**2)**2``,
    the same for w with L_w (second order). Each filter is integrated exactly in
    normalised time ``t V / L`` (step ``h = V dt / L``), with unit-variance states, so
    the sampled sequence has exactly the Dryden variance and correlation for any dt
    (lag-1 autocorrelation of u is ``exp(-V dt / L_u)``) and stays stationary when
    V, h, sigma or L change. The output velocity is ``sigma`` times the normalised
    filter output and is meant to be held constant over the next step. Zero
    intensity at this height gives exactly 0.0 in that axis; with both intensities
    zero the filters are not advanced at all. ``dt_s <= 0`` does nothing.
    """
    if not (dt_s > 0.0):
        return
    su, sv, sw, lu_m, lv_m, lw_m = dryden_params(h_m, w20_mps, sigma_high_mps)
    if not (w20_mps > 0.0 or sigma_high_mps > 0.0):
        turb_state[TS_U_MPS] = 0.0
        turb_state[TS_V_MPS] = 0.0
        turb_state[TS_W_MPS] = 0.0
        return
    ds_m = max(airspeed_mps, V_MIN_MPS) * dt_s
    k0 = TURB_RNG_K0
    n0 = rng.normal(seed, vehicle_id, step, k0)
    n1 = rng.normal(seed, vehicle_id, step, k0 + 1)
    n2 = rng.normal(seed, vehicle_id, step, k0 + 2)
    n3 = rng.normal(seed, vehicle_id, step, k0 + 3)
    n4 = rng.normal(seed, vehicle_id, step, k0 + 4)

    hu = ds_m / lu_m
    zu = math.exp(-hu) * turb_state[TS_U] + math.sqrt(-math.expm1(-2.0 * hu)) * n0
    zv1, zv2 = _second_order_step(turb_state[TS_V1], turb_state[TS_V2], ds_m / lv_m, n1, n2)
    zw1, zw2 = _second_order_step(turb_state[TS_W1], turb_state[TS_W2], ds_m / lw_m, n3, n4)
    turb_state[TS_U] = zu
    turb_state[TS_V1] = zv1
    turb_state[TS_V2] = zv2
    turb_state[TS_W1] = zw1
    turb_state[TS_W2] = zw2

    turb_state[TS_U_MPS] = su * zu if su > 0.0 else 0.0
    turb_state[TS_V_MPS] = sv * (_SQRT3 * zv1 + (1.0 - _SQRT3) * zv2) if sv > 0.0 else 0.0
    turb_state[TS_W_MPS] = sw * (_SQRT3 * zw1 + (1.0 - _SQRT3) * zw2) if sw > 0.0 else 0.0


@kernel
def dryden_velocity(turb_state):
    """Latest turbulence velocity sample -> ``(u, v, w)``, m/s, in the filter axes.

    Axes of MIL-F-8785C: u along the air-relative velocity (positive in the direction
    of motion through the air), v to the right, w completing the right-handed triad
    (positive down, like body z). At low altitude MIL-F-8785C takes w vertical, i.e.
    u along the horizontal projection of the air-relative velocity and w down. The
    caller rotates this into NED and adds it to the mean wind.
    """
    return turb_state[TS_U_MPS], turb_state[TS_V_MPS], turb_state[TS_W_MPS]
