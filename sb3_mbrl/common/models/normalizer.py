"""Running-free, data-fitted normalisation stored as module buffers (restored by ``load_state_dict``)."""

from __future__ import annotations

import torch as th
from torch import nn


class Normalizer(nn.Module):
    """
    Affine normaliser ``(x - mean) / std`` fitted from data.

    The statistics are buffers, so they travel with the owning module's ``state_dict`` (and with SB3's
    ``save()``/``load()``). Columns with (near) zero spread, such as one-hot columns never seen active, keep
    ``std = 1``.

    :param size: number of features
    :param eps: spread below which a column is treated as constant
    """

    # buffers registered in __init__ (typed here: nn.Module's __getattr__ returns ``Tensor | Module``)
    mean: th.Tensor
    std: th.Tensor
    fitted: th.Tensor

    def __init__(self, size: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.size = size
        self.eps = eps
        self.register_buffer("mean", th.zeros(size))
        self.register_buffer("std", th.ones(size))
        self.register_buffer("fitted", th.zeros((), dtype=th.bool))

    @th.no_grad()
    def fit(self, data: th.Tensor) -> None:
        """Set mean and std from ``data`` of shape ``(n, size)``."""
        if data.dim() != 2 or data.shape[1] != self.size:
            raise ValueError(f"Normalizer.fit expects shape (n, {self.size}), got {tuple(data.shape)}")
        data = data.to(self.mean.device, self.mean.dtype)
        self.mean.copy_(data.mean(dim=0))
        std = data.std(dim=0, unbiased=False) if data.shape[0] > 1 else th.ones_like(self.std)
        self.std.copy_(th.where(std < self.eps, th.ones_like(std), std))
        self.fitted.fill_(True)

    def normalize(self, x: th.Tensor) -> th.Tensor:
        return (x - self.mean) / self.std

    def denormalize(self, x: th.Tensor) -> th.Tensor:
        return x * self.std + self.mean
