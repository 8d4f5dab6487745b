"""What ArduPlane's SIM_RATE_HZ (physics frames per simulated second) costs and gains.
Not a test; needs ``ARDUPLANE`` (a binary built by ``make arduplane``).

    ARDUPLANE=... .venv/bin/python bench/bench_sim_rate.py [--rates 1200,600,400]
        [--vehicles c172,pa28] [--seconds 10] [--json]

Cost, per rate: frames per second of the real ArduPlane at ``--speedup 100`` against
sitl (one C172 in trimmed flight, one physics step a frame, as ``sitl run --ardupilot
--ardupilot-rate RATE`` serves it) and against the constant-state responder (ArduPlane's
own ceiling at that rate), and the real-time factor, frames per second / rate.

Gain, per rate and vehicle: the AUTO mission of ``sitl mission`` (take-off, circuit,
landing; wind 2.5 m/s from 240 deg) flown at that rate: its checks and figures, and the
largest horizontal and vertical distances between its track and the first rate's
(``sitl.tools.mission.track_distance``).
"""

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sitl.tools import bench_autopilot as BA  # noqa: E402
from sitl.tools import mission  # noqa: E402

FIGURES = (
    "takeoff_roll_m",
    "legs_altitude_error_m",
    "final_max_offset_m",
    "touchdown_x_m",
    "touchdown_sink_mps",
    "stop_x_m",
    "stop_y_m",
)
NAN = float("nan")


def cost(binary, rate_hz, seconds, folder):
    """{frames_per_s, ceiling_frames_per_s, vs_ceiling, real_time_factor} at rate_hz."""
    folder.mkdir(parents=True)
    on_sitl, ceiling = (c.rate for c in BA.arduplane_frames(binary, seconds, folder, rate_hz))
    return {
        "frames_per_s": on_sitl,
        "ceiling_frames_per_s": ceiling,
        "vs_ceiling": on_sitl / ceiling if ceiling > 0 else NAN,
        "real_time_factor": on_sitl / rate_hz,
    }


def gain(binary, vehicle, rate_hz, folder):
    """(Flight, {figures, failed checks}) of the mission flown at rate_hz."""
    opt = mission.Options(
        arduplane=binary, vehicle=vehicle, sim_rate_hz=rate_hz, workdir=str(folder)
    )
    flight, fig, _runway, circuit, _ = mission.fly(opt, log=lambda text: None)
    failed = [name for name, ok in mission.verdict(fig, circuit) if not ok]
    return flight, {**{k: fig.get(k) for k in FIGURES}, "failed": failed}


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rates", default="1200,600,400", help="Hz, the first the reference")
    ap.add_argument("--vehicles", default="c172,pa28")
    ap.add_argument("--seconds", type=float, default=10.0, help="wall time of each count")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    binary = os.environ.get("ARDUPLANE")
    if not binary:
        sys.exit("bench_sim_rate: set ARDUPLANE to an ArduPlane binary (make arduplane)")
    rates = [int(r) for r in args.rates.split(",")]
    vehicles = args.vehicles.split(",")
    out = {"rates_hz": rates, "cost": {}, "missions": {v: {} for v in vehicles}}
    with tempfile.TemporaryDirectory(prefix="sitl-sim-rate-") as tmp:
        for rate in rates:
            c = cost(binary, rate, args.seconds, Path(tmp) / f"cost-{rate}")
            out["cost"][rate] = c
            if not args.json:
                print(
                    f"{rate:5d} Hz: {c['frames_per_s']:7.0f} frames/s on sitl, ceiling "
                    f"{c['ceiling_frames_per_s']:7.0f} ({c['vs_ceiling']:.2f}), "
                    f"{c['real_time_factor']:5.1f}x real time",
                    flush=True,
                )
        for vehicle in vehicles:
            reference = None
            for rate in rates:
                flight, m = gain(binary, vehicle, rate, Path(tmp) / f"{vehicle}-{rate}")
                if reference is None:
                    reference = flight
                h_m, v_m = mission.track_distance(flight, reference)
                m["track_from_first_rate_m"] = [h_m, v_m]
                out["missions"][vehicle][rate] = m
                if not args.json:
                    legs = m["legs_altitude_error_m"] or [NAN, NAN]
                    n = {k: NAN if m[k] is None else m[k] for k in FIGURES[2:]}
                    print(
                        f"{vehicle} {rate:5d} Hz: legs {legs[0]:+.1f}/{legs[1]:+.1f} m, "
                        f"final {n['final_max_offset_m']:.0f} m, touch-down "
                        f"{n['touchdown_x_m']:.0f} m at {n['touchdown_sink_mps']:.1f} m/s, "
                        f"stop {n['stop_x_m']:.0f} m, {n['stop_y_m']:+.1f} m; track within "
                        f"{h_m:.0f} m / {v_m:.1f} m of {rates[0]} Hz's; "
                        f"failed {m['failed'] or 'none'}",
                        flush=True,
                    )
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
