"""sb3-mbrl: model-based reinforcement learning for Stable-Baselines3."""

import os

from sb3_mbrl import offline
from sb3_mbrl.common import envs, tasks
from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
from sb3_mbrl.common.callbacks import ImaginationCallback, ModelLearningCallback
from sb3_mbrl.common.diagnostics import DiagnosticsCallback
from sb3_mbrl.common.envs import ModelEnv, ModelVecEnv
from sb3_mbrl.common.model_based import DynamicsModelSaveMixin
from sb3_mbrl.common.model_state import ModelBasedState
from sb3_mbrl.common.models import EnsembleDynamicsModel, ModelFitError, ModelPredictionError, fit_dynamics_model
from sb3_mbrl.dreamer import Dreamer, DreamerPolicy
from sb3_mbrl.dyna_dqn import DynaDQN
from sb3_mbrl.dyna_q import DynaQ
from sb3_mbrl.mbpo import MBPO
from sb3_mbrl.mcts import MCTSPolicy
from sb3_mbrl.muzero import MuZero, MuZeroPolicy
from sb3_mbrl.pets import PETS, MPCPolicy
from sb3_mbrl.svg import SVG
from sb3_mbrl.world_models import WorldModels, WorldModelsPolicy

# Read version from file
version_file = os.path.join(os.path.dirname(__file__), "version.txt")
with open(version_file) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = [
    "MBPO",
    "SVG",
    "DynaQ",
    "DynaDQN",
    "PETS",
    "MPCPolicy",
    "MCTSPolicy",
    "MuZero",
    "MuZeroPolicy",
    "Dreamer",
    "DreamerPolicy",
    "WorldModels",
    "WorldModelsPolicy",
    "DiagnosticsCallback",
    "DynamicsModelSaveMixin",
    "EnsembleDynamicsModel",
    "ImaginationCallback",
    "ModelAugmentedReplayBuffer",
    "ModelBasedState",
    "ModelEnv",
    "ModelFitError",
    "ModelLearningCallback",
    "ModelPredictionError",
    "ModelVecEnv",
    "fit_dynamics_model",
    "envs",
    "offline",
    "tasks",
    "__version__",
]
