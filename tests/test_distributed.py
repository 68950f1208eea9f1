"""Sweeps and seeds beyond one process: `sb3-mbrl train --optimize` workers sharing a real PostgreSQL study, a worker
killed mid-trial, and `--seeds` as parallel processes."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
import yaml
from optuna.trial import TrialState

from sb3_mbrl import zoo

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from postgres_server import PostgresServer  # noqa: E402

# DynaQ on the Dyna maze: a trial of a few hundred steps takes about a second, most of it the process start
TRIAL = ["--algo", "dyna_q", "--env", "sb3_mbrl/DynaMaze-v0", "--n-evaluations", "1", "--eval-episodes", "1",
         "--sampler", "random", "--pruner", "none", "--no-optim-plots"]


@pytest.fixture(scope="module")
def postgres():
    pytest.importorskip("psycopg", reason="the PostgreSQL driver: pip install 'psycopg[binary]' (the tests extra has it)")
    try:
        server = PostgresServer().__enter__()
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"no PostgreSQL server could be started here ({err}); .ci/run installs Debian's postgresql")
    yield server
    server.__exit__(None, None, None)


def cli(*args: str, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "sb3_mbrl.zoo", *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def finish(proc: subprocess.Popen, timeout: float = 300) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(map(str, proc.args))} failed:\n{out[-4000:]}"
    return out


def test_two_workers_share_one_postgresql_study(postgres, tmp_path):
    url = postgres.create_database("two_workers")
    args = ["train", *TRIAL, "--optimize", "--n-trials", "3", "-n", "300", "--storage", url,
            "--study-name", "maze", "-f", str(tmp_path / "logs")]
    workers = [cli(*args, cwd=tmp_path) for _ in range(2)]
    for worker in workers:
        finish(worker)
    study = optuna.load_study(study_name="maze", storage=url)
    trials = study.get_trials()
    # all six trials are there, once each, and all finished
    assert sorted(t.number for t in trials) == list(range(6))
    assert all(t.state == TrialState.COMPLETE for t in trials), [t.state for t in trials]
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 6  # random sampler: no trial stored twice
    # both workers wrote trials: their datetime_start interleave or at least both processes contributed 3 each
    assert len({t.datetime_start for t in trials}) == 6

    # --trial-id trains with the stored trial's hyperparameters
    trial = trials[4]
    finish(cli("train", *TRIAL[:4], "-n", "200", "--storage", url, "--study-name", "maze", "--trial-id",
               str(trial.number), "-f", str(tmp_path / "replay"), "--no-progress", cwd=tmp_path))
    (config_path,) = (tmp_path / "replay" / "dyna_q").glob("*/sb3_mbrl-DynaMaze-v0/config.yml")
    config = dict(yaml.load(config_path.read_text(), Loader=yaml.UnsafeLoader))
    assert config["learning_rate"] == pytest.approx(trial.params["learning_rate"])
    assert config["n_planning_steps"] == trial.params["n_planning_steps"]


def test_a_killed_worker_leaves_the_study_usable(postgres, tmp_path):
    url = postgres.create_database("killed_worker")
    common = ["train", *TRIAL, "--optimize", "--storage", url, "--study-name", "maze", "--storage-heartbeat", "1",
              "-f", str(tmp_path / "logs")]
    # a long trial, killed once it is running and has sent a heartbeat
    victim = cli(*common, "--n-trials", "1", "-n", "200000", cwd=tmp_path)
    deadline = time.monotonic() + 120
    running = []
    while not running and time.monotonic() < deadline and victim.poll() is None:
        time.sleep(0.5)
        try:
            running = optuna.load_study(study_name="maze", storage=url).get_trials(states=[TrialState.RUNNING])
        except KeyError:  # the study is not created yet
            pass
    assert running, "the worker never started its trial:\n" + (victim.communicate()[0] if victim.poll() is not None else "")
    time.sleep(2.5)
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    killed = running[0]
    time.sleep(2.5)  # longer than the grace period (2 heartbeats)

    # the next worker marks the silent trial failed, runs its retry (same hyperparameters), then its own trial
    finish(cli(*common, "--n-trials", "2", "-n", "300", cwd=tmp_path))
    trials = {t.number: t for t in optuna.load_study(study_name="maze", storage=url).get_trials()}
    assert trials[killed.number].state == TrialState.FAIL
    retries = [t for t in trials.values() if t.system_attrs.get("failed_trial") == killed.number]
    assert len(retries) == 1 and retries[0].state == TrialState.COMPLETE
    # the same hyperparameters (the stored ones: `killed` was read while the trial was still drawing them)
    assert trials[killed.number].params and retries[0].params == trials[killed.number].params
    assert sorted(trials) == list(range(3)) and not [t for t in trials.values() if t.state == TrialState.RUNNING]


def test_seeds_run_as_parallel_processes(tmp_path):
    out = finish(cli("train", *TRIAL[:4], "-n", "300", "--eval-freq", "100", "--seeds", "0", "1", "2",
                     "--n-jobs", "2", "-f", str(tmp_path / "logs"), cwd=tmp_path))
    assert out.count("finished") == 3, out[-3000:]
    runs = sorted((tmp_path / "logs" / "dyna_q").glob("sb3_mbrl-DynaMaze-v0_*"))
    assert [r.name for r in runs] == [f"sb3_mbrl-DynaMaze-v0_{i}" for i in (1, 2, 3)]
    seeds = sorted(yaml.load((r / "sb3_mbrl-DynaMaze-v0" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)["seed"]
                   for r in runs)
    assert seeds == [0, 1, 2]
    for run in runs:
        with np.load(run / "evaluations.npz") as data:
            assert list(data["timesteps"]) == [100, 200, 300]
    # the curves: one line over the three runs (mean and standard error band)
    pytest.importorskip("matplotlib")
    finish(cli("plot", "curves", "--env", "sb3_mbrl/DynaMaze-v0", "-f", str(tmp_path / "logs"), "-o",
               str(tmp_path / "curves.png"), cwd=tmp_path))
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_seeds_option_checks():
    with pytest.raises(SystemExit, match="either --seed or --seeds"):
        zoo.train(["--algo", "dyna_q", "--seed", "1", "--seeds", "0", "1"])
    with pytest.raises(SystemExit, match="duplicates"):
        zoo.train(["--algo", "dyna_q", "--seeds", "0", "0"])
    with pytest.raises(SystemExit, match="once per worker"):
        zoo.train(["--algo", "dyna_q", "--optimize", "--seeds", "0", "1"])
    with pytest.raises(SystemExit, match="--storage-heartbeat must be >= 1"):
        zoo.train(["--algo", "dyna_q", "--storage-heartbeat", "0"])
