"""Fitting an :class:`EnsembleDynamicsModel`: bootstrap, holdout, early stopping, elite selection."""

from __future__ import annotations

import copy
import time
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

if TYPE_CHECKING:
    from sb3_mbrl.common.models.dynamics import EnsembleDynamicsModel


class ModelFitError(RuntimeError):
    """The model fit diverged (non-finite loss); the model and its optimiser were restored to their state before the
    fit."""


def _check_finite(name: str, x: th.Tensor) -> None:
    if not th.is_floating_point(x):
        return
    finite = th.isfinite(x)
    if not finite.all():
        rows = (~finite).reshape(x.shape[0], -1).any(dim=1).nonzero().flatten()
        raise ValueError(
            f"Training data '{name}' contains NaN/inf in {len(rows)} rows (first: {rows[:5].tolist()}). "
            "Remove those transitions (or fix the env/wrapper producing them) before fitting the model."
        )


def fit_dynamics_model(
    model: EnsembleDynamicsModel,
    obs: th.Tensor | np.ndarray,
    actions: th.Tensor | np.ndarray,
    next_obs: th.Tensor | np.ndarray,
    rewards: th.Tensor | np.ndarray | None = None,
    terminations: th.Tensor | np.ndarray | None = None,
    batch_size: int = 256,
    holdout_ratio: float = 0.2,
    max_holdout: int = 5000,
    max_epochs: int | None = None,
    max_steps: int | None = None,
    min_steps: int = 0,
    patience: int = 5,
    improvement_threshold: float = 0.01,
    max_time_s: float | None = None,
    bootstrap: bool = True,
    refit_normalizers: bool = True,
    logger: Logger | None = None,
    generator: th.Generator | None = None,
) -> dict[str, float]:
    """
    Fit the ensemble on transitions (warm-starting from its current weights).

    Each member trains on its own bootstrap resample of the training split (PETS); after each epoch the holdout
    MSE of every member is measured and the best weights of each member are kept; training stops when no member
    improved by ``improvement_threshold`` (relative) for ``patience`` epochs, or at ``max_epochs`` /
    ``max_steps`` / ``max_time_s``. Elites are the ``n_elites`` members with the lowest holdout MSE (MBPO).

    With a mixture head (``n_components > 1``) the holdout MSE (of the mixture's mean, the conditional mean) cannot
    tell a member that found the modes of a multimodal transition from one that did not, so early stopping and elite
    selection watch each member's holdout NLL (nats per target dimension, normalised units) instead; an NLL can be
    negative, so progress there is an improvement by ``improvement_threshold * max(|best|, 1)``.

    :param model: the model to fit (its ``optimizer`` is used)
    :param obs: ``(n, obs_dim)`` observations
    :param actions: ``(n, act_dim)`` Box actions or ``(n,)`` Discrete indices
    :param next_obs: ``(n, obs_dim)`` next observations
    :param rewards: ``(n,)`` rewards (needed with ``learn_reward``)
    :param terminations: ``(n,)`` termination flags (needed with ``learn_termination``)
    :param batch_size: minibatch size per member
    :param holdout_ratio: fraction of the data held out for early stopping and elite selection
    :param max_holdout: cap on the number of holdout rows (MBPO: 5000)
    :param max_epochs: cap on epochs (None: until early stopping)
    :param max_steps: cap on gradient steps (None: no cap)
    :param min_steps: gradient steps before early stopping may stop the fit (``max_epochs``, ``max_steps`` and
        ``max_time_s`` still cap it). On a small buffer an epoch is only a few steps, so ``patience`` epochs alone can
        end a fit after a few dozen steps with a badly fitted model (MBPO on Pendulum, 1,500 transitions: 6 epochs,
        30 steps, holdout MSE 0.17 against 0.016 after 539 steps; benchmarks/README.md)
    :param patience: epochs without improvement before stopping
    :param improvement_threshold: relative holdout improvement that counts as progress (for a mixture head, relative
        to ``max(|best NLL|, 1)``)
    :param max_time_s: wall-time cap in seconds
    :param bootstrap: resample the training split with replacement for each member (else each member sees a
        different shuffle of the same data)
    :param refit_normalizers: refit input and target normalisation on the training split
    :param logger: SB3 logger; records ``model/train_loss``, ``model/holdout_loss``, ``model/holdout_mse`` (normalised
        target units, plus the termination cross-entropy with ``learn_termination``; of the mixture's mean with a
        mixture head), ``model/holdout_nll`` (probabilistic heads: the elites' mean holdout NLL, nats per target
        dimension in normalised target units), ``model/epochs``, ``model/train_steps``, ``model/fit_time``,
        ``model/n_transitions``
    :param generator: torch generator (CPU) for reproducible splits, resampling and shuffles
    :return: the same metrics as a dict
    """
    start = time.perf_counter()
    device = model.device
    x = model.make_inputs(obs, actions)
    y = model.make_targets(obs, next_obs, rewards)
    term = None
    if model.learn_termination:
        if terminations is None:
            raise ValueError("learn_termination=True needs `terminations` to fit the model")
        term = model._as_tensor(terminations, "terminations").float().reshape(-1)
        if term.shape[0] != x.shape[0]:
            raise ValueError(f"terminations must have one entry per row ({x.shape[0]}), got {term.shape[0]}")
    for name, t in (("obs/actions", x), ("next_obs/rewards", y)):
        _check_finite(name, t)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"Need at least 2 transitions to fit the model, got {n}")

    # Snapshot to restore everything (weights, normalisers, elites and the optimiser's moments) if the fit diverges.
    initial_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    initial_optimizer_state = copy.deepcopy(model.optimizer.state_dict())
    perm = th.randperm(n, generator=generator).to(device)
    n_holdout = min(int(n * holdout_ratio), max_holdout) if holdout_ratio > 0 else 0
    hold_idx, train_idx = perm[:n_holdout], perm[n_holdout:]
    if refit_normalizers:
        model.input_normalizer.fit(x[train_idx])
        model.target_normalizer.fit(y[train_idx])
    x_norm = model.input_normalizer.normalize(x)
    y_norm = model.target_normalizer.normalize(y)
    x_hold, y_hold = x_norm[hold_idx], y_norm[hold_idx]
    t_hold = term[hold_idx] if term is not None else None
    x_train, y_train = x_norm[train_idx], y_norm[train_idx]
    t_train = term[train_idx] if term is not None else None
    n_train = x_train.shape[0]
    n_members = model.n_members

    if bootstrap:
        members_idx = th.randint(n_train, (n_members, n_train), generator=generator).to(device)
    else:
        members_idx = th.arange(n_train, device=device).expand(n_members, -1)

    # Each member's best weights so far.
    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    ensemble_keys = [k for k, v in model.net.state_dict().items() if v.shape[:1] == (n_members,)]

    mixture = model.n_components > 1

    def holdout_data() -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        if n_holdout == 0:
            xs, ys, ts = x_train[:max_holdout], y_train[:max_holdout], t_train
            ts = ts[:max_holdout] if ts is not None else None
        else:
            xs, ys, ts = x_hold, y_hold, t_hold
        return xs, ys, ts

    def holdout_scores() -> tuple[th.Tensor, th.Tensor]:
        """Per-member holdout score watched by early stopping and elite selection (MSE, or NLL for a mixture head)
        and loss (normalised units)."""
        xs, ys, ts = holdout_data()
        with th.no_grad():
            if mixture:
                score = model.nll(xs, ys).mean(dim=1)
            else:
                mean, _ = model(xs)
                score = ((mean - ys) ** 2).mean(dim=(1, 2))
            e = xs.unsqueeze(0).expand(n_members, -1, -1)
            ts_e = ts.unsqueeze(0).expand(n_members, -1) if ts is not None else None
            _, per_member = model.loss(e, ys.unsqueeze(0).expand(n_members, -1, -1), ts_e)
            if ts_e is not None:  # ts is not None
                # early stopping and elite selection also watch the termination classifier
                score = score + model.termination_bce(e, ys.unsqueeze(0).expand(n_members, -1, -1), ts_e)
        return score, per_member

    def holdout_nll() -> th.Tensor:
        """Per-member holdout NLL (nats per target dimension, normalised units) of a probabilistic head."""
        xs, ys, _ = holdout_data()
        with th.no_grad():
            return model.nll(xs, ys).mean(dim=1)

    def holdout_mse_of_mean() -> th.Tensor:
        """Per-member holdout MSE of the mixture's mean (plus the termination cross-entropy, as the other heads'
        score), for the metrics of a mixture head."""
        xs, ys, ts = holdout_data()
        with th.no_grad():
            mean, _ = model(xs)
            mse = ((mean - ys) ** 2).mean(dim=(1, 2))
            if ts is not None:
                e = xs.unsqueeze(0).expand(n_members, -1, -1)
                mse = mse + model.termination_bce(e, ys.unsqueeze(0).expand(n_members, -1, -1),
                                                  ts.unsqueeze(0).expand(n_members, -1))
        return mse

    def improvement(best: th.Tensor, score: th.Tensor) -> th.Tensor:
        if mixture:  # NLL: can be negative or near zero
            return (best - score) / best.abs().clamp_min(1.0)
        return (best - score) / best.clamp_min(1e-12)

    best_score, _ = holdout_scores()
    epochs, steps, since_improved = 0, 0, 0
    train_loss = float("nan")
    stop = False
    while not stop:
        order = th.argsort(th.rand(n_members, n_train, generator=generator), dim=1).to(device)
        shuffled = members_idx.gather(1, order)
        epoch_losses = []
        for i in range(0, n_train, batch_size):
            idx = shuffled[:, i : i + batch_size]  # (n_members, b)
            xb, yb = x_train[idx], y_train[idx]
            tb = t_train[idx] if t_train is not None else None
            total, _ = model.loss(xb, yb, tb)
            if not th.isfinite(total):
                model.load_state_dict(initial_state)
                model.optimizer.load_state_dict(initial_optimizer_state)
                raise ModelFitError(
                    f"Dynamics model loss became {total.item()} at epoch {epochs}, step {steps}: the fit diverged and "
                    "the model was restored to its weights before this fit. Lower the model learning rate or check "
                    "the data for extreme values."
                )
            model.optimizer.zero_grad(set_to_none=True)
            total.backward()
            model.optimizer.step()
            epoch_losses.append(total.detach())
            steps += 1
            if max_steps is not None and steps >= max_steps:
                stop = True
                break
        epochs += 1
        train_loss = th.stack(epoch_losses).mean().item() / n_members
        score, _ = holdout_scores()
        improved = improvement(best_score, score) > improvement_threshold
        if improved.any():
            best_score = th.where(improved, score, best_score)
            current = model.net.state_dict()
            for key in ensemble_keys:
                full = "net." + key
                best_state[full][improved] = current[key][improved].detach().clone()
            since_improved = 0
        else:
            since_improved += 1
        if since_improved >= patience and steps >= min_steps:
            stop = True
        if max_epochs is not None and epochs >= max_epochs:
            stop = True
        if max_time_s is not None and time.perf_counter() - start >= max_time_s:
            stop = True

    # Restore each member's best weights (members that never improved keep their pre-fit weights), keeping the
    # newly fitted normalisers and the shared log-variance bounds.
    current = model.state_dict()
    for key in ensemble_keys:
        current["net." + key] = best_state["net." + key]
    model.load_state_dict(current)
    final_score, final_loss = holdout_scores()
    elites = th.argsort(final_score)[: model.n_elites]
    model.elite_idx.copy_(elites.sort().values)
    final_mse = holdout_mse_of_mean() if mixture else final_score
    final_nll = holdout_nll() if model.probabilistic else None

    metrics = {
        "train_loss": train_loss,
        "holdout_loss": final_loss[model.elite_idx].mean().item(),
        "holdout_mse": final_mse[model.elite_idx].mean().item(),
        "epochs": float(epochs),
        "train_steps": float(steps),
        "fit_time": time.perf_counter() - start,
        "n_transitions": float(n),
    }
    if final_nll is not None:
        metrics["holdout_nll"] = final_nll[model.elite_idx].mean().item()
    if logger is not None:
        for key, value in metrics.items():
            logger.record(f"model/{key}", value)
    return metrics
