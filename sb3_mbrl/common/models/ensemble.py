"""Ensemble layers: all members of an ensemble computed in one batched matmul per layer."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any, cast

import torch as th
from torch import nn
from torch.nn import functional as F

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "silu": nn.SiLU,
    "swish": nn.SiLU,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "tanh": nn.Tanh,
    "leaky_relu": nn.LeakyReLU,
}

# Weight decays of the MBPO paper's 4 x 200 model (hidden layers then output layer).
MBPO_WEIGHT_DECAYS = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)


# In-place forms of the activations, used where autograd does not need the layer's output (planning, rollouts): they
# overwrite the fresh matmul output instead of allocating another tensor of the same size.
_INPLACE_ACTIVATIONS: dict[type[nn.Module], Callable[[Any, th.Tensor], th.Tensor]] = {
    nn.SiLU: lambda module, x: F.silu(x, inplace=True),
    nn.ReLU: lambda module, x: F.relu(x, inplace=True),
    nn.ELU: lambda module, x: F.elu(x, module.alpha, inplace=True),
    nn.LeakyReLU: lambda module, x: F.leaky_relu(x, module.negative_slope, inplace=True),
}


def get_activation(activation: str | type[nn.Module]) -> nn.Module:
    """Instantiate an activation given by name (``"silu"``, ``"relu"``, ...) or class."""
    if isinstance(activation, str):
        try:
            return ACTIVATIONS[activation.lower()]()
        except KeyError as err:
            raise ValueError(
                f"Unknown activation {activation!r}: use one of {sorted(ACTIVATIONS)} or an nn.Module class"
            ) from err
    return activation()


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers evaluated together: ``y[e] = x[e] @ W[e] + b[e]``.

    :param n_members: number of ensemble members
    :param in_features: input size
    :param out_features: output size
    :param weight_decay: L2 coefficient of this layer (:meth:`decay_loss` is the penalty; the dynamics model applies
        it as its Adam optimiser's per-layer weight decay, the same gradient step)
    """

    def __init__(self, n_members: int, in_features: int, out_features: int, weight_decay: float = 0.0) -> None:
        super().__init__()
        self.n_members = n_members
        self.in_features = in_features
        self.out_features = out_features
        self.weight_decay = weight_decay
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.zeros(n_members, 1, out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # Truncated normal with std 1 / (2 sqrt(fan_in)), as the MBPO reference implementation.
        std = 1.0 / (2.0 * math.sqrt(self.in_features))
        nn.init.trunc_normal_(self.weight, std=std, a=-2 * std, b=2 * std)
        nn.init.zeros_(self.bias)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: ``(n, batch, in_features)`` with ``n`` the number of members used, or ``(batch, in_features)``
            (the same input for every member)
        :param members: indices of the members to use (default: all)
        :return: ``(n, batch, out_features)``
        """
        weight: th.Tensor = self.weight
        bias: th.Tensor = self.bias
        if members is not None:
            if isinstance(members, th.Tensor) and members.dim() == 1:
                # the rows of weight[members], without the overhead of advanced indexing (measured 3-5x cheaper for
                # the small gathers of planning and rollouts, where it is paid once per layer and call)
                weight, bias = weight.index_select(0, members), bias.index_select(0, members)
            else:
                weight, bias = weight[members], bias[members]
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(weight.shape[0], -1, -1)
        return th.baddbmm(bias, x, weight)

    def decay_loss(self) -> th.Tensor:
        return self.weight_decay * 0.5 * (self.weight**2).sum()

    def extra_repr(self) -> str:
        return f"n_members={self.n_members}, in={self.in_features}, out={self.out_features}, wd={self.weight_decay}"


class EnsembleMLP(nn.Module):
    """
    An MLP ensemble: each layer is an :class:`EnsembleLinear`, so a forward pass over all members costs one
    batched matmul per layer (no Python loop over members).

    :param n_members: number of ensemble members
    :param in_features: input size
    :param out_features: output size
    :param hidden_sizes: sizes of the hidden layers
    :param activation: activation name (``"silu"`` as in PETS/MBPO, ``"relu"``, ...) or class
    :param weight_decays: one L2 coefficient per layer (hidden layers then output). None uses the MBPO paper's
        values for four hidden layers, and a linear ramp from 2.5e-5 to 1e-4 for other depths.
    """

    def __init__(
        self,
        n_members: int,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        activation: str | type[nn.Module] = "silu",
        weight_decays: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        sizes = [in_features, *hidden_sizes, out_features]
        n_layers = len(sizes) - 1
        if weight_decays is None:
            if n_layers == len(MBPO_WEIGHT_DECAYS):
                weight_decays = MBPO_WEIGHT_DECAYS
            else:
                weight_decays = [2.5e-5 + (1e-4 - 2.5e-5) * i / max(n_layers - 1, 1) for i in range(n_layers)]
        if len(weight_decays) != n_layers:
            raise ValueError(f"weight_decays needs one value per layer ({n_layers}), got {len(weight_decays)}")
        self.n_members = n_members
        self.layers = nn.ModuleList(
            EnsembleLinear(n_members, sizes[i], sizes[i + 1], float(weight_decays[i])) for i in range(n_layers)
        )
        self.activation = get_activation(activation)

    def forward(self, x: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """
        :param x: ``(n, batch, in)`` or ``(batch, in)``
        :param members: indices of the members to use (default: all); ``n`` must match
        :return: ``(n, batch, out)``
        """
        inplace = _INPLACE_ACTIVATIONS.get(type(self.activation))
        for i, layer in enumerate(self.layers):
            x = layer(x, members)
            if i < len(self.layers) - 1:
                # the layer's output is a fresh tensor: without autograd it can be activated in place
                x = inplace(self.activation, x) if inplace is not None and not x.requires_grad else self.activation(x)
        return x

    def decay_loss(self) -> th.Tensor:
        return th.stack([layer.decay_loss() for layer in cast(Iterable[EnsembleLinear], self.layers)]).sum()
