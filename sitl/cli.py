"""The ``sitl`` command: the one place that wires scenario, physics, logs and bridges."""

import argparse
import sys
import time

from sitl import scenario as scenario_mod
from sitl import state as S
from sitl.config import ConfigError
from sitl.log import CsvLog
from sitl.sim import Simulation
from vehicles import loader

DEFAULT_SCENARIO = "default"


def _speedup(text):
    if text == "max":
        return float("inf")
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"--speedup must be > 0 or 'max', got {text!r}")
    return value


def _positive(text):
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def cmd_run(args):
    sc = scenario_mod.load(args.scenario)
    sim = Simulation(sc)
    duration = args.duration if args.duration is not None else sc.duration_s
    dt = sc.dt_s
    log_every = max(1, round(1.0 / (args.log_rate * dt)))
    total = None if duration is None else round(duration / dt)
    print(
        f"sitl: scenario {sc.name!r} ({sc.file}), {len(sc.vehicles)} vehicle(s), "
        f"dt {dt:g} s, integrator {sc.integrator}",
        flush=True,
    )
    log = CsvLog(args.log, sim) if args.log else None
    wall0 = time.monotonic()
    reported = 0
    try:
        if log:
            log.write(sim)
        while total is None or sim.steps < total:
            n = log_every if total is None else min(log_every, total - sim.steps)
            status = sim.step(n)
            if log:
                log.write(sim)
            if status & ~reported:
                for text in S.status_text(status & ~reported):
                    print(f"sitl: t = {sim.t_s:.3f} s: {text}", file=sys.stderr, flush=True)
                reported |= status
            if args.speedup != float("inf"):
                lag = sim.t_s / args.speedup - (time.monotonic() - wall0)
                if lag > 0.0:
                    time.sleep(lag)
    except KeyboardInterrupt:
        print("sitl: interrupted", file=sys.stderr)
    finally:
        if log:
            log.close()
    wall = time.monotonic() - wall0
    print(f"sitl: simulated {sim.t_s:.3f} s in {wall:.3f} s wall", flush=True)
    return 0


def cmd_vehicles(_args):
    for name in loader.available():
        v = loader.load(name)
        print(f"{name:24s} {v.name}")
    return 0


def cmd_check(args):
    from sitl.config import load_toml

    data = load_toml(args.file)
    if "vehicle" in data or "simulation" in data:
        sc = scenario_mod.load(args.file)
        print(f"{args.file}: scenario {sc.name!r} with {len(sc.vehicles)} vehicle(s): OK")
    else:
        v = loader.load(args.file)
        print(f"{args.file}: vehicle {v.name!r}: OK")
    return 0


def cmd_trim(args):
    import json
    import math

    from sitl import environment, trim

    vehicle = loader.load(args.vehicle)
    env = environment.standard_env()
    h_m = args.alt_ft * trim.FT_M
    T_K, p_pa, rho, *_ = environment.air(h_m, env.params)
    v_tas = trim.tas_from_cas(args.kcas * trim.KT_MPS, p_pa, rho)
    t = trim.trim(
        vehicle.model,
        env,
        v_tas,
        h_m,
        gamma_rad=math.radians(args.gamma_deg),
        turn_rate_radps=math.radians(args.turn_rate_dps),
    )
    _, out = trim._evaluate(t.x, t.u, vehicle.model, env)
    from sitl import controls as C
    from sitl import dynamics as D

    result = {
        "vehicle": vehicle.name,
        "kcas": args.kcas,
        "ktas": v_tas / trim.KT_MPS,
        "alt_ft": args.alt_ft,
        "alpha_deg": math.degrees(t.alpha_rad),
        "beta_deg": math.degrees(t.beta_rad),
        "pitch_deg": math.degrees(t.theta_rad),
        "bank_deg": math.degrees(t.phi_rad),
        "elevator_deg": out[D.O_ELEVATOR_DEG],
        "aileron_deg": out[D.O_AILERON_DEG],
        "rudder_deg": out[D.O_RUDDER_DEG],
        "pitch_cmd": t.u[C.U_PITCH],
        "throttle": t.u[C.U_THROTTLE],
        "thrust_n": t.u[C.U_THROTTLE] * vehicle.model.params[D.VP_THRUST_MAX_N],
        "residual": t.residual,
        "modes": [m.as_dict() for m in t.modes],
    }
    if args.json:
        print(json.dumps(result))
        return 0
    for k, v in result.items():
        if k == "residual":
            print(f"{k:14s} {v:.3g}")
        elif k != "modes":
            print(f"{k:14s} {v:.4f}" if isinstance(v, float) else f"{k:14s} {v}")
    for m in t.modes:
        per = (
            f"period {m.period_s:7.2f} s  damping {m.damping_ratio:6.3f}"
            if m.period_s
            else (f"time constant {m.time_constant_s:8.3f} s")
        )
        print(f"mode {m.name:14s} {per}  wn {m.natural_frequency_radps:.3f} rad/s")
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog="sitl", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scenario")
    r.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario file or name")
    r.add_argument(
        "--duration",
        type=_positive,
        help="simulated seconds (default: the scenario's, else until interrupted)",
    )
    r.add_argument(
        "--speedup",
        type=_speedup,
        default=1.0,
        help="K times real time, or 'max' for as fast as possible (default 1)",
    )
    r.add_argument("--log", help="write a CSV log to this file")
    r.add_argument(
        "--log-rate",
        type=_positive,
        default=10.0,
        help="log rows per simulated second (default 10)",
    )
    r.set_defaults(func=cmd_run)
    t = sub.add_parser("trim", help="trim a vehicle and print its linear modes")
    t.add_argument("--vehicle", required=True)
    t.add_argument("--kcas", type=_positive, required=True, help="calibrated airspeed, kt")
    t.add_argument("--alt-ft", type=float, default=0.0, help="altitude MSL, ft")
    t.add_argument("--gamma-deg", type=float, default=0.0, help="flight-path angle, deg")
    t.add_argument("--turn-rate-dps", type=float, default=0.0, help="turn rate, deg/s")
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=cmd_trim)
    v = sub.add_parser("vehicles", help="list the airplanes")
    v.set_defaults(func=cmd_vehicles)
    c = sub.add_parser("check", help="validate a vehicle or scenario file")
    c.add_argument("file")
    c.set_defaults(func=cmd_check)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
