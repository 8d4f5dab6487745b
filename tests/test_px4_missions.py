"""PX4 on our airplanes: the parameter files beside the vehicle files (QGroundControl's
format, consistent with each vehicle's ``[autopilot.px4]`` mix), ``sitl px4-params``, and
(with ``PX4_BUILD`` set to a px4_sitl_default folder built by ``make px4``) whole AUTO
missions flown by the real PX4, each in a private network and /tmp (``unshare -n -m``:
PX4's lock and socket paths are fixed)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge import px4_params
from sitl.runtime import vehicle_file
from sitl.tools import mission

ROOT = Path(__file__).resolve().parents[1]
FLOWN = ("c172", "c172_multipoint", "skywalker_2013", "pa28")
"""The airplanes PX4 flies (each has a PX4 parameter file); the PA-28 in calm air only
(its parameter file says why)."""


def params_of(name):
    path = vehicle_file.load(name).autopilot_params("px4")
    assert path is not None, f"no PX4 parameter file for vehicles/{name}.toml"
    return {p.name: p.value for p in px4_params.read(path)}


@pytest.mark.parametrize("name", FLOWN)
def test_parameter_file_covers_what_the_airplane_needs(name):
    v = params_of(name)
    assert v["FW_AIRSPD_STALL"] < v["FW_AIRSPD_MIN"] < v["FW_AIRSPD_TRIM"] < v["FW_AIRSPD_MAX"]
    for key in ("FW_T_CLMB_MAX", "FW_T_SINK_MIN", "FW_T_SINK_MAX", "FW_THR_TRIM"):  # TECS
        assert key in v, key
    for key in ("FW_RR_P", "FW_RR_FF", "FW_PR_P", "FW_PR_FF", "FW_YR_P", "FW_R_TC", "FW_P_TC"):
        assert key in v, key
    assert v["RWTO_TKOFF"] == 1 and "RWTO_ROT_AIRSPD" in v and "FW_TKO_AIRSPD" in v
    assert v["FW_TKO_AIRSPD"] > v["FW_AIRSPD_STALL"] * 1.3
    for key in ("FW_LND_ANG", "FW_LND_AIRSPD", "FW_LND_FLALT", "FW_SPOILERS_LND"):
        assert key in v, key
    assert v["FW_LND_AIRSPD"] >= v["FW_AIRSPD_STALL"] * 1.3


def outputs_of(v):
    """{HIL_ACTUATOR_CONTROLS index: (PX4 function, reversed)} of a parameter set."""
    out = {}
    for k in range(16):
        f = int(v.get(f"PWM_MAIN_FUNC{k + 1}", 0))
        if f:
            out[k] = (f, bool(int(v.get("PWM_MAIN_REV", 0)) >> k & 1))
    return out


@pytest.mark.parametrize("name", FLOWN)
def test_the_mix_is_what_the_parameter_file_allocates(name):
    """Each term [index, weight] of the vehicle's mix is the output PX4 drives there: the
    motor for throttle, else a control surface whose torque (roll, pitch, yaw), spoiler
    (brakes) or flap scale is the weight, its sign flipped when PWM_MAIN_REV reverses it."""
    v = params_of(name)
    mix = vehicle_file.load(name).px4_mix
    outputs = outputs_of(v)
    assert v["CA_AIRFRAME"] == 1 and int(v["CA_SV_CS_COUNT"]) >= 6
    axis = {"roll": "TRQ_R", "pitch": "TRQ_P", "yaw": "TRQ_Y"}
    for control, terms in mix.items():
        for index, weight in terms:
            assert index in outputs, f"{name}: {control} reads output {index + 1}, unassigned"
            function, reversed_ = outputs[index]
            sign = -1.0 if reversed_ else 1.0
            if control == "throttle":
                assert function == 101 and weight == 1.0
                continue
            cs = function - 201
            assert 0 <= cs < int(v["CA_SV_CS_COUNT"]), (control, index, function)
            kind = int(v[f"CA_SV_CS{cs}_TYPE"])
            if control in axis:
                assert v.get(f"CA_SV_CS{cs}_{axis[control]}", 0.0) * sign == weight
            elif control == "brakes":
                assert kind in (17, 18) and v[f"CA_SV_CS{cs}_SPOIL"] * sign == weight
            elif control == "flaps":
                assert kind in (9, 10) and sign == weight


def test_multipoint_c172_shares_the_c172_file():
    assert vehicle_file.load("c172_multipoint").autopilot_params("px4") == (
        vehicle_file.load("c172").autopilot_params("px4")
    )


@pytest.mark.parametrize(
    "line, what",
    [
        ("1\t1\tFW_AIRSPD_MIN\tfast\t9", "'fast' is not a number"),
        ("1\t1\tFW_AIRSPD_MIN\t12\t4", "type '4'"),
        ("1\t1\tFW_AIRSPD_MIN\t12", "expected 5 fields"),
        ("1\t1\tFW_AIRSPD_MIN\tnan\t9", "not finite"),
        ("1\t1\tRWTO_TKOFF\t1.5\t6", "'1.5' is not a number"),
        ("1\t1\tA_NAME_LONGER_THAN_16\t1\t6", "not 1..16 ASCII"),
    ],
)
def test_a_bad_line_names_the_file_line_and_value(tmp_path, line, what):
    f = tmp_path / "bad.params"
    f.write_text("# header\n1\t1\tFW_AIRSPD_TRIM\t20\t9\n" + line + "\n")
    with pytest.raises(ValueError) as err:
        px4_params.read(f)
    assert f"{f}:3" in str(err.value) and what in str(err.value)


def test_a_parameter_set_twice_is_refused(tmp_path):
    f = tmp_path / "twice.params"
    f.write_text("1 1 FW_AIRSPD_TRIM 20 9\n1 1 FW_AIRSPD_TRIM 21 9\n")
    with pytest.raises(ValueError, match="set twice"):
        px4_params.read(f)


def test_int32_values_travel_bytewise():
    p = px4_params.Param("PWM_MAIN_FUNC10", 207, px4_params.INT32)
    assert px4_params.from_wire(px4_params.wire_value(p), px4_params.INT32) == 207
    r = px4_params.Param("FW_AIRSPD_TRIM", 40.0, px4_params.REAL32)
    assert px4_params.from_wire(px4_params.wire_value(r), px4_params.REAL32) == 40.0


def test_px4_params_check_prints_the_file():
    out = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "px4-params", "--vehicle", "skywalker_2013", "--check"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    assert "FW_AIRSPD_TRIM   22" in out.stdout and "skywalker_2013.px4.params" in out.stdout


def test_the_px4_mission_has_no_home_item_and_climbs_out_along_the_runway():
    runway = mission.Runway(*mission.DEFAULT_HOME)
    circuit = mission.CIRCUITS["c172"]
    items = mission.mission_items(runway, circuit, "px4")
    assert items[0][0] == mission.MAV_CMD_NAV_TAKEOFF
    assert items[0][1] == circuit.corners()[0][0] and items[0][2] == 0.0
    kinds = [it[0] for it in items]
    assert kinds.index(mission.MAV_CMD_DO_LAND_START) == len(items) - 3
    assert kinds[-1] == mission.MAV_CMD_NAV_LAND
    assert len(items) == len(mission.mission_items(runway, circuit)) - 1


def test_px4_waits_for_its_altitude_reference():
    """At the slowest of FW_T_CLMB_MAX, FW_T_CLMB_R_SP and the 3 m/s seen, plus 20 %."""
    c172 = px4_params.read(vehicle_file.load("c172").autopilot_params("px4"))
    assert mission.px4_ready_s(c172, 378.0) == pytest.approx(5.0 + 1.2 * 378.0 / 2.5)
    assert mission.px4_ready_s(c172, -20.0) == 5.0
    fast = [
        px4_params.Param(n, 10.0, px4_params.REAL32) for n in ("FW_T_CLMB_MAX", "FW_T_CLMB_R_SP")
    ]
    assert mission.px4_ready_s(fast, 378.0) == pytest.approx(5.0 + 1.2 * 378.0 / 3.0)


# ------------------------------------------------------------------ the real PX4
PX4_BUILD = os.environ.get("PX4_BUILD")
needs_px4 = pytest.mark.skipif(
    not (PX4_BUILD and (Path(PX4_BUILD) / "bin" / "px4").is_file()),
    reason="PX4_BUILD is not set to a PX4 px4_sitl_default build folder: build one with "
    "`make px4` (README, 'Flying PX4') and set PX4_BUILD=<its build/px4_sitl_default>",
)


def _private_namespace():
    """Whether this machine lets us run a command in a network of its own (loopback up)
    with a private /tmp (root, or user namespaces; util-linux unshare, iproute2)."""
    probe = ["unshare", "-n", "-m", "sh", "-c", "ip link set lo up && mount -t tmpfs t /mnt"]
    try:
        return subprocess.run(probe, capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def run_private(argv, tmp_path, timeout_s=2400):
    """Run ``argv`` from the repository in a network and /tmp of its own when the
    machine allows it (PX4's /tmp/px4-sock-N and /tmp/px4_lock-N: a tmpfs on /tmp, with
    the work folder and the repository, when under /tmp, bound back into it from the
    old /tmp kept on /mnt); returns the CompletedProcess."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if _private_namespace():
        script = (
            "ip link set lo up && mount --bind /tmp /mnt && mount -t tmpfs tmpfs /tmp && "
            'for d in "$R" "$W"; do case "$d" in /tmp/*) '
            'mkdir -p "$d" && mount --bind "/mnt${d#/tmp}" "$d";; esac; done && exec "$@"'
        )
        argv = ["unshare", "-n", "-m", "sh", "-c", script, "sh", *argv]
        env["W"], env["R"] = str(tmp_path), str(ROOT)
    return subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT, env=env
    )


def fly(tmp_path, vehicle, *args, expect_pass=True):
    """``sitl mission --px4`` in its own network and /tmp; returns (the JSON figures and
    checks of each airplane, the first's Flight record, its (t, STATUSTEXT) list)."""
    argv = [sys.executable, "-m", "sitl.cli", "mission", "--px4", PX4_BUILD, "--json"]
    argv += ["--vehicle", vehicle, "--workdir", str(tmp_path), *map(str, args)]
    out = run_private(argv, tmp_path)
    (tmp_path / "mission.out").write_text(out.stdout + out.stderr)
    assert out.stdout.strip(), f"no result: {out.stderr[-3000:]}"
    result = json.loads(out.stdout.strip().splitlines()[-1])
    results = result if isinstance(result, list) else [result]
    if expect_pass:
        for k, r in enumerate(results):
            failed = [c for c, ok in r["checks"].items() if not ok]
            assert not failed, f"{vehicle} [{k}]: {failed}; {r['figures']}; logs in {tmp_path}"
    flight = np.load(tmp_path / "flight0.npz")
    said = [(float(m.split(" ", 1)[0]), m.split(" ", 1)[1]) for m in flight["messages"]]
    return results, flight, said


@pytest.mark.autopilot
@needs_px4
@pytest.mark.parametrize("vehicle", FLOWN)
def test_auto_mission(tmp_path, vehicle):
    """Take-off, circuit, DO_LAND_START, approach and landing: all of the issue's checks;
    armed without forcing; PX4's estimate agrees with the truth (GPS, magnetometer and
    barometer consistent), and no sensor was reported stale or inconsistent."""
    _, flight, said = fly(tmp_path, vehicle)
    t_armed = flight["t_s"][np.flatnonzero(flight["armed"])[0]]
    texts = " | ".join(t for when, t in said if when >= t_armed)
    for bad in ("timeout", "stale", "inconsistent", "Preflight Fail", "failure", "lost"):
        assert bad.lower() not in texts.lower(), texts
    est = np.load(tmp_path / "estimate0.npz")
    runway = mission.Runway(*mission.DEFAULT_HOME)
    # truth at the estimate's times (the flight's times are on sitl's log)
    for key, limit in (("x_m", 10.0), ("y_m", 10.0), ("h_m", 5.0)):
        truth = np.interp(est["t_s"], flight["t_s"], flight[key])
        armed = est["armed"].astype(bool)
        assert np.max(np.abs(est[key][armed] - truth[armed])) < limit, key
    assert runway.alt_m == pytest.approx(378.0)


@pytest.mark.autopilot
@needs_px4
@pytest.mark.parametrize(
    ("vehicle", "seed"), [("c172", 1), ("c172", 2), ("c172", 5), ("skywalker_2013", 5)]
)
def test_auto_mission_in_crosswind_and_light_turbulence(tmp_path, vehicle, seed):
    """5 m/s straight across runway 24 (from 326 deg true), MIL-F-8785C light turbulence.
    Seeds 1 and 2 took the C172 25-84 m off the centre line with its earlier flare
    (README: a flat touch-down in the crab puts the nose wheel down at once and the nose
    swings further into the wind); seed 5 is ArduPlane's test's."""
    fly(
        tmp_path,
        vehicle,
        "--wind",
        5.0,
        "--wind-from",
        326.0,
        "--turbulence",
        "light",
        "--seed",
        seed,
    )


@pytest.mark.autopilot
@needs_px4
def test_three_px4s_fly_the_mission_at_once(tmp_path):
    results, _, _ = fly(tmp_path, "skywalker_2013", "--vehicles", 3)
    assert len(results) == 3


@pytest.mark.autopilot
@needs_px4
def test_px4_killed_in_flight_and_started_again_flies_the_mission(tmp_path):
    """PX4 dies 40 s after arming, in the climb; sitl waits in lockstep for the new PX4,
    puts the airplane back on the runway, and the new PX4 flies the whole mission."""
    results, _, _ = fly(tmp_path, "skywalker_2013", "--restart-after", 40.0)
    assert results[0]["figures"]["takeoff_roll_m"] < 60.0
    log = (tmp_path / "sitl.log").read_text()
    assert "PX4 restarted" in log, log[-2000:]


@pytest.mark.autopilot
@needs_px4
@pytest.mark.parametrize("what, after_s", [("airspeed", 60.0), ("gps", 60.0), ("engine", 100.0)])
def test_a_failure_injected_through_zenoh_reaches_px4(tmp_path, what, after_s):
    """A failure injected through sitl's Zenoh endpoint after arming reaches PX4, and its
    failsafe reacts: it reports the dead airspeed sensor and flies on without it; it loses
    its GPS fix, dead-reckons, and its failsafe acts once its position is too uncertain;
    with the engine out the airplane cannot hold the circuit height."""
    results, flight, said = fly(
        tmp_path,
        "c172",
        "--fail",
        f"{after_s},{what}",
        "--timeout",
        400,
        expect_pass=False,
    )
    armed = np.flatnonzero(flight["armed"])
    t_fail = flight["t_s"][armed[0]] + after_s
    before, after = flight["t_s"] < t_fail, flight["t_s"] > t_fail + 15.0
    late = [text for t, text in said if t >= t_fail]
    if what == "airspeed":
        assert any("airspeed" in text.lower() for text in late), late
    elif what == "gps":
        assert (flight["gps_fix"][before & flight["armed"].astype(bool)] >= 3).all()
        assert (flight["gps_fix"][after] < 2).all()
        # PX4 dead-reckons on airspeed and wind until its position is too uncertain
        # (COM_POS_LOW_EPH), then its failsafe acts
        assert any("Failsafe activated" in text for text in late), late
        assert any("Position estimate has low accuracy" in text for text in late), late
    else:
        h = flight["h_m"] - flight["h_m"][0]
        assert h[before].max() > 100.0
        assert h[-1] < h[before].max() - 50.0, "the engine-out airplane did not come down"


@pytest.mark.autopilot
@needs_px4
def test_rc_channels_reach_px4_the_right_way_round(tmp_path):
    """A pilot's controls over Zenoh become sitl's RC_CHANNELS to PX4 (with RC enabled:
    COM_RC_IN_MODE 0, RC_CHAN_CNT 4, RC_MAP_ROLL/PITCH/THROTTLE/YAW 1..4, PX4's default
    calibration); PX4's MANUAL_CONTROL shows them: pitch up is the stick back (x < 0),
    roll left is y < 0, yaw right r > 0, throttle 0.4 of its travel on a centred-trim
    channel."""
    probe = Path(__file__).resolve().parent / "px4_rc_probe.py"
    out = run_private([sys.executable, str(probe), PX4_BUILD, str(tmp_path)], tmp_path, 600)
    (tmp_path / "probe.out").write_text(out.stdout + out.stderr)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])["manual_control"]
    assert got is not None, "no MANUAL_CONTROL from PX4"
    assert got["x"] == pytest.approx(-500, abs=20)
    assert got["y"] == pytest.approx(-300, abs=20)
    assert got["r"] == pytest.approx(200, abs=20)
    assert got["z"] == pytest.approx(400, abs=20)


def test_the_checks_catch_a_scrape_between_climb_out_and_landing():
    """The failure issue 15 began with: after the climb-out, back down on the runway."""
    runway = mission.Runway(*mission.DEFAULT_HOME)
    circuit = mission.CIRCUITS["skywalker_2013"]
    items = mission.mission_items(runway, circuit, "px4")
    t = np.arange(0.0, 200.0, 0.1)
    h = np.clip(np.minimum(3.0 * (t - 10.0), 60.0), 0.0, None)
    h[(t > 40.0) & (t < 50.0)] = 0.2  # the scrape
    n = len(t)
    flight = mission.Flight(
        t_s=t,
        x_m=20.0 * t,
        y_m=np.zeros(n),
        h_m=h,
        roll_deg=np.zeros(n),
        pitch_deg=np.zeros(n),
        groundspeed_mps=np.full(n, 20.0),
        airspeed_mps=np.full(n, 20.0),
        vd_mps=np.zeros(n),
        seq=np.where(t < 150.0, 1, len(items) - 1),
        armed=np.ones(n, bool),
        gps_fix=np.full(n, 3),
    )
    fig = mission.figures(flight, circuit, runway, items)
    assert fig["ground_contact_in_flight_s"] == pytest.approx(10.0, abs=0.2)
    checks = dict(mission.verdict(fig, circuit))
    assert not checks["no ground contact from the climb-out to the landing"]
    flight.h_m[(t > 40.0) & (t < 50.0)] = 60.0
    fig = mission.figures(flight, circuit, runway, items)
    assert fig["ground_contact_in_flight_s"] == 0.0
