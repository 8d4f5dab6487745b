"""Sensor models (sitl/physics/sensors.py): statistics parked, baro in a climb, GPS rate and
latency, the magnetometer's direction and dip, pitot and rangefinder geometry,
reproducibility and never-constant readings."""

import math

import numpy as np
import pytest

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import frames
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.physics.environment import E_SEED
from sitl.runtime import scenario
from sitl.runtime.sim import Simulation

G = 9.80665


def make(start, **config):
    sim = Simulation(scenario.load("default", start=start))
    return sim, SN.Sensors(sim, SN.SensorConfig(**config))


def c_b2n(sim):
    x = sim.fleets[0].x[0]
    return frames.quat_to_dcm(*x[S.ATT : S.ATT + 4])


def test_parked_imu_reads_gravity_reaction_with_configured_statistics():
    sigma_a, sigma_g = 0.05, 0.005
    sim, sn = make(
        "runway",
        acc_noise=sigma_a,
        acc_bias=0.0,
        acc_drift=0.0,
        acc_scale=0.0,
        gyro_noise=sigma_g,
        gyro_bias=0.0,
        gyro_drift=0.0,
        gyro_scale=0.0,
    )
    n = 3000
    acc = np.empty((n, 3))
    gyr = np.empty((n, 3))
    true_w = np.empty((n, 3))
    for k in range(n):
        sim.step(1)
        y = sn.sample()[0][0]
        acc[k] = y[SN.Y_ACC : SN.Y_ACC + 3]
        gyr[k] = y[SN.Y_GYRO : SN.Y_GYRO + 3]
        true_w[k] = sn.outs[0][0][D.O_P_I_RADPS : D.O_R_I_RADPS + 1]
    # parked: about 2.4 deg nose up, and the IMU reads gravity's reaction in body axes
    phi, theta, _ = frames.dcm_to_euler(c_b2n(sim))
    assert 1.9 < math.degrees(theta) < 2.9, math.degrees(theta)
    expected = np.array(frames.mat_t_vec(c_b2n(sim), 0.0, 0.0, -G))
    assert expected[0] == pytest.approx(G * math.sin(theta), abs=1e-3)
    mean, std = acc.mean(axis=0), acc.std(axis=0)
    tol = 4.0 * sigma_a / math.sqrt(n) + 0.01  # + what the settled gear still moves
    np.testing.assert_allclose(mean, expected, atol=tol)
    np.testing.assert_allclose(std, sigma_a, rtol=0.08)
    # the parked airplane still creeps a little (the wind turns it on its tyres): the
    # gyro's noise is what it reads beyond the true rates
    assert np.abs(true_w).max() < 0.05
    np.testing.assert_allclose((gyr - true_w).mean(axis=0), 0.0, atol=4 * sigma_g / math.sqrt(n))
    np.testing.assert_allclose((gyr - true_w).std(axis=0), sigma_g, rtol=0.08)
    print(
        f"\nparked: pitch {math.degrees(theta):.2f} deg, accel mean {mean.round(4)} "
        f"(expected {expected.round(4)}), std {std.round(4)} (sigma {sigma_a})"
    )


def test_parked_bias_and_scale_are_the_configured_per_vehicle_constants():
    cfg = dict(acc_noise=0.02, acc_bias=0.05, acc_scale=0.01, acc_drift=0.0)
    sim, sn = make("runway", **cfg)
    n = 2000
    acc = np.empty((n, 3))
    for k in range(n):
        sim.step(1)
        acc[k] = sn.sample()[0][0][SN.Y_ACC : SN.Y_ACC + 3]
    seed = sim.env.params[E_SEED]
    vid = sim.fleets[0].x[0, S.VEHICLE_ID]
    true_f = np.array(frames.mat_t_vec(c_b2n(sim), 0.0, 0.0, -G))
    scale = np.array([SN.constant(seed, vid, 100 + i) for i in range(3)]) * cfg["acc_scale"]
    bias = np.array([SN.constant(seed, vid, i) for i in range(3)]) * cfg["acc_bias"]
    expected = (1.0 + scale) * true_f + bias
    assert np.abs(bias).max() > 0.005  # the draws are not all tiny
    np.testing.assert_allclose(acc.mean(axis=0), expected, atol=4 * 0.02 / math.sqrt(n) + 0.01)
    # without its bias and scale the mean would be off by them
    assert np.abs(acc.mean(axis=0) - true_f).max() > 0.02


def test_baro_tracks_true_altitude_in_a_climb():
    sim, sn = make("air", baro_drift_pa=0.0)
    f = sim.fleets[0]
    f.u[0, C.U_THROTTLE] = 1.0
    f.u[0, C.U_PITCH] += 0.05
    h0 = None
    worst = 0.0
    for k in range(int(40.0 / sim.dt_s)):
        sim.step(1)
        y = sn.sample()[0][0]
        h = sn.outs[0][0][D.O_H_MSL_M]
        if h0 is None:
            h0 = h
        climb = -sn.outs[0][0][D.O_VD_MPS]
        if k > 60:
            # pressure altitude is geopotential (0.016 % low at 1 km) and lags 0.05 s
            err = y[SN.Y_BARO_ALT_M] - (h - h * h / 6.356766e6)
            worst = max(worst, abs(err + climb * 0.05))
    gained = h - h0
    print(f"\nclimbed {gained:.0f} m; worst baro error after the lag {worst:.2f} m")
    assert gained > 60.0
    assert worst < 0.6  # noise 1 Pa ~ 0.09 m: 6 sigma


def test_gps_rate_and_latency():
    rate, latency = 5.0, 0.11
    sim, sn = make(
        "air",
        gps_rate_hz=rate,
        gps_latency_s=latency,
        gps_h_noise_m=0.0,
        gps_v_noise_m=0.0,
        gps_h_drift_m=0.0,
        gps_v_drift_m=0.0,
        gps_vel_noise_mps=0.0,
        gps_fix_delay_s=1.0,
    )
    truth = {}
    fixes = []
    for _ in range(int(6.0 / sim.dt_s)):
        y = sn.sample()[0][0]
        o = sn.outs[0][0]
        truth[round(sim.t_s, 6)] = (o[D.O_LAT_DEG], o[D.O_LON_DEG], o[D.O_H_MSL_M])
        if y[SN.Y_GPS_NEW]:
            fixes.append(
                (sim.t_s, y[SN.Y_GPS_T_VALID_S], y[SN.Y_GPS_LAT_DEG], y[SN.Y_GPS_LON_DEG])
                + (y[SN.Y_GPS_ALT_M], y[SN.Y_GPS_FIX], y[SN.Y_GPS_SATS], y[SN.Y_GPS_HDOP])
            )
        sim.step(1)
    t_valid = np.array([f[1] for f in fixes])
    delays = np.array([f[0] - f[1] for f in fixes])
    assert len(fixes) in (29, 30)  # 6 s at 5 Hz, the last ones still in flight
    np.testing.assert_allclose(np.diff(t_valid), 1.0 / rate, atol=sim.dt_s)
    assert np.all(delays >= latency - 1e-9) and np.all(delays < latency + sim.dt_s + 1e-9)
    for _t_rx, t_v, lat, lon, alt, fix, sats, hdop in fixes:
        tl, tn, th = truth[round(t_v, 6)]
        assert lat == pytest.approx(tl, abs=1e-12) and lon == pytest.approx(tn, abs=1e-12)
        assert alt == pytest.approx(th, abs=1e-6)
        assert (fix == 1 and sats <= 3) if t_v < 1.0 else (fix == 3 and sats >= 4)
        assert 0.5 < hdop < 1.5
    # the airplane moves about 55 m/s: the latency is visible in the reported position
    assert abs(fixes[-1][2] - truth[round(fixes[-1][0], 6)][0]) > 1e-6


def test_magnetometer_points_north_with_the_dip_of_kunv():
    sim, sn = make("runway", mag_noise_g=0.0005, mag_bias_g=0.0)
    m = np.zeros(3)
    n = 200
    for _ in range(n):
        sim.step(1)
        m += sn.sample()[0][0][SN.Y_MAG : SN.Y_MAG + 3]
    m_b = m / n
    m_n = np.array(frames.mat_vec(c_b2n(sim), *m_b))
    decl = math.degrees(math.atan2(m_n[1], m_n[0]))
    dip = math.degrees(math.atan2(m_n[2], math.hypot(m_n[0], m_n[1])))
    total = float(np.linalg.norm(m_n))
    print(f"\nKUNV field: declination {decl:.2f} deg, dip {dip:.2f} deg, {total:.4f} G")
    # WMM-2025 at 40.85 N 77.84 W: declination about 10.6 deg west, dip about 66.5 deg
    assert m_n[0] > 0.15
    assert -11.5 < decl < -9.5
    assert 65.5 < dip < 67.5
    assert 0.50 < total < 0.53
    # the reading is in body axes: heading 236 deg, body x points away from magnetic north
    wmm = SN.earth_field_ned(40.8543, -77.8391, 379.3, 2025.5)
    np.testing.assert_allclose(m_b, frames.mat_t_vec(c_b2n(sim), *wmm), atol=2e-4)
    assert m_b[0] < -0.05


def test_magnetometer_dip_follows_the_position():
    n_lat = SN.earth_field_ned(60.0, 10.0, 0.0, 2025.5)
    s_lat = SN.earth_field_ned(-45.0, 170.0, 0.0, 2025.5)
    eq = SN.earth_field_ned(0.0, -50.0, 0.0, 2025.5)
    assert n_lat[2] > 0.4 and s_lat[2] < -0.4  # down in the north, up in the south
    assert abs(math.degrees(math.atan2(eq[2], math.hypot(eq[0], eq[1])))) < 30.0


def test_pitot_alpha_beta_and_rangefinder_geometry():
    q = SN.impact_pressure(50.0, 101325.0, 340.29)
    assert q == pytest.approx(0.5 * 1.225 * 50.0**2 * (1 + 0.25 * (50 / 340.29) ** 2), rel=1e-3)
    assert SN.impact_pressure(-5.0, 101325.0, 340.0) == 0.0
    sim, sn = make("air", pitot_noise_pa=0.0)
    y = sn.sample()[0][0]
    o = sn.outs[0][0]
    a, b = math.radians(o[D.O_ALPHA_DEG]), math.radians(o[D.O_BETA_DEG])
    u = o[D.O_AIRSPEED_MPS] * math.cos(a) * math.cos(b)
    assert y[SN.Y_DIFF_PA] == pytest.approx(
        SN.impact_pressure(u, o[D.O_P_STATIC_PA], o[D.O_A_MPS]), rel=1e-9
    )
    # at 20 deg of alpha and 10 of beta the pitot sees (cos a cos b)^2 of the head-on value
    f = sim.fleets[0]
    out = sn.outs[0].copy()
    ys = np.zeros_like(sn.ys[0])
    for alpha, beta in ((0.0, 0.0), (20.0, 10.0)):
        out[0, D.O_ALPHA_DEG], out[0, D.O_BETA_DEG] = alpha, beta
        SN.sample(f.x, out, sn.mag_ned[0], sn.params[0], sn.states[0].copy(), sim.env, ys)
        if alpha == 0.0:
            head_on = ys[0, SN.Y_DIFF_PA]
    ratio = ys[0, SN.Y_DIFF_PA] / head_on
    c2 = (math.cos(math.radians(20.0)) * math.cos(math.radians(10.0))) ** 2
    assert ratio == pytest.approx(c2, rel=0.01)
    assert y[SN.Y_RNG_M] == -1.0  # 1000 m up: beyond the rangefinder's 40 m
    sim, sn = make("runway", rng_noise_m=0.0)
    y = sn.sample()[0][0]
    o = sn.outs[0][0]
    h_cg = o[D.O_H_MSL_M] - 378.0
    tilt = math.acos(c_b2n(sim)[8])
    assert y[SN.Y_RNG_M] == pytest.approx(h_cg / math.cos(tilt), abs=1e-6)
    assert 0.5 < y[SN.Y_RNG_M] < 2.0


def test_readings_never_constant_and_reproducible():
    sim, sn = make("runway")
    rows = []
    for _ in range(50):
        sim.step(1)
        rows.append(sn.sample()[0][0].copy())
    rows = np.array(rows)
    varying = [
        SN.Y_ACC,
        SN.Y_ACC + 1,
        SN.Y_ACC + 2,
        SN.Y_GYRO,
        SN.Y_GYRO + 1,
        SN.Y_GYRO + 2,
        SN.Y_MAG,
        SN.Y_MAG + 1,
        SN.Y_MAG + 2,
        SN.Y_BARO_PA,
        SN.Y_BARO_T_K,
        SN.Y_DIFF_PA,
        SN.Y_RNG_M,
    ]
    for c in varying:
        assert np.all(np.diff(rows[:, c]) != 0.0), c
    sim2, sn2 = make("runway")
    for _ in range(50):
        sim2.step(1)
        last = sn2.sample()[0][0]
    np.testing.assert_array_equal(last, rows[-1])
    # another vehicle id draws other noise
    sim2.fleets[0].x[0, S.VEHICLE_ID] = 7.0
    sn2.reset()
    other = sn2.sample()[0][0]
    assert other[SN.Y_ACC] != sn.sample()[0][0][SN.Y_ACC]


def test_bad_config_is_refused():
    sim = Simulation(scenario.load("default"))
    for bad in (dict(acc_noise=-1.0), dict(gps_rate_hz=0.0), dict(imu_pos_m=(0.0, 1.0))):
        with pytest.raises(ValueError, match="sensors:"):
            SN.Sensors(sim, SN.SensorConfig(**bad))


def test_the_kept_draws_give_the_bits_of_fresh_draws():
    """The constants and drift knots the sensor state keeps (ST_CACHE) read as drawing
    them again every sample: across drift knots, a reset and a new seed."""
    cfg = dict(acc_drift_tau_s=0.05, gyro_drift_tau_s=0.07, baro_drift_tau_s=0.03, vib_acc=0.1)
    sim, sn = make("air", **cfg)
    f, out = sim.fleets[0], sn.outs[0].copy()
    kept, fresh = sn.states[0].copy(), sn.states[0].copy()
    y_kept, y_fresh = np.zeros_like(sn.ys[0]), np.zeros_like(sn.ys[0])
    for k in range(120):  # tens of drift knots of each time constant
        if k == 60:
            sim.env.params[E_SEED] += 1.0
        sim.step(1)
        out[:] = sim.outputs()[0][1]
        SN.sample(f.x, out, sn.mag_ned[0], sn.params[0], kept, sim.env, y_kept)
        fresh[0, SN.ST_CACHE] = 0.0  # nothing kept: every draw made again
        SN.sample(f.x, out, sn.mag_ned[0], sn.params[0], fresh, sim.env, y_fresh)
        assert np.array_equal(y_kept, y_fresh), k
        assert np.array_equal(kept[0, SN.ST_CACHE + 1 :], fresh[0, SN.ST_CACHE + 1 :]), k
    seed, vid = sim.env.params[E_SEED], f.x[0, S.VEHICLE_ID]
    constants = kept[0, SN.ST_CONST : SN.ST_DRIFT]
    assert constants.tolist() == [SN.constant(seed, vid, c) for c in SN.CONST_CHANNELS]
    t = f.x[0, S.TIME]
    for d, channel in enumerate(SN.DRIFT_CHANNELS):
        tau = kept[0, SN.ST_DRIFT + SN.N_DRIFT_SLOT * d + 1]
        assert SN._cached_drift(kept[0], d, seed, vid, t, tau) == SN.drift(
            seed, vid, t, tau, channel
        )


def test_each_kept_constant_is_its_channels_draw():
    """With only the biases on, the accelerometer, gyro and magnetometer read the truth
    plus bias times the channel's own constant, exactly."""
    cfg = dict(acc_noise=0.0, acc_drift=0.0, acc_scale=0.0, acc_bias=0.5)
    cfg.update(gyro_noise=0.0, gyro_drift=0.0, gyro_scale=0.0, gyro_bias=0.1)
    cfg.update(mag_noise_g=0.0, mag_bias_g=0.02, vib_acc=0.0, vib_gyro=0.0)
    sim, sn = make("air", **cfg)
    sn.sample()
    sim.step(1)
    y = sn.sample()[0][0].copy()
    bare = dict(cfg, acc_bias=0.0, gyro_bias=0.0, mag_bias_g=0.0)
    sim2, sn2 = make("air", **bare)
    sn2.sample()
    sim2.step(1)
    y0 = sn2.sample()[0][0]
    seed, vid = sim.env.params[E_SEED], sim.fleets[0].x[0, S.VEHICLE_ID]
    for i in range(3):
        assert y[SN.Y_ACC + i] == y0[SN.Y_ACC + i] + 0.5 * SN.constant(seed, vid, SN.CH_ACC + i)
        assert y[SN.Y_GYRO + i] == y0[SN.Y_GYRO + i] + 0.1 * SN.constant(seed, vid, SN.CH_GYRO + i)
        assert y[SN.Y_MAG + i] == y0[SN.Y_MAG + i] + 0.02 * SN.constant(seed, vid, SN.CH_MAG + i)
