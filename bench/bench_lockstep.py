"""Lockstep benchmark of the autopilot bridges (not a test): round-trip time per frame and
frames per second, for 1 and for 10 instances at once, against minimal peers on
loopback (one process each: they answer every frame at once, doing no flying).

    .venv/bin/python bench/bench_lockstep.py [--seconds 5] [--instances 1,10]

The measurement is ``sitl.tools.bench.lockstep_rate`` (``sitl bench`` prints the one-instance
figures). The simulator side (bridge, physics, sensors) runs in this process, as
``sitl run`` does; each instance is a C172 in trimmed flight. A frame is one ArduPilot servo packet
and its JSON reply (1200 Hz frames, one physics step each), or one HIL_SENSOR and its
HIL_ACTUATOR_CONTROLS (4 ms steps).
"""

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge import px4 as PX  # noqa: E402
from sitl.tools import bench  # noqa: E402


def run(kind, n, seconds, folder):
    fps, rtt = bench.lockstep_rate(kind, n, seconds, folder)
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
