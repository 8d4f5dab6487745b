"""Zenoh endpoint: state streams, remote control, services and liveliness per vehicle.

Key expressions
---------------
Every vehicle ``<vehicle>`` (its scenario name) of a simulator process ``<sim>`` (``--sim-name``,
default ``<hostname>-<pid>``; both reduced to ``[A-Za-z0-9_.-]``) lives under
``sitl/<sim>/<vehicle>/``:

============================  ==========  ============================================
key                           kind        what
============================  ==========  ============================================
``state``                     publish     true state (``STATE_FIELDS``), 50 Hz
``sensors/<name>``            publish     ``imu``, ``mag``, ``baro``, ``airspeed``,
                                          ``rangefinder`` (10 Hz), ``gps`` (each new fix)
``controls``                  publish     the controls in use and their source, 10 Hz
``status``                    publish     mode, paused, status bits, domain events,
                                          failures, drop counters, recent events, 2 Hz
``cmd/controls``              subscribe   normalised controls, sequence number, time
``info``                      queryable   vehicle, schema and its version, units, keys
``params``                    queryable   get and set the simulator's parameters
``cmd/<command>``             queryable   ``reset``, ``pause``, ``resume``, ``step``,
                                          ``wind``, ``fail``, ``clear``, ``controls``
``alive``                     liveliness  a token while the vehicle exists
============================  ==========  ============================================

Rates are wall-clock Hz (``--zenoh-rate KEY=HZ``, KEY one of ``state``, ``sensors``,
``sensors/<name>``, ``controls``, ``status``; 0 turns a stream off), at most one
publication per loop frame. ``reset``, ``pause``, ``resume``, ``step``, ``wind`` and the
parameters act on the whole simulator (all its vehicles share one clock and one
atmosphere), whichever vehicle's key is used; ``fail``, ``clear`` and ``controls`` act on
the vehicles whose keys match.

Schema (version ``SCHEMA_VERSION``; ``info`` gives it with every field list and unit)
---------------------------------------------------------------------------------
Encodings are chosen through Zenoh's encoding field: ``application/json;sitl/1`` (the
default; ``--zenoh-encoding json``) or ``application/octet-stream;sitl/1`` (``binary``).
A payload received as ``zenoh/bytes`` (no encoding given) is binary when it starts with
``MAGIC``, JSON otherwise; the JSON and text encodings (``application/json``,
``text/json``, ``text/json5``, ``text/plain``, ``zenoh/string``) are read as JSON with
or without the ``;sitl/1`` suffix; any other encoding, or a ``sitl/N`` schema suffix
with another N, is refused. JSON messages are objects with ``"schema": 1``; values are SI with the
unit in the name (NaN is sent as ``null``).

- ``state``: ``sim``, ``vehicle`` and ``STATE_FIELDS``: ``t_s`` (simulated time),
  ``step`` (physics steps), ``frame`` (loop frames run), ``wall_time_s`` (Unix time of
  the publication), then ``sitl.physics.dynamics.OUTPUT_COLUMNS`` (geodetic, ECEF and local
  position, NED velocity, Euler angles, body rates, air data, wind, forces, surfaces,
  engine, fuel, mass, weight on wheels) and ``q0..q3`` (quaternion body to NED, scalar
  first).
- ``sensors/<name>``: ``t_s`` and ``SENSOR_FIELDS[name]``: the readings of
  ``sitl.physics.sensors`` (noise, bias, lag, GPS latency) when that module is there, else the
  true values.
- ``controls``: ``t_s``, ``source`` (the arbiter's winning source or null), ``seq``,
  ``applied_step``, ``applied_wall_s`` (the last ``cmd/controls`` taken for this
  vehicle: its sequence number, the physics step that first used it and the Unix time
  just before that step; -1 / null before any), ``controls`` ({name: value} of every
  ``sitl.physics.controls.NAMES``), ``failures`` (JSON only).
- ``cmd/controls``: ``{"schema": 1, "seq": N, "time": UNIX_S, "controls": {name: value},
  "client": "id"}`` (``time`` and ``client`` optional). Names are those of
  ``sitl.physics.controls.NAMES``, values in ``sitl.physics.controls.RANGES`` (sign
  convention there: pitch +1 stick back). Controls not given keep their value. The
  controls go to the arbiter as source ``zenoh`` (priority 20, below autopilot and
  MAVLink): a client that stops sending for ``--control-timeout`` (1 s) loses control
  (stick neutral, throttle held), so send at least a few times a second. A ``seq`` not
  above the last one taken from the same ``client`` is stale and dropped, except 0 (a
  client that restarted).
- Binary (little-endian): ``HEADER`` (``MAGIC``, schema version u16, kind u16), then for
  ``state``, ``sensors/<name>`` and ``controls`` the float64 values of
  ``info["fields"][key]`` in that order (``controls``: ``source`` is the source's
  priority, 0 for none, then ``sitl.physics.controls`` values by index); for
  ``cmd/controls`` ``CMD_CONTROLS`` (seq i64, time f64 (NaN: none), mask u64 (bit i:
  control index i given)) and NU float64 values.
- ``status``, ``info``, ``params`` and command replies are JSON whatever the encoding.

Queries
-------
Arguments come from the selector's parameters (``.../cmd/step?n=10``) and/or a JSON
payload object (with ``"schema": 1``); a reply is JSON, an error reply
(``reply_err``) a JSON ``{"schema": 1, "error": "..."}`` naming the problem.

- ``info``: ``vehicle``, ``sim``, ``model``, ``vehicle_file`` (the vehicle file's name
  without ``.toml``, as ``sitl.runtime.vehicle_file.resolve`` takes it; null when unknown),
  ``schema``, ``encodings``, ``keys``, ``fields`` (per key), ``units`` (per field),
  ``controls`` (name: [min, max]), ``rates_hz``, ``dt_s``, ``commands``, ``failures``,
  ``params``.
- ``params``: no argument: every parameter (value, doc, min, max, writable); ``?NAME``
  (or ``{"get": [NAME, ...]}``): those; ``?NAME=VALUE`` (or ``{"set": {NAME: VALUE}}``):
  set them, all or none, replying with the values in force. The parameters are the
  MAVLink endpoint's (``bridge.mavlink.PARAM_NAMES``: SIM_WIND_SPD, SIM_WIND_DIR, ...,
  the same objects when that endpoint runs), written between two physics steps.
- ``cmd/reset``, ``cmd/pause``, ``cmd/resume``, ``cmd/step`` (``n``: steps, default 1;
  normally while paused): the reply comes once the loop has done it, with ``t_s``,
  ``step`` and ``paused``.
- ``cmd/wind``: ``speed_mps``, ``from_deg`` (true, the direction it blows from),
  ``up_mps``, any of them (SIM_WIND_SPD, SIM_WIND_DIR, SIM_WIND_UP).
- ``cmd/fail``: ``failure`` = ``engine`` (engine out: the magnetos forced off and the
  starter released), ``surface`` (``surface`` = ``elevator``, ``aileron``, ``rudder``
  or ``flaps`` stuck: its control and trim pinned at their present values or at
  ``value``, normalised), ``sensor`` (``sensor`` = a ``SENSOR_FIELDS`` name, ``mode`` =
  ``dead``: it stops publishing, or ``frozen``: it repeats its last reading). Anything
  else is an error reply naming it. ``cmd/clear`` (``failure``: one kind, default all)
  removes failures; a reset removes them all.
- ``cmd/controls``: as the publication, with a reply (``seq``, ``accepted``).

Bad input
---------
Every ``cmd/controls`` publication is counted in ``received`` and is either accepted or
dropped with one reason of ``REASONS``: ``malformed`` (not JSON / wrong binary size /
not an object), ``encoding`` (unsupported encoding), ``schema`` (missing or other
version), ``unknown_vehicle``, ``unknown_control``, ``bad_value`` (NaN, infinite, not a
number, a ``client`` id over MAX_CLIENT_ID characters), ``out_of_range``, ``stale``,
``overflow`` (MAX_INBOX controls already wait for the next frame). The last ``seq`` is
kept for the MAX_CLIENTS x vehicles most recently heard ``client`` ids. ``status``
carries the counters and the last error; a log line sums them up at most every
``RX_REPORT_S`` while they grow. A bad
query gets an error reply with the same wording. Nothing a client sends can stop the
simulator: a handler that fails is counted (``handler_errors``) and answered with an
error.

Configuration
-------------
Peer mode, multicast scouting off, listening on ``DEFAULT_ENDPOINT``
(``tcp/127.0.0.1:7447``); when that port is taken and ``--zenoh-listen`` was not
given, the simulator joins whoever holds it (connects to it) and listens on a free
loopback port, so several simulators on one machine form one network with no option.
``--zenoh-connect tcp/HOST:7447`` (repeatable) joins a router or another peer;
``--zenoh-listen ENDPOINT`` (repeatable, ``off`` for none); ``--zenoh-mode``;
``--zenoh-config FILE`` is Zenoh's own configuration file (JSON5), taken as it is apart
from the options given on the command line: TLS (``transport/link/tls``) and
user/password authentication (``transport/auth/usrpwd``) go there, or one key at a time
with ``--zenoh-option KEY=JSON5``. ``--no-zenoh`` turns the endpoint off.

A listener reachable from other machines (an address that is not loopback) needs a
lock: a ``tls/`` (or ``quic/``) endpoint, whose certificate Zenoh's TLS settings give,
or user/password authentication with a dictionary of accepted users
(``transport/auth/usrpwd/dictionary_file``). Without one the endpoint refuses to start
unless ``--insecure`` is given. ``docker/make_secrets.sh`` makes both (keys never
committed).
"""

import argparse
import atexit
import collections
import ipaddress
import json
import math
import os
import queue
import re
import socket
import struct
import sys
import threading
import time
import traceback

import numpy as np
import zenoh

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import frames
from sitl.physics import sensors as SN
from sitl.physics import state as S
from sitl.runtime.failures import SENSOR_MODES, SURFACES, FailureError
from sitl.runtime.loop import PRIORITIES, SEV_INFO, SEV_NOTICE, SEV_WARNING, SOURCE_ZENOH

try:
    import msgspec

    def _enc_hook(obj):
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        raise NotImplementedError(f"cannot encode {type(obj).__name__}")

    _json_encode = msgspec.json.Encoder(enc_hook=_enc_hook).encode
    _json_decoder = msgspec.json.Decoder()
    _JSON_ERRORS = (msgspec.DecodeError, UnicodeDecodeError, RecursionError)  # too deep

    def _json_decode(data):
        return _json_decoder.decode(data)

except ImportError:  # pragma: no cover - msgspec is a dependency; this is a fallback
    import json

    def _json_encode(obj):
        return json.dumps(obj, separators=(",", ":"), default=lambda o: o.tolist()).encode()

    _json_decode = json.loads
    _JSON_ERRORS = (ValueError, UnicodeDecodeError, RecursionError)

SCHEMA_VERSION = 1
SCHEMA_TAG = f"sitl/{SCHEMA_VERSION}"
PREFIX = "sitl"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
FREE_LOOPBACK_ENDPOINT = "tcp/127.0.0.1:0"
ENC_JSON = zenoh.Encoding.APPLICATION_JSON.with_schema(SCHEMA_TAG)
ENC_BINARY = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(SCHEMA_TAG)
ENCODINGS = {"json": str(ENC_JSON), "binary": str(ENC_BINARY)}
MAGIC = b"SITL"
HEADER = struct.Struct("<4sHH")
CMD_CONTROLS = struct.Struct("<qdQ")
KIND_STATE = 1
KIND_CONTROLS = 2
KIND_CMD_CONTROLS = 3
KIND_SENSOR_BASE = 16
RX_REPORT_S = 5.0
LATENCY_SAMPLES = 10000
EVENTS_KEPT = 20
MAX_STEP_COMMAND = 1_000_000

DEFAULT_RATES_HZ = {"state": 50.0, "sensors": 10.0, "controls": 10.0, "status": 2.0}
STATE_FIELDS = ("t_s", "step", "frame", "wall_time_s", *D.OUTPUT_COLUMNS, "q0", "q1", "q2", "q3")
SENSOR_FIELDS = {
    "imu": ("ax_mps2", "ay_mps2", "az_mps2", "p_radps", "q_radps", "r_radps"),
    "mag": ("mx_gauss", "my_gauss", "mz_gauss"),
    "baro": ("p_pa", "T_K", "pressure_alt_m"),
    "airspeed": ("diff_pa", "ias_mps"),
    "rangefinder": ("distance_m",),
    "gps": (
        "fix",
        "lat_deg",
        "lon_deg",
        "h_msl_m",
        "vn_mps",
        "ve_mps",
        "vd_mps",
        "sats",
        "hdop",
        "vdop",
        "t_fix_s",
    ),
}
"""Fields of each ``sensors/<name>`` message after ``t_s``. The IMU's specific force and
inertial body rates are in body axes; the rangefinder reads -1 when it has no return."""
SENSORS = tuple(SENSOR_FIELDS)
CONTROL_NAMES = tuple(sorted(C.NAMES, key=C.NAMES.get))
CONTROLS_FIELDS = ("t_s", "source", "seq", "applied_step", "applied_wall_s", *CONTROL_NAMES)
SOURCE_CODES = {None: 0, **PRIORITIES}
COMMANDS = ("reset", "pause", "resume", "step", "wind", "fail", "clear", "controls")
REASONS = (
    "malformed",
    "encoding",
    "schema",
    "unknown_vehicle",
    "unknown_control",
    "bad_value",
    "out_of_range",
    "stale",
    "overflow",
)

MAX_CLIENTS = 64
"""Per vehicle of the simulator, the (vehicle, ``client`` id) pairs whose last ``seq`` is
remembered (the least recently heard is forgotten first: an id is the sender's to
choose)."""
MAX_INBOX = 1000
"""Controls queued for the loop at most; more before the next frame are dropped
(``overflow``)."""
MAX_CLIENT_ID = 64
"""Characters of a ``client`` id at most."""

_UNIT_SUFFIXES = (
    ("_mps2", "m/s^2"),
    ("_radps", "rad/s"),
    ("_kgpm3", "kg/m^3"),
    ("_kgps", "kg/s"),
    ("_mps", "m/s"),
    ("_deg", "deg"),
    ("_inhg", "inHg"),
    ("_gauss", "gauss"),
    ("_pa", "Pa"),
    ("_nm", "N m"),
    ("_kg", "kg"),
    ("_K", "K"),
    ("_m", "m"),
    ("_n", "N"),
    ("_w", "W"),
    ("_s", "s"),
)
_UNITS = {
    "step": "steps",
    "frame": "frames",
    "mach": "1",
    "throttle": "1 (0..1)",
    "rpm": "rev/min",
    "engine_mode": "sitl.physics.propulsion mode",
    "wow": "bit mask (bit k: contact k on the ground)",
    "fix": "0 none yet, 1 no fix, 3 3D fix",
    "sats": "satellites",
    "hdop": "1",
    "vdop": "1",
    "source": "name (JSON) / priority, 0 none (binary)",
    "seq": "1",
    **{f"q{i}": "1" for i in range(4)},
}


def unit_of(name):
    """The unit of a field, from its name (``_mps`` m/s, ``_deg`` deg, ...)."""
    if name in _UNITS:
        return _UNITS[name]
    if name in C.NAMES:
        lo, hi = C.RANGES[C.NAMES[name]]
        return f"{'kg' if name == 'payload_kg' else '1'} ({lo:g}..{hi:g})"
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return "1"


def chunk(name):
    """``name`` as one key-expression chunk: characters outside [A-Za-z0-9_.-] become _."""
    out = re.sub(r"[^A-Za-z0-9_.\-]", "_", str(name))
    return out or "_"


def default_sim_name():
    return chunk(f"{socket.gethostname()}-{os.getpid()}")


def _clean_error(e):
    """A Zenoh error's text without the Rust source locations."""
    return re.sub(r" at /\S+?\.rs:\d+\.?", "", str(e)).strip()


class ZenohError(ValueError):
    """The endpoint cannot start: bad options, or the session does not open."""


class BadInput(ValueError):
    """A message or query that is refused: ``reason`` (one of ``REASONS``) and a text."""

    def __init__(self, reason, text):
        super().__init__(text)
        self.reason = reason


# ---------------------------------------------------------------------- encoding
def encoding_kind(encoding):
    """'json', 'binary' or 'sniff' for a Zenoh encoding; BadInput for others."""
    text = str(encoding) if encoding is not None else "zenoh/bytes"
    base, _, schema = text.partition(";")
    if schema.startswith("sitl/") and schema != SCHEMA_TAG:
        raise BadInput(
            "schema", f"encoding {text!r}: schema {schema} (this simulator speaks {SCHEMA_TAG})"
        )
    if base in ("application/json", "text/json", "text/json5", "text/plain", "zenoh/string"):
        return "json"
    if base == "application/octet-stream":
        return "binary"
    if base == "zenoh/bytes":
        return "sniff"
    raise BadInput(
        "encoding",
        f"unsupported encoding {text!r} (use {ENCODINGS['json']} or {ENCODINGS['binary']})",
    )


def decode_json_object(data):
    """A JSON payload -> dict with the right schema version; BadInput otherwise."""
    try:
        obj = _json_decode(bytes(data))
    except _JSON_ERRORS as e:
        raise BadInput("malformed", f"not valid JSON: {e}") from None
    if not isinstance(obj, dict):
        raise BadInput("malformed", f"expected a JSON object, got {type(obj).__name__}")
    check_schema(obj.get("schema", None))
    return obj


def check_schema(version):
    if version is None:
        raise BadInput("schema", f'missing "schema" (this simulator speaks {SCHEMA_VERSION})')
    if isinstance(version, bool) or not isinstance(version, (int, float)):
        raise BadInput("schema", f"schema version {version!r} is not a number")
    if version != SCHEMA_VERSION:
        raise BadInput(
            "schema",
            f"schema version {version!r} not supported (this simulator speaks {SCHEMA_VERSION})",
        )


def pack_binary(kind, values):
    """HEADER + float64 values."""
    return HEADER.pack(MAGIC, SCHEMA_VERSION, kind) + np.asarray(values, "<f8").tobytes()


def unpack_header(data):
    if len(data) < HEADER.size:
        raise BadInput("malformed", f"binary payload of {len(data)} bytes: shorter than a header")
    magic, version, kind = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise BadInput("malformed", f"binary payload without the {MAGIC!r} header")
    if version != SCHEMA_VERSION:
        raise BadInput(
            "schema",
            f"schema version {version} not supported (this simulator speaks {SCHEMA_VERSION})",
        )
    return kind


def unpack_binary(data, fields):
    """A binary publication (state, sensors, controls) -> (kind, {field: value})."""
    kind = unpack_header(data)
    n = (len(data) - HEADER.size) // 8
    if n != len(fields) or (len(data) - HEADER.size) % 8:
        raise BadInput(
            "malformed",
            f"binary payload of {len(data)} bytes: expected {HEADER.size + 8 * len(fields)}",
        )
    vals = np.frombuffer(data, "<f8", offset=HEADER.size)
    return kind, dict(zip(fields, vals.tolist(), strict=True))


def encode_cmd_controls(values, seq, t=None, encoding="json", client=None):
    """A ``cmd/controls`` payload and its encoding: values {name: number}."""
    if encoding == "binary":
        mask, row = 0, np.zeros(C.NU)
        for name, v in values.items():
            i = C.NAMES[name]
            mask |= 1 << i
            row[i] = v
        t = math.nan if t is None else float(t)
        head = HEADER.pack(MAGIC, SCHEMA_VERSION, KIND_CMD_CONTROLS)
        return head + CMD_CONTROLS.pack(int(seq), t, mask) + row.astype("<f8").tobytes(), ENC_BINARY
    msg = {"schema": SCHEMA_VERSION, "seq": int(seq), "controls": dict(values)}
    if t is not None:
        msg["time"] = float(t)
    if client is not None:
        msg["client"] = str(client)
    return _json_encode(msg), ENC_JSON


def decode_cmd_controls(data, encoding):
    """A ``cmd/controls`` payload -> (values {name: float}, seq, time or None, client).

    BadInput names the problem: malformed, schema, unknown_control, bad_value,
    out_of_range. Every value must be finite and inside ``sitl.physics.controls.RANGES``."""
    data = bytes(data)
    kind = encoding_kind(encoding)
    if kind == "sniff":
        kind = "binary" if data[:4] == MAGIC else "json"
    if kind == "binary":
        if unpack_header(data) != KIND_CMD_CONTROLS:
            raise BadInput("malformed", "binary payload is not a cmd/controls message")
        size = HEADER.size + CMD_CONTROLS.size + 8 * C.NU
        if len(data) != size:
            raise BadInput(
                "malformed", f"binary cmd/controls of {len(data)} bytes: expected {size}"
            )
        seq, t, mask = CMD_CONTROLS.unpack_from(data, HEADER.size)
        row = np.frombuffer(data, "<f8", offset=HEADER.size + CMD_CONTROLS.size)
        if mask >> C.NU:
            raise BadInput("unknown_control", f"mask 0x{mask:x} has bits above control {C.NU - 1}")
        raw = {CONTROL_NAMES[i]: float(row[i]) for i in range(C.NU) if mask >> i & 1}
        t = None if math.isnan(t) else t
        client = ""
    else:
        obj = decode_json_object(data)
        seq = obj.get("seq", None)
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**63:
            # the binary form's i64: one range for both encodings
            raise BadInput("malformed", f'"seq" must be an integer in 0..2**63-1, got {seq!r}')
        t = obj.get("time", None)
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float))):
            raise BadInput("bad_value", f'"time" must be a number (Unix time, s), got {t!r}')
        raw = obj.get("controls", None)
        if not isinstance(raw, dict):
            raise BadInput(
                "malformed",
                f'"controls" must be an object {{name: value}}, got {type(raw).__name__}',
            )
        client = obj.get("client", "")
        if not isinstance(client, str):
            raise BadInput("malformed", f'"client" must be a string, got {client!r}')
        if len(client) > MAX_CLIENT_ID:
            raise BadInput(
                "bad_value", f'"client" is {len(client)} characters long (at most {MAX_CLIENT_ID})'
            )
        unknown = sorted(set(obj) - {"schema", "seq", "time", "controls", "client"})
        if unknown:
            raise BadInput("malformed", f"unknown field(s) {', '.join(unknown)}")
    if t is not None and not 0.0 <= t <= MAX_UNIX_S:
        raise BadInput("out_of_range", f'"time" = {t!r}: expected Unix time, s, in 0..2**32')
    values = check_controls(raw)
    return values, seq, t, client


MAX_UNIX_S = float(2**32)
"""Latest sender time a control message may carry (2106): the latency it gives is kept."""


def check_controls(raw):
    values = {}
    for name, v in raw.items():
        if name not in C.NAMES:
            raise BadInput(
                "unknown_control", f"unknown control {name!r} (known: {', '.join(CONTROL_NAMES)})"
            )
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise BadInput("bad_value", f"control {name} = {v!r}: not a number")
        v = float(v)
        if not math.isfinite(v):
            raise BadInput("bad_value", f"control {name} = {v!r}: not a finite number")
        lo, hi = C.RANGES[C.NAMES[name]]
        if not lo <= v <= hi:
            raise BadInput("out_of_range", f"control {name} = {v:g}: outside {lo:g}..{hi:g}")
        values[name] = v
    return values


def decode_sample(key, data, encoding):
    """A publication of the bridge (state, sensors/<name>, controls, status) -> dict."""
    data = bytes(data)
    kind = encoding_kind(encoding)
    if kind == "sniff":
        kind = "binary" if data[:4] == MAGIC else "json"
    if kind == "json":
        return decode_json_object(data)
    parts = str(key).split("/")
    if len(parts) < 4:
        raise BadInput("malformed", f"key {key!r} is not sitl/<sim>/<vehicle>/...")
    what = "/".join(parts[3:])
    if what == "state":
        fields = STATE_FIELDS
    elif what == "controls":
        fields = CONTROLS_FIELDS
    elif what.startswith("sensors/") and what[8:] in SENSOR_FIELDS:
        fields = ("t_s", *SENSOR_FIELDS[what[8:]])
    else:
        raise BadInput("malformed", f"no binary form for {what!r}")
    _, out = unpack_binary(data, fields)
    out.update(schema=SCHEMA_VERSION, sim=parts[1], vehicle=parts[2])
    if what == "controls":
        code = int(out.pop("source"))
        out["source"] = next((s for s, c in SOURCE_CODES.items() if c == code), None)
        out["controls"] = {n: out.pop(n) for n in CONTROL_NAMES}
    return out


# ------------------------------------------------------------------ configuration
def make_config(
    mode=None, listen=None, connect=(), config_file=None, options=(), default_listen=True
):
    """A ``zenoh.Config``: Zenoh's file (taken as is) or peer mode with multicast
    scouting off, listening on DEFAULT_ENDPOINT; the options given override it.

    ``listen``: a list of endpoints ([] for none) or None for the default; ``options``:
    (key, JSON5 text) pairs inserted last. Raises ValueError naming the option."""
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except (zenoh.ZError, OSError) as e:
        raise ValueError(f"--zenoh-config {config_file}: {_clean_error(e)}") from None

    def put(key, value, what):
        try:
            conf.insert_json5(key, _json_encode(value).decode())
        except zenoh.ZError as e:
            raise ValueError(f"{what}: {_clean_error(e)}") from None

    if mode is not None or not config_file:
        put("mode", mode or "peer", f"--zenoh-mode {mode}")
    if not config_file:
        put("scouting/multicast/enabled", False, "scouting")
    if listen is not None:
        put("listen/endpoints", list(listen), f"--zenoh-listen {' '.join(listen)}")
    elif not config_file and default_listen and (mode or "peer") != "client":
        put("listen/endpoints", [DEFAULT_ENDPOINT], f"--zenoh-listen {DEFAULT_ENDPOINT}")
    if connect:
        put("connect/endpoints", list(connect), f"--zenoh-connect {' '.join(connect)}")
    for key, text in options:
        try:
            conf.insert_json5(key, text)
        except zenoh.ZError as e:
            raise ValueError(f"--zenoh-option {key}={text}: {_clean_error(e)}") from None
    return conf


LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe", "vsock")
"""Zenoh link protocols that never leave the machine."""
LOCKED_PROTOCOLS = ("tls", "quic")
"""Zenoh link protocols that carry TLS (the certificate is Zenoh's TLS settings)."""


def _loopback(host):
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def exposed_listeners(conf):
    """The listen endpoints of ``conf`` that other machines can reach without a lock:
    not loopback, not TLS, and no user/password dictionary to check peers against."""
    if json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")):
        return []
    listen = json.loads(conf.get_json("listen/endpoints")) or []
    if isinstance(listen, dict):  # per mode: {"router": [...], "peer": [...]}
        listen = [e for endpoints in listen.values() for e in endpoints or []]
    exposed = []
    for endpoint in listen:
        proto, _, address = endpoint.partition("/")
        if proto in LOCAL_PROTOCOLS or proto in LOCKED_PROTOCOLS:
            continue
        host = address.split("#")[0].split("?")[0].rpartition(":")[0]
        if not _loopback(host):
            exposed.append(endpoint)
    return exposed


def open_session(conf):
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise ValueError(_clean_error(e)) from None


# -------------------------------------------------------------------------- bridge
def _quaternions(out):
    """q_b2n (N, 4) from the Euler angles of outputs (N, N_OUT)."""
    att = np.radians(out[:, D.O_ROLL_DEG : D.O_YAW_DEG + 1])
    return np.array([frames.euler_to_quat(*a) for a in att]).reshape(-1, 4)


class _ModelSensors:
    """Sensor messages from ``sitl.physics.sensors.Sensors`` (noise, lags, GPS latency):
    the only sensors Zenoh publishes (never the truth in their place)."""

    def __init__(self, sim, rows):
        self.sensors = SN.Sensors(sim)
        self.rows = rows  # vehicle k -> (fleet index, row)

    def reset(self):
        self.sensors.reset()

    def readings(self):
        """{sensor: (N, fields) array} in vehicle order, sampled now."""
        ys = self.sensors.sample()
        y = np.stack([ys[f][i] for f, i in self.rows])
        r = {
            "imu": y[
                :, [SN.Y_ACC, SN.Y_ACC + 1, SN.Y_ACC + 2, SN.Y_GYRO, SN.Y_GYRO + 1, SN.Y_GYRO + 2]
            ],
            "mag": y[:, SN.Y_MAG : SN.Y_MAG + 3],
            "baro": y[:, [SN.Y_BARO_PA, SN.Y_BARO_T_K, SN.Y_BARO_ALT_M]],
            "airspeed": y[:, [SN.Y_DIFF_PA, SN.Y_IAS_MPS]],
            "rangefinder": y[:, [SN.Y_RNG_M]],
        }
        new = y[:, SN.Y_GPS_NEW] > 0.5
        if new.any():
            cols = [
                SN.Y_GPS_FIX,
                SN.Y_GPS_LAT_DEG,
                SN.Y_GPS_LON_DEG,
                SN.Y_GPS_ALT_M,
                SN.Y_GPS_VN,
                SN.Y_GPS_VE,
                SN.Y_GPS_VD,
                SN.Y_GPS_SATS,
                SN.Y_GPS_HDOP,
                SN.Y_GPS_VDOP,
                SN.Y_GPS_T_VALID_S,
            ]
            g = y[:, cols].copy()
            g[~new] = np.nan  # only the vehicles with a new fix publish
            r["gps"] = g
        return r


class ZenohBridge:
    """The Zenoh endpoint of a :class:`sitl.runtime.sim.Simulation`; a loop input and output.

    ``loop`` (a :class:`sitl.runtime.loop.Loop`) carries out reset, pause, resume and step and
    gives its arbiter for the controls; ``config`` a ``zenoh.Config`` (default
    :func:`make_config`); ``rates_hz`` {key: Hz} over ``DEFAULT_RATES_HZ``; ``encoding``
    'json' or 'binary' for state, sensors and controls. Call :meth:`open` before use
    and :meth:`close` after (``on_finish`` does).
    """

    def __init__(
        self,
        sim,
        *,
        loop,
        sim_name=None,
        config=None,
        rates_hz=None,
        encoding="json",
        wall_clock=time.time,
        clock=time.monotonic,
    ):
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding {encoding!r}: expected json or binary")
        self.sim = sim
        self.loop = loop
        self.arbiter = loop.arbiter
        self.name = chunk(sim_name) if sim_name else default_sim_name()
        self.vehicles = sim.vehicles()
        self.names = [chunk(n) for n, _, _ in self.vehicles]
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"vehicle names {self.names} are not distinct as key chunks")
        self._k_of = {n: k for k, n in enumerate(self.names)}
        self.config = config
        self.encoding = encoding
        self._enc = ENC_BINARY if encoding == "binary" else ENC_JSON
        self.wall_clock = wall_clock
        self.clock = clock
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        for key, hz in (rates_hz or {}).items():
            if key not in DEFAULT_RATES_HZ and not (
                key.startswith("sensors/") and key[8:] in SENSOR_FIELDS
            ):
                known = ", ".join([*DEFAULT_RATES_HZ, *(f"sensors/{s}" for s in SENSORS)])
                raise ValueError(f"--zenoh-rate {key}: unknown key (known: {known})")
            if not (math.isfinite(hz) and hz >= 0.0):
                raise ValueError(f"--zenoh-rate {key}={hz}: must be a number >= 0")
            self.rates_hz[key] = float(hz)
        self.streams = ["state", "controls", "status", *(f"sensors/{s}" for s in SENSORS)]
        self._due = dict.fromkeys(self.streams, -math.inf)
        fleet_index = {id(f): j for j, f in enumerate(sim.fleets)}
        self._rows = [(fleet_index[id(f)], i) for _, f, i in self.vehicles]
        self._sensors = _ModelSensors(sim, self._rows)
        self._frozen = {}
        self.session = None
        self._pubs = {}
        self._decl = []
        self._tokens = []
        self._inbox = collections.deque()
        self._queries = queue.Queue()
        self._pending = []
        self._lock = threading.Lock()
        self._last_seq = collections.OrderedDict()  # (vehicle, client) -> seq, by recency
        self.applied = [(-1, -1, None)] * len(self.vehicles)  # (seq, step, wall time)
        self.latency_s = collections.deque(maxlen=LATENCY_SAMPLES)
        self.failures = self.arbiter.failures  # sitl.runtime.failures: shared by every bridge
        self.received = 0
        self.accepted = 0
        self.dropped = dict.fromkeys(REASONS, 0)
        self.last_error = None
        self.published = 0
        self.tx_errors = 0
        self.queries = 0
        self.query_errors = 0
        self.handler_errors = 0
        self.commands = {}
        self._rx_reported = 0
        self._rx_report_at = -math.inf
        self._events = collections.deque(maxlen=EVENTS_KEPT)
        self._closed = False

    # ------------------------------------------------------------------ life cycle
    def key(self, k, suffix):
        return f"{PREFIX}/{self.name}/{self.names[k]}/{suffix}"

    def open(self):
        """Open the session and declare the publishers, subscriber, queryables and
        liveliness tokens. Raises ValueError with Zenoh's reason."""
        conf = self.config if self.config is not None else make_config()
        self.session = open_session(conf)
        s = self.session
        base = f"{PREFIX}/{self.name}"
        for k in range(len(self.vehicles)):
            for stream in self.streams:
                enc = ENC_JSON if stream == "status" else self._enc
                self._pubs[(k, stream)] = s.declare_publisher(
                    self.key(k, stream),
                    encoding=enc,
                    congestion_control=zenoh.CongestionControl.DROP,
                )
        self._decl.append(s.declare_subscriber(f"{base}/*/cmd/controls", self._on_controls))
        for what in ("info", "params", "cmd/*"):
            self._decl.append(
                s.declare_queryable(f"{base}/*/{what}", self._on_query_cb(what.split("/")[0]))
            )
        self._tokens = [
            s.liveliness().declare_token(self.key(k, "alive")) for k in range(len(self.vehicles))
        ]
        atexit.register(self.close)
        return self

    def close(self):
        if self._closed:
            return
        self._closed = True
        for entity in [*self._tokens, *self._decl, *self._pubs.values()]:
            try:
                entity.undeclare()
            except Exception:
                pass
        self._tokens, self._decl, self._pubs = [], [], {}
        while True:  # queries still waiting get an answer
            try:
                _, query = self._queries.get_nowait()
            except queue.Empty:
                break
            self._reply_err(query, "the simulator is shutting down")
        for _, _, query in self._pending:
            self._reply_err(query, "the simulator is shutting down")
        self._pending = []
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
        try:
            atexit.unregister(self.close)
        except Exception:
            pass

    def on_finish(self, sim):
        self._report_rx(force=True)
        self.close()

    def on_reset(self, sim):
        self._frozen.clear()
        self._sensors.reset()
        self._due = dict.fromkeys(self.streams, -math.inf)

    def on_event(self, text, severity=SEV_INFO, vehicle=None):
        """Loop event listener: kept for the next status messages."""
        self._events.append((self.sim.t_s, text, severity, vehicle))

    # --------------------------------------------------------------------- output
    def _rate(self, stream):
        if stream.startswith("sensors/"):
            return self.rates_hz.get(stream, self.rates_hz["sensors"])
        return self.rates_hz[stream]

    def _is_due(self, stream, now):
        hz = self._rate(stream)
        if not hz > 0.0:
            return False
        tol = 0.5 / self.loop.rate_hz
        due = self._due[stream]
        if now + tol < due:
            return False
        self._due[stream] = max(due + 1.0 / hz, now - tol)
        return True

    def _outputs(self, fresh=True):
        """The true outputs (N, N_OUT) in vehicle order (those the sensor models have just
        evaluated when not ``fresh``)."""
        outs = self._sensors.sensors.truth() if fresh else self._sensors.sensors.outs
        return np.stack([outs[f][i] for f, i in self._rows])

    def on_frame(self, sim, t_s):
        """Loop output: publish what is due."""
        if self.session is None:
            return
        now = self.clock()
        due = [s for s in self.streams if self._is_due(s, now)]
        if not due:
            return
        sensors = [s[8:] for s in due if s.startswith("sensors/")]
        readings, failed = {}, None
        if sensors:
            try:
                readings = self._sensors.readings()
            except Exception as exc:  # raised below, once the state is out
                failed = exc
        out = self._outputs(fresh=not readings) if "state" in due else None
        wall = self.wall_clock()
        frame = self.loop.counters["frames"]
        if "state" in due:
            self._publish_state(out, wall, frame)
        for name in sensors:
            if name in readings:
                self._publish_sensor(name, readings[name])
        if "controls" in due:
            self._publish_controls()
        if "status" in due:
            self._publish_status(frame)
        self._report_rx()
        if failed is not None:  # the loop reports it (first, then while it goes on)
            raise RuntimeError("sensor models failed: no sensor samples this frame") from failed

    def _put(self, k, stream, payload):
        try:
            self._pubs[(k, stream)].put(payload)
            self.published += 1
        except Exception:
            self.tx_errors += 1

    def _publish_state(self, out, wall, frame):
        t, step = self.sim.t_s, self.sim.steps
        q = _quaternions(out)
        if self.encoding == "binary":
            head = np.array([t, step, frame, wall])
            for k in range(out.shape[0]):
                self._put(k, "state", pack_binary(KIND_STATE, np.concatenate((head, out[k], q[k]))))
            return
        for k in range(out.shape[0]):
            msg = {"schema": SCHEMA_VERSION, "sim": self.name, "vehicle": self.names[k]}
            msg.update(t_s=t, step=step, frame=frame, wall_time_s=wall)
            msg.update(zip(D.OUTPUT_COLUMNS, out[k].tolist(), strict=True))
            msg.update(zip(("q0", "q1", "q2", "q3"), q[k].tolist(), strict=True))
            self._put(k, "state", _json_encode(msg))

    def _publish_sensor(self, name, values):
        stream = f"sensors/{name}"
        fields = SENSOR_FIELDS[name]
        t = self.sim.t_s
        for k in range(values.shape[0]):
            row = values[k]
            if name == "gps" and np.isnan(row[0]):
                continue  # no new fix for this vehicle
            mode = self.sim.failures[k].get("sensor", {}).get(name)
            if mode == "dead":
                continue
            if mode == "frozen":
                row = self._frozen.setdefault((k, name), row.copy())
            if self.encoding == "binary":
                payload = pack_binary(KIND_SENSOR_BASE + SENSORS.index(name), np.r_[t, row])
            else:
                msg = {
                    "schema": SCHEMA_VERSION,
                    "sim": self.name,
                    "vehicle": self.names[k],
                    "t_s": t,
                }
                msg.update(zip(fields, row.tolist(), strict=True))
                payload = _json_encode(msg)
            self._put(k, stream, payload)

    def _controls_row(self, k):
        _, fleet, i = self.vehicles[k]
        return fleet.u[i]

    def _publish_controls(self):
        t = self.sim.t_s
        for k in range(len(self.vehicles)):
            source = self.arbiter.active[k]
            seq, step, wall = self.applied[k]
            u = self._controls_row(k)
            if self.encoding == "binary":
                head = [
                    t,
                    SOURCE_CODES.get(source, 0),
                    seq,
                    step,
                    math.nan if wall is None else wall,
                ]
                payload = pack_binary(KIND_CONTROLS, np.r_[head, u])
            else:
                msg = {
                    "schema": SCHEMA_VERSION,
                    "sim": self.name,
                    "vehicle": self.names[k],
                    "t_s": t,
                    "source": source,
                    "seq": seq,
                    "applied_step": step,
                    "applied_wall_s": wall,
                    "controls": dict(zip(CONTROL_NAMES, u.tolist(), strict=True)),
                    "failures": self.failures.describe(k),
                }
                payload = _json_encode(msg)
            self._put(k, "controls", payload)

    def _publish_status(self, frame):
        loop = self.loop
        mode = "paused" if loop.paused else ("lockstep" if loop.lockstep else "running")
        events = list(self._events)
        self._events.clear()
        common = {
            "schema": SCHEMA_VERSION,
            "sim": self.name,
            "t_s": self.sim.t_s,
            "step": self.sim.steps,
            "frame": frame,
            "mode": mode,
            "paused": bool(loop.paused),
            "speedup": None if math.isinf(loop.speedup) else loop.speedup,
            "rx": self.rx_counters(),
            "tx": {"published": self.published, "errors": self.tx_errors},
            "queries": {"received": self.queries, "errors": self.query_errors},
            "control_latency_ms": self.latency_ms(),
            "loop": {
                n: loop.counters[n]
                for n in ("overruns", "outputs_dropped", "slips", "hook_errors", "resets")
            },
        }
        for k, (_, fleet, i) in enumerate(self.vehicles):
            bits = int(fleet.x[i, S.STATUS])
            msg = dict(common)
            msg.update(
                vehicle=self.names[k],
                source=self.arbiter.active[k],
                status_bits=bits,
                status=S.status_text(bits),
                aero_domain_events=int(fleet.x[i, S.AERO_DOMAIN_EVENTS]),
                aero_outside=bool(fleet.x[i, S.AERO_OUTSIDE] > 0.5),
                scrape_events=int(fleet.x[i, S.SCRAPE_EVENTS]),
                failures=self.failures.describe(k),
                events=[
                    {"t_s": t, "text": text, "severity": sev}
                    for t, text, sev, v in events
                    if v is None or v == k
                ],
            )
            self._put(k, "status", _json_encode(msg))

    # ---------------------------------------------------------------------- input
    def _count_drop(self, reason, text):
        with self._lock:
            self.received += 1
            self.dropped[reason] += 1
            self.last_error = text

    def _on_controls(self, sample):
        """Zenoh thread: check a cmd/controls publication, queue it for the loop."""
        try:
            k = self._vehicle_of(str(sample.key_expr))
            values, seq, t, client = decode_cmd_controls(sample.payload.to_bytes(), sample.encoding)
            self._take_controls(k, values, seq, t, client)
        except BadInput as e:
            self._count_drop(e.reason, f"{sample.key_expr}: {e}")
        except Exception as e:  # never let a message hurt the session
            self._count_drop("malformed", f"{sample.key_expr}: {type(e).__name__}: {e}")
            with self._lock:
                self.handler_errors += 1

    def _take_controls(self, k, values, seq, t, client):
        with self._lock:
            if len(self._inbox) >= MAX_INBOX:
                raise BadInput("overflow", f"{MAX_INBOX} controls already wait for the loop")
            key = (k, client)
            last = self._last_seq.get(key)
            if last is not None and seq <= last and seq != 0:
                raise BadInput("stale", f"seq {seq} not above the last one taken ({last})")
            self._last_seq[key] = seq
            self._last_seq.move_to_end(key)
            if len(self._last_seq) > MAX_CLIENTS * len(self.names):
                self._last_seq.popitem(last=False)
            self.received += 1
            self.accepted += 1
            self._inbox.append((k, values, seq, t))

    def _vehicle_of(self, key):
        parts = key.split("/")
        name = parts[2] if len(parts) > 2 else ""
        k = self._k_of.get(name)
        if k is None:
            raise BadInput(
                "unknown_vehicle",
                f"unknown vehicle {name!r} (simulator {self.name} has {', '.join(self.names)})",
            )
        return k

    def poll(self, sim):
        """Loop input: hand the controls received to the arbiter, answer the queries."""
        self.poll_inbox_now()
        while True:
            try:
                what, query = self._queries.get_nowait()
            except queue.Empty:
                break
            self._answer(what, query)
        if self._pending:
            waiting = []
            for done, finish, query in self._pending:
                if all(e.is_set() for e in done):
                    self._safely(query, finish)
                else:
                    waiting.append((done, finish, query))
            self._pending = waiting

    # -------------------------------------------------------------------- queries
    def _on_query_cb(self, what):
        def on_query(query):
            self._queries.put((what, query))

        return on_query

    def _reply_json(self, query, k, suffix, obj):
        obj = {"schema": SCHEMA_VERSION, **obj}
        query.reply(self.key(k, suffix), _json_encode(obj), encoding=ENC_JSON)

    def _reply_err(self, query, text):
        self.query_errors += 1
        try:
            query.reply_err(
                _json_encode({"schema": SCHEMA_VERSION, "error": text}), encoding=ENC_JSON
            )
        except Exception:
            pass
        _drop(query)

    def _run_handler(self, query, fn):
        """(True, fn()); or, when it raised, (False, None) after an error reply that names
        the problem."""
        try:
            return True, fn()
        except BadInput as e:
            self._reply_err(query, str(e))
        except Exception as e:
            self.handler_errors += 1
            traceback.print_exc(file=sys.stderr)
            self._reply_err(query, f"internal error: {type(e).__name__}: {e}")
        return False, None

    def _safely(self, query, fn):
        """Run a handler that replies itself, then end the query."""
        if self._run_handler(query, fn)[0]:
            _drop(query)

    def _answer(self, what, query):
        self.queries += 1
        key = str(query.key_expr)
        parts = key.split("/")
        wild = any(c in key for c in "*$")
        if what == "cmd":
            suffix = "/".join(parts[3:]) if len(parts) >= 5 else ""
            name = parts[4] if len(parts) == 5 else ""
            if "*" in name or "$" in name or len(parts) != 5:
                if wild:  # a broad query (sitl/**): commands are never run by a wildcard
                    query.drop()
                    return
                self._reply_err(query, f"{key}: name a command (one of {', '.join(COMMANDS)})")
                return
        else:
            suffix = what
        ks = [
            k for k in range(len(self.names)) if zenoh.KeyExpr(key).intersects(self.key(k, suffix))
        ]
        if not ks:
            if wild:
                query.drop()
            else:
                self._reply_err(query, self._unknown_vehicle_text(parts))
            return
        if what == "info":
            self._safely(
                query, lambda: [self._reply_json(query, k, "info", self.info(k)) for k in ks]
            )
        elif what == "params":
            self._safely(query, lambda: self._params_query(query, ks))
        else:
            if name in COMMANDS:  # counted by name only once it names a command
                self.commands[name] = self.commands.get(name, 0) + 1
            self._safely_pending(query, lambda: self._command(query, name, ks))

    def _unknown_vehicle_text(self, parts):
        sim = parts[1] if len(parts) > 1 else ""
        name = parts[2] if len(parts) > 2 else ""
        if sim != self.name:
            return f"unknown simulator {sim!r}"
        return f"unknown vehicle {name!r} (simulator {self.name} has {', '.join(self.names)})"

    def _safely_pending(self, query, fn):
        """Run a command handler; it returns None (replied) or (events, finish)."""
        ok, result = self._run_handler(query, fn)
        if not ok:
            return
        if result is None:
            _drop(query)
        else:
            done, finish = result
            self._pending.append((done, finish, query))

    @staticmethod
    def _args(query):
        """Arguments of a query: its selector parameters, then its JSON payload's."""
        args = {}
        for k, v in query.parameters:
            if k.startswith("_"):
                continue  # Zenoh's own (_time, _anyke)
            args[k] = _number_or_text(v)
        payload = query.payload
        if payload is not None and len(payload) > 0:
            kind = encoding_kind(query.encoding)
            data = payload.to_bytes()
            if kind == "binary" or (kind == "sniff" and data[:4] == MAGIC):
                return args, data
            obj = decode_json_object(data)
            obj.pop("schema", None)
            args.update(obj)
        return args, None

    # ---------------------------------------------------------------------- info
    def info(self, k):
        name, fleet, i = self.vehicles[k]
        fields = {"state": list(STATE_FIELDS), "controls": list(CONTROLS_FIELDS)}
        for s in SENSORS:
            fields[f"sensors/{s}"] = ["t_s", *SENSOR_FIELDS[s]]
        units = {}
        for fl in fields.values():
            for f in fl:
                units[f] = unit_of(f)
        model = getattr(fleet.model, "name", None)
        spec = next((v for v in getattr(self.sim.scenario, "vehicles", []) if v.name == name), None)
        vehicle_file = None
        if spec is not None:
            model = getattr(spec.vehicle, "name", model)
            file = getattr(spec.vehicle, "file", None)
            vehicle_file = os.path.splitext(os.path.basename(file))[0] if file else None
        table = self.loop.params
        return {
            "sim": self.name,
            "vehicle": self.names[k],
            "scenario_name": name,
            "model": model,
            "vehicle_file": vehicle_file,
            "scenario": getattr(self.sim.scenario, "name", None),
            "vehicle_id": int(fleet.x[i, S.VEHICLE_ID]),
            "index": k,
            "schema_version": SCHEMA_VERSION,
            "encodings": ENCODINGS,
            "encoding": self.encoding,
            "binary": {
                "header": "<4sHH: magic b'SITL', schema version, kind",
                "kinds": {
                    "state": KIND_STATE,
                    "controls": KIND_CONTROLS,
                    "cmd/controls": KIND_CMD_CONTROLS,
                    **{f"sensors/{s}": KIND_SENSOR_BASE + j for j, s in enumerate(SENSORS)},
                },
                "values": "float64 little-endian, in the order of fields[key]",
                "cmd/controls": "<qdQ seq, time (NaN: none), mask (bit i: control i), "
                "then NU float64 by control index",
            },
            "keys": {
                "state": self.key(k, "state"),
                "sensors": [self.key(k, f"sensors/{s}") for s in SENSORS],
                "controls": self.key(k, "controls"),
                "status": self.key(k, "status"),
                "cmd/controls": self.key(k, "cmd/controls"),
                "info": self.key(k, "info"),
                "params": self.key(k, "params"),
                "commands": [self.key(k, f"cmd/{c}") for c in COMMANDS],
                "liveliness": self.key(k, "alive"),
            },
            "fields": fields,
            "units": units,
            "controls": {n: C.RANGES[C.NAMES[n]].tolist() for n in CONTROL_NAMES},
            "rates_hz": {s: self._rate(s) for s in self.streams},
            "dt_s": self.sim.dt_s,
            "rate_hz": self.loop.rate_hz,
            "control_timeout_s": self.arbiter.timeout(SOURCE_ZENOH),
            "commands": list(COMMANDS),
            "failures": {
                "engine": "engine out (magnetos off)",
                "surface": list(SURFACES),
                "sensor": {"sensors": list(SENSORS), "modes": list(SENSOR_MODES)},
            },
            "sensors": "sitl.physics.sensors",
            "params": [p.name for p in table.params],
        }

    # -------------------------------------------------------------------- params
    def _param_dict(self, p):
        return {
            "value": float(p.get()),
            "doc": p.doc,
            "min": None if math.isinf(p.lo) else p.lo,
            "max": None if math.isinf(p.hi) else p.hi,
            "writable": p.set is not None,
        }

    def _params_query(self, query, ks):
        table = self.loop.params
        by_name = {p.name: (i, p) for i, p in enumerate(table.params)}
        args, binary = self._args(query)
        if binary is not None:
            raise BadInput("encoding", "params takes JSON or selector parameters, not binary")
        get = args.pop("get", None)
        to_set = args.pop("set", None)
        if to_set is not None and not isinstance(to_set, dict):
            raise BadInput("malformed", '"set" must be an object {NAME: value}')
        to_set = dict(to_set or {})
        names = []
        if get is not None:
            names = [get] if isinstance(get, str) else list(get)
        for name, value in args.items():  # selector: ?NAME (get) or ?NAME=VALUE (set)
            if value == "" or value is None:
                names.append(name)
            else:
                to_set[name] = value
        for name in [*names, *to_set]:
            if name not in by_name:
                raise BadInput(
                    "malformed", f"unknown parameter {name!r} (known: {', '.join(by_name)})"
                )
        for name, value in to_set.items():  # all or none
            self._check_param(table, by_name[name][0], name, value)
        done = {}
        for name, value in to_set.items():
            i, p = by_name[name]
            ok, now, why = table.set(i, float(value))
            if not ok:
                raise BadInput("bad_value", f"{name} = {value!r}: {why}")
            done[name] = float(now)
            self.loop.report(f"zenoh: {name} = {now:g}", SEV_NOTICE)
        shown = names or list(to_set) or list(by_name)
        reply = {"params": {n: self._param_dict(by_name[n][1]) for n in shown}}
        if to_set:
            reply["set"] = done
        self._reply_json(query, ks[0], "params", reply)

    @staticmethod
    def _check_param(table, index, what, value):
        """Raise BadInput unless ``value`` (from JSON or a selector) can be set on
        parameter ``index`` of ``table`` (``sitl.runtime.params``); ``what`` names it."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadInput("bad_value", f"{what} = {value!r}: not a number")
        refused = table.refusal(index, value)
        if refused is not None:
            raise BadInput(refused[0], f"{what} = {value!r}: {refused[1]}")

    # ------------------------------------------------------------------- commands
    def _command(self, query, name, ks):
        """Carry out a command; None when replied, or (events, finish) to wait for."""
        if name not in COMMANDS:
            raise BadInput("malformed", f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
        args, binary = self._args(query)
        loop = self.loop

        def state():
            return {"t_s": self.sim.t_s, "step": self.sim.steps, "paused": bool(loop.paused)}

        def reply_all(extra=None):
            for k in ks:
                self._reply_json(
                    query, k, f"cmd/{name}", {"command": name, **state(), **(extra or {})}
                )

        if name == "controls":
            if binary is not None:
                values, seq, t, client = decode_cmd_controls(binary, query.encoding)
            else:
                obj = {"schema": SCHEMA_VERSION, **args}
                values, seq, t, client = decode_cmd_controls(_json_encode(obj), ENC_JSON)
            for k in ks:
                try:
                    self._take_controls(k, values, seq, t, client)
                except BadInput as e:
                    self._count_drop(e.reason, str(e))
                    raise
            # taken at this poll's end: the loop applies them before this frame's physics
            self.poll_inbox_now()
            reply_all({"seq": seq, "accepted": sorted(values)})
            return None
        if binary is not None:
            raise BadInput("encoding", f"cmd/{name} takes JSON or selector parameters")
        if name in ("reset", "pause", "resume"):
            _only(args, (), name)
            event = getattr(loop, name)()
            return [event], reply_all
        if name == "step":
            _only(args, ("n", "n_steps"), name)
            n = args.get("n", args.get("n_steps", 1))
            if (
                isinstance(n, bool)
                or not isinstance(n, (int, float))
                or not math.isfinite(n)
                or n != int(n)
            ):
                raise BadInput("bad_value", f"step n = {n!r}: not an integer")
            if not 1 <= n <= MAX_STEP_COMMAND:
                raise BadInput("out_of_range", f"step n = {n}: outside 1..{MAX_STEP_COMMAND}")
            return [loop.step(int(n))], reply_all
        if name == "wind":
            return self._wind(args, reply_all)
        if name == "fail":
            kind = args.pop("failure", args.pop("type", None))
            for k in ks:
                try:
                    text = self.failures.inject(k, kind, dict(args))
                except FailureError as e:
                    raise BadInput(e.reason, str(e)) from None
                if kind == "sensor":  # a new failure freezes the reading of its time
                    self._frozen.pop((k, args.get("sensor")), None)
                self.loop.report(f"zenoh: {self.names[k]}: failure: {text}", SEV_WARNING, k)
            reply_all({"failures": {self.names[k]: self.failures.describe(k) for k in ks}})
            return None
        if name == "clear":
            _only(args, ("failure",), name)
            what = args.get("failure", "all")
            for k in ks:
                try:
                    self.failures.clear(k, what)
                except FailureError as e:
                    raise BadInput(e.reason, str(e)) from None
                if what in ("all", "sensor"):
                    self._frozen = {key: v for key, v in self._frozen.items() if key[0] != k}
                self.loop.report(
                    f"zenoh: {self.names[k]}: failures cleared ({what})", SEV_NOTICE, k
                )
            reply_all({"failures": {self.names[k]: self.failures.describe(k) for k in ks}})
            return None
        raise BadInput("malformed", f"command {name!r} not handled")  # pragma: no cover

    def poll_inbox_now(self):
        """Hand queued controls to the arbiter now (from the loop thread)."""
        while self._inbox:
            k, values, seq, t = self._inbox.popleft()
            if values:
                self.arbiter.submit(SOURCE_ZENOH, k, values)
            wall = self.wall_clock()
            self.applied[k] = (seq, self.sim.steps, wall)
            if t is not None:
                self.latency_s.append(wall - t)

    def _wind(self, args, reply_all):
        _only(args, ("speed_mps", "from_deg", "up_mps"), "wind")
        if not args:
            raise BadInput("malformed", "wind: give speed_mps, from_deg and/or up_mps")
        table = self.loop.params
        names = {"speed_mps": "SIM_WIND_SPD", "from_deg": "SIM_WIND_DIR", "up_mps": "SIM_WIND_UP"}
        index = {p.name: i for i, p in enumerate(table.params)}
        for arg, value in args.items():
            self._check_param(table, index[names[arg]], f"wind {arg}", value)
        for arg, value in args.items():
            ok, now, why = table.set(index[names[arg]], float(value))
            if not ok:
                raise BadInput("bad_value", f"wind {arg} = {value!r}: {why}")
        wind = {a: float(table.params[index[n]].get()) for a, n in names.items()}
        self.loop.report(
            f"zenoh: wind {wind['speed_mps']:g} m/s from {wind['from_deg']:g} deg, "
            f"{wind['up_mps']:g} m/s up",
            SEV_NOTICE,
        )
        reply_all({"wind": wind})
        return None

    # ------------------------------------------------------------------- failures
    # ----------------------------------------------------------------------- stats
    def rx_counters(self):
        with self._lock:
            return {
                "received": self.received,
                "accepted": self.accepted,
                "dropped": {r: n for r, n in self.dropped.items() if n},
                "last_error": self.last_error,
            }

    def latency_ms(self):
        if not self.latency_s:
            return None
        a = np.array(self.latency_s) * 1e3
        return {
            "n": int(a.size),
            "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)),
            "max": float(a.max()),
        }

    def _log(self, text, severity=SEV_INFO):
        self.loop.report(f"zenoh: {text}", severity)

    def _report_rx(self, force=False):
        total = sum(self.dropped.values())
        if total == self._rx_reported:
            return
        now = self.clock()
        if not force and now - self._rx_report_at < RX_REPORT_S:
            return
        self._rx_report_at = now
        self._rx_reported = total
        rx = self.rx_counters()
        parts = ", ".join(f"{r} {n}" for r, n in rx["dropped"].items())
        self._log(
            f"cmd/controls: {rx['received']} received, {rx['accepted']} accepted, "
            f"{total} dropped ({parts}); last: {rx['last_error']}",
            SEV_WARNING,
        )

    def stats(self):
        return {
            "sim": self.name,
            "vehicles": list(self.names),
            "encoding": self.encoding,
            "published": self.published,
            "tx_errors": self.tx_errors,
            "rx": self.rx_counters(),
            "queries": self.queries,
            "query_errors": self.query_errors,
            "handler_errors": self.handler_errors,
            "commands": dict(sorted(self.commands.items())),
            "control_latency_ms": self.latency_ms(),
        }


def _only(args, allowed, what):
    extra = sorted(set(args) - set(allowed))
    if extra:
        ok = f" (takes {', '.join(allowed)})" if allowed else " (takes none)"
        raise BadInput("malformed", f"{what}: unknown argument(s) {', '.join(extra)}{ok}")


def _drop(query):
    """End a query (its replies are sent); a query Zenoh already closed is no error."""
    try:
        query.drop()
    except Exception:
        pass


def _number_or_text(v):
    """A selector parameter's value: int, float, bool-ish text stays text."""
    if v is None:
        return ""
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


# ---------------------------------------------------------------- command line
def _rate_arg(text):
    key, sep, value = text.partition("=")
    try:
        hz = float(value)
    except ValueError:
        hz = math.nan
    if not sep or not (math.isfinite(hz) and hz >= 0.0):
        raise argparse.ArgumentTypeError(f"expected KEY=HZ (HZ >= 0), got {text!r}")
    return key.strip(), hz


def _option_arg(text):
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=JSON5, got {text!r}")
    return key.strip(), value


def add_arguments(parser):
    """The Zenoh options of ``sitl run``."""
    g = parser.add_argument_group("Zenoh endpoint (bridge/zenoh_bridge.py)")
    g.add_argument("--no-zenoh", action="store_true", help="no Zenoh endpoint")
    g.add_argument(
        "--sim-name",
        metavar="NAME",
        help="this simulator's name in the keys sitl/NAME/<vehicle>/... (default <hostname>-<pid>)",
    )
    g.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help=f"listen on this endpoint (repeatable; default {DEFAULT_ENDPOINT}, or a free "
        "loopback port when that one is taken; 'off' for none)",
    )
    g.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help="connect to a router or peer, e.g. tcp/HOST:7447 (repeatable)",
    )
    g.add_argument(
        "--zenoh-mode", choices=("peer", "client", "router"), help="Zenoh mode (default peer)"
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh's configuration file (JSON5), e.g. with TLS or user/password; the "
        "options given here override it",
    )
    g.add_argument(
        "--zenoh-option",
        action="append",
        type=_option_arg,
        metavar="KEY=JSON5",
        help="one Zenoh configuration key, e.g. transport/auth/usrpwd/user='\"sim\"' (repeatable)",
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="let a Zenoh listener on an address other machines reach run without TLS or "
        "user/password (anyone who reaches it can command the vehicles)",
    )
    g.add_argument(
        "--zenoh-rate",
        action="append",
        type=_rate_arg,
        metavar="KEY=HZ",
        help="publication rate of state, sensors, sensors/<name>, controls or status "
        "(defaults " + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_RATES_HZ.items()) + "; 0 off)",
    )
    g.add_argument(
        "--zenoh-encoding",
        choices=tuple(ENCODINGS),
        default="json",
        help="encoding of state, sensors and controls (default json)",
    )


def attach(args, loop, sim):
    """Start the endpoint for ``sitl run`` (a loop input, output and event listener);
    returns the bridge or None with --no-zenoh. Raises ZenohError on bad options or
    when the session cannot open; the loop's on_finish (or the exit) closes it."""
    if getattr(args, "no_zenoh", False):
        return None
    listen = args.zenoh_listen
    if listen is not None:
        listen = [e for e in listen if e not in ("off", "none")]
    connect = list(args.zenoh_connect or [])
    options = list(args.zenoh_option or [])

    def config(listen_, connect_):
        return make_config(args.zenoh_mode, listen_, connect_, args.zenoh_config, options)

    try:
        conf = config(listen, connect)
        exposed = exposed_listeners(conf)
        if exposed and not getattr(args, "insecure", False):
            raise ValueError(
                f"listen {', '.join(exposed)}: reachable from other machines without a lock; "
                "use a tls/ endpoint (transport/link/tls) or user/password with a dictionary "
                "(transport/auth/usrpwd/dictionary_file) in --zenoh-config (docker/"
                "make_secrets.sh makes both), or say --insecure to listen openly"
            )
        if exposed:
            print(
                f"sitl: warning: zenoh: --insecure: anyone who reaches {', '.join(exposed)} "
                "can read every vehicle and command it",
                file=sys.stderr,
                flush=True,
            )
        bridge = ZenohBridge(
            sim,
            loop=loop,
            sim_name=args.sim_name,
            config=conf,
            rates_hz=dict(args.zenoh_rate or []),
            encoding=args.zenoh_encoding,
        )
        joined = False
        try:
            bridge.open()
        except ValueError as e:
            default = listen is None and not args.zenoh_config and args.zenoh_mode in (None, "peer")
            if not (default and "in use" in str(e)):
                raise
            # Another simulator holds the default endpoint: join it, listen elsewhere.
            bridge.config = config([FREE_LOOPBACK_ENDPOINT], [DEFAULT_ENDPOINT, *connect])
            bridge.open()
            joined = True
    except ValueError as e:
        raise ZenohError(str(e)) from None
    loop.inputs.append(bridge)
    loop.outputs.append(bridge)
    loop.events.append(bridge.on_event)
    where = conf.get_json("listen/endpoints") if not joined else f'["{FREE_LOOPBACK_ENDPOINT}"]'
    via = f", connected to {DEFAULT_ENDPOINT}" if joined else ""
    if connect:
        via += f", connecting to {', '.join(connect)}"
    print(
        f"sitl: zenoh {bridge.session.zid()}: sitl/{bridge.name}/"
        f"{{{','.join(bridge.names)}}}/..., listening on {where}{via} "
        f"({bridge.encoding}); try: sitl remote list",
        flush=True,
    )
    finish = bridge.on_finish

    def on_finish(sim_):
        finish(sim_)
        print(f"sitl: zenoh {_json_encode(bridge.stats()).decode()}", flush=True)

    bridge.on_finish = on_finish
    return bridge
