"""rl-zoo3 integration: configs, argv assembly, registration, samplers, CLI smoke runs, plots, logger metrics."""

import filecmp
import inspect
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml

from sb3_mbrl import MBPO, PETS, hyperparams_opt, zoo, zoo_registry

REPO = Path(__file__).resolve().parents[1]
TOP_CONFIGS = REPO / "zoo_configs"
# rl-zoo3 keys that are not constructor arguments (see rl_zoo3.exp_manager._preprocess_hyperparams)
ZOO_KEYS = {
    "n_timesteps", "n_envs", "env_wrapper", "vec_env_wrapper", "callback", "normalize", "frame_stack",
    "env_kwargs", "monitor_kwargs", "noise_type", "noise_std",
}
# Overrides that make any MBPO entry run in seconds
TINY_MBPO = [
    "learning_starts:100", "gradient_steps:1", "batch_size:32", "model_kwargs:dict(n_members=2,n_elites=1,hidden_sizes=[16])",
    "policy_kwargs:dict(net_arch=[16])", "rollouts_per_step:4", "model_train_freq:100",
    "model_fit_kwargs:dict(max_epochs=2)", "rollout_schedule:[1,1,1,1]",
]
# Cheap settings for the algorithms still being merged (hyperparameter names of their planned APIs)
TINY = {
    "mbpo": ("Pendulum-v1", TINY_MBPO),
    "pets": ("Pendulum-v1", [
        "learning_starts:50", "model_train_freq:100", "model_fit_kwargs:dict(max_epochs=2)",
        "model_kwargs:dict(n_members=2,n_elites=1,hidden_sizes=[16])", "horizon:3", "n_particles:2",
        "planner_kwargs:dict(population_size=8,iterations=1)",
    ]),
    "dyna_dqn": ("CartPole-v1", [
        "learning_starts:100", "train_freq:50", "gradient_steps:5",
        "model_kwargs:dict(n_members=2,n_elites=1,hidden_sizes=[16])", "policy_kwargs:dict(net_arch=[16])",
        "model_train_freq:100", "rollouts_per_step:2", "model_fit_kwargs:dict(max_epochs=2)",
    ]),
    "dyna_q": ("sb3_mbrl/DynaMaze-v0", []),
    "muzero": ("sb3_mbrl/CombinationLock-v0", [
        "learning_starts:50", "n_simulations:4", "batch_size:16", "policy_kwargs:dict(net_arch=[16],latent_dim=8)",
    ]),
}


def run_cli(*args: str, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-m", "sb3_mbrl.zoo", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert result.returncode == 0, f"sb3-mbrl {' '.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def algorithm_class(name: str):
    cls = zoo_registry.ZOO_BY_NAME[name].load()
    if cls is None:
        pytest.skip(f"{name}: its class ({zoo_registry.ZOO_BY_NAME[name].import_path}) is not importable yet (not merged)")
    return cls


def constructor_params(cls) -> set[str]:
    return set(inspect.signature(cls.__init__).parameters) - {"self"}


# ---------------------------------------------------------------------------------------------------- configs


def test_top_level_configs_match_packaged_ones():
    packaged = sorted(p.name for p in zoo_registry.CONFIG_DIR.glob("*.yml"))
    assert packaged == sorted(p.name for p in TOP_CONFIGS.glob("*.yml"))
    assert set(packaged) == {f"{algo.name}.yml" for algo in zoo_registry.ZOO_ALGORITHMS}
    for name in packaged:
        assert filecmp.cmp(zoo_registry.CONFIG_DIR / name, TOP_CONFIGS / name, shallow=False), (
            f"zoo_configs/{name} differs from sb3_mbrl/zoo_configs/{name}: `cp sb3_mbrl/zoo_configs/*.yml zoo_configs/`"
        )


@pytest.mark.parametrize("algo", [a.name for a in zoo_registry.ZOO_ALGORITHMS])
def test_config_entries_are_well_formed(algo):
    entries = yaml.safe_load(zoo_registry.ZOO_BY_NAME[algo].config.read_text())
    assert zoo_registry.ZOO_BY_NAME[algo].default_env in entries
    for env_id, entry in entries.items():
        assert int(float(entry["n_timesteps"])) > 0 and "policy" in entry, env_id
        for key in ("policy_kwargs", "replay_buffer_kwargs", "monitor_kwargs"):
            if isinstance(entry.get(key), str):
                assert isinstance(eval(entry[key]), dict), (env_id, key)


@pytest.mark.parametrize("algo", [a.name for a in zoo_registry.ZOO_ALGORITHMS])
def test_config_keys_are_constructor_arguments(algo):
    cls = algorithm_class(algo)
    params = constructor_params(cls)
    entries = yaml.safe_load(zoo_registry.ZOO_BY_NAME[algo].config.read_text())
    for env_id, entry in entries.items():
        unknown = set(entry) - params - ZOO_KEYS
        assert not unknown, f"{algo} {env_id}: {sorted(unknown)} are not {cls.__name__} arguments"


MBPO_ENTRIES = yaml.safe_load((zoo_registry.CONFIG_DIR / "mbpo.yml").read_text())


@pytest.mark.parametrize("env_id", sorted(MBPO_ENTRIES))
def test_mbpo_entries_build(env_id, tmp_path, monkeypatch):
    """Every MBPO entry gives a working agent (the hyperparameters rl-zoo3 would pass, on the wrapped env)."""
    import rl_zoo3.exp_manager
    from rl_zoo3.utils import get_wrapper_class

    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory

    zoo.import_env_packages(["--env", env_id])
    entry = dict(MBPO_ENTRIES[env_id])
    try:
        env = gym.make(env_id, **entry.get("env_kwargs", {}))
    except Exception as err:  # noqa: BLE001  (Fetch fails to build with some mujoco versions)
        pytest.skip(f"{env_id} cannot be built here: {type(err).__name__} {err}")
    wrapper = get_wrapper_class(entry)
    env = wrapper(env) if wrapper is not None else env
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_KEYS}
    for key in ("policy_kwargs", "replay_buffer_class", "replay_buffer_kwargs"):  # rl-zoo3 evaluates these strings
        if isinstance(kwargs.get(key), str):
            kwargs[key] = eval(kwargs[key], vars(rl_zoo3.exp_manager))
    model = MBPO(env=env, **{**kwargs, "buffer_size": 1000})
    assert model.dynamics_model.n_members == entry["model_kwargs"]["n_members"]
    model.predict(env.observation_space.sample())
    if env_id == "Ant-v5":
        assert env.observation_space.shape == (27,)  # the paper's observation, without contact forces
    if entry["policy"] == "MultiInputPolicy":  # a goal env natively: HER with imagined goal rollouts
        from sb3_mbrl.common.goal import GoalModelAugmentedReplayBuffer

        assert isinstance(model.replay_buffer, GoalModelAugmentedReplayBuffer)
        assert model.replay_buffer.n_sampled_goal == entry.get("replay_buffer_kwargs", {}).get("n_sampled_goal", 4)


MUZERO_ENTRIES = yaml.safe_load((zoo_registry.CONFIG_DIR / "muzero.yml").read_text())


@pytest.mark.parametrize("env_id", sorted(MUZERO_ENTRIES))
def test_muzero_entries_build(env_id):
    """Every MuZero entry gives a working agent with the hyperparameters rl-zoo3 would pass (the lock's: those of
    the learning check in tests/test_muzero.py)."""
    from sb3_mbrl import MuZero

    entry = dict(MUZERO_ENTRIES[env_id])
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_KEYS}
    kwargs.update(policy_kwargs=eval(kwargs.get("policy_kwargs", "None")))
    model = MuZero(env=env_id, seed=0, **kwargs)
    if env_id == "sb3_mbrl/CombinationLock-v0":
        assert (model.gamma, model.n_simulations, model.td_steps, model.batch_size) == (0.9, 25, 15, 64)
        assert model.policy.net_arch == [32] and model.policy.latent_dim == 16
    model.predict(model.observation_space.sample(), deterministic=True)


def test_muzero_sampler_draws_valid_settings():
    """Sampled MuZero configurations construct and train (a few steps each, on the lock)."""
    from sb3_mbrl import MuZero

    zoo_algo = zoo_registry.ZOO_BY_NAME["muzero"]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(3):
        trial = study.ask()
        sampled = zoo_algo.sampler(trial, 2, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        assert 0.9 <= sampled["gamma"] < 1.0 and set(sampled["policy_kwargs"]) == {"net_arch", "latent_dim"}
        assert sampled["policy_kwargs"]["net_arch"] in hyperparams_opt.MUZERO_NET_ARCHS.values()
        sampled.update(n_simulations=2, batch_size=4)  # keep the check short
        model = MuZero("MuZeroPolicy", "sb3_mbrl/CombinationLock-v0", learning_starts=10, seed=0, **sampled)
        model.learn(20)
        assert model.num_timesteps == 20
        study.tell(trial, 0.0)


# ---------------------------------------------------------------------------------------------------- argv


def test_default_train_argv_is_mbpo_on_pendulum():
    assert zoo.build_train_argv([]) == [
        "--algo", "mbpo", "--env", "Pendulum-v1", "--conf-file", str(zoo_registry.CONFIG_DIR / "mbpo.yml"),
        "--num-threads", "1", "--progress", "--eval-freq", "200",
    ]


def test_user_options_win_and_baselines_use_rl_zoo_configs():
    argv = zoo.build_train_argv(["--env", "Hopper-v5", "--num-threads", "4", "-n", "1000"])
    assert argv[:2] == ["--algo", "mbpo"] and "--env" not in argv[:-6]
    assert argv[argv.index("--num-threads") + 1] == "4" and argv.count("--num-threads") == 1
    assert argv[argv.index("--eval-freq") + 1] == "50"  # 1000 // 20
    # user values come last, so they win in argparse even when repeated
    assert zoo.build_train_argv(["--algo", "sac", "--env", "Pendulum-v1"])[-4:] == ["--algo", "sac", "--env", "Pendulum-v1"]
    sac_argv = zoo.build_train_argv(["--algo", "sac", "--env", "Pendulum-v1"])
    assert "--conf-file" not in sac_argv  # rl-zoo3's own sac.yml and settings
    # ... but 20 evaluations, of the 20k steps of rl-zoo3's sac.yml entry or of the user's -n (rl-zoo3's fixed 25000
    # would record none in a short baseline run, which `plot curves` would then leave out)
    assert sac_argv[sac_argv.index("--eval-freq") + 1] == "1000"
    sac_short = zoo.build_train_argv(["--algo", "sac", "--env", "Pendulum-v1", "-n", "4000"])
    assert sac_short[sac_short.index("--eval-freq") + 1] == "200"
    custom = zoo.build_train_argv(["-conf", "my.yml", "--eval-freq", "10", "--no-progress"])
    assert "--conf-file" not in custom and "--progress" not in custom and "--no-progress" not in custom
    assert "--progress" not in zoo.build_train_argv(["--optimize", "--storage", "x.log"])
    assert zoo.build_enjoy_argv([]) == ["--algo", "mbpo", "--env", "Pendulum-v1", "--folder", "logs", "--num-threads", "1"]


def test_yaml_env_kwargs_reach_the_evaluation_env():
    argv = zoo.build_train_argv(["--env", "Ant-v5"])
    assert argv[argv.index("--eval-env-kwargs") + 1] == "include_cfrc_ext_in_observation:False"
    assert "--eval-env-kwargs" not in zoo.build_train_argv(["--env", "Ant-v5", "--env-kwargs", "reset_noise_scale:0.2"])
    assert "--eval-env-kwargs" not in zoo.build_train_argv(["--env", "Hopper-v5"])


def test_storage_must_be_a_journal_file_or_url():
    for ok in ("study.log", "sqlite:///optuna.db", "mysql://user@host/db"):
        zoo.build_train_argv(["--optimize", "--storage", ok])
    with pytest.raises(SystemExit, match="must end in '.log'"):
        zoo.build_train_argv(["--optimize", "--storage", "study.journal"])


# ---------------------------------------------------------------------------------------------------- registry


def test_registration_and_missing_algorithms(tmp_path, monkeypatch):
    from rl_zoo3 import hyperparams_opt as rl_zoo_hyperparams_opt
    from rl_zoo3.utils import ALGOS

    registered = zoo_registry.register()
    assert registered["mbpo"] is MBPO and ALGOS["mbpo"] is MBPO
    assert rl_zoo_hyperparams_opt.HYPERPARAMS_SAMPLER["mbpo"] is hyperparams_opt.sample_mbpo_params
    assert rl_zoo_hyperparams_opt.HYPERPARAMS_CONVERTER["mbpo"] is hyperparams_opt.convert_mbpo_params
    assert set(registered) == set(zoo_registry.available_algorithms())
    # not merged yet: skipped
    def entry(import_path: str) -> zoo_registry.ZooAlgorithm:
        return zoo_registry.ZooAlgorithm(
            "x", import_path, hyperparams_opt.sample_mbpo_params, hyperparams_opt.convert_mbpo_params, "Pendulum-v1"
        )

    assert entry("sb3_mbrl:NotMergedYet").load() is None
    assert entry("sb3_mbrl.not_merged:X").load() is None
    # a module that exists but fails to import is a bug, not a missing algorithm
    (tmp_path / "broken_algo.py").write_text("import a_dependency_that_is_not_installed\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError):
        entry("broken_algo:X").load()


def test_usage(capsys):
    for argv in ([], ["--help"], ["-h"]):
        zoo.main(argv)
        out = capsys.readouterr().out
        assert "usage: sb3-mbrl {train,enjoy,plot}" in out and "mbpo" in out
    with pytest.raises(SystemExit, match="unknown command 'fit'"):
        zoo.main(["fit"])


def test_unavailable_algorithm_is_a_clear_error():
    missing = [a.name for a in zoo_registry.ZOO_ALGORITHMS if a.load() is None]
    if not missing:
        pytest.skip("every algorithm is merged")
    with pytest.raises(SystemExit, match=f"{missing[0]} is not available"):
        zoo.main(["train", "--algo", missing[0]])


def test_plots_do_not_import_the_cli():
    """One import direction: the CLI (sb3_mbrl.zoo) imports plots when it plots, plots never import the CLI."""
    code = "import sys, sb3_mbrl.plots; assert 'sb3_mbrl.zoo' not in sys.modules, 'plots imported the CLI'"
    subprocess.run([sys.executable, "-c", code], check=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=120)


def test_dyna_q_sampler_draws_only_valid_settings():
    """Every sampled DynaQ configuration constructs (prioritized sweeping with 0 planning steps is refused, so the
    sampler must not draw it)."""
    zoo_algo = zoo_registry.ZOO_BY_NAME["dyna_q"]
    cls = algorithm_class("dyna_q")
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    seen = set()
    for _ in range(150):
        trial = study.ask()
        sampled = zoo_algo.sampler(trial, 4, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        cls("TabularQPolicy", "sb3_mbrl/DynaMaze-v0", **sampled)
        seen.add((sampled["n_planning_steps"] == 0, sampled.get("planning_mode")))
        study.tell(trial, 0.0)
    assert (True, None) in seen and (False, "prioritized") in seen and (False, "uniform") in seen


def test_pets_tree_search_entry_tunes_the_search(monkeypatch):
    """A PETS entry that plans with mcts (Discrete actions) is tuned over the search's settings, not CEM's."""
    from sb3_mbrl import PETS

    seen = []
    monkeypatch.setattr(zoo, "_run_rl_zoo", lambda *args: seen.append(set(hyperparams_opt.TREE_SEARCH)))
    zoo.train(["--algo", "pets", "--env", "CartPole-v1", "--optimize", "--n-trials", "1"])
    zoo.train(["--algo", "pets", "--env", "Pendulum-v1", "--optimize", "--n-trials", "1"])
    assert seen == [{"pets"}, set()]
    monkeypatch.setattr(hyperparams_opt, "TREE_SEARCH", {"pets"})
    zoo_algo = zoo_registry.ZOO_BY_NAME["pets"]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(3):
        trial = study.ask()
        sampled = zoo_algo.sampler(trial, 2, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        assert sampled["planner"] == "mcts" and {"n_simulations", "rollout_depth", "gamma"} <= set(sampled["planner_kwargs"])
        assert zoo_algo.converter(trial.params) == sampled
        PETS("MPCPolicy", "CartPole-v1", learning_starts=50, **sampled)  # a valid configuration
        study.tell(trial, 0.0)


def test_enjoy_without_requests_names_the_fix(monkeypatch):
    """rl-zoo3's enjoy imports requests without depending on it: one line naming the fix, not a traceback."""
    for module in ("rl_zoo3.enjoy", "rl_zoo3.load_from_hub"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    monkeypatch.setitem(sys.modules, "requests", None)  # `import requests` raises ModuleNotFoundError
    with pytest.raises(SystemExit, match=r"needs `requests`.*sb3-mbrl\[zoo\]"):
        zoo.enjoy(["--no-render"])


@pytest.mark.parametrize("algo", [a.name for a in zoo_registry.ZOO_ALGORITHMS])
def test_samplers_and_converters(algo, monkeypatch):
    zoo_algo = zoo_registry.ZOO_BY_NAME[algo]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(5):
        trial = study.ask()
        sampled = zoo_algo.sampler(trial, 1, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        # what rl-zoo3 rebuilds from a stored trial (--trial-id) is what the trial trained with
        assert zoo_algo.converter(trial.params) == sampled
        study.tell(trial, 0.0)
    cls = zoo_algo.load()
    if cls is not None:
        assert set(sampled) <= constructor_params(cls)
    # hyperparameters fixed with --hyperparams are not tuned
    monkeypatch.setattr(hyperparams_opt, "PINNED_HYPERPARAMS", {"learning_rate", "policy_kwargs", "model_kwargs"})
    trial = study.ask()
    sampled = zoo_algo.sampler(trial, 1, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
    assert not {"learning_rate", "policy_kwargs", "model_kwargs"} & set(sampled)
    assert not {"learning_rate", "net_arch", "model_arch"} & set(trial.params)


# ---------------------------------------------------------------------------------------------------- CLI runs


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """`sb3-mbrl train` with no algorithm, env or config (the embedded default), only made short."""
    cwd = tmp_path_factory.mktemp("default_run")
    result = run_cli("train", "-n", "300", "--eval-freq", "150", "--eval-episodes", "2", cwd=cwd)
    return cwd, result


def test_default_train_writes_where_rl_zoo_does(default_run):
    cwd, result = default_run
    run_dir = cwd / "logs" / "mbpo" / "Pendulum-v1_1"
    for name in ("evaluations.npz", "Pendulum-v1.zip", "best_model.zip", "0.monitor.csv", "Pendulum-v1/config.yml"):
        assert (run_dir / name).is_file(), name
    with np.load(run_dir / "evaluations.npz") as data:
        assert list(data["timesteps"]) == [150, 300] and data["results"].shape == (2, 2)
    config = yaml.load((run_dir / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert dict(config)["model_kwargs"]["hidden_sizes"] == [64, 64]  # from the embedded zoo_configs/mbpo.yml
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["num_threads"] == 1 and args["progress"] and args["conf_file"].endswith("mbpo.yml")
    assert "300/300" in result.stdout  # the progress bar
    model = MBPO.load(run_dir / "Pendulum-v1.zip", device="cpu")
    assert model.num_timesteps == 300 and model.model_based_state.n_fits >= 1


def test_enjoy_runs_the_trained_agent(default_run):
    cwd, _ = default_run
    result = run_cli("enjoy", "--no-render", "-n", "400", cwd=cwd)
    assert "Mean reward" in result.stdout


def test_plot_commands_write_png(default_run, tmp_path):
    from sb3_mbrl import plots

    cwd, _ = default_run
    logs = cwd / "logs"
    # a fake SAC baseline with two seeds next to the real MBPO run
    for run_id, offset in ((1, 0.0), (2, 100.0)):
        run_dir = logs / "sac" / f"Pendulum-v1_{run_id}"
        run_dir.mkdir(parents=True)
        np.savez(run_dir / "evaluations.npz", timesteps=np.array([100, 200, 300]),
                 results=np.array([[-1500.0], [-1200.0], [-900.0]]) + offset, ep_lengths=np.full((3, 1), 200))
    (logs / "sac" / "Pendulum-v1_3").mkdir()  # a run without evaluations: left out, with a warning that says so
    curves_png = tmp_path / "curves.png"
    with pytest.warns(UserWarning, match="Pendulum-v1_3 has no evaluations.npz"):
        plots.load_evaluations(str(logs), "sac", "Pendulum-v1")
    plots.main(["curves", "--env", "Pendulum-v1", "-f", str(logs), "-o", str(curves_png)])
    assert curves_png.stat().st_size > 0
    curves = plots.plot_learning_curves(["Pendulum-v1"], [str(logs)], output=str(tmp_path / "c2.png"))["Pendulum-v1"]
    by_label = {c.label: c for c in curves}
    assert set(by_label) == {"MBPO", "SAC"} and by_label["SAC"].n_runs == 2
    np.testing.assert_allclose(by_label["SAC"].mean, [-1450.0, -1150.0, -850.0])

    prefix = tmp_path / "diag" / "pendulum"
    plots.main(["model", "-f", str(logs), "--episodes", "1", "--max-steps", "60", "--horizon", "5", "--dims", "0", "2",
                "-o", str(prefix)])
    for suffix in ("_model_error.png", "_model_rollouts.png"):
        assert Path(f"{prefix}{suffix}").stat().st_size > 0


def test_k_step_errors_are_zero_for_a_perfect_model():
    from sb3_mbrl.plots import Trajectory, k_step_errors, open_loop_predictions

    class Sample:
        def __init__(self, next_obs):
            import torch as th

            self.next_obs = th.as_tensor(next_obs)

    class PerfectModel:  # s' = s + a
        def sample(self, obs, action, propagation):
            assert propagation == "mean"
            return Sample(obs + action)

    actions = np.linspace(-1, 1, 10, dtype=np.float32)[:, None]
    states = np.concatenate([[[0.0]], np.cumsum(actions, axis=0)]).astype(np.float32)
    traj = Trajectory(states, actions)
    pred = open_loop_predictions(PerfectModel(), traj, np.array([0, 8]), horizon=3)
    np.testing.assert_allclose(pred[0, :, 0], states[1:4, 0], atol=1e-6)
    assert np.isnan(pred[1, 2]).all()  # runs past the episode
    rmse, std = k_step_errors(PerfectModel(), [traj], horizon=4)
    np.testing.assert_allclose(rmse, 0.0, atol=1e-6)
    assert std.shape == (1,)


def test_optuna_with_journal_storage(tmp_path):
    journal = tmp_path / "optuna" / "journal.log"
    result = run_cli(
        "train", "--optimize", "--n-trials", "2", "--storage", str(journal), "--study-name", "zoo-test",
        "-n", "200", "--n-evaluations", "1", "--eval-episodes", "1", "--sampler", "random", "--pruner", "none",
        "--no-optim-plots", "-f", str(tmp_path / "logs"), "--hyperparams", *TINY_MBPO, cwd=tmp_path,
    )
    assert "not tuned" in result.stdout
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    study = optuna.load_study(study_name="zoo-test", storage=storage)
    trials = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(trials) == 2
    # tuned: SAC's discount, learning rate and Polyak coefficient and the real ratio; the rest was pinned
    assert set(trials[0].params) == {"one_minus_gamma", "learning_rate", "tau", "real_ratio"}
    best = hyperparams_opt.convert_mbpo_params(study.best_trial.params)
    assert set(best) <= set(inspect.signature(MBPO.__init__).parameters)


@pytest.mark.parametrize("env_id", ["PointMaze_UMazeDense-v3", "FetchReachDense-v4"])
def test_robotics_entry_runs_from_yaml(env_id, tmp_path):
    gymnasium_robotics = pytest.importorskip("gymnasium_robotics")
    assert gymnasium_robotics is not None  # Fetch builds with the mujoco the `robotics` extra pins
    run_cli("train", "--env", env_id, "-n", "300", "--eval-freq", "150", "--eval-episodes", "1", "--no-progress",
            "-f", str(tmp_path / "logs"), "--hyperparams", *TINY_MBPO, cwd=tmp_path)
    run_dir = tmp_path / "logs" / "mbpo" / f"{env_id}_1"
    assert (run_dir / "evaluations.npz").is_file() and (run_dir / f"{env_id}.zip").is_file()
    model = MBPO.load(run_dir / f"{env_id}.zip", device="cpu")
    assert len(model.observation_space.shape) == 1  # the Dict observation was flattened by the YAML's env_wrapper


@pytest.mark.parametrize("env_id", ["GoalPointReach-v0", "FetchReach-v4", "FetchPush-v4"])
def test_goal_entry_runs_from_yaml(env_id, tmp_path):
    """The goal-env entries (MultiInputPolicy: MBPO + HER on the Dict observations) train and replay from the CLI."""
    from sb3_mbrl.common.goal import GoalModelAugmentedReplayBuffer

    if env_id.startswith("Fetch"):
        pytest.importorskip("gymnasium_robotics")
    run_cli("train", "--env", env_id, "-n", "300", "--eval-freq", "150", "--eval-episodes", "1", "--no-progress",
            "-f", str(tmp_path / "logs"), "--hyperparams", *TINY_MBPO, cwd=tmp_path)
    run_dir = tmp_path / "logs" / "mbpo" / f"{env_id}_1"
    assert (run_dir / "evaluations.npz").is_file()
    model = MBPO.load(run_dir / f"{env_id}.zip", env=make_goal_env(env_id), device="cpu")
    assert isinstance(model.observation_space, gym.spaces.Dict)
    assert isinstance(model.replay_buffer, GoalModelAugmentedReplayBuffer) and model.model_based_state.n_fits >= 1
    run_cli("enjoy", "--env", env_id, "-f", str(tmp_path / "logs"), "--no-render", "-n", "100", cwd=tmp_path)


def make_goal_env(env_id: str):
    from stable_baselines3.common.env_util import make_vec_env

    return make_vec_env(env_id, n_envs=1, env_kwargs=MBPO_ENTRIES[env_id].get("env_kwargs"))


@pytest.mark.parametrize("algo", ["pets", "dyna_dqn", "dyna_q", "muzero"])
def test_other_algorithms_train_from_yaml(algo, tmp_path):
    algorithm_class(algo)
    env_id, overrides = TINY[algo]
    args = ["train", "--algo", algo, "--env", env_id, "-n", "300", "--eval-freq", "150", "--eval-episodes", "1",
            "--no-progress", "-f", str(tmp_path / "logs")]
    run_cli(*args, *(["--hyperparams", *overrides] if overrides else []), cwd=tmp_path)
    run_dir = tmp_path / "logs" / algo / f"{env_id.replace('/', '-')}_1"
    assert (run_dir / "evaluations.npz").is_file()
    run_cli("enjoy", "--algo", algo, "--env", env_id, "-f", str(tmp_path / "logs"), "--no-render", "-n", "200", cwd=tmp_path)


def test_pets_mcts_trains_from_yaml(tmp_path):
    """The Discrete-action PETS entry (CartPole-v1, planner 'mcts') trains and replays from the CLI."""
    algorithm_class("pets")
    overrides = ["learning_starts:50", "model_train_freq:100", "model_fit_kwargs:dict(max_epochs=2)",
                 "model_kwargs:dict(n_members=2,n_elites=1,hidden_sizes=[16])",
                 "planner_kwargs:dict(n_simulations=4,rollout_depth=2,n_rollouts=2)"]
    run_cli("train", "--algo", "pets", "--env", "CartPole-v1", "-n", "200", "--eval-freq", "100", "--eval-episodes", "1",
            "--no-progress", "-f", str(tmp_path / "logs"), "--hyperparams", *overrides, cwd=tmp_path)
    run_dir = tmp_path / "logs" / "pets" / "CartPole-v1_1"
    assert (run_dir / "evaluations.npz").is_file()
    model = PETS.load(run_dir / "CartPole-v1.zip", device="cpu")
    assert model.policy.planner == "mcts" and model.policy.make_search().n_simulations == 4
    run_cli("enjoy", "--algo", "pets", "--env", "CartPole-v1", "-f", str(tmp_path / "logs"), "--no-render", "-n", "100",
            cwd=tmp_path)


# ---------------------------------------------------------------------------------------------------- logger


def test_model_metrics_reach_the_logger_output(tmp_path):
    from stable_baselines3.common.logger import configure

    model = MBPO("MlpPolicy", "Pendulum-v1", learning_starts=100, gradient_steps=1, batch_size=32,
                 policy_kwargs=dict(net_arch=[16]), model_kwargs=dict(n_members=2, n_elites=1, hidden_sizes=(16,)),
                 model_fit_kwargs=dict(max_epochs=2),
                 model_train_freq=100, rollouts_per_step=4, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(400, log_interval=1)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("model/holdout_mse", "model/train_loss", "model/n_fits", "model/rollout_length", "model/imagined_size"):
        assert key in header, key


def test_model_metrics_in_tensorboard_from_the_cli(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_cli("train", "-n", "300", "--eval-freq", "150", "--eval-episodes", "1", "--no-progress",
            "-tb", str(tmp_path / "tb"), "-f", str(tmp_path / "logs"), "--hyperparams", *TINY_MBPO, cwd=tmp_path)
    event_dirs = [p.parent for p in (tmp_path / "tb").rglob("events.out.tfevents.*")]
    assert event_dirs
    accumulator = EventAccumulator(str(event_dirs[0]))
    accumulator.Reload()
    assert {"model/holdout_mse", "model/rollout_length"} <= set(accumulator.Tags()["scalars"])


def test_env_without_yaml_entry_gets_one_line_naming_the_fix(tmp_path):
    config = tmp_path / "mine.yml"
    config.write_text("Pendulum-v1:\n  n_timesteps: 100\n  policy: MlpPolicy\n")
    with pytest.raises(SystemExit, match=r"has no entry for 'MountainCarContinuous-v0' \(it has: Pendulum-v1\).*-conf my.yml"):
        zoo.train(["--algo", "mbpo", "--env", "MountainCarContinuous-v0", "-conf", str(config)])


def test_default_evaluations_start_after_learning_starts(tmp_path, monkeypatch):
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_mbrl.common.callbacks import EvalAfterLearningStartsCallback

    agent = SAC("MlpPolicy", "Pendulum-v1", learning_starts=100, batch_size=16, policy_kwargs=dict(net_arch=[8]), seed=0)
    callback = EvalAfterLearningStartsCallback(make_vec_env("Pendulum-v1", n_envs=1), eval_freq=50, n_eval_episodes=1,
                                               log_path=str(tmp_path))
    agent.learn(250, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as data:
        assert list(data["timesteps"]) == [150, 200, 250]  # 50 and 100 would evaluate the untrained policy
    # the CLI uses it for its default --eval-freq, and keeps rl-zoo3's own callback for a user's --eval-freq
    import rl_zoo3.exp_manager

    seen = []
    monkeypatch.setattr(zoo, "_run_rl_zoo", lambda *args: seen.append(rl_zoo3.exp_manager.EvalCallback))
    zoo.train(["--algo", "mbpo", "--env", "Pendulum-v1", "-n", "1000"])
    zoo.train(["--algo", "mbpo", "--env", "Pendulum-v1", "-n", "1000", "--eval-freq", "100"])
    assert seen == [EvalAfterLearningStartsCallback, EvalCallback]
    assert rl_zoo3.exp_manager.EvalCallback is EvalCallback
