"""
The dream: World Models' MDN-RNN as an environment (https://arxiv.org/abs/1803.10122, section 4.5 "learning inside of
a dream"). :class:`DreamEnv` is a ``gymnasium.Env`` any agent can train in; :func:`dream_returns` rolls many
controllers through the same dynamics at once, batched, for CMA-ES.

A dream episode starts from the VAE's posterior of a real episode's first frame (``z_0`` sampled from it, the LSTM
state zero); each step feeds ``[z_t, a_t]`` to the LSTM, samples ``z_{t+1}`` from the mixture at temperature ``tau``,
and reads the reward and the termination from the heads: terminated with the predicted probability (a Bernoulli
draw), or where it exceeds ``done_threshold`` when one is given. The observation is ``[z_t, h_t]``, what the controller
sees in the real env too. :func:`dream_returns` takes the expectation over the Bernoulli terminations instead of
drawing them (each reward weighted by the predicted probability that the episode is still running, as Dreamer's
continuation weights): the same mean return with less noise for CMA-ES's ranking.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

from sb3_mbrl.world_models.models import MDNRNN, Controller, to_model_action


def _check_starts(start_latents: np.ndarray, z_dim: int) -> np.ndarray:
    starts = np.asarray(start_latents, dtype=np.float32)
    if starts.ndim != 2 or starts.shape[1] != 2 * z_dim or len(starts) == 0:
        raise ValueError(
            f"start_latents must be a non-empty (n, 2 * z_dim) = (n, {2 * z_dim}) array of the VAE's posterior "
            f"(mu, log_std) of real start frames, got shape {starts.shape}"
        )
    return starts


def _sample_start(starts: th.Tensor, generator: th.Generator) -> th.Tensor:
    mu, log_std = starts.chunk(2, dim=-1)
    return mu + log_std.exp() * th.randn(mu.shape, generator=generator, device=mu.device)


class DreamEnv(gym.Env):
    """
    The MDN-RNN as a ``gymnasium.Env``: observations ``[z_t, h_t]``, the real env's actions, the predicted rewards
    and terminations; episodes truncated after ``max_episode_steps``.

    :param mdn_rnn: the trained MDN-RNN
    :param start_latents: ``(n, 2 * z_dim)``, the VAE's posterior ``(mu, log_std)`` of real episodes' first frames
        (each reset draws one row, then ``z_0`` from it)
    :param action_space: the real env's action space (bounded Box or Discrete)
    :param temperature: the sampling temperature ``tau`` of the mixture (the paper's 1.15 for Doom; 0: its mode)
    :param max_episode_steps: the dream episode's time limit
    :param done_threshold: None: terminated with the predicted probability (a draw); a float: where the predicted
        probability exceeds it
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        mdn_rnn: MDNRNN,
        start_latents: np.ndarray,
        action_space: spaces.Space,
        temperature: float = 1.0,
        max_episode_steps: int = 1000,
        done_threshold: float | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(action_space, (spaces.Box, spaces.Discrete)):
            raise ValueError(f"DreamEnv supports Box and Discrete action spaces, got {action_space}")
        if temperature < 0 or max_episode_steps < 1:
            raise ValueError(
                f"DreamEnv needs temperature >= 0 and max_episode_steps >= 1, got {temperature}, {max_episode_steps}"
            )
        self.mdn_rnn = mdn_rnn
        self.device = next(mdn_rnn.parameters()).device
        self.start_latents = th.as_tensor(_check_starts(start_latents, mdn_rnn.z_dim), device=self.device)
        self.action_space = action_space
        self.temperature, self.max_episode_steps = float(temperature), int(max_episode_steps)
        self.done_threshold = None if done_threshold is None else float(done_threshold)
        self.observation_space = spaces.Box(-np.inf, np.inf, (mdn_rnn.z_dim + mdn_rnn.hidden_dim,), np.float32)
        self._generator = th.Generator(device=self.device)
        self._z: th.Tensor | None = None
        self._state: tuple[th.Tensor, th.Tensor] | None = None
        self._t = 0

    def _obs(self) -> np.ndarray:
        assert self._z is not None and self._state is not None
        return th.cat([self._z, self._state[0]], -1)[0].cpu().numpy().astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._generator.manual_seed(int(self.np_random.integers(2**62)))
        row = int(self.np_random.integers(len(self.start_latents)))
        with th.no_grad():
            self._z = _sample_start(self.start_latents[row : row + 1], self._generator)
        self._state = self.mdn_rnn.initial_state(1, self.device)
        self._t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._z is None or self._state is None:
            raise RuntimeError("DreamEnv.step() before reset()")
        model_action = th.as_tensor(to_model_action(self.action_space, np.asarray(action)[None]), device=self.device)
        with th.no_grad():
            self._state = self.mdn_rnn.step(self._z, model_action, self._state)
            reward, done_logit = self.mdn_rnn.heads(self._state[0])
            self._z = self.mdn_rnn.sample(self.mdn_rnn.mixture(self._state[0]), self.temperature, self._generator)
        self._t += 1
        done_prob = float(th.sigmoid(done_logit)[0])
        if self.done_threshold is None:
            terminated = bool(self.np_random.random() < done_prob)
        else:
            terminated = done_prob > self.done_threshold
        truncated = self._t >= self.max_episode_steps and not terminated
        return self._obs(), float(reward[0]), terminated, truncated, {"done_probability": done_prob}


def dream_returns(
    mdn_rnn: MDNRNN,
    controller: Controller,
    params: th.Tensor,
    start_latents: th.Tensor,
    horizon: int,
    temperature: float,
    generator: th.Generator,
    done_threshold: float | None = None,
) -> th.Tensor:
    """
    The dream returns of ``N`` controllers at once, one dream episode each (:class:`DreamEnv`'s dynamics, batched).

    :param mdn_rnn: the MDN-RNN
    :param controller: the controller (its shapes; the parameters are ``params``)
    :param params: ``(N, n_params)``, one controller per row
    :param start_latents: ``(N, 2 * z_dim)``, each episode's start posterior ``(mu, log_std)``
    :param horizon: steps per dream episode (its time limit)
    :param temperature: the mixture's sampling temperature ``tau``
    :param generator: the random numbers of the dream
    :param done_threshold: None: each reward weighted by the predicted probability that the episode still runs (the
        expectation over :class:`DreamEnv`'s Bernoulli terminations); a float: an episode ends where the predicted
        termination probability exceeds it
    :return: ``(N,)`` the (expected) sums of the predicted rewards up to the termination or the horizon
    """
    with th.no_grad():
        z = _sample_start(start_latents, generator)
        state = mdn_rnn.initial_state(len(z), z.device)
        alive = th.ones(len(z), device=z.device)
        total = th.zeros(len(z), device=z.device)
        for _ in range(horizon):
            action = controller.forward_batch(params, th.cat([z, state[0]], -1))
            state = mdn_rnn.step(z, action, state)
            reward, done_logit = mdn_rnn.heads(state[0])
            total += alive * reward
            done_prob = th.sigmoid(done_logit)
            alive = alive * (1.0 - done_prob if done_threshold is None else (done_prob <= done_threshold).float())
            if not bool((alive > 1e-4).any()):
                break
            z = mdn_rnn.sample(mdn_rnn.mixture(state[0]), temperature, generator)
    return total
