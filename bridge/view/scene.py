"""Building the scene: the vehicles' and scenery's descriptions for the view, pose
geometry of a snapshot row (body axes, hinges, the pilot's eye, cameras) and the Meshcat
commands (three.js JSON objects, transforms, properties) that draw it. Functions only
(no process, socket or state); see the package docstring for the scene graph."""

import base64
import math
from pathlib import Path

import numpy as np

from bridge.view.shm import _field

SCENERY_RADIUS_M = 30000.0
NED_TO_ZUP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Meshcat's frame from NED: x = east, y = north, z = up (a proper rotation)."""


# ============================================================ descriptions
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


# ============================================================ pose geometry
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


def _py(f):
    """The plain Python function of a ``sitl.physics.jit.kernel`` (no compilation here)."""
    return getattr(f, "py_func", f)


def scene_frame(origin, a_m, f):
    """This scene's frame for :func:`bridge.view.remote.remote_row`: (ECEF of the origin
    (m), C_e2n at the origin (3 x 3), a_m, f); ``origin`` is (lat deg, lon deg, h m above
    the ellipsoid)."""
    from sitl.physics.environment import geodesy

    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    r0 = np.array(_py(geodesy.geodetic_to_ecef)(lat0, lon0, float(origin[2]), a_m, f))
    c0 = np.array(_py(geodesy.dcm_ecef_to_ned)(lat0, lon0)).reshape(3, 3)
    return r0, c0, float(a_m), float(f)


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


def _homogeneous(R):
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _span(vehicle):
    ys = [y for p in vehicle["parts"] for _, y, _ in p["points_m"]]
    return (max(ys) - min(ys)) if ys else 10.0
