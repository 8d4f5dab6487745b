"""PX4 simulator bridge (bridge/px4.py) over real TCP on loopback, every message decoded
by pymavlink's own parser."""

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge import mavlink_wire as wire
from bridge import px4 as PX
from bridge import px4_frames as PF
from bridge.autopilot import set_physics_step
from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import frames
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.runtime import loop as L
from sitl.runtime import scenario
from sitl.runtime.sim import Simulation


class Px4Peer:
    """A PX4 stand-in: connects, decodes with pymavlink, answers with actuators."""

    def __init__(self, port, sysid=1):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = False
        self.queue = []

    def recv(self, want=None, timeout=5.0):
        """The next message (of type ``want``), decoded by pymavlink."""
        end = time.monotonic() + timeout
        while True:
            while self.queue:
                m = self.queue.pop(0)
                if want is None or m.get_type() == want:
                    return m
            if time.monotonic() > end:
                raise TimeoutError(want)
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("closed")
            for m in self.mav.parse_buffer(data) or []:
                assert m.get_type() != "BAD_DATA", m
                self.queue.append(m)

    def send(self, msg):
        self.sock.sendall(msg.pack(self.mav))

    def actuators(self, controls, t_us, armed=True, flags=1):
        c = list(controls) + [0.0] * (16 - len(controls))
        mode = 1 | (128 if armed else 0)
        self.send(mavlink.MAVLink_hil_actuator_controls_message(t_us, c, mode, flags))

    def close(self):
        self.sock.close()


class Rig:
    def __init__(self, start="air", lockstep=True, **kw):
        self.sim = Simulation(scenario.load("default", start=start))
        self.loop = L.Loop(self.sim, lockstep=True)
        set_physics_step(self.sim, self.loop, PX.STEP_S)
        self.bridge = PX.PX4Bridge(self.sim, self.loop, base_port=0, lockstep=lockstep, **kw)
        self.bridge.open()
        self.port = self.bridge.instances[0].port
        self.events = []
        self.loop.events.append(lambda text, sev, k: self.events.append(text))
        self.bridge.sensors.sample()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while not self._stop.is_set():
            self.bridge.serve(0.02)

    def close(self):
        self._stop.set()
        self.thread.join()
        self.bridge.close()


@pytest.fixture
def rig(close_after):
    return lambda **kw: close_after(Rig(**kw))


C1030 = {"rudder": 2, "flap_l": 3, "throttle": 4, "ail_l": 5, "ail_r": 6, "elev": 7, "flap_r": 8}


def controls_1030(roll=0.0, pitch=0.0, yaw=0.0, throttle=0.0):
    c = [0.0] * 16
    c[C1030["ail_l"]], c[C1030["ail_r"]] = -roll, roll
    c[C1030["elev"]], c[C1030["rudder"]], c[C1030["throttle"]] = pitch, yaw, throttle
    return c


def test_the_compiled_step_is_bit_for_bit_the_ordinary_path(rig):
    """One vehicle's ordinary lockstep step runs as one compiled call (the autopilot's
    controls, the step, the sensors), and PX4's ordinary actuator message is read and
    mixed by another; against a bridge that takes the ordinary paths always, PX4 gets
    the same bytes in every message, through arming (the parking brake), take-off
    power, NaN and clamped actuator values."""
    rigs = [rig(start="runway") for _ in range(2)]
    rigs[1].bridge._step_frame = rigs[1].bridge._act_mix = None  # the ordinary path only
    for r in rigs:
        r.bridge._free_due = lambda now: math.inf  # no free-running steps: lockstep only
    peers = [Px4Peer(r.port) for r in rigs]
    noise = np.random.default_rng(5)
    got = [[], []]
    t_us = 0
    for k in range(1500):
        roll, pitch, yaw = noise.uniform(-0.3, 0.3, 3)
        c = controls_1030(roll, pitch, yaw, throttle=0.9 if k >= 300 else 0.0)
        if k % 61 == 7:
            c[C1030["elev"]] = float("nan")
        if k % 53 == 3:
            c[C1030["throttle"]] = 1.7  # clamped to 1
        for p, messages in zip(peers, got, strict=True):
            p.actuators(c, t_us, armed=k >= 100)
            while True:
                m = p.recv()
                messages.append(bytes(m.get_msgbuf()))
                if m.get_type() == "HIL_SENSOR":
                    break
        t_us = m.time_usec
    assert got[0] == got[1]
    a, b = (r.bridge for r in rigs)
    assert np.array_equal(rigs[0].sim.fleets[0].x, rigs[1].sim.fleets[0].x)
    assert rigs[0].sim.fleets[0].x[0, S.VEL] > 1.0  # it rolled
    assert b.counters["compiled_steps"] == 0 and a.counters["compiled_steps"] > 1200
    assert b.counters["compiled_actuators"] == 0 and a.counters["compiled_actuators"] > 1200
    assert a.dropped == b.dropped and a.dropped["nan_controls"] > 0
    stats = [r.loop.arbiter.stats() for r in rigs]
    assert stats[0] == stats[1] and stats[0]["sanitize"]["autopilot"]["clamped"]["throttle"] > 0
    for p in peers:
        p.close()


def test_connect_heartbeat_then_hil_sensor_units_and_bits(rig):
    r = rig(start="runway")
    p = Px4Peer(r.port)
    first = p.recv()
    assert first.get_type() == "HEARTBEAT"
    s = p.recv("HIL_SENSOR")
    assert s.fields_updated == 0x1FFF and s.id == 0  # all: accel gyro mag baro diff
    assert s.time_usec == PX.T0_US
    o = r.bridge.sensors.outs[0][0]
    assert s.zacc == pytest.approx(-9.8, abs=0.3) and s.xacc == pytest.approx(0.41, abs=0.2)
    assert max(abs(s.xgyro), abs(s.ygyro), abs(s.zgyro)) < 0.05  # rad/s
    assert s.abs_pressure == pytest.approx(o[D.O_P_STATIC_PA] / 100.0, abs=0.2)  # hPa
    assert 950 < s.abs_pressure < 980
    assert s.temperature == pytest.approx(o[D.O_T_K] - 273.15, abs=0.3)  # degC
    assert s.pressure_alt == pytest.approx(o[D.O_H_MSL_M], abs=3.0)
    assert math.hypot(s.xmag, s.ymag, s.zmag) == pytest.approx(0.515, abs=0.01)  # gauss
    assert abs(s.diff_pressure) < 0.1  # hPa (2.5 m/s of wind: 0.04 hPa)
    # booting: time runs in real time until the first actuator message; then lockstep
    p.actuators(controls_1030(), s.time_usec)
    times = [s.time_usec]
    bits = []
    for _ in range(20):
        m = p.recv("HIL_SENSOR")
        times.append(m.time_usec)
        bits.append(m.fields_updated)
        p.actuators(controls_1030(), m.time_usec)
    assert np.all(np.diff(times) > 0)
    assert set(np.diff(times[-10:])) == {4000}
    assert all(b & 0x3F == 0x3F for b in bits)
    slow = [b for b in bits if b & 0x1C0]
    assert slow and all(b == 0x1FFF for b in slow) and len(slow) < len(bits)  # 50 Hz
    assert r.bridge.instances[0].state == PX.LOCKSTEP
    p.close()


def test_hil_gps_units_rate_and_fix(rig):
    r = rig(start="runway")
    p = Px4Peer(r.port)
    gps = []
    s = p.recv("HIL_SENSOR")
    p.actuators(controls_1030(), s.time_usec)
    n_steps = 0
    while r.sim.t_s < 3.0:
        m = p.recv()
        if m.get_type() == "HIL_GPS":
            gps.append((r.sim.t_s, m))
        elif m.get_type() == "HIL_SENSOR":
            n_steps += 1
            p.actuators(controls_1030(), m.time_usec)
    times = [t for t, _ in gps]
    assert 13 <= len(gps) <= 16  # 5 Hz for 3 s (less the latency)
    assert np.diff(times).mean() == pytest.approx(0.2, abs=0.01)
    last = gps[-1][1]
    o = r.bridge.sensors.outs[0][0]
    assert last.lat == pytest.approx(o[D.O_LAT_DEG] * 1e7, abs=100)  # degE7, ~1 m
    assert last.lon == pytest.approx(o[D.O_LON_DEG] * 1e7, abs=100)
    assert last.alt == pytest.approx(o[D.O_H_MSL_M] * 1000, abs=6000)  # mm
    assert last.fix_type == 3 and last.satellites_visible >= 6
    assert 50 <= last.eph <= 150 and 80 <= last.epv <= 200  # HDOP x 100
    assert abs(last.vn) < 50 and last.cog == 65535  # cm/s; parked: no course
    assert gps[0][1].fix_type == 1  # no fix in the first second
    assert last.time_usec == pytest.approx((PX.EPOCH_UNIX_S + gps[-1][0] - 0.11) * 1e6, abs=1e4)
    p.close()


def test_actuator_mapping_nan_time_backwards_and_message_interval(rig):
    r = rig(start="air")
    p = Px4Peer(r.port)
    u = r.sim.fleets[0].u[0]
    s = p.recv("HIL_SENSOR")
    p.send(
        mavlink.MAVLink_command_long_message(
            0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 20000, 0, 0, 0, 0, 0
        )
    )
    ack = p.recv("COMMAND_ACK")
    assert ack.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == 0
    t = s.time_usec
    p.actuators(controls_1030(roll=0.5, pitch=0.3, yaw=-0.2, throttle=0.7), t)
    s = p.recv("HIL_SENSOR")
    assert u[C.U_ROLL] == pytest.approx(0.5) and u[C.U_PITCH] == pytest.approx(0.3)
    assert u[C.U_YAW] == pytest.approx(-0.2) and u[C.U_THROTTLE] == pytest.approx(0.7)
    assert u[C.U_PARKING_BRAKE] == 0.0
    bad = controls_1030(roll=-0.4, pitch=0.1, yaw=0.1, throttle=0.5)
    bad[C1030["elev"]] = float("nan")
    p.actuators(bad, s.time_usec)
    s = p.recv("HIL_SENSOR")
    assert u[C.U_PITCH] == pytest.approx(0.3) and u[C.U_ROLL] == pytest.approx(-0.4)
    assert r.bridge.dropped["nan_controls"] == 1
    p.actuators(controls_1030(roll=0.9), 5)  # time going backwards: ignored, still a step
    s2 = p.recv("HIL_SENSOR")
    assert s2.time_usec > s.time_usec and u[C.U_ROLL] == pytest.approx(-0.4)
    assert r.bridge.dropped["time_backwards"] == 1
    p.actuators(controls_1030(throttle=0.7), s2.time_usec)
    # HIL_STATE_QUATERNION every 20 ms of simulated time: every 5th step
    hsq = []
    for _ in range(30):
        m = p.recv()
        while m.get_type() != "HIL_SENSOR":
            if m.get_type() == "HIL_STATE_QUATERNION":
                hsq.append(m)
            m = p.recv()
        p.actuators(controls_1030(throttle=0.7), m.time_usec)
    assert 5 <= len(hsq) <= 7
    assert set(np.diff([h.time_usec for h in hsq])) == {20000}
    q = hsq[-1].attitude_quaternion
    assert sum(v * v for v in q) == pytest.approx(1.0, abs=1e-5)
    assert hsq[-1].true_airspeed == pytest.approx(5500, abs=300)  # cm/s
    p.close()


def test_a_nan_command_is_refused_and_the_actuators_beside_it_still_step(rig):
    """A COMMAND_LONG with a NaN parameter is denied and counted; the
    HIL_ACTUATOR_CONTROLS that came in the same read still steps the simulation."""
    r = rig(start="air")
    p = Px4Peer(r.port)
    u = r.sim.fleets[0].u[0]
    s = p.recv("HIL_SENSOR")
    cmd = mavlink.MAVLink_command_long_message(
        0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, math.nan, 20000, 0, 0, 0, 0, 0
    )
    act = mavlink.MAVLink_hil_actuator_controls_message(
        s.time_usec, controls_1030(roll=0.6), 129, 1
    )
    p.sock.sendall(cmd.pack(p.mav) + act.pack(p.mav))  # one batch
    ack = p.recv("COMMAND_ACK")
    assert ack.result == mavlink.MAV_RESULT_DENIED
    s2 = p.recv("HIL_SENSOR")
    assert s2.time_usec > s.time_usec and u[C.U_ROLL] == pytest.approx(0.6)
    assert r.bridge.dropped["bad_value"] == 1
    p.close()


def test_second_px4_refused_disconnect_waits_and_resumes(rig, monkeypatch):
    monkeypatch.setattr(PX, "WAIT_REPORT_S", 0.2)
    r = rig(start="air")
    p = Px4Peer(r.port)
    s = p.recv("HIL_SENSOR")
    for _ in range(10):
        p.actuators(controls_1030(throttle=0.7), s.time_usec)
        s = p.recv("HIL_SENSOR")
    intruder = socket.create_connection(("127.0.0.1", r.port), timeout=2.0)
    intruder.settimeout(2.0)
    assert intruder.recv(100) == b""  # closed at once
    intruder.close()
    assert r.bridge.dropped["second_autopilot"] == 1
    last_us = s.time_usec
    p.close()
    time.sleep(0.5)
    steps = r.sim.steps
    x = r.sim.fleets[0].x.copy()
    time.sleep(0.3)
    assert r.sim.steps == steps  # lockstep waits
    np.testing.assert_array_equal(r.sim.fleets[0].x, x)
    assert any("closed the connection" in e for e in r.events)
    assert any("lockstep waiting" in e for e in r.events)
    q = Px4Peer(r.port)
    s = q.recv("HIL_SENSOR")
    assert s.time_usec > last_us
    q.actuators(controls_1030(throttle=0.7), s.time_usec)
    s2 = q.recv("HIL_SENSOR")
    assert s2.time_usec == s.time_usec + 4000 or s2.time_usec > s.time_usec
    assert any("resumed" in e for e in r.events) and L.finite_state(r.sim)
    other = PX.PX4Bridge(r.sim, r.loop, base_port=r.port)
    with pytest.raises(OSError, match=f"TCP 127.0.0.1:{r.port}"):
        other.open()
    q.close()


def test_time_usec_strictly_increasing_across_a_reset(rig):
    r = rig(start="air")
    p = Px4Peer(r.port)
    s = p.recv("HIL_SENSOR")
    seen = [s.time_usec]
    for k in range(40):
        if k == 20:
            r.loop.reset()  # queued; carried out at the next advance
        p.actuators(controls_1030(), s.time_usec)
        s = p.recv("HIL_SENSOR")
        seen.append(s.time_usec)
    assert r.loop.counters["resets"] == 1
    assert np.all(np.diff(seen) > 0)
    p.close()


def test_framer_crc_matches_pymavlink():
    data = bytes(range(256)) * 2
    from pymavlink.generator import mavcrc

    assert wire.x25crc(data) == mavcrc.x25crc(data).crc
    msg = mavlink.MAVLink_heartbeat_message(1, 8, 0, 0, 0, 3)
    mine = wire.Framer(1, 51).message(msg)
    mav = mavlink.MAVLink(None)
    decoded = mav.parse_buffer(mine)
    assert decoded and decoded[0].get_type() == "HEARTBEAT" and decoded[0].autopilot == 8
    dropped = dict.fromkeys(PX.REASONS, 0)
    buf = bytearray(b"junk" + mine[:-1] + b"\x00" + mine)
    frames = wire.split_frames(buf, lambda why, n: dropped.__setitem__(why, dropped[why] + 1), True)
    assert frames == [mine[:-1] + b"\x00", mine] and dropped["garbage"] == 1
    assert [wire.check(f, wire.Header(f)) for f in frames] == ["bad_crc", None]


def _pymavlink_step_frames(seq, t_us, y, o, fields, gps, hsq, distance, t_ms, range_cm):
    """What :func:`bridge.px4.write_step_frames` must send, packed by pymavlink from the
    conversions the module docstring states."""
    mav = mavlink.MAVLink(None, srcSystem=PX.SYSTEM_ID, srcComponent=PX.COMPONENT_ID)

    def u16(v):
        return min(max(round(v), 0), 65534)

    def i16(v):
        return min(max(round(v), -32767), 32767)

    acc, gyro, mag = (y[i : i + 3] for i in (SN.Y_ACC, SN.Y_GYRO, SN.Y_MAG))
    msgs = [
        mavlink.MAVLink_hil_sensor_message(
            t_us, *acc, *gyro, *mag, y[SN.Y_BARO_PA] * 0.01, y[SN.Y_DIFF_PA] * 0.01,
            y[SN.Y_BARO_ALT_M], y[SN.Y_BARO_T_K] - 273.15, fields, 0,
        )
    ]  # fmt: skip
    if gps:
        vn, ve, vd = y[SN.Y_GPS_VN], y[SN.Y_GPS_VE], y[SN.Y_GPS_VD]
        gs = math.hypot(vn, ve)
        cog = 65535 if gs < 0.5 else round(math.degrees(math.atan2(ve, vn)) % 360 * 100) % 36000
        msgs.append(
            mavlink.MAVLink_hil_gps_message(
                int((PX.EPOCH_UNIX_S + y[SN.Y_GPS_T_VALID_S]) * 1e6),
                int(y[SN.Y_GPS_FIX]), round(y[SN.Y_GPS_LAT_DEG] * 1e7),
                round(y[SN.Y_GPS_LON_DEG] * 1e7), round(y[SN.Y_GPS_ALT_M] * 1000),
                u16(y[SN.Y_GPS_HDOP] * 100), u16(y[SN.Y_GPS_VDOP] * 100), u16(gs * 100),
                i16(vn * 100), i16(ve * 100), i16(vd * 100), cog, int(y[SN.Y_GPS_SATS]),
            )
        )  # fmt: skip
    if hsq:
        angles = (math.radians(o[i]) for i in (D.O_ROLL_DEG, D.O_PITCH_DEG, D.O_YAW_DEG))
        tas = o[D.O_AIRSPEED_MPS]
        acc_mg = (i16(o[i] / 9.80665 * 1000) for i in (D.O_AX_B_MPS2, D.O_AY_B_MPS2, D.O_AZ_B_MPS2))
        msgs.append(
            mavlink.MAVLink_hil_state_quaternion_message(
                t_us, list(frames.euler_to_quat(*angles)), o[D.O_P_RADPS], o[D.O_Q_RADPS],
                o[D.O_R_RADPS], round(o[D.O_LAT_DEG] * 1e7), round(o[D.O_LON_DEG] * 1e7),
                round(o[D.O_H_MSL_M] * 1000), i16(o[D.O_VN_MPS] * 100),
                i16(o[D.O_VE_MPS] * 100), i16(o[D.O_VD_MPS] * 100),
                u16(tas * math.sqrt(o[D.O_RHO_KGPM3] / 1.225) * 100), u16(tas * 100), *acc_mg,
            )
        )  # fmt: skip
    if distance:
        r = y[SN.Y_RNG_M]
        cur = min(range_cm[1] + 1 if r < 0 else round(r * 100), 65535)
        msgs.append(
            mavlink.MAVLink_distance_sensor_message(
                t_ms, int(range_cm[0]), int(range_cm[1]), cur, mavlink.MAV_DISTANCE_SENSOR_LASER,
                0, mavlink.MAV_SENSOR_ROTATION_PITCH_270, 255,
            )
        )  # fmt: skip
    out = []
    for k, m in enumerate(msgs):
        mav.seq = (seq + k) & 0xFF  # pymavlink numbers in send(), not in pack()
        out.append(m.pack(mav))
    return b"".join(out)


def test_the_compiled_step_frames_are_pymavlinks_bytes():
    """Random readings and outputs (large ones clamped, slow and negative ground speeds,
    no rangefinder return), every combination of the optional messages: the compiled
    frames are byte for byte what pymavlink packs."""
    rng = np.random.default_rng(7)
    buf = np.zeros(PF.FRAMES_BYTES, dtype=np.uint8)
    scratch = np.zeros(256, dtype=np.uint8)
    for trial in range(400):
        scale = 10.0 ** rng.integers(-1, 5)
        y = rng.normal(size=SN.N_Y) * scale
        o = rng.normal(size=D.N_OUT) * scale
        y[SN.Y_GPS_LAT_DEG], y[SN.Y_GPS_LON_DEG] = rng.uniform(-89, 89), rng.uniform(-180, 180)
        y[SN.Y_GPS_T_VALID_S] = abs(y[SN.Y_GPS_T_VALID_S])
        y[SN.Y_GPS_HDOP], y[SN.Y_GPS_VDOP] = abs(y[SN.Y_GPS_HDOP]), abs(y[SN.Y_GPS_VDOP])
        y[SN.Y_GPS_FIX], y[SN.Y_GPS_SATS] = rng.integers(0, 4), rng.integers(0, 20)
        o[D.O_LAT_DEG], o[D.O_LON_DEG] = y[SN.Y_GPS_LAT_DEG], y[SN.Y_GPS_LON_DEG]
        o[D.O_RHO_KGPM3], o[D.O_AIRSPEED_MPS] = rng.uniform(0.5, 1.3), abs(o[D.O_AIRSPEED_MPS])
        y[SN.Y_RNG_M] = -1.0 if trial % 5 == 0 else abs(y[SN.Y_RNG_M])
        seq, t_us, t_ms = trial % 256, int(rng.integers(1, 2**62)), int(rng.integers(0, 2**32))
        fields = int(rng.integers(0, 2**13))
        gps, hsq, distance = (bool(trial >> b & 1) for b in range(3))
        range_cm = np.array([20, int(rng.integers(100, 4000))], dtype=np.int64)
        args = (seq, t_us, y, o, fields, gps, hsq, distance, t_ms, range_cm)
        n = PF.write_step_frames(buf, scratch, *args)
        assert buf[:n].tobytes() == _pymavlink_step_frames(*args), (trial, args)


# ----------------------------------------------------------- closed loop
def euler(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def test_closed_loop_px4_protocol_autopilot_flies_120_s(rig):
    r = rig(start="air")
    u0 = r.sim.fleets[0].u[0].copy()
    o = r.bridge.sensors.outs[0][0]
    h_ref, psi_ref = o[D.O_H_MSL_M], math.radians(o[D.O_YAW_DEG])
    v_ref = o[D.O_AIRSPEED_MPS]
    p = Px4Peer(r.port)
    # as PX4 does: ask for the ground truth every 5000 us
    p.send(
        mavlink.MAVLink_command_long_message(
            0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0
        )
    )
    dt = PX.STEP_S
    int_h = int_v = 0.0
    worst_h = worst_psi = 0.0
    state = None
    cmd = controls_1030(u0[C.U_ROLL], u0[C.U_PITCH], u0[C.U_YAW], u0[C.U_THROTTLE])
    n = int(120.0 / dt)
    wall0 = time.perf_counter()
    steps = 0
    last_t = 0
    free_at_lock = None  # free-running steps made while PX4 was booting
    while steps < n:
        if free_at_lock is None and r.bridge.instances[0].state == PX.LOCKSTEP:
            free_at_lock = r.bridge.counters["free_steps"]
        m = p.recv()
        kind = m.get_type()
        if kind == "HIL_STATE_QUATERNION":
            state = m
            continue
        if kind != "HIL_SENSOR":
            continue
        assert m.time_usec > last_t
        last_t = m.time_usec
        if state is not None:
            roll, pitch, yaw = euler(state.attitude_quaternion)
            h = state.alt / 1000.0
            vd = state.vz / 100.0
            v = state.true_airspeed / 100.0
            e_h = h_ref - h
            e_psi = (psi_ref - yaw + math.pi) % (2 * math.pi) - math.pi
            if steps > 500:
                worst_h = max(worst_h, abs(e_h))
                worst_psi = max(worst_psi, abs(math.degrees(e_psi)))
            int_h += e_h * dt
            int_v += (v_ref - v) * dt
            theta_cmd = max(-0.15, min(0.15, 0.01 * e_h + 0.0005 * int_h - 0.02 * vd))
            phi_cmd = max(-0.4, min(0.4, 1.2 * e_psi))
            pitch_c = u0[C.U_PITCH] + 2.0 * (theta_cmd - pitch) - 0.8 * m.ygyro
            roll_c = u0[C.U_ROLL] + 1.5 * (phi_cmd - roll) - 0.3 * m.xgyro
            yaw_c = u0[C.U_YAW] - 0.5 * m.zgyro
            thr = u0[C.U_THROTTLE] + 0.05 * (v_ref - v) + 0.01 * int_v
            clip = lambda v, lo=-1.0: max(lo, min(1.0, v))  # noqa: E731
            cmd = controls_1030(clip(roll_c), clip(pitch_c), clip(yaw_c), clip(thr, 0.0))
        p.actuators(cmd, m.time_usec)
        steps += 1
    wall = time.perf_counter() - wall0
    print(
        f"\nPX4 closed loop: 120 s simulated in {wall:.1f} s wall, {steps / wall:.0f} "
        f"lockstep steps/s (x{120.0 / wall:.1f} real time); worst altitude error "
        f"{worst_h:.1f} m, heading {worst_psi:.1f} deg"
    )
    assert r.sim.t_s == pytest.approx(120.0, abs=0.01)
    assert worst_h < 30.0 and worst_psi < 10.0
    # once locked, every step waits for the autopilot (before, PX4 boots in real time)
    assert free_at_lock is not None and r.bridge.counters["free_steps"] == free_at_lock
    assert sum(r.bridge.dropped.values()) == 0 and L.finite_state(r.sim)
    p.close()


def test_free_running_mode_paces_by_the_wall_clock(rig):
    r = rig(start="air", lockstep=False, free_speedup=5.0)
    p = Px4Peer(r.port)
    p.recv("HIL_SENSOR")
    t0, w0 = r.sim.t_s, time.monotonic()
    time.sleep(0.6)
    rate = (r.sim.t_s - t0) / (time.monotonic() - w0)
    # free of PX4 (lockstep without an actuator message would not move at all) and no
    # faster than the 5 x asked for (a loaded machine may not reach it)
    assert 0.5 < rate < 6.0
    p.close()


def test_struct_layouts_match_pymavlink():
    assert PF.HIL_SENSOR.size == 65 and PX.HIL_ACT.size == 81
    assert struct.calcsize(mavlink.MAVLink_hil_gps_message.unpacker.format) == PF.HIL_GPS.size


def test_rc_channels_carry_a_live_pilot_source_and_stop_without_one(rig):
    """A ground station's stick (the MAVLink source, below the autopilot) reaches PX4 as
    RC_CHANNELS: channel 1 roll, 2 pitch (stick back low), 3 throttle, 4 yaw; none while
    no pilot source is live."""
    r = rig()
    p = Px4Peer(r.port)

    def frames(n):
        """Answer n HIL_SENSOR frames; every RC_CHANNELS message seen meanwhile."""
        rcs = []
        for _ in range(n):
            while (m := p.recv()).get_type() != "HIL_SENSOR":
                if m.get_type() == "RC_CHANNELS":
                    rcs.append(m)
            p.actuators(controls_1030(throttle=0.6), m.time_usec)
        return rcs

    assert frames(30) == []  # no pilot yet
    values = {"roll": 0.5, "pitch": 0.2, "yaw": -0.4, "throttle": 0.3}
    r.loop.arbiter.submit(L.SOURCE_MAVLINK, 0, values)
    rcs = frames(60)
    assert rcs, "no RC_CHANNELS with a live pilot source"
    rc = rcs[-1]
    assert rc.chancount == 4
    assert (rc.chan1_raw, rc.chan2_raw, rc.chan3_raw, rc.chan4_raw) == (1750, 1400, 1300, 1300)
    # the pilot falls silent: after the control timeout the arbiter forgets it
    end = time.monotonic() + r.loop.arbiter.timeout(L.SOURCE_MAVLINK) + 0.5
    while time.monotonic() < end:
        frames(1)
    assert frames(60) == []


def _step(p, seconds, r, controls=None, armed=True):
    """Answer every HIL_SENSOR for ``seconds`` of simulated time; returns the messages."""
    got = []
    end = r.sim.t_s + seconds
    while r.sim.t_s < end:
        m = p.recv()
        got.append(m)
        if m.get_type() == "HIL_SENSOR":
            p.actuators(controls or controls_1030(), m.time_usec, armed=armed)
    return got


def test_sensor_failures_reach_the_hil_messages(rig):
    """Dead: the pitot reads zero, the GPS has no fix, the magnetometer and the barometer
    stop updating, the rangefinder has no return, the IMU reads zeros; frozen: repeats."""
    r = rig(start="runway")
    p = Px4Peer(r.port)
    p.actuators(controls_1030(), p.recv("HIL_SENSOR").time_usec)
    _step(p, 1.5, r)
    fail = r.sim.failures[0]
    fail["sensor"] = {"gps": "dead", "airspeed": "dead", "mag": "dead", "rangefinder": "dead"}
    _step(p, 0.2, r)  # what was on its way when the failure came
    got = _step(p, 1.0, r)
    sensors = [m for m in got if m.get_type() == "HIL_SENSOR"]
    assert all(m.fields_updated & PX.MAG_BITS == 0 for m in sensors)
    assert any(m.fields_updated & PX.BARO_BITS for m in sensors)
    slow = [m for m in sensors if m.fields_updated & PX.DIFF_PRESS_BIT]
    assert slow and all(m.diff_pressure == 0.0 for m in slow)
    gps = [m for m in got if m.get_type() == "HIL_GPS"]
    assert gps and all(m.fix_type == 0 and m.satellites_visible == 0 for m in gps)
    rng = [m for m in got if m.get_type() == "DISTANCE_SENSOR"]
    assert rng and all(m.current_distance == m.max_distance + 1 for m in rng)
    fail["sensor"] = {"imu": "frozen", "baro": "dead"}
    _step(p, 0.2, r)
    got = [m for m in _step(p, 0.5, r) if m.get_type() == "HIL_SENSOR"]
    assert len({(m.xacc, m.ygyro) for m in got}) == 1
    assert all(m.fields_updated & PX.BARO_BITS == 0 for m in got)
    fail.clear()
    _step(p, 0.2, r)
    got = _step(p, 1.0, r)
    assert any(m.fields_updated & PX.MAG_BITS for m in got if m.get_type() == "HIL_SENSOR")
    assert all(m.fix_type == 3 for m in got if m.get_type() == "HIL_GPS")
    p.close()


def test_brakes_from_the_mix_and_the_parking_brake_follows_arming(rig):
    r = rig(start="runway")
    p = Px4Peer(r.port)
    p.actuators(controls_1030(), p.recv("HIL_SENSOR").time_usec, armed=False)
    u = lambda: r.sim.fleets[0].u[0]  # noqa: E731
    _step(p, 0.5, r, armed=False)
    assert u()[C.U_PARKING_BRAKE] == 1.0  # as the scenario parks it
    braking = controls_1030(throttle=0.2)
    braking[9] = 0.6  # the spoiler output of the vehicle's PX4 file: the wheel brakes
    _step(p, 0.5, r, braking)
    assert u()[C.U_PARKING_BRAKE] == 0.0
    assert u()[C.U_BRAKE_LEFT] == pytest.approx(0.6) and u()[C.U_BRAKE_RIGHT] == pytest.approx(0.6)
    _step(p, 0.5, r, armed=False)  # PX4 disarmed (after its landing)
    assert u()[C.U_PARKING_BRAKE] == 1.0
    p.close()


def test_a_restarted_px4_gets_its_airplane_back_at_the_start(rig):
    r = rig(start="runway")
    p = Px4Peer(r.port)
    p.actuators(controls_1030(), p.recv("HIL_SENSOR").time_usec)
    _step(p, 8.0, r, controls_1030(throttle=1.0))
    x0 = r.sim.fleets[0].x0[0]
    moved = np.linalg.norm(r.sim.fleets[0].x[0, :3] - x0[:3])
    assert moved > 10.0
    p.close()
    end = time.monotonic() + 10.0
    while r.bridge.instances[0].conn is not None and time.monotonic() < end:
        time.sleep(0.05)  # the bridge sees the first one gone
    q = Px4Peer(r.port)
    end = time.monotonic() + 1.5
    while time.monotonic() < end:  # booting: time runs, no actuators from the new PX4
        last = q.recv("HIL_SENSOR")
    assert r.sim.fleets[0].u[0, C.U_THROTTLE] == 0.0  # the dead PX4's full throttle is gone
    assert r.sim.fleets[0].u[0, C.U_PARKING_BRAKE] == 1.0
    q.actuators(controls_1030(), last.time_usec)
    _step(q, 0.2, r)
    assert np.linalg.norm(r.sim.fleets[0].x[0, :3] - x0[:3]) < 1.0
    assert any("PX4 restarted" in e for e in r.events)
    q.close()


def test_each_instance_reports_its_own_rangefinder_range(close_after, tmp_path):
    """Two airplanes of different models (two fleets), each with its own rangefinder:
    each PX4's DISTANCE_SENSOR carries its own airplane's range, not the first's."""
    from sitl.physics import sensors as SN
    from sitl.tools.bench import fleet_scenario

    path = fleet_scenario(2, tmp_path)
    text = path.read_text().replace('model = "c172"', 'model = "skywalker_2013"', 1)
    path.write_text(text.replace("trim_kcas = 105.0", "trim_kcas = 35.0", 1))
    sim = Simulation(scenario.load(str(path)))
    assert len(sim.fleets) == 2
    loop = L.Loop(sim, lockstep=True)
    set_physics_step(sim, loop, PX.STEP_S)
    ranges_m = [(0.2, 40.0), (0.1, 12.0)]
    configs = [SN.SensorConfig(rng_min_m=lo, rng_max_m=hi) for lo, hi in ranges_m]
    bridge = close_after(PX.PX4Bridge(sim, loop, base_port=0, sensors=SN.Sensors(sim, configs)))
    bridge.open()
    peers = [Px4Peer(inst.port, sysid=k + 1) for k, inst in enumerate(bridge.instances)]
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            bridge.serve(0.02)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        seen = [[] for _ in peers]
        while sim.t_s < 0.5:
            for k, p in enumerate(peers):
                m = p.recv()
                if m.get_type() == "DISTANCE_SENSOR":
                    seen[k].append((m.min_distance, m.max_distance))
                if m.get_type() == "HIL_SENSOR":
                    p.actuators(controls_1030(), m.time_usec)
        for k, inst in enumerate(bridge.instances):
            lo, hi = ranges_m[inst.fleet_index]
            assert seen[k] and set(seen[k]) == {(round(lo * 100), round(hi * 100))}, seen[k]
    finally:
        stop.set()
        thread.join()
        for p in peers:
            p.close()


def test_several_instances_compiled_steps_are_bit_for_bit_the_ordinary_path(close_after, tmp_path):
    """Two PX4s flying one fleet: their lockstep steps run as one compiled call; against
    a bridge that takes the ordinary path always, each PX4 gets the same bytes in every
    message, through arming at different times, take-off power and NaN controls."""
    from sitl.tools.bench import fleet_scenario

    path = fleet_scenario(2, tmp_path)
    bridges, sims = [], []
    for _ in range(2):
        sim = Simulation(scenario.load(str(path)))
        assert len(sim.fleets) == 1
        loop = L.Loop(sim, lockstep=True)
        set_physics_step(sim, loop, PX.STEP_S)
        bridge = close_after(PX.PX4Bridge(sim, loop, base_port=0))
        bridge.open()
        bridge._free_due = lambda now: math.inf  # no free-running steps: lockstep only
        bridges.append(bridge)
        sims.append(sim)
    assert bridges[0]._step_frame is not None and bridges[0]._act_mix is None
    bridges[1]._step_frame = None  # the ordinary path only
    stop = threading.Event()

    def serve(bridge):
        while not stop.is_set():
            bridge.serve(0.02)

    threads = [threading.Thread(target=serve, args=(b,), daemon=True) for b in bridges]
    for t in threads:
        t.start()
    try:
        peers = [
            [Px4Peer(inst.port, sysid=k + 1) for k, inst in enumerate(b.instances)] for b in bridges
        ]
        end = time.monotonic() + 5.0
        while not all(i.conn is not None for b in bridges for i in b.instances):
            assert time.monotonic() < end, "the bridges did not accept the PX4s"
            time.sleep(0.01)
        got = [[[], []], [[], []]]
        for side in range(2):
            for k in range(2):  # what each PX4 gets on connecting, up to its HIL_SENSOR
                got[side][k].append(bytes(peers[side][k].recv("HIL_SENSOR").get_msgbuf()))
        noise = np.random.default_rng(9)
        t_us = [0, 0]
        for step in range(600):
            for k in range(2):
                roll, pitch, yaw = noise.uniform(-0.3, 0.3, 3)
                c = controls_1030(roll, pitch, yaw, throttle=0.9 if step >= 200 + 100 * k else 0.0)
                if step % 41 == 7 + k:
                    c[C1030["elev"]] = float("nan")
                for side in range(2):
                    peers[side][k].actuators(c, t_us[k], armed=step >= 50 + 30 * k)
            for side in range(2):
                for k in range(2):
                    while True:
                        m = peers[side][k].recv()
                        got[side][k].append(bytes(m.get_msgbuf()))
                        if m.get_type() == "HIL_SENSOR":
                            break
                    t_us[k] = m.time_usec
        assert got[0] == got[1]
        assert np.array_equal(sims[0].fleets[0].x, sims[1].fleets[0].x)
        assert (sims[0].fleets[0].x[:, S.VEL] > 1.0).all()  # both rolled
        a, b = bridges
        assert b.counters["compiled_steps"] == 0 and a.counters["compiled_steps"] > 400
        assert a.dropped == b.dropped and a.dropped["nan_controls"] > 0
        for side in peers:
            for p in side:
                p.close()
    finally:
        stop.set()
        for t in threads:
            t.join()


def test_a_px4_that_reads_nothing_never_blocks_the_loop(close_after):
    """A PX4 that connects and never reads: the bridge's writes never wait (the loop
    keeps its pace); once TX_MAX_BYTES wait, the link is dropped and said why."""
    sim = Simulation(scenario.load("default", start="air"))
    loop = L.Loop(sim, lockstep=True)
    set_physics_step(sim, loop, PX.STEP_S)
    events = []
    loop.events.append(lambda text, sev, k: events.append(text))
    bridge = close_after(
        PX.PX4Bridge(sim, loop, base_port=0, lockstep=False, free_speedup=math.inf)
    )
    bridge.open()
    mute = socket.socket()
    mute.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    mute.connect(("127.0.0.1", bridge.instances[0].port))
    try:
        longest, end = 0.0, time.monotonic() + 60.0
        while not any("reads nothing" in e for e in events):
            assert time.monotonic() < end, events
            t0 = time.monotonic()
            bridge.serve(0.05)
            longest = max(longest, time.monotonic() - t0)
        assert longest < 0.5, longest  # a blocked write took 1 s
        assert bridge.counters["free_steps"] > 1000
        assert bridge.instances[0].conn is None and not bridge.instances[0].tx
    finally:
        mute.close()
