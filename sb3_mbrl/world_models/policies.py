"""
World Models' networks as a Stable-Baselines3 policy: the VAE, the MDN-RNN, the controller, the two Adams (VAE and
MDN-RNN; the controller is searched by CMA-ES), and acting with the LSTM state carried across ``predict`` calls as
SB3's recurrent policies do.

Paper: https://arxiv.org/abs/1803.10122 (Ha & Schmidhuber, *World Models*, 2018).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule

from sb3_mbrl.common.recurrent import RecurrentPredictMixin
from sb3_mbrl.world_models.models import MDNRNN, VAE, Controller, to_model_action

#: the recurrent state carried by :meth:`WorldModelsPolicy.predict`: the LSTM's ``(h, c)``, one row per env
WorldModelsState = tuple[np.ndarray, np.ndarray]


def image_shape_of(space: spaces.Space) -> tuple[int, ...] | None:
    """The image shape of a 3-dimensional Box observation space (None for a flat one)."""
    assert isinstance(space, spaces.Box)
    return tuple(space.shape) if len(space.shape) == 3 else None


class WorldModelsPolicy(RecurrentPredictMixin, BasePolicy):
    """
    World Models' V, M and C (https://arxiv.org/abs/1803.10122).

    - V, :class:`~sb3_mbrl.world_models.models.VAE`: ``z_t`` from the observation (the paper's CNN for 64 x 64
      images, MLPs for vectors);
    - M, :class:`~sb3_mbrl.world_models.models.MDNRNN`: ``h_{t+1} = LSTM([z_t, a_t], h_t)``, a mixture over
      ``z_{t+1}``, the reward and the termination;
    - C, :class:`~sb3_mbrl.world_models.models.Controller`: ``a_t = C([z_t, h_t])``.

    ``predict(obs, state, episode_start)`` carries the LSTM state ``(h, c)`` (one row per env; None: every env starts
    an episode) and resets the rows where ``episode_start`` is True, as sb3-contrib's ``RecurrentPPO`` does.
    ``deterministic=True`` encodes the observation by the posterior's mean, ``False`` samples ``z``; the controller
    itself is deterministic.

    :param observation_space: the env's observation space (a flat Box, or 64 x 64 images)
    :param action_space: the env's action space (bounded Box or Discrete)
    :param lr_schedule: the learning-rate schedule of the VAE and the MDN-RNN (its value at progress 1 sets Adam's)
    :param z_dim: size of the VAE's latent (the paper's 32)
    :param hidden_dim: size of the MDN-RNN's LSTM state (the paper's 256)
    :param n_mixtures: Gaussians per latent dimension of the MDN (the paper's 5)
    :param net_arch: hidden layer sizes of the VAE's MLP encoder and decoder (vector observations)
    :param cnn_channels: widths of the VAE's four convolutions (image observations; the paper's (32, 64, 128, 256))
    :param controller_net_arch: hidden layers of the controller (empty: linear, as the paper)
    :param vae_output: the image decoder's last activation, ``"sigmoid"`` (the paper's) or ``"linear"``: use
        ``"linear"`` on frames with a uniform background, such as classic-control renders, where the sigmoid saturates
        and V learns nothing (:class:`~sb3_mbrl.world_models.models.VAE`'s ``image_output``)
    """

    state_description = "WorldModels' state is the LSTM's (h, c) tuple"

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        z_dim: int = 32,
        hidden_dim: int = 256,
        n_mixtures: int = 5,
        net_arch: Sequence[int] = (64, 64),
        cnn_channels: Sequence[int] = (32, 64, 128, 256),
        controller_net_arch: Sequence[int] = (),
        vae_output: str = "sigmoid",
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        assert observation_space.shape is not None
        for name, value in (("z_dim", z_dim), ("hidden_dim", hidden_dim), ("n_mixtures", n_mixtures)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"WorldModelsPolicy: {name} must be an integer >= 1, got {value!r}")
        self.z_dim, self.hidden_dim, self.n_mixtures = int(z_dim), int(hidden_dim), int(n_mixtures)
        self.net_arch, self.cnn_channels = list(net_arch), list(cnn_channels)
        self.controller_net_arch = list(controller_net_arch)
        self.vae_output = vae_output
        self.obs_dim = int(np.prod(observation_space.shape))
        self.discrete = isinstance(action_space, spaces.Discrete)
        if isinstance(action_space, spaces.Discrete):
            self.action_dim = int(action_space.n)
        else:
            assert isinstance(action_space, spaces.Box)
            self.action_dim = int(np.prod(action_space.shape))
        self.vae = VAE(
            self.obs_dim, self.z_dim, image_shape_of(observation_space), self.net_arch, self.cnn_channels, vae_output
        )
        self.mdn_rnn = MDNRNN(self.z_dim, self.action_dim, self.hidden_dim, self.n_mixtures)
        self.controller = Controller(self.z_dim + self.hidden_dim, self.action_dim, self.controller_net_arch, self.discrete)
        self.vae_optimizer = th.optim.Adam(self.vae.parameters(), lr=lr_schedule(1))
        self.mdn_optimizer = th.optim.Adam(self.mdn_rnn.parameters(), lr=lr_schedule(1))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            z_dim=self.z_dim,
            hidden_dim=self.hidden_dim,
            n_mixtures=self.n_mixtures,
            net_arch=self.net_arch,
            cnn_channels=self.cnn_channels,
            controller_net_arch=self.controller_net_arch,
            vae_output=self.vae_output,
            lr_schedule=self._dummy_schedule,
        )
        return data

    # ------------------------------------------------------------------ actions

    def to_env_action(self, model_action: th.Tensor) -> th.Tensor:
        """The controller's output (one-hot, or in [-1, 1]) as env actions (indices, or rescaled to the bounds)."""
        if isinstance(self.action_space, spaces.Discrete):
            return model_action.argmax(-1) + int(self.action_space.start)
        assert isinstance(self.action_space, spaces.Box)
        low = th.as_tensor(self.action_space.low, device=model_action.device).reshape(-1)
        high = th.as_tensor(self.action_space.high, device=model_action.device).reshape(-1)
        env_action = low + (model_action + 1.0) * 0.5 * (high - low)
        return env_action.reshape(-1, *self.action_space.shape)

    def to_model_action(self, env_actions: np.ndarray) -> np.ndarray:
        """Env actions as the MDN-RNN reads them: one-hot, or rescaled from the bounds to [-1, 1]."""
        return to_model_action(self.action_space, env_actions)

    # ------------------------------------------------------------------ acting

    def initial_state(self, n_envs: int) -> WorldModelsState:
        """The LSTM state before an episode's first observation, for ``n_envs`` envs."""
        zeros = np.zeros((n_envs, self.hidden_dim), dtype=np.float32)
        return zeros, zeros.copy()

    def encode_z(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """``z`` of flat observations: the posterior's mean, or a sample."""
        mu, log_std = self.vae.encode(obs.reshape(len(obs), -1))
        return mu if deterministic else mu + th.randn_like(mu) * log_std.exp()

    def step(
        self,
        obs: th.Tensor,
        state: WorldModelsState,
        episode_start: np.ndarray,
        deterministic: bool = False,
        params: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor, WorldModelsState]:
        """
        Act on one observation per env and advance the LSTM.

        :param obs: ``(n_envs, *obs_shape)``
        :param state: the state returned by the previous step
        :param episode_start: ``(n_envs,)``, True where ``obs`` is an episode's first observation (the state is reset)
        :param deterministic: encode by the posterior's mean (else a sample of ``z``)
        :param params: the controller's flat parameters (None: the policy's own; CMA-ES passes its candidates)
        :return: the env actions, the model actions (one-hot, or in [-1, 1]) and the new state
        """
        keep = th.as_tensor(1.0 - np.asarray(episode_start, dtype=np.float32), device=self.device).reshape(-1, 1)
        h, c = (th.as_tensor(x, dtype=th.float32, device=self.device) * keep for x in state)
        z = self.encode_z(obs, deterministic)
        model_action = self.controller.forward_batch(self.controller.params if params is None else params, th.cat([z, h], -1))
        h, c = self.mdn_rnn.step(z, model_action, (h, c))
        return self.to_env_action(model_action), model_action, (h.cpu().numpy(), c.cpu().numpy())

    # ------------------------------------------------------------------ SB3 surface

    def recurrent_step(
        self, obs: th.Tensor, state: tuple[np.ndarray, ...], episode_start: np.ndarray, deterministic: bool
    ) -> tuple[th.Tensor, tuple[np.ndarray, ...]]:
        """:meth:`step`'s env actions and next state (:class:`~sb3_mbrl.common.recurrent.RecurrentPredictMixin`)."""
        actions, _, new_state = self.step(obs, (state[0], state[1]), episode_start, deterministic)
        return actions, new_state
