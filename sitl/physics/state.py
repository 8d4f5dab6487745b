"""The vehicle state: one float64 row per vehicle, laid out by the named offsets below.

A fleet's state is an array ``x`` of shape (N, NX): vehicle first, then the fields.
The integrators advance the continuous block ``[0, N_CONT)``; the discrete block after
it is updated once per step (time, step counter, filter states, flags).

Continuous fields (seed 1.2.3):
- ``POS`` (3): CG position in the reference frame P, m. Flat Earth: local NED about the
  scenario origin. Round Earth: ECEF. Round Earth, spherical option: (r_m, lon_rad,
  lat_gc_rad), seed eq. 36-38.
- ``VEL`` (3): CG velocity relative to the Earth, body axes (u, v, w), m/s.
- ``ATT`` (4): attitude. Quaternion q_b2p, scalar first (default); Euler option (flat
  Earth only): (phi, theta, psi, 0) rad relative to local NED.
- ``OMEGA`` (3): body angular velocity relative to inertial space, body axes, rad/s.
- ``ENGINE`` (3): manifold pressure (Pa), shaft speed (rad/s), blade angle (rad); see
  ``sitl.physics.propulsion`` (``EC_*``).
- ``FUEL`` (4): fuel in each tank, kg (``sitl.physics.mass``).
- ``ELEVATOR_FREE`` (2): the elevator's deflection (rad) and rate (rad/s) when the
  vehicle flies stick-free (seed 1.2.4): the surface is a state driven by its hinge
  moment and the pilot's stick force; unused otherwise.

Discrete fields:
- ``TIME`` simulated time, s; ``STEP`` step counter (an integer held in a float);
  ``VEHICLE_ID`` the vehicle's stable id, which seeds its random streams;
  ``STATUS`` bit flags (see ``STATUS_*``); ``HAS_PREV`` 1 when the integrator's
  previous derivative is valid; ``FLAP_RAD`` the flap deflection, moving toward its
  command at the vehicle's rate; ``ALPHA_DOT_RADPS`` the rate of change of the angle of
  attack (seed eq. 99) from the previous step's derivatives, held over the step;
  ``AERO_OUTSIDE`` 1 while the aerodynamic model is outside its domain of accuracy;
  ``AERO_DOMAIN_VAR`` the variable id (``sitl.physics.aero.polynomial.VARIABLES``) of the latest
  excursion, -1 before any; ``AERO_DOMAIN_EVENTS`` the number of excursions so far (entering the
  outside counts once, however long it stays there); ``AERO_HOLD`` (9) the last
  in-domain coefficients (``sitl.physics.aero.polynomial.OUT_*``), for the "hold" policy;
  ``TURB`` the Dryden filter states; ``ENGINE_MODE`` and ``ENGINE_QS`` the engine's
  discrete state (``sitl.physics.propulsion.ED_*``); ``WOW`` and ``SCRAPE`` the bit masks of the
  contacts touching the ground and of the scrape points touching (bit k = contact k);
  ``SCRAPE_EVENTS`` the number of times a scrape point touched down; ``GEAR_POS`` the
  retractable gear's position, 0 up .. 1 down (always 1 for fixed gear); ``GEAR`` the
  static-friction anchors (``sitl.physics.gear``, N_GEAR_STATE_PER_CONTACT per contact, up to
  ``MAX_CONTACTS``).

The discrete slots of a derivative vector ``dx`` carry what one evaluation found for the
step to apply (``AERO_OUTSIDE``, ``AERO_DOMAIN_VAR``, ``AERO_HOLD``, ``WOW``,
``SCRAPE``); integrators never integrate them.
"""

import numpy as np

from sitl.physics.environment import wind

POS = 0
VEL = 3
ATT = 6
OMEGA = 10
ENGINE = 13
FUEL = 16
ELEVATOR_FREE = 20
N_CONT = 22

TIME = 22
STEP = 23
VEHICLE_ID = 24
STATUS = 25
HAS_PREV = 26
FLAP_RAD = 27
ALPHA_DOT_RADPS = 28
AERO_OUTSIDE = 29
AERO_DOMAIN_VAR = 30
AERO_DOMAIN_EVENTS = 31
AERO_HOLD = 32
TURB = AERO_HOLD + 9
ENGINE_MODE = TURB + wind.N_TURB_STATES
ENGINE_QS = ENGINE_MODE + 1
WOW = ENGINE_QS + 1
SCRAPE = WOW + 1
SCRAPE_EVENTS = SCRAPE + 1
GEAR_POS = SCRAPE_EVENTS + 1
GEAR = GEAR_POS + 1
MAX_CONTACTS = 16
N_GEAR_STATE_PER_CONTACT = 4
NX = GEAR + MAX_CONTACTS * N_GEAR_STATE_PER_CONTACT

STATUS_ATMOSPHERE_RANGE = 1
"""Altitude outside the atmosphere model: the model's values at the bound were used."""
STATUS_EULER_SINGULAR = 2
"""Euler-angle kinematics met pitch +-90 deg (seed 2.2.2); rates were limited."""
STATUS_NONFINITE = 4
"""A derivative was not finite: the step was rejected and the state held."""
STATUS_AERO_DOMAIN = 8
"""The aerodynamic model left its domain of accuracy (seed 3.1.6); the scenario's
policy applied."""
STATUS_SCRAPE = 32
"""A contact point that is not a wheel (tail, wing tip, propeller) touched the ground."""
STATUS_AERO_STOP = 16
"""The aerodynamic model left its domain under the "stop" policy: the run should stop
or reset (the physics clamps the inputs meanwhile)."""
STATUS_PROP_STRIKE = 64
"""The turning propeller's disc reached the ground: the engine stopped for good
(``sitl.physics.propulsion.MODE_STOPPED_STRUCK``)."""
STATUS_SETTLING = 128
"""Set while a vehicle settles on its gear before t = 0 (``sitl.runtime.sim``), which
starts from an attitude that may put the propeller in the ground: no strike then. Not
reported; the settled state gets its own status back."""

STATUS_NAMES = {
    STATUS_ATMOSPHERE_RANGE: "altitude outside the atmosphere model",
    STATUS_EULER_SINGULAR: "Euler kinematics at pitch +-90 deg",
    STATUS_NONFINITE: "non-finite derivative or diverging state, step rejected",
    STATUS_AERO_DOMAIN: "aerodynamic model outside its domain of accuracy",
    STATUS_AERO_STOP: "aerodynamic model outside its domain: stop requested",
    STATUS_SCRAPE: "a tail, wing tip or propeller touched the ground",
    STATUS_PROP_STRIKE: "propeller strike: the engine stopped",
}

FIELDS = {
    "pos": (POS, 3),
    "vel_b_mps": (VEL, 3),
    "att": (ATT, 4),
    "omega_bi_radps": (OMEGA, 3),
    "t_s": (TIME, 1),
    "step": (STEP, 1),
    "vehicle_id": (VEHICLE_ID, 1),
    "status": (STATUS, 1),
    "flap_rad": (FLAP_RAD, 1),
    "alpha_dot_radps": (ALPHA_DOT_RADPS, 1),
    "aero_domain_events": (AERO_DOMAIN_EVENTS, 1),
    "engine": (ENGINE, 3),
    "fuel_kg": (FUEL, 4),
    "engine_mode": (ENGINE_MODE, 1),
    "wow": (WOW, 1),
    "gear_pos": (GEAR_POS, 1),
    "elevator_free": (ELEVATOR_FREE, 2),
}
"""Named views for Python callers: name -> (offset, length)."""


def field(x, name):
    """View of one named field of a state array x of shape (N, NX): shape (N, length)."""
    start, length = FIELDS[name]
    return x[:, start : start + length]


def flagged(x, flag):
    """(N,) bool: which rows of the states x (N, NX) have the status bit(s) ``flag``."""
    return (x[:, STATUS].astype(np.int64) & flag) != 0


def status_text(bits):
    """Human-readable list of the status flags set in ``bits``."""
    bits = int(bits)
    return [text for flag, text in STATUS_NAMES.items() if bits & flag]
