"""Scenery as data: the world around the airplane, read from TOML and validated.

A scene is a list of elements about a reference point: filled polygons (a colour, and
optionally a texture), line segments (wireframe, seed 5.2), point markers, boxes
(buildings), text (runway numbers) and flat terrain patches. Every error names the file,
the element (its key path and its name) and the value, e.g.
``scenery/x.toml: group[0].polygon[3].color = 'mauve': polygon 'apron': unknown colour``.

Format (SI; every length in m, angles in degrees)::

    name = "KUNV University Park"
    description = "..."                 # optional
    [reference]                         # the scene's reference point
    lat_deg = 40.8543
    lon_deg = -77.8391
    h_m = 378.0                         # its height MSL; local heights are above it
    [ground]                            # the endless ground plane beyond the elements
    h_m = 0.0                           # above the reference (default 0)
    color = "field"                     # a colour (below), and optionally
    texture = "field"                   #   a texture
    [sky]
    color = "#8db8e8"                   # zenith, and toward the horizon:
    horizon_color = "#d4e3f0"
    [colors]                            # optional: names for this file's colours
    asphalt = "#44464a"
    [textures.grass]                    # a texture, by name
    file = "textures/grass.png"         # PNG (or any image Pillow reads), relative to
                                        #   this file; missing or unreadable: an error
    size_m = 24.0                       # the ground covered by one copy of the image
                                        #   (or [along_u, along_v])

    [[group]]                           # a local frame; elements may also be at the
    name = "runway_24"                  #   top level (the reference frame: x north,
    origin_m = [n, e, h]                #   y east, h up). origin_m about the reference,
    # origin_deg = [lat, lon, h_msl]    #   or geodetic; default [0, 0, 0]
    heading_deg = 236.0                 # the frame's x axis (deg true); y is 90 deg to
                                        #   its right, h is up

    # Elements, as [[polygon]] at the top level or [[group.polygon]] in a group:
    [[group.polygon]]                   # a planar polygon, 3 or more vertices
    name = "runway"                     # optional, for messages
    color = "asphalt"                   # a name (built-in, or [colors]) or "#rrggbb";
                                        #   optional with a texture (its mean colour)
    texture = "grass"                   # optional: a [textures] name; mapped by the
                                        #   polygon's plane (ground: u east, v north)
    layer = 2                           # optional: a ground overlay (0..9, horizontal
                                        #   polygons on the ground): drawn under every
                                        #   object, in layer order (decals: runway over
                                        #   grass, markings over runway)
    points_m = [[x, y, h], ...]         # in the group's frame, or
    # points_deg = [[lat, lon, h_msl], ...]  # geodetic
    repeat = [{count = 30, step_m = [60.96, 0, 0]}]  # optional copies, shifted by
                                        #   step_m each (a list nests: a grid)
    [[group.line]]                      # a polyline: 2 or more points, each joined to
    name = "mast_leg"; color = "red"    #   the next (closed = true also joins the last
    points_m = [[x, y, h], ...]         #   to the first); points_deg; repeat
    [[group.point]]                     # a marker (a light, a beacon)
    name = "beacon"; color = "red"
    position_m = [x, y, h]              # or position_deg; repeat
    size_m = 1.5                        # its size (default 1)
    [[group.box]]                       # a building: a box standing at center_m
    name = "hangar"; color = "metal"; roof_color = "roof"   # roof_color optional
    center_m = [x, y, h_base]           # the centre of its base
    size_m = [length_x, width_y, height]
    heading_deg = 0.0                   # optional, about the group's x axis
    [[group.text]]                      # characters 0-9, L, C, R, -, space, as polygons
    name = "numbers"; color = "marking"; layer = 3
    text = "24"
    position_m = [x, y, h]              # the centre of the text
    height_m = 18.3                     # glyph height; width = height / 3
    heading_deg = 0.0                   # where the glyphs' tops point (a reader faces
                                        #   this way), about the group's x axis
    [[group.terrain]]                   # a flat terrain patch: a horizontal polygon
    name = "hill"; color = "grass"      #   at a height, with walls down to the ground
    points_m = [[x, y, h], ...]         #   plane; the ground height under it is h
    side_color = "dirt"                 #   (see Scene.ground_height_m)
    [[group.camera]]                    # a viewpoint for the view (e.g. "tower")
    name = "tower"
    position_m = [x, y, h]

Coordinates: ``points_m`` are ``[x, y, h]`` in the group's frame (x along its heading, y
to the right, h up, about the group's origin). Internally a scene is kept in local NED
(north, east, down) metres about its reference point; :meth:`Scene.place` moves it into a
simulation's NED frame about another origin (through ECEF on the WGS-84 ellipsoid; on a
flat-Earth simulation, down is the height difference, as the simulator counts it).

Colours: ``COLORS`` below, the file's ``[colors]``, or ``#rrggbb``.
"""

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import scenery
from sitl.runtime.config import ConfigError, Section, load_toml

SCENERY_DIR = scenery.FOLDER
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563

COLORS = {
    "white": "#f2f2ee",
    "black": "#202020",
    "grey": "#9a9a9a",
    "dark_grey": "#5a5a5c",
    "red": "#c0392b",
    "green": "#2e8b3a",
    "blue": "#2e5fa8",
    "yellow": "#e0b020",
    "orange": "#f07818",
    "asphalt": "#45464a",
    "taxiway": "#5a5b5f",
    "concrete": "#a4a39c",
    "marking": "#f0f0ea",
    "marking_yellow": "#e8c020",
    "grass": "#5f9a3c",
    "dark_grass": "#4a7f30",
    "field": "#7d8c45",
    "forest": "#2f5a2a",
    "dirt": "#8a6e4b",
    "water": "#3a6ea5",
    "brick": "#9c4a3a",
    "roof": "#6e4b3e",
    "metal": "#b8bcc0",
    "glass": "#6f8fa8",
    "sky": "#8db8e8",
    "horizon": "#d4e3f0",
}
"""Built-in colour names."""

MAX_LAYER = 9
PLANAR_TOL_M = 0.05
"""Largest distance of a polygon's vertex from the polygon's plane."""


# ------------------------------------------------------------------------- the model
@dataclass
class Texture:
    name: str
    file: Path
    image: np.ndarray  # (h, w, 3) uint8
    size_m: tuple  # (along u, along v), m

    @property
    def mean_rgb(self):
        return tuple(int(round(c)) for c in self.image.reshape(-1, 3).mean(axis=0))


@dataclass
class Polygon:
    """A planar polygon, vertices (k, 3) in NED metres."""

    name: str
    element: str  # key path in the file, for messages
    points: np.ndarray
    rgb: tuple
    texture: Texture | None = None
    layer: int | None = None
    u_axis: np.ndarray | None = None  # texture axes (NED unit vectors in the plane)
    v_axis: np.ndarray | None = None
    origin: np.ndarray | None = None  # texture origin (NED)

    @property
    def normal(self):
        return polygon_normal(self.points)


@dataclass
class Line:
    """A polyline, points (k, 3) in NED metres; segments join consecutive points."""

    name: str
    element: str
    points: np.ndarray
    rgb: tuple

    def segments(self):
        return np.stack([self.points[:-1], self.points[1:]], axis=1)


@dataclass
class Marker:
    name: str
    element: str
    position: np.ndarray  # (3,) NED
    rgb: tuple
    size_m: float = 1.0


@dataclass
class Patch:
    """Flat terrain: the ground is at h_msl_m inside the outline (k, 2) of (n, e)."""

    name: str
    element: str
    outline: np.ndarray
    h_msl_m: float


@dataclass
class Viewpoint:
    name: str
    element: str
    position: np.ndarray  # (3,) NED


@dataclass
class Scene:
    """One scenery file, in local NED about its reference point (or, once placed,
    about a simulation's origin: then ``origin`` is that origin)."""

    name: str
    file: Path
    lat_deg: float
    lon_deg: float
    h_m: float
    ground_h_m: float  # MSL
    ground_rgb: tuple
    ground_texture: Texture | None
    sky_rgb: tuple
    horizon_rgb: tuple
    polygons: list = field(default_factory=list)
    lines: list = field(default_factory=list)
    markers: list = field(default_factory=list)
    patches: list = field(default_factory=list)
    cameras: list = field(default_factory=list)
    textures: dict = field(default_factory=dict)
    origin: tuple | None = None  # (lat_deg, lon_deg, h_m) once placed

    def ground_height_m(self, n_m, e_m):
        """Ground height MSL (m) at local (n_m, e_m) (scalars or arrays): the highest
        terrain patch containing the point, else the ground plane."""
        return ground_height_m([self], n_m, e_m, self.ground_h_m)

    def place(self, lat_deg, lon_deg, h_m, round_earth=False, a_m=WGS84_A_M, f=WGS84_F):
        """A copy of the scene in the NED frame about (lat_deg, lon_deg, h_m): through
        ECEF; down is ``h_m - height`` on a flat Earth (``round_earth`` False), as the
        simulator measures it there, else the tangent plane's down."""
        if (
            abs(lat_deg - self.lat_deg) < 1e-9
            and abs(lon_deg - self.lon_deg) < 1e-9
            and abs(h_m - self.h_m) < 1e-9
            and not round_earth
        ):
            out = _copy(self, lambda p: p.copy(), lambda v: None if v is None else v.copy())
            out.origin = (lat_deg, lon_deg, h_m)
            return out
        c_src = _dcm_ecef_to_ned(math.radians(self.lat_deg), math.radians(self.lon_deg))
        c_dst = _dcm_ecef_to_ned(math.radians(lat_deg), math.radians(lon_deg))
        r_src = _geodetic_to_ecef(
            math.radians(self.lat_deg), math.radians(self.lon_deg), self.h_m, a_m, f
        )
        r_dst = _geodetic_to_ecef(math.radians(lat_deg), math.radians(lon_deg), h_m, a_m, f)
        rot = c_dst @ c_src.T
        shift = c_dst @ (r_src - r_dst)

        def move(p):
            p = np.asarray(p, dtype=float)
            q = p @ rot.T + shift
            if not round_earth:  # flat Earth: down is the height difference
                q[..., 2] = h_m - (self.h_m - p[..., 2])
            return q

        def move_vec(v):
            return None if v is None else np.asarray(v, dtype=float) @ rot.T

        out = _copy(self, move, move_vec)
        out.origin = (lat_deg, lon_deg, h_m)
        return out


def _copy(scene, move, move_vec):
    polys = [
        Polygon(
            p.name,
            p.element,
            move(p.points),
            p.rgb,
            p.texture,
            p.layer,
            move_vec(p.u_axis),
            move_vec(p.v_axis),
            None if p.origin is None else move(p.origin),
        )
        for p in scene.polygons
    ]
    lines = [Line(ln.name, ln.element, move(ln.points), ln.rgb) for ln in scene.lines]
    markers = [Marker(m.name, m.element, move(m.position), m.rgb, m.size_m) for m in scene.markers]
    patches = []
    for t in scene.patches:
        pts = np.column_stack([t.outline, np.zeros(len(t.outline))])
        patches.append(Patch(t.name, t.element, move(pts)[:, :2], t.h_msl_m))
    cams = [Viewpoint(c.name, c.element, move(c.position)) for c in scene.cameras]
    return Scene(
        scene.name,
        scene.file,
        scene.lat_deg,
        scene.lon_deg,
        scene.h_m,
        scene.ground_h_m,
        scene.ground_rgb,
        scene.ground_texture,
        scene.sky_rgb,
        scene.horizon_rgb,
        polys,
        lines,
        markers,
        patches,
        cams,
        scene.textures,
        scene.origin,
    )


def ground_height_m(scenes, n_m, e_m, default_h_m):
    """Ground height MSL at (n_m, e_m) over several scenes placed in one frame: the
    highest terrain patch that contains the point, else ``default_h_m``. Vectorised."""
    n = np.asarray(n_m, dtype=float)
    e = np.asarray(e_m, dtype=float)
    h = np.full(np.broadcast(n, e).shape, float(default_h_m))
    for scene in scenes:
        for patch in scene.patches:
            inside = points_in_polygon(n, e, patch.outline)
            h = np.where(inside, np.maximum(h, patch.h_msl_m), h)
    return h if h.shape else float(h)


def points_in_polygon(x, y, outline):
    """Even-odd rule: are the points (x, y) inside the polygon outline (k, 2)?"""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    k = len(outline)
    for i in range(k):
        x0, y0 = outline[i]
        x1, y1 = outline[(i + 1) % k]
        if y0 == y1:
            continue
        crosses = (y0 > y) != (y1 > y)
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside


# ------------------------------------------------------------------------ geometry
def _geodetic_to_ecef(lat, lon, h, a_m=WGS84_A_M, f=WGS84_F):
    lat, lon, h = np.asarray(lat), np.asarray(lon), np.asarray(h)
    e2 = f * (2.0 - f)
    n = a_m / np.sqrt(1.0 - e2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - e2) + h) * np.sin(lat),
        ],
        axis=-1,
    )


def _dcm_ecef_to_ned(lat, lon):
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl * co, -sl * so, cl], [-so, co, 0.0], [-cl * co, -cl * so, -sl]])


def geodetic_to_local(lat_deg, lon_deg, h_msl_m, ref_lat_deg, ref_lon_deg, ref_h_m):
    """Geodetic points to NED about a reference point: horizontal through ECEF and the
    reference's tangent plane, down = ref_h_m - h_msl_m (the flat-Earth convention)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    h = np.asarray(h_msl_m, dtype=float)
    r = _geodetic_to_ecef(lat, lon, h)
    r0 = _geodetic_to_ecef(math.radians(ref_lat_deg), math.radians(ref_lon_deg), ref_h_m)
    ned = (r - r0) @ _dcm_ecef_to_ned(math.radians(ref_lat_deg), math.radians(ref_lon_deg)).T
    ned[..., 2] = ref_h_m - h
    return ned


def polygon_normal(points):
    """Unit normal of a polygon (Newell's method), or zeros when it has no area."""
    p = np.asarray(points, dtype=float)
    q = np.roll(p, -1, axis=0)
    n = np.array(
        [
            np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
            np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
            np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1])),
        ]
    )
    norm = np.linalg.norm(n)
    return n / norm if norm > 1e-12 else np.zeros(3)


def polygon_area(points):
    p = np.asarray(points, dtype=float)
    q = np.roll(p, -1, axis=0)
    return 0.5 * np.linalg.norm(np.cross(p, q).sum(axis=0))


def texture_axes(points):
    """Texture axes of a planar polygon: on a horizontal one u = east, v = north; on
    any other, u is horizontal in the plane and v is up the slope."""
    n = polygon_normal(points)
    if abs(n[2]) > 0.999:
        return np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    u = np.cross(np.array([0.0, 0.0, -1.0]), n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    if v[2] > 0.0:  # v must point up (down is +d)
        v = -v
    return u, v


def triangulate(points):
    """Triangles (m, 3) of indices covering a simple planar polygon (ear clipping)."""
    p = np.asarray(points, dtype=float)
    k = len(p)
    if k == 3:
        return np.array([[0, 1, 2]])
    n = polygon_normal(p)
    axis = int(np.argmax(np.abs(n)))
    keep = [i for i in range(3) if i != axis]
    xy = p[:, keep]
    if n[axis] < 0.0:
        xy = xy[:, ::-1]  # make the projected polygon counter-clockwise
    idx = list(range(k))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3 and guard < 10 * k * k:
        guard += 1
        m = len(idx)
        for j in range(m):
            i0, i1, i2 = idx[j - 1], idx[j], idx[(j + 1) % m]
            a, b, c = xy[i0], xy[i1], xy[i2]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex or degenerate corner
            ear = True
            for t in idx:
                if t in (i0, i1, i2):
                    continue
                q = xy[t]
                if cross(a, b, q) >= 0 and cross(b, c, q) >= 0 and cross(c, a, q) >= 0:
                    ear = False
                    break
            if ear:
                tris.append([i0, i1, i2])
                idx.pop(j)
                break
        else:  # numerically stuck: fan the rest
            break
    for j in range(1, len(idx) - 1):
        tris.append([idx[0], idx[j], idx[j + 1]])
    return np.array(tris, dtype=np.int64)


# ----------------------------------------------------------------------------- font
_SEGMENTS = {
    "0": "abcdef",
    "1": "bc",
    "2": "abged",
    "3": "abgcd",
    "4": "fgbc",
    "5": "afgcd",
    "6": "afgedc",
    "7": "abc",
    "8": "abcdefg",
    "9": "abcdfg",
    "L": "fed",
    "C": "afed",
    "R": "efabgr",
    "-": "g",
    " ": "",
}
"""Segment-font glyphs (seven segments, and R's leg)."""


def glyph_rects(ch, w, h):
    """Rectangles (u0, v0, u1, v1) of a glyph in a w x h cell (u right, v up)."""
    t = 0.25 * w
    rects = {
        "a": (0.0, h - t, w, h),
        "d": (0.0, 0.0, w, t),
        "g": (0.0, 0.5 * (h - t), w, 0.5 * (h + t)),
        "f": (0.0, 0.5 * h, t, h),
        "b": (w - t, 0.5 * h, w, h),
        "e": (0.0, 0.0, t, 0.5 * h),
        "c": (w - t, 0.0, w, 0.5 * h),
        "r": (0.5 * w, 0.0, 0.5 * w + t, 0.5 * h),
    }
    return [rects[s] for s in _SEGMENTS[ch]]


# --------------------------------------------------------------------------- loading
def available():
    """Names of the scenery files shipped in scenery/."""
    return sorted(p.stem for p in SCENERY_DIR.glob("*.toml"))


def resolve(name_or_path):
    p = Path(name_or_path)
    for c in (p, SCENERY_DIR / p, SCENERY_DIR / f"{name_or_path}.toml"):
        if c.is_file():
            return c.resolve()
    raise ConfigError(
        "(command line)",
        "scenery",
        str(name_or_path),
        f"no such file or scenery; known: {', '.join(available())}",
    )


def load(name_or_path):
    """Load and validate a scenery file (a path or the name of one in scenery/)."""
    path = resolve(name_or_path)
    return _Reader(path).read()


def _hex_rgb(text):
    return tuple(int(text[i : i + 2], 16) for i in (1, 3, 5))


def _is_hex_colour(text):
    return (
        isinstance(text, str)
        and len(text) == 7
        and text[0] == "#"
        and all(c in "0123456789abcdefABCDEF" for c in text[1:])
    )


class _Frame:
    """A group's frame: origin (NED about the reference) and heading."""

    def __init__(self, origin, heading_deg):
        self.origin = np.asarray(origin, dtype=float)
        psi = math.radians(heading_deg)
        self.c, self.s = math.cos(psi), math.sin(psi)

    def to_ned(self, xyh):
        p = np.asarray(xyh, dtype=float).reshape(-1, 3)
        x, y, h = p[:, 0], p[:, 1], p[:, 2]
        return self.origin + np.column_stack([x * self.c - y * self.s, x * self.s + y * self.c, -h])

    def rotated(self, heading_deg):
        """(cos, sin) of the group's heading plus heading_deg."""
        psi = math.atan2(self.s, self.c) + math.radians(heading_deg)
        return math.cos(psi), math.sin(psi)


class _Reader:
    def __init__(self, path):
        self.path = path
        self.colors = dict(COLORS)
        self.textures = {}

    def read(self):
        top = Section(load_toml(self.path), self.path)
        name = top.string("name", self.path.stem)
        top.string("description", "")
        ref = top.section("reference")
        self.lat = ref.number("lat_deg", lo=-90.0, hi=90.0)
        self.lon = ref.number("lon_deg", lo=-180.0, hi=180.0)
        self.h = ref.number("h_m")
        ref.close()
        cols = top.section("colors", {})
        for key in list(cols.data):
            value = cols.string(key)
            if not _is_hex_colour(value):
                raise cols.error(key, value, "expected #rrggbb")
            self.colors[key] = value
        cols.close()
        texs = top.section("textures", {})
        for key in list(texs.data):
            self.textures[key] = self._texture(texs.section(key), key)
        texs.close()
        ground = top.section("ground", {})
        ground_h = self.h + ground.number("h_m", 0.0)
        ground_tex = self._texture_ref(ground, "texture", "ground")
        ground_rgb = self._colour(ground, "color", "ground", ground_tex, default="field")
        ground.close()
        sky = top.section("sky", {})
        sky_rgb = self._colour(sky, "color", "sky", None, default="sky")
        horizon_rgb = self._colour(sky, "horizon_color", "sky", None, default="horizon")
        sky.close()
        self.scene = Scene(
            name,
            self.path,
            self.lat,
            self.lon,
            self.h,
            ground_h,
            ground_rgb,
            ground_tex,
            sky_rgb,
            horizon_rgb,
            textures=self.textures,
        )
        self._elements(top, _Frame((0.0, 0.0, 0.0), 0.0))
        for g in top.sections("group"):
            gname = g.string("name", "")
            kind = (
                g.exclusive("origin_m", "origin_deg")
                if (g.has("origin_m") or g.has("origin_deg"))
                else None
            )
            if kind == "origin_deg":
                lat, lon, h = g.vector("origin_deg", 3)
                origin = geodetic_to_local(lat, lon, h, self.lat, self.lon, self.h)
            elif kind == "origin_m":
                n, e, h = g.vector("origin_m", 3)
                origin = (n, e, -h)
            else:
                origin = (0.0, 0.0, 0.0)
            frame = _Frame(origin, g.number("heading_deg", 0.0))
            self._elements(g, frame, gname)
            g.close()
        top.close()
        return self.scene

    # ------------------------------------------------------------------- helpers
    def _what(self, sec, kind):
        name = sec.data.get("name")
        return f"{kind} {name!r}" if isinstance(name, str) and name else kind

    def _texture(self, sec, key):
        file = sec.string("file")
        path = (self.path.parent / file).resolve()
        if not path.is_file():
            raise sec.error("file", file, f"texture {key!r}: no such file ({path})")
        try:
            from PIL import Image

            with Image.open(path) as im:
                image = np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
        except Exception as e:  # noqa: BLE001 - any decoding error is the file's fault
            raise sec.error("file", file, f"texture {key!r}: not a readable image: {e}") from None
        raw = sec.raw("size_m", 10.0)
        if isinstance(raw, list):
            size = sec.vector("size_m", 2)
        else:
            s = sec.number("size_m", lo=0.0, lo_open=True)
            size = (s, s)
        if not all(math.isfinite(s) and s > 0.0 for s in size):
            raise sec.error("size_m", raw, f"texture {key!r}: sizes must be > 0")
        sec.close()
        return Texture(key, path, image, size)

    def _texture_ref(self, sec, key, what):
        if not sec.has(key):
            return None
        name = sec.string(key)
        if name not in self.textures:
            known = ", ".join(sorted(self.textures)) or "none defined in [textures]"
            raise sec.error(key, name, f"{what}: unknown texture (known: {known})")
        return self.textures[name]

    def _colour(self, sec, key, what, texture, default=None):
        if not sec.has(key):
            if texture is not None:
                return texture.mean_rgb
            if default is None:
                raise sec.error(key, None, f"{what}: missing required key")
            return _hex_rgb(self.colors[default])
        value = sec.raw(key)
        if _is_hex_colour(value):
            return _hex_rgb(value)
        if isinstance(value, str) and value in self.colors:
            return _hex_rgb(self.colors[value])
        raise sec.error(
            key,
            value,
            f"{what}: unknown colour (give #rrggbb or one of {', '.join(sorted(self.colors))})",
        )

    def _points(self, sec, frame, what, minimum, key="points"):
        """(k, 3) NED points from points_m (frame) or points_deg (geodetic)."""
        km, kd = f"{key}_m", f"{key}_deg"
        present = [k for k in (km, kd) if sec.has(k)]
        if len(present) != 1:
            raise sec.error(f"{km}|{kd}", present, f"{what}: give exactly one of {km}, {kd}")
        kind = present[0]
        raw = sec.raw(kind)
        single = key == "position" or key == "center"
        try:
            pts = np.array(raw, dtype=float)
        except (TypeError, ValueError):
            raise sec.error(kind, raw, f"{what}: expected [x, y, h] numbers") from None
        if single:
            pts = pts.reshape(1, -1) if pts.ndim == 1 else pts
            if pts.shape != (1, 3):
                raise sec.error(kind, raw, f"{what}: expected one [x, y, h] point")
        elif pts.ndim != 2 or pts.shape[1] != 3:
            raise sec.error(kind, raw, f"{what}: expected a list of [x, y, h] points")
        if len(pts) < minimum:
            raise sec.error(
                kind, raw, f"{what}: too few vertices ({len(pts)}; needs {minimum} or more)"
            )
        if not np.all(np.isfinite(pts)):
            raise sec.error(kind, raw, f"{what}: coordinates must be finite (NaN or inf found)")
        if kind == kd:
            if np.any(np.abs(pts[:, 0]) > 90.0) or np.any(np.abs(pts[:, 1]) > 180.0):
                raise sec.error(kind, raw, f"{what}: latitude or longitude out of range")
            return geodetic_to_local(
                pts[:, 0], pts[:, 1], pts[:, 2], self.lat, self.lon, self.h
            ), True
        return frame.to_ned(pts), False

    def _repeats(self, sec, frame, what):
        """Offsets (m, 3) in NED of the copies given by repeat (always has [0, 0, 0])."""
        if not sec.has("repeat"):
            return np.zeros((1, 3))
        raw = sec.raw("repeat")
        items = raw if isinstance(raw, list) else [raw]
        offsets = np.zeros((1, 3))
        for i, item in enumerate(items):
            r = Section(item, self.path, f"{sec.key('repeat')}[{i}]")
            count = r.integer("count", lo=1, hi=10000)
            step = np.array(r.vector("step_m", 3))
            r.close()
            step_ned = frame.to_ned(step)[0] - frame.origin
            copies = np.arange(count)[:, None] * step_ned[None, :]
            offsets = (offsets[:, None, :] + copies[None, :, :]).reshape(-1, 3)
        if len(offsets) > 100000:
            raise sec.error("repeat", raw, f"{what}: more than 100000 copies")
        return offsets

    def _layer(self, sec, what):
        if not sec.has("layer"):
            return None
        return sec.integer("layer", lo=0, hi=MAX_LAYER)

    def _add_polygon(self, sec, key, what, pts, rgb, texture, layer):
        if polygon_area(pts) < 1e-6:
            raise sec.error(key, pts.tolist(), f"{what}: the polygon has no area")
        n = polygon_normal(pts)
        dist = np.abs((pts - pts[0]) @ n)
        if dist.max() > PLANAR_TOL_M:
            raise sec.error(
                key, pts.tolist(), f"{what}: not planar ({dist.max():.2f} m off its plane)"
            )
        if layer is not None and abs(n[2]) < 0.999:
            raise sec.error("layer", layer, f"{what}: a layer needs a horizontal polygon")
        u, v = texture_axes(pts) if texture is not None else (None, None)
        origin = np.zeros(3) if texture is not None else None
        if texture is not None and abs(n[2]) < 0.999:
            origin = pts[0].copy()
        self.scene.polygons.append(
            Polygon(sec.data.get("name", ""), sec.prefix, pts, rgb, texture, layer, u, v, origin)
        )

    # ------------------------------------------------------------------ elements
    def _elements(self, sec, frame, group=""):
        for e in sec.sections("polygon"):
            what = self._what(e, "polygon")
            e.string("name", "")
            tex = self._texture_ref(e, "texture", what)
            rgb = self._colour(e, "color", what, tex)
            layer = self._layer(e, what)
            pts, _ = self._points(e, frame, what, 3)
            key = "points_m" if e.has("points_m") else "points_deg"
            for off in self._repeats(e, frame, what):
                self._add_polygon(e, key, what, pts + off, rgb, tex, layer)
            e.close()
        for e in sec.sections("line"):
            what = self._what(e, "line")
            e.string("name", "")
            rgb = self._colour(e, "color", what, None)
            pts, _ = self._points(e, frame, what, 2)
            if e.boolean("closed", False):
                pts = np.vstack([pts, pts[:1]])
            for off in self._repeats(e, frame, what):
                self.scene.lines.append(Line(e.data.get("name", ""), e.prefix, pts + off, rgb))
            e.close()
        for e in sec.sections("point"):
            what = self._what(e, "point")
            e.string("name", "")
            rgb = self._colour(e, "color", what, None)
            pos, _ = self._points(e, frame, what, 1, key="position")
            size = e.number("size_m", 1.0, lo=0.0, lo_open=True)
            for off in self._repeats(e, frame, what):
                self.scene.markers.append(
                    Marker(e.data.get("name", ""), e.prefix, pos[0] + off, rgb, size)
                )
            e.close()
        for e in sec.sections("box"):
            self._box(e, frame)
        for e in sec.sections("text"):
            self._text(e, frame)
        for e in sec.sections("terrain"):
            self._terrain(e, frame)
        for e in sec.sections("camera"):
            what = self._what(e, "camera")
            name = e.string("name")
            pos, _ = self._points(e, frame, what, 1, key="position")
            self.scene.cameras.append(Viewpoint(name, e.prefix, pos[0]))
            e.close()

    def _box(self, e, frame):
        what = self._what(e, "box")
        e.string("name", "")
        rgb = self._colour(e, "color", what, None)
        roof = (
            self._colour(e, "roof_color", what, None, default=None) if e.has("roof_color") else rgb
        )
        base, _ = self._points(e, frame, what, 1, key="center")
        size = e.vector("size_m", 3)
        if not all(s > 0.0 for s in size):
            raise e.error("size_m", list(size), f"{what}: sizes must be > 0")
        c, s = frame.rotated(e.number("heading_deg", 0.0))
        lx, ly, hz = 0.5 * size[0], 0.5 * size[1], size[2]
        corners = []
        for x, y in ((lx, ly), (lx, -ly), (-lx, -ly), (-lx, ly)):
            corners.append((x * c - y * s, x * s + y * c))
        corners = np.array(corners)
        offsets = self._repeats(e, frame, what)
        e.close()
        for off in offsets:
            b = base[0] + off
            bottom = np.column_stack([b[0] + corners[:, 0], b[1] + corners[:, 1], np.full(4, b[2])])
            top = bottom.copy()
            top[:, 2] -= hz
            name = e.data.get("name", "")
            self.scene.polygons.append(Polygon(name, e.prefix, top[::-1].copy(), roof))
            for i in range(4):
                j = (i + 1) % 4
                wall = np.array([bottom[i], bottom[j], top[j], top[i]])
                shade = 0.82 if i % 2 else 1.0  # two faces darker: a cheap sun
                tone = tuple(int(round(ch * shade)) for ch in rgb)
                self.scene.polygons.append(Polygon(name, e.prefix, wall, tone))

    def _text(self, e, frame):
        what = self._what(e, "text")
        e.string("name", "")
        rgb = self._colour(e, "color", what, None)
        text = e.string("text")
        for ch in text:
            if ch not in _SEGMENTS:
                raise e.error(
                    "text", text, f"{what}: no glyph for {ch!r} (known: {''.join(_SEGMENTS)})"
                )
        layer = self._layer(e, what)
        centre, _ = self._points(e, frame, what, 1, key="position")
        h = e.number("height_m", lo=0.0, lo_open=True)
        c, s = frame.rotated(e.number("heading_deg", 0.0))
        offsets = self._repeats(e, frame, what)
        e.close()
        w = h / 3.0
        gap = 0.5 * w
        total = len(text) * w + (len(text) - 1) * gap
        up = np.array([c, s])  # glyph "up" (NE plane)
        right = np.array([-s, c])  # reading direction: 90 deg right of up
        for off in offsets:
            c0 = centre[0] + off
            for i, ch in enumerate(text):
                u0 = -0.5 * total + i * (w + gap)
                for r in glyph_rects(ch, w, h):
                    quad = [(r[0], r[1]), (r[2], r[1]), (r[2], r[3]), (r[0], r[3])]
                    pts = []
                    for u, v in quad:
                        ne = c0[:2] + (u0 + u) * right + (v - 0.5 * h) * up
                        pts.append((ne[0], ne[1], c0[2]))
                    pts = np.array(pts)
                    if polygon_normal(pts)[2] > 0:
                        pts = pts[::-1].copy()
                    self.scene.polygons.append(
                        Polygon(e.data.get("name", ""), e.prefix, pts, rgb, None, layer)
                    )

    def _terrain(self, e, frame):
        what = self._what(e, "terrain")
        e.string("name", "")
        tex = self._texture_ref(e, "texture", what)
        rgb = self._colour(e, "color", what, tex)
        side = self._colour(e, "side_color", what, None, default="dirt")
        pts, _ = self._points(e, frame, what, 3)
        key = "points_m" if e.has("points_m") else "points_deg"
        if np.ptp(pts[:, 2]) > 1e-6:
            raise e.error(key, pts.tolist(), f"{what}: a terrain patch must be flat (one height)")
        offsets = self._repeats(e, frame, what)
        e.close()
        ground_d = self.h - self.scene.ground_h_m
        for off in offsets:
            top = pts + off
            if polygon_normal(top)[2] > 0:  # wind the top to face up (-d)
                top = top[::-1].copy()
            self._add_polygon(e, key, what, top, rgb, tex, None)
            h_msl = self.h - top[0, 2]
            if top[0, 2] < ground_d - 1e-6:  # above the ground plane: walls down to it
                k = len(top)
                for i in range(k):
                    j = (i + 1) % k
                    lo_i, lo_j = top[i].copy(), top[j].copy()
                    lo_i[2] = lo_j[2] = ground_d
                    wall = np.array([top[i], lo_i, lo_j, top[j]])
                    if polygon_area(wall) > 1e-6:
                        self.scene.polygons.append(
                            Polygon(e.data.get("name", ""), e.prefix, wall, side)
                        )
            self.scene.patches.append(
                Patch(e.data.get("name", ""), e.prefix, top[:, :2].copy(), float(h_msl))
            )


# ------------------------------------------------------------------ scenes near a place
def near(lat_deg, lon_deg, radius_m=30000.0):
    """The shipped scenery files whose reference point is within radius_m (names)."""
    out = []
    for name in available():
        try:
            data = load_toml(SCENERY_DIR / f"{name}.toml")
            ref = data["reference"]
            d = geodetic_to_local(ref["lat_deg"], ref["lon_deg"], 0.0, lat_deg, lon_deg, 0.0)
        except (ConfigError, KeyError, TypeError):
            continue
        if math.hypot(d[0], d[1]) <= radius_m:
            out.append(name)
    return out


def terrain(lat_deg, lon_deg, h_m, default_h_m, names=None, round_earth=False):
    """A ground-height function for a simulation's NED frame about (lat_deg, lon_deg,
    h_m): ``f(n_m, e_m) -> ground height MSL`` (scalars or arrays) from the terrain
    patches of ``names`` (default: the shipped scenes near the origin), else
    ``default_h_m`` (the scenario's ground height). For a landing-gear model."""
    names = near(lat_deg, lon_deg) if names is None else names
    scenes = [load(n).place(lat_deg, lon_deg, h_m, round_earth) for n in names]

    def ground_h_m(n_m, e_m):
        return ground_height_m(scenes, n_m, e_m, default_h_m)

    return ground_h_m
