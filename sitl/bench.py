"""`sitl bench`: speed figures of the physics, measured in one run on this machine.

Prints, or with ``--json`` one JSON object with:
- ``single_steps_per_s``: one C172, full model (aerodynamics, engine, propeller, gear,
  atmosphere, wind), trimmed at 100 KCAS / 4000 ft, dt = 1/120 s, default integrator;
- ``jsbsim_steps_per_s``: JSBSim's c172p stepping the same simulated time at the same dt,
  trimmed, output off; ``single_vs_jsbsim`` their ratio;
- ``fleet_vehicle_steps_per_s``: vehicle-steps per second for N = 1 .. 10000 C172s in one
  step call (spread over the cores from ``integrators.PARALLEL_MIN_VEHICLES`` on);
  ``fleet1000_vs_jsbsim``;
- ``bytes_per_vehicle``: state, controls and integrator memory per vehicle of a fleet.
The figures depend on the machine and its load; they are measurements, not test results.
"""

import json
import os
import platform
import time

import numpy as np

from sitl import environment, integrators, trim
from vehicles import loader

DT_S = 1.0 / 120.0
FLEET_SIZES = (1, 10, 100, 1000, 10000)


def _trimmed_c172():
    vehicle = loader.load("c172")
    env = environment.standard_env()
    t = trim.trim_kcas(vehicle.model, env, 100.0, 4000 * trim.FT_M)
    return vehicle.model, env, t


def _fleet_rate(model, env, t, n, budget_s):
    xs = np.tile(t.x, (n, 1))
    us = np.tile(t.u, (n, 1))
    dx_prev = np.zeros_like(xs)
    method = integrators.METHODS["ab2"]
    big = n >= integrators.PARALLEL_MIN_VEHICLES
    advance = integrators.advance_parallel if big else integrators.advance
    advance(xs, us, dx_prev, model, env, DT_S, 1, method, 1)  # compile, warm
    steps = 1
    while True:
        t0 = time.perf_counter()
        advance(xs, us, dx_prev, model, env, DT_S, steps, method, 1)
        elapsed = time.perf_counter() - t0
        if elapsed > budget_s or steps > 10**7:
            return n * steps / elapsed, xs
        steps *= 4


def _jsbsim_rate(seconds_sim):
    import jsbsim

    # JSBSim prints a banner on stdout; keep the figures (and --json) clean.
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    fdm.set_debug_level(0)
    fdm.load_model("c172p")
    fdm.set_dt(DT_S)
    fdm["ic/h-sl-ft"] = 4000.0
    fdm["ic/vc-kts"] = 100.0
    fdm["ic/gamma-deg"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["simulation/do_simple_trim"] = 1
    n = round(seconds_sim / DT_S)
    t0 = time.perf_counter()
    for _ in range(n):
        fdm.run()
    return n / (time.perf_counter() - t0)


def measure(budget_s=1.0):
    """Every figure as a dict (see the module docstring)."""
    model, env, t = _trimmed_c172()
    single, _ = _fleet_rate(model, env, t, 1, budget_s)
    fleet = {}
    for n in FLEET_SIZES:
        fleet[str(n)], xs = _fleet_rate(model, env, t, n, budget_s)
    jsb = _jsbsim_rate(max(10.0, budget_s * 200.0))
    n = FLEET_SIZES[-1]
    per_vehicle = (xs.nbytes + np.tile(t.u, (n, 1)).nbytes + xs.nbytes) / n
    return {
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
        "integrator": "ab2",
        "dt_s": DT_S,
        "single_steps_per_s": single,
        "jsbsim_steps_per_s": jsb,
        "single_vs_jsbsim": single / jsb,
        "fleet_vehicle_steps_per_s": fleet,
        "fleet1000_vs_jsbsim": fleet["1000"] / jsb,
        "bytes_per_vehicle": per_vehicle,
    }


def main(args):
    r = measure(args.budget_s)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"machine              {r['machine']}")
    print(f"integrator           {r['integrator']} at dt {r['dt_s']:.6f} s")
    print(f"single_steps_per_s   {r['single_steps_per_s']:12.0f}")
    print(f"jsbsim_steps_per_s   {r['jsbsim_steps_per_s']:12.0f}")
    print(f"single_vs_jsbsim     {r['single_vs_jsbsim']:12.2f}")
    for n, v in r["fleet_vehicle_steps_per_s"].items():
        print(f"fleet N = {n:>5}       {v:12.0f} vehicle-steps/s")
    print(f"fleet1000_vs_jsbsim  {r['fleet1000_vs_jsbsim']:12.2f}")
    print(f"bytes_per_vehicle    {r['bytes_per_vehicle']:12.0f}")
    return 0
