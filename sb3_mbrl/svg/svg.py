from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import SACPolicy
from torch.nn import functional as F

from sb3_mbrl.common.model_gradients import check_reparameterizable, frozen_parameters, reparameterized_step
from sb3_mbrl.common.tasks import RewardFn, TerminationFn
from sb3_mbrl.common.utils import check_model_based_spaces
from sb3_mbrl.mbpo.mbpo import MBPO
from sb3_mbrl.mbpo.policies import EnsembleCriticSACPolicy, MlpPolicy

SelfSVG = TypeVar("SelfSVG", bound="SVG")


class SVG(MBPO):
    """
    Stochastic Value Gradients, SVG(H), over MBPO's model and SAC's critic (MAAC-style: the actor is trained by
    backpropagating an H-step imagined return through the learned ensemble, the critic bootstraps its end).

    Papers: Heess et al., *Learning Continuous Control Policies by Stochastic Value Gradients*, 2015,
    https://arxiv.org/abs/1510.09142 (SVG(H), section 4); Clavera, Fu, Abbeel, *Model-Augmented Actor-Critic:
    Backpropagating through Paths*, ICLR 2020, https://arxiv.org/abs/2005.08068 (eq. 4: the H-step objective with a
    learned terminal Q over an ensemble). Original implementation of MAAC: https://github.com/ignasiclavera/MAAC

    Everything but the actor's loss is MBPO's (:class:`~sb3_mbrl.MBPO`, which it subclasses): the ensemble
    (``self.dynamics_model``) is fitted by :class:`~sb3_mbrl.ModelLearningCallback` every ``model_train_freq`` env
    steps, :class:`~sb3_mbrl.ImaginationCallback` branches short rollouts into the
    :class:`~sb3_mbrl.ModelAugmentedReplayBuffer`, and the critics take SAC's TD step (with the entropy term and
    SAC's learned entropy coefficient) on batches of ``real_ratio`` real and imagined rows. The actor instead
    maximises, from the batch's states ``s_0``,

    ``J = E[ sum_{t<H} gamma^t c_t (r(s_t, a_t) - alpha log pi(a_t|s_t)) + gamma^H c_H (min_i Q_i(s_H, a_H) -
    alpha log pi(a_H|s_H)) ]``

    with reparameterised actions ``a_t = tanh(mu + sigma * eps)`` (``actor.action_log_prob``), reparameterised model
    steps ``s_{t+1} = s_t + mean_m + std_m * eps'`` of a random elite ``m`` per row
    (:func:`~sb3_mbrl.common.model_gradients.reparameterized_step`), the model's reward (or ``reward_fn``), and
    ``c_t`` the probability that the imagined path has not terminated before ``t`` (from the termination function or
    the learned head; no gradient unless ``termination_gradient``). ``H = 0`` is SAC's actor loss, which is used
    until the first model fit succeeds.
    The gradient is guarded: a short ``horizon``, the actor's gradient norm clipped to ``max_grad_norm``, no
    gradient into the ensemble or the critics during the actor step (their parameters are frozen), and a step with
    a NaN/inf loss or gradient is skipped (``train/svg_skipped_steps``).

    Because each actor step sees H model steps of the policy's consequences, SVG needs far fewer gradient steps per
    env step than MBPO: ``gradient_steps=2`` by default (MBPO: 10).

    :param policy: The policy model to use: ``MlpPolicy`` (SAC's networks with cheaper updates,
        :class:`~sb3_mbrl.mbpo.policies.FastSACPolicy`) or ``EnsembleCriticPolicy`` (its critics batched)
    :param env: The environment to learn from (if registered in Gym, can be str); flat Box observations and bounded
        Box actions
    :param learning_rate: learning rate for adam optimizer of the agent (actor, critics, entropy coefficient); 1e-3 (rl-zoo3's
        SAC entry for Pendulum; SAC's 3e-4 learned later on Pendulum at two updates per env step)
    :param buffer_size: size of the real replay buffer
    :param learning_starts: how many steps of uniformly random actions to collect before the first model fit and
        agent update (MBPO's 1000)
    :param batch_size: Minibatch size of each gradient step (the critic's TD batch; its states are the actor's start
        states ``s_0``)
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1)
    :param gamma: the discount factor (of the critic's target and of the imagined return)
    :param train_freq: Run ``train()`` every ``train_freq`` steps (int or tuple of frequency and unit); the dynamics
        model has its own ``model_train_freq``
    :param gradient_steps: gradient steps (one critic and one actor update each) after each rollout: 2 per env step,
        a fifth of MBPO's 10 (-1: as many as steps)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: a subclass of :class:`~sb3_mbrl.ModelAugmentedReplayBuffer` (default: that class)
    :param replay_buffer_kwargs: keyword arguments of the replay buffer
    :param optimize_memory_usage: not supported (must be False)
    :param n_steps: n-step returns over the real rows of the critic's batches; 1: one-step rows
    :param ent_coef: Entropy regularization coefficient ("auto" to learn it, SAC's way, from 1.0; "auto_0.1", the
        default: learned from 0.1, since at two updates per env step a temperature starting at 1.0 stays high for
        thousands of env steps); it weighs the entropy bonus of every imagined step of the actor's objective too
    :param target_update_interval: update the target network every ``target_update_interval`` gradient steps
    :param target_entropy: target entropy when learning ``ent_coef`` ("auto": -dim(A))
    :param use_sde: not supported (must be False: each imagined step draws fresh reparameterised action noise)
    :param sde_sample_freq: unused (gSDE is not supported)
    :param use_sde_at_warmup: unused (gSDE is not supported)
    :param stats_window_size: Window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments passed to the policy on creation (fused Adam is added as in MBPO)
    :param model_kwargs: keyword arguments of the dynamics model, :class:`~sb3_mbrl.EnsembleDynamicsModel`, merged
        over its defaults and MBPO's :attr:`~sb3_mbrl.MBPO.MODEL_DEFAULTS` (7 members, 5 elites, 4x200 SiLU,
        deterministic members). ``n_components`` must stay 1 (a mixture's component draw cannot be
        reparameterised); ``probabilistic=True`` makes each model step ``mean + std * eps``
    :param model_fit_kwargs: keyword arguments of each model fit, :func:`~sb3_mbrl.fit_dynamics_model`, merged over
        its defaults and MBPO's (at least 500 gradient steps per fit)
    :param model_train_freq: env steps between model fits
    :param rollouts_per_step: imagined rollouts per env step (branched after each fit) for the critic's imagined rows
    :param rollout_schedule: ``[epoch_min, epoch_max, k_min, k_max]`` of the critic's imagined rollouts (MBPO's); the
        actor's unroll has its own ``horizon``
    :param epoch_length: env steps per epoch (for the schedule and the model-pool size)
    :param model_retain_epochs: epochs of imagined data kept
    :param real_ratio: fraction of real transitions in each batch (critic rows and actor start states)
    :param rollout_batch_size: imagined rollouts computed together (bounds peak memory)
    :param termination_fn: ``f(obs, action, next_obs) -> bool tensor`` for imagined terminations (env-space
        actions), or its import path; default: the known function of the env's task, else a learned head. It masks the
        later terms of the actor's imagined return
    :param reward_fn: ``f(obs, action, next_obs) -> float tensor`` (differentiable in torch) to use instead of the
        learned reward, or its import path
    :param learn_termination: learn a termination classifier and use it (None: iff no termination function is
        known)
    :param imagined_n_steps: n-step returns inside the critic's imagined rollouts (1: one-step rows)
    :param horizon: H, the imagined steps the actor's return is differentiated through before the critic's
        ``gamma^H Q(s_H, a_H)`` (>= 1; longer paths make the gradient's variance and the model's compounding error
        grow, and cost one model and actor pass per step)
    :param max_grad_norm: clip the actor's gradient to this L2 norm before each step (> 0; ``math.inf``: no clipping)
    :param value_lambda: lambda in [0, 1] of the actor's objective as a lambda-weighted mean of the h-step estimates
        ``R_h`` (h imagined rewards, then the critic at ``s_h``) for h = 0..H: ``(1 - lambda) sum_{h<H} lambda^h R_h +
        lambda^H R_H`` (the weighting of TD(lambda) and of Dreamer's lambda-returns, over the horizon). 1: ``R_H`` only
        (SVG(H) / MAAC); 0: ``R_0``, SAC's actor loss. Below 1 the critic is read at every imagined step, so the
        actor also learns from paths that terminate inside the horizon (a known termination carries no gradient, and
        ``R_H`` of such a path is a constant)
    :param termination_gradient: differentiate the objective through the learned termination probability too (the
        weights ``c_t``): the actor then learns to steer away from terminations inside the horizon. Needs the learned
        head (``learn_termination=True``; a known termination function's 0/1 flag has no gradient)
    :param verbose: Verbosity level: 0 no output, 1 info messages (model fits), 2 debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    horizon: int
    max_grad_norm: float
    value_lambda: float
    termination_gradient: bool
    _svg_skipped_steps: int
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "EnsembleCriticPolicy": EnsembleCriticSACPolicy,
    }

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 2,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto_0.1",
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
        horizon: int = 3,
        max_grad_norm: float = 10.0,
        value_lambda: float = 1.0,
        termination_gradient: bool = False,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1:
            raise ValueError(f"SVG: horizon must be an integer >= 1 (imagined steps of the actor's return), got {horizon!r}")
        if isinstance(max_grad_norm, bool) or not isinstance(max_grad_norm, numbers.Real) or not max_grad_norm > 0:
            raise ValueError(f"SVG: max_grad_norm must be a number > 0 (math.inf: no clipping), got {max_grad_norm!r}")
        if isinstance(value_lambda, bool) or not isinstance(value_lambda, numbers.Real) or not 0.0 <= value_lambda <= 1.0:
            raise ValueError(f"SVG: value_lambda must be a number in [0, 1] (1: the H-step return only), got {value_lambda!r}")
        if use_sde:
            raise ValueError("SVG does not support use_sde=True: each imagined step draws fresh reparameterised noise")
        if env is not None:
            # our one-line errors before MBPO's (a goal env is an MBPO feature; SVG needs flat Box spaces)
            env = maybe_make_env(env, verbose)
            check_model_based_spaces(env.observation_space, env.action_space, "SVG", kind="continuous")
        self.horizon = int(horizon)
        self.max_grad_norm = float(max_grad_norm)
        self.value_lambda = float(value_lambda)
        self.termination_gradient = bool(termination_gradient)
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
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if int(self.model_kwargs.get("n_components", 1)) > 1:
            raise ValueError(
                "SVG backpropagates through the model's samples, and a mixture head draws a discrete component: "
                "remove n_components from model_kwargs (or set it to 1)"
            )
        self._svg_skipped_steps = 0
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        check_reparameterizable(self.dynamics_model, "SVG")
        if self.termination_gradient and not self.learn_termination:
            raise ValueError(
                "SVG: termination_gradient=True differentiates through the learned termination head, and this model "
                "uses a termination function: add learn_termination=True (or remove termination_gradient)"
            )

    def learn(
        self: SelfSVG,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SVG",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSVG:
        vec_normalize = self.get_vec_normalize_env()
        if vec_normalize is not None and (vec_normalize.norm_obs or vec_normalize.norm_reward):
            raise ValueError(
                "SVG unrolls the policy through the model on raw observations and rewards: VecNormalize with "
                "norm_obs or norm_reward is not supported (use norm_obs=False, norm_reward=False, or MBPO)"
            )
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ the actor's objective

    def value_gradient_objective(
        self, obs: th.Tensor, ent_coef: th.Tensor | float, horizon: int | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        The SVG(H) / MAAC objective of each start state, differentiable with respect to the actor's parameters (eq. 4
        of https://arxiv.org/abs/2005.08068, with SAC's entropy bonus at every step): the H-step estimate ``R_H``, or
        with ``value_lambda < 1`` the lambda-weighted mean of ``R_0 .. R_H`` over the same imagined path.

        :param obs: ``(batch, obs_dim)`` start states ``s_0`` (raw observations)
        :param ent_coef: the entropy coefficient ``alpha`` (no gradient)
        :param horizon: imagined steps ``H`` (None: ``self.horizon``; 0: SAC's ``Q(s_0, a_0) - alpha log pi``)
        :return: the objective per row ``(batch,)`` and the log-probability of the first action ``(batch,)``
        """
        horizon = self.horizon if horizon is None else horizon
        ret = th.zeros(obs.shape[0], device=obs.device)  # the imagined return so far, G_h
        alive = th.ones_like(ret)  # probability that the imagined path has not terminated yet
        objective = th.zeros_like(ret)
        discount = 1.0
        log_prob_0: th.Tensor | None = None
        state = obs
        lam = self.value_lambda if horizon > 0 else 0.0
        horizon = horizon if lam > 0.0 else 0  # lambda = 0: R_0 alone, no imagined step needed
        for h in range(horizon + 1):
            action, log_prob = self.actor.action_log_prob(state)
            log_prob_0 = log_prob if log_prob_0 is None else log_prob_0
            # the weight of R_h = G_h + gamma^h c_h (min Q(s_h, a_h) - alpha log pi): (1 - lambda) lambda^h, lambda^H last
            weight = lam**h if h == horizon else (1.0 - lam) * lam**h
            if weight > 0.0:
                q_values = th.cat(self.critic(state, action), dim=1)
                value = th.min(q_values, dim=1).values - ent_coef * log_prob
                objective = objective + weight * (ret + discount * alive * value)
            if h == horizon:
                break
            step = reparameterized_step(self.dynamics_model, state, action,
                                        termination_gradient=self.termination_gradient)
            ret = ret + discount * alive * (step.reward - ent_coef * log_prob)
            alive = alive * (1.0 - step.terminal)
            discount *= self.gamma
            state = step.next_obs
        assert log_prob_0 is not None
        return objective, log_prob_0

    def _actor_step(self, obs: th.Tensor, ent_coef: th.Tensor, horizon: int) -> tuple[float, float, th.Tensor]:
        """One clipped gradient step of the actor on ``-mean(J)``; returns the loss, the gradient's norm before
        clipping and the first actions' log-probability (detached, for the entropy coefficient)."""
        with frozen_parameters(self.dynamics_model, self.critic):  # no gradient into the model or the critics
            objective, log_prob = self.value_gradient_objective(obs, ent_coef, horizon)
            actor_loss = -objective.mean()
            self.actor.optimizer.zero_grad()
            if not th.isfinite(actor_loss):
                self._svg_skipped_steps += 1
                return float("nan"), float("nan"), log_prob.detach()
            actor_loss.backward()
        grad_norm = th.nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
        if th.isfinite(grad_norm):
            self.actor.optimizer.step()
        else:  # an exploding path (a model far outside its data): skip the step rather than corrupt the actor
            self._svg_skipped_steps += 1
            self.actor.optimizer.zero_grad()
        return actor_loss.item(), grad_norm.item(), log_prob.detach()

    # ------------------------------------------------------------------ SAC's critic and entropy machinery

    def _ent_coef(self) -> th.Tensor:
        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            return th.exp(self.log_ent_coef.detach())
        return self.ent_coef_tensor

    def _ent_coef_step(self, log_prob: th.Tensor) -> float | None:
        """SAC's temperature step (https://arxiv.org/abs/1812.05905, eq. 18) on the first actions' log-probability."""
        if self.ent_coef_optimizer is None or self.log_ent_coef is None:
            return None
        assert isinstance(self.target_entropy, float)
        # detached: the temperature's loss must not reach the actor (rail-berkeley/softlearning#60, as SAC)
        ent_coef_loss = -(self.log_ent_coef * (log_prob.reshape(-1, 1) + self.target_entropy).detach()).mean()
        self.ent_coef_optimizer.zero_grad()
        ent_coef_loss.backward()
        self.ent_coef_optimizer.step()
        return ent_coef_loss.item()

    def _critic_step(self, replay_data: ReplayBufferSamples, ent_coef: th.Tensor) -> float:
        """SAC's soft TD step of the critics on a real + imagined batch (discounts of n-step rows as SB3's)."""
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
            next_q = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
            next_q = th.min(next_q, dim=1, keepdim=True).values - ent_coef * next_log_prob.reshape(-1, 1)
            target_q = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q
        current_q = self.critic(replay_data.observations, replay_data.actions)
        critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
        assert isinstance(critic_loss, th.Tensor)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()
        return critic_loss.item()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        # SAC's actor loss (H = 0) until the model has been fitted once: an unfitted ensemble's gradients are noise
        horizon = self.horizon if self.model_based_state.n_fits > 0 else 0
        critic_losses, actor_losses, grad_norms, ent_coefs, ent_coef_losses = [], [], [], [], []
        for gradient_step in range(gradient_steps):
            # 1. a batch of real_ratio real and imagined rows: the critic's TD rows and the actor's start states
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            ent_coef = self._ent_coef()
            ent_coefs.append(ent_coef.item())
            # 2. the critics: SAC's soft TD step
            critic_losses.append(self._critic_step(replay_data, ent_coef))
            # 3. the actor: the H-step value gradient through the frozen ensemble and critics
            actor_loss, grad_norm, log_prob = self._actor_step(replay_data.observations, ent_coef, horizon)
            actor_losses.append(actor_loss)
            grad_norms.append(grad_norm)
            # 4. the temperature, then the target critics (SAC's)
            ent_coef_loss = self._ent_coef_step(log_prob)
            if ent_coef_loss is not None:
                ent_coef_losses.append(ent_coef_loss)
            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)  # see SB3 GH#996
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.nanmean(actor_losses) if not all(map(math.isnan, actor_losses))
                           else float("nan"))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/svg_horizon", horizon)
        self.logger.record("train/svg_grad_norm", np.nanmean(grad_norms) if not all(map(math.isnan, grad_norms))
                           else float("nan"))
        self.logger.record("train/svg_skipped_steps", self._svg_skipped_steps)
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
