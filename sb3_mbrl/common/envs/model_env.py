"""
A learned dynamics model as an environment: :class:`ModelVecEnv` (an SB3 ``VecEnv`` of imagined rollouts) and
:class:`ModelEnv` (a single-env ``gymnasium.Env`` view of the same model).

Any SB3 agent (PPO, SAC, ...) trains in them unchanged: "training in imagination" (World Models,
https://arxiv.org/abs/1803.10122) or, with the uncertainty penalty, MOPO's uncertainty-penalised MDP
(https://arxiv.org/abs/2005.13239).

Conventions shared by both envs:

- **Actions** are in the units of the env's ``action_space`` (the real env's), as any agent sends them. The
  model may have been trained on other units: SB3's off-policy replay buffers store Box actions rescaled to
  ``[-1, 1]`` (a model fitted by MBPO or on ``replay_buffer.real_transitions()`` expects those), while datasets
  (``.npz``, Minari, :func:`sb3_mbrl.offline.load_transitions`) hold env units. ``action_scaling=True`` maps the
  env's actions to ``[-1, 1]`` before the model call. Reward and termination functions given to the env receive
  env-unit actions (one-hot vectors for Discrete actions, as the model encodes them).
- **Uncertainty** ``u(s, a)`` is the ensemble disagreement of :meth:`EnsembleDynamicsModel.sample`: the std
  across elites of their predicted means, in normalised target units, averaged over the target dimensions
  (state difference, and reward when learned). MOPO's paper uses the largest predicted (aleatoric) std among
  members; the members' disagreement is the epistemic part and needs no probabilistic head (Lu et al. 2022,
  https://arxiv.org/abs/2110.04135, compare both). With ``penalty_coef = lambda > 0`` the reward is
  ``r - lambda * u(s, a)``.
- **Episodes** start from states drawn uniformly from ``start_states`` (an array, a replay buffer, a transitions
  dict or a sampling function) and are truncated after ``horizon`` steps, or terminate where the termination
  function (the task's known one, a user's, or the model's learned head) says so.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Union, cast

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from sb3_mbrl.common import tasks
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.common.tasks import RewardFn, TerminationFn, check_fn_output

StartStateSampler = Callable[[int, np.random.Generator], np.ndarray]
StartStates = Union[np.ndarray, ReplayBuffer, Mapping[str, np.ndarray], StartStateSampler]
TaskFn = Union[RewardFn, TerminationFn, str]


def make_start_state_sampler(start_states: StartStates, obs_dim: int) -> StartStateSampler:
    """
    Turn ``start_states`` into a function ``(n, rng) -> (n, obs_dim)`` float32 array of start states.

    :param start_states: an ``(N, obs_dim)`` array (rows drawn uniformly with replacement); an SB3 ``ReplayBuffer``
        (its stored observations, read live so a growing buffer is seen); a transitions dict with an ``"obs"``
        array (as returned by :func:`sb3_mbrl.offline.load_transitions`); or a function ``(n, rng) -> array``
    :param obs_dim: flat observation size of the model
    :return: the sampling function
    """
    if isinstance(start_states, ReplayBuffer):
        buffer = start_states

        def from_buffer(n: int, rng: np.random.Generator) -> np.ndarray:
            upper = buffer.buffer_size if buffer.full else buffer.pos
            if upper == 0:
                raise ValueError("The replay buffer given as start_states is empty")
            rows = rng.integers(0, upper, size=n)
            envs = rng.integers(0, buffer.n_envs, size=n)
            return np.asarray(buffer.observations[rows, envs], dtype=np.float32).reshape(n, obs_dim)

        return from_buffer
    if callable(start_states):
        fn = start_states

        def from_fn(n: int, rng: np.random.Generator) -> np.ndarray:
            out = np.asarray(fn(n, rng), dtype=np.float32)
            if out.shape != (n, obs_dim):
                raise ValueError(f"The start_states function returned shape {out.shape}, expected {(n, obs_dim)}")
            return out

        return from_fn
    if isinstance(start_states, Mapping):
        if "obs" not in start_states:
            raise ValueError(f"A transitions dict given as start_states needs an 'obs' key, got {sorted(start_states)}")
        start_states = start_states["obs"]
    pool = np.asarray(start_states, dtype=np.float32)
    if pool.ndim == 1 and pool.shape[0] == obs_dim:
        pool = pool[None]
    pool = pool.reshape(len(pool), -1)
    if pool.shape[1] != obs_dim or len(pool) == 0:
        raise ValueError(f"start_states must have shape (N >= 1, {obs_dim}), got {np.shape(start_states)}")
    if not np.isfinite(pool).all():
        raise ValueError("start_states contain NaN/inf")

    def from_pool(n: int, rng: np.random.Generator) -> np.ndarray:
        return pool[rng.integers(0, len(pool), size=n)].copy()

    return from_pool


def start_states_from_env(env: gym.Env, n: int, seed: int | None = None) -> np.ndarray:
    """
    ``n`` initial observations of a real env (its ``reset()`` distribution), e.g. to imagine episodes that start
    where the real ones do.

    :param env: a Gymnasium env with a flat Box observation space
    :param n: number of resets
    :param seed: seed of the first reset (the next ones continue its RNG)
    :return: ``(n, obs_dim)`` float32 array
    """
    obs = [env.reset(seed=seed)[0]]
    obs += [env.reset()[0] for _ in range(n - 1)]
    return np.asarray(obs, dtype=np.float32).reshape(n, -1)


class _ModelDynamics:
    """
    One imagined step for a batch of rows, shared by :class:`ModelVecEnv` and :class:`ModelEnv`: action clipping
    and rescaling, one batched model call, reward and termination functions, the uncertainty penalty and
    observation clipping. Arguments are documented on :class:`ModelVecEnv`.
    """

    def __init__(
        self,
        model: EnsembleDynamicsModel,
        start_states: StartStates,
        horizon: int,
        observation_space: spaces.Space | None,
        action_space: spaces.Space | None,
        action_scaling: bool,
        task: str | gym.Env | None,
        reward_fn: TaskFn,
        termination_fn: TaskFn,
        penalty_coef: float,
        propagation: str,
        deterministic: bool,
        clip_actions: bool,
        clip_observations: bool,
        record_uncertainty: bool,
    ) -> None:
        if not isinstance(model, EnsembleDynamicsModel):
            raise TypeError(f"model must be an EnsembleDynamicsModel, got {type(model).__name__}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if penalty_coef < 0:
            raise ValueError(f"penalty_coef must be >= 0 (it is subtracted: r - lambda * u), got {penalty_coef}")
        self.model = model
        self.horizon = int(horizon)
        self.observation_space = observation_space if observation_space is not None else model.observation_space
        self.action_space = action_space if action_space is not None else model.action_space
        self._check_spaces()
        self.obs_dim = model.obs_dim
        self.action_scaling = bool(action_scaling)
        self.task = task
        self.reward_fn, self.reward_source = self._resolve("reward", reward_fn, tasks.get_reward_fn)
        self.termination_fn, self.termination_source = self._resolve(
            "termination", termination_fn, tasks.get_termination_fn
        )
        self.penalty_coef = float(penalty_coef)
        self.propagation = propagation
        self.deterministic = bool(deterministic)
        self.clip_actions = bool(clip_actions)
        self.clip_observations = bool(clip_observations)
        self.record_uncertainty = bool(record_uncertainty) or self.penalty_coef > 0
        self.sample_start = make_start_state_sampler(start_states, self.obs_dim)
        device = model.device
        self._obs_low = self._obs_high = None
        if self.clip_observations and isinstance(self.observation_space, spaces.Box):
            low = np.asarray(self.observation_space.low, dtype=np.float32).reshape(-1)
            high = np.asarray(self.observation_space.high, dtype=np.float32).reshape(-1)
            if np.isfinite(low).any() or np.isfinite(high).any():
                self._obs_low = th.as_tensor(np.where(np.isfinite(low), low, -np.inf), device=device)
                self._obs_high = th.as_tensor(np.where(np.isfinite(high), high, np.inf), device=device)
        self.rng = np.random.default_rng()
        self.generator = th.Generator(device=device)
        self.generator.seed()

    def _check_spaces(self) -> None:
        obs_space, act_space, model = self.observation_space, self.action_space, self.model
        if not isinstance(obs_space, spaces.Box) or int(np.prod(obs_space.shape)) != model.obs_dim:
            raise ValueError(
                f"observation_space must be a Box with {model.obs_dim} elements (the model's), got {obs_space}"
            )
        if isinstance(act_space, spaces.Box):
            if model.discrete_actions or int(np.prod(act_space.shape)) != model.act_dim:
                raise ValueError(f"action_space {act_space} does not match the model's action space {model.action_space}")
        elif isinstance(act_space, spaces.Discrete):
            if not model.discrete_actions or int(act_space.n) != model.act_dim:
                raise ValueError(f"action_space {act_space} does not match the model's action space {model.action_space}")
        else:
            raise ValueError(f"Only Box and Discrete action spaces are supported, got {act_space}")

    def _resolve(self, kind: str, fn: TaskFn, lookup: Callable[[Any], Any]) -> tuple[Any, str]:
        if callable(fn):
            return fn, f"the user {kind}_fn"
        if fn not in ("auto", "known", "model"):
            raise ValueError(f"{kind}_fn must be a callable, 'auto', 'known' or 'model', got {fn!r}")
        if fn == "model":
            return None, "the model"
        known = lookup(self.task) if self.task is not None else None
        if known is None and fn == "known":
            raise ValueError(
                f"No known {kind} function for task {tasks.task_key(self.task)!r}: pass task=<Gymnasium id> of a "
                f"task in the registry (sb3_mbrl.common.tasks), a callable, or {kind}_fn='model'"
            )
        if known is None:
            return None, "the model"
        return known, f"the known {kind} function of {tasks.task_key(self.task)}"

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    def to_model_action(self, actions: np.ndarray, n: int) -> tuple[th.Tensor, th.Tensor]:
        """Env-unit actions (clipped if asked) and the model's input actions, as tensors on the model's device."""
        device = self.model.device
        if isinstance(self.action_space, spaces.Discrete):
            indices = th.as_tensor(np.asarray(actions).reshape(n).astype(np.int64), device=device)
            one_hot = self.model.encode_action(indices)
            return one_hot, one_hot
        act = np.asarray(actions, dtype=np.float32).reshape(n, -1)
        box = cast(spaces.Box, self.action_space)  # Box or Discrete, checked in _check_spaces
        low, high = box.low.reshape(-1), box.high.reshape(-1)
        if self.clip_actions:
            act = np.clip(act, low, high)
        env_act = th.as_tensor(act, device=device)
        if not self.action_scaling:
            return env_act, env_act
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError("action_scaling=True needs a Box action space with finite bounds")
        scaled = 2.0 * (act - low) / (high - low) - 1.0  # SB3's policy.scale_action
        return env_act, th.as_tensor(scaled.astype(np.float32), device=device)

    @th.no_grad()
    def step(self, obs: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """
        :return: ``next_obs (n, obs_dim)``, penalised reward ``(n,)``, ``terminated (n,)``, model reward ``(n,)``
            (before the penalty) and uncertainty ``(n,)`` (NaN when not computed)
        """
        n = obs.shape[0]
        device = self.model.device
        obs_t = th.as_tensor(obs, device=device)
        env_act, model_act = self.to_model_action(actions, n)
        sample = self.model.sample(
            obs_t, model_act, propagation=self.propagation, deterministic=self.deterministic,
            generator=self.generator, return_disagreement=self.record_uncertainty,
        )
        next_obs = sample.next_obs
        if self._obs_low is not None and self._obs_high is not None:  # set together
            next_obs = th.maximum(th.minimum(next_obs, self._obs_high), self._obs_low)
        if self.reward_fn is not None:
            reward = check_fn_output(self.reward_fn(obs_t, env_act, next_obs), (n,), "reward_fn", "reward")
        else:
            reward = sample.reward
        if self.termination_fn is not None:
            terminated = check_fn_output(
                self.termination_fn(obs_t, env_act, next_obs), (n,), "termination_fn", "termination"
            )
        else:
            terminated = sample.terminated
        reward = reward.float()
        if sample.disagreement is not None:
            uncertainty = sample.disagreement.float()
            penalised = reward - self.penalty_coef * uncertainty  # MOPO: r~(s, a) = r(s, a) - lambda u(s, a)
        else:
            uncertainty = th.full_like(reward, float("nan"))
            penalised = reward
        return (
            next_obs.cpu().numpy().astype(np.float32),
            penalised.cpu().numpy().astype(np.float32),
            terminated.bool().cpu().numpy(),
            reward.cpu().numpy().astype(np.float32),
            uncertainty.cpu().numpy().astype(np.float32),
        )


class ModelVecEnv(VecEnv):
    """
    Learned dynamics model as an SB3 ``VecEnv``: ``num_envs`` imagined rollouts stepped together, one batched model
    call per step. Training an agent in it is training in imagination (World Models,
    https://arxiv.org/abs/1803.10122); with ``penalty_coef > 0`` it is MOPO's uncertainty-penalised MDP
    (https://arxiv.org/abs/2005.13239), ``r~(s, a) = r(s, a) - lambda * u(s, a)``.

    Finished rows (terminated, or truncated at ``horizon``) reset automatically to a new start state, with
    ``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]`` set as SB3's ``DummyVecEnv`` does, so
    PPO's and SAC's timeout bootstrapping works. Each step's ``info`` also holds ``"model_reward"`` (the reward
    before the penalty) and ``"uncertainty"`` (``u(s, a)``; NaN unless ``penalty_coef > 0`` or
    ``record_uncertainty``). Wrap it in ``VecMonitor`` for episode statistics in the logs.

    :param model: a fitted :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`
    :param start_states: where episodes start: an ``(N, obs_dim)`` array, an SB3 ``ReplayBuffer``, a transitions
        dict with ``"obs"``, or a function ``(n, rng) -> (n, obs_dim)`` (see :func:`make_start_state_sampler`)
    :param num_envs: number of imagined rollouts stepped in parallel
    :param horizon: steps before truncation (MOPO branches rollouts of 1 to 5 steps from dataset states; long
        horizons compound model error)
    :param observation_space: the real env's observation space (default: the model's); imagined observations are
        clipped to its finite bounds when ``clip_observations``
    :param action_space: the real env's action space (default: the model's); the agent acts in its units
    :param action_scaling: True if the model was trained on Box actions rescaled to ``[-1, 1]`` (SB3's off-policy
        replay-buffer convention, e.g. a model fitted by MBPO): actions are then rescaled before the model call.
        False if it was trained on env-unit actions (datasets, :func:`sb3_mbrl.offline.fit_model_from_dataset`)
    :param task: Gymnasium id (or env) whose known reward/termination functions ``"auto"`` and ``"known"`` look up
        in :mod:`sb3_mbrl.common.tasks`
    :param reward_fn: ``"auto"``: the task's known reward function if registered, else the model's reward (its
        learned head or its own ``reward_fn``); ``"known"``: the known function (error if none); ``"model"``: the
        model's; or a callable ``(obs, action, next_obs) -> (batch,)`` taking env-unit actions
    :param termination_fn: same choices for terminations; the model's is its ``termination_fn``, else its
        learned head, else never
    :param penalty_coef: MOPO's ``lambda``, the weight of the uncertainty penalty (0: no penalty)
    :param propagation: how the model picks elites per row (``"random"``: TS1, ``"fixed"``, ``"mean"``; see
        :meth:`EnsembleDynamicsModel.sample`). ``"fixed"`` keeps a row's elite only while rows stay in place.
    :param deterministic: use the predicted means instead of sampling the Gaussian heads
    :param clip_actions: clip actions to the Box bounds, as most real envs do
    :param clip_observations: clip imagined observations to the finite bounds of ``observation_space``
    :param record_uncertainty: compute ``u(s, a)`` for ``info["uncertainty"]`` even without a penalty
    :param seed: seed of the start-state and model-sampling RNGs (``seed()`` or an agent's ``seed`` re-seeds them
        at the next ``reset()``)
    """

    def __init__(
        self,
        model: EnsembleDynamicsModel,
        start_states: StartStates,
        num_envs: int = 16,
        horizon: int = 200,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        action_scaling: bool = False,
        task: str | gym.Env | None = None,
        reward_fn: TaskFn = "auto",
        termination_fn: TaskFn = "auto",
        penalty_coef: float = 0.0,
        propagation: str = "random",
        deterministic: bool = False,
        clip_actions: bool = True,
        clip_observations: bool = True,
        record_uncertainty: bool = False,
        seed: int | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.dynamics = _ModelDynamics(
            model, start_states, horizon, observation_space, action_space, action_scaling, task, reward_fn,
            termination_fn, penalty_coef, propagation, deterministic, clip_actions, clip_observations,
            record_uncertainty,
        )
        self.render_mode = None
        super().__init__(num_envs, self.dynamics.observation_space, self.dynamics.action_space)
        self.dynamics.seed(seed)
        self._obs_shape = cast(spaces.Box, self.observation_space).shape  # a Box, checked by _ModelDynamics
        self._obs = np.zeros((num_envs, self.dynamics.obs_dim), dtype=np.float32)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None
        self._needs_reset = True

    # convenient read-only views of the shared settings
    @property
    def model(self) -> EnsembleDynamicsModel:
        return self.dynamics.model

    @property
    def horizon(self) -> int:
        return self.dynamics.horizon

    @property
    def penalty_coef(self) -> float:
        return self.dynamics.penalty_coef

    @penalty_coef.setter
    def penalty_coef(self, value: float) -> None:
        if value < 0:
            raise ValueError(f"penalty_coef must be >= 0, got {value}")
        self.dynamics.penalty_coef = float(value)
        self.dynamics.record_uncertainty = self.dynamics.record_uncertainty or value > 0

    def _out(self, obs: np.ndarray) -> np.ndarray:
        return obs.reshape(len(obs), *self._obs_shape).copy()

    def reset(self) -> VecEnvObs:
        seed = self._seeds[0]
        if seed is not None:
            self.dynamics.seed(seed)
        self._reset_seeds()
        self._reset_options()
        self._obs = self.dynamics.sample_start(self.num_envs, self.dynamics.rng)
        self._steps[:] = 0
        self._needs_reset = False
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._out(self._obs)

    def reset_to(self, states: np.ndarray) -> VecEnvObs:
        """
        Reset every row to a given state (e.g. the real env's initial observations, to compare imagined and real
        returns from the same starts). Later automatic resets draw from ``start_states`` again.

        :param states: ``(num_envs, *obs_shape)`` start observations
        :return: the observations
        """
        states = np.asarray(states, dtype=np.float32).reshape(-1, self.dynamics.obs_dim)
        if len(states) != self.num_envs:
            raise ValueError(f"reset_to needs one state per row ({self.num_envs}), got {len(states)}")
        self.reset()
        self._obs = states.copy()
        return self._out(self._obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._needs_reset:
            raise RuntimeError("ModelVecEnv: call reset() before step()")
        if self._actions is None:
            raise RuntimeError("ModelVecEnv: call step_async() before step_wait()")
        next_obs, reward, terminated, model_reward, uncertainty = self.dynamics.step(self._obs, self._actions)
        self._actions = None
        self._steps += 1
        truncated = self._steps >= self.dynamics.horizon
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [
            {"model_reward": float(model_reward[i]), "uncertainty": float(uncertainty[i])} for i in range(self.num_envs)
        ]
        obs = next_obs
        done_rows = np.flatnonzero(dones)
        if len(done_rows):
            obs = next_obs.copy()
            terminal = self._out(next_obs[done_rows])
            for j, i in enumerate(done_rows):
                infos[i]["terminal_observation"] = terminal[j]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            obs[done_rows] = self.dynamics.sample_start(len(done_rows), self.dynamics.rng)
            self._steps[done_rows] = 0
        self._obs = obs
        return self._out(obs), reward, dones, infos

    def close(self) -> None:
        pass

    def _indices(self, indices: VecEnvIndices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attributes of this env (its rows share them)."""
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of this env (shared by all rows, whatever ``indices``)."""
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of this env once per requested row."""
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        warnings.warn("ModelVecEnv cannot render imagined states")
        return [None for _ in range(self.num_envs)]


class ModelEnv(gym.Env):
    """
    Learned dynamics model as a single ``gymnasium.Env`` (passes SB3's ``check_env``): the one-row view of
    :class:`ModelVecEnv`, for code that needs a Gymnasium env (wrappers, ``make_vec_env``, ``check_env``). For
    training, prefer :class:`ModelVecEnv` (one model call for all rows).

    ``reset()`` draws a start state; ``step()`` returns ``truncated=True`` after ``horizon`` steps, and ``info``
    holds ``"model_reward"`` and ``"uncertainty"``. All parameters are those of :class:`ModelVecEnv` (without
    ``num_envs``); ``reset(seed=...)`` seeds the start-state and model-sampling RNGs.

    :param model: a fitted :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`
    :param start_states: where episodes start (see :class:`ModelVecEnv`)
    :param horizon: steps before truncation
    :param observation_space: the real env's observation space (default: the model's)
    :param action_space: the real env's action space (default: the model's)
    :param action_scaling: True if the model was trained on Box actions rescaled to ``[-1, 1]``
    :param task: Gymnasium id (or env) for the known reward/termination functions
    :param reward_fn: ``"auto"``, ``"known"``, ``"model"`` or a callable (see :class:`ModelVecEnv`)
    :param termination_fn: ``"auto"``, ``"known"``, ``"model"`` or a callable
    :param penalty_coef: MOPO's ``lambda``
    :param propagation: elite choice per step (``"random"``, ``"fixed"``, ``"mean"``)
    :param deterministic: use the predicted means instead of sampling
    :param clip_actions: clip actions to the Box bounds
    :param clip_observations: clip imagined observations to the finite bounds of ``observation_space``
    :param record_uncertainty: compute ``u(s, a)`` for ``info["uncertainty"]`` even without a penalty
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        model: EnsembleDynamicsModel,
        start_states: StartStates,
        horizon: int = 200,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        action_scaling: bool = False,
        task: str | gym.Env | None = None,
        reward_fn: TaskFn = "auto",
        termination_fn: TaskFn = "auto",
        penalty_coef: float = 0.0,
        propagation: str = "random",
        deterministic: bool = False,
        clip_actions: bool = True,
        clip_observations: bool = True,
        record_uncertainty: bool = False,
    ) -> None:
        super().__init__()
        self.dynamics = _ModelDynamics(
            model, start_states, horizon, observation_space, action_space, action_scaling, task, reward_fn,
            termination_fn, penalty_coef, propagation, deterministic, clip_actions, clip_observations,
            record_uncertainty,
        )
        self.observation_space = self.dynamics.observation_space
        self.action_space = self.dynamics.action_space
        self._obs: np.ndarray | None = None
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.dynamics.seed(seed)
        self._obs = self.dynamics.sample_start(1, self.dynamics.rng)
        self._steps = 0
        return self._obs[0].reshape(self.observation_space.shape).copy(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._obs is None:
            raise RuntimeError("ModelEnv: call reset() before step()")
        next_obs, reward, terminated, model_reward, uncertainty = self.dynamics.step(self._obs, np.asarray(action)[None])
        self._obs = next_obs
        self._steps += 1
        truncated = self._steps >= self.dynamics.horizon
        info = {"model_reward": float(model_reward[0]), "uncertainty": float(uncertainty[0])}
        return next_obs[0].reshape(self.observation_space.shape).copy(), float(reward[0]), bool(terminated[0]), truncated, info
