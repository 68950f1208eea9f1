"""
The ``sb3-mbrl`` command line: rl-zoo3's ``train`` / ``enjoy`` with sb3-mbrl's algorithms, and plots.

``sb3-mbrl train|enjoy`` (or ``python -m sb3_mbrl.zoo train|enjoy``) registers sb3-mbrl's algorithms and their
Optuna samplers into rl-zoo3 (:func:`sb3_mbrl.zoo_registry.register`; the samplers are in
:mod:`sb3_mbrl.hyperparams_opt`), fills in a few defaults, and hands the command line to rl-zoo3's own
``train()`` / ``enjoy()``: every rl-zoo3 option works unchanged, and runs land where rl-zoo3 puts them
(``logs/<algo>/<env>_<id>/``: ``evaluations.npz``, ``<env>.zip``, ``best_model.zip``, ``monitor.csv``, the
config used).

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

sb3-mbrl's own ``train`` options (taken out before rl-zoo3 reads the command line):

- ``--seeds 0 1 2 3`` (with ``--n-jobs N``): one training process per seed, ``N`` at a time (:func:`train_seeds`);
- ``--storage-heartbeat SECONDS``: with ``--optimize --storage <database URL>``, the heartbeat of each worker's
  trials (default 60), so that the trial of a killed worker is failed and retried (:func:`database_storage`).

``sb3-mbrl plot curves|model`` draws learning curves and model diagnostics (see :mod:`sb3_mbrl.plots`).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from unittest import mock

import yaml

from sb3_mbrl.hyperparams_opt import PINNED_HYPERPARAMS, TREE_SEARCH
from sb3_mbrl.zoo_registry import ZOO_BY_NAME, available_algorithms, register

N_EVALUATIONS = 20
#: Seconds between a worker's heartbeats in a database study (``--storage-heartbeat``); a trial whose worker has
#: been silent for two of them is marked failed and retried once by the next worker that starts a trial.
DB_HEARTBEAT_S = 60
# Packages imported on demand when an env id is not registered (and the user did not name them in --gym-packages)
ENV_PACKAGES = ("gymnasium_robotics",)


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


def _take_our_options(argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
    """Split off the options that are sb3-mbrl's own (rl-zoo3 would refuse them): ``--seeds`` and
    ``--storage-heartbeat``."""
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--seeds", nargs="+", type=int)
    parser.add_argument("--storage-heartbeat", type=int, default=DB_HEARTBEAT_S)
    ours, rest = parser.parse_known_args(list(argv))
    if ours.storage_heartbeat < 1:
        raise SystemExit(f"--storage-heartbeat must be >= 1 second, got {ours.storage_heartbeat}")
    return ours, rest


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


def database_storage(url: str, heartbeat: int = DB_HEARTBEAT_S, attempts: int = 5) -> Any:
    """
    Optuna's ``RDBStorage`` for a ``--storage`` database URL (``postgresql://``, ``mysql://``, ``sqlite://``), with
    heartbeats: a trial whose worker died (killed, out of memory, machine lost) stops beating and, once it has been
    silent for ``2 * heartbeat`` seconds, the next worker that starts a trial marks it failed and enqueues one retry
    with the same hyperparameters (Optuna's ``RetryFailedTrialCallback``, ``max_retry=1``). Without heartbeats such
    a trial would stay ``RUNNING`` forever. Several workers that start at once may race to create the schema: the
    storage is retried a few times.

    :param url: SQLAlchemy database URL
    :param heartbeat: seconds between heartbeats
    :param attempts: tries to open the storage
    :return: the storage
    """
    import inspect
    import random
    import time

    import sqlalchemy.exc
    from optuna.storages import RDBStorage, RetryFailedTrialCallback

    # Optuna 4.x renamed failed_trial_callback to heartbeat_stale_trial_callback
    name = ("heartbeat_stale_trial_callback" if "heartbeat_stale_trial_callback"
            in inspect.signature(RDBStorage.__init__).parameters else "failed_trial_callback")
    kwargs: dict[str, Any] = {"heartbeat_interval": heartbeat, "grace_period": 2 * heartbeat,
                              name: RetryFailedTrialCallback(max_retry=1)}
    for attempt in range(attempts):
        try:
            return RDBStorage(url, **kwargs)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.5 + random.random())  # another worker is creating the tables
    raise AssertionError("unreachable")


def _create_study_with(storage_factory: Callable[[str], Any]) -> Callable[..., Any]:
    """``optuna.create_study`` that opens a database URL with ``storage_factory`` (rl-zoo3 passes the string)."""
    import optuna

    create_study = optuna.create_study

    def create(*args: Any, storage: Any = None, **kwargs: Any) -> Any:
        if isinstance(storage, str) and "://" in storage:
            storage = storage_factory(storage)
        return create_study(*args, storage=storage, **kwargs)

    return create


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
    ours, argv = _take_our_options(argv)
    _check_available(register(), argv)
    if ours.seeds is not None:
        train_seeds(argv, ours.seeds)
        return
    full_argv = build_train_argv(argv)
    import_env_packages(full_argv)
    from rl_zoo3.train import train as zoo_train

    opts = _scan(full_argv)
    _check_yaml_entry(opts.conf_file or _rl_zoo_config(opts.algo or "mbpo"), opts.env, opts.algo or "mbpo")
    optimizing = opts.optimize
    PINNED_HYPERPARAMS.clear()
    TREE_SEARCH.clear()
    if optimizing:
        PINNED_HYPERPARAMS.update(item.split(":", 1)[0] for item in opts.hyperparams)
        algo = opts.algo or "mbpo"
        entry_config = opts.conf_file or _rl_zoo_config(algo)
        entry = _yaml_entry(entry_config, opts.env) if entry_config is not None and opts.env else None
        planner = next((item.split(":", 1)[1].strip("'\"") for item in opts.hyperparams
                        if item.startswith("planner:")), (entry or {}).get("planner"))
        if planner == "mcts":
            TREE_SEARCH.add(algo)
        if PINNED_HYPERPARAMS:
            print(f"sb3-mbrl: not tuned (fixed with --hyperparams): {', '.join(sorted(PINNED_HYPERPARAMS))}")
    if optimizing and importlib.util.find_spec("pandas") is None:
        print(
            "sb3-mbrl: pandas is not installed: the trials are run and stored (--storage) and the best one printed, "
            "but rl-zoo3's report (trials csv/pkl) will be skipped. `pip install pandas` to get it."
        )
    patches: list[Any] = []
    if optimizing and opts.storage is not None and "://" in opts.storage:
        import optuna

        def factory(url: str) -> Any:
            return database_storage(url, ours.storage_heartbeat)

        patches.append(mock.patch.object(optuna, "create_study", _create_study_with(factory)))
    try:
        for patch in patches:
            patch.start()
        if _scan(argv).eval_freq is None:
            # our default evaluation frequency: no evaluations of the random warm-up (rl-zoo3 builds its
            # EvalCallback by this module-level name; a user's --eval-freq keeps rl-zoo3's own callback)
            import rl_zoo3.exp_manager

            from sb3_mbrl.common.callbacks import EvalAfterLearningStartsCallback

            with mock.patch.object(rl_zoo3.exp_manager, "EvalCallback", EvalAfterLearningStartsCallback):
                _run_rl_zoo(zoo_train, "sb3-mbrl train", full_argv)
        else:
            _run_rl_zoo(zoo_train, "sb3-mbrl train", full_argv)
    except ImportError as err:
        # rl-zoo3 writes its report with study.trials_dataframe() after the study, which needs pandas
        if optimizing and "pandas" in str(err):
            print(f"sb3-mbrl: study finished; report skipped ({err})")
            return
        raise
    finally:
        for patch in patches:
            patch.stop()


def _option_value(argv: Sequence[str], *names: str) -> str | None:
    value = None
    for i, arg in enumerate(argv):
        if arg in names and i + 1 < len(argv):
            value = argv[i + 1]
        elif any(arg.startswith(name + "=") for name in names):
            value = arg.split("=", 1)[1]
    return value


def _without_option(argv: Sequence[str], name: str) -> list[str]:
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg == name:
            skip = True
            continue
        if not arg.startswith(name + "="):
            out.append(arg)
    return out


def train_seeds(argv: Sequence[str], seeds: Sequence[int], poll_s: float = 0.2, start_timeout_s: float = 300.0) -> None:
    """
    ``sb3-mbrl train ... --seeds 0 1 2 3 --n-jobs 2``: one ``sb3-mbrl train ... --seed k`` process per seed, at
    most ``--n-jobs`` at a time (default 1), each with one torch thread (``OMP_NUM_THREADS=1``, ``--num-threads
    1`` unless given). Runs land in ``logs/<algo>/<env>_<id>/`` as usual, one id per seed; a process is started only
    once the previous one has created its run folder, so that two runs never pick the same id. ``sb3-mbrl plot
    curves`` then draws their mean and spread.

    :param argv: the ``train`` arguments, without ``--seeds``
    :param seeds: the seeds
    :param poll_s: seconds between checks of the running processes
    :param start_timeout_s: how long to wait for a process's run folder before starting the next one anyway
    """
    import os
    import subprocess
    import time

    from sb3_mbrl.plots import env_folder_name

    opts = _scan(argv)
    if opts.optimize:
        raise SystemExit("sb3-mbrl: --seeds trains one run per seed; to tune with several workers, start the same "
                         "`train --optimize --storage URL --study-name NAME` command once per worker instead")
    if _option_value(argv, "--seed") is not None:
        raise SystemExit("sb3-mbrl: give either --seed or --seeds, not both")
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"sb3-mbrl: --seeds has duplicates: {list(seeds)}")
    n_jobs = int(_option_value(argv, "--n-jobs") or 1)
    if n_jobs < 1:
        raise SystemExit(f"sb3-mbrl: --n-jobs must be >= 1, got {n_jobs}")
    child_argv = _without_option(argv, "--n-jobs")
    if not opts.progress:
        child_argv.append("--no-progress")  # interleaved progress bars are unreadable
    full = _scan(build_train_argv(child_argv))
    algo = full.algo or "mbpo"
    env_id = full.env or ""
    runs = Path(full.log_folder or "logs") / algo
    prefix = env_folder_name(env_id) + "_"

    def run_folders() -> set[str]:
        if not runs.is_dir():
            return set()
        return {p.name for p in runs.iterdir() if p.is_dir() and p.name.startswith(prefix)}

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    running: dict[int, subprocess.Popen] = {}
    failed: list[int] = []

    def reap() -> None:
        for seed, proc in list(running.items()):
            code = proc.poll()
            if code is not None:
                del running[seed]
                print(f"sb3-mbrl: seed {seed} {'finished' if code == 0 else f'failed (exit code {code})'}", flush=True)
                if code != 0:
                    failed.append(seed)

    for seed in seeds:
        while len(running) >= n_jobs:
            reap()
            time.sleep(poll_s)
        before = run_folders()
        cmd = [sys.executable, "-m", "sb3_mbrl.zoo", "train", *child_argv, "--seed", str(seed)]
        print(f"sb3-mbrl: seed {seed}: {' '.join(cmd[2:])}", flush=True)
        proc = subprocess.Popen(cmd, env=env)
        running[seed] = proc
        deadline = time.monotonic() + start_timeout_s
        while proc.poll() is None and not (run_folders() - before) and time.monotonic() < deadline:
            time.sleep(poll_s)
    while running:
        reap()
        time.sleep(poll_s)
    if failed:
        raise SystemExit(f"sb3-mbrl: seeds {sorted(failed)} failed (their output is above)")


def enjoy(argv: Sequence[str]) -> None:
    """``sb3-mbrl enjoy``: rl-zoo3's ``enjoy`` with sb3-mbrl's algorithms and defaults."""
    _check_available(register(), argv)
    full_argv = build_enjoy_argv(argv)
    import_env_packages(full_argv)
    try:
        from rl_zoo3.enjoy import enjoy as zoo_enjoy
    except ModuleNotFoundError as err:
        # rl-zoo3 imports requests there (for the Hugging Face hub) without depending on it; the zoo extra has it
        if (err.name or "").partition(".")[0] != "requests":
            raise
        raise SystemExit(
            "sb3-mbrl enjoy: rl-zoo3's enjoy needs `requests`, which is not installed: `pip install requests` "
            "(or install sb3-mbrl with its zoo extra: `pip install 'sb3-mbrl[zoo]'`)"
        ) from err
    _run_rl_zoo(zoo_enjoy, "sb3-mbrl enjoy", full_argv)


def plot(argv: Sequence[str]) -> None:
    """``sb3-mbrl plot curves|model|diagnose``: see :mod:`sb3_mbrl.plots`."""
    from sb3_mbrl import plots

    plots.main(list(argv))


USAGE = """usage: sb3-mbrl {{train,enjoy,plot}} [options]

  train   rl-zoo3's train.py with sb3-mbrl's algorithms ({algos}); with no options, MBPO on Pendulum-v1
          from the embedded config, logs in logs/mbpo/Pendulum-v1_<id>/. `sb3-mbrl train -h` lists rl-zoo3's options;
          ours: --seeds 0 1 2 [--n-jobs 2] (one process per seed), --storage-heartbeat SECONDS (database studies)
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
