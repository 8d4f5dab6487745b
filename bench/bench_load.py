"""Load benchmark (not a test): 50 Zenoh clients and 10 ground stations on one simulator
at real time.

    .venv/bin/python bench/bench_load.py [--seconds 30] [--zenoh 50] [--gcs 10]

The simulator (a C172 in trimmed flight, real time) listens for MAVLink on TCP and for
Zenoh. ``--zenoh`` client sessions, spread over 5 processes, each subscribe to the
state (50 Hz); ``--gcs`` ground stations (pymavlink, TCP, each its own connection, in
threads of this process) read the telemetry. Over ``--seconds`` of wall time (after
5 s of settling) each client counts what it receives. Printed: the state rate per
Zenoh client and the ATTITUDE rate per ground station (min / median / max, against the
rates the simulator publishes at); the timing error of the published state while
loaded (its wall time minus its simulated time, constant at real time: p99 / max about
the median); and the loop's own frame start error over the whole run (p50 / p99 / max:
how late the real-time frames started against their schedule).
"""

import argparse
import json
import re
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

ZENOH_PEER = """
import sys, threading, time, json
sys.path.insert(0, sys.argv[1])
from bridge.zenoh_client import Client
endpoint, n, seconds = sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
counts = [0] * n
offsets = []  # wall_time_s - t_s of client 0's state samples: constant at real time
clients = [Client([endpoint]) for _ in range(n)]
counting = [False]
def counter(j):
    def on(msg):
        if counting[0]:
            counts[j] += 1
            if j == 0 and "wall_time_s" in msg:
                offsets.append(msg["wall_time_s"] - msg["t_s"])
    return on
for j, c in enumerate(clients):
    c.subscribe("load", "*", "state", counter(j))
print("ready", flush=True)
sys.stdin.readline()
counting[0] = True
time.sleep(seconds)
counting[0] = False
print(json.dumps({"counts": counts, "offsets": offsets}), flush=True)
for c in clients:
    c.close()
"""


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spread(values):
    v = sorted(values)
    return f"min {v[0]:.1f} median {v[len(v) // 2]:.1f} max {v[-1]:.1f}"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--zenoh", type=int, default=50, help="Zenoh client sessions")
    p.add_argument("--gcs", type=int, default=10, help="ground stations")
    args = p.parse_args()
    from pymavlink import mavutil

    from bridge import mavlink as bm
    from bridge import zenoh_bridge as zb

    tcp = free_port()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    work = Path(tempfile.mkdtemp(prefix="sitl-load-"))
    out = open(work / "sitl.out", "w+")  # noqa: SIM115 - closed at the end
    argv = [sys.executable, "-m", "sitl.cli", "run", "--start", "air", "--no-view"]
    argv += ["--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", str(tcp)]
    argv += ["--zenoh-listen", endpoint, "--sim-name", "load"]
    sim = subprocess.Popen(argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    peers = []
    try:
        end = time.monotonic() + 300.0
        while "sitl: zenoh " not in Path(out.name).read_text():
            if sim.poll() is not None or time.monotonic() > end:
                raise SystemExit(f"sitl did not start:\n{Path(out.name).read_text()}")
            time.sleep(0.1)
        per = [args.zenoh // 5 + (1 if j < args.zenoh % 5 else 0) for j in range(5)]
        for n in per:
            if n:
                peers.append(
                    subprocess.Popen(
                        [sys.executable, "-c", ZENOH_PEER, str(ROOT), endpoint, str(n)]
                        + [str(args.seconds)],
                        stdin=subprocess.PIPE,
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                )
        for peer in peers:
            assert peer.stdout.readline().strip() == "ready"
        gcs_counts = [0] * args.gcs
        counting = threading.Event()
        stop = threading.Event()

        def gcs(j):
            m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=200 + j)
            while not stop.is_set():
                msg = m.recv_match(type="ATTITUDE", blocking=True, timeout=0.5)
                if msg is not None and counting.is_set():
                    gcs_counts[j] += 1
            m.close()

        threads = [threading.Thread(target=gcs, args=(j,), daemon=True) for j in range(args.gcs)]
        for t in threads:
            t.start()
        time.sleep(5.0)  # settle: every client connected and receiving
        for peer in peers:
            peer.stdin.write("go\n")
            peer.stdin.flush()
        counting.set()
        time.sleep(args.seconds)
        counting.clear()
        stop.set()
        zenoh_counts, offsets = [], []
        for peer in peers:
            got = json.loads(peer.stdout.readline())
            zenoh_counts += got["counts"]
            offsets += got["offsets"]
            peer.wait(30)
        for t in threads:
            t.join(5.0)
    finally:
        for peer in peers:
            if peer.poll() is None:
                peer.kill()
        if sim.poll() is None:
            sim.send_signal(signal.SIGINT)
        sim.wait(30)
    text = Path(out.name).read_text()
    out.close()
    loop = json.loads(re.search(r"^sitl: loop (\{.*\})$", text, re.M).group(1))
    state_hz = zb.DEFAULT_RATES_HZ["state"]
    attitude_hz = bm.DEFAULT_RATES_HZ["ATTITUDE"]
    print(
        f"load: {len(zenoh_counts)} Zenoh clients, {args.gcs} ground stations, {args.seconds:g} s"
    )
    print(f"zenoh state Hz per client ({state_hz:g} published): "
          f"{spread([c / args.seconds for c in zenoh_counts])}")  # fmt: skip
    print(f"ground station ATTITUDE Hz ({attitude_hz:g} sent): "
          f"{spread([c / args.seconds for c in gcs_counts])}")  # fmt: skip
    if offsets:
        o = np.sort(np.array(offsets) - np.median(offsets))
        print(f"state timing error while loaded (wall_time_s - t_s of the published state, "
              f"about its median, {len(o)} samples): p99 {1e3 * o[int(0.99 * (len(o) - 1))]:.2f} "
              f"ms, max {1e3 * o[-1]:.2f} ms, min {1e3 * o[0]:.2f} ms")  # fmt: skip
    e = loop["frame_error_s"]
    print("loop frame start error, whole run (start-up and clients joining included): "
          f"p50 {1e3 * e['p50']:.2f} ms, p99 {1e3 * e['p99']:.2f} ms, "
          f"max {1e3 * e['max']:.2f} ms over {e['frames']} frames; overruns {loop['overruns']}, "
          f"outputs dropped {loop['outputs_dropped']}, slips {loop['slips']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
