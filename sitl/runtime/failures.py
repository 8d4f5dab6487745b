"""Failures injected into a vehicle (the Zenoh bridge's ``cmd/fail`` and ``cmd/clear``
call these): the engine out (magnetos and starter forced off), a control surface stuck
(its stick or pedal and trim pinned at a value), a sensor dead or frozen. They are kept
in ``sim.failures`` (one dict per vehicle k, ``sim.vehicles()`` order: ``{"engine": True,
"surface": {name: {control index: value}}, "sensor": {name: "dead" | "frozen"}}``);
every bridge that carries a sensor honours its failure, and the control arbiter forces
the failed controls after choosing the source (:meth:`Failures.enforce`), whatever the
source. The values the sources asked for come back when the failure is cleared."""

import math

from sitl.physics import controls as C

FAILURES = ("engine", "surface", "sensor")
SURFACES = {
    "elevator": (C.U_PITCH, C.U_PITCH_TRIM),
    "aileron": (C.U_ROLL, C.U_ROLL_TRIM),
    "rudder": (C.U_YAW, C.U_YAW_TRIM),
    "flaps": (C.U_FLAPS,),
}
"""A surface -> the controls pinned when it is stuck: the first one takes the value."""
SENSORS = ("imu", "mag", "baro", "airspeed", "rangefinder", "gps")
SENSOR_MODES = ("dead", "frozen")


class FailureError(ValueError):
    """A failure request refused; ``reason`` is malformed, bad_value or out_of_range."""

    def __init__(self, reason, message):
        super().__init__(message)
        self.reason = reason


class Failures:
    """The failures of every vehicle of ``sim`` (kept in ``sim.failures``)."""

    def __init__(self, sim):
        self.sim = sim
        self.vehicles = sim.vehicles()
        self._asked = {}  # k -> {control index: value a source asked for, while forced}

    def inject(self, k, kind, args):
        """Fail vehicle k: ``kind`` one of FAILURES, ``args`` its options (surface:
        ``surface``, ``value`` (default: where it is now); sensor: ``sensor``, ``mode``).
        Returns a sentence saying what failed; raises FailureError."""
        f = self.sim.failures[k]
        if kind == "engine":
            _only(args, (), "fail engine")
            f["engine"] = True
            return "engine out (magnetos off)"
        if kind == "surface":
            _only(args, ("surface", "value"), "fail surface")
            surface = args.get("surface")
            surface = "aileron" if surface == "ailerons" else surface
            if surface not in SURFACES:
                raise FailureError(
                    "malformed", f"fail surface {surface!r}: expected one of {', '.join(SURFACES)}"
                )
            idx = SURFACES[surface]
            value = args.get("value")
            _, fleet, i = self.vehicles[k]
            if value is None:
                pinned = {j: float(fleet.u[i, j]) for j in idx}
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise FailureError("bad_value", f"fail surface value = {value!r}: not a number")
                lo, hi = C.RANGES[idx[0]]
                if not (math.isfinite(value) and lo <= value <= hi):
                    raise FailureError(
                        "out_of_range", f"fail surface value = {value!r}: outside {lo:g}..{hi:g}"
                    )
                pinned = {j: 0.0 for j in idx[1:]}
                pinned[idx[0]] = float(value)
            f.setdefault("surface", {})[surface] = pinned
            return f"{surface} stuck at {pinned[idx[0]]:+.3f}"
        if kind == "sensor":
            _only(args, ("sensor", "mode"), "fail sensor")
            sensor, mode = args.get("sensor"), args.get("mode", "dead")
            if sensor not in SENSORS:
                raise FailureError(
                    "malformed", f"fail sensor {sensor!r}: expected one of {', '.join(SENSORS)}"
                )
            if mode not in SENSOR_MODES:
                raise FailureError(
                    "malformed",
                    f"fail sensor mode {mode!r}: expected one of {', '.join(SENSOR_MODES)}",
                )
            f.setdefault("sensor", {})[sensor] = mode
            return f"sensor {sensor} {mode}"
        if kind is None:
            raise FailureError("malformed", f"fail: give failure = one of {', '.join(FAILURES)}")
        raise FailureError(
            "malformed",
            f"failure {kind!r} is not supported by the simulator (supported: "
            f"{', '.join(FAILURES)})",
        )

    def clear(self, k, what="all"):
        """Clear vehicle k's failures (``what``: all or one of FAILURES) and give the
        controls they forced back to what the sources asked for."""
        if what not in ("all", *FAILURES):
            raise FailureError(
                "malformed", f"clear failure {what!r}: expected all or one of {', '.join(FAILURES)}"
            )
        before = self.forced(k)
        if what == "all":
            self.sim.failures[k].clear()
        else:
            self.sim.failures[k].pop(what, None)
        now = self.forced(k)
        _, fleet, i = self.vehicles[k]
        asked = self._asked.get(k, {})
        for j in before:
            if j not in now and j in asked:
                fleet.u[i, j] = asked.pop(j)

    def describe(self, k):
        """Vehicle k's failures, one phrase each."""
        f = self.sim.failures[k]
        out = ["engine out"] if f.get("engine") else []
        for surface, pinned in f.get("surface", {}).items():
            out.append(f"{surface} stuck at {pinned[SURFACES[surface][0]]:+.3f}")
        for sensor, mode in f.get("sensor", {}).items():
            out.append(f"sensor {sensor} {mode}")
        return out

    def forced(self, k):
        """{control index: value} the failures of vehicle k force."""
        f = self.sim.failures[k]
        out = {}
        if f.get("engine"):
            out[C.U_MAGNETOS] = 0.0
            out[C.U_STARTER] = 0.0
        for pinned in f.get("surface", {}).values():
            out.update(pinned)
        return out

    def enforce(self):
        """After the arbiter: force the failed controls, remembering the values the
        sources asked for."""
        for k, f in enumerate(self.sim.failures):
            if not f:
                continue
            _, fleet, i = self.vehicles[k]
            asked = self._asked.setdefault(k, {})
            for j, v in self.forced(k).items():
                if fleet.u[i, j] != v or j not in asked:
                    asked[j] = float(fleet.u[i, j])
                fleet.u[i, j] = v

    def reset(self):
        """Clear every failure (a simulation reset)."""
        for f in self.sim.failures:
            f.clear()
        self._asked.clear()


def _only(args, allowed, what):
    extra = sorted(set(args) - set(allowed))
    if extra:
        takes = f" (takes {', '.join(allowed)})" if allowed else " (takes none)"
        raise FailureError("malformed", f"{what}: unknown argument(s) {', '.join(extra)}{takes}")
