"""Scenery as data (scenery/scenery_file.py): the shipped scenes, placement, terrain height,
and bad files that fail naming the file, the element and the value."""

import math

import numpy as np
import pytest

from sitl.physics.environment import geodesy
from sitl.runtime import scenery_file
from sitl.runtime.config import ConfigError

KUNV = (40.8543, -77.8391, 378.0)  # sitl/scenarios/default.toml's origin
RWY_HDG = math.radians(236.0)


def runway_frame(x, y, h=0.0):
    """NED of a point in the runway's frame (x along 236 deg from the 24 threshold)."""
    c, s = math.cos(RWY_HDG), math.sin(RWY_HDG)
    return np.array([x * c - y * s, x * s + y * c, -h])


def by_name(items, name):
    found = [i for i in items if i.name == name]
    assert found, f"no element named {name!r}"
    return found


# --------------------------------------------------------------------- shipped files
def test_kunv_is_the_default_scenarios_airport():
    s = scenery_file.load("kunv")
    assert (s.lat_deg, s.lon_deg, s.h_m) == KUNV
    assert scenery_file.near(*KUNV[:2]) == ["kunv", "town"]
    (rwy,) = by_name(s.polygons, "runway_24_06")
    # the pavement runs from 20 m before the 24 threshold to 20 m past the 06 one, 45.7 m wide
    for corner in (runway_frame(-20, -22.86), runway_frame(2062, 22.86)):
        assert np.min(np.linalg.norm(rwy.points - corner, axis=1)) < 1e-9
    assert rwy.layer == 2 and rwy.rgb == scenery_file._hex_rgb(scenery_file.COLORS["asphalt"])
    # markings over it, grass under it, taxiway and apron between
    assert {p.layer for p in by_name(s.polygons, "centreline")} == {3}
    assert len(by_name(s.polygons, "centreline")) == 30
    assert len(by_name(s.polygons, "threshold_stripes_24_right")) == 12  # both ends
    assert by_name(s.polygons, "grass_infield")[0].texture.name == "grass"
    assert by_name(s.polygons, "parallel_taxiway")[0].layer == 1
    assert by_name(s.polygons, "apron")[0].layer == 1
    # the numbers: glyph rectangles whose centres are about the runway's axis
    for name, x in (("numbers_24", 66.95), ("numbers_06", 1975.05)):
        glyphs = by_name(s.polygons, name)
        assert len(glyphs) >= 6
        c = np.concatenate([g.points for g in glyphs]).mean(axis=0)
        assert np.linalg.norm(c[:2] - runway_frame(x, 0.0)[:2]) < 3.0
    # the "24" reads from the approach: its "2" is on the left, the "4" on the right
    glyphs = by_name(s.polygons, "numbers_24")
    ys = [((g.points.mean(axis=0) - runway_frame(66.95, 0)) @ runway_frame(0, 1)) for g in glyphs]
    assert min(ys) < -3.0 and max(ys) > 3.0
    # buildings (boxes: roof + 4 walls), markers, a wireframe mast, a tower camera
    assert len(by_name(s.polygons, "terminal")) == 5
    assert len(by_name(s.polygons, "hangars")) == 15
    assert len(by_name(s.markers, "edge_lights")) == 70
    mast = [ln for ln in s.lines if ln.name.startswith("mast")]
    top = min(ln.points[:, 2].min() for ln in mast)
    assert len(mast) >= 40 and top == pytest.approx(-144.0)  # 24 m terrace + 120 m
    (tower,) = [c for c in s.cameras if c.name == "tower"]
    assert tower.position[2] == pytest.approx(-29.0)


def test_town_grid_and_geodetic_elements():
    s = scenery_file.load("town")
    assert len(by_name(s.polygons, "streets_east_west")) == 7
    assert len(by_name(s.polygons, "buildings_ne")) == 36 * 5
    # the pond is given in lat/lon: its first vertex, by the geodesy module
    (pond,) = by_name(s.polygons, "pond")
    lat, lon = math.radians(40.7930), math.radians(-77.8648)
    r = np.array(geodesy.geodetic_to_ecef(lat, lon, 357.0, geodesy.WGS84_A_M, geodesy.WGS84_F))
    r0 = np.array(
        geodesy.geodetic_to_ecef(
            math.radians(s.lat_deg),
            math.radians(s.lon_deg),
            357.0,
            geodesy.WGS84_A_M,
            geodesy.WGS84_F,
        )
    )
    ned = geodesy.ecef_to_ned_vec(*(r - r0), math.radians(s.lat_deg), math.radians(s.lon_deg))
    assert pond.points[0, :2] == pytest.approx(ned[:2], abs=1e-6)
    # the stadium group is placed by latitude and longitude, 2.1 km north of the grid
    ring = by_name(s.lines, "stadium_ring_0")[0]
    centre = ring.points[:-1].mean(axis=0)
    assert 2000.0 < centre[0] < 2200.0 and 200.0 < centre[1] < 400.0


def test_placing_a_scene_about_another_origin():
    town = scenery_file.load("town")
    placed = town.place(*KUNV)
    (pond0,) = by_name(town.polygons, "pond")
    (pond1,) = by_name(placed.polygons, "pond")
    # horizontal: through ECEF, as sitl.runtime.sim.initial_state maps geodetic positions
    lat0, lon0 = math.radians(KUNV[0]), math.radians(KUNV[1])
    a, f = geodesy.WGS84_A_M, geodesy.WGS84_F
    r = np.array(
        geodesy.geodetic_to_ecef(math.radians(40.7930), math.radians(-77.8648), 357.0, a, f)
    )
    r0 = np.array(geodesy.geodetic_to_ecef(lat0, lon0, KUNV[2], a, f))
    ned = geodesy.ecef_to_ned_vec(*(r - r0), lat0, lon0)
    assert pond1.points[0, :2] == pytest.approx(ned[:2], abs=0.05)
    # flat Earth: down is the height difference (378 - 357 m)
    assert pond1.points[0, 2] == pytest.approx(21.0, abs=1e-9)
    assert pond0.points[0, 2] == pytest.approx(0.0, abs=1e-9)
    # about its own reference point a scene is unchanged
    same = town.place(town.lat_deg, town.lon_deg, town.h_m)
    assert np.array_equal(same.polygons[5].points, town.polygons[5].points)


def test_ground_height_from_terrain_patches():
    s = scenery_file.load("kunv")
    mast = (-107.3, -1375.1)  # on the top terrace
    assert s.ground_height_m(*mast) == pytest.approx(402.0)
    assert s.ground_height_m(0.0, 0.0) == pytest.approx(378.0)  # the runway: the plane
    hill8 = by_name(s.patches, "hill_8m")[0].outline.mean(axis=0)
    n = np.array([0.0, mast[0], hill8[0], 5000.0])
    e = np.array([0.0, mast[1], hill8[1], 5000.0])
    h = s.ground_height_m(n, e)
    assert h.shape == (4,) and h[0] == 378.0 and h[1] == 402.0 and h[3] == 378.0
    assert h[2] in (386.0, 394.0, 402.0)
    # several scenes placed in one frame
    scenes = [scenery_file.load(x).place(*KUNV) for x in ("kunv", "town")]
    wood = scenes[1].patches[0].outline.mean(axis=0)
    assert scenery_file.ground_height_m(scenes, wood[0], wood[1], 378.0) == pytest.approx(378.0)
    assert scenery_file.ground_height_m(scenes, wood[0], wood[1], 300.0) == pytest.approx(363.0)


def test_triangulation_covers_concave_polygons():
    pts = np.array([[0, 0, 0], [4, 0, 0], [4, 3, 0], [2, 1, 0], [0, 3, 0]], dtype=float)
    tris = scenery_file.triangulate(pts)
    area = sum(scenery_file.polygon_area(pts[t]) for t in tris)
    assert len(tris) == 3 and area == pytest.approx(scenery_file.polygon_area(pts))


# ----------------------------------------------------------------------- bad files
GOOD = """
name = "test"
[reference]
lat_deg = 40.0
lon_deg = -77.0
h_m = 300.0
[textures.grass]
file = "{tex}"
size_m = 10.0
[[group]]
name = "g"
heading_deg = 90.0
[[group.polygon]]
name = "fine"
color = "asphalt"
points_m = [[0, 0, 0], [10, 0, 0], [10, 10, 0]]
"""


@pytest.fixture
def texture_file():
    return str(scenery_file.SCENERY_DIR / "textures" / "grass.png")


@pytest.mark.parametrize(
    "element, key, problem",
    [
        (
            '[[group.polygon]]\nname = "sliver"\ncolor = "grey"\npoints_m = [[0, 0, 0], [1, 0, 0]]',
            "group[0].polygon[1].points_m",
            "too few vertices",
        ),
        (
            '[[group.polygon]]\nname = "holey"\ncolor = "grey"\n'
            "points_m = [[0, 0, 0], [1, nan, 0], [1, 1, 0]]",
            "group[0].polygon[1].points_m",
            "NaN",
        ),
        (
            '[[group.polygon]]\nname = "mauve_one"\ncolor = "mauve"\n'
            "points_m = [[0, 0, 0], [1, 0, 0], [1, 1, 0]]",
            "group[0].polygon[1].color",
            "unknown colour",
        ),
        (
            '[[group.polygon]]\nname = "bricks"\ntexture = "bricks"\n'
            "points_m = [[0, 0, 0], [1, 0, 0], [1, 1, 0]]",
            "group[0].polygon[1].texture",
            "unknown texture",
        ),
        (
            '[[group.polygon]]\nname = "warped"\ncolor = "grey"\n'
            "points_m = [[0, 0, 0], [10, 0, 0], [10, 10, 3], [0, 10, 0]]",
            "group[0].polygon[1].points_m",
            "not planar",
        ),
        (
            '[[group.polygon]]\nname = "wall"\ncolor = "grey"\nlayer = 1\n'
            "points_m = [[0, 0, 0], [10, 0, 0], [10, 0, 5], [0, 0, 5]]",
            "group[0].polygon[1].layer",
            "horizontal",
        ),
        (
            '[[group.line]]\nname = "dot"\ncolor = "red"\npoints_m = [[0, 0, 0]]',
            "group[0].line[0].points_m",
            "too few vertices",
        ),
        (
            '[[group.point]]\nname = "lamp"\ncolor = "#12345g"\nposition_m = [0, 0, 1]',
            "group[0].point[0].color",
            "unknown colour",
        ),
        (
            '[[group.text]]\nname = "sign"\ncolor = "white"\ntext = "27X"\n'
            "position_m = [0, 0, 0]\nheight_m = 10.0",
            "group[0].text[0].text",
            "no glyph",
        ),
        (
            '[[group.terrain]]\nname = "ramp"\ncolor = "grass"\n'
            "points_m = [[0, 0, 0], [10, 0, 2], [10, 10, 2]]",
            "group[0].terrain[0].points_m",
            "flat",
        ),
        (
            '[[group.box]]\nname = "shed"\ncolor = "brick"\ncentre_m = [0, 0, 0]\n'
            "size_m = [1, 1, 1]",
            "group[0].box[0].center_m|center_deg",
            "exactly one",
        ),
    ],
)
def test_bad_elements_fail_naming_file_element_and_value(
    tmp_path, texture_file, element, key, problem
):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.format(tex=texture_file) + element + "\n")
    with pytest.raises(ConfigError) as err:
        scenery_file.load(bad)
    msg = str(err.value)
    assert str(bad) in msg and key in msg and problem in msg, msg
    name = element.split('name = "')[1].split('"')[0]
    assert repr(name) in msg, msg  # the element, by its name


def test_missing_texture_file_fails_naming_the_texture(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.format(tex="textures/nope.png"))
    with pytest.raises(ConfigError) as err:
        scenery_file.load(bad)
    msg = str(err.value)
    assert str(bad) in msg and "textures.grass.file" in msg and "'textures/nope.png'" in msg
    assert "no such file" in msg


def test_unreadable_texture_and_unknown_keys(tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.format(tex=junk))
    with pytest.raises(ConfigError, match="not a readable image"):
        scenery_file.load(bad)
    bad.write_text(GOOD.format(tex=junk.with_name("x.png")).replace("[textures.grass]\n", "[x]\n"))
    with pytest.raises(ConfigError):
        scenery_file.load(bad)
    good = tmp_path / "good.toml"
    good.write_text(
        GOOD.format(tex=scenery_file.SCENERY_DIR / "textures" / "grass.png") + "colour = 1\n"
    )
    with pytest.raises(ConfigError, match="unknown key"):
        scenery_file.load(good)


def test_repeat_and_group_frames(tmp_path, texture_file):
    f = tmp_path / "ok.toml"
    f.write_text(
        GOOD.format(tex=texture_file)
        + '[[group.polygon]]\nname = "dash"\ncolor = "white"\nlayer = 3\n'
        "points_m = [[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]]\n"
        "repeat = [{count = 3, step_m = [10, 0, 0]}, {count = 2, step_m = [0, 5, 0]}]\n"
    )
    s = scenery_file.load(f)
    dashes = by_name(s.polygons, "dash")
    assert len(dashes) == 6
    # heading 90: the group's x is east, y is south
    firsts = sorted(tuple(np.round(d.points[0], 9)) for d in dashes)
    expect = sorted((-5.0 * j + 0.0, 10.0 * i, 0.0) for i in range(3) for j in range(2))
    assert firsts == [tuple(map(float, e)) for e in expect]


def test_terrain_function_for_a_simulation_frame():
    ground = scenery_file.terrain(*KUNV, default_h_m=378.0)
    assert ground(0.0, 0.0) == pytest.approx(378.0)
    assert ground(-107.3, -1375.1) == pytest.approx(402.0)
    assert ground(np.zeros(3), np.array([0.0, -1375.1, 9e4])).shape == (3,)
