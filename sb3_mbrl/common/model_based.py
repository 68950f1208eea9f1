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

import numbers
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
from sb3_mbrl.common.callbacks import ImaginationCallback, ModelLearningCallback, rollout_length
from sb3_mbrl.common.goal import (
    GoalImaginationCallback,
    goal_buffer_class,
    is_goal_observation_space,
    make_goal_dynamics_model,
)
from sb3_mbrl.common.model_settings import (
    OFF_POLICY_RESERVED,
    resolve_model_fit_kwargs,
    resolve_model_kwargs,
    with_history_layout,
)
from sb3_mbrl.common.model_state import ModelBasedState
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.common.save_util import ClearLoadErrorsMixin
from sb3_mbrl.common.tasks import RewardFn, TerminationFn, probe_task_fn
from sb3_mbrl.common.torch_layers import with_history_features
from sb3_mbrl.common.utils import (
    BufferActionAdapter,
    check_finite_transition,
    check_n_steps,
    resolve_callable,
    resolve_termination,
    vec_env_task_key,
    with_fused_adam,
)


class ModelBasedMixin(ClearLoadErrorsMixin):
    """
    Dyna-style model-based training for an SB3 off-policy algorithm (MBPO's schedule,
    https://arxiv.org/abs/1906.08253): an :class:`EnsembleDynamicsModel` in ``self.dynamics_model``, fitted by
    :class:`ModelLearningCallback`, imagined into the buffer by :class:`ImaginationCallback`, mixed into the
    host's batches by :class:`ModelAugmentedReplayBuffer`; the model and its optimiser are saved with the agent, and
    so is the fit schedule the two callbacks share (``self.model_based_state``, a :class:`ModelBasedState`).
    """

    dynamics_model: EnsembleDynamicsModel
    replay_buffer: ModelAugmentedReplayBuffer
    model_based_state: ModelBasedState

    @classmethod
    def _model_based_buffer_args(
        cls,
        replay_buffer_class: type[ReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
        n_steps: int,
        real_ratio: float,
        gamma: float = 0.99,
        goal: bool = False,
    ) -> tuple[type[ReplayBuffer], dict[str, Any]]:
        """Check the host's buffer arguments and return the buffer class and kwargs (with ``real_ratio``, and
        ``n_steps``/``gamma`` for n-step real rows). ``goal``: the env is a goal env (HER's buffer, see
        :mod:`sb3_mbrl.common.goal`)."""
        if goal:
            if check_n_steps(n_steps) > 1:
                raise ValueError(f"{cls.__name__} on a goal env (HER) stores one-step rows: n_steps must be 1")
            replay_buffer_kwargs = dict(replay_buffer_kwargs or {})
            replay_buffer_kwargs.setdefault("real_ratio", real_ratio)
            return goal_buffer_class(replay_buffer_class, cls.__name__), replay_buffer_kwargs
        if replay_buffer_class is not None and issubclass(replay_buffer_class, HerReplayBuffer):
            raise ValueError(
                f"{cls.__name__}: {replay_buffer_class.__name__} relabels goals and needs a goal env, whose "
                "observation space is a Dict with the keys observation, achieved_goal and desired_goal."
            )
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
        model_kwargs: dict[str, Any] | None,
        model_fit_kwargs: dict[str, Any] | None,
        model_train_freq: int,
        rollouts_per_step: int,
        rollout_schedule: Sequence[float] | None,
        epoch_length: int,
        model_retain_epochs: int,
        real_ratio: float,
        rollout_batch_size: int,
        termination_fn: TerminationFn | str | None,
        reward_fn: RewardFn | str | None,
        learn_termination: bool | None,
        imagined_n_steps: int | None = 1,
        model_defaults: dict[str, Any] | None = None,
        model_fit_defaults: dict[str, Any] | None = None,
    ) -> None:
        """
        Check and store the model settings (after the host's ``__init__``, before ``_setup_model``).

        ``model_kwargs`` / ``model_fit_kwargs`` are merged over the algorithm's ``model_defaults`` /
        ``model_fit_defaults`` (:mod:`sb3_mbrl.common.model_settings`); ``imagined_n_steps`` makes the imagined rows
        n-step returns under the current policy (:class:`ImaginationCallback`'s ``n_steps``).
        ``rollout_schedule=None`` / ``imagined_n_steps=None`` are resolved in ``_setup_model``, once the source of
        imagined terminations is known, by :meth:`_auto_imagination`. Everything that can be checked without
        training is checked here: a wrong key, a schedule of the wrong length, a reward or termination function that
        is not callable (or an import path that does not resolve).
        """
        name = type(self).__name__
        if imagined_n_steps is not None:
            imagined_n_steps = check_n_steps(imagined_n_steps, "imagined_n_steps")
        if rollout_schedule is not None:
            rollout_length(rollout_schedule, 0)  # validates its length and values
        for arg, value in (("model_train_freq", model_train_freq), ("rollouts_per_step", rollouts_per_step),
                           ("epoch_length", epoch_length), ("model_retain_epochs", model_retain_epochs),
                           ("rollout_batch_size", rollout_batch_size)):
            if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: {arg} must be an integer >= 1, got {value!r}")
        if not 0.0 < real_ratio <= 1.0:
            raise ValueError(f"{name}: real_ratio must be in (0, 1], got {real_ratio}")
        self.model_kwargs = with_history_layout(
            resolve_model_kwargs(name, model_kwargs, model_defaults or {}, OFF_POLICY_RESERVED), model_kwargs,
            self.env,  # type: ignore[attr-defined]
        )
        self.model_fit_kwargs = resolve_model_fit_kwargs(name, model_fit_kwargs, model_fit_defaults or {})
        self.model_train_freq = model_train_freq
        self.rollouts_per_step = rollouts_per_step
        self.rollout_schedule = None if rollout_schedule is None else tuple(rollout_schedule)
        self.epoch_length = epoch_length
        self.model_retain_epochs = model_retain_epochs
        self.real_ratio = real_ratio
        self.rollout_batch_size = rollout_batch_size
        self.termination_fn = resolve_callable(termination_fn, "termination_fn")
        self.reward_fn = resolve_callable(reward_fn, "reward_fn")
        self.learn_termination = learn_termination
        self.imagined_n_steps = imagined_n_steps
        # saved, so load() without an env still finds the task
        self._task_key = vec_env_task_key(self.env)  # type: ignore[attr-defined]
        self.model_based_state = ModelBasedState()  # the fit counters and schedule, saved with the agent

    def _setup_model(self) -> None:
        # fused Adam for the agent's networks where available: the same steps, less time per update
        self.policy_kwargs = with_fused_adam(self.policy_kwargs, self.device)  # type: ignore[has-type, attr-defined]
        # a HistoryObservation window: the agent's networks also get its frame differences (the hidden velocities)
        self.policy_kwargs = with_history_features(self.policy_kwargs, self.env)  # type: ignore[attr-defined]
        with warnings.catch_warnings():
            # SB3 warns that n_steps > 1 is ignored with a custom buffer class: ours gets n_steps in its kwargs
            warnings.filterwarnings("ignore", message=r"`n_steps=\d+` is ignored because a custom")
            super()._setup_model()  # type: ignore[misc]
        self.model_based_state = ModelBasedState.of(self)  # load(): agents saved before it held the counters apart
        if is_goal_observation_space(self.observation_space):  # type: ignore[attr-defined]
            self._setup_goal_model()
            return
        fn, learn_termination, source = resolve_termination(
            self.env, self._task_key, self.termination_fn, self.learn_termination  # type: ignore[attr-defined]
        )
        self.learn_termination = learn_termination  # saved resolved, so load() rebuilds the same heads
        # the user's functions, called once on a batch from the spaces: a wrong output is refused before any env step
        for user_fn, fn_name, kind in ((self.termination_fn, "termination_fn", "termination"),  # type: ignore[attr-defined]
                                       (self.reward_fn, "reward_fn", "reward")):  # type: ignore[attr-defined]
            probe_task_fn(user_fn, self.observation_space, self.action_space, fn_name, kind)  # type: ignore[attr-defined]
        if self.rollout_schedule is None or self.imagined_n_steps is None:  # saved resolved too
            schedule, n_steps = self._auto_imagination(learned_termination=learn_termination)
            if self.rollout_schedule is None:
                self.rollout_schedule = tuple(schedule)
            if self.imagined_n_steps is None:
                self.imagined_n_steps = int(n_steps)
        self.termination_source = source  # printed at the first learn() (not at every load())
        self.dynamics_model = EnsembleDynamicsModel(
            self.observation_space,  # type: ignore[attr-defined]
            self.action_space,  # type: ignore[attr-defined]
            **self.model_kwargs,
            learn_termination=learn_termination,
            termination_fn=BufferActionAdapter(fn, self.action_space) if fn is not None else None,  # type: ignore[attr-defined]
            reward_fn=BufferActionAdapter(self.reward_fn, self.action_space) if self.reward_fn is not None else None,  # type: ignore[attr-defined]
            actions_rescaled=isinstance(self.action_space, spaces.Box),  # type: ignore[attr-defined]
            device=self.device,  # type: ignore[attr-defined]
        )

    def _setup_goal_model(self) -> None:
        """The dynamics model of a goal env (:func:`~sb3_mbrl.common.goal.make_goal_dynamics_model`): it predicts
        ``(observation, achieved_goal)``; rewards come from the env's ``compute_reward``, terminations from its
        ``compute_terminated`` (if any) in :class:`~sb3_mbrl.common.goal.GoalImaginationCallback`."""
        name = type(self).__name__
        for arg in ("termination_fn", "reward_fn"):
            if getattr(self, arg) is not None:
                raise ValueError(
                    f"{name} on a goal env takes rewards from the env's compute_reward and terminations from its "
                    f"compute_terminated: remove {arg}."
                )
        if self.learn_termination:  # type: ignore[has-type]
            raise ValueError(f"{name} on a goal env learns no termination head: remove learn_termination=True.")
        self.learn_termination = False
        if self.rollout_schedule is None or self.imagined_n_steps is None:
            schedule, _ = self._auto_imagination(learned_termination=False)
            self.rollout_schedule = self.rollout_schedule or tuple(schedule)
            self.imagined_n_steps = 1
        if self.imagined_n_steps != 1:
            raise ValueError(f"{name} on a goal env imagines one-step rows (HER's): imagined_n_steps must be 1.")
        self.termination_source = "the goal env (compute_reward for rewards; rollouts end by length)"
        space, action_space = self.observation_space, self.action_space  # type: ignore[attr-defined]
        self.dynamics_model = make_goal_dynamics_model(space, action_space, **self.model_kwargs, device=self.device)  # type: ignore[attr-defined]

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
        assert self.rollout_schedule is not None and self.imagined_n_steps is not None  # resolved in _setup_model
        return [
            # 1. every `model_train_freq` env steps: fit the ensemble on the whole real buffer
            ModelLearningCallback(
                model_train_freq=self.model_train_freq,
                fit_kwargs=dict(self.model_fit_kwargs),
                verbose=self.verbose,  # type: ignore[attr-defined]
            ),
            # 2. after each fit: branch `rollouts_per_step * (steps since the last fit)` rollouts of length k(epoch)
            #    from real states with the current policy (epsilon-greedy for DQN-like hosts)
            (GoalImaginationCallback if is_goal_observation_space(self.observation_space) else ImaginationCallback)(  # type: ignore[attr-defined]
                rollouts_per_step=self.rollouts_per_step,
                rollout_schedule=self.rollout_schedule,
                epoch_length=self.epoch_length,
                model_retain_epochs=self.model_retain_epochs,
                rollout_batch_size=self.rollout_batch_size,
                n_steps=self.imagined_n_steps,
                verbose=self.verbose,  # type: ignore[attr-defined]
            ),
        ]
        # 3. the host's train() samples `real_ratio` real / rest imagined from ModelAugmentedReplayBuffer.sample()

    def _warn_if_only_random(self, total_timesteps: int, reset_num_timesteps: bool) -> None:
        """Warn when a ``learn()`` call ends before ``learning_starts``: the run would only act randomly."""
        start = 0 if reset_num_timesteps else self.num_timesteps  # type: ignore[attr-defined]
        learning_starts = self.learning_starts  # type: ignore[attr-defined]
        if start + total_timesteps <= learning_starts:
            warnings.warn(
                f"{type(self).__name__}.learn({total_timesteps}) ends at step {start + total_timesteps}, before "
                f"learning_starts={learning_starts}: the agent will only act randomly and neither the model nor the "
                "policy will be trained. Pass a larger total_timesteps or a smaller learning_starts.",
                stacklevel=3,
            )

    @property
    def _n_model_fits(self) -> int:
        """Model fits that succeeded (read-only: ``model_based_state.n_fits``)."""
        return self.model_based_state.n_fits

    def _with_model_callbacks(self, callback: MaybeCallback) -> list:
        """The model callbacks first (they must run before the user's), then the user's callbacks."""
        user_callbacks = [] if callback is None else (list(callback) if isinstance(callback, list) else [callback])
        if self.verbose >= 1 and not getattr(self, "_printed_termination_source", False):  # type: ignore[attr-defined]
            print(f"{type(self).__name__}: imagined terminations come from {self.termination_source}")
            self._printed_termination_source = True
        return [*self.model_callbacks(), *user_callbacks]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dynamics_model", "_printed_termination_source"]  # type: ignore[misc]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()  # type: ignore[misc]
        return [*state_dicts, "dynamics_model", "dynamics_model.optimizer"], variables


class DynamicsModelSaveMixin(ClearLoadErrorsMixin):
    """
    ``save()`` / ``load()`` for an SB3 algorithm whose ``dynamics_model`` was attached by hand (the blocks on TD3, TQC,
    CrossQ, ...): the model's weights, normalisers, elites and optimiser go into the zip as state dicts, as MBPO's
    do, instead of being cloudpickled into its JSON data, and ``load()`` rebuilds the model from its constructor
    arguments before loading them. Put it first in the bases::

        class TD3WithModel(DynamicsModelSaveMixin, TD3):
            pass

        td3 = TD3WithModel("MlpPolicy", env, replay_buffer_class=ModelAugmentedReplayBuffer)
        td3.dynamics_model = EnsembleDynamicsModel(td3.observation_space, td3.action_space)
        td3.learn(5_000, callback=[ModelLearningCallback(), ImaginationCallback()])
        td3.save("td3_model")
        td3 = TD3WithModel.load("td3_model")  # td3.dynamics_model is back

    The model's reward and termination functions are saved with its constructor arguments (by reference for
    module-level functions, as SB3 saves ``policy_kwargs``).
    """

    dynamics_model: EnsembleDynamicsModel

    def save(self, *args: Any, **kwargs: Any) -> None:
        model = getattr(self, "dynamics_model", None)
        self._dynamics_model_init = (
            {k: v for k, v in model.init_kwargs.items() if k != "device"} if isinstance(model, EnsembleDynamicsModel)
            else None
        )
        super().save(*args, **kwargs)  # type: ignore[misc]

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
        init = getattr(self, "_dynamics_model_init", None)
        if init is not None:  # load(): the model is rebuilt here, its state dict is loaded next
            self.dynamics_model = EnsembleDynamicsModel(**init, device=self.device)  # type: ignore[attr-defined]

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dynamics_model"]  # type: ignore[misc]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()  # type: ignore[misc]
        if isinstance(getattr(self, "dynamics_model", None), EnsembleDynamicsModel):
            state_dicts = [*state_dicts, "dynamics_model", "dynamics_model.optimizer"]
        return state_dicts, variables
