"""The history (window) dynamics model: ``EnsembleDynamicsModel(history_length=k)`` on HistoryObservation windows."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_mbrl import MBPO, PETS, DynaDQN
from sb3_mbrl.common.envs import HistoryObservation, MaskVelocityObservation
from sb3_mbrl.common.model_gradients import reparameterized_step
from sb3_mbrl.common.models import EnsembleDynamicsModel

TINY = dict(n_members=3, n_elites=2, hidden_sizes=(32, 32))


def masked_pendulum(k: int = 2) -> gym.Env:
    return HistoryObservation(MaskVelocityObservation(gym.make("Pendulum-v1")), history_length=k)


def collect(env: gym.Env, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Uniform random actions; actions as the env takes them (env units)."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {"obs": [], "act": [], "next_obs": [], "rew": []}
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        act = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        nxt, rew, term, trunc, _ = env.step(act)
        for key, value in zip(rows, (obs, act, nxt, rew), strict=True):
            rows[key].append(value)
        obs = env.reset()[0] if term or trunc else nxt
    return {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}


def test_wrong_window_size_is_refused_with_the_fix():
    env = MaskVelocityObservation(gym.make("Pendulum-v1"))  # 2 numbers: not a window of 2 frames and 1 action
    with pytest.raises(ValueError, match=r"not a window of 2 frames and 1 actions.*HistoryObservation\(env, history_length=2"):
        EnsembleDynamicsModel(env.observation_space, env.action_space, history_length=2, **TINY)
    with pytest.raises(ValueError, match="history_length must be an integer >= 1"):
        EnsembleDynamicsModel(env.observation_space, env.action_space, history_length=0, **TINY)
    window = masked_pendulum(3)
    model = EnsembleDynamicsModel(window.observation_space, window.action_space, history_length=3, **TINY)
    assert (model.frame_dim, model.delta_dim, model.target_dim) == (2, 2, 3)  # the newest frame's change + reward
    assert model.in_dim == 8 + 4 + 1  # the window (3 frames, 2 actions), its 2 frame differences, the action
    obs = th.arange(8, dtype=th.float32)[None]
    assert th.equal(model.obs_preprocess(obs)[0, 8:], th.full((4,), 2.0))  # frames 0-1, 2-3, 4-5: differences of 2
    no_actions = HistoryObservation(MaskVelocityObservation(gym.make("Pendulum-v1")), 3, include_actions=False)
    model = EnsembleDynamicsModel(no_actions.observation_space, no_actions.action_space, history_length=3,
                                  history_actions=False, **TINY)
    assert model.frame_dim == 2


@pytest.mark.parametrize("rescaled", [False, True])
def test_imagined_windows_are_windows(rescaled):
    """The older frames are the input's, shifted; the action is appended in the env's units (clipped) as the wrapper
    appends it; fitting on windows gives the real windows' targets."""
    env = masked_pendulum(3)
    data = collect(env, 600)
    model = EnsembleDynamicsModel(env.observation_space, env.action_space, history_length=3,
                                  actions_rescaled=rescaled, device="cpu", **TINY)
    act = data["act"] / 2.0 if rescaled else data["act"]  # SB3's rescaling of Pendulum's [-2, 2] to [-1, 1]
    model.fit(data["obs"], act, data["next_obs"], data["rew"], max_epochs=2)
    obs = th.as_tensor(data["obs"][:50])
    big = th.full((50, 1), 3.0)  # out of bounds: clipped as the wrapper clips
    for action, expected in ((th.as_tensor(act[:50]), th.as_tensor(data["act"][:50])), (big, th.full((50, 1), 2.0))):
        out = model.sample(obs, action, generator=th.Generator().manual_seed(0))
        assert th.equal(out.next_obs[:, :4], obs[:, 2:6])  # frames 2 and 3 become frames 1 and 2, copied exactly
        assert th.equal(out.next_obs[:, 6:7], obs[:, 7:8])  # the older action moves left
        if rescaled or action is not big:
            assert th.allclose(out.next_obs[:, 7:8], expected)  # the newest action, in env units
        else:
            assert th.allclose(out.next_obs[:, 7:8], th.full((50, 1), 2.0))  # env-unit input, clipped
    # the model's targets on real rows are the newest frame's change: the next real window is reproduced exactly
    real = model.next_obs_of(obs, th.as_tensor(act[:50]), th.as_tensor(data["next_obs"][:50, 4:6] - data["obs"][:50, 4:6]))
    assert th.allclose(real, th.as_tensor(data["next_obs"][:50]), atol=1e-6)


def test_history_model_beats_the_frame_stacked_model_open_loop():
    """On velocity-masked Pendulum (window of 2 frames and the action), the history model's 10-step open-loop error
    is below that of the same ensemble predicting the whole frame-stacked observation, and its frame differences
    cut it by more than half again."""
    th.manual_seed(0)
    env = masked_pendulum(2)
    data = collect(env, 3000)
    test = collect(env, 1000, seed=1)
    errors = {}
    for name, kwargs in (("stacked", dict(history_length=1)), ("window", dict(history_length=2)),
                         ("no differences", dict(history_length=2, history_differences=False))):
        th.manual_seed(0)
        model = EnsembleDynamicsModel(env.observation_space, env.action_space, n_members=3, n_elites=2,
                                      hidden_sizes=(64, 64), device="cpu", **kwargs)
        model.fit(data["obs"], data["act"], data["next_obs"], data["rew"], max_epochs=200, patience=20,
                  generator=th.Generator().manual_seed(0))
        starts = np.arange(0, 990, 11)
        starts = starts[(starts % 200) < 190]  # windows inside one episode (200 steps)
        state = th.as_tensor(test["obs"][starts])
        for h in range(10):
            state = model.sample(state, th.as_tensor(test["act"][starts + h]), propagation="mean").next_obs
        errors[name] = float(np.abs(state.numpy()[:, 2:4] - test["next_obs"][starts + 9, 2:4]).mean())
    # measured (mean |error| of (cos, sin) after 10 steps; torch seeds 0 / 1): 0.53 / 0.57 for the frame-stacked
    # one-step model, 0.37 / 0.34 for the history model without its frame differences, 0.11 / 0.11 with them
    assert errors["no differences"] < 0.85 * errors["stacked"], errors
    assert errors["window"] < 0.5 * errors["no differences"], errors


def test_multi_step_fit_and_reparameterized_step_follow_the_window():
    env = masked_pendulum(2)
    data = collect(env, 400)
    dones = np.zeros(400, dtype=bool)
    dones[199::200] = True
    model = EnsembleDynamicsModel(env.observation_space, env.action_space, history_length=2, device="cpu", **TINY)
    successors = np.where(dones, -1, np.arange(1, 401))
    successors[-1] = -1
    metrics = model.fit(data["obs"], data["act"], data["next_obs"], data["rew"], max_epochs=2, multi_step=3,
                        successors=successors)
    assert np.isfinite(metrics["holdout_mse"]) and metrics["window_steps"] > 1.5
    obs = th.as_tensor(data["obs"][:8])
    action = th.zeros(8, 1, requires_grad=True)
    step = reparameterized_step(model, obs, action)
    assert th.equal(step.next_obs[:, :2].detach(), obs[:, 2:4])
    step.reward.sum().backward()
    assert action.grad is not None and th.isfinite(action.grad).all()


def test_mbpo_and_pets_with_a_history_model_learn_save_and_load(tmp_path):
    env = masked_pendulum(2)
    agent = MBPO("MlpPolicy", env, learning_starts=100, model_train_freq=100, rollouts_per_step=10, seed=0,
                 imagined_n_steps=1,
                 model_kwargs=dict(history_length=2, **TINY), model_fit_kwargs=dict(max_epochs=2),
                 policy_kwargs=dict(net_arch=[32, 32]), device="cpu")
    assert agent.dynamics_model.history_length == 2 and agent.dynamics_model.actions_rescaled
    agent.learn(250)
    pool = agent.replay_buffer.imagined  # imagined rows are windows: their older frame is the start's newer one
    n = pool.size
    assert n > 0
    assert np.array_equal(pool.next_observations[:n, :2], pool.observations[:n, 2:4])
    assert np.all(np.abs(pool.next_observations[:n, 4]) <= 2.0 + 1e-6)  # actions in env units
    assert np.abs(pool.next_observations[:n, 4]).max() > 1.0  # ... not the buffer's [-1, 1]
    agent.save(tmp_path / "mbpo")
    loaded = MBPO.load(tmp_path / "mbpo", env=env, device="cpu")
    assert loaded.dynamics_model.history_length == 2 and loaded.dynamics_model.actions_rescaled
    obs = th.as_tensor(agent.replay_buffer.observations[:5, 0])
    act = th.zeros(5, 1)
    for a, b in ((agent, loaded),):
        x, y = (m.dynamics_model.sample(obs, act, propagation="mean").next_obs for m in (a, b))
        assert th.equal(x, y)

    pets = PETS("MPCPolicy", env, learning_starts=200, model_train_freq=-1, horizon=5, planner_kwargs=dict(population_size=20,
                iterations=1), n_particles=2, model_kwargs=dict(history_length=2, **TINY),
                model_fit_kwargs=dict(max_epochs=2), seed=0, device="cpu")
    assert not pets.policy.dynamics_model.actions_rescaled  # PETS plans in the env's units
    pets.learn(220)
    assert pets.policy.dynamics_model.history_length == 2


def test_dyna_dqn_with_a_history_model_on_masked_cartpole():
    env = HistoryObservation(MaskVelocityObservation(gym.make("CartPole-v1")), history_length=2)
    assert isinstance(env.action_space, spaces.Discrete)
    agent = DynaDQN("MlpPolicy", env, learning_starts=100, train_freq=50, gradient_steps=10, model_train_freq=100,
                    rollouts_per_step=5, learn_termination=True, imagined_n_steps=1,
                    model_kwargs=dict(history_length=2, **TINY), model_fit_kwargs=dict(max_epochs=2),
                    policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")
    agent.learn(300)
    pool = agent.replay_buffer.imagined
    n = pool.size
    assert n > 0
    assert np.array_equal(pool.next_observations[:n, :2], pool.observations[:n, 2:4])
    one_hot = pool.next_observations[:n, 4:6]  # the wrapper's one-hot action
    assert np.all(one_hot.sum(axis=1) == 1.0)


def test_known_task_functions_are_not_applied_to_reshaped_observations():
    """CartPole's known termination reads (x, x_dot, theta, theta_dot): on a velocity-masked window it would read the
    wrong entries, so the agents fall back to the learned head (PETS to no known reward)."""
    from sb3_mbrl.common import tasks

    plain = gym.make("CartPole-v1")
    window = HistoryObservation(MaskVelocityObservation(gym.make("CartPole-v1")), history_length=2)
    assert tasks.get_termination_fn(plain) is not None and tasks.get_termination_fn(window) is None
    assert tasks.observation_is_reshaped(window) and not tasks.observation_is_reshaped(plain)
    agent = DynaDQN("MlpPolicy", window, model_kwargs=dict(history_length=2, **TINY), device="cpu")
    assert agent.learn_termination and agent.termination_source == "the learned termination head"
    agent = DynaDQN("MlpPolicy", "CartPole-v1", model_kwargs=TINY, device="cpu")
    assert not agent.learn_termination and "known termination function of CartPole" in agent.termination_source
    pendulum = masked_pendulum(2)
    assert tasks.get_reward_fn(pendulum) is None and tasks.get_reward_fn(gym.make("Pendulum-v1")) is not None
    # a function that reads no entry still applies: Pendulum never terminates, whatever the wrapper
    assert tasks.get_termination_fn(pendulum) is tasks.no_termination
    mbpo = MBPO("MlpPolicy", pendulum, model_kwargs=TINY, device="cpu")
    assert not mbpo.learn_termination and mbpo.termination_source == (
        "the known termination function of Pendulum (reshaped observations)"
    )
    pets = PETS("MPCPolicy", pendulum, model_kwargs=TINY, device="cpu")
    assert pets.reward_source == "the learned reward"


def test_agents_detect_the_window_of_their_env():
    """An env wrapped in HistoryObservation gets the history model unless the user sets history_length; a wrapper that
    changes the observation after the window turns the detection off."""
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_mbrl.common.envs import history_layout

    env = masked_pendulum(3)
    assert history_layout(env) == (3, True) and history_layout(gym.make("Pendulum-v1")) is None
    assert MBPO("MlpPolicy", env, model_kwargs=TINY, device="cpu").dynamics_model.history_length == 3
    stacked = MBPO("MlpPolicy", env, model_kwargs=dict(history_length=1, **TINY), device="cpu")
    assert stacked.dynamics_model.history_length == 1  # the one-step model of the whole window, on request
    assert PETS("MPCPolicy", env, model_kwargs=TINY, device="cpu").policy.dynamics_model.history_length == 3
    vec = make_vec_env(lambda: HistoryObservation(MaskVelocityObservation(gym.make("CartPole-v1")), 2), n_envs=2)
    assert DynaDQN("MlpPolicy", vec, model_kwargs=TINY, device="cpu").dynamics_model.history_length == 2
    no_actions = HistoryObservation(MaskVelocityObservation(gym.make("Pendulum-v1")), 2, include_actions=False)
    model = MBPO("MlpPolicy", no_actions, model_kwargs=TINY, device="cpu").dynamics_model
    assert (model.history_length, model.history_actions) == (2, False)
    rewrapped = gym.wrappers.FlattenObservation(gym.wrappers.FrameStackObservation(masked_pendulum(2), 2))
    assert history_layout(rewrapped) is None
    assert MBPO("MlpPolicy", rewrapped, model_kwargs=TINY, device="cpu").dynamics_model.history_length == 1


def test_agents_get_the_frame_differences_of_a_window():
    """On a HistoryObservation window the agent's networks read the window and its frame differences
    (HistoryFeaturesExtractor) unless the user chose an extractor; other envs keep SB3's FlattenExtractor."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from sb3_mbrl.common.torch_layers import HistoryFeaturesExtractor, with_history_features

    env = masked_pendulum(3)  # [o1, o2, o3, a1, a2], frames of 2
    extractor = HistoryFeaturesExtractor(env.observation_space, history_length=3, frame_dim=2)
    window = th.tensor([[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 0.5, -0.5]])
    expected = th.tensor([[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 0.5, -0.5, 3.0, 6.0, 12.0, 24.0]])
    assert extractor.features_dim == 12 and th.equal(extractor(window), expected)
    with pytest.raises(ValueError, match="does not fit the observation of size 8"):
        HistoryFeaturesExtractor(env.observation_space, history_length=3, frame_dim=3)

    agent = MBPO("MlpPolicy", env, model_kwargs=TINY, policy_kwargs=dict(net_arch=[16]), device="cpu")
    for net in (agent.policy.actor, agent.policy.critic):
        assert isinstance(net.features_extractor, HistoryFeaturesExtractor) and net.features_extractor.frame_dim == 2
    raw = MBPO("MlpPolicy", env, model_kwargs=TINY, policy_kwargs=dict(features_extractor_class=FlattenExtractor),
               device="cpu")
    assert isinstance(raw.policy.actor.features_extractor, FlattenExtractor)  # the user's choice wins
    plain = MBPO("MlpPolicy", "Pendulum-v1", model_kwargs=TINY, device="cpu")
    assert isinstance(plain.policy.actor.features_extractor, FlattenExtractor)
    # Discrete actions (one-hot in the window) and a VecEnv: CartPole frames of 4 behind a window of 2
    vec = make_vec_env(lambda: HistoryObservation(gym.make("CartPole-v1"), 2), n_envs=2)
    dqn = DynaDQN("MlpPolicy", vec, model_kwargs=TINY, policy_kwargs=dict(net_arch=[16]), device="cpu")
    assert dqn.policy.q_net.features_extractor.frame_dim == 4 and dqn.policy.q_net.features_dim == 2 * 4 + 2 + 4
    assert with_history_features(None, gym.make("Pendulum-v1")) == {}


def test_a_window_agent_saves_loads_and_keeps_learning(tmp_path):
    from sb3_mbrl.common.torch_layers import HistoryFeaturesExtractor

    env = masked_pendulum(2)
    agent = MBPO("MlpPolicy", env, learning_starts=50, model_train_freq=50, rollouts_per_step=5, gradient_steps=1,
                 model_kwargs=TINY, model_fit_kwargs=dict(max_epochs=1), policy_kwargs=dict(net_arch=[16]), seed=0,
                 device="cpu")
    agent.learn(80)
    agent.save(tmp_path / "window_agent")
    loaded = MBPO.load(tmp_path / "window_agent", env=env, device="cpu")
    assert isinstance(loaded.policy.actor.features_extractor, HistoryFeaturesExtractor)
    obs = agent.replay_buffer.observations[:4, 0]
    assert np.array_equal(agent.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == 100
