"""Fuzz targets: one per input sitl takes from outside (run by ``tests/fuzz/run.py``).

Each target is a factory returning ``one(data) -> {outcome: count}``, ``data`` the
fuzzer's bytes. An outcome is ``accepted`` or ``dropped:<reason>`` (the reason the
simulator itself counts, or the error class a file loader raised). ``one`` raises
:class:`Crash` when the simulator misbehaved: an exception escaped, a handler failed
internally, an error did not name its file, or a vehicle's state stopped being finite
(``NaN``). ``seeds()`` gives each target's starting inputs (valid ones: the fuzzer
mutates them).

The wire targets drive the real bridge objects of a simulation in flight, without
sockets (PX4's link through a socketpair); the file targets write the input to a file
and load it as ``sitl`` would.
"""

import argparse
import contextlib
import io
import socket
import struct
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TARGETS = {}
SEEDS = {}


class Crash(Exception):
    """The simulator misbehaved on this input (see the module docstring)."""


class NanState(Crash):
    """A vehicle's state or controls stopped being finite."""


def target(name):
    def register(factory):
        TARGETS[name] = factory
        return factory

    return register


def seeds(name):
    """{file name: bytes}: the starting inputs of target ``name``."""
    return SEEDS[name]()


def _finite(sim):
    for f in sim.fleets:
        if not (np.isfinite(f.x).all() and np.isfinite(f.u).all()):
            raise NanState("the state is not finite (NaN)")


def _flying():
    from sitl.runtime import scenario
    from sitl.runtime.loop import Loop
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default", start="air"))
    loop = Loop(sim, lockstep=True)
    return sim, loop


def _framed(data, sysid, compid, names):
    """Inputs whose first byte is odd are framed: byte 1 picks a message of ``names``,
    the rest is its payload, and the frame gets a valid CRC (the fuzzer reaches the
    handlers, not only the CRC check). Others go out as they are."""
    from pymavlink.dialects.v20 import common as mavlink

    from bridge import mavlink_wire as wire

    if len(data) < 2 or not data[0] & 1:
        return data
    msg = getattr(mavlink, f"MAVLink_{names[data[1] % len(names)]}_message")
    size = msg.unpacker.size
    payload = data[2 : 2 + size]
    return wire.Framer(sysid, compid).frame(msg.id, payload)


def _deltas(before, after):
    return {k: after[k] - before.get(k, 0) for k in after if after[k] != before.get(k, 0)}


# --------------------------------------------------------------------------- MAVLink
def _gcs_frames():
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = {
        "heartbeat": mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        "manual_control": mavlink.MAVLink_manual_control_message(1, 100, -200, 600, 50, 0),
        "rc_override": mavlink.MAVLink_rc_channels_override_message(
            1, 1, 1500, 1400, 1700, 1500, 0, 0, 0, 0
        ),
        "param_set": mavlink.MAVLink_param_set_message(1, 1, b"SIM_WIND_SPD", 5.0, 9),
        "param_read": mavlink.MAVLink_param_request_read_message(1, 1, b"SIM_DT", -1),
        "param_list": mavlink.MAVLink_param_request_list_message(1, 1),
        "command_long": mavlink.MAVLink_command_long_message(1, 1, 252, 0, 1, 0, 0, 0, 0, 0, 0),
        "mission_count": mavlink.MAVLink_mission_count_message(1, 1, 2, 0),
        "request_stream": mavlink.MAVLink_request_data_stream_message(1, 1, 0, 10, 1),
    }
    out = {name: msg.pack(mav) for name, msg in msgs.items()}
    out["mavlink1_heartbeat"] = msgs["heartbeat"].pack(mav, force_mavlink1=True)
    out["several"] = out["heartbeat"] + out["manual_control"] + out["param_set"]
    for k, name in enumerate(GCS_MESSAGES):  # framed by the target
        payload = msgs[name].pack(mav)[10:-2] if name in msgs else b"\0" * 8
        out[f"framed_{name}"] = bytes([1, k]) + payload
    return out


GCS_MESSAGES = (
    "heartbeat",
    "param_request_list",
    "param_request_read",
    "param_set",
    "request_data_stream",
    "mission_request_list",
    "mission_request_int",
    "mission_count",
    "mission_clear_all",
    "timesync",
    "ping",
    "file_transfer_protocol",
    "manual_control",
    "rc_channels_override",
    "command_long",
    "command_int",
    "set_mode",
)
"""The messages a framed input of the ground-station target may be (those it acts on)."""


SEEDS["mavlink_gcs"] = _gcs_frames


@target("mavlink_gcs")
def mavlink_gcs():
    """One UDP datagram to the ground-station endpoint, then one frame of the loop."""
    from bridge import mavlink as bm

    sim, loop = _flying()
    bridge = bm.MavlinkBridge(sim, loop=loop, gcs=(), udp_listen=None, tcp_listen=None)
    loop.inputs.append(bridge)
    loop.outputs.append(bridge)

    def one(data):
        rx = bridge.rx
        before = {"accepted": rx.accepted, **{f"dropped:{k}": v for k, v in rx.dropped.items()}}
        errors = bridge.handler_errors
        bridge._datagram(_framed(data, 255, 190, GCS_MESSAGES), "fuzz")
        loop.advance(1)
        if bridge.handler_errors != errors:
            raise Crash("a message handler failed")
        _finite(sim)
        after = {"accepted": rx.accepted, **{f"dropped:{k}": v for k, v in rx.dropped.items()}}
        return _deltas(before, after)

    return one


# ------------------------------------------------------------------------------ PX4
def _px4_frames():
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    c = [0.0] * 16
    c[4] = 0.7
    act = mavlink.MAVLink_hil_actuator_controls_message(1_000_000, c, 129, 1)
    cmd = mavlink.MAVLink_command_long_message(0, 0, 511, 0, 115, 20000, 0, 0, 0, 0, 0)
    heartbeat = mavlink.MAVLink_heartbeat_message(1, 12, 0, 0, 0, 3)
    return {
        "actuators": act.pack(mav),
        "message_interval": cmd.pack(mav),
        "heartbeat_and_actuators": heartbeat.pack(mav) + act.pack(mav),
        "framed_actuators": bytes([1, 0]) + act.pack(mav)[10:-2],
        "framed_command": bytes([1, 1]) + cmd.pack(mav)[10:-2],
    }


PX4_MESSAGES = ("hil_actuator_controls", "command_long", "heartbeat")


SEEDS["px4_link"] = _px4_frames


@target("px4_link")
def px4_link():
    """Bytes on PX4's TCP link (a socketpair), then a lockstep step when they asked."""
    from bridge import px4 as PX
    from bridge.autopilot import set_physics_step

    sim, loop = _flying()
    set_physics_step(sim, loop, PX.STEP_S)
    bridge = PX.PX4Bridge(sim, loop, base_port=0, log=lambda text: None)
    inst = bridge.instances[0]
    ours, theirs = socket.socketpair()
    ours.setblocking(False)
    theirs.setblocking(False)
    inst.conn, inst.state = ours, PX.BOOTING
    bridge.sensors.sample()

    def one(data):
        if not data:
            return {}
        before = {"received": bridge.counters["received"]}
        before |= {f"dropped:{k}": v for k, v in bridge.dropped.items()}
        theirs.sendall(_framed(data, 1, 1, PX4_MESSAGES))
        bridge._receive(inst)
        if inst.conn is None:
            raise Crash("the link was dropped")
        if inst.pending:
            bridge._step(free=False)
        with contextlib.suppress(BlockingIOError):
            while theirs.recv(1 << 20):  # what the bridge sent back
                pass
        _finite(sim)
        after = {"received": bridge.counters["received"]}
        after |= {f"dropped:{k}": v for k, v in bridge.dropped.items()}
        out = _deltas(before, after)
        if "received" in out:
            out["accepted"] = out.pop("received")
        return out

    return one


# ------------------------------------------------------------------- ArduPilot JSON
def _servo_packets():
    pwm = (1500, 1500, 1400, 1500) + (0,) * 12
    p16 = struct.pack("<HHI16H", 18458, 1200, 1, *pwm)
    p32 = struct.pack("<HHI32H", 29569, 1200, 1, *(pwm + (0,) * 16))
    return {"servo16": p16, "servo32": p32}


SEEDS["ardupilot_json"] = _servo_packets


@target("ardupilot_json")
def ardupilot_json():
    """One UDP servo packet to the JSON backend, stepped and answered when taken."""
    from bridge import ardupilot as AP
    from bridge.autopilot import set_physics_step

    sim, loop = _flying()
    set_physics_step(sim, loop, 1.0 / AP.DEFAULT_RATE_HZ)
    bridge = AP.ArduPilotBridge(sim, loop, base_port=0, log=lambda text: None)
    inst = bridge.instances[0]
    sent = []
    bridge._send = lambda inst, reply: sent.append(bytes(reply))
    count = [0]

    def one(data):
        data = data[: len(bridge._buf)]
        if len(data) >= 8:  # the frame counter goes on, as ArduPilot's does
            count[0] += 1
            data = data[:4] + struct.pack("<I", count[0]) + data[8:]
        bridge._buf[: len(data)] = data
        frames = bridge.counters["frames"]
        before = {f"dropped:{k}": v for k, v in bridge.dropped.items()}
        bridge._packet(inst, len(data), ("127.0.0.1", 9))
        if inst.pending:
            bridge._step_and_reply()
            if not sent or not sent[-1].startswith(b'\n{"timestamp":'):
                raise Crash("a taken servo packet got no JSON reply")
        sent.clear()
        _finite(sim)
        out = _deltas(before, {f"dropped:{k}": v for k, v in bridge.dropped.items()})
        if bridge.counters["frames"] > frames:
            out["accepted"] = 1
        return out

    return one


# ----------------------------------------------------------------------------- Zenoh
class _Sample:
    """What the bridge's subscriber reads of a Zenoh sample (Zenoh's own types)."""

    def __init__(self, key, data, encoding):
        import zenoh

        self.key_expr = zenoh.KeyExpr(key)
        self.payload, self.encoding = zenoh.ZBytes(data), zenoh.Encoding(encoding)


class _Query:
    """What the bridge's queryables read of a Zenoh query (Zenoh's own types), and its
    replies."""

    def __init__(self, key, parameters, data, encoding):
        import zenoh

        self.key_expr = zenoh.KeyExpr(key)
        self.parameters = zenoh.Parameters(parameters)
        self.payload = zenoh.ZBytes(data) if data is not None else None
        self.encoding = zenoh.Encoding(encoding)
        self.replies, self.errors, self.dropped = [], [], False

    def reply(self, key, payload, encoding=None):
        self.replies.append((key, payload))

    def reply_err(self, payload, encoding=None):
        self.errors.append(payload)

    def drop(self):
        self.dropped = True


ZENOH_SUFFIXES = (
    "cmd/controls",
    "info",
    "params",
    "cmd/reset",
    "cmd/pause",
    "cmd/resume",
    "cmd/step",
    "cmd/wind",
    "cmd/fail",
    "cmd/clear",
)
"""The keys the bridge subscribes to or answers under each vehicle, in target order: the
input's first byte picks one."""


def _zenoh_inputs():
    out = {}
    controls = b'{"seq": 1, "time": 0.5, "controls": {"pitch": 0.1, "throttle": 0.8}}'
    out["controls_json"] = bytes([0, 0]) + controls
    out["params_get"] = bytes([2, 0]) + b"SIM_WIND_SPD"
    out["params_set"] = bytes([2, 1]) + b'{"SIM_WIND_SPD": 4.0, "SIM_TEMP_OFS": 5}'
    out["step"] = bytes([6, 0]) + b"n=3"
    out["wind"] = bytes([7, 1]) + b'{"speed_mps": 5, "from_deg": 270}'
    out["fail"] = bytes([8, 1]) + b'{"surface": "elevator", "mode": "stuck"}'
    out["clear"] = bytes([9, 0])
    return out


SEEDS["zenoh"] = _zenoh_inputs


@target("zenoh")
def zenoh_payloads():
    """One publication on cmd/controls or one query of info, params or a command, with
    the input's payload (or selector parameters), then one frame of the loop. Byte 0
    picks the key (:data:`ZENOH_SUFFIXES`); byte 1: bit 0 a payload (else selector
    parameters), bit 1 the binary encoding (else JSON)."""
    from bridge import zenoh_bridge as zb

    sim, loop = _flying()
    bridge = zb.ZenohBridge(sim, loop=loop, sim_name="fuzz")
    loop.inputs.append(bridge)
    vehicle = bridge.names[0]

    def one(data):
        if len(data) < 2:
            return {}
        suffix = ZENOH_SUFFIXES[data[0] % len(ZENOH_SUFFIXES)]
        flags, body = data[1], data[2:]
        encoding = zb.ENCODINGS["binary" if flags & 2 else "json"]
        key = f"{zb.PREFIX}/fuzz/{vehicle}/{suffix}"
        errors = bridge.handler_errors
        if suffix == "cmd/controls":
            before = {"accepted": bridge.accepted, **_zenoh_drops(bridge)}
            bridge._on_controls(_Sample(key, body, encoding))
            bridge.poll(sim)
            out = _deltas(before, {"accepted": bridge.accepted, **_zenoh_drops(bridge)})
        else:
            text = body.decode("utf-8", "replace")
            try:
                query = _Query(
                    key, "" if flags & 1 else text, body if flags & 1 else None, encoding
                )
            except Exception:  # Zenoh refuses the selector: it never reaches the bridge
                return {"dropped:zenoh_selector": 1}
            bridge._answer(suffix.split("/")[0], query)
            for _ in range(3):  # commands the loop carries out, answered when done
                loop.advance(1)
                bridge.poll(sim)
            out = {"accepted" if query.replies else "dropped:error_reply": 1}
        if bridge.handler_errors != errors:
            raise Crash(f"a Zenoh handler failed on {suffix}")
        loop.advance(1)
        _finite(sim)
        return out

    return one


def _zenoh_drops(bridge):
    return {f"dropped:{k}": v for k, v in bridge.dropped.items()}


# ----------------------------------------------------------------------------- files
def _file_seeds(*paths):
    def make():
        return {p.name: p.read_bytes() for p in paths}

    return make


def _loader(suffix, load, neighbours):
    """one(data) for a file loader: the input written to a file ``fuzz<suffix>`` in a
    folder beside ``neighbours`` (the files it may name, linked in), then loaded.
    Refusals must be ValueError (ConfigError is one) naming the file."""
    folder = Path(tempfile.mkdtemp(prefix="sitl-fuzz-"))
    for p in neighbours:
        (folder / p.name).symlink_to(p)
    path = folder / f"fuzz{suffix}"

    def one(data):
        path.write_bytes(data)
        try:
            load(path)
        except ValueError as e:
            if path.name not in str(e):
                raise Crash(f"an error that does not name the file: {e}") from e
            return {f"dropped:{type(e).__name__}": 1}
        return {"accepted": 1}

    return one


VEHICLES = ROOT / "vehicles"
SEEDS["vehicle_toml"] = _file_seeds(*sorted(VEHICLES.glob("*.toml")))
SEEDS["scenario_toml"] = _file_seeds(*sorted((ROOT / "sitl" / "scenarios").glob("*.toml")))
SEEDS["sweep_toml"] = _file_seeds(*sorted((ROOT / "sitl" / "sweeps").glob("*.toml")))
SEEDS["scenery_toml"] = _file_seeds(*sorted((ROOT / "scenery").glob("*.toml")))
SEEDS["px4_params"] = _file_seeds(*sorted(VEHICLES.glob("*.px4.params")))
SEEDS["arduplane_params"] = _file_seeds(*sorted(VEHICLES.glob("*.arduplane.parm")))


@target("vehicle_toml")
def vehicle_toml():
    from sitl.runtime import vehicle_file

    others = [p for p in VEHICLES.iterdir() if p.suffix in (".csv", ".parm", ".params")]
    return _loader(".toml", vehicle_file.load, others)


@target("scenario_toml")
def scenario_toml():
    from sitl.runtime import scenario
    from sitl.runtime.sim import Simulation

    def load(path):
        Simulation(scenario.load(str(path)))

    return _loader(".toml", load, [])


@target("sweep_toml")
def sweep_toml():
    from sitl.tools import sweep

    def load(path):
        sw = sweep.load(path)
        for k in range(min(sw.runs, 3)):
            sweep.plan(sw, k)

    return _loader(".toml", load, [])


@target("scenery_toml")
def scenery_toml():
    from sitl.runtime import scenery_file

    textures = ROOT / "scenery" / "textures"
    return _loader(".toml", lambda p: scenery_file.load(str(p)), [textures])


@target("px4_params")
def px4_params():
    from bridge import px4_params as pp

    return _loader(".params", pp.read, [])


@target("arduplane_params")
def arduplane_params():
    from bridge import ardupilot as AP

    return _loader(".parm", AP.read_params, [])


def _fit_seed():
    """A short CSV log of a flight, as ``sitl run --log`` writes it."""
    from sitl.runtime import scenario
    from sitl.runtime.log import CsvLog
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default", start="air"))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "log.csv"
        with CsvLog(path, sim) as log:
            for _ in range(8):
                sim.step(6)
                log.write(sim)
        return {"flight.csv": path.read_bytes()}


SEEDS["fit_csv"] = _fit_seed


@target("fit_csv")
def fit_csv():
    """A CSV log given to ``sitl fit``: read, and its samples made for the C172."""
    from sitl.tools import fit

    frame = fit.airframe("c172")

    def load(path):
        fit.load_samples([str(path)], frame)

    return _loader(".csv", load, [])


# ------------------------------------------------------------------ command line
def _cli_seeds():
    lines = [
        "run --scenario default --duration 5 --speedup max --no-view --no-zenoh",
        "run --vehicle c172 --start air --control throttle=0.7 --zenoh-rate state=20",
        "run --px4 --instance 2 --vehicles 3 --log out.csv --log-rate 10",
        "trim --vehicle c172 --kcas 100 --alt-ft 4000 --json",
        "bench --budget-s 0.1 --skip-cold",
        "remote --connect tcp/127.0.0.1:7447 send c172 throttle=0.8 --once",
        "mission --vehicle skywalker_2013 --speedup 20",
    ]
    return {f"argv{k}": line.replace(" ", "\0").encode() for k, line in enumerate(lines)}


SEEDS["cli"] = _cli_seeds


@target("cli")
def cli_arguments():
    """argv (NUL-separated) parsed by ``sitl``'s parser: a namespace or argparse's usage
    error (exit status 2); nothing else."""
    from sitl.cli import build_parser

    parser = build_parser()

    def one(data):
        argv = data.decode("utf-8", "replace").split("\0")
        try:
            with (
                contextlib.redirect_stderr(io.StringIO()),
                contextlib.redirect_stdout(io.StringIO()),
            ):
                args = parser.parse_args(argv)
        except SystemExit as e:
            if e.code not in (0, 2):
                raise Crash(f"exit status {e.code}") from e
            return {"dropped:usage" if e.code else "accepted": 1}
        if not isinstance(args, argparse.Namespace):
            raise Crash("no namespace")
        return {"accepted": 1}

    return one
