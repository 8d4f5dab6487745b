"""Flight-test manoeuvres for aerodynamic model identification: doublets and 3-2-1-1
inputs on the elevator, aileron, rudder or throttle, added to the trim controls.

A manoeuvre is a piecewise-constant input in pilot units (``sitl.physics.controls``: pitch +1 =
stick back, roll +1 = right wing down, yaw +1 = right pedal, throttle 0..1) as a
function of time: pulses of ``pulse_s`` seconds times the pattern's multiples, with
alternating signs, starting at ``start_s`` (s of simulated time):

    doublet:  +A for 1 dt, -A for 1 dt                       (2 dt in all)
    3211:     +A for 3 dt, -A for 2 dt, +A for 1 dt, -A for 1 dt  (7 dt in all)

The 3-2-1-1 spreads its power over a band of frequencies about 1 / (2 dt) .. 1 / (6 dt) Hz
(Morelli & Klein, *Aircraft System Identification*, ch. 9): dt about 1.6 / omega_n of the
mode to be excited (short period: elevator; Dutch roll: rudder; roll: aileron).

Three ways to use it:

- ``sitl run --start air --manoeuvre 3211-elevator --log id.csv --log-rate 50`` (or
  ``doublet-rudder,amplitude=0.15,pulse_s=0.5,start_s=3``; repeat ``--manoeuvre`` for
  several, which without ``start_s`` run one after the other with ``GAP_S`` between):
  :class:`ManoeuvreInput` submits the trim controls plus the manoeuvre through the
  loop's control arbiter as the ``script`` source (lowest priority: a ground station or
  an autopilot that takes over wins).
- :func:`jsbsim_flight`: the same inputs flown by JSBSim (in-process; its own trim),
  recorded to the CSV format that ``sitl fit`` reads (``sitl.tools.fit``).
  ``python -m sitl.tools.manoeuvre jsbsim --out flight.csv --manoeuvre 3211-elevator`` on the
  command line.
- :meth:`Manoeuvre.value` for any other driver.
"""

import argparse
import csv
import math
import sys
from dataclasses import dataclass

from sitl.physics import controls
from sitl.physics.units import (
    FT_M,
    G0_MPS2,
    IN_M,
    LBF_N,
    PSF_PA,
    SLUG_KG,
    SLUGFT2_KGM2,
    SLUGFT3_KGPM3,
)

PATTERNS = {
    "doublet": ((1, 1.0), (1, -1.0)),
    "3211": ((3, 1.0), (2, -1.0), (1, 1.0), (1, -1.0)),
}
"""Pulses of each kind: (multiple of pulse_s, sign)."""

AXES = {
    "elevator": controls.U_PITCH,
    "aileron": controls.U_ROLL,
    "rudder": controls.U_YAW,
    "throttle": controls.U_THROTTLE,
}
"""The control each axis moves (``sitl.physics.controls`` index)."""

DEFAULTS = {
    "elevator": (0.1, 0.3),
    "aileron": (0.2, 0.5),
    "rudder": (0.2, 0.5),
    "throttle": (0.2, 2.0),
}
"""(amplitude in pilot units, pulse_s in s) by axis: for a light airplane such as the
C172 (short period about 5 rad/s, Dutch roll about 3 rad/s)."""

START_S = 2.0
"""Start of the first manoeuvre when none is given, s."""
GAP_S = 6.0
"""Time left between manoeuvres chained without start_s, s (for the motion to settle)."""


@dataclass(frozen=True)
class Manoeuvre:
    """One doublet or 3-2-1-1 on one axis: amplitude in pilot units, times in s."""

    kind: str
    axis: str
    amplitude: float
    pulse_s: float
    start_s: float

    @property
    def duration_s(self):
        return self.pulse_s * sum(n for n, _ in PATTERNS[self.kind])

    @property
    def end_s(self):
        return self.start_s + self.duration_s

    def value(self, t_s):
        """The input at time t_s (s): +-amplitude inside the pulses, 0 outside."""
        s = t_s - self.start_s
        if s < 0.0:
            return 0.0
        for n, sign in PATTERNS[self.kind]:
            if s < n * self.pulse_s:
                return sign * self.amplitude
            s -= n * self.pulse_s
        return 0.0

    def spec(self):
        return (
            f"{self.kind}-{self.axis},amplitude={self.amplitude:g},pulse_s={self.pulse_s:g},"
            f"start_s={self.start_s:g}"
        )


def parse(text, start_s=None):
    """``KIND-AXIS[,amplitude=A][,pulse_s=DT][,start_s=T0]`` -> :class:`Manoeuvre`.

    KIND is doublet or 3211, AXIS elevator, aileron, rudder or throttle; the defaults
    are ``DEFAULTS`` and ``start_s`` (``START_S`` when None). Raises ValueError naming
    the part that is wrong."""
    head, *options = [p.strip() for p in text.split(",")]
    kind, sep, axis = head.partition("-")
    if not sep or kind not in PATTERNS or axis not in AXES:
        raise ValueError(
            f"manoeuvre {text!r}: expected KIND-AXIS with KIND one of {', '.join(PATTERNS)} "
            f"and AXIS one of {', '.join(AXES)} (e.g. 3211-elevator)"
        )
    amplitude, pulse_s = DEFAULTS[axis]
    values = {"amplitude": amplitude, "pulse_s": pulse_s, "start_s": start_s}
    for opt in options:
        key, eq, value = opt.partition("=")
        if not eq or key not in values:
            raise ValueError(
                f"manoeuvre {text!r}: option {opt!r}: expected amplitude=, pulse_s= or start_s="
            )
        try:
            values[key] = float(value)
        except ValueError:
            raise ValueError(f"manoeuvre {text!r}: {key} = {value!r} is not a number") from None
        if not math.isfinite(values[key]):
            raise ValueError(f"manoeuvre {text!r}: {key} = {value!r} must be finite")
    if not values["pulse_s"] > 0.0:
        raise ValueError(f"manoeuvre {text!r}: pulse_s = {values['pulse_s']:g} must be > 0")
    if not 0.0 < abs(values["amplitude"]) <= 1.0:
        raise ValueError(
            f"manoeuvre {text!r}: amplitude = {values['amplitude']:g} must be in (0, 1] "
            "(pilot units) in magnitude"
        )
    start = START_S if values["start_s"] is None else values["start_s"]
    if start < 0.0:
        raise ValueError(f"manoeuvre {text!r}: start_s = {start:g} must be >= 0")
    return Manoeuvre(kind, axis, values["amplitude"], values["pulse_s"], start)


def schedule(specs):
    """Parse several specs; those without start_s follow the previous one after GAP_S."""
    out = []
    t_next = START_S
    for text in specs:
        given = "start_s=" in text
        m = parse(text, None if given else t_next)
        out.append(m)
        t_next = max(t_next, m.end_s + GAP_S)
    return out


def deltas(manoeuvres, t_s):
    """{axis: summed input at t_s} over the manoeuvres (pilot units)."""
    d = {}
    for m in manoeuvres:
        d[m.axis] = d.get(m.axis, 0.0) + m.value(t_s)
    return d


def end_s(manoeuvres):
    """When the last manoeuvre ends, s (0 without any)."""
    return max((m.end_s for m in manoeuvres), default=0.0)


# ------------------------------------------------------------------------- sitl run
class ManoeuvreInput:
    """Loop output (sampled every ``every_steps`` physics steps) that flies the
    manoeuvres on every vehicle: the controls each vehicle had at t = 0 (the trim, with
    ``--start air``) plus the manoeuvre inputs, submitted to the arbiter as the
    ``script`` source and applied at once, so pulse edges fall on the step that the
    sample period allows (one step by default), at any speedup."""

    def __init__(self, loop, manoeuvres, every_steps=1):
        from sitl.runtime.loop import SOURCE_SCRIPT

        self.loop = loop
        self.arbiter = loop.arbiter
        self.source = SOURCE_SCRIPT
        self.manoeuvres = list(manoeuvres)
        self.every_steps = max(1, int(every_steps))
        self.base = None

    def _capture(self):
        self.base = [fleet.u[i].copy() for _, fleet, i in self.arbiter.vehicles]

    def on_frame(self, sim, _t_s):
        if self.base is None:
            self._capture()
        d = deltas(self.manoeuvres, sim.t_s)
        for k, row in enumerate(self.base):
            values = {AXES[axis]: row[AXES[axis]] + v for axis, v in d.items()}
            self.arbiter.submit(self.source, k, values)
        self.arbiter.apply()

    def on_reset(self, _sim):
        self.base = None


def add_arguments(run_parser):
    """``sitl run --manoeuvre SPEC`` (repeatable)."""

    def spec(text):
        try:
            parse(text, 0.0)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return text

    run_parser.add_argument(
        "--manoeuvre",
        action="append",
        type=spec,
        metavar="KIND-AXIS[,amplitude=A,pulse_s=DT,start_s=T0]",
        help="fly a flight-test input on top of the start controls: KIND doublet or 3211, "
        "AXIS elevator, aileron, rudder or throttle (e.g. 3211-elevator); repeatable, "
        "chained in time unless start_s is given (sitl/tools/manoeuvre.py)",
    )


def attach(args, loop, sim):
    """Add a :class:`ManoeuvreInput` to the loop for ``args.manoeuvre``; returns it
    (None without manoeuvres). Prints the schedule."""
    specs = getattr(args, "manoeuvre", None)
    if not specs:
        return None
    ms = schedule(specs)
    every = max(1, round(0.01 / sim.dt_s))
    inp = ManoeuvreInput(loop, ms, every_steps=every)
    loop.outputs.append(inp)
    for m in ms:
        print(f"sitl: manoeuvre {m.spec()} (ends at {m.end_s:g} s)", flush=True)
    return inp


# ------------------------------------------------------------------------- JSBSim

JSBSIM_COMMANDS = {
    "elevator": ("fcs/elevator-cmd-norm", -1.0),
    "aileron": ("fcs/aileron-cmd-norm", 1.0),
    "rudder": ("fcs/rudder-cmd-norm", -1.0),
    "throttle": ("fcs/throttle-cmd-norm", 1.0),
}
"""JSBSim command property of each axis and its sign against ``sitl.physics.controls``: its
elevator command +1 is nose down, its rudder command +1 nose left (c172p)."""


def jsbsim_flight(
    path,
    manoeuvres,
    kcas=100.0,
    alt_ft=4000.0,
    duration_s=None,
    model="c172p",
    record_every=2,
    root_dir=None,
):
    """Fly JSBSim's ``model`` from its own trim (level flight, ``kcas``, ``alt_ft``) with
    the manoeuvres added to the trimmed commands, and write every ``record_every``-th
    frame to ``path`` in the ``sitl fit`` CSV format (``sitl.tools.fit`` documents it). Returns
    the number of rows.

    What is recorded, and from which JSBSim properties (converted to SI):
    - air data: velocities/vt-fps, aero/alpha-deg, aero/beta-deg, aero/qbar-psf,
      atmosphere/rho-slugs_ft3, velocities/mach, aero/alphadot-rad_sec, and
      aero/function/qbar-induced-psf when the model defines it (c172p does);
    - rates relative to the air velocities/{p,q,r}-aero-rad_sec, relative to inertial
      space velocities/{p,q,r}i-rad_sec, and the angular accelerations
      accelerations/{p,q,r}idot-rad_sec2: what a flight tester's rate gyros and their
      derivative give;
    - specific force at the CG from accelerations/Nx, Ny, Nz times 9.80665 (Nz is
      positive up, so az = -Nz g). FGAuxiliary runs before the force models in a JSBSim
      frame, so N* after frame k are the forces of frame k - 1; the row of frame k takes
      them from frame k + 1, which makes them the forces of the state recorded in it;
    - the propulsion force and moment about the CG, forces/fb{x,y,z}-prop-lbs and
      moments/{l,m,n}-prop-lbsft (thrust, its offset, torque, gyroscopic and p-factor),
      and propulsion/engine/thrust-lbs;
    - mass properties inertia/mass-slugs, inertia/{ixx,...}-slugs_ft2 (in the body-axis
      sign convention of sitl/runtime/vehicle_file.py: ixz = -JSBSim's, ixy and iyz as JSBSim's),
      and the CG relative to its position at t = 0 (the body reference point of
      vehicles/c172.toml), in body axes;
    - surfaces fcs/elevator-pos-deg, fcs/left-aileron-pos-deg, fcs/rudder-pos-deg,
      fcs/flap-pos-deg (JSBSim's signs, which vehicles/c172.toml adopts), the pilot-unit
      inputs stick_pitch, stick_roll, pedal_yaw (trim plus manoeuvre) and throttle.
    """
    import jsbsim

    ms = [m if isinstance(m, Manoeuvre) else parse(m) for m in manoeuvres]
    if duration_s is None:
        duration_s = end_s(ms) + GAP_S
    fdm = jsbsim.FGFDMExec(root_dir or jsbsim.get_default_root_dir())
    fdm.set_debug_level(0)
    if not fdm.load_model(model):
        raise ValueError(f"JSBSim could not load model {model!r}")
    fdm["ic/h-sl-ft"] = alt_ft
    fdm["ic/vc-kts"] = kcas
    fdm["ic/gamma-deg"] = 0.0
    fdm["ic/psi-true-deg"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["simulation/do_simple_trim"] = 1
    base = {axis: fdm[prop] for axis, (prop, _s) in JSBSIM_COMMANDS.items()}
    has_induced = _has_property(fdm, "aero/function/qbar-induced-psf")
    cg0 = [fdm[f"inertia/cg-{c}-in"] for c in "xyz"]
    dt = fdm.get_delta_t()
    n = int(round(duration_s / dt))
    rows = []
    pending = None
    for k in range(n + 1):
        t = k * dt
        d = deltas(ms, t)
        for axis, (prop, sign) in JSBSIM_COMMANDS.items():
            fdm[prop] = base[axis] + sign * d.get(axis, 0.0)
        fdm.run()
        # N* now hold the forces of the previous frame's state: complete its row.
        if pending is not None:
            pending[-3:] = [
                fdm["accelerations/Nx"] * G0_MPS2,
                fdm["accelerations/Ny"] * G0_MPS2,
                -fdm["accelerations/Nz"] * G0_MPS2,
            ]
            rows.append(pending)
            pending = None
        if k % record_every == 0 and k < n:
            pending = _jsbsim_row(fdm, cg0, has_induced) + [0.0, 0.0, 0.0]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(JSBSIM_COLUMNS)
        for r in rows:
            w.writerow([f"{v:.12g}" for v in r])
    return len(rows)


JSBSIM_COLUMNS = (
    "t_s",
    "airspeed_mps",
    "alpha_deg",
    "beta_deg",
    "qbar_pa",
    "rho_kgpm3",
    "mach",
    "alpha_dot_radps",
    "qbar_induced_pa",
    "p_radps",
    "q_radps",
    "r_radps",
    "p_i_radps",
    "q_i_radps",
    "r_i_radps",
    "pdot_radps2",
    "qdot_radps2",
    "rdot_radps2",
    "prop_fx_b_n",
    "prop_fy_b_n",
    "prop_fz_b_n",
    "prop_l_b_nm",
    "prop_m_b_nm",
    "prop_n_b_nm",
    "thrust_n",
    "mass_kg",
    "ixx_kgm2",
    "iyy_kgm2",
    "izz_kgm2",
    "ixy_kgm2",
    "ixz_kgm2",
    "iyz_kgm2",
    "cg_x_m",
    "cg_y_m",
    "cg_z_m",
    "elevator_deg",
    "aileron_deg",
    "rudder_deg",
    "flap_deg",
    "throttle",
    "stick_pitch",
    "stick_roll",
    "pedal_yaw",
    "h_msl_m",
    "ax_b_mps2",
    "ay_b_mps2",
    "az_b_mps2",
)


def _has_property(fdm, name):
    try:
        fdm[name]
    except KeyError:
        return False
    return True


def _jsbsim_row(fdm, cg0, has_induced):
    """One CSV row (JSBSIM_COLUMNS but the last three) of the state after a frame."""
    qbar = fdm["aero/qbar-psf"] * PSF_PA
    induced = fdm["aero/function/qbar-induced-psf"] * PSF_PA if has_induced else qbar
    cg = [fdm[f"inertia/cg-{c}-in"] for c in "xyz"]
    # Structural (x aft, y right, z up, in) -> body FRD (m) about the CG at t = 0.
    cg_b = (IN_M * (cg0[0] - cg[0]), IN_M * (cg[1] - cg0[1]), IN_M * (cg0[2] - cg[2]))
    i = {c: fdm[f"inertia/{c}-slugs_ft2"] * SLUGFT2_KGM2 for c in ("ixx", "iyy", "izz")}
    i.update({c: fdm[f"inertia/{c}-slugs_ft2"] * SLUGFT2_KGM2 for c in ("ixy", "ixz", "iyz")})
    return [
        fdm["simulation/sim-time-sec"],
        fdm["velocities/vt-fps"] * FT_M,
        fdm["aero/alpha-deg"],
        fdm["aero/beta-deg"],
        qbar,
        fdm["atmosphere/rho-slugs_ft3"] * SLUGFT3_KGPM3,
        fdm["velocities/mach"],
        fdm["aero/alphadot-rad_sec"],
        induced,
        fdm["velocities/p-aero-rad_sec"],
        fdm["velocities/q-aero-rad_sec"],
        fdm["velocities/r-aero-rad_sec"],
        fdm["velocities/pi-rad_sec"],
        fdm["velocities/qi-rad_sec"],
        fdm["velocities/ri-rad_sec"],
        fdm["accelerations/pidot-rad_sec2"],
        fdm["accelerations/qidot-rad_sec2"],
        fdm["accelerations/ridot-rad_sec2"],
        fdm["forces/fbx-prop-lbs"] * LBF_N,
        fdm["forces/fby-prop-lbs"] * LBF_N,
        fdm["forces/fbz-prop-lbs"] * LBF_N,
        fdm["moments/l-prop-lbsft"] * LBF_N * FT_M,
        fdm["moments/m-prop-lbsft"] * LBF_N * FT_M,
        fdm["moments/n-prop-lbsft"] * LBF_N * FT_M,
        fdm["propulsion/engine/thrust-lbs"] * LBF_N,
        fdm["inertia/mass-slugs"] * SLUG_KG,
        i["ixx"],
        i["iyy"],
        i["izz"],
        i["ixy"],
        -i["ixz"],
        i["iyz"],
        *cg_b,
        fdm["fcs/elevator-pos-deg"],
        fdm["fcs/left-aileron-pos-deg"],
        fdm["fcs/rudder-pos-deg"],
        fdm["fcs/flap-pos-deg"],
        fdm["fcs/throttle-cmd-norm"],
        -fdm["fcs/elevator-cmd-norm"],
        fdm["fcs/aileron-cmd-norm"],
        -fdm["fcs/rudder-cmd-norm"],
        fdm["position/h-sl-ft"] * FT_M,
    ]


def main(argv=None):
    """``python -m sitl.tools.manoeuvre jsbsim --out FILE.csv --manoeuvre SPEC ...``"""
    p = argparse.ArgumentParser(
        prog="python -m sitl.tools.manoeuvre", description=__doc__.split("\n")[0]
    )
    sub = p.add_subparsers(dest="command", required=True)
    j = sub.add_parser("jsbsim", help="fly JSBSim with manoeuvres and write a sitl fit CSV")
    j.add_argument("--out", required=True, help="CSV file to write")
    j.add_argument("--manoeuvre", action="append", required=True, help="KIND-AXIS[,...]")
    j.add_argument("--model", default="c172p", help="JSBSim aircraft (default c172p)")
    j.add_argument("--kcas", type=float, default=100.0)
    j.add_argument("--alt-ft", type=float, default=4000.0)
    j.add_argument("--duration", type=float, help="s (default: the manoeuvres + 6 s)")
    args = p.parse_args(argv)
    try:
        ms = schedule(args.manoeuvre)
    except ValueError as e:
        print(f"sitl: error: {e}", file=sys.stderr)
        return 2
    n = jsbsim_flight(args.out, ms, args.kcas, args.alt_ft, args.duration, args.model)
    print(f"sitl: wrote {n} rows to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
