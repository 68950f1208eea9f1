"""PETS with planner="mcts": tree search over the learned ensemble for Discrete actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import Collect
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor

from sb3_mbrl import PETS, MPCPolicy
from sb3_mbrl.common.models import EnsembleDynamicsModel
from sb3_mbrl.common.planning import MCTS, DynamicsModelSimulator
from sb3_mbrl.common.tasks import cartpole_termination
from sb3_mbrl.pets.policies import MCTS_STATS, PLANNER_DEFAULT_KWARGS

# Tiny settings: every test below but the learning check runs in a few seconds on one core.
TINY = dict(
    planner="mcts",
    model_kwargs=dict(n_members=2, n_elites=2, hidden_sizes=(16,)),
    model_fit_kwargs=dict(max_epochs=3),
    planner_kwargs=dict(n_simulations=6, rollout_depth=3, n_rollouts=2),
    learning_starts=40,
)


def tiny(env="CartPole-v1", **overrides) -> PETS:
    return PETS("MPCPolicy", env, **{**TINY, "seed": 0, **overrides})


def probe_obs(n: int = 4) -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.05, 0.05, size=(n, 4)).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# Construction
# ---------------------------------------------------------------------------------------------------------------


def test_searches_the_ensemble_with_the_known_termination():
    model = tiny()
    policy = model.policy
    assert policy.planner == "mcts" and policy.propagation == "mean"
    assert model.termination_source == "the known termination function of CartPole"
    assert model.reward_source == "the learned reward"  # CartPole has no registered reward: the model learns its 1s
    assert isinstance(policy.search_model, DynamicsModelSimulator)
    assert policy.search_model.model is model.dynamics_model
    assert model.dynamics_model.termination_fn is cartpole_termination and model.dynamics_model.learn_reward
    search = policy.make_search()
    assert isinstance(search, MCTS)
    assert (search.n_simulations, search.rollout_depth, search.n_rollouts) == (6, 3, 2)
    # the user's planner_kwargs go over PETS's MCTS defaults
    search = tiny(planner_kwargs=dict(gamma=0.9, selection="puct")).policy.make_search()
    assert search.gamma == 0.9 and search.selection == "puct"
    assert search.n_simulations == PLANNER_DEFAULT_KWARGS["mcts"]["n_simulations"]
    with pytest.raises(ValueError, match="make_search"):
        policy.make_optimizer(None)


def test_refusals_name_the_fix():
    with pytest.raises(ValueError, match=r"Discrete actions.*planner='cem'"):
        PETS("MPCPolicy", "Pendulum-v1", planner="mcts")
    with pytest.raises(ValueError, match=r"pass planner='mcts'.*sb3_mbrl.DynaDQN"):
        PETS("MPCPolicy", "CartPole-v1", planner="cem")
    with pytest.raises(ValueError, match=r"pass planner='mcts'"):
        MPCPolicy(spaces.Box(-1, 1, (4,)), spaces.Discrete(2))
    with pytest.raises(ValueError, match=r"planner='cem'"):
        MPCPolicy(spaces.Box(-1, 1, (4,)), spaces.Box(-1, 1, (1,)), planner="mcts")
    with pytest.raises(ValueError, match="starting at 0"):
        MPCPolicy(spaces.Box(-1, 1, (4,)), spaces.Discrete(2, start=1), planner="mcts")
    with pytest.raises(ValueError, match="planner must be one of"):
        tiny(planner="uct")
    with pytest.raises(ValueError, match="propagation='mean'"):
        tiny(propagation="fixed")
    with pytest.raises(ValueError, match="planning_dtype"):
        tiny(planning_dtype="bfloat16")
    for key in ("seed", "model", "action_space"):
        with pytest.raises(ValueError, match=f"must not set '{key}'"):
            tiny(planner_kwargs={key: 1})
    with pytest.raises(ValueError, match="Invalid planner_kwargs"):
        tiny(planner_kwargs=dict(n_simulation=4))
    with pytest.raises(ValueError, match="n_simulations must be >= 1"):
        tiny(planner_kwargs=dict(n_simulations=0))
    with pytest.warns(UserWarning, match="does not use horizon=10"):
        tiny(horizon=10)


# ---------------------------------------------------------------------------------------------------------------
# Planning
# ---------------------------------------------------------------------------------------------------------------


def test_deterministic_predict_is_repeatable_and_rows_are_independent():
    model = tiny(planner_kwargs=dict(n_simulations=6, rollout_depth=3, n_rollouts=2, temperature=1.0))
    model.learn(60)
    obs = probe_obs()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (4,) and actions.dtype == np.int64 and set(actions.tolist()) <= {0, 1}
    for _ in range(2):
        assert np.array_equal(model.predict(obs, deterministic=True)[0], actions)
    # the state carries no warm start: passing it back, or starting an episode, gives the same actions
    assert np.array_equal(model.predict(obs, state=state, deterministic=True)[0], actions)
    assert np.array_equal(model.predict(obs, state=state, episode_start=np.ones(4, bool), deterministic=True)[0], actions)
    # row 0 of a batch is searched as the same observation alone
    single, _ = model.predict(obs[0], deterministic=True)
    assert single.shape == () and single == actions[0]
    assert set(model.policy.last_planner_stats) == {*MCTS_STATS, "time_s"}
    # stochastic calls (temperature 1 here) keep drawing fresh random numbers
    draws = [int(model.predict(obs[0])[0]) for _ in range(12)]
    assert len(set(draws)) == 2, draws


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_user_reward_fn_receives_one_hot_actions_and_steers_the_search(sign):
    """A reward for action 1 (or against it), one-hot as PETS's functions receive Discrete actions."""

    def reward_fn(obs, action, next_obs):
        assert action.shape[-1] == 2 and th.all(action.sum(dim=-1) == 1)  # one-hot rows
        return sign * action[..., 1]

    model = tiny(reward_fn=reward_fn, termination_fn=lambda obs, action, next_obs: th.zeros(obs.shape[:-1], dtype=th.bool))
    assert model.reward_source == "the user reward_fn" and not model.dynamics_model.learn_reward
    actions, _ = model.predict(probe_obs(), deterministic=True)
    assert np.all(actions == (1 if sign > 0 else 0)), actions


class BatchChain:
    """A chain of states 0, 1, 2, ... (reward 0, never terminal) whose batched rollouts return fixed arrays."""

    def __init__(self, rewards, terminated):
        self.rewards, self.terminated = np.array(rewards, dtype=float), np.array(terminated, dtype=bool)
        self.calls = []

    def root(self, observation):
        return 0

    def step(self, state, action):
        return state + 1, 0.0, False

    def observation(self, state):
        return state

    def rollout(self, state, actions):
        self.calls.append((state, actions.shape))
        return self.rewards, self.terminated, [100 + row for row in range(len(self.rewards))]


def test_batched_rollouts_by_hand():
    """n_rollouts rows in one model.rollout call: a row collects its terminating step's reward, then nothing."""
    model = BatchChain(rewards=[[1, 1, 1], [1, 1, 1]], terminated=[[False, True, True], [False, False, False]])
    seen = []
    mcts = MCTS(model, spaces.Discrete(2), n_simulations=1, rollout_depth=3, n_rollouts=2, gamma=0.5, seed=0,
                value_fn=lambda obs: seen.append(obs) or 4.0)
    result = mcts.search(None)
    # row 0: 1 + 0.5 * 1 (ends on its second step); row 1: 1 + 0.5 + 0.25, plus 0.5^3 * value_fn = 0.5: mean 1.875
    assert model.calls == [(1, (2, 3))] and seen == [101]  # value_fn of the row that never terminated only
    assert result.root_value == pytest.approx(0.5 * 1.875)
    assert result.stats["model_steps"] == 1 + 2 + 3  # the expansion, then the rows' steps up to their terminations
    with pytest.raises(ValueError, match="n_rollouts must be >= 1"):
        MCTS(model, spaces.Discrete(2), n_rollouts=0)
    # a model without rollout(): the rollouts are stepped one after the other (n_rollouts * rollout_depth steps)

    class Chain:
        def root(self, observation):
            return 0

        def step(self, state, action):
            return state + 1, 1.0, False

        def observation(self, state):
            return state

    result = MCTS(Chain(), spaces.Discrete(2), n_simulations=1, rollout_depth=3, n_rollouts=3, gamma=0.5, seed=0).search(0)
    assert result.stats["model_steps"] == 1 + 3 * 3 and result.root_value == pytest.approx(1 + 0.5 * 1.75)


def fitted_ensemble(**kwargs) -> tuple[EnsembleDynamicsModel, gym.Env]:
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=0)
    rows = []
    for _ in range(120):
        action = int(env.action_space.sample())
        next_obs, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, 1.0, terminated))
        obs = env.reset()[0] if terminated or truncated else next_obs
    o, a, n, r, d = (np.array(column) for column in zip(*rows, strict=True))
    th.manual_seed(0)
    model = EnsembleDynamicsModel(
        env.observation_space, env.action_space, n_members=3, n_elites=2, hidden_sizes=(16, 16), device="cpu", **kwargs
    )
    model.fit(o, a, n, r.astype(np.float32), d, max_epochs=5, generator=th.Generator().manual_seed(0))
    return model, env


def sincos(obs):
    return th.cat([obs[..., :2], th.sin(obs[..., 2:3]), th.cos(obs[..., 2:3]), obs[..., 3:]], dim=-1)


def action_reward(obs, action, next_obs):
    return action[..., 1] - next_obs[..., 2].abs()


@pytest.mark.parametrize("kwargs, env_id", [
    (dict(), "CartPole-v1"),  # learned reward, the task's termination (the simulator's)
    (dict(reward_fn=action_reward, termination_fn=cartpole_termination), None),  # the model's functions
    (dict(obs_preprocess=sincos), "CartPole-v1"),
    (dict(learn_termination=True), None),  # the learned termination head
])
def test_cached_elites_compute_what_model_sample_does(kwargs, env_id):
    """The simulator's fast path (the elites' weights gathered once per model version) is model.sample's result."""
    model, _ = fitted_ensemble(**kwargs)
    fast = DynamicsModelSimulator(model, env_id)
    slow = DynamicsModelSimulator(model, env_id)
    slow._elites = None  # model.sample at every step
    assert fast._elites is not None and fast._elites.active

    def same_steps(states):
        for obs in states:
            root_fast, root_slow = fast.root(obs), slow.root(obs)
            for action in (0, 1):
                next_fast, r_fast, d_fast = fast.step(root_fast, action)
                next_slow, r_slow, d_slow = slow.step(root_slow, action)
                assert th.allclose(next_fast, next_slow, rtol=1e-6, atol=1e-7) and abs(r_fast - r_slow) < 1e-5
                assert d_fast == d_slow

    states = list(np.random.default_rng(1).uniform(-0.2, 0.2, size=(4, 4)).astype(np.float32))
    same_steps(states)
    # a batch of rollouts is the same as stepping each rollout alone
    actions = np.random.default_rng(2).integers(2, size=(3, 6))
    rewards, terminated, last = fast.rollout(fast.root(states[0]), actions)
    for row in range(3):
        state = slow.root(states[0])
        for t in range(6):
            state, reward, done = slow.step(state, int(actions[row, t]))
            assert abs(rewards[row, t] - reward) < 1e-5 and terminated[row, t] == done
            if done:
                assert np.all(rewards[row, t + 1:] == 0) and np.all(terminated[row, t:])
                break
        else:
            np.testing.assert_allclose(last[row], state[0].numpy(), rtol=1e-5, atol=1e-6)
    # a refit changes the weights in place (new version counters): the cache follows
    model.fit(np.array(states), np.zeros(4), np.array(states) + 0.01, np.ones(4, np.float32), np.zeros(4), max_epochs=2)
    same_steps(states)
    # a write the version counters miss (through .data) is caught at the next root
    with th.no_grad():
        model.net.layers[0].weight.data.mul_(1.5)
    same_steps(states)
    assert fast._elites.active


def test_fast_path_turns_itself_off_when_it_disagrees():
    model, _ = fitted_ensemble()
    fast = DynamicsModelSimulator(model, "CartPole-v1")
    elites = fast._elites
    assert elites is not None
    elites.predict = lambda obs, index: (obs + 1.0, th.zeros(obs.shape[0]))  # a broken fast path
    obs = np.zeros(4, np.float32)
    with pytest.warns(UserWarning, match="disagrees with model.sample"):
        state = fast.root(obs)
    assert not elites.active
    expected = model.sample(state, th.tensor([1]), propagation="mean", deterministic=True)
    assert th.equal(fast.step(state, 1)[0], expected.next_obs)


# ---------------------------------------------------------------------------------------------------------------
# Learning: schedule, logging, callbacks, save/load, seeding
# ---------------------------------------------------------------------------------------------------------------


def test_learn_logs_the_search_statistics_and_calls_the_callbacks():
    writer = Collect()
    model = tiny(model_train_freq=40)
    model.set_logger(Logger(folder=None, output_formats=[writer]))

    class Count(BaseCallback):
        def _on_step(self):
            return True

    counter = Count()
    model.learn(120, callback=counter, log_interval=1)
    assert counter.n_calls == 120 and model.replay_buffer.size() == 120
    assert model.model_based_state.n_fits == 3  # at 40, 80 and 120
    keys = set().union(*writer.records)
    for key in ("planner/root_value", "planner/visit_entropy", "planner/max_depth", "planner/model_steps",
                "planner/time_s", "model/holdout_mse", "rollout/ep_rew_mean"):
        assert key in keys, key
    # the random actions of the first 40 steps and the searched ones are Discrete actions in the buffer
    assert set(np.unique(model.replay_buffer.actions[:120]).tolist()) == {0, 1}


def test_eval_callback_progress_bar_and_multi_env(tmp_path):
    model = tiny(env=make_vec_env("CartPole-v1", n_envs=2, seed=0))
    eval_env = Monitor(gym.make("CartPole-v1", max_episode_steps=20))
    eval_callback = EvalCallback(eval_env, eval_freq=40, n_eval_episodes=1, log_path=str(tmp_path))
    model.learn(100, callback=eval_callback, progress_bar=True)
    assert len(eval_callback.evaluations_results) >= 1 and (tmp_path / "evaluations.npz").exists()
    assert len(model._train_state) == 2  # one generator per env


def test_save_load_gives_the_same_deterministic_actions(tmp_path):
    model = tiny(planner_kwargs=dict(n_simulations=6, rollout_depth=3, n_rollouts=2, selection="puct"))
    model.learn(70)
    model.save(tmp_path / "pets_mcts.zip")
    loaded = PETS.load(tmp_path / "pets_mcts.zip", env=make_vec_env("CartPole-v1", n_envs=1, seed=3))
    for attr in ("planner", "planner_kwargs", "propagation", "planner_seed"):
        assert getattr(loaded.policy, attr) == getattr(model.policy, attr), attr
    assert loaded.policy.make_search().selection == "puct"
    obs = probe_obs()
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    fits = loaded.model_based_state.n_fits
    loaded.learn(30, reset_num_timesteps=False)
    assert loaded.num_timesteps == 100 and loaded.model_based_state.n_fits > fits


def test_seeded_runs_are_identical():
    def run():
        model = tiny(model_train_freq=30)
        model.learn(100)
        size = model.replay_buffer.size()
        return model.replay_buffer.actions[:size].copy(), model.predict(probe_obs())[0]

    (actions_a, pred_a), (actions_b, pred_b) = run(), run()
    assert np.array_equal(actions_a, actions_b) and np.array_equal(pred_a, pred_b)


def test_learns_cartpole():
    """
    300 real steps (100 random) are enough for a search through the learned model to balance the pole: deterministic
    evaluation episodes (capped at 150 steps) are far above a random policy's (about 22).
    """
    model = PETS(
        "MPCPolicy",
        "CartPole-v1",
        planner="mcts",
        planner_kwargs=dict(n_simulations=16, rollout_depth=10, n_rollouts=4),
        model_kwargs=dict(n_members=3, n_elites=3, hidden_sizes=(32, 32)),
        model_fit_kwargs=dict(max_epochs=50, patience=50),
        learning_starts=100,
        model_train_freq=50,
        seed=0,
    )
    model.learn(300)
    env = Monitor(gym.make("CartPole-v1", max_episode_steps=150))
    env.reset(seed=100)
    returns, _ = evaluate_policy(model, env, n_eval_episodes=3, deterministic=True, return_episode_rewards=True)
    # seeds 0, 1, 2 scored 200, 191 and 200 with episodes capped at 200 (docs/algorithms/mcts.md); one failed episode
    # of three still passes here
    assert np.mean(returns) >= 100, returns
