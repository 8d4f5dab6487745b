"""Every outside input fuzzed briefly (10^4 inputs per target, coverage guided by
atheris; ``make fuzz`` runs 10^6): no crash, no NaN state, and some inputs accepted
(the fuzzer gets past the checks). The targets are in ``tests/fuzz/targets.py``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "fuzz"))

import targets as T  # noqa: E402

RUNS = 10_000


@pytest.mark.parametrize("name", sorted(T.TARGETS))
def test_fuzz_target(name):
    proc = subprocess.run(
        [sys.executable, HERE / "fuzz" / "run.py", name, "--runs", str(RUNS), "--json"],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, proc.stderr[-4000:]
    report = json.loads(lines[-1])
    bad = {k: report[k] for k in ("crashes", "nan_states")}
    assert bad == {"crashes": 0, "nan_states": 0}, proc.stderr[-8000:]
    assert proc.returncode == 0 and report["inputs"] == RUNS
    assert report["outcomes"].get("accepted", 0) > 0, report
    dropped = sum(v for k, v in report["outcomes"].items() if k.startswith("dropped:"))
    assert dropped > 0, report  # and refused, with a reason


def test_a_fresh_machine_compiles_before_the_clock(tmp_path):
    """With an empty numba cache (a fresh clone), the kernels the first input reaches
    compile for tens of seconds: that happens before libFuzzer times each input, so a
    short per-input timeout is met and no compilation is reported as a hang."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    argv = [sys.executable, HERE / "fuzz" / "run.py", "scenario_toml", "--runs", "3"]
    proc = subprocess.run(
        [*argv, "--timeout", "5", "--json"], capture_output=True, text=True, env=env, timeout=900
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    report = json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("{")][-1])
    assert report["inputs"] == 3 and report["crashes"] == 0, report
