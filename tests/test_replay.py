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
