"""
rl-zoo3 integration and the ``sb3-mbrl`` command line.

``sb3-mbrl train|enjoy`` (or ``python -m sb3_mbrl.zoo train|enjoy``) registers sb3-mbrl's algorithms and their
Optuna samplers into rl-zoo3 (rl-zoo3 has no plugin hook: like sbx, we add entries to its ``ALGOS``,
``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER`` dicts), fills in a few defaults, and hands the command line
to rl-zoo3's own ``train()`` / ``enjoy()``: every rl-zoo3 option works unchanged, and runs land where rl-zoo3
puts them (``logs/<algo>/<env>_<id>/``: ``evaluations.npz``, ``<env>.zip``, ``best_model.zip``, ``monitor.csv``,
the config used).

Defaults added when the user does not give them (user options always win: ours are put first and argparse keeps
the last occurrence):

- ``--algo mbpo`` and the algorithm's default env (MBPO: ``Pendulum-v1``, no MuJoCo needed), so a bare
  ``sb3-mbrl train`` trains MBPO on Pendulum in a few minutes on a CPU;
- ``-conf <sb3_mbrl>/zoo_configs/<algo>.yml`` for our algorithms (rl-zoo3's own ``hyperparams/<algo>.yml``
  for its algorithms, e.g. the SAC/DQN baselines);
- ``--num-threads 1``: these networks are small, and on small, shared CPUs one torch thread is faster than
  several, because the threads wait for each other (on a 2-core machine with other jobs running, one Adam step
  of a 2x256 MLP on a batch of 256 took a median 10 ms with 1 thread and 94 ms with 2; another measurement
  there: 3 ms against 46 ms for a smaller MLP). Pass ``--num-threads -1`` for torch's default;
- ``-P`` (rich progress bar); ``--no-progress`` turns it off;
- ``--eval-freq n_timesteps // 20`` (20 evaluations per run) instead of rl-zoo3's fixed 25000, which would
  never evaluate the short runs of model-based RL.

``sb3-mbrl plot curves|model`` draws learning curves and model diagnostics (see :mod:`sb3_mbrl.plots`).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

CONFIG_DIR = Path(__file__).parent / "zoo_configs"
N_EVALUATIONS = 20
# Packages imported on demand when an env id is not registered (and the user did not name them in --gym-packages)
ENV_PACKAGES = ("gymnasium_robotics",)

# Architectures the samplers choose from, by name (the names are what Optuna stores)
NET_ARCHS = {"small": [64, 64], "medium": [256, 256], "big": [400, 300]}
MODEL_ARCHS = {"small": [64, 64], "medium": [200, 200, 200], "big": [200, 200, 200, 200], "wide": [500, 500, 500]}


# ---------------------------------------------------------------------------------------------------- samplers
#
# A search space is a list of (Optuna name, hyperparameters it sets, suggest(trial, values so far) -> value or
# None to skip). The sampler suggests the raw values (what Optuna stores in ``trial.params``) and returns them
# converted to constructor arguments by the algorithm's converter; rl-zoo3 calls the same converter on a stored
# trial's params for ``--trial-id`` (``HYPERPARAMS_CONVERTER``). Hyperparameters fixed on the command line with
# ``--hyperparams`` are not tuned (see :data:`PINNED_HYPERPARAMS`), and the budget-defining settings
# (``learning_starts``, ``epoch_length``, ``n_timesteps``) stay those of the YAML entry.

# Hyperparameters set by the user with --hyperparams for this process: the samplers leave them alone
PINNED_HYPERPARAMS: set[str] = set()

SearchSpace = Sequence[tuple[str, tuple[str, ...], Callable[[Any, dict[str, Any]], Any]]]


def _elites(ensemble_size: int) -> int:
    """MBPO's 5 elites of 7 members, kept in proportion for other ensemble sizes."""
    return max(1, round(ensemble_size * 5 / 7))


def _convert_common(params: dict[str, Any]) -> dict[str, Any]:
    hyperparams = dict(params)
    if "one_minus_gamma" in hyperparams:
        hyperparams["gamma"] = 1.0 - hyperparams.pop("one_minus_gamma")
    if "batch_size_pow" in hyperparams:
        hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    if "net_arch" in hyperparams:
        hyperparams["policy_kwargs"] = dict(net_arch=list(NET_ARCHS[hyperparams.pop("net_arch")]))
    # model settings go to model_kwargs / model_fit_kwargs (a sampled dict replaces the YAML entry's, as rl-zoo3 does
    # with policy_kwargs: the model's other settings are then the algorithm's defaults)
    model_kwargs: dict[str, Any] = {}
    if "model_arch" in hyperparams:
        model_kwargs["hidden_sizes"] = list(MODEL_ARCHS[hyperparams.pop("model_arch")])
    if "ensemble_size" in hyperparams:
        model_kwargs["n_members"] = hyperparams.pop("ensemble_size")
        model_kwargs["n_elites"] = _elites(model_kwargs["n_members"])
    if model_kwargs:
        hyperparams["model_kwargs"] = model_kwargs
    if "model_max_epochs" in hyperparams:
        hyperparams["model_fit_kwargs"] = dict(max_epochs=hyperparams.pop("model_max_epochs"))
    if "rollout_length" in hyperparams:
        # a constant rollout length k: the schedule [epoch_min, epoch_max, k_min, k_max] with k_min = k_max = k
        k = int(hyperparams.pop("rollout_length"))
        hyperparams["rollout_schedule"] = [0, 0, k, k]
    return hyperparams


def _sample(
    space: SearchSpace, trial: Any, converter: Callable[[dict[str, Any]], dict[str, Any]]
) -> dict[str, Any]:
    raw: dict[str, Any] = {}
    for name, targets, suggest in space:
        if PINNED_HYPERPARAMS.intersection(targets):
            continue
        value = suggest(trial, raw)
        if value is not None:
            raw[name] = value
    hyperparams = converter(raw)
    for key in ("gamma", "batch_size"):
        if key in hyperparams:
            trial.set_user_attr(key, hyperparams[key])
    return hyperparams


def _categorical(name: str, choices: list) -> Callable[[Any, dict[str, Any]], Any]:
    return lambda trial, _: trial.suggest_categorical(name, choices)


def _float(name: str, low: float, high: float, log: bool = False) -> Callable[[Any, dict[str, Any]], Any]:
    return lambda trial, _: trial.suggest_float(name, low, high, log=log)


def _int(name: str, low: int, high: int, log: bool = False) -> Callable[[Any, dict[str, Any]], Any]:
    return lambda trial, _: trial.suggest_int(name, low, high, log=log)


# MBPO: SAC's hyperparameters (discount, learning rate, batch size, Polyak coefficient, network size) and the
# model-based ones: SAC updates per env step, real/imagined mix, rollout length, rollouts per step, model refit
# period and model size.
MBPO_SPACE: SearchSpace = (
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-3, 0.05, log=True)),
    ("learning_rate", ("learning_rate",), _float("learning_rate", 1e-4, 3e-3, log=True)),
    ("batch_size_pow", ("batch_size",), _int("batch_size_pow", 7, 9)),
    ("tau", ("tau",), _float("tau", 1e-3, 0.02, log=True)),
    ("net_arch", ("policy_kwargs",), _categorical("net_arch", list(NET_ARCHS))),
    ("gradient_steps", ("gradient_steps",), _categorical("gradient_steps", [1, 5, 10, 20])),
    ("real_ratio", ("real_ratio",), _float("real_ratio", 0.05, 0.5, log=True)),
    ("rollout_length", ("rollout_schedule",), _categorical("rollout_length", [1, 2, 5, 10, 15])),
    ("rollouts_per_step", ("rollouts_per_step",), _categorical("rollouts_per_step", [50, 100, 200, 400])),
    ("model_train_freq", ("model_train_freq",), _categorical("model_train_freq", [100, 250, 500])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["small", "medium", "big"])),
)


def convert_mbpo_params(params: dict[str, Any]) -> dict[str, Any]:
    """Optuna params of :func:`sample_mbpo_params` to MBPO arguments."""
    return _convert_common(params)


def sample_mbpo_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for MBPO (:data:`MBPO_SPACE`)."""
    return _sample(MBPO_SPACE, trial, convert_mbpo_params)


def _subsample_steps(trial: Any, raw: dict[str, Any]) -> int | None:
    if "train_freq" not in raw:
        return None
    return trial.suggest_int("subsample_steps", 1, min(raw["train_freq"], 8))


# DynaDQN: DQN's hyperparameters plus the model's (ensemble, size, refit period, imagination).
DYNA_DQN_SPACE: SearchSpace = (
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-4, 0.03, log=True)),
    ("learning_rate", ("learning_rate",), _float("learning_rate", 1e-4, 3e-3, log=True)),
    ("batch_size_pow", ("batch_size",), _int("batch_size_pow", 5, 8)),
    ("train_freq", ("train_freq",), _int("train_freq", 1, 256, log=True)),
    ("subsample_steps", ("gradient_steps",), _subsample_steps),
    ("exploration_fraction", ("exploration_fraction",), _float("exploration_fraction", 0.05, 0.5)),
    ("exploration_final_eps", ("exploration_final_eps",), _float("exploration_final_eps", 0.0, 0.2)),
    ("target_update_interval", ("target_update_interval",), _int("target_update_interval", 1, 1000, log=True)),
    ("net_arch", ("policy_kwargs",), _categorical("net_arch", list(NET_ARCHS))),
    ("ensemble_size", ("model_kwargs",), _categorical("ensemble_size", [3, 5, 7])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["small", "medium"])),
    ("model_train_freq", ("model_train_freq",), _categorical("model_train_freq", [64, 128, 256, 512])),
    ("rollouts_per_step", ("rollouts_per_step",), _categorical("rollouts_per_step", [5, 10, 20, 50])),
    ("real_ratio", ("real_ratio",), _float("real_ratio", 0.1, 0.9)),
    ("rollout_length", ("rollout_schedule",), _categorical("rollout_length", [1, 2, 3, 5])),
)


def convert_dyna_dqn_params(params: dict[str, Any]) -> dict[str, Any]:
    """Optuna params of :func:`sample_dyna_dqn_params` to DynaDQN arguments."""
    hyperparams = _convert_common(params)
    if "subsample_steps" in hyperparams:
        # as rl-zoo3's DQN sampler: a gradient-step-to-data ratio of 1 / subsample_steps
        hyperparams["gradient_steps"] = max(hyperparams["train_freq"] // hyperparams.pop("subsample_steps"), 1)
    return hyperparams


def sample_dyna_dqn_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for DynaDQN (:data:`DYNA_DQN_SPACE`)."""
    return _sample(DYNA_DQN_SPACE, trial, convert_dyna_dqn_params)


# PETS: planner, planning horizon, particles, propagation, population and iterations (planner_kwargs common to
# CEM, iCEM and MPPI), model size and fit length.
PETS_SPACE: SearchSpace = (
    ("planner", ("planner",), _categorical("planner", ["cem", "icem", "mppi"])),
    ("horizon", ("horizon",), _categorical("horizon", [10, 15, 20, 25, 30])),
    ("n_particles", ("n_particles",), _categorical("n_particles", [10, 20, 30])),
    ("propagation", ("propagation",), _categorical("propagation", ["fixed", "random"])),
    ("population_size", ("planner_kwargs",), _categorical("population_size", [100, 200, 400, 500])),
    ("iterations", ("planner_kwargs",), _int("iterations", 2, 6)),
    ("ensemble_size", ("model_kwargs",), _categorical("ensemble_size", [5, 7])),
    ("model_arch", ("model_kwargs",), _categorical("model_arch", ["medium", "big", "wide"])),
    ("model_max_epochs", ("model_fit_kwargs",), _categorical("model_max_epochs", [5, 10, 25, 50])),
)


def convert_pets_params(params: dict[str, Any]) -> dict[str, Any]:
    """Optuna params of :func:`sample_pets_params` to PETS arguments."""
    hyperparams = _convert_common(params)
    # PETS keeps its model's default elites (5, valid for every sampled size): only MBPO-style samplers derive them
    hyperparams.get("model_kwargs", {}).pop("n_elites", None)
    planner_kwargs = {key: hyperparams.pop(key) for key in ("population_size", "iterations") if key in hyperparams}
    if planner_kwargs:
        hyperparams["planner_kwargs"] = planner_kwargs
    return hyperparams


def sample_pets_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for PETS (:data:`PETS_SPACE`)."""
    return _sample(PETS_SPACE, trial, convert_pets_params)


def _kappa(trial: Any, raw: dict[str, Any]) -> float | None:
    # Dyna-Q+'s bonus applies to uniform planning only
    if raw.get("planning_mode", "uniform") != "uniform":
        return None
    return trial.suggest_categorical("kappa", [0.0, 1e-4, 1e-3, 1e-2])


def _theta(trial: Any, raw: dict[str, Any]) -> float | None:
    if raw.get("planning_mode") != "prioritized":
        return None
    return trial.suggest_float("theta", 1e-6, 1e-2, log=True)


# DynaQ: step size, discount, (fixed) epsilon, planning steps and mode, Dyna-Q+ bonus, sweeping threshold, model.
DYNA_Q_SPACE: SearchSpace = (
    ("learning_rate", ("learning_rate",), _float("learning_rate", 0.01, 1.0, log=True)),
    ("one_minus_gamma", ("gamma",), _float("one_minus_gamma", 1e-3, 0.1, log=True)),
    ("epsilon", ("exploration_initial_eps", "exploration_final_eps"), _float("epsilon", 0.01, 0.3, log=True)),
    ("n_planning_steps", ("n_planning_steps",), _categorical("n_planning_steps", [0, 5, 10, 50, 100])),
    ("planning_mode", ("planning_mode",), _categorical("planning_mode", ["uniform", "prioritized"])),
    ("kappa", ("kappa",), _kappa),
    ("theta", ("theta",), _theta),
    ("model_type", ("model_type",), _categorical("model_type", ["deterministic", "stochastic"])),
)


def convert_dyna_q_params(params: dict[str, Any]) -> dict[str, Any]:
    """Optuna params of :func:`sample_dyna_q_params` to DynaQ arguments."""
    hyperparams = _convert_common(params)
    if "epsilon" in hyperparams:
        # a fixed epsilon, as in Sutton & Barto's Dyna-Q
        epsilon = hyperparams.pop("epsilon")
        hyperparams["exploration_initial_eps"] = hyperparams["exploration_final_eps"] = epsilon
    return hyperparams


def sample_dyna_q_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Optuna sampler for DynaQ (:data:`DYNA_Q_SPACE`)."""
    return _sample(DYNA_Q_SPACE, trial, convert_dyna_q_params)


# ---------------------------------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class ZooAlgorithm:
    """
    One sb3-mbrl algorithm as rl-zoo3 sees it.

    :param name: rl-zoo3 name (``--algo``; also the log folder and ``zoo_configs/<name>.yml``)
    :param import_path: ``"module:Class"``
    :param sampler: Optuna sampler (rl-zoo3's ``HYPERPARAMS_SAMPLER`` signature)
    :param converter: Optuna params to constructor arguments (rl-zoo3's ``HYPERPARAMS_CONVERTER``)
    :param default_env: env trained when no ``--env`` is given
    :param baseline: the rl-zoo3 algorithm it is compared against in learning-curve plots
    """

    name: str
    import_path: str
    sampler: Callable[..., dict[str, Any]]
    converter: Callable[[dict[str, Any]], dict[str, Any]]
    default_env: str
    baseline: str | None = None

    @property
    def config(self) -> Path:
        return CONFIG_DIR / f"{self.name}.yml"

    def load(self) -> type | None:
        """The algorithm class, or None while it is not part of the installed package (not merged yet)."""
        module_name, _, class_name = self.import_path.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            # only the missing module itself means "not there yet"; a broken import inside it is a bug
            if err.name is None or not (module_name == err.name or module_name.startswith(err.name + ".")):
                raise
            return None
        return getattr(module, class_name, None)


# Adding an algorithm to the zoo is one line here (plus its YAML file in zoo_configs/).
ZOO_ALGORITHMS: tuple[ZooAlgorithm, ...] = (
    ZooAlgorithm("mbpo", "sb3_mbrl:MBPO", sample_mbpo_params, convert_mbpo_params, "Pendulum-v1", "sac"),
    ZooAlgorithm("pets", "sb3_mbrl:PETS", sample_pets_params, convert_pets_params, "Pendulum-v1", "sac"),
    ZooAlgorithm("dyna_dqn", "sb3_mbrl:DynaDQN", sample_dyna_dqn_params, convert_dyna_dqn_params, "CartPole-v1", "dqn"),
    ZooAlgorithm("dyna_q", "sb3_mbrl:DynaQ", sample_dyna_q_params, convert_dyna_q_params, "sb3_mbrl/DynaMaze-v0"),
)
ZOO_BY_NAME = {algo.name: algo for algo in ZOO_ALGORITHMS}


def register() -> dict[str, type]:
    """
    Add every available sb3-mbrl algorithm, its sampler and its converter to rl-zoo3's tables (idempotent).
    Algorithms whose class cannot be imported yet are skipped.

    :return: the registered algorithms by rl-zoo3 name
    """
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.utils import ALGOS

    registered = {}
    for algo in ZOO_ALGORITHMS:
        cls = algo.load()
        if cls is None:
            continue
        ALGOS[algo.name] = cls
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo.name] = algo.sampler
        # older rl-zoo3 versions have no converter table (only needed for --trial-id)
        converters = getattr(hyperparams_opt, "HYPERPARAMS_CONVERTER", None)
        if converters is not None:
            converters[algo.name] = algo.converter
        registered[algo.name] = cls
    return registered


def available_algorithms() -> list[str]:
    """Names of the sb3-mbrl algorithms importable in this installation."""
    return [algo.name for algo in ZOO_ALGORITHMS if algo.load() is not None]


# ---------------------------------------------------------------------------------------------------- argv


def _scan(argv: Sequence[str]) -> argparse.Namespace:
    """Read the few rl-zoo3 options our defaults depend on, leaving everything else to rl-zoo3.
    Use full option names: abbreviations are not recognised here."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--algo")
    parser.add_argument("--env")
    parser.add_argument("-conf", "--conf-file")
    parser.add_argument("--num-threads")
    parser.add_argument("-n", "--n-timesteps", type=int)
    parser.add_argument("--eval-freq")
    parser.add_argument("-P", "--progress", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("-optimize", "--optimize", "--optimize-hyperparameters", dest="optimize", action="store_true")
    parser.add_argument("--storage")
    parser.add_argument("-f", "--log-folder", "--folder")
    parser.add_argument("--gym-packages", nargs="+", default=[])
    parser.add_argument("-params", "--hyperparams", nargs="+", default=[])
    parser.add_argument("--env-kwargs", nargs="+")
    parser.add_argument("--eval-env-kwargs", nargs="+")
    known, _ = parser.parse_known_args(list(argv))
    return known


def _yaml_entry(config: Path | str, env_id: str) -> dict[str, Any] | None:
    """The hyperparameters rl-zoo3 will read for ``env_id`` from a YAML file (None if unreadable)."""
    if not str(config).endswith((".yml", ".yaml")) or not Path(config).is_file():
        return None
    with open(config) as file:
        entries = yaml.safe_load(file) or {}
    # rl-zoo3 keys entries by the Gymnasium id and falls back to "default"
    entry = entries.get(env_id, entries.get("default"))
    return entry if isinstance(entry, dict) else None


def _check_yaml_entry(config: Path | str | None, env_id: str | None, algo: str) -> None:
    """One line naming the fix when rl-zoo3 would fail with a KeyError: the YAML file has no entry for the env."""
    if config is None or env_id is None or not str(config).endswith((".yml", ".yaml")) or not Path(config).is_file():
        return
    with open(config) as file:
        entries = yaml.safe_load(file) or {}
    if env_id not in entries and "default" not in entries:
        known = ", ".join(k for k in entries if isinstance(k, str))
        raise SystemExit(
            f"sb3-mbrl: {config} has no entry for {env_id!r} (it has: {known}). Write your own YAML file with an entry "
            f"for it (e.g. a copy of one of these, with your env id as the key; reward_fn/termination_fn can be import "
            f"paths 'my_pkg.tasks:termination_fn') and pass it with: sb3-mbrl train --algo {algo} --env {env_id} "
            "-conf my.yml"
        )


def _check_storage(storage: str) -> None:
    """rl-zoo3 opens ``--storage`` as an Optuna journal file when it ends in ``.log`` and passes anything else to
    Optuna as a database URL; a plain path with another suffix would fail deep inside SQLAlchemy."""
    if "://" not in storage and not storage.endswith(".log"):
        raise SystemExit(
            f"--storage {storage!r}: a journal file (several machines can share it) must end in '.log', e.g. "
            "--storage logs/optuna/mbpo_pendulum.log; a database needs a URL, e.g. sqlite:///optuna.db or "
            "mysql://user@host/db."
        )


def _rl_zoo_config(algo: str) -> Path | None:
    """rl-zoo3's own hyperparameter file of one of its algorithms (``rl_zoo3/hyperparams/<algo>.yml``), if any."""
    spec = importlib.util.find_spec("rl_zoo3")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "hyperparams" / f"{algo}.yml"
    return path if path.is_file() else None


def build_train_argv(argv: Sequence[str]) -> list[str]:
    """
    The command line handed to rl-zoo3's ``train()``: our defaults first, then the user's arguments.

    :param argv: the user's arguments after ``train``
    :return: rl-zoo3 ``train`` arguments
    """
    argv = list(argv)
    opts = _scan(argv)
    if opts.no_progress:
        argv = [a for a in argv if a != "--no-progress"]
    algo_name = opts.algo or "mbpo"
    zoo_algo = ZOO_BY_NAME.get(algo_name)
    env_id = opts.env or (zoo_algo.default_env if zoo_algo is not None else None)

    defaults: list[str] = []
    if opts.algo is None:
        defaults += ["--algo", algo_name]
    if opts.env is None and env_id is not None:
        defaults += ["--env", env_id]
    config: Path | str | None = opts.conf_file
    if config is None and zoo_algo is not None:
        config = zoo_algo.config
        defaults += ["--conf-file", str(config)]
    if opts.num_threads is None:
        defaults += ["--num-threads", "1"]
    if not opts.progress and not opts.no_progress and not opts.optimize:
        defaults += ["--progress"]
    if opts.storage is not None:
        _check_storage(opts.storage)
    entry_config = config if config is not None else _rl_zoo_config(algo_name)  # baselines: rl-zoo3's own file
    entry = _yaml_entry(entry_config, env_id) if entry_config is not None and env_id is not None else None
    if opts.eval_freq is None and not opts.optimize and (entry is not None or opts.n_timesteps):
        entry = entry or {}
        n_timesteps = opts.n_timesteps if opts.n_timesteps is not None and opts.n_timesteps > 0 else None
        if n_timesteps is None and "n_timesteps" in entry:
            n_timesteps = int(float(entry["n_timesteps"]))
        if n_timesteps is not None:
            defaults += ["--eval-freq", str(max(n_timesteps // N_EVALUATIONS, 1))]
    user_env_kwargs = opts.env_kwargs or opts.eval_env_kwargs or any(p.startswith("env_kwargs:") for p in opts.hyperparams)
    if entry is not None and entry.get("env_kwargs") and not user_env_kwargs:
        # rl-zoo3 builds the evaluation env without the YAML's env_kwargs (only command-line ones reach it): an
        # Ant-v5 without contact forces would be evaluated with them, a maze without its time limit could run
        # forever. Pass them explicitly.
        defaults += ["--eval-env-kwargs", *(f"{key}:{value!r}" for key, value in entry["env_kwargs"].items())]
    return defaults + argv


def build_enjoy_argv(argv: Sequence[str]) -> list[str]:
    """
    The command line handed to rl-zoo3's ``enjoy()``: MBPO on Pendulum from ``logs/`` (where ``train`` writes)
    unless told otherwise, one torch thread.

    :param argv: the user's arguments after ``enjoy``
    :return: rl-zoo3 ``enjoy`` arguments
    """
    argv = list(argv)
    opts = _scan(argv)
    algo_name = opts.algo or "mbpo"
    zoo_algo = ZOO_BY_NAME.get(algo_name)
    defaults: list[str] = []
    if opts.algo is None:
        defaults += ["--algo", algo_name]
    if opts.env is None and zoo_algo is not None:
        defaults += ["--env", zoo_algo.default_env]
    if opts.log_folder is None:
        # rl-zoo3's default (rl-trained-agents) downloads from the Hugging Face hub, which has no sb3-mbrl agents
        defaults += ["--folder", "logs"]
    if opts.num_threads is None:
        defaults += ["--num-threads", "1"]
    return defaults + argv


def import_env_packages(argv: Sequence[str]) -> None:
    """Make the requested env id known to Gymnasium: sb3-mbrl's own envs register when ``sb3_mbrl`` is imported;
    an unknown id triggers the import of the optional env packages (gymnasium-robotics) that are installed."""
    import gymnasium as gym

    import sb3_mbrl  # noqa: F401  (registers sb3_mbrl/... envs)

    opts = _scan(argv)
    for module in opts.gym_packages:
        importlib.import_module(module)
    if opts.env is None or opts.env in gym.registry:
        return
    for module in ENV_PACKAGES:
        if module in opts.gym_packages:
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                importlib.import_module(module)
        except ImportError:
            continue
        if opts.env in gym.registry:
            return


# ---------------------------------------------------------------------------------------------------- commands


def _run_rl_zoo(entry: Callable[[], None], prog: str, argv: list[str]) -> None:
    saved = sys.argv
    sys.argv = [prog, *argv]
    try:
        entry()
    finally:
        sys.argv = saved


def _check_available(registered: dict[str, type], argv: Sequence[str]) -> None:
    algo = _scan(argv).algo
    if algo in ZOO_BY_NAME and algo not in registered:
        raise SystemExit(
            f"sb3-mbrl: {algo} is not available in this installation ({ZOO_BY_NAME[algo].import_path} cannot be "
            f"imported); available: {', '.join(registered)}"
        )


def train(argv: Sequence[str]) -> None:
    """``sb3-mbrl train``: rl-zoo3's ``train`` with sb3-mbrl's algorithms and defaults."""
    _check_available(register(), argv)
    full_argv = build_train_argv(argv)
    import_env_packages(full_argv)
    from rl_zoo3.train import train as zoo_train

    opts = _scan(full_argv)
    _check_yaml_entry(opts.conf_file or _rl_zoo_config(opts.algo or "mbpo"), opts.env, opts.algo or "mbpo")
    optimizing = opts.optimize
    PINNED_HYPERPARAMS.clear()
    if optimizing:
        PINNED_HYPERPARAMS.update(item.split(":", 1)[0] for item in opts.hyperparams)
        if PINNED_HYPERPARAMS:
            print(f"sb3-mbrl: not tuned (fixed with --hyperparams): {', '.join(sorted(PINNED_HYPERPARAMS))}")
    if optimizing and importlib.util.find_spec("pandas") is None:
        print(
            "sb3-mbrl: pandas is not installed: the trials are run and stored (--storage) and the best one printed, "
            "but rl-zoo3's report (trials csv/pkl) will be skipped. `pip install pandas` to get it."
        )
    try:
        _run_rl_zoo(zoo_train, "sb3-mbrl train", full_argv)
    except ImportError as err:
        # rl-zoo3 writes its report with study.trials_dataframe() after the study, which needs pandas
        if optimizing and "pandas" in str(err):
            print(f"sb3-mbrl: study finished; report skipped ({err})")
            return
        raise


def load_zoo_agent(
    algo: str, env_id: str, folder: str = "logs", exp_id: int = 0, load_best: bool = False, seed: int = 0,
    render: bool = False,
) -> tuple[Any, Any, str]:
    """
    Load an agent saved by ``sb3-mbrl train`` and a one-env test env built as rl-zoo3's ``enjoy`` builds it (saved
    env wrappers, env kwargs and ``VecNormalize`` statistics).

    :return: ``(agent, env, run folder)``
    """
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import ALGOS, create_test_env, get_model_path, get_saved_hyperparams

    register()
    env_name = EnvironmentName(env_id)
    _, model_path, log_path = get_model_path(exp_id, folder, algo, env_name, load_best)
    hyperparams, stats_path = get_saved_hyperparams(os.path.join(log_path, env_name), test_mode=True)
    env_kwargs = hyperparams.pop("env_kwargs", None) or {}
    env = create_test_env(
        env_name.gym_id, n_envs=1, stats_path=stats_path, seed=seed, should_render=render, hyperparams=hyperparams,
        env_kwargs=env_kwargs,
    )
    custom_objects = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0}
    agent = ALGOS[algo].load(model_path, device="cpu", custom_objects=custom_objects)
    return agent, env, log_path


def _enjoy_locally(argv: Sequence[str]) -> None:
    """The core of rl-zoo3's ``enjoy`` (run a saved agent, print episode returns), for installations where
    ``rl_zoo3.enjoy`` cannot be imported: rl-zoo3 2.9 imports ``requests`` there (for the Hugging Face hub)
    without depending on it."""
    parser = argparse.ArgumentParser(prog="sb3-mbrl enjoy")
    parser.add_argument("--algo", default="mbpo")
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("-f", "--folder", default="logs")
    parser.add_argument("-n", "--n-timesteps", type=int, default=1000)
    parser.add_argument("--num-threads", type=int, default=1)
    parser.add_argument("--exp-id", type=int, default=0)
    parser.add_argument("--no-render", action="store_true")
    parser.add_argument("--load-best", action="store_true")
    parser.add_argument("--stochastic", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gym-packages", nargs="+", default=[])
    args = parser.parse_args(list(argv))
    import numpy as np
    import torch as th

    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    agent, env, _ = load_zoo_agent(
        args.algo, args.env, args.folder, args.exp_id, args.load_best, args.seed, render=not args.no_render
    )
    obs = env.reset()
    returns, episode_return = [], 0.0
    for _ in range(args.n_timesteps):
        action, _ = agent.predict(obs, deterministic=not args.stochastic)
        obs, reward, dones, _ = env.step(action)
        if not args.no_render:
            env.render("human")
        episode_return += float(reward[0])
        if dones[0]:
            print(f"Episode Reward: {episode_return:.2f}")
            returns.append(episode_return)
            episode_return = 0.0
    if returns:
        print(f"{len(returns)} Episodes")
        print(f"Mean reward: {np.mean(returns):.2f} +/- {np.std(returns):.2f}")
    env.close()


def enjoy(argv: Sequence[str]) -> None:
    """``sb3-mbrl enjoy``: rl-zoo3's ``enjoy`` with sb3-mbrl's algorithms and defaults."""
    _check_available(register(), argv)
    full_argv = build_enjoy_argv(argv)
    import_env_packages(full_argv)
    try:
        from rl_zoo3.enjoy import enjoy as zoo_enjoy
    except ModuleNotFoundError as err:
        if err.name != "requests":
            raise
        print("sb3-mbrl: rl_zoo3.enjoy needs `requests` (not installed): using sb3-mbrl's minimal enjoy.")
        _enjoy_locally(full_argv)
        return
    _run_rl_zoo(zoo_enjoy, "sb3-mbrl enjoy", full_argv)


def plot(argv: Sequence[str]) -> None:
    """``sb3-mbrl plot curves|model|diagnose``: see :mod:`sb3_mbrl.plots`."""
    from sb3_mbrl import plots

    plots.main(list(argv))


USAGE = """usage: sb3-mbrl {{train,enjoy,plot}} [options]

  train   rl-zoo3's train.py with sb3-mbrl's algorithms ({algos}); with no options, MBPO on Pendulum-v1
          from the embedded config, logs in logs/mbpo/Pendulum-v1_<id>/. `sb3-mbrl train -h` lists rl-zoo3's options.
  enjoy   rl-zoo3's enjoy.py (defaults: --algo mbpo --env Pendulum-v1 -f logs)
  plot    curves: learning curves against SB3 baselines; model: model prediction errors; diagnose RUN: the training
          diagnostics of one run (DiagnosticsCallback) next to its learning curve (`sb3-mbrl plot -h`)
"""


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``sb3-mbrl`` console script and of ``python -m sb3_mbrl.zoo``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"train": train, "enjoy": enjoy, "plot": plot}
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands:
        print(USAGE.format(algos=", ".join(available_algorithms())))
        if argv and argv[0] not in ("-h", "--help"):
            raise SystemExit(f"sb3-mbrl: unknown command {argv[0]!r}")
        return
    commands[argv[0]](argv[1:])


if __name__ == "__main__":
    main()
