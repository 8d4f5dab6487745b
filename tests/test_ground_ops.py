"""The C172 on the ground through the full simulation (issue 4, "Done means"): parking,
touch-down, differential braking, crosswind weathervaning and the take-off ground roll
against JSBSim's c172p.

Every scenario is a flat-Earth file written into tmp_path with vehicles/c172.toml (its
JSBSim engine, propeller, tanks and ground contacts) at the README's default step,
dt = 1/120 s with the "ab2" integrator. Contacts 0 nose, 1 left main, 2 right main,
3..6 propeller, tail and wing-tip scrape points. Run ``pytest -s`` to see the figures.
"""

import math

import numpy as np
import pytest
from conftest import jsbsim_model

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, units
from sitl.physics import gear as G
from sitl.physics import mass as M
from sitl.physics import state as S
from sitl.runtime import scenario, vehicle_file
from sitl.runtime.config import ConfigError
from sitl.runtime.sim import Simulation

DT_S = 1.0 / 120.0
FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
LB_KG = 0.45359237
G0 = 9.80665
WHEELS = 0b111
NOSE, LEFT, RIGHT = 0, 1, 2


# ------------------------------------------------------------------------ scaffolding
def make_sim(
    tmp_path, name, initial, controls="", origin="", wind="", model="c172", simulation="", tables=""
):
    """A Simulation of one airplane (the C172 unless ``model`` says) on a flat Earth at
    sea level (standard day); ``simulation`` adds keys to [simulation], ``tables``
    more tables (e.g. [turbulence])."""
    path = tmp_path / f"{name}.toml"
    path.write_text(
        f"""name = "{name}"
[simulation]
dt_s = {DT_S!r}
integrator = "ab2"
{simulation}
[earth]
model = "flat"
[origin]
lat_deg = 40.0
lon_deg = -77.0
h_m = 0.0
ground_h_m = 0.0
{origin}
[wind]
{wind}
{tables}
[[vehicle]]
name = "{model}"
model = "{model}"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
{initial}
[vehicle.controls]
{controls}
"""
    )
    return Simulation(scenario.load(path))


ON_GROUND = 'yaw_deg = 0.0\non_ground = true\nengine = "running"'


def out(sim):
    """The C172's output row (dynamics.O_*) for the current state."""
    return sim.outputs()[0][1][0].copy()


def fleet(sim):
    return sim.fleets[0]


def contact_diagnostics(sim):
    """Per-contact (compression m, rate m/s, normal force N, rolling N, side N, u, v) of
    the current state, shape (n_contacts, gear.N_GEAR_OUT), from sitl.physics.gear itself."""
    fl = fleet(sim)
    x, u, model, env = fl.x[0], fl.u[0], fl.model, sim.env
    p = model.params
    n = int(p[D.VP_N_CONTACTS])
    _c_b2p, c_b2n, n_l, e_l, d_l, *_ = D.kinematics(x, env)
    _m, cgx, cgy, cgz, *_ = M.mass_properties(
        p[D.VP_MASS_KG : D.VP_MASS_KG + 10],
        model.tanks,
        x[S.FUEL : S.FUEL + M.MAX_TANKS],
        u[C.U_PAYLOAD_KG],
    )
    diag = np.zeros((n, G.N_GEAR_OUT))
    G.gear_forces(
        (n_l, e_l, d_l),
        c_b2n,
        (x[S.VEL], x[S.VEL + 1], x[S.VEL + 2]),
        (x[S.OMEGA], x[S.OMEGA + 1], x[S.OMEGA + 2]),  # flat Earth: inertial = Earth
        (cgx, cgy, cgz),
        u[C.U_BRAKE_LEFT],
        u[C.U_BRAKE_RIGHT],
        u[C.U_PARKING_BRAKE],
        u[C.U_YAW],
        env.params[environment.E_H0_M],
        env.ground[:n],
        model.contacts[:n],
        x[S.GEAR : S.GEAR + n * S.N_GEAR_STATE_PER_CONTACT].copy(),
        diag,
    )
    return diag


def run_for(sim, seconds):
    """Step one step at a time; the output rows, shape (steps + 1, N_OUT)."""
    rows = [out(sim)]
    for _ in range(round(seconds / DT_S)):
        sim.step(1)
        rows.append(out(sim))
    return np.array(rows)


def wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


def ground_speed(o):
    return math.hypot(o[D.O_VN_MPS], o[D.O_VE_MPS])


def assert_healthy(sim):
    x = fleet(sim).x[0]
    assert np.isfinite(x).all(), "state not finite"
    assert not int(x[S.STATUS]) & S.STATUS_NONFINITE, "a step was rejected (non-finite)"
    assert x[S.SCRAPE_EVENTS] == 0, f"{x[S.SCRAPE_EVENTS]:.0f} scrape events"


# ---------------------------------------------------------------------------- parking
def parked_drift(rows):
    """(horizontal drift m over the run, peak-to-peak of n, e, d after the first 2 s)."""
    n, e, d = rows[:, D.O_N_M], rows[:, D.O_E_M], rows[:, D.O_D_M]
    drift = math.hypot(n[-1] - n[0], e[-1] - e[0])
    after = round(2.0 / DT_S)
    return drift, tuple(float(np.ptp(a[after:])) for a in (n, e, d))


def test_parked_idling_with_parking_brake_holds_60_s(tmp_path):
    sim = make_sim(tmp_path, "parked", ON_GROUND, "throttle = 0.0\nparking_brake = 1.0")
    rows = run_for(sim, 60.0)
    drift, ptp = parked_drift(rows)
    rpm = rows[-1, D.O_RPM]
    print(
        f"\nparked 60 s, idle {rpm:.0f} rpm: drift {drift * 1000:.2f} mm, after 2 s "
        f"peak-to-peak n {ptp[0] * 1000:.3f} e {ptp[1] * 1000:.3f} d {ptp[2] * 1000:.3f} mm, "
        f"pitch {rows[-1, D.O_PITCH_DEG]:.2f} roll {rows[-1, D.O_ROLL_DEG]:.2f} deg"
    )
    assert 500.0 < rpm < 1100.0, "the engine is not idling"
    assert (rows[:, D.O_WOW].astype(int) & WHEELS == WHEELS).all(), "a wheel left the ground"
    assert drift < 0.01
    assert max(ptp) < 0.001
    assert_healthy(sim)


@pytest.mark.parametrize("downhill_deg", [0.0, 90.0, 180.0, 270.0])
def test_parked_on_2_deg_slope_with_brakes_stays(tmp_path, downhill_deg):
    """Heading north on a 2 deg slope falling toward downhill_deg: nose, right wing,
    tail or left wing downhill."""
    sim = make_sim(
        tmp_path,
        "slope",
        ON_GROUND,
        "throttle = 0.0\nparking_brake = 1.0",
        f"ground_slope_deg = 2.0\nground_downhill_deg = {downhill_deg}",
    )
    rows = run_for(sim, 60.0)
    drift, ptp = parked_drift(rows)
    print(
        f"\n2 deg slope down toward {downhill_deg:.0f} deg, parking brake, 60 s: drift "
        f"{drift * 1000:.2f} mm, after 2 s max peak-to-peak {max(ptp) * 1000:.3f} mm, "
        f"pitch {rows[-1, D.O_PITCH_DEG]:.2f} roll {rows[-1, D.O_ROLL_DEG]:.2f} deg"
    )
    assert (rows[:, D.O_WOW].astype(int) & WHEELS == WHEELS).all()
    assert drift < 0.01
    assert max(ptp) < 0.001
    assert_healthy(sim)


@pytest.mark.parametrize("slope_deg", [5.0, 10.0])
def test_a_steep_slope_is_settled_on_with_the_wheels_and_stood_on(tmp_path, slope_deg):
    """Facing straight up a 5 and a 10 deg slope (the steepest a scenario takes): it
    lands on its three wheels (it is dropped tilted with the plane; dropped level, the
    10 deg slope put its tail on the ground) and stands on its brakes, pitched the slope
    plus its parked 2.4 deg plus the struts' give to the weight moved aft."""
    sim = make_sim(
        tmp_path,
        "uphill",
        ON_GROUND,
        "throttle = 0.0\nparking_brake = 1.0",
        f"ground_slope_deg = {slope_deg}\nground_downhill_deg = 180.0",
    )
    rows = run_for(sim, 10.0)
    drift, _ = parked_drift(rows)
    pitch = rows[:, D.O_PITCH_DEG]
    print(f"\n{slope_deg:g} deg uphill: pitch {pitch[-1]:.2f} deg, drift {drift * 1000:.2f} mm")
    assert (rows[:, D.O_WOW].astype(int) == WHEELS).all(), "a wheel off, or the tail on"
    assert slope_deg + 2.4 < pitch.min() and pitch.max() < slope_deg * 1.3 + 2.5
    assert drift < 0.01
    assert_healthy(sim)


def test_a_slope_steeper_than_the_gear_stands_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="ground_slope_deg = 15.0"):
        make_sim(tmp_path, "cliff", ON_GROUND, "throttle = 0.0", "ground_slope_deg = 15.0")


def test_brakes_off_at_idle_creeps_forward(tmp_path):
    sim = make_sim(tmp_path, "creep", ON_GROUND, "throttle = 0.0\nparking_brake = 0.0")
    rows = run_for(sim, 30.0)
    dn = rows[-1, D.O_N_M] - rows[0, D.O_N_M]
    de = rows[-1, D.O_E_M] - rows[0, D.O_E_M]
    print(
        f"\nidle ({rows[-1, D.O_RPM]:.0f} rpm), brakes off, 30 s: {dn:.2f} m forward, "
        f"{de:.2f} m sideways, at {ground_speed(rows[-1]):.2f} m/s"
    )
    assert dn > 1.0
    assert abs(de) < 0.2 * dn
    assert_healthy(sim)


# ------------------------------------------------------------------------- touch-down
SINK_MPS = 700.0 * FT_M / 60.0  # 3.556 m/s
LANDING_PITCH_DEG = 6.0
APPROACH_KT = 55.0


def _touchdown_sim(tmp_path, vd0):
    """In the air, the main wheels 0.10 m above the runway, 55 kt, landing attitude,
    sinking at vd0, idle."""
    th = math.radians(LANDING_PITCH_DEG)
    # contacts are about the loaded CG (the body reference point): lowest main wheel
    contacts = vehicle_file.load("c172").model.contacts
    below = max(
        -contacts[k, 0] * math.sin(th) + contacts[k, 2] * math.cos(th) for k in (LEFT, RIGHT)
    )
    v = APPROACH_KT * KT_MPS
    return make_sim(
        tmp_path,
        "touchdown",
        f"h_msl_m = {below + 0.10}\npitch_deg = {LANDING_PITCH_DEG}\nyaw_deg = 0.0\n"
        f'v_ned_mps = [{v}, 0.0, {vd0}]\nengine = "running"',
        "throttle = 0.0",
    )


def _sink_at_contact(sim):
    """Step to the first wheel contact; the sink rate (m/s) of the last sample before."""
    vd = out(sim)[D.O_VD_MPS]
    for _ in range(240):
        sim.step(1)
        o = out(sim)
        if int(o[D.O_WOW]):
            return vd, int(o[D.O_WOW])
        vd = o[D.O_VD_MPS]
    raise AssertionError("no contact")


def test_touchdown_at_700_fpm_compresses_rebounds_and_stops_upright(tmp_path):
    # The wing still lifts in the last 0.1 m: aim so that the sink at contact is 700 fpm.
    vd_probe, _ = _sink_at_contact(_touchdown_sim(tmp_path, SINK_MPS))
    sim = _touchdown_sim(tmp_path, 2.0 * SINK_MPS - vd_probe)
    fl = fleet(sim)
    rows, diags = [out(sim)], [contact_diagnostics(sim)]
    contact = None
    for k in range(round(45.0 / DT_S)):
        if contact is None and int(rows[-1][D.O_WOW]):
            contact = k
        if contact is not None and k - contact > round(2.0 / DT_S):
            fl.u[0, C.U_BRAKE_LEFT] = fl.u[0, C.U_BRAKE_RIGHT] = 1.0
        assert np.isfinite(fl.x[0]).all(), f"state not finite at t = {k * DT_S:.3f} s"
        sim.step(1)
        rows.append(out(sim))
        diags.append(contact_diagnostics(sim))
    rows, diags = np.array(rows), np.array(diags)
    assert contact is not None, "never touched down"
    sink = rows[contact - 1, D.O_VD_MPS]
    wow = rows[:, D.O_WOW].astype(int)

    comp, rate, fn = diags[:, :3, G.GO_COMPRESSION_M], diags[:, :3, 1], diags[:, :3, 2]
    spring = fl.model.contacts[:3, G.G_SPRING_NPM]
    damper = fl.model.contacts[:3, G.G_DAMPER_NSPM]
    w3 = contact + round(3.0 / DT_S)  # the impact and its rebound
    peak_comp = comp[contact:w3].max(axis=0)
    peak_fn = fn[contact:w3].max(axis=0)
    peak_g = np.abs(rows[contact:w3, D.O_AZ_B_MPS2]).max() / G0
    weight = rows[0, D.O_MASS_KG] * G0
    airborne_s = np.count_nonzero(wow[contact:] & WHEELS == 0) * DT_S
    # the parked attitude at idle, for "upright"
    parked = run_for(make_sim(tmp_path, "parked_ref", ON_GROUND, "parking_brake = 1.0"), 2.0)[-1]
    end = rows[-1]
    print(
        f"\ntouch-down: sink at contact {sink:.3f} m/s ({sink / FT_M * 60:.0f} ft/min), "
        f"{rows[contact, D.O_AIRSPEED_MPS] / KT_MPS:.1f} kt, pitch "
        f"{rows[contact, D.O_PITCH_DEG]:.2f} deg, first contacts 0b{wow[contact]:b}\n"
        f"  peak compression nose/left/right {np.round(peak_comp, 4)} m, peak normal force "
        f"{np.round(peak_fn)} N (weight {weight:.0f} N), peak |a_z| {peak_g:.1f} g\n"
        f"  compression rates {np.round(rate[contact:w3].min(axis=0), 3)} .. "
        f"{np.round(rate[contact:w3].max(axis=0), 3)} m/s, airborne again {airborne_s:.3f} s\n"
        f"  at rest after {rows[contact:, D.O_N_M].max() - rows[contact, D.O_N_M]:.0f} m: "
        f"pitch {end[D.O_PITCH_DEG]:.2f} (parked {parked[D.O_PITCH_DEG]:.2f}) roll "
        f"{end[D.O_ROLL_DEG]:.2f} (parked {parked[D.O_ROLL_DEG]:.2f}) deg, "
        f"{ground_speed(end) * 1000:.3f} mm/s"
    )
    assert abs(sink - SINK_MPS) < 0.05, "the touch-down was not at 700 ft/min"
    assert wow[contact] & (1 << LEFT | 1 << RIGHT), "landing attitude: mains first"
    # struts compress ...
    assert (peak_comp[1:] > 0.02).all() and peak_comp[0] > 0.02
    # ... and rebound: each main extends again by a quarter of its peak compression
    for k in (LEFT, RIGHT):
        at = contact + int(np.argmax(comp[contact:w3, k]))
        assert comp[at:w3, k].min() < 0.75 * comp[at, k], f"strut {k} did not rebound"
    # nothing explodes: the struts never compress faster than the airplane sank, the
    # strut force stays within what its spring and damper give at that speed, nothing
    # bottoms, and the airplane stays on the ground
    assert rate[contact:].max() < 1.05 * sink
    assert (peak_fn < 1.1 * (spring * peak_comp + damper * sink)).all()
    assert peak_comp.max() < 0.25
    assert airborne_s < 0.5
    assert -rows[contact:, D.O_D_M].max() < -rows[contact, D.O_D_M] + 0.3
    # comes to rest upright, on its wheels, nothing scraped
    assert ground_speed(end) < 0.01
    assert abs(end[D.O_PITCH_DEG] - parked[D.O_PITCH_DEG]) < 2.0
    assert abs(end[D.O_ROLL_DEG] - parked[D.O_ROLL_DEG]) < 2.0
    assert int(end[D.O_WOW]) == WHEELS
    assert not (wow & ~WHEELS).any(), "a scrape point touched"
    assert_healthy(sim)


# -------------------------------------------------------------- braking and crosswind
def _roll_to(sim, speed_mps, throttle):
    """From rest, full-or-part throttle, neutral pedals, until the ground speed."""
    fl = fleet(sim)
    fl.u[0, C.U_THROTTLE] = throttle
    for _ in range(round(60.0 / DT_S)):
        o = out(sim)
        if ground_speed(o) >= speed_mps:
            return o
        sim.step(1)
    raise AssertionError(f"never reached {speed_mps} m/s")


def _brake_turn(tmp_path, side):
    sim = make_sim(tmp_path, f"brake_{side}", ON_GROUND, "throttle = 0.0")
    start = _roll_to(sim, 10.0, 0.8)
    fl = fleet(sim)
    fl.u[0, C.U_THROTTLE] = 0.35
    if side == "left":
        fl.u[0, C.U_BRAKE_LEFT] = 0.6
    elif side == "right":
        fl.u[0, C.U_BRAKE_RIGHT] = 0.6
    rows = run_for(sim, 4.0)
    assert_healthy(sim)
    assert (rows[:, D.O_WOW].astype(int) == WHEELS).all()
    speeds = np.hypot(rows[:, D.O_VN_MPS], rows[:, D.O_VE_MPS])
    return wrap_deg(rows[-1, D.O_YAW_DEG] - start[D.O_YAW_DEG]), speeds.min(), speeds.max()


def test_differential_braking_turns_toward_the_braked_side(tmp_path):
    """Rolling at 10 m/s, throttle 0.35, one brake at 0.6 for 4 s, pedals neutral."""
    free, _, _ = _brake_turn(tmp_path, "none")
    left, lmin, lmax = _brake_turn(tmp_path, "left")
    right, rmin, rmax = _brake_turn(tmp_path, "right")
    print(
        f"\nheading change in 4 s from 10 m/s: no brake {free:+.2f} deg, left brake "
        f"{left:+.2f} deg ({lmin:.1f}..{lmax:.1f} m/s), right brake {right:+.2f} deg "
        f"({rmin:.1f}..{rmax:.1f} m/s)"
    )
    assert left < -10.0 and left - free < -10.0
    assert right > 10.0 and right - free > 10.0
    assert abs(free) < 5.0


def _crosswind_roll(tmp_path, from_deg):
    wind = "" if from_deg is None else f"speed_mps = {10.0 * KT_MPS}\nfrom_deg = {from_deg}"
    sim = make_sim(tmp_path, "crosswind", ON_GROUND, "throttle = 0.0", wind=wind)
    t0 = out(sim)
    start = _roll_to(sim, 15.0, 0.8)
    fleet(sim).u[0, C.U_THROTTLE] = 0.45
    rows = run_for(sim, 6.0)
    assert_healthy(sim)
    wow = rows[:, D.O_WOW].astype(int)
    # A hard turn into the wind may unload the inner main wheel for a moment (the
    # tricycle's tipping line runs from the nose wheel to the outer main): at least two
    # wheels on the ground, and nothing else.
    wheels_down = np.array([bin(w & WHEELS).count("1") for w in wow])
    assert (wheels_down >= 2).all() and not (wow & ~WHEELS).any()
    assert (fleet(sim).u[0, [C.U_YAW, C.U_YAW_TRIM]] == 0.0).all()
    speeds = np.hypot(rows[:, D.O_VN_MPS], rows[:, D.O_VE_MPS])
    return (
        wrap_deg(start[D.O_YAW_DEG] - t0[D.O_YAW_DEG]),
        wrap_deg(rows[-1, D.O_YAW_DEG] - start[D.O_YAW_DEG]),
        speeds.min(),
        speeds.max(),
        np.count_nonzero(wheels_down < 3) * DT_S,
    )


@pytest.mark.parametrize("from_deg,sign", [(90.0, 1.0), (270.0, -1.0)])
def test_crosswind_weathervanes_into_the_wind(tmp_path, from_deg, sign):
    """Heading north, 10 kt from the right (090) or the left (270), neutral rudder and
    so a centred nose wheel: accelerate to 15 m/s, then 6 s at throttle 0.45."""
    calm_acc, calm_roll, _, _, _ = _crosswind_roll(tmp_path, None)
    acc, roll, vmin, vmax, lifted_s = _crosswind_roll(tmp_path, from_deg)
    print(
        f"\nwind 10 kt from {from_deg:.0f}: heading change accelerating to 15 m/s "
        f"{acc:+.2f} deg (calm {calm_acc:+.2f}), then 6 s at {vmin:.1f}..{vmax:.1f} m/s "
        f"{roll:+.2f} deg (calm {calm_roll:+.2f}); a wheel off the ground {lifted_s:.2f} s"
    )
    assert 14.5 < vmin and vmax < 20.0
    # toward the wind, clearly more than the calm run's left-turning tendencies
    assert sign * roll > 10.0 and sign * (roll - calm_roll) > 10.0
    assert sign * (acc + roll) > 15.0
    # and not past it
    assert sign * (acc + roll) < 100.0


# --------------------------------------------------------------------------- take-off
ROTATE_KIAS = 55.0
ROTATE_PITCH_DEG = 9.0
POH_GROUND_ROLL_FT = 890.0
"""Cessna 172P Pilot's Operating Handbook, takeoff distance table (short field, flaps
up): 2300 lb, sea level, 15 C, zero wind, paved dry runway: ground roll 890 ft."""
PAYLOAD_LB = 420.0  # 1880 lb default load -> 2300 lb
CG_IN = (42.11702127659574, -1.3404255319148937, 37.73936170212766)
"""JSBSim c172p's loaded CG (structural frame, in): where our payload_kg sits."""


class TakeoffPilot:
    """The scripted technique, on either airplane, in the sitl.physics.controls convention
    (pitch +1 stick back, roll +1 stick right, yaw +1 right pedal): elevator neutral
    (the nose wheel stays on) until ROTATE_KIAS, then a PI+D hold of the pitch attitude
    at ROTATE_PITCH_DEG; wings level on the ailerons; the brake-release heading on the
    rudder pedals (which also steer the nose wheel)."""

    def __init__(self, dt):
        self.dt = dt
        self.rotating = False
        self.integral = 0.0
        self.psi0 = None

    def __call__(self, kias, theta, q_dps, phi, p_dps, psi, r_dps):
        if self.psi0 is None:
            self.psi0 = psi
        pitch = 0.0
        if kias >= ROTATE_KIAS:
            self.rotating = True
        if self.rotating:
            err = ROTATE_PITCH_DEG - theta
            self.integral = min(max(self.integral + err * self.dt, -20.0), 20.0)
            pitch = 0.12 * err + 0.04 * self.integral - 0.08 * q_dps
        roll = -0.05 * phi - 0.02 * p_dps
        yaw = 0.15 * wrap_deg(self.psi0 - psi) - 0.1 * r_dps

        def clip(v):
            return max(-1.0, min(1.0, v))

        return clip(pitch), clip(roll), clip(yaw)


LIFTOFF_HOLD_S = 3.0
"""Lift-off is the first instant with no contact touching that stays so this long."""


def _takeoff_ours(tmp_path):
    sim = make_sim(
        tmp_path,
        "takeoff",
        ON_GROUND,
        f"throttle = 1.0\nmixture = 1.0\nflaps = 0.0\nparking_brake = 0.0\n"
        f"payload_kg = {PAYLOAD_LB * LB_KG}",
    )
    fl = fleet(sim)
    o = out(sim)
    n0, e0 = o[D.O_N_M], o[D.O_E_M]
    info = {"weight_lb": o[D.O_MASS_KG] / LB_KG, "rpm0": o[D.O_RPM]}
    pilot = TakeoffPilot(DT_S)
    liftoff = None
    nose_left_early = False
    for k in range(round(60.0 / DT_S)):
        o = out(sim)
        t = k * DT_S
        kias = o[D.O_AIRSPEED_MPS] / KT_MPS  # sea level, standard day: TAS = CAS
        dist = math.hypot(o[D.O_N_M] - n0, o[D.O_E_M] - e0)
        wow = int(o[D.O_WOW])
        if not pilot.rotating and kias >= ROTATE_KIAS:
            info["rotate"] = (t, dist)
        if not pilot.rotating and not wow & 1 << NOSE:
            nose_left_early = True
        fl.u[0, [C.U_PITCH, C.U_ROLL, C.U_YAW]] = pilot(
            kias,
            o[D.O_PITCH_DEG],
            math.degrees(o[D.O_Q_RADPS]),
            o[D.O_ROLL_DEG],
            math.degrees(o[D.O_P_RADPS]),
            o[D.O_YAW_DEG],
            math.degrees(o[D.O_R_RADPS]),
        )
        if wow == 0 and liftoff is None:
            liftoff = (t, dist, kias, o[D.O_PITCH_DEG])
        elif wow:
            liftoff = None
        if liftoff is not None and t - liftoff[0] >= LIFTOFF_HOLD_S:
            break
        sim.step(1)
    assert liftoff is not None and t - liftoff[0] >= LIFTOFF_HOLD_S, "no lift-off in 60 s"
    assert_healthy(sim)
    info["liftoff"] = liftoff
    info["nose_left_early"] = nose_left_early
    return info


def _takeoff_jsbsim(runup_s=5.0):
    fdm = jsbsim_model("c172p")
    fdm["ic/h-agl-ft"] = 4.7
    fdm["ic/terrain-elevation-ft"] = 0.0
    fdm["ic/lat-geod-deg"] = 40.0
    fdm["ic/long-gc-deg"] = -77.0
    fdm["ic/psi-true-deg"] = 0.0
    fdm["ic/u-fps"] = 0.0
    # the 420 lb in the (empty) co-pilot point mass, moved to the CG like our payload
    fdm["inertia/pointmass-weight-lbs[1]"] = PAYLOAD_LB
    for axis, v in zip("XYZ", CG_IN, strict=True):
        fdm[f"inertia/pointmass-location-{axis}-inches[1]"] = v
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1
    fdm["fcs/mixture-cmd-norm"] = 1.0
    fdm["fcs/flap-cmd-norm"] = 0.0
    fdm["fcs/throttle-cmd-norm"] = 1.0
    brakes = [f"fcs/{b}-brake-cmd-norm" for b in ("left", "right", "center")]
    for b in brakes:
        fdm[b] = 1.0
    dt = fdm.get_delta_t()
    assert dt == pytest.approx(DT_S)
    # JSBSim's set-running starts below full-power RPM: run up on the brakes first
    for _ in range(round(runup_s / dt)):
        fdm.run()
    info = {"weight_lb": fdm["inertia/weight-lbs"], "rpm0": fdm["propulsion/engine/engine-rpm"]}
    for b in brakes:
        fdm[b] = 0.0
    lat0, lon0 = fdm["position/lat-geod-rad"], fdm["position/long-gc-rad"]
    r_m = 6378137.0

    def dist():
        dn = (fdm["position/lat-geod-rad"] - lat0) * r_m
        de = (fdm["position/long-gc-rad"] - lon0) * r_m * math.cos(lat0)
        return math.hypot(dn, de)

    pilot = TakeoffPilot(dt)
    liftoff = None
    nose_left_early = False
    for k in range(round(60.0 / dt)):
        t = k * dt
        kias = fdm["velocities/vc-kts"]
        if not pilot.rotating and kias >= ROTATE_KIAS:
            info["rotate"] = (t, dist())
        wheels = [fdm[f"gear/unit[{i}]/WOW"] > 0 for i in range(3)]
        scrapes = [fdm[f"contact/unit[{i}]/WOW"] > 0 for i in range(3, 7)]
        if not pilot.rotating and not wheels[NOSE]:
            nose_left_early = True
        pitch, roll, yaw = pilot(
            kias,
            fdm["attitude/theta-deg"],
            math.degrees(fdm["velocities/q-rad_sec"]),
            fdm["attitude/phi-deg"],
            math.degrees(fdm["velocities/p-rad_sec"]),
            fdm["attitude/psi-deg"],
            math.degrees(fdm["velocities/r-rad_sec"]),
        )
        fdm["fcs/elevator-cmd-norm"] = -pitch  # JSBSim: positive = stick forward
        fdm["fcs/aileron-cmd-norm"] = roll
        fdm["fcs/rudder-cmd-norm"] = -yaw  # JSBSim: positive = left pedal
        fdm["fcs/steer-cmd-norm"] = yaw  # JSBSim: positive = nose wheel right
        assert not any(scrapes), "JSBSim's c172p scraped"
        if not any(wheels) and liftoff is None:
            liftoff = (t, dist(), kias, fdm["attitude/theta-deg"])
        elif any(wheels):
            liftoff = None
        if liftoff is not None and t - liftoff[0] >= LIFTOFF_HOLD_S:
            break
        fdm.run()
    assert liftoff is not None and t - liftoff[0] >= LIFTOFF_HOLD_S, "JSBSim: no lift-off"
    info["liftoff"] = liftoff
    info["nose_left_early"] = nose_left_early
    return info


def test_takeoff_ground_roll_matches_jsbsim(tmp_path):
    """2300 lb, sea level, standard day, no wind, flaps up, full throttle and mixture,
    brakes released at t = 0 (ours starts at its static full-power RPM; JSBSim runs up
    on its brakes for 5 s first), the same scripted pilot on both."""
    ours = _takeoff_ours(tmp_path)
    ref = _takeoff_jsbsim()
    lines = ["", f"take-off, rotate at {ROTATE_KIAS:.0f} KIAS to {ROTATE_PITCH_DEG:.0f} deg:"]
    for name, r in (("ours", ours), ("JSBSim c172p", ref)):
        t_rot, d_rot = r["rotate"]
        t_lo, d_lo, v_lo, th_lo = r["liftoff"]
        lines.append(
            f"  {name:13s} {r['weight_lb']:.1f} lb, {r['rpm0']:.0f} rpm at release; rotate "
            f"{t_rot:.2f} s at {d_rot / FT_M:.0f} ft; lift-off {t_lo:.2f} s at {v_lo:.1f} "
            f"KIAS, pitch {th_lo:.2f} deg: ground roll {d_lo / FT_M:.0f} ft"
        )
    ratio = ours["liftoff"][1] / ref["liftoff"][1]
    lines.append(
        f"  ours / JSBSim {ratio:.3f}; POH (C172P) {POH_GROUND_ROLL_FT:.0f} ft (reference)"
    )
    print("\n".join(lines))
    for r in (ours, ref):
        assert r["weight_lb"] == pytest.approx(2300.0, abs=1.0)
        assert not r["nose_left_early"], "the nose wheel left the ground before rotation"
        assert r["liftoff"][2] > ROTATE_KIAS
    assert ratio == pytest.approx(1.0, abs=0.10)


def test_carb_heat_costs_power():
    """Carburettor heat (warm intake air) lowers the engine's power at full throttle."""
    from sitl.runtime import trim, vehicle_file

    c172 = vehicle_file.load("c172")
    env = environment.standard_env()
    h = 4000 * units.FT_M
    _T, p_pa, rho, *_ = environment.air(h, env.params)
    t = trim.trim(c172.model, env, trim.tas_from_cas(100 * units.KT_MPS, p_pa, rho), h)
    u = t.u.copy()
    _, cold = trim._evaluate(t.x, u, c172.model, env)
    u[C.U_CARB_HEAT] = 1.0
    _, warm = trim._evaluate(t.x, u, c172.model, env)
    ratio = warm[D.O_SHAFT_POWER_W] / cold[D.O_SHAFT_POWER_W]
    print(f"\ncarb heat: shaft power x{ratio:.3f}")
    assert 0.85 < ratio < 0.98


# ---------------------------------------------------------------- propeller strike
def test_a_propeller_strike_stops_the_engine_for_good(tmp_path):
    """Full power on the parking brake with the stick full forward and full right pedal:
    the C172 noses down until its blade tips reach the ground; the engine stops at once
    (MODE_STOPPED_STRUCK, the strike in the status bits) and stays stopped, the starter
    held; the airplane does not go over, and the state stays finite."""
    from sitl.physics import propulsion as P

    sim = make_sim(tmp_path, "nose_over", ON_GROUND, "parking_brake = 1.0")
    u = fleet(sim).u[0]
    u[C.U_THROTTLE], u[C.U_PITCH], u[C.U_YAW] = 1.0, -1.0, 1.0
    x = fleet(sim).x[0]
    mode = S.ENGINE_MODE + P.ED_MODE
    struck_at = None
    for step in range(round(8.0 / DT_S)):
        rpm_before = out(sim)[D.O_RPM]
        sim.step(1)
        if x[mode] == P.MODE_STOPPED_STRUCK:
            struck_at = step
            break
        assert not int(x[S.STATUS]) & S.STATUS_PROP_STRIKE
    assert struck_at is not None, "the propeller never struck"
    pitch_deg = out(sim)[D.O_PITCH_DEG]
    assert -12.0 < pitch_deg < 0.0, pitch_deg  # nose down, the tips in the ground
    assert rpm_before > 2000.0 and int(x[S.STATUS]) & S.STATUS_PROP_STRIKE
    assert "propeller strike: the engine stopped" in S.status_text(x[S.STATUS])
    fleet(sim).u[0, C.U_STARTER] = 1.0
    for _ in range(round(2.0 / DT_S)):
        sim.step(1)
        assert out(sim)[D.O_RPM] == 0.0 and x[mode] == P.MODE_STOPPED_STRUCK
    o = out(sim)
    assert abs(o[D.O_ROLL_DEG]) < 20.0 and o[D.O_PITCH_DEG] > -20.0, (
        o[D.O_ROLL_DEG],
        o[D.O_PITCH_DEG],
    )
    assert np.isfinite(x).all()


@pytest.mark.parametrize(
    "drop_m, omega_scale, struck",
    [(0.0, 1.0, False), (0.15, 1.0, False), (0.35, 1.0, True), (0.35, 0.0, False)],
)
def test_the_turning_propellers_disc_in_the_ground_is_a_strike(
    tmp_path, drop_m, omega_scale, struck
):
    """Parked, the C172's blade tips clear the ground by about 0.24 m: lowered 0.15 m
    they still clear it, lowered 0.35 m the turning disc is in the ground (a strike); a
    propeller at rest is not struck."""
    from sitl.physics import propulsion as P

    sim = make_sim(tmp_path, "touch", ON_GROUND, "throttle = 0.5")
    fl = fleet(sim)
    x = fl.x[0].copy()
    assert x[S.ENGINE + P.EC_OMEGA_RADPS] > 0.0
    x[S.POS + 2] += drop_m  # flat Earth: POS is local NED, down +
    x[S.ENGINE + P.EC_OMEGA_RADPS] *= omega_scale
    status = D.systems_update(x, fl.u[0], fl.model, sim.env, DT_S)
    assert (x[S.ENGINE_MODE + P.ED_MODE] == P.MODE_STOPPED_STRUCK) == struck
    assert (status == S.STATUS_PROP_STRIKE) == struck
    if struck:
        assert x[S.ENGINE + P.EC_OMEGA_RADPS] == 0.0


def test_disc_clearance_is_the_lowest_point_of_the_disc():
    """Hand cases on level ground (the plane through the origin, normal up): a disc of
    radius 1 with its centre 3 m up is 2 m clear with a horizontal shaft, 3 m with a
    vertical one, 3 - sin(30 deg) m with the shaft 30 deg from the vertical (the disc tilted
    30 deg)."""
    ground = np.zeros((1, G.N_GROUND_FIELDS))
    ground[0, G.GR_NORMAL_N : G.GR_NORMAL_N + 3] = (0.0, 0.0, -1.0)
    eye = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    pos, cg, hub = (0.0, 0.0, -3.0), (0.0, 0.0, 0.0), np.zeros(3)
    for axis, want in (
        ((1.0, 0.0, 0.0), 2.0),
        ((0.0, 0.0, 1.0), 3.0),
        (
            (math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0))),
            3.0 - math.sin(math.radians(30.0)),
        ),
    ):
        got = G.disc_clearance_m(hub, np.array(axis), 1.0, pos, eye, cg, 0.0, ground, 0)
        assert got == pytest.approx(want, abs=1e-12), axis


def test_no_strike_while_settling_on_the_gear(tmp_path):
    """A PA-28 that starts on the runway in a 5 m/s crosswind and light turbulence: its
    settling before t = 0 starts level, the propeller's disc in the ground (the PA-28
    parks 3.6 deg nose up with 0.14 m to spare); it is not a strike, and the settled
    airplane has its engine running and no settling bit left in its status."""
    from sitl.physics import propulsion as P

    sim = make_sim(
        tmp_path,
        "pa28_crosswind",
        'yaw_deg = 236.0\non_ground = true\nengine = "running"',
        "throttle = 0.0\nparking_brake = 1.0",
        wind="speed_mps = 5.0\nfrom_deg = 326.0",
        model="pa28",
        simulation="seed = 5",
        tables="[turbulence]\nw20_mps = 7.7",
    )
    x = fleet(sim).x[0]
    assert x[S.ENGINE_MODE + P.ED_MODE] == P.MODE_RUNNING
    assert not int(x[S.STATUS]) & (S.STATUS_SETTLING | S.STATUS_PROP_STRIKE)
    assert out(sim)[D.O_RPM] > 500.0
