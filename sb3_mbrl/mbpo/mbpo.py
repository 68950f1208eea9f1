from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.sac import SAC
from stable_baselines3.sac.policies import MultiInputPolicy, SACPolicy

from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
from sb3_mbrl.common.goal import check_goal_env
from sb3_mbrl.common.model_based import ModelBasedMixin
from sb3_mbrl.common.tasks import RewardFn, TerminationFn
from sb3_mbrl.common.utils import check_model_based_spaces
from sb3_mbrl.mbpo.policies import EnsembleCriticSACPolicy, MlpPolicy

SelfMBPO = TypeVar("SelfMBPO", bound="MBPO")


class MBPO(ModelBasedMixin, SAC):
    """
    Model-Based Policy Optimization (MBPO) over SAC.

    Paper: https://arxiv.org/abs/1906.08253
    Original implementation: https://github.com/jannerm/mbpo

    An ensemble dynamics model is fitted on the real replay buffer every ``model_train_freq`` env steps; after
    each fit, ``rollouts_per_step * model_train_freq`` short rollouts (length from ``rollout_schedule``) are
    branched from real states with the current policy and stored in the replay buffer's imagined pool; SAC then
    trains on batches of ``real_ratio`` real and ``1 - real_ratio`` imagined transitions, ``gradient_steps``
    times per env step. The work happens in three reusable blocks: :class:`ModelLearningCallback`,
    :class:`ImaginationCallback` and :class:`ModelAugmentedReplayBuffer`, wired to SAC by
    :class:`~sb3_mbrl.common.model_based.ModelBasedMixin` (shared with DynaDQN; the schedule is its
    ``model_callbacks()``); SAC's ``train()`` is untouched.

    The class defaults are chosen to work untuned on a small continuous-control env a user just wrote (measured on
    six tasks against tuned SAC: ``benchmarks/mbpo_defaults.py``): the paper's ensemble of 7 with 5 elites,
    ``model_train_freq=250``, 400 rollouts per env step of length 1, ``real_ratio=0.05`` and a model pool of one
    epoch, with three changes that keep what the agent learned: a deterministic ensemble
    (``model_kwargs=dict(probabilistic=False)``; the NLL head's mean drifts on new states), at least 500 gradient
    steps per model fit (``model_fit_kwargs=dict(min_steps=500)``; early stopping on a small buffer stopped fits
    after 12-48 steps and the collapses followed such fits), and 10 SAC updates per env step (the paper's
    InvertedPendulum setting; half the CPU of 20). ``learning_starts=1000`` random steps (the paper's 5000 is
    for MuJoCo locomotion). The MuJoCo entries of the rl-zoo YAML file keep the paper's settings.

    :param policy: The policy model to use: ``MlpPolicy`` (SAC's networks and updates, bit for bit, in less CPU time:
        :class:`~sb3_mbrl.mbpo.policies.FastSACPolicy`) or ``EnsembleCriticPolicy`` (its critics batched);
        ``MultiInputPolicy`` for a goal env (Dict observations with ``observation``, ``achieved_goal``,
        ``desired_goal``: Hindsight Experience Replay with imagined goal rollouts, :mod:`sb3_mbrl.common.goal`)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for adam optimizer of the agent (actor, critics, entropy coefficient)
    :param buffer_size: size of the real replay buffer
    :param learning_starts: how many steps of uniformly random actions to collect before the first model fit and
        SAC update (MBPO's initial exploration)
    :param batch_size: Minibatch size for each SAC gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor
    :param train_freq: Run SAC's ``train()`` (its gradient steps) every ``train_freq`` steps (int or tuple of
        frequency and unit); the dynamics model has its own ``model_train_freq``
    :param gradient_steps: SAC gradient steps after each rollout (10 per env step; the MBPO paper: 10 for
        InvertedPendulum, 20-40 for locomotion; -1: as many as steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: a subclass of :class:`ModelAugmentedReplayBuffer` (default: that class); on a goal
        env SB3's ``HerReplayBuffer`` or a subclass of
        :class:`~sb3_mbrl.common.goal.GoalModelAugmentedReplayBuffer` (default: that class, which is a
        ``HerReplayBuffer``: ``replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future")``)
    :param replay_buffer_kwargs: keyword arguments of the replay buffer
    :param optimize_memory_usage: not supported (must be False)
    :param n_steps: n-step returns over the real rows (SB3's ``NStepReplayBuffer`` computation, done by
        :class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer`); 1: one-step real rows. Imagined rows have
        their own ``imagined_n_steps``
    :param ent_coef: Entropy regularization coefficient ("auto" to learn it)
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps
    :param target_entropy: target entropy when learning ``ent_coef`` ("auto": -dim(A))
    :param use_sde: Whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: Sample a new noise matrix every n steps when using gSDE
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling during the warm up phase
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments passed to the policy on creation; unless they choose an optimiser or
        an Adam implementation, ``optimizer_kwargs={"fused": True}`` is added where the device supports it (the
        same steps, less time per update: :func:`~sb3_mbrl.common.utils.with_fused_adam`)
    :param model_kwargs: keyword arguments of the dynamics model, :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`,
        under its own names (``n_members``, ``n_elites``, ``hidden_sizes``, ``activation``, ``learning_rate``,
        ``weight_decays``, ``probabilistic``, ``autocast_dtype``, ``obs_preprocess``, ...), merged over its defaults
        and :attr:`MODEL_DEFAULTS` (MBPO's model: 7 members, 5 elites, 4 hidden layers of 200 SiLU units, Adam 1e-3,
        MBPO's weight decays; deterministic members: ``probabilistic=False``; pass ``probabilistic=True`` for the
        paper's Gaussian NLL heads). The spaces, the device and the reward/termination sources are set by MBPO
        (their own arguments below)
    :param model_fit_kwargs: keyword arguments of each model fit,
        :func:`~sb3_mbrl.common.models.fit_dynamics_model` (``batch_size``, ``holdout_ratio``, ``patience``,
        ``max_epochs``, ``max_steps``, ``max_time_s``, ...), merged over its defaults and :attr:`MODEL_FIT_DEFAULTS`
        (batch 256, 20 % holdout, early stopping after 5 epochs without improvement, but not before ``min_steps=500``
        gradient steps)
    :param model_train_freq: env steps between model fits
    :param rollouts_per_step: imagined rollouts per env step (branched after each fit)
    :param rollout_schedule: ``[epoch_min, epoch_max, k_min, k_max]``: rollout length grows linearly from
        ``k_min`` to ``k_max`` between those epochs
    :param epoch_length: env steps per epoch (for the schedule and the model-pool size)
    :param model_retain_epochs: epochs of imagined data kept (the pool holds
        ``rollouts_per_step * epoch_length * k * model_retain_epochs`` transitions)
    :param real_ratio: fraction of real transitions in each SAC batch
    :param rollout_batch_size: imagined rollouts computed together (bounds peak memory)
    :param termination_fn: ``f(obs, action, next_obs) -> bool tensor`` for imagined terminations (env-space
        actions), or its import path ``"package.module:function"`` (for YAML files); default: the known function of
        the env's task, else a learned head
    :param reward_fn: ``f(obs, action, next_obs) -> float tensor`` to use instead of the learned reward, or its
        import path
    :param learn_termination: learn a termination classifier and use it (None: iff no termination function is
        known; True: also where the task's function is known, unless a ``termination_fn`` is given)
    :param imagined_n_steps: n-step returns inside the imagined rollouts, under the current policy (model-based
        value expansion, https://arxiv.org/abs/1803.00101): each imagined row carries the discounted reward sum of
        up to n imagined steps and bootstraps with ``gamma ** n`` (SB3's ``discounts`` field); 1: one-step rows.
        Useful only with rollouts longer than one step (``rollout_schedule``)
    :param verbose: Verbosity level: 0 no output, 1 info messages (model fits), 2 debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    # image observations (CnnPolicy) cannot pass MBPO's flat-Box check: not offered; MultiInputPolicy is for goal
    # envs (Dict observation, achieved_goal, desired_goal: HER, sb3_mbrl/common/goal.py)
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "EnsembleCriticPolicy": EnsembleCriticSACPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    # model_kwargs / model_fit_kwargs defaults (a user's keys are merged over them) over the model's and the fit's own
    # defaults (MBPO's): a deterministic ensemble, and fits of at least 500 steps (benchmarks/README.md, "MBPO stability")
    MODEL_DEFAULTS: ClassVar[dict[str, Any]] = dict(probabilistic=False)
    MODEL_FIT_DEFAULTS: ClassVar[dict[str, Any]] = dict(min_steps=500)
    replay_buffer: ModelAugmentedReplayBuffer  # as ModelBasedMixin declares it (SB3: ReplayBuffer | None)

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 10,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        model_kwargs: dict[str, Any] | None = None,
        model_fit_kwargs: dict[str, Any] | None = None,
        model_train_freq: int = 250,
        rollouts_per_step: int = 400,
        rollout_schedule: Sequence[float] = (20, 100, 1, 1),
        epoch_length: int = 1000,
        model_retain_epochs: int = 1,
        real_ratio: float = 0.05,
        rollout_batch_size: int = 50_000,
        termination_fn: TerminationFn | str | None = None,
        reward_fn: RewardFn | str | None = None,
        learn_termination: bool | None = None,
        imagined_n_steps: int = 1,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        goal = False
        if env is not None:
            # make the env here so that a wrong space gets our error, not SAC's assertion or a later failure
            env = maybe_make_env(env, verbose)
            # a goal env (Dict observation, achieved_goal, desired_goal): HER + imagined goal rollouts (common/goal.py)
            goal = check_goal_env(env, "MBPO", policy)
            if not goal:
                check_model_based_spaces(env.observation_space, env.action_space, "MBPO", kind="continuous")
        replay_buffer_class, replay_buffer_kwargs = self._model_based_buffer_args(
            replay_buffer_class, replay_buffer_kwargs, n_steps, real_ratio, gamma, goal=goal
        )
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self._init_model_based(
            model_kwargs=model_kwargs,
            model_fit_kwargs=model_fit_kwargs,
            model_train_freq=model_train_freq,
            rollouts_per_step=rollouts_per_step,
            rollout_schedule=rollout_schedule,
            epoch_length=epoch_length,
            model_retain_epochs=model_retain_epochs,
            real_ratio=real_ratio,
            rollout_batch_size=rollout_batch_size,
            termination_fn=termination_fn,
            reward_fn=reward_fn,
            learn_termination=learn_termination,
            imagined_n_steps=imagined_n_steps,
            model_defaults=self.MODEL_DEFAULTS,
            model_fit_defaults=self.MODEL_FIT_DEFAULTS,
        )
        if _init_setup_model:
            self._setup_model()

    def learn(
        self: SelfMBPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MBPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMBPO:
        self._warn_if_only_random(total_timesteps, reset_num_timesteps)
        return super().learn(
            total_timesteps=total_timesteps,
            callback=self._with_model_callbacks(callback),
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
