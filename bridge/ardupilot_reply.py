"""The JSON reply ArduPilot's SITL reads every frame (:mod:`bridge.ardupilot` states its
keys, frames and units), written by a compiled kernel (:func:`write_reply`) into a
preallocated buffer: fixed decimals per number (``REPLY_KEYS``), no formatting or
allocation per number; the whole ordinary lockstep frame of every instance in one
compiled call (:func:`frame`: the servo packets' controls, the physics steps, the
sensors, the replies); and a run of such frames with the sockets' receiving and sending
compiled too (:func:`serve_frames`, libc's ``recvfrom`` and ``sendto`` called from it).

A module of its own so that the fuzzer can instrument :mod:`bridge.ardupilot` (numba
compiles a kernel from its plain bytecode).
"""

import math

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment as E
from sitl.physics import frames
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.physics.jit import entry_kernel, kernel

REPLY_KEYS = (
    ('\n{"timestamp":', 9),
    (',"imu":{"gyro":[', 7),
    (",", 7),
    (",", 7),
    ('],"accel_body":[', 6),
    (",", 6),
    (",", 6),
    (']},"position":[', 4),
    (",", 4),
    (",", 4),
    ('],"velocity":[', 5),
    (",", 5),
    (",", 5),
    ('],"quaternion":[', 8),
    (",", 8),
    (",", 8),
    (",", 8),
    ('],"airspeed":', 4),
    (',"velocity_wind":[', 4),
    (",", 4),
    (",", 4),
    ('],"rng_1":', 4),
)
"""The reply as (text before a number, the number's decimals), in order; then "}\n"."""
REPLY_TAIL = "}\n"
_TEXT = np.frombuffer("".join(t for t, _ in REPLY_KEYS).encode() + REPLY_TAIL.encode(), np.uint8)
_TEXT_END = np.cumsum([len(t) for t, _ in REPLY_KEYS] + [len(REPLY_TAIL)]).astype(np.int64)
_DECIMALS = np.array([d for _, d in REPLY_KEYS], dtype=np.int64)
_POW10 = 10.0 ** np.arange(19)
REPLY_BYTES = 1024
"""Room for a reply: 22 numbers of at most 40 characters and the keys."""


@kernel
def _put_fixed(buf, pos, v, decimals):
    """Write v with ``decimals`` digits after the point at buf[pos:] (ASCII, as
    ``"%.*f" % (decimals, v)`` up to the rounding of exact halves); returns the end. A
    value that is not finite is written as 0, beyond +-9e18 / 10**decimals clamped."""
    if not math.isfinite(v):
        v = 0.0
    scale = _POW10[decimals]
    m = min(abs(v) * scale + 0.5, 9.0e18)
    n = np.int64(m)
    if v < 0.0 and n != 0:
        buf[pos] = 45  # '-'
        pos += 1
    whole = n // np.int64(scale)
    frac = n - whole * np.int64(scale)
    digits = 1
    w = whole
    while w >= 10:
        w //= 10
        digits += 1
    for j in range(digits - 1, -1, -1):
        buf[pos + j] = 48 + whole % 10
        whole //= 10
    pos += digits
    if decimals > 0:
        buf[pos] = 46  # '.'
        for j in range(decimals, 0, -1):
            buf[pos + j] = 48 + frac % 10
            frac //= 10
        pos += decimals + 1
    return pos


LOCATION_SCALING_M_PER_DEG = 0.011131884502145034 * 1e7
"""ArduPilot's LOCATION_SCALING_FACTOR (AP_Common/Location.h): m per deg of latitude."""


@kernel
def ardupilot_offsets(lat_deg, lon_deg, h_m, home):
    """(north, east, down) offsets (m) from ``home`` = (lat0_deg, lon0_deg, h0_m) that
    ArduPilot's SITL turns back into (lat_deg, lon_deg, h_m): it sets
    ``lat = lat0 + n / S``, ``lon = lon0 + e / (S cos((lat0 + lat) / 2))`` (S in m per
    deg) and ``alt = h0 - d`` (SIM_Aircraft::update_position, Location::offset_latlng)."""
    dlat = lat_deg - home[0]
    dlon = (lon_deg - home[1] + 540.0) % 360.0 - 180.0
    mid = math.radians(home[0] + 0.5 * dlat)
    north = dlat * LOCATION_SCALING_M_PER_DEG
    east = dlon * LOCATION_SCALING_M_PER_DEG * math.cos(mid)
    return north, east, home[2] - h_m


@kernel
def write_reply(buf, t_s, y, o, q, home):
    """The JSON reply for one vehicle into buf (uint8); returns its length in bytes.

    t_s simulated time (s); y the vehicle's ``sitl.physics.sensors`` readings (N_Y); o its
    ``sitl.physics.dynamics`` outputs (N_OUT); q its attitude quaternion body -> NED (w x y z);
    home ArduPilot's home (lat0_deg, lon0_deg, h0_m), the scenario origin.
    """
    n_m, e_m, d_m = ardupilot_offsets(o[D.O_LAT_DEG], o[D.O_LON_DEG], o[D.O_H_MSL_M], home)
    values = (
        t_s,
        y[SN.Y_GYRO],
        y[SN.Y_GYRO + 1],
        y[SN.Y_GYRO + 2],
        y[SN.Y_ACC],
        y[SN.Y_ACC + 1],
        y[SN.Y_ACC + 2],
        n_m,
        e_m,
        d_m,
        o[D.O_VN_MPS],
        o[D.O_VE_MPS],
        o[D.O_VD_MPS],
        q[0],
        q[1],
        q[2],
        q[3],
        y[SN.Y_IAS_MPS],
        o[D.O_WIND_N_MPS],
        o[D.O_WIND_E_MPS],
        o[D.O_WIND_D_MPS],
        y[SN.Y_RNG_M],
    )
    pos = 0
    begin = 0
    k = 0
    for v in values:
        for j in range(begin, _TEXT_END[k]):
            buf[pos] = _TEXT[j]
            pos += 1
        begin = _TEXT_END[k]
        pos = _put_fixed(buf, pos, v, _DECIMALS[k])
        k += 1
    for j in range(begin, _TEXT_END[k]):
        buf[pos] = _TEXT[j]
        pos += 1
    return pos


@kernel
def write_vehicle_reply(buf, t_s, x, y, o, env, home):
    """:func:`write_reply` for a vehicle of state x (NX,): its attitude the state's
    quaternion on a flat Earth with quaternion attitude, else the quaternion of the
    outputs' Euler angles (the attitude relative to the local level on a round Earth)."""
    ep = env.params
    if ep[E.E_EARTH] == E.EARTH_FLAT and ep[E.E_ATTITUDE] == E.ATTITUDE_QUATERNION:
        q = (x[S.ATT], x[S.ATT + 1], x[S.ATT + 2], x[S.ATT + 3])
    else:
        q = frames.euler_to_quat(
            math.radians(o[D.O_ROLL_DEG]),
            math.radians(o[D.O_PITCH_DEG]),
            math.radians(o[D.O_YAW_DEG]),
        )
    return write_reply(buf, t_s, y, o, q, home)


PWM_MIN_US, PWM_MAX_US = 800, 2200
"""Driven PWM outside this range is ignored and counted (:mod:`bridge.ardupilot`)."""
KIND_CENTRED, KIND_RANGE = 0, 1
"""Output kinds: ``(pwm - 1500) / 500`` and ``(pwm - 1000) / 1000``."""
BRAKE_RELEASE_THROTTLE = 0.05
"""Throttle (0..1) beyond which the autopilot's first take-off releases the parking brake."""
DECLINED = -1
""":func:`frame`'s status when the packet's controls need the ordinary path."""
_RANGES = C.RANGES.copy()


@kernel
def _servo_controls(pkt, n_channels, outputs, brake_released, values):
    """The controls of servo packet ``pkt`` (uint8 bytes; ``n_channels`` PWM words from
    byte 8, little-endian) into ``values`` (len(outputs),): ``outputs`` (M, 4) int64 rows
    (servo channel from 1, kind, control index, second control index or -1). A channel
    not driven (0 or beyond the packet) gives NaN. Returns False if a driven channel is
    outside PWM_MIN_US..PWM_MAX_US or its control would be clamped (the ordinary path
    counts those), or, before ``brake_released``, the throttle passes
    BRAKE_RELEASE_THROTTLE (the ordinary path releases the brake)."""
    for m in range(outputs.shape[0]):
        ch = outputs[m, 0]
        pwm = 0
        if ch <= n_channels:
            pwm = int(pkt[6 + 2 * ch]) | (int(pkt[7 + 2 * ch]) << 8)
        if pwm == 0:
            values[m] = math.nan
            continue
        if pwm < PWM_MIN_US or pwm > PWM_MAX_US:
            return False
        if outputs[m, 1] == KIND_RANGE:
            v = (pwm - 1000.0) / 1000.0
        else:
            v = (pwm - 1500.0) / 500.0
        for j in (outputs[m, 2], outputs[m, 3]):
            if j >= 0 and (v < _RANGES[j, 0] or v > _RANGES[j, 1]):
                return False
            if j == C.U_THROTTLE and not brake_released and v > BRAKE_RELEASE_THROTTLE:
                return False
        values[m] = v
    return True


@entry_kernel
def frame(pkts, n_channels, outputs, brake_released, physics, t_s, home, replies, reply_n):
    """One ordinary lockstep frame of every ArduPilot instance, in one compiled call.

    Instance k flies vehicle k of a one-fleet simulation. Its servo packet ``pkts[k]``
    (uint8 bytes; ``n_channels[k]`` PWM words; ``brake_released[k]``: its parking brake
    has been released) gives its controls (:func:`_servo_controls`, the same ``outputs``
    table for all), written into its controls row; ``physics``, the arguments of
    :func:`sitl.physics.sensors.advance_and_measure`
    (:func:`bridge.autopilot.lockstep_physics`: the rows first), flies them and reads
    the sensors; its JSON reply for simulated time ``t_s`` (s, after the steps) is
    written into ``replies[k]`` (:func:`write_vehicle_reply`) and its length into
    ``reply_n[k]``. Returns the status bits, or DECLINED with nothing changed when a
    packet needs the ordinary path.
    """
    rows, xs, _us, _dx, _model, env, _dt, _n, _m, _norm, outs, _mag, _p, _st, ys = physics
    n_inst = pkts.shape[0]
    values = np.empty((n_inst, outputs.shape[0]))
    for k in range(n_inst):
        if not _servo_controls(pkts[k], n_channels[k], outputs, brake_released[k], values[k]):
            return DECLINED
    for k in range(n_inst):
        row = rows[k]
        for m in range(outputs.shape[0]):
            if not math.isnan(values[k, m]):
                for j in (outputs[m, 2], outputs[m, 3]):
                    if j >= 0:
                        row[j] = values[k, m]
    status = SN.advance_and_measure(*physics)
    for k in range(n_inst):
        reply_n[k] = write_vehicle_reply(replies[k], t_s, xs[k], ys[k], outs[k], env, home)
    return status


# ------------------------------------------------------------- compiled sockets
_I8P = ir.IntType(8).as_pointer()
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
MSG_DONTWAIT = 0x40
CLOCK_MONOTONIC = 1
SOCKADDR_IN_BYTES = 16


def _data(context, builder, array_type, array):
    """(char pointer to the data, item count) of a numba array value."""
    a = cgutils.create_struct_proxy(array_type)(context, builder, value=array)
    return builder.bitcast(a.data, _I8P), a.nitems


@intrinsic
def _recvfrom_nowait(typingctx, fd, buf, addr, addr_len):
    """libc ``recvfrom(fd, buf, buf.size, MSG_DONTWAIT, addr, addr_len)``: the datagram's
    length, or -1 when none waits (or on an error). buf, addr uint8 arrays; addr_len a
    (1,) int32 array holding addr's size, set to the sender's address length."""

    def codegen(context, builder, signature, args):
        fn_type = ir.FunctionType(_I64, [_I32, _I8P, _I64, _I32, _I8P, _I32.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fn_type, "recvfrom")
        data, n = _data(context, builder, signature.args[1], args[1])
        sender = _data(context, builder, signature.args[2], args[2])[0]
        length = builder.bitcast(
            _data(context, builder, signature.args[3], args[3])[0], _I32.as_pointer()
        )
        fd_ = builder.trunc(args[0], _I32)
        return builder.call(fn, [fd_, data, n, ir.Constant(_I32, MSG_DONTWAIT), sender, length])

    return types.int64(fd, buf, addr, addr_len), codegen


@intrinsic
def _sendto(typingctx, fd, buf, n, addr):
    """libc ``sendto(fd, buf, n, 0, addr, 16)`` (addr a sockaddr_in in a uint8 array):
    the bytes sent, or -1 on an error."""

    def codegen(context, builder, signature, args):
        fn_type = ir.FunctionType(_I64, [_I32, _I8P, _I64, _I32, _I8P, _I32])
        fn = cgutils.get_or_insert_function(builder.module, fn_type, "sendto")
        data = _data(context, builder, signature.args[1], args[1])[0]
        to = _data(context, builder, signature.args[3], args[3])[0]
        fd_ = builder.trunc(args[0], _I32)
        zero, size = ir.Constant(_I32, 0), ir.Constant(_I32, SOCKADDR_IN_BYTES)
        return builder.call(fn, [fd_, data, args[2], zero, to, size])

    return types.int64(fd, buf, n, addr), codegen


@intrinsic
def _monotonic_ns(typingctx, timespec):
    """libc ``clock_gettime(CLOCK_MONOTONIC)`` in ns (Python's ``time.monotonic_ns``);
    timespec a (2,) int64 scratch array."""

    def codegen(context, builder, signature, args):
        fn_type = ir.FunctionType(_I32, [_I32, _I8P])
        fn = cgutils.get_or_insert_function(builder.module, fn_type, "clock_gettime")
        data = _data(context, builder, signature.args[0], args[0])[0]
        builder.call(fn, [ir.Constant(_I32, CLOCK_MONOTONIC), data])
        words = builder.bitcast(data, _I64.as_pointer())
        s = builder.load(words)
        ns = builder.load(builder.gep(words, [ir.Constant(_I32, 1)]))
        return builder.add(builder.mul(s, ir.Constant(_I64, 1_000_000_000)), ns)

    return types.int64(timespec), codegen


MAGIC_16, MAGIC_32 = 18458, 29569
SIZE_16, SIZE_32 = 8 + 2 * 16, 8 + 2 * 32
SERVE_LIMIT, SERVE_STATUS, SERVE_IDLE, SERVE_HANDED, SERVE_DECLINED = 0, 1, 2, 3, 4
""":func:`serve_frames` returned because: it made ``max_frames`` frames, reached its
deadline or the sensors' field refresh; a frame raised status bits not yet reported; no
packet came within its spin time; a datagram needs the ordinary path (``tally``
T_HANDED_K, T_HANDED_N say whose and how long: it is in ``rx``, its sender in
``rx_addr``); a frame's controls need the ordinary path (the packets are kept)."""
T_FRAMES, T_STATUS, T_REPEATS_PENDING, T_REPLIES, T_SEND_ERRORS, T_HANDED_K, T_HANDED_N = range(7)
N_TALLY = 7
_OTHER, _NEW, _REPEAT = 0, 1, 2


@kernel
def _classify(rx, n, sender, peer, rate_hz, last_count, pending):
    """Whether datagram rx[:n] from ``sender`` (sockaddr_in bytes) is instance's next
    ordinary servo packet (_NEW: the expected size, magic and rate ``rate_hz``, from its
    ``peer``, frame count last_count + 1), a repeat of the packet already ``pending``
    (_REPEAT), or anything else (_OTHER), which the ordinary path handles."""
    if n == SIZE_16:
        magic = MAGIC_16
    elif n == SIZE_32:
        magic = MAGIC_32
    else:
        return _OTHER
    if (int(rx[0]) | int(rx[1]) << 8) != magic or (int(rx[2]) | int(rx[3]) << 8) != rate_hz:
        return _OTHER
    for j in range(8):  # family, port, IPv4 address
        if sender[j] != peer[j]:
            return _OTHER
    count = int(rx[4]) | int(rx[5]) << 8 | int(rx[6]) << 16 | int(rx[7]) << 24
    if count != last_count + 1:
        return _OTHER
    return _REPEAT if pending else _NEW


@entry_kernel
def serve_frames(sockets, limits, pkts, n_channels, pending, counts, frame_args, steps0, tally):
    """Ordinary lockstep frames of every instance (:func:`frame`), received and answered
    here: the loop :mod:`bridge.ardupilot` runs in Python, while every datagram is an
    instance's next servo packet and every frame an ordinary one.

    ``sockets`` = (fds (K,) int64, peers (K, 16) uint8 sockaddr_in of each instance's
    ArduPilot, rx (RX,) uint8 receive buffer, rx_addr (16,) uint8 its sender);
    ``limits`` = (max_frames, deadline_ns (CLOCK_MONOTONIC), spin_ns (how long to wait
    for a packet), field_t_s (the sensors' last field refresh), reported (status bits
    reported already), rate_hz, dt_s, n_steps (per frame)); pkts, n_channels as in
    :func:`frame`; pending (K,) bool: instance k's next packet is in pkts[k], counts
    (K,) int64 each instance's last frame count stepped; frame_args = :func:`frame`'s
    (outputs, brake_released, physics, home, replies, reply_n); steps0 the steps made
    before. Frame j's replies carry t = (steps0 + j n_steps) dt_s. tally (N_TALLY,)
    int64 receives the counts (T_*). Returns why it stopped (SERVE_*)."""
    fds, peers, rx, rx_addr = sockets
    max_frames, deadline_ns, spin_ns, field_t_s, reported, rate_hz, dt_s, n_steps = limits
    outputs, brake_released, physics, home, replies, reply_n = frame_args
    timespec = np.empty(2, dtype=np.int64)
    addr_len = np.empty(1, dtype=np.int32)
    n_inst = fds.shape[0]
    while True:
        frames = tally[T_FRAMES]
        t_s = (steps0 + (frames + 1) * n_steps) * dt_s
        if frames >= max_frames or t_s - field_t_s >= 1.0 or t_s < field_t_s:
            return SERVE_LIMIT
        if frames > 0 and _monotonic_ns(timespec) >= deadline_ns:
            return SERVE_LIMIT
        give_up_ns = _monotonic_ns(timespec) + spin_ns
        while True:
            complete = True
            for k in range(n_inst):
                while True:
                    addr_len[0] = SOCKADDR_IN_BYTES
                    n = _recvfrom_nowait(fds[k], rx, rx_addr, addr_len)
                    if n < 0:
                        break
                    kind = _classify(rx, n, rx_addr, peers[k], rate_hz, counts[k], pending[k])
                    if kind == _REPEAT:
                        tally[T_REPEATS_PENDING] += 1
                        continue
                    if kind == _OTHER:
                        tally[T_HANDED_K] = k
                        tally[T_HANDED_N] = n
                        return SERVE_HANDED
                    for j in range(n):
                        pkts[k, j] = rx[j]
                    n_channels[k] = (n - 8) // 2
                    pending[k] = True
                    if n_inst == 1:
                        break
                complete = complete and pending[k]
            if complete:
                break
            if _monotonic_ns(timespec) >= give_up_ns:
                return SERVE_IDLE
        status = frame(
            pkts, n_channels, outputs, brake_released, physics, t_s, home, replies, reply_n
        )
        if status == DECLINED:
            return SERVE_DECLINED
        for k in range(n_inst):
            if _sendto(fds[k], replies[k], reply_n[k], peers[k]) < 0:
                tally[T_SEND_ERRORS] += 1
            else:
                tally[T_REPLIES] += 1
            counts[k] += 1
            pending[k] = False
        tally[T_FRAMES] = frames + 1
        tally[T_STATUS] |= status
        if status & ~reported:
            return SERVE_STATUS
