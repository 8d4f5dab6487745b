"""The command line: sitl run --vehicle/--start, sitl trim, sitl vehicles, the embedded default."""

import numpy as np
import pytest
from conftest import read_log


@pytest.mark.parametrize("vehicle", ["c172", "pa28", "c172_multipoint"])
def test_start_air_is_trimmed(sitl, tmp_path, vehicle):
    log = tmp_path / "air.csv"
    sitl(
        "run",
        "--vehicle",
        vehicle,
        "--start",
        "air",
        "--duration",
        10,
        "--speedup",
        "max",
        "--no-mavlink",
        "--log",
        log,
    )
    c = read_log(log)
    assert np.ptp(c["h_msl_m"]) < 2.0  # level: trimmed relative to the air, wind included
    assert np.ptp(c["airspeed_mps"]) < 0.5
    assert c["airspeed_mps"][0] > 30.0


def test_start_runway_rests_on_gear_engine_idling(sitl, tmp_path):
    log = tmp_path / "runway.csv"
    sitl(
        "run",
        "--start",
        "runway",
        "--duration",
        10,
        "--speedup",
        "max",
        "--no-mavlink",
        "--log",
        log,
    )
    c = read_log(log)
    assert np.all(c["wow"] == 7)  # nose and both mains on the ground, nothing else
    assert np.hypot(np.ptp(c["n_m"]), np.ptp(c["e_m"])) < 0.01
    assert np.all(c["rpm"][-10:] > 500.0)  # idling, not stopped
    assert 0.0 < c["pitch_deg"][-1] < 5.0


def test_default_scenario_is_the_c172_on_the_runway(sitl, tmp_path):
    log = tmp_path / "default.csv"
    proc = sitl("run", "--duration", 2, "--speedup", "max", "--no-mavlink", "--log", log)
    assert "C172" in proc.stdout
    c = read_log(log)
    assert np.all(c["wow"] == 7) and np.all(np.abs(c["vn_mps"]) < 0.01)


def test_vehicles_lists_airplanes(sitl):
    out = sitl("vehicles").stdout
    for name in ("c172", "c172_multipoint", "pa28"):
        assert name in out


def test_unknown_start_or_vehicle_is_a_clear_error(sitl):
    proc = sitl("run", "--vehicle", "no_such_plane", "--duration", 1, "--no-mavlink", check=False)
    assert proc.returncode == 2 and "no_such_plane" in proc.stderr


def test_trim_sets_the_propeller_lever_and_prints_blade_and_manifold(sitl):
    import json

    proc = sitl("trim", "--vehicle", "pa28", "--kcas", 90, "--alt-ft", 4000)
    assert "blade_deg" in proc.stdout and "manifold_inhg" in proc.stdout
    args = ("trim", "--vehicle", "pa28", "--kcas", 90, "--alt-ft", 4000, "--json")
    r = json.loads(sitl(*args, "--propeller", 0.75).stdout)
    assert r["rpm"] == pytest.approx(2200.0)  # 700 + 0.75 (2700 - 700): governed
    assert 11.0 < r["blade_deg"] < 27.0
    assert 15.0 < r["manifold_inhg"] < 26.0
    bad = sitl(*args, "--propeller", 1.5, check=False)
    assert bad.returncode == 2 and "--propeller" in bad.stderr and "1.5" in bad.stderr


def test_trim_that_cannot_be_flown_says_why_without_a_traceback(sitl):
    """70 KCAS at 4000 ft with the PA-28's governor at 1700 rpm: more power than the
    engine gives there."""
    args = ("trim", "--vehicle", "pa28", "--kcas", 70, "--alt-ft", 4000, "--propeller", 0.5)
    proc = sitl(*args, check=False)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert "pa28.toml" in proc.stderr and "70 KCAS" in proc.stderr
    assert "throttle full" in proc.stderr


@pytest.mark.parametrize("option", ["--log", "--record", "--tlog"])
def test_an_output_file_that_cannot_be_written_is_one_line_naming_it(sitl, tmp_path, option):
    path = tmp_path / "no_such_dir" / "out.file"
    args = ("run", "--duration", 1, "--speedup", "max", "--no-view", "--no-zenoh")
    args += ("--gcs", "off", "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", "off")
    proc = sitl(*args, option, path, check=False)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"sitl: error: {option + ': ' if option == '--tlog' else ''}{path}: " in proc.stderr
    assert "No such file or directory" in proc.stderr


def test_a_replay_that_cannot_be_read_is_one_line_naming_the_file(sitl, tmp_path):
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"bad": 1}\n')
    for path in (bad, tmp_path / "missing.jsonl"):
        proc = sitl("replay", path, check=False)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.startswith("sitl: error: ") and str(path) in proc.stderr


@pytest.mark.parametrize(
    "option, value, said",
    [
        ("--view-rate", "0", "finite rate > 0"),
        ("--view-rate", "nan", "finite rate > 0"),
        ("--view-rate", "-5", "finite rate > 0"),
        ("--control", "throttle=2", "throttle = 2: must lie in 0..1"),
        ("--control", "magnetos=4", "magnetos = 4: must lie in 0..3"),
        ("--control", "pitch=up", "expected a number, got 'up'"),
        ("--duration", "inf", "must be a finite number > 0"),
        ("--speedup", "fast", "must be a number > 0, or 0 or 'max', got 'fast'"),
        ("--speedup", "-2", "got '-2'"),
        ("--rate", "0.01", "must lie in 1..1000 Hz"),
    ],
)
def test_a_bad_run_option_is_refused_before_anything_starts(sitl, option, value, said):
    proc = sitl("run", "--duration", 1, "--no-mavlink", option, value, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert option in proc.stderr and said in proc.stderr


def test_trim_beyond_the_envelope_with_no_control_on_a_stop_says_so(sitl):
    """200 KCAS is beyond the C172's envelope (Vne 158 KIAS), and no control is on its
    stop when the solver gives up: the error says that no steady flight was found."""
    proc = sitl("trim", "--vehicle", "c172", "--kcas", 200, "--alt-ft", 4000, check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "200 KCAS" in proc.stderr and "no steady flight found" in proc.stderr


def test_trim_at_the_default_height_and_where_it_cannot_be(sitl):
    """Without --alt-ft the vehicle file's [initial] altitude (at 0 ft the C172's wheels
    were in the ground and every speed failed on the elevator); outside the atmosphere
    model, or with the gear in the ground, the error says so."""
    ok = sitl("trim", "--vehicle", "c172", "--kcas", 100, "--json")
    assert '"alt_ft": 4000.0' in ok.stdout
    for alt, words in ((0, "in the ground"), (300000, "outside the atmosphere model")):
        proc = sitl("trim", "--vehicle", "c172", "--kcas", 100, "--alt-ft", alt, check=False)
        assert proc.returncode == 1 and words in proc.stderr, proc.stderr


@pytest.mark.parametrize("kind", ["udp", "tcp"])
def test_a_mavlink_port_given_and_taken_is_an_error(sitl, kind):
    """An explicitly asked listening port in use ends the start (two simulators would
    talk as one system to one ground station); the default ports only warn."""
    import socket

    with socket.socket(
        socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    ) as s:
        s.bind(("127.0.0.1", 0))
        if kind == "tcp":
            s.listen()
        port = s.getsockname()[1]
        args = ("run", "--duration", 1, "--no-view", "--no-zenoh", "--gcs", "off")
        other = "tcp" if kind == "udp" else "udp"
        args += (f"--mavlink-{kind}-listen", port, f"--mavlink-{other}-listen", "off")
        proc = sitl(*args, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"sitl: error: MAVLink {kind}-listen 127.0.0.1:{port}:" in proc.stderr
