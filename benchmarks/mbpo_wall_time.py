"""
Time per env step of MBPO, ours vs mbrl-lib 0.2.0, on mbrl-lib's InvertedPendulum configuration, in one run.

Both run the same schedule (mbrl-lib's ``mbpo_inv_pendulum`` config): 5,000 initial exploration steps (not
counted), then per env step 10 SAC updates (256x256 nets, batch 256) on imagined data only (``real_ratio=0``), a
model fit every 250 steps (7 members of 4x200, 5 elites, batch 256, 20 % holdout, patience 5, lr 1e-3, weight
decay 1e-5) and 400 model rollouts per env step with rollout length 1. Timed: the ``--steps`` env steps after the
initial exploration, in CPU seconds of each single-threaded process (robust to other jobs on the machine; wall
seconds are recorded as well), split into SAC updates, model fits, model rollouts and the rest (env steps, actions,
buffer writes, evaluation).

Differences that cannot be removed: mbrl-lib's gymnasium 0.26 has ``InvertedPendulum-v4``, ours runs
``InvertedPendulum-v5`` (same 4-dim observation, 1-dim action, same MuJoCo model); mbrl-lib explores its first
5,000 steps with its untrained SAC policy, SB3 with uniform actions (``learning_starts``); mbrl-lib evaluates one
episode per 250-step epoch (its cost is in "other"), ours does not evaluate here.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/mbpo_wall_time.py --steps 1000

mbrl-lib runs as a subprocess of its own virtual environment (``benchmarks/peers/README.md``); without it that side
is skipped with a message. Results: ``benchmarks/results/mbpo_wall_time.json`` and ``.png``.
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

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

INITIAL = 5000
OURS_KWARGS = dict(
    learning_starts=INITIAL, epoch_length=250, model_train_freq=250, rollout_schedule=(1, 15, 1, 1),
    # mbrl-lib trains SAC on imagined rows only (real_data_ratio 0); MBPO refuses real_ratio=0 (a batch must hold a
    # real row): one real row in each batch of 256
    rollouts_per_step=400, gradient_steps=10, real_ratio=1 / 256,
    model_kwargs=dict(
        n_members=7, n_elites=5, hidden_sizes=(200, 200, 200, 200), learning_rate=1e-3, weight_decays=[1e-5] * 5
    ),
    model_fit_kwargs=dict(batch_size=256, holdout_ratio=0.2, patience=5), model_retain_epochs=1, batch_size=256,
    learning_rate=3e-4, gamma=0.99, tau=0.005,
)


class Bucket:
    """Accumulates CPU and wall seconds of the calls it wraps."""

    def __init__(self) -> None:
        self.cpu = 0.0
        self.wall = 0.0
        self.calls = 0
        self.active = False

    def wrap(self, owner: type, name: str) -> None:
        original = getattr(owner, name)
        bucket = self

        def timed(*args, **kwargs):
            if not bucket.active:
                return original(*args, **kwargs)
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                bucket.cpu += time.process_time() - c0
                bucket.wall += time.perf_counter() - t0
                bucket.calls += 1

        setattr(owner, name, timed)


def run_ours(steps: int, seed: int, policy: str = "MlpPolicy") -> dict:
    import torch as th

    from sb3_mbrl import MBPO
    from sb3_mbrl.common.callbacks import ImaginationCallback
    from sb3_mbrl.common.models import EnsembleDynamicsModel

    th.set_num_threads(1)
    buckets = {"sac_update": Bucket(), "model_fit": Bucket(), "model_rollout": Bucket()}
    originals = [(MBPO, "train"), (EnsembleDynamicsModel, "fit"), (ImaginationCallback, "imagine")]
    saved = [(owner, name, getattr(owner, name)) for owner, name in originals]
    for bucket, (owner, name) in zip(buckets.values(), originals, strict=True):
        bucket.wrap(owner, name)
    model = MBPO(policy, "InvertedPendulum-v5", seed=seed, **OURS_KWARGS)
    c0, t0 = time.process_time(), time.perf_counter()
    model.learn(INITIAL)  # exploration (uniform actions) and, at its last step, the first fit and rollouts
    initial = {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - t0}
    for b in buckets.values():
        b.active = True
    c0, t0 = time.process_time(), time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    for owner, name, original in saved:
        setattr(owner, name, original)
    parts = {k: {"cpu_s": b.cpu, "wall_s": b.wall, "calls": b.calls, "cpu_fraction": b.cpu / cpu}
             for k, b in buckets.items()}
    rest = cpu - sum(b.cpu for b in buckets.values())
    parts["other"] = {"cpu_s": rest, "cpu_fraction": rest / cpu}
    return {
        "library": "sb3_mbrl", "policy": policy, "env": "InvertedPendulum-v5", "env_steps": steps,
        "initial_exploration": initial,
        "cpu_s": cpu, "wall_s": wall, "cpu_s_per_env_step": cpu / steps, "wall_s_per_env_step": wall / steps,
        "breakdown": parts, "kwargs": {k: str(v) for k, v in OURS_KWARGS.items()},
    }


def run_mbrl_lib(steps: int, seed: int, timeout: float) -> dict | None:
    try:
        from _peer import run_peer
    except ImportError:
        print("benchmarks/_peer.py missing: skipping mbrl-lib", file=sys.stderr)
        return None
    out = run_peer("mbrl_lib_mbpo.py", "--steps", str(steps), "--seed", str(seed), "--silent", timeout=timeout)
    if out is None:
        return None
    loop_cpu = out["cpu_s_training_loop"]
    wall_loop = out["wall_s_training_loop"]
    parts = {}
    for key in ("sac_update", "model_fit", "model_rollout"):
        b = out["breakdown"][key]
        # the peer's buckets are wall seconds; its CPU split is estimated with the loop's CPU/wall ratio
        parts[key] = {"wall_s": b["seconds"], "calls": b["calls"], "cpu_s_est": b["seconds"] * loop_cpu / wall_loop,
                      "cpu_fraction": b["seconds"] / wall_loop}
    parts["other"] = {"cpu_fraction": 1.0 - sum(p["cpu_fraction"] for p in parts.values())}
    return {
        "library": "mbrl-lib 0.2.0", "env": out["config"]["env"], "env_steps": out["env_steps"], "cpu_s": loop_cpu,
        "wall_s": wall_loop, "cpu_s_per_env_step": out["cpu_seconds_per_env_step"],
        "wall_s_per_env_step": out["seconds_per_env_step"], "breakdown": parts, "raw": out,
    }


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("ours", "ours_ensemble_critic", "mbrl_lib") if results.get(n)]
    keys = ("sac_update", "model_fit", "model_rollout", "other")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, name in enumerate(names):
        bottom = 0.0
        per_step = results[name]["cpu_s_per_env_step"]
        for key, color in zip(keys, ("tab:blue", "tab:orange", "tab:green", "tab:gray"), strict=True):
            h = per_step * results[name]["breakdown"][key]["cpu_fraction"]
            ax.bar(i, h, bottom=bottom, color=color, label=key if i == 0 else None)
            bottom += h
        ax.text(i, bottom, f"{per_step * 1e3:.0f} ms", ha="center", va="bottom")
    ax.set_xticks(range(len(names)), [n.replace("_ensemble_critic", "\n(EnsembleCriticPolicy)") for n in names])
    ax.set_ylabel("CPU seconds per env step")
    ax.set_title("MBPO on InvertedPendulum, mbrl-lib's config, 1 thread")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--libs", nargs="+", default=["ours", "mbrl_lib"], choices=["ours", "mbrl_lib"])
    parser.add_argument("--timeout", type=float, default=3000.0, help="seconds for the mbrl-lib subprocess")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args()
    results: dict = {}
    if "ours" in args.libs:
        results["ours"] = run_ours(args.steps, args.seed)
        print(f"ours: {results['ours']['cpu_s_per_env_step'] * 1e3:.1f} CPU-ms per env step", flush=True)
        results["ours_ensemble_critic"] = run_ours(args.steps, args.seed, "EnsembleCriticPolicy")
        print(f"ours (EnsembleCriticPolicy): {results['ours_ensemble_critic']['cpu_s_per_env_step'] * 1e3:.1f} "
              "CPU-ms per env step", flush=True)
    if "mbrl_lib" in args.libs:
        results["mbrl_lib"] = run_mbrl_lib(args.steps, args.seed, args.timeout)
        if results["mbrl_lib"]:
            print(f"mbrl-lib: {results['mbrl_lib']['cpu_s_per_env_step'] * 1e3:.1f} CPU-ms per env step", flush=True)
    ratio = {}
    if results.get("mbrl_lib"):
        for name in ("ours", "ours_ensemble_critic"):
            if results.get(name):
                ratio[name] = results["mbrl_lib"]["cpu_s_per_env_step"] / results[name]["cpu_s_per_env_step"]
    import torch as th

    report = {
        "benchmark": "mbpo_wall_time",
        "command": "OMP_NUM_THREADS=1 python benchmarks/mbpo_wall_time.py " + " ".join(sys.argv[1:]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch": th.__version__,
                    "threads": 1, "loadavg_end": os.getloadavg()},
        "speedup_cpu_time_vs_mbrl_lib": ratio,
        "goal": ">= 2x faster per env step",
        "results": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mbpo_wall_time.json").write_text(json.dumps(report, indent=1))
    plot(results, args.out / "mbpo_wall_time.png")
    print(json.dumps({"speedup": ratio, **{k: {kk: vv for kk, vv in v.items() if kk not in ("raw", "kwargs")}
                                          for k, v in results.items() if v}}, indent=1))


if __name__ == "__main__":
    main()
