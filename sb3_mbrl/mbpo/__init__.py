from sb3_mbrl.mbpo.mbpo import MBPO
from sb3_mbrl.mbpo.policies import EnsembleCriticSACPolicy, MlpPolicy

__all__ = ["MBPO", "EnsembleCriticSACPolicy", "MlpPolicy"]
