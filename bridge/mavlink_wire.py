"""MAVLink 1 and 2 on the wire, for every MAVLink endpoint of sitl (the ground-station
endpoints of :mod:`bridge.mavlink` and PX4's link in :mod:`bridge.px4`): cutting whole
frames off received bytes, checking one, and packing one.

Frames are ``bytes`` as on the wire: magic 0xFD (MAVLink 2: 10-byte header, payload,
CRC, 13-byte signature when the incompatibility flag 0x01 is set) or 0xFE (MAVLink 1:
6-byte header, payload, CRC). The CRC is CRC-16/MCRF4XX over the frame after the magic
byte and the message's CRC extra, little-endian after the payload. Definitions come from
pymavlink's ardupilotmega dialect, a superset of common.
"""

import binascii
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
"""MAVLink 2 incompatibility flag: a 13-byte signature block follows the CRC."""
SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
HEADER2 = struct.Struct("<BBBBBBBHB")
"""MAVLink 2 header: magic, length, incompat, compat, seq, sysid, compid, msgid (24 bit)."""

_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def _rev16(v):
    return (_REV8[v & 0xFF] << 8) | _REV8[v >> 8]


def x25crc(data, crc=0xFFFF):
    """MAVLink's CRC-16/MCRF4XX of ``data`` (bytes), from binascii's CRC-CCITT on
    bit-reversed bytes (the same value as pymavlink's ``x25crc(data).crc``, faster)."""
    return _rev16(binascii.crc_hqx(data.translate(_REV8), _rev16(crc)))


def split_frames(buf, drop, stream):
    """Cut complete frames off the front of ``buf`` (a bytearray, consumed in place);
    returns them as a list of bytes (not yet checked: see :func:`check`).

    ``drop(reason, n_bytes)`` is called once per item that is not a frame: a garbage run
    (``"garbage"``, its length in bytes) when it is met and, with ``stream`` False (a UDP
    datagram), the truncated frame left over (``"truncated"``), which is discarded. With
    ``stream`` True (TCP) an incomplete frame stays in ``buf`` for more bytes.
    """
    frames_out = []
    p = 0
    n = len(buf)
    while p < n:
        b = buf[p]
        if b != 0xFD and b != 0xFE:
            q = n
            for magic in (b"\xfd", b"\xfe"):
                j = buf.find(magic, p)
                if 0 <= j < q:
                    q = j
            drop("garbage", q - p)
            p = q
            continue
        if n - p < 3:
            break
        total = (10 if b == 0xFD else 6) + buf[p + 1] + 2
        if b == 0xFD and buf[p + 2] & SIGNED:
            total += SIGNATURE_LEN
        if n - p < total:
            break
        frames_out.append(bytes(buf[p : p + total]))
        p += total
    del buf[:p]
    if buf and not stream:
        drop("truncated", len(buf))
        buf.clear()
    return frames_out


class Header:
    """The header fields of a whole frame: ``v2``, ``length`` (payload bytes),
    ``incompat`` (0 for MAVLink 1), ``sysid``, ``compid``, ``msgid``, ``start`` (offset
    of the payload) and ``signed``."""

    __slots__ = ("v2", "length", "incompat", "sysid", "compid", "msgid", "start", "signed")

    def __init__(self, frame):
        self.v2 = frame[0] == 0xFD
        if self.v2:
            self.length, self.incompat = frame[1], frame[2]
            self.sysid, self.compid = frame[5], frame[6]
            self.msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
            self.start = 10
        else:
            self.length, self.incompat = frame[1], 0
            self.sysid, self.compid, self.msgid = frame[3], frame[4], frame[5]
            self.start = 6
        self.signed = bool(self.incompat & SIGNED)

    def payload(self, frame):
        """The payload as sent (MAVLink 2 drops trailing zeros: see :func:`padded`)."""
        return frame[self.start : self.start + self.length]


def check(frame, head):
    """Why the whole frame ``frame`` (with its :class:`Header` ``head``) cannot be taken:
    ``"incompat_flags"`` (a flag other than signing), ``"unknown_id"`` (no definition,
    so no CRC check possible), ``"bad_crc"``, ``"bad_length"`` (a payload longer than its
    message); None when it can. The signature is the endpoint's to check."""
    if head.incompat & ~SIGNED:
        return "incompat_flags"
    cls = mavlink.mavlink_map.get(head.msgid)
    if cls is None:
        return "unknown_id"
    end = head.start + head.length
    if x25crc(frame[1:end] + bytes((cls.crc_extra,))) != frame[end] | (frame[end + 1] << 8):
        return "bad_crc"
    if head.length > cls.unpacker.size:
        return "bad_length"
    return None


def padded(payload, msgid):
    """``payload`` with the trailing zeros MAVLink 2 leaves out put back (its message's
    full length)."""
    need = mavlink.mavlink_map[msgid].unpacker.size
    return payload + bytes(max(0, need - len(payload)))


def with_crc(frame_without_crc, crc_extra):
    """``frame_without_crc`` (header and payload, bytes) with its CRC appended."""
    crc = x25crc(bytes(frame_without_crc[1:]) + bytes((crc_extra,)))
    return bytes(frame_without_crc) + struct.pack("<H", crc)


class Framer:
    """Packs unsigned MAVLink 2 frames from one system and component, numbering them
    (payload trailing zeros truncated, as the specification wants)."""

    def __init__(self, sysid, compid):
        self.sysid, self.compid = sysid, compid
        self.seq = 0

    def frame(self, msgid, payload):
        """The frame of message ``msgid`` with ``payload`` (its packed fields, bytes)."""
        payload = payload.rstrip(b"\x00") or b"\x00"
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        head = HEADER2.pack(
            0xFD, len(payload), 0, 0, seq, self.sysid, self.compid, msgid & 0xFFFF, msgid >> 16
        )
        return with_crc(head + payload, mavlink.mavlink_map[msgid].crc_extra)

    def message(self, msg):
        """The frame of a pymavlink message object."""
        return self.frame(msg.id, msg.unpacker.pack(*_ordered(msg)))


def _ordered(msg):
    out = []
    for name in msg.ordered_fieldnames:
        v = getattr(msg, name)
        if isinstance(v, (list, tuple)):
            out.extend(v)
        elif isinstance(v, str):
            out.append(v.encode())
        else:
            out.append(v)
    return out
