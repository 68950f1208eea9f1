from sb3_mbrl.dreamer.dreamer import Dreamer
from sb3_mbrl.dreamer.policies import DreamerPolicy

__all__ = ["Dreamer", "DreamerPolicy"]
