"""The seed's renderer (sitl/runtime/render.py, seed 5.2): eye coordinates, the projection of
eq. 97-98, clipping (near plane, screen edges), the painter's order, and an image of a
small hand-built scene checked pixel by pixel against the projection worked by hand."""

import io
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sitl.runtime import render, scenery_file

ROOT = Path(__file__).resolve().parent.parent
# A 640 x 480 screen, 0.64 m x 0.48 m at 0.6 m from the eye: 1000 pixels per metre of
# screen, so a point at eye coordinates (x, y, z) lands at u = 320 + 600 y / x,
# v = 240 + 600 z / x (eq. 97-98, then pixels).
SCREEN = render.Screen(640, 480, x_s_m=0.6, width_m=0.64, height_m=0.48)
LEVEL_NORTH = np.eye(3)  # C_n2e: looking north, wings level


def pixel(p_e):
    return SCREEN.pixels(*render.project(np.asarray(p_e, dtype=float), SCREEN.x_s_m))


# ---------------------------------------------------------------------- projection
@pytest.mark.parametrize(
    "eye, angles_deg, point, expect_uv",
    [
        ((0, 0, 0), (0, 0, 0), (10, 2, -1), (440.0, 180.0)),  # 600*2/10, 600*-1/10
        ((0, 0, 0), (0, 0, 0), (5, -1, 0.5), (200.0, 300.0)),
        ((0, 0, 0), (0, 0, 0), (20, 0, 0), (320.0, 240.0)),
        # looking east from (100, 50, -10): north is to the left
        ((100, 50, -10), (0, 0, 90), (98, 60, -11), (440.0, 180.0)),
        # 30 deg nose up: a point 30 deg above the horizon is in the middle
        ((0, 0, 0), (0, 30, 0), (10 * math.cos(math.radians(30)), 0, -5), (320.0, 240.0)),
        # banked 90 deg right: the ground below is to the right
        ((0, 0, 0), (90, 0, 0), (10, 0, 5), (620.0, 240.0)),
    ],
)
def test_projection_of_known_points(eye, angles_deg, point, expect_uv):
    c = render.dcm_ned_to_body(*np.radians(angles_deg))
    pe = render.eye_coordinates(point, eye, c)
    u, v = pixel(pe)
    assert (float(u), float(v)) == pytest.approx(expect_uv, abs=1e-9)


def test_projection_is_eq_97_98():
    pe = np.array([[4.0, 1.0, -2.0], [8.0, -3.0, 0.5]])
    y_s, z_s = render.project(pe, 0.6)
    assert y_s == pytest.approx([0.6 * 1.0 / 4.0, 0.6 * -3.0 / 8.0])
    assert z_s == pytest.approx([0.6 * -2.0 / 4.0, 0.6 * 0.5 / 8.0])


# ------------------------------------------------------------------------ clipping
PLANES = SCREEN.planes(near_m=0.5, far_m=1000.0)


def test_segment_crossing_the_near_plane_is_cut_there():
    p0, p1 = np.array([-5.0, 0.0, 0.0]), np.array([10.0, 0.0, 0.5])  # from behind the eye
    q0, q1 = render.clip_segment(p0, p1, PLANES)
    t = 5.5 / 15.0  # where x = 0.5 on the segment
    assert q0 == pytest.approx(p0 + t * (p1 - p0)) and q0[0] == pytest.approx(0.5)
    assert np.array_equal(q1, p1)
    u, v = pixel(q0)
    assert (float(u), float(v)) == pytest.approx((320.0, 240.0 + 600 * 0.5 * t / 0.5))
    assert render.clip_segment([-1.0, 0, 0], [0.2, 1.0, 1.0], PLANES) is None  # all behind
    assert render.clip_segment([-1.0, 0, 0], [0.4, 0.0, 0.0], PLANES) is None  # not past near


def test_segment_crossing_the_screen_edges_ends_on_them():
    # across the whole width: cut where |y| = x * 0.32 / 0.6
    q0, q1 = render.clip_segment([10.0, -20.0, 0.0], [10.0, 20.0, 0.0], PLANES)
    assert q0 == pytest.approx([10.0, -10.0 * 0.32 / 0.6, 0.0])
    assert q1 == pytest.approx([10.0, 10.0 * 0.32 / 0.6, 0.0])
    assert float(pixel(q0)[0]) == pytest.approx(0.0) and float(pixel(q1)[0]) == pytest.approx(640.0)
    # up through the top edge: z = -x * 0.24 / 0.6 = -4
    q0, q1 = render.clip_segment([10.0, 0.0, 0.0], [10.0, 0.0, -10.0], PLANES)
    assert q1 == pytest.approx([10.0, 0.0, -4.0]) and float(pixel(q1)[1]) == pytest.approx(0.0)
    # wholly to the left of the view: nothing
    assert render.clip_segment([10.0, -8.0, 0.0], [20.0, -12.0, 1.0], PLANES) is None


def test_polygon_under_the_eye_is_clipped_to_near_plane_and_screen():
    # a ground square 2 m below the eye, reaching behind it
    square = np.array([[-10.0, -5.0, 2.0], [10.0, -5.0, 2.0], [10.0, 5.0, 2.0], [-10.0, 5.0, 2.0]])
    got = render.clip_polygon(square, PLANES)
    # by hand: the bottom edge of the view meets z = 2 at x = 2 * 0.6 / 0.24 = 5, where
    # |y| <= 5 * 0.32 / 0.6 = 8/3; the side planes meet y = +-5 at x = 5 * 0.6 / 0.32
    x_side = 5.0 * 0.6 / 0.32
    expect = [
        (5.0, -8.0 / 3.0, 2.0),
        (x_side, -5.0, 2.0),
        (10.0, -5.0, 2.0),
        (10.0, 5.0, 2.0),
        (x_side, 5.0, 2.0),
        (5.0, 8.0 / 3.0, 2.0),
    ]
    assert len(got) == 6
    for e in expect:
        assert np.min(np.linalg.norm(got - np.array(e), axis=1)) < 1e-9, e
    assert np.all(got[:, 0] >= 0.5)
    u, v = pixel(got)
    assert np.all((u >= -1e-9) & (u <= 640 + 1e-9) & (v >= -1e-9) & (v <= 480 + 1e-9))
    # the two near corners project onto the bottom corners of the screen
    corners = set(zip(np.round(u, 6).tolist(), np.round(v, 6).tolist(), strict=True))
    assert {(0.0, 480.0), (640.0, 480.0), (0.0, 368.0), (640.0, 368.0)} <= corners
    behind = square.copy()
    behind[:, 0] = [-10.0, -1.0, -1.0, -10.0]
    assert render.clip_polygon(behind, PLANES).shape == (0, 3)


# ------------------------------------------------------------------- hand-built scenes
def write_scene(tmp_path, body, ground='color = "#123456"\nh_m = -2.0', extra=""):
    tex = tmp_path / "quad.png"
    # 2 x 2 texels, north-up: NW red-ish, NE green-ish, SW blue-ish, SE yellow-ish
    Image.fromarray(
        np.array([[[200, 40, 40], [40, 200, 40]], [[40, 40, 200], [200, 200, 40]]], np.uint8)
    ).save(tex)
    f = tmp_path / "scene.toml"
    f.write_text(
        f"""name = "hand-built"
[reference]
lat_deg = 40.0
lon_deg = -77.0
h_m = 0.0
[ground]
{ground}
[sky]
color = "#6080c0"
horizon_color = "#c0d0e0"
[textures.quad]
file = "{tex}"
size_m = 2.0
{extra}
{body}
"""
    )
    return scenery_file.load(f)


SQUARES = {
    "red": """[[polygon]]
name = "red"
color = "#ff0000"
points_m = [[10, -1, -1], [10, 1, -1], [10, 1, 1], [10, -1, 1]]
""",
    "blue": """[[polygon]]
name = "blue"
color = "#0000ff"
points_m = [[20, 0, 0], [20, 4, 0], [20, 4, 4], [20, 0, 4]]
""",
}


@pytest.mark.parametrize("first", ["red", "blue"])
def test_painters_order_draws_the_far_polygon_first(tmp_path, first):
    second = "blue" if first == "red" else "red"
    scene = write_scene(
        tmp_path, SQUARES[first] + SQUARES[second], ground='color = "#123456"\nh_m = -100.0'
    )
    r = render.Renderer([scene], SCREEN)
    items = [it.name for it in r.draw_list((0, 0, 0), LEVEL_NORTH) if it.kind == "polygon"]
    assert items.index("blue") < items.index("red")  # the far one first, whatever the file
    img = r.render((0, 0, 0), LEVEL_NORTH)
    # red covers u 260..380, v 180..300; blue u 320..440, v 120..240; they overlap
    assert tuple(img[210, 350]) == (255, 0, 0)  # the overlap: the near one shows
    assert tuple(img[150, 400]) == (0, 0, 255)
    assert tuple(img[290, 270]) == (255, 0, 0)


def test_ground_layers_are_drawn_in_layer_order_before_objects(tmp_path):
    body = """[[polygon]]
name = "runway"
color = "#404040"
layer = 2
points_m = [[2, -10, -2], [60, -10, -2], [60, 10, -2], [2, 10, -2]]
[[polygon]]
name = "marking"
color = "#ffffff"
layer = 3
points_m = [[50, -1, -2], [55, -1, -2], [55, 1, -2], [50, 1, -2]]
[[polygon]]
name = "grass"
color = "#00a000"
layer = 0
points_m = [[1, -40, -2], [80, -40, -2], [80, 40, -2], [1, 40, -2]]
[[box]]
name = "hut"
color = "#a05000"
center_m = [70, 0, -2]
size_m = [2, 2, 3]
"""
    scene = write_scene(tmp_path, body)
    r = render.Renderer([scene], SCREEN)
    names = [it.name for it in r.draw_list((0, 0, 0), LEVEL_NORTH)]
    assert names[0] == "ground"
    assert (
        names.index("grass") < names.index("runway") < names.index("marking") < names.index("hut")
    )
    img = r.render((0, 0, 0), LEVEL_NORTH)
    # the marking is farther than the runway's centroid, but on top: at n = 52.5, e = 0
    v = 240 + 600 * 2.0 / 52.5
    assert tuple(img[int(v), 320]) == (255, 255, 255)


def test_out_the_window_png_has_its_edges_where_eq_97_98_put_them(tmp_path):
    body = """[[polygon]]
name = "red"
color = "#ff0000"
points_m = [[12.5, -1.3, -0.7], [12.5, 2.1, -0.7], [12.5, 2.1, 1.1], [12.5, -1.3, 1.1]]
[[polygon]]
name = "quad"
texture = "quad"
layer = 0
points_m = [[1, -10, -2], [40, -10, -2], [40, 10, -2], [1, 10, -2]]
"""
    scene = write_scene(tmp_path, body)
    r = render.Renderer([scene], SCREEN)
    png = r.png((0.0, 0.0, 0.0), LEVEL_NORTH)
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    assert img.shape == (480, 640, 3)
    (ARTIFACTS := ROOT / "artifacts" / "render").mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "hand_built_scene.png").write_bytes(png)

    # The red rectangle, 12.5 m ahead: u = 320 + 48 y, v = 240 - 48 h (h up):
    # y -1.3 -> 257.6, y 2.1 -> 420.8, h 1.1 -> 187.2, h -0.7 -> 273.6. A pixel is red
    # exactly when its centre is inside: columns 258..420, rows 187..273.
    uc = np.arange(640) + 0.5
    vc = np.arange(480) + 0.5
    inside_u = (uc >= 257.6) & (uc < 420.8)
    inside_v = (vc >= 187.2) & (vc < 273.6)
    expect_red = inside_v[:, None] & inside_u[None, :]
    is_red = np.all(img == [255, 0, 0], axis=-1)
    assert np.array_equal(is_red, expect_red), np.argwhere(is_red != expect_red)[:5]
    assert np.nonzero(inside_u)[0][[0, -1]].tolist() == [258, 420]
    assert np.nonzero(inside_v)[0][[0, -1]].tolist() == [187, 273]

    # Below the horizon each pixel's line of sight meets the ground (2 m down) at
    # n = 0.6 t, e = y_S t with t = 2 / z_S: on the textured polygon (1 <= n < 40,
    # |e| < 10) the texel is the 2 m tile's quadrant (north-up image), beyond it the
    # ground colour; above the horizon, sky.
    texels = {
        (1, 0): (200, 40, 40),
        (1, 1): (40, 200, 40),
        (0, 0): (40, 40, 200),
        (0, 1): (200, 200, 40),
    }
    checked = 0
    for j in range(241, 480):
        z_s = (j + 0.5 - 240.0) / 1000.0
        t = 2.0 / z_s
        n = 0.6 * t
        for i in range(0, 640, 3):
            if expect_red[j, i]:
                continue
            e = (i + 0.5 - 320.0) / 1000.0 * t
            near_edge = min(abs(n - 1), abs(n - 40), abs(abs(e) - 10)) < 0.1
            if near_edge:
                continue
            if 1 <= n < 40 and abs(e) < 10:
                if n > 18.0 or min(n % 1.0, 1 - n % 1.0, e % 1.0, 1 - e % 1.0) < 0.05:
                    continue  # far texels fade; skip the texel boundaries
                expect = texels[(int(n % 2.0 >= 1.0), int(e % 2.0 >= 1.0))]
            else:
                expect = (0x12, 0x34, 0x56)
            assert tuple(img[j, i]) == expect, (i, j, n, e)
            checked += 1
    assert checked > 20000
    sky = img[:185]  # above the horizon and the red rectangle
    assert np.all((sky >= [0x60, 0x80, 0xC0]) & (sky <= [0xC0, 0xD0, 0xE0]))


def test_scenery_behind_and_beside_the_eye_is_not_drawn(tmp_path):
    body = SQUARES["red"].replace("[10,", "[-10,").replace("[10, ", "[-10, ")
    scene = write_scene(tmp_path, body, ground='color = "#123456"\nh_m = -100.0')
    r = render.Renderer([scene], SCREEN)
    assert [it.name for it in r.draw_list((0, 0, 0), LEVEL_NORTH)] == ["ground"]
    img = r.render((0, 0, 0), LEVEL_NORTH)
    assert not np.any(np.all(img == [255, 0, 0], axis=-1))


def test_renders_the_shipped_airport_quickly_enough():
    scenes = [scenery_file.load(n).place(40.8543, -77.8391, 378.0) for n in ("kunv", "town")]
    r = render.Renderer(scenes, render.Screen.from_fov(320, 240, 70.0))
    c = render.dcm_ned_to_body(0.0, math.radians(-2.0), math.radians(236.0))
    import time

    t0 = time.perf_counter()
    img = r.render((0.0, 0.0, -1.6), c)
    dt = time.perf_counter() - t0
    print(f"\nrender: KUNV + town, 320 x 240: {1000 * dt:.0f} ms")
    assert dt < 2.0
    asphalt = np.array(scenery_file._hex_rgb(scenery_file.COLORS["asphalt"]))
    bottom = img[200:, 100:220]
    assert np.mean(np.all(bottom == asphalt, axis=-1)) > 0.4


def test_sitl_snapshot_writes_the_pilots_view(tmp_path):
    out = tmp_path / "view.png"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl.cli",
            "snapshot",
            "--out",
            str(out),
            "--width",
            "400",
            "--height",
            "250",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "sitl: snapshot" in proc.stdout and "kunv" in proc.stdout
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (250, 400, 3)
    (ROOT / "artifacts" / "render").mkdir(parents=True, exist_ok=True)
    (ROOT / "artifacts" / "render" / "snapshot_default.png").write_bytes(out.read_bytes())
    # on the threshold of runway 24, looking along it: asphalt and its markings below
    # the horizon, sky above
    asphalt = np.array(scenery_file._hex_rgb(scenery_file.COLORS["asphalt"]))
    marking = np.array(scenery_file._hex_rgb(scenery_file.COLORS["marking"]))
    lower = img[200:, 100:300]
    on_runway = np.all(lower == asphalt, axis=-1) | np.all(lower == marking, axis=-1)
    assert on_runway.mean() > 0.9
    top = img[:40].astype(int)
    assert np.all(top[..., 2] > top[..., 0])  # blue sky
