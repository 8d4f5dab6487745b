"""CSV flight logs: one row per vehicle per logged time; column names carry their units.

Columns: ``t_s``, then ``vehicle`` when the simulation has more than one vehicle, then
``sitl.dynamics.OUTPUT_COLUMNS`` in order (geodetic and ECEF position, NED velocity,
Euler angles, body rates relative to the Earth and to inertial space, atmosphere, air
data, local position, wind, body force and moment, specific force).
"""

import csv

from sitl import dynamics


class CsvLog:
    """Writes the outputs of a :class:`sitl.sim.Simulation` to a CSV file."""

    def __init__(self, path, simulation):
        self.file = open(path, "w", newline="")  # noqa: SIM115 - closed in close()
        self.writer = csv.writer(self.file)
        self.multi = len(simulation.scenario.vehicles) > 1
        head = ["t_s"] + (["vehicle"] if self.multi else []) + list(dynamics.OUTPUT_COLUMNS)
        self.writer.writerow(head)

    def write(self, simulation):
        """Append one row per vehicle for the simulation's current state."""
        t = f"{simulation.t_s:.6f}"
        for fleet, out in simulation.outputs():
            for i, name in enumerate(fleet.names):
                row = [t] + ([name] if self.multi else [])
                row += [f"{v:.12g}" for v in out[i]]
                self.writer.writerow(row)

    def close(self):
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
