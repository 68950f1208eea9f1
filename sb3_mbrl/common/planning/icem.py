"""Improved cross-entropy method (iCEM) with coloured noise and elite memory."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th

from sb3_mbrl.common.planning.base import Objective, TrajectoryOptimizer, shift_plan
from sb3_mbrl.common.planning.cem import _n_elites


def colored_noise(
    beta: float,
    num: int,
    horizon: int,
    action_dim: int,
    generator: th.Generator | None = None,
    device: th.device | str = "cpu",
) -> th.Tensor:
    """
    Gaussian noise with power spectrum ``S(f) ~ 1 / f^beta`` along the time axis, unit variance per entry.

    The noise is synthesised in the frequency domain, in one batch: complex Gaussian coefficients at the
    ``H // 2 + 1`` non-negative frequencies ``f = k / H`` are scaled by ``f^(-beta / 2)`` (the zero frequency gets
    the scale of the lowest non-zero one, ``f = 1 / H``), the zero and Nyquist coefficients are made real, and
    ``torch.fft.irfft`` brings them back to time. The result is divided by its exact (analytic) standard
    deviation, so every entry has unit variance whatever ``beta``. ``beta = 0`` is white noise; larger ``beta``
    gives smoother action sequences (iCEM's default is 3).

    :param beta: exponent of the power spectrum
    :param num: number of sequences ``N``
    :param horizon: sequence length ``H`` (the coloured axis)
    :param action_dim: number of independent channels ``A``
    :param generator: torch random generator
    :param device: torch device
    :return: noise of shape ``(N, H, A)``
    """
    n_freq = horizon // 2 + 1
    freqs = th.arange(n_freq, dtype=th.float32, device=device) / horizon
    freqs[0] = 1.0 / horizon
    scale = freqs.pow(-beta / 2.0)
    shape = (num, action_dim, n_freq)
    real = th.randn(shape, generator=generator, device=device)
    imag = th.randn(shape, generator=generator, device=device)
    # real-valued zero (and, for even H, Nyquist) coefficients, with the variance of a full complex coefficient
    imag[..., 0] = 0.0
    real[..., 0] *= math.sqrt(2.0)
    if horizon % 2 == 0 and horizon > 1:
        imag[..., -1] = 0.0
        real[..., -1] *= math.sqrt(2.0)
    spectrum = th.complex(real * scale, imag * scale)
    noise = th.fft.irfft(spectrum, n=horizon, dim=-1)
    # Var(x_t) = (2 s_0^2 + 4 sum_{0<k<H/2} s_k^2 + 2 s_{H/2}^2) / H^2  (the last term only for even H)
    weights = th.full((n_freq,), 4.0, device=device)
    weights[0] = 2.0
    if horizon % 2 == 0 and horizon > 1:
        weights[-1] = 2.0
    std = (weights * scale.square()).sum().sqrt() / horizon
    return (noise / std).transpose(1, 2).contiguous()


class ICEMOptimizer(TrajectoryOptimizer):
    """
    Improved Cross-Entropy Method (iCEM): https://arxiv.org/abs/2008.06389

    Original implementation: https://github.com/martius-lab/iCEM

    CEM with the additions of Pinneri et al. (2020), each switchable:

    * coloured noise: samples are ``mean + std * eps`` with ``eps`` of power spectrum ``1 / f^beta`` along time
      (:func:`colored_noise`), clipped into the bounds;
    * a population that shrinks at each iteration ``i``: ``N_i = max(round(N * population_decay^-i), min_population)``;
    * elites kept between iterations: the best ``keep_elite_fraction`` of the elites of iteration ``i - 1`` join
      (on top of the ``N_i`` fresh samples) the population of iteration ``i`` and are re-evaluated;
    * elites kept between MPC steps: at the first iteration, the same fraction of the previous call's final elites,
      shifted one step forward in time (the new last step comes from a fresh sample), joins the population. This
      assumes one call of :meth:`optimize` per environment step; call :meth:`reset` at episode boundaries;
    * the mean itself is added to the population at the last iteration (``add_mean_last_iteration``);
    * momentum ``alpha`` on mean and standard deviation: ``new = alpha * old + (1 - alpha) * elite statistic``.

    The plan returned is the best action sequence evaluated in this call (iCEM executes the best one), or the
    final mean with ``return_mean=True``.

    :param action_low: lower action bounds, shape ``(A,)``
    :param action_high: upper action bounds, shape ``(A,)``
    :param horizon: number of planned steps ``H``
    :param population_size: number of fresh samples at the first iteration, ``N``
    :param elite_fraction: fraction of ``population_size`` taken as elites, used when ``n_elites`` is None
    :param n_elites: number of elites ``K`` (iCEM's default is 10 for its small budgets); overrides ``elite_fraction``
    :param iterations: number of iterations per call of :meth:`optimize` (iCEM: 3 to 4)
    :param population_decay: factor ``gamma`` by which the population shrinks at each iteration (iCEM: 1.25)
    :param min_population: lower bound of the number of fresh samples; None for ``2 * n_elites``
    :param keep_elite_fraction: fraction ``xi`` of the elites carried to the next iteration and, shifted, to the
        next step (iCEM: 0.3); 0 disables both
    :param shift_elites: carry the shifted elites over to the next call (the "memory" of iCEM)
    :param noise_beta: exponent ``beta`` of the coloured noise, 0 for white noise (iCEM's default 3.0; it is tuned
        per task, e.g. 0.25 for HalfCheetah running in the iCEM settings)
    :param alpha: momentum of mean and standard deviation (iCEM: 0.1)
    :param init_std: initial standard deviation as a fraction of the action range ``high - low``
        (0.25 is iCEM's 0.5 for actions in ``[-1, 1]``)
    :param add_mean_last_iteration: add the current mean to the population of the last iteration
    :param return_mean: return the final mean instead of the best sequence evaluated in this call
    :param generator: torch random generator used for all sampling; None for the global RNG
    :param device: torch device of the samples and of the plan
    """

    def __init__(
        self,
        action_low: np.ndarray | th.Tensor | Any,
        action_high: np.ndarray | th.Tensor | Any,
        horizon: int = 25,
        population_size: int = 300,
        elite_fraction: float = 0.1,
        n_elites: int | None = None,
        iterations: int = 3,
        population_decay: float = 1.25,
        min_population: int | None = None,
        keep_elite_fraction: float = 0.3,
        shift_elites: bool = True,
        noise_beta: float = 3.0,
        alpha: float = 0.1,
        init_std: float = 0.25,
        add_mean_last_iteration: bool = True,
        return_mean: bool = False,
        generator: th.Generator | None = None,
        device: th.device | str = "cpu",
    ):
        super().__init__(action_low, action_high, horizon=horizon, generator=generator, device=device)
        if population_size < 1:
            raise ValueError(f"population_size must be >= 1, got {population_size}.")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}.")
        if population_decay < 1.0:
            raise ValueError(f"population_decay must be >= 1 (the population shrinks), got {population_decay}.")
        if not 0.0 <= keep_elite_fraction <= 1.0:
            raise ValueError(f"keep_elite_fraction must be in [0, 1], got {keep_elite_fraction}.")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}.")
        if init_std <= 0.0:
            raise ValueError(f"init_std must be > 0, got {init_std}.")
        if noise_beta < 0.0:
            raise ValueError(f"noise_beta must be >= 0, got {noise_beta}.")
        self.population_size = int(population_size)
        self.n_elites = _n_elites(self.population_size, elite_fraction, n_elites)
        self.iterations = int(iterations)
        self.population_decay = float(population_decay)
        if min_population is None:
            min_population = min(2 * self.n_elites, self.population_size)
        if not self.n_elites <= min_population <= self.population_size:
            raise ValueError(
                f"min_population must be in [n_elites={self.n_elites}, population_size={self.population_size}], "
                f"got {min_population}."
            )
        self.min_population = int(min_population)
        self.keep_elite_fraction = float(keep_elite_fraction)
        self.n_kept = int(round(self.keep_elite_fraction * self.n_elites))
        self.shift_elites = bool(shift_elites)
        self.noise_beta = float(noise_beta)
        self.alpha = float(alpha)
        self.init_std = float(init_std)
        self.add_mean_last_iteration = bool(add_mean_last_iteration)
        self.return_mean = bool(return_mean)
        self._step_elites: th.Tensor | None = None

    def reset(self) -> None:
        """Drop the elites carried over from the previous MPC step (call at episode boundaries)."""
        self._step_elites = None

    def population_at(self, iteration: int) -> int:
        """Number of fresh samples at iteration ``iteration`` (0-based)."""
        return max(int(round(self.population_size * self.population_decay ** (-iteration))), self.min_population)

    def _sample(self, mean: th.Tensor, std: th.Tensor, num: int) -> th.Tensor:
        noise = colored_noise(self.noise_beta, num, self.horizon, self.action_dim, self.generator, self.device)
        return self.clip(mean + std * noise)

    def optimize(self, objective: Objective, init_mean: th.Tensor | None = None) -> th.Tensor:
        """
        Run the iCEM iterations.

        :param objective: maps ``(N, H, A)`` action sequences to ``(N,)`` returns to maximise
        :param init_mean: initial mean ``(H, A)``, e.g. the shifted previous plan; None for the centre of the bounds
        :return: the best sequence evaluated in this call (or the final mean with ``return_mean=True``),
            shape ``(H, A)``, inside the bounds
        """
        mean = self._initial_mean(init_mean)
        std = (self.init_std * self.action_range).expand(self.plan_shape).clone()
        # best sequence of this call, tracked on the device (no host synchronisation inside the loop)
        best_return = th.full((), -math.inf, device=self.device)
        best_sequence = mean.clone()
        kept: th.Tensor | None = None
        elites = mean[None]
        elite_returns = best_return[None]
        evaluations = 0
        for iteration in range(self.iterations):
            samples = self._sample(mean, std, self.population_at(iteration))
            parts = [samples]
            if iteration == 0:
                if self.shift_elites and self._step_elites is not None and self.n_kept > 0:
                    # memory: last step's elites, shifted one step; the new last step comes from fresh samples
                    carried = shift_plan(self._step_elites, 0.0)
                    carried[:, -1] = samples[: carried.shape[0], -1]
                    parts.append(carried)
            elif kept is not None:
                parts.append(kept)
            if iteration == self.iterations - 1 and self.add_mean_last_iteration:
                parts.append(mean[None])
            population = th.cat(parts, dim=0) if len(parts) > 1 else samples
            returns = self._evaluate(objective, population)
            evaluations += population.shape[0]
            n_elites = min(self.n_elites, population.shape[0])
            elite_returns, elite_idx = th.topk(returns, n_elites, sorted=True)
            elites = population[elite_idx]
            improved = elite_returns[0] > best_return
            best_return = th.where(improved, elite_returns[0], best_return)
            best_sequence = th.where(improved, elites[0], best_sequence)
            mean = self.alpha * mean + (1.0 - self.alpha) * elites.mean(dim=0)
            std = self.alpha * std + (1.0 - self.alpha) * elites.std(dim=0, unbiased=False)
            kept = elites[: self.n_kept] if self.n_kept > 0 else None
        self._step_elites = elites[: self.n_kept].clone() if self.shift_elites and self.n_kept > 0 else None
        self.last_stats = {
            "best_return": best_return.item(),
            "elite_return_mean": elite_returns.mean().item(),
            "std_mean": std.mean().item(),
            "iterations": float(self.iterations),
            "population": float(self.population_size),
            "evaluations": float(evaluations),
        }
        plan = mean if self.return_mean else best_sequence
        return self.clip(plan)
