"""
Helpers shared by the model-based algorithms: task lookup on VecEnvs, termination resolution, the checks of
supported spaces (at construction) and of finite training data (at collection), and the rollout/time log rows.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import VecEnv

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_mbrl.common import tasks


def vec_env_task_key(env: VecEnv | None) -> str | None:
    """
    Registry key (Gymnasium id without version) of the first sub-env of a VecEnv, or None. When a wrapper (of the
    sub-env or of the VecEnv) changed the observations' shape, e.g. a history window or masked velocities, the key
    ends in :data:`sb3_mbrl.common.tasks.RESHAPED`: the task's known functions read the env's own layout, and only
    the layout-independent ones (``no_termination``) are used.
    """
    if env is None:
        return None
    try:
        spec = env.get_attr("spec", indices=[0])[0]
    except (AttributeError, IndexError):
        return None
    if spec is None:
        return None
    try:
        inner = env.get_attr("unwrapped", indices=[0])[0].observation_space
    except Exception:  # a sub-env that cannot be sent from its process: its layout is taken as the task's
        inner = None
    key = tasks.task_key(spec.id)
    if key is not None and tasks.spaces_reshaped(env.observation_space, inner):
        return key + tasks.RESHAPED
    return key


class BufferActionAdapter:
    """
    Call a task function ``fn(obs, action, next_obs)`` written for env-space actions with buffer-space actions.

    SB3's off-policy algorithms store Box actions rescaled to [-1, 1] (the dynamics model is trained on those),
    while known reward and termination functions expect the env's actions; this maps them back.

    :param fn: the task function
    :param action_space: the env's action space (Box actions are unscaled, others passed through)
    """

    def __init__(self, fn: Any, action_space: spaces.Space) -> None:
        self.fn = fn
        self.scale = isinstance(action_space, spaces.Box) and bool(np.all(np.isfinite(action_space.low)))
        if self.scale:
            box = cast(spaces.Box, action_space)
            self.low = th.as_tensor(box.low, dtype=th.float32)
            self.high = th.as_tensor(box.high, dtype=th.float32)

    def __call__(self, obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        if self.scale:
            low, high = self.low.to(action.device), self.high.to(action.device)
            action = low + 0.5 * (action + 1.0) * (high - low)
        return self.fn(obs, action, next_obs)


def resolve_callable(value: Any, name: str) -> Any:
    """
    A reward or termination function given as a callable, an import path ``"package.module:function"`` (as in
    rl-zoo YAML files, where a Python object cannot be written), or None.

    :param value: the function, its import path, or None
    :param name: the argument's name (for error messages)
    :return: the function, or None
    """
    if value is None or callable(value):
        return value
    if isinstance(value, str):
        module_name, sep, attr = value.partition(":")
        if not sep or not module_name or not attr:
            raise ValueError(
                f"{name} must be a function or an import path 'package.module:function', got {value!r}"
            )
        import importlib

        try:
            obj: Any = importlib.import_module(module_name)
        except ImportError as err:
            raise ValueError(f"{name}={value!r}: cannot import module {module_name!r} ({err})") from err
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise ValueError(f"{name}={value!r}: module {module_name!r} has no attribute {attr!r}")
            obj = getattr(obj, part)
        if not callable(obj):
            raise ValueError(f"{name}={value!r} is a {type(obj).__name__}, not a function")
        return obj
    raise ValueError(f"{name} must be a function or an import path 'package.module:function', got {type(value).__name__}")


def resolve_termination(
    env: VecEnv | None, task_key: str | None, termination_fn: Any, learn_termination: bool | None
) -> tuple[Any, bool, str]:
    """
    Decide where imagined terminations come from: a user ``termination_fn``, else the known registry for the
    env's task, else a learned termination head.

    :param env: the training env (for its task id)
    :param task_key: task key saved earlier (used when ``env`` is None, e.g. at load time)
    :param termination_fn: the user's termination function or None
    :param learn_termination: force the learned head on/off (None: on iff no function is available); True with
        no user ``termination_fn`` uses the learned head even where the task's function is known
    :return: ``(function or None, learn_termination, human-readable source)``
    """
    key = vec_env_task_key(env) or task_key
    if termination_fn is not None:
        fn, source = termination_fn, "the user termination_fn"
    elif learn_termination:
        fn, source = None, ""
    else:
        fn = tasks.get_termination_fn(key)
        source = f"the known termination function of {key}" if fn is not None else ""
    if learn_termination is None:
        learn_termination = fn is None
    if fn is None:
        source = "the learned termination head" if learn_termination else "none (imagined rollouts never terminate)"
    return fn, learn_termination, source


SPACE_KINDS = ("model", "continuous", "discrete", "tabular")


def _check_observation_space(space: spaces.Space, algo_name: str) -> None:
    """A flat Box: the dynamics model predicts one state vector."""
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return
    prefix = f"{algo_name} needs a flat Box observation space (the dynamics model predicts one state vector), got {space}"
    if isinstance(space, spaces.Dict):
        fix = (
            "wrap the env with sb3_mbrl.common.envs.wrappers.FlattenDictObservation (or "
            "gymnasium.wrappers.FlattenObservation) to concatenate the Dict entries into one vector"
        )
    elif isinstance(space, spaces.Tuple):
        fix = "wrap the env with gymnasium.wrappers.FlattenObservation to concatenate the Tuple entries into one vector"
    elif isinstance(space, spaces.Discrete):
        fix = (
            "use sb3_mbrl.DynaQ for tabular (Discrete) observations, or one-hot them with "
            "gymnasium.wrappers.FlattenObservation"
        )
    elif isinstance(space, spaces.Box) and (space.dtype == np.uint8 or len(space.shape) == 3):
        fix = (
            "image observations are not supported (model-based learning from pixels, i.e. a pixel or latent dynamics "
            "model, is not implemented): use the env's state observations, or a wrapper that extracts a flat feature "
            "vector from the images"
        )
    elif isinstance(space, spaces.Box):
        fix = "wrap the env with gymnasium.wrappers.FlattenObservation"
    else:
        fix = "wrap the env with an observation wrapper that returns a flat Box (gymnasium.wrappers.FlattenObservation)"
    raise ValueError(f"{prefix}: {fix}.")


def _check_action_space(space: spaces.Space, algo_name: str, kind: str) -> None:
    if kind == "discrete":
        if not isinstance(space, spaces.Discrete):
            raise ValueError(
                f"{algo_name} supports only Discrete action spaces (DQN acts by argmax over Q-values), got {space}: "
                "use sb3_mbrl.MBPO (or sb3_mbrl.PETS) for Box actions."
            )
        return
    if kind == "model":
        if not isinstance(space, (spaces.Box, spaces.Discrete)):
            raise ValueError(
                f"{algo_name} supports Box and Discrete action spaces, got {space}: "
                "wrap the env to expose a Box or Discrete action space."
            )
        return
    # continuous: MBPO (SAC squashes into the bounds) and PETS (the planners sample inside them)
    if not isinstance(space, spaces.Box):
        raise ValueError(
            f"{algo_name} needs a Box action space (continuous actions), got {space}: "
            "for Discrete actions use sb3_mbrl.DynaDQN (Dyna-style DQN on the same dynamics model)."
        )
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise ValueError(
            f"{algo_name} needs a bounded Box action space (actions are squashed or sampled inside the bounds), got "
            f"{space} with infinite bounds: wrap the env in a gymnasium.ActionWrapper whose action_space declares the "
            "finite range to act in (e.g. one mapping [-1, 1] to that range, as gymnasium.wrappers.RescaleAction does "
            "for finite bounds); note that gymnasium.wrappers.ClipAction declares an unbounded space, so it cannot be "
            "the outermost wrapper."
        )


def check_n_steps(value: Any, name: str = "n_steps") -> int:
    """``value`` as an int if it is an integer >= 1 (a number of steps of an n-step return), else a clear error."""
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def check_model_based_spaces(
    observation_space: spaces.Space | None,
    action_space: spaces.Space | None,
    algo_name: str,
    kind: str = "model",
) -> None:
    """
    Raise one clear ``ValueError`` naming the fix when a space is not supported; called at construction by every
    algorithm (and by :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`).

    :param observation_space: the env's observation space (None: not checked)
    :param action_space: the env's action space (None: not checked)
    :param algo_name: the name used in the message (``"MBPO"``, ``"The dynamics model"``, ...)
    :param kind: ``"model"`` (flat Box observations, Box or Discrete actions: the dynamics model),
        ``"continuous"`` (flat Box observations, bounded Box actions: MBPO, PETS),
        ``"discrete"`` (flat Box observations, Discrete actions: DynaDQN) or
        ``"tabular"`` (Discrete observations and actions starting at 0: DynaQ)
    """
    if kind not in SPACE_KINDS:
        raise ValueError(f"kind must be one of {SPACE_KINDS}, got {kind!r}")
    if kind == "tabular":
        for name, space in (("observation", observation_space), ("action", action_space)):
            if space is None:
                continue
            if not isinstance(space, spaces.Discrete):
                raise ValueError(
                    f"{algo_name} is tabular and needs Discrete observation and action spaces, but the {name} space is "
                    f"{space}. For continuous or image observations use a method with function approximation "
                    "(a Dyna-style deep method such as DynaDQN, or SB3's DQN), or discretise the observations into "
                    "a cell index with an observation wrapper."
                )
            if int(space.start) != 0:
                raise ValueError(
                    f"{algo_name} needs Discrete spaces starting at 0, but the {name} space is {space}: "
                    "shift it with a wrapper"
                )
        return
    if observation_space is not None:
        _check_observation_space(observation_space, algo_name)
    if action_space is not None:
        _check_action_space(action_space, algo_name, kind)


def check_finite_transition(algo_name: str, step: int, **arrays: Any) -> None:
    """
    Raise a ``ValueError`` when collected data (observations, rewards) holds NaN or inf, before it is stored and
    reaches any update (agent or model).

    :param algo_name: the name used in the message
    :param step: the env step (``num_timesteps``), for the message
    :param arrays: the named arrays to check (``obs=..., reward=...``), per env along the first axis; None skipped
    """
    for name, value in arrays.items():
        if value is None or isinstance(value, dict):
            continue
        array = np.asarray(value)
        if not np.issubdtype(array.dtype, np.floating) or np.isfinite(array).all():
            continue
        envs = _bad_rows(array)
        raise ValueError(
            f"{algo_name}: the env returned a NaN/inf {name} at step {step} (env index {envs}); refusing to store it "
            "and train on it. Fix the env or a wrapper producing it (stable_baselines3.common.vec_env.VecCheckNan "
            "finds the step that produces it)."
        )


def _bad_rows(array: np.ndarray) -> Sequence[int]:
    if array.ndim == 0:
        return [0]
    return np.flatnonzero(~np.isfinite(array.reshape(array.shape[0], -1)).all(axis=1)).tolist()


_FUSED_ADAM_SUPPORT: dict[str, bool] = {}


def fused_adam_supported(device: th.device | str) -> bool:
    """Whether ``torch.optim.Adam(..., fused=True)`` works on this device type (checked once per type)."""
    device_type = th.device(device).type
    if device_type not in _FUSED_ADAM_SUPPORT:
        try:
            param = th.zeros(1, device=device, requires_grad=True)
            param.grad = th.zeros_like(param)
            th.optim.Adam([param], fused=True).step()
            _FUSED_ADAM_SUPPORT[device_type] = True
        except (RuntimeError, TypeError, ValueError):
            _FUSED_ADAM_SUPPORT[device_type] = False
    return _FUSED_ADAM_SUPPORT[device_type]


def with_fused_adam(policy_kwargs: dict[str, Any] | None, device: th.device | str) -> dict[str, Any]:
    """
    ``policy_kwargs`` with ``optimizer_kwargs={"fused": True}`` added when the policy uses SB3's default Adam, the
    device supports the fused kernel and the user chose no Adam implementation (``fused``/``foreach``) themselves.

    The fused kernel takes the same optimisation steps as the default one, in one kernel for all parameters:
    measured 15-20 % less CPU time per SAC update (256x256 nets, batch 256, one thread), which matters for
    model-based agents that run 10-20 updates per env step.

    :param policy_kwargs: the algorithm's ``policy_kwargs`` (not modified)
    :param device: the policy's device
    :return: a new dict
    """
    kwargs = dict(policy_kwargs or {})
    if kwargs.get("optimizer_class", th.optim.Adam) is not th.optim.Adam:
        return kwargs
    optimizer_kwargs = dict(kwargs.get("optimizer_kwargs") or {})
    if "fused" in optimizer_kwargs or "foreach" in optimizer_kwargs or not fused_adam_supported(device):
        return kwargs
    optimizer_kwargs["fused"] = True
    kwargs["optimizer_kwargs"] = optimizer_kwargs
    return kwargs


def dump_rollout_logs(model: BaseAlgorithm, extra: Mapping[str, Any] | None = None) -> None:
    """
    Record the rows SB3's off-policy algorithms log after each episode (``time/episodes``,
    ``rollout/ep_rew_mean``, ``rollout/ep_len_mean``, ``time/fps``, ``time/time_elapsed``,
    ``time/total_timesteps``) plus the algorithm's own ``extra`` rows, and dump them at ``model.num_timesteps``.

    :param model: the algorithm whose logger, episode buffer and counters are used
    :param extra: further ``key: value`` rows (e.g. ``{"rollout/temperature": 0.5}``), recorded as given
    """
    time_elapsed = max((time.time_ns() - model.start_time) / 1e9, sys.float_info.epsilon)
    fps = int((model.num_timesteps - model._num_timesteps_at_start) / time_elapsed)
    model.logger.record("time/episodes", model._episode_num, exclude="tensorboard")
    if model.ep_info_buffer is not None and len(model.ep_info_buffer) > 0:
        model.logger.record("rollout/ep_rew_mean", safe_mean([ep_info["r"] for ep_info in model.ep_info_buffer]))
        model.logger.record("rollout/ep_len_mean", safe_mean([ep_info["l"] for ep_info in model.ep_info_buffer]))
    for key, value in (extra or {}).items():
        model.logger.record(key, value)
    model.logger.record("time/fps", fps)
    model.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
    model.logger.record("time/total_timesteps", model.num_timesteps, exclude="tensorboard")
    model.logger.dump(step=model.num_timesteps)
