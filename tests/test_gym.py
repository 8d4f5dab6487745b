"""Gymnasium environments (sitl.tools.gym_env): the checkers, determinism, the vector
environment against single ones, autoreset, and a hand-flown take-off."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sitl.tools.gym_env as gym_env
from sitl.physics import state as S

TASKS = ("AttitudeHold", "Takeoff")


@pytest.mark.parametrize("task", TASKS)
def test_gymnasium_checker_passes(task):
    env = gymnasium.make(f"sitl/{task}-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (len(gym_env.TASKS[task].obs_names),)


@pytest.mark.parametrize("task", TASKS)
def test_stable_baselines3_checker_passes(task):
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3.check_env(gymnasium.make(f"sitl/{task}-v0").unwrapped, warn=True)


def _episode(env, seed, steps, action):
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(action)
        trace.append(np.append(obs, r))
        if term or trunc:
            break
    return trace


@pytest.mark.parametrize("task", TASKS)
def test_a_seeded_reset_repeats_the_episode_bit_for_bit(task):
    env = gymnasium.make(f"sitl/{task}-v0")
    a = np.array([0.05, -0.02, 0.0, 0.4], dtype=np.float32)
    first = _episode(env, 42, 60, a)
    _episode(env, 7, 30, a)  # something else in between
    again = _episode(env, 42, 60, a)
    other = _episode(env, 43, 60, a)
    assert len(first) == len(again)
    assert all(np.array_equal(x, y) for x, y in zip(first, again, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(first, other, strict=False))


def test_the_vector_environment_is_n_single_environments_in_one_call():
    """Airplane i of the vector environment reset with seed s flies what a single
    environment reset with seed s + i flies, bit for bit."""
    n = 5
    vec = gymnasium.make_vec(
        "sitl/AttitudeHold-v0", num_envs=n, vectorization_mode="vector_entry_point"
    )
    assert isinstance(vec.unwrapped, gym_env.SitlVectorEnv)
    rng = np.random.default_rng(0)
    actions = rng.uniform([-0.3, -0.3, -0.3, -0.4], [0.3, 0.3, 0.3, 1.0], (20, n, 4)).astype(
        np.float32
    )
    obs_v, _ = vec.reset(seed=100)
    trace_v = [obs_v]
    for a in actions:
        obs, r, term, trunc, _ = vec.step(a)
        trace_v.append(np.column_stack([obs, r]))
    for i in (0, 3):
        env = gymnasium.make("sitl/AttitudeHold-v0")
        obs, _ = env.reset(seed=100 + i)
        assert np.array_equal(obs, trace_v[0][i])
        for k, a in enumerate(actions):
            obs, r, term, trunc, _ = env.step(a[i])
            assert np.array_equal(np.append(obs, r), trace_v[k + 1][i]), (i, k)


def test_a_finished_airplane_is_reset_on_the_next_step():
    vec = gym_env.SitlVectorEnv(num_envs=3, task="AttitudeHold", episode_s=0.5)
    obs0, _ = vec.reset(seed=1)
    a = np.tile(np.array([0.0, 0.0, 0.0, 0.2], np.float32), (3, 1))
    truncs = []
    for _ in range(5):  # 5 actions of 0.1 s
        obs, r, term, trunc, _ = vec.step(a)
        truncs.append(trunc.copy())
    assert not any(t.any() for t in truncs[:4]) and truncs[4].all() and not term.any()
    obs, r, term, trunc, _ = vec.step(a)  # next step: the reset, its action ignored
    assert np.all(r == 0.0) and not term.any() and not trunc.any()
    assert not np.array_equal(obs, obs0)  # new targets drawn from each airplane's stream
    assert np.allclose(vec.lanes.b.x[:, gym_env.S.TIME] - vec.lanes.t0, 0.0)


def test_a_hand_flown_takeoff_reaches_the_target_height_and_its_bonus():
    """Full throttle, rotate at 28 m/s to 8 deg, wings level, on the centre line: the
    episode ends terminated with the +1 of reaching 50 m, and the climb's reward sums
    to about 1 (the shaping's 1 plus the bonus, less the small penalties)."""
    env = gymnasium.make("sitl/Takeoff-v0")
    names = gym_env.Takeoff.obs_names
    idx = {n: i for i, n in enumerate(names)}
    obs, _ = env.reset(seed=3)
    total, steps = 0.0, 0
    while True:
        v, pitch, bank = obs[idx["airspeed_mps"]], obs[idx["pitch_deg"]], obs[idx["bank_deg"]]
        heading, q = obs[idx["heading_change_deg"]], obs[idx["q_radps"]]
        stick = 0.08 * (8.0 - pitch) - 0.5 * q if v > 28.0 else 0.0
        roll = -0.05 * bank - 0.3 * obs[idx["p_radps"]]
        yaw = -0.1 * heading - 0.5 * obs[idx["r_radps"]]
        obs, r, term, trunc, _ = env.step(
            np.clip([stick, roll, yaw, 1.0], -1, 1).astype(np.float32)
        )
        total += r
        steps += 1
        if term or trunc:
            break
    assert term and not trunc
    assert obs[idx["height_m"]] >= 50.0
    assert 1.8 < total < 2.0
    assert 15 < steps * 0.1 < 60


def test_full_power_with_the_stick_forward_strikes_the_propeller_and_fails_the_takeoff():
    """Full throttle with the stick held full forward: the C172 noses down on its nose
    wheel until its propeller strikes; the episode ends terminated with the -1."""
    env = gymnasium.make("sitl/Takeoff-v0")
    env.reset(seed=3)
    for _ in range(600):
        _, r, term, trunc, _ = env.step(np.array([-1.0, 0.0, 0.0, 1.0], dtype=np.float32))
        if term or trunc:
            break
    lanes = env.unwrapped.lanes
    assert term and not trunc and r < -0.5
    assert int(lanes.b.x[0, S.STATUS]) & S.STATUS_PROP_STRIKE
    assert lanes.b.x[0, S.SCRAPE_EVENTS] == 0  # ended by the strike, not by a scrape


def test_the_physics_rate_is_a_choice_and_a_bad_one_is_refused():
    env = gym_env.SitlVectorEnv(num_envs=2, task="AttitudeHold", physics_hz=60.0, control_hz=5.0)
    assert env.lanes.b.dt_s == pytest.approx(1.0 / 60.0) and env.lanes.physics_per_action == 12
    with pytest.raises(ValueError, match="physics_hz"):
        gym_env.SitlVectorEnv(num_envs=1, physics_hz=5.0)
    with pytest.raises(ValueError, match="control_hz"):
        gym_env.SitlVectorEnv(num_envs=1, control_hz=200.0)
    for bad in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="episode_s"):
            gym_env.SitlVectorEnv(num_envs=1, episode_s=bad)


def test_a_non_finite_action_ends_only_its_airplane_and_moves_nothing():
    """A NaN or infinite component in one airplane's action (any axis, stick or
    throttle) ends that airplane's episode with reward 0 and leaves its controls and
    state where they were; the others fly on, bit for bit as without it."""
    runs = []
    for poison in (None, 0, 3):
        vec = gym_env.SitlVectorEnv(num_envs=3, task="AttitudeHold")
        vec.reset(seed=7)
        a = np.tile(np.array([0.1, -0.1, 0.0, 0.3], np.float32), (3, 1))
        vec.step(a)
        before = vec.lanes.b.x[1].copy(), vec.lanes.b.u[1].copy()
        if poison is not None:
            a[1, poison] = np.nan if poison == 0 else np.inf
        obs, r, term, trunc, _ = vec.step(a)
        runs.append((obs, r, term, vec.lanes.b.x.copy()))
        if poison is not None:
            assert term[1] and r[1] == 0.0 and not term[[0, 2]].any()
            assert np.array_equal(vec.lanes.b.x[1], before[0])
            assert np.array_equal(vec.lanes.b.u[1], before[1])
            assert np.isfinite(obs).all()
    for *_, x in runs[1:]:
        assert np.array_equal(x[[0, 2]], runs[0][3][[0, 2]])


def test_seeds_and_action_shapes_are_checked():
    vec = gym_env.SitlVectorEnv(num_envs=3, task="AttitudeHold")
    a, _ = vec.reset(seed=[4, 5, 6])
    b, _ = vec.reset(seed=np.int64(4))
    assert np.array_equal(a, b)  # seeds 4, 5, 6 both ways
    with pytest.raises(ValueError, match="2 seeds for 3 environments"):
        vec.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="expected \\(3, 4\\)"):
        vec.step(np.zeros((3, 3), np.float32))
    env = gymnasium.make("sitl/AttitudeHold-v0")
    env.reset(seed=1)
    with pytest.raises(ValueError, match="expected \\(4,\\)"):
        env.step(np.zeros((2, 2), np.float32))
