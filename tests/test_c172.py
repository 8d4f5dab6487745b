"""Cessna 172 (vehicles/c172.toml) against JSBSim's c172p, measured here with JSBSim itself.

- trims at 4000 ft, 80/100/120 KCAS: alpha within 0.15 deg and the elevator within
  0.25 deg of JSBSim's (measured: 0.07 and 0.11 deg at most);
- hands-off flight: 60 s from the 100 KCAS trim with the controls fixed, height within
  0.5 ft (measured 0.19 ft);
- linear modes at 100 KCAS against JSBSim's own numerical linearisation: phugoid period
  and short-period frequency within 3 % (measured -0.7 % and +0.2 %);
- the pilot sign convention of sitl.physics.controls on this airplane;
- the stall: the stick brought full back at idle, the angle of attack, speed and height
  lost against JSBSim's (measured 18.7 / 18.5 deg at most, 48.9 / 48.4 KEAS).

Run with ``pytest -s tests/test_c172.py`` to see the comparison tables.
"""

import json
import math

import jsbsim
import numpy as np
import pytest
from conftest import jsbsim_trim

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment
from sitl.physics import state as S
from sitl.runtime import scenario, trim, vehicle_file
from sitl.runtime.sim import Simulation

FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
ALT_FT = 4000.0
DT_S = 1.0 / 120.0


# ------------------------------------------------------------------------- JSBSim side
def _lon_modes(a):
    """(phugoid, short period) eigenvalues of a 4x4 longitudinal system matrix."""
    osc = sorted((v for v in np.linalg.eigvals(a) if v.imag > 0.0), key=abs)
    assert len(osc) == 2, f"expected two oscillatory longitudinal modes, got {osc}"
    return osc[0], osc[1]


def jsbsim_modes(kcas):
    """JSBSim's phugoid and short period, from JSBSim's numerical linearisation
    (FGLinearization, finite differences of its own equations of motion) about its trim,
    restricted to the longitudinal states (Vt, alpha, theta, q) like ours."""
    fdm = jsbsim_trim("c172p", kcas, ALT_FT)
    lin = jsbsim.FGLinearization(fdm)
    names = list(lin.x_names)
    idx = [names.index(n) for n in ("Vt", "Alpha", "Theta", "Q")]
    a = np.asarray(lin.system_matrix)[np.ix_(idx, idx)]
    return _lon_modes(a)


# ------------------------------------------------------------------------- our side
@pytest.fixture(scope="module")
def c172():
    return vehicle_file.load("c172")


def our_trim(vehicle, kcas, env=None):
    env = environment.standard_env() if env is None else env
    h_m = ALT_FT * FT_M
    _T, p_pa, rho, *_ = environment.air(h_m, env.params)
    v_tas = trim.tas_from_cas(kcas * KT_MPS, p_pa, rho)
    t = trim.trim(vehicle.model, env, v_tas, h_m)
    _dx, out = trim._evaluate(t.x, t.u, vehicle.model, env)
    return t, out


def scenario_from_trim(tmp_path, t, env):
    """A flat-Earth scenario file starting the c172 at the trim, AB2 at 1/120 s."""
    phi, theta, psi = (math.degrees(a) for a in trim.euler_angles(t.x, env))
    u, v, w = (float(c) for c in t.x[S.VEL : S.VEL + 3])
    h_m = float(env.params[environment.E_H0_M] - t.x[S.POS + 2])
    text = f"""name = "c172 hands-off from trim"
[simulation]
dt_s = {DT_S!r}
integrator = "ab2"
[earth]
model = "flat"
[origin]
lat_deg = 0.0
lon_deg = 0.0
h_m = 0.0
ground_h_m = 0.0
[[vehicle]]
name = "c172"
model = "c172"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
h_msl_m = {h_m!r}
roll_deg = {float(phi)!r}
pitch_deg = {float(theta)!r}
yaw_deg = {float(psi)!r}
v_body_mps = [{u!r}, {v!r}, {w!r}]
rates_dps = [0.0, 0.0, 0.0]
"""
    path = tmp_path / "c172_trim.toml"
    path.write_text(text)
    sc = scenario.load(path)
    return Simulation(sc), sc


def _outputs(sim):
    return sim.outputs()[0][1][0].copy()


# ------------------------------------------------------------------------- tests
@pytest.mark.parametrize("kcas", [80.0, 100.0, 120.0])
def test_trim_alpha_matches_jsbsim(c172, kcas):
    t, out = our_trim(c172, kcas)
    assert t.residual < 1e-9
    fdm = jsbsim_trim("c172p", kcas, ALT_FT)
    j_alpha = fdm["aero/alpha-deg"]
    j_elev = fdm["fcs/elevator-pos-deg"]
    j_thr = fdm["fcs/throttle-cmd-norm"]
    j_thrust = fdm["propulsion/engine/thrust-lbs"] * 4.4482216152605
    alpha = math.degrees(t.alpha_rad)
    elev = out[D.O_ELEVATOR_DEG]
    thrust = out[D.O_THRUST_N]
    print(
        f"\n{kcas:5.0f} KCAS  alpha ours {alpha:+.4f} JSBSim {j_alpha:+.4f} deg "
        f"(diff {alpha - j_alpha:+.4f})  elevator ours {elev:+.3f} JSBSim {j_elev:+.3f} deg "
        f"(diff {elev - j_elev:+.3f})  throttle ours "
        f"{t.u[C.U_THROTTLE]:.4f} ({thrust:.0f} N) JSBSim {j_thr:.4f} "
        f"({j_thrust:.0f} N)"
    )
    assert abs(fdm["velocities/vc-kts"] - kcas) < 1e-6, "JSBSim did not trim at the speed"
    assert abs(alpha - j_alpha) < 0.15
    assert abs(elev - j_elev) < 0.25  # with the propeller's slipstream over the tail


def test_cli_trim_converges(sitl):
    proc = sitl("trim", "--vehicle", "c172", "--kcas", "100", "--alt-ft", "4000", "--json")
    r = json.loads(proc.stdout)
    assert r["residual"] < 1e-9
    assert abs(r["ktas"] - 106.065) < 0.01
    names = {m["name"] for m in r["modes"]}
    assert {"phugoid", "short_period", "dutch_roll", "roll", "spiral"} <= names
    text = sitl("trim", "--vehicle", "c172", "--kcas", "100", "--alt-ft", "4000").stdout
    for word in ("alpha_deg", "elevator_deg", "throttle", "phugoid", "short_period"):
        assert word in text


def test_hands_off_60_s(c172, tmp_path):
    env = environment.standard_env()
    t, _ = our_trim(c172, 100.0, env)
    assert t.residual < 1e-9
    sim, sc = scenario_from_trim(tmp_path, t, env)
    assert sc.integrator == "ab2" and sc.dt_s == DT_S
    fleet = sim.fleets[0]
    fleet.x[0] = t.x  # the whole trimmed state: engine speed and manifold included
    fleet.u[0] = t.u  # controls fixed at the trim values for the whole flight
    start = _outputs(sim)
    n = round(60.0 / DT_S)
    dh = np.empty(n)
    dv = np.empty(n)
    dpsi = np.empty(n)
    for k in range(n):
        status = sim.step(1)
        assert status == 0, S.status_text(status)
        o = _outputs(sim)
        dh[k] = (o[D.O_H_MSL_M] - start[D.O_H_MSL_M]) / FT_M
        dv[k] = (o[D.O_AIRSPEED_MPS] - start[D.O_AIRSPEED_MPS]) / KT_MPS
        dpsi[k] = (o[D.O_YAW_DEG] - start[D.O_YAW_DEG] + 180.0) % 360.0 - 180.0
    print(
        f"\nhands-off 60 s: max |dh| {np.max(np.abs(dh)):.3g} ft, max |dV| "
        f"{np.max(np.abs(dv)):.3g} kt, max |dpsi| {np.max(np.abs(dpsi)):.3g} deg "
        f"(trim residual {t.residual:.2g})"
    )
    # It really flew: 60 s at the trimmed true airspeed, northward.
    assert abs(o[D.O_N_M] - 60.0 * t.v_tas_mps) < 1.0
    assert sim.t_s == pytest.approx(60.0)
    assert np.max(np.abs(dh)) < 0.5
    assert np.max(np.abs(dv)) < 0.2
    assert np.max(np.abs(dpsi)) < 0.5


def test_modes_match_jsbsim(c172):
    t, _ = our_trim(c172, 100.0)
    ours = {m.name: m for m in t.modes}
    ph, sp = ours["phugoid"], ours["short_period"]
    j_ph, j_sp = jsbsim_modes(100.0)
    j_ph_period = 2.0 * math.pi / j_ph.imag
    j_sp_wn = abs(j_sp)
    print(
        f"\nphugoid period ours {ph.period_s:.2f} s (damping {ph.damping_ratio:.3f}), "
        f"JSBSim {j_ph_period:.2f} s (damping {-j_ph.real / abs(j_ph):.3f}): "
        f"{ph.period_s / j_ph_period - 1.0:+.1%}"
        f"\nshort period wn ours {sp.natural_frequency_radps:.3f} rad/s (damping "
        f"{sp.damping_ratio:.3f}), JSBSim {j_sp_wn:.3f} rad/s (damping "
        f"{-j_sp.real / j_sp_wn:.3f}): {sp.natural_frequency_radps / j_sp_wn - 1.0:+.1%}"
    )
    assert abs(ph.period_s / j_ph_period - 1.0) < 0.03
    assert abs(sp.natural_frequency_radps / j_sp_wn - 1.0) < 0.03


@pytest.mark.parametrize(
    "control, rate",
    [(C.U_PITCH, D.O_Q_RADPS), (C.U_ROLL, D.O_P_RADPS), (C.U_YAW, D.O_R_RADPS)],
    ids=["pitch_q", "roll_p", "yaw_r"],
)
def test_pilot_sign_convention(c172, tmp_path, control, rate):
    """From trim, +0.1 more stick back / right / right pedal gives q, p, r > 0 at 0.5 s."""
    env = environment.standard_env()
    t, _ = our_trim(c172, 100.0, env)
    sim, _sc = scenario_from_trim(tmp_path, t, env)
    fleet = sim.fleets[0]
    fleet.u[0] = t.u
    fleet.u[0, control] = t.u[control] + 0.1
    sim.step(round(0.5 / DT_S))
    value = _outputs(sim)[rate]
    print(f"\n{C.NAME_OF[control]} +0.1 from trim: rate after 0.5 s {value:+.4f} rad/s")
    assert value > 1e-3


def _stall_pilot(t_s, p0, phi_deg, p_dps):
    """(stick pitch, stick roll): the stick from its trim p0 to full back over 20 s,
    then held; the wings held level on bank and roll rate."""
    pitch = min(1.0, p0 + (1.0 - p0) * t_s / 20.0)
    roll = max(-1.0, min(1.0, -0.05 * phi_deg - 0.02 * p_dps))
    return pitch, roll


def test_the_stall_matches_jsbsim(c172, tmp_path):
    """Idle from the 70 KCAS trim at 4000 ft and the stick brought full back over 20 s,
    then held 20 s (wings held level), in both simulators. The lift breaks past its
    maximum (seed 3.1.6: the fits hold through the stall): the airplane, stick on its
    stop, settles at JSBSim's angle of attack and speed instead of climbing to ever
    higher alpha (before the fits went through the stall it reached 24 deg)."""
    env = environment.standard_env()
    t, _ = our_trim(c172, 70.0, env)
    sim, _sc = scenario_from_trim(tmp_path, t, env)
    sim.fleets[0].x[0], sim.fleets[0].u[0] = t.x, t.u
    fdm = jsbsim_trim("c172p", 70.0, ALT_FT)
    u = sim.fleets[0].u[0]
    p_ours, p_jsb = u[C.U_PITCH], -fdm["fcs/elevator-cmd-norm"]
    u[C.U_THROTTLE] = 0.0
    fdm["fcs/throttle-cmd-norm"] = 0.0
    ours, jsb = [], []
    for k in range(round(40.0 / DT_S)):
        o = _outputs(sim)
        keas = o[D.O_AIRSPEED_MPS] * math.sqrt(o[D.O_RHO_KGPM3] / 1.225) / KT_MPS
        ours.append((o[D.O_ALPHA_DEG], keas, o[D.O_H_MSL_M] / FT_M))
        pitch, roll = _stall_pilot(k * DT_S, p_ours, o[D.O_ROLL_DEG], math.degrees(o[D.O_P_RADPS]))
        u[C.U_PITCH], u[C.U_ROLL] = pitch, roll
        sim.step(1)
        jsb.append((fdm["aero/alpha-deg"], fdm["velocities/ve-kts"], fdm["position/h-sl-ft"]))
        pitch, roll = _stall_pilot(
            k * DT_S, p_jsb, fdm["attitude/phi-deg"], math.degrees(fdm["velocities/p-rad_sec"])
        )
        fdm["fcs/elevator-cmd-norm"], fdm["fcs/aileron-cmd-norm"] = -pitch, roll
        fdm.run()
    ours, jsb = np.array(ours), np.array(jsb)
    held = slice(round(30.0 / DT_S), None)  # the last 10 s, the stick on its stop
    print(
        f"\nstall: max alpha {ours[:, 0].max():.1f} / {jsb[:, 0].max():.1f} deg, held alpha "
        f"{ours[held, 0].mean():.1f} / {jsb[held, 0].mean():.1f} deg, min KEAS "
        f"{ours[:, 1].min():.1f} / {jsb[:, 1].min():.1f} kt, height lost "
        f"{ours[0, 2] - ours[:, 2].min():.0f} / {jsb[0, 2] - jsb[:, 2].min():.0f} ft "
        "(ours / JSBSim)"
    )
    assert abs(ours[:, 0].max() - jsb[:, 0].max()) < 1.5
    assert abs(ours[held, 0].mean() - jsb[held, 0].mean()) < 1.0
    assert abs(ours[:, 1].min() - jsb[:, 1].min()) < 1.5
    height_lost = (ours[0, 2] - ours[:, 2].min(), jsb[0, 2] - jsb[:, 2].min())
    assert height_lost[0] == pytest.approx(height_lost[1], rel=0.1)
