"""
Known reward and termination functions of Gymnasium tasks, in torch.

This module is the ground floor of ``sb3_mbrl.common``: the dynamics model, the planners and the
learned-model environments look functions up here, so it imports nothing else from the package.

Every function takes batched tensors ``(obs, action, next_obs)`` of shapes ``(..., obs_dim)``,
``(..., act_dim)``, ``(..., obs_dim)`` and returns a tensor of shape ``(...)``: a float reward or a
boolean termination flag.

Tasks are keyed by the Gymnasium id without its version (``"Hopper-v5"`` -> ``"Hopper"``), so that a
function written for one version serves the others whose observation layout is the same.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch as th

RewardFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]
ObsPreprocessFn = Callable[[th.Tensor], th.Tensor]

_TERMINATION_FNS: dict[str, TerminationFn] = {}
_REWARD_FNS: dict[str, RewardFn] = {}
_OBS_PREPROCESS_FNS: dict[str, ObsPreprocessFn] = {}


def task_key(env_or_id: gym.Env | str | None) -> str | None:
    """
    Registry key of an env or env id: the Gymnasium id without namespace version suffix.

    :param env_or_id: a Gymnasium env (its ``spec.id`` is used, through wrappers), an env id, or None
    :return: e.g. ``"Hopper"`` for ``"Hopper-v5"``; None when the env has no spec
    """
    if env_or_id is None:
        return None
    if isinstance(env_or_id, str):
        env_id = env_or_id
    else:
        spec = getattr(env_or_id, "spec", None)
        if spec is None:
            unwrapped = getattr(env_or_id, "unwrapped", None)
            spec = getattr(unwrapped, "spec", None)
        if spec is None:
            return None
        env_id = spec.id
    return re.sub(r"-v\d+$", "", env_id)


def observation_is_reshaped(env: gym.Env) -> bool:
    """
    Whether a wrapper changed the shape of the env's observations (a history window, masked velocities, a flattened
    Dict): the task's known functions, written for the env's own layout, do not apply to them.
    """
    unwrapped = getattr(env, "unwrapped", env)
    return spaces_reshaped(getattr(env, "observation_space", None), getattr(unwrapped, "observation_space", None))


def spaces_reshaped(outer: gym.Space | None, inner: gym.Space | None) -> bool:
    """Whether the observation space ``outer`` (of a wrapped env) is not shaped as ``inner`` (of the env itself);
    False when either is unknown."""
    if outer is None or inner is None:
        return False
    return outer.shape != inner.shape or type(outer) is not type(inner)


# appended to the task key of an env whose observations a wrapper reshaped: only the task's layout-independent
# functions (``no_termination``) still apply to them
RESHAPED = " (reshaped observations)"


def _layout_key(env_or_id: gym.Env | str | None) -> tuple[str | None, bool]:
    """``(task key, reshaped)``: the key without :data:`RESHAPED`, and whether the observations were reshaped."""
    if isinstance(env_or_id, gym.Env) and observation_is_reshaped(env_or_id):
        return task_key(env_or_id), True
    key = task_key(env_or_id)
    if key is not None and key.endswith(RESHAPED):
        return key[: -len(RESHAPED)], True
    return key, False


def _registry_key(key: str, fn: object, what: str) -> str:
    """A registry key from a task key or a full env id (``"MyEnv-v0"`` and ``"MyEnv"`` are the same task)."""
    if not isinstance(key, str) or not key:
        raise TypeError(f"register_{what}: the key must be an env id or task key string, got {key!r}")
    if not callable(fn):
        raise TypeError(f"register_{what}({key!r}, fn): fn must be a function, got {type(fn).__name__}")
    return task_key(key)  # type: ignore[return-value]


def register_termination_fn(key: str, fn: TerminationFn) -> None:
    """Register (or replace) the known termination function of a task (an env id, with or without its version)."""
    _TERMINATION_FNS[_registry_key(key, fn, "termination_fn")] = fn


def register_reward_fn(key: str, fn: RewardFn) -> None:
    """Register (or replace) the known reward function of a task (an env id, with or without its version)."""
    _REWARD_FNS[_registry_key(key, fn, "reward_fn")] = fn


def register_obs_preprocess(key: str, fn: ObsPreprocessFn) -> None:
    """Register (or replace) the known model-input preprocessing of a task (an env id, with or without its version)."""
    _OBS_PREPROCESS_FNS[_registry_key(key, fn, "obs_preprocess")] = fn


def get_obs_preprocess(env_or_id: gym.Env | str | None) -> ObsPreprocessFn | None:
    """
    The known model-input preprocessing of a task (PETS's ``obs_preproc``), or None (the raw observation is used).

    Registered for tasks whose observation holds an unwrapped angle that the model reads better as sine and cosine.
    """
    key, reshaped = _layout_key(env_or_id)
    return _OBS_PREPROCESS_FNS.get(key) if key is not None and not reshaped else None


def get_termination_fn(env_or_id: gym.Env | str | None) -> TerminationFn | None:
    """The known termination function of a task, or None if the task is unknown. For an env whose observations a
    wrapper reshaped (:func:`observation_is_reshaped`; a key ending in :data:`RESHAPED`), only a function that reads
    no entry of the observation (``no_termination``, attribute ``layout_independent``) is returned."""
    key, reshaped = _layout_key(env_or_id)
    fn = _TERMINATION_FNS.get(key) if key is not None else None
    return fn if fn is not None and (not reshaped or getattr(fn, "layout_independent", False)) else None


def get_reward_fn(env_or_id: gym.Env | str | None) -> RewardFn | None:
    """The known reward function of a task, or None if the task is unknown (or, for an env whose observations a
    wrapper reshaped, :func:`observation_is_reshaped`, or a key ending in :data:`RESHAPED`)."""
    key, reshaped = _layout_key(env_or_id)
    return _REWARD_FNS.get(key) if key is not None and not reshaped else None


def known_termination_tasks() -> list[str]:
    """Keys of the tasks with a registered termination function."""
    return sorted(_TERMINATION_FNS)


def known_reward_tasks() -> list[str]:
    """Keys of the tasks with a registered reward function."""
    return sorted(_REWARD_FNS)


def check_fn_output(
    out: th.Tensor, batch_shape: tuple[int, ...], name: str, kind: str = "reward"
) -> th.Tensor:
    """
    Validate the output of a user reward or termination function.

    :param out: what the function returned
    :param batch_shape: the expected shape (the batch shape of its inputs)
    :param name: the function's name, for the error message
    :param kind: ``"reward"`` (float) or ``"termination"`` (bool)
    :return: the output, as float (reward) or bool (termination), flattened to ``batch_shape``
    """
    if not isinstance(out, th.Tensor):
        raise TypeError(
            f"{name} must return a torch.Tensor of shape {tuple(batch_shape)}, got {type(out).__name__}. "
            "It receives torch tensors (obs, action, next_obs) and must stay in torch."
        )
    if out.shape == (*batch_shape, 1):
        out = out.squeeze(-1)
    if tuple(out.shape) != tuple(batch_shape):
        raise ValueError(
            f"{name} returned shape {tuple(out.shape)}, expected {tuple(batch_shape)} "
            f"(one {'value' if kind == 'reward' else 'flag'} per row of obs)."
        )
    if kind == "reward":
        if not th.is_floating_point(out):
            raise TypeError(f"{name} must return a floating-point tensor, got {out.dtype}.")
        if not th.isfinite(out).all():
            raise FloatingPointError(f"{name} returned NaN or inf rewards; check the reward function.")
        return out
    if th.is_floating_point(out) and not th.isfinite(out).all():
        raise FloatingPointError(f"{name} returned NaN or inf termination flags; return a bool tensor.")
    if out.dtype != th.bool:
        if th.is_floating_point(out) or out.dtype in (th.int8, th.int16, th.int32, th.int64, th.uint8):
            flags = (out == 0) | (out == 1)
            if not flags.all():
                # a float that is not a 0/1 flag is no termination: a reward function passed by mistake, or a
                # threshold left out; casting it (any nonzero -> terminated) would end every imagined rollout
                example = float(out[~flags].flatten()[0])
                raise TypeError(
                    f"{name} returned {out.dtype} values other than 0 and 1 (e.g. {example:.4g}): a termination function "
                    "returns a bool tensor, one flag per row, e.g. `next_obs[..., 0].abs() > 1.0`."
                )
            out = out != 0
        else:
            raise TypeError(f"{name} must return a bool tensor, got {out.dtype}.")
    return out


def _uniform_in_box(space: gym.spaces.Box, batch_shape: tuple[int, ...], generator: np.random.Generator) -> np.ndarray:
    """Uniform samples of shape ``(*batch_shape, *space.shape)`` within the Box, its infinite bounds taken as -1 / 1."""
    low = np.nan_to_num(space.low.astype(np.float64), neginf=-1.0)
    high = np.nan_to_num(space.high.astype(np.float64), posinf=1.0)
    return generator.uniform(np.minimum(low, high), np.maximum(low, high), size=(*batch_shape, *space.shape))


def probe_task_fn(fn: Callable | None, observation_space: gym.Space, action_space: gym.Space, name: str, kind: str) -> None:
    """
    Call a user reward or termination function once, at construction, on a small batch drawn from the spaces, and
    validate its output as :func:`check_fn_output` does during learning: a wrong return type, shape or dtype is
    refused before any env step instead of at the first imagined rollout.

    :param fn: the function ``fn(obs, action, next_obs)`` (env-space actions), or None (nothing to probe)
    :param observation_space: the env's observation space (a flat Box)
    :param action_space: the env's action space
    :param name: the argument's name, for the error message (``"termination_fn"``)
    :param kind: ``"reward"`` or ``"termination"``
    """
    if fn is None or not isinstance(observation_space, gym.spaces.Box):
        return
    batch = 8
    generator = np.random.default_rng(0)
    obs = th.as_tensor(_uniform_in_box(observation_space, (2, batch), generator), dtype=th.float32)
    if isinstance(action_space, gym.spaces.Box):
        action = th.as_tensor(_uniform_in_box(action_space, (batch,), generator), dtype=th.float32)
    elif isinstance(action_space, gym.spaces.Discrete):  # one-hot, as the dynamics model passes them
        action = th.nn.functional.one_hot(th.as_tensor(generator.integers(action_space.n, size=batch)),
                                          int(action_space.n)).float()
    else:
        return
    out = fn(obs[0], action, obs[1])
    check_fn_output(out, (batch,), name, kind)


# ---------------------------------------------------------------------------------------------------
# Termination functions (Gymnasium MuJoCo v4/v5 defaults: healthy ranges of the env's constructor)
# ---------------------------------------------------------------------------------------------------


def no_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Tasks that never terminate (HalfCheetah, Swimmer, Reacher, Pendulum, ...)."""
    return th.zeros(next_obs.shape[:-1], dtype=th.bool, device=next_obs.device)


no_termination.layout_independent = True  # type: ignore[attr-defined]  # it reads no entry: any wrapper's layout


def hopper_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Hopper-v4/v5 (exclude_current_positions_from_observation=True): obs[0] is z, obs[1] the angle."""
    z, angle = next_obs[..., 0], next_obs[..., 1]
    state = next_obs[..., 1:]
    healthy_state = (state.abs() < 100.0).all(dim=-1)
    healthy = healthy_state & (z > 0.7) & (angle.abs() < 0.2)
    return ~healthy


def walker2d_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Walker2d-v4/v5: healthy while 0.8 < z < 2.0 and |angle| < 1."""
    z, angle = next_obs[..., 0], next_obs[..., 1]
    healthy = (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)
    return ~healthy


def ant_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Ant-v4/v5: healthy while the state is finite and 0.2 <= z <= 1.0 (obs[0] is the torso z)."""
    z = next_obs[..., 0]
    healthy = th.isfinite(next_obs).all(dim=-1) & (z >= 0.2) & (z <= 1.0)
    return ~healthy


def humanoid_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Humanoid-v4/v5: healthy while 1.0 < z < 2.0 (obs[0] is the torso z)."""
    z = next_obs[..., 0]
    return ~((z > 1.0) & (z < 2.0))


def inverted_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """InvertedPendulum-v4/v5: terminates when the state is not finite or |pole angle| > 0.2."""
    return ~(th.isfinite(next_obs).all(dim=-1) & (next_obs[..., 1].abs() <= 0.2))


def inverted_double_pendulum_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    InvertedDoublePendulum-v5: terminates when the tip height y <= 1.

    The tip height is 0.6 * (cos(q1) + cos(q1 + q2)) (two poles of length 0.6 on a cart at height 0); obs[3:5]
    are cos(q1), cos(q2) and obs[1:3] sin(q1), sin(q2).
    """
    sin1, sin2 = next_obs[..., 1], next_obs[..., 2]
    cos1, cos2 = next_obs[..., 3], next_obs[..., 4]
    cos12 = cos1 * cos2 - sin1 * sin2
    y = 0.6 * (cos1 + cos12)
    return y <= 1.0


def mountain_car_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """MountainCarContinuous-v0: terminates at the goal (position >= 0.45, velocity >= 0)."""
    return (next_obs[..., 0] >= 0.45) & (next_obs[..., 1] >= 0.0)


# ---------------------------------------------------------------------------------------------------
# Reward functions (computable from observations)
# ---------------------------------------------------------------------------------------------------


def pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Pendulum-v1: -(theta^2 + 0.1 thdot^2 + 0.001 u^2) on the state *before* the step."""
    cos_th, sin_th, thdot = obs[..., 0], obs[..., 1], obs[..., 2]
    theta = th.atan2(sin_th, cos_th)
    u = action[..., 0].clamp(-2.0, 2.0)
    return -(theta**2 + 0.1 * thdot**2 + 0.001 * u**2)


def mountain_car_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """MountainCarContinuous-v0: 100 at the goal minus 0.1 * u^2."""
    goal = mountain_car_termination(obs, action, next_obs).to(next_obs.dtype)
    return 100.0 * goal - 0.1 * action[..., 0] ** 2


def inverted_pendulum_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """InvertedPendulum-v5: 1 while the pole stays up, 0 on the terminating step."""
    return (~inverted_pendulum_termination(obs, action, next_obs)).to(next_obs.dtype)


def reacher_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    Reacher-v5: -||fingertip - target|| - 0.1 ||u||^2.

    Gymnasium computes the distance before simulating the step, i.e. from ``obs`` whose last three entries
    are fingertip - target.
    """
    dist = obs[..., -3:].norm(dim=-1)
    return -dist - 0.1 * (action**2).sum(dim=-1)


def half_cheetah_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    HalfCheetah-v5: forward velocity - 0.1 ||u||^2.

    Gymnasium uses the mean x velocity over the step ((x_after - x_before) / dt); the observation holds the
    instantaneous x velocity (qvel[0] = obs[8]), so this is an approximation evaluated at the step's end.
    """
    return next_obs[..., 8] - 0.1 * (action**2).sum(dim=-1)


CARTPOLE_X_THRESHOLD = 2.4
CARTPOLE_THETA_THRESHOLD = 12 * 2 * math.pi / 360


def cartpole_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """CartPole-v1 (obs: x, x_dot, theta, theta_dot): |x| > 2.4 or |theta| > 12 degrees."""
    x, theta = next_obs[..., 0], next_obs[..., 2]
    return (
        (x < -CARTPOLE_X_THRESHOLD)
        | (x > CARTPOLE_X_THRESHOLD)
        | (theta < -CARTPOLE_THETA_THRESHOLD)
        | (theta > CARTPOLE_THETA_THRESHOLD)
    )


def acrobot_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    Acrobot-v1 (obs: cos t1, sin t1, cos t2, sin t2, dt1, dt2): the tip above the bar,
    ``-cos(t1) - cos(t1 + t2) > 1``.
    """
    cos1, sin1, cos2, sin2 = next_obs[..., 0], next_obs[..., 1], next_obs[..., 2], next_obs[..., 3]
    return -cos1 - (cos1 * cos2 - sin1 * sin2) > 1.0


def mountain_car_discrete_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """MountainCar-v0: terminates at the goal (position >= 0.5, velocity >= 0)."""
    return (next_obs[..., 0] >= 0.5) & (next_obs[..., 1] >= 0.0)


for _key in ("HalfCheetah", "Swimmer", "Reacher", "Pendulum", "Pusher"):
    register_termination_fn(_key, no_termination)
register_termination_fn("Hopper", hopper_termination)
register_termination_fn("Walker2d", walker2d_termination)
register_termination_fn("Ant", ant_termination)
register_termination_fn("Humanoid", humanoid_termination)
register_termination_fn("InvertedPendulum", inverted_pendulum_termination)
register_termination_fn("InvertedDoublePendulum", inverted_double_pendulum_termination)
register_termination_fn("MountainCarContinuous", mountain_car_termination)
register_termination_fn("CartPole", cartpole_termination)
register_termination_fn("Acrobot", acrobot_termination)
register_termination_fn("MountainCar", mountain_car_discrete_termination)

register_reward_fn("Pendulum", pendulum_reward)
register_reward_fn("MountainCarContinuous", mountain_car_reward)
register_reward_fn("InvertedPendulum", inverted_pendulum_reward)
register_reward_fn("Reacher", reacher_reward)
register_reward_fn("HalfCheetah", half_cheetah_reward)

__all__ = [
    "RESHAPED",
    "RewardFn",
    "TerminationFn",
    "check_fn_output",
    "get_obs_preprocess",
    "get_reward_fn",
    "get_termination_fn",
    "known_reward_tasks",
    "known_termination_tasks",
    "observation_is_reshaped",
    "spaces_reshaped",
    "register_obs_preprocess",
    "register_reward_fn",
    "register_termination_fn",
    "task_key",
    "no_termination",
]


# ---------------------------------------------------------------------------------------------------
# sb3-mbrl's own continuous cart-pole tasks (sb3_mbrl.common.envs.cartpole), keyed by their namespaced ids
# ---------------------------------------------------------------------------------------------------

CARTPOLE_SWINGUP_POLE_LENGTH = 0.6
CARTPOLE_SWINGUP_ACTION_COST = 0.01


def cartpole_continuous_termination(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """sb3_mbrl/CartPoleContinuous-v0: Gymnasium CartPole's termination (same observation layout)."""
    return cartpole_termination(obs, action, next_obs)


def cartpole_continuous_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    sb3_mbrl/CartPoleContinuous-v0: 1 per step, the terminating step included (as the env, and mbrl-lib's env).

    A rollout stops collecting it after the termination (the planner's and the model env's masking), so the
    return counts the steps survived. mbrl-lib's own ``reward_fns.cartpole`` gives 0 on the terminating step
    instead, which differs from its env by that one step.
    """
    return th.ones(next_obs.shape[:-1], dtype=next_obs.dtype, device=next_obs.device)


def cartpole_swingup_reward(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    sb3_mbrl/CartPoleSwingUp-v0 (obs: x, theta, x_dot, theta_dot; theta = 0 hanging down), the PETS cart-pole reward.

    ``exp(-||ee - (0, l)||^2 / l^2) - 0.01 ||u||^2`` on the state after the step, with the pole tip
    ``ee = (x - l sin(theta), -l cos(theta))``, ``l = 0.6`` and the action ``u`` as passed to the env.
    """
    length = CARTPOLE_SWINGUP_POLE_LENGTH
    x, theta = next_obs[..., 0], next_obs[..., 1]
    dist_sq = (x - length * th.sin(theta)) ** 2 + (length * th.cos(theta) + length) ** 2
    return th.exp(-dist_sq / length**2) - CARTPOLE_SWINGUP_ACTION_COST * (action**2).sum(dim=-1)


def cartpole_swingup_obs_preprocess(obs: th.Tensor) -> th.Tensor:
    """
    sb3_mbrl/CartPoleSwingUp-v0 model inputs, as PETS's cart-pole ``obs_preproc``: ``(sin theta, cos theta, x,
    x_dot, theta_dot)`` in place of ``(x, theta, x_dot, theta_dot)``; theta is not wrapped, and the dynamics are
    periodic in it.
    """
    theta = obs[..., 1:2]
    return th.cat([th.sin(theta), th.cos(theta), obs[..., :1], obs[..., 2:]], dim=-1)


register_termination_fn("sb3_mbrl/CartPoleContinuous", cartpole_continuous_termination)
register_reward_fn("sb3_mbrl/CartPoleContinuous", cartpole_continuous_reward)
register_termination_fn("sb3_mbrl/CartPoleSwingUp", no_termination)
register_obs_preprocess("sb3_mbrl/CartPoleSwingUp", cartpole_swingup_obs_preprocess)
register_reward_fn("sb3_mbrl/CartPoleSwingUp", cartpole_swingup_reward)
