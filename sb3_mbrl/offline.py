"""
Offline model-based RL: fit a dynamics model on a static dataset, train any SB3 agent inside the
uncertainty-penalised model (MOPO, https://arxiv.org/abs/2005.13239), evaluate it in the real env.

The scheme here is "single-shot" (Version 0.5 of the usual taxonomy): no new data is collected, so the model is
fitted once, and model errors the policy runs into cannot be corrected by refitting. The policy will exploit
them ("reward overshooting": a return the model predicts but the real env does not give); the penalty
``r - lambda * u(s, a)`` on the ensemble's disagreement ``u`` keeps it where the model is trustworthy. Measure
the overshoot with :func:`evaluate_in_model` against the real return.

Datasets: an SB3 replay buffer saved with ``agent.save_replay_buffer(path)`` (``.pkl``), an ``.npz`` of
transitions, a dict of arrays, or a Minari dataset (:func:`load_minari_transitions`, needs ``pip install minari``).
All loaders return the same dict of flat arrays, with actions in the env's units::

    {"obs": (n, obs_dim), "actions": (n, act_dim) or (n,), "next_obs": (n, obs_dim),
     "rewards": (n,), "terminations": (n,)}

Example (Pendulum, from a SAC agent's saved replay buffer)::

    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from sb3_mbrl.common.envs import ModelVecEnv, start_states_from_env
    from sb3_mbrl.offline import evaluate_in_model, fit_model_from_dataset, load_transitions

    env = gym.make("Pendulum-v1")
    data = load_transitions("sac_pendulum_buffer.pkl")  # Box actions unscaled from SB3's [-1, 1]
    model, metrics = fit_model_from_dataset(data, env.observation_space, env.action_space)
    train_env = ModelVecEnv(model, start_states=data, num_envs=32, horizon=10, observation_space=env.observation_space,
                            action_space=env.action_space, penalty_coef=1.0)
    agent = SAC("MlpPolicy", train_env, gradient_steps=8).learn(100_000)
    eval_env = ModelVecEnv(model, start_states_from_env(env, 10, seed=0), num_envs=10, horizon=200,
                           observation_space=env.observation_space, action_space=env.action_space)
    predicted = evaluate_in_model(agent, eval_env)["mean_return"]  # what the model promises
    real, _ = evaluate_policy(agent, env, n_eval_episodes=10)      # what the real env gives
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl

from sb3_mbrl.common.buffers import flatten_replay_buffer
from sb3_mbrl.common.envs.model_env import ModelVecEnv
from sb3_mbrl.common.models import EnsembleDynamicsModel

TRANSITION_KEYS = ("obs", "actions", "next_obs", "rewards", "terminations")
# accepted spellings of the keys of an .npz or dict dataset (D4RL's and SB3's included)
_ALIASES = {
    "obs": ("obs", "observations"),
    "actions": ("actions", "action", "acts"),
    "next_obs": ("next_obs", "next_observations"),
    "rewards": ("rewards", "reward"),
}
_TERMINATION_KEYS = ("terminations", "terminals", "terminated")
_TRUNCATION_KEYS = ("truncations", "timeouts", "truncated")


def _unscale(actions: np.ndarray, action_space: spaces.Space) -> np.ndarray:
    if not isinstance(action_space, spaces.Box):
        return actions
    low, high = action_space.low.reshape(-1), action_space.high.reshape(-1)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(f"Cannot unscale actions for an unbounded Box action space {action_space}")
    return (low + 0.5 * (actions + 1.0) * (high - low)).astype(np.float32)  # SB3's policy.unscale_action


def _flatten_dict_obs(obs: Any, obs_keys: Sequence[str] | None, n: int) -> np.ndarray:
    if isinstance(obs, Mapping):
        if not obs_keys:
            raise ValueError(
                f"The dataset has Dict observations with keys {sorted(obs)}: pass obs_keys=[...] to pick and order "
                "the keys to concatenate (e.g. ['observation', 'desired_goal']), as FlattenDictObservation does"
            )
        missing = [k for k in obs_keys if k not in obs]
        if missing:
            raise ValueError(f"obs_keys {missing} are not in the dataset's observation keys {sorted(obs)}")
        return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(n, -1) for k in obs_keys], axis=1)
    return np.asarray(obs, dtype=np.float32).reshape(n, -1)


def _finish(data: dict[str, np.ndarray], discrete: bool) -> dict[str, np.ndarray]:
    """Validate shapes and dtypes of a transitions dict and make it flat."""
    n = len(data["obs"])
    if n == 0:
        raise ValueError("The dataset has no transitions")
    out = {
        "obs": np.asarray(data["obs"], dtype=np.float32).reshape(n, -1),
        "next_obs": np.asarray(data["next_obs"], dtype=np.float32).reshape(n, -1),
        "rewards": np.asarray(data["rewards"], dtype=np.float32).reshape(-1),
        "terminations": np.asarray(data["terminations"], dtype=np.float32).reshape(-1),
    }
    actions = np.asarray(data["actions"])
    out["actions"] = actions.reshape(-1).astype(np.int64) if discrete else actions.astype(np.float32).reshape(n, -1)
    for key, value in out.items():
        if len(value) != n:
            raise ValueError(f"'{key}' has {len(value)} rows, 'obs' has {n}")
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            bad = int((~np.isfinite(value.reshape(n, -1))).any(axis=1).sum())
            raise ValueError(f"'{key}' contains NaN/inf in {bad} rows: clean the dataset before fitting a model")
    if out["obs"].shape != out["next_obs"].shape:
        raise ValueError(f"'obs' {out['obs'].shape} and 'next_obs' {out['next_obs'].shape} differ in shape")
    return {k: out[k] for k in TRANSITION_KEYS}


def transitions_from_replay_buffer(
    buffer: ReplayBuffer, action_units: str = "scaled", obs_keys: Sequence[str] | None = None
) -> dict[str, np.ndarray]:
    """
    All transitions stored in an SB3 replay buffer, flattened over its envs.

    :param buffer: a ``ReplayBuffer`` (``optimize_memory_usage`` handled) or a ``DictReplayBuffer`` (with
        ``obs_keys``)
    :param action_units: ``"scaled"``: Box actions were stored rescaled to ``[-1, 1]``, as SB3's off-policy
        algorithms store them, and are unscaled to env units with the buffer's action space; ``"env"``: the
        buffer was filled with env-unit actions by hand
    :param obs_keys: for a ``DictReplayBuffer``: the observation keys to concatenate, in this order
    :return: the transitions dict (see the module docstring), actions in env units
    """
    if action_units not in ("scaled", "env"):
        raise ValueError(f"action_units must be 'scaled' or 'env' for a replay buffer, got {action_units!r}")
    if buffer.size() == 0:
        raise ValueError("The replay buffer is empty")
    stored = flatten_replay_buffer(buffer, copy=True)
    actions = stored["actions"]
    n = len(actions)
    obs, next_obs = stored["obs"], stored["next_obs"]
    if isinstance(buffer, DictReplayBuffer):
        obs = _flatten_dict_obs(obs, obs_keys, n)
        next_obs = _flatten_dict_obs(next_obs, obs_keys, n)
    discrete = isinstance(buffer.action_space, spaces.Discrete)
    if action_units == "scaled" and not discrete:
        actions = _unscale(actions.reshape(n, -1).astype(np.float32), buffer.action_space)
    return _finish(
        {"obs": obs, "actions": actions, "next_obs": next_obs, "rewards": stored["rewards"],
         "terminations": stored["terminations"]},
        discrete,
    )


def transitions_from_arrays(
    arrays: Mapping[str, Any], action_space: spaces.Space | None = None, action_units: str = "env"
) -> dict[str, np.ndarray]:
    """
    A transitions dict from named arrays (an ``.npz`` file's, D4RL-style dicts, ...).

    Keys: ``obs``/``observations``, ``actions``, ``next_obs``/``next_observations``, ``rewards`` and either
    ``terminations``/``terminals`` or ``dones`` (from which ``timeouts``/``truncations`` are removed when present;
    ``dones`` alone cannot tell time-limit truncations from terminations, and counts them all as terminations,
    with a warning).

    :param arrays: the named arrays
    :param action_space: the env's action space (needed for ``action_units="scaled"``, and to detect Discrete actions)
    :param action_units: ``"env"`` (default) or ``"scaled"`` (Box actions in ``[-1, 1]``, unscaled here)
    :return: the transitions dict, actions in env units
    """
    if action_units not in ("env", "scaled"):
        raise ValueError(f"action_units must be 'env' or 'scaled', got {action_units!r}")

    def pick(key: str) -> np.ndarray:
        for name in _ALIASES[key]:
            if name in arrays:
                return np.asarray(arrays[name])
        raise ValueError(f"The dataset has no '{key}' array (looked for {_ALIASES[key]}); keys: {sorted(arrays)}")

    data = {key: pick(key) for key in _ALIASES}
    term_key = next((k for k in _TERMINATION_KEYS if k in arrays), None)
    if term_key is not None:
        terminations = np.asarray(arrays[term_key], dtype=np.float32)
    elif "dones" in arrays:
        terminations = np.asarray(arrays["dones"], dtype=np.float32)
        trunc_key = next((k for k in _TRUNCATION_KEYS if k in arrays), None)
        if trunc_key is not None:
            terminations = terminations * (1.0 - np.asarray(arrays[trunc_key], dtype=np.float32))
        else:
            warnings.warn(
                "The dataset has 'dones' but no 'terminations' or 'timeouts': every done is treated as a termination "
                "(time-limit truncations included)."
            )
    else:
        raise ValueError(f"The dataset needs 'terminations' (or 'terminals', or 'dones'); keys: {sorted(arrays)}")
    data["terminations"] = terminations
    discrete = isinstance(action_space, spaces.Discrete) or (
        action_space is None and data["actions"].dtype.kind in "iu"
    )
    if action_units == "scaled" and not discrete:
        if action_space is None:
            raise ValueError("action_units='scaled' needs the env's action_space to unscale the actions")
        n = len(data["actions"])
        data["actions"] = _unscale(data["actions"].astype(np.float32).reshape(n, -1), action_space)
    return _finish(data, discrete)


def load_transitions(
    source: str | os.PathLike | ReplayBuffer | Mapping[str, Any],
    action_space: spaces.Space | None = None,
    action_units: str = "auto",
    obs_keys: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """
    Load a static dataset of transitions (see the module docstring for the returned dict).

    :param source: a path to an SB3 replay buffer pickle (``agent.save_replay_buffer(path)``, ``.pkl``), to an
        ``.npz`` of named arrays (see :func:`transitions_from_arrays`), a ``ReplayBuffer`` object or a dict of arrays.
        For Minari datasets use :func:`load_minari_transitions`.
    :param action_space: the env's action space (for ``.npz``/dict data with ``action_units="scaled"``, or Discrete
        actions)
    :param action_units: units of the stored Box actions: ``"auto"`` (replay buffers: ``"scaled"``, SB3's
        off-policy convention; arrays: ``"env"``), ``"scaled"`` (``[-1, 1]``, unscaled here) or ``"env"``
    :param obs_keys: for a ``DictReplayBuffer``: the observation keys to concatenate, in this order
    :return: the transitions dict, actions always in env units
    """
    if action_units not in ("auto", "scaled", "env"):
        raise ValueError(f"action_units must be 'auto', 'scaled' or 'env', got {action_units!r}")
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if not os.path.exists(path):
            raise FileNotFoundError(f"No dataset at {path!r}")
        if path.endswith(".npz"):
            with np.load(path, allow_pickle=False) as npz:
                source = {k: npz[k] for k in npz.files}
        else:
            source = load_from_pkl(path)
            if not isinstance(source, (ReplayBuffer, Mapping)):
                raise ValueError(
                    f"{path!r} holds a {type(source).__name__}, not an SB3 replay buffer or a dict of arrays"
                )
    if isinstance(source, ReplayBuffer):
        return transitions_from_replay_buffer(source, "scaled" if action_units == "auto" else action_units, obs_keys)
    if isinstance(source, Mapping):
        return transitions_from_arrays(source, action_space, "env" if action_units == "auto" else action_units)
    raise TypeError(f"Cannot load transitions from a {type(source).__name__}")


def load_minari_transitions(
    dataset: Any, obs_keys: Sequence[str] | None = None, download: bool = False
) -> dict[str, np.ndarray]:
    """
    Transitions of a Minari dataset (https://minari.farama.org); needs the optional ``minari`` package.

    Each episode's ``observations`` hold one more entry than its steps; they give ``obs`` and ``next_obs``. Dict
    observations (goal-conditioned tasks) are concatenated over ``obs_keys`` in the given order.

    :param dataset: a dataset id (``"mujoco/pusher/expert-v0"``) or a loaded ``minari.MinariDataset``
    :param obs_keys: for Dict observations: the keys to concatenate, in this order
    :param download: download the dataset if it is not available locally
    :return: the transitions dict (actions in env units, as Minari stores them)
    """
    if isinstance(dataset, str):
        try:
            import minari
        except ImportError as err:
            raise ImportError(
                "Loading Minari datasets needs the `minari` package: pip install minari (or use an .npz/replay buffer)"
            ) from err
        dataset = minari.load_dataset(dataset, download=download)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in TRANSITION_KEYS}
    discrete = False
    for episode in dataset.iterate_episodes():
        steps = len(episode.rewards)
        if steps == 0:
            continue
        observations = episode.observations
        if isinstance(observations, Mapping):
            all_obs = _flatten_dict_obs(observations, obs_keys, steps + 1)
        else:
            all_obs = np.asarray(observations, dtype=np.float32).reshape(steps + 1, -1)
        actions = np.asarray(episode.actions)
        discrete = discrete or actions.dtype.kind in "iu"
        parts["obs"].append(all_obs[:-1])
        parts["next_obs"].append(all_obs[1:])
        parts["actions"].append(actions.reshape(steps, -1))
        parts["rewards"].append(np.asarray(episode.rewards, dtype=np.float32).reshape(steps))
        parts["terminations"].append(np.asarray(episode.terminations, dtype=np.float32).reshape(steps))
    if not parts["obs"]:
        raise ValueError("The Minari dataset has no steps")
    return _finish({k: np.concatenate(v) for k, v in parts.items()}, discrete)


def fit_model_from_dataset(
    data: Mapping[str, np.ndarray],
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    model: EnsembleDynamicsModel | None = None,
    model_kwargs: dict[str, Any] | None = None,
    fit_kwargs: dict[str, Any] | None = None,
    seed: int | None = None,
    verbose: int = 0,
) -> tuple[EnsembleDynamicsModel, dict[str, float]]:
    """
    Fit an :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel` on a static dataset (actions in env units, so the
    model is used with ``ModelVecEnv(..., action_scaling=False)``).

    :param data: a transitions dict (:func:`load_transitions`, :func:`load_minari_transitions`)
    :param observation_space: the env's observation space (default: an unbounded Box of the data's size)
    :param action_space: the env's action space (default: a Box spanning the data's actions, or a Discrete for
        integer actions)
    :param model: a model to fit (warm start); default: a new one built with ``model_kwargs``
    :param model_kwargs: keyword arguments of :class:`EnsembleDynamicsModel` for a new model (e.g. ``n_members``,
        ``hidden_sizes``, ``learn_termination=True``, ``reward_fn``)
    :param fit_kwargs: keyword arguments of :func:`~sb3_mbrl.common.models.fit_dynamics_model` (``max_epochs``,
        ``patience``, ``holdout_ratio``, ...)
    :param seed: seeds the model's initial weights and the fit's splits and shuffles
    :param verbose: 1 prints the fit's metrics
    :return: the fitted model and the fit's metrics (holdout MSE of the elites, epochs, time, ...)
    """
    for key in TRANSITION_KEYS:
        if key not in data:
            raise ValueError(f"The dataset misses '{key}'; keys: {sorted(data)} (use load_transitions to build it)")
    actions = np.asarray(data["actions"])
    if observation_space is None:
        observation_space = spaces.Box(-np.inf, np.inf, (np.asarray(data["obs"]).reshape(len(actions), -1).shape[1],),
                                       np.float32)
    if action_space is None:
        if actions.dtype.kind in "iu":
            action_space = spaces.Discrete(int(actions.max()) + 1)
        else:
            flat = actions.reshape(len(actions), -1).astype(np.float32)
            action_space = spaces.Box(flat.min(axis=0), flat.max(axis=0), dtype=np.float32)
    if isinstance(action_space, spaces.Discrete):
        actions = actions.reshape(-1).astype(np.int64)
    if model is None:
        if seed is not None:
            th.manual_seed(seed)
        model = EnsembleDynamicsModel(observation_space, action_space, **(model_kwargs or {}))
    elif model_kwargs:
        raise ValueError("Pass either a model or model_kwargs, not both")
    fit_kwargs = dict(fit_kwargs or {})
    if seed is not None and "generator" not in fit_kwargs:
        fit_kwargs["generator"] = th.Generator().manual_seed(seed)
    metrics = model.fit(
        data["obs"], actions, data["next_obs"], data["rewards"],
        data["terminations"] if model.learn_termination else None, **fit_kwargs,
    )
    if verbose >= 1:
        print(
            f"[offline] model fitted on {int(metrics['n_transitions'])} transitions: {int(metrics['epochs'])} epochs, "
            f"holdout mse {metrics['holdout_mse']:.3g} ({metrics['fit_time']:.1f} s)"
        )
    return model, metrics


def evaluate_in_model(
    agent: Any, model_env: ModelVecEnv, start_states: np.ndarray | None = None, deterministic: bool = True
) -> dict[str, float]:
    """
    Returns the model predicts for a policy: each of ``model_env``'s rows plays one episode (until termination or
    its ``horizon``), from ``start_states`` or else from a fresh ``reset()``.

    Compare ``mean_return`` (the unpenalised model reward) with the real env's return of the same policy: the
    difference is the overshoot (model exploitation). Use ``start_states_from_env`` and the real episode length as
    the horizon for a like-for-like comparison.

    :param agent: anything with SB3's ``predict(obs, deterministic=...)`` (an agent or a policy)
    :param model_env: the (unwrapped) model env; its ``num_envs`` rows give the episodes
    :param start_states: ``(num_envs, obs_dim)`` start observations, one per row (e.g. the real episodes' initial
        observations); default: drawn from the env's ``start_states``
    :param deterministic: deterministic actions
    :return: ``mean_return``/``std_return`` (model reward), ``mean_penalised_return`` (with the env's penalty),
        ``mean_uncertainty`` (per step; NaN unless the env records it), ``mean_length``, ``n_episodes``
    """
    if not isinstance(model_env, ModelVecEnv):
        raise TypeError(f"model_env must be a ModelVecEnv, got {type(model_env).__name__}")
    n = model_env.num_envs
    returns = np.zeros(n)
    penalised = np.zeros(n)
    uncertainty = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    active = np.ones(n, dtype=bool)
    obs = model_env.reset() if start_states is None else model_env.reset_to(start_states)
    while active.any():
        actions, _ = agent.predict(obs, deterministic=deterministic)
        obs, rewards, dones, infos = model_env.step(actions)
        model_rewards = np.array([info["model_reward"] for info in infos])
        step_u = np.array([info["uncertainty"] for info in infos])
        returns[active] += model_rewards[active]
        penalised[active] += rewards[active]
        uncertainty[active] += step_u[active]
        lengths[active] += 1
        active &= ~dones
    return {
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "mean_penalised_return": float(penalised.mean()),
        "mean_uncertainty": float((uncertainty / lengths).mean()),
        "mean_length": float(lengths.mean()),
        "n_episodes": float(n),
    }


__all__ = [
    "TRANSITION_KEYS",
    "evaluate_in_model",
    "fit_model_from_dataset",
    "load_minari_transitions",
    "load_transitions",
    "transitions_from_arrays",
    "transitions_from_replay_buffer",
]
