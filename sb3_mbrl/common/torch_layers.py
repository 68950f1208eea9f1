"""Features extractors for the agents' networks (Stable-Baselines3's ``features_extractor_class``)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from sb3_mbrl.common.models.dynamics import WindowDifferences, window_frame_dim


class HistoryFeaturesExtractor(BaseFeaturesExtractor):
    """
    The features of a :class:`~sb3_mbrl.common.envs.HistoryObservation` window for an agent: the window itself, then
    the differences of its consecutive frames ``o_{i+1} - o_i`` (the inputs the history dynamics model gets).

    In a raw window a hidden velocity is the small difference of two large, nearly equal numbers, which the actor and
    critic learn to read slowly; the differences hand it to them directly. No parameters: like SB3's
    ``FlattenExtractor`` it only rearranges the observation. MBPO and DynaDQN give it to their agent when they detect
    a history window (``sb3_mbrl.common.envs.history_layout``) and the user set no features extractor; for an agent
    built by hand (TD3 or TQC with the blocks), pass ``policy_kwargs=with_history_features(None, env)``.

    :param observation_space: the window's flat Box space ``[o_{t-k+1}, ..., o_t, a_{t-k+1}, ..., a_{t-1}]``
    :param history_length: frames ``k`` in the window (>= 2)
    :param frame_dim: size of one frame ``o_i``
    """

    def __init__(self, observation_space: gym.Space, history_length: int, frame_dim: int) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"HistoryFeaturesExtractor needs a flat Box window, got {observation_space}")
        size = int(observation_space.shape[0])
        if history_length < 2 or frame_dim < 1 or history_length * frame_dim > size:
            raise ValueError(
                f"HistoryFeaturesExtractor: a window of {history_length} frames of size {frame_dim} does not fit the "
                f"observation of size {size}: pass the HistoryObservation's history_length and the unwrapped "
                "observation's size"
            )
        super().__init__(observation_space, size + (history_length - 1) * frame_dim)
        self.history_length = int(history_length)
        self.frame_dim = int(frame_dim)
        self._differences = WindowDifferences(self.history_length, self.frame_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self._differences(observations.flatten(1).float())


def with_history_features(policy_kwargs: dict[str, Any] | None, env: Any) -> dict[str, Any]:
    """
    The agent's ``policy_kwargs`` with :class:`HistoryFeaturesExtractor` when the env's observations are a
    :class:`~sb3_mbrl.common.envs.HistoryObservation` window and the user chose no features extractor; otherwise
    ``policy_kwargs`` unchanged. ``policy_kwargs=dict(features_extractor_class=FlattenExtractor)`` keeps SB3's raw
    window.

    :param policy_kwargs: the user's (or the algorithm's) policy keyword arguments
    :param env: a Gymnasium env or an SB3 ``VecEnv`` (None: unchanged)
    """
    from sb3_mbrl.common.envs.wrappers import history_layout  # the envs package imports the models: not at import time

    kwargs = dict(policy_kwargs or {})
    if env is None or "features_extractor_class" in kwargs or "features_extractor_kwargs" in kwargs:
        return kwargs
    layout = history_layout(env)
    if layout is None:
        return kwargs
    history_length, with_actions = layout
    action_space = env.action_space
    act_dim = int(action_space.n) if isinstance(action_space, spaces.Discrete) else spaces.flatdim(action_space)
    frame_dim = window_frame_dim(int(env.observation_space.shape[0]), act_dim, history_length, with_actions)
    if frame_dim is None:  # history_layout checked the size against the wrapper's layout: not reached
        return kwargs
    kwargs.update(features_extractor_class=HistoryFeaturesExtractor,
                  features_extractor_kwargs=dict(history_length=history_length, frame_dim=frame_dim))
    return kwargs
