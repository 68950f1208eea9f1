"""
MBPO on Pendulum-v1 with its velocity hidden: a history (window) dynamics model against a one-step model of the
frame-stacked observation, and against the fully observed task.

Arms (MBPO with its class defaults in every arm, evaluated deterministically on 10 episodes every 500 env steps, on
an eval env wrapped as the training env):

- ``full``: Pendulum-v1 as it is, observation ``(cos theta, sin theta, theta_dot)``: the reference;
- ``window``: ``HistoryObservation(MaskVelocityObservation(Pendulum-v1), history_length=H)``, the last ``H``
  observations ``(cos theta, sin theta)`` and the ``H - 1`` actions between them, and the history model
  ``model_kwargs=dict(history_length=H)``: the networks see the window, predict only the newest frame, and the
  imagined next window is the old one shifted, with the predicted frame and the action appended;
- ``stacked``: the same window, with MBPO's one-step model predicting the whole window as one observation
  (``history_length=1``), i.e. the frame-stacked baseline;
- ``masked``: ``MaskVelocityObservation(Pendulum-v1)`` alone (no history): what partial observability costs.

The agent (SAC) sees the same observation as its model in each arm. The report gives, per arm, the final return
(mean of the last two evaluations per seed) and its share of the way from the random policy's return to the ``full``
arm's median final return (the issue's goal: >= 90 % for the history model, ahead of ``stacked``).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/history_model_pendulum.py --seeds 0 1 2 --jobs 2
    python benchmarks/history_model_pendulum.py --report

Each (arm, seed) is one process writing ``results/history_model/<arm>_seed<k>.json``; ``--report`` writes
``results/history_model_pendulum.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from mbpo_benchmark import machine, run_jobs
from mbpo_defaults import random_return

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
ARMS = ("window", "stacked", "full", "masked")
ENV_ID = "Pendulum-v1"


def make_env(arm: str, history_length: int):
    import gymnasium as gym

    sys.path.insert(0, str(HERE.parent))
    from sb3_mbrl.common.envs import HistoryObservation, MaskVelocityObservation

    env = gym.make(ENV_ID)
    if arm == "full":
        return env
    env = MaskVelocityObservation(env)
    if arm == "masked":
        return env
    return HistoryObservation(env, history_length=history_length)


def run_one(arm: str, seed: int, steps: int, eval_every: int, history_length: int, out: Path) -> None:
    import torch as th
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_mbrl import MBPO

    th.set_num_threads(1)
    warnings.filterwarnings("ignore", message=r".*before learning_starts")  # the first evaluations come before it
    # MBPO detects the window (history_length=k); the stacked arm asks for the one-step model of the whole window
    model_kwargs = dict(history_length=history_length if arm == "window" else 1)
    model = MBPO("MlpPolicy", make_env(arm, history_length), seed=seed, model_kwargs=model_kwargs)
    eval_env = make_env(arm, history_length)
    eval_env.reset(seed=10_000 + seed)
    curve, cpu = [], []
    start, cpu_start = time.perf_counter(), time.process_time()
    while model.num_timesteps < steps:
        model.learn(eval_every, reset_num_timesteps=model.num_timesteps == 0)
        returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True, warn=False,
                                     return_episode_rewards=True)
        curve.append([model.num_timesteps, float(np.mean(returns)), float(np.std(returns))])
        cpu.append(time.process_time() - cpu_start)
        print(f"{arm} seed {seed} step {model.num_timesteps}: {curve[-1][1]:.1f} ({time.perf_counter() - start:.0f} s)",
              flush=True)
        out.write_text(json.dumps({
            "arm": arm, "seed": seed, "env": ENV_ID, "history_length": history_length,
            "observation_space": str(model.observation_space),
            "model_history_length": int(model.dynamics_model.history_length),
            "termination_source": model.termination_source,
            "curve": curve, "cpu_s": cpu, "cpu_s_per_env_step": cpu[-1] / model.num_timesteps,
            "machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
        }, indent=1))


def final_return(curve: list) -> float:
    return float(np.mean([c[1] for c in curve[-2:]]))


def report(command: str, history_length: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = RESULTS / "history_model"
    runs: dict[str, list[dict]] = {arm: [] for arm in ARMS}
    for path in sorted(folder.glob("*_seed*.json")):
        run = json.loads(path.read_text())
        runs[run["arm"]].append(run)
    runs = {arm: sorted(r, key=lambda x: x["seed"]) for arm, r in runs.items() if r}
    if "full" not in runs:
        raise SystemExit("no 'full' runs yet: the report needs the fully observed reference")
    random = random_return(ENV_ID)
    full = float(np.median([final_return(r["curve"]) for r in runs["full"]]))
    summary = {}
    for arm, arm_runs in runs.items():
        finals = [final_return(r["curve"]) for r in arm_runs]
        shares = [(f - random) / (full - random) for f in finals]
        summary[arm] = {
            "seeds": [r["seed"] for r in arm_runs],
            "steps": [r["curve"][-1][0] for r in arm_runs],
            "final_return_per_seed": [round(f, 1) for f in finals],
            "median_final_return": round(float(np.median(finals)), 1),
            "share_of_full_per_seed": [round(s, 3) for s in shares],
            "median_share_of_full": round(float(np.median(shares)), 3),
            "first_at_or_above_-200_per_seed": [next((c[0] for c in r["curve"] if c[1] >= -200), None) for r in arm_runs],
            "cpu_s_per_env_step": [round(r["cpu_s_per_env_step"], 3) for r in arm_runs],
        }
    out = {
        "benchmark": "MBPO (class defaults) on velocity-masked Pendulum-v1: history model vs frame-stacked one-step model",
        "command": command, "date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
        "history_length": history_length, "random_policy_return": round(random, 1),
        "full_median_final_return": round(full, 1),
        "share_of_full": "(final - random) / (full arm's median final - random); final: mean of the last two evaluations",
        "summary": summary,
        "curves": {arm: {str(r["seed"]): r["curve"] for r in arm_runs} for arm, arm_runs in runs.items()},
    }
    (RESULTS / "history_model_pendulum.json").write_text(json.dumps(out, indent=1))
    colors = {"full": "k", "window": "tab:red", "stacked": "tab:blue", "masked": "tab:grey"}
    labels = {"full": "fully observed", "window": f"velocity masked, window of {history_length}, history model",
              "stacked": f"velocity masked, window of {history_length}, one-step model of the stacked frames",
              "masked": "velocity masked, no history"}
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for arm, arm_runs in runs.items():
        n = min(len(r["curve"]) for r in arm_runs)
        x = [c[0] for c in arm_runs[0]["curve"][:n]]
        ys = np.array([[c[1] for c in r["curve"][:n]] for r in arm_runs])
        for y in ys:
            ax.plot(x, y, color=colors[arm], alpha=0.25, lw=0.8)
        ax.plot(x, np.median(ys, axis=0), color=colors[arm], lw=2.2, label=f"{labels[arm]} (median of {len(ys)})")
    ax.axhline(-200, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean deterministic return (10 episodes)")
    ax.set_title("MBPO (class defaults), Pendulum-v1 with the velocity hidden")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(RESULTS / "history_model_pendulum.png", dpi=110)
    print(json.dumps(summary, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=2500)
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--history-length", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--one", nargs=2, metavar=("ARM", "SEED"), help=argparse.SUPPRESS)  # a worker process
    args = parser.parse_args()
    command = " ".join(["python", *sys.argv])
    if args.report:
        report(command, args.history_length)
        return
    folder = RESULTS / "history_model"
    folder.mkdir(parents=True, exist_ok=True)
    if args.one:
        arm, seed = args.one[0], int(args.one[1])
        run_one(arm, seed, args.steps, args.eval_every, args.history_length, folder / f"{arm}_seed{seed}.json")
        return
    commands = []
    for seed in args.seeds:
        for arm in args.arms:
            path = folder / f"{arm}_seed{seed}.json"
            if path.exists() and json.loads(path.read_text())["curve"][-1][0] >= args.steps:
                continue  # done
            commands.append([sys.executable, __file__, "--one", arm, str(seed), "--steps", str(args.steps),
                             "--eval-every", str(args.eval_every), "--history-length", str(args.history_length)])
    run_jobs(commands, args.jobs)


if __name__ == "__main__":
    main()
