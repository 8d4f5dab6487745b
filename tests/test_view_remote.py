"""The browser view draws the vehicles of other processes (bridge/view/, issue 7).

- pieces: the listening endpoint the view connects to, the published state turned into
  this scene's NED (a vehicle of the same origin lands on its own n, e, d), the outline
  named by ``info``, the option that turns it off;
- end to end, two real ``sitl run`` processes on loopback: A (the default scenario, its
  C172 parked on runway 24, with its view and a Zenoh endpoint on a free port) and B (no
  view, no MAVLink, two C172s in the air about an origin 0.005 deg north of A's, its
  Zenoh session connecting to A's). A's ``/state.json`` lists B's two vehicles where B
  says they are (B's ECEF in A's NED, within a metre), the headless Chromium page of A
  has their Meshcat nodes at those positions and draws them (the 3-D pane's pixels
  change around their projected positions when the nodes are hidden, and nowhere
  else), and once B is killed they leave A's state and scene within Zenoh's lease.
  Screenshots go to ``artifacts/view/``. Every process started here is ended.
"""

import json
import math
import signal
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port, wait_until
from test_view import HEIGHT, PANE_W, WIDTH, Chromium

from bridge import view as V
from bridge.view.remote import (
    GENERIC_AIRPLANE,
    REMOTE_TIMEOUT_S,
    reachable_endpoint,
    remote_row,
    remote_vehicle_file,
    tinted,
)
from bridge.view.scene import scene_frame
from bridge.view.shm import FIELDS
from bridge.zenoh_client import Client
from sitl.physics.environment import geodesy

ROOT = Path(__file__).resolve().parent.parent
LEASE_S = 10.0  # Zenoh's default transport lease
ORIGIN_A = (40.8543, -77.8391, 378.0)  # sitl/scenarios/default.toml
NORTH_DEG = 0.005  # B's origin: this much north of A's (about 555 m)


def two_vehicle_scenario(path):
    """B's scenario: the first two C172s of c172_five (named c172, like A's own
    vehicle, and wing2, 60 m abreast) about an origin NORTH_DEG north of A's."""
    src = (ROOT / "sitl" / "scenarios" / "c172_five.toml").read_text()
    head, *vehicles = src.split("[[vehicle]]")
    lat = f"lat_deg = {ORIGIN_A[0]}"
    assert lat in head, "c172_five.toml's origin moved: update ORIGIN_A"
    head = head.replace(lat, f"lat_deg = {ORIGIN_A[0] + NORTH_DEG}")
    first = vehicles[0].replace('name = "c172_1"', 'name = "c172"')
    second = vehicles[1].replace('name = "c172_2"', 'name = "wing2"')
    assert 'name = "c172"' in first and 'name = "wing2"' in second
    path.write_text(head + "[[vehicle]]" + first + "[[vehicle]]" + second)
    return path


def state_json(url):
    with urllib.request.urlopen(url + "state.json", timeout=10) as f:
        return json.load(f)


def remote_of(state, sim):
    return {v["vehicle"]: v for v in state.get("vehicles", []) if v.get("sim") == sim}


def ned_in_a(msg):
    """Reference conversion: B's published ECEF (m) in A's NED about A's origin (m)."""
    lat0, lon0 = math.radians(ORIGIN_A[0]), math.radians(ORIGIN_A[1])
    a, f = geodesy.WGS84_A_M, geodesy.WGS84_F
    r0 = np.array(geodesy.geodetic_to_ecef(lat0, lon0, ORIGIN_A[2], a, f))
    c = np.array(geodesy.dcm_ecef_to_ned(lat0, lon0)).reshape(3, 3)
    return c @ (np.array([msg["x_ecef_m"], msg["y_ecef_m"], msg["z_ecef_m"]]) - r0)


# ------------------------------------------------------------------------ pieces
def test_endpoint_to_connect_to():
    assert reachable_endpoint("tcp/127.0.0.1:7447") == "tcp/127.0.0.1:7447"
    assert reachable_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert reachable_endpoint("tcp/[::]:7448#iface=lo") == "tcp/[::1]:7448#iface=lo"
    assert reachable_endpoint("tls/example.org:7447?a=b") == "tls/example.org:7447?a=b"
    assert reachable_endpoint("tcp/127.0.0.1:0") is None  # any free port: unknown
    assert reachable_endpoint("nonsense") is None


def test_state_of_the_same_origin_lands_on_its_own_position():
    from sitl.physics import dynamics as D
    from sitl.runtime import scenario
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default", start="air"))
    sim.step(240)
    out = next(o for _, o in sim.outputs())[0]
    msg = dict(zip(D.OUTPUT_COLUMNS, out.tolist(), strict=True), t_s=sim.t_s)
    frame = scene_frame(ORIGIN_A, geodesy.WGS84_A_M, geodesy.WGS84_F)
    row, extra = remote_row(msg, frame)
    got = {f: row[FIELDS.index(f)] for f in FIELDS}
    for f in ("n_m", "e_m", "d_m"):
        assert got[f] == pytest.approx(msg[f], abs=1e-3), f
    for f in ("roll_deg", "pitch_deg", "yaw_deg"):  # 0.009 deg per km off the origin
        assert got[f] == pytest.approx(msg[f], abs=0.01), f
    assert got["airspeed_mps"] == msg["airspeed_mps"] and extra["remote_t_s"] == sim.t_s
    # without ECEF: from latitude, longitude and height (flat Earth: metres off)
    geo = dict(msg, x_ecef_m=None, y_ecef_m=None, z_ecef_m=None)
    row2, _ = remote_row(geo, frame)
    assert np.allclose(row2[:3], row[:3], atol=1.0)
    with pytest.raises(ValueError, match="lat_deg"):
        remote_row(dict(geo, lat_deg=None), frame)
    with pytest.raises(ValueError, match="yaw_deg"):
        remote_row(dict(msg, yaw_deg=float("nan")), frame)


def test_outline_from_info_and_the_off_switch():
    assert remote_vehicle_file({"vehicle_file": "pa28", "model": "x"}) == "pa28"
    assert remote_vehicle_file({"model": "Cessna 172P"}) == "c172"  # a file's name
    assert remote_vehicle_file({"model": "c172_multipoint"}) == "c172_multipoint"
    assert remote_vehicle_file({"model": "Boeing 747"}) is None  # generic outline
    assert remote_vehicle_file(None) is None
    spec = tinted(GENERIC_AIRPLANE, "#ff9900", share=1.0)
    assert {p["color"] for p in spec["parts"]} == {"#ff9900"}
    from sitl.cli import build_parser

    args = build_parser().parse_args(["run", "--view-no-remote"])
    assert args.view_no_remote is True
    assert build_parser().parse_args(["run"]).view_no_remote is False


def test_view_without_remote_vehicles_serves_its_own(tmp_path):
    """--view-no-remote: the view process never joins; no Zenoh endpoint in the
    simulator (as with --no-zenoh): it says so, and serves its own vehicle."""
    from sitl.cli import build_parser
    from sitl.runtime import scenario
    from sitl.runtime.loop import Loop
    from sitl.runtime.sim import Simulation

    sim = Simulation(scenario.load("default"))
    loop = Loop(sim, rate_hz=50.0)
    parse = build_parser().parse_args
    assert V.attach(parse(["run", "--no-view"]), loop, sim) is None
    for argv, remote in (
        (["run", "--view-port", "0", "--view-no-remote"], {"enabled": False}),
        (["run", "--view-port", "0", "--no-zenoh"], {"enabled": False}),
        (["run", "--view-port", "0"], {"enabled": True, "status": "off"}),
    ):
        view = V.attach(parse(argv), loop, sim)

        def settled(url=view.url):
            state = state_json(url)
            return state if state.get("remote", {}).get("status") != "waiting" else None

        try:
            view.on_frame(sim, sim.t_s)  # the loop's first frame: no Zenoh endpoint there
            state = wait_until(settled, 10, "the view's state")
            assert [v["name"] for v in state["vehicles"]] == ["c172"], argv
            assert {k: state["remote"][k] for k in remote} == remote, (argv, state["remote"])
            if remote["enabled"]:
                assert "no Zenoh endpoint" in state["remote"]["error"]
        finally:
            loop.outputs.remove(view)
            view.close()


# ------------------------------------------------------------------- end to end
SCENE_JS = """(() => {
  const sitl = viewer.scene_tree.children.sitl;
  const remote = sitl && sitl.children.remote;
  const sim = remote && remote.children[%s];
  if (!sim) return JSON.stringify(null);
  const out = {};
  for (const [name, node] of Object.entries(sim.children)) {
    node.object.updateMatrixWorld(true);
    const w = node.object.position.clone().setFromMatrixPosition(node.object.matrixWorld);
    const ndc = w.clone().project(viewer.camera);
    out[name] = { parts: Object.keys(node.children).length, world: [w.x, w.y, w.z],
                  ndc: [ndc.x, ndc.y, ndc.z] };
  }
  return JSON.stringify(out);
})()"""


def test_remote_vehicles_appear_where_published_and_go_with_their_simulator(tmp_path, sitl_process):
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    scen = two_vehicle_scenario(tmp_path / "two.toml")
    a = sitl_process(
        "--no-mavlink", "--view-port", 0, "--duration", 600,
        "--sim-name", "vrA", "--zenoh-listen", endpoint, name="A",
    )  # fmt: skip
    b = sitl_process(
        "--no-mavlink", "--no-view", "--scenario", scen, "--start", "air",
        "--duration", 600, "--sim-name", "vrB", "--zenoh-listen", "off",
        "--zenoh-connect", endpoint, name="B",
    )  # fmt: skip
    client = browser = None
    try:
        url = a.wait_for(r"sitl: view (http://\S+) ").group(1)
        a.wait_for(r"sitl: zenoh ")
        b.wait_for(r"sitl: zenoh ")
        client = Client([endpoint])
        published = {}
        client.subscribe("vrB", "*", "state", lambda m: published.__setitem__(m["vehicle"], m))

        def both_with_trails():
            r = remote_of(state_json(url), "vrB")
            return set(r) == {"c172", "wing2"} and min(v["trail_points"] for v in r.values()) >= 3

        wait_until(both_with_trails, 30, "A's view to list vrB's c172 and wing2 with trails")
        client.command("vrB", "c172", "pause")  # the whole of B stops: positions hold

        def paused_sample_shown():  # A's view shows the sample B keeps publishing paused
            shown = remote_of(state_json(url), "vrB")
            t = {n: published[n]["t_s"] for n in ("c172", "wing2")}
            return all(n in shown and shown[n]["remote_t_s"] == t[n] for n in t)

        wait_until(paused_sample_shown, 15, "vrB's paused sample in A's view")
        time.sleep(0.5)  # the same sample again: B is paused
        state = state_json(url)
        names = [v["name"] for v in state["vehicles"]]
        assert names == ["c172", "vrB/c172", "vrB/wing2"], names  # A's own one once
        assert state["vehicles"][0]["remote"] is False
        assert state["remote"]["status"] == "connected" and state["remote"]["own_sim"] == "vrA"
        assert state["remote"]["endpoints"] == [endpoint]
        remote = remote_of(state, "vrB")
        lat_b = math.radians(ORIGIN_A[0] + NORTH_DEG)
        xyz_b = geodesy.geodetic_to_ecef(
            lat_b, math.radians(ORIGIN_A[1]), ORIGIN_A[2], geodesy.WGS84_A_M, geodesy.WGS84_F
        )
        offset = ned_in_a(dict(zip(("x_ecef_m", "y_ecef_m", "z_ecef_m"), xyz_b, strict=True)))
        assert 550.0 < offset[0] < 560.0 and abs(offset[1]) < 1e-6
        for name, v in remote.items():
            msg = published[name]
            assert v["remote_t_s"] == pytest.approx(msg["t_s"])  # the same (paused) sample
            want = ned_in_a(msg)
            got = np.array([v["n_m"], v["e_m"], v["d_m"]])
            print(f"\n{name}: B n {msg['n_m']:.1f} e {msg['e_m']:.1f} d {msg['d_m']:.1f}; in A's "
                  f"NED {got.round(2)} (reference {want.round(2)})")  # fmt: skip
            assert np.allclose(got, want, atol=1.0), (got, want)
            # B's origin is 0.005 deg (555 m) north of A's: B's own n, e, d shifted by it
            assert got[0] - msg["n_m"] == pytest.approx(offset[0], abs=1.0)
            assert got[1] - msg["e_m"] == pytest.approx(offset[1], abs=1.0)
            assert got[2] - msg["d_m"] == pytest.approx(offset[2], abs=1.0)
            assert v["yaw_deg"] == pytest.approx(msg["yaw_deg"], abs=0.1)
            assert v["roll_deg"] == pytest.approx(msg["roll_deg"], abs=0.1)
            assert v["outline"] == "c172" and v["model"] == "Cessna 172P"
            assert v["age_s"] < 1.0  # B keeps publishing while paused
        assert remote["c172"]["color"] != remote["wing2"]["color"]

        # A's page, the chase camera behind B's c172 (vehicle 1: after A's own one)
        browser = Chromium(url + "?camera=chase&vehicle=1&gui=0")
        browser.wait_frames(20)
        scene = wait_until(
            lambda: json.loads(browser.eval(SCENE_JS % json.dumps("vrB"))),
            20,
            "vrB's nodes in A's Meshcat scene",
        )
        assert set(scene) == {"c172", "wing2"}, scene
        for name, node in scene.items():
            assert node["parts"] >= 11  # the C172's outline parts and the dot
            v = remote[name]  # three.js's Y-up world under Meshcat: x east, y up, z south
            assert np.allclose(node["world"], [v["e_m"], -v["d_m"], -v["n_m"]], atol=2.5)
        hud = browser.eval("document.getElementById('hud').textContent")
        assert "vrB/c172 (remote" in hud, hud
        shown = browser.screenshot("remote_shown")
        browser.eval(
            "viewer.scene_tree.children.sitl.children.remote.object.visible = false;"
            "viewer.set_dirty(); 1"
        )
        time.sleep(2.0)  # WebGL draws the scene without them
        hidden = browser.screenshot("remote_hidden")
        diff = np.abs(shown[:, :PANE_W] - hidden[:, :PANE_W]).max(axis=-1) > 40
        diff[:220, :600] = False  # the head-up panel (A's clock runs, its width varies)
        near = np.zeros_like(diff)
        seen = []
        for name, node in scene.items():
            x, y, z = node["ndc"]
            px, py = (x + 1.0) / 2.0 * PANE_W, (1.0 - y) / 2.0 * HEIGHT
            if -1.0 < x < 1.0 and -1.0 < y < 1.0 and z < 1.0:
                seen.append(name)
                r = 320 if name == "c172" else 40  # chased: ~500 px of wing
                near[max(0, int(py) - r) : int(py) + r, max(0, int(px) - r) : int(px) + r] = True
        print(f"hidden remote nodes: {diff.sum()} px changed, {(diff & near).sum()} near "
              f"{seen} (screen {WIDTH}x{HEIGHT})")  # fmt: skip
        assert "c172" in seen  # the chase camera looks at it
        assert (diff & near).sum() > 1500  # the airplane was drawn there ...
        assert (diff & ~near).sum() < 0.01 * diff.sum()  # ... and nothing else changed
        tint = shown[:, :PANE_W][diff & near]
        assert np.mean(tint[:, 0] - tint[:, 2] > 50) > 0.3  # orange-tinted paint

        # B stops (SIGSTOP): no state for REMOTE_TIMEOUT_S, its tokens still held (the
        # lease has not run out): its vehicles go; once it goes on they come back
        t_stop = time.monotonic()
        b.proc.send_signal(signal.SIGSTOP)
        try:
            wait_until(
                lambda: not remote_of(state_json(url), "vrB"),
                REMOTE_TIMEOUT_S + 3.0,
                "vrB's silent vehicles to time out",
            )
            quiet_s = time.monotonic() - t_stop
        finally:
            b.proc.send_signal(signal.SIGCONT)
        print(f"vrB silent: gone from A's view after {quiet_s:.2f} s")
        assert REMOTE_TIMEOUT_S - 0.5 < quiet_s < LEASE_S
        wait_until(
            lambda: set(remote_of(state_json(url), "vrB")) == {"c172", "wing2"},
            10,
            "vrB's vehicles to come back",
        )

        # B dies: its vehicles leave A's state and scene within Zenoh's lease
        t_kill = time.monotonic()
        b.stop(signal.SIGKILL)
        wait_until(lambda: not remote_of(state_json(url), "vrB"), LEASE_S + 2.0, "vrB to go")
        gone_s = time.monotonic() - t_kill
        wait_until(  # the deletes reach a browser behind its frames (a loaded machine) late
            lambda: not json.loads(browser.eval(SCENE_JS % json.dumps("vrB"))),
            15,
            "vrB's nodes to leave the scene",
        )
        print(f"vrB gone from A's view {gone_s:.2f} s after SIGKILL")
        state = state_json(url)
        assert [v["name"] for v in state["vehicles"]] == ["c172"]
        assert a.proc.poll() is None
    finally:
        if browser is not None:
            browser.close()
        if client is not None:
            client.close()
        b.stop(signal.SIGKILL)
        _, summary = a.stop()
    log = a.log()
    assert "Traceback" not in log, log
    loop = summary["loop"]
    assert loop["hook_errors"] == 0 and loop["finite"]
