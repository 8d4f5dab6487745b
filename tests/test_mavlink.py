"""The MAVLink endpoint (bridge/mavlink.py) with real peers over real loopback sockets.

- in process, no sockets: the frame parser and its counters, the control mapping of
  MANUAL_CONTROL and RC_CHANNELS_OVERRIDE and the airplane's response on each axis,
  parameters that change the physics, signing, MAVLink 1 frames;
- ``sitl run`` in a subprocess with
  - MAVProxy (run non-interactively, fed commands on its stdin): it downloads every
    parameter, sees the position and attitude change, and sets the wind, which changes
    the airplane's drift (track minus heading) as it should;
  - a pymavlink client that flies the C172: MANUAL_CONTROL pitch-up climbs, an RC
    override roll right turns right; the loss of the link gives the safe setting, and a
    reboot command resets the simulation;
  - a --tlog file that pymavlink replays, holding every message sent and received;
  - 10^5 random and mutated frames at a paced rate: nothing escapes, the state stays
    finite, and frames received = accepted + dropped by reason.
Every process started is ended (SIGINT, then kill) in a ``finally``.
"""

import json
import math
import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import READY_TIMEOUT_S, free_port
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bridge import mavlink as bm
from bridge import mavlink_wire as wire
from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, frames
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.runtime import scenario, trim, vehicle_file
from sitl.runtime.loop import SOURCE_MAVLINK, ControlArbiter, Loop
from sitl.runtime.params import PARAM_NAMES
from sitl.runtime.sim import Simulation

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"
V_TRIM_MPS = 50.0
H_TRIM_M = 1000.0


# ------------------------------------------------------------------------ fixtures
class _Trim:
    """The C172 (thrust stand-in) trimmed at 1000 m, 50 m/s, as sitl.runtime.trim found it."""

    phi_rad = 0.0
    theta_rad = math.radians(1.0176048921445304)
    x = np.zeros(S.NX)
    x[S.VEL : S.VEL + 3] = (49.99208141, -0.05733567, 0.88798052)
    u = np.zeros(C.NU)
    u[[C.U_PITCH, C.U_ROLL, C.U_YAW, C.U_THROTTLE]] = (-0.1765174, 0.0182575, 0.0094385, 0.3342081)


FALLBACK_TRIM = _Trim()
"""Used when ``sitl.runtime.trim`` does not converge for the model of the day: trimmed-ish."""


@pytest.fixture(scope="module")
def trimmed(tmp_path_factory):
    """The C172 trimmed in level flight at 1000 m and 50 m/s: (scenario path, controls).

    The trim's stick, pedal and throttle go into the trims and the throttle (``--control``)
    so that neutral stick flies straight and level; the scenario starts in the trimmed
    state (flat Earth, standard day, still air)."""
    vehicle = vehicle_file.load("c172")
    try:
        t = trim.trim(vehicle.model, environment.standard_env(), V_TRIM_MPS, H_TRIM_M)
        ok = t.residual < 1e-6
    except RuntimeError:  # the trim is tested in test_c172.py; here it is a convenience
        ok = False
    if not ok:
        t = FALLBACK_TRIM
    u, v, w = (float(c) for c in t.x[S.VEL : S.VEL + 3])
    path = tmp_path_factory.mktemp("scenario") / "c172_level.toml"
    path.write_text(
        f"""name = "C172 trimmed at 1000 m, 50 m/s"
[simulation]
dt_s = 0.008333333333333333
[origin]
lat_deg = 40.8493
lon_deg = -77.8487
[[vehicle]]
name = "c172"
model = "c172"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
h_msl_m = {H_TRIM_M!r}
roll_deg = {float(math.degrees(t.phi_rad))!r}
pitch_deg = {float(math.degrees(t.theta_rad))!r}
yaw_deg = 0.0
v_body_mps = [{u!r}, {v!r}, {w!r}]
"""
    )
    controls = {
        "pitch_trim": float(t.u[C.U_PITCH]),
        "roll_trim": float(t.u[C.U_ROLL]),
        "yaw_trim": float(t.u[C.U_YAW]),
        "throttle": float(t.u[C.U_THROTTLE]),
    }
    return path, controls


def wait_ready(sitl, marker="sitl: mavlink "):
    """Until ``sitl run`` says its MAVLink endpoint is up (READY_TIMEOUT_S at most)."""
    sitl.wait_for(marker, timeout=READY_TIMEOUT_S)
    time.sleep(0.2)


def control_args(controls):
    args = []
    for name, value in controls.items():
        args += ["--control", f"{name}={value!r}"]
    return args


def connect_tcp(port, source_system=255):
    m = mavutil.mavlink_connection(
        f"tcp:127.0.0.1:{port}", source_system=source_system, source_component=190
    )
    assert m.wait_heartbeat(timeout=20) is not None, "no HEARTBEAT from the simulator"
    return m


def check_rx_invariant(rx):
    assert rx["received"] == rx["accepted"] + sum(rx["dropped"].values())
    assert set(rx["dropped"]) == set(bm.REASONS)


# ---------------------------------------------------------------- in-process parts
@pytest.fixture
def level(trimmed):
    """A simulation in trimmed flight with its loop, arbiter and a socketless bridge."""
    path, controls = trimmed
    sim = Simulation(scenario.load(path))
    arbiter = ControlArbiter(sim, initial=controls)
    loop = Loop(sim, arbiter=arbiter, speedup=math.inf)
    bridge = bm.MavlinkBridge(sim, loop=loop, gcs=(), udp_listen=None, tcp_listen=None)
    loop.inputs.append(bridge)
    loop.outputs.append(bridge)
    loop.events.append(bridge.on_event)
    bridge.tlog = Capture()
    return sim, loop, bridge, bridge.tlog.frames


class Capture:
    """Stands for the tlog: keeps the frames the simulator's systems sent."""

    def __init__(self, sysids=(1,)):
        self.sysids = sysids
        self.frames = []

    def write(self, frame):
        if (frame[5] if frame[0] == 0xFD else frame[3]) in self.sysids:
            self.frames.append(frame)


def gcs_frames(*msgs, mavlink1=False, sysid=255):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)
    out = b""
    for msg in msgs:
        out += msg.pack(mav, force_mavlink1=mavlink1)
        mav.seq = (mav.seq + 1) % 256
    return out


def decoded(frames):
    parser = mavlink.MAVLink(None)
    out = []
    for f in frames:
        try:
            out.append(parser.decode(bytearray(f)))
        except mavlink.MAVError:
            out.append(None)
    return out


def test_split_frames_counts_every_item_once():
    hb = gcs_frames(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    rx = bm.RxCounters()
    buf = bytearray(b"\x00\x01junk" + hb + b"xyz" + hb[:5])
    frames = wire.split_frames(buf, rx.drop_bytes, stream=False)
    assert frames == [hb]
    assert rx.dropped["garbage"] == 2 and rx.garbage_bytes == 9
    assert rx.dropped["truncated"] == 1 and not buf
    # a stream keeps the incomplete frame for the next bytes
    rx = bm.RxCounters()
    buf = bytearray(hb + hb[:7])
    assert wire.split_frames(buf, rx.drop_bytes, stream=True) == [hb]
    assert bytes(buf) == hb[:7] and rx.received == 0
    buf += hb[7:]
    assert wire.split_frames(buf, rx.drop_bytes, stream=True) == [hb] and not buf


def test_each_bad_frame_is_dropped_for_its_reason(level):
    sim, loop, bridge, sent = level
    good = mavlink.MAVLink_param_request_read_message(1, 1, b"", 0)
    frame = gcs_frames(good)
    bad_crc = bytearray(frame)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(frame)
    unknown[7:10] = (60000).to_bytes(3, "little")
    incompat = bytearray(frame)
    incompat[2] = 0x02
    v1_long = bytearray(
        gcs_frames(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), mavlink1=True)
    )
    v1_long = bytearray([0xFE, 20]) + v1_long[2:6] + bytes(20)
    crc = mavlink.x25crc(bytes(v1_long[1:]) + bytes([mavlink.MAVLink_heartbeat_message.crc_extra]))
    v1_long += struct.pack("<H", crc.crc)
    cases = {
        "bad_crc": bytes(bad_crc),
        "unknown_id": bytes(unknown),
        "incompat_flags": bytes(incompat),
        "bad_length": bytes(v1_long),
        "other_system": gcs_frames(mavlink.MAVLink_param_request_read_message(9, 1, b"", 0)),
        "other_component": gcs_frames(mavlink.MAVLink_param_request_read_message(1, 50, b"", 0)),
        "bad_value": gcs_frames(
            mavlink.MAVLink_param_set_message(1, 1, b"SIM_WIND_SPD", math.nan, 9)
        ),
        "truncated": frame[:-3],
        "garbage": b"\x00\x11\x22",
    }
    for reason, data in cases.items():
        before = dict(bridge.rx.dropped)
        bridge._datagram(data, "test")
        changed = {r: n - before[r] for r, n in bridge.rx.dropped.items() if n != before[r]}
        assert changed == {reason: 1}, reason
    bridge._datagram(frame, "test")
    assert bridge.rx.accepted == 1 and bridge.rx.by_type == {"PARAM_REQUEST_READ": 1}
    check_rx_invariant(bridge.rx.as_dict())
    # the NaN wind was refused: unchanged physics, a PARAM_VALUE with the old value
    assert bridge.params[0].get() == 0.0 and sim.env.wind[0] == 0.0
    msgs = [m for m in decoded(sent) if m is not None]
    assert any(m.get_type() == "PARAM_VALUE" and m.param_value == 0.0 for m in msgs)
    assert any(m.get_type() == "STATUSTEXT" and "not a finite number" in m.text for m in msgs)


def test_wind_parameters_change_the_physics(level):
    sim, loop, bridge, sent = level
    bridge._datagram(
        gcs_frames(
            mavlink.MAVLink_param_set_message(1, 1, b"SIM_WIND_DIR", 270.0, 9),
            mavlink.MAVLink_param_set_message(1, 1, b"SIM_WIND_SPD", 10.0, 9),
        ),
        "test",
    )
    assert bridge.rx.accepted == 2
    ((fleet, out),) = sim.outputs()
    assert out[0, D.O_WIND_N_MPS] == pytest.approx(0.0, abs=1e-9)
    assert out[0, D.O_WIND_E_MPS] == pytest.approx(10.0)  # from the west: air moves east
    loop.run(duration_s=20.0)
    ((fleet, out),) = sim.outputs()
    track = math.degrees(math.atan2(out[0, D.O_VE_MPS], out[0, D.O_VN_MPS]))
    heading = out[0, D.O_YAW_DEG]
    drift = (track - heading + 180.0) % 360.0 - 180.0
    assert drift == pytest.approx(math.degrees(math.asin(10.0 / V_TRIM_MPS)), abs=3.0)
    values = {
        m.param_id: m.param_value for m in decoded(sent) if m and m.get_type() == "PARAM_VALUE"
    }
    assert values == {"SIM_WIND_DIR": 270.0, "SIM_WIND_SPD": 10.0}


def _stick(bridge, sim, data, seconds=1.5):
    """Send ``data`` (frames) every 0.1 s of simulated time for ``seconds``; return the
    vehicle's outputs at the end and the controls it flew with."""
    for _ in range(round(seconds / 0.1)):
        bridge._datagram(data, "test")
        bridge.arbiter.apply()
        sim.step(round(0.1 / sim.dt_s))
    ((fleet, out),) = sim.outputs()
    return out[0], fleet.u[0].copy()


AXIS_CASES = {
    # message -> (expected pilot input, output that must grow: index, sign)
    "manual_pitch_back": (
        mavlink.MAVLink_manual_control_message(1, -400, 0, bm.INT16_MAX, 0, 0),
        {"pitch": 0.4},
        (D.O_Q_RADPS, +1),
    ),
    "manual_pitch_forward": (
        mavlink.MAVLink_manual_control_message(1, 400, 0, bm.INT16_MAX, 0, 0),
        {"pitch": -0.4},
        (D.O_Q_RADPS, -1),
    ),
    "manual_roll_right": (
        mavlink.MAVLink_manual_control_message(1, 0, 300, bm.INT16_MAX, 0, 0),
        {"roll": 0.3},
        (D.O_ROLL_DEG, +1),
    ),
    "manual_yaw_right": (
        mavlink.MAVLink_manual_control_message(1, 0, 0, bm.INT16_MAX, 300, 0),
        {"yaw": 0.3},
        (D.O_R_RADPS, +1),
    ),
    "manual_throttle": (
        mavlink.MAVLink_manual_control_message(1, 0, 0, 900, 0, 0),
        {"throttle": 0.9},
        (D.O_THROTTLE, +1),
    ),
    "rc_roll_right": (
        mavlink.MAVLink_rc_channels_override_message(1, 1, 1650, 0, 0, 0, 0, 0, 0, 0),
        {"roll": 0.3},
        (D.O_ROLL_DEG, +1),
    ),
    "rc_pitch_back": (
        mavlink.MAVLink_rc_channels_override_message(1, 1, 0, 1700, 0, 0, 0, 0, 0, 0),
        {"pitch": 0.4},
        (D.O_Q_RADPS, +1),
    ),
    "rc_throttle": (
        mavlink.MAVLink_rc_channels_override_message(1, 1, 0, 0, 1800, 0, 0, 0, 0, 0),
        {"throttle": 0.8},
        (D.O_THROTTLE, +1),
    ),
    "rc_yaw_left": (
        mavlink.MAVLink_rc_channels_override_message(1, 1, 0, 0, 0, 1350, 0, 0, 0, 0),
        {"yaw": -0.3},
        (D.O_R_RADPS, -1),
    ),
}


@pytest.mark.parametrize("case", sorted(AXIS_CASES))
def test_control_mapping_and_the_airplanes_response(level, case):
    sim, loop, bridge, sent = level
    msg, expect, (index, sign) = AXIS_CASES[case]
    ((_, out0),) = sim.outputs()
    start = out0[0].copy()
    end, u = _stick(bridge, sim, gcs_frames(msg))
    assert bridge.arbiter.active[0] == SOURCE_MAVLINK
    for name, value in expect.items():
        assert u[C.NAMES[name]] == pytest.approx(value)
    # the axes not given keep the trimmed values (neutral stick, trims, throttle)
    untouched = {"pitch", "roll", "yaw", "throttle"} - set(expect)
    if "manual" in case:
        untouched -= {"pitch", "roll", "yaw"}  # MANUAL_CONTROL gives x, y, r here
    for name in untouched:
        assert u[C.NAMES[name]] == pytest.approx(bridge.arbiter.initial.get(name, 0.0))
    assert sign * (end[index] - start[index]) > 0.0, (case, start[index], end[index])


def test_rc_override_zero_and_max_leave_channels_and_out_of_range_is_clamped(level):
    sim, loop, bridge, sent = level
    bridge._datagram(
        gcs_frames(
            mavlink.MAVLink_rc_channels_override_message(1, 1, 2600, 0, 65535, 0, 0, 0, 0, 0)
        ),
        "test",
    )
    bridge.arbiter.apply()
    ((fleet, _),) = sim.outputs()
    assert fleet.u[0, C.U_ROLL] == 1.0  # clamped and counted
    assert bridge.arbiter.counters[SOURCE_MAVLINK].clamped == {"roll": 1}
    assert fleet.u[0, C.U_THROTTLE] == pytest.approx(bridge.arbiter.initial["throttle"])


def test_commands_acked_refused_and_pause_reset(level):
    sim, loop, bridge, sent = level

    def command(cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        sent.clear()
        bridge._datagram(gcs_frames(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)), "test")
        loop.process_commands()
        msgs = [m for m in decoded(sent) if m is not None]
        acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == cmd
        return acks[0].result, msgs

    ok, unsupported = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_UNSUPPORTED
    result, msgs = command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    assert result == ok and any(m.get_type() == "AUTOPILOT_VERSION" for m in msgs)
    version = [m for m in msgs if m.get_type() == "AUTOPILOT_VERSION"][0]
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    for mid, name in (
        (242, "HOME_POSITION"),
        (49, "GPS_GLOBAL_ORIGIN"),
        (245, "EXTENDED_SYS_STATE"),
    ):
        result, msgs = command(mavlink.MAV_CMD_REQUEST_MESSAGE, mid)
        assert result == ok and [m.get_type() for m in msgs] == ["COMMAND_ACK", name]
    result, _ = command(mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1)
    assert result == ok
    raw = [f for f in sent if f[7] | f[8] << 8 | f[9] << 16 == 300]
    assert len(raw) == 1  # PROTOCOL_VERSION, id 300 (not in pymavlink): check it by hand
    plen = raw[0][1]
    crc = mavlink.x25crc(raw[0][1 : 10 + plen] + bytes([217])).crc
    assert struct.unpack("<H", raw[0][10 + plen : 12 + plen])[0] == crc
    version, vmin, vmax = struct.unpack("<HHH", raw[0][10 : 10 + plen].ljust(6, b"\0")[:6])
    assert (version, vmin, vmax) == (200, 100, 200)
    assert command(31000)[0] == unsupported
    assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == ok  # the parking brake off
    assert command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.5)[0] == mavlink.MAV_RESULT_DENIED
    assert command(mavlink.MAV_CMD_REQUEST_MESSAGE, 31999)[0] == mavlink.MAV_RESULT_DENIED

    sim.step(100)
    assert command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 0)[0] == ok and loop.paused
    assert command(mavlink.MAV_CMD_DO_PAUSE_CONTINUE, 1)[0] == ok and not loop.paused
    assert command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)[0] == ok
    assert sim.steps == 0 and loop.counters["resets"] == 1
    result, _ = command(mavlink.MAV_CMD_DO_SET_PARAMETER, 2, 1.5)  # SIM_WIND_UP
    assert result == ok and sim.env.wind[2] == pytest.approx(-1.5)

    # SET_MESSAGE_INTERVAL, then GET_MESSAGE_INTERVAL
    assert command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 50000)[0] == ok
    result, msgs = command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 30)
    interval = [m for m in msgs if m.get_type() == "MESSAGE_INTERVAL"][0]
    assert interval.interval_us == 50000
    assert command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -5)[0] == mavlink.MAV_RESULT_DENIED
    assert bridge.intervals[0]["ATTITUDE"] == pytest.approx(0.05)  # only -1 turns it off
    assert command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1)[0] == ok
    assert bridge.intervals[0]["ATTITUDE"] is None
    wind_speed = sim.env.wind[0]
    assert command(mavlink.MAV_CMD_DO_SET_PARAMETER, 0.5, 9.0)[0] == mavlink.MAV_RESULT_DENIED
    assert sim.env.wind[0] == wind_speed  # a fractional index names no parameter
    sent.clear()
    bridge._datagram(
        gcs_frames(mavlink.MAVLink_param_set_message(1, 1, b"NOPE_PARAM", 1.0, 9)), "test"
    )
    texts = [m.text for m in decoded(sent) if m is not None and m.get_type() == "STATUSTEXT"]
    assert texts == ["PARAM_SET: no parameter 'NOPE_PARAM'"]


def test_mission_lists_are_empty_and_streams_follow_requests(level):
    sim, loop, bridge, sent = level
    bridge._datagram(
        gcs_frames(*(mavlink.MAVLink_mission_request_list_message(1, 1, t) for t in (0, 1, 2))),
        "test",
    )
    counts = [m for m in decoded(sent) if m and m.get_type() == "MISSION_COUNT"]
    assert [(m.count, m.mission_type) for m in counts] == [(0, 0), (0, 1), (0, 2)]
    sent.clear()
    bridge._datagram(
        gcs_frames(
            mavlink.MAVLink_mission_request_list_message(1, 1, 7),  # no such mission type
            mavlink.MAVLink_mission_clear_all_message(1, 1, 99),
            mavlink.MAVLink_mission_clear_all_message(1, 1, mavlink.MAV_MISSION_TYPE_ALL),
        ),
        "test",
    )
    replies = [(m.get_type(), getattr(m, "type", None)) for m in decoded(sent) if m]
    unsupported, accepted = mavlink.MAV_MISSION_UNSUPPORTED, mavlink.MAV_MISSION_ACCEPTED
    assert [r for r in replies if r[0].startswith("MISSION")] == [
        ("MISSION_ACK", unsupported),
        ("MISSION_ACK", unsupported),
        ("MISSION_ACK", accepted),
    ]
    assert bridge.rx.dropped["bad_value"] >= 2
    bridge._datagram(
        gcs_frames(
            mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0),
            mavlink.MAVLink_request_data_stream_message(
                1, 1, mavlink.MAV_DATA_STREAM_POSITION, 25, 1
            ),
        ),
        "test",
    )
    assert bridge.intervals[0]["ATTITUDE"] is None
    assert bridge.intervals[0]["GLOBAL_POSITION_INT"] == pytest.approx(0.04)
    assert bridge.intervals[0]["HEARTBEAT"] == 1.0  # not a stream


def test_signing(level, tmp_path):
    sim, loop, _, _ = level
    key_file = tmp_path / "key"
    key_file.write_text("correct horse battery staple\n")
    key = bm.load_key(key_file)
    assert key == __import__("hashlib").sha256(b"correct horse battery staple").digest()
    bridge = bm.MavlinkBridge(sim, loop=loop, gcs=(), udp_listen=None, tcp_listen=None, key=key)
    bridge.tlog = Capture()
    sent = bridge.tlog.frames

    def signed(msg, with_key, stamp=None):
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        mav.signing.secret_key = with_key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = stamp or bm._signing_now()
        return msg.pack(mav)

    req = mavlink.MAVLink_param_request_read_message(1, 1, b"", 0)
    good = signed(req, key)
    bridge._datagram(good, "test")
    bridge._datagram(good, "test")  # replayed: same timestamp
    bridge._datagram(signed(req, bytes(32)), "test")
    bridge._datagram(gcs_frames(req), "test")
    d = bridge.rx.dropped
    assert bridge.rx.accepted == 1
    assert d["bad_signature"] == 2 and d["unsigned"] == 1
    # what the bridge sends is signed with the key
    checker = mavlink.MAVLink(None)
    checker.signing.secret_key = key
    msg = checker.decode(bytearray(sent[0]))
    assert msg.get_type() == "PARAM_VALUE" and msg.get_signed()


def test_mavlink1_frames_are_version_1_and_parse(level):
    sim, loop, _, _ = level
    from pymavlink.dialects.v10 import ardupilotmega as v10

    bridge = bm.MavlinkBridge(
        sim, loop=loop, gcs=(), udp_listen=None, tcp_listen=None, mavlink1=True
    )
    bridge.tlog = Capture()
    sent = bridge.tlog.frames
    bridge.on_frame(sim, sim.t_s)
    bridge._statustext(0, "x" * 120, 6)
    parser = v10.MAVLink(None)
    names = set()
    for frame in sent:
        assert frame[0] == 0xFE
        names.add(parser.decode(bytearray(frame)).get_type())
    assert set(bm.DEFAULT_RATES_HZ) <= names and "STATUSTEXT" in names


def test_each_vehicle_is_its_own_system(trimmed, tmp_path):
    path, controls = trimmed
    text = path.read_text()
    vehicle = text[text.index("[[vehicle]]") :]
    two = (
        text
        + "\n"
        + vehicle.replace('name = "c172"', 'name = "second"').replace("e_m = 0.0", "e_m = 500.0")
    )
    two_path = tmp_path / "two.toml"
    two_path.write_text(two)
    sim = Simulation(scenario.load(two_path))
    arbiter = ControlArbiter(sim, initial=controls)
    loop = Loop(sim, arbiter=arbiter)
    bridge = bm.MavlinkBridge(sim, loop=loop, gcs=(), udp_listen=None, tcp_listen=None)
    bridge.tlog = Capture(sysids=(1, 2))
    assert bridge.sysids == [1, 2]
    bridge.on_frame(sim, 0.0)
    beats = [m for m in decoded(bridge.tlog.frames) if m.get_type() == "HEARTBEAT"]
    assert sorted(m.get_srcSystem() for m in beats) == [1, 2]
    assert {m.get_srcComponent() for m in beats} == {1}
    assert {(m.type, m.autopilot) for m in beats} == {
        (mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC)
    }
    bridge.tlog.frames.clear()
    bridge._datagram(
        gcs_frames(
            mavlink.MAVLink_manual_control_message(2, 0, 500, bm.INT16_MAX, 0, 0),
            mavlink.MAVLink_param_request_list_message(0, 0),
            mavlink.MAVLink_param_request_list_message(3, 1),
        ),
        "test",
    )
    arbiter.apply()
    assert arbiter.active == [None, SOURCE_MAVLINK]
    values = [m for m in decoded(bridge.tlog.frames) if m.get_type() == "PARAM_VALUE"]
    n = len(PARAM_NAMES)
    assert sorted(m.get_srcSystem() for m in values) == [1] * n + [2] * n
    assert bridge.rx.dropped["other_system"] == 1 and bridge.rx.accepted == 2


# ------------------------------------------------------------- real peers: MAVProxy
def read_tlog(path):
    """[(t_s, message)] from a .tlog, with pymavlink's reader."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        msg = log.recv_match()
        if msg is None:
            return out
        out.append((msg._timestamp, msg))


def drift_deg(msg):
    """Track minus heading of a GLOBAL_POSITION_INT, deg in (-180, 180]."""
    track = math.degrees(math.atan2(msg.vy, msg.vx))
    return (track - msg.hdg / 100.0 + 180.0) % 360.0 - 180.0


class MavProxy:
    """mavproxy.py driven through its stdin; its output collected by a thread."""

    def __init__(self, tmp_path, master):
        self.dir = tmp_path / "mavproxy"
        self.dir.mkdir()
        self.tlog = self.dir / "mav.tlog"
        self.proc = subprocess.Popen(
            [
                str(MAVPROXY),
                f"--master={master}",
                f"--state-basedir={self.dir}",
                f"--logfile={self.tlog}",
                "--nowait",
            ],
            cwd=self.dir,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def command(self, text):
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def wait_for(self, text, timeout=60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in line for line in self.lines):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"MAVProxy never said {text!r}:\n" + "\n".join(self.lines[-40:]))

    def stop(self):
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.reader.join(5)


def test_mavproxy_downloads_parameters_sees_motion_and_sets_the_wind(
    tmp_path, trimmed, sitl_process
):
    path, controls = trimmed
    gcs = free_port(socket.SOCK_DGRAM)
    sitl = sitl_process(
        "--scenario", path, *control_args(controls),
        "--gcs", f"udp:127.0.0.1:{gcs}",
        "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", "off",
    )  # fmt: skip
    mp = None
    try:
        wait_ready(sitl)
        mp = MavProxy(tmp_path, f"udp:127.0.0.1:{gcs}")
        mp.wait_for(f"Received {len(PARAM_NAMES)} parameters", timeout=60)
        saved = (mp.dir / "mav.parm").read_text().split("\n")
        assert {line.split()[0] for line in saved if line.strip()} == set(PARAM_NAMES)
        time.sleep(4.0)  # straight and level in still air
        mp.command("param set SIM_WIND_DIR 270")
        mp.command("param set SIM_WIND_SPD 10")
        mp.wait_for("SIM_WIND_SPD = 10", timeout=20)  # the simulator's STATUSTEXT
        time.sleep(10.0)
        mp.command("param show SIM_WIND_SPD")
        mp.wait_for("SIM_WIND_SPD     10.0", timeout=10)
    finally:
        if mp is not None:
            mp.stop()
        _, summary = sitl.stop()

    rows = read_tlog(mp.tlog)
    ours = [(t, m) for t, m in rows if m.get_srcSystem() == 1]
    set_at = [
        t
        for t, m in ours
        if m.get_type() == "PARAM_VALUE" and m.param_id == "SIM_WIND_SPD" and m.param_value == 10
    ]
    assert set_at, "MAVProxy's log has no PARAM_VALUE SIM_WIND_SPD = 10"
    t_set = set_at[0]
    pos = [(t, m) for t, m in ours if m.get_type() == "GLOBAL_POSITION_INT"]
    att = [(t, m) for t, m in ours if m.get_type() == "ATTITUDE"]
    assert len(pos) > 20 and len(att) > 20
    # the position changes (50 m/s north)
    (_, p0), (_, p1) = pos[0], pos[-1]
    assert (p1.lat - p0.lat) * 1e-7 * 111e3 > 300.0
    # drift: none in still air, about asin(10/50) = 11.5 deg with a crosswind from the left
    before = [drift_deg(m) for t, m in pos if t_set - 3.0 < t < t_set]
    after = [drift_deg(m) for t, m in pos if t > pos[-1][0] - 3.0]
    assert before and after
    yaw_before = np.mean([m.yaw for t, m in att if t_set - 3.0 < t < t_set])
    yaw_after = [m.yaw for t, m in att if t > t_set]
    print(
        f"\nmavproxy: drift {np.mean(before):.2f} deg in still air, {np.mean(after):.2f} deg "
        f"with 10 m/s from 270; heading turned {math.degrees(min(yaw_after) - yaw_before):.1f} deg"
    )
    assert abs(np.mean(before)) < 1.0
    assert np.mean(after) == pytest.approx(11.5, abs=3.0)
    # the attitude changes: the airplane turns into the wind (weathervane)
    assert min(yaw_after) < yaw_before - math.radians(3.0)
    mav = summary["mavlink"]
    check_rx_invariant(mav["rx"])
    assert mav["rx"]["by_type"].get("PARAM_REQUEST_LIST", 0) >= 1
    assert mav["params_set"] == 2 and mav["handler_errors"] == 0
    assert summary["loop"]["finite"] and summary["loop"]["hook_errors"] == 0


# ------------------------------------------------------------ real peers: pymavlink
class Recorder:
    """Reads a pymavlink connection, keeping the last message of each type and texts."""

    def __init__(self, conn):
        self.conn = conn
        self.last = {}
        self.texts = []
        self.series = {"GLOBAL_POSITION_INT": [], "ATTITUDE": []}

    def pump(self, seconds, every=None, period=0.05):
        end = time.monotonic() + seconds
        next_send = 0.0
        while time.monotonic() < end:
            if every is not None and time.monotonic() >= next_send:
                every()
                next_send = time.monotonic() + period
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            while msg is not None:
                kind = msg.get_type()
                if msg.get_srcSystem() == 1:
                    self.last[kind] = msg
                    if kind in self.series:
                        self.series[kind].append(msg)
                    if kind == "STATUSTEXT":
                        self.texts.append(msg.text)
                msg = self.conn.recv_match(blocking=False)

    def alt_m(self):
        return self.last["GLOBAL_POSITION_INT"].alt / 1000.0

    def yaw_deg(self):
        return math.degrees(self.last["ATTITUDE"].yaw)


def test_pymavlink_client_flies_the_airplane(trimmed, sitl_process):
    path, controls = trimmed
    tcp = free_port()
    sitl = sitl_process(
        "--scenario", path, *control_args(controls),
        "--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
    )  # fmt: skip
    conn = None
    try:
        wait_ready(sitl)
        conn = connect_tcp(tcp)
        rec = Recorder(conn)
        rec.pump(2.0)
        h0, yaw0 = rec.alt_m(), rec.yaw_deg()
        rec.pump(3.0)  # hands off: trimmed, level
        assert rec.alt_m() == pytest.approx(h0, abs=2.0)
        assert rec.yaw_deg() == pytest.approx(yaw0, abs=2.0)

        # MANUAL_CONTROL: x < 0 is the stick back, pitch up
        h1 = rec.alt_m()
        throttle = round(controls["throttle"] * 1000)
        rec.pump(5.0, every=lambda: conn.mav.manual_control_send(1, -300, 0, throttle, 0, 0))
        print(f"\npymavlink: MANUAL_CONTROL x=-300 for 5 s: climbed {rec.alt_m() - h1:.1f} m")
        assert rec.alt_m() > h1 + 15.0, (h1, rec.alt_m())
        assert any("controls from mavlink" in t for t in rec.texts)
        rec.pump(2.5)  # silence: the link is lost, the controls go to the safe setting
        assert any("mavlink controls lost" in t for t in rec.texts), rec.texts

        # reboot = reset to the initial condition
        conn.mav.command_long_send(
            1, 1, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0
        )
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        rec.pump(1.0)
        assert rec.last["GLOBAL_POSITION_INT"].time_boot_ms < 2000
        assert rec.alt_m() == pytest.approx(H_TRIM_M, abs=2.0)

        # RC override: channel 1 above 1500 is roll right; the heading increases
        yaw1 = rec.yaw_deg()
        rec.pump(
            6.0,
            every=lambda: conn.mav.rc_channels_override_send(1, 1, 1650, 0, 0, 0, 0, 0, 0, 0),
        )
        turned = (rec.yaw_deg() - yaw1 + 180.0) % 360.0 - 180.0
        print(f"pymavlink: RC override ch1=1650 for 6 s: heading {turned:+.1f} deg")
        assert turned > 10.0, turned
        assert math.degrees(rec.last["ATTITUDE"].roll) > 10.0
    finally:
        if conn is not None:
            conn.close()
        _, summary = sitl.stop()
    check_rx_invariant(summary["mavlink"]["rx"])
    loop = summary["loop"]
    assert loop["finite"] and loop["resets"] == 1 and loop["hook_errors"] == 0
    assert loop["controls"]["losses"] >= 1


def test_a_ground_station_pilot_releases_the_parking_brake_and_sets_it_again(sitl_process):
    """On the default runway, parked with the brake set: the pilot's take-off power over
    MANUAL_CONTROL releases the parking brake (said in a STATUSTEXT) and the airplane
    rolls; disarming sets it again and the airplane stops; arming releases it."""
    tcp = free_port()
    sitl = sitl_process(
        "--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
        "--no-view", "--no-zenoh",
    )  # fmt: skip
    conn = None
    try:
        wait_ready(sitl)
        conn = connect_tcp(tcp)
        rec = Recorder(conn)

        def arm(value):
            conn.mav.command_long_send(
                1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, value, 0, 0, 0, 0, 0, 0
            )

        rec.pump(1.0, every=lambda: conn.mav.manual_control_send(1, 0, 0, 40, 0, 0))
        rec.pump(3.0, every=lambda: conn.mav.manual_control_send(1, 0, 0, 40, 0, 0))
        assert rec.last["VFR_HUD"].groundspeed < 0.2  # idle power: still parked
        assert "parking brake" not in "".join(rec.texts)  # STATUSTEXT comes in 50-byte chunks
        rec.pump(6.0, every=lambda: conn.mav.manual_control_send(1, 0, 0, 1000, 0, 0))
        assert "parking brake released (take-off power)" in "".join(rec.texts), rec.texts
        rolling = rec.last["VFR_HUD"].groundspeed
        assert rolling > 6.0, rolling
        arm(0)
        rec.pump(10.0, every=lambda: conn.mav.manual_control_send(1, 0, 0, 0, 0, 0))
        assert rec.last["COMMAND_ACK"].result == mavlink.MAV_RESULT_ACCEPTED
        assert "parking brake set (disarmed)" in "".join(rec.texts), rec.texts
        assert rec.last["VFR_HUD"].groundspeed < 0.5, rec.last["VFR_HUD"].groundspeed
        arm(0.5)
        rec.pump(0.5)
        assert rec.last["COMMAND_ACK"].result == mavlink.MAV_RESULT_DENIED
        arm(1)
        rec.pump(4.0, every=lambda: conn.mav.manual_control_send(1, 0, 0, 1000, 0, 0))
        assert "parking brake released (armed)" in "".join(rec.texts), rec.texts
        assert rec.last["VFR_HUD"].groundspeed > 3.0
    finally:
        if conn is not None:
            conn.close()


def test_tlog_replays_with_every_message_sent_and_received(tmp_path, trimmed, sitl_process):
    path, controls = trimmed
    tcp = free_port()
    tlog = tmp_path / "run.tlog"
    sitl = sitl_process(
        "--scenario", path, *control_args(controls), "--tlog", tlog,
        "--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
    )  # fmt: skip
    conn = None
    wall0 = time.time()
    try:
        wait_ready(sitl)
        conn = connect_tcp(tcp)
        rec = Recorder(conn)
        m = conn.mav
        m.param_request_list_send(1, 1)
        for mid in (148, 300, 242, 49, 245, 2, 253):
            m.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mid, 0, 0, 0, 0, 0, 0)
        m.command_long_send(1, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0)
        for kind in (0, 1, 2):
            m.mission_request_list_send(1, 1, kind)
        m.timesync_send(0, 42)
        m.ping_send(7, 3, 0, 0)
        m.command_long_send(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30, 0, 0, 0, 0, 0, 0)
        m.file_transfer_protocol_send(0, 1, 1, [0, 0, 0, 4] + [0] * 247)
        rec.pump(3.0, every=lambda: m.manual_control_send(1, 0, 0, 300, 0, 0), period=0.1)
    finally:
        if conn is not None:
            conn.close()
        _, summary = sitl.stop()
    wall1 = time.time()
    tx = summary["mavlink"]["tx"]["by_type"]
    rx = summary["mavlink"]["rx"]["by_type"]
    rows = read_tlog(tlog)
    assert rows
    sent, received = {}, {}
    for t, msg in rows:
        assert wall0 - 1.0 <= t <= wall1 + 1.0
        kind = msg.get_type()
        sysid = msg.get_srcSystem()
        if kind == "UNKNOWN_300":  # PROTOCOL_VERSION, which pymavlink does not define
            kind, sysid = "PROTOCOL_VERSION", msg.get_msgbuf()[5]
        side = sent if sysid == 1 else received
        side[kind] = side.get(kind, 0) + 1
    assert sent == tx  # every frame sent is in the log, once
    assert received == rx  # and every frame accepted
    assert [t for t, _ in rows] == sorted(t for t, _ in rows)
    expected = (
        set(bm.DEFAULT_RATES_HZ)
        | set(bm.ON_REQUEST)
        | {
            "PARAM_VALUE",
            "COMMAND_ACK",
            "MISSION_COUNT",
            "TIMESYNC",
            "PING",
            "MESSAGE_INTERVAL",
            "STATUSTEXT",
            "FILE_TRANSFER_PROTOCOL",
        }
    )
    assert expected <= set(sent), expected - set(sent)
    assert sent["PARAM_VALUE"] >= len(PARAM_NAMES)
    assert {"MANUAL_CONTROL", "PARAM_REQUEST_LIST", "COMMAND_LONG"} <= set(received)


# --------------------------------------------------------------------- fuzzing
N_FUZZ_ITEMS = 100_000
FUZZ_RATE_PER_S = 4000.0
SYNC_EVERY = 2000


class Fuzzer:
    """Random and mutated MAVLink frames from a fixed seed, with what each should be.

    Items whose length field may be wrong (truncated, mutated, random bytes) go last in
    their datagram, so that they cannot swallow a well-formed item after them; the
    expected counts of well-formed items are then exact."""

    WEIGHTS = {
        "valid": 30,
        "bad_value": 5,
        "other_system": 5,
        "other_component": 3,
        "unknown_id": 5,
        "bad_crc": 10,
        "incompat_flags": 2,
        "bad_length": 3,
        "garbage": 10,
        "truncated": 10,
        "mutated": 15,
        "random": 2,
    }
    LAST = ("truncated", "mutated", "random")

    def __init__(self, seed=5):
        self.rng = random.Random(seed)
        self.mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        self.kinds = list(self.WEIGHTS)
        self.weights = [self.WEIGHTS[k] for k in self.kinds]
        self.expected = dict.fromkeys(self.kinds, 0)
        self.garbage_runs = 0  # garbage items not merged with a following non-frame byte

    def pack(self, msg, v1=False):
        frame = msg.pack(self.mav, force_mavlink1=v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    UNTARGETED = (0, 6, 9)  # HEARTBEAT, TIMESYNC, SYSTEM_TIME: no target_system field

    def valid_msg(self, target=1, component=1, targeted=False):
        r = self.rng
        i16 = lambda: r.randint(-32768, 32767)  # noqa: E731
        choice = r.randrange(10)
        while targeted and choice in self.UNTARGETED:
            choice = r.randrange(10)
        if choice == 0:
            return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
        if choice == 1:
            return mavlink.MAVLink_manual_control_message(target, i16(), i16(), i16(), i16(), 0)
        if choice == 2:
            ch = [r.choice((0, 65535, r.randint(0, 65535), r.randint(900, 2100))) for _ in range(8)]
            return mavlink.MAVLink_rc_channels_override_message(target, component, *ch)
        if choice == 3:
            return mavlink.MAVLink_param_request_read_message(
                target, component, b"", r.randint(0, 11)
            )
        if choice == 4:
            return mavlink.MAVLink_param_request_read_message(
                target, component, b"NO_SUCH_PARAM", -1
            )
        if choice == 5:
            return mavlink.MAVLink_command_long_message(
                target, component, r.randint(30000, 31000), 0, *(r.random() for _ in range(7))
            )
        if choice == 6:
            return mavlink.MAVLink_timesync_message(0, r.randint(0, 2**62))
        if choice == 7:
            return mavlink.MAVLink_mission_request_list_message(target, component, r.randint(0, 2))
        if choice == 8:
            return mavlink.MAVLink_request_data_stream_message(
                target, component, r.choice((0, 1, 2, 3, 6, 10, 11, 12)), r.randint(1, 20), 1
            )
        return mavlink.MAVLink_system_time_message(r.randint(0, 2**60), r.randint(0, 2**31))

    def bad_value_msg(self):
        r = self.rng
        value = r.choice((math.nan, math.inf, -math.inf, 1e30, -5.0))
        if r.random() < 0.7:
            name = r.choice((b"SIM_WIND_SPD", b"SIM_TURB_W20", b"SIM_SPEEDUP", b"SIM_CTRL_TMO"))
            return mavlink.MAVLink_param_set_message(1, 1, name, value, 9)
        return mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, math.nan, 1000.0, 0, 0, 0, 0, 0
        )

    def item(self, kind):
        r = self.rng
        v1 = r.random() < 0.2
        if kind == "valid":
            return self.pack(self.valid_msg(target=r.choice((0, 1))), v1)
        if kind == "bad_value":
            return self.pack(self.bad_value_msg(), v1)
        if kind == "other_system":
            return self.pack(self.valid_msg(target=r.randint(2, 255), targeted=True), v1)
        if kind == "other_component":
            msg = mavlink.MAVLink_param_request_read_message(1, r.randint(2, 255), b"", 0)
            return self.pack(msg, v1)
        if kind == "unknown_id":
            payload = bytes(r.randrange(256) for _ in range(r.randint(1, 40)))
            msgid = r.randint(60000, 2**24 - 1)  # beyond every id of the dialect
            head = struct.pack(
                "<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 250, 190, msgid & 0xFFFF, msgid >> 16
            )
            return head + payload + bytes(r.randrange(256) for _ in range(2))
        if kind in ("bad_crc", "incompat_flags", "truncated", "mutated"):
            frame = bytearray(self.pack(self.valid_msg(target=1), v1 and kind != "incompat_flags"))
            if kind == "bad_crc":
                frame[-1 - r.randrange(2)] ^= 1 + r.randrange(255)
            elif kind == "incompat_flags":
                frame[2] |= 1 << r.randint(1, 7)
            elif kind == "truncated":
                frame = frame[: r.randint(1, len(frame) - 1)]
            else:
                for _ in range(r.randint(1, 3)):
                    frame[r.randrange(len(frame))] ^= 1 + r.randrange(255)
            return bytes(frame)
        if kind == "bad_length":
            extra = bytes(r.randrange(256) for _ in range(r.randint(1, 30)))
            payload = bytes(9) + extra  # HEARTBEAT is 9 bytes
            head = bytes([0xFE, len(payload), 0, 250, 190, 0])
            crc = mavlink.x25crc(head[1:] + payload + bytes([50])).crc
            return head + payload + struct.pack("<H", crc)
        if kind == "garbage":
            return bytes(
                r.choice([b for b in range(256) if b not in (0xFD, 0xFE)])
                for _ in range(r.randint(1, 60))
            )
        return bytes(r.randrange(256) for _ in range(r.randint(1, 300)))  # random

    def datagrams(self, n_items):
        """List of (datagram bytes, [kinds]) holding n_items items in all."""
        out = []
        made = 0
        while made < n_items:
            size = min(self.rng.choice((1, 1, 1, 2, 3)), n_items - made)
            kinds = self.rng.choices(self.kinds, self.weights, k=size)
            kinds.sort(key=lambda k: k in self.LAST)  # length-unsafe items last
            while sum(k in self.LAST for k in kinds) > 1:
                kinds.remove(next(k for k in kinds if k in self.LAST))
            items = [self.item(k) for k in kinds]
            for j, k in enumerate(kinds):
                self.expected[k] += 1
                if k == "garbage" and (j + 1 == len(items) or items[j + 1][0] in (0xFD, 0xFE)):
                    self.garbage_runs += 1
            data = b"".join(items)
            made += len(kinds)
            out.append((data, kinds))
        return out


def test_fuzzed_frames_are_counted_and_never_break_the_simulation(trimmed, sitl_process):
    path, controls = trimmed
    udp = free_port(socket.SOCK_DGRAM)
    fuzz = Fuzzer()
    datagrams = fuzz.datagrams(N_FUZZ_ITEMS)
    n_items = sum(len(k) for _, k in datagrams)
    assert n_items == N_FUZZ_ITEMS
    sitl = sitl_process(
        "--scenario", path, *control_args(controls),
        "--gcs", "off", "--mavlink-tcp-listen", "off", "--mavlink-udp-listen", udp,
    )  # fmt: skip
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.1)
    target = ("127.0.0.1", udp)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    pings = 0

    def sync(seq):
        """A PING, and wait for its answer: the endpoint has read everything before it."""
        nonlocal pings
        ping = mavlink.MAVLink_ping_message(seq, seq & 0xFFFFFFFF, 0, 0)
        end = time.monotonic() + 30.0
        while time.monotonic() < end:
            sock.sendto(fuzz.pack(ping), target)
            pings += 1
            t_resend = time.monotonic() + 2.0
            while time.monotonic() < t_resend:
                try:
                    data = sock.recv(65535)
                except TimeoutError:
                    continue
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "PING" and msg.seq == seq & 0xFFFFFFFF:
                        return
        raise AssertionError(f"no PING reply for {seq}: the endpoint stopped answering")

    def drain():
        """Discard what the simulator sent us (telemetry to a UDP peer)."""
        sock.setblocking(False)
        try:
            while True:
                sock.recv(65535)
        except (BlockingIOError, InterruptedError):
            pass
        finally:
            sock.settimeout(0.1)

    try:
        wait_ready(sitl)
        sync(0)
        t0 = time.monotonic()
        sent_items = 0
        for index, (data, kinds) in enumerate(datagrams):
            sock.sendto(data, target)
            sent_items += len(kinds)
            if index % 50 == 49:  # pace
                ahead = sent_items / FUZZ_RATE_PER_S - (time.monotonic() - t0)
                if ahead > 0:
                    time.sleep(ahead)
                drain()
            if index % SYNC_EVERY == SYNC_EVERY - 1:
                sync(index + 1)
        sync(len(datagrams) + 1)
        # still alive and answering
        sock.sendto(
            fuzz.pack(
                mavlink.MAVLink_command_long_message(
                    1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
                )
            ),
            target,
        )
        got = None
        end = time.monotonic() + 10.0
        while got is None and time.monotonic() < end:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "AUTOPILOT_VERSION":
                    got = msg
        assert got is not None
    finally:
        sock.close()
        _, summary = sitl.stop()
    assert sitl.proc.returncode == 0, sitl.stderr()
    loop = summary["loop"]
    assert loop["finite"], "the state is not finite"
    assert loop["hook_errors"] == 0, sitl.stderr()
    mav = summary["mavlink"]
    assert mav["handler_errors"] == 0, sitl.stderr()
    rx = mav["rx"]
    check_rx_invariant(rx)
    assert rx["datagrams"] == len(datagrams) + pings + 1
    d, e = rx["dropped"], fuzz.expected
    print("\nfuzz: sent", json.dumps(e), "\nfuzz: counted", json.dumps(rx, indent=None))
    # exact for the well-formed items, at least for those a mutation can also produce
    assert d["other_system"] == e["other_system"]
    assert d["other_component"] == e["other_component"]
    assert d["incompat_flags"] >= e["incompat_flags"]
    assert d["bad_length"] >= e["bad_length"]
    assert d["bad_value"] >= e["bad_value"]
    assert d["unknown_id"] >= e["unknown_id"]
    assert d["bad_crc"] >= e["bad_crc"]
    assert d["truncated"] >= e["truncated"]
    assert d["garbage"] >= fuzz.garbage_runs
    valid = e["valid"] + pings + 1
    assert valid <= rx["accepted"] <= valid + 5  # a mutation may pass the CRC, rarely
    assert rx["received"] >= N_FUZZ_ITEMS


def test_highres_imu_magnetometer_is_the_wmm_field_at_the_vehicle(level):
    """HIGHRES_IMU's magnetometer is the World Magnetic Model's field where the airplane
    is, rotated into the body: its magnitude is the field's, its body components those of
    the field turned by the airplane's attitude."""
    sim, loop, bridge, frames_sent = level
    (_, out), *_ = sim.outputs()
    o = out[0]
    msg = bridge._m_highres_imu(0, o)
    n, e, d = SN.earth_field_ned(o[D.O_LAT_DEG], o[D.O_LON_DEG], o[D.O_H_MSL_M], 2025.5)
    c = frames.euler_to_dcm(*np.radians(o[D.O_ROLL_DEG : D.O_YAW_DEG + 1]))
    expected = frames.mat_t_vec(c, n, e, d)
    assert (msg.xmag, msg.ymag, msg.zmag) == pytest.approx(expected, abs=1e-6)
    assert math.hypot(n, e, d) == pytest.approx(0.52, abs=0.03)  # central Pennsylvania


def test_the_udp_listener_answers_only_valid_frames_and_caps_its_peers(sitl_process):
    """A datagram that holds no valid frame (garbage, a bad CRC) earns its sender no
    telemetry, so a spoofed source cannot turn the simulator into an amplifier; valid
    senders are served, at most MAX_UDP_PEERS of them."""
    udp = free_port(socket.SOCK_DGRAM)
    sitl_process(
        "--start", "air", "--gcs", "off", "--mavlink-tcp-listen", "off",
        "--mavlink-udp-listen", udp, "--no-view", "--no-zenoh",
    ).wait_for(r"sitl: mavlink ")  # fmt: skip
    target = ("127.0.0.1", udp)
    hb = gcs_frames(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    bad_crc = hb[:-1] + bytes([hb[-1] ^ 0xFF])

    def sockets(n):
        out = []
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            out.append(s)
        return out

    def heard(socks, seconds=2.0):
        """Which of ``socks`` received anything within ``seconds``."""
        got = set()
        end = time.monotonic() + seconds
        while time.monotonic() < end and len(got) < len(socks):
            for k, s in enumerate(socks):
                try:
                    if s.recv(65535):
                        got.add(k)
                except BlockingIOError:
                    pass
            time.sleep(0.02)
        return got

    quiet = sockets(2)
    quiet[0].sendto(b"\x00garbage\x01" * 20, target)
    quiet[1].sendto(bad_crc, target)
    peers = sockets(bm.MAX_UDP_PEERS + 2)
    for s in peers:
        s.sendto(hb, target)
    try:
        assert heard(quiet) == set()
        served = heard(peers, 5.0)
        assert len(served) == bm.MAX_UDP_PEERS, served
    finally:
        for s in quiet + peers:
            s.close()
