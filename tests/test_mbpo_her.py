"""Goal-conditioned MBPO: HER relabelling, imagined goal rollouts, save/load, determinism, errors, learning, Fetch."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3, HerReplayBuffer
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_mbrl import MBPO, ImaginationCallback, ModelLearningCallback
from sb3_mbrl.common.envs import GoalPointReachEnv
from sb3_mbrl.common.goal import (
    GoalImaginationCallback,
    GoalModelAugmentedReplayBuffer,
    make_goal_dynamics_model,
)

# a reachable point task: 20 steps of 0.2 across a 2 x 2 square, success within 0.15 of the goal
EASY = dict(max_episode_steps=20, step_size=0.2, distance_threshold=0.15)

TINY = dict(
    buffer_size=2_000,
    learning_starts=60,
    gradient_steps=1,
    batch_size=32,
    policy_kwargs=dict(net_arch=[16]),
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)),
    model_fit_kwargs=dict(max_epochs=2, min_steps=10),
    model_train_freq=100,
    rollouts_per_step=4,
    epoch_length=100,
)


def tiny_mbpo(seed=0, **kwargs):
    settings = {**TINY, **kwargs}
    return MBPO("MultiInputPolicy", GoalPointReachEnv(**EASY), seed=seed, **settings)


def compute_reward(model, achieved, desired):
    return model.get_env().env_method("compute_reward", achieved, desired, [{}] * len(achieved), indices=[0])[0]


def test_goal_model_and_buffer_are_set_up():
    """MultiInputPolicy on a goal env gets the HER buffer and a model of (observation, achieved_goal) only."""
    model = tiny_mbpo()
    assert isinstance(model.replay_buffer, GoalModelAugmentedReplayBuffer)
    assert isinstance(model.replay_buffer, HerReplayBuffer)
    # the desired goal is no model input: 2 (observation) + 2 (achieved goal) state dimensions, 2 action dimensions
    assert model.dynamics_model.obs_dim == 4 and model.dynamics_model.in_dim == 6
    assert not model.dynamics_model.learn_reward and not model.dynamics_model.learn_termination
    # SB3's own HerReplayBuffer, as SB3 users pass it, and its kwargs
    sb3_style = MBPO(
        "MultiInputPolicy",
        GoalPointReachEnv(**EASY),
        buffer_size=500,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=2, goal_selection_strategy="final"),
    )
    assert type(sb3_style.replay_buffer) is GoalModelAugmentedReplayBuffer
    assert sb3_style.replay_buffer.n_sampled_goal == 2 and sb3_style.replay_buffer.her_ratio == pytest.approx(2 / 3)


def test_relabelled_real_rows_rewards_equal_compute_reward():
    model = tiny_mbpo(learning_starts=1_000, rollouts_per_step=1)
    with pytest.warns(UserWarning, match="only act randomly"):
        model.learn(200)  # random steps only: a real buffer of 10 finished episodes, no imagined rows
    buffer = model.replay_buffer
    assert buffer.imagined_size == 0
    batch = buffer.sample(1_000)
    obs = {k: v.numpy() for k, v in batch.observations.items()}
    next_obs = {k: v.numpy() for k, v in batch.next_observations.items()}
    expected = compute_reward(model, next_obs["achieved_goal"], obs["desired_goal"])
    np.testing.assert_array_equal(batch.rewards.numpy().reshape(-1), expected)
    np.testing.assert_array_equal(obs["desired_goal"], next_obs["desired_goal"])
    # about 1 - 1 / (n_sampled_goal + 1) = 80 % of the rows got a goal of their episode's achieved goals ("future"):
    # those differ from the episode's own (random) goals
    episode_goals = buffer.observations["desired_goal"][: buffer.pos, 0]
    own_goal = (obs["desired_goal"][:, None, :] == episode_goals[None]).all(-1).any(1)
    assert 0.7 < 1 - own_goal.mean() < 0.9
    # relabelling makes successes: a random policy almost never reaches its own goal
    assert (batch.rewards.numpy() == 0).mean() > 0.05


def test_imagined_rows_keep_the_goal_and_get_compute_reward():
    model = tiny_mbpo(rollout_schedule=(1, 1, 3, 3), rollouts_per_step=2)
    model.learn(200)
    buffer = model.replay_buffer
    n_rollouts = model.rollouts_per_step * model.model_train_freq  # the last fit's imagination
    assert model.model_based_state.n_fits == 2
    # bounded pool: rollouts_per_step * epoch_length * k * model_retain_epochs rows
    assert buffer.imagined.capacity == 2 * 100 * 3 * 1
    size = buffer.imagined_size
    assert size == buffer.imagined.capacity  # two fits of 200 rollouts x 3 steps fill it (no terminations)
    rows = buffer._dict_rows(buffer.imagined.observations[:size])
    next_rows = buffer._dict_rows(buffer.imagined.next_observations[:size])
    np.testing.assert_array_equal(rows["desired_goal"], next_rows["desired_goal"])
    np.testing.assert_array_equal(
        buffer.imagined.rewards[:size], compute_reward(model, next_rows["achieved_goal"], next_rows["desired_goal"])
    )
    # the newest 3 * n_rollouts rows are the last fit's rollouts, step by step: step t + 1 starts where step t ended,
    # with the same desired goal
    start = (buffer.imagined.pos - 3 * n_rollouts) % buffer.imagined.capacity
    order = (start + np.arange(3 * n_rollouts)) % buffer.imagined.capacity
    obs_all = buffer.imagined.observations[order]
    next_all = buffer.imagined.next_observations[order]
    for t in range(2):
        np.testing.assert_array_equal(
            obs_all[(t + 1) * n_rollouts : (t + 2) * n_rollouts], next_all[t * n_rollouts : (t + 1) * n_rollouts]
        )
    # the model predicted the next (observation, achieved_goal): it moves, and its two halves stay consistent (the
    # point env's observation is its achieved goal)
    assert not np.allclose(next_rows["achieved_goal"], rows["achieved_goal"])
    assert np.abs(next_rows["achieved_goal"] - next_rows["observation"]).mean() < 0.2
    # some rollouts start from relabelled goals (imagined_relabel_ratio = HER's 0.8), others from their episode's
    real_goals = buffer.observations["desired_goal"][: buffer.pos, 0]
    starts = buffer._dict_rows(obs_all[:n_rollouts])["desired_goal"]
    own = (starts[:, None, :] == real_goals[None]).all(-1).any(1)
    assert 0.5 < 1 - own.mean() < 0.97
    # the mixed batch: real_ratio HER rows, the rest imagined; every reward is compute_reward's
    batch = buffer.sample(200)
    np.testing.assert_array_equal(
        batch.rewards.numpy().reshape(-1),
        compute_reward(model, batch.next_observations["achieved_goal"].numpy(), batch.observations["desired_goal"].numpy()),
    )


def state(model):
    params = model.get_parameters()
    return {f"{name}.{k}": v for name, sd in params.items() for k, v in sd.items() if isinstance(v, th.Tensor)}


def test_save_load_continue(tmp_path):
    model = tiny_mbpo()
    model.learn(200)
    model.save(tmp_path / "agent")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = MBPO.load(tmp_path / "agent", env=GoalPointReachEnv(**EASY))
    for key, value in state(model).items():
        assert th.equal(value, state(loaded)[key]), key
    obs = {k: np.stack([v.sample() for _ in range(5)]) for k, v in model.observation_space.spaces.items()}
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert isinstance(loaded.replay_buffer, GoalModelAugmentedReplayBuffer)
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.imagined_size == model.replay_buffer.imagined_size > 0
    assert loaded.model_based_state == model.model_based_state
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.num_timesteps == 400 and loaded.model_based_state.n_fits == 4


def test_seeded_runs_are_reproducible():
    a = tiny_mbpo(seed=3).learn(250)  # SB3 seeds the global RNGs at construction: one agent after the other
    b = tiny_mbpo(seed=3).learn(250)
    for key, value in state(a).items():
        assert th.equal(value, state(b)[key]), key
    np.testing.assert_array_equal(a.replay_buffer.imagined.observations, b.replay_buffer.imagined.observations)
    c = tiny_mbpo(seed=4).learn(250)
    assert not th.equal(state(a)["policy.actor.mu.weight"], state(c)["policy.actor.mu.weight"])


def test_blocks_on_td3():
    env = GoalPointReachEnv(**EASY)
    td3 = TD3(
        "MultiInputPolicy",
        env,
        buffer_size=2_000,
        learning_starts=60,
        batch_size=32,
        policy_kwargs=dict(net_arch=[16]),
        replay_buffer_class=GoalModelAugmentedReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future", real_ratio=0.5),
        seed=0,
    )
    td3.dynamics_model = make_goal_dynamics_model(
        env.observation_space, env.action_space, n_members=2, n_elites=1, hidden_sizes=(16,)
    )
    td3.learn(
        200,
        callback=[
            ModelLearningCallback(model_train_freq=100, fit_kwargs=dict(max_epochs=2)),
            GoalImaginationCallback(rollouts_per_step=2, epoch_length=100),
        ],
    )
    assert td3.replay_buffer.imagined_size == 2 * 100
    with pytest.raises(TypeError, match="GoalImaginationCallback"):
        td3.learn(
            100,
            callback=[ModelLearningCallback(model_train_freq=1), ImaginationCallback(rollouts_per_step=1)],
            reset_num_timesteps=False,
        )


class NoRewardGoalEnv(GoalPointReachEnv):
    compute_reward = None  # type: ignore[assignment]


class ScalarRewardGoalEnv(GoalPointReachEnv):
    def compute_reward(self, achieved_goal, desired_goal, info):
        return float(np.linalg.norm(achieved_goal - desired_goal) < 0.1)  # not vectorised


class MissingKeyEnv(gym.Env):
    def __init__(self):
        box = spaces.Box(-1, 1, (2,), np.float32)
        self.observation_space = spaces.Dict({"observation": box, "desired_goal": box})
        self.action_space = box


class PlainDictEnv(MissingKeyEnv):
    def __init__(self):
        super().__init__()
        box = spaces.Box(-1, 1, (2,), np.float32)
        self.observation_space = spaces.Dict({"position": box, "velocity": box})


@pytest.mark.parametrize(
    "make, policy, kwargs, message",
    [
        (NoRewardGoalEnv, "MultiInputPolicy", {}, "no compute_reward"),
        (ScalarRewardGoalEnv, "MultiInputPolicy", {}, "must be vectorised"),
        (MissingKeyEnv, "MultiInputPolicy", {}, r"lacks \['achieved_goal'\]"),
        (GoalPointReachEnv, "MlpPolicy", {}, 'pass "MultiInputPolicy"'),
        (GoalPointReachEnv, "MultiInputPolicy", dict(n_steps=3), "n_steps must be 1"),
        (GoalPointReachEnv, "MultiInputPolicy", dict(replay_buffer_class=ReplayBuffer), "replay_buffer_class=HerReplayBuffer"),
        (PlainDictEnv, "MultiInputPolicy", {}, "FlattenDictObservation"),  # other Dicts: the flat path's message
        (lambda: gym.make("Pendulum-v1"), "MlpPolicy", dict(replay_buffer_class=HerReplayBuffer), "needs a goal env"),
    ],
)
def test_one_clear_error_line(make, policy, kwargs, message):
    with pytest.raises(ValueError, match=message) as err:
        MBPO(policy, make(), buffer_size=100, **kwargs)
    assert "\n" not in str(err.value)


def test_goal_rejects_reward_and_termination_functions():
    with pytest.raises(ValueError, match="remove termination_fn"):
        MBPO(
            "MultiInputPolicy",
            GoalPointReachEnv(),
            buffer_size=100,
            termination_fn=lambda o, a, n: th.zeros(len(o), dtype=th.bool),
        )


def success_rate(predict, n_episodes=50, seed=1_000):
    env = GoalPointReachEnv(**EASY)
    successes = 0
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(predict(obs))
            done = terminated or truncated
        successes += info["is_success"]
    return successes / n_episodes


def test_mbpo_her_learns_goal_point_reach():
    """MBPO + HER reaches sparse-reward goals within 1,000 env steps; a random policy almost never does."""
    model = MBPO(
        "MultiInputPolicy",
        GoalPointReachEnv(**EASY),
        buffer_size=10_000,
        learning_starts=200,
        gradient_steps=2,
        batch_size=128,
        gamma=0.95,
        learning_rate=1e-3,
        policy_kwargs=dict(net_arch=[64, 64]),
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(64, 64)),
        model_fit_kwargs=dict(min_steps=100, max_epochs=20),
        model_train_freq=200,
        rollouts_per_step=20,
        real_ratio=0.5,
        seed=0,
    )
    model.learn(1_000)
    rng = np.random.default_rng(0)
    random_rate = success_rate(lambda obs: rng.uniform(-1, 1, 2))
    learned_rate = success_rate(lambda obs: model.predict(obs, deterministic=True)[0])
    assert random_rate <= 0.1 and learned_rate >= 0.5, (random_rate, learned_rate)


def test_fetch_reach_smoke():
    pytest.importorskip("gymnasium_robotics")
    try:
        env = gym.make("FetchReach-v4")
    except Exception as err:  # noqa: BLE001 - mujoco >= 3.17 cannot build the Fetch models (see the robotics extra)
        pytest.skip(f"FetchReach-v4 cannot be built here ({type(err).__name__}: {err}); use mujoco 3.3.7")
    model = MBPO("MultiInputPolicy", env, seed=0, **{**TINY, "learning_starts": 100})
    model.learn(300)  # fits at 100, 200 and 300 steps
    assert model.model_based_state.n_fits == 3 and model.replay_buffer.imagined_size > 0
    assert model.dynamics_model.obs_dim == 10 + 3
