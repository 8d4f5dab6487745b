"""The browser view: Meshcat's three.js viewer showing the scenery, the airplanes, their
trails, a head-up panel and the seed's out-the-window renderer, served from its own
process.

``sitl run`` starts it by default on http://127.0.0.1:7000 (``--no-view`` turns it off,
``--view-port 0`` takes any free port) and prints the URL.

Processes and frames
--------------------
The simulation process only copies, once per loop frame (the loop's ``on_frame``
output, ``rate_hz`` 50 by default), a few numbers per vehicle (position, attitude, air
data, engine, surface deflections) and the loop's state (time, paused, lockstep,
speedup) into a small shared memory file, under a sequence counter (a seqlock: the
writer never waits, the reader retries a torn read). Nothing else of the view runs in
the simulation process, so neither a browser nor the view's own work can slow the
physics: the cost there is one ``sim.outputs()`` and a copy of ~20 floats per vehicle.

The view process (``python -m bridge.view --serve SPEC``, started by :class:`View`,
ended when the simulation ends or its stdin closes) runs a Tornado web server: the page
(``/``), Meshcat's viewer script (``/static/``), a WebSocket (``/ws``), ``/panel.png``
(the seed renderer's latest image) and ``/state.json`` (the latest snapshot, for
scripts). At ``view_rate_hz`` (60) it reads the snapshot and, when it is new, sends each
browser the vehicles' poses, the moving surfaces and that browser's camera as Meshcat
commands. A browser still busy with the previous frame (its WebSocket write not yet
flushed) is skipped for this frame (``frames_dropped``): the view drops frames, never
queues them. Browsers may connect, disconnect and reload at any time; each new one gets
the whole scene first. The view's update rate is at most the loop's output rate.

Scene graph (Meshcat paths)
---------------------------
``/sitl`` is the one fixed node that turns NED (north, east, down) into Meshcat's Z-up
frame (x = east, y = north, z = up); everything below it is in NED metres about the
scenario's origin: ``/sitl/scenery/<scene>/...`` (the endless ground, the ground
overlays by layer, objects, lines, markers), ``/sitl/vehicles/<k>`` (the pose: body FRD
axes at the geometry's reference point) with one child per outline part of the vehicle
file (``[[geometry.parts]]``); a part that ``moves`` turns about its hinge line by its
surface's deflection (elevator, ailerons opposite, rudder, flaps; the vehicle file's
sign conventions: positive is trailing edge down, for the right aileron up, for the
rudder left). ``/sitl/trails/<k>``: the last ``TRAIL_S`` seconds of positions.

Ground overlays (runway over grass, markings over runway) do not write depth and are
drawn first in layer order (three.js ``renderOrder``), the painter's rule the renderer
uses, which avoids z-fighting at any distance.

Cameras (per browser: buttons, keys ``c`` camera, ``v`` vehicle, or the URL
``/?camera=tower&vehicle=1``): ``chase`` (behind and above the vehicle, along its
heading; it does not roll, so a bank shows), ``tower`` (at the scene's ``tower`` camera
point, tracking the vehicle and zooming with distance), ``cockpit`` (the pilot's eye,
body axes) and ``free`` (Meshcat's mouse orbit about the origin).

Head-up panel: an HTML overlay on the 3-D view (Meshcat has no text): airspeed,
altitude MSL and above the scenery's ground, heading, vertical speed, throttle, RPM,
surfaces, simulated time, speedup and the running / PAUSED / LOCKSTEP state. Beside the
3-D view, the seed's renderer (``scenery.render``) draws the selected vehicle's pilot's
eye view at ``panel_hz`` (4) as a PNG, in the view process.

Vehicles from other processes (Zenoh) are not shown yet.
"""

import argparse
import atexit
import base64
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7000
PORT_TRIES = 20
"""Without --view-port, the first free port of 7000..7019 (as Meshcat's own server)."""
VIEW_RATE_HZ = 60.0
PANEL_HZ = 4.0
HUD_HZ = 10.0
TRAIL_S = 120.0
TRAIL_EVERY_S = 0.5
READY_TIMEOUT_S = 60.0
SEND_BUFFER = 64 * 1024
STALLED_S = 15.0
"""A browser whose frames have not drained for this long is disconnected."""
"""Kernel send buffer per browser, bytes: about a second of frames."""
SCENERY_RADIUS_M = 30000.0

FIELDS = (
    "n_m",
    "e_m",
    "d_m",
    "roll_deg",
    "pitch_deg",
    "yaw_deg",
    "airspeed_mps",
    "h_msl_m",
    "vd_mps",
    "throttle",
    "rpm",
    "elevator_deg",
    "aileron_deg",
    "rudder_deg",
    "flap_deg",
    "vn_mps",
    "ve_mps",
    "alpha_deg",
    "wow",
)
"""Per-vehicle snapshot fields (``sitl.dynamics.O_*`` outputs of the same names)."""
HEADER = ("seq", "t_s", "paused", "lockstep", "speedup", "n_vehicles", "wall_s", "resets")
HEADER_LEN = 16
STATS = ("ticks", "frames_sent", "frames_dropped", "clients", "connections", "panel_frames")
STATS_LEN = 16
NED_TO_ZUP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Meshcat's frame from NED: x = east, y = north, z = up (a proper rotation)."""


class ViewError(RuntimeError):
    """The view could not start (port taken, scenery broken, ...)."""


# ====================================================================== snapshot
class Snapshot:
    """The shared memory file: header, vehicle rows, stats (float64)."""

    def __init__(self, path, n_vehicles, create=False):
        self.path = str(path)
        self.n = int(n_vehicles)
        self.size = HEADER_LEN + self.n * len(FIELDS) + STATS_LEN
        if create:
            with open(self.path, "wb") as f:
                f.write(b"\0" * (8 * self.size))
        self.arr = np.memmap(self.path, dtype=np.float64, mode="r+", shape=(self.size,))
        self.rows_at = HEADER_LEN
        self.stats_at = HEADER_LEN + self.n * len(FIELDS)

    def write(self, header, rows):
        """Writer side (the simulation): never blocks."""
        a = self.arr
        seq = a[0] + 1.0
        a[0] = seq  # odd: writing
        a[1 : len(header)] = header[1:]
        a[self.rows_at : self.stats_at] = rows.ravel()
        a[0] = seq + 1.0  # even: done

    def read(self, tries=20):
        """Reader side: (header (HEADER_LEN,), rows (n, len(FIELDS))) or None."""
        a = self.arr
        for _ in range(tries):
            s1 = a[0]
            if int(s1) % 2:
                time.sleep(0.0001)
                continue
            data = np.array(a[: self.stats_at])
            if a[0] == s1 and data[0] == s1:
                return data[:HEADER_LEN], data[self.rows_at :].reshape(self.n, len(FIELDS))
        return None

    def write_stats(self, values):
        self.arr[self.stats_at : self.stats_at + len(values)] = values

    def read_stats(self):
        vals = np.array(self.arr[self.stats_at : self.stats_at + len(STATS)])
        return {k: float(v) for k, v in zip(STATS, vals, strict=True)}

    def close(self):
        arr = self.arr
        self.arr = None
        if arr is not None:
            arr._mmap.close()


# ================================================================ simulation side
def _vehicle_specs_from(vehicle, name=None):
    """The view's description of a ``vehicles.loader.Vehicle``: name, outline parts
    (JSON-able) and CG in body axes."""
    from sitl import dynamics

    parts = []
    for p in vehicle.geometry if vehicle is not None else []:
        parts.append(
            {
                "name": p.name,
                "color": p.color,
                "points_m": np.asarray(p.points_m).tolist(),
                "moves": p.moves,
                "hinge_m": None if p.hinge_m is None else np.asarray(p.hinge_m).tolist(),
            }
        )
    cg = vehicle.model.params[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3]
    return {
        "name": name or vehicle.name,
        "parts": parts,
        "cg_b_m": [float(c) for c in cg],
    }


def _vehicle_specs(sim):
    """Each vehicle's description, in sim.vehicles() order."""
    by_model = {id(spec.vehicle.model): spec.vehicle for spec in sim.scenario.vehicles}
    return [
        _vehicle_specs_from(by_model[id(fleet.model)], name) for name, fleet, _ in sim.vehicles()
    ]


def scenery_for(sim, names=None):
    """Scenery files for a simulation: ``names`` (names or paths), else every shipped
    scene within SCENERY_RADIUS_M of the scenario's origin."""
    from scenery import loader
    from sitl import environment as E

    p = sim.env.params
    if names is None:
        lat, lon = math.degrees(p[E.E_LAT0_RAD]), math.degrees(p[E.E_LON0_RAD])
        names = loader.near(lat, lon, SCENERY_RADIUS_M)
    return [str(loader.resolve(n)) for n in names]


class View:
    """The loop output that feeds the view process; see the module's docstring.

    ``View(sim, loop)`` starts the process (``start=False`` to start it later with
    :meth:`start`); ``url`` is the page. Add it to ``loop.outputs``.
    """

    def __init__(
        self,
        sim,
        loop=None,
        *,
        scenery=None,
        host=DEFAULT_HOST,
        port=DEFAULT_PORT,
        port_fallback=False,
        rate_hz=VIEW_RATE_HZ,
        panel_hz=PANEL_HZ,
        start=True,
    ):
        from sitl import dynamics as D
        from sitl import environment as E

        self.sim = sim
        self.loop = loop
        self.host, self.port = host, int(port)
        self.rate_hz, self.panel_hz = float(rate_hz), float(panel_hz)
        self.url = None
        self.proc = None
        self.resets = 0
        self._closed = False
        self._cols = [getattr(D, f"O_{f.upper()}") for f in FIELDS]
        self._order = {}
        for k, (_name, fleet, i) in enumerate(sim.vehicles()):
            self._order[(id(fleet), i)] = k
        self.n = len(self._order)
        p = sim.env.params
        self.spec = {
            "origin": [
                math.degrees(p[E.E_LAT0_RAD]),
                math.degrees(p[E.E_LON0_RAD]),
                float(p[E.E_H0_M]),
            ],
            "round_earth": bool(p[E.E_EARTH] == E.EARTH_ROUND),
            "ground_h_m": float(p[E.E_GROUND_H_M]),
            "a_m": float(p[E.E_A_M]),
            "f": float(p[E.E_F]),
            "scenery": scenery_for(sim, scenery),
            "vehicles": _vehicle_specs(sim),
            "scenario": getattr(sim.scenario, "name", ""),
            "host": host,
            "port": self.port,
            "port_fallback": bool(port_fallback),
            "rate_hz": self.rate_hz,
            "panel_hz": self.panel_hz,
        }
        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        self._dir = tempfile.mkdtemp(prefix="sitl-view-", dir=shm)
        self.spec["snapshot"] = os.path.join(self._dir, "snapshot.f64")
        self.snapshot = Snapshot(self.spec["snapshot"], self.n, create=True)
        self._header = np.zeros(HEADER_LEN)
        self._rows = np.zeros((self.n, len(FIELDS)))
        self.on_frame(sim, sim.t_s)
        if start:
            self.start()

    # -------------------------------------------------------------- the process
    def start(self):
        spec_path = os.path.join(self._dir, "spec.json")
        with open(spec_path, "w") as f:
            json.dump(self.spec, f)
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ)
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "bridge.view", "--serve", spec_path],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
            text=True,
            cwd=root,
        )
        atexit.register(self.close)
        line = self._read_line(READY_TIMEOUT_S)
        if not line.startswith("ready "):
            self.close()
            raise ViewError(
                line.partition(" ")[2]
                if line.startswith("error ")
                else (f"the view process did not start (said {line!r})")
            )
        self.url = line.split()[1]
        threading.Thread(target=self._drain, daemon=True).start()
        return self.url

    def _read_line(self, timeout):
        out = []

        def read():
            out.append(self.proc.stdout.readline())

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(timeout)
        return out[0].strip() if out else ""

    def _drain(self):
        try:
            for line in self.proc.stdout:
                if line.strip():
                    print(f"sitl: view: {line.rstrip()}", file=sys.stderr, flush=True)
        except (OSError, ValueError):
            pass

    # ------------------------------------------------------------------ output
    def on_frame(self, sim, t_s):
        """Loop output: copy the current state into the snapshot (never blocks)."""
        if self.snapshot is None:
            return
        rows = self._rows
        for fleet, out in sim.outputs():
            for i in range(out.shape[0]):
                k = self._order.get((id(fleet), i))
                if k is not None:
                    rows[k] = out[i, self._cols]
        h = self._header
        loop = self.loop
        h[1] = t_s
        h[2] = 1.0 if loop is not None and loop.paused else 0.0
        h[3] = 1.0 if loop is not None and loop.lockstep else 0.0
        h[4] = loop.speedup if loop is not None else 1.0
        h[5] = self.n
        h[6] = time.time()
        h[7] = self.resets
        self.snapshot.write(h[: len(HEADER)], rows)

    def on_reset(self, sim):
        self.resets += 1
        self.on_frame(sim, sim.t_s)

    def on_finish(self, _sim):
        stats = self.stats()
        if self.url:
            print(f"sitl: view {json.dumps(stats)}", flush=True)
        self.close()

    def stats(self):
        if self.snapshot is None:
            return {}
        out = self.snapshot.read_stats()
        out = {k: int(v) for k, v in out.items()}
        out["url"] = self.url
        return out

    def close(self):
        """End the view process and remove its files (idempotent)."""
        if self._closed:
            return
        self._closed = True
        proc = self.proc
        if proc is not None and proc.poll() is None:
            try:
                proc.stdin.close()  # the process ends when its stdin closes
            except OSError:
                pass
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.terminate()
                try:
                    proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5.0)
        if self.snapshot is not None:
            self.snapshot.close()
            self.snapshot = None
        for name in ("snapshot.f64", "spec.json"):
            try:
                os.unlink(os.path.join(self._dir, name))
            except OSError:
                pass
        try:
            os.rmdir(self._dir)
        except OSError:
            pass


# ========================================================================= CLI
def add_arguments(parser):
    """The view's options of ``sitl run``."""
    g = parser.add_argument_group("browser view (bridge/view.py)")
    g.add_argument("--no-view", action="store_true", help="no browser view")
    g.add_argument("--view-host", default=DEFAULT_HOST, metavar="HOST", help="bind address")
    g.add_argument(
        "--view-port",
        type=int,
        default=None,
        metavar="PORT",
        help=f"HTTP port of the view (default: the first free one of {DEFAULT_PORT}.."
        f"{DEFAULT_PORT + PORT_TRIES - 1}; 0 any free port)",
    )
    g.add_argument(
        "--view-rate",
        type=float,
        default=VIEW_RATE_HZ,
        metavar="HZ",
        help=f"most updates per second to a browser (default {VIEW_RATE_HZ:g}; the loop's "
        "--rate bounds it)",
    )
    g.add_argument(
        "--scenery",
        action="append",
        metavar="NAME|FILE",
        help="scenery to show (repeatable; default: the shipped scenes within "
        f"{SCENERY_RADIUS_M / 1000:g} km of the origin; 'none' for none)",
    )


def _scenery_arg(values):
    if values is None:
        return None
    return [v for v in values if v not in ("none", "off")]


def attach(args, loop, sim):
    """Start the view for ``sitl run`` (unless --no-view), add it to the loop's outputs
    and print its URL; returns the View or None. Raises ViewError."""
    if getattr(args, "no_view", False):
        return None
    from sitl.config import ConfigError

    try:
        view = View(
            sim,
            loop,
            scenery=_scenery_arg(args.scenery),
            host=args.view_host,
            port=DEFAULT_PORT if args.view_port is None else args.view_port,
            port_fallback=args.view_port is None,
            rate_hz=args.view_rate,
        )
    except ConfigError as e:
        raise ViewError(str(e)) from None
    loop.outputs.append(view)
    names = ", ".join(Path(s).stem for s in view.spec["scenery"]) or "none"
    print(
        f"sitl: view {view.url} (Meshcat; scenery: {names}; cameras chase, tower, cockpit, free)",
        flush=True,
    )
    return view


def add_snapshot_command(subparsers):
    """``sitl snapshot``: one out-the-window PNG by the seed's renderer."""
    s = subparsers.add_parser(
        "snapshot", help="write the pilot's view (the seed's renderer, scenery/render.py) to a PNG"
    )
    s.add_argument("--scenario", default="default", help="scenario file or name")
    s.add_argument("--vehicle", help="fly this vehicle (name or file) in the scenario")
    s.add_argument("--start", choices=("runway", "air"), help="as sitl run --start")
    s.add_argument("--out", default="view.png", help="PNG file (default view.png)")
    s.add_argument("--index", type=int, default=0, help="whose view: vehicle index (default 0)")
    s.add_argument("--time-s", type=float, default=0.0, help="simulate this long first, s")
    s.add_argument("--width", type=int, default=800)
    s.add_argument("--height", type=int, default=500)
    s.add_argument("--fov-deg", type=float, default=70.0, help="horizontal field of view")
    s.add_argument(
        "--eye-m",
        type=lambda t: tuple(float(x) for x in t.split(",")),
        help="the eye in body axes about the geometry reference, 'x,y,z' m",
    )
    s.add_argument("--scenery", action="append", metavar="NAME|FILE", help="as sitl run")
    s.set_defaults(func=cmd_snapshot)


def cmd_snapshot(args):
    from scenery import loader, render
    from sitl import dynamics as D
    from sitl import scenario as scenario_mod
    from sitl.sim import Simulation

    sc = scenario_mod.load(args.scenario, vehicle=args.vehicle, start=args.start)
    sim = Simulation(sc)
    if args.time_s > 0.0:
        sim.step(round(args.time_s / sim.dt_s))
    spec = {"vehicles": _vehicle_specs(sim)}
    names = scenery_for(sim, _scenery_arg(args.scenery))
    lat0, lon0, h0, round_earth, a, f = _origin(sim)
    scenes = [loader.load(n).place(lat0, lon0, h0, round_earth, a, f) for n in names]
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
    from sitl import environment as E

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


# ================================================================ pose geometry
def _field(row, name):
    return float(row[FIELDS.index(name)])


def c_b2n(row):
    """Body -> NED rotation of a snapshot row."""
    from scenery.render import dcm_ned_to_body

    return dcm_ned_to_body(
        math.radians(_field(row, "roll_deg")),
        math.radians(_field(row, "pitch_deg")),
        math.radians(_field(row, "yaw_deg")),
    ).T


def reference_point(row, vehicle):
    """NED position of the vehicle's geometry reference point (the CG is in the row)."""
    cg = np.array([_field(row, "n_m"), _field(row, "e_m"), _field(row, "d_m")])
    return cg - c_b2n(row) @ np.asarray(vehicle["cg_b_m"])


def pilot_eye(row, vehicle, eye_b=None):
    """(eye NED, C_n2e) of the pilot: body axes, at eye_b about the reference point."""
    from scenery.render import DEFAULT_EYE_B_M

    c = c_b2n(row)
    eye_b = np.asarray(DEFAULT_EYE_B_M if eye_b is None else eye_b, dtype=float)
    return reference_point(row, vehicle) + c @ eye_b, c.T


def surface_deg(row, moves):
    """Deflection (deg) driving a moving part, and the direction its trailing edge then
    goes in body axes (the vehicle files' conventions)."""
    if moves == "elevator":
        return _field(row, "elevator_deg"), np.array([0.0, 0.0, 1.0])  # TE down
    if moves == "aileron":
        return _field(row, "aileron_deg"), np.array([0.0, 0.0, 1.0])  # left TE down
    if moves == "aileron_right":
        return _field(row, "aileron_deg"), np.array([0.0, 0.0, -1.0])  # right TE up
    if moves == "rudder":
        return _field(row, "rudder_deg"), np.array([0.0, -1.0, 0.0])  # TE left
    if moves == "flap":
        return _field(row, "flap_deg"), np.array([0.0, 0.0, 1.0])  # TE down
    return 0.0, np.zeros(3)


def rotation(axis, angle_rad):
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def hinge_transform(part, row):
    """4x4 transform (body axes) of a moving part: its rotation about its hinge line by
    the deflection, the sense chosen so that the trailing edge moves as the sign
    convention says."""
    deg, te_dir = surface_deg(row, part["moves"])
    h0, h1 = np.asarray(part["hinge_m"], dtype=float)
    axis = (h1 - h0) / np.linalg.norm(h1 - h0)
    pts = np.asarray(part["points_m"], dtype=float)
    arm = pts.mean(axis=0) - h0
    arm -= axis * (arm @ axis)
    sense = 1.0 if np.cross(axis, arm) @ te_dir >= 0.0 else -1.0
    R = rotation(axis, sense * math.radians(deg))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = h0 - R @ h0
    return T


def _vehicle_world_polygons(row, vehicle, name):
    from scenery.loader import Polygon

    c = c_b2n(row)
    ref = reference_point(row, vehicle)
    out = []
    for p in vehicle["parts"]:
        pts = np.asarray(p["points_m"], dtype=float)
        if p["moves"]:
            T = hinge_transform(p, row)
            pts = pts @ T[:3, :3].T + T[:3, 3]
        rgb = tuple(int(p["color"][i : i + 2], 16) for i in (1, 3, 5))
        out.append(Polygon(f"{name}.{p['name']}", p["name"], pts @ c.T + ref, rgb))
    return out


def camera_rig(eye_ned, forward_ned, up_hint=(0.0, 0.0, -1.0)):
    """4x4 world (Meshcat Z-up) transform of /Cameras/default for a camera at eye_ned
    looking along forward_ned: the rig's x is right, y forward, z up (the viewer's
    rotated camera looks along the rig's +y)."""
    f = np.asarray(forward_ned, dtype=float)
    f = f / np.linalg.norm(f)
    up = np.asarray(up_hint, dtype=float)
    r = np.cross(f, up)  # right = forward x up (NED: f=N, up=-D -> E)
    if np.linalg.norm(r) < 1e-6:
        r = np.cross(f, [1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    T = np.eye(4)
    T[:3, 0] = NED_TO_ZUP @ r
    T[:3, 1] = NED_TO_ZUP @ f
    T[:3, 2] = NED_TO_ZUP @ u
    T[:3, 3] = NED_TO_ZUP @ np.asarray(eye_ned, dtype=float)
    return T


# ============================================================ Meshcat commands
def _ext(arr):
    import umsgpack

    codes = {np.dtype(np.float32): 0x17, np.dtype(np.uint32): 0x16, np.dtype(np.uint8): 0x12}
    arr = np.ascontiguousarray(arr)
    return umsgpack.Ext(codes[arr.dtype], arr.tobytes())


def _attr(arr, item_size):
    names = {np.dtype(np.float32): "Float32Array", np.dtype(np.uint32): "Uint32Array"}
    return {
        "itemSize": item_size,
        "type": names[arr.dtype],
        "array": _ext(arr),
        "normalized": False,
    }


_uid = [0]


def _uuid():
    import uuid

    return str(uuid.uuid4())


def mesh_object(positions, faces, material, colors=None, uvs=None, render_order=None, kind="Mesh"):
    """three.js JSON (Object format 4.5) of a BufferGeometry mesh, lines or points."""
    g, m, o = _uuid(), _uuid(), _uuid()
    attrs = {"position": _attr(np.asarray(positions, dtype=np.float32).reshape(-1), 3)}
    if colors is not None:
        attrs["color"] = _attr(np.asarray(colors, dtype=np.float32).reshape(-1), 3)
    if uvs is not None:
        attrs["uv"] = _attr(np.asarray(uvs, dtype=np.float32).reshape(-1), 2)
    data = {"attributes": attrs}
    if faces is not None:
        data["index"] = _attr(np.asarray(faces, dtype=np.uint32).reshape(-1), 1)
    mat = dict(material)
    mat["uuid"] = m
    obj = {
        "metadata": {"version": 4.5, "type": "Object"},
        "geometries": [{"uuid": g, "type": "BufferGeometry", "data": data}],
        "materials": [mat],
        "object": {
            "uuid": o,
            "type": kind,
            "geometry": g,
            "material": m,
            "matrix": list(np.eye(4).flatten()),
        },
    }
    if render_order is not None:
        obj["object"]["renderOrder"] = int(render_order)
    texture = mat.pop("_texture", None)
    if texture is not None:
        t, i = _uuid(), _uuid()
        obj["textures"] = [
            {
                "uuid": t,
                "image": i,
                "wrap": [1000, 1000],
                "repeat": [1, 1],
                "magFilter": 1003,  # nearest: crisp texels up close
                "minFilter": 1008,  # linear mipmap linear
                "anisotropy": 4,
            }
        ]
        obj["images"] = [{"uuid": i, "url": texture}]
        mat["map"] = t
    return obj


def cmd_object(path, obj):
    return {"type": "set_object", "path": path, "object": obj}


def cmd_transform(path, T):
    return {
        "type": "set_transform",
        "path": path,
        "matrix": [float(x) for x in np.asarray(T).T.flatten()],
    }


def cmd_property(path, key, value):
    return {"type": "set_property", "path": path, "property": key, "value": value}


def _rgbf(rgb):
    return [c / 255.0 for c in rgb]


def _hexint(rgb):
    return (int(rgb[0]) << 16) | (int(rgb[1]) << 8) | int(rgb[2])


def _png_data_url(image):
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image, "RGB").save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def scenery_commands(scenes, ground_d_m, far_m=30000.0):
    """Meshcat commands drawing placed scenes (and the endless ground plane)."""
    from scenery.loader import triangulate

    cmds = []
    tex_urls = {}

    def tex_url(tex):
        if tex.name not in tex_urls:
            tex_urls[tex.name] = _png_data_url(tex.image)
        return tex_urls[tex.name]

    def uv_of(poly):
        rel = poly.points - poly.origin
        return np.column_stack(
            [rel @ poly.u_axis / poly.texture.size_m[0], rel @ poly.v_axis / poly.texture.size_m[1]]
        )

    for si, scene in enumerate(scenes):
        base = f"/sitl/scenery/{si}_{Path(scene.file).stem}"
        if si == 0:
            r = far_m
            ground = np.array(
                [[r, -r, ground_d_m], [r, r, ground_d_m], [-r, r, ground_d_m], [-r, -r, ground_d_m]]
            )
            faces = [[0, 1, 2], [0, 2, 3]]
            tex = scene.ground_texture
            if tex is not None:
                uvs = np.column_stack([ground[:, 1] / tex.size_m[0], ground[:, 0] / tex.size_m[1]])
                mat = {
                    "type": "MeshBasicMaterial",
                    "color": 0xFFFFFF,
                    "side": 2,
                    "depthWrite": False,
                    "_texture": tex_url(tex),
                }
            else:
                uvs = None
                mat = {
                    "type": "MeshBasicMaterial",
                    "color": _hexint(scene.ground_rgb),
                    "side": 2,
                    "depthWrite": False,
                }
            cmds.append(
                cmd_object(
                    f"{base}/ground", mesh_object(ground, faces, mat, uvs=uvs, render_order=-10)
                )
            )
            cmds.append(cmd_property("/Background", "top_color", _rgbf(scene.sky_rgb)))
            cmds.append(cmd_property("/Background", "bottom_color", _rgbf(scene.horizon_rgb)))
        groups = {}
        for poly in scene.polygons:
            layer = poly.layer
            key = (
                "layer" if layer is not None else "objects",
                layer,
                poly.texture.name if poly.texture else None,
            )
            groups.setdefault(key, []).append(poly)
        for (kind, layer, tex_name), polys in sorted(
            groups.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0, kv[0][2] or "")
        ):
            pos, cols, faces, uvs = [], [], [], []
            n = 0
            for poly in polys:
                tris = triangulate(poly.points)
                pos.append(poly.points)
                cols.append(np.tile(_rgbf(poly.rgb), (len(poly.points), 1)))
                faces.append(tris + n)
                if tex_name:
                    uvs.append(uv_of(poly))
                n += len(poly.points)
            pos = np.concatenate(pos)
            faces = np.concatenate(faces)
            name = f"layer{layer}" if kind == "layer" else "objects"
            if tex_name:
                name += f"_{tex_name}"
                mat = {
                    "type": "MeshBasicMaterial" if kind == "layer" else "MeshLambertMaterial",
                    "color": 0xFFFFFF,
                    "side": 2,
                    "_texture": tex_url(polys[0].texture),
                }
                colors = None
                uv = np.concatenate(uvs)
            else:
                mat = {
                    "type": "MeshBasicMaterial" if kind == "layer" else "MeshLambertMaterial",
                    "color": 0xFFFFFF,
                    "vertexColors": True,
                    "side": 2,
                }
                colors = np.concatenate(cols)
                uv = None
            order = None
            if kind == "layer":
                mat["depthWrite"] = False
                order = -9 + layer
            cmds.append(
                cmd_object(
                    f"{base}/{name}",
                    mesh_object(pos, faces, mat, colors=colors, uvs=uv, render_order=order),
                )
            )
        if scene.lines:
            segs = np.concatenate([ln.segments() for ln in scene.lines]).reshape(-1, 3)
            cols = np.concatenate(
                [np.tile(_rgbf(ln.rgb), (2 * (len(ln.points) - 1), 1)) for ln in scene.lines]
            )
            mat = {"type": "LineBasicMaterial", "color": 0xFFFFFF, "vertexColors": True}
            cmds.append(
                cmd_object(
                    f"{base}/lines", mesh_object(segs, None, mat, colors=cols, kind="LineSegments")
                )
            )
        by_size = {}
        for m in scene.markers:
            by_size.setdefault(m.size_m, []).append(m)
        for i, (size, marks) in enumerate(sorted(by_size.items())):
            pos = np.array([m.position for m in marks])
            cols = np.array([_rgbf(m.rgb) for m in marks])
            mat = {
                "type": "PointsMaterial",
                "color": 0xFFFFFF,
                "size": float(size),
                "vertexColors": True,
                "sizeAttenuation": True,
            }
            cmds.append(
                cmd_object(
                    f"{base}/markers{i}", mesh_object(pos, None, mat, colors=cols, kind="Points")
                )
            )
    return cmds


def vehicle_commands(k, vehicle):
    """Meshcat commands drawing one vehicle's outline parts under /sitl/vehicles/k."""
    from scenery.loader import triangulate

    cmds = []
    for p in vehicle["parts"]:
        pts = np.asarray(p["points_m"], dtype=float)
        rgb = tuple(int(p["color"][i : i + 2], 16) for i in (1, 3, 5))
        mat = {
            "type": "MeshLambertMaterial",
            "color": _hexint(rgb),
            "emissive": _hexint(tuple(int(0.35 * c) for c in rgb)),
            "side": 2,
        }
        cmds.append(
            cmd_object(f"/sitl/vehicles/{k}/{p['name']}", mesh_object(pts, triangulate(pts), mat))
        )
    if not vehicle["parts"]:  # no outline: a marker box of 1 m
        pts = np.array([[1, 0, 0], [-1, 0.7, 0], [-1, -0.7, 0]], dtype=float)
        mat = {"type": "MeshLambertMaterial", "color": 0xE0B020, "side": 2}
        cmds.append(cmd_object(f"/sitl/vehicles/{k}/marker", mesh_object(pts, [[0, 1, 2]], mat)))
    return cmds


# ================================================================== view process
PAGE = r"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>sitl view</title>
<style>
 html, body { margin: 0; height: 100%; overflow: hidden; background: #203040;
   font-family: DejaVu Sans Mono, monospace; }
 #wrap { display: flex; height: 100vh; }
 #view { position: relative; flex: 1 1 auto; min-width: 0; }
 #meshcat-pane { width: 100%; height: 100vh; overflow: hidden; }
 #hud { position: absolute; left: 8px; top: 8px; padding: 6px 10px; color: #9f9;
   background: rgba(0, 20, 0, 0.55); font-size: 14px; line-height: 1.35; white-space: pre;
   pointer-events: none; border-radius: 4px; }
 #hud .state { color: #ff8; }
 #side { flex: 0 0 336px; color: #dde; padding: 8px; font-size: 12px; box-sizing: border-box; }
 #panel { width: 320px; height: 240px; background: #000; display: block;
   image-rendering: pixelated; }
 button { font: inherit; margin: 2px; }
 button.on { background: #8c8; }
</style></head>
<body><div id="wrap">
 <div id="view"><div id="meshcat-pane"></div><div id="hud">connecting...</div></div>
 <div id="side">
  <div>out of the window (seed 5.2 renderer)</div>
  <img id="panel" alt="pilot's view">
  <div id="cams"></div>
  <div id="info"></div>
  <div style="margin-top:6px">keys: c camera, v vehicle</div>
 </div>
</div>
<script src="/static/main.min.js"></script>
<script>
"use strict";
const qs = new URLSearchParams(location.search);
const viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
const orbit = viewer.controls;
const fixed = { update() {}, enabled: false, dispose() {} };
const CAMERAS = ["chase", "tower", "cockpit", "free"];
const S = window.sitl = { frames: 0, scene: false, hud: null, camera: qs.get("camera") || "chase",
  vehicle: parseInt(qs.get("vehicle") || "0"), panels: 0, connected: false, messages: 0 };
if (qs.get("gui") === "0") { viewer.gui.domElement.style.display = "none"; }
let ws = null;
function send(obj) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(obj)); }
function setCamera(mode) {
  S.camera = mode;
  viewer.controls = (mode === "free") ? orbit : fixed;
  orbit.enabled = (mode === "free");
  send({ camera: mode, vehicle: S.vehicle });
  drawButtons();
}
function drawButtons() {
  const el = document.getElementById("cams");
  el.innerHTML = "";
  for (const c of CAMERAS) {
    const b = document.createElement("button");
    b.textContent = c; if (c === S.camera) b.className = "on";
    b.onclick = () => setCamera(c); el.appendChild(b);
  }
}
function fmt(x, d) {
  if (x === null || x === undefined || !isFinite(x)) return "--";
  const s = x.toFixed(d);
  return (parseFloat(s) === 0) ? (0).toFixed(d) : s;
}
function showHud(m) {
  S.hud = m;
  const v = m.vehicles[Math.min(S.vehicle, m.vehicles.length - 1)];
  if (!v) return;
  const state = m.lockstep ? "LOCKSTEP" : (m.paused ? "PAUSED" : "running");
  const hdg = ((v.yaw_deg % 360) + 360) % 360;
  document.getElementById("hud").innerHTML =
    `${v.name}   <span class="state">${state}</span>  t ${fmt(m.t_s, 1)} s  ` +
    `x${m.speedup > 1e9 ? "max" : fmt(m.speedup, 1)}\n` +
    `airspeed ${fmt(v.airspeed_mps * 1.943844, 0)} kt  (${fmt(v.airspeed_mps, 1)} m/s)\n` +
    `altitude ${fmt(v.h_msl_m / 0.3048, 0)} ft MSL  ` +
    `(${fmt(v.h_msl_m, 1)} m; ${fmt(v.agl_m, 1)} m AGL)\n` +
    `heading  ${fmt(hdg, 0).padStart(3, "0")} deg   ` +
    `bank ${fmt(v.roll_deg, 0)}  pitch ${fmt(v.pitch_deg, 0)}\n` +
    `vertical ${fmt(-v.vd_mps / 0.3048 * 60, 0)} ft/min  (${fmt(-v.vd_mps, 1)} m/s)\n` +
    `throttle ${fmt(v.throttle * 100, 0)} %   ${fmt(v.rpm, 0)} rpm\n` +
    `elev ${fmt(v.elevator_deg, 1)}  ail ${fmt(v.aileron_deg, 1)}  ` +
    `rud ${fmt(v.rudder_deg, 1)}  flap ${fmt(v.flap_deg, 0)}`;
  document.getElementById("info").textContent =
    `${m.scenario}\nvehicle ${S.vehicle + 1}/${m.vehicles.length}, camera ${S.camera}\n` +
    `frames ${S.frames}, panel ${S.panels}`;
}
function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { S.connected = true; setCamera(S.camera); };
  ws.onmessage = (msg) => {
    S.messages++;
    if (typeof msg.data !== "string") {
      viewer.handle_command_bytearray(new Uint8Array(msg.data));
      return;
    }
    const m = JSON.parse(msg.data);
    if (m.type === "frame") { S.frames++; S.t_s = m.t_s; }
    else if (m.type === "scene") { S.scene = true; S.vehicles = m.vehicles; }
    else if (m.type === "hud") { showHud(m); }
    else if (m.type === "panel") { document.getElementById("panel").src = m.png; S.panels++; }
  };
  ws.onclose = () => {
    S.connected = false;
    document.getElementById("hud").textContent = "disconnected; retrying";
    setTimeout(connect, 1000); };
}
document.addEventListener("keydown", (e) => {
  if (e.key === "c") setCamera(CAMERAS[(CAMERAS.indexOf(S.camera) + 1) % CAMERAS.length]);
  if (e.key === "v" && S.vehicles) {
    S.vehicle = (S.vehicle + 1) % S.vehicles;
    setCamera(S.camera);
  }
});
drawButtons();
connect();
</script></body></html>
"""


def _meshcat_dist():
    import importlib.util

    spec = importlib.util.find_spec("meshcat")
    if spec is None or not spec.submodule_search_locations:
        raise ViewError("the meshcat package is not installed")
    return os.path.join(list(spec.submodule_search_locations)[0], "viewer", "dist")


class _Client:
    def __init__(self, handler):
        self.handler = handler
        self.camera = "chase"
        self.vehicle = 0
        self.pending = None
        self.pending_since = 0.0
        self.fov = None
        self.ready = False


class Server:
    """The view process: serves the page and pushes frames (see the module docstring)."""

    def __init__(self, spec):
        from scenery import loader, render

        self.spec = spec
        self.vehicles = spec["vehicles"]
        lat0, lon0, h0 = spec["origin"]
        self.h0 = h0
        self.scenes = [
            loader.load(p).place(lat0, lon0, h0, spec["round_earth"], spec["a_m"], spec["f"])
            for p in spec["scenery"]
        ]
        self.ground_h_m = self.scenes[0].ground_h_m if self.scenes else spec["ground_h_m"]
        self.snapshot = Snapshot(spec["snapshot"], len(self.vehicles))
        self.tower = None
        for s in self.scenes:
            for c in s.cameras:
                if c.name == "tower" and self.tower is None:
                    self.tower = c.position
        import umsgpack

        self.pack = umsgpack.packb
        static = [cmd_transform("/sitl", _homogeneous(NED_TO_ZUP))]
        static += [cmd_property("/Grid", "visible", False), cmd_property("/Axes", "visible", False)]
        static += [
            cmd_property("/Lights/AmbientLight/<object>", "intensity", 0.75),
            cmd_property("/Lights/FillLight/<object>", "intensity", 0.5),
            cmd_property("/Lights/FillLight/<object>", "position", [-4.0, 6.0, 10.0]),
            cmd_property("/Cameras/default/rotated/<object>", "far", 40000.0),
            cmd_property("/Cameras/default/rotated/<object>", "near", 0.5),
            cmd_property("/Cameras/default/rotated/<object>", "fov", 55.0),
        ]
        static += scenery_commands(self.scenes, self.h0 - self.ground_h_m)
        for k, v in enumerate(self.vehicles):
            static += vehicle_commands(k, v)
        self.static = [self.pack(c) for c in static]
        self.clients = set()
        self.counters = dict.fromkeys(STATS, 0)
        self.last_seq = -1.0
        self.last = None
        self.trails = [[] for _ in self.vehicles]
        self.trail_t = -math.inf
        self.trail_sent = -math.inf
        self.resets = 0
        self.hud_t = -math.inf
        self.panel_png = None
        self.panel_vehicle = 0
        self.panel_busy = False
        self.renderer = render.Renderer(self.scenes, render.Screen.from_fov(320, 240, 70.0))
        self._stop = threading.Event()

    # ------------------------------------------------------------------ frames
    def tick(self):
        self.counters["ticks"] += 1
        got = self.snapshot.read()
        if got is None:
            return
        header, rows = got
        seq = header[0]
        if seq == self.last_seq:
            return
        self.last_seq = seq
        self.last = (header, rows)
        now = time.monotonic()
        if int(header[7]) != self.resets:
            self.resets = int(header[7])
            self.trails = [[] for _ in self.vehicles]
            self.trail_sent = -math.inf
        if now - self.trail_t >= TRAIL_EVERY_S:
            self.trail_t = now
            for k, row in enumerate(rows):
                p = [_field(row, "n_m"), _field(row, "e_m"), _field(row, "d_m")]
                tr = self.trails[k]
                if not tr or math.dist(tr[-1], p) > 0.5:
                    tr.append(p)
                    del tr[: max(0, len(tr) - int(TRAIL_S / TRAIL_EVERY_S))]
        common = []
        for k, (row, v) in enumerate(zip(rows, self.vehicles, strict=True)):
            T = np.eye(4)
            T[:3, :3] = c_b2n(row)
            T[:3, 3] = reference_point(row, v)
            common.append(self.pack(cmd_transform(f"/sitl/vehicles/{k}", T)))
            for p in v["parts"]:
                if p["moves"]:
                    common.append(
                        self.pack(
                            cmd_transform(
                                f"/sitl/vehicles/{k}/{p['name']}", hinge_transform(p, row)
                            )
                        )
                    )
        if now - self.trail_sent >= 1.0:
            self.trail_sent = now
            for k, tr in enumerate(self.trails):
                if len(tr) >= 2:
                    pts = np.repeat(np.array(tr), 2, axis=0)[1:-1]
                    mat = {"type": "LineBasicMaterial", "color": 0xFF40C0}
                    common.append(
                        self.pack(
                            cmd_object(
                                f"/sitl/trails/{k}",
                                mesh_object(pts, None, mat, kind="LineSegments"),
                            )
                        )
                    )
        frame_msg = json.dumps({"type": "frame", "t_s": float(header[1]), "seq": seq})
        hud = None
        if now - self.hud_t >= 1.0 / HUD_HZ:
            self.hud_t = now
            hud = self.hud_message(header, rows)
        for c in list(self.clients):
            if not c.ready:
                continue
            if c.pending is not None and not c.pending.done():
                self.counters["frames_dropped"] += 1
                if now - c.pending_since > STALLED_S:  # gone quiet for good: hang up
                    self.clients.discard(c)
                    c.handler.close()
                continue
            try:
                for m in common:
                    c.handler.write_message(m, binary=True)
                for m in self.camera_commands(c, rows):
                    c.handler.write_message(self.pack(m), binary=True)
                if hud is not None:
                    c.handler.write_message(hud)
                c.pending = c.handler.write_message(frame_msg)
                c.pending_since = now
                self.counters["frames_sent"] += 1
            except Exception:  # noqa: BLE001 - a closed browser: forget it
                self.clients.discard(c)
        self.counters["clients"] = len(self.clients)
        self.snapshot.write_stats([self.counters[k] for k in STATS])

    def hud_message(self, header, rows):
        from scenery.loader import ground_height_m

        vs = []
        for row, v in zip(rows, self.vehicles, strict=True):
            d = {f: _field(row, f) for f in FIELDS}
            d["name"] = v["name"]
            g = ground_height_m(self.scenes, d["n_m"], d["e_m"], self.ground_h_m)
            d["agl_m"] = d["h_msl_m"] - g
            vs.append(d)
        speed = float(header[4])
        return json.dumps(
            {
                "type": "hud",
                "t_s": float(header[1]),
                "paused": bool(header[2]),
                "lockstep": bool(header[3]),
                "speedup": speed if math.isfinite(speed) else 1e12,
                "scenario": self.spec.get("scenario", ""),
                "vehicles": vs,
            }
        )

    def camera_commands(self, c, rows):
        if c.camera == "free" or not len(rows):
            return []
        k = min(max(c.vehicle, 0), len(rows) - 1)
        row, v = rows[k], self.vehicles[k]
        p = reference_point(row, v)
        out = []
        fov = 55.0
        if c.camera == "chase":
            psi = math.radians(_field(row, "yaw_deg"))
            span = _span(v)
            dist = max(12.0, 1.5 * span)
            fwd = np.array([math.cos(psi), math.sin(psi), 0.0])
            eye = p - dist * fwd + np.array([0.0, 0.0, -0.22 * dist])
            target = p + np.array([0.0, 0.0, -0.5])
            T = camera_rig(eye, target - eye)
        elif c.camera == "tower":
            eye = (
                self.tower
                if self.tower is not None
                else np.array([300.0, 300.0, self.h0 - self.ground_h_m - 30.0])
            )
            dist = max(1.0, float(np.linalg.norm(p - eye)))
            fov = float(np.clip(math.degrees(2.0 * math.atan(25.0 / dist)), 3.0, 60.0))
            T = camera_rig(eye, p - eye)
        else:  # cockpit
            eye, c_n2e = pilot_eye(row, v)
            T = camera_rig(eye, c_n2e[0], up_hint=-c_n2e[2])
        out.append(cmd_transform("/Cameras/default", T))
        if c.fov is None or abs(c.fov - fov) > 0.2:
            c.fov = fov
            out.append(cmd_property("/Cameras/default/rotated/<object>", "fov", fov))
        return out

    # ------------------------------------------------------------------- panel
    def panel_loop(self):
        while not self._stop.is_set():
            t0 = time.monotonic()
            if self.clients and self.last is not None:
                try:
                    self.render_panel()
                except Exception as e:  # noqa: BLE001 - keep serving
                    print(f"panel: {type(e).__name__}: {e}", flush=True)
                    time.sleep(5.0)
            self._stop.wait(max(0.01, 1.0 / self.spec["panel_hz"] - (time.monotonic() - t0)))

    def render_panel(self):
        header, rows = self.last
        k = min(self.panel_vehicle, len(rows) - 1)
        if k < 0:
            return
        eye, c_n2e = pilot_eye(rows[k], self.vehicles[k])
        extra = []
        for j, row in enumerate(rows):
            if j != k:
                extra += _vehicle_world_polygons(row, self.vehicles[j], f"v{j}")
        img = self.renderer.render(eye, c_n2e, extra)
        self.panel_png = img
        msg = json.dumps({"type": "panel", "png": _png_data_url(img)})
        self.counters["panel_frames"] += 1
        self.ioloop.add_callback(self._broadcast_text, msg)

    def _broadcast_text(self, msg):
        for c in list(self.clients):
            if not c.ready or (c.pending is not None and not c.pending.done()):
                continue  # a browser that is behind skips this panel too
            try:
                c.pending = c.handler.write_message(msg)
            except Exception:  # noqa: BLE001
                self.clients.discard(c)

    # ------------------------------------------------------------------- server
    def make_app(self):
        import tornado.web
        import tornado.websocket

        server = self

        class Page(tornado.web.RequestHandler):
            def get(self):
                self.set_header("Cache-Control", "no-store")
                self.write(PAGE)

        class State(tornado.web.RequestHandler):
            def get(self):
                self.set_header("Content-Type", "application/json")
                if server.last is None:
                    self.write("{}")
                else:
                    self.write(server.hud_message(*server.last))

        class Panel(tornado.web.RequestHandler):
            def get(self):
                if server.panel_png is None and server.last is not None:
                    server.render_panel_now()
                if server.panel_png is None:
                    raise tornado.web.HTTPError(503)
                import io

                from PIL import Image

                buf = io.BytesIO()
                Image.fromarray(server.panel_png, "RGB").save(buf, format="PNG")
                self.set_header("Content-Type", "image/png")
                self.write(buf.getvalue())

        class Socket(tornado.websocket.WebSocketHandler):
            def open(self):
                self.set_nodelay(True)
                try:  # a small kernel buffer: a stalled browser is seen stalled soon
                    sock = self.ws_connection.stream.socket
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
                except (AttributeError, OSError):
                    pass
                self.client = _Client(self)
                server.clients.add(self.client)
                server.counters["connections"] += 1
                for m in server.static:
                    self.write_message(m, binary=True)
                self.write_message(json.dumps({"type": "scene", "vehicles": len(server.vehicles)}))
                self.client.ready = True

            def on_message(self, message):
                try:
                    m = json.loads(message)
                except ValueError:
                    return
                if not isinstance(m, dict):
                    return
                if m.get("camera") in ("chase", "tower", "cockpit", "free"):
                    self.client.camera = m["camera"]
                    self.client.fov = None
                    if m["camera"] == "free":
                        for cmd in (
                            cmd_transform("/Cameras/default", np.eye(4)),
                            cmd_property(
                                "/Cameras/default/rotated/<object>", "position", [60.0, 40.0, 60.0]
                            ),
                            cmd_property("/Cameras/default/rotated/<object>", "fov", 55.0),
                        ):
                            self.write_message(server.pack(cmd), binary=True)
                    else:
                        for cmd in (
                            cmd_property(
                                "/Cameras/default/rotated/<object>", "position", [0.0, 0.0, 0.0]
                            ),
                            cmd_property(
                                "/Cameras/default/rotated/<object>",
                                "quaternion",
                                [0.0, 0.0, 0.0, 1.0],
                            ),
                        ):
                            self.write_message(server.pack(cmd), binary=True)
                v = m.get("vehicle")
                if isinstance(v, int) and 0 <= v < len(server.vehicles):
                    self.client.vehicle = v
                    server.panel_vehicle = v

            def on_close(self):
                server.clients.discard(getattr(self, "client", None))

            def check_origin(self, origin):
                return True

        return tornado.web.Application(
            [
                (r"/", Page),
                (r"/state.json", State),
                (r"/panel.png", Panel),
                (r"/ws", Socket),
                (r"/static/(.*)", tornado.web.StaticFileHandler, {"path": _meshcat_dist()}),
            ],
            websocket_max_message_size=1 << 20,
            log_function=lambda _handler: None,  # no access log
        )

    def render_panel_now(self):
        try:
            header, rows = self.last
            self.render_panel()
        except Exception:  # noqa: BLE001
            pass

    def run(self):
        import asyncio

        import tornado.httpserver
        import tornado.ioloop
        from tornado.iostream import StreamClosedError
        from tornado.websocket import WebSocketClosedError

        async def main():
            app = self.make_app()
            http = tornado.httpserver.HTTPServer(app)
            port0 = self.spec["port"]
            tries = range(port0, port0 + PORT_TRIES) if self.spec.get("port_fallback") else [port0]
            sockets = None
            for port in tries:
                try:
                    sockets = tornado.netutil.bind_sockets(port, self.spec["host"])
                    break
                except OSError as e:
                    why = e.strerror
            if sockets is None:
                taken = f"{port0}" if len(tries) == 1 else f"{port0}..{port0 + len(tries) - 1}"
                print(
                    f"error cannot listen on {self.spec['host']}:{taken}: {why} (--view-port 0 "
                    "takes any free port; --no-view turns the view off)",
                    flush=True,
                )
                return 2
            http.add_sockets(sockets)
            port = sockets[0].getsockname()[1]
            self.ioloop = tornado.ioloop.IOLoop.current()
            done = asyncio.Event()
            loop = asyncio.get_running_loop()

            gone = (asyncio.CancelledError, WebSocketClosedError, StreamClosedError)

            def quiet(loop, context):  # writes to browsers that left: nothing to report
                if not isinstance(context.get("exception"), gone):
                    loop.default_exception_handler(context)

            loop.set_exception_handler(quiet)

            def watch_stdin():
                try:
                    while sys.stdin.readline():
                        pass
                except (OSError, ValueError):
                    pass
                loop.call_soon_threadsafe(done.set)

            threading.Thread(target=watch_stdin, daemon=True).start()
            threading.Thread(target=self.panel_loop, daemon=True).start()
            pc = tornado.ioloop.PeriodicCallback(self.tick, 1000.0 / self.spec["rate_hz"])
            pc.start()
            print(f"ready http://{self.spec['host']}:{port}/", flush=True)
            await done.wait()
            pc.stop()
            self._stop.set()
            http.stop()
            return 0

        import tornado.netutil

        return asyncio.run(main())


def _homogeneous(R):
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _span(vehicle):
    ys = [y for p in vehicle["parts"] for _, y, _ in p["points_m"]]
    return (max(ys) - min(ys)) if ys else 10.0


def serve(spec_path):
    """Entry point of the view process."""
    with open(spec_path) as f:
        spec = json.load(f)
    try:
        server = Server(spec)
    except Exception as e:  # noqa: BLE001 - tell the parent why, in one line
        print(f"error {type(e).__name__}: {e}".replace("\n", " "), flush=True)
        return 2
    return server.run()


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bridge.view", description="the view process")
    p.add_argument("--serve", metavar="SPEC", required=True, help="spec file written by View")
    args = p.parse_args(argv)
    return serve(args.serve)


if __name__ == "__main__":
    sys.exit(main())
