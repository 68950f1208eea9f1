from __future__ import annotations

import io
import pathlib
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from torch.nn import functional as F

from sb3_mbrl.common.save_util import ClearLoadErrorsMixin
from sb3_mbrl.common.utils import check_finite_transition, check_model_based_spaces, dump_rollout_logs
from sb3_mbrl.muzero.policies import MuZeroPolicy, scalar_to_support, scale_gradient, value_transform
from sb3_mbrl.muzero.replay import GameReplay, UnrollBatch

SelfMuZero = TypeVar("SelfMuZero", bound="MuZero")

# random streams derived from the search seed: the policy's searches use [seed, 0] (and [seed, 1] in predict)
_SAMPLE_STREAM = 2
BOOTSTRAPS = ("network", "search")


def visit_temperature(progress_remaining: float) -> float:
    """MuZero's visit-count temperature in self-play (appendix G): 1, then 0.5 after half the run, 0.25 after 3/4."""
    if progress_remaining > 0.5:
        return 1.0
    return 0.5 if progress_remaining > 0.25 else 0.25


class _Game:
    """The steps of the episode in progress in one env."""

    def __init__(self) -> None:
        self.observations: list[np.ndarray] = []
        self.actions: list[int] = []
        self.rewards: list[float] = []
        self.root_values: list[float] = []
        self.policies: list[np.ndarray] = []


class MuZero(ClearLoadErrorsMixin, BaseAlgorithm):
    """
    MuZero: tree search over a learned latent model, for Discrete actions and flat Box observations.

    Paper: https://arxiv.org/abs/1911.08265 (Schrittwieser et al., *Mastering Atari, Go, Chess and Shogi by Planning
    with a Learned Model*, 2020). Original pseudocode: the paper's supplementary ``pseudocode.py``; a reference
    implementation: https://github.com/werner-duvaud/muzero-general

    Three networks (:class:`MuZeroPolicy`): representation ``h(o) -> s``, dynamics ``g(s, a) -> (s', r)`` and
    prediction ``f(s) -> (pi, v)``. Every action comes from a PUCT search (:class:`~sb3_mbrl.common.planning.MCTS`)
    of ``n_simulations`` over the latent model, with the prior ``pi`` and the value ``v`` at the leaves, Dirichlet noise
    at the root and the action drawn from the visit counts at the temperature ``temperature``. The schedule:

    1. act by search from the first step (the untrained prior is close to uniform), storing each search's root value
       and visit-count distribution with the step;
    2. at the end of an episode, store the game whole in the replay (``buffer_size`` steps, the oldest overwritten),
       with its n-step value targets ``z_t = sum_{i<n} gamma^i r_{t+i} + gamma^n v_{t+n}`` (``td_steps``), ``v_{t+n}``
       the current network's value (``bootstrap="network"``) or the stored root value (``"search"``; no reanalyse
       and no target network either way);
    3. after ``learning_starts`` steps, every ``train_freq`` env steps, ``gradient_steps`` Adam steps on batches of
       ``n_unroll_steps``-step unrolls: from ``h(o_t)``, the dynamics are applied to the actions taken and, at each step
       ``k``, the cross-entropies of the value (two-hot ``z_{t+k}``), the reward (two-hot ``u_{t+k}``) and the policy
       (the visit counts) are summed; the gradient entering each dynamics step is halved and the unrolled steps'
       losses are scaled by ``1 / K`` (appendix G). Past the end of an episode the targets are those of an absorbing
       state (value and reward 0, after a termination; none after a time-limit truncation) and the policy is not
       trained.

    Not implemented (yet): prioritized replay, reanalyse, observation histories and two-player games.

    :param policy: the policy, ``"MuZeroPolicy"`` (or the class)
    :param env: the environment to learn from (if registered in Gym, can be str): Discrete actions, flat Box
        observations
    :param learning_rate: Adam's learning rate (a constant or a schedule of the remaining progress)
    :param buffer_size: capacity of the replay of games, in steps
    :param learning_starts: env steps before the first gradient step
    :param batch_size: unrolls per gradient step
    :param train_freq: env steps between two training rounds
    :param gradient_steps: gradient steps per training round
    :param n_unroll_steps: ``K``, the number of dynamics steps unrolled in training (the paper's 5)
    :param td_steps: ``n`` of the n-step value targets (the paper's 10 on Atari)
    :param gamma: discount factor (the paper's 0.997)
    :param n_simulations: simulations per search (the paper's 50 on Atari)
    :param c_puct: PUCT's exploration constant (the paper's ``c1 = 1.25``)
    :param dirichlet_alpha: concentration of the root's Dirichlet noise in training (the paper's 0.25 on Atari)
    :param exploration_fraction: weight of the noise in the root's prior (0.25)
    :param temperature: visit-count temperature of the actions taken in training: a constant, or a function of the
        remaining progress (1 at the start, 0 at the end); default :func:`visit_temperature` (1, 0.5, 0.25)
    :param support_size: half width ``S`` of the categorical support of values and rewards, after the value transform
        ``h(x) = sign(x) (sqrt(|x| + 1) - 1) + 0.001 x`` (``S = 20`` covers returns up to about 400)
    :param value_loss_coef: weight of the value loss (the paper's 0.25 with reanalyse, 1 without)
    :param bootstrap: where the n-step value targets' ``v_{t+n}`` comes from: ``"search"``, the root value stored
        with the step (the paper without reanalyse), or ``"network"``, the current network's value of ``o_{t+n}`` at
        training time (muzero-general's ``use_last_model_value``; fresher, one extra forward pass per batch)
    :param max_grad_norm: clip the gradient norm to this value (None: no clipping)
    :param stats_window_size: window size for the rollout logging (episodes)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments of the policy (:class:`MuZeroPolicy`: ``net_arch``, ``latent_dim``,
        ``activation_fn``, ``weight_decay``; Adam's weight decay defaults to the paper's 1e-4)
    :param verbose: verbosity level: 0 no output, 1 info messages, 2 debug
    :param seed: seed for the pseudo random generators (networks, searches, replay sampling): a seeded run is
        reproducible on CPU
    :param device: device (cpu, cuda, ...) of the networks
    :param _init_setup_model: whether or not to build the networks at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MuZeroPolicy": MuZeroPolicy, "MlpPolicy": MuZeroPolicy}
    policy: MuZeroPolicy
    policy_class: type[MuZeroPolicy]
    replay_buffer: GameReplay
    action_space: spaces.Discrete

    def __init__(
        self,
        policy: str | type[MuZeroPolicy] = "MuZeroPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 3e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 100,
        batch_size: int = 128,
        train_freq: int = 1,
        gradient_steps: int = 1,
        n_unroll_steps: int = 5,
        td_steps: int = 10,
        gamma: float = 0.997,
        n_simulations: int = 25,
        c_puct: float = 1.25,
        dirichlet_alpha: float | None = 0.25,
        exploration_fraction: float = 0.25,
        temperature: float | Callable[[float], float] = visit_temperature,
        support_size: int = 20,
        value_loss_coef: float = 1.0,
        bootstrap: str = "network",
        max_grad_norm: float | None = None,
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
            check_muzero_spaces(env.observation_space, env.action_space)
        for name, value in (("n_unroll_steps", n_unroll_steps), ("td_steps", td_steps), ("train_freq", train_freq),
                            ("batch_size", batch_size), ("n_simulations", n_simulations)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if bootstrap not in BOOTSTRAPS:
            raise ValueError(f"bootstrap must be one of {BOOTSTRAPS}, got {bootstrap!r}")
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
            supported_action_spaces=(spaces.Discrete,),
        )
        self.buffer_size = buffer_size
        self.learning_starts = learning_starts
        self.batch_size = batch_size
        self.train_freq = train_freq
        self.gradient_steps = gradient_steps
        self.n_unroll_steps = n_unroll_steps
        self.td_steps = td_steps
        self.gamma = gamma
        self.n_simulations = n_simulations
        self.c_puct = c_puct
        self.dirichlet_alpha = dirichlet_alpha
        self.exploration_fraction = exploration_fraction
        self.temperature = temperature
        self.support_size = support_size
        self.value_loss_coef = value_loss_coef
        self.bootstrap = bootstrap
        self.max_grad_norm = max_grad_norm
        self._search_seed: int | None = None
        self._steps_since_train = 0
        self._last_dump_episode = 0
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup

    def _setup_model(self) -> None:
        if getattr(self, "observation_space", None) is None:
            raise ValueError("MuZero needs an env to build its networks: pass env=..., or use MuZero.load(path, env=...)")
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        if self._search_seed is None:
            # without a seed, a random one (saved with the agent, so that a loaded agent searches alike)
            self._search_seed = (
                self.seed if self.seed is not None else int(cast(int, np.random.SeedSequence().entropy) % 2**62)
            )
        mcts_kwargs = dict(
            n_simulations=self.n_simulations,
            c_puct=self.c_puct,
            gamma=self.gamma,
            dirichlet_alpha=self.dirichlet_alpha,
            exploration_fraction=self.exploration_fraction,
        )
        policy_kwargs: dict[str, Any] = dict(support_size=self.support_size, mcts_kwargs=mcts_kwargs, seed=self._search_seed)
        policy_kwargs.update(self.policy_kwargs)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **policy_kwargs)
        self.policy = self.policy.to(self.device)
        self._make_replay_buffer()
        self._sample_rng = np.random.default_rng([self._search_seed, _SAMPLE_STREAM])
        self._games: list[_Game] = []

    def _make_replay_buffer(self) -> None:
        assert self.observation_space.shape is not None
        self.replay_buffer = GameReplay(self.buffer_size, int(np.prod(self.observation_space.shape)), int(self.action_space.n))

    def set_random_seed(self, seed: int | None = None) -> None:
        super().set_random_seed(seed)
        if seed is not None and getattr(self, "policy", None) is not None:
            # a new seed also restarts the searches' and the replay sampling's random numbers
            self._search_seed = int(seed)
            self.policy.seed = int(seed)
            self.policy.planner = self.policy.make_planner(np.random.default_rng([seed, 0]))
            self._sample_rng = np.random.default_rng([seed, _SAMPLE_STREAM])

    # ------------------------------------------------------------------ training loop

    def learn(
        self: SelfMuZero,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MuZero",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMuZero:
        """
        Collect ``total_timesteps`` env steps, each action from a search, training the networks on schedule.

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
        if self._last_obs is not last_obs or len(self._games) != self.env.num_envs:
            self._games = [_Game() for _ in range(self.env.num_envs)]  # the env was reset: new games
        for game in self._games:  # a run stopped by a callback searched one step it did not store
            del game.observations[len(game.actions) :], game.root_values[len(game.actions) :]
            del game.policies[len(game.actions) :]
        callback.on_training_start(locals(), globals())
        callback.on_rollout_start()
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            # 1. act: one search per env from its observation
            obs = cast(np.ndarray, self._last_obs)
            actions = self._search_actions(obs)
            new_obs, rewards, dones, infos = self.env.step(actions)
            self.num_timesteps += self.env.num_envs
            self._steps_since_train += self.env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                break
            # 2. store the step; a finished episode goes to the replay as one game
            self._update_info_buffer(infos, dones)
            check_finite_transition("MuZero", self.num_timesteps, observation=obs, reward=rewards)
            for i, game in enumerate(self._games):
                game.actions.append(int(actions[i]))
                game.rewards.append(float(rewards[i]))
                if dones[i]:
                    self._store_game(i, infos[i])
            self._episode_num += int(np.sum(dones))
            self._last_obs = cast(np.ndarray, new_obs)
            self._last_episode_starts = dones
            # 3. train on unrolls from the replay
            if (
                self.num_timesteps >= self.learning_starts
                and self.replay_buffer.size() > 0
                and self._steps_since_train >= self.train_freq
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

    def _current_temperature(self) -> float:
        if callable(self.temperature):
            return float(self.temperature(self._current_progress_remaining))
        return float(self.temperature)

    def _search_actions(self, obs: np.ndarray) -> np.ndarray:
        self.policy.set_training_mode(False)
        temperature = self._current_temperature()
        actions = np.zeros(len(obs), dtype=np.int64)
        for i, row in enumerate(obs):
            result = self.policy.search(row, temperature=temperature, add_exploration_noise=True)
            actions[i] = result.action
            game = self._games[i]
            game.observations.append(np.asarray(row, dtype=np.float32).reshape(-1))
            game.root_values.append(result.root_value)
            game.policies.append(result.visit_policy)
            for key in ("root_value", "visit_entropy", "max_depth"):
                self.logger.record_mean(f"search/{key}", result.stats[key])
        return actions

    def _store_game(self, index: int, info: dict[str, Any]) -> None:
        game = self._games[index]
        self._games[index] = _Game()
        terminated = not info.get("TimeLimit.truncated", False)
        final_value = 0.0
        if not terminated and info.get("terminal_observation") is not None:
            # a truncated episode's targets bootstrap from the value of its last observation
            with th.no_grad():
                obs = th.as_tensor(np.asarray(info["terminal_observation"]), device=self.device).reshape(1, -1)
                final_value = float(self.policy.prediction(self.policy.represent(obs))[1][0])
        self.replay_buffer.add_game(
            np.stack(game.observations),
            np.asarray(game.actions),
            np.asarray(game.rewards),
            np.asarray(game.root_values),
            np.stack(game.policies),
            terminated=terminated,
            final_value=final_value,
            gamma=self.gamma,
            n_steps=self.td_steps,
        )

    # ------------------------------------------------------------------ training

    def unroll_loss(self, batch: UnrollBatch) -> dict[str, th.Tensor]:
        """
        MuZero's loss on a batch of unrolls (appendix G): the value, reward and policy cross-entropies at each of the
        ``K + 1`` steps, the unrolled steps scaled by ``1 / K``, the gradient into each dynamics step halved.

        :param batch: unrolls sampled from the replay (:meth:`GameReplay.sample`)
        :return: ``loss`` (to minimise) and its unweighted parts ``value_loss``, ``reward_loss``, ``policy_loss``
            (means over the batch and the steps with a target)
        """
        policy, size = self.policy, self.support_size

        def tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array, device=self.device)

        n_unroll = batch.actions.shape[1]
        actions = tensor(batch.actions)
        target_values = tensor(batch.target_values)
        if self.bootstrap == "network":
            # muzero-general's use_last_model_value: bootstrap from the current network's value of o_{t+n}, fresher
            # than the root value its search had when the game was played (a cheap part of reanalyse)
            with th.no_grad():
                boot_obs = tensor(batch.bootstrap_observations)
                latent = policy.represent(boot_obs.reshape(-1, boot_obs.shape[-1]))
                boot_values = policy.prediction(latent)[1].reshape(batch.bootstrap_discounts.shape)
            target_values = tensor(batch.partial_returns) + tensor(batch.bootstrap_discounts) * boot_values
        value_targets = scalar_to_support(value_transform(target_values), size)
        reward_targets = scalar_to_support(value_transform(tensor(batch.target_rewards)), size)
        policy_targets = tensor(batch.target_policies)
        value_mask, reward_mask, policy_mask = tensor(batch.value_mask), tensor(batch.reward_mask), tensor(batch.policy_mask)

        latent = policy.represent(tensor(batch.observations))
        value_losses, reward_losses, policy_losses = [], [], []
        for k in range(n_unroll + 1):
            if k > 0:
                latent, reward_logits = policy.dynamics_logits(latent, actions[:, k - 1])
                reward_losses.append(-(reward_targets[:, k] * F.log_softmax(reward_logits, dim=-1)).sum(-1))
                latent = scale_gradient(latent, 0.5)
            else:
                reward_losses.append(th.zeros(len(actions), device=self.device))
            policy_logits, value_logits = policy.prediction_logits(latent)
            value_losses.append(-(value_targets[:, k] * F.log_softmax(value_logits, dim=-1)).sum(-1))
            policy_losses.append(-(policy_targets[:, k] * F.log_softmax(policy_logits, dim=-1)).sum(-1))
        value_loss = th.stack(value_losses, dim=1) * value_mask
        reward_loss = th.stack(reward_losses, dim=1) * reward_mask
        policy_loss = th.stack(policy_losses, dim=1) * policy_mask
        step_weights = th.full((n_unroll + 1,), 1.0 / max(n_unroll, 1), device=self.device)
        step_weights[0] = 1.0
        per_step = self.value_loss_coef * value_loss + reward_loss + policy_loss
        loss = (per_step * step_weights).sum(1).mean()

        def masked_mean(values: th.Tensor, mask: th.Tensor) -> th.Tensor:
            return values.sum() / mask.sum().clamp(min=1.0)

        return dict(
            loss=loss,
            value_loss=masked_mean(value_loss, value_mask),
            reward_loss=masked_mean(reward_loss, reward_mask),
            policy_loss=masked_mean(policy_loss, policy_mask),
        )

    def train(self, gradient_steps: int, batch_size: int = 128) -> None:
        """
        ``gradient_steps`` Adam steps on unroll batches sampled from the replay.

        :param gradient_steps: number of gradient steps
        :param batch_size: unrolls per batch
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        totals: dict[str, list[float]] = {}
        for _ in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size, self.n_unroll_steps, self._sample_rng)
            losses = self.unroll_loss(batch)
            self.policy.optimizer.zero_grad()
            losses["loss"].backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            for key, value in losses.items():
                totals.setdefault(key, []).append(float(value.detach()))
        self.policy.set_training_mode(False)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in totals.items():
            self.logger.record(f"train/{key}", float(np.mean(values)))

    def dump_logs(self) -> None:
        """Write the logs (rollout statistics, losses, search statistics, time)."""
        dump_rollout_logs(self, {"rollout/temperature": self._current_temperature()})

    # ------------------------------------------------------------------ saving

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the replay of games as a pickle file.

        :param path: where to save it (folders are created as needed)
        """
        save_to_pkl(path, self.replay_buffer, self.verbose)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Load a replay of games saved by :meth:`save_replay_buffer`.

        :param path: the pickle file
        """
        buffer = load_from_pkl(path, self.verbose)
        if not isinstance(buffer, GameReplay):
            raise ValueError(f"{path} does not hold a MuZero replay of games (got {type(buffer).__name__})")
        self.replay_buffer = buffer

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_sample_rng", "_games"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []


def check_muzero_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise one clear ``ValueError`` naming the fix unless the actions are Discrete and the observations a flat Box."""
    if not isinstance(action_space, spaces.Discrete):
        raise ValueError(
            f"MuZero searches a Discrete action space, got {action_space}: use sb3_mbrl.PETS or sb3_mbrl.MBPO for Box "
            "actions, or discretise the actions with an action wrapper."
        )
    check_model_based_spaces(observation_space, None, "MuZero")
