"""
The model-fit state of a model-based agent (how many fits, when the last one was, ...) and the one routine that fits
its dynamics model and handles a fit that diverges.

:class:`ModelBasedState` is written by :class:`~sb3_mbrl.common.callbacks.ModelLearningCallback` (and by PETS), and
read by :class:`~sb3_mbrl.common.callbacks.ImaginationCallback` and
:class:`~sb3_mbrl.common.diagnostics.DiagnosticsCallback`. It lives on the algorithm as ``algorithm.model_based_state``
(MBPO, DynaDQN and PETS create it; the first callback creates it when the blocks are attached to TD3, TQC, SAC, ...
by hand), so that SB3's ``save()`` stores it with the agent and a loaded agent keeps its fit schedule.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger

from sb3_mbrl.common.models import EnsembleDynamicsModel, ModelFitError

STATE_ATTRIBUTE = "model_based_state"

# the attributes of the algorithm that held these values before (agents saved by earlier versions have them)
_LEGACY_ATTRIBUTES = {
    "_n_model_fits": "n_fits",
    "_model_fit_failures": "n_fit_failures",
    "_last_model_fit_step": "last_fit_step",
    "_model_fit_interval": "fit_interval",
    "_model_dropped_batches": "n_dropped_batches",
}


@dataclasses.dataclass
class ModelBasedState:
    """
    The model-fit schedule and counters of a model-based agent, kept on the algorithm as ``model_based_state`` and
    saved with it (SB3 pickles it with the algorithm's other attributes).

    :param n_fits: dynamics-model fits that succeeded
    :param n_fit_failures: fits that diverged (:class:`~sb3_mbrl.common.models.ModelFitError`): each was undone, the
        model before it kept
    :param last_fit_step: env step (``num_timesteps``) of the last fit, failed or not (None: no fit yet)
    :param fit_interval: env steps between the last fit and the one before it (for the first fit: the model-learning
        callback's ``model_train_freq``; None: no fit yet). The imagination callback starts
        ``rollouts_per_step * fit_interval`` rollouts after each fit.
    :param n_dropped_batches: imagined rollout batches dropped because the model predicted NaN/inf
    """

    n_fits: int = 0
    n_fit_failures: int = 0
    last_fit_step: int | None = None
    fit_interval: int | None = None
    n_dropped_batches: int = 0

    @classmethod
    def of(cls, algorithm: Any, attach: bool = True) -> ModelBasedState:
        """
        The state kept on ``algorithm``.

        An agent saved by an earlier version kept these values in separate attributes (``_n_model_fits``, ...): they
        are moved into the state here.

        :param algorithm: the SB3 algorithm
        :param attach: when the algorithm has no state yet, attach a new empty one to it (False: return a new empty
            state without attaching it, and leave the algorithm unchanged)
        :return: the algorithm's state
        """
        attributes: dict[str, Any] = getattr(algorithm, "__dict__", {})
        state = attributes.get(STATE_ATTRIBUTE)
        if not isinstance(state, cls):
            state = cls()
            if attach:
                setattr(algorithm, STATE_ATTRIBUTE, state)
        legacy = {field: attributes[name] for name, field in _LEGACY_ATTRIBUTES.items() if name in attributes}
        if not legacy:
            return state
        if not attach:
            return dataclasses.replace(state, **legacy)
        for name, field in _LEGACY_ATTRIBUTES.items():
            if name in attributes:
                setattr(state, field, attributes.pop(name))
        return state


def fit_or_keep_last(
    dynamics_model: EnsembleDynamicsModel,
    state: ModelBasedState,
    step: int,
    obs: np.ndarray | th.Tensor,
    actions: np.ndarray | th.Tensor,
    next_obs: np.ndarray | th.Tensor,
    rewards: np.ndarray | th.Tensor | None,
    terminations: np.ndarray | th.Tensor | None,
    logger: Logger,
    owner: str,
    **fit_kwargs: Any,
) -> dict[str, float] | None:
    """
    Fit ``dynamics_model`` (:meth:`~sb3_mbrl.common.models.EnsembleDynamicsModel.fit`) and count the fit in ``state``.

    A fit that diverges raises :class:`~sb3_mbrl.common.models.ModelFitError` after the trainer has restored the model
    and its optimiser to their state before the fit: it is counted (``state.n_fit_failures``, logged as
    ``model/fit_failures``) and warned about, and training goes on with the model as it was, the next scheduled fit
    trying again. A fit that succeeds is counted in ``state.n_fits`` (logged as ``model/n_fits``). Either way
    ``state.last_fit_step`` becomes ``step``.

    :param dynamics_model: the model to fit
    :param state: the agent's model-fit state
    :param step: the current env step (``num_timesteps``)
    :param obs: observations
    :param actions: actions, as the model takes them
    :param next_obs: next observations
    :param rewards: rewards (None: no reward head)
    :param terminations: terminations (None: no termination head)
    :param logger: the agent's logger (the fit's metrics and the counters are recorded in it)
    :param owner: who fits, for the warning (``"PETS"``, ``"ModelLearningCallback"``)
    :param fit_kwargs: the other keyword arguments of the fit (``batch_size``, ``max_epochs``, ``generator``, ...)
    :return: the fit's metrics, or None when it failed
    """
    state.last_fit_step = step
    try:
        metrics = dynamics_model.fit(obs, actions, next_obs, rewards, terminations, logger=logger, **fit_kwargs)
    except ModelFitError as err:
        state.n_fit_failures += 1
        logger.record("model/fit_failures", state.n_fit_failures)
        warnings.warn(
            f"{owner}: the model fit at step {step} failed and was undone; training goes on with the model as it was "
            f"before it. {err}",
            stacklevel=2,
        )
        return None
    state.n_fits += 1
    logger.record("model/n_fits", state.n_fits)
    return metrics
