"""The multi-step training loss of the dynamics model (``fit(..., multi_step=K, multi_step_discount=rho)``)."""

import warnings

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger

from sb3_mbrl import MBPO, PETS
from sb3_mbrl.common.buffers import flatten_replay_buffer, replay_buffer_successors
from sb3_mbrl.common.models import EnsembleDynamicsModel, successors_from_dones
from sb3_mbrl.common.models.trainer import _open_loop_loss, _windows

BOX2 = spaces.Box(-np.inf, np.inf, (2,), np.float32)
ACT1 = spaces.Box(-1.0, 1.0, (1,), np.float32)
A = np.array([[0.9, 0.2], [-0.2, 0.9]], dtype=np.float32)  # a damped rotation
B = np.array([0.0, 0.5], dtype=np.float32)


def linear_episodes(n_episodes: int, steps: int, seed: int, start: float = 0.0) -> dict[str, np.ndarray]:
    """Episodes of ``s' = A s + B a`` (reward ``s_0 - a``), flat, each starting at a random state near ``start``."""
    rng = np.random.default_rng(seed)
    parts: dict[str, list] = {k: [] for k in ("obs", "actions", "next_obs", "rewards", "dones")}
    for _ in range(n_episodes):
        s = (start + rng.uniform(-1, 1, 2)).astype(np.float32)
        for t in range(steps):
            a = rng.uniform(-1, 1, 1).astype(np.float32)
            s_next = A @ s + B * a[0]
            for k, v in zip(parts, (s, a, s_next, float(s[0] - a[0]), t == steps - 1), strict=True):
                parts[k].append(v)
            s = s_next
    return {k: np.asarray(v, dtype=np.float32) for k, v in parts.items()}


def linear_model(**kwargs) -> EnsembleDynamicsModel:
    """No hidden layer: a linear map of the normalised inputs, which represents the toy's dynamics exactly."""
    kwargs.setdefault("probabilistic", False)
    return EnsembleDynamicsModel(BOX2, ACT1, n_members=2, n_elites=2, hidden_sizes=(), learning_rate=1e-2, **kwargs)


def fit_args(d: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    return d["obs"], d["actions"], d["next_obs"], d["rewards"]


# ---------------------------------------------------------------------------------------------------------------
# the default is the one-step loss, unchanged
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("head", [dict(), dict(probabilistic=False), dict(n_components=2)], ids=["gauss", "mse", "mix"])
def test_default_is_the_one_step_fit(head):
    d = linear_episodes(4, 50, seed=0)
    successors = successors_from_dones(d["dones"])
    runs = {}
    for name, kwargs in (
        ("default", {}),
        ("explicit", dict(multi_step=1, multi_step_discount=0.9, successors=successors)),  # successors unused at K=1
        ("no windows", dict(multi_step=3, successors=np.full(len(d["obs"]), -1))),  # only the one-step term is left
    ):
        th.manual_seed(0)
        model = EnsembleDynamicsModel(BOX2, ACT1, n_members=2, n_elites=1, hidden_sizes=(16,), **head)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            metrics = model.fit(*fit_args(d), max_epochs=3, generator=th.Generator().manual_seed(1), **kwargs)
        if name == "no windows":
            assert any("only 0% of the training rows" in str(w.message) for w in caught)
            assert metrics.pop("window_steps") == 1.0
        else:
            assert not caught and "window_steps" not in metrics
        metrics.pop("fit_time")
        runs[name] = (model.state_dict(), metrics)
    ref_state, ref_metrics = runs["default"]
    for name in ("explicit", "no windows"):
        state, metrics = runs[name]
        assert metrics == ref_metrics, name
        for key, value in ref_state.items():
            assert th.equal(value, state[key]), (name, key)


# ---------------------------------------------------------------------------------------------------------------
# windows follow the episodes
# ---------------------------------------------------------------------------------------------------------------


def test_successors_from_dones_and_windows_stop_at_episode_ends_and_holdout_rows():
    dones = np.array([0, 0, 1, 0, 0, 0, 1, 0], dtype=np.float32)  # episodes: rows 0-2, 3-6, 7
    succ = successors_from_dones(dones)
    assert succ.tolist() == [1, 2, -1, 4, 5, 6, -1, -1]
    # two envs interleaved (row t * 2 + e): each row continues two rows later
    assert successors_from_dones(np.array([0, 0, 0, 1, 0, 0]), n_envs=2).tolist() == [2, 3, 4, -1, -1, -1]
    train_idx = th.tensor([0, 1, 2, 3, 4, 6, 7])  # row 5 is held out
    windows = _windows(th.as_tensor(succ), train_idx, n=8, multi_step=4)
    local = {int(g): i for i, g in enumerate(train_idx)}
    # rows of the training split (indices into it); a window ends at its episode's end or at the holdout row 5
    assert windows.tolist() == [
        [local[0], local[1], local[2], -1],
        [local[1], local[2], -1, -1],
        [local[2], -1, -1, -1],
        [local[3], local[4], -1, -1],
        [local[4], -1, -1, -1],
        [local[6], -1, -1, -1],
        [local[7], -1, -1, -1],
    ]


def filled_buffer(n_envs: int, size: int, steps: int, optimize_memory_usage: bool = False) -> ReplayBuffer:
    """A replay buffer of ``steps`` steps of ``n_envs`` envs whose observations count the steps of each env (env e at
    its step t observes ``[e, t]``), with episodes of 3 to 5 steps; ``steps > size`` wraps it around."""
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(size, BOX2, ACT1, "cpu", n_envs=n_envs, optimize_memory_usage=optimize_memory_usage,
                          handle_timeout_termination=not optimize_memory_usage)
    t = np.zeros(n_envs)
    left = rng.integers(3, 6, n_envs)
    for _ in range(steps):
        obs = np.stack([np.arange(n_envs), t], axis=1).astype(np.float32)
        left -= 1
        done = left == 0
        next_obs = obs + np.array([0.0, 1.0], dtype=np.float32)
        infos = [{"TimeLimit.truncated": bool(i % 2)} for i in range(n_envs)]
        buffer.add(obs, next_obs, rng.uniform(-1, 1, (n_envs, 1)), np.zeros(n_envs), done, infos)
        t = np.where(done, t + 100, t + 1)  # a new episode jumps ahead: its first state is not a next_obs
        left = np.where(done, rng.integers(3, 6, n_envs), left)
    return buffer


@pytest.mark.parametrize("n_envs,size,steps,optimize", [(1, 20, 30, False), (3, 30, 33, False), (2, 30, 27, True)],
                         ids=["one-env", "three-envs-wrapped", "memory-optimized-wrapped"])
def test_replay_buffer_successors_never_cross_envs_or_episodes(n_envs, size, steps, optimize):
    buffer = filled_buffer(n_envs, size, steps, optimize)
    data = flatten_replay_buffer(buffer)
    succ = replay_buffer_successors(buffer)
    assert succ.shape == (len(data["obs"]),) and buffer.full  # SB3 gives each env size // n_envs slots
    # the true next step of a row is the row that observes its next_obs (observations are unique: [env, step]),
    # except after a done (a termination or a time limit), where the next row starts a new episode
    slots = np.arange(buffer.buffer_size if buffer.full else buffer.pos)
    if optimize and buffer.full:
        slots = slots[slots != buffer.pos]
    dones = buffer.dones[slots].reshape(-1)
    row_of = {tuple(o): i for i, o in enumerate(data["obs"].tolist())}
    expected = [-1 if dones[i] > 0.5 else row_of.get(tuple(o), -1) for i, o in enumerate(data["next_obs"].tolist())]
    assert succ.tolist() == expected
    assert (succ >= 0).mean() > 0.5 and (dones > 0.5).any()


# ---------------------------------------------------------------------------------------------------------------
# the loss itself
# ---------------------------------------------------------------------------------------------------------------


def naive_open_loop_loss(model, idx, windows, obs, actions, next_obs, rewards, discount):
    """The open-loop terms, one member and one row at a time."""
    total = 0.0
    n_members, batch = idx.shape
    t_norm, i_norm = model.target_normalizer, model.input_normalizer
    for m in range(n_members):
        member = th.tensor([m])
        for b in range(batch):
            row = int(idx[m, b])
            s = th.as_tensor(obs[row])
            x = i_norm.normalize(model.make_inputs(s[None], actions[row][None]))
            mean, _ = model(x, member)
            for j in range(1, windows.shape[1]):
                row = int(windows[int(idx[m, b]), j])
                if row < 0:
                    break
                s = s + t_norm.denormalize(mean[0, 0])[: model.obs_dim]
                x = i_norm.normalize(model.make_inputs(s[None], actions[row][None]))
                mean, logvar = model(x, member)
                target = t_norm.normalize(th.cat([th.as_tensor(next_obs[row]) - s, th.tensor([rewards[row]])]))
                sq = (mean[0, 0] - target) ** 2
                if logvar is not None:
                    sq = sq * th.exp(-logvar[0, 0])
                total = total + discount**j * sq.mean() / batch
    return total


@pytest.mark.parametrize("head", [dict(), dict(probabilistic=False), dict(n_components=3)], ids=["gauss", "mse", "mix"])
def test_open_loop_loss_is_each_members_own_rollout(head):
    d = linear_episodes(3, 8, seed=1)
    obs, actions, next_obs, rewards = fit_args(d)
    th.manual_seed(0)
    model = EnsembleDynamicsModel(BOX2, ACT1, n_members=3, n_elites=2, hidden_sizes=(8,), **head)
    x, y = model.make_inputs(obs, actions), model.make_targets(obs, next_obs, rewards)
    model.input_normalizer.fit(x)
    model.target_normalizer.fit(y)
    train_idx = th.tensor([i for i in range(len(obs)) if i % 7 != 3])  # a few held-out rows cut windows
    windows = _windows(th.as_tensor(successors_from_dones(d["dones"])), train_idx, len(obs), multi_step=4)
    tr = train_idx
    x_train, y_train = model.input_normalizer.normalize(x)[tr], model.target_normalizer.normalize(y)[tr]
    idx = th.randint(len(tr), (3, 6), generator=th.Generator().manual_seed(2))
    with th.no_grad():
        _, _, mean0 = model._loss(x_train[idx], y_train[idx], return_mean=True)
        fast = _open_loop_loss(model, idx, mean0, windows, x_train, y_train, th.as_tensor(obs)[tr],
                               th.as_tensor(next_obs)[tr], 0.7)
        slow = naive_open_loop_loss(model, idx, windows, obs[tr], actions[tr], next_obs[tr], rewards[tr], 0.7)
    assert float(fast) > 0
    assert th.allclose(fast, th.as_tensor(slow, dtype=th.float32), rtol=1e-4)


def test_multi_step_loss_of_a_perfect_linear_model_goes_to_zero():
    d = linear_episodes(10, 40, seed=2)
    successors = successors_from_dones(d["dones"])
    th.manual_seed(0)
    model = linear_model()
    metrics = model.fit(*fit_args(d), successors=successors, multi_step=5, multi_step_discount=0.9, max_epochs=150,
                        patience=150, generator=th.Generator().manual_seed(0))
    assert 3.0 < metrics["window_steps"] < 5.0  # 20 % held-out rows and the episode ends cut some windows
    assert metrics["train_loss"] < 1e-3, metrics
    # the model's own 10-step open-loop prediction on new episodes is exact
    test = linear_episodes(2, 12, seed=3)
    s = th.as_tensor(test["obs"][[0, 12]])
    for t in range(10):
        s = model.sample(s, test["actions"][[t, 12 + t]], propagation="mean").next_obs
    assert th.allclose(s, th.as_tensor(test["next_obs"][[9, 21]]), atol=5e-3)


def test_windows_that_cross_an_episode_end_are_detectable():
    """Two episodes of the toy, the second starting far from where the first ended: with the episode ends the
    multi-step loss of the linear model goes to ~0; chaining the rows across the end (a wrong ``successors``) cannot be
    fitted, and the inferred successors (row continuity) do not chain them either."""
    first, second = linear_episodes(1, 100, seed=4), linear_episodes(1, 100, seed=5, start=4.0)
    d = {k: np.concatenate([first[k], second[k]]) for k in first}
    crossing = np.arange(1, len(d["obs"]) + 1)  # every row continues in the next: row 99 into the second episode
    crossing[-1] = -1
    losses = {}
    for name, successors in (("episodes", successors_from_dones(d["dones"])), ("crossing", crossing),
                             ("inferred", None)):
        th.manual_seed(0)
        model = linear_model(learn_reward=False, reward_fn=lambda o, a, n: th.zeros(o.shape[0]))
        metrics = model.fit(d["obs"], d["actions"], d["next_obs"], successors=successors, multi_step=4,
                            multi_step_discount=1.0, max_epochs=100, patience=100, holdout_ratio=0.0,
                            batch_size=32, generator=th.Generator().manual_seed(0))
        losses[name] = metrics["train_loss"]
    assert losses["episodes"] < 1e-3 and losses["inferred"] < 1e-3, losses
    assert losses["crossing"] > 10 * losses["episodes"], losses


def test_every_head_fits_with_multi_step_and_logs_it():
    d = linear_episodes(5, 40, seed=5)
    logger = Logger(folder=None, output_formats=[])
    for head in (dict(), dict(n_components=2), dict(probabilistic=False)):
        th.manual_seed(0)
        model = EnsembleDynamicsModel(BOX2, ACT1, n_members=2, n_elites=1, hidden_sizes=(16,), **head)
        metrics = model.fit(*fit_args(d), multi_step=3, max_epochs=3, logger=logger)  # successors inferred
        assert np.isfinite(metrics["train_loss"]) and 2.0 < metrics["window_steps"] <= 3.0
        assert logger.name_to_value["model/window_steps"] == metrics["window_steps"]


def sin_cos(obs: th.Tensor) -> th.Tensor:
    return th.cat([th.sin(obs), th.cos(obs)], dim=-1)


def test_obs_preprocess_is_applied_to_the_predicted_states():
    d = linear_episodes(2, 6, seed=6)
    obs, actions, next_obs, rewards = fit_args(d)
    th.manual_seed(0)
    model = EnsembleDynamicsModel(BOX2, ACT1, n_members=2, n_elites=1, hidden_sizes=(8,), obs_preprocess=sin_cos)
    x, y = model.make_inputs(obs, actions), model.make_targets(obs, next_obs, rewards)
    model.input_normalizer.fit(x)
    model.target_normalizer.fit(y)
    train_idx = th.arange(len(obs))
    windows = _windows(th.as_tensor(successors_from_dones(d["dones"])), train_idx, len(obs), multi_step=3)
    idx = th.tensor([[0, 3, 6], [1, 7, 9]])
    x_n, y_n = model.input_normalizer.normalize(x), model.target_normalizer.normalize(y)
    with th.no_grad():
        _, _, mean0 = model._loss(x_n[idx], y_n[idx], return_mean=True)
        fast = _open_loop_loss(model, idx, mean0, windows, x_n, y_n, th.as_tensor(obs), th.as_tensor(next_obs), 0.5)
        slow = naive_open_loop_loss(model, idx, windows, obs, actions, next_obs, rewards, 0.5)
    assert th.allclose(fast, th.as_tensor(slow, dtype=th.float32), rtol=1e-4)


# ---------------------------------------------------------------------------------------------------------------
# refused values
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs,match", [
    (dict(multi_step=0), "multi_step must be an integer >= 1"),
    (dict(multi_step=2.0), "multi_step must be an integer >= 1"),
    (dict(multi_step=True), "multi_step must be an integer >= 1"),
    (dict(multi_step=3, multi_step_discount=0.0), r"multi_step_discount must be a number in \(0, 1\]"),
    (dict(multi_step=3, multi_step_discount=1.5), r"multi_step_discount must be a number in \(0, 1\]"),
    (dict(multi_step_discount=-0.5), r"multi_step_discount must be a number in \(0, 1\]"),
    (dict(multi_step=3, successors=np.zeros(5, dtype=np.int64)), r"successors must be \(200,\) integer row indices"),
    (dict(multi_step=3, successors=np.full(200, 0.5)), "successors must be .* integer row indices"),
    (dict(multi_step=3, successors=np.full(200, 200)), r"successors must be row indices in \[0, 200\) or -1"),
    (dict(multi_step=3, successors=np.arange(200)), "successors must not point a row to itself"),
])
def test_invalid_multi_step_settings_refused(kwargs, match):
    d = linear_episodes(5, 40, seed=7)
    model = linear_model()
    with pytest.raises(ValueError, match=match) as err:
        model.fit(*fit_args(d), max_epochs=1, **kwargs)
    assert "\n" not in str(err.value)


def test_algorithms_refuse_invalid_multi_step_at_construction():
    with pytest.raises(ValueError, match="^MBPO: model_fit_kwargs multi_step must be an integer >= 1"):
        MBPO("MlpPolicy", "Pendulum-v1", model_fit_kwargs=dict(multi_step=0))
    with pytest.raises(ValueError, match=r"^PETS: model_fit_kwargs multi_step_discount must be a number in \(0, 1\]"):
        PETS("MPCPolicy", "Pendulum-v1", model_fit_kwargs=dict(multi_step=3, multi_step_discount=2))
    with pytest.raises(ValueError, match="must not set 'successors'"):
        MBPO("MlpPolicy", "Pendulum-v1", model_fit_kwargs=dict(successors=np.zeros(3)))


# ---------------------------------------------------------------------------------------------------------------
# through the algorithms
# ---------------------------------------------------------------------------------------------------------------

TINY_MODEL = dict(n_members=2, n_elites=1, hidden_sizes=[16])


def test_mbpo_fits_with_the_multi_step_loss_along_the_buffers_episodes():
    agent = MBPO("MlpPolicy", "Pendulum-v1", model_kwargs=TINY_MODEL, learning_starts=100, gradient_steps=1,
                 model_fit_kwargs=dict(multi_step=3, multi_step_discount=0.8, max_epochs=2, min_steps=0),
                 batch_size=32, policy_kwargs=dict(net_arch=[16]), model_train_freq=100, rollouts_per_step=4,
                 epoch_length=100, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "rows have no next step" warning: the buffer's successors are passed
        agent.learn(300)
    assert agent.model_based_state.n_fits >= 2
    # Pendulum's 200-step episodes: nearly every row has its 3-step window, less the holdout rows' cuts
    assert 2.0 < agent.logger.name_to_value["model/window_steps"] <= 3.0


def test_model_learning_callback_passes_the_buffers_successors_within_max_fit_transitions():
    from stable_baselines3 import SAC

    from sb3_mbrl.common.buffers import ModelAugmentedReplayBuffer
    from sb3_mbrl.common.callbacks import ModelLearningCallback

    agent = SAC("MlpPolicy", "Pendulum-v1", replay_buffer_class=ModelAugmentedReplayBuffer, learning_starts=150,
                policy_kwargs=dict(net_arch=[16]), batch_size=32, seed=0)
    model = EnsembleDynamicsModel(agent.observation_space, agent.action_space, **TINY_MODEL)
    agent.dynamics_model = model
    seen = []
    fit = model.fit

    def spy(obs, actions, next_obs, *args, **kwargs):
        seen.append((obs, next_obs, kwargs["successors"]))
        return fit(obs, actions, next_obs, *args, **kwargs)

    model.fit = spy
    callback = ModelLearningCallback(model_train_freq=150, max_fit_transitions=120,
                                     fit_kwargs=dict(multi_step=4, max_epochs=1))
    agent.learn(300, callback=callback)  # fits at steps 150 (rows 30-149) and 300 (rows 180-299: an episode end)
    assert len(seen) == 2
    for obs, next_obs, succ in seen:
        assert len(succ) == len(obs) == 120
        linked = succ >= 0
        assert np.array_equal(next_obs[linked], obs[succ[linked]])
    assert np.flatnonzero(seen[0][2] < 0).tolist() == [119]  # only the newest row has no next step yet
    assert np.flatnonzero(seen[1][2] < 0).tolist() == [19, 119]  # row 19 is step 199, the end of the first episode


def test_pets_fits_with_the_multi_step_loss():
    agent = PETS("MPCPolicy", "Pendulum-v1", model_kwargs=TINY_MODEL,
                 model_fit_kwargs=dict(multi_step=3, max_epochs=2), planner_kwargs=dict(population_size=20,
                                                                                        iterations=2),
                 horizon=5, n_particles=2, learning_starts=100, model_train_freq=100, seed=0)
    model = agent.policy.dynamics_model
    fit, seen = model.fit, []

    def spy(*args, **kwargs):
        seen.append(fit(*args, **kwargs))
        return seen[-1]

    model.fit = spy
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one env: the buffer's rows are one stream, the successors are inferred
        agent.learn(300)  # fits at 100 and 200 steps (an episode end) and 300
    assert agent.model_based_state.n_fits == len(seen) == 3
    # Pendulum's 200-step episodes: nearly every row has its 3-step window, less the holdout rows' cuts
    assert all(2.0 < m["window_steps"] <= 3.0 for m in seen), seen
