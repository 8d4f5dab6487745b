"""The real-time loop (sitl/runtime/loop.py): adaptive steps per frame, the schedule on absolute
deadlines, dropped outputs when behind, commands, lockstep; and the control arbiter.

Most tests drive the loop with a simulated clock (``FakeClock``): the time a hook
"takes" is an advance of that clock, so the counters asserted are deterministic. One
test runs on the real clock and asserts only behaviour with generous tolerances
(``sim_t ~ wall_t * speedup``); the figures are in ``bench/bench_loop.py``.
"""

import json
import math
import threading
import time

import numpy as np
import pytest

from sitl.physics import controls as C
from sitl.runtime import scenario
from sitl.runtime.loop import (
    PRIORITIES,
    SEV_ERROR,
    SEV_NOTICE,
    SOURCE_AUTOPILOT,
    SOURCE_MAVLINK,
    SOURCE_SCRIPT,
    SOURCE_ZENOH,
    ControlArbiter,
    Loop,
    finite_state,
    parse_control,
)
from sitl.runtime.sim import Simulation

SCENARIO = "nesc_01"  # a dropped sphere: cheap physics


@pytest.fixture
def sim():
    return Simulation(scenario.load(SCENARIO))


class FakeClock:
    """A clock that moves only when slept on or told to (``work``)."""

    def __init__(self, t0=100.0):
        self.now = t0
        self.slept = 0.0

    def __call__(self):
        return self.now

    def sleep(self, dt):
        assert dt >= 0.0
        self.now += dt
        self.slept += dt

    def work(self, dt):
        self.now += dt


class SlowOutput:
    """An output hook that costs ``cost_s`` of (fake) time per call, and ``stall_s`` once,
    at call number ``stall_at``."""

    def __init__(self, clock, cost_s, stall_at=None, stall_s=0.0):
        self.clock = clock
        self.cost_s = cost_s
        self.stall_at = stall_at
        self.stall_s = stall_s
        self.calls = 0

    def on_frame(self, sim, t_s):
        self.calls += 1
        self.clock.work(self.stall_s if self.calls == self.stall_at else self.cost_s)


class Sampled:
    def __init__(self, every_steps):
        self.every_steps = every_steps
        self.steps = []

    def on_frame(self, sim, t_s):
        self.steps.append(sim.steps)


def make_loop(sim, clock, **kw):
    arbiter = ControlArbiter(sim, clock=clock)
    return Loop(sim, clock=clock, sleep=clock.sleep, arbiter=arbiter, **kw)


def test_steps_per_frame_grow_with_a_slow_output_and_shrink_back(sim):
    clock = FakeClock()
    slow = SlowOutput(clock, 0.030)
    loop = make_loop(sim, clock, rate_hz=50.0, outputs=[slow])
    dt = sim.dt_s
    n_min = max(1, round(1.0 / (50.0 * dt)))
    assert loop.n_steps == n_min
    wall0 = clock()
    loop.run(duration_s=10.0)
    # 30 ms of output per frame at 70 % utilisation needs ceil(0.030 / (0.7 dt)) steps
    needed = math.ceil(0.030 / (0.7 * dt))
    assert loop.n_steps == needed > n_min
    assert loop.counters["grows"] >= 1
    # the simulated clock tracks wall time: the last state was due exactly now
    assert sim.steps == round(10.0 / dt)
    assert clock() - wall0 == pytest.approx(10.0, abs=needed * dt)
    assert abs(loop.lag_s()) <= needed * dt
    assert loop.counters["slips"] == 0
    # outputs are decimated (one per frame), not one per step
    assert slow.calls == loop.counters["frames"] - loop.counters["outputs_dropped"]
    assert slow.calls < sim.steps / n_min

    slow.cost_s = 0.0005
    loop.run(duration_s=10.0)
    assert loop.n_steps == n_min
    assert loop.counters["shrinks"] >= 1
    assert clock() - wall0 == pytest.approx(20.0, abs=needed * dt)


def test_a_stall_is_caught_up_without_drift_and_outputs_are_dropped(sim):
    clock = FakeClock()
    hook = SlowOutput(clock, 0.001, stall_at=40, stall_s=0.8)
    loop = make_loop(sim, clock, rate_hz=50.0, outputs=[hook])
    n_min = loop.n_steps
    wall0 = clock()
    loop.run(duration_s=4.0)
    assert hook.calls > 40
    assert 1 <= loop.counters["overruns"] <= 2  # the stalled frame (and the one ending it)
    # 0.8 s behind: the frames after it ran back to back, without outputs
    frame_s = n_min * sim.dt_s
    assert loop.counters["outputs_dropped"] == pytest.approx(0.8 / frame_s, abs=2)
    assert loop.counters["slips"] == 0  # caught up, not moved on
    assert loop.n_steps == n_min  # one stall does not change the frame
    assert clock() - wall0 == pytest.approx(4.0, abs=frame_s)
    assert abs(loop.lag_s()) <= frame_s


def test_a_stall_longer_than_max_lag_slips_the_schedule_once(sim):
    clock = FakeClock()
    hook = SlowOutput(clock, 0.0, stall_at=20, stall_s=6.0)
    events = []
    loop = make_loop(sim, clock, outputs=[hook], max_lag_s=2.0)
    loop.events.append(lambda text, sev, veh: events.append(text))
    wall0 = clock()
    loop.run(duration_s=2.0)
    assert loop.counters["slips"] == 1
    assert loop.slip_s == pytest.approx(6.0, abs=0.1)
    assert any("behind real time" in e for e in events)
    assert clock() - wall0 == pytest.approx(2.0 + loop.slip_s, abs=loop.n_steps * sim.dt_s)


def test_speedup_scales_the_schedule(sim):
    clock = FakeClock()
    loop = make_loop(sim, clock, speedup=20.0, rate_hz=50.0)
    wall0 = clock()
    loop.run(duration_s=20.0)
    assert clock() - wall0 == pytest.approx(1.0, abs=loop.n_steps * sim.dt_s / 20.0)
    # frames stay near the output rate in wall time: more steps per frame
    assert loop.n_min == max(1, round(20.0 / (50.0 * sim.dt_s)))
    assert loop.counters["frames"] == pytest.approx(50, rel=0.25)


def test_max_speed_does_not_sleep(sim):
    clock = FakeClock()
    loop = make_loop(sim, clock, speedup=math.inf)
    loop.run(duration_s=5.0)
    assert clock.slept == 0.0
    assert sim.steps == round(5.0 / sim.dt_s)


def test_sampled_outputs_are_called_at_exact_steps_whatever_the_frame(sim):
    clock = FakeClock()
    slow = SlowOutput(clock, 0.03)  # makes frames of several steps
    log = Sampled(every_steps=5)
    loop = make_loop(sim, clock, outputs=[slow, log])
    loop.run(duration_s=3.0)
    total = sim.steps
    assert loop.n_steps > 1 and loop.n_steps % 5 != 0
    assert log.steps == list(range(0, total + 1, 5))


def test_real_clock_tracks_wall_time_with_a_slow_output(sim):
    class RealSlow:
        calls = 0

        def on_frame(self, sim, t_s):
            self.calls += 1
            time.sleep(0.02)

    slow = RealSlow()
    loop = Loop(sim, rate_hz=50.0, speedup=2.0, outputs=[slow])
    wall0 = time.monotonic()
    stats = loop.run(duration_s=4.0)
    wall = time.monotonic() - wall0
    assert stats["n_max_seen"] > stats["n_min"]  # the frame grew to fit the output
    assert sim.t_s / wall == pytest.approx(2.0, rel=0.25)
    assert stats["slips"] == 0
    assert abs(stats["lag_s"]) < 0.5


def run_in_thread(loop, duration_s=None):
    box = {}
    thread = threading.Thread(target=lambda: box.update(stats=loop.run(duration_s)), daemon=True)
    thread.start()
    return thread, box


def wait_until(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_pause_resume_single_step_reset_and_stop(sim):
    loop = Loop(sim, rate_hz=50.0, speedup=1.0)
    x0 = [f.x.copy() for f in sim.fleets]
    thread, box = run_in_thread(loop)
    try:
        assert wait_until(lambda: sim.steps > 10)
        assert loop.pause().wait(5.0)
        frozen = sim.steps
        time.sleep(0.2)
        assert sim.steps == frozen and loop.paused
        assert loop.step(7).wait(5.0)
        assert sim.steps == frozen + 7
        time.sleep(0.1)
        assert sim.steps == frozen + 7
        assert loop.resume().wait(5.0)
        assert wait_until(lambda: sim.steps > frozen + 30)
        assert loop.pause().wait(5.0)
        assert loop.reset().wait(5.0)
        assert sim.steps == 0
        for f, x in zip(sim.fleets, x0, strict=True):
            np.testing.assert_array_equal(f.x, x)
        assert loop.counters["resets"] == 1
        assert loop.resume().wait(5.0)
        assert wait_until(lambda: sim.steps > 5)
    finally:
        loop.stop()
        thread.join(10.0)
    assert not thread.is_alive()
    assert box["stats"]["paused_s"] > 0.2


def test_lockstep_advances_only_when_told(sim):
    loop = Loop(sim, rate_hz=50.0, lockstep=True)
    assert loop.advance(12) == 12
    assert sim.steps == 12
    thread, _ = run_in_thread(loop)
    try:
        time.sleep(0.2)
        assert sim.steps == 12  # run() does not advance time in lockstep
        done = []
        worker = threading.Thread(target=lambda: done.append(loop.advance(30)))
        worker.start()
        worker.join(5.0)
        assert done == [30] and sim.steps == 42
        assert loop.pause().wait(5.0)
        assert loop.advance(5) == 0 and sim.steps == 42
        assert loop.resume().wait(5.0)
        assert loop.advance(1) == 1 and sim.steps == 43
    finally:
        loop.stop()
        thread.join(10.0)
    assert not thread.is_alive()
    assert loop.counters["lockstep_advances"] == 3


def test_hook_errors_are_counted_not_raised(sim):
    class Broken:
        def on_frame(self, sim, t_s):
            raise RuntimeError("boom")

        def poll(self, sim):
            raise RuntimeError("boom")

    clock = FakeClock()
    loop = make_loop(sim, clock, outputs=[Broken()], inputs=[Broken()])
    loop.run(duration_s=0.5)
    assert loop.counters["hook_errors"] >= 2 * loop.counters["frames"]
    assert finite_state(sim)


def test_a_hook_failing_every_frame_is_reported_until_it_works_again(sim, capsys):
    """Not silenced after its first traceback: an error event at once, another every
    HOOK_REPORT_S with the count while it keeps failing, a notice once it has worked
    that long again, and the loop's stats name it until then."""

    class Flaky:
        broken = True

        def on_frame(self, sim, t_s):
            if self.broken:
                raise RuntimeError("socket gone")

    clock = FakeClock()
    flaky = Flaky()
    loop = make_loop(sim, clock, rate_hz=50.0, outputs=[flaky])
    events = []
    loop.events.append(lambda text, sev, k: events.append((text, sev)))
    loop.run(duration_s=35.0)  # real time on the fake clock: 35 s of wall time
    errors = [t for t, sev in events if sev == SEV_ERROR]
    assert errors[0] == "Flaky.on_frame failed: RuntimeError('socket gone')"
    assert len(errors) == 1 + 3, errors  # then at 10, 20 and 30 s
    assert "still failing" in errors[-1] and "socket gone" in errors[-1]
    assert capsys.readouterr().err.count("Traceback") == 1
    failing = loop.stats()["failing_hooks"]
    assert failing["Flaky.on_frame"]["errors"] == loop.counters["hook_errors"] > 1000
    flaky.broken = False
    loop.run(duration_s=1.0)
    assert "Flaky.on_frame" in loop.stats()["failing_hooks"]  # not yet: 1 s of work
    loop.run(duration_s=10.0)
    assert events[-1][1] == SEV_NOTICE and "works again" in events[-1][0]
    assert loop.stats()["failing_hooks"] == {}


# ------------------------------------------------------------------------ arbiter
def test_priorities_are_documented_order():
    order = sorted(PRIORITIES, key=PRIORITIES.get, reverse=True)
    assert order == [SOURCE_AUTOPILOT, SOURCE_MAVLINK, SOURCE_ZENOH, SOURCE_SCRIPT]


def test_arbiter_priority_timeout_safe_setting_and_reports(sim):
    clock = FakeClock()
    reports = []
    arb = ControlArbiter(sim, initial={"throttle": 0.3, "pitch_trim": -0.1}, clock=clock)
    arb.report = lambda text, severity=6, vehicle=None: reports.append((text, vehicle))
    _, fleet, i = arb.vehicles[0]
    assert fleet.u[i, C.U_THROTTLE] == 0.3 and fleet.u[i, C.U_PITCH_TRIM] == -0.1

    arb.submit(SOURCE_ZENOH, 0, {"pitch": 0.2, "throttle": 0.5})
    arb.apply()
    assert arb.active[0] == SOURCE_ZENOH
    assert fleet.u[i, C.U_PITCH] == 0.2 and fleet.u[i, C.U_THROTTLE] == 0.5
    assert fleet.u[i, C.U_PITCH_TRIM] == -0.1  # not sent: kept from the applied controls

    arb.submit(SOURCE_MAVLINK, 0, {"roll": 0.4})
    arb.apply()
    assert arb.active[0] == SOURCE_MAVLINK  # higher priority wins
    assert fleet.u[i, C.U_ROLL] == 0.4 and fleet.u[i, C.U_PITCH] == 0.2

    arb.submit(SOURCE_ZENOH, 0, {"pitch": -0.5})
    arb.apply()
    assert fleet.u[i, C.U_PITCH] == 0.2  # the lower source does not fly while mavlink lives

    clock.work(0.6)
    arb.submit(SOURCE_ZENOH, 0, {"pitch": -0.5})
    clock.work(0.6)  # mavlink silent for 1.2 s > 1 s: lost, zenoh (0.6 s) still live
    arb.apply()
    assert arb.active[0] == SOURCE_ZENOH and fleet.u[i, C.U_PITCH] == -0.5

    clock.work(1.5)  # zenoh lost too: the safe setting
    arb.apply()
    assert arb.active[0] is None
    assert fleet.u[i, C.U_PITCH] == 0.0 and fleet.u[i, C.U_ROLL] == 0.0
    assert fleet.u[i, C.U_YAW] == 0.0
    assert fleet.u[i, C.U_THROTTLE] == 0.5  # throttle held
    assert fleet.u[i, C.U_PITCH_TRIM] == -0.1  # trims held
    texts = [t for t, _ in reports]
    assert any("controls from zenoh" in t for t in texts)
    assert any("controls from mavlink (was zenoh)" in t for t in texts)
    assert any("zenoh controls lost" in t and "throttle held at 0.50" in t for t in texts)
    assert arb.losses == 1 and arb.changes == 3

    arb.submit(SOURCE_AUTOPILOT, 0, {"yaw": 0.1})  # a returning source starts from now
    arb.apply()
    assert fleet.u[i, C.U_PITCH] == 0.0 and fleet.u[i, C.U_YAW] == 0.1


def test_arbiter_sanitizes_every_source(sim):
    clock = FakeClock()
    arb = ControlArbiter(sim, clock=clock)
    _, fleet, i = arb.vehicles[0]
    arb.submit(SOURCE_MAVLINK, 0, {"pitch": math.nan, "roll": 7.0, "throttle": -1.0})
    arb.apply()
    assert fleet.u[i, C.U_PITCH] == 0.0  # NaN rejected, last value kept
    assert fleet.u[i, C.U_ROLL] == 1.0 and fleet.u[i, C.U_THROTTLE] == 0.0
    c = arb.counters[SOURCE_MAVLINK]
    assert c.rejected == {"pitch": 1} and c.clamped == {"roll": 1, "throttle": 1}
    assert np.isfinite(fleet.u).all()
    with pytest.raises(KeyError):
        arb.submit("keyboard", 0, {"pitch": 0.0})


def test_arbiter_starts_from_the_scenario_controls(sim):
    fleet = sim.fleets[0]
    fleet.u0 = np.tile(C.DEFAULTS, (fleet.x.shape[0], 1))  # as a scenario gives them
    fleet.u0[:, C.U_FLAPS] = 0.5
    arb = ControlArbiter(sim, initial={"throttle": 0.2})
    assert fleet.u[0, C.U_FLAPS] == 0.5 and fleet.u[0, C.U_THROTTLE] == 0.2
    fleet.u[0, C.U_FLAPS] = 0.0
    arb.reset()
    assert fleet.u[0, C.U_FLAPS] == 0.5


def test_script_source_never_times_out(sim):
    clock = FakeClock()
    arb = ControlArbiter(sim, clock=clock)
    arb.submit(SOURCE_SCRIPT, 0, {"throttle": 0.7})
    clock.work(1000.0)
    arb.apply()
    assert arb.active[0] == SOURCE_SCRIPT


def test_parse_control():
    assert parse_control("throttle=0.5") == ("throttle", 0.5)
    for bad in ("throttle", "thrust=1", "pitch=nan", "pitch=x", "throttle=1.5", "pitch=-1.01"):
        with pytest.raises(ValueError):
            parse_control(bad)


# ------------------------------------------------------------- outputs of sitl run
def test_progress_line_without_tqdm(sim, monkeypatch):
    import io
    import sys

    from sitl.runtime.log import Progress

    monkeypatch.setitem(sys.modules, "tqdm", None)  # import tqdm -> ImportError
    stream = io.StringIO()
    clock = FakeClock()
    progress = Progress(2.0, stream=stream, clock=clock)
    assert progress.bar is None
    loop = make_loop(sim, clock, speedup=4.0, outputs=[progress])
    loop.run(duration_s=2.0)
    text = stream.getvalue()
    assert "2.0 / 2.0 s 100.0% x4.0" in text and text.endswith("\n")


def test_cli_log_has_air_data_controls_and_regular_rows(sitl, tmp_path):
    from conftest import read_log

    log = tmp_path / "run.csv"
    proc = sitl(
        "run", "--scenario", "default", "--duration", "3", "--speedup", "max",
        "--no-mavlink", "--log", log, "--log-rate", "20", "--control", "throttle=0.5",
    )  # fmt: skip
    cols = read_log(log)
    for name in ("airspeed_mps", "alpha_deg", "beta_deg", "throttle", "elevator_deg",
                 "aileron_deg", "rudder_deg", "flap_deg", "stick_pitch", "stick_roll",
                 "pedal_yaw"):  # fmt: skip
        assert name in cols, name
    np.testing.assert_allclose(cols["t_s"], np.arange(61) * 0.05, atol=1e-9)
    np.testing.assert_array_equal(cols["throttle"], 0.5)
    stats = json.loads(
        next(s for s in proc.stdout.splitlines() if s.startswith("sitl: loop "))[11:]
    )
    assert stats["steps"] == 360 and stats["finite"] and stats["hook_errors"] == 0


def test_outputs_are_evaluated_once_per_state():
    """The consumers of one frame share one evaluation; any change of state, controls,
    environment or parameters gives a fresh one, equal to evaluating from scratch."""
    sim = Simulation(scenario.load("default"))
    (fleet, first), *_ = sim.outputs()
    (_, again), *_ = sim.outputs()
    assert again is first and not first.flags.writeable
    sim.step(1)
    (_, stepped), *_ = sim.outputs()
    assert stepped is not first and not np.array_equal(stepped, first)
    fleet.u[0, C.U_YAW] = 0.5
    (_, pedal), *_ = sim.outputs()
    assert pedal is not stepped
    fresh = Simulation(scenario.load("default"))
    fresh.step(1)
    fresh.fleets[0].u[0, C.U_YAW] = 0.5
    (_, expected), *_ = fresh.outputs()
    np.testing.assert_array_equal(pedal, expected)
    sim.env.wind[:] = sim.env.wind + 1.0
    (_, windy), *_ = sim.outputs()
    assert windy is not pedal


def test_frame_start_errors_are_kept_for_real_time_runs_only(sim):
    clock = FakeClock()
    slow = SlowOutput(clock, 0.030)  # every frame late by its output at first
    loop = make_loop(sim, clock, rate_hz=50.0, outputs=[slow])
    loop.run(duration_s=4.0)
    e = loop.stats()["frame_error_s"]
    assert e["frames"] == loop.counters["frames"]
    assert e["p50"] <= e["p99"] <= e["max"] and e["max"] > 0.0
    fast = make_loop(sim, FakeClock(), speedup=math.inf)
    fast.run(duration_s=1.0)
    assert fast.stats()["frame_error_s"] is None
