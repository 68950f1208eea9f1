"""
MBPO on a custom Gymnasium environment, with the environment's termination rule given to the model.

The env is defined below: a point mass on a plane pushed by a 2-D force towards a goal at (1, 1); the episode ends
(terminates) when the mass leaves the square arena |x|, |y| <= 2. MBPO learns the dynamics and the reward, but
imagined rollouts must stop where real episodes stop: ``termination_fn(obs, action, next_obs)`` states the rule
in torch, batched. Without it MBPO would learn a termination classifier instead (``learn_termination``); for
Gymnasium's own tasks (Hopper, Walker2d, Ant, ...) the rule is already known (``sb3_mbrl.common.tasks``).

    python examples/mbpo_custom_env.py           # about 2 minutes on one CPU core
    python examples/mbpo_custom_env.py --quick   # a smoke run (also: SB3_MBRL_QUICK=1)
"""

import os
import sys

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import MBPO

QUICK = "--quick" in sys.argv or os.environ.get("SB3_MBRL_QUICK") == "1"
ARENA = 2.0
GOAL = np.array([1.0, 1.0], dtype=np.float32)


class PointMassEnv(gym.Env):
    """Observation (x, y, vx, vy); action: a force in [-1, 1]^2; reward: minus the distance to the goal and a small
    action cost; terminates outside the arena."""

    def __init__(self, dt: float = 0.1):
        self.dt = dt
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.state = np.zeros(4, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = np.concatenate([self.np_random.uniform(-0.5, 0.5, 2), np.zeros(2)]).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        action = np.clip(action, -1.0, 1.0)
        pos, vel = self.state[:2], self.state[2:]
        vel = 0.9 * vel + self.dt * action  # damped double integrator
        pos = pos + self.dt * vel
        self.state = np.concatenate([pos, vel]).astype(np.float32)
        reward = -float(np.linalg.norm(pos - GOAL)) - 0.01 * float(np.sum(action**2))
        terminated = bool(np.any(np.abs(pos) > ARENA))
        return self.state.copy(), reward, terminated, False, {}


def out_of_arena(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """The env's termination rule, on batches: ``(batch, 4)`` tensors in, ``(batch,)`` bool out."""
    return (next_obs[:, :2].abs() > ARENA).any(dim=1)


def random_return(env: gym.Env, n_episodes: int = 10) -> float:
    total = 0.0
    for episode in range(n_episodes):
        env.reset(seed=episode)
        env.action_space.seed(episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
    return total / n_episodes


def make_env() -> gym.Env:
    return gym.wrappers.TimeLimit(PointMassEnv(), max_episode_steps=100)


def main() -> None:
    th.set_num_threads(1)
    settings = dict(
        learning_starts=500, gradient_steps=5, batch_size=256, learning_rate=1e-3, policy_kwargs=dict(net_arch=[64, 64]),
        model_kwargs=dict(n_members=5, n_elites=3, hidden_sizes=(64, 64)), model_fit_kwargs=dict(max_epochs=30),
        model_train_freq=250,
        rollouts_per_step=50, rollout_schedule=(1, 1, 1, 1), real_ratio=0.1,
    )
    n_timesteps = 4000
    if QUICK:
        settings.update(learning_starts=100, gradient_steps=1, model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(16,)),
                        model_fit_kwargs=dict(max_epochs=2), model_train_freq=100, rollouts_per_step=4)
        n_timesteps = 300
    model = MBPO("MlpPolicy", make_env(), termination_fn=out_of_arena, seed=0, verbose=1, **settings)
    model.learn(n_timesteps, log_interval=10)

    mbpo_return, _ = evaluate_policy(model, make_env(), n_eval_episodes=10, warn=False)
    print(f"MBPO after {n_timesteps} steps: mean return {mbpo_return:.1f} (random actions: {random_return(make_env()):.1f})")
    print(f"imagined transitions in the pool: {model.replay_buffer.imagined_size}; imagined terminations from: "
          f"{model.termination_source}")


if __name__ == "__main__":
    main()
