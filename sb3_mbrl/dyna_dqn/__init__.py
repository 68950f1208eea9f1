from sb3_mbrl.dyna_dqn.dyna_dqn import DynaDQN
from sb3_mbrl.dyna_dqn.policies import MlpPolicy

__all__ = ["DynaDQN", "MlpPolicy"]
