"""ArduPilot's JSON physics backend: ArduPlane (or any ArduPilot) flies our airplanes.

ArduPilot started with ``--model JSON:<our address>`` sends a servo packet for every
physics frame to UDP ``9002 + 10 * instance`` and waits for the reply; this bridge
listens there (one port per vehicle: vehicle k of ``sim.vehicles()`` is instance
``instance + k``), steps the physics and answers to the sender's address.

Servo packet (little-endian)
----------------------------
``uint16 magic, uint16 frame_rate, uint32 frame_count, uint16 pwm[n]``: magic 18458 with
16 channels (40 bytes) or 29569 with 32 channels (72 bytes). PWM in microseconds; 0 means
the channel is not driven (its control is left as it is). A packet of another size, a
magic that does not match its size, or a frame rate outside 10..20000 Hz is dropped and
counted; a driven channel outside 800..2200 us is ignored for that frame and counted.

Outputs (the vehicle file's ``[autopilot.ardupilot] outputs``, default ArduPlane's)
-----------------------------------------------------------------------------------
The default ``ARDUPLANE_OUTPUTS`` are ArduPlane's default output functions: SERVO1
aileron, SERVO2 elevator, SERVO3 throttle, SERVO4 rudder. The directions are those of
ArduPilot's own plane model (SIM_Plane: ``filtered_servo_angle = (pwm - 1500) / 500``
enters the roll moment with ``c_l_deltaa = +0.25``, the pitch moment with
``c_m_deltae = +1`` and the yaw moment with ``c_n_deltar = +0.1``; throttle
``(pwm - 1000) / 1000``), so with the default SERVOn_REVERSED = 0 nothing needs reversing:

- channel 1: ``roll = (pwm - 1500) / 500``, high = right wing down;
- channel 2: ``pitch = (pwm - 1500) / 500``, high = nose up;
- channel 3: ``throttle = (pwm - 1000) / 1000``;
- channel 4: ``yaw = (pwm - 1500) / 500``, high = nose right.

Values beyond the controls' ranges are clamped (and counted) by the control arbiter's
``sanitize``. The autopilot is the highest-priority control source. The bridge releases
the parking brake when the autopilot first opens the throttle beyond
:data:`BRAKE_RELEASE_THROTTLE` (ArduPlane has no parking-brake output; until it takes off
the airplane stays where it was parked, however the wind blows), and holds mixture,
magnetos and the rest as the scenario set them.

Lockstep
--------
Each new frame (a frame_count not seen before) advances the physics by 1 / frame_rate:
:func:`attach` sets the physics step to ``1 / (k * rate)`` for the smallest k that is no
longer than the scenario's step (ArduPlane's 1200 Hz gives 1/1200 s, one step per frame);
a frame at another rate advances ``round(frame / step)`` steps. The reply carries the
state after the step. With several vehicles the frames are a barrier: the physics steps
when every instance has sent its next frame, then every instance gets its reply; a
missing instance stops all (lockstep waits; the wait is reported after WAIT_REPORT_S and
when it ends, and counted).

- A repeated frame_count (ArduPilot resends the same frame when a reply went missing or
  was rejected, after about 1 s) is answered with the last reply again, unchanged; a
  repeat of a frame still waiting at the barrier is only counted.
- A frame_count lower than the last one (ArduPilot restarted), or a new sender on the
  port after the old one was silent for PEER_TIMEOUT_S, is a restart: with
  ``restart="reset"`` (the default) that vehicle goes back to its initial condition
  (state, controls, sensors) while the simulation clock and the other vehicles go on;
  with ``restart="continue"`` it flies on as it is. A new sender while the current one
  is alive is dropped and counted (``other_sender``): a second ArduPilot on a port in
  use.

Reply (one line, preceded and followed by "\\n", no spaces, the keys in this order so that
ArduPilot's ``strstr`` finds each at its first occurrence)
-------------------------------------------------------------------------------------
``timestamp`` (s, simulated time), ``imu.gyro`` (rad/s, body) and ``imu.accel_body``
(m/s^2, body, specific force) from ``sitl.physics.sensors`` (noise, bias, drift; IMU at its mount
point), ``position`` (m, "NED" from the scenario origin, which is ArduPilot's ``--home``: the
offsets that ArduPilot's own flat-Earth conversion, ``Location::offset`` about the home,
turns back into the vehicle's geodetic latitude, longitude and height, so that its GPS
reads our position exactly, on a flat or a round Earth, however far the flight goes; see
:func:`bridge.ardupilot_reply.ardupilot_offsets`),
``velocity`` (m/s NED), ``quaternion`` (body -> NED, w x y z), ``airspeed`` (m/s, the
pitot's indicated airspeed: ArduPilot's SITL turns it into a differential pressure and
adds its own sensor noise), ``velocity_wind`` (m/s NED, the wind at the airplane) and
``rng_1`` (m, the rangefinder along body z; -1 for no return, ArduPilot's "no data").
ArduPilot computes the magnetometer and the GPS itself from position and attitude. The
home to give ArduPilot is printed by :func:`attach` (:func:`home_argument`). The reply is
written by a compiled kernel (:func:`bridge.ardupilot_reply.write_vehicle_reply`, fixed decimals
per number) into a preallocated buffer: no formatting or allocation per number.

While the frames come faster than SPIN_S apart (ArduPilot faster than real time) and
each is ordinary, the frames are received, stepped and answered in compiled code
(:func:`bridge.ardupilot_reply.serve_frames`) for up to SLICE_S of wall time at a time;
anything else (a repeat, a restart, a packet to drop, a failure, another control
source, a sampled output or the field refresh due) goes back to this module's Python.
"""

import math
import re
import select
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numba
import numpy as np

from bridge import ardupilot_reply as AR
from bridge.ardupilot_reply import REPLY_BYTES, write_vehicle_reply
from bridge.autopilot import (
    SPIN_S,
    FrameWait,
    add_instance_argument,
    autopilot_rows,
    home_text,
    lockstep_physics,
    one_fleet,
    quiet_mavlink_for_autopilot,
    reset_vehicle,
    set_physics_step,
)
from sitl.physics import controls, jit
from sitl.physics import dynamics as D
from sitl.physics import environment as E
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.runtime.loop import SEV_INFO, SEV_NOTICE, SEV_WARNING, SOURCE_AUTOPILOT, LockstepWait

DEFAULT_PORT = 9002
PORT_STRIDE = 10
MAGIC_16 = 18458
MAGIC_32 = 29569
SIZE_16 = 8 + 2 * 16
SIZE_32 = 8 + 2 * 32
RX_BYTES = 2048
"""Room for a received datagram (a servo packet is SIZE_16 or SIZE_32 bytes; longer
ones are dropped as bad_size)."""
HEADER = struct.Struct("<HHI")
PWM_16 = struct.Struct("<16H")
PWM_32 = struct.Struct("<32H")
PWM_VALID = (AR.PWM_MIN_US, AR.PWM_MAX_US)
RATE_VALID = (10, 20000)
DEFAULT_RATE_HZ = 1200
"""ArduPilot SITL's default SIM_RATE_HZ: the frame rate the physics step is set to."""
PEER_TIMEOUT_S = 3.0
WAIT_REPORT_S = 2.0
RECV_TIMEOUT_S = 0.01
SERVE_WINDOW_S = 0.05
"""How long one :meth:`ArduPilotBridge.poll` serves frames before returning to the loop."""
SLICE_S = 0.005
"""Longest run of compiled frames (wall s), under the loop's lock, between two looks of
Python's (commands, failures, other control sources)."""

CENTRED = "centred"  # (pwm - 1500) / 500
RANGE = "range"  # (pwm - 1000) / 1000
ARDUPLANE_OUTPUTS = (
    (1, "roll", CENTRED),
    (2, "pitch", CENTRED),
    (3, "throttle", RANGE),
    (4, "yaw", CENTRED),
)
"""(servo channel, control name, kind): ArduPlane's default SERVO1..4 functions."""
RESUBMIT_S = 0.2
"""Unchanged servo outputs are submitted again this often (wall time), to keep the
autopilot source live in the arbiter; changed ones at once."""

BRAKE_RELEASE_THROTTLE = AR.BRAKE_RELEASE_THROTTLE

REASONS = ("bad_size", "bad_magic", "bad_rate", "other_sender", "pwm_out_of_range")

FAILABLE = {
    "airspeed": np.array([SN.Y_IAS_MPS]),
    "rangefinder": np.array([SN.Y_RNG_M]),
    "imu": np.r_[SN.Y_GYRO : SN.Y_GYRO + 3, SN.Y_ACC : SN.Y_ACC + 3],
}
"""The failable sensors the JSON reply carries: name -> indices into the readings."""
DEAD_READING = {"airspeed": 0.0, "rangefinder": -1.0, "imu": 0.0}
OWN_SENSORS = {
    "gps": ("SIM_GPS1_ENABLE", 0.0, 1.0),
    "mag": ("SIM_MAG1_FAIL", 1.0, 0.0),
    "baro": ("SIM_BARO_DISABLE", 1.0, 0.0),
}
"""Sensors ArduPilot's SITL computes itself from the JSON position and attitude: name ->
(its own SIM_ parameter, value when failed, value when healthy). The bridge sets it over
ArduPilot's MAVLink port :data:`ARDUPILOT_MAVLINK_PORT` + 10 I."""
ARDUPILOT_MAVLINK_PORT = 5763
"""ArduPilot SITL's SERIAL2 (``tcp:3``, MAVLink 2 by default), left free by ground stations."""


def set_ardupilot_params(host, port, params, log, timeout_s=10.0):
    """PARAM_SET each (name, value) of ``params`` on the ArduPilot at TCP host:port and
    wait for its PARAM_VALUE echo; reports each result through ``log``. Blocking: run
    it off the lockstep loop (a thread)."""
    from pymavlink import mavutil

    try:
        m = mavutil.mavlink_connection(f"tcp:{host}:{port}", source_system=254, autoreconnect=False)
    except OSError as exc:
        log(f"cannot reach ArduPilot's MAVLink port {host}:{port} to set {params}: {exc}")
        return False
    try:
        if m.wait_heartbeat(timeout=timeout_s) is None:
            log(f"no heartbeat on ArduPilot's MAVLink port {host}:{port}; {params} not set")
            return False
        ok = True
        for name, value in params:
            echoed = None
            for _ in range(3):
                m.mav.param_set_send(
                    m.target_system,
                    m.target_component,
                    name.encode(),
                    float(value),
                    mavutil.mavlink.MAV_PARAM_TYPE_REAL32,
                )
                end = time.monotonic() + timeout_s / 3.0
                while time.monotonic() < end:
                    msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
                    if msg is not None and msg.param_id == name:
                        echoed = msg.param_value
                        break
                if echoed is not None:
                    break
            ok = ok and echoed == float(value)
            log(f"ArduPilot {host}:{port}: {name} = {echoed} (asked {value:g})")
        return ok
    finally:
        m.close()


def pwm_to_control(pwm, kind):
    """A PWM value (us) to the control value of an output of ``kind``."""
    if kind == RANGE:
        return (pwm - 1000.0) / 1000.0
    return (pwm - 1500.0) / 500.0


def home_of(sim, k=0):
    """(lat_deg, lon_deg, alt_m, heading_deg) of ArduPilot's home for vehicle k: the
    scenario origin (JSON positions are NED offsets from it) and the vehicle's heading
    now (call before the first step: its initial heading)."""
    p = sim.env.params
    _name, fleet, i = sim.vehicles()[k]
    out = sim.outputs()[sim.fleets.index(fleet)][1][i]
    return (
        math.degrees(p[E.E_LAT0_RAD]),
        math.degrees(p[E.E_LON0_RAD]),
        float(p[E.E_H0_M]),
        float(out[D.O_YAW_DEG] % 360.0),
    )


PARAM_NAME = re.compile(r"[A-Z][A-Z0-9_]{0,15}")
"""An ArduPilot parameter name: upper case, digits and underscores, at most 16."""


def read_params(path):
    """{NAME: value} of an ArduPilot parameter file (``NAME VALUE`` or ``NAME,VALUE`` per
    line, an optional ``@READONLY`` after it, ``#`` comments), as ArduPilot reads
    ``--defaults``. Raises ValueError naming the file, the line and what is wrong."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read: {e}") from None
    out, seen = {}, {}
    for n, line in enumerate(text.splitlines(), 1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        where = f"{path}:{n}"
        if len(fields) == 3 and fields[2] == "@READONLY":
            fields = fields[:2]
        if len(fields) != 2:
            raise ValueError(f"{where}: expected NAME VALUE: {line.strip()!r}")
        name, value = fields
        if not PARAM_NAME.fullmatch(name):
            raise ValueError(f"{where}: {name!r} is not a parameter name (A-Z, 0-9, _; 16)")
        if name in seen:
            raise ValueError(f"{where}: {name} is set twice (first on line {seen[name]})")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"{where}: {name}: {value!r} is not a number") from None
        if not math.isfinite(v):
            raise ValueError(f"{where}: {name}: {value!r} is not finite")
        seen[name] = n
        out[name] = v
    if not out:
        raise ValueError(f"{path}: no parameters in it")
    return out


def sim_rate_hz(vehicle):
    """The SIM_RATE_HZ (Hz) of the vehicle's ArduPlane parameter file, or ArduPilot's
    default when it has no file or the file sets none. Raises ValueError naming the file
    and the value when it is not a whole number in RATE_VALID."""
    params = vehicle.autopilot_params("arduplane")
    value = None if params is None else read_params(params).get("SIM_RATE_HZ")
    if value is None:
        return DEFAULT_RATE_HZ
    if value != int(value) or not RATE_VALID[0] <= value <= RATE_VALID[1]:
        raise ValueError(
            f"{params}: SIM_RATE_HZ {value:g}: must be a whole number of Hz, "
            f"{RATE_VALID[0]}..{RATE_VALID[1]}"
        )
    return int(value)


def write_sim_rate(folder, rate_hz):
    """An ArduPlane parameter file ``folder``/sim_rate.parm setting SIM_RATE_HZ =
    rate_hz (Hz), to load after a vehicle's own; returns its path."""
    path = Path(folder) / "sim_rate.parm"
    path.write_text(f"SIM_RATE_HZ {rate_hz:d}\n")
    return path


def scenario_rate_hz(sim):
    """The frame rate sitl's physics step follows when ``--ardupilot-rate`` is not given:
    the SIM_RATE_HZ the vehicles' parameter files agree on (:func:`sim_rate_hz`), so that
    one ArduPlane frame is one physics step. Raises ValueError when they differ."""
    rates = {spec.vehicle.file: sim_rate_hz(spec.vehicle) for spec in sim.scenario.vehicles}
    if len(set(rates.values())) > 1:
        said = ", ".join(f"{Path(f).name} {r} Hz" for f, r in rates.items())
        raise ValueError(
            f"the vehicles' ArduPlane files set different SIM_RATE_HZ ({said}): "
            "give --ardupilot-rate"
        )
    return next(iter(rates.values()))


def start_lines(host, instance, home, vehicle):
    """The two ways to start ArduPlane for one instance: the binary's own arguments, and
    ``sim_vehicle.py``'s equivalent. ``home`` is (lat, lon, alt, heading); the
    parameter file is the vehicle's own (complete on its own), or ArduPilot's stock
    plane.parm when the vehicle has none."""
    loc = home_text(home)
    params = vehicle.autopilot_params("arduplane")
    if params is not None:
        read_params(params)  # a broken file is named here, not by ArduPlane at boot
    common = f"--model JSON:{host} -I{instance}"
    if params is None:
        return [
            f"arduplane {common} --home {loc} --defaults Tools/autotest/models/plane.parm"
            f"  (no {vehicle.file.stem}.arduplane.parm beside {vehicle.file})",
            f"sim_vehicle.py -v ArduPlane {common} --custom-location={loc}",
        ]
    return [
        f"arduplane {common} --home {loc} --defaults {params}",
        f"sim_vehicle.py -v ArduPlane {common} --custom-location={loc} --add-param-file={params}",
    ]


def home_argument(sim, k=0):
    """The exact ``--home lat,lon,alt,heading`` to start ArduPilot's instance for
    vehicle k with."""
    return f"--home {home_text(home_of(sim, k))}"


class _Instance:
    """One ArduPilot instance: its socket, its sender and its frame bookkeeping."""

    def __init__(self, k, name, fleet, row, port):
        self.k, self.name, self.fleet, self.row, self.port = k, name, fleet, row, port
        self.sock = None
        self.wait = None  # its FrameWait (one instance)
        self.peer = None
        self.last_rx = -math.inf
        self.last_count = None  # frame_count of the last frame stepped
        self.pending = False  # a new frame waits at the barrier
        self.pending_count = None
        self.pwm = None
        self.rate = None
        self.reply = None  # bytes of the last reply
        self.frozen = {}  # sensor name -> its readings when it froze
        self.own_failed = set()  # failed sensors ArduPilot simulates itself (OWN_SENSORS)
        self.outputs = ARDUPLANE_OUTPUTS
        self.fleet_index = 0
        self.brake_released = False  # the parking brake, released at the first take-off power
        self.lost = False
        self.submitted_pwm = None
        self.submitted_at = -math.inf
        self.submitted_bad = 0
        self.pkt = None  # memoryview of its row of the bridge's packets: its new frame


def _sockaddr(address):
    """The sockaddr_in bytes (16, uint8) of an IPv4 (host, port)."""
    host, port = address
    raw = struct.pack("<H", socket.AF_INET) + struct.pack(">H", port)
    return np.frombuffer(raw + socket.inet_aton(host) + bytes(8), dtype=np.uint8)


def _address(sockaddr):
    """The (host, port) of sockaddr_in bytes (uint8 array)."""
    raw = sockaddr.tobytes()
    return socket.inet_ntoa(raw[4:8]), int.from_bytes(raw[2:4], "big")


def output_table(outputs):
    """``outputs`` ((servo channel, control name, kind), ...) as the (M, 4) int64 rows of
    :func:`bridge.ardupilot_reply.frame`: channel, kind, control index, second control
    index or -1 (``brakes`` drives both wheel brakes)."""
    rows = []
    for ch, control, kind in outputs:
        if control == "brakes":
            j = (controls.U_BRAKE_LEFT, controls.U_BRAKE_RIGHT)
        else:
            j = (controls.NAMES[control], -1)
        rows.append((ch, AR.KIND_RANGE if kind == RANGE else AR.KIND_CENTRED, *j))
    return np.array(rows, dtype=np.int64).reshape(-1, 4)


class ArduPilotBridge:
    """Serves the JSON backend for every vehicle of ``sim`` through ``loop`` (a
    :class:`sitl.runtime.loop.Loop`, in lockstep)."""

    def __init__(
        self,
        sim,
        loop,
        instance=0,
        host="127.0.0.1",
        base_port=DEFAULT_PORT,
        sensors=None,
        restart="reset",
        clock=time.monotonic,
        log=None,
    ):
        if restart not in ("reset", "continue"):
            raise ValueError(f"restart must be 'reset' or 'continue', got {restart!r}")
        self.sim, self.loop = sim, loop
        self.instance, self.host, self.base_port = int(instance), host, int(base_port)
        self.sensors = sensors if sensors is not None else SN.Sensors(sim)
        self.restart = restart
        self.clock = clock
        self.log = log or (lambda text: print(f"sitl: ardupilot: {text}", file=sys.stderr))
        self.instances = []
        vehicles = {spec.name: spec.vehicle for spec in sim.scenario.vehicles}
        for k, (name, fleet, i) in enumerate(sim.vehicles()):
            inst = _Instance(k, name, fleet, i, self.port_of(k))
            inst.outputs = vehicles[name].ardupilot_outputs or ARDUPLANE_OUTPUTS
            inst.fleet_index = sim.fleets.index(fleet)
            self.instances.append(inst)
        self.counters = dict.fromkeys(
            (
                "received",
                "frames",
                "steps",
                "compiled_frames",
                "served_frames",
                "replies",
                "repeats",
                "repeats_pending",
                "restarts",
                "skipped_frames",
                "rate_mismatch",
                "send_errors",
            ),
            0,
        )
        self.dropped = dict.fromkeys(REASONS, 0)
        self.wait = LockstepWait(self._report, clock, WAIT_REPORT_S)
        n_inst = len(self.instances)
        self._buf = bytearray(RX_BYTES)  # every datagram is received here
        self._view = memoryview(self._buf)
        self._pkts = np.zeros((n_inst, SIZE_32), dtype=np.uint8)  # instance k's new frame
        for inst in self.instances:
            inst.pkt = memoryview(self._pkts[inst.k])
        self._n_channels = np.zeros(n_inst, dtype=np.int64)
        self._brakes = np.zeros(n_inst, dtype=np.bool_)
        self._replies = np.zeros((n_inst, REPLY_BYTES), dtype=np.uint8)
        self._reply_views = [memoryview(r) for r in self._replies]
        self._reply_n = np.zeros(n_inst, dtype=np.int64)
        self._out = np.zeros(REPLY_BYTES, dtype=np.uint8)
        ep = sim.env.params
        self._home = np.array(
            [math.degrees(ep[E.E_LAT0_RAD]), math.degrees(ep[E.E_LON0_RAD]), float(ep[E.E_H0_M])]
        )
        # compiled (or loaded) now, not while the first autopilot frame waits
        self._write_reply = jit.bind(
            write_vehicle_reply,
            self._out,
            0.0,
            np.zeros(S.NX),
            np.zeros(SN.N_Y),
            np.zeros(D.N_OUT),
            sim.env,
            self._home,
        )
        self._frame = None  # the ordinary frame of every instance compiled (_bind_frame)
        self._rows = None
        self._rx = np.zeros(RX_BYTES, dtype=np.uint8)  # serve_frames' receive buffer
        self._rx_addr = np.zeros(AR.SOCKADDR_IN_BYTES, dtype=np.uint8)
        self._peers = np.zeros((n_inst, AR.SOCKADDR_IN_BYTES), dtype=np.uint8)
        self._pending = np.zeros(n_inst, dtype=np.bool_)
        self._counts = np.zeros(n_inst, dtype=np.int64)
        self._tally = np.zeros(AR.N_TALLY, dtype=np.int64)
        self._fds = np.zeros(n_inst, dtype=np.int64)
        self._serve = None  # serve_frames compiled for these arguments (open)
        self._fast = False  # the last frame came within SPIN_S: serve_frames may wait
        self._why = None  # why the last serve_frames returned (SERVE_*; None: not called)
        # The compiled frame serves one fleet flown with one servo table.
        first = self.instances[0].outputs
        if one_fleet(sim, self.instances) and all(i.outputs == first for i in self.instances):
            self._bind_frame()
        self._socks = []
        self.steps_per_frame = 1
        self._steps_rate = None  # the frame rate steps_per_frame is for
        self._rate_warned = False
        self.opened = False
        self.print_stats = False

    def _bind_frame(self):
        """Compile (or load) :func:`bridge.ardupilot_reply.frame` for the instances."""
        self._table = output_table(self.instances[0].outputs)
        rows = tuple(np.zeros(controls.NU) for _ in self.instances)
        self._frame = jit.bind(AR.frame, *self._frame_arguments(rows, 1))

    def _frame_arguments(self, rows, n_steps):
        sim = self.sim
        return (
            self._pkts,
            self._n_channels,
            self._table,
            self._brakes,
            lockstep_physics(sim, self.sensors, rows, n_steps),
            (sim.steps + n_steps) * sim.dt_s,
            self._home,
            self._replies,
            self._reply_n,
        )

    def port_of(self, k):
        return self.base_port + PORT_STRIDE * (self.instance + k)

    # ----------------------------------------------------------------- sockets
    def open(self):
        """Bind every instance's UDP port; OSError (naming the port) if one is in use."""
        for inst in self.instances:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                s.bind((self.host, inst.port))
            except OSError as e:
                s.close()
                self.close()
                raise OSError(
                    e.errno,
                    f"UDP {self.host}:{inst.port} (instance {self.instance + inst.k}): "
                    f"{e.strerror or e}",
                ) from None
            if len(self.instances) == 1:
                inst.wait = FrameWait(s, RECV_TIMEOUT_S)  # one instance: receive, timed out
            else:
                s.setblocking(False)  # several: select, then drain each
            inst.sock = s
            if inst.port == 0:
                inst.port = s.getsockname()[1]
        self._socks = [inst.sock for inst in self.instances]
        self._by_fd = {inst.sock.fileno(): inst for inst in self.instances}
        self._fds[:] = [inst.sock.fileno() for inst in self.instances]
        if self._frame is not None and not numba.config.DISABLE_JIT:
            rows = tuple(np.zeros(controls.NU) for _ in self.instances)
            self._serve = jit.bind(AR.serve_frames, *self._serve_arguments(rows, 1, 1, 0))
        self.opened = True
        return [f"udp {self.host}:{inst.port}" for inst in self.instances]

    def close(self):
        self._serve = None
        for inst in self.instances:
            if inst.sock is not None:
                inst.sock.close()
                inst.sock = None
        self._socks = []
        self.opened = False

    # ----------------------------------------------------------- loop hooks
    def poll(self, sim):
        """Input hook: serve frames for up to SERVE_WINDOW_S of wall time."""
        self.serve(SERVE_WINDOW_S)

    def on_reset(self, sim):
        self.sensors.reset()

    def on_finish(self, sim):
        self.close()
        if self.print_stats:
            import json

            print(f"sitl: ardupilot {json.dumps(self.stats())}", flush=True)

    # ----------------------------------------------------------------- serving
    def serve(self, duration_s):
        """Receive, step and reply for ``duration_s`` of wall time; returns the number of
        physics advances made."""
        end = self.clock() + duration_s
        advances = 0
        if not self.opened:
            return 0
        if len(self.instances) == 1:
            inst = self.instances[0]
            wait, buf = inst.wait, self._buf
            while self.clock() < end:
                served = self._serve_compiled(end) if wait.spin else None
                if served is not None:
                    advances += served
                    continue
                try:
                    got = wait.recv_into(buf)
                except OSError:  # ICMP port unreachable from a vanished peer, and the like
                    self.counters["send_errors"] += 1
                    continue
                if got is None:  # no frame for RECV_TIMEOUT_S
                    continue
                self._packet(inst, *got)
                if inst.pending:
                    self._step_and_reply()
                    advances += 1
        else:
            while True:
                left = end - self.clock()
                if left <= 0.0:
                    break
                served = self._serve_compiled(end) if self._fast else None
                if served is not None:
                    advances += served
                    continue
                t0 = self.clock()
                ready = select.select(self._socks, (), (), left)[0]
                for s in ready:
                    self._drain(self._by_fd[s.fileno()])
                if self._barrier_complete():
                    self._fast = self.clock() - t0 < SPIN_S
                    self._step_and_reply()
                    advances += 1
        self._check_waiting()
        return advances

    def _drain(self, inst):
        sock = inst.sock
        buf = self._buf
        while True:
            try:
                n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters["send_errors"] += 1
                return
            self._packet(inst, n, addr)

    def _packet(self, inst, n, addr):
        self.counters["received"] += 1
        now = self.clock()
        if n == SIZE_16:
            magic_ok, pwm_struct = MAGIC_16, PWM_16
        elif n == SIZE_32:
            magic_ok, pwm_struct = MAGIC_32, PWM_32
        else:
            self.dropped["bad_size"] += 1
            return
        magic, rate, count = HEADER.unpack_from(self._buf, 0)
        if magic != magic_ok:
            self.dropped["bad_magic"] += 1
            return
        if not RATE_VALID[0] <= rate <= RATE_VALID[1]:
            self.dropped["bad_rate"] += 1
            return
        restarted = False
        if addr != inst.peer:
            if inst.peer is not None and now - inst.last_rx < PEER_TIMEOUT_S:
                self.dropped["other_sender"] += 1
                return
            if inst.peer is not None:
                restarted = True
                self._report(
                    f"{inst.name}: new ArduPilot on UDP {inst.port} from "
                    f"{addr[0]}:{addr[1]} (was {inst.peer[0]}:{inst.peer[1]})",
                    SEV_NOTICE,
                    inst.k,
                )
            else:
                self.log(f"{inst.name}: ArduPilot connected from {addr[0]}:{addr[1]}")
            inst.peer = addr
        inst.last_rx = now
        if inst.lost:
            inst.lost = False
        if not restarted and inst.pending:
            if count == inst.pending_count:
                self.counters["repeats_pending"] += 1
                return
        elif not restarted and inst.last_count is not None and count == inst.last_count:
            self.counters["repeats"] += 1
            if inst.reply is not None:
                self._send(inst, inst.reply)
            return
        if restarted or (inst.last_count is not None and count < inst.last_count):
            self._restart(inst, count)
        elif inst.last_count is not None and count > inst.last_count + 1:
            self.counters["skipped_frames"] += count - inst.last_count - 1
        inst.pending = True
        inst.pending_count = count
        inst.rate = rate
        inst.pwm = pwm_struct.unpack_from(self._buf, 8)
        inst.pkt[:n] = self._view[:n]  # kept for the compiled frame (the buffer is reused)
        self._n_channels[inst.k] = (n - 8) // 2  # its PWM words
        self.counters["frames"] += 1

    def _restart(self, inst, count):
        self.counters["restarts"] += 1
        inst.last_count = None
        inst.reply = None
        inst.pending = False
        what = "reset to its initial condition" if self.restart == "reset" else "flies on"
        self._report(
            f"{inst.name}: ArduPilot restarted (frame {count}): the vehicle {what}",
            SEV_WARNING,
            inst.k,
        )
        if self.restart == "reset":
            reset_vehicle(self.sim, self.loop, self.sensors, inst.k, inst.fleet_index, inst.row)
            inst.brake_released = False
            inst.submitted_pwm = None

    def _barrier_complete(self):
        for inst in self.instances:
            if not inst.pending:
                return False
        return True

    def _submit_controls(self, inst, now):
        pwm = inst.pwm
        if pwm == inst.submitted_pwm and now - inst.submitted_at < RESUBMIT_S:
            self.dropped["pwm_out_of_range"] += inst.submitted_bad
            return
        inst.submitted_pwm = pwm
        inst.submitted_at = now
        inst.submitted_bad = 0
        values = {}
        for ch, control, kind in inst.outputs:
            v = pwm[ch - 1] if ch - 1 < len(pwm) else 0
            if v == 0:
                continue
            if not PWM_VALID[0] <= v <= PWM_VALID[1]:
                self.dropped["pwm_out_of_range"] += 1
                inst.submitted_bad += 1
                continue
            value = pwm_to_control(v, kind)
            if control == "brakes":
                values["brake_left"] = values["brake_right"] = value
            else:
                values[control] = value
        if values:
            if not inst.brake_released and values.get("throttle", 0.0) > BRAKE_RELEASE_THROTTLE:
                inst.brake_released = True
                values["parking_brake"] = 0.0
            self.loop.arbiter.submit(SOURCE_AUTOPILOT, inst.k, values)

    def _step_and_reply(self):
        if self._frame is not None and self._compiled_frame():
            return
        rate = self.instances[0].rate
        now = self.clock()
        for inst in self.instances:
            self._submit_controls(inst, now)
            if inst.rate != rate:
                self.counters["rate_mismatch"] += 1
        n = self._steps_for(rate)
        self.loop.advance(n)
        self.counters["steps"] += n
        ys = self.sensors.sample()
        outs = self.sensors.outs
        t = self.sim.t_s
        self.wait.stepped(self.clock())
        for inst in self.instances:
            inst.last_count = inst.pending_count
            inst.pending = False
            fi, i = inst.fleet_index, inst.row
            y = ys[fi][i]
            failed = self.sim.failures[inst.k].get("sensor")
            if failed or inst.frozen or inst.own_failed:
                y = self._failed_readings(inst, y, failed or {})
            reply = self._format(t, inst.fleet.x[i], outs[fi][i], y)
            inst.reply = reply
            self._send(inst, reply)

    def _compiled_frame(self):
        """Every instance's ordinary frame in one compiled call
        (:func:`bridge.ardupilot_reply.frame` through
        :meth:`sitl.runtime.loop.Loop.advance_compiled`): the same controls, state,
        readings and replies as the ordinary path. Returns False, with nothing done,
        when the frame needs the ordinary path: for any instance, the take-off power
        that releases the parking brake, a failure injected, another source's controls,
        a PWM value out of range or clamped, a frame rate not the others'; the sensors'
        field due, the loop paused or recording."""
        sim, loop = self.sim, self.loop
        rate = self.instances[0].rate
        for inst in self.instances:
            if inst.frozen or inst.own_failed or inst.rate != rate:
                return False
            self._brakes[inst.k] = inst.brake_released
        self._rows = autopilot_rows(sim, loop, self.instances)
        if self._rows is None:
            return False
        n = self._steps_for(rate)
        if self.sensors.field_due((sim.steps + n) * sim.dt_s):
            return False
        if loop.advance_compiled(n, self._run_frame, self._send_replies) is None:
            return False
        self.counters["steps"] += n
        self.counters["compiled_frames"] += 1
        for inst in self.instances:
            loop.arbiter.renew(SOURCE_AUTOPILOT, inst.k)  # a submission, as the ordinary one
            inst.submitted_pwm = None  # the row now holds this packet's controls
            inst.last_count = inst.pending_count
            inst.pending = False
            inst.reply = self._replies[inst.k, : self._reply_n[inst.k]].tobytes()
        return True

    def _run_frame(self, n_steps, max_frames):
        """The compiled frame of n_steps (under the loop's lock): (1 frame, its status
        bits), or None when it declined."""
        status = self._frame(*self._frame_arguments(self._rows, n_steps))
        return None if status == AR.DECLINED else (1, status)

    def _send_replies(self):
        """The compiled frame's replies, sent at once (the bookkeeping follows while
        ArduPilot computes)."""
        self.wait.stepped(self.clock())
        for inst in self.instances:
            self._send(inst, self._reply_views[inst.k][: self._reply_n[inst.k]])

    def _serve_arguments(self, rows, n_steps, max_frames, deadline_ns):
        """The arguments of :func:`bridge.ardupilot_reply.serve_frames`."""
        sim = self.sim
        rate = self.instances[0].rate or 0
        limits = (
            int(max_frames),
            int(deadline_ns),
            int(SPIN_S * 1e9),
            float(self.sensors.field_t_s),
            int(self.loop.reported_status),
            int(rate),
            float(sim.dt_s),
            int(n_steps),
        )
        physics = lockstep_physics(sim, self.sensors, rows, n_steps)
        frame = (self._table, self._brakes, physics, self._home, self._replies, self._reply_n)
        sockets = (self._fds, self._peers, self._rx, self._rx_addr)
        return (
            sockets,
            limits,
            self._pkts,
            self._n_channels,
            self._pending,
            self._counts,
            frame,
            int(sim.steps),
            self._tally,
        )

    def _serve_compiled(self, end):
        """Serve frames in compiled code (:func:`bridge.ardupilot_reply.serve_frames`)
        until SLICE_S, ``end`` (this bridge's clock) or the loop's outputs are due, or
        until a frame or a datagram needs this module's Python; then do the Python's
        part. Returns the physics advances made, or None, with nothing done, when the
        next frame is not an ordinary one for every instance."""
        if self._serve is None or self._frame is None:
            return None
        sim, loop = self.sim, self.loop
        rate = self.instances[0].rate
        for inst in self.instances:
            if inst.frozen or inst.own_failed or inst.rate != rate or inst.last_count is None:
                return None
            if inst.peer is None or (inst.pending and inst.pending_count != inst.last_count + 1):
                return None
        rows = autopilot_rows(sim, loop, self.instances)
        if rows is None:
            return None
        for inst in self.instances:
            k = inst.k
            self._brakes[k] = inst.brake_released
            self._pending[k] = inst.pending
            self._counts[k] = inst.last_count
            self._peers[k] = _sockaddr(inst.peer)
        n = self._steps_for(rate)
        wait_s = min(SLICE_S, end - self.clock(), loop.output_wait_s())
        deadline_ns = time.monotonic_ns() + int(max(0.0, wait_s) * 1e9)
        self._tally[:] = 0
        self._why = None

        def run(n_steps, max_frames):
            args = self._serve_arguments(rows, n_steps, max_frames, deadline_ns)
            self._why = self._serve(*args)
            frames = int(self._tally[AR.T_FRAMES])
            return (frames, int(self._tally[AR.T_STATUS])) if frames else None

        with loop.lock:  # the counts and the frames are seen together
            done = loop.advance_compiled(n, run, lambda: None)
            if done is None and self._why in (None, AR.SERVE_LIMIT):
                return None  # nothing received: the loop or the sensors need the ordinary path
            return self._after_serve(n, 0 if done is None else done[0])

    def _after_serve(self, n_steps, frames):
        """The Python's part of :meth:`_serve_compiled`: the counters and each
        instance's bookkeeping for the ``frames`` made, then the packets the compiled
        loop left: the ones it took for a frame it did not make, and the datagram it
        handed over, each through :meth:`_packet` as if just received, and the frame
        they complete through the ordinary path. Returns the physics advances made."""
        tally, c, now = self._tally, self.counters, self.clock()
        n_inst = len(self.instances)
        c["received"] += frames * n_inst + int(tally[AR.T_REPEATS_PENDING])
        c["repeats_pending"] += int(tally[AR.T_REPEATS_PENDING])
        c["replies"] += int(tally[AR.T_REPLIES])
        c["send_errors"] += int(tally[AR.T_SEND_ERRORS])
        if frames:
            c["frames"] += frames * n_inst
            c["steps"] += frames * n_steps
            c["compiled_frames"] += frames
            c["served_frames"] += frames
            for inst in self.instances:
                k = inst.k
                self.loop.arbiter.renew(SOURCE_AUTOPILOT, k)
                inst.submitted_pwm = None  # the row holds the last packet's controls
                inst.last_count = int(self._counts[k])
                inst.pending = False
                inst.reply = self._replies[k, : self._reply_n[k]].tobytes()
                inst.last_rx = now
                inst.lost = False
            self.wait.stepped(now)
        if self._why == AR.SERVE_IDLE:
            self._fast = False
            for inst in self.instances:
                if inst.wait is not None:
                    inst.wait.spin = False
        for inst in self.instances:
            if self._pending[inst.k] and not inst.pending:
                size = 8 + 2 * int(self._n_channels[inst.k])
                self._buf[:size] = self._pkts[inst.k, :size].tobytes()
                self._packet(inst, size, inst.peer)
        if self._why == AR.SERVE_HANDED:
            inst = self.instances[int(tally[AR.T_HANDED_K])]
            size = int(tally[AR.T_HANDED_N])
            self._buf[:size] = self._rx[:size].tobytes()
            self._packet(inst, size, _address(self._rx_addr))
        if self._barrier_complete():
            self._step_and_reply()
            frames += 1
        return frames

    def _failed_readings(self, inst, y, failed):
        """The readings ArduPilot gets with sensor failures (``sim.failures``): a dead
        pitot reads zero (blocked), a dead rangefinder no return, a dead IMU zeros; a
        frozen sensor repeats its reading from when it froze. The sensors ArduPilot
        simulates itself from the position (GPS, compass, barometer) are failed, and
        restored, through ArduPilot's own SIM_ parameters (:data:`OWN_SENSORS`), set
        over its MAVLink port from a thread."""
        y = y.copy()
        for name, index in FAILABLE.items():
            mode = failed.get(name)
            if mode is None:
                inst.frozen.pop(name, None)
            elif mode == "frozen":
                y[index] = inst.frozen.setdefault(name, y[index].copy())
            else:
                y[index] = DEAD_READING[name]
        own = {name for name in failed if name in OWN_SENSORS}
        if own != inst.own_failed and inst.peer is not None:
            changes = [
                (OWN_SENSORS[n][0], OWN_SENSORS[n][1 if n in own else 2])
                for n in sorted(own ^ inst.own_failed)
            ]
            port = ARDUPILOT_MAVLINK_PORT + PORT_STRIDE * (self.instance + inst.k)
            self._report(
                f"{inst.name}: sensor failures {sorted(own) or 'cleared'}: ArduPilot simulates "
                f"those itself; setting {', '.join(f'{n} {v:g}' for n, v in changes)} over "
                f"its MAVLink port TCP {port}",
                SEV_WARNING,
            )
            threading.Thread(
                target=set_ardupilot_params,
                args=(inst.peer[0], port, changes, self.log),
                daemon=True,
            ).start()
            inst.own_failed = own
        return y

    def _steps_for(self, rate):
        if rate == self._steps_rate:
            return self.steps_per_frame
        self._steps_rate = rate
        frame_s = 1.0 / rate
        n = max(1, round(frame_s / self.sim.dt_s))
        if abs(n * self.sim.dt_s - frame_s) > 1e-9 * frame_s and not self._rate_warned:
            # Said once: ArduPilot moves its rate 1 Hz a frame towards SIM_RATE_HZ, so a
            # change of rate passes through hundreds of rates.
            self._rate_warned = True
            self._report(
                f"ArduPilot frame rate {rate} Hz is not a multiple of the physics step "
                f"{self.sim.dt_s:.6g} s: each frame advances {n} step(s), and the clock "
                "ArduPilot follows runs at that pace; start sitl with --ardupilot-rate "
                "equal to SIM_RATE_HZ (further rates are not reported)",
                SEV_WARNING,
            )
        self.steps_per_frame = n
        return n

    def _format(self, t, x, o, y):
        """The reply (bytes) for a vehicle of state x, outputs o and readings y."""
        n = self._write_reply(self._out, float(t), x, y, o, self.sim.env, self._home)
        return self._out[:n].tobytes()

    def _send(self, inst, data):
        try:
            inst.sock.sendto(data, inst.peer)
            self.counters["replies"] += 1
        except OSError:
            self.counters["send_errors"] += 1

    # ---------------------------------------------------------------- waiting
    def _check_waiting(self):
        now = self.clock()
        for inst in self.instances:
            if inst.peer is not None and not inst.lost and now - inst.last_rx > PEER_TIMEOUT_S:
                inst.lost = True
                self._report(
                    f"{inst.name}: ArduPilot on UDP {inst.port} silent for "
                    f"{now - inst.last_rx:.1f} s",
                    SEV_WARNING,
                    inst.k,
                )
        if not self._barrier_complete():
            self.wait.stalled(now, self._waiting_for)

    def _waiting_for(self):
        names = ", ".join(
            f"instance {self.instance + i.k} (UDP {i.port}"
            + (")" if i.peer is not None else ", never connected)")
            for i in self.instances
            if not i.pending
        )
        return f"lockstep waiting for ArduPilot {names}"

    def _report(self, text, severity=SEV_INFO, vehicle=None):
        with self.loop.lock:
            self.loop.report(f"ardupilot: {text}", severity, vehicle)

    # ------------------------------------------------------------------ stats
    def stats(self):
        return {
            **self.counters,
            **self.wait.stats(),
            "dropped": dict(self.dropped),
            "steps_per_frame": self.steps_per_frame,
            "instances": [
                {
                    "vehicle": i.name,
                    "port": i.port,
                    "peer": None if i.peer is None else f"{i.peer[0]}:{i.peer[1]}",
                    "last_frame": i.last_count,
                }
                for i in self.instances
            ],
        }


# ----------------------------------------------------------------- command line
def add_arguments(parser):
    """``sitl run`` options of the ArduPilot JSON backend."""
    g = parser.add_argument_group("ArduPilot JSON physics backend (bridge/ardupilot.py)")
    g.add_argument(
        "--ardupilot",
        action="store_true",
        help="serve ArduPilot's JSON backend (UDP 9002 + 10 x instance) in lockstep",
    )
    g.add_argument(
        "--ardupilot-rate",
        type=int,
        metavar="HZ",
        help="ArduPilot's SIM_RATE_HZ, the physics step (default: the vehicle's ArduPlane "
        f"parameter file's, else {DEFAULT_RATE_HZ})",
    )
    g.add_argument(
        "--ardupilot-restart",
        choices=("reset", "continue"),
        default="reset",
        help="on an ArduPilot restart: reset its vehicle (default) or fly on",
    )
    g.add_argument(
        "--ardupilot-bind",
        default="127.0.0.1",
        metavar="HOST",
        help="address the JSON ports bind (default 127.0.0.1)",
    )
    add_instance_argument(parser)


def attach(args, loop, sim):
    """If ``--ardupilot`` was given: set the physics step, open the ports, hook the bridge
    into the loop (lockstep) and print what to start ArduPilot with. Returns the bridge,
    or None; raises OSError when a port is in use."""
    if not getattr(args, "ardupilot", False):
        return None
    rate = args.ardupilot_rate
    if rate is None:
        rate = scenario_rate_hz(sim)
    elif not RATE_VALID[0] <= rate <= RATE_VALID[1]:
        raise ValueError(f"--ardupilot-rate must be {RATE_VALID[0]}..{RATE_VALID[1]} Hz")
    quiet_mavlink_for_autopilot(args)
    k = set_physics_step(sim, loop, 1.0 / rate)
    bridge = ArduPilotBridge(
        sim,
        loop,
        instance=getattr(args, "instance", 0),
        host=args.ardupilot_bind,
        restart=args.ardupilot_restart,
    )
    made = bridge.open()
    bridge.print_stats = True
    loop.lockstep = True
    loop.inputs.append(bridge)
    print(
        f"sitl: ArduPilot JSON backend in lockstep, physics step {sim.dt_s:.6g} s "
        f"({k} per frame at {rate} Hz)",
        flush=True,
    )
    host = args.ardupilot_bind if args.ardupilot_bind != "0.0.0.0" else "127.0.0.1"
    vehicles = {spec.name: spec.vehicle for spec in sim.scenario.vehicles}
    for inst, where in zip(bridge.instances, made, strict=True):
        i = bridge.instance + inst.k
        print(f"sitl: ardupilot instance {i} ({inst.name}) on {where}", flush=True)
        for line in start_lines(host, i, home_of(sim, inst.k), vehicles[inst.name]):
            print(f"sitl:   {line}", flush=True)
    return bridge
