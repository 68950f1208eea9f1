from __future__ import annotations

import io
import pathlib
import warnings
from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from torch.distributions import Categorical
from torch.nn import functional as F

from sb3_mbrl.common.latent import RSSMState, conv_halvings
from sb3_mbrl.common.save_util import ClearLoadErrorsMixin
from sb3_mbrl.common.sequence_replay import SequenceBatch, SequenceReplay, warn_if_replay_exceeds_memory
from sb3_mbrl.common.utils import check_finite_transition, check_model_based_spaces, dump_rollout_logs
from sb3_mbrl.dreamer.policies import DreamerPolicy, DreamerState

SelfDreamer = TypeVar("SelfDreamer", bound="Dreamer")

# random stream of the replay sampling, derived from the seed
_SAMPLE_STREAM = 3
ACTOR_GRADIENTS = ("auto", "reinforce", "dynamics")


class Dreamer(ClearLoadErrorsMixin, BaseAlgorithm):
    """
    Dreamer (DreamerV3): a recurrent latent world model learned from replayed sequences, and an actor-critic trained
    on trajectories imagined in its latent space. From state vectors (flat Box observations) or from images (uint8
    frames, e.g. 64 x 64, through DreamerV3's CNN encoder and decoder), for Box and Discrete actions.

    Paper: https://arxiv.org/abs/2301.04104 (Hafner et al., *Mastering Diverse Domains through World Models*, 2023).
    Original implementation: https://github.com/danijar/dreamerv3

    The schedule, every env step:

    1. act: filter the observation into the latent state (the RSSM's posterior) and sample the actor's action (a
       uniformly random action before ``learning_starts``); store the step in the sequence replay;
    2. after ``learning_starts`` steps, every ``train_freq`` env steps, ``gradient_steps`` updates, each on
       ``batch_size`` replayed sequences of ``sequence_length`` steps (so ``batch_size * sequence_length *
       gradient_steps / train_freq`` replayed steps per env step, DreamerV3's *train ratio*):

       a. world model: symlog reconstruction of the observations (the pixels in [-0.5, 0.5] for images), two-hot
          reward and binary continuation losses,
          plus ``kl_dyn_scale`` times the dynamics KL and ``kl_rep_scale`` times the representation KL, each clipped
          below at ``free_nats`` (eq. 5 of the paper);
       b. imagination: from every posterior state of the batch, ``imagination_horizon`` steps of the prior with the
          actor's actions, the rewards and continuations predicted;
       c. critic: two-hot cross-entropy towards the lambda-returns (``gae_lambda``), plus ``slow_critic_reg`` times
          the cross-entropy towards the slow critic's prediction (the slow critic is an EMA of the critic at rate
          ``slow_critic_tau``);
       d. actor: the returns normalised by ``max(1, S)``, ``S`` the EMA (decay ``return_norm_decay``) of the range
          between their 5th and 95th percentiles, with the gradient of the advantages by REINFORCE (Discrete
          actions) or through the model's dynamics (Box actions; ``actor_gradient``), plus ``ent_coef`` times the
          actor's entropy.

    Not implemented (yet): the replay of latent states and the adaptive gradient clipping of the paper (plain norm
    clipping here).

    :param policy: the policy, ``"DreamerPolicy"`` (or ``"MlpPolicy"``, or the class)
    :param env: the environment to learn from (if registered in Gym, can be str): flat Box or uint8 image
        observations, bounded Box or Discrete actions
    :param learning_rate: Adam's learning rate of the world model (a constant or a schedule of the remaining progress)
    :param buffer_size: capacity of the sequence replay, in steps over all envs (the oldest overwritten; image frames
        take one byte per pixel: 1,000,000 steps of 64 x 64 x 3 frames are 12.3 GB)
    :param learning_starts: env steps with uniformly random actions before the first update
    :param batch_size: sequences per update
    :param sequence_length: steps per replayed sequence (the paper's 64)
    :param train_freq: env steps between two training rounds
    :param gradient_steps: updates per training round
    :param imagination_horizon: steps of each imagined trajectory (the paper's 15)
    :param gamma: discount factor (the paper's 0.997, a horizon of 333 steps)
    :param gae_lambda: lambda of the lambda-returns (the paper's 0.95)
    :param ent_coef: weight of the actor's entropy bonus (the paper's 3e-4, on normalised returns)
    :param kl_dyn_scale: weight of the dynamics KL ``KL(sg(q) || p)`` (the paper's 0.5)
    :param kl_rep_scale: weight of the representation KL ``KL(q || sg(p))`` (the paper's 0.1)
    :param free_nats: free bits: the KL losses are clipped below at this many nats (the paper's 1)
    :param cont_pos_weight: weight of the terminal records in the continuation head's binary cross-entropy (1: the
        paper's plain loss). Terminations are rare once the policy is good (CartPole: 1 record in 200-500), and with
        weight 1 the head can predict "continue" at the terminal states themselves; above 1 it trades missed
        terminations for false ones
    :param slow_critic_tau: EMA rate of the slow critic, per update (the paper's 0.02)
    :param slow_critic_reg: weight of the regulariser of the critic towards the slow critic (the paper's 1)
    :param return_norm_decay: EMA decay of the returns' percentile range (the paper's 0.99)
    :param actor_gradient: ``"reinforce"`` (score-function gradient of the normalised advantages), ``"dynamics"``
        (backpropagation of the normalised returns through the imagined dynamics; Box actions only) or ``"auto"``
        (dynamics for Box actions, REINFORCE for Discrete, as the first version of the paper)
    :param max_grad_norm: clip the gradient norm of each of the three optimisers to this value (None: no clipping)
    :param stats_window_size: window size for the rollout logging (episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments of the policy (:class:`DreamerPolicy`: ``net_arch``, ``deter_dim``,
        ``n_latents``, ``n_classes``, ``rssm_hidden_dim``, ``embed_dim``, ``unimix``, ``n_bins``, ``actor_lr``,
        ``critic_lr``, ``adam_eps``)
    :param verbose: verbosity level: 0 no output, 1 info messages, 2 debug
    :param seed: seed for the pseudo random generators (networks, sampling, replay): a seeded run is reproducible on
        CPU
    :param device: device (cpu, cuda, ...) of the networks
    :param _init_setup_model: whether or not to build the networks at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"DreamerPolicy": DreamerPolicy, "MlpPolicy": DreamerPolicy}
    policy: DreamerPolicy
    policy_class: type[DreamerPolicy]
    replay_buffer: SequenceReplay

    def __init__(
        self,
        policy: str | type[DreamerPolicy] = "DreamerPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 16,
        sequence_length: int = 32,
        train_freq: int = 5,
        gradient_steps: int = 1,
        imagination_horizon: int = 15,
        gamma: float = 0.997,
        gae_lambda: float = 0.95,
        ent_coef: float = 3e-4,
        kl_dyn_scale: float = 0.5,
        kl_rep_scale: float = 0.1,
        free_nats: float = 1.0,
        cont_pos_weight: float = 1.0,
        slow_critic_tau: float = 0.02,
        slow_critic_reg: float = 1.0,
        return_norm_decay: float = 0.99,
        actor_gradient: str = "auto",
        max_grad_norm: float | None = 100.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        if env is not None:
            env = maybe_make_env(env, verbose)
            check_dreamer_spaces(env.observation_space, env.action_space)
        for name, value in (
            ("batch_size", batch_size),
            ("sequence_length", sequence_length),
            ("train_freq", train_freq),
            ("imagination_horizon", imagination_horizon),
        ):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if actor_gradient not in ACTOR_GRADIENTS:
            raise ValueError(f"actor_gradient must be one of {ACTOR_GRADIENTS}, got {actor_gradient!r}")
        if not cont_pos_weight > 0.0:
            raise ValueError(f"cont_pos_weight must be > 0, got {cont_pos_weight}")
        if not 0.0 <= gae_lambda <= 1.0 or not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got {gamma}, {gae_lambda}")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(spaces.Box, spaces.Discrete),
        )
        if actor_gradient == "dynamics" and isinstance(self.action_space, spaces.Discrete):
            raise ValueError(
                "actor_gradient='dynamics' backpropagates through continuous actions; for Discrete actions use "
                "actor_gradient='reinforce' (or 'auto')"
            )
        self.buffer_size = buffer_size
        self.learning_starts = learning_starts
        self.batch_size = batch_size
        self.sequence_length = sequence_length
        self.train_freq = train_freq
        self.gradient_steps = gradient_steps
        self.imagination_horizon = imagination_horizon
        self.gamma = gamma
        self.gae_lambda = gae_lambda
        self.ent_coef = ent_coef
        self.kl_dyn_scale = kl_dyn_scale
        self.kl_rep_scale = kl_rep_scale
        self.free_nats = free_nats
        self.cont_pos_weight = float(cont_pos_weight)
        self.slow_critic_tau = slow_critic_tau
        self.slow_critic_reg = slow_critic_reg
        self.return_norm_decay = return_norm_decay
        self.actor_gradient = actor_gradient
        self.max_grad_norm = max_grad_norm
        self._steps_since_train = 0
        self._last_dump_episode = 0
        self._latent_state: DreamerState | None = None
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup

    def _setup_model(self) -> None:
        if getattr(self, "observation_space", None) is None:
            raise ValueError("Dreamer needs an env to build its networks: pass env=..., or use Dreamer.load(path, env=...)")
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self.replay_buffer = self._new_replay(self.n_envs)
        # statistics of every stored observation, for the policy's normalize_observations (load() keeps the saved ones)
        saved = getattr(self, "obs_rms", None)
        if not (isinstance(saved, RunningMeanStd) and saved.mean.shape == (self.policy.obs_dim,)):
            self.obs_rms = RunningMeanStd(shape=(self.policy.obs_dim,))
        seed = self.seed if self.seed is not None else int(cast(int, np.random.SeedSequence().entropy) % 2**62)
        self._sample_rng = np.random.default_rng([seed, _SAMPLE_STREAM])
        self._latent_state = None

    def _new_replay(self, n_envs: int) -> SequenceReplay:
        """An empty sequence replay of ``buffer_size`` steps (image frames stored as uint8, one byte per pixel)."""
        obs_dtype = np.uint8 if self.policy.is_image else np.float32
        replay = SequenceReplay(self.buffer_size, self.policy.obs_dim, self.policy.action_dim, n_envs, obs_dtype)
        warn_if_replay_exceeds_memory(replay)
        return replay

    def set_random_seed(self, seed: int | None = None) -> None:
        super().set_random_seed(seed)
        if seed is not None:
            self._sample_rng = np.random.default_rng([seed, _SAMPLE_STREAM])

    @property
    def uses_dynamics_gradient(self) -> bool:
        """Whether the actor's gradient goes through the imagined dynamics (else REINFORCE)."""
        if self.actor_gradient == "auto":
            return not isinstance(self.action_space, spaces.Discrete)
        return self.actor_gradient == "dynamics"

    # ------------------------------------------------------------------ training loop

    def learn(
        self: SelfDreamer,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "Dreamer",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDreamer:
        """
        Collect ``total_timesteps`` env steps with the actor, training the world model and the actor-critic on
        schedule.

        :param total_timesteps: number of env steps to collect (over all envs)
        :param callback: callback(s) called at every env step; returning False stops training
        :param log_interval: dump the logs every ``log_interval`` episodes
        :param tb_log_name: the name of the run for TensorBoard logging
        :param reset_num_timesteps: whether or not to reset the current timestep number (used in logging)
        :param progress_bar: display a progress bar using tqdm and rich
        :return: the trained model
        """
        last_obs = self._last_obs
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert self.env is not None
        n_envs = self.env.num_envs
        if self.replay_buffer.n_envs != n_envs:
            warnings.warn(
                f"Dreamer: the env has {n_envs} envs, the replay {self.replay_buffer.n_envs}: a new, empty replay is used",
                stacklevel=2,
            )
            self.replay_buffer = self._new_replay(n_envs)
        if self._last_obs is not last_obs or self._latent_state is None or len(self._latent_state[0]) != n_envs:
            # the env was reset (or the agent loaded): each env starts an episode at self._last_obs
            self._latent_state = self.policy.initial_state(n_envs)
            self._last_episode_starts = np.ones(n_envs, dtype=bool)
            for i, row in enumerate(cast(np.ndarray, self._last_obs)):
                self.replay_buffer.add(i, row, np.zeros(self.policy.action_dim), 0.0, True, False)
            if not self.policy.is_image:
                self.obs_rms.update(np.asarray(self._last_obs, dtype=np.float64).reshape(n_envs, -1))
        callback.on_training_start(locals(), globals())
        callback.on_rollout_start()
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            # 1. act: the posterior of the observation, then the actor (random actions before learning_starts)
            obs = cast(np.ndarray, self._last_obs)
            model_actions, env_actions = self._act(obs)
            new_obs, rewards, dones, infos = self.env.step(env_actions)
            self.num_timesteps += n_envs
            self._steps_since_train += n_envs
            check_finite_transition("Dreamer", self.num_timesteps, observation=new_obs, reward=rewards)
            # store the step first (a run stopped by a callback continues from a consistent replay), then call back
            self._store(cast(np.ndarray, new_obs), model_actions, rewards, dones, infos)
            self._update_info_buffer(infos, dones)
            self._episode_num += int(np.sum(dones))
            self._last_obs = cast(np.ndarray, new_obs)
            self._last_episode_starts = dones
            callback.update_locals(locals())
            if not callback.on_step():
                break
            # 2. train the world model, then the actor and the critic in imagination
            if (
                self.num_timesteps >= self.learning_starts
                and self._steps_since_train >= self.train_freq
                and self.replay_buffer.can_sample(self.sequence_length)
            ):
                self._steps_since_train = 0
                callback.on_rollout_end()
                self.train(self.gradient_steps, self.batch_size)
                callback.on_rollout_start()
            if log_interval is not None and self._episode_num - self._last_dump_episode >= log_interval:
                self._last_dump_episode = self._episode_num
                self.dump_logs()
        callback.on_rollout_end()
        callback.on_training_end()
        return self

    def _act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model actions (one-hot or in [-1, 1]) and the env actions for the observations, updating the state."""
        assert self._latent_state is not None
        self.policy.set_training_mode(False)
        with th.no_grad():
            obs_tensor = th.as_tensor(obs, device=self.device).reshape(len(obs), -1)
            env_actions_t, state = self.policy.step(
                obs_tensor, self._latent_state, cast(np.ndarray, self._last_episode_starts)
            )
        env_actions = env_actions_t.cpu().numpy()
        if self.num_timesteps < self.learning_starts:
            env_actions = np.stack([self.action_space.sample() for _ in range(len(obs))])
            state = (state[0], state[1], self._model_actions(env_actions))
        self._latent_state = state
        return state[2], env_actions

    def _model_actions(self, env_actions: np.ndarray) -> np.ndarray:
        """Env actions as the RSSM reads them: one-hot, or rescaled from the bounds to [-1, 1]."""
        if isinstance(self.action_space, spaces.Discrete):
            return np.eye(self.policy.action_dim, dtype=np.float32)[env_actions.astype(np.int64).reshape(-1)]
        assert isinstance(self.action_space, spaces.Box)
        low, high = self.action_space.low.reshape(-1), self.action_space.high.reshape(-1)
        flat = env_actions.reshape(len(env_actions), -1)
        return (2.0 * (flat - low) / (high - low) - 1.0).clip(-1.0, 1.0).astype(np.float32)

    def _store(
        self, new_obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, dones: np.ndarray, infos: list[dict]
    ) -> None:
        stored = []
        for i in range(len(new_obs)):
            terminated = bool(dones[i]) and not infos[i].get("TimeLimit.truncated", False)
            obs = infos[i]["terminal_observation"] if dones[i] else new_obs[i]
            self.replay_buffer.add(i, obs, actions[i], float(rewards[i]), False, terminated)
            stored.append(obs)
            if dones[i]:  # the VecEnv reset the env: new_obs[i] starts the next episode
                self.replay_buffer.add(i, new_obs[i], np.zeros(self.policy.action_dim), 0.0, True, False)
                stored.append(new_obs[i])
        if not self.policy.is_image:  # the statistics of exactly the stored observations
            self.obs_rms.update(np.asarray(stored, dtype=np.float64).reshape(len(stored), -1))

    # ------------------------------------------------------------------ losses

    def world_model_loss(self, batch: SequenceBatch) -> tuple[th.Tensor, dict[str, th.Tensor], RSSMState, th.Tensor]:
        """
        DreamerV3's world-model loss (eq. 4-5) on a batch of sequences.

        :param batch: sequences from the replay (:meth:`SequenceReplay.sample`)
        :return: the loss (mean over batch and time), its parts (detached), the posterior states ``(T * B, ...)``
            (detached), the starts of imagination, and their continuation flags ``1 - is_terminal`` ``(T * B,)``
        """
        policy = self.policy

        def tensor(array: np.ndarray) -> th.Tensor:  # batch-major to time-major
            return th.as_tensor(array, device=self.device).transpose(0, 1)

        obs, actions, rewards = tensor(batch.observations), tensor(batch.actions), tensor(batch.rewards)
        is_first, is_terminal = tensor(batch.is_first).float(), tensor(batch.is_terminal).float()
        out = policy.rssm.observe(policy.embed(obs), actions, is_first)
        features = th.cat([out.deter, out.stoch], dim=-1)
        decoder_loss = ((policy.decode(features) - policy.observation_target(obs)) ** 2).sum(-1)
        reward_loss = policy.two_hot.loss(policy.reward_head(features), rewards)
        cont_loss = F.binary_cross_entropy_with_logits(
            policy.cont_head(features).squeeze(-1), 1.0 - is_terminal, reduction="none"
        )
        if self.cont_pos_weight != 1.0:  # the terminal records (continuation target 0) weigh cont_pos_weight
            cont_loss = cont_loss * (1.0 + (self.cont_pos_weight - 1.0) * is_terminal)
        dyn_loss, rep_loss, kl = policy.rssm.kl_losses(out.post_logits, out.prior_logits, self.free_nats)
        loss = (decoder_loss + reward_loss + cont_loss + self.kl_dyn_scale * dyn_loss + self.kl_rep_scale * rep_loss).mean()
        parts = dict(
            decoder_loss=decoder_loss.mean(),
            reward_loss=reward_loss.mean(),
            cont_loss=cont_loss.mean(),
            dyn_loss=dyn_loss.mean(),
            rep_loss=rep_loss.mean(),
            kl=kl.mean(),
        )
        starts = RSSMState(
            out.deter.detach().reshape(-1, out.deter.shape[-1]), out.stoch.detach().reshape(-1, out.stoch.shape[-1])
        )
        return loss, {k: v.detach() for k, v in parts.items()}, starts, (1.0 - is_terminal).reshape(-1)

    def imagine(self, starts: RSSMState, horizon: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Roll the prior ``horizon`` steps from ``starts`` with the actor's actions (sampled with gradients when the
        actor learns through the dynamics).

        :return: the model states ``(H + 1, N, feature_dim)``, the model actions ``(H, N, action_dim)`` (or the
            action indices ``(H, N)`` for Discrete actions)
            and the actor's entropies ``(H, N)``
        """
        policy = self.policy
        state = starts
        features, actions, entropies = [policy.rssm.features(state)], [], []
        for _ in range(horizon):
            dist = policy.actor_dist(features[-1])
            if isinstance(dist, Categorical):
                index = dist.sample()
                action, model_action = index, F.one_hot(index, policy.action_dim).float()
            else:
                action = dist.rsample() if self.uses_dynamics_gradient else dist.sample()
                model_action = action.clamp(-1.0, 1.0)
            state, _ = policy.rssm.img_step(state, model_action)
            features.append(policy.rssm.features(state))
            actions.append(action)
            entropies.append(dist.entropy() if isinstance(dist, Categorical) else dist.entropy().sum(-1))
        return th.stack(features), th.stack(actions), th.stack(entropies)

    def lambda_returns(self, rewards: th.Tensor, discounts: th.Tensor, values: th.Tensor) -> th.Tensor:
        """
        ``R_t = r_t + d_t ((1 - lambda) v_{t+1} + lambda R_{t+1})``, ``R_H = v_H`` (eq. 7 of the paper).

        :param rewards: ``(H, N)``, ``r_t`` the reward predicted at the state reached by action ``a_t``
        :param discounts: ``(H, N)``, ``gamma`` times the continuation probability of that state
        :param values: ``(H + 1, N)``
        :return: ``(H, N)``
        """
        returns = [values[-1]]
        for t in reversed(range(len(rewards))):
            returns.append(
                rewards[t] + discounts[t] * ((1.0 - self.gae_lambda) * values[t + 1] + self.gae_lambda * returns[-1])
            )
        return th.stack(returns[1:][::-1])

    def train(self, gradient_steps: int, batch_size: int = 16) -> None:
        """
        ``gradient_steps`` updates of the world model, then of the actor and the critic on imagined trajectories
        from the batch's posterior states.

        :param gradient_steps: number of updates
        :param batch_size: sequences per update
        """
        policy = self.policy
        policy.set_training_mode(True)
        self._update_learning_rate(policy.model_optimizer)
        rms = getattr(self, "obs_rms", None)  # None: an agent saved before the statistics existed keeps its own
        if rms is not None and rms.count > 1:
            policy.set_observation_stats(rms.mean, np.maximum(np.sqrt(rms.var), 1e-3))
        totals: dict[str, list[float]] = {}
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size, self.sequence_length, self._sample_rng)
            # a. world model
            model_loss, parts, starts, start_cont = self.world_model_loss(batch)
            self._optimize(policy.model_optimizer, model_loss, policy.world_model_parameters())
            # b. imagination from every posterior state; gradients only for the dynamics-gradient actor
            with th.set_grad_enabled(self.uses_dynamics_gradient):
                features, actions, _ = self.imagine(starts, self.imagination_horizon)
                rewards = policy.two_hot.mean(policy.reward_head(features[1:]))
                discounts = self.gamma * th.sigmoid(policy.cont_head(features[1:]).squeeze(-1))
                values = policy.two_hot.mean(policy.critic(features))
                returns = self.lambda_returns(rewards, discounts, values)
            with th.no_grad():
                # the losses of step t are weighted by the probability that the trajectory is still alive at t
                weights = th.cumprod(th.cat([start_cont.unsqueeze(0), discounts[:-1]]), dim=0)
                self._update_return_scale(returns.detach())
                scale = th.clamp(policy.return_high - policy.return_low, min=1.0)
            # d. actor
            dist = policy.actor_dist(features[:-1].detach())
            entropy = dist.entropy() if isinstance(dist, Categorical) else dist.entropy().sum(-1)
            if self.uses_dynamics_gradient:
                objective = returns / scale
            else:
                advantage = ((returns - values[:-1]) / scale).detach()
                log_prob = dist.log_prob(actions) if isinstance(dist, Categorical) else dist.log_prob(actions).sum(-1)
                objective = advantage * log_prob
            actor_loss = -(weights * (objective + self.ent_coef * entropy)).mean()
            self._optimize(policy.actor_optimizer, actor_loss, list(policy.actor.parameters()))
            # c. critic, towards the lambda-returns and the slow critic
            critic_features = features[:-1].detach()
            critic_logits = policy.critic(critic_features)
            with th.no_grad():
                slow_values = policy.two_hot.mean(policy.slow_critic(critic_features))
            critic_loss = (
                weights
                * (
                    policy.two_hot.loss(critic_logits, returns.detach())
                    + self.slow_critic_reg * policy.two_hot.loss(critic_logits, slow_values)
                )
            ).mean()
            self._optimize(policy.critic_optimizer, critic_loss, list(policy.critic.parameters()))
            polyak_update(policy.critic.parameters(), policy.slow_critic.parameters(), self.slow_critic_tau)
            for key, value in {
                **parts,
                "model_loss": model_loss.detach(),
                "actor_loss": actor_loss.detach(),
                "critic_loss": critic_loss.detach(),
                "actor_entropy": entropy.detach().mean(),
                "imagined_return": returns.detach().mean(),
                "imagined_reward": rewards.detach().mean(),
                "return_scale": scale,
            }.items():
                totals.setdefault(key, []).append(float(value))
        policy.set_training_mode(False)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values_ in totals.items():
            self.logger.record(f"train/{key}", float(np.mean(values_)))

    def _optimize(self, optimizer: th.optim.Optimizer, loss: th.Tensor, params: list[th.nn.Parameter]) -> None:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
        optimizer.step()

    def _update_return_scale(self, returns: th.Tensor) -> None:
        """EMA of the 5th and 95th percentiles of the imagined returns (DreamerV3's return normalisation, eq. 8)."""
        low, high = th.quantile(returns.reshape(-1), th.tensor([0.05, 0.95], device=returns.device))
        decay = self.return_norm_decay
        self.policy.return_low.mul_(decay).add_((1.0 - decay) * low)
        self.policy.return_high.mul_(decay).add_((1.0 - decay) * high)

    def dump_logs(self) -> None:
        """Write the logs (rollout statistics, losses, time)."""
        dump_rollout_logs(self)

    # ------------------------------------------------------------------ saving

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the sequence replay as a pickle file.

        :param path: where to save it (folders are created as needed)
        """
        save_to_pkl(path, self.replay_buffer, self.verbose)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Load a sequence replay saved by :meth:`save_replay_buffer`.

        :param path: the pickle file
        """
        buffer = load_from_pkl(path, self.verbose)
        if not isinstance(buffer, SequenceReplay):
            raise ValueError(f"{path} does not hold a Dreamer sequence replay (got {type(buffer).__name__})")
        self.replay_buffer = buffer

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sample_rng", "_latent_state"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.model_optimizer", "policy.actor_optimizer", "policy.critic_optimizer"], []


def check_dreamer_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise one clear ``ValueError`` naming the fix unless the observations are a flat Box or uint8 images (``(H, W,
    C)`` or ``(C, H, W)``, sides the CNN can halve down to 4 x 4, e.g. 64 x 64) and the actions a bounded Box or
    Discrete."""
    if isinstance(observation_space, spaces.Box) and is_image_space(observation_space, check_channels=False):
        shape = observation_space.shape
        height, width = (shape[1], shape[2]) if is_image_space_channels_first(observation_space) else (shape[0], shape[1])
        conv_halvings(int(height), int(width))
    elif isinstance(observation_space, spaces.Box) and (
        observation_space.dtype == np.uint8 or len(observation_space.shape) == 3
    ):
        raise ValueError(
            f"Dreamer reads flat state vectors or uint8 images of shape (H, W, C) or (C, H, W), got {observation_space}: "
            "for frames use sb3_mbrl.common.envs.PixelObservation (64 x 64 uint8), for other arrays a wrapper that "
            "flattens them to a float vector (gymnasium.wrappers.FlattenObservation)."
        )
    else:
        check_model_based_spaces(observation_space, None, "Dreamer")
    check_model_based_spaces(
        None, action_space, "Dreamer", kind="continuous" if isinstance(action_space, spaces.Box) else "model"
    )
