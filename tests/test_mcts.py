"""Monte Carlo tree search: hand-checked trees, the known simulator, the learned-model simulator and MCTSPolicy."""

from __future__ import annotations

import math
import threading
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mbrl import MCTSPolicy
from sb3_mbrl.common.envs.mazes import GridMaze
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.common.planning import (
    MCTS,
    DynamicsModelSimulator,
    EnvSimulator,
    SearchModel,
    find_env_state_spec,
    register_env_state,
)
from sb3_mbrl.common.tasks import cartpole_termination


class TableModel:
    """A deterministic toy: ``transitions[state][action] = (next_state, reward, terminated)``; the root is the observation."""

    def __init__(self, transitions: dict[str, dict[int, tuple[str, float, bool]]]) -> None:
        self.transitions = transitions
        self.steps: list[tuple[str, int]] = []

    def root(self, observation: Any) -> Any:
        return observation

    def step(self, state: str, action: int) -> tuple[str, float, bool]:
        self.steps.append((state, action))
        return self.transitions[state][action]

    def observation(self, state: str) -> str:
        return state


# one step, two arms: reward 1 and 0
BANDIT = {"s": {0: ("a", 1.0, True), 1: ("b", 0.0, True)}}
# two steps: left (reward 0) then left again (reward 1) is best (0.9 with gamma = 0.9); right pays 0.5 at once, then 0
TWO_STEP = {
    "s": {0: ("L", 0.0, False), 1: ("R", 0.5, False)},
    "L": {0: ("LL", 1.0, True), 1: ("LR", 0.0, True)},
    "R": {0: ("RL", 0.0, True), 1: ("RR", 0.0, True)},
}
DISCRETE2 = spaces.Discrete(2)


def search(transitions: dict, n_simulations: int, **kwargs: Any):
    mcts = MCTS(TableModel(transitions), DISCRETE2, n_simulations=n_simulations, rollout_depth=0, seed=0, **kwargs)
    return mcts.search("s")


def test_model_protocol():
    assert isinstance(TableModel(BANDIT), SearchModel)
    assert isinstance(EnvSimulator(gym.make("CartPole-v1")), SearchModel)


def test_ucb1_bandit_by_hand():
    # UCB1 with c = sqrt(2), N = sum of the arms' visits, Q in [0, 1] (min-max normalisation leaves it unchanged):
    # sims 1, 2: the untried arms in index order; sim 3: N = 2, 1 + sqrt(2 ln 2 / 1) = 2.18 > 0 + sqrt(2 ln 2) = 1.18;
    # sim 4: 1 + sqrt(2 ln 3 / 2) = 2.05 > sqrt(2 ln 3) = 1.48; sim 5: 1.96 > 1.67; sim 6: 1 + sqrt(2 ln 5 / 4) = 1.90
    # > sqrt(2 ln 5) = 1.79; sim 7: 1 + sqrt(2 ln 6 / 5) = 1.85 < sqrt(2 ln 6) = 1.89: the bad arm again
    expected = {1: [1, 0], 2: [1, 1], 3: [2, 1], 4: [3, 1], 5: [4, 1], 6: [5, 1], 7: [5, 2]}
    for n_simulations, counts in expected.items():
        result = search(BANDIT, n_simulations)
        assert result.visit_counts.tolist() == counts, n_simulations
    assert result.action == 0
    assert result.root_value == pytest.approx(5 / 7, abs=1e-12)
    assert result.q_values.tolist() == [1.0, 0.0]
    assert result.visit_policy.tolist() == pytest.approx([5 / 7, 2 / 7])
    assert result.stats["visit_entropy"] == pytest.approx(-(5 / 7) * math.log(5 / 7) - (2 / 7) * math.log(2 / 7))
    assert result.stats["max_depth"] == 1.0 and result.stats["model_steps"] == 2.0  # terminal leaves are not stepped again


def test_ucb1_two_step_by_hand():
    # gamma 0.9, c_uct 1, no rollouts (a new node is worth 0). Sim 1: left (untried first), sim 2: right; the Q values
    # are then 0 and 0.5, normalised to 0 and 1, so right wins: sim 3 takes right -> RL (both untried), sim 4 right ->
    # RR, sim 5 right -> RL again (a tie at R: both children Q = 0 -> the lower index). Each right simulation backs up
    # 0.5 + 0.9 * 0 to the root.
    result = search(TWO_STEP, 5, gamma=0.9, c_uct=1.0)
    assert result.visit_counts.tolist() == [1, 4]
    right = result.root.children[1]
    assert {a: c.visit_count for a, c in right.children.items()} == {0: 2, 1: 1}
    assert right.value == 0.0 and result.q_values[1] == 0.5
    assert result.root_value == pytest.approx(2.0 / 5, abs=1e-12)
    # the root keeps preferring right until sim 11: N = (1, 9), sqrt(ln 10 / 1) = 1.517 > 1 + sqrt(ln 10 / 9) = 1.506.
    # Left -> LL pays 1: V(L) = (0 + 1) / 2, Q(left) = 0 + 0.9 * 0.5 = 0.45, and the root gets 0 + 0.9 * 1 = 0.9
    result = search(TWO_STEP, 10, gamma=0.9, c_uct=1.0)
    assert result.visit_counts.tolist() == [1, 9]
    assert result.root_value == pytest.approx(4.5 / 10, abs=1e-12)
    result = search(TWO_STEP, 11, gamma=0.9, c_uct=1.0)
    assert result.visit_counts.tolist() == [2, 9]
    assert result.q_values.tolist() == pytest.approx([0.45, 0.5], abs=1e-12)
    assert result.root_value == pytest.approx(5.4 / 11, abs=1e-12)
    assert result.stats["max_depth"] == 2.0
    # with enough simulations the search finds the better, delayed reward
    result = search(TWO_STEP, 200, gamma=0.9, c_uct=1.0)
    assert result.action == 0 and result.q_values[0] > result.q_values[1]


def test_rollout_and_value_fn_evaluate_new_nodes():
    # one step to "a" (reward 1), then the value function: Q = 1 + gamma * value_fn("a")
    model = TableModel({"s": {0: ("a", 1.0, False), 1: ("b", 0.0, False)}})
    values = {"a": 2.0, "b": 10.0}
    mcts = MCTS(model, DISCRETE2, n_simulations=2, rollout_depth=0, gamma=0.5, value_fn=values.__getitem__, seed=0)
    result = mcts.search("s")
    assert result.q_values.tolist() == [1.0 + 0.5 * 2.0, 0.0 + 0.5 * 10.0]
    # a rollout of 2 steps in a chain of reward-1 steps, discounted: 1 + 0.5 = 1.5, then value_fn * 0.5^2
    chain = TableModel({"s": {0: ("s", 1.0, False), 1: ("s", 1.0, False)}})
    mcts = MCTS(chain, DISCRETE2, n_simulations=1, rollout_depth=2, gamma=0.5, value_fn=lambda obs: 4.0, seed=0)
    result = mcts.search("s")
    assert result.q_values[0] == 1.0 + 0.5 * (1.0 + 0.5 * 1.0 + 0.25 * 4.0)


def test_max_depth_stops_the_expansion():
    result = search(TWO_STEP, 10, gamma=0.9, max_depth=1)
    assert result.stats["max_depth"] == 1.0
    assert all(not child.expanded and not child.children for child in result.root.children.values())
    assert result.stats["model_steps"] == 2.0  # nodes at max_depth are evaluated again, never stepped further


def test_puct_prior_breaks_equal_values():
    equal = {"s": {0: ("a", 1.0, True), 1: ("b", 1.0, True)}}
    # uniform prior (no prior_fn) and equal values: the first visit goes to the lowest index
    result = search(equal, 1, selection="puct")
    assert result.visit_counts.tolist() == [1, 0]
    assert result.root.priors.tolist() == [0.5, 0.5]
    # a prior favouring action 1: it is tried first and visited most
    prior = lambda obs: np.array([0.3, 0.7])  # noqa: E731
    result = search(equal, 1, selection="puct", prior_fn=prior)
    assert result.visit_counts.tolist() == [0, 1]
    result = search(equal, 20, selection="puct", prior_fn=prior)
    assert result.visit_counts[1] > result.visit_counts[0] > 0
    assert result.action == 1
    assert result.root.priors.tolist() == pytest.approx([0.3, 0.7])
    with pytest.raises(ValueError, match="prior_fn must return 2"):
        search(equal, 1, selection="puct", prior_fn=lambda obs: np.array([1.0, -1.0]))


def test_puct_prefers_higher_value():
    result = search(BANDIT, 20, selection="puct")
    assert result.action == 0 and result.visit_counts[0] > result.visit_counts[1]


def test_temperature_zero_picks_most_visited_and_seeded_ties():
    result = search(BANDIT, 7)  # visits (5, 2)
    assert result.action == 0
    # equal arms, 4 simulations: visits (2, 2), the tie is broken by the seeded generator
    equal = {"s": {0: ("a", 1.0, True), 1: ("b", 1.0, True)}}
    actions = []
    for seed in range(12):
        runs = [MCTS(TableModel(equal), DISCRETE2, n_simulations=4, rollout_depth=0, seed=seed).search("s") for _ in "ab"]
        assert runs[0].visit_counts.tolist() == [2, 2]
        assert runs[0].action == runs[1].action  # same seed, same choice
        actions.append(runs[0].action)
    assert set(actions) == {0, 1}
    # temperature 1 samples in proportion to the visits (5, 2): both actions come up
    mcts = MCTS(TableModel(BANDIT), DISCRETE2, n_simulations=7, rollout_depth=0, seed=0)
    sampled = [mcts.search("s", temperature=1.0).action for _ in range(30)]
    assert set(sampled) == {0, 1} and sampled.count(0) > sampled.count(1)


def test_dirichlet_noise_changes_root_priors_only_and_is_seeded():
    def run(seed: int, noise: bool = True):
        mcts = MCTS(
            TableModel(TWO_STEP), DISCRETE2, n_simulations=8, rollout_depth=0, selection="puct", dirichlet_alpha=0.3,
            exploration_fraction=0.25, seed=seed,
        )
        return mcts.search("s", add_exploration_noise=noise).root

    root = run(0)
    assert not np.allclose(root.priors, [0.5, 0.5]) and root.priors.sum() == pytest.approx(1.0)
    # at most (1 - 0.25) * 0.5 + 0.25 and at least (1 - 0.25) * 0.5
    assert ((root.priors >= 0.375) & (root.priors <= 0.625)).all()
    for child in root.children.values():
        assert child.priors.tolist() == [0.5, 0.5]
    assert run(0).priors.tolist() == root.priors.tolist()
    assert run(1).priors.tolist() != root.priors.tolist()
    assert run(0, noise=False).priors.tolist() == [0.5, 0.5]


def test_argument_errors():
    with pytest.raises(ValueError, match="Discrete action space"):
        MCTS(TableModel(BANDIT), spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError, match="Discrete action space.*MPCPolicy"):
        MCTSPolicy(spaces.Box(-1, 1, (4,)), spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError, match="selection"):
        MCTS(TableModel(BANDIT), DISCRETE2, selection="ucb")
    with pytest.raises(ValueError, match="Invalid mcts_kwargs"):
        MCTSPolicy(spaces.Box(-1, 1, (4,)), DISCRETE2, mcts_kwargs=dict(simulations=3))
    with pytest.raises(ValueError, match="must not set 'seed'"):
        MCTSPolicy(spaces.Box(-1, 1, (4,)), DISCRETE2, mcts_kwargs=dict(seed=3))
    with pytest.raises(ValueError, match="no model to search"):
        MCTSPolicy(spaces.Box(-1, 1, (4,)), DISCRETE2).predict(np.zeros(4, dtype=np.float32))


# ---------------------------------------------------------------------------------------------------- known simulator


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1", "MountainCar-v0"])
def test_env_simulator_replays_the_env(env_id):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=3)
    simulator = EnvSimulator(env)
    assert simulator.mode == "attributes"
    root = simulator.root(obs)
    before = np.array(env.unwrapped.state, dtype=np.float64)
    # the same two steps in the simulator (twice, from the same snapshot) and in the env
    for _ in range(2):
        state, reward, _ = simulator.step(root, 0)
        state, _, _ = simulator.step(state, 2 if env_id != "CartPole-v1" else 1)
    assert np.array_equal(np.array(env.unwrapped.state, dtype=np.float64), before)  # the env was not stepped
    env.step(0)
    env_obs, env_reward, *_ = env.step(2 if env_id != "CartPole-v1" else 1)
    assert np.array_equal(simulator.observation(state), env_obs)


def test_env_simulator_deepcopy_fallback_and_unsnapshotable_env():
    class Custom(gym.Env):
        observation_space = spaces.Discrete(10)
        action_space = spaces.Discrete(2)

        def __init__(self):
            self.position = 0

        def reset(self, *, seed=None, options=None):
            self.position = 0
            return self.position, {}

        def step(self, action):
            self.position += 1 if action == 1 else 0
            return self.position, float(action), self.position >= 3, False, {}

    env = Custom()
    env.reset()
    simulator = EnvSimulator(env)
    assert simulator.mode == "deepcopy"
    result = MCTS(simulator, env.action_space, n_simulations=20, rollout_depth=3, seed=0).search(0)
    assert result.action == 1 and env.position == 0

    class Locked(Custom):
        def __init__(self):
            super().__init__()
            self.lock = threading.Lock()

    with pytest.raises(ValueError, match="cannot snapshot the state of Locked.*register_env_state"):
        EnvSimulator(Locked())
    # registered attributes need no deepcopy of the state
    register_env_state(Locked, ["position"], observe=lambda e: e.position)
    try:
        locked = Locked()
        with pytest.raises(ValueError, match="cannot snapshot"):  # the private copy to step is still a deepcopy
            EnvSimulator(locked)
    finally:
        from sb3_mbrl.common.planning.simulators import ENV_STATE_SPECS, _class_key

        del ENV_STATE_SPECS[_class_key(Locked)]
    assert find_env_state_spec(Custom()) is None


def test_env_simulator_refuses_another_envs_observation():
    env, other = gym.make("CartPole-v1"), gym.make("CartPole-v1")
    env.reset(seed=0)
    other_obs, _ = other.reset(seed=1)
    with pytest.raises(ValueError, match="not the state of the env the simulator is bound to"):
        EnvSimulator(env).root(other_obs)


# a GridMaze (the layout format of DynaMaze): the wall blocks the straight way, the shortest path (5 steps) goes round it
SMALL_MAZE = ("S.#G", "....")


def test_reuse_tree_keeps_the_chosen_subtree():
    # TWO_STEP: the search picks left; the next search from "L" starts with the visits the first one gave "L"
    model = TableModel(TWO_STEP)
    mcts = MCTS(model, DISCRETE2, n_simulations=12, rollout_depth=0, gamma=0.9, reuse_tree=True, seed=0)
    first = mcts.search("s")
    assert first.action == 0 and first.stats["reused_visits"] == 0.0
    kept = first.root.children[0]
    kept_visits, kept_children = kept.visit_count, dict(kept.children)
    assert kept_visits > 0 and kept_children
    second = mcts.search("L")
    assert second.root is kept and second.stats["reused_visits"] == float(kept_visits)
    assert second.root.visit_count == kept_visits + 12
    assert all(second.root.children[a] is child for a, child in kept_children.items())  # the same nodes, not copies
    assert second.stats["max_depth"] == 1.0  # depths count from the new root
    # without reuse the same search starts from scratch
    fresh = MCTS(TableModel(TWO_STEP), DISCRETE2, n_simulations=12, rollout_depth=0, gamma=0.9, seed=0).search("L")
    assert fresh.root.visit_count == 12 and fresh.stats["reused_visits"] == 0.0


def test_reuse_tree_starts_again_on_another_observation_or_after_reset():
    mcts = MCTS(TableModel(TWO_STEP), DISCRETE2, n_simulations=12, rollout_depth=0, gamma=0.9, reuse_tree=True, seed=0)
    mcts.search("s")
    other = mcts.search("R")  # not the kept child's observation (a stochastic env, a new episode)
    assert other.stats["reused_visits"] == 0.0 and other.root.visit_count == 12
    mcts.search("s")
    mcts.reset(seed=0)
    assert mcts.search("L").stats["reused_visits"] == 0.0


def test_reuse_tree_expands_kept_nodes_that_were_at_the_depth_limit():
    chain = {
        "s": {0: ("a", 0.0, False), 1: ("a", 0.0, False)},
        "a": {0: ("b", 0.0, False), 1: ("b", 0.0, False)},
        "b": {0: ("c", 1.0, True), 1: ("c", 1.0, True)},
    }
    mcts = MCTS(TableModel(chain), DISCRETE2, n_simulations=6, rollout_depth=0, max_depth=1, reuse_tree=True, seed=0)
    first = mcts.search("s")
    assert not first.root.children[first.action].expanded  # at the limit: evaluated, not expanded
    second = mcts.search("a")
    assert second.root.expanded and second.stats["max_depth"] == 1.0 and second.stats["reused_visits"] > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mcts_solves_a_small_maze_in_the_optimal_number_of_steps(seed):
    maze = GridMaze(SMALL_MAZE)
    env = TimeLimit(maze, max_episode_steps=20)
    obs, _ = env.reset(seed=0)
    simulator = EnvSimulator(env)
    assert simulator.spec is not None and simulator.spec.attributes == ("_position", "total_steps")
    # the reward is 1 at the goal only: the discount makes the shorter path worth more (0.95^4 vs 0.95^6 for a detour)
    mcts = MCTS(simulator, env.action_space, n_simulations=400, rollout_depth=10, gamma=0.95, c_uct=1.0, seed=seed)
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, _ = env.step(mcts.search(obs).action)
        steps += 1
    assert terminated and reward == 1.0
    assert steps == maze.shortest_path_length() == 5
    assert maze.total_steps == 5  # the search stepped its own copy of the maze only


# ---------------------------------------------------------------------------------------------------- learned model


def test_dynamics_model_simulator_uses_the_known_termination():
    obs_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    model = EnsembleDynamicsModel(obs_space, DISCRETE2, n_members=2, n_elites=1, hidden_sizes=(8,), device="cpu")
    simulator = DynamicsModelSimulator(model, "CartPole-v1")
    assert simulator.termination_fn is cartpole_termination and simulator.reward_fn is None
    state = simulator.root(np.zeros(4, dtype=np.float32))
    next_state, reward, terminated = simulator.step(state, 1)
    assert next_state.shape == (1, 4) and isinstance(reward, float) and isinstance(terminated, bool)
    _, _, terminated = simulator.step(simulator.root(np.array([3.0, 0.0, 0.0, 0.0], dtype=np.float32)), 0)
    assert terminated  # |x| > 2.4 whatever the untrained model predicts (it predicts small changes)
    result = MCTS(simulator, DISCRETE2, n_simulations=6, rollout_depth=2, seed=0).search(np.zeros(4, dtype=np.float32))
    assert result.visit_counts.sum() == 6 and result.stats["model_steps"] > 6
    assert simulator.observation(next_state).shape == (4,)


# ---------------------------------------------------------------------------------------------------- policy


def test_policy_balances_cartpole_with_evaluate_policy():
    env = Monitor(gym.make("CartPole-v1", max_episode_steps=200))
    env.reset(seed=0)
    policy = MCTSPolicy(env.observation_space, env.action_space, mcts_kwargs=dict(n_simulations=30, rollout_depth=7))
    policy.set_env(env)
    logger = configure(None, [""])
    policy.set_logger(logger)
    returns, _ = evaluate_policy(policy, env, n_eval_episodes=2, return_episode_rewards=True)
    assert min(returns) >= 150, returns
    assert set(policy.last_search_stats) >= {"root_value", "visit_entropy", "max_depth", "time_ms"}
    assert "mcts/root_value" in logger.name_to_value


def test_policy_same_seed_same_actions():
    def actions(seed: int) -> list[int]:
        env = gym.make("CartPole-v1", max_episode_steps=15)
        obs, _ = env.reset(seed=0)
        policy = MCTSPolicy(
            env.observation_space, env.action_space, model=EnvSimulator(env), seed=seed,
            mcts_kwargs=dict(n_simulations=8, rollout_depth=5, temperature=1.0, selection="puct", dirichlet_alpha=0.3),
        )
        taken = []
        for _ in range(15):
            action, _ = policy.predict(obs, deterministic=False)
            taken.append(int(action))
            obs, _, terminated, truncated, _ = env.step(int(action))
            if terminated or truncated:
                break
        return taken

    assert actions(0) == actions(0)
    assert actions(0) != actions(1)


def test_policy_with_vec_env_binds_one_simulator_per_env():
    vec_env = DummyVecEnv([lambda: gym.make("CartPole-v1", max_episode_steps=5)] * 2)
    vec_env.seed(0)
    obs = vec_env.reset()
    policy = MCTSPolicy(vec_env.observation_space, vec_env.action_space, mcts_kwargs=dict(n_simulations=4, rollout_depth=2))
    policy.set_env(vec_env)
    actions, _ = policy.predict(obs, deterministic=True)
    assert actions.shape == (2,)
    single = MCTSPolicy(vec_env.observation_space, vec_env.action_space, model=EnvSimulator(vec_env.envs[0]))
    with pytest.raises(ValueError, match="bound to one env"):
        single.predict(obs)


def test_policy_with_a_learned_model_is_a_plain_sb3_policy():
    obs_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    model = EnsembleDynamicsModel(obs_space, DISCRETE2, n_members=2, n_elites=1, hidden_sizes=(8,), device="cpu")
    policy = MCTSPolicy(
        obs_space, DISCRETE2, model=DynamicsModelSimulator(model, "CartPole-v1"),
        mcts_kwargs=dict(n_simulations=4, rollout_depth=1),
    )
    actions, _ = policy.predict(np.zeros((3, 4), dtype=np.float32), deterministic=True)  # one model for every row
    assert actions.shape == (3,) and set(actions.tolist()) <= {0, 1}
    assert isinstance(policy(th.zeros(1, 4)), th.Tensor)
