"""``sitl snapshot``: one out-the-window PNG of a vehicle's pilot by the seed's renderer
(``sitl/runtime/render.py``), in this process, without the view process."""

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from bridge.view import _scenery_arg
from bridge.view.scene import _vehicle_specs, _vehicle_world_polygons, pilot_eye, scenery_for
from bridge.view.shm import FIELDS
from sitl.runtime import options

MAX_PIXELS = 8192
FOV_DEG = (0.0, 180.0)
"""A pinhole's horizontal field of view lies strictly between these."""
MAX_TIME_S = 86400.0


def _pixels(text):
    n = int(text) if text.strip().lstrip("+-").isdigit() else 0
    if not 1 <= n <= MAX_PIXELS:
        raise argparse.ArgumentTypeError(f"must lie in 1..{MAX_PIXELS}, got {text!r}")
    return n


def _eye(text):
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z (m), got {text!r}")
    return v


def add_snapshot_command(subparsers):
    """``sitl snapshot``: one out-the-window PNG by the seed's renderer."""
    s = subparsers.add_parser(
        "snapshot",
        help="write the pilot's view (the seed's renderer, sitl/runtime/render.py) to a PNG",
    )
    s.add_argument("--scenario", default="default", help="scenario file or name")
    s.add_argument("--vehicle", help="fly this vehicle (name or file) in the scenario")
    s.add_argument("--start", choices=("runway", "air"), help="as sitl run --start")
    s.add_argument("--out", default="view.png", help="PNG file (default view.png)")
    s.add_argument("--index", type=int, default=0, help="whose view: vehicle index (default 0)")
    s.add_argument(
        "--time-s",
        type=options.within(0.0, MAX_TIME_S),
        default=0.0,
        help="simulate this long first, s",
    )
    s.add_argument("--width", type=_pixels, default=800, help=f"pixels, 1..{MAX_PIXELS}")
    s.add_argument("--height", type=_pixels, default=500, help=f"pixels, 1..{MAX_PIXELS}")
    s.add_argument(
        "--fov-deg",
        type=options.within(*FOV_DEG, open_ends=True),
        default=70.0,
        help=f"horizontal field of view, deg ({FOV_DEG[0]:g}..{FOV_DEG[1]:g}, open)",
    )
    s.add_argument(
        "--eye-m",
        type=_eye,
        help="the eye in body axes about the geometry reference, 'x,y,z' m",
    )
    s.add_argument("--scenery", action="append", metavar="NAME|FILE", help="as sitl run")
    s.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args):
    from sitl.physics import dynamics as D
    from sitl.runtime import render, scenery_file
    from sitl.runtime import scenario as scenario_mod
    from sitl.runtime.sim import Simulation

    sc = scenario_mod.load(args.scenario, vehicle=args.vehicle, start=args.start)
    sim = Simulation(sc)
    if args.time_s > 0.0:
        sim.step(round(args.time_s / sim.dt_s))
    spec = {"vehicles": _vehicle_specs(sim)}
    names = scenery_for(sim, _scenery_arg(args.scenery))
    lat0, lon0, h0, round_earth, a, f = _origin(sim)
    scenes = [scenery_file.load(n).place(lat0, lon0, h0, round_earth, a, f) for n in names]
    rows = _rows(sim, [getattr(D, f"O_{n.upper()}") for n in FIELDS])
    if not 0 <= args.index < len(rows):
        print(f"sitl: error: --index {args.index}: {len(rows)} vehicle(s)", file=sys.stderr)
        return 2
    screen = render.Screen.from_fov(args.width, args.height, args.fov_deg)
    r = render.Renderer(scenes, screen)
    eye, c_n2e = pilot_eye(rows[args.index], spec["vehicles"][args.index], args.eye_m)
    extra = []
    for k, row in enumerate(rows):
        if k != args.index:
            extra += _vehicle_world_polygons(row, spec["vehicles"][k], f"v{k}")
    data = r.png(eye, c_n2e, extra)
    Path(args.out).write_bytes(data)
    v = rows[args.index]
    print(
        f"sitl: snapshot {args.out}: {args.width}x{args.height}, fov {args.fov_deg:g} deg, "
        f"scenery {', '.join(Path(n).stem for n in names) or 'none'}, eye n {eye[0]:.1f} "
        f"e {eye[1]:.1f} h {v[FIELDS.index('h_msl_m')]:.1f} m MSL, heading "
        f"{v[FIELDS.index('yaw_deg')]:.1f} deg"
    )
    return 0


def _origin(sim):
    from sitl.physics import environment as E

    p = sim.env.params
    return (
        math.degrees(p[E.E_LAT0_RAD]),
        math.degrees(p[E.E_LON0_RAD]),
        float(p[E.E_H0_M]),
        bool(p[E.E_EARTH] == E.EARTH_ROUND),
        float(p[E.E_A_M]),
        float(p[E.E_F]),
    )


def _rows(sim, cols):
    order = {(id(fleet), i): k for k, (_n, fleet, i) in enumerate(sim.vehicles())}
    rows = np.zeros((len(order), len(cols)))
    for fleet, out in sim.outputs():
        for i in range(out.shape[0]):
            rows[order[(id(fleet), i)]] = out[i, cols]
    return rows
