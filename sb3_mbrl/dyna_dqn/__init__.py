from sb3_mbrl.dyna_dqn.dyna_dqn import DynaDQN
from sb3_mbrl.dyna_dqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "DynaDQN", "MlpPolicy", "MultiInputPolicy"]
