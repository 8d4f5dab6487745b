"""Equations of motion of a rigid airplane (seed 2), flat or rotating round Earth.

One equation set serves both Earth models. With P the reference frame (local NED on a
flat Earth, ECEF on a round one), omega_ie the Earth's rate (zero when flat), and the
state of ``sitl.physics.state``:

    pos'   = C_b2p v_b                                   (seed eq. 33-35)
    v_b'   = F_b / m + g_b - (omega_bi + omega_ie_b) x v_b    (eq. 10-12 + Coriolis)
    J omega_bi' = M_cg - omega_bi x (J omega_bi)             (eq. 13-15, full tensor)
    q_b2p' = 0.5 q_b2p * (omega_bi - omega_ie_b)            (eq. 22-25)

where g_b is gravitation plus the centrifugal term, -omega_ie x (omega_ie x r). The
options are Euler-angle kinematics (eq. 17-19, flat Earth) and geocentric spherical
position (eq. 36-38, round Earth).

A vehicle is a :class:`Model` of arrays; ``params`` is laid out by the ``VP_*``
offsets (SI, body axes FRD about the body reference point, which is fixed in the
airframe; the CG is given relative to it, seed 1.2.1).
"""

import math
from collections import namedtuple

import numpy as np

from sitl.physics import controls as C
from sitl.physics import environment, frames, gear, propulsion
from sitl.physics import mass as mass_mod
from sitl.physics import state as S
from sitl.physics.aero import multipoint, tables
from sitl.physics.aero import polynomial as aero
from sitl.physics.environment import (
    E_A_M,
    E_ATTITUDE,
    E_EARTH,
    E_F,
    E_G_FLAT_MPS2,
    E_H0_M,
    E_J2,
    E_LAT0_RAD,
    E_LON0_RAD,
    E_MU_M3PS2,
    E_OMEGA_RADPS,
    E_POSITION,
    EARTH_ROUND,
    POSITION_SPHERICAL,
    geodesy,
    wind,
)
from sitl.physics.jit import entry_kernel, inline_kernel, kernel
from sitl.physics.units import INHG_PA

Model = namedtuple(
    "Model",
    [
        "params",
        "aero_factors",
        "aero_coef",
        "aero_out",
        "tab_meta",
        "tab_bp",
        "tab_val",
        "tab_terms",
        "tab_scale",
        "tab_out",
        "aero_domain",
        "surfaces",
        "tanks",
        "eng_params",
        "eng_tables",
        "contacts",
    ],
)
"""A vehicle's arrays: ``params`` (VP_*), the polynomial and table terms and the domain
of ``sitl.physics.aero.polynomial``, the tables of ``sitl.physics.aero.tables``, the
multipoint surfaces of ``sitl.physics.aero.multipoint``, the fuel tanks of
``sitl.physics.mass``, the engine of ``sitl.physics.propulsion`` (empty params: none) and
the ground contacts of ``sitl.physics.gear``."""

VP_MASS_KG = 0
"""Mass without the fuel in the tanks and the payload control (slots 0..9 are the dry
mass properties in the layout ``sitl.physics.mass.mass_properties`` takes)."""
VP_CG_B_M = 1
"""Dry CG position in body axes relative to the body reference point (3), m."""
VP_IXX = 4
VP_IYY = 5
VP_IZZ = 6
VP_IXY = 7
VP_IXZ = 8
VP_IYZ = 9
"""Dry inertia about the dry CG, body axes, kg m^2; products are +integral(x y dm) etc."""
VP_S_M2 = 10
VP_B_M = 11
VP_C_M = 12
"""Reference area, span and mean aerodynamic chord."""
VP_AERO_REF_B_M = 13
"""Aerodynamic moment reference point in body axes (3), m."""
VP_RATE_LENGTH_FACTOR = 16
"""0.5 for rates made nondimensional with b/2V and c/2V, 1.0 for b/V and c/V."""
VP_AERO_RATES_INERTIAL = 17
"""1 when the aerodynamic model takes body rates relative to inertial space, 0 (the
default) when relative to the air, which turns with the Earth."""
VP_ELEVATOR = 18
VP_AILERON = 21
VP_RUDDER = 24
"""Each surface has three slots: the largest positive deflection (rad, > 0), the largest
negative deflection (rad, > 0 as a magnitude), and the pilot sign (+1 when a positive
pilot input gives a positive deflection, -1 otherwise). Positive deflections follow the
vehicle file's stated convention."""
VP_FLAP_MAX_RAD = 27
VP_FLAP_RATE_RADPS = 28
"""Full flap deflection and the flap actuator rate."""
VP_THRUST_MAX_N = 29
VP_THRUST_POINT_B_M = 30
"""Thrust of a vehicle without an engine model (``[propulsion]`` absent, e.g. the PA-28):
throttle times this force, along body x, at this point (3) in body axes."""
VP_PG_MACH_LIMIT = 33
"""Prandtl-Glauert correction (seed eq. 60): coefficients divided by sqrt(1 - M^2) with
M no more than this limit; 0 turns the correction off."""
VP_GE_LIFT_TABLE = 34
VP_GE_DRAG_TABLE = 35
"""Empirical ground effect (seed 3.1.5): indices of tables of h/b (``sitl.physics.aero.tables``)
multiplying C_L and C_D; -1 for none."""
VP_N_CONTACTS = 36
"""Number of ground contact rows in ``Model.contacts`` (at most state.MAX_CONTACTS)."""
VP_N_FIXED_CONTACTS = 37
"""The first this many contacts are always there; the rest retract with the gear."""
VP_GEAR_RATE_PER_S = 38
"""Retractable gear: the fraction of its travel the gear moves per second (0: fixed)."""
VP_FREE_ELEVATOR = 39
"""Stick-free elevator (seed 1.2.4), 0 for a stick-fixed vehicle; then 9 slots: hinge
inertia (kg m^2), hinge damping (N m s/rad), elevator area (m^2) and chord (m), the
hinge-moment coefficients C_h0, C_h_alpha, C_h_delta, C_h_tab (per rad), and the largest
hinge moment the pilot's stick force makes (N m). The trim tab's deflection is the pitch
trim command times the tab travel in slot 10 (rad)."""
N_VP = 50
FREE_STOP_STIFFNESS = 200.0
"""Stop spring of a stick-free surface beyond its travel, per unit hinge inertia (1/s^2)."""

O_LAT_DEG = 0
O_LON_DEG = 1
O_H_MSL_M = 2
O_X_ECEF_M = 3
O_Y_ECEF_M = 4
O_Z_ECEF_M = 5
O_VN_MPS = 6
O_VE_MPS = 7
O_VD_MPS = 8
O_ROLL_DEG = 9
O_PITCH_DEG = 10
O_YAW_DEG = 11
O_P_RADPS = 12
O_Q_RADPS = 13
O_R_RADPS = 14
O_P_I_RADPS = 15
O_Q_I_RADPS = 16
O_R_I_RADPS = 17
O_T_K = 18
O_P_STATIC_PA = 19
O_RHO_KGPM3 = 20
O_A_MPS = 21
O_AIRSPEED_MPS = 22
O_ALPHA_DEG = 23
O_BETA_DEG = 24
O_QBAR_PA = 25
O_MACH = 26
O_N_M = 27
O_E_M = 28
O_D_M = 29
O_WIND_N_MPS = 30
O_WIND_E_MPS = 31
O_WIND_D_MPS = 32
O_FX_B_N = 33
O_FY_B_N = 34
O_FZ_B_N = 35
O_L_B_NM = 36
O_M_B_NM = 37
O_N_B_NM = 38
O_AX_B_MPS2 = 39
O_AY_B_MPS2 = 40
O_AZ_B_MPS2 = 41
O_ELEVATOR_DEG = 42
O_AILERON_DEG = 43
O_RUDDER_DEG = 44
O_FLAP_DEG = 45
O_THROTTLE = 46
O_RPM = 47
O_MANIFOLD_INHG = 48
O_THRUST_N = 49
O_SHAFT_POWER_W = 50
O_FUEL_FLOW_KGPS = 51
O_FUEL_KG = 52
O_MASS_KG = 53
O_ENGINE_MODE = 54
O_WOW = 55
O_QBAR_INDUCED_PA = 56
O_PROP_FX_B_N = 57
O_PROP_FY_B_N = 58
O_PROP_FZ_B_N = 59
O_PROP_L_B_NM = 60
O_PROP_M_B_NM = 61
O_PROP_N_B_NM = 62
O_PDOT_RADPS2 = 63
O_QDOT_RADPS2 = 64
O_RDOT_RADPS2 = 65
O_ALPHA_DOT_RADPS = 66
N_OUT = 67

OUTPUT_COLUMNS = (
    "lat_deg",
    "lon_deg",
    "h_msl_m",
    "x_ecef_m",
    "y_ecef_m",
    "z_ecef_m",
    "vn_mps",
    "ve_mps",
    "vd_mps",
    "roll_deg",
    "pitch_deg",
    "yaw_deg",
    "p_radps",
    "q_radps",
    "r_radps",
    "p_i_radps",
    "q_i_radps",
    "r_i_radps",
    "T_K",
    "p_static_pa",
    "rho_kgpm3",
    "a_mps",
    "airspeed_mps",
    "alpha_deg",
    "beta_deg",
    "qbar_pa",
    "mach",
    "n_m",
    "e_m",
    "d_m",
    "wind_n_mps",
    "wind_e_mps",
    "wind_d_mps",
    "fx_b_n",
    "fy_b_n",
    "fz_b_n",
    "l_b_nm",
    "m_b_nm",
    "n_b_nm",
    "ax_b_mps2",
    "ay_b_mps2",
    "az_b_mps2",
    "elevator_deg",
    "aileron_deg",
    "rudder_deg",
    "flap_deg",
    "throttle",
    "rpm",
    "manifold_inhg",
    "thrust_n",
    "shaft_power_w",
    "fuel_flow_kgps",
    "fuel_kg",
    "mass_kg",
    "engine_mode",
    "wow",
    "qbar_induced_pa",
    "prop_fx_b_n",
    "prop_fy_b_n",
    "prop_fz_b_n",
    "prop_l_b_nm",
    "prop_m_b_nm",
    "prop_n_b_nm",
    "pdot_radps2",
    "qdot_radps2",
    "rdot_radps2",
    "alpha_dot_radps",
)
"""Names (with units) of the ``O_*`` outputs, in order. Body rates p, q, r are relative to
the Earth; p_i, q_i, r_i relative to inertial space; ax..az is the specific force
(non-gravitational acceleration) at the CG in body axes; fx..n_b the aerodynamic force
and moment about the CG, prop_fx..prop_n_b the propulsion's (engine and propeller, or
the thrust stand-in), body axes; pdot..rdot the angular acceleration relative to
inertial space, body axes; alpha_dot the filtered rate of alpha the aerodynamics use.
Together they are what a flight tester measures to identify a model (``sitl.tools.fit``)."""

CARB_HEAT_DT_K = 30.0
"""Carburettor heat warms the intake air by this much (an estimate: alternate air from
the exhaust shroud), which costs power through the air's density; icing is not
modelled."""

_NO_ENGINE = (0.0,) * propulsion.N_PO
"""Propulsion outputs of a vehicle without an engine."""

EULER_SINGULAR_COS = 1e-6
XI_MAX = 10.0
"""Largest span-over-height ratio given to the aerodynamic model (h >= b / 10)."""
"""|cos(theta)| below which the Euler kinematics are treated as singular."""


@kernel
def _free_elevator(x, ctrl, p, alpha, qbar_tail_pa, dx):
    """Seed 1.2.4's stick-free elevator: I d2/dt2 delta = H_aero + H_pilot - c d/dt delta,
    with stiff stops at the elevator's travel; pitch +1 (a pull) moves the trailing edge
    up with the largest stick hinge moment."""
    k = VP_FREE_ELEVATOR
    if p[k] <= 0.0:
        dx[S.ELEVATOR_FREE] = 0.0
        dx[S.ELEVATOR_FREE + 1] = 0.0
        return
    delta, rate = x[S.ELEVATOR_FREE], x[S.ELEVATOR_FREE + 1]
    inertia, damping, area, chord = p[k + 1], p[k + 2], p[k + 3], p[k + 4]
    tab = max(-1.0, min(1.0, ctrl[C.U_PITCH_TRIM])) * p[k + 10]
    ch = p[k + 5] + p[k + 6] * alpha + p[k + 7] * delta + p[k + 8] * tab
    h_aero = qbar_tail_pa * area * chord * ch
    h_pilot = -max(-1.0, min(1.0, ctrl[C.U_PITCH])) * p[k + 9]
    stop = 0.0
    hi, lo = p[VP_ELEVATOR], -p[VP_ELEVATOR + 1]
    if delta > hi:
        stop = -FREE_STOP_STIFFNESS * inertia * (delta - hi)
    elif delta < lo:
        stop = -FREE_STOP_STIFFNESS * inertia * (delta - lo)
    dx[S.ELEVATOR_FREE] = rate
    dx[S.ELEVATOR_FREE + 1] = (h_aero + h_pilot + stop - damping * rate) / inertia


@kernel
def active_contacts(x, p):
    """How many of the contact rows touch the ground now: all of them with the gear
    down, only the fixed ones (scrape points first in the file's order) otherwise."""
    if x[S.GEAR_POS] >= 1.0:
        return int(p[VP_N_CONTACTS])
    return int(p[VP_N_FIXED_CONTACTS])


@inline_kernel
def _fuel_available(x, feed_mask):
    """1.0 when a tank of ``feed_mask`` (bit i: tank i feeds the engine) holds fuel."""
    for i in range(mass_mod.MAX_TANKS):
        if (feed_mask >> i) & 1 and x[S.FUEL + i] > 0.0:
            return 1.0
    return 0.0


@inline_kernel
def _intake_t_k(t_amb_k, ctrl):
    """The engine's intake air temperature, K: ambient, warmed by the carburettor heat."""
    return t_amb_k + CARB_HEAT_DT_K * max(0.0, min(1.0, ctrl[C.U_CARB_HEAT]))


@kernel
def _burn(x, dx, mask, flow_kgps):
    """Fuel derivatives: the flow drawn equally from the fed tanks that hold fuel."""
    n = 0
    for i in range(mass_mod.MAX_TANKS):
        dx[S.FUEL + i] = 0.0
        if (mask >> i) & 1 and x[S.FUEL + i] > 0.0:
            n += 1
    for i in range(mass_mod.MAX_TANKS):
        if n > 0 and (mask >> i) & 1 and x[S.FUEL + i] > 0.0:
            dx[S.FUEL + i] = -flow_kgps / n


@kernel
def _inverse_inertia(ixx, iyy, izz, ixy, ixz, iyz):
    """Inverse of the inertia tensor J about the CG as a row-major 9-tuple."""
    a, b, c = ixx, -ixy, -ixz
    e, f, i = iyy, -iyz, izz
    # J = [[a, b, c], [b, e, f], [c, f, i]] is symmetric.
    A = e * i - f * f
    B = c * f - b * i
    C = b * f - c * e
    E = a * i - c * c
    F = b * c - a * f
    I = a * e - b * b
    det = a * A + b * B + c * C
    k = 1.0 / det
    return (A * k, B * k, C * k, B * k, E * k, F * k, C * k, F * k, I * k)


@kernel
def surface_rad(cmd, p, slot):
    """Deflection (rad) of a surface for a normalised pilot command (-1..1)."""
    s = p[slot + 2] * max(-1.0, min(1.0, cmd))
    return s * p[slot] if s >= 0.0 else s * p[slot + 1]


@inline_kernel
def _corrections(model, var, c):
    """Empirical ground effect on C_L and C_D, then Prandtl-Glauert on every coefficient."""
    p = model.params
    for slot, k in ((VP_GE_LIFT_TABLE, aero.OUT_CL_LIFT), (VP_GE_DRAG_TABLE, aero.OUT_CD)):
        i = int(p[slot])
        if i >= 0:
            c[k] *= tables.lookup(model.tab_meta, model.tab_bp, model.tab_val, i, var)[0]
    if p[VP_PG_MACH_LIMIT] > 0.0:
        m = min(var[aero.VAR_MACH], p[VP_PG_MACH_LIMIT])
        pg = math.sqrt(1.0 - m * m)
        for j in range(aero.N_OUT):
            c[j] /= pg


@inline_kernel
def kinematics(x, env):
    """Where the vehicle is and how it is turned, from its state.

    Returns (c_b2p, c_b2n, n_m, e_m, d_m, h_msl_m, lat_rad, lon_rad, x_ecef_m, y_ecef_m,
    z_ecef_m, gx, gy, gz): body -> P and body -> local NED rotations (9-tuples); the CG in
    the origin's local NED (the tangent plane on a round Earth); altitude; on a round
    Earth the geodetic latitude and longitude and ECEF position (0 on a flat Earth,
    where ``environment.flat_to_ecef`` gives them); gravity plus the centrifugal term in
    P, m/s^2.
    """
    ep = env.params
    round_earth = ep[E_EARTH] == EARTH_ROUND
    omega_e = ep[E_OMEGA_RADPS] if round_earth else 0.0
    # Attitude: body -> P rotation.
    if ep[E_ATTITUDE] == environment.ATTITUDE_EULER:
        c_b2p = frames.euler_to_dcm(x[S.ATT], x[S.ATT + 1], x[S.ATT + 2])
    else:
        c_b2p = frames.quat_to_dcm(x[S.ATT], x[S.ATT + 1], x[S.ATT + 2], x[S.ATT + 3])

    # Position, geodetic coordinates, local NED axes, gravity in P.
    lat0, lon0 = ep[E_LAT0_RAD], ep[E_LON0_RAD]
    if round_earth:
        if ep[E_POSITION] == POSITION_SPHERICAL:
            rx, ry, rz = geodesy.spherical_to_ecef(x[S.POS], x[S.POS + 1], x[S.POS + 2])
        else:
            rx, ry, rz = x[S.POS], x[S.POS + 1], x[S.POS + 2]
        lat, lon, h = geodesy.ecef_to_geodetic(rx, ry, rz, ep[E_A_M], ep[E_F])
        c_p2n = geodesy.dcm_ecef_to_ned(lat, lon)
        gx, gy, gz = geodesy.gravitation_ecef(rx, ry, rz, ep[E_MU_M3PS2], ep[E_A_M], ep[E_J2])
        gx += omega_e * omega_e * rx
        gy += omega_e * omega_e * ry
        x0, y0, z0 = geodesy.geodetic_to_ecef(lat0, lon0, ep[E_H0_M], ep[E_A_M], ep[E_F])
        n_loc, e_loc, d_loc = geodesy.ecef_to_ned_vec(rx - x0, ry - y0, rz - z0, lat0, lon0)
    else:
        n_loc, e_loc, d_loc = x[S.POS], x[S.POS + 1], x[S.POS + 2]
        h = ep[E_H0_M] - d_loc
        c_p2n = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        gx, gy, gz = 0.0, 0.0, ep[E_G_FLAT_MPS2]
        lat, lon, rx, ry, rz = 0.0, 0.0, 0.0, 0.0, 0.0
    c_b2n = frames.mat_mul(c_p2n, c_b2p)
    return c_b2p, c_b2n, n_loc, e_loc, d_loc, h, lat, lon, rx, ry, rz, gx, gy, gz


@inline_kernel
def air_data(x, env, c_b2n, n_m, e_m, h_msl_m):
    """The air about the airplane and its motion through it.

    Inputs: the state ``x``, the environment, the body -> local NED rotation (9-tuple),
    the CG's local NED north and east (m) and altitude (m). Returns (T_K, p_pa,
    rho_kgpm3, a_mps, in_range, wind_n, wind_e, wind_d (mean wind plus turbulence, NED,
    m/s), vn, ve, vd (the CG's velocity, NED, m/s), ua, va, wa (velocity relative to the
    air, body axes, m/s), airspeed (m/s), alpha, beta (rad)) (seed eq. 5-7).
    """
    T_K, p_pa, rho, a_mps, _mu, in_range = environment.air(h_msl_m, env.params)
    wn, we, wd = environment.mean_wind_ned(n_m, e_m, h_msl_m, x[S.TIME], env)
    u, v, w = x[S.VEL], x[S.VEL + 1], x[S.VEL + 2]
    vn, ve, vd = frames.mat_vec(c_b2n, u, v, w)
    tu, tv, tw = wind.dryden_velocity(x[S.TURB : S.TURB + wind.N_TURB_STATES])
    if tu != 0.0 or tv != 0.0 or tw != 0.0:
        # Turbulence axes: u along the horizontal air-relative track, w down.
        chi = math.atan2(ve - we, vn - wn)
        cc, sc = math.cos(chi), math.sin(chi)
        wn += tu * cc - tv * sc
        we += tu * sc + tv * cc
        wd += tw
    wbx, wby, wbz = frames.mat_t_vec(c_b2n, wn, we, wd)
    ua, va, wa = u - wbx, v - wby, w - wbz
    v_air = math.sqrt(ua * ua + va * va + wa * wa)
    if v_air > 1e-9:
        alpha = math.atan2(wa, ua)
        beta = math.asin(max(-1.0, min(1.0, va / v_air)))
    else:
        alpha = 0.0
        beta = 0.0
    return T_K, p_pa, rho, a_mps, in_range, wn, we, wd, vn, ve, vd, ua, va, wa, v_air, alpha, beta


@inline_kernel
def engine_forces(x, ctrl, model, air, vel_air_b_mps, omega_b_radps, cg_b_m, qbar_pa, dx):
    """Engine and propeller (seed 4.1): writes the engine and fuel derivatives to ``dx``.

    ``air``: (T_K, p_pa, rho_kgpm3); the velocity relative to the air and the inertial
    body rates, body axes; the CG from the body reference point (m); the dynamic pressure
    (Pa). Returns (the :func:`sitl.physics.propulsion.propulsion_evaluate` tuple, forces
    (N) and moments (N m) about the CG, body axes; the slipstream factor qbar_induced /
    qbar). Without an engine: zeros and a factor of 1.
    """
    if model.eng_params.shape[0] == 0:
        for j in range(propulsion.N_ENGINE_CONT):
            dx[S.ENGINE + j] = 0.0
        for j in range(mass_mod.MAX_TANKS):
            dx[S.FUEL + j] = 0.0
        return _NO_ENGINE, 1.0
    t_k, p_pa, rho = air
    ep_ = model.eng_params
    mask = int(ep_[propulsion.EP_FEED_TANK_MASK])
    engine_controls = (
        ctrl[C.U_THROTTLE],
        ctrl[C.U_MIXTURE],
        ctrl[C.U_PROPELLER],
        ctrl[C.U_STARTER],
        ctrl[C.U_MAGNETOS],
        _fuel_available(x, mask),
    )
    po = propulsion.propulsion_evaluate(
        x[S.ENGINE : S.ENGINE + propulsion.N_ENGINE_CONT],
        x[S.ENGINE_MODE : S.ENGINE_MODE + propulsion.N_ENGINE_DISC],
        engine_controls,
        (rho, p_pa, _intake_t_k(t_k, ctrl)),
        vel_air_b_mps,
        omega_b_radps,
        cg_b_m,
        ep_,
        model.eng_tables,
    )
    slipstream = po[propulsion.PO_QBAR_INDUCED_PA] / qbar_pa if qbar_pa > 0.0 else 1.0
    dx[S.ENGINE + propulsion.EC_P_M_PA] = po[propulsion.PO_DPM_DT_PAPS]
    dx[S.ENGINE + propulsion.EC_OMEGA_RADPS] = po[propulsion.PO_DOMEGA_DT_RADPS2]
    dx[S.ENGINE + propulsion.EC_BLADE_RAD] = po[propulsion.PO_DBLADE_DT_RADPS]
    _burn(x, dx, mask, po[propulsion.PO_FUEL_FLOW_KGPS])
    return po, slipstream


@inline_kernel
def aero_forces(x, ctrl, model, env, flight, omega_i_b_radps, omega_b_radps, cg_b_m, dx, work):
    """Aerodynamic force and moment (seed 3): the polynomial / tabular build-up with its
    corrections (ground effect, Prandtl-Glauert) and the multipoint surfaces; writes the
    free-elevator and domain-hold derivatives to ``dx``.

    ``flight``: (ua, va, wa (m/s, body axes, relative to the air), airspeed (m/s), alpha,
    beta (rad), rho (kg/m^3), speed of sound (m/s), qbar (Pa), slipstream factor, height
    above the ground (m), bank angle (rad)); the inertial and Earth-relative body rates
    (rad/s); the CG (m, body axes from the reference point). Returns (STATUS_* bits, fx,
    fy, fz (N), mx, my, mz (N m) about the CG, body axes, and the elevator, aileron and
    rudder deflections (rad)). ``work`` (N_WORK,): scratch.
    """
    p = model.params
    ep = env.params
    ua, va, wa, v_air, alpha, beta, rho, a_mps, qbar, slipstream, h_agl, roll_angle = flight
    oix, oiy, oiz = omega_i_b_radps
    pr, qr, rr = omega_b_radps
    cgx, cgy, cgz = cg_b_m
    status = 0
    nv = aero.N_VARS
    var, rate_len, xt = work[:nv], work[nv : 2 * nv], work[2 * nv : 3 * nv]
    c = work[3 * nv : 3 * nv + aero.N_OUT]
    var[aero.VAR_SLIPSTREAM] = slipstream
    var[aero.VAR_GEAR] = x[S.GEAR_POS]
    var[aero.VAR_ALPHA] = alpha
    var[aero.VAR_BETA] = beta
    var[aero.VAR_MACH] = v_air / a_mps
    if p[VP_AERO_RATES_INERTIAL] == 1.0:
        var[aero.VAR_P], var[aero.VAR_Q], var[aero.VAR_R] = oix, oiy, oiz
    else:
        var[aero.VAR_P], var[aero.VAR_Q], var[aero.VAR_R] = pr, qr, rr
    var[aero.VAR_ALPHA_DOT] = x[S.ALPHA_DOT_RADPS]
    if p[VP_FREE_ELEVATOR] > 0.0:
        var[aero.VAR_ELEVATOR] = x[S.ELEVATOR_FREE]
    else:
        var[aero.VAR_ELEVATOR] = surface_rad(ctrl[C.U_PITCH] + ctrl[C.U_PITCH_TRIM], p, VP_ELEVATOR)
    var[aero.VAR_AILERON] = surface_rad(ctrl[C.U_ROLL] + ctrl[C.U_ROLL_TRIM], p, VP_AILERON)
    var[aero.VAR_RUDDER] = surface_rad(ctrl[C.U_YAW] + ctrl[C.U_YAW_TRIM], p, VP_RUDDER)
    var[aero.VAR_FLAP] = x[S.FLAP_RAD]
    var[aero.VAR_XI] = p[VP_B_M] / max(h_agl, p[VP_B_M] / XI_MAX)
    var[aero.VAR_H_OVER_B] = max(h_agl, 0.0) / p[VP_B_M]
    var[aero.VAR_PHI] = roll_angle
    k = p[VP_RATE_LENGTH_FACTOR]
    rate_len[:] = 0.0
    rate_len[aero.VAR_P] = k * p[VP_B_M]
    rate_len[aero.VAR_R] = k * p[VP_B_M]
    rate_len[aero.VAR_Q] = k * p[VP_C_M]
    rate_len[aero.VAR_ALPHA_DOT] = k * p[VP_C_M]
    policy = ep[environment.E_AERO_DOMAIN_POLICY]
    clamp = policy == environment.DOMAIN_CLAMP or policy == environment.DOMAIN_STOP
    outside = aero.check_domain(var, model.aero_domain, clamp)
    aero.coefficients(model, var, rate_len, rho, v_air, c, xt)
    _corrections(model, var, c)
    if outside >= 0:
        status |= S.STATUS_AERO_DOMAIN
        if policy == environment.DOMAIN_STOP:
            status |= S.STATUS_AERO_STOP
        elif policy == environment.DOMAIN_ZERO:
            c[:] = 0.0
        elif policy == environment.DOMAIN_HOLD:
            for j in range(aero.N_OUT):
                c[j] = qbar * x[S.AERO_HOLD + j]
    _free_elevator(x, ctrl, p, alpha, qbar * slipstream, dx)
    dx[S.AERO_OUTSIDE] = 1.0 if outside >= 0 else 0.0
    dx[S.AERO_DOMAIN_VAR] = float(outside)
    for j in range(aero.N_OUT):
        dx[S.AERO_HOLD + j] = c[j] / qbar if qbar > 0.0 else x[S.AERO_HOLD + j]
    s_m2, b_m, cbar_m = p[VP_S_M2], p[VP_B_M], p[VP_C_M]
    c_w2b = frames.dcm_wind_to_body(alpha, beta)
    fwx, fwy, fwz = frames.mat_vec(
        c_w2b, -c[aero.OUT_CD], c[aero.OUT_CY_WIND], -c[aero.OUT_CL_LIFT]
    )
    fx = s_m2 * (c[aero.OUT_CX] + fwx)
    fy = s_m2 * (c[aero.OUT_CY] + fwy)
    fz = s_m2 * (c[aero.OUT_CZ] + fwz)
    mx = s_m2 * b_m * c[aero.OUT_CL_ROLL]
    my = s_m2 * cbar_m * c[aero.OUT_CM]
    mz = s_m2 * b_m * c[aero.OUT_CN]
    arm_x = p[VP_AERO_REF_B_M] - cgx
    arm_y = p[VP_AERO_REF_B_M + 1] - cgy
    arm_z = p[VP_AERO_REF_B_M + 2] - cgz
    tx, ty, tz = frames.cross(arm_x, arm_y, arm_z, fx, fy, fz)
    mx += tx
    my += ty
    mz += tz
    if model.surfaces.shape[0] > 0:
        # Multipoint surfaces (seed 3.2): moments come about the body reference point.
        sfx, sfy, sfz, smx, smy, smz = multipoint.multipoint_forces(
            (ua, va, wa),
            (var[aero.VAR_P], var[aero.VAR_Q], var[aero.VAR_R]),
            rho,
            (
                var[aero.VAR_ELEVATOR],
                var[aero.VAR_AILERON],
                var[aero.VAR_RUDDER],
                var[aero.VAR_FLAP],
            ),
            x[S.ALPHA_DOT_RADPS],
            model.surfaces,
        )
        tx, ty, tz = frames.cross(-cgx, -cgy, -cgz, sfx, sfy, sfz)
        fx += sfx
        fy += sfy
        fz += sfz
        mx += smx + tx
        my += smy + ty
        mz += smz + tz
    surfaces = (var[aero.VAR_ELEVATOR], var[aero.VAR_AILERON], var[aero.VAR_RUDDER])
    return status, fx, fy, fz, mx, my, mz, surfaces


@inline_kernel
def gear_forces_at_cg(x, ctrl, model, env, pos_ned_m, c_b2n, vel_b_mps, omega_b_radps, cg_b_m):
    """Landing gear and other contact points (seed 4.2).

    The CG's local NED position (m), the body -> NED rotation, the body velocity (m/s)
    and Earth-relative rates (rad/s), the CG (m, body axes from the reference point).
    Returns (fx, fy, fz (N), mx, my, mz (N m) about the CG, body axes, the weight-on-
    wheels bits, the scrape bits); zeros while every contact is clear of the ground.
    """
    ep = env.params
    n_contacts = active_contacts(x, model.params)
    if n_contacts == 0 or gear.clear_of_ground(
        pos_ned_m, cg_b_m, ep[E_H0_M], env.ground[:n_contacts], model.contacts[:n_contacts]
    ):
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0
    gfx, gfy, gfz, gmx, gmy, gmz, wow, scrape, _bottom = gear.gear_forces(
        pos_ned_m,
        c_b2n,
        vel_b_mps,
        omega_b_radps,
        cg_b_m,
        ctrl[C.U_BRAKE_LEFT],
        ctrl[C.U_BRAKE_RIGHT],
        ctrl[C.U_PARKING_BRAKE],
        ctrl[C.U_YAW],
        ep[E_H0_M],
        env.ground[:n_contacts],
        model.contacts[:n_contacts],
        x[S.GEAR : S.GEAR + n_contacts * S.N_GEAR_STATE_PER_CONTACT],
        env.ground[:0, : gear.N_GEAR_OUT],
    )
    return gfx, gfy, gfz, gmx, gmy, gmz, wow, scrape


@inline_kernel
def rigid_body(
    x, env, mass_kg, inertia, force_b_n, moment_b_nm, c_b2p, gravity_p, earth_rate_b, dx
):
    """The rigid body (seed 2): writes d/dt of velocity, angular velocity, attitude and
    position to ``dx``.

    ``inertia``: (ixx, iyy, izz, ixy, ixz, iyz) about the CG (kg m^2); the total force
    (N) and moment about the CG (N m), body axes; the body -> P rotation; gravity plus
    the centrifugal term in P (m/s^2); the Earth's rate in body axes (rad/s, zero on a
    flat Earth). Returns (ax, ay, az (the specific force, body axes, m/s^2), dp, dq, dr
    (rad/s^2), STATUS_* bits).
    """
    ep = env.params
    round_earth = ep[E_EARTH] == EARTH_ROUND
    status = 0
    ixx, iyy, izz, ixy, ixz, iyz = inertia
    fx, fy, fz = force_b_n
    mx, my, mz = moment_b_nm
    gx, gy, gz = gravity_p
    ewx, ewy, ewz = earth_rate_b
    u, v, w = x[S.VEL], x[S.VEL + 1], x[S.VEL + 2]
    oix, oiy, oiz = x[S.OMEGA], x[S.OMEGA + 1], x[S.OMEGA + 2]
    pr, qr, rr = oix - ewx, oiy - ewy, oiz - ewz

    # Translational dynamics (body axes).
    gbx, gby, gbz = frames.mat_t_vec(c_b2p, gx, gy, gz)
    cx, cy, cz = frames.cross(oix + ewx, oiy + ewy, oiz + ewz, u, v, w)
    ax, ay, az = fx / mass_kg, fy / mass_kg, fz / mass_kg
    dx[S.VEL] = ax + gbx - cx
    dx[S.VEL + 1] = ay + gby - cy
    dx[S.VEL + 2] = az + gbz - cz

    # Rotational dynamics: J omega' = M - omega x (J omega).
    hx = ixx * oix - ixy * oiy - ixz * oiz
    hy = -ixy * oix + iyy * oiy - iyz * oiz
    hz = -ixz * oix - iyz * oiy + izz * oiz
    gyx, gyy, gyz = frames.cross(oix, oiy, oiz, hx, hy, hz)
    j_inv = _inverse_inertia(ixx, iyy, izz, ixy, ixz, iyz)
    dpx, dpy, dpz = frames.mat_vec(j_inv, mx - gyx, my - gyy, mz - gyz)
    dx[S.OMEGA] = dpx
    dx[S.OMEGA + 1] = dpy
    dx[S.OMEGA + 2] = dpz

    # Attitude kinematics.
    if ep[E_ATTITUDE] == environment.ATTITUDE_EULER:
        phi, theta = x[S.ATT], x[S.ATT + 1]
        ct = math.cos(theta)
        if abs(ct) < EULER_SINGULAR_COS:
            status |= S.STATUS_EULER_SINGULAR
            ct = EULER_SINGULAR_COS if ct >= 0.0 else -EULER_SINGULAR_COS
        sf, cf = math.sin(phi), math.cos(phi)
        tt = math.sin(theta) / ct
        dx[S.ATT] = pr + qr * sf * tt + rr * cf * tt
        dx[S.ATT + 1] = qr * cf - rr * sf
        dx[S.ATT + 2] = (qr * sf + rr * cf) / ct
        dx[S.ATT + 3] = 0.0
    else:
        dq = frames.quat_derivative(x[S.ATT], x[S.ATT + 1], x[S.ATT + 2], x[S.ATT + 3], pr, qr, rr)
        dx[S.ATT] = dq[0]
        dx[S.ATT + 1] = dq[1]
        dx[S.ATT + 2] = dq[2]
        dx[S.ATT + 3] = dq[3]

    # Position kinematics.
    vpx, vpy, vpz = frames.mat_vec(c_b2p, u, v, w)
    if round_earth and ep[E_POSITION] == POSITION_SPHERICAL:
        r_m, lat_gc = x[S.POS], x[S.POS + 2]
        vn_gc, ve_gc, vd_gc = geodesy.ecef_to_ned_vec(vpx, vpy, vpz, lat_gc, x[S.POS + 1])
        dx[S.POS] = -vd_gc
        dx[S.POS + 1] = ve_gc / (r_m * math.cos(lat_gc))
        dx[S.POS + 2] = vn_gc / r_m
    else:
        dx[S.POS] = vpx
        dx[S.POS + 1] = vpy
        dx[S.POS + 2] = vpz
    return ax, ay, az, dpx, dpy, dpz, status


@inline_kernel
def _stand_in_thrust(ctrl, p, cg_b_m):
    """The thrust stand-in of a vehicle without an engine model: throttle x
    VP_THRUST_MAX_N along body x at VP_THRUST_POINT_B_M. Returns (thrust (N), its moment
    about the CG (N m, body axes))."""
    thrust = p[VP_THRUST_MAX_N] * max(0.0, min(1.0, ctrl[C.U_THROTTLE]))
    if thrust == 0.0:
        return 0.0, 0.0, 0.0, 0.0
    tx, ty, tz = frames.cross(
        p[VP_THRUST_POINT_B_M] - cg_b_m[0],
        p[VP_THRUST_POINT_B_M + 1] - cg_b_m[1],
        p[VP_THRUST_POINT_B_M + 2] - cg_b_m[2],
        thrust,
        0.0,
        0.0,
    )
    return thrust, tx, ty, tz


N_WORK = 3 * aero.N_VARS + aero.N_OUT
"""Length of the scratch array one evaluation needs (:func:`evaluate_work`)."""


@entry_kernel
def evaluate(x, ctrl, model, env, dx, out):
    """:func:`evaluate_work` with scratch of its own, for callers from Python."""
    return evaluate_work(x, ctrl, model, env, dx, out, np.empty(N_WORK))


@kernel
def evaluate_work(x, ctrl, model, env, dx, out, work):
    """Derivatives of one vehicle's continuous state, and optionally its outputs.

    The composition of the models: :func:`kinematics`, :func:`air_data`, the force
    models (:func:`engine_forces`, :func:`aero_forces`, :func:`gear_forces_at_cg` and
    the thrust stand-in), each about the CG in body axes, then :func:`rigid_body`.

    x (NX,) state; ctrl (NU,) controls (``sitl.physics.controls``); dx (NX,) receives d/dt of the
    continuous block [0, N_CONT);
    out receives the ``O_*`` outputs when out.shape[0] >= N_OUT (pass an empty array
    to skip them); work (N_WORK,) scratch. Returns (status, airspeed_mps, h_msl_m,
    ua_mps, wa_mps): the ``STATUS_*`` bits raised by this evaluation, the airspeed, the
    altitude, and the air-relative body velocity components u_a and w_a it found.
    """
    p = model.params
    ep = env.params
    status = 0
    round_earth = ep[E_EARTH] == EARTH_ROUND
    mass, cgx, cgy, cgz, ixx, iyy, izz, ixy, ixz, iyz = mass_mod.mass_properties(
        p[VP_MASS_KG : VP_MASS_KG + 10],
        model.tanks,
        x[S.FUEL : S.FUEL + mass_mod.MAX_TANKS],
        ctrl[C.U_PAYLOAD_KG],
    )
    omega_e = ep[E_OMEGA_RADPS] if round_earth else 0.0

    (c_b2p, c_b2n, n_loc, e_loc, d_loc, h, lat, lon, rx, ry, rz, gx, gy, gz) = kinematics(x, env)

    (T_K, p_pa, rho, a_mps, in_range, wn, we, wd, vn, ve, vd, ua, va, wa, v_air, alpha, beta) = (
        air_data(x, env, c_b2n, n_loc, e_loc, h)
    )
    if not in_range:
        status |= S.STATUS_ATMOSPHERE_RANGE
    u, v, w = x[S.VEL], x[S.VEL + 1], x[S.VEL + 2]

    # Earth rate in body axes and body rates relative to P.
    oix, oiy, oiz = x[S.OMEGA], x[S.OMEGA + 1], x[S.OMEGA + 2]
    ewx, ewy, ewz = frames.mat_t_vec(c_b2p, 0.0, 0.0, omega_e)
    pr, qr, rr = oix - ewx, oiy - ewy, oiz - ewz
    cg = (cgx, cgy, cgz)

    # Force models, each about the CG in body axes.
    qbar = 0.5 * rho * v_air * v_air
    po, slipstream = engine_forces(
        x, ctrl, model, (T_K, p_pa, rho), (ua, va, wa), (oix, oiy, oiz), cg, qbar, dx
    )
    roll_angle, _pitch_angle, _yaw_angle = frames.dcm_to_euler(c_b2n)
    h_agl = h - ep[environment.E_GROUND_H_M]
    flight = (ua, va, wa, v_air, alpha, beta, rho, a_mps, qbar, slipstream, h_agl, roll_angle)
    a_status, afx, afy, afz, amx, amy, amz, surfaces = aero_forces(
        x, ctrl, model, env, flight, (oix, oiy, oiz), (pr, qr, rr), cg, dx, work
    )
    status |= a_status
    gfx, gfy, gfz, gmx, gmy, gmz, wow, scrape = gear_forces_at_cg(
        x, ctrl, model, env, (n_loc, e_loc, d_loc), c_b2n, (u, v, w), (pr, qr, rr), cg
    )
    if scrape != 0:
        status |= S.STATUS_SCRAPE
    dx[S.WOW] = float(wow)
    dx[S.SCRAPE] = float(scrape)
    thrust, tx, ty, tz = _stand_in_thrust(ctrl, p, cg)
    fx = afx + po[propulsion.PO_FX_N] + gfx + thrust
    fy = afy + po[propulsion.PO_FY_N] + gfy
    fz = afz + po[propulsion.PO_FZ_N] + gfz
    mx = amx + po[propulsion.PO_MX_NM] + gmx + tx
    my = amy + po[propulsion.PO_MY_NM] + gmy + ty
    mz = amz + po[propulsion.PO_MZ_NM] + gmz + tz

    ax, ay, az, dpx, dpy, dpz, rb_status = rigid_body(
        x,
        env,
        mass,
        (ixx, iyy, izz, ixy, ixz, iyz),
        (fx, fy, fz),
        (mx, my, mz),
        c_b2p,
        (gx, gy, gz),
        (ewx, ewy, ewz),
        dx,
    )
    status |= rb_status

    if out.shape[0] >= N_OUT:
        if round_earth:
            ex, ey, ez = rx, ry, rz
        else:
            ex, ey, ez = environment.flat_to_ecef(n_loc, e_loc, d_loc, ep)
            lat, lon, _h = geodesy.ecef_to_geodetic(ex, ey, ez, ep[E_A_M], ep[E_F])
        roll, pitch, yaw = frames.dcm_to_euler(c_b2n)
        out[O_LAT_DEG] = math.degrees(lat)
        out[O_LON_DEG] = math.degrees(lon)
        out[O_H_MSL_M] = h
        out[O_X_ECEF_M] = ex
        out[O_Y_ECEF_M] = ey
        out[O_Z_ECEF_M] = ez
        out[O_VN_MPS] = vn
        out[O_VE_MPS] = ve
        out[O_VD_MPS] = vd
        out[O_ROLL_DEG] = math.degrees(roll)
        out[O_PITCH_DEG] = math.degrees(pitch)
        out[O_YAW_DEG] = math.degrees(yaw)
        # Rates relative to the Earth include the local frame's transport rate only
        # through the attitude; p, q, r here are relative to the Earth-fixed frame.
        out[O_P_RADPS] = pr
        out[O_Q_RADPS] = qr
        out[O_R_RADPS] = rr
        out[O_P_I_RADPS] = oix
        out[O_Q_I_RADPS] = oiy
        out[O_R_I_RADPS] = oiz
        out[O_T_K] = T_K
        out[O_P_STATIC_PA] = p_pa
        out[O_RHO_KGPM3] = rho
        out[O_A_MPS] = a_mps
        out[O_AIRSPEED_MPS] = v_air
        out[O_ALPHA_DEG] = math.degrees(alpha)
        out[O_BETA_DEG] = math.degrees(beta)
        out[O_QBAR_PA] = 0.5 * rho * v_air * v_air
        out[O_MACH] = v_air / a_mps
        out[O_N_M] = n_loc
        out[O_E_M] = e_loc
        out[O_D_M] = d_loc
        out[O_WIND_N_MPS] = wn
        out[O_WIND_E_MPS] = we
        out[O_WIND_D_MPS] = wd
        out[O_FX_B_N] = afx
        out[O_FY_B_N] = afy
        out[O_FZ_B_N] = afz
        out[O_L_B_NM] = amx
        out[O_M_B_NM] = amy
        out[O_N_B_NM] = amz
        out[O_AX_B_MPS2] = ax
        out[O_AY_B_MPS2] = ay
        out[O_AZ_B_MPS2] = az
        out[O_ELEVATOR_DEG] = math.degrees(surfaces[0])
        out[O_AILERON_DEG] = math.degrees(surfaces[1])
        out[O_RUDDER_DEG] = math.degrees(surfaces[2])
        out[O_FLAP_DEG] = math.degrees(x[S.FLAP_RAD])
        out[O_THROTTLE] = ctrl[C.U_THROTTLE]
        out[O_RPM] = po[propulsion.PO_RPM]
        out[O_MANIFOLD_INHG] = po[propulsion.PO_MANIFOLD_PA] / INHG_PA
        out[O_THRUST_N] = po[propulsion.PO_THRUST_N] + thrust
        out[O_SHAFT_POWER_W] = po[propulsion.PO_SHAFT_POWER_W]
        out[O_FUEL_FLOW_KGPS] = po[propulsion.PO_FUEL_FLOW_KGPS]
        fuel = 0.0
        for i in range(mass_mod.MAX_TANKS):
            fuel += x[S.FUEL + i]
        out[O_FUEL_KG] = fuel
        out[O_MASS_KG] = mass
        out[O_ENGINE_MODE] = x[S.ENGINE_MODE]
        out[O_WOW] = float(wow)
        out[O_QBAR_INDUCED_PA] = slipstream * qbar
        out[O_PROP_FX_B_N] = po[propulsion.PO_FX_N] + thrust
        out[O_PROP_FY_B_N] = po[propulsion.PO_FY_N]
        out[O_PROP_FZ_B_N] = po[propulsion.PO_FZ_N]
        out[O_PROP_L_B_NM] = po[propulsion.PO_MX_NM] + tx
        out[O_PROP_M_B_NM] = po[propulsion.PO_MY_NM] + ty
        out[O_PROP_N_B_NM] = po[propulsion.PO_MZ_NM] + tz
        out[O_PDOT_RADPS2] = dpx
        out[O_QDOT_RADPS2] = dpy
        out[O_RDOT_RADPS2] = dpz
        out[O_ALPHA_DOT_RADPS] = x[S.ALPHA_DOT_RADPS]
    return status, v_air, h, ua, wa


@kernel
def _earth_relative_rates(x, env, c_b2p):
    omega_e = env.params[E_OMEGA_RADPS] if env.params[E_EARTH] == EARTH_ROUND else 0.0
    ewx, ewy, ewz = frames.mat_t_vec(c_b2p, 0.0, 0.0, omega_e)
    return x[S.OMEGA] - ewx, x[S.OMEGA + 1] - ewy, x[S.OMEGA + 2] - ewz


@kernel
def gear_update(x, ctrl, model, env):
    """Once per step, before the step's evaluations: advance the static-friction anchors
    of the ground contacts (``sitl.physics.gear.gear_state_step``) in x."""
    p = model.params
    n_contacts = active_contacts(x, p)
    if n_contacts == 0:
        return
    c_b2p, c_b2n, n_loc, e_loc, d_loc, _h, _la, _lo, _x, _y, _z, _gx, _gy, _gz = kinematics(x, env)
    _m, cgx, cgy, cgz, _a, _b, _c, _d, _e, _f = mass_mod.mass_properties(
        p[VP_MASS_KG : VP_MASS_KG + 10],
        model.tanks,
        x[S.FUEL : S.FUEL + mass_mod.MAX_TANKS],
        ctrl[C.U_PAYLOAD_KG],
    )
    if gear.clear_of_ground(
        (n_loc, e_loc, d_loc),
        (cgx, cgy, cgz),
        env.params[E_H0_M],
        env.ground[:n_contacts],
        model.contacts[:n_contacts],
    ):  # what gear_state_step does to contacts off the ground: clear their anchors
        for j in range(S.GEAR, S.GEAR + n_contacts * S.N_GEAR_STATE_PER_CONTACT):
            x[j] = 0.0
        return
    gear.gear_state_step(
        x[S.GEAR : S.GEAR + n_contacts * S.N_GEAR_STATE_PER_CONTACT],
        (n_loc, e_loc, d_loc),
        c_b2n,
        (x[S.VEL], x[S.VEL + 1], x[S.VEL + 2]),
        _earth_relative_rates(x, env, c_b2p),
        (cgx, cgy, cgz),
        ctrl[C.U_BRAKE_LEFT],
        ctrl[C.U_BRAKE_RIGHT],
        ctrl[C.U_PARKING_BRAKE],
        ctrl[C.U_YAW],
        env.params[E_H0_M],
        env.ground[:n_contacts],
        model.contacts[:n_contacts],
    )


@kernel
def _propeller_strike(x, ctrl, model, env, h_m):
    """:func:`systems_update`'s propeller strike: S.STATUS_PROP_STRIKE (and the engine
    set STRUCK in x) when the turning propeller's disc reaches the ground; else 0. The
    CG at h_m (m above sea level) far above the ground costs no more than a compare."""
    ep_ = model.eng_params
    mode_at = S.ENGINE_MODE + propulsion.ED_MODE
    if (
        model.contacts.shape[0] == 0
        or x[S.ENGINE + propulsion.EC_OMEGA_RADPS] <= 0.0
        or x[mode_at] == propulsion.MODE_STOPPED_STRUCK
        or int(x[S.STATUS]) & S.STATUS_SETTLING
    ):
        return 0
    p = model.params
    hub = ep_[propulsion.EP_THRUST_POINT_B_M : propulsion.EP_THRUST_POINT_B_M + 3]
    radius = 0.5 * ep_[propulsion.EP_DIAMETER_M]
    # Far above the ground (more than the hub's reach from the dry CG, bounded by the
    # sum of its components, plus a margin for the CG's travel and the ground's slope):
    # no strike, and no attitude or mass properties.
    reach = (
        abs(hub[0] - p[VP_CG_B_M]) + abs(hub[1] - p[VP_CG_B_M + 1]) + abs(hub[2] - p[VP_CG_B_M + 2])
    )
    if h_m - env.ground[0, gear.GR_H_MSL_M] > reach + radius + 10.0:
        return 0
    kin = kinematics(x, env)
    _m, cgx, cgy, cgz, _a, _b, _c, _d, _e, _f = mass_mod.mass_properties(
        p[VP_MASS_KG : VP_MASS_KG + 10],
        model.tanks,
        x[S.FUEL : S.FUEL + mass_mod.MAX_TANKS],
        ctrl[C.U_PAYLOAD_KG],
    )
    clearance = gear.disc_clearance_m(
        hub,
        ep_[propulsion.EP_THRUST_AXIS_B : propulsion.EP_THRUST_AXIS_B + 3],
        radius,
        (kin[2], kin[3], kin[4]),
        kin[1],
        (cgx, cgy, cgz),
        env.params[E_H0_M],
        env.ground,
        0,
    )
    if clearance >= 0.0:
        return 0
    x[mode_at] = propulsion.MODE_STOPPED_STRUCK
    return S.STATUS_PROP_STRIKE


@kernel
def systems_update(x, ctrl, model, env, dt):
    """Once per step, after it: the retractable gear moving toward its lever, empty tanks
    clamped at zero, a propeller strike, and the engine's discrete state machine
    (``sitl.physics.propulsion.engine_mode_step``), in x. Returns the status bits
    (``S.STATUS_PROP_STRIKE`` when the propeller struck the ground in this step).

    A propeller strike: the turning propeller's disc (its diameter about the hub, in
    the plane normal to the shaft) reaching the ground plane under the first contact
    (``gear.disc_clearance_m``) at the step's end stops the engine for good
    (``propulsion.MODE_STOPPED_STRUCK``, until a reset)."""
    rate = model.params[VP_GEAR_RATE_PER_S]
    if rate > 0.0:
        # A squat switch keeps the gear down while a wheel carries weight.
        target = 1.0 if ctrl[C.U_GEAR_DOWN] >= 0.5 or int(x[S.WOW]) != 0 else 0.0
        travel = rate * dt
        x[S.GEAR_POS] += max(-travel, min(travel, target - x[S.GEAR_POS]))
    for i in range(mass_mod.MAX_TANKS):
        x[S.FUEL + i] = max(0.0, x[S.FUEL + i])
    ep_ = model.eng_params
    if ep_.shape[0] == 0:
        return 0
    h = kinematics(x, env)[5]
    status = _propeller_strike(x, ctrl, model, env, h)
    T_K, p_pa, _rho, _a, _mu, _ok = environment.air(h, env.params)
    mask = int(ep_[propulsion.EP_FEED_TANK_MASK])
    fuel_ok = _fuel_available(x, mask)
    mode, qs, pm, om, blade = propulsion.engine_mode_step(
        x[S.ENGINE : S.ENGINE + propulsion.N_ENGINE_CONT],
        x[S.ENGINE_MODE : S.ENGINE_MODE + propulsion.N_ENGINE_DISC],
        ctrl[C.U_THROTTLE],
        ctrl[C.U_MIXTURE],
        ctrl[C.U_STARTER],
        ctrl[C.U_MAGNETOS],
        fuel_ok,
        p_pa,
        _intake_t_k(T_K, ctrl),
        dt,
        ep_,
        model.eng_tables,
    )
    x[S.ENGINE_MODE + propulsion.ED_MODE] = mode
    x[S.ENGINE_MODE + propulsion.ED_MANIFOLD_QS] = qs
    x[S.ENGINE + propulsion.EC_P_M_PA] = pm
    x[S.ENGINE + propulsion.EC_OMEGA_RADPS] = om
    x[S.ENGINE + propulsion.EC_BLADE_RAD] = blade
    return status
