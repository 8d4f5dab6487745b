"""Tests of ``sitl.physics.environment.wind``: from-direction convention, shear, thermals, Dryden
turbulence."""

import json
import math

import numba
import numpy as np
import pytest
from conftest import run_interpreted

from sitl.physics import units
from sitl.physics.environment import wind as W

FT = units.FT_M
KT = units.KT_MPS
N_STEPS = 200_000
N_VEHICLES = 8  # independent runs pooled for the statistics (each N_STEPS long)


def _params(**kw):
    return W.make_wind_params(**kw)


NO_THERMALS = np.zeros((0, W.N_THERMAL_FIELDS))

# one updraft (3 m/s, R = 50 m at N 100, E 200, active 0..600 s, 0..1500 m) and one sink
THERMALS = W.make_thermals(
    [
        (100.0, 200.0, 50.0, 3.0, 0.0, 600.0, 0.0, 1500.0),
        (-400.0, 50.0, 80.0, -1.5, 100.0, 900.0, 200.0, 2000.0),
    ]
)


# --- from-direction convention ------------------------------------------------------
def test_from_270_blows_east():
    assert W.wind_from_to_ned(10.0, 270.0) == (0.0, 10.0, 0.0)


def test_from_0_blows_south():
    assert W.wind_from_to_ned(10.0, 0.0) == (-10.0, 0.0, 0.0)
    assert W.wind_from_to_ned(10.0, 360.0) == (-10.0, 0.0, 0.0)


def test_from_other_directions_and_vertical():
    assert W.wind_from_to_ned(4.0, 90.0) == (0.0, -4.0, 0.0)  # from east -> blowing west
    assert W.wind_from_to_ned(4.0, 180.0) == (4.0, 0.0, 0.0)  # from south -> north
    wn, we, wd = W.wind_from_to_ned(10.0, 225.0, vertical_mps_up=2.0)  # from south-west
    s = 10.0 / math.sqrt(2.0)
    assert wn == pytest.approx(s, abs=1e-12)
    assert we == pytest.approx(s, abs=1e-12)
    assert wd == -2.0  # positive up in, positive down out


def test_mean_wind_constant():
    p = _params(wind_ned_mps=W.wind_from_to_ned(10.0, 270.0))
    assert W.mean_wind_ned(0.0, 0.0, 100.0, 0.0, p, NO_THERMALS) == (0.0, 10.0, 0.0)


# --- shear ---------------------------------------------------------------------------
def test_shear_linear_in_height_above_reference():
    # 5 m/s east at 10 m, growing by 0.02 m/s per metre (north component shrinking)
    p = _params(
        wind_ned_mps=(1.0, 5.0, 0.0), shear_ned_per_m=(-0.01, 0.02, 0.0), shear_ref_h_m=10.0
    )
    wn, we, wd = W.mean_wind_ned(0.0, 0.0, 110.0, 0.0, p, NO_THERMALS)
    assert wn == pytest.approx(0.0, abs=1e-12)
    assert we == pytest.approx(7.0, abs=1e-12)
    assert wd == 0.0
    assert W.mean_wind_ned(0.0, 0.0, 10.0, 0.0, p, NO_THERMALS) == (1.0, 5.0, 0.0)
    # below the reference: linear down to the ground, ground value below ground
    assert W.mean_wind_ned(0.0, 0.0, 0.0, 0.0, p, NO_THERMALS)[1] == pytest.approx(4.8)
    assert W.mean_wind_ned(0.0, 0.0, -3.0, 0.0, p, NO_THERMALS)[1] == pytest.approx(4.8)


# --- thermals ------------------------------------------------------------------------
def test_thermal_core_gives_w_core_up():
    p = _params(wind_ned_mps=(0.0, 3.0, 0.5))
    wn, we, wd = W.mean_wind_ned(100.0, 200.0, 700.0, 300.0, p, THERMALS)
    assert (wn, we) == (0.0, 3.0)
    assert wd == 0.5 - 3.0  # wd = W_D - w_core exactly at the core, mid-window
    # the sink: downward air (wd > 0)
    assert W.mean_wind_ned(-400.0, 50.0, 1000.0, 500.0, p, THERMALS)[2] == 0.5 + 1.5


def test_thermal_radial_profile():
    p = _params()
    r = 50.0  # one radius east of the core: exp(-1)
    wd = W.mean_wind_ned(100.0, 200.0 + r, 700.0, 300.0, p, THERMALS)[2]
    assert wd == pytest.approx(-3.0 * math.exp(-1.0), rel=1e-12)
    far = W.mean_wind_ned(100.0 + 500.0, 200.0, 700.0, 300.0, p, THERMALS)[2]
    assert abs(far) < 1e-12
    # monotone decrease of the updraft with distance
    ups = [
        -W.mean_wind_ned(100.0, 200.0 + d, 700.0, 300.0, p, THERMALS)[2] for d in range(0, 300, 10)
    ]
    assert all(a > b for a, b in zip(ups, ups[1:], strict=False))


def test_thermal_inactive_outside_time_and_height():
    p = _params(wind_ned_mps=(0.0, 0.0, 0.25))
    for t_s, h_m in ((-1.0, 700.0), (0.0, 700.0), (600.0, 700.0), (601.0, 700.0), (300.0, 1600.0)):
        assert W.mean_wind_ned(100.0, 200.0, h_m, t_s, p, THERMALS)[2] == 0.25


def test_thermal_ramps_are_smooth_and_partial():
    p = _params()
    # time ramp: THERMAL_RAMP_S after the start, half way up the smoothstep is 0.5
    t_half = 0.5 * W.THERMAL_RAMP_S
    assert W.mean_wind_ned(100.0, 200.0, 700.0, t_half, p, THERMALS)[2] == pytest.approx(-1.5)
    assert W.mean_wind_ned(100.0, 200.0, 700.0, 600.0 - t_half, p, THERMALS)[2] == pytest.approx(
        -1.5
    )
    # height ramp above the base (0 m) and below the top (1500 m)
    h_half = 0.5 * W.THERMAL_RAMP_M
    assert W.mean_wind_ned(100.0, 200.0, h_half, 300.0, p, THERMALS)[2] == pytest.approx(-1.5)
    assert W.mean_wind_ned(100.0, 200.0, 1500.0 - h_half, 300.0, p, THERMALS)[2] == pytest.approx(
        -1.5
    )
    # continuity in time: the rate never exceeds the smoothstep's 1.5 w_core / ramp
    dt = 0.1
    ts = np.arange(-5.0, 605.0, dt)
    wds = np.array([W.mean_wind_ned(100.0, 200.0, 700.0, t, p, THERMALS)[2] for t in ts])
    assert np.max(np.abs(np.diff(wds))) <= 1.5 * 3.0 / W.THERMAL_RAMP_S * dt * 1.001


def test_padding_rows_and_infinite_windows():
    p = _params()
    th = W.make_thermals(
        [
            (0.0, 0.0, 0.0, 9.0, 0.0, 100.0, 0.0, 100.0),  # R = 0: padding, ignored
            (0.0, 0.0, 30.0, 2.0, -np.inf, np.inf, -np.inf, np.inf),  # always, everywhere
        ]
    )
    assert W.mean_wind_ned(0.0, 0.0, 50.0, 50.0, p, th)[2] == -2.0


def test_mean_wind_compiled_equals_interpreted():
    p = _params(
        wind_ned_mps=(1.5, -2.25, 0.125), shear_ned_per_m=(0.003, 0.011, -0.0007), shear_ref_h_m=10
    )
    g = np.random.default_rng(0)
    for _ in range(500):
        n, e = g.uniform(-600, 400, 2)
        h, t = g.uniform(-10, 2100), g.uniform(-20, 950)
        a = W.mean_wind_ned(n, e, h, t, p, THERMALS)
        b = W.mean_wind_ned.py_func(n, e, h, t, p, THERMALS)
        assert np.array(a).tobytes() == np.array(b, dtype=float).tobytes()


# --- Dryden parameters ------------------------------------------------------------------
def test_dryden_params_low_medium_and_between():
    h = 300.0 * FT
    w20 = 15.0 * KT
    su, sv, sw, lu, lv, lw = W.dryden_params(h, w20, 9.0)
    a = 0.177 + 0.000823 * 300.0
    assert sw == pytest.approx(0.1 * w20)
    assert su == sv == pytest.approx(0.1 * w20 / a**0.4)
    assert lw == pytest.approx(300.0 * FT)
    assert lu == lv == pytest.approx(300.0 / a**1.2 * FT)
    assert W.dryden_params(3000.0 * FT, w20, 1.5) == pytest.approx((1.5,) * 3 + (1750 * FT,) * 3)
    # half way between 1000 ft (L = 1000 ft, sigma = 0.1 W20) and 2000 ft (1750 ft, sigma_high)
    mid = W.dryden_params(1500.0 * FT, 10.0, 2.0)
    assert mid == pytest.approx((1.5,) * 3 + (1375.0 * FT,) * 3)
    # continuity at 1000 ft and 2000 ft
    for h_ft in (1000.0, 2000.0):
        lo = np.array(W.dryden_params((h_ft - 1e-6) * FT, 10.0, 2.0))
        hi = np.array(W.dryden_params((h_ft + 1e-6) * FT, 10.0, 2.0))
        assert np.allclose(lo, hi, rtol=1e-6)
    # clamped at 10 ft
    assert W.dryden_params(-5.0, 10.0, 0.0) == W.dryden_params(10.0 * FT, 10.0, 0.0)


# --- Dryden runs ----------------------------------------------------------------------------
@numba.njit
def _run(n, v_mps, h_m, dt_s, w20, sigma_hi, seed, vehicle_id, reset):
    s = np.zeros(W.N_TURB_STATES)
    if reset:
        W.dryden_reset(s, seed, vehicle_id, -1)
    out = np.empty((n, 3))
    for i in range(n):
        W.dryden_step(s, v_mps, h_m, dt_s, w20, sigma_hi, seed, vehicle_id, i)
        u, v, w = W.dryden_velocity(s)
        out[i, 0] = u
        out[i, 1] = v
        out[i, 2] = w
    return out


def _pooled(v_mps, h_m, dt_s, w20, sigma_hi, n=N_STEPS, seed=1):
    return [_run(n, v_mps, h_m, dt_s, w20, sigma_hi, seed, vid, True) for vid in range(N_VEHICLES)]


def _pooled_std(runs):
    return np.sqrt(np.mean([r.var(axis=0) for r in runs], axis=0))


def _pooled_autocorr(runs, lag):
    num = sum(np.sum(r[:-lag] * r[lag:], axis=0) for r in runs)
    den = sum(np.sum(r * r, axis=0) for r in runs)
    return num / den


def test_dryden_medium_altitude_sigma_and_correlation():
    v, dt, h = 50.0, 0.01, 3000.0 * FT
    runs = _pooled(v, h, dt, 0.0, 1.5)
    std = _pooled_std(runs)
    assert np.all(np.abs(std / 1.5 - 1.0) < 0.10), std
    assert np.all(np.abs(np.mean(runs, axis=(0, 1))) < 0.1)
    lu = 1750.0 * FT
    assert abs(_pooled_autocorr(runs, 1)[0] - math.exp(-v * dt / lu)) < 0.02
    # at a lag of one correlation time L/V the Dryden correlations are
    # u: exp(-1); v, w: exp(-1) * (1 - 1/2)
    lag = round(lu / v / dt)
    r = _pooled_autocorr(runs, lag)
    assert r == pytest.approx(
        [math.exp(-1.0), 0.5 * math.exp(-1.0), 0.5 * math.exp(-1.0)], abs=0.06
    )


def test_dryden_low_altitude_sigma_from_w20():
    v, dt, h, w20 = 50.0, 0.01, 300.0 * FT, 15.0 * KT
    runs = _pooled(v, h, dt, w20, 0.0)
    std = _pooled_std(runs)
    su, sv, sw, lu, _, _ = W.dryden_params(h, w20, 0.0)
    assert abs(std[2] / (0.1 * w20) - 1.0) < 0.10, std
    assert np.all(np.abs(std[:2] / su - 1.0) < 0.10), std
    assert abs(_pooled_autocorr(runs, 1)[0] - math.exp(-v * dt / lu)) < 0.02


def test_dryden_exact_discretisation_at_large_step():
    """dt = 2 s: sampled variance and lag-1 correlation still exactly Dryden (sharp test)."""
    v, dt, h, w20 = 50.0, 2.0, 300.0 * FT, 15.0 * KT
    su, sv, sw, lu, lv, lw = W.dryden_params(h, w20, 0.0)
    runs = [_run(N_STEPS, v, h, dt, w20, 0.0, 5, vid, True) for vid in range(2)]
    std = _pooled_std(runs)
    assert std == pytest.approx([su, sv, sw], rel=0.03)
    r1 = _pooled_autocorr(runs, 1)
    tu, tv, tw = v * dt / lu, v * dt / lv, v * dt / lw
    expected = [math.exp(-tu), math.exp(-tv) * (1 - tv / 2), math.exp(-tw) * (1 - tw / 2)]
    assert r1 == pytest.approx(expected, abs=0.01)


def test_gamma_tail_stopping_early_gives_the_full_series_bits():
    """The small-x tail series stops at the first term that no longer changes its sum;
    that gives the bits of all 24 terms (summed here in Python in the same order)."""

    def full(n, x):
        term = 1.0
        for j in range(1, n + 2):
            term *= x / j
        acc, j = 0.0, n + 1
        for _ in range(24):
            acc += term
            j += 1
            term *= x / j
        return math.exp(-x) * acc

    xs = np.concatenate([[0.0, 1e-300, 5e-324], np.geomspace(1e-12, 0.999, 400)])
    for n in (1, 2):
        for x in xs:
            assert W._gamma_tail(n, x) == full(n, x), (n, x)


def test_dryden_deterministic():
    a = _run(5000, 40.0, 200.0, 0.01, 8.0, 1.0, 3, 2, True)
    b = _run(5000, 40.0, 200.0, 0.01, 8.0, 1.0, 3, 2, True)
    assert a.tobytes() == b.tobytes()
    c = _run(5000, 40.0, 200.0, 0.01, 8.0, 1.0, 3, 3, True)  # other vehicle: other numbers
    assert abs(np.corrcoef(a[:, 2], c[:, 2])[0, 1]) < 0.2
    assert not np.array_equal(a, c)


def _interpreted_schedule(i):
    """Varying airspeed (also below V_MIN) and height (through all three regimes)."""
    v = 0.5 + 0.06 * i
    h = 5.0 + 0.9 * i
    dt = 0.01 if i % 3 else 0.02
    return v, h, dt


def test_dryden_compiled_equals_interpreted_1000_steps():
    s_c = np.zeros(W.N_TURB_STATES)
    s_i = np.zeros(W.N_TURB_STATES)
    W.dryden_reset(s_c, 7.0, 1.0, 0.0)
    W.dryden_reset.py_func(s_i, 7.0, 1.0, 0.0)
    assert s_c.tobytes() == s_i.tobytes()
    for i in range(1000):
        v, h, dt = _interpreted_schedule(i)
        W.dryden_step(s_c, v, h, dt, 12.0, 1.7, 7.0, 1.0, float(i))
        W.dryden_step.py_func(s_i, v, h, dt, 12.0, 1.7, 7.0, 1.0, float(i))
        assert s_c.tobytes() == s_i.tobytes(), i
        assert W.dryden_velocity(s_c) == W.dryden_velocity.py_func(s_i)
    assert np.all(np.isfinite(s_c)) and np.any(s_c[W.TS_U_MPS :] != 0.0)


_INTERPRETED_SCRIPT = """
import json, sys
import numpy as np
from sitl.physics.environment import wind as W
sched = json.loads(sys.argv[1])
s = np.zeros(W.N_TURB_STATES)
W.dryden_reset(s, 7, 1, 0)
out = []
for i, (v, h, dt) in enumerate(sched):
    W.dryden_step(s, v, h, dt, 12.0, 1.7, 7, 1, i)
    out.append([float(x).hex() for x in s])
p = W.make_wind_params((1.5, -2.25, 0.125), (0.003, 0.011, -0.0007), 10.0)
th = W.make_thermals([(100.0, 200.0, 50.0, 3.0, 0.0, 600.0, 0.0, 1500.0)])
out.append([float(x).hex() for x in W.mean_wind_ned(90.0, 230.0, 20.0, 7.0, p, th)])
print(json.dumps(out))
"""


def test_fully_interpreted_equals_compiled():
    """NUMBA_DISABLE_JIT=1: every kernel (and the rng inside) runs in Python."""
    sched = [_interpreted_schedule(i) for i in range(300)]
    proc = run_interpreted("-W", "error", "-c", _INTERPRETED_SCRIPT, json.dumps(sched), timeout=300)
    interpreted = json.loads(proc.stdout)
    s = np.zeros(W.N_TURB_STATES)
    W.dryden_reset(s, 7, 1, 0)
    compiled = []
    for i, (v, h, dt) in enumerate(sched):
        W.dryden_step(s, v, h, dt, 12.0, 1.7, 7, 1, i)
        compiled.append([float(x).hex() for x in s])
    p = W.make_wind_params((1.5, -2.25, 0.125), (0.003, 0.011, -0.0007), 10.0)
    th = W.make_thermals([(100.0, 200.0, 50.0, 3.0, 0.0, 600.0, 0.0, 1500.0)])
    compiled.append([float(x).hex() for x in W.mean_wind_ned(90.0, 230.0, 20.0, 7.0, p, th)])
    assert interpreted == compiled


def test_zero_intensity_gives_exact_zeros():
    out = _run(2000, 50.0, 300.0, 0.01, 0.0, 0.0, 1, 0, True)
    assert np.all(out == 0.0) and not np.any(np.signbit(out))
    # only the high-altitude intensity set: exactly zero down low, nonzero up high
    low = _run(500, 50.0, 100.0, 0.01, 0.0, 2.0, 1, 0, True)
    assert np.all(low == 0.0) and not np.any(np.signbit(low))
    high = _run(500, 50.0, 1000.0, 0.01, 0.0, 2.0, 1, 0, True)
    assert np.all(high != 0.0)
    # turning turbulence off zeroes the held sample at once
    s = np.zeros(W.N_TURB_STATES)
    W.dryden_step(s, 50.0, 1000.0, 0.01, 0.0, 2.0, 1, 0, 0)
    assert W.dryden_velocity(s) != (0.0, 0.0, 0.0)
    W.dryden_step(s, 50.0, 1000.0, 0.01, 0.0, 0.0, 1, 0, 1)
    assert W.dryden_velocity(s) == (0.0, 0.0, 0.0)


def test_low_airspeed_is_floored_and_finite():
    a = _run(300, 0.0, 50.0, 0.01, 10.0, 1.0, 1, 0, True)
    b = _run(300, W.V_MIN_MPS, 50.0, 0.01, 10.0, 1.0, 1, 0, True)
    assert np.all(np.isfinite(a)) and a.tobytes() == b.tobytes()


def test_state_is_a_slice_of_a_bigger_array():
    big = np.zeros(20)
    view = big[5 : 5 + W.N_TURB_STATES]
    W.dryden_step(view, 50.0, 100.0, 0.01, 10.0, 0.0, 1, 0, 0)
    ref = np.zeros(W.N_TURB_STATES)
    W.dryden_step(ref, 50.0, 100.0, 0.01, 10.0, 0.0, 1, 0, 0)
    assert big[5 : 5 + W.N_TURB_STATES].tobytes() == ref.tobytes()
    assert np.all(big[:5] == 0.0) and np.all(big[5 + W.N_TURB_STATES :] == 0.0)
