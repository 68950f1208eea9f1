"""
Cheaper SAC updates with SB3's own ``SAC.train()``: the same networks, the same random draws, the same updates.

Model-based agents run 10-20 SAC updates per env step, and on a CPU with SAC's small MLPs an update is mostly
overhead, not arithmetic (benchmarks/README.md, "Speed": a 64x64 update costs ~4.5 ms, of which the matmuls are
well under 1 ms). ``SAC.train()`` calls three things of the policy: ``actor.action_log_prob``, ``critic(...)`` and
``critic_target(...)``. :class:`FastSACPolicy` replaces two of them by cheaper equivalents:

- :class:`FastActor` computes the squashed Gaussian's sample and log-probability in closed form instead of building
  a ``torch.distributions.Normal`` per call (whose argument validation and bookkeeping are a large part of the
  actor's time). The operations are those of SB3's ``SquashedDiagGaussianDistribution`` in the same order, the
  noise is drawn by the same ``normal_`` call, so the results are equal bit for bit.
- :class:`FastContinuousCritic`, in the pass where ``SAC.train()`` differentiates the critic with respect to the
  actor's actions (the actor loss: actions that require a gradient), evaluates the Q-networks with detached weights,
  so the backward pass computes no critic weight gradients there. Those gradients were never used: the next
  ``critic.optimizer.zero_grad()`` clears them before the critic's own backward pass (set_to_none, SB3's
  default), so the updates are unchanged bit for bit; the actor's gradient is the same matmul either way.

``torch.compile`` of these modules was measured and is slower on the CPU at these sizes (see benchmarks/README.md,
"Speed"); it is not used here.
"""

from __future__ import annotations

import math

import torch as th
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn
from torch.nn import functional as F

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # the constant of torch.distributions.Normal.log_prob, as it computes it


class FastActor(Actor):
    """
    SB3's SAC ``Actor`` whose :meth:`action_log_prob` needs no ``torch.distributions`` object (bit-identical results;
    with gSDE it falls back to SB3's own path).
    """

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        if self.use_sde or not isinstance(self.action_dist, SquashedDiagGaussianDistribution):
            return super().action_log_prob(obs)
        mean_actions, log_std, _ = self.get_action_dist_params(obs)
        # SquashedDiagGaussianDistribution.log_prob_from_params, step by step: DiagGaussian's std, Normal.rsample
        # (the same normal_ draw), tanh, Normal.log_prob summed over the action dimensions, the tanh correction
        action_std = th.ones_like(mean_actions) * log_std.exp()
        noise = th.empty(mean_actions.shape, dtype=mean_actions.dtype, device=mean_actions.device).normal_()
        gaussian_actions = mean_actions + noise * action_std
        actions = th.tanh(gaussian_actions)
        var = action_std**2
        log_prob = -((gaussian_actions - mean_actions) ** 2) / (2 * var) - action_std.log() - _LOG_SQRT_2PI
        log_prob = log_prob.sum(dim=1) if log_prob.dim() > 1 else log_prob.sum()
        log_prob -= th.sum(th.log(1 - actions**2 + self.action_dist.epsilon), dim=1)
        return actions, log_prob


def _detached_sequential(net: nn.Sequential, x: th.Tensor) -> th.Tensor | None:
    """``net(x)`` with every ``nn.Linear``'s weights detached, or None if ``net`` holds anything but linear layers and
    parameter-free modules (then the caller runs it as it is)."""
    for module in net:
        if isinstance(module, nn.Linear):
            bias = module.bias.detach() if module.bias is not None else None
            x = F.linear(x, module.weight.detach(), bias)
        elif next(module.parameters(recurse=True), None) is None:
            x = module(x)
        else:
            return None
    return x


class FastContinuousCritic(ContinuousCritic):
    """
    SB3's ``ContinuousCritic`` that, when the actions require a gradient (SAC's actor loss), evaluates its
    Q-networks with detached weights: the gradient reaches the actions (and the actor) but not the critic's weights,
    whose gradients from that pass SAC's next critic update clears unused.
    """

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        if not (actions.requires_grad and th.is_grad_enabled()):
            return super().forward(obs, actions)
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        qvalue_input = th.cat([features, actions], dim=1)
        out = []
        for q_net in self.q_networks:
            assert isinstance(q_net, nn.Sequential)
            q = _detached_sequential(q_net, qvalue_input)
            if q is None:
                return super().forward(obs, actions)
            out.append(q)
        return tuple(out)


class FastSACPolicy(SACPolicy):
    """
    SAC's ``MlpPolicy`` with :class:`FastActor` and :class:`FastContinuousCritic`: the same parameters, random
    draws and updates as SB3's, bit for bit, in less CPU time per update. Takes SAC's ``MlpPolicy`` arguments.
    """

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> FastActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return FastActor(**actor_kwargs).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> FastContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return FastContinuousCritic(**critic_kwargs).to(self.device)


__all__ = ["FastActor", "FastContinuousCritic", "FastSACPolicy"]
