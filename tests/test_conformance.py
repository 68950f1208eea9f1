"""
Conformance suite over every exported algorithm, in the spirit of SB3's test_save_load.py, test_deterministic.py
and test_callbacks.py. Add an algorithm by appending a case to ``CASES``.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env

from sb3_mbrl import MBPO, PETS, SVG, Dreamer, DynaDQN, DynaQ, MuZero, WorldModels


@dataclass
class Case:
    algo: Any
    env_id: str
    kwargs: dict = field(default_factory=dict)
    steps: int = 300
    policy: str = "MlpPolicy"
    multi_env: bool = True  # False: n_envs > 1 must raise a clear ValueError
    label: str = ""  # the test id when one algorithm has several cases
    # True: a HER replay buffer (SB3's HerReplayBuffer, MBPO's goal buffer): load() needs the env (the buffer is built
    # with it; without one a ValueError must say so), and a resumed run its replay buffer (HER samples finished
    # episodes only, so the first update after a resume without one would have nothing to sample, as in SB3)
    her_buffer: bool = False

    def __repr__(self) -> str:
        return self.label or self.algo.__name__

    def make(self, env=None, **overrides):
        return self.algo(self.policy, env if env is not None else self.env_id, **{**self.kwargs, **overrides})


CASES = [
    Case(MBPO, "Pendulum-v1", dict(
        learning_starts=100, gradient_steps=1, batch_size=32, policy_kwargs=dict(net_arch=[16]),
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
        model_train_freq=100, rollouts_per_step=4,
        epoch_length=100,
    )),
    # MBPO's model and critic, the actor trained through a 2-step unroll of the model
    Case(SVG, "Pendulum-v1", dict(
        learning_starts=100, gradient_steps=1, batch_size=32, policy_kwargs=dict(net_arch=[16]),
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
        model_train_freq=100, rollouts_per_step=4, epoch_length=100, horizon=2,
    )),
    # FrozenLake's time limit keeps greedy evaluation episodes finite
    Case(DynaDQN, "CartPole-v1", dict(
        learning_starts=100, policy_kwargs=dict(net_arch=[16]), model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)),
        model_fit_kwargs=dict(max_epochs=2),
        model_train_freq=100, rollouts_per_step=4, epoch_length=100, train_freq=1,
        gradient_steps=1, batch_size=32,
    )),
    Case(DynaQ, "FrozenLake-v1", dict(n_planning_steps=5), policy="TabularQPolicy", multi_env=False),
    Case(PETS, "Pendulum-v1", dict(
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
        planner_kwargs=dict(population_size=20, iterations=2),
        horizon=5, n_particles=2, learning_starts=100, model_train_freq=100,
    ), policy="MPCPolicy"),
    # Discrete actions: tree search over the learned ensemble
    Case(PETS, "CartPole-v1", dict(
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
        planner="mcts", planner_kwargs=dict(n_simulations=4, rollout_depth=3, n_rollouts=1),
        learning_starts=100, model_train_freq=100,
    ), policy="MPCPolicy", label="PETS-mcts"),
    Case(MuZero, "CartPole-v1", dict(
        policy_kwargs=dict(net_arch=[16], latent_dim=8), n_simulations=4, batch_size=16, learning_starts=100,
    ), policy="MuZeroPolicy"),
    # a goal env (Dict observations): HER with imagined goal rollouts
    Case(MBPO, "GoalPointReach-v0", dict(
        learning_starts=100, gradient_steps=1, batch_size=32, policy_kwargs=dict(net_arch=[16]),
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(16,)), model_fit_kwargs=dict(max_epochs=2),
        model_train_freq=100, rollouts_per_step=4, epoch_length=100,
    ), policy="MultiInputPolicy", label="MBPO-HER-GoalPointReach", her_buffer=True),
    Case(Dreamer, "Pendulum-v1", dict(
        policy_kwargs=dict(net_arch=[16], deter_dim=16, n_latents=4, n_classes=4, rssm_hidden_dim=16, embed_dim=8,
                           n_bins=31),
        batch_size=4, sequence_length=8, imagination_horizon=3, learning_starts=100, train_freq=10,
    ), policy="DreamerPolicy"),
    # from 64 x 64 frames: the CNN encoder and decoder, the replay in bytes
    Case(Dreamer, "sb3_mbrl/CartPolePixels-v1", dict(
        policy_kwargs=dict(net_arch=[16], deter_dim=16, n_latents=4, n_classes=4, rssm_hidden_dim=16, embed_dim=8,
                           n_bins=31, cnn_depth=4),
        batch_size=4, sequence_length=8, imagination_horizon=3, learning_starts=100, train_freq=10, buffer_size=2000,
    ), policy="DreamerPolicy", label="Dreamer-pixels"),
    # one env: CMA-ES scores its candidates on whole real episodes, one after another
    Case(WorldModels, "CartPole-v1", dict(
        policy_kwargs=dict(z_dim=4, hidden_dim=8, n_mixtures=3, net_arch=[16]), learning_starts=100,
        n_collect_episodes=1, batch_size=16, gradient_steps=5, rnn_batch_size=4, sequence_length=8, rnn_gradient_steps=5,
        controller_env="real", n_generations=2, population_size=4, n_rollouts=1,
    ), policy="WorldModelsPolicy", multi_env=False),
]


def all_tensors(model) -> dict[str, th.Tensor]:
    out = {}
    for name, state in model.get_parameters().items():
        for key, value in state.items():
            if isinstance(value, th.Tensor):
                out[f"{name}/{key}"] = value
            elif key == "state":  # optimizer states
                for pid, slots in value.items():
                    for slot, tensor in slots.items():
                        if isinstance(tensor, th.Tensor):
                            out[f"{name}/state/{pid}/{slot}"] = tensor
    return out


def probe_obs(model, n=4):
    """The same n observations for every call."""
    space = model.observation_space
    space.seed(0)
    samples = [space.sample() for _ in range(n)]
    if isinstance(space, gym.spaces.Dict):
        return {key: np.stack([sample[key] for sample in samples]) for key in space.spaces}
    return np.stack(samples)


def load_env(case) -> dict[str, Any]:
    """``env=`` for the load() calls that the suite makes without one, where the case needs it (HER)."""
    return dict(env=make_vec_env(case.env_id, n_envs=1, seed=3)) if case.her_buffer else {}


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_save_load_identical_and_continue(case, tmp_path):
    model = case.make(seed=0)
    model.learn(case.steps)
    path = tmp_path / "agent.zip"
    model.save(path)
    loaded = case.algo.load(path, env=model.get_env())
    before, after = all_tensors(model), all_tensors(loaded)
    assert before.keys() == after.keys()
    assert any("dynamics_model" in k for k in before) or not hasattr(model, "dynamics_model")
    for key in before:
        assert th.equal(before[key], after[key]), key
    obs = probe_obs(model)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    if hasattr(model, "replay_buffer"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
        loaded.load_replay_buffer(tmp_path / "buffer.pkl")
        assert loaded.replay_buffer.size() == model.replay_buffer.size()
    steps = loaded.num_timesteps
    loaded.learn(case.steps // 2, reset_num_timesteps=False)
    assert loaded.num_timesteps == steps + case.steps // 2


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_get_set_parameters_errors(case):
    model = case.make(seed=0)
    params = model.get_parameters()
    model.set_parameters(params, exact_match=True)
    broken = {k: v for k, v in params.items() if k != "dynamics_model"} if "dynamics_model" in params else {}
    if broken:
        with pytest.raises(ValueError, match="dynamics_model"):
            model.set_parameters(broken, exact_match=True)
    with pytest.raises(ValueError):
        model.set_parameters({**params, "not_an_attribute": {}}, exact_match=True)


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_same_seed_same_rewards_and_actions(case):
    def run():
        model = case.make(seed=7)
        model.learn(case.steps)
        obs = probe_obs(model)
        buffer = getattr(model, "replay_buffer", None)
        rewards = buffer.rewards[: buffer.size()].copy() if buffer is not None else None
        return rewards, model.predict(obs, deterministic=True)[0], all_tensors(model)

    a, b = run(), run()
    if a[0] is not None:
        assert np.array_equal(a[0], b[0])
    assert np.array_equal(a[1], b[1])
    for key in a[2]:
        assert th.equal(a[2][key], b[2][key]), key


class CancelAt(BaseCallback):
    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        return self.num_timesteps < self.at


class RaiseAt(BaseCallback):
    def __init__(self, at: int, exc: type[BaseException]):
        super().__init__()
        self.at, self.exc = at, exc

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise self.exc()
        return True


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_callbacks(case, tmp_path):
    model = case.make(seed=0)
    eval_env = make_vec_env(case.env_id, n_envs=1, seed=1)
    stop = StopTrainingOnRewardThreshold(reward_threshold=1e9)
    eval_cb = EvalCallback(eval_env, eval_freq=100, n_eval_episodes=1, callback_on_new_best=stop,
                           log_path=str(tmp_path / "eval"), best_model_save_path=str(tmp_path / "best"))
    ckpt = CheckpointCallback(save_freq=150, save_path=str(tmp_path / "ckpt"), name_prefix="agent",
                              save_replay_buffer=True)
    model.learn(case.steps, callback=[eval_cb, ckpt], progress_bar=True)
    assert len(eval_cb.evaluations_results) >= 2
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    checkpoints = sorted((tmp_path / "ckpt").glob("agent_*_steps.zip"))
    assert checkpoints
    # a model saved mid-run loads and continues
    resumed = case.algo.load(checkpoints[0], env=make_vec_env(case.env_id, n_envs=1, seed=2))
    if case.her_buffer:
        steps = checkpoints[0].stem.split("_")[-2]
        resumed.load_replay_buffer(tmp_path / "ckpt" / f"agent_replay_buffer_{steps}_steps.pkl")
    resumed.learn(50, reset_num_timesteps=False)
    # a callback returning False stops the run
    model = case.make(seed=0)
    model.learn(10_000, callback=CancelAt(120))
    assert model.num_timesteps <= 121
    # a run that reached the reward threshold stops
    model = case.make(seed=0)
    stop_low = StopTrainingOnRewardThreshold(reward_threshold=-1e9)
    model.learn(10_000, callback=EvalCallback(eval_env, eval_freq=50, n_eval_episodes=1, callback_on_new_best=stop_low))
    assert model.num_timesteps <= 60


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
@pytest.mark.parametrize("case", CASES, ids=repr)
def test_interrupted_run_saves_and_loads(case, exc, tmp_path):
    model = case.make(seed=0)
    with pytest.raises(exc):
        model.learn(case.steps, callback=RaiseAt(case.steps // 2 + 10, exc))
    model.save(tmp_path / "interrupted.zip")
    if case.her_buffer:
        with pytest.raises(ValueError, match=r"needs the env at load time.*load\(path, env=env\)"):
            case.algo.load(tmp_path / "interrupted.zip")
    loaded = case.algo.load(tmp_path / "interrupted.zip", **load_env(case))
    obs = probe_obs(model)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_multi_env(case):
    if not case.multi_env:
        with pytest.raises(ValueError, match="n_envs"):
            case.make(env=make_vec_env(case.env_id, n_envs=2, seed=0), seed=0)
        return
    model = case.make(env=make_vec_env(case.env_id, n_envs=2, seed=0), seed=0)
    model.learn(case.steps)
    assert model.num_timesteps >= case.steps


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_bad_files_give_clear_errors(case, tmp_path):
    model = case.make(seed=0)
    good = tmp_path / "good.zip"
    model.save(good)
    data = good.read_bytes()
    (tmp_path / "truncated.zip").write_bytes(data[: len(data) // 2])
    (tmp_path / "garbage.zip").write_bytes(b"this is not a zip file")
    with zipfile.ZipFile(tmp_path / "foreign.zip", "w") as archive:
        archive.writestr("readme.txt", "not an agent")
    for name in ("truncated", "garbage"):
        with pytest.raises(ValueError, match=f"Could not load a {case.algo.__name__} .*truncated or corrupted"):
            case.algo.load(tmp_path / f"{name}.zip")
    with pytest.raises(ValueError, match="has no 'data' entry") as info:
        case.algo.load(tmp_path / "foreign.zip")
    assert "corrupt" not in str(info.value)
    # a file with a parameter file removed: named as missing parts, not as corruption
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(tmp_path / "partial.zip", "w") as dst:
        pth = [n for n in src.namelist() if n.endswith(".pth") and n != "pytorch_variables.pth"]
        for entry in src.namelist():
            if entry != pth[-1]:
                dst.writestr(entry, src.read(entry))
    with pytest.raises(ValueError, match="lacks parts a saved") as info:
        case.algo.load(tmp_path / "partial.zip", **load_env(case))
    assert "corrupt" not in str(info.value)
    # an env with other spaces: the spaces are named, not corruption
    other = "MountainCar-v0" if isinstance(model.action_space, gym.spaces.Discrete) else "MountainCarContinuous-v0"
    if case.algo.__name__ == "DynaQ":
        other = "CliffWalking-v1"
    with pytest.raises(ValueError, match="does not match the saved agent") as info:
        case.algo.load(good, env=gym.make(other))
    assert "corrupt" not in str(info.value) and "spaces do not match" in str(info.value)
    with pytest.raises(FileNotFoundError):
        case.algo.load(tmp_path / "missing.zip")
