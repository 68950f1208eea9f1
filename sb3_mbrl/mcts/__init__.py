from sb3_mbrl.mcts.policies import MCTSPolicy

__all__ = ["MCTSPolicy"]
