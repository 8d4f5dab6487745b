"""Tests for sitl.physics.environment.geodesy: published vectors, round trips, frames,
gravitation, JIT parity."""

import math

import numpy as np
import pytest

from sitl.physics import frames
from sitl.physics.environment import geodesy as g
from sitl.physics.environment.geodesy import (
    WGS84_A_M,
    WGS84_F,
    WGS84_J2,
    WGS84_MU_M3PS2,
    WGS84_OMEGA_RADPS,
)

A = WGS84_A_M
F = WGS84_F
SIDEREAL_DAY_S = 86164.0905


def py(fn):
    """Interpreted version of a kernel (the function itself when JIT is disabled)."""
    return getattr(fn, "py_func", fn)


def geodetic_error_m(lat_ref, lon_ref, h_ref, lat, lon, h, a_m=A, f=F):
    """Largest of north, east and up position errors in metres."""
    m_m, n_m = py(g.radii_of_curvature)(lat_ref, a_m, f)
    dlon = math.remainder(lon - lon_ref, 2.0 * math.pi)
    north = abs(lat - lat_ref) * (m_m + h_ref)
    east = abs(dlon) * (n_m + h_ref) * math.cos(lat_ref)
    return max(north, east, abs(h - h_ref))


# --------------------------------------------------------------------------- published


PUBLISHED = [
    (42.0, -82.0, 200.0, (660675.2518, -4700948.6832, 4245737.6622)),
    (27.99, 86.93, 8820.0, (302271.4327, 5635928.3675, 2979666.1349)),
]


@pytest.mark.parametrize("lat_deg, lon_deg, h_m, xyz_ref", PUBLISHED)
def test_published_vectors(lat_deg, lon_deg, h_m, xyz_ref):
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    xyz = g.geodetic_to_ecef(lat, lon, h_m, A, F)
    assert np.max(np.abs(np.subtract(xyz, xyz_ref))) < 1e-3
    lat2, lon2, h2 = g.ecef_to_geodetic(*xyz_ref, A, F)
    # the published ECEF values are rounded to 0.1 mm, so allow 1 mm
    assert geodetic_error_m(lat, lon, h_m, lat2, lon2, h2) < 1e-3


# --------------------------------------------------------------------------- round trip

LATS_DEG = [
    -90.0,
    -89.9999,
    -89.0,
    -75.0,
    -45.0,
    -30.0,
    -10.0,
    -1e-6,
    0.0,
    1e-6,
    10.0,
    35.26,
    45.0,
    60.0,
    80.0,
    89.0,
    89.9999,
    90.0,
]
LONS_DEG = [-180.0, -135.0, -90.0, -0.5, 0.0, 45.0, 90.0, 179.9999, 180.0]
HS_M = [-10e3, -1e3, -1.0, 0.0, 1.0, 100.0, 10e3, 100e3, 500e3, 1000e3]


def worst_round_trip_m(a_m, f, fn):
    worst = 0.0
    for lat_deg in LATS_DEG:
        for lon_deg in LONS_DEG:
            for h_m in HS_M:
                lat, lon = math.radians(lat_deg), math.radians(lon_deg)
                xyz = g.geodetic_to_ecef(lat, lon, h_m, a_m, f)
                lat2, lon2, h2 = fn(*xyz, a_m, f)
                assert math.isfinite(lat2) and math.isfinite(lon2) and math.isfinite(h2)
                err = geodetic_error_m(lat, lon, h_m, lat2, lon2, h2, a_m, f)
                worst = max(worst, err)
    return worst


@pytest.mark.parametrize("f", [F, 0.0, 1.0 / 150.0], ids=["wgs84", "sphere", "flatter"])
def test_round_trip_grid(f):
    worst = worst_round_trip_m(A, f, g.ecef_to_geodetic)
    print(f"worst geodetic round-trip error (f={f:.6g}): {worst:.3e} m")
    assert worst < 1e-4  # 0.1 mm; 1 mm is the requirement


def test_round_trip_random():
    rng = np.random.default_rng(1)
    lat = np.arcsin(rng.uniform(-1.0, 1.0, 3000))
    lon = rng.uniform(-math.pi, math.pi, 3000)
    h = rng.uniform(-10e3, 1000e3, 3000)
    worst = 0.0
    for la, lo, hh in zip(lat, lon, h, strict=True):
        xyz = g.geodetic_to_ecef(la, lo, hh, A, F)
        worst = max(worst, geodetic_error_m(la, lo, hh, *g.ecef_to_geodetic(*xyz, A, F)))
    assert worst < 1e-4


def test_exact_pole_and_axis():
    b = A * (1.0 - F)
    for sign in (1.0, -1.0):
        for h_m in (-10e3, 0.0, 1000e3):
            lat, lon, h = g.ecef_to_geodetic(0.0, 0.0, sign * (b + h_m), A, F)
            assert lat == sign * math.pi / 2
            assert lon == 0.0
            assert abs(h - h_m) < 1e-6
    # equator, exactly in the plane z = 0
    lat, lon, h = g.ecef_to_geodetic(0.0, -(A + 5.0), 0.0, A, F)
    assert lat == 0.0 and abs(lon + math.pi / 2) < 1e-15 and abs(h - 5.0) < 1e-6


def test_centre_region_is_finite():
    for xyz in [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1e4, 2e4, 1e4), (3e4, 0, 0)]:
        for f in (F, 0.0):
            out = g.ecef_to_geodetic(*xyz, A, f)
            assert all(math.isfinite(v) for v in out)


def test_against_iterative_reference():
    """Independent check: Newton iteration on the foot point, run to convergence."""
    e2 = F * (2 - F)
    rng = np.random.default_rng(7)
    for _ in range(200):
        x, y, z = rng.normal(size=3)
        r = A + rng.uniform(-10e3, 1000e3)
        x, y, z = np.array([x, y, z]) * r / math.sqrt(x * x + y * y + z * z)
        p = math.hypot(x, y)
        lat = math.atan2(z, p * (1 - e2))
        for _ in range(20):
            n = A / math.sqrt(1 - e2 * math.sin(lat) ** 2)
            lat = math.atan2(z + e2 * n * math.sin(lat), p)
        n = A / math.sqrt(1 - e2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - n
        lat2, lon2, h2 = g.ecef_to_geodetic(x, y, z, A, F)
        assert geodetic_error_m(lat, math.atan2(y, x), h, lat2, lon2, h2) < 1e-4


# --------------------------------------------------------------------------- geocentric


def test_geocentric_latitude_and_spherical():
    for lat_deg in (-90.0, -45.0, 0.0, 30.0, 89.9999, 90.0):
        lat = math.radians(lat_deg)
        psi = g.geocentric_latitude(lat, 0.0, A, F)
        if abs(lat_deg) < 90.0:
            assert abs(psi - math.atan((1 - F) ** 2 * math.tan(lat))) < 1e-14
        else:
            assert abs(psi - lat) < 1e-15
        xyz = g.geodetic_to_ecef(lat, 0.3, 1234.0, A, F)
        r, lon, lat_gc = g.ecef_to_spherical(*xyz)
        assert abs(lat_gc - g.geocentric_latitude(lat, 1234.0, A, F)) < 1e-14
        assert abs(r - math.sqrt(sum(c * c for c in xyz))) < 1e-8
        back = g.spherical_to_ecef(r, lon, lat_gc)
        assert np.max(np.abs(np.subtract(back, xyz))) < 1e-8
    # latitude, not colatitude: a point on +z has lat_gc = +pi/2
    assert g.ecef_to_spherical(0.0, 0.0, 7e6)[2] == math.pi / 2
    x, y, z = g.spherical_to_ecef(7e6, 0.0, 0.0)
    assert abs(x - 7e6) < 1e-9 and abs(z) < 1e-9
    # geocentric latitude at mid latitudes is smaller than geodetic by ~0.19 deg
    dpsi = math.radians(45.0) - g.geocentric_latitude(math.radians(45.0), 0.0, A, F)
    assert 0.19 < math.degrees(dpsi) < 0.20


# --------------------------------------------------------------------------- NED


def as_mat(c):
    return np.array(c).reshape(3, 3)


@pytest.mark.parametrize("lat_deg", [-90.0, -60.0, 0.0, 33.0, 89.9999, 90.0])
@pytest.mark.parametrize("lon_deg", [-180.0, -20.0, 0.0, 120.0])
def test_dcm_orthonormal(lat_deg, lon_deg):
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    c = as_mat(g.dcm_ecef_to_ned(lat, lon))
    assert np.allclose(c @ c.T, np.eye(3), atol=1e-15, rtol=0)
    assert abs(np.linalg.det(c) - 1.0) < 1e-15
    # the geocentric position direction maps to (sin(psi - lat), 0, -cos(lat - psi))
    xyz = np.array(g.geodetic_to_ecef(lat, lon, 0.0, A, F))
    psi = g.geocentric_latitude(lat, 0.0, A, F)
    u_ned = c @ (xyz / np.linalg.norm(xyz))
    ref = np.array([math.sin(psi - lat), 0.0, -math.cos(lat - psi)])
    assert np.max(np.abs(u_ned - ref)) < 1e-12
    # north/down agree with the derivatives of geodetic_to_ecef
    dh = np.subtract(
        g.geodetic_to_ecef(lat, lon, 1.0, A, F), g.geodetic_to_ecef(lat, lon, 0.0, A, F)
    )
    assert np.max(np.abs(c @ dh - np.array([0.0, 0.0, -1.0]))) < 1e-8
    if abs(lat_deg) < 90.0:
        d = 1e-7
        dn = np.subtract(
            g.geodetic_to_ecef(lat + d, lon, 0.0, A, F),
            g.geodetic_to_ecef(lat - d, lon, 0.0, A, F),
        )
        dn_ned = c @ (dn / np.linalg.norm(dn))
        assert np.max(np.abs(dn_ned - np.array([1.0, 0.0, 0.0]))) < 1e-7
        de = np.subtract(
            g.geodetic_to_ecef(lat, lon + d, 0.0, A, F),
            g.geodetic_to_ecef(lat, lon - d, 0.0, A, F),
        )
        de_ned = c @ (de / np.linalg.norm(de))
        assert np.max(np.abs(de_ned - np.array([0.0, 1.0, 0.0]))) < 1e-7


def test_ned_special_points():
    # lat 0, lon 0: north = +z, east = +y, down = -x
    assert np.allclose(g.ned_to_ecef_vec(1.0, 0.0, 0.0, 0.0, 0.0), (0, 0, 1), atol=1e-15)
    assert np.allclose(g.ned_to_ecef_vec(0.0, 1.0, 0.0, 0.0, 0.0), (0, 1, 0), atol=1e-15)
    assert np.allclose(g.ned_to_ecef_vec(0.0, 0.0, 1.0, 0.0, 0.0), (-1, 0, 0), atol=1e-15)
    # north pole (any longitude): down = -z
    for lon in (0.0, 1.0, -math.pi):
        down = g.ned_to_ecef_vec(0.0, 0.0, 1.0, math.pi / 2, lon)
        assert np.allclose(down, (0, 0, -1), atol=1e-15)
    # south pole: down = +z
    assert np.allclose(g.ned_to_ecef_vec(0.0, 0.0, 1.0, -math.pi / 2, 0.3), (0, 0, 1), atol=1e-15)
    # vector round trip and agreement with the matrix helpers
    lat, lon = 0.7, -2.1
    v = (3.0, -4.0, 12.0)
    ned = g.ecef_to_ned_vec(*v, lat, lon)
    assert np.allclose(ned, as_mat(g.dcm_ecef_to_ned(lat, lon)) @ np.array(v), atol=1e-13)
    assert np.allclose(g.ned_to_ecef_vec(*ned, lat, lon), v, atol=1e-13)
    ct = frames.mat_transpose(g.dcm_ecef_to_ned(lat, lon))
    assert np.allclose(frames.mat_vec(ct, *ned), v, atol=1e-13)


# --------------------------------------------------------------------------- ECI


def test_eci_round_trip_and_direction():
    w = WGS84_OMEGA_RADPS
    rng = np.random.default_rng(3)
    for _ in range(50):
        r = tuple(rng.normal(size=3) * 7e6)
        t = rng.uniform(-1e5, 1e6)
        th0 = rng.uniform(-4, 4)
        back = g.eci_to_ecef(*g.ecef_to_eci(*r, t, w, th0), t, w, th0)
        assert np.max(np.abs(np.subtract(back, r))) < 1e-6
    # at t = 0 with theta0 = 0 the frames coincide
    assert g.ecef_to_eci(1.0, 2.0, 3.0, 0.0, w, 0.0) == (1.0, 2.0, 3.0)
    # ECEF = Rz(theta0) ECI: the ECI x axis is seen at ECEF longitude -theta0
    x, y, z = g.eci_to_ecef(A, 0.0, 0.0, 0.0, w, 0.3)
    assert abs(math.atan2(y, x) + 0.3) < 1e-15
    # the Earth turns east: after a quarter sidereal day ECEF +x is at ECI +y
    x, y, z = g.ecef_to_eci(A, 0.0, 0.0, SIDEREAL_DAY_S / 4, w, 0.0)
    assert abs(x) < 10.0 and abs(y - A) < 1e-3 and z == 0.0
    # one sidereal day is one full turn
    theta = g.earth_rotation_angle(SIDEREAL_DAY_S, w, 0.0)
    assert abs(theta - 2 * math.pi) < 1e-6
    x, y, z = g.ecef_to_eci(A, 0.0, 1e6, SIDEREAL_DAY_S, w, 0.0)
    # 7.292115e-5 is rounded: the residual angle is 7.4e-7 rad, about 4.7 m at the equator
    assert math.hypot(x - A, y) < 1e-6 * A and z == 1e6
    c = as_mat(g.dcm_eci_to_ecef(1234.0, w, 0.5))
    assert np.allclose(c @ np.array([1.0, 2.0, 3.0]), g.eci_to_ecef(1.0, 2.0, 3.0, 1234.0, w, 0.5))


def test_eci_velocity():
    w = WGS84_OMEGA_RADPS
    # a point fixed on the equator moves east at omega * a in inertial space
    v = g.ecef_to_eci_velocity(A, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, w, 0.0)
    assert abs(v[0]) < 1e-12 and abs(v[1] - w * A) < 1e-9 and v[2] == 0.0
    assert 465.0 < v[1] < 465.2
    # transport theorem against a finite difference of the ECI position of a moving point
    rng = np.random.default_rng(5)
    for _ in range(20):
        r0 = rng.normal(size=3) * 7e6
        v_rel = rng.normal(size=3) * 300.0
        t0 = rng.uniform(0, 1e5)
        th0 = rng.uniform(-3, 3)

        def r_eci(t, r0=r0, v_rel=v_rel, t0=t0, th0=th0):
            r = r0 + v_rel * (t - t0)
            return np.array(g.ecef_to_eci(*r, t, w, th0))

        dt = 0.01
        v_fd = (r_eci(t0 + dt) - r_eci(t0 - dt)) / (2 * dt)
        v_eci = g.ecef_to_eci_velocity(*r0, *v_rel, t0, w, th0)
        assert np.max(np.abs(v_fd - v_eci)) < 1e-5
        r_i = g.ecef_to_eci(*r0, t0, w, th0)
        v_back = g.eci_to_ecef_velocity(*r_i, *v_eci, t0, w, th0)
        assert np.max(np.abs(np.subtract(v_back, v_rel))) < 1e-9


# --------------------------------------------------------------------------- gravitation


def test_surface_gravitation():
    mu, j2 = WGS84_MU_M3PS2, WGS84_J2
    b = A * (1 - F)
    geq = np.linalg.norm(g.gravitation_ecef(A, 0.0, 0.0, mu, A, j2))
    gpole = np.linalg.norm(g.gravitation_ecef(0.0, 0.0, b, mu, A, j2))
    assert abs(geq - 9.8143) < 5e-4
    assert abs(gpole - 9.8320) < 5e-4
    # J2 strengthens equatorial and weakens polar gravitation relative to the point mass
    assert geq > mu / A**2
    assert gpole < mu / b**2
    # direction: towards the centre at equator and pole
    gx, gy, gz = g.gravitation_ecef(0.0, 0.0, -b, mu, A, j2)
    assert gx == 0.0 and gy == 0.0 and gz > 0.0


def test_point_mass():
    rng = np.random.default_rng(11)
    for _ in range(50):
        r = rng.normal(size=3) * 7e6
        acc = np.array(g.gravitation_ecef(*r, WGS84_MU_M3PS2, A, 0.0))
        rn = np.linalg.norm(r)
        assert abs(np.linalg.norm(acc) - WGS84_MU_M3PS2 / rn**2) <= 1e-14 * WGS84_MU_M3PS2 / rn**2
        assert np.allclose(acc / np.linalg.norm(acc), -r / rn, atol=1e-15, rtol=0)


def potential_reference(x, y, z, mu, a_m, j2):
    r = math.sqrt(x * x + y * y + z * z)
    sin_gc = z / r
    return mu / r * (1 - j2 / 2 * (a_m / r) ** 2 * (3 * sin_gc**2 - 1))


def test_gravitation_is_gradient_of_potential():
    mu, j2 = WGS84_MU_M3PS2, WGS84_J2
    rng = np.random.default_rng(13)
    pts = [np.array([A, 0.0, 0.0]), np.array([0.0, 0.0, A * (1 - F)])]
    for _ in range(30):
        u = rng.normal(size=3)
        pts.append(u / np.linalg.norm(u) * (A + rng.uniform(-10e3, 1000e3)))
    for p in pts:
        acc = np.array(g.gravitation_ecef(*p, mu, A, j2))
        step = 1.0
        grad = np.zeros(3)
        for i in range(3):
            dp = np.zeros(3)
            dp[i] = step
            up = potential_reference(*(p + dp), mu, A, j2)
            um = potential_reference(*(p - dp), mu, A, j2)
            grad[i] = (up - um) / (2 * step)
        assert np.max(np.abs(grad - acc)) < 1e-6 * np.linalg.norm(acc)
        u_mod = g.gravitational_potential(*p, mu, A, j2)
        assert abs(u_mod - potential_reference(*p, mu, A, j2)) < 1e-12 * abs(u_mod)
    # the J2 part alone must also be a gradient (the check above could hide a small J2 bug)
    for p in pts[:10]:
        acc_j2 = np.subtract(g.gravitation_ecef(*p, mu, A, j2), g.gravitation_ecef(*p, mu, A, 0.0))
        grad = np.zeros(3)
        for i in range(3):
            dp = np.zeros(3)
            dp[i] = 1.0

            def u_j2(q):
                return potential_reference(*q, mu, A, j2) - potential_reference(*q, mu, A, 0.0)

            grad[i] = (u_j2(p + dp) - u_j2(p - dp)) / 2.0
        assert np.max(np.abs(grad - acc_j2)) < 1e-6 * np.linalg.norm(acc_j2)


# --------------------------------------------------------------------------- JIT parity

C9 = (0.1, 0.2, 0.3, -0.4, 0.5, 0.6, 0.7, -0.8, 0.9)
PARITY_CASES = [
    (g.geodetic_to_ecef, (0.7, -1.2, 345.0, A, F)),
    (g.geodetic_to_ecef, (math.pi / 2, math.pi, -1e4, A, 0.0)),
    (g.ecef_to_geodetic, (660675.2518, -4700948.6832, 4245737.6622, A, F)),
    (g.ecef_to_geodetic, (0.0, 0.0, 6356752.3, A, F)),
    (g.ecef_to_geodetic, (1e3, -2e3, 7.3e6, A, 0.0)),
    (g.ecef_to_geodetic, (0.0, 0.0, 0.0, A, F)),
    (g.radii_of_curvature, (0.3, A, F)),
    (g.geocentric_latitude, (0.5, 1000.0, A, F)),
    (g.ecef_to_spherical, (1e6, -2e6, 6e6)),
    (g.spherical_to_ecef, (7e6, 0.4, -0.2)),
    (g.dcm_ecef_to_ned, (0.6, 2.5)),
    (g.ecef_to_ned_vec, (1.0, -2.0, 3.0, 0.6, 2.5)),
    (g.ned_to_ecef_vec, (1.0, -2.0, 3.0, 0.6, 2.5)),
    (frames.mat_vec, (C9, 1.0, 2.0, 3.0)),
    (frames.mat_t_vec, (C9, 1.0, 2.0, 3.0)),
    (frames.mat_transpose, (C9,)),
    (g.earth_rotation_angle, (100.0, WGS84_OMEGA_RADPS, 0.2)),
    (g.dcm_eci_to_ecef, (100.0, WGS84_OMEGA_RADPS, 0.2)),
    (g.eci_to_ecef, (7e6, 1e5, -3e5, 4321.0, WGS84_OMEGA_RADPS, 0.2)),
    (g.ecef_to_eci, (7e6, 1e5, -3e5, 4321.0, WGS84_OMEGA_RADPS, 0.2)),
    (
        g.ecef_to_eci_velocity,
        (7e6, 1e5, -3e5, 10.0, -200.0, 5.0, 4321.0, WGS84_OMEGA_RADPS, 0.2),
    ),
    (
        g.eci_to_ecef_velocity,
        (7e6, 1e5, -3e5, 10.0, 7000.0, 5.0, 4321.0, WGS84_OMEGA_RADPS, 0.2),
    ),
    (g.gravitation_ecef, (4e6, -3e6, 4e6, WGS84_MU_M3PS2, A, WGS84_J2)),
    (g.gravitational_potential, (4e6, -3e6, 4e6, WGS84_MU_M3PS2, A, WGS84_J2)),
]


@pytest.mark.parametrize(
    "fn, args", PARITY_CASES, ids=[f"{c[0].__name__}-{i}" for i, c in enumerate(PARITY_CASES)]
)
def test_compiled_matches_interpreted(fn, args):
    compiled = np.atleast_1d(np.asarray(fn(*args), dtype=float))
    interpreted = np.atleast_1d(np.asarray(py(fn)(*args), dtype=float))
    assert compiled.shape == interpreted.shape
    # relative to the largest component (DCM and axis-aligned results contain zeros)
    scale = max(float(np.max(np.abs(interpreted))), 1e-300)
    assert np.max(np.abs(compiled - interpreted)) <= 1e-12 * scale


def test_kernels_are_compiled():
    import os

    if os.environ.get("NUMBA_DISABLE_JIT") == "1":
        pytest.skip("JIT disabled")
    for fn, args in PARITY_CASES:
        fn(*args)
        assert hasattr(fn, "py_func")
        assert fn.signatures  # a compiled specialisation exists


def test_earth_defaults():
    assert g.EARTH_DEFAULTS == {
        "a_m": 6378137.0,
        "f": 1.0 / 298.257223563,
        "omega_radps": 7.292115e-5,
        "mu_m3ps2": 3.986004418e14,
        "j2": 1.08262982e-3,
    }
