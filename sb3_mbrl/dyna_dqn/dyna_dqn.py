from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.dqn import DQN
from stable_baselines3.dqn.policies import DQNPolicy, MlpPolicy

from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
from sb3_mbrl.common.callbacks import ImaginationCallback, epsilon_greedy_policy_fn
from sb3_mbrl.common.double_q import attach_double_q
from sb3_mbrl.common.model_based import ModelBasedMixin
from sb3_mbrl.common.tasks import RewardFn, TerminationFn
from sb3_mbrl.common.utils import check_model_based_spaces

SelfDynaDQN = TypeVar("SelfDynaDQN", bound="DynaDQN")


#: DynaDQN's default learning rate: the zoo's CartPole-v1 rate, 2.3e-3, annealed linearly to 0 over learn()'s steps
DEFAULT_LEARNING_RATE = LinearSchedule(2.3e-3, 0.0, 1.0)


class DynaDQN(ModelBasedMixin, DQN):
    """
    Dyna-DQN: Deep Q-Network trained on real and model-imagined transitions (Dyna over DQN).

    Dyna (Sutton 1990, "Integrated architectures for learning, planning, and reacting based on approximating
    dynamic programming"): https://doi.org/10.1016/B978-1-55860-141-3.50030-4
    Design (model ensemble, short branched rollouts, mixed batches): MBPO, https://arxiv.org/abs/1906.08253
    DQN: https://www.nature.com/articles/nature14236

    An ensemble dynamics model over one-hot actions, with reward and termination heads, is fitted on the real
    replay buffer every ``model_train_freq`` env steps; after each fit, ``rollouts_per_step`` times the steps
    since the last fit short rollouts (length from ``rollout_schedule``) are branched from real start states
    under the current epsilon-greedy policy and stored in the replay buffer's imagined pool, each imagined step as
    an ``imagined_n_steps``-step return under that policy (model-based value expansion,
    https://arxiv.org/abs/1803.00101); DQN then trains on batches of ``real_ratio`` real (one-step) and
    ``1 - real_ratio`` imagined transitions, each bootstrapping with its own discount. This is Dyna's planning step
    done with DQN's own update: DQN's ``train()`` is untouched. The work happens in the shared blocks
    :class:`~sb3_mbrl.common.callbacks.ModelLearningCallback`, :class:`~sb3_mbrl.common.callbacks.ImaginationCallback`
    and :class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer`, wired as for MBPO by
    :class:`~sb3_mbrl.common.model_based.ModelBasedMixin`.

    Imagined terminations come from ``termination_fn``, else the known function of the env's task
    (``sb3_mbrl.common.tasks``: CartPole, Acrobot and MountainCar among the discrete-action tasks), else a learned
    termination head; ``learn_termination=True`` uses the learned head even where the function is known.

    Defaults are chosen for CartPole-v1 (see ``benchmarks/README.md``). The DQN part is the rl-zoo's tuned
    CartPole-v1 DQN (``learning_rate=2.3e-3``, ``batch_size=64``, ``buffer_size=100_000``, ``learning_starts=1000``,
    ``target_update_interval=10``, ``train_freq=256``, ``exploration_fraction=0.16``, ``exploration_final_eps=0.04``,
    ``net_arch=[256, 256]``) except ``gradient_steps=256``: the zoo's 128 updates plus as many planning updates, so
    that with ``real_ratio=0.5`` each rollout replays as many real rows as the zoo's DQN, and the learning rate is
    annealed linearly to 0. The model part is small (5 members / 3 elites of two hidden layers of 64), refitted
    every 1,000 env steps for at most 1,000 gradient steps (early stopping otherwise), 20 rollouts of 5 steps per
    env step whose rows carry 5-step returns (on
    CartPole-v1 this is what makes the imagined data worth more than the same number of real-data updates: one-step
    rows did not, see ``benchmarks/README.md``; one-step rollouts where the termination has to be learned), one epoch
    (1,000 env steps) of imagined data kept, and, where the termination is learned, a head whose terminal rows weigh
    5 (a missed imagined termination teaches the agent that falling is harmless, a false one only makes it more
    careful).
    ``exploration_fraction`` is a fraction of the ``total_timesteps`` of ``learn()`` (the zoo trains CartPole for
    50k steps).

    :param policy: The policy model to use: MlpPolicy (the dynamics model needs flat Box observations)
    :param env: The environment to learn from (if registered in Gym, can be str); Discrete actions only
    :param learning_rate: The learning rate of the Q-network's Adam optimizer, it can be a function of the current
        progress remaining (from 1 to 0). Default: 2.3e-3 annealed linearly to 0 over ``learn()``'s
        ``total_timesteps`` (``stable_baselines3.common.utils.LinearSchedule(2.3e-3, 0.0, 1.0)``, the zoo's
        ``lin_2.3e-3``): with a constant 2.3e-3, solved CartPole runs fall back and 1 of 5 seeds ended solved at
        50,000 steps, with the schedule 4 of 5 (``benchmarks/README.md``). Like ``exploration_fraction``, it follows
        the ``total_timesteps`` of each ``learn()`` call; pass a float for a constant rate (e.g. when calling
        ``learn()`` in short pieces)
    :param buffer_size: size of the real replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before the first Q-network update
        and the first model fit
    :param batch_size: Minibatch size for each gradient update (real and imagined rows together)
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1) default 1 for hard update
    :param gamma: the discount factor
    :param train_freq: Run DQN's ``train()`` (its gradient steps) every ``train_freq`` steps (the dynamics model has its
        own ``model_train_freq``). Alternatively pass a tuple of frequency and unit
        like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many gradient steps to do after each rollout (see ``train_freq``); -1: as many as
        env steps done during the rollout
    :param replay_buffer_class: a subclass of :class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer`
        (default: that class)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation
    :param optimize_memory_usage: not supported (must be False: the model is fitted on explicit next observations)
    :param n_steps: n-step returns over the real rows (SB3's ``NStepReplayBuffer`` computation, done by
        :class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer`); 1: one-step real rows. Imagined rows have
        their own ``imagined_n_steps``
    :param target_update_interval: update the target network every ``target_update_interval`` environment steps.
    :param exploration_fraction: fraction of entire training period over which the exploration rate is reduced
    :param exploration_initial_eps: initial value of random action probability
    :param exploration_final_eps: final value of random action probability
    :param max_grad_norm: The maximum value for the gradient clipping
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (default:
        ``dict(net_arch=[256, 256])``, the rl-zoo's CartPole-v1 network); fused Adam is added as for MBPO
        (:func:`~sb3_mbrl.common.utils.with_fused_adam`)
    :param model_kwargs: keyword arguments of the dynamics model, :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`,
        under its own names (``n_members``, ``n_elites``, ``hidden_sizes``, ``activation``, ``learning_rate``,
        ``weight_decays``, ``termination_pos_weight``, ...), merged over DynaDQN's defaults
        ``dict(n_members=5, n_elites=3, hidden_sizes=(64, 64), termination_pos_weight=5.0)``: a small model, and a
        learned termination head (where one is used) whose terminal rows weigh 5, since terminations are rare. The
        spaces, the device and the reward/termination sources are set by DynaDQN (their own arguments below)
    :param model_fit_kwargs: keyword arguments of each model fit, :func:`~sb3_mbrl.common.models.fit_dynamics_model`
        (``batch_size``, ``holdout_ratio``, ``patience``, ``max_epochs``, ``max_steps``, ``max_time_s``, ...), merged
        over DynaDQN's default ``dict(max_steps=1000)``: early fits on little data still run many epochs, late fits
        on a large buffer stay cheap (fits warm-start from the previous weights)
    :param model_train_freq: env steps between model fits (fits happen at the end of a ``train_freq`` chunk)
    :param rollouts_per_step: imagined rollouts per env step since the last fit (branched after each fit)
    :param rollout_schedule: ``[epoch_min, epoch_max, k_min, k_max]``: rollout length grows linearly from
        ``k_min`` to ``k_max`` between those epochs; None (default): ``(0, 1, 5, 5)`` (5-step rollouts) where
        imagined terminations come from a function, ``(0, 1, 1, 1)`` where they come from the learned head
    :param epoch_length: env steps per epoch (for the schedule and the imagined-pool size)
    :param model_retain_epochs: epochs of imagined data kept (the pool holds
        ``rollouts_per_step * epoch_length * k * model_retain_epochs`` transitions)
    :param real_ratio: fraction of real transitions in each DQN batch (the rest is imagined once a fit happened)
    :param rollout_batch_size: imagined rollouts computed together (bounds peak memory)
    :param termination_fn: ``f(obs, action, next_obs) -> bool tensor`` for imagined terminations (``action`` is
        one-hot); default: the known function of the env's task, else a learned head
    :param reward_fn: ``f(obs, action, next_obs) -> float tensor`` (one-hot ``action``) to use instead of the
        learned reward
    :param learn_termination: learn a termination classifier and use it (None: iff no termination function is
        known; True: also where the task's function is known, unless a ``termination_fn`` is given)
    :param imagined_n_steps: n-step returns inside the imagined rollouts, under the current policy (model-based
        value expansion, https://arxiv.org/abs/1803.00101): each imagined row carries the discounted reward sum of
        up to n imagined steps and bootstraps with ``gamma ** n`` (SB3's ``discounts`` field); 1: one-step rows.
        Useful only with rollouts longer than one step (``rollout_schedule``). None (default): 5 where imagined
        terminations come from a function (the task's known one or ``termination_fn``), 1 where they come from the
        learned head: multi-step rows compound the head's errors (on CartPole with the learned head, 5-step rows
        solved neither of two seeds in 50k steps, one-step rows 4 of 5)
    :param imagined_first_action: ``"policy"``: imagined rollouts follow the epsilon-greedy policy from their first
        step; ``"uniform"``: their first action is uniformly random (the later ones the policy's), so that the
        imagined rows value every action of the real start states, not only the greedy one
    :param imagined_exploration_rate: epsilon of the epsilon-greedy policy that the imagined rollouts follow (None:
        the agent's current ``exploration_rate``, i.e. the behaviour policy's); e.g. ``exploration_final_eps`` makes
        the imagined n-step returns those of the near-greedy policy DQN is learning rather than of the exploring one
    :param double_q: bootstrap with Double DQN's target (https://arxiv.org/abs/1509.06461): the online network picks
        the next action, the target network values it, instead of the target network's max, which overestimates
        (:class:`~sb3_mbrl.common.double_q.DoubleQTarget`; DQN's ``train()`` is untouched)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (model fits), 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    # model_kwargs / model_fit_kwargs defaults (a user's keys are merged over them)
    MODEL_DEFAULTS: ClassVar[dict[str, Any]] = dict(n_members=5, n_elites=3, hidden_sizes=(64, 64), termination_pos_weight=5.0)
    MODEL_FIT_DEFAULTS: ClassVar[dict[str, Any]] = dict(max_steps=1000)
    replay_buffer: ModelAugmentedReplayBuffer  # as ModelBasedMixin declares it (SB3: ReplayBuffer | None)

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = DEFAULT_LEARNING_RATE,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        batch_size: int = 64,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 256,
        gradient_steps: int = 256,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10,
        exploration_fraction: float = 0.16,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.04,
        max_grad_norm: float = 10,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        model_kwargs: dict[str, Any] | None = None,
        model_fit_kwargs: dict[str, Any] | None = None,
        model_train_freq: int = 1000,
        rollouts_per_step: int = 20,
        rollout_schedule: Sequence[float] | None = None,
        epoch_length: int = 1000,
        model_retain_epochs: int = 1,
        real_ratio: float = 0.5,
        rollout_batch_size: int = 50_000,
        termination_fn: TerminationFn | str | None = None,
        reward_fn: RewardFn | str | None = None,
        learn_termination: bool | None = None,
        imagined_n_steps: int | None = None,
        imagined_first_action: str = "policy",
        imagined_exploration_rate: float | None = None,
        double_q: bool = False,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if env is not None:
            # make the env here so that a wrong space gets our error, not DQN's assertion
            env = maybe_make_env(env, verbose)
            check_model_based_spaces(env.observation_space, env.action_space, "DynaDQN", kind="discrete")
        if policy_kwargs is None:
            policy_kwargs = dict(net_arch=[256, 256])
        replay_buffer_class, replay_buffer_kwargs = self._model_based_buffer_args(
            replay_buffer_class, replay_buffer_kwargs, n_steps, real_ratio, gamma
        )
        super().__init__(
            policy, env, learning_rate=learning_rate, buffer_size=buffer_size, learning_starts=learning_starts,
            batch_size=batch_size, tau=tau, gamma=gamma, train_freq=train_freq, gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class, replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage, n_steps=n_steps,
            target_update_interval=target_update_interval, exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps, exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm, stats_window_size=stats_window_size, tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs, verbose=verbose, seed=seed, device=device, _init_setup_model=False,
        )
        self._init_model_based(
            model_kwargs=model_kwargs, model_fit_kwargs=model_fit_kwargs, model_train_freq=model_train_freq,
            rollouts_per_step=rollouts_per_step, rollout_schedule=rollout_schedule, epoch_length=epoch_length,
            model_retain_epochs=model_retain_epochs, real_ratio=real_ratio, rollout_batch_size=rollout_batch_size,
            termination_fn=termination_fn, reward_fn=reward_fn, learn_termination=learn_termination,
            imagined_n_steps=imagined_n_steps, model_defaults=self.MODEL_DEFAULTS,
            model_fit_defaults=self.MODEL_FIT_DEFAULTS,
        )
        if imagined_first_action not in ("policy", "uniform"):
            raise ValueError(f"DynaDQN: imagined_first_action must be 'policy' or 'uniform', got {imagined_first_action!r}")
        self.imagined_first_action = imagined_first_action
        if imagined_exploration_rate is not None and not 0.0 <= imagined_exploration_rate <= 1.0:
            raise ValueError(f"DynaDQN: imagined_exploration_rate must be in [0, 1] or None, got {imagined_exploration_rate}")
        self.imagined_exploration_rate = imagined_exploration_rate
        self.double_q = double_q
        if _init_setup_model:
            self._setup_model()

    def _create_aliases(self) -> None:
        super()._create_aliases()
        if getattr(self, "double_q", False):  # files saved before double_q existed load without it
            attach_double_q(self)

    def model_callbacks(self) -> list[BaseCallback]:
        """ModelBasedMixin's schedule, with the imagination's first action and epsilon set by ``imagined_first_action``
        and ``imagined_exploration_rate``."""
        callbacks = super().model_callbacks()
        for callback in callbacks:
            if isinstance(callback, ImaginationCallback):
                callback.first_action = self.imagined_first_action
                if self.imagined_exploration_rate is not None:
                    callback.policy_fn = functools.partial(epsilon_greedy_policy_fn, epsilon=self.imagined_exploration_rate)
        return callbacks

    def _auto_imagination(self, learned_termination: bool) -> tuple[tuple[float, ...], int]:
        """5-step rollouts with 5-step returns where terminations are exact, one-step rows where they are learned."""
        return ((0, 1, 1, 1), 1) if learned_termination else ((0, 1, 5, 5), 5)

    def learn(
        self: SelfDynaDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "DynaDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDynaDQN:
        self._warn_if_only_random(total_timesteps, reset_num_timesteps)
        return super().learn(
            total_timesteps=total_timesteps,
            callback=self._with_model_callbacks(callback),
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
