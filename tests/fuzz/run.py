"""Run one fuzz target (``tests/fuzz/targets.py``) with atheris (libFuzzer, coverage
guided) and print what happened to its inputs:

    python tests/fuzz/run.py TARGET [--runs N] [--seed S] [--timeout S] [--json]
    python tests/fuzz/run.py all [--runs N]        # every target, one process each

The starting corpus is the target's seeds plus the interesting inputs kept in
``tests/fuzz/corpus/<target>/`` (small; the fuzzer's new finds go to a temporary
folder, not there). An input that crashes is written to ``tests/fuzz/crashes/`` and the
run goes on. The report, after N inputs: inputs tried, crashes, NaN states, and the
inputs' outcomes (accepted, or dropped by reason). Exit status 1 when anything crashed.
"""

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import targets as T  # noqa: E402

INSTRUMENT = ["bridge", "sitl"]
"""Packages whose Python the fuzzer sees branch by branch."""
PLAIN = ["bridge.ardupilot_reply", "bridge.px4_frames"]
"""Modules with numba kernels outside sitl.physics: imported, like every module of
sitl.physics, before the instrumentation starts (numba compiles kernels from their
plain bytecode)."""


def _import_kernels():
    import importlib
    import pkgutil

    import sitl.physics

    for info in pkgutil.walk_packages(sitl.physics.__path__, "sitl.physics."):
        importlib.import_module(info.name)
    for name in PLAIN:
        importlib.import_module(name)


def _report(name, counts):
    outcomes = dict(sorted(counts["outcomes"].items()))
    text = (
        f"fuzz {name}: {counts['inputs']} inputs, {counts['crashes']} crashes, "
        f"{counts['nan_states']} NaN states; " + ", ".join(f"{k} {v}" for k, v in outcomes.items())
    )
    return text, {"target": name, **counts, "outcomes": outcomes}


def _warm(one, data):
    """Run a seed once before libFuzzer's clock starts: numba compiles the kernels an
    input reaches on first use (a minute on a fresh machine, past the per-input timeout).
    Not counted; libFuzzer runs every seed again, and what it does then is reported."""
    try:
        one(data)
    except Exception:  # noqa: BLE001 - reported when libFuzzer runs the seed
        pass


def fuzz(name, runs, seed, as_json, timeout_s=60):
    import atheris

    _import_kernels()
    with atheris.instrument_imports(include=INSTRUMENT):
        one = T.TARGETS[name]()
    counts = {"inputs": 0, "crashes": 0, "nan_states": 0, "outcomes": {}}
    crashes = HERE / "crashes"

    def test_one_input(data):
        counts["inputs"] += 1
        try:
            for k, v in one(bytes(data)).items():
                counts["outcomes"][k] = counts["outcomes"].get(k, 0) + v
        except Exception as e:  # noqa: BLE001 - counted, kept, and the run goes on
            counts["nan_states" if isinstance(e, T.NanState) else "crashes"] += 1
            path = crashes / f"{name}-{hashlib.sha1(data).hexdigest()[:12]}"
            if not path.exists():
                path.write_bytes(data)
                print(f"fuzz {name}: {path}:", file=sys.stderr)
                traceback.print_exc(file=sys.stderr)
        if counts["inputs"] >= runs:
            text, obj = _report(name, counts)
            print(json.dumps(obj) if as_json else text, flush=True)
            os._exit(1 if counts["crashes"] or counts["nan_states"] else 0)

    crashes.mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f"sitl-fuzz-{name}-"))
    longest = 0
    for file_name, data in T.seeds(name).items():
        (work / file_name).write_bytes(data)
        longest = max(longest, len(data))
        _warm(one, data)
    kept = HERE / "corpus" / name
    corpora = [str(work)] + ([str(kept)] if kept.is_dir() else [])
    flags = [
        f"-runs={runs + 10**9}",
        f"-seed={seed}",
        f"-max_len={max(4096, 2 * longest)}",
        "-rss_limit_mb=6144",
        f"-artifact_prefix={crashes}/{name}-",  # libFuzzer's own finds: timeouts, slow inputs
    ]
    flags += [f"-timeout={timeout_s}", "-print_final_stats=0"]
    atheris.Setup([sys.argv[0], *flags, *corpora], test_one_input)
    atheris.Fuzz()


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("target", choices=[*T.TARGETS, "all"])
    p.add_argument("--runs", type=int, default=10**6, help="inputs per target (default 10^6)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    p.add_argument(
        "--timeout", type=int, default=60, help="seconds one input may take (default 60)"
    )
    args = p.parse_args()
    if args.target != "all":
        fuzz(args.target, args.runs, args.seed, args.json, args.timeout)
        return 0
    worst = 0
    for name in T.TARGETS:
        argv = [sys.executable, __file__, name, "--runs", str(args.runs), "--seed", str(args.seed)]
        argv += ["--timeout", str(args.timeout)]
        worst = max(worst, subprocess.run(argv + (["--json"] if args.json else [])).returncode)
    return worst


if __name__ == "__main__":
    sys.exit(main())
