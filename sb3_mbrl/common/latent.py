"""
Latent world-model pieces in the DreamerV3 line (https://arxiv.org/abs/2301.04104): the symlog transform, two-hot
targets on a symlog grid, MLPs with LayerNorm, the image encoder and decoder (CNNs), and a recurrent state-space
model (RSSM) with a deterministic GRU state and discrete stochastic latents, with the balanced KL losses and free
bits.

Shapes: time-major sequences ``(T, B, ...)``; a latent state is the pair ``(deter (B, deter_dim), stoch (B,
n_latents * n_classes))``, ``stoch`` a concatenation of one-hot vectors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch as th
from torch import nn
from torch.nn import functional as F


def symlog(x: th.Tensor) -> th.Tensor:
    """``sign(x) log(1 + |x|)`` (eq. 9 of DreamerV3): squashes large magnitudes, identity-like near 0."""
    return th.sign(x) * th.log1p(th.abs(x))


def symexp(x: th.Tensor) -> th.Tensor:
    """The inverse of :func:`symlog`: ``sign(x) (exp(|x|) - 1)``."""
    return th.sign(x) * th.expm1(th.abs(x))


class TwoHot(nn.Module):
    """
    Scalars as categorical distributions over ``n_bins`` equally spaced bins of the symlog scale (DreamerV3's reward
    and critic heads, eq. 10-11): a target ``y`` becomes the two-hot vector on ``symlog(y)``'s two neighbouring bins,
    the prediction is ``symexp`` of the expected bin.

    :param n_bins: number of bins (DreamerV3: 255)
    :param low: lowest bin on the symlog scale (DreamerV3: -20)
    :param high: highest bin on the symlog scale (DreamerV3: 20)
    """

    bins: th.Tensor

    def __init__(self, n_bins: int = 255, low: float = -20.0, high: float = 20.0) -> None:
        super().__init__()
        if n_bins < 2 or not low < high:
            raise ValueError(f"TwoHot needs n_bins >= 2 and low < high, got n_bins={n_bins}, low={low}, high={high}")
        self.register_buffer("bins", th.linspace(low, high, n_bins), persistent=False)

    @property
    def n_bins(self) -> int:
        return len(self.bins)

    def encode(self, y: th.Tensor) -> th.Tensor:
        """Two-hot vectors ``(*y.shape, n_bins)`` of ``symlog(y)`` (clipped to the grid), rows summing to 1."""
        x = symlog(y).clamp(float(self.bins[0]), float(self.bins[-1]))
        above = th.bucketize(x.contiguous(), self.bins).clamp(1, self.n_bins - 1)  # bins[above - 1] <= x <= bins[above]
        below = above - 1
        low, high = self.bins[below], self.bins[above]
        weight_above = (x - low) / (high - low)
        out = th.zeros(*x.shape, self.n_bins, dtype=x.dtype, device=x.device)
        out.scatter_(-1, below.unsqueeze(-1), (1.0 - weight_above).unsqueeze(-1))
        out.scatter_add_(-1, above.unsqueeze(-1), weight_above.unsqueeze(-1))
        return out

    def mean(self, logits: th.Tensor) -> th.Tensor:
        """The predicted scalar: ``symexp(E[bin])`` under ``softmax(logits)``, shape ``logits.shape[:-1]``."""
        return symexp((th.softmax(logits, dim=-1) * self.bins).sum(-1))

    def loss(self, logits: th.Tensor, target: th.Tensor) -> th.Tensor:
        """Cross-entropy of ``softmax(logits)`` with the two-hot encoding of ``target`` (no reduction)."""
        return -(self.encode(target.detach()) * F.log_softmax(logits, dim=-1)).sum(-1)


def mlp(n_in: int, hidden: Sequence[int], n_out: int | None, activation_fn: type[nn.Module] = nn.SiLU) -> nn.Sequential:
    """Linear, LayerNorm and activation per hidden layer (DreamerV3's blocks), then a linear output (None: none)."""
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(n_in, size, bias=False), nn.LayerNorm(size), activation_fn()]
        n_in = size
    if n_out is not None:
        layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class ChannelNorm(nn.Module):
    """LayerNorm over the channels of each pixel of ``(N, C, H, W)`` maps (DreamerV3's norm in its CNNs)."""

    def __init__(self, n_channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(n_channels)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def conv_halvings(height: int, width: int) -> int:
    """
    How many stride-2 convolutions (kernel 4, padding 1: each halves an even side exactly) the image CNNs use: halve
    while the smaller side is above 4 and both sides are even (64 x 64: 4, down to 4 x 4).

    :raises ValueError: for images too small or of odd sides, naming the fix
    """
    n = 0
    while min(height, width) > 4 and height % 2 == 0 and width % 2 == 0:
        height, width, n = height // 2, width // 2, n + 1
    if n < 1 or min(height, width) > 4:
        raise ValueError(
            f"the image CNN halves the image with stride-2 convolutions down to at most 4 x 4, which a "
            f"{height * 2**n} x {width * 2**n} image does not allow: resize the frames to 64 x 64 (e.g. "
            "sb3_mbrl.common.envs.PixelObservation(env, size=64))"
        )
    return n


class ConvEncoder(nn.Module):
    """
    DreamerV3's image encoder: stride-2 convolutions of kernel 4 (64 -> 32 -> 16 -> 8 -> 4 for 64 x 64 frames), widths
    ``depth * (1, 2, 4, 8, ...)``, each followed by a channel LayerNorm and SiLU, flattened, then a linear map to the
    embedding. Inputs: images ``(N, C, H, W)`` in ``[-0.5, 0.5]``.

    :param image_shape: ``(C, H, W)``
    :param depth: width of the first convolution
    :param embed_dim: size of the embedding
    """

    def __init__(self, image_shape: Sequence[int], depth: int, embed_dim: int) -> None:
        super().__init__()
        n_channels, height, width = (int(x) for x in image_shape)
        n = conv_halvings(height, width)
        layers: list[nn.Module] = []
        for i in range(n):
            out = depth * 2**i
            layers += [nn.Conv2d(n_channels, out, 4, stride=2, padding=1, bias=False), ChannelNorm(out), nn.SiLU()]
            n_channels = out
        self.convs = nn.Sequential(*layers)
        self.out_shape = (n_channels, height // 2**n, width // 2**n)
        self.linear = nn.Linear(n_channels * self.out_shape[1] * self.out_shape[2], embed_dim)

    def forward(self, images: th.Tensor) -> th.Tensor:
        return self.linear(self.convs(images).flatten(1))


class ConvDecoder(nn.Module):
    """
    The mirror of :class:`ConvEncoder`: a linear map of the model state to the smallest feature map, stride-2
    transposed convolutions of kernel 4 (channel LayerNorm and SiLU between them) back to ``(C, H, W)``; the output is
    the predicted image in ``[-0.5, 0.5]`` units (a Gaussian mean: DreamerV3's MSE on pixels).

    :param feature_dim: size of the model state
    :param image_shape: ``(C, H, W)``
    :param depth: width of the encoder's first convolution
    """

    def __init__(self, feature_dim: int, image_shape: Sequence[int], depth: int) -> None:
        super().__init__()
        n_channels, height, width = (int(x) for x in image_shape)
        n = conv_halvings(height, width)
        self.in_shape = (depth * 2 ** (n - 1), height // 2**n, width // 2**n)
        self.linear = nn.Linear(feature_dim, self.in_shape[0] * self.in_shape[1] * self.in_shape[2])
        layers: list[nn.Module] = []
        channels = self.in_shape[0]
        for i in reversed(range(n - 1)):
            out = depth * 2**i
            layers += [nn.ConvTranspose2d(channels, out, 4, stride=2, padding=1, bias=False), ChannelNorm(out), nn.SiLU()]
            channels = out
        layers.append(nn.ConvTranspose2d(channels, n_channels, 4, stride=2, padding=1))
        self.deconvs = nn.Sequential(*layers)

    def forward(self, features: th.Tensor) -> th.Tensor:
        """``(N, feature_dim)`` to images ``(N, C, H, W)``."""
        return self.deconvs(self.linear(features).reshape(len(features), *self.in_shape))


def zero_last_layer(net: nn.Sequential) -> None:
    """Zero the output layer: the reward and critic heads start at 0 (DreamerV3), instead of at random returns."""
    last = net[-1]
    assert isinstance(last, nn.Linear)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)


class LayerNormGRUCell(nn.Module):
    """
    DreamerV2/V3's GRU cell: one linear map of ``[input, state]``, LayerNorm, then reset, candidate and update gates,
    the update gate biased by -1 so that the state is kept by default.

    :param n_in: input size
    :param n_state: state size
    """

    def __init__(self, n_in: int, n_state: int) -> None:
        super().__init__()
        self.linear = nn.Linear(n_in + n_state, 3 * n_state, bias=False)
        self.norm = nn.LayerNorm(3 * n_state)

    def forward(self, x: th.Tensor, state: th.Tensor) -> th.Tensor:
        reset, candidate, update = self.norm(self.linear(th.cat([x, state], dim=-1))).chunk(3, dim=-1)
        reset = th.sigmoid(reset)
        candidate = th.tanh(reset * candidate)
        update = th.sigmoid(update - 1.0)
        return update * candidate + (1.0 - update) * state


class RSSMState(NamedTuple):
    """A batch of latent states: the GRU state ``deter`` and the concatenated one-hot latents ``stoch``."""

    deter: th.Tensor
    stoch: th.Tensor


class ObserveOutput(NamedTuple):
    """:meth:`RSSM.observe` over a sequence: ``(T, B, ...)`` posteriors, their logits, the priors' logits."""

    deter: th.Tensor
    stoch: th.Tensor
    post_logits: th.Tensor
    prior_logits: th.Tensor
    last: RSSMState


class RSSM(nn.Module):
    """
    Recurrent state-space model (PlaNet, DreamerV2/V3): ``h_t = GRU(h_{t-1}, MLP([z_{t-1}, a_{t-1}]))``, the prior
    ``p(z_t | h_t)`` and the posterior ``q(z_t | h_t, e_t)`` of an embedded observation ``e_t``, each ``n_latents``
    categoricals of ``n_classes`` classes mixed with ``unimix`` of the uniform distribution (DreamerV3: 1 %), sampled
    one-hot with straight-through gradients.

    :param embed_dim: size of the observation embedding ``e_t``
    :param action_dim: size of the (one-hot or continuous) action vector
    :param deter_dim: size of the GRU state ``h_t``
    :param n_latents: number of categorical latents
    :param n_classes: classes per categorical latent
    :param hidden_dim: width of the hidden layers between GRU, prior and posterior
    :param unimix: weight of the uniform distribution mixed into every categorical
    """

    def __init__(
        self,
        embed_dim: int,
        action_dim: int,
        deter_dim: int = 128,
        n_latents: int = 8,
        n_classes: int = 8,
        hidden_dim: int = 128,
        unimix: float = 0.01,
    ) -> None:
        super().__init__()
        if not 0.0 <= unimix < 1.0:
            raise ValueError(f"unimix must be in [0, 1), got {unimix}")
        self.embed_dim, self.action_dim = int(embed_dim), int(action_dim)
        self.deter_dim, self.n_latents, self.n_classes = int(deter_dim), int(n_latents), int(n_classes)
        self.unimix = float(unimix)
        self.stoch_dim = self.n_latents * self.n_classes
        self.img_in = mlp(self.stoch_dim + self.action_dim, [hidden_dim], None)
        self.gru = LayerNormGRUCell(hidden_dim, self.deter_dim)
        self.prior_net = mlp(self.deter_dim, [hidden_dim], self.stoch_dim)
        self.post_net = mlp(self.deter_dim + self.embed_dim, [hidden_dim], self.stoch_dim)

    @property
    def feature_dim(self) -> int:
        """Size of the model state ``[h, z]`` the heads, the actor and the critic read."""
        return self.deter_dim + self.stoch_dim

    def initial(self, batch_size: int, device: th.device | str = "cpu") -> RSSMState:
        """The state before the first step of an episode (zeros)."""
        return RSSMState(
            th.zeros(batch_size, self.deter_dim, device=device), th.zeros(batch_size, self.stoch_dim, device=device)
        )

    def features(self, state: RSSMState) -> th.Tensor:
        """``[h, z]``."""
        return th.cat([state.deter, state.stoch], dim=-1)

    def _mixed_logits(self, raw: th.Tensor) -> th.Tensor:
        """Log-probabilities ``(..., n_latents, n_classes)`` of the categoricals mixed with the uniform (unimix)."""
        raw = raw.reshape(*raw.shape[:-1], self.n_latents, self.n_classes)
        if self.unimix == 0.0:
            return F.log_softmax(raw, dim=-1)
        probs = (1.0 - self.unimix) * th.softmax(raw, dim=-1) + self.unimix / self.n_classes
        return th.log(probs)

    def sample(self, logits: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """
        One-hot samples (or modes) of the categoricals, flattened to ``(..., stoch_dim)``, with straight-through
        gradients (the sample forward, the gradient of the probabilities backward).

        :param logits: mixed log-probabilities ``(..., n_latents, n_classes)``
        :param deterministic: the most likely class instead of a sample
        """
        probs = logits.exp()
        if deterministic:
            index = probs.argmax(-1)
        else:
            index = th.multinomial(probs.reshape(-1, self.n_classes).detach(), 1).reshape(probs.shape[:-1])
        one_hot = F.one_hot(index, self.n_classes).to(probs.dtype)
        return (one_hot + probs - probs.detach()).reshape(*probs.shape[:-2], self.stoch_dim)

    def img_step(self, state: RSSMState, action: th.Tensor, deterministic: bool = False) -> tuple[RSSMState, th.Tensor]:
        """One prior step ``(h, z), a -> (h', z' ~ p(z' | h'))``; returns the new state and the prior's logits."""
        deter = self.gru(self.img_in(th.cat([state.stoch, action], dim=-1)), state.deter)
        prior_logits = self._mixed_logits(self.prior_net(deter))
        return RSSMState(deter, self.sample(prior_logits, deterministic)), prior_logits

    def obs_step(
        self, state: RSSMState, action: th.Tensor, embed: th.Tensor, deterministic: bool = False
    ) -> tuple[RSSMState, th.Tensor, th.Tensor]:
        """One posterior step: returns the state with ``z ~ q(z | h', e)``, the posterior's and the prior's logits."""
        deter = self.gru(self.img_in(th.cat([state.stoch, action], dim=-1)), state.deter)
        prior_logits = self._mixed_logits(self.prior_net(deter))
        post_logits = self._mixed_logits(self.post_net(th.cat([deter, embed], dim=-1)))
        return RSSMState(deter, self.sample(post_logits, deterministic)), post_logits, prior_logits

    def observe(
        self, embeds: th.Tensor, actions: th.Tensor, is_first: th.Tensor, state: RSSMState | None = None
    ) -> ObserveOutput:
        """
        Posterior states of a batch of sequences.

        :param embeds: ``(T, B, embed_dim)``
        :param actions: ``(T, B, action_dim)``, ``actions[t]`` the action taken *before* ``embeds[t]``
        :param is_first: ``(T, B)``, 1 where an episode starts: the state and the action are reset to zeros
        :param state: the state before the first step (None: zeros)
        """
        n_steps, batch = embeds.shape[:2]
        if state is None:
            state = self.initial(batch, embeds.device)
        deters, stochs, posts, priors = [], [], [], []
        for t in range(n_steps):
            keep = (1.0 - is_first[t].float()).unsqueeze(-1)
            state = RSSMState(state.deter * keep, state.stoch * keep)
            state, post_logits, prior_logits = self.obs_step(state, actions[t] * keep, embeds[t])
            deters.append(state.deter)
            stochs.append(state.stoch)
            posts.append(post_logits)
            priors.append(prior_logits)
        return ObserveOutput(th.stack(deters), th.stack(stochs), th.stack(posts), th.stack(priors), state)

    @staticmethod
    def kl(logits_p: th.Tensor, logits_q: th.Tensor) -> th.Tensor:
        """``KL(p || q)`` of the categoricals, summed over the latents: shape ``logits.shape[:-2]``."""
        return (logits_p.exp() * (logits_p - logits_q)).sum((-1, -2))

    def kl_losses(
        self, post_logits: th.Tensor, prior_logits: th.Tensor, free_nats: float = 1.0
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        DreamerV3's balanced KL (eq. 5): the dynamics loss ``max(free, KL(sg(q) || p))`` trains the prior towards the
        posterior, the representation loss ``max(free, KL(q || sg(p)))`` the posterior towards the prior; below
        ``free_nats`` (free bits) neither has a gradient.

        :return: ``(dyn_loss, rep_loss, kl)``, no reduction; ``kl`` the plain ``KL(q || p)``, detached
        """
        dyn = self.kl(post_logits.detach(), prior_logits)
        rep = self.kl(post_logits, prior_logits.detach())
        return th.clamp(dyn, min=free_nats), th.clamp(rep, min=free_nats), dyn.detach()
