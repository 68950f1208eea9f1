"""
Dyna-Q on Sutton & Barto's Dyna maze (Example 8.1, Figure 8.2): planning with a learned model cuts the episodes
needed to find the shortest path.

Each real step, tabular Dyna-Q does one Q-learning update on the real transition, stores it in a table model, and
then ``n_planning_steps`` more Q-learning updates on transitions replayed from the model. With 50 planning steps
the agent walks the 14-step shortest path after a few episodes; plain Q-learning (0 planning steps) needs tens.
Settings are the book's: step size 0.1, discount 0.95, epsilon 0.1 (DynaQ's defaults).

Written against the planned DynaQ API (``sb3_mbrl.DynaQ("TabularQPolicy", "sb3_mbrl/DynaMaze-v0", ...)``).

    python examples/dynaq_maze.py           # a minute on one CPU core
    python examples/dynaq_maze.py --quick   # a smoke run (also: SB3_MBRL_QUICK=1)
"""

import os
import sys

import numpy as np
from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

import sb3_mbrl

QUICK = "--quick" in sys.argv or os.environ.get("SB3_MBRL_QUICK") == "1"


def episode_lengths(n_planning_steps: int, n_episodes: int, seed: int) -> list[int]:
    model = sb3_mbrl.DynaQ("TabularQPolicy", "sb3_mbrl/DynaMaze-v0", n_planning_steps=n_planning_steps, seed=seed)
    model.learn(10**6, callback=StopTrainingOnMaxEpisodes(max_episodes=n_episodes))
    return [int(info["l"]) for info in model.ep_info_buffer]


def main() -> None:
    n_episodes, seeds = (5, [0]) if QUICK else (50, list(range(5)))
    print(f"steps per episode, mean over {len(seeds)} seed(s)")
    for n in (0, 5, 50):
        lengths = np.mean([episode_lengths(n, n_episodes, seed) for seed in seeds], axis=0)
        shown = ", ".join(f"{x:.0f}" for x in lengths[:10])
        print(f"n_planning_steps={n:>2}: episodes 1-10: {shown}; last 10 episodes: {lengths[-10:].mean():.1f}")


if __name__ == "__main__":
    main()
