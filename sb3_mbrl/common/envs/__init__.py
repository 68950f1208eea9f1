"""Gymnasium environments of sb3-mbrl (registered on import), learned-model envs, observation wrappers and test tasks."""

from sb3_mbrl.common.envs.cartpole import register_cartpole_envs
from sb3_mbrl.common.envs.combination_lock import CombinationLockEnv, register_combination_lock
from sb3_mbrl.common.envs.goal_point import GoalPointReachEnv, register_goal_point_env
from sb3_mbrl.common.envs.mazes import BlockingMaze, DynaMaze, GridMaze, ShortcutMaze, register_mazes
from sb3_mbrl.common.envs.model_env import ModelEnv, ModelVecEnv, make_start_state_sampler, start_states_from_env
from sb3_mbrl.common.envs.pixels import PixelObservation, make_pixel_env, register_pixel_envs
from sb3_mbrl.common.envs.wrappers import (
    ActionHistoryObservation,
    FlattenDictObservation,
    HistoryObservation,
    MaskVelocityObservation,
    history_layout,
)

register_cartpole_envs()
register_combination_lock()
register_mazes()
register_goal_point_env()
register_pixel_envs()

__all__ = [
    "ActionHistoryObservation",
    "BlockingMaze",
    "CombinationLockEnv",
    "DynaMaze",
    "FlattenDictObservation",
    "GoalPointReachEnv",
    "GridMaze",
    "HistoryObservation",
    "MaskVelocityObservation",
    "PixelObservation",
    "ModelEnv",
    "ModelVecEnv",
    "ShortcutMaze",
    "history_layout",
    "make_pixel_env",
    "make_start_state_sampler",
    "register_cartpole_envs",
    "register_combination_lock",
    "register_pixel_envs",
    "register_goal_point_env",
    "register_mazes",
    "start_states_from_env",
]
