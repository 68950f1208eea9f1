"""DiagnosticsCallback: keys and values in the logger, MC returns, overestimation, reproducibility, the diagnose plot."""

from __future__ import annotations

import inspect
import os
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.logger import KVWriter, Logger, configure
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_mbrl import (
    MBPO,
    DiagnosticsCallback,
    DynaDQN,
    EnsembleDynamicsModel,
    ImaginationCallback,
    ModelAugmentedReplayBuffer,
    ModelLearningCallback,
)
from sb3_mbrl.common.diagnostics import discount_horizon, discounted_return, isolated_rng
from sb3_mbrl.plots import main as plot_main
from sb3_mbrl.plots import plot_run_diagnostics

MODEL_KEYS = ["model_one_step_error", "model_k_step_error", "model_reward_error", "model_reward_pred_mean",
              "model_reward_real_mean", "model_disagreement"]
POOL_KEYS = ["imagined_age_mean", "imagined_age_max", "imagined_terminated_rollouts_frac", "imagined_nan_rollouts_frac"]
VALUE_KEYS = ["q_estimate", "q_estimate_min", "mc_return", "overestimation"]


class CaptureWriter(KVWriter):
    """Keeps every dumped dict."""

    def __init__(self) -> None:
        self.dumps: list[dict] = []

    def write(self, key_values: dict, key_excluded: dict, step: int = 0) -> None:
        self.dumps.append(dict(key_values))


def capture_logger(algo) -> CaptureWriter:
    writer = CaptureWriter()
    algo.set_logger(Logger(folder=None, output_formats=[writer]))
    return writer


def construct(cls, **kwargs):
    """Only the arguments the (refactored) signature still has: a dropped one makes the checks below fail loudly."""
    params = inspect.signature(cls.__init__).parameters
    return cls(**{k: v for k, v in kwargs.items() if k in params})


def tiny_dynamics_model(algo) -> None:
    """Replace the algorithm's ensemble by a tiny one with the same task functions (fast fits)."""
    old = algo.dynamics_model
    algo.dynamics_model = EnsembleDynamicsModel(
        algo.observation_space, algo.action_space, n_members=3, n_elites=2, hidden_sizes=(32, 32),
        termination_fn=old.termination_fn, reward_fn=old.reward_fn, learn_termination=old.learn_termination,
        device=algo.device,
    )


def tiny_mbpo(seed: int = 0, **kwargs) -> MBPO:
    agent = construct(
        MBPO, policy="MlpPolicy", env="Pendulum-v1", learning_starts=100, gradient_steps=1, rollouts_per_step=5,
        model_train_freq=100, epoch_length=100, policy_kwargs=dict(net_arch=[16]), buffer_size=2000, batch_size=32,
        seed=seed, device="cpu", **kwargs,
    )
    tiny_dynamics_model(agent)
    return agent


def diagnostic_dumps(writer: CaptureWriter) -> list[dict]:
    return [d for d in writer.dumps if "diagnostics/timesteps" in d]


def assert_finite_keys(dump: dict, keys: list[str]) -> None:
    for key in keys:
        assert f"diagnostics/{key}" in dump, f"diagnostics/{key} missing from {sorted(dump)}"
        assert np.isfinite(dump[f"diagnostics/{key}"]), key


class CountingEnv(gym.Env):
    """Deterministic: reward t + 1 at step t, terminates after ``length`` steps whatever the actions."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, length: int = 5) -> None:
        self.length = length
        self.observation_space = spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.t = 0

    def _obs(self) -> np.ndarray:
        return np.array([self.t / self.length, 1.0], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        reward = float(self.t + 1)
        self.t += 1
        return self._obs(), reward, self.t >= self.length, False, {}


gym.register("DiagCounting-v0", entry_point=CountingEnv, max_episode_steps=3)  # shorter than the episodes: see below


def test_helpers():
    assert discounted_return([1.0, 2.0, 3.0], 0.5) == pytest.approx(1 + 1 + 0.75)
    assert discount_horizon(0.99) == 459 and 0.99**459 < 0.01 < 0.99**458
    assert discount_horizon(0.9999) == 1000
    np.random.seed(3)
    th.manual_seed(3)
    expected_np, expected_th = np.random.rand(), th.rand(1).item()
    np.random.seed(3)
    th.manual_seed(3)
    with isolated_rng(123):
        inside = np.random.rand()
        th.rand(5)
    assert inside != expected_np
    assert np.random.rand() == expected_np and th.rand(1).item() == expected_th


def test_mbpo_keys_in_logger():
    agent = tiny_mbpo()
    writer = capture_logger(agent)
    callback = DiagnosticsCallback(diagnostics_freq=150, max_episode_steps=40, n_episodes=2, batch_size=64)
    agent.learn(330, callback=callback)
    dumps = diagnostic_dumps(writer)
    assert [d["diagnostics/timesteps"] for d in dumps] == [150, 300]
    last = dumps[-1]
    assert_finite_keys(last, [*VALUE_KEYS, "mc_return_soft", "overestimation_soft", *MODEL_KEYS, *POOL_KEYS, "ent_coef",
                              "entropy", "critic_loss_real", "critic_loss_imagined", "episode_length"])
    assert last["diagnostics/episode_length"] == 40  # Pendulum's 200-step limit replaced by max_episode_steps
    assert last["diagnostics/ent_coef"] == pytest.approx(th.exp(agent.log_ent_coef).item(), rel=0.05)
    assert last["diagnostics/q_estimate_min"] <= last["diagnostics/q_estimate"]
    # fits at 100, 200, 300; the pool (500 rows) holds only the last fit's rollouts, run at 300: age 0
    assert last["diagnostics/imagined_age_max"] == 0
    assert dumps[0]["diagnostics/imagined_age_max"] == 50  # run at 150, rows of the fit at 100
    assert last["diagnostics/imagined_terminated_rollouts_frac"] == 0  # Pendulum never terminates
    assert agent.replay_buffer.last_imagination.n_rollouts == 5 * 100


def test_schedule_kept_across_learn_calls():
    # learning in chunks, as the benchmarks do: one run per diagnostics_freq, not one more at each learn() start
    agent = tiny_mbpo()
    writer = capture_logger(agent)
    callback = DiagnosticsCallback(diagnostics_freq=150, max_episode_steps=10, n_episodes=1)
    for _ in range(3):
        agent.learn(150, callback=callback, reset_num_timesteps=agent.num_timesteps == 0)
    assert [d["diagnostics/timesteps"] for d in diagnostic_dumps(writer)] == [150, 300, 450]


def test_on_model_fit_only():
    agent = tiny_mbpo()
    writer = capture_logger(agent)
    agent.learn(250, callback=DiagnosticsCallback(diagnostics_freq=0, on_model_fit=True, max_episode_steps=10,
                                                  n_episodes=1))
    assert [d["diagnostics/timesteps"] for d in diagnostic_dumps(writer)] == [100, 200]


def test_dyna_dqn_keys_in_logger():
    agent = construct(
        DynaDQN, policy="MlpPolicy", env="CartPole-v1", learning_starts=100, train_freq=50, gradient_steps=5,
        model_train_freq=100, rollouts_per_step=5, epoch_length=100, batch_size=32, buffer_size=2000,
        policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu",
    )
    tiny_dynamics_model(agent)
    writer = capture_logger(agent)
    callback = DiagnosticsCallback(diagnostics_freq=200, n_episodes=2, max_episode_steps=100)
    agent.learn(300, callback=callback)
    dumps = diagnostic_dumps(writer)
    assert len(dumps) == 1 and dumps[0]["diagnostics/timesteps"] == 200
    assert_finite_keys(dumps[0], [*VALUE_KEYS, *MODEL_KEYS, *POOL_KEYS, "critic_loss_real", "critic_loss_imagined"])
    assert "diagnostics/ent_coef" not in dumps[0] and "diagnostics/entropy" not in dumps[0]
    # one critic: mean and min agree; the greedy policy acts in the diagnostics env
    assert dumps[0]["diagnostics/q_estimate"] == dumps[0]["diagnostics/q_estimate_min"]
    assert callback.last_metrics["episode_terminated_frac"] > 0  # an untrained CartPole policy falls


def tiny_sac(env, **kwargs) -> SAC:
    return SAC("MlpPolicy", env, learning_starts=10, gradient_steps=1, batch_size=8, policy_kwargs=dict(net_arch=[8]),
               buffer_size=100, seed=0, device="cpu", gamma=0.9, **kwargs)


def test_mc_return_matches_hand_computed():
    agent = tiny_sac("DiagCounting-v0")  # a plain SAC: no model, no pool
    callback = DiagnosticsCallback(diagnostics_freq=15, n_episodes=2)
    agent.learn(20, callback=callback)
    m = callback.last_metrics
    # the registered 3-step time limit is replaced by the discount horizon: the episodes run to their termination
    assert m["episode_length"] == 5 and m["episode_terminated_frac"] == 1.0
    assert m["mc_return"] == pytest.approx(sum(0.9**t * (t + 1) for t in range(5)))
    assert m["episode_return"] == pytest.approx(15.0)
    assert not any(k.startswith(("model_", "imagined_")) for k in m)
    assert np.isfinite(m["critic_loss_real"]) and "critic_loss_imagined" not in m
    # soft return: the entropy bonus of actions 1..4 only, -alpha * log pi(a_t|s_t) discounted
    assert m["mc_return_soft"] != m["mc_return"]


def test_overestimation_detected_with_biased_critic():
    agent = tiny_sac(CountingEnv())
    callback = DiagnosticsCallback(diagnostics_freq=10, n_episodes=3, env_fn=lambda: CountingEnv())
    agent.learn(12, callback=callback)
    before = callback.run_diagnostics()
    # the value bound: the largest reward seen (5, the fifth step's) at every step, plus SAC's entropy bonus if positive
    bonus = max(0.0, before["ent_coef"] * before["entropy"])
    assert before["q_bound"] == pytest.approx((5.0 + bonus) / (1 - 0.9))
    assert before["q_estimate"] < before["q_bound"]
    with th.no_grad():
        for q_net in agent.critic.q_networks:
            q_net[-1].bias += 100.0
    with pytest.warns(UserWarning, match="the critic diverges"):
        after = callback.run_diagnostics()
    assert after["q_estimate"] > after["q_bound"]
    # same seed, same policy: the same episodes, so the MC return is unchanged and Q moved by exactly the bias
    assert after["mc_return"] == before["mc_return"]
    assert after["q_estimate"] - before["q_estimate"] == pytest.approx(100.0, abs=1e-3)
    assert after["overestimation"] == pytest.approx(before["overestimation"] + 100.0, abs=1e-3)
    assert after["overestimation"] > 50.0


def test_no_divergence_warning_for_an_untrained_critic_on_negative_rewards():
    import warnings

    agent = tiny_sac("Pendulum-v1")  # rewards in [-16.3, 0]: the bound is negative, the untrained Q near 0
    callback = DiagnosticsCallback(diagnostics_freq=10, n_episodes=1, max_episode_steps=20)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        agent.learn(12, callback=callback)
    m = callback.last_metrics
    assert m["q_bound"] < 0 and m["q_estimate"] > m["q_bound"]


def test_td3_with_blocks_and_vec_normalize():
    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=True)
    agent = TD3("MlpPolicy", env, learning_starts=50, gradient_steps=1, batch_size=16, buffer_size=1000,
                policy_kwargs=dict(net_arch=[8]), replay_buffer_class=ModelAugmentedReplayBuffer,
                replay_buffer_kwargs=dict(real_ratio=0.5), seed=0, device="cpu")
    agent.dynamics_model = EnsembleDynamicsModel(agent.observation_space, agent.action_space, n_members=2, n_elites=1,
                                                 hidden_sizes=(16,), device="cpu")
    callback = DiagnosticsCallback(diagnostics_freq=120, n_episodes=1, max_episode_steps=20)
    agent.learn(150, callback=[ModelLearningCallback(model_train_freq=50),
                               ImaginationCallback(rollouts_per_step=2, epoch_length=50), callback])
    m = callback.last_metrics
    for key in [*VALUE_KEYS, *MODEL_KEYS, *POOL_KEYS, "critic_loss_real", "critic_loss_imagined"]:
        assert np.isfinite(m[key]), key
    assert "mc_return_soft" not in m and "ent_coef" not in m  # TD3: no entropy
    callback.run_diagnostics()  # synchronises the statistics at each run
    diag_norm = callback.diagnostics_env
    assert isinstance(diag_norm, VecNormalize) and not diag_norm.training and not diag_norm.norm_reward
    np.testing.assert_allclose(diag_norm.obs_rms.mean, env.obs_rms.mean)
    # Pendulum's rewards are <= 0: the raw MC return is negative and far from the normalised reward scale
    assert m["mc_return"] < 0 and m["model_reward_real_mean"] < 0


def params_of(agent) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in [*agent.policy.parameters(), *agent.dynamics_model.parameters()]]


def test_same_training_with_and_without_diagnostics():
    finals = []
    for with_callback in (False, True):
        agent = tiny_mbpo(seed=1)
        callback = DiagnosticsCallback(diagnostics_freq=120, n_episodes=1, max_episode_steps=30) if with_callback else None
        agent.learn(260, callback=callback)
        if with_callback:
            assert callback.last_metrics["timesteps"] == 240
        finals.append(params_of(agent))
    for a, b in zip(*finals, strict=True):
        np.testing.assert_array_equal(a, b)


def test_pool_age_and_old_pickles():
    buffer = ModelAugmentedReplayBuffer(100, spaces.Box(-1, 1, (2,)), spaces.Box(-1, 1, (1,)), device="cpu",
                                        model_buffer_size=4)
    rows = (np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 2)), np.zeros(3), np.zeros(3))
    buffer.add_imagined(*rows, fit_step=7)
    buffer.add_imagined(*rows, fit_step=9)  # the ring buffer keeps the newest 4 rows
    assert sorted(buffer.imagined.fit_steps[: buffer.imagined_size].tolist()) == [7, 9, 9, 9]
    buffer.resize_imagined(2)
    assert buffer.imagined.fit_steps[:2].tolist() == [9, 9]
    # a buffer pickled before fit_steps / last_imagination existed loads with unknown ages
    del buffer.imagined.__dict__["fit_steps"]
    del buffer.__dict__["last_imagination"]
    loaded = pickle.loads(pickle.dumps(buffer))
    assert loaded.last_imagination is None
    assert loaded.imagined.fit_steps.tolist() == [-1, -1]
    assert loaded.sample_imagined(3).observations.shape == (3, 2)


def test_plot_diagnose(tmp_path):
    run = str(tmp_path / "run")
    agent = tiny_mbpo()
    agent.set_logger(configure(run, ["csv"]))
    agent.learn(320, callback=DiagnosticsCallback(diagnostics_freq=150, n_episodes=1, max_episode_steps=20))
    plot_main(["diagnose", run])
    png = os.path.join(run, "diagnostics.png")
    assert os.path.getsize(png) > 10_000
    result = plot_run_diagnostics(run, str(tmp_path / "d.png"))
    for key in ("diagnostics/q_estimate", "diagnostics/mc_return", "diagnostics/model_k_step_error",
                "diagnostics/critic_loss_imagined", "diagnostics/imagined_age_mean", "diagnostics/ent_coef"):
        assert key in result["drawn"], key
    # a run without diagnostics: the learning curve is drawn, the rest is skipped with a note, not an error
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "progress.csv").write_text("time/total_timesteps,rollout/ep_rew_mean\n100,-1200\n200,-900\n")
    result = plot_run_diagnostics(str(bare))
    assert result["drawn"] == ["rollout/ep_rew_mean"] and "diagnostics/q_estimate" in result["missing"]
    assert os.path.getsize(bare / "diagnostics.png") > 0
    with pytest.raises(FileNotFoundError):
        plot_run_diagnostics(str(tmp_path / "nothing"))


def test_progress_csv_auto_next_to_monitor(tmp_path):
    from stable_baselines3.common.monitor import Monitor

    env = DummyVecEnv([lambda: Monitor(CountingEnv(), str(tmp_path / "0"))])
    agent = tiny_sac(env)
    agent.learn(12, callback=DiagnosticsCallback(diagnostics_freq=10, n_episodes=1, env_fn=CountingEnv,
                                                 progress_csv="auto"))
    text = (tmp_path / "progress.csv").read_text()
    assert "diagnostics/mc_return" in text.splitlines()[0]
