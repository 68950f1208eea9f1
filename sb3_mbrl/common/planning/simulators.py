"""
Models for tree search (:class:`~sb3_mbrl.common.planning.mcts.SearchModel`): a known simulator that snapshots and
restores a Gymnasium env's state, and a learned dynamics model with the task's known reward and termination.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np
import torch as th

from sb3_mbrl.common import tasks
from sb3_mbrl.common.models.dynamics import EnsembleDynamicsModel, ModelPredictionError
from sb3_mbrl.common.models.ensemble import EnsembleLinear, EnsembleMLP
from sb3_mbrl.common.planning.trajectory import DynamicsModelProtocol
from sb3_mbrl.common.tasks import RewardFn, TerminationFn, check_fn_output

#: ``observe(env) -> observation``: the observation an env would return in its current state.
ObserveFn = Callable[[Any], Any]


def _float32_state(env: Any) -> np.ndarray:
    return np.array(env.state, dtype=np.float32)


def _acrobot_observation(env: Any) -> np.ndarray:
    return env._get_ob()


def _maze_observation(env: Any) -> int:
    return env.to_state(env._position)


class EnvStateSpec(NamedTuple):
    """
    Where an env class keeps its state: the attributes that :class:`EnvSimulator` copies and restores, and how to
    compute the observation from them (None: unknown).
    """

    attributes: tuple[str, ...]
    observe: ObserveFn | None = None


# Keyed by "module.QualName", so that no env module is imported here; subclasses match through their MRO.
# CartPole: ``state`` (float64 array) and ``steps_beyond_terminated`` (None until the pole falls, then an int);
# Acrobot: ``state`` (float64 array of the angles and velocities; the observation holds their cos/sin);
# MountainCar: ``state`` (an array after reset, a tuple of numpy floats after a step); mazes: the cell and the step
# counter of the changing mazes.
ENV_STATE_SPECS: dict[str, EnvStateSpec] = {
    "gymnasium.envs.classic_control.cartpole.CartPoleEnv": EnvStateSpec(
        ("state", "steps_beyond_terminated"), _float32_state
    ),
    "gymnasium.envs.classic_control.acrobot.AcrobotEnv": EnvStateSpec(("state",), _acrobot_observation),
    "gymnasium.envs.classic_control.mountain_car.MountainCarEnv": EnvStateSpec(("state",), _float32_state),
    "sb3_mbrl.common.envs.mazes.GridMaze": EnvStateSpec(("_position", "total_steps"), _maze_observation),
}


def _class_key(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_env_state(env_class: type | str, attributes: Sequence[str], observe: ObserveFn | None = None) -> None:
    """
    Tell :class:`EnvSimulator` where an env class keeps its state (instead of copying the whole env).

    :param env_class: the (unwrapped) env class, or its ``"module.QualName"``; subclasses inherit the entry
    :param attributes: the attributes that hold the whole state (numpy arrays are copied, other values deep-copied)
    :param observe: optional ``observe(env) -> observation`` computed from those attributes
    """
    key = env_class if isinstance(env_class, str) else _class_key(env_class)
    if isinstance(attributes, str) or len(attributes) == 0:
        raise ValueError(f"attributes must be a non-empty sequence of attribute names, got {attributes!r}")
    ENV_STATE_SPECS[key] = EnvStateSpec(tuple(attributes), observe)


def find_env_state_spec(env: gym.Env) -> EnvStateSpec | None:
    """The :class:`EnvStateSpec` registered for the class of ``env.unwrapped`` (or a base class), or None."""
    for cls in type(env.unwrapped).__mro__:
        spec = ENV_STATE_SPECS.get(_class_key(cls))
        if spec is not None:
            return spec
    return None


def _copy_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.copy()
    if value is None or isinstance(value, (bool, int, float, str, np.generic)):
        return value
    if isinstance(value, tuple) and all(v is None or isinstance(v, (bool, int, float, str, np.generic)) for v in value):
        return value
    return copy.deepcopy(value)


class EnvSnapshot:
    """
    A state of :class:`EnvSimulator`: the copied env state (attribute values, or a whole copy of the env) and the
    observation of that state.
    """

    __slots__ = ("data", "observation")

    def __init__(self, data: Any, observation: Any) -> None:
        self.data = data
        self.observation = observation


class EnvSimulator:
    """
    A known simulator for tree search: the env's own dynamics, from snapshots of its state.

    The search runs on ``env.unwrapped`` (wrappers are bypassed: no time limit, no observation or reward wrapper)
    and never steps ``env`` itself. Two ways to snapshot a state:

    * attributes: when the env class is in :data:`ENV_STATE_SPECS` (CartPole, Acrobot, MountainCar, the sb3-mbrl
      mazes; add others with :func:`register_env_state` or ``state_attributes``), a snapshot copies those attributes
      and a step restores them into a private copy of the env (made once) and steps it;
    * a whole copy: otherwise, a snapshot is ``copy.deepcopy(env.unwrapped)`` and each step copies it again (general,
      slower); the copy carries the env's random generator, so a stochastic env is replayed alike from one snapshot.

    :meth:`root` reads the state the bound env is in *now*, so the simulator must be bound to the env being stepped:
    ``evaluate_policy(policy, env)`` works when ``policy`` searches through ``EnvSimulator(env)`` (or
    ``policy.set_env(env)``) with the same ``env`` object (SB3 wraps a Gymnasium env into a ``DummyVecEnv`` that keeps
    it). With attributes and an ``observe`` function, :meth:`root` also checks that the observation it is given is the
    env's, and raises otherwise. An env step that is truncated ends the search branch as a termination would.

    :param env: the env to simulate (the search reads its state, never steps it)
    :param state_attributes: the attributes that hold the env's whole state, overriding :data:`ENV_STATE_SPECS`
    :param observe: ``observe(env) -> observation`` for ``state_attributes`` (with the registered attributes, the
        registered function is used)
    :param check_observation: check in :meth:`root` that the observation matches the env's state (when ``observe``
        is known)
    """

    def __init__(
        self,
        env: gym.Env,
        state_attributes: Sequence[str] | None = None,
        observe: ObserveFn | None = None,
        check_observation: bool = True,
    ) -> None:
        if not isinstance(env, gym.Env):
            raise TypeError(f"EnvSimulator needs a gymnasium.Env, got {type(env).__name__}")
        self.env = env
        spec = EnvStateSpec(tuple(state_attributes), observe) if state_attributes is not None else find_env_state_spec(env)
        self.spec = spec
        self.check_observation = check_observation
        self._work_env: gym.Env | None = None
        if spec is not None:
            missing = [name for name in spec.attributes if not hasattr(env.unwrapped, name)]
            if missing:
                raise ValueError(
                    f"{type(env.unwrapped).__name__} has no attribute(s) {missing} to snapshot its state: pass the "
                    "attributes that hold its state as state_attributes=[...] (and call env.reset() first)"
                )
            self._work_env = self._copy_env(env.unwrapped)
        else:
            self._copy_env(env.unwrapped)  # fail now, with the fix, if the env cannot be copied

    @property
    def mode(self) -> str:
        """``"attributes"`` (snapshots of the state's attributes) or ``"deepcopy"`` (copies of the whole env)."""
        return "attributes" if self.spec is not None else "deepcopy"

    def _copy_env(self, env: gym.Env) -> gym.Env:
        try:
            env_copy = copy.deepcopy(env)
        except Exception as err:  # deepcopy raises TypeError, PicklingError, RuntimeError... for foreign objects
            raise ValueError(
                f"EnvSimulator cannot snapshot the state of {type(env).__name__}: copy.deepcopy of the env failed "
                f"({type(err).__name__}: {err}); register the attributes that hold its state with "
                "sb3_mbrl.common.planning.register_env_state(...) or pass state_attributes=[...], or search a learned "
                "model (DynamicsModelSimulator) instead"
            ) from err
        try:
            env_copy.render_mode = None  # the search must not draw (CartPole renders in step() in "human" mode)
        except AttributeError:  # a read-only property
            pass
        return env_copy

    def _snapshot(self, env: gym.Env) -> tuple[Any, ...]:
        assert self.spec is not None
        return tuple(_copy_value(getattr(env, name)) for name in self.spec.attributes)

    def _restore(self, env: gym.Env, data: tuple[Any, ...]) -> None:
        assert self.spec is not None
        for name, value in zip(self.spec.attributes, data, strict=True):
            setattr(env, name, _copy_value(value))

    def root(self, observation: Any = None) -> EnvSnapshot:
        """
        The state the bound env is in now.

        :param observation: the env's current observation (checked against the env's state when possible; used as
            the root's observation when the env's observation cannot be computed)
        :return: a snapshot of the env's state
        """
        env = self.env.unwrapped
        if self.spec is None:
            return EnvSnapshot(self._copy_env(env), observation)
        data = self._snapshot(env)
        if self.spec.observe is None:
            return EnvSnapshot(data, observation)
        own = self.spec.observe(env)
        if self.check_observation and observation is not None:
            given, expected = np.asarray(observation).reshape(-1), np.asarray(own).reshape(-1)
            if given.shape != expected.shape or not np.allclose(given, expected, rtol=1e-5, atol=1e-6):
                raise ValueError(
                    f"The observation {given} is not the state of the env the simulator is bound to ({expected}): bind "
                    "the simulator to the env that is being stepped (EnvSimulator(env) or policy.set_env(env) with the "
                    "same env object), or pass check_observation=False if the observation is transformed by a wrapper"
                )
        return EnvSnapshot(data, own)

    def step(self, state: EnvSnapshot, action: int) -> tuple[EnvSnapshot, float, bool]:
        """
        One env step from a snapshot; the snapshot itself is not changed.

        :param state: a snapshot (from :meth:`root` or :meth:`step`)
        :param action: the action, in the env's action space
        :return: the next snapshot, the reward and whether the episode ended (terminated or truncated)
        """
        if self._work_env is None:
            env = self._copy_env(state.data)
            observation, reward, terminated, truncated, _ = env.step(action)
            return EnvSnapshot(env, observation), float(reward), bool(terminated or truncated)
        env = self._work_env
        self._restore(env, state.data)
        observation, reward, terminated, truncated, _ = env.step(action)
        return EnvSnapshot(self._snapshot(env), observation), float(reward), bool(terminated or truncated)

    def observation(self, state: EnvSnapshot) -> Any:
        """The env's observation in a snapshot's state."""
        return state.observation

    def __repr__(self) -> str:
        return f"EnvSimulator({type(self.env.unwrapped).__name__}, mode={self.mode!r})"


class _EliteMeanNetwork:
    """
    The elites' mean prediction of an :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel` over Discrete actions
    (single Gaussian or MSE head), what ``model.sample(obs, action, propagation="mean")`` returns, for the few rows of a
    tree search.

    ``model.sample`` gathers the elites' weights out of every layer at each call, a large part of a step of one row
    (a copy of about 2.5 MB for the default ensemble of 4 x 200). Here they are gathered once, with the normalised one-hot rows
    of the actions, and again when the model changes: the cache is keyed on the storage and version counter of every
    parameter and buffer the prediction reads (an optimiser step, a refit, ``load_state_dict`` or new elites all bump
    them), and :meth:`check` (at the root of every search) compares one row with ``model.sample``, which also catches
    changes the counters miss (writes through ``tensor.data``): a mismatch gathers again, and if the two still disagree
    (the model's forward pass changed), :attr:`active` turns False and the simulator calls ``model.sample`` from then on.

    :param model: the ensemble
    """

    def __init__(self, model: EnsembleDynamicsModel) -> None:
        self.model = model
        self.active = True
        self._key: tuple[tuple[int, int], ...] | None = None
        self._step: tuple[int, ...] | None = None
        self._weights: list[th.Tensor] = []
        self._biases: list[th.Tensor] = []
        self._tensors: list[th.Tensor] = []
        self._watched: list[th.Tensor] = []
        self._activation: Callable[[th.Tensor], th.Tensor] = model.net.activation
        self._target_mean = self._target_std = th.zeros(0)
        self._obs_mean = self._obs_std = self._action_rows = th.zeros(0)
        self.one_hot = th.eye(model.act_dim, device=model.device)  # row a: the model's encoding of action a
        self.find_tensors()

    @staticmethod
    def supports(model: Any, propagation: str) -> bool:
        """Whether the fast path computes exactly what ``model.sample`` would for these settings."""
        return (
            type(model) is EnsembleDynamicsModel
            and model.discrete_actions
            and propagation == "mean"  # the elites' mean: no sampling, whatever ``deterministic`` says
            and model.n_components == 1
            and model.autocast_dtype is None
            and type(model.net) is EnsembleMLP
        )

    def _layers(self) -> list[EnsembleLinear]:
        return list(cast(Iterable[EnsembleLinear], self.model.net.layers))

    def find_tensors(self) -> None:
        """
        Look up the parameters and buffers the prediction reads (again at each search's root, in case the model's
        modules or tensors were replaced rather than changed in place).
        """
        model = self.model
        tensors: list[th.Tensor] = [t for layer in self._layers() for t in (layer.weight, layer.bias)]
        tensors += [model.elite_idx, model.input_normalizer.mean, model.input_normalizer.std]
        tensors += [model.target_normalizer.mean, model.target_normalizer.std]
        self._tensors = tensors
        # watched at every step (an optimiser step or a refit bumps every weight; elites and normalisers on their own)
        self._watched = [tensors[0], *tensors[-6:]]

    def _full_key(self) -> tuple[tuple[int, int], ...]:
        return tuple((t.data_ptr(), t._version) for t in self._tensors)

    def _step_key(self) -> tuple[int, ...]:
        return tuple(t._version for t in self._watched)

    def refresh(self, obs: th.Tensor, index: th.Tensor, full: bool = False) -> bool:
        """
        Gather the elites' weights if the model's tensors changed since the last call (and :meth:`check` them).

        :param obs: ``(batch, obs_dim)`` observations
        :param index: ``(batch,)`` actions
        :param full: compare the storage and version of every tensor (at a search's root), not only the versions of
            the first layer's weights, the elites and the normalisers (at every step)
        :return: whether the weights were gathered (and checked)
        """
        if (self._full_key() == self._key) if full else (self._step_key() == self._step):
            return False
        self._gather()
        self.check(obs, index)
        return True

    def check(self, obs: th.Tensor, index: th.Tensor) -> None:
        """
        Compare the first row's prediction with ``model.sample``; on a mismatch gather again, and if they still
        disagree, turn the fast path off (with a warning).

        :param obs: ``(batch, obs_dim)`` observations
        :param index: ``(batch,)`` actions
        """
        if self._agrees(obs, index):
            return
        self._gather()
        if not self._agrees(obs, index):
            self.active = False
            warnings.warn(
                "DynamicsModelSimulator: the cached elite network disagrees with model.sample; searching with "
                "model.sample from now on (slower, same results)",
                stacklevel=4,
            )

    def _agrees(self, obs: th.Tensor, index: th.Tensor) -> bool:
        expected = self.model.sample(obs[:1], index[:1], propagation="mean", deterministic=True)
        next_obs, reward = self.predict(obs[:1], index[:1])
        if reward is None:  # the model's reward_fn (of next_obs): compared through next_obs
            reward = expected.reward
        return th.allclose(next_obs, expected.next_obs, rtol=1e-5, atol=1e-6) and th.allclose(
            reward, expected.reward, rtol=1e-5, atol=1e-6
        )

    def _gather(self) -> None:
        model = self.model
        with th.no_grad():
            elites = model.elite_idx
            self._weights = [layer.weight.index_select(0, elites) for layer in self._layers()]
            self._biases = [layer.bias.index_select(0, elites) for layer in self._layers()]
            # the normaliser applied column-wise, as model.sample does on the concatenated inputs
            mean, std, d = model.input_normalizer.mean, model.input_normalizer.std, model.input_obs_dim
            self._obs_mean, self._obs_std = mean[:d].clone(), std[:d].clone()
            if self.one_hot.device != mean.device:  # the model was moved
                self.one_hot = self.one_hot.to(mean.device)
            self._action_rows = (self.one_hot - mean[d:]) / std[d:]
        self._activation = model.net.activation
        self._target_mean, self._target_std = model.target_normalizer.mean, model.target_normalizer.std
        self._key, self._step = self._full_key(), self._step_key()

    def predict(self, obs: th.Tensor, index: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """
        The elites' mean next observation and learned reward of ``(obs, index)``.

        :param obs: ``(batch, obs_dim)`` observations
        :param index: ``(batch,)`` actions
        :return: next observations ``(batch, obs_dim)`` and learned rewards ``(batch,)`` (None: the model has a
            ``reward_fn``, which the caller applies)
        """
        model = self.model
        obs_in = model.obs_preprocess(obs) if model.obs_preprocess is not None else obs
        x = th.cat([(obs_in - self._obs_mean) / self._obs_std, self._action_rows[index]], dim=-1)
        h = x.unsqueeze(0).expand(len(self._weights[0]), -1, -1)
        last = len(self._weights) - 1
        for i, (weight, bias) in enumerate(zip(self._weights, self._biases, strict=True)):
            h = th.baddbmm(bias, h, weight)  # as EnsembleLinear, with the elites' weights gathered beforehand
            if i < last:
                h = self._activation(h)
        pred = h[..., : model.target_dim].mean(dim=0) * self._target_std + self._target_mean  # Normalizer.denormalize
        if not th.isfinite(pred).all():
            raise ModelPredictionError(
                f"The dynamics model predicted NaN/inf for {int((~th.isfinite(pred)).any(dim=-1).sum())} of "
                f"{pred.shape[0]} rows. Its last fit probably diverged: check the training data for extreme values, "
                "lower the model learning rate, or refit."
            )
        next_obs = model.next_obs_of(obs, self.one_hot[index], pred[:, : model.delta_dim])
        return next_obs, (pred[:, model.delta_dim] if model.reward_fn is None else None)


class DynamicsModelSimulator:
    """
    A learned dynamics model for tree search: a state is an observation tensor of shape ``(1, obs_dim)`` and a step
    is one prediction of the model (what ``model.sample`` returns; e.g.
    :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`), with the task's known reward and termination functions
    where :mod:`sb3_mbrl.common.tasks` has them (else the model's predictions).

    Functions receive ``(obs, action, next_obs)`` with the action as the model encodes it (``model.encode_action``:
    one-hot rows for an :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel` over Discrete actions, as in
    :class:`~sb3_mbrl.common.envs.ModelEnv` and the functions of PETS and DynaDQN; a model without ``encode_action``:
    the action as a ``(batch, 1)`` float). With ``propagation="mean"`` (the default) the model is deterministic, so a
    tree node stands for one predicted state; note that a step of one row with ``"fixed"`` or ``"random"`` always uses
    the first elite.

    Speed: for an ``EnsembleDynamicsModel`` with ``propagation="mean"`` (single Gaussian or MSE head, no autocast), a
    step reuses the elites' weights gathered once per model version instead of at every ``model.sample`` call (the same
    numbers in about half the time of a one-row step on a CPU; docs/algorithms/mcts.md). :meth:`rollout` steps a batch
    of rollouts at once, which :class:`~sb3_mbrl.common.planning.MCTS` uses with ``n_rollouts > 1``.

    :param model: the dynamics model (``model.sample(obs, action, propagation, deterministic, generator)``)
    :param env: the env or env id whose known functions to look up (None: use only the arguments and the model)
    :param reward_fn: known reward ``f(obs, action, next_obs) -> (batch,)``; None: the task's registered one, else the
        model's predicted reward
    :param termination_fn: known termination ``f(obs, action, next_obs) -> (batch,)`` bool; None: the task's
        registered one, else the model's prediction
    :param propagation: ``"mean"`` (the elites' mean), ``"random"`` or ``"fixed"``, passed to ``model.sample``
    :param deterministic: passed to ``model.sample`` (True: the predicted means, no aleatoric sampling)
    :param generator: torch generator for the model's sampling (stochastic settings only)
    """

    def __init__(
        self,
        model: DynamicsModelProtocol,
        env: gym.Env | str | None = None,
        reward_fn: RewardFn | None = None,
        termination_fn: TerminationFn | None = None,
        propagation: str = "mean",
        deterministic: bool = True,
        generator: th.Generator | None = None,
    ) -> None:
        self.model = model
        self.reward_fn = reward_fn if reward_fn is not None else tasks.get_reward_fn(env)
        self.termination_fn = termination_fn if termination_fn is not None else tasks.get_termination_fn(env)
        self.propagation = propagation
        self.deterministic = deterministic
        self.generator = generator
        self.device = th.device(getattr(model, "device", "cpu"))
        self._elites = (
            _EliteMeanNetwork(cast(EnsembleDynamicsModel, model))
            if _EliteMeanNetwork.supports(model, propagation)
            else None
        )

        self._indices: dict[int, th.Tensor] = {}  # action -> (1,) index tensor, for single steps

    def root(self, observation: Any) -> th.Tensor:
        """The observation as a ``(1, obs_dim)`` float tensor on the model's device."""
        state = th.as_tensor(np.asarray(observation, dtype=np.float32), device=self.device).reshape(1, -1)
        elites = self._elites
        if elites is not None and elites.active:
            # once per search: the model's current tensors, and the cache checked against model.sample on this state
            elites.find_tensors()
            with th.inference_mode():
                index = th.zeros(1, dtype=th.long, device=self.device)
                if not elites.refresh(state, index, full=True) and elites.active:
                    elites.check(state, index)
        return state

    def _encode_action(self, index: th.Tensor) -> th.Tensor:
        if self._elites is not None:
            return self._elites.one_hot[index]
        encode = getattr(self.model, "encode_action", None)
        return encode(index) if callable(encode) else index[:, None].float()

    def predict(self, obs: th.Tensor, index: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        One imagined step of a batch of rows.

        :param obs: ``(batch, obs_dim)`` observations
        :param index: ``(batch,)`` actions, in the env's action space
        :return: next observations ``(batch, obs_dim)``, rewards ``(batch,)`` and terminations ``(batch,)`` (bool)
        """
        batch = (obs.shape[0],)
        elites = self._elites
        if elites is not None and elites.active:
            elites.refresh(obs, index)
        env_action = self._encode_action(index)
        if elites is not None and elites.active:
            # the fast path: the elites' mean, then the reward and termination as model.sample decides them
            next_obs, learned_reward = elites.predict(obs, index)
            model = cast(EnsembleDynamicsModel, self.model)
            reward_fn = self.reward_fn if self.reward_fn is not None else model.reward_fn
            if reward_fn is not None:
                reward = check_fn_output(reward_fn(obs, env_action, next_obs), batch, "reward_fn", "reward")
            else:
                assert learned_reward is not None
                reward = learned_reward
            if self.termination_fn is not None:
                terminated = check_fn_output(
                    self.termination_fn(obs, env_action, next_obs), batch, "termination_fn", "termination"
                )
            else:
                terminated = self._model_termination(obs, env_action, next_obs)
            return next_obs, reward, terminated
        sample = self.model.sample(
            obs, index, propagation=self.propagation, deterministic=self.deterministic, generator=self.generator
        )
        next_obs = sample.next_obs
        if self.reward_fn is not None:
            reward = check_fn_output(self.reward_fn(obs, env_action, next_obs), batch, "reward_fn", "reward")
        else:
            reward = sample.reward.reshape(batch)
        if self.termination_fn is not None:
            terminated = check_fn_output(
                self.termination_fn(obs, env_action, next_obs), batch, "termination_fn", "termination"
            )
        else:
            terminated = sample.terminated.reshape(batch)
        return next_obs, reward, terminated

    def _model_termination(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """The termination of the model (its ``termination_fn``, else its learned head, else none), as ``sample``."""
        model = cast(EnsembleDynamicsModel, self.model)
        batch = (obs.shape[0],)
        if model.termination_fn is not None:
            return check_fn_output(model.termination_fn(obs, action, next_obs), batch, "termination_fn", "termination")
        if model.learn_termination:
            x_norm = model.input_normalizer.normalize(model.make_inputs(obs, action))
            return model.termination_logits(x_norm, next_obs, model.elite_idx).mean(dim=0) > 0.0
        return th.zeros(batch, dtype=th.bool, device=obs.device)

    @th.inference_mode()
    def step(self, state: th.Tensor, action: int) -> tuple[th.Tensor, float, bool]:
        """
        One imagined step.

        :param state: a ``(1, obs_dim)`` observation tensor
        :param action: the action, in the env's action space
        :return: the predicted next observation ``(1, obs_dim)``, reward and termination
        """
        index = self._indices.get(int(action))
        if index is None:
            index = self._indices.setdefault(int(action), th.tensor([int(action)], device=self.device))
        next_obs, reward, terminated = self.predict(state, index)
        return next_obs, float(reward[0]), bool(terminated[0])

    @th.inference_mode()
    def rollout(self, state: th.Tensor, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Several rollouts from one state, stepped together (one batched prediction per step).

        A row that terminates stays where it was: its later rewards are 0 and its later flags True.

        :param state: a ``(1, obs_dim)`` observation tensor
        :param actions: ``(n, depth)`` actions in the env's action space, one row per rollout
        :return: rewards ``(n, depth)``, terminations ``(n, depth)`` (bool) and the last observations ``(n, obs_dim)``
        """
        n, depth = actions.shape
        obs = state.reshape(1, -1).expand(n, -1)
        columns = th.as_tensor(np.asarray(actions, dtype=np.int64).T.copy(), device=self.device)  # (depth, n)
        rewards = np.zeros((n, depth), dtype=np.float32)
        terminated = np.ones((n, depth), dtype=bool)
        alive = th.ones(n, dtype=th.bool, device=self.device)
        steps: list[tuple[th.Tensor, th.Tensor]] = []
        for t in range(depth):
            next_obs, reward, done = self.predict(obs, columns[t])
            alive = alive & ~done
            steps.append((reward, alive))
            if not alive.any():
                break
            obs = th.where(alive[:, None], next_obs, obs)  # a terminated row stays where it was
        if steps:
            reward_t, alive_t = (th.stack(column, dim=1).cpu().numpy() for column in zip(*steps, strict=True))
            ran = reward_t.shape[1]
            # a row collects the reward of its terminating step and nothing afterwards
            was_alive = np.concatenate([np.ones((n, 1), dtype=bool), alive_t[:, :-1]], axis=1)
            rewards[:, :ran] = np.where(was_alive, reward_t, 0.0)
            terminated[:, :ran] = ~alive_t
        return rewards, terminated, obs.cpu().numpy()

    def observation(self, state: th.Tensor) -> np.ndarray:
        """The observation of a state, as a numpy array of shape ``(obs_dim,)``."""
        return state[0].cpu().numpy()

    def __repr__(self) -> str:
        return f"DynamicsModelSimulator({type(self.model).__name__}, propagation={self.propagation!r})"
