"""Example (not a test): train PPO (stable-baselines3) on ``sitl/AttitudeHold-v0`` for a
few minutes and draw its learning curve.

    pip install stable-baselines3
    .venv/bin/python -m sitl.tools.train_ppo --minutes 5 --envs 64 --png learning.png

The N airplanes are one :class:`sitl.tools.gym_env.SitlVectorEnv` batch behind a
stable-baselines3 VecEnv adapter (SB3 resets a finished airplane in the same step and
keeps its last observation in ``info["terminal_observation"]``). The curve is the mean
return of the episodes finished in each rollout, against the environment steps, with
the return of the trim controls held (no agent) for comparison.
"""

import argparse
import time

import numpy as np

from sitl.tools import gym_env


def _vec_env_class():
    from stable_baselines3.common.vec_env import VecEnv

    class SitlSb3VecEnv(VecEnv):
        """stable-baselines3's VecEnv over one batch of N airplanes."""

        def __init__(self, num_envs, task="AttitudeHold", seed=0):
            self.env = gym_env.SitlVectorEnv(num_envs=num_envs, task=task)
            super().__init__(
                num_envs, self.env.single_observation_space, self.env.single_action_space
            )
            self._seed = seed
            self._actions = None

        def reset(self):
            obs, _ = self.env.reset(seed=self._seed)
            self._seed += self.num_envs
            return obs

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            lanes = self.env.lanes
            obs, reward, term, trunc = lanes.step(self._actions, np.ones(self.num_envs, bool))
            done = term | trunc
            infos = [{} for _ in range(self.num_envs)]
            ended = np.flatnonzero(done)
            if ended.size:
                for i in ended:
                    infos[i] = {
                        "terminal_observation": obs[i].copy(),
                        "TimeLimit.truncated": bool(trunc[i] and not term[i]),
                    }
                lanes.reset(list(ended))
                obs[ended] = lanes.task.clip(lanes.observe()[ended])
            return obs, reward.astype(np.float32), done, infos

        def close(self):
            pass

        def get_attr(self, name, indices=None):
            return [getattr(self.env, name)] * len(self._get_indices(indices))

        def set_attr(self, name, value, indices=None):
            setattr(self.env, name, value)

        def env_method(self, name, *args, indices=None, **kwargs):
            return [getattr(self.env, name)(*args, **kwargs)] * len(self._get_indices(indices))

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._get_indices(indices))

    return SitlSb3VecEnv


def baseline_return(episodes=16):
    """Mean return of the trim controls held (no agent)."""
    env = gym_env.SitlVectorEnv(num_envs=episodes, task="AttitudeHold")
    env.reset(seed=10_000)
    u0 = env.lanes.b.u0[0]
    trim = [u0[j] for j in gym_env.ACTION_CONTROLS]
    trim[3] = 2.0 * trim[3] - 1.0  # the throttle's 0..1 to the action's -1..1
    action = np.tile(np.array(trim, np.float32), (episodes, 1))
    total = np.zeros(episodes)
    alive = np.ones(episodes, bool)
    while alive.any():
        _, r, term, trunc, _ = env.step(action)
        total += np.where(alive, r, 0.0)
        alive &= ~(term | trunc)
    return float(total.mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=5.0, help="training wall time")
    ap.add_argument("--envs", type=int, default=64, help="airplanes in the batch")
    ap.add_argument("--png", default="learning.png")
    args = ap.parse_args()
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor

    venv = VecMonitor(_vec_env_class()(args.envs))
    curve = []

    class Curve(BaseCallback):
        def __init__(self, deadline):
            super().__init__()
            self.deadline = deadline

        def _on_rollout_end(self):
            if self.model.ep_info_buffer:
                returns = [e["r"] for e in self.model.ep_info_buffer]
                curve.append((self.num_timesteps, float(np.mean(returns))))

        def _on_step(self):
            return time.monotonic() < self.deadline

    model = PPO(
        "MlpPolicy", venv, n_steps=128, batch_size=1024, learning_rate=3e-4, verbose=0, seed=0
    )
    t0 = time.monotonic()
    model.learn(total_timesteps=10**9, callback=Curve(t0 + 60.0 * args.minutes))
    wall = time.monotonic() - t0
    base = baseline_return()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, returns = zip(*curve, strict=True) if curve else ((), ())
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    ax.plot(steps, returns, label=f"PPO, {args.envs} airplanes in one batch")
    ax.axhline(base, color="tab:gray", ls="--", label="trim controls held (no agent)")
    ax.set_xlabel("environment steps (0.1 s each)")
    ax.set_ylabel("mean episode return (max 600)")
    ax.set_title(f"sitl/AttitudeHold-v0: PPO learning curve ({wall / 60:.1f} min on this machine)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.png)
    print(
        f"train_ppo: {model.num_timesteps} steps in {wall:.0f} s; last mean return "
        f"{returns[-1] if returns else float('nan'):.1f}, neutral controls {base:.1f}; {args.png}"
    )


if __name__ == "__main__":
    main()
