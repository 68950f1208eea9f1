"""
Goal-conditioned MBPO (HER + imagined goal rollouts) against SB3 SAC + HER with rl-zoo3's settings, on a
gymnasium-robotics Fetch task with its sparse reward.

Both are evaluated every ``--eval-every`` env steps on 20 deterministic episodes; the score is the success rate
(``info["is_success"]`` at the end of each episode). The report gives, per run, the first evaluation at or above
``--target`` (issue 20: 0.95 within 3,000 env steps on FetchReach-v4) and draws the curves.

The baseline's hyperparameters are read from the installed rl_zoo3 package (``hyperparams/her.yml``), whose Fetch
entries are for the ``-v1`` ids of older gymnasium-robotics releases: the same task under ``-v4`` gets them
unchanged, with SB3's current names (``MultiInputPolicy``; ``online_sampling`` is gone; ``normalize: True`` is a
``VecNormalize`` with its defaults). gymnasium-robotics needs mujoco 3.3.x (the ``robotics`` extra).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/mbpo_her_fetch.py --algos mbpo --seeds 0 1 2
    OMP_NUM_THREADS=1 python benchmarks/mbpo_her_fetch.py --algos sac --seeds 0 1 2 --stop-at-target
    python benchmarks/mbpo_her_fetch.py --report

Each (algorithm, seed) writes ``results/mbpo_her_fetch/<env>[-<tag>]/<algo>_seed<k>.json``; ``--report`` writes
``results/mbpo_her_fetch_<env>[-<tag>].json`` and ``.png``.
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

from mbpo_benchmark import machine  # the same machine record as the other benchmarks

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

# MBPO on Fetch: HER's gamma 0.95 and learning rate 1e-3 (as the zoo's SAC), 500 random steps (10 episodes), a model
# refit every 250 steps, 100 one-step rollouts per env step (a quarter of the paper's: the goal task is small), half of
# each SAC batch real (HER-relabelled) rows; a 4 x 200 ensemble of 7 (MBPO's), deterministic (the class default)
MBPO_SETTINGS: dict[str, dict[str, Any]] = {
    "FetchReach-v4": dict(
        learning_starts=500,
        gamma=0.95,
        learning_rate=1e-3,
        batch_size=256,
        gradient_steps=5,
        buffer_size=100_000,
        model_train_freq=250,
        rollouts_per_step=100,
        rollout_schedule=(1, 1, 1, 1),
        real_ratio=0.5,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
    ),
}


def zoo_her_settings(env_id: str) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """The rl-zoo3 her.yml entry of the task (its -v1 id): the algorithm, SB3 kwargs and the zoo's extra keys."""
    import rl_zoo3
    import yaml

    path = Path(rl_zoo3.__file__).parent / "hyperparams" / "her.yml"
    entries = yaml.safe_load(path.read_text())
    zoo_id = env_id.rsplit("-v", 1)[0] + "-v1"
    entry = dict(entries[zoo_id])
    extra = {
        key: entry.pop(key)
        for key in ("n_timesteps", "normalize", "env_wrapper", "model_class", "policy", "online_sampling")
        if key in entry
    }
    her_kwargs = {key: entry.pop(key) for key in ("n_sampled_goal", "goal_selection_strategy") if key in entry}
    if "policy_kwargs" in entry and isinstance(entry["policy_kwargs"], str):
        entry["policy_kwargs"] = eval(entry["policy_kwargs"])  # the zoo's own format: "dict(...)"
    entry["replay_buffer_kwargs"] = her_kwargs
    extra["zoo_id"], extra["file"] = zoo_id, str(path)
    return str(extra.get("model_class", "sac")), entry, extra


def success_rate(model: Any, env_id: str, vec_normalize: Any, n_episodes: int, seed: int) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    successes = 0.0
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        done, info = False, {}
        while not done:
            policy_obs = vec_normalize.normalize_obs(obs) if vec_normalize is not None else obs
            obs, _, terminated, truncated, info = env.step(model.predict(policy_obs, deterministic=True)[0])
            done = terminated or truncated
        successes += float(info.get("is_success", 0.0))
    env.close()
    return successes / n_episodes


def run_one(
    env_id: str,
    algo: str,
    seed: int,
    steps: int,
    eval_every: int,
    n_eval: int,
    target: float,
    stop_at_target: bool,
    out: Path,
    overrides: dict,
) -> None:
    import gymnasium as gym
    import gymnasium_robotics
    import torch as th
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_mbrl import MBPO

    gym.register_envs(gymnasium_robotics)
    th.set_num_threads(1)
    if algo == "mbpo":
        kwargs = {**MBPO_SETTINGS[env_id], **overrides}
        normalize, cls = False, MBPO
        settings: dict[str, Any] = {"kwargs": {k: repr(v) for k, v in kwargs.items()}}
    else:
        model_class, kwargs, extra = zoo_her_settings(env_id)
        if model_class != "sac":
            raise ValueError(f"the zoo's entry for {env_id} uses {model_class}; this script runs SAC baselines")
        kwargs = {**kwargs, "replay_buffer_class": HerReplayBuffer, **overrides}
        normalize, cls = bool(extra.get("normalize", False)), SAC
        settings = {"kwargs": {k: repr(v) for k, v in kwargs.items()}, "zoo": {k: repr(v) for k, v in extra.items()}}
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    if normalize:
        env = VecNormalize(env)
    model = cls("MultiInputPolicy", env, seed=seed, **kwargs)
    curve: list[list[float]] = []
    start = time.time()
    cpu_start = time.process_time()
    record: dict[str, Any] = {
        "env": env_id,
        "algo": algo,
        "seed": seed,
        "steps": steps,
        "eval_every": eval_every,
        "n_eval_episodes": n_eval,
        "target": target,
        "stopped_at_target": stop_at_target,
        "settings": settings,
        "machine": machine(),
        "command": "OMP_NUM_THREADS=1 python " + " ".join(sys.argv),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    while model.num_timesteps < steps:
        model.learn(eval_every, reset_num_timesteps=model.num_timesteps == 0)
        rate = success_rate(model, env_id, model.get_vec_normalize_env(), n_eval, seed=10_000 * (seed + 1))
        curve.append([model.num_timesteps, rate, round(time.time() - start, 1)])
        print(f"[{algo} seed {seed}] step {model.num_timesteps}: success {rate:.2f} ({curve[-1][2]:.0f} s)", flush=True)
        done = model.num_timesteps >= steps or (stop_at_target and rate >= target)
        # written after every evaluation, so that an interrupted run keeps its curve ("complete": False)
        record.update(
            curve=curve,
            first_at_target=first_at(curve, target),
            complete=done,
            wall_s=round(time.time() - start, 1),
            cpu_s=round(time.process_time() - cpu_start, 1),
        )
        out.write_text(json.dumps(record, indent=1))
        if done:
            break


def first_at(curve: list, target: float) -> int | None:
    return next((int(step) for step, rate, *_ in curve if rate >= target), None)


def report(env_id: str, tag: str, target: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    name = env_id + (f"-{tag}" if tag else "")
    runs = [json.loads(p.read_text()) for p in sorted((RESULTS / "mbpo_her_fetch" / name).glob("*.json"))]
    if not runs:
        raise SystemExit(f"no runs under {RESULTS / 'mbpo_her_fetch' / name}")
    summary: dict[str, Any] = {"env": env_id, "target": target, "algos": {}}
    fig, ax = plt.subplots(figsize=(7, 4))
    colors = {"mbpo": "tab:blue", "sac": "tab:orange"}
    for algo in sorted({r["algo"] for r in runs}):
        mine = [r for r in runs if r["algo"] == algo]
        summary["algos"][algo] = {
            "seeds": [r["seed"] for r in mine],
            "first_at_target": [r["first_at_target"] for r in mine],
            "final_success": [r["curve"][-1][1] for r in mine],
            "cpu_s": [r["cpu_s"] for r in mine],
            "wall_s": [r["wall_s"] for r in mine],
            "settings": mine[0]["settings"],
            "commands": [r["command"] for r in mine],
            "machine": mine[0]["machine"],
            "curves": {str(r["seed"]): r["curve"] for r in mine},
        }
        for i, r in enumerate(mine):
            steps, rates = zip(*[(c[0], c[1]) for c in r["curve"]], strict=True)
            ax.plot(steps, rates, color=colors.get(algo), alpha=0.8, label=algo.upper() + " + HER" if i == 0 else None)
    ax.axhline(target, color="gray", ls="--", lw=1)
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate (20 deterministic episodes)")
    ax.set_title(f"{env_id}, sparse reward: one line per seed")
    ax.legend()
    fig.text(0.01, 0.01, f"{runs[0]['command']}  |  {runs[0]['machine']['platform']}", fontsize=6)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    out = RESULTS / f"mbpo_her_fetch_{name}"
    fig.savefig(out.with_suffix(".png"), dpi=120)
    summary["report_command"] = "python benchmarks/mbpo_her_fetch.py " + " ".join(sys.argv[1:])
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    for algo, s in summary["algos"].items():
        print(f"{algo}: first >= {target} at {s['first_at_target']}, final {s['final_success']}, cpu {s['cpu_s']} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="FetchReach-v4")
    parser.add_argument("--algos", nargs="+", default=["mbpo", "sac"], choices=["mbpo", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=None, help="env steps (default: 3000 MBPO, the zoo's for SAC)")
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--n-eval", type=int, default=20)
    parser.add_argument("--target", type=float, default=0.95)
    parser.add_argument("--stop-at-target", action="store_true", help="end a run at its first evaluation >= target")
    parser.add_argument("--override", default="{}", help="JSON dict of keyword arguments over the algorithm's")
    parser.add_argument("--tag", default="")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.report:
        report(args.env, args.tag, args.target)
        return
    if os.environ.get("OMP_NUM_THREADS") != "1":
        print("note: run with OMP_NUM_THREADS=1 (the numbers in the docs are one-thread numbers)", file=sys.stderr)
    name = args.env + (f"-{args.tag}" if args.tag else "")
    for algo in args.algos:
        steps = args.steps or (3000 if algo == "mbpo" else int(zoo_her_settings(args.env)[2]["n_timesteps"]))
        for seed in args.seeds:
            out = RESULTS / "mbpo_her_fetch" / name / f"{algo}_seed{seed}.json"
            run_one(
                args.env,
                algo,
                seed,
                steps,
                args.eval_every,
                args.n_eval,
                args.target,
                args.stop_at_target,
                out,
                json.loads(args.override),
            )


if __name__ == "__main__":
    main()
