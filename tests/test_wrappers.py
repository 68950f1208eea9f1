"""Observation wrappers: history window (with past actions), ordered Dict flattening, velocity masking."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.envs.classic_control import PendulumEnv
from stable_baselines3.common.env_checker import check_env

from sb3_mbrl.common.envs import (
    ActionHistoryObservation,
    FlattenDictObservation,
    HistoryObservation,
    MaskVelocityObservation,
)
from sb3_mbrl.offline import fit_model_from_dataset


class GoalDictEnv(gym.Env):
    """A tiny goal-conditioned env with gymnasium-robotics' observation keys."""

    def __init__(self):
        self.observation_space = spaces.Dict({
            "observation": spaces.Box(-10, 10, (3,), np.float32),
            "achieved_goal": spaces.Box(-10, 10, (2,), np.float32),
            "desired_goal": spaces.Box(-10, 10, (2,), np.float32),
        })
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        return {"observation": self.state.copy(), "achieved_goal": self.state[:2].copy(), "desired_goal": self.goal.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        self.goal = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs(), {}

    def step(self, action):
        self.state[:2] = np.clip(self.state[:2] + 0.1 * np.asarray(action, np.float32), -10, 10)
        reward = -float(np.linalg.norm(self.state[:2] - self.goal))
        return self._obs(), reward, False, False, {}


# ----------------------------------------------------------------------------------------------- spaces and layouts


@pytest.mark.parametrize("include_actions", [True, False])
def test_history_window_layout_and_check_env(include_actions):
    env = HistoryObservation(gym.make("Pendulum-v1"), history_length=3, include_actions=include_actions)
    check_env(env, warn=False)
    assert env.observation_space.shape == ((3 * 3 + 2 * 1,) if include_actions else (9,))
    obs, _ = env.reset(seed=0)
    first = obs[env.current_obs_slice].copy()
    # "reset" padding: the first observation fills the window, past actions are zero
    for frame in env.frame_slices:
        np.testing.assert_array_equal(obs[frame], first)
    assert not obs[env.action_slice].any()
    observations, actions = [first], [np.array([1.5], np.float32), np.array([-0.5], np.float32), np.array([2.0], np.float32)]
    for action in actions:
        obs, *_ = env.step(action)
        observations.append(obs[env.current_obs_slice].copy())
    # window holds o_{t-2}, o_{t-1}, o_t (oldest first) and a_{t-2}, a_{t-1}
    for i, frame in enumerate(env.frame_slices):
        np.testing.assert_array_equal(obs[frame], observations[1 + i])
    if include_actions:
        np.testing.assert_array_equal(obs[env.action_slice], [-0.5, 2.0])
    obs, _ = env.reset(seed=1)
    assert not obs[env.action_slice].any()  # history cleared at reset


def test_action_history_discrete_one_hot_and_clipping():
    env = ActionHistoryObservation(gym.make("CartPole-v1"), n_actions=2)
    check_env(env, warn=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4 + 2 * 2,) and not obs[4:].any()
    obs, *_ = env.step(1)
    np.testing.assert_array_equal(obs[4:], [0, 0, 0, 1])
    obs, *_ = env.step(0)
    np.testing.assert_array_equal(obs[4:], [0, 1, 1, 0])
    box = ActionHistoryObservation(gym.make("Pendulum-v1"), n_actions=1)
    box.reset(seed=0)
    obs, *_ = box.step(np.array([5.0], np.float32))  # the env clips it; the history stores the clipped action
    assert obs[-1] == 2.0 and box.observation_space.contains(obs)


def test_flatten_dict_keeps_the_given_order():
    env = FlattenDictObservation(GoalDictEnv(), keys=("observation", "desired_goal"))
    check_env(env, warn=False)
    assert env.observation_space.shape == (5,)
    assert env.key_slices == {"observation": slice(0, 3), "desired_goal": slice(3, 5)}
    obs, _ = env.reset(seed=0)
    raw = env.unwrapped._obs()
    np.testing.assert_array_equal(obs[env.key_slices["observation"]], raw["observation"])
    np.testing.assert_array_equal(obs[env.key_slices["desired_goal"]], raw["desired_goal"])
    # Gymnasium's FlattenObservation would sort the keys (achieved_goal, desired_goal, observation)
    reordered = FlattenDictObservation(GoalDictEnv(), keys=("desired_goal", "observation"))
    obs2, _ = reordered.reset(seed=0)
    np.testing.assert_array_equal(obs2, np.concatenate([obs[3:], obs[:3]]))
    with pytest.raises(ValueError, match="not in the observation keys"):
        FlattenDictObservation(GoalDictEnv(), keys=("observation", "goal"))
    with pytest.raises(ValueError, match="Dict observation space"):
        FlattenDictObservation(gym.make("Pendulum-v1"))


def test_flatten_dict_on_a_gymnasium_robotics_task():
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gym.register_envs(gymnasium_robotics)
    env = FlattenDictObservation(gym.make("PointMaze_UMaze-v3"), keys=("observation", "desired_goal"))
    # SB3's check_env treats any env whose *unwrapped* env has compute_reward() as a GoalEnv that must expose Dict
    # observations, so it rejects every flattened goal env (Gymnasium's FlattenObservation too); check the spaces here
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4 + 2,) and env.key_slices["desired_goal"] == slice(4, 6)
    raw = env.unwrapped
    for _ in range(5):
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(env.action_space.sample())
    np.testing.assert_allclose(obs[env.key_slices["desired_goal"]], raw.goal, rtol=1e-6)


def test_fetch_reach_builds_and_steps():
    # the `robotics` extra pins a mujoco that gymnasium-robotics' Fetch tasks build with (3.3.7; 3.17 and 4.x fail
    # an assertion inside gymnasium-robotics 1.4.2): `pip install "sb3-mbrl[robotics]"`
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    gym.register_envs(gymnasium_robotics)
    env = gym.make("FetchReach-v4")
    obs, _ = env.reset(seed=0)
    assert {key: value.shape for key, value in obs.items()} == {
        "observation": (10,), "achieved_goal": (3,), "desired_goal": (3,)}
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and not terminated
        assert reward == env.unwrapped.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
    flat = FlattenDictObservation(env, keys=("observation", "desired_goal"))
    flat_obs, _ = flat.reset(seed=1)
    assert flat_obs.shape == (13,) and flat.key_slices["desired_goal"] == slice(10, 13)
    np.testing.assert_allclose(flat_obs[flat.key_slices["desired_goal"]], flat.unwrapped.goal, rtol=1e-6)


def test_mask_velocity():
    env = MaskVelocityObservation(gym.make("Pendulum-v1"))
    check_env(env, warn=False)
    assert env.observation_space.shape == (2,) and env.masked_indices == [2]
    full = gym.make("Pendulum-v1")
    np.testing.assert_array_equal(env.reset(seed=0)[0], full.reset(seed=0)[0][:2])
    zero = MaskVelocityObservation(gym.make("CartPole-v1"), mode="zero")
    check_env(zero, warn=False)
    obs, _ = zero.reset(seed=0)
    assert obs.shape == (4,) and obs[1] == 0 and obs[3] == 0
    swing = MaskVelocityObservation(gym.make("sb3_mbrl/CartPoleSwingUp-v0"))
    assert swing.kept_indices == [0, 1]  # x, theta
    with pytest.raises(ValueError, match="No known velocity entries"):
        MaskVelocityObservation(PendulumEnv())  # built without gym.make: no spec, so the task is unknown
    custom = MaskVelocityObservation(PendulumEnv(), indices=[0])
    assert custom.kept_indices == [1, 2]


# ----------------------------------------------------------------------------------------------- POMDP: history helps


def collect(env: gym.Env, n: int, seed: int) -> dict[str, np.ndarray]:
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    data = {k: [] for k in ("obs", "actions", "next_obs", "rewards", "terminations")}
    for _ in range(n):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(data, (obs, action, next_obs, reward, terminated), strict=True):
            data[key].append(value)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return {k: np.asarray(v, dtype=np.float32) for k, v in data.items()}


def one_step_error(env: gym.Env, current: slice, seed: int = 0) -> float:
    """Held-out one-step MSE of the model's mean prediction of the current (cos, sin) observation."""
    data = collect(env, 4000, seed)
    train = {k: v[:3000] for k, v in data.items()}
    model, _ = fit_model_from_dataset(train, env.observation_space, env.action_space,
                                      model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(64, 64)),
                                      fit_kwargs=dict(max_epochs=40), seed=seed)
    pred = model.sample(data["obs"][3000:], data["actions"][3000:], propagation="mean", deterministic=True)
    err = pred.next_obs.numpy()[:, current] - data["next_obs"][3000:, current]
    return float(np.mean(err**2))


def test_history_window_lowers_one_step_error_with_masked_velocity():
    th.manual_seed(0)
    masked = MaskVelocityObservation(gym.make("Pendulum-v1"))  # observe (cos, sin) only
    without = one_step_error(masked, slice(0, 2))
    window = HistoryObservation(MaskVelocityObservation(gym.make("Pendulum-v1")), history_length=3)
    with_history = one_step_error(window, window.current_obs_slice)
    # measured (held-out MSE of (cos, sin)): 0.0169 without history, 0.0016 with a window of 3 (seed 0); seeds 1 and 2:
    # 0.0189 / 0.0020 and 0.0210 / 0.0014
    assert without > 0.01, without
    assert with_history < without / 5, (with_history, without)
