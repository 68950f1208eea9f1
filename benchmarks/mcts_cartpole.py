"""
MCTS with the known CartPole-v1 simulator: 50 simulations per step, deterministic episodes of up to 500 steps.

Variants (``--variants``):

- ``uct``: plain UCT, each new node evaluated by a uniformly random rollout of 20 steps (gamma 0.99, c_uct sqrt(2),
  min-max normalised Q values);
- ``uct_edge_value``: the same search, plus a value heuristic at the end of each rollout that survived:
  :func:`edge_value`, the value of balancing forever ``1 / (1 - gamma)`` scaled down by how close the cart will be
  to the edge of the track half a second ahead. Random rollouts see the pole fall but not the slow drift of the cart,
  which ends plain UCT's episodes at ``|x| = 2.4``;
- ``uct_reuse`` and ``uct_edge_value_reuse``: the same two searches with ``reuse_tree=True``: each search starts
  from the subtree of the action taken, kept from the previous search (the simulator is deterministic, so the kept
  child is exactly the new state), and adds its 50 simulations to it.

Per seed: one :class:`sb3_mbrl.MCTSPolicy` (search seed = seed) bound to one env reset with that seed, then
``evaluate_policy`` over ``--episodes`` deterministic episodes (most visited action). Reported: the episodes' returns,
their mean per seed, and milliseconds per action (wall clock of the episodes / actions). Results go to
``benchmarks/results/mcts_cartpole.json`` and ``.png`` with the command and the machine.

Run (one process, one thread)::

    OMP_NUM_THREADS=1 python benchmarks/mcts_cartpole.py
    OMP_NUM_THREADS=1 python benchmarks/mcts_cartpole.py --seeds 0 --episodes 1 --out /tmp/mcts_smoke  # smoke run
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from sb3_mbrl import MCTSPolicy  # noqa: E402

ENV_ID = "CartPole-v1"
TARGET = 490.0
RESULTS = Path(__file__).resolve().parent / "results"
GAMMA = 0.99
X_THRESHOLD = 2.4  # CartPole-v1's track half-length
LOOKAHEAD_S = 0.5  # seconds ahead at the current cart velocity


def edge_value(obs: np.ndarray) -> float:
    """Value heuristic: ``max(0, 1 - |x + 0.5 s * x_dot| / 2.4) / (1 - gamma)`` (the pole is left to the rollouts)."""
    ahead = float(obs[0]) + LOOKAHEAD_S * float(obs[1])
    return max(0.0, 1.0 - abs(ahead) / X_THRESHOLD) / (1.0 - GAMMA)


BASE = dict(n_simulations=50, selection="ucb1", gamma=GAMMA, rollout_depth=20)
VARIANTS: dict[str, dict[str, Any]] = {
    "uct": dict(BASE),
    "uct_edge_value": dict(BASE, value_fn=edge_value),
    "uct_reuse": dict(BASE, reuse_tree=True),
    "uct_edge_value_reuse": dict(BASE, value_fn=edge_value, reuse_tree=True),
}


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "torch": th.__version__, "threads": th.get_num_threads(),
            "load_average_at_start": list(os.getloadavg())}


def run_seed(variant: str, seed: int, episodes: int, simulations: int) -> dict:
    env = Monitor(gym.make(ENV_ID))
    env.reset(seed=seed)
    kwargs = dict(VARIANTS[variant], n_simulations=simulations)
    policy = MCTSPolicy(env.observation_space, env.action_space, mcts_kwargs=kwargs, seed=seed)
    policy.set_env(env)
    start = time.perf_counter()
    returns, lengths = evaluate_policy(policy, env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True)
    seconds = time.perf_counter() - start
    returns_list = [float(r) for r in np.asarray(returns).reshape(-1)]
    lengths_list = [int(n) for n in np.asarray(lengths).reshape(-1)]
    return {
        "seed": seed,
        "episode_returns": returns_list,
        "mean_return": float(np.mean(returns_list)),
        "ms_per_action": 1000.0 * seconds / sum(lengths_list),
        "seconds": seconds,
    }


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(summary["variants"])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    width = 0.8 / max(len(variants), 1)
    for v, name in enumerate(variants):
        runs = summary["variants"][name]["per_seed"]
        for i, run in enumerate(runs):
            x = i + (v - (len(variants) - 1) / 2) * width
            ax.bar(x, run["mean_return"], width=width * 0.9, color=f"C{v}", label=name if i == 0 else None)
            ax.scatter(np.full(len(run["episode_returns"]), x), run["episode_returns"], color="k", s=8, zorder=3)
            ax.text(x, 5, f"{run['ms_per_action']:.0f} ms", ha="center", va="bottom", fontsize=7, rotation=90, color="w")
    ax.axhline(TARGET, color="gray", ls="--", lw=1, label=f"target {TARGET:.0f}")
    seeds = [run["seed"] for run in summary["variants"][variants[0]]["per_seed"]]
    ax.set_xticks(range(len(seeds)), [f"seed {s}" for s in seeds])
    ax.set_ylabel("return (bars: mean of the episodes, dots: episodes)")
    ax.set_ylim(0, 520)
    ax.set_title(f"MCTS, known {ENV_ID} simulator, {summary['settings']['n_simulations']} simulations per step")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--simulations", type=int, default=50)
    parser.add_argument("--out", default=str(RESULTS / "mcts_cartpole"), help="output path without extension")
    args = parser.parse_args()
    th.set_num_threads(1)
    command = "OMP_NUM_THREADS=1 python benchmarks/mcts_cartpole.py " + " ".join(sys.argv[1:])
    summary: dict = {
        "benchmark": "mcts_cartpole",
        "env": ENV_ID,
        "command": command.strip(),
        "machine": machine(),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "target_mean_return": TARGET,
        "settings": {"n_simulations": args.simulations, "episodes_per_seed": args.episodes, "seeds": args.seeds,
                     "deterministic": True, "max_episode_steps": 500},
        "variants": {},
    }
    for variant in args.variants:
        runs = []
        for seed in args.seeds:
            run = run_seed(variant, seed, args.episodes, args.simulations)
            runs.append(run)
            print(f"{variant} seed {seed}: mean {run['mean_return']:.1f} {run['episode_returns']} "
                  f"{run['ms_per_action']:.1f} ms/action", flush=True)
        means = [r["mean_return"] for r in runs]
        summary["variants"][variant] = {
            "mcts_kwargs": {k: (v.__name__ if callable(v) else v) for k, v in VARIANTS[variant].items()}
            | {"n_simulations": args.simulations},
            "per_seed": runs,
            "mean_return": float(np.mean(means)),
            "min_seed_mean_return": float(np.min(means)),
            "ms_per_action": float(np.mean([r["ms_per_action"] for r in runs])),
            "target_met": bool(np.mean(means) >= TARGET),
        }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    plot(summary, out.with_suffix(".png"))
    print(json.dumps({k: {m: v[m] for m in ("mean_return", "min_seed_mean_return", "ms_per_action", "target_met")}
                      for k, v in summary["variants"].items()}, indent=1))


if __name__ == "__main__":
    main()
