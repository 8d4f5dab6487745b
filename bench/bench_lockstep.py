"""Lockstep benchmark of the autopilot bridges (not a test): round-trip time per frame and
frames per second, for 1 and for 10 instances at once, against minimal peers on
loopback (one process each: they answer every frame at once, doing no flying).

    .venv/bin/python bench/bench_lockstep.py [--seconds 5] [--instances 1,10]

The simulator side (bridge, physics, sensors) runs in this process, as ``sitl run``
does; each instance is a C172 in trimmed flight. A frame is one ArduPilot servo packet
and its JSON reply (1200 Hz frames, one physics step each), or one HIL_SENSOR and its
HIL_ACTUATOR_CONTROLS (4 ms steps).
"""

import argparse
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge import ardupilot as AP  # noqa: E402
from bridge import px4 as PX  # noqa: E402
from sitl import loop as L  # noqa: E402
from sitl import scenario  # noqa: E402
from sitl.sim import Simulation  # noqa: E402

JSON_PEER = textwrap.dedent(
    """
    import socket, struct, sys, time
    port, frames = int(sys.argv[1]), int(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(10.0)
    s.connect(("127.0.0.1", port))
    pk = struct.Struct("<HHI16H")
    pwm = (1409, 1515, 1710, 1504) + (0,) * 12
    n, total = 0, 0.0
    while n < frames:
        t = time.perf_counter()
        s.send(pk.pack(18458, 1200, n, *pwm))
        s.recv(4096)
        total += time.perf_counter() - t
        n += 1
    print(n, total)
    """
)

PX4_PEER = textwrap.dedent(
    """
    import socket, sys, time
    from pymavlink.dialects.v20 import common as mavlink
    port, frames = int(sys.argv[1]), int(sys.argv[2])
    s = socket.create_connection(("127.0.0.1", port), timeout=10.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    c = [0.0] * 16
    c[4] = 0.7
    act = mavlink.MAVLink_hil_actuator_controls_message(0, c, 129, 1).pack(mav)
    buf = bytearray()
    n, total = 0, 0.0
    t = time.perf_counter()
    while n <= frames:
        buf += s.recv(65536)
        p = 0
        while len(buf) - p >= 12:
            if buf[p] != 0xFD:
                p += 1
                continue
            size = 12 + buf[p + 1] + (13 if buf[p + 2] & 1 else 0)
            if len(buf) - p < size:
                break
            msgid = buf[p + 7] | buf[p + 8] << 8 | buf[p + 9] << 16
            p += size
            if msgid == 107:
                now = time.perf_counter()
                if n:
                    total += now - t
                n += 1
                s.sendall(act)
                t = time.perf_counter()
        del buf[:p]
    print(n - 1, total)
    """
)


def fleet_scenario(n, folder):
    base = (ROOT / "sitl/scenarios/default.toml").read_text().split("[[vehicle]]")[0]
    parts = [base]
    for k in range(n):
        parts.append(
            f'[[vehicle]]\nname = "c172_{k}"\nmodel = "c172"\n[vehicle.initial]\n'
            f"n_m = {80.0 * k}\ne_m = 0.0\nyaw_deg = 236.0\nh_msl_m = 1378.0\n"
            f'trim_kcas = 105.0\nengine = "running"\n'
        )
    path = Path(folder) / f"fleet_{n}.toml"
    path.write_text("\n".join(parts))
    return path


def run(kind, n, seconds, folder):
    sim = Simulation(scenario.load(str(fleet_scenario(n, folder))))
    loop = L.Loop(sim, lockstep=True)
    if kind == "ardupilot":
        AP.set_physics_step(sim, loop, 1.0 / 1200)
        bridge = AP.ArduPilotBridge(sim, loop, base_port=0, log=lambda text: None)
        ports = [i.port for i in (bridge.open() and bridge.instances)]
        peer = JSON_PEER
    else:
        AP.set_physics_step(sim, loop, PX.STEP_S)
        bridge = PX.PX4Bridge(sim, loop, base_port=0, log=lambda text: None)
        bridge.open()
        ports = [i.port for i in bridge.instances]
        peer = PX4_PEER
    loop.events.append(lambda *a: None)
    # every peer makes the same number of frames (a barrier: they end together), about
    # ``seconds`` of wall time at the rates this machine reaches
    frames = int(seconds * (5000 if kind == "ardupilot" else 4000) / n**0.9)
    bridge.sensors.sample()  # compiled before the clock runs
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", peer, str(p), str(frames)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for p in ports
    ]
    steps0 = sim.steps
    wall0 = last = None
    while any(p.poll() is None for p in procs):
        before = sim.steps
        bridge.serve(0.01)
        if sim.steps > before:
            last = time.perf_counter()
            if wall0 is None:
                wall0, steps0 = last, sim.steps
    wall = (last - wall0) if wall0 is not None else 0.0
    frames = sim.steps - steps0
    rtts = []
    for p in procs:
        out = p.stdout.read().split()
        if len(out) == 2 and int(out[0]) > 0:
            rtts.append(float(out[1]) / int(out[0]))
    bridge.close()
    fps = frames / wall if wall > 0 else 0.0
    rtt = sum(rtts) / len(rtts) if rtts else float("nan")
    frame_s = 1.0 / 1200 if kind == "ardupilot" else PX.STEP_S
    print(
        f"{kind:9s} {n:3d} instance(s): {fps:8.0f} lockstep frames/s "
        f"({fps * n:8.0f} vehicle-frames/s, x{fps * frame_s:5.1f} real time), "
        f"round trip {rtt * 1e6:7.1f} us per frame",
        flush=True,
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--instances", default="1,10")
    ap.add_argument("--bridges", default="ardupilot,px4")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        for kind in a.bridges.split(","):
            for n in (int(v) for v in a.instances.split(",")):
                run(kind, n, a.seconds, folder)


if __name__ == "__main__":
    main()
