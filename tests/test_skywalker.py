"""ArduPilot's built-in plane (``--model plane``, SIM_Plane) as vehicles/skywalker_2013.toml.

The reference is a direct Python transcription, written here, of ArduPilot's
libraries/SITL/SIM_Plane.h (the default Coefficients, from last_letter's skywalker_2013)
and SIM_Plane.cpp (liftCoeff, dragCoeff, getForce, getTorque, calculate_forces) for the
plain "plane" frame. Checked against it, through ArduPlane's default servo outputs
(bridge/ardupilot.py) and our full aerodynamic evaluation (sitl.physics.dynamics.evaluate):

- the force and moment coefficients C_L, C_D, C_Y, C_l, C_m, C_n about the CG over a grid
  of alpha, sideslip, body rates and surface PWMs: exactly (1e-9) where the vehicle file
  is exact (alpha on a breakpoint of the C_X / C_Z tables, alpha = 0 for the sideslip
  tables), within the tables' interpolation error elsewhere before the stall (1e-4), and
  within 1e-3 through the stall;
- mass, CG and inertia; thrust at several throttles and airspeeds;
- level-flight trim at 22 m/s at sea level against a trim of the transcription;
- the checks can fail: a copy of the file with one sign or the CG offset wrong fails them.

Both sides are compared at sea level, where SIM_Plane's EAS equals the TAS (the header of
the vehicle file says what differs elsewhere).
"""

import math
import re
import shutil

import numpy as np
import pytest

from bridge import ardupilot
from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, frames
from sitl.physics import state as S
from sitl.physics.aero import polynomial as aero
from sitl.physics.aero import tables
from sitl.runtime import trim, vehicle_file

# --------------------------------------------------------------- SIM_Plane, transcribed
# SIM_Plane.h, struct Coefficients (default_coefficients).
SIM = {
    "s": 0.45,
    "b": 1.88,
    "c": 0.24,
    "c_lift_0": 0.56,
    "c_lift_deltae": 0.0,
    "c_lift_a": 6.9,
    "c_lift_q": 0.0,
    "mcoeff": 50.0,
    "oswald": 0.9,
    "alpha_stall": 0.4712,
    "c_drag_q": 0.0,
    "c_drag_deltae": 0.0,
    "c_drag_p": 0.1,
    "c_y_0": 0.0,
    "c_y_b": -0.98,
    "c_y_p": 0.0,
    "c_y_r": 0.0,
    "c_y_deltaa": 0.0,
    "c_y_deltar": -0.2,
    "c_l_0": 0.0,
    "c_l_p": -1.0,
    "c_l_b": -0.12,
    "c_l_r": 0.14,
    "c_l_deltaa": 0.25,
    "c_l_deltar": -0.037,
    "c_m_0": 0.045,
    "c_m_a": -0.7,
    "c_m_q": -20.0,
    "c_m_deltae": 1.0,
    "c_n_0": 0.0,
    "c_n_b": 0.25,
    "c_n_p": 0.022,
    "c_n_r": -1.0,
    "c_n_deltaa": 0.0,
    "c_n_deltar": 0.1,
}
CG_OFFSET = (-0.15, 0.0, -0.05)
SIM_MASS_KG = 2.0  # Plane::Plane
HOVER_THROTTLE = 0.7
GRAVITY_MSS = 9.80665
THRUST_SCALE_N = SIM_MASS_KG * GRAVITY_MSS / HOVER_THROTTLE


def lift_coeff(alpha):
    """Plane::liftCoeff: linear lift blended into flat-plate lift by a sigmoid."""
    a0, m = SIM["alpha_stall"], SIM["mcoeff"]
    max_alpha_delta = 0.8
    if alpha - a0 > max_alpha_delta:
        alpha = a0 + max_alpha_delta
    elif a0 - alpha > max_alpha_delta:
        alpha = a0 - max_alpha_delta
    e1, e2 = math.exp(-m * (alpha - a0)), math.exp(m * (alpha + a0))
    sigmoid = (1.0 + e1 + e2) / (1.0 + e1) / (1.0 + e2)
    linear = (1.0 - sigmoid) * (SIM["c_lift_0"] + SIM["c_lift_a"] * alpha)
    flat_plate = sigmoid * (
        2.0 * math.copysign(1.0, alpha) * math.sin(alpha) ** 2 * math.cos(alpha)
    )
    return linear + flat_plate


def drag_coeff(alpha):
    """Plane::dragCoeff: parasitic plus induced drag of the linear lift, at any alpha."""
    ar = SIM["b"] ** 2 / SIM["s"]
    cl = SIM["c_lift_0"] + SIM["c_lift_a"] * alpha
    return SIM["c_drag_p"] + cl**2 / (math.pi * SIM["oswald"] * ar)


def sim_plane(vel_air_bf, gyro, aileron, elevator, rudder, rho, eas2tas=1.0):
    """getForce and getTorque for the plain plane: (force N, torque N m), body FRD.

    ``aileron`` .. ``rudder`` are filtered_servo_angle values, (pwm - 1500) / 500; the
    torque is about the CG, CGOffset x force included."""
    k = SIM
    u, v, w = vel_air_bf
    alpha = math.atan2(w, u)
    beta = math.atan2(v, u)
    airspeed = math.sqrt(u * u + v * v + w * w) / eas2tas
    p, q, r = gyro
    c_lift_a, c_drag_a = lift_coeff(alpha), drag_coeff(alpha)
    c_x_a = -c_drag_a * math.cos(alpha) + c_lift_a * math.sin(alpha)
    c_x_q = -k["c_drag_q"] * math.cos(alpha) + k["c_lift_q"] * math.sin(alpha)
    c_z_a = -c_drag_a * math.sin(alpha) - c_lift_a * math.cos(alpha)
    c_z_q = -k["c_drag_q"] * math.sin(alpha) - k["c_lift_q"] * math.cos(alpha)
    qbar = 0.5 * rho * airspeed**2 * k["s"]
    if airspeed == 0.0:
        return np.zeros(3), np.zeros(3)
    de_abs = abs(elevator)
    ax = qbar * (
        c_x_a
        + c_x_q * k["c"] * q / (2 * airspeed)
        - k["c_drag_deltae"] * math.cos(alpha) * de_abs
        + k["c_lift_deltae"] * math.sin(alpha) * elevator
    )
    ay = qbar * (
        k["c_y_0"]
        + k["c_y_b"] * beta
        + k["c_y_p"] * k["b"] * p / (2 * airspeed)
        + k["c_y_r"] * k["b"] * r / (2 * airspeed)
        + k["c_y_deltaa"] * aileron
        + k["c_y_deltar"] * rudder
    )
    az = qbar * (
        c_z_a
        + c_z_q * k["c"] * q / (2 * airspeed)
        - k["c_drag_deltae"] * math.sin(alpha) * de_abs
        - k["c_lift_deltae"] * math.cos(alpha) * elevator
    )
    b2v = k["b"] / (2 * airspeed)
    la = (
        qbar
        * k["b"]
        * (
            k["c_l_0"]
            + k["c_l_b"] * beta
            + k["c_l_p"] * p * b2v
            + k["c_l_r"] * r * b2v
            + k["c_l_deltaa"] * aileron
            + k["c_l_deltar"] * rudder
        )
    )
    ma = (
        qbar
        * k["c"]
        * (
            k["c_m_0"]
            + k["c_m_a"] * alpha
            + k["c_m_q"] * k["c"] * q / (2 * airspeed)
            + k["c_m_deltae"] * elevator
        )
    )
    na = (
        qbar
        * k["b"]
        * (
            k["c_n_0"]
            + k["c_n_b"] * beta
            + k["c_n_p"] * p * b2v
            + k["c_n_r"] * r * b2v
            + k["c_n_deltaa"] * aileron
            + k["c_n_deltar"] * rudder
        )
    )
    ox, oy, oz = CG_OFFSET
    la += oy * az - oz * ay
    ma += -ox * az + oz * ax
    na += -oy * ax + ox * ay
    return np.array([ax, ay, az]), np.array([la, ma, na])


def sim_coefficients(vel_air_bf, gyro, surfaces, rho):
    """SIM_Plane's C_L, C_D (lift and drag as liftCoeff/dragCoeff enter getForce), C_Y
    and the moment coefficients about the CG."""
    force, torque = sim_plane(vel_air_bf, gyro, *surfaces, rho)
    return _coefficients(force, torque, vel_air_bf, rho)


def _coefficients(force, torque, vel_air_bf, rho):
    u, _v, w = vel_air_bf
    alpha = math.atan2(w, u)
    qs = 0.5 * rho * float(np.dot(vel_air_bf, vel_air_bf)) * SIM["s"]
    cx, cy, cz = force / qs
    ca, sa = math.cos(alpha), math.sin(alpha)
    return {
        "C_L": cx * sa - cz * ca,
        "C_D": -cx * ca - cz * sa,
        "C_Y": cy,
        "C_l": torque[0] / (qs * SIM["b"]),
        "C_m": torque[1] / (qs * SIM["c"]),
        "C_n": torque[2] / (qs * SIM["b"]),
    }


# ------------------------------------------------------------------------- ours
@pytest.fixture(scope="module")
def sky():
    return vehicle_file.load("skywalker_2013")


@pytest.fixture(scope="module")
def env():
    """Still standard air on a flat Earth, at sea level with the ground far below."""
    std = environment.standard_env()
    params = std.params.copy()
    params[environment.E_GROUND_H_M] = -1000.0
    return environment.make_env(params, std.wind, std.thermals)


def _controls(vehicle, pwm):
    """Our controls for servo PWMs {channel: us}, through the vehicle's ArduPilot outputs."""
    u = C.DEFAULTS.copy()
    for ch, control, kind in vehicle.ardupilot_outputs:
        if ch in pwm:
            u[C.NAMES[control]] = ardupilot.pwm_to_control(pwm[ch], kind)
    return u


def _state(vel_air_bf, gyro, h_msl_m=0.0):
    x = np.zeros(S.NX)
    x[S.POS + 2] = -h_msl_m
    x[S.VEL : S.VEL + 3] = vel_air_bf
    x[S.ATT : S.ATT + 4] = frames.euler_to_quat(0.0, 0.0, 0.0)
    x[S.OMEGA : S.OMEGA + 3] = gyro
    x[S.AERO_DOMAIN_VAR] = -1.0
    x[S.GEAR_POS] = 1.0
    return x


def _evaluate(vehicle, env, vel_air_bf, gyro, pwm):
    x = _state(vel_air_bf, gyro)
    u = _controls(vehicle, pwm)
    dx = np.zeros(S.NX)
    out = np.zeros(D.N_OUT)
    status = D.evaluate(x, u, vehicle.model, env, dx, out)[0]
    assert status == 0, S.status_text(status)
    return out


def our_coefficients(vehicle, env, vel_air_bf, gyro, pwm):
    out = _evaluate(vehicle, env, vel_air_bf, gyro, pwm)
    force = out[D.O_FX_B_N : D.O_FZ_B_N + 1]
    torque = out[D.O_L_B_NM : D.O_N_B_NM + 1]
    return _coefficients(force, torque, vel_air_bf, out[D.O_RHO_KGPM3]), out[D.O_RHO_KGPM3]


def _velocity(v_mps, alpha, beta_sim):
    """Body air velocity with SIM_Plane's alpha = atan2(w, u) and beta = atan2(v, u)."""
    d = np.array([1.0, math.tan(beta_sim), math.tan(alpha)])
    return v_mps * d / np.linalg.norm(d)


def _inputs(pwm):
    """SIM_Plane's filtered_servo_angle of SERVO1, 2, 4 (a settled servo)."""
    return tuple((pwm.get(ch, 1500) - 1500) / 500.0 for ch in (1, 2, 4))


CASES = [
    # (gyro rad/s, {servo channel: pwm})
    ((0.0, 0.0, 0.0), {1: 1500, 2: 1500, 4: 1500}),
    ((0.3, -0.2, 0.15), {1: 1700, 2: 1350, 4: 1600}),
    ((-0.8, 0.5, -0.4), {1: 1100, 2: 1900, 4: 1250}),
    ((0.0, 0.0, 0.0), {1: 2000, 2: 1000, 4: 2000}),
]


def _compare(sky, env, alpha, beta, tol, v_mps=22.0):
    worst = {}
    for gyro, pwm in CASES:
        vel = _velocity(v_mps, alpha, beta)
        ours, rho = our_coefficients(sky, env, vel, gyro, pwm)
        ref = sim_coefficients(vel, gyro, _inputs(pwm), rho)
        for key, value in ref.items():
            err = abs(ours[key] - value)
            worst[key] = max(worst.get(key, 0.0), err)
            assert err <= tol[key], (
                f"alpha {math.degrees(alpha):.3f} deg, beta {math.degrees(beta):.3f} deg, "
                f"gyro {gyro}, pwm {pwm}: {key} ours {ours[key]:.9f}, SIM_Plane {value:.9f}"
            )
    return worst


EXACT = dict.fromkeys(("C_L", "C_D", "C_Y", "C_l", "C_m", "C_n"), 1e-9)


@pytest.mark.parametrize("alpha", [-0.3, -0.2, -0.1, -0.052, 0.1, 0.2, 0.3, 0.45, 0.4712, 0.6])
def test_exact_on_table_breakpoints_without_sideslip(sky, env, alpha):
    _compare(sky, env, alpha, 0.0, EXACT)


@pytest.mark.parametrize("beta_deg", [-20.0, -7.0, 0.0, 3.0, 12.0, 30.0])
def test_exact_at_zero_alpha_with_sideslip(sky, env, beta_deg):
    _compare(sky, env, 0.0, math.radians(beta_deg), EXACT)


def test_every_alpha_breakpoint_exact(sky, env):
    """All 710 breakpoints of the C_X and C_Z tables (-3.16 .. 3.16 rad), no sideslip."""
    m = sky.model
    col = tables.meta_axis_col(0, tables.AXIS_BP_OFF)
    off, n = m.tab_meta[0, col], m.tab_meta[0, tables.meta_axis_col(0, tables.AXIS_BP_LEN)]
    breakpoints = m.tab_bp[off : off + n]
    assert n == 710
    for alpha in breakpoints[np.abs(breakpoints) <= math.pi]:  # atan2 wraps beyond pi
        vel = 15.0 * np.array([math.cos(alpha), 0.0, math.sin(alpha)])
        ours, rho = our_coefficients(sky, env, vel, (0.0, 0.0, 0.0), {})
        ref = sim_coefficients(vel, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), rho)
        for key in ("C_L", "C_D", "C_m"):
            assert ours[key] == pytest.approx(ref[key], abs=1e-9), (alpha, key)


def _beta_ratio(alpha, beta):
    """(SIM_Plane's beta - ours) / ours for our beta = asin(v / V) at our alpha."""
    if beta == 0.0:
        return 1.0 / math.cos(alpha) - 1.0
    return (math.atan2(math.sin(beta), math.cos(beta) * math.cos(alpha)) - beta) / beta


def test_sideslip_tables(sky):
    """The three sideslip tables (C_Y, C_l, C_n) hold the ratio at every grid point, and
    SIM_Plane's beta equals ours there: atan2(v, u) = beta (1 + R)."""
    m = sky.model
    for i, scale in ((2, SIM["c_y_b"]), (3, SIM["c_l_b"]), (4, SIM["c_n_b"])):
        assert m.tab_scale[i] == scale
        assert m.tab_terms[i, 1] == aero.VAR_BETA  # the factor
        row = m.tab_meta[i]
        axes = []
        for a in range(2):
            off = row[tables.meta_axis_col(a, tables.AXIS_BP_OFF)]
            n = row[tables.meta_axis_col(a, tables.AXIS_BP_LEN)]
            axes.append(m.tab_bp[off : off + n])
        alphas, betas = axes
        assert np.allclose(np.degrees(alphas), np.arange(-80.0, 80.1, 5.0))
        assert np.allclose(np.degrees(betas), np.arange(-90.0, 90.1, 5.0))
        values = m.tab_val[row[tables.META_VAL_OFF] :][: len(alphas) * len(betas)]
        values = values.reshape(len(alphas), len(betas))
        for j, a in enumerate(alphas):
            for k, b in enumerate(betas):
                assert values[j, k] == pytest.approx(_beta_ratio(a, b), abs=1e-11)
                if abs(b) < 0.5 * math.pi:
                    v = np.array(
                        [math.cos(a) * math.cos(b), math.sin(b), math.sin(a) * math.cos(b)]
                    )
                    sim_beta = math.atan2(v[1], v[0])
                    assert b * (1.0 + values[j, k]) == pytest.approx(sim_beta, abs=1e-11)


UNSTALLED = dict.fromkeys(("C_L", "C_D", "C_Y", "C_l", "C_m", "C_n"), 1e-4)


@pytest.mark.parametrize("alpha_deg", [-15.0, -10.0, -5.3, -2.0, 1.7, 4.0, 8.6, 12.5, 17.0])
@pytest.mark.parametrize("beta_deg", [-12.0, -4.5, 0.0, 2.5, 9.0])
def test_unstalled_grid(sky, env, alpha_deg, beta_deg):
    """Between table breakpoints, with sideslip: within the interpolation error
    (C_X, C_Z linear on 0.004 rad: 4e-5; the sideslip ratio, PCHIP on 5 deg: 7e-5 rad)."""
    _compare(sky, env, math.radians(alpha_deg), math.radians(beta_deg), UNSTALLED)


STALL = dict.fromkeys(("C_L", "C_D", "C_Y", "C_l", "C_m", "C_n"), 1e-3)


@pytest.mark.parametrize(
    "alpha_deg", [-40.0, -25.0, -18.9, 21.0, 24.3, 26.2, 27.0, 27.7, 29.1, 33.0, 45.0, 70.0]
)
@pytest.mark.parametrize("beta_deg", [0.0, -6.0, 10.0])
def test_through_the_stall(sky, env, alpha_deg, beta_deg):
    _compare(sky, env, math.radians(alpha_deg), math.radians(beta_deg), STALL)


def test_stall_is_there(sky, env):
    """The sigmoid blend: C_L peaks near alpha_stall (27 deg) at 3.2 and falls to the
    flat plate's 2 sin^2 cos beyond; below alpha_stall - 0.8 rad it is held."""
    cl = {}
    for a in (0.3, 0.4, 0.4712, 0.55, 0.8, -0.3288, -0.5):
        ours, _ = our_coefficients(sky, env, _velocity(20.0, a, 0.0), (0.0, 0.0, 0.0), {})
        cl[a] = ours["C_L"]
    assert cl[0.4] == pytest.approx(3.2359, abs=1e-3)
    flat_plate = 2 * math.sin(0.4712) ** 2 * math.cos(0.4712)
    assert cl[0.4712] == pytest.approx(0.5 * (0.56 + 6.9 * 0.4712) + 0.5 * flat_plate, abs=1e-3)
    assert cl[0.8] == pytest.approx(2 * math.sin(0.8) ** 2 * math.cos(0.8), abs=1e-3)
    assert cl[-0.5] == pytest.approx(cl[-0.3288], abs=1e-9)


# ------------------------------------------------------------------ mass and thrust
def test_mass_and_inertia(sky):
    p = sky.model.params
    assert p[D.VP_MASS_KG] == SIM_MASS_KG
    assert list(p[D.VP_CG_B_M : D.VP_CG_B_M + 3]) == [0.0, 0.0, 0.0]
    # Aircraft::update_dynamics: gyro += rot_accel dt with rot_accel the torque itself.
    assert list(p[D.VP_IXX : D.VP_IYZ + 1]) == [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    assert list(p[D.VP_AERO_REF_B_M : D.VP_AERO_REF_B_M + 3]) == list(CG_OFFSET)
    assert (p[D.VP_S_M2], p[D.VP_B_M], p[D.VP_C_M]) == (SIM["s"], SIM["b"], SIM["c"])
    assert sky.model.tanks[:, 0].sum() == 0.0  # no fuel: the mass stays 2 kg


@pytest.mark.parametrize("pwm3", [1000, 1250, 1500, 1820, 2000])
@pytest.mark.parametrize("v_mps", [0.0, 10.0, 22.0, 30.0])
def test_thrust(sky, env, pwm3, v_mps):
    """thrust = filtered_servo_range(SERVO3) x mass g / hover_throttle along body x at
    the CG, at any airspeed."""
    out = _evaluate(sky, env, (v_mps, 0.0, 0.0), (0.0, 0.0, 0.0), {3: pwm3})
    expected = (pwm3 - 1000) / 1000.0 * THRUST_SCALE_N
    assert THRUST_SCALE_N == pytest.approx(28.019, abs=1e-12)
    assert out[D.O_THRUST_N] == pytest.approx(expected, abs=1e-12)
    assert out[D.O_PROP_FX_B_N] == pytest.approx(expected, abs=1e-12)
    prop = out[D.O_PROP_FY_B_N : D.O_PROP_N_B_NM + 1]
    assert np.all(prop == 0.0)


def test_default_servo_outputs(sky):
    assert sky.ardupilot_outputs == ardupilot.ARDUPLANE_OUTPUTS
    assert sky.px4_airframe == "1030_gazebo-classic_plane"


# ------------------------------------------------------------------------- trim
def _sim_trim(v_mps, rho):
    """Level flight of the transcription: alpha, elevator input, throttle."""
    g = GRAVITY_MSS
    z = np.array([0.0, 0.0, 0.5])

    def residual(z):
        alpha, elevator, throttle = z
        vel = v_mps * np.array([math.cos(alpha), 0.0, math.sin(alpha)])
        force, torque = sim_plane(vel, (0.0, 0.0, 0.0), 0.0, elevator, 0.0, rho)
        theta = alpha  # level flight
        fx = force[0] + throttle * THRUST_SCALE_N - SIM_MASS_KG * g * math.sin(theta)
        fz = force[2] + SIM_MASS_KG * g * math.cos(theta)
        return np.array([fx, fz, torque[1]])

    for _ in range(50):
        r = residual(z)
        jac = np.empty((3, 3))
        for j in range(3):
            dz = np.zeros(3)
            dz[j] = 1e-7
            jac[:, j] = (residual(z + dz) - r) / 1e-7
        z = z - np.linalg.solve(jac, r)
    assert np.max(np.abs(residual(z))) < 1e-9
    return z


def test_trim_at_22_mps_matches_sim_plane(sky, env):
    t = trim.trim(sky.model, env, 22.0, 0.0)
    rho = environment.air(0.0, env.params)[2]
    alpha, elevator, throttle = _sim_trim(22.0, rho)
    print(
        f"\nSIM_Plane trim at 22 m/s, sea level: alpha {math.degrees(alpha):.4f} deg, "
        f"elevator input {elevator:.5f}, throttle {throttle:.5f}; ours alpha "
        f"{math.degrees(t.alpha_rad):.4f} deg, pitch {t.u[C.U_PITCH]:.5f}, throttle "
        f"{t.u[C.U_THROTTLE]:.5f}"
    )
    assert t.residual < 1e-9
    assert math.degrees(t.alpha_rad) == pytest.approx(math.degrees(alpha), abs=1e-3)
    assert t.u[C.U_PITCH] == pytest.approx(elevator, abs=1e-4)  # pitch = SIM elevator
    assert t.u[C.U_THROTTLE] == pytest.approx(throttle, abs=1e-4)
    assert t.beta_rad == pytest.approx(0.0, abs=1e-9)


# ------------------------------------------------------------- the checks can fail
def _broken_copy(tmp_path, old, new):
    src = vehicle_file.resolve("skywalker_2013")
    for csv in src.parent.glob("skywalker_2013_*.csv"):
        shutil.copy(csv, tmp_path / csv.name)
    text = src.read_text()
    broken, n = re.subn(re.escape(old), new, text, count=1)
    assert n == 1, old
    path = tmp_path / src.name
    path.write_text(broken)
    return vehicle_file.load(path)


@pytest.mark.parametrize(
    "old, new",
    [
        ("coef = 0.716197243913529", "coef = -0.716197243913529"),  # c_l_deltaa sign
        ("aero_reference_m = [-0.15, 0.0, -0.05]", "aero_reference_m = [-0.02, 0.0, -0.05]"),
        ("pilot_sign = -1  # yaw", "pilot_sign = 1  # yaw"),
        ("scale = -0.98  # c_y_b", "scale = 0.98  # c_y_b"),
    ],
    ids=["aileron_sign", "cg_offset", "rudder_direction", "sideslip_table"],
)
def test_a_wrong_file_fails(tmp_path, env, old, new):
    broken = _broken_copy(tmp_path, old, new)
    with pytest.raises(AssertionError, match="SIM_Plane"):
        for alpha_deg in (0.0, 8.6):
            _compare(broken, env, math.radians(alpha_deg), math.radians(9.0), UNSTALLED)
