"""DynaDQN acts with DQN's Q-network MlpPolicy (the dynamics model needs flat Box observations, so image and Dict
policies could never pass DynaDQN's space check)."""

from stable_baselines3.dqn.policies import MlpPolicy

__all__ = ["MlpPolicy"]
