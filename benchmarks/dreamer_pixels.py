"""
Dreamer from pixels on a rendered classic-control task (issue 18): Pendulum-v1 seen only as 64 x 64 RGB frames
(:func:`sb3_mbrl.common.envs.make_pixel_env`; one frame shows the angle, not the angular velocity, which the RSSM's
recurrent state has to infer), against a uniformly random policy and against Dreamer from the state vector with the
same settings (those of ``dreamer_states.py``'s Pendulum-v1 task).

Arms:

- ``pixels``: ``Dreamer("MlpPolicy", make_pixel_env("Pendulum-v1"))``: the CNN encoder and decoder
  (``cnn_depth`` 16 by default), the rest as from states;
- ``states``: the same Dreamer on the 3-D state observation;
- ``random``: uniformly random torques, 10 episodes per seed (one number per seed).

Every ``--eval-freq`` env steps, 10 deterministic episodes on a separate env of the same kind (seeded ``seed + 100``);
the CPU seconds of the process (``time.process_time``, evaluation included) are recorded with each evaluation. One
JSON per run under ``results/dreamer_pixels/`` (runs can go in parallel processes); ``--report`` merges them into
``results/dreamer_pixels.json`` and ``.png`` with the commands and the machine.

Run::

    OMP_NUM_THREADS=1 python benchmarks/dreamer_pixels.py --arms pixels states random --seeds 0 1 2
    python benchmarks/dreamer_pixels.py --report
    OMP_NUM_THREADS=1 python benchmarks/dreamer_pixels.py --arms pixels --seeds 0 --steps 300 --eval-freq 200 \\
        --out-dir /tmp/dreamer_pixels_smoke                                                  # smoke run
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
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dreamer_states import TASKS, CpuClock, evaluation_callback, machine  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from sb3_mbrl import Dreamer  # noqa: E402
from sb3_mbrl.common.envs import make_pixel_env  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
ENV_ID = "Pendulum-v1"
STEPS = 20_000
#: dreamer_states.py's Pendulum-v1 settings, for both arms
SETTINGS: dict[str, Any] = dict(TASKS[ENV_ID]["dreamer"])


def make_env(arm: str) -> gym.Env:
    return make_pixel_env(ENV_ID, size=64) if arm == "pixels" else gym.make(ENV_ID)


def run_dreamer(arm: str, seed: int, steps: int, eval_freq: int, log_dir: Path | None) -> dict[str, Any]:
    th.manual_seed(seed)
    model = Dreamer("MlpPolicy", make_env(arm), seed=seed, **SETTINGS)
    if log_dir is not None:
        model.set_logger(configure(str(log_dir / f"{arm}_seed{seed}"), ["csv"]))
    start_cpu, start_wall = time.process_time(), time.time()
    clock = CpuClock(start_cpu)
    monitor = Monitor(make_env(arm))
    monitor.reset(seed=seed + 100)
    # the same wrappers as the training env (SB3 transposes image frames to channels first)
    eval_env = VecTransposeImage(DummyVecEnv([lambda: monitor])) if arm == "pixels" else DummyVecEnv([lambda: monitor])
    evaluation = evaluation_callback(eval_env, eval_freq, clock)
    model.learn(steps, callback=evaluation)
    returns = [list(map(float, r)) for r in evaluation.evaluations_results]
    return dict(
        arm=arm,
        seed=seed,
        settings={k: repr(v) for k, v in SETTINGS.items()},
        cnn_depth=model.policy.cnn_depth if model.policy.is_image else None,
        observation_space=repr(model.observation_space),
        timesteps=[int(t) for t in evaluation.evaluations_timesteps],
        eval_returns=returns,
        eval_means=[float(np.mean(r)) for r in returns],
        cpu_seconds=clock.cpu_seconds,
        total_cpu_seconds=time.process_time() - start_cpu,
        wall_seconds=time.time() - start_wall,
    )


def run_random(seed: int, n_episodes: int = 10) -> dict[str, Any]:
    env = make_env("states")
    env.action_space.seed(seed)
    returns = []
    for episode in range(n_episodes):
        env.reset(seed=seed * 1000 + episode)
        done, total = False, 0.0
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return dict(arm="random", seed=seed, episode_returns=returns, mean=float(np.mean(returns)))


def report(out_dir: Path, out: Path) -> None:
    runs = [json.loads(p.read_text()) for p in sorted(out_dir.glob("*.json"))]
    if not runs:
        raise SystemExit(f"no runs under {out_dir}")
    summary: dict[str, Any] = dict(
        task=f"{ENV_ID} from 64 x 64 RGB frames (pixels) vs its state vector (states), Dreamer with the same settings",
        commands=sorted({r["command"] for r in runs}),
        runs=runs,
    )
    random_means = [r["mean"] for r in runs if r["arm"] == "random"]
    summary["random_mean"] = float(np.mean(random_means)) if random_means else None
    for arm in ("pixels", "states"):
        arm_runs = [r for r in runs if r["arm"] == arm]
        if arm_runs:
            summary[arm] = {
                f"seed{r['seed']}": dict(
                    final=r["eval_means"][-1],
                    best=max(r["eval_means"]),
                    first_at_minus_250=next(
                        (t for t, m in zip(r["timesteps"], r["eval_means"], strict=True) if m >= -250), None
                    ),
                    cpu_minutes=r["total_cpu_seconds"] / 60,
                )
                for r in arm_runs
            }
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = {"pixels": "tab:red", "states": "tab:blue"}
    for r in runs:
        if r["arm"] in colors:
            ax.plot(r["timesteps"], r["eval_means"], marker="o", color=colors[r["arm"]], alpha=0.8,
                    label=f"Dreamer from {r['arm']} (seed {r['seed']})")  # fmt: skip
    if summary["random_mean"] is not None:
        ax.axhline(summary["random_mean"], color="grey", linestyle="--", label="random policy")
    ax.set(title=f"Dreamer on {ENV_ID}: 64 x 64 frames vs state vector", xlabel="env steps",
           ylabel="mean return, 10 deterministic episodes")  # fmt: skip
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=100)
    plt.close(fig)
    print(json.dumps({k: v for k, v in summary.items() if k not in ("runs", "commands")}, indent=1))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", nargs="+", default=["pixels", "states", "random"], choices=["pixels", "states", "random"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--eval-freq", type=int, default=2000)
    parser.add_argument("--out-dir", type=Path, default=RESULTS / "dreamer_pixels")
    parser.add_argument("--log-dir", type=Path, default=None, help="write each run's training losses (CSV) here")
    parser.add_argument("--report", action="store_true", help="merge the runs of --out-dir into the summary JSON + PNG")
    args = parser.parse_args(argv)
    if args.report:
        report(args.out_dir, args.out_dir.parent / args.out_dir.name)
        return
    th.set_num_threads(1)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python " + " ".join(sys.argv)
    for arm in args.arms:
        for seed in args.seeds:
            if arm == "random":
                result = run_random(seed)
            else:
                result = run_dreamer(arm, seed, args.steps, args.eval_freq, args.log_dir)
            result.update(
                command=command,
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                machine=machine(),
            )
            (args.out_dir / f"{arm}_seed{seed}.json").write_text(json.dumps(result, indent=1))
            print(f"{arm} seed {seed}: {result.get('eval_means', result.get('mean'))}", flush=True)


if __name__ == "__main__":
    main()
