"""ArduPlane on our airplanes: the parameter files beside the vehicle files, what
``sitl run --ardupilot`` prints, and (with ``ARDUPLANE`` set to a binary built by
``make arduplane``) whole AUTO missions flown by the real ArduPlane."""

import os
import re
import shutil
from pathlib import Path

import pytest

from sitl import mission
from vehicles import loader

DATA = Path(__file__).resolve().parent / "data" / "arduplane"
FLOWN = ("c172", "c172_multipoint", "skywalker_2013")
"""The airplanes ArduPlane flies (each has <name>.arduplane.parm beside its file)."""


def read_parm(path):
    """{NAME: value} of an ArduPilot parameter file (NAME value, # comments)."""
    out = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = re.split(r"[\s,]+", line)
        assert len(parts) == 2, f"{path}:{n}: not 'NAME value': {line!r}"
        assert parts[0] not in out, f"{path}:{n}: {parts[0]} set twice"
        out[parts[0]] = float(parts[1])
    return out


@pytest.mark.parametrize("name", FLOWN)
def test_parameter_file_is_complete_without_plane_parm(name):
    params = loader.load(name).autopilot_params("arduplane")
    assert params is not None, f"no {name}.arduplane.parm beside vehicles/{name}.toml"
    values = read_parm(params)
    stock = (DATA / "plane_parm_keys.txt").read_text().split()
    assert len(stock) == 80
    missing = [k for k in stock if k not in values]
    assert not missing, f"{params} leaves plane.parm's {missing} to whatever was loaded before"
    for group in ("AIRSPEED_CRUISE", "AIRSPEED_MIN", "TECS_CLMB_MAX", "TKOFF_ROTATE_SPD"):
        assert group in values, f"{params} sets no {group}"
    assert values["AIRSPEED_MIN"] < values["AIRSPEED_CRUISE"] < values["AIRSPEED_MAX"]


def test_multipoint_c172_shares_the_c172_file():
    assert loader.load("c172_multipoint").autopilot_params("arduplane") == (
        loader.load("c172").autopilot_params("arduplane")
    )


@pytest.mark.parametrize("value", ["no_such.parm", "../c172.arduplane.parm", 7, ""])
def test_a_bad_params_key_names_file_key_and_value(tmp_path, value):
    src = loader.resolve("c172_multipoint")
    text = src.read_text().replace('params = "c172.arduplane.parm"', f"params = {value!r}")
    (tmp_path / src.name).write_text(text)
    with pytest.raises(ValueError) as err:
        loader.load(tmp_path / src.name)
    msg = str(err.value)
    assert src.name in msg and "autopilot.ardupilot.params" in msg and str(value) in msg


def test_run_prints_the_arduplane_arguments(sitl_process):
    proc = sitl_process("--ardupilot", "--instance", "37", "--no-view", "--no-zenoh")
    line = proc.wait_for(r"arduplane --model.*", timeout=120).group(0)
    want = loader.load("c172").autopilot_params("arduplane")
    assert want.is_absolute()
    assert (
        f"arduplane --model JSON:127.0.0.1 -I37 --home 40.8543000,-77.8391000,378.00,236.0 "
        f"--defaults {want}" in line
    )
    sv = proc.wait_for(r"sim_vehicle.py.*", timeout=10).group(0)
    assert f"--add-param-file={want}" in sv and "-I37" in sv


# ------------------------------------------------------------- the real ArduPlane
ARDUPLANE = os.environ.get("ARDUPLANE")
needs_arduplane = pytest.mark.skipif(
    not (ARDUPLANE and shutil.which(ARDUPLANE)),
    reason="ARDUPLANE is not set to an ArduPlane SITL binary: build one with "
    "`make arduplane` (README, 'Flying ArduPlane') and set ARDUPLANE=<its bin/arduplane>",
)


def fly(tmp_path, vehicle, **kw):
    opt = mission.Options(arduplane=ARDUPLANE, vehicle=vehicle, workdir=str(tmp_path), **kw)
    flight, fig, runway, circuit, _ = mission.fly(opt)
    mission.plot({vehicle: flight}, runway, circuit, tmp_path / "flight.png", vehicle)
    failed = [name for name, ok in mission.verdict(fig, circuit) if not ok]
    assert not failed, f"{vehicle}: {failed}; figures {fig}; logs in {tmp_path}"
    return fig


@pytest.mark.autopilot
@needs_arduplane
@pytest.mark.parametrize("vehicle", ["c172"])
def test_auto_mission(tmp_path, vehicle):
    fly(tmp_path, vehicle)
