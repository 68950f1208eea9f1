from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, is_vectorized_observation, safe_mean

from sb3_mbrl.common.save_util import ClearLoadErrorsMixin
from sb3_mbrl.common.utils import check_finite_transition, check_model_based_spaces, dump_rollout_logs
from sb3_mbrl.dyna_q.policies import TabularQPolicy
from sb3_mbrl.dyna_q.tabular_model import PriorityQueue, TabularModel

SelfDynaQ = TypeVar("SelfDynaQ", bound="DynaQ")

PLANNING_MODES = ("uniform", "prioritized")
MODEL_TYPES = ("deterministic", "stochastic")


class DynaQ(ClearLoadErrorsMixin, BaseAlgorithm):
    """
    Tabular Dyna-Q, with the Dyna-Q+ exploration bonus and prioritized sweeping as options.

    Dyna: Sutton (1990), "Integrated architectures for learning, planning, and reacting based on approximating
    dynamic programming", https://doi.org/10.1016/B978-1-55860-141-3.50030-4
    Dyna-Q, Dyna-Q+ and prioritized sweeping as in Sutton & Barto (2018), "Reinforcement Learning: An Introduction",
    2nd ed., sections 8.2-8.4, http://incompleteideas.net/book/the-book-2nd.html
    Prioritized sweeping: Moore & Atkeson (1993), https://doi.org/10.1007/BF00993104 and
    Peng & Williams (1993), https://doi.org/10.1177/105971239300100403
    Original implementation: none; this one follows the pseudocode boxes of the book.

    Each real step: epsilon-greedy action (ties between maximal Q broken at random), one-step Q-learning on the
    real transition, model update, then ``n_planning_steps`` Q-learning updates on transitions predicted by the
    model. With ``planning_mode="prioritized"`` the step follows the prioritized sweeping box instead: the real
    transition enters a priority queue (no direct update), and up to ``n_planning_steps`` queued pairs are updated,
    highest priority first, each pushing its predecessors. For Discrete observation and action spaces and a single
    environment.

    :param policy: The policy, ``"TabularQPolicy"`` (the only one) or a subclass of ``TabularQPolicy``
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: Step size alpha of the Q-learning updates, real and simulated; a float or a schedule of
        the remaining progress (1 to 0)
    :param gamma: Discount factor
    :param exploration_fraction: Fraction of the training period over which epsilon goes linearly from
        ``exploration_initial_eps`` to ``exploration_final_eps``
    :param exploration_initial_eps: Initial probability of a random action (epsilon)
    :param exploration_final_eps: Final probability of a random action; equal to the initial one by default,
        the book's fixed epsilon = 0.1
    :param n_planning_steps: Number of simulated updates per real step (n in the book; at most n for
        prioritized sweeping, which stops early when its queue empties)
    :param planning_mode: ``"uniform"``: update pairs drawn at random from the model (Dyna-Q, section 8.2);
        ``"prioritized"``: prioritized sweeping (section 8.4)
    :param theta: Priority threshold of prioritized sweeping: a pair is queued when the magnitude of its change
        would exceed ``theta``
    :param kappa: Dyna-Q+ bonus factor (section 8.3): simulated rewards become ``r + kappa * sqrt(tau)`` with
        tau the number of real steps since the pair was last tried, and planning also draws actions never tried in
        an observed state, modelled as leading back to that state with reward 0 (the book's footnote). 0 gives
        Dyna-Q. Only for ``planning_mode="uniform"``
    :param model_type: ``"deterministic"``: the model predicts the last observed outcome of each pair (the book's
        Dyna-Q); ``"stochastic"``: it keeps transition counts and samples next states by their empirical frequency
        (uniform planning) or takes the expectation over them (prioritized sweeping), for stochastic environments
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: The log location for tensorboard (if None, no logging)
    :param policy_kwargs: Additional arguments to be passed to the policy on creation
        (``initial_q_value`` for ``TabularQPolicy``)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (such as the logged tables)
    :param seed: Seed for the pseudo random generators; the same seed and environment give identical runs
    :param device: Kept for API compatibility: the Q-table always lives on the CPU
    :param _init_setup_model: Whether or not to build the policy and the model at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"TabularQPolicy": TabularQPolicy}
    policy: TabularQPolicy
    policy_class: type[TabularQPolicy]
    # checked in _check_env_spaces (check_model_based_spaces, kind="tabular")
    observation_space: spaces.Discrete
    action_space: spaces.Discrete

    def __init__(
        self,
        policy: str | type[TabularQPolicy] = "TabularQPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 0.1,
        gamma: float = 0.95,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 0.1,
        exploration_final_eps: float = 0.1,
        n_planning_steps: int = 10,
        planning_mode: str = "uniform",
        theta: float = 1e-4,
        kappa: float = 0.0,
        model_type: str = "deterministic",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ):
        if _init_setup_model and env is None:
            raise ValueError("DynaQ needs an environment to build its Q-table: pass env=...")
        # Tabular updates run on NumPy views of the Q-table, which must stay on the CPU
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device="cpu",
            support_multi_env=True,  # checked below, with a clearer message
            seed=seed,
        )
        self.gamma = gamma
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_rate = exploration_initial_eps
        self.n_planning_steps = n_planning_steps
        self.planning_mode = planning_mode
        self.theta = theta
        self.kappa = kappa
        self.model_type = model_type
        self._check_hyperparameters()
        if env is not None:
            self._check_env_spaces()

        # Filled by _setup_model() (a loaded model gets its own back from the saved data first)
        self.dyna_model: TabularModel | None = None
        self.priority_queue: PriorityQueue | None = None
        self._rng: np.random.Generator | None = None
        self._n_planning_updates = 0

        if _init_setup_model:
            self._setup_model()

    def _check_hyperparameters(self) -> None:
        if self.planning_mode not in PLANNING_MODES:
            raise ValueError(f"planning_mode must be one of {PLANNING_MODES}, got {self.planning_mode!r}")
        if self.model_type not in MODEL_TYPES:
            raise ValueError(f"model_type must be one of {MODEL_TYPES}, got {self.model_type!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if int(self.n_planning_steps) != self.n_planning_steps or self.n_planning_steps < 0:
            raise ValueError(f"n_planning_steps must be a non-negative integer, got {self.n_planning_steps}")
        if self.planning_mode == "prioritized" and self.n_planning_steps < 1:
            raise ValueError("Prioritized sweeping makes all its Q-updates in the sweep: n_planning_steps must be >= 1")
        if self.kappa < 0.0 or self.theta < 0.0:
            raise ValueError(f"kappa and theta must be non-negative, got kappa={self.kappa}, theta={self.theta}")
        if self.kappa > 0.0 and self.planning_mode == "prioritized":
            raise ValueError(
                "The Dyna-Q+ bonus (kappa > 0) needs planning_mode='uniform': "
                "priorities would go stale as the bonus grows every step"
            )
        if not 0.0 < self.exploration_fraction <= 1.0:
            raise ValueError(f"exploration_fraction must be in (0, 1], got {self.exploration_fraction}")
        for name in ("exploration_initial_eps", "exploration_final_eps"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    def _check_env_spaces(self) -> None:
        check_model_based_spaces(self.observation_space, self.action_space, "DynaQ", kind="tabular")
        if self.n_envs != 1:
            raise ValueError(
                f"DynaQ learns from a single environment (n_envs=1), got n_envs={self.n_envs}: "
                "pass one environment (not a VecEnv with several)"
            )

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self._check_env_spaces()
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        self.policy = self.policy_class(self.observation_space, self.action_space, **self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        n_states, n_actions = int(self.observation_space.n), int(self.action_space.n)
        if self.dyna_model is None:
            self.dyna_model = TabularModel(n_states, n_actions, stochastic=self.model_type == "stochastic")
        if self.priority_queue is None and self.planning_mode == "prioritized":
            self.priority_queue = PriorityQueue()
        if self._rng is None:
            # A fresh model; a loaded one keeps the generator it was saved with
            self.set_random_seed(self.seed)

    def set_random_seed(self, seed: int | None = None) -> None:
        """
        Seed python, NumPy, torch, the action space, the environment and the generator of the training loop.

        :param seed: The seed (None: fresh entropy for the training loop, the others are left alone)
        """
        super().set_random_seed(seed)
        self._rng = np.random.default_rng(seed)

    @property
    def q_table(self) -> np.ndarray:
        """NumPy view of the policy's Q-table (n_states, n_actions): writes change the policy."""
        return self.policy.q_table.numpy()

    def _select_action(self, q_table: np.ndarray, state: int) -> int:
        """Epsilon-greedy action with random tie-breaking among maximal action values (training policy)."""
        assert self._rng is not None
        if self._rng.random() < self.exploration_rate:
            return int(self._rng.integers(self.action_space.n))
        row = q_table[state]
        best_actions = np.flatnonzero(row == row.max())
        if len(best_actions) == 1:
            return int(best_actions[0])
        return int(best_actions[self._rng.integers(len(best_actions))])

    def _expected_target(self, q_table: np.ndarray, state: int, action: int) -> float:
        """Q-learning target of a pair under the model: E[r + gamma * max_a' Q(s', a')], no bootstrap at the end."""
        model = self.dyna_model
        assert model is not None
        if not model.stochastic and model.visit_counts.item(state, action) > 0:
            # Fast path of the deterministic model: its single predicted outcome
            if model.terminals.item(state, action):
                return model.rewards.item(state, action)
            return model.rewards.item(state, action) + self.gamma * max(
                q_table[model.next_states.item(state, action)].tolist()
            )
        probs, rewards, next_states, continue_probs = model.outcomes(state, action)
        return float(np.dot(probs, rewards + self.gamma * continue_probs * q_table[next_states].max(axis=1)))

    def _plan_uniform(self, q_table: np.ndarray, alpha: float) -> None:
        """Step (f) of the Tabular Dyna-Q box, with the Dyna-Q+ bonus when kappa > 0."""
        assert self.dyna_model is not None and self._rng is not None
        model, gamma, kappa = self.dyna_model, self.gamma, self.kappa
        plus = kappa > 0.0
        # The model does not change while planning: draw all pairs and outcomes at once, update Q one by one
        u_states, u_actions, u_next = self._rng.random((3, self.n_planning_steps))
        states, actions = model.sample_pairs(u_states, u_actions, include_untried=plus)
        rewards, next_states, continue_probs = model.predict(states, actions, u_next)
        if plus:
            # tau: real steps since the pair was last tried (since the start when never tried)
            rewards = rewards + kappa * np.sqrt(model.time - model.last_visit[states, actions])
        discounts = gamma * continue_probs
        for state, action, reward, next_state, discount in zip(
            states.tolist(), actions.tolist(), rewards.tolist(), next_states.tolist(), discounts.tolist(), strict=True
        ):
            # Python floats (item, tolist) are about twice as fast as NumPy scalars in this loop
            old_value = q_table.item(state, action)
            q_table[state, action] = old_value + alpha * (reward + discount * max(q_table[next_state].tolist()) - old_value)
        self._n_planning_updates += self.n_planning_steps
        self._n_updates += self.n_planning_steps

    def _plan_prioritized(self, q_table: np.ndarray, alpha: float, state: int, action: int) -> None:
        """Steps (e)-(g) of the prioritized sweeping box (section 8.4) after the real step from (state, action)."""
        assert self.dyna_model is not None and self.priority_queue is not None
        model, queue = self.dyna_model, self.priority_queue
        priority = abs(self._expected_target(q_table, state, action) - q_table[state, action])
        if priority > self.theta:
            queue.push((state, action), priority)
        n_updates = 0
        while n_updates < self.n_planning_steps and len(queue) > 0:
            (state, action), _ = cast(tuple[tuple[int, int], float], queue.pop())
            q_table[state, action] += alpha * (self._expected_target(q_table, state, action) - q_table[state, action])
            n_updates += 1
            for pred_state, pred_action in model.predecessors[state]:
                priority = abs(self._expected_target(q_table, pred_state, pred_action) - q_table[pred_state, pred_action])
                if priority > self.theta:
                    queue.push((pred_state, pred_action), priority)
        self._n_planning_updates += n_updates
        self._n_updates += n_updates

    def _train_step(self, state: int, action: int, reward: float, next_state: int, terminated: bool) -> None:
        """Learn from one real transition: direct RL update, model update and planning."""
        assert self.dyna_model is not None
        q_table = self.q_table
        alpha = self.lr_schedule(self._current_progress_remaining)
        if self.planning_mode == "uniform":
            # Step (d): one-step tabular Q-learning on the real transition
            target = reward + (0.0 if terminated else self.gamma * q_table[next_state].max())
            q_table[state, action] += alpha * (target - q_table[state, action])
            self._n_updates += 1
            # Step (e): model update, step (f): planning
            self.dyna_model.update(state, action, reward, next_state, terminated)
            if self.n_planning_steps > 0:
                self._plan_uniform(q_table, alpha)
        else:
            # Step (d) of the prioritized sweeping box: model update; the Q-updates all happen in the sweep
            self.dyna_model.update(state, action, reward, next_state, terminated)
            self._plan_prioritized(q_table, alpha, state, action)

    def learn(
        self: SelfDynaQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "DynaQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDynaQ:
        """
        Return a trained model.

        Callbacks see SB3's off-policy order with one step per rollout: ``on_rollout_start()``, env step,
        ``on_step()`` (returning False stops before the transition is learned from), ``on_rollout_end()``, then
        the Q-updates and the model update of that step.

        :param total_timesteps: The total number of samples (env steps) to train on
        :param callback: callback(s) called at every step with state of the algorithm.
        :param log_interval: The number of episodes before logging.
        :param tb_log_name: the name of the run for TensorBoard logging
        :param reset_num_timesteps: whether or not to reset the current timestep number (used in logging)
        :param progress_bar: Display a progress bar using tqdm and rich.
        :return: the trained model
        """
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None and self._last_obs is not None

        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
            callback.on_rollout_start()

            state = int(self._last_obs[0])  # type: ignore[index]
            action = self._select_action(self.q_table, state)
            new_obs, rewards, dones, infos = self.env.step(np.array([action]))
            new_obs = cast(np.ndarray, new_obs)  # Discrete observations: an array of state indices
            self.num_timesteps += 1
            self._update_info_buffer(infos, dones)
            self._last_obs = new_obs
            self._last_episode_starts = dones

            callback.update_locals(locals())
            if not callback.on_step():
                break
            callback.on_rollout_end()

            done = bool(dones[0])
            # The VecEnv has already reset: the true last state of an episode is in the info dict
            next_state = int(infos[0]["terminal_observation"]) if done else int(new_obs[0])
            terminated = done and not infos[0].get("TimeLimit.truncated", False)
            check_finite_transition("DynaQ", self.num_timesteps, reward=rewards)
            self._train_step(state, action, float(rewards[0]), next_state, terminated)

            if done:
                self._episode_num += 1
                if log_interval is not None and self._episode_num % log_interval == 0:
                    self.dump_logs()

        callback.on_training_end()
        return self

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        Greedy action (``deterministic=True``: ties go to the lowest action index) or the epsilon-greedy one with
        the current exploration rate and random tie-breaking (``deterministic=False``). Uses the action space's and
        torch's generators, not the training loop's, so evaluating does not change training.

        :param observation: the input observation (a state index, or a batch of them)
        :param state: The last states (unused, for recurrent policies)
        :param episode_start: The last masks (unused, for recurrent policies)
        :param deterministic: Whether or not to return deterministic actions.
        :return: the model's action and the next state (None)
        """
        actions, state = self.policy.predict(observation, state, episode_start, deterministic)
        if not deterministic and self.exploration_rate > 0.0:
            generator = self.action_space.np_random
            if is_vectorized_observation(np.asarray(observation), self.observation_space):
                explore = generator.random(len(actions)) < self.exploration_rate
                actions = np.where(explore, generator.integers(self.action_space.n, size=len(actions)), actions)
            elif generator.random() < self.exploration_rate:
                actions = np.array(generator.integers(self.action_space.n))
        return actions, state

    def dump_logs(self) -> None:
        """Write log data."""
        assert self.ep_info_buffer is not None and self.ep_success_buffer is not None and self.dyna_model is not None
        extra: dict[str, Any] = {}
        if len(self.ep_success_buffer) > 0:
            extra["rollout/success_rate"] = safe_mean(self.ep_success_buffer)
        extra["rollout/exploration_rate"] = self.exploration_rate
        extra["train/learning_rate"] = self.lr_schedule(self._current_progress_remaining)
        extra["train/n_planning_updates"] = self._n_planning_updates
        extra["train/n_observed_pairs"] = self.dyna_model.n_observed_pairs
        if self.priority_queue is not None:
            extra["train/queue_size"] = len(self.priority_queue)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        dump_rollout_logs(self, extra)
