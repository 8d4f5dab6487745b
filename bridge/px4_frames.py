"""The MAVLink 2 frames one PX4 lockstep step sends, written by a compiled kernel
(:func:`write_step_frames`): HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION and
DISTANCE_SENSOR, the messages of every 4 ms frame (:mod:`bridge.px4` states their fields
and units). The rarer messages (HEARTBEAT, SYSTEM_TIME, RC_CHANNELS, COMMAND_ACK) are
framed in Python by :class:`bridge.mavlink_wire.Framer`; both number one sequence. And
the other way, PX4's ordinary HIL_ACTUATOR_CONTROLS read and mixed into controls by a
compiled kernel (:func:`actuator_controls`).

A module of its own so that the fuzzer can instrument :mod:`bridge.px4` (numba compiles
a kernel from its plain bytecode).
"""

import math
import re
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl.physics import dynamics as D
from sitl.physics import frames
from sitl.physics import sensors as SN
from sitl.physics.jit import entry_kernel, inline_kernel, kernel
from sitl.physics.units import G0_MPS2

EPOCH_UNIX_S = 1751328000  # 2025-07-01 00:00:00 UTC, the sensors' default date
SYSTEM_ID = 1
COMPONENT_ID = 51  # MAV_COMP_ID_... a simulator component (jMAVSim uses 51)

HIL_SENSOR = struct.Struct(mavlink.MAVLink_hil_sensor_message.unpacker.format)
HIL_GPS = struct.Struct(mavlink.MAVLink_hil_gps_message.unpacker.format)
HIL_STATE_Q = struct.Struct(mavlink.MAVLink_hil_state_quaternion_message.unpacker.format)
DISTANCE = struct.Struct(mavlink.MAVLink_distance_sensor_message.unpacker.format)


def _offsets(layout):
    """Byte offset of each field of a little-endian struct layout, arrays expanded."""
    out, pos = [], 0
    for count, code in re.findall(r"(\d*)([a-zA-Z])", layout.format.lstrip("<")):
        size = struct.calcsize("<" + code)
        for _ in range(int(count or 1)):
            out.append(pos)
            pos += size
    return tuple(out)


_AT_SENSOR, _AT_GPS = _offsets(HIL_SENSOR), _offsets(HIL_GPS)
_AT_HSQ, _AT_DISTANCE = _offsets(HIL_STATE_Q), _offsets(DISTANCE)
_CRC_SENSOR = mavlink.MAVLink_hil_sensor_message.crc_extra
_CRC_GPS = mavlink.MAVLink_hil_gps_message.crc_extra
_CRC_HSQ = mavlink.MAVLink_hil_state_quaternion_message.crc_extra
_CRC_DISTANCE = mavlink.MAVLink_distance_sensor_message.crc_extra
_N_SENSOR, _N_GPS = HIL_SENSOR.size, HIL_GPS.size
_N_HSQ, _N_DISTANCE = HIL_STATE_Q.size, DISTANCE.size
FRAMES_BYTES = 4 * (12 + 255)
"""Room for the frames one step sends from :func:`write_step_frames`."""


@inline_kernel
def _f32(p, at, v):
    p[at : at + 4].view(np.float32)[0] = v


@inline_kernel
def _int(p, at, v, n_bytes):
    """v (an integer, two's complement when negative) as n_bytes little-endian bytes."""
    for j in range(n_bytes):
        p[at + j] = (v >> (8 * j)) & 0xFF


@inline_kernel
def _u16(v):
    return min(max(round(v), 0), 65534)


@inline_kernel
def _i16(v):
    return min(max(round(v), -32767), 32767)


@kernel
def _frame(buf, pos, seq, msgid, crc_extra, p, n):
    """The MAVLink 2 frame (unsigned, from SYSTEM_ID/COMPONENT_ID, sequence ``seq``) of
    message ``msgid`` whose payload is p[:n], trailing zeros cut (one byte kept), at
    buf[pos:]; returns the end. CRC-16/MCRF4XX over the frame after the magic byte and
    ``crc_extra``, as :func:`bridge.mavlink_wire.with_crc`."""
    while n > 1 and p[n - 1] == 0:
        n -= 1
    buf[pos] = 0xFD
    buf[pos + 1] = n
    buf[pos + 2] = 0
    buf[pos + 3] = 0
    buf[pos + 4] = seq & 0xFF
    buf[pos + 5] = SYSTEM_ID
    buf[pos + 6] = COMPONENT_ID
    _int(buf, pos + 7, msgid, 3)
    for j in range(n):
        buf[pos + 10 + j] = p[j]
    _int(buf, pos + 10 + n, _x25(buf, pos + 1, pos + 10 + n, crc_extra), 2)
    return pos + 12 + n


@kernel
def _x25(buf, start, end, crc_extra):
    """CRC-16/MCRF4XX of buf[start:end] and ``crc_extra`` (a MAVLink frame's CRC, as
    :func:`bridge.mavlink_wire.x25crc`)."""
    crc = 0xFFFF
    for j in range(start, end + 1):
        b = buf[j] if j < end else crc_extra
        t = (b ^ crc) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return crc


@kernel
def write_step_frames(buf, p, seq, t_us, y, o, fields, gps, hsq, distance, t_ms, range_cm):
    """The frames of one lockstep step into buf (uint8, FRAMES_BYTES); returns their
    length. HIL_SENSOR always (``fields`` its fields_updated), HIL_GPS when ``gps``,
    HIL_STATE_QUATERNION when ``hsq``, DISTANCE_SENSOR when ``distance``, numbered from
    ``seq``. t_us the step's time_usec, t_ms its time_boot_ms (the distance sensor's), y
    the vehicle's readings (``sitl.physics.sensors``, N_Y), o its outputs
    (``sitl.physics.dynamics``, N_OUT), range_cm the rangefinder's (min, max) in cm.
    p is scratch (uint8, 256). The fields are as the module docstring states."""
    p[:] = 0
    _int(p, _AT_SENSOR[0], t_us, 8)
    for j in range(3):
        _f32(p, _AT_SENSOR[1 + j], y[SN.Y_ACC + j])
        _f32(p, _AT_SENSOR[4 + j], y[SN.Y_GYRO + j])
        _f32(p, _AT_SENSOR[7 + j], y[SN.Y_MAG + j])
    _f32(p, _AT_SENSOR[10], y[SN.Y_BARO_PA] * 0.01)
    _f32(p, _AT_SENSOR[11], y[SN.Y_DIFF_PA] * 0.01)
    _f32(p, _AT_SENSOR[12], y[SN.Y_BARO_ALT_M])
    _f32(p, _AT_SENSOR[13], y[SN.Y_BARO_T_K] - 273.15)
    _int(p, _AT_SENSOR[14], fields, 4)
    pos = _frame(buf, 0, seq, 107, _CRC_SENSOR, p, _N_SENSOR)
    seq += 1
    if gps:
        p[:] = 0
        vn, ve, vd = y[SN.Y_GPS_VN], y[SN.Y_GPS_VE], y[SN.Y_GPS_VD]
        gs = math.hypot(vn, ve)
        cog = 65535
        if gs >= 0.5:
            cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000
        _int(p, _AT_GPS[0], np.int64((EPOCH_UNIX_S + y[SN.Y_GPS_T_VALID_S]) * 1e6), 8)
        _int(p, _AT_GPS[1], round(y[SN.Y_GPS_LAT_DEG] * 1e7), 4)
        _int(p, _AT_GPS[2], round(y[SN.Y_GPS_LON_DEG] * 1e7), 4)
        _int(p, _AT_GPS[3], round(y[SN.Y_GPS_ALT_M] * 1000.0), 4)
        _int(p, _AT_GPS[4], _u16(y[SN.Y_GPS_HDOP] * 100.0), 2)
        _int(p, _AT_GPS[5], _u16(y[SN.Y_GPS_VDOP] * 100.0), 2)
        _int(p, _AT_GPS[6], _u16(gs * 100.0), 2)
        _int(p, _AT_GPS[7], _i16(vn * 100.0), 2)
        _int(p, _AT_GPS[8], _i16(ve * 100.0), 2)
        _int(p, _AT_GPS[9], _i16(vd * 100.0), 2)
        _int(p, _AT_GPS[10], cog, 2)
        p[_AT_GPS[11]] = np.int64(y[SN.Y_GPS_FIX])
        p[_AT_GPS[12]] = np.int64(y[SN.Y_GPS_SATS])
        pos = _frame(buf, pos, seq, 113, _CRC_GPS, p, _N_GPS)
        seq += 1
    if hsq:
        p[:] = 0
        q = frames.euler_to_quat(
            math.radians(o[D.O_ROLL_DEG]),
            math.radians(o[D.O_PITCH_DEG]),
            math.radians(o[D.O_YAW_DEG]),
        )
        _int(p, _AT_HSQ[0], t_us, 8)
        for j in range(4):
            _f32(p, _AT_HSQ[1 + j], q[j])
        _f32(p, _AT_HSQ[5], o[D.O_P_RADPS])
        _f32(p, _AT_HSQ[6], o[D.O_Q_RADPS])
        _f32(p, _AT_HSQ[7], o[D.O_R_RADPS])
        _int(p, _AT_HSQ[8], round(o[D.O_LAT_DEG] * 1e7), 4)
        _int(p, _AT_HSQ[9], round(o[D.O_LON_DEG] * 1e7), 4)
        _int(p, _AT_HSQ[10], round(o[D.O_H_MSL_M] * 1000.0), 4)
        _int(p, _AT_HSQ[11], _i16(o[D.O_VN_MPS] * 100.0), 2)
        _int(p, _AT_HSQ[12], _i16(o[D.O_VE_MPS] * 100.0), 2)
        _int(p, _AT_HSQ[13], _i16(o[D.O_VD_MPS] * 100.0), 2)
        tas = o[D.O_AIRSPEED_MPS]
        _int(p, _AT_HSQ[14], _u16(tas * math.sqrt(o[D.O_RHO_KGPM3] / 1.225) * 100.0), 2)
        _int(p, _AT_HSQ[15], _u16(tas * 100.0), 2)
        _int(p, _AT_HSQ[16], _i16(o[D.O_AX_B_MPS2] / G0_MPS2 * 1000.0), 2)
        _int(p, _AT_HSQ[17], _i16(o[D.O_AY_B_MPS2] / G0_MPS2 * 1000.0), 2)
        _int(p, _AT_HSQ[18], _i16(o[D.O_AZ_B_MPS2] / G0_MPS2 * 1000.0), 2)
        pos = _frame(buf, pos, seq, 115, _CRC_HSQ, p, _N_HSQ)
        seq += 1
    if distance:
        p[:] = 0
        r = y[SN.Y_RNG_M]
        cur = range_cm[1] + 1 if r < 0.0 else round(r * 100)
        _int(p, _AT_DISTANCE[0], t_ms, 4)
        _int(p, _AT_DISTANCE[1], range_cm[0], 2)
        _int(p, _AT_DISTANCE[2], range_cm[1], 2)
        _int(p, _AT_DISTANCE[3], min(cur, 65535), 2)
        p[_AT_DISTANCE[4]] = mavlink.MAV_DISTANCE_SENSOR_LASER
        p[_AT_DISTANCE[6]] = mavlink.MAV_SENSOR_ROTATION_PITCH_270
        p[_AT_DISTANCE[7]] = 255  # covariance unknown
        pos = _frame(buf, pos, seq, 132, _CRC_DISTANCE, p, _N_DISTANCE)
    return pos


HIL_ACTUATOR_CONTROLS = struct.Struct(mavlink.MAVLink_hil_actuator_controls_message.unpacker.format)
_ID_ACT = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_CRC_ACT = mavlink.MAVLink_hil_actuator_controls_message.crc_extra
_N_ACT = HIL_ACTUATOR_CONTROLS.size
ACT_DECLINED = -1
""":func:`actuator_controls`' status when the bytes need the ordinary path."""
ACT_MAX_T_US = 2**62
"""time_usec beyond which the ordinary path reads the message."""


@entry_kernel
def actuator_controls(data, n, mix, terms, ranges, last_t_us, armed, row):
    """PX4's HIL_ACTUATOR_CONTROLS mixed into the controls row ``row`` (NU,), when
    ``data[:n]`` (uint8) is exactly one unsigned MAVLink 2 frame of it, whole, with its
    CRC, time_usec not before ``last_t_us`` (and below ACT_MAX_T_US), the armed bit
    (mode & 128) equal to ``armed``, every mixed value finite and inside ``ranges``
    (NU, 2). ``mix`` (M, 3) int64: per control, its index, a second index or -1, and its
    number of ``terms`` ((T, 2) float64 rows: PX4 control index, weight), in order; each
    control is sum(w c) / sum(|w|), as :mod:`bridge.px4` mixes. Returns (status,
    time_usec, flags): status 0 with the row written, or ACT_DECLINED with nothing
    written; flags only its low byte."""
    if n < 12 or data[0] != 0xFD or data[2] != 0:
        return ACT_DECLINED, 0, 0
    length = int(data[1])
    if n != 12 + length or length > _N_ACT:
        return ACT_DECLINED, 0, 0
    if (int(data[7]) | (int(data[8]) << 8) | (int(data[9]) << 16)) != _ID_ACT:
        return ACT_DECLINED, 0, 0
    crc = int(data[10 + length]) | (int(data[11 + length]) << 8)
    if _x25(data, 1, 10 + length, _CRC_ACT) != crc:
        return ACT_DECLINED, 0, 0
    p = np.zeros(_N_ACT, dtype=np.uint8)  # the payload, its trailing zeros put back
    for j in range(length):
        p[j] = data[10 + j]
    t_raw = p[0:8].view(np.uint64)[0]
    if t_raw >= ACT_MAX_T_US:
        return ACT_DECLINED, 0, 0
    t_us = np.int64(t_raw)
    flags = np.int64(p[8:16].view(np.uint64)[0] & 0xFF)  # the lockstep bit is bit 0
    mode = int(p[80])
    if t_us < last_t_us:
        return ACT_DECLINED, 0, 0
    if ((mode & 128) != 0) != armed:
        return ACT_DECLINED, 0, 0
    c = p[16:80].view(np.float32)
    values = np.empty(mix.shape[0])
    t = 0
    for m in range(mix.shape[0]):
        num = den = 0.0
        for _ in range(mix[m, 2]):
            v = float(c[int(terms[t, 0])])
            if not math.isfinite(v):
                return ACT_DECLINED, 0, 0
            w = terms[t, 1]
            num += w * v
            den += abs(w)
            t += 1
        if den <= 0.0:
            return ACT_DECLINED, 0, 0
        value = num / den
        for j in (mix[m, 0], mix[m, 1]):
            if j >= 0 and (value < ranges[j, 0] or value > ranges[j, 1]):
                return ACT_DECLINED, 0, 0
        values[m] = value
    for m in range(mix.shape[0]):
        for j in (mix[m, 0], mix[m, 1]):
            if j >= 0:
                row[j] = values[m]
    return 0, t_us, flags
