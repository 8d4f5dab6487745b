"""`sitl check` on bad scenario and vehicle files: exit code 2 and a message naming the
file, the key and the value; and every shipped file passes.

Each bad file is a good one (tests/data/scenarios/free_fall_flat.toml, or
vehicles/nesc_brick.toml) with exactly one change, written to a temporary directory.
The command runs in subprocesses; they are started together to keep the test fast.
"""

import shutil
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from conftest import ROOT, run_sitl

from sitl.runtime.config import ConfigError

GOOD_SCENARIO = ROOT / "tests" / "data" / "scenarios" / "free_fall_flat.toml"
GOOD_VEHICLE = ROOT / "vehicles" / "nesc_brick.toml"

SECOND_VEHICLE = """
[[vehicle]]
name = "other"
model = "nesc_sphere_nodrag"

[vehicle.initial]
n_m = 10.0
e_m = 0.0
h_msl_m = 4000.0
v_ned_mps = [0.0, 0.0, 0.0]
"""

# name: (file to change, [(old, new)] applied once each, file named, key, value shown)
# The value is as the message shows it (Python repr); None for a missing key.
CASES = {
    "unknown_top_key": (
        "scenario",
        [('name = "free fall', 'colour = 1\nname = "free fall')],
        "s",
        "colour",
        "1",
    ),
    "unknown_earth_key": (
        "scenario",
        [("[earth]\n", "[earth]\ngravity = 9.8\n")],
        "s",
        "earth.gravity",
        "9.8",
    ),
    "unknown_vehicle_key": (
        "scenario",
        [('name = "sphere"\n', 'name = "sphere"\nmass_kg = 3.0\n')],
        "s",
        "vehicle[0].mass_kg",
        "3.0",
    ),
    "unknown_initial_key": (
        "scenario",
        [("h_msl_m = 5000.0\n", "h_msl_m = 5000.0\nspeed_mps = 3.0\n")],
        "s",
        "vehicle[0].initial.speed_mps",
        "3.0",
    ),
    "missing_initial_key": ("scenario", [("e_m = 0.0\n", "")], "s", "vehicle[0].initial.e_m", None),
    "missing_vehicle_name": ("scenario", [('name = "sphere"\n', "")], "s", "vehicle[0].name", None),
    "nan_dt": ("scenario", [("dt_s = 0.01", "dt_s = nan")], "s", "simulation.dt_s", "nan"),
    "nan_gravity": (
        "scenario",
        [("gravity_mps2 = 9.80665", "gravity_mps2 = nan")],
        "s",
        "earth.gravity_mps2",
        "nan",
    ),
    "inf_altitude": (
        "scenario",
        [("h_msl_m = 5000.0", "h_msl_m = inf")],
        "s",
        "vehicle[0].initial.h_msl_m",
        "inf",
    ),
    "inf_in_vector": (
        "scenario",
        [("v_ned_mps = [0.0, 0.0, 0.0]", "v_ned_mps = [0.0, -inf, 0.0]")],
        "s",
        "vehicle[0].initial.v_ned_mps",
        "-inf",
    ),
    "nan_origin": ("scenario", [("lat_deg = 40.0", "lat_deg = nan")], "s", "origin.lat_deg", "nan"),
    "non_unit_quaternion": (
        "scenario",
        [
            ("roll_deg = 0.0\npitch_deg = 0.0\nyaw_deg = 0.0\n", ""),
            ("h_msl_m = 5000.0\n", "h_msl_m = 5000.0\nquaternion = [1.0, 0.1, 0.0, 0.0]\n"),
        ],
        "s",
        "vehicle[0].initial.quaternion",
        "[1.0, 0.1, 0.0, 0.0]",
    ),
    "wind_shear_beyond_any_microburst": (
        "scenario",
        [("[origin]\n", "[wind]\nshear_per_m = [2.0, 0.0, 0.0]\n[origin]\n")],
        "s",
        "wind.shear_per_m",
        "[2.0, 0.0, 0.0]",
    ),
    "thermal_ending_before_it_starts": (
        "scenario",
        [
            (
                "[origin]\n",
                "[[wind.thermals]]\nnorth_m = 0.0\neast_m = 0.0\nradius_m = 100.0\n"
                "core_up_mps = 3.0\nt_start_s = 100.0\nt_end_s = 10.0\n[origin]\n",
            )
        ],
        "s",
        "wind.thermals[0].t_end_s",
        "10.0",
    ),
    "start_below_the_ground": (
        "scenario",
        [("h_msl_m = 5000.0", "h_msl_m = -10.0")],
        "s",
        "vehicle[0].initial.h_msl_m",
        "-10.0",
    ),
    "altitude_above_atmosphere": (
        "scenario",
        [("h_msl_m = 5000.0", "h_msl_m = 90000.0")],
        "s",
        "vehicle[0].initial.h_msl_m",
        "90000.0",
    ),
    "unknown_integrator": (
        "scenario",
        [('integrator = "ab2"', 'integrator = "rk5"')],
        "s",
        "simulation.integrator",
        "'rk5'",
    ),
    "unknown_earth_model": (
        "scenario",
        [('model = "flat"', 'model = "mars"')],
        "s",
        "earth.model",
        "'mars'",
    ),
    "missing_vehicle_file": (
        "scenario",
        [('model = "nesc_sphere_nodrag"', 'model = "no_such_vehicle"')],
        "s",
        "vehicle[0].model",
        "'no_such_vehicle'",
    ),
    "duplicate_vehicle_id": (
        "scenario",
        [('name = "other"\n', 'name = "other"\nid = 0\n')],
        "s",
        "vehicle[1].id",
        "0",
    ),
    "negative_vehicle_id": (
        "scenario",
        [('model = "nesc_sphere_nodrag"\n', 'model = "nesc_sphere_nodrag"\nid = -1\n')],
        "s",
        "vehicle[0].id",
        "-1",
    ),
    "negative_mass": (
        "vehicle",
        [("mass_kg = 2.26", "mass_kg = -2.26")],
        "v",
        "mass.mass_kg",
        "-2.2679618958554433",
    ),
    "inertia_not_positive_definite": (
        "vehicle",
        [("izz = 0.00975465593922748", "izz = 0.00975465593922748\nixy = 0.01")],
        "v",
        "mass.inertia_kgm2.(tensor)",
        # the message shows at most 80 characters of a value
        "[0.002568217474087185, 0.008421011037623672, 0.00975465593922748, 0.01, 0.0, ...",
    ),
    "unknown_vehicle_file_key": (
        "vehicle",
        [("[reference]\n", "[reference]\nwing_area_ft2 = 0.2\n")],
        "v",
        "reference.wing_area_ft2",
        "0.2",
    ),
    "nan_inertia": (
        "vehicle",
        [("ixx = 0.002568217474087185", "ixx = nan")],
        "v",
        "mass.inertia_kgm2.ixx",
        "nan",
    ),
}


def _write_case(tmp, name, case):
    kind, subs, named, _key, _value = case
    d = tmp / name
    d.mkdir()
    scenario = d / "scenario.toml"
    vehicle = d / "vehicle.toml"
    s_text = GOOD_SCENARIO.read_text()
    v_text = GOOD_VEHICLE.read_text()
    if name == "duplicate_vehicle_id":
        s_text += SECOND_VEHICLE
    if kind == "vehicle":
        s_text = s_text.replace('model = "nesc_sphere_nodrag"', 'model = "vehicle.toml"')
    text = s_text if kind == "scenario" else v_text
    for old, new in subs:
        assert text.count(old) == 1, (name, old)
        text = text.replace(old, new)
    if kind == "scenario":
        s_text = text
    else:
        v_text = text
    scenario.write_text(s_text)
    vehicle.write_text(v_text)
    return scenario, vehicle


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    """Run `sitl check` on every bad file (and, for bad vehicles, on the scenario that
    uses it); name -> [(file checked, file the message must name, CompletedProcess)]."""
    tmp = tmp_path_factory.mktemp("bad")
    jobs = []
    for name, case in CASES.items():
        scenario, vehicle = _write_case(tmp, name, case)
        named = scenario if case[2] == "s" else vehicle
        jobs.append((name, scenario, named))
        if case[0] == "vehicle":
            jobs.append((name, vehicle, named))
    jobs.append(("no_such_file", tmp / "missing.toml", tmp / "missing.toml"))
    with ThreadPoolExecutor(max_workers=4) as pool:
        procs = list(pool.map(lambda j: run_sitl("check", j[1], check=False, timeout=120), jobs))
    result = {}
    for (name, path, named), proc in zip(jobs, procs, strict=True):
        result.setdefault(name, []).append((path, named, proc))
    return result


@pytest.mark.parametrize("name", list(CASES))
def test_bad_file_is_rejected_naming_file_key_and_value(name, checked):
    _kind, _subs, _named, key, value = CASES[name]
    for path, named, proc in checked[name]:
        where = f"{name}: sitl check {path}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
        assert proc.returncode == 2, where
        assert "Traceback" not in proc.stderr, where
        assert proc.stderr.startswith("sitl: error: "), where
        if value is None:
            assert f"{named}: {key} = " in proc.stderr, where
        else:
            assert f"{named}: {key} = {value}: " in proc.stderr, where


def test_messages_say_what_is_wrong(checked):
    """The problem is stated, not only located."""
    expect = {
        "missing_initial_key": "missing required key",
        "nan_dt": "must be finite",
        "inf_in_vector": "must be finite",
        "non_unit_quaternion": "not unit length",
        "altitude_above_atmosphere": "outside the us1976 atmosphere model",
        "start_below_the_ground": "10.00 m below the ground (0.00 m MSL here)",
        "unknown_top_key": "unknown key",
        "unknown_integrator": "expected one of euler, ab2, pc2, rk4",
        "missing_vehicle_file": "no vehicle file",
        "duplicate_vehicle_id": "duplicate vehicle id",
        "negative_mass": "must be > 0",
        "inertia_not_positive_definite": "not positive definite",
    }
    for name, words in expect.items():
        for _path, _named, proc in checked[name]:
            assert words in proc.stderr, (name, proc.stderr)
    [(_path, named, proc)] = checked["no_such_file"]
    assert proc.returncode == 2 and str(named) in proc.stderr and "no such file" in proc.stderr


def _good_files():
    files = sorted((ROOT / "sitl" / "scenarios").glob("*.toml"))
    files += sorted((ROOT / "vehicles").glob("*.toml"))
    files += sorted((ROOT / "tests" / "data" / "scenarios").glob("*.toml"))
    return files


def test_shipped_files_pass_check(tmp_path):
    files = _good_files()
    assert len(files) >= 10
    with ThreadPoolExecutor(max_workers=4) as pool:
        procs = list(pool.map(lambda f: run_sitl("check", f, check=False, timeout=120), files))
    for f, proc in zip(files, procs, strict=True):
        assert proc.returncode == 0, (f, proc.stderr)
        assert proc.stdout.strip().endswith(": OK"), (f, proc.stdout)


def test_a_copy_of_the_good_files_passes(tmp_path):
    """The unchanged bases of the bad files are good (so each case tests its change)."""
    shutil.copy(GOOD_VEHICLE, tmp_path / "vehicle.toml")
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(
        GOOD_SCENARIO.read_text().replace('model = "nesc_sphere_nodrag"', 'model = "vehicle.toml"')
        + SECOND_VEHICLE.replace('name = "other"\n', 'name = "other"\nid = 5\n')
    )
    for f in (scenario, tmp_path / "vehicle.toml"):
        proc = run_sitl("check", f, check=False)
        assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize(
    "args, named, key",
    [
        (["--vehicle", "nesc_brick"], "vehicles/nesc_brick.toml", "[[gear]] = 0"),
        (["--scenario", "nesc_01", "--start", "runway"], "nesc_sphere_nodrag.toml", "[[gear]]"),
        (["--scenario", "nesc_01", "--start", "air"], "nesc_01.toml", "initial.trim_kcas"),
        (["--vehicle", "nesc_sphere", "--start", "air"], "default.toml", "initial.trim_kcas"),
    ],
)
def test_a_start_the_vehicle_or_earth_cannot_take_is_named(args, named, key):
    """A runway start for a vehicle without gear, a trimmed start on a round Earth, or
    one the vehicle cannot fly (a sphere has no lift): exit 2 with the file and key, not
    a traceback."""
    proc = run_sitl(
        "run", *args, "--duration", "1", "--no-view", "--no-zenoh", "--no-mavlink",
        check=False, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("sitl: error: ")
    assert named in proc.stderr and key in proc.stderr, proc.stderr


def _c172_in_the_air(tmp_path, h_msl_m, pitch_deg=0.0):
    """The default scenario's C172 at h_msl_m (runway at 378 m) with 20 m/s, not settled."""
    text = (ROOT / "sitl" / "scenarios" / "default.toml").read_text()
    base = text.split("[[vehicle]]")[0]
    path = tmp_path / "low.toml"
    path.write_text(
        base + '[[vehicle]]\nname = "c172"\nmodel = "c172"\n[vehicle.initial]\n'
        f"n_m = 0.0\ne_m = 0.0\nh_msl_m = {h_msl_m}\npitch_deg = {pitch_deg}\n"
        "v_body_mps = [20.0, 0.0, 0.0]\n"
    )
    return path


def test_a_start_with_the_gear_in_the_ground_is_named(tmp_path):
    """A start in the air whose wheels (not only whose reference point) would be in the
    ground is refused, with the depth; just above it is taken."""
    from sitl.runtime import scenario

    with pytest.raises(ConfigError) as e:
        scenario.load(str(_c172_in_the_air(tmp_path, 379.0)))
    assert "initial.h_msl_m = 379.0" in str(e.value) and "below the ground" in str(e.value)
    assert "lowest ground contact" in str(e.value)
    with pytest.raises(ConfigError):  # nose down: the nose wheel lower still
        scenario.load(str(_c172_in_the_air(tmp_path, 379.6, pitch_deg=-20.0)))
    scenario.load(str(_c172_in_the_air(tmp_path, 379.6)))


def test_a_diverging_step_is_rejected_and_reported(tmp_path):
    """A vehicle whose gear cannot hold it (a C172 of 1e9 kg on its runway) diverges
    within a few steps; the step that would leave the speed or rate limits is rejected
    as a non-finite one is: the state stays finite and bounded, the status says so."""
    from sitl.physics import integrators
    from sitl.physics import state as S
    from sitl.runtime import scenario
    from sitl.runtime.sim import Simulation

    text = (ROOT / "vehicles" / "c172.toml").read_text()
    heavy = tmp_path / "heavy.toml"
    heavy.write_text(text.replace("mass_kg = ", "mass_kg = 1.0e9 # ", 1))
    sim = Simulation(scenario.load("default", vehicle=str(heavy)))
    for _ in range(120):
        sim.step(1)
    x = sim.fleets[0].x[0]
    assert S.flagged(sim.fleets[0].x, S.STATUS_NONFINITE).all()
    assert np.isfinite(x).all()
    assert np.abs(x[S.VEL : S.VEL + 3]).max() <= integrators.SPEED_LIMIT_MPS
    assert np.abs(x[S.OMEGA : S.OMEGA + 3]).max() <= integrators.RATE_LIMIT_RADPS
