"""MuZero: the value transform and support, the unrolled loss, acting, saving, seeding, and one short learning check."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

from sb3_mbrl.common.envs import CombinationLockEnv
from sb3_mbrl.muzero import MuZero
from sb3_mbrl.muzero.policies import (
    inverse_value_transform,
    scalar_to_support,
    support_to_scalar,
    value_transform,
)

TINY = dict(policy_kwargs=dict(net_arch=[16], latent_dim=8), n_simulations=4, batch_size=16, learning_starts=20)


def make_lock(limit: int = 15) -> gym.Env:
    return TimeLimit(CombinationLockEnv(), limit)


def success_rate(act, n_episodes: int) -> float:
    env, wins = make_lock(), 0
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=episode)
        while True:
            obs, _, terminated, truncated, _ = env.step(act(obs))
            if terminated or truncated:
                break
        wins += int(terminated)
    return wins / n_episodes


# ---------------------------------------------------------------------------------------------- construction


def test_combination_lock_env():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("sb3_mbrl/CombinationLock-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec.max_episode_steps == 15
    obs, _ = env.reset(seed=0)
    assert obs.argmax() == 0
    obs, reward, terminated, _, _ = env.step(0)  # wrong in cell 0: stays at cell 0
    assert obs.argmax() == 0 and reward == 0.0 and not terminated
    for i, action in enumerate((1, 0, 0, 1, 0)):
        obs, reward, terminated, _, _ = env.step(action)
        assert obs.argmax() == i + 1
        assert (reward, terminated) == ((1.0, True) if i == 4 else (0.0, False))
    env.reset()
    env.step(1)
    obs, *_ = env.step(1)  # wrong in cell 1: one cell back
    assert obs.argmax() == 0
    with pytest.raises(ValueError, match="pattern"):
        CombinationLockEnv(pattern=(0, 2))


def test_refuses_box_actions_and_image_observations():
    with pytest.raises(ValueError, match="Discrete action space.*PETS or sb3_mbrl.MBPO"):
        MuZero("MuZeroPolicy", "Pendulum-v1")
    image_env = gym.make("CartPole-v1")
    image_env.observation_space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="flat Box observation space"):
        MuZero("MuZeroPolicy", image_env)
    with pytest.raises(ValueError, match="bootstrap must be one of"):
        MuZero("MuZeroPolicy", "CartPole-v1", bootstrap="target")
    with pytest.raises(ValueError, match="n_unroll_steps must be an integer >= 1"):
        MuZero("MuZeroPolicy", "CartPole-v1", n_unroll_steps=0)


# ---------------------------------------------------------------------------------------------- transform and support


def test_value_transform_round_trip():
    x = th.tensor([-500.0, -3.7, -1.0, 0.0, 1e-3, 0.5, 1.0, 42.0, 1000.0], dtype=th.float64)
    assert th.allclose(inverse_value_transform(value_transform(x)), x, rtol=1e-9, atol=1e-9)
    assert th.allclose(value_transform(th.tensor([3.0], dtype=th.float64)), th.tensor([1.003], dtype=th.float64))


def test_two_hot_encoding_is_exact():
    size = 5
    y = th.tensor([-5.0, -2.25, 0.0, 0.3, 4.5, 5.0], dtype=th.float64)
    encoded = scalar_to_support(y, size)
    assert encoded.shape == (6, 11)
    assert th.allclose(encoded.sum(-1), th.ones(6, dtype=th.float64))
    support = th.arange(-size, size + 1, dtype=th.float64)
    assert th.allclose((encoded * support).sum(-1), y)
    assert (encoded > 0).sum(-1).le(2).all()
    assert encoded[3, 5] == pytest.approx(0.7) and encoded[3, 6] == pytest.approx(0.3)
    # beyond the support: clipped to its ends
    assert th.equal(scalar_to_support(th.tensor([9.0]), size)[0, -1], th.tensor(1.0))
    # decoding: logits of the encoding's log give back the scalar, through the inverse transform
    x = th.tensor([-30.0, -1.0, 0.0, 0.7, 12.0], dtype=th.float64)
    logits = th.log(scalar_to_support(value_transform(x), 10).clamp(min=1e-30))
    assert th.allclose(support_to_scalar(logits, 10), x, atol=1e-8)


# ---------------------------------------------------------------------------------------------- training and acting


def test_unroll_loss_decreases_on_a_fixed_batch():
    # fixed targets: bootstrapped from the stored root values, not from the network being trained
    model = MuZero("MuZeroPolicy", make_lock(), seed=0, bootstrap="search", **TINY)
    model.learn(60)
    batch = model.replay_buffer.sample(32, model.n_unroll_steps, np.random.default_rng(0))
    assert batch.actions.shape == (32, 5) and batch.target_policies.shape == (32, 6, 2)
    losses = []
    for _ in range(100):
        loss = model.unroll_loss(batch)
        losses.append(float(loss["loss"].detach()))
        model.policy.optimizer.zero_grad()
        loss["loss"].backward()
        model.policy.optimizer.step()
    assert losses[-1] < 0.7 * losses[0]  # the policy targets' entropy is a floor


def test_search_in_numpy_matches_torch():
    model = MuZero("MuZeroPolicy", make_lock(), seed=0, **TINY)
    model.learn(40)
    search_model = model.policy.search_model
    obs = make_lock().reset()[0]
    root = search_model.root(obs)
    child, reward, terminal = search_model.step(root, 1)
    with th.no_grad():
        latent = model.policy.represent(th.as_tensor(obs).reshape(1, -1))
        logits, value = model.policy.prediction(latent)
        next_latent, next_reward = model.policy.dynamics(latent, th.tensor([1]))
        next_value = model.policy.prediction(next_latent)[1]
    assert np.allclose(root.latent, latent[0].numpy(), atol=1e-5)
    assert np.allclose(root.prior, th.softmax(logits, -1)[0].numpy(), atol=1e-5)
    assert root.value == pytest.approx(float(value[0]), abs=1e-4)
    assert reward == pytest.approx(float(next_reward[0]), abs=1e-4) and not terminal
    assert child.value == pytest.approx(float(next_value[0]), abs=1e-4)


def test_predict_deterministic_is_repeatable_and_logs():
    model = MuZero("MuZeroPolicy", "CartPole-v1", seed=0, **TINY)
    model.learn(60)
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    first = model.predict(obs, deterministic=True)[0]
    for _ in range(3):
        model.predict(obs, deterministic=False)
        assert np.array_equal(model.predict(obs, deterministic=True)[0], first)
    logged = model.logger.name_to_value
    for key in ("train/loss", "train/value_loss", "train/reward_loss", "train/policy_loss"):
        assert key in logged
    assert set(model.policy.last_search_stats) >= {"root_value", "visit_entropy", "max_depth"}


def test_save_load_round_trip_and_continue(tmp_path):
    model = MuZero("MuZeroPolicy", "CartPole-v1", seed=0, **TINY)
    model.learn(80)
    model.save(tmp_path / "muzero.zip")
    loaded = MuZero.load(tmp_path / "muzero.zip", env=gym.make("CartPole-v1"))
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    assert loaded.policy.optimizer.state_dict()["state"].keys() == model.policy.optimizer.state_dict()["state"].keys()
    obs = np.random.default_rng(1).normal(size=(4, 4)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    model.save_replay_buffer(tmp_path / "games.pkl")
    loaded.load_replay_buffer(tmp_path / "games.pkl")
    assert loaded.replay_buffer.size() == model.replay_buffer.size()
    updates = loaded._n_updates
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 120 and loaded._n_updates > updates


def test_same_seed_same_run():
    def run():
        model = MuZero("MuZeroPolicy", "CartPole-v1", seed=3, **TINY)
        model.learn(80)
        buffer = model.replay_buffer
        return buffer.rewards[: buffer.size()].copy(), buffer.actions[: buffer.size()].copy(), model.policy.state_dict()

    (rewards_a, actions_a, params_a), (rewards_b, actions_b, params_b) = run(), run()
    assert np.array_equal(rewards_a, rewards_b) and np.array_equal(actions_a, actions_b)
    for key in params_a:
        assert th.equal(params_a[key], params_b[key]), key


def test_learns_the_combination_lock():
    """
    Reward only at the end of a 5-step lock whose right action changes from cell to cell (a wrong one steps back):
    uniformly random actions open it in about a third of the 15-step episodes; MuZero opens every one after 900 steps
    (docs/algorithms/muzero.md gives the runs over seeds).
    """
    rng = np.random.default_rng(0)
    random_rate = success_rate(lambda obs: int(rng.integers(2)), 200)
    assert random_rate < 0.5
    model = MuZero(
        "MuZeroPolicy",
        make_lock(),
        seed=1,
        gamma=0.9,
        n_simulations=25,
        td_steps=15,
        temperature=1.0,
        batch_size=64,
        gradient_steps=2,
        learning_rate=1e-2,
        learning_starts=100,
        policy_kwargs=dict(net_arch=[32], latent_dim=16),
    )
    def greedy_rate() -> float:
        return success_rate(lambda obs: int(model.predict(obs, deterministic=True)[0]), 5)

    assert greedy_rate() < 0.5  # the untrained agent does not open it
    # opened at one of the checkpoints (seeds 0-3 opened it by 900 steps; one lost it again by 900, and CPU rounding
    # can move such a run by a checkpoint: a single final evaluation would sit on a knife edge)
    rates = []
    for _ in range(5):
        model.learn(300, reset_num_timesteps=False)
        rates.append(greedy_rate())
        if rates[-1] >= 0.9:
            break
    assert max(rates) >= 0.9, rates


def test_eval_callback_and_progress_bar(tmp_path):
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env

    model = MuZero("MuZeroPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=0), seed=0, **TINY)
    eval_cb = EvalCallback(make_vec_env("CartPole-v1", n_envs=1, seed=1), eval_freq=30, n_eval_episodes=1,
                           log_path=str(tmp_path))
    model.learn(120, callback=eval_cb, progress_bar=True)
    assert len(eval_cb.evaluations_results) >= 2 and model.num_timesteps >= 120
