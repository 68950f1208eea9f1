"""
MBPO with its class defaults, as a new user runs it, against tuned SB3 SAC at 5x the budget, on a task set.

The MBPO issue's test of the defaults: ``MBPO("MlpPolicy", env_id, seed=k)`` plus only what a user must pass for
their own env (the termination function they would write), no tuning. SAC uses rl-zoo3's tuned hyperparameters
for the task where the zoo has them (Pendulum-v1: lr 1e-3), otherwise SB3's defaults with lr 1e-3 (the issue's rule).
Both are evaluated deterministically on 10 episodes every 500 env steps; SAC runs 5x MBPO's budget.

Per task the report gives, per seed: the first evaluation at or above 90 % of the way from the random policy's return
to SAC's final return (SAC's final: the median over seeds of the mean of its last three evaluations), and the largest
fall after first reaching it, in units of that return range (the issue's bound: 20 %). Then the median steps to the
level, MBPO's over SAC's (the issue's bound: 1/3).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/mbpo_defaults.py --seeds 0 1 2 3 4 --jobs 2 --tag v1
    python benchmarks/mbpo_defaults.py --report --tag v1
    # an ablation of MBPO against the same SAC runs
    OMP_NUM_THREADS=1 python benchmarks/mbpo_defaults.py --algos mbpo --override '{"learning_starts": 250}' --tag ls250
    python benchmarks/mbpo_defaults.py --report --tag ls250 --baseline-tag v1
    # the long-horizon stability targets (InvertedPendulum to 10k, Pendulum to 6k), with the diagnostics logged
    OMP_NUM_THREADS=1 python benchmarks/mbpo_defaults.py --algos mbpo --envs InvertedPendulum-v5 Pendulum-v1 \
        --budget InvertedPendulum-v5=10000 Pendulum-v1=6000 --diagnostics --tag long
    python benchmarks/mbpo_defaults.py --report --tag long --baseline-tag v1
    # how InvertedPendulum episodes end (the cart at its rail?), and an ablation of SAC's discount
    OMP_NUM_THREADS=1 python benchmarks/mbpo_defaults.py --algos sac --envs InvertedPendulum-v5 --episode-ends --tag ends
    OMP_NUM_THREADS=1 python benchmarks/mbpo_defaults.py --algos sac --envs InvertedPendulum-v5 --episode-ends \
        --sac-override '{"gamma": 0.999}' --tag ends-gamma0.999

Each (task, algorithm, seed) is one process writing ``results/mbpo_defaults/<tag>/<env>/<algo>_seed<k>.json``;
``--report`` writes ``results/mbpo_defaults_<tag>.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from mbpo_benchmark import diagnose_runs, first_at, machine, run_jobs  # the same results format as the MBPO-vs-SAC benchmark

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

# MBPO's budget per task (env steps); SAC gets SAC_FACTOR times as many
TASKS: dict[str, int] = {
    "Pendulum-v1": 2500,
    "InvertedPendulum-v5": 3000,
    "InvertedDoublePendulum-v5": 3000,
    "Reacher-v5": 2500,
    "PointReach-v0": 2500,
    "BallBeam-v0": 2000,
}
SAC_FACTOR = 5
# the absolute targets for two tasks: (threshold, reached by step, floor never crossed afterwards)
TARGETS: dict[str, tuple[float, int, float]] = {
    "InvertedPendulum-v5": (950.0, 3000, 900.0),
    "Pendulum-v1": (-200.0, 2000, -250.0),
}
# rl-zoo3's sac.yml has Pendulum-v1 (lr 1e-3); the others have no zoo entry: lr 1e-3 (SB3 defaults otherwise)
SAC_KWARGS: dict[str, dict] = {env_id: dict(learning_rate=1e-3) for env_id in TASKS}


def user_kwargs(env_id: str) -> dict:
    """What a user passes for their own env: the termination function they wrote (the gym tasks are registered)."""
    import custom_envs

    if env_id == "PointReach-v0":
        return dict(termination_fn=custom_envs.point_reach_termination)
    if env_id == "BallBeam-v0":
        return dict(termination_fn=custom_envs.ball_beam_termination)
    return {}


def random_return(env_id: str, episodes: int = 20) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(0)
    total = []
    for ep in range(episodes):
        env.reset(seed=20_000 + ep)
        done, ret = False, 0.0
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            ret += float(r)
            done = terminated or truncated
        total.append(ret)
    return float(np.mean(total))


def record_episode_ends(env: Any) -> Any:
    """``env`` wrapped so that it records how each episode ended in its ``ends`` list: length, terminated (not
    truncated) and the final observation (``--episode-ends``). It changes nothing the agent or the env's RNG sees."""
    import gymnasium as gym

    class EpisodeEnds(gym.Wrapper):
        def __init__(self, inner: Any) -> None:
            super().__init__(inner)
            self.ends: list[dict] = []
            self.length = 0

        def reset(self, **kwargs: Any) -> Any:
            self.length = 0
            return self.env.reset(**kwargs)

        def step(self, action: Any) -> Any:
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.length += 1
            if terminated or truncated:
                self.ends.append(dict(length=self.length, terminated=bool(terminated),
                                      final_obs=[round(float(x), 4) for x in np.ravel(obs)]))
            return obs, reward, terminated, truncated, info

    return EpisodeEnds(env)


#: InvertedPendulum-v5's cart slides on a rail of +-1 (its slider joint's range): |x| >= RAIL ends at the stop
RAIL = 0.95


def rail_terminations(ends: list[dict], first_at_level: int | None) -> dict:
    """How InvertedPendulum-v5's terminated episodes (``--episode-ends``) ended: the number with the cart at its rail
    (``|obs[0]| >= RAIL``) among all terminated ones, for the evaluation (deterministic) and the policy's own
    (stochastic) episodes, over the whole run and from the first evaluation at the level on."""
    out: dict = {}
    for kind in ("deterministic", "stochastic"):
        for span, records in (("all", ends), ("after_level", [x for x in ends if first_at_level is not None
                                                              and x["timesteps"] >= first_at_level])):
            terminated = [ep for x in records for ep in x[kind] if ep["terminated"]]
            episodes = sum(len(x[kind]) for x in records)
            at_rail = sum(abs(ep["final_obs"][0]) >= RAIL for ep in terminated)
            out[f"{kind}_{span}"] = dict(episodes=episodes, terminated=len(terminated), at_rail=int(at_rail))
    return out


def run_one(env_id: str, algo: str, seed: int, eval_every: int, out: Path, overrides: dict, steps: int,
            diagnostics: bool = False, episode_ends: bool = False) -> None:
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.logger import configure

    from sb3_mbrl import MBPO, DiagnosticsCallback

    th.set_num_threads(1)
    warnings.filterwarnings("ignore", message=r".*before learning_starts")  # the first evaluations come before it
    if algo == "mbpo":
        kwargs = {**user_kwargs(env_id), **overrides}
        policy = kwargs.pop("policy", "MlpPolicy")  # e.g. {"policy": "EnsembleCriticPolicy"} in --override
        model = MBPO(policy, env_id, seed=seed, **kwargs)
        settings = {"policy": policy, "gamma": model.gamma, "learning_starts": model.learning_starts,
                    "gradient_steps": model.gradient_steps,
                    "real_ratio": model.real_ratio, "model_kwargs": model.model_kwargs,
                    "model_fit_kwargs": model.model_fit_kwargs, "rollout_schedule": model.rollout_schedule,
                    "overrides": overrides}
    else:
        kwargs = {**SAC_KWARGS[env_id], **overrides}
        model = SAC("MlpPolicy", env_id, seed=seed, **kwargs)
        settings = kwargs
    callback = None
    if diagnostics:  # the SB3 logger's rows (diagnostics/*, model/*, train/*) in <run>/progress.csv
        model.set_logger(configure(str(out.with_suffix("")), ["csv"]))
        callback = DiagnosticsCallback(diagnostics_freq=eval_every, seed=seed)
    eval_env = record_episode_ends(gym.make(env_id)) if episode_ends else gym.make(env_id)
    eval_env.reset(seed=10_000 + seed)
    if episode_ends:  # the stochastic policy's own episodes, on their own env
        policy_env = record_episode_ends(gym.make(env_id))
        policy_env.reset(seed=30_000 + seed)
    ends: list[dict] = []
    curve, cpu, episodes = [], [], []
    start, cpu_start = time.perf_counter(), time.process_time()
    while model.num_timesteps < steps:
        model.learn(eval_every, reset_num_timesteps=model.num_timesteps == 0, callback=callback)
        returns, lengths = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True, warn=False,
                                           return_episode_rewards=True)
        curve.append([model.num_timesteps, float(np.mean(returns)), float(np.std(returns))])
        if episode_ends:
            with th.random.fork_rng():  # sampling the policy's actions leaves the run's RNG as it was
                th.manual_seed(model.num_timesteps)
                evaluate_policy(model, policy_env, n_eval_episodes=3, deterministic=False, warn=False)
            ends.append(dict(timesteps=model.num_timesteps, deterministic=eval_env.ends[-10:],
                             stochastic=policy_env.ends[-3:]))
            out.with_suffix("").mkdir(parents=True, exist_ok=True)
            (out.with_suffix("") / "episode_ends.json").write_text(json.dumps(ends))
        if diagnostics:  # rl-zoo3's evaluations.npz next to progress.csv: `sb3-mbrl plot diagnose <run>` draws both
            episodes.append((returns, lengths))
            np.savez(out.with_suffix("") / "evaluations.npz", timesteps=np.array([c[0] for c in curve]),
                     results=np.array([r for r, _ in episodes]), ep_lengths=np.array([n for _, n in episodes]))
        cpu.append(time.process_time() - cpu_start)
        print(f"{env_id} {algo} seed {seed} step {model.num_timesteps}: {curve[-1][1]:.1f} "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
        out.write_text(json.dumps({
            "env": env_id, "algo": algo, "seed": seed, "settings": {k: str(v) for k, v in settings.items()},
            "curve": curve, "cpu_s": cpu, "cpu_s_per_env_step": cpu[-1] / model.num_timesteps,
            "machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
        }, indent=1))


def report(tag: str, command: str, baseline_tag: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = RESULTS / "mbpo_defaults" / tag
    envs = [e for e in TASKS if (folder / e).is_dir()]
    summary: dict = {"benchmark": "mbpo_class_defaults_vs_sac", "tag": tag, "baseline_tag": baseline_tag,
                     "command": command, "sac_factor": SAC_FACTOR,
                     "date": datetime.datetime.now().isoformat(timespec="seconds"), "tasks": {}}
    fig, axes = plt.subplots(2, (len(envs) + 1) // 2, figsize=(4.5 * ((len(envs) + 1) // 2), 7.5), squeeze=False)
    for ax, env_id in zip(axes.flat, envs, strict=False):
        runs = [json.loads(p.read_text()) for p in sorted((folder / env_id).glob("*.json"))]
        if baseline_tag is not None:  # an ablation of MBPO: SAC's runs (and level) come from the baseline's tag
            runs = [r for r in runs if r["algo"] != "sac"]
            base = RESULTS / "mbpo_defaults" / baseline_tag / env_id
            runs += [json.loads(p.read_text()) for p in sorted(base.glob("sac_seed*.json"))]
        by_algo = {a: sorted([r for r in runs if r["algo"] == a], key=lambda r: r["seed"]) for a in ("mbpo", "sac")}
        low = random_return(env_id)
        sac_final = float(np.median([np.mean([c[1] for c in r["curve"][-3:]]) for r in by_algo["sac"]])) \
            if by_algo["sac"] else None
        budget = max((r["curve"][-1][0] for r in by_algo["mbpo"]), default=TASKS[env_id])
        entry: dict = {"random_return": low, "sac_final": sac_final, "mbpo_budget": budget, "algos": {}}
        if sac_final is not None:
            span = sac_final - low
            level = low + 0.9 * span
            entry["level_90"] = level
        for algo, color in (("mbpo", "tab:blue"), ("sac", "tab:orange")):
            if not by_algo[algo]:
                continue
            per_seed = {}
            for r in by_algo[algo]:
                curve = r["curve"]
                e: dict = {"final": curve[-1][1], "steps": curve[-1][0], "cpu_s_per_env_step": r["cpu_s_per_env_step"]}
                if sac_final is not None:
                    first = first_at(curve, level)
                    e["first_at_level"] = first
                    if first is not None:
                        after = [m for s, m, _ in curve if s >= first]
                        peak_fall = max(max(after[: i + 1]) - m for i, m in enumerate(after))
                        e["largest_fall_after_level_frac"] = float(peak_fall / span) if span > 0 else None
                if env_id in TARGETS:  # the absolute target: reached by a step, never below a floor after
                    threshold, by, floor = TARGETS[env_id]
                    first_t = first_at(curve, threshold)
                    after_t = [m for s, m, _ in curve if first_t is not None and s >= first_t]
                    e["first_at_target"] = first_t
                    e["min_after_target"] = min(after_t) if after_t else None
                    e["target_met"] = bool(first_t is not None and first_t <= by and min(after_t) >= floor)
                ends_file = folder / env_id / f"{algo}_seed{r['seed']}" / "episode_ends.json"
                if env_id == "InvertedPendulum-v5" and ends_file.is_file():
                    e["episode_ends"] = rail_terminations(json.loads(ends_file.read_text()), e.get("first_at_level"))
                per_seed[r["seed"]] = e
                c = np.array(curve)
                ax.plot(c[:, 0], c[:, 1], color=color, alpha=0.35, lw=1)
            firsts = [e.get("first_at_level") for e in per_seed.values()]
            n = min(len(r["curve"]) for r in by_algo[algo])
            grid = np.array(by_algo[algo][0]["curve"])[:n, 0]
            med = np.median([np.array(r["curve"])[:n, 1] for r in by_algo[algo]], axis=0)
            ax.plot(grid, med, color=color, lw=2.2, label=f"{algo.upper()} ({len(per_seed)} seeds)")
            entry["algos"][algo] = {
                "per_seed": per_seed, "settings": by_algo[algo][0]["settings"],
                "median_first_at_level": float(np.median([f if f is not None else np.inf for f in firsts]))
                if sac_final is not None else None,
                "seeds_reaching_level": sum(f is not None for f in firsts),
            }
            summary["machine"] = by_algo[algo][0]["machine"]
        if "mbpo" in entry["algos"] and "sac" in entry["algos"]:
            # the same budget: MBPO's final evaluation against SAC's evaluation at MBPO's last step
            sac_same = [m for r in by_algo["sac"] for st, m, _ in r["curve"] if st == budget]
            entry["mbpo_final_median"] = float(np.median([r["curve"][-1][1] for r in by_algo["mbpo"]]))
            entry["sac_at_mbpo_budget_median"] = float(np.median(sac_same)) if sac_same else None
        if "mbpo" in entry["algos"] and "sac" in entry["algos"] and sac_final is not None:
            m, s = entry["algos"]["mbpo"]["median_first_at_level"], entry["algos"]["sac"]["median_first_at_level"]
            entry["steps_ratio_mbpo_over_sac"] = float(m / s) if np.isfinite(m) and np.isfinite(s) else None
            falls = [e.get("largest_fall_after_level_frac") for e in entry["algos"]["mbpo"]["per_seed"].values()]
            entry["mbpo_max_fall_frac"] = max((f for f in falls if f is not None), default=None)
            ax.axhline(level, color="gray", ls="--", lw=1)
        ax.axvline(budget, color="tab:blue", ls=":", lw=1)
        if env_id in TARGETS and "mbpo" in entry["algos"]:
            seeds = entry["algos"]["mbpo"]["per_seed"].values()
            entry["target"] = dict(zip(("threshold", "by_step", "floor"), TARGETS[env_id], strict=True))
            entry["target_seeds_met"] = sum(e["target_met"] for e in seeds)
            ax.axhline(TARGETS[env_id][2], color="tab:red", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_title(env_id, fontsize=10)
        ax.set_xlabel("env steps (log)")
        ax.legend(fontsize=8)
        summary["tasks"][env_id] = entry
        diagnose_runs(folder / env_id, by_algo["mbpo"])  # diagnostics.png of the runs logged with --diagnostics
    for ax in list(axes.flat)[len(envs):]:
        ax.axis("off")
    fig.suptitle(f"MBPO class defaults vs SAC (lr 1e-3) at {SAC_FACTOR}x the steps [{tag}]",
                 fontsize=12 if len(envs) > 2 else 8)
    fig.tight_layout()
    fig.savefig(RESULTS / f"mbpo_defaults_{tag}.png", dpi=90)
    (RESULTS / f"mbpo_defaults_{tag}.json").write_text(json.dumps(summary, indent=1))
    for env_id, e in summary["tasks"].items():
        print(env_id, {k: v for k, v in e.items() if k != "algos"},
              {s: (v.get("first_at_target"), v.get("min_after_target")) for s, v in
               e["algos"].get("mbpo", {}).get("per_seed", {}).items()} if env_id in TARGETS else "",
              {a: (v["median_first_at_level"], v["seeds_reaching_level"]) for a, v in e["algos"].items()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(TASKS))
    parser.add_argument("--algos", nargs="+", default=["mbpo", "sac"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--override", default="{}", help="JSON dict of MBPO keyword overrides (an ablation)")
    parser.add_argument("--sac-override", default="{}", help="JSON dict of SAC keyword overrides (an ablation of SAC)")
    parser.add_argument("--episode-ends", action="store_true",
                        help="record how each evaluation episode ends, and 3 episodes of the stochastic policy, in "
                             "<results>/<algo>_seed<k>/episode_ends.json; --report then counts, on "
                             "InvertedPendulum-v5, the terminations with the cart at its rail")
    parser.add_argument("--tag", default="defaults")
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--baseline-tag", default=None,
                        help="with --report: take SAC's runs from this tag (an MBPO ablation run with --algos mbpo)")
    parser.add_argument("--budget", nargs="+", default=[], metavar="ENV=STEPS",
                        help="MBPO's budget for these tasks instead of TASKS' (SAC: 5x it)")
    parser.add_argument("--diagnostics", action="store_true",
                        help="log DiagnosticsCallback every --eval-every steps to <results>/<algo>_seed<k>/progress.csv")
    parser.add_argument("--_run", nargs=3, metavar=("ENV", "ALGO", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    import custom_envs

    custom_envs.register_custom_envs()
    command = "OMP_NUM_THREADS=1 python benchmarks/mbpo_defaults.py " + " ".join(sys.argv[1:])
    budgets = dict(TASKS)
    for item in args.budget:
        env_id, _, steps = item.partition("=")
        if env_id not in TASKS or not steps.isdigit():
            parser.error(f"--budget {item!r}: expected ENV=STEPS with ENV one of {list(TASKS)}")
        budgets[env_id] = int(steps)
    if args.report:
        report(args.tag, command, args.baseline_tag)
        return
    if args._run:
        env_id, algo, seed = args._run[0], args._run[1], int(args._run[2])
        folder = RESULTS / "mbpo_defaults" / args.tag / env_id
        folder.mkdir(parents=True, exist_ok=True)
        steps = budgets[env_id] * (SAC_FACTOR if algo == "sac" else 1)
        overrides = json.loads(args.sac_override if algo == "sac" else args.override)
        run_one(env_id, algo, seed, args.eval_every, folder / f"{algo}_seed{seed}.json", overrides, steps,
                args.diagnostics, args.episode_ends)
        return
    # the longest runs first, so that the last ones to finish are short
    jobs = sorted(((e, a, s) for s in args.seeds for e in args.envs for a in args.algos),
                  key=lambda j: (j[2], j[1] != "mbpo", -budgets[j[0]]))
    commands = []
    for env_id, algo, seed in jobs:
        cmd = [sys.executable, __file__, "--eval-every", str(args.eval_every), "--override", args.override,
               "--sac-override", args.sac_override, "--tag", args.tag, "--_run", env_id, algo, str(seed)]
        cmd += ["--budget", *args.budget] if args.budget else []
        cmd += ["--diagnostics"] if args.diagnostics else []
        cmd += ["--episode-ends"] if args.episode_ends else []
        commands.append(cmd)
    run_jobs(commands, args.jobs)


if __name__ == "__main__":
    main()
