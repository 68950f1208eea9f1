"""The mixture-density head of EnsembleDynamicsModel (n_components > 1): the bimodal toy, errors, save/load, and the
default head left as it was."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import assert_chunked_sampling_matches
from torch.nn import functional as F

from sb3_mbrl import MBPO, PETS
from sb3_mbrl.common.models import EnsembleDynamicsModel

BOX1 = spaces.Box(-np.inf, np.inf, (1,), np.float32)
NOISE = 0.05  # a little noise around each mode, so that the NLLs are those of a density, not of two spikes
GRID = np.linspace(-0.9, 0.9, 19, dtype=np.float32)[:, None]


def zero_reward(obs, action, next_obs):
    return th.zeros(obs.shape[0])


def bimodal(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s uniform in [-1, 1], the action ignored (zero), s' = s + 1 or s - 1 with probability 0.5 each (+ noise)."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    sign = np.where(rng.uniform(size=(n, 1)) < 0.5, 1.0, -1.0)
    return s, np.zeros_like(s), (s + sign + NOISE * rng.standard_normal((n, 1))).astype(np.float32)


def toy_model(**kwargs) -> EnsembleDynamicsModel:
    return EnsembleDynamicsModel(BOX1, BOX1, n_members=2, n_elites=2, hidden_sizes=(32, 32), learn_reward=False,
                                 reward_fn=zero_reward, **kwargs)


HEADS = {"mse": dict(probabilistic=False), "gaussian": dict(probabilistic=True), "mixture": dict(n_components=2)}


@pytest.fixture(scope="module")
def fitted_heads():
    """The three heads fitted on the same data with the same budget (40 epochs, no early stop); held-out metrics."""
    train, test = bimodal(6000, seed=0), bimodal(2000, seed=1)
    models, metrics, fit_time = {}, {}, {}
    for name, kwargs in HEADS.items():
        th.manual_seed(0)
        model = toy_model(**kwargs)
        start = time.perf_counter()
        model.fit(*train, max_epochs=40, patience=40, generator=th.Generator().manual_seed(0))
        fit_time[name] = time.perf_counter() - start
        models[name] = model
        metrics[name] = model.evaluate(*test)
    return models, metrics, fit_time


def components_on_grid(model: EnsembleDynamicsModel) -> tuple[np.ndarray, np.ndarray]:
    """Each elite's component means of s' - s and weights on GRID, sorted by mean: ``(n_elites, 19, K)`` each."""
    x = model.input_normalizer.normalize(model.make_inputs(GRID, np.zeros_like(GRID)))
    with th.no_grad():
        means, _, log_weights = model.mixture_params(x, model.elite_idx)
    mu = (means[..., 0] * model.target_normalizer.std + model.target_normalizer.mean).numpy()
    order = np.argsort(mu, axis=-1)
    return np.take_along_axis(mu, order, -1), np.take_along_axis(log_weights.exp().numpy(), order, -1)


def test_bimodal_mse_head_collapses_to_the_mean(fitted_heads):
    models, _, _ = fitted_heads
    pred = models["mse"].sample(GRID, np.zeros_like(GRID), propagation="fixed", deterministic=True).next_obs.numpy()
    assert np.abs(pred - GRID).max() < 0.2  # s' = s: between the two outcomes, never one of them


def test_bimodal_mixture_recovers_both_modes_and_weights(fitted_heads):
    models, _, _ = fitted_heads
    mu, weights = components_on_grid(models["mixture"])
    assert np.abs(mu[..., 0] - (-1.0)).max() < 0.05, mu  # every elite, every grid state: s - 1 ...
    assert np.abs(mu[..., 1] - 1.0).max() < 0.05, mu  # ... and s + 1
    assert np.abs(weights - 0.5).max() < 0.05, weights


def test_bimodal_mixture_beats_the_gaussian_nll(fitted_heads):
    _, metrics, fit_time = fitted_heads
    # evaluate()'s held-out NLL: nats per target dimension, in the targets' units; the toy has one target dimension
    # (s' - s, the reward is not learned), so it is also per sample. The Gaussian cannot do better than
    # 0.5 * log(2 pi e (1 + NOISE^2)) = 1.42; the mixture about log 2 + 0.5 * log(2 pi e NOISE^2) = -0.88.
    assert metrics["mixture"]["nll"] <= metrics["gaussian"]["nll"] - 0.5, metrics
    assert "nll" not in metrics["mse"]
    # the conditional-mean MSE of the three heads is the same; the mixture's modes are each 2 away half the time
    assert metrics["mixture"]["mse"] == pytest.approx(metrics["gaussian"]["mse"], abs=0.05)
    assert metrics["mixture"]["mse_mode"] > 1.5 * metrics["mixture"]["mse"]
    assert sum(fit_time.values()) < 60, fit_time


def test_bimodal_mixture_samples_hit_both_modes(fitted_heads):
    models, _, _ = fitted_heads
    mixture, gaussian = models["mixture"], models["gaussian"]
    obs = np.repeat(GRID, 100, 0)
    act = np.zeros_like(obs)
    delta = (mixture.sample(obs, act, generator=th.Generator().manual_seed(0)).next_obs.numpy() - obs)[:, 0]
    assert 0.4 < (delta > 0.5).mean() < 0.6 and 0.4 < (delta < -0.5).mean() < 0.6
    assert (np.abs(delta) < 0.5).mean() < 0.02  # few samples near the mean
    # the single Gaussian's samples fill the gap between the modes
    g_delta = (gaussian.sample(obs, act, generator=th.Generator().manual_seed(0)).next_obs.numpy() - obs)[:, 0]
    assert (np.abs(g_delta) < 0.5).mean() > 0.3
    # the same generator gives the same samples
    again = mixture.sample(obs, act, generator=th.Generator().manual_seed(0)).next_obs.numpy() - obs
    assert np.array_equal(delta, again[:, 0])


def test_mixture_deterministic_is_a_mode_and_mean_propagation_the_expectation(fitted_heads):
    models, _, _ = fitted_heads
    model = models["mixture"]
    act = np.zeros_like(GRID)
    for propagation in ("fixed", "random"):
        det = model.sample(GRID, act, propagation=propagation, deterministic=True,
                           generator=th.Generator().manual_seed(1)).next_obs.numpy() - GRID
        assert np.all(np.abs(np.abs(det) - 1.0) < 0.05), det  # the most likely component's mean: s + 1 or s - 1
    mean = model.sample(GRID, act, propagation="mean").next_obs.numpy() - GRID
    assert np.abs(mean).max() < 0.1  # the elites' mixture means: the conditional mean
    # forward() and the disagreement see the mixture's moments: total std sqrt(1 + NOISE^2) ~ 1
    x = model.input_normalizer.normalize(model.make_inputs(GRID, act))
    with th.no_grad():
        _, logvar = model(x, model.elite_idx)
    total_std = (th.exp(0.5 * logvar) * model.target_normalizer.std).numpy()
    assert np.abs(total_std - 1.0).max() < 0.1, total_std
    sample = model.sample(GRID, act, propagation="fixed", return_disagreement=True)
    assert sample.disagreement is not None and sample.disagreement.shape == (19,)
    assert th.isfinite(sample.disagreement).all()


def test_mixture_chunked_sampling_matches_single_batch(fitted_heads):
    model = fitted_heads[0]["mixture"]
    obs = np.repeat(GRID, 10, 0)
    act = np.zeros_like(obs)
    assert_chunked_sampling_matches(model, obs, act, chunk_rows=32)


def test_mixture_fit_reports_holdout_nll_and_selects_elites_by_it():
    obs, act, nxt = bimodal(600, seed=2)
    th.manual_seed(0)
    model = EnsembleDynamicsModel(BOX1, BOX1, n_members=3, n_elites=1, hidden_sizes=(16,), learn_reward=False,
                                  reward_fn=zero_reward, n_components=3)
    # holdout_ratio=0: the holdout scores are those of the whole (training) data
    metrics = model.fit(obs, act, nxt, max_epochs=3, holdout_ratio=0.0, generator=th.Generator().manual_seed(0))
    assert metrics["epochs"] == 3 and np.isfinite(metrics["holdout_mse"])
    x = model.input_normalizer.normalize(model.make_inputs(obs, act))
    y = model.target_normalizer.normalize(model.make_targets(obs, nxt, None))
    with th.no_grad():
        nll = model.nll(x, y)  # (n_members, n): nats per target dimension, normalised units
    assert int(model.elite_idx[0]) == int(nll.mean(dim=1).argmin())  # the elite: the lowest NLL, not MSE
    assert metrics["holdout_nll"] == pytest.approx(nll.mean(dim=1).min().item(), abs=1e-5)
    # nll() agrees with the loss: 2 * NLL - log(2 pi) per target dimension, as the single Gaussian's loss
    with th.no_grad():
        _, per_member = model.loss(x[:50].expand(3, -1, -1), y[:50].expand(3, -1, -1))
    assert th.allclose(per_member, (2 * nll[:, :50] - np.log(2 * np.pi)).mean(dim=1), atol=1e-5)


# ---------------------------------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------------------------------


def test_mixture_needs_probabilistic_and_a_positive_count():
    with pytest.raises(ValueError, match=r"n_components=2 .*needs probabilistic=True: pass probabilistic=True"):
        toy_model(n_components=2, probabilistic=False)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="n_components must be an integer >= 1"):
            toy_model(n_components=bad)
    # through an algorithm whose default model is deterministic: the message names the model_kwargs to pass
    with pytest.raises(ValueError, match=r"MBPO: model_kwargs n_components=3 .*MBPO's default model is "
                                         r"deterministic.*probabilistic=True, n_components=3"):
        MBPO("MlpPolicy", "Pendulum-v1", model_kwargs=dict(n_components=3))


# ---------------------------------------------------------------------------------------------------------------
# save / load through the algorithms
# ---------------------------------------------------------------------------------------------------------------

TINY_MODEL = dict(n_members=2, n_elites=1, hidden_sizes=[16])


@pytest.mark.parametrize("algo", ["PETS", "MBPO"])
def test_mixture_save_load_identical_predictions(algo, tmp_path):
    if algo == "PETS":
        agent = PETS("MPCPolicy", "Pendulum-v1", model_kwargs=dict(n_components=2, **TINY_MODEL),
                     model_fit_kwargs=dict(max_epochs=2), planner_kwargs=dict(population_size=20, iterations=2),
                     horizon=5, n_particles=2, learning_starts=50, model_train_freq=50, seed=0)
        agent.learn(100)  # random steps, a fit, then planning through the mixture
    else:
        agent = MBPO("MlpPolicy", "Pendulum-v1", model_kwargs=dict(probabilistic=True, n_components=3, **TINY_MODEL),
                     model_fit_kwargs=dict(max_epochs=2), learning_starts=100, gradient_steps=1, batch_size=32,
                     policy_kwargs=dict(net_arch=[16]), model_train_freq=100, rollouts_per_step=4, epoch_length=100,
                     seed=0)
        agent.learn(200)  # two fits and imagined rollouts through the mixture
    assert agent.model_based_state.n_fits >= 1
    k = 2 if algo == "PETS" else 3
    assert agent.dynamics_model.n_components == k
    agent.save(tmp_path / "agent.zip")
    loaded = type(agent).load(tmp_path / "agent.zip", env=agent.get_env())
    model, clone = agent.dynamics_model, loaded.dynamics_model
    assert clone.n_components == k and clone.net.layers[-1].weight.shape[-1] == 2 * k * clone.target_dim + k
    for key, value in model.state_dict().items():
        assert th.equal(value, clone.state_dict()[key]), key
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    act = np.random.default_rng(1).uniform(-1, 1, size=(8, 1)).astype(np.float32)
    for propagation in ("fixed", "random", "mean"):
        a = model.sample(obs, act, propagation, deterministic=True, generator=th.Generator().manual_seed(2))
        b = clone.sample(obs, act, propagation, deterministic=True, generator=th.Generator().manual_seed(2))
        assert th.equal(a.next_obs, b.next_obs) and th.equal(a.reward, b.reward), propagation
    a = model.sample(obs, act, "random", generator=th.Generator().manual_seed(3))
    b = clone.sample(obs, act, "random", generator=th.Generator().manual_seed(3))
    assert th.equal(a.next_obs, b.next_obs)


# ---------------------------------------------------------------------------------------------------------------
# the default head is unchanged
# ---------------------------------------------------------------------------------------------------------------


def test_default_head_is_the_single_gaussian_as_before():
    train = bimodal(400, seed=3)
    models = {}
    for name, kwargs in (("default", {}), ("explicit", dict(n_components=1))):
        th.manual_seed(0)
        models[name] = toy_model(**kwargs)
        models[name].fit(*train, max_epochs=2, generator=th.Generator().manual_seed(0))
    default, explicit = models["default"], models["explicit"]
    # the same parameters, of the same shapes as before the mixture head existed (mean and log-variance outputs)
    assert default.net.layers[-1].weight.shape == (2, 32, 2 * default.target_dim)
    assert set(default.state_dict()) == set(explicit.state_dict())
    for key, value in default.state_dict().items():
        assert th.equal(value, explicit.state_dict()[key]), key
    # forward() is the Gaussian head's formula on the network's output, and the loss its NLL
    x = default.input_normalizer.normalize(default.make_inputs(train[0][:20], train[1][:20]))
    y = default.target_normalizer.normalize(default.make_targets(train[0][:20], train[2][:20], None))
    with th.no_grad():
        out = default.net(x)
        mean, logvar = default(x)
        t = default.target_dim
        ref = default.max_logvar - F.softplus(default.max_logvar - out[..., t:])
        ref = default.min_logvar + F.softplus(ref - default.min_logvar)
        assert th.equal(mean, out[..., :t]) and th.equal(logvar, ref)
        _, per_member = default.loss(x.expand(2, -1, -1), y.expand(2, -1, -1))
        assert th.equal(per_member, (((mean - y) ** 2) * th.exp(-logvar) + logvar).mean(dim=(1, 2)))
    # samples: identical, with the Gaussian noise of the same generator
    for propagation in ("fixed", "random", "mean"):
        for deterministic in (False, True):
            a = default.sample(GRID, np.zeros_like(GRID), propagation, deterministic, th.Generator().manual_seed(4))
            b = explicit.sample(GRID, np.zeros_like(GRID), propagation, deterministic, th.Generator().manual_seed(4))
            assert th.equal(a.next_obs, b.next_obs), (propagation, deterministic)
    noisy = default.sample(GRID, np.zeros_like(GRID), "fixed", generator=th.Generator().manual_seed(4)).next_obs
    det = default.sample(GRID, np.zeros_like(GRID), "fixed", deterministic=True).next_obs
    x_grid = default.input_normalizer.normalize(default.make_inputs(GRID, np.zeros_like(GRID)))
    with th.no_grad():
        _, logvar_grid = default(x_grid, default.elite_idx)
    std = th.exp(0.5 * logvar_grid) * default.target_normalizer.std  # (n_elites, 19, 1)
    rows = th.arange(19) % default.n_elites  # "fixed": row r uses elite r % n_elites
    noise = th.randn((19, 1), generator=th.Generator().manual_seed(4))
    assert th.allclose(noisy, det + std[rows, th.arange(19)] * noise, atol=1e-6)
