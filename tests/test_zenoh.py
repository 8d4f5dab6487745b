"""The Zenoh endpoint (bridge/zenoh_bridge.py) and its client (bridge/zenoh_client.py).

The simulators run as ``sitl run`` subprocesses (C172, --start air, real time,
--no-mavlink), each on its own loopback Zenoh port; the test process is the client, a
Zenoh session of its own. Every process started here is ended by the fixture.
"""

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import free_port, wait_until

from bridge import zenoh_bridge as zb
from bridge.zenoh_client import Client, RemoteError
from sitl.physics import controls as C
from sitl.physics import frames

ROOT = Path(__file__).resolve().parent.parent
START_TIMEOUT_S = 240.0  # a fresh machine compiles the physics first


def _run_options():
    """Options that keep a test's ``sitl run`` to itself (those this checkout has)."""
    from sitl.cli import build_parser

    _, unknown = build_parser().parse_known_args(["run", "--no-view"])
    return [] if unknown else ["--no-view"]


@pytest.fixture
def net(sitl_process):
    """start(name, *options) -> SitlProcess (ready), a ``sitl run`` with a Zenoh endpoint
    on its own port (``.port``, ``.endpoint``); client(endpoint) -> Client. All ended
    after (the simulators with SIGTERM)."""
    clients = []

    class Net:
        @staticmethod
        def start(name, *extra, wait=True, port=None):
            port = port or free_port()
            endpoint = f"tcp/127.0.0.1:{port}"
            sim = sitl_process(
                "--start", "air", "--no-mavlink", *_run_options(), "--sim-name", name,
                "--zenoh-listen", endpoint, *extra,
                name=name, stop_signal=signal.SIGTERM, stop_timeout=20.0,
            )  # fmt: skip
            sim.port, sim.endpoint = port, endpoint
            if wait:
                sim.wait_for("sitl: zenoh ", timeout=START_TIMEOUT_S)
            return sim

        @staticmethod
        def client(*endpoints, **kw):
            c = Client(list(endpoints), **kw)
            clients.append(c)
            return c

    yield Net
    for c in clients:
        c.close()


class Inbox:
    """Messages of a subscription, kept in order, with a condition to wait on."""

    def __init__(self):
        self.msgs = []
        self.cond = threading.Condition()
        self.hook = None

    def __call__(self, msg):
        with self.cond:
            self.msgs.append(msg)
            self.cond.notify_all()
        if self.hook is not None:
            self.hook(msg)

    def wait(self, predicate, timeout_s, what):
        t_end = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for m in self.msgs:
                    if predicate(m):
                        return m
                left = t_end - time.monotonic()
                if left <= 0:
                    last = self.msgs[-1] if self.msgs else "nothing received"
                    raise AssertionError(f"timed out waiting for {what}; last: {last}")
                self.cond.wait(left)

    def since(self, n):
        with self.cond:
            return list(self.msgs[n:])


def raw_put(client, key, payload, encoding=None):
    kw = {} if encoding is None else {"encoding": encoding}
    client.session.put(key, payload, **kw)


def raw_get_error(client, selector, payload=None, encoding=None):
    """The error text of a query that must fail."""
    kw = {}
    if payload is not None:
        kw = {"payload": payload, "encoding": encoding or zb.ENC_JSON}
    replies = list(client.session.get(selector, timeout=10, **kw))
    errors = [r.err for r in replies if r.err is not None]
    assert errors and not [r for r in replies if r.ok is not None], selector
    return zb._json_decode(errors[0].payload.to_bytes())["error"]


# ------------------------------------------------------------------ no network
def test_what_clients_choose_cannot_grow_without_bound():
    """The per-client seq memory keeps the most recently heard MAX_CLIENTS ids of a
    vehicle; more controls than MAX_INBOX before the loop takes them are dropped."""
    from sitl.runtime import scenario
    from sitl.runtime.loop import Loop
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default", start="air"))
    bridge = zb.ZenohBridge(sim, loop=Loop(sim), sim_name="bounds")
    for j in range(3 * zb.MAX_CLIENTS):
        bridge._take_controls(0, {}, 5, None, f"client{j}")
    assert len(bridge._last_seq) == zb.MAX_CLIENTS
    with pytest.raises(zb.BadInput, match="not above"):  # a recent one is remembered
        bridge._take_controls(0, {}, 5, None, f"client{3 * zb.MAX_CLIENTS - 1}")
    bridge._take_controls(0, {}, 5, None, "client0")  # forgotten long ago: taken again
    bridge._inbox.clear()
    for j in range(zb.MAX_INBOX):
        bridge._take_controls(0, {"pitch": 0.1}, j + 1, None, "flood")
    with pytest.raises(zb.BadInput) as e:
        bridge._take_controls(0, {"pitch": 0.1}, zb.MAX_INBOX + 1, None, "flood")
    assert e.value.reason == "overflow"
    bridge.poll_inbox_now()  # the loop takes them: room again
    bridge._take_controls(0, {"pitch": 0.1}, zb.MAX_INBOX + 2, None, "flood")


def test_codec_round_trips_and_refuses_bad_payloads():
    values = {"pitch": 0.25, "throttle": 0.8, "magnetos": 3.0}
    for enc in ("json", "binary"):
        payload, encoding = zb.encode_cmd_controls(values, 7, 123.5, encoding=enc)
        got, seq, t, _ = zb.decode_cmd_controls(payload, encoding)
        assert (got, seq, t) == (values, 7, 123.5)
    # binary without an encoding (zenoh/bytes) is recognised by its magic
    payload, _ = zb.encode_cmd_controls(values, 1, None, encoding="binary")
    assert zb.decode_cmd_controls(payload, zenoh.Encoding.ZENOH_BYTES)[1] == 1
    bad = [
        (b"{not json", None, "malformed"),
        (b'{"seq": 1, "controls": {}}', zb.ENC_JSON, "schema"),
        (b'{"schema": 2, "seq": 1, "controls": {}}', zb.ENC_JSON, "schema"),
        (b'{"schema": 1, "seq": 1, "controls": {"warp": 1}}', zb.ENC_JSON, "unknown_control"),
        (b'{"schema": 1, "seq": 1, "controls": {"pitch": 3}}', zb.ENC_JSON, "out_of_range"),
        (b'{"schema": 1, "seq": 1, "controls": {"pitch": "up"}}', zb.ENC_JSON, "bad_value"),
        (b'{"schema": 1, "seq": -1, "controls": {}}', zb.ENC_JSON, "malformed"),
        (b'{"schema": 1, "seq": 9223372036854775808, "controls": {}}', zb.ENC_JSON, "malformed"),
        (b'{"schema": 1, "seq": 1, "time": 1e300, "controls": {}}', zb.ENC_JSON, "out_of_range"),
        (b'{"schema": 1, "seq": 1, "time": -5, "controls": {}}', zb.ENC_JSON, "out_of_range"),
        (payload[:-3], zb.ENC_BINARY, "malformed"),
        (b"{}", "image/png", "encoding"),
        (b"{}", "application/json;sitl/9", "schema"),
    ]
    nan, _ = zb.encode_cmd_controls({"pitch": 0.0}, 1, None, encoding="binary")
    nan = bytearray(nan)
    nan[-8 * C.NU : -8 * C.NU + 8] = np.array([math.nan]).tobytes()  # pitch = NaN
    bad.append((bytes(nan), zb.ENC_BINARY, "bad_value"))
    long_id = b'{"schema": 1, "seq": 1, "controls": {}, "client": "' + b"x" * 65 + b'"}'
    bad.append((long_id, zb.ENC_JSON, "bad_value"))
    far, _ = zb.encode_cmd_controls({"pitch": 0.0}, 1, 1e300, encoding="binary")
    bad.append((far, zb.ENC_BINARY, "out_of_range"))
    for data, encoding, reason in bad:
        with pytest.raises(zb.BadInput) as e:
            zb.decode_cmd_controls(data, encoding)
        assert e.value.reason == reason, (data, str(e.value))
    # quaternions from the published Euler angles agree with sitl.physics.frames
    out = np.zeros((1, len(zb.D.OUTPUT_COLUMNS)))
    out[0, zb.D.O_ROLL_DEG : zb.D.O_YAW_DEG + 1] = (10.0, -20.0, 250.0)
    q = zb._quaternions(out)[0]
    assert np.allclose(q, frames.euler_to_quat(*np.radians((10.0, -20.0, 250.0))))


# ------------------------------------------------------------------- one simulator
def test_controls_reach_the_airplane_within_two_frames(net):
    sim = net.start("ctl")
    c = net.client(sim.endpoint)
    assert c.vehicles() == [("ctl", "c172")]
    states, controls = Inbox(), Inbox()
    c.subscribe("ctl", "c172", "state", states)
    c.subscribe("ctl", "c172", "controls", controls)
    states.wait(lambda m: m["frame"] > 20, 30, "steady states")
    sent = {}

    def on_state(msg):  # put at once, from the subscriber, on the first state after arming
        if "frame" not in sent:
            sent["frame"] = msg["frame"]
            sent["q"] = msg["q_radps"]
            sent["elevator"] = msg["elevator_deg"]
            sent["seq"] = c.send_controls("ctl", "c172", {"pitch": 1.0, "throttle": 1.0})

    states.hook = on_state
    n0 = len(states.msgs)
    first = states.wait(
        lambda m: (
            "frame" in sent
            and m["frame"] > sent["frame"]
            and abs(m["elevator_deg"] - sent["elevator"]) > 1.0
            and m["q_radps"] > sent["q"] + 0.01
        ),
        10,
        "the airplane's response",
    )
    # within two frames as the client sees them: the first or second state published
    # after the one it answered (states go out at 50 Hz of the loop's 60 Hz frames, so
    # a loop frame between them may not be published)
    after = [m for m in states.since(n0) if m["frame"] > sent["frame"]]
    assert any(m is first for m in after[:2]), (sent["frame"], [m["frame"] for m in after[:3]])
    assert first["frame"] - sent["frame"] <= 3, (first["frame"], sent["frame"])
    ack = controls.wait(lambda m: m["seq"] == sent["seq"], 5, "the controls to show the seq")
    assert ack["source"] == "zenoh" and ack["controls"]["pitch"] == 1.0
    assert ack["applied_step"] >= 0 and ack["applied_wall_s"] > 0
    # keep control for a while: the nose comes up
    for _ in range(10):
        c.send_controls("ctl", "c172", {"pitch": 1.0, "throttle": 1.0})
        time.sleep(0.05)
    last = states.msgs[-1]
    assert last["pitch_deg"] > first["pitch_deg"] + 1.0


def test_info_params_and_bad_queries(net):
    sim = net.start("par")
    c = net.client(sim.endpoint)
    info = c.info("par", "c172")
    assert info["schema_version"] == zb.SCHEMA_VERSION and info["vehicle"] == "c172"
    assert info["fields"]["state"] == list(zb.STATE_FIELDS)
    assert info["units"]["h_msl_m"] == "m" and info["units"]["airspeed_mps"] == "m/s"
    assert info["units"]["q_radps"] == "rad/s" and info["controls"]["pitch"] == [-1.0, 1.0]
    assert info["keys"]["state"] == "sitl/par/c172/state"
    params = c.params("par", "c172")["params"]
    assert params["SIM_WIND_SPD"]["value"] == pytest.approx(2.5)
    assert params["SIM_DT"]["writable"] is False
    reply = c.params("par", "c172", set={"SIM_WIND_SPD": 7.0, "SIM_WIND_DIR": 270.0})
    assert reply["set"] == {"SIM_WIND_SPD": 7.0, "SIM_WIND_DIR": 270.0}
    assert c.params("par", "c172", get=["SIM_WIND_SPD"])["params"]["SIM_WIND_SPD"]["value"] == 7.0
    # selector form, as from a shell tool
    ((_, by_selector),) = c.get("sitl/par/c172/params", {"SIM_WIND_UP": 1.5})
    assert by_selector["set"] == {"SIM_WIND_UP": 1.5}
    states = Inbox()
    c.subscribe("par", "c172", "state", states)
    m = states.wait(lambda m: abs(m["wind_e_mps"] - 7.0) < 0.01, 10, "the new wind in the state")
    assert abs(m["wind_n_mps"]) < 0.01 and m["wind_d_mps"] == pytest.approx(-1.5)
    errors = {
        "sitl/par/c172/params?SIM_DT=1": "read-only",
        "sitl/par/c172/params?SIM_WIND_SPD=1000": "outside",
        "sitl/par/c172/params?SIM_NOPE": "SIM_NOPE",
        "sitl/par/nosuch/info": "nosuch",
        "sitl/par/nosuch/params": "nosuch",
        "sitl/par/c172/cmd/warp": "warp",
        "sitl/par/c172/cmd/fail?failure=gear": "gear",
        "sitl/par/c172/cmd/fail?failure=surface;surface=canard": "canard",
        "sitl/par/c172/cmd/fail?failure=sensor;sensor=lidar": "lidar",
        "sitl/par/c172/cmd/step?n=-4": "outside",
        "sitl/par/c172/cmd/step?n=inf": "not an integer",
        "sitl/par/c172/cmd/step?n=nan": "not an integer",
    }
    for selector, word in errors.items():
        assert word in raw_get_error(c, selector), selector
    wrong = raw_get_error(c, "sitl/par/c172/params", b'{"schema": 2, "get": ["SIM_DT"]}')
    assert "schema version 2" in wrong
    assert "not valid JSON" in raw_get_error(c, "sitl/par/c172/params", b"{oops")
    deep = b'{"a":' * 5000 + b"1" + b"}" * 5000
    assert "not valid JSON" in raw_get_error(c, "sitl/par/c172/params", deep)  # too deep
    nan = raw_get_error(
        c, "sitl/par/c172/cmd/controls", b'{"schema":1,"seq":1,"controls":{"roll":NaN}}'
    )
    assert "JSON" in nan  # NaN is not JSON: malformed, named
    rng = raw_get_error(
        c, "sitl/par/c172/cmd/controls", b'{"schema":1,"seq":1,"controls":{"roll":2}}'
    )
    assert "roll" in rng and "outside" in rng
    with pytest.raises(RemoteError, match="wind speed_mps = -3"):
        c.command("par", "c172", "wind", speed_mps=-3)
    wind = c.command("par", "c172", "wind", speed_mps=4.0, from_deg=180.0, up_mps=0.0)["wind"]
    assert wind == {"speed_mps": 4.0, "from_deg": 180.0, "up_mps": 0.0}
    assert states.wait(lambda m: abs(m["wind_n_mps"] - 4.0) < 0.01, 10, "wind from the south")
    assert sim.proc.poll() is None
    _, summary = sim.stop()
    counted = summary["zenoh"]["commands"]
    assert "warp" not in counted and counted["wind"] == 2 and counted["step"] == 3, counted


def test_reset_pause_step(net):
    sim = net.start("rps")
    c = net.client(sim.endpoint)
    states = Inbox()
    c.subscribe("rps", "c172", "state", states)
    first = states.wait(lambda m: m["t_s"] > 0.5, 30, "the simulation to run")
    h0 = states.msgs[0]["h_msl_m"]
    paused = c.command("rps", "c172", "pause")
    assert paused["paused"] is True
    n = len(states.msgs)
    time.sleep(0.5)
    held = states.since(n)
    assert len(held) >= 5  # still published while paused, at the same time
    assert {m["t_s"] for m in held} == {paused["t_s"]}
    dt = c.info("rps", "c172")["dt_s"]
    stepped = c.command("rps", "c172", "step", n=12)
    assert stepped["t_s"] == pytest.approx(paused["t_s"] + 12 * dt)
    assert stepped["step"] == paused["step"] + 12 and stepped["paused"] is True
    states.wait(lambda m: m["step"] == stepped["step"], 5, "the stepped state")
    status = Inbox()
    c.subscribe("rps", "c172", "status", status)
    assert status.wait(lambda m: True, 5, "a status")["mode"] == "paused"
    resumed = c.command("rps", "c172", "resume")
    assert resumed["paused"] is False
    states.wait(lambda m: m["t_s"] > stepped["t_s"] + 0.3, 10, "time to go on")
    # fly away from the start, then reset
    for _ in range(20):
        c.send_controls("rps", "c172", {"pitch": 1.0, "throttle": 1.0})
        time.sleep(0.05)
    assert states.msgs[-1]["h_msl_m"] > h0 + 1.0
    reset = c.command("rps", "c172", "reset")
    assert reset["t_s"] == 0.0 and reset["step"] == 0
    n = len(states.msgs)
    back = states.wait(lambda m: states.msgs.index(m) >= n, 5, "a state after the reset")
    assert back["t_s"] < 0.5 and back["h_msl_m"] == pytest.approx(h0, abs=0.5)
    assert first["t_s"] > 0.5 and sim.proc.poll() is None


def test_bad_publications_are_dropped_and_counted(net):
    sim = net.start("bad", "--zenoh-encoding", "binary")
    c = net.client(sim.endpoint)
    key = "sitl/bad/c172/cmd/controls"
    good_bin, enc_bin = zb.encode_cmd_controls({"throttle": 0.7}, 5, None, encoding="binary")
    nan = bytearray(zb.encode_cmd_controls({"pitch": 0.0}, 3, None, encoding="binary")[0])
    nan[-8 * C.NU : -8 * C.NU + 8] = np.array([math.nan]).tobytes()
    sends = [
        (b"\x00\x01garbage", zb.ENC_BINARY),  # malformed
        (b"{", zb.ENC_JSON),  # malformed
        (b'{"schema": 99, "seq": 1, "controls": {"pitch": 0}}', zb.ENC_JSON),  # schema
        (b'{"schema": 1, "seq": 1, "controls": {"elevon": 0}}', zb.ENC_JSON),  # unknown_control
        (b'{"schema": 1, "seq": 2, "controls": {"throttle": 1e9}}', zb.ENC_JSON),  # out_of_range
        (bytes(nan), zb.ENC_BINARY),  # bad_value
        (b"{}", "image/png"),  # encoding
    ]
    for payload, enc in sends:
        raw_put(c, key, payload, enc)
    raw_put(c, "sitl/bad/nosuch/cmd/controls", good_bin, enc_bin)  # unknown_vehicle
    raw_put(c, key, good_bin, enc_bin)  # accepted (seq 5)
    raw_put(c, key, zb.encode_cmd_controls({"throttle": 0.6}, 4)[0], zb.ENC_JSON)  # stale
    want = {
        "malformed": 2,
        "schema": 1,
        "unknown_control": 1,
        "out_of_range": 1,
        "bad_value": 1,
        "encoding": 1,
        "unknown_vehicle": 1,
        "stale": 1,
    }
    status = Inbox()
    c.subscribe("bad", "c172", "status", status)
    m = status.wait(lambda m: m["rx"]["dropped"] == want, 10, f"the drop counters {want}")
    assert m["rx"]["received"] == 10 and m["rx"]["accepted"] == 1
    assert m["rx"]["last_error"]
    # binary state still decodes, the simulator is alive and flew the accepted throttle
    controls = Inbox()
    c.subscribe("bad", "c172", "controls", controls)
    got = controls.wait(lambda m: m["seq"] == 5, 5, "the accepted command")
    assert got["controls"]["throttle"] == pytest.approx(0.7)
    states = Inbox()
    c.subscribe("bad", "c172", "state", states)
    t = states.wait(lambda m: True, 5, "a binary state")["t_s"]
    states.wait(lambda m: m["t_s"] > t + 0.2, 5, "time to go on")
    assert sim.proc.poll() is None


def test_failures_engine_surface_sensor(net):
    sim = net.start("fail", "--zenoh-rate", "sensors=20", "--zenoh-rate", "controls=20")
    c = net.client(sim.endpoint)
    states, controls, imu, gps = Inbox(), Inbox(), Inbox(), Inbox()
    c.subscribe("fail", "c172", "state", states)
    c.subscribe("fail", "c172", "controls", controls)
    c.subscribe("fail", "c172", "sensors/imu", imu)
    c.subscribe("fail", "c172", "sensors/gps", gps)
    gps.wait(lambda m: True, 10, "a GPS fix")
    imu.wait(lambda m: True, 10, "an IMU sample")
    rpm0 = states.wait(lambda m: True, 5, "a state")["rpm"]
    c.command("fail", "c172", "fail", failure="engine")
    for _ in range(40):  # the pilot asks for full power and both magnetos: no use
        c.send_controls("fail", "c172", {"throttle": 1.0, "magnetos": 3.0})
        time.sleep(0.05)
    m = controls.msgs[-1]
    assert m["controls"]["magnetos"] == 0.0 and "engine out" in m["failures"]
    assert m["controls"]["throttle"] == 1.0 and m["source"] == "zenoh"
    assert states.msgs[-1]["shaft_power_w"] <= 0.0 and states.msgs[-1]["rpm"] < rpm0
    stuck = c.command("fail", "c172", "fail", failure="surface", surface="elevator")
    assert any("elevator stuck" in f for f in stuck["failures"]["c172"])
    e0 = states.msgs[-1]["elevator_deg"]
    for _ in range(10):
        c.send_controls("fail", "c172", {"pitch": -1.0})
        time.sleep(0.05)
    assert states.msgs[-1]["elevator_deg"] == pytest.approx(e0, abs=1e-9)
    assert controls.msgs[-1]["controls"]["pitch"] != -1.0
    c.command("fail", "c172", "fail", failure="sensor", sensor="gps", mode="dead")
    c.command("fail", "c172", "fail", failure="sensor", sensor="imu", mode="frozen")
    time.sleep(0.3)
    n_gps, n_imu = len(gps.msgs), len(imu.msgs)
    time.sleep(1.0)
    assert len(gps.msgs) == n_gps  # dead: silent
    frozen = imu.since(n_imu)
    assert len(frozen) >= 10 and len({m["az_mps2"] for m in frozen}) == 1
    assert frozen[-1]["t_s"] > frozen[0]["t_s"]  # still sent, the same reading
    cleared = c.command("fail", "c172", "clear")
    assert cleared["failures"] == {"c172": []}
    gps.wait(lambda m: gps.msgs.index(m) >= n_gps, 5, "the GPS back")
    for _ in range(10):
        c.send_controls("fail", "c172", {"pitch": -1.0})
        time.sleep(0.05)
    assert states.msgs[-1]["elevator_deg"] != pytest.approx(e0, abs=0.1)
    assert controls.msgs[-1]["controls"]["magnetos"] == 3.0


def test_liveliness_token_appears_and_vanishes_when_killed(net, tmp_path):
    # The test's session is the network's first node: it sees the simulator come.
    port = free_port()
    c = net.client(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    seen = Inbox()
    c.on_vehicles(lambda s, v, alive: seen((s, v, alive)))
    sim = net.start("live", "--zenoh-connect", f"tcp/127.0.0.1:{port}", wait=False)
    seen.wait(lambda m: m == ("live", "c172", True), START_TIMEOUT_S, "the token to appear")
    assert ("live", "c172") in c.vehicles()
    t_kill = time.monotonic()
    sim.proc.send_signal(signal.SIGKILL)
    sim.proc.wait(10)
    lease_s = 10.0  # Zenoh's default transport lease
    seen.wait(lambda m: m == ("live", "c172", False), lease_s + 2.0, "the token to vanish")
    assert time.monotonic() - t_kill < lease_s + 2.0
    assert ("live", "c172") not in c.vehicles()


# ---------------------------------------------------------------- many vehicles
def test_two_simulators_ten_vehicles_one_subscriber(net):
    a = net.start("simA", "--scenario", "c172_five")
    b = net.start("simB", "--scenario", "c172_five", "--zenoh-connect", a.endpoint)
    c = net.client(a.endpoint)  # one client, connected to the first simulator only
    keys = set()
    lock = threading.Lock()

    def on_state(msg):
        with lock:
            keys.add((msg["sim"], msg["vehicle"]))

    c.subscribe("*", "*", "state", on_state)
    want = {(s, f"c172_{i}") for s in ("simA", "simB") for i in range(1, 6)}
    wait_until(lambda: keys >= want, 30, f"states of {sorted(want)}", period_s=0.02)
    assert keys == want and len(keys) == 10
    assert set(c.vehicles()) == want
    assert a.proc.poll() is None and b.proc.poll() is None


# ----------------------------------------------------------------------- docker
def test_compose_file_validates():
    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("docker-compose is missing (make test installs Debian's package)")
        pytest.skip("docker-compose not installed (make test installs it)")
    compose = ROOT / "docker" / "compose.yaml"
    env = {**os.environ, "AUTOPILOT_IMAGE": "example/autopilot:latest"}
    for profile in ([], ["--profile", "autopilot"]):
        proc = subprocess.run(
            [exe, "-f", str(compose), *profile, "config"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        for service in ("zenoh", "sim1", "sim2", "view"):
            assert f"{service}:" in proc.stdout
    assert "eclipse/zenoh" in proc.stdout and "example/autopilot:latest" in proc.stdout
    # locked: every Zenoh link is TLS, every service has the secrets, none plain tcp
    assert proc.stdout.count("tls/zenoh:7447") == 4 and "tcp/zenoh" not in proc.stdout
    assert "tls/0.0.0.0:7447" in proc.stdout and "/secrets/zenoh.json5" in proc.stdout


def test_failing_sensor_models_publish_nothing_in_their_place_and_are_reported():
    """When the sensor models raise, no sensor sample goes out (not the truth in their
    place, silently); the state still does, and the loop reports the failure."""
    from sitl.runtime import scenario
    from sitl.runtime.loop import SEV_ERROR, Loop
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default", start="air"))
    loop = Loop(sim, speedup=4.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zb.make_config(listen=[endpoint])
    bridge = zb.ZenohBridge(sim, loop=loop, sim_name="sensorfail", config=conf)
    bridge.open()
    loop.outputs.append(bridge)
    events = []
    loop.events.append(lambda text, sev, k: events.append((text, sev)))
    client = zenoh.open(zb.make_config(listen=[], connect=[endpoint]))
    imu, state = Inbox(), Inbox()
    subs = [
        client.declare_subscriber(bridge.key(0, "sensors/imu"), imu),
        client.declare_subscriber(bridge.key(0, "state"), state),
    ]
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    try:
        imu.wait(lambda m: True, 30.0, "an IMU sample")

        def broken():
            raise FloatingPointError("sensor model")

        bridge._sensors.sensors.sample = broken
        wait_until(lambda: loop.stats()["failing_hooks"], 10.0, "the failure reported")
        time.sleep(0.5)  # what was on its way arrives
        n_imu, n_state = len(imu.msgs), len(state.msgs)
        wait_until(lambda: len(state.msgs) > n_state + 5, 20.0, "more state samples")
        assert len(imu.msgs) == n_imu
        assert any(sev == SEV_ERROR and "ZenohBridge.on_frame" in t for t, sev in events)
    finally:
        loop.stop()
        thread.join(10.0)
        for s in subs:
            s.undeclare()
        client.close()
        bridge.close()


def test_a_listener_other_machines_reach_needs_a_lock(sitl, sitl_process, tmp_path):
    """tcp on every interface is refused (before anything is bound) unless --insecure;
    the TLS and user/password setup docker/make_secrets.sh makes is taken, and only a
    client with the CA and the credentials it made gets in."""
    open_port = free_port()
    proc = sitl(
        "run", "--no-view", "--no-mavlink", "--duration", "1", "--zenoh-listen",
        f"tcp/0.0.0.0:{open_port}", check=False, timeout=240,
    )  # fmt: skip
    assert proc.returncode != 0
    assert f"tcp/0.0.0.0:{open_port}" in proc.stderr and "--insecure" in proc.stderr
    assert "Traceback" not in proc.stderr

    secrets = tmp_path / "secrets"
    subprocess.run(
        [ROOT / "docker" / "make_secrets.sh", secrets, secrets], check=True, capture_output=True
    )
    config = secrets / "zenoh-host.json5"
    port = free_port()
    sim = sitl_process(
        "--start", "air", "--no-mavlink", *_run_options(), "--sim-name", "locked",
        "--zenoh-listen", f"tls/127.0.0.1:{port}", "--zenoh-config", config,
        name="locked", stop_signal=signal.SIGTERM, stop_timeout=20.0,
    )  # fmt: skip
    sim.wait_for("sitl: zenoh ", timeout=START_TIMEOUT_S)
    with Client([f"tls/localhost:{port}"], config_file=str(config)) as c:
        assert c.vehicles("locked") == [("locked", "c172")]
    # without the credentials (the CA only), or plain tcp: no session with the simulator
    without = secrets / "ca-only.json5"
    without.write_text(
        f'{{transport: {{link: {{tls: {{root_ca_certificate: "{secrets / "ca.pem"}"}}}}}}}}'
    )
    with pytest.raises(RemoteError, match="Unable to connect"):
        Client([f"tls/localhost:{port}"], config_file=str(without))
    with pytest.raises(RemoteError, match="Unable to connect"):
        Client([f"tcp/127.0.0.1:{port}"])


def test_which_listeners_count_as_exposed():
    dictionary = [("transport/auth/usrpwd/dictionary_file", '"/etc/sitl/users.txt"')]
    cases = {
        ("tcp/127.0.0.1:7447",): [],
        ("tcp/[::1]:7447", "udp/localhost:7447#iface=lo"): [],
        ("unixsock-stream//tmp/sitl.sock",): [],
        ("tls/0.0.0.0:7447", "quic/[::]:7447"): [],
        ("tcp/0.0.0.0:7447", "tcp/127.0.0.1:7448"): ["tcp/0.0.0.0:7447"],
        ("tcp/[::]:7447",): ["tcp/[::]:7447"],
        ("ws/sim.example.org:8000",): ["ws/sim.example.org:8000"],  # a name: anything
    }
    for listen, exposed in cases.items():
        assert zb.exposed_listeners(zb.make_config(listen=list(listen))) == exposed, listen
        conf = zb.make_config(listen=list(listen), options=dictionary)
        assert zb.exposed_listeners(conf) == [], listen  # user/password locks them all
    per_mode = [("listen/endpoints", '{router: ["tcp/0.0.0.0:1"], peer: ["tcp/127.0.0.1:2"]}')]
    assert zb.exposed_listeners(zb.make_config(options=per_mode)) == ["tcp/0.0.0.0:1"]


@pytest.mark.parametrize("text", ["SIM_WIND_SPD=nan", "SIM_WIND_SPD=inf", "SIM_WIND_SPD=-inf"])
def test_the_remote_refuses_a_value_that_is_not_finite_before_sending_it(text):
    from bridge.zenoh_client import _pairs

    with pytest.raises(RemoteError, match=re.escape(f"{text!r}: {text.split('=')[1]!r}")):
        _pairs([text], "params")
    assert _pairs(["SIM_WIND_SPD=5"], "params") == {"SIM_WIND_SPD": 5}


def test_remote_watch_into_a_pipe_that_closes_stops_quietly(net):
    """``sitl remote watch ... | head``: when the reader goes the watcher ends, without a
    traceback per sample."""
    sim = net.start("pipe")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.cli", "remote", "--connect", sim.endpoint, "watch", "c172"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stdout.read(200)  # a few samples, then the reader goes away
        proc.stdout.close()
        rc = proc.wait(30)
        err = proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0 and "Traceback" not in err and "BrokenPipe" not in err, err


@pytest.mark.parametrize("words", [["step", "nan"], ["wind", "5", "inf"]])
def test_the_remote_refuses_a_command_number_that_is_not_finite(words):
    from bridge.zenoh_client import _command_args

    with pytest.raises(RemoteError, match="is not a finite number"):
        _command_args(words[0], words[1:])
