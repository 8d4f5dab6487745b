"""Aerodynamic models: polynomial (seed 3.1) and tabular (seed 3.3) terms, with
domain-of-accuracy checking (seed 3.1.6).

Polynomial terms are evaluated without dividing by airspeed.

A model is a list of terms. Each term adds ``coef * prod(variables[factors])`` to one
output coefficient. Kernel side (inside :class:`sitl.physics.dynamics.Model`):
- ``aero_factors`` int64 (n_terms, MAX_FACTORS): variable ids, -1 pads; a variable
  repeated k times is raised to the power k;
- ``aero_coef`` float64 (n_terms,): the coefficients;
- ``aero_out`` int64 (n_terms,): the output id (``OUT_*``).

Rate variables (p, q, r, alpha-dot) are the nondimensional rates of seed eq. 50-53
with a length per model (b/2 or b for p and r, c/2 or c for q and alpha-dot: the
vehicle states which). A term with k rate factors is evaluated as
``0.5 rho V^(2-k) * prod(rate * length)``, which equals ``qbar * coef * prod(rate_bar)``
and stays finite at V = 0 (the NESC brick starts at rest).

Tabular terms (``sitl.physics.aero.tables``) add ``qbar * scale * factor * T[axes...]`` to
an output; ``aero_tab_terms`` int64 (n, 2) holds the table index and the factor variable (-1 for
none), ``aero_tab_scale`` float64 (n,), ``aero_tab_out`` int64 (n,). Tables see the
variables with rates made nondimensional (p b/2V etc., with V no less than
``V_MIN_TABLE_MPS``).

The domain ``aero_domain`` float64 (N_VARS, 2) gives each variable's valid range
(-inf, inf when undeclared), in the units of ``var``.
"""

import math

from sitl.physics.aero import tables
from sitl.physics.jit import inline_kernel, kernel

MAX_FACTORS = 10

VAR_ALPHA = 0
VAR_BETA = 1
VAR_MACH = 2
VAR_P = 3
VAR_Q = 4
VAR_R = 5
VAR_ALPHA_DOT = 6
N_RATE_VARS_END = 7
"""Variables with ids in [VAR_P, N_RATE_VARS_END) are rates, scaled as described above."""
VAR_ELEVATOR = 7
VAR_AILERON = 8
VAR_RUDDER = 9
VAR_FLAP = 10
VAR_XI = 11
VAR_PHI = 12
VAR_H_OVER_B = 13
VAR_SLIPSTREAM = 14
VAR_GEAR = 15
VAR_CL = 16
VAR_CZ = 17
N_VARS = 18

VARIABLES = {
    "alpha": VAR_ALPHA,
    "beta": VAR_BETA,
    "mach": VAR_MACH,
    "p": VAR_P,
    "q": VAR_Q,
    "r": VAR_R,
    "alpha_dot": VAR_ALPHA_DOT,
    "elevator": VAR_ELEVATOR,
    "aileron": VAR_AILERON,
    "rudder": VAR_RUDDER,
    "flap": VAR_FLAP,
    "xi": VAR_XI,
    "phi": VAR_PHI,
    "h_over_b": VAR_H_OVER_B,
    "slipstream": VAR_SLIPSTREAM,
    "gear": VAR_GEAR,
    "C_L": VAR_CL,
    "C_Z": VAR_CZ,
}
"""Angles and deflections in rad (surfaces with the vehicle file's sign convention),
rates in rad/s (made nondimensional as described above), mach, xi = b / h (span over
height above ground, seed 3.1.5), phi the roll angle (rad), h_over_b its inverse (for
empirical ground-effect factors, as JSBSim's kCLge and kCDge), slipstream the ratio of
the propeller slipstream's dynamic pressure to the free stream's (1 without a
propeller: a tail term times it sees JSBSim's qbar-induced), gear the landing gear's
position (0 up .. 1 down, for gear drag), and the lift and body
Z-force coefficients C_L and C_Z, for mixed terms such as C_n(aileron C_Z) of seed
eq. 59: terms with a C_L or C_Z factor are evaluated after all the others."""

OUT_CX = 0
OUT_CY = 1
OUT_CZ = 2
OUT_CL_ROLL = 3
OUT_CM = 4
OUT_CN = 5
OUT_CD = 6
OUT_CY_WIND = 7
OUT_CL_LIFT = 8
N_OUT = 9

OUTPUTS = {
    "C_X": OUT_CX,
    "C_Y": OUT_CY,
    "C_Z": OUT_CZ,
    "C_l": OUT_CL_ROLL,
    "C_m": OUT_CM,
    "C_n": OUT_CN,
    "C_D": OUT_CD,
    "C_Yw": OUT_CY_WIND,
    "C_L": OUT_CL_LIFT,
}
"""Body-axis force coefficients C_X, C_Y, C_Z; body-axis moment coefficients C_l, C_m,
C_n about the aerodynamic reference point; wind-axis drag, side force and lift."""


@inline_kernel
def _uses_coefficients(factors, i):
    for k in range(MAX_FACTORS):
        j = factors[i, k]
        if j < 0:
            return False
        if j == VAR_CL or j == VAR_CZ:
            return True
    return False


@inline_kernel
def _coefficient_terms_start(factors):
    """Index of the first term with a C_L or C_Z factor (the number of terms if none).
    The loader puts those terms last, so this looks at them and one more only."""
    i = factors.shape[0]
    while i > 0 and _uses_coefficients(factors, i - 1):
        i -= 1
    return i


@inline_kernel
def _accumulate(factors, coef, out, var, rate_len, half_rho, v_mps, acc, start, stop):
    """Add terms start..stop-1 to acc. The loader orders the terms: those with a C_L or
    C_Z factor last, and within each pass by output (each output's terms in file
    order), so a run of terms sums in a register and acc[o] sees the same additions in
    the same order as term by term."""
    qbar = half_rho * v_mps * v_mps
    qbar_v = half_rho * v_mps
    o = -1
    total = 0.0
    for i in range(start, stop):
        value = coef[i]
        n_rate = 0
        for k in range(MAX_FACTORS):
            j = factors[i, k]
            if j < 0:
                break
            if j >= VAR_P and j < N_RATE_VARS_END:
                value *= var[j] * rate_len[j]
                n_rate += 1
            else:
                value *= var[j]
        if n_rate == 0:
            value *= qbar
        elif n_rate == 1:
            value *= qbar_v
        elif n_rate == 2:
            value *= half_rho
        elif v_mps > 0.0:
            value *= half_rho * math.pow(v_mps, 2 - n_rate)
        else:
            value = 0.0
        if out[i] != o:
            if o >= 0:
                acc[o] = total
            o = out[i]
            total = acc[o]
        total += value
    if o >= 0:
        acc[o] = total


@inline_kernel
def coefficients(model, var, rate_len, rho_kgpm3, v_mps, acc, xt):
    """Sum the model's polynomial and table terms into acc (N_OUT,), times qbar (Pa).

    ``model`` is a ``sitl.physics.dynamics.Model``; ``var`` (N_VARS,) holds the variables with
    dimensional rates (rad/s) and ``rate_len`` (N_VARS,) the length each rate is made
    nondimensional with (m, 0 for non-rates). Polynomial terms without a C_L or C_Z
    factor and the table terms come first; ``var[VAR_CL]`` and ``var[VAR_CZ]`` are then
    filled from them, and the terms with those factors added. ``xt`` (N_VARS,) receives
    the nondimensional variables the tables read. Returns True if a table input was
    outside its breakpoints.
    """
    half_rho = 0.5 * rho_kgpm3
    qbar = half_rho * v_mps * v_mps
    acc[:] = 0.0
    f, c, o = model.aero_factors, model.aero_coef, model.aero_out
    split = _coefficient_terms_start(f)
    _accumulate(f, c, o, var, rate_len, half_rho, v_mps, acc, 0, split)
    for j in range(N_VARS):
        xt[j] = var[j]
    v_nd = max(v_mps, V_MIN_TABLE_MPS)
    for j in range(VAR_P, N_RATE_VARS_END):
        xt[j] = var[j] * rate_len[j] / v_nd
    tab_out = tabular(
        model.tab_meta,
        model.tab_bp,
        model.tab_val,
        model.tab_terms,
        model.tab_scale,
        model.tab_out,
        xt,
        qbar,
        acc,
    )
    if qbar > 0.0:
        ca, sa = math.cos(var[VAR_ALPHA]), math.sin(var[VAR_ALPHA])
        cb, sb = math.cos(var[VAR_BETA]), math.sin(var[VAR_BETA])
        cz_wind = -sa * cb * acc[OUT_CD] - sa * sb * acc[OUT_CY_WIND] - ca * acc[OUT_CL_LIFT]
        var[VAR_CL] = acc[OUT_CL_LIFT] / qbar
        var[VAR_CZ] = (acc[OUT_CZ] + cz_wind) / qbar
    else:
        var[VAR_CL] = 0.0
        var[VAR_CZ] = 0.0
    _accumulate(f, c, o, var, rate_len, half_rho, v_mps, acc, split, c.shape[0])
    return tab_out


V_MIN_TABLE_MPS = 0.5
"""Airspeed below which table rates are made nondimensional with this speed instead."""


@inline_kernel
def tabular(tab_meta, tab_bp, tab_val, terms, scale, out, xt, qbar_pa, acc):
    """Add each table term, times qbar (Pa), to acc[out]; returns True if any table
    input was outside its breakpoints. ``xt`` (N_VARS,): nondimensional variables."""
    any_out = False
    for i in range(scale.shape[0]):
        value, outside = tables.lookup(tab_meta, tab_bp, tab_val, terms[i, 0], xt)
        any_out = any_out or outside
        j = terms[i, 1]
        factor = xt[j] if j >= 0 else 1.0
        acc[out[i]] += qbar_pa * scale[i] * factor * value
    return any_out


@kernel
def check_domain(var, domain, clamp):
    """Id of the first variable outside its range (-1 if none); clamps when ``clamp``."""
    first = -1
    for j in range(VAR_CL):
        lo, hi = domain[j, 0], domain[j, 1]
        v = var[j]
        if v < lo or v > hi or v != v:
            if first < 0:
                first = j
            if clamp:
                var[j] = lo if (v < lo or v != v) else hi
    return first
