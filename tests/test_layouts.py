"""The array layouts: every index of the state, the controls and the outputs is tied to
one name (and, for the outputs, a unit): no slot shared, none missing, none unnamed."""

import re

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import state as S
from sitl.physics.environment import wind

UNITS = {
    "deg": "deg",
    "m": "m",
    "mps": "m/s",
    "mps2": "m/s^2",
    "radps": "rad/s",
    "radps2": "rad/s^2",
    "k": "K",
    "pa": "Pa",
    "kgpm3": "kg/m^3",
    "n": "N",
    "nm": "N m",
    "inhg": "inHg",
    "w": "W",
    "kgps": "kg/s",
    "kg": "kg",
}
"""Name suffix -> unit of an output column."""
DIMENSIONLESS = {"mach", "throttle", "rpm", "engine_mode", "wow"}
"""Output columns without a unit suffix (rpm is revolutions per minute)."""


def constants(module, prefix):
    return {
        name: value
        for name, value in vars(module).items()
        if re.fullmatch(prefix + r"[A-Z0-9_]+", name) and isinstance(value, int)
    }


def test_every_output_index_has_one_name_and_a_unit():
    o = constants(D, "O_")
    assert sorted(o.values()) == list(range(D.N_OUT)), "an output index is missing or shared"
    assert len(D.OUTPUT_COLUMNS) == D.N_OUT
    for name, index in o.items():
        assert D.OUTPUT_COLUMNS[index].lower() == name[2:].lower(), (name, index)
    for column in D.OUTPUT_COLUMNS:
        suffix = column.lower().rsplit("_", 1)[-1]
        assert column in DIMENSIONLESS or suffix in UNITS, f"{column}: no unit"


def test_every_control_index_has_one_name():
    u = constants(C, "U_")
    assert sorted(u.values()) == list(range(C.NU))
    assert {f"U_{n.upper()}": i for n, i in C.NAMES.items()} == u
    assert C.RANGES.shape == (C.NU, 2) and C.DEFAULTS.shape == (C.NU,)
    assert all(lo <= d <= hi for (lo, hi), d in zip(C.RANGES, C.DEFAULTS, strict=True))


STATE_REGIONS = [
    ("POS", 3),
    ("VEL", 3),
    ("ATT", 4),
    ("OMEGA", 3),
    ("ENGINE", 3),
    ("FUEL", 4),
    ("ELEVATOR_FREE", 2),
    ("TIME", 1),
    ("STEP", 1),
    ("VEHICLE_ID", 1),
    ("STATUS", 1),
    ("HAS_PREV", 1),
    ("FLAP_RAD", 1),
    ("ALPHA_DOT_RADPS", 1),
    ("AERO_OUTSIDE", 1),
    ("AERO_DOMAIN_VAR", 1),
    ("AERO_DOMAIN_EVENTS", 1),
    ("AERO_HOLD", 9),
    ("TURB", wind.N_TURB_STATES),
    ("ENGINE_MODE", 1),
    ("ENGINE_QS", 1),
    ("WOW", 1),
    ("SCRAPE", 1),
    ("SCRAPE_EVENTS", 1),
    ("GEAR_POS", 1),
    ("GEAR", S.MAX_CONTACTS * S.N_GEAR_STATE_PER_CONTACT),
]
"""Each region of the state vector: (offset constant in sitl.physics.state, length)."""


def test_the_state_regions_tile_the_state_vector():
    at = 0
    for name, length in STATE_REGIONS:
        assert getattr(S, name) == at, f"{name} starts at {getattr(S, name)}, expected {at}"
        at += length
    assert at == S.NX
    assert S.N_CONT == S.TIME, "the continuous states end where the discrete ones start"


def test_the_named_state_fields_are_the_regions():
    regions = {getattr(S, name): length for name, length in STATE_REGIONS}
    for field, (offset, length) in S.FIELDS.items():
        assert regions.get(offset) == length, (field, offset, length)
