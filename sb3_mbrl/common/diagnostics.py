"""
Training diagnostics of model-based (and plain) off-policy agents, logged in SB3's logger under ``diagnostics/``.

:class:`DiagnosticsCallback` answers, every ``diagnostics_freq`` env steps, the questions a collapse of MBPO or
DynaDQN raises: does the critic overestimate what the current policy really gets (Q on real start states against
the discounted Monte-Carlo return of the policy from those states)? Is the model wrong where the policy now goes
(one-step and k-step open-loop error, reward error and ensemble disagreement on the policy's own real
trajectories)? Did the entropy coefficient or the policy's entropy run away? Do the imagined rows train the critic
differently from the real ones (TD loss on a real and on an imagined batch)? How old is the imagined pool, and how
much of the last imagination ended in terminations or NaNs? See ``docs/diagnostics.md`` for the keys and how to read
them.

Everything is computed in the callback, on a separate diagnostics env and on batches sampled from the replay
buffer, without touching the host's ``train()``; the RNG states are saved and restored around it, so a seeded run
trains the same with and without the callback.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import random
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN, SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import CSVOutputFormat
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize, unwrap_vec_normalize
from torch.nn import functional as F

from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer, flatten_replay_buffer
from sb3_mbrl.common.goal import GoalModelAugmentedReplayBuffer, goal_model_state, is_goal_observation_space
from sb3_mbrl.common.model_state import ModelBasedState
from sb3_mbrl.common.models import EnsembleDynamicsModel, ModelPredictionError
from sb3_mbrl.common.trajectories import Trajectory, collect_trajectories, k_step_errors

# real buffer rows used for the per-dimension state std that normalises the model errors
_STATE_STD_ROWS = 10_000


def discounted_return(rewards: Sequence[float] | np.ndarray, gamma: float) -> float:
    """
    ``sum_t gamma**t r_t``.

    :param rewards: rewards ``r_0 .. r_{T-1}``
    :param gamma: discount factor
    """
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    return float(np.sum(rewards * gamma ** np.arange(len(rewards))))


def discount_horizon(gamma: float, tail: float = 0.01, cap: int = 1000) -> int:
    """
    Steps after which the discount weight ``gamma**t`` falls below ``tail`` (459 at ``gamma=0.99``), at most ``cap``.

    :param gamma: discount factor
    :param tail: weight left beyond the horizon
    :param cap: upper bound
    """
    if gamma <= 0.0:
        return 1
    if gamma >= 1.0:
        return cap
    return int(min(max(math.ceil(math.log(tail) / math.log(gamma)), 1), cap))


@contextlib.contextmanager
def isolated_rng(seed: int) -> Iterator[None]:
    """
    Seed Python's, NumPy's and torch's global RNGs (CUDA included) with ``seed`` inside the block and restore their
    previous states after it: what happens inside neither depends on nor changes the training run's random stream.

    :param seed: seed used inside the block
    """
    py_state, np_state, th_state = random.getstate(), np.random.get_state(), th.get_rng_state()
    cuda_states = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None
    try:
        random.seed(seed)
        np.random.seed(seed)
        th.manual_seed(seed)
        yield
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)
        th.set_rng_state(th_state)
        if cuda_states is not None:
            th.cuda.set_rng_state_all(cuda_states)


class DiagnosticsCallback(BaseCallback):
    """
    Log training diagnostics (``diagnostics/*`` keys) every ``diagnostics_freq`` env steps and, optionally, after
    every model fit: value overestimation against Monte-Carlo returns, model error on the current policy's
    trajectories, entropy, TD losses on real vs imagined rows and the age of the imagined pool.

    Works with MBPO (SAC host), DynaDQN (DQN host), and SAC / TD3 / DQN with a
    :class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer` and a ``dynamics_model`` set by hand; without a model
    or an augmented buffer, the model and pool keys are skipped. On goal envs (MBPO + HER, Dict observations), the
    policy and critic see the Dict observations, the model its ``(observation, achieved_goal)`` states, and the model's
    reward is the env's ``compute_reward`` of the predicted achieved goal, as in MBPO's goal imagination; the real
    batch is HER's (relabelled) rows. Place it after the model callbacks (MBPO and DynaDQN
    put the user's callbacks after theirs), so that a run "at a model fit" sees the new model and imagined pool. It
    runs at the end of a rollout chunk (``on_rollout_end``), before the host's ``train()``.

    The diagnostics env is a separate one-env VecEnv, reset with its own seed: built from ``env_fn``, else from the
    training env's spec (``gym.make(spec.id, **spec.kwargs)``) with its time limit replaced by ``max_episode_steps``
    (the critic bootstraps over time-limit truncations, so the Monte-Carlo return it is compared with must cover the
    discount horizon, not the task's episode length). Pass ``env_fn`` when the training env has wrappers that change
    observations or rewards. With a ``VecNormalize`` training env, the policy and critic see observations normalised
    with the training statistics (synchronised at each run, as ``EvalCallback`` does), rewards are recorded raw, and
    Q-values learned on normalised rewards are scaled back to return units by ``sqrt(ret_rms.var + epsilon)``
    (approximate where rewards were clipped). Every run reseeds the env and the RNGs with ``seed``, so successive
    runs start from the same states with the same sampling noise (common random numbers: changes between runs come
    from the agent, not from luck).

    :param diagnostics_freq: env steps between two diagnostics runs (0: only at model fits, with ``on_model_fit``)
    :param on_model_fit: also run right after each model fit (and the imagination that follows it)
    :param n_episodes: real episodes of the current policy in the diagnostics env per run
    :param max_episode_steps: cap on the steps of each diagnostics episode, and the time limit of the diagnostics env
        built from the training env's spec (None: the discount horizon, where ``gamma**t`` < 0.01; 459 steps at
        ``gamma=0.99``, at most 1000)
    :param k_steps: open-loop horizon of the k-step model error
    :param batch_size: rows of the real and of the imagined batch used for the TD losses and the entropy estimate
    :param deterministic: act deterministically in the diagnostics env (None: greedy for DQN-like algorithms, which
        have an ``exploration_rate``, the policy's own sampling otherwise: SAC's stochastic policy, TD3's deterministic
        one)
    :param env_fn: ``() -> gym.Env`` (or a one-env VecEnv) building the diagnostics env (None: from the training
        env's spec)
    :param seed: seed of the diagnostics env and of the RNGs inside each run
    :param progress_csv: also write the logger's values to a CSV file (SB3's ``progress.csv`` format) when the logger
        has no CSV output: a path, or ``"auto"`` for ``progress.csv`` next to the training env's ``Monitor`` file (the
        run folder of ``sb3-mbrl train``), else in the logger's folder; None: leave the logger as it is. The file is
        rewritten at each ``learn()``
    :param dump: dump the logger right after each run (a row of its own, at the current step, in ``progress.csv``
        and tensorboard), so that a run is not overwritten by the next one before the host's next log dump
    :param verbose: verbosity level (1: print a summary line per run)
    """

    model: OffPolicyAlgorithm  # the host (MBPO, DynaDQN, SAC, TD3, DQN, ...)

    def __init__(
        self,
        diagnostics_freq: int = 2_000,
        on_model_fit: bool = False,
        n_episodes: int = 3,
        max_episode_steps: int | None = None,
        k_steps: int = 5,
        batch_size: int = 256,
        deterministic: bool | None = None,
        env_fn: Callable[[], gym.Env | VecEnv] | None = None,
        seed: int = 0,
        progress_csv: str | None = None,
        dump: bool = True,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if diagnostics_freq < 0:
            raise ValueError(f"diagnostics_freq must be >= 0, got {diagnostics_freq}")
        if diagnostics_freq == 0 and not on_model_fit:
            raise ValueError("diagnostics_freq=0 needs on_model_fit=True: the diagnostics would never run")
        if n_episodes < 1 or k_steps < 1 or batch_size < 1:
            raise ValueError(f"n_episodes, k_steps and batch_size must be >= 1, got {n_episodes}, {k_steps}, {batch_size}")
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1 or None, got {max_episode_steps}")
        self.diagnostics_freq = diagnostics_freq
        self.on_model_fit = on_model_fit
        self.n_episodes = n_episodes
        self.max_episode_steps = max_episode_steps
        self.k_steps = k_steps
        self.batch_size = batch_size
        self.deterministic = deterministic
        self.env_fn = env_fn
        self.seed = seed
        self.progress_csv = progress_csv
        self.dump = dump
        self.last_metrics: dict[str, float] = {}
        self.diagnostics_env: VecEnv | None = None
        self._last_run_step: int | None = None
        self._fits_seen = 0
        self._warned_bound = False

    # ------------------------------------------------------------------------------------------------ setup

    def _init_callback(self) -> None:
        algo = self.model
        if self.max_episode_steps is None:
            self.max_episode_steps = discount_horizon(float(algo.gamma))
        if self.diagnostics_env is None:
            self.diagnostics_env = self._make_env()
        self._fits_seen = ModelBasedState.of(algo, attach=False).n_fits
        # kept across learn() calls (a counter reset is noticed in _on_rollout_end), so that learning in chunks
        # (learn(500) then learn(500, reset_num_timesteps=False)) keeps the diagnostics_freq schedule
        if self.progress_csv is not None:
            self._add_csv_output()

    def _make_env(self) -> VecEnv:
        algo = self.model
        if self.env_fn is not None:
            env = self.env_fn()
        else:
            train_env = algo.get_env()
            spec = train_env.get_attr("spec", indices=[0])[0] if train_env is not None else None
            if spec is None:
                raise ValueError(
                    "DiagnosticsCallback cannot rebuild the training env (it has no gymnasium spec): pass "
                    "env_fn=lambda: make_my_env()"
                )
            kwargs = {k: v for k, v in (spec.kwargs or {}).items() if k != "render_mode"}  # never rendered
            env = gym.make(spec.id, max_episode_steps=self.max_episode_steps, **kwargs)
        venv = env if isinstance(env, VecEnv) else DummyVecEnv([lambda: env])
        if venv.num_envs != 1:
            raise ValueError(f"The diagnostics env must be a single env, got {venv.num_envs}")
        if _space_shapes(venv.observation_space) != _space_shapes(algo.observation_space):
            raise ValueError(
                f"The diagnostics env's observations {venv.observation_space} do not match the agent's "
                f"{algo.observation_space}: pass an env_fn that applies the training env's wrappers"
            )
        train_norm = algo.get_vec_normalize_env()
        if train_norm is not None and unwrap_vec_normalize(venv) is None:
            venv = VecNormalize(
                venv, training=False, norm_obs=train_norm.norm_obs, norm_reward=False, clip_obs=train_norm.clip_obs,
                gamma=train_norm.gamma, epsilon=train_norm.epsilon,
            )
        return venv

    def _add_csv_output(self) -> None:
        if any(isinstance(f, CSVOutputFormat) for f in self.logger.output_formats):
            return
        path = self.progress_csv
        if path == "auto":
            path = None
            with contextlib.suppress(AttributeError, IndexError):
                train_env = self.model.get_env()
                # rl-zoo3's Monitor file
                writer = train_env.get_attr("results_writer", indices=[0])[0] if train_env is not None else None
                if writer is not None:
                    path = os.path.join(os.path.dirname(os.path.abspath(writer.file_handler.name)), "progress.csv")
            log_dir = self.logger.get_dir()
            if path is None and log_dir is not None:
                path = os.path.join(log_dir, "progress.csv")
            if path is None:
                warnings.warn("DiagnosticsCallback(progress_csv='auto') found no run folder: no progress.csv is written")
                return
        assert path is not None  # called only with progress_csv set
        directory = os.path.dirname(path)
        if directory:
            os.makedirs(directory, exist_ok=True)
        self.logger.output_formats.append(CSVOutputFormat(path))

    # ------------------------------------------------------------------------------------------------ schedule

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        n_fits = ModelBasedState.of(self.model, attach=False).n_fits
        new_fit = n_fits > self._fits_seen
        self._fits_seen = n_fits
        step = self.model.num_timesteps
        if self._last_run_step is not None and self._last_run_step > step:
            self._last_run_step = None  # the step counter was reset
        due = self.diagnostics_freq > 0 and step - (self._last_run_step or 0) >= self.diagnostics_freq
        if due or (self.on_model_fit and new_fit):
            self.run_diagnostics()

    # ------------------------------------------------------------------------------------------------ run

    def run_diagnostics(self) -> dict[str, float]:
        """
        Compute every diagnostic now, record it in the logger under ``diagnostics/`` (and dump, with ``dump``).

        :return: the values, by key without the ``diagnostics/`` prefix
        """
        algo = self.model
        if self.diagnostics_env is None:
            self.diagnostics_env = self._make_env()
        start = time.perf_counter()
        metrics: dict[str, float] = {"timesteps": float(algo.num_timesteps)}
        was_training = algo.policy.training
        algo.policy.set_training_mode(False)
        try:
            with isolated_rng(self.seed), th.no_grad():
                trajectories = self._collect()
                metrics.update(self._value_metrics(trajectories))
                metrics.update(self._model_metrics(trajectories))
                metrics.update(self._training_metrics())
                metrics.update(self._pool_metrics())
                metrics.update(self._bound_metrics(metrics))
        finally:
            algo.policy.set_training_mode(was_training)
        metrics["time_s"] = time.perf_counter() - start
        self._last_run_step = algo.num_timesteps
        self.last_metrics = metrics
        for key, value in metrics.items():
            self.logger.record(f"diagnostics/{key}", value)
        if self.dump:
            self.logger.dump(step=algo.num_timesteps)
        if self.verbose >= 1:
            shown = ("q_estimate", "mc_return", "overestimation", "model_one_step_error", "model_k_step_error")
            print(f"[diagnostics] step {algo.num_timesteps}: "
                  + ", ".join(f"{k} {metrics[k]:.3g}" for k in shown if k in metrics))
        return metrics

    def _collect(self) -> list[Trajectory]:
        algo, env = self.model, self.diagnostics_env
        assert env is not None
        env_norm, train_norm = unwrap_vec_normalize(env), algo.get_vec_normalize_env()
        if env_norm is not None and train_norm is not None:
            env_norm.obs_rms = copy.deepcopy(train_norm.obs_rms)
            env_norm.training, env_norm.norm_reward = False, False
        env.seed(self.seed)
        deterministic = hasattr(algo, "exploration_rate") if self.deterministic is None else self.deterministic
        assert self.max_episode_steps is not None
        state_fn = goal_model_state if self._goal else None  # the goal model's (observation, achieved_goal)
        return collect_trajectories(
            algo, env, self.n_episodes, self.max_episode_steps, deterministic=deterministic, state_fn=state_fn
        )

    @property
    def _goal(self) -> bool:
        """A goal env (Dict observations with HER): the model's states are not the policy's observations."""
        return is_goal_observation_space(self.model.observation_space)

    # ------------------------------------------------------------------------------------------------ helpers

    def _policy_obs(self, raw_obs: np.ndarray | dict[str, np.ndarray]) -> th.Tensor | dict[str, th.Tensor]:
        """Raw observations (a batch; Dict observations by key) as the policy and critic see them (normalised with
        the training VecNormalize)."""
        vec_normalize = self.model.get_vec_normalize_env()
        obs = vec_normalize.normalize_obs(raw_obs) if vec_normalize is not None else raw_obs
        if isinstance(obs, dict):
            obs = {key: np.asarray(value, dtype=np.float32) for key, value in obs.items()}
        else:
            obs = np.asarray(obs, dtype=np.float32)
        return cast(Any, self.model.policy.obs_to_tensor(obs)[0])

    @staticmethod
    def _observations(trajectory: Trajectory, rows: slice | int) -> np.ndarray | dict[str, np.ndarray]:
        """The policy's raw observations of a trajectory's rows (its Dict observations where it has them)."""
        if trajectory.observations is not None:
            return {key: value[rows] for key, value in trajectory.observations.items()}
        return trajectory.states[rows]

    def _reward_scale(self) -> float:
        """Factor from the agent's (possibly VecNormalize-scaled) reward units to raw return units."""
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is None or not vec_normalize.norm_reward:
            return 1.0
        return float(np.sqrt(vec_normalize.ret_rms.var + vec_normalize.epsilon))

    def _q_values(self, obs: Any, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-row mean and min over critics of Q(obs, actions) (buffer-space actions), or None without a critic."""
        algo = self.model
        if hasattr(algo, "q_net"):  # DQN
            q_all = algo.q_net(obs)
            idx = th.as_tensor(np.asarray(actions).reshape(-1, 1), device=q_all.device).long()
            q = th.gather(q_all, 1, idx)
            return q[:, 0].cpu().numpy(), q[:, 0].cpu().numpy()
        critic = getattr(algo, "critic", None)
        if critic is None:
            return None
        out = critic(obs, th.as_tensor(np.asarray(actions, dtype=np.float32), device=algo.device))
        if isinstance(out, tuple | list):
            q = th.cat(out, dim=1)  # (batch, n_critics)
        else:  # distributional critics (TQC): (batch, n_critics, n_quantiles)
            q = out.mean(dim=-1) if out.dim() == 3 else out.reshape(out.shape[0], -1)
        return q.mean(dim=1).cpu().numpy(), q.min(dim=1).values.cpu().numpy()

    def _ent_coef(self) -> th.Tensor | None:
        algo = self.model
        if not isinstance(algo, SAC):
            return None
        if algo.ent_coef_optimizer is not None and algo.log_ent_coef is not None:
            return th.exp(algo.log_ent_coef.detach())
        return algo.ent_coef_tensor

    def _log_prob(self, obs: Any, actions: np.ndarray) -> th.Tensor:
        """SAC's log pi(a|s) of given buffer-space actions (the tanh-squashed Gaussian's density)."""
        actor = cast(SAC, self.model).actor  # only called for a SAC host
        mean_actions, log_std, kwargs = actor.get_action_dist_params(obs)
        dist = actor.action_dist.proba_distribution(mean_actions, log_std, **kwargs)
        return dist.log_prob(th.as_tensor(np.asarray(actions, dtype=np.float32), device=self.model.device))

    # ------------------------------------------------------------------------------------------------ 1. values

    def _value_metrics(self, trajectories: list[Trajectory]) -> dict[str, float]:
        algo = self.model
        gamma = float(algo.gamma)
        assert all(t.rewards is not None for t in trajectories)
        mc = np.array([discounted_return(t.rewards, gamma) for t in trajectories])  # type: ignore[arg-type]
        metrics = {
            "mc_return": float(mc.mean()),
            "episode_return": float(np.mean([t.rewards.sum() for t in trajectories])),  # type: ignore[union-attr]
            "episode_length": float(np.mean([len(t.actions) for t in trajectories])),
            "episode_terminated_frac": float(np.mean([t.terminated for t in trajectories])),
        }
        scale = self._reward_scale()
        q = self._q_values(
            self._policy_obs(_stack([self._observations(t, 0) for t in trajectories])),
            np.stack([t.actions[0] for t in trajectories]),
        )
        if q is not None:
            q_mean, q_min = q[0] * scale, q[1] * scale
            metrics["q_estimate"] = float(q_mean.mean())
            metrics["q_estimate_min"] = float(q_min.mean())
            metrics["overestimation"] = metrics["q_estimate"] - metrics["mc_return"]
            metrics["overestimation_min"] = metrics["q_estimate_min"] - metrics["mc_return"]
        ent_coef = self._ent_coef()
        if ent_coef is not None and q is not None:
            # SAC's soft Q(s0, a0) = r0 + sum_{t>=1} gamma^t (r_t - alpha log pi(a_t|s_t)): the entropy bonus of every
            # action after the first one
            soft = []
            for traj, ret in zip(trajectories, mc, strict=True):
                if len(traj.actions) < 2:
                    soft.append(ret)
                    continue
                obs = self._policy_obs(self._observations(traj, slice(1, -1)))
                log_prob = self._log_prob(obs, traj.actions[1:]).cpu().numpy()
                bonus = -float(ent_coef.item()) * scale * log_prob.reshape(-1)
                soft.append(ret + discounted_return(np.concatenate([[0.0], bonus]), gamma))
            metrics["mc_return_soft"] = float(np.mean(soft))
            metrics["overestimation_soft"] = metrics["q_estimate"] - metrics["mc_return_soft"]
        return metrics

    # ------------------------------------------------------------------------------------------------ 2. model

    def _state_std(self) -> np.ndarray | None:
        """Per-dimension std of the states in the real replay buffer (a random subsample), constant dims -> 1."""
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is None or buffer.size() == 0:
            return None
        if isinstance(buffer, GoalModelAugmentedReplayBuffer):
            obs = buffer.real_transitions()["obs"]  # the goal model's (observation, achieved_goal) states
        else:
            obs = flatten_replay_buffer(buffer)["obs"]
        obs = obs.reshape(len(obs), -1)
        if len(obs) > _STATE_STD_ROWS:
            obs = obs[np.random.randint(0, len(obs), size=_STATE_STD_ROWS)]
        std = obs.astype(np.float64).std(axis=0)
        return np.where(std > 1e-6, std, 1.0)

    def _model_metrics(self, trajectories: list[Trajectory]) -> dict[str, float]:
        dynamics_model = getattr(self.model, "dynamics_model", None)
        if not isinstance(dynamics_model, EnsembleDynamicsModel) or not bool(dynamics_model.input_normalizer.fitted):
            return {}
        state_std = self._state_std()
        try:
            rmse, _ = k_step_errors(dynamics_model, trajectories, self.k_steps)
            states = np.concatenate([t.states[:-1] for t in trajectories])
            actions = np.concatenate([t.actions for t in trajectories])
            rewards = np.concatenate([t.rewards for t in trajectories])
            sample = dynamics_model.sample(states, actions, propagation="mean", return_disagreement=True)
        except ModelPredictionError:
            return {"model_nan": 1.0}
        metrics = {"model_nan": 0.0}
        if state_std is not None:
            normalised = rmse / state_std  # (k, obs_dim): RMSE / state std over the real buffer
            for name, k in (("model_one_step_error", 1), ("model_k_step_error", self.k_steps)):
                if np.isfinite(normalised[k - 1]).all():
                    metrics[name] = float(normalised[k - 1].mean())
        predicted = sample.reward.cpu().numpy().astype(np.float64)
        buffer = getattr(self.model, "replay_buffer", None)
        if isinstance(buffer, GoalModelAugmentedReplayBuffer) and buffer.env is not None:
            # a goal model learns no reward: as in MBPO's goal imagination, the env's compute_reward of the predicted
            # achieved goal and the row's desired goal
            achieved = sample.next_obs.cpu().numpy()[:, buffer.goal_dims["observation"] :]
            desired = np.concatenate([t.observations["desired_goal"][:-1] for t in trajectories])  # type: ignore[index]
            predicted = buffer.compute_reward(achieved, desired).astype(np.float64)
        metrics["model_reward_error"] = float(np.abs(predicted - rewards).mean())
        metrics["model_reward_pred_mean"] = float(predicted.mean())
        metrics["model_reward_real_mean"] = float(rewards.mean())
        if sample.disagreement is not None:
            metrics["model_disagreement"] = float(sample.disagreement.mean().item())
        return metrics

    # ------------------------------------------------------------------------------------------------ 3. training

    def _training_metrics(self) -> dict[str, float]:
        algo = self.model
        buffer = getattr(algo, "replay_buffer", None)
        metrics: dict[str, float] = {}
        ent_coef = self._ent_coef()
        if ent_coef is not None:
            metrics["ent_coef"] = float(ent_coef.item())
            sac = cast(SAC, algo)  # _ent_coef() is None unless the host is a SAC
            if sac.ent_coef_optimizer is not None:
                metrics["target_entropy"] = float(sac.target_entropy)
        if buffer is None or buffer.size() == 0:
            return metrics
        if isinstance(buffer, GoalModelAugmentedReplayBuffer) and not np.any(buffer.ep_length > 0):
            return metrics  # HER samples finished episodes only
        env = algo.get_vec_normalize_env()
        if isinstance(buffer, ModelAugmentedReplayBuffer):
            real = buffer.sample_real(self.batch_size, env=env)
        else:
            real = buffer.sample(self.batch_size, env=env)
        if ent_coef is not None:
            _, log_prob = cast(SAC, algo).actor.action_log_prob(real.observations)
            metrics["entropy"] = float(-log_prob.mean().item())
        loss = self._critic_loss(real)
        if loss is not None:
            metrics["critic_loss_real"] = loss
        if isinstance(buffer, ModelAugmentedReplayBuffer) and buffer.imagined_size > 0:
            loss = self._critic_loss(buffer.sample_imagined(self.batch_size, env=env))
            if loss is not None:
                metrics["critic_loss_imagined"] = loss
        return metrics

    def _critic_loss(self, data: ReplayBufferSamples) -> float | None:
        """The host's critic loss on one batch, as its ``train()`` computes it (no gradient step)."""
        algo = self.model
        discounts = data.discounts if data.discounts is not None else algo.gamma
        if isinstance(algo, DQN):
            next_q = algo.q_net_target(data.next_observations).max(dim=1).values.reshape(-1, 1)
            target = data.rewards + (1 - data.dones) * discounts * next_q
            current = th.gather(algo.q_net(data.observations), dim=1, index=data.actions.long())
            return float(F.smooth_l1_loss(current, target).item())
        if isinstance(algo, SAC):
            ent_coef = self._ent_coef()
            assert ent_coef is not None  # a SAC host
            next_actions, next_log_prob = algo.actor.action_log_prob(data.next_observations)
            next_q = th.cat(algo.critic_target(data.next_observations, next_actions), dim=1)
            next_q = next_q.min(dim=1, keepdim=True).values - ent_coef * next_log_prob.reshape(-1, 1)
            target = data.rewards + (1 - data.dones) * discounts * next_q
            current = algo.critic(data.observations, data.actions)
            return float(0.5 * sum(F.mse_loss(q, target).item() for q in current))
        if isinstance(algo, TD3):
            noise = data.actions.clone().normal_(0, algo.target_policy_noise)
            noise = noise.clamp(-algo.target_noise_clip, algo.target_noise_clip)
            next_actions = (algo.actor_target(data.next_observations) + noise).clamp(-1, 1)
            next_q = th.cat(algo.critic_target(data.next_observations, next_actions), dim=1).min(dim=1, keepdim=True)
            target = data.rewards + (1 - data.dones) * discounts * next_q.values
            current = algo.critic(data.observations, data.actions)
            return float(sum(F.mse_loss(q, target).item() for q in current))
        return None

    def _bound_metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        """
        ``q_bound``: the largest discounted return the rewards seen allow, ``(max real reward + SAC's mean entropy
        bonus where positive) / (1 - gamma)``. A ``q_estimate`` above it is no return of any policy: the critic
        diverges. Warned once per callback where Q is above both the bound and 0 (an untrained critic starts near 0,
        above the bound of a task with negative rewards) by more than 5 % of the range of returns the rewards allow.
        """
        algo = self.model
        buffer = getattr(algo, "replay_buffer", None)
        gamma = float(algo.gamma)
        # buffer.size(): SB3's count of the filled (real) rows
        if buffer is None or buffer.size() == 0 or "q_estimate" not in metrics or not 0.0 <= gamma < 1.0:
            return {}
        bonus = max(0.0, metrics.get("ent_coef", 0.0) * metrics.get("entropy", 0.0))
        rewards = buffer.rewards[: buffer.size()]
        bound = (float(np.max(rewards)) + bonus) / (1.0 - gamma)
        margin = 0.05 * (bound - float(np.min(rewards)) / (1.0 - gamma))
        if metrics["q_estimate"] > max(bound, 0.0) + margin and not self._warned_bound:
            self._warned_bound = True
            warnings.warn(
                f"DiagnosticsCallback: at step {algo.num_timesteps} the critic's Q(s0) = {metrics['q_estimate']:.4g} is "
                f"above {bound:.4g}, the discounted return of the largest reward seen at every step: the critic "
                "diverges. See the MBPO docs, 'Troubleshooting: my MBPO run collapsed' (LayerNorm in the critics, fewer "
                "gradient steps per env step, a smaller learning rate).",
                stacklevel=2,
            )
        return {"q_bound": bound}

    # ------------------------------------------------------------------------------------------------ 4. pool

    def _pool_metrics(self) -> dict[str, float]:
        buffer = getattr(self.model, "replay_buffer", None)
        if not isinstance(buffer, ModelAugmentedReplayBuffer):
            return {}
        metrics = {"imagined_size": float(buffer.imagined_size)}
        fit_steps = buffer.imagined.fit_steps[: buffer.imagined_size]
        fit_steps = fit_steps[fit_steps >= 0]
        if len(fit_steps):
            age = self.model.num_timesteps - fit_steps
            metrics["imagined_age_mean"] = float(age.mean())
            metrics["imagined_age_max"] = float(age.max())
        last = buffer.last_imagination
        if last is not None and last.n_rollouts > 0:
            metrics["imagined_terminated_rollouts_frac"] = last.n_terminated / last.n_rollouts
            metrics["imagined_nan_rollouts_frac"] = last.n_dropped / last.n_rollouts
            metrics["imagined_steps_per_rollout"] = last.n_added / last.n_rollouts
        return metrics


def _space_shapes(space: gym.Space) -> Any:
    """The shape of a space, by key for a Dict space (whose own shape is None)."""
    if isinstance(space, gym.spaces.Dict):
        return {key: _space_shapes(sub) for key, sub in space.spaces.items()}
    return space.shape


def _stack(rows: Sequence[np.ndarray | dict[str, np.ndarray]]) -> np.ndarray | dict[str, np.ndarray]:
    """One observation per trajectory stacked into a batch (Dict observations by key)."""
    if isinstance(rows[0], dict):
        return {key: np.stack([cast(dict, row)[key] for row in rows]) for key in rows[0]}
    return np.stack(cast(Sequence[np.ndarray], rows))
