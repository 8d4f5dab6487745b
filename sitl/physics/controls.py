"""Pilot controls (seed 1.2.4): one sign convention, defined here once.

A fleet's controls are an array ``u`` of shape (N, NU), laid out by the ``U_*`` offsets.
Pilot inputs are normalised:
- ``U_PITCH`` -1..1, +1 = stick back, nose up;
- ``U_ROLL`` -1..1, +1 = stick right, right wing down;
- ``U_YAW`` -1..1, +1 = right pedal, nose right;
- ``U_THROTTLE``, ``U_MIXTURE``, ``U_FLAPS``, ``U_BRAKE_LEFT``, ``U_BRAKE_RIGHT``,
  ``U_PROPELLER`` (pitch or RPM lever), ``U_CARB_HEAT`` 0..1;
- ``U_PARKING_BRAKE``, ``U_STARTER``, ``U_GEAR_DOWN`` 0 or 1; ``U_MAGNETOS`` 0 off,
  1 left, 2 right, 3 both;
- ``U_PITCH_TRIM``, ``U_ROLL_TRIM``, ``U_YAW_TRIM`` -1..1, added to the stick and pedals;
- ``U_PAYLOAD_KG`` extra payload mass at the CG, kg.

Each vehicle file maps stick and pedals to physical surface deflections (see
``sitl/runtime/vehicle_file.py``); each bridge maps its protocol to these pilot inputs.
:func:`sanitize` is the one gate every source of controls goes through: values out of
range are clamped and counted, NaN values are rejected and counted (the last good value
holds).
"""

import math
from dataclasses import dataclass, field

import numpy as np

U_PITCH = 0
U_ROLL = 1
U_YAW = 2
U_THROTTLE = 3
U_MIXTURE = 4
U_FLAPS = 5
U_BRAKE_LEFT = 6
U_BRAKE_RIGHT = 7
U_PARKING_BRAKE = 8
U_PROPELLER = 9
U_STARTER = 10
U_MAGNETOS = 11
U_CARB_HEAT = 12
U_PITCH_TRIM = 13
U_ROLL_TRIM = 14
U_YAW_TRIM = 15
U_GEAR_DOWN = 16
U_PAYLOAD_KG = 17
NU = 18

NAMES = {
    "pitch": U_PITCH,
    "roll": U_ROLL,
    "yaw": U_YAW,
    "throttle": U_THROTTLE,
    "mixture": U_MIXTURE,
    "flaps": U_FLAPS,
    "brake_left": U_BRAKE_LEFT,
    "brake_right": U_BRAKE_RIGHT,
    "parking_brake": U_PARKING_BRAKE,
    "propeller": U_PROPELLER,
    "starter": U_STARTER,
    "magnetos": U_MAGNETOS,
    "carb_heat": U_CARB_HEAT,
    "pitch_trim": U_PITCH_TRIM,
    "roll_trim": U_ROLL_TRIM,
    "yaw_trim": U_YAW_TRIM,
    "gear_down": U_GEAR_DOWN,
    "payload_kg": U_PAYLOAD_KG,
}

RANGES = np.zeros((NU, 2))
RANGES[:, 1] = 1.0
for _i in (U_PITCH, U_ROLL, U_YAW, U_PITCH_TRIM, U_ROLL_TRIM, U_YAW_TRIM):
    RANGES[_i] = (-1.0, 1.0)
RANGES[U_MAGNETOS] = (0.0, 3.0)
RANGES[U_PAYLOAD_KG] = (0.0, 1000.0)

DEFAULTS = np.zeros(NU)
DEFAULTS[U_MIXTURE] = 1.0
DEFAULTS[U_MAGNETOS] = 3.0
DEFAULTS[U_GEAR_DOWN] = 1.0
DEFAULTS[U_PROPELLER] = 1.0
"""Controls at start: everything neutral or off, mixture rich, magnetos both, gear down,
propeller lever forward (fine pitch / high RPM)."""


@dataclass
class Counters:
    """What :func:`sanitize` did: values clamped and values rejected, by control name."""

    clamped: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)

    def total(self):
        return sum(self.clamped.values()) + sum(self.rejected.values())


def sanitize(row, values, counters):
    """Write ``values`` ({name or index: number}) into the controls row ``row`` (NU,).

    Out-of-range numbers are clamped to ``RANGES`` and counted; NaN, infinite or
    non-numeric values are rejected and counted, keeping the row's last value; unknown
    names raise KeyError naming the control.
    """
    for key, value in values.items():
        if isinstance(key, str):
            i = NAMES[key]
        else:
            i = int(key)
            if i not in NAME_OF:
                raise KeyError(f"no control with index {i}")
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            name = NAME_OF[i]
            counters.rejected[name] = counters.rejected.get(name, 0) + 1
            continue
        lo, hi = _RANGES[i]
        if v < lo or v > hi:
            name = NAME_OF[i]
            counters.clamped[name] = counters.clamped.get(name, 0) + 1
            v = min(max(v, lo), hi)
        row[i] = v


NAME_OF = {i: name for name, i in NAMES.items()}
"""The name of each control index (the inverse of NAMES)."""
_RANGES = RANGES.tolist()
"""RANGES as Python floats: :func:`sanitize` runs for every autopilot frame, and a
NumPy row and its scalars cost it as much as the rest of its work."""
