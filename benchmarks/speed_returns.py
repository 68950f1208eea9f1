"""
Do the speed options change what MBPO learns? MBPO at its class defaults on Pendulum-v1, seeded, learning curves and
CPU seconds side by side:

- ``sb3``: SAC's own ``MlpPolicy`` (stable_baselines3.sac.policies.MlpPolicy, the class default before
  :class:`~sb3_mbrl.common.sac_speed.FastSACPolicy`);
- ``fast``: ``"MlpPolicy"``, now :class:`~sb3_mbrl.common.sac_speed.FastSACPolicy` (must equal ``sb3`` bit for bit,
  same seed);
- ``fast_bf16``: ``fast`` with the dynamics model under bfloat16 autocast
  (``model_kwargs=dict(autocast_dtype=torch.bfloat16)``, fit and rollouts).

Deterministic evaluation of ``--eval-episodes`` episodes every ``--eval-freq`` steps (seeded eval env); CPU time of
``learn()`` only, one torch thread. Usage::

    OMP_NUM_THREADS=1 python benchmarks/speed_returns.py --steps 2000 --seeds 0 1 --variants sb3:0 fast fast_bf16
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

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.sac.policies import MlpPolicy as SB3MlpPolicy

from sb3_mbrl import MBPO

VARIANTS = {
    "sb3": dict(policy=SB3MlpPolicy),
    "fast": dict(policy="MlpPolicy"),
    "fast_bf16": dict(policy="MlpPolicy", model_kwargs=dict(autocast_dtype=th.bfloat16)),
}


def run(variant: str, seed: int, steps: int, eval_freq: int, eval_episodes: int) -> dict:
    th.set_num_threads(1)
    kwargs = dict(VARIANTS[variant])
    model = MBPO(kwargs.pop("policy"), "Pendulum-v1", seed=seed, device="cpu", **kwargs)
    eval_env = gym.make("Pendulum-v1")
    curve, cpu, fit_mse = [], 0.0, []
    done = 0
    while done < steps:
        chunk = min(eval_freq, steps - done)
        c0 = time.process_time()
        model.learn(chunk, reset_num_timesteps=done == 0)
        cpu += time.process_time() - c0
        done += chunk
        eval_env.reset(seed=10_000 + seed)
        mean, std = evaluate_policy(model, eval_env, n_eval_episodes=eval_episodes, deterministic=True)
        curve.append([done, float(mean), float(std)])
        fit_mse.append(model.logger.name_to_value.get("model/holdout_mse", float("nan")))
        print(f"{variant} seed {seed} step {done}: {mean:.1f} +- {std:.1f} (cpu {cpu:.0f} s)", flush=True)
    params = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    digest = float(sum(float(v.double().sum()) for v in params.values()))
    return {
        "variant": variant,
        "seed": seed,
        "curve": curve,
        "cpu_s": cpu,
        "cpu_s_per_step": cpu / steps,
        "policy_param_sum": digest,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument(
        "--variants",
        nargs="+",
        default=["sb3:0", "fast", "fast_bf16"],
        help="names of VARIANTS; NAME:S runs that variant on seed S only",
    )
    parser.add_argument("--eval-freq", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--out", default="benchmarks/results/speed_returns.json")
    args = parser.parse_args()
    jobs = []
    for seed in args.seeds:  # interleave the variants seed by seed
        for spec in args.variants:
            name, _, only = spec.partition(":")
            if not only or int(only) == seed:
                jobs.append((name, seed))
    results = [run(n, s, args.steps, args.eval_freq, args.eval_episodes) for n, s in jobs]
    out = {
        "command": "python " + " ".join(sys.argv),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.machine()} {platform.system()}, {os.cpu_count()} cores shared with other jobs, "
        f"torch {th.__version__}, 1 thread",
        "settings": vars(args),
        "runs": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for r in results:
            c = np.array(r["curve"])
            label = f"{r['variant']} seed {r['seed']} ({r['cpu_s_per_step']:.3f} CPU-s/step)"
            ax.plot(c[:, 0], c[:, 1], marker="o", label=label)
        ax.set_xlabel("env steps")
        ax.set_ylabel("mean evaluation return")
        ax.set_title("MBPO class defaults, Pendulum-v1")
        ax.legend(fontsize=7)
        fig.text(0.01, 0.01, out["command"], fontsize=5)
        fig.tight_layout()
        fig.savefig(Path(args.out).with_suffix(".png"), dpi=120)
    except ImportError:
        print("matplotlib missing: no PNG")
    print(json.dumps([{k: r[k] for k in ("variant", "seed", "cpu_s_per_step", "policy_param_sum")} for r in results]))


if __name__ == "__main__":
    main()
