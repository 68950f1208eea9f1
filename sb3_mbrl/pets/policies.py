"""
The model-predictive-control policy of PETS: plans through the dynamics model it owns, acts with the first action.
"""

from __future__ import annotations

import copy
import hashlib
import time
import warnings
from collections.abc import Sequence
from typing import Any, ClassVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.common.utils import get_device

from sb3_mbrl.common.model_settings import MODEL_SIGNATURE_DEFAULTS, resolve_model_kwargs
from sb3_mbrl.common.models import PROPAGATIONS, EnsembleDynamicsModel
from sb3_mbrl.common.planning import (
    MCTS,
    CEMOptimizer,
    DynamicsModelSimulator,
    ICEMOptimizer,
    MPPIOptimizer,
    RandomShootingOptimizer,
    TrajectoryOptimizer,
    shift_plan,
    trajectory_objective,
)
from sb3_mbrl.common.tasks import RewardFn, TerminationFn
from sb3_mbrl.common.utils import check_model_based_spaces

# keys of model_kwargs that the policy sets itself
MPC_RESERVED: dict[str, str] = {
    "observation_space": "the policy takes it from the env",
    "action_space": "the policy takes it from the env",
    "device": "use the device argument",
    "learn_reward": "use the learn_reward argument",
    "learn_termination": "use the learn_termination argument",
    "reward_fn": "use the reward_fn argument",
    "termination_fn": "use the termination_fn argument",
}

#: ``planner=`` names and their optimisers (``planner_kwargs`` go to the constructor).
PLANNERS: dict[str, type[TrajectoryOptimizer]] = {
    "cem": CEMOptimizer,
    "icem": ICEMOptimizer,
    "mppi": MPPIOptimizer,
    "random": RandomShootingOptimizer,
}

#: ``planner=`` names of tree searches over Discrete actions (``planner_kwargs`` go to
#: :class:`~sb3_mbrl.common.planning.MCTS`).
TREE_PLANNERS: tuple[str, ...] = ("mcts",)

#: Every ``planner=`` name.
PLANNER_NAMES: tuple[str, ...] = (*sorted(PLANNERS), *TREE_PLANNERS)

#: Defaults applied under the user's ``planner_kwargs``: mbrl-lib's cart-pole PETS configuration for CEM
#: (population 350; 5 iterations, 10% elites and momentum 0.1 are also CEMOptimizer's own defaults); for MCTS a search
#: sized for a learned model on a CPU (see docs/algorithms/mcts.md, "Over a learned model").
PLANNER_DEFAULT_KWARGS: dict[str, dict[str, Any]] = {
    "cem": {"population_size": 350},
    "mcts": {"n_simulations": 32, "rollout_depth": 10, "n_rollouts": 4},
}

# keys of planner_kwargs that the policy sets itself
TRAJECTORY_RESERVED = ("horizon", "generator", "device", "action_low", "action_high")
MCTS_RESERVED = ("model", "action_space", "seed")

#: The search statistics of planner="mcts" (:attr:`SearchResult.stats <sb3_mbrl.common.planning.SearchResult>`) kept
#: in ``last_planner_stats`` (mean over the rows) and logged by PETS under ``planner/``.
MCTS_STATS: tuple[str, ...] = ("root_value", "visit_entropy", "max_depth", "model_steps")


def resolve_propagation(planner: str, propagation: str | None) -> str:
    """``propagation`` or, for None, the planner's default: ``"mean"`` for tree search, ``"fixed"`` otherwise."""
    if propagation is None:
        return "mean" if planner in TREE_PLANNERS else "fixed"
    return propagation


def check_planner_action_space(action_space: spaces.Space, planner: str, name: str = "PETS") -> None:
    """
    Raise one ``ValueError`` naming the fix when ``planner`` is unknown or cannot plan in ``action_space``: tree search
    needs Discrete actions, the trajectory optimisers need a Box (whose bounds :func:`check_box_action_space` checks).
    """
    if planner not in PLANNER_NAMES:
        raise ValueError(f"planner must be one of {list(PLANNER_NAMES)}, got {planner!r}")
    if planner in TREE_PLANNERS and not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"{name}(planner={planner!r}) searches a tree over Discrete actions, got {action_space}: for Box actions use "
            "a trajectory optimiser, planner='cem' (or 'icem', 'mppi', 'random'); other spaces need an action wrapper "
            "that exposes a Discrete space."
        )
    if planner in TREE_PLANNERS and int(cast(spaces.Discrete, action_space).start) != 0:
        raise ValueError(
            f"{name}(planner={planner!r}) needs a Discrete action space starting at 0 (the dynamics model one-hot "
            f"encodes the action index), got {action_space}: shift it with an action wrapper."
        )
    if planner not in TREE_PLANNERS and isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"{name}(planner={planner!r}) optimises continuous action sequences, got {action_space}: for Discrete "
            "actions pass planner='mcts' (tree search over the learned model), or use sb3_mbrl.DynaDQN (Dyna-style DQN "
            "on the same dynamics model)."
        )

#: ``planning_dtype`` names: the dtype of the model's matmuls while planning (``torch.autocast``).
PLANNING_DTYPES: dict[str, th.dtype | None] = {
    "float32": None,
    "bfloat16": th.bfloat16,
    "float16": th.float16,
}


def planning_autocast_dtype(planning_dtype: str | th.dtype | None) -> th.dtype | None:
    """The autocast dtype of a ``planning_dtype`` setting (None: plain float32)."""
    if planning_dtype is None or planning_dtype == th.float32:
        return None
    if isinstance(planning_dtype, th.dtype):
        if planning_dtype not in (th.bfloat16, th.float16):
            raise ValueError(f"planning_dtype must be float32, bfloat16 or float16, got {planning_dtype}")
        return planning_dtype
    name = str(planning_dtype).lower().replace("torch.", "")
    name = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16", "half": "float16"}.get(name, name)
    if name not in PLANNING_DTYPES:
        raise ValueError(f"planning_dtype must be one of {sorted(PLANNING_DTYPES)} or None, got {planning_dtype!r}")
    return PLANNING_DTYPES[name]


def _row_seed(base_seed: int, stream: int, row: int, extra: int = 0) -> int:
    """A well-mixed 63-bit seed for (base seed, stream, row, extra): independent generators per env and per use."""
    entropy = [int(base_seed) % 2**63, stream, row, extra]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint64)[0] >> 1)


def check_replan_every(replan_every: int, horizon: int, planner: str, name: str = "PETS") -> None:
    """
    Raise one ``ValueError`` naming the fix unless ``replan_every`` is an integer in ``[1, horizon]`` (and 1 for tree
    search, which returns one action, not a plan).
    """
    if isinstance(replan_every, bool) or not isinstance(replan_every, (int, np.integer)):
        raise ValueError(f"{name}(replan_every=...) must be an int in [1, horizon], got {replan_every!r}")
    if planner in TREE_PLANNERS and replan_every != 1:
        raise ValueError(
            f"{name}(planner={planner!r}) plans one action per search, not a sequence: replan_every must be 1, got "
            f"{replan_every}"
        )
    if not 1 <= replan_every <= horizon:
        raise ValueError(
            f"{name}(replan_every={replan_every}) must be in [1, horizon={horizon}]: pass 1 for MPC (replan at every "
            f"step) up to horizon={horizon} (execute each whole plan open loop), or raise horizon"
        )


def _shift_plan_by(plan: th.Tensor, steps: int, fill: float | th.Tensor) -> th.Tensor:
    """:func:`shift_plan` ``steps`` times: the warm start after executing the first ``steps`` actions of ``plan``."""
    for _ in range(steps):
        plan = shift_plan(plan, fill)
    return plan


class PlannerState:
    """
    The warm-start memory of :class:`MPCPolicy` for a batch of environments: per env, one trajectory optimiser
    (with its own seeded torch generator and any memory of its own, such as iCEM's shifted elites), the last
    plan, shifted by the steps executed from it to initialise the next optimisation, and how many of its actions
    were executed (``executed``: with ``replan_every > 1`` the next actions come from the plan until
    ``replan_every`` of them are executed). With ``planner="mcts"`` a row holds its generator
    only: each search starts a new tree (a learned model's predicted child is not the real next state, so no subtree
    is kept), its random numbers drawn from the row's generator.

    :param policy: the policy whose planner settings are used
    :param stream: index of this state's random stream (e.g. 0 for training, 1 for ``predict``), so that
        planning in one state does not change the random numbers of another
    """

    def __init__(self, policy: MPCPolicy, stream: int) -> None:
        self.policy = policy
        self.stream = stream
        self.optimizers: list[TrajectoryOptimizer] = []
        self.generators: list[th.Generator] = []
        self.plans: list[th.Tensor | None] = []
        self.executed: list[int] = []

    def __len__(self) -> int:
        return len(self.generators)

    def resize(self, n_rows: int) -> None:
        """Hold ``n_rows`` envs; a new size starts every row afresh (new optimisers, seeded generators)."""
        if n_rows == len(self):
            return
        self.generators = [
            th.Generator(device=self.policy.device).manual_seed(self._seed(row)) for row in range(n_rows)
        ]
        if self.policy.planner in TREE_PLANNERS:
            self.optimizers = []  # the policy's search, seeded from the row's generator at each step
        else:
            self.optimizers = [self.policy.make_optimizer(gen) for gen in self.generators]
        self.plans = [None] * n_rows
        self.executed = [0] * n_rows

    def _seed(self, row: int) -> int:
        return _row_seed(self.policy.planner_seed, self.stream, row)

    def copy(self) -> PlannerState:
        """An independent copy (plans, optimiser memory, generator states) for the same policy."""
        return copy.deepcopy(self, memo={id(self.policy): self.policy})

    def reset(self, rows: Sequence[int] | np.ndarray | None = None) -> None:
        """Forget the warm start (and the optimisers' own memory) of ``rows`` (default: all), e.g. at episode starts."""
        for row in range(len(self)) if rows is None else rows:
            self.plans[int(row)] = None
            self.executed[int(row)] = 0
            if self.optimizers:
                self.optimizers[int(row)].reset()

    def reseed(self, observation: th.Tensor) -> None:
        """
        Seed every row's generator from the policy's seed and that row's observation (what ``deterministic=True``
        does before planning): the same observation always gets the same random numbers, while the successive
        observations of an episode get fresh ones (the same numbers at every step would bias the plans, e.g. drift
        the cart-pole's cart steadily to one side).
        """
        rows = observation.detach().to("cpu", th.float64).numpy()
        for row, gen in enumerate(self.generators):
            digest = hashlib.blake2b(rows[row].tobytes(), digest_size=8).digest()
            gen.manual_seed(_row_seed(self.policy.planner_seed, self.stream, row, int.from_bytes(digest, "little")))


class MPCPolicy(BasePolicy):
    """
    Model-predictive control through a probabilistic ensemble dynamics model (PETS):
    https://arxiv.org/abs/1805.12114

    For each observation, a trajectory optimiser (``planner``) searches a sequence of ``horizon`` actions that
    maximises the return predicted by rolling the sequence out through the model with ``n_particles`` particles
    (:func:`sb3_mbrl.common.planning.evaluate_action_sequences`), and the first action is taken. The next
    optimisation starts from the previous plan shifted by one step (warm start). Actions always lie inside the
    action space's bounds; they are in the env's own units (no rescaling), and so are the actions given to
    ``reward_fn`` and ``termination_fn``.

    Open-loop plans (``replan_every=k > 1``, the "Version 1.0" of model-based RL course notes, where Version 1.5 is
    MPC): the first ``k`` actions of each plan are executed one per step without replanning, then the policy plans
    again from the state reached (warm-started from the plan shifted by ``k`` steps). ``replan_every=horizon``
    executes whole plans open loop. Each env of a batch keeps its own plan and counter, and an episode start
    (``episode_start``, a reset in ``PETS.learn``) forgets them. The plan lives in the warm-start memory: a
    state-less ``predict`` (``state=None``) plans at every call; pass the returned state back (``evaluate_policy``
    does) to execute the stored plan. Benchmark: ``benchmarks/pets_open_loop.py``.

    The policy owns the dynamics model (``self.dynamics_model``, in its ``state_dict``: weights, normalisers and
    elite indices travel with ``save``/``load``) and has no trainable parameters of its own. The model is fitted
    by :class:`sb3_mbrl.PETS`.

    Warm-start memory: ``predict`` returns it as its ``state`` (one plan per row of the observation batch, as SB3's
    recurrent policies return their hidden state): pass it back at the next call (``evaluate_policy`` and
    ``EvalCallback`` do) to start from the shifted plan; ``state=None`` plans from scratch, and ``episode_start``
    forgets the plan of the rows whose episode starts; a batch of another size starts afresh. The state passed in is
    never changed. ``PETS.learn`` plans in its own memory and with its own random numbers, so evaluating during
    training does not change the training run. ``deterministic=True`` seeds the planner's random numbers from
    ``planner_seed`` and the observation at each call: the action is then a function of the observation and the
    state passed in only (the same ``(observation, state)`` gives the same action, also for two policies with the
    same weights and ``planner_seed``). With ``deterministic=False`` the random numbers run on from the seed.

    Discrete actions: ``planner="mcts"`` searches a tree over the actions instead
    (:class:`~sb3_mbrl.common.planning.MCTS`, UCT by default) through the same model
    (:class:`~sb3_mbrl.common.planning.DynamicsModelSimulator`: the elites' mean, ``propagation="mean"``, with the
    model's ``reward_fn``/``termination_fn`` or learned heads; the functions receive one-hot actions), and takes the most
    visited action. ``planner_kwargs`` go to ``MCTS`` over :data:`PLANNER_DEFAULT_KWARGS` (``n_simulations``,
    ``rollout_depth``, ``n_rollouts``, ``selection``, ``gamma``, ``max_depth``, ``dirichlet_alpha``, ``temperature``,
    ...); ``horizon`` and ``n_particles`` are not used. ``deterministic=True`` searches with temperature 0 and no root
    noise, its random numbers (rollouts, ties) seeded from ``planner_seed`` and the observation; the state carries no
    warm start (each search grows a new tree). :attr:`last_planner_stats` then holds the search statistics
    :data:`MCTS_STATS` and ``time_s``.

    :param observation_space: flat Box observation space
    :param action_space: bounded Box action space (Discrete with ``planner="mcts"``)
    :param model_kwargs: keyword arguments of the dynamics model, :class:`EnsembleDynamicsModel`, under its own names
        (``n_members``, ``n_elites``, ``hidden_sizes``, ``activation``, ``learning_rate``, ``weight_decays``,
        ``probabilistic``, ``obs_preprocess``, ...), merged over :attr:`MODEL_DEFAULTS` (the model's defaults with
        PETS's learning rate 7.5e-4); the optimiser is ``dynamics_model.optimizer``. The spaces, the device and the
        reward/termination settings are this policy's own arguments
    :param learn_reward: the model also predicts the reward (needed when ``reward_fn`` is None)
    :param learn_termination: the model also learns a termination classifier (used when ``termination_fn`` is None)
    :param reward_fn: known reward ``f(obs, action, next_obs) -> (batch,)`` used for planning instead of the
        learned reward
    :param termination_fn: known termination ``f(obs, action, next_obs) -> (batch,) bool``; particles stop collecting
        reward after a predicted termination
    :param planner: ``"cem"``, ``"icem"``, ``"mppi"`` or ``"random"`` (random shooting) for Box actions; ``"mcts"``
        (Monte Carlo tree search) for Discrete actions
    :param planner_kwargs: keyword arguments of the planner's optimiser (population size, iterations, ...) or of
        :class:`~sb3_mbrl.common.planning.MCTS`, on top of :data:`PLANNER_DEFAULT_KWARGS`
    :param horizon: planning horizon (steps); not used by ``"mcts"`` (its depth: ``rollout_depth``, ``max_depth``)
    :param n_particles: particles per action sequence (a multiple of ``n_elites`` with ``propagation="fixed"``); not
        used by ``"mcts"``
    :param propagation: ``"fixed"`` (TS-infinity: each particle keeps one elite), ``"random"`` (TS1) or
        ``"mean"`` (the elites' mean, no sampling); None: ``"fixed"``, or ``"mean"`` for ``"mcts"`` (the only choice
        there: a tree node is one predicted state)
    :param replan_every: plan every ``replan_every`` steps and execute the plan's actions in between (open loop);
        1 (default): MPC, a new plan at every step and only its first action executed; at most ``horizon``; 1 for
        ``"mcts"``
    :param planning_dtype: None / ``"float32"``, or ``"bfloat16"`` / ``"float16"`` to run the model's matmuls under
        ``torch.autocast`` while planning (states and returns stay float32)
    :param planner_seed: seed of the planners' random generators (one generator per env and per memory)
    :param device: torch device of the model and of the planning
    """

    dynamics_model: EnsembleDynamicsModel
    _call_state: PlannerState | None  # set by predict() for the duration of the call
    # model_kwargs defaults (a user's keys are merged over them): mbrl-lib's PETS learning rate
    MODEL_DEFAULTS: ClassVar[dict[str, Any]] = dict(learning_rate=7.5e-4)

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        model_kwargs: dict[str, Any] | None = None,
        learn_reward: bool = True,
        learn_termination: bool = False,
        reward_fn: RewardFn | None = None,
        termination_fn: TerminationFn | None = None,
        planner: str = "cem",
        planner_kwargs: dict[str, Any] | None = None,
        horizon: int = 15,
        n_particles: int = 20,
        propagation: str | None = None,
        replan_every: int = 1,
        planning_dtype: str | None = None,
        planner_seed: int = 0,
        device: th.device | str = "auto",
    ):
        super().__init__(observation_space, action_space, squash_output=False)
        check_planner_action_space(action_space, planner, "MPCPolicy")
        tree = planner in TREE_PLANNERS
        if not tree:
            check_box_action_space(action_space, "MPCPolicy")
        propagation = resolve_propagation(planner, propagation)
        if propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}")
        if tree and propagation != "mean":
            raise ValueError(
                f"planner={planner!r} needs propagation='mean' (the elites' mean, the default for tree search), got "
                f"{propagation!r}: a tree node stands for one predicted state, and a one-row step with 'fixed' or "
                "'random' would always use the first elite."
            )
        if tree and planning_autocast_dtype(planning_dtype) is not None:
            raise ValueError(
                f"planning_dtype={planning_dtype!r} is for the batched trajectory planners: planner={planner!r} steps "
                "one state at a time, where autocast only adds overhead; pass planning_dtype=None"
            )
        if n_particles < 1:
            raise ValueError(f"n_particles must be >= 1, got {n_particles}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        check_replan_every(replan_every, horizon, planner, "MPCPolicy")
        model_kwargs = resolve_model_kwargs("MPCPolicy", model_kwargs, self.MODEL_DEFAULTS, MPC_RESERVED)
        n_elites = model_kwargs.get("n_elites", MODEL_SIGNATURE_DEFAULTS["n_elites"])
        planner_kwargs = dict(planner_kwargs or {})
        for reserved in MCTS_RESERVED if tree else TRAJECTORY_RESERVED:
            if reserved in planner_kwargs:
                raise ValueError(
                    f"planner_kwargs must not set {reserved!r}: the policy sets it"
                    + (" (use the horizon argument)" if reserved == "horizon" else "")
                    + (" (use planner_seed)" if reserved == "seed" else "")
                )
        if tree and (horizon != 15 or n_particles != 20):
            warnings.warn(
                f"planner={planner!r} does not use horizon={horizon} nor n_particles={n_particles}: the depth of the "
                "search is planner_kwargs' rollout_depth (and max_depth), and a tree node is one predicted state.",
                stacklevel=2,
            )
        if propagation == "fixed" and n_particles % n_elites != 0:
            warnings.warn(
                f"n_particles={n_particles} is not a multiple of n_elites={n_elites}: with propagation='fixed' the "
                "action sequences are not all evaluated with the same ensemble members.",
                stacklevel=2,
            )
        self.autocast_dtype = planning_autocast_dtype(planning_dtype)
        self.model_kwargs = model_kwargs
        self.learn_reward = learn_reward
        self.learn_termination = learn_termination
        self.reward_fn = reward_fn
        self.termination_fn = termination_fn
        self.planner = planner
        self.planner_kwargs = planner_kwargs
        self.horizon = horizon
        self.n_particles = n_particles
        self.propagation = propagation
        self.replan_every = int(replan_every)
        self.planning_dtype = planning_dtype
        self.planner_seed = int(planner_seed)
        self._device = get_device(device)

        self.dynamics_model = EnsembleDynamicsModel(
            observation_space,
            action_space,
            **model_kwargs,
            learn_reward=learn_reward,
            learn_termination=learn_termination,
            termination_fn=termination_fn,
            reward_fn=reward_fn,
            device=self._device,
        )
        self.search_model: DynamicsModelSimulator | None = None
        self._search: MCTS | None = None
        if tree:
            # the model's own reward and termination (functions or learned heads), with one-hot actions
            self.search_model = DynamicsModelSimulator(self.dynamics_model, propagation="mean")
        else:
            box = cast(spaces.Box, action_space)  # checked by check_box_action_space
            self.action_low = th.as_tensor(box.low, dtype=th.float32, device=self._device).reshape(-1)
            self.action_high = th.as_tensor(box.high, dtype=th.float32, device=self._device).reshape(-1)
        try:  # build one optimiser now: bad planner_kwargs fail at construction, not at the first action
            if tree:
                self._search = self.make_search()
            else:
                self.make_optimizer(None)
        except TypeError as err:
            raise ValueError(f"Invalid planner_kwargs for planner={planner!r}: {err}") from err
        self._predict_state = PlannerState(self, stream=1)
        self.last_planner_stats: dict[str, float] = {}

    @property
    def device(self) -> th.device:
        return self._device

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            model_kwargs=self.model_kwargs,
            learn_reward=self.learn_reward,
            learn_termination=self.learn_termination,
            reward_fn=self.reward_fn,
            termination_fn=self.termination_fn,
            planner=self.planner,
            planner_kwargs=self.planner_kwargs,
            horizon=self.horizon,
            n_particles=self.n_particles,
            propagation=self.propagation,
            replan_every=self.replan_every,
            planning_dtype=self.planning_dtype,
            planner_seed=self.planner_seed,
            device=self._device,
        )
        return data

    # ------------------------------------------------------------------ planning

    def make_optimizer(self, generator: th.Generator | None) -> TrajectoryOptimizer:
        """A fresh trajectory optimiser with this policy's settings, drawing from ``generator``."""
        if self.planner not in PLANNERS:
            raise ValueError(f"planner={self.planner!r} has no trajectory optimiser: make_search() builds its search")
        kwargs = {**PLANNER_DEFAULT_KWARGS.get(self.planner, {}), **self.planner_kwargs}
        return PLANNERS[self.planner](
            self.action_low, self.action_high, horizon=self.horizon, generator=generator, device=self._device, **kwargs
        )

    def make_search(self, seed: int | None = None) -> MCTS:
        """
        A tree search with this policy's settings (``planner="mcts"``) through the policy's dynamics model.

        :param seed: seed of the search's random numbers (:meth:`plan` reseeds its search at every step)
        :return: the :class:`~sb3_mbrl.common.planning.MCTS`
        """
        if self.search_model is None:
            raise ValueError(f"planner={self.planner!r} is a trajectory optimiser: make_optimizer() builds it")
        kwargs = {**PLANNER_DEFAULT_KWARGS.get(self.planner, {}), **self.planner_kwargs}
        return MCTS(self.search_model, self.action_space, **kwargs, seed=seed)

    def make_planner_state(self, stream: int) -> PlannerState:
        """A new, empty warm-start memory with its own random stream (see :class:`PlannerState`)."""
        return PlannerState(self, stream)

    @th.no_grad()
    def plan(self, observation: th.Tensor, state: PlannerState, deterministic: bool = False) -> th.Tensor:
        """
        One MPC step for a batch of observations: one optimisation per row, warm-started from that row's
        shifted previous plan in ``state``, which then holds the new plans (``planner="mcts"``: one tree search per
        row). With ``replan_every > 1`` a row whose plan has actions left to execute (fewer than ``replan_every``
        executed) takes the next one instead, without optimising; ``last_planner_stats["replanned_frac"]`` is the
        fraction of rows that planned.

        :param observation: ``(batch, obs_dim)`` observations
        :param state: the warm-start memory (resized to the batch if needed)
        :param deterministic: seed the random numbers from ``planner_seed`` and the observation first (see the class
            docstring); with ``"mcts"`` also take the most visited action without root noise
        :return: the first action of each plan, ``(batch, action_dim)``, inside the action bounds (``"mcts"``: the
            actions, ``(batch,)`` integers)
        """
        start = time.perf_counter()
        obs = th.as_tensor(observation, device=self._device).float()
        obs = obs.reshape(obs.shape[0], -1)
        state.resize(obs.shape[0])
        if deterministic:
            state.reseed(obs)
        if self._search is not None:
            return self._plan_search(obs, state, deterministic, start)
        actions = []
        stats: dict[str, float] = {}
        replanned = [
            row for row in range(obs.shape[0]) if state.plans[row] is None or state.executed[row] >= self.replan_every
        ]
        for row in range(obs.shape[0]):
            previous = state.plans[row]
            if row not in replanned:  # open loop: the next action of the stored plan
                assert previous is not None
                actions.append(previous[state.executed[row]])
                state.executed[row] += 1
                continue
            optimizer = state.optimizers[row]
            init_mean = None
            if previous is not None:  # shifted by the actions executed from it (1 with MPC)
                init_mean = _shift_plan_by(previous, state.executed[row], optimizer.action_center)
            objective = trajectory_objective(
                self.dynamics_model,
                obs[row],
                n_particles=self.n_particles,
                propagation=self.propagation,
                generator=state.generators[row],
                autocast_dtype=self.autocast_dtype,
            )
            plan = optimizer.optimize(objective, init_mean)
            state.plans[row] = plan
            state.executed[row] = 1
            actions.append(plan[0])
            for key, value in optimizer.last_stats.items():
                stats[key] = stats.get(key, 0.0) + value / len(replanned)
        stats["replanned_frac"] = len(replanned) / obs.shape[0]
        stats["time_s"] = time.perf_counter() - start
        self.last_planner_stats = stats
        return th.stack(actions)

    def _plan_search(self, obs: th.Tensor, state: PlannerState, deterministic: bool, start: float) -> th.Tensor:
        """:meth:`plan` for ``planner="mcts"``: one tree search per row, seeded from the row's generator."""
        assert self._search is not None
        search = self._search
        actions = []
        stats = dict.fromkeys(MCTS_STATS, 0.0)
        rows = obs.cpu().numpy()
        for row, generator in enumerate(state.generators):
            # the search's random numbers (rollouts, ties, root noise) come from the row's generator: reseeded from the
            # observation with deterministic=True, running on otherwise
            seed = int(th.randint(0, 2**62, (1,), generator=generator, device=generator.device).item())
            search.reset(seed)
            if deterministic:
                result = search.search(rows[row], temperature=0.0, add_exploration_noise=False)
            else:
                result = search.search(rows[row])
            actions.append(result.action)
            for key in MCTS_STATS:
                stats[key] += result.stats[key] / len(rows)
        stats["time_s"] = time.perf_counter() - start
        self.last_planner_stats = stats
        return th.as_tensor(actions, dtype=th.long, device=self._device)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        state = getattr(self, "_call_state", None)  # set by predict(); forward() plans in the policy's own memory
        return self.plan(observation, state if state is not None else self._predict_state, deterministic=deterministic)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: PlannerState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, PlannerState]:
        """
        Plan the action(s) for an observation or a batch of observations.

        The warm start is the ``state``, as the hidden state of SB3's recurrent policies: pass back the state a call
        returned (``evaluate_policy`` and ``EvalCallback`` do) to start the next optimisation from the shifted plan;
        ``state=None`` plans from scratch. The state passed in is not changed, so with ``deterministic=True`` the same
        ``(observation, state)`` always gives the same action.

        :param observation: the observation(s)
        :param state: the warm-start memory returned by the previous call, or None (plan from scratch)
        :param episode_start: one flag per row: True forgets the warm-start plan of that row before planning (pass the
            previous step's ``dones``, as ``evaluate_policy`` does)
        :param deterministic: seed the planner's random numbers from ``planner_seed`` and the observation
        :return: the action(s) and the new warm-start memory
        """
        if state is None:
            # no warm start; the random numbers run on between calls (deterministic=True reseeds them per observation)
            self._predict_state.reset()
            planner_state = self._predict_state
        elif isinstance(state, PlannerState):
            planner_state = state.copy()
        else:
            raise ValueError(
                f"MPCPolicy.predict(state=...) takes None or the state returned by the previous predict() call, got "
                f"{type(state).__name__}"
            )
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if len(starts) == len(planner_state):
                planner_state.reset(np.flatnonzero(starts))
        self._call_state = planner_state
        try:
            actions, _ = super().predict(observation, None, episode_start, deterministic)
        finally:
            self._call_state = None
        return actions, (planner_state.copy() if state is None else planner_state)

    def reset_planner(self, planner_seed: int | None = None) -> None:
        """
        Restart the random stream of state-less :meth:`predict` calls (``state=None``; a passed state carries its own),
        and with ``planner_seed`` also reseed it.
        """
        if planner_seed is not None:
            self.planner_seed = int(planner_seed)
        self._predict_state = PlannerState(self, stream=1)


def check_box_action_space(action_space: spaces.Space, name: str = "PETS") -> None:
    """Raise a clear ``ValueError`` unless ``action_space`` is a bounded Box (what MPC can plan in)."""
    check_model_based_spaces(None, action_space, name, kind="continuous")
