"""PX4's simulator interface (``simulator_mavlink``): PX4 flies our airplanes.

PX4 SITL connects as a TCP client to ``4560 + instance`` (vehicle k of ``sim.vehicles()``
is instance ``instance + k``) and speaks MAVLink 2 (common dialect). This bridge
listens there.

On connect it sends a HEARTBEAT, then the sensors; PX4 answers with HEARTBEAT, a
COMMAND_LONG SET_MESSAGE_INTERVAL (511) for HIL_STATE_QUATERNION, and, once its modules
run, HIL_ACTUATOR_CONTROLS after each sensor message.

Sent to PX4 (times are simulated time; ``time_usec = T0_US + t``, strictly increasing on
each connection, kept so across a simulation reset)
-----------------------------------------------------------------------------------
- HIL_SENSOR (107) every physics step of 4 ms (250 Hz): accel m/s^2 and gyro rad/s (body,
  from ``sitl.physics.sensors``), with fields_updated bits 0-5 every time; magnetometer (gauss,
  bits 6-8), barometer (abs_pressure hPa, pressure_alt m, temperature degC: bits 9, 11
  and 12 together) and differential pressure (hPa, bit 10) every ``slow_every`` steps
  (50 Hz); ``id`` 0, the sensor PX4 locks its clock to.
- HIL_GPS (113) for every fix the GPS model delivers (5 Hz, 110 ms latency by default):
  lat/lon degE7, alt mm MSL, eph/epv = HDOP/VDOP x 100, vel/vn/ve/vd cm/s, cog cdeg
  (65535 below 0.5 m/s), fix_type, satellites_visible; time_usec in Unix time
  (``EPOCH_UNIX_S`` + t), as PX4 takes it for UTC.
- HIL_STATE_QUATERNION (115), the ground truth, at the interval PX4 asks for with
  SET_MESSAGE_INTERVAL (in simulated time; -1 stops it; 0 the default 50 Hz); answered
  with COMMAND_ACK.
- DISTANCE_SENSOR (132) from the rangefinder at 20 Hz (downward, cm; a reading beyond
  its range as max + 1 cm); SYSTEM_TIME (2) and HEARTBEAT at 1 Hz of simulated time;
  RC_CHANNELS (65) at 50 Hz while a pilot source (MAVLink or Zenoh controls) is live
  for the vehicle: channel 1 roll, 2 pitch, 3 throttle, 4 yaw, ``1500 + 500 x`` (pitch
  ``1500 - 500 x``: stick back low, as a Mode 2 transmitter), throttle
  ``1000 + 1000 x``.

HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION and DISTANCE_SENSOR are written by compiled
code (:func:`bridge.px4_frames.write_step_frames`), the rest by
:class:`bridge.mavlink_wire.Framer`. Sensor failures (``sim.failures``, set through
Zenoh's ``cmd/fail``) reach these messages: see :meth:`PX4Bridge._fail`.

From PX4: HIL_ACTUATOR_CONTROLS (93)
------------------------------------
``controls[i]`` is PX4's output ``i + 1`` (PWM_MAIN_FUNC(i+1)), all 0 while disarmed;
motors 0..1, surfaces -1..1. The mix (the vehicle file's ``[autopilot.px4] mix``,
default PX4's 1030_plane, ``PLANE_1030_MIX``) gives each of our controls as the
torque-weighted sum of the surfaces that make it, with PX4's own effectiveness
parameters as weights: ``control = sum(w_i c_i) / sum(|w_i|)``. For 1030_plane
(PWM_MAIN_FUNC3..9 = 204, 205, 101, 201, 202, 203, 206; CA_SV_CS0_TRQ_R = -0.5 left
aileron, CS1_TRQ_R = +0.5 right aileron, CS2_TRQ_P = +1 elevator, CS3_TRQ_Y = +1
rudder, CS4/CS5 flaps, PWM_MAIN_REV bit 8 = the right flap reversed):

- roll  = (-0.5 c[5] + 0.5 c[6]) / 1  (positive: right wing down, our +1);
- pitch = c[7]  (positive pitch torque: nose up);
- yaw   = c[2]  (positive yaw torque: nose right);
- throttle = c[4]; flaps = (c[3] - c[8]) / 2 (clamped to 0..1).

A NaN or infinite value leaves its control as it was (counted ``nan_controls``);
values out of range are clamped by the arbiter's ``sanitize``. "brakes" in the mix drives
both wheel brakes. The parking brake follows PX4's arming (mode flag 128): released when
it arms, set when it disarms (after a landing, PX4's disarmed outputs are all 0 and the
engine idles). A message whose time_usec goes backwards is counted
(``time_backwards``) and its controls ignored, but it still completes the lockstep step.

Lockstep
--------
An instance is *disconnected*, *booting* (connected, no HIL_ACTUATOR_CONTROLS yet: PX4
needs its clock to run to start its modules) or *in lockstep* (from its first
HIL_ACTUATOR_CONTROLS). While any instance is disconnected the simulation waits (the
wait is reported after WAIT_REPORT_S and when it ends, and counted); while any is
booting, time runs at real time with the latest controls; when all
are in lockstep, the physics advances one step each time every instance has sent a
HIL_ACTUATOR_CONTROLS (flags bit 0) since the last step, then the sensors at the new
time go out. With ``lockstep=False`` (free running) time always runs at
``free_speedup`` x real time and actuator messages are applied as they come. The
physics step is set to 4 ms (:func:`bridge.autopilot.set_physics_step`).

Bad input: frames with a bad CRC, unknown ids or garbage are counted and skipped; a
second PX4 connecting to a port that has one is refused (closed, counted
``second_autopilot``); a connection that closes is dropped and the instance waits for a new PX4;
one that sends nothing for PEER_TIMEOUT_S is reported (and kept: PX4 connects only once).
A PX4 connecting where one was before (a restarted PX4) puts that vehicle back to its
initial condition with ``restart="reset"`` (the default; it boots on the ground as the
first did), or leaves it as it is with ``restart="continue"``.
"""

import math
import select
import socket
import struct
import sys
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bridge import mavlink_wire as wire
from bridge.autopilot import (
    add_instance_argument,
    autopilot_rows,
    home_text,
    lockstep_physics,
    one_fleet,
    quiet_mavlink_for_autopilot,
    reset_vehicle,
    set_physics_step,
)
from bridge.px4_frames import (
    ACT_DECLINED,
    ACT_MAX_T_US,
    COMPONENT_ID,
    EPOCH_UNIX_S,
    FRAMES_BYTES,
    HIL_ACTUATOR_CONTROLS,
    SYSTEM_ID,
    actuator_controls,
    write_step_frames,
)
from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment as E
from sitl.physics import jit
from sitl.physics import sensors as SN
from sitl.runtime.loop import (
    SEV_INFO,
    SEV_NOTICE,
    SEV_WARNING,
    SOURCE_AUTOPILOT,
    SOURCE_MAVLINK,
    SOURCE_ZENOH,
    LockstepWait,
)

DEFAULT_PORT = 4560
STEP_S = 0.004
T0_US = 1_000_000
PEER_TIMEOUT_S = 10.0
WAIT_REPORT_S = 2.0
SERVE_WINDOW_S = 0.05
TX_MAX_BYTES = 1 << 20
"""Bytes that may wait for a PX4 that does not read (its socket full) before the link is
dropped as dead: the loop never waits on a write (lockstep sends nothing new to a PX4
that does not answer; booting, this is ~40 s of sensor messages)."""

PX4_FAILABLE = {
    "imu": (*range(SN.Y_ACC, SN.Y_ACC + 3), *range(SN.Y_GYRO, SN.Y_GYRO + 3)),
    "mag": tuple(range(SN.Y_MAG, SN.Y_MAG + 3)),
    "baro": (SN.Y_BARO_PA, SN.Y_BARO_T_K, SN.Y_BARO_ALT_M),
    "airspeed": (SN.Y_DIFF_PA,),
    "rangefinder": (SN.Y_RNG_M,),
    "gps": tuple(range(SN.Y_GPS_LAT_DEG, SN.Y_GPS_VDOP + 1)),
}
"""The sensors a failure reaches: name -> indices into the readings (``sitl.physics.sensors``)."""

# fields_updated bits of HIL_SENSOR
ACCEL_BITS = 0x007
GYRO_BITS = 0x038
MAG_BITS = 0x1C0
BARO_BITS = 0x1A00  # 9, 11, 12: abs pressure, pressure altitude, temperature
DIFF_PRESS_BIT = 0x400  # 10

PLANE_1030_MIX = {
    "roll": ((5, -0.5), (6, 0.5)),
    "pitch": ((7, 1.0),),
    "yaw": ((2, 1.0),),
    "throttle": ((4, 1.0),),
    "flaps": ((3, 1.0), (8, -1.0)),
}
"""PX4's 1030_plane: {control: ((controls index, PX4 torque weight), ...)}, the mix of a
vehicle file without ``[autopilot.px4]``."""
DEFAULT_AIRFRAME = "1030_gazebo-classic_plane"

REASONS = (
    "garbage",
    "incompat_flags",
    "bad_crc",
    "unknown_id",
    "bad_length",
    "decode_error",
    "bad_value",
    "nan_controls",
    "time_backwards",
    "second_autopilot",
)

# ------------------------------------------------------------- message layouts
HIL_ACT = struct.Struct(mavlink.MAVLink_hil_actuator_controls_message.unpacker.format)
RC_CHANNELS = struct.Struct(mavlink.MAVLink_rc_channels_message.unpacker.format)
SYSTEM_TIME = struct.Struct(mavlink.MAVLink_system_time_message.unpacker.format)
ID_HIL_ACT = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS


# --------------------------------------------------------------------- instances
DISCONNECTED = "disconnected"
BOOTING = "booting"
LOCKSTEP = "lockstep"


class _Instance:
    def __init__(self, k, name, fleet, row, fleet_index, port, mix):
        self.k, self.name, self.fleet, self.row = k, name, fleet, row
        self.fleet_index, self.port, self.mix = fleet_index, port, mix
        self.listener = None
        self.conn = None
        self.peer = None
        self.rx = bytearray()
        self.tx = bytearray()  # bytes the socket had no room for yet, in order
        self.state = DISCONNECTED
        self.pending = False
        self.last_rx = -math.inf
        self.last_act_us = -1
        self.last_sent_us = 0
        self.time_offset_us = 0
        self.armed = False
        self.frozen = {}  # sensor name -> its readings when it froze
        self.hsq_interval_s = None  # HIL_STATE_QUATERNION interval, None: not asked
        self.next_hsq_t = 0.0
        self.framer = wire.Framer(SYSTEM_ID, COMPONENT_ID)
        self.connects = 0
        self.silent = False


class PX4Bridge:
    """Serves PX4's simulator port for every vehicle of ``sim`` through ``loop``."""

    def __init__(
        self,
        sim,
        loop,
        instance=0,
        host="127.0.0.1",
        base_port=DEFAULT_PORT,
        sensors=None,
        lockstep=True,
        free_speedup=1.0,
        slow_every=5,
        clock=time.monotonic,
        log=None,
        restart="reset",
    ):
        if restart not in ("reset", "continue"):
            raise ValueError(f"restart must be 'reset' or 'continue', got {restart!r}")
        self.sim, self.loop = sim, loop
        self.restart = restart
        self.instance, self.host, self.base_port = int(instance), host, int(base_port)
        self.sensors = sensors if sensors is not None else SN.Sensors(sim)
        self.lockstep = lockstep
        self.free_speedup = float(free_speedup)
        self.slow_every = max(1, int(slow_every))
        self.clock = clock
        self.log = log or (lambda text: print(f"sitl: px4: {text}", file=sys.stderr))
        vehicles = {spec.name: spec.vehicle for spec in sim.scenario.vehicles}
        self.instances = []
        for k, (name, fleet, i) in enumerate(sim.vehicles()):
            mix = vehicles[name].px4_mix or PLANE_1030_MIX
            port = self.base_port + self.instance + k if self.base_port else 0
            self.instances.append(_Instance(k, name, fleet, i, sim.fleets.index(fleet), port, mix))
        self.counters = dict.fromkeys(
            (
                "received",
                "actuator_messages",
                "steps",
                "free_steps",
                "hil_sensor",
                "hil_gps",
                "hil_state_quaternion",
                "distance_sensor",
                "rc_channels",
                "connects",
                "disconnects",
                "send_errors",
                "no_lockstep_flag",
                "compiled_steps",
                "compiled_actuators",
            ),
            0,
        )
        self.dropped = dict.fromkeys(REASONS, 0)
        self.wait = LockstepWait(self._report, clock, WAIT_REPORT_S)
        self._free_wall0 = None
        self._free_steps0 = 0
        self.opened = False
        self.print_stats = False
        self._mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._steps_since_slow = 0
        self._frames = np.zeros(FRAMES_BYTES, dtype=np.uint8)
        self._scratch = np.zeros(256, dtype=np.uint8)
        self._range_cm = [
            np.array([round(c.rng_min_m * 100), round(c.rng_max_m * 100)], dtype=np.int64)
            for c in self.sensors.configs
        ]
        # compiled (or loaded) now, not while the first PX4 frame waits
        self._write_frames = jit.bind(
            write_step_frames,
            self._frames,
            self._scratch,
            0,
            0,
            np.zeros(SN.N_Y),
            np.zeros(D.N_OUT),
            0,
            False,
            False,
            False,
            0,
            np.zeros(2, dtype=np.int64),
        )
        self._slow = False
        self._rows = None
        self._step_frame = None  # the instances' ordinary step compiled (one fleet)
        self._act_mix = None  # one vehicle: its mix for the compiled actuator read
        if one_fleet(sim, self.instances):
            rows = tuple(np.zeros(C.NU) for _ in self.instances)
            self._step_frame = jit.bind(
                SN.advance_and_measure, *lockstep_physics(sim, self.sensors, rows, 1)
            )
        if len(self.instances) == 1:
            self._act_mix = mix_table(self.instances[0].mix)
            self._act_in = np.zeros(12 + HIL_ACTUATOR_CONTROLS.size, dtype=np.uint8)
            self._act_view = memoryview(self._act_in)
            self._read_actuators = jit.bind(
                actuator_controls,
                self._act_in,
                0,
                *self._act_mix,
                C.RANGES,
                0,
                False,
                np.zeros(C.NU),
            )

    # ----------------------------------------------------------------- sockets
    def open(self):
        """Listen on every instance's TCP port; OSError (naming the port) if in use."""
        for inst in self.instances:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((self.host, inst.port))
                s.listen(4)
            except OSError as e:
                s.close()
                self.close()
                raise OSError(
                    e.errno,
                    f"TCP {self.host}:{inst.port} (PX4 instance {self.instance + inst.k}): "
                    f"{e.strerror or e}",
                ) from None
            s.setblocking(False)
            inst.listener = s
            inst.port = s.getsockname()[1]
        self.opened = True
        return [f"tcp {self.host}:{inst.port}" for inst in self.instances]

    def close(self):
        for inst in self.instances:
            self._disconnect(inst, None)
            if inst.listener is not None:
                inst.listener.close()
                inst.listener = None
        self.opened = False

    def _disconnect(self, inst, why):
        if inst.conn is not None:
            try:
                inst.conn.close()
            except OSError:
                pass
            inst.conn = None
            self.counters["disconnects"] += 1
            if why:
                self._report(f"{inst.name}: PX4 {why}", SEV_WARNING, inst.k)
        inst.state = DISCONNECTED
        inst.pending = False
        inst.rx.clear()
        inst.tx.clear()

    def _accept(self, inst):
        try:
            conn, addr = inst.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if inst.conn is not None:
            self.dropped["second_autopilot"] += 1
            self._report(
                f"{inst.name}: refused a second PX4 from {addr[0]}:{addr[1]} on TCP "
                f"{inst.port} (one is connected)",
                SEV_WARNING,
                inst.k,
            )
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        inst.conn, inst.peer = conn, addr
        inst.state = BOOTING
        inst.last_rx = self.clock()
        inst.last_act_us = -1
        inst.hsq_interval_s = None
        inst.connects += 1
        self.counters["connects"] += 1
        self._report(f"{inst.name}: PX4 connected from {addr[0]}:{addr[1]}", SEV_NOTICE, inst.k)
        if inst.connects > 1 and self.restart == "reset":
            # a new PX4 boots on the ground, as the first did
            reset_vehicle(self.sim, self.loop, self.sensors, inst.k, inst.fleet_index, inst.row)
            inst.armed = False
            self._report(
                f"{inst.name}: PX4 restarted: the vehicle is reset to its initial condition",
                SEV_WARNING,
                inst.k,
            )
        self._send_heartbeat(inst)
        self.sensors.sample()
        self._send_sensors(inst, slow=True)

    # ----------------------------------------------------------- loop hooks
    def poll(self, sim):
        self.serve(SERVE_WINDOW_S)

    def on_reset(self, sim):
        self.sensors.reset()
        self._free_wall0 = None
        for inst in self.instances:
            inst.next_hsq_t = 0.0

    def on_finish(self, sim):
        self.close()
        if self.print_stats:
            import json

            print(f"sitl: px4 {json.dumps(self.stats())}", flush=True)

    # ----------------------------------------------------------------- serving
    def serve(self, duration_s):
        """Accept, receive, step and send for ``duration_s`` of wall time; returns the
        number of physics steps made."""
        if not self.opened:
            return 0
        end = self.clock() + duration_s
        steps = 0
        while True:
            now = self.clock()
            left = end - now
            if left <= 0.0:
                break
            free = not self.lockstep or any(i.state == BOOTING for i in self.instances)
            waiting = any(i.state == DISCONNECTED for i in self.instances)
            timeout = left
            if free and not waiting:
                due = self._free_due(now)
                if due <= 0.0:
                    self._step(free=True)
                    steps += 1
                    continue
                timeout = min(left, due)
            elif self._free_wall0 is not None:
                self._free_wall0 = None
            socks, full = [], []
            for inst in self.instances:
                socks.append(inst.listener)
                if inst.conn is not None:
                    socks.append(inst.conn)
                    if inst.tx:
                        full.append(inst.conn)
            ready, room, _ = select.select(socks, full, (), timeout)
            for s in room:
                for inst in self.instances:
                    if s is inst.conn:
                        self._flush(inst)
            for s in ready:
                for inst in self.instances:
                    if s is inst.listener:
                        self._accept(inst)
                    elif s is inst.conn:
                        self._receive(inst)
            if self.lockstep and not waiting and not free:
                if all(i.pending for i in self.instances):
                    self._step(free=False)
                    steps += 1
        self._check_waiting()
        return steps

    def _free_due(self, now):
        """Wall seconds until the next free-running step is due (<= 0: now)."""
        if self._free_wall0 is None:
            self._free_wall0 = now
            self._free_steps0 = self.sim.steps
            return 0.0
        speed = self.free_speedup if not self.lockstep else 1.0  # booting: real time
        if math.isinf(speed):
            return 0.0
        k = self.sim.steps - self._free_steps0 + 1
        return self._free_wall0 + k * self.sim.dt_s / speed - now

    def _receive(self, inst):
        try:
            data = inst.conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self._disconnect(inst, f"connection error: {e}")
            return
        if not data:
            self._disconnect(inst, "closed the connection")
            return
        inst.last_rx = self.clock()
        inst.silent = False
        if self._actuators_compiled(inst, data):
            return
        inst.rx += data
        for frame in wire.split_frames(inst.rx, self._drop_bytes, stream=True):
            head = wire.Header(frame)
            reason = wire.check(frame, head)
            if reason is not None:
                self.dropped[reason] += 1
                continue
            self.counters["received"] += 1
            if head.msgid == ID_HIL_ACT:
                self._actuators(inst, wire.padded(head.payload(frame), head.msgid))
            elif head.msgid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
                self._command(inst, wire.padded(head.payload(frame), head.msgid))

    def _actuators_compiled(self, inst, data):
        """PX4's ordinary HIL_ACTUATOR_CONTROLS (``data``: exactly its one frame, nothing
        left over before it) read and mixed into the autopilot's controls row by one
        compiled call (:func:`bridge.px4_frames.actuator_controls`): the same row,
        counts and state as the ordinary path. False, with nothing done, when the bytes
        need the ordinary path (anything else, a bad CRC, NaN or clamped values, time
        going back, arming or disarming, no autopilot controls yet)."""
        n = len(data)
        if self._act_mix is None or inst.rx or inst.state != LOCKSTEP or n > len(self._act_in):
            return False
        if inst.last_act_us >= ACT_MAX_T_US:  # a time the compiled read cannot compare
            return False
        row = self.loop.arbiter.row(SOURCE_AUTOPILOT, inst.k)
        if row is None:
            return False
        self._act_view[:n] = data
        status, t_us, flags = self._read_actuators(
            self._act_in, n, *self._act_mix, C.RANGES, inst.last_act_us, inst.armed, row
        )
        if status == ACT_DECLINED:
            return False
        self.loop.arbiter.renew(SOURCE_AUTOPILOT, inst.k)  # a submission, as the ordinary one
        self.counters["received"] += 1
        self.counters["actuator_messages"] += 1
        self.counters["compiled_actuators"] += 1
        if not flags & 1:
            self.counters["no_lockstep_flag"] += 1
        inst.pending = True
        inst.last_act_us = t_us
        return True

    def _drop_bytes(self, reason, n_bytes):
        self.dropped[reason] += 1

    def _actuators(self, inst, payload):
        self.counters["actuator_messages"] += 1
        vals = HIL_ACT.unpack_from(payload)
        t_us, flags = vals[0], vals[1]
        c = vals[2:18]
        mode = vals[18]
        if not flags & 1:
            self.counters["no_lockstep_flag"] += 1
        if inst.state == BOOTING:
            inst.state = LOCKSTEP
            self._report(f"{inst.name}: PX4 in lockstep", SEV_INFO, inst.k)
        inst.pending = True
        if t_us < inst.last_act_us:
            self.dropped["time_backwards"] += 1
            return
        inst.last_act_us = t_us
        values = {}
        bad = False
        for control, terms in inst.mix.items():
            num = den = 0.0
            for idx, w in terms:
                v = c[idx]
                if not math.isfinite(v):
                    bad = True
                    num = math.nan
                    break
                num += w * v
                den += abs(w)
            if math.isfinite(num) and den > 0.0:
                if control == "brakes":
                    values["brake_left"] = values["brake_right"] = num / den
                else:
                    values[control] = num / den
        if bad:
            self.dropped["nan_controls"] += 1
        armed = bool(mode & 128)
        if armed != inst.armed:  # the parking brake: off when PX4 arms, on when it disarms
            values["parking_brake"] = 0.0 if armed else 1.0
        inst.armed = armed
        if values:
            self.loop.arbiter.submit(SOURCE_AUTOPILOT, inst.k, values)

    def _command(self, inst, payload):
        try:
            msg = mavlink.MAVLink_command_long_message.unpacker.unpack(
                payload[: mavlink.MAVLink_command_long_message.unpacker.size]
            )
        except struct.error:
            self.dropped["decode_error"] += 1
            return
        p1, p2 = msg[0], msg[1]
        command = msg[7]
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if not (math.isfinite(p1) and math.isfinite(p2)):
            self.dropped["bad_value"] += 1  # refused; the rest of the batch goes on
            result = mavlink.MAV_RESULT_DENIED
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(p1) == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                result = mavlink.MAV_RESULT_ACCEPTED
                if p2 < 0:
                    inst.hsq_interval_s = None
                else:
                    inst.hsq_interval_s = 0.02 if p2 == 0 else p2 * 1e-6
                    inst.next_hsq_t = self.sim.t_s
        ack = mavlink.MAVLink_command_ack_message(command, result, 0, 0, 0, 0)
        self._write(inst, inst.framer.message(ack))

    # ----------------------------------------------------------------- stepping
    def _step(self, free):
        self.counters["free_steps" if free else "steps"] += 1
        self._steps_since_slow += 1
        self._slow = self._steps_since_slow >= self.slow_every
        if self._slow:
            self._steps_since_slow = 0
        if not self._compiled_step():
            self.loop.advance(1)
            self.sensors.sample()
            self._send_all()

    def _compiled_step(self):
        """The instances' ordinary step in one compiled call
        (:func:`sitl.physics.sensors.advance_and_measure` through
        :meth:`sitl.runtime.loop.Loop.advance_compiled`): the same state and readings
        as :meth:`sitl.runtime.loop.Loop.advance` and :meth:`Sensors.sample`. Returns
        False, with nothing done, when the step needs the ordinary path: vehicles of
        several fleets; for any instance, another source's controls (or none yet) or a
        failure injected; the sensors' field due, the loop paused or recording."""
        if self._step_frame is None:
            return False
        sim, loop = self.sim, self.loop
        self._rows = autopilot_rows(sim, loop, self.instances)
        if self._rows is None or self.sensors.field_due((sim.steps + 1) * sim.dt_s):
            return False
        if loop.advance_compiled(1, self._run_step, self._send_all) is None:
            return False
        self.counters["compiled_steps"] += 1
        return True

    def _run_step(self, n_steps, max_frames):
        """The compiled step (under the loop's lock): (1 frame, its status bits)."""
        args = lockstep_physics(self.sim, self.sensors, self._rows, n_steps)
        return 1, self._step_frame(*args)

    def _send_all(self):
        """Every instance's sensor frames for the step just made."""
        self.wait.stepped(self.clock())
        for inst in self.instances:
            inst.pending = False
            if inst.conn is not None:
                self._send_sensors(inst, self._slow)

    def _time_us(self, inst):
        t_us = T0_US + round(self.sim.t_s * 1e6) + inst.time_offset_us
        if t_us <= inst.last_sent_us:  # the simulation was reset: time goes on
            inst.time_offset_us += inst.last_sent_us + round(self.sim.dt_s * 1e6) - t_us
            t_us = inst.last_sent_us + round(self.sim.dt_s * 1e6)
        inst.last_sent_us = t_us
        return t_us

    def _send_sensors(self, inst, slow):
        fi, i = inst.fleet_index, inst.row
        y, o = self.sensors.ys[fi][i], self.sensors.outs[fi][i]
        t_us = self._time_us(inst)
        t = self.sim.t_s
        fields = ACCEL_BITS | GYRO_BITS
        if slow:
            fields |= MAG_BITS | BARO_BITS | DIFF_PRESS_BIT
        failed = self.sim.failures[inst.k].get("sensor")
        if failed or inst.frozen:
            y = y.copy()
            fields = self._fail(inst, y, fields, failed or {})
        gps = bool(y[SN.Y_GPS_NEW] > 0.0)
        hsq = inst.hsq_interval_s is not None and t >= inst.next_hsq_t - 1e-9
        if hsq:
            inst.next_hsq_t = max(inst.next_hsq_t + inst.hsq_interval_s, t)
        step = self.sim.steps
        per_s = round(1.0 / self.sim.dt_s)
        distance = step % max(1, per_s // 20) == 0
        framer = inst.framer
        n = self._write_frames(
            self._frames,
            self._scratch,
            framer.seq,
            t_us,
            y,
            o,
            fields,
            gps,
            hsq,
            distance,
            int(t * 1000) & 0xFFFFFFFF,
            self._range_cm[fi],
        )
        framer.seq = (framer.seq + 1 + gps + hsq + distance) & 0xFF
        self.counters["hil_sensor"] += 1
        self.counters["hil_gps"] += gps
        self.counters["hil_state_quaternion"] += hsq
        self.counters["distance_sensor"] += distance
        out = [self._frames[:n].tobytes()]
        if step % max(1, per_s // 50) == 0:
            rc = self._rc(inst, t)
            if rc is not None:
                out.append(rc)
        if step % per_s == 0:
            out.append(
                framer.frame(
                    2, SYSTEM_TIME.pack(int((EPOCH_UNIX_S + t) * 1e6), int(t * 1000) & 0xFFFFFFFF)
                )
            )
            self._send_heartbeat(inst, out)
        self._write(inst, b"".join(out))

    def _fail(self, inst, y, fields, failed):
        """Apply the sensor failures (``sim.failures``, shared with Zenoh's cmd/fail) to
        the readings ``y`` (a copy of the vehicle's row, changed in place); returns the
        HIL_SENSOR fields that still carry news. Dead: the IMU reads zeros, the pitot
        zero (blocked), the rangefinder no return, the GPS no fix (0 satellites), and the
        magnetometer and barometer stop updating (their fields_updated bits cleared).
        Frozen: a sensor repeats its readings from when it froze."""
        for name, index in PX4_FAILABLE.items():
            mode = failed.get(name)
            if mode is None:
                inst.frozen.pop(name, None)
            elif mode == "frozen":
                held = inst.frozen.setdefault(name, [y[j] for j in index])
                for j, v in zip(index, held, strict=True):
                    y[j] = v
            elif name in ("mag", "baro"):
                fields &= ~(MAG_BITS if name == "mag" else BARO_BITS)
            elif name == "gps":
                y[SN.Y_GPS_FIX] = y[SN.Y_GPS_SATS] = 0.0
            else:
                for j in index:
                    y[j] = -1.0 if name == "rangefinder" else 0.0
        return fields

    def _rc(self, inst, t):
        """RC_CHANNELS from a live pilot source below the autopilot, or None."""
        for source in (SOURCE_MAVLINK, SOURCE_ZENOH):
            row = self.loop.arbiter.live(source, inst.k)
            if row is None:
                continue
            pitch, roll, yaw = row[C.U_PITCH], row[C.U_ROLL], row[C.U_YAW]
            thr = row[C.U_THROTTLE]
            ch = [
                _pwm(1500 + 500 * roll),
                _pwm(1500 - 500 * pitch),
                _pwm(1000 + 1000 * thr),
                _pwm(1500 + 500 * yaw),
            ] + [0] * 14
            self.counters["rc_channels"] += 1
            payload = RC_CHANNELS.pack(int(t * 1000) & 0xFFFFFFFF, *ch, 4, 255)
            return inst.framer.frame(65, payload)
        return None

    def _send_heartbeat(self, inst, out=None):
        hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
        )
        frame = inst.framer.message(hb)
        if out is not None:
            out.append(frame)
        else:
            self._write(inst, frame)

    def _write(self, inst, data):
        """Send ``data`` without waiting: what the socket has no room for waits in
        ``inst.tx`` (sent first, when select says there is room); more than
        TX_MAX_BYTES waiting drops the link."""
        if inst.conn is None:
            return
        if inst.tx:
            inst.tx += data
        else:
            try:
                sent = inst.conn.send(data)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as e:
                self.counters["send_errors"] += 1
                self._disconnect(inst, f"send failed: {e}")
                return
            if sent < len(data):
                inst.tx += data[sent:]
        if len(inst.tx) > TX_MAX_BYTES:
            self.counters["send_errors"] += 1
            self._disconnect(inst, f"reads nothing: {len(inst.tx)} bytes wait to be sent")

    def _flush(self, inst):
        """Send what waits in ``inst.tx`` as far as the socket takes it."""
        try:
            sent = inst.conn.send(inst.tx)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self.counters["send_errors"] += 1
            self._disconnect(inst, f"send failed: {e}")
            return
        del inst.tx[:sent]

    # ---------------------------------------------------------------- waiting
    def _check_waiting(self):
        now = self.clock()
        for inst in self.instances:
            silent = now - inst.last_rx
            if inst.conn is not None and silent > PEER_TIMEOUT_S and not inst.silent:
                inst.silent = True  # reported once; the connection is kept (PX4 does not
                # reconnect), a PX4 that exits closes it
                self._report(f"{inst.name}: PX4 silent for {silent:.1f} s", SEV_WARNING, inst.k)
        stalled = any(i.state == DISCONNECTED for i in self.instances) or (
            self.lockstep
            and all(i.state == LOCKSTEP for i in self.instances)
            and not all(i.pending for i in self.instances)
        )
        if stalled:
            self.wait.stalled(now, self._waiting_for)

    def _waiting_for(self):
        who = ", ".join(
            f"instance {self.instance + i.k} (TCP {i.port}, {i.state})"
            for i in self.instances
            if i.state == DISCONNECTED or not i.pending
        )
        return f"lockstep waiting for PX4 {who}"

    def _report(self, text, severity=SEV_INFO, vehicle=None):
        with self.loop.lock:
            self.loop.report(f"px4: {text}", severity, vehicle)

    def stats(self):
        return {
            **self.counters,
            **self.wait.stats(),
            "dropped": dict(self.dropped),
            "instances": [
                {"vehicle": i.name, "port": i.port, "state": i.state, "connects": i.connects}
                for i in self.instances
            ],
        }


def mix_table(mix):
    """``mix`` ({control: ((PX4 control index, weight), ...)}) as the arrays of
    :func:`bridge.px4_frames.actuator_controls`: per control (M, 3) int64 (its index, a
    second index or -1 (``brakes`` drives both wheel brakes), its number of terms), and
    the terms (T, 2) float64 (PX4 control index, weight), in order."""
    controls, terms = [], []
    for control, pairs in mix.items():
        if control == "brakes":
            j = (C.U_BRAKE_LEFT, C.U_BRAKE_RIGHT)
        else:
            j = (C.NAMES[control], -1)
        controls.append((*j, len(pairs)))
        terms.extend((float(idx), float(w)) for idx, w in pairs)
    return (
        np.array(controls, dtype=np.int64).reshape(-1, 3),
        np.array(terms, dtype=np.float64).reshape(-1, 2),
    )


def _pwm(v):
    return min(max(round(v), 800), 2200)


# ----------------------------------------------------------------- command line
def add_arguments(parser):
    """``sitl run`` options of the PX4 simulator bridge."""
    g = parser.add_argument_group("PX4 simulator_mavlink bridge (bridge/px4.py)")
    g.add_argument(
        "--px4",
        action="store_true",
        help="serve PX4's simulator port (TCP 4560 + instance), lockstep on its actuators",
    )
    g.add_argument(
        "--px4-free-run",
        action="store_true",
        help="do not lockstep: run in real time (x --speedup) and apply actuators as they come",
    )
    g.add_argument(
        "--px4-restart",
        choices=("reset", "continue"),
        default="reset",
        help="on a PX4 restart: reset its vehicle (default) or fly on",
    )
    g.add_argument(
        "--px4-bind",
        default="127.0.0.1",
        metavar="HOST",
        help="address the simulator ports bind (default 127.0.0.1)",
    )
    add_instance_argument(parser)


def airframe_of(vehicle):
    """(SYS_AUTOSTART number, PX4_SIM_MODEL) of the vehicle's PX4 airframe, named as
    PX4's ROMFS airframe file ``<number>_<model>`` (e.g. 1030_gazebo-classic_plane)."""
    name = vehicle.px4_airframe or DEFAULT_AIRFRAME
    number, _, model = name.partition("_")
    return int(number), model


def start_of(sim, k=0):
    """(lat_deg, lon_deg, alt_m, heading_deg) where vehicle k starts: its position, the
    field elevation of the scenario (E_H0_M) and its heading (call before the first
    step)."""
    p = sim.env.params
    _name, fleet, i = sim.vehicles()[k]
    out = sim.outputs()[sim.fleets.index(fleet)][1][i]
    return (
        float(out[D.O_LAT_DEG]),
        float(out[D.O_LON_DEG]),
        float(p[E.E_H0_M]),
        float(out[D.O_YAW_DEG] % 360.0),
    )


def start_lines(i, vehicle, start):
    """What to start PX4 instance i for ``vehicle`` with: the environment and its
    parameter file (one line, ``PX4_SYS_AUTOSTART=<n> PX4_SIM_MODEL=<name>
    params=<file>``), the command, and where the airplane starts."""
    autostart, model = airframe_of(vehicle)
    params = vehicle.autopilot_params("px4")
    where = params if params is not None else f"none (no {vehicle.file.stem}.px4.params)"
    return [
        f"PX4_SYS_AUTOSTART={autostart} PX4_SIM_MODEL={model} params={where}",
        f"start PX4 with that environment in a working folder of its own: "
        f"build/px4_sitl_default/bin/px4 -i {i} -d build/px4_sitl_default/etc; then load "
        f"the parameters: sitl px4-params {where if params is not None else '<file>'} "
        f"--instance {i}",
        f"--home {home_text(start)}",
    ]


def attach(args, loop, sim):
    """If ``--px4`` was given: set the 4 ms physics step, listen, hook the bridge into
    the loop and print how to start PX4. Returns the bridge, or None; raises OSError
    when a port is in use."""
    if not getattr(args, "px4", False):
        return None

    if getattr(args, "ardupilot", False):
        raise ValueError("--px4 and --ardupilot cannot be used together")
    quiet_mavlink_for_autopilot(args)
    set_physics_step(sim, loop, STEP_S)
    speed = getattr(args, "speedup", 1.0)
    bridge = PX4Bridge(
        sim,
        loop,
        instance=getattr(args, "instance", 0),
        host=args.px4_bind,
        lockstep=not args.px4_free_run,
        free_speedup=speed,
        restart=args.px4_restart,
    )
    made = bridge.open()
    bridge.print_stats = True
    loop.lockstep = True  # the bridge paces the physics, locked or free
    loop.inputs.append(bridge)
    mode = "free running" if args.px4_free_run else "lockstep"
    print(f"sitl: PX4 simulator bridge, {mode}, physics step {sim.dt_s:.6g} s", flush=True)
    vehicles = {spec.name: spec.vehicle for spec in sim.scenario.vehicles}
    for inst, where in zip(bridge.instances, made, strict=True):
        i = bridge.instance + inst.k
        for line in start_lines(i, vehicles[inst.name], start_of(sim, inst.k)):
            print(f"sitl: px4 instance {i} ({inst.name}) on {where}: {line}", flush=True)
    return bridge
