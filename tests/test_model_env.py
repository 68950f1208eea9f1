"""The learned model as an environment: ModelVecEnv (SB3 VecEnv) and ModelEnv (gymnasium.Env)."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.vec_env import VecMonitor

from sb3_mbrl.common import tasks
from sb3_mbrl.common.envs import ModelEnv, ModelVecEnv, start_states_from_env
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.offline import evaluate_in_model, fit_model_from_dataset

PENDULUM = "Pendulum-v1"


def collect_random(env_id: str, n: int, seed: int) -> dict[str, np.ndarray]:
    env = gym.make(env_id)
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


@pytest.fixture(scope="module")
def pendulum_data():
    return collect_random(PENDULUM, 3000, seed=0)


@pytest.fixture(scope="module")
def pendulum_model(pendulum_data):
    env = gym.make(PENDULUM)
    model, _ = fit_model_from_dataset(
        pendulum_data, env.observation_space, env.action_space,
        model_kwargs=dict(n_members=5, n_elites=3, hidden_sizes=(64, 64)), fit_kwargs=dict(max_epochs=40), seed=0,
    )
    return model


def pendulum_env(model, data, **kwargs):
    env = gym.make(PENDULUM)
    kwargs.setdefault("task", PENDULUM)
    kwargs.setdefault("observation_space", env.observation_space)
    kwargs.setdefault("action_space", env.action_space)
    return ModelVecEnv(model, data, **kwargs)


def in_pool(rows: np.ndarray, pool: np.ndarray) -> bool:
    return all(np.any(np.all(np.isclose(pool, row, atol=1e-6), axis=1)) for row in rows)


# ----------------------------------------------------------------------------------------------- VecEnv mechanics


def test_reset_draws_start_states_and_seed_reproduces(pendulum_model, pendulum_data):
    venv = pendulum_env(pendulum_model, pendulum_data, num_envs=6, horizon=20, seed=3)
    obs = venv.reset()
    assert obs.shape == (6, 3) and obs.dtype == np.float32
    assert in_pool(obs, pendulum_data["obs"])
    actions = np.full((6, 1), 0.5, dtype=np.float32)
    first = [venv.step(actions)[0] for _ in range(5)]
    # same seed -> same start states and same sampled model noise
    venv.seed(3)
    assert np.array_equal(venv.reset(), obs)
    second = [venv.step(actions)[0] for _ in range(5)]
    assert all(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
    # a different seed gives different start states
    venv.seed(4)
    assert not np.array_equal(venv.reset(), obs)


def test_truncation_at_horizon_and_automatic_reset(pendulum_model, pendulum_data):
    horizon = 5
    venv = pendulum_env(pendulum_model, pendulum_data, num_envs=4, horizon=horizon, seed=0)
    obs = venv.reset()
    for t in range(1, 2 * horizon + 1):
        prev = obs
        obs, rewards, dones, infos = venv.step(np.zeros((4, 1), dtype=np.float32))
        assert rewards.shape == (4,) and dones.dtype == bool
        if t % horizon:
            assert not dones.any(), t
            assert all("terminal_observation" not in info for info in infos)
        else:
            assert dones.all(), t
            for row, info in enumerate(infos):
                assert info["TimeLimit.truncated"] is True
                terminal = info["terminal_observation"]
                assert terminal.shape == (3,)
                # the terminal observation is the model's prediction from the previous state, not the reset state
                assert not np.array_equal(terminal, obs[row])
                assert np.abs(terminal - prev[row]).max() < 2.0
            assert in_pool(obs, pendulum_data["obs"])  # rows restarted from start states


def test_termination_fn_terminates_rows_and_resets_only_them(pendulum_model, pendulum_data):
    def big_push(obs, action, next_obs):  # env-unit actions: terminate when |u| > 1
        return action[:, 0].abs() > 1.0

    venv = pendulum_env(pendulum_model, pendulum_data, num_envs=4, horizon=50, termination_fn=big_push, seed=1)
    assert venv.dynamics.termination_source == "the user termination_fn"
    venv.reset()
    venv.step(np.zeros((4, 1), dtype=np.float32))  # one step so that every row has moved
    before = venv._steps.copy()
    obs, _, dones, infos = venv.step(np.array([[2.0], [0.0], [-1.5], [0.5]], dtype=np.float32))
    assert dones.tolist() == [True, False, True, False]
    for row in (0, 2):
        assert infos[row]["TimeLimit.truncated"] is False
        assert "terminal_observation" in infos[row]
    assert venv._steps.tolist() == [0, before[1] + 1, 0, before[3] + 1]
    assert in_pool(obs[[0, 2]], pendulum_data["obs"])


def test_task_function_resolution(pendulum_model, pendulum_data):
    auto = pendulum_env(pendulum_model, pendulum_data)
    assert auto.dynamics.reward_fn is tasks.get_reward_fn(PENDULUM)
    assert auto.dynamics.termination_fn is tasks.get_termination_fn(PENDULUM)
    learned = pendulum_env(pendulum_model, pendulum_data, reward_fn="model", termination_fn="model")
    assert learned.dynamics.reward_fn is None and learned.dynamics.reward_source == "the model"
    no_task = pendulum_env(pendulum_model, pendulum_data, task=None)
    assert no_task.dynamics.reward_fn is None
    with pytest.raises(ValueError, match="No known reward function"):
        pendulum_env(pendulum_model, pendulum_data, task=None, reward_fn="known")
    with pytest.raises(ValueError, match="must be a callable"):
        pendulum_env(pendulum_model, pendulum_data, reward_fn="learned")
    # the known Pendulum reward on the imagined step equals the function applied by hand
    venv = pendulum_env(pendulum_model, pendulum_data, num_envs=3, seed=0)
    obs = venv.reset()
    actions = np.array([[2.0], [-1.0], [5.0]], dtype=np.float32)  # 5.0 is clipped to 2.0 by clip_actions
    _, rewards, _, infos = venv.step(actions)
    expected = tasks.pendulum_reward(th.as_tensor(obs), th.as_tensor(np.clip(actions, -2, 2)), None).numpy()
    np.testing.assert_allclose(rewards, expected, rtol=1e-5)
    np.testing.assert_allclose([info["model_reward"] for info in infos], expected, rtol=1e-5)


def test_learned_reward_and_termination_heads():
    """1-D task: x' = x + a, r = -x^2, terminated when x' > 1; the env uses the model's learned heads."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.5, 1.5, (3000, 1)).astype(np.float32)
    actions = rng.uniform(-0.5, 0.5, (3000, 1)).astype(np.float32)
    next_obs = obs + actions
    data = {"obs": obs, "actions": actions, "next_obs": next_obs, "rewards": -obs[:, 0] ** 2,
            "terminations": (next_obs[:, 0] > 1.0).astype(np.float32)}
    box = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    act_space = spaces.Box(-0.5, 0.5, (1,), np.float32)
    model, _ = fit_model_from_dataset(
        data, box, act_space, model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32, 32), learn_termination=True),
        fit_kwargs=dict(max_epochs=60), seed=0,
    )
    starts = np.array([[0.9], [-0.5], [0.95], [0.0]], dtype=np.float32)
    venv = ModelVecEnv(model, starts, num_envs=4, horizon=10, action_space=act_space, propagation="mean",
                       deterministic=True, seed=0)
    assert venv.dynamics.termination_source == "the model" and venv.dynamics.reward_source == "the model"
    venv.reset_to(starts)
    _, rewards, dones, infos = venv.step(np.array([[0.4], [-0.3], [0.3], [0.2]], dtype=np.float32))
    assert dones.tolist() == [True, False, True, False]
    np.testing.assert_allclose(rewards, -starts[:, 0] ** 2, atol=0.1)
    np.testing.assert_allclose(infos[0]["terminal_observation"], [1.3], atol=0.1)


def test_action_scaling_matches_the_buffer_convention(pendulum_data):
    """A model trained on SB3-buffer actions ([-1, 1]) sees the same inputs through action_scaling=True."""
    env = gym.make(PENDULUM)
    scaled = dict(pendulum_data, actions=pendulum_data["actions"] / 2.0)  # Pendulum: [-2, 2] -> [-1, 1]
    model, _ = fit_model_from_dataset(scaled, env.observation_space, gym.spaces.Box(-1, 1, (1,), np.float32),
                                      model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32,)),
                                      fit_kwargs=dict(max_epochs=3), seed=0)
    starts = pendulum_data["obs"][:4]
    venv = pendulum_env(model, pendulum_data, num_envs=4, action_scaling=True, propagation="mean", deterministic=True)
    venv.reset_to(starts)
    env_actions = np.array([[-2.0], [1.0], [0.5], [3.0]], dtype=np.float32)
    next_obs, _, _, _ = venv.step(env_actions)
    expected = model.sample(starts, np.clip(env_actions, -2, 2) / 2.0, propagation="mean", deterministic=True).next_obs
    np.testing.assert_allclose(next_obs, np.clip(expected.numpy(), env.observation_space.low, env.observation_space.high),
                               rtol=1e-5, atol=1e-6)


def test_observations_clipped_to_the_real_bounds(pendulum_model, pendulum_data):
    venv = pendulum_env(pendulum_model, pendulum_data, num_envs=8, horizon=200, seed=0)
    venv.reset()
    high = gym.make(PENDULUM).observation_space.high
    for _ in range(50):
        obs, *_ = venv.step(np.full((8, 1), 2.0, dtype=np.float32))
        assert (np.abs(obs) <= high + 1e-6).all()


def test_start_state_sources(pendulum_model, pendulum_data):
    env = gym.make(PENDULUM)
    buffer = ReplayBuffer(100, env.observation_space, env.action_space, n_envs=2)
    for obs, act, nxt in zip(pendulum_data["obs"][:20:2], pendulum_data["actions"][:20:2],
                             pendulum_data["next_obs"][:20:2], strict=True):
        buffer.add(np.stack([obs, obs + 1]), np.stack([nxt, nxt]), np.stack([act, act]), np.zeros(2), np.zeros(2), [{}, {}])
    venv = pendulum_env(pendulum_model, buffer, num_envs=16, seed=0, clip_observations=False)
    assert in_pool(venv.reset(), buffer.observations[:10].reshape(-1, 3))
    starts = start_states_from_env(env, 4, seed=0)
    venv = pendulum_env(pendulum_model, lambda n, rng: starts[rng.integers(0, 4, n)], num_envs=5, seed=0)
    assert in_pool(venv.reset(), starts)
    with pytest.raises(ValueError, match="start_states must have shape"):
        pendulum_env(pendulum_model, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="returned shape"):
        pendulum_env(pendulum_model, lambda n, rng: np.zeros((n, 2))).reset()


def test_discrete_actions_reach_reward_fns_one_hot():
    box = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    model = EnsembleDynamicsModel(box, spaces.Discrete(3), n_members=2, n_elites=1, hidden_sizes=(8,))
    seen = {}

    def reward_fn(obs, action, next_obs):
        seen["action"] = action.clone()
        return action.argmax(dim=1).float()

    venv = ModelVecEnv(model, np.zeros((5, 2), np.float32), num_envs=3, horizon=4, reward_fn=reward_fn, seed=0)
    venv.reset()
    _, rewards, _, _ = venv.step(np.array([2, 0, 1]))
    assert rewards.tolist() == [2.0, 0.0, 1.0]
    assert seen["action"].tolist() == [[0, 0, 1], [1, 0, 0], [0, 1, 0]]


def test_bad_arguments(pendulum_model, pendulum_data):
    with pytest.raises(ValueError, match="horizon"):
        pendulum_env(pendulum_model, pendulum_data, horizon=0)
    with pytest.raises(ValueError, match="penalty_coef"):
        pendulum_env(pendulum_model, pendulum_data, penalty_coef=-1.0)
    with pytest.raises(ValueError, match="does not match"):
        pendulum_env(pendulum_model, pendulum_data, action_space=spaces.Box(-1, 1, (2,), np.float32))
    with pytest.raises(ValueError, match="observation_space"):
        pendulum_env(pendulum_model, pendulum_data, observation_space=spaces.Box(-1, 1, (4,), np.float32))
    venv = pendulum_env(pendulum_model, pendulum_data)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((venv.num_envs, 1), np.float32))


# ----------------------------------------------------------------------------------------------- uncertainty penalty


def test_penalty_is_larger_far_from_the_data(pendulum_model, pendulum_data):
    """Start states far from the data get a larger penalty and a lower penalised imagined return."""
    lam, n, horizon = 1.0, 64, 10
    rng = np.random.default_rng(0)
    near = pendulum_data["obs"][rng.integers(0, len(pendulum_data["obs"]), n)]
    # off the unit circle and beyond the data's angular velocities: never seen in the data
    far = np.concatenate([near[:, :2] * 3.0, near[:, 2:] * 3.0 + 25.0], axis=1).astype(np.float32)
    free = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)  # no clipping back into the real bounds
    results = {}
    for name, starts in (("near", near), ("far", far)):
        venv = pendulum_env(pendulum_model, starts, num_envs=n, horizon=horizon, penalty_coef=lam,
                            observation_space=free, reward_fn="model", seed=0)
        obs = venv.reset_to(starts)
        penalised, unpenalised, u = np.zeros(n), np.zeros(n), np.zeros(n)
        for _ in range(horizon):
            obs, rewards, _, infos = venv.step(np.zeros((n, 1), np.float32))
            model_r = np.array([i["model_reward"] for i in infos])
            step_u = np.array([i["uncertainty"] for i in infos])
            np.testing.assert_allclose(rewards, model_r - lam * step_u, rtol=1e-5, atol=1e-5)  # r - lambda u
            penalised += rewards
            unpenalised += model_r
            u += step_u
        results[name] = (penalised.mean(), unpenalised.mean(), u.mean() / horizon)
    (pen_near, unpen_near, u_near), (pen_far, unpen_far, u_far) = results["near"], results["far"]
    assert u_far > 5.0 * u_near, results
    assert (unpen_far - pen_far) > 5.0 * (unpen_near - pen_near), results  # the penalty itself
    assert pen_near < unpen_near and pen_far < unpen_far
    # without a penalty the reward is the model's and the uncertainty is not computed
    venv = pendulum_env(pendulum_model, near, num_envs=n, penalty_coef=0.0, reward_fn="model", seed=0)
    venv.reset()
    _, rewards, _, infos = venv.step(np.zeros((n, 1), np.float32))
    assert np.isnan(infos[0]["uncertainty"])
    np.testing.assert_array_equal(rewards, [i["model_reward"] for i in infos])


# ----------------------------------------------------------------------------------------------- Gymnasium view


def test_gymnasium_model_env_passes_check_env(pendulum_model, pendulum_data):
    env = gym.make(PENDULUM)
    model_env = ModelEnv(pendulum_model, pendulum_data, horizon=10, observation_space=env.observation_space,
                         action_space=env.action_space, task=PENDULUM, penalty_coef=0.5)
    check_env(model_env, warn=True)
    obs, _ = model_env.reset(seed=0)
    assert model_env.observation_space.contains(obs)
    for t in range(10):
        obs, reward, terminated, truncated, info = model_env.step(model_env.action_space.sample())
        assert isinstance(reward, float) and not terminated
        assert truncated == (t == 9)
        assert info["uncertainty"] >= 0 and reward <= info["model_reward"]
    # the same seed gives the same episode
    a = [model_env.reset(seed=5)[0]] + [model_env.step(np.array([1.0], np.float32))[0] for _ in range(3)]
    b = [model_env.reset(seed=5)[0]] + [model_env.step(np.array([1.0], np.float32))[0] for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


# ----------------------------------------------------------------------------------------------- agents


def test_sac_trains_unchanged_in_the_model(pendulum_model, pendulum_data):
    venv = VecMonitor(pendulum_env(pendulum_model, pendulum_data, num_envs=4, horizon=25, penalty_coef=0.5, seed=0))
    agent = SAC("MlpPolicy", venv, learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[16]), seed=0)
    agent.learn(300)
    assert agent.num_timesteps >= 300
    assert agent.replay_buffer.timeouts.sum() > 0  # truncations stored as timeouts, not terminations
    assert agent.replay_buffer.dones.sum() == agent.replay_buffer.timeouts.sum()
    assert len(agent.ep_info_buffer) > 0  # VecMonitor episode statistics


def test_evaluate_in_model_matches_real_return_for_a_simple_policy(pendulum_model):
    """Zero torque from the real env's initial states: the model's 30-step return tracks the real one."""

    class ZeroTorque:
        def predict(self, obs, deterministic=True):
            return np.zeros((len(obs), 1), dtype=np.float32), None

    env = gym.make(PENDULUM)
    starts, real = [], []
    for i in range(8):
        obs, _ = env.reset(seed=100 + i)
        starts.append(obs)
        total = 0.0
        for _ in range(30):
            obs, reward, *_ = env.step(np.zeros(1, np.float32))
            total += reward
        real.append(total)
    venv = ModelVecEnv(pendulum_model, np.asarray(starts), num_envs=8, horizon=30, observation_space=env.observation_space,
                       action_space=env.action_space, task=PENDULUM, propagation="mean", deterministic=True)
    pred = evaluate_in_model(ZeroTorque(), venv, start_states=np.asarray(starts))
    assert pred["mean_length"] == 30 and pred["n_episodes"] == 8
    assert abs(pred["mean_return"] - np.mean(real)) < 0.1 * abs(np.mean(real)), (pred, np.mean(real))


def real_return(agent, n_episodes: int = 20, base_seed: int = 1000) -> float:
    env = gym.make(PENDULUM)
    env.action_space.seed(base_seed)
    returns = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=base_seed + i)
        done, total = False, 0.0
        while not done:
            action = env.action_space.sample() if agent is None else agent.predict(obs, deterministic=True)[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def test_ppo_in_a_model_learned_from_random_data_beats_random(pendulum_model, pendulum_data):
    """PPO trained only in imagination (20k imagined steps, ~10 s) on a model of random Pendulum data."""
    venv = pendulum_env(pendulum_model, pendulum_data, num_envs=32, horizon=50, seed=0)
    agent = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=10, gamma=0.9, gae_lambda=0.95,
                learning_rate=3e-3, use_sde=True, sde_sample_freq=4, policy_kwargs=dict(net_arch=[64, 64]), seed=0)
    agent.learn(20_480)
    random_return = real_return(None)
    ppo_return = real_return(agent)
    # measured (20 real episodes, reset seeds 1000-1019): random -1250; PPO -190 with seed 0, and -217, -289, -204 with
    # seeds 1, 2, 3 (data, model and PPO all reseeded)
    assert ppo_return > random_return + 500, (ppo_return, random_return)
