"""A small Zenoh client for simulators running ``bridge.zenoh_bridge``, and ``sitl remote``.

From Python::

    from bridge.zenoh_client import Client

    with Client() as c:                          # client mode, tcp/127.0.0.1:7447
        print(c.vehicles())                      # [("host-123", "c172"), ...]
        sim, v = c.resolve("c172")
        print(c.info(sim, v)["fields"]["state"])
        c.params(sim, v, set={"SIM_WIND_SPD": 5.0})
        c.command(sim, v, "pause"); c.command(sim, v, "step", n=10)
        c.subscribe(sim, v, "state", lambda msg: print(msg["t_s"], msg["h_msl_m"]))
        c.send_controls(sim, v, {"pitch": 0.1, "throttle": 0.8})   # repeat a few times a s

From the shell::

    sitl remote list
    sitl remote watch c172 --fields t_s,h_msl_m,airspeed_mps
    sitl remote send c172 throttle=0.8 pitch=0.1 --duration 5
    sitl remote send c172 --keyboard
    sitl remote cmd c172 pause | resume | reset | step 10 | wind 5 270 | fail engine |
                           fail surface elevator | fail sensor gps frozen | clear
    sitl remote params c172 [SIM_WIND_SPD | SIM_WIND_SPD=5 ...]

``--connect ENDPOINT`` (default tcp/127.0.0.1:7447, repeatable), ``--zenoh-config FILE``
and ``--zenoh-mode`` choose the network as for ``sitl run``. A vehicle is named
``SIM/VEHICLE`` or just ``VEHICLE`` when one simulator has it.
"""

import argparse
import math
import os
import sys
import threading
import time

import zenoh

from bridge import zenoh_bridge as zb
from sitl.runtime import options

DEFAULT_TIMEOUT_S = 3.0
WATCH_FIELDS = {
    "state": ("t_s", "h_msl_m", "airspeed_mps", "roll_deg", "pitch_deg", "yaw_deg", "rpm"),
    "controls": ("t_s", "source", "seq"),
    "status": ("t_s", "mode", "source", "status", "failures", "rx"),
}


class RemoteError(RuntimeError):
    """An error reply (its text), no reply, or no such vehicle."""


class Client:
    """A Zenoh session that talks to ``sitl`` simulators (see the module docstring)."""

    def __init__(
        self,
        connect=None,
        *,
        mode="client",
        listen=None,
        config_file=None,
        options=(),
        timeout_s=DEFAULT_TIMEOUT_S,
        client_id=None,
    ):
        if connect is None and not config_file:
            connect = [zb.DEFAULT_ENDPOINT]
        conf = zb.make_config(
            mode, listen, list(connect or []), config_file, options, default_listen=False
        )
        try:
            self.session = zb.open_session(conf)
        except ValueError as e:
            raise RemoteError(f"cannot join the Zenoh network at {connect}: {e}") from None
        self.timeout_s = timeout_s
        self.client_id = client_id
        self._seq = {}
        self._pubs = {}
        self._subs = []
        self._lock = threading.Lock()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        self._pubs = {}
        try:
            self.session.close()
        except Exception:
            pass

    # --------------------------------------------------------------- discovery
    def vehicles(self, sim="*", timeout_s=None):
        """[(sim, vehicle)] of the liveliness tokens present, sorted."""
        out = set()
        replies = self.session.liveliness().get(
            f"{zb.PREFIX}/{sim}/*/alive", timeout=timeout_s or self.timeout_s
        )
        for r in replies:
            if r.ok is not None:
                parts = str(r.ok.key_expr).split("/")
                if len(parts) == 4:
                    out.add((parts[1], parts[2]))
        return sorted(out)

    def on_vehicles(self, callback, sim="*"):
        """``callback(sim, vehicle, alive)`` for each vehicle present now and each one that
        appears or vanishes later. Returns the subscriber (undeclared by close())."""

        def on_sample(sample):
            parts = str(sample.key_expr).split("/")
            if len(parts) == 4:
                callback(parts[1], parts[2], sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            f"{zb.PREFIX}/{sim}/*/alive", on_sample, history=True
        )
        self._subs.append(sub)
        return sub

    def resolve(self, target):
        """'SIM/VEHICLE' or 'VEHICLE' -> (sim, vehicle); RemoteError when absent or
        ambiguous."""
        if "/" in target:
            sim, _, vehicle = target.partition("/")
            if (sim, vehicle) not in self.vehicles(sim):
                raise RemoteError(f"no vehicle {target!r} on the network")
            return sim, vehicle
        found = [(s, v) for s, v in self.vehicles() if v == target]
        if not found:
            raise RemoteError(f"no vehicle {target!r} on the network")
        if len(found) > 1:
            sims = ", ".join(s for s, _ in found)
            raise RemoteError(
                f"vehicle {target!r} is on several simulators ({sims}): name it SIM/VEHICLE"
            )
        return found[0]

    # ------------------------------------------------------------------ streams
    def subscribe(self, sim, vehicle, what, callback, raw=False):
        """``callback(msg)`` for each publication of ``sitl/SIM/VEHICLE/WHAT`` (wildcards
        allowed), decoded to a dict whatever its encoding (``raw``: the Zenoh sample).
        A message that cannot be decoded gives ``{"error": text, "key": key}``."""

        def on_sample(sample):
            if raw:
                callback(sample)
                return
            try:
                msg = zb.decode_sample(sample.key_expr, sample.payload.to_bytes(), sample.encoding)
            except zb.BadInput as e:
                msg = {"error": str(e), "key": str(sample.key_expr)}
            parts = str(sample.key_expr).split("/")
            msg.setdefault("sim", parts[1])
            msg.setdefault("vehicle", parts[2])
            msg["key"] = str(sample.key_expr)
            callback(msg)

        sub = self.session.declare_subscriber(f"{zb.PREFIX}/{sim}/{vehicle}/{what}", on_sample)
        self._subs.append(sub)
        return sub

    def send_controls(self, sim, vehicle, values, *, encoding="json", seq=None):
        """Publish ``values`` ({control name: number}) to the vehicle's cmd/controls with
        the next sequence number and the time now; returns the sequence number."""
        key = f"{zb.PREFIX}/{sim}/{vehicle}/cmd/controls"
        with self._lock:
            if seq is None:
                seq = self._seq.get(key, 0) + 1
            self._seq[key] = seq
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(key, express=True)
        payload, enc = zb.encode_cmd_controls(
            values, seq, time.time(), encoding=encoding, client=self.client_id
        )
        pub.put(payload, encoding=enc)
        return seq

    # ------------------------------------------------------------------ queries
    def get(self, key, args=None, payload=None, timeout_s=None):
        """Query ``key`` (with selector parameters ``args`` and a JSON ``payload`` object);
        returns [(reply key, decoded JSON)]; RemoteError on an error reply."""
        selector = key
        if args:
            selector += "?" + ";".join(f"{k}={v}" if v != "" else k for k, v in args.items())
        kw = {}
        if payload is not None:
            body = {"schema": zb.SCHEMA_VERSION, **payload}
            kw = {"payload": zb._json_encode(body), "encoding": zb.ENC_JSON}
        out, errors = [], []
        for r in self.session.get(selector, timeout=timeout_s or self.timeout_s, **kw):
            if r.ok is not None:
                out.append((str(r.ok.key_expr), zb.decode_json_object(r.ok.payload.to_bytes())))
            else:
                text = r.err.payload.to_bytes()
                try:
                    text = zb._json_decode(text).get("error", text)
                except Exception:
                    text = text.decode(errors="replace")
                errors.append(str(text))
        if errors:
            raise RemoteError("; ".join(errors))
        return out

    def _one(self, key, args=None, payload=None, timeout_s=None):
        replies = self.get(key, args, payload, timeout_s)
        if not replies:
            raise RemoteError(f"no reply from {key} (is the simulator there?)")
        return replies[0][1]

    def info(self, sim, vehicle):
        return self._one(f"{zb.PREFIX}/{sim}/{vehicle}/info")

    def params(self, sim, vehicle, get=None, set=None):
        """Every parameter, those named in ``get``, or set ``set`` ({name: value})."""
        payload = {}
        if get:
            payload["get"] = list(get)
        if set:
            payload["set"] = dict(set)
        return self._one(f"{zb.PREFIX}/{sim}/{vehicle}/params", payload=payload or None)

    def command(self, sim, vehicle, name, timeout_s=None, **args):
        """Run a command (reset, pause, resume, step, wind, fail, clear, controls)."""
        return self._one(
            f"{zb.PREFIX}/{sim}/{vehicle}/cmd/{name}", payload=args or None, timeout_s=timeout_s
        )


# ---------------------------------------------------------------- command line
def _client(args):
    return Client(
        args.connect,
        mode=args.zenoh_mode,
        config_file=args.zenoh_config,
        timeout_s=args.timeout,
    )


def _value(text):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def _pairs(items, what):
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise RemoteError(f"{what}: expected NAME=VALUE, got {item!r}")
        v = _value(value)
        if isinstance(v, float) and not math.isfinite(v):
            raise RemoteError(f"{what}: {item!r}: {value!r} is not a finite number")
        out[name] = v
    return out


def _print_json(obj):
    print(zb._json_encode(obj).decode(), flush=True)


def cmd_list(args):
    with _client(args) as c:
        if args.watch:
            c.on_vehicles(lambda s, v, alive: print(f"{'+' if alive else '-'} {s}/{v}", flush=True))
            _wait(args.duration)
            return 0
        found = c.vehicles()
        for sim, vehicle in found:
            line = f"{sim}/{vehicle}"
            if args.info:
                try:
                    i = c.info(sim, vehicle)
                    line += f"  {i.get('model')}  ({i.get('scenario')})"
                except RemoteError as e:
                    line += f"  ({e})"
            print(line, flush=True)
        if not found:
            print("sitl: remote: no vehicle on the network", file=sys.stderr)
        return 0


def _wait(duration):
    t_end = math.inf if duration is None else time.monotonic() + duration
    try:
        while time.monotonic() < t_end:
            time.sleep(min(0.2, max(0.0, t_end - time.monotonic())))
    except KeyboardInterrupt:
        pass


def _target(c, text):
    if text in ("*", "all"):
        return "*", "*"
    if "/" in text and "*" in text:
        sim, _, vehicle = text.partition("/")
        return sim, vehicle
    return c.resolve(text)


def cmd_watch(args):
    fields = args.fields.split(",") if args.fields else WATCH_FIELDS.get(args.key)
    count = [0]
    done = threading.Event()

    def show(msg):
        if done.is_set():
            return
        try:
            if args.json or fields is None:
                _print_json(msg)
            else:
                vals = []
                for f in fields:
                    v = msg.get(f, msg.get("controls", {}).get(f) if "controls" in msg else None)
                    vals.append(f"{f}={v:.6g}" if isinstance(v, float) else f"{f}={v}")
                print(f"{msg.get('sim')}/{msg.get('vehicle')} " + " ".join(vals), flush=True)
        except BrokenPipeError:  # the reader went away (| head): stop quietly
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            done.set()
            return
        count[0] += 1
        if args.count and count[0] >= args.count:
            done.set()

    with _client(args) as c:
        sim, vehicle = _target(c, args.target)
        c.subscribe(sim, vehicle, args.key, show)
        t_end = math.inf if args.duration is None else time.monotonic() + args.duration
        try:
            while not done.is_set() and time.monotonic() < t_end:
                done.wait(0.1)
        except KeyboardInterrupt:
            pass
    return 0


def cmd_send(args):
    with _client(args) as c:
        sim, vehicle = c.resolve(args.target)
        if args.keyboard:
            return _keyboard(c, sim, vehicle, args)
        values = _pairs(args.controls, "send")
        values = zb.check_controls(values) if values else {}
        if not values:
            raise RemoteError("send: give controls NAME=VALUE (or --keyboard)")
        enc = "binary" if args.binary else "json"
        period = 1.0 / args.rate
        t_end = time.monotonic() + (0.0 if args.once else args.duration)
        n = 0
        try:
            while True:
                c.send_controls(sim, vehicle, values, encoding=enc)
                n += 1
                if time.monotonic() + period > t_end:
                    break
                time.sleep(period)
        except KeyboardInterrupt:
            pass
        time.sleep(0.05)  # let the last publication leave
        print(f"sitl: remote: sent {n} x {values} to {sim}/{vehicle}", flush=True)
    return 0


def _keyboard(c, sim, vehicle, args):
    """Fly with the keyboard: w/s pitch down/up, a/d roll, q/e yaw, r/f throttle,
    space centres the stick, x quits. Sends at --rate (default 10 Hz)."""
    import select
    import termios
    import tty

    if not sys.stdin.isatty():
        raise RemoteError("--keyboard needs a terminal")
    u = {"pitch": 0.0, "roll": 0.0, "yaw": 0.0, "throttle": 0.5}
    steps = {
        "w": ("pitch", -0.05),
        "s": ("pitch", 0.05),
        "a": ("roll", -0.05),
        "d": ("roll", 0.05),
        "q": ("yaw", -0.05),
        "e": ("yaw", 0.05),
        "r": ("throttle", 0.05),
        "f": ("throttle", -0.05),
    }
    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    print("w/s pitch, a/d roll, q/e yaw, r/f throttle, space centre, x quit\r", flush=True)
    try:
        tty.setcbreak(fd)
        period = 1.0 / args.rate
        while True:
            ready, _, _ = select.select([fd], [], [], period)
            keys = os.read(fd, 64).decode(errors="ignore") if ready else ""
            if any(ch in keys for ch in ("x", "\x1b", "\x03")):
                break
            for ch in keys:
                if ch == " ":
                    u.update(pitch=0.0, roll=0.0, yaw=0.0)
                elif ch in steps:
                    name, d = steps[ch]
                    lo, hi = zb.C.RANGES[zb.C.NAMES[name]]
                    u[name] = round(min(max(u[name] + d, lo), hi), 6)
            c.send_controls(sim, vehicle, u)
            line = "  ".join(f"{k} {v:+.2f}" for k, v in u.items())
            print(f"\r{sim}/{vehicle}: {line}   ", end="", flush=True)
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)
        print()
    return 0


def _command_args(name, words):
    """Positional shortcuts: step N; wind SPEED FROM [UP]; fail engine | surface NAME
    [VALUE] | sensor NAME [MODE]; clear [KIND]; then NAME=VALUE pairs."""
    pos = [w for w in words if "=" not in w]
    args = _pairs([w for w in words if "=" in w], name)

    def number(text):  # JSON sends NaN as null: the simulator would see None
        v = _value(text)
        if isinstance(v, float) and not math.isfinite(v):
            raise RemoteError(f"cmd {name}: {text!r} is not a finite number")
        return v

    if name == "step" and pos:
        args["n"] = number(pos[0])
    elif name == "wind":
        for key, v in zip(("speed_mps", "from_deg", "up_mps"), pos, strict=False):
            args[key] = number(v)
    elif name == "fail" and pos:
        args["failure"] = pos[0]
        if pos[0] == "surface" and len(pos) > 1:
            args["surface"] = pos[1]
            if len(pos) > 2:
                args["value"] = number(pos[2])
        elif pos[0] == "sensor" and len(pos) > 1:
            args["sensor"] = pos[1]
            if len(pos) > 2:
                args["mode"] = pos[2]
    elif name == "clear" and pos:
        args["failure"] = pos[0]
    elif pos:
        raise RemoteError(f"cmd {name}: unexpected argument(s) {' '.join(pos)}")
    return args


def cmd_cmd(args):
    with _client(args) as c:
        sim, vehicle = c.resolve(args.target)
        reply = c.command(sim, vehicle, args.command, **_command_args(args.command, args.args))
        _print_json(reply)
    return 0


def cmd_params(args):
    with _client(args) as c:
        sim, vehicle = c.resolve(args.target)
        to_set = _pairs([w for w in args.names if "=" in w], "params")
        get = [w for w in args.names if "=" not in w]
        reply = c.params(sim, vehicle, get=get or None, set=to_set or None)
        for name, p in reply["params"].items():
            flag = "" if p["writable"] else "  (read-only)"
            print(f"{name:16s} {p['value']:<12.6g} {p['doc']}{flag}", flush=True)
    return 0


def _run(fn):
    def wrapped(args):
        try:
            return fn(args)
        except (RemoteError, zb.BadInput, ValueError) as e:
            print(f"sitl: remote: error: {e}", file=sys.stderr)
            return 2

    return wrapped


def add_remote_command(sub):
    """``sitl remote list|watch|send|cmd|params``."""
    r = sub.add_parser("remote", help="talk to simulators over Zenoh")
    r.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to join (repeatable; default {zb.DEFAULT_ENDPOINT})",
    )
    r.add_argument("--zenoh-config", metavar="FILE", help="Zenoh's configuration file")
    r.add_argument("--zenoh-mode", choices=("client", "peer"), default="client")
    r.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="query timeout, s (default 3)"
    )
    rs = r.add_subparsers(dest="remote_command", required=True)
    p = rs.add_parser("list", help="list the vehicles on the network")
    p.add_argument("--info", action="store_true", help="also show each vehicle's model")
    p.add_argument("--watch", action="store_true", help="show vehicles appear and vanish")
    p.add_argument(
        "--duration", type=options.positive, help="with --watch: seconds (default: until ^C)"
    )
    p.set_defaults(func=_run(cmd_list))
    p = rs.add_parser("watch", help="print a vehicle's state (or another stream)")
    p.add_argument("target", help="VEHICLE, SIM/VEHICLE, or '*' for every vehicle")
    p.add_argument(
        "--key",
        default="state",
        help="state (default), controls, status or sensors/<name>",
    )
    p.add_argument("--fields", help="comma-separated fields to print")
    p.add_argument("--json", action="store_true", help="print whole messages as JSON lines")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--duration", type=options.positive, help="stop after this many seconds")
    p.set_defaults(func=_run(cmd_watch))
    p = rs.add_parser("send", help="send controls (NAME=VALUE ...) or fly with the keyboard")
    p.add_argument("target")
    p.add_argument("controls", nargs="*", metavar="NAME=VALUE")
    p.add_argument("--rate", type=float, default=10.0, help="sends per second (default 10)")
    p.add_argument(
        "--duration", type=options.positive, default=3.0, help="seconds to keep sending (default 3)"
    )
    p.add_argument("--once", action="store_true", help="send once")
    p.add_argument("--binary", action="store_true", help="binary encoding instead of JSON")
    p.add_argument("--keyboard", action="store_true", help="fly with the keyboard")
    p.set_defaults(func=_run(cmd_send))
    p = rs.add_parser("cmd", help="run a command: " + ", ".join(zb.COMMANDS))
    p.add_argument("target")
    p.add_argument("command", choices=zb.COMMANDS)
    p.add_argument("args", nargs="*", help="e.g. step 10; wind 5 270; fail engine")
    p.set_defaults(func=_run(cmd_cmd))
    p = rs.add_parser("params", help="get or set parameters")
    p.add_argument("target")
    p.add_argument("names", nargs="*", metavar="NAME[=VALUE]")
    p.set_defaults(func=_run(cmd_params))
    return r


def main(argv=None):
    parser = argparse.ArgumentParser(prog="sitl")
    add_remote_command(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["remote", *(argv if argv is not None else sys.argv[1:])])
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
