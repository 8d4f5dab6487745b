"""The real-time main loop (seed 5.1) and the arbitration of control sources.

A frame is, in this order (seed fig. 1): output the current state, input the controls,
advance the physics by ``n`` fixed steps of ``dt``, then pause until the frame's deadline.

Timing
------
- The physics step ``dt`` is the scenario's and never changes. A frame is an integer
  number ``n`` of steps; its wall-clock length is ``n * dt / speedup``.
- ``n`` starts at ``n_min = max(1, round(speedup / (rate_hz * dt)))``, the frame closest
  to the output rate (50 Hz by default), and adapts to the load as the seed describes:
  the loop measures the time spent in outputs and inputs (``A``, per frame, the median of
  the last ``A_WINDOW`` frames, so a single stall does not count) and in the physics
  (``B``, per step) and needs ``A + n B <= UTILISATION * n dt / speedup``. When frames
  need more steps, ``n`` grows at once; when fewer would do, ``n`` shrinks (never below
  ``n_min``) after ``shrink_after`` consecutive frames that agree. The
  largest frame lasts ``max_frame_wall_s`` of wall time.
- Deadlines are absolute: the state at step ``s`` is due at
  ``wall0 + (s - s0) * dt / speedup``. The loop sleeps until the deadline of the state
  it has just computed; it never slides the schedule to hide a late frame. A frame that
  ends after its deadline is an *overrun*. A frame that starts more than one frame
  period late skips its outputs (counted in ``outputs_dropped``) and does not sleep, so
  the physics catches up by running frames back to back; outputs never slow it down.
- Only when the loop is more than ``max_lag_s`` behind (the process was suspended, or
  the physics alone cannot keep up with ``speedup``) is the schedule moved forward;
  each such *slip* is counted, its length added to ``slip_s`` and reported.
- ``speedup = inf`` runs as fast as possible: no pause, and ``n`` adapts so that a frame
  (and so each output) takes about ``1 / rate_hz`` of wall time.

Outputs and inputs
------------------
``outputs`` are objects with ``on_frame(sim, t_s)``, called at the start of each frame
(telemetry, view, progress). An output with an integer attribute ``every_steps`` is
*sampled*: it is called exactly when ``sim.steps`` is a multiple of it (at the start,
then within frames, whatever ``n``), never dropped; for cheap recorders such as the
CSV log, whose rows are then the same at any speed. ``inputs`` are objects with
``poll(sim)``, called after the outputs; they submit controls to the
:class:`ControlArbiter`, which writes the winning source's controls into the fleets.
Optional hook methods: ``on_reset(sim)``, ``on_finish(sim)``. An exception in a hook is
caught and counted in ``hook_errors``; the loop goes on. The first one of a hook is
reported (an error event, and its traceback on stderr); while the hook keeps failing it
is reported again every :data:`HOOK_REPORT_S` of wall time with its count, and once
when it has worked that long since its last error. ``stats()["failing_hooks"]`` names
the hooks failing (those that have not worked that long since).

Commands
--------
:meth:`Loop.pause`, :meth:`Loop.resume`, :meth:`Loop.step`, :meth:`Loop.reset`,
:meth:`Loop.set_speedup` may be called from any thread: they are queued and carried out
by the loop's thread at the start of its next frame; each returns a ``threading.Event``
set when done. :meth:`Loop.stop` only sets a flag (a signal handler may call it).
While paused the loop keeps calling the outputs and inputs at ``rate_hz`` (ground
stations still see heartbeats and can resume); on resume the schedule restarts from
the current state.

Lockstep
--------
With ``lockstep=True`` the loop never advances time on its own: an external party (an
autopilot bridge) calls :meth:`Loop.advance`, from any thread, which applies the
arbitrated controls, runs ``n_steps`` physics steps (sampled outputs included) and calls
the outputs when ``1 / rate_hz`` of wall time has passed since they last ran.
Meanwhile :meth:`Loop.run` keeps polling the inputs (1 ms apart) and calling the outputs
at ``rate_hz``. While paused, ``advance`` returns 0 without stepping.

Control arbitration
-------------------
Sources, highest priority first (``PRIORITIES``): ``autopilot`` (an autopilot in the
loop), ``mavlink`` (ground stations: MANUAL_CONTROL, RC_CHANNELS_OVERRIDE), ``zenoh``
(remote clients), ``script`` (scripted inputs). Each source keeps its own controls per
vehicle, starting from the controls applied when it first submits, so a source that
sends only some controls leaves the others as they were. Every value goes through
:func:`sitl.physics.controls.sanitize` (clamped or rejected, and counted per source). A source
is live while its last submission is younger than its timeout (``DEFAULT_TIMEOUT_S``,
1 s; ``None``: never times out). Each frame the highest-priority live source wins.
When the active source is lost and no other source is live, the vehicle goes to the
**safe setting**: stick and pedals neutral (pitch, roll, yaw = 0; trims kept), throttle
and every other control held at their last value (an airplane in flight then glides on
its trim at the power it had, rather than diving or stalling). Every change of source
and every loss is reported (the loop's ``events``: a log line and a MAVLink STATUSTEXT)
and counted. The initial controls (the scenario's, else
``sitl.physics.controls.DEFAULTS``, with the arbiter's ``initial`` values, from ``sitl
run --control``, over them) are applied at start and on reset.
"""

import collections
import math
import queue
import statistics
import sys
import threading
import time
import traceback

import numpy as np

from sitl.physics import controls
from sitl.physics import state as S
from sitl.runtime.failures import Failures
from sitl.runtime.params import SimParams

# --------------------------------------------------------------------- arbitration
SOURCE_AUTOPILOT = "autopilot"
SOURCE_MAVLINK = "mavlink"
SOURCE_ZENOH = "zenoh"
SOURCE_SCRIPT = "script"
PRIORITIES = {SOURCE_AUTOPILOT: 40, SOURCE_MAVLINK: 30, SOURCE_ZENOH: 20, SOURCE_SCRIPT: 10}
_BY_PRIORITY = tuple(sorted(PRIORITIES, key=PRIORITIES.get, reverse=True))
"""Control sources and their priorities: the highest live source wins."""
DEFAULT_TIMEOUT_S = 1.0
"""A source that has not submitted for this long (wall time) is lost."""
SAFE_NEUTRAL = (controls.U_PITCH, controls.U_ROLL, controls.U_YAW)
"""Controls set to 0 on the loss of the active source; all others are held."""

# Severities of reported events: those of MAVLink's MAV_SEVERITY.
SEV_ERROR = 3
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6


def parse_control(text):
    """``NAME=VALUE`` (a control of ``sitl.physics.controls.NAMES``) -> (name, float)."""
    name, sep, value = text.partition("=")
    name = name.strip()
    if not sep or name not in controls.NAMES:
        known = ", ".join(controls.NAMES)
        raise ValueError(f"expected NAME=VALUE with NAME one of {known}, got {text!r}")
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"control {name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"control {name} must be finite, got {value!r}")
    lo, hi = controls.RANGES[controls.NAMES[name]]
    if not lo <= v <= hi:
        raise ValueError(f"control {name} = {v:g}: must lie in {lo:g}..{hi:g}")
    return name, v


class ControlArbiter:
    """Chooses, per vehicle and per frame, which source's controls fly the airplane.

    Vehicles are indexed ``k = 0..N-1`` in the order of ``sim.vehicles()`` (their ids).
    :meth:`submit` may be called from any thread; :meth:`apply` is called by the loop
    before the physics of each frame.
    """

    def __init__(self, sim, initial=None, timeout_s=DEFAULT_TIMEOUT_S, clock=time.monotonic):
        self.sim = sim
        self.vehicles = sim.vehicles()
        self.initial = dict(initial or {})
        self.timeout_s = timeout_s
        self.timeouts = {SOURCE_SCRIPT: None}
        """Per-source timeout overrides, s (None: never times out)."""
        self.clock = clock
        self.report = lambda text, severity=SEV_INFO, vehicle=None: None
        self.counters = {name: controls.Counters() for name in PRIORITIES}
        self.initial_counters = controls.Counters()
        self.changes = 0
        self.losses = 0
        self._lock = threading.Lock()
        self._rows = {}
        self._seen = {}
        self.active = [None] * len(self.vehicles)
        self.failures = Failures(sim)
        """The failures injected (``sitl.runtime.failures``), forced after each choice."""
        self.reset()

    def timeout(self, source):
        return self.timeouts.get(source, self.timeout_s)

    def reset(self):
        """Forget every source and apply the initial controls to every vehicle."""
        with self._lock:
            self._rows.clear()
            self._seen.clear()
            self.active = [None] * len(self.vehicles)
            self.failures.reset()
            for _, fleet, i in self.vehicles:
                u0 = getattr(fleet, "u0", None)  # the scenario's initial controls
                fleet.u[i] = controls.DEFAULTS if u0 is None else u0[i]
                controls.sanitize(fleet.u[i], self.initial, self.initial_counters)

    def submit(self, source, k, values):
        """Controls ``values`` ({name or U_* index: number}) from ``source`` for vehicle k."""
        if source not in PRIORITIES:
            raise KeyError(f"unknown control source {source!r}; known: {', '.join(PRIORITIES)}")
        with self._lock:
            row = self._rows.get((source, k))
            if row is None:
                _, fleet, i = self.vehicles[k]
                row = fleet.u[i].copy()
                self._rows[(source, k)] = row
            controls.sanitize(row, values, self.counters[source])
            self._seen[(source, k)] = self.clock()

    def forget(self, source, k):
        """Drop what ``source`` last submitted for vehicle k, as if it had timed out."""
        with self._lock:
            self._rows.pop((source, k), None)
            self._seen.pop((source, k), None)

    def row(self, source, k):
        """The controls row (NU,) ``source`` submitted for vehicle k, to be written in
        place by a compiled frame before :meth:`renew`; None when it has none."""
        with self._lock:
            return self._rows.get((source, k))

    def renew(self, source, k):
        """Renew ``source``'s submission for vehicle k now (a compiled frame wrote its
        row, :meth:`row`, in place); nothing when it has none."""
        with self._lock:
            if (source, k) in self._rows:
                self._seen[(source, k)] = self.clock()

    def live(self, source, k):
        """A copy of the controls (NU) ``source`` last submitted for vehicle k, or None
        when it has submitted none since it last timed out (or the last reset)."""
        with self._lock:
            row = self._rows.get((source, k))
            return None if row is None else row.copy()

    def apply(self):
        """Write the winning source's controls into the fleets, then the failed controls
        (:meth:`sitl.runtime.failures.Failures.enforce`); report changes."""
        events = []
        with self._lock:
            now = self.clock()
            for (source, k), t in list(self._seen.items()):
                limit = self.timeout(source)
                if limit is not None and now - t > limit:
                    del self._seen[(source, k)]
                    del self._rows[(source, k)]
            for k, (name, fleet, i) in enumerate(self.vehicles):
                best = None
                for source in _BY_PRIORITY:
                    if (source, k) in self._seen:
                        best = source
                        break
                prev = self.active[k]
                if best is not None:
                    fleet.u[i] = self._rows[(best, k)]
                    if best != prev:
                        self.changes += 1
                        was = f" (was {prev})" if prev else ""
                        events.append((f"{name}: controls from {best}{was}", SEV_NOTICE, k))
                elif prev is not None:
                    for j in SAFE_NEUTRAL:
                        fleet.u[i, j] = 0.0
                    self.losses += 1
                    thr = fleet.u[i, controls.U_THROTTLE]
                    events.append(
                        (
                            f"{name}: {prev} controls lost: stick and pedals neutral, "
                            f"throttle held at {thr:.2f}",
                            SEV_WARNING,
                            k,
                        )
                    )
                self.active[k] = best
            self.failures.enforce()
        for text, severity, k in events:
            self.report(text, severity, k)

    def stats(self):
        def counts(c):
            return {"clamped": dict(c.clamped), "rejected": dict(c.rejected)}

        return {
            "active": list(self.active),
            "changes": self.changes,
            "losses": self.losses,
            "sanitize": {s: counts(c) for s, c in self.counters.items() if c.total()},
        }


# ---------------------------------------------------------------------------- loop
UTILISATION = 0.7
"""Fraction of a frame's wall time the loop plans to be busy."""
EWMA = 0.2
"""Weight of the newest sample in the running average of the physics time per step."""
A_WINDOW = 9
"""Frames over which the median output time is taken: one slow frame (a stall) does not
change the steps per frame, a sustained load does within a few frames."""
FRAME_ERRORS = 10000
"""Real-time frames whose start error (wall start minus schedule) the statistics keep."""
HOOK_REPORT_S = 10.0
"""A hook that keeps failing is reported again this often (wall time); one that has
worked this long since its last error works again."""


class _HookFailure:
    """A hook method failing: its errors, the last one's text, and when (wall) the first
    and the last came and it was last reported."""

    def __init__(self, now):
        self.errors = 0
        self.last = ""
        self.since = self.reported_at = self.last_at = now


FRAMES_PER_SLICE = 1 << 20
"""Most compiled frames one :meth:`Loop.advance_compiled` takes (the bridges bound
theirs by wall time)."""


class LockstepWait:
    """The waits of a lockstep bridge for its autopilot(s), in wall time (s).

    A wait starts at the last step; once it has lasted ``report_after_s`` it is reported
    (``describe()``, a warning) and counted, and when the next step comes its end is
    reported; ``total_s`` sums the reported waits."""

    def __init__(self, report, clock, report_after_s):
        self.report, self.clock, self.report_after_s = report, clock, report_after_s
        self.total_s = 0.0
        self.count = 0
        self._since = None
        self._reported = False
        self._last_step = clock()

    def stepped(self, now):
        """A step was made at ``now``: a reported wait ends."""
        if self._since is not None and self._reported:
            waited = now - self._since
            self.total_s += waited
            self.report(f"lockstep resumed after {waited:.1f} s", SEV_INFO)
        self._since = None
        self._reported = False
        self._last_step = now

    def stalled(self, now, describe):
        """No step can be made at ``now``."""
        if self._since is None:
            self._since = self._last_step
        if not self._reported and now - self._since >= self.report_after_s:
            self._reported = True
            self.count += 1
            self.report(describe(), SEV_WARNING)

    def stats(self):
        """``waits`` (how many were reported) and ``wait_s`` (their total so far, the one
        going on included)."""
        going_on = 0.0
        if self._since is not None and self._reported:
            going_on = self.clock() - self._since
        return {"waits": self.count, "wait_s": self.total_s + going_on}


class Loop:
    """Runs a :class:`sitl.runtime.sim.Simulation` in real time (or K times it, or in lockstep).

    ``clock`` (monotonic seconds) and ``sleep`` are injectable so that tests can drive
    the loop with a simulated clock.
    """

    def __init__(
        self,
        sim,
        *,
        rate_hz=50.0,
        speedup=1.0,
        arbiter=None,
        outputs=(),
        inputs=(),
        lockstep=False,
        clock=time.monotonic,
        sleep=time.sleep,
        max_lag_s=5.0,
        max_frame_wall_s=0.25,
        shrink_after=25,
    ):
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.sim = sim
        self.dt_s = sim.dt_s
        self.rate_hz = float(rate_hz)
        self.clock = clock
        self.sleep = sleep
        self.max_lag_s = max_lag_s
        self.max_frame_wall_s = max_frame_wall_s
        self.shrink_after = shrink_after
        self.lockstep = lockstep
        self.arbiter = arbiter if arbiter is not None else ControlArbiter(sim, clock=clock)
        self.arbiter.report = self.report
        self.params = SimParams(sim, self)
        """The simulator's parameters (``sitl.runtime.params``), served by MAVLink and Zenoh."""
        self.outputs = list(outputs)
        self.inputs = list(inputs)
        self.events = []
        """Callables ``(text, severity, vehicle)`` told of every reported event."""
        self.paused = False
        self.status = 0
        self._reported_status = 0
        self._commands = queue.Queue()
        self.lock = threading.RLock()
        """Held while the physics steps and commands run; a bridge that changes a
        vehicle's state from its own thread holds it too."""
        self._stop = False
        self._stopped = threading.Event()
        self._failing = {}  # "Type.method" -> _HookFailure, while it fails
        self._last_output_wall = -math.inf
        self._a_s = 0.0  # median of the recent outputs + inputs times per frame, s
        self._a_recent = collections.deque(maxlen=A_WINDOW)
        self._b_s = 0.0  # EWMA of physics per step, s
        self._shrink_votes = 0
        self._paused_at = None
        self.counters = dict.fromkeys(
            (
                "frames",
                "overruns",
                "outputs_dropped",
                "grows",
                "shrinks",
                "slips",
                "hook_errors",
                "resets",
                "idle_frames",
                "lockstep_advances",
            ),
            0,
        )
        self.slip_s = 0.0
        self.paused_s = 0.0
        self.max_late_s = 0.0
        self._errors = collections.deque(maxlen=FRAME_ERRORS)
        self.n_max_seen = 0
        self._set_speedup(speedup)
        self._rebase()
        self.arbiter.apply()

    # ----------------------------------------------------------------- configuration
    def _set_speedup(self, speedup):
        speedup = float(speedup)
        if not speedup > 0.0:
            raise ValueError(f"speedup must be > 0 (or inf), got {speedup}")
        self.speedup = speedup
        if math.isinf(speedup):
            self.n_min = 1
            self.n_max = 1_000_000
        else:
            self.n_min = max(1, round(speedup / (self.rate_hz * self.dt_s)))
            self.n_max = max(self.n_min, math.floor(self.max_frame_wall_s * speedup / self.dt_s))
        self.n_steps = self.n_min
        self.n_max_seen = max(self.n_max_seen, self.n_steps)
        self._shrink_votes = 0

    def _rebase(self):
        """Restart the schedule: the current state is due now."""
        self._wall0 = self.clock()
        self._steps0 = self.sim.steps

    def deadline(self, steps=None):
        """Wall time (the loop's clock) at which the state at ``steps`` is due."""
        steps = self.sim.steps if steps is None else steps
        if math.isinf(self.speedup):
            return self.clock()
        return self._wall0 + (steps - self._steps0) * self.dt_s / self.speedup

    def lag_s(self):
        """How far the simulation is behind its schedule now, s of wall time."""
        return self.clock() - self.deadline()

    def load(self):
        """Planned fraction of the frame's wall time spent working (0 at max speed)."""
        if math.isinf(self.speedup):
            return 1.0
        busy = self._a_s + self.n_steps * self._b_s
        return busy / (self.n_steps * self.dt_s / self.speedup)

    # -------------------------------------------------------------------- commands
    def _command(self, name, *args):
        done = threading.Event()
        self._commands.put((name, args, done))
        return done

    def pause(self):
        return self._command("pause")

    def resume(self):
        return self._command("resume")

    def step(self, n_steps=1):
        """Single step (while paused): n_steps physics steps, then the outputs."""
        return self._command("step", int(n_steps))

    def reset(self):
        """Back to the initial condition (state, controls, schedule)."""
        return self._command("reset")

    def set_speedup(self, speedup):
        return self._command("speedup", float(speedup))

    def stop(self):
        """Ask :meth:`run` to return (safe from a signal handler: it only sets a flag);
        the Event returned is set when it has."""
        self._stop = True
        return self._stopped

    def process_commands(self):
        """Carry out the queued commands (the loop does this at the start of each frame)."""
        if not self._commands.queue:  # nothing queued (a put racing this is seen next frame)
            return
        with self.lock:
            while True:
                try:
                    name, args, done = self._commands.get_nowait()
                except queue.Empty:
                    return
                try:
                    self._do(name, *args)
                finally:
                    done.set()

    def _do(self, name, *args):
        if name == "pause" and not self.paused:
            self.paused = True
            self._paused_at = self.clock()
            self.report(f"paused at t = {self.sim.t_s:.3f} s", SEV_INFO)
        elif name == "resume" and self.paused:
            self.paused = False
            self.paused_s += self.clock() - self._paused_at
            self._rebase()
            self.report(f"resumed at t = {self.sim.t_s:.3f} s", SEV_INFO)
        elif name == "step":
            self.arbiter.apply()
            self._physics(args[0])
            self._call_outputs(force=True)
            self._rebase()
        elif name == "reset":
            self.sim.reset()
            self.arbiter.reset()
            self.status = 0
            self._reported_status = 0
            self.counters["resets"] += 1
            for hook in self._hooks():
                self._hook(hook, "on_reset", self.sim)
            self._sample(force=True)
            self._rebase()
            self.report("reset to the initial condition", SEV_NOTICE)
        elif name == "speedup":
            self._set_speedup(args[0])
            self._rebase()
            self.report(f"speedup {args[0]:g}", SEV_INFO)

    # ----------------------------------------------------------------------- events
    def report(self, text, severity=SEV_INFO, vehicle=None):
        """Tell every listener in ``events`` (log lines, STATUSTEXT) about an event."""
        for listener in self.events:
            try:
                listener(text, severity, vehicle)
            except Exception:  # a broken listener must not stop the simulation
                self.counters["hook_errors"] += 1
                traceback.print_exc(file=sys.stderr)

    def _hook(self, hook, method, *args):
        fn = getattr(hook, method, None)
        if fn is None:
            return
        try:
            fn(*args)
        except Exception as exc:
            self.counters["hook_errors"] += 1
            self._hook_failed(f"{type(hook).__name__}.{method}", exc)
            return
        if not self._failing:  # the hot path: nothing is failing
            return
        name = f"{type(hook).__name__}.{method}"
        if name in self._failing:
            f = self._failing[name]
            if self.clock() - f.last_at >= HOOK_REPORT_S:
                del self._failing[name]
                self.report(f"{name} works again after {f.errors} error(s)", SEV_NOTICE)

    def _hook_failed(self, name, exc):
        now = self.clock()
        f = self._failing.get(name)
        if f is None:
            f = self._failing[name] = _HookFailure(now)
            print(f"sitl: error in {name}:", file=sys.stderr)
            traceback.print_exc(file=sys.stderr)
            self.report(f"{name} failed: {exc!r}", SEV_ERROR)
        f.errors += 1
        f.last = repr(exc)
        f.last_at = now
        if now - f.reported_at >= HOOK_REPORT_S:
            f.reported_at = now
            self.report(
                f"{name} still failing: {f.errors} errors in {now - f.since:.0f} s; last {f.last}",
                SEV_ERROR,
            )

    def _hooks(self):
        """Every output and input once (an object may be both)."""
        seen, out = set(), []
        for h in self.outputs + self.inputs:
            if id(h) not in seen:
                seen.add(id(h))
                out.append(h)
        return out

    def _sampled(self):
        return [h for h in self.outputs if getattr(h, "every_steps", None)]

    def _sample(self, force=False):
        """Call the sampled outputs whose period divides the step count."""
        for h in self._sampled():
            if force or self.sim.steps % h.every_steps == 0:
                self._hook(h, "on_frame", self.sim, self.sim.t_s)

    def _call_outputs(self, force=False):
        now = self.clock()
        if not force and now - self._last_output_wall < 1.0 / self.rate_hz:
            return False
        self._last_output_wall = now
        for h in self.outputs:
            if not getattr(h, "every_steps", None):
                self._hook(h, "on_frame", self.sim, self.sim.t_s)
        return True

    def _poll_inputs(self):
        for h in self.inputs:
            self._hook(h, "poll", self.sim)
        self.arbiter.apply()

    # ---------------------------------------------------------------------- physics
    def _physics(self, n_steps):
        """Advance n_steps, stopping at every sampled output's steps to call it."""
        sampled = self._sampled()
        remaining = n_steps
        while remaining > 0:
            k = remaining
            for h in sampled:
                k = min(k, h.every_steps - self.sim.steps % h.every_steps)
            self.status |= self.sim.step(k)
            remaining -= k
            for h in sampled:
                if self.sim.steps % h.every_steps == 0:
                    self._hook(h, "on_frame", self.sim, self.sim.t_s)
        self._report_status()

    def _report_status(self):
        new = self.status & ~self._reported_status
        if new:
            self._reported_status |= new
            for text in S.status_text(new):
                self.report(text, SEV_WARNING)
            if new & S.STATUS_AERO_STOP:  # the scenario's aero_domain_policy = "stop"
                self.report("stopping: a vehicle left its aerodynamic model's domain", SEV_WARNING)
                self._stop = True

    def advance(self, n_steps=1):
        """Lockstep: advance n_steps now (any thread); returns the steps done."""
        with self.lock:
            self.process_commands()
            if self.paused or n_steps <= 0:
                return 0
            self.arbiter.apply()
            self._physics(int(n_steps))
            self.counters["lockstep_advances"] += 1
            self._call_outputs()
            return int(n_steps)

    def advance_compiled(self, n_steps, frame, then):
        """Lockstep: advance through ``frame(n_steps, max_frames)``, a bridge's compiled
        frames that step the physics n_steps each with its autopilot's controls (the
        active source's row, :meth:`ControlArbiter.row`) and read the sensors, at most
        ``max_frames`` of them (the frames before the next sampled output), and return
        (frames made, status bits), or None when they decline with nothing done; then,
        with the steps counted, ``then()`` (the bridge sends its reply or does its
        bookkeeping: the autopilot computes meanwhile). Only ordinary frames go this way:
        returns None, with nothing done, when the loop is paused or recording, or the
        next sampled output falls inside the first frame's steps; the caller then takes
        :meth:`advance`. Otherwise returns (frames, status bits)."""
        with self.lock:
            self.process_commands()
            sim = self.sim
            if self.paused or sim.recorder is not None:
                return None
            sampled = self._sampled()
            max_frames = FRAMES_PER_SLICE
            for h in sampled:
                max_frames = min(max_frames, (h.every_steps - sim.steps % h.every_steps) // n_steps)
            if max_frames < 1:
                return None
            done = frame(n_steps, max_frames)
            if done is None:
                return None
            frames, status = done
            sim.stepped(frames * n_steps)
            then()
            self.status |= status
            self._report_status()
            for h in sampled:
                if sim.steps % h.every_steps == 0:
                    self._hook(h, "on_frame", sim, sim.t_s)
            self.counters["lockstep_advances"] += frames
            self._call_outputs()
            return done

    @property
    def reported_status(self):
        """The status bits reported so far (each is reported once, until a reset)."""
        return self._reported_status

    def output_wait_s(self):
        """Wall seconds until the unsampled outputs are due (:meth:`_call_outputs`;
        0 when they are due now): how long a bridge's compiled frames may run on."""
        return max(0.0, self._last_output_wall + 1.0 / self.rate_hz - self.clock())

    # ------------------------------------------------------------------------- run
    def run(self, duration_s=None):
        """Run until :meth:`stop` or until ``duration_s`` more simulated seconds."""
        total = None if duration_s is None else self.sim.steps + round(duration_s / self.dt_s)
        self._stopped.clear()
        with self.lock:
            self._stop = False
            self.sim.step(0)  # loads the compiled kernels before the clock starts
            self.sim.outputs()
            self._sample()
            self._rebase()
        while True:
            self.process_commands()
            if self._stop or (total is not None and self.sim.steps >= total):
                break
            if self.paused or self.lockstep:
                self._idle_frame()
            else:
                self._frame(total)
        for h in self._hooks():
            self._hook(h, "on_finish", self.sim)
        self._stopped.set()
        return self.stats()

    def _idle_frame(self):
        with self.lock:
            self.counters["idle_frames"] += 1
            self._call_outputs()
            self._poll_inputs()
        self.sleep(0.001 if self.lockstep and not self.paused else 1.0 / self.rate_hz)

    def _frame(self, total):
        with self.lock:
            fast = math.isinf(self.speedup)
            start = self.clock()
            lag = 0.0 if fast else start - self.deadline()
            if not fast:
                self._errors.append(lag)
            if lag > self.max_lag_s:
                self.counters["slips"] += 1
                self.slip_s += lag
                self.report(
                    f"{lag:.2f} s behind real time x {self.speedup:g}: schedule moved on",
                    SEV_WARNING,
                )
                self._wall0 += lag
                lag = 0.0
            n = self.n_steps
            behind = lag > n * self.dt_s / self.speedup
            if behind:
                self.counters["outputs_dropped"] += 1
            else:
                for h in self.outputs:
                    if not getattr(h, "every_steps", None):
                        self._hook(h, "on_frame", self.sim, self.sim.t_s)
                self._last_output_wall = start
            self._poll_inputs()
            t1 = self.clock()
            if total is not None:
                n = min(n, total - self.sim.steps)
            self._physics(n)
            t2 = self.clock()
            self.counters["frames"] += 1
            if n > 0:
                self._adapt(t1 - start, (t2 - t1) / n, behind)
        if fast:
            return
        late = self.clock() - self.deadline()
        if late > 0.0:
            if not behind:
                self.counters["overruns"] += 1
            self.max_late_s = max(self.max_late_s, late)
        else:
            self.sleep(-late)

    def _frame_errors(self):
        """{p50, p99, max}: how late (s; negative: early) the last FRAME_ERRORS real-time
        frames started against their schedule; None at full speed (no schedule)."""
        if not self._errors:
            return None
        e = np.sort(np.fromiter(self._errors, float))

        def at(q):
            return float(e[min(len(e) - 1, int(q * len(e)))])

        return {"p50": at(0.50), "p99": at(0.99), "max": float(e[-1]), "frames": len(e)}

    def _adapt(self, a_s, b_s, behind):
        """Choose the steps per frame from the measured output and physics times."""
        self._b_s += EWMA * (b_s - self._b_s)
        if behind:  # outputs skipped: a_s says nothing about them
            return
        self._a_recent.append(a_s)
        self._a_s = statistics.median(self._a_recent)
        if len(self._a_recent) < 3:  # the first frames load code and fill caches
            return
        if math.isinf(self.speedup):
            budget = 1.0 / self.rate_hz - self._a_s
            b = max(self._b_s, 1e-9)
            n = int(min(self.n_max, max(1, budget / b)))
            self.n_steps = n
            self.n_max_seen = max(self.n_max_seen, n)
            return
        per_step = UTILISATION * self.dt_s / self.speedup

        def needed(a):
            room = per_step - self._b_s
            if room <= 0.0:
                return self.n_max
            return min(self.n_max, max(self.n_min, math.ceil(a / room)))

        n = needed(self._a_s)
        if n > self.n_steps:
            self.n_steps = n
            self.counters["grows"] += 1
            self._shrink_votes = 0
        elif n < self.n_steps:
            self._shrink_votes += 1
            if self._shrink_votes >= self.shrink_after:
                self.n_steps = n
                self.counters["shrinks"] += 1
                self._shrink_votes = 0
        else:
            self._shrink_votes = 0
        self.n_max_seen = max(self.n_max_seen, self.n_steps)

    # ----------------------------------------------------------------------- stats
    def stats(self):
        """Counters and figures of the loop (and of the arbiter)."""
        out = dict(self.counters)
        out.update(
            {
                "t_s": self.sim.t_s,
                "steps": self.sim.steps,
                "speedup": self.speedup,
                "n_steps": self.n_steps,
                "n_min": self.n_min,
                "n_max_seen": self.n_max_seen,
                "slip_s": self.slip_s,
                "paused_s": self.paused_s,
                "max_late_s": self.max_late_s,
                "frame_error_s": self._frame_errors(),
                "lag_s": 0.0 if math.isinf(self.speedup) else self.lag_s(),
                "output_s": self._a_s,
                "step_s": self._b_s,
                "status": S.status_text(self.status),
                "finite": finite_state(self.sim),
                "controls": self.arbiter.stats(),
                "failing_hooks": {
                    name: {"errors": f.errors, "last": f.last} for name, f in self._failing.items()
                },
            }
        )
        return out


def finite_state(sim):
    """True when every vehicle's state and controls are finite."""
    return all(np.isfinite(f.x).all() and np.isfinite(f.u).all() for f in sim.fleets)
