"""`sitl bench`: speed figures of the physics, measured in one run on this machine.

Prints, or with ``--json`` one JSON object with:
- ``single_steps_per_s``: one C172, full model (aerodynamics, engine, propeller, gear,
  atmosphere, wind), trimmed at 100 KCAS / 4000 ft, dt = 1/120 s, default integrator
  (the fleet of 1; this and the fleets' and JSBSim's rates are medians over ``ROUNDS``
  rounds that measure each in turn);
- ``jsbsim_steps_per_s``: JSBSim's c172p stepping the same simulated time at the same dt,
  trimmed, output off; ``single_vs_jsbsim`` their ratio;
- ``fleet_vehicle_steps_per_s``: vehicle-steps per second for N = 1 .. 10000 C172s in one
  step call (spread over the cores from ``integrators.PARALLEL_MIN_VEHICLES`` on);
  ``fleet1000_vs_jsbsim``; ``fleet1000_us_per_vehicle_step_per_core``: the fleet of
  1000's cost per vehicle-step on one core (its wall time times the threads that
  stepped it, ``fleet_threads``);
- ``json_lockstep_frames_per_s`` and ``px4_lockstep_frames_per_s``: frames per second
  through the ArduPilot JSON and PX4 bridges for one C172 against a minimal peer (a
  subprocess on loopback answering each frame at once): one servo packet and its JSON
  reply at 1200 Hz frames, one physics step each; one HIL_SENSOR and its
  HIL_ACTUATOR_CONTROLS at 4 ms steps; ``bench/bench_lockstep.py`` also runs 10 at once;
- ``bytes_per_vehicle``: state, controls and integrator memory per vehicle of a fleet;
- ``startup_warm_s``: wall time of a whole ``sitl run`` of 0.1 s simulated time (physics
  only: no view, Zenoh or MAVLink) with the numba cache and Python's bytecode in place,
  best of three; ``startup_cold_s`` the same with an empty numba cache (every kernel
  compiled; minutes; null with ``--skip-cold``);
- with ``ARDUPLANE`` (the binary) or ``PX4_BUILD`` (a px4_sitl_default folder) in the
  environment, the real autopilots' lockstep frame rates against sitl and against a
  constant-state responder, and their ratio (:mod:`sitl.tools.bench_autopilot`):
  ``arduplane_json_frames_per_s``, ``arduplane_ceiling_frames_per_s``,
  ``arduplane_vs_ceiling``, ``arduplane_cpu_us_per_frame``, ``px4_frames_per_s``,
  ``px4_ceiling_frames_per_s``, ``px4_vs_ceiling`` and ``px4_cpu_us_per_frame``; the
  CPU figures are a frame's CPU time (us) in sitl, in the autopilot against sitl, in the
  responder and in the autopilot against the responder.
The figures depend on the machine and its load; they are measurements, not test results.
"""

import json
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numba
import numpy as np

from bridge import ardupilot as AP
from bridge import px4 as PX
from bridge.autopilot import set_physics_step
from sitl.physics import environment, integrators, units
from sitl.runtime import loop as L
from sitl.runtime import scenario, trim, vehicle_file
from sitl.runtime.sim import Simulation

SCENARIOS = scenario.SCENARIO_DIR

DT_S = 1.0 / 120.0
FLEET_SIZES = (1, 10, 100, 1000, 10000)
ROUNDS = 5
"""Rounds of the speed figures compared with JSBSim (:func:`_compared_rates`)."""
BRIDGES = ("ardupilot", "px4")
AUTOPILOT_KEYS = (
    "arduplane_json_frames_per_s",
    "arduplane_ceiling_frames_per_s",
    "arduplane_vs_ceiling",
    "arduplane_cpu_us_per_frame",
    "px4_frames_per_s",
    "px4_ceiling_frames_per_s",
    "px4_vs_ceiling",
    "px4_cpu_us_per_frame",
)


def _trimmed_c172():
    vehicle = vehicle_file.load("c172")
    env = environment.standard_env()
    t = trim.trim_kcas(vehicle.model, env, 100.0, 4000 * units.FT_M)
    return vehicle.model, env, t


def _fleet_stepper(model, env, t, n, budget_s):
    """(run, xs): ``run()`` steps a trimmed fleet of n for about ``budget_s`` of wall time
    (the step count found once, growing by 4) and returns its vehicle-steps per second;
    xs (n, NX) the fleet's states."""
    xs = np.tile(t.x, (n, 1))
    us = np.tile(t.u, (n, 1))
    dx_prev = np.zeros_like(xs)
    method = integrators.METHODS["ab2"]
    big = n >= integrators.PARALLEL_MIN_VEHICLES
    advance = integrators.advance_parallel if big else integrators.advance

    def timed(steps):
        t0 = time.perf_counter()
        advance(xs, us, dx_prev, model, env, DT_S, steps, method, 1)
        return time.perf_counter() - t0

    timed(1)  # compile, warm
    steps = 1
    while timed(steps) <= budget_s and steps <= 10**7:
        steps *= 4
    return (lambda: n * steps / timed(steps)), xs


def _jsbsim_stepper(seconds_sim):
    """``run()``: JSBSim's c172p, trimmed as ours, stepping ``seconds_sim`` of flight at
    DT_S; returns its steps per second."""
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

    def run():
        t0 = time.perf_counter()
        for _ in range(n):
            fdm.run()
        return n / (time.perf_counter() - t0)

    return run


def _compared_rates(model, env, t, budget_s):
    """(fleet rates by N as strings, JSBSim's rate, the fleet of the largest N's states):
    medians over ROUNDS rounds, each measuring every fleet size and then JSBSim, so
    that the ratios compare figures taken seconds apart on this shared machine, whose
    speed moves by half within a minute. Each measurement lasts about budget_s / ROUNDS."""
    runs = {}
    for n in FLEET_SIZES:
        runs[str(n)], xs = _fleet_stepper(model, env, t, n, budget_s / ROUNDS)
    runs["jsbsim"] = _jsbsim_stepper(max(2.0, budget_s * 40.0))
    rates = {key: [] for key in runs}
    for _ in range(ROUNDS):
        for key, run in runs.items():
            rates[key].append(run())
    medians = {key: float(np.median(v)) for key, v in rates.items()}
    jsb = medians.pop("jsbsim")
    return medians, jsb, xs


JSON_PEER = textwrap.dedent(
    """
    import socket, struct, sys, time
    port, frames = int(sys.argv[1]), int(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(10.0)
    s.connect(("127.0.0.1", port))
    pk = struct.Struct("<HHI16H")
    pwm = (1409, 1515, 1710, 1504) + (0,) * 12
    n, total = 0, 0.0
    while n < frames:
        t = time.perf_counter()
        s.send(pk.pack(18458, 1200, n, *pwm))
        s.recv(4096)
        total += time.perf_counter() - t
        n += 1
    print(n, total)
    """
)

PX4_PEER = textwrap.dedent(
    """
    import socket, sys, time
    from pymavlink.dialects.v20 import common as mavlink
    from bridge.mavlink_wire import Header, split_frames
    port, frames = int(sys.argv[1]), int(sys.argv[2])
    s = socket.create_connection(("127.0.0.1", port), timeout=10.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    c = [0.0] * 16
    c[4] = 0.7
    act = mavlink.MAVLink_hil_actuator_controls_message(0, c, 129, 1).pack(mav)
    buf = bytearray()
    n, total = 0, 0.0
    t = time.perf_counter()
    while n <= frames:
        buf += s.recv(65536)
        for frame in split_frames(buf, lambda reason, n_bytes: None, True):
            if Header(frame).msgid == 107:
                now = time.perf_counter()
                if n:
                    total += now - t
                n += 1
                s.sendall(act)
                t = time.perf_counter()
    print(n - 1, total)
    """
)


def fleet_scenario(n, folder):
    """A scenario file in ``folder``: n C172s in trimmed flight at 105 KCAS, 80 m apart,
    in the default scenario's world."""
    base = (SCENARIOS / "default.toml").read_text().split("[[vehicle]]")[0]
    parts = [base]
    for k in range(n):
        parts.append(
            f'[[vehicle]]\nname = "c172_{k}"\nmodel = "c172"\n[vehicle.initial]\n'
            f"n_m = {80.0 * k}\ne_m = 0.0\nyaw_deg = 236.0\nh_msl_m = 1378.0\n"
            f'trim_kcas = 105.0\nengine = "running"\n'
        )
    path = Path(folder) / f"fleet_{n}.toml"
    path.write_text("\n".join(parts))
    return path


def lockstep_rate(kind, n, seconds, folder):
    """Lockstep frames per second (and the peers' mean round trip per frame, s) through
    the ``kind`` ("ardupilot" or "px4") bridge for n airplanes against n minimal peers
    (subprocesses on loopback that answer every frame at once, doing no flying), for
    about ``seconds`` of wall time. Returns (frames_per_s, round_trip_s)."""
    sim = Simulation(scenario.load(str(fleet_scenario(n, folder))))
    loop = L.Loop(sim, lockstep=True)
    if kind == "ardupilot":
        set_physics_step(sim, loop, 1.0 / 1200)
        bridge = AP.ArduPilotBridge(sim, loop, base_port=0, log=lambda text: None)
        ports = [i.port for i in (bridge.open() and bridge.instances)]
        peer = JSON_PEER
    else:
        set_physics_step(sim, loop, PX.STEP_S)
        bridge = PX.PX4Bridge(sim, loop, base_port=0, log=lambda text: None)
        bridge.open()
        ports = [i.port for i in bridge.instances]
        peer = PX4_PEER
    loop.events.append(lambda *a: None)
    # every peer makes the same number of frames (a barrier: they end together), about
    # ``seconds`` of wall time at the rates this machine reaches
    frames = int(seconds * (10000 if kind == "ardupilot" else 6000) / n**0.9)
    bridge.sensors.sample()  # compiled before the clock runs
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", peer, str(p), str(frames)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for p in ports
    ]
    steps0 = sim.steps
    wall0 = last = None
    while any(p.poll() is None for p in procs):
        before = sim.steps
        bridge.serve(0.01)
        if sim.steps > before:
            last = time.perf_counter()
            if wall0 is None:
                wall0, steps0 = last, sim.steps
    wall = (last - wall0) if wall0 is not None else 0.0
    frames = sim.steps - steps0
    rtts = []
    for p in procs:
        out = p.stdout.read().split()
        if len(out) == 2 and int(out[0]) > 0:
            rtts.append(float(out[1]) / int(out[0]))
    bridge.close()
    fps = frames / wall if wall > 0 else 0.0
    return fps, (sum(rtts) / len(rtts) if rtts else float("nan"))


STARTUP_ARGV = ("run", "--duration", "0.1", "--speedup", "max", "--no-view", "--no-zenoh")
STARTUP_ARGV += ("--no-mavlink", "--no-progress")


def startup_s(cold):
    """Wall seconds of a whole ``sitl run`` of :data:`STARTUP_ARGV`: with an empty numba
    cache (``cold``, one run), or warm (numba's cache and Python's bytecode written by a
    first run; the best of three after it)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    argv = [sys.executable, "-m", "sitl.cli", *STARTUP_ARGV]

    def once():
        t0 = time.perf_counter()
        subprocess.run(argv, env=env, check=True, capture_output=True)
        return time.perf_counter() - t0

    if cold:
        with tempfile.TemporaryDirectory(prefix="sitl-numba-") as cache:
            env["NUMBA_CACHE_DIR"] = cache
            return once()
    once()
    return min(once() for _ in range(3))


def measure(budget_s=1.0, cold=True):
    """Every figure as a dict (see the module docstring); ``cold`` False leaves the
    cold start-up out (null)."""
    from sitl.tools import bench_autopilot

    model, env, t = _trimmed_c172()
    fleet, jsb, xs = _compared_rates(model, env, t, budget_s)
    single = fleet["1"]
    with tempfile.TemporaryDirectory() as folder:
        lockstep = {k: lockstep_rate(k, 1, max(1.0, 2.0 * budget_s), folder)[0] for k in BRIDGES}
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
        "fleet_threads": numba.get_num_threads(),
        "fleet1000_us_per_vehicle_step_per_core": numba.get_num_threads() / fleet["1000"] * 1e6,
        "json_lockstep_frames_per_s": lockstep["ardupilot"],
        "px4_lockstep_frames_per_s": lockstep["px4"],
        "bytes_per_vehicle": per_vehicle,
        "startup_warm_s": startup_s(cold=False),
        "startup_cold_s": startup_s(cold=True) if cold else None,
    } | bench_autopilot.measure(
        max(2.0, 4.0 * budget_s), os.environ.get("ARDUPLANE"), os.environ.get("PX4_BUILD")
    )


def main(args):
    r = measure(args.budget_s, cold=not args.skip_cold)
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
    print(
        f"fleet1000_us_per_vehicle_step_per_core {r['fleet1000_us_per_vehicle_step_per_core']:.3f}"
        f" ({r['fleet_threads']} threads)"
    )
    print(f"json_lockstep_frames_per_s {r['json_lockstep_frames_per_s']:6.0f}")
    print(f"px4_lockstep_frames_per_s  {r['px4_lockstep_frames_per_s']:6.0f}")
    print(f"bytes_per_vehicle    {r['bytes_per_vehicle']:12.0f}")
    print(f"startup_warm_s       {r['startup_warm_s']:12.2f}")
    cold = r["startup_cold_s"]
    print(f"startup_cold_s       {'skipped' if cold is None else f'{cold:.1f}':>12}")
    for key in AUTOPILOT_KEYS:
        if key not in r:
            continue
        if isinstance(r[key], dict):
            print(f"{key:31s} " + ", ".join(f"{k} {v:.0f}" for k, v in r[key].items()))
        else:
            print(f"{key:31s} {r[key]:8.{2 if key.endswith('_vs_ceiling') else 0}f}")
    return 0
