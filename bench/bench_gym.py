"""Gymnasium benchmark (not a test): environment steps per second of sitl's vector
environment against jsbgym's closest environment, with N airplanes.

    .venv/bin/python bench/bench_gym.py [--seconds 5] [--n 1 100 1000] [--json]

sitl: ``sitl/AttitudeHold-v0`` (C172, 120 Hz physics, light turbulence) as one
SitlVectorEnv of N airplanes (one compiled call a step). jsbgym (``pip install jsbgym``):
``C172-HeadingControlTask-Shaping.STANDARD-NoFG-v0`` (JSBSim's c172p at its 60 Hz),
N environments stepped one after the other in this process, as Gymnasium's
SyncVectorEnv does. Both act at 5 Hz (jsbgym's default), so one environment step is
0.2 s of simulated flight in both: 24 physics steps for sitl at its 120 Hz, 12 at 60 Hz
(``physics_hz=60``, jsbgym's rate), 12 for jsbgym. Printed: steps per second
(environment steps, summed over the N airplanes) and the ratios.
"""

import argparse
import json
import time

import gymnasium
import numpy as np

import sitl.tools.gym_env  # noqa: F401  (registers sitl/...)

JSBGYM_ID = "C172-HeadingControlTask-Shaping.STANDARD-NoFG-v0"


def sitl_rate(n, seconds, physics_hz):
    env = gymnasium.make_vec(
        "sitl/AttitudeHold-v0",
        num_envs=n,
        vectorization_mode="vector_entry_point",
        control_hz=5.0,
        physics_hz=physics_hz,
    )
    env.reset(seed=1)
    action = np.tile(np.array([0.0, 0.0, 0.0, 0.2], np.float32), (n, 1))
    env.step(action)  # compiled on first use
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.step(action)
        steps += 1
    return steps * n / (time.perf_counter() - t0)


def jsbgym_rate(n, seconds):
    import jsbgym  # noqa: F401  (registers its environments)

    envs = [gymnasium.make(JSBGYM_ID) for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    action = np.zeros(envs[0].action_space.shape)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or steps == 0:
        for e in envs:
            _, _, term, trunc, _ = e.step(action)
            if term or trunc:
                e.reset()
        steps += 1
    rate = steps * n / (time.perf_counter() - t0)
    for e in envs:
        e.close()
    return rate


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="wall time per figure")
    ap.add_argument("--n", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for n in args.n:
        ours = sitl_rate(n, args.seconds, 120.0)
        ours60 = sitl_rate(n, args.seconds, 60.0)
        theirs = jsbgym_rate(n, args.seconds)
        rows.append(
            {
                "n": n,
                "sitl_steps_per_s": ours,
                "sitl_60hz_steps_per_s": ours60,
                "jsbgym_steps_per_s": theirs,
            }
        )
        if not args.json:
            print(
                f"N = {n:5d}: sitl {ours:8.0f} env steps/s (120 Hz physics), {ours60:8.0f} "
                f"(60 Hz); jsbgym {theirs:6.0f} (60 Hz); ratio {ours / theirs:5.1f}, "
                f"at 60 Hz {ours60 / theirs:5.1f}",
                flush=True,
            )
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
