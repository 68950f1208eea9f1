"""Dreamer: the latent-model pieces (symlog, two-hot, RSSM, sequence replay), acting with a carried latent state,
saving, seeding, input errors, and one short learning check."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import Dreamer
from sb3_mbrl.common.latent import RSSM, ConvDecoder, ConvEncoder, TwoHot, conv_halvings, symexp, symlog
from sb3_mbrl.common.sequence_replay import SequenceReplay

TINY_POLICY = dict(net_arch=[16], deter_dim=16, n_latents=4, n_classes=4, rssm_hidden_dim=16, embed_dim=8, n_bins=31)
TINY = dict(
    policy_kwargs=TINY_POLICY, batch_size=4, sequence_length=8, imagination_horizon=3, learning_starts=50, train_freq=10
)


class SignMatch(gym.Env):
    """Observation +-1 drawn at random each step; reward 1 for the action matching its sign (0 for -1, 1 for +1).
    Episodes of 10 steps: a random policy gets 5 on average, the best one 10."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.sign = float(self.np_random.choice([-1.0, 1.0]))
        return np.array([self.sign], np.float32), {}

    def step(self, action):
        reward = float(int(action) == int(self.sign > 0))
        self.t += 1
        self.sign = float(self.np_random.choice([-1.0, 1.0]))
        return np.array([self.sign], np.float32), reward, False, self.t >= 10, {}


#: Dreamer's settings of the SignMatch learning checks (from the state and from frames)
SIGN_MATCH: dict = dict(
    learning_starts=200,
    train_freq=4,
    batch_size=8,
    sequence_length=12,
    imagination_horizon=4,
    gamma=0.9,
    learning_rate=3e-3,
    policy_kwargs=dict(
        net_arch=[32], deter_dim=32, rssm_hidden_dim=32, embed_dim=16, n_bins=63, actor_lr=3e-3, critic_lr=3e-3
    ),
)


class PixelSignMatch(SignMatch):
    """SignMatch seen as a 16 x 16 grayscale frame: the left half lit for +1, the right half for -1 (channels last)."""

    observation_space = spaces.Box(0, 255, (16, 16, 1), np.uint8)

    def _frame(self, obs: np.ndarray) -> np.ndarray:
        frame = np.zeros((16, 16, 1), np.uint8)
        if obs[0] > 0:
            frame[:, :8] = 255
        else:
            frame[:, 8:] = 255
        return frame

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return self._frame(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return self._frame(obs), reward, terminated, truncated, info


class Cycle(gym.Env):
    """Spaces of a toy sequence: one-hot observations of ``(k + t) mod 5`` from a random ``k``, actions ignored."""

    observation_space = spaces.Box(0.0, 1.0, (5,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)


# ---------------------------------------------------------------------------------------------------- pieces


def test_symlog_and_two_hot_round_trip():
    x = th.tensor([-1e4, -50.0, -1.0, -0.1, 0.0, 0.3, 2.0, 700.0])
    assert th.allclose(symexp(symlog(x)), x, rtol=1e-4)
    assert th.allclose(symlog(th.tensor([0.5])), th.log1p(th.tensor([0.5])))
    two_hot = TwoHot(n_bins=255)
    encoded = two_hot.encode(x)
    assert encoded.shape == (len(x), 255)
    assert th.allclose(encoded.sum(-1), th.ones(len(x)))
    assert ((encoded > 0).sum(-1) <= 2).all()
    # the expectation over the bins is symlog(x): decoding the log of a two-hot target gives x back
    assert th.allclose((encoded * two_hot.bins).sum(-1), symlog(x), atol=1e-5)
    assert th.allclose(two_hot.mean(th.log(encoded + 1e-12)), x, rtol=1e-3, atol=1e-3)
    # out-of-range values are clipped to the grid's ends
    assert th.allclose(two_hot.mean(th.log(two_hot.encode(th.tensor([1e12])) + 1e-12)), symexp(th.tensor([20.0])))
    # the loss is the smallest at the target
    logits = th.log(encoded + 1e-12)
    assert (two_hot.loss(logits, x) < two_hot.loss(logits.flip(0), x)).all()


def test_rssm_shapes_and_losses():
    th.manual_seed(0)
    rssm = RSSM(embed_dim=5, action_dim=2, deter_dim=12, n_latents=3, n_classes=4, hidden_dim=10, unimix=0.01)
    n_steps, batch = 6, 4
    is_first = th.zeros(n_steps, batch)
    is_first[0] = 1
    is_first[3, 1] = 1
    out = rssm.observe(th.randn(n_steps, batch, 5), th.randn(n_steps, batch, 2), is_first)
    assert out.deter.shape == (n_steps, batch, 12) and out.stoch.shape == (n_steps, batch, 12)
    assert out.post_logits.shape == out.prior_logits.shape == (n_steps, batch, 3, 4)
    assert rssm.feature_dim == 24
    # the latents are one-hot per categorical; the mixed probabilities keep 1 % of the uniform
    one_hot = out.stoch.detach().reshape(n_steps, batch, 3, 4)
    assert th.allclose(one_hot.sum(-1), th.ones(n_steps, batch, 3)) and th.allclose(one_hot.max(-1).values, th.ones(1))
    assert (out.post_logits.exp() >= 0.01 / 4 - 1e-7).all()
    assert th.allclose(out.prior_logits.exp().sum(-1), th.ones(n_steps, batch, 3))
    # an episode start resets the state: the prior at a start does not depend on the past
    start = rssm.img_step(rssm.initial(1), th.zeros(1, 2))[1]
    assert th.allclose(out.prior_logits[3, 1], start[0], atol=1e-6) and th.allclose(
        out.prior_logits[0, 0], start[0], atol=1e-6
    )
    # KL: zero for equal distributions, free bits clip both losses from below, gradients go where DreamerV3 says
    dyn, rep, kl = rssm.kl_losses(out.post_logits, out.post_logits, free_nats=1.0)
    assert th.allclose(kl, th.zeros_like(kl), atol=1e-6) and th.equal(dyn, th.ones_like(dyn)) and th.equal(rep, dyn)
    post = th.log_softmax(th.randn(5, 3, 4) * 3, -1).requires_grad_(True)
    prior = th.log_softmax(th.randn(5, 3, 4) * 3, -1).requires_grad_(True)
    dyn, rep, kl = rssm.kl_losses(post, prior, free_nats=0.0)
    assert (kl > 0).all() and th.allclose(dyn, kl) and th.allclose(rep.detach(), kl)
    dyn.sum().backward()
    assert post.grad is None or th.count_nonzero(post.grad) == 0  # the dynamics loss trains the prior only
    assert th.count_nonzero(prior.grad) > 0
    # the straight-through sample: one-hot forward, the probabilities' gradient backward
    logits = th.log_softmax(th.randn(2, 3, 4), -1).requires_grad_(True)
    sample = rssm.sample(logits)
    (sample * th.randn_like(sample)).sum().backward()
    assert th.count_nonzero(logits.grad) > 0


def test_rssm_learns_a_toy_sequence():
    """Open-loop prediction (prior and decoder) of a cycle of 5 one-hot observations, 7 steps after a 3-step warm-up
    on the posterior: its squared error falls at least 8-fold in 300 world-model updates (measured: about 11-fold
    after 200)."""
    th.manual_seed(0)
    model = Dreamer(
        "MlpPolicy",
        Cycle(),
        seed=0,
        learning_rate=3e-3,
        batch_size=16,
        sequence_length=10,
        policy_kwargs=dict(net_arch=[32], deter_dim=32, rssm_hidden_dim=32, embed_dim=16, n_bins=31),
    )
    data_rng = np.random.default_rng(0)
    for _ in range(20):
        k = data_rng.integers(5)
        for t in range(20):
            model.replay_buffer.add(0, np.eye(5)[(k + t) % 5], data_rng.uniform(-1, 1, 1), 0.0, t == 0, False)
    policy = model.policy
    rng = np.random.default_rng(1)

    def open_loop_error() -> float:
        batch = model.replay_buffer.sample(64, 10, rng)
        with th.no_grad():
            obs = th.as_tensor(batch.observations).transpose(0, 1)
            actions = th.as_tensor(batch.actions).transpose(0, 1)
            state = policy.rssm.observe(policy.embed(obs[:3]), actions[:3], th.as_tensor(batch.is_first).T[:3]).last
            errors = []
            for t in range(3, 10):
                state, _ = policy.rssm.img_step(state, actions[t], deterministic=True)
                prediction = policy.decoder(policy.rssm.features(state))
                errors.append(((prediction - symlog(obs[t])) ** 2).sum(-1).mean())
        return float(th.stack(errors).mean())

    before = open_loop_error()
    losses = []
    for _ in range(300):
        loss, parts, _, _ = model.world_model_loss(model.replay_buffer.sample(16, 10, model._sample_rng))
        model._optimize(policy.model_optimizer, loss, policy.world_model_parameters())
        losses.append(float(loss.detach()))
    after = open_loop_error()
    assert after < before / 8, (before, after)
    assert np.mean(losses[-20:]) < np.mean(losses[:20]) / 2
    assert float(parts["dyn_loss"]) >= 1.0  # free bits: the clipped KL never goes below 1 nat


def test_sequence_replay_is_bounded_and_contiguous():
    replay = SequenceReplay(buffer_size=50, obs_dim=1, action_dim=2, n_envs=2)
    nbytes = replay.nbytes
    counter = [0, 1000]
    for _ in range(200):
        for env in range(2):
            counter[env] += 1
            replay.add(env, np.array([counter[env]]), np.ones(2), 0.5, is_first=counter[env] % 7 == 0, is_terminal=False)
        assert replay.size() <= 50 and replay.nbytes == nbytes
    assert replay.size() == 50
    batch = replay.sample(32, 10, np.random.default_rng(0))
    obs = batch.observations[..., 0]
    assert batch.observations.shape == (32, 10, 1) and batch.actions.shape == (32, 10, 2)
    assert np.all(np.diff(obs, axis=1) == 1)  # consecutive steps of one env
    assert obs.min() > 200 - 25  # only the newest steps are left
    assert batch.is_first[:, 0].all()
    assert np.array_equal(batch.is_first[:, 1:], (obs[:, 1:] % 7) == 0)
    with pytest.raises(ValueError, match="no sequence of 30"):
        replay.sample(1, 30, np.random.default_rng(0))


# ---------------------------------------------------------------------------------------------------- SB3 surface


def test_predict_carries_the_latent_state_like_recurrent_policies():
    model = Dreamer("MlpPolicy", "CartPole-v1", seed=0, **TINY)
    model.learn(120)
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    obs = env.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (2,) and len(state) == 3 and all(len(x) == 2 for x in state)
    # episode_start resets: an old state with episode_start=True acts as a fresh start, row by row
    fresh_action, fresh_state = model.predict(obs, state=None, deterministic=True)
    stepped = state
    for _ in range(5):
        obs, *_ = env.step(actions)
        actions, stepped = model.predict(obs, state=stepped, episode_start=np.zeros(2, bool), deterministic=True)
    restart, restart_state = model.predict(obs, state=stepped, episode_start=np.array([True, False]), deterministic=True)
    fresh, fresh_state = model.predict(obs, state=None, deterministic=True)
    carried, carried_state = model.predict(obs, state=stepped, episode_start=np.zeros(2, bool), deterministic=True)
    assert np.allclose(restart_state[0][0], fresh_state[0][0]) and np.allclose(restart_state[0][1], carried_state[0][1])
    assert not np.allclose(carried_state[0][0], fresh_state[0][0])  # the memory of the last steps is used
    # deterministic predictions with the same state are the same
    again, again_state = model.predict(obs, state=stepped, episode_start=np.zeros(2, bool), deterministic=True)
    assert np.array_equal(again, carried) and all(
        np.array_equal(a, b) for a, b in zip(again_state, carried_state, strict=True)
    )
    # one observation (not vectorized): an action of the action space; a foreign state: one clear error
    action, _ = model.predict(obs[0], deterministic=True)
    assert model.action_space.contains(int(action))
    with pytest.raises(ValueError, match="state is the"):
        model.predict(obs, state=(np.zeros((2, 4)),), episode_start=np.zeros(2, bool))
    # evaluate_policy (EvalCallback) threads the state through the episodes
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2, deterministic=True)
    assert mean > 0


def test_box_actions_are_inside_the_bounds_and_log_the_losses(tmp_path):
    from stable_baselines3.common.logger import configure

    model = Dreamer("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(200, log_interval=1)
    actions, _ = model.predict(np.stack([model.observation_space.sample() for _ in range(32)]))
    assert actions.shape == (32, 1) and np.all(np.abs(actions) <= 2.0)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0]
    for key in (
        "train/decoder_loss",
        "train/reward_loss",
        "train/kl",
        "train/dyn_loss",
        "train/imagined_return",
        "train/actor_entropy",
        "train/critic_loss",
        "train/return_scale",
    ):
        assert key in header, key


def test_save_load_round_trip_and_continue(tmp_path):
    model = Dreamer("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    model.learn(150)
    assert float(model.policy.return_high) != 0.0  # the return statistics moved, and are saved with the networks
    model.save(tmp_path / "dreamer")
    loaded = Dreamer.load(tmp_path / "dreamer", env=model.get_env())
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    for name in ("model_optimizer", "actor_optimizer", "critic_optimizer"):
        saved = getattr(model.policy, name).state_dict()["state"]
        restored = getattr(loaded.policy, name).state_dict()["state"]
        assert saved.keys() == restored.keys() and all(th.equal(saved[k]["exp_avg"], restored[k]["exp_avg"]) for k in saved)
    obs = np.stack([model.observation_space.sample() for _ in range(4)])
    a, state_a = model.predict(obs, deterministic=True)
    b, state_b = loaded.predict(obs, deterministic=True)
    assert np.array_equal(a, b)
    assert np.array_equal(
        model.predict(obs, state_a, np.zeros(4, bool), True)[0], loaded.predict(obs, state_b, np.zeros(4, bool), True)[0]
    )
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 210 and loaded._n_updates > model._n_updates - 1


def test_observations_are_standardised_with_the_stored_statistics(tmp_path):
    on = {**TINY, "policy_kwargs": {**TINY_POLICY, "normalize_observations": True}}
    model = Dreamer("MlpPolicy", "CartPole-v1", seed=0, **on)
    model.learn(120)
    replay = model.replay_buffer
    stored = replay.observations[: replay.pos[0], 0].astype(np.float64)
    assert len(stored) > 120  # every step plus the first observation of every episode
    # each training round sets the policy's statistics to those of every observation stored so far
    model.train(1, 4)
    assert np.allclose(model.policy.obs_mean.numpy(), stored.mean(0), atol=1e-5)
    assert np.allclose(model.policy.obs_std.numpy(), stored.std(0), rtol=1e-3)
    obs = th.as_tensor(stored[:5], dtype=th.float32)
    assert th.allclose(model.policy.observation_target(obs), symlog((obs - model.policy.obs_mean) / model.policy.obs_std))
    # saved and loaded mid-run: the statistics go on from the saved ones
    model.save(tmp_path / "normalised")
    loaded = Dreamer.load(tmp_path / "normalised", env=model.get_env())
    assert loaded.obs_rms.count == model.obs_rms.count and np.array_equal(loaded.obs_rms.mean, model.obs_rms.mean)
    assert th.equal(loaded.policy.obs_mean, model.policy.obs_mean)
    # off (the default): the plain symlog of DreamerV3
    plain = Dreamer("MlpPolicy", "CartPole-v1", seed=0, **TINY)
    plain.learn(60)
    assert th.equal(plain.policy.obs_mean, th.zeros(4)) and th.equal(plain.policy.obs_std, th.ones(4))
    # an agent saved before the statistics existed loads with the identity, i.e. as it was trained
    state = {k: v for k, v in model.policy.state_dict().items() if k not in ("obs_mean", "obs_std")}
    model.policy.load_state_dict(state)
    assert th.equal(model.policy.obs_mean, th.zeros(4)) and th.equal(model.policy.obs_std, th.ones(4))


def test_cont_pos_weight_weighs_the_terminal_records():
    model = Dreamer("MlpPolicy", "CartPole-v1", seed=0, **TINY)
    model.learn(150)  # random CartPole episodes: a terminal record every ~20 steps
    batch = model.replay_buffer.sample(32, 8, np.random.default_rng(0))
    assert batch.is_terminal.any()
    th.manual_seed(0)
    _, plain, _, _ = model.world_model_loss(batch)
    model.cont_pos_weight = 5.0
    th.manual_seed(0)
    _, weighted, _, _ = model.world_model_loss(batch)
    # the same features (same latent samples): only the terminal records' BCE is multiplied, so the mean grows
    assert float(weighted["cont_loss"]) > float(plain["cont_loss"])
    assert th.allclose(weighted["decoder_loss"], plain["decoder_loss"])


def test_one_seed_gives_one_run():
    def run():
        model = Dreamer("MlpPolicy", "CartPole-v1", seed=3, **TINY)
        model.learn(150)
        return model.replay_buffer.rewards.copy(), {k: v.clone() for k, v in model.policy.state_dict().items()}

    (rewards_a, params_a), (rewards_b, params_b) = run(), run()
    assert np.array_equal(rewards_a, rewards_b)
    assert all(th.equal(params_a[k], params_b[k]) for k in params_a)


class _ImageEnv(gym.Env):
    observation_space = spaces.Box(0, 255, (84, 84, 3), np.uint8)
    action_space = spaces.Discrete(2)


class _FloatVolumeEnv(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (4, 4, 3), np.float32)
    action_space = spaces.Discrete(2)


class _DictEnv(gym.Env):
    observation_space = spaces.Dict({"a": spaces.Box(-1, 1, (2,))})
    action_space = spaces.Discrete(2)


class _MultiDiscreteEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (2,))
    action_space = spaces.MultiDiscrete([2, 3])


class _UnboundedEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (2,))
    action_space = spaces.Box(-np.inf, np.inf, (1,))


@pytest.mark.parametrize(
    ("env", "match"),
    [
        (_ImageEnv(), "84 x 84 image does not allow: resize the frames to 64 x 64.*PixelObservation"),
        (_FloatVolumeEnv(), "flat state vectors or uint8 images.*FlattenObservation"),
        (_DictEnv(), "flat Box.*FlattenObservation"),
        (_MultiDiscreteEnv(), "Box and Discrete action spaces"),
        (_UnboundedEnv(), "bounded Box"),
    ],
)
def test_unsupported_spaces_give_one_line_naming_the_fix(env, match):
    with pytest.raises(ValueError, match=match) as info:
        Dreamer("MlpPolicy", env)
    assert "\n" not in str(info.value)


def test_bad_arguments():
    with pytest.raises(ValueError, match="sequence_length"):
        Dreamer("MlpPolicy", "CartPole-v1", sequence_length=0)
    with pytest.raises(ValueError, match="actor_gradient='reinforce'"):
        Dreamer("MlpPolicy", "CartPole-v1", actor_gradient="dynamics")
    with pytest.raises(ValueError, match="actor_gradient must be"):
        Dreamer("MlpPolicy", "Pendulum-v1", actor_gradient="backprop")
    with pytest.raises(ValueError, match="unimix"):
        Dreamer("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(unimix=1.0))
    with pytest.raises(ValueError, match="needs an env"):
        Dreamer("MlpPolicy")
    with pytest.raises(ValueError, match="cont_pos_weight"):
        Dreamer("MlpPolicy", "CartPole-v1", cont_pos_weight=0.0)


# ---------------------------------------------------------------------------------------------------- images


def test_cnn_encoder_and_decoder_shapes():
    assert conv_halvings(64, 64) == 4 and conv_halvings(16, 16) == 2 and conv_halvings(32, 48) == 3
    encoder, decoder = ConvEncoder((3, 64, 64), 4, 10), ConvDecoder(12, (3, 64, 64), 4)
    assert encoder.out_shape == (32, 4, 4)
    assert encoder(th.zeros(5, 3, 64, 64)).shape == (5, 10)
    assert decoder(th.zeros(5, 12)).shape == (5, 3, 64, 64)
    assert ConvDecoder(12, (1, 32, 48), 4)(th.zeros(2, 12)).shape == (2, 1, 32, 48)
    for height, width in ((84, 84), (3, 3), (64, 63)):
        with pytest.raises(ValueError, match="resize the frames to 64 x 64"):
            conv_halvings(height, width)


def test_image_observations_are_stored_as_bytes_and_round_trip(tmp_path):
    env = PixelSignMatch()
    model = Dreamer("MlpPolicy", env, seed=0, **{**TINY, "policy_kwargs": {**TINY_POLICY, "cnn_depth": 4}})
    # SB3 transposes channels-last images for the policy (VecTransposeImage); the replay keeps bytes
    assert model.observation_space.shape == (1, 16, 16) and model.policy.is_image
    assert model.replay_buffer.observations.dtype == np.uint8
    assert model.replay_buffer.observations.shape[-1] == 256
    model.learn(80)
    stored = model.replay_buffer.observations[: model.replay_buffer.pos[0], 0]
    assert set(np.unique(stored)) <= {0, 255} and stored.max() == 255
    target = model.policy.observation_target(th.as_tensor(stored[:3]))
    assert target.shape == (3, 256) and float(target.min()) == -0.5 and float(target.max()) == 0.5
    # predict takes the env's own (channels-last) frames, one or a batch
    obs, _ = env.reset(seed=0)
    action, state = model.predict(obs, deterministic=True)
    assert model.action_space.contains(int(action)) and state[0].shape == (1, 16)
    batch, _ = model.predict(np.stack([obs, obs]), deterministic=True)
    assert batch.shape == (2,)
    model.save(tmp_path / "pixels")
    loaded = Dreamer.load(tmp_path / "pixels", env=model.get_env())
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], action)
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps == 100


def test_learns_from_pixels_beating_random():
    """The SignMatch task seen only through 16 x 16 frames: random 5 / 10, Dreamer from pixels >= 8.5 (the CNN encoder
    and decoder in the loop)."""
    kwargs = {**SIGN_MATCH, "policy_kwargs": {**SIGN_MATCH["policy_kwargs"], "cnn_depth": 4}}
    model = Dreamer("MlpPolicy", PixelSignMatch(), seed=0, **kwargs)
    model.learn(2000)
    learned = _sign_match_return(
        lambda obs, state, start: model.predict(PixelSignMatch()._frame(obs), state, np.array([start]), True)
    )
    assert learned >= 8.5, learned


# ---------------------------------------------------------------------------------------------------- learning


def _sign_match_return(act, n_episodes=20) -> float:
    env, total = SignMatch(), 0.0
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=1000 + episode)
        state, start, done = None, True, False
        while not done:
            action, state = act(obs, state, start)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, start, done = total + reward, False, terminated or truncated
    return total / n_episodes


def test_learns_sign_match_beating_random():
    """A one-step credit assignment in imagination (REINFORCE, Discrete actions): random 5 / 10, Dreamer >= 8.5.
    About 17 CPU-seconds."""
    start = time.process_time()
    model = Dreamer("MlpPolicy", SignMatch(), seed=0, **SIGN_MATCH)
    model.learn(2000)  # seed 0 measured: 5.05 (one action always) up to 1,200 steps, 10.0 at 1,600
    rng = np.random.default_rng(0)
    random_return = _sign_match_return(lambda obs, state, start: (int(rng.integers(2)), None))
    learned = _sign_match_return(lambda obs, state, start: model.predict(obs, state, np.array([start]), True))
    assert random_return < 6.5
    assert learned >= 8.5, (learned, random_return, time.process_time() - start)


@pytest.mark.slow
def test_learns_pendulum():
    """The benchmark's Pendulum-v1 setting, shortened (benchmarks/dreamer_states.py has the full run)."""
    model = Dreamer("MlpPolicy", "Pendulum-v1", seed=0, gamma=0.99)
    model.learn(10_000)
    mean, _ = evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=5, deterministic=True)
    assert mean > -600
