"""ArduPlane on our airplanes: the parameter files beside the vehicle files, what
``sitl run --ardupilot`` prints, and (with ``ARDUPLANE`` set to a binary built by
``make arduplane``) whole AUTO missions flown by the real ArduPlane."""

import argparse
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from bridge import ardupilot as AP
from sitl.runtime import loop as L
from sitl.runtime import scenario, vehicle_file
from sitl.runtime.sim import Simulation
from sitl.tools import mission

DATA = Path(__file__).resolve().parent / "data" / "arduplane"
FLOWN = ("c172", "c172_multipoint", "pa28", "skywalker_2013")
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
    params = vehicle_file.load(name).autopilot_params("arduplane")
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
    assert vehicle_file.load("c172_multipoint").autopilot_params("arduplane") == (
        vehicle_file.load("c172").autopilot_params("arduplane")
    )


@pytest.mark.parametrize("value", ["no_such.parm", "../c172.arduplane.parm", 7, ""])
def test_a_bad_params_key_names_file_key_and_value(tmp_path, value):
    src = vehicle_file.resolve("c172_multipoint")
    text = src.read_text().replace('params = "c172.arduplane.parm"', f"params = {value!r}")
    (tmp_path / src.name).write_text(text)
    with pytest.raises(ValueError) as err:
        vehicle_file.load(tmp_path / src.name)
    msg = str(err.value)
    assert src.name in msg and "autopilot.ardupilot.params" in msg and str(value) in msg


def test_run_prints_the_arduplane_arguments(sitl_process):
    proc = sitl_process("--ardupilot", "--instance", "37", "--no-view", "--no-zenoh")
    line = proc.wait_for(r"arduplane --model.*", timeout=120).group(0)
    want = vehicle_file.load("c172").autopilot_params("arduplane")
    assert want.is_absolute()
    assert (
        f"arduplane --model JSON:127.0.0.1 -I37 --home 40.8543000,-77.8391000,378.00,236.0 "
        f"--defaults {want}" in line
    )
    sv = proc.wait_for(r"sim_vehicle.py.*", timeout=10).group(0)
    assert f"--add-param-file={want}" in sv and "-I37" in sv


@pytest.mark.parametrize("name", FLOWN)
def test_the_physics_step_follows_the_parameter_files_sim_rate_hz(name):
    want = read_parm(vehicle_file.load(name).autopilot_params("arduplane")).get(
        "SIM_RATE_HZ", AP.DEFAULT_RATE_HZ
    )
    sim = Simulation(scenario.load("default", vehicle=name))
    loop = L.Loop(sim)
    args = argparse.Namespace(
        ardupilot=True,
        ardupilot_rate=None,
        instance=58,
        ardupilot_bind="127.0.0.1",
        ardupilot_restart="reset",
        mavlink=False,
    )
    bridge = AP.attach(args, loop, sim)
    try:
        assert sim.dt_s == pytest.approx(1.0 / want, rel=1e-12)
    finally:
        bridge.close()


def test_a_bad_or_disagreeing_sim_rate_hz_is_named(tmp_path):
    src = vehicle_file.resolve("c172")
    parm = tmp_path / "c172.arduplane.parm"
    parm.write_text(
        Path(src.parent / "c172.arduplane.parm")
        .read_text()
        .replace("SIM_RATE_HZ     400", "SIM_RATE_HZ 400.5")
    )
    (tmp_path / src.name).write_text(src.read_text())
    with pytest.raises(ValueError) as err:
        AP.sim_rate_hz(vehicle_file.load(tmp_path / src.name))
    assert str(parm) in str(err.value) and "SIM_RATE_HZ 400.5" in str(err.value)
    sim = Simulation(scenario.load("default", vehicle="skywalker_2013", vehicles=2))
    sim.scenario.vehicles[1].vehicle = vehicle_file.load("c172")
    with pytest.raises(ValueError) as err:
        AP.scenario_rate_hz(sim)
    assert "different SIM_RATE_HZ" in str(err.value) and "--ardupilot-rate" in str(err.value)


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
    far_m = float(np.max(np.hypot(flight.x_m, flight.y_m)))
    assert far_m < 5000.0, f"the recorded track reaches {far_m:.0f} m from the threshold"
    assert flight.h_m.min() > -20.0, f"the recorded track goes {-flight.h_m.min():.0f} m below"
    return fig


@pytest.mark.autopilot
@needs_arduplane
@pytest.mark.parametrize("vehicle", FLOWN)
def test_auto_mission(tmp_path, vehicle):
    fly(tmp_path, vehicle)


@pytest.mark.autopilot
@needs_arduplane
@pytest.mark.parametrize("vehicle", ["c172", "pa28", "skywalker_2013"])
def test_auto_mission_in_crosswind_and_light_turbulence(tmp_path, vehicle):
    """5 m/s straight across runway 24 (from 326 deg true), MIL-F-8785C light turbulence."""
    fly(
        tmp_path,
        vehicle,
        wind_mps=5.0,
        wind_from_deg=326.0,
        turbulence_w20_mps=mission.LIGHT_TURBULENCE_W20_MPS,
        seed=5,
    )


@pytest.mark.autopilot
@needs_arduplane
def test_three_arduplanes_fly_the_mission_at_once(tmp_path):
    opt = mission.Options(
        arduplane=ARDUPLANE, vehicle="skywalker_2013", vehicles=3, workdir=str(tmp_path)
    )
    flights, figs, runway, circuit, _ = mission.fly_all(opt)
    mission.plot(
        {f"airplane {k}": f for k, f in enumerate(flights)},
        runway,
        circuit,
        tmp_path / "three.png",
        "three ArduPlanes",
    )
    for k, fig in enumerate(figs):
        failed = [name for name, ok in mission.verdict(fig, circuit) if not ok]
        assert not failed, f"airplane {k}: {failed}; figures {fig}; logs in {tmp_path}"


@pytest.mark.autopilot
@needs_arduplane
def test_arduplane_killed_in_flight_and_started_again_flies_the_mission(tmp_path):
    """ArduPlane dies 40 s after arming, in the climb; sitl sees the new ArduPlane's
    frames (a new sender, frame counts from 0), puts the airplane back on the runway,
    and the new ArduPlane flies the whole mission."""
    fig = fly(tmp_path, "skywalker_2013", restart_after_s=40.0)
    assert fig["takeoff_roll_m"] < 30.0  # it started again from the runway
    log = (tmp_path / "sitl.log").read_text()
    assert "restart" in log.lower(), log[-2000:]


@pytest.mark.autopilot
@needs_arduplane
def test_sitl_killed_and_started_again_under_a_running_arduplane(tmp_path):
    """sitl dies 15 s after ArduPlane's boot and is started again: ArduPlane sees the
    physics time go back, carries on, arms and flies the whole mission on the new sitl."""
    fly(tmp_path, "skywalker_2013", restart_sim_after_s=15.0)
    assert "Detected physics reset" in (tmp_path / "arduplane0.log").read_text()
    assert "frames" in (tmp_path / "sitl-restarted.log").read_text()


@pytest.mark.autopilot
@needs_arduplane
def test_skywalker_flies_like_arduplanes_own_plane_model(tmp_path):
    """The anchor: the same mission on ArduPilot's built-in physics (--model plane) and on
    vehicles/skywalker_2013.toml. Measured (README): the tracks within 35 m horizontally
    and 12 m vertically, both at the take-off, where SIM_Plane, which has no gear, holds
    the airplane level on the ground; the landings within 10 m."""
    opt = mission.Options(arduplane=ARDUPLANE, vehicle="skywalker_2013", workdir=str(tmp_path))
    _, fig, _, fig_theirs, _, circuit, distances = mission.fly_anchor(opt, "plane")
    for name, f in (("sitl", fig), ("--model plane", fig_theirs)):
        failed = [c for c, ok in mission.verdict(f, circuit) if not ok]
        assert not failed, f"{name}: {failed}; {f}"
    horizontal_m, vertical_m = distances
    assert horizontal_m < 60.0 and vertical_m < 20.0, (horizontal_m, vertical_m)
    assert abs(fig["touchdown_x_m"] - fig_theirs["touchdown_x_m"]) < 30.0
    assert abs(fig["max_bank_deg"] - fig_theirs["max_bank_deg"]) < 10.0


@pytest.mark.autopilot
@needs_arduplane
@pytest.mark.parametrize("what, after_s", [("airspeed", 60.0), ("gps", 60.0), ("engine", 110.0)])
def test_a_failure_injected_through_zenoh_reaches_arduplane(tmp_path, what, after_s):
    """A failure injected through sitl's Zenoh endpoint after arming (in the climb, or
    for the engine at circuit height) reaches ArduPlane, and it reacts: it disables the
    dead pitot; it loses its GPS fix (and flies on dead reckoning); with the engine out
    it cannot hold the circuit height and glides down."""
    opt = mission.Options(
        arduplane=ARDUPLANE,
        vehicle="c172",
        workdir=str(tmp_path),
        failures=[(after_s, mission.failure(what))],
        timeout_s=220.0,
    )
    flight, fig, _runway, circuit, _ = mission.fly(opt)
    t_fail = flight.t_s[np.flatnonzero(flight.armed)[0]] + after_s
    before, after = flight.t_s < t_fail, flight.t_s > t_fail + 15.0
    said = [text for t, text in flight.messages if t >= t_fail]
    if what == "airspeed":
        assert any(re.search(r"Airspeed sensor 1 failure", text) for text in said), said
    elif what == "gps":
        assert (flight.gps_fix[before & flight.armed] >= 3).all()
        assert (flight.gps_fix[after] < 2).all()
        assert fig["airborne"] and fig["max_height_m"] > 0.8 * circuit.height_m
    else:
        h = flight.h_m - flight.h_m[0]
        assert h[before].max() > 100.0
        assert h[-1] < h[before].max() - 50.0, "the engine-out airplane did not come down"


def test_a_broken_parameter_file_is_named_before_arduplane_sees_it(tmp_path):
    from bridge import ardupilot as AP

    own = vehicle_file.load("c172").autopilot_params("arduplane")
    assert AP.read_params(own)["EK2_ENABLE"] == 1.0
    cases = {
        "ARSPD_FBW_MIN 30\nARSPD_FBW_MIN 31\n": ":2: ARSPD_FBW_MIN is set twice",
        "TRIM_ARSPD_CM fast\n": ":1: TRIM_ARSPD_CM: 'fast' is not a number",
        "lower_case 1\n": ":1: 'lower_case' is not a parameter name",
        "A B C\n": ":1: expected NAME VALUE",
        "WP_RADIUS nan\n": ":1: WP_RADIUS: 'nan' is not finite",
        "# nothing\n": ": no parameters in it",
    }
    for text, message in cases.items():
        path = tmp_path / "x.parm"
        path.write_text(text)
        with pytest.raises(ValueError, match=re.escape(f"{path}{message}")):
            AP.read_params(path)
    path.write_text("EK2_ENABLE,1\nBATT_MONITOR  4 @READONLY  # a comment\n")
    assert AP.read_params(path) == {"EK2_ENABLE": 1.0, "BATT_MONITOR": 4.0}
