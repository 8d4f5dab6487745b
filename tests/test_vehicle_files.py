"""Every vehicle file in vehicles/ loads and flies; broken copies fail to load clearly.

- Each file loads and flies 10 s from an initial condition with finite state, no status
  flag (non-finite derivative, aerodynamic domain, ...) and no blow-up:
  - an airplane (a file with ``[initial]``, or one of ``FALLBACK_TRIM``) from level
    flight trimmed (sitl.runtime.trim) at that speed and altitude, controls held, staying near
    the trim;
  - any other body (the NESC spheres and bricks) from the initial condition of the first
    scenario in sitl/scenarios that flies it (NESC check cases first): its speed grows
    no faster than free fall and its rotation no faster than torque-free motion allows.
- A copy of each file with an unknown key, a NaN number, or (table vehicles) a table of
  the wrong shape or with a NaN value fails to load with a ConfigError naming the copy
  and the key.
"""

import math
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sitl.physics import dynamics as D
from sitl.physics import environment
from sitl.physics import state as S
from sitl.runtime import scenario, trim, vehicle_file
from sitl.runtime.config import ConfigError
from sitl.runtime.sim import Simulation

FT_M = 0.3048
KT_MPS = 1852.0 / 3600.0
G_MPS2 = 9.80665
FLIGHT_S = 10.0
DT_S = 1.0 / 120.0

FALLBACK_TRIM = {"c172": (100.0, 4000.0)}
"""(KCAS, ft) for airplanes whose file has no [initial] section yet."""

VEHICLE_FILES = sorted(vehicle_file.VEHICLE_DIR.glob("*.toml"))
IDS = [p.stem for p in VEHICLE_FILES]


def _trim_condition(vehicle):
    if vehicle.initial is not None:
        return vehicle.initial.kcas, vehicle.initial.alt_ft
    return FALLBACK_TRIM.get(vehicle.file.stem)


def _scenario_for(path):
    """The first scenario (NESC check cases first) with a vehicle of this file, or None."""
    files = sorted(
        scenario.SCENARIO_DIR.glob("*.toml"), key=lambda p: (not p.stem.startswith("nesc_"), p.stem)
    )
    for sc_path in files:
        with open(sc_path, "rb") as f:
            data = tomllib.load(f)
        for vs in data.get("vehicle", []):
            try:
                if vehicle_file.resolve(vs["model"], relative_to=sc_path) == path.resolve():
                    return sc_path
            except (ConfigError, KeyError):
                continue
    return None


def _trimmed_scenario(tmp_path, vehicle, t, env):
    """A flat-Earth scenario starting ``vehicle`` at the trim ``t``, AB2 at 1/120 s."""
    phi, theta, psi = (math.degrees(a) for a in trim.euler_angles(t.x, env))
    u, v, w = (float(c) for c in t.x[S.VEL : S.VEL + 3])
    h_m = float(env.params[environment.E_H0_M] - t.x[S.POS + 2])
    text = f"""name = "{vehicle.file.stem} from trim"
[simulation]
dt_s = {DT_S!r}
integrator = "ab2"
[earth]
model = "flat"
[[vehicle]]
name = "{vehicle.file.stem}"
model = "{vehicle.file.as_posix()}"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
h_msl_m = {h_m!r}
roll_deg = {phi!r}
pitch_deg = {theta!r}
yaw_deg = {psi!r}
v_body_mps = [{u!r}, {v!r}, {w!r}]
rates_dps = [0.0, 0.0, 0.0]
"""
    path = tmp_path / f"{vehicle.file.stem}_trim.toml"
    path.write_text(text)
    return scenario.load(path)


def _fly(sim, fleet, index):
    """Step ``sim`` FLIGHT_S seconds; returns the vehicle's outputs (n + 1, N_OUT)."""
    n = round(FLIGHT_S / sim.dt_s)
    rows = [_outputs(sim, fleet, index)]
    for _ in range(n):
        status = sim.step(1)
        assert status == 0, f"t = {sim.t_s:.3f} s: {S.status_text(status)}"
        assert np.all(np.isfinite(fleet.x[index])), f"non-finite state at t = {sim.t_s} s"
        rows.append(_outputs(sim, fleet, index))
    assert sim.t_s == pytest.approx(FLIGHT_S)
    return np.array(rows)


def _outputs(sim, fleet, index):
    for f, out in sim.outputs():
        if f is fleet:
            return out[index].copy()
    raise AssertionError("fleet not in the simulation")


@pytest.mark.parametrize("path", VEHICLE_FILES, ids=IDS)
def test_loads_and_flies_10_s(path, tmp_path):
    vehicle = vehicle_file.load(path)
    assert vehicle.file == path.resolve()
    condition = _trim_condition(vehicle)
    if condition is not None:
        _fly_airplane(vehicle, condition, tmp_path)
        return
    sc_path = _scenario_for(path)
    if sc_path is None:
        pytest.fail(f"{path.name}: no [initial] section and no scenario flies it")
    _fly_body(vehicle, sc_path)


def _fly_airplane(vehicle, condition, tmp_path):
    kcas, alt_ft = condition
    env = environment.standard_env()
    h_m = alt_ft * FT_M
    _T, p_pa, rho, *_ = environment.air(h_m, env.params)
    t = trim.trim(vehicle.model, env, trim.tas_from_cas(kcas * KT_MPS, p_pa, rho), h_m)
    assert t.residual < 1e-9
    sc = _trimmed_scenario(tmp_path, vehicle, t, env)
    sim = Simulation(sc)
    fleet = sim.fleets[0]
    fleet.x[0] = t.x  # the whole trimmed state, engine and fuel included
    fleet.u[0] = t.u  # controls fixed at the trim values
    out = _fly(sim, fleet, 0)
    dh = (out[:, D.O_H_MSL_M] - out[0, D.O_H_MSL_M]) / FT_M
    dv = (out[:, D.O_AIRSPEED_MPS] - out[0, D.O_AIRSPEED_MPS]) / KT_MPS
    rates = np.abs(out[:, D.O_P_RADPS : D.O_R_RADPS + 1])
    print(
        f"\n{vehicle.file.stem}: trim {kcas:g} KCAS {alt_ft:g} ft, 10 s hands-off: max |dh| "
        f"{np.max(np.abs(dh)):.3g} ft, max |dV| {np.max(np.abs(dv)):.3g} kt, max |rate| "
        f"{np.max(rates):.3g} rad/s"
    )
    assert out[-1, D.O_N_M] == pytest.approx(FLIGHT_S * t.v_tas_mps, rel=0.01)
    assert np.max(np.abs(dh)) < 5.0
    assert np.max(np.abs(dv)) < 1.0
    assert np.max(rates) < 0.01


def _fly_body(vehicle, sc_path):
    sc = scenario.load(sc_path)
    sim = Simulation(sc)
    ours = {spec.name for spec in sc.vehicles if spec.vehicle.file == vehicle.file}
    found = [(fleet, i) for name, fleet, i in sim.vehicles() if name in ours]
    assert found, f"{sc_path.name} does not fly {vehicle.file.name}"
    fleet, index = found[0]
    out = _fly(sim, fleet, index)
    speed = np.linalg.norm(out[:, D.O_VN_MPS : D.O_VD_MPS + 1], axis=1)
    omega = np.linalg.norm(out[:, D.O_P_I_RADPS : D.O_R_I_RADPS + 1], axis=1)
    p = vehicle.model.params
    j = np.array(
        [
            [p[D.VP_IXX], -p[D.VP_IXY], -p[D.VP_IXZ]],
            [-p[D.VP_IXY], p[D.VP_IYY], -p[D.VP_IYZ]],
            [-p[D.VP_IXZ], -p[D.VP_IYZ], p[D.VP_IZZ]],
        ]
    )
    eig = np.linalg.eigvalsh(j)
    # These bodies have no aerodynamic moment but damping, so their rotational energy
    # 0.5 omega.J omega cannot grow: |omega| <= |omega_0| sqrt(I_max / I_min).
    omega_max = omega[0] * math.sqrt(eig[-1] / eig[0]) * (1.0 + 1e-9) + 1e-12
    t = np.arange(len(speed)) * sim.dt_s
    print(
        f"\n{vehicle.file.stem} ({sc_path.stem}): 10 s, speed {speed[0]:.3f} -> "
        f"{speed[-1]:.3f} m/s, |omega| {omega[0]:.4f} -> {omega[-1]:.4f} rad/s "
        f"(max {np.max(omega):.4f}, bound {omega_max:.4f})"
    )
    # No faster than free fall (1 m/s for the Earth's rotation and the gravity model).
    assert np.all(speed <= speed[0] + G_MPS2 * t + 1.0)
    assert np.all(omega <= omega_max)


# ------------------------------------------------------------------------- broken copies
def _copy(path, tmp_path):
    """Copy the vehicle file and the CSV files its tables read into tmp_path."""
    dst = tmp_path / path.name
    shutil.copy(path, dst)
    for csv_name in _csv_files(path):
        (dst.parent / csv_name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(path.parent / csv_name, dst.parent / csv_name)
    return dst


def _tables(path):
    with open(path, "rb") as f:
        return tomllib.load(f).get("aerodynamics", {}).get("tables", [])


def _csv_files(path):
    return [t["values_csv"] for t in _tables(path) if "values_csv" in t]


def _expect_error(copy, key):
    with pytest.raises(ConfigError) as info:
        vehicle_file.load(copy)
    e = info.value
    assert Path(e.file).resolve() == copy.resolve(), str(e)
    assert e.key == key, str(e)
    assert str(copy) in str(e) and key in str(e)
    print(f"\n{e}")
    return e


def _insert_after(text, header, line):
    """Insert ``line`` right after the line ``header`` (a TOML table header)."""
    lines = text.split("\n")
    i = lines.index(header)
    return "\n".join(lines[: i + 1] + [line] + lines[i + 1 :])


@pytest.mark.parametrize("path", VEHICLE_FILES, ids=IDS)
def test_unknown_key_fails(path, tmp_path):
    copy = _copy(path, tmp_path)
    text = path.read_text()
    copy.write_text("wingspan_ft = 30.0\n" + text)
    _expect_error(copy, "wingspan_ft")
    copy.write_text(_insert_after(text, "[mass]", "mass_lb = 1980.0"))
    _expect_error(copy, "mass.mass_lb")


@pytest.mark.parametrize("path", VEHICLE_FILES, ids=IDS)
def test_nan_number_fails(path, tmp_path):
    copy = _copy(path, tmp_path)
    text = path.read_text()
    broken, n = re.subn(r"(?m)^mass_kg = .*$", "mass_kg = nan", text)
    assert n == 1
    copy.write_text(broken)
    e = _expect_error(copy, "mass.mass_kg")
    assert "finite" in e.problem
    head, ref = text.split("[reference]", 1)
    ref, n = re.subn(r"(?m)^span_m = .*$", "span_m = -nan", ref, count=1)
    broken = head + "[reference]" + ref
    assert n == 1
    copy.write_text(broken)
    _expect_error(copy, "reference.span_m")
    if "[initial]" in text:
        broken, n = re.subn(r"(?m)^kcas = .*$", "kcas = nan", text)
        assert n == 1
        copy.write_text(broken)
        _expect_error(copy, "initial.kcas")


TABLE_FILES = [p for p in VEHICLE_FILES if _tables(p)]


def _inline_values_span(text, i):
    """(start, end) of the list after ``values = [`` in aerodynamic table i, an inline one
    (the first such line after the i-th ``[[aerodynamics.tables]]`` header)."""
    headers = [m.end() for m in re.finditer(r"(?m)^\[\[aerodynamics\.tables\]\]", text)]
    start = re.compile(r"(?m)^values = \[").search(text, headers[i]).end() - 1
    depth = 0
    for i in range(start, len(text)):
        if text[i] == "[":
            depth += 1
        elif text[i] == "]":
            depth -= 1
            if depth == 0:
                return start, i + 1
    raise AssertionError("unbalanced values list")


@pytest.mark.skipif(not TABLE_FILES, reason="no table vehicle")
@pytest.mark.parametrize("path", TABLE_FILES, ids=[p.stem for p in TABLE_FILES])
def test_wrong_table_fails(path, tmp_path):
    text = path.read_text()
    tabs = _tables(path)
    inline = [i for i, t in enumerate(tabs) if "values" in t]
    from_csv = [i for i, t in enumerate(tabs) if "values_csv" in t]
    assert inline or from_csv
    for i in inline:
        copy = _copy(path, tmp_path)
        start, end = _inline_values_span(text, i)
        values = tomllib.loads("v = " + text[start:end])["v"]
        # One value (1-D) or row (2-D) too few, then a NaN value.
        copy.write_text(text[:start] + repr(values[:-1]) + text[end:])
        e = _expect_error(copy, f"aerodynamics.tables[{i}].values")
        assert "shape" in e.problem
        flat = np.array(values, dtype=float)
        flat.flat[0] = math.nan
        copy.write_text(text[:start] + repr(flat.tolist()) + text[end:])  # repr: nan
        e = _expect_error(copy, f"aerodynamics.tables[{i}].values")
        assert "finite" in e.problem
        # A ragged nested list (rows of different lengths) for a 2-D table.
        if isinstance(values[0], list) and len(values) > 1:
            ragged = [values[0][:-1]] + values[1:]
            copy.write_text(text[:start] + repr(ragged) + text[end:])
            _expect_error(copy, f"aerodynamics.tables[{i}].values")
    for i in from_csv:
        copy = _copy(path, tmp_path)
        csv = copy.parent / tabs[i]["values_csv"]
        original = csv.read_text()
        lines = original.rstrip("\n").split("\n")
        csv.write_text("\n".join(lines[:-1]) + "\n")  # one row short
        e = _expect_error(copy, f"aerodynamics.tables[{i}].values_csv")
        assert "shape" in e.problem
        data = [n for n, ln in enumerate(lines) if ln.strip() and not ln.startswith("#")]
        cells = lines[data[0]].split(",")
        lines_nan = list(lines)
        lines_nan[data[0]] = ",".join(["nan", *cells[1:]])
        csv.write_text("\n".join(lines_nan) + "\n")
        e = _expect_error(copy, f"aerodynamics.tables[{i}].values_csv")
        assert "finite" in e.problem
        lines_short = list(lines)
        lines_short[data[0]] = ",".join(cells[:-1])  # a row one column short
        csv.write_text("\n".join(lines_short) + "\n")
        _expect_error(copy, f"aerodynamics.tables[{i}].values_csv")
        csv.write_text(original)


# ------------------------------------------------------------------------- loader checks
SPHERE = (vehicle_file.VEHICLE_DIR / "nesc_sphere.toml").read_text()
TABLE = """
[[aerodynamics.tables]]
output = "C_D"
axes = [{ variable = "alpha", unit = "deg", breakpoints = [-10.0, 0.0, 10.0] }]
values = [0.2, 0.1, 0.2]
"""


@pytest.mark.parametrize(
    "change, key, words",
    [
        (('variable = "alpha"', 'variable = "C_L"'), "aerodynamics.tables[0].axes[0].variable", ""),
        (("values = [", 'factor = "C_Z"\nvalues = ['), "aerodynamics.tables[0].factor", ""),
        (("values = [", 'factor = ["q"]\nvalues = ['), "aerodynamics.tables[0].factor", ""),
        (("[0.2, 0.1, 0.2]", "[[0.2, 0.1], [0.2]]"), "aerodynamics.tables[0].values", "numeric"),
        (("[0.2, 0.1, 0.2]", '["a", 0.1, 0.2]'), "aerodynamics.tables[0].values", "numeric"),
        (
            ("values = [", 'values_csv = "t.csv"\nvalues = ['),
            "aerodynamics.tables[0].values|values_csv",
            "one",
        ),
        (("[-10.0, 0.0, 10.0]", "10.0"), "aerodynamics.tables[0].axes[0].breakpoints", "list"),
        (("axes = [", "axes = 3 #"), "aerodynamics.tables[0].axes", "list"),
    ],
    ids=["C_L_axis", "C_Z_factor", "list_factor", "ragged", "text", "both", "bp", "axes"],
)
def test_bad_table_fails(tmp_path, change, key, words):
    path = tmp_path / "v.toml"
    path.write_text(SPHERE + TABLE.replace(*change))
    e = _expect_error(path, key)
    assert words in e.problem


@pytest.mark.parametrize(
    "line, key",
    [
        ("p_deg = [-10.0, 10.0]", "p_deg"),  # a rate with an angle's unit
        ("alpha_dps = [-10.0, 10.0]", "alpha_dps"),  # an angle with a rate's unit
        ("alpha = [-0.1, 0.2]", "alpha"),  # an angle without its unit
        ("mach_deg = [0.0, 0.3]", "mach_deg"),  # a unit on a number
        ("C_L = [-1.0, 2.0]", "C_L"),  # not an input: no domain
        ("alpha_deg = [10.0, -10.0]", "alpha_deg"),
    ],
)
def test_bad_domain_fails(tmp_path, line, key):
    path = tmp_path / "v.toml"
    path.write_text(SPHERE + f"\n[aerodynamics.domain]\n{line}\n")
    _expect_error(path, f"aerodynamics.domain.{key}")


def test_good_domain_and_csv_table(tmp_path):
    path = tmp_path / "v.toml"
    (tmp_path / "t.csv").write_text("# C_D of alpha\n0.2\n0.1\n0.2\n")
    text = TABLE.replace("values = [0.2, 0.1, 0.2]", 'values_csv = "t.csv"')
    domain = (
        "\n[aerodynamics.domain]\nalpha_deg = [-10.0, 10.0]\nq_dps = [-5.0, 5.0]\nmach = [0, 1]\n"
    )
    path.write_text(SPHERE + domain + text)
    m = vehicle_file.load(path).model
    assert m.aero_domain[0] == pytest.approx(np.radians([-10.0, 10.0]))
    assert m.aero_domain[4] == pytest.approx(np.radians([-5.0, 5.0]))
    assert m.tab_val[:3] == pytest.approx([0.2, 0.1, 0.2])


@pytest.mark.parametrize(
    "body, key",
    [
        ("kcas = 0.0\nalt_ft = 4000.0", "initial.kcas"),
        ("kcas = 90.0", "initial.alt_ft"),
        ("kcas = 90.0\nalt_ft = 1e6", "initial.alt_ft"),
        ("kcas = 90.0\nalt_ft = 4000.0\ngamma_deg = 3.0", "initial.gamma_deg"),
    ],
)
def test_bad_initial_fails(tmp_path, body, key):
    path = tmp_path / "v.toml"
    path.write_text(SPHERE.replace("[mass]", f"[initial]\n{body}\n\n[mass]"))
    _expect_error(path, key)


@pytest.mark.parametrize(
    "body, key, words",
    [
        ('[autopilot.ardupilot]\noutputs = [[0, "roll", "centred"]]', "outputs", "channel"),
        (
            '[autopilot.ardupilot]\noutputs = [[1, "roll", "centred"], [1, "yaw", "centred"]]',
            "outputs",
            "each once",
        ),
        ('[autopilot.ardupilot]\noutputs = [[1, "elevator", "centred"]]', "outputs", "control"),
        ('[autopilot.ardupilot]\noutputs = [[1, "roll", "linear"]]', "outputs", "kind"),
        ("[autopilot.ardupilot]\noutputs = []", "outputs", "list"),
        ('[autopilot.px4]\nairframe = "x"\nmix = { roll = [[16, 1.0]] }', "mix.roll", "index"),
        ('[autopilot.px4]\nairframe = "x"\nmix = { roll = [[1, nan]] }', "mix.roll", "weight"),
        ('[autopilot.px4]\nairframe = "x"\nmix = { spin = [[1, 1.0]] }', "mix.spin", "control"),
        ("[autopilot.px4]\nmix = { roll = [[1, 1.0]] }", "px4.airframe", "missing"),
        ("[autopilot.qgc]\nx = 1", "autopilot.qgc", "unknown"),
    ],
)
def test_bad_autopilot_outputs_fail(tmp_path, body, key, words):
    path = tmp_path / "v.toml"
    path.write_text(SPHERE.replace("[mass]", f"{body}\n\n[mass]"))
    with pytest.raises(ConfigError) as info:
        vehicle_file.load(path)
    assert key in str(info.value) and words in str(info.value), str(info.value)


@pytest.mark.parametrize(
    "line, said",
    [
        ("0.1, abc, 0.3", "line 3, column 2: 'abc' is not a number"),
        ("0.1, 0.2, 0.3, 0.4", "line 3 has 4 values, line 2 has 3"),
    ],
)
def test_a_bad_csv_table_line_is_named_by_its_line_and_column(tmp_path, line, said):
    from sitl.runtime.vehicle_file import read_csv_numbers

    path = tmp_path / "t.csv"
    path.write_text(f"# a comment\n1, 2, 3  # trailing comment\n{line}\n\n4, 5, 6\n")
    with pytest.raises(ValueError, match=re.escape(said)):
        read_csv_numbers(path)
    path.write_text("# a comment\n1, 2, 3  # trailing comment\n\n4, 5, 6\n")
    assert read_csv_numbers(path).tolist() == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
