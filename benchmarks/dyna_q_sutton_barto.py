"""
Reproduce Figures 8.2, 8.4 and 8.5 of Sutton & Barto (2018), "Reinforcement Learning: An Introduction", chapter 8,
with ``sb3_mbrl.DynaQ``.

- Figure 8.2: Dyna Maze, steps per episode over 50 episodes for n = 0, 5, 50 planning steps
  (book settings: alpha = 0.1, epsilon = 0.1, gamma = 0.95, 30 runs).
- Figure 8.4: Blocking Maze, cumulative reward over 3000 steps (change at 1000), Dyna-Q vs Dyna-Q+.
- Figure 8.5: Shortcut Maze, cumulative reward over 6000 steps (change at 3000), Dyna-Q vs Dyna-Q+.
- A sweep over kappa, alpha and n for the two changing mazes (the book does not give them for Figures 8.4 and 8.5).

Writes ``benchmarks/results/dyna_q_sutton_barto.json`` and ``.png``. Usage::

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/dyna_q_sutton_barto.py
    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/dyna_q_sutton_barto.py --quick   # a smoke run, a few seconds
"""

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes

import sb3_mbrl
from sb3_mbrl import DynaQ
from sb3_mbrl.common.envs import BlockingMaze, DynaMaze, ShortcutMaze

RESULTS_DIR = Path(__file__).resolve().parent / "results"
BOOK = dict(learning_rate=0.1, gamma=0.95, exploration_initial_eps=0.1, exploration_final_eps=0.1)


class RecordRewards(BaseCallback):
    """Keeps the reward of every env step."""

    def __init__(self, n_steps: int):
        super().__init__()
        self.rewards = np.zeros(n_steps)

    def _on_step(self) -> bool:
        self.rewards[self.num_timesteps - 1] = self.locals["rewards"][0]
        return True


def dyna_maze_curves(n_values: list[int], n_runs: int, n_episodes: int) -> dict:
    """Figure 8.2: steps per episode, averaged over runs."""
    curves = {}
    for n in n_values:
        start = time.process_time()
        lengths = np.zeros((n_runs, n_episodes))
        for seed in range(n_runs):
            model = DynaQ(env=DynaMaze(), n_planning_steps=n, seed=seed, **BOOK)
            model.learn(10**7, callback=StopTrainingOnMaxEpisodes(n_episodes))
            lengths[seed] = [info["l"] for info in model.ep_info_buffer][:n_episodes]
        curves[str(n)] = dict(
            mean_steps_per_episode=lengths.mean(axis=0).round(2).tolist(),
            std_steps_per_episode=lengths.std(axis=0).round(2).tolist(),
            cpu_seconds=round(time.process_time() - start, 2),
        )
        means = [round(float(lengths[:, i].mean()), 1) for i in (0, 1, 4, 9, n_episodes - 1)]
        print(f"Dyna Maze n={n}: mean steps in episodes 1/2/5/10/{n_episodes} = {means}")
    return curves


def cumulative_rewards(maze_cls, n_steps: int, change_step: int, n_runs: int, seed_offset: int = 0, **kwargs) -> np.ndarray:
    """Cumulative reward per step, one row per run."""
    rows = []
    for seed in range(seed_offset, seed_offset + n_runs):
        model = DynaQ(env=maze_cls(change_step=change_step), seed=seed, **kwargs)
        recorder = RecordRewards(n_steps)
        model.learn(n_steps, callback=recorder)
        rows.append(np.cumsum(recorder.rewards))
    return np.array(rows)


def changing_maze_curves(name: str, maze_cls, n_steps: int, change_step: int, n_runs: int, agent_kwargs: dict) -> dict:
    curves = {}
    for agent, kappa in (("Dyna-Q", 0.0), ("Dyna-Q+", agent_kwargs["kappa"])):
        start = time.process_time()
        kwargs = {**agent_kwargs, "kappa": kappa}
        cumulative = cumulative_rewards(maze_cls, n_steps, change_step, n_runs, **kwargs)
        mean = cumulative.mean(axis=0)
        curves[agent] = dict(
            kappa=kappa,
            # Every 10th step keeps the file small; the last entry is the final cumulative reward
            mean_cumulative_reward_every_10_steps=mean[9::10].round(3).tolist(),
            final_cumulative_reward_mean=round(float(mean[-1]), 2),
            final_cumulative_reward_std=round(float(cumulative[:, -1].std()), 2),
            reward_before_change_mean=round(float(mean[change_step - 1]), 2),
            reward_after_change_mean=round(float(mean[-1] - mean[change_step - 1]), 2),
            cpu_seconds=round(time.process_time() - start, 2),
        )
        print(
            f"{name} {agent}: cumulative reward at change {mean[change_step - 1]:.1f}, at end {mean[-1]:.1f} "
            f"(+{mean[-1] - mean[change_step - 1]:.1f} after the change)"
        )
    return curves


def sweep(name: str, maze_cls, n_steps: int, change_step: int, n_runs: int, grid: dict) -> list[dict]:
    """Final and post-change cumulative reward over a grid of alpha, n and kappa (kappa = 0 is Dyna-Q)."""
    results = []
    for alpha in grid["learning_rate"]:
        for n in grid["n_planning_steps"]:
            for kappa in grid["kappa"]:
                kwargs = {**BOOK, "learning_rate": alpha, "n_planning_steps": n, "kappa": kappa}
                # Other seeds than the main curves
                cumulative = cumulative_rewards(maze_cls, n_steps, change_step, n_runs, seed_offset=1000, **kwargs)
                entry = dict(
                    learning_rate=alpha,
                    n_planning_steps=n,
                    kappa=kappa,
                    final_cumulative_reward_mean=round(float(cumulative[:, -1].mean()), 2),
                    reward_after_change_mean=round(float((cumulative[:, -1] - cumulative[:, change_step - 1]).mean()), 2),
                )
                results.append(entry)
                print(f"{name} sweep {entry}")
    return results


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    ax = axes[0]
    for n, curve in results["figure_8_2"]["curves"].items():
        steps = curve["mean_steps_per_episode"]
        ax.plot(range(2, len(steps) + 1), steps[1:], label=f"{n} planning steps" + (" (direct RL only)" if n == "0" else ""))
    ax.set(xlabel="Episodes", ylabel="Steps per episode", title="Dyna Maze (Fig. 8.2)", ylim=(0, 800))
    ax.legend()
    for ax, key, title in (
        (axes[1], "figure_8_4", "Blocking Maze (Fig. 8.4)"),
        (axes[2], "figure_8_5", "Shortcut Maze (Fig. 8.5)"),
    ):
        figure = results[key]
        for agent, curve in figure["curves"].items():
            values = curve["mean_cumulative_reward_every_10_steps"]
            label = agent + (f" (kappa={curve['kappa']:g})" if curve["kappa"] > 0 else "")
            ax.plot(np.arange(1, len(values) + 1) * 10, values, label=label)
        ax.axvline(figure["settings"]["change_step"], color="grey", linestyle=":", linewidth=1)
        agent, n_runs = figure["settings"]["agent"], figure["settings"]["n_runs"]
        subtitle = f"alpha={agent['learning_rate']}, n={agent['n_planning_steps']}, {n_runs} runs"
        ax.set(xlabel="Time steps", ylabel="Cumulative reward", title=f"{title}\n{subtitle}")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="few runs, no sweep: a smoke test of the script")
    parser.add_argument("--output", type=Path, default=RESULTS_DIR / "dyna_q_sutton_barto.json")
    args = parser.parse_args()

    runs_8_2, runs_changing, runs_sweep = (3, 3, 0) if args.quick else (30, 20, 5)
    # The book gives no alpha or n for Figures 8.4 and 8.5; these worked best in the sweep (see README)
    changing_agent = {**BOOK, "learning_rate": 1.0, "n_planning_steps": 10, "kappa": 1e-3}
    sweep_grid = dict(learning_rate=[0.1, 1.0], n_planning_steps=[10, 50], kappa=[0.0, 1e-4, 1e-3, 1e-2])

    start = time.time()
    results = dict(
        command=" ".join(["python", *sys.argv]),
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        machine=dict(
            platform=platform.platform(),
            processor=platform.processor() or platform.machine(),
            python=platform.python_version(),
            cpu_count=os.cpu_count(),
            threads=os.environ.get("OMP_NUM_THREADS"),
        ),
        versions=dict(sb3_mbrl=sb3_mbrl.__version__, numpy=np.__version__),
        figure_8_2=dict(
            settings=dict(env="DynaMaze", n_runs=runs_8_2, n_episodes=50, agent=BOOK, seeds=f"0..{runs_8_2 - 1}"),
            curves=dyna_maze_curves([0, 5, 50], runs_8_2, 50),
        ),
    )
    for key, name, maze_cls, n_steps, change_step in (
        ("figure_8_4", "BlockingMaze", BlockingMaze, 3000, 1000),
        ("figure_8_5", "ShortcutMaze", ShortcutMaze, 6000, 3000),
    ):
        results[key] = dict(
            settings=dict(
                env=name,
                n_steps=n_steps,
                change_step=change_step,
                n_runs=runs_changing,
                seeds=f"0..{runs_changing - 1}",
                agent=changing_agent,
            ),
            curves=changing_maze_curves(name, maze_cls, n_steps, change_step, runs_changing, changing_agent),
        )
        if runs_sweep > 0:
            results[key]["sweep"] = dict(
                n_runs=runs_sweep,
                seeds=f"1000..{1000 + runs_sweep - 1}",
                epsilon=0.1,
                gamma=0.95,
                results=sweep(name, maze_cls, n_steps, change_step, runs_sweep, sweep_grid),
            )
    results["wall_seconds"] = round(time.time() - start, 1)

    args.output.parent.mkdir(parents=True, exist_ok=True)
    with open(args.output, "w") as file:
        json.dump(results, file, indent=1)
    plot(results, args.output.with_suffix(".png"))
    print(f"Wrote {args.output} and {args.output.with_suffix('.png')} in {results['wall_seconds']} s")


if __name__ == "__main__":
    main()
