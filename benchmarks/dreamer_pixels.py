"""
Dreamer from pixels on a rendered classic-control task (issue 18): Pendulum-v1 (or ``--env-id CartPole-v1``) seen
only as 64 x 64 RGB frames (:func:`sb3_mbrl.common.envs.make_pixel_env`, optionally a ``--crop`` of the render; one
frame shows the angle, not the angular velocity, which the RSSM's recurrent state has to infer), against a uniformly
random policy and against Dreamer from the state vector with the same settings (those of ``dreamer_states.py``'s task,
updated by ``--dreamer-kwargs``).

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
    OMP_NUM_THREADS=1 python benchmarks/dreamer_pixels.py --env-id CartPole-v1 --crop 150 330 150 450 \\
        --dreamer-kwargs '{"cont_pos_weight": 10}' --arms pixels random --seeds 0     # -> results/dreamer_pixels_cartpole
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
STEPS = 20_000


def make_env(arm: str, env_id: str, crop: tuple[int, int, int, int] | None = None) -> gym.Env:
    return make_pixel_env(env_id, size=64, crop=crop) if arm == "pixels" else gym.make(env_id)


def run_dreamer(
    arm: str,
    seed: int,
    steps: int,
    eval_freq: int,
    log_dir: Path | None,
    env_id: str = "Pendulum-v1",
    crop: tuple[int, int, int, int] | None = None,
    dreamer_kwargs: dict[str, Any] | None = None,
) -> dict[str, Any]:
    th.manual_seed(seed)
    settings: dict[str, Any] = {**TASKS[env_id]["dreamer"], **(dreamer_kwargs or {})}  # dreamer_states.py's task
    model = Dreamer("MlpPolicy", make_env(arm, env_id, crop), seed=seed, **settings)
    if log_dir is not None:
        model.set_logger(configure(str(log_dir / f"{arm}_seed{seed}"), ["csv"]))
    start_cpu, start_wall = time.process_time(), time.time()
    clock = CpuClock(start_cpu)
    monitor = Monitor(make_env(arm, env_id, crop))
    monitor.reset(seed=seed + 100)
    # the same wrappers as the training env (SB3 transposes image frames to channels first)
    eval_env = VecTransposeImage(DummyVecEnv([lambda: monitor])) if arm == "pixels" else DummyVecEnv([lambda: monitor])
    evaluation = evaluation_callback(eval_env, eval_freq, clock)
    model.learn(steps, callback=evaluation)
    returns = [list(map(float, r)) for r in evaluation.evaluations_results]
    return dict(
        arm=arm,
        seed=seed,
        env_id=env_id,
        crop=list(crop) if crop and arm == "pixels" else None,
        settings={k: repr(v) for k, v in settings.items()},
        cnn_depth=model.policy.cnn_depth if model.policy.is_image else None,
        observation_space=repr(model.observation_space),
        timesteps=[int(t) for t in evaluation.evaluations_timesteps],
        eval_returns=returns,
        eval_means=[float(np.mean(r)) for r in returns],
        cpu_seconds=clock.cpu_seconds,
        total_cpu_seconds=time.process_time() - start_cpu,
        wall_seconds=time.time() - start_wall,
    )


def run_random(seed: int, env_id: str = "Pendulum-v1", n_episodes: int = 10) -> dict[str, Any]:
    env = make_env("states", env_id)
    env.action_space.seed(seed)
    returns = []
    for episode in range(n_episodes):
        env.reset(seed=seed * 1000 + episode)
        done, total = False, 0.0
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return dict(arm="random", seed=seed, env_id=env_id, episode_returns=returns, mean=float(np.mean(returns)))


def report(out_dir: Path, out: Path) -> None:
    runs = [json.loads(p.read_text()) for p in sorted(out_dir.glob("*.json"))]
    if not runs:
        raise SystemExit(f"no runs under {out_dir}")
    env_id = runs[0].get("env_id", "Pendulum-v1")  # runs before --env-id: Pendulum-v1
    target = float(TASKS[env_id]["target"])
    crops = sorted({str(r.get("crop")) for r in runs if r["arm"] == "pixels"})
    summary: dict[str, Any] = dict(
        task=f"{env_id} from 64 x 64 RGB frames (pixels; crop {', '.join(crops)}) vs its state vector (states), "
        "Dreamer with the same settings",
        target=target,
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
                    first_at_target=next(
                        (t for t, m in zip(r["timesteps"], r["eval_means"], strict=True) if m >= target), None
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
    ax.set(title=f"Dreamer on {env_id}: 64 x 64 frames vs state vector", xlabel="env steps",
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
    parser.add_argument("--env-id", default="Pendulum-v1", choices=("Pendulum-v1", "CartPole-v1"))
    parser.add_argument("--crop", nargs=4, type=int, default=None, metavar=("TOP", "BOTTOM", "LEFT", "RIGHT"),
                        help="keep this box of the render before resizing (make_pixel_env(crop=...))")
    parser.add_argument("--dreamer-kwargs", type=json.loads, default={}, help="JSON: Dreamer arguments to update")
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument("--eval-freq", type=int, default=2000)
    parser.add_argument("--out-dir", type=Path, default=None,
                        help="default results/dreamer_pixels (Pendulum-v1) or results/dreamer_pixels_cartpole")
    parser.add_argument("--log-dir", type=Path, default=None, help="write each run's training losses (CSV) here")
    parser.add_argument("--report", action="store_true", help="merge the runs of --out-dir into the summary JSON + PNG")
    args = parser.parse_args(argv)
    if args.out_dir is None:
        suffix = "" if args.env_id == "Pendulum-v1" else "_" + args.env_id.split("-")[0].lower()
        args.out_dir = RESULTS / f"dreamer_pixels{suffix}"
    crop = tuple(args.crop) if args.crop else None
    if args.report:
        report(args.out_dir, args.out_dir.parent / args.out_dir.name)
        return
    th.set_num_threads(1)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python " + " ".join(sys.argv)
    for arm in args.arms:
        for seed in args.seeds:
            if arm == "random":
                result = run_random(seed, args.env_id)
            else:
                result = run_dreamer(
                    arm, seed, args.steps, args.eval_freq, args.log_dir, args.env_id, crop, args.dreamer_kwargs
                )
            result.update(
                command=command,
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                machine=machine(),
            )
            (args.out_dir / f"{arm}_seed{seed}.json").write_text(json.dumps(result, indent=1))
            print(f"{arm} seed {seed}: {result.get('eval_means', result.get('mean'))}", flush=True)


if __name__ == "__main__":
    main()
