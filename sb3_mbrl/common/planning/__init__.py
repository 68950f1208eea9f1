"""
Batched trajectory optimisers (CEM, iCEM, MPPI, random shooting) and particle-based trajectory evaluation; Monte Carlo
tree search (UCT, PUCT) over Discrete actions with its models (a known simulator, a learned dynamics model).
"""

from sb3_mbrl.common.planning.base import Objective, TrajectoryOptimizer, shift_plan
from sb3_mbrl.common.planning.cem import CEMOptimizer, truncated_normal, truncated_standard_normal
from sb3_mbrl.common.planning.icem import ICEMOptimizer, colored_noise
from sb3_mbrl.common.planning.mcts import (
    MCTS,
    SELECTIONS,
    BatchRolloutModel,
    MinMaxStats,
    Node,
    PriorFn,
    SearchModel,
    SearchResult,
    ValueFn,
    check_discrete_action_space,
)
from sb3_mbrl.common.planning.mppi import MPPIOptimizer
from sb3_mbrl.common.planning.random_shooting import RandomShootingOptimizer
from sb3_mbrl.common.planning.simulators import (
    ENV_STATE_SPECS,
    DynamicsModelSimulator,
    EnvSimulator,
    EnvSnapshot,
    EnvStateSpec,
    find_env_state_spec,
    register_env_state,
)
from sb3_mbrl.common.planning.trajectory import (
    PROPAGATION_METHODS,
    DynamicsModelProtocol,
    ModelSampleLike,
    evaluate_action_sequences,
    trajectory_objective,
)

__all__ = [
    "ENV_STATE_SPECS",
    "MCTS",
    "PROPAGATION_METHODS",
    "SELECTIONS",
    "BatchRolloutModel",
    "CEMOptimizer",
    "DynamicsModelProtocol",
    "DynamicsModelSimulator",
    "EnvSimulator",
    "EnvSnapshot",
    "EnvStateSpec",
    "ICEMOptimizer",
    "MPPIOptimizer",
    "MinMaxStats",
    "ModelSampleLike",
    "Node",
    "Objective",
    "PriorFn",
    "RandomShootingOptimizer",
    "SearchModel",
    "SearchResult",
    "TrajectoryOptimizer",
    "ValueFn",
    "check_discrete_action_space",
    "colored_noise",
    "find_env_state_spec",
    "register_env_state",
    "evaluate_action_sequences",
    "shift_plan",
    "trajectory_objective",
    "truncated_normal",
    "truncated_standard_normal",
]
