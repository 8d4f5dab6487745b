"""Gymnasium environments: N airplanes as one batch of lanes (``sitl.runtime.batch``),
stepped in one compiled call.

``import sitl.tools.gym_env`` registers the tasks; then ``gymnasium.make("sitl/<Task>-v0")``
gives one airplane and ``gymnasium.make_vec("sitl/<Task>-v0", num_envs=N,
vectorization_mode="vector_entry_point")`` N airplanes in one :class:`SitlVectorEnv`
(``gymnasium.make("sitl.tools.gym_env:sitl/<Task>-v0")`` imports and makes in one call).

Time: the agent acts at ``control_hz`` (default 10 Hz); each action is held over the
physics steps between (``physics_hz``, default 120 Hz, the scenario's; jsbgym runs
JSBSim at 60 Hz). Episodes are truncated at ``episode_s``
of simulated time. The vector environment resets a finished airplane on the next
``step`` call (Gymnasium's next-step autoreset: that call returns its first
observation, reward 0, and ignores its action). ``reset(seed=s)`` seeds airplane i
with s + i: the episode that follows is bit for bit the same each time.

Actions, ``Box`` float32 (4,) in -1..1: pilot inputs (``sitl.physics.controls``): stick
pitch (+1 back, nose up), stick roll (+1 right wing down), pedals (+1 nose right), and
the throttle, -1 closed to +1 full (throttle = (a + 1) / 2). Values beyond -1..1 are
clipped; an action with a NaN or infinite component is not applied: that airplane's
episode ends (terminated, reward 0) where it was, as when its state is not finite.
``reset(seed=[s0, s1, ...])`` gives each airplane its own seed (one per environment).

Tasks (observations are ``Box`` float32, clipped to their bounds; angles in deg,
rates in rad/s, speeds m/s, distances m):

- ``AttitudeHold-v0``: the C172 in trimmed level flight 1000 m above the field, in
  Dryden turbulence (W20 drawn 0..7.7 m/s, 15 kt: light) and a mean wind (0..8 m/s from
  any direction), drawn each episode; hold a bank, pitch and heading drawn each episode
  (bank -30..30 deg, pitch trim -3..+3 deg, heading start -30..30 deg) at the trim
  airspeed. Observation: bank, pitch and heading errors (deg), p, q, r (rad/s), airspeed
  error (m/s), alpha, beta (deg), climb rate (m/s), bank, pitch (deg). Reward per step:
  1 - mean of the four errors each divided by its scale (30 deg, 10 deg, 45 deg,
  10 m/s) and clipped to 1: in 0..1, 1 on target. Terminated (reward 0) when the bank
  passes 90 deg, the airplane comes within 300 m of the ground, or its state is not
  finite.
- ``Takeoff-v0``: the C172 at rest on runway 24 at KUNV, engine idling, in a mean wind
  (0..6 m/s from any direction) and light turbulence (W20 0..4 m/s); take off and climb
  to 50 m above the runway. Observation: airspeed (m/s), height above the runway
  (CG, m), climb rate (m/s), pitch, bank (deg), heading change from the runway's (deg),
  distance right of the centre line (m), p, q, r (rad/s), on the ground (0/1), distance
  along the runway (m). Reward per step: the climb toward the target height (the change
  of min(height, 50 m) / 50 m, so 1 in all) - 0.002 (|cross| / 10 m on the ground +
  |bank| / 30 deg) per step; +1 and terminated on reaching 50 m; -1 and terminated on a
  scrape (a part other than a wheel touches), a propeller strike, a bank over 60 deg,
  off the runway (on the ground 30 m from the centre line), or a state that is not
  finite.
"""

import math

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from sitl.physics import controls, dynamics, frames
from sitl.physics import environment as E
from sitl.physics import state as S
from sitl.physics.environment import wind as W
from sitl.runtime import batch as batch_mod
from sitl.runtime import scenario as scenario_mod

ACTION_LOW = np.full(4, -1.0, dtype=np.float32)
ACTION_HIGH = np.full(4, 1.0, dtype=np.float32)
ACTION_CONTROLS = (controls.U_PITCH, controls.U_ROLL, controls.U_YAW, controls.U_THROTTLE)
LIGHT_W20_MPS = 7.7167
"""MIL-F-8785C light turbulence: 15 kt wind at 20 ft."""


def _wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


class _Task:
    """One task's start, randomisation, observation and reward, vectorised over lanes:
    ``setup(b, out0)`` once, ``randomize(b, i, rng)`` at each reset of lane i,
    ``observe(b, out)`` -> (N, len(obs_names)), ``reward(b, out, obs)`` -> (reward (N,),
    terminated (N,) bool)."""

    obs_names = ()
    obs_high = ()
    start = None
    episode_s = 60.0

    def __init__(self, vehicle, physics_hz):
        sc = scenario_mod.load(
            "default",
            vehicle=vehicle,
            start=self.start,
            vehicles=1,
            overrides={"simulation.dt_s": 1.0 / physics_hz},
        )
        self.start_row = batch_mod.Start(sc)

    def space(self):
        high = np.array(self.obs_high, dtype=np.float32)
        return spaces.Box(-high, high, dtype=np.float32)

    def clip(self, obs):
        """obs (N, n) as float32 within the space's bounds."""
        high = np.asarray(self.obs_high, dtype=np.float64)
        np.nan_to_num(obs, copy=False)  # NaN as 0, infinities to the bounds
        return np.clip(obs, -high, high).astype(np.float32)


class AttitudeHold(_Task):
    obs_names = (
        "bank_error_deg",
        "pitch_error_deg",
        "heading_error_deg",
        "p_radps",
        "q_radps",
        "r_radps",
        "airspeed_error_mps",
        "alpha_deg",
        "beta_deg",
        "climb_mps",
        "bank_deg",
        "pitch_deg",
    )
    obs_high = (180, 90, 180, 10, 10, 10, 100, 90, 90, 100, 180, 90)
    start = "air"
    scales = (30.0, 10.0, 45.0, 10.0)

    def setup(self, b, out0):
        n = len(b)
        self.targets = np.zeros((n, 4))  # bank, pitch (deg), heading (deg), airspeed (m/s)
        self.trim = out0[0].copy()
        c = frames.quat_to_dcm(*b.x0[0, S.ATT : S.ATT + 4])
        self.c_b2n = np.array(c).reshape(3, 3)
        self.wind0_ned = b.wind[0, W.W_N : W.W_N + 3].copy()

    def randomize(self, b, i, rng):
        self.targets[i] = (
            rng.uniform(-30.0, 30.0),
            self.trim[dynamics.O_PITCH_DEG] + rng.uniform(-3.0, 3.0),
            self.trim[dynamics.O_YAW_DEG] + rng.uniform(-30.0, 30.0),
            self.trim[dynamics.O_AIRSPEED_MPS],
        )
        w = np.array(W.wind_from_to_ned(rng.uniform(0.0, 8.0), rng.uniform(0.0, 360.0)))
        b.wind[i, W.W_N : W.W_N + 3] = w
        b.wind[i, W.W_TURB_W20_MPS] = rng.uniform(0.0, LIGHT_W20_MPS)
        # Trimmed relative to the air: over the ground it moves with the new wind.
        b.x[i, S.VEL : S.VEL + 3] += self.c_b2n.T @ (w - self.wind0_ned)

    columns = (
        dynamics.O_ROLL_DEG,
        dynamics.O_PITCH_DEG,
        dynamics.O_YAW_DEG,
        dynamics.O_P_RADPS,
        dynamics.O_Q_RADPS,
        dynamics.O_R_RADPS,
        dynamics.O_AIRSPEED_MPS,
        dynamics.O_ALPHA_DEG,
        dynamics.O_BETA_DEG,
        dynamics.O_VD_MPS,
        dynamics.O_ROLL_DEG,
        dynamics.O_PITCH_DEG,
    )
    """The outputs behind each observation, in order (the errors subtract the targets)."""

    def observe(self, b, out):
        t = self.targets
        obs = out[:, self.columns]
        obs[:, 0:3] -= t[:, 0:3]
        obs[:, 0] = _wrap_deg(obs[:, 0])
        obs[:, 2] = _wrap_deg(obs[:, 2])
        obs[:, 6] -= t[:, 3]
        obs[:, 9] = -obs[:, 9]
        return obs

    def reward(self, b, out, obs):
        err = np.abs(obs[:, [0, 1, 2, 6]]) / np.array(self.scales)
        r = 1.0 - np.minimum(err, 1.0).mean(axis=1)
        h_agl = out[:, dynamics.O_H_MSL_M] - b.env_params[:, E.E_GROUND_H_M]
        failed = (np.abs(out[:, dynamics.O_ROLL_DEG]) > 90.0) | (h_agl < 300.0)
        return np.where(failed, 0.0, r), failed


class Takeoff(_Task):
    obs_names = (
        "airspeed_mps",
        "height_m",
        "climb_mps",
        "pitch_deg",
        "bank_deg",
        "heading_change_deg",
        "cross_m",
        "p_radps",
        "q_radps",
        "r_radps",
        "on_ground",
        "along_m",
    )
    obs_high = (150, 5000, 100, 90, 180, 180, 10000, 10, 10, 10, 1, 100000)
    start = "runway"
    target_m = 50.0

    def setup(self, b, out0):
        o = out0[0]
        self.origin = (o[dynamics.O_N_M], o[dynamics.O_E_M], math.radians(o[dynamics.O_YAW_DEG]))
        self.h0 = o[dynamics.O_H_MSL_M]
        self.progress = np.zeros(len(b))
        b.u0[:, controls.U_PARKING_BRAKE] = 0.0  # settled with it on; the agent brakes never

    def randomize(self, b, i, rng):
        w = W.wind_from_to_ned(rng.uniform(0.0, 6.0), rng.uniform(0.0, 360.0))
        b.wind[i, W.W_N : W.W_N + 3] = w
        b.wind[i, W.W_TURB_W20_MPS] = rng.uniform(0.0, 4.0)
        self.progress[i] = 0.0

    def observe(self, b, out):
        n0, e0, psi0 = self.origin
        dn, de = out[:, dynamics.O_N_M] - n0, out[:, dynamics.O_E_M] - e0
        c, s = math.cos(psi0), math.sin(psi0)
        return np.column_stack(
            [
                out[:, dynamics.O_AIRSPEED_MPS],
                out[:, dynamics.O_H_MSL_M] - self.h0,
                -out[:, dynamics.O_VD_MPS],
                out[:, dynamics.O_PITCH_DEG],
                out[:, dynamics.O_ROLL_DEG],
                _wrap_deg(out[:, dynamics.O_YAW_DEG] - math.degrees(psi0)),
                -dn * s + de * c,
                out[:, dynamics.O_P_RADPS],
                out[:, dynamics.O_Q_RADPS],
                out[:, dynamics.O_R_RADPS],
                (out[:, dynamics.O_WOW] > 0).astype(float),
                dn * c + de * s,
            ]
        )

    def reward(self, b, out, obs):
        progress = np.clip(obs[:, 1], 0.0, self.target_m) / self.target_m
        r = progress - self.progress
        self.progress = progress
        r -= 0.002 * (obs[:, 10] * np.abs(obs[:, 6]) / 10.0 + np.abs(obs[:, 4]) / 30.0)
        done = obs[:, 1] >= self.target_m
        failed = (
            (b.x[:, S.SCRAPE_EVENTS] > 0)
            | S.flagged(b.x, S.STATUS_PROP_STRIKE)
            | (np.abs(obs[:, 4]) > 60.0)
            | ((obs[:, 10] > 0) & (np.abs(obs[:, 6]) > 30.0))
        )
        r = r + np.where(done, 1.0, 0.0) - np.where(failed & ~done, 1.0, 0.0)
        return r, done | failed


TASKS = {"AttitudeHold": AttitudeHold, "Takeoff": Takeoff}


class _Lanes:
    """The task on N airplanes: reset some, step all."""

    def __init__(
        self, task, num_envs, vehicle="c172", control_hz=10.0, episode_s=None, physics_hz=120.0
    ):
        if task not in TASKS:
            raise ValueError(f"task {task!r}: expected one of {', '.join(TASKS)}")
        if not 10.0 <= physics_hz <= 1000.0 or not 0.0 < control_hz <= physics_hz:
            raise ValueError(
                f"physics_hz {physics_hz!r}, control_hz {control_hz!r}: expected "
                "10 <= physics_hz <= 1000 and 0 < control_hz <= physics_hz"
            )
        if episode_s is not None and not (
            isinstance(episode_s, (int, float)) and 0.0 < episode_s < math.inf
        ):
            raise ValueError(f"episode_s {episode_s!r}: expected None (the task's) or s > 0")
        self.task = TASKS[task](vehicle, physics_hz)
        self.b = batch_mod.Batch.tiled(self.task.start_row, int(num_envs))
        self.n = len(self.b)
        self.physics_per_action = max(1, round(1.0 / (control_hz * self.b.dt_s)))
        self.episode_s = float(self.task.episode_s if episode_s is None else episode_s)
        self.task.setup(self.b, self.b.outputs().copy())
        self.rngs = [np.random.default_rng() for _ in range(self.n)]
        self.t0 = np.zeros(self.n)

    def reset(self, lanes, seeds=None):
        """Reset lanes (indices); ``seeds`` (one per lane, or None) reseed them."""
        b = self.b
        b.reset(lanes)
        for j, i in enumerate(lanes):
            if seeds is not None and seeds[j] is not None:
                self.rngs[i] = np.random.default_rng(seeds[j])
            rng = self.rngs[i]
            b.env_params[i, E.E_SEED] = float(rng.integers(0, 2**53))
            self.task.randomize(b, i, rng)
        self.t0[lanes] = b.x[lanes, S.TIME]

    def observe(self):
        return self.task.observe(self.b, self.b.outputs())

    def step(self, actions, moving):
        """Apply actions (N, 4) to the lanes ``moving`` (N,) bool, advance them one
        action period; (obs, reward, terminated, truncated) for every lane. A lane whose
        action is not finite is neither changed nor stepped: it ends (terminated, reward
        0) as a lane whose state is not finite does."""
        b = self.b
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.n, 4):
            raise ValueError(f"actions of shape {a.shape}: expected ({self.n}, 4)")
        unfit = ~np.isfinite(a).all(axis=1)
        moving = moving & ~unfit
        a = np.clip(np.where(unfit[:, None], 0.0, a), ACTION_LOW, ACTION_HIGH)
        a[:, 3] = 0.5 * (a[:, 3] + 1.0)  # the throttle's -1..1 to 0..1
        for k, j in enumerate(ACTION_CONTROLS):
            b.u[moving, j] = a[moving, k]
        b.active[:] = moving
        b.step(self.physics_per_action)
        b.active[:] = True
        out = b.outputs()
        obs = self.task.observe(b, out)
        reward, terminated = self.task.reward(b, out, obs)
        bad = ~np.isfinite(obs).all(axis=1) | S.flagged(b.x, S.STATUS_NONFINITE) | unfit
        terminated = terminated | bad
        reward = np.where(bad, 0.0, reward)
        truncated = ~terminated & (b.x[:, S.TIME] - self.t0 >= self.episode_s - 1e-9)
        return self.task.clip(obs), reward, terminated, truncated


class SitlEnv(gymnasium.Env):
    """One airplane flying a task (see the module's docstring)."""

    metadata = {"render_modes": []}

    def __init__(
        self, task="AttitudeHold", vehicle="c172", control_hz=10.0, episode_s=None, physics_hz=120.0
    ):
        self.lanes = _Lanes(task, 1, vehicle, control_hz, episode_s, physics_hz)
        self.observation_space = self.lanes.task.space()
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.lanes.rngs[0] = self.np_random
        self.lanes.reset([0])
        return self.lanes.task.clip(self.lanes.observe())[0], {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action of shape {action.shape}: expected (4,)")
        obs, r, term, trunc = self.lanes.step(action[None, :], np.ones(1, dtype=bool))
        return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), {}


class SitlVectorEnv(VectorEnv):
    """N airplanes flying a task as one batch (see the module's docstring)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs=1,
        task="AttitudeHold",
        vehicle="c172",
        control_hz=10.0,
        episode_s=None,
        physics_hz=120.0,
    ):
        self.lanes = _Lanes(task, num_envs, vehicle, control_hz, episode_s, physics_hz)
        self.num_envs = self.lanes.n
        self.single_observation_space = self.lanes.task.space()
        self.single_action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed=None, options=None):
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        elif seed is None:
            seeds = None
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(
                    f"seed: {len(seeds)} seeds for {self.num_envs} environments "
                    "(give an int, None, or one seed (int or None) per environment)"
                )
        self.lanes.reset(list(range(self.num_envs)), seeds)
        self._autoreset[:] = False
        return self.lanes.task.clip(self.lanes.observe()), {}

    def step(self, actions):
        again = np.flatnonzero(self._autoreset)
        if again.size:
            self.lanes.reset(list(again))
        obs, r, term, trunc = self.lanes.step(actions, ~self._autoreset)
        if again.size:
            obs[again] = self.lanes.task.clip(self.lanes.observe()[again])
            r[again], term[again], trunc[again] = 0.0, False, False
        self._autoreset = term | trunc
        return obs, r, term, trunc, {}


def _register():
    for name in TASKS:
        env_id = f"sitl/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=SitlEnv,
                vector_entry_point=SitlVectorEnv,
                kwargs={"task": name},
            )


_register()
