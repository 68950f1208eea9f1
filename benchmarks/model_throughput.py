"""
Dynamics-model throughput at HalfCheetah sizes: ours vs a per-member loop vs mbrl-lib 0.2.0's GaussianMLP.

7-member ensemble of 4 x 200 SiLU MLPs, 17-dim observations, 6-dim actions (inputs 23, outputs 17 + reward, mean
and log-variance). Measures, in one run on one torch thread:

- model train steps/s: one Adam step on the Gaussian NLL with a batch of 256 per member;
- rollout rows/s: one imagined step (``sample``, random elite per row) for 100k rows;
- ours again with ``autocast_dtype=torch.bfloat16`` (the ensemble's layers under ``torch.autocast``; off by default);
- achieved GFLOP/s against a bare batched fp32 matmul of the same shapes (``torch.bmm``, 7 x 256 x 200 x 200 for
  training, 5 x 20k x 200 x 200 for rollouts).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/model_throughput.py [--repeats 5] [--out benchmarks/results]

mbrl-lib runs as a subprocess of its own virtual environment (see ``benchmarks/peers/README.md``); without it
that column is skipped with a message.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))

from sb3_mbrl.common.models import EnsembleDynamicsModel  # noqa: E402

OBS, ACT, MEMBERS, ELITES, HIDDEN, LAYERS = 17, 6, 7, 5, 200, 4
BATCH, ROWS = 256, 100_000


def layer_sizes() -> list[tuple[int, int]]:
    sizes = [OBS + ACT] + [HIDDEN] * LAYERS + [2 * (OBS + 1)]
    return list(zip(sizes[:-1], sizes[1:], strict=True))


def train_flops() -> float:
    # forward + backward (twice the forward) for every member's batch
    return 3 * 2 * MEMBERS * BATCH * sum(i * o for i, o in layer_sizes())


def rollout_flops() -> float:
    # every row goes through one member, forward only
    return 2 * ROWS * sum(i * o for i, o in layer_sizes())


def timeit(fn, repeats: int, inner: int) -> list[float]:
    """Seconds per call, one value per repeat, in CPU time of this (single-threaded) process.

    CPU time is what is compared: on a shared machine wall time also counts the time the process waits for a core,
    while CPU time of a one-thread process is what the work costs (both are recorded by :func:`timed`)."""
    return [c for c, _ in timed(fn, repeats, inner)]


def timed(fn, repeats: int, inner: int) -> list[tuple[float, float]]:
    """(CPU seconds, wall seconds) per call, one pair per repeat, after one warm-up call."""
    fn()
    out = []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(inner):
            fn()
        out.append(((time.process_time() - c0) / inner, (time.perf_counter() - t0) / inner))
    return out


def ours(repeats: int, autocast_dtype: th.dtype | None = None) -> dict:
    box_o = spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    box_a = spaces.Box(-1, 1, (ACT,), np.float32)
    model = EnsembleDynamicsModel(box_o, box_a, n_members=MEMBERS, n_elites=ELITES, hidden_sizes=(HIDDEN,) * LAYERS,
                                  device="cpu", autocast_dtype=autocast_dtype)
    x = th.randn(MEMBERS, BATCH, OBS + ACT)
    y = th.randn(MEMBERS, BATCH, OBS + 1)

    def train_step():
        total, _ = model.loss(x, y)
        model.optimizer.zero_grad(set_to_none=True)
        total.backward()
        model.optimizer.step()

    obs = th.randn(ROWS, OBS)
    act = th.rand(ROWS, ACT) * 2 - 1

    def rollout():
        model.sample(obs, act, propagation="random")

    train, roll = timed(train_step, repeats, 20), timed(rollout, repeats, 1)
    return {"train_step_s": [c for c, _ in train], "rollout_s": [c for c, _ in roll],
            "train_step_wall_s": [w for _, w in train], "rollout_wall_s": [w for _, w in roll]}


class PerMemberLoop(nn.Module):
    """Reference: the same ensemble as a Python list of nn.Sequential members, evaluated one after another."""

    def __init__(self) -> None:
        super().__init__()
        sizes = [OBS + ACT] + [HIDDEN] * LAYERS + [2 * (OBS + 1)]
        self.members = nn.ModuleList()
        for _ in range(MEMBERS):
            layers: list[nn.Module] = []
            for i in range(len(sizes) - 1):
                layers.append(nn.Linear(sizes[i], sizes[i + 1]))
                if i < len(sizes) - 2:
                    layers.append(nn.SiLU())
            self.members.append(nn.Sequential(*layers))


def per_member(repeats: int) -> dict:
    model = PerMemberLoop()
    optimizer = th.optim.Adam(model.parameters(), lr=1e-3)
    x = th.randn(MEMBERS, BATCH, OBS + ACT)
    y = th.randn(MEMBERS, BATCH, OBS + 1)

    def train_step():
        loss = th.zeros(())
        for e, member in enumerate(model.members):
            out = member(x[e])
            mean, logvar = out[:, : OBS + 1], out[:, OBS + 1 :]
            loss = loss + (((mean - y[e]) ** 2) * th.exp(-logvar) + logvar).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    xr = th.randn(ROWS, OBS + ACT)

    @th.no_grad()
    def rollout():
        assign = th.randint(ELITES, (ROWS,))
        out = th.empty(ROWS, 2 * (OBS + 1))
        for e in range(ELITES):
            rows = assign == e
            out[rows] = model.members[e](xr[rows])
        mean, logvar = out[:, : OBS + 1], out[:, OBS + 1 :]
        return mean + th.exp(0.5 * logvar) * th.randn_like(mean)

    return {"train_step_s": timeit(train_step, repeats, 20), "rollout_s": timeit(rollout, repeats, 1)}


def bare_bmm(repeats: int) -> dict:
    """GFLOP/s of a bare fp32 batched matmul at the hidden-layer shapes."""
    a, b = th.randn(MEMBERS, BATCH, HIDDEN), th.randn(MEMBERS, HIDDEN, HIDDEN)
    t_train = min(timeit(lambda: th.bmm(a, b), repeats, 200))
    rows = ROWS // ELITES
    c = th.randn(ELITES, rows, HIDDEN)
    d = th.randn(ELITES, HIDDEN, HIDDEN)
    t_roll = min(timeit(lambda: th.bmm(c, d), repeats, 5))
    return {
        "train_shape_gflops": 2 * MEMBERS * BATCH * HIDDEN * HIDDEN / t_train / 1e9,
        "rollout_shape_gflops": 2 * ELITES * rows * HIDDEN * HIDDEN / t_roll / 1e9,
    }


def summarise(raw: dict) -> dict:
    train = statistics.median(raw["train_step_s"])
    roll = statistics.median(raw["rollout_s"])
    out = {
        "train_steps_per_s": 1.0 / train,
        "rollout_rows_per_s": ROWS / roll,
        "train_gflops": train_flops() / train / 1e9,
        "rollout_gflops": rollout_flops() / roll / 1e9,
        "raw": raw,
    }
    return out


def peer(repeats: int) -> dict | None:
    try:
        from _peer import run_peer
    except ImportError:
        print("benchmarks/_peer.py missing: skipping the mbrl-lib column", file=sys.stderr)
        return None
    out = run_peer("mbrl_lib_model.py", "--reps", str(repeats), timeout=1200)
    if out is None:
        return None
    # GaussianMLP.update (one Adam step) and sample_1d (random_model propagation): the same work as ours, in CPU
    # time as ours
    train = out["train_model_update"]["steps_per_cpu_s"]["mean"]
    rows = out["rollout_model_sample"]["rows_per_cpu_s"]["mean"]
    return {
        "train_steps_per_s": train,
        "rollout_rows_per_s": rows,
        "train_gflops": train_flops() * train / 1e9,
        "rollout_gflops": rollout_flops() * rows / ROWS / 1e9,
        "raw": out,
    }


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("ours", "ours_bf16", "per_member_loop", "mbrl_lib") if results.get(n)]
    colors = {"ours": "tab:blue", "ours_bf16": "tab:cyan", "per_member_loop": "tab:gray", "mbrl_lib": "tab:orange"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, title in zip(axes, ("train_steps_per_s", "rollout_rows_per_s"),
                              ("model train steps/CPU-s (batch 256/member)", "rollout rows/CPU-s (100k rows)"),
                              strict=True):
        bars = [(n, results[n][key]) for n in names]
        ax.bar([n for n, _ in bars], [v for _, v in bars], color=[colors[n] for n, _ in bars])
        for i, (_, v) in enumerate(bars):
            ax.text(i, v, f"{v:,.0f}", ha="center", va="bottom")
        ax.set_title(title)
    fig.suptitle("7 x 4x200 ensemble, HalfCheetah sizes, 1 CPU thread")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(0)
    results = {
        "ours": summarise(ours(args.repeats)),
        "ours_bf16": summarise(ours(args.repeats, th.bfloat16)),
        "per_member_loop": summarise(per_member(args.repeats)),
        "bare_bmm": bare_bmm(args.repeats),
    }
    results["mbrl_lib"] = peer(args.repeats)
    bound = results["bare_bmm"]
    for name in ("ours", "ours_bf16", "per_member_loop", "mbrl_lib"):
        if results.get(name):
            results[name]["train_fraction_of_bmm"] = results[name]["train_gflops"] / bound["train_shape_gflops"]
            results[name]["rollout_fraction_of_bmm"] = results[name]["rollout_gflops"] / bound["rollout_shape_gflops"]
    ratios = {}
    for other in ("per_member_loop", "mbrl_lib"):
        if results.get(other):
            ratios[f"train_vs_{other}"] = results["ours"]["train_steps_per_s"] / results[other]["train_steps_per_s"]
            ratios[f"rollout_vs_{other}"] = results["ours"]["rollout_rows_per_s"] / results[other]["rollout_rows_per_s"]
            ratios[f"bf16_train_vs_{other}"] = (
                results["ours_bf16"]["train_steps_per_s"] / results[other]["train_steps_per_s"]
            )
            ratios[f"bf16_rollout_vs_{other}"] = (
                results["ours_bf16"]["rollout_rows_per_s"] / results[other]["rollout_rows_per_s"]
            )
    report = {
        "benchmark": "model_throughput",
        "command": "OMP_NUM_THREADS=1 python benchmarks/model_throughput.py " + " ".join(sys.argv[1:]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
                    "torch": th.__version__, "threads": th.get_num_threads()},
        "shapes": {"obs": OBS, "act": ACT, "members": MEMBERS, "elites": ELITES, "hidden": [HIDDEN] * LAYERS,
                   "batch": BATCH, "rollout_rows": ROWS},
        "flops": {"train_step": train_flops(), "rollout": rollout_flops()},
        "results": results,
        "ratios": ratios,
        "timing": "CPU time of each single-threaded process (time.process_time), medians over repeats for ours and "
        "the loop, means for mbrl-lib; wall times are in raw",
        "loadavg": os.getloadavg(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "model_throughput.json").write_text(json.dumps(report, indent=2))
    plot(results, args.out / "model_throughput.png")
    print(json.dumps({"ratios": ratios, **{k: {kk: vv for kk, vv in v.items() if kk != "raw"}
                                          for k, v in results.items() if isinstance(v, dict)}}, indent=2))


if __name__ == "__main__":
    main()
