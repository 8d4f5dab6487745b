"""Landing gear (sitl/physics/gear.py): geometry, friction, and a C172 on its wheels.

The whole-airplane tests integrate a rigid body of their own (RK4 at dt = 1/120 s, flat
non-rotating Earth, gravity 9.80665 m/s^2, the C172's mass 852.75 kg and principal
inertia Ixx 2066.9, Iyy 1876.8, Izz 3424.2 kg m^2 about the body reference point = CG,
no aerodynamics), with the gear of JSBSim's c172p (``C172_GEAR`` below, as written for
vehicles/c172.toml). ``gear_state_step`` runs once per step before the four stages.
"""

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import run_interpreted

from sitl.physics import gear as G
from sitl.physics.frames import (
    cross,
    dcm_to_euler,
    euler_to_quat,
    mat_t_vec,
    mat_vec,
    quat_derivative,
    quat_normalize,
    quat_to_dcm,
)
from sitl.physics.jit import entry_kernel
from sitl.runtime.config import ConfigError, Section, load_toml

DT = 1.0 / 120.0
MASS_KG = 852.75
IXX, IYY, IZZ = 2066.9, 1876.8, 3424.2
GRAVITY = 9.80665
WEIGHT_N = MASS_KG * GRAVITY
CG0 = (0.0, 0.0, 0.0)
NOSE, LEFT, RIGHT, PROP, TAIL, LTIP, RTIP = range(7)

C172_GEAR = """
[[gear]]
name = "NOSE"
kind = "wheel"
position_m = [1.24249234, 0.0340468085, 1.45387979]
spring_npm = 26269.0253
damper_nspm = 8756.34176
mu_static = 0.8
mu_kinetic = 0.5
mu_rolling = 0.02
brake_group = "none"
max_steer_deg = 10.0
relaxation_m = 0.51

[[gear]]
name = "LEFT_MAIN"
kind = "wheel"
position_m = [-0.40850766, -1.05815319, 1.35227979]
spring_npm = 78807.0759
damper_nspm = 23350.2447
mu_static = 0.8
mu_kinetic = 0.5
mu_rolling = 0.02
brake_group = "left"
relaxation_m = 0.32

[[gear]]
name = "RIGHT_MAIN"
kind = "wheel"
position_m = [-0.40850766, 1.12624681, 1.35227979]
spring_npm = 78807.0759
damper_nspm = 23350.2447
mu_static = 0.8
mu_kinetic = 0.5
mu_rolling = 0.02
brake_group = "right"
relaxation_m = 0.32

[[gear]]
name = "NOSE_SKID"
kind = "propeller"
position_m = [2.02735234, 0.0340468085, 0.282939787]
spring_npm = 291878.059
damper_nspm = 8000.0
mu_static = 0.2
mu_kinetic = 0.2
stick_damper_nspm = 4000.0

[[gear]]
name = "TAIL_SKID"
kind = "tail"
position_m = [-3.70542766, 0.0340468085, 0.755379787]
spring_npm = 291878.059
damper_nspm = 8000.0
mu_static = 0.2
mu_kinetic = 0.2
stick_damper_nspm = 4000.0

[[gear]]
name = "LEFT_TIP"
kind = "wing_tip"
position_m = [-0.0275076596, -5.42187319, -0.550180213]
spring_npm = 291878.059
damper_nspm = 8000.0
mu_static = 0.2
mu_kinetic = 0.2
stick_damper_nspm = 4000.0

[[gear]]
name = "RIGHT_TIP"
kind = "wing_tip"
position_m = [-0.0275076596, 5.48996681, -0.550180213]
spring_npm = 291878.059
damper_nspm = 8000.0
mu_static = 0.2
mu_kinetic = 0.2
stick_damper_nspm = 4000.0
"""


def load_text(tmp_path, text, cg=CG0, name="vehicle.toml"):
    path = tmp_path / name
    path.write_text(text)
    top = Section(load_toml(path), path)
    gear = G.load_gear(top.sections("gear"), cg)
    top.close()
    return gear


@pytest.fixture(scope="module")
def c172():
    return G.load_gear(_parse(C172_GEAR).sections("gear")).contacts


# ----------------------------------------------------------------------------- integrator


@entry_kernel
def _deriv(x, dx, contacts, ground, gs, ctrl, push_n, out):
    c = quat_to_dcm(x[6], x[7], x[8], x[9])
    u, v, w = x[3], x[4], x[5]
    p, q, r = x[10], x[11], x[12]
    fx, fy, fz, l, m, n, wow, scrape, bottom = G.gear_forces(
        (x[0], x[1], x[2]),
        c,
        (u, v, w),
        (p, q, r),
        CG0,
        ctrl[0],
        ctrl[1],
        ctrl[2],
        ctrl[3],
        0.0,
        ground,
        contacts,
        gs,
        out,
    )
    fx += push_n
    gx, gy, gz = mat_t_vec(c, 0.0, 0.0, GRAVITY)
    cx, cy, cz = cross(p, q, r, u, v, w)
    dx[0], dx[1], dx[2] = mat_vec(c, u, v, w)
    dx[3] = fx / MASS_KG + gx - cx
    dx[4] = fy / MASS_KG + gy - cy
    dx[5] = fz / MASS_KG + gz - cz
    dx[6], dx[7], dx[8], dx[9] = quat_derivative(x[6], x[7], x[8], x[9], p, q, r)
    hx, hy, hz = cross(p, q, r, IXX * p, IYY * q, IZZ * r)
    dx[10] = (l - hx) / IXX
    dx[11] = (m - hy) / IYY
    dx[12] = (n - hz) / IZZ
    return wow, scrape, bottom


@entry_kernel
def simulate(x, gs, n_steps, contacts, ground, ctrl, push_n, traj, fn_peak, out, prev):
    """RK4 steps of x (13: NED position, body velocity, q_b2n, body rates) in place, or
    AB2 steps (Heun first) when prev (14: the previous derivative and a valid flag) has
    a length; records the states in traj (n_steps, 13), the largest normal force per
    contact in fn_peak, and returns the OR of the wow, scrape and bottom masks."""
    k1 = np.empty(13)
    k2 = np.empty(13)
    k3 = np.empty(13)
    k4 = np.empty(13)
    tmp = np.empty(13)
    none = out[:0]
    wow_all = 0
    scrape_all = 0
    bottom_all = 0
    for i in range(n_steps):
        c = quat_to_dcm(x[6], x[7], x[8], x[9])
        G.gear_state_step(
            gs,
            (x[0], x[1], x[2]),
            c,
            (x[3], x[4], x[5]),
            (x[10], x[11], x[12]),
            CG0,
            ctrl[0],
            ctrl[1],
            ctrl[2],
            ctrl[3],
            0.0,
            ground,
            contacts,
        )
        _deriv(x, k1, contacts, ground, gs, ctrl, push_n, none)
        if prev.shape[0] == 0:
            tmp[:] = x + 0.5 * DT * k1
            _deriv(tmp, k2, contacts, ground, gs, ctrl, push_n, none)
            tmp[:] = x + 0.5 * DT * k2
            _deriv(tmp, k3, contacts, ground, gs, ctrl, push_n, none)
            tmp[:] = x + DT * k3
            _deriv(tmp, k4, contacts, ground, gs, ctrl, push_n, none)
            x[:] = x + DT / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        elif prev[13] == 0.0:
            tmp[:] = x + DT * k1
            _deriv(tmp, k2, contacts, ground, gs, ctrl, push_n, none)
            x[:] = x + 0.5 * DT * (k1 + k2)
        else:
            x[:] = x + DT * (1.5 * k1 - 0.5 * prev[:13])
        if prev.shape[0] != 0:
            prev[:13] = k1
            prev[13] = 1.0
        x[6], x[7], x[8], x[9] = quat_normalize(x[6], x[7], x[8], x[9])
        wow, scrape, bottom = _deriv(x, tmp, contacts, ground, gs, ctrl, push_n, out)
        wow_all |= wow
        scrape_all |= scrape
        bottom_all |= bottom
        for k in range(contacts.shape[0]):
            fn_peak[k] = max(fn_peak[k], out[k, G.GO_NORMAL_N])
        traj[i, :] = x
    return wow_all, scrape_all, bottom_all


class Airplane:
    """The test rigid body on the C172's gear."""

    def __init__(self, contacts, ground, x, ab2=False):
        self.contacts, self.ground, self.x = contacts, ground, np.array(x, dtype=float)
        self.gs = G.new_gear_state(len(contacts))
        self.out = np.zeros((len(contacts), G.N_GEAR_OUT))
        self.fn_peak = np.zeros(len(contacts))
        self.ctrl = np.zeros(4)  # brake left, brake right, parking brake, steering
        self.push_n = 0.0
        self.t = 0.0
        self.masks = [0, 0, 0]
        self.prev = np.zeros(14 if ab2 else 0)

    def run(self, seconds):
        n = int(round(seconds / DT))
        traj = np.empty((n, 13))
        masks = simulate(
            self.x,
            self.gs,
            n,
            self.contacts,
            self.ground,
            self.ctrl,
            self.push_n,
            traj,
            self.fn_peak,
            self.out,
            self.prev,
        )
        self.masks = [a | b for a, b in zip(self.masks, masks, strict=True)]
        self.t += n * DT
        return traj

    def euler_deg(self, x=None):
        x = self.x if x is None else x
        return np.degrees(dcm_to_euler(quat_to_dcm(*x[6:10])))

    def forces(self):
        """(body force, moment, masks) of the current state; fills self.out."""
        c = quat_to_dcm(*self.x[6:10])
        r = G.gear_forces(
            tuple(self.x[0:3]),
            c,
            tuple(self.x[3:6]),
            tuple(self.x[10:13]),
            CG0,
            *self.ctrl,
            0.0,
            self.ground,
            self.contacts,
            self.gs,
            self.out,
        )
        return np.array(r[0:3]), np.array(r[3:6]), r[6:9]


def place(
    contacts,
    phi_deg=0.0,
    theta_deg=0.0,
    psi_deg=0.0,
    clearance_m=0.1,
    normal=None,
    ground_vel_n=(0.0, 0.0, 0.0),
    wheels_only=True,
):
    """State with the lowest contact (of the wheels, or of all) clearance_m above the plane
    through the NED origin with upward normal ``normal``, moving at ground_vel_n (NED)."""
    n = np.array((0.0, 0.0, -1.0) if normal is None else normal, dtype=float)
    n /= np.linalg.norm(n)
    q = euler_to_quat(*np.radians((phi_deg, theta_deg, psi_deg)))
    c = np.array(quat_to_dcm(*q)).reshape(3, 3)
    rows = contacts[:3] if wheels_only else contacts
    heights = (c @ rows[:, 0:3].T).T @ n
    x = np.zeros(13)
    x[0:3] = (clearance_m - heights.min()) * n
    x[3:6] = c.T @ np.array(ground_vel_n, dtype=float)
    x[6:10] = q
    return x


# ----------------------------------------------------------------------------- loading


def test_c172_section_loads(c172):
    assert c172.shape == (7, G.N_GEAR_FIELDS)
    kinds = c172[:, G.G_KIND].astype(int).tolist()
    assert kinds == [
        G.KIND_WHEEL,
        G.KIND_WHEEL,
        G.KIND_WHEEL,
        G.KIND_PROPELLER,
        G.KIND_TAIL,
        G.KIND_WING_TIP,
        G.KIND_WING_TIP,
    ]
    assert c172[:, G.G_BRAKE_GROUP].astype(int).tolist()[:3] == [0, 1, 2]
    assert math.isclose(c172[NOSE, G.G_MAX_STEER_RAD], math.radians(10.0))
    assert np.all(np.isinf(c172[:, G.G_MAX_COMPRESSION_M]))  # JSBSim has no stroke
    # defaults: anchor spring = strut spring, anchor damper 0.06 s x anchor spring
    assert c172[LEFT, G.G_STICK_SPRING_NPM] == c172[LEFT, G.G_SPRING_NPM]
    assert math.isclose(c172[LEFT, G.G_STICK_DAMPER_NSPM], 0.06 * 78807.0759)
    assert c172[TAIL, G.G_STICK_DAMPER_NSPM] == 4000.0
    assert c172[LEFT, G.G_VK_ROLL_MPS] == G.DEFAULT_VK_ROLL_MPS
    # 1 lbf/ft = 14.593902937206 N/m: 5400 lbf/ft and 1600 lbf s/ft
    assert abs(c172[LEFT, G.G_SPRING_NPM] - 5400 * 14.593902937206) < 1e-3
    assert abs(c172[LEFT, G.G_DAMPER_NSPM] - 1600 * 14.593902937206) < 1e-3


BASE_WHEEL = """
[[gear]]
kind = "wheel"
position_m = [0.0, 0.0, 1.3]
spring_npm = 5000.0
damper_nspm = 100.0
mu_static = 0.8
mu_kinetic = 0.5
mu_rolling = 0.02
"""


@pytest.mark.parametrize(
    "old, new, key, value",
    [
        ("spring_npm = 5000.0", "spring_npm = 0.0", "gear[0].spring_npm", 0.0),
        ("spring_npm = 5000.0", "spring_npm = -1.0", "gear[0].spring_npm", -1.0),
        ("mu_static = 0.8", "mu_static = -0.1", "gear[0].mu_static", -0.1),
        ("mu_kinetic = 0.5", "mu_kinetic = -0.5", "gear[0].mu_kinetic", -0.5),
        ("mu_rolling = 0.02", "mu_rolling = -0.02", "gear[0].mu_rolling", -0.02),
        ("mu_kinetic = 0.5", "mu_kinetic = 0.9", "gear[0].mu_kinetic", 0.9),
        ("damper_nspm = 100.0", "damper_nspm = -100.0", "gear[0].damper_nspm", -100.0),
        ("[0.0, 0.0, 1.3]", "[0.0, 0.0, -0.2]", "gear[0].position_m", [0.0, 0.0, -0.2]),
        ('kind = "wheel"', 'kind = "ski"', "gear[0].kind", "ski"),
        (
            "mu_rolling = 0.02",
            'mu_rolling = 0.02\nbrake_group = "both"',
            "gear[0].brake_group",
            "both",
        ),
        ("mu_rolling = 0.02", "mu_rolling = 0.02\nspring_lbpft = 3.0", "gear[0].spring_lbpft", 3.0),
    ],
)
def test_bad_gear_rejected(tmp_path, old, new, key, value):
    assert old in BASE_WHEEL
    with pytest.raises(ConfigError) as e:
        load_text(tmp_path, BASE_WHEEL.replace(old, new, 1), name="bad.toml")
    assert e.value.key == key and e.value.value == value
    assert "bad.toml" in str(e.value) and key in str(e.value) and repr(value) in str(e.value)


def test_wheel_must_be_below_the_cg(tmp_path):
    """z not below the CG (body FRD: z_wheel <= z_cg) fails; a scrape point may be above."""
    load_text(tmp_path, BASE_WHEEL, cg=(0.0, 0.0, 1.2))
    for cg_z in (1.3, 1.4):
        with pytest.raises(ConfigError, match="below the CG") as e:
            load_text(tmp_path, BASE_WHEEL, cg=(0.0, 0.0, cg_z))
        assert e.value.key == "gear[0].position_m"
    tip = BASE_WHEEL.replace('kind = "wheel"', 'kind = "wing_tip"').replace(
        "mu_rolling = 0.02\n", ""
    )
    assert load_text(tmp_path, tip, cg=(0.0, 0.0, 1.4)).contacts.shape == (1, G.N_GEAR_FIELDS)


# ----------------------------------------------------------------------------- unit tests


def single(kind=G.KIND_WHEEL, pos=(1.0, 2.0, 1.5), spring=10000.0, damper=0.0, **fields):
    row = np.zeros((1, G.N_GEAR_FIELDS))
    row[0, 0:3] = pos
    row[0, G.G_KIND] = kind
    row[0, G.G_SPRING_NPM] = spring
    row[0, G.G_DAMPER_NSPM] = damper
    row[0, G.G_MU_STATIC] = 0.8
    row[0, G.G_MU_KINETIC] = 0.5
    row[0, G.G_MU_ROLLING] = 0.02
    row[0, G.G_MAX_COMPRESSION_M] = math.inf
    row[0, G.G_STICK_SPRING_NPM] = spring
    row[0, G.G_STICK_DAMPER_NSPM] = 0.06 * spring
    row[0, G.G_VK_ROLL_MPS] = 0.1
    row[0, G.G_VK_SLIDE_MPS] = 0.05
    for name, value in fields.items():
        row[0, getattr(G, name)] = value
    return row


def forces(
    contacts,
    pos,
    c,
    vel=(0.0, 0.0, 0.0),
    omega=(0.0, 0.0, 0.0),
    cg=CG0,
    ctrl=(0, 0, 0, 0),
    ground=None,
    gs=None,
    h_ref=0.0,
):
    ground = G.plane_ground(len(contacts), 0.0) if ground is None else ground
    gs = G.new_gear_state(len(contacts)) if gs is None else gs
    out = np.zeros((len(contacts), G.N_GEAR_OUT))
    r = G.gear_forces(
        tuple(pos),
        c,
        tuple(vel),
        tuple(omega),
        tuple(cg),
        *map(float, ctrl),
        h_ref,
        ground,
        contacts,
        gs,
        out,
    )
    return np.array(r[0:3]), np.array(r[3:6]), r[6:9], out


LEVEL = quat_to_dcm(1.0, 0.0, 0.0, 0.0)


def test_level_compression_and_moment_by_hand():
    """A contact at body (1, 2, 1.5) m, CG (0.2, -0.1, 0.3) m, level, 0.01 m into the
    ground: F_b = (0, 0, -K 0.01); r' = (0.8, 2.1, 1.19); M = r' x F = (-2.1 K 0.01,
    +0.8 K 0.01, 0): a push up on the right wing rolls left, ahead of the CG pitches up.
    The seed's eq. 94-96 give the opposite signs."""
    k = 10000.0
    cg = (0.2, -0.1, 0.3)
    con = single(spring=k)
    pos = (0.0, 0.0, -(1.5 - 0.3) + 0.01)  # contact 0.01 m below the ground (D = 0)
    f, m, (wow, scrape, bottom), out = forces(con, pos, LEVEL, cg=cg)
    assert (wow, scrape, bottom) == (1, 0, 0)
    assert out[0, G.GO_COMPRESSION_M] == pytest.approx(0.01, abs=1e-12)
    np.testing.assert_allclose(f, (0.0, 0.0, -100.0), atol=1e-9)
    np.testing.assert_allclose(m, (-2.1 * 100.0, 0.8 * 100.0, 0.0), atol=1e-9)
    assert m[0] < 0.0 and m[1] > 0.0


def test_moment_is_r_cross_f_with_friction_and_rotation():
    """Random attitudes, velocities, rates, sloped ground: the moment is (compressed
    contact point - CG) x force, with the compressed point r - delta e_z."""
    rng = np.random.default_rng(3)
    cg = (0.1, -0.05, 0.2)
    pos_b = np.array((0.7, -1.1, 1.4))
    con = single(pos=pos_b, spring=50000.0, damper=2000.0, G_MAX_STEER_RAD=0.3)
    checked = 0
    for _ in range(200):
        e = rng.uniform((-0.3, -0.3, -3.0), (0.3, 0.3, 3.0))
        c = quat_to_dcm(*euler_to_quat(*e))
        normal = G.slope_normal(rng.uniform(0.0, 0.1), rng.uniform(-3.0, 3.0))
        ground = G.plane_ground(1, 10.0, normal, point_ne_m=(3.0, -2.0))
        vel = rng.normal(0.0, 1.0, 3)
        omega = rng.normal(0.0, 0.3, 3)
        pos = rng.normal(0.0, 0.05, 3) + (3.0, -2.0, -10.0 - 1.2)
        ctrl = (rng.uniform(), rng.uniform(), 0.0, rng.uniform(-1, 1))
        f, m, (wow, _, _), out = forces(con, pos, c, vel, omega, cg, ctrl, ground)
        if not wow:
            continue
        checked += 1
        r = pos_b - cg - np.array((0.0, 0.0, out[0, G.GO_COMPRESSION_M]))
        np.testing.assert_allclose(m, np.cross(r, f), rtol=1e-12, atol=1e-9)
        assert f[2] < 0.0 or out[0, G.GO_NORMAL_N] == 0.0
    assert checked > 50


def test_compression_is_along_the_strut_to_the_ground():
    """Pitched, rolled and yawed over level ground at D = 0: moving the extended point up
    the strut (body z) by the reported compression puts it on the ground. The seed's
    eq. 78 as printed (+C31 term, no z_c^B) gives another number."""
    cg = (0.15, -0.05, 0.25)
    r_b = np.array((1.2, -0.9, 1.45))
    con = single(pos=r_b, spring=1e4)
    for phi, theta, psi in ((0.1, 0.15, 0.7), (-0.2, -0.1, -2.0), (0.0, 0.3, 0.0)):
        c9 = quat_to_dcm(*euler_to_quat(phi, theta, psi))
        c = np.array(c9).reshape(3, 3)
        pos = np.array((0.5, -0.3, 0.03 - c[2] @ (r_b - cg)))  # 3 cm vertically into it
        _, _, (wow, _, _), out = forces(con, pos, c9, cg=cg)
        delta = out[0, G.GO_COMPRESSION_M]
        assert wow == 1 and delta > 0.0
        compressed = pos + c @ (r_b - cg - (0.0, 0.0, delta))
        assert abs(compressed[2]) < 1e-12
        # eq. 78 as printed, z_r = 0: z_g - (z_r - z_c + C31 dx - C32 dy) / C33
        dx, dy = r_b[0] - cg[0], r_b[1] - cg[1]
        seed = r_b[2] - (0.0 - pos[2] + c[2, 0] * dx - c[2, 1] * dy) / c[2, 2]
        assert abs(seed - delta) > 0.01


def test_sloped_ground_compression_and_normal_force():
    """On a plane of slope 10 deg with the airplane level, the strut compression is the
    vertical (body z) distance from the extended point to the plane, and the normal force
    K delta / cos(10 deg) acts along the plane's normal."""
    slope = math.radians(10.0)
    normal = G.slope_normal(slope, 0.0)
    ground = G.plane_ground(1, 0.0, normal)  # through the origin, descending northward
    con = single(pos=(0.0, 0.0, 1.0), spring=20000.0)
    pos = (2.0, 0.0, -1.0)  # extended point at (2, 0, 0); the ground there is at D = 2 tan
    f, _m, _, out = forces(con, pos, LEVEL, ground=ground)
    delta = -2.0 * math.tan(slope)
    assert delta < 0.0 and out[0, G.GO_NORMAL_N] == 0.0  # above the descending plane
    pos = (-2.0, 0.0, -1.0)
    f, _m, _, out = forces(con, pos, LEVEL, ground=ground)
    delta = 2.0 * math.tan(slope)
    assert out[0, G.GO_COMPRESSION_M] == pytest.approx(delta, rel=1e-12)
    fn = 20000.0 * delta / math.cos(slope)
    assert out[0, G.GO_NORMAL_N] == pytest.approx(fn, rel=1e-12)
    # at rest the anchor is not set yet (gear_state zero): no friction
    np.testing.assert_allclose(f, fn * np.array(normal), rtol=1e-12, atol=1e-9)


def test_compression_rate_includes_rotation():
    """The compression rate equals the time derivative of the compression along a motion
    with body rates (eq. 79 would see only the CG's down velocity, here zero)."""
    con = single(pos=(2.0, -1.0, 1.5), spring=10000.0, damper=500.0)
    c0 = np.array(quat_to_dcm(*euler_to_quat(0.05, 0.08, 0.4))).reshape(3, 3)
    omega = np.array((0.3, -0.4, 0.2))
    vel = np.array((5.0, 1.0, 0.0))
    pos0 = np.array((0.0, 0.0, -1.25))

    def state(t):  # constant body rates and velocity: C0 exp(W t), series to t^3
        w = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
        c = c0 @ (np.eye(3) + w * t + w @ w * t * t / 2 + w @ w @ w * t**3 / 6)
        pos = pos0 + c0 @ (vel * t + w @ vel * t * t / 2 + w @ w @ vel * t**3 / 6)
        return pos, tuple(c.ravel())

    h = 1e-5
    pos, c = state(0.0)
    _, _, _, out = forces(con, pos, c, vel, omega)
    rate = out[0, G.GO_RATE_MPS]
    d_plus = forces(con, *state(h), vel, omega)[3][0, G.GO_COMPRESSION_M]
    d_minus = forces(con, *state(-h), vel, omega)[3][0, G.GO_COMPRESSION_M]
    assert out[0, G.GO_COMPRESSION_M] > 0.0
    assert rate == pytest.approx((d_plus - d_minus) / (2 * h), rel=1e-6, abs=1e-8)
    assert abs(rate - vel @ c0[2] / c0[2, 2]) > 0.1  # the CG-only rate is far off


def test_never_pulls():
    """Extending faster than the spring can follow: zero normal force, not negative."""
    con = single(pos=(0.0, 0.0, 1.0), spring=10000.0, damper=5000.0)
    pos = (0.0, 0.0, -1.0 + 0.01)
    f, m, (wow, _, _), out = forces(con, pos, LEVEL, vel=(0.0, 0.0, -1.0))
    assert wow == 1 and out[0, G.GO_NORMAL_N] == 0.0
    np.testing.assert_array_equal(f, 0.0)
    np.testing.assert_array_equal(m, 0.0)
    f, *_ = forces(con, pos, LEVEL, vel=(0.0, 0.0, 0.01))
    assert f[2] == pytest.approx(-(100.0 + 50.0))


def test_bottoming_and_tire_in_series():
    con = single(
        pos=(0.0, 0.0, 1.0), spring=10000.0, G_MAX_COMPRESSION_M=0.05, G_BOTTOM_SPRING_NPM=1e6
    )
    f, _, (_, _, bottom), _ = forces(con, (0.0, 0.0, -1.0 + 0.04), LEVEL)
    assert bottom == 0 and f[2] == pytest.approx(-400.0)
    f, _, (_, _, bottom), _ = forces(con, (0.0, 0.0, -1.0 + 0.06), LEVEL)
    assert bottom == 1 and f[2] == pytest.approx(-(600.0 + 1e6 * 0.01))
    tire = single(
        pos=(0.0, 0.0, 1.0),
        spring=10000.0,
        G_TIRE_SPRING_NPM=10000.0,
        G_MAX_COMPRESSION_M=0.05,
        G_BOTTOM_SPRING_NPM=1e6,
    )
    f, _, (_, _, bottom), _ = forces(tire, (0.0, 0.0, -1.0 + 0.06), LEVEL)
    assert bottom == 0 and f[2] == pytest.approx(-300.0)  # half the stroke on the strut


def test_kinetic_friction_brakes_and_relief():
    """Sliding above V_k: side friction mu_k F_n (times the relief of a rolling tire);
    rolling friction mu_roll F_n unbraked, eq. 89 braked (left and right groups apart)."""
    k = 10000.0
    pos = (0.0, 0.0, -1.0 + 0.1)
    fn = k * 0.1
    for group, ctrl, b in (
        (G.BRAKE_LEFT, (0.6, 0.0, 0, 0), 0.6),
        (G.BRAKE_LEFT, (0.0, 0.6, 0, 0), 0.0),
        (G.BRAKE_RIGHT, (0.0, 0.6, 0, 0), 0.6),
        (G.BRAKE_RIGHT, (0.3, 0.0, 1.0, 0), 1.0),
        (G.BRAKE_NONE, (1.0, 1.0, 1.0, 0), 0.0),
    ):
        con = single(pos=(0.0, 0.0, 1.0), spring=k, G_BRAKE_GROUP=group)
        _, _, _, out = forces(con, pos, LEVEL, vel=(5.0, 0.0, 0.0), ctrl=ctrl)
        mu = 0.02 + b * (0.5 - 0.02)
        assert out[0, G.GO_ROLL_N] == pytest.approx(-mu * fn, rel=1e-12), (group, ctrl)
    con = single(pos=(0.0, 0.0, 1.0), spring=k)
    _, _, _, out = forces(con, pos, LEVEL, vel=(0.0, 2.0, 0.0))
    assert out[0, G.GO_SIDE_N] == pytest.approx(-0.5 * fn)
    assert out[0, G.GO_ROLL_N] == 0.0
    relief = single(pos=(0.0, 0.0, 1.0), spring=k, G_SIDE_RELIEF=0.4)
    _, _, _, out = forces(relief, pos, LEVEL, vel=(6.0, 8.0, 0.0))  # rho = 0.6
    _, _, _, out0 = forces(con, pos, LEVEL, vel=(6.0, 8.0, 0.0))
    assert out[0, G.GO_SIDE_N] == pytest.approx(-0.5 * (1.0 - 0.4 * 0.6) * fn, rel=1e-12)
    assert out[0, G.GO_ROLL_N] == pytest.approx(-0.02 * fn, rel=1e-12)
    # without relief, rolling plus side friction exceed mu_k F_n: scaled onto the circle
    scale = 0.5 / math.hypot(0.5, 0.02)
    assert out0[0, G.GO_SIDE_N] == pytest.approx(-0.5 * fn * scale, rel=1e-12)
    assert out0[0, G.GO_ROLL_N] == pytest.approx(-0.02 * fn * scale, rel=1e-12)
    # below the threshold the seed's text: proportional to -v / V_k
    _, _, _, out = forces(con, pos, LEVEL, vel=(0.0, 0.05, 0.0))
    assert out[0, G.GO_SIDE_N] == pytest.approx(-0.5 * fn * 0.05 / 0.1)


def test_steering_turns_the_rolling_direction():
    """Right pedal: the nose wheel's rolling direction turns right (toward body +y), so a
    wheel moving straight ahead slides to its left and the side force pushes right."""
    k = 10000.0
    con = single(pos=(1.0, 0.0, 1.0), spring=k, G_MAX_STEER_RAD=math.radians(10.0))
    pos = (0.0, 0.0, -1.0 + 0.1)
    f, m, _, out = forces(con, pos, LEVEL, vel=(5.0, 0.0, 0.0), ctrl=(0, 0, 0, 1.0))
    s10, c10 = math.sin(math.radians(10)), math.cos(math.radians(10))
    assert out[0, G.GO_U_MPS] == pytest.approx(5.0 * c10)
    assert out[0, G.GO_V_MPS] == pytest.approx(-5.0 * s10)
    assert out[0, G.GO_SIDE_N] > 0.0 and f[1] > 0.0 and m[2] > 0.0  # yaw right


def roll_wheel(con, vel_n, seconds, dt, ctrl=(0.0, 0.0, 0.0, 0.0), depth=0.05):
    """A single wheel (contact at body (0, 0, 1)) moved at a constant NED velocity over
    level ground, gear_state_step every dt; returns (gear_state, out) at the end."""
    gs = G.new_gear_state(1)
    ground = G.plane_ground(1, 0.0)
    out = np.zeros((1, G.N_GEAR_OUT))
    pos = np.array((0.0, 0.0, -1.0 + depth))
    vel = np.array(vel_n, dtype=float)
    for _ in range(int(round(seconds / dt))):
        args = (tuple(pos), LEVEL, tuple(vel), (0.0, 0.0, 0.0), CG0, *ctrl, 0.0, ground, con)
        G.gear_state_step(gs, *args)
        pos = pos + vel * dt
    G.gear_forces(
        tuple(pos), LEVEL, tuple(vel), (0.0, 0.0, 0.0), CG0, *ctrl, 0.0, ground, con, gs, out
    )
    return gs, out


def test_rolling_tire_cornering_force():
    """A wheel with relaxation length sigma rolling at a constant slip angle settles to
    the side force K sigma tan(alpha), the same for any step (the brush solution is
    exact within a step); without a relaxation length the side deflection grows until
    the tire slides at mu_k F_n."""
    k, sigma = 1e5, 0.3  # anchor spring = strut spring
    con = single(pos=(0.0, 0.0, 1.0), spring=1e5, G_RELAXATION_M=sigma)
    alpha = math.radians(1.0)
    vel = (20.0, 20.0 * math.tan(alpha), 0.0)
    want = -k * sigma * math.tan(alpha)
    for dt in (1.0 / 120.0, 1.0 / 30.0, 1.0 / 1000.0):
        gs, out = roll_wheel(con, vel, 2.0, dt)
        assert gs[G.GS_STUCK] == G.STUCK_SIDE
        assert out[0, G.GO_SIDE_N] == pytest.approx(want, rel=1e-6), dt
    stiff = single(pos=(0.0, 0.0, 1.0), spring=1e5)  # sigma = 0: holds, then slides
    gs, out = roll_wheel(stiff, vel, 2.0, 1.0 / 120.0)
    assert gs[G.GS_STUCK] == 0.0
    scale = 0.5 / math.hypot(0.5, 0.02)  # with the rolling friction, on the circle
    assert out[0, G.GO_SIDE_N] == pytest.approx(-0.5 * 1e5 * 0.05 * scale, rel=1e-12)


def test_stick_release_and_grip_again():
    """A stuck contact pulled beyond mu_s F_n slips (kinetic friction in the forces and a
    released state), grips again a step later once slow, anchored where it is then."""
    k = 1e5
    con = single(pos=(0.0, 0.0, 1.0), spring=k, G_BRAKE_GROUP=G.BRAKE_LEFT)
    fn = k * 0.05
    pos = (0.0, 0.0, -1.0 + 0.05)
    ground = G.plane_ground(1, 0.0)
    gs = G.new_gear_state(1)
    args = (pos, LEVEL, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), CG0, 1.0, 0.0, 0.0, 0.0, 0.0, ground, con)
    G.gear_state_step(gs, *args)
    assert gs[G.GS_STUCK] == G.STUCK_SIDE | G.STUCK_ROLL  # braked: both directions
    assert tuple(gs[0:2]) == (0.0, 0.0)
    gs[G.GS_REF_N_M] = -0.01  # 1 cm behind: 0.01 k = 1000 N < 0.8 F_n = 4000 N: holds
    f, *_ = forces(con, pos, LEVEL, ctrl=(1, 0, 0, 0), gs=gs)
    assert f[0] == pytest.approx(-1000.0)
    gs[G.GS_REF_N_M] = -0.05  # 5000 N > 4000 N: slips; at rest kinetic friction is 0
    f, *_ = forces(con, pos, LEVEL, ctrl=(1, 0, 0, 0), gs=gs)
    assert f[0] == 0.0
    G.gear_state_step(gs, *args)
    assert gs[G.GS_STUCK] == 0.0
    G.gear_state_step(gs, *args)
    assert gs[G.GS_STUCK] == G.STUCK_SIDE | G.STUCK_ROLL and tuple(gs[0:2]) == (0.0, 0.0)
    # brake released: the wheel rolls (sticks sideways only)
    free = args[:5] + (0.0,) + args[6:]
    G.gear_state_step(gs, *free)
    assert gs[G.GS_STUCK] == G.STUCK_SIDE
    del fn


def test_tail_strike_sets_scrape_bit(c172):
    """Static kernel call: level on the wheels no scrape; pitched up 12 deg on the mains
    the tail skid is in the ground: bit TAIL of the scrape mask (and of the wow mask)."""
    ground = G.plane_ground(len(c172), 0.0)
    x = place(c172, theta_deg=2.66, clearance_m=-0.04)
    _, _, (wow, scrape, _), _ = forces(c172, x[0:3], quat_to_dcm(*x[6:10]), ground=ground)
    assert wow == 0b111 and scrape == 0
    x = place(c172, theta_deg=12.0, clearance_m=-0.03)
    _, _, (wow, scrape, _), out = forces(c172, x[0:3], quat_to_dcm(*x[6:10]), ground=ground)
    assert scrape == 1 << TAIL and wow == (1 << LEFT) | (1 << RIGHT) | (1 << TAIL)
    assert out[TAIL, G.GO_NORMAL_N] > 0.0
    tail_n = G.contact_point_n(c172, TAIL, tuple(x[0:3]), quat_to_dcm(*x[6:10]), CG0)
    assert tail_n[2] > 0.0  # below the ground (D = 0)


def test_tail_strike_landing(c172):
    """Touching down tail first at 11 deg pitch and 1.5 m/s sink: the tail skid scrapes,
    forces stay finite, the airplane drops onto its wheels and the scrape ends."""
    ground = G.plane_ground(len(c172), 0.0)
    x = place(
        c172, theta_deg=11.0, clearance_m=0.02, ground_vel_n=(25.0, 0.0, 1.5), wheels_only=False
    )
    a = Airplane(c172, ground, x)
    traj = a.run(0.5)
    assert a.masks[1] == 1 << TAIL
    assert np.isfinite(traj).all() and np.isfinite(a.fn_peak).all()
    assert a.fn_peak[TAIL] < 10 * WEIGHT_N
    a.run(4.0)
    _, _, (wow, scrape, _) = a.forces()
    assert scrape == 0 and wow == 0b111
    print(f"\ntail strike: peak tail force {a.fn_peak[TAIL]:.0f} N")


# ----------------------------------------------------------------------------- airplane


def test_parked_static_equilibrium(c172):
    """Dropped from 0.1 m with the parking brake set, 62 s: it settles; after the first
    2 s the CG drifts < 1 cm and no coordinate varies by more than 1 mm; the static pitch
    and compressions are plausible; the normal forces carry the weight within 0.1 %."""
    ground = G.plane_ground(len(c172), 0.0)
    a = Airplane(c172, ground, place(c172, theta_deg=3.5, clearance_m=0.1))
    a.ctrl[2] = 1.0
    traj = a.run(62.0)
    after = traj[int(2.0 / DT) :]
    drift = np.hypot(after[:, 0] - after[0, 0], after[:, 1] - after[0, 1]).max()
    ptp = np.ptp(after[:, 0:3], axis=0)
    f, m, (wow, scrape, _) = a.forces()
    phi, theta, psi = a.euler_deg()
    comp = a.out[:3, G.GO_COMPRESSION_M]
    fn_sum = a.out[:, G.GO_NORMAL_N].sum()
    print(
        f"\nparked: drift {drift * 1e3:.3f} mm, ptp {ptp * 1e3} mm, pitch {theta:.3f} deg,"
        f" roll {phi:.3f} deg, compressions {comp} m, sum F_n / W - 1 {fn_sum / WEIGHT_N - 1:.2e}"
    )
    assert drift < 0.01
    assert ptp.max() < 0.001
    assert wow == 0b111 and scrape == 0
    assert 1.5 < theta < 3.6  # 3.52 deg on extended struts; the nose strut is softer
    assert abs(phi) < 0.5
    assert 0.03 < comp[NOSE] < 0.15 and np.all((0.02 < comp[1:]) & (comp[1:] < 0.08))
    assert abs(fn_sum / WEIGHT_N - 1.0) < 1e-3
    # the ground holds the airplane: total ground force is the weight, straight up
    c = np.array(quat_to_dcm(*a.x[6:10])).reshape(3, 3)
    np.testing.assert_allclose(c @ f, (0.0, 0.0, -WEIGHT_N), atol=1e-3 * WEIGHT_N)
    assert np.abs(m).max() < 1.0
    assert np.abs(a.x[3:6]).max() < 1e-4 and np.abs(a.x[10:13]).max() < 1e-4


def slope_start(c172, psi_deg, slope_deg=2.0):
    normal = G.slope_normal(math.radians(slope_deg), 0.0)  # downhill toward north
    ground = G.plane_ground(len(c172), 0.0, normal)
    psi = math.radians(psi_deg)
    x = place(
        c172,
        phi_deg=slope_deg * math.sin(psi),
        theta_deg=2.66 - slope_deg * math.cos(psi),
        psi_deg=psi_deg,
        clearance_m=0.03,
        normal=normal,
    )
    return Airplane(c172, ground, x)


@pytest.mark.parametrize("psi_deg", [0.0, 90.0, 225.0])
def test_braked_on_slope_stays(c172, psi_deg):
    """On a 2 deg slope, facing downhill, across and uphill-diagonal, with the parking
    brake: after settling (2 s) it moves less than 1 cm in 60 s."""
    a = slope_start(c172, psi_deg)
    a.ctrl[2] = 1.0
    traj = a.run(62.0)
    after = traj[int(2.0 / DT) :]
    drift = np.hypot(after[:, 0] - after[0, 0], after[:, 1] - after[0, 1]).max()
    print(f"\nslope, heading {psi_deg} deg, braked: drift {drift * 1e3:.3f} mm in 60 s")
    assert drift < 0.01
    assert np.abs(a.x[3:6]).max() < 1e-4


def test_unbraked_rolls_down_the_slope(c172):
    """Facing downhill without brakes it rolls down at about g (sin 2 deg - mu_roll cos)."""
    a = slope_start(c172, 0.0)
    traj = a.run(10.0)
    i2 = int(2.0 / DT)
    north = traj[-1, 0] - traj[i2, 0]
    accel = 9.80665 * (math.sin(math.radians(2.0)) - 0.02 * math.cos(math.radians(2.0)))
    expected = 0.5 * accel * (10.0**2 - 2.0**2)
    print(f"\nslope unbraked: {north:.3f} m north in 2..10 s, expected about {expected:.3f} m")
    assert north > 3.0
    assert abs(north / expected - 1.0) < 0.1
    assert abs(traj[-1, 1] - traj[i2, 1]) < 0.05 * north  # straight down


def test_touchdown_700_fpm(c172):
    """Main wheels first at 5 deg pitch, 20 m/s, 3.56 m/s (700 ft/min) sink; brakes from
    2 s: the struts compress beyond static and rebound, the forces stay finite, and it
    comes to rest upright at the static attitude."""
    ground = G.plane_ground(len(c172), 0.0)
    x = place(c172, theta_deg=5.0, clearance_m=0.02, ground_vel_n=(20.0, 0.0, 3.56))
    a = Airplane(c172, ground, x)
    steps, comp = [], []
    for _ in range(60):  # the first 0.5 s step by step, with the compressions
        steps.append(a.run(DT))
        a.forces()
        comp.append(a.out[:3, G.GO_COMPRESSION_M].copy())
    comp_max = np.max(comp, axis=0)
    traj = np.concatenate(steps + [a.run(1.5)])
    a.ctrl[0:2] = 1.0
    traj = np.concatenate([traj, a.run(28.0)])
    f, m, (wow, scrape, bottom) = a.forces()
    comp_rest = a.out[:3, G.GO_COMPRESSION_M]
    phi, theta, psi = a.euler_deg()
    print(
        f"\ntouchdown: peak F_n {a.fn_peak[:3].round(0)} N ({a.fn_peak.max() / WEIGHT_N:.1f} W),"
        f" max compression {comp_max.round(4)} m, at rest {comp_rest.round(4)} m,"
        f" roll {phi:.3f} pitch {theta:.3f} heading {psi:.3f} deg,"
        f" rolled {a.x[0]:.1f} m"
    )
    assert np.isfinite(traj).all() and np.isfinite(a.fn_peak).all()
    assert a.fn_peak.max() < 20 * WEIGHT_N
    assert np.all(comp_max[1:] > 1.2 * comp_rest[1:])  # the mains compress, then rebound
    assert a.masks[1] == 0  # nothing scraped
    assert np.abs(a.x[3:6]).max() < 1e-3 and np.abs(a.x[10:13]).max() < 1e-3
    assert abs(phi) < 1.0 and abs(theta - 2.66) < 1.0
    assert wow == 0b111 and scrape == 0 and bottom == 0


@pytest.mark.parametrize(
    "name, phi_deg, theta_deg, vel_n",
    [
        ("touchdown", 0.0, 5.0, (20.0, 0.0, 3.56)),
        ("wing tip", 60.0, 0.0, (0.0, 0.0, 2.0)),
        ("tail", 0.0, 11.0, (25.0, 0.0, 1.5)),
    ],
)
def test_stable_with_ab2(c172, name, phi_deg, theta_deg, vel_n):
    """The C172 gear with AB2 (Heun first), the project's default integrator, at 1/120 s:
    hard touch-downs on the wheels, a wing tip and the tail stay finite and end at rest
    on the wheels, parked with the brakes."""
    ground = G.plane_ground(len(c172), 0.0)
    x = place(c172, phi_deg, theta_deg, clearance_m=0.02, ground_vel_n=vel_n, wheels_only=False)
    a = Airplane(c172, ground, x, ab2=True)
    a.run(1.0)
    a.ctrl[0:2] = 1.0
    traj = a.run(19.0)
    _, _, (wow, scrape, _) = a.forces()
    phi, theta, _psi = a.euler_deg()
    print(
        f"\nAB2 {name}: peak F_n {a.fn_peak.round(0)} N, at rest roll {phi:.3f} pitch {theta:.3f}"
    )
    assert np.isfinite(traj).all() and a.fn_peak.max() < 30 * WEIGHT_N
    assert wow == 0b111 and scrape == 0
    assert np.abs(a.x[3:6]).max() < 1e-3 and np.abs(a.x[10:13]).max() < 1e-3
    assert abs(phi) < 1.0 and abs(theta - 2.66) < 1.0


def rolling_start(c172, speed_mps=10.0):
    ground = G.plane_ground(len(c172), 0.0)
    x = place(c172, theta_deg=2.66, clearance_m=-0.04, ground_vel_n=(speed_mps, 0.0, 0.0))
    a = Airplane(c172, ground, x)
    a.push_n = 1500.0
    a.run(1.0)
    return a


@pytest.mark.parametrize("side, sign", [("left", -1.0), ("right", 1.0)])
def test_differential_braking_turns_toward_braked_side(c172, side, sign):
    """Rolling at 10 m/s with a constant 1500 N forward push, one brake full, pedals
    neutral: the airplane yaws toward the braked side (and, both brakes off, goes straight)."""
    a = rolling_start(c172)
    r0 = a.x[12]
    a.ctrl[0 if side == "left" else 1] = 1.0
    traj = a.run(3.0)
    r = traj[:, 12]
    psi = a.euler_deg()[2]
    print(
        f"\n{side} brake: yaw rate at 1, 2, 3 s {r[[119, 239, 359]].round(4)} rad/s,"
        f" heading {psi:.2f} deg"
    )
    assert abs(r0) < 1e-3
    assert sign * r[119:].min() > 0.05
    assert sign * psi > 10.0
    straight = rolling_start(c172)
    traj = straight.run(3.0)
    assert np.abs(traj[:, 12]).max() < 1e-3 and abs(straight.euler_deg()[2]) < 0.5


def test_nose_wheel_steering_sign(c172):
    """Right pedal (steering command +1) at 10 m/s yaws right; left pedal yaws left."""
    for steer in (1.0, -1.0):
        a = rolling_start(c172)
        a.ctrl[3] = steer
        traj = a.run(2.0)
        assert steer * traj[60:, 12].min() > 0.05


# ----------------------------------------------------------------------------- compiled


INTERPRETED = """
import sys
import numba
import numpy as np
assert numba.config.DISABLE_JIT
sys.path.insert(0, sys.argv[2])
import test_gear as T
np.save(sys.argv[1], T.comparison_run())
"""


def comparison_run():
    """Kernel outputs on random states and a touchdown trajectory, as one flat array."""
    contacts = G.load_gear(_parse(C172_GEAR).sections("gear")).contacts
    rng = np.random.default_rng(11)
    normal = G.slope_normal(0.05, 0.7)
    ground = G.plane_ground(len(contacts), 100.0, normal, point_ne_m=(1.0, 2.0))
    rows = []
    out = np.zeros((len(contacts), G.N_GEAR_OUT))
    for _ in range(60):
        e = rng.uniform((-0.4, -0.3, -3.1), (0.4, 0.4, 3.1))
        c = quat_to_dcm(*euler_to_quat(*e))
        pos = (1.0 + rng.normal(0, 0.2), 2.0 + rng.normal(0, 0.2), -1.25 + rng.normal(0, 0.1))
        vel = tuple(rng.normal(0.0, (3.0, 0.3, 0.5)))
        omega = tuple(rng.normal(0.0, 0.2, 3))
        ctrl = tuple(rng.uniform(0.0, 1.0, 3)) + (rng.uniform(-1, 1),)
        gs = np.zeros(len(contacts) * G.N_GEAR_STATE_PER_CONTACT)
        for k in range(len(contacts)):
            j = k * G.N_GEAR_STATE_PER_CONTACT
            gs[j + G.GS_REF_N_M] = pos[0] + rng.normal(0, 0.02)
            gs[j + G.GS_REF_E_M] = pos[1] + rng.normal(0, 0.02)
            gs[j + G.GS_STUCK] = float(rng.integers(0, 4))
            gs[j + G.GS_SIDE_M] = rng.normal(0, 0.01)
        r = G.gear_forces(pos, c, vel, omega, CG0, *ctrl, 0.0 + 100.0, ground, contacts, gs, out)
        rows += [np.array(r, dtype=float), out.ravel().copy()]
        G.gear_state_step(gs, pos, c, vel, omega, CG0, *ctrl, 100.0, ground, contacts)
        rows.append(gs.copy())
    level = G.plane_ground(len(contacts), 0.0)
    x = place(contacts, theta_deg=5.0, clearance_m=0.02, ground_vel_n=(20.0, 1.0, 3.56))
    a = Airplane(contacts, level, x)
    a.ctrl[:] = (0.3, 0.8, 0.0, 0.2)
    rows.append(a.run(0.5).ravel())
    rows.append(a.gs.copy())
    return np.concatenate(rows)


def _parse(text):
    import tomllib

    return Section(tomllib.loads(text), "c172 gear (test)")


def test_compiled_equals_interpreted(tmp_path):
    """The kernels and the test integrator compiled (here) and with NUMBA_DISABLE_JIT=1
    (a subprocess) agree to 1e-12 relative to max(1, |value|)."""
    result = tmp_path / "interpreted.npy"
    run_interpreted("-c", INTERPRETED, result, Path(__file__).parent, timeout=600)
    want = np.load(result)
    got = comparison_run()
    assert got.shape == want.shape and np.isfinite(got).all()
    assert hasattr(G.gear_forces, "py_func")  # this side really is compiled
    err = np.abs(got - want) / np.maximum(1.0, np.abs(want))
    print(f"\ncompiled vs interpreted: max relative difference {err.max():.1e}")
    assert err.max() <= 1e-12
