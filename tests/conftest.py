"""Shared fixtures: running the real ``sitl`` command line in a subprocess."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_sitl(*args, env=None, timeout=600, check=True):
    """Run ``python -m sitl.cli ARGS``; returns the CompletedProcess (text mode)."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    proc = subprocess.run(
        [sys.executable, "-m", "sitl.cli", *map(str, args)],
        cwd=ROOT,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"sitl {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def read_log(path):
    """A CSV log as {column: array} (the 'vehicle' column stays a list of strings)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {}
    for key in rows[0]:
        values = [r[key] for r in rows]
        cols[key] = values if key == "vehicle" else np.array([float(v) for v in values])
    return cols


@pytest.fixture
def sitl():
    return run_sitl
