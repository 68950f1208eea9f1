"""
MuZero's networks (representation, dynamics, prediction) as a Stable-Baselines3 policy whose ``predict`` runs a tree
search over the learned latent model; the value transform and the categorical (two-hot) support of values and rewards.

Paper: https://arxiv.org/abs/1911.08265 (appendix F: the value transform and the support; appendix G: the scaling of
the hidden states).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_mbrl.common.planning import MCTS, SearchResult

#: epsilon of the value transform (appendix F)
VALUE_TRANSFORM_EPS = 1e-3


def value_transform(x: th.Tensor, eps: float = VALUE_TRANSFORM_EPS) -> th.Tensor:
    """``h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x`` (appendix F; Pohlen et al., 2018, https://arxiv.org/abs/1805.11593)."""
    return th.sign(x) * (th.sqrt(th.abs(x) + 1.0) - 1.0) + eps * x


def inverse_value_transform(y: th.Tensor, eps: float = VALUE_TRANSFORM_EPS) -> th.Tensor:
    """The inverse of :func:`value_transform`: ``sign(y) (((sqrt(1 + 4 eps (|y| + 1 + eps)) - 1) / (2 eps))^2 - 1)``."""
    root = (th.sqrt(1.0 + 4.0 * eps * (th.abs(y) + 1.0 + eps)) - 1.0) / (2.0 * eps)
    return th.sign(y) * (root**2 - 1.0)


def scalar_to_support(x: th.Tensor, support_size: int) -> th.Tensor:
    """
    Two-hot encoding of transformed scalars on the support ``-support_size, ..., support_size``: ``x`` (clipped to the
    support) is split between its two neighbouring integers, so that the expectation over the support is ``x``.

    :param x: any shape of already transformed values
    :param support_size: the support's half width ``S`` (``2 S + 1`` bins)
    :return: shape ``(*x.shape, 2 S + 1)``, rows summing to 1
    """
    x = x.clamp(-support_size, support_size)
    low = x.floor()
    upper_weight = x - low
    index = (low + support_size).long()
    out = th.zeros(*x.shape, 2 * support_size + 1, dtype=x.dtype, device=x.device)
    out.scatter_(-1, index.unsqueeze(-1), (1.0 - upper_weight).unsqueeze(-1))
    # at x = S the upper neighbour is outside the support, with weight 0: clamp its index instead of dropping it
    upper = (index + 1).clamp(max=2 * support_size)
    out.scatter_add_(-1, upper.unsqueeze(-1), th.where(index + 1 <= 2 * support_size, upper_weight, 0.0).unsqueeze(-1))
    return out


def support_to_scalar(logits: th.Tensor, support_size: int) -> th.Tensor:
    """Expectation of ``softmax(logits)`` over the support, mapped back by :func:`inverse_value_transform`."""
    support = th.arange(-support_size, support_size + 1, dtype=logits.dtype, device=logits.device)
    return inverse_value_transform((th.softmax(logits, dim=-1) * support).sum(-1))


def scale_hidden_state(state: th.Tensor) -> th.Tensor:
    """Min-max scale each latent vector into [0, 1] (appendix G), as the representation and dynamics outputs are."""
    low = state.min(dim=-1, keepdim=True).values
    high = state.max(dim=-1, keepdim=True).values
    return (state - low) / (high - low).clamp(min=1e-5)


def scale_gradient(tensor: th.Tensor, scale: float) -> th.Tensor:
    """The identity forward; the gradient backward multiplied by ``scale`` (appendix G, for the dynamics' 1/2)."""
    return tensor * scale + tensor.detach() * (1.0 - scale)


def _mlp(n_in: int, hidden: Sequence[int], n_out: int, activation_fn: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(n_in, size), activation_fn()]
        n_in = size
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


def _np_elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


def _np_silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-x))


#: numpy versions of the activations, for the search's forward passes (any other activation runs in torch)
NUMPY_ACTIVATIONS: dict[type[nn.Module], Callable[[np.ndarray], np.ndarray]] = {
    nn.ReLU: lambda x: np.maximum(x, 0.0),
    nn.ELU: _np_elu,
    nn.Tanh: np.tanh,
    nn.SiLU: _np_silu,
}


def _np_softmax(logits: np.ndarray) -> np.ndarray:
    exp = np.exp(logits - logits.max())
    return exp / exp.sum()


def _np_inverse_value_transform(y: float, eps: float = VALUE_TRANSFORM_EPS) -> float:
    root = (np.sqrt(1.0 + 4.0 * eps * (abs(y) + 1.0 + eps)) - 1.0) / (2.0 * eps)
    return float(np.sign(y) * (root**2 - 1.0))


def _np_scale(state: np.ndarray) -> np.ndarray:
    low, high = state.min(), state.max()
    return (state - low) / max(high - low, 1e-5)


class LatentNode:
    """A state of the search: a latent vector and its prediction ``f(s)`` (prior and value), computed once."""

    __slots__ = ("latent", "prior", "value")

    def __init__(self, latent: np.ndarray, prior: np.ndarray, value: float) -> None:
        self.latent = latent
        self.prior = prior
        self.value = value


class LatentSearchModel:
    """
    The :class:`~sb3_mbrl.common.planning.SearchModel` over MuZero's learned latent model: ``root`` is the
    representation ``h(o)``, ``step`` the dynamics ``g(s, a)`` (never terminal: MuZero learns no termination; the
    absorbing states past an episode's end are trained to value 0 and reward 0), each state carries ``f(s)``.

    A search makes one small forward pass per simulation, where torch's per-call overhead dominates: with a numpy
    version of the activation (:data:`NUMPY_ACTIVATIONS`) and CPU weights, the passes run in numpy (float64, on the
    networks' current weights read at each ``root``), else in torch.

    :param policy: the policy whose networks are searched
    """

    def __init__(self, policy: MuZeroPolicy) -> None:
        self.policy = policy
        self._weights: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def _use_numpy(self) -> bool:
        return self.policy.activation_fn in NUMPY_ACTIVATIONS and self.policy.device.type == "cpu"

    def _read_weights(self) -> None:
        nets = dict(
            representation=self.policy.representation_net,
            dynamics=self.policy.dynamics_net,
            reward=self.policy.reward_net,
            prediction=self.policy.prediction_net,
        )
        self._weights = {
            name: [
                (layer.weight.detach().double().numpy().T, layer.bias.detach().double().numpy())
                for layer in net
                if isinstance(layer, nn.Linear)
            ]
            for name, net in nets.items()
        }

    def _mlp(self, name: str, x: np.ndarray) -> np.ndarray:
        activation = NUMPY_ACTIVATIONS[self.policy.activation_fn]
        layers = self._weights[name]
        for weight, bias in layers[:-1]:
            x = activation(x @ weight + bias)
        weight, bias = layers[-1]
        return x @ weight + bias

    def _node(self, latent: np.ndarray) -> LatentNode:
        out = self._mlp("prediction", latent)
        n_actions, size = self.policy.n_actions, self.policy.support_size
        value = float(_np_softmax(out[n_actions:]) @ np.arange(-size, size + 1))
        return LatentNode(latent, _np_softmax(out[:n_actions]), _np_inverse_value_transform(value))

    def _torch_node(self, latent: th.Tensor) -> LatentNode:
        logits, value = self.policy.prediction(latent)
        prior = th.softmax(logits, dim=-1)[0].double().cpu().numpy()
        return LatentNode(latent.cpu().numpy(), prior, float(value[0]))

    def root(self, observation: Any) -> LatentNode:
        obs = np.asarray(observation, dtype=np.float64).reshape(-1)
        if self._use_numpy():
            self._read_weights()
            return self._node(_np_scale(self._mlp("representation", obs)))
        with th.no_grad():
            return self._torch_node(self.policy.represent(th.as_tensor(obs, device=self.policy.device).reshape(1, -1)))

    def step(self, state: LatentNode, action: int) -> tuple[LatentNode, float, bool]:
        if self._use_numpy():
            inputs = np.concatenate([state.latent, np.eye(self.policy.n_actions)[action]])
            size = self.policy.support_size
            reward = float(_np_softmax(self._mlp("reward", inputs)) @ np.arange(-size, size + 1))
            latent = _np_scale(self._mlp("dynamics", inputs))
            return self._node(latent), _np_inverse_value_transform(reward), False
        with th.no_grad():
            actions = th.as_tensor([action], dtype=th.long, device=self.policy.device)
            latent_t = th.as_tensor(state.latent, dtype=th.float32, device=self.policy.device).reshape(1, -1)
            next_latent, reward_t = self.policy.dynamics(latent_t, actions)
            return self._torch_node(next_latent), float(reward_t[0]), False

    def observation(self, state: LatentNode) -> LatentNode:
        return state


class MuZeroPolicy(BasePolicy):
    """
    MuZero's three networks, small MLPs, and the tree search over them (https://arxiv.org/abs/1911.08265):

    - representation ``h(o) -> s``, the latent state scaled into [0, 1];
    - dynamics ``g(s, a) -> (s', r)``, ``s'`` scaled into [0, 1], the reward as logits over the support;
    - prediction ``f(s) -> (policy logits, value logits)``.

    Values and rewards are learned as categorical distributions over the integers ``-support_size .. support_size``
    of the transformed scale :func:`value_transform`. ``predict`` runs :class:`~sb3_mbrl.common.planning.MCTS` (PUCT
    with the prediction's prior, the predicted value at the leaves, min-max normalised Q values) from each observation.
    ``deterministic=True`` takes the most visited action, without root noise, with the search's random numbers
    restarted from ``seed`` at every call (the same observation always gets the same action);
    ``deterministic=False`` adds the root's Dirichlet noise and samples from the visit counts at ``temperature=1``.

    :param observation_space: the env's observation space (a flat Box)
    :param action_space: the env's action space (Discrete)
    :param lr_schedule: learning rate schedule of the optimizer (its value at progress 1 sets Adam's rate)
    :param net_arch: hidden layer sizes of each of the three networks
    :param latent_dim: size of the latent state
    :param activation_fn: activation function of the hidden layers
    :param support_size: half width ``S`` of the support of values and rewards (``2 S + 1`` bins, after the transform)
    :param weight_decay: Adam's L2 weight decay (the paper's ``1e-4``)
    :param mcts_kwargs: settings of :class:`~sb3_mbrl.common.planning.MCTS` under its own names (``n_simulations``,
        ``c_puct``, ``gamma``, ``dirichlet_alpha``, ``exploration_fraction``, ...); PUCT with the prediction's prior
        and value, without rollouts, are set here
    :param seed: seed of the searches of ``predict``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: Sequence[int] = (64, 64),
        latent_dim: int = 32,
        activation_fn: type[nn.Module] = nn.ELU,
        support_size: int = 20,
        weight_decay: float = 1e-4,
        mcts_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(observation_space, action_space)
        assert isinstance(action_space, spaces.Discrete) and observation_space.shape is not None
        if support_size < 1:
            raise ValueError(f"support_size must be >= 1, got {support_size}")
        self.net_arch = list(net_arch)
        self.latent_dim = int(latent_dim)
        self.activation_fn = activation_fn
        self.support_size = int(support_size)
        self.weight_decay = float(weight_decay)
        self.mcts_kwargs = dict(mcts_kwargs or {})
        self.seed = int(seed)
        self.n_actions = int(action_space.n)
        n_obs = int(np.prod(observation_space.shape))
        n_support = 2 * self.support_size + 1
        self.representation_net = _mlp(n_obs, self.net_arch, self.latent_dim, activation_fn)
        self.dynamics_net = _mlp(self.latent_dim + self.n_actions, self.net_arch, self.latent_dim, activation_fn)
        self.reward_net = _mlp(self.latent_dim + self.n_actions, self.net_arch, n_support, activation_fn)
        self.prediction_net = _mlp(self.latent_dim, self.net_arch, self.n_actions + n_support, activation_fn)
        for head in (self.reward_net, self.prediction_net):
            # the outputs start at reward 0, value 0 and a uniform prior (as LightZero's last_linear_layer_init_zero):
            # a random initial model would otherwise give Q values whose noise the min-max normalisation stretches to
            # [0, 1], and the first searches would follow that noise instead of exploring
            last = cast(nn.Linear, head[-1])
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
        self.optimizer = th.optim.Adam(self.parameters(), lr=lr_schedule(1), weight_decay=self.weight_decay)
        self.search_model = LatentSearchModel(self)
        self.planner = self.make_planner(np.random.default_rng([self.seed, 0]))
        self.last_search_stats: dict[str, float] = {}

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            latent_dim=self.latent_dim,
            activation_fn=self.activation_fn,
            support_size=self.support_size,
            weight_decay=self.weight_decay,
            mcts_kwargs=self.mcts_kwargs,
            seed=self.seed,
            lr_schedule=self._dummy_schedule,
        )
        return data

    # ------------------------------------------------------------------ the three networks

    def represent(self, obs: th.Tensor) -> th.Tensor:
        """``h(o)``: observations ``(batch, n_obs)`` to latent states ``(batch, latent_dim)`` in [0, 1]."""
        return scale_hidden_state(self.representation_net(obs.float().reshape(len(obs), -1)))

    def dynamics_logits(self, latent: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``g(s, a)``: the next latent states (in [0, 1]) and the reward logits over the support."""
        inputs = th.cat([latent, nn.functional.one_hot(actions.long(), self.n_actions).float()], dim=-1)
        return scale_hidden_state(self.dynamics_net(inputs)), self.reward_net(inputs)

    def dynamics(self, latent: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``g(s, a)`` with the reward as a scalar (``(batch,)``)."""
        next_latent, reward_logits = self.dynamics_logits(latent, actions)
        return next_latent, support_to_scalar(reward_logits, self.support_size)

    def prediction_logits(self, latent: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``f(s)``: the policy logits ``(batch, n_actions)`` and the value logits over the support."""
        out = self.prediction_net(latent)
        return out[:, : self.n_actions], out[:, self.n_actions :]

    def prediction(self, latent: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``f(s)`` with the value as a scalar (``(batch,)``)."""
        policy_logits, value_logits = self.prediction_logits(latent)
        return policy_logits, support_to_scalar(value_logits, self.support_size)

    # ------------------------------------------------------------------ search

    def make_planner(self, rng: np.random.Generator) -> MCTS:
        """A PUCT search over the latent model, drawing its random numbers from ``rng``."""
        prior_fn: Callable[[Any], np.ndarray] = lambda node: node.prior  # noqa: E731
        value_fn: Callable[[Any], float] = lambda node: node.value  # noqa: E731
        return MCTS(
            self.search_model,
            self.action_space,
            **{
                **self.mcts_kwargs,
                "selection": "puct",
                "rollout_depth": 0,
                "prior_fn": prior_fn,
                "value_fn": value_fn,
            },
            seed=rng,
        )

    def search(self, observation: np.ndarray, temperature: float, add_exploration_noise: bool) -> SearchResult:
        """One search from ``observation`` (one row) with the policy's own random numbers."""
        return self.planner.search(observation, temperature=temperature, add_exploration_noise=add_exploration_noise)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        rows = observation.float().reshape(len(observation), -1).cpu().numpy()
        results = []
        for obs in rows:
            if deterministic:  # restarted random numbers: the same observation gets the same action
                planner = self.make_planner(np.random.default_rng([self.seed, 1]))
                results.append(planner.search(obs, temperature=0.0, add_exploration_noise=False))
            else:
                results.append(self.search(obs, temperature=1.0, add_exploration_noise=True))
        self.last_search_stats = {key: float(np.mean([r.stats[key] for r in results])) for key in results[0].stats}
        return th.as_tensor([r.action for r in results], dtype=th.long, device=self.device)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)
