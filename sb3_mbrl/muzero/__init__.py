from sb3_mbrl.muzero.muzero import MuZero
from sb3_mbrl.muzero.policies import MuZeroPolicy

__all__ = ["MuZero", "MuZeroPolicy"]
