"""Faults a simulator must survive, each against a real ``sitl run`` process on loopback:
a log on a full disk, SIGTERM while the log is being written, the view process killed, a
ground station vanishing and coming back, a Zenoh router restarted under two simulators.
(The autopilots killed and restarted are in test_arduplane.py, test_px4_missions.py and
test_ardupilot.py; a Zenoh peer killed in test_zenoh.py.)"""

import csv
import os
import signal
import subprocess
import sys
import time

from conftest import free_port, wait_until
from pymavlink import mavutil


def said(m, texts, words, after=0):
    """Read link m until a STATUSTEXT since ``texts[after]`` holds ``words`` (30 s at
    most); ``texts`` keeps every one read. Returns how many have been read."""

    def check():
        msg = m.recv_match(type="STATUSTEXT", blocking=True, timeout=1)
        if msg is not None:
            texts.append(msg.text)
        return any(words in t for t in texts[after:])

    wait_until(check, 30.0, f"a STATUSTEXT with {words!r}", period_s=0.0)
    return len(texts)


def assert_flying_in_real_time(m, seconds=3.0):
    """Over ``seconds`` of wall time, link m's ATTITUDE clock advances by at least 2/3
    of it: the simulator still flies, in real time."""
    boot_ms, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        msg = m.recv_match(type="ATTITUDE", blocking=True, timeout=1)
        if msg is not None:
            boot_ms.append(msg.time_boot_ms)
    assert max(boot_ms) - min(boot_ms) > 2000 * seconds / 3.0, boot_ms


def test_a_log_on_a_full_disk_is_an_error_and_the_flight_goes_on(sitl_process):
    """/dev/full fails every write: one clear error (stderr and a STATUSTEXT to the
    ground station), no traceback, and the simulator keeps flying and talking. (One row a
    second: the first write, when the file's buffer fills, comes seconds after the
    ground station is connected.)"""
    tcp = free_port()
    sim = sitl_process(
        "--start", "air", "--no-view", "--no-zenoh", "--gcs", "off",
        "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp, "--log", "/dev/full",
        "--log-rate", "1", name="full", stop_signal=signal.SIGINT,
    )  # fmt: skip
    sim.wait_for("sitl: mavlink tcp")
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255)
    try:
        assert m.wait_heartbeat(timeout=60) is not None
        said(m, [], "/dev/full")
        assert_flying_in_real_time(m)
    finally:
        m.close()
    rc, summary = sim.stop()
    err = sim.stderr()
    assert rc == 0, err
    assert err.count("sitl: error: log /dev/full: No space left on device") == 1, err
    assert "Traceback" not in err
    assert summary["loop"]["finite"] and summary["loop"]["t_s"] > 3.0


def test_sigterm_while_logging_leaves_a_readable_csv(sitl_process, tmp_path):
    """At full speed, logging every step, SIGTERM stops the run cleanly: every row of the
    CSV is complete, and the last one is the simulator's last time."""
    path = tmp_path / "run.csv"
    sim = sitl_process(
        "--start", "air", "--speedup", "max", "--no-view", "--no-zenoh",
        "--no-mavlink", "--no-progress", "--log", path, "--log-rate", "120",
        name="term", stop_signal=signal.SIGTERM,
    )  # fmt: skip
    wait_until(lambda: path.exists() and path.stat().st_size > 2_000_000, 120.0, "a long log")
    rc, summary = sim.stop()
    assert rc == 0, sim.stderr()
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[0], rows[1:]
    assert len(body) > 1000 and all(len(r) == len(head) for r in body)
    times = [float(r[0]) for r in body]
    assert times == sorted(times)
    assert abs(times[-1] - summary["loop"]["t_s"]) < 1e-6


def test_the_view_process_killed_leaves_physics_and_mavlink_flying(sitl_process):
    """SIGKILL to the view's process: reported once (stderr and STATUSTEXT), and the
    simulation and its MAVLink link go on in real time."""
    tcp = free_port()
    sim = sitl_process(
        "--start", "air", "--no-zenoh", "--view-port", "0", "--gcs", "off",
        "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
        name="viewkill", stop_signal=signal.SIGINT,
    )  # fmt: skip
    sim.wait_for("sitl: mavlink tcp")
    sim.wait_for("http://127.0.0.1:")
    m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=255)
    try:
        assert m.wait_heartbeat(timeout=60) is not None
        out = subprocess.run(
            ["pgrep", "-f", "-P", str(sim.proc.pid), "bridge.view --serve"],
            capture_output=True,
            text=True,
        )
        pids = [int(p) for p in out.stdout.split()]
        assert len(pids) == 1, out
        os.kill(pids[0], signal.SIGKILL)
        said(m, [], "view process ended")
        assert_flying_in_real_time(m)
    finally:
        m.close()
    rc, summary = sim.stop()
    err = sim.stderr()
    assert rc == 0, err
    assert err.count("view process ended (signal 9)") == 1, err
    assert "Traceback" not in err and summary["loop"]["finite"]


def test_the_simulator_killed_leaves_no_view_folder_behind(sitl_process):
    """SIGKILL to sitl run: its view process ends (its stdin closes) and removes the
    shared folder of its spec and snapshot, which the killed simulator could not."""
    sim = sitl_process(
        "--start", "air", "--no-zenoh", "--no-mavlink", "--view-port", "0",
        name="simkill", stop_signal=signal.SIGINT,
    )  # fmt: skip
    sim.wait_for("http://127.0.0.1:")
    out = subprocess.run(
        ["pgrep", "-a", "-f", "-P", str(sim.proc.pid), "bridge.view --serve"],
        capture_output=True,
        text=True,
    )
    [line] = out.stdout.splitlines()
    view_pid, spec = int(line.split()[0]), line.split()[-1]
    folder = os.path.dirname(spec)
    assert os.path.basename(folder).startswith("sitl-view-") and os.path.isdir(folder)
    os.kill(sim.proc.pid, signal.SIGKILL)
    sim.proc.wait(30)
    deadline = time.monotonic() + 30.0
    while (os.path.isdir(folder) or _alive(view_pid)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(view_pid), "the view process outlived the simulator"
    assert not os.path.isdir(folder), f"{folder} left behind"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


GCS_SCRIPT = """
import sys, time
from pymavlink import mavutil
m = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sys.argv[1]}", source_system=255)
m.wait_heartbeat(timeout=30)
while True:
    m.mav.manual_control_send(1, 0, 0, 700, 0, 0)
    time.sleep(0.05)
"""


def test_a_ground_station_vanishing_and_coming_back(sitl_process, tmp_path):
    """A ground station flying the airplane is killed: its controls are lost (stick and
    pedals neutral, throttle held) and the simulator flies on; a ground station that
    comes back takes the controls again."""
    tcp = free_port()
    sim = sitl_process(
        "--start", "air", "--no-view", "--no-zenoh", "--gcs", "off",
        "--mavlink-udp-listen", "off", "--mavlink-tcp-listen", tcp,
        name="gcs", stop_signal=signal.SIGINT,
    )  # fmt: skip
    sim.wait_for("sitl: mavlink tcp")
    watcher = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp}", source_system=254)
    texts = []

    def gcs():
        return subprocess.Popen([sys.executable, "-c", GCS_SCRIPT, str(tcp)])

    first = gcs()
    try:
        assert watcher.wait_heartbeat(timeout=60) is not None
        n = said(watcher, texts, "controls from mavlink")
        first.kill()
        first.wait()
        n = said(watcher, texts, "mavlink controls lost", n)
        again = gcs()
        try:
            said(watcher, texts, "controls from mavlink", n)
        finally:
            again.kill()
            again.wait()
    finally:
        if first.poll() is None:
            first.kill()
        watcher.close()
    rc, summary = sim.stop()
    assert rc == 0, sim.stderr()
    assert summary["loop"]["finite"] and summary["loop"]["controls"]["losses"] >= 1


ROUTER_SCRIPT = """
import sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{sys.argv[1]}"]')
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
print("router up", flush=True)
while True:
    time.sleep(1)
"""


def test_a_zenoh_router_restarted_under_two_simulators(sitl_process):
    """Two simulators join a Zenoh router (a separate process, router mode); the router
    is killed and started again on its port: both simulators join it again by
    themselves and their vehicles are heard again through it."""
    from bridge.zenoh_client import Client

    port = free_port()
    router_at = f"tcp/127.0.0.1:{port}"

    def router():
        p = subprocess.Popen(
            [sys.executable, "-c", ROUTER_SCRIPT, str(port)], stdout=subprocess.PIPE, text=True
        )
        assert p.stdout.readline().strip() == "router up"
        return p

    r = router()
    sims = [
        sitl_process(
            "--start",
            "air",
            "--no-view",
            "--no-mavlink",
            "--sim-name",
            name,
            "--zenoh-listen",
            "off",
            "--zenoh-connect",
            router_at,
            name=name,
            stop_signal=signal.SIGTERM,
            stop_timeout=20.0,
        )  # fmt: skip
        for name in ("left", "right")
    ]
    try:
        for s in sims:
            s.wait_for("sitl: zenoh ")

        def heard():
            with Client([router_at], timeout_s=2.0) as c:
                return sorted(sim for sim, _ in c.vehicles()) == ["left", "right"]

        wait_until(heard, 30.0, "both simulators through the router")
        r.kill()
        r.wait()
        r = router()
        wait_until(heard, 60.0, "both simulators through the restarted router", period_s=1.0)
    finally:
        r.kill()
        r.wait()
    for s in sims:
        rc, summary = s.stop()
        assert rc == 0, s.stderr()
        assert summary["loop"]["finite"]
