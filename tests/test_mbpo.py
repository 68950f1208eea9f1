"""MBPO end to end: learning, save/load/continue, determinism."""

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import MBPO, ModelBasedState

TINY = dict(
    learning_starts=100,
    gradient_steps=1,
    batch_size=32,
    policy_kwargs=dict(net_arch=[16]),
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
    model_train_freq=100,
    rollouts_per_step=4,
    epoch_length=100,
)

# Small settings that learn Pendulum-v1 in about a minute on one core.
PENDULUM = dict(
    learning_starts=250,
    gradient_steps=10,
    batch_size=256,
    learning_rate=1e-3,
    policy_kwargs=dict(net_arch=[64, 64]),
    model_kwargs=dict(n_members=5, n_elites=3, hidden_sizes=(64, 64)), model_fit_kwargs=dict(max_epochs=30),
    model_train_freq=250,
    rollouts_per_step=50,
    rollout_schedule=(1, 1, 1, 1),
    real_ratio=0.1,
)


def test_mbpo_learns_pendulum():
    """Mean deterministic return >= -400 (10 episodes) within 3,000 env steps; evaluated every 500 steps."""
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, **PENDULUM)
    eval_env = gym.make("Pendulum-v1")
    returns = []
    while model.num_timesteps < 3000:
        model.learn(500, reset_num_timesteps=model.num_timesteps == 0)
        mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True, warn=False)
        returns.append((model.num_timesteps, mean_return))
        if mean_return >= -400:
            break
    assert returns[-1][1] >= -400, returns
    assert model.replay_buffer.imagined_size > 0


def state(model: MBPO) -> dict[str, th.Tensor]:
    params = model.get_parameters()
    return {f"{name}.{k}": v for name, sd in params.items() if name.endswith("dynamics_model") or name == "policy"
            for k, v in sd.items() if isinstance(v, th.Tensor)}


def test_save_load_continue(tmp_path):
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    model.learn(300)
    assert model.model_based_state.n_fits == 3  # at steps 100, 200, 300
    path = tmp_path / "mbpo.zip"
    model.save(path)
    loaded = MBPO.load(path, env=model.get_env())
    # identical parameters: policy, dynamics model (normalisers, elites) and the model optimizer state
    for key, value in state(model).items():
        assert th.equal(value, state(loaded)[key]), key
    assert th.equal(model.dynamics_model.input_normalizer.std, loaded.dynamics_model.input_normalizer.std)
    opt_a = model.dynamics_model.optimizer.state_dict()["state"]
    opt_b = loaded.dynamics_model.optimizer.state_dict()["state"]
    assert opt_a.keys() == opt_b.keys() and all(th.equal(opt_a[k]["exp_avg"], opt_b[k]["exp_avg"]) for k in opt_a)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    assert np.allclose(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    sample_a = model.dynamics_model.sample(obs, np.zeros((5, 1), np.float32), "fixed", deterministic=True)
    sample_b = loaded.dynamics_model.sample(obs, np.zeros((5, 1), np.float32), "fixed", deterministic=True)
    assert th.equal(sample_a.next_obs, sample_b.next_obs)
    # the loaded agent continues: keeps the fit schedule and refits the same model
    assert loaded.model_based_state == model.model_based_state == ModelBasedState(3, 0, 300, 100, 0)
    assert loaded.model_based_state.n_fits == 3 and loaded.num_timesteps == 300
    legacy = MBPO.load(_as_saved_before_the_state(path, tmp_path / "legacy.zip"), env=model.get_env())
    assert legacy.model_based_state == model.model_based_state and legacy._n_model_fits == 3
    assert not {"_n_model_fits", "_last_model_fit_step"} & set(vars(legacy))
    loaded.load_replay_buffer(_save_buffer(model, tmp_path))
    loaded.learn(200, reset_num_timesteps=False)
    assert loaded.model_based_state.n_fits == 5 and loaded.num_timesteps == 500
    assert loaded.replay_buffer.imagined_size > 0


def _as_saved_before_the_state(path, legacy_path):
    """A copy of a saved agent's zip whose data holds the fit counters as the attributes of earlier versions."""
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(legacy_path, "w") as target:
        for name in source.namelist():
            content = source.read(name)
            if name == "data":
                data = json.loads(content)
                state = data.pop("model_based_state")
                data.update(_n_model_fits=state["n_fits"], _model_fit_failures=state["n_fit_failures"],
                            _last_model_fit_step=state["last_fit_step"], _model_fit_interval=state["fit_interval"],
                            _model_dropped_batches=state["n_dropped_batches"])
                content = json.dumps(data).encode()
            target.writestr(name, content)
    return legacy_path


def _save_buffer(model, tmp_path):
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path)
    return path


def test_same_seed_same_run():
    def run():
        model = MBPO("MlpPolicy", "Pendulum-v1", seed=3, **TINY)
        model.learn(300)
        buffer = model.replay_buffer
        return buffer.rewards[:300].copy(), buffer.imagined.rewards[: buffer.imagined_size].copy(), model.predict(
            np.ones((1, 3), np.float32), deterministic=True
        )[0]

    a, b = run(), run()
    assert np.array_equal(a[0], b[0])
    assert np.array_equal(a[1], b[1])
    assert np.array_equal(a[2], b[2])


def test_learned_termination_on_custom_env():
    from gymnasium.wrappers import TimeLimit

    env = TimeLimit(gym.make("InvertedPendulum-v5").unwrapped, 1000)
    env.unwrapped.spec = None  # an unknown task: MBPO must learn terminations
    model = MBPO("MlpPolicy", env, seed=0, **{**TINY, "rollout_schedule": (1, 1, 3, 3)})
    assert model.dynamics_model.learn_termination
    model.learn(300)
    assert model.replay_buffer.imagined_size > 0


@pytest.mark.parametrize("n_envs", [2])
def test_multi_env(n_envs):
    from stable_baselines3.common.env_util import make_vec_env

    model = MBPO("MlpPolicy", make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0), seed=0, **TINY)
    model.learn(400)
    assert model.model_based_state.n_fits >= 1 and model.replay_buffer.imagined_size > 0


def test_ensemble_critic_policy_matches_per_member_and_trains():
    model = MBPO("EnsembleCriticPolicy", "Pendulum-v1", seed=0, **TINY)
    critic = model.critic
    obs, actions = th.randn(7, 3), th.rand(7, 1) * 2 - 1
    q = critic(obs, actions)
    assert len(q) == 2 and q[0].shape == (7, 1)
    x = th.cat([critic.extract_features(obs, critic.features_extractor), actions], dim=1)
    for e in range(2):
        h = x
        for i, layer in enumerate(critic.q_layers):
            h = h @ layer.weight[e] + layer.bias[e]
            if i < len(critic.q_layers) - 1:
                h = th.relu(h)
        assert th.allclose(q[e], h, atol=1e-5)
    assert th.allclose(critic.q1_forward(obs, actions), q[0], atol=1e-6)
    before = [p.clone() for p in critic.parameters()]
    model.learn(300)
    assert model._n_updates > 0
    assert all(not th.equal(a, b) for a, b in zip(before, critic.parameters(), strict=True))


def test_ensemble_critic_layer_norm_saves_and_matches_q1(tmp_path):
    import torch as th

    model = MBPO("EnsembleCriticPolicy", "Pendulum-v1", learning_starts=50, gradient_steps=2, rollouts_per_step=2,
                 model_train_freq=50, epoch_length=50, model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(8,)),
                 policy_kwargs=dict(net_arch=[16, 16], critic_layer_norm=True), seed=0)
    model.learn(100)
    names = [name for name, _ in model.critic.named_parameters()]
    assert "ln_weight.0" in names and "ln_bias.1" in names
    # the LayerNorm gains were trained (they start at 1)
    assert not th.allclose(model.critic.ln_weight[0], th.ones_like(model.critic.ln_weight[0]))
    obs, act = th.randn(5, 3), th.rand(5, 1) * 2 - 1
    assert th.allclose(model.critic(obs, act)[0], model.critic.q1_forward(obs, act))
    # normalised hidden units: a huge input does not blow the Q-value up the way it does without LayerNorm
    assert model.critic(obs * 1e4, act)[0].abs().max() < 1e3
    model.save(tmp_path / "ln")
    loaded = MBPO.load(tmp_path / "ln")
    assert loaded.policy.critic_layer_norm
    assert th.allclose(loaded.critic(obs, act)[0], model.critic(obs, act)[0])
