"""Tests for sitl.physics.environment.atmosphere: US1976 against the reference table, offsets,
clamping, seed fit."""

import csv
import math
from pathlib import Path

import numba
import pytest

from sitl.physics.environment.atmosphere import (
    ATMOSPHERE_MODELS,
    R0_M,
    atmosphere,
    seed_fit,
    sutherland_mu_pas,
    us1976,
    us1976_standard,
)

TABLE_PATH = Path(__file__).parent / "data" / "us1976_si.csv"
# Column name in the table -> index in the returned tuple.
COLUMNS = {
    "temperature_K": 0,
    "pressure_Pa": 1,
    "density_kg_m3": 2,
    "speed_of_sound_m_s": 3,
}
R_JPKGK = 287.0531  # R*/M0 as printed in the brief, deliberately not imported
BASE_GEOPOTENTIAL_M = (11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0)


def _rel(a, b):
    return abs(a - b) / abs(b)


def _table_rows():
    with TABLE_PATH.open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def _geometric_m(H_m):
    """Geometric altitude [m] of geopotential altitude ``H_m`` [m]."""
    return R0_M * H_m / (R0_M - H_m)


def test_table_covers_0_to_80_km():
    rows = _table_rows()
    hs = [r["geometric_altitude_m"] for r in rows]
    assert len(rows) == 73
    assert hs[0] == 0.0 and hs[-1] == 80000.0
    assert set(COLUMNS) <= set(rows[0])


@pytest.mark.parametrize("column", list(COLUMNS))
def test_us1976_matches_table(column):
    idx = COLUMNS[column]
    worst, worst_h = 0.0, math.nan
    for row in _table_rows():
        h_m = row["geometric_altitude_m"]
        out = us1976(h_m, 0.0, 1.0)
        assert out[5], h_m
        err = _rel(out[idx], row[column])
        if err > worst:
            worst, worst_h = err, h_m
    print(f"{column}: worst relative error {worst:.3e} at h = {worst_h:.0f} m")
    assert worst < 1e-4, f"{column}: {worst:.3e} at {worst_h} m"


@pytest.mark.parametrize("H_m", BASE_GEOPOTENTIAL_M)
def test_layer_boundaries_continuous(H_m):
    h_m = _geometric_m(H_m)
    below = us1976(h_m - 1e-6, 0.0, 1.0)
    above = us1976(h_m + 1e-6, 0.0, 1.0)
    for i in range(5):
        assert _rel(below[i], above[i]) < 1e-9, (H_m, i, below[i], above[i])


def test_layer_base_temperatures():
    # Each layer base reached with the right temperature, i.e. lapse rates and bases agree.
    expected_K = (216.65, 216.65, 228.65, 270.65, 270.65, 214.65)
    for H_m, T_K in zip(BASE_GEOPOTENTIAL_M, expected_K, strict=True):
        assert us1976(_geometric_m(H_m), 0.0, 1.0)[0] == pytest.approx(T_K, abs=1e-9)
    assert us1976(86000.0, 0.0, 1.0)[0] == pytest.approx(186.946, abs=1e-3)


def test_80_to_86_km_finite_and_monotonic():
    n = 601
    prev_p = math.inf
    for k in range(n):
        h_m = 80000.0 + 6000.0 * k / (n - 1)
        out = us1976(h_m, 0.0, 1.0)
        assert out[5], h_m
        assert all(math.isfinite(v) and v > 0.0 for v in out[:5]), (h_m, out)
        assert out[1] < prev_p, h_m
        prev_p = out[1]


@pytest.mark.parametrize("h_m", [0.0, 5000.0])
def test_temperature_offset(h_m):
    std = us1976(h_m, 0.0, 1.0)
    hot = us1976(h_m, 15.0, 1.0)
    assert hot[0] == pytest.approx(std[0] + 15.0, abs=1e-12)
    assert hot[1] == pytest.approx(std[1], rel=1e-15)
    assert hot[2] == pytest.approx(hot[1] / (R_JPKGK * hot[0]), rel=1e-6)
    assert hot[2] < std[2]
    assert hot[3] == pytest.approx(math.sqrt(1.4 * R_JPKGK * hot[0]), rel=1e-6)


@pytest.mark.parametrize("h_m", [0.0, 5000.0, 30000.0])
def test_pressure_ratio(h_m):
    std = us1976(h_m, 0.0, 1.0)
    high = us1976(h_m, 0.0, 1.01)
    assert high[0] == std[0]
    assert high[1] == pytest.approx(1.01 * std[1], rel=1e-14)
    assert high[2] == pytest.approx(1.01 * std[2], rel=1e-14)
    assert high[2] == pytest.approx(high[1] / (R_JPKGK * high[0]), rel=1e-6)


def test_sutherland_sea_level():
    assert us1976(0.0, 0.0, 1.0)[4] == pytest.approx(1.7894e-5, rel=1e-4)


@pytest.mark.parametrize(
    ("h_m", "bound_m"), [(100000.0, 86000.0), (-10000.0, -5000.0), (math.nan, -5000.0)]
)
def test_us1976_clamps(h_m, bound_m):
    out = us1976(h_m, 0.0, 1.0)
    assert out[5] is False
    assert all(math.isfinite(v) for v in out[:5]), out
    assert out[:5] == us1976(bound_m, 0.0, 1.0)[:5]
    assert us1976(bound_m, 0.0, 1.0)[5] is True


def test_seed_fit_sea_level():
    T_K, p_pa, rho_kgpm3, a_mps, mu_pas, in_range = seed_fit(0.0, 0.0, 1.0)
    assert in_range
    assert T_K == pytest.approx(288.15, abs=0.01)
    assert p_pa == pytest.approx(101325.0, abs=5.0)
    assert rho_kgpm3 == pytest.approx(p_pa / (R_JPKGK * T_K), rel=1e-6)


def test_seed_fit_close_to_us1976():
    worst_T = worst_p = 0.0
    for k in range(41):
        h_m = 250.0 * k
        fit = seed_fit(h_m, 0.0, 1.0)
        std = us1976(h_m, 0.0, 1.0)
        assert fit[5]
        worst_T = max(worst_T, _rel(fit[0], std[0]))
        worst_p = max(worst_p, _rel(fit[1], std[1]))
    print(f"seed fit vs US1976, 0-10 km: worst T {worst_T:.3e}, worst p {worst_p:.3e}")
    assert worst_T < 5e-3
    assert worst_p < 5e-3


def test_seed_fit_hydrostatic():
    # dp/dh = -rho g0 holds to 1e-4 with the exponent 5.2559; the paper's 5.262 is off by 1e-3.
    dh_m = 1.0
    for h_m in (500.0, 3000.0, 6000.0, 9000.0, 15000.0):
        lo = seed_fit(h_m - dh_m, 0.0, 1.0)
        hi = seed_fit(h_m + dh_m, 0.0, 1.0)
        mid = seed_fit(h_m, 0.0, 1.0)
        dpdh = (hi[1] - lo[1]) / (2.0 * dh_m)
        assert _rel(-dpdh, mid[2] * 9.80665) < 1e-4, h_m


def test_seed_fit_tropopause_and_clamps():
    h_trop_m = 36000.0 * 0.3048
    below = seed_fit(h_trop_m - 1e-6, 0.0, 1.0)
    above = seed_fit(h_trop_m + 1e-6, 0.0, 1.0)
    for i in range(5):
        assert _rel(below[i], above[i]) < 1e-9, i
    assert seed_fit(15000.0, 0.0, 1.0)[0] == above[0]  # isothermal above 36000 ft
    for h_m, bound_m in ((25000.0, 20000.0), (-6000.0, -5000.0)):
        out = seed_fit(h_m, 0.0, 1.0)
        assert out[5] is False
        assert all(math.isfinite(v) for v in out[:5])
        assert out[:5] == seed_fit(bound_m, 0.0, 1.0)[:5]
    assert seed_fit(20000.0, 0.0, 1.0)[5] is True


def test_atmosphere_dispatch():
    assert ATMOSPHERE_MODELS == {"us1976": 0, "seed_fit": 1}
    for h_m in (0.0, 7000.0, 15000.0):
        assert atmosphere(ATMOSPHERE_MODELS["us1976"], h_m, 5.0, 0.99) == us1976(h_m, 5.0, 0.99)
        assert atmosphere(ATMOSPHERE_MODELS["seed_fit"], h_m, 5.0, 0.99) == seed_fit(h_m, 5.0, 0.99)
    bad = atmosphere(7, 0.0, 0.0, 1.0)
    assert bad[5] is False and all(math.isnan(v) for v in bad[:5])


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="NUMBA_DISABLE_JIT: nothing compiled")
@pytest.mark.parametrize("h_m", [-4000.0, 0.0, 6000.0, 15000.0, 25000.0, 50000.0, 83000.0])
def test_compiled_matches_interpreted(h_m):
    pairs = [
        (us1976, (h_m, 3.0, 1.02)),
        (us1976_standard, (h_m, 8.31432)),
        (seed_fit, (min(h_m, 20000.0), 3.0, 1.02)),
        (atmosphere, (0, h_m, -2.0, 0.98)),
        (atmosphere, (1, min(h_m, 20000.0), -2.0, 0.98)),
    ]
    for fn, args in pairs:
        compiled = fn(*args)
        interpreted = fn.py_func(*args)
        assert len(compiled) == len(interpreted)
        for c, i in zip(compiled, interpreted, strict=True):
            if isinstance(c, bool):
                assert c is i
            else:
                assert _rel(c, i) <= 1e-13, (fn.__name__, args, c, i)
    T_K = us1976(h_m, 0.0, 1.0)[0]
    assert _rel(sutherland_mu_pas(T_K), sutherland_mu_pas.py_func(T_K)) <= 1e-13
