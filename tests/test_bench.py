"""`sitl bench --json`: one command prints every speed figure of issues 9 and 16 as one
JSON object. Behaviour only (the keys, their meaning, positive finite values); the
figures themselves depend on the machine and are not asserted. The real autopilots'
figures are there when ARDUPLANE / PX4_BUILD name their builds."""

import json
import math
import os

from sitl.tools import bench


def test_bench_json_prints_every_figure(sitl):
    proc = sitl("bench", "--json", "--budget-s", "0.05", "--skip-cold", timeout=600)
    r = json.loads(proc.stdout)
    assert r["integrator"] == "ab2" and r["dt_s"] == bench.DT_S
    keys = (
        "single_steps_per_s",
        "jsbsim_steps_per_s",
        "json_lockstep_frames_per_s",
        "px4_lockstep_frames_per_s",
        "bytes_per_vehicle",
        "startup_warm_s",
    )
    for key in keys:
        assert math.isfinite(r[key]) and r[key] > 0, key
    assert set(r["fleet_vehicle_steps_per_s"]) == {str(n) for n in bench.FLEET_SIZES}
    assert all(v > 0 for v in r["fleet_vehicle_steps_per_s"].values())
    assert math.isclose(r["single_vs_jsbsim"], r["single_steps_per_s"] / r["jsbsim_steps_per_s"])
    fleet1000 = r["fleet_vehicle_steps_per_s"]["1000"]
    assert math.isclose(r["fleet1000_vs_jsbsim"], fleet1000 / r["jsbsim_steps_per_s"])
    per_core = r["fleet1000_us_per_vehicle_step_per_core"]
    assert r["fleet_threads"] >= 1
    assert math.isclose(per_core, r["fleet_threads"] / fleet1000 * 1e6)
    # a vehicle's state, controls and AB2 memory (NX + NU + NX doubles), nothing per step
    assert 1000 < r["bytes_per_vehicle"] < 4096
    assert r["startup_cold_s"] is None  # --skip-cold
    for autopilot, env in (("arduplane", "ARDUPLANE"), ("px4", "PX4_BUILD")):
        keys = [k for k in bench.AUTOPILOT_KEYS if k.startswith(autopilot)]
        if not os.environ.get(env):
            assert not any(k in r for k in keys), keys
            continue
        on_sitl, ceiling, ratio = (r[k] for k in keys[:3])
        assert on_sitl > 0 and ceiling > 0, (on_sitl, ceiling)
        assert math.isclose(ratio, on_sitl / ceiling)
        cpu = r[f"{autopilot}_cpu_us_per_frame"]  # both sides of a frame cost CPU time
        mine = {"sitl", f"{autopilot}_on_sitl", "responder", f"{autopilot}_on_responder"}
        assert set(cpu) == mine
        assert all(0 < v < 1e6 for v in cpu.values()), cpu
