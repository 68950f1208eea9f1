"""
Dreamer from state vectors against model-free baselines on the same budget (issue 18).

- Pendulum-v1: Dreamer against SB3 SAC with rl-zoo3's Pendulum-v1 setting (``learning_rate=1e-3``, otherwise SAC's
  defaults); target: Dreamer >= -250 by 20,000 env steps.
- CartPole-v1: Dreamer against SB3 DQN with rl-zoo3's ``dqn.yml`` CartPole-v1 setting; target: >= 475 within
  50,000 env steps.
- InvertedPendulum-v5: Dreamer against SB3 SAC with ``learning_rate=1e-3`` (rl-zoo3 has no entry for it); target:
  >= 950 (20,000 env steps here).

Every ``--eval-freq`` env steps, :class:`~stable_baselines3.common.callbacks.EvalCallback` runs 10 deterministic
episodes on a separate env (seeded ``seed + 100``); the CPU seconds of the process (``time.process_time``) are
recorded with each evaluation. One process, one torch thread; runs one after another. Results go to
``benchmarks/results/dreamer_states.json`` and ``.png`` with the command and the machine (the JSON is rewritten
after every run, so an interrupted benchmark keeps the finished runs; ``--append`` adds runs to an earlier JSON).

Run::

    OMP_NUM_THREADS=1 python benchmarks/dreamer_states.py                                 # everything, 3 seeds
    OMP_NUM_THREADS=1 python benchmarks/dreamer_states.py --envs Pendulum-v1 --seeds 0    # what this CPU allowed
    OMP_NUM_THREADS=1 python benchmarks/dreamer_states.py --envs Pendulum-v1 --seeds 0 --steps 2000 \\
        --eval-freq 1000 --out /tmp/dreamer_smoke                                          # smoke run
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN, SAC
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from sb3_mbrl import Dreamer  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"

#: per env: steps, target, Dreamer's settings, the baseline and its rl-zoo3 settings
TASKS: dict[str, dict[str, Any]] = {
    "Pendulum-v1": dict(
        steps=20_000,
        target=-250.0,
        # small updates, often: 8 x 16-step sequences every 4 env steps (a train ratio of 32 replayed steps per env step)
        dreamer=dict(gamma=0.99, learning_starts=1000, batch_size=8, sequence_length=16, train_freq=4),
        baseline=("sac", SAC, dict(learning_rate=1e-3)),  # rl_zoo3/hyperparams/sac.yml
    ),
    "InvertedPendulum-v5": dict(
        steps=20_000,
        target=950.0,
        dreamer=dict(gamma=0.99, learning_starts=1000, batch_size=8, sequence_length=16, train_freq=4),
        # rl-zoo3 has no MuJoCo InvertedPendulum entry for SAC: its defaults with lr 1e-3 (as mbpo_defaults.py)
        baseline=("sac", SAC, dict(learning_rate=1e-3)),
    ),
    "CartPole-v1": dict(
        steps=50_000,
        target=475.0,
        dreamer=dict(gamma=0.99, learning_starts=1000, batch_size=8, sequence_length=16, train_freq=4),
        baseline=(
            "dqn",
            DQN,
            dict(  # rl_zoo3/hyperparams/dqn.yml
                learning_rate=2.3e-3,
                batch_size=64,
                buffer_size=100_000,
                learning_starts=1000,
                gamma=0.99,
                target_update_interval=10,
                train_freq=256,
                gradient_steps=128,
                exploration_fraction=0.16,
                exploration_final_eps=0.04,
                policy_kwargs=dict(net_arch=[256, 256]),
            ),
        ),
    ),
}


class CpuClock(BaseCallback):
    """Records the process's CPU seconds at each evaluation of the EvalCallback it is attached to."""

    def __init__(self, start: float) -> None:
        super().__init__()
        self.start = start
        self.cpu_seconds: list[float] = []

    def _on_step(self) -> bool:
        self.cpu_seconds.append(time.process_time() - self.start)
        return True


def evaluation_callback(eval_env: Any, eval_freq: int, clock: CpuClock) -> EvalCallback:
    """10 deterministic episodes every ``eval_freq`` env steps, the CPU clock read after each evaluation."""
    return EvalCallback(
        eval_env,
        eval_freq=eval_freq,
        n_eval_episodes=10,
        deterministic=True,
        callback_after_eval=clock,
        verbose=0,
        log_path=tempfile.mkdtemp(),
    )


def run(
    env_id: str,
    algo: str,
    seed: int,
    steps: int,
    eval_freq: int,
    log_dir: Path | None = None,
    dreamer_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    task = TASKS[env_id]
    th.manual_seed(seed)
    if algo == "dreamer":
        settings = {**task["dreamer"], **(dreamer_kwargs or {})}
        model: Any = Dreamer("MlpPolicy", env_id, seed=seed, **settings)
    else:
        _, cls, settings = task["baseline"]
        model = cls("MlpPolicy", env_id, seed=seed, **settings)
    if log_dir is not None:  # the training losses as CSV (SB3's logger), for diagnosis
        model.set_logger(configure(str(log_dir / f"{env_id}_{algo}_seed{seed}"), ["csv"]))
    start_cpu, start_wall = time.process_time(), time.time()
    clock = CpuClock(start_cpu)
    eval_env = Monitor(gym.make(env_id))
    eval_env.reset(seed=seed + 100)
    evaluation = evaluation_callback(eval_env, eval_freq, clock)
    model.learn(steps, callback=evaluation)
    returns = [list(map(float, r)) for r in evaluation.evaluations_results]
    means = [float(np.mean(r)) for r in returns]
    first_hit = next(
        (int(t) for t, m in zip(evaluation.evaluations_timesteps, means, strict=True) if m >= task["target"]), None
    )
    return dict(
        env_id=env_id,
        algo=algo,
        seed=seed,
        settings={k: repr(v) for k, v in settings.items()},
        timesteps=[int(t) for t in evaluation.evaluations_timesteps],
        eval_returns=returns,
        eval_means=means,
        cpu_seconds=clock.cpu_seconds,
        total_cpu_seconds=time.process_time() - start_cpu,
        wall_seconds=time.time() - start_wall,
        final_mean=means[-1] if means else None,
        target=task["target"],
        first_step_at_target=first_hit,
    )


def machine() -> dict[str, Any]:
    return dict(
        platform=platform.platform(),
        processor=platform.processor(),
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        torch=th.__version__,
        torch_threads=th.get_num_threads(),
        load_average_at_start=os.getloadavg(),
    )


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env_id"] for r in results})
    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4), squeeze=False)
    for ax, env_id in zip(axes[0], envs, strict=True):
        for r in (r for r in results if r["env_id"] == env_id):
            label = r.get("label", f"{r['algo']} seed {r['seed']}")  # merged ablations name their variant
            ax.plot(r["timesteps"], r["eval_means"], marker="o", label=label)
        ax.axhline(TASKS[env_id]["target"], color="grey", linestyle="--", label="target")
        ax.set(title=env_id, xlabel="env steps", ylabel="mean return, 10 deterministic episodes")
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=["dreamer", "baseline"], choices=["dreamer", "baseline"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=None, help="env steps per run (default: the task's budget)")
    parser.add_argument("--eval-freq", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=RESULTS / "dreamer_states")
    parser.add_argument(
        "--append", action="store_true", help="add the runs to those of an earlier --out JSON (same env, algo, seed: replaced)"
    )
    parser.add_argument(
        "--dreamer-kwargs", type=json.loads, default={}, help="JSON: Dreamer arguments replacing the task's (an ablation)"
    )
    parser.add_argument(
        "--log-dir", type=Path, default=None, help="write each run's training losses (SB3's CSV logger) under this folder"
    )
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python " + " ".join(sys.argv)
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    report: dict[str, Any] = dict(commands=[], runs=[])
    if args.append and args.out.with_suffix(".json").is_file():
        report = json.loads(args.out.with_suffix(".json").read_text())
        if "command" in report:  # a report of a single command
            report["commands"] = [dict(command=report.pop("command"), date=report.pop("date"), machine=report.pop("machine"))]
    report["commands"].append(dict(command=command, date=date, machine=machine()))
    for env_id in args.envs:
        for algo in args.algos:
            name = "dreamer" if algo == "dreamer" else TASKS[env_id]["baseline"][0]
            for seed in args.seeds:
                result = run(
                    env_id, name, seed, args.steps or TASKS[env_id]["steps"], args.eval_freq, args.log_dir, args.dreamer_kwargs
                )
                result["command"] = command
                result["machine"] = machine()
                report["runs"] = [r for r in report["runs"] if (r["env_id"], r["algo"], r["seed"]) != (env_id, name, seed)] + [
                    result
                ]
                print(
                    f"{env_id} {name} seed {seed}: final {result['final_mean']}, first at target "
                    f"{result['first_step_at_target']}, {result['total_cpu_seconds']:.0f} CPU-s",
                    flush=True,
                )
                args.out.with_suffix(".json").write_text(json.dumps(report, indent=1))
                plot(report["runs"], args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
