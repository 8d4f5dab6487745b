"""The seed's out-the-window renderer (seed 5.2, "Output"), in NumPy, to an image.

Every step is the one the seed describes:

1. **Eye coordinates.** Each scenery point (NED, m) becomes ``p_E = C_n2e (p - eye)``: x
   along the line of sight, y to the right, z down as the pilot sees it
   (:func:`eye_coordinates`; for the pilot, the eye axes are the body axes).
2. **Clipping** (:func:`clip_segment`, :func:`clip_polygon`) in eye coordinates, before
   anything is projected, against the planes of the field of view: the near plane
   ``x = near`` (nothing at or behind the eye is ever projected), the four planes through
   the eye and the screen's edges (``|y| <= x w / (2 x_s)``, ``|z| <= x h / (2 x_s)``)
   and a far plane. Segments are clipped parametrically, polygons plane by plane
   (Sutherland-Hodgman); what is left projects inside the screen.
3. **Projection** onto the screen, eq. 97-98 (:func:`project`): ``y_S = x_s y_E / x_E``,
   ``z_S = x_s z_E / x_E``, lengths on the physical screen (a screen of ``width_m`` by
   ``height_m`` at ``x_s_m`` from the eye; :class:`Screen`), then pixels: the screen's
   centre is the image's centre, ``u = W/2 + y_S W / width_m``, ``v = H/2 + z_S H /
   height_m`` (continuous pixel coordinates: pixel (i, j) covers [i, i+1) x [j, j+1)).
4. **Painter's algorithm.** Polygons, segments and markers are drawn far to near: first
   the ground (the endless plane, then the ground overlays in layer order: grass,
   taxiways, runway, markings; each layer far to near), then every other element in
   decreasing distance from the eye to the centroid of its visible part.
5. **Filling** by the pixel-centre rule: a pixel is the polygon's when its centre is
   inside (even-odd; left edges in, right edges out). **Textured polygons** (the
   ground at least) are coloured per pixel: the pixel's line of sight meets the
   polygon's plane at a point whose texture coordinates pick a texel (perspective
   correct); where a texel is smaller than a pixel the texture fades to its mean colour
   (a poor man's mip-map, against shimmer).
6. **Lines** (wireframe) are drawn one pixel wide (DDA), **markers** as squares of their
   projected size (at least two pixels).

The sky is a gradient from the horizon colour to the zenith colour by the elevation of
each pixel's line of sight. :meth:`Renderer.png` writes a PNG (Pillow).
"""

import io
import math
from dataclasses import dataclass

import numpy as np

from sitl.runtime.scenery_file import Polygon, polygon_normal, texture_axes

NEAR_M = 0.5
FAR_M = 30000.0


# --------------------------------------------------------------------- transforms
def dcm_ned_to_body(roll_rad, pitch_rad, yaw_rad):
    """C_n2b (3 x 3; rows are the body axes in NED) for 3-2-1 Euler angles."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cp * cy, cp * sy, -sp],
            [sr * sp * cy - cr * sy, sr * sp * sy + cr * cy, sr * cp],
            [cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp],
        ]
    )


def eye_coordinates(points_ned, eye_ned, c_n2e):
    """Points (..., 3) NED to eye coordinates (x line of sight, y right, z down)."""
    return (np.asarray(points_ned, dtype=float) - np.asarray(eye_ned, dtype=float)) @ np.asarray(
        c_n2e
    ).T


def project(points_e, x_s):
    """Seed eq. 97-98: screen coordinates (y_S, z_S) of eye-coordinate points (x > 0)."""
    p = np.asarray(points_e, dtype=float)
    return x_s * p[..., 1] / p[..., 0], x_s * p[..., 2] / p[..., 0]


@dataclass
class Screen:
    """The physical screen: ``width_m`` x ``height_m`` at ``x_s_m`` from the eye, shown
    on ``width_px`` x ``height_px`` pixels (square pixels when the ratios agree)."""

    width_px: int
    height_px: int
    x_s_m: float = 0.6
    width_m: float = 0.693
    height_m: float = 0.52

    @classmethod
    def from_fov(cls, width_px, height_px, hfov_deg=60.0, x_s_m=0.6):
        width_m = 2.0 * x_s_m * math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width_px, height_px, x_s_m, width_m, width_m * height_px / width_px)

    def pixels(self, y_s, z_s):
        """Screen coordinates (m) to continuous pixel coordinates (u right, v down)."""
        u = 0.5 * self.width_px + np.asarray(y_s) * self.width_px / self.width_m
        v = 0.5 * self.height_px + np.asarray(z_s) * self.height_px / self.height_m
        return u, v

    def planes(self, near_m=NEAR_M, far_m=FAR_M):
        """The view volume as planes (a, b): a point p (eye coordinates) is inside when
        a . p + b >= 0 for every one; (6, 3) and (6,): near, left, right, top, bottom,
        far."""
        hw, hh, xs = 0.5 * self.width_m, 0.5 * self.height_m, self.x_s_m
        a = np.array(
            [
                [1.0, 0.0, 0.0],  # near: x >= near
                [hw, xs, 0.0],  # left: y >= -x hw / xs
                [hw, -xs, 0.0],  # right
                [hh, 0.0, xs],  # top: z >= -x hh / xs
                [hh, 0.0, -xs],  # bottom
                [-1.0, 0.0, 0.0],  # far: x <= far
            ]
        )
        b = np.array([-near_m, 0.0, 0.0, 0.0, 0.0, far_m])
        return a, b

    def rays(self):
        """Unit lines of sight (H, W, 3) in eye coordinates through the pixel centres."""
        u = np.arange(self.width_px) + 0.5
        v = np.arange(self.height_px) + 0.5
        y_s = (u - 0.5 * self.width_px) * self.width_m / self.width_px
        z_s = (v - 0.5 * self.height_px) * self.height_m / self.height_px
        yy, zz = np.meshgrid(y_s, z_s)
        d = np.stack([np.full_like(yy, self.x_s_m), yy, zz], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


# ----------------------------------------------------------------------- clipping
def clip_segment(p0, p1, planes):
    """The part of segment p0-p1 (eye coordinates) inside every plane, as (q0, q1), or
    None when nothing is visible (parametric clipping, Cyrus-Beck)."""
    a, b = planes
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    d0 = a @ p0 + b
    d1 = a @ p1 + b
    t0, t1 = 0.0, 1.0
    for f0, f1 in zip(d0, d1, strict=True):
        if f0 < 0.0 and f1 < 0.0:
            return None
        if f0 < 0.0:
            t0 = max(t0, f0 / (f0 - f1))
        elif f1 < 0.0:
            t1 = min(t1, f0 / (f0 - f1))
        if t0 > t1:
            return None
    d = p1 - p0
    return p0 + t0 * d, p0 + t1 * d


def clip_polygon(points, planes):
    """The part of a convex or concave planar polygon (k, 3; eye coordinates) inside
    every plane (Sutherland-Hodgman), (m, 3); empty (0, 3) when nothing is visible."""
    a, b = planes
    poly = np.asarray(points, dtype=float)
    for ai, bi in zip(a, b, strict=True):
        if len(poly) == 0:
            break
        f = poly @ ai + bi
        if np.all(f >= 0.0):
            continue
        if np.all(f < 0.0):
            return np.zeros((0, 3))
        out = []
        k = len(poly)
        for i in range(k):
            j = (i + 1) % k
            fi, fj = f[i], f[j]
            if fi >= 0.0:
                out.append(poly[i])
            if (fi >= 0.0) != (fj >= 0.0):
                t = fi / (fi - fj)
                out.append(poly[i] + t * (poly[j] - poly[i]))
        poly = np.array(out) if out else np.zeros((0, 3))
    return poly if len(poly) >= 3 else np.zeros((0, 3))


# ---------------------------------------------------------------------- rasterising
def polygon_mask(uv, width, height):
    """Pixels whose centres are inside the polygon uv (k, 2; pixel coordinates), by the
    even-odd rule (a centre on a left edge is in, on a right edge out). Returns (r0, c0,
    mask) with mask a boolean array for rows r0.. and columns c0.., or None."""
    uv = np.asarray(uv, dtype=float)
    if len(uv) < 3:
        return None
    r0 = max(0, int(math.floor(uv[:, 1].min() - 0.5)))
    r1 = min(height, int(math.ceil(uv[:, 1].max() + 0.5)))
    c0 = max(0, int(math.floor(uv[:, 0].min() - 0.5)))
    c1 = min(width, int(math.ceil(uv[:, 0].max() + 0.5)))
    if r1 <= r0 or c1 <= c0:
        return None
    yc = np.arange(r0, r1) + 0.5
    u0, v0 = uv[:, 0], uv[:, 1]
    u1, v1 = np.roll(u0, -1), np.roll(v0, -1)
    keep = v0 != v1
    u0, v0, u1, v1 = u0[keep], v0[keep], u1[keep], v1[keep]
    below0 = v0[None, :] <= yc[:, None]
    below1 = v1[None, :] <= yc[:, None]
    cross = below0 != below1  # (rows, edges)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = u0[None, :] + (yc[:, None] - v0[None, :]) * (u1 - u0)[None, :] / (v1 - v0)[None, :]
    rr, ee = np.nonzero(cross)
    cols = np.ceil(xc[rr, ee] - 0.5).astype(np.int64) - c0  # first centre >= crossing
    cols = np.clip(cols, 0, c1 - c0)
    acc = np.zeros((r1 - r0, c1 - c0 + 1), dtype=np.int32)
    np.add.at(acc, (rr, cols), 1)
    mask = (np.cumsum(acc, axis=1)[:, : c1 - c0] & 1).astype(bool)
    if not mask.any():
        return None
    return r0, c0, mask


def line_pixels(u0, v0, u1, v1, width, height):
    """Pixels (rows, cols) of a one-pixel line between two pixel-coordinate points."""
    n = int(max(abs(u1 - u0), abs(v1 - v0))) + 1
    t = np.linspace(0.0, 1.0, n + 1)
    cols = np.floor(u0 + t * (u1 - u0)).astype(np.int64)
    rows = np.floor(v0 + t * (v1 - v0)).astype(np.int64)
    ok = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    return rows[ok], cols[ok]


# ------------------------------------------------------------------------ renderer
@dataclass
class Item:
    """One thing to draw, in painter's order: ``kind`` polygon | line | marker."""

    kind: str
    name: str
    depth_m: float
    order: tuple
    data: object


class Renderer:
    """Draws placed scenes (``sitl.runtime.scenery_file.Scene.place``) as the seed describes.

    ``render(eye_ned, c_n2e)`` returns an (H, W, 3) uint8 image; ``extra`` polygons
    (``sitl.runtime.scenery_file.Polygon``, e.g. other airplanes) are drawn with the objects.
    """

    def __init__(self, scenes, screen, near_m=NEAR_M, far_m=FAR_M):
        self.scenes = list(scenes)
        self.screen = screen
        self.near_m = near_m
        self.far_m = far_m
        self.planes = screen.planes(near_m, far_m)
        self._rays = screen.rays()
        first = self.scenes[0] if self.scenes else None
        self.sky_rgb = np.array(first.sky_rgb if first else (127, 176, 230), dtype=float)
        self.horizon_rgb = np.array(first.horizon_rgb if first else (207, 224, 240), dtype=float)
        self.polygons = [p for s in self.scenes for p in s.polygons]
        self.lines = [ln for s in self.scenes for ln in s.lines]
        self.markers = [m for s in self.scenes for m in s.markers]
        if first is not None:
            self.ground = (
                first.ground_h_m,
                first.origin[2] if first.origin else first.h_m,
                first.ground_rgb,
                first.ground_texture,
            )
        else:
            self.ground = None
        # all polygon vertices at once, for the trivial accept/reject test
        if self.polygons:
            self._verts = np.concatenate([p.points for p in self.polygons])
            self._starts = np.cumsum([0] + [len(p.points) for p in self.polygons[:-1]])
        else:
            self._verts = np.zeros((0, 3))
            self._starts = np.zeros(0, dtype=np.int64)

    # ----------------------------------------------------------------- draw list
    def _ground_polygon(self, eye):
        if self.ground is None:
            return None
        ground_h, origin_h, rgb, tex = self.ground
        d = origin_h - ground_h
        r = self.far_m
        n, e = eye[0], eye[1]
        pts = np.array([[n + r, e - r, d], [n + r, e + r, d], [n - r, e + r, d], [n - r, e - r, d]])
        u, v = texture_axes(pts)
        return Polygon("ground", "ground", pts, rgb, tex, -1, u, v, np.zeros(3))

    def draw_list(self, eye_ned, c_n2e, extra=()):
        """Everything visible, clipped, in the order it is drawn (painter's)."""
        eye = np.asarray(eye_ned, dtype=float)
        c = np.asarray(c_n2e, dtype=float)
        a, b = self.planes
        items = []

        def add_polygon(poly, pe):
            clipped = clip_polygon(pe, self.planes)
            if len(clipped) == 0:
                return
            depth = float(np.linalg.norm(clipped.mean(axis=0)))
            if poly.layer is not None:
                order = (0, poly.layer, -depth)
            else:
                order = (1, 0, -depth)
            items.append(Item("polygon", poly.name, depth, order, (poly, clipped)))

        ground = self._ground_polygon(eye)
        if ground is not None:
            add_polygon(ground, eye_coordinates(ground.points, eye, c))
        if len(self._verts):
            ve = eye_coordinates(self._verts, eye, c)
            f = ve @ a.T + b  # (n, 6)
            worst = np.minimum.reduceat(f, self._starts, axis=0)
            best = np.maximum.reduceat(f, self._starts, axis=0)
            out = np.any(best < 0.0, axis=1)  # every vertex outside one plane
            ends = np.append(self._starts[1:], len(self._verts))
            for i in np.nonzero(~out)[0]:
                poly = self.polygons[i]
                pe = ve[self._starts[i] : ends[i]]
                if np.all(worst[i] >= 0.0):  # wholly inside: no clipping needed
                    depth = float(np.linalg.norm(pe.mean(axis=0)))
                    order = (0, poly.layer, -depth) if poly.layer is not None else (1, 0, -depth)
                    items.append(Item("polygon", poly.name, depth, order, (poly, pe)))
                else:
                    add_polygon(poly, pe)
        for poly in extra:
            add_polygon(poly, eye_coordinates(poly.points, eye, c))
        for ln in self.lines:
            pe = eye_coordinates(ln.points, eye, c)
            for k in range(len(pe) - 1):
                seg = clip_segment(pe[k], pe[k + 1], self.planes)
                if seg is None:
                    continue
                depth = float(np.linalg.norm(0.5 * (seg[0] + seg[1])))
                items.append(Item("line", ln.name, depth, (1, 0, -depth), (ln.rgb, seg)))
        for m in self.markers:
            pe = eye_coordinates(m.position, eye, c)
            if np.all(a @ pe + b >= 0.0):
                depth = float(np.linalg.norm(pe))
                items.append(Item("marker", m.name, depth, (1, 0, -depth), (m, pe)))
        items.sort(key=lambda it: it.order)
        return items

    # --------------------------------------------------------------------- drawing
    def render(self, eye_ned, c_n2e, extra=()):
        eye = np.asarray(eye_ned, dtype=float)
        c = np.asarray(c_n2e, dtype=float)
        s = self.screen
        img = self._sky(c)
        for it in self.draw_list(eye, c, extra):
            if it.kind == "polygon":
                poly, pe = it.data
                self._fill(img, poly, pe, eye, c)
            elif it.kind == "line":
                rgb, (q0, q1) = it.data
                u0, v0 = s.pixels(*project(q0, s.x_s_m))
                u1, v1 = s.pixels(*project(q1, s.x_s_m))
                rows, cols = line_pixels(
                    float(u0), float(v0), float(u1), float(v1), *img.shape[1::-1]
                )
                img[rows, cols] = rgb
            else:
                m, pe = it.data
                u, v = s.pixels(*project(pe, s.x_s_m))
                half = max(1.0, 0.5 * m.size_m * s.x_s_m / pe[0] * s.width_px / s.width_m)
                r0, r1 = int(max(0, v - half)), int(min(s.height_px, v + half))
                c0, c1 = int(max(0, u - half)), int(min(s.width_px, u + half))
                img[r0 : max(r1, r0 + 1), c0 : max(c1, c0 + 1)] = m.rgb
        return img

    def png(self, eye_ned, c_n2e, extra=()):
        """The rendered view as PNG bytes."""
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(self.render(eye_ned, c_n2e, extra), "RGB").save(buf, format="PNG")
        return buf.getvalue()

    def _sky(self, c):
        d_ned = self._rays @ c  # (H, W, 3): each ray in NED (C_e2n = C_n2e^T)
        up = np.clip(-d_ned[..., 2] * 2.5, 0.0, 1.0)[..., None]
        img = self.horizon_rgb + (self.sky_rgb - self.horizon_rgb) * up
        return img.astype(np.uint8)

    def _fill(self, img, poly, pe, eye, c):
        s = self.screen
        u, v = s.pixels(*project(pe, s.x_s_m))
        got = polygon_mask(np.column_stack([u, v]), s.width_px, s.height_px)
        if got is None:
            return
        r0, c0, mask = got
        h, w = mask.shape
        view = img[r0 : r0 + h, c0 : c0 + w]
        if poly.texture is None:
            view[mask] = poly.rgb
            return
        tex = poly.texture
        rays = self._rays[r0 : r0 + h, c0 : c0 + w][mask] @ c  # NED unit rays
        normal = polygon_normal(poly.points)
        denom = rays @ normal
        denom = np.where(np.abs(denom) < 1e-9, 1e-9, denom)
        dist = ((poly.points[0] - eye) @ normal) / denom  # along the unit ray, m
        hit = eye + dist[:, None] * rays
        rel = hit - poly.origin
        tu = rel @ poly.u_axis / tex.size_m[0]
        tv = rel @ poly.v_axis / tex.size_m[1]
        th, tw = tex.image.shape[:2]
        col = np.floor(tu * tw).astype(np.int64) % tw
        row = (-np.floor(tv * th).astype(np.int64) - 1) % th
        texel = tex.image[row, col].astype(float)
        pixel_angle = s.width_m / s.width_px / s.x_s_m
        footprint = np.abs(dist) * pixel_angle / np.maximum(np.abs(denom), 0.05)
        fade = np.clip((footprint / (tex.size_m[0] / tw) - 1.0) / 4.0, 0.0, 1.0)[:, None]
        mean = np.array(tex.mean_rgb, dtype=float)
        view[mask] = (texel * (1.0 - fade) + mean * fade).astype(np.uint8)


# ------------------------------------------------------------------------ snapshot
DEFAULT_EYE_B_M = (0.0, -0.3, -0.25)
"""The pilot's eye in body axes about the vehicle's geometry reference point (left
seat, a little below a high wing); ``sitl snapshot --eye-m`` changes it."""
