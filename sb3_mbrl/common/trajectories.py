"""
Real trajectories of an agent and open-loop predictions of its dynamics model along them: the shared part of
``sb3-mbrl plot model`` (:mod:`sb3_mbrl.plots`) and of the training diagnostics
(:class:`~sb3_mbrl.common.diagnostics.DiagnosticsCallback`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np


@dataclass
class Trajectory:
    """
    One real episode: raw (unnormalised) states ``s_0 .. s_T``, the model-space actions ``a_0 .. a_{T-1}``, and
    (where recorded) the raw rewards ``r_0 .. r_{T-1}`` and whether it ended by a termination (not a time limit or
    the step cap). With Dict observations (goal envs), ``observations`` holds the raw Dict observations ``o_0 ..
    o_T`` by key, as the policy sees them, and ``states`` the model's state vectors of them.
    """

    states: np.ndarray  # (T + 1, obs_dim)
    actions: np.ndarray  # (T, act_dim) for Box, (T,) for Discrete
    rewards: np.ndarray | None = None  # (T,)
    terminated: bool = False
    observations: dict[str, np.ndarray] | None = None  # Dict observations only: (T + 1, dim) by key


def model_actions(agent: Any, actions: np.ndarray) -> np.ndarray:
    """Actions as the dynamics model was trained on them: SB3's off-policy algorithms store Box actions rescaled
    to [-1, 1] in their replay buffer; other actions are used as the env takes them."""
    from gymnasium import spaces
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    if isinstance(agent.action_space, spaces.Box):
        if isinstance(agent, OffPolicyAlgorithm):
            actions = agent.policy.scale_action(actions)
        return np.asarray(actions, dtype=np.float32)
    return np.asarray(actions).reshape(len(actions)).astype(np.int64)


def collect_trajectories(
    agent: Any,
    env: Any,
    n_episodes: int,
    max_steps: int = 1000,
    deterministic: bool = True,
    state_fn: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None,
) -> list[Trajectory]:
    """
    Run the agent in a one-env VecEnv and record raw states, actions and rewards (``VecNormalize`` observations are
    given to the agent normalised, and recorded unnormalised, as the replay buffer stores them; rewards are
    recorded unnormalised).

    :param agent: an SB3 algorithm (its ``predict``)
    :param env: a VecEnv with one env
    :param n_episodes: episodes to run
    :param max_steps: cap on the steps of each episode
    :param deterministic: deterministic actions (else the policy's own sampling)
    :param state_fn: Dict observations only: a batch of them (arrays by key) to the model's state vectors (a goal
        model's: :func:`sb3_mbrl.common.goal.goal_model_state`); None: the Dict's values concatenated in its key order
    """
    from stable_baselines3.common.vec_env import unwrap_vec_normalize

    if env.num_envs != 1:
        raise ValueError(f"collect_trajectories needs a single env, got {env.num_envs}")
    vec_normalize = unwrap_vec_normalize(env)

    def raw(obs: np.ndarray) -> np.ndarray:
        return cast(np.ndarray, vec_normalize.get_original_obs()) if vec_normalize is not None else obs  # flat Box obs

    def raw_terminal(obs: np.ndarray) -> np.ndarray:
        # VecNormalize normalises the terminal observation it puts in the info dict
        return cast(np.ndarray, vec_normalize.unnormalize_obs(obs)) if vec_normalize is not None else obs

    def first(batch: Any) -> Any:  # the one env's observation of a VecEnv batch (a Dict's by key)
        if isinstance(batch, dict):
            return {key: np.asarray(value)[0] for key, value in batch.items()}
        return np.asarray(batch)[0]

    trajectories = []
    obs = env.reset()
    for _ in range(n_episodes):
        observed, actions, rewards = [first(raw(obs))], [], []
        terminated = False
        for _ in range(max_steps):
            action, _ = agent.predict(obs, deterministic=deterministic)
            obs, reward, dones, infos = env.step(action)
            if vec_normalize is not None:
                reward = vec_normalize.get_original_reward()
            actions.append(model_actions(agent, action)[0])
            rewards.append(float(np.asarray(reward).reshape(-1)[0]))
            observed.append(raw_terminal(infos[0]["terminal_observation"]) if dones[0] else first(raw(obs)))
            if dones[0]:
                terminated = not infos[0].get("TimeLimit.truncated", False)
                break
        else:
            obs = env.reset()
        observations = None
        if isinstance(observed[0], dict):
            observations = {key: np.stack([np.asarray(o[key]) for o in observed]).astype(np.float32) for key in observed[0]}
            states = state_fn(observations) if state_fn is not None else np.concatenate(list(observations.values()), -1)
        else:
            states = np.stack([np.asarray(o).reshape(-1) for o in observed])
        trajectories.append(Trajectory(
            np.asarray(states, dtype=np.float32), np.stack(actions), np.asarray(rewards, dtype=np.float64), terminated,
            observations,
        ))
    return trajectories


def open_loop_predictions(dynamics_model: Any, trajectory: Trajectory, starts: np.ndarray, horizon: int) -> np.ndarray:
    """
    Roll the model open loop from ``states[t]`` for every ``t`` in ``starts``, feeding the recorded actions
    ``a_t, a_{t+1}, ...`` (mean propagation).

    :return: ``(len(starts), horizon, obs_dim)`` predicted states; NaN where ``t + k`` runs past the episode
    """
    n_steps = len(trajectory.actions)
    obs = trajectory.states[starts]
    out = np.full((len(starts), horizon, obs.shape[1]), np.nan, dtype=np.float32)
    for k in range(horizon):
        valid = starts + k < n_steps
        if not valid.any():
            break
        action_idx = np.minimum(starts + k, n_steps - 1)
        sample = dynamics_model.sample(obs, trajectory.actions[action_idx], propagation="mean")
        obs = sample.next_obs.cpu().numpy()
        out[valid, k] = obs[valid]
    return out


def k_step_errors(dynamics_model: Any, trajectories: Sequence[Trajectory], horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """
    Open-loop k-step prediction error, from every real state of every trajectory.

    :return: ``(horizon, obs_dim)`` RMSE of the predicted state after k = 1..horizon steps, in the data's units,
        and the ``(obs_dim,)`` standard deviation of the real states (to normalise)
    """
    squared, counts = None, None
    for traj in trajectories:
        n_steps = len(traj.actions)
        starts = np.arange(n_steps)
        pred = open_loop_predictions(dynamics_model, traj, starts, horizon)
        target_idx = starts[:, None] + np.arange(1, horizon + 1)[None, :]
        valid = target_idx <= n_steps
        target = traj.states[np.minimum(target_idx, n_steps)]
        err = np.where(valid[..., None], (pred - target) ** 2, 0.0)
        squared = err.sum(axis=0) if squared is None else squared + err.sum(axis=0)
        counts = valid.sum(axis=0) if counts is None else counts + valid.sum(axis=0)
    assert squared is not None and counts is not None
    rmse = np.sqrt(squared / np.maximum(counts, 1)[:, None])
    rmse[counts == 0] = np.nan
    state_std = np.concatenate([t.states for t in trajectories]).std(axis=0)
    return rmse, state_std
