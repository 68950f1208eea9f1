"""
The embedded default of ``sb3-mbrl train`` (MBPO on Pendulum-v1, 4,000 env steps, ``sb3_mbrl/zoo_configs/mbpo.yml``)
against cheaper variants of it (issue 16: "in <= 45 s of CPU, with its final return unchanged").

Each run builds ``MBPO`` with the entry's settings (plus the variant's changes) and calls ``learn(4000)`` once, as the
zoo does. Every ``--eval-freq`` env steps (after ``learning_starts``) a callback runs ``--eval-episodes``
deterministic episodes on a separate Pendulum-v1 (seeded ``10_000 + seed``); the CPU seconds of ``learn()`` are
recorded without those evaluations (``time.process_time`` of the one-thread process), split into SAC updates, model
fits and imagined rollouts. Results: JSON + PNG (per-seed curves, CPU, the command and the machine).

Run::

    OMP_NUM_THREADS=1 python benchmarks/cli_default.py --seeds 0 1 2 3 4 --variants current g2_k5n5
    OMP_NUM_THREADS=1 python benchmarks/cli_default.py --seeds 0 --variants current --out /tmp/cli_smoke --steps 1000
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
import yaml
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from speed import Buckets, _original_imagine, _timed_imagine  # noqa: E402  (the CPU buckets of speed.py)

from sb3_mbrl import MBPO  # noqa: E402
from sb3_mbrl.common.callbacks import ImaginationCallback  # noqa: E402

ENTRY = HERE.parent / "sb3_mbrl" / "zoo_configs" / "mbpo.yml"

#: each variant: changes to the embedded entry's settings
VARIANTS: dict[str, dict[str, Any]] = {
    "current": {},
    "g2": dict(gradient_steps=2),
    "g2_k5n5": dict(gradient_steps=2, rollout_schedule=[1, 1, 5, 5], imagined_n_steps=5),
    "g1_k5n5": dict(gradient_steps=1, rollout_schedule=[1, 1, 5, 5], imagined_n_steps=5),
    # fewer updates that each do more: a larger step size or a larger batch (64x64 updates are per-op overhead)
    "g2_lr2.5e-3": dict(gradient_steps=2, learning_rate=2.5e-3),
    "g2_batch640": dict(gradient_steps=2, batch_size=640),
}


def entry_settings() -> tuple[int, dict[str, Any]]:
    """The embedded Pendulum-v1 entry: its ``n_timesteps`` and MBPO's keyword arguments (as the zoo parses them)."""
    entry = dict(yaml.safe_load(ENTRY.read_text())["Pendulum-v1"])
    steps = int(entry.pop("n_timesteps"))
    entry.pop("policy")
    entry["policy_kwargs"] = eval(entry["policy_kwargs"], {"dict": dict})  # the zoo stores "dict(net_arch=...)"
    return steps, entry


class TimedEvaluation(BaseCallback):
    """Deterministic evaluations every ``eval_freq`` steps after ``start``; their CPU seconds are kept apart."""

    def __init__(self, eval_freq: int, episodes: int, seed: int, start: int) -> None:
        super().__init__()
        self.eval_freq, self.episodes, self.seed, self.start = eval_freq, episodes, seed, start
        self.env = gym.make("Pendulum-v1")
        self.records: list[dict[str, float]] = []
        self.eval_cpu = 0.0

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.start and self.num_timesteps % self.eval_freq == 0:
            c0 = time.process_time()
            self.env.reset(seed=10_000 + self.seed)
            mean, std = evaluate_policy(self.model, self.env, n_eval_episodes=self.episodes, deterministic=True, warn=False)
            self.eval_cpu += time.process_time() - c0
            self.records.append(dict(timesteps=int(self.num_timesteps), mean_return=float(mean), std_return=float(std)))
        return True


def run(variant: str, seed: int, steps: int | None, eval_freq: int, episodes: int) -> dict[str, Any]:
    th.set_num_threads(1)
    entry_steps, settings = entry_settings()
    settings = {**settings, **VARIANTS[variant]}
    steps = steps or entry_steps
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=seed, device="cpu", **settings)
    buckets = Buckets(model)
    buckets.on = True
    evaluation = TimedEvaluation(eval_freq, episodes, seed, start=int(settings["learning_starts"]))
    ImaginationCallback.imagine = _timed_imagine  # type: ignore[method-assign]
    try:
        c0 = time.process_time()
        model.learn(steps, callback=evaluation)
        cpu = time.process_time() - c0 - evaluation.eval_cpu
    finally:
        ImaginationCallback.imagine = _original_imagine  # type: ignore[method-assign]
    means = [r["mean_return"] for r in evaluation.records]
    return dict(
        variant=variant,
        seed=seed,
        settings={k: repr(v) for k, v in settings.items()},
        steps=steps,
        cpu_s=cpu,
        cpu_parts={**buckets.cpu, "other": cpu - sum(buckets.cpu.values())},
        sac_updates=int(model._n_updates),
        curve=evaluation.records,
        final_return=means[-1] if means else None,
        last3_mean=float(np.mean(means[-3:])) if means else None,
    )


def machine() -> dict[str, Any]:
    return dict(
        platform=platform.platform(),
        processor=platform.processor(),
        cpus=os.cpu_count(),
        torch=th.__version__,
        threads=th.get_num_threads(),
        load_average=os.getloadavg(),
    )


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for variant in dict.fromkeys(r["variant"] for r in runs):
        rs = sorted((r for r in runs if r["variant"] == variant), key=lambda r: r["seed"])
        out[variant] = dict(
            seeds=[r["seed"] for r in rs],
            cpu_s=[round(r["cpu_s"], 1) for r in rs],
            median_cpu_s=float(np.median([r["cpu_s"] for r in rs])),
            final_return=[round(r["final_return"], 1) for r in rs],
            median_final_return=float(np.median([r["final_return"] for r in rs])),
            last3_mean=[round(r["last3_mean"], 1) for r in rs],
            median_last3_mean=float(np.median([r["last3_mean"] for r in rs])),
        )
    return out


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(r["variant"] for r in runs))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    colors = plt.get_cmap("tab10")
    for i, variant in enumerate(variants):
        rs = [r for r in runs if r["variant"] == variant]
        for j, r in enumerate(rs):
            x = [c["timesteps"] for c in r["curve"]]
            axes[0].plot(
                x, [c["mean_return"] for c in r["curve"]], color=colors(i), alpha=0.6, lw=1, label=variant if j == 0 else None
            )
        axes[1].scatter([r["cpu_s"] for r in rs], [r["final_return"] for r in rs], color=colors(i), label=variant)
    axes[0].set_xlabel("env steps")
    axes[0].set_ylabel("mean deterministic return")
    axes[0].set_title("Pendulum-v1, sb3-mbrl train's embedded MBPO entry and variants")
    axes[1].axvline(45, color="grey", ls="--", lw=0.8)
    axes[1].set_xlabel("CPU seconds of learn() (one thread, evaluations excluded)")
    axes[1].set_ylabel("final evaluation return")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", nargs="+", default=["current", "g2_k5n5"], choices=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=None, help="default: the entry's n_timesteps (4,000)")
    parser.add_argument("--eval-freq", type=int, default=250)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "cli_default")
    parser.add_argument("--append", action="store_true", help="add to the runs of an earlier --out JSON")
    args = parser.parse_args()
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    command = f"OMP_NUM_THREADS={threads} python benchmarks/cli_default.py " + " ".join(sys.argv[1:])
    path = args.out.with_suffix(".json")
    report: dict[str, Any] = dict(commands=[], runs=[])
    if args.append and path.is_file():
        report = json.loads(path.read_text())
    report["commands"].append(
        dict(
            command=command, date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), machine=machine()
        )
    )
    report["variants"] = {k: VARIANTS[k] for k in dict.fromkeys([*report.get("variants", {}), *args.variants])}
    path.parent.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:  # seeds outermost, variants alternating: the machine's load falls on all alike
        for variant in args.variants:
            result = run(variant, seed, args.steps, args.eval_freq, args.eval_episodes)
            result["command"] = command
            report["runs"] = [r for r in report["runs"] if (r["variant"], r["seed"]) != (variant, seed)] + [result]
            report["summary"] = summarise(report["runs"])
            path.write_text(json.dumps(report, indent=1))
            plot(report["runs"], args.out.with_suffix(".png"))
            print(
                f"{variant} seed {seed}: {result['cpu_s']:.1f} CPU-s "
                f"({ {k: round(v, 1) for k, v in result['cpu_parts'].items()} }), final {result['final_return']:.1f}, "
                f"last 3 {result['last3_mean']:.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
