import inspect
import re

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import DynaDQN
from sb3_mbrl.common import tasks
from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
from sb3_mbrl.common.models import EnsembleDynamicsModel

# Tiny settings: model fits every 100 env steps from step 200, a little imagination, few DQN updates.
TINY = dict(
    learning_starts=200,
    train_freq=50,
    gradient_steps=10,
    batch_size=32,
    buffer_size=10_000,
    target_update_interval=100,
    exploration_fraction=0.5,
    policy_kwargs=dict(net_arch=[32]),
    model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(32,)), model_fit_kwargs=dict(max_epochs=3),
    model_train_freq=100,
    rollouts_per_step=4,
    rollout_schedule=(0, 1, 2, 2),
    epoch_length=200,
    real_ratio=0.25,
    device="cpu",
)


def tiny(seed=0, env="CartPole-v1", **kwargs):
    return DynaDQN("MlpPolicy", env, seed=seed, **{**TINY, **kwargs})


class RowCounter(ModelAugmentedReplayBuffer):
    """Records, for every sample() call made by DQN's train(), the batch size and the imagined rows in it."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = []
        self._last_imagined = 0

    def _sample_imagined(self, n, env):
        self._last_imagined = n
        return super()._sample_imagined(n, env)

    def sample(self, batch_size, env=None):
        self._last_imagined = 0
        out = super().sample(batch_size, env=env)
        self.calls.append((batch_size, self._last_imagined, out.observations.shape[0]))
        return out


def _in_rows(rows: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """For each row of ``rows``, whether it equals some row of ``pool``."""
    return (rows[:, None, :] == pool[None, :, :]).all(axis=-1).any(axis=1)


def test_docstring_lists_every_hyperparameter_in_order():
    params = [p for p in inspect.signature(DynaDQN.__init__).parameters if p != "self"]
    documented = re.findall(r":param (\w+):", DynaDQN.__doc__)
    assert documented == params
    assert "https://doi.org/10.1016/B978-1-55860-141-3.50030-4" in DynaDQN.__doc__
    assert "https://arxiv.org/abs/1906.08253" in DynaDQN.__doc__
    # every hyperparameter has a default (policy and env are given to the constructor by load(), as in SB3)
    signature = inspect.signature(DynaDQN.__init__).parameters
    hyperparameters = [p for name, p in signature.items() if name not in ("self", "policy", "env")]
    assert all(p.default is not inspect.Parameter.empty for p in hyperparameters)


def test_cartpole_termination_sources_and_one_hot_actions():
    agent = tiny()
    assert isinstance(agent.dynamics_model, EnsembleDynamicsModel)
    # CartPole's termination is in the registry: known by default, the learned head on request
    assert not agent.dynamics_model.learn_termination and agent.learn_termination is False
    assert agent.termination_source == "the known termination function of CartPole"
    agent = tiny(learn_termination=True)
    assert agent.dynamics_model.learn_termination and agent.learn_termination is True
    assert agent.termination_source == "the learned termination head"
    assert agent.dynamics_model.discrete_actions and agent.dynamics_model.act_dim == 2
    assert agent.dynamics_model.in_dim == 4 + 2  # obs + one-hot action
    assert agent.dynamics_model.learn_reward


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1", "MountainCar-v0"])
def test_known_classic_terminations_match_the_envs(env_id):
    fn = tasks.get_termination_fn(env_id)
    env = gym.make(env_id, max_episode_steps=100_000)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    rows, flags = [], []
    for _ in range(20_000):
        if env_id == "MountainCar-v0":  # push along the velocity: reaches the goal
            action = 2 if obs[1] >= 0 else 0
        else:
            action = env.action_space.sample()
        next_obs, _, terminated, _, _ = env.step(action)
        rows.append((obs, next_obs))
        flags.append(terminated)
        obs = env.reset()[0] if terminated else next_obs
    obs_t = th.as_tensor(np.array([r[0] for r in rows]))
    next_t = th.as_tensor(np.array([r[1] for r in rows]))
    predicted = fn(obs_t, th.zeros(len(rows), 1), next_t).numpy()
    assert sum(flags) >= 5  # terminal rows are present
    assert np.array_equal(predicted, np.array(flags))


def test_user_termination_fn_replaces_learned_head():
    def never(obs, action, next_obs):
        assert action.shape == (obs.shape[0], 2)  # one-hot
        return th.zeros(obs.shape[0], dtype=th.bool)

    agent = tiny(termination_fn=never)
    assert agent.learn_termination is False and not agent.dynamics_model.learn_termination
    assert agent.termination_source == "the user termination_fn"
    agent.learn(400)
    assert agent.model_based_state.n_fits >= 1
    assert agent.replay_buffer.imagined.dones[: agent.replay_buffer.imagined_size].sum() == 0


def test_imagined_rows_reach_dqn_batches_only_after_the_first_fit():
    agent = tiny(replay_buffer_class=RowCounter)
    buffer = agent.replay_buffer

    # before learning_starts: no fit, no imagined data, every sampled row is real
    agent.learn(150)
    assert agent.model_based_state.n_fits == 0 and buffer.imagined_size == 0
    batch = buffer.sample(64)
    real_obs = buffer.observations[: buffer.pos, 0]
    assert _in_rows(batch.observations.numpy(), real_obs).all()
    assert buffer.calls[-1] == (64, 0, 64)
    buffer.calls.clear()

    # no imagined data exists at any step before the first fit
    class NoImaginedBeforeFit(BaseCallback):
        def _on_step(self):
            if self.model.model_based_state.n_fits == 0:
                assert self.model.replay_buffer.imagined_size == 0
            return True

    agent.learn(450, callback=NoImaginedBeforeFit(), reset_num_timesteps=False)
    assert agent.model_based_state.n_fits >= 3 and buffer.imagined_size > 0
    # every DQN batch (all after the first fit) has exactly 1 - real_ratio imagined rows
    assert len(buffer.calls) == agent._n_updates > 0
    n_imagined = TINY["batch_size"] - round(TINY["real_ratio"] * TINY["batch_size"])
    assert n_imagined == 24
    assert all(call == (TINY["batch_size"], n_imagined, TINY["batch_size"]) for call in buffer.calls)

    # and those rows really are the imagined ones: real rows first, then rows of the imagined pool
    batch = buffer.sample(200)
    obs, next_obs = batch.observations.numpy(), batch.next_observations.numpy()
    pool = buffer.imagined
    n_real = 200 - (200 - round(0.25 * 200))
    assert _in_rows(obs[:n_real], buffer.observations[: buffer.pos, 0]).all()
    imagined_pairs = np.concatenate([pool.observations[: pool.size], pool.next_observations[: pool.size]], axis=1)
    assert _in_rows(np.concatenate([obs[n_real:], next_obs[n_real:]], axis=1), imagined_pairs).all()
    # imagined actions are valid action indices from the epsilon-greedy policy
    actions = pool.actions[: pool.size]
    assert set(np.unique(actions)) <= {0.0, 1.0}


def test_imagination_is_epsilon_greedy():
    agent = tiny()
    agent.learn(300)
    callbacks = agent.model_callbacks()
    imagination = callbacks[1]
    imagination.init_callback(agent)
    obs = th.as_tensor(agent.replay_buffer.sample_real_obs(2000), dtype=th.float32)
    greedy = agent.policy._predict(obs, deterministic=True).reshape(-1)
    act = imagination.policy_fn(agent)
    agent.exploration_rate = 0.0
    assert th.equal(act(obs), greedy)
    agent.exploration_rate = 1.0
    frac_greedy = (act(obs) == greedy).float().mean().item()
    assert 0.4 < frac_greedy < 0.6  # uniform over 2 actions


def test_uniform_first_imagined_action():
    agent = tiny(imagined_first_action="uniform")
    agent.exploration_rate = 0.0
    imagination = agent.model_callbacks()[1]
    assert imagination.first_action == "uniform"
    agent.learn(300)  # one fit, then rollouts whose first action is uniform
    imagination.init_callback(agent)
    pool = agent.replay_buffer.imagined
    pool.clear()
    agent.exploration_rate = 0.0  # later steps greedy: only the first one may depart from the policy
    imagination.n_steps = 1
    imagination.imagine(500)  # k = 2: at most 1,000 rows, within the pool's 1,600
    first = pool.actions[:500].reshape(-1)  # the rows of the first imagined step come first
    greedy = agent.policy._predict(th.as_tensor(pool.observations[:500]), deterministic=True).reshape(-1).numpy()
    assert 0.35 < (first == greedy).mean() < 0.65
    rest = slice(500, pool.size)
    assert pool.size > 600
    later_greedy = agent.policy._predict(th.as_tensor(pool.observations[rest]), deterministic=True).reshape(-1).numpy()
    assert np.array_equal(pool.actions[rest].reshape(-1), later_greedy)
    with pytest.raises(ValueError, match="imagined_first_action"):
        DynaDQN("MlpPolicy", "CartPole-v1", imagined_first_action="random")


def test_imagined_exploration_rate_is_fixed():
    agent = tiny(imagined_exploration_rate=0.0)
    agent.learn(300)
    imagination = agent.model_callbacks()[1]
    imagination.init_callback(agent)
    obs = th.as_tensor(agent.replay_buffer.sample_real_obs(2000), dtype=th.float32)
    agent.exploration_rate = 1.0  # the behaviour policy explores; the imagined rollouts stay greedy
    act = imagination.policy_fn(agent)
    assert th.equal(act(obs), agent.policy._predict(obs, deterministic=True).reshape(-1))
    with pytest.raises(ValueError, match="imagined_exploration_rate"):
        DynaDQN("MlpPolicy", "CartPole-v1", imagined_exploration_rate=1.5)


def _params(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _optimizer_state_equal(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    assert sa["state"].keys() == sb["state"].keys() and len(sa["state"]) > 0
    for key in sa["state"]:
        for name, value in sa["state"][key].items():
            other = sb["state"][key][name]
            assert th.equal(value, other) if isinstance(value, th.Tensor) else value == other


@pytest.mark.parametrize("reset_num_timesteps", [False, True])
def test_save_load_continue(tmp_path, reset_num_timesteps):
    agent = tiny(learn_termination=True)  # the learned head is saved and loaded too
    agent.learn(500)
    assert agent.model_based_state.n_fits >= 3
    path = tmp_path / "dyna_dqn.zip"
    agent.save(path)
    loaded = DynaDQN.load(path, env=gym.make("CartPole-v1"), device="cpu")

    for name in ("policy", "dynamics_model"):
        a, b = _params(getattr(agent, name)), _params(getattr(loaded, name))
        assert a.keys() == b.keys()
        assert all(th.equal(a[k], b[k]) for k in a)
    # the normaliser statistics and elites are part of the model's state
    for key in ("input_normalizer.mean", "input_normalizer.std", "target_normalizer.std", "elite_idx"):
        assert th.equal(agent.dynamics_model.state_dict()[key], loaded.dynamics_model.state_dict()[key])
    assert loaded.dynamics_model.input_normalizer.fitted
    _optimizer_state_equal(agent.dynamics_model.optimizer, loaded.dynamics_model.optimizer)
    _optimizer_state_equal(agent.policy.optimizer, loaded.policy.optimizer)
    assert loaded.learn_termination is True and loaded.dynamics_model.learn_termination

    obs = agent.replay_buffer.sample_real_obs(100)
    assert np.array_equal(agent.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    sample_a = agent.dynamics_model.sample(obs, np.zeros(100, dtype=np.int64), propagation="mean")
    sample_b = loaded.dynamics_model.sample(obs, np.zeros(100, dtype=np.int64), propagation="mean")
    assert th.equal(sample_a.next_obs, sample_b.next_obs) and th.equal(sample_a.terminated, sample_b.terminated)

    # learning continues with the loaded model: it is refitted (warm start), imagination resumes, DQN trains
    fits, updates = loaded.model_based_state.n_fits, loaded._n_updates
    before = _params(loaded.dynamics_model)
    loaded.learn(400, reset_num_timesteps=reset_num_timesteps)
    assert loaded.model_based_state.n_fits > fits and loaded._n_updates > updates
    assert loaded.replay_buffer.imagined_size > 0
    after = _params(loaded.dynamics_model)
    assert any(not th.equal(before[k], after[k]) for k in before)


def _run(seed):
    agent = tiny(seed=seed)
    actions = []

    class RecordActions(BaseCallback):
        def _on_step(self):
            actions.append(int(self.locals["actions"][0]))
            return True

    agent.learn(600, callback=RecordActions())
    rewards = [ep["r"] for ep in agent.ep_info_buffer]
    return agent, actions, rewards


def test_same_seed_same_run():
    a, actions_a, rewards_a = _run(3)
    b, actions_b, rewards_b = _run(3)
    assert a.model_based_state.n_fits >= 3
    assert actions_a == actions_b and rewards_a == rewards_b
    assert all(th.equal(x, y) for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True))
    model_a, model_b = a.dynamics_model.state_dict(), b.dynamics_model.state_dict()
    assert all(th.equal(model_a[k], model_b[k]) for k in model_a)
    pool_a, pool_b = a.replay_buffer.imagined, b.replay_buffer.imagined
    assert pool_a.size == pool_b.size > 0
    assert np.array_equal(pool_a.observations, pool_b.observations) and np.array_equal(pool_a.actions, pool_b.actions)
    _, actions_c, _ = _run(4)
    assert actions_c != actions_a


@pytest.mark.parametrize(
    "env_id, match",
    [
        ("Pendulum-v1", "only Discrete action spaces"),  # Box actions
        ("FrozenLake-v1", "flat Box observation space"),  # Discrete observations
        ("Blackjack-v1", "flat Box observation space"),  # Tuple observations
    ],
)
def test_bad_spaces_raise(env_id, match):
    with pytest.raises(ValueError, match=match):
        DynaDQN("MlpPolicy", env_id)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="ModelAugmentedReplayBuffer"):
        DynaDQN("MlpPolicy", "CartPole-v1", replay_buffer_class=ReplayBuffer)
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1"):
        DynaDQN("MlpPolicy", "CartPole-v1", n_steps=0)
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        DynaDQN("MlpPolicy", "CartPole-v1", optimize_memory_usage=True)
    with pytest.raises(ValueError, match="real_ratio"):
        DynaDQN("MlpPolicy", "CartPole-v1", real_ratio=1.5)


def test_default_learning_rate_anneals_to_zero_and_is_saved(tmp_path):
    """The default step size is 2.3e-3 annealed linearly to 0 over learn()'s steps (constant: solved runs fall back)."""
    agent = tiny()
    assert agent.lr_schedule(1.0) == pytest.approx(2.3e-3) and agent.lr_schedule(0.5) == pytest.approx(1.15e-3)
    agent.learn(400)
    # the optimiser follows it: DQN sets the rate from the progress left at its last update
    lr = agent.policy.optimizer.param_groups[0]["lr"]
    assert 0.0 <= lr < 2.3e-3 * 0.5
    agent.save(tmp_path / "agent.zip")
    loaded = DynaDQN.load(tmp_path / "agent.zip", env=gym.make("CartPole-v1"), device="cpu")
    assert loaded.lr_schedule(0.25) == pytest.approx(0.575e-3)
    assert DynaDQN("MlpPolicy", "CartPole-v1", learning_rate=1e-3).lr_schedule(0.1) == pytest.approx(1e-3)


# A short CartPole budget that DynaDQN solves to >= 150, with its default 5-step rollouts and 5-step imagined
# returns: the best of the evaluations every 1,500 steps reached >= 150 within 9,000 steps for seeds 0, 1 and 3
# (174 at 3,000 steps for seed 0; 500 by 9,000 for all three); seed 2 peaked at 147.
LEARN = dict(
    learning_rate=2.3e-3,  # constant, as measured here (the default anneals over each learn() call; these learn in pieces)
    learning_starts=500,
    train_freq=100,
    gradient_steps=100,
    target_update_interval=100,
    batch_size=128,
    exploration_fraction=0.3,
    policy_kwargs=dict(net_arch=[64, 64]),
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(64, 64)), model_fit_kwargs=dict(max_epochs=3),
    model_train_freq=500,
    rollouts_per_step=10,
    device="cpu",
)
LEARN_STEPS = 9000
# One-step imagined rows (the defaults before 5-step returns): a slow target network and batches of 128 (with a target
# update every 100 steps and batches of 64, two of four seeds stayed below 150 by 9,000); _learns says how seeds 0-3 do
LEARN_ONE_STEP = {**LEARN, "target_update_interval": 500, "rollout_schedule": (0, 1, 1, 1), "imagined_n_steps": 1}


class _BestEvaluation(BaseCallback):
    """Evaluate every ``every`` steps (10 deterministic episodes); stop learning once one reaches ``target``."""

    def __init__(self, env, every=750, target=150.0):
        super().__init__()
        self.env, self.every, self.target, self.evaluations = env, every, target, []

    def _on_step(self):
        if self.num_timesteps % self.every == 0:
            mean, _ = evaluate_policy(self.model, self.env, n_eval_episodes=10, deterministic=True, warn=False)
            self.evaluations.append(mean)
        return not self.evaluations or self.evaluations[-1] < self.target


def _learns(seed):
    """
    The best of the evaluations every 750 steps of one learn(9000) call (it stops at the first >= 150).

    A single evaluation at the end was seed-fragile, as for test_learns_cartpole: the policy rises and collapses
    (seed 0: 220 at 6,750, 50 at 9,000), and a run's value at a fixed step moves with the CPU's float rounding (seed 1
    after learn(6000): 132 with torch's AVX2 kernels, 168 with ATEN_CPU_CAPABILITY=default; seed 2: 180 and 124).
    With evaluations every 750 steps seeds 0-3 first reached >= 150 at 2,250-3,750 steps (seeds 1 and 2 also with the
    default kernels).
    """
    agent = DynaDQN("MlpPolicy", "CartPole-v1", seed=seed, **LEARN_ONE_STEP)
    env = gym.make("CartPole-v1")
    env.reset(seed=seed + 100)
    best = _BestEvaluation(env)
    agent.learn(LEARN_STEPS, callback=best)
    assert agent.replay_buffer.imagined_size > 0
    return max(best.evaluations)


def test_learns_cartpole():
    """DQN on CartPole is unstable (returns rise and collapse), so check the best of periodic evaluations."""
    agent = DynaDQN("MlpPolicy", "CartPole-v1", seed=0, **LEARN)
    env = gym.make("CartPole-v1")
    env.reset(seed=100)
    evaluations = []
    while agent.num_timesteps < 9000:
        agent.learn(1500, reset_num_timesteps=agent.num_timesteps == 0)
        evaluations.append(evaluate_policy(agent, env, n_eval_episodes=5, deterministic=True, warn=False)[0])
        if evaluations[-1] >= 150:
            break
    assert agent.replay_buffer.imagined_size > 0
    assert max(evaluations) >= 150, evaluations  # random actions: about 22


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_learns_cartpole_other_seeds(seed):
    """One-step imagined rows (LEARN_ONE_STEP) still learn: the best of periodic evaluations within 9,000 steps."""
    assert _learns(seed) >= 150  # random actions: about 22


@pytest.mark.slow
def test_default_hyperparameters_solve_cartpole():
    agent = DynaDQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    agent.learn(20_000)
    mean, _ = evaluate_policy(agent, agent.get_env(), n_eval_episodes=10, deterministic=True)
    assert mean >= 400


def test_imagined_n_step_returns_saved_and_continued(tmp_path):
    agent = tiny(imagined_n_steps=2)  # TINY's rollouts are 2 steps long
    agent.learn(400)
    pool = agent.replay_buffer.imagined
    gamma = agent.gamma
    discounts = pool.discounts[: pool.size]
    # a first step that did not terminate gets the 2-step discount, the second step (and terminal rows) one step
    assert np.isclose(discounts, gamma**2).any() and np.isclose(discounts, gamma).any()
    assert np.isclose(discounts, gamma).sum() + np.isclose(discounts, gamma**2).sum() == pool.size
    assert agent.replay_buffer.sample(64).discounts is not None
    agent.save(tmp_path / "agent.zip")
    loaded = DynaDQN.load(tmp_path / "agent.zip", env=gym.make("CartPole-v1"), device="cpu")
    assert loaded.imagined_n_steps == 2
    loaded.learn(200, reset_num_timesteps=False)
    assert np.isclose(loaded.replay_buffer.imagined.discounts[: loaded.replay_buffer.imagined_size], gamma**2).any()


def test_real_n_step_rows_mixed_with_imagined_rows(recwarn, tmp_path):
    agent = tiny(n_steps=3, imagined_n_steps=2)
    assert not [w for w in recwarn if "is ignored because a custom" in str(w.message)]  # SB3's warning is moot here
    buffer = agent.replay_buffer
    assert buffer.n_steps == 3 and buffer.gamma == agent.gamma
    agent.learn(400)
    assert buffer.imagined_size > 0
    batch = buffer.sample(200)
    gamma = agent.gamma
    n_real = int(round(TINY["real_ratio"] * 200))
    real, imagined = batch.discounts[:n_real].flatten(), batch.discounts[n_real:].flatten()
    # real rows: SB3's n-step discounts (gamma ** m, m <= 3 up to the episode's end)
    assert np.isclose(real.numpy(), gamma**3).any()
    assert all(min(abs(float(d) - gamma**m) for m in (1, 2, 3)) < 1e-5 for d in real)
    assert all(min(abs(float(d) - gamma**m) for m in (1, 2)) < 1e-5 for d in imagined)
    # the model is still fitted on one-step real transitions
    data = buffer.real_transitions()
    assert np.allclose(data["rewards"], 1.0)  # CartPole's one-step reward, not a 3-step sum
    # saved and loaded with its n-step buffer settings
    agent.save(tmp_path / "agent.zip")
    loaded = DynaDQN.load(tmp_path / "agent.zip", env=gym.make("CartPole-v1"), device="cpu")
    assert loaded.n_steps == 3 and loaded.replay_buffer.n_steps == 3


def test_imagination_defaults_follow_the_termination_source(tmp_path):
    known = DynaDQN("MlpPolicy", "CartPole-v1", device="cpu")
    assert known.termination_source.startswith("the known termination function")
    assert known.rollout_schedule == (0, 1, 5, 5) and known.imagined_n_steps == 5
    learned = DynaDQN("MlpPolicy", "CartPole-v1", learn_termination=True, device="cpu")
    assert learned.rollout_schedule == (0, 1, 1, 1) and learned.imagined_n_steps == 1
    explicit = DynaDQN("MlpPolicy", "CartPole-v1", learn_termination=True, rollout_schedule=(0, 1, 3, 3),
                       imagined_n_steps=3, device="cpu")
    assert explicit.rollout_schedule == (0, 1, 3, 3) and explicit.imagined_n_steps == 3
    learned.save(tmp_path / "learned.zip")  # saved resolved
    loaded = DynaDQN.load(tmp_path / "learned.zip", device="cpu")
    assert tuple(loaded.rollout_schedule) == (0, 1, 1, 1) and loaded.imagined_n_steps == 1
