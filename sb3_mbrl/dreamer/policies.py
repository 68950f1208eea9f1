"""
Dreamer's networks as a Stable-Baselines3 policy: the world model (MLP encoder and decoder of symlog observations, or
CNNs for image observations; the RSSM, the two-hot reward head, the continuation head), the actor and the critic (with
its slow EMA copy), their three optimisers, and acting with the latent state carried across ``predict`` calls as SB3's
recurrent policies do.

Paper: https://arxiv.org/abs/2301.04104 (Hafner et al., *Mastering Diverse Domains through World Models*, DreamerV3).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import Schedule
from torch import nn
from torch.distributions import Categorical, Normal

from sb3_mbrl.common.latent import RSSM, ConvDecoder, ConvEncoder, RSSMState, TwoHot, mlp, symlog, zero_last_layer
from sb3_mbrl.common.recurrent import RecurrentPredictMixin

#: the recurrent state carried by :meth:`DreamerPolicy.predict`: ``(deter, stoch, previous action)``, one row per env
DreamerState = tuple[np.ndarray, np.ndarray, np.ndarray]

#: bounds of the actor's standard deviation for Box actions (DreamerV3's bounded normal)
MIN_STD, MAX_STD = 0.1, 1.0


class DreamerPolicy(RecurrentPredictMixin, BasePolicy):
    """
    Dreamer's world model, actor and critic (DreamerV3, https://arxiv.org/abs/2301.04104), small MLPs with LayerNorm
    and SiLU.

    - world model: ``e_t = enc(symlog o_t)`` (``o_t`` standardised per dimension first), the
      :class:`~sb3_mbrl.common.latent.RSSM` over ``(e_t, a_{t-1})``, and from the model state ``s_t = [h_t, z_t]``
      the decoder of ``symlog o_t``, the reward (two-hot on a symlog grid) and the continuation probability
      ``1 - terminal``; for image observations (uint8, channels first or last, e.g.
      64 x 64 frames of :class:`~sb3_mbrl.common.envs.PixelObservation`) the encoder and decoder are DreamerV3's CNNs
      (:class:`~sb3_mbrl.common.latent.ConvEncoder`, :class:`~sb3_mbrl.common.latent.ConvDecoder`) on the pixels
      scaled to ``[-0.5, 0.5]``;
    - actor ``pi(a | s)``: for Box actions a normal with mean ``tanh(.)`` and standard deviation in ``[0.1, 1]``,
      sampled and clipped to ``[-1, 1]``, then rescaled to the bounds; for Discrete actions a categorical mixed with 1 %
      of the uniform distribution, the action fed to the model one-hot;
    - critic ``v(s)`` (two-hot on the symlog grid) and its slow copy, an EMA of its weights.

    ``predict(obs, state, episode_start)`` carries the latent state: ``state`` is what the previous call returned
    (``(deter, stoch, previous action)``, arrays with one row per env; None: every env starts an episode) and
    ``episode_start`` resets the rows where an episode starts, as sb3-contrib's ``RecurrentPPO`` does.
    ``deterministic=True`` takes the posterior's most likely latents and the actor's mode.

    :param observation_space: the env's observation space (a flat Box, or a uint8 image Box)
    :param action_space: the env's action space (bounded Box or Discrete)
    :param lr_schedule: the world model's learning-rate schedule (its value at progress 1 sets Adam's rate)
    :param actor_lr: Adam's learning rate of the actor
    :param critic_lr: Adam's learning rate of the critic
    :param net_arch: hidden layer sizes of the encoder and the decoder (flat observations), the heads, the actor and
        the critic
    :param deter_dim: size of the RSSM's GRU state
    :param n_latents: number of categorical latents of the RSSM
    :param n_classes: classes per latent
    :param rssm_hidden_dim: width of the RSSM's hidden layers
    :param embed_dim: size of the observation embedding
    :param unimix: uniform mixture of the latents' and the Discrete actor's categoricals (DreamerV3: 1 %)
    :param n_bins: bins of the two-hot reward and critic heads (DreamerV3: 255)
    :param normalize_observations: for flat observations, standardise them per dimension before the ``symlog``
        (``symlog((o - mean) / std)`` is what the encoder reads and the decoder predicts; the mean and std are those of
        every observation stored so far, set by the algorithm before each training round). Without it (DreamerV3's
        plain symlog, the default), a dimension of small range weighs next to nothing in the reconstruction loss and
        the latent state barely resolves it (CartPole's cart position: a reconstruction error of 0.11 against an
        on-policy spread of 0.045). Unused for images.
    :param cnn_depth: width of the first convolution of the image encoder (doubled at each of its layers; DreamerV3's
        smallest model: 32); unused for flat observations
    :param adam_eps: Adam's epsilon of the three optimisers
    """

    return_low: th.Tensor
    return_high: th.Tensor
    obs_mean: th.Tensor
    obs_std: th.Tensor

    state_description = "Dreamer's state is the (deter, stoch, previous action) tuple"

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        actor_lr: float = 3e-4,
        critic_lr: float = 3e-4,
        net_arch: Sequence[int] = (64, 64),
        deter_dim: int = 64,
        n_latents: int = 8,
        n_classes: int = 8,
        rssm_hidden_dim: int = 64,
        embed_dim: int = 32,
        unimix: float = 0.01,
        n_bins: int = 255,
        normalize_observations: bool = False,
        cnn_depth: int = 16,
        adam_eps: float = 1e-6,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=False)
        assert observation_space.shape is not None
        self.actor_lr, self.critic_lr = float(actor_lr), float(critic_lr)
        self.net_arch = list(net_arch)
        self.deter_dim, self.n_latents, self.n_classes = int(deter_dim), int(n_latents), int(n_classes)
        self.rssm_hidden_dim, self.embed_dim = int(rssm_hidden_dim), int(embed_dim)
        self.unimix, self.n_bins, self.adam_eps = float(unimix), int(n_bins), float(adam_eps)
        self.cnn_depth = int(cnn_depth)
        self.normalize_observations = bool(normalize_observations)
        self.obs_dim = int(np.prod(observation_space.shape))
        # image observations: the CNNs read (C, H, W) in [-0.5, 0.5]; the replay keeps the env's layout, flattened
        self.is_image = is_image_space(observation_space, check_channels=False)
        self.channels_first = self.is_image and is_image_space_channels_first(cast(spaces.Box, observation_space))
        if self.is_image:
            height, width, n_channels = observation_space.shape
            if self.channels_first:
                n_channels, height, width = observation_space.shape
            self.image_shape: tuple[int, int, int] | None = (int(n_channels), int(height), int(width))
        else:
            self.image_shape = None
        self.discrete = isinstance(action_space, spaces.Discrete)
        if isinstance(action_space, spaces.Discrete):
            self.action_dim = int(action_space.n)
        else:
            assert isinstance(action_space, spaces.Box)
            self.action_dim = int(np.prod(action_space.shape))

        # world model
        self.encoder: nn.Module
        if self.image_shape is not None:
            self.encoder = ConvEncoder(self.image_shape, self.cnn_depth, self.embed_dim)
        else:
            self.encoder = mlp(self.obs_dim, self.net_arch, self.embed_dim)
        self.rssm = RSSM(
            self.embed_dim, self.action_dim, self.deter_dim, self.n_latents, self.n_classes, self.rssm_hidden_dim, self.unimix
        )
        feat = self.rssm.feature_dim
        self.decoder: nn.Module
        if self.image_shape is not None:
            self.decoder = ConvDecoder(feat, self.image_shape, self.cnn_depth)
        else:
            self.decoder = mlp(feat, self.net_arch, self.obs_dim)
        self.reward_head = mlp(feat, self.net_arch, self.n_bins)
        self.cont_head = mlp(feat, self.net_arch, 1)
        self.two_hot = TwoHot(self.n_bins)
        zero_last_layer(self.reward_head)
        # actor and critic
        self.actor = mlp(feat, self.net_arch, self.action_dim if self.discrete else 2 * self.action_dim)
        self.critic = mlp(feat, self.net_arch, self.n_bins)
        zero_last_layer(self.critic)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # percentile-range statistics of the imagined returns (their EMA), saved with the parameters
        self.register_buffer("return_low", th.zeros(()))
        self.register_buffer("return_high", th.zeros(()))
        # per-dimension statistics of the flat observations (normalize_observations; identity until set)
        self.register_buffer("obs_mean", th.zeros(self.obs_dim))
        self.register_buffer("obs_std", th.ones(self.obs_dim))

        self.model_optimizer = th.optim.Adam(self.world_model_parameters(), lr=lr_schedule(1), eps=self.adam_eps)
        self.actor_optimizer = th.optim.Adam(self.actor.parameters(), lr=self.actor_lr, eps=self.adam_eps)
        self.critic_optimizer = th.optim.Adam(self.critic.parameters(), lr=self.critic_lr, eps=self.adam_eps)

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        # agents saved before the observation statistics existed: the identity (what they were trained with)
        state_dict.setdefault(prefix + "obs_mean", th.zeros(self.obs_dim))
        state_dict.setdefault(prefix + "obs_std", th.ones(self.obs_dim))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_observation_stats(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Set the statistics of :attr:`normalize_observations` (no-op for images or when it is off)."""
        if self.image_shape is None and self.normalize_observations:
            self.obs_mean.copy_(th.as_tensor(np.asarray(mean).reshape(-1), dtype=th.float32))
            self.obs_std.copy_(th.as_tensor(np.asarray(std).reshape(-1), dtype=th.float32))

    def world_model_parameters(self) -> list[nn.Parameter]:
        """The parameters the world-model loss trains (encoder, RSSM, decoder, reward and continuation heads)."""
        modules = (self.encoder, self.rssm, self.decoder, self.reward_head, self.cont_head)
        return [p for module in modules for p in module.parameters()]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            actor_lr=self.actor_lr,
            critic_lr=self.critic_lr,
            net_arch=self.net_arch,
            deter_dim=self.deter_dim,
            n_latents=self.n_latents,
            n_classes=self.n_classes,
            rssm_hidden_dim=self.rssm_hidden_dim,
            embed_dim=self.embed_dim,
            unimix=self.unimix,
            n_bins=self.n_bins,
            normalize_observations=self.normalize_observations,
            cnn_depth=self.cnn_depth,
            adam_eps=self.adam_eps,
            lr_schedule=self._dummy_schedule,
        )
        return data

    # ------------------------------------------------------------------ networks

    def observation_target(self, obs: th.Tensor) -> th.Tensor:
        """
        What the encoder reads and the decoder predicts, flat: ``symlog`` of the observations (standardised first,
        see ``normalize_observations``), or for images the pixels in ``[-0.5, 0.5]`` as ``(C, H, W)`` flattened.

        :param obs: flat observations as stored ``(..., obs_dim)`` (images in the env's layout)
        :return: ``(..., obs_dim)``
        """
        if self.image_shape is None:
            return symlog((obs.float() - self.obs_mean) / self.obs_std)
        lead = obs.shape[:-1]
        images = obs.float().reshape(-1, *(self.observation_space.shape or ())) / 255.0 - 0.5
        if not self.channels_first:
            images = images.permute(0, 3, 1, 2)
        return images.reshape(*lead, self.obs_dim)

    def embed(self, obs: th.Tensor) -> th.Tensor:
        """The encoder on flat observations ``(..., obs_dim)`` (``symlog``; images scaled, see
        :meth:`observation_target`): ``(..., embed_dim)``."""
        target = self.observation_target(obs)
        if self.image_shape is None:
            return self.encoder(target)
        lead = target.shape[:-1]
        return self.encoder(target.reshape(-1, *self.image_shape)).reshape(*lead, self.embed_dim)

    def decode(self, features: th.Tensor) -> th.Tensor:
        """The decoder's prediction of :meth:`observation_target` from model states ``(..., feature_dim)``."""
        if self.image_shape is None:
            return self.decoder(features)
        lead = features.shape[:-1]
        return self.decoder(features.reshape(-1, features.shape[-1])).reshape(*lead, self.obs_dim)

    def actor_dist(self, features: th.Tensor) -> Categorical | Normal:
        """``pi(. | s)``: a categorical with 1 % uniform mixture, or a normal with mean in [-1, 1] (see the class)."""
        out = self.actor(features)
        if self.discrete:
            probs = (1.0 - self.unimix) * th.softmax(out, dim=-1) + self.unimix / self.action_dim
            return Categorical(probs=probs)
        mean, std = out.chunk(2, dim=-1)
        return Normal(th.tanh(mean), (MAX_STD - MIN_STD) * th.sigmoid(std + 2.0) + MIN_STD)

    def act(self, features: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor]:
        """
        An action of the actor for model states ``features``.

        :return: ``(model action, env action)``: the vector fed to the RSSM (one-hot for Discrete actions, in
            [-1, 1] for Box), and the action for the env (the index; the vector rescaled to the bounds)
        """
        dist = self.actor_dist(features)
        if self.discrete:
            assert isinstance(dist, Categorical)
            index = dist.probs.argmax(-1) if deterministic else dist.sample()
            return nn.functional.one_hot(index, self.action_dim).float(), index
        assert isinstance(dist, Normal) and isinstance(self.action_space, spaces.Box)
        action = (dist.mean if deterministic else dist.sample()).clamp(-1.0, 1.0)
        low = th.as_tensor(self.action_space.low, device=action.device).reshape(-1)
        high = th.as_tensor(self.action_space.high, device=action.device).reshape(-1)
        env_action = low + (action + 1.0) * 0.5 * (high - low)
        return action, env_action.reshape(-1, *self.action_space.shape)

    def initial_state(self, n_envs: int) -> DreamerState:
        """The recurrent state before an episode's first observation, for ``n_envs`` envs."""
        return (
            np.zeros((n_envs, self.deter_dim), dtype=np.float32),
            np.zeros((n_envs, self.rssm.stoch_dim), dtype=np.float32),
            np.zeros((n_envs, self.action_dim), dtype=np.float32),
        )

    def step(
        self, obs: th.Tensor, state: DreamerState, episode_start: np.ndarray, deterministic: bool = False
    ) -> tuple[th.Tensor, DreamerState]:
        """
        Filter one observation per env into the latent state and act on it.

        :param obs: ``(n_envs, obs_dim)``
        :param state: the state returned by the previous step
        :param episode_start: ``(n_envs,)``, True where ``obs`` is an episode's first observation (the state is reset)
        :param deterministic: the posterior's mode and the actor's mode
        :return: the env actions and the new state
        """
        keep = th.as_tensor(1.0 - np.asarray(episode_start, dtype=np.float32), device=self.device).reshape(-1, 1)
        deter, stoch, prev_action = (th.as_tensor(x, dtype=th.float32, device=self.device) * keep for x in state)
        latent, _, _ = self.rssm.obs_step(
            RSSMState(deter, stoch), prev_action, self.embed(obs.reshape(len(obs), -1)), deterministic
        )
        action, env_action = self.act(self.rssm.features(latent), deterministic)
        new_state = (latent.deter.cpu().numpy(), latent.stoch.cpu().numpy(), action.cpu().numpy())
        return env_action, new_state

    # ------------------------------------------------------------------ SB3 surface

    def recurrent_step(
        self, obs: th.Tensor, state: tuple[np.ndarray, ...], episode_start: np.ndarray, deterministic: bool
    ) -> tuple[th.Tensor, tuple[np.ndarray, ...]]:
        """:meth:`step`'s env actions and next state (:class:`~sb3_mbrl.common.recurrent.RecurrentPredictMixin`)."""
        return self.step(obs, (state[0], state[1], state[2]), episode_start, deterministic)
