"""
Open-loop error of dynamics models fitted with the one-step loss and with the multi-step loss
(``model_fit_kwargs=dict(multi_step=K, multi_step_discount=rho)``), on Pendulum-v1 data with and without observation
noise (issue 19, part 2).

Data: episodes of 200 steps of Pendulum-v1 under uniformly random actions (i.i.d. per step; the env's random initial
angle covers the circle), ``--train-episodes`` per seed for the fit (the seed also seeds the model) and
``--test-episodes`` held-out episodes of a separate seed shared by every fit. With noise, Gaussian noise of std
``--noise`` is added to every observation the model sees, once per time step (the noisy ``next_obs`` of a transition
is the noisy ``obs`` of the next one, as in a replay buffer).

Score: on the held-out episodes, the model is rolled open loop (``open_loop_predictions``, ``propagation="mean"``)
from every state with the recorded actions, and its prediction ``h`` steps ahead is compared with the **clean** state
(the pendulum's true state; against noisy targets every model would also be charged the noise it cannot predict).
The rollout starts from the state the model would be given: the noisy observation in the noisy condition
(``rmse``), and, as a second reading, from the clean state (``rmse_clean_start``). RMSE per state dimension divided
by that dimension's std in the held-out clean states, averaged over the dimensions (as ``sb3-mbrl plot model``), at
horizons 1 to 20.

Every fit has the same budget in epochs (``--epochs``, no early stop within them; the fit keeps each member's best
weights by the one-step holdout score, as always). A K-step fit costs about K forward passes per gradient step:
the CPU seconds of each fit are recorded.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/model_multistep.py [--seeds 0 1 2] [--epochs 60]

writes ``benchmarks/results/model_multistep.json`` and ``.png`` (``--report`` redoes the summary and the figure of
that JSON without refitting).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mbpo_benchmark import RESULTS, machine  # noqa: E402

HORIZONS = (1, 5, 10, 20)
# (name, multi_step, multi_step_discount); the first is the one-step baseline
SETTINGS = (("one-step", 1, 0.5), ("K=5, rho=0.5", 5, 0.5), ("K=10, rho=0.9", 10, 0.9))
EPISODE_STEPS = 200


def collect(n_episodes: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Clean states ``(T + 1, 3)``, actions in ``[-1, 1]`` ``(T, 1)`` and rewards of random-action episodes."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    env.action_space.seed(seed)
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed * 1000 + i)
        states, actions, rewards = [obs], [], []
        for _ in range(EPISODE_STEPS):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            states.append(obs)
            actions.append(action / env.action_space.high)
            rewards.append(reward)
            if terminated or truncated:
                break
        episodes.append({"states": np.asarray(states, np.float32), "actions": np.asarray(actions, np.float32),
                         "rewards": np.asarray(rewards, np.float32)})
    return episodes


def observe(episodes: list[dict[str, np.ndarray]], noise: float, seed: int) -> list[np.ndarray]:
    """The observations of each episode: the states plus Gaussian noise of std ``noise``, one draw per time step."""
    rng = np.random.default_rng(seed)
    return [(e["states"] + noise * rng.standard_normal(e["states"].shape)).astype(np.float32) for e in episodes]


def transitions(episodes: list[dict[str, np.ndarray]], observed: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Flat transitions of the observed episodes, one after the other, with their episode ends."""
    from sb3_mbrl.common.models import successors_from_dones

    parts: dict[str, list[np.ndarray]] = {"obs": [], "actions": [], "next_obs": [], "rewards": [], "dones": []}
    for episode, obs in zip(episodes, observed, strict=True):
        n = len(episode["actions"])
        parts["obs"].append(obs[:-1])
        parts["next_obs"].append(obs[1:])
        parts["actions"].append(episode["actions"])
        parts["rewards"].append(episode["rewards"])
        parts["dones"].append(np.arange(n) == n - 1)
    data = {k: np.concatenate(v) for k, v in parts.items()}
    data["successors"] = successors_from_dones(data.pop("dones"))
    return data


def open_loop_rmse(model, episodes: list[dict[str, np.ndarray]], starts_from: list[np.ndarray], horizon: int) -> np.ndarray:
    """``(horizon,)`` RMSE against the clean states, per dimension over the clean states' std, mean over dimensions."""
    from sb3_mbrl.common.trajectories import Trajectory, open_loop_predictions

    squared, counts = np.zeros((horizon, 3)), np.zeros(horizon)
    for episode, start_states in zip(episodes, starts_from, strict=True):
        n = len(episode["actions"])
        starts = np.arange(n)
        pred = open_loop_predictions(model, Trajectory(start_states, episode["actions"]), starts, horizon)
        target_idx = starts[:, None] + np.arange(1, horizon + 1)[None, :]
        valid = target_idx <= n
        err = (pred - episode["states"][np.minimum(target_idx, n)]) ** 2
        squared += np.where(valid[..., None], err, 0.0).sum(axis=0)
        counts += valid.sum(axis=0)
    std = np.concatenate([e["states"] for e in episodes]).std(axis=0)
    return (np.sqrt(squared / counts[:, None]) / std).mean(axis=1)


class TruePendulum:
    """Pendulum-v1's own step (``PendulumDynamics`` of ``benchmarks/pets_open_loop.py``, checked against the env there)
    on this benchmark's actions in [-1, 1] (torque 2 x action): the model that ``open_loop_rmse`` rolls for the noise
    floor. From a noisy observation even the true dynamics err, since the start's noise is propagated; no model of the
    current observation alone can remove that part."""

    def sample(self, obs: np.ndarray, action: np.ndarray, propagation: str = "mean"):
        import torch as th
        from pets_open_loop import PendulumDynamics

        return PendulumDynamics().sample(th.as_tensor(obs, dtype=th.float64), 2.0 * th.as_tensor(action, dtype=th.float64))


def noise_floor(noise: float, test_episodes: int, horizon: int) -> dict:
    """The true dynamics' open-loop error from the benchmark's noisy held-out observations (and, as a check of the
    equations, from the clean states: about 0), and each setting's error above it."""
    test = collect(test_episodes, seed=10_000)
    noisy = open_loop_rmse(TruePendulum(), test, observe(test, noise, seed=20_000), horizon)
    clean = open_loop_rmse(TruePendulum(), test, [e["states"] for e in test], horizon)
    return {"rmse_from_noisy_observation": noisy.tolist(), "rmse_from_clean_state": clean.tolist()}


def fit_one(data: dict[str, np.ndarray], multi_step: int, discount: float, seed: int, args: argparse.Namespace):
    import gymnasium as gym
    import torch as th

    from sb3_mbrl.common.models import EnsembleDynamicsModel

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    th.manual_seed(seed)
    model = EnsembleDynamicsModel(observation_space, action_space, n_members=args.members, n_elites=args.elites,
                                  hidden_sizes=tuple(args.hidden), probabilistic=args.head == "gaussian")
    cpu = time.process_time()
    metrics = model.fit(
        data["obs"], data["actions"], data["next_obs"], data["rewards"], successors=data["successors"],
        max_epochs=args.epochs, patience=args.epochs, multi_step=multi_step, multi_step_discount=discount,
        generator=th.Generator().manual_seed(seed),
    )
    metrics["fit_cpu_s"] = time.process_time() - cpu
    return model, metrics


def summarise(results: dict, baseline: str) -> tuple[dict, dict]:
    """Means over seeds, changes against the one-step baseline, and the issue's goals at horizon 10 (for both
    readings: rollouts from the observation the model is given, and from the clean state)."""
    summary: dict[str, dict] = {}
    for condition, by_setting in results.items():
        summary[condition] = {}
        for name, runs in by_setting.items():
            entry: dict[str, dict | float] = {}
            for key in ("rmse", "rmse_clean_start"):
                mean = np.mean([r[key] for r in runs.values()], axis=0)
                base = np.mean([r[key] for r in by_setting[baseline].values()], axis=0)
                entry[f"{key}_mean"] = {f"h{h}": float(mean[h - 1]) for h in HORIZONS}
                entry[f"{key}_change_vs_one_step"] = {f"h{h}": float(mean[h - 1] / base[h - 1] - 1) for h in HORIZONS}
            entry["holdout_mse_mean"] = float(np.mean([r["fit"]["holdout_mse"] for r in runs.values()]))
            entry["fit_cpu_s_mean"] = float(np.mean([r["fit"]["fit_cpu_s"] for r in runs.values()]))
            summary[condition][name] = entry
    goals: dict[str, dict] = {}
    if len(results) == 2:
        clean, noisy = list(results)
        for name in list(results[noisy])[1:]:
            goals[name] = {}
            for key in ("rmse", "rmse_clean_start"):
                lower_noisy = -summary[noisy][name][f"{key}_change_vs_one_step"]["h10"]
                change_clean = summary[clean][name][f"{key}_change_vs_one_step"]["h10"]
                goals[name][key] = {
                    "noisy_h10_reduction": lower_noisy, "noisy_goal_met (>= 20 % lower)": bool(lower_noisy >= 0.20),
                    "clean_h10_change": change_clean, "clean_goal_met (within 5 %)": bool(change_clean <= 0.05),
                }
    return summary, goals


def add_noise_floor(report: dict, args: argparse.Namespace) -> None:
    """``report["noise_floor"]``: the true dynamics' error from the noisy observations at each horizon, and per
    setting of the noisy condition the mean error above that floor and its change against the one-step model's."""
    noisy = [c for c in report["conditions"] if c != "no noise"]
    if not noisy:
        return
    sigma = float(noisy[0].rsplit(" ", 1)[-1])
    floor = noise_floor(sigma, args.test_episodes, report["horizon"])
    by_setting = report["results"][noisy[0]]
    baseline = report["settings"][0]["name"]
    base_excess = np.mean([r["rmse"] for r in by_setting[baseline].values()], axis=0) - floor["rmse_from_noisy_observation"]
    floor["excess_over_floor"] = {}
    for name, runs in by_setting.items():
        excess = np.mean([r["rmse"] for r in runs.values()], axis=0) - floor["rmse_from_noisy_observation"]
        floor["excess_over_floor"][name] = {f"h{h}": float(excess[h - 1]) for h in HORIZONS} | {
            f"h{h}_change_vs_one_step": float(excess[h - 1] / base_excess[h - 1] - 1) for h in HORIZONS}
    floor["note"] = ("the true Pendulum equations rolled from the same noisy observations: the error a model of the "
                     "current observation cannot go below; excess: a setting's mean rmse minus it")
    report["noise_floor"] = floor


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(report["conditions"]), figsize=(6 * len(report["conditions"]), 4.5), squeeze=False)
    axes = axes[0]
    h = np.arange(1, report["horizon"] + 1)
    for ax, condition in zip(axes, report["conditions"], strict=True):
        for i, (name, runs) in enumerate(report["results"][condition].items()):
            curves = np.array([r["rmse"] for r in runs.values()])
            color = f"C{i}"
            for curve in curves:
                ax.plot(h, curve, color=color, alpha=0.25, linewidth=1)
            ax.plot(h, curves.mean(axis=0), color=color, linewidth=2, label=name)
            if condition != "no noise":
                clean_start = np.array([r["rmse_clean_start"] for r in runs.values()]).mean(axis=0)
                ax.plot(h, clean_start, color=color, linewidth=1.5, linestyle="--",
                        label=f"{name}, from the clean state")
        if condition != "no noise" and "noise_floor" in report:
            ax.plot(h, report["noise_floor"]["rmse_from_noisy_observation"], color="black", linewidth=1.5,
                    linestyle=":", label="true dynamics from the noisy observation (floor)")
        ax.set_yscale("log")
        ax.set_xlabel("open-loop horizon (steps)")
        ax.set_ylabel("RMSE / state std (vs clean states)")
        ax.set_title(f"Pendulum-v1, {condition}")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.suptitle(f"{report['model']}; {report['budget']}\nthin: seeds, thick: mean (rollouts from the observation), "
                 "dashed: mean (rollouts from the clean state)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--noise", type=float, default=0.05)
    parser.add_argument("--train-episodes", type=int, default=25)
    parser.add_argument("--test-episodes", type=int, default=10)
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--elites", type=int, default=3)
    parser.add_argument("--hidden", type=int, nargs="+", default=[200, 200])
    parser.add_argument("--head", choices=("gaussian", "mse"), default="gaussian")
    parser.add_argument("--settings", type=int, nargs="+", default=list(range(len(SETTINGS))),
                        help="indices into SETTINGS (0 is the one-step baseline)")
    parser.add_argument("--conditions", nargs="+", choices=("clean", "noisy"), default=["clean", "noisy"])
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--name", default="model_multistep")
    parser.add_argument("--report", action="store_true",
                        help="recompute the summary, goals and figure of the saved JSON (no fit)")
    args = parser.parse_args()
    if args.report:
        path = args.out / f"{args.name}.json"
        report = json.loads(path.read_text())
        report["summary"], report["goals"] = summarise(report["results"], report["settings"][0]["name"])
        add_noise_floor(report, args)
        report["report_command"] = "python benchmarks/model_multistep.py " + " ".join(sys.argv[1:])
        path.write_text(json.dumps(report, indent=2))
        plot(report, args.out / f"{args.name}.png")
        print(json.dumps({"summary": report["summary"], "goals": report["goals"]}, indent=2))
        return

    import torch as th

    th.set_num_threads(1)
    horizon = max(HORIZONS)
    settings = [SETTINGS[i] for i in args.settings]
    test = collect(args.test_episodes, seed=10_000)
    conditions = {name: noise for key, name, noise in (("clean", "no noise", 0.0),
                                                        ("noisy", f"noise sigma {args.noise}", args.noise))
                  if key in args.conditions}
    results: dict[str, dict[str, dict[str, dict]]] = {c: {name: {} for name, _, _ in settings} for c in conditions}
    for condition, noise in conditions.items():
        test_obs = observe(test, noise, seed=20_000)
        for seed in args.seeds:
            train = collect(args.train_episodes, seed=seed)
            data = transitions(train, observe(train, noise, seed=seed + 100))
            for name, multi_step, discount in settings:
                model, metrics = fit_one(data, multi_step, discount, seed, args)
                rmse = open_loop_rmse(model, test, test_obs, horizon)
                clean = rmse if noise == 0 else open_loop_rmse(model, test, [e["states"] for e in test], horizon)
                results[condition][name][str(seed)] = {
                    "rmse": rmse.tolist(), "rmse_clean_start": clean.tolist(),
                    "fit": {k: metrics[k] for k in ("holdout_mse", "holdout_nll", "epochs", "train_steps",
                                                    "window_steps", "fit_cpu_s") if k in metrics},
                }
                print(f"[{condition}] seed {seed} {name:>14}: " + ", ".join(
                    f"h{h} {rmse[h - 1]:.4f}" for h in HORIZONS) + f" ({metrics['fit_cpu_s']:.1f} CPU-s)", flush=True)

    summary, goals = summarise(results, settings[0][0])
    report = {
        "benchmark": "model_multistep",
        "command": "OMP_NUM_THREADS=1 python benchmarks/model_multistep.py " + " ".join(sys.argv[1:]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": machine(),
        "loadavg": os.getloadavg(),
        "data": f"Pendulum-v1, uniformly random actions, {args.train_episodes} train episodes of {EPISODE_STEPS} steps "
        f"per seed, {args.test_episodes} held-out episodes (seed 10000); noise: N(0, {args.noise}^2) on every "
        "observation, once per time step",
        "score": "open-loop RMSE (propagation='mean') against the clean states, per dimension / held-out state std, "
        "mean over dimensions; rmse: rollouts start from the observation the model is given (noisy with noise), "
        "rmse_clean_start: from the clean state",
        "model": f"{args.members} members ({args.elites} elites) of {'x'.join(map(str, args.hidden))}, "
        f"{args.head} head",
        "budget": f"{args.epochs} epochs per fit (batch 256, holdout 0.2, no early stop)",
        "horizon": horizon,
        "conditions": list(conditions),
        "settings": [dict(name=n, multi_step=k, multi_step_discount=r) for n, k, r in settings],
        "results": results,
        "summary": summary,
        "goals": goals,
        "goals_note": "primary reading: rmse (rollouts from the noisy observation); the clean-start reading is "
        "given next to it (from the clean state: the learned dynamics' own error, without the start noise that no "
        "Markov model can remove)",
        "not_run": "the PETS swing-up and MBPO Pendulum effect runs of the issue",
    }
    add_noise_floor(report, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(report, indent=2))
    plot(report, args.out / f"{args.name}.png")
    print(json.dumps({"summary": summary, "goals": goals}, indent=2))


if __name__ == "__main__":
    main()
