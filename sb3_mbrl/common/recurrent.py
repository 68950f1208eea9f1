"""
The recurrent ``predict`` surface of the latent-model policies (Dreamer, World Models): the state a policy carries
between calls, reset where ``episode_start`` is True, as sb3-contrib's ``RecurrentPPO`` does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import PyTorchObs


class RecurrentPredictMixin:
    """
    ``predict(observation, state, episode_start, deterministic)`` for a ``BasePolicy`` whose state is a tuple of
    arrays with one row per env. The policy defines :meth:`initial_state`, :meth:`recurrent_step` and
    ``state_description`` (what the state is, for the error on a foreign state). Put it first in the bases.
    """

    # what the state tuple holds, e.g. "the LSTM's (h, c) tuple": the error message on a wrong state names it
    state_description: str = "the state tuple"

    def initial_state(self, n_envs: int) -> tuple[np.ndarray, ...]:
        """The state before an episode's first observation, for ``n_envs`` envs."""
        raise NotImplementedError

    def recurrent_step(
        self, obs: th.Tensor, state: tuple[np.ndarray, ...], episode_start: np.ndarray, deterministic: bool
    ) -> tuple[th.Tensor, tuple[np.ndarray, ...]]:
        """The env actions for a batch of observations and the next state (the state reset where an episode starts)."""
        raise NotImplementedError

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Act from a fresh episode start (no memory); :meth:`predict` carries the state."""
        assert isinstance(observation, th.Tensor)
        n_envs = len(observation)
        return self.recurrent_step(observation, self.initial_state(n_envs), np.ones(n_envs, dtype=bool), deterministic)[0]

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The actions for a batch of observations (or one), carrying the recurrent state between calls.

        :param observation: the observations (one, or one per env)
        :param state: the state returned by the previous call (None: every env starts an episode)
        :param episode_start: True where an episode starts (the env's ``dones`` of the previous step); None: no env
            starts one (except with ``state=None``)
        :param deterministic: the policy's modes instead of samples
        :return: the actions and the next state
        """
        policy: Any = self  # a BasePolicy (set_training_mode, obs_to_tensor)
        policy.set_training_mode(False)
        obs_tensor, vectorized_env = policy.obs_to_tensor(observation)
        assert isinstance(obs_tensor, th.Tensor)
        n_envs = len(obs_tensor)
        if state is None:
            state = self.initial_state(n_envs)
            episode_start = np.ones(n_envs, dtype=bool)
        if episode_start is None:
            episode_start = np.zeros(n_envs, dtype=bool)
        size = len(self.initial_state(1))
        if len(state) != size or any(len(x) != n_envs for x in state):
            raise ValueError(
                f"{self.state_description} that predict() returned, one row per env ({n_envs} here); got "
                f"{len(state)} arrays of lengths {[len(x) for x in state]}"
            )
        with th.no_grad():
            actions, new_state = self.recurrent_step(
                obs_tensor, tuple(state), np.asarray(episode_start).reshape(-1), deterministic
            )
        out = actions.cpu().numpy()
        if not vectorized_env:
            out = out.squeeze(axis=0)
        return out, new_state
