"""
Dynamics-model error after a mid-run change of the dynamics, with and without weighting recent data in the fit
(``model_fit_kwargs=dict(recency_half_life=H)``) or forgetting old data (``max_fit_transitions`` semantics), issue 19
part 4.

Data: one stream of Pendulum-v1 transitions under uniformly random actions (episodes of 200 steps), ``--steps`` in
all; at step ``--switch`` the gravity switches from 10 to ``--g-after`` (``env.unwrapped.g``). Every ``--refit-every``
steps the model is refitted, warm-started, on the data so far (``model.fit`` on the growing dataset, as the
model-learning callback does):

- ``all data``: every transition so far (today's default),
- ``recent 1000``: the most recent ``--recent`` transitions only (``ModelLearningCallback(max_fit_transitions=...)``),
- ``half-life H``: every transition, row ``i`` weighted ``0.5 ** (age_i / H)`` (``recency_half_life=H``).

Score after each refit: one-step RMSE of the elites' mean prediction (``propagation="mean"``) on 500 fresh transitions
(random actions, a separate seed) of the *current* dynamics, per state dimension over that dimension's std in the test
set, averaged over the dimensions; also on the pre-switch dynamics (g = 10), which shows what forgetting costs.
``N``: steps after the switch until the error is back within 1.5x (and 2x) of its level at the last refit before the
switch, and within 2x (3x) of the all-data fit's pre-switch level of the same seed (a level common to the variants:
forgetting raises a variant's own pre-switch error).

Usage::

    OMP_NUM_THREADS=1 python benchmarks/model_nonstationary.py [--seeds 0 1 2]

writes ``benchmarks/results/model_nonstationary.json`` and ``.png`` (``--report`` redoes the summary and the figure
from that JSON).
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


def collect(steps: int, switch: int | None, g_before: float, g_after: float, seed: int) -> dict[str, np.ndarray]:
    """``steps`` random-action transitions of Pendulum-v1, gravity ``g_after`` from step ``switch`` on."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1", g=g_before)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list] = {"obs": [], "actions": [], "next_obs": []}
    for t in range(steps):
        if switch is not None and t == switch:
            env.unwrapped.g = g_after  # type: ignore[attr-defined]
        action = env.action_space.sample()
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows["obs"].append(obs)
        rows["actions"].append(action)
        rows["next_obs"].append(next_obs)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}


def rmse(model, test: dict[str, np.ndarray]) -> float:
    pred = model.sample(test["obs"], test["actions"], propagation="mean", deterministic=True).next_obs
    pred = pred.detach().cpu().numpy()
    err = np.sqrt(((pred - test["next_obs"]) ** 2).mean(axis=0)) / test["next_obs"].std(axis=0)
    return float(err.mean())


def run_variant(name: str, data: dict, tests: dict, args: argparse.Namespace, seed: int) -> dict:
    import gymnasium as gym
    import torch as th

    from sb3_mbrl import EnsembleDynamicsModel

    env = gym.make("Pendulum-v1")
    th.manual_seed(seed)
    model = EnsembleDynamicsModel(
        env.observation_space, env.action_space, n_members=5, n_elites=3, hidden_sizes=(200, 200),
        learn_reward=False, reward_fn=lambda o, a, n: o.new_zeros(o.shape[0]), device="cpu",
    )
    gen = th.Generator().manual_seed(seed)
    fit_kwargs: dict = dict(max_epochs=args.epochs, max_steps=args.max_steps, patience=5, generator=gen)
    recent = None
    if name.startswith("recent"):
        recent = args.recent
    elif name.startswith("half-life"):
        fit_kwargs["recency_half_life"] = float(name.split()[-1])
    out: dict = {"steps": [], "err_current": [], "err_before": [], "err_after": [], "fit_s": []}
    for t in range(args.refit_every, args.steps + 1, args.refit_every):
        lo = 0 if recent is None else max(0, t - recent)
        batch = {k: v[lo:t] for k, v in data.items()}
        t0 = time.process_time()
        model.fit(batch["obs"], batch["actions"], batch["next_obs"], **fit_kwargs)
        out["fit_s"].append(time.process_time() - t0)
        before, after = rmse(model, tests["before"]), rmse(model, tests["after"])
        out["steps"].append(t)
        out["err_before"].append(before)
        out["err_after"].append(after)
        out["err_current"].append(before if t <= args.switch else after)
    return out


def summarise(run: dict, switch: int, reference: float | None = None) -> dict:
    """``reference``: the pre-switch error of the all-data fit of the same seed (today's model), a level common to
    every variant (None: this run's own)."""
    steps = np.asarray(run["steps"])
    cur = np.asarray(run["err_current"])
    pre = float(cur[steps == switch][0])
    ref = pre if reference is None else reference
    post = steps > switch

    def recovered(factor: float, level: float = pre) -> int | None:
        ok = post & (cur <= factor * level)
        return int(steps[ok][0] - switch) if ok.any() else None

    return {
        "pre_switch": pre,
        "right_after": float(cur[post][0]),
        "final": float(cur[-1]),
        "n_1.5x": recovered(1.5),
        "n_2x": recovered(2.0),
        "n_2x_ref": recovered(2.0, ref),
        "n_3x_ref": recovered(3.0, ref),
        "final_on_pre_switch_dynamics": float(run["err_before"][-1]),
        "fit_cpu_s": float(np.sum(run["fit_s"])),
    }


def report(result: dict, out: Path) -> None:
    variants = result["variants"]
    seeds = result["seeds"]
    print("| variant | before switch | right after | final | N (1.5x) | N (2x) | N (2x all-data pre) | "
          "N (3x all-data pre) | final on g=10 | fit CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    table = {}
    for v in variants:
        sums = []
        for s in seeds:
            ref = summarise(result["runs"][variants[0]][str(s)], result["args"]["switch"])["pre_switch"]
            sums.append(summarise(result["runs"][v][str(s)], result["args"]["switch"], ref))
        row = {k: [s[k] for s in sums] for k in sums[0]}
        table[v] = row

        def ns(vals: list) -> str:
            return "/".join(">" + str(result["args"]["steps"] - result["args"]["switch"]) if x is None else str(x)
                            for x in vals)

        print(f"| {v} | {np.mean(row['pre_switch']):.4f} | {np.mean(row['right_after']):.4f} | "
              f"{np.mean(row['final']):.4f} | {ns(row['n_1.5x'])} | {ns(row['n_2x'])} | {ns(row['n_2x_ref'])} | "
              f"{ns(row['n_3x_ref'])} | "
              f"{np.mean(row['final_on_pre_switch_dynamics']):.4f} | {np.mean(row['fit_cpu_s']):.1f} |")
    result["summary"] = table
    out.write_text(json.dumps(result, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, key, title in ((axes[0], "err_current", "current dynamics"),
                           (axes[1], "err_before", "pre-switch dynamics (g = 10)")):
        for v in variants:
            runs = [result["runs"][v][str(s)] for s in seeds]
            ax.plot(runs[0]["steps"], np.mean([r[key] for r in runs], axis=0), marker="o", ms=3, label=v)
        ax.axvline(result["args"]["switch"], color="k", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set_xlabel(f"env steps (gravity 10 -> {result['args']['g_after']:g} at the dotted line)")
        ax.set_title(f"one-step error on the {title}", fontsize=9)
    axes[0].set_ylabel(f"one-step RMSE / state std, mean of {len(seeds)} seeds")
    axes[0].legend(fontsize=8)
    fig.text(0.01, 0.005, f"{result['command']} | {result['machine']['platform']} | {result['date']}", fontsize=6)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(out.with_suffix(".png"), dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--switch", type=int, default=2000)
    parser.add_argument("--g-after", type=float, default=15.0)
    parser.add_argument("--refit-every", type=int, default=250)
    parser.add_argument("--recent", type=int, default=1000)
    parser.add_argument("--half-lives", type=float, nargs="+", default=[250.0, 500.0])
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--test-size", type=int, default=500)
    parser.add_argument("--out", type=Path, default=RESULTS / "model_nonstationary.json")
    parser.add_argument("--report", action="store_true", help="redo the summary and figure from --out")
    args = parser.parse_args()
    if args.report:
        report(json.loads(args.out.read_text()), args.out)
        return
    import torch as th

    th.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    variants = ["all data", f"recent {args.recent}"] + [f"half-life {h:g}" for h in args.half_lives]
    result: dict = {
        "command": f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')} python {' '.join(sys.argv)}",
        "machine": machine(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "seeds": args.seeds, "variants": variants, "runs": {v: {} for v in variants},
    }
    for seed in args.seeds:
        data = collect(args.steps, args.switch, 10.0, args.g_after, seed)
        tests = {"before": collect(args.test_size, None, 10.0, 10.0, 1000 + seed),
                 "after": collect(args.test_size, None, args.g_after, args.g_after, 1000 + seed)}
        for v in variants:
            result["runs"][v][str(seed)] = run_variant(v, data, tests, args, seed)
            print(seed, v, summarise(result["runs"][v][str(seed)], args.switch), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report(result, args.out)


if __name__ == "__main__":
    main()
