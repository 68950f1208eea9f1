"""DynaDQN acts with DQN's Q-network policies (the dynamics model itself needs flat Box observations)."""

from stable_baselines3.dqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "MlpPolicy", "MultiInputPolicy"]
