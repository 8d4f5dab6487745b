"""CSV flight logs and the progress line: outputs of the main loop (``sitl.runtime.loop``).

CSV columns: ``t_s``, then ``vehicle`` when the simulation has more than one vehicle,
then ``sitl.physics.dynamics.OUTPUT_COLUMNS`` in order (geodetic and ECEF position, NED
velocity, Euler angles, body rates relative to the Earth and to inertial space,
atmosphere, air data (airspeed, alpha, beta, qbar, Mach), local position, wind, body
force and moment, specific force, surface deflections and throttle, engine, propulsion
force and moment, angular acceleration, alpha-dot), then the pilot inputs
``CONTROL_COLUMNS`` (``sitl.physics.controls`` convention, -1..1).
"""

import csv
import math
import sys
import time

from sitl.physics import controls, dynamics
from sitl.runtime.loop import SEV_ERROR

CONTROL_COLUMNS = ("stick_pitch", "stick_roll", "pedal_yaw")
"""Pilot inputs logged after the outputs: U_PITCH, U_ROLL, U_YAW (-1..1)."""
_CONTROL_INDEX = (controls.U_PITCH, controls.U_ROLL, controls.U_YAW)


class CsvLog:
    """Writes the outputs of a :class:`sitl.runtime.sim.Simulation` to a CSV file.

    As a loop output it is *sampled* (``every_steps``): one row per vehicle every
    ``every_steps`` physics steps, at any speed, and a last row at the end of the run.
    When the file cannot be written (a full disk, a vanished drive) the log says so once
    (``self.error``; on stderr and through ``report(text, severity)``, e.g. the loop's
    events) and stops; the flight goes on.
    """

    def __init__(self, path, simulation, every_steps=1, report=None):
        self.path = path
        self.error = None
        self.report = report
        self.file = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self.writer = csv.writer(self.file)
        self.every_steps = max(1, int(every_steps))
        self.multi = len(simulation.scenario.vehicles) > 1
        self.last_step = None
        head = ["t_s"] + (["vehicle"] if self.multi else []) + list(dynamics.OUTPUT_COLUMNS)
        self.writer.writerow(head + list(CONTROL_COLUMNS))

    def write(self, simulation):
        """Append one row per vehicle for the simulation's current state."""
        if self.error is not None:
            return
        t = f"{simulation.t_s:.6f}"
        try:
            for fleet, out in simulation.outputs():
                for i, name in enumerate(fleet.names):
                    row = [t] + ([name] if self.multi else [])
                    row += [f"{v:.12g}" for v in out[i]]
                    row += [f"{fleet.u[i, j]:.12g}" for j in _CONTROL_INDEX]
                    self.writer.writerow(row)
        except OSError as e:
            self._failed(e, simulation.t_s)
        self.last_step = simulation.steps

    def _failed(self, e, t_s):
        self.error = f"log {self.path}: {e.strerror or e} at t = {t_s:.3f} s"
        text = f"{self.error}: logging stopped, the flight goes on"
        print(f"sitl: error: {text}", file=sys.stderr, flush=True)
        if self.report is not None:
            self.report(text, SEV_ERROR)

    def on_frame(self, simulation, _t_s):
        self.write(simulation)

    def on_finish(self, simulation):
        if self.last_step != simulation.steps:
            self.write(simulation)
        if self.error is None:
            try:
                self.file.flush()
            except OSError as e:
                self._failed(e, simulation.t_s)

    def close(self):
        try:
            self.file.close()
        except OSError as e:
            if self.error is None:
                self._failed(e, math.nan)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Progress:
    """Progress of a run with a known duration: tqdm when installed, else a stderr line.

    A loop output (called at most every ``period_s`` of wall time); shows simulated time,
    the total and the speed achieved.
    """

    def __init__(self, total_s, period_s=0.2, stream=None, clock=time.monotonic):
        self.total_s = float(total_s)
        self.period_s = period_s
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.wall0 = None
        self.last = -math.inf
        self.bar = None
        try:
            from tqdm import tqdm
        except ImportError:
            tqdm = None
        if tqdm is not None:
            self.bar = tqdm(
                total=round(self.total_s, 3),
                unit="s",
                unit_scale=False,
                file=self.stream,
                desc="sitl",
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s "
                "[{elapsed}<{remaining}{postfix}]",
                dynamic_ncols=True,
            )

    def on_frame(self, _simulation, t_s):
        now = self.clock()
        if self.wall0 is None:
            self.wall0 = now
        if now - self.last < self.period_s:
            return
        self.last = now
        self._show(t_s, now)

    def _show(self, t_s, now):
        wall = now - self.wall0
        speed = t_s / wall if wall > 0.0 else 0.0
        if self.bar is not None:
            self.bar.n = round(min(t_s, self.total_s), 3)
            self.bar.set_postfix_str(f"x{speed:.1f}", refresh=False)
            self.bar.refresh()
        else:
            pct = 100.0 * min(t_s / self.total_s, 1.0) if self.total_s > 0 else 100.0
            self.stream.write(f"\rsitl: {t_s:8.1f} / {self.total_s:.1f} s {pct:5.1f}% x{speed:.1f}")
            self.stream.flush()

    def on_finish(self, simulation):
        now = self.clock()
        if self.wall0 is None:
            self.wall0 = now
        self._show(simulation.t_s, now)
        if self.bar is not None:
            self.bar.close()
        else:
            self.stream.write("\n")
            self.stream.flush()
