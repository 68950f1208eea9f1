"""
PETS with a reward of your own: plan through the learned dynamics towards a goal the environment never rewards.

PETS (https://arxiv.org/abs/1805.12114) learns an ensemble dynamics model and, at every step, plans an action
sequence with CEM through it, scoring imagined trajectories with a reward function. Because the reward is a
function given to the planner and not something the model learns, the same dynamics can serve a new task by
changing only ``reward_fn``. Here: Pendulum-v1's dynamics, but the task is to hold the pole at 45 degrees
(angle pi/4) instead of upright. The env still reports its own (upright) reward; we measure the new task by the
angle error.

``reward_fn(obs, action, next_obs)`` works on torch batches: ``(batch, 3)`` observations (cos, sin, angular
velocity), ``(batch, 1)`` actions in the env's units (torque in [-2, 2]), returns ``(batch,)`` rewards.

Written against the planned PETS API (``sb3_mbrl.PETS("MPCPolicy", env, reward_fn=..., ...)``).

    python examples/pets_custom_reward.py           # a few minutes on one CPU core
    python examples/pets_custom_reward.py --quick   # a smoke run (also: SB3_MBRL_QUICK=1)
"""

import math
import os
import sys

import gymnasium as gym
import numpy as np
import torch as th

import sb3_mbrl

QUICK = "--quick" in sys.argv or os.environ.get("SB3_MBRL_QUICK") == "1"
TARGET = math.pi / 4


def hold_at_45_degrees(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    angle = th.atan2(next_obs[:, 1], next_obs[:, 0])
    error = th.atan2(th.sin(angle - TARGET), th.cos(angle - TARGET))  # wrapped to [-pi, pi]
    return -(error**2) - 0.1 * next_obs[:, 2] ** 2 - 0.001 * action[:, 0] ** 2


def mean_angle_error(model, n_steps: int) -> float:
    """Mean |angle - 45 degrees| (in degrees) over the second half of an episode driven by the planner."""
    env = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=123)
    errors, state = [], None
    for step in range(n_steps):
        action, state = model.predict(obs, state=state, deterministic=True)  # the state is the planner's warm start
        obs, _, _, _, _ = env.step(action)
        angle = math.atan2(obs[1], obs[0])
        if step >= n_steps // 2:
            errors.append(abs(math.degrees(math.atan2(math.sin(angle - TARGET), math.cos(angle - TARGET)))))
    return float(np.mean(errors))


def main() -> None:
    th.set_num_threads(1)
    settings = dict(
        model_kwargs=dict(n_members=5, hidden_sizes=(200, 200)), model_fit_kwargs=dict(max_epochs=25), planner="cem",
        planner_kwargs=dict(population_size=200, iterations=3), horizon=15, n_particles=10, propagation="fixed",
        learning_starts=200, model_train_freq=200,
    )
    n_timesteps, eval_steps = 1000, 200
    if QUICK:
        settings.update(model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
                        planner_kwargs=dict(population_size=8, iterations=1),
                        horizon=3, n_particles=2, learning_starts=50, model_train_freq=50)
        n_timesteps, eval_steps = 100, 20
    model = sb3_mbrl.PETS("MPCPolicy", "Pendulum-v1", reward_fn=hold_at_45_degrees, seed=0, verbose=1, **settings)
    model.learn(n_timesteps)
    print(f"PETS after {n_timesteps} steps: mean angle error {mean_angle_error(model, eval_steps):.1f} degrees "
          "from the 45-degree target")


if __name__ == "__main__":
    main()
