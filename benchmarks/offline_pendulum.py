"""
Offline model-based RL on Pendulum-v1: does MOPO's uncertainty penalty reduce reward overshooting?

Dataset (generated here, fixed seeds): ``--n-random`` transitions of uniformly random actions plus ``--n-sac``
transitions of a partially trained SAC (``--sac-steps`` real steps of SB3 SAC, then its stochastic policy), i.e.
mixed quality, 10k transitions by default. No further real data is collected.

For each seed: fit an ensemble dynamics model (learned reward, as in MOPO) on the dataset, then for each penalty
coefficient ``lambda`` train SB3 SAC inside ``ModelVecEnv(penalty_coef=lambda)`` (rollouts branched from dataset
states, truncated at ``--horizon``), and measure

- the **predicted** return: the policy's 200-step return in the model (unpenalised reward), from the same initial
  states as the real episodes;
- the **real** return in Pendulum-v1 (``--eval-episodes`` episodes, deterministic policy);
- the gap ``predicted - real`` (the overshoot).

Usage::

    OMP_NUM_THREADS=1 nice -n 5 python benchmarks/offline_pendulum.py --seeds 0 1 2 --lambdas 0 1 10 100
    python benchmarks/offline_pendulum.py --report  # JSON + PNG from the per-run files

Per-run files go to ``benchmarks/results/offline_pendulum/``; the report to
``benchmarks/results/offline_pendulum.json`` and ``.png``.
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

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
RUNS = RESULTS / "offline_pendulum"  # per-run files (with --tag: RESULTS / f"offline_pendulum_{tag}")
ENV_ID = "Pendulum-v1"


def machine() -> dict:
    import torch as th

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "torch": th.__version__, "threads": th.get_num_threads()}


def make_dataset(n_random: int, n_sac: int, sac_steps: int, seed: int = 0) -> tuple[dict, dict]:
    """Random transitions, then a partially trained SAC's (stochastic policy). Returns the data and its stats."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    def rollout(env: gym.Env, n: int, act, reset_seed: int) -> tuple[dict, list[float]]:
        data: dict[str, list] = {k: [] for k in ("obs", "actions", "next_obs", "rewards", "terminations")}
        returns, ep_return = [], 0.0
        obs, _ = env.reset(seed=reset_seed)
        for _ in range(n):
            action = act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(data, (obs, action, next_obs, reward, terminated), strict=True):
                data[key].append(value)
            ep_return += float(reward)
            obs = next_obs
            if terminated or truncated:
                returns.append(ep_return)
                ep_return = 0.0
                obs, _ = env.reset()
        return {k: np.asarray(v, dtype=np.float32) for k, v in data.items()}, returns

    env = gym.make(ENV_ID)
    env.action_space.seed(seed)
    random_data, random_returns = rollout(env, n_random, lambda _: env.action_space.sample(), seed)
    sac = SAC("MlpPolicy", gym.make(ENV_ID), learning_rate=1e-3, seed=seed, verbose=0)
    sac.learn(sac_steps)
    sac_data, sac_returns = rollout(gym.make(ENV_ID), n_sac, lambda o: sac.predict(o, deterministic=False)[0],
                                    seed + 1)
    parts = [d for d, n in ((random_data, n_random), (sac_data, n_sac)) if n > 0]
    data = {k: np.concatenate([d[k] for d in parts]) for k in random_data}
    stats = {
        "n_random": n_random, "n_sac": n_sac, "sac_train_steps": sac_steps, "seed": seed,
        "random_episode_return_mean": float(np.mean(random_returns)) if random_returns else None,
        "sac_episode_return_mean": float(np.mean(sac_returns)) if sac_returns else None,
        "sac_episode_return_min_max": [float(np.min(sac_returns)), float(np.max(sac_returns))] if sac_returns else None,
        "abs_thdot_quantiles_50_90_99": np.quantile(np.abs(data["obs"][:, 2]), [0.5, 0.9, 0.99]).round(2).tolist(),
        "frac_upright_cos_gt_0.95": float(np.mean(data["obs"][:, 0] > 0.95)),
    }
    return data, stats


def real_returns(agent, n_episodes: int, base_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic returns in the real env; episode i starts from reset(seed=base_seed + i)."""
    import gymnasium as gym

    env = gym.make(ENV_ID)
    returns, starts = [], []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=base_seed + i)
        starts.append(obs)
        done, total = False, 0.0
        while not done:
            action, _ = agent.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return np.asarray(returns), np.asarray(starts, dtype=np.float32)


def run_seed(seed: int, lambdas: list[float], args: argparse.Namespace, data: dict, dataset_stats: dict) -> None:
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC

    from sb3_mbrl.common.envs.model_env import ModelVecEnv
    from sb3_mbrl.offline import evaluate_in_model, fit_model_from_dataset

    th.set_num_threads(1)
    env = gym.make(ENV_ID)
    model_kwargs = dict(n_members=args.n_members, n_elites=args.n_elites, hidden_sizes=tuple(args.hidden),
                        probabilistic=not args.deterministic_model)
    fit_kwargs = dict(max_epochs=args.model_epochs, patience=10)
    t0 = time.perf_counter()
    model, fit_metrics = fit_model_from_dataset(data, env.observation_space, env.action_space, model_kwargs=model_kwargs,
                                                fit_kwargs=fit_kwargs, seed=seed, verbose=1)
    fit_time = time.perf_counter() - t0
    common = dict(observation_space=env.observation_space, action_space=env.action_space, task=ENV_ID,
                  reward_fn=args.reward, termination_fn="auto", propagation=args.propagation,
                  deterministic=args.model_mean)
    for lam in lambdas:
        out = RUNS / f"seed{seed}_lambda{lam:g}.json"
        if out.exists() and not args.overwrite:
            print(f"skip {out.name} (exists)")
            continue
        t0 = time.perf_counter()
        train_env = ModelVecEnv(model, start_states=data, num_envs=args.num_envs, horizon=args.horizon,
                                penalty_coef=lam, seed=seed, **common)
        agent = SAC("MlpPolicy", train_env, learning_rate=1e-3, gradient_steps=args.gradient_steps, learning_starts=1000,
                    batch_size=256, buffer_size=args.buffer_size, policy_kwargs=dict(net_arch=list(args.net_arch)),
                    seed=seed, verbose=0)
        curve = []
        while agent.num_timesteps < args.train_steps:
            agent.learn(args.eval_every, reset_num_timesteps=agent.num_timesteps == 0)
            real, starts = real_returns(agent, args.eval_episodes, base_seed=10_000)
            repeated = np.repeat(starts, args.model_eval_repeats, axis=0)
            eval_env = ModelVecEnv(model, start_states=data, num_envs=len(repeated), horizon=200, seed=seed,
                                   record_uncertainty=True, **common)
            pred = evaluate_in_model(agent, eval_env, start_states=repeated)
            curve.append({"step": agent.num_timesteps, "real_mean": float(real.mean()), "real_std": float(real.std()),
                          "predicted_mean": pred["mean_return"], "predicted_std": pred["std_return"],
                          "penalised_predicted_mean": pred["mean_penalised_return"],
                          "mean_uncertainty": pred["mean_uncertainty"], "wall_s": time.perf_counter() - t0})
            print(f"seed {seed} lambda {lam:g} step {agent.num_timesteps}: real {real.mean():.0f} predicted "
                  f"{pred['mean_return']:.0f} (u {pred['mean_uncertainty']:.3f}, {time.perf_counter() - t0:.0f} s)",
                  flush=True)
        RUNS.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({
            "seed": seed, "lambda": lam, "curve": curve, "final": curve[-1], "model_fit": fit_metrics,
            "model_fit_time_s": fit_time, "dataset": dataset_stats, "settings": settings(args),
            "machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
        }, indent=1))


def settings(args: argparse.Namespace) -> dict:
    keys = ("n_random", "n_sac", "sac_steps", "n_members", "n_elites", "hidden", "model_epochs", "deterministic_model",
            "reward", "propagation", "model_mean", "num_envs", "horizon", "gradient_steps", "train_steps", "eval_every",
            "eval_episodes", "model_eval_repeats", "net_arch", "buffer_size")
    return {k: getattr(args, k) for k in keys}


def report(command: str, tag: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [json.loads(p.read_text()) for p in sorted(RUNS.glob("seed*_lambda*.json"))]
    if not runs:
        sys.exit(f"no runs in {RUNS}")
    lambdas = sorted({r["lambda"] for r in runs})
    table = {}
    for lam in lambdas:
        rs = sorted((r for r in runs if r["lambda"] == lam), key=lambda r: r["seed"])
        real = np.array([r["final"]["real_mean"] for r in rs])
        pred = np.array([r["final"]["predicted_mean"] for r in rs])
        table[f"{lam:g}"] = {
            "seeds": [r["seed"] for r in rs],
            "real_return_per_seed": real.round(1).tolist(),
            "predicted_return_per_seed": pred.round(1).tolist(),
            "real_return_mean": float(real.mean()), "real_return_std_over_seeds": float(real.std()),
            "predicted_return_mean": float(pred.mean()),
            "gap_predicted_minus_real_mean": float((pred - real).mean()),
            "abs_gap_mean": float(np.abs(pred - real).mean()),
        }
    best = max((lam for lam in lambdas if lam > 0), key=lambda lam: table[f"{lam:g}"]["real_return_mean"], default=None)
    goal = None
    if best is not None and 0.0 in lambdas:
        t0, tb = table["0"], table[f"{best:g}"]
        goal = {"tuned_lambda": best, "real_higher_than_lambda0": tb["real_return_mean"] > t0["real_return_mean"],
                "abs_gap_smaller_than_lambda0": tb["abs_gap_mean"] < t0["abs_gap_mean"],
                "real_at_least_minus_400": tb["real_return_mean"] >= -400}
    summary = {"benchmark": "offline_pendulum", "env": ENV_ID, "command": command,
               "date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
               "dataset": runs[0]["dataset"], "settings": runs[0]["settings"], "lambdas_tried": lambdas,
               "results": table, "goal": goal,
               "model_fit_holdout_mse_per_seed": {str(r["seed"]): r["model_fit"]["holdout_mse"]
                                                  for r in runs if r["lambda"] == lambdas[0]}}
    stem = "offline_pendulum" + (f"_{tag}" if tag else "")
    (RESULTS / f"{stem}.json").write_text(json.dumps(summary, indent=1))

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    x = np.arange(len(lambdas))
    real_m = [table[f"{lam:g}"]["real_return_mean"] for lam in lambdas]
    pred_m = [table[f"{lam:g}"]["predicted_return_mean"] for lam in lambdas]
    axes[0].bar(x - 0.2, pred_m, 0.4, label="predicted by the model", color="tab:gray")
    axes[0].bar(x + 0.2, real_m, 0.4, label="real (Pendulum-v1)", color="tab:blue")
    for lam_i, lam in enumerate(lambdas):
        t = table[f"{lam:g}"]
        axes[0].scatter([lam_i - 0.2] * len(t["seeds"]), t["predicted_return_per_seed"], color="k", s=10, zorder=3)
        axes[0].scatter([lam_i + 0.2] * len(t["seeds"]), t["real_return_per_seed"], color="k", s=10, zorder=3)
    axes[0].axhline(-400, color="tab:red", ls="--", lw=1, label="goal: real >= -400")
    axes[0].set_xticks(x, [f"{lam:g}" for lam in lambdas])
    axes[0].set_xlabel("penalty coefficient lambda")
    axes[0].set_ylabel("return (200 steps)")
    axes[0].set_title("Final policy: predicted vs real return (dots: seeds)")
    axes[0].legend(fontsize=8)
    for lam in lambdas:
        rs = [r for r in runs if r["lambda"] == lam]
        steps = [c["step"] for c in rs[0]["curve"]]
        real_curve = np.mean([[c["real_mean"] for c in r["curve"]] for r in rs], axis=0)
        pred_curve = np.mean([[c["predicted_mean"] for c in r["curve"]] for r in rs], axis=0)
        line = axes[1].plot(steps, real_curve, label=f"lambda={lam:g} real")[0]
        axes[1].plot(steps, pred_curve, ls=":", color=line.get_color(), label=f"lambda={lam:g} predicted")
    axes[1].set_xlabel("imagined steps (SAC in the model)")
    axes[1].set_ylabel("return, mean over seeds")
    axes[1].set_title("Learning curves (solid: real, dotted: predicted)")
    axes[1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(RESULTS / f"{stem}.png", dpi=120)
    print(json.dumps({"results": table, "goal": goal}, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 1.0, 10.0, 100.0])
    parser.add_argument("--n-random", type=int, default=5000)
    parser.add_argument("--n-sac", type=int, default=5000)
    parser.add_argument("--sac-steps", type=int, default=2500, help="real steps of the partially trained SAC")
    parser.add_argument("--n-members", type=int, default=7)
    parser.add_argument("--n-elites", type=int, default=5)
    parser.add_argument("--hidden", type=int, nargs="+", default=[200, 200])
    parser.add_argument("--model-epochs", type=int, default=60)
    parser.add_argument("--deterministic-model", action="store_true", help="MSE heads instead of Gaussian heads")
    parser.add_argument("--reward", default="model", help="'model' (learned reward, MOPO) or 'known'")
    parser.add_argument("--propagation", default="random", choices=["random", "fixed", "mean"])
    parser.add_argument("--model-mean", action="store_true", help="step with the predicted means (no sampling)")
    parser.add_argument("--num-envs", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--gradient-steps", type=int, default=10)
    parser.add_argument("--train-steps", type=int, default=30_000, help="imagined steps (all rows)")
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--model-eval-repeats", type=int, default=5, help="model rollouts per real start state")
    parser.add_argument("--net-arch", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--buffer-size", type=int, default=200_000)
    parser.add_argument("--dataset-cache", default=None, help="npz path to reuse the generated dataset")
    parser.add_argument("--tag", default="", help="name of a separate result set")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    command = "python " + " ".join(sys.argv)
    global RUNS
    if args.tag:
        RUNS = RESULTS / f"offline_pendulum_{args.tag}"
    if args.report:
        report(command, args.tag)
        return
    import torch as th

    th.set_num_threads(1)
    cache = Path(args.dataset_cache) if args.dataset_cache else None
    if cache is not None and cache.exists():
        npz = np.load(cache, allow_pickle=False)
        data = {k: npz[k] for k in ("obs", "actions", "next_obs", "rewards", "terminations")}
        dataset_stats = json.loads(str(npz["stats"]))
    else:
        t0 = time.perf_counter()
        data, dataset_stats = make_dataset(args.n_random, args.n_sac, args.sac_steps)
        dataset_stats["generation_time_s"] = time.perf_counter() - t0
        if cache is not None:
            np.savez(cache, stats=json.dumps(dataset_stats), **data)
    print("dataset:", dataset_stats, flush=True)
    for seed in args.seeds:
        run_seed(seed, args.lambdas, args, data, dataset_stats)


if __name__ == "__main__":
    main()
