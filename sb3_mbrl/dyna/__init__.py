from sb3_mbrl.dyna.dyna_q import DynaQ
from sb3_mbrl.dyna.policies import TabularQPolicy
from sb3_mbrl.dyna.tabular_model import PriorityQueue, TabularModel

__all__ = ["DynaQ", "PriorityQueue", "TabularModel", "TabularQPolicy"]
