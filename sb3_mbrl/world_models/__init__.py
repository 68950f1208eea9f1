from sb3_mbrl.world_models.dream_env import DreamEnv, dream_returns
from sb3_mbrl.world_models.models import MDNRNN, VAE, Controller
from sb3_mbrl.world_models.policies import WorldModelsPolicy
from sb3_mbrl.world_models.world_models import WorldModels

__all__ = ["MDNRNN", "VAE", "Controller", "DreamEnv", "WorldModels", "WorldModelsPolicy", "dream_returns"]
