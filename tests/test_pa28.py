"""Piper PA-28-180 (vehicles/pa28.toml, a tabular model) against JSBSim's pa28.

- the file loads, with its tables, its [initial] trim condition and its domain;
- trim at 90 KCAS / 4000 ft and 10 s hands-off flight staying near the trim;
- trim alpha at 80 KCAS / 4000 ft within 0.15 deg of JSBSim's pa28, and the thrust
  within 2 %, measured here with JSBSim itself (JSBSim's pa28 trims at 80 KCAS but not
  at 100 or 120 with its default 700 rpm governor set-point);
- the roll-mode half-time near 90 KCAS within 20 % of the seed paper's 0.13 s for a
  Cherokee 180;
- the tables are really used: changing a table's values changes the force or moment,
  and the ground-effect tables give JSBSim's kCLge product near the ground;
- mass properties with the tank full, the parked attitude, and the IO-360 with its
  constant-speed propeller (static run-ups, full power on the fine stop, 80 KCAS on the
  coarse stop) against JSBSim's pa28; trim at the governed speed or on a stop.

Run with ``pytest -s tests/test_pa28.py`` to see the figures.
"""

import math

import numpy as np
import pytest
from conftest import jsbsim_model, jsbsim_trim

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, integrators, mass
from sitl.physics import propulsion as P
from sitl.physics import state as S
from sitl.physics.aero import polynomial as aero
from sitl.physics.aero import tables
from sitl.runtime import trim, vehicle_file

FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
LBF_N = 4.4482216152605
LB_KG = 0.45359237
SLUG_FT2 = 1.3558179483314003
HP_W = 745.6998715822702
INHG_PA = 3386.389
ALT_FT = 4000.0
DT_S = 1.0 / 120.0
SEED_ROLL_HALF_TIME_S = 0.13  # seed paper: roll-mode half-time of a Cherokee 180


@pytest.fixture(scope="module")
def pa28():
    return vehicle_file.load("pa28")


def our_trim(vehicle, kcas, alt_ft=ALT_FT, env=None):
    env = environment.standard_env() if env is None else env
    h_m = alt_ft * FT_M
    _T, p_pa, rho, *_ = environment.air(h_m, env.params)
    v_tas = trim.tas_from_cas(kcas * KT_MPS, p_pa, rho)
    return trim.trim(vehicle.model, env, v_tas, h_m), env


def forces(model, env, x, u):
    """Body force (N) and moment (N m) about the CG at (x, u), as one 6-vector."""
    _dx, out = trim._evaluate(x, u, model, env)
    return out[D.O_FX_B_N : D.O_N_B_NM + 1].copy()


# ------------------------------------------------------------------------- tests
def test_loads(pa28):
    m = pa28.model
    assert pa28.name == "Piper PA-28-180"
    assert pa28.initial == vehicle_file.InitialTrim(kcas=90.0, alt_ft=4000.0)
    assert m.params[D.VP_MASS_KG] == pytest.approx(1830.0 * 0.45359237)  # without fuel
    # Every JSBSim table: CLwbh, CLDf (and their ground-effect increments), CLadot, CLq,
    # CDDf, CDi, CmDf, plus |elevator| and |beta| as tables.
    assert m.tab_meta.shape[0] == 11
    assert m.tab_terms.shape[0] == 11
    factors = {aero.VAR_ALPHA_DOT, aero.VAR_Q}
    assert factors <= set(int(v) for v in m.tab_terms[:, 1])
    assert m.aero_domain[aero.VAR_ALPHA] == pytest.approx([-0.175, 0.349])
    assert m.aero_domain[aero.VAR_BETA] == pytest.approx(np.radians([-20.0, 20.0]))
    assert m.aero_domain[aero.VAR_MACH] == pytest.approx([0.0, 0.3])
    # Controls as JSBSim's FCS (gain 0.01745 rad per "degree").
    assert math.degrees(m.params[D.VP_ELEVATOR]) == pytest.approx(23 * 0.01745 * 180 / math.pi)
    assert math.degrees(m.params[D.VP_ELEVATOR + 1]) == pytest.approx(27.99472, abs=1e-5)
    assert math.degrees(m.params[D.VP_AILERON]) == pytest.approx(14.99717, abs=1e-5)
    assert math.degrees(m.params[D.VP_AILERON + 1]) == pytest.approx(29.99434, abs=1e-5)
    assert math.degrees(m.params[D.VP_RUDDER]) == pytest.approx(26.99491, abs=1e-5)


def test_mass_properties_with_the_tank_full_are_jsbsims(pa28):
    fdm = jsbsim_model("pa28")
    fdm.run_ic()
    m = pa28.model
    total = mass.mass_properties(
        m.params[D.VP_MASS_KG : D.VP_MASS_KG + 10], m.tanks, m.tanks[:, mass.T_INITIAL_KG], 0.0
    )
    assert total[0] == pytest.approx(fdm["inertia/weight-lbs"] * LB_KG, rel=1e-9)
    assert np.allclose(total[1:4], 0.0, atol=1e-9)  # the body reference point
    names = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
    ours = dict(zip(names, total[4:], strict=True))
    for k in names:
        assert ours[k] == pytest.approx(fdm[f"inertia/{k}-slugs_ft2"] * SLUG_FT2, abs=1e-6), k


def test_trim_and_hands_off_10_s(pa28):
    t, env = our_trim(pa28, pa28.initial.kcas, pa28.initial.alt_ft)
    assert t.residual < 1e-9
    _dx, out0 = trim._evaluate(t.x, t.u, pa28.model, env)
    xs, us = t.x[None, :].copy(), t.u[None, :].copy()
    dx_prev = np.zeros_like(xs)
    method = integrators.METHODS["ab2"]
    n = round(10.0 / DT_S)
    dh, dv, dpsi = np.empty(n), np.empty(n), np.empty(n)
    out = np.empty((1, D.N_OUT))
    for k in range(n):
        status = integrators.advance(xs, us, dx_prev, pa28.model, env, DT_S, 1, method, 1)
        assert status == 0, S.status_text(status)
        integrators.outputs(xs, us, pa28.model, env, out)
        dh[k] = (out[0, D.O_H_MSL_M] - out0[D.O_H_MSL_M]) / FT_M
        dv[k] = (out[0, D.O_AIRSPEED_MPS] - out0[D.O_AIRSPEED_MPS]) / KT_MPS
        dpsi[k] = (out[0, D.O_YAW_DEG] - out0[D.O_YAW_DEG] + 180.0) % 360.0 - 180.0
    print(
        f"\npa28 trim {pa28.initial.kcas:.0f} KCAS {pa28.initial.alt_ft:.0f} ft: alpha "
        f"{math.degrees(t.alpha_rad):+.3f} deg, elevator {out0[D.O_ELEVATOR_DEG]:+.3f} deg, "
        f"throttle {t.u[C.U_THROTTLE]:.4f}; hands-off 10 s: max |dh| "
        f"{np.max(np.abs(dh)):.3g} ft, max |dV| {np.max(np.abs(dv)):.3g} kt, max |dpsi| "
        f"{np.max(np.abs(dpsi)):.3g} deg"
    )
    assert np.all(np.isfinite(xs))
    assert out[0, D.O_N_M] == pytest.approx(10.0 * t.v_tas_mps, abs=0.5)
    assert np.max(np.abs(dh)) < 1.0
    assert np.max(np.abs(dv)) < 0.1
    assert np.max(np.abs(dpsi)) < 0.2


def test_trim_alpha_matches_jsbsim_80_kcas(pa28):
    kcas = 80.0
    t, env = our_trim(pa28, kcas)
    assert t.residual < 1e-9
    _dx, out = trim._evaluate(t.x, t.u, pa28.model, env)
    fdm = jsbsim_trim("pa28", kcas, ALT_FT)
    assert abs(fdm["velocities/vc-kts"] - kcas) < 1e-6, "JSBSim did not trim at the speed"
    assert fdm["inertia/weight-lbs"] == pytest.approx(1980.0)
    j_alpha = fdm["aero/alpha-deg"]
    j_elev = fdm["fcs/elevator-pos-deg"]
    j_thrust = fdm["propulsion/engine/thrust-lbs"] * LBF_N
    alpha = math.degrees(t.alpha_rad)
    thrust = out[D.O_THRUST_N]
    print(
        f"\npa28 {kcas:.0f} KCAS {ALT_FT:.0f} ft: alpha ours {alpha:+.4f} JSBSim "
        f"{j_alpha:+.4f} deg (diff {alpha - j_alpha:+.4f}); elevator ours "
        f"{out[D.O_ELEVATOR_DEG]:+.3f} JSBSim {j_elev:+.3f} deg; thrust ours {thrust:.0f} N "
        f"at {out[D.O_RPM]:.0f} rpm, JSBSim {j_thrust:.0f} N at "
        f"{fdm['propulsion/engine/engine-rpm']:.0f} rpm"
    )
    assert abs(alpha - j_alpha) < 0.15  # measured 0.03 deg
    assert thrust == pytest.approx(j_thrust, rel=0.02)


def test_roll_mode_half_time(pa28):
    t, _env = our_trim(pa28, 90.0)
    roll = {m.name: m for m in t.modes}["roll"]
    half = math.log(2.0) * roll.time_constant_s
    print(
        f"\npa28 roll mode at 90 KCAS: time constant {roll.time_constant_s:.4f} s, half-time "
        f"{half:.4f} s (seed paper, Cherokee 180: {SEED_ROLL_HALF_TIME_S} s; "
        f"{half / SEED_ROLL_HALF_TIME_S - 1.0:+.1%})"
    )
    assert abs(half / SEED_ROLL_HALF_TIME_S - 1.0) < 0.20


def _with_table_offset(model, i_table, delta):
    """A copy of ``model`` with ``delta`` added to every value of table ``i_table``."""
    val = model.tab_val.copy()
    off = model.tab_meta[i_table, tables.META_VAL_OFF]
    size = model.tab_meta[i_table, tables.META_SIZE]
    val[off : off + size] += delta
    return model._replace(tab_val=val)


def test_tables_are_used(pa28):
    """Adding 0.01 to any table's values changes the force or moment; CLwbh by exactly
    0.01 qbar S of lift."""
    t, env = our_trim(pa28, 90.0)
    x = t.x.copy()
    x[S.OMEGA + 1] = 0.1  # q, for CLq
    x[S.ALPHA_DOT_RADPS] = 0.1  # for CLadot
    model = pa28.model
    base = forces(model, env, x, t.u)
    _dx, out = trim._evaluate(x, t.u, model, env)
    qbar_s = out[D.O_QBAR_PA] * model.params[D.VP_S_M2]
    n_tab = model.tab_meta.shape[0]
    for i in range(n_tab):
        changed = forces(_with_table_offset(model, i, 0.01), env, x, t.u)
        assert np.max(np.abs(changed - base)) > 1e-3 * qbar_s * 0.01, f"table {i} unused"
    # Table 0 is CLwbh(alpha): lift = fx sin(alpha) - fz cos(alpha) (beta = 0 here).
    a = t.alpha_rad
    d = forces(_with_table_offset(model, 0, 0.01), env, x, t.u) - base
    d_lift = d[0] * math.sin(a) - d[2] * math.cos(a)
    assert d_lift == pytest.approx(0.01 * qbar_s, rel=1e-9)


def test_ground_effect_is_jsbsim_kclge(pa28):
    """At h = 0.3 b above ground JSBSim's kCLge is 1.046: the lift of CLwbh(alpha) and
    CLDf(flap) grows by 4.6 % of theirs, nothing else changes."""
    t, env = our_trim(pa28, 90.0)
    model = pa28.model
    b = model.params[D.VP_B_M]
    ground = env.params[environment.E_GROUND_H_M]
    a = t.alpha_rad
    u = t.u.copy()
    u[C.U_THROTTLE] = 0.0  # aerodynamic force only
    cl_alpha = np.interp(
        a,
        [-0.175, -0.14, -0.105, -0.07, -0.035, 0.0, 0.035, 0.07, 0.105, 0.14, 0.175],
        [-0.439, -0.248, -0.063, 0.126, 0.321, 0.522, 0.729, 0.941, 1.155, 1.366, 1.544],
    )

    def lift(h_agl):
        x = t.x.copy()
        x[S.POS + 2] = env.params[environment.E_H0_M] - (ground + h_agl)
        f = forces(model, env, x, u)
        _dx, out = trim._evaluate(x, u, model, env)
        return f[0] * math.sin(a) - f[2] * math.cos(a), out[D.O_QBAR_PA]

    high, qbar_high = lift(2.0 * b)
    low, qbar_low = lift(0.3 * b)
    s = model.params[D.VP_S_M2]
    # Same speed; the density differs a little with height: compare coefficients.
    cl_high, cl_low = high / (qbar_high * s), low / (qbar_low * s)
    print(f"\npa28 C_L at h = 2 b: {cl_high:.5f}, at h = 0.3 b: {cl_low:.5f} (flaps up)")
    assert cl_low - cl_high == pytest.approx(0.046 * cl_alpha, rel=1e-6)


def test_parked_on_its_gear_as_jsbsim():
    """The PA-28 on JSBSim's nine contacts, parked with the brakes on and the engine off:
    attitude and CG height as JSBSim's pa28 parked the same way (both settled for 20 s)."""
    from sitl.runtime import scenario
    from sitl.runtime.sim import Simulation

    fdm = jsbsim_model("pa28")
    fdm.set_dt(1.0 / 120.0)
    fdm["ic/h-agl-ft"] = 4.5
    fdm["ic/vc-kts"] = 0.0
    fdm["ic/theta-deg"] = 3.0
    fdm.run_ic()
    fdm["fcs/left-brake-cmd-norm"] = fdm["fcs/right-brake-cmd-norm"] = 1.0
    for _ in range(120 * 20):
        fdm.run()
    # Engine off as JSBSim's (not started): idle thrust and torque would move the attitude.
    sc = scenario.load(
        "default", vehicle="pa28", start="runway", overrides={"vehicle.initial.engine": "off"}
    )
    sim = Simulation(sc)
    sim.step(120 * 20)
    out = sim.outputs()[0][1][0]
    h_agl_m = out[D.O_H_MSL_M] - sim.env.params[environment.E_GROUND_H_M]
    print(
        f"parked: pitch {out[D.O_PITCH_DEG]:.4f} deg (JSBSim {fdm['attitude/theta-deg']:.4f}), "
        f"roll {out[D.O_ROLL_DEG]:.4f} ({fdm['attitude/phi-deg']:.4f}), CG height "
        f"{h_agl_m:.4f} m ({fdm['position/h-agl-ft'] * 0.3048:.4f})"
    )
    assert abs(out[D.O_PITCH_DEG] - fdm["attitude/theta-deg"]) < 0.05
    assert abs(out[D.O_ROLL_DEG] - fdm["attitude/phi-deg"]) < 0.01
    assert abs(h_agl_m - fdm["position/h-agl-ft"] * 0.3048) < 0.005
    assert np.linalg.norm(out[[D.O_VN_MPS, D.O_VE_MPS, D.O_VD_MPS]]) < 1e-3


# --------------------------------------------------------------- engine and propeller


def _ours(r):
    """The engine figures compared with JSBSim's, from a propulsion.steady_state result."""
    return {
        "rpm": r["rpm"],
        "map_inhg": r["manifold_pa"] / INHG_PA,
        "power_w": r["shaft_power_w"],
        "thrust_n": r["thrust_n"],
        "fuel_kgps": r["fuel_flow_kgps"],
    }


def _jsbsims(fdm):
    """The same figures of JSBSim's engine and propeller, SI."""
    return {
        "rpm": fdm["propulsion/engine/engine-rpm"],
        "blade_deg": fdm["propulsion/engine/blade-angle"],
        "map_inhg": fdm["propulsion/engine/map-inhg"],
        "power_w": fdm["propulsion/engine/power-hp"] * HP_W,
        "thrust_n": fdm["propulsion/engine/thrust-lbs"] * LBF_N,
        "fuel_kgps": fdm["propulsion/engine/fuel-flow-rate-pps"] * LB_KG,
    }


def _within(title, ours, js, rel):
    """Print each figure against JSBSim's and assert it within ``rel``."""
    print(f"\n{title}:")
    for k, v in ours.items():
        print(f"  {k:10s} ours {v:10.4f}  JSBSim {js[k]:10.4f}  ({v / js[k] - 1.0:+.2%})")
    for k, v in ours.items():
        assert v == pytest.approx(js[k], rel=rel), k


def _jsbsim_static(lever, ground_h_m):
    """JSBSim's pa28 on its brakes on ground ``ground_h_m`` above sea level (ISA), full
    throttle and mixture, the propeller lever [fcs/advance-cmd-norm] at ``lever``, after
    20 s."""
    fdm = jsbsim_model("pa28")
    fdm["ic/h-agl-ft"] = 5.0
    fdm["ic/terrain-elevation-ft"] = ground_h_m / FT_M
    fdm["ic/u-fps"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["fcs/throttle-cmd-norm"] = 1.0
    fdm["fcs/mixture-cmd-norm"] = 1.0
    fdm["fcs/advance-cmd-norm"] = lever
    for b in ("left", "right", "center"):
        fdm[f"fcs/{b}-brake-cmd-norm"] = 1.0
    for _ in range(20 * 120):
        fdm.run()
    assert abs(fdm["velocities/u-aero-fps"]) < 0.01
    return _jsbsims(fdm)


@pytest.mark.parametrize("lever", [0.75, 0.5])
def test_static_runup_matches_jsbsim(lever):
    """The whole simulation (engine, governor, gear, brakes) on the default scenario's
    airfield (378 m) on the parking brake, full throttle, for 20 s: RPM, blade angle,
    manifold pressure, power, thrust and fuel flow within 2 % of JSBSim's pa28, both
    governed (2200 and 1700 rpm). (At lever 1 the thrust, 3.4 kN, is at the limit of
    both models' brakes: JSBSim's hold it, ours let go; the next test compares the
    engine there.)"""
    from sitl.runtime import scenario
    from sitl.runtime.sim import Simulation

    sc = scenario.load("default", vehicle="pa28", start="runway")
    sim = Simulation(sc)
    js = _jsbsim_static(lever, float(sim.env.params[environment.E_GROUND_H_M]))
    fleet = sim.fleets[0]
    fleet.u[0, C.U_THROTTLE] = 1.0
    fleet.u[0, C.U_PROPELLER] = lever
    sim.step(20 * 120)
    out = sim.outputs()[0][1][0]
    ours = {
        "rpm": out[D.O_RPM],
        "blade_deg": math.degrees(fleet.x[0, S.ENGINE + P.EC_BLADE_RAD]),
        "map_inhg": out[D.O_MANIFOLD_INHG],
        "power_w": out[D.O_SHAFT_POWER_W],
        "thrust_n": out[D.O_THRUST_N],
        "fuel_kgps": out[D.O_FUEL_FLOW_KGPS],
    }
    assert np.linalg.norm(out[[D.O_VN_MPS, D.O_VE_MPS]]) < 0.01  # held by the brakes
    _within(f"pa28 static run-up, lever {lever}", ours, js, 0.02)


def test_static_full_power_on_the_fine_stop_matches_jsbsim(pa28):
    """Lever 1 (2700 rpm) at full throttle, standing: the governor cannot reach 2700 rpm
    and the blade sits on its 11 deg stop in both models; our steady state there is
    within 2 % of JSBSim's RPM, manifold pressure, power, thrust and fuel flow."""
    js = _jsbsim_static(1.0, 0.0)
    assert js["blade_deg"] == pytest.approx(11.0)
    m = pa28.model
    air = environment.air(0.0, environment.standard_env().params)
    r = P.steady_state(
        m.eng_params,
        m.eng_tables,
        1.0,
        1.0,
        air[2],
        air[1],
        air[0],
        0.0,
        blade_rad=math.radians(11.0),
    )
    _within("pa28 static, sea level, full throttle, blade 11 deg", _ours(r), js, 0.02)


def test_cruise_80_kcas_on_the_coarse_stop_matches_jsbsim(pa28):
    """JSBSim's pa28 trims at 80 KCAS, 4000 ft with its default lever (governed at
    700 rpm: the blade on its 27 deg stop). Our trim with the lever at 0 lands on the same
    stop; at JSBSim's throttle our engine and propeller settle within 2 % of its RPM,
    power, thrust and fuel flow (propulsion.steady_state, the same airspeed and air)."""
    fdm = jsbsim_trim("pa28", 80.0, ALT_FT)
    air = {
        "rho_kgpm3": fdm["atmosphere/rho-slugs_ft3"] * 515.3788183931961,
        "p_pa": fdm["atmosphere/P-psf"] * 47.88025898033584,
        "t_k": fdm["atmosphere/T-R"] * 5.0 / 9.0,
    }
    assert fdm["propulsion/engine/blade-angle"] == pytest.approx(27.0)
    m = pa28.model
    r = P.steady_state(
        m.eng_params,
        m.eng_tables,
        fdm["fcs/throttle-cmd-norm"],
        fdm["fcs/mixture-cmd-norm"],
        air["rho_kgpm3"],
        air["p_pa"],
        air["t_k"],
        fdm["velocities/u-aero-fps"] * FT_M,
        blade_rad=math.radians(27.0),
    )
    js = _jsbsims(fdm)
    del js["blade_deg"]
    title = f"pa28 80 KCAS, throttle {fdm['fcs/throttle-cmd-norm']:.4f}, blade 27 deg"
    _within(title, _ours(r), js, 0.02)


@pytest.mark.parametrize(
    ("kcas", "lever", "expect"),
    [
        (90.0, 1.0, "governed"),
        (90.0, 0.75, "governed"),
        (70.0, 1.0, "fine stop"),
        (90.0, 0.0, "fails"),
    ],
)
def test_trim_holds_the_governed_speed_or_sits_on_a_stop(pa28, kcas, lever, expect):
    """Trim with a constant-speed propeller at 4000 ft: at 90 KCAS the lever's speed is
    held with the blade between its stops; at 70 KCAS the lever's 2700 rpm cannot be
    reached, the blade sits on its fine stop and the shaft turns slower; with the lever
    at 0 (700 rpm) the engine cannot fly level on the coarse stop at 90 KCAS and the
    trim says so. Each trim then flies 10 s hands-off with the governor and the shaft
    at rest."""
    env = environment.standard_env()
    u0 = C.DEFAULTS.copy()
    u0[C.U_PROPELLER] = lever
    h_m = ALT_FT * FT_M
    if expect == "fails":
        with pytest.raises(RuntimeError, match="did not converge"):
            trim.trim_kcas(pa28.model, env, kcas, h_m, u0=u0)
        return
    t = trim.trim_kcas(pa28.model, env, kcas, h_m, u0=u0)
    eng = pa28.model.eng_params
    rpm = t.x[S.ENGINE + P.EC_OMEGA_RADPS] * P.RPM_PER_RADPS
    blade = t.x[S.ENGINE + P.EC_BLADE_RAD]
    if expect == "governed":
        assert rpm == pytest.approx(700.0 + lever * 2000.0, rel=1e-12)
        assert eng[P.EP_BLADE_MIN_RAD] < blade < eng[P.EP_BLADE_MAX_RAD]
    else:
        assert blade == eng[P.EP_BLADE_MIN_RAD]
        assert 2000.0 < rpm < 2700.0 - 10.0
    dx, _out = trim._evaluate(t.x, t.u, pa28.model, env)
    assert abs(dx[S.ENGINE + P.EC_BLADE_RAD]) < 1e-9
    assert abs(dx[S.ENGINE + P.EC_OMEGA_RADPS]) < 1e-6
    xs, us = t.x[None, :].copy(), t.u[None, :].copy()
    dx_prev = np.zeros_like(xs)
    method = integrators.METHODS["ab2"]
    for _ in range(round(10.0 / DT_S)):
        assert integrators.advance(xs, us, dx_prev, pa28.model, env, DT_S, 1, method, 1) == 0
    drift_deg = math.degrees(xs[0, S.ENGINE + P.EC_BLADE_RAD] - blade)
    drift_rpm = xs[0, S.ENGINE + P.EC_OMEGA_RADPS] * P.RPM_PER_RADPS - rpm
    print(
        f"\npa28 {kcas:.0f} KCAS, lever {lever}: {rpm:.0f} rpm, blade {math.degrees(blade):.3f} "
        f"deg; after 10 s hands-off {drift_rpm:+.3f} rpm, blade {drift_deg:+.4f} deg"
    )
    assert abs(drift_rpm) < 1.0 and abs(drift_deg) < 0.05


def test_propeller_tables_interpolate_as_jsbsims_fgtable(pa28):
    """JSBSim's pa28 running up on the ground (J below the table's 0.1: clamped), then
    flying from its 80 KCAS trim with the governor moved to 1900 rpm and the throttle
    stepped: at every step its thrust coefficient is its C_THRUST table at its advance
    ratio and blade angle (FGTable: bilinear, clamped). Our packed table at the same
    (J, blade) gives the same value to 1e-12: the data and the table semantics are
    JSBSim's."""
    from sitl.physics.aero import tables

    m = pa28.model
    off = int(m.eng_params[P.EP_TAB_CT])
    samples = []

    def fly(fdm, throttle, seconds):
        fdm["fcs/throttle-cmd-norm"] = throttle
        for _ in range(round(seconds * 120)):
            fdm.run()
            j = fdm["propulsion/engine/advance-ratio"]
            blade = fdm["propulsion/engine/blade-angle"]
            ours = tables.packed2(m.eng_tables, off, j, math.radians(blade))
            samples.append((j, blade, ours - fdm["propulsion/engine/thrust-coefficient"]))

    ground = jsbsim_model("pa28")
    ground["ic/h-agl-ft"] = 5.0
    ground["ic/u-fps"] = 0.0
    ground.run_ic()
    ground["propulsion/set-running"] = -1
    ground["fcs/mixture-cmd-norm"] = 1.0
    ground["fcs/advance-cmd-norm"] = 0.6
    fly(ground, 1.0, 5.0)
    air = jsbsim_trim("pa28", 80.0, ALT_FT)
    air["fcs/advance-cmd-norm"] = 0.6
    fly(air, 1.0, 15.0)
    fly(air, 0.6, 10.0)
    j, blade, diff = np.array(samples).T
    worst = np.max(np.abs(diff))
    print(
        f"\npa28 C_T over J {j.min():.3f}..{j.max():.3f}, blade {blade.min():.2f}.."
        f"{blade.max():.2f} deg: worst |ours - JSBSim's| {worst:.2e}"
    )
    assert j.min() < 0.1 < 0.5 < j.max()  # clamped below the table and well inside it
    assert blade.max() - blade.min() > 8.0  # across blade-angle columns
    assert worst < 1e-12
