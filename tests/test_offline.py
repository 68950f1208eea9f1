"""Offline datasets: replay-buffer pickles, .npz files, Minari (optional), fitting a model from them."""

import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_mbrl.offline import (
    TRANSITION_KEYS,
    fit_model_from_dataset,
    load_minari_transitions,
    load_transitions,
    transitions_from_arrays,
    transitions_from_replay_buffer,
)


@pytest.fixture(scope="module")
def sac_buffer_path(tmp_path_factory):
    """A SAC agent's replay buffer on Pendulum (Box actions stored scaled to [-1, 1]), saved to disk."""
    agent = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10_000, buffer_size=1000, seed=0)
    agent.learn(450)  # no gradient step: only filling the buffer (two truncated episodes of 200 steps)
    path = tmp_path_factory.mktemp("data") / "buffer.pkl"
    agent.save_replay_buffer(path)
    return path, agent.replay_buffer


def test_replay_buffer_pickle_unscales_actions(sac_buffer_path):
    path, buffer = sac_buffer_path
    data = load_transitions(path)
    assert set(data) == set(TRANSITION_KEYS)
    assert len(data["obs"]) == 450 and data["obs"].shape == (450, 3) and data["actions"].shape == (450, 1)
    np.testing.assert_allclose(data["actions"], buffer.actions[:450, 0] * 2.0, rtol=1e-6)  # [-1, 1] -> [-2, 2]
    assert np.abs(data["actions"]).max() > 1.0  # really in env units
    np.testing.assert_array_equal(data["next_obs"], buffer.next_observations[:450, 0])
    # two time-limit truncations, stored as dones with timeouts: not terminations
    assert buffer.dones[:450].sum() == 2 and data["terminations"].sum() == 0
    raw = load_transitions(path, action_units="env")
    np.testing.assert_array_equal(raw["actions"], buffer.actions[:450, 0])


def test_memory_optimized_and_multi_env_buffers():
    env = gym.make("Pendulum-v1")
    buffer = ReplayBuffer(5, env.observation_space, env.action_space, optimize_memory_usage=True,
                          handle_timeout_termination=False)
    obs = [np.full((1, 3), i, np.float32) for i in range(8)]
    for i in range(7):  # wraps around: slots hold transitions 2..6 plus the next_obs of 6
        buffer.add(obs[i], obs[i + 1], np.zeros((1, 1)), np.array([float(i)]), np.array([i == 4]), [{}])
    data = transitions_from_replay_buffer(buffer, action_units="env")
    order = np.argsort(data["rewards"])
    assert data["rewards"][order].tolist() == [3.0, 4.0, 5.0, 6.0]  # slot `pos` (transition 2) is gone
    np.testing.assert_array_equal(data["next_obs"][order][:, 0], [4, 5, 6, 7])
    np.testing.assert_array_equal(data["obs"][order][:, 0], [3, 4, 5, 6])
    assert data["terminations"][order].tolist() == [0, 1, 0, 0]
    two = ReplayBuffer(10, env.observation_space, env.action_space, n_envs=2)
    for i in range(3):
        two.add(np.stack([obs[i], obs[i] + 10])[:, 0], np.stack([obs[i + 1], obs[i + 1] + 10])[:, 0],
                np.zeros((2, 1)), np.zeros(2), np.zeros(2), [{}, {}])
    assert transitions_from_replay_buffer(two)["obs"][:, 0].tolist() == [0, 10, 1, 11, 2, 12]


def test_npz_dataset(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    arrays = {"observations": rng.normal(size=(n, 3)), "actions": rng.uniform(-2, 2, (n, 1)),
              "next_observations": rng.normal(size=(n, 3)), "rewards": rng.normal(size=n),
              "dones": np.arange(n) % 10 == 9, "timeouts": np.arange(n) % 20 == 19}
    np.savez(tmp_path / "d.npz", **arrays)
    data = load_transitions(tmp_path / "d.npz")
    assert data["obs"].dtype == np.float32 and data["obs"].shape == (n, 3)
    np.testing.assert_allclose(data["actions"], arrays["actions"].astype(np.float32))
    assert data["terminations"].sum() == 3  # dones at 9, 29, 49 (19 and 39 are timeouts)
    with pytest.warns(UserWarning, match="every done is treated as a termination"):
        no_timeouts = transitions_from_arrays({k: v for k, v in arrays.items() if k != "timeouts"})
    assert no_timeouts["terminations"].sum() == 5
    scaled = transitions_from_arrays(dict(arrays, actions=np.ones((n, 1))), spaces.Box(-2, 2, (1,)), action_units="scaled")
    assert (scaled["actions"] == 2.0).all()
    with pytest.raises(ValueError, match="no 'next_obs'"):
        transitions_from_arrays({k: v for k, v in arrays.items() if k != "next_observations"})
    with pytest.raises(ValueError, match="NaN"):
        transitions_from_arrays(dict(arrays, rewards=np.full(n, np.nan)))
    with pytest.raises(FileNotFoundError):
        load_transitions(tmp_path / "missing.npz")


def test_minari_without_the_package_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # as if not installed (import raises ImportError)
    with pytest.raises(ImportError, match="pip install minari"):
        load_minari_transitions("mujoco/pendulum/expert-v0")


def test_minari_episodes_to_transitions():
    """Conversion of Minari-style episodes (duck-typed: the optional package is not needed for this check)."""

    class Episode:
        def __init__(self, steps, offset, dict_obs):
            obs = np.arange(steps + 1, dtype=np.float32)[:, None] + offset
            self.observations = {"observation": obs, "desired_goal": -obs} if dict_obs else obs
            self.actions = np.full((steps, 1), offset, np.float32)
            self.rewards = np.ones(steps)
            self.terminations = np.arange(steps) == steps - 1
            self.truncations = np.zeros(steps, bool)

    class Dataset:
        def __init__(self, dict_obs):
            self.episodes = [Episode(3, 0.0, dict_obs), Episode(2, 100.0, dict_obs)]

        def iterate_episodes(self):
            return iter(self.episodes)

    data = load_minari_transitions(Dataset(False))
    assert data["obs"][:, 0].tolist() == [0, 1, 2, 100, 101]
    assert data["next_obs"][:, 0].tolist() == [1, 2, 3, 101, 102]
    assert data["terminations"].tolist() == [0, 0, 1, 0, 1]
    goal = load_minari_transitions(Dataset(True), obs_keys=["observation", "desired_goal"])
    assert goal["obs"].shape == (5, 2) and goal["obs"][1].tolist() == [1, -1]
    with pytest.raises(ValueError, match="pass obs_keys"):
        load_minari_transitions(Dataset(True))


def test_minari_dataset_if_installed():
    minari = pytest.importorskip("minari", reason="optional: pip install minari")
    local = minari.list_local_datasets()
    if not local:
        pytest.skip("no local Minari dataset to load (downloads are not done in tests)")
    dataset_id = sorted(local)[0]
    dataset = minari.load_dataset(dataset_id)
    if isinstance(dataset.observation_space, spaces.Dict):
        pytest.skip(f"{dataset_id} has Dict observations")
    data = load_minari_transitions(dataset)
    assert len(data["obs"]) == dataset.total_steps


def test_fit_model_from_dataset(sac_buffer_path):
    path, _ = sac_buffer_path
    data = load_transitions(path)
    env = gym.make("Pendulum-v1")
    model, metrics = fit_model_from_dataset(data, env.observation_space, env.action_space,
                                            model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32, 32)),
                                            fit_kwargs=dict(max_epochs=30, batch_size=32), seed=0)
    assert metrics["n_transitions"] == 450 and metrics["epochs"] >= 1
    r2 = model.evaluate(data["obs"], data["actions"], data["next_obs"], data["rewards"])["r2_delta"]
    assert r2 > 0.8, r2
    # the same seed gives the same model
    again, _ = fit_model_from_dataset(data, env.observation_space, env.action_space,
                                      model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32, 32)),
                                      fit_kwargs=dict(max_epochs=30, batch_size=32), seed=0)
    for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True):
        assert (a == b).all()
    # spaces inferred from the data when not given
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inferred, _ = fit_model_from_dataset(data, fit_kwargs=dict(max_epochs=1),
                                             model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(8,)))
    assert inferred.obs_dim == 3 and inferred.act_dim == 1
    with pytest.raises(ValueError, match="misses 'rewards'"):
        fit_model_from_dataset({k: v for k, v in data.items() if k != "rewards"})
