"""Tests of the three MBPO blocks: augmented replay buffer, model-learning and imagination callbacks."""

import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize

from sb3_mbrl import (
    MBPO,
    DynamicsModelSaveMixin,
    EnsembleDynamicsModel,
    ImaginationCallback,
    ModelAugmentedReplayBuffer,
    ModelBasedState,
    ModelLearningCallback,
    tasks,
)
from sb3_mbrl.common.buffers import flatten_replay_buffer
from sb3_mbrl.common.callbacks import rollout_length

OBS = spaces.Box(-10, 10, (3,), np.float32)
ACT = spaces.Box(-1, 1, (1,), np.float32)

TINY = dict(
    learning_starts=100,
    gradient_steps=1,
    batch_size=32,
    policy_kwargs=dict(net_arch=[16]),
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
    model_train_freq=100,
    rollouts_per_step=4,
    epoch_length=100,
)


def fill(buffer: ReplayBuffer, n: int, reward: float = 1.0, n_envs: int = 1) -> None:
    for i in range(n):
        obs = np.full((n_envs, 3), i, np.float32)
        buffer.add(obs, obs + 1, np.zeros((n_envs, 1), np.float32), np.full(n_envs, reward), np.zeros(n_envs), [{}] * n_envs)


def imagined(n: int, reward: float = -5.0):
    obs = np.random.randn(n, 3).astype(np.float32)
    return obs, np.zeros((n, 1), np.float32), obs + 1, np.full(n, reward, np.float32), np.zeros(n, np.float32)


@pytest.mark.parametrize("real_ratio", [0.05, 0.25, 0.5, 1.0])
def test_exact_real_imagined_ratio(real_ratio):
    buffer = ModelAugmentedReplayBuffer(1000, OBS, ACT, device="cpu", real_ratio=real_ratio, model_buffer_size=500)
    fill(buffer, 200, reward=1.0)
    # all real before any imagined data exists
    assert th.all(buffer.sample(64).rewards == 1.0)
    buffer.add_imagined(*imagined(300))
    for batch_size in (64, 100, 256):
        rewards = buffer.sample(batch_size).rewards.flatten()
        assert len(rewards) == batch_size
        assert int((rewards == 1.0).sum()) == int(round(real_ratio * batch_size))
        assert int((rewards == -5.0).sum()) == batch_size - int(round(real_ratio * batch_size))


def test_imagined_pool_capacity_and_resize():
    buffer = ModelAugmentedReplayBuffer(100, OBS, ACT, device="cpu", model_buffer_size=50)
    for _ in range(7):
        buffer.add_imagined(*imagined(23))
    assert buffer.imagined_size == 50
    obs, act, nxt, rew, done = imagined(30)
    rew = np.arange(30, dtype=np.float32)
    buffer.add_imagined(obs, act, nxt, rew, done)
    buffer.resize_imagined(10)  # keeps the newest
    assert buffer.imagined_size == 10 and buffer.imagined.capacity == 10
    assert sorted(buffer.imagined.rewards.tolist()) == list(range(20, 30))
    buffer.resize_imagined(40)
    assert buffer.imagined_size == 10
    buffer.add_imagined(*imagined(1000))  # a batch larger than the pool keeps its newest rows
    assert buffer.imagined_size == 40


def test_buffer_multi_env_and_vecnormalize():
    buffer = ModelAugmentedReplayBuffer(50, OBS, ACT, device="cpu", n_envs=2, real_ratio=0.5, model_buffer_size=20)
    fill(buffer, 10, n_envs=2)
    data = buffer.real_transitions()
    assert data["obs"].shape == (20, 3) and data["terminations"].shape == (20,)
    assert buffer.real_size() == 20
    venv = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1), norm_obs=True, norm_reward=False)
    venv.obs_rms.mean = np.full(3, 2.0)
    venv.obs_rms.var = np.full(3, 4.0)
    obs, act, nxt, rew, done = imagined(20)
    obs[:] = 4.0
    buffer.add_imagined(obs, act, nxt, rew, done)
    batch = buffer.sample(10, env=venv)
    imagined_rows = batch.rewards.flatten() == -5.0
    assert th.allclose(batch.observations[imagined_rows], th.full((5, 3), 1.0), atol=1e-3)  # (4 - 2) / 2


def test_flatten_replay_buffer_rows_terminations_and_copies():
    buffer = ReplayBuffer(8, OBS, ACT, device="cpu", n_envs=2, handle_timeout_termination=True)  # 4 slots of 2 envs
    for i in range(3):
        obs = np.array([[i, 0, 0], [i, 1, 0]], np.float32)
        infos = [{"TimeLimit.truncated": i == 2}, {}]
        buffer.add(obs, obs + 1, np.full((2, 1), i, np.float32), np.array([i, -i]), np.array([i == 2, i == 1]), infos)
    data = flatten_replay_buffer(buffer)
    assert data["obs"].shape == (6, 3) and data["actions"].shape == (6, 1) and data["rewards"].shape == (6,)
    assert data["obs"][:, :2].tolist() == [[0, 0], [0, 1], [1, 0], [1, 1], [2, 0], [2, 1]]  # slot i, env e: i * 2 + e
    assert data["rewards"].tolist() == [0, 0, 1, -1, 2, -2]
    assert data["terminations"].tolist() == [0, 0, 0, 1, 0, 0]  # env 0's done at slot 2 is a time-limit truncation
    assert np.array_equal(data["next_obs"], data["obs"] + 1)
    assert np.shares_memory(data["obs"], buffer.observations)  # views where no copy is needed
    copies = flatten_replay_buffer(buffer, copy=True)
    assert not any(np.shares_memory(copies[k], getattr(buffer, a)) for k, a in
                   (("obs", "observations"), ("actions", "actions"), ("next_obs", "next_observations"),
                    ("rewards", "rewards")))
    for key, value in data.items():
        assert np.array_equal(value, copies[key]), key
    real = ModelAugmentedReplayBuffer(4, OBS, ACT, device="cpu", n_envs=2)
    fill(real, 3, n_envs=2)
    expected = flatten_replay_buffer(real)
    for key, value in real.real_transitions().items():
        assert np.array_equal(value, expected[key]), key


def test_model_based_state_takes_over_the_attributes_of_earlier_versions():
    class Saved:  # an agent loaded from a file of an earlier version: the counters were attributes of their own
        def __init__(self):
            self._n_model_fits, self._model_fit_failures, self._last_model_fit_step = 4, 1, 500
            self._model_fit_interval, self._model_dropped_batches = 100, 2

    agent = Saved()
    peeked = ModelBasedState.of(agent, attach=False)
    assert peeked == ModelBasedState(4, 1, 500, 100, 2) and "model_based_state" not in vars(agent)
    assert vars(agent)["_n_model_fits"] == 4  # left as it was
    state = ModelBasedState.of(agent)
    assert state == peeked and agent.model_based_state is state and set(vars(agent)) == {"model_based_state"}
    assert ModelBasedState.of(agent) is state
    fresh = object.__new__(Saved)
    assert ModelBasedState.of(fresh, attach=False) == ModelBasedState() and not vars(fresh)


def test_buffer_rejects_optimize_memory():
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        ModelAugmentedReplayBuffer(10, OBS, ACT, optimize_memory_usage=True, handle_timeout_termination=False)


def test_rollout_length_schedule():
    schedule = (20, 100, 1, 15)
    assert rollout_length(schedule, 0) == 1
    assert rollout_length(schedule, 20) == 1
    assert rollout_length(schedule, 60) == 8
    assert rollout_length(schedule, 100) == 15
    assert rollout_length(schedule, 500) == 15
    assert rollout_length((1, 1, 3, 3), 0) == 3
    with pytest.raises(ValueError, match="epoch_min"):
        rollout_length((1, 2, 3), 0)


def test_no_imagined_data_before_first_fit_then_bounded():
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    model.learn(99)
    assert model.replay_buffer.imagined_size == 0 and model.model_based_state.n_fits == 0
    model.learn(1, reset_num_timesteps=False)  # SB3 adds num_timesteps: runs to step 100
    assert model.model_based_state.n_fits == 1
    assert model.replay_buffer.imagined_size == TINY["rollouts_per_step"] * TINY["model_train_freq"]
    model.learn(400, reset_num_timesteps=False)
    capacity = TINY["rollouts_per_step"] * TINY["epoch_length"] * 1 * 1
    assert model.replay_buffer.imagined_size <= capacity
    assert model.replay_buffer.imagined.capacity == capacity
    assert model.model_based_state.n_fits == 5


@pytest.mark.parametrize("always_terminate", [True, False])
def test_termination_stops_rollouts(always_terminate):
    def termination_fn(obs, action, next_obs):
        return th.full(obs.shape[:1], always_terminate, dtype=th.bool)

    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, termination_fn=termination_fn,
                 **{**TINY, "rollout_schedule": (1, 1, 4, 4)})
    assert model.termination_source == "the user termination_fn"
    model.learn(100)
    n_rollouts = TINY["rollouts_per_step"] * TINY["model_train_freq"]
    expected = n_rollouts if always_terminate else 4 * n_rollouts
    assert model.replay_buffer.imagined_size == expected
    assert bool(np.all(model.replay_buffer.imagined.dones[:expected] == float(always_terminate)))


def test_termination_source_resolution():
    assert MBPO("MlpPolicy", "Pendulum-v1", **TINY).termination_source == "the known termination function of Pendulum"
    assert not MBPO("MlpPolicy", "Pendulum-v1", **TINY).dynamics_model.learn_termination
    env = gym.wrappers.TimeLimit(gym.make("Pendulum-v1").unwrapped, 200)
    env.unwrapped.spec = None
    model = MBPO("MlpPolicy", env, **TINY)
    assert model.termination_source == "the learned termination head"
    assert model.dynamics_model.learn_termination


def test_nan_imagination_dropped_and_logged():
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    model.learn(100)
    size = model.replay_buffer.imagined_size
    with th.no_grad():
        model.dynamics_model.net.layers[-1].bias.fill_(float("nan"))
    callback = ImaginationCallback(rollouts_per_step=4, epoch_length=100)
    callback.init_callback(model)
    with pytest.warns(UserWarning, match="Dropped an imagined rollout batch"):
        added = callback.imagine(50)
    assert added == 0 and model.replay_buffer.imagined_size == size
    assert model.logger.name_to_value["model/dropped_batches"] == 1
    assert np.isfinite(model.replay_buffer.imagined.next_observations).all()


def test_model_learning_callback_logs_metrics(tmp_path):
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    logger = Logger(folder=None, output_formats=[])
    model.set_logger(logger)
    model.learn(100)
    for key in ("model/holdout_mse", "model/train_loss", "model/epochs", "model/rollout_length",
                "model/imagined_size", "model/real_size"):
        assert key in logger.name_to_value or key in logger.name_to_count, key


def test_clear_errors():
    with pytest.raises(ValueError, match="ModelAugmentedReplayBuffer"):
        MBPO("MlpPolicy", "Pendulum-v1", replay_buffer_class=ReplayBuffer)
    sac = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, policy_kwargs=dict(net_arch=[8]))
    with pytest.raises(ValueError, match="dynamics_model"):
        sac.learn(20, callback=ModelLearningCallback(model_train_freq=10))
    sac.dynamics_model = EnsembleDynamicsModel(sac.observation_space, sac.action_space, 2, 1, (8,))
    with pytest.raises(ValueError, match="replay_buffer_class=ModelAugmentedReplayBuffer"):
        sac.learn(20, callback=ModelLearningCallback(model_train_freq=10))
    with pytest.raises(ValueError, match="DynaDQN"):
        MBPO("MlpPolicy", "CartPole-v1")  # SAC: Box actions only


def test_blocks_attached_to_td3_train_it():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    td3 = TD3("MlpPolicy", env, learning_starts=100, gradient_steps=2, batch_size=64, policy_kwargs=dict(net_arch=[32]),
              replay_buffer_class=ModelAugmentedReplayBuffer,
              replay_buffer_kwargs=dict(real_ratio=0.25, model_buffer_size=1000), seed=0)
    td3.dynamics_model = EnsembleDynamicsModel(env.observation_space, env.action_space, n_members=3, n_elites=2,
                                               hidden_sizes=(32,))
    callbacks = [
        ModelLearningCallback(model_train_freq=100, fit_kwargs=dict(max_epochs=3)),
        ImaginationCallback(rollouts_per_step=2, rollout_schedule=(1, 1, 2, 2), epoch_length=100),
    ]
    before = [p.clone() for p in td3.critic.parameters()]
    td3.learn(400, callback=callbacks)
    assert td3.model_based_state.n_fits >= 3
    assert td3.replay_buffer.imagined_size > 0
    assert td3._n_updates > 0
    assert any(not th.equal(a, b) for a, b in zip(before, td3.critic.parameters(), strict=True))
    batch = td3.replay_buffer.sample(100)
    # imagined rows: actions come from TD3's deterministic actor, so they are inside [-1, 1] and not stored in the
    # real buffer; count them by matching against the pool contents
    pool_obs = td3.replay_buffer.imagined.observations[: td3.replay_buffer.imagined_size]
    matches = (batch.observations.numpy()[:, None, :] == pool_obs[None]).all(-1).any(-1)
    assert matches.sum() >= 75 - 5  # 75 imagined rows (ties with real rows are negligible)


class TD3WithModel(DynamicsModelSaveMixin, TD3):
    pass


def test_hand_attached_model_saved_as_state_dicts_and_continues(tmp_path):
    td3 = TD3WithModel("MlpPolicy", "Pendulum-v1", learning_starts=100, gradient_steps=1, batch_size=32,
                       policy_kwargs=dict(net_arch=[16]), replay_buffer_class=ModelAugmentedReplayBuffer,
                       replay_buffer_kwargs=dict(real_ratio=0.5), seed=0)
    td3.dynamics_model = EnsembleDynamicsModel(td3.observation_space, td3.action_space, n_members=3, n_elites=2,
                                               hidden_sizes=(16,), reward_fn=tasks.pendulum_reward)
    callbacks = [ModelLearningCallback(model_train_freq=100, fit_kwargs=dict(max_epochs=2)),
                 ImaginationCallback(rollouts_per_step=2, rollout_schedule=(1, 1, 1, 1), epoch_length=100)]
    td3.learn(200, callback=callbacks)
    td3.save(tmp_path / "td3")
    with zipfile.ZipFile(tmp_path / "td3.zip") as archive:
        assert {"dynamics_model.pth", "dynamics_model.optimizer.pth"} <= set(archive.namelist())
        data = archive.read("data").decode()
    assert '"dynamics_model"' not in data  # not cloudpickled into the JSON data
    loaded = TD3WithModel.load(tmp_path / "td3", env=gym.make("Pendulum-v1"))
    # the fit schedule the first callback attached (fits at steps 100 and 200) travels with the agent
    assert loaded.model_based_state == td3.model_based_state == ModelBasedState(2, 0, 200, 100, 0)
    old, new = td3.dynamics_model, loaded.dynamics_model
    assert (new.n_members, new.n_elites, new.reward_fn) == (3, 2, tasks.pendulum_reward)
    assert th.equal(new.elite_idx, old.elite_idx)
    for (name, a), (_, b) in zip(old.state_dict().items(), new.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    assert new.optimizer.state_dict()["state"].keys() == old.optimizer.state_dict()["state"].keys()
    loaded.learn(100, callback=[ModelLearningCallback(model_train_freq=50, fit_kwargs=dict(max_epochs=1))],
                 reset_num_timesteps=False)
    assert loaded.num_timesteps == 300
    assert loaded.model_based_state == ModelBasedState(4, 0, 300, 50, 0)  # fits at 250 and 300, not at once at 201
    # without a model attached, the mixin saves and loads as the host does
    bare = TD3WithModel("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8]))
    bare.save(tmp_path / "bare")
    assert not hasattr(TD3WithModel.load(tmp_path / "bare"), "dynamics_model")


def _rollout_chunks(rng: np.random.Generator, n: int, k: int):
    """Random rollouts of up to k steps in the layout ImaginationCallback builds (rows alive at step t, in order)."""
    obs = rng.normal(size=(n, k + 1, 3)).astype(np.float32)
    rewards = rng.normal(size=(n, k)).astype(np.float32)
    done_at = np.where(rng.random(n) < 0.5, rng.integers(0, k, n), k)  # step of termination (k: none)
    chunks, alive = [], np.arange(n)
    for t in range(k):
        alive = alive[done_at[alive] >= t]
        done = (done_at[alive] == t).astype(np.float32)
        chunks.append((obs[alive, t], np.zeros((len(alive), 1), np.float32), obs[alive, t + 1], rewards[alive, t], done))
    return chunks, obs, rewards, done_at


@pytest.mark.parametrize("n_steps", [2, 3, 10])
def test_imagined_n_step_rows_match_brute_force(n_steps):
    gamma, k = 0.9, 5
    chunks, obs, rewards, done_at = _rollout_chunks(np.random.default_rng(0), 40, k)
    rows = ImaginationCallback(n_steps=n_steps)._n_step_rows(chunks, gamma)
    assert [len(r[0]) for r in rows] == [len(c[0]) for c in chunks]
    for t, (o, _, next_o, ret, done, discount) in enumerate(rows):
        ids = [i for i in range(len(obs)) if done_at[i] >= t]
        for row, i in enumerate(ids):
            last = min(t + n_steps, k, done_at[i] + 1)  # steps t .. last - 1 are summed
            expected = sum(gamma ** (j - t) * rewards[i, j] for j in range(t, last))
            assert np.allclose(o[row], obs[i, t])
            assert np.isclose(ret[row], expected, atol=1e-5)
            assert np.allclose(next_o[row], obs[i, last])
            assert done[row] == float(done_at[i] < last)
            assert np.isclose(discount[row], gamma ** (last - t))


def test_buffer_n_step_discounts():
    buffer = ModelAugmentedReplayBuffer(1000, OBS, ACT, device="cpu", real_ratio=0.5, model_buffer_size=500)
    fill(buffer, 200, reward=1.0)
    obs, actions, next_obs, rewards, dones = imagined(100)
    with pytest.raises(ValueError, match="gamma"):
        buffer.add_imagined(obs, actions, next_obs, rewards, dones, discounts=np.full(100, 0.5, np.float32))
    buffer.add_imagined(obs, actions, next_obs, rewards, dones)  # one-step rows: SB3's batches without discounts
    assert buffer.sample(64).discounts is None
    buffer.gamma = 0.99
    buffer.add_imagined(obs, actions, next_obs, rewards, dones, discounts=np.full(100, 0.5, np.float32))
    batch = buffer.sample(256)
    real = batch.rewards.flatten() == 1.0
    assert th.allclose(batch.discounts.flatten()[real], th.tensor(0.99))
    # imagined rows: their own discount, or gamma for the one-step rows added before
    assert set(np.round(batch.discounts.flatten()[~real].double().numpy(), 4)) == {0.5, 0.99}
    buffer.resize_imagined(150)  # the newest 150 rows survive a resize with their discounts (oldest first)
    assert buffer.imagined_size == 150
    assert np.isnan(buffer.imagined.discounts[:50]).all() and np.allclose(buffer.imagined.discounts[50:150], 0.5)
    # buffers pickled before the option load with one-step rows
    state = buffer.__dict__.copy()
    for key in ("gamma", "_n_step_imagined"):
        state.pop(key)
    state["imagined"].__dict__.pop("discounts")
    restored = ModelAugmentedReplayBuffer.__new__(ModelAugmentedReplayBuffer)
    restored.__setstate__(state)
    restored.imagined.__setstate__(state["imagined"].__dict__.copy())
    assert restored.gamma is None and np.isnan(restored.imagined.discounts).all()


def test_mbpo_imagined_n_steps_reach_sac_batches():
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, imagined_n_steps=3, **{**TINY, "rollout_schedule": (0, 1, 3, 3)})
    model.learn(100)
    buffer = model.replay_buffer
    size = buffer.imagined_size
    assert size == 3 * TINY["rollouts_per_step"] * TINY["model_train_freq"]  # Pendulum never terminates
    discounts = buffer.imagined.discounts[:size]
    gamma = model.gamma
    assert np.allclose(np.sort(np.unique(np.round(discounts, 6))), np.round([gamma**3, gamma**2, gamma], 6))
    assert buffer.sample(32).discounts is not None
    with pytest.raises(ValueError, match="imagined_n_steps"):
        MBPO("MlpPolicy", "Pendulum-v1", imagined_n_steps=0, **TINY)


def test_dqn_targets_use_the_imagined_discounts():
    """The seam itself: SB3's DQN bootstraps each imagined row with that row's discount."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.logger import configure

    obs = np.random.default_rng(0).normal(size=(256, 4)).astype(np.float32)

    def learned_q(discount: float) -> float:
        agent = DQN("MlpPolicy", gym.make("CartPole-v1"), seed=0, learning_starts=0, learning_rate=3e-3,
                    policy_kwargs=dict(net_arch=[32]), replay_buffer_class=ModelAugmentedReplayBuffer,
                    replay_buffer_kwargs=dict(real_ratio=0.0, gamma=0.99), device="cpu")
        agent.set_logger(configure(None, [""]))
        with th.no_grad():  # the target network (never updated inside train()) values every next state at ~10
            agent.q_net_target.q_net[-1].weight.zero_()
            agent.q_net_target.q_net[-1].bias.fill_(10.0)
        for row in obs[:8]:  # a few real rows (never sampled at real_ratio 0)
            agent.replay_buffer.add(row[None], row[None], np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
        agent.replay_buffer.add_imagined(obs, np.zeros((256, 1), np.float32), obs, np.full(256, 2.0, np.float32),
                                         np.zeros(256, np.float32), discounts=np.full(256, discount, np.float32))
        agent.train(gradient_steps=600, batch_size=64)
        with th.no_grad():
            return float(agent.q_net(th.as_tensor(obs))[:, 0].mean())

    assert abs(learned_q(0.0) - 2.0) < 0.3  # target 2 + 0 * 10
    assert abs(learned_q(0.5) - 7.0) < 0.5  # target 2 + 0.5 * 10 (with the buffer's gamma it would be 11.9)


def test_mbpo_real_n_step_rows_reach_sac_batches():
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, n_steps=3, **TINY)
    assert model.replay_buffer.n_steps == 3
    model.learn(150)
    assert model.replay_buffer.imagined_size > 0 and model._n_updates > 0
    batch = model.replay_buffer.sample(200)
    n_real = int(round(model.real_ratio * 200))
    real = batch.discounts[:n_real].numpy()
    # Pendulum never terminates: 3-step rows, but for the newest two rows (SB3 cuts n-step sums at the buffer's end)
    assert np.isclose(real, model.gamma**3).mean() > 0.9
    assert all(min(abs(d - model.gamma**m) for m in (1, 2, 3)) < 1e-5 for d in real.flatten())
    assert np.allclose(batch.discounts[n_real:].numpy(), model.gamma)  # one-step imagined rows
    with pytest.raises(ValueError, match="gamma"):
        ModelAugmentedReplayBuffer(100, OBS, ACT, device="cpu", n_steps=3)
