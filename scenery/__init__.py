"""Scenery files (TOML) and their textures; read by ``sitl.runtime.scenery_file``."""

from pathlib import Path

FOLDER = Path(__file__).resolve().parent
