"""
Goal-conditioned model-based RL: Hindsight Experience Replay (https://arxiv.org/abs/1707.01495) with imagined
rollouts, for Dict observations with the keys ``observation``, ``achieved_goal`` and ``desired_goal`` (gymnasium-robotics'
goal envs, SB3's ``HerReplayBuffer`` convention).

Three blocks, in the shape of the flat-observation ones:

- :class:`GoalModelAugmentedReplayBuffer` is SB3's ``HerReplayBuffer`` (its episode bookkeeping, goal-selection
  strategies and relabelled rows, unchanged) and a :class:`~sb3_mbrl.common.buffers.ModelAugmentedReplayBuffer`:
  ``sample()`` returns ``real_ratio`` HER rows and the rest imagined Dict rows.
- :func:`make_goal_dynamics_model`: the ensemble predicts ``(observation, achieved_goal)`` from
  ``(observation, achieved_goal, action)``. The desired goal is not a model input: it does not change the physics.
- :class:`GoalImaginationCallback` branches rollouts from real rows (a share of them with relabelled desired goals,
  as HER relabels), keeps each row's desired goal constant along its rollout and computes imagined rewards with the
  env's ``compute_reward(achieved_goal, desired_goal, info)``, vectorised (the known reward of goal tasks).

The model-learning callback is the flat one: the buffer's :meth:`GoalModelAugmentedReplayBuffer.real_transitions`
already returns the model's ``(observation, achieved_goal)`` vectors.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_mbrl.common.buffers import ImaginedTransitions, ModelAugmentedReplayBuffer, flatten_replay_buffer
from sb3_mbrl.common.callbacks import ImaginationCallback
from sb3_mbrl.common.models import EnsembleDynamicsModel, ModelPredictionError
from sb3_mbrl.common.utils import check_model_based_spaces

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


def is_goal_observation_space(space: spaces.Space | None) -> bool:
    """Whether ``space`` is a goal env's Dict space (it has the keys ``observation``, ``achieved_goal``, ``desired_goal``)."""
    return isinstance(space, spaces.Dict) and all(key in space.spaces for key in GOAL_KEYS)


def check_goal_observation_space(space: spaces.Space, algo_name: str) -> None:
    """
    One clear ``ValueError`` when a Dict space is a goal space with a defect: a missing key (a Dict with
    ``achieved_goal`` or ``desired_goal`` but not all three), extra keys, a value that is not a flat Box, or goals of
    two shapes. Dict spaces without goal keys pass (they keep the flat-observation path and its message).

    :param space: the env's observation space
    :param algo_name: the name used in the message
    """
    if not isinstance(space, spaces.Dict):
        return
    present = [key for key in GOAL_KEYS if key in space.spaces]
    if not ({"achieved_goal", "desired_goal"} & set(present)):
        return  # not a goal space
    missing = [key for key in GOAL_KEYS if key not in space.spaces]
    if missing:
        raise ValueError(
            f"{algo_name}: the Dict observation space has goal keys but lacks {missing}: a goal env (HER) needs the "
            f"keys {list(GOAL_KEYS)}; rename the env's keys, or flatten the Dict with "
            "sb3_mbrl.common.envs.wrappers.FlattenDictObservation to learn without goal relabelling."
        )
    extra = [key for key in space.spaces if key not in GOAL_KEYS]
    if extra:
        raise ValueError(
            f"{algo_name}: the goal Dict observation space has extra keys {extra}: the dynamics model predicts "
            "'observation' and 'achieved_goal' only; move them into 'observation' with an observation wrapper."
        )
    for key in GOAL_KEYS:
        sub = space.spaces[key]
        if not (isinstance(sub, spaces.Box) and len(sub.shape) == 1):
            raise ValueError(
                f"{algo_name}: the goal Dict observation's {key!r} must be a flat Box (the model predicts vectors), "
                f"got {sub}: flatten it with an observation wrapper."
            )
    if space.spaces["achieved_goal"].shape != space.spaces["desired_goal"].shape:
        raise ValueError(
            f"{algo_name}: 'achieved_goal' {space.spaces['achieved_goal'].shape} and 'desired_goal' "
            f"{space.spaces['desired_goal'].shape} must have one shape (compute_reward compares them)."
        )


def _env_attr(env: gym.Env | VecEnv, name: str) -> Any:
    """An attribute of the (first) env through its wrappers, or None."""
    if isinstance(env, VecEnv):
        return env.get_attr(name, indices=[0])[0] if env.has_attr(name) else None
    try:
        return env.get_wrapper_attr(name)
    except AttributeError:
        return None


def check_goal_env(env: gym.Env | VecEnv, algo_name: str, policy: Any = None) -> bool:
    """
    Check a goal env before training: its spaces, a vectorised ``compute_reward`` and, for an algorithm, a policy
    that takes Dict observations. One clear ``ValueError`` naming the fix for each defect.

    :param env: the env (a Gymnasium env or an SB3 VecEnv)
    :param algo_name: the name used in the messages
    :param policy: the algorithm's policy argument (a name or a class), or None (not checked)
    :return: True for a goal env (checked), False for any other env (left to the flat-observation checks)
    """
    space = env.observation_space
    check_goal_observation_space(space, algo_name)
    if not is_goal_observation_space(space):
        return False
    check_model_based_spaces(None, env.action_space, algo_name, kind="continuous")
    if isinstance(policy, str) and policy != "MultiInputPolicy":
        raise ValueError(
            f"{algo_name}: policy {policy!r} takes flat observations, but the env's observation space is a goal Dict "
            '(observation, achieved_goal, desired_goal): pass "MultiInputPolicy".'
        )
    compute_reward = _env_attr(env, "compute_reward")
    if not callable(compute_reward):
        raise ValueError(
            f"{algo_name}: the env has a goal Dict observation space but no compute_reward(achieved_goal, "
            "desired_goal, info) method: HER relabelling and imagined rewards need it; add one to the env (vectorised "
            "over a batch of goals, as gymnasium-robotics' GoalEnv defines it)."
        )
    goal_space = cast(spaces.Box, cast(spaces.Dict, space).spaces["achieved_goal"])
    probe = np.stack([goal_space.sample() for _ in range(2)]).astype(np.float32)
    try:
        reward = np.asarray(compute_reward(probe, probe[::-1].copy(), [{}, {}]))
    except Exception as err:  # noqa: BLE001 - any failure of the user's function gets the same one-line fix
        raise ValueError(
            f"{algo_name}: the env's compute_reward failed on a batch of 2 goals ({type(err).__name__}: {err}): it "
            "must be vectorised, compute_reward(achieved_goals (n, d), desired_goals (n, d), infos) -> (n,) rewards, "
            "as SB3's HerReplayBuffer calls it."
        ) from err
    if reward.shape != (2,):
        raise ValueError(
            f"{algo_name}: the env's compute_reward returned shape {reward.shape} for a batch of 2 goals: it must be "
            "vectorised, compute_reward(achieved_goals (n, d), desired_goals (n, d), infos) -> (n,) rewards."
        )
    return True


def goal_model_space(space: spaces.Dict) -> spaces.Box:
    """The dynamics model's state space of a goal Dict space: ``observation`` and ``achieved_goal``, concatenated."""
    obs, goal = cast(spaces.Box, space.spaces["observation"]), cast(spaces.Box, space.spaces["achieved_goal"])
    return spaces.Box(
        low=np.concatenate([obs.low, goal.low]).astype(np.float32),
        high=np.concatenate([obs.high, goal.high]).astype(np.float32),
        dtype=np.float32,
    )


def goal_model_state(obs: dict[str, np.ndarray]) -> np.ndarray:
    """The model's state vectors ``(observation, achieved_goal)`` of a batch of Dict observations."""
    return np.concatenate([obs["observation"], obs["achieved_goal"]], axis=-1).astype(np.float32)


def imagined_goal_reward_placeholder(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """The goal model's ``reward_fn``: zeros. The model learns no reward: :class:`GoalImaginationCallback` computes
    imagined rewards with the env's ``compute_reward`` on the predicted achieved goal and the row's desired goal."""
    return th.zeros(obs.shape[0], device=obs.device)


def goal_never_terminates(obs: th.Tensor, action: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """The goal model's ``termination_fn``: goal tasks end by their time limit, which is no termination (SB3's HER
    stores such ends as timeouts); :class:`GoalImaginationCallback` asks the env's ``compute_terminated`` where it
    has one."""
    return th.zeros(obs.shape[0], dtype=th.bool, device=obs.device)


def make_goal_dynamics_model(
    observation_space: spaces.Dict, action_space: spaces.Space, **model_kwargs: Any
) -> EnsembleDynamicsModel:
    """
    An :class:`~sb3_mbrl.common.models.EnsembleDynamicsModel` for a goal env: it predicts ``(observation,
    achieved_goal)`` from ``(observation, achieved_goal, action)``; no reward head (rewards come from the env's
    ``compute_reward``) and no termination head.

    :param observation_space: the goal Dict space
    :param action_space: the action space
    :param model_kwargs: ``EnsembleDynamicsModel``'s other arguments (``n_members``, ``hidden_sizes``, ``device``, ...)
    """
    for key in ("learn_reward", "learn_termination", "reward_fn", "termination_fn"):
        if key in model_kwargs:
            raise ValueError(
                f"make_goal_dynamics_model sets {key} itself (rewards come from the env's compute_reward, goal tasks "
                "end by time limit): remove it from model_kwargs."
            )
    return EnsembleDynamicsModel(
        goal_model_space(observation_space),
        action_space,
        **model_kwargs,
        learn_reward=False,
        reward_fn=imagined_goal_reward_placeholder,
        termination_fn=goal_never_terminates,
        learn_termination=False,
    )


# the bases disagree on _get_samples' signature (Dict vs flat rows): DictReplayBuffer's comes first and is the one used
class GoalModelAugmentedReplayBuffer(HerReplayBuffer, ModelAugmentedReplayBuffer):  # type: ignore[misc]
    """
    SB3's ``HerReplayBuffer`` plus a bounded pool of imagined goal-conditioned rows (MBPO's model buffer, Dict rows).

    ``sample(batch_size)`` returns ``round(real_ratio * batch_size)`` real rows drawn and relabelled exactly as
    ``HerReplayBuffer.sample`` does (``n_sampled_goal``, ``goal_selection_strategy``: a share ``1 - 1 /
    (n_sampled_goal + 1)`` of them get a goal achieved later in their episode and the reward ``compute_reward`` gives
    it) and the rest from the imagined pool, as one ``DictReplayBufferSamples``; while no imagined rows exist every
    row is a HER row. Like ``HerReplayBuffer`` it samples only from finished episodes, needs the VecEnv (SB3's
    off-policy algorithms pass it) and drops it when pickled (``set_env()``; ``load_replay_buffer`` does it).

    :param buffer_size: capacity of the real buffer
    :param observation_space: the goal Dict space
    :param action_space: action space
    :param env: the VecEnv (its ``compute_reward``)
    :param device: PyTorch device
    :param n_envs: number of parallel envs
    :param optimize_memory_usage: not supported (as ``HerReplayBuffer``)
    :param handle_timeout_termination: do not treat time-limit truncations as terminations
    :param n_sampled_goal: HER's virtual transitions per real one
    :param goal_selection_strategy: ``"future"``, ``"final"`` or ``"episode"`` (SB3's strategies)
    :param copy_info_dict: pass the stored info dicts to ``compute_reward`` (as ``HerReplayBuffer``)
    :param real_ratio: fraction of real (HER) rows in each sampled batch
    :param model_buffer_size: initial capacity of the imagined pool (the imagination callback resizes it)
    :param gamma: the algorithm's discount factor (kept for the model-based callbacks; imagined rows are one-step)
    :param n_steps: must be 1 (HER relabels one-step rows)
    :param imagined_relabel_ratio: share of imagined rollouts whose start row gets a desired goal drawn by the
        goal-selection strategy (None: HER's own ratio ``1 - 1 / (n_sampled_goal + 1)``); the others keep the goal
        of their episode
    """

    imagined: ImaginedTransitions

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        env: VecEnv,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_sampled_goal: int = 4,
        goal_selection_strategy: GoalSelectionStrategy | str = "future",
        copy_info_dict: bool = False,
        real_ratio: float = 0.05,
        model_buffer_size: int = 100_000,
        gamma: float | None = None,
        n_steps: int = 1,
        imagined_relabel_ratio: float | None = None,
    ) -> None:
        check_goal_observation_space(observation_space, type(self).__name__)
        if not is_goal_observation_space(observation_space):
            raise ValueError(
                f"{type(self).__name__} needs a goal Dict observation space ({list(GOAL_KEYS)}), got "
                f"{observation_space}: use ModelAugmentedReplayBuffer for other envs."
            )
        if optimize_memory_usage:
            raise ValueError(f"{type(self).__name__} does not support optimize_memory_usage=True: set it to False.")
        if n_steps != 1:
            raise ValueError(f"{type(self).__name__} stores one-step rows (HER relabels them): n_steps must be 1.")
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}")
        if imagined_relabel_ratio is not None and not 0.0 <= imagined_relabel_ratio <= 1.0:
            raise ValueError(f"imagined_relabel_ratio must be in [0, 1], got {imagined_relabel_ratio}")
        # HerReplayBuffer's __init__ (through DictReplayBuffer's, which skips ModelAugmentedReplayBuffer's); the
        # attributes of ModelAugmentedReplayBuffer are set below
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            env,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
            n_sampled_goal=n_sampled_goal,
            goal_selection_strategy=goal_selection_strategy,
            copy_info_dict=copy_info_dict,
        )
        self.real_ratio = real_ratio
        self.gamma = gamma
        self.n_steps = 1
        self._n_step_imagined = False
        self.last_imagination = None
        self.imagined_relabel_ratio = self.her_ratio if imagined_relabel_ratio is None else float(imagined_relabel_ratio)
        self.goal_dims = {key: int(observation_space.spaces[key].shape[0]) for key in GOAL_KEYS}  # type: ignore[index]
        # imagined Dict rows stored flat, the keys concatenated in GOAL_KEYS order
        row_dim = sum(self.goal_dims.values())
        self.imagined = ImaginedTransitions(model_buffer_size, (row_dim,), self.action_dim, np.float32, self.actions.dtype)

    # ----------------------------------------------------------------- the goal env

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """The env's ``compute_reward`` on a batch of goals (the first env's, as ``HerReplayBuffer`` calls it)."""
        assert self.env is not None, "set the VecEnv with set_env() after unpickling the buffer"
        infos: list[dict[str, Any]] = [{} for _ in range(len(achieved_goal))]
        rewards = self.env.env_method("compute_reward", achieved_goal, desired_goal, infos, indices=[0])[0]
        return np.asarray(rewards, dtype=np.float32).reshape(len(achieved_goal))

    def compute_terminated(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """The env's ``compute_terminated`` on a batch of goals where it has one (broadcast), else all False."""
        n = len(achieved_goal)
        if self.env is None or not self.env.has_attr("compute_terminated"):
            return np.zeros(n, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        done = self.env.env_method("compute_terminated", achieved_goal, desired_goal, infos, indices=[0])[0]
        return np.broadcast_to(np.asarray(done, dtype=bool), (n,)).copy()

    # ----------------------------------------------------------------- real data for the model

    def real_transitions(self) -> dict[str, np.ndarray]:
        """
        All stored real transitions, flattened over envs, in the model's state space: ``obs`` and ``next_obs`` are
        ``(observation, achieved_goal)`` vectors (:func:`goal_model_state`); ``actions``, ``rewards``,
        ``terminations`` as :meth:`ModelAugmentedReplayBuffer.real_transitions`.
        """
        data = flatten_replay_buffer(self)
        return {**data, "obs": goal_model_state(data["obs"]), "next_obs": goal_model_state(data["next_obs"])}

    def sample_real_obs(self, n: int) -> np.ndarray:
        raise TypeError(
            f"{type(self).__name__} holds goal Dict observations: imagine with sb3_mbrl.common.goal."
            "GoalImaginationCallback (it keeps the desired goal and calls compute_reward), not ImaginationCallback."
        )

    def sample_start_obs(self, n: int) -> dict[str, np.ndarray]:
        """
        ``n`` raw Dict observations of real rows of finished episodes (start states of imagined rollouts); a share
        ``imagined_relabel_ratio`` of them with a desired goal drawn by the goal-selection strategy (HER's
        ``_sample_goals``).
        """
        valid = np.flatnonzero(self.ep_length > 0)
        if len(valid) == 0:
            raise ValueError("No finished episode in the real buffer yet: no start states to branch imagined rollouts")
        batch_inds, env_inds = np.unravel_index(np.random.choice(valid, size=n, replace=True), self.ep_length.shape)
        obs = {key: self.observations[key][batch_inds, env_inds].astype(np.float32) for key in GOAL_KEYS}
        relabel = np.random.rand(n) < self.imagined_relabel_ratio
        if relabel.any():
            obs["desired_goal"][relabel] = self._sample_goals(batch_inds[relabel], env_inds[relabel])
        return obs

    # ----------------------------------------------------------------- imagined data

    def _flat_rows(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(obs[key], dtype=np.float32) for key in GOAL_KEYS], axis=-1)

    def _dict_rows(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        out, start = {}, 0
        for key in GOAL_KEYS:
            out[key] = rows[:, start : start + self.goal_dims[key]]
            start += self.goal_dims[key]
        return out

    def add_imagined(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        actions: np.ndarray,
        next_obs: dict[str, np.ndarray],
        rewards: np.ndarray,
        dones: np.ndarray,
        discounts: np.ndarray | None = None,
        fit_step: int | None = None,
    ) -> None:
        """
        Store a batch of imagined Dict rows (raw observations, buffer-space actions).

        :param obs: Dict observations (``GOAL_KEYS``)
        :param actions: buffer-space actions
        :param next_obs: Dict next observations (the same desired goal)
        :param rewards: rewards (``compute_reward`` of the next achieved goal and the desired goal)
        :param dones: imagined terminations
        :param discounts: must be None (one-step rows)
        :param fit_step: env step of the model fit whose model imagined the rows (the pool's age); None: unknown
        """
        if discounts is not None:
            raise ValueError(f"{type(self).__name__} stores one-step imagined rows: discounts must be None")
        self.imagined.add(self._flat_rows(obs), actions, self._flat_rows(next_obs), rewards, dones, None, fit_step)

    # ----------------------------------------------------------------- sampling

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        n_imagined = batch_size - int(round(self.real_ratio * batch_size)) if self.imagined.size > 0 else 0
        n_real = batch_size - n_imagined
        if n_imagined == 0:
            return HerReplayBuffer.sample(self, batch_size, env=env)
        imagined = self._sample_imagined(n_imagined, env)
        if n_real == 0:
            return imagined
        real = HerReplayBuffer.sample(self, n_real, env=env)
        return DictReplayBufferSamples(
            observations={k: th.cat([real.observations[k], imagined.observations[k]]) for k in GOAL_KEYS},
            actions=th.cat([real.actions, imagined.actions]),
            next_observations={k: th.cat([real.next_observations[k], imagined.next_observations[k]]) for k in GOAL_KEYS},
            dones=th.cat([real.dones, imagined.dones]),
            rewards=th.cat([real.rewards, imagined.rewards]),
        )

    def sample_real(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """A batch of real rows only, relabelled as ``HerReplayBuffer.sample`` does."""
        return HerReplayBuffer.sample(self, batch_size, env=env)

    def sample_imagined(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """A batch of imagined Dict rows only, as they enter :meth:`sample`'s mixed batches."""
        if self.imagined.size == 0:
            raise ValueError("The imagined pool is empty: nothing to sample")
        return self._sample_imagined(batch_size, env)

    def _sample_imagined(self, n: int, env: VecNormalize | None) -> DictReplayBufferSamples:  # type: ignore[override]
        idx = np.random.randint(0, self.imagined.size, size=n)
        im = self.imagined
        obs = cast(dict, self._normalize_obs(self._dict_rows(im.observations[idx]), env))
        next_obs = cast(dict, self._normalize_obs(self._dict_rows(im.next_observations[idx]), env))
        return DictReplayBufferSamples(
            observations={k: self.to_torch(v) for k, v in obs.items()},
            actions=self.to_torch(im.actions[idx]),
            next_observations={k: self.to_torch(v) for k, v in next_obs.items()},
            dones=self.to_torch(im.dones[idx].reshape(-1, 1)),
            rewards=self.to_torch(self._normalize_reward(im.rewards[idx].reshape(-1, 1), env)),
        )


def _check_goal_buffer(algorithm: Any) -> GoalModelAugmentedReplayBuffer:
    buffer = getattr(algorithm, "replay_buffer", None)
    if not isinstance(buffer, GoalModelAugmentedReplayBuffer):
        raise ValueError(
            f"GoalImaginationCallback needs {type(algorithm).__name__}'s replay buffer to be a "
            f"GoalModelAugmentedReplayBuffer (got {type(buffer).__name__}): pass "
            "`replay_buffer_class=GoalModelAugmentedReplayBuffer` (from sb3_mbrl.common.goal)."
        )
    return buffer


class GoalImaginationCallback(ImaginationCallback):
    """
    :class:`~sb3_mbrl.common.callbacks.ImaginationCallback` for goal envs: after each model fit, branch rollouts
    from real rows of a :class:`GoalModelAugmentedReplayBuffer` (a share ``imagined_relabel_ratio`` with relabelled
    desired goals) with the current policy, which sees the Dict observation. The model steps ``(observation,
    achieved_goal)``; each row's desired goal stays the one it started with; the reward is the env's
    ``compute_reward(next achieved_goal, desired goal)``, as HER's; imagined rows end only where the env's
    ``compute_terminated`` says so (goal tasks end by their time limit). The schedule, pool size, dropped-batch
    handling and logging are the parent's; its arguments are taken unchanged (``n_steps`` must be 1).
    """

    def _init_callback(self) -> None:
        if self.n_steps != 1:
            raise ValueError("GoalImaginationCallback imagines one-step rows (HER's): n_steps must be 1")
        buffer = _check_goal_buffer(self.model)
        super()._init_callback()
        model = self.model.dynamics_model  # type: ignore[attr-defined]  # checked by the parent
        expected = buffer.goal_dims["observation"] + buffer.goal_dims["achieved_goal"]
        if model.obs_dim != expected:
            raise ValueError(
                f"GoalImaginationCallback: the dynamics model's state has {model.obs_dim} dimensions, but a goal "
                f"model predicts observation and achieved_goal ({expected}): build it with "
                "sb3_mbrl.common.goal.make_goal_dynamics_model(env.observation_space, env.action_space)."
            )

    @th.no_grad()
    def _rollout_batch(  # type: ignore[override]
        self,
        buffer: ModelAugmentedReplayBuffer,
        dynamics_model: EnsembleDynamicsModel,
        act: Callable[[Any], th.Tensor],
        vec_normalize: VecNormalize | None,
        n: int,
        k: int,
        fit_step: int | None = None,
    ) -> tuple[int, int]:
        """Roll ``n`` start rows ``k`` steps; all-or-nothing so a NaN in a later step drops the whole batch."""
        goal_buffer = cast(GoalModelAugmentedReplayBuffer, buffer)
        obs_dim = goal_buffer.goal_dims["observation"]
        obs = goal_buffer.sample_start_obs(n)
        chunks: list[tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray], np.ndarray, np.ndarray]] = []
        n_terminated = 0
        for _ in range(k):
            if len(obs["observation"]) == 0:
                break
            policy_obs = cast(dict, vec_normalize.normalize_obs(obs)) if vec_normalize is not None else obs
            actions = act({key: th.as_tensor(value, device=self.model.device) for key, value in policy_obs.items()})
            state = th.as_tensor(goal_model_state(obs), device=dynamics_model.device)
            predicted = dynamics_model.sample(state, actions.to(dynamics_model.device), propagation="random")
            next_state = predicted.next_obs.cpu().numpy()
            if not np.isfinite(next_state).all():
                raise ModelPredictionError("imagined transitions contain NaN/inf")
            next_obs = {
                "observation": next_state[:, :obs_dim],
                "achieved_goal": next_state[:, obs_dim:],
                "desired_goal": obs["desired_goal"],  # the goal is not the model's: constant along the rollout
            }
            # r_t = compute_reward(achieved_goal_{t+1}, desired_goal): the reward HER gives its relabelled rows
            reward = goal_buffer.compute_reward(next_obs["achieved_goal"], next_obs["desired_goal"])
            done = goal_buffer.compute_terminated(next_obs["achieved_goal"], next_obs["desired_goal"])
            chunks.append((obs, actions.cpu().numpy(), next_obs, reward, done.astype(np.float32)))
            n_terminated += int(done.sum())
            obs = {key: value[~done] for key, value in next_obs.items()}
        total = 0
        for obs_c, actions_c, next_obs_c, reward_c, done_c in chunks:
            goal_buffer.add_imagined(obs_c, actions_c, next_obs_c, reward_c, done_c, fit_step=fit_step)
            total += len(actions_c)
        return total, n_terminated


def goal_buffer_class(replay_buffer_class: type[ReplayBuffer] | None, algo_name: str) -> type[GoalModelAugmentedReplayBuffer]:
    """
    The replay-buffer class of a model-based agent on a goal env: ``None`` and SB3's own ``HerReplayBuffer`` (what an
    SB3 user passes) become :class:`GoalModelAugmentedReplayBuffer`; a subclass of it is kept; anything else is refused.
    """
    if replay_buffer_class is None or replay_buffer_class is HerReplayBuffer:
        return GoalModelAugmentedReplayBuffer
    if isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, GoalModelAugmentedReplayBuffer):
        return replay_buffer_class
    raise ValueError(
        f"{algo_name} on a goal env needs a replay buffer that relabels goals and holds imagined rows: pass "
        f"replay_buffer_class=HerReplayBuffer (or GoalModelAugmentedReplayBuffer, or leave it out), got "
        f"{getattr(replay_buffer_class, '__name__', replay_buffer_class)}."
    )
