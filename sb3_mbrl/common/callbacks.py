"""
Model-learning and imagination callbacks: the two SB3 callbacks that turn an off-policy agent into a Dyna-style
model-based one (MBPO: https://arxiv.org/abs/1906.08253).

In SB3's off-policy loop ``on_rollout_end()`` fires after each ``train_freq`` chunk of env steps and before
``train()``: the model-learning callback fits the dynamics model there every ``model_train_freq`` env steps, and
the imagination callback, placed after it, branches short rollouts from real states into the replay buffer's
imagined pool right after each fit. Both work with any ``OffPolicyAlgorithm`` whose replay buffer is a
:class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer` and which has a ``dynamics_model`` attribute
(an :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`): MBPO and DynaDQN set it up, and a user can set it
on TD3, TQC or CrossQ by hand. The two share the fit schedule through the algorithm's ``model_based_state``
(:class:`~sb3_mbrl.common.model_state.ModelBasedState`, saved with the agent), which the first of them creates when
the algorithm has none.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import VecNormalize

from sb3_mbrl.common.buffers import ImaginationStats, ModelAugmentedReplayBuffer
from sb3_mbrl.common.model_state import ModelBasedState, fit_or_keep_last
from sb3_mbrl.common.models import EnsembleDynamicsModel, ModelPredictionError
from sb3_mbrl.common.utils import check_n_steps


def rollout_length(schedule: Sequence[float], epoch: float) -> int:
    """
    MBPO's linear rollout-length schedule ``[epoch_min, epoch_max, k_min, k_max]``: ``k_min`` until
    ``epoch_min``, then linear in the epoch up to ``k_max`` at ``epoch_max``, constant after.

    :param schedule: ``(epoch_min, epoch_max, k_min, k_max)``
    :param epoch: current epoch (may be fractional)
    :return: the rollout length (at least 1)
    """
    if len(schedule) != 4:
        raise ValueError(f"rollout_schedule must be [epoch_min, epoch_max, k_min, k_max], got {schedule}")
    epoch_min, epoch_max, k_min, k_max = schedule
    if epoch_max <= epoch_min:
        frac = 0.0 if epoch < epoch_min else 1.0
    else:
        frac = min(max((epoch - epoch_min) / (epoch_max - epoch_min), 0.0), 1.0)
    return max(int(k_min + frac * (k_max - k_min)), 1)


def _dynamics_model(algorithm: Any) -> EnsembleDynamicsModel:
    model = getattr(algorithm, "dynamics_model", None)
    if not isinstance(model, EnsembleDynamicsModel):
        raise ValueError(
            f"{type(algorithm).__name__} has no `dynamics_model` attribute: set `agent.dynamics_model = "
            "EnsembleDynamicsModel(env.observation_space, env.action_space)` before learn() (MBPO and DynaDQN do it)."
        )
    return model


def _augmented_buffer(algorithm: Any) -> ModelAugmentedReplayBuffer:
    buffer = getattr(algorithm, "replay_buffer", None)
    if not isinstance(buffer, ModelAugmentedReplayBuffer):
        raise ValueError(
            f"{type(algorithm).__name__}'s replay buffer is {type(buffer).__name__}: pass "
            "`replay_buffer_class=ModelAugmentedReplayBuffer` (from sb3_mbrl.common.buffers) to mix imagined data."
        )
    return buffer


class ModelLearningCallback(BaseCallback):
    """
    Fit the algorithm's ``dynamics_model`` on its real replay buffer every ``model_train_freq`` env steps.

    The first fit happens at the first rollout end once ``learning_starts`` steps (the algorithm's, by default)
    have been collected. Fits warm-start from the current weights. A diverging fit
    (:class:`~sb3_mbrl.common.models.ModelFitError`) keeps the last good model, is logged (``model/fit_failures``) and
    warned about; training goes on. The fit counters and schedule are kept in the algorithm's ``model_based_state``
    (:class:`~sb3_mbrl.common.model_state.ModelBasedState`).

    :param model_train_freq: env steps between fits
    :param learning_starts: env steps before the first fit (None: the algorithm's ``learning_starts``)
    :param fit_kwargs: keyword arguments of :func:`~sb3_mbrl.common.models.fit_dynamics_model`
        (``batch_size``, ``max_epochs``, ``patience``, ``max_time_s``, ``holdout_ratio``, ...); with ``multi_step > 1``
        the callback passes the buffer's episode structure as ``successors``
        (:meth:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer.real_successors`)
    :param max_fit_transitions: fit on at most this many of the most recent real transitions (None: all)
    :param verbose: verbosity level
    """

    def __init__(
        self,
        model_train_freq: int = 250,
        learning_starts: int | None = None,
        fit_kwargs: dict[str, Any] | None = None,
        max_fit_transitions: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if model_train_freq < 1:
            raise ValueError(f"model_train_freq must be >= 1, got {model_train_freq}")
        self.model_train_freq = model_train_freq
        self.learning_starts = learning_starts
        self.fit_kwargs = fit_kwargs or {}
        self.max_fit_transitions = max_fit_transitions
        self.last_metrics: dict[str, float] = {}

    def _init_callback(self) -> None:
        _dynamics_model(self.model)
        _augmented_buffer(self.model)
        ModelBasedState.of(self.model)  # attached here when the blocks are set on an algorithm by hand

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        algo: Any = self.model  # any SB3 algorithm with a dynamics_model
        dynamics_model = _dynamics_model(algo)
        buffer = _augmented_buffer(algo)
        state = ModelBasedState.of(algo)
        starts = algo.learning_starts if self.learning_starts is None else self.learning_starts
        last_fit = state.last_fit_step
        if last_fit is not None and last_fit > algo.num_timesteps:
            last_fit = None  # the step counter was reset (learn(reset_num_timesteps=True), e.g. after load())
        if algo.num_timesteps < max(starts, 1) or buffer.real_size() < 2:
            return
        if last_fit is not None and algo.num_timesteps - last_fit < self.model_train_freq:
            return
        data = buffer.real_transitions()
        fit_kwargs = dict(self.fit_kwargs)
        if fit_kwargs.get("multi_step", 1) > 1:  # the multi-step loss follows the episodes through the buffer
            fit_kwargs["successors"] = buffer.real_successors()
        if self.max_fit_transitions is not None and len(data["obs"]) > self.max_fit_transitions:
            offset = len(data["obs"]) - self.max_fit_transitions
            data = {k: v[-self.max_fit_transitions :] for k, v in data.items()}
            if "successors" in fit_kwargs:  # rows renumbered from the kept ones; a successor cut off ends the episode
                succ = fit_kwargs["successors"][offset:] - offset
                fit_kwargs["successors"] = np.where(succ >= 0, succ, -1)
        actions = data["actions"]
        if isinstance(algo.action_space, spaces.Discrete):
            actions = actions.reshape(-1).astype(np.int64)
        state.fit_interval = self.model_train_freq if last_fit is None else algo.num_timesteps - last_fit
        metrics = fit_or_keep_last(
            dynamics_model, state, algo.num_timesteps, data["obs"], actions, data["next_obs"], data["rewards"],
            data["terminations"] if dynamics_model.learn_termination else None,
            logger=self.logger, owner=type(self).__name__, **fit_kwargs,
        )
        if metrics is None:
            return
        self.last_metrics = metrics
        if self.verbose >= 1:
            m = self.last_metrics
            print(
                f"[model] step {algo.num_timesteps}: fitted on {int(m['n_transitions'])} transitions, "
                f"{int(m['epochs'])} epochs, holdout mse {m['holdout_mse']:.3g} ({m['fit_time']:.2f} s)"
            )


def sac_like_policy_fn(algorithm: Any) -> Callable[[th.Tensor], th.Tensor]:
    """Buffer-space actions of the algorithm's current policy (stochastic where the policy is)."""

    def act(obs: th.Tensor) -> th.Tensor:
        return algorithm.policy._predict(obs, deterministic=False)

    return act


def epsilon_greedy_policy_fn(algorithm: Any, epsilon: float | None = None) -> Callable[[th.Tensor], th.Tensor]:
    """DQN-style acting: greedy on Q with probability ``1 - epsilon``, else uniform random (``epsilon`` None: the
    algorithm's current ``exploration_rate``)."""

    def act(obs: th.Tensor) -> th.Tensor:
        greedy = algorithm.policy._predict(obs, deterministic=True).reshape(-1)
        n = greedy.shape[0]
        rate = algorithm.exploration_rate if epsilon is None else epsilon
        explore = th.rand(n, device=greedy.device) < rate
        random_actions = th.randint(algorithm.action_space.n, (n,), device=greedy.device)
        return th.where(explore, random_actions, greedy)

    return act


class ImaginationCallback(BaseCallback):
    """
    After each model fit, branch short rollouts from real buffer states with the current policy and the model
    (a random elite per row and step: TS1), and write them into the replay buffer's imagined pool (MBPO, Alg. 2).

    Rollout length follows MBPO's schedule ``[epoch_min, epoch_max, k_min, k_max]`` (epochs of
    ``epoch_length`` env steps). Rollouts stop at the (known, user or learned) termination of the model. The
    imagined pool holds ``rollouts_per_step * epoch_length * k * model_retain_epochs`` transitions (MBPO's
    model-pool size), so memory stays bounded. A NaN/inf prediction drops the rest of that rollout batch
    (logged as ``model/dropped_batches``): it never reaches the agent.

    :param rollouts_per_step: imagined rollouts started per real env step since the last fit (MBPO: 400, i.e.
        100k rollouts every 250 steps)
    :param rollout_schedule: ``[epoch_min, epoch_max, k_min, k_max]``
    :param epoch_length: env steps per epoch for the schedule and the pool size (MBPO: 1000)
    :param model_retain_epochs: epochs of imagined data kept in the pool
    :param rollout_batch_size: rollouts imagined together in one batch (bounds peak memory)
    :param policy_fn: ``f(algorithm) -> (obs tensor -> buffer-space actions)``; default: the policy's stochastic
        actions, epsilon-greedy for algorithms with an ``exploration_rate`` (DQN)
    :param n_steps: n-step returns inside the imagined rollouts (model-based value expansion,
        https://arxiv.org/abs/1803.00101): the row of step t holds the discounted reward sum of steps t .. t+n-1
        (fewer where the rollout terminates or ends first), the observation n steps later and the bootstrap
        discount ``gamma ** n`` in SB3's ``discounts`` field, which DQN, SAC, TD3 and TQC use as their target's
        discount. The rollout follows the current policy, so these returns are on-policy (unlike n-step returns
        over old replay data). 1 (default): one-step rows, as in MBPO; it only matters with rollouts longer than one
        step. With ``VecNormalize(norm_reward=True)`` the n-step sum is scaled (and clipped) as one reward.
    :param first_action: ``"policy"`` (default): every imagined action comes from ``policy_fn``; ``"uniform"`` (Discrete
        action spaces): the first action of each rollout is uniformly random, the later ones the policy's, so the
        imagined rows value every action of the start states under the current policy (real replay only holds the
        logged actions; see ``benchmarks/README.md``, DynaDQN)
    :param verbose: verbosity level
    """

    def __init__(
        self,
        rollouts_per_step: int = 400,
        rollout_schedule: Sequence[float] = (20, 100, 1, 1),
        epoch_length: int = 1000,
        model_retain_epochs: int = 1,
        rollout_batch_size: int = 50_000,
        policy_fn: Callable[[Any], Callable[[th.Tensor], th.Tensor]] | None = None,
        n_steps: int = 1,
        first_action: str = "policy",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        rollout_length(rollout_schedule, 0)  # validates
        self.n_steps = check_n_steps(n_steps)
        if first_action not in ("policy", "uniform"):
            raise ValueError(f"first_action must be 'policy' or 'uniform', got {first_action!r}")
        self.first_action = first_action
        self.rollouts_per_step = rollouts_per_step
        self.rollout_schedule = tuple(rollout_schedule)
        self.epoch_length = epoch_length
        self.model_retain_epochs = model_retain_epochs
        self.rollout_batch_size = rollout_batch_size
        self.policy_fn = policy_fn
        self._fits_seen = 0

    def _init_callback(self) -> None:
        _dynamics_model(self.model)
        _augmented_buffer(self.model)
        self._fits_seen = ModelBasedState.of(self.model).n_fits
        if self.policy_fn is None:
            self.policy_fn = epsilon_greedy_policy_fn if hasattr(self.model, "exploration_rate") else sac_like_policy_fn
        if self.first_action == "uniform" and not isinstance(self.model.action_space, spaces.Discrete):
            raise ValueError(f"first_action='uniform' needs a Discrete action space, got {self.model.action_space}")
        if self.n_steps > 1:
            if not hasattr(self.model, "gamma"):
                raise ValueError("Imagined n-step returns need the algorithm's discount factor (its `gamma`)")
            _augmented_buffer(self.model).gamma = float(self.model.gamma)

    def _on_step(self) -> bool:
        return True

    def current_rollout_length(self) -> int:
        return rollout_length(self.rollout_schedule, self.model.num_timesteps / self.epoch_length)

    def _on_rollout_end(self) -> None:
        state = ModelBasedState.of(self.model)
        if state.n_fits <= self._fits_seen:
            return
        self._fits_seen = state.n_fits
        self.imagine(self.rollouts_per_step * max(state.fit_interval or 1, 1))

    def imagine(self, n_rollouts: int) -> int:
        """
        Branch ``n_rollouts`` imagined rollouts of the current length into the pool.

        :return: the number of imagined transitions added
        """
        algo: Any = self.model  # any SB3 algorithm with a dynamics_model
        state = ModelBasedState.of(algo)  # the dropped-batch counter is kept there
        buffer = _augmented_buffer(algo)
        dynamics_model = _dynamics_model(algo)
        k = self.current_rollout_length()
        buffer.resize_imagined(self.rollouts_per_step * self.epoch_length * k * self.model_retain_epochs)
        assert self.policy_fn is not None  # set in _init_callback
        act = self.policy_fn(algo)
        vec_normalize = algo.get_vec_normalize_env()
        # the env step of the fit that made this model, stored with each row (the pool's age, see diagnostics)
        fit_step = int(algo.num_timesteps if state.last_fit_step is None else state.last_fit_step)
        added, dropped, dropped_rollouts, terminated_total = 0, 0, 0, 0
        for start in range(0, n_rollouts, self.rollout_batch_size):
            n = min(self.rollout_batch_size, n_rollouts - start)
            try:
                a, t = self._rollout_batch(buffer, dynamics_model, act, vec_normalize, n, k, fit_step)
            except ModelPredictionError as err:
                dropped += 1
                dropped_rollouts += n
                warnings.warn(f"Dropped an imagined rollout batch: {err}")
                continue
            added += a
            terminated_total += t
        buffer.last_imagination = ImaginationStats(
            fit_step=fit_step, n_rollouts=n_rollouts, n_terminated=terminated_total, n_dropped=dropped_rollouts,
            n_added=added,
        )
        self.logger.record("model/rollout_length", k)
        self.logger.record("model/imagined_added", added)
        self.logger.record("model/imagined_size", buffer.imagined_size)
        self.logger.record("model/real_size", buffer.real_size())
        self.logger.record("model/imagined_terminated_frac", terminated_total / max(added, 1))
        if dropped:
            state.n_dropped_batches += dropped
            self.logger.record("model/dropped_batches", state.n_dropped_batches)
        return added

    @th.no_grad()
    def _rollout_batch(
        self,
        buffer: ModelAugmentedReplayBuffer,
        dynamics_model: EnsembleDynamicsModel,
        act: Callable[[th.Tensor], th.Tensor],
        vec_normalize: VecNormalize | None,
        n: int,
        k: int,
        fit_step: int | None = None,
    ) -> tuple[int, int]:
        """Roll ``n`` start states ``k`` steps; all-or-nothing so a NaN in a later step drops the whole batch."""
        device = dynamics_model.device
        obs = buffer.sample_real_obs(n).astype(np.float32)
        chunks: list[tuple[np.ndarray, ...]] = []
        n_terminated = 0
        for step in range(k):
            if len(obs) == 0:
                break
            policy_obs = vec_normalize.normalize_obs(obs) if vec_normalize is not None else obs
            actions = act(th.as_tensor(policy_obs, device=self.model.device))
            if step == 0 and self.first_action == "uniform":  # Dyna's backup of every action, not only the policy's
                action_space = self.model.action_space
                assert isinstance(action_space, spaces.Discrete)  # checked in _init_callback
                actions = th.randint(int(action_space.n), actions.shape, device=actions.device)
            sample = dynamics_model.sample(th.as_tensor(obs, device=device), actions.to(device), propagation="random")
            next_obs = sample.next_obs.cpu().numpy()
            reward = sample.reward.cpu().numpy()
            done = sample.terminated.cpu().numpy()
            if not (np.isfinite(next_obs).all() and np.isfinite(reward).all()):
                raise ModelPredictionError("imagined transitions contain NaN/inf")
            chunks.append((obs, actions.cpu().numpy(), next_obs, reward, done.astype(np.float32)))
            n_terminated += int(done.sum())
            obs = next_obs[~done]
        if self.n_steps > 1:
            host: Any = self.model  # its gamma was checked in _init_callback
            chunks = self._n_step_rows(chunks, float(host.gamma))
        total = 0
        for chunk in chunks:
            # (obs, actions, next_obs, reward, done), and the discount of n-step rows
            obs_c, actions_c, next_obs_c, reward_c, done_c, *discounts = chunk
            buffer.add_imagined(obs_c, actions_c, next_obs_c, reward_c, done_c, discounts[0] if discounts else None,
                                fit_step=fit_step)
            total += len(chunk[0])
        return total, n_terminated

    def _n_step_rows(self, chunks: list[tuple[np.ndarray, ...]], gamma: float) -> list[tuple[np.ndarray, ...]]:
        """
        Turn the one-step rows of a rollout batch into n-step rows (with a sixth element, the discount).

        ``chunks[t]`` holds the rows alive at step t, in order; the rows alive at t + 1 are those of ``chunks[t]``
        not done at t. Row i of step t gets ``sum_j gamma**j r[t+j]`` over ``j < m``, where m is n, or fewer
        steps if the rollout terminates (done, no bootstrap) or its imagined steps run out (bootstrap from the
        last imagined observation with ``gamma**m``).
        """
        k = len(chunks)
        # index of each row of step t among the rows of step t + 1 (-1: done at t)
        nxt = []
        for t in range(k):
            alive = chunks[t][4] < 0.5
            nxt.append(np.where(alive, np.cumsum(alive) - 1, -1))
        out: list[tuple[np.ndarray, ...]] = []
        for t in range(k):
            obs, actions, next_obs, reward, done = chunks[t]
            ret = reward.astype(np.float64).copy()
            last_next, last_done = next_obs.copy(), done.copy()
            discount = np.full(len(obs), gamma, dtype=np.float64)
            pos = nxt[t].copy()  # where each row continues at step t + 1 (-1: it stopped)
            for j in range(1, self.n_steps):
                if t + j >= k:
                    break
                going = pos >= 0
                if not going.any():
                    break
                p = pos[going]
                _, _, next_j, reward_j, done_j = chunks[t + j]
                ret[going] += discount[going] * reward_j[p]
                last_next[going] = next_j[p]
                last_done[going] = done_j[p]
                discount[going] *= gamma
                pos[going] = nxt[t + j][p]
            out.append((obs, actions, last_next, ret.astype(np.float32), last_done, discount.astype(np.float32)))
        return out


class EvalAfterLearningStartsCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` that skips the evaluations due while the agent still only acts randomly
    (``num_timesteps <= model.learning_starts``): those evaluate the untrained initial policy, cost episodes of
    evaluation and, in a curve, read as a flat start that says nothing about the algorithm. The first evaluation
    is the first one due after ``learning_starts``; agents without ``learning_starts`` evaluate as usual.
    ``sb3-mbrl train`` uses it for its default ``--eval-freq``.

    Takes ``EvalCallback``'s arguments unchanged.
    """

    def _on_step(self) -> bool:
        learning_starts = getattr(self.model, "learning_starts", 0)
        if isinstance(learning_starts, int) and self.num_timesteps <= learning_starts:
            return True
        return super()._on_step()
