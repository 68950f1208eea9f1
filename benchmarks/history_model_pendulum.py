"""
MBPO on Pendulum-v1 with its velocity hidden: a history (window) dynamics model against a one-step model of the
frame-stacked observation, and against the fully observed task.

Arms (MBPO with its class defaults in every arm, evaluated deterministically on 10 episodes every 500 env steps, on
an eval env wrapped as the training env):

- ``full``: Pendulum-v1 as it is, observation ``(cos theta, sin theta, theta_dot)``: the reference;
- ``window``: ``HistoryObservation(MaskVelocityObservation(Pendulum-v1), history_length=H)``, the last ``H``
  observations ``(cos theta, sin theta)`` and the ``H - 1`` actions between them, and the history model
  ``model_kwargs=dict(history_length=H)``: the networks see the window and its frame differences, predict only the
  newest frame, and the imagined next window is the old one shifted, with the predicted frame and the action appended;
- ``window_nodiff``: the history model without its frame differences (``history_differences=False``), an ablation;
- ``window_flat``: the history model, but the agent (SAC) reads the raw window (``policy_kwargs=dict(
  features_extractor_class=FlattenExtractor)``) instead of the window and its frame differences, which MBPO gives it
  by default (:class:`~sb3_mbrl.common.torch_layers.HistoryFeaturesExtractor`): an ablation of the agent's inputs;
- ``stacked``: the same window, with MBPO's one-step model predicting the whole window as one observation
  (``history_length=1``), i.e. the frame-stacked baseline;
- ``masked``: ``MaskVelocityObservation(Pendulum-v1)`` alone (no history): what partial observability costs.

The agent (SAC) sees the same observation as its model in each arm; on a window (every arm but ``full`` and
``masked``) it gets the frame differences too, except in ``window_flat``. The report gives, per arm, the final return
(mean of the last two evaluations per seed) and its share of the way from the random policy's return to the ``full``
arm's median final return (the issue's goal: >= 90 % for the history model, ahead of ``stacked``).

``--algo pets`` runs PETS instead (``pets_returns.py``'s Pendulum settings, the reward learned in every arm, 10
training episodes of 200 steps; PETS plans every action, so its training episodes are its score). PETS has no
learned policy: the model alone must make sense of the window, which isolates what the history model changes.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/history_model_pendulum.py --seeds 0 1 2 --jobs 2
    OMP_NUM_THREADS=1 python benchmarks/history_model_pendulum.py --algo pets --arms full window stacked --seeds 0
    python benchmarks/history_model_pendulum.py --report

Each (arm, seed) is one process writing ``results/history_model/[pets_]<arm>_seed<k>.json``; ``--report`` writes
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
ARMS = ("window", "window_nodiff", "window_flat", "stacked", "full", "masked")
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


def model_settings(arm: str, history_length: int) -> dict:
    """The arm's history settings of the model (the stacked arm asks for the one-step model of the whole window)."""
    if arm in ("window", "window_flat"):
        return dict(history_length=history_length)
    if arm == "window_nodiff":
        return dict(history_length=history_length, history_differences=False)
    return dict(history_length=1)


def run_one(arm: str, seed: int, steps: int, eval_every: int, history_length: int, out: Path) -> None:
    import torch as th
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from sb3_mbrl import MBPO

    th.set_num_threads(1)
    warnings.filterwarnings("ignore", message=r".*before learning_starts")  # the first evaluations come before it
    model_kwargs = model_settings(arm, history_length)
    policy_kwargs = dict(features_extractor_class=FlattenExtractor) if arm == "window_flat" else None
    model = MBPO("MlpPolicy", make_env(arm, history_length), seed=seed, model_kwargs=model_kwargs,
                 policy_kwargs=policy_kwargs)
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
            "agent_features": type(model.policy.actor.features_extractor).__name__,
            "curve": curve, "cpu_s": cpu, "cpu_s_per_env_step": cpu[-1] / model.num_timesteps,
            "machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
        }, indent=1))


def run_one_pets(arm: str, seed: int, episodes: int, history_length: int, out: Path) -> None:
    """PETS with the settings of ``pets_returns.py``'s Pendulum task (sized for one core), the reward learned in every
    arm (none is known for the masked observations; learned for ``full`` too, so that the arms differ only in what
    the model sees). The score is each training episode's return: PETS plans every action, training included."""
    import torch as th
    from pets_returns import TASKS as PETS_TASKS

    from sb3_mbrl import PETS

    th.set_num_threads(1)
    kwargs = dict(PETS_TASKS["pendulum"]["kwargs"])
    model_kwargs = {**kwargs.pop("model_kwargs"), **model_settings(arm, history_length)}
    agent = PETS("MPCPolicy", make_env(arm, history_length), seed=seed, learn_reward=True, model_kwargs=model_kwargs,
                 **kwargs)
    returns: list[float] = []
    start, cpu_start = time.perf_counter(), time.process_time()
    for episode in range(episodes):
        agent.learn(200, reset_num_timesteps=episode == 0)  # one 200-step episode (the first: random actions)
        returns.append(float(agent.ep_info_buffer[-1]["r"]))
        print(f"pets {arm} seed {seed} episode {episode + 1}: {returns[-1]:.1f} ({time.perf_counter() - start:.0f} s)",
              flush=True)
        cpu = time.process_time() - cpu_start
        out.write_text(json.dumps({
            "algo": "pets", "arm": arm, "seed": seed, "env": ENV_ID, "history_length": history_length,
            "observation_space": str(agent.observation_space),
            "model_history_length": int(agent.policy.dynamics_model.history_length),
            "reward_source": agent.reward_source, "termination_source": agent.termination_source,
            "settings": {k: str(v) for k, v in {**kwargs, "model_kwargs": model_kwargs}.items()},
            "episode_returns": returns, "cpu_s": cpu, "cpu_s_per_env_step": cpu / agent.num_timesteps,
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
        if path.name.startswith("pets_"):
            continue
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
    pets_runs: dict[str, list[dict]] = {arm: [] for arm in ARMS}
    for path in sorted(folder.glob("pets_*_seed*.json")):
        run = json.loads(path.read_text())
        pets_runs[run["arm"]].append(run)
    pets_runs = {arm: sorted(r, key=lambda x: x["seed"]) for arm, r in pets_runs.items() if r}
    if pets_runs:
        pets_full = (float(np.median([np.mean(r["episode_returns"][-3:]) for r in pets_runs["full"]]))
                     if "full" in pets_runs else None)
        out["pets"] = {"settings": "pets_returns.py's Pendulum settings, learn_reward=True in every arm; the score: "
                                   "the mean return of the last 3 training episodes (planned)",
                       "full_median_final_return": pets_full, "summary": {}}
        for arm, arm_runs in pets_runs.items():
            finals = [float(np.mean(r["episode_returns"][-3:])) for r in arm_runs]
            out["pets"]["summary"][arm] = {
                "seeds": [r["seed"] for r in arm_runs], "episodes": [len(r["episode_returns"]) for r in arm_runs],
                "final_return_per_seed": [round(f, 1) for f in finals],
                "share_of_full_per_seed": ([round((f - random) / (pets_full - random), 3) for f in finals]
                                           if pets_full is not None else None),
                "episode_returns": {str(r["seed"]): [round(x, 1) for x in r["episode_returns"]] for r in arm_runs},
                "cpu_s_per_env_step": [round(r["cpu_s_per_env_step"], 3) for r in arm_runs],
            }
    (RESULTS / "history_model_pendulum.json").write_text(json.dumps(out, indent=1))
    colors = {"full": "k", "window": "tab:red", "window_nodiff": "tab:orange", "window_flat": "tab:purple",
              "stacked": "tab:blue", "masked": "tab:grey"}
    labels = {"full": "fully observed", "window": f"velocity masked, window of {history_length}, history model",
              "window_nodiff": f"velocity masked, window of {history_length}, history model without frame differences",
              "window_flat": f"velocity masked, window of {history_length}, history model, agent on the raw window",
              "stacked": f"velocity masked, window of {history_length}, one-step model of the stacked frames",
              "masked": "velocity masked, no history"}
    fig, axes = plt.subplots(1, 2 if pets_runs else 1, figsize=(14 if pets_runs else 8, 4.8), squeeze=False)
    ax = axes[0, 0]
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
    if pets_runs:
        ax = axes[0, 1]
        for arm, arm_runs in pets_runs.items():
            for i, r in enumerate(arm_runs):
                x = 200 * np.arange(1, len(r["episode_returns"]) + 1)
                ax.plot(x, r["episode_returns"], color=colors[arm], lw=1.2, alpha=0.8,
                        label=f"{labels[arm]}" if i == 0 else None)
        ax.axhline(-200, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("env steps")
        ax.set_ylabel("training episode return (planned)")
        ax.set_title("PETS (learned reward), one line per seed")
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
    parser.add_argument("--algo", default="mbpo", choices=("mbpo", "pets"))
    parser.add_argument("--episodes", type=int, default=10, help="PETS: training episodes of 200 steps")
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
    prefix = "pets_" if args.algo == "pets" else ""
    if args.one:
        arm, seed = args.one[0], int(args.one[1])
        path = folder / f"{prefix}{arm}_seed{seed}.json"
        if args.algo == "pets":
            run_one_pets(arm, seed, args.episodes, args.history_length, path)
        else:
            run_one(arm, seed, args.steps, args.eval_every, args.history_length, path)
        return
    commands = []
    for seed in args.seeds:
        for arm in args.arms:
            path = folder / f"{prefix}{arm}_seed{seed}.json"
            if path.exists():
                done = json.loads(path.read_text())
                if (len(done["episode_returns"]) >= args.episodes if args.algo == "pets"
                        else done["curve"][-1][0] >= args.steps):
                    continue
            commands.append([sys.executable, __file__, "--one", arm, str(seed), "--algo", args.algo,
                             "--steps", str(args.steps), "--episodes", str(args.episodes),
                             "--eval-every", str(args.eval_every), "--history-length", str(args.history_length)])
    run_jobs(commands, args.jobs)


if __name__ == "__main__":
    main()
