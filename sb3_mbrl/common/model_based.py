"""
The part MBPO (over SAC) and DynaDQN (over DQN) share: a dynamics model, its two callbacks and the augmented
replay buffer, attached to an SB3 off-policy algorithm without touching its ``train()``.

:class:`ModelBasedMixin` goes first in the bases (``class MBPO(ModelBasedMixin, SAC)``). The algorithm's
``__init__`` keeps its own explicit signature and docstring (SB3's ``load()`` and readers need them); it calls
:meth:`ModelBasedMixin._model_based_buffer_args` before the host's ``__init__`` and
:meth:`ModelBasedMixin._init_model_based` after it, and its ``learn()`` wraps the user's callbacks with
:meth:`ModelBasedMixin._with_model_callbacks`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
from sb3_mbrl.common.callbacks import ImaginationCallback, ModelLearningCallback
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.common.save_util import ClearLoadErrorsMixin
from sb3_mbrl.common.tasks import RewardFn, TerminationFn
from sb3_mbrl.common.utils import (
    BufferActionAdapter,
    check_finite_transition,
    check_n_steps,
    resolve_termination,
    vec_env_task_key,
    with_fused_adam,
)


class ModelBasedMixin(ClearLoadErrorsMixin):
    """
    Dyna-style model-based training for an SB3 off-policy algorithm (MBPO's schedule,
    https://arxiv.org/abs/1906.08253): an :class:`EnsembleDynamicsModel` in ``self.dynamics_model``, fitted by
    :class:`ModelLearningCallback`, imagined into the buffer by :class:`ImaginationCallback`, mixed into the
    host's batches by :class:`ModelAugmentedReplayBuffer`; the model and its optimiser are saved with the agent.
    """

    dynamics_model: EnsembleDynamicsModel
    replay_buffer: ModelAugmentedReplayBuffer

    @classmethod
    def _model_based_buffer_args(
        cls,
        replay_buffer_class: type[ReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
        n_steps: int,
        real_ratio: float,
        gamma: float = 0.99,
    ) -> tuple[type[ReplayBuffer], dict[str, Any]]:
        """Check the host's buffer arguments and return the buffer class and kwargs (with ``real_ratio``, and
        ``n_steps``/``gamma`` for n-step real rows)."""
        if replay_buffer_class is None:
            replay_buffer_class = ModelAugmentedReplayBuffer
        if not issubclass(replay_buffer_class, ModelAugmentedReplayBuffer):
            raise ValueError(
                f"{cls.__name__} needs a replay buffer that holds imagined data: replay_buffer_class must subclass "
                f"ModelAugmentedReplayBuffer, got {replay_buffer_class.__name__}."
            )
        n_steps = check_n_steps(n_steps)
        replay_buffer_kwargs = dict(replay_buffer_kwargs or {})
        replay_buffer_kwargs.setdefault("real_ratio", real_ratio)
        if n_steps > 1:  # n-step real rows, computed by our buffer as SB3's NStepReplayBuffer does
            replay_buffer_kwargs["n_steps"] = n_steps
            replay_buffer_kwargs.setdefault("gamma", gamma)
        return replay_buffer_class, replay_buffer_kwargs

    def _init_model_based(
        self,
        ensemble_size: int,
        n_elites: int,
        model_hidden_sizes: Sequence[int],
        model_activation: str,
        model_learning_rate: float,
        model_weight_decays: Sequence[float] | None,
        model_batch_size: int,
        model_holdout_ratio: float,
        model_patience: int,
        model_max_epochs: int | None,
        model_max_time_s: float | None,
        model_train_freq: int,
        rollouts_per_step: int,
        rollout_schedule: Sequence[float] | None,
        epoch_length: int,
        model_retain_epochs: int,
        real_ratio: float,
        rollout_batch_size: int,
        termination_fn: TerminationFn | None,
        reward_fn: RewardFn | None,
        learn_termination: bool | None,
        model_max_steps: int | None = None,
        termination_pos_weight: float = 1.0,
        imagined_n_steps: int | None = 1,
    ) -> None:
        """
        Store the model hyperparameters (after the host's ``__init__``, before ``_setup_model``).

        ``model_max_steps`` caps the gradient steps of each fit (None: no cap), so that early fits on little data
        still get many epochs while late fits on a large buffer stay cheap; ``termination_pos_weight`` weighs the
        terminal rows in the learned termination head's loss; ``imagined_n_steps`` makes the imagined rows n-step
        returns under the current policy (:class:`ImaginationCallback`'s ``n_steps``). Their defaults keep MBPO's
        behaviour. ``rollout_schedule=None`` / ``imagined_n_steps=None`` are resolved in ``_setup_model``, once the
        source of imagined terminations is known, by :meth:`_auto_imagination`.
        """
        if imagined_n_steps is not None:
            imagined_n_steps = check_n_steps(imagined_n_steps, "imagined_n_steps")
        self.ensemble_size = ensemble_size
        self.n_elites = n_elites
        self.model_hidden_sizes = tuple(model_hidden_sizes)
        self.model_activation = model_activation
        self.model_learning_rate = model_learning_rate
        self.model_weight_decays = model_weight_decays
        self.model_batch_size = model_batch_size
        self.model_holdout_ratio = model_holdout_ratio
        self.model_patience = model_patience
        self.model_max_epochs = model_max_epochs
        self.model_max_steps = model_max_steps
        self.model_max_time_s = model_max_time_s
        self.model_train_freq = model_train_freq
        self.rollouts_per_step = rollouts_per_step
        self.rollout_schedule = None if rollout_schedule is None else tuple(rollout_schedule)
        self.epoch_length = epoch_length
        self.model_retain_epochs = model_retain_epochs
        self.real_ratio = real_ratio
        self.rollout_batch_size = rollout_batch_size
        self.termination_fn = termination_fn
        self.reward_fn = reward_fn
        self.learn_termination = learn_termination
        self.termination_pos_weight = termination_pos_weight
        self.imagined_n_steps = imagined_n_steps
        self._task_key = vec_env_task_key(self.env)  # saved, so load() without an env still finds the task

    def _setup_model(self) -> None:
        # fused Adam for the agent's networks where available: the same steps, less time per update
        self.policy_kwargs = with_fused_adam(self.policy_kwargs, self.device)
        with warnings.catch_warnings():
            # SB3 warns that n_steps > 1 is ignored with a custom buffer class: ours gets n_steps in its kwargs
            warnings.filterwarnings("ignore", message=r"`n_steps=\d+` is ignored because a custom")
            super()._setup_model()  # type: ignore[misc]
        fn, learn_termination, source = resolve_termination(
            self.env, self._task_key, self.termination_fn, self.learn_termination
        )
        self.learn_termination = learn_termination  # saved resolved, so load() rebuilds the same heads
        if self.rollout_schedule is None or self.imagined_n_steps is None:  # saved resolved too
            schedule, n_steps = self._auto_imagination(learned_termination=learn_termination)
            if self.rollout_schedule is None:
                self.rollout_schedule = tuple(schedule)
            if self.imagined_n_steps is None:
                self.imagined_n_steps = int(n_steps)
        if self.verbose >= 1:
            print(f"{type(self).__name__}: imagined terminations come from {source}")
        self.termination_source = source
        self.dynamics_model = EnsembleDynamicsModel(
            self.observation_space,
            self.action_space,
            n_members=self.ensemble_size,
            n_elites=self.n_elites,
            hidden_sizes=self.model_hidden_sizes,
            activation=self.model_activation,
            learn_termination=learn_termination,
            termination_pos_weight=self.termination_pos_weight,
            termination_fn=BufferActionAdapter(fn, self.action_space) if fn is not None else None,
            reward_fn=BufferActionAdapter(self.reward_fn, self.action_space) if self.reward_fn is not None else None,
            weight_decays=self.model_weight_decays,
            learning_rate=self.model_learning_rate,
            device=self.device,
        )

    def _auto_imagination(self, learned_termination: bool) -> tuple[tuple[float, ...], int]:
        """``(rollout_schedule, imagined_n_steps)`` for the arguments left to None (MBPO's: one-step rows)."""
        return (20, 100, 1, 1), 1

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Refuse NaN/inf observations and rewards before they are stored (and reach the agent's or the model's
        updates), then store as the host does."""
        terminal = [info["terminal_observation"] for done, info in zip(dones, infos, strict=True)
                    if done and info.get("terminal_observation") is not None]
        check_finite_transition(
            type(self).__name__, self.num_timesteps,  # type: ignore[attr-defined]
            observation=self._last_obs, next_observation=new_obs,  # type: ignore[attr-defined]
            terminal_observation=np.stack(terminal) if terminal else None, reward=reward,
        )
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]

    def model_callbacks(self) -> list[BaseCallback]:
        """The model-based schedule, as SB3 callbacks run before every ``train()``."""
        return [
            # 1. every `model_train_freq` env steps: fit the ensemble on the whole real buffer
            ModelLearningCallback(
                model_train_freq=self.model_train_freq,
                fit_kwargs=dict(
                    batch_size=self.model_batch_size,
                    holdout_ratio=self.model_holdout_ratio,
                    patience=self.model_patience,
                    max_epochs=self.model_max_epochs,
                    max_steps=self.model_max_steps,
                    max_time_s=self.model_max_time_s,
                ),
                verbose=self.verbose,
            ),
            # 2. after each fit: branch `rollouts_per_step * (steps since the last fit)` rollouts of length k(epoch)
            #    from real states with the current policy (epsilon-greedy for DQN-like hosts)
            ImaginationCallback(
                rollouts_per_step=self.rollouts_per_step,
                rollout_schedule=self.rollout_schedule,
                epoch_length=self.epoch_length,
                model_retain_epochs=self.model_retain_epochs,
                rollout_batch_size=self.rollout_batch_size,
                n_steps=self.imagined_n_steps,
                verbose=self.verbose,
            ),
        ]
        # 3. the host's train() samples `real_ratio` real / rest imagined from ModelAugmentedReplayBuffer.sample()

    def _with_model_callbacks(self, callback: MaybeCallback) -> list:
        """The model callbacks first (they must run before the user's), then the user's callbacks."""
        user_callbacks = [] if callback is None else (list(callback) if isinstance(callback, list) else [callback])
        return [*self.model_callbacks(), *user_callbacks]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dynamics_model"]  # type: ignore[misc]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()  # type: ignore[misc]
        return [*state_dicts, "dynamics_model", "dynamics_model.optimizer"], variables
