"""Benchmark of the real-time loop (not a test: prints figures, asserts nothing).

1. In process, at 1x for ``--seconds`` (default 60) with the MAVLink endpoint and a
   ground station (pymavlink, in a thread, sending heartbeats and MANUAL_CONTROL at
   20 Hz): the frame-period error (wall period minus simulated period / speedup) p50 and
   p99, the frame start's lateness against its deadline, and the clock's drift from wall
   time at the end.
2. ``sitl run --speedup 20`` in a subprocess with a ground station attached over TCP
   (reading everything, sending heartbeats and MANUAL_CONTROL): the speedup achieved,
   from the simulator's time_boot_ms against the wall clock, and as ``sitl`` reports it.
3. The same at ``--speedup max``.

    .venv/bin/python bench/bench_loop.py [--seconds 60] [--speedup 20] [--fast-seconds 200]
"""

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402

from bridge.mavlink import MavlinkBridge  # noqa: E402
from sitl.physics import controls as C  # noqa: E402
from sitl.physics import environment  # noqa: E402
from sitl.physics import state as S  # noqa: E402
from sitl.runtime import scenario, trim, vehicle_file  # noqa: E402
from sitl.runtime.loop import ControlArbiter, Loop  # noqa: E402
from sitl.runtime.sim import Simulation  # noqa: E402


def trimmed_scenario(directory):
    """The C172 trimmed at 1000 m and 50 m/s: (scenario path, {control: value})."""
    try:
        t = trim.trim(vehicle_file.load("c172").model, environment.standard_env(), 50.0, 1000.0)
        theta, (u, v, w) = t.theta_rad, (float(c) for c in t.x[S.VEL : S.VEL + 3])
        stick = {n: float(t.u[C.NAMES[n]]) for n in ("pitch", "roll", "yaw", "throttle")}
    except RuntimeError:  # the model of the day does not trim: trimmed-ish will do
        theta, (u, v, w) = math.radians(1.0176), (49.992, -0.0573, 0.888)
        stick = {"pitch": -0.1765, "roll": 0.0183, "yaw": 0.0094, "throttle": 0.3342}
    path = Path(directory) / "c172_level.toml"
    path.write_text(
        f"""name = "C172 level at 1000 m"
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
h_msl_m = 1000.0
pitch_deg = {float(math.degrees(theta))!r}
v_body_mps = [{u!r}, {v!r}, {w!r}]
"""
    )
    controls = {
        "pitch_trim": stick["pitch"],
        "roll_trim": stick["roll"],
        "yaw_trim": stick["yaw"],
        "throttle": stick["throttle"],
    }
    return path, controls


def free_port(kind):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FrameRecorder:
    """Loop output recording (wall time, simulated time, lateness) at each frame."""

    def __init__(self, loop):
        self.loop = loop
        self.rows = []

    def on_frame(self, sim, t_s):
        now = self.loop.clock()
        self.rows.append((now, t_s, now - self.loop.deadline(sim.steps)))


class Gcs:
    """A ground station in a thread: reads everything, sends HEARTBEAT at 1 Hz and
    MANUAL_CONTROL (neutral stick) at 20 Hz; counts what it receives."""

    def __init__(self, url, throttle, alive=lambda: True):
        self.alive = alive
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.throttle = round(throttle * 1000)
        self.stop = threading.Event()
        self.conn.handle_eof = self.conn.handle_disconnect = self.stop.set  # TCP: peer gone
        self.received = 0
        self.boot = []  # (wall, time_boot_ms)
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        try:
            self._run()
        except OSError:  # the simulator went away
            self.stop.set()

    def _run(self):
        next_hb = next_stick = 0.0
        while not self.stop.is_set() and self.alive():
            now = time.monotonic()
            if now >= next_stick and self.conn.target_system:
                self.conn.mav.manual_control_send(1, 0, 0, self.throttle, 0, 0)
                next_stick = now + 0.05
            if now >= next_hb:
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                next_hb = now + 1.0
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            while msg is not None:
                self.received += 1
                if msg.get_type() == "SYSTEM_TIME" and msg.get_srcSystem() == 1:
                    self.boot.append((time.monotonic(), msg.time_boot_ms))
                    self.conn.target_system = 1
                msg = self.conn.recv_match(blocking=False)

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.conn.close()


def bench_real_time(path, controls, seconds):
    sim = Simulation(scenario.load(path))
    arbiter = ControlArbiter(sim, initial=controls)
    loop = Loop(sim, rate_hz=50.0, speedup=1.0, arbiter=arbiter)
    port = free_port(socket.SOCK_DGRAM)
    gcs = Gcs(f"udpin:127.0.0.1:{port}", controls["throttle"])
    bridge = MavlinkBridge(
        sim, loop=loop, gcs=[("127.0.0.1", port)], udp_listen=None, tcp_listen=None
    )
    bridge.open()
    recorder = FrameRecorder(loop)
    loop.outputs += [recorder, bridge]
    loop.inputs.append(bridge)
    loop.events.append(bridge.on_event)
    stats = loop.run(duration_s=seconds)
    end_wall = loop.clock()
    gcs.close()
    bridge.close()
    rows = np.array(recorder.rows)
    wall, t_sim, late = rows[:, 0], rows[:, 1], rows[:, 2]
    period_err = np.diff(wall) - np.diff(t_sim)  # speedup 1
    drift = (end_wall - wall[0]) - (sim.t_s - t_sim[0])
    ms = 1e3
    print(f"1x for {seconds:g} s, C172, MAVLink to a ground station at 20 Hz sticks:")
    print(
        f"  frames {stats['frames']}, steps per frame {stats['n_min']}..{stats['n_max_seen']} "
        f"(dt {sim.dt_s * ms:.3f} ms), overruns {stats['overruns']}, "
        f"outputs dropped {stats['outputs_dropped']}, slips {stats['slips']}"
    )
    print(
        f"  frame-period error |wall - sim|: p50 {np.percentile(abs(period_err), 50) * ms:.3f} ms, "
        f"p99 {np.percentile(abs(period_err), 99) * ms:.3f} ms, "
        f"max {abs(period_err).max() * ms:.3f} ms"
    )
    print(
        f"  frame start after its deadline: p50 {np.percentile(late, 50) * ms:.3f} ms, "
        f"p99 {np.percentile(late, 99) * ms:.3f} ms"
    )
    print(
        f"  clock drift after {seconds:g} s: {drift * ms:+.3f} ms "
        f"(lag at the end {stats['lag_s'] * ms:+.3f} ms); load {loop.load() * 100:.1f} %"
    )
    print(f"  ground station received {gcs.received} messages")


def bench_speedup(path, controls, speedup, sim_seconds):
    tcp = free_port(socket.SOCK_STREAM)
    args = [
        sys.executable, "-m", "sitl.cli", "run", "--scenario", str(path),
        "--speedup", speedup, "--duration", str(sim_seconds), "--no-progress",
        "--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", str(tcp),
    ]  # fmt: skip
    for name, value in controls.items():
        args += ["--control", f"{name}={value!r}"]
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(
            args, cwd=ROOT, stdout=out, stderr=subprocess.DEVNULL,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )  # fmt: skip
        gcs = None
        try:
            end = time.monotonic() + 300
            while time.monotonic() < end:
                out.seek(0)
                if "sitl: mavlink tcp" in out.read():
                    break
                time.sleep(0.05)
            gcs = Gcs(
                f"tcp:127.0.0.1:{tcp}", controls["throttle"], alive=lambda: proc.poll() is None
            )
            proc.wait(timeout=sim_seconds * 10 + 120)
        finally:
            if gcs is not None:
                gcs.close()
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(30)
        out.seek(0)
        text = out.read()
    loop = {}
    reported = None
    for line in text.splitlines():
        if line.startswith("sitl: loop {"):
            loop = json.loads(line[len("sitl: loop ") :])
        if line.startswith("sitl: simulated"):
            reported = line
    boot = np.array(gcs.boot) if gcs is not None and gcs.boot else np.zeros((0, 2))
    print(f"--speedup {speedup}, {sim_seconds:g} simulated s, ground station on TCP:")
    if len(boot) >= 2:
        achieved = (boot[-1, 1] - boot[0, 1]) / 1e3 / (boot[-1, 0] - boot[0, 0])
        print(f"  speedup achieved (the GCS's SYSTEM_TIME against its clock): x{achieved:.2f}")
    print(f"  {reported}")
    if loop:
        print(
            f"  frames {loop['frames']}, steps per frame {loop['n_min']}..{loop['n_max_seen']}, "
            f"overruns {loop['overruns']}, outputs dropped {loop['outputs_dropped']}, "
            f"slips {loop['slips']}"
        )
    print(f"  ground station received {gcs.received if gcs else 0} messages")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="length of the 1x run, s")
    p.add_argument("--speedup", default="20", help="speedup of the second run")
    p.add_argument("--fast-seconds", type=float, default=200.0, help="simulated s, runs 2-3")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path, controls = trimmed_scenario(d)
        bench_real_time(path, controls, args.seconds)
        bench_speedup(path, controls, args.speedup, args.fast_seconds)
        bench_speedup(path, controls, "max", args.fast_seconds * 20)


if __name__ == "__main__":
    main()
