"""Rotations of sitl.physics.frames against independent constructions (seed 1.3, 2.2).

The references are built here from first principles with NumPy: elementary rotation
matrices for the 3-2-1 Euler sequence, Rodrigues' formula for a quaternion's axis and
angle, and a central difference for the quaternion rate. Tolerances are a few units of
rounding (1e-16 per operation, a few dozen operations) unless a formula is known to be
ill-conditioned, as Euler angles are near pitch +-90 deg, where the bound says why.
"""

import itertools
import math

import numpy as np
import pytest

from sitl.physics import frames as F

ROLLS = (-180.0, -135.0, -90.0, -30.0, 0.0, 10.0, 45.0, 90.0, 150.0, 180.0)
PITCHES = (-90.0, -89.9, -60.0, -30.0, -1.0, 0.0, 1.0, 30.0, 60.0, 89.9, 90.0)
YAWS = (-180.0, -150.0, -90.0, -45.0, 0.0, 30.0, 90.0, 135.0, 180.0)
GRID = list(itertools.product(ROLLS, PITCHES, YAWS))

RNG = np.random.default_rng(20240611)


def wrap(a):
    """Angle difference wrapped to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def rad(*deg):
    return tuple(math.radians(d) for d in deg)


def m3(c):
    return np.array(c, dtype=float).reshape(3, 3)


def rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def body_to_ned_reference(phi, theta, psi):
    """Body -> NED for the 3-2-1 sequence: yaw psi, then pitch theta, then roll phi."""
    return rz(psi) @ ry(theta) @ rx(phi)


def rodrigues(axis, angle):
    n = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return (
        np.eye(3) * math.cos(angle) + (1 - math.cos(angle)) * np.outer(n, n) + math.sin(angle) * k
    )


def random_quaternions(n):
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- Euler


@pytest.mark.parametrize("pitch", PITCHES)
def test_euler_to_dcm_is_yaw_pitch_roll_sequence(pitch):
    for roll, yaw in itertools.product(ROLLS, YAWS):
        e = rad(roll, pitch, yaw)
        np.testing.assert_allclose(
            m3(F.euler_to_dcm(*e)), body_to_ned_reference(*e), rtol=0, atol=1e-15
        )


@pytest.mark.parametrize("pitch", PITCHES)
def test_euler_to_dcm_equals_dcm_of_euler_quaternion(pitch):
    """Seed eq. 16 against eq. 26-29 followed by eq. 21 (transposed: body -> NED)."""
    for roll, yaw in itertools.product(ROLLS, YAWS):
        e = rad(roll, pitch, yaw)
        q = F.euler_to_quat(*e)
        assert abs(math.fsum(v * v for v in q) - 1.0) < 4e-16
        np.testing.assert_allclose(
            m3(F.quat_to_dcm(*q)), m3(F.euler_to_dcm(*e)), rtol=0, atol=2e-15
        )


def test_body_to_ned_direction_of_the_axes():
    """Eq. 16 maps body to NED: the nose of an airplane pitched up points up (d < 0)."""
    x_nose = m3(F.euler_to_dcm(*rad(0.0, 30.0, 0.0))) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(x_nose, [math.cos(math.radians(30.0)), 0.0, -0.5], atol=1e-16)
    # Yaw 90: the nose points east. Roll +30: the right wing goes down (d > 0).
    np.testing.assert_allclose(
        m3(F.euler_to_dcm(*rad(0.0, 0.0, 90.0))) @ [1.0, 0.0, 0.0], [0, 1, 0], atol=1e-16
    )
    y_wing = m3(F.euler_to_dcm(*rad(30.0, 0.0, 0.0))) @ [0.0, 1.0, 0.0]
    np.testing.assert_allclose(y_wing, [0.0, math.cos(math.radians(30.0)), 0.5], atol=1e-16)
    # The quaternion path agrees, and mat_vec / mat_t_vec are C v and C^T v.
    c = F.quat_to_dcm(*F.euler_to_quat(*rad(0.0, 30.0, 0.0)))
    np.testing.assert_allclose(F.mat_vec(c, 1.0, 0.0, 0.0), x_nose, atol=1e-16)
    np.testing.assert_allclose(F.mat_t_vec(c, *x_nose), [1.0, 0.0, 0.0], atol=1e-16)


def test_euler_quaternion_dcm_euler_round_trip():
    """Euler -> quaternion -> DCM -> Euler returns the angles on the whole grid.

    Off pitch +-90 deg: roll and yaw come from entries of size cos(theta), so their error
    is a few 1e-16 / cos(theta): 1.3e-13 rad at 89.9 deg. At exactly +-90 deg roll and yaw are
    not separable: the convention is roll 0 and yaw = psi - phi (pitch +90) or psi + phi
    (pitch -90), which describes the same rotation.
    """
    for roll, pitch, yaw in GRID:
        phi, theta, psi = rad(roll, pitch, yaw)
        c = F.quat_to_dcm(*F.euler_to_quat(phi, theta, psi))
        r_phi, r_theta, r_psi = F.dcm_to_euler(c)
        assert -math.pi < r_psi <= math.pi and -math.pi <= r_phi <= math.pi
        where = (roll, pitch, yaw, r_phi, r_theta, r_psi)
        if abs(pitch) == 90.0:
            assert r_phi == 0.0, where
            assert abs(r_theta - theta) < 1e-15, where
            expected_yaw = psi - phi if pitch > 0 else psi + phi
            assert abs(wrap(r_psi - expected_yaw)) < 1e-14, where
        else:
            tol = 1e-15 + 4e-16 / math.cos(theta)
            assert abs(r_theta - theta) < tol, where
            assert abs(wrap(r_phi - phi)) < tol, where
            assert abs(wrap(r_psi - psi)) < tol, where


def test_dcm_to_euler_recomposes_the_rotation_near_and_at_gimbal_lock():
    """Approaching pitch +-90 deg the angles must still describe the same rotation.

    Pitch 90 - 10^-k deg for k = 0..15 and exactly 90, from the quaternion (whose DCM
    carries rounding noise of 1e-16 in the vanishing entries). Separate roll and yaw
    cannot be better than ~1e-16 / cos(theta), and lumping them (roll 0) costs
    ~2 cos(theta), so no method beats ~sqrt(1e-16) = 1e-8 at the switch-over; elsewhere
    the error is far smaller (asserted on the grid test above).
    """
    worst = 0.0
    for roll, yaw, sign, k in itertools.product(
        range(-180, 181, 30), range(-180, 181, 30), (1.0, -1.0), range(17)
    ):
        pitch = sign * (90.0 - (10.0**-k if k < 16 else 0.0))
        e = rad(roll, pitch, yaw)
        for c in (F.quat_to_dcm(*F.euler_to_quat(*e)), F.euler_to_dcm(*e)):
            angles = F.dcm_to_euler(c)
            assert all(math.isfinite(a) for a in angles)
            worst = max(worst, np.abs(m3(F.euler_to_dcm(*angles)) - m3(c)).max())
    assert worst < 1e-8


def test_quaternion_dcm_quaternion_round_trip():
    """Random rotations and the grid's: DCM -> quaternion (Shepperd) gives q back, up
    to the sign (q and -q are one rotation; dcm_to_quat returns q0 >= 0)."""
    qs = list(random_quaternions(2000)) + [F.euler_to_quat(*rad(*g)) for g in GRID]
    qs += [(1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0, 0, 0, 1.0)]
    for q in qs:
        q = np.asarray(q, dtype=float)
        c = F.quat_to_dcm(*q)
        cm = m3(c)
        np.testing.assert_allclose(cm @ cm.T, np.eye(3), atol=2e-15)
        assert abs(np.linalg.det(cm) - 1.0) < 2e-15
        back = np.array(F.dcm_to_quat(c))
        assert back[0] >= 0.0
        sign = 1.0 if q[0] > 0.0 else -1.0 if q[0] < 0.0 else np.sign(q @ back)
        np.testing.assert_allclose(back, sign * q, rtol=0, atol=2e-15)


def test_quaternion_dcm_matches_rodrigues():
    """q = (cos(a/2), sin(a/2) n) turns vectors by a about n (body -> P, active)."""
    for _ in range(500):
        n = RNG.normal(size=3)
        a = RNG.uniform(-math.pi, math.pi)
        u = n / np.linalg.norm(n)
        q = (math.cos(0.5 * a), *(math.sin(0.5 * a) * u))
        np.testing.assert_allclose(m3(F.quat_to_dcm(*q)), rodrigues(n, a), atol=2e-15)


def test_quat_mul_composes_rotations():
    a, b = random_quaternions(2)
    c_ab = m3(F.quat_to_dcm(*F.quat_mul(*a, *b)))
    np.testing.assert_allclose(c_ab, m3(F.quat_to_dcm(*a)) @ m3(F.quat_to_dcm(*b)), atol=2e-15)
    np.testing.assert_allclose(
        m3(F.mat_mul(F.quat_to_dcm(*a), F.quat_to_dcm(*b))), c_ab, atol=2e-15
    )


def test_quat_derivative_matches_finite_difference_of_body_rotation():
    """q(t + h) = q(t) * (cos(|w| h / 2), sin(|w| h / 2) w / |w|) for body rates w.

    The central difference has truncation ~h^2 |w|^3 / 24 ~ 1e-11 and rounding
    ~1e-16 / h ~ 1e-11 for h = 1e-5 and |w| ~ 2 rad/s. Premultiplying (the rotation in
    the reference frame, the usual sign mistake) differs by O(|w|) ~ 1.
    """
    h = 1e-5
    for q in random_quaternions(200):
        w = RNG.uniform(-2.0, 2.0, size=3)
        rate = np.linalg.norm(w)

        def turned(dt, q=q, w=w, rate=rate):
            d = (math.cos(0.5 * rate * dt), *(math.sin(0.5 * rate * dt) * w / rate))
            return np.array(F.quat_mul(*q, *d))

        fd = (turned(h) - turned(-h)) / (2.0 * h)
        np.testing.assert_allclose(F.quat_derivative(*q, *w), fd, rtol=0, atol=1e-10)
        # The rotation the difference describes is a turn about the BODY axis w.
        c1 = m3(F.quat_to_dcm(*turned(1e-3)))
        np.testing.assert_allclose(
            c1, m3(F.quat_to_dcm(*q)) @ rodrigues(w, rate * 1e-3), atol=2e-15
        )


def test_quat_normalize():
    np.testing.assert_allclose(F.quat_normalize(2.0, 0.0, 0.0, 0.0), (1, 0, 0, 0), atol=0)
    np.testing.assert_allclose(F.quat_normalize(1.0, 1.0, 1.0, 1.0), (0.5,) * 4, atol=1e-16)
    assert F.quat_normalize(0.0, 0.0, 0.0, 0.0) == (1.0, 0.0, 0.0, 0.0)
    assert F.quat_normalize(math.nan, 0.0, 0.0, 0.0) == (1.0, 0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- wind axes


def test_wind_to_body_maps_wind_x_to_the_air_relative_velocity():
    """Seed eq. 5, 6: alpha = atan2(w, u), beta = asin(v / V); eq. 43 (corrected) then
    maps the wind x-axis onto (u, v, w) / V. Wind z lies in the body x-z plane (the
    plane of symmetry) and the frame is right-handed; u < 0 cases cover |alpha| > 90."""
    vels = [RNG.normal(size=3) * RNG.uniform(0.1, 300.0) for _ in range(1000)]
    vels += [np.array(v, dtype=float) for v in ((50, 0, 0), (50, 0, 5), (50, 5, 0), (-3, 1, 2))]
    for vb in vels:
        u, v, w = vb
        speed = np.linalg.norm(vb)
        alpha, beta = math.atan2(w, u), math.asin(v / speed)
        c = m3(F.dcm_wind_to_body(alpha, beta))
        np.testing.assert_allclose(c @ [speed, 0.0, 0.0], vb, rtol=0, atol=1e-15 * speed * 4)
        np.testing.assert_allclose(c @ c.T, np.eye(3), atol=2e-15)
        assert abs(np.linalg.det(c) - 1.0) < 2e-15
        assert c[1, 2] == 0.0  # wind z has no body y component
        assert c[2, 2] >= 0.0 or abs(alpha) > 0.5 * math.pi
    # The simple cases by hand: pure alpha turns about body y, pure beta about body z.
    a = math.radians(10.0)
    np.testing.assert_allclose(m3(F.dcm_wind_to_body(a, 0.0)), ry(-a), atol=1e-16)
    np.testing.assert_allclose(m3(F.dcm_wind_to_body(0.0, a)), rz(a), atol=1e-16)


# ----------------------------------------------------------------------------- points


def test_points_body_local_round_trip():
    """Seed eq. 8 and its inverse eq. 9, with the CG off the body reference point."""
    for _ in range(300):
        c = F.quat_to_dcm(*random_quaternions(1)[0])
        cg_b = tuple(RNG.normal(size=3))
        cg_n = tuple(RNG.normal(size=3) * 1000.0)
        pb = RNG.normal(size=3) * 10.0
        pn = F.point_body_to_local(c, *pb, cg_b, cg_n)
        np.testing.assert_allclose(
            pn, np.array(cg_n) + m3(c) @ (pb - np.array(cg_b)), rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(F.point_local_to_body(c, *pn, cg_b, cg_n), pb, atol=1e-12)
        np.testing.assert_allclose(F.point_body_to_local(c, *cg_b, cg_b, cg_n), cg_n, atol=0)
    # A point 2 m ahead of the CG of an airplane pitched up 30 deg is 1 m above it.
    c = F.euler_to_dcm(*rad(0.0, 30.0, 0.0))
    pn = F.point_body_to_local(c, 2.5, 0.0, 0.1, (0.5, 0.0, 0.1), (0.0, 0.0, -100.0))
    np.testing.assert_allclose(pn, (math.sqrt(3.0), 0.0, -101.0), atol=1e-14)


def test_cross():
    np.testing.assert_array_equal(F.cross(1.0, 0.0, 0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    for _ in range(100):
        a, b = RNG.normal(size=(2, 3))
        np.testing.assert_allclose(F.cross(*a, *b), np.cross(a, b), atol=1e-15)


# ----------------------------------------------------------------------------- compiled


def _interpreted(f):
    return getattr(f, "py_func", f)


def _sample_calls():
    """(kernel, args) pairs over the grid and random inputs."""
    calls = []
    for roll, pitch, yaw in GRID[::3]:
        e = rad(roll, pitch, yaw)
        q = F.euler_to_quat(*e)
        c = F.quat_to_dcm(*q)
        calls += [
            (F.euler_to_quat, e),
            (F.euler_to_dcm, e),
            (F.quat_to_dcm, q),
            (F.dcm_to_quat, (c,)),
            (F.dcm_to_euler, (c,)),
            (F.dcm_to_euler, (F.euler_to_dcm(*e),)),
        ]
    for _ in range(200):
        q = tuple(random_quaternions(1)[0])
        w = tuple(RNG.normal(size=3))
        c = F.quat_to_dcm(*q)
        c2 = F.quat_to_dcm(*random_quaternions(1)[0])
        v = tuple(RNG.normal(size=3) * 100.0)
        cg_b, cg_n = tuple(RNG.normal(size=3)), tuple(RNG.normal(size=3) * 1e3)
        ab = (RNG.uniform(-math.pi, math.pi), RNG.uniform(-0.5 * math.pi, 0.5 * math.pi))
        calls += [
            (F.quat_normalize, tuple(2.0 * np.array(q))),
            (F.quat_mul, q + tuple(random_quaternions(1)[0])),
            (F.quat_derivative, q + w),
            (F.quat_to_dcm, q),
            (F.dcm_to_quat, (c,)),
            (F.dcm_to_euler, (c,)),
            (F.mat_vec, (c, *v)),
            (F.mat_t_vec, (c, *v)),
            (F.mat_mul, (c, c2)),
            (F.mat_transpose, (c,)),
            (F.cross, w + v),
            (F.dcm_wind_to_body, ab),
            (F.point_body_to_local, (c, *v, cg_b, cg_n)),
            (F.point_local_to_body, (c, *v, cg_b, cg_n)),
        ]
    return calls


def test_compiled_equals_interpreted():
    """Every kernel of sitl.physics.frames gives the same numbers compiled and as plain Python
    (relative to max(1, |value|), 1e-14: a few roundings apart at most)."""
    checked = set()
    for f, args in _sample_calls():
        got = np.asarray(f(*args), dtype=float)
        ref = np.asarray(_interpreted(f)(*args), dtype=float)
        assert got.shape == ref.shape
        err = np.abs(got - ref) / np.maximum(1.0, np.abs(ref))
        assert err.max() <= 1e-14, (f, args, got, ref)
        checked.add(f)
    kernels = {
        getattr(F, n)
        for n in dir(F)
        if callable(getattr(F, n)) and hasattr(getattr(F, n), "py_func")
    }
    assert kernels <= checked, f"kernels not compared here: {kernels - checked}"
