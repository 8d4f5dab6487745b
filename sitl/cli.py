"""The ``sitl`` command: the one place that wires scenario, physics, logs and bridges."""

import argparse
import math
import sys
import time

from sitl.physics import units
from sitl.runtime import options, vehicle_file
from sitl.runtime import scenario as scenario_mod
from sitl.runtime.config import ConfigError
from sitl.runtime.log import CsvLog
from sitl.runtime.sim import Simulation

DEFAULT_SCENARIO = "default"
MAVLINK_UDP_LISTEN = 5763
MAVLINK_TCP_LISTEN = 5762
"""The ground-station endpoint's default listening ports (ArduPilot SITL's SERIAL2/1)."""
TRIM_ALT_FT = 4000.0
"""`sitl trim`'s altitude (ft MSL) for a vehicle file without an [initial] alt_ft."""


def _speedup(text):
    """K times real time; 'max' or 0 (as SIM_SPEEDUP = 0 over MAVLink and Zenoh) for as
    fast as possible."""
    value = math.inf if text == "max" else options.number(text)
    if value == 0.0:
        return math.inf
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, or 0 or 'max', got {text!r}")
    return value


_frame_rate = options.within(1.0, 1000.0, " Hz")
"""The loop's frame rate, Hz: at least 1, so that a stop, a pause or a ground station's
input waits a second at the most."""


def _file_error(e):
    """An OSError of a file as 'FILE: reason'."""
    return f"{e.filename}: {e.strerror or e}" if e.filename else str(e)


def cmd_run(args):
    import json
    import signal

    from sitl.runtime import loop as loop_mod
    from sitl.runtime.log import Progress

    sc = scenario_mod.load(
        args.scenario, vehicle=args.vehicle, start=args.start, vehicles=args.vehicles
    )
    sim = Simulation(sc)
    duration = args.duration if args.duration is not None else sc.duration_s
    dt = sc.dt_s
    print(
        f"sitl: scenario {sc.name!r} ({sc.file}), {len(sc.vehicles)} vehicle(s), "
        f"dt {dt:g} s, integrator {sc.integrator}",
        flush=True,
    )
    arbiter = loop_mod.ControlArbiter(
        sim, initial=dict(args.control or []), timeout_s=args.control_timeout
    )
    loop = loop_mod.Loop(sim, rate_hz=args.rate, speedup=args.speedup, arbiter=arbiter)
    # --- browser view (bridge/view/): started before the other outputs, ended by the
    # loop's on_finish (or at exit) ---
    from bridge import view as view_mod

    try:
        view_mod.attach(args, loop, sim)
    except view_mod.ViewError as e:
        print(f"sitl: error: view: {e}", file=sys.stderr)
        return 2
    # --- end browser view ---

    def log_event(text, _severity, _vehicle):
        print(f"sitl: t = {sim.t_s:.3f} s: {text}", file=sys.stderr, flush=True)

    loop.events.append(log_event)
    # --- autopilot in the loop (bridge/ardupilot.py, bridge/px4.py): may set the physics
    # step to the autopilot's frame and turn off sitl's own ground-station outputs ---
    from bridge import ardupilot as ardupilot_mod
    from bridge import px4 as px4_mod

    try:
        for autopilot_mod in (ardupilot_mod, px4_mod):
            autopilot_mod.attach(args, loop, sim)
    except (OSError, ValueError) as e:
        print(f"sitl: error: autopilot bridge: {e}", file=sys.stderr)
        return 2
    dt = sim.dt_s
    # --- end autopilot in the loop ---
    if duration is not None and duration < dt:
        print(
            f"sitl: error: duration {duration:g} s (--duration, or the scenario's "
            f"duration_s) is shorter than one physics step ({dt:g} s)",
            file=sys.stderr,
        )
        return 2
    log = recorder = None
    try:
        if args.log:
            every = max(1, round(1.0 / (args.log_rate * dt)))
            if args.log_rate * dt > 1.0:
                print(
                    f"sitl: --log-rate {args.log_rate:g}: one row per physics step, "
                    f"{1.0 / dt:g} rows per simulated second",
                    file=sys.stderr,
                )
            log = CsvLog(args.log, sim, every_steps=every, report=loop.report)
            loop.outputs.append(log)
        if args.record:
            from sitl.runtime.replay import Recorder

            scenario_args = {"name_or_path": str(sc.file), "vehicle": args.vehicle}
            scenario_args |= {"start": args.start, "vehicles": args.vehicles}
            every = log.every_steps if log else None
            recorder = Recorder(args.record, sim, scenario_args, every_steps=every)
            sim.recorder = recorder
            loop.outputs.append(recorder)
    except OSError as e:
        print(f"sitl: error: {_file_error(e)}", file=sys.stderr)
        if log:
            log.close()
        return 2
    # --- flight-test manoeuvres (sitl/tools/manoeuvre.py): trim plus doublets / 3-2-1-1;
    # after the log, so that a row at a pulse's edge shows the controls the step before
    # it flew with, as the replay of its recording does ---
    from sitl.tools import manoeuvre as manoeuvre_mod

    manoeuvre_mod.attach(args, loop, sim)
    # --- end flight-test manoeuvres ---
    bridge = tlog = None
    if args.no_mavlink:
        if args.tlog:
            print("sitl: error: --tlog needs the MAVLink endpoint", file=sys.stderr)
            return 2
    else:
        from bridge import mavlink as mav
        from bridge.tlog import TlogWriter

        gcs = [mav.DEFAULT_GCS] if args.gcs is None else [g for g in args.gcs if g is not None]
        try:
            key = mav.load_key(args.mavlink_key) if args.mavlink_key else None
            bridge = mav.MavlinkBridge(
                sim,
                loop=loop,
                gcs=gcs,
                udp_listen=args.mavlink_udp_listen,
                tcp_listen=args.mavlink_tcp_listen,
                host=args.mavlink_bind,
                mavlink1=args.mavlink1,
                key=key,
                sysid_base=args.sysid,
            )
        except (OSError, ValueError) as e:
            print(f"sitl: error: MAVLink: {e}", file=sys.stderr)
            if log:
                log.close()
            return 2
        try:
            tlog = bridge.tlog = TlogWriter(args.tlog) if args.tlog else None
        except OSError as e:
            print(f"sitl: error: --tlog: {_file_error(e)}", file=sys.stderr)
            for opened in (log, recorder, bridge):
                if opened:
                    opened.close()
            return 2
        made, warnings = bridge.open()
        # A listening port given on the command line must open; the defaults (ArduPilot's
        # SERIAL ports when it runs here) may be taken, and their endpoint is then off.
        asked = {
            f"udp-listen {bridge.host}:{args.mavlink_udp_listen}": MAVLINK_UDP_LISTEN,
            f"tcp-listen {bridge.host}:{args.mavlink_tcp_listen}": MAVLINK_TCP_LISTEN,
        }
        for w in warnings:
            given = [k for k, default in asked.items() if k in w and not k.endswith(f":{default}")]
            if given:
                print(f"sitl: error: {w.replace('; endpoint off', '')}", file=sys.stderr)
                bridge.close()
                for opened in (log, recorder, tlog):
                    if opened:
                        opened.close()
                return 2
            print(f"sitl: warning: {w}", file=sys.stderr, flush=True)
        names = ", ".join(
            f"{s} ({name})" for s, (name, _, _) in zip(bridge.sysids, bridge.vehicles, strict=True)
        )
        version = 1 if args.mavlink1 else 2
        signed = ", signed" if key else ""
        print(f"sitl: MAVLink {version}{signed}, fixed wing, system id {names}, component 1")
        for d in made:
            kind, addr = d.split()[0], d.split()[1]
            if "sending to" in d:
                hint = f"QGroundControl, or mavproxy.py --master=udp:{addr}"
            elif kind == "udp":
                hint = f"mavproxy.py --master=udpout:{addr}"
            else:
                hint = f"mavproxy.py --master=tcp:{addr}"
            print(f"sitl: mavlink {d}: {hint}", flush=True)
        loop.inputs.append(bridge)
        loop.outputs.append(bridge)
        loop.events.append(bridge.on_event)
    # --- Zenoh endpoint (bridge/zenoh_bridge.py): closed by the loop's on_finish (or at exit) ---
    from bridge import zenoh_bridge

    try:
        zenoh_bridge.attach(args, loop, sim)
    except zenoh_bridge.ZenohError as e:
        print(f"sitl: error: zenoh: {e}", file=sys.stderr)
        for opened in (log, recorder, bridge):
            if opened:
                opened.close()
        return 2
    # --- end Zenoh endpoint ---
    if duration is not None and args.speedup > 1.0 and not args.no_progress:
        loop.outputs.append(Progress(duration))

    def on_signal(_signum, _frame):  # the first one stops cleanly, a second one interrupts
        loop.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    wall0 = time.monotonic()
    try:
        stats = loop.run(duration)
    except KeyboardInterrupt:
        print("sitl: interrupted", file=sys.stderr)
        stats = loop.stats()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if log:
            log.close()
        if recorder:
            recorder.close()
        if bridge:
            bridge.close()
        if tlog:
            tlog.close()
    wall = time.monotonic() - wall0
    achieved = sim.t_s / wall if wall > 0.0 else math.inf
    since = " since the last reset" if stats.get("resets") else ""
    print(
        f"sitl: simulated {sim.t_s:.3f} s{since} in {wall:.3f} s wall (x{achieved:.2f})",
        flush=True,
    )
    if stats.get("speedup") == math.inf:
        stats["speedup"] = "max"  # JSON has no infinity
    print(f"sitl: loop {json.dumps(stats, default=str)}", flush=True)
    if bridge:
        print(f"sitl: mavlink {json.dumps(bridge.stats())}", flush=True)
    return 0


def cmd_vehicles(_args):
    for name in vehicle_file.available():
        v = vehicle_file.load(name)
        print(f"{name:24s} {v.name}")
    return 0


def cmd_check(args):
    from sitl.runtime.config import load_toml

    data = load_toml(args.file)
    if "vehicle" in data or "simulation" in data:
        sc = scenario_mod.load(args.file)
        print(f"{args.file}: scenario {sc.name!r} with {len(sc.vehicles)} vehicle(s): OK")
    else:
        v = vehicle_file.load(args.file)
        print(f"{args.file}: vehicle {v.name!r}: OK")
    return 0


def cmd_trim(args):
    import json

    from sitl.physics import controls as C
    from sitl.physics import dynamics as D
    from sitl.physics import environment, propulsion
    from sitl.physics import state as S
    from sitl.runtime import trim

    vehicle = vehicle_file.load(args.vehicle)
    env = environment.standard_env()
    if args.alt_ft is None:
        args.alt_ft = vehicle.initial.alt_ft if vehicle.initial else TRIM_ALT_FT
    h_m = args.alt_ft * units.FT_M
    u0 = C.DEFAULTS.copy()
    u0[C.U_PROPELLER] = args.propeller
    try:
        t = trim.trim_kcas(
            vehicle.model,
            env,
            args.kcas,
            h_m,
            gamma_rad=math.radians(args.gamma_deg),
            turn_rate_radps=math.radians(args.turn_rate_dps),
            u0=u0,
        )
    except RuntimeError as e:
        print(
            f"sitl trim: {vehicle.file}: no trim at {args.kcas:g} KCAS, {args.alt_ft:g} ft: {e}",
            file=sys.stderr,
        )
        return 1
    _, out = trim._evaluate(t.x, t.u, vehicle.model, env)

    result = {
        "vehicle": vehicle.name,
        "kcas": args.kcas,
        "ktas": t.v_tas_mps / units.KT_MPS,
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
        "thrust_n": out[D.O_THRUST_N],
        "rpm": out[D.O_RPM],
        "blade_deg": math.degrees(t.x[S.ENGINE + propulsion.EC_BLADE_RAD]),
        "manifold_inhg": out[D.O_MANIFOLD_INHG],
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


def cmd_replay(args):
    from sitl.runtime.loop import finite_state
    from sitl.runtime.replay import ReplayError, replay

    try:
        sim = replay(args.file, args.log, args.log_rate)
    except ReplayError as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"sitl: error: {_file_error(e)}", file=sys.stderr)
        return 2
    finite = finite_state(sim)
    print(f"sitl: replayed {args.file}: t = {sim.t_s:.6f} s, {sim.steps} steps, finite {finite}")
    return 0 if finite else 1


def _cmd_bench(args):
    from sitl.tools import bench

    return bench.main(args)


def build_parser():
    p = argparse.ArgumentParser(prog="sitl", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scenario")
    r.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario file or name")
    r.add_argument("--vehicle", help="fly this vehicle (name or file) in the scenario")
    r.add_argument(
        "--vehicles",
        type=int,
        metavar="N",
        help="N copies of the scenario's first vehicle, 30 m apart in a line behind it "
        "(names NAME_0 .. NAME_N-1; with --ardupilot / --px4, autopilot instances "
        "I .. I+N-1)",
    )
    r.add_argument(
        "--start",
        choices=("runway", "air"),
        help="runway: at rest on the gear, engine idling; air: trimmed level flight",
    )
    r.add_argument(
        "--duration",
        type=options.positive,
        help="simulated seconds (default: the scenario's, else until interrupted)",
    )
    r.add_argument(
        "--speedup",
        type=_speedup,
        default=1.0,
        help="K times real time, or 'max' (or 0) for as fast as possible (default 1)",
    )
    r.add_argument(
        "--rate",
        type=_frame_rate,
        default=50.0,
        help="output frame rate, Hz of wall time (1..1000, default 50); telemetry and view "
        "are decimated from it, the physics step is the scenario's",
    )
    r.add_argument("--log", help="write a CSV log to this file")
    r.add_argument(
        "--record",
        metavar="FILE",
        help="record every input of the run (controls, environment, resets) for sitl replay",
    )
    r.add_argument(
        "--log-rate",
        type=options.positive,
        default=10.0,
        help="log rows per simulated second (default 10)",
    )

    def control(text):
        from sitl.runtime.loop import parse_control

        try:
            return parse_control(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    def port_or_off(text):
        if text in ("off", "none"):
            return None
        try:
            port = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a port or 'off', got {text!r}") from None
        if not 0 <= port < 65536:
            raise argparse.ArgumentTypeError(f"port out of range: {port}")
        return port

    def endpoint(text):
        if text in ("off", "none"):
            return None
        from bridge.mavlink import parse_endpoint

        try:
            return parse_endpoint(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    r.add_argument(
        "--control",
        action="append",
        type=control,
        metavar="NAME=VALUE",
        help="initial control (sitl.physics.controls names, e.g. throttle=0.6, pitch_trim=-0.2); "
        "repeatable; also the controls after a reset",
    )
    r.add_argument(
        "--control-timeout",
        type=options.positive,
        default=1.0,
        help="seconds without input after which a control source is lost (default 1)",
    )
    m = r.add_argument_group("MAVLink ground-station endpoint (bridge/mavlink.py)")
    m.add_argument("--no-mavlink", action="store_true", help="no MAVLink endpoint")
    m.add_argument(
        "--gcs",
        action="append",
        type=endpoint,
        metavar="udp:HOST:PORT",
        help="send to a ground station at this address (repeatable; default "
        "udp:127.0.0.1:14550; 'off' for none)",
    )
    m.add_argument(
        "--mavlink-udp-listen",
        type=port_or_off,
        default=MAVLINK_UDP_LISTEN,
        metavar="PORT",
        help="listening UDP port (default 5763; 0 any free port; 'off')",
    )
    m.add_argument(
        "--mavlink-tcp-listen",
        type=port_or_off,
        default=MAVLINK_TCP_LISTEN,
        metavar="PORT",
        help="listening TCP port (default 5762; 0 any free port; 'off')",
    )
    m.add_argument(
        "--mavlink-bind",
        default="127.0.0.1",
        metavar="HOST",
        help="address the listeners bind (default 127.0.0.1)",
    )
    m.add_argument("--mavlink1", action="store_true", help="send MAVLink 1 frames")
    m.add_argument(
        "--mavlink-key",
        metavar="FILE",
        help="sign with this key (64 hex digits, or a passphrase hashed with SHA-256)",
    )
    m.add_argument(
        "--sysid", type=int, default=1, help="MAVLink system id of the first vehicle (default 1)"
    )
    m.add_argument("--tlog", metavar="FILE", help="write every MAVLink frame sent and received")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)
    t = sub.add_parser("trim", help="trim a vehicle and print its linear modes")
    t.add_argument("--vehicle", required=True)
    t.add_argument("--kcas", type=options.positive, required=True, help="calibrated airspeed, kt")
    t.add_argument(
        "--alt-ft",
        type=options.finite,
        default=None,
        help=f"altitude MSL, ft (default: the vehicle file's [initial] alt_ft, or {TRIM_ALT_FT:g})",
    )
    t.add_argument("--gamma-deg", type=options.finite, default=0.0, help="flight-path angle, deg")
    t.add_argument("--turn-rate-dps", type=options.finite, default=0.0, help="turn rate, deg/s")
    t.add_argument(
        "--propeller",
        type=options.within(0.0, 1.0),
        default=1.0,
        help="propeller lever 0..1 (a constant-speed propeller's governed rpm; default 1)",
    )
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=cmd_trim)
    b = sub.add_parser("bench", help="print the physics' speed figures (and JSBSim's)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--budget-s", type=options.positive, default=1.0, help="seconds per figure")
    b.add_argument(
        "--skip-cold",
        action="store_true",
        help="leave out the cold start-up (compiles every kernel into an empty cache: minutes)",
    )
    b.set_defaults(func=_cmd_bench)
    rp = sub.add_parser("replay", help="replay a run recorded with sitl run --record")
    rp.add_argument("file", help="the recording")
    rp.add_argument("--log", help="write the replayed run's CSV log to this file")
    rp.add_argument(
        "--log-rate",
        type=options.positive,
        help="log rows per simulated second (default: the recorded run's)",
    )
    rp.set_defaults(func=cmd_replay)
    v = sub.add_parser("vehicles", help="list the airplanes")
    v.set_defaults(func=cmd_vehicles)
    c = sub.add_parser("check", help="validate a vehicle or scenario file")
    c.add_argument("file")
    c.set_defaults(func=cmd_check)
    # --- browser view (bridge/view/): sitl run --no-view / --view-*, sitl snapshot ---
    from bridge import view as view_mod
    from bridge.view import snapshot as view_snapshot

    view_mod.add_arguments(r)
    view_snapshot.add_snapshot_command(sub)
    # --- end browser view ---
    # --- autopilot in the loop: sitl run --ardupilot / --px4 [--instance I] ---
    from bridge import ardupilot as ardupilot_mod
    from bridge import px4 as px4_mod

    ardupilot_mod.add_arguments(r)
    px4_mod.add_arguments(r)
    from bridge import px4_params

    px4_params.add_command(sub)
    # --- end autopilot in the loop ---
    # --- Zenoh: sitl run --no-zenoh / --zenoh-* / --sim-name, sitl remote ---
    from bridge import zenoh_bridge, zenoh_client

    zenoh_bridge.add_arguments(r)
    zenoh_client.add_remote_command(sub)
    # --- end Zenoh ---
    # --- model identification: sitl run --manoeuvre, sitl fit (sitl/tools/) ---
    from sitl.tools import fit as fit_mod
    from sitl.tools import manoeuvre as manoeuvre_mod

    manoeuvre_mod.add_arguments(r)
    fit_mod.add_command(sub)
    # --- end model identification ---
    from sitl.tools import mission as mission_mod

    mission_mod.add_command(sub)
    from sitl.tools import sweep as sweep_mod

    sweep_mod.add_command(sub)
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
