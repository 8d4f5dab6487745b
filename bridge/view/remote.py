"""Vehicles from other processes over Zenoh (the package docstring's "Vehicles from
other processes"): on the simulation side, what the view process needs to join the
simulator's network (:func:`zenoh_join`); in the view process, the client session that
keeps their latest states (:class:`RemoteFeed`), a published state as a snapshot row in
this scene's frame (:func:`remote_row`), their outlines and colours."""

import json
import math
import queue
import re
import threading
import time

import numpy as np

from bridge.view.scene import _py, _vehicle_specs_from
from bridge.view.shm import FIELDS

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


def _num(msg, name):
    v = msg.get(name)
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {v!r}: not a number") from None


def remote_row(msg, frame):
    """A published ``state`` message (dict; ``bridge.zenoh_bridge.STATE_FIELDS``) as a
    snapshot row (``FIELDS``) in this scene's frame (:func:`bridge.view.scene.scene_frame`).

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
    liveliness changes, and fetches its outline through ``info`` (see the package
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
    """A vehicle from another process as drawn here (see the package docstring)."""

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
