"""
PETS learning benchmarks: deterministic evaluation (10 episodes) after a budget of training episodes, per seed.

Targets (issue 4): InvertedPendulum-v5 >= 950 within 5 episodes, Pendulum-v1 >= -200 within 15 episodes, cart-pole
swing-up (``sb3_mbrl/CartPoleSwingUp-v0``, 200-step trials) >= 180 within 15 trials. ``learning_starts`` steps of
uniform actions come first: for Pendulum and the swing-up they are one whole episode, which counts in the budget; for
InvertedPendulum they are 50 steps (about 8 episodes of a few steps), which do not (the budget counts its planned
episodes, and the JSON records the random ones). The model is refitted
after every episode (``model_train_freq=-1``, PETS's schedule), and the 10-episode deterministic evaluations run right
after the fits of the episodes listed in ``eval_at`` (the budget, and earlier episodes where affordable). The return
of each training episode (planned with ``deterministic=False``) is recorded too.

Each (task, seed) runs in its own process and writes ``benchmarks/results/pets/<task>/seed<k>.json``; ``--report``
aggregates them into ``benchmarks/results/pets_returns.json`` and ``.png``.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/pets_returns.py --task inverted_pendulum --seeds 0 1 2
    python benchmarks/pets_returns.py --report

The planner settings are sized for one CPU core (see ``TASKS``; smaller populations, fewer particles and smaller
models than the paper's), and they are recorded in every JSON. For scale: MPC with the *true* swing-up dynamics
(``benchmarks/planners_true_dynamics.py``, horizon 25) scores 181 with iCEM (population 200) and 179 with CEM
(population 400, 5 iterations), so 180 is at the level of a perfect model for these planners.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def inverted_pendulum_planning_reward(obs, action, next_obs):
    """
    The env's reward (1 while the pole is up) minus small penalties on the pole angle and the cart position.

    With the alive bonus alone every surviving plan ties and MPC drifts the cart into the end of its rail (where the
    pole falls); the planning reward keeps it centred. The reported returns are the env's own.
    """
    from sb3_mbrl.common.tasks import inverted_pendulum_termination

    alive = (~inverted_pendulum_termination(obs, action, next_obs)).to(next_obs.dtype)
    return alive * (1.0 - next_obs[..., 1] ** 2 - next_obs[..., 0] ** 2)


TASKS: dict[str, dict] = {
    # 50 random steps are ~8 episodes of ~6 steps: for this task the budget counts the planned episodes only
    "inverted_pendulum": dict(
        env_id="InvertedPendulum-v5", budget=5, threshold=950.0, eval_at=[4, 5], count_random=False,
        kwargs=dict(
            model_kwargs=dict(n_members=5, n_elites=5, hidden_sizes=(64, 64)),
            model_fit_kwargs=dict(batch_size=32, max_epochs=300, patience=300), planner="cem",
            planner_kwargs=dict(population_size=100, iterations=3), horizon=20,
            n_particles=5, propagation="fixed", learning_starts=50, model_train_freq=-1,
        ),
        reward_fn="inverted_pendulum_planning_reward",
    ),
    "pendulum": dict(
        env_id="Pendulum-v1", budget=15, threshold=-200.0, eval_at=[15],
        kwargs=dict(
            model_kwargs=dict(n_members=5, n_elites=5, hidden_sizes=(200, 200)),
            model_fit_kwargs=dict(batch_size=64, max_epochs=100, patience=100), planner="cem",
            planner_kwargs=dict(population_size=200, iterations=3), horizon=25,
            n_particles=5, propagation="fixed", learning_starts=200, model_train_freq=-1,
        ),
    ),
    "swingup": dict(
        env_id="sb3_mbrl/CartPoleSwingUp-v0", budget=15, threshold=180.0, eval_at=[15],
        kwargs=dict(
            model_kwargs=dict(n_members=5, n_elites=5, hidden_sizes=(200, 200, 200), obs_preprocess="auto"),
            model_fit_kwargs=dict(batch_size=64, max_epochs=100, patience=100), planner="icem",
            planner_kwargs=dict(population_size=200, iterations=3), horizon=25,
            n_particles=5, propagation="fixed", learning_starts=200, model_train_freq=-1,
            # the default: sin/cos of the pole angle (tasks.cartpole_swingup_obs_preprocess)
        ),
    ),
}


def machine() -> dict:
    import torch as th

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": th.__version__, "threads": th.get_num_threads(),
            "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None}


def run_one(task: str, seed: int, out: Path, overrides: dict) -> None:
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.evaluation import evaluate_policy

    import sb3_mbrl.common.envs  # noqa: F401 (registers the cart-pole envs)
    from sb3_mbrl import PETS

    th.set_num_threads(1)
    spec = TASKS[task]
    kwargs = {**spec["kwargs"], **overrides}
    if spec.get("reward_fn"):
        kwargs["reward_fn"] = globals()[spec["reward_fn"]]
    model = PETS("MPCPolicy", spec["env_id"], seed=seed, **kwargs)
    eval_env = gym.make(spec["env_id"])
    eval_env.reset(seed=10_000 + seed)
    record: dict = {
        "task": task, "env": spec["env_id"], "seed": seed, "budget_episodes": spec["budget"],
        "threshold": spec["threshold"], "kwargs": {k: (v.__name__ if callable(v) else v) for k, v in kwargs.items()},
        "episodes": [], "evaluations": [], "machine": machine(),
    }
    start, cpu_start = time.perf_counter(), time.process_time()

    def save() -> None:
        record["wall_s"] = time.perf_counter() - start
        record["cpu_s"] = time.process_time() - cpu_start
        record["date"] = datetime.datetime.now().isoformat(timespec="seconds")
        out.write_text(json.dumps(record, indent=1, default=str))

    class Episodes(BaseCallback):
        """Records each training episode; evaluates after the fit that follows an episode in eval_at."""

        def __init__(self):
            super().__init__()
            self.pending: list[int] = []

        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                if done and "episode" in info:
                    planned = self.model.num_timesteps > self.model.learning_starts
                    record["episodes"].append({"episode": len(record["episodes"]) + 1,
                                               "counted": planned or spec.get("count_random", True),
                                               "return": float(info["episode"]["r"]),
                                               "length": int(info["episode"]["l"]), "env_steps": self.model.num_timesteps,
                                               "planned": planned, "wall_s": time.perf_counter() - start})
                    n = sum(e["counted"] for e in record["episodes"])
                    record["episodes"][-1]["counted_episode"] = n if record["episodes"][-1]["counted"] else None
                    print(f"{task} seed {seed} episode {n} ({'planned' if planned else 'random'}): "
                          f"{info['episode']['r']:.1f} ({info['episode']['l']} steps, {time.perf_counter() - start:.0f}s)",
                          flush=True)
                    if record["episodes"][-1]["counted"] and n in spec["eval_at"]:
                        self.pending.append(n)
            # stop once the budget is spent and evaluated (the step that starts the next episode is not stored)
            return sum(e["counted"] for e in record["episodes"]) < spec["budget"] or bool(self.pending)

        def _on_rollout_start(self) -> None:  # right after each model fit
            while self.pending:
                n = self.pending.pop(0)
                t = time.perf_counter()
                returns, lengths = evaluate_policy(self.model, eval_env, n_eval_episodes=10, deterministic=True,
                                                   return_episode_rewards=True, warn=False)
                record["evaluations"].append({"after_episode": n, "env_steps": self.model.num_timesteps,
                                              "mean": float(np.mean(returns)), "std": float(np.std(returns)),
                                              "returns": [float(r) for r in returns], "eval_s": time.perf_counter() - t})
                print(f"{task} seed {seed} eval after episode {n}: {np.mean(returns):.1f} +- {np.std(returns):.1f}",
                      flush=True)
                save()

    model.learn(10**8, callback=Episodes())
    save()
    if os.environ.get("PETS_SAVE_DIR"):  # the trained agent, for later checks (e.g. benchmarks/pets_bf16_returns.py)
        model.save(Path(os.environ["PETS_SAVE_DIR"]) / f"{task}_seed{seed}.zip")


def report(command: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary: dict = {"benchmark": "pets_returns", "command": command,
                     "date": datetime.datetime.now().isoformat(timespec="seconds"), "tasks": {}}
    tasks = [t for t in TASKS if (RESULTS / "pets" / t).is_dir() and list((RESULTS / "pets" / t).glob("seed*.json"))]
    fig, axes = plt.subplots(1, max(len(tasks), 1), figsize=(5 * max(len(tasks), 1), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=False):
        spec = TASKS[task]
        runs = [json.loads(p.read_text()) for p in sorted((RESULTS / "pets" / task).glob("seed*.json"))]
        per_seed = {}
        for r in runs:
            evals = r["evaluations"]
            final = next((e for e in evals if e["after_episode"] == spec["budget"]), None)
            first = next((e["after_episode"] for e in evals if e["mean"] >= spec["threshold"]), None)
            per_seed[r["seed"]] = {
                "eval_after_budget": final["mean"] if final else None,
                "eval_after_budget_std": final["std"] if final else None,
                "meets_target": bool(final and final["mean"] >= spec["threshold"]),
                "first_evaluated_episode_at_threshold": first,
                "evaluations": {e["after_episode"]: round(e["mean"], 1) for e in evals},
                "training_episode_returns": [round(e["return"], 1) for e in r["episodes"]],
                "random_episodes": sum(not e["planned"] for e in r["episodes"]),
                "random_episodes_counted": spec.get("count_random", True),
                "env_steps": r["episodes"][-1]["env_steps"] if r["episodes"] else 0,
                "wall_s": r.get("wall_s"), "cpu_s": r.get("cpu_s"),
            }
            counted = [e for e in r["episodes"] if e.get("counted", True)]
            ax.plot([e["counted_episode"] for e in counted], [e["return"] for e in counted], color="tab:blue", alpha=0.35,
                    lw=1)
            ax.plot([e["after_episode"] for e in evals], [e["mean"] for e in evals], "o-", color="tab:green", alpha=0.8)
        ax.plot([], [], color="tab:blue", alpha=0.5, label="training episode return")
        ax.plot([], [], "o-", color="tab:green", label="deterministic eval (10 episodes)")
        ax.axhline(spec["threshold"], color="gray", ls="--", lw=1, label=f"target {spec['threshold']:g}")
        ax.axvline(spec["budget"], color="gray", ls=":", lw=1)
        ax.set_xlabel("training episode" + (" (random included)" if spec.get("count_random", True) else " (planned)"))
        ax.set_ylabel("return")
        ax.set_title(f"PETS {spec['env_id']} ({len(runs)} seeds)")
        ax.legend(fontsize=7)
        finals = [s["eval_after_budget"] for s in per_seed.values() if s["eval_after_budget"] is not None]
        summary["tasks"][task] = {
            "env": spec["env_id"], "target": f">= {spec['threshold']:g} within {spec['budget']} episodes",
            "seeds_run": len(runs), "seeds_meeting_target": sum(s["meets_target"] for s in per_seed.values()),
            "median_eval_after_budget": float(np.median(finals)) if finals else None,
            "per_seed": per_seed, "kwargs": runs[0]["kwargs"], "machine": runs[0]["machine"],
        }
    fig.tight_layout()
    fig.savefig(RESULTS / "pets_returns.png", dpi=100)
    (RESULTS / "pets_returns.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({t: {k: v for k, v in s.items() if k not in ("per_seed", "kwargs", "machine")}
                      for t, s in summary["tasks"].items()}, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=sorted(TASKS), default=None)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--override", default="{}", help="JSON dict of PETS hyperparameter overrides")
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--_run", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    command = "OMP_NUM_THREADS=1 python benchmarks/pets_returns.py " + " ".join(sys.argv[1:])
    if args.report:
        report(command)
        return
    if args.task is None:
        parser.error("--task is required (or --report)")
    folder = RESULTS / "pets" / args.task
    folder.mkdir(parents=True, exist_ok=True)
    if args._run is not None:
        run_one(args.task, args._run, folder / f"seed{args._run}.json", json.loads(args.override))
        return
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for seed in args.seeds:  # one heavy process at a time
        cmd = [sys.executable, __file__, "--task", args.task, "--override", args.override, "--_run", str(seed)]
        subprocess.run(cmd, env=env, check=False)


if __name__ == "__main__":
    main()
