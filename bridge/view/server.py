"""The view process (``python -m bridge.view --serve SPEC``, started by
``bridge.view.View``): a Tornado server of the page, Meshcat's script, ``/state.json``,
``/panel.png`` and the WebSocket that pushes each browser its frames (see the package
docstring)."""

import argparse
import json
import math
import os
import shutil
import signal
import socket
import sys
import threading
import time

import numpy as np

from bridge.view import PORT_TRIES, ViewError
from bridge.view.remote import (
    REMOTE_COLORS,
    REMOTE_TIMEOUT_S,
    RemoteFeed,
    _Remote,
    remote_row,
    tinted,
)
from bridge.view.scene import (
    NED_TO_ZUP,
    _homogeneous,
    _png_data_url,
    _span,
    _vehicle_world_polygons,
    c_b2n,
    camera_rig,
    cmd_object,
    cmd_property,
    cmd_transform,
    hinge_transform,
    mesh_object,
    pilot_eye,
    reference_point,
    scene_frame,
    scenery_commands,
    vehicle_commands,
)
from bridge.view.shm import FIELDS, STATS, Snapshot, _field

HUD_HZ = 10.0
TRAIL_S = 120.0
TRAIL_EVERY_S = 0.5
SEND_BUFFER = 64 * 1024
"""Kernel send buffer per browser, bytes: about a second of frames."""
STALLED_S = 15.0
"""A browser whose frames have not drained for this long is disconnected."""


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
        self.panel = None  # the newest panel message not yet sent (the browser was behind)


def _finite_or_none(v):
    return v if isinstance(v, str | bool) or v is None or math.isfinite(v) else None


class Server:
    """The view process: serves the page and pushes frames (see the package docstring)."""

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
        self.remote_reset = [
            self.pack({"type": "delete", "path": p})
            for p in ("/sitl/remote", "/sitl/remote_trails")
        ]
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
            if c.pending is not None and not c.pending.done():
                self.counters["frames_dropped"] += 1
                if now - c.pending_since > STALLED_S:  # gone quiet for good: hang up
                    self.clients.discard(c)
                    c.handler.close()
                continue
            try:
                if c.panel is not None:  # held back while the browser was behind
                    c.handler.write_message(c.panel)
                    c.panel = None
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
            if c.pending is not None and not c.pending.done():
                c.panel = msg  # a browser that is behind gets the newest panel next
                continue
            try:
                c.pending = c.handler.write_message(msg)
            except Exception:  # noqa: BLE001
                self.clients.discard(c)

    # ------------------------------------------------------------------- server
    def make_app(self):
        import tornado.web
        import tornado.websocket
        from tornado.websocket import WebSocketClosedError

        server = self

        class Page(tornado.web.RequestHandler):
            def get(self):
                self.set_header("Cache-Control", "no-store")
                self.write(PAGE)

            head = get  # tornado sends a HEAD's headers without the body

        class State(tornado.web.RequestHandler):
            def get(self):
                self.set_header("Content-Type", "application/json")
                if server.last is None:
                    self.write("{}")
                else:
                    self.write(server.hud_message(*server.last))

            head = get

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
                server.counters["connections"] += 1
                try:
                    # a page that reconnects keeps its scene: remote vehicles that left
                    # meanwhile go before those shown now are drawn again
                    for m in server.static + server.remote_reset + server.remote_objects():
                        self.write_message(m, binary=True)
                    scene = {"type": "scene", "vehicles": len(server.vehicles)}
                    self.write_message(json.dumps(scene))
                except WebSocketClosedError:
                    return  # gone while its scene was written: never a client
                server.clients.add(self.client)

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

            # tornado's check_origin: a browser's page from another origin is refused
            # (403), so no web page a user opens can read the view's socket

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
        """Render the panel at once (for /panel.png before the panel thread has); a
        failure is printed, as the panel thread prints its own."""
        try:
            self.render_panel()
        except Exception as e:  # noqa: BLE001 - the page is still served
            print(f"panel: {type(e).__name__}: {e}", flush=True)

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


def serve(spec_path):
    """Entry point of the view process. It ends when the simulation closes its stdin, so
    a Ctrl-C in the terminal (SIGINT to the whole process group) is the simulation's to
    act on, not the view's. A simulation that was killed cannot remove the shared
    folder of the spec and snapshot: then the view does, as it ends."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    with open(spec_path) as f:
        spec = json.load(f)
    try:
        server = Server(spec)
    except Exception as e:  # noqa: BLE001 - tell the parent why, in one line
        print(f"error {type(e).__name__}: {e}".replace("\n", " "), flush=True)
        return 2
    try:
        return server.run()
    finally:
        folder = os.path.dirname(os.path.abspath(spec_path))
        if os.getppid() != parent and os.path.basename(folder).startswith("sitl-view-"):
            shutil.rmtree(folder, ignore_errors=True)  # orphaned: the simulation is gone


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bridge.view", description="the view process")
    p.add_argument("--serve", metavar="SPEC", required=True, help="spec file written by View")
    args = p.parse_args(argv)
    return serve(args.serve)
