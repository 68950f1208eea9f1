"""
The three components of World Models (Ha & Schmidhuber 2018, https://arxiv.org/abs/1803.10122): the VAE ("V", an
observation to a latent ``z``), the MDN-RNN ("M", an LSTM over ``(z_t, a_t)`` with a mixture of Gaussians over
``z_{t+1}``, and here reward and termination heads so that the model is an environment) and the controller ("C", a
linear map of ``[z_t, h_t]`` to the action, its parameters one flat vector for CMA-ES).

Shapes: latents ``(N, z_dim)``; sequences batch-major ``(B, T, ...)``; the LSTM state is the pair ``(h, c)``, each
``(N, hidden_dim)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

#: the image size of the paper's convolutional VAE
IMAGE_SIZE = 64
#: clamp of the log standard deviations (VAE posterior, mixture components)
LOG_STD_MIN, LOG_STD_MAX = -7.0, 3.0


def to_model_action(action_space: spaces.Space, env_actions: np.ndarray) -> np.ndarray:
    """Env actions ``(N, ...)`` as the MDN-RNN reads them ``(N, action_dim)``: one-hot (Discrete), or rescaled from
    the bounds to [-1, 1] (Box)."""
    if isinstance(action_space, spaces.Discrete):
        index = np.asarray(env_actions).astype(np.int64).reshape(-1) - int(action_space.start)
        return np.eye(int(action_space.n), dtype=np.float32)[index]
    assert isinstance(action_space, spaces.Box)
    low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
    flat = np.asarray(env_actions, dtype=np.float64).reshape(-1, len(low))
    return (2.0 * (flat - low) / (high - low) - 1.0).clip(-1.0, 1.0).astype(np.float32)


def _mlp(n_in: int, hidden: Sequence[int], n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(n_in, size), nn.ReLU()]
        n_in = size
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


#: Burda et al. (2016)'s activity threshold on the variance of a latent dimension's posterior mean across the data
ACTIVITY_THRESHOLD = 0.01
#: the decoder's last activation for images (:class:`VAE`'s ``image_output``)
IMAGE_OUTPUTS = ("sigmoid", "linear")


class VAE(nn.Module):
    """
    The vision model: a Gaussian posterior ``q(z | o) = N(mu(o), sigma(o)^2)`` and a decoder ``o = D(z)``, trained with
    the squared reconstruction error plus the KL to ``N(0, I)``, the KL clipped below at ``kl_tolerance * z_dim``
    nats (the paper's code, ``kl_tolerance=0.5``: the latent keeps half a nat per dimension free).

    - **Images** (``image_shape`` given: 64 x 64 with 1 or 3 channels, uint8 in [0, 255], channels last or first):
      the paper's CNN, four convolutions of kernel 4 and stride 2 (widths ``cnn_channels``, 64 -> 31 -> 14 -> 6 -> 2)
      and four transposed convolutions of kernels 5, 5, 6, 6 and stride 2 (1 -> 5 -> 13 -> 30 -> 64) with a sigmoid
      output; the reconstruction error is summed over the pixels scaled to [0, 1].
    - **Vectors** (``image_shape=None``): MLPs of ``net_arch`` units on the observations standardised by
      :meth:`set_normalizer` (the statistics of the stored data).

    :param obs_dim: size of a flat observation (for images, the number of pixel values)
    :param z_dim: size of the latent (the paper's 32 for CarRacing)
    :param image_shape: the image shape (H, W, C) or (C, H, W); None for flat vector observations
    :param net_arch: hidden layer sizes of the MLP encoder and decoder (vectors)
    :param cnn_channels: widths of the four convolutions (images; the paper's (32, 64, 128, 256))
    :param image_output: the decoder's last activation for images: ``"sigmoid"`` (the paper's) or ``"linear"`` (no
        activation, as DreamerV3's decoder). On frames with a uniform white or black background (classic-control
        renders) the sigmoid saturates there and Adam keeps pushing it, so every pixel decodes as the background; a
        linear output has no such plateau. Its reconstructions can leave [0, 1]: clip them to display
    """

    obs_mean: th.Tensor
    obs_std: th.Tensor

    def __init__(
        self,
        obs_dim: int,
        z_dim: int = 32,
        image_shape: tuple[int, ...] | None = None,
        net_arch: Sequence[int] = (64, 64),
        cnn_channels: Sequence[int] = (32, 64, 128, 256),
        image_output: str = "sigmoid",
    ) -> None:
        super().__init__()
        if image_output not in IMAGE_OUTPUTS:
            raise ValueError(f"image_output must be one of {IMAGE_OUTPUTS}, got {image_output!r}")
        self.image_output = image_output
        self.obs_dim, self.z_dim = int(obs_dim), int(z_dim)
        self.image_shape = tuple(image_shape) if image_shape is not None else None
        self.register_buffer("obs_mean", th.zeros(self.obs_dim))
        self.register_buffer("obs_std", th.ones(self.obs_dim))
        if self.image_shape is None:
            self.encoder: nn.Module = _mlp(self.obs_dim, net_arch, 2 * self.z_dim)
            self.decoder: nn.Module = _mlp(self.z_dim, list(net_arch)[::-1], self.obs_dim)
            return
        if len(cnn_channels) != 4:
            raise ValueError(f"cnn_channels must hold the widths of the 4 convolutions, got {cnn_channels!r}")
        self.channels_first = self.image_shape[0] in (1, 3) and self.image_shape[-1] not in (1, 3)
        n_channels = self.image_shape[0] if self.channels_first else self.image_shape[-1]
        c1, c2, c3, c4 = (int(c) for c in cnn_channels)
        self.encoder = nn.Sequential(
            nn.Conv2d(n_channels, c1, 4, stride=2), nn.ReLU(),
            nn.Conv2d(c1, c2, 4, stride=2), nn.ReLU(),
            nn.Conv2d(c2, c3, 4, stride=2), nn.ReLU(),
            nn.Conv2d(c3, c4, 4, stride=2), nn.ReLU(),
            nn.Flatten(),
            nn.Linear(c4 * 2 * 2, 2 * self.z_dim),
        )  # fmt: skip
        self.decoder = nn.Sequential(
            nn.Linear(self.z_dim, 4 * c4),
            nn.Unflatten(1, (4 * c4, 1, 1)),
            nn.ConvTranspose2d(4 * c4, c3, 5, stride=2), nn.ReLU(),
            nn.ConvTranspose2d(c3, c2, 5, stride=2), nn.ReLU(),
            nn.ConvTranspose2d(c2, c1, 6, stride=2), nn.ReLU(),
            nn.ConvTranspose2d(c1, n_channels, 6, stride=2),
            nn.Sigmoid() if image_output == "sigmoid" else nn.Identity(),
        )  # fmt: skip
        if image_output == "linear":
            last = cast(nn.ConvTranspose2d, self.decoder[-2])
            assert last.bias is not None
            with th.no_grad():  # start at mid-grey, as the sigmoid's output does
                last.bias.fill_(0.5)

    @property
    def is_image(self) -> bool:
        return self.image_shape is not None

    def set_normalizer(self, observations: np.ndarray) -> None:
        """Standardise vector observations with the mean and std of ``observations`` ``(n, obs_dim)`` (images: no-op)."""
        if self.is_image or len(observations) == 0:
            return
        obs = np.asarray(observations, dtype=np.float64)
        self.obs_mean.copy_(th.as_tensor(obs.mean(0), dtype=th.float32))
        self.obs_std.copy_(th.as_tensor(np.maximum(obs.std(0), 1e-6), dtype=th.float32))

    def preprocess(self, obs: th.Tensor) -> th.Tensor:
        """Flat observations ``(N, obs_dim)`` to the encoder's input: ``(N, C, 64, 64)`` in [0, 1], or standardised."""
        obs = obs.float()
        if not self.is_image:
            return (obs - self.obs_mean) / self.obs_std
        assert self.image_shape is not None
        images = obs.reshape(len(obs), *self.image_shape) / 255.0
        return images if self.channels_first else images.permute(0, 3, 1, 2)

    def encode(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The posterior's ``(mu, log_std)``, each ``(N, z_dim)``, of flat observations ``(N, obs_dim)``."""
        mu, log_std = self.encoder(self.preprocess(obs)).chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    @th.no_grad()
    def active_units(self, obs: th.Tensor, threshold: float = ACTIVITY_THRESHOLD, chunk: int = 256) -> int:
        """
        The number of active latent dimensions on ``obs`` ``(N, obs_dim)``: those whose posterior mean varies across the
        observations with a variance above ``threshold`` (Burda et al. 2016, https://arxiv.org/abs/1509.00519, their
        0.01). A VAE with none has collapsed: ``z`` is the prior's noise whatever the frame, so M learns noise and C
        reads a near-constant input.

        :param obs: flat observations, as stored
        :param threshold: the variance above which a dimension counts as active
        :param chunk: observations encoded at a time (memory)
        """
        if len(obs) < 2:
            return 0
        means = th.cat([self.encode(obs[i : i + chunk])[0] for i in range(0, len(obs), chunk)])
        return int((means.var(0) > threshold).sum())

    def decode(self, z: th.Tensor) -> th.Tensor:
        """The reconstruction in the encoder's input units (``(N, C, 64, 64)``: in [0, 1] with the sigmoid output; or
        standardised vectors)."""
        return self.decoder(z)

    def loss(self, obs: th.Tensor, kl_tolerance: float = 0.5) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        The VAE loss on a batch of flat observations: ``recon + max(KL, kl_tolerance * z_dim)``, means over the batch.

        :return: the loss, the reconstruction error and the (unclipped) KL
        """
        target = self.preprocess(obs)
        mu, log_std = self.encoder(target).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        z = mu + th.randn_like(mu) * log_std.exp()
        recon = ((self.decode(z) - target) ** 2).flatten(1).sum(-1).mean()
        kl = (0.5 * (mu**2 + (2 * log_std).exp() - 1.0) - log_std).sum(-1).mean()
        return recon + th.clamp(kl, min=kl_tolerance * self.z_dim), recon, kl


class MixtureParams(NamedTuple):
    """A factorised mixture over ``z``: per latent dimension, ``n_mixtures`` weighted Gaussians ``(N, z_dim, K)``."""

    log_weights: th.Tensor
    means: th.Tensor
    log_stds: th.Tensor


class MDNRNN(nn.Module):
    """
    The memory model: an LSTM over ``[z_t, a_t]`` whose output ``h_{t+1}`` parameterises ``p(z_{t+1} | h_{t+1})``, a
    mixture of ``n_mixtures`` Gaussians per latent dimension (the paper's factorised MDN, K = 5), plus the reward
    ``r_{t+1}`` (squared error) and the termination logit of the step (binary cross-entropy; the paper's Doom model
    has this head). Sampling with a temperature ``tau`` (the paper's eq. in section 4.5) divides the mixture logits
    by ``tau`` and multiplies the variances by ``tau``: ``tau > 1`` makes the dream more uncertain.

    :param z_dim: size of the latent
    :param action_dim: size of the action vector (one-hot for Discrete actions, in [-1, 1] for Box)
    :param hidden_dim: size of the LSTM state (the paper's 256 for CarRacing)
    :param n_mixtures: mixture components per latent dimension (the paper's 5)
    """

    def __init__(self, z_dim: int, action_dim: int, hidden_dim: int = 256, n_mixtures: int = 5) -> None:
        super().__init__()
        self.z_dim, self.action_dim = int(z_dim), int(action_dim)
        self.hidden_dim, self.n_mixtures = int(hidden_dim), int(n_mixtures)
        self.cell = nn.LSTMCell(self.z_dim + self.action_dim, self.hidden_dim)
        self.mdn = nn.Linear(self.hidden_dim, 3 * self.z_dim * self.n_mixtures)
        self.reward_head = nn.Linear(self.hidden_dim, 1)
        self.done_head = nn.Linear(self.hidden_dim, 1)

    def initial_state(self, n: int, device: th.device | str = "cpu") -> tuple[th.Tensor, th.Tensor]:
        zeros = th.zeros(n, self.hidden_dim, device=device)
        return zeros, zeros.clone()

    def step(
        self, z: th.Tensor, action: th.Tensor, state: tuple[th.Tensor, th.Tensor]
    ) -> tuple[th.Tensor, th.Tensor]:
        """One LSTM step on ``[z_t, a_t]``: the new state ``(h_{t+1}, c_{t+1})``."""
        h, c = self.cell(th.cat([z, action], dim=-1), state)
        return h, c

    def mixture(self, h: th.Tensor) -> MixtureParams:
        """The mixture over the next latent from LSTM outputs ``h`` ``(..., hidden_dim)``."""
        out = self.mdn(h).reshape(*h.shape[:-1], self.z_dim, 3 * self.n_mixtures)
        logits, means, log_stds = out.split(self.n_mixtures, dim=-1)
        return MixtureParams(F.log_softmax(logits, dim=-1), means, log_stds.clamp(LOG_STD_MIN, LOG_STD_MAX))

    def heads(self, h: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The predicted reward and termination logit, each ``h.shape[:-1]``."""
        return self.reward_head(h).squeeze(-1), self.done_head(h).squeeze(-1)

    @staticmethod
    def nll(mixture: MixtureParams, z: th.Tensor) -> th.Tensor:
        """``-log p(z)`` per latent dimension, ``z.shape``: log-sum-exp over the components."""
        z = z.unsqueeze(-1)
        log_prob = -0.5 * ((z - mixture.means) / mixture.log_stds.exp()) ** 2 - mixture.log_stds - 0.5 * math.log(2 * math.pi)
        return -th.logsumexp(mixture.log_weights + log_prob, dim=-1)

    def sample(self, mixture: MixtureParams, temperature: float = 1.0, generator: th.Generator | None = None) -> th.Tensor:
        """
        ``z ~ p(z)`` at temperature ``tau``: per dimension a component drawn from ``softmax(logits / tau)``, then its
        Gaussian with the standard deviation times ``sqrt(tau)`` (``tau = 0``: the mean of the likeliest component).
        """
        if temperature <= 0:
            index = mixture.log_weights.argmax(-1, keepdim=True)
            return mixture.means.gather(-1, index).squeeze(-1)
        probs = th.softmax(mixture.log_weights / temperature, dim=-1)
        flat = probs.reshape(-1, self.n_mixtures)
        index = th.multinomial(flat, 1, generator=generator).reshape(*probs.shape[:-1], 1)
        mean = mixture.means.gather(-1, index).squeeze(-1)
        std = mixture.log_stds.gather(-1, index).squeeze(-1).exp() * math.sqrt(temperature)
        noise = th.randn(mean.shape, generator=generator, device=mean.device)
        return mean + std * noise

    def loss(
        self,
        z: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        terminals: th.Tensor,
        starts: th.Tensor,
        reward_coef: float = 1.0,
        done_coef: float = 1.0,
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        The MDN-RNN loss on a batch of sequences of records ``(z_t, a_{t-1}, r_t, first_t, terminal_t)`` (the layout of
        :class:`~sb3_mbrl.common.sequence_replay.SequenceReplay`): the LSTM reads ``[z_t, a_{t+1}]`` (the record
        ``t + 1`` holds the action taken at ``t``), restarting where ``first_t``, and predicts ``z_{t+1}``,
        ``r_{t+1}`` and ``terminal_{t+1}``; steps whose target starts a new episode are masked out.

        :param z: ``(B, T, z_dim)`` latents (samples of the VAE's posterior)
        :param actions: ``(B, T, action_dim)``
        :param rewards: ``(B, T)``
        :param terminals: ``(B, T)`` (1 where the step ended the episode by termination)
        :param starts: ``(B, T)`` (1 where an episode starts)
        :param reward_coef: weight of the reward loss
        :param done_coef: weight of the termination loss
        :return: the loss and its parts (detached): ``z_nll`` (per latent dimension), ``reward_loss``, ``done_loss``
        """
        batch, length = z.shape[:2]
        state = self.initial_state(batch, z.device)
        outputs = []
        for t in range(length - 1):
            keep = (1.0 - starts[:, t]).unsqueeze(-1)
            state = self.step(z[:, t], actions[:, t + 1], (state[0] * keep, state[1] * keep))
            outputs.append(state[0])
        h = th.stack(outputs, dim=1)  # (B, T - 1, hidden)
        mask = 1.0 - starts[:, 1:]
        n_valid = mask.sum().clamp(min=1.0)
        z_nll = (self.nll(self.mixture(h), z[:, 1:]).mean(-1) * mask).sum() / n_valid
        reward_pred, done_logit = self.heads(h)
        reward_loss = (((reward_pred - rewards[:, 1:]) ** 2) * mask).sum() / n_valid
        done_loss = (F.binary_cross_entropy_with_logits(done_logit, terminals[:, 1:], reduction="none") * mask).sum() / n_valid
        loss = z_nll + reward_coef * reward_loss + done_coef * done_loss
        parts = dict(z_nll=z_nll.detach(), reward_loss=reward_loss.detach(), done_loss=done_loss.detach())
        return loss, parts


class Controller(nn.Module):
    """
    The controller ``a = C([z, h])``: linear (``net_arch=()``, the paper's) or a tiny tanh MLP, its parameters one
    flat vector (the CMA-ES search space). Box actions: ``tanh`` of the output in [-1, 1] (rescaled to the bounds by
    the policy); Discrete actions: the argmax over ``n`` outputs.

    :param n_in: input size (``z_dim + hidden_dim``)
    :param n_out: the action vector's size
    :param net_arch: hidden layer sizes (empty: linear)
    :param discrete: Discrete actions (argmax) or Box (tanh)
    """

    params: th.Tensor

    def __init__(self, n_in: int, n_out: int, net_arch: Sequence[int] = (), discrete: bool = False) -> None:
        super().__init__()
        self.n_in, self.n_out, self.net_arch, self.discrete = int(n_in), int(n_out), [int(n) for n in net_arch], discrete
        sizes = [self.n_in, *self.net_arch, self.n_out]
        self.shapes = [(sizes[i + 1], sizes[i]) for i in range(len(sizes) - 1)]
        self.n_params = sum(rows * cols + rows for rows, cols in self.shapes)
        # the current controller, saved with the policy (CMA-ES writes its mean here)
        self.register_buffer("params", th.zeros(self.n_params))

    def forward_batch(self, params: th.Tensor, x: th.Tensor) -> th.Tensor:
        """
        The outputs of ``N`` controllers, one per row: ``params`` ``(N, n_params)`` or ``(n_params,)`` (shared),
        ``x`` ``(N, n_in)``.

        :return: ``(N, n_out)``: in [-1, 1] (Box) or the one-hot argmax (Discrete)
        """
        if params.dim() == 1:
            params = params.unsqueeze(0).expand(len(x), -1)
        offset, out = 0, x
        for i, (rows, cols) in enumerate(self.shapes):
            weight = params[:, offset : offset + rows * cols].reshape(-1, rows, cols)
            offset += rows * cols
            bias = params[:, offset : offset + rows]
            offset += rows
            out = th.bmm(weight, out.unsqueeze(-1)).squeeze(-1) + bias
            if i < len(self.shapes) - 1:
                out = th.tanh(out)
        if self.discrete:
            return F.one_hot(out.argmax(-1), self.n_out).float()
        return th.tanh(out)
