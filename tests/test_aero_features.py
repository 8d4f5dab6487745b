"""Aerodynamic model features: domain-of-accuracy policies (seed 3.1.6), Prandtl-Glauert
(eq. 60), empirical ground effect (3.1.5), implausible-sign checks, and the seed's
one-knot breeze from 89 deg off the nose."""

import math
import shutil

import numpy as np
import pytest

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, frames
from sitl.physics import state as S
from sitl.runtime import scenario, sim, vehicle_file
from sitl.runtime.config import ConfigError

KT = 1852.0 / 3600.0


def _state(env, h_msl_m, v_b, euler=(0.0, 0.0, 0.0)):
    x = np.zeros(S.NX)
    x[S.POS + 2] = env.params[environment.E_H0_M] - h_msl_m
    x[S.VEL : S.VEL + 3] = v_b
    x[S.ATT : S.ATT + 4] = frames.euler_to_quat(*euler)
    x[S.AERO_DOMAIN_VAR] = -1.0
    return x


def _evaluate(model, env, x, u=None):
    u = C.DEFAULTS.copy() if u is None else u
    dx = np.zeros(S.NX)
    out = np.zeros(D.N_OUT)
    status = D.evaluate(x, u, model, env, dx, out)[0]
    return status, dx, out


def _aero_force_b(out):
    return np.array([out[D.O_FX_B_N], out[D.O_FY_B_N], out[D.O_FZ_B_N]])


def _with_policy(policy):
    env = environment.standard_env()
    env.params[environment.E_AERO_DOMAIN_POLICY] = environment.DOMAIN_POLICIES[policy]
    return env


def test_domain_policies_inside_and_outside():
    c172 = vehicle_file.load("c172").model
    inside = None
    for policy in environment.DOMAIN_POLICIES:
        env = _with_policy(policy)
        x_in = _state(env, 1000.0, (50.0, 0.0, 50.0 * math.tan(math.radians(5.0))))
        status, dx_in, out_in = _evaluate(c172, env, x_in)
        assert not status & S.STATUS_AERO_DOMAIN
        if inside is None:
            inside = _aero_force_b(out_in)
        assert np.array_equal(_aero_force_b(out_in), inside)  # policies act only outside
        # alpha 40 deg: outside the C172's [-0.09, 0.28] rad
        x_out = _state(env, 1000.0, (50.0 * math.cos(0.7), 0.0, 50.0 * math.sin(0.7)))
        x_out[S.AERO_HOLD : S.AERO_HOLD + 9] = dx_in[S.AERO_HOLD : S.AERO_HOLD + 9]
        status, dx_out, out_out = _evaluate(c172, env, x_out)
        f = _aero_force_b(out_out)
        assert status & S.STATUS_AERO_DOMAIN
        assert dx_out[S.AERO_OUTSIDE] == 1.0
        assert dx_out[S.AERO_DOMAIN_VAR] == 0  # alpha
        assert bool(status & S.STATUS_AERO_STOP) == (policy == "stop")
        assert np.all(np.isfinite(f))
        if policy == "zero":
            assert np.allclose(f, 0.0, atol=1e-9)
        if policy == "clamp":
            # lift as at alpha = 0.28 rad, resolved along the real wind axes
            assert -f[2] > 0.5 * 1.2 * 0.5 * 1.1 * 50**2 * 16.17
        if policy == "hold":
            # the in-domain coefficients (from alpha 5 deg) at the new qbar: the wind-axis
            # lift now leans back with alpha = 40 deg
            qbar_s = out_out[D.O_QBAR_PA] * 16.165129
            lift = -inside[2] * math.cos(math.radians(5.0)) + inside[0] * math.sin(
                math.radians(5.0)
            )
            assert -f[2] == pytest.approx(lift * math.cos(0.7), rel=0.05, abs=0.05 * qbar_s)


def _breeze_scenario(tmp_path, policy):
    path = tmp_path / "breeze.toml"
    path.write_text(f"""
name = "C172 parked on a runway heading north, 1 kt breeze from 89 deg right of the nose"
[simulation]
dt_s = 0.008333333333333333
integrator = "ab2"
aero_domain_policy = "{policy}"
[earth]
model = "flat"
[wind]
speed_mps = {KT}
from_deg = 89.0
[[vehicle]]
name = "c172"
model = "c172"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
h_msl_m = 1.40  # wheels just touching; it settles on its struts
pitch_deg = 2.66
v_ned_mps = [0.0, 0.0, 0.0]
engine = "off"
[vehicle.controls]
parking_brake = 1.0
""")
    return path


def test_seed_breeze_89_deg_bounded_and_one_event(tmp_path):
    sc = scenario.load(_breeze_scenario(tmp_path, "clamp"))
    s = sim.Simulation(sc)
    ((fleet, out),) = s.outputs()
    assert abs(out[0, D.O_BETA_DEG]) > 80.0  # the seed's example: sideslip near -89 deg
    s.step(10 * 120)
    ((fleet, out),) = s.outputs()
    f = _aero_force_b(out[0])
    m = np.array([out[0, D.O_L_B_NM], out[0, D.O_M_B_NM], out[0, D.O_N_B_NM]])
    qbar_s = 0.5 * 1.225 * KT**2 * 16.165129
    print(
        f"breeze: |F| = {np.linalg.norm(f):.4f} N, |M| = {np.linalg.norm(m):.4f} N m, "
        f"qbar S = {qbar_s:.4f} N, events = {fleet.x[0, S.AERO_DOMAIN_EVENTS]:.0f}"
    )
    assert np.all(np.isfinite(fleet.x[0]))
    assert np.linalg.norm(f) < 2.0 * qbar_s  # |C| < 2: bounded, sensible
    assert np.linalg.norm(m) < 2.0 * qbar_s * 10.9
    assert fleet.x[0, S.AERO_DOMAIN_EVENTS] == 1.0
    assert fleet.x[0, S.AERO_DOMAIN_VAR] == 1  # beta
    assert int(fleet.x[0, S.STATUS]) & S.STATUS_AERO_DOMAIN


def test_breeze_reported_once_by_sitl_run(tmp_path, sitl):
    path = _breeze_scenario(tmp_path, "clamp")
    proc = sitl("run", "--scenario", path, "--duration", 5, "--speedup", "max")
    lines = [ln for ln in proc.stderr.splitlines() if "domain" in ln]
    assert len(lines) == 1, proc.stderr


def test_prandtl_glauert_scales_coefficients(tmp_path):
    src = vehicle_file.VEHICLE_DIR / "c172.toml"
    plain = vehicle_file.load(src).model
    pg_file = tmp_path / "c172_pg.toml"
    text = src.read_text().replace(
        'rate_convention = "b/2V"',
        'rate_convention = "b/2V"\ncompressibility = "prandtl_glauert"\nmach_limit = 0.7',
        1,
    )
    text = text.replace("mach = [0.0, 0.3]", "mach = [0.0, 0.9]")
    pg_file.write_text(text)
    shutil.copy(src, tmp_path / "c172_plain.toml")
    plain = vehicle_file.load(tmp_path / "c172_plain.toml").model
    plain.aero_domain[2] = (0.0, 0.9)
    pg = vehicle_file.load(pg_file).model
    env = environment.standard_env()
    for mach in (0.3, 0.6, 0.8):
        v = mach * 340.294
        x = _state(env, 0.0, (v, 0.0, v * math.tan(math.radians(2.0))))
        _, _, o_plain = _evaluate(plain, env, x)
        _, _, o_pg = _evaluate(pg, env, x)
        factor = 1.0 / math.sqrt(1.0 - min(o_pg[D.O_MACH], 0.7) ** 2)
        assert _aero_force_b(o_pg) == pytest.approx(factor * _aero_force_b(o_plain), rel=1e-9)


def test_ground_effect_factors():
    c172 = vehicle_file.load("c172").model
    env = environment.standard_env()
    b = 10.91184
    lifts = {}
    for hb in (0.1, 0.5, 5.0):
        x = _state(env, hb * b, (40.0, 0.0, 40.0 * math.tan(math.radians(4.0))))
        _, _, out = _evaluate(c172, env, x)
        a = math.radians(out[D.O_ALPHA_DEG])
        f = _aero_force_b(out)
        lifts[hb] = (-f[2] * math.cos(a) + f[0] * math.sin(a)) / out[D.O_QBAR_PA]
    assert lifts[0.1] / lifts[5.0] == pytest.approx(1.127, rel=1e-6)  # JSBSim's kCLge
    assert lifts[0.5] / lifts[5.0] == pytest.approx(1.019, rel=1e-6)


@pytest.mark.parametrize(
    "needle, replacement, name",
    [
        ("coef = -0.484", "coef = 0.484", "C_l_p"),
        ("coef = -12.4", "coef = 12.4", "C_m_q"),
    ],
)
def test_implausible_signs_rejected_unless_declared(tmp_path, needle, replacement, name):
    text = (vehicle_file.VEHICLE_DIR / "c172.toml").read_text()
    assert needle in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(needle, replacement, 1))
    with pytest.raises(ConfigError) as err:
        vehicle_file.load(bad)
    assert str(bad) in str(err.value) and name in str(err.value)
    meant = tmp_path / "meant.toml"
    meant.write_text(
        text.replace(needle, replacement, 1).replace(
            'rate_convention = "b/2V"', f'rate_convention = "b/2V"\nunusual_signs = ["{name}"]', 1
        )
    )
    vehicle_file.load(meant)


def test_the_stop_policy_stops_the_loop(tmp_path):
    """aero_domain_policy = "stop": the loop ends at the first step outside the domain
    (the parked C172 in the 89 deg breeze), saying why; the state stays finite."""
    from sitl.runtime.loop import Loop

    s = sim.Simulation(scenario.load(_breeze_scenario(tmp_path, "stop")))
    loop = Loop(s, speedup=math.inf)
    said = []
    loop.events.append(lambda text, severity, vehicle: said.append(text))
    loop.run(duration_s=10.0)
    assert s.t_s < 1.0, s.t_s
    assert loop.status & S.STATUS_AERO_STOP
    assert any("stopping" in text for text in said), said
    assert np.all(np.isfinite(s.fleets[0].x))


def _c172_with_terms(tmp_path, name, head_terms, tail_terms):
    """The C172's file with polynomial terms added before its first and after its last."""
    text = vehicle_file.resolve("c172").read_text()
    first = text.index("[[aerodynamics.terms]]")
    last = text.rindex("[[aerodynamics.terms]]")
    after_last = text.index("\n\n", last)
    text = (
        text[:first] + head_terms + text[first:after_last] + "\n" + tail_terms + text[after_last:]
    )
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return vehicle_file.load(str(path)).model


def _term(output, coef, factors):
    names = ", ".join(f'"{f}"' for f in factors)
    return f'[[aerodynamics.terms]]\noutput = "{output}"\ncoef = {coef!r}\nfactors = [{names}]\n\n'


def test_term_order_in_the_file_does_not_matter_and_c_z_terms_see_every_other_term(tmp_path):
    """Seed eq. 59's mixed terms (C_n from aileron times C_Z) are summed after all the
    others, whatever their place in the file: a C_Z-factor term first and C_L / C_m
    terms interleaved give the outputs of the same terms in grouped order; the mixed
    term adds b S qbar coef aileron C_Z to the yaw moment, with C_Z the body Z-force
    coefficient of every other term."""
    late = _term("C_n", -0.05, ["aileron", "C_Z"])
    extra = _term("C_L", 0.01, ["alpha"]) + _term("C_m", -0.02, ["elevator"])
    extra += _term("C_L", 0.002, [])
    first = _c172_with_terms(tmp_path, "late_first", late + extra, "")
    grouped = _c172_with_terms(tmp_path, "late_last", "", extra + late)
    without = _c172_with_terms(tmp_path, "no_late", "", extra)
    env = environment.standard_env()
    x = _state(env, 1200.0, (52.0, 1.5, 3.0), (0.1, 0.05, 0.0))
    x[S.OMEGA : S.OMEGA + 3] = (0.05, -0.02, 0.03)
    u = C.DEFAULTS.copy()
    u[C.U_ROLL] = 0.6
    u[C.U_PITCH] = -0.2
    _, _, o_first = _evaluate(first, env, x, u)
    _, _, o_grouped = _evaluate(grouped, env, x, u)
    _, _, o_without = _evaluate(without, env, x, u)
    np.testing.assert_allclose(o_first, o_grouped, rtol=1e-12, atol=1e-9)
    p = without.params
    qbar = o_without[D.O_QBAR_PA]
    c_z = o_without[D.O_FZ_B_N] / (qbar * p[D.VP_S_M2])  # Prandtl-Glauert included
    aileron = math.radians(o_without[D.O_AILERON_DEG])
    expected = qbar * p[D.VP_S_M2] * p[D.VP_B_M] * -0.05 * aileron * c_z
    delta = o_grouped[D.O_N_B_NM] - o_without[D.O_N_B_NM]
    assert abs(expected) > 1.0  # N m: the term is not negligible here
    # The term sees C_Z before the Prandtl-Glauert correction (at Mach 0.16, 1.3 %),
    # and then is corrected with the rest: its contribution carries it once.
    assert delta == pytest.approx(expected, rel=2e-3)
    for key in (D.O_FX_B_N, D.O_FZ_B_N, D.O_M_B_NM):
        assert o_grouped[key] == pytest.approx(o_without[key], rel=1e-12, abs=1e-9)
