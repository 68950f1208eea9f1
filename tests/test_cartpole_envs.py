"""The continuous cart-pole envs and their known reward and termination functions."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.envs.classic_control.cartpole import CartPoleEnv as GymCartPoleEnv
from stable_baselines3.common.env_checker import check_env

from sb3_mbrl.common import tasks
from sb3_mbrl.common.envs import register_cartpole_envs
from sb3_mbrl.common.envs.cartpole import (
    CARTPOLE_CONTINUOUS_ID,
    CARTPOLE_SWINGUP_ID,
    CartPoleContinuousEnv,
    CartPoleSwingUpEnv,
)

IDS = [CARTPOLE_CONTINUOUS_ID, CARTPOLE_SWINGUP_ID]


def collect(env_id: str, n_steps: int, seed: int = 0, scale: float = 1.0):
    """Real transitions under uniform random actions (``scale`` times the action bounds), across episodes."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = {"obs": [], "action": [], "next_obs": [], "reward": [], "terminated": []}
    high = env.action_space.high
    for _ in range(n_steps):
        action = (rng.uniform(-1.0, 1.0, size=high.shape) * high * scale).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, next_obs, reward, terminated), strict=True):
            rows[key].append(value)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return {key: th.as_tensor(np.array(value)) for key, value in rows.items()}


@pytest.mark.filterwarnings("ignore:We recommend you to use a symmetric and normalized Box action space")
@pytest.mark.parametrize("env_id", IDS)
def test_registered_and_check_env(env_id):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 200
    check_env(env.unwrapped)
    check_env(env)
    register_cartpole_envs()  # idempotent
    assert gym.spec(env_id).max_episode_steps == 200


def test_namespaced_task_keys():
    assert tasks.task_key(CARTPOLE_CONTINUOUS_ID) == "sb3_mbrl/CartPoleContinuous"
    assert tasks.task_key(CARTPOLE_SWINGUP_ID) == "sb3_mbrl/CartPoleSwingUp"
    env = gym.make(CARTPOLE_SWINGUP_ID)  # through the TimeLimit and checker wrappers
    assert tasks.get_reward_fn(env) is tasks.cartpole_swingup_reward
    assert tasks.get_termination_fn(env) is tasks.no_termination
    assert tasks.get_reward_fn(CARTPOLE_CONTINUOUS_ID) is tasks.cartpole_continuous_reward
    assert tasks.get_termination_fn("sb3_mbrl/CartPoleContinuous-v1") is tasks.cartpole_continuous_termination
    # the namespace is part of the key: Gymnasium's discrete CartPole is a different task (its own entry)
    assert tasks.get_termination_fn("CartPole-v1") is tasks.cartpole_termination
    assert tasks.get_reward_fn("CartPole-v1") is None


def test_balance_reward_and_termination_match_env():
    data = collect(CARTPOLE_CONTINUOUS_ID, 3000)
    terminated = data["terminated"]
    assert 50 < int(terminated.sum()) < 1000  # random actions drop the pole: many terminating transitions
    args = (data["obs"], data["action"], data["next_obs"])
    assert th.equal(tasks.cartpole_continuous_termination(*args), terminated)
    reward = tasks.cartpole_continuous_reward(*args)
    assert th.allclose(reward, data["reward"].float())
    assert tasks.check_fn_output(reward, (3000,), "reward").shape == (3000,)


def test_balance_episode_semantics():
    env = gym.make(CARTPOLE_CONTINUOUS_ID)
    obs, _ = env.reset(seed=1)
    assert obs.dtype == np.float32 and obs.shape == (4,) and np.all(np.abs(obs) <= 0.05)
    total, steps, terminated = 0.0, 0, False
    while not terminated:
        obs, reward, terminated, truncated, _ = env.step(np.array([1.0], dtype=np.float32))  # full push right
        total += reward
        steps += 1
        assert not truncated
    assert total == steps  # 1 per step, the terminating one included
    assert obs[2] < -tasks.CARTPOLE_THETA_THRESHOLD or obs[0] > tasks.CARTPOLE_X_THRESHOLD
    # an episode that never terminates is cut at 200 steps
    env = gym.make(CARTPOLE_CONTINUOUS_ID)
    env.reset(seed=0)
    env.unwrapped.theta_threshold_radians = env.unwrapped.x_threshold = float("inf")
    for step in range(200):
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        assert not terminated and truncated == (step == 199)


@pytest.mark.parametrize("action", [1.0, -1.0, 0.37])
def test_balance_dynamics_match_classic_cartpole(action):
    """Same dynamics as Gymnasium's CartPole (mbrl-lib's env is that env with force 10 * action)."""
    ours, classic = CartPoleContinuousEnv(), GymCartPoleEnv()
    ours.reset(seed=0)
    classic.reset(seed=0)
    state = np.array([0.1, -0.3, 0.05, 0.4])
    ours.state, classic.state = state.copy(), state.copy()
    classic.force_mag = abs(action) * 10.0
    for _ in range(5):
        obs, *_ = ours.step(np.array([action], dtype=np.float32))
        classic_obs, *_ = classic.step(1 if action > 0 else 0)
    np.testing.assert_allclose(ours.state, classic.state, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(obs, classic_obs, rtol=1e-5, atol=1e-6)


def test_swingup_reward_and_termination_match_env():
    # actions up to 1.2 times the bounds: the action cost uses the action as given, the force the clipped one
    data = collect(CARTPOLE_SWINGUP_ID, 600, scale=1.2)
    args = (data["obs"], data["action"], data["next_obs"])
    reward = tasks.cartpole_swingup_reward(*args)
    assert th.allclose(reward, data["reward"].float(), atol=1e-5)
    assert data["reward"].std() > 0.01  # the check above is not on a constant
    assert not data["terminated"].any() and not tasks.no_termination(*args).any()


def test_swingup_reward_values():
    length = tasks.CARTPOLE_SWINGUP_POLE_LENGTH
    zero = th.zeros(1, 1)
    upright = th.tensor([[0.0, math.pi, 0.0, 0.0]])
    hanging = th.zeros(1, 4)
    assert math.isclose(tasks.cartpole_swingup_reward(hanging, zero, upright).item(), 1.0, rel_tol=1e-6)
    # hanging down: the tip is 2 l below the target
    assert math.isclose(tasks.cartpole_swingup_reward(upright, zero, hanging).item(), math.exp(-4.0), rel_tol=1e-5)
    # upright but the cart 0.6 m off centre, and the action cost
    shifted = th.tensor([[length, math.pi, 0.0, 0.0]])
    got = tasks.cartpole_swingup_reward(hanging, th.tensor([[2.0]]), shifted).item()
    assert math.isclose(got, math.exp(-1.0) - 0.01 * 4.0, rel_tol=1e-5)


def test_swingup_start_and_time_limit():
    env = gym.make(CARTPOLE_SWINGUP_ID)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and np.all(np.abs(obs) < 0.5)  # hanging down, N(0, 0.1) noise
    for step in range(200):
        obs, reward, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        assert not terminated and truncated == (step == 199)
        assert reward < 0.1  # without force the pole stays down
    assert abs(obs[1]) < 0.5


def test_swingup_physics():
    """Without damping: horizontal momentum conserved and the small-oscillation period of the rod on a free cart."""
    env = CartPoleSwingUpEnv()
    env.reset(seed=0)
    env.damping_cart = env.damping_pole = 0.0
    mass_c, mass_p, length, g = env.masscart, env.masspole, env.pole_length, env.gravity
    half, inertia = length / 2, mass_p * length**2 / 3

    def momentum(s):  # d/dt of the total horizontal momentum is the (zero) applied force
        return (mass_c + mass_p) * s[2] - mass_p * half * math.cos(s[1]) * s[3]

    env.state = np.array([0.0, 0.05, 0.1, 0.0])
    p0 = momentum(env.state)
    thetas = []
    for _ in range(300):
        env.step(np.zeros(1, dtype=np.float32))
        thetas.append(env.state[1])
        assert abs(momentum(env.state) - p0) < 1e-6  # RK4 error only
    # period from the upward zero crossings of theta
    thetas = np.array(thetas)
    crossings = np.where((thetas[:-1] < 0) & (thetas[1:] >= 0))[0]
    t_cross = [(i + thetas[i] / (thetas[i] - thetas[i + 1])) * env.dt for i in crossings]
    period = float(np.mean(np.diff(t_cross)))
    omega_sq = mass_p * g * half * (mass_c + mass_p) / ((mass_c + mass_p) * inertia - (mass_p * half) ** 2)
    assert math.isclose(period, 2 * math.pi / math.sqrt(omega_sq), rel_tol=0.01)


def test_swingup_force_and_rail():
    env = CartPoleSwingUpEnv()
    env.reset(seed=0)
    env.state = np.zeros(4)
    obs, *_ = env.step(np.array([3.0], dtype=np.float32))
    # the cart accelerates right and the hanging pole lags behind: tip at x - l sin(theta) left of the cart
    assert obs[2] > 0.5 and obs[1] > 0
    env.state = np.zeros(4)
    obs_clipped, *_ = env.step(np.array([10.0], dtype=np.float32))  # the force saturates at 3
    np.testing.assert_allclose(obs_clipped, obs, rtol=1e-6)
    for _ in range(100):
        obs, *_ = env.step(np.array([3.0], dtype=np.float32))
    assert obs[0] == pytest.approx(env.rail_limit) and abs(obs[2]) < 1e-6  # stopped at the end of the rail


@pytest.mark.parametrize("env_id", ["sb3_mbrl/CartPoleContinuous-v0", "sb3_mbrl/CartPoleSwingUp-v0"])
def test_rgb_array_render(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert (frame != 255).any()  # something is drawn
    first = frame.copy()
    for _ in range(10):
        env.step(env.action_space.high)
    assert not np.array_equal(env.render(), first)  # the cart moved
    plain = gym.make(env_id)
    plain.reset(seed=0)
    assert plain.render() is None  # no render_mode: nothing to draw
