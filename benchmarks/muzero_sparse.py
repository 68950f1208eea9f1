"""
MuZero on a sparse-reward task where search matters, against SB3 DQN with tuned settings, at equal env steps.

The task: ``sb3_mbrl/CombinationLock-v0`` (:class:`sb3_mbrl.common.envs.CombinationLockEnv`): 6 cells with one-hot
observations; in cell ``i`` the action ``pattern[i]`` (``1, 0, 0, 1, 0``) moves one cell forward, the other one back;
reward 1 only at the last cell, which ends the episode; 15-step episodes. Uniformly random actions open it in about a
third of the episodes; no constant policy ever does.

Methods:

- ``muzero``: :class:`sb3_mbrl.MuZero` with the settings of ``tests/test_muzero.py``'s learning check (``gamma=0.9``,
  25 simulations, ``td_steps=15``, ``learning_rate=1e-2``, batch 64, 2 gradient steps per env step, ``net_arch=[32]``,
  ``latent_dim=16``);
- ``dqn``: SB3 DQN. The rl-zoo has no entry for this task, so the baseline is the better of the zoo's two tuned
  settings for sparse-reward classic control (``MountainCar-v0`` and ``Acrobot-v1`` in rl-zoo3's dqn.yml), each with
  its learning rate times 1/3, 1 and 3: ``--dqn-grid`` runs all six on the seeds, the report names the best (lowest
  median steps to open the lock on every evaluation from then on, then the highest final success) and compares with
  it.

Each (method, seed) learns ``--steps`` env steps in one ``learn()`` call (so exploration schedules see the whole
budget) and is evaluated every ``--eval-every`` steps on ``--episodes`` deterministic episodes (the env is
deterministic, so success is 0 or 1 per evaluation). Reported per seed: the first step at which the lock opens
(success 1), whether it stays open at every later evaluation, and the final success; per method the median over
seeds. Results: ``benchmarks/results/muzero_sparse.json`` and ``.png``, with the command and the machine.

Run (one process, one thread)::

    OMP_NUM_THREADS=1 python benchmarks/muzero_sparse.py
    OMP_NUM_THREADS=1 python benchmarks/muzero_sparse.py --seeds 0 --steps 600 --out /tmp/muzero_sparse.json  # smoke
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
from mcts_cartpole import machine  # noqa: E402

import sb3_mbrl  # noqa: E402,F401  (registers the lock)
from sb3_mbrl import MuZero  # noqa: E402

ENV_ID = "sb3_mbrl/CombinationLock-v0"
MUZERO_KWARGS: dict[str, Any] = dict(
    gamma=0.9,
    n_simulations=25,
    td_steps=15,
    temperature=1.0,
    batch_size=64,
    gradient_steps=2,
    learning_rate=1e-2,
    learning_starts=100,
    policy_kwargs=dict(net_arch=[32], latent_dim=16),
)
LR_FACTORS = (1 / 3, 1.0, 3.0)


def zoo_dqn(task: str) -> dict[str, Any]:
    """rl-zoo3's tuned DQN hyperparameters for ``task`` (without ``n_timesteps``; ``policy_kwargs`` parsed)."""
    import rl_zoo3

    with open(os.path.join(os.path.dirname(rl_zoo3.__file__), "hyperparams", "dqn.yml")) as f:
        params = dict(yaml.load(f, Loader=yaml.UnsafeLoader)[task])  # the zoo's files use !!float tags
    params.pop("n_timesteps")
    params["policy_kwargs"] = eval(params["policy_kwargs"], {"dict": dict})  # the zoo stores "dict(net_arch=...)"
    return params


def dqn_configs() -> dict[str, dict[str, Any]]:
    configs = {}
    for task in ("MountainCar-v0", "Acrobot-v1"):
        base = zoo_dqn(task)
        for factor in LR_FACTORS:
            configs[f"dqn[{task} zoo, lr x{factor:.2g}]"] = dict(base, learning_rate=base["learning_rate"] * factor)
    return configs


class SuccessEval(BaseCallback):
    """Every ``eval_every`` env steps: the success rate of the deterministic policy over ``episodes`` episodes."""

    def __init__(self, eval_every: int, episodes: int, seed: int) -> None:
        super().__init__()
        self.eval_every, self.episodes, self.seed = eval_every, episodes, seed
        self.env = gym.make(ENV_ID)
        self.curve: list[list[float]] = []

    def evaluate(self) -> float:
        wins = 0
        for episode in range(self.episodes):
            obs, _ = self.env.reset(seed=10_000 * (self.seed + 1) + episode)
            while True:
                action, _ = self.model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, _ = self.env.step(int(action))
                if terminated or truncated:
                    break
            wins += int(terminated)
        return wins / self.episodes

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_every == 0:
            self.curve.append([self.num_timesteps, self.evaluate()])
        return True


def make(method: str, seed: int, configs: dict[str, dict[str, Any]]) -> Any:
    if method == "muzero":
        return MuZero("MuZeroPolicy", ENV_ID, seed=seed, device="cpu", **MUZERO_KWARGS)
    params = dict(configs[method])
    return DQN(params.pop("policy"), ENV_ID, seed=seed, device="cpu", **params)


def run_one(method: str, seed: int, args: argparse.Namespace, configs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    th.set_num_threads(1)
    model = make(method, seed, configs)
    callback = SuccessEval(args.eval_every, args.episodes, seed)
    start = time.process_time()
    model.learn(args.steps, callback=callback)
    curve = callback.curve
    opened = [s for s, rate in curve if rate >= 1.0]
    first = int(opened[0]) if opened else None
    stays = first is not None and all(rate >= 1.0 for s, rate in curve if s >= first)
    print(f"{method} seed {seed}: first open {first}, stays open {stays}, final {curve[-1][1]}", flush=True)
    return {
        "method": method,
        "seed": seed,
        "curve": curve,
        "first_open": first,
        "stays_open": stays,
        "final_success": curve[-1][1],
        "cpu_s": time.process_time() - start,
    }


def median_first(runs: list[dict[str, Any]], stable: bool) -> float | None:
    """The median over seeds of the first step the lock opened (for good, if ``stable``); None: not in most seeds."""
    firsts = [r["first_open"] if (r["stays_open"] or not stable) and r["first_open"] is not None else np.inf for r in runs]
    median = float(np.median(firsts))
    return median if np.isfinite(median) else None


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    methods = sorted({r["method"] for r in runs})
    summary: dict[str, Any] = {"methods": {}}
    for method in methods:
        mine = [r for r in runs if r["method"] == method]
        summary["methods"][method] = {
            "seeds": len(mine),
            "median_first_open": median_first(mine, stable=False),
            "median_first_open_for_good": median_first(mine, stable=True),
            "seeds_open_for_good": sum(r["stays_open"] for r in mine),
            "mean_final_success": float(np.mean([r["final_success"] for r in mine])),
            "cpu_s_median": float(np.median([r["cpu_s"] for r in mine])),
        }
    dqns = {m: v for m, v in summary["methods"].items() if m.startswith("dqn")}
    if dqns:
        def rank(m: str) -> tuple[float, float]:
            first = dqns[m]["median_first_open_for_good"]
            return (np.inf if first is None else first, -dqns[m]["mean_final_success"])

        best = min(dqns, key=rank)
        summary["best_dqn"] = best
    return summary


def plot(runs: list[dict[str, Any]], summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = ["muzero"] + ([summary["best_dqn"]] if "best_dqn" in summary else [])
    fig, ax = plt.subplots(figsize=(7, 4))
    for method, color in zip(shown, ("tab:green", "tab:orange"), strict=False):
        mine = [r for r in runs if r["method"] == method]
        if not mine:
            continue
        n = min(len(r["curve"]) for r in mine)
        steps = np.array(mine[0]["curve"])[:n, 0]
        rates = np.array([np.array(r["curve"])[:n, 1] for r in mine])
        ax.plot(steps, rates.mean(axis=0), color=color, lw=2, label=f"{method}: mean of {len(mine)} seeds")
        for i, r in enumerate(rates):  # seeds a little apart, so that equal curves stay visible
            ax.plot(steps, r + 0.01 * (i - len(rates) / 2), color=color, alpha=0.25, lw=1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("success of the deterministic policy")
    ax.set_title("CombinationLock-v0 (sparse reward): MuZero vs tuned DQN")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--eval-every", type=int, default=300)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--no-dqn-grid", action="store_true", help="MuZero only")
    parser.add_argument("--out", default=str(HERE / "results" / "muzero_sparse.json"))
    args = parser.parse_args()
    configs = dqn_configs()
    methods = ["muzero"] + ([] if args.no_dqn_grid else list(configs))
    out = Path(args.out)
    results: dict[str, Any] = json.loads(out.read_text()) if out.exists() else {"runs": []}
    done = {(r["method"], r["seed"]) for r in results["runs"]}
    for seed in args.seeds:
        for method in methods:
            if (method, seed) in done:
                continue
            results["runs"].append(run_one(method, seed, args, configs))
            summary = summarise(results["runs"])
            results.update(
                benchmark="muzero_sparse",
                env=ENV_ID,
                command="OMP_NUM_THREADS=1 python benchmarks/muzero_sparse.py " + " ".join(sys.argv[1:]),
                settings={"muzero": {k: str(v) for k, v in MUZERO_KWARGS.items()},
                          "dqn": {m: {k: str(v) for k, v in c.items()} for m, c in configs.items()},
                          "steps": args.steps, "eval_every": args.eval_every, "episodes": args.episodes},
                machine=machine(),
                date=datetime.datetime.now().isoformat(timespec="seconds"),
                summary=summary,
            )
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=1))
            plot(results["runs"], summary, out.with_suffix(".png"))
    print(json.dumps(results.get("summary"), indent=1))


if __name__ == "__main__":
    main()
