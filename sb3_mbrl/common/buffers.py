"""
Replay-buffer augmenter: a real replay buffer that also holds imagined transitions and mixes both in ``sample()``.

``OffPolicyAlgorithm.train()`` only calls ``replay_buffer.sample(batch_size, env=...)``, so passing
``replay_buffer_class=ModelAugmentedReplayBuffer`` mixes real and imagined data into SAC's, TD3's, TQC's or
DQN's batches without touching their training code (SB3's ``HerReplayBuffer`` is the precedent).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_mbrl.common.utils import check_n_steps


def flatten_replay_buffer(buffer: ReplayBuffer, copy: bool = False) -> dict[str, Any]:
    """
    The transitions stored in an SB3 replay buffer, flattened over its envs: its ``(buffer_size, n_envs, ...)`` arrays,
    up to ``pos`` (all of them once ``full``), become ``(n_slots * n_envs, ...)`` arrays whose row ``i * n_envs + e``
    is slot ``i`` of env ``e`` (slot order, which is not the order of insertion once the buffer has wrapped around).

    :param buffer: a ``ReplayBuffer`` (with ``optimize_memory_usage``, the next observation of a slot is read from the
        next slot, and the slot at ``pos`` of a full buffer, whose observation was overwritten, is left out) or a
        ``DictReplayBuffer`` (its observations come back as dicts of flattened arrays, by key)
    :param copy: return arrays of their own; False: views of the buffer's arrays where no copy is needed (they then
        change as the buffer is added to)
    :return: ``obs``, ``actions``, ``next_obs``, ``rewards`` and ``terminations`` (dones that are not time-limit
        truncations: ``dones * (1 - timeouts)``)
    """
    upper = buffer.buffer_size if buffer.full else buffer.pos
    rows: slice | np.ndarray = slice(0, upper)
    next_rows = rows
    memory_optimized = bool(getattr(buffer, "optimize_memory_usage", False))
    if memory_optimized:
        # the next observation of slot i lives in observations[i + 1]; once full, slot `pos` holds the next
        # observation of slot `pos - 1` and its own observation is gone (SB3 skips it when sampling)
        idx = np.arange(upper)
        if buffer.full:
            idx = idx[idx != buffer.pos]
        rows, next_rows = idx, (idx + 1) % buffer.buffer_size

    def flat(x: np.ndarray, at: slice | np.ndarray = rows) -> np.ndarray:
        part = x[at]
        out = part.reshape(part.shape[0] * buffer.n_envs, *x.shape[2:])
        return out.copy() if copy and np.may_share_memory(out, x) else out

    if isinstance(buffer, DictReplayBuffer):
        obs: Any = {key: flat(value) for key, value in buffer.observations.items()}
        next_obs: Any = {key: flat(value) for key, value in buffer.next_observations.items()}
    else:
        obs = flat(buffer.observations)
        next_obs = flat(buffer.observations, next_rows) if memory_optimized else flat(buffer.next_observations)
    dones = flat(buffer.dones)
    timeouts = getattr(buffer, "timeouts", None)  # SB3's buffers have it (zeros without timeout handling)
    return {
        "obs": obs,
        "actions": flat(buffer.actions),
        "next_obs": next_obs,
        "rewards": flat(buffer.rewards),
        "terminations": dones * (1.0 - flat(timeouts)) if timeouts is not None else dones.copy(),
    }


def replay_buffer_successors(buffer: ReplayBuffer) -> np.ndarray:
    """
    The episode structure of the rows of :func:`flatten_replay_buffer`, as the ``successors`` of
    :func:`~sb3_mbrl.common.models.fit_dynamics_model` (its multi-step loss): the row of the next transition of the
    same env and episode, -1 where there is none.

    Slot ``i`` of env ``e`` continues in slot ``i + 1`` (slot 0 after the last slot of a full buffer) of the same env,
    unless it is done (a termination or a time limit: SB3 stores both in ``dones``), it is the newest slot (the next
    one holds the oldest transition, or nothing yet) or the next slot is left out of the rows (``optimize_memory_usage``).

    :param buffer: a ``ReplayBuffer`` or ``DictReplayBuffer``
    :return: ``(n_rows,)`` int64 row indices into the arrays of :func:`flatten_replay_buffer`, -1 at episode ends
    """
    upper = buffer.buffer_size if buffer.full else buffer.pos
    slots = np.arange(upper)
    if bool(getattr(buffer, "optimize_memory_usage", False)) and buffer.full:
        slots = slots[slots != buffer.pos]  # as flatten_replay_buffer: that slot's observation was overwritten
    row_of_slot = np.full(buffer.buffer_size, -1, dtype=np.int64)
    row_of_slot[slots] = np.arange(len(slots))
    next_slot = (slots + 1) % buffer.buffer_size
    # the slot after the newest one (pos - 1) holds the oldest transition (full buffer) or has not been written yet
    next_row = np.where(next_slot != buffer.pos, row_of_slot[next_slot], -1)
    n_envs = buffer.n_envs
    succ = next_row[:, None] * n_envs + np.arange(n_envs)[None, :]
    succ = np.where((next_row[:, None] >= 0) & (buffer.dones[slots] < 0.5), succ, -1)
    return succ.reshape(-1).astype(np.int64)


@dataclass
class ImaginationStats:
    """
    What the last imagination (one :meth:`ImaginationCallback.imagine` call) did: the imagination callback writes it
    to the buffer's ``last_imagination``, the diagnostics callback reads it.

    :param fit_step: env step of the model fit whose model imagined the rows
    :param n_rollouts: rollouts started
    :param n_terminated: rollouts cut short by an imagined termination
    :param n_dropped: rollouts dropped because the model predicted NaN/inf (whole rollout batches are dropped)
    :param n_added: imagined transitions stored
    """

    fit_step: int
    n_rollouts: int
    n_terminated: int
    n_dropped: int
    n_added: int


class ImaginedTransitions:
    """
    Fixed-capacity ring buffer of imagined transitions (flat arrays, no env dimension). Each row also records the env
    step of the model fit that produced it (``fit_steps``, -1: unknown), from which the pool's age is read.

    :param capacity: maximum number of transitions kept (the oldest are overwritten)
    :param obs_shape: observation shape
    :param action_dim: action dimension as stored by SB3's buffers (1 for Discrete)
    :param obs_dtype: dtype of stored observations
    :param action_dtype: dtype of stored actions
    """

    def __init__(
        self, capacity: int, obs_shape: tuple[int, ...], action_dim: int, obs_dtype: Any = np.float32,
        action_dtype: Any = np.float32,
    ) -> None:
        self.obs_shape = obs_shape
        self.action_dim = action_dim
        self.obs_dtype = obs_dtype
        self.action_dtype = action_dtype
        self.capacity = 0
        self.pos = 0
        self.size = 0
        self._alloc(max(int(capacity), 1))

    def _alloc(self, capacity: int) -> None:
        self.capacity = capacity
        self.observations = np.zeros((capacity, *self.obs_shape), dtype=self.obs_dtype)
        self.next_observations = np.zeros((capacity, *self.obs_shape), dtype=self.obs_dtype)
        self.actions = np.zeros((capacity, self.action_dim), dtype=self.action_dtype)
        self.rewards = np.zeros((capacity,), dtype=np.float32)
        self.dones = np.zeros((capacity,), dtype=np.float32)
        # bootstrap discount of each row (n-step imagined returns); NaN: the algorithm's gamma (one-step rows)
        self.discounts = np.full((capacity,), np.nan, dtype=np.float32)
        self.fit_steps = np.full((capacity,), -1, dtype=np.int64)

    def _ordered(self) -> tuple[np.ndarray, ...]:
        """Contents from oldest to newest."""
        idx = (np.arange(self.size) + (self.pos - self.size)) % self.capacity
        return (
            self.observations[idx], self.actions[idx], self.next_observations[idx], self.rewards[idx], self.dones[idx],
            self.discounts[idx], self.fit_steps[idx],
        )

    def resize(self, capacity: int) -> None:
        """Change the capacity, keeping the newest transitions (MBPO reallocates its model pool this way)."""
        capacity = max(int(capacity), 1)
        if capacity == self.capacity:
            return
        old = self._ordered()
        self._alloc(capacity)
        self.pos = self.size = 0
        if len(old[0]):
            self.add(*(x[-capacity:] for x in old))

    def add(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
        discounts: np.ndarray | None = None, fit_steps: np.ndarray | int | None = None,
    ) -> None:
        """
        Add a batch of transitions at once (vectorised ring-buffer write).

        :param obs: observations
        :param actions: buffer-space actions
        :param next_obs: next observations
        :param rewards: rewards
        :param dones: terminations
        :param discounts: per-row bootstrap discount (``gamma ** n`` for an n-step return); None: one-step rows
            (the algorithm's gamma)
        :param fit_steps: env step of the model fit that imagined the rows (one int for all, or one per row); None:
            unknown (-1)
        """
        n = len(obs)
        if n == 0:
            return
        if discounts is None:
            discounts = np.full((n,), np.nan, dtype=np.float32)
        fit_steps = np.broadcast_to(np.asarray(-1 if fit_steps is None else fit_steps, dtype=np.int64), (n,))
        if n > self.capacity:  # only the newest fit
            obs, actions, next_obs, rewards, dones, discounts, fit_steps = (
                x[-self.capacity :] for x in (obs, actions, next_obs, rewards, dones, discounts, fit_steps)
            )
            n = self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        self.observations[idx] = obs
        self.actions[idx] = np.asarray(actions).reshape(n, self.action_dim)
        self.next_observations[idx] = next_obs
        self.rewards[idx] = np.asarray(rewards).reshape(n)
        self.dones[idx] = np.asarray(dones).reshape(n)
        self.discounts[idx] = np.asarray(discounts).reshape(n)
        self.fit_steps[idx] = fit_steps
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def clear(self) -> None:
        self.pos = self.size = 0

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if "discounts" not in state:  # pickled before n-step rows existed: every row is one-step
            self.discounts = np.full((self.capacity,), np.nan, dtype=np.float32)
        if "fit_steps" not in state:  # pickled before rows recorded their model fit: age unknown
            self.fit_steps = np.full((self.capacity,), -1, dtype=np.int64)


class ModelAugmentedReplayBuffer(ReplayBuffer):
    """
    SB3 replay buffer of real transitions plus a bounded pool of imagined ones (MBPO's model buffer).

    ``sample(batch_size)`` returns exactly ``round(real_ratio * batch_size)`` real transitions and the rest
    imagined ones, in one :class:`ReplayBufferSamples`; while no imagined data exists every row is real. Stored
    observations are raw (as SB3 stores them); both parts are normalised by the ``env`` argument (VecNormalize)
    at sampling time, exactly as real data is.

    :param buffer_size: capacity of the real buffer
    :param observation_space: observation space
    :param action_space: action space
    :param device: PyTorch device
    :param n_envs: number of parallel envs
    :param optimize_memory_usage: not supported (the model needs explicit next observations)
    :param handle_timeout_termination: do not treat time-limit truncations as terminations
    :param real_ratio: fraction of real transitions in each sampled batch (MBPO: 0.05)
    :param model_buffer_size: initial capacity of the imagined pool (the imagination callback resizes it)
    :param gamma: the algorithm's discount factor; needed with ``n_steps > 1`` and once imagined n-step rows
        (with their own bootstrap discount) are stored: batches then carry SB3's ``discounts`` field, ``gamma``
        for one-step rows (the imagination callback sets it from the algorithm)
    :param n_steps: n-step returns over the *real* rows, computed at sampling time exactly as SB3's
        :class:`~stable_baselines3.common.buffers.NStepReplayBuffer` does (its ``_get_samples``); 1: one-step real
        rows. The dynamics model is always fitted on one-step real transitions.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        real_ratio: float = 0.05,
        model_buffer_size: int = 100_000,
        gamma: float | None = None,
        n_steps: int = 1,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError(
                "ModelAugmentedReplayBuffer does not support optimize_memory_usage=True: set it to False "
                "(the dynamics model is fitted on explicit next observations)."
            )
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        super().__init__(
            buffer_size, observation_space, action_space, device, n_envs=n_envs,
            optimize_memory_usage=False, handle_timeout_termination=handle_timeout_termination,
        )
        n_steps = check_n_steps(n_steps)
        if n_steps > 1 and gamma is None:
            raise ValueError("n-step real rows (n_steps > 1) need the discount factor: pass gamma=...")
        self.real_ratio = real_ratio
        self.gamma = gamma
        self.n_steps = n_steps
        self._n_step_imagined = False  # set once a row with its own discount is stored
        self.last_imagination: ImaginationStats | None = None  # written by the imagination callback
        self.imagined = ImaginedTransitions(
            model_buffer_size, self.obs_shape, self.action_dim, observation_space.dtype, self.actions.dtype
        )

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("gamma", None)  # buffers pickled before n-step imagined rows existed
        self.__dict__.setdefault("_n_step_imagined", False)
        self.__dict__.setdefault("n_steps", 1)
        self.__dict__.setdefault("last_imagination", None)  # buffers pickled before the imagination stats

    # ----------------------------------------------------------------- real data for the model

    def real_size(self) -> int:
        """Number of real transitions stored (over all envs)."""
        return (self.buffer_size if self.full else self.pos) * self.n_envs

    def real_transitions(self) -> dict[str, np.ndarray]:
        """
        All stored real transitions, flattened over envs, as raw arrays: ``obs``, ``actions``, ``next_obs``,
        ``rewards``, ``terminations`` (dones that are not time-limit truncations).
        """
        return flatten_replay_buffer(self)

    def real_successors(self) -> np.ndarray:
        """The episode structure of :meth:`real_transitions`' rows (:func:`replay_buffer_successors`): the row of each
        row's next transition in its episode, -1 where there is none."""
        return replay_buffer_successors(self)

    def sample_real_obs(self, n: int) -> np.ndarray:
        """``n`` raw observations drawn uniformly from the real buffer (start states of imagined rollouts)."""
        upper = self.buffer_size if self.full else self.pos
        if upper == 0:
            raise ValueError("The real replay buffer is empty: no start states to branch imagined rollouts from")
        batch_inds = np.random.randint(0, upper, size=n)
        env_inds = np.random.randint(0, self.n_envs, size=n)
        return self.observations[batch_inds, env_inds]

    # ----------------------------------------------------------------- imagined data

    def add_imagined(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
        discounts: np.ndarray | None = None, fit_step: int | None = None,
    ) -> None:
        """
        Store a batch of imagined transitions (raw observations, buffer-space actions).

        :param obs: raw observations
        :param actions: buffer-space actions
        :param next_obs: raw next observations
        :param rewards: rewards
        :param dones: imagined terminations
        :param discounts: per-row bootstrap discount of n-step rows (``rewards`` then holds the discounted
            n-step sum and ``next_obs`` the observation n steps later); None: one-step rows
        :param fit_step: env step of the model fit whose model imagined the rows (the pool's age); None: unknown
        """
        if discounts is not None:
            if self.gamma is None:
                raise ValueError(
                    "Imagined n-step rows need the algorithm's discount for the real rows: set the buffer's gamma "
                    "(replay_buffer_kwargs=dict(gamma=...)) before adding rows with discounts."
                )
            self._n_step_imagined = True
        self.imagined.add(obs, actions, next_obs, rewards, dones, discounts, fit_step)

    def resize_imagined(self, capacity: int) -> None:
        self.imagined.resize(capacity)

    @property
    def imagined_size(self) -> int:
        return self.imagined.size

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if self.n_steps > 1:  # SB3's n-step returns over the real rows (with their ``discounts``)
            return NStepReplayBuffer._get_samples(self, batch_inds, env)  # type: ignore[arg-type]
        return super()._get_samples(batch_inds, env)

    @property
    def _with_discounts(self) -> bool:
        """Whether batches carry per-row discounts (n-step real or imagined rows exist)."""
        return self.n_steps > 1 or self._n_step_imagined

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        n_imagined = batch_size - int(round(self.real_ratio * batch_size)) if self.imagined.size > 0 else 0
        n_real = batch_size - n_imagined
        if n_imagined == 0:
            return super().sample(batch_size, env=env)
        parts = []
        if n_real > 0:
            parts.append(self.sample_real(n_real, env=env))
        parts.append(self._sample_imagined(n_imagined, env))
        if len(parts) == 1:
            return parts[0]
        fields = 6 if self._with_discounts else 5
        return ReplayBufferSamples(*(th.cat([cast(th.Tensor, p[i]) for p in parts], dim=0) for i in range(fields)))

    def sample_real(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        A batch of real rows only, as they enter :meth:`sample`'s mixed batches (with ``discounts`` where batches
        carry them).

        :param batch_size: number of rows
        :param env: the algorithm's VecNormalize (observations and rewards are normalised by it), or None
        """
        real = super().sample(batch_size, env=env)
        if self._with_discounts and real.discounts is None:  # one-step real rows bootstrap with gamma
            real = real._replace(discounts=th.full_like(real.rewards, float(self.gamma)))  # type: ignore[arg-type]
        return real

    def sample_imagined(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        A batch of imagined rows only, as they enter :meth:`sample`'s mixed batches.

        :param batch_size: number of rows
        :param env: the algorithm's VecNormalize (observations and rewards are normalised by it), or None
        """
        if self.imagined.size == 0:
            raise ValueError("The imagined pool is empty: nothing to sample")
        return self._sample_imagined(batch_size, env)

    def _sample_imagined(self, n: int, env: VecNormalize | None) -> ReplayBufferSamples:
        idx = np.random.randint(0, self.imagined.size, size=n)
        im = self.imagined
        data = (  # flat observations (a ReplayBuffer, not a DictReplayBuffer)
            cast(np.ndarray, self._normalize_obs(im.observations[idx], env)),
            im.actions[idx],
            cast(np.ndarray, self._normalize_obs(im.next_observations[idx], env)),
            im.dones[idx].reshape(-1, 1),
            self._normalize_reward(im.rewards[idx].reshape(-1, 1), env),
        )
        if not self._with_discounts:
            return ReplayBufferSamples(*tuple(map(self.to_torch, data)))
        discounts = im.discounts[idx].reshape(-1, 1)
        discounts = np.where(np.isnan(discounts), np.float32(self.gamma), discounts)
        return ReplayBufferSamples(*tuple(map(self.to_torch, (*data, discounts))))
