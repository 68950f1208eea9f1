"""
MuZero on CartPole-v1 against SB3 DQN (rl-zoo3's tuned CartPole-v1 settings) and DynaDQN at equal env steps
(issue 17's target: mean >= 475 within 30,000 env steps and 45 CPU-minutes, >= 3 seeds, ahead of DQN and DynaDQN).

- ``muzero``: ``MuZero("MuZeroPolicy", "CartPole-v1", seed=k)``, the class defaults (25 simulations, 5 unroll steps,
  10-step value targets, batch 128, one update per env step);
- ``dqn``: SB3's DQN with rl-zoo3's ``dqn.yml`` CartPole-v1 entry (read from the installed rl_zoo3);
- ``dyna_dqn``: DynaDQN as ``benchmarks/dyna_dqn_cartpole.py`` runs it (the zoo's DQN settings, DynaDQN's own
  ``train_freq`` / ``gradient_steps`` and model settings).

Every ``--eval-freq`` env steps, 10 deterministic episodes on a separate env seeded ``seed + 10000`` (MuZero:
the most visited action of a search without root noise). Reported per run: the first evaluation >= 475, the step of
the third of the first three consecutive evaluations >= 475 (``dyna_dqn_cartpole.py``'s "solved"), whether every
later evaluation stays >= 475, the lowest evaluation after the first >= 475, and the CPU seconds of the process
(``time.process_time``, evaluations included). Results: ``benchmarks/results/muzero_cartpole.json`` and ``.png``
with the command and the machine; the JSON is rewritten after every run (``--append`` adds runs to it).

Run (one process, one torch thread; the runs one after another)::

    OMP_NUM_THREADS=1 python benchmarks/muzero_cartpole.py                       # 3 seeds x 3 methods, 30,000 steps
    OMP_NUM_THREADS=1 python benchmarks/muzero_cartpole.py --methods muzero --seeds 0 --steps 2500 --out /tmp/mz  # smoke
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

import torch as th

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import dyna_dqn_cartpole as ddc  # noqa: E402
from dreamer_states import machine  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from sb3_mbrl import MuZero  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
ENV_ID = "CartPole-v1"
SOLVED = 475.0
METHODS = ("muzero", "dqn", "dyna_dqn")


class CpuEval(ddc.PeriodicEval):
    """``dyna_dqn_cartpole.py``'s periodic evaluation, with the process's CPU seconds in every record."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.cpu_start = time.process_time()

    def _on_step(self) -> bool:
        n = len(self.records)
        keep_going = super()._on_step()
        if len(self.records) > n:
            self.records[-1]["cpu_s"] = time.process_time() - self.cpu_start
            r = self.records[-1]
            print(f"  {r['timesteps']} steps: {r['mean_return']:.1f} ({r['cpu_s']:.0f} CPU-s)", flush=True)
        return keep_going


def run_one(method: str, seed: int, steps: int, eval_freq: int, n_eval_episodes: int) -> dict[str, Any]:
    th.set_num_threads(1)
    ddc.TASK = ddc.Task(env_id=ENV_ID, solved=SOLVED)
    zoo = ddc.zoo_hyperparams()
    if method == "muzero":
        agent: Any = MuZero("MuZeroPolicy", ddc.TASK.make_env(seed), seed=seed, device="cpu")
    else:
        agent = ddc.make_agent(method, seed, zoo, {})
    callback = CpuEval(ddc.TASK.make_env(seed + 10_000), eval_freq, n_eval_episodes)
    agent.learn(total_timesteps=steps, callback=callback)
    curve = callback.records
    first = next((r["timesteps"] for r in curve if r["mean_return"] >= SOLVED), None)
    after = [r["mean_return"] for r in curve if first is not None and r["timesteps"] >= first]
    at_30k = [r for r in curve if r["timesteps"] <= 30_000]
    return dict(
        method=method,
        seed=seed,
        first_at_475=first,
        solved_3_consecutive=ddc.steps_to_solve(curve),
        stays_at_475_after_first=bool(after) and min(after) >= SOLVED,
        lowest_after_first=min(after) if after else None,
        final=curve[-1]["mean_return"] if curve else None,
        cpu_s_to_first_475=next((r["cpu_s"] for r in curve if r["mean_return"] >= SOLVED), None),
        cpu_s_at_30k=at_30k[-1]["cpu_s"] if at_30k else None,
        total_cpu_s=curve[-1]["cpu_s"] if curve else None,
        total_updates=int(agent._n_updates),
        curve=curve,
    )


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, method in enumerate(METHODS):
        for run in (r for r in report["runs"] if r["method"] == method):
            c = run["curve"]
            ax.plot([r["timesteps"] for r in c], [r["mean_return"] for r in c], color=f"C{i}", alpha=0.8, lw=1.3,
                    label=f"{method} seed {run['seed']}")
    ax.axhline(SOLVED, color="grey", ls="--", lw=1, label="475")
    ax.set(xlabel="env steps", ylabel="mean return, 10 deterministic episodes", title=f"{ENV_ID}: MuZero vs DQN / DynaDQN")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summarise(report: dict[str, Any]) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for method in METHODS:
        runs = [r for r in report["runs"] if r["method"] == method]
        if not runs:
            continue
        summary[method] = dict(
            seeds=[r["seed"] for r in runs],
            first_at_475=[r["first_at_475"] for r in runs],
            median_first_at_475=ddc.median_steps([r["first_at_475"] for r in runs]),
            solved_3_consecutive=[r["solved_3_consecutive"] for r in runs],
            stays_at_475_after_first=[r["stays_at_475_after_first"] for r in runs],
            final=[r["final"] for r in runs],
            cpu_min_at_30k=[round(r["cpu_s_at_30k"] / 60, 1) if r["cpu_s_at_30k"] else None for r in runs],
        )
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--eval-freq", type=int, default=2500)
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=RESULTS / "muzero_cartpole", help="output path without extension")
    parser.add_argument("--append", action="store_true", help="add the runs to those of an earlier --out JSON")
    args = parser.parse_args()
    th.set_num_threads(1)
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python benchmarks/muzero_cartpole.py " + \
        " ".join(sys.argv[1:])
    report: dict[str, Any] = dict(benchmark="muzero_cartpole", env=ENV_ID, commands=[], runs=[],
                                  settings=dict(steps=args.steps, eval_freq=args.eval_freq,
                                                n_eval_episodes=args.n_eval_episodes, eval_env_seed="seed + 10000",
                                                zoo_dqn=None))
    out = args.out.with_suffix(".json")
    if args.append and out.is_file():
        report = json.loads(out.read_text())
    report["commands"].append(dict(command=command, machine=machine(),
                                   date=datetime.datetime.now().isoformat(timespec="seconds")))
    ddc.TASK = ddc.Task(env_id=ENV_ID, solved=SOLVED)
    report["settings"]["zoo_dqn"] = {k: repr(v) for k, v in ddc.zoo_hyperparams().items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    for method in args.methods:
        for seed in args.seeds:
            print(f"{method} seed {seed}", flush=True)
            run = run_one(method, seed, args.steps, args.eval_freq, args.n_eval_episodes)
            run["command"] = command
            report["runs"] = [r for r in report["runs"] if (r["method"], r["seed"]) != (method, seed)] + [run]
            report["summary"] = summarise(report)
            out.write_text(json.dumps(report, indent=1))
            plot(report, args.out.with_suffix(".png"))
            print(f"{method} seed {seed}: first >= 475 at {run['first_at_475']}, stays: {run['stays_at_475_after_first']}, "
                  f"final {run['final']:.1f}, {run['total_cpu_s']:.0f} CPU-s", flush=True)
    print(json.dumps(report["summary"], indent=1))


if __name__ == "__main__":
    main()
