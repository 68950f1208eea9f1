"""
MBPO vs SB3 SAC, side by side: deterministic evaluation of 10 episodes every 500 env steps, several seeds.

Each (algorithm, seed) run is a separate process (``--jobs`` in parallel) writing
``benchmarks/results/mbpo/<env>/<algo>_seed<k>.json``; ``--report`` aggregates them into
``benchmarks/results/mbpo_<env>.json`` and ``.png`` with per-seed and median curves and the milestones the issue
asks for (first step at or above a threshold, whether every later evaluation stays above a floor).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/mbpo_benchmark.py --env InvertedPendulum-v5 --steps 10000 --seeds 0 1 2 --jobs 2
    python benchmarks/mbpo_benchmark.py --env InvertedPendulum-v5 --report --threshold 950 --floor 900

SAC uses the rl-zoo3 hyperparameters of the task where the zoo has them (SB3 defaults otherwise); MBPO uses the
settings in ``CONFIGS`` (the MBPO paper's for the task, scaled where noted).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"

# MBPO settings per task (paper: https://github.com/jannerm/mbpo/tree/master/examples/config), with the paper's model:
# Gaussian NLL heads fitted with early stopping from the first epoch (MBPO's class defaults since 0.1.0 differ:
# deterministic members, fits of at least 500 steps; the tagged ablations override these two keys)
PAPER_MODEL = dict(model_kwargs=dict(probabilistic=True), model_fit_kwargs=dict(min_steps=0))
CONFIGS: dict[str, dict] = {
    "InvertedPendulum-v5": dict(
        learning_starts=250, epoch_length=250, model_train_freq=250, rollout_schedule=(1, 15, 1, 1),
        rollouts_per_step=400, gradient_steps=10, real_ratio=0.05, **PAPER_MODEL,
    ),
    # Pendulum (not in the paper): InvertedPendulum's schedule, 20 updates per step, small nets, gamma 0.98 (a sweep of
    # seed 0-2 runs to 2,000 steps is in benchmarks/README.md)
    "Pendulum-v1": dict(
        learning_starts=250, epoch_length=250, model_train_freq=250, rollout_schedule=(1, 1, 1, 1),
        rollouts_per_step=400, gradient_steps=20, real_ratio=0.05, learning_rate=1e-3, gamma=0.98,
        policy_kwargs=dict(net_arch=[64, 64]), **PAPER_MODEL,
    ),
    "Hopper-v5": dict(
        learning_starts=5000, epoch_length=1000, model_train_freq=250, rollout_schedule=(20, 100, 1, 15),
        rollouts_per_step=400, gradient_steps=20, real_ratio=0.05, **PAPER_MODEL,
    ),
}
SAC_CONFIGS: dict[str, dict] = {
    "InvertedPendulum-v5": {},  # SB3 defaults
    "Pendulum-v1": dict(learning_rate=1e-3),  # rl-zoo3 sac.yml
    "Hopper-v5": dict(learning_starts=10_000),  # rl-zoo3 sac.yml (mujoco defaults)
}


def machine() -> dict:
    import torch as th

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": th.__version__, "threads": th.get_num_threads()}


def run_one(
    env_id: str, algo: str, seed: int, steps: int, eval_every: int, out: Path, overrides: dict, diagnostics: bool = False,
    class_defaults: bool = False, checkpoint_dir: Path | None = None, checkpoint_every: int = 0,
) -> None:
    """
    One (algorithm, seed) run, evaluated every ``eval_every`` steps, its curve rewritten to ``out`` after each.

    With ``checkpoint_dir`` the agent and its replay buffer are saved there every ``checkpoint_every`` steps, and a
    run that finds a checkpoint resumes from it (its curve is cut back to the checkpoint's step): a run longer than a
    session goes on in the next one. A resumed run is not bit-identical to an uninterrupted one (the env's episode
    in progress and the evaluation env's episode seeds restart).
    """
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.logger import configure

    from sb3_mbrl import MBPO, DiagnosticsCallback

    th.set_num_threads(1)
    algo_class = MBPO if algo == "mbpo" else SAC
    configs = {} if class_defaults else (CONFIGS if algo == "mbpo" else SAC_CONFIGS)
    kwargs = {**configs.get(env_id, {}), **overrides}
    policy = kwargs.pop("policy", "MlpPolicy")
    ckpt = checkpoint_dir / f"{out.parent.name}_{out.stem}" if checkpoint_dir is not None else None
    curve, wall, cpu, episodes = [], [], [], []
    wall_offset = cpu_offset = 0.0
    if ckpt is not None and (ckpt / "agent.zip").is_file():  # resume: the agent, its buffer and the curve so far
        model = algo_class.load(ckpt / "agent.zip", env=gym.make(env_id))
        model.set_random_seed(seed * 1_000_003 + model.num_timesteps)  # reproducible, not a replay of the first steps
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        previous = json.loads(out.read_text())
        keep = [i for i, c in enumerate(previous["curve"]) if c[0] <= model.num_timesteps]
        curve = [previous["curve"][i] for i in keep]
        wall, cpu = [previous["wall_s"][i] for i in keep], [previous["cpu_s"][i] for i in keep]
        wall_offset, cpu_offset = (wall[-1], cpu[-1]) if keep else (0.0, 0.0)
        if diagnostics and (out.with_suffix("") / "evaluations.npz").is_file():
            npz = np.load(out.with_suffix("") / "evaluations.npz")
            episodes = [(r, n) for t, r, n in zip(npz["timesteps"], npz["results"], npz["ep_lengths"], strict=True)
                        if t <= model.num_timesteps]
        if diagnostics and (out.with_suffix("") / "progress.csv").is_file():  # SB3's CSV logger truncates its file
            parts = sorted(out.with_suffix("").glob("progress_part*.csv"))
            (out.with_suffix("") / "progress.csv").rename(out.with_suffix("") / f"progress_part{len(parts)}.csv")
        print(f"{algo} seed {seed}: resumed at step {model.num_timesteps} from {ckpt}", flush=True)
    else:
        model = algo_class(policy, env_id, seed=seed, **kwargs)
    callback = None
    if diagnostics:  # the SB3 logger's rows (diagnostics/*, model/*, train/*) in <run>/progress.csv
        model.set_logger(configure(str(out.with_suffix("")), ["csv"]))
        callback = DiagnosticsCallback(diagnostics_freq=eval_every, seed=seed)
    eval_env = gym.make(env_id)
    eval_env.reset(seed=10_000 + seed + len(curve))
    start, cpu_start = time.perf_counter() - wall_offset, time.process_time() - cpu_offset
    while model.num_timesteps < steps:
        model.learn(eval_every, reset_num_timesteps=model.num_timesteps == 0 and not curve, callback=callback)
        returns, lengths = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True, warn=False,
                                           return_episode_rewards=True)
        mean, std = float(np.mean(returns)), float(np.std(returns))
        curve.append([model.num_timesteps, mean, std])
        if diagnostics:  # rl-zoo3's evaluations.npz next to progress.csv: `sb3-mbrl plot diagnose <run>` draws both
            episodes.append((returns, lengths))
            np.savez(out.with_suffix("") / "evaluations.npz", timesteps=np.array([c[0] for c in curve]),
                     results=np.array([r for r, _ in episodes]), ep_lengths=np.array([n for _, n in episodes]))
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cpu_start)
        print(f"{algo} seed {seed} step {model.num_timesteps}: {mean:.1f} ({wall[-1]:.0f} s)", flush=True)
        out.write_text(json.dumps({
            "env": env_id, "algo": algo, "seed": seed, "policy": str(policy), "kwargs": {k: str(v) for k, v in kwargs.items()},
            "curve": curve, "wall_s": wall, "cpu_s": cpu, "s_per_env_step": wall[-1] / model.num_timesteps,
            "cpu_s_per_env_step": cpu[-1] / model.num_timesteps,
            "machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "class_defaults": class_defaults, "resumed_from_checkpoints": ckpt is not None,
        }, indent=1))
        if ckpt is not None and checkpoint_every > 0 and model.num_timesteps % checkpoint_every == 0:
            ckpt.mkdir(parents=True, exist_ok=True)
            model.save(ckpt / "agent.zip")
            model.save_replay_buffer(ckpt / "replay_buffer.pkl")


def merge_progress_parts(run_dir: Path) -> None:
    """A resumed run's ``progress_part<k>.csv`` files and its current ``progress.csv``, as one ``progress.csv``."""
    import pandas as pd

    parts = sorted(run_dir.glob("progress_part*.csv"), key=lambda f: int(f.stem.removeprefix("progress_part")))
    if not parts or not (run_dir / "progress.csv").is_file():
        return
    frames = [pd.read_csv(f) for f in [*parts, run_dir / "progress.csv"]]

    def row_step(frame: pd.DataFrame) -> pd.Series:  # the diagnostics' rows carry their own step column
        steps = [frame[c] for c in ("time/total_timesteps", "diagnostics/timesteps") if c in frame]
        return pd.concat(steps, axis=1).max(axis=1) if steps else pd.Series(0, index=frame.index)

    # each part is cut where the next one resumed (the rows logged after the last checkpoint were logged again)
    kept = [f[row_step(f) < row_step(nxt).min()] for f, nxt in zip(frames[:-1], frames[1:], strict=True)]
    merged = pd.concat([*kept, frames[-1]], ignore_index=True)
    (run_dir / "merged").mkdir(exist_ok=True)  # the plot's input; the run's own files stay as written
    merged.to_csv(run_dir / "merged" / "progress.csv", index=False)
    if (run_dir / "evaluations.npz").is_file():
        shutil.copyfile(run_dir / "evaluations.npz", run_dir / "merged" / "evaluations.npz")


def first_at(curve: list, threshold: float) -> int | None:
    for step, mean, _ in curve:
        if mean >= threshold:
            return int(step)
    return None


def variant_name(env_id: str, tag: str) -> str:
    """``<env>`` or, for a tagged variant, ``<env>-<tag>`` (its results folder and summary file name)."""
    return env_id + (f"-{tag}" if tag else "")


def report(env_id: str, threshold: float | None, floor: float | None, command: str, tag: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = RESULTS / "mbpo" / variant_name(env_id, tag)
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]
    summary: dict = {"benchmark": "mbpo_vs_sac", "env": env_id, "command": command, "threshold": threshold,
                     "floor": floor, "date": datetime.datetime.now().isoformat(timespec="seconds"), "algos": {}}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = {"mbpo": "tab:blue", "sac": "tab:orange"}
    for algo in ("mbpo", "sac"):
        algo_runs = [r for r in runs if r["algo"] == algo]
        if not algo_runs:
            continue
        per_seed = {}
        for r in algo_runs:
            curve = r["curve"]
            entry = {"final": curve[-1][1], "steps": curve[-1][0], "s_per_env_step": r["s_per_env_step"]}
            if threshold is not None:
                first = first_at(curve, threshold)
                entry["first_at_threshold"] = first
                if floor is not None and first is not None:
                    entry["stays_above_floor_after_first"] = all(m >= floor for s, m, _ in curve if s >= first)
            per_seed[r["seed"]] = entry
            steps, means = np.array(curve)[:, 0], np.array(curve)[:, 1]
            ax.plot(steps, means, color=colors[algo], alpha=0.3, lw=1)
        n = min(len(r["curve"]) for r in algo_runs)
        grid = np.array(algo_runs[0]["curve"])[:n, 0]
        median = np.median(np.array([np.array(r["curve"])[:n, 1] for r in algo_runs]), axis=0)
        ax.plot(grid, median, color=colors[algo], lw=2.5, label=f"{algo.upper()} median of {len(algo_runs)} seeds")
        firsts = [e.get("first_at_threshold") for e in per_seed.values()]
        summary["algos"][algo] = {
            "per_seed": per_seed,
            "median_curve": [[int(s), float(m)] for s, m in zip(grid, median, strict=True)],
            "median_first_at_threshold": float(np.median([f if f is not None else np.inf for f in firsts]))
            if threshold is not None else None,
            "kwargs": algo_runs[0]["kwargs"],
            "median_s_per_env_step": float(np.median([r["s_per_env_step"] for r in algo_runs])),
        }
        summary["machine"] = algo_runs[0]["machine"]
    if threshold is not None:
        ax.axhline(threshold, color="gray", ls="--", lw=1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean deterministic return (10 episodes)")
    ax.set_title(f"{env_id}: MBPO vs SAC")
    ax.legend()
    fig.tight_layout()
    name = variant_name(env_id, tag)
    fig.savefig(RESULTS / f"mbpo_{name}.png", dpi=100)
    (RESULTS / f"mbpo_{name}.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({a: {k: v for k, v in s.items() if k != "median_curve"} for a, s in summary["algos"].items()},
                     indent=1))
    diagnose_runs(folder, runs)


def diagnose_runs(folder: Path, runs: list[dict]) -> None:
    """``sb3-mbrl plot diagnose`` of every run logged with --diagnostics: ``<algo>_seed<k>/diagnostics.png``."""
    from sb3_mbrl.plots import plot_run_diagnostics

    for r in runs:
        run_dir = folder / f"{r['algo']}_seed{r['seed']}"
        if not (run_dir / "progress.csv").is_file():
            continue
        merge_progress_parts(run_dir)
        source = run_dir / "merged" if (run_dir / "merged" / "progress.csv").is_file() else run_dir
        if not (run_dir / "evaluations.npz").is_file():
            # runs from before the npz was written: the JSON's evaluation means, one value per evaluation
            curve = np.array(r["curve"])
            np.savez(run_dir / "evaluations.npz", timesteps=curve[:, 0].astype(np.int64), results=curve[:, 1:2],
                     ep_lengths=np.zeros((len(curve), 1), dtype=np.int64))
        plot_run_diagnostics(str(source), str(run_dir / "diagnostics.png"))



def run_jobs(commands: list[list[str]], jobs: int) -> None:
    """Run the commands as subprocesses with one torch thread each, at most ``jobs`` at a time; wait for all."""
    running: list[subprocess.Popen] = []
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for cmd in commands:
        while len(running) >= jobs:
            running = [p for p in running if p.poll() is None]
            time.sleep(1)
        running.append(subprocess.Popen(cmd, env=env))
    for p in running:
        p.wait()

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--algos", nargs="+", default=["mbpo", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--override", default="{}", help="JSON dict of hyperparameter overrides (both algos)")
    parser.add_argument("--tag", default="", help="variant name: results go to results/mbpo/<env>-<tag>/")
    parser.add_argument("--diagnostics", action="store_true",
                        help="log DiagnosticsCallback every --eval-every steps to <results>/<algo>_seed<k>/progress.csv")
    parser.add_argument("--class-defaults", action="store_true",
                        help="the algorithms' class defaults (plus --override) instead of CONFIGS / SAC_CONFIGS")
    parser.add_argument("--checkpoint-dir", default=None,
                        help="save agent + replay buffer here every --checkpoint-every steps; resume from it if found")
    parser.add_argument("--checkpoint-every", type=int, default=2500)
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--threshold", type=float, default=None)
    parser.add_argument("--floor", type=float, default=None)
    parser.add_argument("--_run", nargs=2, metavar=("ALGO", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    command = "OMP_NUM_THREADS=1 python benchmarks/mbpo_benchmark.py " + " ".join(sys.argv[1:])
    if args.report:
        report(args.env, args.threshold, args.floor, command, args.tag)
        return
    folder = RESULTS / "mbpo" / variant_name(args.env, args.tag)
    folder.mkdir(parents=True, exist_ok=True)
    if args._run:
        algo, seed = args._run[0], int(args._run[1])
        run_one(args.env, algo, seed, args.steps, args.eval_every, folder / f"{algo}_seed{seed}.json",
                json.loads(args.override), args.diagnostics, args.class_defaults,
                Path(args.checkpoint_dir) if args.checkpoint_dir else None, args.checkpoint_every)
        return
    commands = []
    for algo, seed in ((a, s) for a in args.algos for s in args.seeds):
        cmd = [sys.executable, __file__, "--env", args.env, "--steps", str(args.steps), "--eval-every",
               str(args.eval_every), "--override", args.override, "--tag", args.tag, "--_run", algo, str(seed)]
        if args.diagnostics:
            cmd.append("--diagnostics")
        if args.class_defaults:
            cmd.append("--class-defaults")
        if args.checkpoint_dir:
            cmd += ["--checkpoint-dir", args.checkpoint_dir, "--checkpoint-every", str(args.checkpoint_every)]
        commands.append(cmd)
    run_jobs(commands, args.jobs)


if __name__ == "__main__":
    main()
