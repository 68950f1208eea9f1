"""World Models: the VAE, the MDN-RNN, the controller, the dream env, the pixel wrapper, acting with a carried LSTM
state, saving, seeding, input errors, and two short learning checks (CMA-ES in the real env, and in the dream)."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_mbrl import WorldModels
from sb3_mbrl.common.envs import PixelObservation
from sb3_mbrl.common.envs.pixels import make_pixel_env
from sb3_mbrl.common.sequence_replay import SequenceReplay
from sb3_mbrl.world_models import MDNRNN, VAE, Controller, DreamEnv, dream_returns
from sb3_mbrl.world_models.models import MixtureParams

TINY_POLICY = dict(z_dim=4, hidden_dim=8, n_mixtures=3, net_arch=[16], cnn_channels=[4, 4, 8, 8])
TINY = dict(
    policy_kwargs=TINY_POLICY,
    learning_starts=60,
    n_collect_episodes=1,
    batch_size=16,
    gradient_steps=5,
    rnn_batch_size=4,
    sequence_length=8,
    rnn_gradient_steps=5,
    n_generations=2,
    population_size=4,
    n_rollouts=1,
    dream_horizon=20,
)


def _returns(act, env_id: str = "CartPole-v1", n_episodes: int = 10) -> float:
    env, total = gym.make(env_id), 0.0
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=1000 + episode)
        state, start, done = None, True, False
        while not done:
            action, state = act(obs, state, start)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, start, done = total + float(reward), False, terminated or truncated
    return total / n_episodes


# ---------------------------------------------------------------------------------------------------- components


def test_vae_shapes_and_losses():
    th.manual_seed(0)
    # vectors: standardised by the stored data's statistics
    vae = VAE(obs_dim=3, z_dim=2, net_arch=[8])
    data = np.random.default_rng(0).normal(5.0, 2.0, (100, 3)).astype(np.float32)
    vae.set_normalizer(data)
    assert th.allclose(vae.obs_mean, th.as_tensor(data.mean(0)), atol=1e-4)
    assert th.allclose(vae.preprocess(th.as_tensor(data)).std(0), th.ones(3), atol=0.02)
    mu, log_std = vae.encode(th.as_tensor(data))
    assert mu.shape == log_std.shape == (100, 2) and vae.decode(mu).shape == (100, 3)
    # the KL is clipped below at kl_tolerance * z_dim nats: the loss is at least the reconstruction plus that
    loss, recon, kl = vae.loss(th.as_tensor(data), kl_tolerance=0.5)
    assert float(loss.detach()) >= float(recon.detach()) + 0.5 * 2 - 1e-5 and float(kl.detach()) >= 0
    # images: the paper's 64 -> 2 encoder and 1 -> 64 decoder, channels last (as rendered) or first (VecTransposeImage)
    for shape in ((64, 64, 3), (3, 64, 64)):
        image_vae = VAE(obs_dim=64 * 64 * 3, z_dim=5, image_shape=shape, cnn_channels=[4, 4, 8, 8])
        frames = th.randint(0, 256, (6, *shape), dtype=th.uint8)
        mu, log_std = image_vae.encode(frames.reshape(6, -1))
        assert mu.shape == (6, 5)
        assert image_vae.decode(mu).shape == (6, 3, 64, 64)
        assert ((image_vae.decode(mu) >= 0) & (image_vae.decode(mu) <= 1)).all()
    # the image VAE learns: the reconstruction error of two fixed frames falls
    frames = th.zeros(2, 64, 64, 3, dtype=th.uint8)
    frames[0, 10:30, 10:30] = 255
    frames[1, 30:60, 5:50, 1] = 200
    optimizer = th.optim.Adam(image_vae.parameters(), lr=3e-3)
    first = float(image_vae.loss(frames.reshape(2, -1))[1].detach())
    for _ in range(60):
        loss, recon, _ = image_vae.loss(frames.reshape(2, -1), kl_tolerance=0.5)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert float(recon.detach()) < first / 3, (first, float(recon.detach()))
    with pytest.raises(ValueError, match="cnn_channels"):
        VAE(obs_dim=64 * 64 * 3, image_shape=(64, 64, 3), cnn_channels=[4, 4])


def test_linear_image_output_learns_a_white_frame_where_the_sigmoid_saturates():
    """A white 64 x 64 frame with a small dark square at one of two places (a classic-control render in miniature):
    with the paper's sigmoid output the decoder saturates at white and stays there (the square decodes as 1.0; the
    error plateaus at 48.2, the square's 48 values per frame); the linear output starts to draw it (measured: 0.83,
    error 43.0 after 1,000 updates, still falling)."""
    frames = th.full((2, 64, 64, 3), 255, dtype=th.uint8)
    frames[0, 30:34, 10:14] = 0
    frames[1, 30:34, 50:54] = 0
    errors, square = {}, {}
    for output in ("sigmoid", "linear"):
        th.manual_seed(0)
        vae = VAE(obs_dim=64 * 64 * 3, z_dim=4, image_shape=(64, 64, 3), cnn_channels=[4, 8, 8, 16], image_output=output)
        optimizer = th.optim.Adam(vae.parameters(), lr=1e-3)
        for _ in range(1000):
            loss, recon, _ = vae.loss(frames.reshape(2, -1), kl_tolerance=0.5)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with th.no_grad():
            decoded = vae.decode(vae.encode(frames.reshape(2, -1))[0])
        errors[output], square[output] = float(recon.detach()), float(decoded[0, :, 30:34, 10:14].mean())
    assert square["sigmoid"] > 0.99 and square["linear"] < 0.95, square
    assert errors["linear"] < errors["sigmoid"], errors
    with pytest.raises(ValueError, match="image_output must be one of"):
        VAE(obs_dim=64 * 64 * 3, image_shape=(64, 64, 3), image_output="relu")


def test_mdn_rnn_shapes_nll_sampling_and_masked_loss():
    th.manual_seed(0)
    mdn = MDNRNN(z_dim=3, action_dim=2, hidden_dim=8, n_mixtures=4)
    h, c = mdn.step(th.randn(5, 3), th.randn(5, 2), mdn.initial_state(5))
    assert h.shape == c.shape == (5, 8)
    mixture = mdn.mixture(h)
    assert mixture.log_weights.shape == mixture.means.shape == mixture.log_stds.shape == (5, 3, 4)
    assert th.allclose(mixture.log_weights.exp().sum(-1), th.ones(5, 3))
    reward, done_logit = mdn.heads(h)
    assert reward.shape == done_logit.shape == (5,)
    # one component: the NLL is the Gaussian's
    single = MixtureParams(th.zeros(1, 1, 1), th.tensor([[[0.5]]]), th.log(th.tensor([[[2.0]]])))
    expected = 0.5 * ((1.5 - 0.5) / 2.0) ** 2 + math.log(2.0) + 0.5 * math.log(2 * math.pi)
    assert th.allclose(MDNRNN.nll(single, th.tensor([[1.5]])), th.tensor([[expected]]), atol=1e-5)
    # temperature: 0 gives the likeliest component's mean; a higher one spreads the samples
    two = MixtureParams(
        th.log(th.tensor([[[0.9, 0.1]]])).expand(4000, 1, 2), th.tensor([[[0.0, 10.0]]]).expand(4000, 1, 2),
        th.log(th.tensor([[[0.1, 0.1]]])).expand(4000, 1, 2),
    )
    mdn2 = MDNRNN(z_dim=1, action_dim=1, hidden_dim=2, n_mixtures=2)
    assert th.equal(mdn2.sample(two, 0.0), th.zeros(4000, 1))
    generator = th.Generator().manual_seed(0)
    cold, hot = mdn2.sample(two, 0.5, generator), mdn2.sample(two, 2.0, generator)
    assert float((cold > 5).float().mean()) < float((hot > 5).float().mean())  # the rare component more often
    assert abs(float((mdn2.sample(two, 1.0, generator) > 5).float().mean()) - 0.1) < 0.03
    # the loss masks the steps whose target starts an episode (the reward and action stored with a first step, and
    # the LSTM's output that reads them, are unused: the state restarts there), and reads z_t with a_{t+1}
    z, actions = th.randn(2, 6, 3), th.randn(2, 6, 2)
    rewards, terminals, starts = th.randn(2, 6), th.zeros(2, 6), th.zeros(2, 6)
    starts[:, 0], starts[0, 3] = 1, 1
    loss, parts = mdn.loss(z, actions, rewards, terminals, starts)
    assert set(parts) == {"z_nll", "reward_loss", "done_loss"} and th.isfinite(loss)
    rewards2, actions2, terminals2 = rewards.clone(), actions.clone(), terminals.clone()
    rewards2[0, 3], actions2[0, 3], terminals2[0, 3] = 100.0, 100.0, 1.0
    assert th.allclose(mdn.loss(z, actions2, rewards2, terminals2, starts)[0], loss)
    actions2[0, 0] = 100.0  # a first step's action is never read
    assert th.allclose(mdn.loss(z, actions2, rewards2, terminals2, starts)[0], loss)
    actions2[0, 1] = 100.0  # the action taken at step 0 is
    assert not th.allclose(mdn.loss(z, actions2, rewards2, terminals2, starts)[0], loss)


def test_mdn_rnn_learns_a_toy_sequence():
    """Latents on a pentagon, ``z_t = (cos, sin)(2 pi (k + t) / 5)``, the reward ``z_{t+1}[0]``, actions ignored: in
    400 updates the z NLL falls by more than 2 nats per dimension and the mode's one-step error below 0.1 (measured:
    about 0.05)."""
    th.manual_seed(0)
    mdn = MDNRNN(z_dim=2, action_dim=1, hidden_dim=32, n_mixtures=3)
    optimizer = th.optim.Adam(mdn.parameters(), lr=1e-2)
    replay = SequenceReplay(buffer_size=1000, obs_dim=2, action_dim=1)
    rng = np.random.default_rng(0)
    for _ in range(40):
        k = rng.integers(5)
        for t in range(20):
            angle = 2 * np.pi * (k + t) / 5
            z = np.array([np.cos(angle), np.sin(angle)])
            replay.add(0, z, rng.uniform(-1, 1, 1), float(z[0]) if t else 0.0, t == 0, False)

    def batch_loss(batch):
        tensors = [th.as_tensor(x).float() for x in batch]
        return mdn.loss(tensors[0], tensors[1], tensors[2], tensors[4], tensors[3])

    first = float(batch_loss(replay.sample(64, 10, rng))[1]["z_nll"])
    for _ in range(400):
        loss, parts = batch_loss(replay.sample(16, 10, rng))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    batch = replay.sample(64, 10, rng)
    _, parts = batch_loss(batch)
    assert float(parts["z_nll"]) < first - 2.0, (first, float(parts["z_nll"]))
    assert float(parts["reward_loss"]) < 0.05
    # the mode of the prediction after a 5-step warm-up is the next point of the cycle
    z, actions = th.as_tensor(batch.observations), th.as_tensor(batch.actions)
    with th.no_grad():
        state = mdn.initial_state(64)
        for t in range(5):
            state = mdn.step(z[:, t], actions[:, t + 1], state)
        prediction = mdn.sample(mdn.mixture(state[0]), temperature=0.0)
    valid = ~th.as_tensor(batch.is_first[:, 1:6]).any(1)
    assert float(((prediction - z[:, 5]) ** 2).sum(-1).sqrt()[valid].mean()) < 0.1


def test_controller_is_one_flat_vector():
    controller = Controller(n_in=3, n_out=2, net_arch=(), discrete=False)
    assert controller.n_params == 3 * 2 + 2
    params = th.zeros(2, controller.n_params)
    params[1, :6] = th.tensor([1.0, 0, 0, 0, -1.0, 0])  # row 1: a = tanh(x0), tanh(-x1)
    out = controller.forward_batch(params, th.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]))
    assert th.allclose(out, th.tensor([[0.0, 0.0], [math.tanh(1.0), math.tanh(-2.0)]]))
    discrete = Controller(n_in=2, n_out=3, net_arch=(4,), discrete=True)
    assert discrete.n_params == (2 * 4 + 4) + (4 * 3 + 3)
    one_hot = discrete.forward_batch(th.randn(discrete.n_params), th.randn(5, 2))
    assert one_hot.shape == (5, 3) and th.equal(one_hot.sum(-1), th.ones(5))


def test_sequence_replay_keeps_frames_as_uint8_and_maps_observations():
    replay = SequenceReplay(buffer_size=10, obs_dim=6, action_dim=1, obs_dtype=np.uint8)
    for t in range(4):
        replay.add(0, np.full(6, 250 + t % 2, dtype=np.uint8), np.ones(1), float(t), t == 0, False)
    assert replay.observations.dtype == np.uint8 and replay.observations.nbytes == 10 * 6
    assert replay.sample(3, 2, np.random.default_rng(0)).observations.dtype == np.uint8
    latents = replay.map_observations(lambda x: x[:, :2].astype(np.float32) / 255.0)
    assert latents.obs_dim == 2 and latents.size() == replay.size() == 4
    assert np.allclose(latents.observations[:4, 0, 0], [250 / 255, 251 / 255, 250 / 255, 251 / 255])
    assert np.array_equal(latents.rewards, replay.rewards) and np.array_equal(latents.is_first, replay.is_first)
    latents.rewards[0, 0] = 99.0  # a copy: the frames' replay is unchanged
    assert replay.rewards[0, 0] == 0.0


# ---------------------------------------------------------------------------------------------------- dream env


def test_dream_env_passes_the_env_checkers():
    th.manual_seed(0)
    model = WorldModels("MlpPolicy", "CartPole-v1", seed=0, controller_env="dream", **TINY)
    model.learn(100)
    assert model._start_latents is not None and model._start_latents.shape[1] == 2 * 4
    env = model.make_dream_env()
    assert env.observation_space.shape == (4 + 8,) and env.action_space == model.action_space
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(model.make_dream_env(max_episode_steps=5), warn=False)
    # a dream episode: reward and termination from the heads, truncated at the time limit
    obs, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    assert np.array_equal(obs, again) and np.all(obs[4:] == 0)  # h_0 = 0
    steps, truncated, terminated = 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert np.isfinite(reward) and 0.0 <= info["done_probability"] <= 1.0
    assert steps <= model.dream_horizon
    # Box actions, a hard termination threshold: a never-terminating dream runs to the limit
    mdn = MDNRNN(z_dim=2, action_dim=1, hidden_dim=4)
    with th.no_grad():
        mdn.done_head.bias.fill_(-20.0)
    box_env = DreamEnv(mdn, np.zeros((3, 4)), spaces.Box(-2.0, 2.0, (1,)), max_episode_steps=7, done_threshold=0.5)
    gym_check_env(box_env, skip_render_check=True)
    box_env.reset(seed=0)
    for step in range(7):
        _, _, terminated, truncated, _ = box_env.step(np.array([1.5], np.float32))
        assert not terminated and truncated == (step == 6)
    with pytest.raises(ValueError, match="start_latents must be"):
        DreamEnv(mdn, np.zeros((3, 3)), spaces.Discrete(2))
    with pytest.raises(ValueError, match="Box and Discrete"):
        DreamEnv(mdn, np.zeros((3, 4)), spaces.MultiDiscrete([2, 2]))


def test_batched_dream_returns_match_their_definition():
    """With a constant reward of 1 and termination probability p, the expected return over H steps is
    ``sum_t (1 - p)^t``; with a threshold above p, H."""
    mdn = MDNRNN(z_dim=2, action_dim=2, hidden_dim=4)
    with th.no_grad():
        for head, value in ((mdn.reward_head, 1.0), (mdn.done_head, math.log(0.2 / 0.8))):
            head.weight.zero_()
            head.bias.fill_(value)
    controller = Controller(2 + 4, 2, discrete=True)
    params = th.randn(3, controller.n_params)
    starts = th.zeros(3, 4)
    generator = th.Generator().manual_seed(0)
    expected = sum(0.8**t for t in range(10))
    returns = dream_returns(mdn, controller, params, starts, 10, 1.0, generator)
    assert th.allclose(returns, th.full((3,), expected), atol=1e-4)
    assert th.allclose(dream_returns(mdn, controller, params, starts, 10, 1.0, generator, 0.5), th.full((3,), 10.0))
    assert th.allclose(dream_returns(mdn, controller, params, starts, 10, 1.0, generator, 0.1), th.ones(3))


# ---------------------------------------------------------------------------------------------------- pixels


def test_pixel_observation_renders_classic_control():
    env = PixelObservation(gym.make("CartPole-v1", render_mode="rgb_array"), size=64)
    assert env.observation_space == spaces.Box(0, 255, (64, 64, 3), np.uint8)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and env.observation_space.contains(obs)
    assert obs.min() < 100 < obs.max()  # the cart is drawn on the white background
    for _ in range(8):
        moved, *_ = env.step(1)
    assert not np.array_equal(obs, moved)  # the cart and the pole moved
    gray = make_pixel_env("Pendulum-v1", size=(32, 48), grayscale=True)
    assert gray.observation_space.shape == (32, 48, 1) and gray.reset(seed=0)[0].shape == (32, 48, 1)
    with pytest.raises(ValueError, match='render_mode="rgb_array"'):
        PixelObservation(gym.make("CartPole-v1"))
    for env_id in ("sb3_mbrl/PendulumPixels-v1", "sb3_mbrl/CartPolePixels-v1"):  # registered for zoo entries
        registered = gym.make(env_id)
        assert registered.observation_space.shape == (64, 64, 3) and registered.reset(seed=0)[0].shape == (64, 64, 3)


def test_pixel_observation_crops_the_render_before_resizing():
    whole = make_pixel_env("CartPole-v1", size=64)
    cropped = make_pixel_env("CartPole-v1", size=64, crop=(150, 330, 150, 450))
    frame, frame_crop = whole.reset(seed=0)[0], cropped.reset(seed=0)[0]
    assert frame_crop.shape == (64, 64, 3) and cropped.observation_space.contains(frame_crop)
    # the cart and pole cover several times more of the cropped frame than of the whole render
    dark, dark_crop = int((frame.min(-1) < 128).sum()), int((frame_crop.min(-1) < 128).sum())
    assert dark_crop > 3 * dark > 0
    # the crop is the render's box, resized: the same pixels as cropping a render by hand
    from PIL import Image

    render = cropped.unwrapped.render()[150:330, 150:450]
    expected = np.asarray(Image.fromarray(render).resize((64, 64), Image.Resampling.BOX))
    assert np.array_equal(frame_crop, expected)
    for bad in ((10, 5, 0, 10), (0, 10, -1, 10), (0, 10, 0)):
        with pytest.raises(ValueError, match="top, bottom, left, right"):
            make_pixel_env("CartPole-v1", crop=bad)
    outside = make_pixel_env("CartPole-v1", crop=(0, 1000, 0, 10))
    with pytest.raises(ValueError, match="outside the rendered 400 x 600 frame"):
        outside.reset(seed=0)


def test_learns_from_pixels_with_the_cnn_vae():
    env = make_vec_env(make_pixel_env, n_envs=1, seed=0, env_kwargs=dict(env_id="CartPole-v1"))
    model = WorldModels("CnnPolicy", env, seed=0, **{**TINY, "gradient_steps": 2, "rnn_gradient_steps": 2})
    model.learn(70)
    # the frames are stored as bytes, channels first (SB3's VecTransposeImage), and the CNN VAE reads them
    assert model.replay_buffer.observations.dtype == np.uint8 and model.replay_buffer.obs_dim == 64 * 64 * 3
    assert model.observation_space.shape == (3, 64, 64) and model.policy.vae.is_image
    assert len(model.fitness_history) == 2
    obs = env.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (1,) and state[0].shape == (1, 8)


def test_the_linear_vae_output_is_kept_by_save_and_load(tmp_path):
    env = make_vec_env(make_pixel_env, n_envs=1, seed=0, env_kwargs=dict(env_id="CartPole-v1"))
    kwargs = {**TINY, "gradient_steps": 2, "rnn_gradient_steps": 2, "policy_kwargs": {**TINY_POLICY, "vae_output": "linear"}}
    model = WorldModels("CnnPolicy", env, seed=0, **kwargs)
    assert isinstance(model.policy.vae.decoder[-1], th.nn.Identity)
    model.learn(70)
    model.save(tmp_path / "wm")
    loaded = WorldModels.load(tmp_path / "wm", env=env)
    assert loaded.policy.vae.image_output == "linear" and isinstance(loaded.policy.vae.decoder[-1], th.nn.Identity)
    frames = th.as_tensor(model.replay_buffer.observations[:8, 0])
    with th.no_grad():
        before = model.policy.vae.decode(model.policy.vae.encode(frames)[0])
        after = loaded.policy.vae.decode(loaded.policy.vae.encode(frames)[0])
    assert th.equal(before, after)


# ---------------------------------------------------------------------------------------------------- SB3 surface


def test_predict_carries_the_lstm_state_like_recurrent_policies():
    model = WorldModels("MlpPolicy", "CartPole-v1", seed=0, **TINY)
    model.learn(100)
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    obs = env.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (2,) and len(state) == 2 and all(x.shape == (2, 8) for x in state)
    stepped = state
    for _ in range(5):
        obs, *_ = env.step(actions)
        actions, stepped = model.predict(obs, state=stepped, episode_start=np.zeros(2, bool), deterministic=True)
    restart, restart_state = model.predict(obs, state=stepped, episode_start=np.array([True, False]), deterministic=True)
    fresh, fresh_state = model.predict(obs, state=None, deterministic=True)
    carried, carried_state = model.predict(obs, state=stepped, episode_start=np.zeros(2, bool), deterministic=True)
    assert np.allclose(restart_state[0][0], fresh_state[0][0]) and np.allclose(restart_state[0][1], carried_state[0][1])
    assert not np.allclose(carried_state[0][0], fresh_state[0][0])  # the memory of the last steps is used
    action, _ = model.predict(obs[0], deterministic=True)
    assert model.action_space.contains(int(action))
    with pytest.raises(ValueError, match="state is the LSTM"):
        model.predict(obs, state=(np.zeros((2, 8)),), episode_start=np.zeros(2, bool))
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2, deterministic=True)
    assert mean > 0


def test_box_actions_are_inside_the_bounds_and_log_the_losses_and_fitness(tmp_path):
    from stable_baselines3.common.logger import configure

    model = WorldModels("MlpPolicy", "Pendulum-v1", seed=0, controller_env="dream", **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(250)
    actions, _ = model.predict(np.stack([model.observation_space.sample() for _ in range(32)]))
    assert actions.shape == (32, 1) and np.all(np.abs(actions) <= 2.0)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0]
    for key in (
        "train/vae_loss",
        "train/vae_recon_loss",
        "train/vae_kl",
        "train/vae_active_units",
        "train/mdn_loss",
        "train/mdn_z_nll",
        "train/mdn_reward_loss",
        "train/mdn_done_loss",
        "train/fitness_mean",
        "train/fitness_max",
        "train/cma_sigma",
        "time/iterations",
        "rollout/ep_rew_mean",
    ):
        assert key in header, key


def test_a_collapsed_vae_is_reported_by_its_active_units():
    """Burda et al.'s active units: a V fitted on CartPole-v1 states uses several latent dimensions; one whose posterior
    mean no longer depends on the observation (the collapse measured on 64 x 64 CartPole frames, benchmarks/README.md)
    has none, and the run warns once with the fixes."""
    model = WorldModels(
        "MlpPolicy", "CartPole-v1", seed=0, learning_starts=500, gradient_steps=200, rnn_gradient_steps=1,
        n_generations=1, policy_kwargs=dict(z_dim=4, hidden_dim=8, net_arch=[32]),
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # a working V does not warn
        model.learn(500)
    assert model._check_active_units(200) >= 2  # what the fit logged as train/vae_active_units
    # the encoder's mean outputs made constant: the posterior mean is the same for every observation
    with th.no_grad():
        model.policy.vae.encoder[-1].weight[:4] = 0.0
    with pytest.warns(UserWarning, match=r"none of V's 4 latent dimensions is active .* Train V longer"):
        assert model._check_active_units(1) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # once per run
        assert model._check_active_units(1) == 0
    assert model.logger.name_to_value["train/vae_active_units"] == 0


def test_save_load_round_trip_and_continue(tmp_path):
    model = WorldModels("MlpPolicy", "CartPole-v1", seed=0, **TINY)
    model.learn(150)
    assert model._es is not None and len(model.fitness_history) >= 2
    assert float(model.policy.controller.params.abs().sum()) > 0  # CMA-ES moved the controller
    model.save(tmp_path / "wm")
    loaded = WorldModels.load(tmp_path / "wm", env=model.get_env())
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    for name in ("vae_optimizer", "mdn_optimizer"):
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
    # the CMA-ES search, the fitness history and the dream's start frames travel with the agent
    assert np.array_equal(loaded._es.mean, model._es.mean) and loaded.fitness_history == model.fitness_history
    gym_check_env(loaded.make_dream_env(max_episode_steps=5), skip_render_check=True)
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 210 and len(loaded.fitness_history) > len(model.fitness_history)
    # a loaded agent's search continues outside learn() too (SB3 makes its logger only when learning starts)
    fresh = WorldModels.load(tmp_path / "wm")
    n_before = len(fresh.fitness_history)
    fresh.evolve(2)
    assert len(fresh.fitness_history) == n_before + 2 and not np.array_equal(fresh._es.mean, model._es.mean)
    assert not fresh._custom_logger  # a later learn() still configures SB3's own logger


@pytest.mark.parametrize("controller_env", ["real", "dream"])
def test_one_seed_gives_one_run(controller_env):
    def run():
        model = WorldModels("MlpPolicy", "CartPole-v1", seed=3, controller_env=controller_env, **TINY)
        model.learn(300 if controller_env == "real" else 150)
        params = {k: v.clone() for k, v in model.policy.state_dict().items()}
        return model.replay_buffer.rewards.copy(), params, model.fitness_history

    (rewards_a, params_a, fitness_a), (rewards_b, params_b, fitness_b) = run(), run()
    assert np.array_equal(rewards_a, rewards_b) and fitness_a == fitness_b and len(fitness_a) >= 2
    assert all(th.equal(params_a[k], params_b[k]) for k in params_a)


class _Env(gym.Env):
    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space


@pytest.mark.parametrize(
    ("env", "match"),
    [
        (_Env(spaces.Box(0, 255, (96, 96, 3), np.uint8), spaces.Discrete(2)), r"64 x 64 uint8 images.*PixelObservation"),
        (_Env(spaces.Box(0, 1, (64, 64, 3), np.float32), spaces.Discrete(2)), r"64 x 64 uint8 images"),
        (_Env(spaces.Dict({"a": spaces.Box(-1, 1, (2,))}), spaces.Discrete(2)), "flat Box.*FlattenDictObservation"),
        (_Env(spaces.Box(-1, 1, (2,)), spaces.MultiDiscrete([2, 3])), "Box and Discrete action spaces"),
        (_Env(spaces.Box(-1, 1, (2,)), spaces.Box(-np.inf, np.inf, (1,))), "bounded Box"),
    ],
)
def test_unsupported_spaces_give_one_line_naming_the_fix(env, match):
    with pytest.raises(ValueError, match=match) as info:
        WorldModels("MlpPolicy", env)
    assert "\n" not in str(info.value)


def test_bad_arguments():
    with pytest.raises(ValueError, match=r"n_envs=1.*n_envs=2") as info:
        WorldModels("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="controller_env must be"):
        WorldModels("MlpPolicy", "CartPole-v1", controller_env="imagination")
    with pytest.raises(ValueError, match="n_collect_episodes must be >= 1"):
        WorldModels("MlpPolicy", "CartPole-v1", controller_env="dream", n_collect_episodes=0)
    with pytest.raises(ValueError, match="population_size"):
        WorldModels("MlpPolicy", "CartPole-v1", population_size=1)
    with pytest.raises(ValueError, match="sequence_length"):
        WorldModels("MlpPolicy", "CartPole-v1", sequence_length=1)
    with pytest.raises(ValueError, match="z_dim"):
        WorldModels("MlpPolicy", "CartPole-v1", policy_kwargs=dict(z_dim=0))
    with pytest.raises(ValueError, match="needs an env"):
        WorldModels("MlpPolicy")
    with pytest.raises(ValueError, match="no encoded start frames yet"):
        WorldModels("MlpPolicy", "CartPole-v1").make_dream_env()


# ---------------------------------------------------------------------------------------------------- learning


def test_cma_es_in_the_real_env_improves_the_fitness():
    """CartPole-v1 from states, CMA-ES scoring candidates on real episodes: the mean fitness of the last two
    generations is more than twice that of the first (measured, first -> last two: seed 0 10.8 -> 60, seed 1 11.5 ->
    51, seed 2 15.5 -> 52, in 6-7 generations; about 4 CPU-seconds)."""
    model = WorldModels(
        "MlpPolicy",
        "CartPole-v1",
        seed=0,
        controller_env="real",
        learning_starts=200,
        gradient_steps=50,
        rnn_gradient_steps=50,
        n_generations=4,
        population_size=8,
        n_rollouts=1,
        n_collect_episodes=1,
        policy_kwargs=dict(z_dim=4, hidden_dim=16, net_arch=[32]),
    )
    model.learn(2500)
    means = [row["mean"] for row in model.fitness_history]
    assert len(means) >= 6
    assert np.mean(means[-2:]) > 2 * means[0], means


def test_controller_trained_only_in_the_dream_beats_random_in_the_real_env():
    """One iteration: 1,000 random CartPole-v1 steps, V and M fitted, 15 CMA-ES generations inside the dream only.
    The controller then acts in the real env: random actions score about 22, a constant action about 9; seeds 0-2
    measured 72, 72 and 68 (in about 3 CPU-seconds each)."""
    model = WorldModels(
        "MlpPolicy",
        "CartPole-v1",
        seed=0,
        controller_env="dream",
        learning_starts=1000,
        gradient_steps=200,
        rnn_gradient_steps=300,
        sequence_length=16,
        n_generations=15,
        population_size=8,
        n_rollouts=4,
        dream_horizon=200,
        policy_kwargs=dict(z_dim=4, hidden_dim=16, net_arch=[32]),
    )
    model.learn(1000)
    assert model.num_timesteps == 1000 and len(model.fitness_history) == 15  # no real step after the random ones
    rng = np.random.default_rng(0)
    random_return = _returns(lambda obs, state, start: (int(rng.integers(2)), None))
    dream_trained = _returns(lambda obs, state, start: model.predict(obs, state, np.array([start]), True))
    assert random_return < 30
    assert dream_trained > 45, (dream_trained, random_return)
    mean, _ = evaluate_policy(model, Monitor(gym.make("CartPole-v1")), n_eval_episodes=5)
    assert mean > 30
