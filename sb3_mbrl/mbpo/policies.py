"""
SAC policies for MBPO: SAC's own networks with cheaper updates (``MlpPolicy``, :class:`FastSACPolicy`: the same
updates bit for bit), plus one whose critics are a single batched ensemble.

MBPO runs many critic updates per env step (20 in the paper), and SB3's ``ContinuousCritic`` evaluates its
Q-networks one after another. :class:`EnsembleContinuousCritic` holds the ``n_critics`` Q-networks as one
:class:`~sb3_mbrl.common.models.EnsembleMLP`-style stack of batched layers, so each layer of all critics is one
``baddbmm``. It returns the same tuple of ``(batch, 1)`` Q-values, so ``SAC.train()`` is unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_mbrl.common.models.ensemble import EnsembleLinear
from sb3_mbrl.common.sac_speed import FastSACPolicy

# MBPO's "MlpPolicy": SAC's MlpPolicy with cheaper updates, bit-identical to it (sb3_mbrl.common.sac_speed)
MlpPolicy = FastSACPolicy


class EnsembleContinuousCritic(BaseModel):
    """
    ``n_critics`` Q-networks computed together with batched matmuls (drop-in for SB3's ``ContinuousCritic``).

    :param observation_space: Observation space
    :param action_space: Action space
    :param net_arch: Hidden layer sizes of each Q-network
    :param features_extractor: Network to extract features
    :param features_dim: Number of features
    :param activation_fn: Activation function
    :param normalize_images: Whether to normalize images or not, dividing by 255.0
    :param n_critics: Number of critic networks
    :param share_features_extractor: Whether the features extractor is shared with the actor
    :param layer_norm: a LayerNorm (per critic, with its own gain and bias) after each hidden layer, before the
        activation, as in DroQ (https://arxiv.org/abs/2110.02034) and "Efficient RL with offline data"
        (https://arxiv.org/abs/2302.02948), which keep Q-values bounded at many updates per env step
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
        layer_norm: bool = False,
    ) -> None:
        super().__init__(observation_space, action_space, features_extractor=features_extractor,
                         normalize_images=normalize_images)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        sizes = [features_dim + get_action_dim(self.action_space), *net_arch, 1]
        self.q_layers = nn.ModuleList(EnsembleLinear(n_critics, sizes[i], sizes[i + 1]) for i in range(len(sizes) - 1))
        for layer in cast(Iterable[EnsembleLinear], self.q_layers):  # nn.Linear's default initialisation, as SB3's critics
            bound = 1.0 / math.sqrt(layer.in_features)
            nn.init.kaiming_uniform_(layer.weight.transpose(1, 2), a=math.sqrt(5))
            nn.init.uniform_(layer.bias, -bound, bound)
        self.activation = activation_fn()
        self.layer_norm = layer_norm
        if layer_norm:
            self.ln_weight = nn.ParameterList(nn.Parameter(th.ones(n_critics, 1, h)) for h in net_arch)
            self.ln_bias = nn.ParameterList(nn.Parameter(th.zeros(n_critics, 1, h)) for h in net_arch)

    def _q_values(self, qvalue_input: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        x = qvalue_input
        for i, layer in enumerate(self.q_layers):
            x = layer(x, members)
            if i < len(self.q_layers) - 1:
                if self.layer_norm:
                    x = nn.functional.layer_norm(x, x.shape[-1:])
                    weight, bias = self.ln_weight[i], self.ln_bias[i]
                    if members is not None:
                        weight, bias = weight[members], bias[members]
                    x = x * weight + bias
                x = self.activation(x)
        return x  # (n, batch, 1)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return tuple(self._q_values(th.cat([features, actions], dim=1)).unbind(0))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        return self._q_values(th.cat([features, actions], dim=1), th.tensor([0], device=obs.device))[0]


class EnsembleCriticSACPolicy(FastSACPolicy):
    """
    SAC's MlpPolicy with the critics held as one batched :class:`EnsembleContinuousCritic` (and the actor of
    :class:`FastSACPolicy`).

    Takes SAC's ``MlpPolicy`` arguments (``net_arch``, ``n_critics``, ...) and:

    :param critic_layer_norm: LayerNorm after each hidden layer of the critics (see :class:`EnsembleContinuousCritic`)
    """

    def __init__(self, *args: Any, critic_layer_norm: bool = False, **kwargs: Any) -> None:
        self.critic_layer_norm = critic_layer_norm
        super().__init__(*args, **kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "critic_layer_norm": self.critic_layer_norm}

    # SB3 types SAC's critic as ContinuousCritic; EnsembleContinuousCritic is a drop-in, not a subclass
    def make_critic(  # type: ignore[override]
        self, features_extractor: BaseFeaturesExtractor | None = None
    ) -> EnsembleContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleContinuousCritic(**critic_kwargs, layer_norm=self.critic_layer_norm).to(self.device)


__all__ = ["EnsembleContinuousCritic", "EnsembleCriticSACPolicy", "FastSACPolicy", "MlpPolicy"]
