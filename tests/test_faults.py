"""
Fault injection across the algorithms (issue 8): NaN/inf from the dynamics model, the model fit, user reward and
termination functions and the env, and unsupported spaces at construction. Tiny networks and few steps throughout:
the first model fit happens at step 50.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_mbrl import MBPO, PETS, DynaDQN, DynaQ
from sb3_mbrl.common.envs.wrappers import FlattenDictObservation
from sb3_mbrl.common.models import ModelPredictionError, ModelSample

MODEL_KWARGS = dict(
    model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2), model_train_freq=50
)
NEURAL = {
    "MBPO": (MBPO, "Pendulum-v1", "MlpPolicy", dict(
        learning_starts=50, gradient_steps=1, batch_size=16, policy_kwargs=dict(net_arch=[16]), rollouts_per_step=2,
        epoch_length=50, **MODEL_KWARGS,
    )),
    "DynaDQN": (DynaDQN, "CartPole-v1", "MlpPolicy", dict(
        learning_starts=50, policy_kwargs=dict(net_arch=[16]), rollouts_per_step=2, epoch_length=50, train_freq=1,
        gradient_steps=1, batch_size=16, **MODEL_KWARGS,
    )),
    "PETS": (PETS, "Pendulum-v1", "MPCPolicy", dict(
        planner_kwargs=dict(population_size=10, iterations=1), horizon=3, n_particles=2, learning_starts=50,
        **MODEL_KWARGS,
    )),
}
OFF_POLICY = ("MBPO", "DynaDQN")
WITH_REWARD_FN = ("MBPO", "PETS")


def make(name: str, env: gym.Env | str | None = None, **overrides):
    algo, env_id, policy, kwargs = NEURAL[name]
    return algo(policy, env if env is not None else env_id, **{**kwargs, "seed": 0, **overrides})


def agent_tensors(model) -> dict[str, th.Tensor]:
    """The agent's own networks (SAC actor/critics, DQN Q-nets), without the dynamics model."""
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def model_state(model) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in model.dynamics_model.state_dict().items()}


def assert_all_finite(tensors: dict[str, th.Tensor]) -> None:
    for key, value in tensors.items():
        if th.is_floating_point(value):
            assert th.isfinite(value).all(), key


def nan_sample(model, mode: str):
    """A replacement for ``dynamics_model.sample`` that produces NaN predictions.

    ``"forward"``: the real ``sample()`` fed NaN inputs, so the network itself outputs NaN (the model's own check);
    ``"output"``: a finite-looking call returning NaN next observations and rewards (the caller's check).
    """
    real_sample = model.dynamics_model.sample

    def sample(obs, action, *args, **kwargs):
        if mode == "forward":
            return real_sample(th.full_like(th.as_tensor(obs), float("nan")), action, *args, **kwargs)
        obs = th.as_tensor(obs)
        nan = th.full_like(obs, float("nan"))
        return ModelSample(nan, nan[:, 0], th.zeros(obs.shape[0], dtype=th.bool), None)

    return sample


# ---------------------------------------------------------------------------------------------------------------
# 1a. NaN from the dynamics model while imagining / planning
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["forward", "output"])
@pytest.mark.parametrize("name", OFF_POLICY)
def test_nan_model_output_in_imagination_dropped_and_logged(name, mode, monkeypatch):
    """Every imagined batch is NaN: each one is dropped with a warning and counted, the pool stays empty, and the
    agent ends exactly where a run whose model refuses to predict at all ends (NaN never reaches an update)."""
    model = make(name)
    monkeypatch.setattr(model.dynamics_model, "sample", nan_sample(model, mode))
    with pytest.warns(UserWarning, match="Dropped an imagined rollout batch.*NaN/inf"):
        model.learn(120)
    assert (model.model_based_state.n_fits, model.model_based_state.n_dropped_batches) == (2, 2)
    assert model.replay_buffer.imagined_size == 0
    poisoned = agent_tensors(model)
    assert_all_finite(poisoned)

    def refuse(*args, **kwargs):
        raise ModelPredictionError("no prediction")

    reference = make(name)
    monkeypatch.setattr(reference.dynamics_model, "sample", refuse)
    with pytest.warns(UserWarning, match="Dropped an imagined rollout batch"):
        reference.learn(120)
    if mode == "output":  # the same random numbers were drawn: identical agents
        for key, value in agent_tensors(reference).items():
            assert th.equal(poisoned[key], value), key


@pytest.mark.parametrize("mode", ["forward", "output"])
def test_nan_model_output_in_planning_raises(mode, monkeypatch):
    model = make("PETS")
    model.learn(50)  # random steps, then the first fit
    fitted = model_state(model)
    size = model.replay_buffer.size()
    monkeypatch.setattr(model.dynamics_model, "sample", nan_sample(model, mode))
    with pytest.raises(FloatingPointError, match="NaN or inf|predicted NaN/inf"):
        model.learn(10, reset_num_timesteps=False)
    with pytest.raises(FloatingPointError, match="NaN or inf|predicted NaN/inf"):
        model.predict(np.zeros(3, np.float32))
    # no action was taken on the NaN plan, and the model is untouched
    assert model.replay_buffer.size() == size
    for key, value in model_state(model).items():
        assert th.equal(fitted[key], value), key


# ---------------------------------------------------------------------------------------------------------------
# 1b. NaN in the model fit loss
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(NEURAL))
def test_nan_fit_loss_restores_model_and_training_goes_on(name, monkeypatch):
    model = make(name)
    model.learn(60)  # one good fit at step 50
    assert model.model_based_state.n_fits == 1
    dynamics_model = model.dynamics_model
    good, good_optimizer = model_state(model), copy.deepcopy(dynamics_model.optimizer.state_dict())
    real_loss = dynamics_model.loss

    training_calls = []

    def nan_loss(*args, **kwargs):
        # NaN at the second gradient step (epoch 2 here), after the optimiser has stepped once in this fit
        total, per_member = real_loss(*args, **kwargs)
        if th.is_grad_enabled():
            training_calls.append(1)
            if len(training_calls) == 2:
                return total * float("nan"), per_member
        return total, per_member

    monkeypatch.setattr(dynamics_model, "loss", nan_loss)
    with pytest.warns(UserWarning, match="loss became nan at epoch 1, step 1.*restored"):
        model.learn(50, reset_num_timesteps=False)  # the fit at step 100 diverges
    assert model.num_timesteps == 110
    assert (model.model_based_state.n_fit_failures, model.model_based_state.n_fits) == (1, 1)
    for key, value in model_state(model).items():
        assert th.equal(good[key], value), key
    restored = dynamics_model.optimizer.state_dict()["state"]
    for pid, slots in good_optimizer["state"].items():
        for slot, value in slots.items():
            assert th.equal(th.as_tensor(value), th.as_tensor(restored[pid][slot])), (pid, slot)
    if name in OFF_POLICY:
        assert_all_finite(agent_tensors(model))
    # the next fit, with a sane loss, succeeds
    monkeypatch.setattr(dynamics_model, "loss", real_loss)
    model.learn(50, reset_num_timesteps=False)
    assert (model.model_based_state.n_fits, model.model_based_state.n_fit_failures) == (2, 1)


def test_pets_keeps_random_actions_until_a_fit_succeeds(monkeypatch):
    model = make("PETS")
    real_loss = model.dynamics_model.loss
    monkeypatch.setattr(model.dynamics_model, "loss", lambda *a, **k: (real_loss(*a, **k)[0] * float("inf"), None))
    planned = []
    monkeypatch.setattr(model.policy, "plan", lambda *a, **k: planned.append(1))
    with pytest.warns(UserWarning, match="failed and was undone"):
        model.learn(80)
    # one failed fit at step 50, none retried at every step, and no planning with the unfitted model
    assert (model.model_based_state.n_fit_failures, model.model_based_state.n_fits) == (1, 0) and not planned


# ---------------------------------------------------------------------------------------------------------------
# 1c / 3. User reward and termination functions: NaN/inf, wrong shape or dtype
# ---------------------------------------------------------------------------------------------------------------


def _reward(value):
    return lambda obs, action, next_obs: th.full(obs.shape[:1], value)


BAD_FNS = {
    "reward_nan": ("reward_fn", _reward(float("nan")), FloatingPointError, "reward_fn returned NaN or inf rewards"),
    "reward_inf": ("reward_fn", _reward(float("inf")), FloatingPointError, "reward_fn returned NaN or inf rewards"),
    "reward_shape": ("reward_fn", lambda o, a, n: n[:, :2], ValueError,
                     r"reward_fn returned shape \(\d+, 2\), expected \(\d+,\) \(one value per row"),
    "reward_dtype": ("reward_fn", lambda o, a, n: th.zeros(o.shape[0], dtype=th.int64), TypeError,
                     "reward_fn must return a floating-point tensor, got torch.int64"),
    "reward_numpy": ("reward_fn", lambda o, a, n: np.zeros(o.shape[0]), TypeError,
                     r"reward_fn must return a torch.Tensor of shape \(\d+,\), got ndarray"),
    "termination_shape": ("termination_fn", lambda o, a, n: th.zeros(o.shape[0], 3, dtype=th.bool), ValueError,
                          r"termination_fn returned shape \(\d+, 3\), expected \(\d+,\) \(one flag per row"),
    "termination_dtype": ("termination_fn", lambda o, a, n: th.zeros(o.shape[0], dtype=th.complex64), TypeError,
                          "termination_fn must return a bool tensor"),
    "termination_nan": ("termination_fn", lambda o, a, n: th.full(o.shape[:1], float("nan")), FloatingPointError,
                        "termination_fn returned NaN or inf termination flags"),
    # a float that is not a 0/1 flag (here a reward function passed as the termination function) is refused, not cast
    "termination_float": ("termination_fn", lambda o, a, n: -(n**2).sum(-1), TypeError,
                          r"termination_fn returned torch.float32 values other than 0 and 1 \(e.g. -?\d"),
}


@pytest.mark.parametrize("case", sorted(BAD_FNS))
@pytest.mark.parametrize("name", WITH_REWARD_FN)
def test_bad_user_fn_raises_clear_error_at_construction(name, case):
    arg, fn, error, match = BAD_FNS[case]
    with pytest.raises(error, match=match):
        make(name, **{arg: fn})  # the function is probed once on a batch drawn from the spaces


def _good_at_first_call(bad_fn, kind: str):
    """A function whose first call (the construction probe) is right and whose later calls return ``bad_fn``'s."""
    calls = []

    def fn(obs, action, next_obs):
        calls.append(1)
        if len(calls) == 1:
            return th.zeros(obs.shape[:1], dtype=th.float32 if kind == "reward" else th.bool)
        return bad_fn(obs, action, next_obs)

    return fn


@pytest.mark.parametrize("name", WITH_REWARD_FN)
@pytest.mark.parametrize("case", ["reward_nan", "termination_float"])
def test_bad_user_fn_output_during_learning_raises_clear_error(name, case):
    """A function that passes the construction probe is checked again on every imagined or planned batch."""
    arg, fn, error, match = BAD_FNS[case]
    model = make(name, **{arg: _good_at_first_call(fn, "reward" if arg == "reward_fn" else "termination")})
    with pytest.raises(error, match=match):
        model.learn(70)  # the first fit is at step 50: imagination (MBPO) or planning (PETS) then calls the fn
    if name == "MBPO":
        assert model.replay_buffer.imagined_size == 0
        assert_all_finite(agent_tensors(model))


# ---------------------------------------------------------------------------------------------------------------
# 1d. NaN/inf in the env's data
# ---------------------------------------------------------------------------------------------------------------


class PoisonAt(gym.Wrapper):
    """Return ``value`` as the observation or the reward at the ``at``-th env step (counted over episodes)."""

    def __init__(self, env: gym.Env, at: int, field: str, value: float) -> None:
        super().__init__(env)
        self.at, self.field, self.value, self.t = at, field, value, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if self.t == self.at:
            if self.field == "observation":
                obs = np.full_like(obs, self.value)
            else:
                reward = self.value
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("field, value", [("observation", float("nan")), ("reward", float("inf"))])
@pytest.mark.parametrize("name", sorted(NEURAL))
def test_nan_env_data_raises_before_any_update(name, field, value):
    env_id = NEURAL[name][1]
    model = make(name, env=PoisonAt(gym.make(env_id), at=70, field=field, value=value))
    stored = "(next|terminal)_observation" if field == "observation" else "reward"
    with pytest.raises(ValueError, match=rf"{name}: the env returned a NaN/inf {stored} at step 70 \(env index \[0\]\)"):
        model.learn(100)
    buffer = model.replay_buffer
    assert buffer.size() == 69  # everything before the poisoned step, nothing of it
    for array in (buffer.observations, buffer.next_observations, buffer.rewards):
        assert np.isfinite(array).all()
    assert_all_finite(model_state(model))
    if name in OFF_POLICY:
        assert_all_finite(agent_tensors(model))


def test_dyna_q_nan_reward_raises():
    model = DynaQ(env=PoisonAt(gym.make("FrozenLake-v1"), at=30, field="reward", value=float("nan")), seed=0)
    with pytest.raises(ValueError, match=r"DynaQ: the env returned a NaN/inf reward at step 30"):
        model.learn(100)
    assert np.isfinite(model.q_table).all()
    assert model.num_timesteps == 30


# ---------------------------------------------------------------------------------------------------------------
# 2. Unsupported spaces fail at construction, in one line naming the fix
# ---------------------------------------------------------------------------------------------------------------


class SpacesEnv(gym.Env):
    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


BOX = spaces.Box(-1.0, 1.0, (2,), np.float32)
DISCRETE = spaces.Discrete(3)
DICT = spaces.Dict({"observation": BOX, "desired_goal": BOX})
IMAGE = spaces.Box(0, 255, (8, 8, 3), np.uint8)
UNBOUNDED = spaces.Box(-np.inf, np.inf, (2,), np.float32)
MATRIX = spaces.Box(-1.0, 1.0, (2, 3), np.float32)

SPACE_CASES = [
    # algorithm, observation space, action space, message fragment
    ("MBPO", DICT, BOX, "sb3_mbrl.common.envs.wrappers.FlattenDictObservation"),
    ("DynaDQN", DICT, DISCRETE, "sb3_mbrl.common.envs.wrappers.FlattenDictObservation"),
    ("PETS", DICT, BOX, "sb3_mbrl.common.envs.wrappers.FlattenDictObservation"),
    ("MBPO", IMAGE, BOX, "image observations are not supported"),
    ("DynaDQN", IMAGE, DISCRETE, "image observations are not supported"),
    ("PETS", IMAGE, BOX, "image observations are not supported"),
    ("PETS", MATRIX, BOX, "gymnasium.wrappers.FlattenObservation"),
    ("MBPO", BOX, DISCRETE, "for Discrete actions use sb3_mbrl.DynaDQN"),
    ("PETS", BOX, DISCRETE, "for Discrete actions pass planner='mcts'.*or use sb3_mbrl.DynaDQN"),
    ("DynaDQN", BOX, BOX, "only Discrete action spaces.*sb3_mbrl.MBPO"),
    ("MBPO", BOX, UNBOUNDED, "bounded Box action space.*RescaleAction.*ClipAction"),
    ("PETS", BOX, UNBOUNDED, "bounded Box action space.*RescaleAction.*ClipAction"),
    ("DynaQ", BOX, DISCRETE, "DynaQ is tabular and needs Discrete observation and action spaces.*observation space"),
    ("DynaQ", DISCRETE, BOX, "DynaQ is tabular and needs Discrete observation and action spaces.*action space"),
    ("DynaQ", DICT, DISCRETE, "DynaQ is tabular and needs Discrete observation and action spaces"),
    ("DynaQ", spaces.Discrete(4, start=1), DISCRETE, "starting at 0"),
]


@pytest.mark.parametrize("name, obs_space, act_space, match", SPACE_CASES,
                         ids=[f"{c[0]}-{type(c[1]).__name__}-{type(c[2]).__name__}-{i}" for i, c in enumerate(SPACE_CASES)])
def test_unsupported_spaces_fail_at_construction(name, obs_space, act_space, match):
    env = SpacesEnv(obs_space, act_space)
    with pytest.raises(ValueError, match=match) as info:
        if name == "DynaQ":
            DynaQ(env=env)
        else:
            make(name, env=env)
    message = str(info.value)
    assert "\n" not in message and message.startswith(name)


@pytest.mark.parametrize("name", ["MBPO", "PETS"])
def test_named_dict_fix_works(name):
    env = FlattenDictObservation(SpacesEnv(DICT, BOX))
    model = make(name, env=env)
    assert model.observation_space.shape == (4,)


@pytest.mark.parametrize("name", WITH_REWARD_FN)
def test_float_flags_termination_fn_is_accepted(name):
    """0/1 floats are unambiguous flags (as mbrl-lib's termination functions return them): accepted as bool."""
    model = make(name, termination_fn=lambda o, a, n: (n[..., 0] > 0.5).float())
    assert model.termination_source == "the user termination_fn"
