import io

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import assert_chunked_sampling_matches
from stable_baselines3.common.logger import Logger

from sb3_mbrl.common.models import (
    EnsembleDynamicsModel,
    EnsembleMLP,
    ModelFitError,
    ModelPredictionError,
)

BOX1 = spaces.Box(-np.inf, np.inf, (1,), np.float32)


def zero_reward(obs, action, next_obs):
    return th.zeros(obs.shape[0])


def collect(env_id: str, n: int, seed: int = 0, **make_kwargs):
    env = gym.make(env_id, **make_kwargs)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    data = {k: [] for k in ("obs", "act", "next", "rew", "term")}
    for _ in range(n):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for k, v in zip(data, (obs, action, next_obs, reward, terminated), strict=True):
            data[k].append(v)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    return env, {k: np.asarray(v, dtype=np.float32) for k, v in data.items()}


@pytest.fixture(scope="module")
def pendulum():
    return collect("Pendulum-v1", 5000)


def small_model(env, **kwargs):
    kwargs.setdefault("n_members", 5)
    kwargs.setdefault("n_elites", 3)
    kwargs.setdefault("hidden_sizes", (64, 64))
    return EnsembleDynamicsModel(env.observation_space, env.action_space, **kwargs)


@pytest.mark.parametrize("autocast_dtype", [None, th.bfloat16], ids=["fp32", "bf16"])
def test_pendulum_holdout_r2(pendulum, autocast_dtype):
    env, d = pendulum
    th.manual_seed(0)
    model = small_model(env, autocast_dtype=autocast_dtype)
    model.fit(d["obs"][:4000], d["act"][:4000], d["next"][:4000], d["rew"][:4000], max_epochs=60,
              generator=th.Generator().manual_seed(0))
    metrics = model.evaluate(d["obs"][4000:], d["act"][4000:], d["next"][4000:], d["rew"][4000:])
    assert metrics["r2_delta"] >= 0.95, metrics
    assert metrics["r2_reward"] >= 0.9, metrics


@pytest.fixture(scope="module")
def toy_model():
    """1-d heteroscedastic toy: delta = sin(3x) + sigma(x) * eps, x in [-1, 1]."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(4000, 1)).astype(np.float32)
    y = np.sin(3 * x) + toy_sigma(x) * rng.standard_normal(x.shape)
    th.manual_seed(0)
    model = EnsembleDynamicsModel(BOX1, BOX1, n_members=5, n_elites=5, hidden_sizes=(64, 64), learn_reward=False,
                                  reward_fn=zero_reward)
    model.fit(x, np.zeros_like(x), (x + y).astype(np.float32), max_epochs=200, patience=20,
              generator=th.Generator().manual_seed(0))
    return model


def toy_sigma(x):
    return 0.05 + 0.25 * (x + 1) / 2


def test_heteroscedastic_std(toy_model):
    model = toy_model
    grid = np.linspace(-0.9, 0.9, 19, dtype=np.float32)[:, None]
    x = model.input_normalizer.normalize(model.make_inputs(grid, np.zeros_like(grid)))
    with th.no_grad():
        _, logvar = model(x, model.elite_idx)
    pred_std = (th.exp(0.5 * logvar) * model.target_normalizer.std).mean(0)[:, 0].numpy()
    ratio = pred_std / toy_sigma(grid[:, 0])
    assert np.all(np.abs(ratio - 1) <= 0.2), ratio


def test_epistemic_disagreement(toy_model):
    inside = np.linspace(-0.9, 0.9, 19, dtype=np.float32)[:, None]
    far = np.array([[4.0], [5.0], [-4.0], [-5.0]], dtype=np.float32)
    d_in = toy_model.sample(inside, np.zeros_like(inside), return_disagreement=True).disagreement.mean()
    d_out = toy_model.sample(far, np.zeros_like(far), return_disagreement=True).disagreement.mean()
    assert d_out >= 3 * d_in, (d_in, d_out)


def test_batched_ensemble_equals_per_member_loop():
    th.manual_seed(1)
    net = EnsembleMLP(4, 5, 3, hidden_sizes=(16, 8), activation="silu")
    x = th.randn(4, 11, 5)
    out = net(x)
    for e in range(4):
        h = x[e]
        for i, layer in enumerate(net.layers):
            h = h @ layer.weight[e] + layer.bias[e]
            if i < len(net.layers) - 1:
                h = th.nn.functional.silu(h)
        assert th.allclose(out[e], h, atol=1e-5)
    # member subsets and shared inputs
    members = th.tensor([2, 0])
    assert th.allclose(net(x[0], members), th.stack([out_shared(net, x[0], 2), out_shared(net, x[0], 0)]), atol=1e-5)


def out_shared(net, x, e):
    return net(x.unsqueeze(0).expand(net.n_members, -1, -1))[e]


@pytest.fixture(scope="module")
def fitted(pendulum):
    env, d = pendulum
    th.manual_seed(0)
    model = small_model(env)
    model.fit(d["obs"], d["act"], d["next"], d["rew"], max_epochs=5, generator=th.Generator().manual_seed(0))
    return env, d, model


def member_mean(model, obs, act, member):
    x = model.input_normalizer.normalize(model.make_inputs(obs, act))
    with th.no_grad():
        mean, _ = model(x)
    pred = model.target_normalizer.denormalize(mean[member])
    return th.as_tensor(obs) + pred[:, : model.obs_dim], pred[:, model.obs_dim]


def test_propagation_fixed(fitted):
    _, d, model = fitted
    obs, act = d["obs"][:12], d["act"][:12]
    s = model.sample(obs, act, propagation="fixed", deterministic=True)
    for r in range(12):
        member = int(model.elite_idx[r % model.n_elites])
        ref_next, ref_rew = member_mean(model, obs[r : r + 1], act[r : r + 1], member)
        assert th.allclose(s.next_obs[r], ref_next[0], atol=1e-5)
        assert th.allclose(s.reward[r], ref_rew[0], atol=1e-5)
    again = model.sample(obs, act, propagation="fixed", deterministic=True)
    assert th.equal(s.next_obs, again.next_obs)


def test_propagation_random_uses_random_elites(fitted):
    _, d, model = fitted
    obs, act = np.repeat(d["obs"][:1], 200, 0), np.repeat(d["act"][:1], 200, 0)
    s = model.sample(obs, act, propagation="random", deterministic=True, generator=th.Generator().manual_seed(3))
    refs = th.stack([member_mean(model, obs[:1], act[:1], int(e))[0][0] for e in model.elite_idx])
    # every row equals one of the elites' predictions, and several elites are used
    dist = (s.next_obs[:, None, :] - refs[None]).abs().sum(-1)
    assert th.all(dist.min(dim=1).values < 1e-5)
    used = dist.argmin(dim=1).unique()
    assert len(used) == model.n_elites
    # reproducible from a generator
    s2 = model.sample(obs, act, propagation="random", deterministic=True, generator=th.Generator().manual_seed(3))
    assert th.equal(s.next_obs, s2.next_obs)
    # with disagreement requested, random assignment still picks elites' predictions
    s3 = model.sample(obs, act, propagation="random", deterministic=True, return_disagreement=True)
    dist3 = (s3.next_obs[:, None, :] - refs[None]).abs().sum(-1)
    assert th.all(dist3.min(dim=1).values < 1e-5)
    assert s3.disagreement.shape == (200,)


def test_propagation_mean_and_sampling_noise(fitted):
    _, d, model = fitted
    obs, act = d["obs"][:8], d["act"][:8]
    s = model.sample(obs, act, propagation="mean")
    refs = th.stack([member_mean(model, obs, act, int(e))[0] for e in model.elite_idx]).mean(0)
    assert th.allclose(s.next_obs, refs, atol=1e-5)
    noisy = model.sample(obs, act, propagation="fixed", deterministic=False, generator=th.Generator().manual_seed(0))
    det = model.sample(obs, act, propagation="fixed", deterministic=True)
    assert not th.allclose(noisy.next_obs, det.next_obs)
    with pytest.raises(ValueError, match="propagation"):
        model.sample(obs, act, propagation="ts2")


def test_save_load_identical_predictions(fitted):
    env, d, model = fitted
    buffer = io.BytesIO()
    th.save(model.state_dict(), buffer)
    buffer.seek(0)
    clone = small_model(env)
    clone.load_state_dict(th.load(buffer))
    assert th.equal(clone.elite_idx, model.elite_idx)
    assert th.equal(clone.input_normalizer.mean, model.input_normalizer.mean)
    a = model.sample(d["obs"][:50], d["act"][:50], propagation="fixed", generator=th.Generator().manual_seed(5))
    b = clone.sample(d["obs"][:50], d["act"][:50], propagation="fixed", generator=th.Generator().manual_seed(5))
    assert th.equal(a.next_obs, b.next_obs) and th.equal(a.reward, b.reward)


def test_fit_is_reproducible_and_logs(pendulum):
    env, d = pendulum
    logger = Logger(folder=None, output_formats=[])
    results = []
    for _ in range(2):
        th.manual_seed(7)
        model = small_model(env, hidden_sizes=(16,))
        metrics = model.fit(d["obs"][:500], d["act"][:500], d["next"][:500], d["rew"][:500], max_epochs=3,
                            generator=th.Generator().manual_seed(7), logger=logger)
        results.append(model.sample(d["obs"][:20], d["act"][:20], generator=th.Generator().manual_seed(1)).next_obs)
    assert th.equal(results[0], results[1])
    for key in ("model/train_loss", "model/holdout_loss", "model/holdout_mse", "model/epochs"):
        assert key in logger.name_to_value
    assert metrics["epochs"] == 3


def test_fit_caps_and_early_stopping(pendulum):
    env, d = pendulum
    model = small_model(env, hidden_sizes=(16,))
    metrics = model.fit(d["obs"][:1000], d["act"][:1000], d["next"][:1000], d["rew"][:1000], max_steps=7)
    assert metrics["train_steps"] == 7
    metrics = model.fit(d["obs"][:1000], d["act"][:1000], d["next"][:1000], d["rew"][:1000], patience=1,
                        improvement_threshold=10.0)  # nothing can improve by 1000 %: stops after `patience` epochs
    assert metrics["epochs"] == 1
    # min_steps: early stopping waits for 50 gradient steps (1000 rows, 800 trained on, batch 256: 4 steps an epoch)
    metrics = model.fit(d["obs"][:1000], d["act"][:1000], d["next"][:1000], d["rew"][:1000], patience=1,
                        improvement_threshold=10.0, min_steps=50)
    assert metrics["train_steps"] == 52 and metrics["epochs"] == 13
    # ... and the explicit caps still win over it
    metrics = model.fit(d["obs"][:1000], d["act"][:1000], d["next"][:1000], d["rew"][:1000], min_steps=50, max_epochs=2)
    assert metrics["epochs"] == 2


def test_discrete_actions_one_hot_and_learned_termination():
    env, d = collect("CartPole-v1", 3000)
    th.manual_seed(0)
    model = EnsembleDynamicsModel(env.observation_space, env.action_space, n_members=3, n_elites=2,
                                  hidden_sizes=(64, 64), learn_termination=True)
    assert model.in_dim == 4 + 2
    x = model.make_inputs(d["obs"][:3], d["act"][:3].astype(np.int64))
    assert th.equal(x[:, 4:].sum(1), th.ones(3))
    model.fit(d["obs"], d["act"].astype(np.int64), d["next"], d["rew"], d["term"], max_epochs=40,
              generator=th.Generator().manual_seed(0))
    s = model.sample(d["obs"], d["act"].astype(np.int64), propagation="mean")
    truth = d["term"].astype(bool)
    recall = s.terminated.numpy()[truth].mean()
    specificity = (~s.terminated.numpy()[~truth]).mean()
    assert recall >= 0.6 and specificity >= 0.97, (recall, specificity)


def test_known_termination_fn_used(pendulum):
    env, d = pendulum
    model = small_model(env, termination_fn=lambda o, a, n: n[:, 0] > 0.0)
    s = model.sample(d["obs"][:100], d["act"][:100])
    assert th.equal(s.terminated, s.next_obs[:, 0] > 0.0)


def test_bad_input_raises(pendulum):
    env, d = pendulum
    model = small_model(env)
    with pytest.raises(ValueError, match=r"\(batch, 3\)"):
        model.sample(np.zeros((4, 2), np.float32), np.zeros((4, 1), np.float32))
    with pytest.raises(ValueError, match="floating point"):
        model.sample(np.zeros((4, 3), np.int64), np.zeros((4, 1), np.float32))
    with pytest.raises(ValueError, match="batch sizes"):
        model.fit(d["obs"][:10], d["act"][:9], d["next"][:10], d["rew"][:10])
    bad = d["next"][:100].copy()
    bad[17, 1] = np.nan
    with pytest.raises(ValueError, match="NaN/inf in 1 rows"):
        model.fit(d["obs"][:100], d["act"][:100], bad, d["rew"][:100])
    with pytest.raises(ValueError, match="FlattenObservation"):
        EnsembleDynamicsModel(spaces.Dict({"a": BOX1}), BOX1)
    with pytest.raises(ValueError, match="DynaQ"):
        EnsembleDynamicsModel(spaces.Discrete(4), BOX1)
    with pytest.raises(ValueError, match="Box and Discrete"):
        EnsembleDynamicsModel(BOX1, spaces.MultiDiscrete([2, 2]))
    with pytest.raises(ValueError, match="n_elites"):
        EnsembleDynamicsModel(BOX1, BOX1, n_members=3, n_elites=4)
    with pytest.raises(ValueError, match="shape"):
        small_model(env, termination_fn=lambda o, a, n: n[:2, 0] > 0).sample(d["obs"][:5], d["act"][:5])


def test_nan_prediction_detected(fitted):
    env, d, _ = fitted
    model = small_model(env)
    with th.no_grad():
        model.net.layers[-1].bias.fill_(float("nan"))
    with pytest.raises(ModelPredictionError, match="NaN/inf"):
        model.sample(d["obs"][:5], d["act"][:5])


def test_diverging_fit_restores_model(pendulum, monkeypatch):
    env, d = pendulum
    model = small_model(env, hidden_sizes=(16,))
    model.fit(d["obs"][:300], d["act"][:300], d["next"][:300], d["rew"][:300], max_epochs=2)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    original = type(model).loss
    calls = {"n": 0}

    def exploding_loss(self, *args, **kwargs):
        total, per_member = original(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] > 3:  # let a few steps happen (weights change), then blow up
            total = total * float("inf")
        return total, per_member

    monkeypatch.setattr(type(model), "loss", exploding_loss)
    with pytest.raises(ModelFitError, match="diverged"):
        model.fit(d["obs"][:300], d["act"][:300], d["next"][:300], d["rew"][:300], max_epochs=5)
    for k, v in model.state_dict().items():
        assert th.equal(v, before[k]), k


def test_chunked_sampling_matches_single_batch(fitted):
    _, d, model = fitted
    obs, act = d["obs"][:500], d["act"][:500]
    assert_chunked_sampling_matches(model, obs, act, chunk_rows=64)


def angle_as_sin_cos(obs):
    return th.cat([th.sin(obs[:, :1]), th.cos(obs[:, :1]), obs[:, 1:]], dim=-1)


def test_obs_preprocess_generalises_across_revolutions():
    # A pendulum whose angle is not wrapped: trained on theta in [-pi, pi], asked about theta + 2 pi. The dynamics are
    # periodic in theta; the network only sees that through the sine/cosine preprocessing.
    space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    rng = np.random.default_rng(0)

    def data(n, offset):
        theta = rng.uniform(-np.pi, np.pi, n) + offset
        omega = rng.uniform(-2, 2, n)
        act = rng.uniform(-1, 1, (n, 1))
        d_omega = 0.05 * (-9.8 * np.sin(theta) + act[:, 0])
        obs = np.stack([theta, omega], 1)
        nxt = np.stack([theta + 0.05 * (omega + d_omega), omega + d_omega], 1)
        return obs.astype(np.float32), act.astype(np.float32), nxt.astype(np.float32)

    train, test = data(3000, 0.0), data(1000, 2 * np.pi)
    errors = {}
    for name, fn in (("raw", None), ("sin_cos", angle_as_sin_cos)):
        th.manual_seed(0)
        model = EnsembleDynamicsModel(space, BOX1, n_members=3, n_elites=3, hidden_sizes=(64, 64),
                                      learn_reward=False, reward_fn=zero_reward, obs_preprocess=fn)
        assert model.in_dim == (3 if fn is None else 4)
        model.fit(*train, max_epochs=40, generator=th.Generator().manual_seed(0))
        pred = model.sample(test[0], test[1], propagation="mean").next_obs.numpy()
        errors[name] = float(np.mean((pred[:, 1] - test[2][:, 1]) ** 2))
    # the preprocessed model predicts the velocity change a revolution away; the raw one extrapolates
    assert errors["sin_cos"] < 0.1 * errors["raw"], errors
    assert errors["sin_cos"] < 1e-3, errors


def test_obs_preprocess_bad_input():
    space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    with pytest.raises(ValueError, match=r"\(batch, d\) tensor"):
        EnsembleDynamicsModel(space, BOX1, learn_reward=False, reward_fn=zero_reward,
                              obs_preprocess=lambda obs: obs.sum(dim=-1))
    with pytest.raises(ValueError, match="termination_fn"):
        EnsembleDynamicsModel(space, BOX1, learn_termination=True, obs_preprocess=angle_as_sin_cos)


def test_fit_signature_is_the_trainers():
    import inspect

    from sb3_mbrl.common.models import fit_dynamics_model

    fit = list(inspect.signature(EnsembleDynamicsModel.fit).parameters)
    trainer = list(inspect.signature(fit_dynamics_model).parameters)
    assert fit[0] == "self" and trainer[0] == "model"
    assert fit[1:] == trainer[1:]  # same arguments in the same order: nothing hidden behind **kwargs


def cliff_walking_one_hot(n: int = 3000, seed: int = 0):
    """Random-action transitions of CliffWalking-v1 (100-step episodes) with one-hot states: deterministic,
    discontinuous moves (a step into the cliff returns the agent to the start) and a rare large reward (-100 against
    -1)."""
    _, d = collect("CliffWalking-v1", n, seed, max_episode_steps=100)
    eye = np.eye(48, dtype=np.float32)
    return eye[d["obs"].astype(int)], d["act"].astype(int), eye[d["next"].astype(int)], d["rew"]


def test_beta_nll_fits_the_means_that_the_plain_nll_leaves_to_the_variance():
    obs, act, next_obs, rew = cliff_walking_one_hot()
    box = spaces.Box(0.0, 1.0, (48,), np.float32)
    scores = {}
    for beta in (0.0, 1.0):
        th.manual_seed(0)
        model = EnsembleDynamicsModel(box, spaces.Discrete(4), n_members=5, n_elites=3, hidden_sizes=(64, 64),
                                      nll_beta=beta)
        model.fit(obs, act, next_obs, rew, max_steps=1000, generator=th.Generator().manual_seed(0))
        pred = model.sample(obs, act, propagation="mean", deterministic=True)
        cliff = rew < -50
        scores[beta] = (
            float((pred.next_obs.numpy().argmax(1) == next_obs.argmax(1)).mean()),
            float(pred.reward.numpy().reshape(-1)[cliff].mean()),
        )
    # the plain NLL explains the hard rows by their variance: under half the next states right, the -100 reward
    # predicted as about -27; beta = 1 fits them (measured: 0.38 / -28 against 0.99 / -94)
    assert scores[0.0][0] < 0.6 and scores[0.0][1] > -50, scores
    assert scores[1.0][0] >= 0.95 and scores[1.0][1] < -85, scores


def test_nll_beta_bad_input():
    with pytest.raises(ValueError, match="nll_beta must be in"):
        EnsembleDynamicsModel(BOX1, BOX1, nll_beta=2.0)
    with pytest.raises(ValueError, match="needs probabilistic=True"):
        EnsembleDynamicsModel(BOX1, BOX1, probabilistic=False, nll_beta=0.5)
    with pytest.raises(ValueError, match="needs probabilistic=True and n_components=1"):
        EnsembleDynamicsModel(BOX1, BOX1, n_components=3, nll_beta=0.5)
