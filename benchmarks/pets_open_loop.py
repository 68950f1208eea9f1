"""
Open-loop plans vs MPC on the pendulum swing-up (Pendulum-v1), the course notes' "Versions" of model-based RL:

* ``mpc``: Version 1.5, model-predictive control: plan at every step, execute the first action (``replan_every=1``);
* ``open_h4``: plan every ``H/4`` steps and execute those actions open loop (``replan_every=H // 4``);
* ``open_h``: Version 1.0's open-loop execution: each whole ``H``-step plan is executed before planning again
  (``replan_every=H``);
* ``once``: Version 0.5's single-shot planning: one plan per episode from the start state, its horizon the episode
  length (``horizon=replan_every=episode length``), executed without replanning.

Two kinds of model:

1. the *true* dynamics (a batched torch re-implementation of Pendulum-v1, checked against the env at start), in a
   deterministic env and with Gaussian noise added to every executed torque (``--noise``): what open loop loses when
   the world deviates from the plan;
2. learned PETS models: one trained with MPC (``learning_starts`` random steps, then ``--train-episodes`` planned
   episodes, a refit after each: Versions 1.0/1.5's iterative re-fitting), and one fitted once on the random steps
   only (``model_train_freq=None``: Version 0.5's data and model), each evaluated with the modes above.

All modes go through :class:`sb3_mbrl.MPCPolicy` and its ``replan_every`` option (with the true dynamics in place of
the policy's ensemble). Returns are undiscounted sums over full 200-step episodes (Pendulum's best is about -150 from
a random start; uniformly random torques get about -1200).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/pets_open_loop.py            # ~10 CPU minutes: JSON + PNG in results/
    OMP_NUM_THREADS=1 python benchmarks/pets_open_loop.py --quick    # smoke run (~1 minute), *_quick.json/.png
"""

from __future__ import annotations

import argparse
import datetime
import inspect
import json
import os
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from mbpo_benchmark import machine as mbpo_machine  # the results format of the MBPO benchmarks

from sb3_mbrl import PETS, MPCPolicy
from sb3_mbrl.common import tasks
from sb3_mbrl.common.models.dynamics import ModelSample  # what the planners take from a model

RESULTS = Path(__file__).resolve().parent / "results"


class PendulumDynamics(th.nn.Module):
    """Pendulum-v1's step for batches of observations ``(cos, sin, thdot)``, with its reward."""

    n_elites = 1
    g, m, length, dt, max_speed, max_torque = 10.0, 1.0, 1.0, 0.05, 8.0, 2.0

    def sample(self, obs, action, propagation="mean", deterministic=False, generator=None):
        theta = th.atan2(obs[..., 1], obs[..., 0])
        u = action[..., 0].clamp(-self.max_torque, self.max_torque)
        thdot = obs[..., 2] + (3 * self.g / (2 * self.length) * th.sin(theta) + 3.0 / (self.m * self.length**2) * u) * self.dt
        thdot = thdot.clamp(-self.max_speed, self.max_speed)
        theta = theta + thdot * self.dt
        next_obs = th.stack([th.cos(theta), th.sin(theta), thdot], dim=-1)
        reward = tasks.pendulum_reward(obs, action, next_obs)
        return ModelSample(next_obs, reward, th.zeros_like(reward, dtype=th.bool), None)


def check_dynamics() -> float:
    """Largest deviation of :class:`PendulumDynamics` from the env over 100 random steps (asserted below 1e-4)."""
    env, model = gym.make("Pendulum-v1"), PendulumDynamics()
    obs, _ = env.reset(seed=0)
    rng, worst = np.random.default_rng(0), 0.0
    for _ in range(100):
        action = rng.uniform(-2, 2, 1).astype(np.float32)
        pred = model.sample(th.as_tensor(obs, dtype=th.float64)[None], th.as_tensor(action, dtype=th.float64)[None])
        next_obs, reward, *_ = env.step(action)
        worst = max(worst, float(np.abs(pred.next_obs[0].numpy() - next_obs).max()), abs(float(pred.reward[0]) - reward))
        obs = next_obs
    assert worst < 1e-4, worst
    return worst


def derived_policy(policy: MPCPolicy, horizon: int, replan_every: int, planner_kwargs: dict | None = None) -> MPCPolicy:
    """A policy with ``policy``'s settings but ``horizon``/``replan_every``, planning through the same model."""
    accepted = inspect.signature(MPCPolicy.__init__).parameters
    params = {k: v for k, v in policy._get_constructor_parameters().items() if k in accepted}
    params.update(horizon=horizon, replan_every=replan_every)
    if planner_kwargs:
        params["planner_kwargs"] = {**params["planner_kwargs"], **planner_kwargs}
    new = MPCPolicy(**params)
    new.dynamics_model = policy.dynamics_model
    return new


def run_episode(policy: MPCPolicy, seed: int, noise: float, episode_steps: int) -> dict:
    env = gym.make("Pendulum-v1", max_episode_steps=episode_steps)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(10_000 + seed)
    state, total, plans, done = None, 0.0, 0.0, False
    start = time.process_time()
    while not done:
        action, state = policy.predict(obs, state=state)
        plans += policy.last_planner_stats.get("replanned_frac", 1.0)
        if noise > 0:
            action = np.clip(action + noise * rng.standard_normal(action.shape), -2.0, 2.0).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        done = terminated or truncated
    return {"return": total, "plans": plans, "cpu_s": time.process_time() - start}


def evaluate(policies: dict[str, MPCPolicy], seed: int, episodes: int, noise: float, episode_steps: int) -> dict:
    out = {}
    for mode, policy in policies.items():
        runs = [run_episode(policy, 1000 * seed + ep, noise, episode_steps) for ep in range(episodes)]
        out[mode] = {key: [r[key] for r in runs] for key in runs[0]}
        print(f"    {mode:8s} returns {np.round(out[mode]['return'], 1).tolist()}  plans/ep "
              f"{np.mean(out[mode]['plans']):.0f}  {np.mean(out[mode]['cpu_s']):.1f} CPU s/ep", flush=True)
    return out


def modes(horizon: int, episode_steps: int) -> dict[str, tuple[int, int]]:
    """mode -> (horizon, replan_every)."""
    return {"mpc": (horizon, 1), "open_h4": (horizon, max(1, horizon // 4)), "open_h": (horizon, horizon),
            "once": (episode_steps, episode_steps)}


def machine() -> dict:
    """The MBPO benchmarks' machine record, with the Python version and the load average."""
    return {**mbpo_machine(), "python": platform.python_version(),
            "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=2, help="evaluation episodes per seed and mode")
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--noise", type=float, default=0.5, help="std of the torque noise of the noisy true-model env")
    parser.add_argument("--train-episodes", type=int, default=2, help="planned PETS episodes after the random one")
    parser.add_argument("--once-iterations", type=int, default=15, help="CEM iterations of the single-shot plan")
    parser.add_argument("--parts", nargs="+", default=["true", "learned"], choices=["true", "learned"])
    parser.add_argument("--quick", action="store_true", help="smoke run: 1 seed, 1 episode, 40-step episodes")
    args = parser.parse_args()
    th.set_num_threads(1)
    episode_steps = 200
    if args.quick:
        args.seeds, args.episodes, args.train_episodes, episode_steps = args.seeds[:1], 1, 1, 40
    wall, cpu = time.time(), time.process_time()
    mode_table = modes(args.horizon, episode_steps)
    true_planner = dict(population_size=300, iterations=5)
    learned_kwargs = dict(
        model_kwargs=dict(n_members=5, n_elites=5, hidden_sizes=(64, 64)),
        model_fit_kwargs=dict(batch_size=64, max_epochs=50, patience=50),
        planner="cem", planner_kwargs=dict(population_size=100, iterations=3), horizon=args.horizon,
        n_particles=5, propagation="fixed", learning_starts=episode_steps, model_train_freq=-1,
    )
    results: dict = {}
    print(f"true dynamics check: max deviation {check_dynamics():.2e}")

    if "true" in args.parts:
        for noise in (0.0, args.noise):
            setting = f"true model, torque noise {noise}"
            print(setting, flush=True)
            results[setting] = {}
            for seed in args.seeds:
                base = MPCPolicy(gym.make("Pendulum-v1").observation_space, gym.make("Pendulum-v1").action_space,
                                 model_kwargs=dict(n_members=1, n_elites=1, hidden_sizes=(4,)),
                                 reward_fn=tasks.pendulum_reward, planner="cem", planner_kwargs=true_planner,
                                 horizon=args.horizon, n_particles=1, propagation="mean", planner_seed=seed)
                base.dynamics_model = PendulumDynamics()
                policies = {
                    mode: derived_policy(base, h, k, dict(iterations=args.once_iterations) if mode == "once" else None)
                    for mode, (h, k) in mode_table.items()
                }
                print(f"  seed {seed}", flush=True)
                results[setting][seed] = evaluate(policies, seed, args.episodes, noise, episode_steps)

    if "learned" in args.parts:
        for setting, fit_once in (("learned model, refitted (PETS)", False), ("learned model, fitted once", True)):
            print(setting, flush=True)
            results[setting] = {}
            for seed in args.seeds:
                start = time.process_time()
                env = gym.make("Pendulum-v1", max_episode_steps=episode_steps)
                overrides = dict(model_train_freq=None) if fit_once else {}
                agent = PETS("MPCPolicy", env, **{**learned_kwargs, **overrides}, seed=seed)
                agent.learn(episode_steps * (1 if fit_once else 1 + args.train_episodes))
                train_returns = [float(info["r"]) for info in agent.ep_info_buffer]
                print(f"  seed {seed}: trained in {time.process_time() - start:.0f} CPU s, "
                      f"{agent.model_based_state.n_fits} fits, episode returns {np.round(train_returns, 1).tolist()}")
                policies = {
                    mode: derived_policy(agent.policy, h, k, dict(iterations=args.once_iterations) if mode == "once"
                                         else None)
                    for mode, (h, k) in mode_table.items()
                }
                results[setting][seed] = evaluate(policies, seed, args.episodes, 0.0, episode_steps)
                results[setting][seed]["train"] = {"returns": train_returns, "n_fits": agent.model_based_state.n_fits,
                                                   "cpu_s": time.process_time() - start}

    summary: dict = {}
    for setting, per_seed in results.items():
        summary[setting] = {}
        for mode in mode_table:
            seed_means = [float(np.mean(per_seed[s][mode]["return"])) for s in per_seed]
            summary[setting][mode] = {
                "mean": float(np.mean(seed_means)), "std_over_seeds": float(np.std(seed_means)),
                "seed_means": seed_means, "plans_per_episode": float(np.mean([np.mean(per_seed[s][mode]["plans"])
                                                                             for s in per_seed])),
                "cpu_s_per_episode": float(np.mean([np.mean(per_seed[s][mode]["cpu_s"]) for s in per_seed])),
            }
    record = {
        "benchmark": "pets_open_loop", "command": "OMP_NUM_THREADS=1 python " + " ".join(sys.argv),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "machine": machine(),
        "env": "Pendulum-v1", "episode_steps": episode_steps, "seeds": args.seeds, "episodes": args.episodes,
        "modes": {m: {"horizon": h, "replan_every": k} for m, (h, k) in mode_table.items()},
        "true_planner": {"planner": "cem", **true_planner, "once_iterations": args.once_iterations,
                         "n_particles": 1},
        "torque_noise": args.noise, "learned_kwargs": learned_kwargs, "train_episodes": args.train_episodes,
        "summary": summary, "per_seed": results,
        "total_cpu_s": time.process_time() - cpu, "total_wall_s": time.time() - wall,
    }
    name = "pets_open_loop_quick" if args.quick else "pets_open_loop"
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps(record, indent=1, default=str))
    plot(summary, mode_table, RESULTS / f"{name}.png")
    for setting, row in summary.items():
        print(f"{setting:34s} " + "  ".join(f"{m} {v['mean']:7.1f} +- {v['std_over_seeds']:5.1f}" for m, v in row.items()))
    print(f"total: {record['total_cpu_s']:.0f} CPU s, {record['total_wall_s']:.0f} s wall")


def plot(summary: dict, mode_table: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings, modes_ = list(summary), list(mode_table)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    width = 0.8 / len(modes_)
    for i, mode in enumerate(modes_):
        h, k = mode_table[mode]
        xs = np.arange(len(settings)) + (i - (len(modes_) - 1) / 2) * width
        means = [summary[s][mode]["mean"] for s in settings]
        stds = [summary[s][mode]["std_over_seeds"] for s in settings]
        ax.bar(xs, means, width, yerr=stds, capsize=3, label=f"{mode} (H={h}, replan every {k})")
        for x, s in zip(xs, settings, strict=True):
            ax.scatter([x] * len(summary[s][mode]["seed_means"]), summary[s][mode]["seed_means"], s=10, c="k", zorder=3)
    ax.set_xticks(np.arange(len(settings)), [s.replace(", ", ",\n") for s in settings])
    ax.set_ylabel("episode return (mean over seeds; dots: seeds)")
    ax.set_title("Pendulum-v1: open-loop plans vs MPC (higher is better)")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
