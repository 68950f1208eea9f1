"""
Monte Carlo tree search (MCTS) over a Discrete action space, through any model behind :class:`SearchModel`.

UCT (UCB1 applied to trees): Kocsis & Szepesvari (2006), http://ggp.stanford.edu/readings/uct.pdf; PUCT with a prior
and min-max normalised values as in AlphaZero and MuZero: https://arxiv.org/abs/1911.08265 (appendix B).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
from gymnasium import spaces

SELECTIONS = ("ucb1", "puct")

#: ``value_fn(observation) -> float``: estimated discounted return from a state, given ``model.observation(state)``.
ValueFn = Callable[[Any], float]
#: ``prior_fn(observation) -> (n_actions,)`` non-negative weights of the actions (normalised to a distribution).
PriorFn = Callable[[Any], np.ndarray]


@runtime_checkable
class SearchModel(Protocol):
    """
    The model MCTS searches through: a known simulator (:class:`~sb3_mbrl.common.planning.EnvSimulator`), a learned
    dynamics model (:class:`~sb3_mbrl.common.planning.DynamicsModelSimulator`) or, later, a latent model (MuZero).

    A state is an opaque object: the search only stores it in the tree and hands it back to :meth:`step`, so a
    model may use env snapshots, observation tensors or latent vectors. A state is never changed once created
    (the tree steps the same state once per action).
    """

    def root(self, observation: Any) -> Any:
        """The state to search from, for the current ``observation`` (a simulator reads its env's state instead)."""
        ...

    def step(self, state: Any, action: int) -> tuple[Any, float, bool]:
        """One transition from ``state``: ``(next_state, reward, terminated)``; ``action`` is in the action space."""
        ...

    def observation(self, state: Any) -> Any:
        """What ``value_fn`` and ``prior_fn`` receive for ``state`` (an observation; MuZero: the latent state)."""
        ...


@runtime_checkable
class BatchRolloutModel(Protocol):
    """
    A :class:`SearchModel` that can also step several rollouts from one state at once (one batched model call per
    step, e.g. :class:`~sb3_mbrl.common.planning.DynamicsModelSimulator`); :class:`MCTS` uses it with
    ``n_rollouts > 1``, and steps the rollouts one by one through :meth:`SearchModel.step` for other models.
    """

    def rollout(self, state: Any, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, Any]:
        """
        ``n`` rollouts from ``state``, row ``i`` taking the actions ``actions[i]`` (``(n, depth)``, in the action space).

        :return: rewards ``(n, depth)``, terminations ``(n, depth)`` (bool; entries after a row's first termination
            are ignored) and the ``n`` observations reached (what ``value_fn`` receives; read only for the rows that
            never terminated)
        """
        ...


class Node:
    """
    One state of the search tree; the edge that leads to it holds the reward and whether the state is terminal.

    :param state: the model's state (opaque)
    :param reward: reward of the transition into this node
    :param terminal: the transition into this node ended the episode
    :param depth: number of transitions from the root
    """

    __slots__ = ("state", "reward", "terminal", "depth", "priors", "children", "visit_count", "value_sum")

    def __init__(self, state: Any, reward: float = 0.0, terminal: bool = False, depth: int = 0) -> None:
        self.state = state
        self.reward = reward
        self.terminal = terminal
        self.depth = depth
        self.priors: np.ndarray | None = None  # prior of each action, set by the expansion
        self.children: dict[int, Node] = {}  # action index -> child, for the actions tried so far
        self.visit_count = 0
        self.value_sum = 0.0

    @property
    def expanded(self) -> bool:
        """Whether the node's actions have priors (its children can be selected)."""
        return self.priors is not None

    @property
    def value(self) -> float:
        """Mean backed-up return from this state, ``value_sum / visit_count`` (0 before the first visit)."""
        return self.value_sum / self.visit_count if self.visit_count > 0 else 0.0

    def __repr__(self) -> str:
        return (
            f"Node(depth={self.depth}, reward={self.reward}, terminal={self.terminal}, visits={self.visit_count}, "
            f"value={self.value:.4g}, children={sorted(self.children)})"
        )


class MinMaxStats:
    """Running minimum and maximum of the Q values of a tree, to normalise them into [0, 1] (MuZero, appendix B)."""

    def __init__(self) -> None:
        self.minimum = math.inf
        self.maximum = -math.inf

    def update(self, value: float) -> None:
        self.minimum = min(self.minimum, value)
        self.maximum = max(self.maximum, value)

    def normalize(self, value: float) -> float:
        """``(value - min) / (max - min)``; 0 while every Q value seen is the same (no spread to scale by yet)."""
        if self.maximum > self.minimum:
            return (value - self.minimum) / (self.maximum - self.minimum)
        return 0.0


@dataclass
class SearchResult:
    """
    The outcome of one search.

    :param action: the chosen action, in the action space (``start`` offset included)
    :param visit_counts: ``N(root, a)`` per action index, shape ``(n_actions,)``
    :param visit_policy: the visit-count distribution ``N(root, a) / sum_b N(root, b)`` (AlphaZero's policy target)
    :param q_values: ``Q(root, a) = r + gamma * V(child)`` per action index, NaN for actions never tried
    :param root_value: mean backed-up return of the root
    :param stats: scalar statistics: ``root_value``, ``visit_entropy`` (nats), ``max_depth``, ``n_simulations``,
        ``model_steps``, ``time_ms``
    :param root: the root of the search tree
    """

    action: int
    visit_counts: np.ndarray
    visit_policy: np.ndarray
    q_values: np.ndarray
    root_value: float
    stats: dict[str, float] = field(default_factory=dict)
    root: Node | None = None


def check_discrete_action_space(action_space: spaces.Space, name: str = "MCTS") -> spaces.Discrete:
    """Return ``action_space`` if it is Discrete, else raise one clear ``ValueError`` naming the fix."""
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"{name} searches a Discrete action space, got {action_space}: for continuous actions use a trajectory "
            "optimiser (sb3_mbrl.MPCPolicy with planner='cem'), or discretise the actions with an action wrapper."
        )
    return action_space


class MCTS:
    """
    Monte Carlo tree search for Discrete actions: UCT (Kocsis & Szepesvari, 2006,
    http://ggp.stanford.edu/readings/uct.pdf) or PUCT with a prior (AlphaZero, MuZero:
    https://arxiv.org/abs/1911.08265).

    Each of the ``n_simulations`` simulations runs the four phases of the textbook algorithm:

    1. **Selection**: from the root, follow the child of highest score until a node not yet in the tree, a terminal
       node or a node at ``max_depth``. ``selection="ucb1"``: ``Q + c_uct * sqrt(ln N(s) / N(s, a))``, where every
       untried action comes first (in index order); ``selection="puct"``:
       ``Q + c_puct * P(s, a) * sqrt(N(s)) / (1 + N(s, a))`` (``sqrt(max(N(s), 1))``, so that the prior also orders
       the first visit), where an untried action has ``Q = 0``. ``N(s) = sum_b N(s, b)``; ties go to the lowest
       action index. ``Q(s, a) = r(s, a) + gamma * V(s')`` is min-max normalised into [0, 1] over the tree
       (``normalize_values``, MuZero), so that the constants fit rewards of any scale.
    2. **Expansion**: the selected untried action is stepped through the model once, adding one node per simulation;
       the new node gets the priors of its actions (``prior_fn`` of its observation, uniform without one).
    3. **Simulation**: the new node is evaluated by a random rollout of ``rollout_depth`` steps (uniform actions,
       discounted rewards until termination), plus ``gamma^k * value_fn`` of the state reached if ``value_fn`` is given
       (``rollout_depth=0``: ``value_fn`` alone; neither: 0). A terminal node is worth 0. With ``n_rollouts > 1`` the
       value is the mean of that many rollouts, stepped together by a :class:`BatchRolloutModel` (one batched model
       call per step, e.g. a learned model), else one after the other.
    4. **Backpropagation**: the discounted return ``G <- r + gamma * G`` is added to every node on the path.

    The root is expanded before the first simulation. ``dirichlet_alpha`` mixes Dirichlet noise into the root's priors,
    ``P = (1 - exploration_fraction) * P + exploration_fraction * Dir(alpha)`` (AlphaZero's exploration in self-play;
    only PUCT reads priors). The action taken is the most visited one at ``temperature=0`` (ties broken by the seeded
    generator), else drawn with probabilities ``N(root, a)^(1 / temperature)``.

    With ``reuse_tree=True`` a search starts from the subtree of the action the previous search chose, with its
    visits and values, when that child's observation (``model.observation``) equals the new observation exactly:
    with a deterministic known simulator each search then adds ``n_simulations`` to what the last one learned about
    the states ahead (AlphaZero and MuZero keep the subtree in the same way). Otherwise (a new episode, a stochastic
    env, a learned model whose prediction differs from the real observation) the search starts a new tree.

    All randomness (rollouts, noise, ties, sampling) comes from one numpy generator seeded by ``seed``: the same seed
    and the same model give the same searches.

    :param model: the model to search through (:class:`SearchModel`)
    :param action_space: the Discrete action space
    :param n_simulations: simulations per search (one model step of expansion each, plus the rollout's)
    :param selection: ``"ucb1"`` (UCT) or ``"puct"`` (AlphaZero/MuZero, with ``prior_fn`` or a uniform prior)
    :param c_uct: exploration constant of UCB1 (``sqrt(2)``: UCB1's for rewards in [0, 1], the scale of normalised Q)
    :param c_puct: exploration constant of PUCT (MuZero's ``c1 = 1.25``)
    :param gamma: discount factor of the backed-up returns and rollouts
    :param rollout_depth: number of random steps of the rollout that evaluates a new node (0: no rollout)
    :param n_rollouts: number of random rollouts averaged to evaluate a new node (batched when the model is a
        :class:`BatchRolloutModel`)
    :param max_depth: depth beyond which nodes are not expanded (evaluated only); None for no limit
    :param value_fn: optional ``value_fn(observation) -> float``, the value at the end of a rollout (or of the node
        itself with ``rollout_depth=0``)
    :param prior_fn: optional ``prior_fn(observation) -> (n_actions,)`` weights, for ``selection="puct"``
    :param normalize_values: min-max normalise Q values in the selection (MuZero); False uses raw Q values (then
        scale ``c_uct``/``c_puct`` to the returns)
    :param dirichlet_alpha: concentration of the root's Dirichlet noise (AlphaZero: 0.3 for chess, MuZero Atari:
        0.25); None for no noise
    :param exploration_fraction: weight of the Dirichlet noise in the root's priors (AlphaZero: 0.25)
    :param temperature: default temperature of the final choice (0: the most visited action)
    :param reuse_tree: start each search from the previous search's subtree of the chosen action when its observation
        equals the new one (a deterministic simulator); :meth:`reset` drops the kept subtree
    :param seed: seed (or a numpy generator) of all the search's random numbers
    """

    def __init__(
        self,
        model: SearchModel,
        action_space: spaces.Space,
        n_simulations: int = 50,
        selection: str = "ucb1",
        c_uct: float = math.sqrt(2.0),
        c_puct: float = 1.25,
        gamma: float = 0.99,
        rollout_depth: int = 20,
        n_rollouts: int = 1,
        max_depth: int | None = None,
        value_fn: ValueFn | None = None,
        prior_fn: PriorFn | None = None,
        normalize_values: bool = True,
        dirichlet_alpha: float | None = None,
        exploration_fraction: float = 0.25,
        temperature: float = 0.0,
        reuse_tree: bool = False,
        seed: int | np.random.Generator | None = None,
    ) -> None:
        discrete = check_discrete_action_space(action_space)
        if n_simulations < 1:
            raise ValueError(f"n_simulations must be >= 1, got {n_simulations}")
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
        if c_uct < 0 or c_puct < 0:
            raise ValueError(f"c_uct and c_puct must be >= 0, got {c_uct} and {c_puct}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if rollout_depth < 0:
            raise ValueError(f"rollout_depth must be >= 0, got {rollout_depth}")
        if n_rollouts < 1:
            raise ValueError(f"n_rollouts must be >= 1, got {n_rollouts}")
        if max_depth is not None and max_depth < 1:
            raise ValueError(f"max_depth must be >= 1 or None, got {max_depth}")
        if dirichlet_alpha is not None and dirichlet_alpha <= 0:
            raise ValueError(f"dirichlet_alpha must be > 0 or None, got {dirichlet_alpha}")
        if not 0.0 <= exploration_fraction <= 1.0:
            raise ValueError(f"exploration_fraction must be in [0, 1], got {exploration_fraction}")
        if temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        self.model = model
        self._batched = isinstance(model, BatchRolloutModel)
        self.action_space = discrete
        self.n_actions = int(discrete.n)
        self.action_start = int(discrete.start)
        self.n_simulations = int(n_simulations)
        self.selection = selection
        self.c_uct = float(c_uct)
        self.c_puct = float(c_puct)
        self.gamma = float(gamma)
        self.rollout_depth = int(rollout_depth)
        self.n_rollouts = int(n_rollouts)
        self.max_depth = max_depth
        self.value_fn = value_fn
        self.prior_fn = prior_fn
        self.normalize_values = normalize_values
        self.dirichlet_alpha = dirichlet_alpha
        self.exploration_fraction = float(exploration_fraction)
        self.temperature = float(temperature)
        self.reuse_tree = bool(reuse_tree)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self._model_steps = 0
        self._root_depth = 0  # depth of the current root in its tree (> 0 for a reused subtree)
        self._kept: Node | None = None  # the chosen child of the last search, for reuse_tree

    def reset(self, seed: int | np.random.Generator | None = None) -> None:
        """Restart the random numbers from ``seed`` (a seed or a numpy generator) and drop a kept subtree."""
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self._kept = None

    def _reusable_root(self, observation: Any) -> Node | None:
        """The kept subtree, if ``reuse_tree`` and its observation is exactly ``observation``; else None."""
        kept, self._kept = self._kept, None
        if kept is None or kept.terminal:
            return None
        try:
            same = np.array_equal(np.asarray(self.model.observation(kept.state)), np.asarray(observation))
        except (TypeError, ValueError):
            return None
        return kept if same else None

    # ------------------------------------------------------------------ the search

    def search(self, observation: Any, temperature: float | None = None, add_exploration_noise: bool = True) -> SearchResult:
        """
        Search from the model's root state for ``observation`` and choose an action.

        :param observation: the current observation, passed to ``model.root``
        :param temperature: temperature of the final choice (None: the constructor's ``temperature``)
        :param add_exploration_noise: mix Dirichlet noise into the root's priors (when ``dirichlet_alpha`` is set)
        :return: the action, the root's statistics and the tree (:class:`SearchResult`)
        """
        start = time.perf_counter()
        self._model_steps = 0
        min_max = MinMaxStats()
        root = self._reusable_root(observation) if self.reuse_tree else None
        reused_visits = 0
        if root is None:
            root = Node(self.model.root(observation))
            self._expand(root)
        else:
            reused_visits = root.visit_count
            if not root.expanded:  # it was at the depth limit of the earlier root
                self._expand(root)
            self._fill_min_max(root, min_max)
        self._root_depth = root.depth
        if add_exploration_noise and self.dirichlet_alpha is not None:
            self.add_exploration_noise(root)
        max_depth = 0
        for _ in range(self.n_simulations):
            # 1. Selection (ending with 2. Expansion of one untried action, if the path reaches one)
            path = self._select(root, min_max)
            leaf = path[-1]
            # 3. Simulation
            value = 0.0 if leaf.terminal else self._evaluate(leaf)
            # 4. Backpropagation
            self._backpropagate(path, value, min_max)
            max_depth = max(max_depth, leaf.depth - self._root_depth)

        visit_counts = np.zeros(self.n_actions, dtype=np.int64)
        q_values = np.full(self.n_actions, np.nan)
        for index, child in root.children.items():
            visit_counts[index] = child.visit_count
            q_values[index] = child.reward + self.gamma * child.value
        visit_policy = visit_counts / visit_counts.sum()
        index = self._choose(visit_counts, self.temperature if temperature is None else temperature)
        nonzero = visit_policy[visit_policy > 0]
        stats = {
            "root_value": root.value,
            "visit_entropy": float(-(nonzero * np.log(nonzero)).sum()),
            "max_depth": float(max_depth),
            "n_simulations": float(self.n_simulations),
            "model_steps": float(self._model_steps),
            "reused_visits": float(reused_visits),
            "time_ms": 1000.0 * (time.perf_counter() - start),
        }
        if self.reuse_tree:
            self._kept = root.children.get(index)
        return SearchResult(
            action=self.action_start + index,
            visit_counts=visit_counts,
            visit_policy=visit_policy,
            q_values=q_values,
            root_value=root.value,
            stats=stats,
            root=root,
        )

    def _fill_min_max(self, root: Node, min_max: MinMaxStats) -> None:
        """Seed the range of Q values with those of a reused subtree (the edges below ``root``)."""
        stack = [root]
        while stack:
            node = stack.pop()
            for child in node.children.values():
                if child.visit_count > 0:
                    min_max.update(child.reward + self.gamma * child.value)
                stack.append(child)

    def _select(self, root: Node, min_max: MinMaxStats) -> list[Node]:
        """The path of one simulation, from the root to the node to evaluate (new, terminal or at ``max_depth``)."""
        node, path = root, [root]
        while not node.terminal:
            if not node.expanded:
                if self.max_depth is not None and node.depth - self._root_depth >= self.max_depth:
                    break
                self._expand(node)  # a node of a reused subtree that was at the depth limit of the earlier root
            index = int(np.argmax(self.scores(node, min_max)))  # argmax: ties go to the lowest index
            child = node.children.get(index)
            if child is None:
                child = self._add_child(node, index)
                path.append(child)
                return path
            node = child
            path.append(node)
        return path

    def _add_child(self, node: Node, index: int) -> Node:
        """2. Expansion: step the model once for an untried action and add the new node (with its priors)."""
        state, reward, terminated = self._step(node.state, index)
        child = Node(state, reward, terminated, node.depth + 1)
        node.children[index] = child
        if not terminated and (self.max_depth is None or child.depth - self._root_depth < self.max_depth):
            self._expand(child)
        return child

    def _expand(self, node: Node) -> None:
        """Give a node the priors of its actions: ``prior_fn`` of its observation, or uniform."""
        if self.prior_fn is None:
            node.priors = np.full(self.n_actions, 1.0 / self.n_actions)
            return
        weights = np.asarray(self.prior_fn(self.model.observation(node.state)), dtype=np.float64).reshape(-1)
        if weights.shape != (self.n_actions,) or not np.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(
                f"prior_fn must return {self.n_actions} finite, non-negative weights with a positive sum, got {weights}"
            )
        node.priors = weights / weights.sum()

    def add_exploration_noise(self, root: Node) -> None:
        """Mix Dirichlet noise into the priors of an expanded root: ``(1 - f) * P + f * Dir(alpha)`` (AlphaZero)."""
        assert root.priors is not None and self.dirichlet_alpha is not None
        noise = self.rng.dirichlet(np.full(self.n_actions, self.dirichlet_alpha))
        root.priors = (1.0 - self.exploration_fraction) * root.priors + self.exploration_fraction * noise

    def scores(self, node: Node, min_max: MinMaxStats) -> np.ndarray:
        """
        Selection scores of the actions of an expanded node (UCB1 or PUCT, see the class docstring).

        :param node: an expanded node
        :param min_max: the range of the tree's Q values (for ``normalize_values``)
        :return: one score per action index, ``inf`` for the untried actions under UCB1
        """
        assert node.priors is not None, "only an expanded node has scores"
        visits = np.zeros(self.n_actions)
        q = np.zeros(self.n_actions)
        for index, child in node.children.items():
            visits[index] = child.visit_count
            value = child.reward + self.gamma * child.value
            q[index] = min_max.normalize(value) if self.normalize_values else value
        total = visits.sum()
        if self.selection == "ucb1":
            tried = visits > 0
            scores = np.full(self.n_actions, np.inf)
            if total > 0:
                scores[tried] = q[tried] + self.c_uct * np.sqrt(math.log(total) / visits[tried])
            return scores
        return q + self.c_puct * node.priors * math.sqrt(max(total, 1.0)) / (1.0 + visits)

    def _evaluate(self, node: Node) -> float:
        """3. Simulation: ``n_rollouts`` random rollouts of ``rollout_depth`` steps, then ``value_fn`` if given."""
        if self.n_rollouts == 1 or self.rollout_depth == 0:
            return self._rollout(node.state)
        if self._batched:
            return self._batch_rollout(node.state)
        return float(np.mean([self._rollout(node.state) for _ in range(self.n_rollouts)]))

    def _batch_rollout(self, state: Any) -> float:
        """The mean return of ``n_rollouts`` rollouts stepped together by the model (:class:`BatchRolloutModel`)."""
        n, depth = self.n_rollouts, self.rollout_depth
        actions = self.action_start + self.rng.integers(self.n_actions, size=(n, depth))
        rewards, terminated, observations = cast(BatchRolloutModel, self.model).rollout(state, actions)
        rewards = np.asarray(rewards, dtype=np.float64)
        terminated = np.asarray(terminated, dtype=bool)
        if rewards.shape != (n, depth) or terminated.shape != (n, depth):
            raise ValueError(
                f"model.rollout must return rewards and terminations of shape {(n, depth)}, got {rewards.shape} and "
                f"{terminated.shape}"
            )
        # a row collects the reward of the step on which it terminates, and nothing afterwards
        ended_before = np.concatenate([np.zeros((n, 1), dtype=bool), np.cumsum(terminated, axis=1)[:, :-1] > 0], axis=1)
        live_rewards = np.where(ended_before, 0.0, rewards)
        if not np.isfinite(live_rewards).all():
            raise FloatingPointError("The model returned non-finite rollout rewards; refusing to back them up")
        values = live_rewards @ (self.gamma ** np.arange(depth))
        self._model_steps += int((~ended_before).sum())
        if self.value_fn is not None:
            for row in np.flatnonzero(~terminated.any(axis=1)):
                estimate = float(self.value_fn(observations[row]))
                if not math.isfinite(estimate):
                    raise FloatingPointError(f"value_fn returned {estimate}; refusing to back it up")
                values[row] += self.gamma**depth * estimate
        return float(values.mean())

    def _rollout(self, state: Any) -> float:
        """One random rollout of ``rollout_depth`` steps from ``state``, then ``value_fn`` if given."""
        value, discount = 0.0, 1.0
        for _ in range(self.rollout_depth):
            state, reward, terminated = self._step(state, int(self.rng.integers(self.n_actions)))
            value += discount * reward
            discount *= self.gamma
            if terminated:
                return value
        if self.value_fn is not None:
            estimate = float(self.value_fn(self.model.observation(state)))
            if not math.isfinite(estimate):
                raise FloatingPointError(f"value_fn returned {estimate}; refusing to back it up")
            value += discount * estimate
        return value

    def _backpropagate(self, path: list[Node], value: float, min_max: MinMaxStats) -> None:
        """4. Backpropagation: add the discounted return ``G <- r + gamma * G`` to each node, from the leaf up."""
        for node in reversed(path):
            node.value_sum += value
            node.visit_count += 1
            if node is not path[0]:
                min_max.update(node.reward + self.gamma * node.value)  # Q of the edge into the node
            value = node.reward + self.gamma * value

    def _choose(self, visit_counts: np.ndarray, temperature: float) -> int:
        """The final decision: the most visited action (temperature 0) or a draw from ``N^(1 / temperature)``."""
        if temperature < 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        if temperature == 0:
            best = np.flatnonzero(visit_counts == visit_counts.max())
            return int(best[0]) if len(best) == 1 else int(self.rng.choice(best))
        with np.errstate(divide="ignore"):
            logits = np.log(visit_counts.astype(np.float64)) / temperature
        probs = np.exp(logits - logits.max())
        return int(self.rng.choice(self.n_actions, p=probs / probs.sum()))

    def _step(self, state: Any, index: int) -> tuple[Any, float, bool]:
        next_state, reward, terminated = self.model.step(state, self.action_start + index)
        reward = float(reward)
        if not math.isfinite(reward):
            raise FloatingPointError(f"The model returned reward {reward}; refusing to back it up")
        self._model_steps += 1
        return next_state, reward, bool(terminated)

    def __repr__(self) -> str:
        return (
            f"MCTS(selection={self.selection!r}, n_simulations={self.n_simulations}, n_actions={self.n_actions}, "
            f"gamma={self.gamma}, rollout_depth={self.rollout_depth}, n_rollouts={self.n_rollouts})"
        )
