from __future__ import annotations

import io
import pathlib
import warnings
from typing import Any, ClassVar, TypeVar, cast

import cma
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv

from sb3_mbrl.common.save_util import ClearLoadErrorsMixin
from sb3_mbrl.common.sequence_replay import SequenceReplay
from sb3_mbrl.common.utils import check_finite_transition, check_model_based_spaces, dump_rollout_logs
from sb3_mbrl.world_models.dream_env import DreamEnv, dream_returns
from sb3_mbrl.world_models.models import ACTIVITY_THRESHOLD, IMAGE_SIZE
from sb3_mbrl.world_models.policies import WorldModelsPolicy, WorldModelsState

SelfWorldModels = TypeVar("SelfWorldModels", bound="WorldModels")

# random stream of the replay sampling and the dream, derived from the seed
_SAMPLE_STREAM = 5
CONTROLLER_ENVS = ("dream", "real")


class WorldModels(ClearLoadErrorsMixin, BaseAlgorithm):
    """
    World Models: a VAE (V) compresses each observation into a latent ``z``, an MDN-RNN (M) learns to predict the
    next latent (with the reward and the termination), and a small controller (C) on ``[z, h]`` is optimised by
    CMA-ES, in the real env or entirely inside the MDN-RNN's dream. From 64 x 64 images (the paper's convolutional
    VAE) or state vectors (MLP VAE), for bounded Box and Discrete actions, one env.

    Paper: https://arxiv.org/abs/1803.10122 (Ha & Schmidhuber, *World Models*, 2018).
    Original implementation: https://github.com/hardmaru/WorldModelsExperiments

    The schedule, per iteration, until ``total_timesteps`` real env steps:

    1. collect: real episodes with uniformly random actions until ``learning_starts`` env steps, then
       ``n_collect_episodes`` episodes with the current controller (the paper's iterative procedure, section 5);
       every real step is stored in the replay (the frames in their own dtype);
    2. V: ``gradient_steps`` VAE updates on ``batch_size`` stored frames (reconstruction plus the KL clipped below
       at ``kl_tolerance * z_dim``);
    3. M: the stored episodes encoded by V (the posterior's mean and log-std), then ``rnn_gradient_steps`` MDN-RNN
       updates on ``rnn_batch_size`` sequences of ``sequence_length`` steps, each ``z`` drawn from its posterior
       (mixture NLL of ``z_{t+1}`` + ``reward_coef`` times the reward's squared error + ``done_coef`` times the
       termination's cross-entropy);
    4. C: ``n_generations`` generations of CMA-ES (the ``cma`` package), ``population_size`` candidates each scored
       by its mean return over ``n_rollouts`` episodes: real episodes (``controller_env="real"``, stored and counted
       in ``num_timesteps``), or dream episodes of at most ``dream_horizon`` steps at temperature ``temperature``
       from encoded real start frames (``controller_env="dream"``, batched, no real step). The controller becomes
       the CMA-ES mean after each generation. The search continues across iterations (and ``save``/``load``).

    :param policy: the policy, ``"WorldModelsPolicy"`` (or ``"MlpPolicy"``, ``"CnnPolicy"``, or the class)
    :param env: the environment to learn from (if registered in Gym, can be str): flat Box observations or 64 x 64
        images (uint8, 1 or 3 channels), bounded Box or Discrete actions; one env
    :param learning_rate: Adam's learning rate of the VAE and the MDN-RNN (a constant or a schedule of the remaining
        progress)
    :param buffer_size: capacity of the replay of real steps (the oldest overwritten)
    :param learning_starts: real env steps with uniformly random actions before the first fit (the paper's random
        rollouts)
    :param n_collect_episodes: real episodes collected with the current controller at the start of every later
        iteration
    :param batch_size: frames per VAE update
    :param gradient_steps: VAE updates per iteration
    :param kl_tolerance: free nats of the VAE's KL per latent dimension (the paper's code: 0.5)
    :param rnn_batch_size: sequences per MDN-RNN update
    :param sequence_length: steps per MDN-RNN training sequence
    :param rnn_gradient_steps: MDN-RNN updates per iteration
    :param reward_coef: weight of the MDN-RNN's reward loss
    :param done_coef: weight of the MDN-RNN's termination loss
    :param controller_env: where CMA-ES scores the candidates: ``"dream"`` (the MDN-RNN) or ``"real"`` (the env)
    :param n_generations: CMA-ES generations per iteration
    :param population_size: CMA-ES candidates per generation (the paper's 64)
    :param n_rollouts: episodes per candidate, its fitness their mean return (the paper's 16)
    :param sigma0: CMA-ES's initial step size (the paper's 0.1)
    :param temperature: the dream's sampling temperature ``tau`` (the paper's 1.15 for Doom; 0: the mixture's mode)
    :param dream_horizon: time limit of a dream episode
    :param done_threshold: None: a dream episode terminates with the predicted termination probability (CMA-ES
        scores the expectation over these terminations); a float: where the predicted probability exceeds it
    :param stats_window_size: window size for the rollout logging (episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments of the policy (:class:`WorldModelsPolicy`: ``z_dim``, ``hidden_dim``,
        ``n_mixtures``, ``net_arch``, ``cnn_channels``, ``controller_net_arch``)
    :param verbose: verbosity level: 0 no output, 1 info messages, 2 debug
    :param seed: seed for the pseudo random generators (networks, sampling, CMA-ES, dream): a seeded run is
        reproducible on CPU
    :param device: device (cpu, cuda, ...) of the networks
    :param _init_setup_model: whether or not to build the networks at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "WorldModelsPolicy": WorldModelsPolicy,
        "MlpPolicy": WorldModelsPolicy,
        "CnnPolicy": WorldModelsPolicy,
    }
    policy: WorldModelsPolicy
    policy_class: type[WorldModelsPolicy]
    replay_buffer: SequenceReplay

    def __init__(
        self,
        policy: str | type[WorldModelsPolicy] = "WorldModelsPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 1000,
        n_collect_episodes: int = 2,
        batch_size: int = 64,
        gradient_steps: int = 200,
        kl_tolerance: float = 0.5,
        rnn_batch_size: int = 16,
        sequence_length: int = 32,
        rnn_gradient_steps: int = 200,
        reward_coef: float = 1.0,
        done_coef: float = 1.0,
        controller_env: str = "dream",
        n_generations: int = 5,
        population_size: int = 16,
        n_rollouts: int = 4,
        sigma0: float = 0.1,
        temperature: float = 1.0,
        dream_horizon: int = 1000,
        done_threshold: float | None = None,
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
            if isinstance(env, VecEnv) and env.num_envs > 1:
                raise ValueError(
                    f"WorldModels runs one env (n_envs=1): its episodes are scored one controller at a time; got "
                    f"n_envs={env.num_envs}"
                )
            check_world_models_spaces(env.observation_space, env.action_space)
        for name, value in (
            ("batch_size", batch_size),
            ("gradient_steps", gradient_steps),
            ("rnn_batch_size", rnn_batch_size),
            ("rnn_gradient_steps", rnn_gradient_steps),
            ("n_generations", n_generations),
            ("n_rollouts", n_rollouts),
            ("dream_horizon", dream_horizon),
        ):
            if isinstance(value, bool) or int(value) != value or value < 0 or (value == 0 and "steps" not in name):
                raise ValueError(f"{name} must be an integer >= {0 if 'steps' in name else 1}, got {value!r}")
        if isinstance(sequence_length, bool) or int(sequence_length) != sequence_length or sequence_length < 2:
            raise ValueError(f"sequence_length must be an integer >= 2 (a step and its successor), got {sequence_length!r}")
        if isinstance(population_size, bool) or int(population_size) != population_size or population_size < 2:
            raise ValueError(f"population_size must be an integer >= 2 (CMA-ES ranks its candidates), got {population_size!r}")
        if controller_env not in CONTROLLER_ENVS:
            raise ValueError(f"controller_env must be one of {CONTROLLER_ENVS}, got {controller_env!r}")
        if controller_env == "dream" and n_collect_episodes < 1:
            raise ValueError(
                "controller_env='dream' takes real steps only to collect episodes: n_collect_episodes must be >= 1, "
                f"got {n_collect_episodes!r}"
            )
        if temperature < 0 or sigma0 <= 0:
            raise ValueError(f"temperature must be >= 0 and sigma0 > 0, got {temperature}, {sigma0}")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=False,
            seed=seed,
            supported_action_spaces=(spaces.Box, spaces.Discrete),
        )
        self.buffer_size = buffer_size
        self.learning_starts = learning_starts
        self.n_collect_episodes = n_collect_episodes
        self.batch_size = batch_size
        self.gradient_steps = gradient_steps
        self.kl_tolerance = kl_tolerance
        self.rnn_batch_size = rnn_batch_size
        self.sequence_length = sequence_length
        self.rnn_gradient_steps = rnn_gradient_steps
        self.reward_coef = reward_coef
        self.done_coef = done_coef
        self.controller_env = controller_env
        self.n_generations = n_generations
        self.population_size = population_size
        self.n_rollouts = n_rollouts
        self.sigma0 = sigma0
        self.temperature = temperature
        self.dream_horizon = dream_horizon
        self.done_threshold = done_threshold
        #: one row per CMA-ES generation: ``{"generation", "num_timesteps", "mean", "max", "min", "sigma"}``
        self.fitness_history: list[dict[str, float]] = []
        self._es: cma.CMAEvolutionStrategy | None = None
        self._start_latents: np.ndarray | None = None
        self._n_iterations = 0
        self._callback_stopped = False
        self._rnn_state: WorldModelsState | None = None
        self._warned_inactive = False  # the collapsed-V warning, once per run
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup

    def _setup_model(self) -> None:
        if getattr(self, "observation_space", None) is None:
            raise ValueError(
                "WorldModels needs an env to build its networks: pass env=..., or use WorldModels.load(path, env=...)"
            )
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self.replay_buffer = self._new_replay()
        seed = self.seed if self.seed is not None else int(cast(int, np.random.SeedSequence().entropy) % 2**62)
        self._sample_rng = np.random.default_rng([seed, _SAMPLE_STREAM])
        self._rnn_state = None

    def _new_replay(self) -> SequenceReplay:
        dtype = np.uint8 if self.policy.vae.is_image else np.float32
        return SequenceReplay(self.buffer_size, self.policy.obs_dim, self.policy.action_dim, 1, obs_dtype=dtype)

    def set_random_seed(self, seed: int | None = None) -> None:
        super().set_random_seed(seed)
        if seed is not None:
            self._sample_rng = np.random.default_rng([seed, _SAMPLE_STREAM])

    # ------------------------------------------------------------------ training loop

    def learn(
        self: SelfWorldModels,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "WorldModels",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfWorldModels:
        """
        Iterate collect / fit V / fit M / evolve C (see the class) until ``total_timesteps`` real env steps.

        :param total_timesteps: number of real env steps to collect
        :param callback: callback(s) called at every real env step; returning False stops training
        :param log_interval: dump the logs every ``log_interval`` iterations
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
        if self._last_obs is not last_obs or self._rnn_state is None:
            # the env was reset (or the agent loaded): an episode starts at self._last_obs
            self._rnn_state = self.policy.initial_state(1)
            self._last_episode_starts = np.ones(1, dtype=bool)
            self.replay_buffer.add(0, cast(np.ndarray, self._last_obs)[0], np.zeros(self.policy.action_dim), 0.0, True, False)
        callback.on_training_start(locals(), globals())
        self._callback_stopped = False
        while self.num_timesteps < total_timesteps:
            steps_before = self.num_timesteps
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            # 1. collect real episodes: random actions first, then the current controller
            callback.on_rollout_start()
            if self.num_timesteps < self.learning_starts:
                while self.num_timesteps < min(self.learning_starts, total_timesteps) and not self._callback_stopped:
                    self._run_episode(total_timesteps, callback, random=True)
            else:
                for _ in range(self.n_collect_episodes):
                    if self._run_episode(total_timesteps, callback)[1] is False:
                        break
            callback.on_rollout_end()
            # the data of a budget reached while collecting still trains a dream controller; a real-env search has no
            # step left to use refitted features with
            if self._callback_stopped or (self.controller_env == "real" and self.num_timesteps >= total_timesteps):
                break
            # 2. V, then 3. M on the episodes encoded by the new V
            self.train_vae(self.gradient_steps, self.batch_size)
            self.train_mdn_rnn(self.rnn_gradient_steps, self.rnn_batch_size)
            # 4. C: CMA-ES generations in the dream or in the real env
            self.evolve(self.n_generations, total_timesteps, callback)
            self._n_iterations += 1
            if log_interval is not None and self._n_iterations % log_interval == 0:
                self.dump_logs()
            if self._callback_stopped or self.num_timesteps == steps_before:
                break  # stopped, or no real step possible (no collection episode and a dream search)
        callback.on_training_end()
        return self

    def _run_episode(
        self, total_timesteps: int, callback: BaseCallback, params: np.ndarray | None = None, random: bool = False
    ) -> tuple[float | None, bool]:
        """
        Run the real env to the end of the current episode, storing every step: random actions, the policy's
        controller (``params=None``) or the controller ``params``. An episode in progress is first finished with the
        policy's controller when ``params`` is given (a candidate is scored on whole episodes only).

        :return: the episode's return (None if it was not run to its end from its start) and whether training goes on
            (False: ``total_timesteps`` reached or a callback returned False)
        """
        assert self.env is not None and self._rnn_state is not None
        if params is not None and not bool(cast(np.ndarray, self._last_episode_starts)[0]):
            _, running = self._run_episode(total_timesteps, callback)
            if not running:
                return None, False
        candidate = None if params is None else th.as_tensor(params, dtype=th.float32, device=self.device)
        episode_return = 0.0
        self.policy.set_training_mode(False)
        while True:
            if self.num_timesteps >= total_timesteps:
                return None, False
            obs = cast(np.ndarray, self._last_obs)
            if random:
                env_actions = np.array([self.action_space.sample()])
                model_actions = self.policy.to_model_action(env_actions)
            else:
                with th.no_grad():
                    obs_tensor = th.as_tensor(obs, device=self.device)
                    env_actions_t, model_actions_t, self._rnn_state = self.policy.step(
                        obs_tensor, self._rnn_state, cast(np.ndarray, self._last_episode_starts), True, candidate
                    )
                env_actions, model_actions = env_actions_t.cpu().numpy(), model_actions_t.cpu().numpy()
            new_obs, rewards, dones, infos = self.env.step(env_actions)
            self.num_timesteps += 1
            check_finite_transition("WorldModels", self.num_timesteps, observation=new_obs, reward=rewards)
            # store the step first (a run stopped by a callback continues from a consistent replay), then call back
            self._store(cast(np.ndarray, new_obs), model_actions, rewards, dones, infos)
            self._update_info_buffer(infos, dones)
            self._episode_num += int(np.sum(dones))
            self._last_obs = cast(np.ndarray, new_obs)
            self._last_episode_starts = dones
            episode_return += float(rewards[0])
            callback.update_locals(locals())
            if not callback.on_step():
                self._callback_stopped = True
                return None, False
            if dones[0]:
                return episode_return, self.num_timesteps < total_timesteps

    def _store(
        self, new_obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, dones: np.ndarray, infos: list[dict]
    ) -> None:
        terminated = bool(dones[0]) and not infos[0].get("TimeLimit.truncated", False)
        obs = infos[0]["terminal_observation"] if dones[0] else new_obs[0]
        self.replay_buffer.add(0, obs, actions[0], float(rewards[0]), False, terminated)
        if dones[0]:  # the VecEnv reset the env: new_obs starts the next episode
            self.replay_buffer.add(0, new_obs[0], np.zeros(self.policy.action_dim), 0.0, True, False)

    # ------------------------------------------------------------------ V and M

    def _stored_rows(self, replay: SequenceReplay) -> slice:
        return slice(0, replay.env_size(0))

    def train_vae(self, gradient_steps: int, batch_size: int = 64) -> None:
        """
        ``gradient_steps`` VAE updates on ``batch_size`` stored frames each (vector observations: the normaliser is
        first set to the stored data's statistics).

        :param gradient_steps: number of updates
        :param batch_size: frames per update
        """
        self._ensure_logger()
        vae = self.policy.vae
        vae.set_normalizer(self.replay_buffer.observations[self._stored_rows(self.replay_buffer), 0])
        self._update_learning_rate([self.policy.vae_optimizer])
        vae.train()
        totals: dict[str, list[float]] = {}
        for _ in range(gradient_steps):
            frames = self.replay_buffer.sample(batch_size, 1, self._sample_rng).observations[:, 0]
            loss, recon, kl = vae.loss(th.as_tensor(frames, device=self.device), self.kl_tolerance)
            self._optimize(self.policy.vae_optimizer, loss)
            for key, value in (("vae_loss", loss), ("vae_recon_loss", recon), ("vae_kl", kl)):
                totals.setdefault(key, []).append(float(value.detach()))
        vae.eval()
        for key, values in totals.items():
            self.logger.record(f"train/{key}", float(np.mean(values)))
        if gradient_steps > 0:
            self._check_active_units(gradient_steps)

    def _check_active_units(self, gradient_steps: int, n_frames: int = 512) -> int:
        """
        Log ``train/vae_active_units`` (:meth:`VAE.active_units` on up to ``n_frames`` stored observations, evenly
        spaced, no random draw) and warn once per run when there are none: V has collapsed and everything after it
        reads noise.

        :param gradient_steps: the VAE updates of the fit just done (for the message)
        :param n_frames: stored observations to measure on
        :return: the number of active latent dimensions
        """
        vae = self.policy.vae
        stored = self.replay_buffer.env_size(0)
        rows = np.unique(np.linspace(0, stored - 1, num=min(n_frames, stored)).astype(np.int64))
        obs = th.as_tensor(self.replay_buffer.observations[rows, 0], device=self.device)
        active = vae.active_units(obs.reshape(len(obs), -1))
        self.logger.record("train/vae_active_units", active)
        if active == 0 and not self._warned_inactive:
            self._warned_inactive = True
            warnings.warn(
                f"WorldModels: none of V's {vae.z_dim} latent dimensions is active after a fit of {gradient_steps} VAE "
                f"updates (the posterior mean varies across {len(rows)} stored frames by less than a variance of "
                f"{ACTIVITY_THRESHOLD}): M and the controller will read noise. Train V longer (gradient_steps); on frames "
                "with a uniform background use policy_kwargs=dict(vae_output='linear') (the sigmoid output saturates "
                "there); make the task's objects larger in the frame (e.g. PixelObservation(crop=...)); or learn from states.",
                stacklevel=2,
            )
        return active

    def encode_replay(self) -> SequenceReplay:
        """The replay with each stored frame replaced by the VAE's posterior ``[mu, log_std]`` ``(2 * z_dim,)``."""

        def encode(frames: np.ndarray) -> np.ndarray:
            with th.no_grad():
                mu, log_std = self.policy.vae.encode(th.as_tensor(frames, device=self.device))
            return th.cat([mu, log_std], -1).cpu().numpy()

        return self.replay_buffer.map_observations(encode)

    def train_mdn_rnn(self, gradient_steps: int, batch_size: int = 16) -> None:
        """
        Encode the stored episodes with the VAE (also the dream's start frames), then ``gradient_steps`` MDN-RNN
        updates on ``batch_size`` sequences of ``sequence_length`` steps (fewer while the replay holds fewer).

        :param gradient_steps: number of updates
        :param batch_size: sequences per update
        """
        self._ensure_logger()
        latents = self.encode_replay()
        rows = self._stored_rows(latents)
        self._start_latents = latents.observations[rows, 0][latents.is_first[rows, 0]].copy()
        length = min(self.sequence_length, latents.env_size(0))
        mdn = self.policy.mdn_rnn
        self._update_learning_rate([self.policy.mdn_optimizer])
        mdn.train()
        totals: dict[str, list[float]] = {}
        for _ in range(gradient_steps if length >= 2 else 0):
            batch = latents.sample(batch_size, length, self._sample_rng)

            def tensor(array: np.ndarray) -> th.Tensor:
                return th.as_tensor(array, device=self.device).float()

            mu, log_std = tensor(batch.observations).chunk(2, dim=-1)
            z = mu + th.randn_like(mu) * log_std.exp()  # the paper trains M on samples of z
            loss, parts = mdn.loss(
                z,
                tensor(batch.actions),
                tensor(batch.rewards),
                tensor(batch.is_terminal),
                tensor(batch.is_first),
                self.reward_coef,
                self.done_coef,
            )
            self._optimize(self.policy.mdn_optimizer, loss)
            for key, value in {"mdn_loss": loss, **{f"mdn_{k}": v for k, v in parts.items()}}.items():
                totals.setdefault(key, []).append(float(value.detach()))
        mdn.eval()
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in totals.items():
            self.logger.record(f"train/{key}", float(np.mean(values)))

    def _optimize(self, optimizer: th.optim.Optimizer, loss: th.Tensor) -> None:
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    # ------------------------------------------------------------------ C

    def _ensure_logger(self) -> None:
        """A silent logger when :meth:`train_vae`, :meth:`train_mdn_rnn` or :meth:`evolve` is called outside
        :meth:`learn` (e.g. on a loaded agent): SB3 creates its logger only when learning starts. Not
        :meth:`set_logger`, which would mark it custom and keep a later :meth:`learn` from making its own."""
        if not hasattr(self, "_logger"):
            self._logger = configure(folder=None, format_strings=[])

    def evolve(self, n_generations: int, total_timesteps: int | None = None, callback: MaybeCallback = None) -> bool:
        """
        ``n_generations`` CMA-ES generations of the controller (the search resumes where the last call left it); the
        policy's controller becomes the CMA-ES mean after each.

        :param n_generations: number of generations
        :param total_timesteps: with ``controller_env="real"``, stop at this many real env steps (None: no limit)
        :param callback: with ``controller_env="real"``, called at every real env step (from :meth:`learn`)
        :return: whether training goes on (False: the real-step budget was reached or a callback returned False; the
            unfinished generation is dropped)
        """
        self._ensure_logger()
        controller = self.policy.controller
        if self._es is None:
            # seed=nan: CMA-ES draws from numpy's global generator, which set_random_seed seeds
            options = {"popsize": self.population_size, "seed": np.nan, "verbose": -9}
            self._es = cma.CMAEvolutionStrategy(controller.params.cpu().numpy().astype(np.float64), self.sigma0, options)
        if self.controller_env == "real":
            if not isinstance(callback, BaseCallback):
                callback = self._init_callback(callback)
            budget = total_timesteps if total_timesteps is not None else np.iinfo(np.int64).max
        for _ in range(n_generations):
            candidates = np.asarray(self._es.ask())
            if self.controller_env == "dream":
                fitness = self.dream_fitness(candidates)
            else:
                scores = []
                for params in candidates:
                    for _ in range(self.n_rollouts):
                        episode_return, running = self._run_episode(budget, cast(BaseCallback, callback), params)
                        if episode_return is None:
                            return False
                        scores.append(episode_return)
                        if not running and len(scores) < len(candidates) * self.n_rollouts:
                            return False
                fitness = np.asarray(scores).reshape(len(candidates), self.n_rollouts).mean(1)
            self._es.tell(list(candidates), list(-fitness))  # cma minimises
            controller.params.copy_(th.as_tensor(self._es.result.xfavorite, dtype=th.float32))
            row = dict(
                generation=float(len(self.fitness_history)),
                num_timesteps=float(self.num_timesteps),
                mean=float(fitness.mean()),
                max=float(fitness.max()),
                min=float(fitness.min()),
                sigma=float(self._es.sigma),
            )
            self.fitness_history.append(row)
        if self.fitness_history:
            last = self.fitness_history[-1]
            self.logger.record("train/fitness_mean", last["mean"])
            self.logger.record("train/fitness_max", last["max"])
            self.logger.record("train/fitness_min", last["min"])
            self.logger.record("train/cma_sigma", last["sigma"])
            self.logger.record("train/generations", len(self.fitness_history), exclude="tensorboard")
        return self.controller_env == "dream" or total_timesteps is None or self.num_timesteps < total_timesteps

    def dream_fitness(self, candidates: np.ndarray) -> np.ndarray:
        """
        The dream fitness of controllers: the mean dream return over ``n_rollouts`` episodes each, from start frames
        drawn from the encoded real ones.

        :param candidates: ``(N, n_params)`` flat controller parameters
        :return: ``(N,)``
        """
        starts = self._require_starts()
        n = len(candidates) * self.n_rollouts
        rows = self._sample_rng.integers(len(starts), size=n)
        generator = th.Generator(device=self.device).manual_seed(int(self._sample_rng.integers(2**62)))
        params = th.as_tensor(np.repeat(candidates, self.n_rollouts, axis=0), dtype=th.float32, device=self.device)
        returns = dream_returns(
            self.policy.mdn_rnn,
            self.policy.controller,
            params,
            th.as_tensor(starts[rows], device=self.device),
            self.dream_horizon,
            self.temperature,
            generator,
            self.done_threshold,
        )
        return returns.cpu().numpy().reshape(len(candidates), self.n_rollouts).mean(1)

    def make_dream_env(self, temperature: float | None = None, max_episode_steps: int | None = None) -> DreamEnv:
        """
        The MDN-RNN as a ``gymnasium.Env`` (:class:`~sb3_mbrl.world_models.DreamEnv`), starting from the real start
        frames encoded at the last fit.

        :param temperature: the sampling temperature (None: ``self.temperature``)
        :param max_episode_steps: the time limit (None: ``self.dream_horizon``)
        """
        return DreamEnv(
            self.policy.mdn_rnn,
            self._require_starts(),
            self.action_space,
            self.temperature if temperature is None else temperature,
            self.dream_horizon if max_episode_steps is None else max_episode_steps,
            self.done_threshold,
        )

    def _require_starts(self) -> np.ndarray:
        if self._start_latents is None or len(self._start_latents) == 0:
            raise ValueError(
                "WorldModels has no encoded start frames yet: the dream starts from real episodes' first frames, "
                "encoded when the MDN-RNN is fit; call learn() (or train_mdn_rnn()) first"
            )
        return self._start_latents

    def dump_logs(self) -> None:
        """Write the logs (rollout statistics, losses, fitness, time)."""
        dump_rollout_logs(self, {"time/iterations": self._n_iterations})

    # ------------------------------------------------------------------ saving

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay of real steps as a pickle file.

        :param path: where to save it (folders are created as needed)
        """
        save_to_pkl(path, self.replay_buffer, self.verbose)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Load a replay saved by :meth:`save_replay_buffer`.

        :param path: the pickle file
        """
        buffer = load_from_pkl(path, self.verbose)
        if not isinstance(buffer, SequenceReplay) or buffer.obs_dim != self.policy.obs_dim:
            raise ValueError(f"{path} does not hold a WorldModels replay of this agent's observations")
        self.replay_buffer = buffer

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sample_rng", "_rnn_state", "_warned_inactive"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.vae_optimizer", "policy.mdn_optimizer"], []


def check_world_models_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise one clear ``ValueError`` naming the fix unless the observations are a flat Box or 64 x 64 images (uint8,
    1 or 3 channels, first or last) and the actions a bounded Box or Discrete."""
    if isinstance(observation_space, spaces.Box) and len(observation_space.shape) in (2, 3):
        shape = observation_space.shape
        square = len(shape) == 3 and (
            (shape[:2] == (IMAGE_SIZE, IMAGE_SIZE) and shape[2] in (1, 3))
            or (shape[1:] == (IMAGE_SIZE, IMAGE_SIZE) and shape[0] in (1, 3))
        )
        if not square or observation_space.dtype != np.uint8:
            raise ValueError(
                f"WorldModels' convolutional VAE reads {IMAGE_SIZE} x {IMAGE_SIZE} uint8 images with 1 or 3 channels "
                f"(the paper's size), got {observation_space}: wrap the env with "
                f"sb3_mbrl.common.envs.PixelObservation(env, size={IMAGE_SIZE}) (or gymnasium's ResizeObservation "
                "and a channel axis), or use its state observations."
            )
    else:
        check_model_based_spaces(observation_space, None, "WorldModels")
    check_model_based_spaces(
        None, action_space, "WorldModels", kind="continuous" if isinstance(action_space, spaces.Box) else "model"
    )

