"""Equations of motion and integrators against invariants and closed-form solutions.

Scenarios and the test vehicle are in tests/data/scenarios/; variants (another rate,
option or integrator) are written to tmp_path. Every check compares with physics
computed here (conservation laws, analytic solutions, a second formulation of the same
equations), never with numbers the simulator produced earlier.
"""

import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from sitl.physics import dynamics as D
from sitl.physics import frames, integrators
from sitl.physics import state as S
from sitl.runtime import scenario, sim

DATA = Path(__file__).resolve().parent / "data" / "scenarios"
SCENARIOS = scenario.SCENARIO_DIR


def variant(src, tmp_path, subs, name=None):
    """Copy scenario file ``src`` to tmp_path with text substitutions (each must match
    exactly once); vehicle files named relative to ``src`` are made absolute."""
    text = Path(src).read_text()
    for old, new in subs:
        assert text.count(old) == 1, (src, old)
        text = text.replace(old, new)

    def absolute(m):
        candidate = Path(src).parent / m.group(2)
        return f'{m.group(1)}"{candidate}"' if candidate.is_file() else m.group(0)

    text = re.sub(r'^(model\s*=\s*)"([^"]+\.toml)"', absolute, text, flags=re.M)
    dst = Path(tmp_path) / (name or Path(src).name)
    dst.write_text(text)
    return dst


def with_integration(sc, integrator=None, dt_s=None):
    return dataclasses.replace(
        sc, integrator=integrator or sc.integrator, dt_s=dt_s if dt_s else sc.dt_s
    )


def inertia(params):
    """The inertia tensor J about the CG (products +integral(x y dm), seed 1.2.1)."""
    p = params
    return np.array(
        [
            [p[D.VP_IXX], -p[D.VP_IXY], -p[D.VP_IXZ]],
            [-p[D.VP_IXY], p[D.VP_IYY], -p[D.VP_IYZ]],
            [-p[D.VP_IXZ], -p[D.VP_IYZ], p[D.VP_IZZ]],
        ]
    )


def only(simulation):
    [(fleet, out)] = simulation.outputs()
    assert fleet.x.shape[0] == 1
    return fleet.x[0], out[0]


def c_b2p(x, euler=False):
    a = x[S.ATT : S.ATT + 4]
    c = frames.euler_to_dcm(*a[:3]) if euler else frames.quat_to_dcm(*a)
    return np.array(c).reshape(3, 3)


def euler_deg(out):
    return out[[D.O_ROLL_DEG, D.O_PITCH_DEG, D.O_YAW_DEG]]


def angle_diff_deg(a, b):
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


# ----------------------------------------------------------------------------- rigid body


def test_torque_free_tumble_conserves_momentum_and_energy():
    """The undamped NESC brick (no aerodynamics, no gravity) spun at p, q, r = 1, 30, 1
    deg/s about its intermediate axis for 600 s with RK4, dt 0.01 s.

    Inertial angular momentum C_b2n J omega and energy omega.J omega / 2 are invariants
    of the exact motion. RK4's error per step is ~(|omega| dt)^5 ~ 4e-12, so over 6e4
    steps both stay within ~1e-10 (measured 2e-11 and 5e-13); the bound is 1e-9. A
    wrong sign of omega x J omega, a wrong inverse inertia or a quaternion drifting off
    unit length breaks them by orders of magnitude. The tumble takes the nose through the
    vertical: logged pitch beyond 89 deg, and the nose's horizontal direction reverses.
    """
    sc = scenario.load(DATA / "brick_tumble.toml")
    assert (sc.integrator, sc.dt_s) == ("rk4", 0.01)
    s = sim.Simulation(sc)
    j = inertia(sc.vehicles[0].vehicle.model.params)
    n = 60000
    xs = np.empty((n + 1, S.NX))
    pitch = np.empty(n + 1)
    xs[0], out = only(s)
    pitch[0] = out[D.O_PITCH_DEG]
    for k in range(1, n + 1):
        s.step(1)
        xs[k], out = only(s)
        pitch[k] = out[D.O_PITCH_DEG]
        assert np.isfinite(out).all()
    assert np.isfinite(xs).all()
    assert xs[-1, S.TIME] == pytest.approx(600.0, abs=1e-9)

    q = xs[:, S.ATT : S.ATT + 4]
    w = xs[:, S.OMEGA : S.OMEGA + 3]
    c = np.array([frames.quat_to_dcm(*qk) for qk in q]).reshape(-1, 3, 3)
    h = np.einsum("kij,jl,kl->ki", c, j, w)
    e = 0.5 * np.einsum("ki,ij,kj->k", w, j, w)
    dh = np.linalg.norm(h - h[0], axis=1).max() / np.linalg.norm(h[0])
    de = np.abs(e - e[0]).max() / e[0]
    print(f"\ntumble 600 s: max |dH|/|H| = {dh:.2e}, max |dE|/E = {de:.2e}")
    assert dh < 1e-9
    assert de < 1e-9
    # Not trivially conserved: the body rates really move between the axes.
    assert np.ptp(w[:, 0]) > 0.1 and np.ptp(w[:, 2]) > 0.1

    # Logged pitch (outputs) goes through +-90 deg, checked against the state's DCM.
    k = int(np.argmax(np.abs(pitch)))
    print(f"max |pitch| = {abs(pitch[k]):.4f} deg at t = {xs[k, S.TIME]:.2f} s")
    assert abs(pitch[k]) > 89.0
    nose = c[:, :, 0]
    np.testing.assert_allclose(np.degrees(np.arcsin(-nose[:, 2])), pitch, atol=1e-8)
    before, after = nose[max(k - 20, 0), :2], nose[min(k + 20, n), :2]
    assert before @ after < 0.0  # over the top, not back down the same side


def axisymmetric_error(integrator, dt_s, t_end=10.0):
    """|omega - exact| at t_end for the torque-free axisymmetric body (Ixx = Iyy = I).

    Euler's equations give r = const and p + i q = (p0 + i q0) exp(i lambda t) with
    lambda = (Izz - I) / I * r.
    """
    sc = with_integration(scenario.load(DATA / "axisymmetric_spin.toml"), integrator, dt_s)
    p = sc.vehicles[0].vehicle.model.params
    assert p[D.VP_IXX] == p[D.VP_IYY] and p[D.VP_IXY] == p[D.VP_IXZ] == p[D.VP_IYZ] == 0.0
    s = sim.Simulation(sc)
    p0, q0, r0 = s.fleets[0].x0[0, S.OMEGA : S.OMEGA + 3]
    lam = (p[D.VP_IZZ] - p[D.VP_IXX]) / p[D.VP_IXX] * r0
    s.step(round(t_end / dt_s))
    x = s.fleets[0].x[0]
    t = x[S.TIME]
    assert t == pytest.approx(t_end, abs=1e-9)
    exact = (
        p0 * math.cos(lam * t) - q0 * math.sin(lam * t),
        p0 * math.sin(lam * t) + q0 * math.cos(lam * t),
        r0,
    )
    return float(np.linalg.norm(x[S.OMEGA : S.OMEGA + 3] - exact))


@pytest.mark.parametrize(
    "integrator, dt_s, lo, hi",
    [
        ("euler", 0.025, 1.75, 2.25),
        ("ab2", 0.1, 3.5, 4.5),
        ("pc2", 0.1, 3.5, 4.5),
        ("rk4", 0.1, 13.0, 19.0),
    ],
)
def test_order_of_convergence(integrator, dt_s, lo, hi):
    """Halving dt divides the error by 2^order: ~2, ~4 and ~16.

    lambda = 60 deg/s, so lambda dt <= 0.1 rad is in the asymptotic range, and the
    smallest error (rk4 at dt/4: ~2e-8 rad/s) is far above round-off (1e-16 x 400
    steps). Measured: ab2 4.02, 4.00; rk4 16.00, 16.00.
    """
    errors = [axisymmetric_error(integrator, dt_s / k) for k in (1, 2, 4)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    print(f"\n{integrator}: errors {errors}, ratios {ratios}")
    assert min(errors) > 1e-10
    for r in ratios:
        assert lo < r < hi


@pytest.mark.parametrize(
    "integrator, lo, hi", [("ab2", 3.5, 4.5), ("pc2", 3.5, 4.5), ("rk4", 13, 19)]
)
def test_order_of_convergence_with_time_varying_wind(integrator, lo, hi):
    """A thermal switching on over 20 s pushes a sphere with drag: the derivative
    depends on time, so RK4's and PC2's stages must see their own times (t + dt/2,
    t + dt). Evaluated at the step's start time instead, both drop to first order
    (ratio ~2; RK4's error at dt 0.1 s was 1e-2 m instead of 1e-9 m). Errors in
    position after 10 s against dt / 64; measured ratios: ab2 3.97, pc2 3.94, rk4 16.0.
    """
    base = scenario.load(DATA / "thermal_ramp.toml")
    assert base.env.thermals.shape[0] == 1

    def position(dt_s):
        s = sim.Simulation(with_integration(base, integrator, dt_s))
        s.step(round(10.0 / dt_s))
        x = s.fleets[0].x[0]
        assert x[S.TIME] == pytest.approx(10.0, abs=1e-9)
        return x[S.POS : S.POS + 3].copy()

    ref = position(0.1 / 64)
    errors = [np.abs(position(dt) - ref).max() for dt in (0.1, 0.05)]
    print(f"\n{integrator} with a time-varying thermal: errors {errors}")
    assert min(errors) > 1e-11  # above rounding
    assert lo < errors[0] / errors[1] < hi
    assert errors[0] < {"ab2": 1e-2, "pc2": 3e-3, "rk4": 1e-8}[integrator]


@pytest.mark.parametrize("integrator", ["ab2", "pc2", "rk4", "euler"])
def test_free_fall_in_vacuum(integrator):
    """Dropped from rest at 5000 m, no aerodynamics, flat Earth: h = h0 - g t^2 / 2.

    The velocity derivative is the constant g, the position derivative linear in t, so
    RK4, AB2 (with its Heun start) and PC2 are exact: only rounding remains, ~1e-12 m
    after 1000 steps; the bound is 1e-9 m. Explicit Euler instead gives exactly
    h0 - g dt^2 n (n - 1) / 2, which is 0.49 m off the parabola after 10 s.
    """
    sc = with_integration(scenario.load(DATA / "free_fall_flat.toml"), integrator)
    g = sc.env.params[D.E_G_FLAT_MPS2]
    assert g == 9.80665
    s = sim.Simulation(sc)
    n = 1000
    s.step(n)
    x, out = only(s)
    t, dt = x[S.TIME], sc.dt_s
    assert t == pytest.approx(n * dt, abs=1e-12)
    if integrator == "euler":
        expected_h = 5000.0 - g * dt * dt * n * (n - 1) / 2.0
    else:
        expected_h = 5000.0 - 0.5 * g * t * t
    assert abs(out[D.O_H_MSL_M] - expected_h) < 1e-9
    assert abs(out[D.O_D_M] - (sc.env.params[D.E_H0_M] - expected_h)) < 1e-9
    np.testing.assert_allclose(out[[D.O_VN_MPS, D.O_VE_MPS, D.O_VD_MPS]], [0, 0, g * t], atol=1e-9)
    np.testing.assert_allclose(out[[D.O_N_M, D.O_E_M]], [0.0, 0.0], atol=1e-9)
    # Free fall: no specific force at all.
    np.testing.assert_array_equal(out[D.O_AX_B_MPS2 : D.O_AZ_B_MPS2 + 1], 0.0)


def test_air_angles_from_body_velocity():
    """Seed eq. 5-7 with no wind: alpha = atan2(w, u), beta = asin(v / V)."""
    src = DATA / "free_fall_flat.toml"
    sc = scenario.load(src)
    for uvw in ((50.0, 5.0, 10.0), (30.0, -8.0, -4.0), (-5.0, 2.0, 20.0)):
        vel = ("body", *uvw)
        spec = dataclasses.replace(
            sc.vehicles[0], initial=dataclasses.replace(sc.vehicles[0].initial, velocity=vel)
        )
        s = sim.Simulation(dataclasses.replace(sc, vehicles=[spec]))
        _x, out = only(s)
        u, v, w = uvw
        speed = math.sqrt(u * u + v * v + w * w)
        assert out[D.O_AIRSPEED_MPS] == pytest.approx(speed, rel=1e-15)
        assert out[D.O_ALPHA_DEG] == pytest.approx(math.degrees(math.atan2(w, u)), abs=1e-12)
        assert out[D.O_BETA_DEG] == pytest.approx(math.degrees(math.asin(v / speed)), abs=1e-12)


# ----------------------------------------------------------------------------- round Earth


def point_mass_scenario():
    sc = scenario.load(DATA / "point_mass_sphere.toml")
    ep = sc.env.params
    assert (ep[D.E_A_M], ep[D.E_F], ep[D.E_OMEGA_RADPS], ep[D.E_J2]) == (6371e3, 0, 0, 0)
    assert ep[D.E_MU_M3PS2] == 3.986e14
    return sc


def test_point_mass_sphere_initial_acceleration():
    """Released at rest 1000 m above a 6371 km sphere with mu = 3.986e14 (both unlike
    WGS-84): no specific force, and the first step's velocity is mu / r^2 dt straight
    down (f = 0: geodetic down is toward the centre). Within the step gravity changes
    by ~g dt^2 / r ~ 1.5e-12 relative (dt = 1e-3 s): the bound is 1e-11."""
    sc = with_integration(point_mass_scenario(), "rk4", 1e-3)
    s = sim.Simulation(sc)
    x0, out0 = only(s)
    r = np.linalg.norm(x0[S.POS : S.POS + 3])
    assert r == pytest.approx(6371e3 + 1000.0, abs=1e-6)
    assert out0[D.O_H_MSL_M] == pytest.approx(1000.0, abs=1e-6)
    np.testing.assert_array_equal(out0[D.O_AX_B_MPS2 : D.O_AZ_B_MPS2 + 1], 0.0)
    s.step(1)
    _x, out = only(s)
    g = 3.986e14 / r**2
    accel = out[[D.O_VN_MPS, D.O_VE_MPS, D.O_VD_MPS]] / sc.dt_s
    assert abs(accel[2] / g - 1.0) < 1e-11
    assert np.abs(accel[:2]).max() < 1e-11 * g
    # In ECEF: along -r_hat.
    vel_ecef = c_b2p(_x) @ _x[S.VEL : S.VEL + 3]
    np.testing.assert_allclose(
        vel_ecef / sc.dt_s, -g * x0[S.POS : S.POS + 3] / r, rtol=0, atol=1e-11 * g
    )


def test_circular_orbit_keeps_its_radius():
    """r = a + 400 km, v = sqrt(mu / r) horizontal: a circular orbit of the scenario's
    planet. RK4 with dt 0.1 s over 600 s (a tenth of an orbit): truncation ~1e-13 m
    per step and rounding ~1e-8 m, so the radius holds far better than the bound of
    1 mm (measured ~2e-8 m), and the orbit angle follows n t, n = sqrt(mu / r^3).
    With WGS-84's a or mu in place of the scenario's the radius would swing by metres
    to kilometres. (400 km is above the atmosphere model: the loader refuses such a
    start for a flying vehicle, so the initial condition is set through the API; this
    vehicle has no aerodynamics.)"""
    sc = with_integration(point_mass_scenario(), "rk4", 0.1)
    a, mu = 6371e3, 3.986e14
    r0 = a + 400e3
    v0 = math.sqrt(mu / r0)
    lat, lon = math.radians(35.0), math.radians(-20.0)
    initial = dataclasses.replace(
        sc.vehicles[0].initial,
        position=("geodetic", lat, lon, 400e3),
        velocity=("ned", v0 * math.cos(0.3), v0 * math.sin(0.3), 0.0),
    )
    spec = dataclasses.replace(sc.vehicles[0], initial=initial)
    s = sim.Simulation(dataclasses.replace(sc, vehicles=[spec]))
    p0 = s.fleets[0].x0[0, S.POS : S.POS + 3].copy()
    assert np.linalg.norm(p0) == pytest.approx(r0, abs=1e-6)
    radii = []
    for _ in range(60):
        s.step(100)
        radii.append(np.linalg.norm(s.fleets[0].x[0, S.POS : S.POS + 3]))
    x = s.fleets[0].x[0]
    dev = np.abs(np.array(radii) - r0).max()
    angle = math.acos(np.dot(p0, x[S.POS : S.POS + 3]) / (r0 * radii[-1]))
    n_mean = math.sqrt(mu / r0**3)
    print(f"\norbit: max |r - r0| = {dev:.2e} m, angle error {(angle - n_mean * 600) * r0:.2e} m")
    assert x[S.TIME] == pytest.approx(600.0, abs=1e-9)
    assert dev < 1e-3
    assert abs(angle - n_mean * 600.0) * r0 < 1e-3
    assert np.isfinite(x).all()


# ----------------------------------------------------------------------------- options


def run_sampled(path_or_sc, n_samples, every):
    sc = scenario.load(path_or_sc) if isinstance(path_or_sc, Path) else path_or_sc
    s = sim.Simulation(sc)
    xs, outs, status = [], [], 0
    for _ in range(n_samples):
        status |= s.step(every)
        x, out = only(s)
        xs.append(x.copy())
        outs.append(out.copy())
    return np.array(xs), np.array(outs), status


def test_euler_attitude_matches_quaternion_away_from_gimbal_lock(tmp_path):
    """Seed eq. 17-19 and eq. 22-25 are two exact kinematics: the brick tumbling at
    p, q, r = 10, 3, 20 deg/s (pitch stays within +-6 deg) while flying ballistically
    under gravity, 10 s of RK4 at dt 0.01 s. Each integration differs from the exact
    motion by ~(|omega| dt)^5 per step (~1e-13 rad), so the Euler angles agree within
    1e-8 deg (measured ~1e-10) and the trajectories within 1e-9 m."""
    subs = [("[1.0, 30.0, 1.0]", "[10.0, 3.0, 20.0]"), ("gravity_mps2 = 0.0", "gravity_mps2 = 9.8")]
    subs.append(("v_ned_mps = [0.0, 0.0, 0.0]", "v_ned_mps = [40.0, 20.0, -30.0]"))
    quat = variant(DATA / "brick_tumble.toml", tmp_path, subs, "quat.toml")
    subs.append(('attitude = "quaternion"', 'attitude = "euler"'))
    euler = variant(DATA / "brick_tumble.toml", tmp_path, subs, "euler.toml")
    xq, oq, sq = run_sampled(quat, 100, 10)
    xe, oe, se = run_sampled(euler, 100, 10)
    assert sq == se == 0
    assert np.abs(oq[:, D.O_PITCH_DEG]).max() < 10.0
    d = np.abs(angle_diff_deg(euler_deg(oq.T).T, euler_deg(oe.T).T)).max()
    print(f"\neuler vs quaternion: max angle difference {d:.2e} deg")
    assert d < 1e-8
    np.testing.assert_allclose(
        oe[:, D.O_N_M : D.O_D_M + 1], oq[:, D.O_N_M : D.O_D_M + 1], rtol=0, atol=1e-9
    )
    # The states really are in the two forms.
    assert np.all(xe[:, S.ATT + 3] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(xq[:, S.ATT : S.ATT + 4], axis=1), 1.0, atol=1e-15)


def test_euler_attitude_through_pitch_90(tmp_path):
    """Pitching at 45 deg/s from level, the Euler state reaches theta = 90 deg at step
    200 exactly (within rounding): STATUS_EULER_SINGULAR is raised, nothing becomes
    NaN, and the attitude keeps matching the quaternion run (pure pitch needs no roll
    or yaw rate, so the limited rates cost nothing): DCMs within 1e-9. A general tumble
    that passes near the singularity also stays finite."""
    subs = [("[1.0, 30.0, 1.0]", "[0.0, 45.0, 0.0]")]
    quat = variant(DATA / "brick_tumble.toml", tmp_path, subs, "quat.toml")
    subs.append(('attitude = "quaternion"', 'attitude = "euler"'))
    euler = variant(DATA / "brick_tumble.toml", tmp_path, subs, "euler.toml")
    xe, oe, se = run_sampled(euler, 400, 1)
    xq, oq, sq = run_sampled(quat, 400, 1)
    assert se & S.STATUS_EULER_SINGULAR
    assert xe[-1, S.STATUS] == S.STATUS_EULER_SINGULAR
    assert sq == 0 and xq[-1, S.STATUS] == 0
    assert np.isfinite(xe).all() and np.isfinite(oe).all()
    assert np.abs(oe[:, D.O_PITCH_DEG]).max() > 89.999
    for k in range(0, 400, 7):
        np.testing.assert_allclose(c_b2p(xe[k], euler=True), c_b2p(xq[k]), atol=1e-9)

    general = variant(
        DATA / "brick_tumble.toml",
        tmp_path,
        [('attitude = "quaternion"', 'attitude = "euler"')],
        "general.toml",
    )
    xg, og, _ = run_sampled(general, 400, 5)
    assert np.isfinite(xg).all() and np.isfinite(og).all()
    assert np.abs(og[:, D.O_PITCH_DEG]).max() > 85.0


def _spherical_vs_cartesian(cartesian, tmp_path):
    text = Path(cartesian).read_text()
    assert text.count('model = "wgs84"\n') == 1
    spherical = Path(tmp_path) / "spherical.toml"
    spherical.write_text(
        text.replace('model = "wgs84"\n', 'model = "wgs84"\nposition = "spherical"\n')
    )
    sc_c, sc_s = scenario.load(cartesian), scenario.load(spherical)
    assert sc_s.env.params[D.E_POSITION] == 1 and sc_c.env.params[D.E_POSITION] == 0
    n_steps = round(1.0 / sc_c.dt_s)
    xc, oc, _ = run_sampled(sc_c, 30, n_steps)
    xs, os_, _ = run_sampled(sc_s, 30, n_steps)
    ecef = slice(D.O_X_ECEF_M, D.O_Z_ECEF_M + 1)
    # The spherical state really is (r, lon, lat_gc).
    r, lon, lat = xs[-1, S.POS : S.POS + 3]
    np.testing.assert_allclose(
        (r * math.cos(lat) * math.cos(lon), r * math.cos(lat) * math.sin(lon), r * math.sin(lat)),
        xc[-1, S.POS : S.POS + 3],
        rtol=0,
        atol=1e-3,
    )
    return np.abs(oc[:, ecef] - os_[:, ecef]).max(), oc


def test_spherical_position_matches_cartesian_nesc_09(tmp_path):
    """Seed eq. 36-38 integrate the same motion as the ECEF position: NESC case 9's
    eastward cannonball, 30 s at RK4 dt 0.005 s. Truncation is ~1e-15 m per step and
    rounding of r ~ 6.4e6 m in angles ~1e-9 m, so 1 mm is a wide bound (measured
    ~2e-8 m)."""
    d, oc = _spherical_vs_cartesian(SCENARIOS / "nesc_09.toml", tmp_path)
    print(f"\nNESC 9 spherical vs cartesian: {d:.2e} m")
    assert d < 1e-3
    assert oc[-1, D.O_E_M] > 5000.0  # it did fly


def test_spherical_position_matches_cartesian_off_the_equator(tmp_path):
    """The same at 40 deg N heading north-east and climbing, where cos(latitude) and the
    latitude rate of eq. 37-38 matter (NESC 9 starts on the equator flying east)."""
    subs = [
        ("lat_deg = 0.0", "lat_deg = 40.0"),
        ("lon_deg = 0.0", "lon_deg = -77.0"),
        ("v_ned_mps = [0.0, 304.8, -304.8]", "v_ned_mps = [250.0, 150.0, -200.0]"),
    ]
    src = variant(SCENARIOS / "nesc_09.toml", tmp_path, subs, "off_equator.toml")
    (Path(tmp_path) / "sub").mkdir()
    d, oc = _spherical_vs_cartesian(src, Path(tmp_path) / "sub")
    print(f"\noff-equator spherical vs cartesian: {d:.2e} m")
    assert d < 1e-3
    assert oc[-1, D.O_N_M] > 5000.0


def test_integrator_names_are_the_documented_ones():
    assert set(integrators.METHODS) == {"euler", "ab2", "pc2", "rk4"}
