"""
SVG (backprop through the learned model, ``sb3_mbrl.SVG``) against MBPO, both at their class defaults.

The issue's target (issue 19, part 5): reach MBPO's thresholds (Pendulum-v1: -200, InvertedPendulum-v5: 950) in no
more env steps than MBPO, with at most 1/4 of MBPO's gradient updates and at most 1/2 of its CPU time. Each run is
``Algo("MlpPolicy", env_id, seed=k)`` with nothing else, evaluated deterministically on 10 episodes every 500 env
steps (as ``benchmarks/mbpo_defaults.py``, whose MBPO runs at the same seeds and defaults are its ``0.1.0`` results).

Per seed the report gives the first evaluation at or above the threshold, whether every later evaluation stayed
there, the gradient updates (``_n_updates``: one critic and one actor update each) and the process CPU seconds,
at that first step and at the end of the budget.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/svg_vs_mbpo.py --algos svg mbpo --seeds 0 1 2 --tag v1
    python benchmarks/svg_vs_mbpo.py --report --tag v1
    # SVG only, against MBPO's committed runs of benchmarks/mbpo_defaults.py (same seeds, same class defaults)
    OMP_NUM_THREADS=1 python benchmarks/svg_vs_mbpo.py --algos svg --seeds 0 1 2 --tag v1
    python benchmarks/svg_vs_mbpo.py --report --tag v1 --mbpo-from results/mbpo_defaults/0.1.0
    # a pilot of other settings on one seed
    OMP_NUM_THREADS=1 python benchmarks/svg_vs_mbpo.py --algos svg --seeds 0 --envs Pendulum-v1 \
        --override '{"horizon": 5}' --tag h5

Each (task, algorithm, seed) is one process (run one after another, ``--jobs 1`` by default) writing
``results/svg_vs_mbpo/<tag>/<env>/<algo>_seed<k>.json``; ``--report`` writes ``results/svg_vs_mbpo_<tag>.json`` and
``.png``.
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
from mbpo_benchmark import first_at, machine, run_jobs  # the results format of the MBPO benchmarks

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

# env steps per task and the threshold
TASKS: dict[str, int] = {"Pendulum-v1": 2500, "InvertedPendulum-v5": 3000}
THRESHOLDS: dict[str, float] = {"Pendulum-v1": -200.0, "InvertedPendulum-v5": 950.0}
ALGOS = ("svg", "mbpo")
# the bounds, SVG over MBPO
MAX_UPDATES_RATIO = 0.25
MAX_CPU_RATIO = 0.5


def run_one(env_id: str, algo: str, seed: int, eval_every: int, out: Path, overrides: dict, steps: int) -> None:
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.evaluation import evaluate_policy

    from sb3_mbrl import MBPO, SVG

    th.set_num_threads(1)
    warnings.filterwarnings("ignore", message=r".*before learning_starts")  # the first evaluations come before it
    cls = SVG if algo == "svg" else MBPO
    model = cls("MlpPolicy", env_id, seed=seed, **overrides)
    settings = {"learning_starts": model.learning_starts, "gradient_steps": model.gradient_steps,
                "real_ratio": model.real_ratio, "rollouts_per_step": model.rollouts_per_step,
                "model_kwargs": model.model_kwargs, "model_fit_kwargs": model.model_fit_kwargs,
                "overrides": overrides}
    if algo == "svg":
        settings.update(horizon=model.horizon, max_grad_norm=model.max_grad_norm)
    eval_env = gym.make(env_id)
    eval_env.reset(seed=10_000 + seed)
    curve, cpu, updates = [], [], []
    start, cpu_start = time.perf_counter(), time.process_time()
    while model.num_timesteps < steps:
        model.learn(eval_every, reset_num_timesteps=model.num_timesteps == 0)
        updates.append(int(model._n_updates))
        returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True, warn=False,
                                     return_episode_rewards=True)
        cpu.append(time.process_time() - cpu_start)  # evaluations included, as benchmarks/mbpo_defaults.py counts
        curve.append([model.num_timesteps, float(np.mean(returns)), float(np.std(returns))])
        print(f"{env_id} {algo} seed {seed} step {model.num_timesteps}: {curve[-1][1]:.1f} updates {updates[-1]} "
              f"cpu {cpu[-1]:.0f} s ({time.perf_counter() - start:.0f} s wall)", flush=True)
        out.write_text(json.dumps({
            "env": env_id, "algo": algo, "seed": seed, "settings": {k: str(v) for k, v in settings.items()},
            "curve": curve, "cpu_s": cpu, "n_updates": updates, "cpu_s_per_env_step": cpu[-1] / model.num_timesteps,
            "machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
        }, indent=1))


def _updates(run: dict) -> list[int]:
    """Gradient updates at each evaluation (MBPO runs of mbpo_defaults.py did not record them: from its settings,
    ``gradient_steps`` per env step after ``learning_starts``, as SB3's off-policy loop trains)."""
    if "n_updates" in run:
        return run["n_updates"]
    settings = run.get("settings", {})
    per_step = int(settings.get("gradient_steps", 10))
    starts = int(settings.get("learning_starts", 1000))
    return [per_step * max(step - starts, 0) for step, _, _ in run["curve"]]


def summarize(run: dict, threshold: float) -> dict:
    curve = run["curve"]
    first = first_at(curve, threshold)
    updates = _updates(run)
    entry: dict = {"first_at_threshold": first, "final": curve[-1][1], "steps": curve[-1][0],
                   "updates_end": updates[-1], "cpu_s_end": run["cpu_s"][-1]}
    if first is not None:
        i = [c[0] for c in curve].index(first)
        entry["stayed"] = bool(all(m >= threshold for _, m, _ in curve[i:]))
        entry["min_after_first"] = min(m for _, m, _ in curve[i:])
        entry["updates_at_first"] = updates[i]
        entry["cpu_s_at_first"] = run["cpu_s"][i]
    return entry


def report(tag: str, command: str, mbpo_from: str | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = RESULTS / "svg_vs_mbpo" / tag
    envs = [e for e in TASKS if (folder / e).is_dir()]
    summary: dict = {"benchmark": "svg_vs_mbpo_class_defaults", "tag": tag, "command": command,
                     "mbpo_from": mbpo_from, "thresholds": THRESHOLDS,
                     "bounds": {"updates_ratio": MAX_UPDATES_RATIO, "cpu_ratio": MAX_CPU_RATIO},
                     "date": datetime.datetime.now().isoformat(timespec="seconds"), "tasks": {}}
    fig, axes = plt.subplots(1, max(len(envs), 1), figsize=(5.5 * max(len(envs), 1), 4.2), squeeze=False)
    for ax, env_id in zip(axes.flat, envs, strict=False):
        runs = {a: sorted((json.loads(p.read_text()) for p in (folder / env_id).glob(f"{a}_seed*.json")),
                          key=lambda r: r["seed"]) for a in ALGOS}
        if mbpo_from is not None:  # MBPO's runs from another benchmark's results (same seeds and class defaults)
            base = (HERE / mbpo_from / env_id) if not Path(mbpo_from).is_absolute() else Path(mbpo_from) / env_id
            runs["mbpo"] = sorted((json.loads(p.read_text()) for p in base.glob("mbpo_seed*.json")),
                                  key=lambda r: r["seed"])
        seeds = sorted({r["seed"] for r in runs["svg"]}) if runs["svg"] else sorted({r["seed"] for r in runs["mbpo"]})
        runs = {a: [r for r in rs if r["seed"] in seeds] for a, rs in runs.items()}
        threshold = THRESHOLDS[env_id]
        entry: dict = {"threshold": threshold, "seeds": seeds, "algos": {}}
        for algo, color in (("svg", "tab:green"), ("mbpo", "tab:blue")):
            if not runs[algo]:
                continue
            per_seed = {r["seed"]: summarize(r, threshold) for r in runs[algo]}
            for r in runs[algo]:
                c = np.array(r["curve"])
                ax.plot(c[:, 0], c[:, 1], color=color, alpha=0.4, lw=1,
                        label=f"{algo.upper()}" if r is runs[algo][0] else None)
            entry["algos"][algo] = {"per_seed": per_seed, "settings": runs[algo][0]["settings"],
                                    "machine": runs[algo][0]["machine"], "date": runs[algo][0].get("date")}
        if "svg" in entry["algos"] and "mbpo" in entry["algos"]:
            verdict = {}
            for seed in seeds:
                s, m = entry["algos"]["svg"]["per_seed"].get(seed), entry["algos"]["mbpo"]["per_seed"].get(seed)
                if s is None or m is None or m["first_at_threshold"] is None:
                    continue
                reached = s["first_at_threshold"] is not None and s["first_at_threshold"] <= m["first_at_threshold"]
                v: dict = {"steps_ok": bool(reached)}
                if s["first_at_threshold"] is not None:
                    v["updates_ratio"] = s["updates_at_first"] / max(m["updates_at_first"], 1)
                    v["cpu_ratio"] = s["cpu_s_at_first"] / max(m["cpu_s_at_first"], 1e-9)
                    v["updates_ok"] = v["updates_ratio"] <= MAX_UPDATES_RATIO
                    v["cpu_ok"] = v["cpu_ratio"] <= MAX_CPU_RATIO
                v["target_met"] = bool(reached and v.get("updates_ok") and v.get("cpu_ok"))
                verdict[seed] = v
            entry["svg_vs_mbpo"] = verdict
            entry["seeds_target_met"] = sum(v["target_met"] for v in verdict.values())
        ax.axhline(threshold, color="gray", ls="--", lw=1)
        ax.set_title(env_id, fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylabel("mean eval return (10 episodes, deterministic)")
        ax.legend(fontsize=8)
        summary["tasks"][env_id] = entry
    overrides = {e["algos"]["svg"]["settings"].get("overrides", "{}") for e in summary["tasks"].values()
                 if "svg" in e["algos"]}
    label = "class defaults" if overrides <= {"{}"} else "SVG with " + ", ".join(sorted(overrides))
    fig.suptitle(f"SVG vs MBPO ({label}) [{tag}]", fontsize=10)
    fig.tight_layout()
    fig.savefig(RESULTS / f"svg_vs_mbpo_{tag}.png", dpi=90)
    (RESULTS / f"svg_vs_mbpo_{tag}.json").write_text(json.dumps(summary, indent=1))
    for env_id, e in summary["tasks"].items():
        for algo, a in e["algos"].items():
            for seed, s in a["per_seed"].items():
                print(env_id, algo, seed, {k: (round(v, 1) if isinstance(v, float) else v) for k, v in s.items()})
        print(env_id, "verdict", e.get("svg_vs_mbpo"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--override", default="{}", help="JSON dict of keyword overrides of SVG (a pilot)")
    parser.add_argument("--mbpo-override", default="{}",
                        help="JSON dict of keyword overrides of MBPO (a reference, e.g. SVG's updates per step)")
    parser.add_argument("--tag", default="defaults")
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--mbpo-from", default=None,
                        help="with --report: MBPO's runs from this results folder (e.g. results/mbpo_defaults/0.1.0)")
    parser.add_argument("--_run", nargs=3, metavar=("ENV", "ALGO", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    command = "OMP_NUM_THREADS=1 python benchmarks/svg_vs_mbpo.py " + " ".join(sys.argv[1:])
    if args.report:
        report(args.tag, command, args.mbpo_from)
        return
    if args._run:
        env_id, algo, seed = args._run[0], args._run[1], int(args._run[2])
        folder = RESULTS / "svg_vs_mbpo" / args.tag / env_id
        folder.mkdir(parents=True, exist_ok=True)
        overrides = json.loads(args.override if algo == "svg" else args.mbpo_override)
        run_one(env_id, algo, seed, args.eval_every, folder / f"{algo}_seed{seed}.json", overrides, TASKS[env_id])
        return
    jobs = [(e, a, s) for s in args.seeds for e in args.envs for a in args.algos]
    run_jobs([[sys.executable, __file__, "--eval-every", str(args.eval_every), "--override", args.override,
               "--mbpo-override", args.mbpo_override, "--tag", args.tag, "--_run", env_id, algo, str(seed)]
              for env_id, algo, seed in jobs], args.jobs)


if __name__ == "__main__":
    main()
