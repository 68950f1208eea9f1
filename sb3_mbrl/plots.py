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
"""

from __future__ import annotations

import argparse
import glob
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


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
        if not run_id[:1].isdigit() or not os.path.isfile(path):
            continue
        with np.load(path) as data:
            timesteps, results = data["timesteps"], data["results"]
        if len(timesteps) > 0:
            runs.append((np.asarray(timesteps, dtype=np.float64), results.reshape(len(timesteps), -1).mean(axis=1)))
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


@dataclass
class Trajectory:
    """One real episode: raw (unnormalised) states ``s_0 .. s_T`` and the model-space actions ``a_0 .. a_{T-1}``."""

    states: np.ndarray  # (T + 1, obs_dim)
    actions: np.ndarray  # (T, act_dim) for Box, (T,) for Discrete


def model_actions(agent: Any, actions: np.ndarray) -> np.ndarray:
    """Actions as the dynamics model was trained on them: SB3's off-policy algorithms store Box actions rescaled
    to [-1, 1] in their replay buffer; other actions are used as the env takes them."""
    from gymnasium import spaces
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    if isinstance(agent.action_space, spaces.Box):
        if isinstance(agent, OffPolicyAlgorithm):
            actions = agent.policy.scale_action(actions)
        return np.asarray(actions, dtype=np.float32)
    return np.asarray(actions).reshape(len(actions)).astype(np.int64)


def collect_trajectories(
    agent: Any, env: Any, n_episodes: int, max_steps: int = 1000, deterministic: bool = True
) -> list[Trajectory]:
    """
    Run the agent in a one-env VecEnv and record raw states and actions (``VecNormalize`` observations are
    given to the agent normalised, and recorded unnormalised, as the replay buffer stores them).

    :param max_steps: cap on the steps of each episode
    """
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    if env.num_envs != 1:
        raise ValueError(f"collect_trajectories needs a single env, got {env.num_envs}")
    vec_normalize = unwrap_vec_normalize(env)

    def raw(obs: np.ndarray) -> np.ndarray:
        return vec_normalize.get_original_obs() if vec_normalize is not None else obs

    def raw_terminal(obs: np.ndarray) -> np.ndarray:
        # VecNormalize normalises the terminal observation it puts in the info dict
        return vec_normalize.unnormalize_obs(obs) if vec_normalize is not None else obs

    trajectories = []
    obs = env.reset()
    for _ in range(n_episodes):
        states, actions = [np.asarray(raw(obs))[0].astype(np.float32)], []
        for _ in range(max_steps):
            action, _ = agent.predict(obs, deterministic=deterministic)
            obs, _, dones, infos = env.step(action)
            actions.append(model_actions(agent, action)[0])
            next_obs = raw_terminal(infos[0]["terminal_observation"]) if dones[0] else raw(obs)[0]
            states.append(np.asarray(next_obs).reshape(-1).astype(np.float32))
            if dones[0]:
                break
        else:
            obs = env.reset()
        trajectories.append(Trajectory(np.stack(states), np.stack(actions)))
    return trajectories


def open_loop_predictions(dynamics_model: Any, trajectory: Trajectory, starts: np.ndarray, horizon: int) -> np.ndarray:
    """
    Roll the model open loop from ``states[t]`` for every ``t`` in ``starts``, feeding the recorded actions
    ``a_t, a_{t+1}, ...`` (mean propagation).

    :return: ``(len(starts), horizon, obs_dim)`` predicted states; NaN where ``t + k`` runs past the episode
    """
    n_steps = len(trajectory.actions)
    obs = trajectory.states[starts]
    out = np.full((len(starts), horizon, obs.shape[1]), np.nan, dtype=np.float32)
    for k in range(horizon):
        valid = starts + k < n_steps
        if not valid.any():
            break
        action_idx = np.minimum(starts + k, n_steps - 1)
        sample = dynamics_model.sample(obs, trajectory.actions[action_idx], propagation="mean")
        obs = sample.next_obs.cpu().numpy()
        out[valid, k] = obs[valid]
    return out


def k_step_errors(dynamics_model: Any, trajectories: Sequence[Trajectory], horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Open-loop k-step prediction error, from every real state of every trajectory.

    :return: ``(horizon, obs_dim)`` RMSE of the predicted state after k = 1..horizon steps, in the data's units,
        and the ``(obs_dim,)`` standard deviation of the real states (to normalise)
    """
    squared, counts = None, None
    for traj in trajectories:
        n_steps = len(traj.actions)
        starts = np.arange(n_steps)
        pred = open_loop_predictions(dynamics_model, traj, starts, horizon)
        target_idx = starts[:, None] + np.arange(1, horizon + 1)[None, :]
        valid = target_idx <= n_steps
        target = traj.states[np.minimum(target_idx, n_steps)]
        err = np.where(valid[..., None], (pred - target) ** 2, 0.0)
        squared = err.sum(axis=0) if squared is None else squared + err.sum(axis=0)
        counts = valid.sum(axis=0) if counts is None else counts + valid.sum(axis=0)
    assert squared is not None and counts is not None
    rmse = np.sqrt(squared / np.maximum(counts, 1)[:, None])
    rmse[counts == 0] = np.nan
    state_std = np.concatenate([t.states for t in trajectories]).std(axis=0)
    return rmse, state_std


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
    args = parser.parse_args(argv)

    if args.what == "curves":
        output = args.output or os.path.join(args.folders[0], "learning_curves.png")
        found = plot_learning_curves(args.env, args.folders, args.algos, args.labels, output)
        for env_id, env_curves in found.items():
            for c in env_curves:
                print(f"{env_id:>24} {c.label:>16}: {c.mean[-1]:9.1f} +/- {c.std_error[-1]:.1f} at {int(c.timesteps[-1])} "
                      f"steps ({c.n_runs} run(s))")
    else:
        import torch as th

        th.set_num_threads(1)
        from sb3_mbrl.zoo import load_zoo_agent

        agent, env, log_path = load_zoo_agent(args.algo, args.env, args.folder, args.exp_id, args.load_best, args.seed)
        prefix = args.output or os.path.join(log_path, env_folder_name(args.env))
        result = plot_model_diagnostics(agent, env, prefix, args.episodes, args.horizon, args.dims, args.max_steps)
        env.close()
        for k in sorted({0, 4, 9, args.horizon - 1} & set(range(args.horizon))):
            print(f"k={k + 1:>3}: normalised RMSE {result['normalized_rmse'][k]:.4f}")


if __name__ == "__main__":
    main()
