"""
Monte Carlo tree search as a Stable-Baselines3 policy: each ``predict`` runs one search from the current observation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_mbrl.common.planning import MCTS, EnvSimulator, SearchModel, SearchResult, check_discrete_action_space

# keys of mcts_kwargs that the policy sets itself
MCTS_RESERVED: dict[str, str] = {
    "model": "pass model=... or call set_env(env)",
    "action_space": "the policy takes it from the env",
    "seed": "use the seed argument",
}


class _NoModel:
    """Stands for the missing model of a policy built without one: searching raises the fix."""

    def _fail(self, *args: Any) -> Any:
        raise ValueError(
            "MCTSPolicy has no model to search: pass model=EnvSimulator(env) (or a learned DynamicsModelSimulator) to "
            "the constructor, or call policy.set_env(env) / policy.set_model(model) first"
        )

    root = step = observation = _fail


class MCTSPolicy(BasePolicy):
    """
    Monte Carlo tree search (UCT: http://ggp.stanford.edu/readings/uct.pdf; PUCT as in AlphaZero and MuZero:
    https://arxiv.org/abs/1911.08265) as a SB3 policy: ``predict`` runs :class:`~sb3_mbrl.common.planning.MCTS`
    from each observation through the policy's model and returns the chosen action. The policy has no parameters.

    The model is anything with the :class:`~sb3_mbrl.common.planning.SearchModel` interface: a known simulator,
    ``EnvSimulator(env)``, or a learned dynamics model, ``DynamicsModelSimulator(model, env_id)``. A known simulator
    reads the state its env is in at each ``predict``, so it must be bound to the env that is being stepped: bind it
    with ``set_env(env)`` (or ``model=EnvSimulator(env)``) and ``evaluate_policy(policy, env)`` with the same ``env``
    works (SB3 wraps it in a ``DummyVecEnv`` that keeps the object). For a ``DummyVecEnv`` of several envs,
    ``set_env`` binds one simulator per env and row ``i`` of a batch of observations is searched in env ``i``.

    ``deterministic=True`` takes the most visited action (temperature 0, ties broken by the seeded generator) and adds
    no Dirichlet noise; ``deterministic=False`` uses the search's ``temperature`` and noise settings. The searches'
    random numbers run on from ``seed`` (:meth:`reset_planner` restarts them): two policies with the same seed and
    model give the same actions. After each call, :attr:`last_search_stats` holds the statistics of the search (mean
    over the rows) and, if a logger is set (:meth:`set_logger`), they are recorded under ``mcts/``.

    ``save``/``load`` keep the settings, not the model (a simulator holds its env): bind it again after loading.

    :param observation_space: the env's observation space
    :param action_space: the env's action space (Discrete)
    :param model: the search model (:class:`~sb3_mbrl.common.planning.SearchModel`), a sequence of them (one per env of
        a batch), or None to bind it later with :meth:`set_env` or :meth:`set_model`
    :param mcts_kwargs: settings of :class:`~sb3_mbrl.common.planning.MCTS` under its own names (``n_simulations``,
        ``selection``, ``c_uct``, ``c_puct``, ``gamma``, ``rollout_depth``, ``n_rollouts``, ``max_depth``, ``value_fn``,
        ``prior_fn``, ``normalize_values``, ``dirichlet_alpha``, ``exploration_fraction``, ``temperature``,
        ``reuse_tree``: keep the subtree of the action taken for the next search, which a known deterministic
        simulator makes exact; :meth:`reset_planner` drops it)
    :param seed: seed of the searches' random numbers (one generator per row of a batch)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        model: SearchModel | Sequence[SearchModel] | None = None,
        mcts_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
    ):
        super().__init__(observation_space, action_space)
        check_discrete_action_space(action_space, "MCTSPolicy")
        mcts_kwargs = dict(mcts_kwargs or {})
        for key, fix in MCTS_RESERVED.items():
            if key in mcts_kwargs:
                raise ValueError(f"mcts_kwargs must not set {key!r}: {fix}")
        try:  # fail at construction on bad settings, not at the first action
            MCTS(_NoModel(), action_space, **mcts_kwargs)
        except TypeError as err:
            raise ValueError(f"Invalid mcts_kwargs: {err}") from err
        self.mcts_kwargs = mcts_kwargs
        self.seed = int(seed)
        self.planners: list[MCTS] = []
        self.last_search_stats: dict[str, float] = {}
        self.last_results: list[SearchResult] = []
        self._logger: Logger | None = None
        self.set_model(model)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(mcts_kwargs=self.mcts_kwargs, seed=self.seed)  # not the model: a simulator holds its env
        return data

    # ------------------------------------------------------------------ binding

    def set_model(self, model: SearchModel | Sequence[SearchModel] | None) -> None:
        """
        Search through ``model`` (one for every row of a batch) or a sequence of models (one per row); restarts the
        random numbers from ``seed``.
        """
        models: list[Any] = [_NoModel()] if model is None else list(model) if isinstance(model, (list, tuple)) else [model]
        if not models:
            raise ValueError("set_model needs a model or a non-empty sequence of models")
        self.models = models
        self.reset_planner()

    def set_env(self, env: gym.Env | VecEnv, **simulator_kwargs: Any) -> None:
        """
        Search with the env's own dynamics: bind an :class:`~sb3_mbrl.common.planning.EnvSimulator` to ``env`` (to each
        env of a ``DummyVecEnv``).

        :param env: the env that is being stepped (a Gymnasium env or a ``DummyVecEnv``, possibly wrapped)
        :param simulator_kwargs: keyword arguments of :class:`~sb3_mbrl.common.planning.EnvSimulator`
        """
        if isinstance(env, VecEnv):
            venv = env
            while isinstance(venv, VecEnvWrapper):
                venv = venv.venv
            if not isinstance(venv, DummyVecEnv):
                raise ValueError(
                    f"MCTSPolicy.set_env needs the envs in this process to read their states: got {type(venv).__name__}, "
                    "use a DummyVecEnv (make_vec_env(..., vec_env_cls=DummyVecEnv))"
                )
            self.set_model([EnvSimulator(sub_env, **simulator_kwargs) for sub_env in venv.envs])
        else:
            self.set_model(EnvSimulator(env, **simulator_kwargs))

    def set_logger(self, logger: Logger | None) -> None:
        """Record the search statistics of each ``predict`` into ``logger`` (``record_mean`` under ``mcts/``)."""
        self._logger = logger

    def reset_planner(self, seed: int | None = None) -> None:
        """Restart the searches' random numbers from the policy's seed (with ``seed``: reseed it first)."""
        if seed is not None:
            self.seed = int(seed)
        self.planners = [
            MCTS(model, self.action_space, **self.mcts_kwargs, seed=np.random.default_rng([self.seed, row]))
            for row, model in enumerate(self.models)
        ]

    # ------------------------------------------------------------------ acting

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        rows = observation.cpu().numpy()
        if len(self.planners) > 1 and len(rows) != len(self.planners):
            raise ValueError(f"MCTSPolicy got {len(rows)} observations for {len(self.planners)} bound models (one per env)")
        if len(self.planners) == 1 and len(rows) > 1 and isinstance(self.models[0], EnvSimulator):
            raise ValueError(
                f"MCTSPolicy got {len(rows)} observations but its simulator is bound to one env: bind the vectorized env "
                "with policy.set_env(vec_env) (one simulator per env)"
            )
        results = []
        for row, obs in enumerate(rows):
            planner = self.planners[row if len(self.planners) > 1 else 0]
            if deterministic:
                results.append(planner.search(obs, temperature=0.0, add_exploration_noise=False))
            else:
                results.append(planner.search(obs))
        self.last_results = results
        self.last_search_stats = {key: float(np.mean([r.stats[key] for r in results])) for key in results[0].stats}
        if self._logger is not None:
            for key, value in self.last_search_stats.items():
                self._logger.record_mean(f"mcts/{key}", value)
        return th.as_tensor([r.action for r in results], dtype=th.long, device=self.device)

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)
