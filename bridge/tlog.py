"""MAVLink telemetry logs (.tlog), as written by MAVProxy and QGroundControl.

A .tlog is a sequence of records, each an 8-byte big-endian unsigned integer (the Unix
time of the frame in microseconds) followed by one raw MAVLink frame (v1 or v2, signed
or not), with nothing between records. pymavlink reads it with
``mavutil.mavlink_connection("file.tlog")``; MAVExplorer and MAVProxy's tools open it.
"""

import struct
import time


class TlogWriter:
    """Appends raw MAVLink frames to a .tlog file, stamped with ``clock()`` (Unix s)."""

    def __init__(self, path, clock=time.time):
        self.path = path
        self.clock = clock
        self.file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.records = 0

    def write(self, frame, t_s=None):
        t = self.clock() if t_s is None else t_s
        self.file.write(struct.pack(">Q", int(t * 1e6)) + bytes(frame))
        self.records += 1

    def flush(self):
        self.file.flush()

    def close(self):
        if not self.file.closed:
            self.file.close()
