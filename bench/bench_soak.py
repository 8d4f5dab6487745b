"""Soak benchmark (not a test; ``make soak``): one ``sitl run`` of an hour of simulated
time at full speed with every kind of client attached, its memory and file descriptors
watched.

    .venv/bin/python bench/bench_soak.py [--sim-s 3600] [--warm-s 360]

The simulator (a C172 in trimmed flight, MAVLink on TCP and UDP, Zenoh, the browser
view) runs at ``--speedup max``; attached all along: a ground station on TCP (pymavlink,
reading everything), one on UDP (sending a heartbeat a second, reading), a Zenoh client
subscribed to the state, and a WebSocket client on the view (as a browser's page).
Every 0.25 s of wall time the simulator's resident memory (VmRSS) and open file
descriptors are sampled. Printed: the growth of both from the end of the warm-up
(``--warm-s`` of simulated time) to the end (goal: under 1 MB, and flat), what each
client received, and the simulator's own accounting (every MAVLink datagram and Zenoh
message received is accepted or dropped with a reason).
"""

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_figures(pid):
    """(VmRSS bytes, open file descriptors) of process ``pid``."""
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = int(re.search(r"VmRSS:\s+(\d+) kB", status).group(1))
    return rss_kb * 1024, len(os.listdir(f"/proc/{pid}/fd"))


class Counter(threading.Thread):
    """Runs ``fn(stop)`` in a thread; ``fn`` counts into ``self.n``."""

    def __init__(self, fn):
        super().__init__(daemon=True)
        self.fn, self.n, self.stop = fn, 0, threading.Event()

    def run(self):
        self.fn(self)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sim-s", type=float, default=3600.0, help="simulated seconds")
    p.add_argument("--warm-s", type=float, default=360.0, help="simulated warm-up seconds")
    p.add_argument("--speedup", default="max", help="max (default) or a factor, e.g. 20")
    args = p.parse_args()
    from pymavlink import mavutil
    from tornado import ioloop, websocket

    from bridge.zenoh_client import Client

    tcp, udp, view = free_port(), free_port(socket.SOCK_DGRAM), free_port()
    zenoh_at = f"tcp/127.0.0.1:{free_port()}"
    work = Path(tempfile.mkdtemp(prefix="sitl-soak-"))
    out = open(work / "sitl.out", "w+")  # noqa: SIM115 - closed at the end
    argv = [sys.executable, "-m", "sitl.cli", "run", "--start", "air", "--speedup", args.speedup]
    argv += ["--duration", str(args.sim_s), "--no-progress", "--gcs", "off"]
    argv += ["--mavlink-tcp-listen", str(tcp), "--mavlink-udp-listen", str(udp)]
    argv += ["--zenoh-listen", zenoh_at, "--sim-name", "soak", "--view-port", str(view)]
    sim = subprocess.Popen(argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    t_end = time.monotonic() + 300.0
    while (
        "sitl: zenoh " not in Path(out.name).read_text()
        or "http://" not in Path(out.name).read_text()
    ):
        if sim.poll() is not None or time.monotonic() > t_end:
            raise SystemExit(f"sitl did not start:\n{Path(out.name).read_text()}")
        time.sleep(0.1)

    def tcp_gcs(c):
        m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255)
        while not c.stop.is_set():
            if m.recv_match(blocking=True, timeout=0.5) is not None:
                c.n += 1
        m.close()

    def udp_gcs(c):
        m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp}", source_system=254)
        last = 0.0
        while not c.stop.is_set():
            if time.monotonic() - last > 1.0:
                m.mav.heartbeat_send(6, 8, 0, 0, 0)
                last = time.monotonic()
            if m.recv_match(blocking=True, timeout=0.2) is not None:
                c.n += 1
        m.close()

    def zenoh_client(c):
        with Client([zenoh_at]) as z:
            z.subscribe("soak", "*", "state", lambda *a: setattr(c, "n", c.n + 1))
            c.stop.wait()

    def view_client(c):
        loop = ioloop.IOLoop()

        async def read():
            ws = await websocket.websocket_connect(f"ws://127.0.0.1:{view}/ws")
            while not c.stop.is_set():
                msg = await ws.read_message()
                if msg is None:
                    return
                c.n += 1
            ws.close()

        loop.run_sync(read)

    clients = {
        "mavlink_tcp": Counter(tcp_gcs),
        "mavlink_udp": Counter(udp_gcs),
        "zenoh_state": Counter(zenoh_client),
        "view_ws": Counter(view_client),
    }
    for c in clients.values():
        c.start()
    samples = []  # (wall s, rss bytes, fds)
    t0 = time.monotonic()
    while sim.poll() is None and "sitl: simulated" not in Path(out.name).read_text():
        try:  # until the loop has ended (then the process closes what it opened)
            rss, fds = proc_figures(sim.pid)
        except (FileNotFoundError, ProcessLookupError):
            break
        samples.append((time.monotonic() - t0, rss, fds))
        time.sleep(0.25)
    for c in clients.values():
        c.stop.set()
    for c in clients.values():
        c.join(5.0)
    sim.wait()
    text = Path(out.name).read_text()
    out.close()
    summary = {
        m.group(1): json.loads(m.group(2))
        for m in re.finditer(r"^sitl: (loop|mavlink|zenoh|view) (\{.*\})$", text, re.M)
    }
    wall = samples[-1][0] if samples else 0.0
    n = len(samples)
    warm = max(1, round(n * args.warm_s / args.sim_s))  # steady speed: sim time ~ wall time
    after = samples[warm:] or samples[-1:]
    rss_growth = after[-1][1] - after[0][1]
    fds = [s[2] for s in after]
    print(f"soak: {args.sim_s:g} s simulated in {wall:.0f} s wall ({n} samples)")
    mib = 2.0**20
    print(f"rss after warm-up {after[0][1] / mib:.1f} MiB, at the end {after[-1][1] / mib:.1f} MiB")
    print(f"rss_growth_bytes {rss_growth}  (goal < 1 MiB)")
    print(f"fds after warm-up min {min(fds)} max {max(fds)}")
    print("received: " + ", ".join(f"{k} {c.n}" for k, c in clients.items()))
    loop = summary.get("loop", {})
    print(
        f"loop: t_s {loop.get('t_s')}, finite {loop.get('finite')}, "
        f"hook_errors {loop.get('hook_errors')}"
    )
    rx = summary.get("mavlink", {}).get("rx", {})
    if rx:
        dropped = sum(rx["dropped"].values())
        ok = rx["received"] == rx["accepted"] + dropped
        print(
            f"mavlink rx: received {rx['received']} = accepted {rx['accepted']} "
            f"+ dropped {dropped}: {ok}"
        )
    zenoh = summary.get("zenoh", {})
    if zenoh:
        print(f"zenoh: published {zenoh['published']}, rx {json.dumps(zenoh['rx'])}")
    view_stats = summary.get("view", {})
    if view_stats:
        print(f"view: {json.dumps(view_stats)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
