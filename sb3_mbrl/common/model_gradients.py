"""
Differentiable imagination: one step of an :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel` through which
gradients reach the observations and actions that went in (the pathwise / reparameterised gradients of stochastic
value gradients, https://arxiv.org/abs/1510.09142, and MAAC, https://arxiv.org/abs/2005.08068).

``EnsembleDynamicsModel.sample()`` runs under ``torch.no_grad()`` (imagination for the replay buffer needs no
graph); :func:`reparameterized_step` is the same prediction with its graph kept: a random elite per row (MBPO's TS1
assignment) and, with a Gaussian head, ``mean + std * eps`` with ``eps`` drawn outside the graph. The model's own
parameters should take no gradient from an agent's loss: :func:`frozen_parameters` switches ``requires_grad`` off
for a block of code (the backward pass then also skips their weight gradients).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

import torch as th
from torch import nn

from sb3_mbrl.common.models import EnsembleDynamicsModel


class DifferentiableStep(NamedTuple):
    """One imagined step whose ``next_obs`` and ``reward`` carry gradients to the step's inputs."""

    next_obs: th.Tensor  # (batch, obs_dim)
    reward: th.Tensor  # (batch,)
    terminal: th.Tensor  # (batch,) float in [0, 1]: 1 terminated (known fn), or the learned probability


def check_reparameterizable(model: EnsembleDynamicsModel, owner: str) -> None:
    """Raise a one-line ``ValueError`` when the model's prediction cannot be reparameterised (a mixture head, whose
    component draw is discrete) or takes Discrete actions (no action gradient)."""
    if model.n_components > 1:
        raise ValueError(
            f"{owner} backpropagates through the model's samples, and a mixture head (n_components="
            f"{model.n_components}) draws a discrete component: use n_components=1"
        )
    if model.discrete_actions:
        raise ValueError(f"{owner} differentiates the model with respect to the actions: it needs Box actions")


def reparameterized_step(
    model: EnsembleDynamicsModel,
    obs: th.Tensor,
    action: th.Tensor,
    generator: th.Generator | None = None,
    termination_gradient: bool = False,
) -> DifferentiableStep:
    """
    Imagine one step for a batch of rows, keeping the graph from ``obs`` and ``action`` to the outputs.

    Each row goes through one random elite (a random permutation split evenly over the elites, as
    ``sample(propagation="random")``); a probabilistic head adds ``exp(logvar / 2) * std * eps`` with standard normal
    ``eps`` (the reparameterisation trick: the noise is an input, the gradient flows through mean and std). The
    reward is the model's ``reward_fn`` where it has one (differentiated too), else its learned reward. The terminal
    flag is the model's ``termination_fn`` (0/1), else with a learned head the classifier's probability (sigmoid of
    the elites' mean logit), else 0; it carries no gradient (it masks the later terms of a return), except the learned
    probability with ``termination_gradient=True``.

    :param model: a fitted model with ``n_components == 1`` and Box actions (:func:`check_reparameterizable`)
    :param obs: ``(batch, obs_dim)`` raw observations
    :param action: ``(batch, act_dim)`` buffer-space actions (in [-1, 1] for SB3's off-policy agents)
    :param generator: torch generator for the member assignment and the noise (default: torch's global RNG)
    :param termination_gradient: keep the graph of the learned termination probability (to ``obs`` and ``action``),
        so that a return weighted by it is differentiated through the chance of terminating; a known termination
        function's 0/1 flag has no gradient either way
    :return: :class:`DifferentiableStep`
    """
    x_norm = model.input_normalizer.normalize(model.make_inputs(obs, action))
    # the grouped forward pass of sample(): each elite sees one contiguous block of rows (one batched matmul)
    mean, logvar = model._assign_and_forward(x_norm, "random", generator)
    pred = model.target_normalizer.denormalize(mean)
    if logvar is not None:
        gen_device = generator.device if generator is not None else model.device
        eps = th.randn(pred.shape, generator=generator, device=gen_device).to(model.device)
        pred = pred + th.exp(0.5 * logvar) * model.target_normalizer.std * eps
    obs_t = model.encode_obs(obs)
    act_t = model.encode_action(action)
    next_obs = model.next_obs_of(obs_t, act_t, pred[:, : model.delta_dim])
    if model.reward_fn is not None:
        reward = model.reward_fn(obs_t, act_t, next_obs).reshape(-1).float()
    else:
        reward = pred[:, model.delta_dim]
    with th.set_grad_enabled(termination_gradient and th.is_grad_enabled()):  # a graph only on request
        if model.termination_fn is not None:
            terminal = model.termination_fn(obs_t, act_t, next_obs).reshape(-1).float()
        elif model.learn_termination:
            terminal = th.sigmoid(model.termination_logits(x_norm, next_obs, model.elite_idx).mean(dim=0))
        else:
            terminal = th.zeros_like(reward)
    return DifferentiableStep(next_obs, reward, terminal if termination_gradient else terminal.detach())


@contextmanager
def frozen_parameters(*modules: nn.Module) -> Iterator[None]:
    """
    Switch ``requires_grad`` off for the parameters of ``modules`` inside the block, and back to what each was after
    it: a loss backpropagated inside reaches the modules' inputs but leaves their ``.grad`` untouched.
    """
    params = [p for m in modules for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    try:
        for p in params:
            p.requires_grad_(False)
        yield
    finally:
        for p, flag in zip(params, flags, strict=True):
            p.requires_grad_(flag)


__all__ = ["DifferentiableStep", "check_reparameterizable", "frozen_parameters", "reparameterized_step"]
