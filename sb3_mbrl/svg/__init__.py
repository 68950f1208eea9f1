from sb3_mbrl.mbpo.policies import EnsembleCriticSACPolicy, MlpPolicy
from sb3_mbrl.svg.svg import SVG

__all__ = ["SVG", "EnsembleCriticSACPolicy", "MlpPolicy"]
