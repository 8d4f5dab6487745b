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
3-D view, the seed's renderer (``sitl.runtime.render``) draws the selected vehicle's pilot's
eye view at ``panel_hz`` (4) as a PNG, in the view process.

Vehicles from other processes (Zenoh)
-------------------------------------
When the simulator's Zenoh endpoint is on (``bridge/zenoh_bridge.py``; not with
``--no-zenoh``), the view process joins the same network as a Zenoh client (``sitl
run --view-no-remote`` turns this off). The simulator tells it, once its loop runs, the
endpoints to connect to: those its own session listens on (a wildcard host becomes
loopback; a port 0 cannot be reached and is left out) and its ``--zenoh-connect`` ones,
with the rest of its Zenoh configuration (TLS, user/password; not its id, plugins or
listeners). The view subscribes to ``sitl/*/*/state`` and to the ``sitl/*/*/alive``
liveliness tokens and draws every vehicle whose ``<sim>`` is not its own simulator's
(those come from the snapshot): at the published ECEF position (or, without it, the
geodetic latitude, longitude and height) in this scene's NED metres about the
scenario's origin, ``n = C_e2n(origin) (r_ecef - r_ecef(origin))`` (the frame both
Earth models of ``sitl.physics.dynamics`` use for ``n_m, e_m, d_m``), and with its attitude
(Euler angles, deg) and velocity (m/s) turned from the NED at its own latitude and
longitude into this scene's NED (a flat-Earth simulator's angles are about its origin's
NED: 0.009 deg per km between the two, not corrected). Its outline is the
vehicle file its ``info`` queryable names (``vehicle_file``, else ``model``; loaded by
``sitl.runtime.vehicle_file``), else a generic airplane, tinted with a colour of
``REMOTE_COLORS`` that also marks it (a dot of fixed size on screen), its trail and its
name in the side panel. Paths: ``/sitl/remote/<sim>/<vehicle>`` (pose and parts, as
``/sitl/vehicles/<k>``) and ``/sitl/remote_trails/<sim>/<vehicle>``. A vehicle goes
when its liveliness token goes (a simulator that ends or dies: within Zenoh's lease,
10 s by default; later states are ignored until the token is back) or after
``REMOTE_TIMEOUT_S`` wall seconds without a state (it comes back with the next one).
Zenoh's threads only keep the latest sample per vehicle; decoding and drawing happen in
the view's tick. The commands that add or remove a vehicle go to every browser at once
(never dropped, a new browser gets them with the scene); poses go with the frames,
which the own snapshot paces as before: when it is still (lockstep waiting for an
autopilot) remote states alone send at most 10 frames a second. ``/state.json`` lists
them after the own vehicles (``"remote": true``, with ``sim``, ``vehicle``, ``model``,
``outline`` (the vehicle file or ``generic``), their own simulated time ``remote_t_s``
(s), ``lat_deg``, ``lon_deg``, ``age_s`` (wall s since their last state),
``trail_points``, ``color``; ``n_m, e_m, d_m`` and the angles in this scene's NED) and
its ``remote`` object gives the link's state (``status``: waiting, connecting,
connected, off or error; ``endpoints``, ``error``); the ``v`` key and ``?vehicle=K``
(an index into that list, clamped) select them too, for the cameras and the panel.
"""

import argparse
import atexit
import base64
import json
import math
import os
import queue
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
REMOTE_TIMEOUT_S = 5.0
"""A vehicle from another process without a state for this long (wall s) is removed."""
REMOTE_INFO_TIMEOUT_S = 3.0
"""How long the view waits for a vehicle's ``info`` reply (s); then the generic outline."""
REMOTE_RETRY_S = 2.0
"""Wall seconds between two attempts to open the view's Zenoh session."""
REMOTE_COLORS = ("#ff9900", "#00c8ff", "#ff40ff", "#ffe000", "#60ff40", "#9060ff")
"""Colours of the vehicles from other processes, in the order they appear."""
REMOTE_TINT = 0.6
"""Share of the remote colour in a remote vehicle's parts (the rest: the file's)."""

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
"""Per-vehicle snapshot fields (``sitl.physics.dynamics.O_*`` outputs of the same names)."""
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
    """The view's description of a ``sitl.runtime.vehicle_file.Vehicle``: name, outline parts
    (JSON-able) and CG in body axes."""
    from sitl.physics import dynamics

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
    from sitl.physics import environment as E
    from sitl.runtime import scenery_file

    p = sim.env.params
    if names is None:
        lat, lon = math.degrees(p[E.E_LAT0_RAD]), math.degrees(p[E.E_LON0_RAD])
        names = scenery_file.near(lat, lon, SCENERY_RADIUS_M)
    return [str(scenery_file.resolve(n)) for n in names]


class View:
    """The loop output that feeds the view process; see the module's docstring.

    ``View(sim, loop)`` starts the process (``start=False`` to start it later with
    :meth:`start`); ``url`` is the page. Add it to ``loop.outputs``. ``remote``: on the
    loop's first frame, look for the simulator's Zenoh endpoint (a
    ``bridge.zenoh_bridge.ZenohBridge`` among the loop's outputs) and, when there is
    one, have the view process draw the other processes' vehicles (module docstring).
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
        remote=True,
        start=True,
    ):
        from sitl.physics import dynamics as D
        from sitl.physics import environment as E

        self.sim = sim
        self.loop = loop
        self.host, self.port = host, int(port)
        self.rate_hz, self.panel_hz = float(rate_hz), float(panel_hz)
        self.url = None
        self.proc = None
        self.resets = 0
        self._closed = False
        self._remote_scan = bool(remote)
        self.remote_join = None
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
            "remote": bool(remote),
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
        if self._remote_scan and self.proc is not None:
            self._remote_scan = False
            self._tell_remote()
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

    def _tell_remote(self):
        """Once, from the loop's first frame: give the view process what it needs to
        join this simulator's Zenoh network (one ``zenoh {json}`` line on its stdin)."""
        zb = sys.modules.get("bridge.zenoh_bridge")
        bridge = None
        if zb is not None and self.loop is not None:
            for h in [*self.loop.outputs, *self.loop.inputs]:
                if isinstance(h, zb.ZenohBridge) and h.session is not None:
                    bridge = h
                    break
        if bridge is None:
            join = {"off": "this simulator has no Zenoh endpoint (--no-zenoh)"}
        else:
            join = zenoh_join(bridge)
        self.remote_join = {k: v for k, v in join.items() if k != "config"}
        try:
            self.proc.stdin.write("zenoh " + json.dumps(join) + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            pass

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


def reachable_endpoint(endpoint):
    """The endpoint to connect to for a listening ``endpoint`` (``proto/host:port``
    with optional ``?config`` / ``#metadata``): a wildcard host (``0.0.0.0``, ``[::]``)
    becomes loopback; None for port 0 (any free port: its number is not known here)."""
    proto, sep, rest = str(endpoint).partition("/")
    if not sep:
        return None
    cut = min([i for i in (rest.find("?"), rest.find("#")) if i >= 0] or [len(rest)])
    addr, tail = rest[:cut], rest[cut:]
    host, colon, port = addr.rpartition(":")
    if not colon:
        return str(endpoint)  # no port: a unix socket path and the like
    if port == "0":
        return None
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host in ("[::]", "::"):
        host = "[::1]"
    return f"{proto}/{host}:{port}{tail}"


def zenoh_join(bridge):
    """What the view process needs to join the network of ``bridge`` (an open
    ``bridge.zenoh_bridge.ZenohBridge``): ``sim`` and ``vehicles`` (its key chunks: the
    vehicles not to draw twice), ``endpoints`` (its listening endpoints made reachable,
    then its connect endpoints) and ``config`` (its Zenoh configuration as JSON)."""
    conf = bridge.config
    if conf is None:
        from bridge import zenoh_bridge as zb

        conf = zb.make_config()
    try:
        conf = json.loads(str(conf))
    except ValueError:
        conf = {}
    mode = conf.get("mode") or "peer"

    def endpoints(section):
        eps = (conf.get(section) or {}).get("endpoints") or []
        if isinstance(eps, dict):  # per mode: {"router": [...], "peer": [...]}
            eps = eps.get(mode) or []
        return [str(e) for e in eps]

    out = []
    for e in [reachable_endpoint(e) for e in endpoints("listen")] + endpoints("connect"):
        if e and e not in out:
            out.append(e)
    join = {"sim": bridge.name, "vehicles": list(bridge.names), "endpoints": out, "config": conf}
    if not out:
        join["off"] = (
            f"the simulator's Zenoh session (mode {mode}) listens on no known port and "
            "connects nowhere (give --zenoh-listen with a port or --zenoh-connect)"
        )
    return join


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
    g.add_argument(
        "--view-no-remote",
        action="store_true",
        help="do not draw the vehicles of other processes (by default the view joins the "
        "simulator's Zenoh network and draws them; --no-zenoh turns that off too)",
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
    from sitl.runtime.config import ConfigError

    try:
        view = View(
            sim,
            loop,
            scenery=_scenery_arg(args.scenery),
            host=args.view_host,
            port=DEFAULT_PORT if args.view_port is None else args.view_port,
            port_fallback=args.view_port is None,
            rate_hz=args.view_rate,
            remote=not getattr(args, "view_no_remote", False)
            and not getattr(args, "no_zenoh", False),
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
        "snapshot",
        help="write the pilot's view (the seed's renderer, sitl/runtime/render.py) to a PNG",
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


# ================================================================ pose geometry
def _field(row, name):
    return float(row[FIELDS.index(name)])


def c_b2n(row):
    """Body -> NED rotation of a snapshot row."""
    from sitl.runtime.render import dcm_ned_to_body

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
    from sitl.runtime.render import DEFAULT_EYE_B_M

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
    from sitl.runtime.scenery_file import Polygon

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


# ============================================================ remote vehicles
def _py(f):
    """The plain Python function of a ``sitl.physics.jit.kernel`` (no compilation here)."""
    return getattr(f, "py_func", f)


def scene_frame(origin, a_m, f):
    """This scene's frame for :func:`remote_row`: (ECEF of the origin (m), C_e2n at the
    origin (3 x 3), a_m, f); ``origin`` is (lat deg, lon deg, h m above the ellipsoid)."""
    from sitl.physics.environment import geodesy

    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    r0 = np.array(_py(geodesy.geodetic_to_ecef)(lat0, lon0, float(origin[2]), a_m, f))
    c0 = np.array(_py(geodesy.dcm_ecef_to_ned)(lat0, lon0)).reshape(3, 3)
    return r0, c0, float(a_m), float(f)


def _num(msg, name):
    v = msg.get(name)
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {v!r}: not a number") from None


def remote_row(msg, frame):
    """A published ``state`` message (dict; ``bridge.zenoh_bridge.STATE_FIELDS``) as a
    snapshot row (``FIELDS``) in this scene's frame (:func:`scene_frame`).

    Position: ``n, e, d = C_e2n(origin) (r_ecef - r_ecef(origin))`` in m, from
    ``x_ecef_m, y_ecef_m, z_ecef_m`` or, when those are not finite, from ``lat_deg,
    lon_deg, h_msl_m`` on the ellipsoid (a_m, f). Attitude and velocity: the published
    Euler angles (deg) and NED velocity (m/s) are about the NED at the vehicle's own
    latitude and longitude, turned into the origin's NED by ``C_e2n(origin)
    C_e2n(vehicle)^T``. Surfaces, throttle, RPM, air data: as published (NaN / null
    surfaces as 0). Raises ValueError naming the field that is missing or not finite."""
    from sitl.physics import frames
    from sitl.physics.environment import geodesy
    from sitl.runtime.render import dcm_ned_to_body

    r0, c0, a_m, f = frame
    lat, lon, h = _num(msg, "lat_deg"), _num(msg, "lon_deg"), _num(msg, "h_msl_m")
    r = np.array([_num(msg, "x_ecef_m"), _num(msg, "y_ecef_m"), _num(msg, "z_ecef_m")])
    if not np.all(np.isfinite(r)):
        for name, v in (("lat_deg", lat), ("lon_deg", lon), ("h_msl_m", h)):
            if not math.isfinite(v):
                raise ValueError(f"{name} = {msg.get(name)!r}: no finite position")
        r = np.array(_py(geodesy.geodetic_to_ecef)(math.radians(lat), math.radians(lon), h, a_m, f))
    if not (math.isfinite(lat) and math.isfinite(lon)):
        lat_r, lon_r, _h = _py(geodesy.ecef_to_geodetic)(r[0], r[1], r[2], a_m, f)
        lat, lon = math.degrees(lat_r), math.degrees(lon_r)
    ned = c0 @ (r - r0)
    c_v = np.array(_py(geodesy.dcm_ecef_to_ned)(math.radians(lat), math.radians(lon)))
    c_loc = c0 @ c_v.reshape(3, 3).T  # vehicle's NED -> this scene's NED
    att = []
    for name in ("roll_deg", "pitch_deg", "yaw_deg"):
        v = _num(msg, name)
        if not math.isfinite(v):
            raise ValueError(f"{name} = {msg.get(name)!r}: not finite")
        att.append(math.radians(v))
    c_b2n = c_loc @ dcm_ned_to_body(*att).T
    roll, pitch, yaw = _py(frames.dcm_to_euler)(tuple(c_b2n.ravel()))
    vel = np.array([_num(msg, "vn_mps"), _num(msg, "ve_mps"), _num(msg, "vd_mps")])
    vel = c_loc @ np.where(np.isfinite(vel), vel, 0.0)
    row = np.zeros(len(FIELDS))
    for k, name in enumerate(FIELDS):
        row[k] = _num(msg, name)
    for name in ("elevator_deg", "aileron_deg", "rudder_deg", "flap_deg", "throttle", "wow"):
        k = FIELDS.index(name)
        if not math.isfinite(row[k]):
            row[k] = 0.0
    values = {
        "n_m": ned[0],
        "e_m": ned[1],
        "d_m": ned[2],
        "roll_deg": math.degrees(roll),
        "pitch_deg": math.degrees(pitch),
        "yaw_deg": math.degrees(yaw),
        "vn_mps": vel[0],
        "ve_mps": vel[1],
        "vd_mps": vel[2],
    }
    for name, v in values.items():
        row[FIELDS.index(name)] = v
    return row, {"lat_deg": lat, "lon_deg": lon, "remote_t_s": _num(msg, "t_s")}


GENERIC_AIRPLANE = {
    "name": "generic",
    "cg_b_m": [0.0, 0.0, 0.0],
    "parts": [
        {"name": name, "color": "#d8d8d8", "points_m": pts, "moves": None, "hinge_m": None}
        for name, pts in (
            (
                "fuselage",
                [[4.0, 0, 0], [3.0, 0, -0.7], [-4.6, 0, -0.3], [-5.0, 0, 0], [-4.6, 0, 0.2],
                 [3.0, 0, 0.5]],
            ),
            ("wing", [[0.8, -5.5, -0.6], [0.8, 5.5, -0.6], [-0.7, 5.5, -0.6], [-0.7, -5.5, -0.6]]),
            ("stabilizer", [[-3.9, -1.8, 0], [-3.9, 1.8, 0], [-4.9, 1.8, 0], [-4.9, -1.8, 0]]),
            ("fin", [[-3.8, 0, -0.2], [-4.5, 0, -1.9], [-5.0, 0, -1.9], [-5.0, 0, -0.1]]),
        )
    ],
}  # fmt: skip
"""The outline of a vehicle from another process whose vehicle file is not known here:
fuselage, wing, tail, body FRD metres about the CG (a 9 m, 11 m span airplane)."""

_VEHICLE_NAMES = {}


def _shipped_vehicle_names():
    """{display name (the file's ``name``): file stem} of the files in ``vehicles/``."""
    if not _VEHICLE_NAMES:
        import tomllib

        from sitl.runtime import vehicle_file as vl

        for stem in vl.available():
            try:
                with open(vl.VEHICLE_DIR / f"{stem}.toml", "rb") as fh:
                    _VEHICLE_NAMES.setdefault(str(tomllib.load(fh).get("name", "")), stem)
            except (OSError, ValueError):
                continue
    return _VEHICLE_NAMES


def remote_vehicle_file(info):
    """The shipped vehicle file (stem) a vehicle's ``info`` reply names: its
    ``vehicle_file``, else its ``model`` as a file stem or a file's ``name``; None when
    it names none known here."""
    from sitl.runtime import vehicle_file as vl

    if not isinstance(info, dict):
        return None
    known = vl.available()
    for key in ("vehicle_file", "model"):
        v = info.get(key)
        if isinstance(v, str) and v in known:
            return v
    model = info.get("model")
    return _shipped_vehicle_names().get(model) if isinstance(model, str) else None


def tinted(spec, rgb_hex, share=REMOTE_TINT):
    """A copy of a vehicle description with every part's colour moved ``share`` of the
    way to ``rgb_hex`` (#rrggbb)."""
    tint = np.array([int(rgb_hex[i : i + 2], 16) for i in (1, 3, 5)], dtype=float)
    out = dict(spec)
    parts = []
    for p in spec["parts"]:
        rgb = np.array([int(p["color"][i : i + 2], 16) for i in (1, 3, 5)], dtype=float)
        mix = np.clip(np.round((1.0 - share) * rgb + share * tint), 0, 255).astype(int)
        parts.append(dict(p, color="#{:02x}{:02x}{:02x}".format(*mix)))
    out["parts"] = parts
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
    from sitl.runtime.scenery_file import triangulate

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


def vehicle_commands(k, vehicle, base=None, marker=None):
    """Meshcat commands drawing one vehicle's outline parts under /sitl/vehicles/k (or
    the path ``base``); ``marker`` (#rrggbb): also a dot of that colour, 9 px whatever
    the distance, at the reference point."""
    from sitl.runtime.scenery_file import triangulate

    base = f"/sitl/vehicles/{k}" if base is None else base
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
        cmds.append(cmd_object(f"{base}/{p['name']}", mesh_object(pts, triangulate(pts), mat)))
    if not vehicle["parts"]:  # no outline: a marker box of 1 m
        pts = np.array([[1, 0, 0], [-1, 0.7, 0], [-1, -0.7, 0]], dtype=float)
        mat = {"type": "MeshLambertMaterial", "color": 0xE0B020, "side": 2}
        cmds.append(cmd_object(f"{base}/marker", mesh_object(pts, [[0, 1, 2]], mat)))
    if marker is not None:
        rgb = tuple(int(marker[i : i + 2], 16) for i in (1, 3, 5))
        mat = {"type": "PointsMaterial", "color": _hexint(rgb), "size": 9.0}
        mat["sizeAttenuation"] = False
        cmds.append(
            cmd_object(f"{base}/dot", mesh_object([[0.0, 0.0, 0.0]], None, mat, kind="Points"))
        )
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
  <div id="remote"></div>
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
  const who = v.remote ? `${esc(v.name)} (remote, t ${fmt(v.remote_t_s, 1)} s)` : esc(v.name);
  document.getElementById("hud").innerHTML =
    `${who}   <span class="state">${state}</span>  t ${fmt(m.t_s, 1)} s  ` +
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
  const r = m.remote || {};
  let html = r.enabled ? `other processes (Zenoh): ${esc(r.status || "off")}` : "";
  for (const o of m.vehicles) {
    if (o.remote) html += `<br><span style="color:${o.color}">&#9632;</span> ${esc(o.name)}` +
      ` ${esc(o.outline || "")}`;
  }
  document.getElementById("remote").innerHTML = html;
}
function esc(t) {
  return String(t).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;",
    '"': "&quot;" })[c]);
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
  const n = S.hud ? S.hud.vehicles.length : S.vehicles;
  if (e.key === "v" && n) {
    S.vehicle = (Math.min(S.vehicle, n - 1) + 1) % n;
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


def _zenoh_config(join):
    """The view process's ``zenoh.Config``: the simulator's configuration without its
    id, listeners, plugins and admin space, in client mode, connecting to
    ``join["endpoints"]``. Raises ValueError naming the endpoints."""
    import zenoh

    base = dict(join.get("config") or {})
    for key in ("id", "listen", "connect", "mode", "plugins", "plugins_loading", "adminspace"):
        base.pop(key, None)
    eps = list(join.get("endpoints") or [])
    try:
        conf = zenoh.Config.from_json5(json.dumps(base))
    except zenoh.ZError:
        conf = zenoh.Config()
    try:
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", json.dumps(eps))
    except zenoh.ZError as e:
        raise ValueError(f"endpoints {eps}: {e}") from None
    return conf


class RemoteFeed:
    """The view process's Zenoh side: a client session on the simulator's network that
    keeps, for every vehicle of another simulator, its latest ``state`` sample and its
    liveliness changes, and fetches its outline through ``info`` (see the module
    docstring). Zenoh's threads fill it; :meth:`take` (the view's tick) empties it."""

    def __init__(self):
        self.lock = threading.Lock()
        self.latest = {}  # (sim, vehicle) -> (payload bytes, encoding, key, monotonic s)
        self.events = []  # (sim, vehicle, alive)
        self.specs = {}  # (sim, vehicle) -> vehicle description (JSON-able) or None
        self.infos = {}
        self.status = "waiting"  # for the simulator's Zenoh endpoint
        self.error = None
        self.endpoints = []
        self.own_sim = None
        self.received = 0
        self.bad = 0
        self.session = None
        self._decl = []
        self._wanted = queue.Queue()
        self._stop = threading.Event()
        self._vehicle_cache = {}

    def start(self, join):
        """Join the network ``join`` describes (:func:`zenoh_join`), in a thread."""
        if join.get("off"):
            self.status, self.error = "off", join["off"]
            return
        self.own_sim = join.get("sim")
        self.endpoints = list(join.get("endpoints") or [])
        threading.Thread(target=self._run, args=(join,), daemon=True).start()

    def _run(self, join):
        import zenoh

        try:
            conf = _zenoh_config(join)
        except ValueError as e:
            self.status, self.error = "error", str(e)
            return
        self.status = "connecting"
        while not self._stop.is_set():
            try:
                session = zenoh.open(conf)
                break
            except zenoh.ZError as e:
                self.error = f"cannot join the Zenoh network at {self.endpoints}: {e}"
                self._stop.wait(REMOTE_RETRY_S)
        else:
            return
        self.session = session
        self.error = None
        try:
            self._decl.append(session.declare_subscriber("sitl/*/*/state", self._on_state))
            self._decl.append(
                session.liveliness().declare_subscriber(
                    "sitl/*/*/alive", self._on_alive, history=True
                )
            )
        except zenoh.ZError as e:
            self.status, self.error = "error", f"cannot subscribe: {e}"
            return
        self.status = "connected"
        print(f"remote vehicles: Zenoh client connected to {self.endpoints}", flush=True)
        while not self._stop.is_set():
            try:
                key = self._wanted.get(timeout=0.5)
            except queue.Empty:
                continue
            self.specs[key] = self._fetch_spec(key)

    def _key(self, sample):
        parts = str(sample.key_expr).split("/")
        if len(parts) != 4 or parts[0] != "sitl" or parts[1] == self.own_sim:
            return None
        return parts[1], parts[2]

    def _on_state(self, sample):
        k = self._key(sample)
        if k is None:
            return
        item = (sample.payload.to_bytes(), str(sample.encoding), str(sample.key_expr))
        with self.lock:
            self.latest[k] = (*item, time.monotonic())
            self.received += 1

    def _on_alive(self, sample):
        import zenoh

        k = self._key(sample)
        if k is not None:
            with self.lock:
                self.events.append((*k, sample.kind == zenoh.SampleKind.PUT))

    def take(self):
        """({(sim, vehicle): (payload, encoding, key, monotonic s)} new since the last
        call, [(sim, vehicle, alive)] liveliness changes in order)."""
        with self.lock:
            latest, self.latest = self.latest, {}
            events, self.events = self.events, []
        return latest, events

    def spec(self, key):
        """The vehicle description of ``key`` once fetched (None meanwhile: asks)."""
        if key not in self.specs:
            self.specs[key] = None
            self._wanted.put(key)
        return self.specs[key]

    def _fetch_spec(self, key):
        """The outline of a vehicle: its ``info`` reply's vehicle file, else generic."""
        from bridge import zenoh_bridge as zb

        info = None
        try:
            for r in self.session.get(
                f"sitl/{key[0]}/{key[1]}/info", timeout=REMOTE_INFO_TIMEOUT_S
            ):
                if r.ok is not None:
                    info = zb.decode_json_object(r.ok.payload.to_bytes())
                    break
        except Exception as e:  # noqa: BLE001 - no info: the generic outline
            self.error = f"sitl/{key[0]}/{key[1]}/info: {type(e).__name__}: {e}"
        self.infos[key] = info
        stem = remote_vehicle_file(info)
        if stem is None:
            return dict(GENERIC_AIRPLANE, outline="generic", model=(info or {}).get("model"))
        if stem not in self._vehicle_cache:
            from sitl.runtime import vehicle_file as vl

            try:
                self._vehicle_cache[stem] = _vehicle_specs_from(vl.load(stem))
            except Exception as e:  # noqa: BLE001 - a file that does not load here
                self.error = f"vehicle file {stem!r}: {type(e).__name__}: {e}"
                self._vehicle_cache[stem] = dict(GENERIC_AIRPLANE)
        return dict(self._vehicle_cache[stem], outline=stem, model=info.get("model"))

    def stats(self):
        return {
            "status": self.status,
            "endpoints": self.endpoints,
            "own_sim": self.own_sim,
            "received": self.received,
            "bad": self.bad,
            "error": self.error,
        }

    def close(self):
        self._stop.set()
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._decl = []
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                pass


class _Remote:
    """A vehicle from another process as drawn here (see the module docstring)."""

    def __init__(self, key, color):
        self.key = key
        self.sim, self.vehicle = key
        self.name = f"{key[0]}/{key[1]}"
        sim, veh = (re.sub(r"[^A-Za-z0-9_.-]", "_", x) for x in key)
        self.path = f"/sitl/remote/{sim}/{veh}"
        self.trail_path = f"/sitl/remote_trails/{sim}/{veh}"
        self.color = color
        self.spec = None
        self.row = None
        self.extra = {}
        self.recv = -math.inf
        self.trail = []
        self.objects = []  # packed commands that draw it (for browsers that come later)

    def hud(self, now):
        return {
            "remote": True,
            "sim": self.sim,
            "vehicle": self.vehicle,
            "model": self.spec.get("model"),
            "outline": self.spec.get("outline"),
            "color": self.color,
            "age_s": now - self.recv,
            "trail_points": len(self.trail),
            **self.extra,
        }


def _finite_or_none(v):
    return v if isinstance(v, str | bool) or v is None or math.isfinite(v) else None


class Server:
    """The view process: serves the page and pushes frames (see the module docstring)."""

    def __init__(self, spec):
        from sitl.runtime import render, scenery_file

        self.spec = spec
        self.vehicles = spec["vehicles"]
        lat0, lon0, h0 = spec["origin"]
        self.h0 = h0
        self.scenes = [
            scenery_file.load(p).place(lat0, lon0, h0, spec["round_earth"], spec["a_m"], spec["f"])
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
        self.frame_t = -math.inf
        self.frame = scene_frame(spec["origin"], spec["a_m"], spec["f"])
        self.feed = RemoteFeed() if spec.get("remote") else None
        self.remotes = {}  # (sim, vehicle) -> _Remote, drawn or waiting for its outline
        self.remote_list = []  # those drawn, by name (replaced whole: the panel reads it)
        self.gone = set()  # vehicles whose liveliness token went: their late states are ignored

    # ------------------------------------------------------------------ frames
    def tick(self):
        self.counters["ticks"] += 1
        got = self.snapshot.read()
        if got is None:
            return
        header, rows = got
        seq = header[0]
        now = time.monotonic()
        moved = self.update_remote(now)
        if seq == self.last_seq and not (moved and now - self.frame_t >= 0.1):
            return  # nothing new (remote vehicles alone: 10 Hz while the loop is still)
        self.frame_t = now
        self.last_seq = seq
        self.last = (header, rows)
        if int(header[7]) != self.resets:
            self.resets = int(header[7])
            self.trails = [[] for _ in self.vehicles]
            self.trail_sent = -math.inf
        remotes = self.remote_list
        if now - self.trail_t >= TRAIL_EVERY_S:
            self.trail_t = now
            tracks = [(row, tr) for row, tr in zip(rows, self.trails, strict=True)]
            tracks += [(r.row, r.trail) for r in remotes]
            for row, tr in tracks:
                p = [_field(row, "n_m"), _field(row, "e_m"), _field(row, "d_m")]
                if not tr or math.dist(tr[-1], p) > 0.5:
                    tr.append(p)
                    del tr[: max(0, len(tr) - int(TRAIL_S / TRAIL_EVERY_S))]
        common = []
        poses = [
            (f"/sitl/vehicles/{k}", row, v)
            for k, (row, v) in enumerate(zip(rows, self.vehicles, strict=True))
        ]
        poses += [(r.path, r.row, r.spec) for r in remotes]
        for path, row, v in poses:
            T = np.eye(4)
            T[:3, :3] = c_b2n(row)
            T[:3, 3] = reference_point(row, v)
            common.append(self.pack(cmd_transform(path, T)))
            for p in v["parts"]:
                if p["moves"]:
                    common.append(
                        self.pack(cmd_transform(f"{path}/{p['name']}", hinge_transform(p, row)))
                    )
        if now - self.trail_sent >= 1.0:
            self.trail_sent = now
            lines = [(f"/sitl/trails/{k}", tr, 0xFF40C0) for k, tr in enumerate(self.trails)]
            lines += [(r.trail_path, r.trail, int(r.color[1:], 16)) for r in remotes]
            for path, tr, color in lines:
                if len(tr) >= 2:
                    pts = np.repeat(np.array(tr), 2, axis=0)[1:-1]
                    mat = {"type": "LineBasicMaterial", "color": color}
                    common.append(
                        self.pack(
                            cmd_object(path, mesh_object(pts, None, mat, kind="LineSegments"))
                        )
                    )
        frame_msg = json.dumps({"type": "frame", "t_s": float(header[1]), "seq": seq})
        hud = None
        if now - self.hud_t >= 1.0 / HUD_HZ:
            self.hud_t = now
            hud = self.hud_message(header, rows)
        drawn = self.drawn(rows)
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
                for m in self.camera_commands(c, drawn):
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

    def drawn(self, rows):
        """[(row, vehicle description)]: this simulation's vehicles, then the remote
        ones (the order of /state.json, the ``v`` key and ``?vehicle=``)."""
        out = list(zip(rows, self.vehicles, strict=True))
        return out + [(r.row, r.spec) for r in self.remote_list]

    # --------------------------------------------------------- remote vehicles
    def update_remote(self, now):
        """Take the Zenoh feed's news: add, move and remove the vehicles of other
        processes; the commands that add or remove one go to every browser at once
        (never dropped). Returns whether a remote vehicle has a new state."""
        feed = self.feed
        if feed is None:
            return False
        samples, events = feed.take()
        struct = []
        for sim, veh, alive in events:
            k = (sim, veh)
            if alive:
                self.gone.discard(k)
                feed.spec(k)  # fetch its outline now
            else:
                self.gone.add(k)
                struct += self._drop_remote(k)
        moved = False
        from bridge import zenoh_bridge as zb

        for k, (data, enc, key, t) in samples.items():
            if k in self.gone:
                continue  # a late sample of a vehicle whose token went
            try:
                row, extra = remote_row(zb.decode_sample(key, data, enc), self.frame)
            except (zb.BadInput, ValueError, TypeError, KeyError) as e:
                feed.bad += 1
                feed.error = f"{key}: {e}"
                continue
            rec = self.remotes.get(k)
            if rec is None:
                used = {r.color for r in self.remotes.values()}
                free = [c for c in REMOTE_COLORS if c not in used] or list(REMOTE_COLORS)
                rec = self.remotes[k] = _Remote(k, free[0])
            rec.row, rec.extra, rec.recv = row, extra, t
            moved = True
        for k, rec in list(self.remotes.items()):
            if now - rec.recv > REMOTE_TIMEOUT_S:
                struct += self._drop_remote(k)
            elif rec.spec is None:
                spec = feed.spec(k)
                if spec is not None:
                    rec.spec = tinted(spec, rec.color)
                    cmds = vehicle_commands(None, rec.spec, base=rec.path, marker=rec.color)
                    rec.objects = [self.pack(c) for c in cmds]
                    struct += rec.objects
        self.remote_list = sorted(
            (r for r in self.remotes.values() if r.spec is not None), key=lambda r: r.name
        )
        if struct:
            for c in list(self.clients):
                if not c.ready:
                    continue
                try:
                    for m in struct:
                        c.handler.write_message(m, binary=True)
                except Exception:  # noqa: BLE001 - a closed browser: forget it
                    self.clients.discard(c)
        return moved

    def _drop_remote(self, k):
        rec = self.remotes.pop(k, None)
        if rec is None:
            return []
        return [
            self.pack({"type": "delete", "path": rec.path}),
            self.pack({"type": "delete", "path": rec.trail_path}),
        ]

    def remote_objects(self):
        """Packed commands drawing the remote vehicles now shown (for a new browser)."""
        return [m for r in self.remote_list for m in r.objects]

    def hud_message(self, header, rows):
        from sitl.runtime.scenery_file import ground_height_m

        now = time.monotonic()
        vs = []
        remotes = self.remote_list
        items = [(row, v, None) for row, v in zip(rows, self.vehicles, strict=True)]
        items += [(r.row, r.spec, r) for r in remotes]
        for row, v, rec in items:
            d = {f: _field(row, f) for f in FIELDS}
            d["name"] = v["name"] if rec is None else rec.name
            g = ground_height_m(self.scenes, d["n_m"], d["e_m"], self.ground_h_m)
            d["agl_m"] = d["h_msl_m"] - g
            if rec is None:
                d["remote"] = False
            else:
                d.update(rec.hud(now))
                d = {k: _finite_or_none(x) for k, x in d.items()}
            vs.append(d)
        speed = float(header[4])
        remote = {"enabled": bool(self.spec.get("remote"))}
        if self.feed is not None:
            remote.update(self.feed.stats(), vehicles=len(remotes))
        return json.dumps(
            {
                "type": "hud",
                "t_s": float(header[1]),
                "paused": bool(header[2]),
                "lockstep": bool(header[3]),
                "speedup": speed if math.isfinite(speed) else 1e12,
                "scenario": self.spec.get("scenario", ""),
                "vehicles": vs,
                "remote": remote,
            }
        )

    def camera_commands(self, c, drawn):
        if c.camera == "free" or not len(drawn):
            return []
        k = min(max(c.vehicle, 0), len(drawn) - 1)
        row, v = drawn[k]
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
        drawn = self.drawn(rows)
        k = min(self.panel_vehicle, len(drawn) - 1)
        if k < 0:
            return
        eye, c_n2e = pilot_eye(*drawn[k])
        extra = []
        for j, (row, v) in enumerate(drawn):
            if j != k:
                extra += _vehicle_world_polygons(row, v, f"v{j}")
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
                for m in server.static + server.remote_objects():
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
                if isinstance(v, int) and 0 <= v < 10000:  # clamped when used: remote
                    self.client.vehicle = v  # vehicles come and go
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
                    while line := sys.stdin.readline():
                        if line.startswith("zenoh ") and self.feed is not None:
                            try:
                                self.feed.start(json.loads(line[6:]))
                            except (ValueError, AttributeError) as e:
                                self.feed.status, self.feed.error = "error", f"join: {e}"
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
            if self.feed is not None:
                self.feed.close()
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
    """Entry point of the view process. It ends when the simulation closes its stdin, so
    a Ctrl-C in the terminal (SIGINT to the whole process group) is the simulation's to
    act on, not the view's."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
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
