"""Vehicle files (TOML, with their tables and autopilot parameter files); read by
``sitl.runtime.vehicle_file``."""

from pathlib import Path

FOLDER = Path(__file__).resolve().parent
