"""A sparse-reward combination lock: reward only at the end of a chain whose right action changes from cell to cell."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

COMBINATION_LOCK_ID = "sb3_mbrl/CombinationLock-v0"


class CombinationLockEnv(gym.Env):
    """
    A chain of ``len(pattern) + 1`` cells with one-hot observations, from cell 0 to the goal at the far end. In cell
    ``i`` the action ``pattern[i]`` moves one cell forward and any other action one cell back (or stays at cell 0).
    Reward 1 only on reaching the goal, which ends the episode; no other reward. The right action changes from cell
    to cell, so no constant policy opens the lock; with the default pattern and the registered 15-step limit,
    uniformly random actions open it in about a third of the episodes.

    A task where lookahead pays: the reward is sparse and delayed, and a wrong action costs a step back.

    :param pattern: the right action in each cell but the last
    :param n_actions: the number of actions (Discrete)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, pattern: tuple[int, ...] = (1, 0, 0, 1, 0), n_actions: int = 2) -> None:
        if not pattern or any(not 0 <= a < n_actions for a in pattern):
            raise ValueError(f"pattern must be a non-empty sequence of actions in [0, {n_actions}), got {pattern}")
        self.pattern = tuple(int(a) for a in pattern)
        self.n_cells = len(self.pattern) + 1
        self.observation_space = spaces.Box(0.0, 1.0, (self.n_cells,), np.float32)
        self.action_space = spaces.Discrete(n_actions)
        self.cell = 0

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.n_cells, np.float32)
        obs[self.cell] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.cell = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.cell = self.cell + 1 if int(action) == self.pattern[self.cell] else max(self.cell - 1, 0)
        done = self.cell == self.n_cells - 1
        return self._obs(), float(done), done, False, {}


def register_combination_lock() -> None:
    """Register ``sb3_mbrl/CombinationLock-v0`` (the default pattern, 15-step episodes); calling it again is harmless."""
    if COMBINATION_LOCK_ID not in gym.registry:
        gym.register(
            id=COMBINATION_LOCK_ID,
            entry_point="sb3_mbrl.common.envs.combination_lock:CombinationLockEnv",
            max_episode_steps=15,
        )
