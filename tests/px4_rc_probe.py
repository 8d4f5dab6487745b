"""Run by tests/test_px4_missions.py (in a network and /tmp of its own): a real PX4 on
``sitl run --px4``, RC from sitl's RC_CHANNELS enabled (COM_RC_IN_MODE 0, RC_CHAN_CNT 4,
without which PX4 counts its RC as uncalibrated, RC_MAP_* 1..4, PX4's default
calibration), a pilot's controls sent over Zenoh; prints, as one JSON object, the
controls sent and PX4's MANUAL_CONTROL (x pitch, y roll, z throttle, r yaw,
-1000..1000, throttle 0..1000) once they have settled.

Usage: python tests/px4_rc_probe.py PX4_BUILD WORKDIR"""

import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge import px4_params, zenoh_client  # noqa: E402
from sitl.runtime import vehicle_file  # noqa: E402
from sitl.tools import mission  # noqa: E402

SENT = {"pitch": 0.5, "roll": -0.3, "yaw": 0.2, "throttle": 0.4}
RC = [("COM_RC_IN_MODE", 0), ("RC_CHAN_CNT", 4), ("RC_MAP_ROLL", 1), ("RC_MAP_PITCH", 2)]
RC += [("RC_MAP_THROTTLE", 3), ("RC_MAP_YAW", 4)]


def main(build, workdir):
    work = Path(workdir)
    procs = mission.Procs()
    endpoint = "tcp/127.0.0.1:7461"
    try:
        argv = [sys.executable, "-m", "sitl.cli", "run", "--px4", "--no-view", "--no-mavlink"]
        argv += ["--no-progress", "--zenoh-listen", endpoint, "--sim-name", "rc"]
        sim = procs.start(argv, work / "sitl.log")
        mission._wait_for_lines(work / "sitl.log", mission.PX4_LINE, sim, 1, 180.0)
        (work / "px4_0").mkdir(exist_ok=True)
        env = dict(os.environ, PX4_SYS_AUTOSTART="1030", PX4_SIM_MODEL="gazebo-classic_plane")
        procs.start(mission.px4_command(build, 0), work / "px4_0.log", work / "px4_0", env)
        link = px4_params.connect(f"udpin:127.0.0.1:{px4_params.ONBOARD_PORT}", 120.0)
        params = px4_params.read(vehicle_file.load("c172").autopilot_params("px4"))
        params += [px4_params.Param(n, v, px4_params.INT32) for n, v in RC]
        refused = px4_params.load(link, params)
        assert not refused, refused
        link.mav.command_long_send(link.target_system, 1, 511, 0, 69, 1e5, 0, 0, 0, 0, 0)
        client = zenoh_client.Client([endpoint], timeout_s=10.0)
        names = [v for s, v in client.vehicles("rc") if s == "rc"]
        got = []
        end = time.monotonic() + 120.0
        while time.monotonic() < end and len(got) < 20:
            client.send_controls("rc", names[0], SENT)
            link.mav.heartbeat_send(6, 8, 0, 0, 0)
            msg = link.recv_match(type="MANUAL_CONTROL", blocking=True, timeout=0.1)
            if msg is not None:
                got.append(msg)
        client.close()
        link.close()
        last = got[-1] if got else None
        print(
            json.dumps(
                {
                    "sent": SENT,
                    "manual_control": None
                    if last is None
                    else {"x": last.x, "y": last.y, "z": last.z, "r": last.r},
                }
            )
        )
    finally:
        procs.close()


if __name__ == "__main__":
    main(*sys.argv[1:3])
