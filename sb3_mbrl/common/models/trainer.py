"""Fitting an :class:`EnsembleDynamicsModel`: bootstrap, holdout, early stopping, elite selection."""

from __future__ import annotations

import copy
import time
import warnings
from typing import TYPE_CHECKING, Any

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


def check_multi_step(multi_step: Any, multi_step_discount: Any) -> None:
    """
    Check the multi-step loss settings of :func:`fit_dynamics_model`, with one line that names the valid values.

    :param multi_step: the number ``K`` of open-loop steps of the loss (an integer >= 1)
    :param multi_step_discount: the weight ``rho`` of step ``j`` is ``rho ** j`` (a number in ``(0, 1]``)
    """
    if isinstance(multi_step, bool) or not isinstance(multi_step, (int, np.integer)) or multi_step < 1:
        raise ValueError(f"multi_step must be an integer >= 1 (1: the one-step loss), got {multi_step!r}")
    if (
        isinstance(multi_step_discount, bool)
        or not isinstance(multi_step_discount, (int, float, np.integer, np.floating))
        or not 0.0 < float(multi_step_discount) <= 1.0
    ):
        raise ValueError(
            f"multi_step_discount must be a number in (0, 1] (the weight of open-loop step j is "
            f"multi_step_discount ** j), got {multi_step_discount!r}"
        )


def check_recency_half_life(recency_half_life: Any) -> None:
    """
    Check the ``recency_half_life`` of :func:`fit_dynamics_model`, with one line that names the valid values.

    :param recency_half_life: None (all rows weigh the same) or a number of rows ``> 0``
    """
    if recency_half_life is None:
        return
    if (
        isinstance(recency_half_life, bool)
        or not isinstance(recency_half_life, (int, float, np.integer, np.floating))
        or not np.isfinite(float(recency_half_life))
        or float(recency_half_life) <= 0.0
    ):
        raise ValueError(
            "recency_half_life must be None (all rows weigh the same) or a finite number of rows > 0 (row i weighs "
            f"0.5 ** (age_i / recency_half_life), age in rows from the newest), got {recency_half_life!r}"
        )


def recency_weights(n: int, recency_half_life: float) -> th.Tensor:
    """
    ``(n,)`` float64 weights of rows in time order (the last row is the newest): row ``i`` weighs
    ``0.5 ** ((n - 1 - i) / recency_half_life)``, 1 for the newest row.

    :param n: number of rows
    :param recency_half_life: the age in rows at which a row's weight halves
    """
    age = th.arange(n - 1, -1, -1, dtype=th.float64)
    return th.exp2(-age / float(recency_half_life))


def recency_resample(
    rows: th.Tensor, n: int, recency_half_life: float, n_draws: int, generator: th.Generator | None = None
) -> th.Tensor:
    """
    ``n_draws`` weighted resamples with replacement of the rows ``rows`` of a dataset of ``n`` rows in time order:
    ``(n_draws, len(rows))`` positions in ``rows``, each drawn with probability proportional to the row's
    :func:`recency_weights` (the resample of each member in :func:`fit_dynamics_model` with ``recency_half_life``).

    :param rows: ``(m,)`` row indices into the dataset (the training split)
    :param n: rows in the dataset (the newest is row ``n - 1``)
    :param recency_half_life: the age in rows at which a row's weight halves
    :param n_draws: number of independent resamples
    :param generator: torch generator (CPU)
    """
    w = recency_weights(n, recency_half_life)[rows.cpu()]
    w = w / w.max()  # the newest row of the split weighs 1: no underflow to all zeros
    return th.multinomial(w.expand(n_draws, -1), rows.shape[0], replacement=True, generator=generator)


def successors_from_dones(dones: np.ndarray | th.Tensor, n_envs: int = 1) -> np.ndarray:
    """
    The ``successors`` of :func:`fit_dynamics_model` for a flat dataset whose rows follow each other in time: row ``i``
    continues in row ``i + n_envs`` unless ``dones[i]`` (the episode ended there: a termination or a time limit) or
    that row does not exist.

    :param dones: ``(n,)`` episode ends (terminations and truncations), in row order
    :param n_envs: rows of several envs interleaved step by step (SB3's flattened replay buffers: row
        ``t * n_envs + e`` is step ``t`` of env ``e``); 1: one stream of rows
    :return: ``(n,)`` int64 row index of each row's next step in its episode, -1 where there is none
    """
    dones = np.asarray(dones.cpu() if isinstance(dones, th.Tensor) else dones).reshape(-1)
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    n = len(dones)
    succ = np.arange(n, dtype=np.int64) + n_envs
    succ[(succ >= n) | (dones > 0.5)] = -1
    return succ


def _successor_rows(
    model: EnsembleDynamicsModel,
    successors: th.Tensor | np.ndarray | None,
    obs_raw: th.Tensor,
    next_raw: th.Tensor,
    term: th.Tensor | None,
) -> th.Tensor:
    """The checked ``successors`` on the model's device, or, where None, those of the rows that continue each other:
    row ``i + 1`` continues row ``i`` when ``obs[i + 1] == next_obs[i]`` exactly and row ``i`` did not terminate."""
    n = obs_raw.shape[0]
    if successors is None:
        cont = (next_raw[:-1] == obs_raw[1:]).all(dim=1)
        if term is not None:
            cont &= term[:-1] < 0.5
        succ = th.full((n,), -1, dtype=th.long, device=obs_raw.device)
        succ[:-1] = th.where(cont, th.arange(1, n, device=obs_raw.device), succ[:-1])
        return succ
    succ = model._as_tensor(successors, "successors")
    if succ.shape != (n,) or th.is_floating_point(succ) or succ.dtype == th.bool:
        raise ValueError(
            f"successors must be ({n},) integer row indices (-1: the episode ends at that row), got "
            f"{tuple(succ.shape)} {succ.dtype}"
        )
    succ = succ.long()
    if n > 0 and (int(succ.min()) < -1 or int(succ.max()) >= n):
        raise ValueError(f"successors must be row indices in [0, {n}) or -1, got values in "
                         f"[{int(succ.min())}, {int(succ.max())}]")
    if bool((succ == th.arange(n, device=succ.device)).any()):
        raise ValueError("successors must not point a row to itself")
    return succ


def _windows(successors: th.Tensor, train_idx: th.Tensor, n: int, multi_step: int) -> th.Tensor:
    """
    ``(n_train, multi_step)`` rows of the training split (indices into it) of the open-loop window that starts at each
    training row: column ``j`` is the row of step ``j`` (column 0: the row itself), -1 from the first step whose row
    is missing (the episode ended, or the row is held out).
    """
    device = train_idx.device
    local = th.full((n,), -1, dtype=th.long, device=device)
    local[train_idx] = th.arange(train_idx.shape[0], device=device)
    successors = successors.to(device)
    cur = train_idx.clone()  # the global row of the current step (-1: the window has ended)
    cols = [th.arange(train_idx.shape[0], device=device)]
    for _ in range(1, multi_step):
        nxt = th.where(cur >= 0, successors[cur.clamp_min(0)], -1)
        loc = th.where(nxt >= 0, local[nxt.clamp_min(0)], -1)
        cur = th.where(loc >= 0, nxt, -1)
        cols.append(loc)
    return th.stack(cols, dim=1)


def _open_loop_loss(
    model: EnsembleDynamicsModel,
    idx: th.Tensor,
    mean0: th.Tensor,
    windows: th.Tensor,
    x_train: th.Tensor,
    y_train: th.Tensor,
    obs_train: th.Tensor,
    next_train: th.Tensor,
    discount: float,
) -> th.Tensor:
    """
    The open-loop steps ``j = 1 .. K-1`` of the multi-step loss of a batch, summed over members: each member rolls its
    own mean prediction (``mean0`` at step 0) forward with the recorded actions, and step ``j`` adds
    ``discount ** j`` times the mean over the batch's rows (0 for rows whose window ended before ``j``) of the squared
    error of its predicted target, where the state part of the target is the real state ``j + 1`` steps after the
    row minus the model's ``j``-step prediction (normalised like the one-step targets). A probabilistic head weighs
    each dimension by its predicted precision at that step, held fixed (no gradient), as the one-step NLL weighs the
    mean's error (with ``nll_beta``, times the variance to the power ``beta``, as beta-NLL weighs it); the MSE head
    weighs all by 1.
    """
    obs_dim, in_obs, delta_dim = model.obs_dim, model.input_obs_dim, model.delta_dim
    t_mean, t_std = model.target_normalizer.mean[:delta_dim], model.target_normalizer.std[:delta_dim]
    i_mean, i_std = model.input_normalizer.mean[:in_obs], model.input_normalizer.std[:in_obs]
    a_mean, a_std = model.input_normalizer.mean[in_obs:], model.input_normalizer.std[in_obs:]
    batch = idx.shape[1]
    pred_obs = obs_train[idx]  # (n_members, b, obs_dim)
    prev = idx  # the rows whose actions led to pred_obs's successor
    mean = mean0
    total = mean0.new_zeros(())
    for j in range(1, windows.shape[1]):
        rows = windows[idx, j]  # (n_members, b)
        valid = rows >= 0
        if not bool(valid.any()):
            break
        safe = rows.clamp_min(0)
        # a history model appends the action to its window: the encoded (one-hot or Box) action of the last step
        prev_action = x_train[prev, in_obs:] * a_std + a_mean
        pred_obs = model.next_obs_of(pred_obs, prev_action, mean[..., :delta_dim] * t_std + t_mean)
        prev = safe
        # rows whose window has ended go on from a real state (no gradient): their error is masked out, and a
        # prediction left to run freely could overflow into the masked values' gradients
        pred_obs = th.where(valid[..., None], pred_obs, obs_train[safe])
        obs_in = pred_obs
        if model.obs_preprocess is not None:
            obs_in = model.obs_preprocess(pred_obs.reshape(-1, obs_dim)).reshape(*pred_obs.shape[:2], in_obs)
        x_j = th.cat([(obs_in - i_mean) / i_std, x_train[safe, in_obs:]], dim=-1)
        mean, logvar = model(x_j)
        y_obs = (model.delta_of(pred_obs, next_train[safe]) - t_mean) / t_std
        y_j = th.cat([y_obs, y_train[safe, delta_dim:]], dim=-1)
        sq = (mean - y_j) ** 2
        if logvar is not None:  # the precision, times var ** beta with beta-NLL (nll_beta), held fixed
            sq = sq * th.exp((model.nll_beta - 1.0) * logvar).detach()
        per_row = th.where(valid, sq.mean(dim=-1), 0.0)
        total = total + discount**j * per_row.sum() / batch
    return total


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
    successors: th.Tensor | np.ndarray | None = None,
    multi_step: int = 1,
    multi_step_discount: float = 0.5,
    recency_half_life: float | None = None,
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

    With ``multi_step=K > 1`` the training loss of a row adds ``K - 1`` open-loop steps to the one-step loss
    ``loss_0`` (the head's usual NLL or MSE): ``sum_{j<K} rho^j loss_j`` with ``rho = multi_step_discount``, as
    TD-MPC's latent-consistency loss (https://arxiv.org/abs/2203.04955) and the weighted multi-step MSE of Benechehab
    et al. 2024 (https://arxiv.org/abs/2402.03146). Each member rolls its own mean prediction forward from the row's
    real state with the recorded actions of the next rows of its episode (``successors``); a predicted state enters
    the network normalised (and ``obs_preprocess``-ed) as a real one, and the gradient flows through the whole window.
    ``loss_j`` is the squared error of the predicted target at step ``j``: its state part is the real state ``j + 1``
    steps after the row minus the model's ``j``-step prediction, normalised as the one-step targets, its reward part
    the real reward of that step. A probabilistic head weighs each dimension by its predicted precision at that step,
    held fixed (the Gaussian NLL of the step with a variance that does not learn from the compounding error); the MSE
    head weighs them by 1. A mixture head rolls and scores its mixture mean (the moments
    :meth:`~sb3_mbrl.common.models.EnsembleDynamicsModel.forward` returns, what ``propagation="mean"`` predicts, smooth
    in the weights; the most likely component's mean would make the loss jump where the argmax changes). Windows stop
    at the end of an episode (a termination or a time limit) and at a holdout row, whose transition stays unseen by
    the fit; a row whose window is shorter contributes its valid steps only. Early stopping, the best weights kept
    and the elites still use the one-step holdout score above (held-out rows are scattered, so the holdout has few
    multi-step windows of its own). A gradient step costs about ``K`` forward and backward passes.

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
    :param successors: ``(n,)`` row index of the next transition of each row's episode (the row whose observation
        is this row's ``next_obs``), -1 where the episode ends at the row (termination or time limit) or the data
        has no next step; used with ``multi_step > 1`` only. :func:`successors_from_dones` builds it from done flags,
        :func:`~sb3_mbrl.common.buffers.replay_buffer_successors` from an SB3 replay buffer. None: row ``i + 1``
        continues row ``i`` where ``obs[i + 1] == next_obs[i]`` exactly and row ``i`` is not a termination (a flat
        dataset in time order, one env; the fit warns when fewer than half of the rows continue)
    :param multi_step: number ``K`` of open-loop steps of the training loss (1: the one-step loss, unchanged)
    :param multi_step_discount: weight ``rho`` in ``(0, 1]`` of the open-loop steps: step ``j`` has weight
        ``rho ** j`` (TD-MPC: 0.5)
    :param recency_half_life: weigh recent rows more, for dynamics that change over time (non-stationary tasks): row
        ``i`` of ``n`` (rows in time order, the last is the newest) weighs ``0.5 ** (age_i / recency_half_life)`` with
        ``age_i = n - 1 - i`` **in rows** (for ``n_envs`` interleaved envs, as SB3's flattened buffers, a row's age in
        env steps is about ``age_i / n_envs``: pass ``n_envs`` times the half-life in steps). Each member's bootstrap
        resample of the training split draws its rows with probability proportional to their weight (with
        ``bootstrap=False``: one weighted resample that every member shuffles), so the minibatches are weighted too; the
        holdout split stays a uniform random split, but the holdout score that early stopping, the best weights kept and
        the elites watch (and ``holdout_mse``, ``holdout_nll``) is the weighted mean over its rows, so the fit keeps the
        members that predict the recent dynamics best (the termination cross-entropy and ``holdout_loss`` stay
        unweighted; with ``holdout_ratio=0`` the score is on training rows, unweighted). The normalisers are fitted on
        the whole training split. None (default): every row weighs the same, the fit unchanged bit for bit.
        ``ModelLearningCallback(max_fit_transitions=N)`` forgets the older rows instead
    :return: the same metrics as a dict; with ``multi_step > 1`` also ``window_steps``, the mean number of steps of
        the training windows (at most ``multi_step``); ``train_loss`` is then the multi-step loss
    """
    check_multi_step(multi_step, multi_step_discount)
    check_recency_half_life(recency_half_life)
    multi_step = int(multi_step)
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
    if multi_step > 1:
        obs_raw, next_raw = model.encode_obs(obs), model.encode_obs(next_obs)
        term_rows = None
        if terminations is not None:
            term_rows = model._as_tensor(terminations, "terminations").float().reshape(-1)
        succ = _successor_rows(model, successors, obs_raw, next_raw, term_rows)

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
    window_steps = None
    if multi_step > 1:
        windows = _windows(succ, train_idx, n, multi_step)
        obs_train, next_train = obs_raw[train_idx], next_raw[train_idx]
        window_steps = (windows >= 0).sum(dim=1).float().mean().item()
        continued = (windows[:, 1] >= 0).float().mean().item()
        if continued < 0.5:
            warnings.warn(
                f"multi_step={multi_step}: only {continued:.0%} of the training rows have a next step in their "
                "episode, so the loss is mostly the one-step loss; pass successors= (successors_from_dones(dones, "
                "n_envs), replay_buffer_successors(buffer)) for rows that are not one stream in time order",
                stacklevel=2,
            )

    w_hold: th.Tensor | None = None
    if recency_half_life is not None:
        drawn = recency_resample(train_idx, n, float(recency_half_life), n_members if bootstrap else 1, generator)
        members_idx = drawn.expand(n_members, -1).to(device)
        if n_holdout > 0:
            w = recency_weights(n, float(recency_half_life))[hold_idx.cpu()]
            w_hold = (w / w.sum()).to(device=device, dtype=x_norm.dtype)
    elif bootstrap:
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

    def rows_mean(per_row: th.Tensor) -> th.Tensor:
        """``(n_members, rows)`` -> ``(n_members,)``: the mean over the holdout rows, recency-weighted if asked."""
        if w_hold is None:
            return per_row.mean(dim=1)
        return (per_row * w_hold).sum(dim=1)

    def mse_of(mean: th.Tensor, ys: th.Tensor) -> th.Tensor:
        """Per-member holdout MSE (over rows and target dimensions), recency-weighted over rows if asked."""
        if w_hold is None:
            return ((mean - ys) ** 2).mean(dim=(1, 2))  # the unweighted expression, bit for bit
        return rows_mean(((mean - ys) ** 2).mean(dim=2))

    def holdout_scores() -> tuple[th.Tensor, th.Tensor]:
        """Per-member holdout score watched by early stopping and elite selection (MSE, or NLL for a mixture head)
        and loss (normalised units)."""
        xs, ys, ts = holdout_data()
        with th.no_grad():
            if mixture:
                score = rows_mean(model.nll(xs, ys))
            else:
                mean, _ = model(xs)
                score = mse_of(mean, ys)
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
            return rows_mean(model.nll(xs, ys))

    def holdout_mse_of_mean() -> th.Tensor:
        """Per-member holdout MSE of the mixture's mean (plus the termination cross-entropy, as the other heads'
        score), for the metrics of a mixture head."""
        xs, ys, ts = holdout_data()
        with th.no_grad():
            mean, _ = model(xs)
            mse = mse_of(mean, ys)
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
            if multi_step > 1:
                total, _, mean0 = model._loss(xb, yb, tb, return_mean=True)
                assert mean0 is not None
                total = total + _open_loop_loss(
                    model, idx, mean0, windows, x_train, y_train, obs_train, next_train, float(multi_step_discount)
                )
            else:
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
    if window_steps is not None:
        metrics["window_steps"] = window_steps
    if logger is not None:
        for key, value in metrics.items():
            logger.record(f"model/{key}", value)
    return metrics
