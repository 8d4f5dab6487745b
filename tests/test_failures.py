"""Failures in the runtime (sitl/runtime/failures.py): forced by the control arbiter
whatever the source, without any bridge; cleared back to what the source asked for."""

import pytest

from sitl.physics import controls as C
from sitl.runtime import scenario
from sitl.runtime.failures import FailureError
from sitl.runtime.loop import SOURCE_MAVLINK, ControlArbiter
from sitl.runtime.sim import Simulation


@pytest.fixture
def arbiter():
    return ControlArbiter(Simulation(scenario.load("default")))


def u0(arbiter):
    _, fleet, i = arbiter.vehicles[0]
    return fleet.u[i]


def test_an_engine_failure_is_forced_over_any_source_and_cleared(arbiter):
    arbiter.submit(SOURCE_MAVLINK, 0, {"magnetos": 3.0, "pitch": 0.0})
    assert arbiter.failures.inject(0, "engine", {}) == "engine out (magnetos off)"
    arbiter.apply()
    assert u0(arbiter)[C.U_MAGNETOS] == 0.0
    assert arbiter.failures.describe(0) == ["engine out"]
    arbiter.failures.clear(0)
    assert u0(arbiter)[C.U_MAGNETOS] == 3.0
    arbiter.apply()
    assert u0(arbiter)[C.U_MAGNETOS] == 3.0 and arbiter.failures.describe(0) == []


def test_a_stuck_surface_pins_stick_and_trim(arbiter):
    arbiter.submit(SOURCE_MAVLINK, 0, {"pitch": 0.4, "pitch_trim": 0.1})
    arbiter.failures.inject(0, "surface", {"surface": "elevator", "value": -0.2})
    arbiter.apply()
    assert u0(arbiter)[C.U_PITCH] == -0.2 and u0(arbiter)[C.U_PITCH_TRIM] == 0.0
    arbiter.failures.clear(0, "surface")
    assert u0(arbiter)[C.U_PITCH] == 0.4 and u0(arbiter)[C.U_PITCH_TRIM] == 0.1


@pytest.mark.parametrize(
    "kind, args, reason, text",
    [
        (None, {}, "malformed", "give failure"),
        ("wing", {}, "malformed", "'wing' is not supported"),
        ("engine", {"now": 1}, "malformed", "unknown argument(s) now (takes none)"),
        ("surface", {"surface": "canard"}, "malformed", "expected one of elevator"),
        ("surface", {"surface": "rudder", "value": 2.0}, "out_of_range", "outside -1..1"),
        ("surface", {"surface": "rudder", "value": "left"}, "bad_value", "not a number"),
        ("sensor", {"sensor": "pitot"}, "malformed", "expected one of imu"),
        ("sensor", {"sensor": "gps", "mode": "late"}, "malformed", "expected one of dead"),
    ],
)
def test_bad_requests_name_what_is_wrong_and_change_nothing(arbiter, kind, args, reason, text):
    with pytest.raises(FailureError) as e:
        arbiter.failures.inject(0, kind, args)
    assert e.value.reason == reason and text in str(e.value)
    assert arbiter.failures.describe(0) == []
