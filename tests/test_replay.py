"""``sitl run --record`` and ``sitl replay``: a real-time run flown by a ground station
(changing controls every frame, a wind set through PARAM_SET, a reset through
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) is replayed bit for bit: the same CSV, byte for
byte."""

import csv
import math
import signal
import time

import pytest
from conftest import free_port, run_sitl
from pymavlink import mavutil

from sitl.runtime import replay as R


def test_a_flown_run_replays_to_the_same_csv(sitl_process, tmp_path):
    tcp = free_port()
    flown, again, rec = tmp_path / "flown.csv", tmp_path / "again.csv", tmp_path / "run.jsonl"
    sim = sitl_process(
        "--start", "air", "--duration", "8", "--no-view", "--no-zenoh", "--gcs", "off",
        "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
        "--log", flown, "--log-rate", "30", "--record", rec,
        name="recorded", stop_signal=signal.SIGINT,
    )  # fmt: skip
    sim.wait_for("sitl: mavlink tcp")
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255)
    try:
        assert m.wait_heartbeat(timeout=60) is not None
        t0, wind_set, reset = time.monotonic(), False, False
        while sim.proc.poll() is None:
            t = time.monotonic() - t0
            pitch = round(300 * math.sin(2.0 * t))
            m.mav.manual_control_send(1, pitch, round(200 * math.cos(3.0 * t)), 750, 0, 0)
            if t > 1.5 and not wind_set:
                m.mav.param_set_send(1, 1, b"SIM_WIND_SPD", 8.0, 9)
                wind_set = True
            if t > 3.0 and not reset:
                m.mav.command_long_send(1, 1, 246, 0, 1, 0, 0, 0, 0, 0, 0)
                reset = True
            time.sleep(0.03)
    finally:
        m.close()
    rc, _ = sim.stop()
    assert rc == 0, sim.stderr()
    run_sitl("replay", rec, "--log", again)
    assert again.read_bytes() == flown.read_bytes()
    rows = list(csv.DictReader(flown.open()))
    times = [float(r["t_s"]) for r in rows]
    assert any(b < a for a, b in zip(times[:-1], times[1:], strict=True)), "the reset is in the run"
    assert len({r["stick_pitch"] for r in rows}) > 20, "the controls moved"
    assert max(abs(float(r["wind_n_mps"])) + abs(float(r["wind_e_mps"])) for r in rows) > 5.0


def test_a_recording_of_a_changed_vehicle_or_bad_lines_is_refused(tmp_path):
    rec = tmp_path / "run.jsonl"
    run_sitl(
        "run", "--start", "air", "--duration", "0.5", "--speedup", "max", "--no-view",
        "--no-zenoh", "--no-mavlink", "--no-progress", "--record", rec,
    )  # fmt: skip
    header, records = R.read(rec)
    assert header["format"] == R.FORMAT and sum(r["n"] for r in records) == 60
    lines = rec.read_text().splitlines()
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join([lines[0], "{not json", *lines[1:]]) + "\n")
    with pytest.raises(R.ReplayError, match=r"bad.jsonl:2: not JSON"):
        R.read(bad)
    changed = tmp_path / "changed.jsonl"
    name = next(iter(header["sha256"]))
    changed.write_text(lines[0].replace(header["sha256"][name], "0" * 64) + "\n")
    with pytest.raises(R.ReplayError, match="has changed since the recording"):
        R.replay(changed)
    cut = tmp_path / "cut.jsonl"  # killed while writing its last line: replayed to there
    cut.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:5])
    assert R.replay(cut).steps == 60 - records[-1]["n"]


def test_a_manoeuvre_replays_to_the_same_csv_at_its_edges(tmp_path):
    """A 3-2-1-1 (controls that change on sampled steps, where the log samples too):
    the replay's CSV is the flown one, byte for byte, edges included."""
    flown, again, rec = tmp_path / "flown.csv", tmp_path / "again.csv", tmp_path / "run.jsonl"
    run_sitl(
        "run", "--start", "air", "--manoeuvre", "3211-elevator", "--duration", "5",
        "--speedup", "max", "--no-view", "--no-zenoh", "--no-mavlink", "--no-progress",
        "--log", flown, "--record", rec,
    )  # fmt: skip
    run_sitl("replay", rec, "--log", again)
    assert again.read_bytes() == flown.read_bytes()
    assert len({r["stick_pitch"] for r in csv.DictReader(flown.open())}) >= 3


@pytest.mark.parametrize(
    "line, words",
    [
        ('{"n": "x"}', "n = 'x': expected a step count"),
        ('{"n": 1, "at": -4}', "at = -4: expected a step number"),
        ('{"n": 1, "dt_s": 0}', "dt_s = 0: expected a time step > 0"),
        ('{"n": 1, "speed": 3}', "unknown key 'speed'"),
        ('{"n": 1, "u": {"7": "AAAA"}}', "u: fleet 7: the scenario has 1"),
        ('{"n": 1, "env": {"gravity": "AAAA"}}', "env 'gravity': not a part"),
        ('{"n": 1, "x": {"0": "AAAA"}}', "fleet 0 x: not an array of shape"),
    ],
)
def test_a_bad_step_line_is_named_before_anything_flies(tmp_path, line, words):
    rec = tmp_path / "run.jsonl"
    run_sitl(
        "run", "--start", "air", "--duration", "0.1", "--speedup", "max", "--no-view",
        "--no-zenoh", "--no-mavlink", "--no-progress", "--record", rec,
    )  # fmt: skip
    lines = rec.read_text().splitlines()
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join([lines[0], lines[1], line, *lines[2:]]) + "\n")
    proc = run_sitl("replay", bad, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"bad.jsonl:3: {words}" in proc.stderr, proc.stderr
