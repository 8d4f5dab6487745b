"""sitl sweep: distributions, seeds, metrics and events against hand-computed cases, the
Parquet schema, batches, and the command line."""

import math
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from sitl.runtime.config import ConfigError
from sitl.tools import sweep

G = 9.80665

DROP = """
name = "drop"
[simulation]
dt_s = 0.01
integrator = "rk4"
[earth]
model = "flat"
gravity_mps2 = 9.80665
[origin]
h_m = 0.0
[[vehicle]]
name = "ball"
model = "nesc_sphere_nodrag"
[vehicle.initial]
n_m = 0.0
e_m = 0.0
h_msl_m = 1000.0
v_ned_mps = [0.0, 0.0, 0.0]
"""

DROP_SWEEP = """
name = "drop"
scenario = "drop.toml"
runs = 6
seed = 7
duration_s = 2.0
batch_size = 4
[[vary]]
key = "vehicle.initial.h_msl_m"
dist = "grid"
values = [1000.0, 500.0, 2000.0]
[[metric]]
name = "fell_10m_s"
event = "h_agl_m < 990 and h_agl_m > 900"
[[metric]]
name = "sink_at_10m"
event = "h_agl_m < 990 and h_agl_m > 900"
value = "sink_mps"
[[metric]]
name = "late_s"
event = "t_s > 1.005"
[[metric]]
name = "fast_after_late_s"
event = "sink_mps > 1.0"
after = "late_s"
[[metric]]
name = "h_end"
end = "h_agl_m"
[[metric]]
name = "sink_max"
max = "sink_mps"
[[metric]]
name = "h_min"
min = "h_agl_m"
"""


def _write(tmp_path, sweep_text=DROP_SWEEP, scenario_text=DROP):
    (tmp_path / "drop.toml").write_text(scenario_text)
    f = tmp_path / "sweep.toml"
    f.write_text(sweep_text)
    return f


def test_events_extremes_and_end_values_match_free_fall_by_hand(tmp_path):
    """A dragless ball dropped from rest: h = h0 - g t^2 / 2 (RK4 integrates it exactly).
    Events are recorded at the first state (every 0.01 s) where they hold."""
    sw = sweep.load(_write(tmp_path))
    rows = sweep.run_local(sw)
    assert [r["run"] for r in rows] == list(range(6))
    r = rows[0]
    assert r["vehicle.initial.h_msl_m"] == 1000.0
    t_10m = math.ceil(math.sqrt(2 * 10 / G) / 0.01) * 0.01  # first sample past 10 m: 1.43
    assert r["fell_10m_s"] == pytest.approx(t_10m, abs=1e-9)
    assert r["sink_at_10m"] == pytest.approx(G * t_10m, rel=1e-9)
    assert r["late_s"] == pytest.approx(1.01, abs=1e-9)
    # sink > 1 m/s held long before: from the sample where "late_s" happened on.
    assert r["fast_after_late_s"] == pytest.approx(1.01, abs=1e-9)
    assert r["h_end"] == pytest.approx(1000 - G * 2.0**2 / 2, abs=1e-6)
    assert r["h_min"] == pytest.approx(r["h_end"], abs=1e-12)
    assert r["sink_max"] == pytest.approx(G * 2.0, rel=1e-9)
    assert r["t_end_s"] == pytest.approx(2.0, abs=1e-9) and r["status"] == "ok"
    # From 500 m and 2000 m the 10 m event (kept between 900 and 990 m) never happens.
    for row in (rows[1], rows[2]):
        assert math.isnan(row["fell_10m_s"]) and math.isnan(row["sink_at_10m"])
        assert row["h_end"] == pytest.approx(row["vehicle.initial.h_msl_m"] - 2 * G, abs=1e-6)
    # Grid: run k takes point k mod 3.
    assert [r["vehicle.initial.h_msl_m"] for r in rows] == [1000.0, 500.0, 2000.0] * 2


def test_runs_are_the_same_in_a_batch_spread_over_the_cores(tmp_path):
    """40 runs in one batch (stepped over the cores) and each alone (serially)."""
    text = DROP_SWEEP.replace("runs = 6", "runs = 40").replace("batch_size = 4", "batch_size = 40")
    text = text.replace(
        'dist = "grid"\nvalues = [1000.0, 500.0, 2000.0]',
        'dist = "uniform"\nlow = 950.0\nhigh = 1050.0',
    )
    sw = sweep.load(_write(tmp_path, text))
    together = sweep.run_local(sw)
    assert len(sweep.batches(sw)) == 1
    for k in (0, 17, 39):
        assert sweep.same_row(sweep.fly_batch(sw, [k])[0], together[k])
    assert len({r["fell_10m_s"] for r in together}) > 10  # the runs differ


def test_a_stop_condition_ends_a_run_where_it_first_holds(tmp_path):
    sw = sweep.load(
        _write(
            tmp_path, DROP_SWEEP.replace("batch_size = 4", 'stop = "h_agl_m < 985"\nbatch_size = 4')
        )
    )
    rows = sweep.run_local(sw, 3)
    t_stop = math.ceil(math.sqrt(2 * 15 / G) / 0.01) * 0.01
    assert rows[0]["t_end_s"] == pytest.approx(t_stop, abs=1e-9)
    assert rows[0]["h_end"] == pytest.approx(1000 - G * t_stop**2 / 2, abs=1e-6)
    assert rows[1]["t_end_s"] == 0.0  # from 500 m: below 985 m at once
    assert rows[2]["t_end_s"] == pytest.approx(2.0, abs=1e-9)  # from 2000 m: never


RANDOM = """
name = "random"
scenario = "drop.toml"
runs = 4000
seed = 11
duration_s = 0.01
[[vary]]
key = "wind.speed_mps"
dist = "uniform"
low = 2.0
high = 5.0
[[vary]]
key = "atmosphere.temperature_offset_K"
dist = "normal"
mean = 1.0
std = 10.0
min = -5.0
max = 20.0
[[vary]]
key = "wind.from_deg"
dist = "choice"
values = [0.0, 90.0, 270.0]
weights = [2.0, 1.0, 1.0]
[[vary]]
key = "origin.ground_slope_deg"
dist = "grid"
values = [0.0, 1.0]
[[vary]]
key = "vehicle.initial.yaw_deg"
dist = "grid"
values = [10.0, 20.0, 30.0]
[[metric]]
name = "h"
end = "h_agl_m"
"""


def test_distributions_draw_what_they_say(tmp_path):
    sw = sweep.load(_write(tmp_path, RANDOM))
    draws = [sweep.inputs(sw, k) for k in range(sw.runs)]
    u = np.array([d["wind.speed_mps"] for d in draws])
    assert u.min() >= 2.0 and u.max() <= 5.0
    assert u.mean() == pytest.approx(3.5, abs=0.05)
    t = np.array([d["atmosphere.temperature_offset_K"] for d in draws])
    assert t.min() >= -5.0 and t.max() <= 20.0
    # A normal(1, 10) truncated to [-5, 20]: its mean by hand (phi, Phi of the bounds).
    a, b = (-5 - 1) / 10, (20 - 1) / 10
    pdf = lambda z: math.exp(-z * z / 2) / math.sqrt(2 * math.pi)  # noqa: E731
    cdf = lambda z: 0.5 * (1 + math.erf(z / math.sqrt(2)))  # noqa: E731
    mean = 1 + 10 * (pdf(a) - pdf(b)) / (cdf(b) - cdf(a))
    assert t.mean() == pytest.approx(mean, abs=0.4)
    c = np.array([d["wind.from_deg"] for d in draws])
    assert set(c) == {0.0, 90.0, 270.0}
    assert np.mean(c == 0.0) == pytest.approx(0.5, abs=0.03)
    # Two grid axes: their product (6 points), run k at point k mod 6, first axis slowest.
    pts = [(d["origin.ground_slope_deg"], d["vehicle.initial.yaw_deg"]) for d in draws[:7]]
    assert pts == [(0.0, 10.0), (0.0, 20.0), (0.0, 30.0), (1.0, 10.0), (1.0, 20.0), (1.0, 30.0)] + [
        (0.0, 10.0)
    ]


def test_a_runs_draws_and_seed_depend_on_the_sweep_seed_and_its_index_only(tmp_path):
    sw = sweep.load(_write(tmp_path, RANDOM))
    rng = np.random.default_rng(np.random.SeedSequence([11, 123, 1]))
    by_hand = float(rng.uniform(2.0, 5.0))
    assert sweep.inputs(sw, 123)["wind.speed_mps"] == by_hand
    assert sweep.run_seed(11, 123) == sweep.run_seed(11, 123)
    seeds = {sweep.run_seed(11, k) for k in range(1000)}
    assert len(seeds) == 1000 and max(seeds) < 2**53
    assert sweep.run_seed(12, 123) != sweep.run_seed(11, 123)


TAKEOFF_SHORT = """
name = "takeoff"
scenario = "default"
start = "runway"
runs = 12
seed = 3
duration_s = 30.0
stop = "h_agl_m > 17"
batch_size = 5
[controls]
throttle = 1.0
parking_brake = 0.0
[[pilot]]
control = "pitch"
when = "airspeed_mps > 28"
hold = "pitch_deg"
target = 8.0
gain = 0.08
damp = "q_radps"
damp_gain = 0.5
[[pilot]]
control = "roll"
hold = "roll_deg"
target = 0.0
gain = 0.05
damp = "p_radps"
damp_gain = 0.3
[[vary]]
key = "vehicle.controls.payload_kg"
dist = "uniform"
low = 0.0
high = 250.0
[[vary]]
key = "turbulence.w20_mps"
dist = "uniform"
low = 0.0
high = 6.0
[[vary]]
key = "pilot[0].target"
dist = "choice"
values = [7.0, 9.0]
[[metric]]
name = "liftoff_s"
event = "wow < 0.5 and h_agl_m > 1.2"
[[metric]]
name = "roll_m"
event = "wow < 0.5 and h_agl_m > 1.2"
value = "dist_m"
[[metric]]
name = "max_pitch"
max = "pitch_deg"
"""


def test_a_run_is_bit_identical_alone_and_in_any_batch(tmp_path):
    """Turbulence (seeded per run), payload and the pilot's target vary: run k flown
    alone, in batches of 5 and of 12 gives the same row, bit for bit."""
    sw = sweep.load(_write(tmp_path, TAKEOFF_SHORT))
    by5 = sweep.run_local(sw)
    sw.batch_size = 12
    by12 = sweep.run_local(sw)
    alone = [sweep.fly_batch(sw, [k])[0] for k in (0, 7, 11)]
    assert all(sweep.same_row(a, b) for a, b in zip(by5, by12, strict=True))
    assert (
        sweep.same_row(alone[0], by5[0])
        and sweep.same_row(alone[1], by5[7])
        and sweep.same_row(alone[2], by5[11])
    )
    # The runs took off, heavier ones later, and the pilot held the pitch it was given.
    lift = np.array([r["liftoff_s"] for r in by5])
    assert np.all(np.isfinite(lift)) and np.all(lift > 8) and np.all(lift < 30)
    pay = np.array([r["vehicle.controls.payload_kg"] for r in by5])
    assert np.corrcoef(pay, lift)[0, 1] > 0.5
    for r in by5:
        assert r["max_pitch"] < r["pilot[0].target"] + 2.5


def test_an_engine_failure_at_a_time_takes_the_thrust(tmp_path):
    text = """
name = "engine"
scenario = "default"
start = "air"
runs = 2
duration_s = 6.0
[[vary]]
key = "fail.engine_s"
dist = "grid"
values = [2.0, 100.0]
[[metric]]
name = "thrust_end"
end = "thrust_n"
[[metric]]
name = "thrust_max"
max = "thrust_n"
"""
    rows = sweep.run_local(sweep.load(_write(tmp_path, text)))
    failed, running = rows
    assert running["thrust_end"] > 300.0
    assert failed["thrust_max"] > 300.0 and failed["thrust_end"] < 0.0  # windmilling


def test_manoeuvres_are_added_to_the_controls_at_their_times(tmp_path):
    """A throttle doublet (+-0.2 for 1 s each) on a throttle of 0.5, its start varied:
    the throttle the model saw (the log's column) steps exactly at the pulses' edges."""
    text = """
name = "doublet"
scenario = "default"
start = "air"
runs = 2
duration_s = 6.0
manoeuvres = ["doublet-throttle,amplitude=0.2,pulse_s=1.0,start_s=2.0"]
[controls]
throttle = 0.5
[[vary]]
key = "manoeuvre[0].start_s"
dist = "grid"
values = [2.0, 3.5]
[[metric]]
name = "up_s"
event = "throttle > 0.6"
[[metric]]
name = "down_s"
event = "throttle < 0.4"
[[metric]]
name = "max"
max = "throttle"
[[metric]]
name = "min"
min = "throttle"
[[metric]]
name = "end"
end = "throttle"
"""
    rows = sweep.run_local(sweep.load(_write(tmp_path, text)))
    dt = 1.0 / 120.0
    for r, t0 in zip(rows, (2.0, 3.5), strict=True):
        assert r["manoeuvre[0].start_s"] == t0
        # The first state at or after the edge: within a step of it (the time is summed
        # step by step, so 240 steps of 1/120 s may fall a rounding short of 2 s).
        assert t0 - 1e-9 <= r["up_s"] <= t0 + dt + 1e-9
        assert r["down_s"] - r["up_s"] == pytest.approx(1.0, abs=dt + 1e-9)
        assert (r["max"], r["min"], r["end"]) == pytest.approx((0.7, 0.3, 0.5), abs=1e-12)


def test_the_parquet_file_has_one_typed_row_per_run_with_its_inputs(tmp_path):
    sw = sweep.load(_write(tmp_path))
    rows = sweep.run_local(sw)
    path = tmp_path / "out.parquet"
    sweep.write_parquet(sw, list(reversed(rows)), path)
    table = pq.read_table(path)
    assert table.column_names == sweep.columns(sw)
    assert table.column_names[:3] == ["run", "seed", "vehicle.initial.h_msl_m"]
    types = {f.name: str(f.type) for f in table.schema}
    assert types["run"] == "int64" and types["seed"] == "int64" and types["status"] == "string"
    assert types["fell_10m_s"] == "double" and types["vehicle.initial.h_msl_m"] == "double"
    assert table.column("run").to_pylist() == list(range(6))  # in run order
    back = table.to_pylist()
    assert all(sweep.same_row(a, b) for a, b in zip(back, rows, strict=True))
    assert table.schema.metadata[b"sitl.sweep"] == b"drop"


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('event = "t_s > 1.005"', 'event = "t_s >> 1"', "metric[2].event"),
        ('event = "t_s > 1.005"', 'event = "speed > 1"', "metric[2].event"),
        ('end = "h_agl_m"', 'end = "height"', "metric[4].end"),
        ('after = "late_s"', 'after = "h_end"', "metric[3].after"),
        ('dist = "grid"', 'dist = "lognormal"', "vary[0].dist"),
        ('key = "vehicle.initial.h_msl_m"', 'key = "wind.speed"', "wind.speed"),
        ('key = "vehicle.initial.h_msl_m"', 'key = "model.mass.mass"', "mass.mass"),
        ('key = "vehicle.initial.h_msl_m"', 'key = "controls.thrust"', "controls.thrust"),
        ('key = "vehicle.initial.h_msl_m"', 'key = "pilot[0].gain"', "pilot[0].gain"),
    ],
)
def test_a_bad_sweep_file_names_the_file_key_and_value(tmp_path, old, new, key):
    assert old in DROP_SWEEP
    f = _write(tmp_path, DROP_SWEEP.replace(old, new))
    with pytest.raises(ConfigError) as e:
        sweep.load(f)
    assert key in str(e.value)
    assert str(tmp_path) in str(e.value)


@pytest.mark.parametrize(
    ("vary", "key", "words"),
    [
        (  # run 0 draws a good height; the low end of the range is under the ground
            'dist = "uniform"\nlow = -50.0\nhigh = 2000.0',
            "vary[0] (key 'vehicle.initial.h_msl_m') = -50.0",
            "its uniform distribution gives is refused",
        ),
        ('dist = "grid"\nvalues = [1000.0, "high"]', "= 'high'", "expected a number"),
        (
            'dist = "normal"\nmean = 1000.0\nstd = 10.0\nmin = 2000.0',
            "vary[0].min = 2000.0",
            "keeps 0 of the normal's draws",
        ),
    ],
)
def test_a_value_a_distribution_can_give_is_checked_before_anything_flies(
    tmp_path, vary, key, words
):
    text = DROP_SWEEP.replace('dist = "grid"\nvalues = [1000.0, 500.0, 2000.0]', vary)
    with pytest.raises(ConfigError) as e:
        sweep.load(_write(tmp_path, text))
    assert key in str(e.value) and words in str(e.value), str(e.value)


def test_a_metric_may_not_take_a_varied_keys_column(tmp_path):
    text = DROP_SWEEP.replace('name = "h_end"', 'name = "vehicle.initial.h_msl_m"')
    with pytest.raises(ConfigError, match="a varied key has that name"):
        sweep.load(_write(tmp_path, text))


def test_output_places_are_checked_before_flying_and_plot_names_are_files(tmp_path):
    """--out in a missing folder is refused at once; a metric named with a '/' makes a
    plot file of its own (the '/' as '_')."""
    f = _write(tmp_path, DROP_SWEEP.replace('name = "h_end"', 'name = "h/end"'))
    cmd = [sys.executable, "-m", "sitl.cli", "sweep", str(f), "--quiet"]
    bad = subprocess.run(
        [*cmd, "--out", str(tmp_path / "missing" / "r.parquet")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert (
        bad.returncode == 2 and "no writable folder" in bad.stderr and "runs in" not in bad.stdout
    )
    ok = subprocess.run(
        [*cmd, "--out", str(tmp_path / "r.parquet"), "--png", str(tmp_path / "png" / "deep")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "png" / "deep" / "hist_h_end.png").is_file()


def test_an_unknown_variable_in_a_condition_is_named(tmp_path):
    f = _write(tmp_path, DROP_SWEEP.replace('event = "t_s > 1.005"', 'event = "hagl > 17"'))
    with pytest.raises(ConfigError, match="unknown variable 'hagl'; known: "):
        sweep.load(f)


def test_a_propeller_strike_is_a_variable(tmp_path):
    """The C172 at full power on its parking brake: with the stick centred it stands,
    with the stick full forward it noses down until its propeller strikes."""
    scenario_text = (
        (sweep.SWEEP_DIR.parent / "scenarios" / "default.toml")
        .read_text()
        .replace("throttle = 0.0", "throttle = 1.0")
    )
    sweep_text = """
name = "run-up"
scenario = "drop.toml"
runs = 2
duration_s = 4.0
[[vary]]
key = "vehicle.controls.pitch"
dist = "grid"
values = [0.0, -1.0]
[[metric]]
name = "struck"
end = "prop_strike"
[[metric]]
name = "struck_at_s"
event = "prop_strike > 0.5"
"""
    rows = sweep.run_local(sweep.load(_write(tmp_path, sweep_text, scenario_text)))
    assert [r["vehicle.controls.pitch"] for r in rows] == [0.0, -1.0]
    assert [r["struck"] for r in rows] == [0.0, 1.0]
    assert math.isnan(rows[0]["struck_at_s"]) and 0.0 < rows[1]["struck_at_s"] < 4.0


def test_sitl_sweep_writes_parquet_summary_and_plots(tmp_path):
    f = _write(tmp_path)
    out = tmp_path / "r.parquet"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl.cli",
            "sweep",
            str(f),
            "--out",
            str(out),
            "--png",
            str(tmp_path / "png"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert "fell_10m_s" in r.stdout and "6 runs" in r.stdout
    assert "6/6" in r.stderr  # the progress bar
    assert pq.read_table(out).num_rows == 6
    pngs = sorted(p.name for p in (tmp_path / "png").glob("*.png"))
    assert "hist_h_end.png" in pngs and "h_end_vs_vehicle.initial.h_msl_m.png" in pngs
    bad = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "sweep", str(tmp_path / "none.toml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "none.toml" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("address", ["127.0.0.1:{port}", "local:zero", "nowhere"])
def test_a_ray_address_nobody_answers_is_refused_at_once(tmp_path, address):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = address.format(port=port)
    f = _write(tmp_path)
    r = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "sweep", str(f), "--ray", address, "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "--ray" in r.stderr and address in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
