"""Frame rates of the real autopilots in lockstep, for `sitl bench`.

Each autopilot is measured twice in one run: against sitl (one trimmed C172, the bridge
and the physics, as ``sitl run --ardupilot`` / ``--px4`` serve it), and against a
constant-state responder (the least a simulator can do per frame: answer at once with
readings that never change). The second is the autopilot's own ceiling on this machine;
their ratio is how much of it sitl leaves to the autopilot.

- ArduPlane: ``--model JSON --speedup 100`` with the C172's parameter file at its
  SIM_RATE_HZ (or another rate given), sitl's physics step one frame; a frame is one
  servo packet and its JSON reply (SIM_RATE_HZ frames per simulated second).
- PX4: a ``px4_sitl_default`` build, airframe 1030, stock parameters; a frame is one
  HIL_SENSOR (4 ms) and its HIL_ACTUATOR_CONTROLS, with HIL_GPS at 10 Hz,
  DISTANCE_SENSOR at 20 Hz, HIL_STATE_QUATERNION at the rate PX4 asks for (its
  SET_MESSAGE_INTERVAL) and SYSTEM_TIME and HEARTBEAT at 1 Hz: the responder sends
  what sitl sends, so that PX4 does the same work against both.

The autopilots run as instance :data:`INSTANCE` (ArduPlane UDP 9072, TCP 5830; PX4
TCP 4567), clear of a simulator a user runs on the default instance. Frames are counted
over ``seconds`` of wall time after ``WARM_S`` from the first frame (boot). On a machine
with few cores the autopilot and the simulator share them, so a frame's CPU time on
either side (``px4_cpu_us_per_frame``) costs frames.
"""

import math
import os
import resource
import socket
import tempfile
import threading
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from bridge import ardupilot as AP
from bridge import mavlink_wire as wire
from bridge import px4 as PX
from bridge import px4_frames as PF
from bridge.autopilot import FrameWait, set_physics_step
from sitl.physics import sensors as SN
from sitl.runtime import loop as L
from sitl.runtime import scenario, vehicle_file
from sitl.runtime.sim import Simulation
from sitl.tools.mission import Procs

INSTANCE = 7
WARM_S = 2.0
"""Wall seconds after the first frame before frames are counted (the autopilot boots)."""
BOOT_TIMEOUT_S = 60.0


class _Autopilot:
    """One autopilot process (:class:`sitl.tools.mission.Procs`: its own folder, session
    and log), watched while its frames are counted: it must not exit, and the count must
    be over within BOOT_TIMEOUT_S + WARM_S + ``seconds`` of its start."""

    def __init__(self, argv, cwd, seconds, env=None):
        self.log_path = Path(cwd) / "autopilot.log"
        self._procs = Procs()
        self.proc = self._procs.start(argv, self.log_path, cwd=cwd, env=env)
        self.end = time.monotonic() + BOOT_TIMEOUT_S + WARM_S + seconds

    def check(self, waiting_for):
        """Raise if the process has exited, or (TimeoutError, ``waiting_for``) if the
        time is up."""
        if self.proc.poll() is not None:
            raise RuntimeError(
                f"{self.proc.args[0]} exited ({self.proc.returncode}); see {self.log_path}"
            )
        if time.monotonic() > self.end:
            raise TimeoutError(f"{waiting_for}; see {self.log_path}")

    def close(self):
        self._procs.kill(self.proc)


def _drain_tcp(port, stop):
    """Connect to ArduPlane's SERIAL0 (TCP ``port``; it waits for a connection before it
    runs) and read and discard what it sends until ``stop`` is set."""
    end = time.monotonic() + BOOT_TIMEOUT_S
    while not stop.is_set() and time.monotonic() < end:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=0.5)
            break
        except OSError:
            time.sleep(0.2)
    else:
        return
    with s:
        s.settimeout(0.2)
        while not stop.is_set():
            try:
                if not s.recv(65536):
                    return
            except TimeoutError:
                continue
            except OSError:
                return


def _cpu_s(pid=None):
    """CPU seconds (user + system) used so far by this process (every thread), or by
    process ``pid`` (every thread; Linux's /proc)."""
    if pid is None:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Counter:
    """Frames counted from WARM_S after the first one, for ``seconds`` of wall time;
    with ``pid`` (the autopilot's), also the CPU time per counted frame of this process
    (``cpu_us``, us) and of the autopilot (``autopilot_cpu_us``)."""

    def __init__(self, seconds, pid=None):
        self.seconds = seconds
        self.pid = pid
        self.first = self.t0 = None
        self.n0 = 0
        self.cpu_us = self.autopilot_cpu_us = math.nan

    def _cpu(self):
        return (_cpu_s(), _cpu_s(self.pid)) if self.pid is not None else (0.0, 0.0)

    def done(self, frames, now):
        """True once the window is over; ``frames`` is the running frame count."""
        if frames == 0:
            return False
        if self.first is None:
            self.first = now
        if self.t0 is None and now - self.first >= WARM_S:
            self.t0, self.n0, self.cpu0 = now, frames, self._cpu()
        if self.t0 is not None and now - self.t0 >= self.seconds:
            n = frames - self.n0
            self.rate = n / (now - self.t0)
            if self.pid is not None and n > 0:
                ours, autopilot = (b - a for a, b in zip(self.cpu0, self._cpu(), strict=True))
                self.cpu_us, self.autopilot_cpu_us = ours / n * 1e6, autopilot / n * 1e6
            return True
        return False


def _scenario(folder):
    from sitl.tools.bench import fleet_scenario

    return Simulation(scenario.load(str(fleet_scenario(1, folder))))


# ----------------------------------------------------------------------- ArduPlane
def _c172_rate_hz(rate_hz):
    """rate_hz, or when None the SIM_RATE_HZ of the C172's ArduPlane file."""
    return AP.sim_rate_hz(vehicle_file.load("c172")) if rate_hz is None else rate_hz


def _arduplane(binary, folder, tag, home, seconds, rate_hz):
    """ArduPlane with the C172's parameter file, then SIM_RATE_HZ = rate_hz."""
    cwd = Path(folder) / f"arduplane-{tag}"
    cwd.mkdir()
    params = [
        str(vehicle_file.load("c172").autopilot_params("arduplane")),
        str(AP.write_sim_rate(cwd, rate_hz)),
    ]
    argv = [binary, "--model", "JSON:127.0.0.1", f"-I{INSTANCE}", "--home", home]
    argv += ["--defaults", ",".join(params), "--speedup", "100", "-w"]
    ap = _Autopilot(argv, cwd, seconds)
    stop = threading.Event()
    port = 5760 + AP.PORT_STRIDE * INSTANCE
    threading.Thread(target=_drain_tcp, args=(port, stop), daemon=True).start()
    return ap, stop


def arduplane_on_sitl(binary, seconds, folder, rate_hz=None):
    """The real ArduPlane at SIM_RATE_HZ ``rate_hz`` (default the C172 file's) against
    sitl (one C172, in flight, one physics step a frame): its :class:`_Counter` (frames
    per second ``rate``, CPU time per frame of sitl and of ArduPlane), the last JSON
    reply and the home it was started from."""
    rate_hz = _c172_rate_hz(rate_hz)
    sim = _scenario(folder)
    loop = L.Loop(sim, lockstep=True)
    set_physics_step(sim, loop, 1.0 / rate_hz)
    bridge = AP.ArduPilotBridge(sim, loop, instance=INSTANCE, log=lambda text: None)
    bridge.open()
    home = AP.home_text(AP.home_of(sim))
    ap, stop = _arduplane(binary, folder, f"sitl-{rate_hz}", home, seconds, rate_hz)
    counter = _Counter(seconds, ap.proc.pid)
    try:
        while not counter.done(bridge.counters["frames"], time.monotonic()):
            ap.check("ArduPlane sent no frames")
            bridge.serve(0.05)
        return counter, bridge.instances[0].reply, home
    finally:
        stop.set()
        ap.close()
        bridge.close()


def arduplane_ceiling(binary, seconds, folder, reply, home, rate_hz=None):
    """The :class:`_Counter` of the same ArduPlane (from ``home``, SIM_RATE_HZ
    ``rate_hz``, default the C172 file's) against a constant-state responder: each servo
    packet answered at once with ``reply`` (a JSON reply of sitl's), only its timestamp
    advanced by one frame; it waits for the packets as the bridge does
    (:class:`bridge.autopilot.FrameWait`)."""
    rate_hz = _c172_rate_hz(rate_hz)
    rest = reply[reply.index(b',"imu"') :]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", AP.DEFAULT_PORT + AP.PORT_STRIDE * INSTANCE))
    wait = FrameWait(sock, 0.05)  # waits as the bridge does
    buf = bytearray(2048)
    ap, stop = _arduplane(binary, folder, f"ceiling-{rate_hz}", home, seconds, rate_hz)
    counter = _Counter(seconds, ap.proc.pid)
    frames, last, t_s = 0, None, 0.0
    try:
        while not counter.done(frames, time.monotonic()):
            ap.check("ArduPlane sent no frames")
            got = wait.recv_into(buf)
            if got is None:
                continue
            addr = got[1]
            _magic, rate, count = AP.HEADER.unpack_from(buf, 0)
            if count != last:
                last = count
                frames += 1
                t_s += 1.0 / rate
            sock.sendto(b'\n{"timestamp":%.6f' % t_s + rest, addr)
        return counter
    finally:
        stop.set()
        ap.close()
        sock.close()


def arduplane_frames(binary, seconds, folder, rate_hz=None):
    """(:class:`_Counter` against sitl, against the constant-state responder) of the
    real ArduPlane at SIM_RATE_HZ ``rate_hz`` (default the C172 file's), measured one
    after the other (:func:`arduplane_on_sitl`, :func:`arduplane_ceiling`)."""
    on_sitl, reply, home = arduplane_on_sitl(binary, seconds, folder, rate_hz)
    return on_sitl, arduplane_ceiling(binary, seconds, folder, reply, home, rate_hz)


# ----------------------------------------------------------------------------- PX4
def _px4(build, folder, tag, seconds):
    cwd = Path(folder) / f"px4-{tag}"
    cwd.mkdir()
    autostart, model = PX.airframe_of(vehicle_file.load("c172"))
    env = dict(os.environ, PX4_SYS_AUTOSTART=str(autostart), PX4_SIM_MODEL=model)
    build = Path(build)
    argv = [str(build / "bin" / "px4"), "-i", str(INSTANCE), "-d", str(build / "etc")]
    return _Autopilot(argv, cwd, seconds, env)


def px4_on_sitl(build, seconds, folder):
    """The real PX4 against sitl (one C172, in flight), frames counted from lockstep on.
    Returns its :class:`_Counter` (rate, CPU per frame) and one step's readings (for
    the ceiling)."""
    sim = _scenario(folder)
    loop = L.Loop(sim, lockstep=True)
    set_physics_step(sim, loop, PX.STEP_S)
    bridge = PX.PX4Bridge(sim, loop, instance=INSTANCE, log=lambda text: None)
    bridge.open()
    ap = _px4(build, folder, "sitl", seconds)
    counter = _Counter(seconds, ap.proc.pid)
    try:
        while not counter.done(bridge.counters["steps"], time.monotonic()):
            ap.check("PX4 reached no lockstep")
            bridge.serve(0.05)
        return counter, bridge.sensors.ys[0][0].tolist()
    finally:
        ap.close()
        bridge.close()


def _px4_frames(framer, y, t_us, step, hsq):
    """The frames a constant-state simulator sends PX4 at step ``step`` (time t_us):
    HIL_SENSOR (magnetometer and barometer every 5th), HIL_GPS every 25th,
    DISTANCE_SENSOR every 12th, HIL_STATE_QUATERNION when ``hsq``, SYSTEM_TIME and
    HEARTBEAT every 250th, the readings always ``y``."""
    fields = PX.ACCEL_BITS | PX.GYRO_BITS
    if step % 5 == 0:
        fields |= PX.MAG_BITS | PX.BARO_BITS | PX.DIFF_PRESS_BIT
    sensor = PF.HIL_SENSOR.pack(
        t_us,
        *y[SN.Y_ACC : SN.Y_ACC + 3],
        *y[SN.Y_GYRO : SN.Y_GYRO + 3],
        *y[SN.Y_MAG : SN.Y_MAG + 3],
        y[SN.Y_BARO_PA] * 0.01,
        y[SN.Y_DIFF_PA] * 0.01,
        y[SN.Y_BARO_ALT_M],
        y[SN.Y_BARO_T_K] - 273.15,
        fields,
        0,
    )
    out = [framer.frame(mavlink.MAVLINK_MSG_ID_HIL_SENSOR, sensor)]
    if step % 25 == 0:
        gps = PF.HIL_GPS.pack(
            PX.EPOCH_UNIX_S * 1_000_000 + t_us,
            round(y[SN.Y_GPS_LAT_DEG] * 1e7),
            round(y[SN.Y_GPS_LON_DEG] * 1e7),
            round(y[SN.Y_GPS_ALT_M] * 1000.0),
            80,
            120,
            0,
            0,
            0,
            0,
            65535,
            3,
            10,
            0,
            0,
        )
        out.append(framer.frame(mavlink.MAVLINK_MSG_ID_HIL_GPS, gps))
    if step % 12 == 0:
        t_ms = t_us // 1000 & 0xFFFFFFFF
        distance = PF.DISTANCE.pack(t_ms, 20, 1000, 1001, 0, 0, 25, 255, *[0.0] * 6, 0)
        out.append(framer.frame(mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, distance))
    if hsq:
        lat, lon = round(y[SN.Y_GPS_LAT_DEG] * 1e7), round(y[SN.Y_GPS_LON_DEG] * 1e7)
        alt_mm = round(y[SN.Y_GPS_ALT_M] * 1000.0)
        q_rates = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        hsq = PF.HIL_STATE_Q.pack(t_us, *q_rates, lat, lon, alt_mm, 0, 0, 0, 0, 0, 0, 0, -1000)
        out.append(framer.frame(mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, hsq))
    if step % 250 == 0:
        t_s = (t_us - PX.T0_US) * 1e-6
        system_time = PX.SYSTEM_TIME.pack(
            int((PX.EPOCH_UNIX_S + t_s) * 1e6), int(t_s * 1000) & 0xFFFFFFFF
        )
        out.append(framer.frame(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, system_time))
        heartbeat = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
        )
        out.append(framer.message(heartbeat))
    return b"".join(out)


def _hsq_interval(framer, conn, head, frame):
    """A COMMAND_LONG from PX4 answered as the bridge answers it: SET_MESSAGE_INTERVAL of
    HIL_STATE_QUATERNION gives its period in microseconds (None: stop), anything else
    False."""
    msg = mavlink.MAVLink_command_long_message.unpacker.unpack(
        wire.padded(head.payload(frame), head.msgid)
    )
    p1, p2, command = msg[0], msg[1], msg[7]
    if command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL or int(p1) != 115:
        return False
    ack = mavlink.MAVLink_command_ack_message(command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 0, 0)
    conn.sendall(framer.message(ack))
    if p2 < 0:
        return None
    return 20_000 if p2 == 0 else round(p2)


def px4_ceiling(build, seconds, folder, y):
    """The same PX4 against a constant-state responder (its :class:`_Counter`): readings
    ``y`` (one step of sitl's) at every step, the next step sent as soon as PX4's
    HIL_ACTUATOR_CONTROLS for the last one arrives (before that, while PX4 boots, at
    4 ms of wall time per step)."""
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", PX.DEFAULT_PORT + INSTANCE))
    listener.listen(1)
    listener.settimeout(0.05)
    ap = _px4(build, folder, "ceiling", seconds)
    framer = wire.Framer(PX.SYSTEM_ID, PX.COMPONENT_ID)
    step_us = round(PX.STEP_S * 1e6)
    counter = _Counter(seconds, ap.proc.pid)
    conn = None
    try:
        while conn is None:
            ap.check("PX4 did not connect")
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(PX.STEP_S)
        buf = bytearray()
        step, lockstep, frames = 0, False, 0
        hsq_us = next_hsq_us = None  # HIL_STATE_QUATERNION's period, once PX4 asks
        conn.sendall(_px4_frames(framer, y, PX.T0_US, step, False))
        while not counter.done(frames, time.monotonic()):
            ap.check("PX4 reached no lockstep")
            answered = False
            try:
                data = conn.recv(65536)
                if not data:
                    raise RuntimeError(f"PX4 closed its simulator link; see {ap.log_path}")
                buf += data
                for frame in wire.split_frames(buf, lambda reason, n_bytes: None, True):
                    head = wire.Header(frame)
                    if head.msgid == PX.ID_HIL_ACT:
                        answered = True
                    elif head.msgid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
                        asked = _hsq_interval(framer, conn, head, frame)
                        if asked is not False:
                            hsq_us, next_hsq_us = asked, PX.T0_US + step * step_us
            except TimeoutError:
                pass
            lockstep = lockstep or answered
            if answered or not lockstep:
                step += 1
                frames += lockstep
                t_us = PX.T0_US + step * step_us
                hsq = hsq_us is not None and t_us >= next_hsq_us
                if hsq:  # as the bridge schedules it
                    next_hsq_us = max(next_hsq_us + hsq_us, t_us)
                conn.sendall(_px4_frames(framer, y, t_us, step, hsq))
        return counter
    finally:
        if conn is not None:
            conn.close()
        listener.close()
        ap.close()


def measure(seconds, arduplane=None, px4_build=None):
    """The real autopilots' figures (see the module docstring) as a dict: for each of
    ``arduplane`` (a binary) and ``px4_build`` (a px4_sitl_default folder) that is
    given, frames per second against sitl, against the constant-state responder, and
    their ratio, and the CPU time per frame (us, user + system, every thread) of sitl
    and of the autopilot against sitl, and of the responder and of the autopilot
    against it."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="sitl-bench-") as folder:
        if arduplane:
            on_sitl, ceiling = arduplane_frames(arduplane, seconds, folder)
            out["arduplane_json_frames_per_s"] = on_sitl.rate
            out["arduplane_ceiling_frames_per_s"] = ceiling.rate
            ratio = on_sitl.rate / ceiling.rate if ceiling.rate > 0 else math.nan
            out["arduplane_vs_ceiling"] = ratio
            out["arduplane_cpu_us_per_frame"] = _cpu_figures(on_sitl, ceiling, "arduplane")
        if px4_build:
            on_sitl, y = px4_on_sitl(px4_build, seconds, folder)
            ceiling = px4_ceiling(px4_build, seconds, folder, y)
            out["px4_frames_per_s"] = on_sitl.rate
            out["px4_ceiling_frames_per_s"] = ceiling.rate
            out["px4_vs_ceiling"] = on_sitl.rate / ceiling.rate if ceiling.rate > 0 else math.nan
            out["px4_cpu_us_per_frame"] = _cpu_figures(on_sitl, ceiling, "px4")
    return out


def _cpu_figures(on_sitl, ceiling, name):
    """CPU time per frame (us) of sitl and the autopilot against it, and of the
    responder and the autopilot against it."""
    return {
        "sitl": on_sitl.cpu_us,
        f"{name}_on_sitl": on_sitl.autopilot_cpu_us,
        "responder": ceiling.cpu_us,
        f"{name}_on_responder": ceiling.autopilot_cpu_us,
    }
