"""
A goal-conditioned 2-D point reach with a sparse reward: a cheap goal env (the Fetch tasks' Dict observations and
``compute_reward``) for tests and examples of Hindsight Experience Replay.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class GoalPointReachEnv(gym.Env):
    """
    A point in the square ``[-1, 1]^2`` moved by velocity actions ``a`` in ``[-1, 1]^2``: ``p' = clip(p + step_size
    * a)``. Each episode starts at a random point with a random goal. Observations are Dicts as gymnasium-robotics'
    goal envs give them: ``observation`` (the position), ``achieved_goal`` (the position) and ``desired_goal``. The
    reward is sparse, as Fetch's: 0 when the point is within ``distance_threshold`` of the goal, else -1
    (``compute_reward``, vectorised over goals); ``info["is_success"]``. Episodes end by a time limit only
    (``max_episode_steps``, a truncation).

    :param max_episode_steps: steps per episode
    :param step_size: displacement per step at full action
    :param distance_threshold: success radius
    :param render_mode: unused (no rendering)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        max_episode_steps: int = 30,
        step_size: float = 0.1,
        distance_threshold: float = 0.1,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        self.max_episode_steps = max_episode_steps
        self.step_size = step_size
        self.distance_threshold = distance_threshold
        box = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._pos = np.zeros(2, dtype=np.float32)
        self._goal = np.zeros(2, dtype=np.float32)
        self._t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(), "desired_goal": self._goal.copy()}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> np.ndarray:
        """0 within ``distance_threshold`` of the goal, else -1; over the last axis, vectorised as Fetch's."""
        distance = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
        return -(distance > self.distance_threshold).astype(np.float32)

    def compute_terminated(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> bool:
        """Never: episodes end by the time limit, as Fetch's."""
        return False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._pos = self.np_random.uniform(-1.0, 1.0, size=2).astype(np.float32)
        self._goal = self.np_random.uniform(-1.0, 1.0, size=2).astype(np.float32)
        self._t = 0
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float32).reshape(2), -1.0, 1.0)
        self._pos = np.clip(self._pos + self.step_size * action, -1.0, 1.0).astype(np.float32)
        self._t += 1
        reward = float(self.compute_reward(self._pos, self._goal, None))
        info = {"is_success": reward == 0.0}
        return self._obs(), reward, False, self._t >= self.max_episode_steps, info


def register_goal_point_env() -> None:
    """Register ``GoalPointReach-v0`` (idempotent)."""
    if "GoalPointReach-v0" not in gym.registry:
        gym.register("GoalPointReach-v0", entry_point="sb3_mbrl.common.envs.goal_point:GoalPointReachEnv")
