"""MAVLink vehicle endpoint: to a ground station the simulator is a fixed-wing airplane.

Identity
--------
Each vehicle of the scenario is its own MAVLink system: system id ``sysid_base + k``
(1..N by default) in the order of ``Simulation.vehicles()``, component id 1
(MAV_COMP_ID_AUTOPILOT1, which QGroundControl requires), MAV_TYPE_FIXED_WING,
MAV_AUTOPILOT_GENERIC. MAVLink 2 (``mavlink1=True``: MAVLink 1 frames, and messages with
ids above 255 are not sent); frames of either version are accepted. Message set: the
``ardupilotmega`` dialect (a superset of ``common``), as MAVProxy and QGroundControl use.

Endpoints (every vehicle on every endpoint; all listeners bind 127.0.0.1 by default)
---------------------------------------------------------------------------------------
- UDP out to each ground station (default ``127.0.0.1:14550``, where QGroundControl and
  ``mavproxy.py --master=udp:127.0.0.1:14550`` listen); replies come back to our port.
- A listening UDP port (default ``DEFAULT_UDP_LISTEN`` = 5763): a client that sends to it
  (``mavproxy.py --master=udpout:127.0.0.1:5763``) is sent everything until it has been
  silent for ``PEER_TIMEOUT_S``.
- A listening TCP port (default ``DEFAULT_TCP_LISTEN`` = 5762), any number of clients
  (``mavproxy.py --master=tcp:127.0.0.1:5762``).
Every frame sent goes to every endpoint; replies too.

Telemetry (``DEFAULT_RATES_HZ``, wall-clock rates, at most one per loop frame)
-----------------------------------------------------------------------------
HEARTBEAT, SYS_STATUS, SYSTEM_TIME, EXTENDED_SYS_STATE 1 Hz; ATTITUDE,
ATTITUDE_QUATERNION, HIGHRES_IMU 10 Hz; GLOBAL_POSITION_INT, LOCAL_POSITION_NED,
GPS_RAW_INT, SIM_STATE 5 Hz; VFR_HUD, RC_CHANNELS 4 Hz; SCALED_PRESSURE 2 Hz. On request
(REQUEST_MESSAGE, or the commands below): AUTOPILOT_VERSION, PROTOCOL_VERSION,
HOME_POSITION, GPS_GLOBAL_ORIGIN, and any of the above. Rates change with
REQUEST_DATA_STREAM (groups in ``STREAM_GROUPS``) and MAV_CMD_SET_MESSAGE_INTERVAL.
Times: ``time_boot_ms`` / ``time_usec`` are simulated time; SYSTEM_TIME's Unix time is
the host's. The truth is sent without sensor noise; HIGHRES_IMU's magnetometer is the
World Magnetic Model's field at the vehicle (``sitl.physics.sensors.EarthField``)
rotated into the body. VFR_HUD's airspeed is the equivalent airspeed (TAS sqrt(rho /
rho0)), standing for the indicated airspeed. Home is each vehicle's initial position on the ground.

Parameters (PARAM_REQUEST_LIST / _READ / PARAM_SET, all REAL32)
--------------------------------------------------------------
The simulator's own, ``sitl.runtime.params`` (the loop's table, which Zenoh serves too):
wind, turbulence, temperature offset, QNH, speed-up, pause, control timeout, and
read-only step and frame rate. A value refused (not finite, out of range, not allowed or
read-only) gets the unchanged value in reply, with a STATUSTEXT saying why.

Commands (COMMAND_LONG and COMMAND_INT; anything else gets MAV_RESULT_UNSUPPORTED)
-------------------------------------------------------------------------------
REQUEST_MESSAGE (512), SET_MESSAGE_INTERVAL (511), GET_MESSAGE_INTERVAL (510),
REQUEST_AUTOPILOT_CAPABILITIES (520), REQUEST_PROTOCOL_VERSION (519),
GET_HOME_POSITION (410), DO_PAUSE_CONTINUE (193: param1 0 pause, 1 continue),
PREFLIGHT_REBOOT_SHUTDOWN (246, param1 = 1: reset to the initial condition),
DO_SET_PARAMETER (180: param1 parameter index, param2 value). Missions: empty mission,
fence and rally lists (MISSION_COUNT 0 for each mission_type); uploads of more than zero
items are refused with MAV_MISSION_NO_SPACE. REQUEST_MESSAGE of STATUSTEXT (253) answers
with the receive counters. MAVFTP requests get a NAK (no file system), so ground stations
fall back to the parameter protocol at once. TIMESYNC and PING requests are answered.

Piloting (source ``mavlink`` of the control arbiter, see ``sitl.runtime.loop``)
--------------------------------------------------------------------
- MANUAL_CONTROL: ``x`` is the stick forward (+1000) / back (-1000), so
  ``pitch = -x / 1000`` (stick forward = nose down; our +1 is stick back, nose up);
  ``roll = y / 1000`` (right = right wing down); ``yaw = r / 1000`` with r > 0 = right
  pedal, as ArduPilot and PX4 read it (the MAVLink text calls +r counter-clockwise, no
  autopilot follows it); ``throttle = z / 1000`` (0..1000). INT16_MAX: axis not given.
- RC_CHANNELS_OVERRIDE (ArduPilot's default RCMAP, PWM 1000..2000 us): channel 1 roll
  ``(pwm - 1500) / 500``, 2 pitch ``(pwm - 1500) / 500`` (high = stick back, nose up, as
  ArduPilot's pitch input), 3 throttle ``(pwm - 1000) / 1000``, 4 yaw
  ``(pwm - 1500) / 500``; 0 and 65535 leave a channel unchanged.
Values out of range are clamped by ``sitl.physics.controls.sanitize`` and counted there.
- The parking brake: the pilot's first throttle beyond BRAKE_RELEASE_THROTTLE releases it
  (as the autopilot bridges do), and from then on the pilot's controls hold it off;
  MAV_CMD_COMPONENT_ARM_DISARM arms (param1 1: brake off) and disarms (0: brake on).
  A reset sets it back to the scenario's.

Bad input and the counters
--------------------------
Every item the parser meets is counted once in ``rx.received`` and is either accepted or
dropped with one reason (``REASONS``): ``garbage`` (a run of bytes that starts no
frame), ``truncated`` (a frame cut by the end of a datagram or of a TCP connection),
``bad_crc``, ``unknown_id`` (no definition, so no CRC check possible), ``bad_length``
(payload longer than the message), ``incompat_flags`` (unknown MAVLink 2 flags),
``unsigned`` / ``bad_signature`` (with signing on), ``decode_error``, ``other_system``
(target system not ours), ``other_component`` (target component not 0 or 1),
``bad_value`` (NaN, infinite or out-of-range values in a field that is used). So
``received == accepted + sum(dropped)``. SYS_STATUS carries them: ``errors_comm`` all
drops, ``errors_count1`` bad_crc, ``errors_count2`` garbage + truncated,
``errors_count3`` unknown_id, ``errors_count4`` the other reasons, ``drop_rate_comm``
drops / received (c%); a STATUSTEXT and a log line sum them up at most every
``RX_REPORT_S`` while they grow; :meth:`MavlinkBridge.stats` returns all of them.

Signing (``key``, 32 bytes; see :func:`load_key`): outgoing frames are signed; incoming
frames must be signed with the key, with timestamps that increase per (link, system,
component) stream, else they are dropped (``unsigned``, ``bad_signature``).
"""

import hashlib
import ipaddress
import math
import socket
import struct
import sys
import time
import traceback

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from bridge import mavlink_wire as wire
from bridge.ardupilot_reply import BRAKE_RELEASE_THROTTLE
from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment as E
from sitl.physics import frames
from sitl.physics import sensors as SN
from sitl.physics.environment import atmosphere
from sitl.runtime.loop import SEV_INFO, SEV_NOTICE, SEV_WARNING, SOURCE_MAVLINK
from sitl.runtime.params import SimParams

DEFAULT_GCS = ("127.0.0.1", 14550)
DEFAULT_UDP_LISTEN = 5763
DEFAULT_TCP_LISTEN = 5762
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
PEER_TIMEOUT_S = 30.0
MAX_UDP_PEERS = 16
"""A listening UDP port sends to at most this many peers (the first ones heard)."""
MAX_DATAGRAMS_PER_POLL = 2000
TCP_OUTBOX_MAX = 1 << 20
RX_REPORT_S = 5.0
SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00:00 UTC, the signing timestamp's origin
INT16_MAX = 32767
UINT16_MAX = 65535

DEFAULT_RATES_HZ = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 10.0,
    "ATTITUDE_QUATERNION": 10.0,
    "HIGHRES_IMU": 10.0,
    "GLOBAL_POSITION_INT": 5.0,
    "LOCAL_POSITION_NED": 5.0,
    "GPS_RAW_INT": 5.0,
    "SIM_STATE": 5.0,
    "VFR_HUD": 4.0,
    "RC_CHANNELS": 4.0,
    "SCALED_PRESSURE": 2.0,
}
ON_REQUEST = ("AUTOPILOT_VERSION", "PROTOCOL_VERSION", "HOME_POSITION", "GPS_GLOBAL_ORIGIN")
STREAM_GROUPS = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: ("HIGHRES_IMU", "SCALED_PRESSURE"),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "EXTENDED_SYS_STATE"),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("RC_CHANNELS",),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE", "ATTITUDE_QUATERNION", "SIM_STATE"),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME",),
}
"""REQUEST_DATA_STREAM groups; MAV_DATA_STREAM_ALL is all of them (not HEARTBEAT)."""

# MAVFTP (FILE_TRANSFER_PROTOCOL payload) opcodes and errors used for the NAK replies
FTP_TERMINATE_SESSION = 1
FTP_RESET_SESSIONS = 2
FTP_OPEN_OPS = (3, 4, 6, 11)  # ListDirectory, OpenFileRO, CreateFile, OpenFileWO
FTP_ACK = 128
FTP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10

REASONS = (
    "garbage",
    "truncated",
    "bad_crc",
    "unknown_id",
    "bad_length",
    "incompat_flags",
    "unsigned",
    "bad_signature",
    "decode_error",
    "other_system",
    "other_component",
    "bad_value",
)

STREAMABLE = tuple(DEFAULT_RATES_HZ)
REQUESTABLE = STREAMABLE + ON_REQUEST


MISSION_TYPES = (
    mavlink.MAV_MISSION_TYPE_MISSION,
    mavlink.MAV_MISSION_TYPE_FENCE,
    mavlink.MAV_MISSION_TYPE_RALLY,
)
"""The mission lists served (all empty); MISSION_CLEAR_ALL also takes
MAV_MISSION_TYPE_ALL. Other types are answered MAV_MISSION_UNSUPPORTED."""


class MAVLink_protocol_version_message(mavlink.MAVLink_message):  # noqa: N801 - pymavlink's
    """PROTOCOL_VERSION (id 300, MAVLink 2 only), missing from pymavlink's dialects: the
    version, min_version, max_version (uint16) and the two 8-byte hashes; CRC extra 217."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    fieldnames = [
        "version",
        "min_version",
        "max_version",
        "spec_version_hash",
        "library_version_hash",
    ]
    ordered_fieldnames = fieldnames
    crc_extra = 217
    unpacker = struct.Struct("<HHH8s8s")

    def __init__(self, version, min_version, max_version, spec_version_hash, library_version_hash):
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = bytes(spec_version_hash)
        self.library_version_hash = bytes(library_version_hash)

    def pack(self, mav, force_mavlink1=False):
        payload = self.unpacker.pack(
            self.version,
            self.min_version,
            self.max_version,
            self.spec_version_hash,
            self.library_version_hash,
        )
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def message_name(msgid):
    """Name of a message id (pymavlink's dialect, plus PROTOCOL_VERSION), or None."""
    if msgid == MAVLink_protocol_version_message.id:
        return MAVLink_protocol_version_message.msgname
    cls = mavlink.mavlink_map.get(msgid)
    return None if cls is None else cls.msgname


def parse_endpoint(text):
    """``udp:HOST:PORT``, ``udpout:HOST:PORT`` or ``HOST:PORT`` -> (host, port)."""
    body = text
    for prefix in ("udpout:", "udp:"):
        if text.startswith(prefix):
            body = text[len(prefix) :]
            break
    host, sep, port = body.rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected udp:HOST:PORT, got {text!r}")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"bad port in {text!r}") from None
    if not 0 < number < 65536:
        raise ValueError(f"port out of range in {text!r}")
    return host, number


def load_key(path):
    """A signing key from a file: 64 hex digits are the 32-byte key itself; any other
    content is a passphrase, whose SHA-256 is the key (MAVProxy's ``signing setup``)."""
    with open(path, "rb") as f:
        text = f.read().strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
        if len(key) == 32:
            return key
    except (UnicodeDecodeError, ValueError):
        pass
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    return hashlib.sha256(text).digest()


def _signing_now():
    return int((time.time() - SIGNING_EPOCH_S) * 1e5)


# ------------------------------------------------------------------------- framing
class RxCounters:
    """What the endpoint received: ``received == accepted + sum(dropped.values())``."""

    def __init__(self):
        self.received = 0
        self.accepted = 0
        self.dropped = dict.fromkeys(REASONS, 0)
        self.by_type = {}
        self.datagrams = 0
        self.bytes = 0
        self.garbage_bytes = 0

    def drop(self, reason):
        self.received += 1
        self.dropped[reason] += 1

    def drop_bytes(self, reason, n_bytes):
        """:func:`bridge.mavlink_wire.split_frames`'s count of an item that is no frame."""
        self.drop(reason)
        if reason == "garbage":
            self.garbage_bytes += n_bytes

    def accept(self, name):
        self.received += 1
        self.accepted += 1
        self.by_type[name] = self.by_type.get(name, 0) + 1

    def total_dropped(self):
        return sum(self.dropped.values())

    def as_dict(self):
        return {
            "received": self.received,
            "accepted": self.accepted,
            "dropped": dict(self.dropped),
            "datagrams": self.datagrams,
            "bytes": self.bytes,
            "garbage_bytes": self.garbage_bytes,
            "by_type": dict(sorted(self.by_type.items())),
        }


# --------------------------------------------------------------------------- links
def _read_datagrams(sock, bridge, senders=None, now=None):
    """Hand the datagrams waiting on ``sock`` (at most MAX_DATAGRAMS_PER_POLL) to the
    bridge; with ``senders``, note there as last heard at ``now`` each sender whose
    datagram held a frame that passed the checks (CRC and, with a key, the signature),
    at most MAX_UDP_PEERS of them: garbage, or a spoofed source, earns no telemetry."""
    for _ in range(MAX_DATAGRAMS_PER_POLL):
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # ICMP port unreachable from an absent listener, and the like
            continue
        valid = bridge._datagram(data, f"udp {addr[0]}:{addr[1]}")
        if senders is not None and valid and (addr in senders or len(senders) < MAX_UDP_PEERS):
            senders[addr] = now


class _UdpOut:
    """Sends to one ground station's address; receives its replies on the same socket."""

    def __init__(self, host, port):
        addr = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
        self.addr = addr
        loopback = ipaddress.ip_address(addr[0]).is_loopback
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1" if loopback else "0.0.0.0", 0))
        self.sock.setblocking(False)
        self.send_errors = 0
        self.description = f"udp {addr[0]}:{addr[1]} (sending to)"

    def send(self, frame, now):
        try:
            self.sock.sendto(frame, self.addr)
        except OSError:
            self.send_errors += 1

    def receive(self, bridge, now):
        _read_datagrams(self.sock, bridge)

    def close(self):
        self.sock.close()


class _UdpListen:
    """A listening UDP port: whoever sends to it is sent everything until silent."""

    def __init__(self, host, port):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peers = {}
        self.send_errors = 0
        self.description = f"udp {host}:{self.port} (listening)"

    def send(self, frame, now):
        for addr, seen in list(self.peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del self.peers[addr]
                continue
            try:
                self.sock.sendto(frame, addr)
            except OSError:
                self.send_errors += 1

    def receive(self, bridge, now):
        _read_datagrams(self.sock, bridge, self.peers, now)

    def close(self):
        self.sock.close()


class _TcpClient:
    def __init__(self, sock, addr):
        self.sock = sock
        self.addr = addr
        self.inbox = bytearray()
        self.outbox = bytearray()
        self.name = f"tcp {addr[0]}:{addr[1]}"


class _TcpListen:
    """A listening TCP port with any number of clients, each a byte stream."""

    def __init__(self, host, port):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(8)
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.clients = []
        self.send_errors = 0
        self.dropped_clients = 0
        self.description = f"tcp {host}:{self.port} (listening)"
        self.bridge = None

    def send(self, frame, now):
        for c in list(self.clients):
            c.outbox += frame
            self._flush(c)

    def _flush(self, c):
        try:
            while c.outbox:
                sent = c.sock.send(c.outbox)
                del c.outbox[:sent]
        except (BlockingIOError, InterruptedError):
            if len(c.outbox) > TCP_OUTBOX_MAX:
                self.dropped_clients += 1
                self._close(c, "not reading")
        except OSError:
            self.send_errors += 1
            self._close(c, "send failed")

    def _close(self, c, why):
        if c in self.clients:
            self.clients.remove(c)
            if c.inbox and self.bridge is not None:
                self.bridge.rx.drop("truncated")
            c.inbox.clear()
            c.sock.close()
            if self.bridge is not None:
                self.bridge._log(f"{c.name} disconnected ({why})")

    def receive(self, bridge, now):
        self.bridge = bridge
        while True:
            try:
                sock, addr = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _TcpClient(sock, addr)
            self.clients.append(c)
            bridge._log(f"{c.name} connected")
        for c in list(self.clients):
            for _ in range(64):
                try:
                    data = c.sock.recv(65536)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    self._close(c, "receive failed")
                    break
                if not data:
                    self._close(c, "closed by peer")
                    break
                bridge._bytes(data, c.inbox, c.name)

    def close(self):
        for c in list(self.clients):
            c.sock.close()
        self.clients.clear()
        self.sock.close()


# -------------------------------------------------------------------------- bridge
def _i(value, lo, hi):
    """Nearest integer clamped to [lo, hi]; 0 for a non-finite value (never raises)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return 0
    if not math.isfinite(v):
        return 0
    return int(min(max(round(v), lo), hi))


def _f(value):
    v = float(value)
    return v if math.isfinite(v) else 0.0


class MavlinkBridge:
    """The MAVLink endpoint of a :class:`sitl.runtime.sim.Simulation`; a loop input and output.

    ``loop`` (a :class:`sitl.runtime.loop.Loop`) receives pause, resume, reset and speedup
    commands and gives the load; ``arbiter`` receives the pilot's controls. ``gcs`` is a
    list of (host, port) to send to; ``udp_listen`` / ``tcp_listen`` are ports (0: any
    free port) or None; ``host`` is where the listeners bind. ``tlog`` is an object with
    ``write(frame)`` (``bridge.tlog.TlogWriter``). Call :meth:`open` before use.
    """

    def __init__(
        self,
        sim,
        *,
        loop=None,
        arbiter=None,
        gcs=(DEFAULT_GCS,),
        udp_listen=DEFAULT_UDP_LISTEN,
        tcp_listen=DEFAULT_TCP_LISTEN,
        host="127.0.0.1",
        mavlink1=False,
        key=None,
        tlog=None,
        sysid_base=1,
        clock=time.monotonic,
        rates_hz=None,
    ):
        if key is not None and mavlink1:
            raise ValueError("MAVLink 1 cannot be signed: use MAVLink 2 with a key")
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self.sim = sim
        self.loop = loop
        self.arbiter = arbiter if arbiter is not None else getattr(loop, "arbiter", None)
        self.gcs = list(gcs)
        self.udp_listen = udp_listen
        self.tcp_listen = tcp_listen
        self.host = host
        self.mavlink1 = mavlink1
        self.key = key
        self.tlog = tlog
        self.clock = clock
        self.vehicles = sim.vehicles()
        self.sysids = [sysid_base + k for k in range(len(self.vehicles))]
        if not all(1 <= s <= 255 for s in self.sysids):
            raise ValueError(f"system ids {self.sysids[0]}..{self.sysids[-1]} outside 1..255")
        self._k_of = {s: k for k, s in enumerate(self.sysids)}
        self.links = []
        self.rx = RxCounters()
        self.tx_frames = 0
        self.tx_bytes = 0
        self.tx_by_type = {}
        self.ignored = {}
        self.params_set = 0
        self.params_refused = 0
        self.handler_errors = 0
        self.commands = {}
        self.gcs_seen = {}
        self._decoder = mavlink.MAVLink(None)
        self._mavs = []
        for s in self.sysids:
            mav = mavlink.MAVLink(None, srcSystem=s, srcComponent=COMPONENT_ID)
            if key is not None:
                mav.signing.secret_key = key
                mav.signing.sign_outgoing = True
                mav.signing.link_id = 0
                mav.signing.timestamp = _signing_now()
            self._mavs.append(mav)
        self._sig_streams = {}
        self._v1_len = {}
        if mavlink1:
            from pymavlink.dialects.v10 import ardupilotmega as v10

            self._v1_len = {i: cls.unpacker.size for i, cls in v10.mavlink_map.items()}
        rates = dict(DEFAULT_RATES_HZ)
        rates.update(rates_hz or {})
        self.intervals = [
            {n: (1.0 / hz if hz and hz > 0 else None) for n, hz in rates.items()}
            for _ in self.vehicles
        ]
        self._next_due = [dict.fromkeys(rates, -math.inf) for _ in self.vehicles]
        self._rx_reported = (0, 0)
        self._rx_report_at = -math.inf
        self._statustext_id = 0
        self._brake_off = [False] * len(self.vehicles)  # per vehicle: the pilot released it
        self._outs = None
        self._home = self._homes()
        self.field = SN.EarthField()  # HIGHRES_IMU's magnetometer: the WMM at each vehicle
        self.sim_params = loop.params if loop is not None else SimParams(sim, None, self.arbiter)
        self.params = self.sim_params.params

    # ------------------------------------------------------------------ life cycle
    def open(self):
        """Bind the endpoints; returns (descriptions, warnings) as lists of strings."""
        made, warnings = [], []
        specs = [("udp-out", h, p) for h, p in self.gcs]
        if self.udp_listen is not None:
            specs.append(("udp-listen", self.host, self.udp_listen))
        if self.tcp_listen is not None:
            specs.append(("tcp-listen", self.host, self.tcp_listen))
        for kind, h, p in specs:
            try:
                if kind == "udp-out":
                    link = _UdpOut(h, p)
                elif kind == "udp-listen":
                    link = _UdpListen(h, p)
                else:
                    link = _TcpListen(h, p)
            except OSError as e:
                warnings.append(f"MAVLink {kind} {h}:{p}: {e.strerror or e}; endpoint off")
                continue
            self.links.append(link)
            made.append(link.description)
        return made, warnings

    def ports(self):
        """{"udp": port, "tcp": port} of the listeners that are open."""
        out = {}
        for link in self.links:
            if isinstance(link, _UdpListen):
                out["udp"] = link.port
            elif isinstance(link, _TcpListen):
                out["tcp"] = link.port
        return out

    def close(self):
        for link in self.links:
            link.close()
        self.links = []

    def on_finish(self, sim):
        if self.rx.total_dropped() != self._rx_reported[1]:
            self._report_rx(force=True)

    def on_reset(self, sim):
        self._outs = None
        self._brake_off = [False] * len(self.vehicles)

    # ----------------------------------------------------------------------- events
    def _log(self, text, severity=SEV_INFO):
        """An event: through the loop (log line + STATUSTEXT) or STATUSTEXT alone."""
        if self.loop is not None:
            self.loop.report(f"mavlink: {text}", severity)
        else:
            self.on_event(f"mavlink: {text}", severity, None)

    def on_event(self, text, severity=SEV_INFO, vehicle=None):
        """Loop event listener: a STATUSTEXT from the vehicle concerned (or from all)."""
        ks = range(len(self.vehicles)) if vehicle is None else (vehicle,)
        for k in ks:
            self._statustext(k, text, severity)

    def _statustext(self, k, text, severity):
        data = text.encode("ascii", "replace")
        if self.mavlink1:
            chunks = [data[i : i + 50] for i in range(0, len(data), 50)] or [b""]
            for c in chunks:
                self._send(k, mavlink.MAVLink_statustext_message(severity, c))
            return
        chunks = [data[i : i + 50] for i in range(0, len(data), 50)] or [b""]
        if len(chunks) == 1:
            self._send(k, mavlink.MAVLink_statustext_message(severity, chunks[0]))
            return
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        self._statustext_id = self._statustext_id % 65535 + 1
        for seq, c in enumerate(chunks):
            msg = mavlink.MAVLink_statustext_message(severity, c, self._statustext_id, seq)
            self._send(k, msg)

    def rx_summary(self):
        rx = self.rx
        parts = ", ".join(f"{r} {n}" for r, n in rx.dropped.items() if n)
        text = f"rx {rx.received} frames: {rx.accepted} ok, {rx.total_dropped()} dropped"
        return text + (f" ({parts})" if parts else "")

    def _report_rx(self, force=False):
        now = self.clock()
        state = (self.rx.received, self.rx.total_dropped())
        if state[1] == self._rx_reported[1] and not force:
            return
        if not force and now - self._rx_report_at < RX_REPORT_S:
            return
        self._rx_report_at = now
        self._rx_reported = state
        if state[1] or force:
            self._log(self.rx_summary(), SEV_WARNING if state[1] else SEV_INFO)

    # --------------------------------------------------------------------- sending
    def _send(self, k, msg):
        mav = self._mavs[k]
        if self.mavlink1:
            if msg.id > 255:
                return False
            frame = bytearray(msg.pack(mav, force_mavlink1=True))
            base = self._v1_len.get(msg.id)
            if base is not None and len(frame) - 8 > base:
                payload = frame[6 : 6 + base]
                frame = bytearray(frame[:6]) + payload
                frame[1] = base
                frame = wire.with_crc(frame, msg.crc_extra)
            frame = bytes(frame)
        else:
            if self.key is not None:
                mav.signing.timestamp = max(mav.signing.timestamp, _signing_now())
            frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.tx_frames += 1
        self.tx_bytes += len(frame)
        name = msg.msgname
        self.tx_by_type[name] = self.tx_by_type.get(name, 0) + 1
        if self.tlog is not None:
            self.tlog.write(frame)
        now = self.clock()
        for link in self.links:
            link.send(frame, now)
        return True

    # ------------------------------------------------------------------ telemetry
    def _outputs(self):
        if self._outs is None:
            rows = {}
            for fleet, out in self.sim.outputs():
                for i in range(out.shape[0]):
                    rows[(id(fleet), i)] = out[i]
            self._outs = [rows[(id(f), i)] for _, f, i in self.vehicles]
        return self._outs

    def _homes(self):
        ground = self.sim.env.params[E.E_GROUND_H_M]
        homes = []
        for _, fleet, i in self.vehicles:
            out = {id(f): o for f, o in self.sim.outputs()}[id(fleet)][i]
            agl = out[D.O_H_MSL_M] - ground
            homes.append(
                {
                    "lat_deg": out[D.O_LAT_DEG],
                    "lon_deg": out[D.O_LON_DEG],
                    "h_m": ground,
                    "n_m": out[D.O_N_M],
                    "e_m": out[D.O_E_M],
                    "d_m": out[D.O_D_M] + agl,
                }
            )
        return homes

    def on_frame(self, sim, t_s):
        """Loop output: send the telemetry that is due."""
        now = self.clock()
        self._outs = None
        for k in range(len(self.vehicles)):
            due = self._next_due[k]
            for name, interval in self.intervals[k].items():
                if interval is None or now < due[name]:
                    continue
                nxt = due[name] + interval
                due[name] = nxt if nxt > now else now + interval
                self._send_named(k, name)
        self._report_rx()

    def _send_named(self, k, name):
        msg = self._build(k, name)
        return msg is not None and self._send(k, msg)

    def _build(self, k, name):
        fn = getattr(self, "_m_" + name.lower(), None)
        if fn is None:
            return None
        o = self._outputs()[k]
        return fn(k, o)

    def _time(self):
        t = self.sim.t_s
        return int(t * 1000.0) & 0xFFFFFFFF, int(t * 1e6)

    def _m_heartbeat(self, k, o):
        paused = self.loop is not None and self.loop.paused
        base_mode = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_STANDBY if paused else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC, base_mode, 0, state, 3
        )

    SENSORS = (
        mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
        | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
        | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    )

    def _m_sys_status(self, k, o):
        rx = self.rx
        d = rx.dropped
        load = 0 if self.loop is None else _i(1000.0 * min(self.loop.load(), 1.0), 0, 1000)
        total = rx.total_dropped()
        rate = _i(10000.0 * total / rx.received, 0, 10000) if rx.received else 0
        other = total - d["bad_crc"] - d["garbage"] - d["truncated"] - d["unknown_id"]
        s = self.SENSORS
        return mavlink.MAVLink_sys_status_message(
            s,
            s,
            s,
            load,
            UINT16_MAX,
            -1,
            -1,
            rate,
            total & 0xFFFF,
            d["bad_crc"] & 0xFFFF,
            (d["garbage"] + d["truncated"]) & 0xFFFF,
            d["unknown_id"] & 0xFFFF,
            other & 0xFFFF,
        )

    def _m_system_time(self, k, o):
        ms, _ = self._time()
        return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), ms)

    def _in_air(self, o):
        return o[D.O_H_MSL_M] - self.sim.env.params[E.E_GROUND_H_M] > 1.0

    def _m_extended_sys_state(self, k, o):
        landed = (
            mavlink.MAV_LANDED_STATE_IN_AIR
            if self._in_air(o)
            else mavlink.MAV_LANDED_STATE_ON_GROUND
        )
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    @staticmethod
    def _euler(o):
        return (
            math.radians(o[D.O_ROLL_DEG]),
            math.radians(o[D.O_PITCH_DEG]),
            math.radians(o[D.O_YAW_DEG]),
        )

    def _m_attitude(self, k, o):
        ms, _ = self._time()
        r, p, y = self._euler(o)
        y = math.atan2(math.sin(y), math.cos(y))
        return mavlink.MAVLink_attitude_message(
            ms, _f(r), _f(p), _f(y), _f(o[D.O_P_RADPS]), _f(o[D.O_Q_RADPS]), _f(o[D.O_R_RADPS])
        )

    def _m_attitude_quaternion(self, k, o):
        ms, _ = self._time()
        q = frames.euler_to_quat(*self._euler(o))
        return mavlink.MAVLink_attitude_quaternion_message(
            ms,
            *(_f(v) for v in q),
            _f(o[D.O_P_RADPS]),
            _f(o[D.O_Q_RADPS]),
            _f(o[D.O_R_RADPS]),
            [0.0, 0.0, 0.0, 0.0],
        )

    @staticmethod
    def _cdeg(deg):
        return _i((deg % 360.0) * 100.0, 0, 35999)

    def _m_global_position_int(self, k, o):
        ms, _ = self._time()
        h = o[D.O_H_MSL_M]
        return mavlink.MAVLink_global_position_int_message(
            ms,
            _i(o[D.O_LAT_DEG] * 1e7, -900000000, 900000000),
            _i(o[D.O_LON_DEG] * 1e7, -1800000000, 1800000000),
            _i(h * 1000.0, -(2**31), 2**31 - 1),
            _i((h - self._home[k]["h_m"]) * 1000.0, -(2**31), 2**31 - 1),
            _i(o[D.O_VN_MPS] * 100.0, -32767, 32767),
            _i(o[D.O_VE_MPS] * 100.0, -32767, 32767),
            _i(o[D.O_VD_MPS] * 100.0, -32767, 32767),
            self._cdeg(o[D.O_YAW_DEG]),
        )

    def _m_local_position_ned(self, k, o):
        ms, _ = self._time()
        return mavlink.MAVLink_local_position_ned_message(
            ms,
            _f(o[D.O_N_M]),
            _f(o[D.O_E_M]),
            _f(o[D.O_D_M]),
            _f(o[D.O_VN_MPS]),
            _f(o[D.O_VE_MPS]),
            _f(o[D.O_VD_MPS]),
        )

    def _m_gps_raw_int(self, k, o):
        _, us = self._time()
        vn, ve = o[D.O_VN_MPS], o[D.O_VE_MPS]
        gs = math.hypot(vn, ve)
        cog = math.degrees(math.atan2(ve, vn))
        alt = _i(o[D.O_H_MSL_M] * 1000.0, -(2**31), 2**31 - 1)
        return mavlink.MAVLink_gps_raw_int_message(
            us,
            mavlink.GPS_FIX_TYPE_3D_FIX,
            _i(o[D.O_LAT_DEG] * 1e7, -900000000, 900000000),
            _i(o[D.O_LON_DEG] * 1e7, -1800000000, 1800000000),
            alt,
            100,
            100,
            _i(gs * 100.0, 0, 65534),
            self._cdeg(cog),
            12,
            alt,
            500,
            800,
            100,
            1000,
            0,
        )

    def _m_vfr_hud(self, k, o):
        vn, ve = o[D.O_VN_MPS], o[D.O_VE_MPS]
        eas = o[D.O_AIRSPEED_MPS] * math.sqrt(max(o[D.O_RHO_KGPM3], 0.0) / 1.225)
        return mavlink.MAVLink_vfr_hud_message(
            _f(eas),
            _f(math.hypot(vn, ve)),
            _i(o[D.O_YAW_DEG] % 360.0, 0, 359),
            _i(o[D.O_THROTTLE] * 100.0, 0, 100),
            _f(o[D.O_H_MSL_M]),
            _f(-o[D.O_VD_MPS]),
        )

    def _m_scaled_pressure(self, k, o):
        ms, _ = self._time()
        return mavlink.MAVLink_scaled_pressure_message(
            ms,
            _f(o[D.O_P_STATIC_PA] / 100.0),
            _f(o[D.O_QBAR_PA] / 100.0),
            _i((o[D.O_T_K] - 273.15) * 100.0, -32767, 32767),
            0,
        )

    def _m_highres_imu(self, k, o):
        _, us = self._time()
        r, p, y = self._euler(o)
        c = frames.euler_to_dcm(r, p, y)
        mx, my, mz = frames.mat_t_vec(c, *self.field.at(k, o))
        ps = o[D.O_P_STATIC_PA]
        p_alt = atmosphere.pressure_altitude_m(ps)
        return mavlink.MAVLink_highres_imu_message(
            us,
            _f(o[D.O_AX_B_MPS2]),
            _f(o[D.O_AY_B_MPS2]),
            _f(o[D.O_AZ_B_MPS2]),
            _f(o[D.O_P_I_RADPS]),
            _f(o[D.O_Q_I_RADPS]),
            _f(o[D.O_R_I_RADPS]),
            _f(mx),
            _f(my),
            _f(mz),
            _f(ps / 100.0),
            _f(o[D.O_QBAR_PA] / 100.0),
            _f(p_alt),
            _f(o[D.O_T_K] - 273.15),
            0x1FFF,
            0,
        )

    def _m_rc_channels(self, k, o):
        ms, _ = self._time()
        _, fleet, i = self.vehicles[k]
        u = fleet.u[i]
        chans = [
            _i(1500 + 500 * u[C.U_ROLL], 1000, 2000),
            _i(1500 + 500 * u[C.U_PITCH], 1000, 2000),
            _i(1000 + 1000 * u[C.U_THROTTLE], 1000, 2000),
            _i(1500 + 500 * u[C.U_YAW], 1000, 2000),
        ] + [UINT16_MAX] * 14
        return mavlink.MAVLink_rc_channels_message(ms, 4, *chans, 255)

    def _m_sim_state(self, k, o):
        r, p, y = self._euler(o)
        q = frames.euler_to_quat(r, p, y)
        lat, lon = o[D.O_LAT_DEG], o[D.O_LON_DEG]
        return mavlink.MAVLink_sim_state_message(
            *(_f(v) for v in q),
            _f(r),
            _f(p),
            _f(y),
            _f(o[D.O_AX_B_MPS2]),
            _f(o[D.O_AY_B_MPS2]),
            _f(o[D.O_AZ_B_MPS2]),
            _f(o[D.O_P_I_RADPS]),
            _f(o[D.O_Q_I_RADPS]),
            _f(o[D.O_R_I_RADPS]),
            _f(lat),
            _f(lon),
            _f(o[D.O_H_MSL_M]),
            0.0,
            0.0,
            _f(o[D.O_VN_MPS]),
            _f(o[D.O_VE_MPS]),
            _f(o[D.O_VD_MPS]),
            _i(lat * 1e7, -900000000, 900000000),
            _i(lon * 1e7, -1800000000, 1800000000),
        )

    def _m_home_position(self, k, o):
        h = self._home[k]
        _, us = self._time()
        return mavlink.MAVLink_home_position_message(
            _i(h["lat_deg"] * 1e7, -900000000, 900000000),
            _i(h["lon_deg"] * 1e7, -1800000000, 1800000000),
            _i(h["h_m"] * 1000.0, -(2**31), 2**31 - 1),
            _f(h["n_m"]),
            _f(h["e_m"]),
            _f(h["d_m"]),
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            us,
        )

    def _m_gps_global_origin(self, k, o):
        p = self.sim.env.params
        _, us = self._time()
        return mavlink.MAVLink_gps_global_origin_message(
            _i(math.degrees(p[E.E_LAT0_RAD]) * 1e7, -900000000, 900000000),
            _i(math.degrees(p[E.E_LON0_RAD]) * 1e7, -1800000000, 1800000000),
            _i(p[E.E_H0_M] * 1000.0, -(2**31), 2**31 - 1),
            us,
        )

    def _m_autopilot_version(self, k, o):
        try:
            from importlib.metadata import version

            parts = [int(x) for x in version("sitl").split(".")[:3]]
        except Exception:
            parts = [0, 0, 0]
        parts += [0] * (3 - len(parts))
        sw = (parts[0] << 24) | (parts[1] << 16) | (parts[2] << 8) | 0  # FIRMWARE_VERSION_TYPE_DEV
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
        )
        if not self.mavlink1:
            caps |= mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        zeros8 = [0] * 8
        return mavlink.MAVLink_autopilot_version_message(
            caps, sw, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, self.sysids[k], [0] * 18
        )

    def _m_protocol_version(self, k, o):
        return MAVLink_protocol_version_message(200, 100, 200, bytes(8), bytes(8))

    # ----------------------------------------------------------------- parameters
    def _param_value(self, k, index, value=None):
        p = self.params[index]
        v = p.get() if value is None else value
        msg = mavlink.MAVLink_param_value_message(
            p.name.encode(), _f(v), mavlink.MAV_PARAM_TYPE_REAL32, len(self.params), index
        )
        self._send(k, msg)

    def _param_index(self, name):
        return self.sim_params.index(name)

    def set_param(self, index, value):
        """Set parameter ``index``; returns (ok, value in force, reason)."""
        return self.sim_params.set(index, value)

    def _apply_param(self, ks, index, value):
        """PARAM_SET / DO_SET_PARAMETER: set, reply, report. Returns the drop reason."""
        p = self.params[index]
        ok, now, why = self.set_param(index, value)
        for k in ks:
            self._param_value(k, index, now)
        if ok:
            self.params_set += 1
            self._log(f"{p.name} = {now:g}", SEV_NOTICE)
            return None
        self.params_refused += 1
        self._log(f"{p.name} = {float(value):g}: {why}; kept {p.get():g}", SEV_WARNING)
        return "bad_value" if why != "read-only" else None

    # ----------------------------------------------------------------- receiving
    def poll(self, sim):
        """Loop input: read every endpoint and act on what arrived."""
        now = self.clock()
        self._outs = None
        for link in list(self.links):
            link.receive(self, now)

    def _datagram(self, data, via):
        """Act on one UDP datagram; returns how many of its frames passed the checks."""
        self.rx.datagrams += 1
        return self._bytes(data, bytearray(data), via, stream=False)

    def _bytes(self, data, buf, via, stream=True):
        """Frames from ``buf`` (for TCP, ``data`` is appended to the client's buffer);
        returns how many passed the checks."""
        if stream:
            buf += data
        self.rx.bytes += len(data)
        return sum(self._frame(f, via) for f in wire.split_frames(buf, self.rx.drop_bytes, stream))

    def _frame(self, frame, via):
        """Check one frame and act on it; returns whether it passed the checks (CRC and,
        with a key, the signature), whatever became of it after."""
        rx = self.rx
        head = wire.Header(frame)
        reason = wire.check(frame, head)
        if reason is not None:
            rx.drop(reason)
            return False
        if self.key is not None:
            if not head.signed:
                rx.drop("unsigned")
                return False
            if not self._signature_ok(frame, head.sysid, head.compid):
                rx.drop("bad_signature")
                return False
        try:
            msg = self._decoder.decode(bytearray(frame))
        except Exception:
            rx.drop("decode_error")
            return True
        try:
            reason = self._dispatch(msg, via)
        except (ValueError, OverflowError, struct.error):
            reason = "bad_value"
        except Exception:  # a handler bug: counted, shown once, never out of the loop
            reason = "bad_value"
            self.handler_errors += 1
            if self.handler_errors == 1:
                traceback.print_exc(file=sys.stderr)
        if reason is None:
            rx.accept(msg.get_type())
            if self.tlog is not None:
                self.tlog.write(frame)
        else:
            rx.drop(reason)
        return True

    def _signature_ok(self, frame, sysid, compid):
        block = frame[-mavlink.MAVLINK_SIGNATURE_BLOCK_LEN :]
        link_id = block[0]
        stamp = int.from_bytes(block[1:7], "little")
        expect = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if expect != block[7:]:
            return False
        stream = (link_id, sysid, compid)
        last = self._sig_streams.get(stream)
        if last is None:
            if stamp + 6_000_000 < _signing_now():  # a new stream: at most 1 min old
                return False
        elif stamp <= last:
            return False
        self._sig_streams[stream] = stamp
        return True

    def _targets(self, msg):
        """Vehicles a message is for: [k...], or a drop reason string."""
        ts = msg.target if msg.msgname == "MANUAL_CONTROL" else getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, COMPONENT_ID):
            return "other_component"
        if ts is None or ts == 0:
            return list(range(len(self.vehicles)))
        k = self._k_of.get(ts)
        return "other_system" if k is None else [k]

    def _dispatch(self, msg, via):
        name = msg.msgname
        ks = self._targets(msg)
        if isinstance(ks, str):
            return ks
        handler = getattr(self, "_on_" + name.lower(), None)
        if handler is None:
            self.ignored[name] = self.ignored.get(name, 0) + 1
            return None
        return handler(msg, ks, via)

    # ------------------------------------------------------------------ handlers
    def _on_heartbeat(self, msg, ks, via):
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        if key not in self.gcs_seen and msg.type == mavlink.MAV_TYPE_GCS:
            self._log(f"ground station {key[0]}/{key[1]} on {via}")
        self.gcs_seen[key] = self.clock()
        return None

    def _on_param_request_list(self, msg, ks, via):
        for k in ks:
            for index in range(len(self.params)):
                self._param_value(k, index)
        return None

    def _on_param_request_read(self, msg, ks, via):
        index = msg.param_index
        if index < 0:
            index = self._param_index(msg.param_id)
        if index is None or not 0 <= index < len(self.params):
            self.ignored["PARAM_REQUEST_READ(unknown)"] = (
                self.ignored.get("PARAM_REQUEST_READ(unknown)", 0) + 1
            )
            return None
        for k in ks:
            self._param_value(k, index)
        return None

    def _on_param_set(self, msg, ks, via):
        index = self._param_index(msg.param_id)
        if index is None:
            self.ignored["PARAM_SET(unknown)"] = self.ignored.get("PARAM_SET(unknown)", 0) + 1
            name = msg.param_id if isinstance(msg.param_id, str) else repr(msg.param_id)
            for k in ks:  # no PARAM_VALUE to send: say why, as a refused value is said
                self._statustext(k, f"PARAM_SET: no parameter {name!r}", SEV_WARNING)
            return None
        return self._apply_param(ks, index, msg.param_value)

    def _on_request_data_stream(self, msg, ks, via):
        sid = msg.req_stream_id
        if sid == mavlink.MAV_DATA_STREAM_ALL:
            names = [n for g in STREAM_GROUPS.values() for n in g]
        elif sid in STREAM_GROUPS:
            names = STREAM_GROUPS[sid]
        else:
            return "bad_value"
        on = msg.start_stop != 0 and msg.req_message_rate > 0
        for k in ks:
            for n in names:
                self.intervals[k][n] = 1.0 / msg.req_message_rate if on else None
        return None

    def _on_mission_request_list(self, msg, ks, via):
        if msg.mission_type not in MISSION_TYPES:
            self._mission_ack(msg, ks, mavlink.MAV_MISSION_UNSUPPORTED)
            return "bad_value"
        for k in ks:
            self._send(
                k,
                mavlink.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
                ),
            )
        return None

    def _mission_ack(self, msg, ks, result):
        for k in ks:
            self._send(
                k,
                mavlink.MAVLink_mission_ack_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), result, msg.mission_type
                ),
            )

    def _on_mission_request_int(self, msg, ks, via):
        self._mission_ack(msg, ks, mavlink.MAV_MISSION_INVALID_SEQUENCE)
        return None

    _on_mission_request = _on_mission_request_int

    def _on_mission_count(self, msg, ks, via):
        result = mavlink.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink.MAV_MISSION_NO_SPACE
        self._mission_ack(msg, ks, result)
        return None

    def _on_mission_clear_all(self, msg, ks, via):
        if msg.mission_type not in MISSION_TYPES + (mavlink.MAV_MISSION_TYPE_ALL,):
            self._mission_ack(msg, ks, mavlink.MAV_MISSION_UNSUPPORTED)
            return "bad_value"
        self._mission_ack(msg, ks, mavlink.MAV_MISSION_ACCEPTED)
        return None

    def _on_timesync(self, msg, ks, via):
        if msg.tc1 != 0:  # a reply to a request of ours (we make none)
            return None
        ns = int(self.sim.t_s * 1e9)
        for k in ks:
            self._send(k, mavlink.MAVLink_timesync_message(ns, msg.ts1))
        return None

    def _on_ping(self, msg, ks, via):
        if msg.target_system != 0:  # a reply, not a request
            return None
        for k in ks:
            self._send(
                k,
                mavlink.MAVLink_ping_message(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                ),
            )
        return None

    def _on_file_transfer_protocol(self, msg, ks, via):
        """MAVFTP is not served: every request gets a NAK, so ground stations fall back
        to the parameter protocol at once instead of timing out."""
        data = bytes(msg.payload)
        if len(data) < 12:
            return "bad_value"
        seq, session, opcode = struct.unpack_from("<HBB", data)
        if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
            reply, body = FTP_ACK, b""
        elif opcode in FTP_OPEN_OPS:
            reply, body = FTP_NAK, bytes([FTP_ERR_FILE_NOT_FOUND])
        else:
            reply, body = FTP_NAK, bytes([FTP_ERR_UNKNOWN_COMMAND])
        head = struct.pack(
            "<HBBBBBBI", (seq + 1) & 0xFFFF, session, reply, len(body), opcode, 0, 0, 0
        )
        payload = list((head + body).ljust(251, b"\0"))
        for k in ks:
            self._send(
                k,
                mavlink.MAVLink_file_transfer_protocol_message(
                    0, msg.get_srcSystem(), msg.get_srcComponent(), payload
                ),
            )
        return None

    def _on_manual_control(self, msg, ks, via):
        values = {}
        if msg.x != INT16_MAX:
            values["pitch"] = -msg.x / 1000.0
        if msg.y != INT16_MAX:
            values["roll"] = msg.y / 1000.0
        if msg.r != INT16_MAX:
            values["yaw"] = msg.r / 1000.0
        if msg.z != INT16_MAX:
            values["throttle"] = msg.z / 1000.0
        return self._submit(ks, values)

    def _on_rc_channels_override(self, msg, ks, via):
        values = {}
        for name, pwm, center, span in (
            ("roll", msg.chan1_raw, 1500.0, 500.0),
            ("pitch", msg.chan2_raw, 1500.0, 500.0),
            ("throttle", msg.chan3_raw, 1000.0, 1000.0),
            ("yaw", msg.chan4_raw, 1500.0, 500.0),
        ):
            if pwm not in (0, UINT16_MAX):
                values[name] = (pwm - center) / span
        return self._submit(ks, values)

    def _submit(self, ks, values):
        if self.arbiter is None or not values:
            return None
        for k in ks:
            if not self._brake_off[k] and values.get("throttle", 0.0) > BRAKE_RELEASE_THROTTLE:
                self._set_parking_brake(k, False, "take-off power")
            held = dict(values, parking_brake=0.0) if self._brake_off[k] else values
            self.arbiter.submit(SOURCE_MAVLINK, k, held)
        return None

    def _set_parking_brake(self, k, on, why):
        """Set (on) or release vehicle k's parking brake through the pilot's controls."""
        self._brake_off[k] = not on
        self.arbiter.submit(SOURCE_MAVLINK, k, {"parking_brake": 1.0 if on else 0.0})
        what = "set" if on else "released"
        self._log(f"{self.vehicles[k][0]}: parking brake {what} ({why})", SEV_NOTICE)

    def _on_command_long(self, msg, ks, via):
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        return self._command(msg, ks, p)

    def _on_command_int(self, msg, ks, via):
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        return self._command(msg, ks, p)

    def _command(self, msg, ks, p):
        cmd = msg.command
        self.commands[cmd] = self.commands.get(cmd, 0) + 1
        result, after, reason = self._run_command(cmd, p, ks)
        for k in ks:
            self._send(
                k,
                mavlink.MAVLink_command_ack_message(
                    cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                ),
            )
        for k, name in after:
            self._send_named(k, name)
        return reason

    def _run_command(self, cmd, p, ks):
        """(MAV_RESULT, [(k, message name) to send after the ACK], drop reason)."""
        ok, denied = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED

        def need(*idx):
            return all(math.isfinite(p[i]) for i in idx)

        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if not need(0):
                return denied, [], "bad_value"
            mid = int(p[0])
            name = message_name(mid)
            if name == "STATUSTEXT":
                for k in ks:
                    self._statustext(k, "mavlink: " + self.rx_summary(), SEV_INFO)
                return ok, [], None
            if name not in REQUESTABLE or (self.mavlink1 and mid > 255):
                return denied, [], None
            return ok, [(k, name) for k in ks], None
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not need(0, 1):
                return denied, [], "bad_value"
            mid, us = int(p[0]), p[1]
            name = message_name(mid)
            if name not in STREAMABLE:
                return denied, [], None
            if us < 0 and us != -1:
                return denied, [], "bad_value"  # -1 disables; no other negative interval
            for k in ks:
                if us < 0:
                    self.intervals[k][name] = None
                elif us == 0:
                    hz = DEFAULT_RATES_HZ[name]
                    self.intervals[k][name] = 1.0 / hz
                else:
                    self.intervals[k][name] = us * 1e-6
                self._next_due[k][name] = -math.inf
            return ok, [], None
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not need(0):
                return denied, [], "bad_value"
            mid = int(p[0])
            name = message_name(mid)
            for k in ks:
                iv = self.intervals[k].get(name) if name else None
                us = -1 if iv is None else round(iv * 1e6)
                self._send(k, mavlink.MAVLink_message_interval_message(mid, us))
            return ok, [], None
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return ok, [(k, "AUTOPILOT_VERSION") for k in ks], None
        if cmd == mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            if self.mavlink1:
                return mavlink.MAV_RESULT_UNSUPPORTED, [], None
            return ok, [(k, "PROTOCOL_VERSION") for k in ks], None
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            return ok, [(k, "HOME_POSITION") for k in ks], None
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if self.arbiter is None:
                return mavlink.MAV_RESULT_UNSUPPORTED, [], None
            if p[0] not in (0.0, 1.0):
                return denied, [], "bad_value"
            for k in ks:
                self._set_parking_brake(k, p[0] == 0.0, "armed" if p[0] == 1.0 else "disarmed")
            return ok, [], None
        if cmd == mavlink.MAV_CMD_DO_PAUSE_CONTINUE:
            if self.loop is None:
                return mavlink.MAV_RESULT_UNSUPPORTED, [], None
            if p[0] == 0.0:
                self.loop.pause()
            elif p[0] == 1.0:
                self.loop.resume()
            else:
                return denied, [], "bad_value"
            return ok, [], None
        if cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if self.loop is None:
                return mavlink.MAV_RESULT_UNSUPPORTED, [], None
            if p[0] != 1.0:
                return denied, [], None
            self.loop.reset()
            return ok, [], None
        if cmd == mavlink.MAV_CMD_DO_SET_PARAMETER:
            if not need(0, 1):
                return denied, [], "bad_value"
            index = int(p[0])
            if index != p[0] or not 0 <= index < len(self.params):
                return denied, [], "bad_value"
            reason = self._apply_param(ks, index, p[1])
            ok_now = reason is None and self.params[index].set is not None
            return (ok if ok_now else denied), [], reason
        return mavlink.MAV_RESULT_UNSUPPORTED, [], None

    # ----------------------------------------------------------------------- stats
    def stats(self):
        return {
            "sysids": list(self.sysids),
            "rx": self.rx.as_dict(),
            "tx": {
                "frames": self.tx_frames,
                "bytes": self.tx_bytes,
                "by_type": dict(sorted(self.tx_by_type.items())),
                "send_errors": sum(link.send_errors for link in self.links),
            },
            "ignored": dict(sorted(self.ignored.items())),
            "params_set": self.params_set,
            "params_refused": self.params_refused,
            "handler_errors": self.handler_errors,
            "commands": {str(c): n for c, n in sorted(self.commands.items())},
            "ground_stations": [f"{s}/{c}" for s, c in self.gcs_seen],
        }
