"""Piston engine + propeller (sitl/physics/propulsion.py, seed 4.1) against its own equations,
the seed's misprints and JSBSim 1.3.3's c172p (IO-320, 75 in fixed-pitch propeller),
measured here with JSBSim itself.

Run with ``pytest -s tests/test_propulsion.py`` to see the comparison figures.
"""

import json
import math
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from conftest import jsbsim_model

from sitl.physics import propulsion as P
from sitl.physics.aero import tables as T
from sitl.runtime.config import ConfigError, Section

FT_M = 0.3048
LB_KG = 0.45359237
HP_W = 745.69987158227022
INHG_PA = 3386.38
SLUGFT3_KGPM3 = 515.3788183931961
PSF_PA = 47.88025898033584
LBF_N = 4.4482216152605
DT_S = 1.0 / 120.0

# The C172 section, as in /tmp/c172_engine.toml (generated from JSBSim's files).
C172_TOML = """
# Cessna 172P engine and propeller, from JSBSim 1.3.3 (aircraft/c172p/c172p.xml,
# engine/eng_io320.xml "IO320", engine/prop_75in2f.xml "Fixed-Pitch 75-inch Two-Blade
# Propeller"). [Brackets]: JSBSim's own units and values. Positions are body FRD metres
# about JSBSim's loaded CG at initialisation (the c172.toml body reference point).
[propulsion]
type = "piston_propeller"
feed_tanks = [0, 1]  # <feed>0</feed> <feed>1</feed>

[propulsion.engine]
displacement_m3 = 0.005243860479999999  # [320 in^3]
# Not in JSBSim (whose MAP is a 1 s first-order lag): an estimate for the IO-320's
# induction, 4 intake tubes of ~38 mm x 0.5 m (2.3 L) plus the sump (~1.2 L).
manifold_volume_m3 = 0.0035
rated_power_w = 119311.97945316324  # [maxhp 160]
rated_rpm = 2700.0  # [maxrpm]
idle_rpm = 550.0  # [idlerpm]
# JSBSim runs above 0.8 idle = 440 rpm and stops below; our engine also fires on the
# starter from 150 rpm (JSBSim's FMEP acts only while running, ours always, so a
# 440 rpm start threshold on the starter could not be reached).
start_rpm = 150.0
stall_rpm = 440.0
# Throttle: C_D (A_leak + A_max g). C_D assumed 0.8. The leak is calibrated so the
# steady eq. 65 gives JSBSim's minmp (10 inHg) at closed throttle, idle rpm (550), sea
# level ISA; A_max so that it gives JSBSim's full-throttle MAP at 2300 rpm, sea level
# (28.70 inHg; the file's maxmp 28.5 inHg at 2700 rpm then comes out as 28.27).
discharge_coefficient = 0.8
throttle_area_max_m2 = 0.001236298
throttle_area_leak_m2 = 3.4483203e-05
volumetric_efficiency = 0.85  # [FGPiston default]
residual_gas_correction = true  # [FGPiston doAirFlow, gamma 1.3]
compression_ratio = 8.5  # [FGPiston default]
stroke_m = 0.111125  # [4.375 in, FGPiston default]
fmep_static_pa = 46500.0  # [FMEPStatic]
fmep_per_piston_speed_pa_s_per_m = 18400.0  # [FMEPDynamic]
pumping_mep_factor = 0.85  # [PMEP = (MAP - p_amb) * volumetric efficiency]
# [StaticFriction_HP 1.5 hp] as a torque: 1118.5 W at 2400 rpm.
friction_torque_static_nm = 4.450568273449121
isfc_kg_per_j = 5.4069101141489874e-08  # [bsfc 0.32 lb/(hp h), used as ISFC]
single_magneto_power_factor = 0.9  # [sparkfaildrop 0.1]
fuel_air_ratio_full_rich_sl = 0.08843537414965986  # [1.3/14.7: phi = 1.3 mixture 101325/p_amb]
mixture_altitude_exponent = 1.0
fuel_air_ratio_lean_limit = 0.05  # where JSBSim's mixture efficiency reaches 0
fuel_air_ratio_best_power = 0.083  # inside JSBSim's ME = 1 plateau (0.07786 .. 0.08845)
fuel_air_ratio_rich_limit = 0.125
starter_torque_nm = 86.77234869320962  # [64 lbf ft]
starter_cutoff_rpm = 1100.0  # [2 idle]
manifold_model = "auto"
quasi_static_above_dt_over_tau = 0.5

# Fraction of A_max against throttle, fitted so that at 2300 rpm, sea level ISA, the
# steady eq. 65 reproduces JSBSim's MAP = p Ze / (Ze + Z_airbox + (1 - throttle)^2 Z_t)
# (Ze = 100 ft/s / mean piston speed, Z_airbox 0.151854, Z_t 29.6506); clipped at 0
# where JSBSim's closed-throttle MAP is below what the leak alone gives.
[propulsion.engine.throttle_area_fraction]
throttle = [
    0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35,
    0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75,
    0.8, 0.85, 0.9, 0.95, 1.0,
]
fraction = [
    0.0, 0.0, 0.0, 0.0, 0.00332057, 0.0119006, 0.0218824, 0.0335487,
    0.0472416, 0.0633687, 0.0824038, 0.104872, 0.131307, 0.162146, 0.19802, 0.244799,
    0.310538, 0.409115, 0.566963, 0.81354, 1.0,
]

# FGPiston's default Mixture_Efficiency_Correlation.
[propulsion.engine.mixture_efficiency]
fuel_air_ratio = [
    0.05, 0.05137, 0.05179, 0.0543, 0.05842, 0.06312, 0.06942, 0.07786,
    0.08845, 0.0927, 0.1012, 0.11455, 0.12158, 0.12435, 0.125,
]
efficiency = [
    0.0, 0.00862, 0.21552, 0.48276, 0.7069, 0.83621, 0.93103, 1.0,
    1.0, 0.98276, 0.93103, 0.72414, 0.4569, 0.23276, 0.0,
]

[propulsion.propeller]
diameter_m = 1.905  # [75 in]
polar_inertia_kgm2 = 2.2642159737134384  # [ixx 1.67 slug ft^2]
rotation_sense = 1  # [sense 1]: clockwise seen from the cockpit
# [location -37.7, 0, 26.6 in] about the loaded CG (42.117, -1.3404, 37.739 in).
thrust_point_m = [2.027352, 0.03404681, 0.2829398]
thrust_axis = [1.0, 0.0, 0.0]  # [orient 0, 0, 0]
p_factor_m_per_rad = 0.127  # [p_factor 5 (in per rad)]
pitch_control = "fixed"
blade_angle_deg = 22.0  # [minpitch = maxpitch = 22]

[propulsion.propeller.thrust_coefficient]  # [C_THRUST]
advance_ratio = [
    0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7,
    0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5,
    1.6, 1.7, 1.8, 1.9, 2.0, 2.1, 2.2, 2.3,
    5.0,
]
blade_angle_deg = [22.0]
values = [[
    0.073, 0.073, 0.072, 0.071, 0.069, 0.066, 0.062, 0.055,
    0.045, 0.034, 0.024, 0.013, -0.006, -0.013, -0.024, -0.034,
    -0.045, -0.055, -0.062, -0.066, -0.069, -0.071, -0.072, -0.073,
    -0.073,
]]

[propulsion.propeller.power_coefficient]  # [C_POWER]
advance_ratio = [
    0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7,
    0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5,
    1.6, 1.7, 1.8, 1.9, 2.0, 2.1, 2.2, 2.3,
    2.4, 5.0,
]
blade_angle_deg = [22.0]
values = [[
    0.066, 0.07, 0.07, 0.066, 0.06, 0.053, 0.0501, 0.0469,
    0.0426, 0.036, 0.0282, 0.0191, 0.0155, 0.0191, 0.0282, 0.036,
    0.0426, 0.0469, 0.0501, 0.0516, 0.0525, 0.0525, 0.0522, 0.0511,
    0.0504, 0.0493,
]]

[propulsion.propeller.thrust_mach_factor]  # [CT_MACH]
tip_mach = [0.85, 1.05]
factor = [1.0, 0.8]

[propulsion.propeller.power_mach_factor]  # [CP_MACH]
tip_mach = [0.85, 1.05, 2.0]
factor = [1.0, 1.8, 1.4]
"""


def load_section(data, name="c172_engine.toml"):
    return P.load_engine(Section(data, name).section("propulsion"))


@pytest.fixture(scope="module")
def c172():
    return load_section(tomllib.loads(C172_TOML))


def constant_speed_data():
    """The C172 data with a synthetic 3-blade-angle table and a governor: C_T, C_P at
    blade angle b are the 22 deg curves stretched in J by b/22 and scaled by (b/22) and
    (b/22)^1.5 (a stand-in: only the governor loop is under test)."""
    data = tomllib.loads(C172_TOML)
    pr = data["propulsion"]["propeller"]
    angles = [12.0, 22.0, 32.0]
    for key, expo in (("thrust_coefficient", 1.0), ("power_coefficient", 1.5)):
        tab = pr[key]
        j = np.array(tab["advance_ratio"])
        v0 = np.array(tab["values"][0])
        tab["blade_angle_deg"] = angles
        tab["values"] = [list(np.interp(j * 22.0 / b, j, v0) * (b / 22.0) ** expo) for b in angles]
    pr["pitch_control"] = "constant_speed"
    del pr["blade_angle_deg"]
    pr.update(
        blade_angle_min_deg=12.0,
        blade_angle_max_deg=32.0,
        governor_rpm_min=1800.0,
        governor_rpm_max=2700.0,
        governor_gain_degps_per_rpm=0.2,
        governor_rate_max_degps=10.0,
        governor_active_above_rpm=200.0,
    )
    return data


def air_isa(h_m):
    t = 288.15 - 0.0065 * h_m
    p = 101325.0 * (t / 288.15) ** 5.2559
    return {"rho_kgpm3": p / (P.R_AIR_JPKGK * t), "p_pa": p, "t_k": t}


SL = air_isa(0.0)

CONTROLS = {
    "throttle": 1.0,
    "mixture": 1.0,
    "propeller": 1.0,
    "starter": 0.0,
    "magnetos": 3.0,
    "fuel_available": 1.0,
}


def ev(
    params,
    tables,
    cont,
    disc,
    ctl,
    air,
    uvw=(0.0, 0.0, 0.0),
    pqr=(0.0, 0.0, 0.0),
    ref=(0.0, 0.0, 0.0),
):
    c = dict(CONTROLS, **ctl)
    return P.evaluate_named(
        np.asarray(cont, float),
        np.asarray(disc, float),
        c,
        air,
        {"uvw_mps": uvw, "pqr_radps": pqr, "ref_m": ref},
        params,
        tables,
    )


def simulate(params, tables, cont, disc, ctl, air, t_end_s, uvw=(0.0, 0.0, 0.0), dt=DT_S):
    """RK4 on the engine states with the mode machine after each step, as the integrator
    will run them. Returns (cont, disc, outputs at the end, rpm history)."""
    c = dict(CONTROLS, **ctl)
    cont = np.array(cont, float)
    disc = np.array(disc, float)
    names = ("throttle", "mixture", "propeller", "starter", "magnetos", "fuel_available")
    args = (
        tuple(float(c[k]) for k in names),
        (float(air["rho_kgpm3"]), float(air["p_pa"]), float(air["t_k"])),
        tuple(float(v) for v in uvw),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        params,
        tables,
    )

    def f(x):
        o = P.propulsion_evaluate(x, disc, *args)
        return np.array([o[P.PO_DPM_DT_PAPS], o[P.PO_DOMEGA_DT_RADPS2], o[P.PO_DBLADE_DT_RADPS]])

    rpm = []
    for _ in range(int(round(t_end_s / dt))):
        k1 = f(cont)
        k2 = f(cont + 0.5 * dt * k1)
        k3 = f(cont + 0.5 * dt * k2)
        k4 = f(cont + dt * k3)
        cont = cont + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        mode, qs, pm, om, bl = P.engine_mode_step(
            cont,
            disc,
            c["throttle"],
            c["mixture"],
            c["starter"],
            c["magnetos"],
            c["fuel_available"],
            air["p_pa"],
            air["t_k"],
            dt,
            params,
            tables,
        )
        disc[:] = (mode, qs)
        cont[:] = (pm, om, bl)
        rpm.append(om * P.RPM_PER_RADPS)
    out = ev(params, tables, cont, disc, ctl, air, uvw)
    return cont, disc, out, np.array(rpm)


def running_at(params, tables, rpm, p_m, blade=None):
    cont = np.array(
        [p_m, rpm / P.RPM_PER_RADPS, params[P.EP_BLADE_FIXED_RAD] if blade is None else blade]
    )
    return cont, np.array([float(P.MODE_RUNNING), 0.0])


# ------------------------------------------------------------------ throttle, eq. 66/67


def test_eq66_eq67_meet_at_the_critical_ratio_and_the_printed_eq67_does_not():
    g = P.GAMMA_AIR
    xc = P.CRITICAL_PRESSURE_RATIO
    assert xc == pytest.approx(0.528, abs=5e-4)  # the seed's rounded figure
    below = P.flow_function(xc * (1 - 1e-12))
    above = P.flow_function(xc * (1 + 1e-12))
    assert below == P.CHOKED_FLOW_FACTOR
    assert above == pytest.approx(below, rel=1e-9)
    # eq. 66 peaks at the critical ratio: the choked flow is its maximum.
    xs = np.linspace(xc, 1.0, 2001)
    assert max(P.flow_function(x) for x in xs) <= below * (1 + 1e-12)
    # the printed eq. 67, (2 gamma/(gamma+1))^(...), does not meet eq. 66
    printed = math.sqrt(g) * (2 * g / (g + 1)) ** ((g + 1) / (2 * (g - 1)))
    assert printed / below == pytest.approx((g) ** ((g + 1) / (2 * (g - 1))), rel=1e-12)
    assert printed / below > 2.7
    # the kernel's slope is the derivative of the flow function (finite differences)
    for x in (0.6, 0.8, 0.95, 0.999):
        h = 1e-7
        fd = (P.flow_function(x + h) - P.flow_function(x - h)) / (2 * h)
        assert P._flow_function_slope(x) == pytest.approx(fd, rel=1e-5)


def test_eq66_with_pressure_is_in_kg_per_s():
    """Near p_m = p the flow is incompressible: m = C_D A sqrt(2 rho dp), kg/s, with
    rho = p/(R T). Eq. 66 with p matches it; with the printed rho it would be off by
    rho/p ~ 1e-5 (and not in kg/s)."""
    cda, p, t = 1e-3, 101325.0, 288.15
    rho = p / (P.R_AIR_JPKGK * t)
    for x in (0.999, 0.9999):
        dp = p * (1 - x)
        m = P.throttle_mass_flow_kgps(cda, p, x * p, t)
        bernoulli = cda * math.sqrt(2 * rho * dp)
        assert m == pytest.approx(bernoulli, rel=2e-3)
        printed = m * rho / p
        assert printed / bernoulli < 1e-4
    # linear in upstream pressure at a fixed ratio (mass flow, not volume flow)
    assert P.throttle_mass_flow_kgps(cda, 2 * p, p, t) == pytest.approx(
        2 * P.throttle_mass_flow_kgps(cda, p, 0.5 * p, t), rel=1e-14
    )
    # the slope (for the time constant and the Newton solve) is the derivative
    for pm in (0.3 * p, 0.7 * p, 0.97 * p, 1.05 * p, 1.3 * p):
        h = 1e-4 * p
        fd = (
            P.throttle_mass_flow_kgps(cda, p, pm + h, t)
            - P.throttle_mass_flow_kgps(cda, p, pm - h, t)
        ) / (2 * h)
        assert P.throttle_mass_flow_slope(cda, p, pm, t) == pytest.approx(fd, rel=1e-5, abs=1e-15)
    # reverse flow out of an over-pressured manifold: same law, other sign
    assert P.throttle_mass_flow_kgps(cda, p, 1.2 * p, t) == pytest.approx(
        -P.throttle_mass_flow_kgps(cda, 1.2 * p, p, t), rel=1e-14
    )


# ---------------------------------------------------------------------- manifold, eq. 65


@pytest.mark.parametrize("throttle", [0.0, 0.3, 0.72, 1.0])
@pytest.mark.parametrize("rpm", [700.0, 2300.0])
def test_quasi_static_manifold_is_the_steady_state_of_eq65(c172, throttle, rpm):
    params, tables = c172
    omega = rpm / P.RPM_PER_RADPS
    p, t = SL["p_pa"], SL["t_k"]
    qs = P.manifold_pressure_quasi_static_pa(p, t, omega, throttle, params, tables)
    pm = p  # start at ambient, integrate eq. 65 (RK4) at fixed shaft speed
    tau = P.manifold_time_constant_s(qs, p, t, omega, throttle, params, tables)
    dt = min(tau, 0.02) / 50.0
    for _ in range(int(40 * max(tau, 0.02) / dt)):
        k1 = P.manifold_pressure_dot_paps(pm, p, t, omega, throttle, params, tables)
        k2 = P.manifold_pressure_dot_paps(pm + 0.5 * dt * k1, p, t, omega, throttle, params, tables)
        k3 = P.manifold_pressure_dot_paps(pm + 0.5 * dt * k2, p, t, omega, throttle, params, tables)
        k4 = P.manifold_pressure_dot_paps(pm + dt * k3, p, t, omega, throttle, params, tables)
        pm += dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert pm == pytest.approx(qs, rel=1e-9)
    assert abs(P.manifold_pressure_dot_paps(qs, p, t, omega, throttle, params, tables)) < 1e-6


def test_closing_the_throttle_drops_manifold_pressure_with_the_documented_time_constant(c172):
    """Full throttle -> closed at 2300 rpm (shaft speed held): the 63.2 % time of the
    drop equals 2 V_m / (eta_v a V_d N), a = dp_e/dp_m, the choked eq. 65 constant."""
    params, tables = c172
    rpm = 2300.0
    omega = rpm / P.RPM_PER_RADPS
    p, t = SL["p_pa"], SL["t_k"]
    p0 = P.manifold_pressure_quasi_static_pa(p, t, omega, 1.0, params, tables)
    p1 = P.manifold_pressure_quasi_static_pa(p, t, omega, 0.0, params, tables)
    assert p1 < P.CRITICAL_PRESSURE_RATIO * p  # closed: choked
    g = P.GAMMA_RESIDUAL
    cr = params[P.EP_COMPRESSION_RATIO]
    a = (g - 1) / g + cr / (g * (cr - 1))
    tau = (
        2
        * params[P.EP_MANIFOLD_VOLUME_M3]
        / (params[P.EP_VOLUMETRIC_EFF] * a * params[P.EP_DISPLACEMENT_M3] * rpm / 60)
    )
    assert P.manifold_time_constant_s(p1, p, t, omega, 0.0, params, tables) == pytest.approx(
        tau, rel=1e-12
    )
    dt = tau / 2000
    pm, time = p0, 0.0
    target = p0 - (1 - math.exp(-1)) * (p0 - p1)
    while pm > target:
        prev = pm
        k1 = P.manifold_pressure_dot_paps(pm, p, t, omega, 0.0, params, tables)
        k2 = P.manifold_pressure_dot_paps(pm + 0.5 * dt * k1, p, t, omega, 0.0, params, tables)
        k3 = P.manifold_pressure_dot_paps(pm + 0.5 * dt * k2, p, t, omega, 0.0, params, tables)
        k4 = P.manifold_pressure_dot_paps(pm + dt * k3, p, t, omega, 0.0, params, tables)
        pm += dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        time += dt
    t63 = time - dt * (target - pm) / (prev - pm)
    print(
        f"\nthrottle close at 2300 rpm: {p0 / INHG_PA:.2f} -> {p1 / INHG_PA:.2f} inHg, "
        f"t63 {t63 * 1e3:.2f} ms, formula {tau * 1e3:.2f} ms"
    )
    assert t63 == pytest.approx(tau, rel=0.03)


def test_auto_manifold_model_switches_on_dt_over_tau(c172):
    params, tables = c172
    p, t = SL["p_pa"], SL["t_k"]
    omega = 2300 / P.RPM_PER_RADPS
    pm = P.manifold_pressure_quasi_static_pa(p, t, omega, 0.0, params, tables)
    tau = P.manifold_time_constant_s(pm, p, t, omega, 0.0, params, tables)
    frac = params[P.EP_QS_DT_OVER_TAU]
    use = P.manifold_use_quasi_static
    assert not use(pm, p, t, omega, 0.0, 0.99 * frac * tau, params, tables)
    assert use(pm, p, t, omega, 0.0, 1.01 * frac * tau, params, tables)
    forced = params.copy()
    forced[P.EP_MANIFOLD_MODEL] = P.MANIFOLD_DYNAMIC
    assert not use(pm, p, t, omega, 0.0, 10 * tau, forced, tables)
    forced[P.EP_MANIFOLD_MODEL] = P.MANIFOLD_QUASI_STATIC
    assert use(pm, p, t, omega, 0.0, 1e-9, forced, tables)


def test_c172_throttle_calibration_reproduces_jsbsim_minmp_and_maxmp(c172):
    params, tables = c172
    p, t = SL["p_pa"], SL["t_k"]
    idle = P.manifold_pressure_quasi_static_pa(p, t, 550 / P.RPM_PER_RADPS, 0.0, params, tables)
    full = P.manifold_pressure_quasi_static_pa(p, t, 2700 / P.RPM_PER_RADPS, 1.0, params, tables)
    print(
        f"\nclosed 550 rpm {idle / INHG_PA:.3f} inHg (minmp 10), "
        f"full 2700 rpm {full / INHG_PA:.3f} inHg (maxmp 28.5)"
    )
    assert idle / INHG_PA == pytest.approx(10.0, abs=0.01)
    assert full / INHG_PA == pytest.approx(28.5, rel=0.02)


# -------------------------------------------------------------------- JSBSim reference


def _jsbsim_air(fdm):
    return {
        "rho_kgpm3": fdm["atmosphere/rho-slugs_ft3"] * SLUGFT3_KGPM3,
        "p_pa": fdm["atmosphere/P-psf"] * PSF_PA,
        "t_k": fdm["atmosphere/T-R"] * 5.0 / 9.0,
    }


@pytest.fixture(scope="module")
def jsbsim_static():
    """JSBSim's c172p on the runway (sea level, brakes on), engine running, full throttle
    and mixture, after 12 s."""
    fdm = jsbsim_model("c172p")
    fdm["ic/h-agl-ft"] = 4.7
    fdm["ic/terrain-elevation-ft"] = 0.0
    fdm["ic/u-fps"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["fcs/throttle-cmd-norm"] = 1.0
    fdm["fcs/mixture-cmd-norm"] = 1.0
    for b in ("left", "right", "center"):
        fdm[f"fcs/{b}-brake-cmd-norm"] = 1.0
    for _ in range(12 * 120):
        fdm.run()
    assert abs(fdm["velocities/u-aero-fps"]) < 0.01
    return {
        "rpm": fdm["propulsion/engine/engine-rpm"],
        "power_w": fdm["propulsion/engine/power-hp"] * HP_W,
        "map_pa": fdm["propulsion/engine/map-inhg"] * INHG_PA,
        "thrust_n": fdm["propulsion/engine/thrust-lbs"] * LBF_N,
        "fuel_kgps": fdm["propulsion/engine/fuel-flow-rate-pps"] * LB_KG,
        "air": _jsbsim_air(fdm),
    }


@pytest.fixture(scope="module")
def jsbsim_cruise():
    """JSBSim's c172p trimmed level at 100 KCAS, 4000 ft (the extract's procedure)."""
    fdm = jsbsim_model("c172p")
    fdm["ic/h-sl-ft"] = 4000.0
    fdm["ic/vc-kts"] = 100.0
    fdm["ic/gamma-deg"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["simulation/do_simple_trim"] = 1
    return {
        "throttle": fdm["fcs/throttle-cmd-norm"],
        "mixture": fdm["fcs/mixture-cmd-norm"],
        "u_mps": fdm["velocities/u-aero-fps"] * FT_M,
        "rpm": fdm["propulsion/engine/engine-rpm"],
        "power_w": fdm["propulsion/engine/power-hp"] * HP_W,
        "map_pa": fdm["propulsion/engine/map-inhg"] * INHG_PA,
        "thrust_n": fdm["propulsion/engine/thrust-lbs"] * LBF_N,
        "fuel_kgps": fdm["propulsion/engine/fuel-flow-rate-pps"] * LB_KG,
        "fuel_gph": fdm["propulsion/engine/fuel-flow-rate-gph"],
        "vi_mps": fdm["propulsion/engine/prop-induced-velocity_fps"] * FT_M,
        "qbar_induced_pa": fdm["aero/function/qbar-induced-psf"] * PSF_PA,
        "torque_nm": fdm["propulsion/engine/propeller-torque-ftlb"] * LBF_N * FT_M,
        "air": _jsbsim_air(fdm),
    }


def test_static_runup_matches_jsbsim(c172, jsbsim_static):
    """Sea level, zero airspeed, full throttle and mixture: RPM and shaft power within
    10 % of JSBSim's c172p, from a time simulation (RK4 at 120 Hz with the mode machine
    and the automatic manifold model) started at twice idle."""
    params, tables = c172
    js = jsbsim_static
    air = js["air"]
    cont, disc = P.initial_engine_state(params, tables, air["p_pa"], air["t_k"], running=True)
    cont, disc, out, rpm = simulate(params, tables, cont, disc, {"throttle": 1.0}, air, 20.0)
    assert int(disc[P.ED_MODE]) == P.MODE_RUNNING
    assert np.ptp(rpm[-120:]) < 0.01  # settled
    steady = P.steady_state(
        params, tables, 1.0, 1.0, air["rho_kgpm3"], air["p_pa"], air["t_k"], 0.0
    )
    print(
        f"\nstatic SL   ours: {out['rpm']:.1f} rpm, {out['shaft_power_w'] / HP_W:.2f} hp, "
        f"MAP {out['manifold_pa'] / INHG_PA:.3f} inHg, thrust {out['thrust_n']:.1f} N, "
        f"fuel {out['fuel_flow_kgps'] * 1e3:.3f} g/s\n"
        f"          JSBSim: {js['rpm']:.1f} rpm, {js['power_w'] / HP_W:.2f} hp, "
        f"MAP {js['map_pa'] / INHG_PA:.3f} inHg, thrust {js['thrust_n']:.1f} N, "
        f"fuel {js['fuel_kgps'] * 1e3:.3f} g/s"
    )
    assert out["rpm"] == pytest.approx(steady["rpm"], rel=1e-4)
    assert out["rpm"] == pytest.approx(js["rpm"], rel=0.10)
    assert out["shaft_power_w"] == pytest.approx(js["power_w"], rel=0.10)


def test_cruise_fuel_flow_matches_jsbsim(c172, jsbsim_cruise):
    """JSBSim's 100 KCAS, 4000 ft trim (throttle 0.72, full rich): at the same throttle,
    mixture, airspeed and air our engine + propeller settle to a fuel flow within 15 %
    of JSBSim's; RPM, power, torque reaction and slipstream are printed and checked
    loosely (10 %)."""
    params, tables = c172
    js = jsbsim_cruise
    air = js["air"]
    r = P.steady_state(
        params,
        tables,
        js["throttle"],
        js["mixture"],
        air["rho_kgpm3"],
        air["p_pa"],
        air["t_k"],
        js["u_mps"],
    )
    print(
        f"\n100 KCAS ours: {r['rpm']:.1f} rpm, {r['shaft_power_w'] / HP_W:.2f} hp, "
        f"MAP {r['manifold_pa'] / INHG_PA:.3f} inHg, thrust {r['thrust_n']:.1f} N, "
        f"fuel {r['fuel_flow_kgps'] * 1e3:.4f} g/s, v_i {r['induced_velocity_mps']:.3f} m/s, "
        f"qbar_i {r['qbar_induced_pa']:.1f} Pa, torque {r['shaft_torque_nm']:.1f} N m\n"
        f"       JSBSim: {js['rpm']:.1f} rpm, {js['power_w'] / HP_W:.2f} hp, "
        f"MAP {js['map_pa'] / INHG_PA:.3f} inHg, thrust {js['thrust_n']:.1f} N, "
        f"fuel {js['fuel_kgps'] * 1e3:.4f} g/s ({js['fuel_gph']:.3f} gph), "
        f"v_i {js['vi_mps']:.3f} m/s, qbar_i {js['qbar_induced_pa']:.1f} Pa, "
        f"torque {js['torque_nm']:.1f} N m"
    )
    assert js["fuel_gph"] == pytest.approx(6.375, rel=0.01)  # the extract's figure
    assert r["fuel_flow_kgps"] == pytest.approx(js["fuel_kgps"], rel=0.15)
    assert r["rpm"] == pytest.approx(js["rpm"], rel=0.10)
    assert r["shaft_power_w"] == pytest.approx(js["power_w"], rel=0.10)
    assert r["thrust_n"] == pytest.approx(js["thrust_n"], rel=0.10)
    assert r["induced_velocity_mps"] == pytest.approx(js["vi_mps"], rel=0.10)
    assert r["qbar_induced_pa"] == pytest.approx(js["qbar_induced_pa"], rel=0.05)
    # JSBSim reports the reaction as -sense * torque (sense +1): a left roll
    assert js["torque_nm"] < 0
    assert -r["shaft_torque_nm"] == pytest.approx(js["torque_nm"], rel=0.10)


# ------------------------------------------------------------------ engine state machine


def _cruise(params, tables):
    air = air_isa(4000 * FT_M)
    r = P.steady_state(params, tables, 0.72, 1.0, air["rho_kgpm3"], air["p_pa"], air["t_k"], 54.6)
    cont, disc = running_at(params, tables, r["rpm"], r["manifold_pa"])
    return air, cont, disc


def test_fuel_air_ratio_follows_the_altitude_exponent(c172):
    """(F/A) = mixture (F/A)_sl (p0 / p)^n: for n = 1 without a power, the same bits as
    the power; any other n through the power."""
    params, _tables = c172
    p = params.copy()
    for n in (1.0, 0.6, 0.0):
        p[P.EP_MIXTURE_ALT_EXPONENT] = n
        for p_amb in (101325.0, 79495.2, 54019.9, 26436.3, 1.0e5 + 1.0 / 3.0):
            got = P.fuel_air_ratio(0.8, p_amb, p)
            want = 0.8 * p[P.EP_FA_FULL_RICH_SL] * (P.P0_PA / p_amb) ** n
            assert got == want, (n, p_amb, got, want)


def test_mixture_cutoff_stops_the_engine(c172):
    params, tables = c172
    air, cont, disc = _cruise(params, tables)
    uvw = (54.6, 0.0, 0.0)
    before = ev(params, tables, cont, disc, {"throttle": 0.72}, air, uvw)
    assert before["fuel_flow_kgps"] > 0 and abs(before["domega_dt_radps2"]) < 1e-6
    mode = P.engine_mode_step(
        cont, disc, 0.72, 0.0, 0.0, 3.0, 1.0, air["p_pa"], air["t_k"], DT_S, params, tables
    )[0]
    assert int(mode) == P.MODE_STOPPED_MIXTURE
    cont, disc, out, rpm = simulate(
        params, tables, cont, disc, {"throttle": 0.72, "mixture": 0.0}, air, 20.0, uvw
    )
    assert int(disc[P.ED_MODE]) == P.MODE_STOPPED_MIXTURE
    assert out["fuel_flow_kgps"] == 0.0 and out["shaft_power_w"] <= 0.0
    assert rpm[-1] < 0.5 * rpm[0]
    assert np.all(np.diff(rpm) <= 1e-9)  # winds down, never picks up


@pytest.mark.parametrize(
    "h_ft, mixture",
    [(0.0, 0.3), (25000.0, 1.0)],
    ids=["too lean at sea level", "full rich at 25000 ft is too rich"],
)
def test_mixture_outside_the_limits_stops_the_engine(c172, h_ft, mixture):
    params, tables = c172
    air = air_isa(h_ft * FT_M)
    fa = P.fuel_air_ratio(mixture, air["p_pa"], params)
    assert not params[P.EP_FA_LEAN_LIMIT] < fa < params[P.EP_FA_RICH_LIMIT]
    cont, disc = running_at(params, tables, 2300.0, 0.8 * air["p_pa"])
    out = ev(params, tables, cont, disc, {"mixture": mixture}, air)
    assert out["fuel_flow_kgps"] == 0.0
    mode = P.engine_mode_step(
        cont, disc, 1.0, mixture, 0.0, 3.0, 1.0, air["p_pa"], air["t_k"], DT_S, params, tables
    )[0]
    assert int(mode) == P.MODE_STOPPED_MIXTURE


def test_empty_tank_starves_the_engine_and_a_windmill_restarts_it(c172):
    params, tables = c172
    air, cont, disc = _cruise(params, tables)
    uvw = (54.6, 0.0, 0.0)
    dry = ev(params, tables, cont, disc, {"throttle": 0.72, "fuel_available": 0.0}, air, uvw)
    assert dry["fuel_flow_kgps"] == 0.0 and dry["shaft_power_w"] < 0.0
    assert dry["domega_dt_radps2"] < 0.0
    cont, disc, out, rpm = simulate(
        params, tables, cont, disc, {"throttle": 0.72, "fuel_available": 0.0}, air, 0.5, uvw
    )
    assert int(disc[P.ED_MODE]) == P.MODE_STOPPED_STARVED
    assert rpm[-1] < rpm[0]
    # fuel back while the propeller still turns above the stall speed: it runs again
    assert rpm[-1] > params[P.EP_STALL_OMEGA_RADPS] * P.RPM_PER_RADPS
    cont, disc, out, rpm = simulate(params, tables, cont, disc, {"throttle": 0.72}, air, 10.0, uvw)
    assert int(disc[P.ED_MODE]) == P.MODE_RUNNING and out["fuel_flow_kgps"] > 0


def test_magnetos_off_stops_and_starter_restarts(c172):
    """Magnetos off: OFF; the shaft winds down to rest. Starter on with the magnetos:
    CRANKING, then RUNNING; released, the engine idles."""
    params, tables = c172
    cont, disc = running_at(params, tables, 1200.0, 0.5 * SL["p_pa"])
    cont, disc, out, rpm = simulate(
        params, tables, cont, disc, {"throttle": 0.1, "magnetos": 0.0}, SL, 10.0
    )
    assert int(disc[P.ED_MODE]) == P.MODE_OFF and out["rpm"] < 1.0
    cont, disc, out, rpm = simulate(
        params, tables, cont, disc, {"throttle": 0.1, "starter": 1.0}, SL, 0.1
    )
    assert int(disc[P.ED_MODE]) == P.MODE_CRANKING
    cont, disc, out, rpm = simulate(
        params, tables, cont, disc, {"throttle": 0.1, "starter": 1.0}, SL, 3.0
    )
    assert int(disc[P.ED_MODE]) == P.MODE_RUNNING
    cont, disc, out, rpm = simulate(params, tables, cont, disc, {"throttle": 0.1}, SL, 15.0)
    print(
        f"\nidle at throttle 0.1, sea level: {out['rpm']:.0f} rpm, "
        f"MAP {out['manifold_pa'] / INHG_PA:.2f} inHg"
    )
    assert int(disc[P.ED_MODE]) == P.MODE_RUNNING
    assert 500.0 < out["rpm"] < 1500.0


# ------------------------------------------------------------- forces, moments, signs


@pytest.mark.parametrize("sense", [1.0, -1.0])
def test_torque_reaction_has_the_rotation_sense_and_equals_power_over_omega(c172, sense):
    """Static steady state, moments about the hub, no rates, no airspeed (no P-factor,
    no gyroscopic term): the only moment is the reaction, -sense Q_shaft about the
    shaft, = -sense P_shaft / omega = -sense P_prop / omega (steady). Seed eq. 74's net
    torque I N' would be 0 here."""
    params, tables = c172
    params = params.copy()
    params[P.EP_SENSE] = sense
    r = P.steady_state(params, tables, 1.0, 1.0, SL["rho_kgpm3"], SL["p_pa"], SL["t_k"], 0.0)
    cont, disc = running_at(params, tables, r["rpm"], r["manifold_pa"])
    cont[P.EC_P_M_PA] = r["manifold_pa"]
    disc[P.ED_MANIFOLD_QS] = 1.0
    hub = tuple(params[P.EP_THRUST_POINT_B_M : P.EP_THRUST_POINT_B_M + 3])
    o = ev(params, tables, cont, disc, {}, SL, ref=hub)
    omega = o["rpm"] / P.RPM_PER_RADPS
    assert abs(o["domega_dt_radps2"]) < 1e-6
    assert np.sign(o["mx_nm"]) == -sense
    assert o["mx_nm"] == pytest.approx(-sense * o["shaft_power_w"] / omega, rel=1e-12)
    assert o["mx_nm"] == pytest.approx(-sense * o["prop_torque_nm"], rel=1e-6)
    assert o["my_nm"] == 0.0 and o["mz_nm"] == 0.0
    assert o["fx_n"] == pytest.approx(o["thrust_n"]) and o["thrust_n"] > 0


def test_thrust_below_the_cg_pitches_nose_up_by_t_times_zp_minus_zc(c172):
    """Seed eq. 75 corrected: M = T (z_p - z_c)."""
    params, tables = c172
    cont, disc = running_at(params, tables, 2400.0, 0.9 * SL["p_pa"])
    hub = params[P.EP_THRUST_POINT_B_M : P.EP_THRUST_POINT_B_M + 3]
    assert hub[2] > 0  # the C172's thrust line is below its CG
    cg = (0.0, hub[1], 0.0)  # same y, so only the pitch arm remains besides the reaction
    o = ev(params, tables, cont, disc, {}, SL, ref=cg)
    assert o["my_nm"] == pytest.approx(o["thrust_n"] * (hub[2] - cg[2]), rel=1e-12)
    assert o["my_nm"] > 0


def test_gyroscopic_moment_clockwise_prop_pitch_up_yaws_right(c172):
    """-omega_b x H with H = sense I omega along x: pitching up (q > 0) with a clockwise
    propeller yaws the nose right by I omega q (and pitching down yaws it left)."""
    params, tables = c172
    cont, disc = running_at(params, tables, 2400.0, 0.9 * SL["p_pa"])
    hub = tuple(params[P.EP_THRUST_POINT_B_M : P.EP_THRUST_POINT_B_M + 3])
    q = 0.5
    # about the hub and with the hub at rest in the air: no thrust arm, no P-factor
    o0 = ev(params, tables, cont, disc, {}, SL, ref=hub)
    o1 = ev(params, tables, cont, disc, {}, SL, pqr=(0.0, q, 0.0), ref=hub)
    h = params[P.EP_INERTIA_KGM2] * 2400.0 / P.RPM_PER_RADPS
    assert o1["mz_nm"] - o0["mz_nm"] == pytest.approx(q * h, rel=1e-12)
    assert o1["mz_nm"] > 0 and o1["mx_nm"] == o0["mx_nm"]
    o2 = ev(params, tables, cont, disc, {}, SL, pqr=(0.0, -q, 0.0), ref=hub)
    assert o2["mz_nm"] < 0


def test_p_factor_at_positive_alpha_yaws_a_clockwise_prop_left(c172):
    params, tables = c172
    cont, disc = running_at(params, tables, 2400.0, 0.9 * SL["p_pa"])
    hub = tuple(params[P.EP_THRUST_POINT_B_M : P.EP_THRUST_POINT_B_M + 3])
    u, alpha = 40.0, math.radians(10.0)
    uvw = (u, 0.0, u * math.tan(alpha))
    o = ev(params, tables, cont, disc, {}, SL, uvw=uvw, ref=hub)
    assert o["mz_nm"] < 0.0
    # JSBSim's shift: sense * k * angle, angle = atan2(w, u + v_i), to the right (+y)
    angle = math.atan2(uvw[2], u + o["induced_velocity_mps"])
    shift = params[P.EP_PFACTOR_M_PER_RAD] * angle
    assert o["mz_nm"] == pytest.approx(-shift * o["thrust_n"], rel=1e-9)
    flipped = params.copy()
    flipped[P.EP_SENSE] = -1.0
    assert ev(flipped, tables, cont, disc, {}, SL, uvw=uvw, ref=hub)["mz_nm"] > 0.0


def test_shaft_speed_derivative_is_eq72_corrected(c172):
    """omega' = (Q_shaft - Q_prop)/I, i.e. d(I omega^2/2)/dt = P_shaft - P_prop; in rev/s
    N' = P_e / ((2 pi)^2 I N): the printed eq. 72 (no (2 pi)^2) is 39.5 times too fast."""
    params, tables = c172
    cont, disc = running_at(params, tables, 1800.0, 0.95 * SL["p_pa"])
    o = ev(params, tables, cont, disc, {}, SL)
    omega = 1800.0 / P.RPM_PER_RADPS
    p_excess = o["shaft_power_w"] - o["prop_torque_nm"] * omega
    inertia = params[P.EP_INERTIA_KGM2]
    assert o["domega_dt_radps2"] * inertia * omega == pytest.approx(p_excess, rel=1e-12)
    n = omega / (2 * math.pi)
    n_dot = o["domega_dt_radps2"] / (2 * math.pi)
    assert n_dot == pytest.approx(p_excess / ((2 * math.pi) ** 2 * inertia * n), rel=1e-12)


def test_stopped_shaft_stays_at_rest_without_dividing_by_zero(c172):
    params, tables = c172
    cont = np.array([SL["p_pa"], 0.0, params[P.EP_BLADE_FIXED_RAD]])
    disc = np.array([float(P.MODE_OFF), 1.0])
    o = ev(params, tables, cont, disc, {}, SL, uvw=(50.0, 0.0, 0.0))
    assert all(math.isfinite(v) for v in o.values())
    assert o["domega_dt_radps2"] == 0.0 and o["thrust_n"] == 0.0
    assert o["qbar_induced_pa"] == pytest.approx(0.5 * SL["rho_kgpm3"] * 50.0**2)


def test_static_induced_velocity_is_momentum_theory(c172):
    params, tables = c172
    r = P.steady_state(params, tables, 1.0, 1.0, SL["rho_kgpm3"], SL["p_pa"], SL["t_k"], 0.0)
    area = math.pi * params[P.EP_DIAMETER_M] ** 2 / 4
    vi = math.sqrt(r["thrust_n"] / (2 * SL["rho_kgpm3"] * area))
    assert r["induced_velocity_mps"] == pytest.approx(vi, rel=1e-12)
    assert r["qbar_induced_pa"] == pytest.approx(0.5 * SL["rho_kgpm3"] * (2 * vi) ** 2)


def test_constant_speed_governor_holds_the_commanded_rpm():
    params, tables = load_section(constant_speed_data())
    cmd = 1800.0 + 0.5 * (2700.0 - 1800.0)
    cont, disc = P.initial_engine_state(params, tables, SL["p_pa"], SL["t_k"], running=True)
    results = []
    for throttle in (1.0, 0.8):
        cont, disc, out, rpm = simulate(
            params, tables, cont, disc, {"throttle": throttle, "propeller": 0.5}, SL, 30.0
        )
        results.append((out["rpm"], math.degrees(cont[P.EC_BLADE_RAD])))
        assert out["rpm"] == pytest.approx(cmd, rel=0.005)
        assert np.ptp(rpm[-240:]) < 1.0
    print(f"\ngovernor at {cmd:.0f} rpm: (rpm, blade deg) at throttle 1.0, 0.8: {results}")
    assert results[0][1] > results[1][1]  # less power, finer pitch


# --------------------------------------------------------------------------- loading


def test_c172_example_loads(c172):
    params, tables = c172
    assert params.shape == (P.N_EP,)
    assert params[P.EP_SENSE] == 1.0
    assert params[P.EP_FEED_TANK_MASK] == 3.0
    assert params[P.EP_TAB_CT_MACH] >= 0 and params[P.EP_TAB_CP_MACH] >= 0
    np.testing.assert_allclose(params[P.EP_PROP_Y_AXIS_B : P.EP_PROP_Y_AXIS_B + 3], [0, 1, 0])
    np.testing.assert_allclose(params[P.EP_PROP_Z_AXIS_B : P.EP_PROP_Z_AXIS_B + 3], [0, 0, 1])
    # the tables read back as JSBSim's
    assert T.packed2(tables, int(params[P.EP_TAB_CT]), 0.75, 0.0) == pytest.approx(0.050)
    assert T.packed2(tables, int(params[P.EP_TAB_CP]), 9.0, 0.0) == pytest.approx(0.0493)
    assert T.packed1(tables, int(params[P.EP_TAB_MIXTURE_EFF]), 0.08) == 1.0


def _bad(path_key, value):
    data = tomllib.loads(C172_TOML)
    node = data["propulsion"]
    *parents, key = path_key.split(".")
    for k in parents:
        node = node[k]
    if value is None:
        del node[key]
    else:
        node[key] = value
    return data


@pytest.mark.parametrize(
    "path_key, value, fragment",
    [
        ("engine.displacement_m3", -0.005, "must be > 0.0"),
        ("engine.displacement_m3", None, "missing required key"),
        ("engine.manifold_volume_m3", 0.0, "must be > 0.0"),
        ("engine.stall_rpm", 600.0, "must be below idle_rpm"),
        ("engine.fuel_air_ratio_best_power", 0.2, "must lie between"),
        ("engine.isfc_kg_per_j", 0.32, "must be <="),
        ("engine.rated_power_w", 1000.0, "check the units"),
        ("engine.manifold_model", "fast", "expected one of"),
        ("engine.displacement_cc", 5244.0, "unknown key"),
        ("propeller.rotation_sense", 2, "must be +1"),
        ("propeller.thrust_axis", [0.0, 0.0, 0.0], "zero vector"),
        ("propeller.thrust_axis", [0.0, 0.0, 1.0], "within 60 deg"),
        ("propeller.thrust_coefficient.advance_ratio", [0.0, 0.2, 0.1], "strictly increasing"),
        ("propeller.pitch_control", "constant_speed", "at least two blade angles"),
    ],
)
def test_bad_engine_data_fail_naming_file_key_and_value(path_key, value, fragment):
    with pytest.raises(ConfigError) as err:
        load_section(_bad(path_key, value), "bad_engine.toml")
    msg = str(err.value)
    assert msg.startswith("bad_engine.toml: ")
    assert fragment in msg
    if path_key.endswith("displacement_m3") and value is not None:
        assert "propulsion.engine.displacement_m3 = -0.005" in msg


# ------------------------------------------------------------- compiled vs interpreted

_CASES_SCRIPT = r"""
import json, sys, tomllib
import numpy as np
sys.path.insert(0, sys.argv[1])
from sitl.physics import propulsion as P
from sitl.physics.aero import tables as T
from sitl.runtime.config import Section
src = json.loads(sys.argv[2])
out = []
for name, text in (("fixed", src["fixed"]), ("cs", src["cs"])):
    params, tables = P.load_engine(Section(json.loads(text), name).section("propulsion"))
    for case in src["cases"]:
        cont = np.array(case["cont"]); disc = np.array(case["disc"])
        group = [tuple(float(v) for v in case[k]) for k in ("ctl", "air", "uvw", "pqr", "ref")]
        r = P.propulsion_evaluate(cont, disc, *group, params, tables)
        m = P.engine_mode_step(cont, disc, case["ctl"][0], case["ctl"][1], case["ctl"][3],
                               case["ctl"][4], case["ctl"][5], case["air"][1], case["air"][2],
                               case["dt"], params, tables)
        t = P.manifold_time_constant_s(cont[0], case["air"][1], case["air"][2], cont[1],
                                       case["ctl"][0], params, tables)
        out.append([float(v) for v in (*r, *m, t)])
print(json.dumps(out))
"""


def _cases():
    rng = np.random.default_rng(3)
    cases = []
    for i in range(40):
        air = air_isa(float(rng.uniform(0, 4000)))
        cases.append(
            {
                "cont": [
                    float(rng.uniform(0.2, 1.1)) * air["p_pa"],
                    float(rng.uniform(0, 300)),
                    math.radians(float(rng.uniform(12, 32))),
                ],
                "disc": [float(i % 5), float(i % 2)],
                "ctl": [
                    float(rng.uniform(0, 1)),
                    float(rng.uniform(0, 1)),
                    float(rng.uniform(0, 1)),
                    float(i % 3 == 0),
                    float(i % 4),
                    float(i % 7 != 0),
                ],
                "air": [air["rho_kgpm3"], air["p_pa"], air["t_k"]],
                "uvw": [float(v) for v in rng.uniform(-10, 70, 3)],
                "pqr": [float(v) for v in rng.uniform(-1, 1, 3)],
                "ref": [float(v) for v in rng.uniform(-0.5, 0.5, 3)],
                "dt": float(rng.choice([0.001, 0.01, 0.05])),
            }
        )
    return cases


def test_compiled_equals_interpreted():
    """NUMBA_DISABLE_JIT=1 in a subprocess runs the same kernels in Python: every output
    of propulsion_evaluate, engine_mode_step and the time constant agree to 1e-12."""
    src = {
        "fixed": json.dumps(tomllib.loads(C172_TOML)),
        "cs": json.dumps(constant_speed_data()),
        "cases": _cases(),
    }
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run(
        [sys.executable, "-c", _CASES_SCRIPT, root, json.dumps(src)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    interpreted = np.array(json.loads(proc.stdout))
    compiled = []
    for name, data in (("fixed", tomllib.loads(C172_TOML)), ("cs", constant_speed_data())):
        params, tables = load_section(data, name)
        for case in src["cases"]:
            cont = np.array(case["cont"])
            disc = np.array(case["disc"])
            group = [tuple(float(v) for v in case[k]) for k in ("ctl", "air", "uvw", "pqr", "ref")]
            r = P.propulsion_evaluate(cont, disc, *group, params, tables)
            c = case["ctl"]
            m = P.engine_mode_step(
                cont,
                disc,
                c[0],
                c[1],
                c[3],
                c[4],
                c[5],
                case["air"][1],
                case["air"][2],
                case["dt"],
                params,
                tables,
            )
            t = P.manifold_time_constant_s(
                cont[0], case["air"][1], case["air"][2], cont[1], c[0], params, tables
            )
            compiled.append([float(v) for v in (*r, *m, t)])
    compiled = np.array(compiled)
    assert compiled.shape == interpreted.shape == (80, P.N_PO + 6)
    assert np.all(np.isfinite(compiled))
    # the cases cover every mode and both manifold models, running and not
    assert len({int(c["disc"][0]) for c in src["cases"]}) == 5
    np.testing.assert_allclose(interpreted, compiled, rtol=1e-12, atol=1e-12)
