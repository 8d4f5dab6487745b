"""Piston engine and propeller (seed 4.1, eq. 65-76), misprints corrected.

A non-supercharged four-stroke piston engine driving a propeller, as the seed paper models
it: manifold pressure ``p_m`` and shaft speed ``omega`` are continuous states integrated
with the airframe; shaft power follows from ``p_m``, RPM and the air; the propeller's
thrust and torque come from C_T(J) and C_P(J) tables.

Seed misprints (each checked by a test in ``tests/test_propulsion.py``):

- eq. 66 prints rho where the upstream pressure p belongs: C_D A p / sqrt(R T) is in
  m^2 Pa s/m = kg/s, C_D A rho / sqrt(R T) would be kg s/m^2;
- eq. 67 prints (2 gamma/(gamma+1))^((gamma+1)/(2(gamma-1))); the choked flow is
  sqrt(gamma) (2/(gamma+1))^((gamma+1)/(2(gamma-1))), the only value for which eq. 66
  and 67 meet at the critical ratio (2/(gamma+1))^(gamma/(gamma-1)) = 0.5283 (the
  paper's 0.528). The printed factor is 2.74 times too large at gamma = 1.4;
- eq. 65 is right with N in rev/s: a four-stroke engine takes eta_v V_d per two revs,
  so it swallows eta_v V_d N / 2 m^3/s; p_m' = (R T_m / V_m)(m_th - m_engine);
- eq. 72: with N in rev/s, Q = I dOmega/dt = 2 pi I dN/dt and P = 2 pi N Q, so
  N' = P_e / (I (2 pi)^2 N); here omega' = (Q_shaft - Q_prop) / I with Q_prop = P/omega
  written as C_P rho n^2 D^5 / (2 pi), so nothing divides by omega;
- eq. 74 takes the net torque I N' as the reaction, which vanishes in steady state.
  The airframe feels minus the torque the engine delivers to the shaft (its mount
  carries it), ``-sense * Q_shaft`` about the shaft axis: the rotor's own dH/dt is the
  difference between that and the propeller's aerodynamic torque;
- eq. 75 prints M = T (z_c - z_p); r x F for thrust T along x at z_p gives
  M = T (z_p - z_c): a thrust line below the CG (z_p > z_c, z down) pitches nose up.

Model (SI throughout; the C172 numbers in brackets are JSBSim 1.3.3's IO-320):

- Throttle (eq. 66/67): effective area C_D (A_leak + A_max g(throttle)), g a table with
  g(0) = 0, g(1) = 1. Reverse flow (p_m > p) uses the same law with the roles swapped.
  Upstream is the static ambient pressure (no ram rise). The manifold temperature is the
  outside air temperature (as the seed suggests).
- Engine air (eq. 65's consumption term): m_engine = eta_v V_d (omega / 4 pi) p_e / (R T)
  with p_e = p_m, or, with ``residual_gas_correction``, the residual-gas/exhaust
  back-pressure correction JSBSim takes from Taylor (The Internal Combustion Engine, vol.
  1, eq. 6-10): p_e = p_m ve(p_amb/p_m), ve = (g-1)/g + (CR - p_amb/p_m)/(g (CR-1)),
  g = 1.3, p_amb/p_m capped at CR. p_e is piecewise linear in p_m, so eq. 65 stays
  linear in p_m when choked.
- Manifold: eq. 65, or quasi-static (p_m' = 0 solved by safeguarded Newton), chosen per
  vehicle (``manifold_model``) or automatically, once per step in
  :func:`engine_mode_step`, when dt exceeds ``quasi_static_above_dt_over_tau`` times
  the local eq. 65 time constant (:func:`manifold_time_constant_s`), which in the choked
  regime is 2 V_m / (eta_v a V_d N), a = dp_e/dp_m (1.1026 with the correction).
- Shaft power: JSBSim's FGPiston (1.3.3) formulation, in SI: indicated power
  m_engine (F/A) ME(F/A) k_spark / ISFC; friction FMEP = fmep_static + k v_piston
  (v_piston = 2 stroke N) [46500 Pa, 18400 Pa s/m]; pumping MEP = k_pump (p_m - p_amb)
  [0.85]; both as torques MEP V_d / (4 pi); a constant friction torque in place of
  JSBSim's 1.5 hp static friction (a constant power would be infinite torque at rest).
  Unlike JSBSim, FMEP also acts while the engine is not running. The friction and
  pumping torques fade linearly below 1 rad/s so a stopped shaft stays at rest.
  k_spark = 1 with both magnetos, ``single_magneto_power_factor`` with one.
- Mixture: F/A = mixture (F/A)_full_rich_sl (101325 Pa / p_amb)^n [JSBSim: 1.3/14.7,
  n = 1]; power times a mixture-efficiency table ME(F/A); the engine quits outside
  (lean_limit, rich_limit). Fuel flow, eq. 76: (F/A) m_th (the throttle's air, which
  equals the engine's in steady state), while the engine runs.
- Starter: torque T_s (1 - omega/omega_cutoff), zero above the cut-off, while the starter
  control is on.
- Propeller: n = omega/(2 pi), J = V_axial/(n D) (n D floored at 1e-9 m/s so J stays
  finite; tables clamp like JSBSim's), T = C_T rho n^2 D^4, Q = C_P rho n^2 D^5 / (2 pi),
  optional tip-Mach factors on C_T and C_P (helical tip Mach
  sqrt(V_axial^2 + (omega D/2)^2) / a). V_axial is the air-relative velocity of the hub,
  v_ref + omega_b x (r_hub - r_ref), along the shaft axis.
- Induced velocity (momentum theory, as JSBSim's ``prop-induced-velocity_fps``):
  v_i = (-V + sqrt(V|V| + 2T/(rho A)))/2 (sign-symmetric form), limited to -V/2 where
  the slipstream would reverse; qbar_induced = rho (V_axial + 2 v_i)^2 / 2.
- P-factor: JSBSim's thrust-point shift, in the propeller's plane,
  dr = sense k angle / V_t (w_p y_p - v_p z_p), angle = atan2(V_t, V_axial + v_i),
  V_t = |(v_p, w_p)|, k = ``p_factor_m_per_rad`` [5 in/rad]. A clockwise propeller at
  positive alpha moves the thrust right (yaw left).
- Gyroscopic moment: -omega_b x H, H = sense I omega axis (clockwise prop: pitch up
  yaws right).
- Constant-speed governor (``pitch_control = "constant_speed"``): blade angle state,
  beta' = gain (omega - omega_cmd) limited to +-rate_max and held at the stops,
  omega_cmd = omega_min + propeller (omega_max - omega_min), active above
  ``governor_active_above_rpm`` (no oil pressure below).

Vehicle state for one engine (the integrator holds it):

- continuous ``eng_cont`` (N_ENGINE_CONT = 3): ``EC_P_M_PA`` manifold pressure, Pa;
  ``EC_OMEGA_RADPS`` shaft speed, rad/s (>= 0); ``EC_BLADE_RAD`` blade angle, rad (fixed
  pitch: constant, derivative 0);
- discrete ``eng_disc`` (N_ENGINE_DISC = 2, floats holding integers): ``ED_MODE`` one of
  ``MODE_*``; ``ED_MANIFOLD_QS`` 1 while the quasi-static manifold is in use.

Kernels: :func:`propulsion_evaluate` once per derivative evaluation,
:func:`engine_mode_step` once per physics step (after the step; write back what it
returns). The building blocks are public kernels too. Tables: one float64 array
``tables`` of packed tables (:mod:`sitl.physics.aero.tables`: 1-D, and 2-D over J and
the blade angle in rad, J fastest, one blade angle for a fixed-pitch propeller), each at
an offset held in ``params[EP_TAB_*]`` (-1 = absent); interpolated by the table module,
linearly and clamped at the end breakpoints (JSBSim's FGTable).

Vehicle-file keys (:func:`load_engine` reads the ``[propulsion]`` table)::

    [propulsion]
    type = "piston_propeller"
    feed_tanks = [0, 1]                       # tank indices feeding the engine (0..62)
    [propulsion.engine]
    displacement_m3 = 0.00524386             # > 0, total swept volume
    manifold_volume_m3 = 0.0035              # > 0, throttle plate to intake valves
    rated_power_w = 119312.0                 # > 0; load checks the data give 0.5..2x
    rated_rpm = 2700.0                       # > idle_rpm
    idle_rpm = 550.0                         # > stall_rpm
    start_rpm = 150.0                        # fires on the starter above this
    stall_rpm = 440.0                        # a running engine without starter stops
                                             # below, a windmilling one starts above
    throttle_area_max_m2 = 0.001236         # > 0, fully open (geometric)
    throttle_area_leak_m2 = 3.45e-5          # > 0, closed-throttle (idle) leak
    discharge_coefficient = 0.8              # (0, 1]
    volumetric_efficiency = 0.85             # (0, 1.5]
    residual_gas_correction = true           # Taylor's eq. 6-10 (needs compression ratio)
    compression_ratio = 8.5                  # > 1
    stroke_m = 0.111125                      # > 0, for the mean piston speed
    fmep_static_pa = 46500.0                 # >= 0
    fmep_per_piston_speed_pa_s_per_m = 18400.0  # >= 0
    pumping_mep_factor = 0.85                # >= 0
    friction_torque_static_nm = 4.45         # >= 0
    isfc_kg_per_j = 5.4069e-8                # > 0, indicated specific fuel consumption
    single_magneto_power_factor = 0.9        # [0, 1]
    fuel_air_ratio_full_rich_sl = 0.0884354  # > 0, at mixture 1 and 101325 Pa
    mixture_altitude_exponent = 1.0          # [0, 2]
    fuel_air_ratio_lean_limit = 0.05         # the engine runs strictly between
    fuel_air_ratio_best_power = 0.083        # the limits; ME is largest at best power
    fuel_air_ratio_rich_limit = 0.125
    starter_torque_nm = 86.77                # >= 0, at rest
    starter_cutoff_rpm = 1100.0              # > 0, zero starter torque above
    manifold_model = "auto"                  # or "dynamic" (eq. 65), "quasi_static"
    quasi_static_above_dt_over_tau = 0.5     # > 0, for "auto"
    [propulsion.engine.throttle_area_fraction]   # g(throttle), 0 at 0 and 1 at 1
    throttle = [0.0, ..., 1.0]
    fraction = [0.0, ..., 1.0]
    [propulsion.engine.mixture_efficiency]   # optional; without it ME is two parabolas,
    fuel_air_ratio = [...]                   # 0 at the limits and 1 at best power
    efficiency = [...]
    [propulsion.propeller]
    diameter_m = 1.905
    polar_inertia_kgm2 = 2.2642              # engine + propeller about the shaft
    rotation_sense = 1                       # +1 clockwise seen from the cockpit, -1
    thrust_point_m = [x, y, z]               # hub, body axes, from the body reference
    thrust_axis = [1.0, 0.0, 0.0]            # body axes, normalised at load, within
                                             # 60 deg of body x
    p_factor_m_per_rad = 0.127               # >= 0
    pitch_control = "fixed"                  # or "constant_speed"
    blade_angle_deg = 22.0                   # fixed: must lie in the table's range
    # constant_speed: blade_angle_min_deg, blade_angle_max_deg, governor_rpm_min,
    # governor_rpm_max, governor_gain_degps_per_rpm, governor_rate_max_degps,
    # governor_active_above_rpm
    [propulsion.propeller.thrust_coefficient]
    advance_ratio = [...]                    # strictly increasing, >= 2 points
    blade_angle_deg = [22.0]                 # strictly increasing, >= 1 point
    values = [[...]]                         # one row per blade angle
    [propulsion.propeller.power_coefficient] # same layout, C_P > 0
    [propulsion.propeller.thrust_mach_factor]   # optional, helical tip Mach -> factor
    tip_mach = [0.85, 1.05]
    factor = [1.0, 0.8]
    [propulsion.propeller.power_mach_factor]    # optional
"""

import math

import numpy as np

from sitl.physics.aero.tables import PackedTables, packed1, packed2
from sitl.physics.environment.atmosphere import GAMMA, R_JPKGK
from sitl.physics.jit import inline_kernel, kernel
from sitl.physics.units import P0_PA

# --------------------------------------------------------------------------- constants

R_AIR_JPKGK = R_JPKGK
"""Specific gas constant of air, J/(kg K) (the atmosphere model's)."""
GAMMA_AIR = GAMMA
"""Ratio of specific heats of the intake air."""
GAMMA_RESIDUAL = 1.3
"""Ratio of specific heats in the residual-gas correction (JSBSim's, Taylor eq. 6-10)."""
CRITICAL_PRESSURE_RATIO = (2.0 / (GAMMA + 1.0)) ** (GAMMA / (GAMMA - 1.0))
"""p_m / p below which the throttle is choked: 0.52828 for gamma = 1.4 (seed: 0.528)."""
CHOKED_FLOW_FACTOR = math.sqrt(GAMMA) * (2.0 / (GAMMA + 1.0)) ** (
    (GAMMA + 1.0) / (2.0 * (GAMMA - 1.0))
)
"""Eq. 67 corrected: m_th = C_D A p / sqrt(R T) * this (0.6847 for gamma = 1.4)."""
_UNCHOKED_K = 2.0 * GAMMA / (GAMMA - 1.0)
FRICTION_FADE_RADPS = 1.0
"""Below this shaft speed the friction and pumping torques fade linearly to zero."""
_FOUR_PI = 4.0 * math.pi
_TWO_PI = 2.0 * math.pi

# ------------------------------------------------------------------------------ state

EC_P_M_PA = 0
EC_OMEGA_RADPS = 1
EC_BLADE_RAD = 2
N_ENGINE_CONT = 3
"""Continuous engine states: manifold pressure (Pa), shaft speed (rad/s), blade angle
(rad)."""

ED_MODE = 0
ED_MANIFOLD_QS = 1
N_ENGINE_DISC = 2
"""Discrete engine states (floats holding integers): mode, quasi-static manifold flag."""

MODE_OFF = 0
MODE_CRANKING = 1
MODE_RUNNING = 2
MODE_STOPPED_STARVED = 3
MODE_STOPPED_MIXTURE = 4
MODE_STOPPED_STRUCK = 5
"""The propeller struck the ground (``sitl.physics.dynamics.systems_update``): the shaft
is stopped and stays stopped until a reset."""

MANIFOLD_AUTO = 0
MANIFOLD_DYNAMIC = 1
MANIFOLD_QUASI_STATIC = 2
MANIFOLD_MODELS = {
    "auto": MANIFOLD_AUTO,
    "dynamic": MANIFOLD_DYNAMIC,
    "quasi_static": MANIFOLD_QUASI_STATIC,
}

PITCH_FIXED = 0
PITCH_CONSTANT_SPEED = 1
PITCH_CONTROLS = {"fixed": PITCH_FIXED, "constant_speed": PITCH_CONSTANT_SPEED}

# ----------------------------------------------------------------------------- params

EP_DISPLACEMENT_M3 = 0
EP_MANIFOLD_VOLUME_M3 = 1
EP_RATED_POWER_W = 2
EP_RATED_OMEGA_RADPS = 3
EP_IDLE_OMEGA_RADPS = 4
EP_START_OMEGA_RADPS = 5
EP_STALL_OMEGA_RADPS = 6
EP_THROTTLE_AREA_MAX_M2 = 7
EP_THROTTLE_AREA_LEAK_M2 = 8
EP_DISCHARGE_COEF = 9
EP_VOLUMETRIC_EFF = 10
EP_RESIDUAL_GAS = 11
"""1 with the residual-gas correction of the engine's air flow, 0 without."""
EP_COMPRESSION_RATIO = 12
EP_STROKE_M = 13
EP_FMEP_STATIC_PA = 14
EP_FMEP_PER_PISTON_SPEED_PA_S_PER_M = 15
EP_PUMPING_MEP_FACTOR = 16
EP_FRICTION_TORQUE_STATIC_NM = 17
EP_ISFC_KG_PER_J = 18
EP_SINGLE_MAGNETO_FACTOR = 19
EP_FA_FULL_RICH_SL = 20
EP_MIXTURE_ALT_EXPONENT = 21
EP_FA_LEAN_LIMIT = 22
EP_FA_BEST_POWER = 23
EP_FA_RICH_LIMIT = 24
EP_STARTER_TORQUE_NM = 25
EP_STARTER_CUTOFF_RADPS = 26
EP_MANIFOLD_MODEL = 27
"""One of MANIFOLD_AUTO, MANIFOLD_DYNAMIC, MANIFOLD_QUASI_STATIC."""
EP_QS_DT_OVER_TAU = 28
EP_INERTIA_KGM2 = 29
"""Polar moment of inertia of propeller + engine rotating parts about the shaft."""
EP_DIAMETER_M = 30
EP_SENSE = 31
"""+1 clockwise seen from the cockpit (rotation vector along +axis), -1 otherwise."""
EP_THRUST_POINT_B_M = 32
"""Propeller hub (3), body axes, m, from the body reference point."""
EP_THRUST_AXIS_B = 35
"""Unit shaft axis (3), body axes, thrust positive along it."""
EP_PROP_Y_AXIS_B = 38
EP_PROP_Z_AXIS_B = 41
"""Unit axes (3 each) of the propeller plane: y = normalise(z_b x axis), z = axis x y;
(0, 1, 0) and (0, 0, 1) for an axis along body x."""
EP_PFACTOR_M_PER_RAD = 44
EP_PITCH_CONTROL = 45
"""PITCH_FIXED or PITCH_CONSTANT_SPEED."""
EP_BLADE_FIXED_RAD = 46
EP_BLADE_MIN_RAD = 47
EP_BLADE_MAX_RAD = 48
EP_GOV_OMEGA_MIN_RADPS = 49
EP_GOV_OMEGA_MAX_RADPS = 50
EP_GOV_GAIN = 51
"""Governor: blade-angle rate (rad/s) per rad/s of overspeed."""
EP_GOV_RATE_MAX_RADPS = 52
EP_GOV_ACTIVE_OMEGA_RADPS = 53
EP_FEED_TANK_MASK = 54
"""Bit i set when tank i feeds the engine (for the integrator's fuel system)."""
EP_TAB_THROTTLE_AREA = 55
EP_TAB_MIXTURE_EFF = 56
EP_TAB_CT = 57
EP_TAB_CP = 58
EP_TAB_CT_MACH = 59
EP_TAB_CP_MACH = 60
"""Offsets of the tables in ``tables`` (-1: absent, factor 1 for the Mach tables)."""
N_EP = 61

# ---------------------------------------------------------- outputs of the evaluation

PO_FX_N = 0
PO_FY_N = 1
PO_FZ_N = 2
PO_MX_NM = 3
PO_MY_NM = 4
PO_MZ_NM = 5
PO_DPM_DT_PAPS = 6
PO_DOMEGA_DT_RADPS2 = 7
PO_DBLADE_DT_RADPS = 8
PO_FUEL_FLOW_KGPS = 9
PO_QBAR_INDUCED_PA = 10
PO_SHAFT_POWER_W = 11
PO_THRUST_N = 12
PO_RPM = 13
PO_MANIFOLD_PA = 14
PO_INDUCED_VELOCITY_MPS = 15
PO_SHAFT_TORQUE_NM = 16
PO_PROP_TORQUE_NM = 17
PO_ADVANCE_RATIO = 18
N_PO = 19
OUTPUT_NAMES = (
    "fx_n",
    "fy_n",
    "fz_n",
    "mx_nm",
    "my_nm",
    "mz_nm",
    "dpm_dt_paps",
    "domega_dt_radps2",
    "dblade_dt_radps",
    "fuel_flow_kgps",
    "qbar_induced_pa",
    "shaft_power_w",
    "thrust_n",
    "rpm",
    "manifold_pa",
    "induced_velocity_mps",
    "shaft_torque_nm",
    "prop_torque_nm",
    "advance_ratio",
)
"""Names of the elements of the tuple :func:`propulsion_evaluate` returns, in order."""

RPM_PER_RADPS = 60.0 / _TWO_PI

# ---------------------------------------------------------------- throttle (eq. 66/67)


_FLOW_EXPONENT = (GAMMA_AIR - 1.0) / GAMMA_AIR
"""(g - 1) / g, the exponent of eq. 66's inner power."""


@kernel
def flow_and_slope(x):
    """(psi(x), d psi / dx) of the dimensionless throttle flow, x = p_down / p_up in
    (0, 1]: eq. 66's x^(1/g) sqrt(2g/(g-1) (1 - x^((g-1)/g))) above the critical ratio
    (its slope large but finite just below x = 1), eq. 67's corrected constant below it
    (equal at the ratio; slope 0). One power: x^(1/g) = x / x^((g-1)/g)."""
    if x <= CRITICAL_PRESSURE_RATIO:
        return CHOKED_FLOW_FACTOR, 0.0
    if x >= 1.0:
        a = 1.0
        psi = 0.0
    else:
        a = x**_FLOW_EXPONENT
        psi = x / a * math.sqrt(_UNCHOKED_K * (1.0 - a))
    s = math.sqrt(max(_UNCHOKED_K * (1.0 - a), 1e-24))
    return psi, s / (a * GAMMA_AIR) - 1.0 / s


@kernel
def flow_function(x):
    """Dimensionless throttle flow psi(x) (:func:`flow_and_slope`)."""
    return flow_and_slope(x)[0]


@kernel
def _flow_function_slope(x):
    """d psi / dx (:func:`flow_and_slope`)."""
    return flow_and_slope(x)[1]


@kernel
def throttle_mass_flow(cd_area_m2, p_amb_pa, p_m_pa, t_k):
    """(air mass flow past the throttle into the manifold, kg/s; its derivative by
    p_m, kg/(s Pa), <= 0), eq. 66/67 corrected.

    ``cd_area_m2`` = C_D A_th; upstream static pressure ``p_amb_pa``, manifold
    ``p_m_pa``, upstream temperature ``t_k``. The flow is negative (out of the
    manifold, same law with the roles swapped) when p_m > p_amb.
    """
    c = cd_area_m2 / math.sqrt(R_AIR_JPKGK * t_k)
    if p_m_pa <= p_amb_pa:
        psi, slope = flow_and_slope(p_m_pa / p_amb_pa)
        return c * p_amb_pa * psi, c * slope
    y = p_amb_pa / p_m_pa
    psi, slope = flow_and_slope(y)
    return -c * p_m_pa * psi, -c * (psi - y * slope)


@kernel
def throttle_mass_flow_kgps(cd_area_m2, p_amb_pa, p_m_pa, t_k):
    """Air mass flow past the throttle into the manifold, kg/s (:func:`throttle_mass_flow`)."""
    return throttle_mass_flow(cd_area_m2, p_amb_pa, p_m_pa, t_k)[0]


@kernel
def throttle_mass_flow_slope(cd_area_m2, p_amb_pa, p_m_pa, t_k):
    """d(throttle mass flow)/d p_m, kg/(s Pa); <= 0 (:func:`throttle_mass_flow`)."""
    return throttle_mass_flow(cd_area_m2, p_amb_pa, p_m_pa, t_k)[1]


@kernel
def throttle_cd_area_m2(throttle, params, tables):
    """C_D (A_leak + A_max g(throttle)), throttle clamped to [0, 1]."""
    t = min(max(throttle, 0.0), 1.0)
    g = packed1(tables, int(params[EP_TAB_THROTTLE_AREA]), t)
    return params[EP_DISCHARGE_COEF] * (
        params[EP_THROTTLE_AREA_LEAK_M2] + params[EP_THROTTLE_AREA_MAX_M2] * g
    )


# ------------------------------------------------------------ engine air and manifold


@kernel
def _effective_pressure(p_m_pa, p_amb_pa, params):
    """(eta_v p_e, eta_v dp_e/dp_m): the engine swallows V_d omega/(4 pi) eta_v p_e/(R T)."""
    eta = params[EP_VOLUMETRIC_EFF]
    if params[EP_RESIDUAL_GAS] < 0.5:
        return eta * p_m_pa, eta
    cr = params[EP_COMPRESSION_RATIO]
    g = GAMMA_RESIDUAL
    if p_m_pa * cr <= p_amb_pa:
        k = (g - 1.0) / g
        return eta * k * p_m_pa, eta * k
    a = (g - 1.0) / g + cr / (g * (cr - 1.0))
    b = 1.0 / (g * (cr - 1.0))
    return eta * (a * p_m_pa - b * p_amb_pa), eta * a


@kernel
def engine_air_mass_flow_kgps(p_m_pa, p_amb_pa, t_m_k, omega_radps, params):
    """Air the cylinders take, kg/s: eta_v V_d (N/2) p_e / (R T_m), N = omega/(2 pi)."""
    pe, _slope = _effective_pressure(p_m_pa, p_amb_pa, params)
    w = max(omega_radps, 0.0)
    return params[EP_DISPLACEMENT_M3] * w / _FOUR_PI * pe / (R_AIR_JPKGK * t_m_k)


@kernel
def manifold_pressure_dot_paps(p_m_pa, p_amb_pa, t_k, omega_radps, throttle, params, tables):
    """Eq. 65: p_m' = (R T_m / V_m)(m_th - m_engine), Pa/s (T_m = outside air)."""
    pm = max(p_m_pa, 1.0)
    cda = throttle_cd_area_m2(throttle, params, tables)
    m_th = throttle_mass_flow_kgps(cda, p_amb_pa, pm, t_k)
    return _manifold_rate_paps(m_th, pm, p_amb_pa, t_k, omega_radps, params)


@kernel
def _manifold_rate_paps(m_th_kgps, p_m_pa, p_amb_pa, t_k, omega_radps, params):
    """Eq. 65 from the throttle's flow (kg/s) at the manifold pressure p_m_pa (>= 1 Pa)."""
    m_e = engine_air_mass_flow_kgps(p_m_pa, p_amb_pa, t_k, omega_radps, params)
    return R_AIR_JPKGK * t_k / params[EP_MANIFOLD_VOLUME_M3] * (m_th_kgps - m_e)


@kernel
def manifold_time_constant_s(p_m_pa, p_amb_pa, t_k, omega_radps, throttle, params, tables):
    """Local time constant of eq. 65, s: -1 / (d p_m' / d p_m); inf when not decaying.

    Choked: 2 V_m / (eta_v a V_d N) = 4 pi V_m / (eta_v a V_d omega), a = dp_e/dp_m.
    """
    pm = max(p_m_pa, 1.0)
    cda = throttle_cd_area_m2(throttle, params, tables)
    _pe, slope_pe = _effective_pressure(pm, p_amb_pa, params)
    w = max(omega_radps, 0.0)
    slope_e = params[EP_DISPLACEMENT_M3] * w / _FOUR_PI * slope_pe / (R_AIR_JPKGK * t_k)
    slope_th = throttle_mass_flow_slope(cda, p_amb_pa, pm, t_k)
    rate = R_AIR_JPKGK * t_k / params[EP_MANIFOLD_VOLUME_M3] * (slope_e - slope_th)
    if rate <= 0.0:
        return math.inf
    return 1.0 / rate


@kernel
def manifold_pressure_quasi_static_pa(p_amb_pa, t_k, omega_radps, throttle, params, tables):
    """p_m with p_m' = 0 in eq. 65 (throttle flow = engine flow), Pa.

    The residual is strictly decreasing in p_m on [0, p_amb]; safeguarded Newton inside
    that bracket (bisection when a Newton step leaves it), to 1e-12 p_amb.
    """
    if omega_radps <= 0.0:
        return p_amb_pa
    cda = throttle_cd_area_m2(throttle, params, tables)
    k_e = params[EP_DISPLACEMENT_M3] * omega_radps / _FOUR_PI / (R_AIR_JPKGK * t_k)
    lo = 0.0
    hi = p_amb_pa
    # Choked guess: m_th constant, p_e affine in p_m: exact if it lands below critical.
    m_ch = cda / math.sqrt(R_AIR_JPKGK * t_k) * p_amb_pa * CHOKED_FLOW_FACTOR
    pe_hi, slope_hi = _effective_pressure(p_amb_pa, p_amb_pa, params)
    x = p_amb_pa - (k_e * pe_hi - m_ch) / (k_e * slope_hi)
    if not (x > lo and x < hi):
        x = 0.5 * (lo + hi)
    for _ in range(200):
        pe, slope_pe = _effective_pressure(x, p_amb_pa, params)
        m_th, slope_th = throttle_mass_flow(cda, p_amb_pa, x, t_k)
        f = m_th - k_e * pe
        df = slope_th - k_e * slope_pe
        if f > 0.0:
            lo = x
        else:
            hi = x
        if f == 0.0:
            return x
        xn = x - f / df if df < 0.0 else 0.5 * (lo + hi)
        if not (xn > lo and xn < hi):
            xn = 0.5 * (lo + hi)
        if abs(xn - x) <= 1e-12 * p_amb_pa:
            return xn
        x = xn
    return x


# ---------------------------------------------------------------------- engine torque


@kernel
def fuel_air_ratio(mixture, p_amb_pa, params):
    """F/A mass ratio the mixture lever sets: mixture (F/A)_sl (101325 / p_amb)^n.

    n = 1 (the usual value) skips the power: x^1 is x, exactly."""
    m = min(max(mixture, 0.0), 1.0)
    ratio = P0_PA / p_amb_pa
    n = params[EP_MIXTURE_ALT_EXPONENT]
    return m * params[EP_FA_FULL_RICH_SL] * (ratio if n == 1.0 else ratio**n)


@kernel
def mixture_efficiency(fa, params, tables):
    """ME(F/A) from the table; 0 outside (lean limit, rich limit)."""
    if not (fa > params[EP_FA_LEAN_LIMIT] and fa < params[EP_FA_RICH_LIMIT]):
        return 0.0
    return max(packed1(tables, int(params[EP_TAB_MIXTURE_EFF]), fa), 0.0)


@kernel
def _magneto_factor(ctrl_magnetos, params):
    """Spark factor: 0 with magnetos off, 1 with both (3), the single-magneto factor else."""
    m = int(ctrl_magnetos + 0.5)
    if m <= 0:
        return 0.0
    if m >= 3:
        return 1.0
    return params[EP_SINGLE_MAGNETO_FACTOR]


@kernel
def engine_shaft_torque_nm(
    mode,
    p_m_pa,
    p_amb_pa,
    t_k,
    omega_radps,
    ctrl_mixture,
    ctrl_starter,
    ctrl_magnetos,
    fuel_available,
    params,
    tables,
):
    """Torque the engine delivers to the shaft, N m, and its parts.

    Returns (q_shaft, q_indicated, q_friction (a loss, >= 0), q_pumping (signed),
    q_starter). Indicated torque only in MODE_RUNNING with spark, fuel and a mixture
    inside the limits: (m_engine/omega) (F/A) ME k_spark / ISFC, written without
    dividing by omega.
    """
    w = max(omega_radps, 0.0)
    vd_4pi = params[EP_DISPLACEMENT_M3] / _FOUR_PI
    q_ind = 0.0
    if int(mode) == MODE_RUNNING and fuel_available > 0.5:
        fa = fuel_air_ratio(ctrl_mixture, p_amb_pa, params)
        me = mixture_efficiency(fa, params, tables)
        spark = _magneto_factor(ctrl_magnetos, params)
        if me > 0.0 and spark > 0.0:
            pe, _slope = _effective_pressure(max(p_m_pa, 1.0), p_amb_pa, params)
            air_per_rad = vd_4pi * max(pe, 0.0) / (R_AIR_JPKGK * t_k)
            q_ind = air_per_rad * fa * me * spark / params[EP_ISFC_KG_PER_J]
    fade = min(w / FRICTION_FADE_RADPS, 1.0)
    v_piston = params[EP_STROKE_M] * w / math.pi
    fmep = params[EP_FMEP_STATIC_PA] + params[EP_FMEP_PER_PISTON_SPEED_PA_S_PER_M] * v_piston
    q_fric = fade * (fmep * vd_4pi + params[EP_FRICTION_TORQUE_STATIC_NM])
    q_pump = fade * params[EP_PUMPING_MEP_FACTOR] * (p_m_pa - p_amb_pa) * vd_4pi
    q_start = 0.0
    if ctrl_starter > 0.5:
        q_start = params[EP_STARTER_TORQUE_NM] * max(1.0 - w / params[EP_STARTER_CUTOFF_RADPS], 0.0)
    q_shaft = q_ind + q_start + q_pump - q_fric
    return q_shaft, q_ind, q_fric, q_pump, q_start


# -------------------------------------------------------------------------- propeller


@kernel
def propeller_coefficients(j, blade_rad, tip_mach, params, tables):
    """(C_T, C_P) at advance ratio j, blade angle (rad) and helical tip Mach."""
    ct = packed2(tables, int(params[EP_TAB_CT]), j, blade_rad)
    cp = packed2(tables, int(params[EP_TAB_CP]), j, blade_rad)
    if params[EP_TAB_CT_MACH] >= 0.0:
        ct *= packed1(tables, int(params[EP_TAB_CT_MACH]), tip_mach)
    if params[EP_TAB_CP_MACH] >= 0.0:
        cp *= packed1(tables, int(params[EP_TAB_CP_MACH]), tip_mach)
    return ct, cp


@kernel
def induced_velocity_mps(thrust_n, v_axial_mps, rho_kgpm3, diameter_m):
    """Momentum-theory velocity induced at the disc, m/s (JSBSim's form and limit)."""
    area = 0.25 * math.pi * diameter_m * diameter_m
    s = v_axial_mps * abs(v_axial_mps) + 2.0 * thrust_n / (rho_kgpm3 * area)
    if s > 0.0:
        vi = 0.5 * (-v_axial_mps + math.sqrt(s))
    else:
        vi = 0.5 * (-v_axial_mps - math.sqrt(-s))
    if (v_axial_mps + 2.0 * vi) * v_axial_mps < 0.0:
        vi = -0.5 * v_axial_mps
    return vi


@kernel
def governed_omega_radps(params, ctrl_propeller):
    """Shaft speed, rad/s, the constant-speed governor holds for the propeller lever
    (0..1, clamped)."""
    c = min(max(ctrl_propeller, 0.0), 1.0)
    w_min = params[EP_GOV_OMEGA_MIN_RADPS]
    return w_min + c * (params[EP_GOV_OMEGA_MAX_RADPS] - w_min)


@kernel
def _governor_rate(omega, blade, ctrl_propeller, params):
    """Blade-angle rate of the constant-speed governor, rad/s (0 for fixed pitch)."""
    if params[EP_PITCH_CONTROL] < 0.5 or omega <= params[EP_GOV_ACTIVE_OMEGA_RADPS]:
        return 0.0
    w_cmd = governed_omega_radps(params, ctrl_propeller)
    rate_max = params[EP_GOV_RATE_MAX_RADPS]
    rate = min(max(params[EP_GOV_GAIN] * (omega - w_cmd), -rate_max), rate_max)
    if blade >= params[EP_BLADE_MAX_RAD] and rate > 0.0:
        return 0.0
    if blade <= params[EP_BLADE_MIN_RAD] and rate < 0.0:
        return 0.0
    return rate


# ------------------------------------------------------------------- top-level kernels


@inline_kernel
def propulsion_evaluate(
    eng_cont, eng_disc, controls, air, vel_air_b_mps, omega_b_radps, ref_b_m, params, tables
):
    """Forces, moments and state derivatives of one engine + propeller.

    Inputs:

    - ``eng_cont`` (N_ENGINE_CONT), ``eng_disc`` (N_ENGINE_DISC): the engine states;
    - ``controls``: (throttle, mixture, propeller (RPM lever, 0..1), starter (> 0.5 on),
      magnetos (0 off, 1 left, 2 right, 3 both), fuel_available (> 0.5: the feed tanks
      deliver)), floats;
    - ``air``: (density kg/m^3, static pressure Pa, temperature K) at the airplane;
    - ``vel_air_b_mps``: (u, v, w) the velocity relative to the air of the reference
      point, body axes, m/s;
    - ``omega_b_radps``: (p, q, r) the body angular velocity relative to inertial space;
    - ``ref_b_m``: (x, y, z) the reference point, body axes from the body reference
      point, m (pass the CG);
    - ``params``, ``tables``: from :func:`load_engine`.

    Forces are body axes, N; moments (body axes, N m) are about the reference point:
    thrust at the (P-factor shifted) hub, the torque reaction -sense Q_shaft about the
    shaft and the gyroscopic -omega_b x H.

    Returns the tuple named by OUTPUT_NAMES (indices PO_*): fx, fy, fz, mx, my, mz,
    dp_m/dt (0 when quasi-static), domega/dt, dblade/dt, fuel flow (kg/s),
    qbar_induced (Pa), shaft power (W), thrust (N), rpm, the manifold pressure used
    (Pa; write it back when quasi-static), induced velocity (m/s), shaft torque (N m),
    propeller torque (N m), advance ratio.
    """
    ctrl_throttle, ctrl_mixture, ctrl_propeller, ctrl_starter, ctrl_magnetos, fuel_available = (
        controls
    )
    rho_kgpm3, p_amb_pa, t_amb_k = air
    u_mps, v_mps, w_mps = vel_air_b_mps
    p_radps, q_radps, r_radps = omega_b_radps
    ref_x_m, ref_y_m, ref_z_m = ref_b_m
    mode = int(eng_disc[ED_MODE])
    omega = max(eng_cont[EC_OMEGA_RADPS], 0.0)
    blade = min(max(eng_cont[EC_BLADE_RAD], params[EP_BLADE_MIN_RAD]), params[EP_BLADE_MAX_RAD])

    # Manifold: eq. 65 or its quasi-static solution. The throttle's flow is found once,
    # for eq. 65 and the fuel flow.
    cda = throttle_cd_area_m2(ctrl_throttle, params, tables)
    if eng_disc[ED_MANIFOLD_QS] > 0.5:
        p_m = manifold_pressure_quasi_static_pa(
            p_amb_pa, t_amb_k, omega, ctrl_throttle, params, tables
        )
        m_th = throttle_mass_flow_kgps(cda, p_amb_pa, max(p_m, 1.0), t_amb_k)
        dpm = 0.0
    else:
        p_m = eng_cont[EC_P_M_PA]
        pm = max(p_m, 1.0)
        m_th = throttle_mass_flow_kgps(cda, p_amb_pa, pm, t_amb_k)
        dpm = _manifold_rate_paps(m_th, pm, p_amb_pa, t_amb_k, omega, params)

    # Engine.
    q_shaft, q_ind, _q_fric, _q_pump, _q_start = engine_shaft_torque_nm(
        mode,
        p_m,
        p_amb_pa,
        t_amb_k,
        omega,
        ctrl_mixture,
        ctrl_starter,
        ctrl_magnetos,
        fuel_available,
        params,
        tables,
    )
    fuel = 0.0
    if q_ind > 0.0:
        fuel = fuel_air_ratio(ctrl_mixture, p_amb_pa, params) * max(m_th, 0.0)

    # Propeller hub velocity relative to the air, in the propeller's axes.
    hx = params[EP_THRUST_POINT_B_M] - ref_x_m
    hy = params[EP_THRUST_POINT_B_M + 1] - ref_y_m
    hz = params[EP_THRUST_POINT_B_M + 2] - ref_z_m
    vhx = u_mps + q_radps * hz - r_radps * hy
    vhy = v_mps + r_radps * hx - p_radps * hz
    vhz = w_mps + p_radps * hy - q_radps * hx
    ax = params[EP_THRUST_AXIS_B]
    ay = params[EP_THRUST_AXIS_B + 1]
    az = params[EP_THRUST_AXIS_B + 2]
    yx = params[EP_PROP_Y_AXIS_B]
    yy = params[EP_PROP_Y_AXIS_B + 1]
    yz = params[EP_PROP_Y_AXIS_B + 2]
    zx = params[EP_PROP_Z_AXIS_B]
    zy = params[EP_PROP_Z_AXIS_B + 1]
    zz = params[EP_PROP_Z_AXIS_B + 2]
    v_ax = vhx * ax + vhy * ay + vhz * az
    v_py = vhx * yx + vhy * yy + vhz * yz
    v_pz = vhx * zx + vhy * zy + vhz * zz

    d = params[EP_DIAMETER_M]
    n = omega / _TWO_PI
    j = v_ax / max(n * d, 1e-9)
    a_sound = math.sqrt(GAMMA_AIR * R_AIR_JPKGK * t_amb_k)
    tip = 0.5 * omega * d
    tip_mach = math.sqrt(v_ax * v_ax + tip * tip) / a_sound
    ct, cp = propeller_coefficients(j, blade, tip_mach, params, tables)
    d2 = d * d
    thrust = ct * rho_kgpm3 * n * n * d2 * d2
    q_prop = cp * rho_kgpm3 * n * n * d2 * d2 * d / _TWO_PI
    vi = induced_velocity_mps(thrust, v_ax, rho_kgpm3, d)
    vs = v_ax + 2.0 * vi
    qbar_induced = 0.5 * rho_kgpm3 * vs * vs

    domega = (q_shaft - q_prop) / params[EP_INERTIA_KGM2]
    if (omega <= 0.0 and domega < 0.0) or int(mode) == MODE_STOPPED_STRUCK:
        domega = 0.0
    dblade = _governor_rate(omega, blade, ctrl_propeller, params)

    # P-factor: shift of the thrust point in the propeller plane.
    sense = params[EP_SENSE]
    sx = 0.0
    sy = 0.0
    sz = 0.0
    v_t = math.sqrt(v_py * v_py + v_pz * v_pz)
    k_pf = params[EP_PFACTOR_M_PER_RAD]
    if k_pf > 0.0 and v_t > 1e-4:
        factor = sense * k_pf * math.atan2(v_t, v_ax + vi) / v_t
        sx = factor * (v_pz * yx - v_py * zx)
        sy = factor * (v_pz * yy - v_py * zy)
        sz = factor * (v_pz * yz - v_py * zz)

    fx = thrust * ax
    fy = thrust * ay
    fz = thrust * az
    rx = hx + sx
    ry = hy + sy
    rz = hz + sz
    mx = ry * fz - rz * fy
    my = rz * fx - rx * fz
    mz = rx * fy - ry * fx
    # Torque reaction of the engine mount.
    mx -= sense * q_shaft * ax
    my -= sense * q_shaft * ay
    mz -= sense * q_shaft * az
    # Gyroscopic: -omega_b x H.
    h = sense * params[EP_INERTIA_KGM2] * omega
    hxv = h * ax
    hyv = h * ay
    hzv = h * az
    mx -= q_radps * hzv - r_radps * hyv
    my -= r_radps * hxv - p_radps * hzv
    mz -= p_radps * hyv - q_radps * hxv

    return (
        fx,
        fy,
        fz,
        mx,
        my,
        mz,
        dpm,
        domega,
        dblade,
        fuel,
        qbar_induced,
        q_shaft * omega,
        thrust,
        omega * RPM_PER_RADPS,
        p_m,
        vi,
        q_shaft,
        q_prop,
        j,
    )


@kernel
def manifold_use_quasi_static(p_m_pa, p_amb_pa, t_k, omega_radps, throttle, dt_s, params, tables):
    """True when the quasi-static manifold applies: forced, or (auto) when dt exceeds
    ``quasi_static_above_dt_over_tau`` times the local eq. 65 time constant."""
    model = int(params[EP_MANIFOLD_MODEL])
    if model == MANIFOLD_QUASI_STATIC:
        return True
    if model == MANIFOLD_DYNAMIC:
        return False
    tau = manifold_time_constant_s(p_m_pa, p_amb_pa, t_k, omega_radps, throttle, params, tables)
    return dt_s > params[EP_QS_DT_OVER_TAU] * tau


@kernel
def engine_mode_step(
    eng_cont,
    eng_disc,
    ctrl_throttle,
    ctrl_mixture,
    ctrl_starter,
    ctrl_magnetos,
    fuel_available,
    p_amb_pa,
    t_amb_k,
    dt_s,
    params,
    tables,
):
    """The engine's discrete state machine, once per physics step (after the step).

    Returns (mode, manifold_qs, p_m_pa, omega_radps, blade_rad), all floats, to write
    back into ``eng_disc[ED_MODE]``, ``eng_disc[ED_MANIFOLD_QS]`` and
    ``eng_cont[EC_P_M_PA]``, ``[EC_OMEGA_RADPS]``, ``[EC_BLADE_RAD]``: the shaft speed
    and blade angle projected onto their ranges, and, when the quasi-static manifold
    is in use, its pressure at the new state.

    Transitions: a running engine stops STARVED when the tanks deliver nothing,
    MIXTURE when F/A leaves (lean limit, rich limit) (mixture cut-off included), OFF
    when the magnetos are off or (starter released) the shaft is below the stall speed.
    A stopped engine runs when it has spark, fuel and a mixture inside the limits and
    turns above the stall speed (windmilling), or above the start speed on the
    starter; otherwise it is CRANKING while the starter is on, OFF when the starter is
    released after cranking, and keeps its stop reason otherwise. STRUCK (a propeller
    strike) is for good: the shaft stays at rest.
    """
    mode = int(eng_disc[ED_MODE])
    omega = max(eng_cont[EC_OMEGA_RADPS], 0.0)
    if mode == MODE_STOPPED_STRUCK:
        omega = 0.0
    blade = min(max(eng_cont[EC_BLADE_RAD], params[EP_BLADE_MIN_RAD]), params[EP_BLADE_MAX_RAD])
    fa = fuel_air_ratio(ctrl_mixture, p_amb_pa, params)
    mixture_ok = fa > params[EP_FA_LEAN_LIMIT] and fa < params[EP_FA_RICH_LIMIT]
    fuel = fuel_available > 0.5
    spark = int(ctrl_magnetos + 0.5) > 0
    starter = ctrl_starter > 0.5
    if mode == MODE_STOPPED_STRUCK:
        pass
    elif mode == MODE_RUNNING:
        if not fuel:
            mode = MODE_STOPPED_STARVED
        elif not mixture_ok:
            mode = MODE_STOPPED_MIXTURE
        elif not spark:
            mode = MODE_OFF
        elif omega < params[EP_STALL_OMEGA_RADPS] and not starter:
            mode = MODE_OFF
    else:
        catches = omega > params[EP_STALL_OMEGA_RADPS] or (
            starter and omega > params[EP_START_OMEGA_RADPS]
        )
        if spark and fuel and mixture_ok and catches:
            mode = MODE_RUNNING
        elif starter:
            mode = MODE_CRANKING
        elif mode == MODE_CRANKING:
            mode = MODE_OFF
    p_m = eng_cont[EC_P_M_PA]
    qs = manifold_use_quasi_static(
        p_m, p_amb_pa, t_amb_k, omega, ctrl_throttle, dt_s, params, tables
    )
    if qs:
        p_m = manifold_pressure_quasi_static_pa(
            p_amb_pa, t_amb_k, omega, ctrl_throttle, params, tables
        )
    return float(mode), 1.0 if qs else 0.0, p_m, omega, blade


# ------------------------------------------------------------------ plain-Python helpers


def initial_engine_state(params, tables, p_amb_pa, t_amb_k, running=False, throttle=0.0):
    """(eng_cont, eng_disc) arrays for a start: at rest, p_m = p_amb, mode OFF; or, with
    ``running``, mode RUNNING at twice idle speed with the quasi-static manifold (as
    JSBSim's InitRunning seeds its RPM). The blade angle is the fixed one, or the
    governor's fine stop."""
    cont = np.zeros(N_ENGINE_CONT)
    disc = np.zeros(N_ENGINE_DISC)
    cont[EC_P_M_PA] = p_amb_pa
    if int(params[EP_PITCH_CONTROL]) == PITCH_FIXED:
        cont[EC_BLADE_RAD] = params[EP_BLADE_FIXED_RAD]
    else:
        cont[EC_BLADE_RAD] = params[EP_BLADE_MIN_RAD]
    if running:
        cont[EC_OMEGA_RADPS] = 2.0 * params[EP_IDLE_OMEGA_RADPS]
        cont[EC_P_M_PA] = manifold_pressure_quasi_static_pa(
            p_amb_pa, t_amb_k, cont[EC_OMEGA_RADPS], throttle, params, tables
        )
        disc[ED_MODE] = MODE_RUNNING
        disc[ED_MANIFOLD_QS] = 1.0
    else:
        disc[ED_MODE] = MODE_OFF
    return cont, disc


def evaluate_named(eng_cont, eng_disc, controls, air, body, params, tables):
    """:func:`propulsion_evaluate` with dict inputs and a dict result (tests, tools).

    ``controls``: throttle, mixture, propeller, starter, magnetos, fuel_available;
    ``air``: rho_kgpm3, p_pa, t_k; ``body``: uvw_mps, pqr_radps, ref_m (3-sequences).
    """
    names = (("throttle", 0.0), ("mixture", 1.0), ("propeller", 1.0), ("starter", 0.0))
    names += (("magnetos", 3.0), ("fuel_available", 1.0))
    out = propulsion_evaluate(
        eng_cont,
        eng_disc,
        tuple(float(controls.get(k, v)) for k, v in names),
        (float(air["rho_kgpm3"]), float(air["p_pa"]), float(air["t_k"])),
        tuple(float(x) for x in body.get("uvw_mps", (0.0, 0.0, 0.0))),
        tuple(float(x) for x in body.get("pqr_radps", (0.0, 0.0, 0.0))),
        tuple(float(x) for x in body.get("ref_m", (0.0, 0.0, 0.0))),
        params,
        tables,
    )
    return dict(zip(OUTPUT_NAMES, out, strict=True))


def steady_state(
    params,
    tables,
    throttle,
    mixture,
    rho_kgpm3,
    p_amb_pa,
    t_amb_k,
    v_axial_mps,
    magnetos=3.0,
    blade_rad=None,
):
    """Running equilibrium at a fixed airspeed (axial, along the shaft) and blade angle:
    quasi-static manifold, shaft speed where domega/dt = 0 (bisection between the stall
    speed and 3 x rated). Returns the :func:`evaluate_named` dict there, or raises
    ValueError when the engine cannot sustain itself above the stall speed."""
    ax = params[EP_THRUST_AXIS_B : EP_THRUST_AXIS_B + 3]
    uvw = tuple(float(v_axial_mps * a) for a in ax)
    cont = np.zeros(N_ENGINE_CONT)
    disc = np.array([float(MODE_RUNNING), 1.0])
    cont[EC_BLADE_RAD] = params[EP_BLADE_FIXED_RAD] if blade_rad is None else blade_rad
    controls = {"throttle": throttle, "mixture": mixture, "magnetos": magnetos}
    air = {"rho_kgpm3": rho_kgpm3, "p_pa": p_amb_pa, "t_k": t_amb_k}
    body = {"uvw_mps": uvw}

    def accel(w):
        cont[EC_OMEGA_RADPS] = w
        return evaluate_named(cont, disc, controls, air, body, params, tables)

    lo = float(params[EP_STALL_OMEGA_RADPS])
    hi = 3.0 * float(params[EP_RATED_OMEGA_RADPS])
    if accel(lo)["domega_dt_radps2"] <= 0.0:
        raise ValueError("the engine cannot sustain itself above its stall speed here")
    if accel(hi)["domega_dt_radps2"] >= 0.0:
        raise ValueError("no equilibrium below 3 x rated speed")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if accel(mid)["domega_dt_radps2"] > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * hi:
            break
    return accel(0.5 * (lo + hi))


def throttle_cd_area_for_manifold_pressure(params, p_m_pa, p_amb_pa, t_k, rpm):
    """C_D A_th (m^2) that holds ``p_m_pa`` in steady state at ``rpm`` (calibration:
    e.g. maxmp at full throttle and rated rpm, minmp at closed throttle and idle)."""
    omega = rpm / RPM_PER_RADPS
    m_e = engine_air_mass_flow_kgps(p_m_pa, p_amb_pa, t_k, omega, params)
    per_area = throttle_mass_flow_kgps(1.0, p_amb_pa, p_m_pa, t_k)
    return m_e / per_area


# ----------------------------------------------------------------------------- loader


def _increasing(sec, key, values, min_len):
    if not isinstance(values, list) or len(values) < min_len:
        raise sec.error(key, values, f"expected a list of at least {min_len} numbers")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise sec.error(key, values, "expected finite numbers")
        out.append(float(v))
    if any(b <= a for a, b in zip(out, out[1:], strict=False)):
        raise sec.error(key, values, "breakpoints must be strictly increasing")
    return out


def _numbers(sec, key, values, length):
    if not isinstance(values, list) or len(values) != length:
        raise sec.error(key, values, f"expected a list of {length} numbers")
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise sec.error(key, values, "expected finite numbers")
        out.append(float(v))
    return out


def _read_table1(sec, xkey, ykey, min_len=2):
    xs = _increasing(sec, xkey, sec.raw(xkey), min_len)
    ys = _numbers(sec, ykey, sec.raw(ykey), len(xs))
    sec.close()
    return xs, ys


def _read_table2(sec):
    js = _increasing(sec, "advance_ratio", sec.raw("advance_ratio"), 2)
    bs = _increasing(sec, "blade_angle_deg", sec.raw("blade_angle_deg"), 1)
    rows = sec.raw("values")
    if not isinstance(rows, list) or len(rows) != len(bs):
        raise sec.error("values", rows, f"expected {len(bs)} rows (one per blade angle)")
    vals = [_numbers(sec, "values", r, len(js)) for r in rows]
    sec.close()
    return js, [math.radians(b) for b in bs], vals


def _unit(sec, key, vec):
    norm = math.sqrt(sum(c * c for c in vec))
    if norm < 1e-9:
        raise sec.error(key, list(vec), "must not be the zero vector")
    return tuple(c / norm for c in vec)


def load_engine(sec):
    """Read the ``[propulsion]`` table (a :class:`sitl.runtime.config.Section`) into
    ``(params, tables)``: params float64 (N_EP,) laid out by EP_*, tables float64 as in
    the module docstring. Errors (:class:`sitl.runtime.config.ConfigError`) name the file, the
    key and the value; unknown keys are errors."""
    params = np.zeros(N_EP)
    pack = PackedTables()
    sec.choice("type", ("piston_propeller",))
    tanks = sec.raw("feed_tanks")
    if (
        not isinstance(tanks, list)
        or not tanks
        or any(isinstance(t, bool) or not isinstance(t, int) or not 0 <= t <= 62 for t in tanks)
    ):
        raise sec.error("feed_tanks", tanks, "expected a non-empty list of tank indices 0..62")
    params[EP_FEED_TANK_MASK] = float(sum(1 << t for t in set(tanks)))

    e = sec.section("engine")
    rpm = 1.0 / RPM_PER_RADPS
    params[EP_DISPLACEMENT_M3] = e.number("displacement_m3", lo=0.0, lo_open=True)
    params[EP_MANIFOLD_VOLUME_M3] = e.number("manifold_volume_m3", lo=0.0, lo_open=True)
    params[EP_RATED_POWER_W] = e.number("rated_power_w", lo=0.0, lo_open=True)
    rated = e.number("rated_rpm", lo=0.0, lo_open=True)
    idle = e.number("idle_rpm", lo=0.0, lo_open=True)
    start = e.number("start_rpm", lo=0.0, lo_open=True)
    stall = e.number("stall_rpm", lo=0.0, lo_open=True)
    if not idle < rated:
        raise e.error("idle_rpm", idle, f"must be below rated_rpm ({rated})")
    if not stall < idle:
        raise e.error("stall_rpm", stall, f"must be below idle_rpm ({idle})")
    if not start <= stall:
        raise e.error("start_rpm", start, f"must not exceed stall_rpm ({stall})")
    params[EP_RATED_OMEGA_RADPS] = rated * rpm
    params[EP_IDLE_OMEGA_RADPS] = idle * rpm
    params[EP_START_OMEGA_RADPS] = start * rpm
    params[EP_STALL_OMEGA_RADPS] = stall * rpm
    params[EP_THROTTLE_AREA_MAX_M2] = e.number("throttle_area_max_m2", lo=0.0, lo_open=True)
    params[EP_THROTTLE_AREA_LEAK_M2] = e.number("throttle_area_leak_m2", lo=0.0, lo_open=True)
    params[EP_DISCHARGE_COEF] = e.number("discharge_coefficient", lo=0.0, hi=1.0, lo_open=True)
    params[EP_VOLUMETRIC_EFF] = e.number("volumetric_efficiency", lo=0.0, hi=1.5, lo_open=True)
    params[EP_RESIDUAL_GAS] = 1.0 if e.boolean("residual_gas_correction") else 0.0
    params[EP_COMPRESSION_RATIO] = e.number("compression_ratio", lo=1.0, hi=30.0, lo_open=True)
    params[EP_STROKE_M] = e.number("stroke_m", lo=0.0, hi=2.0, lo_open=True)
    params[EP_FMEP_STATIC_PA] = e.number("fmep_static_pa", lo=0.0)
    params[EP_FMEP_PER_PISTON_SPEED_PA_S_PER_M] = e.number(
        "fmep_per_piston_speed_pa_s_per_m", lo=0.0
    )
    params[EP_PUMPING_MEP_FACTOR] = e.number("pumping_mep_factor", lo=0.0, hi=2.0)
    params[EP_FRICTION_TORQUE_STATIC_NM] = e.number("friction_torque_static_nm", lo=0.0)
    params[EP_ISFC_KG_PER_J] = e.number("isfc_kg_per_j", lo=0.0, hi=1e-6, lo_open=True)
    params[EP_SINGLE_MAGNETO_FACTOR] = e.number("single_magneto_power_factor", lo=0.0, hi=1.0)
    params[EP_FA_FULL_RICH_SL] = e.number(
        "fuel_air_ratio_full_rich_sl", lo=0.0, hi=0.5, lo_open=True
    )
    params[EP_MIXTURE_ALT_EXPONENT] = e.number("mixture_altitude_exponent", lo=0.0, hi=2.0)
    lean = e.number("fuel_air_ratio_lean_limit", lo=0.0, lo_open=True)
    best = e.number("fuel_air_ratio_best_power", lo=0.0, lo_open=True)
    rich = e.number("fuel_air_ratio_rich_limit", lo=0.0, hi=0.5, lo_open=True)
    if not lean < best < rich:
        raise e.error(
            "fuel_air_ratio_best_power",
            best,
            f"must lie between the lean ({lean}) and rich ({rich}) limits",
        )
    params[EP_FA_LEAN_LIMIT] = lean
    params[EP_FA_BEST_POWER] = best
    params[EP_FA_RICH_LIMIT] = rich
    params[EP_STARTER_TORQUE_NM] = e.number("starter_torque_nm", lo=0.0)
    params[EP_STARTER_CUTOFF_RADPS] = e.number("starter_cutoff_rpm", lo=0.0, lo_open=True) * rpm
    params[EP_MANIFOLD_MODEL] = MANIFOLD_MODELS[e.choice("manifold_model", MANIFOLD_MODELS)]
    params[EP_QS_DT_OVER_TAU] = e.number("quasi_static_above_dt_over_tau", lo=0.0, lo_open=True)

    ta = e.section("throttle_area_fraction")
    xs, ys = _read_table1(ta, "throttle", "fraction")
    if xs[0] != 0.0 or xs[-1] != 1.0 or ys[0] != 0.0 or ys[-1] != 1.0:
        raise ta.error("throttle", xs, "must run from 0 to 1, with fraction 0 at 0 and 1 at 1")
    if any(b < a for a, b in zip(ys, ys[1:], strict=False)):
        raise ta.error("fraction", ys, "must not decrease with throttle")
    params[EP_TAB_THROTTLE_AREA] = pack.add1(xs, ys)

    if e.has("mixture_efficiency"):
        me = e.section("mixture_efficiency")
        xs, ys = _read_table1(me, "fuel_air_ratio", "efficiency")
        if min(ys) < 0.0 or max(ys) > 1.5:
            raise me.error("efficiency", ys, "must lie in [0, 1.5]")
        at_best = float(np.interp(best, xs, ys))
        if at_best < 0.99 * max(ys):
            raise e.error(
                "fuel_air_ratio_best_power",
                best,
                f"the mixture efficiency there ({at_best:.4g}) is below its peak ({max(ys)})",
            )
    else:
        xs = list(np.linspace(lean, best, 9)) + list(np.linspace(best, rich, 9))[1:]
        ys = [1.0 - ((x - best) / ((lean if x < best else rich) - best)) ** 2 for x in xs]
    params[EP_TAB_MIXTURE_EFF] = pack.add1([float(x) for x in xs], [float(y) for y in ys])
    e.close()

    pr = sec.section("propeller")
    params[EP_DIAMETER_M] = pr.number("diameter_m", lo=0.0, hi=10.0, lo_open=True)
    params[EP_INERTIA_KGM2] = pr.number("polar_inertia_kgm2", lo=0.0, lo_open=True)
    sense = pr.integer("rotation_sense")
    if sense not in (-1, 1):
        raise pr.error("rotation_sense", sense, "must be +1 (clockwise from the cockpit) or -1")
    params[EP_SENSE] = float(sense)
    params[EP_THRUST_POINT_B_M : EP_THRUST_POINT_B_M + 3] = pr.vector("thrust_point_m", 3)
    axis = _unit(pr, "thrust_axis", pr.vector("thrust_axis", 3))
    if axis[0] < 0.5:
        raise pr.error("thrust_axis", list(axis), "must lie within 60 deg of body +x")
    yv = np.cross([0.0, 0.0, 1.0], axis)
    yv /= np.linalg.norm(yv)
    zv = np.cross(axis, yv)
    params[EP_THRUST_AXIS_B : EP_THRUST_AXIS_B + 3] = axis
    params[EP_PROP_Y_AXIS_B : EP_PROP_Y_AXIS_B + 3] = yv
    params[EP_PROP_Z_AXIS_B : EP_PROP_Z_AXIS_B + 3] = zv
    params[EP_PFACTOR_M_PER_RAD] = pr.number("p_factor_m_per_rad", lo=0.0)

    cts = _read_table2(pr.section("thrust_coefficient"))
    cps = _read_table2(pr.section("power_coefficient"))
    if min(min(r) for r in cps[2]) <= 0.0:
        raise pr.error("power_coefficient.values", cps[2], "C_P must be positive")
    params[EP_TAB_CT] = pack.add2(*cts)
    params[EP_TAB_CP] = pack.add2(*cps)
    b_lo = max(cts[1][0], cps[1][0])
    b_hi = min(cts[1][-1], cps[1][-1])

    control = pr.choice("pitch_control", PITCH_CONTROLS)
    params[EP_PITCH_CONTROL] = PITCH_CONTROLS[control]
    if control == "fixed":
        b = math.radians(pr.number("blade_angle_deg"))
        multi = len(cts[1]) > 1 or len(cps[1]) > 1
        if multi and not b_lo - 1e-12 <= b <= b_hi + 1e-12:
            raise pr.error("blade_angle_deg", math.degrees(b), "outside the tables' blade angles")
        params[EP_BLADE_FIXED_RAD] = b
        params[EP_BLADE_MIN_RAD] = b
        params[EP_BLADE_MAX_RAD] = b
        params[EP_GOV_OMEGA_MIN_RADPS] = params[EP_GOV_OMEGA_MAX_RADPS] = 0.0
    else:
        if len(cts[1]) < 2 or len(cps[1]) < 2:
            raise pr.error(
                "pitch_control",
                control,
                "a constant-speed propeller needs tables with at least two blade angles",
            )
        bmin = math.radians(pr.number("blade_angle_min_deg"))
        bmax = math.radians(pr.number("blade_angle_max_deg"))
        if not (b_lo - 1e-12 <= bmin < bmax <= b_hi + 1e-12):
            raise pr.error(
                "blade_angle_max_deg",
                math.degrees(bmax),
                "blade_angle_min_deg < blade_angle_max_deg, both inside the tables' range",
            )
        params[EP_BLADE_MIN_RAD] = bmin
        params[EP_BLADE_MAX_RAD] = bmax
        params[EP_BLADE_FIXED_RAD] = bmin
        wmin = pr.number("governor_rpm_min", lo=0.0, lo_open=True)
        wmax = pr.number("governor_rpm_max", lo=0.0, lo_open=True)
        if not wmin < wmax:
            raise pr.error("governor_rpm_max", wmax, f"must exceed governor_rpm_min ({wmin})")
        params[EP_GOV_OMEGA_MIN_RADPS] = wmin * rpm
        params[EP_GOV_OMEGA_MAX_RADPS] = wmax * rpm
        # deg/s per rpm -> rad/s per rad/s
        params[EP_GOV_GAIN] = (
            math.radians(pr.number("governor_gain_degps_per_rpm", lo=0.0, lo_open=True))
            * RPM_PER_RADPS
        )
        params[EP_GOV_RATE_MAX_RADPS] = math.radians(
            pr.number("governor_rate_max_degps", lo=0.0, lo_open=True)
        )
        params[EP_GOV_ACTIVE_OMEGA_RADPS] = pr.number("governor_active_above_rpm", lo=0.0) * rpm

    params[EP_TAB_CT_MACH] = -1.0
    params[EP_TAB_CP_MACH] = -1.0
    for key, slot in (
        ("thrust_mach_factor", EP_TAB_CT_MACH),
        ("power_mach_factor", EP_TAB_CP_MACH),
    ):
        if pr.has(key):
            xs, ys = _read_table1(pr.section(key), "tip_mach", "factor")
            params[slot] = pack.add1(xs, ys)
    pr.close()
    sec.close()

    tables = pack.array()
    _check_rated_power(sec, params, tables)
    return params, tables


def _check_rated_power(sec, params, tables):
    """Plausibility: full throttle and mixture, rated rpm, sea level ISA, quasi-static,
    the data must give 0.5 to 2 times the rated power (catches unit slips, e.g. an ISFC
    in g/kWh)."""
    omega = params[EP_RATED_OMEGA_RADPS]
    p, t = P0_PA, 288.15
    p_m = manifold_pressure_quasi_static_pa(p, t, omega, 1.0, params, tables)
    best = params[EP_FA_BEST_POWER]
    mixture = best / params[EP_FA_FULL_RICH_SL]
    q, _qi, _qf, _qp, _qs = engine_shaft_torque_nm(
        MODE_RUNNING, p_m, p, t, omega, min(mixture, 1.0), 0.0, 3.0, 1.0, params, tables
    )
    power = q * omega
    rated = params[EP_RATED_POWER_W]
    if not 0.5 * rated <= power <= 2.0 * rated:
        raise sec.error(
            "engine.rated_power_w",
            rated,
            f"the engine data give {power:.6g} W at full throttle, rated rpm and sea level "
            "(expected 0.5 to 2 times rated): check the units of the engine keys",
        )
