from sb3_mbrl.dyna_q.dyna_q import DynaQ
from sb3_mbrl.dyna_q.policies import TabularQPolicy
from sb3_mbrl.dyna_q.tabular_model import PriorityQueue, TabularModel

__all__ = ["DynaQ", "PriorityQueue", "TabularModel", "TabularQPolicy"]
