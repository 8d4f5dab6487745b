"""`sitl run --ardupilot|--px4 --instance I --vehicles N` from the command line: a real
simulator process serving N airplanes to N autopilot stand-ins over real sockets on
loopback (ArduPilot's JSON servo packets over UDP 9002 + 10 (I + k), PX4's simulator
MAVLink over TCP 4560 + I + k), in lockstep; the airplanes are N distinct vehicles
30 m apart, each answering on its own port."""

import json
import math
import socket
from pathlib import Path

import pytest
from test_ardupilot import packet
from test_px4 import Px4Peer

from bridge import ardupilot as AP
from bridge import px4 as PX
from sitl.runtime import scenario, vehicle_file

INSTANCE = 41
COMMON = ("--no-view", "--no-zenoh", "--no-progress", "--vehicles", "2")
WAIT_S = 120.0  # for the simulator to say where it listens


def test_copies_of_the_first_vehicle_line_up_behind_it():
    sc = scenario.load("default", vehicles=3)
    names = [v.name for v in sc.vehicles]
    assert names == ["c172_0", "c172_1", "c172_2"]
    yaw = math.radians(236.0)
    n0, e0 = sc.vehicles[0].initial.position[1:3]
    for k, v in enumerate(sc.vehicles):
        n, e = v.initial.position[1:3]
        assert n - n0 == pytest.approx(-30.0 * k * math.cos(yaw), abs=1e-9)
        assert e - e0 == pytest.approx(-30.0 * k * math.sin(yaw), abs=1e-9)
    with pytest.raises(scenario.ConfigError) as info:
        scenario.load("default", vehicles=0)
    assert "vehicles" in str(info.value) and "0" in str(info.value)


def test_ardupilot_two_vehicles_two_instances_from_the_command_line(sitl_process):
    s = sitl_process("--ardupilot", "--instance", INSTANCE, *COMMON, "--no-mavlink")
    found = s.wait_for(
        r"ardupilot instance (\d+) \((\S+)\) on udp 127\.0\.0\.1:(\d+)", 2, timeout=WAIT_S
    )
    got = [(int(m.group(1)), m.group(2), int(m.group(3))) for m in found]
    first = AP.DEFAULT_PORT + AP.PORT_STRIDE * INSTANCE
    assert got == [
        (INSTANCE, "c172_0", first),
        (INSTANCE + 1, "c172_1", first + AP.PORT_STRIDE),
    ]
    clients = []
    for _, _, port in got:
        c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.settimeout(10.0)
        c.connect(("127.0.0.1", port))
        clients.append(c)
    idle = [1500, 1500, 1000, 1500]
    rate = AP.sim_rate_hz(vehicle_file.load("c172"))  # the stand-ins fly the C172's file
    replies = []
    for count in range(50):
        for c in clients:  # the barrier: both frames, then both replies
            c.send(packet(count, idle, rate=rate))
        replies.append([json.loads(c.recv(65536)) for c in clients])
    first, last = replies[0], replies[-1]
    assert last[0]["timestamp"] == pytest.approx(50 / rate, abs=1e-9)
    assert last[1]["timestamp"] == last[0]["timestamp"]
    gap = math.dist(last[0]["position"][:2], last[1]["position"][:2])
    assert gap == pytest.approx(30.0, abs=0.5)  # two airplanes, one behind the other
    assert first[0]["position"] != first[1]["position"]
    for c in clients:
        c.close()
    code, summary = s.stop()
    assert code == 0, s.stderr()
    stats = summary["ardupilot"]
    assert stats["frames"] == 100 and stats["steps"] == 50


def test_px4_two_vehicles_two_instances_from_the_command_line(sitl_process):
    s = sitl_process("--px4", "--instance", INSTANCE, *COMMON, "--no-mavlink")
    found = s.wait_for(
        r"px4 instance (\d+) \((\S+)\) on tcp 127\.0\.0\.1:(\d+): "
        r"PX4_SYS_AUTOSTART=(\d+) PX4_SIM_MODEL=(\S+) params=(\S+)",
        2,
        timeout=WAIT_S,
    )
    got = [(int(m.group(1)), m.group(2), int(m.group(3)), *m.group(4, 5, 6)) for m in found]
    first = PX.DEFAULT_PORT + INSTANCE
    params = str(Path(__file__).resolve().parents[1] / "vehicles" / "c172.px4.params")
    assert got == [
        (INSTANCE, "c172_0", first, "1030", "gazebo-classic_plane", params),
        (INSTANCE + 1, "c172_1", first + 1, "1030", "gazebo-classic_plane", params),
    ]
    peers = [Px4Peer(port, sysid=1 + k) for k, (_, _, port, *_) in enumerate(got)]
    for p in peers:
        assert p.recv("HEARTBEAT", timeout=30.0)
    t_us = [0, 0]
    gps = [None, None]
    for _ in range(300):
        for k, p in enumerate(peers):
            m = p.recv("HIL_SENSOR", timeout=10.0)
            assert m.time_usec > t_us[k]
            t_us[k] = m.time_usec
            while p.queue:
                q = p.queue.pop(0)
                if q.get_type() == "HIL_GPS":
                    gps[k] = q
            p.actuators([0.0] * 16, m.time_usec)
        if all(gps):
            break
    assert all(gps), "no HIL_GPS from both instances"
    # the two airplanes stand 30 m apart (degE7 to metres near 40.85 N)
    dn = (gps[1].lat - gps[0].lat) * 1e-7 * math.pi / 180 * 6371e3
    de = (gps[1].lon - gps[0].lon) * 1e-7 * math.pi / 180 * 6371e3 * math.cos(0.713)
    assert math.hypot(dn, de) == pytest.approx(30.0, abs=3.0)  # GPS noise and rounding
    for p in peers:
        p.close()
    code, _ = s.stop()
    assert code == 0, s.stderr()


@pytest.mark.parametrize("bad", ["-1", "x"])
def test_a_negative_or_non_integer_instance_is_refused(sitl, bad):
    """``--instance -1`` would put the autopilot's ports below the base ones."""
    proc = sitl("run", "--px4", "--instance", bad, "--duration", "1", check=False)
    assert proc.returncode == 2
    assert "--instance" in proc.stderr and "an instance is an integer from 0" in proc.stderr
