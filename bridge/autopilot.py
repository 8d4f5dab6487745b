"""What both autopilot bridges (``bridge.ardupilot``, ``bridge.px4``) share: the physics
step fitted to the autopilot's frame, the wait for its next frame, a vehicle put back
under a restarted autopilot, the home as the autopilots write it, sitl's own MAVLink
endpoint quieted while an autopilot talks to the ground station, and the
``--instance`` option."""

import argparse
import math
import socket
import struct
import time

from sitl.physics import state as S
from sitl.runtime.loop import SOURCE_AUTOPILOT


def set_physics_step(sim, loop, frame_s):
    """Make the physics step ``frame_s / k`` for the smallest k giving a step no longer
    than the scenario's, so that one autopilot frame is exactly k steps. Only before the
    first step (the clock is steps x step). Sampled outputs (the CSV log) keep their
    simulated period. Returns k (steps per frame)."""
    dt0 = sim.dt_s
    k = max(1, math.ceil(frame_s / dt0 - 1e-9))
    dt = frame_s / k
    if sim.steps != 0 or abs(dt - dt0) <= 1e-12 * dt0:
        return max(1, round(frame_s / dt0))
    sim.dt_s = dt
    if loop is not None:
        loop.dt_s = dt
        for h in loop.outputs:
            every = getattr(h, "every_steps", None)
            if every:
                h.every_steps = max(1, round(every * dt0 / dt))
    return k


def one_fleet(sim, instances):
    """True when the autopilot ``instances`` (each with ``k``, ``fleet_index`` and
    ``row``) fly vehicles 0..K-1 of the simulation's only fleet: what
    :func:`lockstep_physics` serves."""
    return len(sim.fleets) == 1 and all(
        inst.fleet_index == 0 and inst.row == inst.k for inst in instances
    )


def autopilot_rows(sim, loop, instances):
    """The autopilots' controls rows (a tuple, one (NU,) array per instance, from the
    control arbiter, written in place by a compiled frame), or None when an instance
    has a failure injected, another source flies its vehicle, or it has submitted no
    controls yet: then the frame takes the ordinary path."""
    rows = []
    for inst in instances:
        if sim.failures[inst.k] or loop.arbiter.active[inst.k] != SOURCE_AUTOPILOT:
            return None
        row = loop.arbiter.row(SOURCE_AUTOPILOT, inst.k)
        if row is None:
            return None
        rows.append(row)
    return tuple(rows)


def lockstep_physics(sim, sensors, rows, n_steps):
    """The arguments of :func:`sitl.physics.sensors.advance_and_measure` for a
    simulation of one fleet (``sim.fleets[0]``) read by ``sensors`` (a
    :class:`sitl.physics.sensors.Sensors`): the controls ``rows`` (a tuple of (NU,)
    arrays, one per vehicle from row 0), n_steps of the physics step, the readings into
    ``sensors``' arrays."""
    f = sim.fleets[0]
    return (
        rows,
        f.x,
        f.u,
        f.dx_prev,
        f.model,
        sim.env,
        float(sim.dt_s),
        int(n_steps),
        int(sim.method),
        int(sim.normalize_every),
        sensors.outs[0],
        sensors.mag_ned[0],
        sensors.params[0],
        sensors.states[0],
        sensors.ys[0],
    )


SPIN_S = 0.0004
"""Longest busy wait (wall s) for an autopilot's next frame, when its last one came
sooner than this after the reply."""


def set_receive_timeout(sock, timeout_s):
    """Make ``sock`` blocking, with a receive the kernel times out after ``timeout_s``
    (SO_RCVTIMEO: it raises BlockingIOError). A Python timeout would poll before every
    receive and every send: two more system calls a frame."""
    sock.settimeout(None)
    timeval = struct.pack("@ll", int(timeout_s), round((timeout_s % 1.0) * 1e6))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, timeval)


class FrameWait:
    """Waits for an autopilot's next frame on ``sock`` (made blocking with a receive
    timeout, :func:`set_receive_timeout`), busy-polling for up to SPIN_S first while
    the frames come sooner than that (an autopilot faster than real time, in lockstep).

    A process that sleeps until the frame arrives wakes on a cold core: measured with the
    real ArduPlane at ``--speedup 100``, sitl's part of a frame (from the servo packet
    to the reply) took 30 us when it slept and 13.5 us when it polled. Frames that come
    further apart than SPIN_S (an autopilot in real time) are waited for asleep, at no
    CPU cost. ``spins`` and ``sleeps`` count the two kinds of wait."""

    def __init__(self, sock, timeout_s, clock=time.perf_counter):
        set_receive_timeout(sock, timeout_s)
        self.sock = sock
        self.clock = clock
        self.spin = False
        self.spins = self.sleeps = 0

    def recv_into(self, buf):
        """(nbytes, address) of the next datagram into ``buf``, or None when the timeout
        passed. Other OSErrors pass on."""
        sock, clock = self.sock, self.clock
        if self.spin:
            end = clock() + SPIN_S
            while True:
                try:
                    got = sock.recvfrom_into(buf, 0, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    if clock() < end:
                        continue
                    break
                self.spins += 1
                return got
        t0 = clock()
        try:
            got = sock.recvfrom_into(buf)
        except BlockingIOError:
            self.spin = False
            return None
        self.sleeps += 1
        self.spin = clock() - t0 < SPIN_S
        return got


def reset_vehicle(sim, loop, sensors, k, fleet_index, row):
    """Put vehicle k (row ``row`` of fleet ``fleet_index``) back to its initial condition
    (state, controls, sensors) while the simulation clock and the other vehicles go on:
    an autopilot restarted under it. The dead autopilot's last controls are forgotten."""
    loop.arbiter.forget(SOURCE_AUTOPILOT, k)
    with loop.lock:
        f = sim.fleets[fleet_index]
        f.x[row] = f.x0[row]
        f.x[row, S.TIME] = sim.t_s
        f.x[row, S.STEP] = sim.steps
        f.dx_prev[row] = 0.0
        f.u[row] = f.u0[row]
        sensors.reset(fleet_index, row)


def home_text(home):
    """ArduPilot's ``LAT,LON,ALT,HDG`` (--home, --custom-location) of (lat_deg, lon_deg,
    alt_m, heading_deg)."""
    return "{:.7f},{:.7f},{:.2f},{:.1f}".format(*home)


def quiet_mavlink_for_autopilot(args):
    """With an autopilot attached, the ground station talks to the autopilot: sitl's own
    MAVLink endpoint sends to no ground station unless --gcs is given, and its default
    listening ports (5762/5763, which ArduPilot's SERIAL1/2 use) are turned off."""
    if getattr(args, "gcs", "absent") is None:
        args.gcs = []
    if getattr(args, "mavlink_tcp_listen", None) == 5762:
        args.mavlink_tcp_listen = None
    if getattr(args, "mavlink_udp_listen", None) == 5763:
        args.mavlink_udp_listen = None


def _instance(text):
    """An autopilot instance: an integer from 0 (its ports are the base ports plus it)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: an instance is an integer from 0")
    return value


def add_instance_argument(parser):
    """``--instance I``: the autopilot instance of the first vehicle (once per parser)."""
    if not any(a.dest == "instance" for a in parser._actions):
        parser.add_argument(
            "--instance",
            type=_instance,
            default=0,
            metavar="I",
            help="autopilot instance of the first vehicle (ArduPilot -I, PX4 -i)",
        )
