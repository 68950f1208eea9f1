"""
Observation wrappers that bring tasks to a dynamics model: a history window for partially observable tasks, an
ordered Dict flattener for goal-conditioned tasks, and velocity masking (the standard POMDP test).

They build on Gymnasium's wrappers and add only what those lack:

- :class:`HistoryObservation` stacks the last ``k`` observations with Gymnasium's ``FrameStackObservation`` (and
  ``FlattenObservation``) and appends the last ``k - 1`` actions (:class:`ActionHistoryObservation`), which
  ``FrameStackObservation`` does not. A window of observations and actions is the simplest answer to partial
  observability ("windowing": the last ``n`` observations stand in for the state); a model of the window is then
  Markov when the hidden state is a function of the recent past (velocities from positions).
- :class:`FlattenDictObservation` is Gymnasium's ``FilterObservation`` + ``FlattenObservation`` with the keys **in
  the given order** (Gymnasium's chain sorts them) and a record of where each key lies; for gymnasium-robotics
  goal-conditioned tasks one usually wants ``["observation", "desired_goal"]``, in that order, with
  ``achieved_goal`` dropped.
- :class:`MaskVelocityObservation` removes (or zeroes) the velocity entries of classic-control tasks. RL Zoo's
  ``MaskVelocityWrapper`` only zeroes them, knows only exact env ids and lives in an optional dependency
  (``rl_zoo3``), so the core keeps its own: removal (a smaller observation, what a history model wants), indices
  for any env, and the project's own tasks. RL Zoo's ``HistoryWrapper`` (Box actions only, zero padding, and it
  overwrites the wrapped env's ``observation_space``) is likewise not a base for :class:`HistoryObservation`,
  which stacks with Gymnasium's ``FrameStackObservation`` instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import FilterObservation, FlattenObservation, FrameStackObservation

from sb3_mbrl.common import tasks

# Velocity entries of the observation, per task key (Gymnasium id without version).
VELOCITY_INDICES: dict[str, tuple[int, ...]] = {
    "Pendulum": (2,),  # cos(theta), sin(theta), theta_dot
    "CartPole": (1, 3),  # x, x_dot, theta, theta_dot
    "MountainCar": (1,),  # position, velocity
    "MountainCarContinuous": (1,),
    "Acrobot": (4, 5),  # cos/sin of both joints, then both angular velocities
    "sb3_mbrl/CartPoleContinuous": (1, 3),  # x, x_dot, theta, theta_dot
    "sb3_mbrl/CartPoleSwingUp": (2, 3),  # x, theta, x_dot, theta_dot
}


def _flat_box(space: spaces.Space, name: str) -> spaces.Box:
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{name} needs a flat Box observation space, got {space} (flatten it first)")
    return space


class ActionHistoryObservation(gym.Wrapper):
    """
    Append the last ``n_actions`` actions (oldest first) to a flat Box observation. Before enough steps, the
    missing actions are zeros (for Box) or all-zero one-hot vectors (for Discrete).

    :param env: env with a flat Box observation space and a Box or Discrete action space
    :param n_actions: number of past actions appended
    """

    def __init__(self, env: gym.Env, n_actions: int) -> None:
        super().__init__(env)
        obs_space = _flat_box(env.observation_space, "ActionHistoryObservation")
        if n_actions < 1:
            raise ValueError(f"n_actions must be >= 1, got {n_actions}")
        action_space = env.action_space
        if isinstance(action_space, spaces.Discrete):
            self._act_dim = int(action_space.n)
            act_low, act_high = np.zeros(self._act_dim), np.ones(self._act_dim)
        elif isinstance(action_space, spaces.Box):
            self._act_dim = int(np.prod(action_space.shape))
            act_low, act_high = action_space.low.reshape(-1), action_space.high.reshape(-1)
        else:
            raise ValueError(f"ActionHistoryObservation supports Box and Discrete actions, got {action_space}")
        self.n_actions = int(n_actions)
        self.obs_dim = int(obs_space.shape[0])
        dtype = np.float32
        low = np.concatenate([obs_space.low, np.tile(act_low, n_actions)]).astype(dtype)
        high = np.concatenate([obs_space.high, np.tile(act_high, n_actions)]).astype(dtype)
        self.observation_space = spaces.Box(low, high, dtype=dtype)
        self._history = np.zeros((self.n_actions, self._act_dim), dtype=dtype)

    def _encode(self, action: Any) -> np.ndarray:
        if isinstance(self.env.action_space, spaces.Discrete):
            one_hot = np.zeros(self._act_dim, dtype=np.float32)
            one_hot[int(np.asarray(action).reshape(-1)[0]) - int(self.env.action_space.start)] = 1.0
            return one_hot
        space = cast(spaces.Box, self.env.action_space)  # Box or Discrete, checked in __init__
        return np.clip(np.asarray(action, dtype=np.float32).reshape(-1), space.low.reshape(-1), space.high.reshape(-1))

    def _obs(self, obs: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(obs, dtype=np.float32).reshape(-1), self._history.reshape(-1)])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._history[:] = 0.0
        return self._obs(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._history = np.roll(self._history, -1, axis=0)
        self._history[-1] = self._encode(action)
        return self._obs(obs), reward, terminated, truncated, info


class HistoryObservation(gym.Wrapper):
    """
    Observation window for partially observable tasks: the last ``history_length`` observations (oldest first)
    and, with ``include_actions``, the ``history_length - 1`` actions between them, as one flat Box::

        [o_{t-k+1}, ..., o_t, a_{t-k+1}, ..., a_{t-1}]

    Built from Gymnasium's ``FrameStackObservation`` + ``FlattenObservation`` (then
    :class:`ActionHistoryObservation`); this wrapper sits on top of that chain and records the layout:
    ``frame_slices`` (one slice per stacked observation), ``current_obs_slice`` (the newest, ``o_t``) and
    ``action_slice``. Without actions it is exactly ``FlattenObservation(FrameStackObservation(env, k))``.

    :param env: env with a flat Box observation space
    :param history_length: number of observations in the window (``k >= 1``)
    :param include_actions: also append the ``k - 1`` past actions (a model needs them to tell the effect of the
        controls from that of the hidden state)
    :param padding_type: ``FrameStackObservation``'s padding before ``k`` steps (``"reset"``: repeat the first
        observation, ``"zero"``)
    """

    def __init__(
        self, env: gym.Env, history_length: int = 3, include_actions: bool = True, padding_type: str = "reset"
    ) -> None:
        obs_space = _flat_box(env.observation_space, "HistoryObservation")
        if history_length < 1:
            raise ValueError(f"history_length must be >= 1, got {history_length}")
        inner: gym.Env = FlattenObservation(FrameStackObservation(env, history_length, padding_type=padding_type))
        if include_actions and history_length > 1:
            inner = ActionHistoryObservation(inner, history_length - 1)
        super().__init__(inner)
        self.history_length = int(history_length)
        self.include_actions = bool(include_actions) and history_length > 1
        dim = int(obs_space.shape[0])
        self.frame_slices = [slice(i * dim, (i + 1) * dim) for i in range(history_length)]
        self.current_obs_slice = self.frame_slices[-1]
        end = history_length * dim
        window_space = cast(spaces.Box, self.observation_space)  # flat Box (FlattenObservation)
        self.action_slice = slice(end, int(window_space.shape[0])) if self.include_actions else slice(end, end)
        # the window's dtype follows the frame stack's; make it float32 so the spaces agree with the observations
        if window_space.dtype != np.float32:
            self.observation_space = spaces.Box(window_space.low.astype(np.float32),
                                                window_space.high.astype(np.float32), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        return np.asarray(obs, dtype=np.float32), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return np.asarray(obs, dtype=np.float32), reward, terminated, truncated, info


def history_layout(env: Any) -> tuple[int, bool] | None:
    """
    ``(history_length, include_actions)`` of the :class:`HistoryObservation` window an env's observations are, or
    None: no such wrapper, or another wrapper changed the observations after it (their size is not the window's).

    :param env: a Gymnasium env or an SB3 ``VecEnv`` (its first sub-env is read)
    """
    try:
        if hasattr(env, "get_attr") and hasattr(env, "num_envs"):  # a VecEnv
            length, actions, window = (env.get_attr(name, indices=[0])[0]
                                       for name in ("history_length", "include_actions", "action_slice"))
        else:
            length, actions, window = (env.get_wrapper_attr(name)
                                       for name in ("history_length", "include_actions", "action_slice"))
    except AttributeError:
        return None
    space = getattr(env, "observation_space", None)
    if not isinstance(space, spaces.Box) or space.shape != (int(window.stop),) or int(length) < 2:
        return None
    return int(length), bool(actions)


class FlattenDictObservation(FlattenObservation):
    """
    Concatenate chosen keys of a Dict observation into one flat Box, in the given order (other keys dropped).

    This is Gymnasium's ``FlattenObservation(FilterObservation(env, keys))`` with two additions: the keys keep the
    **given order** (Gymnasium's chain sorts them, so ``["observation", "desired_goal"]`` would come out goal
    first), and ``key_slices[key]`` records where each key lies in the flat vector, e.g. to write a reward
    function of a goal-conditioned task. Typical use with gymnasium-robotics::

        env = FlattenDictObservation(gym.make("FetchReach-v4"), keys=("observation", "desired_goal"))

    SB3's ``check_env`` rejects any flattened goal env (it looks for ``compute_reward`` on the *unwrapped* env and
    then demands Dict observations); the flat env itself works with SB3 agents and the dynamics model.

    :param env: env with a Dict observation space
    :param keys: keys to keep, in order (each sub-space is flattened with ``gymnasium.spaces.flatten``)
    :param dtype: dtype of the flat observation
    """

    def __init__(
        self, env: gym.Env, keys: Sequence[str] = ("observation", "desired_goal"), dtype: Any = np.float32
    ) -> None:
        space = env.observation_space
        if not isinstance(space, spaces.Dict):
            raise ValueError(f"FlattenDictObservation needs a Dict observation space, got {space}")
        keys = list(keys)
        missing = [k for k in keys if k not in space.spaces]
        if not keys or missing:
            raise ValueError(f"keys {missing or keys} not in the observation keys {list(space.spaces)}")
        if len(set(keys)) != len(keys):
            raise ValueError(f"keys must be distinct, got {keys}")
        self.keys = keys
        self.key_slices: dict[str, slice] = {}
        start = 0
        for key in keys:
            flat = spaces.flatten_space(space[key])
            if not isinstance(flat, spaces.Box):
                raise ValueError(f"key {key!r} has a space that does not flatten to a Box: {space[key]}")
            size = int(flat.shape[0])
            self.key_slices[key] = slice(start, start + size)
            start += size
        filtered = FilterObservation(env, keys)
        # a Dict built from a sequence of pairs keeps their order, and spaces.flatten follows the space's order
        filtered.observation_space = spaces.Dict([(key, space[key]) for key in keys])
        super().__init__(filtered)
        flat_space = cast(spaces.Box, self.observation_space)
        self.observation_space = spaces.Box(flat_space.low.astype(dtype), flat_space.high.astype(dtype), dtype=dtype)

    def observation(self, observation: Any) -> np.ndarray:
        return np.asarray(super().observation(observation), dtype=self.observation_space.dtype)


class MaskVelocityObservation(gym.ObservationWrapper):
    """
    Hide the velocity entries of the observation, turning a classic-control task into a POMDP.

    :param env: env with a flat Box observation space
    :param indices: entries to hide; default: the known velocity entries of the task (``VELOCITY_INDICES``, keyed
        by the Gymnasium id without version)
    :param mode: ``"remove"``: drop the entries (smaller observation); ``"zero"``: keep the shape, set them to 0 (as
        RL Zoo's ``MaskVelocityWrapper``)
    """

    def __init__(self, env: gym.Env, indices: Sequence[int] | None = None, mode: str = "remove") -> None:
        super().__init__(env)
        space = _flat_box(env.observation_space, "MaskVelocityObservation")
        if indices is None:
            key = tasks.task_key(env)
            if key not in VELOCITY_INDICES:
                raise ValueError(
                    f"No known velocity entries for task {key!r} (known: {sorted(VELOCITY_INDICES)}): pass indices=[...]"
                )
            indices = VELOCITY_INDICES[key]
        if mode not in ("remove", "zero"):
            raise ValueError(f"mode must be 'remove' or 'zero', got {mode!r}")
        dim = int(space.shape[0])
        indices = sorted({int(i) % dim for i in indices})
        if not indices:
            raise ValueError("indices must not be empty")
        self.mode = mode
        self.masked_indices = indices
        self.kept_indices = [i for i in range(dim) if i not in indices]
        if mode == "remove":
            if not self.kept_indices:
                raise ValueError("Masking every entry leaves nothing to observe")
            self.observation_space = spaces.Box(space.low[self.kept_indices], space.high[self.kept_indices],
                                                dtype=space.dtype)
        else:
            low, high = space.low.copy(), space.high.copy()
            low[indices] = np.minimum(low[indices], 0)
            high[indices] = np.maximum(high[indices], 0)
            self.observation_space = spaces.Box(low, high, dtype=space.dtype)
            self._mask = np.ones(dim, dtype=space.dtype)
            self._mask[indices] = 0

    def observation(self, observation: np.ndarray) -> np.ndarray:
        if self.mode == "remove":
            return observation[self.kept_indices]
        return observation * self._mask


__all__ = [
    "VELOCITY_INDICES",
    "ActionHistoryObservation",
    "FlattenDictObservation",
    "HistoryObservation",
    "MaskVelocityObservation",
]
