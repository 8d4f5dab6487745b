"""Vehicle geometry for the view: outlines in the vehicle file, validated at load."""

import pytest

from sitl.runtime import vehicle_file
from sitl.runtime.config import ConfigError


def test_airplanes_have_outlines_and_moving_surfaces():
    for name in ("c172", "c172_multipoint", "pa28"):
        parts = vehicle_file.load(name).geometry
        moving = {p.moves for p in parts if p.moves}
        assert {"elevator", "aileron", "aileron_right", "rudder", "flap"} <= moving, name
        for p in parts:
            assert p.points_m.shape[1] == 3 and p.points_m.shape[0] >= 3
            assert p.color.startswith("#") and len(p.color) == 7


@pytest.mark.parametrize(
    "points, color, key",
    [
        ("[[0, 0, 0], [1, 0, 0]]", "white", "points_m"),
        ("[[0, 0, 0], [1, 0, 0], [1, nan, 0]]", "white", "points_m"),
        ("[[0, 0, 0], [1, 0, 0], [1, 1, 0]]", "mauve", "color"),
    ],
)
def test_bad_parts_fail_naming_the_part(tmp_path, points, color, key):
    text = (vehicle_file.VEHICLE_DIR / "c172.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text + f'\n[[geometry.parts]]\nname = "broken"\ncolor = "{color}"\npoints_m = {points}\n'
    )
    with pytest.raises(ConfigError) as err:
        vehicle_file.load(bad)
    assert str(bad) in str(err.value) and f"geometry.parts[11].{key}" in str(err.value)


@pytest.mark.parametrize(
    "hinge", ["[[0, 0, 0], [1, 2]]", '"left"', "[[0, 0, 0], [0, 0, 0]]", "[[0, 0, 0]]"]
)
def test_a_bad_hinge_fails_naming_the_part(tmp_path, hinge):
    """A ragged hinge_m raised numpy's ValueError naming nothing (found by fuzzing)."""
    text = (vehicle_file.VEHICLE_DIR / "c172.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text + '\n[[geometry.parts]]\nname = "broken"\npoints_m = [[0, 0, 0], [1, 0, 0], '
        f'[1, 1, 0]]\nmoves = "rudder"\nhinge_m = {hinge}\n'
    )
    with pytest.raises(ConfigError) as err:
        vehicle_file.load(bad)
    assert str(bad) in str(err.value) and "geometry.parts[11].hinge_m" in str(err.value)
