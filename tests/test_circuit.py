"""The C172 flies a full circuit with a simple scripted pilot (issue 4, "Done means").

vehicles/c172.toml at its default load (1880 lb), flat Earth, sea level, standard day,
still air, dt = 1/120 s with "ab2" (the README's default). The runway runs north from
the brake-release point (n = 0, e = 0). The pilot is a small state machine over PI
loops (pitch attitude on the elevator, bank on the ailerons, sideslip on the rudder,
airspeed or path on pitch and throttle):

    takeoff roll -> lift-off -> climb (75 KIAS, full throttle) -> level at 1000 ft AGL
    (90 KIAS) -> turn 1 (180 deg left) -> downwind (1 km west, heading south) ->
    turn 2 (180 deg left) -> final (the runway line, at 1000 ft) -> descent (4 deg
    glide path, 65 KIAS) -> flare -> touch-down -> rollout (brakes) -> stopped

The test writes the phase log and a CSV flight log into tmp_path and prints the phase
log (``pytest -s``).
"""

import json
import math

import numpy as np

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import state as S
from sitl.runtime import scenario
from sitl.runtime.log import CsvLog
from sitl.runtime.sim import Simulation

DT_S = 1.0 / 120.0
FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
WHEELS = 0b111

CIRCUIT_FT = 1000.0
DOWNWIND_E_M = -1000.0
"""The downwind track: 1 km west of the runway line (a left-hand circuit)."""
GLIDE_DEG = 4.0
AIM_N_M = 300.0
"""Where the glide path meets the runway, m north of the brake-release point."""
TURN2_N_M = AIM_N_M - (CIRCUIT_FT * FT_M / math.tan(math.radians(GLIDE_DEG))) - 1500.0
"""Downwind ends here (m north): 1.5 km of level final before the glide path."""
V_CLIMB_KT, V_CRUISE_KT, V_APPROACH_KT = 75.0, 90.0, 65.0
MAX_BANK_DEG = 25.0
RUNWAY_HALF_WIDTH_M = 15.0


def clip(v, lo, hi):
    return max(lo, min(hi, v))


def wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


class PI:
    """u = kp e + ki integral(e), the integral clamped to +-limit / ki."""

    def __init__(self, kp, ki, limit):
        self.kp, self.ki, self.limit = kp, ki, limit
        self.i = 0.0

    def __call__(self, err, dt):
        if self.ki > 0.0:
            self.i = clip(self.i + err * dt, -self.limit / self.ki, self.limit / self.ki)
        return self.kp * err + self.ki * self.i


class CircuitPilot:
    """The state machine. ``__call__(t, o)`` takes the output row and returns the pilot
    inputs {control index: value}; ``log`` is the list of (phase, t_s)."""

    def __init__(self, dt, parked_height_m):
        self.dt = dt
        self.h0 = parked_height_m  # CG height above ground when parked
        self.phase = None
        self.log = []
        self.t_phase = 0.0
        self.pitch_loop = PI(0.10, 0.05, 0.6)  # theta error (deg) -> stick
        self.roll_loop = PI(0.04, 0.01, 0.3)  # bank error (deg) -> stick
        self.speed_on_pitch = PI(0.8, 0.08, 16.0)  # airspeed error (kt) -> theta (deg)
        self.speed_on_throttle = PI(0.05, 0.01, 1.0)  # kt -> throttle
        self.theta_base = 0.0
        self.v_ref = V_CRUISE_KT
        self.touchdown = None
        self.flare_vd = None
        self.enter("takeoff roll", 0.0)

    def enter(self, phase, t):
        self.phase = phase
        self.t_phase = t
        self.log.append((phase, round(t, 3)))

    # -------------------------------------------------------------- inner loops
    def pitch_to(self, theta_cmd, o):
        err = theta_cmd - o[D.O_PITCH_DEG]
        return clip(self.pitch_loop(err, self.dt) - 0.08 * math.degrees(o[D.O_Q_RADPS]), -1, 1)

    def bank_to(self, phi_cmd, o):
        err = phi_cmd - o[D.O_ROLL_DEG]
        return clip(self.roll_loop(err, self.dt) - 0.02 * math.degrees(o[D.O_P_RADPS]), -1, 1)

    @staticmethod
    def coordinate(o):
        """Rudder against sideslip (beta > 0: the air from the right: right pedal)."""
        return clip(0.05 * o[D.O_BETA_DEG] - 0.3 * o[D.O_R_RADPS], -1, 1)

    def track(self, o, course_deg, line_e_m=None, line_n_m=None):
        """Bank command to fly along a line: north-south at e = line_e_m, or east-west at
        n = line_n_m, on course course_deg (deg true)."""
        if line_e_m is not None:
            # cross-track error, positive to the right of the course
            xte = (o[D.O_E_M] - line_e_m) * math.cos(math.radians(course_deg))
        else:
            xte = -(o[D.O_N_M] - line_n_m) * math.sin(math.radians(course_deg))
        psi_cmd = course_deg - clip(0.03 * xte, -30.0, 30.0)
        err = wrap_deg(psi_cmd - o[D.O_YAW_DEG])
        return clip(1.5 * err, -MAX_BANK_DEG, MAX_BANK_DEG)

    def vs_to(self, vs_cmd_mps, o):
        """Pitch attitude (deg) for a vertical speed, about the learnt base attitude."""
        vs = -o[D.O_VD_MPS]
        v = max(o[D.O_AIRSPEED_MPS], 20.0)
        self.theta_base += 0.5 * math.degrees((vs_cmd_mps - vs) / v) * self.dt
        self.theta_base = clip(self.theta_base, -8.0, 12.0)
        return self.theta_base + 1.5 * math.degrees((vs_cmd_mps - vs) / v)

    # ------------------------------------------------------------- the machine
    def __call__(self, t, o):
        h = -o[D.O_D_M] - self.h0  # height of the wheels above the runway, about
        kias = o[D.O_AIRSPEED_MPS] / KT_MPS  # sea level: TAS = CAS
        wow = int(o[D.O_WOW])
        u = {C.U_PARKING_BRAKE: 0.0, C.U_BRAKE_LEFT: 0.0, C.U_BRAKE_RIGHT: 0.0}
        ph = self.phase

        if ph in ("takeoff roll", "lift-off"):
            u[C.U_THROTTLE] = 1.0
            theta_cmd = 9.0 if kias >= 55.0 or ph == "lift-off" else None
            u[C.U_PITCH] = 0.0 if theta_cmd is None else self.pitch_to(theta_cmd, o)
            u[C.U_ROLL] = self.bank_to(0.0, o)
            u[C.U_YAW] = clip(0.15 * wrap_deg(-o[D.O_YAW_DEG]) - 5.7 * o[D.O_R_RADPS], -1, 1)
            if ph == "takeoff roll" and wow == 0:
                self.enter("lift-off", t)
            elif ph == "lift-off" and wow:
                self.phase = "takeoff roll"  # touched again: still rolling
                self.log.pop()
            elif ph == "lift-off" and h > 15.0:
                self.theta_base = o[D.O_PITCH_DEG]
                self.speed_on_pitch.i = -o[D.O_PITCH_DEG] / self.speed_on_pitch.ki
                self.enter("climb", t)
            return u

        if ph == "climb":
            u[C.U_THROTTLE] = 1.0
            theta_cmd = clip(-self.speed_on_pitch(V_CLIMB_KT - kias, self.dt), 0.0, 16.0)
            u[C.U_PITCH] = self.pitch_to(theta_cmd, o)
            u[C.U_ROLL] = self.bank_to(self.track(o, 0.0, line_e_m=0.0), o)
            u[C.U_YAW] = self.coordinate(o)
            if h > CIRCUIT_FT * FT_M - 20.0:
                self.theta_base = o[D.O_PITCH_DEG]
                self.speed_on_throttle.i = 0.6 / self.speed_on_throttle.ki
                self.v_ref = kias
                self.enter("level", t)
            return u

        # every airborne phase after the climb: altitude or glide path on pitch (through
        # a vertical-speed command), airspeed on the throttle
        if ph in ("level", "turn 1", "downwind", "turn 2", "final"):
            vs_cmd = clip(0.15 * (CIRCUIT_FT * FT_M - h), -2.5, 2.5)
            v_target = V_CRUISE_KT if ph != "final" else V_APPROACH_KT
        elif ph == "descent":
            glide_h = (AIM_N_M - o[D.O_N_M]) * math.tan(math.radians(GLIDE_DEG))
            v_ground = max(math.hypot(o[D.O_VN_MPS], o[D.O_VE_MPS]), 10.0)
            vs_nominal = -v_ground * math.tan(math.radians(GLIDE_DEG))
            vs_cmd = clip(vs_nominal + 0.2 * (glide_h - h), -5.0, 1.0)
            v_target = V_APPROACH_KT
        if ph in ("level", "turn 1", "downwind", "turn 2", "final", "descent"):
            # the speed reference moves toward the target at 1 kt/s
            self.v_ref += clip(v_target - self.v_ref, -self.dt, self.dt)
            u[C.U_PITCH] = self.pitch_to(self.vs_to(vs_cmd, o), o)
            u[C.U_THROTTLE] = clip(
                self.speed_on_throttle(self.v_ref - kias, self.dt) + 0.2 * vs_cmd, 0.0, 1.0
            )
            u[C.U_YAW] = self.coordinate(o)
            if ph == "level":
                u[C.U_ROLL] = self.bank_to(self.track(o, 0.0, line_e_m=0.0), o)
                if t - self.t_phase > 20.0:
                    self.enter("turn 1", t)
            elif ph == "turn 1":
                u[C.U_ROLL] = self.bank_to(-MAX_BANK_DEG, o)
                if abs(wrap_deg(o[D.O_YAW_DEG] - 180.0)) < 20.0:
                    self.enter("downwind", t)
            elif ph == "downwind":
                u[C.U_ROLL] = self.bank_to(self.track(o, 180.0, line_e_m=DOWNWIND_E_M), o)
                if o[D.O_N_M] < TURN2_N_M:
                    self.enter("turn 2", t)
            elif ph == "turn 2":
                u[C.U_ROLL] = self.bank_to(-MAX_BANK_DEG, o)
                if abs(wrap_deg(o[D.O_YAW_DEG])) < 20.0:
                    self.enter("final", t)
            elif ph == "final":
                u[C.U_ROLL] = self.bank_to(self.track(o, 0.0, line_e_m=0.0), o)
                glide_h = (AIM_N_M - o[D.O_N_M]) * math.tan(math.radians(GLIDE_DEG))
                if h > glide_h:
                    self.enter("descent", t)
            elif ph == "descent":
                u[C.U_ROLL] = self.bank_to(self.track(o, 0.0, line_e_m=0.0), o)
                if h < 6.0:
                    self.flare_vd = o[D.O_VD_MPS]
                    self.enter("flare", t)
            return u

        if ph == "flare":
            # idle, then pitch up so that the sink rate falls with height to ~0.7 m/s
            u[C.U_THROTTLE] = 0.0
            vs_cmd = -(0.6 + 0.25 * max(h, 0.0))
            u[C.U_PITCH] = self.pitch_to(clip(self.vs_to(vs_cmd, o), -2.0, 10.0), o)
            u[C.U_ROLL] = self.bank_to(self.track(o, 0.0, line_e_m=0.0) * 0.3, o)
            u[C.U_YAW] = clip(0.1 * wrap_deg(-o[D.O_YAW_DEG]) + self.coordinate(o), -1, 1)
            if wow:
                self.touchdown = t
                self.enter("touch-down", t)
            return u

        # on the runway again: idle, stick relaxed, wings level, heading on the pedals
        u[C.U_THROTTLE] = 0.0
        u[C.U_PITCH] = 0.0
        u[C.U_ROLL] = 0.0
        u[C.U_YAW] = clip(0.15 * wrap_deg(-o[D.O_YAW_DEG]) - 5.7 * o[D.O_R_RADPS], -1, 1)
        if ph == "touch-down" and wow & 1 and t - self.t_phase > 0.5:
            self.enter("rollout", t)
        if self.phase == "rollout":
            u[C.U_BRAKE_LEFT] = u[C.U_BRAKE_RIGHT] = 0.8
            if math.hypot(o[D.O_VN_MPS], o[D.O_VE_MPS]) < 0.05:
                self.enter("stopped", t)
        if self.phase == "stopped":
            u[C.U_PARKING_BRAKE] = 1.0
        return u


REQUIRED = (
    "takeoff roll",
    "lift-off",
    "climb",
    "level",
    "turn 1",
    "turn 2",
    "descent",
    "touch-down",
    "rollout",
    "stopped",
)


def test_c172_flies_a_full_circuit(tmp_path):
    path = tmp_path / "circuit.toml"
    path.write_text(
        f"""name = "circuit"
[simulation]
dt_s = {DT_S!r}
integrator = "ab2"
[earth]
model = "flat"
[origin]
lat_deg = 40.0
lon_deg = -77.0
h_m = 0.0
ground_h_m = 0.0
[[vehicle]]
name = "c172"
model = "c172"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
yaw_deg = 0.0
on_ground = true
engine = "running"
[vehicle.controls]
throttle = 0.0
parking_brake = 1.0
"""
    )
    sim = Simulation(scenario.load(path))
    fleet = sim.fleets[0]
    o = sim.outputs()[0][1][0]
    pilot = CircuitPilot(DT_S, -o[D.O_D_M])
    rows = []
    prev = o
    sink_at_touchdown, td_row = None, None
    with CsvLog(tmp_path / "circuit.csv", sim, every_steps=12) as log:
        for k in range(round(900.0 / DT_S)):
            o = sim.outputs()[0][1][0].copy()
            t = k * DT_S
            assert np.isfinite(fleet.x[0]).all(), f"state not finite at {t:.2f} s"
            was = pilot.phase
            for i, v in pilot(t, o).items():
                fleet.u[0, i] = v
            if was == "flare" and pilot.phase == "touch-down":
                sink_at_touchdown, td_row = prev[D.O_VD_MPS], o
            if k % 12 == 0:
                rows.append(o)
                log.write(sim)
            prev = o
            if pilot.phase == "stopped":
                break
            sim.step(1)
        log.on_finish(sim)
    rows.append(sim.outputs()[0][1][0].copy())
    rows = np.array(rows)
    (tmp_path / "phases.json").write_text(json.dumps(pilot.log, indent=1))

    x = fleet.x[0]
    h_ft = (-rows[:, D.O_D_M] - pilot.h0) / FT_M
    end = rows[-1]
    lines = ["", "circuit phase log (phase, t s):"]
    lines += [f"  {t:8.2f}  {p}" for p, t in pilot.log]
    if td_row is not None:
        lines.append(
            f"  touch-down at n {td_row[D.O_N_M]:.0f} m, e {td_row[D.O_E_M]:.1f} m, "
            f"{td_row[D.O_AIRSPEED_MPS] / KT_MPS:.1f} KIAS, sink "
            f"{sink_at_touchdown / FT_M * 60:.0f} ft/min, pitch {td_row[D.O_PITCH_DEG]:.1f} deg"
        )
    lines.append(
        f"  max height {h_ft.max():.0f} ft AGL; stopped at n {end[D.O_N_M]:.0f} m, "
        f"e {end[D.O_E_M]:.1f} m, heading {end[D.O_YAW_DEG]:.1f} deg; "
        f"scrape events {x[S.SCRAPE_EVENTS]:.0f}"
    )
    print("\n".join(lines))

    phases = [p for p, _ in pilot.log]
    for p in REQUIRED:
        assert p in phases, f"phase {p!r} never happened"
    firsts = [phases.index(p) for p in REQUIRED]
    assert firsts == sorted(firsts), "the phases happened out of order"
    times = [t for _, t in pilot.log]
    assert times == sorted(times)
    assert phases[-1] == "stopped"
    assert abs(h_ft.max() - CIRCUIT_FT) < 150.0
    assert td_row is not None
    assert sink_at_touchdown / FT_M * 60 < 600.0
    assert abs(td_row[D.O_E_M]) < RUNWAY_HALF_WIDTH_M, "touched down off the runway line"
    assert 0.0 < td_row[D.O_N_M] < 2000.0, "touched down short of or past the runway"
    assert math.hypot(end[D.O_N_M], end[D.O_E_M]) < 3000.0
    assert abs(end[D.O_E_M]) < RUNWAY_HALF_WIDTH_M, "stopped off the runway line"
    assert x[S.SCRAPE_EVENTS] == 0
    assert not int(x[S.STATUS]) & S.STATUS_NONFINITE
    assert np.isfinite(x).all()
    assert int(end[D.O_WOW]) == WHEELS
    assert (tmp_path / "circuit.csv").stat().st_size > 0
