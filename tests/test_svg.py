"""SVG(H): the value gradient through the learned model, save/load, input errors, and a short learning check."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import SVG
from sb3_mbrl.common.model_gradients import frozen_parameters, reparameterized_step

TINY = dict(
    learning_starts=100,
    gradient_steps=1,
    batch_size=32,
    policy_kwargs=dict(net_arch=[16]),
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)),
    model_fit_kwargs=dict(max_epochs=2, min_steps=20),
    model_train_freq=100,
    rollouts_per_step=4,
    epoch_length=100,
)

# Smaller settings than the class defaults (networks, ensemble, imagined rollouts), with its horizon, temperature,
# learning rate and two gradient steps per env step
PENDULUM = dict(
    learning_starts=1000,
    policy_kwargs=dict(net_arch=[64, 64]),
    model_kwargs=dict(n_members=5, n_elites=3, hidden_sizes=(128, 128, 128)),
    rollouts_per_step=100,
)


def params(module: th.nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_long_unroll_gives_finite_clipped_actor_gradients():
    model = SVG("MlpPolicy", "Pendulum-v1", seed=0, max_grad_norm=1.0, **TINY)
    model.learn(200)  # two brief model fits, at steps 100 and 200
    assert model.model_based_state.n_fits == 2
    obs = model.replay_buffer.sample(64).observations
    ent_coef = model._ent_coef()
    model.dynamics_model.zero_grad(set_to_none=True)  # the fits leave their last gradients
    model.critic.zero_grad(set_to_none=True)
    # 50 imagined steps: the gradient reaches the actor through every model step, none reaches the model or critics
    with frozen_parameters(model.dynamics_model, model.critic):
        model.actor.optimizer.zero_grad()
        objective, log_prob = model.value_gradient_objective(obs, ent_coef, horizon=50)
        assert objective.shape == log_prob.shape == (64,)
        (-objective.mean()).backward()
    grads = [p.grad for p in model.actor.parameters()]
    assert all(g is not None and th.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in model.dynamics_model.parameters())
    assert all(p.grad is None for p in model.critic.parameters())
    assert all(p.requires_grad for p in model.dynamics_model.parameters())  # unfrozen again
    norm = th.nn.utils.clip_grad_norm_(model.actor.parameters(), model.max_grad_norm)
    assert math.isfinite(float(norm))
    assert float(th.nn.utils.get_total_norm([p.grad for p in model.actor.parameters()])) <= 1.0 + 1e-4

    # and train() itself with H = 50: finite steps, none skipped, the model untouched
    before = params(model.dynamics_model)
    model.horizon = 50
    model.train(gradient_steps=3, batch_size=32)
    assert model._svg_skipped_steps == 0
    assert all(th.isfinite(p).all() for p in model.actor.parameters())
    assert all(th.equal(v, model.dynamics_model.state_dict()[k]) for k, v in before.items())
    assert math.isfinite(model.logger.name_to_value["train/svg_grad_norm"])


def test_reparameterized_step_matches_sample():
    """With a deterministic ensemble and the mean propagation, the differentiable step is the model's own step."""
    model = SVG("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    model.learn(150)
    dm = model.dynamics_model
    obs = th.as_tensor(model.replay_buffer.sample_real_obs(8), dtype=th.float32)
    action = th.rand(8, 1) * 2 - 1
    dm.n_elites, elite_idx = 1, dm.elite_idx  # one elite: the member assignment is fixed
    dm.elite_idx = elite_idx[:1]
    step = reparameterized_step(dm, obs.requires_grad_(), action.requires_grad_())
    sample = dm.sample(obs.detach(), action.detach(), propagation="fixed", deterministic=True)
    assert th.allclose(step.next_obs, sample.next_obs, atol=1e-5) and th.allclose(step.reward, sample.reward, atol=1e-5)
    step.reward.sum().backward()
    assert action.grad is not None and th.isfinite(action.grad).all() and obs.grad is not None


def test_value_lambda_weights_the_h_step_estimates():
    """value_lambda < 1: the objective is (1 - lambda) sum_{h<H} lambda^h R_h + lambda^H R_H over one imagined path,
    where R_h is the objective of horizon h alone (the same random draws for its first h steps); lambda = 0 is SAC's
    actor objective R_0 = min Q(s_0, a_0) - alpha log pi(a_0 | s_0)."""
    model = SVG("MlpPolicy", "Pendulum-v1", seed=0, horizon=3, **TINY)
    model.learn(150)
    obs = model.replay_buffer.sample(16).observations
    ent_coef = model._ent_coef()

    def objective(lam: float, horizon: int) -> th.Tensor:
        model.value_lambda = lam
        th.manual_seed(7)
        with th.no_grad():
            return model.value_gradient_objective(obs, ent_coef, horizon)[0]

    estimates = [objective(1.0, h) for h in range(4)]  # R_0 .. R_3
    assert not th.allclose(estimates[0], estimates[3])  # the model steps change the estimate
    lam = 0.6
    expected = sum((1 - lam) * lam**h * estimates[h] for h in range(3)) + lam**3 * estimates[3]
    assert th.allclose(objective(lam, 3), expected, atol=1e-5)
    th.manual_seed(7)
    with th.no_grad():
        action, log_prob = model.actor.action_log_prob(obs)
        sac = th.min(th.cat(model.critic(obs, action), dim=1), dim=1).values - ent_coef * log_prob
    assert th.allclose(objective(0.0, 3), sac, atol=1e-6) and th.allclose(estimates[0], sac, atol=1e-6)


def test_termination_gradient_flows_through_the_learned_head():
    """termination_gradient=True: the learned termination probability keeps its graph to the action (the actor can
    learn to avoid terminating); without it, or with a known termination function, the flag carries no gradient."""
    model = SVG("MlpPolicy", "Pendulum-v1", seed=0, learn_termination=True, termination_gradient=True, **TINY)
    model.learn(150)
    dm = model.dynamics_model
    obs = th.as_tensor(model.replay_buffer.sample_real_obs(8), dtype=th.float32)
    action = (th.rand(8, 1) * 2 - 1).requires_grad_()
    with frozen_parameters(dm):
        step = reparameterized_step(dm, obs, action, termination_gradient=True)
        step.terminal.sum().backward()
    assert action.grad is not None and float(action.grad.abs().sum()) > 0
    assert not reparameterized_step(dm, obs, action).terminal.requires_grad
    model.train(gradient_steps=2, batch_size=32)  # the actor's step with the graph through the head
    assert model._svg_skipped_steps == 0 and all(th.isfinite(p).all() for p in model.actor.parameters())
    with pytest.raises(ValueError, match="add learn_termination=True"):
        SVG("MlpPolicy", "Pendulum-v1", termination_gradient=True, **TINY)


def test_save_load_keeps_model_and_predictions(tmp_path):
    model = SVG("MlpPolicy", "Pendulum-v1", seed=0, horizon=2, value_lambda=0.5, **TINY)
    model.learn(200)
    path = tmp_path / "svg.zip"
    model.save(path)
    loaded = SVG.load(path, env=model.get_env())
    assert loaded.horizon == 2 and loaded.max_grad_norm == model.max_grad_norm and loaded.value_lambda == 0.5
    assert loaded.model_based_state.n_fits == model.model_based_state.n_fits
    for name, a, b in (("dynamics_model", model.dynamics_model, loaded.dynamics_model),
                       ("policy", model.policy, loaded.policy)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys(), name
        assert all(th.equal(sa[k], sb[k]) for k in sa), name
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    act = np.zeros((5, 1), np.float32)
    a = model.dynamics_model.sample(obs, act, "fixed", deterministic=True)
    b = loaded.dynamics_model.sample(obs, act, "fixed", deterministic=True)
    assert th.equal(a.next_obs, b.next_obs) and th.equal(a.reward, b.reward)
    loaded.learn(100, reset_num_timesteps=False)  # and it trains on
    assert loaded.model_based_state.n_fits == 3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(horizon=0), "horizon must be an integer >= 1"),
        (dict(horizon=2.5), "horizon must be an integer >= 1"),
        (dict(horizon=True), "horizon must be an integer >= 1"),
        (dict(max_grad_norm=0.0), "max_grad_norm must be a number > 0"),
        (dict(max_grad_norm=-1), "max_grad_norm must be a number > 0"),
        (dict(value_lambda=1.5), "value_lambda must be a number in"),
        (dict(value_lambda=-0.1), "value_lambda must be a number in"),
        (dict(use_sde=True), "use_sde"),
        (dict(model_kwargs=dict(n_components=2, probabilistic=True)), "n_components"),
        (dict(real_ratio=0.0), "real_ratio"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SVG("MlpPolicy", "Pendulum-v1", **kwargs)


def test_discrete_actions_refused():
    with pytest.raises(ValueError, match="SVG needs a Box action space"):
        SVG("MlpPolicy", "CartPole-v1")


def test_goal_env_refused():
    from sb3_mbrl.common.envs import GoalPointReachEnv

    with pytest.raises(ValueError, match="SVG needs a flat Box observation space"):
        SVG("MlpPolicy", GoalPointReachEnv())


# 511 s of wall time on the shared 2-core machine (load about 5): over the default run's budget, hence slow
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:.*before learning_starts")
def test_svg_learns_pendulum():
    """Mean deterministic return > -600 (random: about -1200) within 2,500 env steps, 2 gradient steps per step."""
    model = SVG("MlpPolicy", "Pendulum-v1", seed=0, **PENDULUM)
    eval_env = gym.make("Pendulum-v1")
    eval_env.reset(seed=123)
    returns = []
    while model.num_timesteps < 2500:
        model.learn(500, reset_num_timesteps=model.num_timesteps == 0)
        mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True, warn=False)
        returns.append((model.num_timesteps, mean_return))
        if mean_return > -600:
            break
    assert returns[-1][1] > -600, returns
    assert model._n_updates <= 2 * model.num_timesteps
    assert model._svg_skipped_steps == 0


class _Point1D(gym.Env):
    """x' = clip(x + 0.1 a, -1, 1), reward -x^2, 40 steps from x ~ U(-1, 1): doing nothing scores about -13."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = self.np_random.uniform(-1, 1, 1).astype(np.float32), 0
        return self.x.copy(), {}

    def step(self, action):
        self.x = np.clip(self.x + 0.1 * np.clip(action, -1, 1), -1, 1).astype(np.float32)
        self.t += 1
        return self.x.copy(), float(-self.x[0] ** 2), False, self.t >= 40, {}


@pytest.mark.filterwarnings("ignore:.*before learning_starts")
def test_svg_learns_point_mass():
    """The default run's learning check: on a smooth 1-D reaching task (the user's own env, with the termination
    function a user writes) SVG drives the point to 0 within 400 env steps; the zero action scores about -13."""
    never = lambda obs, action, next_obs: th.zeros(len(obs), dtype=th.bool)  # noqa: E731
    model = SVG("MlpPolicy", _Point1D(), seed=0, learning_starts=200, policy_kwargs=dict(net_arch=[32, 32]),
                model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32, 32)),
                model_fit_kwargs=dict(min_steps=100), model_train_freq=100, rollouts_per_step=20, termination_fn=never)
    eval_env = _Point1D()
    eval_env.reset(seed=5)
    zero_action = float(np.mean([-40 * x**2 for x in np.random.default_rng(0).uniform(-1, 1, 1000)]))
    model.learn(400)
    mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=20, deterministic=True, warn=False)
    assert mean_return > -3.0 > zero_action, (mean_return, zero_action)
    assert model._n_updates <= 2 * model.num_timesteps and model._svg_skipped_steps == 0
