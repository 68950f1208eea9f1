"""
Double Q-learning's target for SB3's DQN, attached through the ``q_net_target`` alias rather than a new ``train()``.

Double DQN (van Hasselt, Guez and Silver 2016): https://arxiv.org/abs/1509.06461

SB3's ``DQN.train()`` bootstraps with ``q_net_target(next_obs).max(dim=1)``: the target network both selects and
evaluates the next action, so its noise is maximised over (overestimation). :class:`DoubleQTarget` stands in for
the alias: the online network selects the action, the target network evaluates it, and every entry of the row holds
that value, so that ``.max(dim=1)`` in ``train()`` returns exactly Double DQN's target. Its parameters are the
target network's only, so SB3's Polyak update of ``q_net_target.parameters()`` is unchanged, and nothing new is
saved (``q_net_target`` is an alias of ``policy.q_net_target``, which is what ``save()`` stores).
"""

from __future__ import annotations

import torch as th
from stable_baselines3 import DQN
from torch import nn


class DoubleQTarget(nn.Module):
    """
    A target network whose every output column is ``Q_target(s', argmax_a Q_online(s', a))``.

    :param online: the online Q-network (selects the next action; held by reference, not registered as a
        submodule, so that ``parameters()`` are the target network's only)
    :param target: the target Q-network (evaluates it)
    """

    def __init__(self, online: nn.Module, target: nn.Module) -> None:
        super().__init__()
        self.target = target
        self._online = (online,)  # a tuple: not a registered submodule

    @property
    def online(self) -> nn.Module:
        """The online Q-network that selects the next action."""
        return self._online[0]

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """:return: (batch, n_actions), each row filled with the target network's value of the online argmax"""
        target_q = self.target(obs)
        action = self.online(obs).argmax(dim=1, keepdim=True)
        return th.gather(target_q, dim=1, index=action).expand_as(target_q)


def attach_double_q(algo: DQN) -> None:
    """
    Make an SB3 DQN (or subclass) train on Double DQN's targets: replace its ``q_net_target`` alias by a
    :class:`DoubleQTarget` over its ``q_net`` and ``policy.q_net_target``. Call it after ``_setup_model()`` (and
    after each ``load()``), or override ``_create_aliases`` as :class:`~sb3_mbrl.DynaDQN` does.

    :param algo: the DQN whose alias to replace
    """
    algo.q_net_target = DoubleQTarget(algo.policy.q_net, algo.policy.q_net_target)  # type: ignore[assignment]
