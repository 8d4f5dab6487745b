"""Zenoh endpoint benchmark (not a test): state publication rate and control latency.

    .venv/bin/python bench/bench_zenoh.py [--seconds 5] [--counts 1,10,100] [--encoding json]

For 1, 10 and 100 C172s in one ``sitl run`` (real time, state at 50 Hz each, the other
streams off but ``controls``), a client session in this process counts the state
publications it receives per vehicle over ``--seconds`` of wall time, and sends
controls at random instants (about 15 per second), each with its sequence number and
the Unix time of the put; the simulator's ``controls`` publication (50 Hz) reports, per
vehicle, the last sequence number taken and the Unix time just before the physics step
that first used it. The latency is the difference (same host, same clock). Everything
is on loopback; the simulator is ended at the end of each run.

On a 2-core machine 100 C172s at 120 Hz use nearly a core for the physics alone: at real
time the loop then stretches its frames (fewer outputs per second, time kept), so the
state rate falls below 50 Hz. ``100@0.5`` runs them at half real time (frames still
50 Hz of wall time), which shows what the endpoint itself can publish.
"""

import argparse
import json
import random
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

from bridge.zenoh_client import Client  # noqa: E402


def scenario(n, path):
    """n C172s in level flight (not trimmed: a benchmark), 100 m apart on a grid."""
    lines = [
        f'name = "{n} C172s (benchmark)"',
        "[simulation]",
        "dt_s = 0.008333333333333333",
        '[earth]\nmodel = "flat"',
        "[origin]\nlat_deg = 40.8543\nlon_deg = -77.8391\nh_m = 378.0\nground_h_m = 378.0",
    ]
    side = int(np.ceil(np.sqrt(n)))
    for k in range(n):
        lines += [
            "[[vehicle]]",
            f'name = "c172_{k}"',
            'model = "c172"',
            "[vehicle.initial]",
            f"n_m = {100.0 * (k // side)}",
            f"e_m = {100.0 * (k % side)}",
            "h_msl_m = 1400.0",
            "yaw_deg = 236.0",
            "v_body_mps = [55.0, 0.0, 0.0]",
            'engine = "running"',
            "[vehicle.controls]",
            "throttle = 0.7",
        ]
    path.write_text("\n".join(lines) + "\n")
    return path


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(n, seconds, encoding, tmp, speedup=1.0):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    out = open(tmp / f"sim{n}.out", "w+")
    cmd = [
        sys.executable,
        "-m",
        "sitl.cli",
        "run",
        "--scenario",
        str(scenario(n, tmp / f"bench{n}.toml")),
        "--no-mavlink",
        "--sim-name",
        f"bench{n}",
        "--zenoh-listen",
        endpoint,
        "--zenoh-encoding",
        encoding,
        "--zenoh-rate",
        "state=50",
        "--zenoh-rate",
        "controls=50",
        "--zenoh-rate",
        "sensors=0",
        "--zenoh-rate",
        "status=1",
        "--speedup",
        str(speedup),
        "--duration",
        str((seconds + 60.0) * speedup),
    ]
    from sitl.cli import build_parser

    if not build_parser().parse_known_args(["run", "--no-view"])[1]:
        cmd.insert(4, "--no-view")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    try:
        t_end = time.monotonic() + 300.0
        while "sitl: zenoh " not in Path(out.name).read_text():
            if proc.poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"simulator did not start:\n{Path(out.name).read_text()}")
            time.sleep(0.1)
        c = Client([endpoint])
        counts = np.zeros(n, dtype=np.int64)
        counting = threading.Event()
        sent = {}  # seq -> put time
        latencies = []
        seen_seq = set()
        lock = threading.Lock()

        def on_state(msg):
            if counting.is_set():
                counts[int(msg["vehicle"].rsplit("_", 1)[1])] += 1

        def on_controls(msg):
            seq = msg["seq"]
            with lock:
                if msg["vehicle"] == "c172_0" and seq in sent and seq not in seen_seq:
                    seen_seq.add(seq)
                    latencies.append(msg["applied_wall_s"] - sent[seq])

        c.subscribe(f"bench{n}", "*", "state", on_state)
        c.subscribe(f"bench{n}", "c172_0", "controls", on_controls)
        time.sleep(2.0)  # let the loop settle
        counting.set()
        t0 = time.monotonic()
        rng = random.Random(1)
        while time.monotonic() - t0 < seconds:
            with lock:
                t_put = time.time()
                seq = c.send_controls(
                    f"bench{n}", "c172_0", {"throttle": 0.7, "pitch": rng.uniform(-0.05, 0.05)}
                )
                sent[seq] = t_put
            time.sleep(rng.uniform(0.03, 0.10))
        counting.clear()
        wall = time.monotonic() - t0
        time.sleep(0.3)
        c.close()
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    log = Path(out.name).read_text()
    loop_line = next((line for line in log.splitlines() if line.startswith("sitl: loop ")), "")
    loop = json.loads(loop_line[len("sitl: loop ") :]) if loop_line else {}
    rate = counts / wall
    lat = np.array(latencies) * 1e3
    return {
        "n": n,
        "speedup": speedup,
        "rate_mean": float(rate.mean()),
        "rate_min": float(rate.min()),
        "total": float(counts.sum() / wall),
        "lat_n": int(lat.size),
        "lat_p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "lat_p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "sent": len(sent),
        "loop": {k: loop.get(k) for k in ("frames", "overruns", "outputs_dropped", "n_max_seen")},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument(
        "--counts",
        default="1,10,100,100@0.5",
        help="vehicle counts, each N or N@SPEEDUP (default 1,10,100,100@0.5)",
    )
    ap.add_argument("--encoding", choices=("json", "binary"), default="json")
    ap.add_argument("--verbose", action="store_true", help="also the simulator's loop counters")
    args = ap.parse_args()
    counts = []
    for item in args.counts.split(","):
        n, _, k = item.partition("@")
        counts.append((int(n), float(k or 1.0)))
    print(f"state at 50 Hz per vehicle, {args.encoding}, {args.seconds:g} s windows, loopback")
    print(
        f"{'vehicles':>8} {'speedup':>7} {'Hz/vehicle':>11} {'min Hz':>7} {'msgs/s':>8} "
        f"{'latency p50':>12} {'p99':>8} {'samples':>8}"
    )
    with tempfile.TemporaryDirectory() as d:
        for n, k in counts:
            r = run(n, args.seconds, args.encoding, Path(d), k)
            print(
                f"{r['n']:8d} {r['speedup']:7g} {r['rate_mean']:11.1f} {r['rate_min']:7.1f} "
                f"{r['total']:8.0f} "
                f"{r['lat_p50']:9.1f} ms {r['lat_p99']:5.1f} ms {r['lat_n']:5d}/{r['sent']}"
                + (f"   loop {r['loop']}" if args.verbose else ""),
                flush=True,
            )


if __name__ == "__main__":
    main()
