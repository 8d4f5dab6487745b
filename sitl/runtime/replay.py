"""Recorded runs and their bit-for-bit replay (``sitl run --record FILE``, ``sitl replay``).

What a run's trajectory depends on, beyond its scenario, enters the simulation between
physics steps: the controls every source sets (ground stations, autopilots, Zenoh, the
scenario's script, failures), the environment (wind, turbulence, temperature and QNH
parameters), the step (an autopilot's frame), and vehicles put back (a reset, a
restarted autopilot). :class:`Recorder` sees every :meth:`Simulation.step` call and
writes, before it, whatever of these changed since the last one; :func:`replay` builds the
same simulation and makes the same calls with the same inputs, so the states, and the CSV
log written from them, are bit for bit the run's.

File: JSON lines. The first is the header: ``format`` (:data:`FORMAT`), the scenario
arguments, the SHA-256 of the scenario and vehicle files, the log's ``every_steps``, and
the initial ``dt_s``, environment and fleets (``x``, ``u``, ``dx_prev``). Then one line
per step call: ``n`` (steps), ``at`` (``sim.steps`` before it) when not where the last
call ended, and the changes: ``dt_s``, ``env`` ({field: array}), ``u`` / ``x`` /
``dx`` ({fleet index: array}); or ``{"reset": true}`` for the loop's reset. Arrays are
float64, little-endian, base64 (exact). About 60 bytes a step when nothing changes, a
few hundred when an autopilot moves the controls every frame.
"""

import base64
import hashlib
import json
import math
from pathlib import Path

import numpy as np

FORMAT = "sitl-replay/1"


class ReplayError(ValueError):
    """A recording that cannot be replayed; the message names the file and why."""


def _enc(a):
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f8").tobytes()).decode()


def _dec(text, shape, where):
    try:
        a = np.frombuffer(base64.b64decode(text, validate=True), dtype="<f8")
        return a.reshape(shape).astype(np.float64)
    except (ValueError, TypeError) as e:
        raise ReplayError(f"{where}: not an array of shape {shape}: {e}") from None


def _digests(sc):
    files = {str(sc.file): sc.file}
    for spec in sc.vehicles:
        files[str(spec.vehicle.file)] = Path(spec.vehicle.file)
    return {name: hashlib.sha256(path.read_bytes()).hexdigest() for name, path in files.items()}


class Recorder:
    """Writes a run's inputs to ``path`` (see the module docstring): install it with
    ``sim.recorder = recorder`` and put it in the loop's outputs (for ``on_reset`` and
    ``on_finish``). ``scenario_args``: the :func:`sitl.runtime.scenario.load` keywords
    the run's scenario came from; ``every_steps``: its CSV log's (or None)."""

    def __init__(self, path, sim, scenario_args, every_steps=None):
        self.path = Path(path)
        self.sim = sim
        self.file = open(self.path, "w")  # noqa: SIM115 - closed in close()
        self.scenario_args = scenario_args
        self.every_steps = every_steps
        self.started = False
        self._end = None  # sim.steps where the last call ended

    def _write(self, obj):
        self.file.write(json.dumps(obj, separators=(",", ":")) + "\n")

    def _start(self, sim):
        env = sim.env
        self._write(
            {
                "format": FORMAT,
                "scenario": self.scenario_args,
                "sha256": _digests(sim.scenario),
                "every_steps": self.every_steps,
                "dt_s": sim.dt_s,
                "steps": sim.steps,
                "env": {name: _enc(a) for name, a in zip(env._fields, env, strict=True)},
                "fleets": [
                    {"x": _enc(f.x), "u": _enc(f.u), "dx": _enc(f.dx_prev)} for f in sim.fleets
                ],
            }
        )
        self._dt = sim.dt_s
        self._env = [a.copy() for a in env]
        self._u = [f.u.copy() for f in sim.fleets]
        self._x = [f.x.copy() for f in sim.fleets]
        self._dx = [f.dx_prev.copy() for f in sim.fleets]
        self._end = sim.steps
        self.started = True

    def before_step(self, sim, n_steps):
        """Called by :meth:`Simulation.step` before it steps."""
        if not self.started:
            self._start(sim)
        rec = {"n": int(n_steps)}
        if sim.steps != self._end:
            rec["at"] = sim.steps
        if sim.dt_s != self._dt:
            rec["dt_s"] = self._dt = sim.dt_s
        env = {}
        for name, a, seen in zip(sim.env._fields, sim.env, self._env, strict=True):
            if not np.array_equal(a, seen, equal_nan=True):
                env[name] = _enc(a)
                seen[...] = a
        if env:
            rec["env"] = env
        for key, arrays, attr in (
            ("u", self._u, "u"),
            ("x", self._x, "x"),
            ("dx", self._dx, "dx_prev"),
        ):
            changed = {}
            for j, (f, seen) in enumerate(zip(sim.fleets, arrays, strict=True)):
                a = getattr(f, attr)
                if not np.array_equal(a, seen, equal_nan=True):
                    changed[str(j)] = _enc(a)
                    seen[...] = a
            if changed:
                rec[key] = changed
        self._write(rec)

    def after_step(self, sim):
        """Called by :meth:`Simulation.step` after it stepped."""
        for f, x, dx in zip(sim.fleets, self._x, self._dx, strict=True):
            x[...] = f.x
            dx[...] = f.dx_prev
        self._end = sim.steps

    # loop hooks
    def on_frame(self, sim, t_s):
        pass

    def on_reset(self, sim):
        if self.started:
            self._write({"reset": True})

    def on_finish(self, sim):
        self.file.flush()

    def close(self):
        self.file.close()


_INTEGERS = {"n": "a step count", "at": "a step number"}
_ARRAYS = ("env", "u", "x", "dx")


def _check_record(where, rec):
    """ReplayError naming ``where`` (file:line), the key and its value, for a step call
    that is not one :class:`Recorder` writes."""
    unknown = sorted(set(rec) - {*_INTEGERS, *_ARRAYS, "dt_s", "reset"})
    if unknown:
        raise ReplayError(f"{where}: unknown key {unknown[0]!r}")
    for key, what in _INTEGERS.items():
        v = rec.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ReplayError(f"{where}: {key} = {v!r}: expected {what}, an integer >= 0")
    dt = rec.get("dt_s", 1.0)
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0.0 < dt < math.inf:
        raise ReplayError(f"{where}: dt_s = {dt!r}: expected a time step > 0 (s)")
    for key in _ARRAYS:
        arrays = rec.get(key, {})
        if not isinstance(arrays, dict) or not all(isinstance(t, str) for t in arrays.values()):
            raise ReplayError(f"{where}: {key} = {arrays!r}: expected {{name: base64 array}}")
        if key != "env" and not all(j.isdigit() for j in arrays):
            raise ReplayError(f"{where}: {key}: fleet keys {list(arrays)}: expected fleet indices")


def read(path):
    """(header, records) of a recording; ReplayError naming the file and line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ReplayError(f"{path}: cannot read: {e}") from None
    out = []
    for n, line in enumerate(lines, 1):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            if n == len(lines):  # the run was killed while writing its last line
                break
            raise ReplayError(f"{path}:{n}: not JSON: {e}") from None
        if not isinstance(obj, dict):
            raise ReplayError(f"{path}:{n}: not a JSON object")
        if out:  # a step call (the header is checked as it is used)
            _check_record(f"{path}:{n}", obj)
        out.append(obj)
    if not out or out[0].get("format") != FORMAT:
        raise ReplayError(f"{path}: not a sitl recording (its first line has no {FORMAT!r})")
    return out[0], out[1:]


def build(path, header):
    """The simulation of a recording's header (its initial state: :func:`restore`)."""
    from sitl.runtime import scenario
    from sitl.runtime.sim import Simulation

    args = header.get("scenario") or {}
    try:
        sc = scenario.load(**args)
    except TypeError as e:
        raise ReplayError(f"{path}: scenario arguments {args}: {e}") from None
    now = _digests(sc)
    for name, digest in (header.get("sha256") or {}).items():
        if now.get(name) != digest:
            raise ReplayError(f"{path}: {name} has changed since the recording")
    sim = Simulation(sc)
    if len(header["fleets"]) != len(sim.fleets):
        raise ReplayError(
            f"{path}: {len(header['fleets'])} fleets, the scenario has {len(sim.fleets)}"
        )
    return sim


def restore(path, header, sim):
    """Put ``sim`` in the state the recording started from (after its loop is made: the
    loop's arbiter writes the scenario's initial controls)."""
    sim.dt_s = float(header["dt_s"])
    sim.steps = int(header["steps"])
    for name, a in zip(sim.env._fields, sim.env, strict=True):
        a[...] = _dec(header["env"][name], a.shape, f"{path}: env {name}")
    for j, (f, saved) in enumerate(zip(sim.fleets, header["fleets"], strict=True)):
        f.x[...] = _dec(saved["x"], f.x.shape, f"{path}: fleet {j} x")
        f.u[...] = _dec(saved["u"], f.u.shape, f"{path}: fleet {j} u")
        f.dx_prev[...] = _dec(saved["dx"], f.dx_prev.shape, f"{path}: fleet {j} dx")


class _Player:
    """A loop input that makes the recorded step calls, then stops the loop."""

    def __init__(self, path, records, loop, sim):
        self.path, self.records, self.loop, self.sim = path, records, loop, sim

    def poll(self, sim):
        loop = self.loop
        for n, rec in enumerate(self.records, 2):
            where = f"{self.path}:{n}"
            if rec.get("reset"):
                loop.reset()
                loop.process_commands()
                continue
            if "at" in rec:
                sim.steps = int(rec["at"])
            if "dt_s" in rec:
                sim.dt_s = loop.dt_s = float(rec["dt_s"])
            for name, text in (rec.get("env") or {}).items():
                a = getattr(sim.env, name)
                a[...] = _dec(text, a.shape, f"{where}: env {name}")
            for key, attr in (("u", "u"), ("x", "x"), ("dx", "dx_prev")):
                for j, text in (rec.get(key) or {}).items():
                    a = getattr(sim.fleets[int(j)], attr)
                    a[...] = _dec(text, a.shape, f"{where}: fleet {j} {key}")
            n_steps = int(rec.get("n", 0))
            if n_steps > 0:
                loop._physics(n_steps)
        self.records = []
        loop.stop()


def replay(path, log_path=None, log_rate_hz=None):
    """Make a recording's step calls again; with ``log_path`` write its CSV log (at the
    recording's log period, or ``log_rate_hz``). Returns the simulation at the end."""
    from sitl.runtime.log import CsvLog
    from sitl.runtime.loop import Loop

    header, records = read(path)
    sim = build(path, header)
    for n, rec in enumerate(records, 2):  # every line checked before anything flies
        for name, text in rec.get("env", {}).items():
            if name not in sim.env._fields:
                raise ReplayError(f"{path}:{n}: env {name!r}: not a part of the environment")
            _dec(text, getattr(sim.env, name).shape, f"{path}:{n}: env {name}")
        for key, attr in (("u", "u"), ("x", "x"), ("dx", "dx_prev")):
            for j, text in rec.get(key, {}).items():
                if int(j) >= len(sim.fleets):
                    raise ReplayError(
                        f"{path}:{n}: {key}: fleet {j}: the scenario has {len(sim.fleets)}"
                    )
                shape = getattr(sim.fleets[int(j)], attr).shape
                _dec(text, shape, f"{path}:{n}: fleet {j} {key}")
    loop = Loop(sim, lockstep=True, speedup=math.inf)
    restore(path, header, sim)
    loop.dt_s = sim.dt_s
    log = None
    if log_path is not None:
        every = header.get("every_steps") or 1
        if log_rate_hz is not None:
            every = max(1, round(1.0 / (log_rate_hz * sim.dt_s)))
        log = CsvLog(log_path, sim, every_steps=every)
        loop.outputs.append(log)
    loop.inputs.append(_Player(path, records, loop, sim))
    try:
        loop.run()
    finally:
        if log is not None:
            log.close()
    return sim
