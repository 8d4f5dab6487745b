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
rudder left). ``/sitl/trails/<k>``: the last ``server.TRAIL_S`` seconds of positions.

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

Modules
-------
This package's ``__init__`` is the simulation side: :class:`View` (the loop output),
the options of ``sitl run`` (:func:`add_arguments`, :func:`attach`) and their defaults.
Below it, importing nothing of it: ``shm`` (the shared memory file both processes use:
``Snapshot`` and its row layout ``FIELDS``), ``scene`` (the vehicles' and scenery's
descriptions, pose geometry, the Meshcat commands) and ``remote`` (the vehicles of other
processes over Zenoh). Above it: ``server`` (the view process; ``python -m bridge.view``
runs its ``main``) and ``snapshot`` (the ``sitl snapshot`` command).
"""

import argparse
import atexit
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bridge.view.remote import zenoh_join
from bridge.view.scene import SCENERY_RADIUS_M, _vehicle_specs, scenery_for
from bridge.view.shm import FIELDS, HEADER, HEADER_LEN, Snapshot
from sitl.runtime.loop import SEV_WARNING

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7000
PORT_TRIES = 20
"""Without --view-port, the first free port of 7000..7019 (as Meshcat's own server)."""
VIEW_RATE_HZ = 60.0
PANEL_HZ = 4.0
READY_TIMEOUT_S = 60.0


class ViewError(RuntimeError):
    """The view could not start (port taken, scenery broken, ...)."""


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
        self.ended = None
        """The view process's exit status once it has ended while the simulation runs."""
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
        root = str(Path(__file__).resolve().parents[2])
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
        if self.proc is not None and self.ended is None and self.proc.poll() is not None:
            self._process_ended(self.proc.returncode)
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

    def _process_ended(self, rc):
        """Say once that the view process is gone (killed, or crashed) while the
        simulation, which needs nothing from it, goes on."""
        self.ended = rc
        how = f"signal {-rc}" if rc < 0 else f"exit status {rc}"
        text = f"view: the view process ended ({how}): no browser view; the simulation goes on"
        if self.loop is not None:
            self.loop.report(text, SEV_WARNING)
        else:
            print(f"sitl: {text}", file=sys.stderr, flush=True)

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


def _rate_hz(text):
    """A --view-rate: a finite rate > 0 (Hz)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a rate in Hz, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite rate > 0 Hz, got {text!r}")
    return value


def add_arguments(parser):
    """The view's options of ``sitl run``."""
    g = parser.add_argument_group("browser view (bridge/view/)")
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
        type=_rate_hz,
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
