"""
MPC with the *true* dynamics on the two continuous cart-pole tasks: an upper bound for PETS, and a check that the
planners, the trajectory evaluation, the envs and their registered reward functions fit together.

    OMP_NUM_THREADS=1 python benchmarks/planners_true_dynamics.py --episodes 1

The torch dynamics below re-implement the envs' step functions for batches (checked against the envs at start).
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium as gym
import numpy as np
import torch as th

import sb3_mbrl.common.envs  # noqa: F401 (registers the ids)
from sb3_mbrl.common import tasks
from sb3_mbrl.common.envs.cartpole import CartPoleContinuousEnv, CartPoleSwingUpEnv
from sb3_mbrl.common.models.dynamics import ModelSample  # what the planners take from a model
from sb3_mbrl.common.planning import (
    CEMOptimizer,
    ICEMOptimizer,
    MPPIOptimizer,
    RandomShootingOptimizer,
    shift_plan,
    trajectory_objective,
)


class BalanceDynamics:
    n_elites = 1
    env = CartPoleContinuousEnv

    def sample(self, obs, action, propagation="random", deterministic=False, generator=None):
        e = self.env
        x, x_dot, theta, theta_dot = obs.unbind(-1)
        force = action[..., 0] * e.force_mag
        total_mass = e.masscart + e.masspole
        pml = e.masspole * e.length
        cos_t, sin_t = th.cos(theta), th.sin(theta)
        temp = (force + pml * theta_dot**2 * sin_t) / total_mass
        theta_acc = (e.gravity * sin_t - cos_t * temp) / (e.length * (4.0 / 3.0 - e.masspole * cos_t**2 / total_mass))
        x_acc = temp - pml * theta_acc * cos_t / total_mass
        next_obs = th.stack(
            [x + e.tau * x_dot, x_dot + e.tau * x_acc, theta + e.tau * theta_dot, theta_dot + e.tau * theta_acc], dim=-1
        )
        return ModelSample(next_obs, th.ones_like(x), tasks.cartpole_continuous_termination(obs, action, next_obs), None)


class SwingUpDynamics:
    n_elites = 1
    env = CartPoleSwingUpEnv

    def _deriv(self, s, force):
        e = self.env
        _, theta, x_dot, theta_dot = s.unbind(-1)
        half, inertia = e.pole_length / 2, e.masspole * e.pole_length**2 / 3
        m11, m12, m22 = e.masscart + e.masspole, -e.masspole * half * th.cos(theta), inertia
        rhs1 = force - e.damping_cart * x_dot - e.masspole * half * th.sin(theta) * theta_dot**2
        rhs2 = -e.masspole * e.gravity * half * th.sin(theta) - e.damping_pole * theta_dot
        det = m11 * m22 - m12 * m12
        return th.stack([x_dot, theta_dot, (m22 * rhs1 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det], dim=-1)

    def sample(self, obs, action, propagation="random", deterministic=False, generator=None):
        e = self.env
        force = e.gear * action[..., 0].clamp(-e.action_limit, e.action_limit)
        s, h = obs, e.sim_dt
        for _ in range(e.frame_skip):
            k1 = self._deriv(s, force)
            k2 = self._deriv(s + 0.5 * h * k1, force)
            k3 = self._deriv(s + 0.5 * h * k2, force)
            k4 = self._deriv(s + h * k3, force)
            s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            out = s[..., 0].abs() > e.rail_limit
            x = s[..., 0].clamp(-e.rail_limit, e.rail_limit)
            x_dot = th.where(out & (s[..., 2] * s[..., 0] > 0), th.zeros_like(x), s[..., 2])
            s = th.stack([x, s[..., 1], x_dot, s[..., 3]], dim=-1)
        reward = tasks.cartpole_swingup_reward(obs, action, s)
        return ModelSample(s, reward, th.zeros_like(reward, dtype=th.bool), None)


TASKS = {
    "balance": ("sb3_mbrl/CartPoleContinuous-v0", BalanceDynamics),
    "swingup": ("sb3_mbrl/CartPoleSwingUp-v0", SwingUpDynamics),
}


def make_planner(name, env, horizon, seed):
    g = th.Generator().manual_seed(seed)
    low, high = env.action_space.low, env.action_space.high
    if name == "cem":
        return CEMOptimizer(low, high, horizon=horizon, population_size=400, n_elites=40, iterations=5, generator=g)
    if name == "icem":
        return ICEMOptimizer(low, high, horizon=horizon, population_size=200, n_elites=20, iterations=3, generator=g)
    if name == "mppi":
        return MPPIOptimizer(low, high, horizon=horizon, population_size=400, iterations=3, temperature=0.5, generator=g)
    return RandomShootingOptimizer(low, high, horizon=horizon, population_size=2000, generator=g)


def check_dynamics(env_id, model):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = (rng.uniform(-1, 1, 1) * env.action_space.high).astype(np.float32)
        pred = model.sample(th.as_tensor(obs, dtype=th.float64)[None], th.as_tensor(a, dtype=th.float64)[None])
        obs, r, term, trunc, _ = env.step(a)
        assert np.allclose(pred.next_obs[0].numpy(), obs, atol=1e-4), (pred.next_obs, obs)
        if term or trunc:
            obs, _ = env.reset()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--planners", nargs="+", default=["cem", "icem", "mppi", "rs"])
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=25)
    args = parser.parse_args()
    th.set_num_threads(1)
    for task in args.tasks:
        env_id, model_cls = TASKS[task]
        model = model_cls()
        check_dynamics(env_id, model)
        reward_fn, termination_fn = tasks.get_reward_fn(env_id), tasks.get_termination_fn(env_id)
        for name in args.planners:
            returns, times = [], []
            for episode in range(args.episodes):
                env = gym.make(env_id)
                planner = make_planner(name, env, args.horizon, seed=episode)
                obs, _ = env.reset(seed=episode)
                plan, total, done = None, 0.0, False
                while not done:
                    start = time.perf_counter()
                    init = None if plan is None else shift_plan(plan, planner.action_center)
                    state = th.as_tensor(obs)
                    objective = trajectory_objective(
                        model, state, n_particles=1, reward_fn=reward_fn, termination_fn=termination_fn
                    )
                    plan = planner.optimize(objective, init)
                    times.append(time.perf_counter() - start)
                    obs, reward, terminated, truncated, _ = env.step(plan[0].numpy())
                    total += reward
                    done = terminated or truncated
                returns.append(total)
                stats = dict(planner.last_stats)
                planner.reset()
            print(
                f"{task:8s} {name:5s} return {np.mean(returns):7.2f} +- {np.std(returns):5.2f} "
                f"({args.episodes} ep.)  {1000 * np.mean(times):6.1f} ms/step  last step: {stats}"
            )
            assert all(math.isfinite(r) for r in returns)


if __name__ == "__main__":
    main()
