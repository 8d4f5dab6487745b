"""A/B benchmark of the physics step (not a test): this checkout against a base commit,
both in one process, their timed chunks alternated.

    .venv/bin/python bench/bench_ab.py BASE [--n 200] [--steps 10] [--turbulence]

The development machine is a shared VM whose speed changes by half within a minute, so
two timings taken one after the other say little about a change of 5 %. Here the base
commit's ``sitl`` package is copied (``git archive``) to a temporary folder as
``sitl_base``, its imports rewritten, and both step the same trimmed C172 fleet (N
vehicles, AB2, 1/120 s, one thread; light turbulence with ``--turbulence``) in
alternating chunks of ``--steps`` steps, so both see the same machine. The one set up
second runs 10-30 % slower whichever it is, so each order is run in its own process and
the ratio printed is the geometric mean of the two orders' medians of the chunk-by-chunk
ratios (this checkout / base: below 1 is faster).
"""

import argparse
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHUNKS = 300


def _copy_base(commit, folder):
    """The base commit's ``sitl`` package as ``folder/sitl_base``."""
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", commit, "sitl"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    (folder / "sitl").rename(folder / "sitl_base")
    for path in (folder / "sitl_base").rglob("*.py"):
        text = path.read_text()
        text = re.sub(r"\bsitl\.", "sitl_base.", text)
        text = re.sub(r"^(\s*)(from|import) sitl\b", r"\1\2 sitl_base", text, flags=re.M)
        path.write_text(text)


def _stepper(package, n, steps, turbulence):
    """A function advancing a trimmed C172 fleet of n by ``steps`` steps, from ``package``."""
    bench = __import__(f"{package}.tools.bench", fromlist=["_"])
    integrators = __import__(f"{package}.physics.integrators", fromlist=["_"])
    wind = __import__(f"{package}.physics.environment.wind", fromlist=["_"])
    model, env, trimmed = bench._trimmed_c172()
    if turbulence:
        env.wind[wind.W_TURB_W20_MPS] = 7.7  # light (MIL-F-8785C: 15 kt at 20 ft)
    xs = np.tile(trimmed.x, (n, 1))
    us = np.tile(trimmed.u, (n, 1))
    dx_prev = np.zeros_like(xs)
    ab2 = integrators.METHODS["ab2"]
    integrators.advance(xs, us, dx_prev, model, env, bench.DT_S, 1, ab2, 1)  # compile, warm
    return lambda: integrators.advance(xs, us, dx_prev, model, env, bench.DT_S, steps, ab2, 1)


def _one_order(base_first, n, steps, turbulence):
    """Chunk timings of both, alternated; prints 'ratio base_ns new_ns' (ns a vehicle-step)."""
    order = ("sitl_base", "sitl") if base_first else ("sitl", "sitl_base")
    step = {package: _stepper(package, n, steps, turbulence) for package in order}
    times = {package: [] for package in order}
    for chunk in range(CHUNKS):
        for package in order if chunk % 2 else order[::-1]:
            t0 = time.perf_counter()
            step[package]()
            times[package].append(time.perf_counter() - t0)
    base, new = (np.array(times[p]) / (n * steps) * 1e9 for p in ("sitl_base", "sitl"))
    print(np.median(new / base), np.percentile(base, 10), np.percentile(new, 10))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("base", help="the commit to compare with (e.g. HEAD~3)")
    parser.add_argument("--n", type=int, default=200, help="vehicles in the fleet")
    parser.add_argument("--steps", type=int, default=10, help="steps in a timed chunk")
    parser.add_argument("--turbulence", action="store_true", help="light Dryden turbulence")
    parser.add_argument("--child", choices=("base-first", "new-first"), help=argparse.SUPPRESS)
    parser.add_argument("--base-dir", help=argparse.SUPPRESS)
    a = parser.parse_args()
    if a.child:
        sys.path[:0] = [a.base_dir, str(ROOT)]
        _one_order(a.child == "base-first", a.n, a.steps, a.turbulence)
        return
    with tempfile.TemporaryDirectory() as folder:
        _copy_base(a.base, Path(folder))
        ratios = []
        for child in ("base-first", "new-first"):
            command = [sys.executable, __file__, a.base, "--child", child, "--base-dir", folder]
            command += ["--n", str(a.n), "--steps", str(a.steps)]
            command += ["--turbulence"] if a.turbulence else []
            out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            ratio, base_ns, new_ns = (float(v) for v in out.split())
            ratios.append(ratio)
            print(
                f"{child:10s}: this checkout / {a.base} = {ratio:.3f} (chunk-wise median); "
                f"10th percentile {new_ns:.0f} against {base_ns:.0f} ns a vehicle-step"
            )
    print(f"this checkout / {a.base}, both orders: {math.sqrt(ratios[0] * ratios[1]):.3f}")


if __name__ == "__main__":
    main()
