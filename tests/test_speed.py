"""The speed path (sb3_mbrl.common.sac_speed): cheaper SAC updates that must equal SB3's bit for bit."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.sac.policies import Actor
from stable_baselines3.sac.policies import MlpPolicy as SB3MlpPolicy

from sb3_mbrl import MBPO
from sb3_mbrl.common.sac_speed import FastActor, FastContinuousCritic, FastSACPolicy
from sb3_mbrl.mbpo.policies import EnsembleCriticSACPolicy

TINY_MBPO = dict(
    learning_starts=100,
    gradient_steps=2,
    batch_size=32,
    policy_kwargs=dict(net_arch=[16, 16]),
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)),
    model_fit_kwargs=dict(max_epochs=2, min_steps=0),
    model_train_freq=100,
    rollouts_per_step=4,
    epoch_length=100,
)


def _state(agent) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in agent.policy.state_dict().items()}


def _assert_equal_states(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not th.equal(a[k], b[k])]
    assert not different, f"parameters differ: {different}"


@pytest.mark.parametrize("share_features_extractor", [False, True])
def test_fast_sac_policy_is_bit_identical_to_sb3(share_features_extractor):
    """Same seed, same updates: every parameter of SB3's SAC with FastSACPolicy equals its MlpPolicy's."""
    states, ent = [], []
    for policy in (SB3MlpPolicy, FastSACPolicy):
        agent = SAC(
            policy,
            "Pendulum-v1",
            learning_starts=64,
            gradient_steps=2,
            batch_size=32,
            seed=3,
            device="cpu",
            policy_kwargs=dict(net_arch=[16, 16], share_features_extractor=share_features_extractor),
        )
        agent.learn(200)
        states.append(_state(agent))
        ent.append(agent.log_ent_coef.detach().clone())
    _assert_equal_states(*states)
    assert th.equal(ent[0], ent[1])


def test_fast_actor_matches_sb3_actor_and_its_log_prob():
    agent = SAC(FastSACPolicy, "Pendulum-v1", seed=0, device="cpu", policy_kwargs=dict(net_arch=[8]))
    assert isinstance(agent.actor, FastActor) and isinstance(agent.critic, FastContinuousCritic)
    assert isinstance(agent.critic_target, FastContinuousCritic)
    obs = th.randn(64, 3)
    th.manual_seed(1)
    actions, log_prob = agent.actor.action_log_prob(obs)
    th.manual_seed(1)
    ref_actions, ref_log_prob = Actor.action_log_prob(agent.actor, obs)  # SB3's own method on the same module
    assert th.equal(actions, ref_actions) and th.equal(log_prob, ref_log_prob)
    assert log_prob.shape == (64,)
    # and it is a proper density: the tanh-squashed Gaussian's log-prob, recomputed independently
    mean, log_std, _ = agent.actor.get_action_dist_params(obs)
    gaussian = th.atanh(actions.clamp(-1 + 1e-6, 1 - 1e-6))
    normal = th.distributions.Normal(mean, log_std.exp())
    expected = normal.log_prob(gaussian).sum(1) - th.log(1 - actions**2 + 1e-6).sum(1)
    assert th.allclose(log_prob, expected, atol=1e-3)


def test_fast_critic_gives_the_actor_gradient_without_critic_weight_gradients():
    agent = SAC(FastSACPolicy, "Pendulum-v1", seed=0, device="cpu", policy_kwargs=dict(net_arch=[8, 8]))
    critic = agent.critic
    obs = th.randn(16, 3)
    actions = th.rand(16, 1, requires_grad=True)
    q_fast = th.cat(critic(obs, actions), dim=1).min(dim=1).values.sum()
    (grad_fast,) = th.autograd.grad(q_fast, actions)
    # SB3's forward on the same modules: the same values, the same gradient for the actions
    q_ref = th.cat(super(FastContinuousCritic, critic).forward(obs, actions), dim=1).min(dim=1).values.sum()
    (grad_ref,) = th.autograd.grad(q_ref, actions, retain_graph=True)
    assert th.equal(q_fast.detach(), q_ref.detach()) and th.equal(grad_fast, grad_ref)
    q_ref.backward()
    assert all(p.grad is not None for p in critic.q_networks[0].parameters())
    critic.zero_grad(set_to_none=True)
    th.cat(critic(obs, actions), dim=1).sum().backward()
    assert all(p.grad is None for p in critic.parameters())
    # without a gradient on the actions (the critic's own loss) the weights get their gradients as before
    th.cat(critic(obs, actions.detach()), dim=1).sum().backward()
    assert all(p.grad is not None for p in critic.q_networks[0].parameters())


def test_mbpo_mlp_policy_is_the_fast_policy_and_equals_sb3s(tmp_path):
    """MBPO's "MlpPolicy" is FastSACPolicy; its learning equals MBPO with SB3's MlpPolicy bit for bit."""
    fast = MBPO("MlpPolicy", "Pendulum-v1", seed=5, device="cpu", **TINY_MBPO)
    assert isinstance(fast.policy, FastSACPolicy)
    fast.learn(250)
    ref = MBPO(SB3MlpPolicy, "Pendulum-v1", seed=5, device="cpu", **TINY_MBPO)
    assert type(ref.actor).__name__ == "Actor"
    ref.learn(250)
    _assert_equal_states(_state(fast), _state(ref))


def test_mbpo_fast_policy_save_load_continue_and_seeded_determinism(tmp_path):
    model = MBPO("MlpPolicy", "Pendulum-v1", seed=2, device="cpu", **TINY_MBPO)
    model.learn(150)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    actions, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "fast")
    loaded = MBPO.load(tmp_path / "fast", env=gym.make("Pendulum-v1"), device="cpu")
    assert isinstance(loaded.policy, FastSACPolicy) and isinstance(loaded.actor, FastActor)
    _assert_equal_states(_state(model), _state(loaded))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    loaded.learn(60, reset_num_timesteps=False)  # training goes on after the round trip
    assert loaded.num_timesteps == 210
    # the same seed gives the same run
    again = MBPO("MlpPolicy", "Pendulum-v1", seed=2, device="cpu", **TINY_MBPO)
    again.learn(150)
    _assert_equal_states(_state(model), _state(again))


def test_ensemble_critic_policy_uses_the_fast_actor():
    model = MBPO("EnsembleCriticPolicy", "Pendulum-v1", seed=0, device="cpu", **TINY_MBPO)
    assert isinstance(model.policy, EnsembleCriticSACPolicy) and isinstance(model.actor, FastActor)
    model.learn(120)


def test_gsde_falls_back_to_sb3s_actor_path():
    agent = SAC(
        FastSACPolicy,
        "Pendulum-v1",
        use_sde=True,
        learning_starts=32,
        batch_size=16,
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[8]),
    )
    agent.learn(64)
    actions, log_prob = agent.actor.action_log_prob(th.randn(4, 3))
    assert actions.shape == (4, 1) and log_prob.shape == (4,) and th.isfinite(log_prob).all()
