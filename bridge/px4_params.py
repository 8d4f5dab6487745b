"""PX4 parameter files, in QGroundControl's format, and loading them into a running PX4.

A file holds one parameter per line, tab or space separated::

    # comment
    <vehicle id> <component id> <NAME> <value> <type>

``type`` is MAVLink's MAV_PARAM_TYPE: 6 INT32 or 9 REAL32 (the two PX4 uses). Loading
sends PARAM_SET for each and waits for PX4's PARAM_VALUE echo; PX4 encodes an INT32's
bytes in the message's float field (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE),
which :func:`wire_value` and :func:`from_wire` do.
"""

import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path

INT32 = 6
REAL32 = 9
NAME_MAX = 16  # MAVLink param_id length


@dataclass(frozen=True)
class Param:
    name: str
    value: float  # an int for INT32
    type: int  # INT32 or REAL32


def read(path):
    """The parameters of a QGroundControl parameter file, in file order. Raises
    ValueError naming the file, the line and what is wrong with it."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read: {e}") from None
    params, seen = [], {}
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        where = f"{path}:{n}"
        fields = s.split()
        if len(fields) != 5:
            raise ValueError(f"{where}: expected 5 fields (sysid compid NAME value type): {s!r}")
        name, value, kind = fields[2], fields[3], fields[4]
        if not name.isascii() or not name or len(name) > NAME_MAX:
            raise ValueError(f"{where}: parameter name {name!r} is not 1..16 ASCII characters")
        if name in seen:
            raise ValueError(f"{where}: {name} is set twice (first on line {seen[name]})")
        if kind not in ("6", "9"):
            raise ValueError(f"{where}: {name}: type {kind!r} is not 6 (INT32) or 9 (REAL32)")
        try:
            v = int(value) if kind == "6" else float(value)
        except ValueError:
            raise ValueError(f"{where}: {name}: value {value!r} is not a number") from None
        if kind == "6" and not -(2**31) <= v < 2**31:
            raise ValueError(f"{where}: {name}: {v} is out of INT32 range")
        if kind == "9" and not math.isfinite(v):
            raise ValueError(f"{where}: {name}: value {value!r} is not finite")
        seen[name] = n
        params.append(Param(name, v, int(kind)))
    if not params:
        raise ValueError(f"{path}: no parameters in it")
    return params


def wire_value(p):
    """The float PARAM_SET carries for ``p`` (an INT32's bytes, bytewise)."""
    if p.type == INT32:
        return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
    return float(p.value)


def from_wire(value, kind):
    """The value a PARAM_VALUE's float field ``value`` of type ``kind`` stands for."""
    if kind == INT32:
        return struct.unpack("<i", struct.pack("<f", value))[0]
    return value


def _same(p, got):
    if p.type == INT32:
        return int(got) == int(p.value)
    return struct.pack("<f", got) == struct.pack("<f", p.value)


BATCH = 8
"""PARAM_SETs in flight at once: a burst of a hundred overflows a busy PX4's receiver."""
RESEND_S = 3.0


def load(link, params, timeout_s=120.0, log=None):
    """Set ``params`` on the autopilot behind the pymavlink connection ``link`` (its
    target system/component), each confirmed by a PARAM_VALUE holding the new value:
    at most :data:`BATCH` unconfirmed at a time, each sent again after
    :data:`RESEND_S`. Returns [(name, wanted, got or None)] of those not confirmed
    within ``timeout_s`` (an empty list when all took)."""
    pending = {p.name: p for p in params}
    got, sent_at = {}, {}
    resends = 0
    end = time.monotonic() + timeout_s
    while pending and time.monotonic() < end:
        now = time.monotonic()
        flying = [n for n in pending if now - sent_at.get(n, -math.inf) < RESEND_S]
        for p in list(pending.values()):
            if len(flying) >= BATCH:
                break
            if p.name in flying:
                continue
            resends += p.name in sent_at
            link.mav.param_set_send(
                link.target_system, link.target_component, p.name.encode(), wire_value(p), p.type
            )
            sent_at[p.name] = now
            flying.append(p.name)
        msg = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if msg is None:
            continue
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        p = pending.get(name.rstrip("\x00"))
        if p is None:
            continue
        value = from_wire(msg.param_value, msg.param_type)
        got[p.name] = value
        if _same(p, value):
            del pending[p.name]
    if resends and log:
        log(f"{resends} PARAM_SET(s) sent again")
    return [(p.name, p.value, got.get(p.name)) for p in pending.values()]


ONBOARD_PORT = 14540
"""PX4 SITL instance i's onboard MAVLink link sends to UDP 14540 + i (from 14580 + i)."""


def connect(url, timeout_s=60.0):
    """A pymavlink connection to the PX4 at ``url``, once its heartbeat is heard (the
    target system/component are PX4's autopilot's)."""
    from pymavlink import mavutil

    link = mavutil.mavlink_connection(url, source_system=245, source_component=190)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = link.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if msg is not None and msg.get_srcComponent() == 1 and msg.type != 6:  # not a GCS
            link.target_system, link.target_component = msg.get_srcSystem(), 1
            return link
        link.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
    link.close()
    raise TimeoutError(f"no PX4 heartbeat on {url} in {timeout_s:g} s")


def add_command(sub):
    p = sub.add_parser(
        "px4-params",
        help="check a PX4 parameter file (QGroundControl format) and load it into a running PX4",
    )
    p.add_argument("file", nargs="?", help="parameter file (default: the vehicle's own)")
    p.add_argument("--vehicle", default="c172", help="vehicle whose file to use (default c172)")
    p.add_argument("--instance", type=int, default=0, help="PX4 instance (-i), default 0")
    p.add_argument(
        "--connect",
        metavar="URL",
        help="pymavlink URL of the PX4 (default udpin:127.0.0.1:14540+instance, its onboard link)",
    )
    p.add_argument("--check", action="store_true", help="only read and print the file")
    p.set_defaults(func=main)


def main(args):
    import sys

    if args.file:
        path = Path(args.file)
    else:
        from sitl.runtime import vehicle_file

        path = vehicle_file.load(args.vehicle).autopilot_params("px4")
        if path is None:
            print(f"sitl: error: {args.vehicle}: no PX4 parameter file beside it", file=sys.stderr)
            return 2
    try:
        params = read(path)
    except ValueError as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    if args.check:
        for p in params:
            print(f"{p.name:16s} {p.value:g}")
        print(f"{path}: {len(params)} parameters")
        return 0
    url = args.connect or f"udpin:127.0.0.1:{ONBOARD_PORT + args.instance}"
    try:
        link = connect(url)
    except (OSError, TimeoutError) as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    try:
        refused = load(link, params, log=lambda text: print(f"sitl: px4-params: {text}"))
    finally:
        link.close()
    for name, wanted, got in refused:
        print(
            f"sitl: error: {path}: {name} = {wanted:g} not taken (PX4 has {got})", file=sys.stderr
        )
    print(f"{path}: {len(params) - len(refused)} of {len(params)} parameters set on {url}")
    return 1 if refused else 0
