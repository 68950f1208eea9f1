"""
MuZero's replay of games: finished episodes stored whole in a ring of steps, sampled as K-step unrolls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class UnrollBatch:
    """
    A batch of K-step unrolls from stored positions (numpy arrays; ``B`` rows, ``K`` unroll steps).

    :param observations: ``(B, n_obs)`` the observations of the first positions
    :param actions: ``(B, K)`` the actions taken (uniformly random past an episode's end)
    :param target_values: ``(B, K + 1)`` n-step value targets (0 in the absorbing states past a termination)
    :param target_rewards: ``(B, K + 1)`` the reward of the transition into each step (column 0 unused)
    :param target_policies: ``(B, K + 1, n_actions)`` the searches' visit-count distributions
    :param value_mask: ``(B, K + 1)`` 1 where a value target exists (not past a time-limit truncation)
    :param reward_mask: ``(B, K + 1)`` 1 where a reward target exists (column 0 is 0)
    :param policy_mask: ``(B, K + 1)`` 1 where a search was run (inside the episode)
    :param partial_returns: ``(B, K + 1)`` the rewards part of the n-step value targets,
        ``sum_{i<n} gamma^i r_{t+i}`` (0 past the end of the episode)
    :param bootstrap_observations: ``(B, K + 1, n_obs)`` the observations ``o_{t+n}`` to bootstrap the value targets
        from with the current network (``bootstrap="network"``)
    :param bootstrap_discounts: ``(B, K + 1)`` ``gamma^n`` where ``o_{t+n}`` is inside the episode, else 0 (and the
        targets' tail, 0 after a termination or the discounted value of a truncated episode's last observation, is
        in ``partial_returns``)
    """

    observations: np.ndarray
    actions: np.ndarray
    target_values: np.ndarray
    target_rewards: np.ndarray
    target_policies: np.ndarray
    value_mask: np.ndarray
    reward_mask: np.ndarray
    policy_mask: np.ndarray
    partial_returns: np.ndarray
    bootstrap_observations: np.ndarray
    bootstrap_discounts: np.ndarray


class GameReplay:
    """
    Finished games in a ring of ``buffer_size`` steps (the oldest steps are overwritten first).

    A game is written whole and in order, so a step still stored is followed by the rest of its game: ``remaining``
    (steps left in the game, this one included) tells how far an unroll from it stays inside the game. Value targets
    are computed once, when a game is stored, from the searches' root values (no reanalyse):
    ``z_t = sum_{i < n} gamma^i r_{t+i} + gamma^n v_{t+n}``, bootstrapping past the end of a game truncated by a time
    limit from the value of its last observation, and not past a termination.

    :param buffer_size: capacity in steps
    :param n_obs: size of a (flat) observation
    :param n_actions: number of actions
    """

    def __init__(self, buffer_size: int, n_obs: int, n_actions: int) -> None:
        if buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1, got {buffer_size}")
        self.buffer_size = int(buffer_size)
        self.n_actions = int(n_actions)
        self.observations = np.zeros((buffer_size, n_obs), dtype=np.float32)
        self.actions = np.zeros(buffer_size, dtype=np.int64)
        self.rewards = np.zeros(buffer_size, dtype=np.float32)
        self.values = np.zeros(buffer_size, dtype=np.float32)  # n-step value targets
        self.partial_returns = np.zeros(buffer_size, dtype=np.float32)  # their rewards part (and the tail past the end)
        self.bootstrap_steps = np.zeros(buffer_size, dtype=np.int64)  # n, or 0 where o_{t+n} is past the end
        self.bootstrap_discounts = np.zeros(buffer_size, dtype=np.float32)  # gamma^n, or 0 likewise
        self.policies = np.zeros((buffer_size, n_actions), dtype=np.float32)
        self.remaining = np.zeros(buffer_size, dtype=np.int64)
        self.terminated = np.zeros(buffer_size, dtype=bool)
        self.pos = 0
        self.full = False
        self.n_games = 0

    def size(self) -> int:
        """Number of stored steps."""
        return self.buffer_size if self.full else self.pos

    def add_game(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        root_values: np.ndarray,
        policies: np.ndarray,
        terminated: bool,
        final_value: float,
        gamma: float,
        n_steps: int,
    ) -> None:
        """
        Store one finished game of ``T`` steps.

        :param observations: ``(T, n_obs)`` the observation searched at each step
        :param actions: ``(T,)`` the actions taken
        :param rewards: ``(T,)`` the reward after each action
        :param root_values: ``(T,)`` the root value of each search
        :param policies: ``(T, n_actions)`` the visit-count distribution of each search
        :param terminated: the game ended by a termination (else by truncation: a time limit)
        :param final_value: value estimate of the observation after the last step (used if not ``terminated``)
        :param gamma: discount factor
        :param n_steps: the ``n`` of the n-step value targets
        """
        length = len(actions)
        if length == 0:
            return
        values = np.asarray(root_values, dtype=np.float64)
        rewards64 = np.asarray(rewards, dtype=np.float64)
        # after the end: 0 for a termination, the last observation's value at a truncation
        extended = np.concatenate([values, [0.0 if terminated else final_value]])
        targets, partial = np.zeros(length), np.zeros(length)
        for t in range(length):
            end = min(t + n_steps, length)
            partial[t] = rewards64[t:end] @ gamma ** np.arange(end - t)
            targets[t] = partial[t] + gamma ** (end - t) * extended[end]
            if end == length:  # the tail past the end is known: keep it with the rewards
                partial[t] = targets[t]
        bootstrap_steps = np.where(np.arange(length) + n_steps < length, n_steps, 0)
        index = (self.pos + np.arange(length)) % self.buffer_size
        self.observations[index] = observations
        self.actions[index] = actions
        self.rewards[index] = rewards
        self.values[index] = targets
        self.partial_returns[index] = partial
        self.bootstrap_steps[index] = bootstrap_steps
        self.bootstrap_discounts[index] = np.where(bootstrap_steps > 0, gamma**n_steps, 0.0)
        self.policies[index] = policies
        self.remaining[index] = length - np.arange(length)
        self.terminated[index] = terminated
        self.full = self.full or self.pos + length >= self.buffer_size
        self.pos = int((self.pos + length) % self.buffer_size)
        self.n_games += 1

    def sample(self, batch_size: int, n_unroll: int, rng: np.random.Generator) -> UnrollBatch:
        """``batch_size`` unrolls of ``n_unroll`` steps from uniformly drawn stored positions."""
        start = rng.integers(self.size(), size=batch_size)
        offsets = np.arange(n_unroll + 1)
        positions = (start[:, None] + offsets) % self.buffer_size
        inside = offsets[None, :] < self.remaining[start][:, None]  # (B, K + 1): the step is part of the game
        terminated = self.terminated[start][:, None]
        # values: inside the game the n-step target; past a termination the absorbing state's 0; past a truncation none
        target_values = np.where(inside, self.values[positions], 0.0).astype(np.float32)
        value_mask = (inside | terminated).astype(np.float32)
        # rewards: column k is the reward of the action at step k - 1
        acted = np.concatenate([np.zeros((batch_size, 1), dtype=bool), inside[:, :-1]], axis=1)
        previous = (positions - 1) % self.buffer_size
        target_rewards = np.where(acted, self.rewards[previous], 0.0).astype(np.float32)
        reward_mask = (acted | terminated).astype(np.float32)
        reward_mask[:, 0] = 0.0
        target_policies = np.where(inside[..., None], self.policies[positions], 1.0 / self.n_actions).astype(np.float32)
        steps = np.where(inside, self.bootstrap_steps[positions], 0)
        bootstrap_positions = (positions + steps) % self.buffer_size
        partial_returns = np.where(inside, self.partial_returns[positions], 0.0).astype(np.float32)
        bootstrap_discounts = np.where(inside, self.bootstrap_discounts[positions], 0.0).astype(np.float32)
        random_actions = rng.integers(self.n_actions, size=(batch_size, n_unroll))
        actions = np.where(inside[:, :-1], self.actions[positions[:, :-1]], random_actions)
        return UnrollBatch(
            observations=self.observations[start],
            actions=actions,
            target_values=target_values,
            target_rewards=target_rewards,
            target_policies=target_policies,
            value_mask=value_mask,
            reward_mask=reward_mask,
            policy_mask=inside.astype(np.float32),
            partial_returns=partial_returns,
            bootstrap_observations=self.observations[bootstrap_positions],
            bootstrap_discounts=bootstrap_discounts,
        )
