"""
Continuous cart-pole balance, PETS side by side with mbrl-lib 0.2.0 in the same configuration: env steps until an
episode scores 200.

Both use mbrl-lib's ``pets_cartpole`` configuration: 200 random steps first; ensemble of 7 x 4 hidden layers of 200
(SiLU, Gaussian heads), 5 elites, TS1 propagation (mbrl-lib's ``random_model``; ours ``propagation="random"``) with 5
particles; model refitted every 50 env steps for 25 epochs (learning rate 7.5e-4, weight decay 3e-5, batch 256, no
holdout split); CEM with population 350, horizon 15, 5 iterations, 10% elites, momentum 0.1, warm start from the shifted
plan; known reward and termination. Ours runs on ``sb3_mbrl/CartPoleContinuous-v0`` (the same dynamics, reward and
termination as mbrl-lib's ``cartpole_continuous``), the peer through ``benchmarks/peers/mbrl_lib_pets.py --mode learn``
(``mbrl.algorithms.pets.train`` itself). The count is of planned env steps (after the 200 random ones) up to the end of
the first episode with return >= 200; one thread each.

Each run writes ``benchmarks/results/pets_cartpole/<ours|mbrl_lib>_seed<k>.json``; ``--report`` aggregates them into
``benchmarks/results/pets_cartpole_vs_mbrl.json`` and ``.png``.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/pets_cartpole_vs_mbrl.py --seeds 0 1 2 --libs ours mbrl_lib
    python benchmarks/pets_cartpole_vs_mbrl.py --report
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

BENCHMARKS = Path(__file__).resolve().parent
RESULTS = BENCHMARKS / "results"
sys.path.insert(0, str(BENCHMARKS))
ENV_ID = "sb3_mbrl/CartPoleContinuous-v0"
CONFIG = dict(
    model_kwargs=dict(
        n_members=7, n_elites=5, hidden_sizes=(200, 200, 200, 200), learning_rate=7.5e-4, weight_decays=(3e-5,) * 5
    ),
    model_fit_kwargs=dict(batch_size=256, max_epochs=25, patience=25, holdout_ratio=0.0), planner="cem",
    planner_kwargs=dict(population_size=350, iterations=5, elite_fraction=0.1, alpha=0.1),
    horizon=15, n_particles=5, propagation="random", learning_starts=200, model_train_freq=50,
)


def machine() -> dict:
    import torch as th

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": th.__version__, "threads": th.get_num_threads(),
            "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None}


def run_ours(seed: int, target: float, time_budget: float, max_steps: int, overrides: dict) -> dict:
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    import sb3_mbrl.common.envs  # noqa: F401 (registers the env)
    from sb3_mbrl import PETS

    th.set_num_threads(1)
    kwargs = {**CONFIG, **overrides}
    model = PETS("MPCPolicy", ENV_ID, seed=seed, **kwargs)
    episodes: list[dict] = []
    state = {"first": None, "t_planning": None, "c_planning": None}
    start = time.perf_counter()

    class Track(BaseCallback):
        def _on_step(self) -> bool:
            planned = max(self.num_timesteps - kwargs["learning_starts"], 0)
            if planned == 1:
                state["t_planning"], state["c_planning"] = time.perf_counter(), time.process_time()
            for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                if done and "episode" in info:
                    ep = {"episode": len(episodes) + 1, "return": float(info["episode"]["r"]),
                          "length": int(info["episode"]["l"]), "planned_steps_end": planned,
                          "total_env_steps_end": self.num_timesteps, "wall_s_end": time.perf_counter() - start}
                    episodes.append(ep)
                    print(f"ours seed {seed} episode {ep['episode']}: {ep['return']:.0f} (planned steps {planned})",
                          flush=True)
                    if state["first"] is None and ep["return"] >= target and planned > 0:
                        state["first"] = ep
                        return False
            return time.perf_counter() - start < time_budget

    model.learn(max_steps, callback=Track())
    planned = max(model.num_timesteps - kwargs["learning_starts"], 0)
    wall = time.perf_counter() - state["t_planning"] if state["t_planning"] else None
    cpu = time.process_time() - state["c_planning"] if state["c_planning"] else None
    first = state["first"]
    return {
        "library": "sb3-mbrl", "seed": seed, "episodes": episodes, "episode_returns": [e["return"] for e in episodes],
        "first_target_episode": first, "planned_steps_to_first_target": first["planned_steps_end"] if first else None,
        "total_env_steps_to_first_target": first["total_env_steps_end"] if first else None,
        "planned_env_steps": planned, "seconds_per_planned_env_step": wall / planned if wall and planned else None,
        "cpu_seconds_per_planned_env_step": cpu / planned if cpu and planned else None,
        "model_fits": model._n_model_fits, "config": {k: v for k, v in kwargs.items()}, "machine": machine(),
        "stop_reason": "target" if first else ("time budget" if time.perf_counter() - start >= time_budget else "steps"),
    }


def report(command: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = RESULTS / "pets_cartpole"
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("*_seed*.json"))]
    summary: dict = {"benchmark": "pets_cartpole_vs_mbrl", "command": command, "env_ours": ENV_ID,
                     "env_mbrl_lib": "cartpole_continuous", "config": CONFIG,
                     "date": datetime.datetime.now().isoformat(timespec="seconds"), "libs": {}}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = {"sb3-mbrl": "tab:blue", "mbrl-lib": "tab:orange"}
    for lib in ("sb3-mbrl", "mbrl-lib"):
        lib_runs = [r for r in runs if r.get("library") == lib]
        if not lib_runs:
            continue
        per_seed = {}
        for r in lib_runs:
            seed = r.get("seed", r.get("meta", {}).get("args", {}).get("seed"))
            per_seed[seed] = {
                "planned_steps_to_first_200": r.get("planned_steps_to_first_target"),
                "episode_returns": r.get("episode_returns"),
                "seconds_per_planned_env_step": r.get("seconds_per_planned_env_step"),
                "cpu_seconds_per_planned_env_step": r.get("cpu_seconds_per_planned_env_step"),
                "stop_reason": r.get("stop_reason"),
            }
            eps = r.get("episodes", [])
            ax.plot([e["planned_steps_end"] for e in eps], [e["return"] for e in eps], "o-", color=colors[lib],
                    alpha=0.6, lw=1)
        ax.plot([], [], "o-", color=colors[lib], label=f"{lib} ({len(lib_runs)} seeds)")
        reached = [s["planned_steps_to_first_200"] for s in per_seed.values()]
        summary["libs"][lib] = {
            "per_seed": per_seed, "seeds_run": len(lib_runs), "seeds_reaching_200": sum(x is not None for x in reached),
            "median_planned_steps_to_first_200": float(np.median([x if x is not None else np.inf for x in reached])),
            "median_seconds_per_planned_env_step": float(np.median(
                [s["seconds_per_planned_env_step"] for s in per_seed.values() if s["seconds_per_planned_env_step"]])),
            "machine": lib_runs[0].get("machine") or lib_runs[0].get("meta", {}).get("machine"),
        }
    ours, peer = summary["libs"].get("sb3-mbrl"), summary["libs"].get("mbrl-lib")
    if ours and peer:
        summary["ratio_mbrl_lib_over_ours_planned_steps_to_200"] = (
            peer["median_planned_steps_to_first_200"] / ours["median_planned_steps_to_first_200"])
        summary["ratio_mbrl_lib_over_ours_seconds_per_step"] = (
            peer["median_seconds_per_planned_env_step"] / ours["median_seconds_per_planned_env_step"])
    ax.axhline(200, color="gray", ls="--", lw=1)
    ax.set_xlabel("planned env steps (after 200 random steps)")
    ax.set_ylabel("episode return")
    ax.set_title("Continuous cart-pole balance, PETS (mbrl-lib's cart-pole configuration)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "pets_cartpole_vs_mbrl.png", dpi=100)
    (RESULTS / "pets_cartpole_vs_mbrl.json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=1, default=str))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--libs", nargs="+", default=["ours", "mbrl_lib"], choices=["ours", "mbrl_lib"])
    parser.add_argument("--target", type=float, default=200.0)
    parser.add_argument("--time-budget", type=float, default=1800.0, help="wall seconds per run")
    parser.add_argument("--max-steps", type=int, default=5000, help="env steps per run (ours), mbrl-lib's num_steps")
    parser.add_argument("--override", default="{}", help="JSON dict of PETS overrides (ours)")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    command = "OMP_NUM_THREADS=1 python benchmarks/pets_cartpole_vs_mbrl.py " + " ".join(sys.argv[1:])
    if args.report:
        report(command)
        return
    folder = RESULTS / "pets_cartpole"
    folder.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        for lib in args.libs:
            if lib == "ours":
                result = run_ours(seed, args.target, args.time_budget, args.max_steps, json.loads(args.override))
            else:
                from _peer import run_peer

                result = run_peer("mbrl_lib_pets.py", "--mode", "learn", "--particles", 5, "--seed", seed, "--target",
                                  args.target, "--time-budget", args.time_budget, timeout=args.time_budget + 900)
                if result is None:
                    print("mbrl-lib peer absent or failed: skipping its column", flush=True)
                    continue
                result["seed"] = seed
            result["command"] = command
            result["date"] = datetime.datetime.now().isoformat(timespec="seconds")
            (folder / f"{'ours' if lib == 'ours' else 'mbrl_lib'}_seed{seed}.json").write_text(
                json.dumps(result, indent=1, default=str))


if __name__ == "__main__":
    main()
