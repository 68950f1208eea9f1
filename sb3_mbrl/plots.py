"""
Plots of sb3-mbrl runs, written as PNG files (matplotlib, Agg backend: no display needed).

``sb3-mbrl plot curves``
    Learning curves from rl-zoo3 log folders (``<folder>/<algo>/<env>_<id>/evaluations.npz``, written by
    ``sb3-mbrl train``): for each algorithm the mean deterministic evaluation return over runs (seeds), with the
    standard error as a band, so MBPO can be read against the SAC baseline trained with ``sb3-mbrl train --algo
    sac``. rl-zoo3's own ``all_plots`` does the same aggregation but needs seaborn and scipy (not rl-zoo3
    dependencies) and only shows figures, hence this small reader.

``sb3-mbrl plot model``
    Diagnostics of a saved agent's ``dynamics_model`` (MBPO, DynaDQN, a TD3 with the model blocks): real
    trajectories are collected with the agent in its env, then the model is rolled open loop from every real
    state with the recorded actions (``propagation="mean"``: the mean of the elites' mean predictions) and
    compared with what really happened:

    - ``*_model_error.png``: k-step prediction error against the horizon k (RMSE per state dimension divided by
      that dimension's standard deviation in the data, averaged over dimensions, and per chosen dimension);
    - ``*_model_rollouts.png``: real trajectories and imagined segments branched every ``horizon`` steps, for the
      chosen state dimensions (``--dims 0 1``).

``sb3-mbrl plot diagnose RUN_FOLDER``
    One multi-panel ``diagnostics.png`` of a run trained with
    :class:`~sb3_mbrl.common.diagnostics.DiagnosticsCallback`, from its SB3 ``progress.csv`` (and rl-zoo3's
    ``evaluations.npz``): learning curve, Q estimate vs Monte-Carlo return, model errors, entropy, critic loss on
    real vs imagined rows, imagined pool (``docs/diagnostics.md``).
"""

from __future__ import annotations

import argparse
import glob
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_mbrl.common.trajectories import (  # noqa: F401 (re-exported: they lived here first)
    Trajectory,
    collect_trajectories,
    k_step_errors,
    model_actions,
    open_loop_predictions,
)
from sb3_mbrl.zoo_registry import load_zoo_agent


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as err:
        raise SystemExit("sb3-mbrl plot needs matplotlib: pip install matplotlib (or the extra sb3-mbrl[plots])") from err

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


# ---------------------------------------------------------------------------------------------------- curves


@dataclass
class Curve:
    """Evaluation returns of one algorithm on one env, aggregated over runs."""

    label: str
    timesteps: np.ndarray
    mean: np.ndarray
    std_error: np.ndarray
    n_runs: int


def env_folder_name(env_id: str) -> str:
    """rl-zoo3's folder name for an env id (``sb3_mbrl/DynaMaze-v0`` -> ``sb3_mbrl-DynaMaze-v0``)."""
    return env_id.replace("/", "-")


def load_evaluations(folder: str, algo: str, env_id: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """
    Evaluation curves of every run of ``algo`` on ``env_id`` in an rl-zoo3 log folder.

    :return: one ``(timesteps, mean return per evaluation)`` pair per run that has at least one evaluation
    """
    prefix = env_folder_name(env_id) + "_"
    runs = []
    for run_dir in sorted(glob.glob(os.path.join(glob.escape(folder), algo, glob.escape(prefix) + "*"))):
        run_id = os.path.basename(run_dir)[len(prefix) :]
        path = os.path.join(run_dir, "evaluations.npz")
        if not run_id[:1].isdigit():
            continue
        if not os.path.isfile(path):
            warnings.warn(
                f"{run_dir} has no evaluations.npz: the run is left out of the curves (train it with --eval-freq N, "
                "or with an EvalCallback, to record evaluations)"
            )
            continue
        with np.load(path) as data:
            timesteps, results = data["timesteps"], data["results"]
        if len(timesteps) > 0:
            runs.append((np.asarray(timesteps, dtype=np.float64), results.reshape(len(timesteps), -1).mean(axis=1)))
        else:
            warnings.warn(f"{path} holds no evaluation (the run ended before its first one): left out of the curves")
    return runs


def aggregate(runs: Sequence[tuple[np.ndarray, np.ndarray]], label: str) -> Curve:
    """
    Mean and standard error over runs, on the evaluation steps of the run with the fewest evaluations inside the
    range all runs cover (runs evaluated at other steps are linearly interpolated).
    """
    if not runs:
        raise ValueError(f"No runs to aggregate for {label}")
    start = max(t[0] for t, _ in runs)
    end = min(t[-1] for t, _ in runs)
    grid = min((t[(t >= start) & (t <= end)] for t, _ in runs), key=len)
    values = np.stack([np.interp(grid, t, v) for t, v in runs])
    std_error = values.std(axis=0) / np.sqrt(len(runs)) if len(runs) > 1 else np.zeros(len(grid))
    return Curve(label, grid, values.mean(axis=0), std_error, len(runs))


def algorithms_in(folder: str, env_id: str) -> list[str]:
    """Algorithms of an rl-zoo3 log folder that have evaluated runs on ``env_id``."""
    if not os.path.isdir(folder):
        return []
    return sorted(a for a in os.listdir(folder) if load_evaluations(folder, a, env_id))


def plot_learning_curves(
    env_ids: Sequence[str],
    folders: Sequence[str] = ("logs",),
    algos: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
    output: str = "learning_curves.png",
) -> dict[str, list[Curve]]:
    """
    One subplot per env: each algorithm's evaluation return (mean over runs, standard error band).

    :param env_ids: Gymnasium ids
    :param folders: rl-zoo3 log folders (``-f`` of ``train``)
    :param algos: algorithms to draw (default: every algorithm with evaluated runs on the env)
    :param labels: one label per folder (default: the folder paths, shown only when there are several)
    :param output: PNG file
    :return: the drawn curves by env id
    """
    plt = _pyplot()
    labels = list(labels) if labels is not None else list(folders)
    if len(labels) != len(folders):
        raise ValueError(f"{len(folders)} folders but {len(labels)} labels")
    fig, axes = plt.subplots(1, len(env_ids), figsize=(6 * len(env_ids), 4.5), squeeze=False)
    curves: dict[str, list[Curve]] = {}
    for ax, env_id in zip(axes[0], env_ids, strict=True):
        curves[env_id] = []
        for folder, folder_label in zip(folders, labels, strict=True):
            for algo in algos if algos is not None else algorithms_in(folder, env_id):
                runs = load_evaluations(folder, algo, env_id)
                if not runs:
                    continue
                name = algo.upper() if len(folders) == 1 else f"{algo.upper()} ({folder_label})"
                curve = aggregate(runs, name)
                curves[env_id].append(curve)
                line = ax.plot(curve.timesteps, curve.mean, label=f"{name}, {curve.n_runs} run(s)", linewidth=2)
                ax.fill_between(
                    curve.timesteps, curve.mean - curve.std_error, curve.mean + curve.std_error,
                    color=line[0].get_color(), alpha=0.25,
                )
        ax.set_title(env_id)
        ax.set_xlabel("Env steps")
        ax.set_ylabel("Evaluation return")
        ax.grid(alpha=0.3)
        if curves[env_id]:
            ax.legend()
        else:
            ax.text(0.5, 0.5, "no evaluations.npz found", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    _save(fig, output)
    plt.close(fig)
    return curves


def _save(fig: Any, output: str) -> None:
    directory = os.path.dirname(output)
    if directory:
        os.makedirs(directory, exist_ok=True)
    fig.savefig(output, dpi=100)
    print(f"Saved {output}")


# ---------------------------------------------------------------------------------------------------- model


def plot_model_diagnostics(
    agent: Any,
    env: Any,
    output_prefix: str,
    n_episodes: int = 3,
    horizon: int = 20,
    dims: Sequence[int] = (0, 1),
    max_steps: int = 1000,
) -> dict[str, Any]:
    """
    Write ``<output_prefix>_model_error.png`` and ``<output_prefix>_model_rollouts.png`` for an agent with a
    ``dynamics_model``.

    :return: ``rmse`` ``(horizon, obs_dim)``, ``normalized_rmse`` ``(horizon,)`` and the output files
    """
    plt = _pyplot()
    dynamics_model = getattr(agent, "dynamics_model", None)
    if dynamics_model is None or not hasattr(dynamics_model, "sample"):
        raise ValueError(f"{type(agent).__name__} has no `dynamics_model` to diagnose (MBPO, DynaDQN, PETS have one)")
    trajectories = collect_trajectories(agent, env, n_episodes, max_steps=max_steps)
    obs_dim = trajectories[0].states.shape[1]
    dims = [d for d in dims if 0 <= d < obs_dim] or [0]
    rmse, state_std = k_step_errors(dynamics_model, trajectories, horizon)
    scale = np.where(state_std > 1e-8, state_std, 1.0)
    normalized = (rmse / scale).mean(axis=1)
    ks = np.arange(1, horizon + 1)

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ax.plot(ks, normalized, "k-", linewidth=2.5, label="all dims (RMSE / state std)")
    for d in dims:
        ax.plot(ks, rmse[:, d] / scale[d], "--", label=f"dim {d}")
    ax.set_xlabel("Open-loop horizon k (steps)")
    ax.set_ylabel("k-step prediction error (RMSE / std)")
    ax.set_title(f"{type(agent).__name__} dynamics model, {sum(len(t.actions) for t in trajectories)} real steps")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    error_file = f"{output_prefix}_model_error.png"
    _save(fig, error_file)
    plt.close(fig)

    traj = trajectories[0]
    n_steps = len(traj.actions)
    starts = np.arange(0, n_steps, horizon)
    pred = open_loop_predictions(dynamics_model, traj, starts, horizon)
    fig, axes = plt.subplots(len(dims), 1, figsize=(8, 2.6 * len(dims)), sharex=True, squeeze=False)
    for ax, d in zip(axes[:, 0], dims, strict=True):
        ax.plot(np.arange(n_steps + 1), traj.states[:, d], "k-", linewidth=1.5, label="real")
        for i, t in enumerate(starts):
            seg = np.concatenate([traj.states[t : t + 1, d], pred[i, :, d]])
            steps = t + np.arange(len(seg))
            ax.plot(steps, seg, "-", color="tab:orange", alpha=0.9, label="imagined (open loop)" if i == 0 else None)
        ax.set_ylabel(f"state dim {d}")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best")
    axes[0, 0].set_title(f"Real vs imagined: segments of {horizon} steps branched from real states")
    axes[-1, 0].set_xlabel("Step in episode")
    fig.tight_layout()
    rollout_file = f"{output_prefix}_model_rollouts.png"
    _save(fig, rollout_file)
    plt.close(fig)
    return {"rmse": rmse, "normalized_rmse": normalized, "files": [error_file, rollout_file]}


# ---------------------------------------------------------------------------------------------------- diagnose


def read_progress_csv(path: str) -> dict[str, np.ndarray]:
    """
    Columns of an SB3 ``progress.csv`` as float arrays (empty cells and non-numbers: NaN).

    :param path: the CSV file
    """
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    columns: dict[str, np.ndarray] = {}
    for key in rows[0].keys() if rows else []:
        values = []
        for row in rows:
            try:
                values.append(float(row.get(key) or "nan"))
            except ValueError:
                values.append(float("nan"))
        columns[key] = np.asarray(values, dtype=np.float64)
    return columns


# panel title, y label, (column, label) pairs, log scale
DIAGNOSE_PANELS: list[tuple[str, str, list[tuple[str, str]], bool]] = [
    ("Q estimate vs Monte-Carlo return (real start states)", "return", [
        ("diagnostics/q_estimate", "Q (mean over critics)"), ("diagnostics/q_estimate_min", "Q (min over critics)"),
        ("diagnostics/mc_return", "MC return"), ("diagnostics/mc_return_soft", "MC return + entropy bonus (soft)"),
        ("diagnostics/q_bound", "bound: largest reward at every step"),
    ], False),
    ("Model error on the policy's trajectories", "RMSE / state std", [
        ("diagnostics/model_one_step_error", "one-step"), ("diagnostics/model_k_step_error", "k-step open loop"),
        ("diagnostics/model_disagreement", "ensemble disagreement"),
    ], True),
    ("Model reward on the policy's trajectories", "reward", [
        ("diagnostics/model_reward_real_mean", "real reward (mean)"),
        ("diagnostics/model_reward_pred_mean", "imagined reward (mean)"),
        ("diagnostics/model_reward_error", "mean abs error"),
    ], False),
    ("Entropy coefficient and entropy", "value", [
        ("diagnostics/ent_coef", "entropy coef"), ("diagnostics/entropy", "entropy estimate"),
        ("diagnostics/target_entropy", "target entropy"),
    ], False),
    ("Critic TD loss", "loss", [
        ("diagnostics/critic_loss_real", "real rows"), ("diagnostics/critic_loss_imagined", "imagined rows"),
    ], True),
    ("Imagined pool", "env steps", [
        ("diagnostics/imagined_age_mean", "age (mean)"), ("diagnostics/imagined_age_max", "age (max)"),
    ], False),
    ("Last imagination", "fraction of rollouts", [
        ("diagnostics/imagined_terminated_rollouts_frac", "cut by termination"),
        ("diagnostics/imagined_nan_rollouts_frac", "dropped (NaN)"),
    ], False),
]


def plot_run_diagnostics(run_folder: str, output: str | None = None) -> dict[str, list[str]]:
    """
    One multi-panel PNG of a run's training diagnostics, from its SB3 ``progress.csv`` (the
    :class:`~sb3_mbrl.common.diagnostics.DiagnosticsCallback` keys) and ``evaluations.npz`` (rl-zoo3's
    ``EvalCallback``), so that a collapse can be read off one picture: the learning curve, Q estimate vs Monte-Carlo
    return, model errors, entropy, critic loss on real vs imagined rows, and the imagined pool. Missing columns are
    skipped with a note.

    :param run_folder: folder with ``progress.csv`` and/or ``evaluations.npz``
    :param output: PNG file (default: ``<run_folder>/diagnostics.png``)
    :return: ``drawn`` and ``missing`` column names
    """
    plt = _pyplot()
    csv_path = os.path.join(run_folder, "progress.csv")
    eval_path = os.path.join(run_folder, "evaluations.npz")
    columns = read_progress_csv(csv_path) if os.path.isfile(csv_path) else {}
    if not columns and not os.path.isfile(eval_path):
        raise FileNotFoundError(f"No progress.csv or evaluations.npz in {run_folder}")
    drawn: list[str] = []
    missing: list[str] = []

    def x_for(key: str) -> np.ndarray | None:
        step_key = "diagnostics/timesteps" if key.startswith("diagnostics/") else "time/total_timesteps"
        return columns.get(step_key, columns.get("time/total_timesteps"))

    def draw(ax: Any, key: str, label: str) -> bool:
        y, x = columns.get(key), x_for(key)
        if y is None or x is None:
            missing.append(key)
            return False
        ok = np.isfinite(y) & np.isfinite(x)
        if not ok.any():
            missing.append(key)
            return False
        ax.plot(x[ok], y[ok], ".-", label=label)
        drawn.append(key)
        return True

    n_panels = 1 + len(DIAGNOSE_PANELS)
    n_cols = 2
    fig, axes = plt.subplots((n_panels + 1) // n_cols, n_cols, figsize=(13, 3.2 * ((n_panels + 1) // n_cols)),
                             sharex=True, squeeze=False)
    flat = list(axes.reshape(-1))
    ax = flat[0]
    any_curve = False
    if os.path.isfile(eval_path):
        with np.load(eval_path) as data:
            timesteps, results = data["timesteps"], data["results"]
        if len(timesteps):
            ax.plot(timesteps, results.reshape(len(timesteps), -1).mean(axis=1), "k.-", label="evaluation return")
            drawn.append("evaluations.npz")
            any_curve = True
    for key, label in (("eval/mean_reward", "eval/mean_reward"), ("rollout/ep_rew_mean", "training episodes")):
        if key == "eval/mean_reward" and any_curve:
            continue  # the same numbers as evaluations.npz
        any_curve = draw(ax, key, label) or any_curve
    ax.set_title("Learning curve")
    ax.set_ylabel("episode return")
    panels = [(ax, any_curve)]
    for ax, (title, ylabel, keys, log_scale) in zip(flat[1:], DIAGNOSE_PANELS, strict=False):
        found = [draw(ax, key, label) for key, label in keys]
        if any(found) and log_scale:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_ylabel(ylabel)
        panels.append((ax, any(found)))
    for ax, has_curve in panels:
        ax.grid(alpha=0.3)
        if has_curve:
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no data in this run", ha="center", va="center", transform=ax.transAxes)
    for ax in flat[len(panels):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("Env steps")
        ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(f"Training diagnostics: {os.path.abspath(run_folder)}", fontsize=10)
    fig.tight_layout()
    output = output or os.path.join(run_folder, "diagnostics.png")
    _save(fig, output)
    plt.close(fig)
    if missing:
        print(f"Skipped (not in this run): {', '.join(missing)}")
    return {"drawn": drawn, "missing": missing}


# ---------------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="sb3-mbrl plot", description="Plots of sb3-mbrl runs (PNG files)")
    sub = parser.add_subparsers(dest="what", required=True)

    curves = sub.add_parser("curves", help="learning curves from rl-zoo3 log folders (evaluations.npz)")
    curves.add_argument("-e", "--env", nargs="+", default=["Pendulum-v1"], help="env id(s), one subplot each")
    curves.add_argument("-f", "--folders", nargs="+", default=["logs"], help="rl-zoo3 log folders")
    curves.add_argument("-a", "--algos", nargs="+", default=None, help="algorithms (default: all found)")
    curves.add_argument("-l", "--labels", nargs="+", default=None, help="one label per folder")
    curves.add_argument("-o", "--output", default=None, help="PNG file (default: <first folder>/learning_curves.png)")

    model = sub.add_parser("model", help="k-step error and imagined vs real trajectories of a saved agent's model")
    model.add_argument("--algo", default="mbpo")
    model.add_argument("--env", default="Pendulum-v1")
    model.add_argument("-f", "--folder", default="logs", help="rl-zoo3 log folder")
    model.add_argument("--exp-id", type=int, default=0, help="run id (0: latest)")
    model.add_argument("--load-best", action="store_true", help="use best_model.zip instead of the final model")
    model.add_argument("--episodes", type=int, default=3, help="real episodes collected with the agent")
    model.add_argument("--max-steps", type=int, default=1000, help="cap on the steps of each episode")
    model.add_argument("--horizon", type=int, default=20, help="open-loop horizon")
    model.add_argument("--dims", type=int, nargs="+", default=[0, 1], help="state dimensions to draw")
    model.add_argument("--seed", type=int, default=0)
    model.add_argument("-o", "--output", default=None, help="output prefix (default: <run folder>/<env>)")
    diagnose = sub.add_parser(
        "diagnose", help="training diagnostics of one run (progress.csv with DiagnosticsCallback keys, evaluations.npz)"
    )
    diagnose.add_argument("run_folder", help="the run's folder (progress.csv and/or evaluations.npz)")
    diagnose.add_argument("-o", "--output", default=None, help="PNG file (default: <run folder>/diagnostics.png)")
    args = parser.parse_args(argv)

    if args.what == "curves":
        output = args.output or os.path.join(args.folders[0], "learning_curves.png")
        found = plot_learning_curves(args.env, args.folders, args.algos, args.labels, output)
        for env_id, env_curves in found.items():
            for c in env_curves:
                print(f"{env_id:>24} {c.label:>16}: {c.mean[-1]:9.1f} +/- {c.std_error[-1]:.1f} at {int(c.timesteps[-1])} "
                      f"steps ({c.n_runs} run(s))")
    elif args.what == "diagnose":
        plot_run_diagnostics(args.run_folder, args.output)
    else:
        import torch as th

        th.set_num_threads(1)
        agent, env, log_path = load_zoo_agent(args.algo, args.env, args.folder, args.exp_id, args.load_best, args.seed)
        prefix = args.output or os.path.join(log_path, env_folder_name(args.env))
        result = plot_model_diagnostics(agent, env, prefix, args.episodes, args.horizon, args.dims, args.max_steps)
        env.close()
        for k in sorted({0, 4, 9, args.horizon - 1} & set(range(args.horizon))):
            print(f"k={k + 1:>3}: normalised RMSE {result['normalized_rmse'][k]:.4f}")


if __name__ == "__main__":
    main()
