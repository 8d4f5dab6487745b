"""The shared memory file between the simulation and the view process (the package
docstring's "Processes and frames"): the per-vehicle row layout ``FIELDS``, the header
and the view's counters, and :class:`Snapshot`, the seqlock over them. The simulation
side (``bridge.view.View``) writes it; the view process (``bridge.view.server``) reads
the rows and writes its counters back."""

import time

import numpy as np

FIELDS = (
    "n_m",
    "e_m",
    "d_m",
    "roll_deg",
    "pitch_deg",
    "yaw_deg",
    "airspeed_mps",
    "h_msl_m",
    "vd_mps",
    "throttle",
    "rpm",
    "elevator_deg",
    "aileron_deg",
    "rudder_deg",
    "flap_deg",
    "vn_mps",
    "ve_mps",
    "alpha_deg",
    "wow",
)
"""Per-vehicle snapshot fields (``sitl.physics.dynamics.O_*`` outputs of the same names)."""
HEADER = ("seq", "t_s", "paused", "lockstep", "speedup", "n_vehicles", "wall_s", "resets")
HEADER_LEN = 16
STATS = ("ticks", "frames_sent", "frames_dropped", "clients", "connections", "panel_frames")
STATS_LEN = 16


class Snapshot:
    """The shared memory file: header, vehicle rows, stats (float64)."""

    def __init__(self, path, n_vehicles, create=False):
        self.path = str(path)
        self.n = int(n_vehicles)
        self.size = HEADER_LEN + self.n * len(FIELDS) + STATS_LEN
        if create:
            with open(self.path, "wb") as f:
                f.write(b"\0" * (8 * self.size))
        self.arr = np.memmap(self.path, dtype=np.float64, mode="r+", shape=(self.size,))
        self.rows_at = HEADER_LEN
        self.stats_at = HEADER_LEN + self.n * len(FIELDS)

    def write(self, header, rows):
        """Writer side (the simulation): never blocks."""
        a = self.arr
        seq = a[0] + 1.0
        a[0] = seq  # odd: writing
        a[1 : len(header)] = header[1:]
        a[self.rows_at : self.stats_at] = rows.ravel()
        a[0] = seq + 1.0  # even: done

    def read(self, tries=20):
        """Reader side: (header (HEADER_LEN,), rows (n, len(FIELDS))) or None."""
        a = self.arr
        for _ in range(tries):
            s1 = a[0]
            if int(s1) % 2:
                time.sleep(0.0001)
                continue
            data = np.array(a[: self.stats_at])
            if a[0] == s1 and data[0] == s1:
                return data[:HEADER_LEN], data[self.rows_at :].reshape(self.n, len(FIELDS))
        return None

    def write_stats(self, values):
        self.arr[self.stats_at : self.stats_at + len(values)] = values

    def read_stats(self):
        vals = np.array(self.arr[self.stats_at : self.stats_at + len(STATS)])
        return {k: float(v) for k, v in zip(STATS, vals, strict=True)}

    def close(self):
        arr = self.arr
        self.arr = None
        if arr is not None:
            arr._mmap.close()


def _field(row, name):
    return float(row[FIELDS.index(name)])
