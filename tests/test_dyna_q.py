"""Tests of tabular Dyna (DynaQ, Dyna-Q+, prioritized sweeping, stochastic model) and the Sutton & Barto mazes."""

import csv
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_mbrl
from sb3_mbrl import DynaQ
from sb3_mbrl.common.envs import BlockingMaze, DynaMaze, ShortcutMaze, register_mazes
from sb3_mbrl.dyna_q import PriorityQueue, TabularModel, TabularQPolicy

UP, DOWN, RIGHT, LEFT = range(4)


def greedy_path_length(maze, q_table: np.ndarray, limit: int = 200) -> int:
    """Steps the greedy policy (lowest index on ties) takes from start to goal in the maze as it is now."""
    position = maze.start
    for n_steps in range(limit):
        if position == maze.goal:
            return n_steps
        position = maze.next_position(position, int(np.argmax(q_table[maze.to_state(position)])))
    return limit


def episode_lengths(n_planning_steps: int, n_episodes: int, seed: int, **kwargs) -> list[int]:
    model = DynaQ(env=DynaMaze(), n_planning_steps=n_planning_steps, seed=seed, **kwargs)
    model.learn(10**6, callback=StopTrainingOnMaxEpisodes(n_episodes))
    return [int(info["l"]) for info in model.ep_info_buffer]


class StopAtOptimalPath(BaseCallback):
    """Stops training as soon as the greedy path is optimal and records the number of Q-updates made by then."""

    def __init__(self, maze):
        super().__init__()
        self.maze = maze
        self.optimal_length = maze.shortest_path_length()
        self.n_updates_at_optimal: int | None = None

    def _on_step(self) -> bool:
        if greedy_path_length(self.maze, self.model.q_table, limit=self.optimal_length + 1) <= self.optimal_length:
            self.n_updates_at_optimal = self.model._n_updates
            return False
        return True


# ----------------------------------------------------------------------------------------------------------------
# Mazes


@pytest.mark.parametrize("maze_cls", [DynaMaze, BlockingMaze, ShortcutMaze])
def test_mazes_pass_check_env(maze_cls):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(maze_cls())


def test_maze_layouts_and_shortest_paths():
    maze = DynaMaze()
    assert (maze.n_rows, maze.n_cols, maze.start, maze.goal) == (6, 9, (2, 0), (0, 8))
    assert maze.walls.sum() == 7
    assert maze.shortest_path_length() == 14
    for maze_cls, before, after in ((BlockingMaze, 10, 16), (ShortcutMaze, 16, 10)):
        maze = maze_cls()
        assert (maze.start, maze.goal) == ((5, 3), (0, 8))
        assert maze.shortest_path_length() == before
        maze.total_steps = maze.change_step
        assert maze.shortest_path_length() == after


def test_maze_dynamics_rewards_and_render():
    maze = DynaMaze(render_mode="ansi")
    obs, _ = maze.reset()
    assert obs == maze.to_state((2, 0))
    # Off the grid and into a wall: the agent stays
    assert maze.step(LEFT)[:4] == (obs, 0.0, False, False)
    maze.step(RIGHT)
    assert maze.step(RIGHT)[0] == maze.to_state((2, 1))
    text = maze.render()
    assert text.splitlines()[2] == "SA#....#."
    # Walk the optimal path: reward 1 and termination at the goal only
    maze.reset()
    path = [DOWN, DOWN, RIGHT, RIGHT, RIGHT, RIGHT, UP, RIGHT, RIGHT, RIGHT, RIGHT, UP, UP, UP]
    for action in path[:-1]:
        assert maze.step(action)[1:3] == (0.0, False)
    obs, reward, terminated, truncated, _ = maze.step(path[-1])
    assert (obs, reward, terminated, truncated) == (maze.to_state(maze.goal), 1.0, True, False)
    image = DynaMaze(render_mode="rgb_array")
    image.reset()
    frame = image.render()
    assert frame.shape == (6 * 16, 9 * 16, 3) and frame.dtype == np.uint8
    assert tuple(frame[2 * 16 + 8, 8]) == (230, 60, 60)  # the agent on the start cell
    with pytest.raises(ValueError, match="render_mode"):
        DynaMaze(render_mode="video")


def test_changing_maze_counts_steps_across_resets():
    maze = BlockingMaze(change_step=5)
    maze.reset()
    below_opening = maze.to_state((4, 8))
    for _ in range(3):
        maze.step(LEFT)
    maze.reset()  # keeps the step counter
    assert maze.total_steps == 3 and not maze.changed
    maze.step(LEFT)
    maze.step(LEFT)
    assert maze.total_steps == 5 and maze.changed
    assert maze.render().splitlines()[3] == ".########"
    # The right-hand opening is closed now
    maze._position = (4, 8)
    assert maze.step(UP)[0] == below_opening


def test_maze_registration():
    register_mazes()  # a second call (the first ran on import) must not fail
    for env_id, maze_cls in (
        ("sb3_mbrl/DynaMaze-v0", DynaMaze),
        ("sb3_mbrl/BlockingMaze-v0", BlockingMaze),
        ("sb3_mbrl/ShortcutMaze-v0", ShortcutMaze),
    ):
        env = gym.make(env_id)
        assert isinstance(env.unwrapped, maze_cls)
        assert env.spec.max_episode_steps is None
    assert gym.make("sb3_mbrl/BlockingMaze-v0", change_step=7).unwrapped.change_step == 7


# ----------------------------------------------------------------------------------------------------------------
# Learning: the book's experiments, small


def test_planning_speeds_up_learning_on_dyna_maze():
    """Figure 8.2: with n=50 the agent walks near-optimal paths by episode 5; without planning it does not."""
    lengths_50 = np.array([episode_lengths(50, 5, seed) for seed in range(10)])
    lengths_0 = np.array([episode_lengths(0, 5, seed) for seed in range(10)])
    assert lengths_50[:, 4].mean() <= 20
    assert lengths_0[:, 4].mean() >= 3 * lengths_50[:, 4].mean()
    # Episodes 2 to 5 together, a less noisy view of the same thing
    assert lengths_0[:, 1:].sum() >= 5 * lengths_50[:, 1:].sum()


def test_update_counts():
    model = DynaQ(env=DynaMaze(), n_planning_steps=7, seed=0)
    model.learn(300)
    assert model._n_planning_updates == 300 * 7
    assert model._n_updates == 300 * 8
    assert model.dyna_model.time == 300


def test_prioritized_sweeping_needs_fewer_updates():
    """Section 8.4: prioritized sweeping finds the optimal path with far fewer Q-updates (real and simulated)."""
    updates = {}
    for mode in ("uniform", "prioritized"):
        updates[mode] = []
        for seed in range(4):
            model = DynaQ(env=DynaMaze(), learning_rate=0.5, n_planning_steps=5, planning_mode=mode, seed=seed)
            callback = StopAtOptimalPath(DynaMaze())
            model.learn(30_000, callback=callback)
            assert callback.n_updates_at_optimal is not None, f"{mode} did not find the optimal path"
            updates[mode].append(callback.n_updates_at_optimal)
    assert np.median(updates["prioritized"]) * 3 < np.median(updates["uniform"])
    assert np.mean(updates["prioritized"]) * 3 < np.mean(updates["uniform"])


def test_prioritized_sweeping_makes_no_update_without_priority():
    # Before the goal is first reached every TD error is 0: nothing is queued and no update is made
    model = DynaQ(env=DynaMaze(), planning_mode="prioritized", n_planning_steps=5, seed=0)
    model.learn(10)
    assert model._n_updates == 0 and len(model.priority_queue) == 0
    assert np.all(model.q_table == 0.0)


def test_dyna_q_plus_plans_untried_actions():
    for kappa in (0.0, 1e-3):
        model = DynaQ(env=DynaMaze(), n_planning_steps=20, kappa=kappa, exploration_initial_eps=0.0, seed=0)
        model.learn(1)
        start = model.dyna_model.observed_states[0]
        tried = model.dyna_model.tried_actions[start, : model.dyna_model.n_tried[start]]
        untried = [a for a in range(4) if a not in tried]
        if kappa == 0.0:
            assert np.all(model.q_table == 0.0)
        else:
            # Untried actions of the start state get the bonus kappa * sqrt(tau) with tau = 1
            assert np.all(model.q_table[start, untried] > 0.0)


def post_change_reward(kappa: float, seed: int) -> tuple[int, DynaQ, ShortcutMaze]:
    maze = ShortcutMaze(change_step=3000)
    model = DynaQ(env=maze, learning_rate=1.0, n_planning_steps=10, kappa=kappa, seed=seed)
    model.learn(3000)
    episodes_before = model._episode_num
    model.learn(3000, reset_num_timesteps=False)
    # One reward of 1 per episode
    return model._episode_num - episodes_before, model, maze


def test_dyna_q_plus_finds_the_shortcut():
    """Figure 8.5: Dyna-Q+ finds the shortcut that opens at step 3000, Dyna-Q keeps the long path."""
    rewards_q, rewards_plus = [], []
    shortcut_state, above_shortcut = None, None
    for seed in range(3):
        reward_q, model_q, maze = post_change_reward(0.0, seed)
        reward_plus, model_plus, _ = post_change_reward(1e-3, seed)
        rewards_q.append(reward_q)
        rewards_plus.append(reward_plus)
        shortcut_state, above_shortcut = maze.to_state((4, 8)), maze.to_state((3, 8))
        # Dyna-Q's greedy path still goes round the left end of the barrier
        assert greedy_path_length(maze, model_q.q_table) == 16
        # Dyna-Q+'s model has seen the new opening
        assert model_plus.dyna_model.next_states[shortcut_state, UP] == above_shortcut
    assert min(rewards_plus) > max(rewards_q) + 20
    assert np.mean(rewards_plus) > 1.2 * np.mean(rewards_q)


@pytest.mark.slow
def test_dyna_q_plus_adapts_faster_on_blocking_maze():
    """Figure 8.4: after the right-hand path is blocked, Dyna-Q+ collects more reward than Dyna-Q."""
    rewards = {}
    for kappa in (0.0, 1e-4):
        rewards[kappa] = []
        for seed in range(5):
            model = DynaQ(env=BlockingMaze(change_step=1000), learning_rate=1.0, n_planning_steps=10, kappa=kappa, seed=seed)
            model.learn(1000)
            before = model._episode_num
            model.learn(2000, reset_num_timesteps=False)
            rewards[kappa].append(model._episode_num - before)
    assert np.mean(rewards[1e-4]) > 1.3 * np.mean(rewards[0.0])


def greedy_success_rate(model: DynaQ | None, n_episodes: int, seed: int) -> float:
    env = gym.make("FrozenLake-v1", is_slippery=True)
    rng = np.random.default_rng(seed)
    successes = 0
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            if model is None:
                action = int(rng.integers(4))
            else:
                action = int(model.predict(obs, deterministic=True)[0])
            obs, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        successes += reward > 0
    return successes / n_episodes


def test_stochastic_model_learns_frozen_lake():
    env = gym.make("FrozenLake-v1", is_slippery=True)
    model = DynaQ(env=env, n_planning_steps=10, model_type="stochastic", gamma=0.99, seed=0)
    model.learn(5000)
    success = greedy_success_rate(model, 200, seed=1000)
    random_success = greedy_success_rate(None, 200, seed=1000)
    # The optimal policy succeeds about 74% of the time (100-step limit), a random one about 1.5%
    assert random_success < 0.1
    assert success > 0.4
    # The empirical model is close to the true slippery dynamics: 1/3 for each of the three possible moves
    counts = model.dyna_model.transition_counts
    visited = model.dyna_model.visit_counts >= 100
    probs = counts[visited] / counts[visited].sum(axis=1, keepdims=True)
    true_probs = np.zeros_like(probs)
    true_p = env.unwrapped.P
    for row, (state, action) in enumerate(zip(*np.nonzero(visited), strict=True)):
        for prob, next_state, _, _ in true_p[state][action]:
            true_probs[row, next_state] += prob
    assert np.abs(probs - true_probs).max() < 0.25
    assert np.abs(probs - true_probs).mean() < 0.05


# ----------------------------------------------------------------------------------------------------------------
# Model and queue


def predict_one(model: TabularModel, state: int, action: int, u_next: float = 0.5) -> tuple[float, int, float]:
    rewards, next_states, continue_probs = model.predict(np.array([state]), np.array([action]), np.array([u_next]))
    return float(rewards[0]), int(next_states[0]), float(continue_probs[0])


@pytest.mark.parametrize("stochastic", [False, True])
def test_model_bookkeeping(stochastic):
    model = TabularModel(5, 2, stochastic=stochastic)
    model.update(0, 1, 0.5, 3, False)
    assert predict_one(model, 0, 1, 0.7) == (0.5, 3, 1.0)
    assert list(model.predecessors[3]) == [(0, 1)]
    # Never tried: back to the same state with reward 0 (Dyna-Q+'s initial model)
    assert predict_one(model, 2, 0) == (0.0, 2, 1.0)
    assert predict_one(model, 0, 0) == (0.0, 0, 1.0)
    model.update(0, 1, 2.0, 4, True)
    model.update(1, 0, 1.0, 4, False)
    assert model.observed_states == [0, 1] and list(model.tried_actions[0, : model.n_tried[0]]) == [1]
    assert (model.time, model.last_visit[0, 1], model.last_visit[1, 0], model.n_observed_pairs) == (3, 2, 3, 2)
    states, actions = model.sample_pairs(np.array([0.1, 0.9, 0.9]), np.array([0.2, 0.2, 0.99]))
    assert states.tolist() == [0, 1, 1] and actions.tolist() == [1, 0, 0]
    states, actions = model.sample_pairs(np.array([0.1, 0.1]), np.array([0.2, 0.99]), include_untried=True)
    assert states.tolist() == [0, 0] and actions.tolist() == [0, 1]
    if not stochastic:
        # The deterministic model keeps the last outcome and forgets the pair's old next state
        assert predict_one(model, 0, 1) == (2.0, 4, 0.0)
        assert list(model.predecessors[3]) == [] and list(model.predecessors[4]) == [(0, 1), (1, 0)]
    else:
        # Counts never forget: both outcomes stay, each with its own reward and termination
        assert predict_one(model, 0, 1, 0.25) == (0.5, 3, 1.0)
        assert predict_one(model, 0, 1, 0.75) == (2.0, 4, 0.0)
        assert list(model.predecessors[3]) == [(0, 1)] and list(model.predecessors[4]) == [(0, 1), (1, 0)]


def test_stochastic_model_samples_by_frequency():
    model = TabularModel(4, 1, stochastic=True)
    outcomes = [(1, 1.0, False)] * 6 + [(2, 0.0, True)] * 3 + [(3, 5.0, False), (3, 7.0, True)]
    for next_state, reward, terminated in outcomes:
        model.update(0, 0, reward, next_state, terminated)
    probs, rewards, next_states, continue_probs = model.outcomes(0, 0)
    np.testing.assert_allclose(probs, [6 / 11, 3 / 11, 2 / 11])
    np.testing.assert_allclose(rewards, [1.0, 0.0, 6.0])
    np.testing.assert_array_equal(next_states, [1, 2, 3])
    np.testing.assert_allclose(continue_probs, [1.0, 0.0, 0.5])
    n_samples = 11_000
    u_next = (np.arange(n_samples) + 0.5) / n_samples
    sampled_rewards, sampled_states, sampled_continue = model.predict(np.zeros(n_samples), np.zeros(n_samples), u_next)
    np.testing.assert_allclose(np.bincount(sampled_states, minlength=4)[1:] / n_samples, probs)
    np.testing.assert_array_equal(np.unique(sampled_rewards[sampled_states == 3]), [6.0])
    np.testing.assert_array_equal(np.unique(sampled_continue[sampled_states == 2]), [0.0])
    # With random numbers too
    _, random_states, _ = model.predict(np.zeros(n_samples), np.zeros(n_samples), np.random.default_rng(0).random(n_samples))
    np.testing.assert_allclose(np.bincount(random_states, minlength=4)[1:] / n_samples, probs, atol=0.02)


def test_priority_queue():
    queue = PriorityQueue()
    queue.push("a", 1.0)
    queue.push("b", 3.0)
    queue.push("c", 2.0)
    queue.push("a", 0.5)  # lower: ignored
    queue.push("c", 4.0)  # higher: replaces
    queue.push("d", 3.0)  # tie with b: b was pushed first
    assert len(queue) == 4 and "a" in queue
    assert [queue.pop() for _ in range(4)] == [("c", 4.0), ("b", 3.0), ("d", 3.0), ("a", 1.0)]
    assert len(queue) == 0
    with pytest.raises(IndexError):
        queue.pop()
    queue.push("a", 1.0)
    queue.clear()
    assert len(queue) == 0


# ----------------------------------------------------------------------------------------------------------------
# SB3 surface


def test_truncated_episodes_are_not_terminal():
    env = gym.make("sb3_mbrl/DynaMaze-v0", max_episode_steps=20)
    # Optimistic initial values explore systematically, so the goal is found despite the 20-step limit
    model = DynaQ(env=env, learning_rate=1.0, gamma=0.9, n_planning_steps=5, policy_kwargs=dict(initial_q_value=1.0), seed=0)
    model.learn(3000)
    maze = env.unwrapped
    truncated = [info for info in model.ep_info_buffer if info["r"] == 0.0]
    assert len(truncated) > 0 and model._episode_num >= 3000 // 20
    # Only the transitions into the goal are terminal, not the last ones of truncated episodes
    terminal_pairs = np.argwhere(model.dyna_model.terminals)
    assert len(terminal_pairs) > 0
    assert all(model.dyna_model.next_states[s, a] == maze.to_state(maze.goal) for s, a in terminal_pairs)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(n_planning_steps=5),
        dict(n_planning_steps=5, kappa=1e-3),
        dict(n_planning_steps=5, planning_mode="prioritized"),
        dict(n_planning_steps=5, model_type="stochastic"),
    ],
)
def test_save_load_round_trip(tmp_path, kwargs):
    model = DynaQ(env=DynaMaze(), seed=3, **kwargs)
    model.learn(1500)
    path = tmp_path / "dyna_q.zip"
    model.save(path)
    loaded = DynaQ.load(path, env=DynaMaze())

    np.testing.assert_array_equal(loaded.q_table, model.q_table)
    assert loaded.q_table.any()
    states = np.arange(model.observation_space.n)
    np.testing.assert_array_equal(loaded.predict(states, deterministic=True)[0], model.predict(states, deterministic=True)[0])
    for name in ("visit_counts", "last_visit", "next_states", "rewards", "terminals", "tried_actions", "n_tried"):
        np.testing.assert_array_equal(getattr(loaded.dyna_model, name), getattr(model.dyna_model, name))
    assert loaded.dyna_model.time == model.dyna_model.time == 1500
    assert loaded.dyna_model.predecessors == model.dyna_model.predecessors
    assert loaded.dyna_model.observed_states == model.dyna_model.observed_states
    if model.dyna_model.stochastic:
        np.testing.assert_array_equal(loaded.dyna_model.transition_counts, model.dyna_model.transition_counts)
    if model.priority_queue is not None:
        assert loaded.priority_queue._priorities == model.priority_queue._priorities
    assert (loaded._n_updates, loaded.kappa, loaded.planning_mode) == (model._n_updates, model.kappa, model.planning_mode)

    # Both continue from a fresh maze: the model, the queue and the generator survived, so they learn identically
    model.set_env(DynaMaze())
    model.learn(500, reset_num_timesteps=False)
    loaded.learn(500, reset_num_timesteps=False)
    assert loaded.num_timesteps == 2000 and loaded.dyna_model.time == 2000
    np.testing.assert_array_equal(loaded.q_table, model.q_table)

    # The policy alone also round-trips
    model.policy.save(tmp_path / "policy.pth")
    policy = TabularQPolicy.load(tmp_path / "policy.pth")
    np.testing.assert_array_equal(policy.q_table.numpy(), model.q_table)


def test_same_seed_same_run():
    def run(seed: int) -> tuple[np.ndarray, list[int]]:
        model = DynaQ(env=DynaMaze(), n_planning_steps=5, seed=seed)
        model.learn(2000)
        return model.q_table.copy(), [info["l"] for info in model.ep_info_buffer]

    q_a, lengths_a = run(1)
    q_b, lengths_b = run(1)
    np.testing.assert_array_equal(q_a, q_b)
    assert lengths_a == lengths_b
    q_c, lengths_c = run(2)
    assert lengths_c != lengths_a


def test_evaluation_does_not_change_training():
    def run(evaluate: bool) -> np.ndarray:
        eval_env = Monitor(gym.make("sb3_mbrl/DynaMaze-v0", max_episode_steps=50))
        callback = EvalCallback(eval_env, eval_freq=300, n_eval_episodes=2, deterministic=False) if evaluate else None
        model = DynaQ(env=DynaMaze(), n_planning_steps=5, seed=4)
        model.learn(1500, callback=callback)
        return model.q_table.copy()

    np.testing.assert_array_equal(run(True), run(False))


def test_bad_spaces_and_arguments_raise():
    with pytest.raises(ValueError, match="Discrete observation and action spaces.*DynaDQN"):
        DynaQ(env="CartPole-v1")
    with pytest.raises(ValueError, match="Discrete observation and action spaces"):
        DynaQ(env="MountainCarContinuous-v0")

    class BoxActionMaze(DynaMaze):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Box(-1.0, 1.0, (1,))

    with pytest.raises(ValueError, match="action space is Box"):
        DynaQ(env=BoxActionMaze())
    with pytest.raises(ValueError, match="single environment"):
        DynaQ(env=DummyVecEnv([DynaMaze, DynaMaze]))
    with pytest.raises(ValueError, match="planning_mode='uniform'"):
        DynaQ(env=DynaMaze(), kappa=1e-3, planning_mode="prioritized")
    with pytest.raises(ValueError, match="planning_mode must be"):
        DynaQ(env=DynaMaze(), planning_mode="sweeping")
    with pytest.raises(ValueError, match="model_type must be"):
        DynaQ(env=DynaMaze(), model_type="gaussian")
    with pytest.raises(ValueError, match="n_planning_steps"):
        DynaQ(env=DynaMaze(), n_planning_steps=-1)
    with pytest.raises(ValueError, match="n_planning_steps must be >= 1"):
        DynaQ(env=DynaMaze(), n_planning_steps=0, planning_mode="prioritized")
    with pytest.raises(ValueError, match="needs an environment"):
        DynaQ()
    with pytest.raises(ValueError, match="Discrete observation space"):
        TabularQPolicy(spaces.Box(0.0, 1.0, (2,)), spaces.Discrete(2))


def test_predict_and_evaluate_policy():
    model = DynaQ("TabularQPolicy", "sb3_mbrl/DynaMaze-v0", learning_rate=0.5, n_planning_steps=20, seed=0)
    model.learn(4000)
    eval_env = Monitor(gym.make("sb3_mbrl/DynaMaze-v0", max_episode_steps=100))
    rewards, lengths = evaluate_policy(model, eval_env, n_eval_episodes=3, deterministic=True, return_episode_rewards=True)
    assert rewards == [1.0, 1.0, 1.0] and lengths == [14, 14, 14]

    states = np.arange(model.observation_space.n)
    actions, state = model.predict(states, deterministic=True)
    assert state is None and actions.shape == states.shape
    np.testing.assert_array_equal(actions, model.q_table.argmax(axis=1))
    single, _ = model.predict(int(states[5]), deterministic=True)
    assert single.shape == () and single == actions[5]
    # Epsilon-greedy prediction: some random actions with exploration_rate = 1
    model.exploration_rate = 1.0
    random_actions, _ = model.predict(np.full(200, 18), deterministic=False)
    assert set(random_actions.tolist()) == {0, 1, 2, 3}
    model.exploration_rate = 0.0
    # Greedy with random tie-breaking: an unvisited goal state has four equal values
    goal = DynaMaze().to_state((0, 8))
    tie_actions, _ = model.predict(np.full(200, goal), deterministic=False)
    assert set(tie_actions.tolist()) == {0, 1, 2, 3}


def test_callbacks_progress_bar_and_logger(tmp_path):
    class StopAt(BaseCallback):
        def __init__(self, n_steps: int):
            super().__init__()
            self.n_steps = n_steps
            self.n_calls_seen = 0

        def _on_step(self) -> bool:
            self.n_calls_seen += 1
            return self.num_timesteps < self.n_steps

    model = DynaQ(env=DynaMaze(), n_planning_steps=5, seed=0)
    stop = StopAt(37)
    model.learn(1000, callback=stop)
    assert model.num_timesteps == 37 and stop.n_calls_seen == 37
    # The 37th transition was not learned from (SB3's order: on_step before training)
    assert model.dyna_model.time == 36

    eval_env = Monitor(gym.make("sb3_mbrl/DynaMaze-v0", max_episode_steps=100))
    eval_callback = EvalCallback(eval_env, eval_freq=500, n_eval_episodes=2, log_path=str(tmp_path))
    model = DynaQ(env=DynaMaze(), n_planning_steps=5, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(2000, callback=eval_callback, log_interval=1, progress_bar=True)
    assert len(eval_callback.evaluations_results) == 4
    assert eval_callback.best_mean_reward > 0.0
    with open(tmp_path / "progress.csv") as file:
        rows = list(csv.DictReader(file))
    # EvalCallback dumps its own rows too
    rollout_rows = [row for row in rows if row.get("rollout/ep_len_mean")]
    assert len(rollout_rows) == model._episode_num > 0
    last = rollout_rows[-1]
    assert float(last["rollout/ep_len_mean"]) > 0 and float(last["rollout/ep_rew_mean"]) == 1.0
    assert int(last["train/n_planning_updates"]) > 0 and int(last["train/n_observed_pairs"]) > 0
    assert float(last["rollout/exploration_rate"]) == pytest.approx(0.1)


def test_exploration_schedule():
    model = DynaQ(env=DynaMaze(), exploration_initial_eps=1.0, exploration_final_eps=0.0, exploration_fraction=0.5, seed=0)
    model.learn(1000)
    assert model.exploration_rate == 0.0


def test_package_exports():
    assert sb3_mbrl.DynaQ is DynaQ
    assert "DynaQ" in sb3_mbrl.__all__
