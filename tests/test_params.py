"""The simulator's parameters (sitl/runtime/params.py): one table per loop, which MAVLink
and Zenoh both serve; refusals with reasons; a set of several is all or none."""

import math

import pytest

from bridge import mavlink as bm
from sitl.physics.environment import wind as W
from sitl.runtime import scenario
from sitl.runtime.loop import Loop
from sitl.runtime.params import PARAM_NAMES, SimParams
from sitl.runtime.sim import Simulation


@pytest.fixture
def loop():
    return Loop(Simulation(scenario.load("nesc_01")))


def test_mavlink_serves_the_loops_own_table(loop):
    bridge = bm.MavlinkBridge(loop.sim, loop=loop, gcs=(), udp_listen=None, tcp_listen=None)
    assert bridge.sim_params is loop.params
    i = loop.params.index("SIM_WIND_SPD")
    assert bridge.set_param(i, 7.0) == (True, 7.0, "")
    assert loop.params.params[i].get() == 7.0
    assert math.hypot(loop.sim.env.wind[W.W_N], loop.sim.env.wind[W.W_E]) == pytest.approx(7.0)


@pytest.mark.parametrize(
    "name, value, why",
    [
        ("SIM_DT", 0.01, "read-only"),
        ("SIM_WIND_SPD", math.nan, "not a finite number"),
        ("SIM_WIND_SPD", 101.0, "outside 0..100"),
        ("SIM_SPEEDUP", 0.005, "0 (as fast as possible) or 0.01..1000"),
        ("SIM_PAUSE", 0.5, "SIM_PAUSE is 0 or 1"),
    ],
)
def test_refusals_say_why_and_change_nothing(loop, name, value, why):
    i = loop.params.index(name)
    before = loop.params.params[i].get()
    ok, now, reason = loop.params.set(i, value)
    assert not ok and now == before and why in reason


def test_a_set_of_several_is_all_or_none(loop):
    p = loop.params
    wind = p.params[p.index("SIM_WIND_SPD")].get()
    with pytest.raises(ValueError, match="SIM_SPEEDUP = 0.005"):
        p.set_many({"SIM_WIND_SPD": 9.0, "SIM_SPEEDUP": 0.005})
    assert p.params[p.index("SIM_WIND_SPD")].get() == wind
    assert loop.speedup == 1.0
    assert p.set_many({"SIM_WIND_SPD": 9.0, "SIM_SPEEDUP": 4.0}) == {
        "SIM_WIND_SPD": 9.0,
        "SIM_SPEEDUP": 4.0,
    }
    loop.process_commands()  # speed-up is a loop command, carried out at the next frame
    assert loop.speedup == 4.0
    with pytest.raises(ValueError, match="unknown parameter 'SIM_NOPE'"):
        p.set_many({"SIM_NOPE": 1.0})


def test_without_a_loop_its_parameters_are_read_only(loop):
    p = SimParams(loop.sim)
    assert tuple(q.name for q in p.params) == PARAM_NAMES
    assert p.set(p.index("SIM_PAUSE"), 1.0)[2] == "read-only"
    assert p.params[p.index("SIM_SPEEDUP")].get() == 1.0
