"""
Tree search through a learned model against DynaDQN and DQN at equal env steps, on CartPole-v1.

The tree-search issue's target: MCTS over the learned ensemble ahead of DynaDQN at equal env steps. Methods:

- ``pets_mcts``: :class:`sb3_mbrl.PETS` with ``planner="mcts"`` and the zoo entry's settings
  (``zoo_configs/pets.yml``, CartPole-v1: a 3 x 32x32 ensemble, 16 simulations, 4 batched rollouts of 10 steps,
  the known CartPole termination, a learned reward);
- ``dyna_dqn``: :class:`sb3_mbrl.DynaDQN` with its defaults on the rl-zoo's tuned DQN settings (as in
  ``dyna_dqn_cartpole.py``);
- ``dqn``: SB3 DQN with the rl-zoo's tuned CartPole-v1 hyperparameters.

Each (method, seed) learns up to each step in ``--eval-at`` and is evaluated there on ``--episodes`` deterministic
episodes of up to 500 steps (eval env seeded ``10_000 + seed``); the default steps are multiples of 256, the zoo
DQN's ``train_freq``, so that every method is evaluated after the same number of env steps. Reported per step:
every seed's mean return, the median over seeds per method, CPU-seconds (training and evaluation apart) and ms of
CPU per action.
Results: ``benchmarks/results/mcts_learned_cartpole.json`` and ``.png`` with the command and the machine; runs
already in the JSON are skipped (the run resumes).

Run (one process, one thread)::

    OMP_NUM_THREADS=1 python benchmarks/mcts_learned_cartpole.py
    OMP_NUM_THREADS=1 python benchmarks/mcts_learned_cartpole.py --seeds 0 --eval-at 300 --episodes 1 --out /tmp/smoke.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
from dyna_dqn_cartpole import make_agent, zoo_hyperparams  # noqa: E402  (the zoo's DQN settings, one copy)
from mcts_cartpole import machine  # noqa: E402

from sb3_mbrl import PETS  # noqa: E402

ENV_ID = "CartPole-v1"
METHODS = ("pets_mcts", "dyna_dqn", "dqn")


def pets_zoo_entry() -> dict[str, Any]:
    with open(HERE.parent / "zoo_configs" / "pets.yml") as f:
        entry = dict(yaml.safe_load(f)[ENV_ID])
    entry.pop("n_timesteps")
    return entry


def make(method: str, seed: int) -> Any:
    if method == "pets_mcts":
        entry = pets_zoo_entry()
        return PETS(entry.pop("policy"), ENV_ID, seed=seed, device="cpu", **entry)
    return make_agent(method, seed, zoo_hyperparams(), {})


def run_one(method: str, seed: int, eval_at: list[int], episodes: int) -> dict[str, Any]:
    th.set_num_threads(1)
    warnings.filterwarnings("ignore", message=r".*before learning_starts")  # DQN's first evaluation comes before it
    model = make(method, seed)
    eval_env = Monitor(gym.make(ENV_ID))
    eval_env.reset(seed=10_000 + seed)
    points = []
    train_cpu = 0.0
    for step in eval_at:
        start = time.process_time()
        model.learn(step - model.num_timesteps, reset_num_timesteps=model.num_timesteps == 0)
        train_cpu += time.process_time() - start
        start = time.process_time()
        returns, lengths = evaluate_policy(
            model, eval_env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True, warn=False
        )
        eval_cpu = time.process_time() - start
        points.append(
            {
                "eval_at": step,
                "timesteps": int(model.num_timesteps),
                "mean_return": float(np.mean(returns)),
                "returns": [float(r) for r in returns],
                "train_cpu_s": train_cpu,
                "eval_cpu_s": eval_cpu,
                "ms_per_action": 1000 * eval_cpu / max(1, int(np.sum(lengths))),
            }
        )
        print(f"{method} seed {seed} step {model.num_timesteps}: {points[-1]['mean_return']:.1f}", flush=True)
    return {"method": method, "seed": seed, "curve": points}


def summarise(runs: list[dict[str, Any]], eval_at: list[int]) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for method in METHODS:
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        summary[method] = {
            str(step): float(np.median([p["mean_return"] for r in mine for p in r["curve"] if p["eval_at"] == step]))
            for step in eval_at
            if any(p["eval_at"] == step for r in mine for p in r["curve"])
        }
    if "pets_mcts" in summary and "dyna_dqn" in summary:
        common = [s for s in summary["pets_mcts"] if s in summary["dyna_dqn"]]
        summary["pets_mcts_ahead_of_dyna_dqn_at"] = {s: summary["pets_mcts"][s] > summary["dyna_dqn"][s] for s in common}
    return summary


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for method, color in zip(METHODS, ("tab:green", "tab:blue", "tab:orange"), strict=True):
        mine = [r for r in runs if r["method"] == method]
        for i, r in enumerate(mine):
            xs = [p["timesteps"] for p in r["curve"]]
            ys = [p["mean_return"] for p in r["curve"]]
            ax.plot(xs, ys, "o-", color=color, alpha=0.6, lw=1, label=f"{method} ({len(mine)} seeds)" if i == 0 else None)
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean return, 10 deterministic episodes")
    ax.set_title("CartPole-v1: search through a learned model vs DynaDQN and DQN")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--eval-at", nargs="+", type=int, default=[512, 1024, 2048])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--out", default=str(HERE / "results" / "mcts_learned_cartpole.json"))
    args = parser.parse_args()
    out = Path(args.out)
    results: dict[str, Any] = json.loads(out.read_text()) if out.exists() else {"runs": []}
    done = {(r["method"], r["seed"]) for r in results["runs"]}
    for seed in args.seeds:
        for method in args.methods:
            if (method, seed) in done:
                continue
            results["runs"].append(run_one(method, seed, args.eval_at, args.episodes))
            results.update(
                benchmark="mcts_learned_cartpole",
                command="OMP_NUM_THREADS=1 python benchmarks/mcts_learned_cartpole.py " + " ".join(sys.argv[1:]),
                settings={"pets_mcts": pets_zoo_entry(), "dqn_zoo": {k: str(v) for k, v in zoo_hyperparams().items()},
                          "eval_at": args.eval_at, "episodes": args.episodes},
                machine=machine(),
                date=datetime.datetime.now().isoformat(timespec="seconds"),
                summary=summarise(results["runs"], args.eval_at),
            )
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=1))
            plot(results["runs"], out.with_suffix(".png"))
    print(json.dumps(results.get("summary"), indent=1))


if __name__ == "__main__":
    main()
