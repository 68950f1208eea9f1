"""Weighting recent data in the dynamics-model fit (``fit(..., recency_half_life=H)``), for non-stationary dynamics."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_mbrl import MBPO, PETS
from sb3_mbrl.common.model_settings import resolve_model_fit_kwargs
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.common.models.trainer import recency_resample, recency_weights

BOX1 = spaces.Box(-np.inf, np.inf, (1,), np.float32)
ACT1 = spaces.Box(-1.0, 1.0, (1,), np.float32)


def toy(n_before: int, n_after: int, seed: int) -> dict[str, np.ndarray]:
    """``s' = s + a`` for the first ``n_before`` rows, ``s' = s - a`` after (plus noise of std 0.01)."""
    rng = np.random.default_rng(seed)
    n = n_before + n_after
    s = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    sign = np.where(np.arange(n) < n_before, 1.0, -1.0).astype(np.float32)[:, None]
    s_next = s + sign * a + rng.normal(0, 0.01, (n, 1)).astype(np.float32)
    return {"obs": s, "actions": a, "next_obs": s_next}


def model(seed: int = 0) -> EnsembleDynamicsModel:
    th.manual_seed(seed)
    return EnsembleDynamicsModel(BOX1, ACT1, n_members=3, n_elites=2, hidden_sizes=(32, 32), learn_reward=False,
                                 reward_fn=lambda o, a, n: o.new_zeros(o.shape[0]), device="cpu")


def fit(m: EnsembleDynamicsModel, d: dict, seed: int = 0, **kwargs) -> dict[str, float]:
    return m.fit(d["obs"], d["actions"], d["next_obs"], generator=th.Generator().manual_seed(seed), **kwargs)


def test_default_fit_unchanged_with_explicit_none():
    d = toy(300, 0, seed=0)
    m1, m2 = model(), model()
    r1 = fit(m1, d, max_epochs=3)
    r2 = fit(m2, d, max_epochs=3, recency_half_life=None)
    for k, v in m1.state_dict().items():
        assert th.equal(v, m2.state_dict()[k]), k
    r1.pop("fit_time"), r2.pop("fit_time")
    assert r1 == r2


def test_recency_weights():
    w = recency_weights(5, 2.0)
    assert w.dtype == th.float64
    assert th.allclose(w, th.tensor([0.25, 2**-1.5, 0.5, 2**-0.5, 1.0], dtype=th.float64))


def test_resample_is_dominated_by_recent_rows():
    n, half_life = 4000, 100.0
    rows = th.randperm(n, generator=th.Generator().manual_seed(0))[: int(0.8 * n)]
    drawn = recency_resample(rows, n, half_life, n_draws=5, generator=th.Generator().manual_seed(1))
    assert drawn.shape == (5, rows.shape[0])
    age = (n - 1 - rows[drawn]).double()
    # the ages of a half-life H weighting are about exponential with median H
    assert age.median() < 2 * half_life
    assert (age < 10 * half_life).double().mean() > 0.99
    # members draw different resamples
    assert not th.equal(drawn[0], drawn[1])
    # a huge half-life draws about uniformly
    flat = recency_resample(rows, n, 1e9, n_draws=1, generator=th.Generator().manual_seed(1))
    assert abs((n - 1 - rows[flat]).double().median().item() - n / 2) < 0.1 * n


def test_recency_weighted_fit_tracks_a_switch_better():
    d = toy(2000, 250, seed=1)
    new = toy(0, 500, seed=2)
    errors = {}
    for half_life in (None, 50.0):
        m = model(seed=3)
        fit(m, d, max_epochs=30, patience=30, recency_half_life=half_life)
        pred = m.sample(new["obs"], new["actions"], propagation="mean", deterministic=True).next_obs.numpy()
        errors[half_life] = float(np.sqrt(((pred - new["next_obs"]) ** 2).mean()))
    # the unweighted fit sees 11 % new data and predicts mostly the old dynamics (s + a: RMSE about 2 |a|, 1); with a
    # half-life of 50 rows the old rows keep 2 ** (-250 / 50) = 3 % of the weight (conditional-mean bias ~0.04)
    assert errors[50.0] < 0.2 * errors[None], errors
    assert errors[50.0] < 0.15, errors


@pytest.mark.parametrize("kwargs", [dict(bootstrap=False), dict(holdout_ratio=0.0), dict(n_components=2)])
def test_weighted_fit_runs_with_other_settings(kwargs):
    d = toy(200, 100, seed=0)
    n_components = kwargs.pop("n_components", 1)
    th.manual_seed(0)
    m = EnsembleDynamicsModel(BOX1, ACT1, n_members=2, n_elites=1, hidden_sizes=(16,), learn_reward=False,
                              reward_fn=lambda o, a, n: o.new_zeros(o.shape[0]), device="cpu",
                              n_components=n_components)
    metrics = fit(m, d, max_epochs=2, recency_half_life=20.0, **kwargs)
    assert np.isfinite(metrics["holdout_mse"])


@pytest.mark.parametrize("value", [0, 0.0, -1.0, float("nan"), float("inf"), True, "100", [100]])
def test_invalid_half_life_refused(value):
    d = toy(50, 0, seed=0)
    with pytest.raises(ValueError, match="recency_half_life must be None .* or a finite number of rows > 0") as err:
        fit(model(), d, max_epochs=1, recency_half_life=value)
    assert "\n" not in str(err.value)


def test_invalid_half_life_refused_at_construction():
    with pytest.raises(ValueError, match="^MBPO: model_fit_kwargs recency_half_life must be None"):
        MBPO("MlpPolicy", "Pendulum-v1", model_fit_kwargs=dict(recency_half_life=0))
    with pytest.raises(ValueError, match="^PETS: model_fit_kwargs recency_half_life must be None"):
        PETS("MPCPolicy", "Pendulum-v1", model_fit_kwargs=dict(recency_half_life=-5))
    assert resolve_model_fit_kwargs("X", dict(recency_half_life=500), {})["recency_half_life"] == 500
