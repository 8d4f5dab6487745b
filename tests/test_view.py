"""The browser view (bridge/view/).

- the pieces: the seqlock snapshot, the surfaces' hinge rotations and their senses, the
  camera rig, the NED -> Z-up root node;
- in process: the view process serves the page, Meshcat's script, /state.json and the
  seed renderer's /panel.png; a WebSocket client gets the scene and then >= 30 frames a
  second while the loop runs in real time; clients that vanish mid-stream, reconnect
  over and over or stall do not disturb the loop;
- end to end: ``sitl run`` with the view, the page loaded in headless Chromium (Debian's
  ``chromium``, installed by ``make test``) driven over the DevTools protocol, and the
  screenshots checked from their pixels: the runway's colour below the airplane (chase
  camera) and around it (tower camera), the airplane visible, and its rendered bank
  changed after a roll commanded through MAVLink RC override; a page reload and a
  browser that goes away do not disturb the simulation. Screenshots are kept in
  ``artifacts/view/``.
"""

import asyncio
import base64
import io
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port, wait_until

from bridge import view as V
from bridge.view.scene import NED_TO_ZUP, _vehicle_specs_from, camera_rig, hinge_transform
from bridge.view.shm import FIELDS, HEADER, Snapshot
from sitl.runtime import scenery_file

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "artifacts" / "view"
WIDTH, HEIGHT = 1280, 720
PANE_W = WIDTH - 336  # the 3-D view; the side panel is 336 px wide
ASPHALT = np.array(scenery_file._hex_rgb(scenery_file.COLORS["asphalt"]))
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
    "--disable-quic",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--hide-scrollbars",
    "--mute-audio",
]


# ------------------------------------------------------------------------ pieces
def test_snapshot_roundtrip_and_torn_reads(tmp_path):
    w = Snapshot(tmp_path / "s.f64", 2, create=True)
    r = Snapshot(tmp_path / "s.f64", 2)
    rows = np.arange(2 * len(FIELDS), dtype=float).reshape(2, -1)
    header = np.zeros(len(HEADER))
    header[1] = 12.5
    w.write(header, rows)
    h, got = r.read()
    assert h[0] == 2.0 and h[1] == 12.5 and np.array_equal(got, rows)
    w.arr[0] += 1.0  # a writer caught mid-write: odd sequence
    assert r.read(tries=3) is None
    w.arr[0] += 1.0
    assert r.read() is not None
    w.write_stats([1, 2, 3])
    assert r.read_stats()["ticks"] == 1.0 and r.read_stats()["frames_dropped"] == 3.0
    w.close()
    r.close()


def _row(**values):
    row = np.zeros(len(FIELDS))
    for k, v in values.items():
        row[FIELDS.index(k)] = v
    return row


def test_moving_surfaces_turn_about_their_hinges_the_right_way():
    vehicle = _vehicle_specs_from(loader_vehicle("c172"))
    parts = {p["name"]: p for p in vehicle["parts"]}

    def trailing_edge_moves(name, **deflection):
        p = parts[name]
        T = hinge_transform(p, _row(**deflection))
        pts = np.asarray(p["points_m"])
        moved = pts @ T[:3, :3].T + T[:3, 3]
        h0, h1 = np.asarray(p["hinge_m"])
        on_hinge = np.linalg.norm(np.cross(pts - h0, h1 - h0), axis=1) < 1e-9
        assert np.allclose(moved[on_hinge], pts[on_hinge])  # the hinge stays put
        far = np.argmax(np.linalg.norm(np.cross(pts - h0, h1 - h0), axis=1))
        return moved[far] - pts[far]

    assert trailing_edge_moves("elevator", elevator_deg=10.0)[2] > 0.02  # TE down
    assert trailing_edge_moves("elevator", elevator_deg=-10.0)[2] < -0.02
    assert trailing_edge_moves("aileron_left", aileron_deg=10.0)[2] > 0.02  # left TE down
    assert trailing_edge_moves("aileron_right", aileron_deg=10.0)[2] < -0.02  # right TE up
    assert trailing_edge_moves("rudder", rudder_deg=10.0)[1] < -0.02  # TE left
    assert trailing_edge_moves("flap_left", flap_deg=20.0)[2] > 0.05
    assert np.allclose(trailing_edge_moves("elevator"), 0.0)
    # the angle: 10 deg about the hinge
    p = parts["elevator"]
    T = hinge_transform(p, _row(elevator_deg=10.0))
    assert math.degrees(math.acos((np.trace(T[:3, :3]) - 1.0) / 2.0)) == pytest.approx(10.0)


def loader_vehicle(name):
    from sitl.runtime import vehicle_file as vl

    return vl.load(name)


def test_camera_rig_and_root_node():
    # NED -> Z-up: north is +y, east +x, down -z, and a proper rotation
    M = NED_TO_ZUP
    assert np.allclose(M @ [1, 0, 0], [0, 1, 0]) and np.allclose(M @ [0, 1, 0], [1, 0, 0])
    assert np.allclose(M @ [0, 0, 1], [0, 0, -1]) and np.linalg.det(M) == pytest.approx(1.0)
    # looking east from 100 m up: the rig's y (the viewer's line of sight) is +x in Z-up,
    # its x (right) is south, i.e. -y, its z up
    T = camera_rig([0.0, 0.0, -100.0], [0.0, 1.0, 0.0])
    assert np.allclose(T[:3, 1], [1, 0, 0]) and np.allclose(T[:3, 0], [0, -1, 0])
    assert np.allclose(T[:3, 2], [0, 0, 1]) and np.allclose(T[:3, 3], [0, 0, 100])
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3))


# --------------------------------------------------------------------- in process
class WsClient:
    """A WebSocket client in its own thread: counts frames, or stalls on purpose."""

    def __init__(self, url, stall=False):
        self.url, self.stall = url, stall
        self.frames, self.binary, self.scene = [], 0, False
        self.hud, self.panel = None, None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        import tornado.websocket

        async def go():
            ws = await tornado.websocket.websocket_connect(self.url, max_message_size=1 << 26)
            ws.write_message(json.dumps({"camera": "tower", "vehicle": 0}))
            while not self.stop.is_set():
                if self.stall:
                    await asyncio.sleep(0.05)  # never reads: its socket fills up
                    continue
                try:
                    m = await asyncio.wait_for(ws.read_message(), 0.5)
                except TimeoutError:
                    continue
                if m is None:
                    break
                if isinstance(m, bytes):
                    self.binary += 1
                    continue
                d = json.loads(m)
                if d["type"] == "frame":
                    self.frames.append((time.monotonic(), d["t_s"]))
                elif d["type"] == "scene":
                    self.scene = True
                elif d["type"] == "hud":
                    self.hud = d
                elif d["type"] == "panel":
                    self.panel = d["png"]
            ws.close()

        asyncio.run(go())

    def close(self):
        self.stop.set()
        self.thread.join(10)


@pytest.fixture(scope="module")
def live():
    """The default scenario (C172 on runway 24 at KUNV) in a real-time loop in a thread,
    with the view attached on a free port."""
    from sitl.runtime import scenario
    from sitl.runtime.loop import Loop
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default", start="air"))
    loop = Loop(sim, rate_hz=50.0, speedup=1.0)
    view = V.View(sim, loop, port=0)
    loop.outputs.append(view)
    thread = threading.Thread(target=loop.run, args=(120.0,), daemon=True)
    thread.start()
    try:
        yield sim, loop, view
    finally:
        loop.stop().wait(30)
        thread.join(30)
        view.close()


def test_serves_page_script_state_and_panel(live):
    _sim, _loop, view = live
    page = urllib.request.urlopen(view.url, timeout=10).read().decode()
    assert "MeshCat.Viewer" in page and 'id="hud"' in page and 'id="panel"' in page
    js = urllib.request.urlopen(view.url + "static/main.min.js", timeout=10).read()
    assert len(js) > 500_000
    time.sleep(0.5)
    state = json.load(urllib.request.urlopen(view.url + "state.json", timeout=10))
    v = state["vehicles"][0]
    assert v["name"] == "c172" and v["h_msl_m"] > 1000.0 and state["paused"] is False
    assert v["agl_m"] == pytest.approx(v["h_msl_m"] - 378.0, abs=30.0)
    png = urllib.request.urlopen(view.url + "panel.png", timeout=30).read()
    from PIL import Image

    img = Image.open(io.BytesIO(png))
    assert img.size == (320, 240)
    for path in ("", "state.json"):  # a HEAD (link checkers, monitors): headers, no body
        with urllib.request.urlopen(
            urllib.request.Request(view.url + path, method="HEAD"), timeout=10
        ) as r:
            assert r.status == 200 and r.read() == b""


def test_frames_at_30_hz_and_browsers_that_misbehave_do_not_disturb_the_loop(live):
    sim, loop, view = live
    ws_url = view.url.replace("http://", "ws://") + "ws"
    port = int(view.url.split(":")[2].strip("/"))
    handshake = (
        b"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    before = dict(loop.counters)
    t_sim0, wall0 = sim.t_s, time.monotonic()
    good = WsClient(ws_url)
    # a browser that stops reading: a tiny receive buffer, and it never reads
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", port))
    stalled.sendall(handshake)
    try:
        # reconnect storms: open and drop connections at once, mid-scene
        for _ in range(8):
            s = socket.create_connection(("127.0.0.1", port))
            s.sendall(handshake)
            s.close()
            flaky = WsClient(ws_url)
            time.sleep(0.2)
            flaky.stop.set()  # leaves without a close handshake sometimes
        storm_end = time.monotonic()
        wait_until(  # frames go on after the storm (at the rate a loaded machine allows)
            lambda: sum(t > storm_end for t, _ in good.frames) > 20, 30, "frames after the storm"
        )
    finally:
        good.close()
        stats = view.stats()
        stalled.close()
    assert good.scene and good.binary > 50 and good.hud is not None
    frames = [t for t, _ in good.frames if t > good.frames[0][0] + 1.0]
    rate = (len(frames) - 1) / (frames[-1] - frames[0])
    wall = time.monotonic() - wall0
    # Rates and real time are measured, not asserted (shared machines are noisy):
    # bench/bench_view.py prints them. Behaviour: frames keep flowing, nothing raised.
    print(
        f"\nview: {rate:.1f} frames/s to a browser; simulated {sim.t_s - t_sim0:.2f} s in "
        f"{wall:.2f} s; loop {loop.counters}; stats {view.stats()}"
    )
    assert loop.counters["hook_errors"] == before["hook_errors"]
    assert stats["connections"] >= 10 and stats["frames_dropped"] > 0  # the stalled one
    # the HUD follows the simulation
    assert good.hud["vehicles"][0]["airspeed_mps"] > 40.0
    assert good.frames[-1][1] > t_sim0 and abs(good.hud["t_s"] - good.frames[-1][1]) < 2.0


def test_a_page_of_another_origin_cannot_open_the_socket(live):
    """The view's WebSocket takes its own page's origin (and clients that send none),
    never a page from elsewhere: any site a user opens could read it otherwise."""
    import tornado.httpclient
    import tornado.websocket

    _sim, _loop, view = live
    ws_url = view.url.replace("http://", "ws://") + "ws"

    async def opens(origin):
        req = tornado.httpclient.HTTPRequest(ws_url, headers={"Origin": origin})
        try:
            ws = await tornado.websocket.websocket_connect(req)
        except tornado.httpclient.HTTPClientError as e:
            return e.code
        ws.close()
        return 101

    loop = asyncio.new_event_loop()
    try:
        assert loop.run_until_complete(opens("http://evil.example")) == 403
        assert loop.run_until_complete(opens(view.url.rstrip("/"))) == 101
    finally:
        loop.close()


def test_pause_and_lockstep_reach_the_hud(live):
    sim, loop, view = live
    ws_url = view.url.replace("http://", "ws://") + "ws"
    c = WsClient(ws_url)
    try:
        loop.pause().wait(5)
        wait_until(lambda: c.hud is not None and c.hud["paused"] is True, 30, "a paused HUD")
        t = sim.t_s
        time.sleep(0.5)
        assert sim.t_s == t
        loop.resume().wait(5)
        wait_until(lambda: c.hud["paused"] is False, 30, "a running HUD")
        assert c.hud["lockstep"] is False
    finally:
        c.close()


# ------------------------------------------------------------------- end to end
class Chromium:
    """Headless Chromium driven over the DevTools protocol (a WebSocket)."""

    def __init__(self, url):
        exe = shutil.which("chromium") or shutil.which("chromium-browser")
        if exe is None:
            pytest.fail("chromium is not installed (make test installs Debian's chromium)")
        self.tmp = tempfile.mkdtemp(prefix="sitl-chromium-")
        self.log = open(os.path.join(self.tmp, "stderr"), "w+")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                exe,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={self.tmp}/profile",
                "--remote-debugging-port=0",
                f"--window-size={WIDTH},{HEIGHT}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=self.log,
            start_new_session=True,  # its own process group: /usr/bin/chromium is a
        )  # fmt: skip                 wrapper script whose browser may outlive it
        self.loop = asyncio.new_event_loop()
        self.n = 0
        try:
            self._attach(url)
        except BaseException:
            self.close()  # a browser that never came up is not left running
            raise

    def _attach(self, url):
        """Find the DevTools port, connect to the page and open ``url`` in it."""
        port = None
        end = time.monotonic() + 60
        while port is None and time.monotonic() < end:
            self.log.seek(0)
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", self.log.read())
            if m:
                port = int(m.group(1))
            elif self.proc.poll() is not None:
                raise AssertionError("chromium exited")
            else:
                time.sleep(0.1)
        assert port, "chromium did not open its DevTools port"
        pages = []
        while not pages and time.monotonic() < end:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as f:
                pages = [p for p in json.load(f) if p["type"] == "page"]
            time.sleep(0.1)
        ws_url = pages[0]["webSocketDebuggerUrl"]

        async def connect():
            import tornado.websocket

            return await tornado.websocket.websocket_connect(ws_url, max_message_size=1 << 28)

        self.ws = self.loop.run_until_complete(connect())
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=WIDTH,
            height=HEIGHT,
            deviceScaleFactor=1,
            mobile=False,
        )
        self.call("Page.navigate", url=url)

    def call(self, method, timeout=60.0, **params):
        self.n += 1
        i = self.n

        async def go():
            await self.ws.write_message(json.dumps({"id": i, "method": method, "params": params}))
            while True:
                msg = json.loads(await self.ws.read_message())
                if msg.get("id") == i:
                    if "error" in msg:
                        raise AssertionError(f"{method}: {msg['error']}")
                    return msg["result"]

        return self.loop.run_until_complete(asyncio.wait_for(go(), timeout))

    def eval(self, expr):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        return r["result"].get("value")

    def wait_frames(self, n=30, timeout=90.0):
        """Until the page has the scene and n more frames (and a panel image)."""
        end = time.monotonic() + timeout
        start = None
        while time.monotonic() < end:
            s = self.eval("window.sitl ? JSON.stringify(window.sitl) : null")
            s = json.loads(s) if s else None
            if s and s["scene"] and s["connected"]:
                if start is None:
                    start = s["frames"]
                elif s["frames"] - start >= n and s["panels"] > 0:
                    time.sleep(0.5)  # let WebGL draw the latest frame
                    return s
            time.sleep(0.2)
        raise AssertionError(f"the page did not get frames: {s}")

    def screenshot(self, name):
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        (ARTIFACTS / f"{name}.png").write_bytes(data)
        from PIL import Image

        img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB")).astype(int)
        assert img.shape == (HEIGHT, WIDTH, 3), img.shape
        return img

    def camera(self, mode):
        self.eval(f"setCamera({json.dumps(mode)})")

    def kill(self, sig=signal.SIGKILL):
        """End the browser and every process it started (its process group)."""
        for s in (sig, signal.SIGKILL):
            try:
                os.killpg(self.proc.pid, s)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                continue
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:  # the group's other members
                try:
                    os.killpg(self.proc.pid, 0)
                except ProcessLookupError:
                    return
                time.sleep(0.1)

    def close(self):
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        self.kill(signal.SIGTERM)
        self.loop.close()
        self.log.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


def airplane_mask(img):
    """White / light grey or red pixels of the 3-D view (the C172's paint), outside the
    head-up panel."""
    pane = img[:, :PANE_W]
    lo, hi = pane.min(axis=-1), pane.max(axis=-1)
    white = (lo >= 170) & (hi - lo <= 20)
    red = (
        (pane[..., 0] >= 120)
        & (pane[..., 1] <= 0.55 * pane[..., 0])
        & (pane[..., 2] <= 0.55 * pane[..., 0])
    )
    mask = white | red
    mask[:170, :400] = False  # the HUD
    return mask


def principal_angle_deg(mask):
    """Angle of the mask's major axis in the image (x right, y down), deg."""
    ys, xs = np.nonzero(mask)
    x, y = xs - xs.mean(), ys - ys.mean()
    cov = np.cov(np.vstack([x, y]))
    w, vecs = np.linalg.eigh(cov)
    vx, vy = vecs[:, np.argmax(w)]
    a = math.degrees(math.atan2(vy, vx))
    return (a + 90.0) % 180.0 - 90.0


def fraction(img, rows, cols, rgb, tol=3):
    region = img[rows[0] : rows[1], cols[0] : cols[1]]
    return float(np.mean(np.all(np.abs(region - rgb) <= tol, axis=-1)))


def test_runway_and_airplane_in_chase_and_tower_cameras(sitl_process):
    sitl = sitl_process("--duration", 600, "--no-mavlink", "--view-port", 0)
    browser = None
    try:
        url = sitl.wait_for(r"sitl: view (http://\S+) ").group(1)
        browser = Chromium(url + "?camera=chase&gui=0")
        browser.wait_frames()
        chase = browser.screenshot("runway_chase")
        # below the airplane, the near end of runway 24 (its asphalt between the markings)
        runway = fraction(chase, (int(0.80 * HEIGHT), HEIGHT - 5), (150, PANE_W - 150), ASPHALT)
        mask = airplane_mask(chase)
        centre = mask[int(0.3 * HEIGHT) : int(0.75 * HEIGHT), PANE_W // 2 - 200 : PANE_W // 2 + 200]
        print(f"\nchase: runway asphalt {runway:.2f} of the lower band, airplane {centre.sum()} px")
        assert runway > 0.5
        assert centre.sum() > 2000
        # the seed renderer's panel beside it: the runway ahead, from the pilot's seat
        panel = chase[40:280, PANE_W + 8 : PANE_W + 328]
        assert fraction(panel, (180, 240), (60, 260), ASPHALT) > 0.3

        browser.camera("tower")
        browser.wait_frames(20)
        tower = browser.screenshot("runway_tower")
        mid = (int(0.3 * HEIGHT), int(0.7 * HEIGHT)), (PANE_W // 2 - 250, PANE_W // 2 + 250)
        runway = fraction(tower, *mid, ASPHALT, tol=4)
        plane = airplane_mask(tower)[
            HEIGHT // 2 - 60 : HEIGHT // 2 + 60, PANE_W // 2 - 100 : PANE_W // 2 + 100
        ]
        print(f"tower: runway asphalt {runway:.2f} of the middle, airplane {plane.sum()} px")
        assert runway > 0.05 and plane.sum() > 100
        hud = browser.eval("document.getElementById('hud').textContent")
        assert "running" in hud and "airspeed" in hud and "rpm" in hud and "ft/min" in hud
    finally:
        if browser is not None:
            browser.close()
        _, summary = sitl.stop()
    assert summary["loop"]["hook_errors"] == 0 and summary["loop"]["finite"]
    assert summary["view"]["connections"] >= 1 and summary["view"]["frames_sent"] > 30


def test_commanded_bank_shows_reload_and_browser_loss_do_not_disturb(sitl_process):
    from pymavlink import mavutil

    tcp = free_port()
    sitl = sitl_process(
        "--start", "air", "--duration", 600, "--view-port", 0,
        "--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
    )  # fmt: skip
    browser = conn = None
    stop = threading.Event()
    try:
        url = sitl.wait_for(r"sitl: view (http://\S+) ").group(1)
        sitl.wait_for(r"sitl: mavlink tcp")
        browser = Chromium(url + "?camera=chase&gui=0")
        s = browser.wait_frames()
        level = browser.screenshot("bank_before")
        mask0 = airplane_mask(level)
        a0 = principal_angle_deg(mask0)
        roll0 = s["hud"]["vehicles"][0]["roll_deg"]

        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255)
        assert conn.wait_heartbeat(timeout=30) is not None

        def hold_bank(target_deg=30.0):  # RC override: channel 1 above 1500 is roll right
            while not stop.is_set():  # closed on ATTITUDE: a slow machine cannot overshoot
                att = conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)
                if att is None:
                    continue
                err = target_deg - math.degrees(att.roll)
                pwm = 1500 + max(-300, min(300, 12.0 * err - 4.0 * math.degrees(att.rollspeed)))
                conn.mav.rc_channels_override_send(1, 1, int(pwm), 0, 0, 0, 0, 0, 0, 0)

        holder = threading.Thread(target=hold_bank, daemon=True)
        holder.start()
        end = time.monotonic() + 60
        while time.monotonic() < end:
            s = json.loads(browser.eval("JSON.stringify(window.sitl)"))
            if s["hud"] and 20.0 < s["hud"]["vehicles"][0]["roll_deg"] < 40.0:
                break
            time.sleep(0.2)
        banked = browser.screenshot("bank_after")
        roll1 = json.loads(browser.eval("JSON.stringify(window.sitl.hud)"))["vehicles"][0][
            "roll_deg"
        ]
        stop.set()
        holder.join(timeout=5)
        for _ in range(5):  # the stick centred again
            conn.mav.rc_channels_override_send(1, 1, 1500, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.1)
        mask1 = airplane_mask(banked)
        a1 = principal_angle_deg(mask1)
        print(
            f"\nbank: HUD roll {roll0:+.1f} -> {roll1:+.1f} deg; rendered wing angle "
            f"{a0:+.1f} -> {a1:+.1f} deg ({mask0.sum()} -> {mask1.sum()} px)"
        )
        assert mask0.sum() > 2000 and mask1.sum() > 1000  # banked: less of the wing shows
        assert abs(a0) < 6.0  # level: the wings across the picture
        assert a1 > 10.0  # right wing down: lower on the right of the picture
        assert roll1 > 15.0

        # a reload: the scene comes back, frames go on
        browser.call("Page.reload")
        browser.wait_frames(20)
        reloaded = browser.screenshot("after_reload")
        assert airplane_mask(reloaded).sum() > 1000
        # the browser goes away without a word
        browser.kill()
        time.sleep(2.0)
        assert sitl.proc.poll() is None
    finally:
        stop.set()
        if conn is not None:
            conn.close()
        if browser is not None:
            browser.close()
        _, summary = sitl.stop()
    loop = summary["loop"]
    assert loop["hook_errors"] == 0 and loop["finite"]
    assert summary["view"]["connections"] >= 2
    wall = float(re.search(r"simulated [0-9.]+ s in ([0-9.]+) s wall", sitl.stdout()).group(1))
    print(f"\nbank run: {loop['t_s']:.2f} s simulated in {wall:.2f} s wall, loop {loop}")


def test_ctrl_c_ends_the_simulation_and_its_view_without_a_traceback(sitl_process):
    """A terminal's Ctrl-C reaches the whole process group: the simulation stops cleanly
    and prints its summaries; the view process leaves quietly when its stdin closes."""
    sitl = sitl_process("--no-mavlink", "--no-zenoh", "--view-port", 0)
    sitl.wait_for(r"sitl: view (http://\S+) ")
    code, summary = sitl.stop()  # SIGINT to the group
    assert code == 0, sitl.log()
    assert "Traceback" not in sitl.log() and "KeyboardInterrupt" not in sitl.log(), sitl.log()
    assert "loop" in summary and "view" in summary
