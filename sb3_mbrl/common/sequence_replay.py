"""
A replay of episode steps for sequence models (Dreamer's world model): one ring of steps per env, sampled as
contiguous sequences that may cross episode boundaries, each step flagged ``is_first`` where an episode starts.

Each stored step is the DreamerV3 record ``(obs_t, a_{t-1}, r_t, is_first_t, is_terminal_t)``: the observation, the
action that led to it, the reward received with it, whether an episode starts at it and whether it ends the episode
by termination (not by a time limit). An episode of ``T`` env steps takes ``T + 1`` records: its first observation
(``is_first``, zero action and reward) and one record per step. The memory is allocated once, bounded by
``buffer_size`` steps over all envs; the oldest steps are overwritten. Observations are stored flat, as float32 or
in a given dtype (``obs_dtype=np.uint8`` keeps image frames at one byte per pixel, as World Models stores them).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import NamedTuple

import numpy as np


def available_memory_bytes() -> int | None:
    """The memory the OS says is available (``MemAvailable`` of ``/proc/meminfo``), None where it is not known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


class SequenceBatch(NamedTuple):
    """A batch of sequences, batch-major ``(batch, length, ...)``."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    is_first: np.ndarray
    is_terminal: np.ndarray


class SequenceReplay:
    """
    :param buffer_size: steps stored over all envs (``ceil(buffer_size / n_envs)`` per env)
    :param obs_dim: size of a (flat) observation
    :param action_dim: size of an action vector (one-hot for Discrete actions)
    :param n_envs: number of envs writing to it, each into its own ring
    :param obs_dtype: dtype of the stored observations (``np.uint8`` for image frames)
    """

    def __init__(
        self, buffer_size: int, obs_dim: int, action_dim: int, n_envs: int = 1, obs_dtype: type | np.dtype = np.float32
    ) -> None:
        if int(buffer_size) != buffer_size or buffer_size < 2 or n_envs < 1:
            raise ValueError(f"SequenceReplay needs buffer_size >= 2 and n_envs >= 1, got {buffer_size}, {n_envs}")
        self.buffer_size = int(buffer_size)
        self.n_envs = int(n_envs)
        self.capacity = -(-self.buffer_size // self.n_envs)  # per env
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        shape = (self.capacity, self.n_envs)
        self.observations = np.zeros((*shape, self.obs_dim), dtype=obs_dtype)
        self.actions = np.zeros((*shape, self.action_dim), dtype=np.float32)
        self.rewards = np.zeros(shape, dtype=np.float32)
        self.is_first = np.zeros(shape, dtype=bool)
        self.is_terminal = np.zeros(shape, dtype=bool)
        self.pos = np.zeros(self.n_envs, dtype=np.int64)
        self.full = np.zeros(self.n_envs, dtype=bool)

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored arrays (fixed at construction)."""
        return sum(a.nbytes for a in (self.observations, self.actions, self.rewards, self.is_first, self.is_terminal))

    def env_size(self, env: int) -> int:
        """Steps stored for env ``env``."""
        return self.capacity if self.full[env] else int(self.pos[env])

    def size(self) -> int:
        """Steps stored over all envs."""
        return sum(self.env_size(env) for env in range(self.n_envs))

    def add(
        self, env: int, observation: np.ndarray, action: np.ndarray, reward: float, is_first: bool, is_terminal: bool
    ) -> None:
        """Append one record to env ``env``'s ring (see the module docstring for its meaning)."""
        pos = int(self.pos[env])
        self.observations[pos, env] = np.asarray(observation, dtype=self.observations.dtype).reshape(-1)
        self.actions[pos, env] = np.asarray(action, dtype=np.float32).reshape(-1)
        self.rewards[pos, env] = reward
        self.is_first[pos, env] = is_first
        self.is_terminal[pos, env] = is_terminal
        self.pos[env] = (pos + 1) % self.capacity
        if self.pos[env] == 0:
            self.full[env] = True

    def can_sample(self, length: int) -> bool:
        """Whether some env holds ``length`` consecutive steps."""
        return any(self.env_size(env) >= length for env in range(self.n_envs))

    def sample(self, batch_size: int, length: int, rng: np.random.Generator) -> SequenceBatch:
        """
        ``batch_size`` sequences of ``length`` consecutive steps of one env each, uniformly over the valid starts.
        The first step of every sequence is marked ``is_first``: the model starts it from the initial state.

        :param batch_size: number of sequences
        :param length: steps per sequence
        :param rng: the random numbers of the sampling
        """
        sizes = np.array([self.env_size(env) for env in range(self.n_envs)])
        starts = np.maximum(sizes - length + 1, 0)
        if starts.sum() == 0:
            raise ValueError(f"SequenceReplay holds no sequence of {length} steps yet ({self.size()} steps stored)")
        envs = rng.choice(self.n_envs, size=batch_size, p=starts / starts.sum())
        offsets = (rng.random(batch_size) * starts[envs]).astype(np.int64)
        # a full ring starts at its oldest step, pos; a filling one at 0
        first = np.where(self.full[envs], self.pos[envs], 0) + offsets
        index = (first[:, None] + np.arange(length)[None, :]) % self.capacity
        cols = envs[:, None]
        is_first = self.is_first[index, cols].copy()
        is_first[:, 0] = True
        return SequenceBatch(
            observations=self.observations[index, cols],
            actions=self.actions[index, cols],
            rewards=self.rewards[index, cols],
            is_first=is_first,
            is_terminal=self.is_terminal[index, cols],
        )

    def map_observations(self, fn: Callable[[np.ndarray], np.ndarray], chunk_size: int = 1024) -> SequenceReplay:
        """
        A replay of the same steps (actions, rewards, flags, ring positions; copies) whose observations are
        ``fn(observations)``: e.g. the latents of World Models' VAE, so that its MDN-RNN samples sequences of latents.

        :param fn: maps ``(n, obs_dim)`` stored observations to ``(n, new_dim)`` float32 rows
        :param chunk_size: rows per call of ``fn``
        :return: the new replay (float32 observations of size ``new_dim``)
        """
        # only the rows written so far (a ring that is not full holds rows [0, pos))
        n_rows = self.capacity if self.full.any() else int(self.pos.max())
        flat = self.observations[:n_rows].reshape(n_rows * self.n_envs, self.obs_dim)
        mapped = [np.asarray(fn(flat[i : i + chunk_size]), dtype=np.float32) for i in range(0, len(flat), chunk_size)]
        new_dim = int(mapped[0].shape[-1]) if mapped else int(np.asarray(fn(self.observations[:1, 0])).shape[-1])
        out = SequenceReplay(self.buffer_size, new_dim, self.action_dim, self.n_envs)
        if mapped:
            out.observations[:n_rows] = np.concatenate(mapped).reshape(n_rows, self.n_envs, new_dim)
        for name in ("actions", "rewards", "is_first", "is_terminal", "pos", "full"):
            setattr(out, name, getattr(self, name).copy())
        return out


def warn_if_replay_exceeds_memory(replay: SequenceReplay) -> None:
    """
    Warn (as SB3's replay buffers do) when a replay, once full, would hold more bytes than the memory available now:
    its arrays are allocated lazily, so the run would fail or swap only later, when they fill.

    :param replay: the replay to check
    """
    available = available_memory_bytes()
    if available is not None and replay.nbytes > available:
        warnings.warn(
            f"the sequence replay holds {replay.nbytes / 1e9:.1f} GB when full ({replay.buffer_size} steps of "
            f"{replay.observations.itemsize * replay.obs_dim} observation bytes), more than the "
            f"{available / 1e9:.1f} GB of memory available: lower buffer_size",
            stacklevel=3,
        )
