"""Cross-entropy method (CEM) trajectory optimiser, as used by PETS."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th

from sb3_mbrl.common.planning.base import Objective, TrajectoryOptimizer

# Truncation of the sampling normal, in standard deviations (PETS samples a normal truncated at 2 std).
TRUNCATION_STD = 2.0
SAMPLING_METHODS = ("truncated", "truncated_bounds", "clipped")


def truncated_standard_normal(
    shape: tuple[int, ...],
    bound: float = TRUNCATION_STD,
    generator: th.Generator | None = None,
    device: th.device | str = "cpu",
) -> th.Tensor:
    """
    Exact samples of a standard normal truncated to ``[-bound, bound]``, by inverting its CDF.

    ``u ~ U(Phi(-bound), Phi(bound))`` and ``z = Phi^-1(u) = sqrt(2) erfinv(2u - 1)``: one batched draw, no
    rejection loop.

    :param shape: shape of the returned tensor
    :param bound: truncation point in standard deviations
    :param generator: torch random generator
    :param device: torch device
    :return: samples in ``[-bound, bound]``
    """
    cdf_low = 0.5 * (1.0 + math.erf(-bound / math.sqrt(2.0)))
    u = th.rand(shape, generator=generator, device=device)
    u = cdf_low + (1.0 - 2.0 * cdf_low) * u
    z = math.sqrt(2.0) * th.erfinv(2.0 * u - 1.0)
    return z.clamp_(-bound, bound)


def truncated_normal(
    mean: th.Tensor,
    std: th.Tensor,
    low: th.Tensor,
    high: th.Tensor,
    num: int,
    generator: th.Generator | None = None,
) -> th.Tensor:
    """
    Exact samples of ``N(mean, std^2)`` truncated to ``[low, high]`` (elementwise), by inverting its CDF.

    ``u ~ U(Phi(a), Phi(b))`` with ``a = (low - mean) / std``, ``b = (high - mean) / std``, and
    ``x = mean + std * Phi^-1(u)``. Meant for means inside the bounds (then ``a <= 0 <= b`` and the CDF interval
    holds 0.5, which keeps the inversion accurate in float32). Entries with ``std = 0`` return the mean.

    :param mean: means, shape ``S`` (broadcastable with ``std``, ``low``, ``high``)
    :param std: standard deviations (>= 0)
    :param low: lower truncation bounds
    :param high: upper truncation bounds
    :param num: number of samples, prepended to the shape
    :param generator: torch random generator
    :return: samples of shape ``(num, *S)`` inside ``[low, high]``
    """
    shape = th.broadcast_shapes(mean.shape, std.shape, low.shape, high.shape)
    safe_std = std.clamp_min(1e-12)
    cdf_low = 0.5 * (1.0 + th.erf((low - mean) / safe_std / math.sqrt(2.0)))
    cdf_high = 0.5 * (1.0 + th.erf((high - mean) / safe_std / math.sqrt(2.0)))
    u = th.rand((num, *shape), generator=generator, device=mean.device)
    u = cdf_low + (cdf_high - cdf_low) * u
    z = math.sqrt(2.0) * th.erfinv((2.0 * u - 1.0).clamp(-1.0 + 1e-7, 1.0 - 1e-7))
    return th.maximum(th.minimum(mean + std * z, high), low)


def _n_elites(population_size: int, elite_fraction: float, n_elites: int | None) -> int:
    if n_elites is None:
        if not 0.0 < elite_fraction <= 1.0:
            raise ValueError(f"elite_fraction must be in (0, 1], got {elite_fraction}.")
        n_elites = max(1, int(round(elite_fraction * population_size)))
    if not 1 <= n_elites <= population_size:
        raise ValueError(f"n_elites must be in [1, population_size={population_size}], got {n_elites}.")
    return int(n_elites)


class CEMOptimizer(TrajectoryOptimizer):
    """
    Cross-Entropy Method trajectory optimiser, as used by PETS (Chua et al., 2018): https://arxiv.org/abs/1805.12114

    Original implementation: https://github.com/kchua/handful-of-trials

    Each iteration samples ``population_size`` action sequences from a diagonal Gaussian over the ``(H, A)`` plan,
    evaluates them in one batch, and refits mean and variance to the ``n_elites`` best, with momentum::

        mean = alpha * mean + (1 - alpha) * elite_mean
        var = alpha * var + (1 - alpha) * elite_var

    Sampling inside the bounds (``sampling``):

    * ``"truncated"`` (PETS, mbrl-lib): the standard deviation of each entry is first bounded by half its distance
      to the nearer bound, ``var_c = min(var, ((mean - low) / 2)^2, ((high - mean) / 2)^2)``, then the normal is
      truncated at 2 standard deviations (sampled exactly, by inverse CDF), so every sample lies inside the bounds
      without clipping. Caveat (also PETS's): the closer a mean gets to a bound, the less that entry is explored;
      a mean *on* a bound (e.g. a warm start filled with a bound value) can never leave it.
    * ``"truncated_bounds"``: the normal ``N(mean, var)`` truncated exactly to the action bounds (inverse CDF,
      :func:`truncated_normal`), with no shrinking of the variance: a mean on a bound still explores inwards.
    * ``"clipped"``: plain normal samples, clamped into the bounds (probability mass piles up on the bounds).

    :param action_low: lower action bounds, shape ``(A,)``
    :param action_high: upper action bounds, shape ``(A,)``
    :param horizon: number of planned steps ``H``
    :param population_size: number of action sequences sampled per iteration (PETS: 400 for cart-pole, 500 for
        HalfCheetah)
    :param elite_fraction: fraction of the population refitted to, used when ``n_elites`` is None (PETS: 0.1)
    :param n_elites: number of elites; overrides ``elite_fraction`` when given
    :param iterations: number of CEM iterations per call of :meth:`optimize` (PETS: 5)
    :param alpha: momentum of the mean and variance: ``new = alpha * old + (1 - alpha) * elite statistic``
        (PETS and mbrl-lib: 0.1)
    :param init_std: initial standard deviation as a fraction of the action range ``high - low``
        (0.25 gives PETS's initial variance ``(high - low)^2 / 16``)
    :param sampling: ``"truncated"`` (PETS), ``"truncated_bounds"`` or ``"clipped"``, see above
    :param return_mean: return the final mean (PETS) if True, else the best action sequence seen in any iteration
    :param var_threshold: stop early once every entry of the variance is below this value
        (PETS's ``epsilon`` is 0.001); 0 always runs ``iterations`` iterations
    :param generator: torch random generator used for all sampling; None for the global RNG
    :param device: torch device of the samples and of the plan
    """

    def __init__(
        self,
        action_low: np.ndarray | th.Tensor | Any,
        action_high: np.ndarray | th.Tensor | Any,
        horizon: int = 25,
        population_size: int = 400,
        elite_fraction: float = 0.1,
        n_elites: int | None = None,
        iterations: int = 5,
        alpha: float = 0.1,
        init_std: float = 0.25,
        sampling: str = "truncated",
        return_mean: bool = True,
        var_threshold: float = 0.0,
        generator: th.Generator | None = None,
        device: th.device | str = "cpu",
    ):
        super().__init__(action_low, action_high, horizon=horizon, generator=generator, device=device)
        if population_size < 1:
            raise ValueError(f"population_size must be >= 1, got {population_size}.")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}.")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}.")
        if init_std <= 0.0:
            raise ValueError(f"init_std must be > 0, got {init_std}.")
        if sampling not in SAMPLING_METHODS:
            raise ValueError(f"sampling must be one of {SAMPLING_METHODS}, got {sampling!r}.")
        self.population_size = int(population_size)
        self.n_elites = _n_elites(self.population_size, elite_fraction, n_elites)
        self.iterations = int(iterations)
        self.alpha = float(alpha)
        self.init_std = float(init_std)
        self.sampling = sampling
        self.return_mean = bool(return_mean)
        self.var_threshold = float(var_threshold)

    def _sample(self, mean: th.Tensor, var: th.Tensor, num: int) -> th.Tensor:
        shape = (num, *self.plan_shape)
        if self.sampling == "truncated":
            # PETS: bound the std by half the distance to the nearer bound, then truncate at 2 std
            to_low = (mean - self.action_low) / TRUNCATION_STD
            to_high = (self.action_high - mean) / TRUNCATION_STD
            var_c = th.minimum(var, th.minimum(to_low.square(), to_high.square()))
            noise = truncated_standard_normal(shape, TRUNCATION_STD, self.generator, self.device)
            # the clamp only guards against rounding: mean +- 2 std_c is inside the bounds by construction
            return self.clip(mean + var_c.sqrt() * noise)
        if self.sampling == "truncated_bounds":
            return truncated_normal(mean, var.sqrt(), self.action_low, self.action_high, num, self.generator)
        noise = th.randn(shape, generator=self.generator, device=self.device)
        return self.clip(mean + var.sqrt() * noise)

    def optimize(self, objective: Objective, init_mean: th.Tensor | None = None) -> th.Tensor:
        """
        Run the CEM iterations.

        :param objective: maps ``(N, H, A)`` action sequences to ``(N,)`` returns to maximise
        :param init_mean: initial mean ``(H, A)``, e.g. the shifted previous plan; None for the centre of the bounds
        :return: the final mean (``return_mean=True``) or the best sequence seen, shape ``(H, A)``, inside the bounds
        """
        mean = self._initial_mean(init_mean)
        var = (self.init_std * self.action_range).square().expand(self.plan_shape).clone()
        # best sequence seen, tracked on the device (no host synchronisation inside the loop)
        best_return = th.full((), -math.inf, device=self.device)
        best_sequence = mean.clone()
        elite_returns = returns = best_return[None]
        iteration = 0
        for iteration in range(1, self.iterations + 1):  # noqa: B007 (the count is reported in last_stats)
            samples = self._sample(mean, var, self.population_size)
            returns = self._evaluate(objective, samples)
            elite_returns, elite_idx = th.topk(returns, self.n_elites, sorted=True)
            elites = samples[elite_idx]
            improved = elite_returns[0] > best_return
            best_return = th.where(improved, elite_returns[0], best_return)
            best_sequence = th.where(improved, elites[0], best_sequence)
            mean = self.alpha * mean + (1.0 - self.alpha) * elites.mean(dim=0)
            var = self.alpha * var + (1.0 - self.alpha) * elites.var(dim=0, unbiased=False)
            if self.var_threshold > 0.0 and var.max().item() < self.var_threshold:
                break
        self.last_stats = {
            "best_return": best_return.item(),
            "elite_return_mean": elite_returns.mean().item(),
            "return_mean": returns.mean().item(),
            "std_mean": var.sqrt().mean().item(),
            "iterations": float(iteration),
            "population": float(self.population_size),
            "evaluations": float(iteration * self.population_size),
        }
        plan = mean if self.return_mean else best_sequence
        return self.clip(plan)
