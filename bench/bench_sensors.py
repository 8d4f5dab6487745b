"""Sensor benchmark (not a test): the time of one C172's compiled sensor sample and of the
lockstep frame's physics-and-sensors call, each bound once (``sitl.physics.jit.bind``)
as the bridges call them.

    .venv/bin/python bench/bench_sensors.py [--calls 2000] [--rounds 15]

Printed: the median over the rounds of the mean time per call (us) of
``sensors.sample`` (the readings from given outputs), ``sensors.measure`` (the model's
outputs, then the readings) and ``sensors.advance_and_measure`` with one physics step
(what the ArduPilot and PX4 frames call), and of ``integrators.advance`` of 1 and 100
steps.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sitl.physics import dynamics as D  # noqa: E402
from sitl.physics import integrators as I  # noqa: E402
from sitl.physics import jit  # noqa: E402
from sitl.physics import sensors as SN  # noqa: E402
from sitl.tools import bench as B  # noqa: E402


def median_us(call, calls, rounds):
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            call()
        times.append((time.perf_counter() - t0) / calls)
    return float(np.median(times)) * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args()
    model, env, t = B._trimmed_c172()
    xs, us = t.x[None, :].copy(), t.u[None, :].copy()
    dx = np.zeros_like(xs)
    outs, ys = np.zeros((1, D.N_OUT)), np.zeros((1, SN.N_Y))
    states, mag = np.zeros((1, SN.N_ST)), np.array([[0.2, 0.0, 0.45]])
    p = SN.SensorConfig().params(model)
    ab2 = I.METHODS["ab2"]
    rows = (us[0].copy(),)
    sample = jit.bind(SN.sample, xs, outs, mag, p, states, env, ys)
    measure = jit.bind(SN.measure, xs, us, model, env, outs, mag, p, states, ys)
    frame_args = (rows, xs, us, dx, model, env, B.DT_S, 1, ab2, 1, outs, mag, p, states, ys)
    frame = jit.bind(SN.advance_and_measure, *frame_args)
    advance = jit.bind(I.advance, xs, us, dx, model, env, B.DT_S, 1, ab2, 1)
    figures = {
        "sensors.sample": lambda: sample(xs, outs, mag, p, states, env, ys),
        "sensors.measure": lambda: measure(xs, us, model, env, outs, mag, p, states, ys),
        "sensors.advance_and_measure (1 step)": lambda: frame(*frame_args),
        "integrators.advance (1 step)": lambda: advance(xs, us, dx, model, env, B.DT_S, 1, ab2, 1),
    }
    for name, call in figures.items():
        call()
        print(f"{name:40s} {median_us(call, args.calls, args.rounds):7.2f} us a call", flush=True)
    per_step = median_us(
        lambda: advance(xs, us, dx, model, env, B.DT_S, 100, ab2, 1),
        max(1, args.calls // 100),
        args.rounds,
    )
    print(f"{'integrators.advance (100 steps)':40s} {per_step / 100:7.2f} us a step", flush=True)


if __name__ == "__main__":
    main()
