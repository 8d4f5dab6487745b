"""Multipoint (strip) aerodynamics, sitl.physics.aero.multipoint (seed 3.2, eq. 61-62).

- basic strip theory: a uniform wing's lift slope and roll damping (-a/6);
- frames and the deflection sign conventions on the C172 set;
- the C172 set reproduces the single-point model's (vehicles/c172.toml) C_L_alpha and
  C_m_alpha (5 %) and C_l_p in a steady roll (10 %);
- a spin: the outer wing half (left for r > 0) has the higher airspeed and more lift;
- M = 1 and M = 16 strips agree (2 %) at zero rates;
- the analytic strips of eq. 61-62 agree with the strip integral, the difference
  shrinking as the third power of the rate;
- finite, bounded forces at 90 deg, 180 deg and at rest;
- compiled and interpreted (NUMBA_DISABLE_JIT=1) agree to 1e-12;
- loader errors name the file, the key and the value.

C172_SURFACES_TOML is the surface set of /tmp/c172_multipoint_surfaces.toml (built from
the single-point model; its header says how). It moves to vehicles/c172_multipoint.toml
once the vehicle loader reads [[aerodynamics.surfaces]].
"""

import json
import math
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from conftest import run_interpreted

from sitl.physics.aero import multipoint as mp
from sitl.runtime.config import ConfigError, Section

ROOT = Path(__file__).resolve().parent.parent
NO_DEFLECTION = (0.0, 0.0, 0.0, 0.0)
RHO = 1.1

C172_SURFACES_TOML = r"""
# Cessna 172P multipoint surface set (seed 3.2), built from the single-point
# polynomial model vehicles/c172.toml. Paste under [aerodynamics] of a vehicle file
# (vehicles/c172_multipoint.toml) once vehicles/vehicle_file.py reads it through
# sitl.physics.aero.multipoint.load_multipoint; keys are documented there.
#
# Positions: body FRD metres from the body reference point, which in c172.toml is
# JSBSim's loaded CG; the airplane's centre line is at y = +0.0340 m (the CG is 1.34 in
# left of it). Moments come out about the body reference point.
#
# Geometry (JSBSim c172p metrics, /tmp/jsbsim_extract.md 1.1, unless "assumed"):
# - wing: S = 174 ft^2, b = 35.8 ft; two halves, rectangular with chord S/b (so the
#   strips have exactly the reference area), quarter-chord line through AERORP
#   (assumed: JSBSim's AERORP is the wing's quarter chord), 8 strips each; flaps on
#   span fraction 0.1..0.5, ailerons on 0.5..0.93 (assumed C172 layout);
# - htail: 21.9 ft^2 at 15.7 ft (htailarm) behind AERORP; span 3.45 m (assumed), so
#   chord 0.590 m, aspect ratio 5.85; root 0.25 m below the CG (assumed); elevator on
#   the whole span; 4 strips each half;
# - fin: 16.5 ft^2, at the htail's x, root at CG height, 1.37 m tall (assumed), span
#   up; rudder on the whole fin; 2 strips;
# - fuselage: a forebody (nose to the cabin, diameter 0.5 -> 1.15 m, Munk factor 0.9)
#   and an afterbody (cabin to tail, 1.15 -> 0.25 m, no Munk force: separated flow),
#   cross-flow drag 1.2; 2 + 4 strips (assumed dimensions).
# JSBSim's htail and vtail numbers are not used by any of its aero functions, so they
# need not agree with its derivatives; the efficiencies below absorb the difference.
#
# Section curves:
# - wing lift: the single-point C_L(alpha) (CLwbh fit) on its fit range -0.09..0.28
#   rad (alpha_poly_deg), with C0, C1, C2 shifted by the calibration (the tail's and
#   the fuselage's share); continued linearly below -0.09 rad down to the stall limit
#   -0.26 rad (so that full aileron at low alpha stays unstalled); flat plate (c_N 1.2)
#   past the stall limits -0.26 / +0.28 rad;
# - wing drag: the single-point C_D(alpha) (flap 0) with its constant replaced by a
#   profile drag of 0.009 (the fuselage's cd0 makes up C_D0) and its alpha^2 term
#   calibrated; c_m = -0.05 (NACA 2412-like). The single-point C_D fit starts at
#   -0.0873 rad, so the wing uses [-0.09, 0.28] for all three polynomials;
# - tails: symmetric, c_l = a alpha with a from Helmbold's formula
#   2 pi A / (2 + sqrt(A^2 + 4)): htail A = 5.85 -> 4.4922/rad; fin effective
#   A = 1.55 x geometric = 1.90 (end plates) -> 2.5066/rad; drag 0.008 +
#   a^2 alpha^2 / (pi 0.8 A).
#
# Calibration: the 17 numbers below were solved together (Newton's method on the
# kernel sitl.physics.aero.multipoint.multipoint_forces itself, finite differences, V = 50 m/s)
# so that the multipoint model reproduces these single-point values
# (moments about AERORP, rates b/2V and c/2V, zero rates and controls unless stated):
#
#   wing dC0             +0.050998  added to the wing section C0 (tail share)
#   wing dC1             -0.610370  added to the wing section C1 (tail and forebody share)
#   wing tip_loss        +1.108934  tip_loss of both wing halves
#   htail efficiency     +1.345036  efficiency (q ratio) of both htail halves
#   downwash gradient    +0.237711  htail downwash_gradient; eps0 = gradient * C0_w / C1_w
#   htail incidence rad  -0.049228  incidence of both htail halves
#   fin efficiency       +0.655185  efficiency of the fin
#   dihedral rad         +0.117862  effective wing dihedral (in span_direction)
#   tau elevator         +0.462123  elevator effectiveness
#   tau aileron          +0.528540  aileron effectiveness
#   tau rudder           +0.629592  rudder effectiveness
#   tau flap             +0.327030  flap effectiveness
#   flap dcm per rad     -0.735981  flap cm_per_rad
#   fuselage cd0         +0.061391  cd0 of both fuselage elements
#   wing dC2             -0.414045  added to the wing section C2
#   wing D2              +2.978213  alpha^2 coefficient of the wing section drag
#   flap cd per rad2     +0.617187  flap cd_per_rad2
#
#   target                                                single     multi
#   C_L at alpha 0 (CLwbh)                               +0.2456   +0.2456
#   dC_L/dalpha at alpha 0                               +5.2826   +5.2826
#   C_l / (p b/2V) at p b/2V = 0.05, alpha 3 deg         -0.4840   -0.4840
#   dC_m/dalpha at alpha 0 (about AERORP)                -1.8000   -1.8000
#   C_m_q + C_m_alphadot (c/2V): short-period damping   -19.6700  -19.6700
#   C_m at alpha 0                                       +0.1000   +0.1000
#   dC_n/dbeta                                           +0.0587   +0.0587
#   dC_l/dbeta                                           -0.0923   -0.0923
#   dC_m/d(elevator)                                     -1.1220   -1.1220
#   dC_l/d(aileron)                                      +0.2290   +0.2290
#   dC_n/d(rudder)                                       -0.0430   -0.0430
#   Delta C_L, flap 20 deg                               +0.2971   +0.2971
#   Delta C_m, flap 20 deg                               -0.0971   -0.0971
#   Delta C_D, flap 20 deg                               +0.0319   +0.0319
#   C_D at alpha 0                                       +0.0315   +0.0315
#   C_L at alpha 0.15 rad                                +1.0491   +1.0491
#   C_D at alpha 0.1 rad                                 +0.0809   +0.0809
#   max |C_L(alpha) multipoint - single-point| on [-0.09, 0.26] rad: 0.0057
#   max |C_D(alpha) multipoint - single-point| on [-0.09, 0.26] rad: 0.0162
#
# How: C_L_alpha is set by the wing section slope (dC1) given the tail; C_m_alpha and
# the short-period damping sum by the htail efficiency and the downwash gradient
# together (C_m_alpha ~ -a_h eta V_h (1 - d eps/d alpha), C_m_q + C_m_alphadot ~
# -2 a_h eta V_h (l_h/c)(1 + d eps/d alpha)); the textbook gradient 2 C_L_alpha_w /
# (pi A) = 0.42 would need eta = 1.8 and give C_m_q + C_m_alphadot = -30. The htail
# efficiency > 1 stands for a tail larger or more effective than JSBSim's 21.9 ft^2.
# C_l_p is set by the tip loss (t = 1.11: the lift loading falls parabolically to
# zero at 95 % of the semi-span): pure strip theory with uniform loading would give
# C_l_p = -C_L_alpha,w / 6 = -0.8; the finite wing's induced flow, which strips do not
# see, is what the tip loss stands for. C_l_beta is set by an effective dihedral
# (6.8 deg; geometric 1.7 deg, the rest is the high-wing effect strips do not see).
# The flap is calibrated at its 20 deg detent (JSBSim's flap increments saturate;
# the flap's Delta alpha is linear), with stall_shift 0.15 (at full flap the flapped
# strips stall about 1.5 deg earlier, their c_l,max is higher).
#
# Not calibrated, for comparison (single-point / multipoint):
#   C_L_q (c/2V)             +3.9000   +4.3070
#   C_L_alphadot             +1.7000   +1.1614
#   C_m_q                   -12.4000  -15.9240
#   C_m_alphadot             -7.2700   -3.7460
#   C_L_de                   +0.4300   +0.3516
#   C_Y_beta                 -0.3926   -0.3371
#   C_Y_dr                   +0.1870   +0.0981
#   C_l_dr                   +0.0147   +0.0012
#   C_n_da                   -0.0053   -0.0210
#   C_n_p (alpha 3 deg)      -0.0278   +0.0177
#   C_n_r                    -0.0937   -0.0688
#   C_l_r (alpha 0)          +0.1019   +0.0547
#   C_Y_p (alpha 0)          -0.0895   -0.2186
#   C_Y_r (alpha 0)          +0.2250   +0.1433
#   C_l_p (alpha 0)          -0.4840   -0.4430
#   C_l_p (alpha 8 deg)      -0.4840   -0.4011
# C_n_p has the wrong sign: strip theory has no induced (lifting-line) flow, so the
# yaw in roll is the lift tilt minus the section drag change, plus the fin; C_Y_p is
# large because the effective dihedral tilts the roll-induced lift sideways. JSBSim's
# C_m_de / C_L_de and C_n_dr / C_Y_dr imply tail arms of 3.9 m and 2.5 m, not the
# 4.8 m of its own geometry: the controls were calibrated on the moments.

[[aerodynamics.surfaces]]
name = "wing_right"
root_m = [-0.0275076595744682, 0.0340468085106383, -0.5501802127659574]
span_direction = [0.0, 0.9930623135726538, -0.11758929101635152]
span_m = 5.45592
chord_root_m = 1.4814301675977655
chord_tip_m = 1.4814301675977655
cl_poly_rad = [
    0.2965608874561434,
    4.672277382017837,
    5.221620622434089,
    8.498870667928339,
    -455.3488406222261,
    1134.2830646296316,
]
cd_poly_rad = [
    0.009,
    0.2218468486977073,
    2.97821286015047,
    1.749238997674627,
    -67.62286120720142,
    147.26692394726467,
]
cm_poly_rad = [-0.05]
alpha_stall_deg = [-14.896902673401405, 16.04281826366305]
alpha_poly_deg = [-5.156620156177409, 16.04281826366305]
stall_blend_deg = 8.0
tip_loss = 1.1089335499554736
strips = 8

[[aerodynamics.surfaces.controls]]
control = "flap"
effectiveness = 0.3270302457618254
sign = 1
span_fraction = [0.1, 0.5]
cm_per_rad = -0.7359809113803965
stall_shift = 0.15
cd_per_rad2 = 0.6171872497078635

[[aerodynamics.surfaces.controls]]
control = "aileron_right"
effectiveness = 0.5285397085075924
sign = 1
span_fraction = [0.5, 0.93]

[[aerodynamics.surfaces]]
name = "wing_left"
root_m = [-0.0275076595744682, 0.0340468085106383, -0.5501802127659574]
span_direction = [0.0, -0.9930623135726538, -0.11758929101635152]
span_m = 5.45592
chord_root_m = 1.4814301675977655
chord_tip_m = 1.4814301675977655
cl_poly_rad = [
    0.2965608874561434,
    4.672277382017837,
    5.221620622434089,
    8.498870667928339,
    -455.3488406222261,
    1134.2830646296316,
]
cd_poly_rad = [
    0.009,
    0.2218468486977073,
    2.97821286015047,
    1.749238997674627,
    -67.62286120720142,
    147.26692394726467,
]
cm_poly_rad = [-0.05]
alpha_stall_deg = [-14.896902673401405, 16.04281826366305]
alpha_poly_deg = [-5.156620156177409, 16.04281826366305]
stall_blend_deg = 8.0
tip_loss = 1.1089335499554736
strips = 8

[[aerodynamics.surfaces.controls]]
control = "flap"
effectiveness = 0.3270302457618254
sign = 1
span_fraction = [0.1, 0.5]
cm_per_rad = -0.7359809113803965
stall_shift = 0.15
cd_per_rad2 = 0.6171872497078635

[[aerodynamics.surfaces.controls]]
control = "aileron_left"
effectiveness = 0.5285397085075924
sign = 1
span_fraction = [0.5, 0.93]

[[aerodynamics.surfaces]]
name = "htail_right"
root_m = [-4.812867659574468, 0.0340468085106383, 0.25]
span_direction = [0.0, 1.0, 0.0]
span_m = 1.725
chord_root_m = 0.5897323420289855
incidence_deg = -2.820580961846795
cl_poly_rad = [0.0, 4.492166665313935]
cd_poly_rad = [0.008, 0.0, 1.372485335183861]
alpha_stall_deg = [-15.0, 15.0]
efficiency = 1.345035816241111
strips = 4
downwash_eps0_deg = 0.8644835139123821
downwash_gradient = 0.23771075331776173
downwash_lag_m = 4.78536
downwash_alpha_max_deg = 16.04281826366305

[[aerodynamics.surfaces.controls]]
control = "elevator"
effectiveness = 0.46212287197729063
sign = 1

[[aerodynamics.surfaces]]
name = "htail_left"
root_m = [-4.812867659574468, 0.0340468085106383, 0.25]
span_direction = [0.0, -1.0, 0.0]
span_m = 1.725
chord_root_m = 0.5897323420289855
incidence_deg = -2.820580961846795
cl_poly_rad = [0.0, 4.492166665313935]
cd_poly_rad = [0.008, 0.0, 1.372485335183861]
alpha_stall_deg = [-15.0, 15.0]
efficiency = 1.345035816241111
strips = 4
downwash_eps0_deg = 0.8644835139123821
downwash_gradient = 0.23771075331776173
downwash_lag_m = 4.78536
downwash_alpha_max_deg = 16.04281826366305

[[aerodynamics.surfaces.controls]]
control = "elevator"
effectiveness = 0.46212287197729063
sign = 1

[[aerodynamics.surfaces]]
name = "fin"
root_m = [-4.812867659574468, 0.0340468085106383, 0.0]
span_direction = [0.0, 0.0, -1.0]
span_m = 1.37
chord_root_m = 1.1189052262773722
cl_poly_rad = [0.0, 2.506648711232842]
cd_poly_rad = [0.008, 0.0, 1.3173104206207777]
alpha_stall_deg = [-18.0, 18.0]
efficiency = 0.6551854855582772
strips = 2

[[aerodynamics.surfaces.controls]]
control = "rudder"
effectiveness = 0.6295922755682559
sign = -1

[[aerodynamics.surfaces]]
name = "fuselage_fore"
kind = "body"
root_m = [2.2, 0.0340468085106383, 0.2]
axis = [-1.0, 0.0, 0.0]
length_m = 1.5
diameter_start_m = 0.5
diameter_end_m = 1.15
cd0 = 0.061390791990111694
cd_crossflow = 1.2
munk_factor = 0.9
strips = 2

[[aerodynamics.surfaces]]
name = "fuselage_aft"
kind = "body"
root_m = [0.7, 0.0340468085106383, 0.05]
axis = [-1.0, 0.0, 0.0]
length_m = 5.9
diameter_start_m = 1.15
diameter_end_m = 0.25
cd0 = 0.061390791990111694
cd_crossflow = 1.2
munk_factor = 0.0
strips = 4
"""


# ----------------------------------------------------------------------------- helpers
def _load_text(text, file="c172_multipoint_surfaces.toml"):
    sec = Section(tomllib.loads("[aerodynamics]\n" + text), file).section("aerodynamics")
    surfaces, names = mp.load_multipoint(sec)
    sec.close()
    return surfaces, names


@pytest.fixture(scope="module")
def c172():
    surfaces, names = _load_text(C172_SURFACES_TOML)
    return surfaces, names


def _single_point():
    """Reference geometry and the derivatives the multipoint set was calibrated on."""
    with open(ROOT / "vehicles" / "c172.toml", "rb") as f:
        data = tomllib.load(f)
    ref = data["reference"]
    coef = {}
    for t in data["aerodynamics"]["terms"]:
        key = (t["output"], tuple(t["factors"]))
        coef[key] = coef.get(key, 0.0) + t["coef"]
    return {
        "S": ref["wing_area_m2"],
        "b": ref["span_m"],
        "c": ref["chord_m"],
        "aerorp": np.array(ref["aero_reference_m"]),
        "C_L_alpha": coef[("C_L", ("alpha",))],
        "C_m_alpha": coef[("C_m", ("alpha",))],
        "C_l_p": coef[("C_l", ("p",))],
    }


SP = _single_point()


def _v_air(v_mps, alpha_rad, beta_rad=0.0):
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    cb, sb = math.cos(beta_rad), math.sin(beta_rad)
    return (v_mps * ca * cb, v_mps * sb, v_mps * sa * cb)


def _coefficients(surfaces, v_mps, alpha_rad, beta_rad=0.0, omega_b=(0.0, 0.0, 0.0), defl=None):
    """(C_L, C_D, C_Y, C_l, C_m, C_n): wind-axis lift and drag, body side force, body
    moments about the single-point model's AERORP."""
    f = mp.multipoint_forces(
        _v_air(v_mps, alpha_rad, beta_rad),
        omega_b,
        RHO,
        NO_DEFLECTION if defl is None else defl,
        0.0,
        surfaces,
    )
    force = np.array(f[:3])
    moment = np.array(f[3:]) - np.cross(SP["aerorp"], force)
    qs = 0.5 * RHO * v_mps * v_mps * SP["S"]
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    return (
        (force[0] * sa - force[2] * ca) / qs,
        -(force[0] * ca + force[2] * sa) / qs,
        force[1] / qs,
        moment[0] / (qs * SP["b"]),
        moment[1] / (qs * SP["c"]),
        moment[2] / (qs * SP["b"]),
    )


def _index(names, name):
    return names.index(name)


# ------------------------------------------------------------------- basic strip theory
def _uniform_wing(a_per_rad, strips, tip_loss=0.0, half_span_m=5.0, chord_m=1.0):
    rows = [
        mp.lifting_row(
            (0.0, 0.0, 0.0),
            (0.0, side, 0.0),
            half_span_m,
            chord_m,
            cl=(0.0, a_per_rad),
            strips=strips,
            tip_loss=tip_loss,
        )
        for side in (1.0, -1.0)
    ]
    return np.array(rows)


def test_uniform_strip_wing_lift_slope_and_roll_damping():
    """Strip theory of a rectangular wing with section slope a: C_L_alpha = a and, with
    uniform loading, C_l_p = -a/6 (pb/2V); with the parabolic tip loss t = 1, -a/10."""
    a, v = 5.0, 50.0
    half_span, chord = 5.0, 1.0
    s, b = 2 * half_span * chord, 2 * half_span
    qs = 0.5 * RHO * v * v * s
    for tip_loss, ratio in ((0.0, 1.0 / 6.0), (1.0, 0.1)):
        wing = _uniform_wing(a, 200, tip_loss, half_span, chord)
        h = 0.002
        lift = [
            -mp.multipoint_forces(_v_air(v, x), (0.0, 0.0, 0.0), RHO, NO_DEFLECTION, 0.0, wing)[2]
            for x in (-h, h)
        ]
        assert (lift[1] - lift[0]) / (2 * h) / qs == pytest.approx(a, rel=1e-4)
        p_hat = 0.01
        f = mp.multipoint_forces(
            (v, 0.0, 0.0), (p_hat * 2 * v / b, 0.0, 0.0), RHO, NO_DEFLECTION, 0.0, wing
        )
        assert f[3] / (qs * b) / p_hat == pytest.approx(-a * ratio, rel=2e-3)


def test_strip_forces_act_at_the_loading_centroid():
    """One half wing at uniform alpha: the rolling moment about its root is its lift
    times the centroid of the loading c f, the same for 1 and 16 strips; tapered, with
    the parabolic tip loss t = 1 (c = 1.5 - 0.5 s, f ~ 1 - s^2: centroid 0.3478 L)."""
    span = 4.0
    cr, ct = 1.5, 1.0
    P = np.polynomial.Polynomial
    cf = P([cr, ct - cr]) * P([1.0, 0.0, -1.0])
    centroid = (cf * P([0.0, 1.0])).integ()(1.0) / cf.integ()(1.0) * span
    moments = []
    for strips in (1, 16):
        row = mp.lifting_row(
            (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), span, cr, ct, tip_loss=1.0, strips=strips
        )
        f = mp.multipoint_forces(
            _v_air(30.0, 0.08), (0.0, 0.0, 0.0), RHO, NO_DEFLECTION, 0.0, np.array([row])
        )
        assert f[3] == pytest.approx(f[2] * centroid, rel=1e-9)  # mx = y fz
        moments.append(f[3])
    assert moments[0] == pytest.approx(moments[1], rel=1e-12)


# ---------------------------------------------------------------------- frames, signs
def test_surface_frames():
    """Both halves of a flat wing have their normal down (body +z); a fin with its span
    up has it to the right; positive incidence puts the leading edge up."""
    right = mp.lifting_row((0, 0, 0), (0, 1, 0), 1.0, 1.0, incidence_rad=0.1)
    left = mp.lifting_row((0, 0, 0), (0, -1, 0), 1.0, 1.0, incidence_rad=0.1)
    fin = mp.lifting_row((0, 0, 0), (0, 0, -1), 1.0, 1.0)
    n = slice(mp.F_NORMAL_B, mp.F_NORMAL_B + 3)
    xc = slice(mp.F_CHORD_AXIS_B, mp.F_CHORD_AXIS_B + 3)
    for row in (right, left):
        assert row[n] == pytest.approx([math.sin(0.1), 0.0, math.cos(0.1)])
        assert row[xc] == pytest.approx([math.cos(0.1), 0.0, -math.sin(0.1)])  # LE up
    assert fin[n] == pytest.approx([0.0, 1.0, 0.0])
    # Local alpha of a wing strip = body alpha + incidence; of the fin = sideslip.
    surf = np.array([right, fin])
    alpha = mp.strip_air(_v_air(30.0, 0.05, 0.02), (0.0, 0.0, 0.0), 0.0, surf, 0, 0)[4]
    assert alpha == pytest.approx(0.15, abs=1e-3)
    beta_fin = mp.strip_air(_v_air(30.0, 0.05, 0.02), (0.0, 0.0, 0.0), 0.0, surf, 1, 0)[4]
    assert beta_fin == pytest.approx(
        math.atan2(30 * math.sin(0.02), 30 * math.cos(0.02) * math.cos(0.05))
    )


def test_deflection_sign_conventions(c172):
    """The vehicle's conventions (vehicles/c172.toml): elevator + = trailing edge down
    (nose down), aileron + = left aileron down (roll right), rudder + = trailing edge
    left (side force right, nose left), flap + = down (more lift)."""
    surf, _ = c172
    v, a = 50.0, 0.03
    base = _coefficients(surf, v, a)
    d = 0.05
    de = _coefficients(surf, v, a, defl=(d, 0.0, 0.0, 0.0))
    da = _coefficients(surf, v, a, defl=(0.0, d, 0.0, 0.0))
    dr = _coefficients(surf, v, a, defl=(0.0, 0.0, d, 0.0))
    df = _coefficients(surf, v, a, defl=(0.0, 0.0, 0.0, d))
    assert de[4] < base[4] - 0.03 and de[0] > base[0]
    assert da[3] > base[3] + 0.005
    assert dr[2] > base[2] and dr[5] < base[5] - 0.001
    assert df[0] > base[0] + 0.03
    # Symmetric airplane, symmetric flow: no side force, rolling or yawing moment.
    assert abs(base[2]) < 1e-12 and abs(base[3]) < 1e-12 and abs(base[5]) < 1e-12


# ------------------------------------------------------------------------ calibration
def test_c172_lift_and_pitch_slopes_match_single_point(c172):
    """Zero rates, small alpha: dC_L/dalpha and dC_m/dalpha (about AERORP) within 5 % of
    the single-point model's."""
    surf, _ = c172
    h = 0.01
    lo = _coefficients(surf, 50.0, -h)
    hi = _coefficients(surf, 50.0, h)
    cla = (hi[0] - lo[0]) / (2 * h)
    cma = (hi[4] - lo[4]) / (2 * h)
    assert cla == pytest.approx(SP["C_L_alpha"], rel=0.05)
    assert cma == pytest.approx(SP["C_m_alpha"], rel=0.05)


def test_c172_steady_roll_damping(c172):
    """p b/2V = 0.05 at 50 m/s, alpha 3 deg: C_l / (p b/2V) within 10 % of C_l_p."""
    surf, _ = c172
    v, p_hat = 50.0, 0.05
    p = p_hat * 2 * v / SP["b"]
    c_l = _coefficients(surf, v, math.radians(3.0), omega_b=(p, 0.0, 0.0))[3]
    assert c_l / p_hat == pytest.approx(SP["C_l_p"], rel=0.10)
    # damping, not a constant offset: at p = 0 the rolling moment vanishes
    assert abs(_coefficients(surf, v, math.radians(3.0))[3]) < 1e-12


def test_spin_outer_wing_faster_and_lifts_more(c172):
    """r = 1 rad/s (nose right) at 30 m/s, alpha 20 deg: omega x r = (-r y, ., .) so the
    LEFT half (y < 0) is the outer one: higher local airspeed, and more lift."""
    surf, names = c172
    v_b = _v_air(30.0, math.radians(20.0))
    omega = (0.0, 0.0, 1.0)
    right, left = _index(names, "wing_right"), _index(names, "wing_left")
    m = int(surf[right, mp.F_N_STRIPS])
    tip_r = mp.strip_air(v_b, omega, 0.0, surf, right, m - 1)
    tip_l = mp.strip_air(v_b, omega, 0.0, surf, left, m - 1)
    root_l = mp.strip_air(v_b, omega, 0.0, surf, left, 0)
    assert tip_l[1] < 0.0 < tip_r[1]  # the left tip really is on the left
    assert tip_l[3] > root_l[3] > tip_r[3]  # airspeed grows outward on the left
    # the in-plane speed difference is about r (y_r - y_l) cos(alpha)
    assert 0.8 < (tip_l[3] - tip_r[3]) / (1.0 * (tip_r[1] - tip_l[1])) < 1.0
    assert tip_l[4] < tip_r[4]  # the outer tip has the lower alpha (nearer unstalled)

    def lift(i):
        f = mp.multipoint_forces(v_b, omega, RHO, NO_DEFLECTION, 0.0, surf[i : i + 1])
        a = math.radians(20.0)
        return f[0] * math.sin(a) - f[2] * math.cos(a)

    assert lift(left) > 1.1 * lift(right) > 0.0


def test_one_strip_and_sixteen_strips_agree_at_zero_rates(c172):
    """M = 1 (one model per surface) vs M = 16: total lift within 2 % at zero rates, also
    with small deflections of the part-span flap and aileron (large ones are not
    linear enough for one strip to average them)."""
    surf, _ = c172
    one, many = surf.copy(), surf.copy()
    one[:, mp.F_N_STRIPS] = 1
    many[:, mp.F_N_STRIPS] = 16
    for alpha_deg in (0.0, 2.0, 6.0, 10.0, 14.0):
        for defl in (NO_DEFLECTION, (0.05, 0.05, 0.05, 0.1)):
            lift = [
                _coefficients(s, 50.0, math.radians(alpha_deg), defl=defl)[0] for s in (one, many)
            ]
            assert lift[0] == pytest.approx(lift[1], rel=0.02), (alpha_deg, defl)
    # With rates the strips do matter; 16 and 64 strips converge.
    finer = surf.copy()
    finer[:, mp.F_N_STRIPS] = 64
    omega = (0.4, 0.1, 0.3)
    c16 = _coefficients(many, 40.0, 0.05, 0.02, omega)
    c64 = _coefficients(finer, 40.0, 0.05, 0.02, omega)
    assert c16[0] == pytest.approx(c64[0], rel=2e-3)
    assert c16[3] == pytest.approx(c64[3], rel=1e-2)


# ------------------------------------------------------------------- eq. 61-62 strips
def _exact_strip_integral(row, v_b, omega, coefs, n=200):
    """Z = integral of c_z(alpha(y)) q(y) c(y) f(y) dy with the exact alpha(y) (Gauss-
    Legendre, numpy, independent of the kernels)."""
    span, t = row[mp.F_SPAN_M], row[mp.F_TIP_LOSS]
    y_max = span / math.sqrt(t) if t > 1.0 else span
    xg, wg = np.polynomial.legendre.leggauss(n)
    y, w = 0.5 * y_max * (xg + 1.0), 0.5 * y_max * wg
    r = row[mp.F_ROOT_B_M : mp.F_ROOT_B_M + 3] + y[:, None] * row[mp.F_SPAN_B : mp.F_SPAN_B + 3]
    v = np.array(v_b) + np.cross(np.array(omega), r)
    u = v @ row[mp.F_CHORD_AXIS_B : mp.F_CHORD_AXIS_B + 3]
    ww = v @ row[mp.F_NORMAL_B : mp.F_NORMAL_B + 3]
    alpha = np.arctan2(ww, u)
    q = 0.5 * RHO * row[mp.F_EFFICIENCY] * (u * u + ww * ww)
    c = row[mp.F_CHORD_ROOT_M] + (row[mp.F_CHORD_TIP_M] - row[mp.F_CHORD_ROOT_M]) * y / span
    f = row[mp.F_LOADING_NORM] * (1.0 - t * (y / span) ** 2)
    return float(np.sum(w * np.polynomial.polynomial.polyval(alpha, coefs) * q * c * f))


def test_analytic_strip_matches_strip_integral_to_third_order(c172):
    """Eq. 62 with the k_i of strip_k against the exact strip integral of eq. 61 for the
    same C_i (the C172 wing section polynomial), on the right wing half (tip loss
    included), for rates (p, q, r) scaled by 1, 1/2, 1/4, 1/8: the relative difference
    shrinks by about 8 per halving (alpha(y) truncated after y^2)."""
    surf, names = c172
    i = _index(names, "wing_right")
    coefs = surf[i, mp.F_CL : mp.F_CL + mp.N_POLY]
    v_b = _v_air(40.0, math.radians(5.0), math.radians(2.0))
    errors = []
    for scale in (1.0, 0.5, 0.25, 0.125):
        omega = (0.5 * scale, 0.2 * scale, 0.4 * scale)
        k = mp.surface_k(v_b, omega, RHO, 0.0, surf, i)
        z = mp.strip_z(coefs, k)
        exact = _exact_strip_integral(surf[i], v_b, omega, coefs)
        errors.append(abs(z - exact) / abs(exact))
    assert errors[0] < 1e-4
    for big, small in zip(errors, errors[1:], strict=False):
        assert small < 0.2 * big
    # at zero rates the Taylor form is exact
    k0 = mp.surface_k(v_b, (0.0, 0.0, 0.0), RHO, 0.0, surf, i)
    exact0 = _exact_strip_integral(surf[i], v_b, (0.0, 0.0, 0.0), coefs)
    assert mp.strip_z(coefs, k0) == pytest.approx(exact0, rel=1e-12)


def test_strip_taylor_derivatives_are_those_of_the_local_flow(c172):
    """alpha', alpha'', q', q'' of strip_taylor against finite differences of strip_air
    along the span."""
    surf, names = c172
    i = _index(names, "wing_left")
    v_b = _v_air(35.0, 0.1, -0.05)
    omega = (0.6, -0.2, 0.5)
    a0, a1, a2, q0, q1, q2 = mp.strip_taylor(v_b, omega, RHO, 0.0, surf, i)
    one = surf[i : i + 1].copy()
    one[0, mp.F_TIP_LOSS] = 0.0
    span = one[0, mp.F_SPAN_M]
    h = 0.01
    vals = []
    for y in (-h, 0.0, h):
        # a single strip of width 2 |y| about the root is centred at |y|: use a shifted root
        shifted = one.copy()
        shifted[0, mp.F_ROOT_B_M : mp.F_ROOT_B_M + 3] += (y - 0.5 * span) * one[
            0, mp.F_SPAN_B : mp.F_SPAN_B + 3
        ]
        shifted[0, mp.F_N_STRIPS] = 1
        _x, _y, _z, vp, alpha = mp.strip_air(v_b, omega, 0.0, shifted, 0, 0)
        vals.append((alpha, 0.5 * RHO * vp * vp))
    (am, qm), (ac, qc), (ap, qp) = vals
    assert ac == pytest.approx(a0, abs=1e-12) and qc == pytest.approx(q0, rel=1e-12)
    assert (ap - am) / (2 * h) == pytest.approx(a1, rel=1e-4)
    assert (ap - 2 * ac + am) / h**2 == pytest.approx(a2, rel=1e-3)
    assert (qp - qm) / (2 * h) == pytest.approx(q1, rel=1e-6)
    assert (qp - 2 * qc + qm) / h**2 == pytest.approx(q2, rel=1e-4)


def test_analytic_strip_matches_the_force_kernel():
    """With C_i fitted (least squares, as the identification would) to a section's
    normal-force coefficient c_z = -(c_l cos a + c_d sin a), eq. 62 gives the kernel's
    force along the surface normal (256 strips); the difference shrinks with the rate
    down to the fit's error."""
    row = mp.lifting_row(
        (-0.03, 0.03, -0.55),
        (0.0, math.cos(0.05), -math.sin(0.05)),
        5.46,
        1.6,
        1.1,
        incidence_rad=0.02,
        cl=(0.3, 5.0, -2.0),
        cd=(0.01, 0.0, 0.5),
        alpha_stall_rad=(-0.5, 0.5),
        strips=256,
    )
    surf = np.array([row])
    grid = np.linspace(0.05, 0.32, 200)
    c_z = []
    for a in grid:
        cl, cd, _cm = mp.section_coefficients(surf, 0, a)
        c_z.append(-(cl * math.cos(a) + cd * math.sin(a)))
    coefs = np.polynomial.polynomial.polyfit(grid, c_z, 5)
    normal = row[mp.F_NORMAL_B : mp.F_NORMAL_B + 3]
    v_b = _v_air(40.0, math.radians(5.0), math.radians(2.0))
    errors = []
    for scale in (1.0, 0.5, 0.25, 0.125):
        omega = (0.5 * scale, 0.2 * scale, 0.4 * scale)
        z = mp.strip_z(coefs, mp.surface_k(v_b, omega, RHO, 0.0, surf, 0))
        f = mp.multipoint_forces(v_b, omega, RHO, NO_DEFLECTION, 0.0, surf)
        z_kernel = float(np.dot(f[:3], normal))
        errors.append(abs(z - z_kernel) / abs(z_kernel))
    assert errors[0] < 2e-4
    assert errors[-1] < 1e-6
    for big, small in zip(errors, errors[1:], strict=False):
        assert small < 0.3 * big


# ------------------------------------------------------------------------ robustness
@pytest.mark.parametrize(
    "v_b",
    [
        (0.0, 0.0, 40.0),  # alpha 90 deg
        (-40.0, 0.0, 0.0),  # alpha 180 deg: flow from behind
        (0.0, 40.0, 0.0),  # beta 90 deg
        (-28.0, 5.0, -28.0),  # alpha -135 deg
        (0.0, 0.0, 0.0),  # at rest
    ],
)
@pytest.mark.parametrize("omega", [(0.0, 0.0, 0.0), (1.0, -0.5, 2.0)])
def test_forces_finite_and_bounded(c172, v_b, omega):
    surf, _ = c172
    defl = (0.3, -0.3, 0.25, 0.5)
    f = mp.multipoint_forces(v_b, omega, RHO, defl, 3.0, surf)
    assert all(math.isfinite(x) for x in f)
    # Bound: every strip at the fastest local speed with |coefficients| <= 3.
    r_max = 0.0
    area = 0.0
    for i in range(surf.shape[0]):
        root = surf[i, mp.F_ROOT_B_M : mp.F_ROOT_B_M + 3]
        tip = root + surf[i, mp.F_SPAN_M] * surf[i, mp.F_SPAN_B : mp.F_SPAN_B + 3]
        r_max = max(r_max, np.linalg.norm(root), np.linalg.norm(tip))
        area += surf[i, mp.F_SPAN_M] * max(surf[i, mp.F_CHORD_ROOT_M], surf[i, mp.F_CHORD_TIP_M])
    v_max = np.linalg.norm(v_b) + np.linalg.norm(omega) * r_max
    bound = 3.0 * 0.5 * RHO * v_max**2 * area
    assert np.linalg.norm(f[:3]) <= bound
    assert np.linalg.norm(f[3:]) <= bound * (r_max + 2.0)
    if v_b == (0.0, 0.0, 0.0) and omega == (0.0, 0.0, 0.0):
        assert f == (0.0,) * 6


def test_alpha_90_and_180_are_sensible(c172):
    """Broadside flow: large drag, little lift; flow from behind: small drag."""
    surf, _ = c172
    c90 = _coefficients(surf, 40.0, math.radians(90.0))
    c180 = _coefficients(surf, 40.0, math.radians(180.0))
    assert 1.0 < c90[1] < 3.0 and abs(c90[0]) < 0.3
    assert 0.0 < c180[1] < 0.2 and abs(c180[0]) < 0.3


# ---------------------------------------------------------------- compiled/interpreted
_INTERPRETED_SCRIPT = """
import json, sys, tomllib
from sitl.physics.aero import multipoint as mp
from sitl.runtime.config import Section
text = sys.stdin.read()
sec = Section(tomllib.loads("[aerodynamics]\\n" + text), "x").section("aerodynamics")
surf, names = mp.load_multipoint(sec)
out = []
for v, w, d, ad in json.loads(sys.argv[1]):
    res = list(mp.multipoint_forces(tuple(v), tuple(w), 1.1, tuple(d), ad, surf))
    for i in range(2):
        res += list(mp.strip_taylor(tuple(v), tuple(w), 1.1, ad, surf, i))
        res += list(mp.surface_k(tuple(v), tuple(w), 1.1, ad, surf, i))
        res += list(mp.strip_air(tuple(v), tuple(w), ad, surf, 2 + i, 1))
    out.append([float(x).hex() for x in res])
print(json.dumps(out))
"""

_CASES = [
    ([50.0, 0.0, 2.6], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], 0.0),
    ([45.0, 3.0, 8.0], [0.3, -0.1, 0.2], [0.05, -0.1, 0.08, 0.3], 0.4),
    ([28.0, -2.0, 10.0], [0.2, 0.1, 1.0], [-0.3, 0.25, -0.2, 0.0], -1.0),
    ([0.0, 0.0, 40.0], [1.0, 0.5, -2.0], [0.4, 0.3, 0.28, 0.52], 3.0),
    ([-40.0, 1.0, 0.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], 0.0),
]


@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="nothing compiled")
def test_compiled_equals_interpreted(c172):
    surf, _ = c172
    assert hasattr(mp.multipoint_forces, "py_func")
    proc = run_interpreted(
        "-W", "error", "-c", _INTERPRETED_SCRIPT, json.dumps(_CASES),
        input=C172_SURFACES_TOML, timeout=300,
    )  # fmt: skip
    interpreted = [[float.fromhex(x) for x in row] for row in json.loads(proc.stdout)]
    for (v, w, d, ad), ref in zip(_CASES, interpreted, strict=True):
        res = list(mp.multipoint_forces(tuple(v), tuple(w), 1.1, tuple(d), ad, surf))
        for i in range(2):
            res += list(mp.strip_taylor(tuple(v), tuple(w), 1.1, ad, surf, i))
            res += list(mp.surface_k(tuple(v), tuple(w), 1.1, ad, surf, i))
            res += list(mp.strip_air(tuple(v), tuple(w), ad, surf, 2 + i, 1))
        assert len(res) == len(ref)
        scale = max(1.0, max(abs(x) for x in ref[:6]))
        for k, (c, r) in enumerate(zip(res, ref, strict=True)):
            tol = 1e-12 * (scale if k < 6 else max(1.0, abs(r)))
            assert abs(c - r) <= tol, (v, w, k, c, r)


# ------------------------------------------------------------------------------ loader
_MINIMAL = """
[[aerodynamics.surfaces]]
name = "w"
root_m = [0.0, 0.0, 0.0]
span_direction = [0.0, 1.0, 0.0]
span_m = 5.0
chord_root_m = 1.5
"""


def test_loader_defaults_and_layout():
    surf, names = _load_text(_MINIMAL)
    assert names == ["w"] and surf.shape == (1, mp.N_SURF_FIELDS)
    row = surf[0]
    assert row[mp.F_CHORD_TIP_M] == 1.5 and row[mp.F_N_STRIPS] == 1
    assert row[mp.F_CL + 1] == pytest.approx(2 * math.pi)
    assert row[mp.F_ALPHA_STALL_HI_RAD] == pytest.approx(math.radians(15.0))
    assert row[mp.F_LOADING_NORM] == 1.0 and row[mp.F_EFFICIENCY] == 1.0


@pytest.mark.parametrize(
    "extra, key, fragment",
    [
        ("spann_m = 3.0\n", "aerodynamics.surfaces[0].spann_m", "unknown key"),
        ("strips = 0\n", "aerodynamics.surfaces[0].strips", "must be in"),
        ("cl_poly_rad = [0, 1, 2, 3, 4, 5, 6]\n", "aerodynamics.surfaces[0].cl_poly_rad", "1 to 6"),
        ("alpha_stall_deg = [10, -10]\n", "aerodynamics.surfaces[0].alpha_stall_deg", "lo < hi"),
        ('kind = "wing"\n', "aerodynamics.surfaces[0].kind", "expected one of"),
        (
            '[[aerodynamics.surfaces.controls]]\ncontrol = "spoiler"\n'
            "effectiveness = 0.5\nsign = 1\n",
            "aerodynamics.surfaces[0].controls[0].control",
            "expected one of",
        ),
        (
            '[[aerodynamics.surfaces.controls]]\ncontrol = "flap"\neffectiveness = 0.5\nsign = 2\n',
            "aerodynamics.surfaces[0].controls[0].sign",
            "+1 or -1",
        ),
    ],
)
def test_loader_errors_name_file_key_value(extra, key, fragment):
    head, tail = _MINIMAL.split("chord_root_m")
    text = _MINIMAL + extra if extra.startswith("[[") else head + extra + "chord_root_m" + tail
    with pytest.raises(ConfigError) as err:
        _load_text(text, file="bad.toml")
    assert err.value.file == "bad.toml"
    assert err.value.key == key
    assert fragment in str(err.value)


def test_loader_rejects_span_along_body_x_and_duplicates():
    bad = _MINIMAL.replace("[0.0, 1.0, 0.0]", "[1.0, 0.02, 0.0]")
    with pytest.raises(ConfigError, match="span_direction"):
        _load_text(bad)
    with pytest.raises(ConfigError, match="duplicate"):
        _load_text(_MINIMAL + _MINIMAL)


def test_vehicle_file_roll_damping_matches_single_point():
    """The shipped vehicles/c172_multipoint.toml, through the equations of motion: the
    roll-damping moment of a steady roll is within 10 % of the single-point C172's."""
    from sitl.physics import controls as C
    from sitl.physics import dynamics as D
    from sitl.physics import environment, frames
    from sitl.physics import state as S
    from sitl.runtime import vehicle_file

    env = environment.standard_env()

    def roll_moment(model, p_radps):
        x = np.zeros(S.NX)
        x[S.POS + 2] = -1000.0
        a = math.radians(3.0)
        x[S.VEL : S.VEL + 3] = (50.0 * math.cos(a), 0.0, 50.0 * math.sin(a))
        x[S.ATT : S.ATT + 4] = frames.euler_to_quat(0.0, a, 0.0)
        x[S.OMEGA] = p_radps
        dx, out = np.zeros(S.NX), np.zeros(D.N_OUT)
        D.evaluate(x, C.DEFAULTS.copy(), model, env, dx, out)
        return out[D.O_L_B_NM]

    p = 0.05 * 2.0 * 50.0 / 10.91184  # p b / 2V = 0.05
    single = vehicle_file.load("c172").model
    multi = vehicle_file.load("c172_multipoint").model
    assert multi.surfaces.shape[0] > 0 and single.surfaces.shape[0] == 0
    d_single = roll_moment(single, p) - roll_moment(single, 0.0)
    d_multi = roll_moment(multi, p) - roll_moment(multi, 0.0)
    print(f"\nroll damping moment: single-point {d_single:.1f} N m, multipoint {d_multi:.1f} N m")
    assert d_single < 0.0
    assert d_multi == pytest.approx(d_single, rel=0.10)
