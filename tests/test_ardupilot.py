"""ArduPilot JSON backend (bridge/ardupilot.py) over real UDP sockets on loopback.

The replies are read by an oracle that parses them exactly as ArduPilot's
libraries/SITL/SIM_JSON.cpp does (recv_fdm + parse_sensors): the '\\n' become NULs, the
record is the text between the last two NULs, each key is found with strstr (section
first, then the key after it), the value starts strlen(key) + 2 bytes after the key's
start (so '":' must follow it with no space), numbers are read with atof / strtoull and
vectors with sscanf("[%f, %f, %f]"), floats for Vector3f, doubles for position.
"""

import json
import math
import random
import re
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from bridge import ardupilot as AP
from bridge import ardupilot_reply as AR
from bridge.autopilot import SPIN_S, FrameWait, set_physics_step
from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.runtime import loop as L
from sitl.runtime import scenario
from sitl.runtime.sim import Simulation

ROOT = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------------ the oracle
KEYTABLE = (  # SIM_JSON.h keytable: section, key, type, required
    ("", "timestamp", "double", True),
    ("imu", "gyro", "vec3f", True),
    ("imu", "accel_body", "vec3f", True),
    ("", "position", "vec3d", True),
    ("", "attitude", "vec3f", False),
    ("", "quaternion", "quat", False),
    ("", "velocity", "vec3f", True),
    ("", "rng_1", "float", False),
    ("", "rng_2", "float", False),
    ("", "rng_3", "float", False),
    ("", "rng_4", "float", False),
    ("", "rng_5", "float", False),
    ("", "rng_6", "float", False),
    ("windvane", "direction", "float", False),
    ("windvane", "speed", "float", False),
    ("", "airspeed", "float", False),
    ("", "no_time_sync", "bool", False),
)
_FLOAT = re.compile(rb"\s*([+-]?(?:\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?|inf|nan))")


def _atof(s, p):
    m = _FLOAT.match(s, p)
    return float(m.group(1)) if m else 0.0


def _f32(v):
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _sscanf_vec(s, p, n, single):
    """sscanf(p, "[%f, %f, %f(, %f)]"): '[' literal, %f skips blanks, ',' literal, ' '
    matches any blanks; returns the values converted or None if fewer than n."""
    if p >= len(s) or s[p : p + 1] != b"[":
        return None
    p += 1
    out = []
    for k in range(n):
        m = _FLOAT.match(s, p)
        if not m:
            return None
        v = float(m.group(1))
        out.append(_f32(v) if single else v)
        p = m.end()
        if k < n - 1:
            if s[p : p + 1] != b",":
                return None
            p += 1
            while p < len(s) and s[p : p + 1] in b" \t\n":
                p += 1
    return out


def sim_json_parse(buffer):
    """The state ArduPilot takes from ``buffer`` (all bytes received), or None where it
    would print a failure and ignore the record. Returns (fields, bitmask)."""
    data = bytes(buffer).replace(b"\n", b"\x00")
    p2 = data.rfind(b"\x00")
    if p2 <= 0:
        return None
    p1 = data.rfind(b"\x00", 0, p2)
    if p1 < 0:
        return None
    json = data[p1 + 1 : p2]
    fields, mask = {}, 0
    for i, (section, key, kind, required) in enumerate(KEYTABLE):
        p = json.find(section.encode())
        if p < 0:
            if required:
                return None
            continue
        p += len(section) + 1
        p = json.find(key.encode(), p)
        if p < 0:
            if required:
                return None
            continue
        mask |= 1 << i
        p += len(key) + 2
        if kind in ("double", "float"):
            v = _atof(json, p)
            fields[key] = _f32(v) if kind == "float" else v
        elif kind == "bool":
            m = re.match(rb"\d+", json[p:])
            fields[key] = bool(int(m.group(0))) if m else False
        else:
            n = 4 if kind == "quat" else 3
            v = _sscanf_vec(json, p, n, kind != "vec3d")
            if v is None:
                return None
            fields[(section + "." if section else "") + key] = v
    if not mask & ((1 << 4) | (1 << 5)):
        return None
    return fields, mask


def test_oracle_rejects_what_sim_json_rejects():
    good = (
        b'\n{"timestamp":1.5,"imu":{"gyro":[1,2,3],"accel_body":[0,0,-9.8]},'
        b'"position":[1,2,3],"velocity":[0,0,0],"quaternion":[1,0,0,0]}\n'
    )
    f, _ = sim_json_parse(good)
    assert f["timestamp"] == 1.5 and f["imu.gyro"] == [1.0, 2.0, 3.0]
    assert sim_json_parse(good.replace(b'"gyro":[', b'"gyro": [')) is None  # space after ':'
    assert sim_json_parse(good.replace(b"[1,2,3]", b"[1 ,2,3]", 1)) is None
    assert sim_json_parse(good.replace(b',"quaternion":[1,0,0,0]', b"")) is None
    assert sim_json_parse(good[:-1]) is None  # no closing newline: no complete record
    # the record read is the one between the last two newlines
    two = good + good.replace(b"1.5", b"2.5")
    assert sim_json_parse(two)[0]["timestamp"] == 2.5


# ---------------------------------------------------------------- fixtures
def packet(count, pwm, rate=1200, channels=16, magic=None):
    pwm = list(pwm) + [0] * (channels - len(pwm))
    magic = magic if magic is not None else (AP.MAGIC_16 if channels == 16 else AP.MAGIC_32)
    return struct.pack(f"<HHI{channels}H", magic, rate, count, *pwm)


class Rig:
    """A bridge on a free port, served by a thread, and a client socket."""

    def __init__(self, start="air", path="default", rate=1200, **kw):
        self.sim = Simulation(scenario.load(path, start=start))
        self.loop = L.Loop(self.sim, lockstep=True)
        set_physics_step(self.sim, self.loop, 1.0 / rate)
        kw.setdefault("base_port", 0)
        self.bridge = AP.ArduPilotBridge(self.sim, self.loop, **kw)
        self.bridge.open()
        self.events = []
        self.loop.events.append(lambda text, sev, k: self.events.append(text))
        self.bridge.sensors.sample()  # compile before the clock matters
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()
        self.clients = []

    def _serve(self):
        while not self._stop.is_set():
            self.bridge.serve(0.02)

    def client(self, k=0):
        c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.settimeout(2.0)
        c.bind(("127.0.0.1", 0))
        c.connect(("127.0.0.1", self.bridge.instances[k].port))
        self.clients.append(c)
        return c

    def exchange(self, c, data):
        c.send(data)
        return c.recv(65536)

    def steps(self):
        """The steps made, once the serving thread is between frames (compiled frames
        are counted when their run ends)."""
        with self.loop.lock:
            return self.sim.steps

    def close(self):
        self._stop.set()
        self.thread.join()
        self.bridge.close()
        for c in self.clients:
            c.close()


@pytest.fixture
def rig(close_after):
    return lambda **kw: close_after(Rig(**kw))


def trim_pwm(sim):
    """The servo outputs that hold the controls the airplane was trimmed with."""
    u = sim.fleets[0].u[0]
    return [
        round(1500 + 500 * u[C.U_ROLL]),
        round(1500 + 500 * u[C.U_PITCH]),
        round(1000 + 1000 * u[C.U_THROTTLE]),
        round(1500 + 500 * u[C.U_YAW]),
    ]


def quat_to_euler(q):
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


# ------------------------------------------------------------ byte level
@pytest.mark.parametrize("channels", [16, 32])
def test_servo_packet_and_reply_fields_and_units(rig, channels):
    r = rig()
    c = r.client()
    reply = r.exchange(c, packet(0, trim_pwm(r.sim), channels=channels))
    assert reply.startswith(b"\n{") and reply.endswith(b"}\n")
    assert b": " not in reply and b", " not in reply and reply.count(b"\n") == 2
    fields, mask = sim_json_parse(reply)
    for key in ("timestamp", "imu.gyro", "imu.accel_body", "position", "velocity"):
        assert key in fields
    assert mask & (1 << 5) and mask & (1 << 15) and mask & (1 << 7)  # quaternion airspeed rng
    sim, sn = r.sim, r.bridge.sensors
    o, y, x = sn.outs[0][0], sn.ys[0][0], sim.fleets[0].x[0]
    assert sim.steps == 1 and sim.dt_s == pytest.approx(1 / 1200)
    assert fields["timestamp"] == pytest.approx(1 / 1200, abs=1e-9)
    home = np.array([40.8543, -77.8391, 378.0])
    want = AR.ardupilot_offsets(o[D.O_LAT_DEG], o[D.O_LON_DEG], o[D.O_H_MSL_M], home)
    np.testing.assert_allclose(fields["position"], want, atol=1e-4)
    np.testing.assert_allclose(fields["position"], o[[D.O_N_M, D.O_E_M, D.O_D_M]], atol=0.01)
    assert fields["position"][2] == pytest.approx(378.0 - o[D.O_H_MSL_M], abs=1e-3)  # NED
    np.testing.assert_allclose(
        fields["velocity"], o[[D.O_VN_MPS, D.O_VE_MPS, D.O_VD_MPS]], atol=1e-4
    )
    np.testing.assert_allclose(fields["quaternion"], x[S.ATT : S.ATT + 4], atol=1e-7)
    roll, pitch, yaw = quat_to_euler(fields["quaternion"])
    assert math.degrees(yaw) % 360 == pytest.approx(o[D.O_YAW_DEG] % 360, abs=1e-3)
    assert math.degrees(pitch) == pytest.approx(o[D.O_PITCH_DEG], abs=1e-4)
    # IMU in SI, body axes, specific force (level flight: about -g on z)
    np.testing.assert_allclose(fields["imu.accel_body"], y[SN.Y_ACC : SN.Y_ACC + 3], atol=1e-5)
    assert fields["imu.accel_body"][2] == pytest.approx(-9.806, abs=0.2)
    np.testing.assert_allclose(fields["imu.gyro"], y[SN.Y_GYRO : SN.Y_GYRO + 3], atol=1e-6)
    assert np.abs(fields["imu.gyro"]).max() < 0.05  # rad/s, not deg/s
    assert fields["airspeed"] == pytest.approx(
        o[D.O_AIRSPEED_MPS] * math.sqrt(o[D.O_RHO_KGPM3] / 1.225), rel=0.02
    )  # indicated ~ equivalent airspeed, m/s
    assert fields["rng_1"] == -1.0  # 1000 m up: no return
    assert b'"velocity_wind":[' in reply


def test_failed_sensors_reach_the_json_reply(rig):
    """sim.failures (Zenoh's cmd/fail) in what ArduPilot receives: a dead pitot reads 0,
    a dead rangefinder no return, a frozen IMU its reading from when it froze; a GPS
    failure, which ArduPilot simulates itself, is reported with the SIM_ parameter to
    set; clearing them gives live readings again."""
    r = rig(start="runway", instance=77)  # ArduPilot's MAVLink port 5763 + 770: no one
    c = r.client()
    pwm = trim_pwm(r.sim)
    first, _ = sim_json_parse(r.exchange(c, packet(0, pwm)))
    assert first["airspeed"] >= 0.0 and first["rng_1"] > 0.0  # parked: the ground below
    with r.loop.lock:  # between frames, as the loop's commands and inputs change things
        sensors = {"airspeed": "dead", "rangefinder": "dead", "imu": "frozen", "gps": "dead"}
        r.sim.failures[0]["sensor"] = sensors
    frozen, _ = sim_json_parse(r.exchange(c, packet(1, pwm)))
    later = [sim_json_parse(r.exchange(c, packet(n, pwm)))[0] for n in range(2, 40)]
    for f in later:
        assert f["airspeed"] == 0.0 and f["rng_1"] == -1.0
        assert f["imu.gyro"] == frozen["imu.gyro"]
        assert f["imu.accel_body"] == frozen["imu.accel_body"]
    assert any("SIM_GPS1_ENABLE 0" in e for e in r.events)
    with r.loop.lock:
        r.sim.failures[0].clear()
    live = [sim_json_parse(r.exchange(c, packet(n, pwm)))[0] for n in range(40, 60)]
    assert all(f["rng_1"] > 0.0 for f in live)
    assert len({tuple(f["imu.accel_body"]) for f in live}) > 1  # noisy again


def test_parking_brake_holds_until_take_off_power(rig):
    """Parked on the runway, ArduPlane's idle frames (before arming) leave the parking
    brake set; its first throttle beyond 5 % releases it."""
    r = rig(start="runway")
    c = r.client()
    u = r.sim.fleets[0].u[0]
    assert u[C.U_PARKING_BRAKE] == 1.0
    for n in range(20):
        r.exchange(c, packet(n, [1500, 1500, 1000, 1500]))
    assert u[C.U_PARKING_BRAKE] == 1.0 and u[C.U_THROTTLE] == 0.0
    r.exchange(c, packet(20, [1500, 1500, 1800, 1500]))
    r.exchange(c, packet(21, [1500, 1500, 1800, 1500]))
    assert u[C.U_PARKING_BRAKE] == 0.0 and u[C.U_THROTTLE] == pytest.approx(0.8)


def test_ardupilot_params_are_set_over_its_mavlink_port():
    """set_ardupilot_params against a MAVLink peer on TCP (pymavlink) that answers a
    PARAM_SET with its PARAM_VALUE, as ArduPilot does."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    seen = []

    def peer():
        conn, _ = server.accept()
        link = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        conn.sendall(link.heartbeat_encode(1, 3, 0, 0, 0).pack(link))
        conn.settimeout(5.0)
        while len(seen) < 2:
            for msg in link.parse_buffer(conn.recv(4096)) or []:
                if msg.get_type() == "PARAM_SET":
                    seen.append((msg.param_id, msg.param_value))
                    echo = link.param_value_encode(msg.param_id.encode(), msg.param_value, 9, 1, 0)
                    conn.sendall(echo.pack(link))
        conn.close()

    t = threading.Thread(target=peer, daemon=True)
    t.start()
    said = []
    port = server.getsockname()[1]
    changes = [("SIM_GPS1_ENABLE", 0.0), ("SIM_BARO_DISABLE", 1.0)]
    assert AP.set_ardupilot_params("127.0.0.1", port, changes, said.append)
    t.join(5.0)
    server.close()
    assert seen == changes and len(said) == 2 and "SIM_GPS1_ENABLE = 0.0" in said[0]
    # nobody listening: False, and said why
    assert not AP.set_ardupilot_params("127.0.0.1", port, changes, said.append, timeout_s=1)
    assert "SIM_GPS1_ENABLE" in said[-1]


def test_pwm_mapping_signs_and_not_driven_channels(rig):
    r = rig()
    c = r.client()
    u = r.sim.fleets[0].u[0]
    trim_pitch = u[C.U_PITCH]
    r.exchange(c, packet(0, [2000, 0, 1250, 1750]))  # elevator not driven
    r.exchange(c, packet(1, [2000, 0, 1250, 1750]))  # applied at the next frame's step
    assert u[C.U_ROLL] == pytest.approx(1.0)  # high = right wing down
    assert u[C.U_PITCH] == pytest.approx(trim_pitch)  # 0: left as it was
    assert u[C.U_THROTTLE] == pytest.approx(0.25)
    assert u[C.U_YAW] == pytest.approx(0.5)  # high = nose right
    assert u[C.U_PARKING_BRAKE] == 0.0
    r.exchange(c, packet(2, [1000, 1900, 2000, 1250]))
    r.exchange(c, packet(3, [1000, 1900, 2000, 1250]))
    assert u[C.U_ROLL] == pytest.approx(-1.0)
    assert u[C.U_PITCH] == pytest.approx(0.8)  # high = nose up
    assert u[C.U_THROTTLE] == pytest.approx(1.0)
    assert u[C.U_YAW] == pytest.approx(-0.5)
    # 900 us is clamped to -1 (counted by the arbiter); 2300 us is refused, the last holds
    r.exchange(c, packet(4, [900, 2300, 1500, 1500]))
    r.exchange(c, packet(5, [900, 2300, 1500, 1500]))
    assert u[C.U_ROLL] == -1.0 and u[C.U_PITCH] == pytest.approx(0.8)
    assert r.bridge.dropped["pwm_out_of_range"] == 2
    assert r.loop.arbiter.counters["autopilot"].clamped.get("roll", 0) >= 1


def test_the_servo_directions_move_the_airplane_as_named(rig):
    """Full right aileron rolls right, up elevator pitches up, right rudder yaws right."""
    for ch, col, sign in ((0, D.O_P_RADPS, 1), (1, D.O_Q_RADPS, 1), (3, D.O_R_RADPS, 1)):
        r = rig()
        c = r.client()
        o = r.bridge.sensors.outs[0][0]
        pwm = [1500, 1500, 1500, 1500]
        base = None
        for f in range(240):
            pwm_f = list(pwm)
            if f >= 1:
                pwm_f[ch] = 1500 + 400 * sign
            r.exchange(c, packet(f, pwm_f))
            if f == 0:
                base = o[col]
        assert (o[col] - base) * sign > 0.02, (ch, o[col], base)


def test_repeated_frame_gets_the_same_reply_and_no_step(rig):
    r = rig()
    c = r.client()
    a = r.exchange(c, packet(7, [1500] * 4))
    steps = r.sim.steps
    b = r.exchange(c, packet(7, [1500] * 4))
    assert a == b and r.sim.steps == steps
    assert r.bridge.counters["repeats"] == 1
    n = r.exchange(c, packet(8, [1500] * 4))
    assert sim_json_parse(n)[0]["timestamp"] > sim_json_parse(a)[0]["timestamp"]


def test_a_frame_rate_going_down_to_sim_rate_hz_warns_once_and_steps_whole_steps(rig):
    """ArduPilot moves its frame rate 1 Hz a frame towards SIM_RATE_HZ: from 1200 Hz
    frames (one 1/1200 s step each) through 1199..1101 Hz (one step each, one warning
    for all) to 600 Hz (two steps each, exactly)."""
    r = rig()
    c = r.client()
    count = 0
    for rate in [1200] + list(range(1199, 1100, -1)) + [600] * 5:
        before = r.steps()
        reply = r.exchange(c, packet(count, [1500] * 4, rate=rate))
        count += 1
        assert r.steps() - before == (2 if rate == 600 else 1)
    assert sim_json_parse(reply)[0]["timestamp"] == pytest.approx((100 + 10) / 1200, abs=1e-9)
    warned = [e for e in r.events if "not a multiple" in e]
    assert len(warned) == 1 and "1199 Hz" in warned[0] and "--ardupilot-rate" in warned[0]


class StepProbe:
    """A sampled output (as the CSV log is): the step count and state at every call."""

    def __init__(self, every_steps):
        self.every_steps = every_steps
        self.seen = []

    def on_frame(self, sim, t_s):
        self.seen.append((sim.steps, sim.fleets[0].x.copy()))


def same_counts(a, b):
    """Bridges a and b counted the same frames, replies, repeats and drops (how many of
    the frames were compiled aside)."""
    ours = ("compiled_frames", "served_frames")
    return {k: v for k, v in a.counters.items() if k not in ours} == {
        k: v for k, v in b.counters.items() if k not in ours
    }


def test_the_compiled_frame_is_bit_for_bit_the_ordinary_path(rig):
    """One vehicle's ordinary frames run as one compiled call (controls, steps, sensors,
    reply); the frames it declines take the ordinary path. Against a bridge that takes
    the ordinary path always: the same replies byte for byte, the same states at every
    sampled output, the same counts of dropped and clamped values, through the parking
    brake's release, clamped and out-of-range PWM, a channel not driven, 32-channel
    packets and a frame rate that makes two steps a frame."""
    rigs = [rig(start="runway", rate=1200) for _ in range(2)]
    rigs[1].bridge._frame = None  # the ordinary path only
    probes = [StepProbe(7) for _ in rigs]
    for r, probe in zip(rigs, probes, strict=True):
        r.loop.outputs.append(probe)
    clients = [r.client() for r in rigs]
    pwm0 = trim_pwm(rigs[0].sim)
    noise = np.random.default_rng(3)
    for count in range(2400):
        pwm = [v + int(noise.integers(-40, 41)) for v in pwm0]
        pwm[2] = 1000 + count % 30 if count < 600 else 1900  # take-off power at 600
        if count % 97 == 5:
            pwm[1] = 2150  # pitch clamped to 1
        if count % 89 == 7:
            pwm[0] = 0  # roll not driven
        if count % 83 == 3:
            pwm[3] = 2500  # out of range: ignored
        rate = 600 if 1500 <= count < 1800 else 1200
        channels = 32 if count % 5 == 0 else 16
        data = packet(count, pwm, rate=rate, channels=channels)
        replies = [r.exchange(c, data) for r, c in zip(rigs, clients, strict=True)]
        assert replies[0] == replies[1], count
    for r in rigs:
        r.close()  # the serving threads end: their counts are final
    a, b = (r.bridge for r in rigs)
    assert np.array_equal(rigs[0].sim.fleets[0].x, rigs[1].sim.fleets[0].x)
    assert [s for s, _ in probes[0].seen] == [s for s, _ in probes[1].seen]
    seen_a, seen_b = (p.seen for p in probes)
    assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(seen_a, seen_b, strict=True))
    assert a.dropped == b.dropped and a.dropped["pwm_out_of_range"] > 0
    stats = [r.loop.arbiter.stats() for r in rigs]
    assert stats[0] == stats[1] and stats[0]["sanitize"]["autopilot"]["clamped"]["pitch"] > 0
    assert b.counters["compiled_frames"] == b.counters["served_frames"] == 0
    assert 0.8 * 2400 < a.counters["compiled_frames"] < 2400
    print("served", a.counters["served_frames"], "compiled", a.counters["compiled_frames"])
    assert a.counters["served_frames"] > 0  # received and answered in compiled code too
    assert rigs[0].sim.fleets[0].u[0, C.U_PARKING_BRAKE] == 0.0  # released at take-off power
    assert same_counts(a, b)


def fly_stream(r, n_frames):
    """Fly rig r with a fast peer: n_frames servo packets, each sent as soon as the last
    reply came, with the oddities ArduPilot's stream has among them: a repeat
    (every 401st), three frames skipped (at 1000), a datagram of the wrong size
    (every 211th) and one from a second sender (at 1500), none of them answered but the
    repeat; take-off power from 600. Returns the replies."""
    c, intruder = r.client(), r.client()
    pwm0 = trim_pwm(r.sim)
    noise = np.random.default_rng(5)
    replies, count = [], 0
    for j in range(n_frames):
        pwm = [v + int(noise.integers(-30, 31)) for v in pwm0]
        pwm[2] = 1000 if j < 600 else 1850
        data = packet(count, pwm)
        if j % 211 == 100:
            c.send(data[:-2])
        if j == 1500:
            intruder.send(data)
        replies.append(r.exchange(c, data))
        if j % 401 == 200:
            replies.append(r.exchange(c, data))
        count += 4 if j == 1000 else 1
    return replies


def test_frames_received_and_answered_in_compiled_code_are_the_ordinary_path(rig):
    """A fast peer's stream (:func:`fly_stream`) served by serve_frames, with every
    oddity handed back to the Python, against the ordinary path alone: the same replies
    byte for byte, the same states at the sampled outputs, the same counts."""
    rigs = [rig(start="runway", rate=1200) for _ in range(2)]
    rigs[1].bridge._frame = None  # the ordinary path only
    probes = [StepProbe(250) for _ in rigs]
    for r, probe in zip(rigs, probes, strict=True):
        r.loop.outputs.append(probe)
    streams = [fly_stream(r, 3000) for r in rigs]
    for r in rigs:
        r.close()
    assert streams[0] == streams[1]
    a, b = (r.bridge for r in rigs)
    assert np.array_equal(rigs[0].sim.fleets[0].x, rigs[1].sim.fleets[0].x)
    seen_a, seen_b = (p.seen for p in probes)
    assert [s for s, _ in seen_a] == [s for s, _ in seen_b]
    assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(seen_a, seen_b, strict=True))
    assert a.dropped == b.dropped and a.dropped["bad_size"] == len(range(100, 3000, 211))
    assert a.dropped["other_sender"] == 1 and a.counters["skipped_frames"] == 3
    assert a.counters["repeats"] == len(range(200, 3000, 401))
    assert same_counts(a, b)
    print("served", a.counters["served_frames"], "compiled", a.counters["compiled_frames"])
    assert b.counters["served_frames"] == 0 and a.counters["served_frames"] > 1500


def test_several_instances_compiled_frames_are_bit_for_bit_the_ordinary_path(rig, tmp_path):
    """Three instances' barrier frames run as one compiled call; against a bridge that
    takes the ordinary path always: the same replies byte for byte, states and counts,
    through each instance's own parking-brake release, clamped and out-of-range PWM, a
    channel not driven, a packet repeated while it waits at the barrier, and a frame
    rate that differs between instances."""
    path = str(two_vehicle_scenario(tmp_path, n=3))
    rigs = [rig(path=path, start=None, rate=1200, base_port=free_base_port(3)) for _ in range(2)]
    assert rigs[0].bridge._frame is not None
    rigs[1].bridge._frame = None  # the ordinary path only
    clients = [[r.client(k) for k in range(3)] for r in rigs]
    pwm0 = trim_pwm(rigs[0].sim)
    noise = np.random.default_rng(5)
    for count in range(900):
        datas = []
        for k in range(3):
            pwm = [v + int(noise.integers(-40, 41)) for v in pwm0]
            pwm[2] = 1000 + count % 30 if count < 200 + 150 * k else 1900  # take-off power
            if count % (97 + k) == 5:
                pwm[1] = 2150  # pitch clamped to 1
            if count % 89 == 7 + k:
                pwm[0] = 0  # roll not driven
            if count % 83 == 3 + k:
                pwm[3] = 2500  # out of range: ignored
            rate = 600 if k == 1 and 500 <= count < 520 else 1200
            datas.append(packet(count, pwm, rate=rate, channels=32 if (count + k) % 5 else 16))
        for cs in clients:
            for k in (2, 0, 1):
                cs[k].send(datas[k])
                if k == 2 and count % 50 == 9:
                    cs[k].send(datas[k])  # a repeat while it waits at the barrier
        replies = [[c.recv(65536) for c in cs] for cs in clients]
        assert replies[0] == replies[1], count
    for r in rigs:
        r.close()
    a, b = (r.bridge for r in rigs)
    assert np.array_equal(rigs[0].sim.fleets[0].x, rigs[1].sim.fleets[0].x)
    assert a.dropped == b.dropped and a.dropped["pwm_out_of_range"] > 0
    stats = [r.loop.arbiter.stats() for r in rigs]
    assert stats[0] == stats[1] and stats[0]["sanitize"]["autopilot"]["clamped"]["pitch"] > 0
    assert b.counters["compiled_frames"] == 0 and a.counters["rate_mismatch"] > 0
    assert 0.5 * 900 < a.counters["compiled_frames"] < 900
    print("served", a.counters["served_frames"], "compiled", a.counters["compiled_frames"])
    assert a.counters["served_frames"] > 0
    assert (rigs[0].sim.fleets[0].u[:, C.U_PARKING_BRAKE] == 0.0).all()
    assert same_counts(a, b)


def test_the_frame_wait_polls_for_fast_frames_and_sleeps_through_slow_ones():
    """Frames that come sooner than SPIN_S after the last are polled for; frames further
    apart, and the first, are slept for; no frame in the timeout gives None."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        tx.connect(rx.getsockname())
        wait = FrameWait(rx, 0.05)
        buf = bytearray(64)
        assert rx.gettimeout() is None  # blocking: the kernel times the receive out
        t0 = time.perf_counter()
        assert wait.recv_into(buf) is None
        assert time.perf_counter() - t0 >= 0.04 and not wait.spin
        tx.send(b"first")
        n, addr = wait.recv_into(buf)
        assert bytes(buf[:n]) == b"first" and addr == tx.getsockname()
        assert (wait.sleeps, wait.spins) == (1, 0)
        for k in range(20):  # in lockstep: each frame comes back at once
            tx.send(b"%d" % k)
            n, _ = wait.recv_into(buf)
            assert bytes(buf[:n]) == b"%d" % k
        # polled for (a wait that a busy machine stretches beyond SPIN_S sleeps once)
        assert wait.spins + wait.sleeps == 21 and wait.spins >= 15
        sleeps = wait.sleeps
        threading.Timer(10 * SPIN_S, tx.send, (b"late",)).start()  # later than the spin
        n, _ = wait.recv_into(buf)
        assert bytes(buf[:n]) == b"late" and wait.sleeps == sleeps + 1
        assert not wait.spin  # it came late: the next wait sleeps at once
    finally:
        rx.close()
        tx.close()


def test_frame_count_going_back_is_a_restart_that_resets_the_vehicle(rig):
    r = rig(start="air")
    c = r.client()
    f = r.sim.fleets[0]
    for k in range(300):
        r.exchange(c, packet(k, [1500, 1500, 1500, 1500]))
    moved = f.x[0, S.POS : S.POS + 3].copy()
    t_before = r.sim.t_s
    reply = r.exchange(c, packet(0, [1500] * 4))
    assert r.bridge.counters["restarts"] == 1
    assert any("restarted" in e for e in r.events)
    fields, _ = sim_json_parse(reply)
    assert fields["timestamp"] > t_before  # the clock goes on
    dx = np.linalg.norm(np.array(fields["position"]) - f.x0[0, S.POS : S.POS + 3])
    assert dx < 0.1 and np.linalg.norm(moved - f.x0[0, S.POS : S.POS + 3]) > 10.0
    r2 = rig(start="air", restart="continue")
    c2 = r2.client()
    for k in range(100):
        r2.exchange(c2, packet(k, [1500] * 4))
    before = r2.sim.fleets[0].x[0, S.POS].copy()
    r2.exchange(c2, packet(0, [1500] * 4))
    assert abs(r2.sim.fleets[0].x[0, S.POS] - before) < 0.2


def test_bad_packets_are_dropped_and_counted(rig):
    r = rig()
    c = r.client()
    c.settimeout(0.2)
    bad = [
        packet(0, [1500] * 4)[:39],
        packet(0, [1500] * 4) + b"\x00",
        packet(0, [1500] * 4, magic=29569),  # 32-channel magic in a 16-channel packet
        packet(0, [1500] * 4, channels=32, magic=18458),
        packet(0, [1500] * 4, rate=0),
        b"",
        b"garbage" * 20,
    ]
    for data in bad:
        c.send(data)
        with pytest.raises(TimeoutError):
            c.recv(4096)
    d = r.bridge.dropped
    assert d["bad_size"] == 4 and d["bad_magic"] == 2 and d["bad_rate"] == 1
    assert r.sim.steps == 0
    c.settimeout(2.0)
    assert sim_json_parse(r.exchange(c, packet(0, [1500] * 4))) is not None


def test_port_in_use_and_second_sender(rig):
    r = rig()
    port = r.bridge.instances[0].port
    other = AP.ArduPilotBridge(r.sim, r.loop, base_port=port)
    with pytest.raises(OSError, match=f"UDP 127.0.0.1:{port}"):
        other.open()
    c1 = r.client()
    r.exchange(c1, packet(0, [1500] * 4))
    c2 = r.client()
    c2.settimeout(0.3)
    c2.send(packet(0, [1500] * 4))
    with pytest.raises(TimeoutError):
        c2.recv(4096)
    assert r.bridge.dropped["other_sender"] == 1
    assert sim_json_parse(r.exchange(c1, packet(1, [1500] * 4))) is not None


def free_base_port(n):
    """A UDP base port whose n instance ports (PORT_STRIDE apart) are free now."""
    for _ in range(50):
        base = random.randrange(20000, 60000)
        probes = []
        try:
            for k in range(n):
                p = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                probes.append(p)
                p.bind(("127.0.0.1", base + AP.PORT_STRIDE * k))
            return base
        except OSError:
            continue
        finally:
            for p in probes:
                p.close()
    raise RuntimeError("no free UDP base port")


def two_vehicle_scenario(tmp_path, n=2):
    text = AP.__file__.rsplit("/", 2)[0] + "/sitl/scenarios/default.toml"
    base = open(text).read().split("[[vehicle]]")[0]
    parts = [base]
    for k in range(n):
        parts.append(
            f'[[vehicle]]\nname = "c172_{k}"\nmodel = "c172"\n[vehicle.initial]\n'
            f"n_m = {60.0 * k}\ne_m = 0.0\nyaw_deg = 236.0\nh_msl_m = 1378.0\n"
            f'trim_kcas = 105.0\nengine = "running"\n'
        )
    path = tmp_path / "fleet.toml"
    path.write_text("\n".join(parts))
    return path


def test_two_instances_barrier_and_a_vanishing_autopilot(rig, tmp_path, monkeypatch):
    monkeypatch.setattr(AP, "WAIT_REPORT_S", 0.2)
    monkeypatch.setattr(AP, "PEER_TIMEOUT_S", 0.5)
    r = rig(path=str(two_vehicle_scenario(tmp_path)), start=None)
    assert len({i.port for i in r.bridge.instances}) == 2
    a, b = r.client(0), r.client(1)
    for k in range(5):
        a.send(packet(k, [1500] * 4))
        b.send(packet(k, [1500] * 4))
        ra, rb = a.recv(4096), b.recv(4096)
        assert sim_json_parse(ra)[0]["timestamp"] == sim_json_parse(rb)[0]["timestamp"]
    assert r.steps() == 5
    # b vanishes: a's frame waits, nothing steps, the wait is reported
    a.settimeout(0.3)
    a.send(packet(5, [1500] * 4))
    with pytest.raises(TimeoutError):
        a.recv(4096)
    x_before = r.sim.fleets[0].x.copy()
    time.sleep(0.8)
    assert r.sim.steps == 5 and any("lockstep waiting" in e for e in r.events)
    assert any("silent" in e for e in r.events)
    a.send(packet(5, [1500] * 4))  # ArduPilot's resend while waiting: only counted
    time.sleep(0.05)
    assert r.bridge.counters["repeats_pending"] >= 1
    np.testing.assert_array_equal(r.sim.fleets[0].x, x_before)
    # b comes back: both get their replies, the wait is over
    b.send(packet(5, [1500] * 4))
    a.settimeout(2.0)
    assert sim_json_parse(a.recv(4096)) and sim_json_parse(b.recv(4096))
    assert r.sim.steps == 6 and any("resumed" in e for e in r.events)
    assert r.bridge.stats()["waits"] == 1 and r.bridge.stats()["wait_s"] > 0.5
    assert L.finite_state(r.sim)


def test_home_argument_matches_the_scenario():
    sim = Simulation(scenario.load("default", start="air"))
    assert AP.home_argument(sim) == "--home 40.8543000,-77.8391000,378.00,236.0"


# ----------------------------------------------------------- closed loop
class JsonAutopilot:
    """A small autopilot on the JSON protocol: holds altitude, heading and airspeed from
    what ArduPilot's parser would read, with servo trims like ArduPlane's."""

    def __init__(self, port, trims, rate=1200):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(5.0)
        self.sock.connect(("127.0.0.1", port))
        self.trims = trims
        self.rate = rate
        self.int_h = 0.0
        self.int_v = 0.0
        self.buffer = bytearray()

    def pwm(self, roll, pitch, thr, yaw):
        def c(v):
            return int(round(1500 + 500 * max(-1.0, min(1.0, v))))

        return [c(roll), c(pitch), int(round(1000 + 1000 * max(0.0, min(1.0, thr)))), c(yaw)]

    def fly(self, seconds, h_ref, psi_ref, v_ref):
        n = int(seconds * self.rate)
        dt = 1.0 / self.rate
        pwm = self.pwm(self.trims[1], self.trims[0], self.trims[3], self.trims[2])
        worst_h = worst_psi = 0.0
        t_prev = None
        for frame in range(n):
            self.sock.send(packet(frame, pwm, rate=self.rate))
            data = self.sock.recv(65536)
            self.buffer += data
            parsed = sim_json_parse(self.buffer)
            assert parsed is not None, data
            del self.buffer[: self.buffer.rfind(b"\n")]
            f = parsed[0]
            t = f["timestamp"]
            assert t_prev is None or 0.0 < t - t_prev < 0.1
            t_prev = t
            roll, pitch, yaw = quat_to_euler(f["quaternion"])
            p, q, r = f["imu.gyro"]
            h = 378.0 - f["position"][2]
            vd = f["velocity"][2]
            v = f["airspeed"]
            e_h = h_ref - h
            e_psi = (psi_ref - yaw + math.pi) % (2 * math.pi) - math.pi
            if frame > self.rate * 2:
                worst_h = max(worst_h, abs(e_h))
                worst_psi = max(worst_psi, abs(math.degrees(e_psi)))
            self.int_h += e_h * dt
            self.int_v += (v_ref - v) * dt
            theta_cmd = max(-0.15, min(0.15, 0.01 * e_h + 0.0005 * self.int_h - 0.02 * vd))
            phi_cmd = max(-0.4, min(0.4, 1.2 * e_psi))
            pitch_cmd = self.trims[0] + 2.0 * (theta_cmd - pitch) - 0.8 * q
            roll_cmd = self.trims[1] + 1.5 * (phi_cmd - roll) - 0.3 * p
            yaw_cmd = self.trims[2] - 0.5 * r
            thr = self.trims[3] + 0.05 * (v_ref - v) + 0.01 * self.int_v
            pwm = self.pwm(roll_cmd, pitch_cmd, thr, yaw_cmd)
        return worst_h, worst_psi, t


def test_closed_loop_json_autopilot_flies_120_s(rig):
    r = rig(start="air")
    sim = r.sim
    u0 = sim.fleets[0].u[0]
    trims = (u0[C.U_PITCH], u0[C.U_ROLL], u0[C.U_YAW], u0[C.U_THROTTLE])
    o = r.bridge.sensors.outs[0][0]
    h_ref, psi_ref = o[D.O_H_MSL_M], math.radians(o[D.O_YAW_DEG])
    v_ref = o[D.O_AIRSPEED_MPS] * math.sqrt(o[D.O_RHO_KGPM3] / 1.225)
    ap = JsonAutopilot(r.bridge.instances[0].port, trims)
    wall0 = time.perf_counter()
    worst_h, worst_psi, t_end = ap.fly(120.0, h_ref, psi_ref, v_ref)
    wall = time.perf_counter() - wall0
    fps = 120.0 * 1200 / wall
    print(
        f"\nJSON closed loop: 120 s simulated in {wall:.1f} s wall, {fps:.0f} lockstep "
        f"frames/s (x{120.0 / wall:.1f} real time); worst altitude error {worst_h:.1f} m, "
        f"heading {worst_psi:.1f} deg"
    )
    assert t_end == pytest.approx(120.0, abs=1e-6)
    assert worst_h < 30.0 and worst_psi < 10.0
    with r.loop.lock:
        assert r.bridge.counters["frames"] == 120 * 1200
    assert sum(r.bridge.dropped.values()) == 0 and L.finite_state(sim)
    ap.sock.close()


def test_compiled_reply_numbers_are_the_fixed_decimal_text_of_the_values():
    """write_reply's own number writer: each number is the value rounded to its key's
    decimals, as Python's fixed format writes it (negative zero and non-finite values
    excepted: "0.000" and 0)."""
    rng = np.random.default_rng(7)
    buf = np.zeros(AR.REPLY_BYTES, dtype=np.uint8)
    cases = [
        rng.normal(0.0, 10.0 ** rng.integers(-6, 7, size=SN.N_Y + D.N_OUT + 5)) for _ in range(200)
    ]
    cases.append(np.full(SN.N_Y + D.N_OUT + 5, -0.0))
    checked = 0
    for v in cases:
        y, o, q, t = v[: SN.N_Y], v[SN.N_Y : SN.N_Y + D.N_OUT], v[-5:-1], abs(v[-1])
        home = np.array([40.85, -77.84, 378.0])
        o[[D.O_LAT_DEG, D.O_LON_DEG]] = home[:2] + rng.normal(0.0, 0.05, 2)
        n = AR.write_reply(buf, t, y, o, q, home)
        text = buf[:n].tobytes()
        ned = AR.ardupilot_offsets(o[D.O_LAT_DEG], o[D.O_LON_DEG], o[D.O_H_MSL_M], home)
        assert text.startswith(b"\n{") and text.endswith(b"}\n") and b" " not in text
        values = [t, *y[[SN.Y_GYRO, SN.Y_GYRO + 1, SN.Y_GYRO + 2]]]
        values += [*y[[SN.Y_ACC, SN.Y_ACC + 1, SN.Y_ACC + 2]]]
        values += [*ned, *o[[D.O_VN_MPS, D.O_VE_MPS, D.O_VD_MPS]]]
        values += [*q, y[SN.Y_IAS_MPS]]
        values += [*o[[D.O_WIND_N_MPS, D.O_WIND_E_MPS, D.O_WIND_D_MPS]], y[SN.Y_RNG_M]]
        numbers = re.findall(rb"(?<=[:\[,])-?\d+\.\d+", text)
        assert len(numbers) == len(values) == len(AR.REPLY_KEYS)
        for m, value, (_, decimals) in zip(numbers, values, AR.REPLY_KEYS, strict=True):
            expected = f"{value:.{decimals}f}".encode()
            if expected.startswith(b"-") and float(expected) == 0.0:
                expected = expected[1:]  # "-0.000" is written "0.000"
            assert m == expected or abs(float(m) - value) <= 0.5000001 * 10.0**-decimals
            checked += 1
    assert checked == len(cases) * len(AR.REPLY_KEYS)
    bad = np.full(SN.N_Y + D.N_OUT + 5, np.nan)
    n = AR.write_reply(
        buf, 1.0, bad[: SN.N_Y], bad[SN.N_Y : SN.N_Y + D.N_OUT], bad[-5:-1], np.zeros(3)
    )
    assert b"nan" not in buf[:n].tobytes()
    assert json.loads(buf[:n].tobytes())["imu"]["gyro"] == [0.0, 0.0, 0.0]


def _ardupilot_location(home, n_m, e_m, d_m):
    """ArduPilot's SIM_Aircraft::update_position, transcribed: home offset by (n, e) in
    its integer 1e-7 deg arithmetic (Location::offset_latlng), alt = home alt - d."""
    lat0, lon0 = round(home[0] * 1e7), round(home[1] * 1e7)
    scaling = 0.011131884502145034  # LOCATION_SCALING_FACTOR, m per 1e-7 deg
    dlat = int(n_m / scaling)
    dlng = int((e_m / scaling) / math.cos(math.radians((lat0 + dlat / 2) * 1e-7)))
    return (lat0 + dlat) * 1e-7, (lon0 + dlng) * 1e-7, home[2] - d_m


@pytest.mark.parametrize("distance_km", [0.1, 10.0, 300.0])
def test_positions_are_where_ardupilots_own_conversion_puts_them(distance_km):
    """The JSON position turned into a location by ArduPilot's own arithmetic is the
    vehicle's geodetic position within its 1e-7 deg resolution, however far the flight
    has gone (the tangent-plane NED would be metres off after tens of km)."""
    home = np.array([40.8543, -77.8391, 378.0])
    rng = np.random.default_rng(3)
    worst_m = 0.0
    for bearing in rng.uniform(0.0, 2.0 * math.pi, 50):
        lat = home[0] + distance_km * 1e3 * math.cos(bearing) / 111_000.0
        lon = home[1] + distance_km * 1e3 * math.sin(bearing) / 84_000.0
        h = 378.0 + rng.uniform(-300.0, 3000.0)
        n, e, d = AR.ardupilot_offsets(lat, lon, h, home)
        lat_ap, lon_ap, h_ap = _ardupilot_location(home, n, e, d)
        err_m = math.hypot((lat_ap - lat) * 111_000.0, (lon_ap - lon) * 84_000.0)
        worst_m = max(worst_m, err_m)
        assert h_ap == pytest.approx(h, abs=1e-9)
    assert worst_m < 0.03, f"ArduPilot would put the vehicle {worst_m:.3f} m away"
    # the tangent-plane offsets are not what ArduPilot expects: it fails on those
    if distance_km >= 10.0:
        from sitl.physics.environment import geodesy

        lat, lon = home[0] + distance_km / 111.0, home[1]
        x0 = geodesy.geodetic_to_ecef(
            math.radians(home[0]),
            math.radians(home[1]),
            home[2],
            geodesy.WGS84_A_M,
            geodesy.WGS84_F,
        )
        x1 = geodesy.geodetic_to_ecef(
            math.radians(lat), math.radians(lon), home[2], geodesy.WGS84_A_M, geodesy.WGS84_F
        )
        n, e, d = geodesy.ecef_to_ned_vec(
            *(np.subtract(x1, x0)), math.radians(home[0]), math.radians(home[1])
        )
        lat_ap, _, h_ap = _ardupilot_location(home, n, e, d)
        assert abs(lat_ap - lat) * 111_000.0 > 1.0 or abs(h_ap - home[2]) > 1.0


def test_the_vehicle_files_outputs_drive_the_controls(tmp_path):
    """A vehicle file that puts the elevator on SERVO6 (reversed by swapping nothing: the
    file says which control each channel drives): channel 6 moves the pitch, channel 2
    does nothing; channel 5 (the C172's airbrake output) drives both wheel brakes."""
    text = (ROOT / "vehicles/c172.toml").read_text()
    old = '[1, "roll", "centred"], [2, "pitch", "centred"]'
    assert old in text
    path = tmp_path / "c172_servo6.toml"
    path.write_text(text.replace(old, '[1, "roll", "centred"], [6, "pitch", "centred"]'))
    sim = Simulation(scenario.load("default", vehicle=path, start="air"))
    loop = L.Loop(sim, lockstep=True)
    bridge = AP.ArduPilotBridge(sim, loop, base_port=0, log=lambda text: None)
    bridge.open()
    try:
        c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.settimeout(5.0)
        c.connect(("127.0.0.1", bridge.instances[0].port))
        u = sim.fleets[0].u[0]
        for count, pwm in enumerate(([1500, 1000, 1500, 1500, 1750, 1900],) * 2):
            c.send(packet(count, pwm))
            while not bridge.serve(0.05):
                pass
            c.recv(65536)
        assert u[C.U_PITCH] == pytest.approx(0.8)  # from channel 6, not channel 2's -1
        assert u[C.U_BRAKE_LEFT] == u[C.U_BRAKE_RIGHT] == pytest.approx(0.75)
        c.close()
    finally:
        bridge.close()
