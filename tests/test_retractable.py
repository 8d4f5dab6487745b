"""Retractable landing gear: transition time, squat switch, gear drag and contacts."""

import numpy as np
import pytest

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import state as S
from sitl.runtime import scenario, sim, vehicle_file


def _retractable_c172(tmp_path):
    text = (vehicle_file.VEHICLE_DIR / "c172.toml").read_text()
    for name in ("LEFT_MAIN", "RIGHT_MAIN", "NOSE"):
        text = text.replace(f'name = "{name}"', f'name = "{name}"\nretractable = true', 1)
    text = text.replace(
        "[[aerodynamics.terms]]  # CLwbh, constant",
        "[landing_gear]\ntransition_s = 6.0\n\n[[aerodynamics.terms]]  # gear drag\n"
        'output = "C_D"\ncoef = 0.03\nfactors = ["gear"]\n\n'
        "[[aerodynamics.terms]]  # CLwbh, constant",
        1,
    )
    path = tmp_path / "c172rg.toml"
    path.write_text(text)
    return path


def _scenario(tmp_path, vehicle, start):
    path = tmp_path / f"{start}.toml"
    path.write_text(f"""
name = "retractable"
[earth]
model = "flat"
[[vehicle]]
name = "rg"
model = "{vehicle}"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
on_ground = true
""")
    return scenario.load(path, start=start)


def test_gear_retracts_in_its_transition_time_and_drag_drops(tmp_path):
    s = sim.Simulation(_scenario(tmp_path, _retractable_c172(tmp_path), "air"))
    fleet = s.fleets[0]
    assert fleet.x[0, S.GEAR_POS] == 1.0
    drag0 = s.outputs()[0][1][0, D.O_FX_B_N]
    fleet.u[0, C.U_GEAR_DOWN] = 0.0
    s.step(360)  # 3 s: halfway
    assert fleet.x[0, S.GEAR_POS] == pytest.approx(0.5, abs=0.01)
    s.step(480)
    assert fleet.x[0, S.GEAR_POS] == 0.0
    drag1 = s.outputs()[0][1][0, D.O_FX_B_N]
    assert drag1 > drag0 + 50.0  # less drag (a smaller negative body-x force)
    fleet.u[0, C.U_GEAR_DOWN] = 1.0
    s.step(6 * 120 + 2)
    assert fleet.x[0, S.GEAR_POS] == 1.0


def test_squat_switch_keeps_the_gear_down_on_the_ground(tmp_path):
    s = sim.Simulation(_scenario(tmp_path, _retractable_c172(tmp_path), "runway"))
    fleet = s.fleets[0]
    fleet.u[0, C.U_GEAR_DOWN] = 0.0
    s.step(600)
    assert fleet.x[0, S.GEAR_POS] == 1.0
    assert int(fleet.x[0, S.WOW]) == 0b1110000  # the three wheels, loaded after the skids
    assert np.all(np.isfinite(fleet.x[0]))


def test_retractable_needs_a_transition_time(tmp_path):
    text = _retractable_c172(tmp_path).read_text().replace("transition_s = 6.0\n", "")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(Exception) as err:
        vehicle_file.load(bad)
    assert "landing_gear.transition_s" in str(err.value)
