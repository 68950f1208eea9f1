"""
Models for tree search (:class:`~sb3_mbrl.common.planning.mcts.SearchModel`): a known simulator that snapshots and
restores a Gymnasium env's state, and a learned dynamics model with the task's known reward and termination.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th

from sb3_mbrl.common import tasks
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


class DynamicsModelSimulator:
    """
    A learned dynamics model for tree search: a state is an observation tensor of shape ``(1, obs_dim)`` and a step
    is one ``model.sample`` call (e.g. :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`), with the task's known
    reward and termination functions where :mod:`sb3_mbrl.common.tasks` has them (else the model's predictions).

    Functions receive ``(obs, action, next_obs)`` with the action as a ``(1, 1)`` float tensor in the env's units, as
    in :class:`~sb3_mbrl.common.envs.ModelEnv`. With ``propagation="mean"`` (the default) and ``deterministic=True``
    the model is deterministic, so a tree node stands for one predicted state.

    :param model: the dynamics model (``model.sample(obs, action, propagation, deterministic, generator)``)
    :param env: the env or env id whose known functions to look up (None: use only the arguments and the model)
    :param reward_fn: known reward ``f(obs, action, next_obs) -> (1,)``; None: the task's registered one, else the
        model's predicted reward
    :param termination_fn: known termination ``f(obs, action, next_obs) -> (1,)`` bool; None: the task's registered
        one, else the model's prediction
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

    def root(self, observation: Any) -> th.Tensor:
        """The observation as a ``(1, obs_dim)`` float tensor on the model's device."""
        return th.as_tensor(np.asarray(observation, dtype=np.float32), device=self.device).reshape(1, -1)

    @th.no_grad()
    def step(self, state: th.Tensor, action: int) -> tuple[th.Tensor, float, bool]:
        """
        One imagined step.

        :param state: a ``(1, obs_dim)`` observation tensor
        :param action: the action, in the env's action space
        :return: the predicted next observation ``(1, obs_dim)``, reward and termination
        """
        index = th.tensor([int(action)], device=self.device)
        env_action = index[:, None].float()
        sample = self.model.sample(
            state, index, propagation=self.propagation, deterministic=self.deterministic, generator=self.generator
        )
        next_obs = sample.next_obs
        if self.reward_fn is not None:
            reward = check_fn_output(self.reward_fn(state, env_action, next_obs), (1,), "reward_fn", "reward")
        else:
            reward = sample.reward.reshape(1)
        if self.termination_fn is not None:
            terminated = check_fn_output(
                self.termination_fn(state, env_action, next_obs), (1,), "termination_fn", "termination"
            )
        else:
            terminated = sample.terminated.reshape(1)
        return next_obs, float(reward[0]), bool(terminated[0])

    def observation(self, state: th.Tensor) -> np.ndarray:
        """The observation of a state, as a numpy array of shape ``(obs_dim,)``."""
        return state[0].cpu().numpy()

    def __repr__(self) -> str:
        return f"DynamicsModelSimulator({type(self.model).__name__}, propagation={self.propagation!r})"
