"""model_kwargs / model_fit_kwargs: one way to configure the dynamics model in MBPO, DynaDQN and PETS."""

from __future__ import annotations

import gymnasium as gym
import pytest

from sb3_mbrl import MBPO, PETS, DynaDQN
from sb3_mbrl.common import tasks
from sb3_mbrl.common.model_settings import MODEL_FIT_KWARGS_KEYS, MODEL_KWARGS_KEYS

TINY_SAC = dict(learning_starts=50, gradient_steps=1, batch_size=16, policy_kwargs=dict(net_arch=[8]), buffer_size=500,
                rollouts_per_step=2, model_train_freq=50, epoch_length=50)


def test_model_kwargs_reach_the_model_unchanged_and_merge_over_defaults():
    model = MBPO("MlpPolicy", "Pendulum-v1", **TINY_SAC,
                 model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=[8, 8], learning_rate=5e-4, probabilistic=False),
                 model_fit_kwargs=dict(max_epochs=1, batch_size=32))
    dm = model.dynamics_model
    assert (dm.n_members, dm.n_elites, dm.probabilistic) == (3, 2, False)
    assert [layer.out_features for layer in dm.net.layers][:2] == [8, 8]
    assert dm.optimizer.param_groups[0]["lr"] == 5e-4
    # MBPO's fit default (min_steps=500) stays under the user's keys
    assert model.model_callbacks()[0].fit_kwargs == dict(min_steps=500, max_epochs=1, batch_size=32)
    assert MBPO("MlpPolicy", "Pendulum-v1", **TINY_SAC).model_kwargs == dict(probabilistic=False)
    # DynaDQN's defaults, with one key changed: the other defaults stay
    dqn = DynaDQN("MlpPolicy", "CartPole-v1", model_kwargs=dict(n_members=4))
    assert dqn.model_kwargs == dict(n_members=4, n_elites=3, hidden_sizes=(64, 64), termination_pos_weight=5.0)
    assert (dqn.dynamics_model.n_members, dqn.dynamics_model.n_elites) == (4, 3)
    assert dqn.model_fit_kwargs == dict(max_steps=1000)
    # PETS: the model lives in the policy; the learning rate default is PETS's
    pets = PETS("MPCPolicy", "Pendulum-v1", model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(8,)))
    assert pets.dynamics_model.n_members == 2
    assert pets.dynamics_model.optimizer.param_groups[0]["lr"] == 7.5e-4
    assert pets.model_fit_kwargs == dict(max_epochs=25, patience=25)


def test_model_settings_survive_save_load(tmp_path):
    model = MBPO("MlpPolicy", "Pendulum-v1", **TINY_SAC, model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(8,)),
                 model_fit_kwargs=dict(max_epochs=1), seed=0)
    model.learn(60)
    model.save(tmp_path / "m")
    loaded = MBPO.load(tmp_path / "m", env=gym.make("Pendulum-v1"))
    assert loaded.dynamics_model.n_members == 2 and list(loaded.model_kwargs["hidden_sizes"]) == [8]
    assert loaded.model_fit_kwargs == dict(min_steps=500, max_epochs=1)  # the user's key over MBPO's default
    loaded.learn(60, reset_num_timesteps=False)  # continues with the same settings
    assert loaded.num_timesteps == 120


@pytest.mark.parametrize("algo,env", [(MBPO, "Pendulum-v1"), (DynaDQN, "CartPole-v1")])
def test_bad_model_settings_are_refused_at_construction(algo, env):
    with pytest.raises(ValueError, match=r"did you mean model_kwargs=dict\(n_members=\.\.\.\)"):
        algo("MlpPolicy", env, model_kwargs=dict(ensemble_size=3))
    with pytest.raises(ValueError, match=r"model_fit_kwargs=dict\(patience=\.\.\.\)"):
        algo("MlpPolicy", env, model_fit_kwargs=dict(model_patience=3))
    with pytest.raises(ValueError, match="unknown model_kwargs key 'hidden'.*hidden_sizes"):
        algo("MlpPolicy", env, model_kwargs=dict(hidden=[8]))
    with pytest.raises(ValueError, match="must not set 'termination_fn': use the algorithm's termination_fn"):
        algo("MlpPolicy", env, model_kwargs=dict(termination_fn=lambda o, a, n: o[:, 0] > 0))
    with pytest.raises(ValueError, match="must not set 'device'"):
        algo("MlpPolicy", env, model_kwargs=dict(device="cpu"))
    with pytest.raises(ValueError, match="must not set 'obs'"):
        algo("MlpPolicy", env, model_fit_kwargs=dict(obs=None))
    with pytest.raises(ValueError, match=r"n_elites must be in \[1, n_members=2\]"):
        algo("MlpPolicy", env, model_kwargs=dict(n_members=2, n_elites=3))
    with pytest.raises(TypeError, match="model_kwargs must be a dict"):
        algo("MlpPolicy", env, model_kwargs=[("n_members", 3)])
    with pytest.raises(ValueError, match=r"rollout_schedule must be \[epoch_min, epoch_max, k_min, k_max\]"):
        algo("MlpPolicy", env, rollout_schedule=(1, 2, 3))
    with pytest.raises(ValueError, match="rollouts_per_step must be an integer >= 1"):
        algo("MlpPolicy", env, rollouts_per_step=0)
    with pytest.raises(ValueError, match=r"real_ratio must be in \(0, 1\]"):
        algo("MlpPolicy", env, real_ratio=1.5)


def test_pets_refuses_bad_model_settings():
    with pytest.raises(ValueError, match="must not set 'learn_reward': use the learn_reward argument"):
        PETS("MPCPolicy", "Pendulum-v1", model_kwargs=dict(learn_reward=False))
    with pytest.raises(ValueError, match="did you mean model_fit_kwargs=dict\\(max_epochs=\\.\\.\\.\\)"):
        PETS("MPCPolicy", "Pendulum-v1", model_fit_kwargs=dict(model_max_epochs=3))


def test_key_lists_follow_the_signatures():
    # the keys come from the signatures: a new model or fit argument is available without touching the algorithms
    assert {"n_members", "hidden_sizes", "autocast_dtype", "obs_preprocess"} <= set(MODEL_KWARGS_KEYS)
    assert {"batch_size", "max_steps", "patience"} <= set(MODEL_FIT_KWARGS_KEYS)
    assert not {"obs", "logger", "model"} & set(MODEL_FIT_KWARGS_KEYS)


def pendulum_never_terminates(obs, action, next_obs):  # module level: importable by path
    return obs[:, 0] > 10.0


def test_functions_by_import_path():
    path = f"{__name__}:pendulum_never_terminates"
    model = MBPO("MlpPolicy", "Pendulum-v1", **TINY_SAC, termination_fn=path)
    assert model.termination_fn is pendulum_never_terminates
    assert model.termination_source == "the user termination_fn"
    pets = PETS("MPCPolicy", "Pendulum-v1", reward_fn="sb3_mbrl.common.tasks:pendulum_reward")
    assert pets.reward_fn is tasks.pendulum_reward
    with pytest.raises(ValueError, match="import path 'package.module:function'"):
        MBPO("MlpPolicy", "Pendulum-v1", termination_fn="pendulum_never_terminates")
    with pytest.raises(ValueError, match="cannot import module 'no_such_module'"):
        MBPO("MlpPolicy", "Pendulum-v1", termination_fn="no_such_module:fn")
    with pytest.raises(ValueError, match="has no attribute 'nope'"):
        DynaDQN("MlpPolicy", "CartPole-v1", reward_fn="sb3_mbrl.common.tasks:nope")
    with pytest.raises(ValueError, match="not a function"):
        MBPO("MlpPolicy", "Pendulum-v1", termination_fn="sb3_mbrl.common.tasks:CARTPOLE_X_THRESHOLD")


def test_termination_source_printed_once_at_learn_not_at_load(tmp_path, capsys):
    model = MBPO("MlpPolicy", "Pendulum-v1", **TINY_SAC, model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(8,)),
                 verbose=1)
    assert "imagined terminations come from" not in capsys.readouterr().out
    model.learn(10)
    model.learn(10, reset_num_timesteps=False)
    assert capsys.readouterr().out.count("imagined terminations come from") == 1
    model.save(tmp_path / "m")
    MBPO.load(tmp_path / "m")
    assert "imagined terminations come from" not in capsys.readouterr().out


def test_learn_below_learning_starts_warns():
    model = MBPO("MlpPolicy", "Pendulum-v1", **{**TINY_SAC, "learning_starts": 100},
                 model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(8,)))
    with pytest.warns(UserWarning, match=r"before learning_starts=100: the agent will only act randomly"):
        model.learn(50)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        model.learn(80, reset_num_timesteps=False)  # 50 + 80 > 100: learns, no warning
    dqn = DynaDQN("MlpPolicy", "CartPole-v1", learning_starts=1000)
    with pytest.warns(UserWarning, match="learning_starts=1000"):
        dqn.learn(10)


def test_registry_keys_accept_full_env_ids():
    def my_termination(obs, action, next_obs):
        return next_obs[:, 0] > 100.0

    tasks.register_termination_fn("MyTestTask-v3", my_termination)
    try:
        assert tasks.get_termination_fn("MyTestTask-v0") is my_termination  # any version, as the built-in keys
        assert tasks.get_termination_fn("MyTestTask") is my_termination
    finally:
        tasks._TERMINATION_FNS.pop("MyTestTask")
    with pytest.raises(TypeError, match="fn must be a function"):
        tasks.register_reward_fn("MyTestTask-v0", "not a function")
