"""Sensor models on the physics side: what an autopilot's sensors read from the true state.

Every model is a pure function of the true state, the sensor parameters and the random
streams of ``sitl.physics.rng`` (keyed by the scenario seed, the vehicle id and the physics step),
plus a small per-vehicle sensor state for the few models with memory (the barometer's
lag, the GPS's latency queue, the last body rates for the angular acceleration). No
clock, no I/O: sampling the same state twice gives the same reading, and a replay gives
the same readings. No reading is ever exactly constant (PX4 declares a sensor whose value
never changes stale and will not arm): every channel carries white noise.

Random draws (``rng.normal(seed, vehicle_id, step, k)``):

- ``k = 3000 + c``: white noise of channel ``c`` (``CH_*``) at physics step ``step``;
- ``k = 3100 + c``: the slow drift of channel ``c``, with the knot index in place of the
  step (see :func:`drift`);
- ``k = 3200 + c`` at ``step = -1``: per-vehicle constants (turn-on biases, scale factors,
  hard-iron offset, vibration phases);
- ``k = 3300 + c`` with the GPS fix index in place of the step: GPS measurement noise.

(The turbulence uses ``k = 1000 .. 1009``.) Noise levels are standard deviations per
sample, whatever the sampling rate.

The models
----------
- **IMU** at its mounting point ``imu_pos_m`` (body axes, relative to the body reference
  point, like every position in a vehicle file; default: the vehicle's dry CG). Specific
  force ``f_imu = f_cg + alpha x r + omega x (omega x r)`` with ``r`` the mount point
  relative to the dry CG and ``alpha`` the angular acceleration taken as the difference
  of the inertial body rates between two samples. Reading
  ``(1 + s) * true + b0 + drift(t) + noise (+ vibration)`` per axis, with the scale factor
  error ``s ~ N(0, scale^2)`` and the turn-on bias ``b0 ~ N(0, bias^2)`` drawn once per
  vehicle. The gyro reads the body rates relative to inertial space (Earth rate
  included on a round Earth). Optional engine vibration: a sine at the crankshaft
  frequency (RPM / 60) of amplitude ``vib * (rpm / vib_rpm_ref)^2`` with a random phase
  per axis.
- **Barometer**: the static pressure and temperature of the atmosphere at the CG; the
  pressure passes a first-order lag ``baro_lag_s``, then gets drift and noise. Its
  pressure altitude is the standard atmosphere's (1976, sea level 101325 Pa,
  geopotential, as altimeters set to 1013.25 hPa read).
- **Magnetometer**: the Earth's field (``mag_ned_gauss``, per vehicle: the World
  Magnetic Model at the vehicle's position and the sensors' date, see :class:`Sensors`)
  rotated into body axes, plus a hard-iron offset ``~ N(0, mag_bias^2)`` per vehicle
  and noise; gauss.
- **GPS**: a fix at every multiple of ``1 / gps_rate_hz`` of simulated time, taken from
  the true state at the first sample at or after that instant, with noise (white plus a
  slow drift) on position and velocity, and delivered ``gps_latency_s`` later (the
  first sample at or after). Before ``gps_fix_delay_s`` the receiver reports no fix
  (fix type 1, at most 3 satellites). The satellite count wanders by about one around
  ``gps_sats``; HDOP and VDOP scale with ``sqrt(gps_sats / sats)``.
- **Pitot / differential pressure**: a pitot tube along body x sees the impact pressure
  of the air velocity component along its axis, ``u = V cos(alpha) cos(beta)``:
  ``qc = p ((1 + 0.2 (u / a)^2)^3.5 - 1)`` (0 when ``u <= 0``), plus offset and noise.
  Its indicated airspeed is ``sqrt(2 dp / 1.225)``, as autopilots compute it.
- **Rangefinder**: distance from its mounting point along body z (down) to the ground
  plane; -1 (ArduPilot's "no data") when the beam is tilted more than ``rng_max_tilt``
  from the ground normal, or the distance is outside ``[rng_min_m, rng_max_m]``.

The noise defaults are those of a hobby-grade MEMS IMU and u-blox GPS, close to what
jMAVSim and ArduPilot's SITL use; every one can be changed in :class:`SensorConfig`.
"""

import math
from dataclasses import dataclass, fields

import numpy as np

from sitl.physics import dynamics, frames, integrators, jit, rng
from sitl.physics import state as S
from sitl.physics.environment import (
    E_A_M,
    E_EARTH,
    E_F,
    E_H0_M,
    E_SEED,
    EARTH_ROUND,
    atmosphere,
    geodesy,
)
from sitl.physics.jit import entry_kernel, kernel

# ---------------------------------------------------------------- noise channels
CH_ACC = 0  # 0, 1, 2
CH_GYRO = 3  # 3, 4, 5
CH_MAG = 6  # 6, 7, 8
CH_BARO = 9
CH_TEMP = 10
CH_PITOT = 11
CH_RNG = 12
CH_GPS_POS = 13  # 13, 14, 15 (north, east, down)
CH_GPS_VEL = 16  # 16, 17, 18
CH_GPS_SATS = 19
CH_GPS_DOP = 20
CH_VIB = 21  # 21..26 vibration phases (accel, gyro)
K_WHITE = 3000
K_DRIFT = 3100
K_CONST = 3200
K_GPS = 3300

# ------------------------------------------------------------------- parameters
SP_ACC_NOISE = 0
SP_ACC_BIAS = 1
SP_ACC_DRIFT = 2
SP_ACC_DRIFT_TAU_S = 3
SP_ACC_SCALE = 4
SP_GYRO_NOISE = 5
SP_GYRO_BIAS = 6
SP_GYRO_DRIFT = 7
SP_GYRO_DRIFT_TAU_S = 8
SP_GYRO_SCALE = 9
SP_IMU_POS = 10  # 3
SP_VIB_ACC = 13
SP_VIB_GYRO = 14
SP_VIB_RPM_REF = 15
SP_BARO_NOISE_PA = 16
SP_BARO_DRIFT_PA = 17
SP_BARO_DRIFT_TAU_S = 18
SP_BARO_LAG_S = 19
SP_TEMP_NOISE_K = 20
SP_MAG_NOISE_G = 21
SP_MAG_BIAS_G = 22
SP_GPS_RATE_HZ = 23
SP_GPS_LATENCY_S = 24
SP_GPS_FIX_DELAY_S = 25
SP_GPS_H_NOISE_M = 26
SP_GPS_V_NOISE_M = 27
SP_GPS_H_DRIFT_M = 28
SP_GPS_V_DRIFT_M = 29
SP_GPS_DRIFT_TAU_S = 30
SP_GPS_VEL_NOISE_MPS = 31
SP_GPS_SATS = 32
SP_GPS_HDOP = 33
SP_GPS_VDOP = 34
SP_PITOT_NOISE_PA = 35
SP_PITOT_OFFSET_PA = 36
SP_RNG_MIN_M = 37
SP_RNG_MAX_M = 38
SP_RNG_NOISE_M = 39
SP_RNG_MAX_TILT_RAD = 40
SP_RNG_POS = 41  # 3
SP_CG = 44  # 3: the vehicle's dry CG (body, from the body reference point), filled in
N_SP = 47

# ---------------------------------------------------------------- sensor state
GPS_QUEUE = 8
"""Fixes that can wait for their latency at once (latency up to 8 GPS periods)."""
GQ_LAT, GQ_LON, GQ_ALT, GQ_VN, GQ_VE, GQ_VD = 0, 1, 2, 3, 4, 5
GQ_FIX, GQ_SATS, GQ_HDOP, GQ_VDOP, GQ_T_VALID, GQ_RELEASE = 6, 7, 8, 9, 10, 11
N_GQ = 12
ST_INIT = 0  # 1 once a sample was taken
ST_T_S = 1  # time of the last sample
ST_OMEGA = 2  # 3: inertial body rates at the last sample
ST_BARO_P = 5  # lagged static pressure
ST_GPS_FIX_INDEX = 6  # index of the last fix taken
ST_GPS_COUNT = 7  # fixes waiting in the queue
ST_GPS_QUEUE = 8  # GPS_QUEUE x N_GQ, oldest first
ST_CACHE = ST_GPS_QUEUE + GPS_QUEUE * N_GQ
"""The vehicle's noise draws that do not change every sample, kept so that they are not
drawn again (each is a pure function of its coordinates, so the readings are the same
bits either way): 1 when filled, the (seed, vehicle id) they are for, then the
per-vehicle constants (``CONST_*``), then per drift channel (``DRIFT_CHANNELS``) its
knot index, time constant and the two knots' values."""
CONST_CHANNELS = (
    (100 + CH_ACC, 100 + CH_ACC + 1, 100 + CH_ACC + 2)  # accelerometer scale factors
    + (CH_ACC, CH_ACC + 1, CH_ACC + 2)  # accelerometer biases
    + (100 + CH_GYRO, 100 + CH_GYRO + 1, 100 + CH_GYRO + 2)  # gyro scale factors
    + (CH_GYRO, CH_GYRO + 1, CH_GYRO + 2)  # gyro biases
    + (CH_MAG, CH_MAG + 1, CH_MAG + 2)  # magnetometer biases
    + tuple(range(CH_VIB, CH_VIB + 6))  # vibration phases (accelerometer, gyro)
)
CONST_ACC_SCALE, CONST_ACC_BIAS, CONST_GYRO_SCALE, CONST_GYRO_BIAS = 0, 3, 6, 9
CONST_MAG_BIAS, CONST_VIB = 12, 15
DRIFT_CHANNELS = (CH_ACC, CH_ACC + 1, CH_ACC + 2, CH_GYRO, CH_GYRO + 1, CH_GYRO + 2, CH_BARO)
"""The drifts drawn every sample; slot d of the cache is channel DRIFT_CHANNELS[d]."""
DRIFT_ACC, DRIFT_GYRO, DRIFT_BARO = 0, 3, 6
N_DRIFT_SLOT = 4
ST_CONST = ST_CACHE + 3
ST_DRIFT = ST_CONST + len(CONST_CHANNELS)
N_ST = ST_DRIFT + N_DRIFT_SLOT * len(DRIFT_CHANNELS)
_CONST_CHANNELS = np.array(CONST_CHANNELS, dtype=np.int64)

# --------------------------------------------------------------------- readings
Y_T_S = 0
Y_ACC = 1  # 3: specific force at the IMU, body, m/s^2
Y_GYRO = 4  # 3: body rates, rad/s
Y_MAG = 7  # 3: magnetic field, body, gauss
Y_BARO_PA = 10
Y_BARO_T_K = 11
Y_BARO_ALT_M = 12  # pressure altitude of the measured pressure
Y_DIFF_PA = 13  # pitot differential (impact) pressure
Y_IAS_MPS = 14  # indicated airspeed of that pressure
Y_RNG_M = 15  # rangefinder distance, -1 for no return
Y_GPS_NEW = 16  # 1 when a fix was delivered at this sample
Y_GPS_LAT_DEG = 17
Y_GPS_LON_DEG = 18
Y_GPS_ALT_M = 19  # MSL
Y_GPS_VN = 20
Y_GPS_VE = 21
Y_GPS_VD = 22
Y_GPS_FIX = 23  # 0 none yet, 1 no fix, 3 3D fix
Y_GPS_SATS = 24
Y_GPS_HDOP = 25
Y_GPS_VDOP = 26
Y_GPS_T_VALID_S = 27  # simulated time the delivered fix was taken at
N_Y = 28

RHO0 = 1.225
"""Sea-level standard density [kg/m^3], the reference of indicated airspeed."""


@dataclass
class SensorConfig:
    """Sensor parameters, SI (standard deviations unless said otherwise)."""

    acc_noise: float = 0.05  # m/s^2 per sample
    acc_bias: float = 0.02  # turn-on bias, m/s^2
    acc_drift: float = 0.01  # slow bias wander (knots), m/s^2
    acc_drift_tau_s: float = 300.0
    acc_scale: float = 0.002  # scale-factor error
    gyro_noise: float = 0.005  # rad/s per sample
    gyro_bias: float = 0.002  # rad/s
    gyro_drift: float = 0.0005  # rad/s
    gyro_drift_tau_s: float = 300.0
    gyro_scale: float = 0.002
    imu_pos_m: tuple | None = None  # body, from the body reference point; None: dry CG
    vib_acc: float = 0.0  # engine vibration amplitude at vib_rpm_ref, m/s^2 (0: off)
    vib_gyro: float = 0.0  # rad/s
    vib_rpm_ref: float = 2400.0
    baro_noise_pa: float = 1.0
    baro_drift_pa: float = 5.0
    baro_drift_tau_s: float = 600.0
    baro_lag_s: float = 0.05  # first-order time constant
    temp_noise_k: float = 0.05
    mag_noise_g: float = 0.003
    mag_bias_g: float = 0.003  # hard-iron offset per vehicle
    gps_rate_hz: float = 5.0
    gps_latency_s: float = 0.11
    gps_fix_delay_s: float = 1.0
    gps_h_noise_m: float = 0.2
    gps_v_noise_m: float = 0.4
    gps_h_drift_m: float = 0.5
    gps_v_drift_m: float = 1.0
    gps_drift_tau_s: float = 120.0
    gps_vel_noise_mps: float = 0.05
    gps_sats: float = 12.0
    gps_hdop: float = 0.8
    gps_vdop: float = 1.2
    pitot_noise_pa: float = 0.5
    pitot_offset_pa: float = 0.0
    rng_min_m: float = 0.1
    rng_max_m: float = 40.0
    rng_noise_m: float = 0.02
    rng_max_tilt_deg: float = 45.0
    rng_pos_m: tuple | None = None  # body, from the body reference point; None: dry CG
    date_year: float = 2025.5  # decimal year for the World Magnetic Model

    def params(self, model):
        """The kernel's parameter vector (N_SP,) for a vehicle ``dynamics.Model``."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_pos_m"):
                if v is not None and (len(v) != 3 or not all(math.isfinite(c) for c in v)):
                    raise ValueError(f"sensors: {f.name} = {v!r}: expected 3 finite numbers")
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"sensors: {f.name} = {v!r}: must be a finite number >= 0")
        if not self.gps_rate_hz > 0.0:
            raise ValueError(f"sensors: gps_rate_hz = {self.gps_rate_hz!r}: must be > 0")
        if self.gps_latency_s * self.gps_rate_hz > GPS_QUEUE - 1:
            raise ValueError(
                f"sensors: gps_latency_s = {self.gps_latency_s!r}: at most "
                f"{GPS_QUEUE - 1} GPS periods"
            )
        if not self.rng_max_m > self.rng_min_m:
            raise ValueError("sensors: rng_max_m must be > rng_min_m")
        p = np.zeros(N_SP)
        cg = model.params[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3]
        p[SP_ACC_NOISE] = self.acc_noise
        p[SP_ACC_BIAS] = self.acc_bias
        p[SP_ACC_DRIFT] = self.acc_drift
        p[SP_ACC_DRIFT_TAU_S] = max(self.acc_drift_tau_s, 1e-3)
        p[SP_ACC_SCALE] = self.acc_scale
        p[SP_GYRO_NOISE] = self.gyro_noise
        p[SP_GYRO_BIAS] = self.gyro_bias
        p[SP_GYRO_DRIFT] = self.gyro_drift
        p[SP_GYRO_DRIFT_TAU_S] = max(self.gyro_drift_tau_s, 1e-3)
        p[SP_GYRO_SCALE] = self.gyro_scale
        p[SP_IMU_POS : SP_IMU_POS + 3] = cg if self.imu_pos_m is None else self.imu_pos_m
        p[SP_VIB_ACC] = self.vib_acc
        p[SP_VIB_GYRO] = self.vib_gyro
        p[SP_VIB_RPM_REF] = max(self.vib_rpm_ref, 1.0)
        p[SP_BARO_NOISE_PA] = self.baro_noise_pa
        p[SP_BARO_DRIFT_PA] = self.baro_drift_pa
        p[SP_BARO_DRIFT_TAU_S] = max(self.baro_drift_tau_s, 1e-3)
        p[SP_BARO_LAG_S] = self.baro_lag_s
        p[SP_TEMP_NOISE_K] = self.temp_noise_k
        p[SP_MAG_NOISE_G] = self.mag_noise_g
        p[SP_MAG_BIAS_G] = self.mag_bias_g
        p[SP_GPS_RATE_HZ] = self.gps_rate_hz
        p[SP_GPS_LATENCY_S] = self.gps_latency_s
        p[SP_GPS_FIX_DELAY_S] = self.gps_fix_delay_s
        p[SP_GPS_H_NOISE_M] = self.gps_h_noise_m
        p[SP_GPS_V_NOISE_M] = self.gps_v_noise_m
        p[SP_GPS_H_DRIFT_M] = self.gps_h_drift_m
        p[SP_GPS_V_DRIFT_M] = self.gps_v_drift_m
        p[SP_GPS_DRIFT_TAU_S] = max(self.gps_drift_tau_s, 1e-3)
        p[SP_GPS_VEL_NOISE_MPS] = self.gps_vel_noise_mps
        p[SP_GPS_SATS] = max(self.gps_sats, 4.0)
        p[SP_GPS_HDOP] = self.gps_hdop
        p[SP_GPS_VDOP] = self.gps_vdop
        p[SP_PITOT_NOISE_PA] = self.pitot_noise_pa
        p[SP_PITOT_OFFSET_PA] = self.pitot_offset_pa
        p[SP_RNG_MIN_M] = self.rng_min_m
        p[SP_RNG_MAX_M] = self.rng_max_m
        p[SP_RNG_NOISE_M] = self.rng_noise_m
        p[SP_RNG_MAX_TILT_RAD] = math.radians(self.rng_max_tilt_deg)
        p[SP_RNG_POS : SP_RNG_POS + 3] = cg if self.rng_pos_m is None else self.rng_pos_m
        p[SP_CG : SP_CG + 3] = cg
        return p


# ------------------------------------------------------------------ kernels
@kernel
def drift(seed, vehicle_id, t_s, tau_s, channel):
    """A slow random wander of unit size: knots ``N(0, 1)`` every ``tau_s`` seconds of
    simulated time, linear in between; a pure function of (seed, vehicle, time)."""
    u = max(t_s, 0.0) / tau_s
    j = float(math.floor(u))
    frac = u - j
    a = rng.normal(seed, vehicle_id, j, K_DRIFT + channel)
    b = rng.normal(seed, vehicle_id, j + 1.0, K_DRIFT + channel)
    return a + (b - a) * frac


@kernel
def constant(seed, vehicle_id, channel):
    """A per-vehicle constant ``N(0, 1)`` (turn-on bias, scale factor, phase)."""
    return rng.normal(seed, vehicle_id, -1, K_CONST + channel)


@kernel
def white(seed, vehicle_id, step, channel):
    """White noise ``N(0, 1)`` of one channel at one physics step."""
    return rng.normal(seed, vehicle_id, step, K_WHITE + channel)


@kernel
def _fill_cache(st, seed, vehicle_id):
    """Draw the vehicle's constants into the cache block of ``st`` (ST_CACHE) for
    (seed, vehicle_id), and empty its drift slots."""
    st[ST_CACHE] = 1.0
    st[ST_CACHE + 1] = seed
    st[ST_CACHE + 2] = vehicle_id
    for m in range(_CONST_CHANNELS.shape[0]):
        st[ST_CONST + m] = constant(seed, vehicle_id, _CONST_CHANNELS[m])
    for d in range(len(DRIFT_CHANNELS)):
        st[ST_DRIFT + N_DRIFT_SLOT * d] = -1.0  # no knot index is negative


@kernel
def _cached_drift(st, d, seed, vehicle_id, t_s, tau_s):
    """:func:`drift` of channel DRIFT_CHANNELS[d], its knots kept in cache slot d while
    they stay the same (the same arithmetic, so the same bits)."""
    u = max(t_s, 0.0) / tau_s
    j = float(math.floor(u))
    frac = u - j
    slot = ST_DRIFT + N_DRIFT_SLOT * d
    if st[slot] != j or st[slot + 1] != tau_s:
        channel = DRIFT_CHANNELS[d]
        st[slot] = j
        st[slot + 1] = tau_s
        st[slot + 2] = rng.normal(seed, vehicle_id, j, K_DRIFT + channel)
        st[slot + 3] = rng.normal(seed, vehicle_id, j + 1.0, K_DRIFT + channel)
    a, b = st[slot + 2], st[slot + 3]
    return a + (b - a) * frac


@kernel
def impact_pressure(u_mps, p_pa, a_mps):
    """Pitot impact pressure (subsonic, isentropic) of the air speed ``u`` along it."""
    if u_mps <= 0.0 or a_mps <= 0.0:
        return 0.0
    m = u_mps / a_mps
    return p_pa * ((1.0 + 0.2 * m * m) ** 3.5 - 1.0)


@kernel
def _sample_one(x, out, mag_ned, p, st, env, y):
    seed = env.params[E_SEED]
    vid = x[S.VEHICLE_ID]
    step = x[S.STEP]
    t = x[S.TIME]
    if st[ST_INIT] > 0.0 and t < st[ST_T_S]:
        st[ST_INIT] = 0.0  # time went back: a reset, start again
        st[ST_GPS_COUNT] = 0.0
    first = st[ST_INIT] == 0.0
    dt = 0.0 if first else t - st[ST_T_S]
    if st[ST_CACHE] == 0.0 or st[ST_CACHE + 1] != seed or st[ST_CACHE + 2] != vid:
        _fill_cache(st, seed, vid)
    kin = dynamics.kinematics(x, env)
    c_b2n = kin[1]
    n_loc, e_loc, d_loc, h = kin[2], kin[3], kin[4], kin[5]
    y[Y_T_S] = t

    # ---------------------------------------------------------------- IMU
    wx = out[dynamics.O_P_I_RADPS]
    wy = out[dynamics.O_Q_I_RADPS]
    wz = out[dynamics.O_R_I_RADPS]
    if dt > 0.0:
        ax = (wx - st[ST_OMEGA]) / dt
        ay = (wy - st[ST_OMEGA + 1]) / dt
        az = (wz - st[ST_OMEGA + 2]) / dt
    else:
        ax = ay = az = 0.0
    rx = p[SP_IMU_POS] - p[SP_CG]
    ry = p[SP_IMU_POS + 1] - p[SP_CG + 1]
    rz = p[SP_IMU_POS + 2] - p[SP_CG + 2]
    c1 = frames.cross(ax, ay, az, rx, ry, rz)
    wr = frames.cross(wx, wy, wz, rx, ry, rz)
    c2 = frames.cross(wx, wy, wz, wr[0], wr[1], wr[2])
    f = (
        out[dynamics.O_AX_B_MPS2] + c1[0] + c2[0],
        out[dynamics.O_AY_B_MPS2] + c1[1] + c2[1],
        out[dynamics.O_AZ_B_MPS2] + c1[2] + c2[2],
    )
    w = (wx, wy, wz)
    rpm = out[dynamics.O_RPM]
    vib = (rpm / p[SP_VIB_RPM_REF]) ** 2
    phase = 2.0 * math.pi * rpm / 60.0 * t
    for i in range(3):
        ca = CH_ACC + i
        cw = CH_GYRO + i
        acc = (
            (1.0 + p[SP_ACC_SCALE] * st[ST_CONST + CONST_ACC_SCALE + i]) * f[i]
            + p[SP_ACC_BIAS] * st[ST_CONST + CONST_ACC_BIAS + i]
            + p[SP_ACC_DRIFT]
            * _cached_drift(st, DRIFT_ACC + i, seed, vid, t, p[SP_ACC_DRIFT_TAU_S])
            + p[SP_ACC_NOISE] * white(seed, vid, step, ca)
        )
        gyr = (
            (1.0 + p[SP_GYRO_SCALE] * st[ST_CONST + CONST_GYRO_SCALE + i]) * w[i]
            + p[SP_GYRO_BIAS] * st[ST_CONST + CONST_GYRO_BIAS + i]
            + p[SP_GYRO_DRIFT]
            * _cached_drift(st, DRIFT_GYRO + i, seed, vid, t, p[SP_GYRO_DRIFT_TAU_S])
            + p[SP_GYRO_NOISE] * white(seed, vid, step, cw)
        )
        if p[SP_VIB_ACC] > 0.0 or p[SP_VIB_GYRO] > 0.0:
            acc += p[SP_VIB_ACC] * vib * math.sin(phase + 3.0 * st[ST_CONST + CONST_VIB + i])
            gyr += p[SP_VIB_GYRO] * vib * math.sin(phase + 3.0 * st[ST_CONST + CONST_VIB + 3 + i])
        y[Y_ACC + i] = acc
        y[Y_GYRO + i] = gyr
    st[ST_OMEGA] = wx
    st[ST_OMEGA + 1] = wy
    st[ST_OMEGA + 2] = wz

    # ------------------------------------------------------- magnetometer
    mb = frames.mat_t_vec(c_b2n, mag_ned[0], mag_ned[1], mag_ned[2])
    for i in range(3):
        c = CH_MAG + i
        y[Y_MAG + i] = (
            mb[i]
            + p[SP_MAG_BIAS_G] * st[ST_CONST + CONST_MAG_BIAS + i]
            + p[SP_MAG_NOISE_G] * white(seed, vid, step, c)
        )

    # ---------------------------------------------------------- barometer
    p_true = out[dynamics.O_P_STATIC_PA]
    if first or p[SP_BARO_LAG_S] <= 0.0:
        st[ST_BARO_P] = p_true
    elif dt > 0.0:
        st[ST_BARO_P] += (p_true - st[ST_BARO_P]) * (1.0 - math.exp(-dt / p[SP_BARO_LAG_S]))
    p_meas = (
        st[ST_BARO_P]
        + p[SP_BARO_DRIFT_PA] * _cached_drift(st, DRIFT_BARO, seed, vid, t, p[SP_BARO_DRIFT_TAU_S])
        + p[SP_BARO_NOISE_PA] * white(seed, vid, step, CH_BARO)
    )
    y[Y_BARO_PA] = p_meas
    y[Y_BARO_T_K] = out[dynamics.O_T_K] + p[SP_TEMP_NOISE_K] * white(seed, vid, step, CH_TEMP)
    y[Y_BARO_ALT_M] = atmosphere.pressure_altitude_m(p_meas)

    # ------------------------------------------------------------- pitot
    v_air = out[dynamics.O_AIRSPEED_MPS]
    alpha = math.radians(out[dynamics.O_ALPHA_DEG])
    beta = math.radians(out[dynamics.O_BETA_DEG])
    u_air = v_air * math.cos(alpha) * math.cos(beta)
    dp = (
        impact_pressure(u_air, p_true, out[dynamics.O_A_MPS])
        + p[SP_PITOT_OFFSET_PA]
        + p[SP_PITOT_NOISE_PA] * white(seed, vid, step, CH_PITOT)
    )
    y[Y_DIFF_PA] = dp
    y[Y_IAS_MPS] = math.sqrt(2.0 * max(dp, 0.0) / RHO0)

    # ------------------------------------------------------- rangefinder
    ox = p[SP_RNG_POS] - p[SP_CG]
    oy = p[SP_RNG_POS + 1] - p[SP_CG + 1]
    oz = p[SP_RNG_POS + 2] - p[SP_CG + 2]
    off = frames.mat_vec(c_b2n, ox, oy, oz)
    g = env.ground
    if env.params[E_EARTH] == EARTH_ROUND:  # the local level plane under the vehicle
        sx, sy, sz = off[0], off[1], off[2] - (h - g[0, 2])
        px, py, pz = 0.0, 0.0, 0.0
        nx, ny, nz = 0.0, 0.0, -1.0
    else:
        sx, sy, sz = n_loc + off[0], e_loc + off[1], d_loc + off[2]
        px, py, pz = g[0, 0], g[0, 1], env.params[E_H0_M] - g[0, 2]
        nx, ny, nz = g[0, 3], g[0, 4], g[0, 5]
    dx, dy, dz = c_b2n[2], c_b2n[5], c_b2n[8]  # body z in NED
    cos_tilt = -(nx * dx + ny * dy + nz * dz)
    rng_m = -1.0
    if cos_tilt > math.cos(p[SP_RNG_MAX_TILT_RAD]) and cos_tilt > 1e-6:
        dist = (nx * (px - sx) + ny * (py - sy) + nz * (pz - sz)) / -cos_tilt
        dist += p[SP_RNG_NOISE_M] * white(seed, vid, step, CH_RNG)
        if p[SP_RNG_MIN_M] <= dist <= p[SP_RNG_MAX_M]:
            rng_m = dist
    y[Y_RNG_M] = rng_m

    # --------------------------------------------------------------- GPS
    y[Y_GPS_NEW] = 0.0
    if first:
        st[ST_GPS_FIX_INDEX] = -1.0
        st[ST_GPS_COUNT] = 0.0
        for k in range(Y_GPS_LAT_DEG, N_Y):
            y[k] = 0.0
    period = 1.0 / p[SP_GPS_RATE_HZ]
    j = float(math.floor(t / period + 1e-9))
    q = ST_GPS_QUEUE
    if j > st[ST_GPS_FIX_INDEX]:
        st[ST_GPS_FIX_INDEX] = j
        n_q = int(st[ST_GPS_COUNT])
        if n_q == GPS_QUEUE:  # full: drop the oldest
            for m in range(GPS_QUEUE - 1):
                for k in range(N_GQ):
                    st[q + m * N_GQ + k] = st[q + (m + 1) * N_GQ + k]
            n_q -= 1
        slot = q + n_q * N_GQ
        tau = p[SP_GPS_DRIFT_TAU_S]
        en = p[SP_GPS_H_NOISE_M] * rng.normal(seed, vid, j, K_GPS + 0) + p[
            SP_GPS_H_DRIFT_M
        ] * drift(seed, vid, t, tau, CH_GPS_POS)
        ee = p[SP_GPS_H_NOISE_M] * rng.normal(seed, vid, j, K_GPS + 1) + p[
            SP_GPS_H_DRIFT_M
        ] * drift(seed, vid, t, tau, CH_GPS_POS + 1)
        ed = p[SP_GPS_V_NOISE_M] * rng.normal(seed, vid, j, K_GPS + 2) + p[
            SP_GPS_V_DRIFT_M
        ] * drift(seed, vid, t, tau, CH_GPS_POS + 2)
        lat = math.radians(out[dynamics.O_LAT_DEG])
        h_msl = out[dynamics.O_H_MSL_M]
        r_m, r_n = geodesy.radii_of_curvature(lat, env.params[E_A_M], env.params[E_F])
        coslat = max(math.cos(lat), 1e-9)
        st[slot + GQ_LAT] = out[dynamics.O_LAT_DEG] + math.degrees(en / (r_m + h_msl))
        st[slot + GQ_LON] = out[dynamics.O_LON_DEG] + math.degrees(ee / ((r_n + h_msl) * coslat))
        st[slot + GQ_ALT] = h_msl - ed
        sv = p[SP_GPS_VEL_NOISE_MPS]
        st[slot + GQ_VN] = out[dynamics.O_VN_MPS] + sv * rng.normal(seed, vid, j, K_GPS + 3)
        st[slot + GQ_VE] = out[dynamics.O_VE_MPS] + sv * rng.normal(seed, vid, j, K_GPS + 4)
        st[slot + GQ_VD] = out[dynamics.O_VD_MPS] + sv * rng.normal(seed, vid, j, K_GPS + 5)
        sats = float(math.floor(p[SP_GPS_SATS] + 0.5 + drift(seed, vid, t, 30.0, CH_GPS_SATS)))
        sats = max(sats, 4.0)
        dop = math.sqrt(p[SP_GPS_SATS] / sats) * (1.0 + 0.02 * rng.normal(seed, vid, j, K_GPS + 6))
        fix = 3.0
        if t < p[SP_GPS_FIX_DELAY_S]:
            fix = 1.0
            sats = min(sats, 3.0)
        st[slot + GQ_FIX] = fix
        st[slot + GQ_SATS] = sats
        st[slot + GQ_HDOP] = p[SP_GPS_HDOP] * dop
        st[slot + GQ_VDOP] = p[SP_GPS_VDOP] * dop
        st[slot + GQ_T_VALID] = t
        st[slot + GQ_RELEASE] = t + p[SP_GPS_LATENCY_S]
        st[ST_GPS_COUNT] = n_q + 1.0
    # deliver every fix whose latency has passed (the newest one is the reading)
    n_q = int(st[ST_GPS_COUNT])
    done = 0
    while done < n_q and st[q + done * N_GQ + GQ_RELEASE] <= t + 1e-9:
        done += 1
    if done > 0:
        src = q + (done - 1) * N_GQ
        y[Y_GPS_NEW] = 1.0
        y[Y_GPS_LAT_DEG] = st[src + GQ_LAT]
        y[Y_GPS_LON_DEG] = st[src + GQ_LON]
        y[Y_GPS_ALT_M] = st[src + GQ_ALT]
        y[Y_GPS_VN] = st[src + GQ_VN]
        y[Y_GPS_VE] = st[src + GQ_VE]
        y[Y_GPS_VD] = st[src + GQ_VD]
        y[Y_GPS_FIX] = st[src + GQ_FIX]
        y[Y_GPS_SATS] = st[src + GQ_SATS]
        y[Y_GPS_HDOP] = st[src + GQ_HDOP]
        y[Y_GPS_VDOP] = st[src + GQ_VDOP]
        y[Y_GPS_T_VALID_S] = st[src + GQ_T_VALID]
        for m in range(n_q - done):
            for k in range(N_GQ):
                st[q + m * N_GQ + k] = st[q + (m + done) * N_GQ + k]
        st[ST_GPS_COUNT] = n_q - done

    st[ST_INIT] = 1.0
    st[ST_T_S] = t


@kernel
def sample(xs, outs, mag_ned, params, states, env, ys):
    """Readings ``ys`` (N, N_Y) of every vehicle of a fleet from its states ``xs``
    (N, NX), their ``dynamics`` outputs ``outs`` (N, N_OUT), the Earth's field
    ``mag_ned`` (N, 3) gauss, the sensor parameters ``params`` (N_SP,) and the sensor
    states ``states`` (N, N_ST, updated in place)."""
    for i in range(xs.shape[0]):
        _sample_one(xs[i], outs[i], mag_ned[i], params, states[i], env, ys[i])


@entry_kernel
def measure(xs, us, model, env, outs, mag_ned, params, states, ys):
    """:func:`sitl.physics.integrators.outputs` and :func:`sample` in one call (one dispatch)."""
    dx = np.empty(S.NX)
    scratch = np.empty(dynamics.N_WORK)
    for i in range(xs.shape[0]):
        dynamics.evaluate_work(xs[i], us[i], model, env, dx, outs[i], scratch)
        _sample_one(xs[i], outs[i], mag_ned[i], params, states[i], env, ys[i])


@entry_kernel
def advance_and_measure(
    rows,
    xs,
    us,
    dx_prev,
    model,
    env,
    dt,
    n_steps,
    method,
    normalize,
    outs,
    mag_ned,
    params,
    states,
    ys,
):
    """The autopilots' lockstep frame for a fleet, in one call: the controls ``us[k]``
    of vehicle k set to ``rows[k]`` (a tuple of (NU,) arrays, one per vehicle, the
    autopilots' controls, as the control arbiter applies the winning source's), n_steps
    of dt s (:func:`sitl.physics.integrators.advance`), then :func:`measure`. Returns
    the status bits."""
    for k in range(len(rows)):
        row = rows[k]
        for j in range(row.shape[0]):
            us[k, j] = row[j]
    status = integrators.advance(xs, us, dx_prev, model, env, dt, n_steps, method, normalize)
    measure(xs, us, model, env, outs, mag_ned, params, states, ys)
    return status


# ------------------------------------------------------------ the field model
def earth_field_ned(lat_deg, lon_deg, h_m, date_year):
    """The World Magnetic Model's field (north, east, down) in gauss at a position
    (geodetic degrees, m above the ellipsoid) and decimal year (pygeomag, WMM-2025)."""
    from pygeomag import GeoMag

    gm = _geomag_cache.get("gm")
    if gm is None:
        gm = _geomag_cache["gm"] = GeoMag()
    r = gm.calculate(
        glat=float(lat_deg),
        glon=float(lon_deg),
        alt=float(h_m) / 1000.0,
        time=float(date_year),
        allow_date_outside_lifespan=True,
    )
    return r.x * 1e-5, r.y * 1e-5, r.z * 1e-5


_geomag_cache = {}

FIELD_REFRESH_M = 500.0
"""The field is recomputed when a vehicle has moved this far from where it was."""


class EarthField:
    """The World Magnetic Model's field (NED, gauss) at each vehicle, recomputed when it
    has moved more than FIELD_REFRESH_M: the one field model of every magnetometer (the
    sensor models here, MAVLink's HIGHRES_IMU, Zenoh's truth sensors)."""

    def __init__(self, date_year=SensorConfig.date_year):
        self.date_year = date_year
        self._field = {}  # key -> ((x, y, z) ECEF m where computed, (n, e, d) gauss)
        self.updates = 0

    def at(self, key, out):
        """The field (n, e, d) gauss for vehicle ``key`` at its outputs ``out`` (N_OUT,)."""
        pos = tuple(float(v) for v in out[dynamics.O_X_ECEF_M : dynamics.O_Z_ECEF_M + 1])
        known = self._field.get(key)
        if known is None or math.dist(pos, known[0]) > FIELD_REFRESH_M:
            lat, lon = out[dynamics.O_LAT_DEG], out[dynamics.O_LON_DEG]
            field = earth_field_ned(lat, lon, out[dynamics.O_H_MSL_M], self.date_year)
            known = self._field[key] = (pos, field)
            self.updates += 1
        return known[1]


class Sensors:
    """The sensors of every vehicle of a :class:`sitl.runtime.sim.Simulation`.

    :meth:`sample` evaluates the true outputs (``self.outs``, one (N, N_OUT) array per
    fleet, as ``sim.outputs()`` gives them) and the readings (``self.ys``, (N, N_Y) per
    fleet) into arrays allocated once. ``config`` is one :class:`SensorConfig` for all
    vehicles or a list with one per fleet.
    """

    def __init__(self, sim, config=None):
        self.sim = sim
        configs = config if isinstance(config, (list, tuple)) else [config] * len(sim.fleets)
        self.configs = [c if c is not None else SensorConfig() for c in configs]
        self.params = [c.params(f.model) for c, f in zip(self.configs, sim.fleets, strict=True)]
        self.outs = [np.zeros((f.x.shape[0], dynamics.N_OUT)) for f in sim.fleets]
        self.ys = [np.zeros((f.x.shape[0], N_Y)) for f in sim.fleets]
        self.states = [np.zeros((f.x.shape[0], N_ST)) for f in sim.fleets]
        self.mag_ned = [np.zeros((f.x.shape[0], 3)) for f in sim.fleets]
        self.fields = [EarthField(c.date_year) for c in self.configs]
        self._field_t = -math.inf
        self._measure = [None] * len(sim.fleets)  # compiled per fleet (sitl.physics.jit.bind)

    def reset(self, fleet_index=None, row=None):
        """Forget the sensor memories (all, one fleet, or one vehicle)."""
        for fi, st in enumerate(self.states):
            if fleet_index is None or fi == fleet_index:
                if row is None:
                    st[:] = 0.0
                else:
                    st[row] = 0.0

    def truth(self):
        """Evaluate the true outputs only (``self.outs``)."""
        env = self.sim.env
        for f, out in zip(self.sim.fleets, self.outs, strict=True):
            integrators.outputs(f.x, f.u, f.model, env, out)
        return self.outs

    def sample(self):
        """Evaluate the true outputs and the readings of every vehicle; returns ``ys``."""
        sim = self.sim
        env = sim.env
        t = sim.t_s
        if self.field_due(t):
            self._field_t = t
            self.truth()
            self.update_field()
        for k, f in enumerate(sim.fleets):
            args = (
                f.x,
                f.u,
                f.model,
                env,
                self.outs[k],
                self.mag_ned[k],
                self.params[k],
                self.states[k],
                self.ys[k],
            )
            if self._measure[k] is None:
                self._measure[k] = jit.bind(measure, *args)
            self._measure[k](*args)
        return self.ys

    @property
    def field_t_s(self):
        """Simulated time (s) of the last refresh of the Earth's field (-inf: none yet)."""
        return self._field_t

    def field_due(self, t_s):
        """True when :meth:`sample` at simulated time ``t_s`` (s) refreshes the Earth's
        field (once a simulated second)."""
        return t_s - self._field_t >= 1.0 or t_s < self._field_t

    @property
    def field_updates(self):
        """How many times the field has been computed."""
        return sum(f.updates for f in self.fields)

    def update_field(self):
        """Recompute the Earth's field for vehicles that moved more than FIELD_REFRESH_M
        (positions from ``self.outs``; call after :meth:`truth` or :meth:`sample`)."""
        for k, out in enumerate(self.outs):
            for i in range(out.shape[0]):
                self.mag_ned[k][i] = self.fields[k].at(i, out[i])
