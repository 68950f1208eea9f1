"""
Tabular environment models and the priority queue used by tabular Dyna (Sutton & Barto, 2018, sections 8.2-8.4).

Everything here is plain Python/NumPy state, so SB3's ``save()`` pickles it with the algorithm's other attributes.
"""

import heapq
from collections.abc import Hashable

import numpy as np


class TabularModel:
    """
    Table model of the transitions observed in an environment with Discrete states and actions.

    The deterministic model keeps the last observed outcome of each (state, action) pair, as ``Model(S, A)`` in the
    Tabular Dyna-Q box of Sutton & Barto (2018, section 8.2). The stochastic model also keeps transition counts
    ``n(s, a, s')`` with the sum of rewards and the number of terminations observed for each (s, a, s'): next states
    are sampled by their empirical frequency, with the mean reward observed for that (s, a, s'), and
    :meth:`outcomes` gives the empirical distribution for expected updates (section 8.4: "keeping counts of the
    number of times each state-action pair has been experienced and of what the next states were").
    Memory is O(n_states * n_actions) for the deterministic model and O(n_states^2 * n_actions) for the stochastic one.

    Both keep, for Dyna-Q+ (section 8.3), the model time (number of real transitions recorded) and the time at which
    each pair was last tried, and, for prioritized sweeping (section 8.4), the predecessors of each state: the pairs
    the model predicts can lead to it.

    :param n_states: Number of states
    :param n_actions: Number of actions
    :param stochastic: Whether to keep transition counts and sample next states by their empirical frequency
        (otherwise the last observed outcome is the prediction)
    """

    def __init__(self, n_states: int, n_actions: int, stochastic: bool = False):
        self.n_states = n_states
        self.n_actions = n_actions
        self.stochastic = stochastic
        # Number of real transitions recorded, the clock for Dyna-Q+'s tau
        self.time = 0
        # n(s, a) and the model time of the last try of (s, a) (0: never tried)
        self.visit_counts = np.zeros((n_states, n_actions), dtype=np.int64)
        self.last_visit = np.zeros((n_states, n_actions), dtype=np.int64)
        # Last observed outcome of each pair (next state -1: never tried)
        self.next_states = np.full((n_states, n_actions), -1, dtype=np.int64)
        self.rewards = np.zeros((n_states, n_actions), dtype=np.float64)
        self.terminals = np.zeros((n_states, n_actions), dtype=bool)
        # States in which at least one action was taken, in order of first visit, and the actions taken there:
        # tried_actions[s, :n_tried[s]] in order of first try
        self.observed_states: list[int] = []
        self.n_tried = np.zeros(n_states, dtype=np.int64)
        self.tried_actions = np.zeros((n_states, n_actions), dtype=np.int64)
        # predecessors[s'] is an insertion-ordered set (a dict with None values) of the pairs predicted to lead to s'
        self.predecessors: list[dict[tuple[int, int], None]] = [{} for _ in range(n_states)]
        if stochastic:
            self.transition_counts = np.zeros((n_states, n_actions, n_states), dtype=np.int64)
            self.reward_sums = np.zeros((n_states, n_actions, n_states), dtype=np.float64)
            self.terminal_counts = np.zeros((n_states, n_actions, n_states), dtype=np.int64)

    @property
    def n_observed_pairs(self) -> int:
        """Number of distinct (state, action) pairs tried so far."""
        return int(np.count_nonzero(self.visit_counts))

    def update(self, state: int, action: int, reward: float, next_state: int, terminated: bool) -> None:
        """
        Record one real transition.

        :param state: State in which the action was taken
        :param action: Action taken
        :param reward: Reward received
        :param next_state: State reached (the true last state when the episode ended)
        :param terminated: Whether ``next_state`` is terminal (not a time-limit truncation)
        """
        self.time += 1
        if self.visit_counts[state, action] == 0:
            if self.n_tried[state] == 0:
                self.observed_states.append(state)
            self.tried_actions[state, self.n_tried[state]] = action
            self.n_tried[state] += 1
        self.visit_counts[state, action] += 1
        self.last_visit[state, action] = self.time
        previous_next_state = int(self.next_states[state, action])
        if not self.stochastic and previous_next_state >= 0 and previous_next_state != next_state:
            # The deterministic model forgets the old outcome, so the pair no longer leads to the old next state
            del self.predecessors[previous_next_state][(state, action)]
        self.next_states[state, action] = next_state
        self.rewards[state, action] = reward
        self.terminals[state, action] = terminated
        self.predecessors[next_state][(state, action)] = None
        if self.stochastic:
            self.transition_counts[state, action, next_state] += 1
            self.reward_sums[state, action, next_state] += reward
            self.terminal_counts[state, action, next_state] += int(terminated)

    def sample_pairs(
        self, u_states: np.ndarray, u_actions: np.ndarray, include_untried: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Draw previously observed states uniformly, then for each an action uniformly among those tried there
        (step (f) of the Tabular Dyna-Q box) or among all actions (Dyna-Q+, footnote of section 8.3).

        :param u_states: Uniform numbers in [0, 1) choosing the states
        :param u_actions: Uniform numbers in [0, 1) choosing the actions
        :param include_untried: Whether actions never tried in a state can be drawn
        :return: The states and actions
        """
        n_observed = len(self.observed_states)
        if n_observed == 0:
            raise RuntimeError("The model has no transition yet: call update() first")
        indices = np.minimum((u_states * n_observed).astype(np.int64), n_observed - 1)
        states = np.asarray(self.observed_states, dtype=np.int64)[indices]
        if include_untried:
            return states, np.minimum((u_actions * self.n_actions).astype(np.int64), self.n_actions - 1)
        n_tried = self.n_tried[states]
        return states, self.tried_actions[states, np.minimum((u_actions * n_tried).astype(np.int64), n_tried - 1)]

    def predict(
        self, states: np.ndarray, actions: np.ndarray, u_next: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Predicted outcomes of pairs. A pair never tried leads back to its state with reward 0, Dyna-Q+'s initial
        model (footnote of section 8.3).

        :param states: States
        :param actions: Actions
        :param u_next: Uniform numbers in [0, 1) choosing the next states (stochastic model only)
        :return: Rewards, next states and the probabilities that the episode continues (0 for a terminal
            transition; for the stochastic model, the fraction of non-terminal outcomes observed for that next state)
        """
        states, actions = np.asarray(states, dtype=np.int64), np.asarray(actions, dtype=np.int64)
        tried = self.visit_counts[states, actions] > 0
        if not self.stochastic:
            rewards = np.where(tried, self.rewards[states, actions], 0.0)
            next_states = np.where(tried, self.next_states[states, actions], states)
            continue_probs = np.where(tried & self.terminals[states, actions], 0.0, 1.0)
            return rewards, next_states, continue_probs
        counts = self.transition_counts[states, actions]
        # First next state whose cumulative count exceeds u * n(s, a): drawn with probability n(s, a, s') / n(s, a)
        thresholds = np.asarray(u_next) * self.visit_counts[states, actions]
        next_states = np.argmax(np.cumsum(counts, axis=1) > thresholds[:, None], axis=1)
        next_counts = np.maximum(counts[np.arange(len(states)), next_states], 1)
        rewards = self.reward_sums[states, actions, next_states] / next_counts
        continue_probs = 1.0 - self.terminal_counts[states, actions, next_states] / next_counts
        return (
            np.where(tried, rewards, 0.0),
            np.where(tried, next_states, states),
            np.where(tried, continue_probs, 1.0),
        )

    def outcomes(self, state: int, action: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """
        Predicted distribution of outcomes of a pair, for expected updates.

        :param state: State
        :param action: Action
        :return: Probabilities, mean rewards, next states and continuation probabilities, one entry per possible
            next state (a single entry for the deterministic model and for untried pairs)
        """
        if self.visit_counts[state, action] == 0 or not self.stochastic:
            rewards, next_states, continue_probs = self.predict(np.array([state]), np.array([action]), np.zeros(1))
            return np.ones(1), rewards, next_states, continue_probs
        counts = self.transition_counts[state, action]
        next_states = np.flatnonzero(counts)
        next_counts = counts[next_states]
        probs = next_counts / next_counts.sum()
        rewards = self.reward_sums[state, action, next_states] / next_counts
        continue_probs = 1.0 - self.terminal_counts[state, action, next_states] / next_counts
        return probs, rewards, next_states, continue_probs


class PriorityQueue:
    """
    Max-priority queue in which each key appears at most once, with the highest priority it was pushed with
    (the PQueue of the prioritized sweeping box, Sutton & Barto 2018, section 8.4). Equal priorities pop in the
    order they were pushed, so runs are reproducible.
    """

    def __init__(self) -> None:
        # Entries (-priority, insertion number, key); entries overtaken by a higher priority stay in the heap and
        # are skipped when popped
        self._heap: list[tuple[float, int, Hashable]] = []
        # Queued keys with (priority, insertion number) of their live entry
        self._priorities: dict[Hashable, tuple[float, int]] = {}
        self._n_pushed = 0

    def __len__(self) -> int:
        return len(self._priorities)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._priorities

    def push(self, key: Hashable, priority: float) -> None:
        """
        Insert ``key``, or raise its priority if it is already queued with a lower one.

        :param key: Item to queue
        :param priority: Its priority
        """
        if priority > self._priorities.get(key, (-np.inf, -1))[0]:
            self._priorities[key] = (priority, self._n_pushed)
            heapq.heappush(self._heap, (-priority, self._n_pushed, key))
            self._n_pushed += 1

    def pop(self) -> tuple[Hashable, float]:
        """
        Remove the key with the highest priority.

        :return: The key and its priority
        """
        while self._heap:
            neg_priority, push_number, key = heapq.heappop(self._heap)
            if self._priorities.get(key, (None, -1))[1] == push_number:
                del self._priorities[key]
                return key, -neg_priority
        raise IndexError("pop from an empty PriorityQueue")

    def clear(self) -> None:
        """Remove every key."""
        self._heap.clear()
        self._priorities.clear()
