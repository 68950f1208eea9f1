"""Trajectory optimisers (CEM, iCEM, MPPI, random shooting) and particle-based trajectory evaluation."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
import torch as th

from sb3_mbrl.common.envs.point_mass import PointMassEnv, PointMassTrueDynamics, point_mass_reward
from sb3_mbrl.common.planning import (
    CEMOptimizer,
    DynamicsModelProtocol,
    ICEMOptimizer,
    MPPIOptimizer,
    RandomShootingOptimizer,
    TrajectoryOptimizer,
    colored_noise,
    evaluate_action_sequences,
    shift_plan,
    trajectory_objective,
    truncated_standard_normal,
)

LOW = np.array([-1.0, -2.0], dtype=np.float32)
HIGH = np.array([1.0, 0.5], dtype=np.float32)
A_STAR = th.tensor([[0.3, -1.2], [-0.6, 0.1], [0.8, -0.4]])  # (H=3, A=2), inside the bounds


def quadratic(target: th.Tensor):
    def objective(actions: th.Tensor) -> th.Tensor:
        return -((actions - target) ** 2).sum(dim=(1, 2))

    return objective


def make_optimizer(name: str, horizon: int, seed: int = 0, low=LOW, high=HIGH, **kwargs) -> TrajectoryOptimizer:
    generator = th.Generator().manual_seed(seed)
    classes = {"cem": CEMOptimizer, "cem_clipped": CEMOptimizer, "cem_bounds": CEMOptimizer, "icem": ICEMOptimizer}
    classes["mppi"] = MPPIOptimizer
    if name == "rs":
        return RandomShootingOptimizer(low, high, horizon=horizon, generator=generator, **kwargs)
    if name == "cem_clipped":
        kwargs.setdefault("sampling", "clipped")
    if name == "cem_bounds":
        kwargs.setdefault("sampling", "truncated_bounds")
    return classes[name](low, high, horizon=horizon, generator=generator, **kwargs)


OPTIMIZERS = ["cem", "cem_clipped", "cem_bounds", "icem", "mppi", "rs"]

# (kwargs, tolerance on the largest absolute error of the plan) for the quadratic objective; settings and
# tolerances checked over 30 seeds (worst errors: cem 0.016, cem_clipped 0.003, cem_bounds 0.005, icem 0.022,
# mppi 0.035, rs 0.48 in norm)
QUADRATIC_SETTINGS = {
    # PETS's truncation shrinks the std near the bounds (A_STAR has 0.8 for a bound of 1): needs a slower alpha
    "cem": (dict(population_size=300, iterations=10, alpha=0.3), 0.03),
    "cem_clipped": (dict(population_size=200, iterations=10), 0.02),
    "cem_bounds": (dict(population_size=200, iterations=10), 0.02),
    "icem": (dict(population_size=300, n_elites=30, iterations=10, alpha=0.3, min_population=150), 0.04),
    "mppi": (dict(population_size=200, iterations=15, temperature=0.05, noise_std=0.05), 0.05),
    # random shooting cannot refine: the best of 20000 uniform samples in 6 dimensions, checked on its norm
    "rs": (dict(population_size=20000), None),
}


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_quadratic_optimum(name):
    kwargs, tol = QUADRATIC_SETTINGS[name]
    opt = make_optimizer(name, horizon=3, **kwargs)
    plan = opt.optimize(quadratic(A_STAR))
    assert plan.shape == (3, 2)
    error = plan - A_STAR
    if tol is None:
        # a uniform sample is ~1.9 away on average (norm over the 6 entries), the best of 20000 ~0.3
        assert error.norm() < 0.6
    else:
        assert error.abs().max() < tol, f"{name}: plan {plan} far from {A_STAR}"
    stats = opt.last_stats
    assert stats["best_return"] <= 0.0 and math.isfinite(stats["best_return"])
    assert stats["evaluations"] >= stats["population"] >= 1


def test_icem_best_sequence_and_decay():
    opt = make_optimizer("icem", horizon=3, population_size=100, n_elites=10, iterations=4, keep_elite_fraction=0.3)
    sizes = []

    def objective(actions):
        sizes.append(actions.shape[0])
        return quadratic(A_STAR)(actions)

    plan = opt.optimize(objective)
    # fresh samples shrink by 1.25 per iteration (100, 80, 64, 51), + 3 kept elites after the first, + the mean last
    assert sizes == [100, 80 + 3, 64 + 3, 51 + 3 + 1]
    # the returned plan is the best sequence evaluated
    assert math.isclose(quadratic(A_STAR)(plan[None]).item(), opt.last_stats["best_return"], rel_tol=1e-5)
    # the population never shrinks below min_population
    opt = make_optimizer("icem", horizon=3, population_size=100, n_elites=10, iterations=8, min_population=40)
    assert [opt.population_at(i) for i in range(8)] == [100, 80, 64, 51, 41, 40, 40, 40]


def run_point_mass(opt: TrajectoryOptimizer, steps: int) -> list[float]:
    model = PointMassTrueDynamics()
    env = PointMassEnv(start=(1.0, -0.8))
    obs, _ = env.reset(seed=0)
    plan = None
    distances = []
    for _ in range(steps):
        init = None if plan is None else shift_plan(plan, opt.action_center)
        plan = opt.optimize(trajectory_objective(model, th.as_tensor(obs), n_particles=1), init)
        obs, _, _, _, _ = env.step(plan[0].numpy())
        distances.append(float(np.linalg.norm(obs[:2])))
    return distances


POINT_MASS_SETTINGS = {
    "cem": dict(population_size=100, iterations=3),
    "cem_clipped": dict(population_size=100, iterations=3),
    "cem_bounds": dict(population_size=100, iterations=3),
    "icem": dict(population_size=100, n_elites=10),
    "mppi": dict(population_size=100, temperature=0.1),
    "rs": dict(population_size=500),
}


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_point_mass_reaches_goal(name):
    opt = make_optimizer(name, horizon=10, low=[-1.0, -1.0], high=[1.0, 1.0], **POINT_MASS_SETTINGS[name])
    distances = run_point_mass(opt, steps=35)
    # starts 1.28 away; a double integrator with |a| <= 1 needs ~2 s (20 steps) to get there and stop
    first_hit = next((k for k, d in enumerate(distances) if d < 0.1), None)
    assert first_hit is not None and first_hit < 30, f"{name}: min distance {min(distances):.3f}"
    assert max(distances[-5:]) < 0.1, f"{name} did not stay at the goal: {distances[-5:]}"


def test_point_mass_needs_planning():
    """The negative control of the test above: doing nothing (or pushing the wrong way) never reaches the goal."""
    env = PointMassEnv(start=(1.0, -0.8))
    obs, _ = env.reset(seed=0)
    for _ in range(35):
        obs, *_ = env.step(np.array([1.0, -1.0], dtype=np.float32))
    assert np.linalg.norm(obs[:2]) > 1.28


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_bounds_respected(name):
    """Every candidate and every plan stays inside the bounds, even when the optimum lies outside them."""
    low, high = th.tensor([-0.5, 0.0, -3.0]), th.tensor([0.5, 2.0, -1.0])
    opt = make_optimizer(name, horizon=6, low=low, high=high, **{"population_size": 64})
    seen = []
    target = th.tensor([2.0, -1.0, 0.0]).expand(6, 3)

    def objective(actions):
        seen.append(actions.clone())
        return quadratic(target)(actions)

    plans = [opt.optimize(objective)]
    # warm-started MPC steps (iCEM also carries shifted elites)
    for _ in range(3):
        plans.append(opt.optimize(objective, shift_plan(plans[-1], opt.action_center)))
    for tensor in seen + plans:
        assert (tensor >= low).all() and (tensor <= high).all()
    # the optimum is the corner (0.5, 0.0, -1.0): every plan beats the centre of the box
    center_return = quadratic(target)(opt.action_center.expand(1, 6, 3))
    assert all((quadratic(target)(plan[None]) > center_return).all() for plan in plans)


def test_cem_mean_on_bound():
    """PETS's truncation cannot leave a mean that sits on a bound; the exact truncation at the bounds can."""
    target = th.full((2, 1), -0.5)
    for sampling, escapes in (("truncated", False), ("truncated_bounds", True), ("clipped", True)):
        opt = make_optimizer("cem", horizon=2, low=[-1.0], high=[1.0], population_size=100, iterations=10, sampling=sampling)
        plan = opt.optimize(quadratic(target), init_mean=th.ones(2, 1))
        # from 1.0 towards -0.5: escaping means covering at least a third of the way (checked over 20 seeds)
        assert (plan.max() < 0.5) == escapes, f"{sampling}: {plan.flatten()}"
        if not escapes:
            assert plan.min() > 0.999


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_same_seed_same_plan(name):
    def plans(seed):
        opt = make_optimizer(name, horizon=4, seed=seed, population_size=50)
        first = opt.optimize(quadratic(A_STAR.repeat(2, 1)[:4]))
        second = opt.optimize(quadratic(A_STAR.repeat(2, 1)[:4]), shift_plan(first, opt.action_center))
        return first, second

    a, b, c = plans(1), plans(1), plans(2)
    assert th.equal(a[0], b[0]) and th.equal(a[1], b[1])
    assert not th.equal(a[0], c[0])


def test_shift_plan():
    plan = th.arange(12, dtype=th.float32).view(4, 3)
    shifted = shift_plan(plan, th.tensor([-1.0, -2.0, -3.0]))
    assert th.equal(shifted[:3], plan[1:])
    assert th.equal(shifted[3], th.tensor([-1.0, -2.0, -3.0]))
    assert th.equal(plan, th.arange(12, dtype=th.float32).view(4, 3))  # the input is untouched
    assert th.equal(shift_plan(plan, 0.5)[3], th.full((3,), 0.5))


def test_warm_start_is_used():
    """One CEM iteration from a warm start at the optimum stays there; from the centre it cannot get there."""
    target = A_STAR
    cold = make_optimizer("cem", horizon=3, population_size=50, iterations=1, init_std=0.05).optimize(quadratic(target))
    warm = make_optimizer("cem", horizon=3, population_size=50, iterations=1, init_std=0.05).optimize(
        quadratic(target), init_mean=target
    )
    # one iteration moves the mean by at most 2 std (0.25 here): warm stays within that of the target, cold cannot
    # reach it (the target is up to 0.8 from the centre)
    assert (warm - target).abs().max() < 0.15
    assert (cold - target).abs().max() > 0.5
    with pytest.raises(ValueError, match=r"\(H, A\) = \(3, 2\)"):
        make_optimizer("cem", horizon=3).optimize(quadratic(target), init_mean=th.zeros(2, 2))


def test_icem_carries_shifted_elites_between_steps():
    opt = make_optimizer("icem", horizon=5, population_size=40, n_elites=10, iterations=2, keep_elite_fraction=0.3)
    populations = []

    def objective(actions):
        populations.append(actions.clone())
        return quadratic(th.zeros(5, 2))(actions)

    opt.optimize(objective)
    elites = opt._step_elites.clone()
    assert elites.shape == (3, 5, 2)
    n_first = len(populations)
    opt.optimize(objective)
    first = populations[n_first]
    assert first.shape[0] == 40 + 3
    # the carried elites are the previous ones shifted by one step
    assert th.equal(first[40:, :-1], elites[:, 1:])
    opt.reset()
    opt.optimize(objective)
    assert populations[n_first + 2].shape[0] == 40  # no memory after reset()


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0, 3.0])
def test_colored_noise_spectrum(beta):
    horizon = 64
    noise = colored_noise(beta, 4000, horizon, 2, generator=th.Generator().manual_seed(0))
    assert noise.shape == (4000, horizon, 2)
    # unit variance per entry, whatever beta
    assert abs(noise.var().item() - 1.0) < 0.05
    # power spectrum along time ~ 1 / f^beta: log-log slope over the non-zero frequencies
    power = th.fft.rfft(noise, dim=1).abs().square().mean(dim=(0, 2))
    k = th.arange(1, horizon // 2 + 1, dtype=th.float32)
    x, y = k.log(), power[1:].log()
    slope = ((x - x.mean()) * (y - y.mean())).sum() / (x - x.mean()).square().sum()
    assert abs(slope.item() + beta) < 0.1, f"slope {slope.item():.3f} for beta={beta}"
    # the channels are independent
    corr = th.corrcoef(th.stack([noise[:, 10, 0], noise[:, 10, 1]]))[0, 1]
    assert abs(corr.item()) < 0.06


def test_colored_noise_odd_horizon_and_short():
    for horizon in (1, 2, 7):
        noise = colored_noise(2.0, 20000, horizon, 1, generator=th.Generator().manual_seed(1))
        assert noise.shape == (20000, horizon, 1)
        assert abs(noise.var().item() - 1.0) < 0.05


def test_icem_colored_noise_is_smoother():
    def roughness(beta):
        opt = make_optimizer("icem", horizon=30, low=[-10.0], high=[10.0], noise_beta=beta, population_size=500)
        samples = opt._sample(th.zeros(30, 1), th.ones(30, 1), 500)
        return (samples[:, 1:] - samples[:, :-1]).square().mean().item()

    assert roughness(0.0) > 1.5  # white noise: E[(x_t+1 - x_t)^2] = 2
    assert roughness(3.0) < 0.2


def test_truncated_normal():
    z = truncated_standard_normal((200000,), 2.0, generator=th.Generator().manual_seed(0))
    assert z.abs().max() <= 2.0
    assert abs(z.mean().item()) < 0.01
    phi = math.exp(-2.0) / math.sqrt(2 * math.pi)
    expected_var = 1.0 - 2 * 2.0 * phi / math.erf(2.0 / math.sqrt(2.0))  # variance of N(0, 1) truncated to [-2, 2]
    assert abs(z.var().item() - expected_var) < 0.01


def test_cem_truncated_std_bounded_near_bounds():
    """PETS's bound: near a bound the sampling std shrinks to half the distance, so no sample needs clipping."""
    opt = make_optimizer("cem", horizon=2, low=[-1.0], high=[1.0], population_size=5000, init_std=0.5)
    mean = th.full((2, 1), 0.9)
    samples = opt._sample(mean, th.ones(2, 1), 5000)
    assert samples.max() <= 1.0 and samples.min() >= 0.8 - 1e-6
    # not clamped: no mass piles up on the bound
    assert (samples == 1.0).float().mean() < 0.001
    clipped = make_optimizer("cem_clipped", horizon=2, low=[-1.0], high=[1.0], population_size=5000)
    assert (clipped._sample(mean, th.ones(2, 1), 5000) == 1.0).float().mean() > 0.3


def test_objective_validation():
    opt = make_optimizer("cem", horizon=3, population_size=10)
    with pytest.raises(ValueError, match=r"expected \(10,\)"):
        opt.optimize(lambda a: th.zeros(10, 2))
    with pytest.raises(FloatingPointError, match="NaN or inf"):
        opt.optimize(lambda a: th.full((a.shape[0],), float("nan")))
    with pytest.raises(ValueError, match="strictly below"):
        CEMOptimizer([1.0], [0.0])


def test_optimizer_stats_and_clipped_mppi_filter():
    opt = make_optimizer("mppi", horizon=8, population_size=300, filter_coefficient=0.5)
    noise = opt._noise()
    # PDDM filter: stationary variance beta / (2 - beta) of the white one, strong correlation between steps
    white_var = (opt.noise_std * opt.action_range) ** 2
    ratio = noise[:, -1].var(dim=0) / white_var
    assert th.allclose(ratio, th.full((2,), 0.5 / 1.5), atol=0.08)
    opt.optimize(quadratic(th.zeros(8, 2)))
    stats = opt.last_stats
    assert 1.0 <= stats["effective_sample_size"] <= 300.0
    assert stats["weighted_return"] >= stats["return_mean"]


# ----------------------------------------------------------------------------------------------------
# Trajectory evaluation
# ----------------------------------------------------------------------------------------------------


class Sample(NamedTuple):
    next_obs: th.Tensor
    reward: th.Tensor
    terminated: th.Tensor
    disagreement: th.Tensor | None


class MemberModel:
    """
    Fake ensemble: member ``m`` moves obs[0] by ``m + 1`` per step; its reward is ``action[0] + m``.

    ``"fixed"`` uses member ``row % n_elites`` as the protocol says; ``"random"`` draws members from the generator.
    """

    def __init__(self, n_elites: int, terminate_at: float | None = None, nan_at_step: int | None = None):
        self.n_elites = n_elites
        self.terminate_at = terminate_at
        self.nan_at_step = nan_at_step
        self.calls: list[tuple[str, int]] = []

    def sample(self, obs, action, propagation="random", deterministic=False, generator=None):
        batch = obs.shape[0]
        self.calls.append((propagation, batch))
        if propagation == "fixed":
            member = th.arange(batch) % self.n_elites
        elif propagation == "random":
            member = th.randint(0, self.n_elites, (batch,), generator=generator)
        else:
            member = th.full((batch,), (self.n_elites - 1) / 2.0)
        next_obs = obs.clone()
        next_obs[:, 0] += member + 1
        if self.nan_at_step is not None and len(self.calls) - 1 == self.nan_at_step:
            next_obs[0, 0] = float("nan")
        reward = action[:, 0] + member
        if self.terminate_at is None:
            terminated = th.zeros(batch, dtype=th.bool)
        else:
            terminated = next_obs[:, 0] >= self.terminate_at
        return Sample(next_obs, reward.float(), terminated, None)


def constant_sequences(values, horizon=4):
    return th.tensor(values, dtype=th.float32)[:, None, None].expand(len(values), horizon, 1).contiguous()


def test_fake_model_satisfies_protocol():
    assert isinstance(MemberModel(3), DynamicsModelProtocol)
    assert isinstance(PointMassTrueDynamics(), DynamicsModelProtocol)


def test_fixed_propagation_keeps_members_and_averages_particles():
    model = MemberModel(n_elites=3)
    seqs = constant_sequences([0.0, 10.0])  # N=2, H=4
    obs = th.zeros(1)
    returns = evaluate_action_sequences(model, obs, seqs, n_particles=6, propagation="fixed")
    # particle p of each sequence uses member p % 3 at every step: mean member = 1, reward = a + 1 per step
    assert th.allclose(returns, th.tensor([4 * (0.0 + 1.0), 4 * (10.0 + 1.0)]))
    assert model.calls == [("fixed", 12)] * 4

    # the rows keep their order through the rollout: with a state-dependent reward, row r ends at 4 * (r % 3 + 1)
    def reward_fn(obs, action, next_obs):
        return next_obs[:, 0]

    returns = evaluate_action_sequences(MemberModel(3), obs, seqs, n_particles=3, propagation="fixed", reward_fn=reward_fn)
    # sum over t of t * (m + 1) = 10 (m + 1); mean over m in {0, 1, 2}: 20
    assert th.allclose(returns, th.tensor([20.0, 20.0]))


def test_random_and_mean_propagation():
    seqs = constant_sequences([0.0, 1.0, 2.0])
    obs = th.zeros(1)
    g1, g2 = th.Generator().manual_seed(3), th.Generator().manual_seed(3)
    r1 = evaluate_action_sequences(MemberModel(5), obs, seqs, n_particles=500, propagation="random", generator=g1)
    r2 = evaluate_action_sequences(MemberModel(5), obs, seqs, n_particles=500, propagation="random", generator=g2)
    assert th.equal(r1, r2)
    # members uniform in {0..4}: expected return 4 * (a + 2), standard error sqrt(4 * 2 / 500) = 0.13
    assert th.allclose(r1, 4 * (th.tensor([0.0, 1.0, 2.0]) + 2.0), atol=0.6)
    assert not th.allclose(r1 - 4 * th.tensor([0.0, 1.0, 2.0]), th.full((3,), r1[0].item()))  # particles differ
    rm = evaluate_action_sequences(MemberModel(5), obs, seqs, n_particles=2, propagation="mean")
    assert th.allclose(rm, 4 * (th.tensor([0.0, 1.0, 2.0]) + 2.0))
    with pytest.raises(ValueError, match="propagation"):
        evaluate_action_sequences(MemberModel(5), obs, seqs, propagation="ts1")


@pytest.mark.parametrize("use_fn", [False, True])
def test_termination_masks_later_rewards(use_fn):
    # member m moves by m + 1 per step; terminate once obs[0] >= 3: member 0 at step 3, member 1 at step 2,
    # member 2 at step 1 (1-based): they collect 3, 2 and 1 rewards of 1 (action 1, member part removed below)
    seqs = constant_sequences([1.0], horizon=6)

    def reward_fn(obs, action, next_obs):
        return th.ones(obs.shape[0])

    def termination_fn(obs, action, next_obs):
        return next_obs[:, 0] >= 3.0

    model = MemberModel(3, terminate_at=None if use_fn else 3.0)
    returns = evaluate_action_sequences(
        model,
        th.zeros(1),
        seqs,
        n_particles=3,
        propagation="fixed",
        reward_fn=reward_fn,
        termination_fn=termination_fn if use_fn else None,
    )
    assert th.allclose(returns, th.tensor([(3.0 + 2.0 + 1.0) / 3.0]))


def test_model_divergence_after_termination_is_ignored():
    """A terminated particle's state is frozen: NaN predictions for it later do not raise or leak into returns."""

    class DivergesAfterTermination(MemberModel):
        def sample(self, obs, action, propagation="random", deterministic=False, generator=None):
            out = super().sample(obs, action, propagation, deterministic, generator)
            next_obs = th.where(obs[:, :1] >= 3.0, th.full_like(obs, float("nan")), out.next_obs)
            return out._replace(next_obs=next_obs)

    model = DivergesAfterTermination(3, terminate_at=3.0)
    seqs = constant_sequences([0.0], horizon=6)
    returns = evaluate_action_sequences(
        model, th.zeros(1), seqs, n_particles=3, propagation="fixed", reward_fn=lambda o, a, n: th.ones(o.shape[0])
    )
    assert th.allclose(returns, th.tensor([2.0]))


def test_bad_user_fn_shapes_raise_with_expected_shape():
    seqs = constant_sequences([0.0, 1.0])  # N=2, P=4 -> 8 rows
    model = MemberModel(2)
    with pytest.raises(ValueError, match=r"expected \(8,\)"):
        evaluate_action_sequences(model, th.zeros(1), seqs, n_particles=4, reward_fn=lambda o, a, n: th.ones(8, 2))
    with pytest.raises(ValueError, match=r"expected \(8,\)"):
        evaluate_action_sequences(
            model, th.zeros(1), seqs, n_particles=4, termination_fn=lambda o, a, n: th.zeros(4, dtype=th.bool)
        )
    with pytest.raises(TypeError, match="torch.Tensor"):
        evaluate_action_sequences(model, th.zeros(1), seqs, n_particles=4, reward_fn=lambda o, a, n: np.ones(8))
    # a trailing singleton dimension is accepted
    out = evaluate_action_sequences(model, th.zeros(1), seqs, n_particles=4, reward_fn=lambda o, a, n: th.ones(8, 1))
    assert th.allclose(out, th.full((2,), 4.0))


def test_nan_raises():
    seqs = constant_sequences([0.0, 1.0])
    with pytest.raises(FloatingPointError, match="next observations"):
        evaluate_action_sequences(MemberModel(2, nan_at_step=2), th.zeros(1), seqs, n_particles=2)
    with pytest.raises(FloatingPointError, match="NaN or inf"):
        evaluate_action_sequences(
            MemberModel(2), th.zeros(1), seqs, n_particles=2, reward_fn=lambda o, a, n: th.full((4,), float("inf"))
        )

    class NaNReward(MemberModel):
        def sample(self, *args, **kwargs):
            out = super().sample(*args, **kwargs)
            return out._replace(reward=th.full_like(out.reward, float("nan")))

    with pytest.raises(FloatingPointError, match="rewards"):
        evaluate_action_sequences(NaNReward(2), th.zeros(1), seqs, n_particles=2)
    # and the planner does not swallow it
    opt = make_optimizer("cem", horizon=4, low=[-1.0], high=[1.0], population_size=8)
    with pytest.raises(FloatingPointError):
        opt.optimize(lambda a: evaluate_action_sequences(NaNReward(2), th.zeros(1), a, n_particles=2))


def test_trajectory_objective_binds_arguments():
    seqs = constant_sequences([0.0, 1.0, 2.0])
    objective = trajectory_objective(MemberModel(3), th.zeros(1), n_particles=3, propagation="fixed")
    direct = evaluate_action_sequences(MemberModel(3), th.zeros(1), seqs, n_particles=3, propagation="fixed")
    assert th.equal(objective(seqs), direct)
    assert th.allclose(direct, 4 * (th.tensor([0.0, 1.0, 2.0]) + 1.0))


def test_fixed_propagation_warns_when_particles_not_multiple_of_elites():
    with pytest.warns(UserWarning, match="multiple"):
        evaluate_action_sequences(MemberModel(3), th.zeros(1), constant_sequences([0.0]), n_particles=4)


def test_point_mass_true_dynamics_matches_env():
    env = PointMassEnv()
    obs, _ = env.reset(seed=0)
    model = PointMassTrueDynamics()
    rng = np.random.default_rng(0)
    for _ in range(10):
        action = rng.uniform(-1, 1, size=2).astype(np.float32)
        out = model.sample(th.as_tensor(obs)[None], th.as_tensor(action)[None])
        next_obs, reward, *_ = env.step(action)
        assert np.allclose(out.next_obs[0].numpy(), next_obs, atol=1e-6)
        assert math.isclose(out.reward.item(), reward, rel_tol=1e-5, abs_tol=1e-6)
        assert math.isclose(
            point_mass_reward(th.as_tensor(obs), th.as_tensor(action), th.as_tensor(next_obs)).item(), reward, abs_tol=1e-5
        )
        obs = next_obs


def test_autocast_bf16_close_to_fp32():
    class LinearModel:
        n_elites = 1

        def __init__(self):
            self.net = th.nn.Linear(3, 2)
            th.nn.init.constant_(self.net.weight, 0.1)
            th.nn.init.constant_(self.net.bias, 0.0)

        def sample(self, obs, action, propagation="random", deterministic=False, generator=None):
            delta = self.net(th.cat([obs, action], dim=-1))
            next_obs = obs + delta
            return Sample(next_obs, -next_obs.square().sum(-1), th.zeros(obs.shape[0], dtype=th.bool), None)

    model = LinearModel()
    seqs = th.rand(16, 5, 1, generator=th.Generator().manual_seed(0)) * 2 - 1
    obs = th.tensor([0.5, -0.3])
    ref = evaluate_action_sequences(model, obs, seqs, n_particles=1)
    bf16 = evaluate_action_sequences(model, obs, seqs, n_particles=1, autocast_dtype=th.bfloat16)
    assert bf16.dtype == th.float32
    assert th.allclose(bf16, ref, rtol=3e-2, atol=3e-2)
    assert not th.equal(bf16, ref)  # the autocast path was really taken


def test_with_the_ensemble_dynamics_model():
    """The real dynamics model (sb3_mbrl.common.models) through the evaluator; skipped where it is not there yet."""
    models = pytest.importorskip("sb3_mbrl.common.models.dynamics")
    import gymnasium as gym

    from sb3_mbrl.common import tasks

    env = gym.make("sb3_mbrl/CartPoleSwingUp-v0")
    model = models.EnsembleDynamicsModel(
        env.observation_space,
        env.action_space,
        n_members=4,
        n_elites=2,
        hidden_sizes=(32, 32),
        learn_reward=False,
        reward_fn=tasks.get_reward_fn(env),
        termination_fn=tasks.get_termination_fn(env),
        device="cpu",
    )
    assert isinstance(model, DynamicsModelProtocol)
    obs, _ = env.reset(seed=0)
    seqs = th.rand(8, 5, 1, generator=th.Generator().manual_seed(0)) * 6 - 3

    def evaluate(propagation, seed):
        gen = th.Generator().manual_seed(seed)
        return evaluate_action_sequences(
            model,
            obs,
            seqs,
            n_particles=4,
            propagation=propagation,
            deterministic=True,
            generator=gen,
            reward_fn=tasks.get_reward_fn(env),
        )

    fixed = evaluate("fixed", 1)
    assert fixed.shape == (8,) and th.isfinite(fixed).all()
    # deterministic members: "fixed" does not depend on the generator, "random" (TS1) does
    assert th.equal(fixed, evaluate("fixed", 2))
    assert not th.equal(evaluate("random", 1), evaluate("random", 2))
    plan = CEMOptimizer(env.action_space.low, env.action_space.high, horizon=5, population_size=16, iterations=2).optimize(
        trajectory_objective(model, obs, n_particles=2)
    )
    assert plan.shape == (5, 1) and plan.abs().max() <= 3.0
