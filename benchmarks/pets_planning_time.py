"""
PETS planning time per action on mbrl-lib's cart-pole PETS configuration, ours vs mbrl-lib 0.2.0, one thread.

Configuration (mbrl-lib's ``pets_cartpole``): ensemble of 7 members x 4 hidden layers of 200 (SiLU, Gaussian heads),
5 elites, known reward and termination (``learned_rewards: false``), CEM with population 350, horizon 15,
5 iterations, 10% elites, momentum 0.1, 20 particles, warm start from the shifted plan: 350 x 20 x 15 x 5 = 525,000
model rows per action. As the peer script does, the model is fitted once on 200 random steps of the continuous
cart-pole; then ``--actions`` actions are timed after ``--warmup`` ones, stepping the real env with them.

Ours: ``MPCPolicy.plan`` (``propagation="fixed"``) in float32 and with ``planning_dtype="bfloat16"``; the peer:
``benchmarks/peers/mbrl_lib_pets.py --mode planning-time`` (``TrajectoryOptimizerAgent.act``, ``random_model``
propagation). The runs alternate (ours fp32, ours bf16, peer) for ``--rounds`` rounds on the shared machine: wall and
process CPU seconds are both reported, and the ratios use the process CPU time (what one core spends, less exposed
to other processes' load) as well as wall time.

The matmul bound: a bare batched matmul of the model's hidden-layer shape ``(5, 1400, 200) @ (5, 200, 200)``
(7000 rows split over the 5 elites), timed in the same process, in float32 and bfloat16; the fraction of the bound
is (model matmul FLOP per action / seconds per action) / bound.

Planning quality of bf16: from hard states (pole at up to 0.15 rad, moving), plans made in float32 and in bfloat16 with the
same random numbers are both scored by the float32 objective (400 particles, same noise).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/pets_planning_time.py --actions 10 --warmup 2 --rounds 2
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
    model_kwargs=dict(n_members=7, n_elites=5, hidden_sizes=(200, 200, 200, 200)), planner="cem",
    planner_kwargs=dict(population_size=350, iterations=5, elite_fraction=0.1, alpha=0.1), horizon=15,
    n_particles=20, propagation="fixed",
)


def machine() -> dict:
    import torch as th

    return {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "torch": th.__version__, "threads": th.get_num_threads(),
            "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None}


def flops_per_row(in_dim: int, out_dim: int, hidden: tuple[int, ...]) -> int:
    """2 x the multiply-adds of one member's matmuls for one row (the peer script's count)."""
    sizes = [in_dim, *hidden, out_dim]
    return 2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def matmul_bound(reps: int = 30) -> dict:
    import torch as th

    out = {}
    for name, dtype in (("float32", th.float32), ("bfloat16", th.bfloat16)):
        x = th.randn(5, 1400, 200).to(dtype)
        w = (th.randn(5, 200, 200) / 14).to(dtype)
        b = th.randn(5, 1, 200).to(dtype)
        th.baddbmm(b, x, w)
        best_cpu, best_wall = float("inf"), float("inf")
        for _ in range(5):
            t, c = time.perf_counter(), time.process_time()
            for _ in range(reps):
                th.baddbmm(b, x, w)
            best_wall = min(best_wall, (time.perf_counter() - t) / reps)
            best_cpu = min(best_cpu, (time.process_time() - c) / reps)
        flop = 2 * 5 * 1400 * 200 * 200
        out[name] = {"gflops_per_s_cpu": flop / best_cpu / 1e9, "gflops_per_s_wall": flop / best_wall / 1e9,
                     "shape": f"(5, 1400, 200) @ (5, 200, 200) + bias (baddbmm), best of 5 x {reps}"}
    return out


def fitted_policy(seed: int, planning_dtype: str | None):
    """A PETS agent with mbrl-lib's cart-pole configuration, its model fitted once on 200 random steps."""
    import torch as th

    import sb3_mbrl.common.envs  # noqa: F401 (registers the cart-pole envs)
    from sb3_mbrl import PETS

    model = PETS("MPCPolicy", ENV_ID, **CONFIG, planning_dtype=planning_dtype, learning_starts=200,
                 model_kwargs=dict(learning_rate=7.5e-4),
                 model_fit_kwargs=dict(batch_size=256, max_epochs=25, patience=25, holdout_ratio=0.0), seed=seed)
    model.learn(200)  # 200 random steps, then the first fit (25 epochs, as the peer's trainer)
    th.set_num_threads(1)
    return model


def time_ours(seed: int, planning_dtype: str | None, actions: int, warmup: int) -> dict:
    """Time MPCPolicy.plan on the real env."""
    import gymnasium as gym
    import torch as th

    model = fitted_policy(seed, planning_dtype)
    policy = model.policy
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=seed)
    state = policy.make_planner_state(5)
    wall, cpu = [], []
    for i in range(warmup + actions):
        t, c = time.perf_counter(), time.process_time()
        action = policy.plan(th.as_tensor(obs[None]), state)[0].cpu().numpy()
        dt, dc = time.perf_counter() - t, time.process_time() - c
        if i >= warmup:
            wall.append(dt)
            cpu.append(dc)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
            state.reset()
    out = {"seconds_per_action": stats(wall), "cpu_seconds_per_action": stats(cpu), "per_action_seconds": wall,
           "per_action_cpu_seconds": cpu, "elites": model.dynamics_model.elite_idx.tolist()}
    return out


def bf16_plan_quality(seed: int, n_states: int) -> dict:
    """
    Cold-start plans from hard states (far from upright, where not every plan survives the horizon), planned in float32
    and in bfloat16 with the same random numbers, each scored by the float32 objective (400 particles, same noise).
    """
    import torch as th

    from sb3_mbrl.common.planning import evaluate_action_sequences

    model = fitted_policy(seed, None)
    policy = model.policy
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n_states):
        state = rng.uniform([-1.0, -1.0, -0.15, -1.0], [1.0, 1.0, 0.15, 1.0]).astype(np.float32)
        o = th.as_tensor(state[None])
        plans = []
        for dtype in (None, th.bfloat16):
            policy.autocast_dtype = dtype
            memory = policy.make_planner_state(6)  # the same stream and seed for both precisions
            policy.plan(o, memory)
            plans.append(memory.plans[0])
        policy.autocast_dtype = None
        gen = th.Generator().manual_seed(123)
        score = evaluate_action_sequences(policy.dynamics_model, o[0], th.stack(plans), n_particles=400,
                                          propagation="fixed", generator=gen)
        rows.append({"state": state.tolist(), "fp32_plan": float(score[0]), "bf16_plan": float(score[1]),
                     "first_action_abs_diff": float((plans[0][0] - plans[1][0]).abs().max())})
    fp32 = np.array([r["fp32_plan"] for r in rows])
    bf16 = np.array([r["bf16_plan"] for r in rows])
    return {"states": rows, "fp32_plan_score_mean": float(fp32.mean()), "bf16_plan_score_mean": float(bf16.mean()),
            "note": "expected return over the 15-step horizon (float32 model, 400 particles, same noise) of the plan "
                    "chosen in each precision from the same hard state, cold start, same planner random numbers"}


def stats(values: list[float]) -> dict:
    arr = np.asarray(values, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if arr.size > 1 else 0.0,
            "min": float(arr.min()), "median": float(np.median(arr)), "max": float(arr.max()), "n": int(arr.size)}


def report(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, values, errors = [], [], []
    for key, label in (("ours_fp32", "sb3-mbrl fp32"), ("ours_bf16", "sb3-mbrl bf16"), ("mbrl_lib", "mbrl-lib 0.2.0")):
        runs = result["runs"].get(key) or []
        if not runs:
            continue
        cpu = [t for r in runs for t in r["per_action_cpu_seconds"]]
        names.append(label)
        values.append(float(np.median(cpu)))
        errors.append(float(np.std(cpu)))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.bar(names, values, yerr=errors, color=["tab:blue", "tab:cyan", "tab:orange"][: len(names)])
    ax.set_ylabel("CPU seconds per action (median, 1 thread)")
    ax.set_title("PETS CEM planning, mbrl-lib cart-pole config\n(7x4x200 ensemble, pop 350, H 15, 5 iters, 20 particles)")
    for i, v in enumerate(values):
        ax.text(i, v, f"{v:.2f}s", ha="center", va="bottom")
    fig.tight_layout()
    fig.savefig(png, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--actions", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quality-states", type=int, default=20, help="states of the bf16 plan-quality check (0: skip)")
    parser.add_argument("--no-peer", action="store_true")
    parser.add_argument("--out", default=str(RESULTS / "pets_planning_time.json"))
    args = parser.parse_args()
    import torch as th

    th.set_num_threads(1)
    command = "OMP_NUM_THREADS=1 python benchmarks/pets_planning_time.py " + " ".join(sys.argv[1:])
    runs: dict[str, list] = {"ours_fp32": [], "ours_bf16": [], "mbrl_lib": []}
    peer_note = None
    for r in range(args.rounds):
        print(f"round {r}: ours fp32", flush=True)
        runs["ours_fp32"].append(time_ours(args.seed, None, args.actions, args.warmup))
        print(f"round {r}: ours bf16", flush=True)
        runs["ours_bf16"].append(time_ours(args.seed, "bfloat16", args.actions, args.warmup))
        if not args.no_peer:
            print(f"round {r}: mbrl-lib", flush=True)
            from _peer import run_peer

            peer = run_peer("mbrl_lib_pets.py", "--mode", "planning-time", "--actions", args.actions, "--warmup",
                            args.warmup, "--seed", args.seed, timeout=3600)
            if peer is None:
                peer_note = "mbrl-lib peer absent or failed: no peer column (see benchmarks/peers/README.md)"
            else:
                peer["per_action_cpu_seconds"] = peer.get("per_action_cpu_seconds") or [
                    peer["cpu_seconds_per_action"]["mean"]] * peer["seconds_per_action"]["n"]
                runs["mbrl_lib"].append(peer)
    bound = matmul_bound()
    fl_row = flops_per_row(4 + 1, 2 * 4, CONFIG["model_kwargs"]["hidden_sizes"])
    rows_per_action = 350 * 20 * 15 * 5
    flop_per_action = fl_row * rows_per_action

    def summary(key: str) -> dict | None:
        if not runs[key]:
            return None
        cpu = [t for r in runs[key] for t in r.get("per_action_cpu_seconds", [])]
        wall = [t for r in runs[key] for t in r.get("per_action_seconds", [])]
        out = {"cpu_seconds_per_action": stats(cpu), "wall_seconds_per_action": stats(wall),
               "gflops_per_s_cpu": flop_per_action / np.median(cpu) / 1e9}
        for dtype in ("float32", "bfloat16"):
            out[f"fraction_of_{dtype}_matmul_bound"] = out["gflops_per_s_cpu"] / bound[dtype]["gflops_per_s_cpu"]
        return out

    summaries = {key: summary(key) for key in runs}
    ratios = {}
    if summaries["mbrl_lib"] is not None:
        for key in ("ours_fp32", "ours_bf16"):
            peer_cpu = summaries["mbrl_lib"]["cpu_seconds_per_action"]["median"]
            peer_wall = summaries["mbrl_lib"]["wall_seconds_per_action"]["median"]
            ratios[f"mbrl_lib_over_{key}_cpu"] = peer_cpu / summaries[key]["cpu_seconds_per_action"]["median"]
            ratios[f"mbrl_lib_over_{key}_wall"] = peer_wall / summaries[key]["wall_seconds_per_action"]["median"]
    quality = bf16_plan_quality(args.seed, args.quality_states) if args.quality_states > 0 else None
    result = {
        "benchmark": "pets_planning_time", "command": command, "env": ENV_ID, "config": CONFIG,
        "model_rows_per_action": rows_per_action, "model_flops_per_row": fl_row, "model_flops_per_action": flop_per_action,
        "matmul_bound": bound, "summary": summaries, "speedup_vs_mbrl_lib": ratios, "bf16_plan_quality": quality,
        "peer_note": peer_note, "runs": runs, "machine": machine(),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    report(result, Path(args.out).with_suffix(".png"))
    print(json.dumps({"summary": summaries, "speedup_vs_mbrl_lib": ratios, "matmul_bound": bound}, indent=1))


if __name__ == "__main__":
    main()
