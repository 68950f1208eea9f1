"""The rollout/time log rows every model-based algorithm writes (``common.utils.dump_rollout_logs``)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from stable_baselines3.common.logger import configure
from test_dreamer import TINY as DREAMER_TINY
from test_muzero import TINY as MUZERO_TINY

from sb3_mbrl import Dreamer, MuZero
from sb3_mbrl.common.utils import dump_rollout_logs


def _rows(folder: Path) -> list[dict[str, str]]:
    with open(folder / "progress.csv") as f:
        return list(csv.DictReader(f))


def test_dump_rollout_logs_records_episode_means_and_extra_rows(tmp_path):
    model = MuZero("MuZeroPolicy", "CartPole-v1", seed=0, **MUZERO_TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model._setup_learn(10)
    model.ep_info_buffer.extend([{"r": 10.0, "l": 10, "t": 0.1}, {"r": 20.0, "l": 30, "t": 0.2}])
    model.num_timesteps = 40
    dump_rollout_logs(model, {"custom/value": 3.5})
    (row,) = _rows(tmp_path)
    assert float(row["rollout/ep_rew_mean"]) == 15.0 and float(row["rollout/ep_len_mean"]) == 20.0
    assert float(row["custom/value"]) == 3.5 and int(row["time/total_timesteps"]) == 40
    assert int(row["time/fps"]) >= 0 and "time/episodes" in row


@pytest.mark.parametrize("algo", ["muzero", "dreamer"])
def test_learn_logs_episode_rows(tmp_path, algo):
    if algo == "muzero":
        model = MuZero("MuZeroPolicy", "CartPole-v1", seed=0, **MUZERO_TINY)
    else:
        model = Dreamer("DreamerPolicy", "CartPole-v1", seed=0, **DREAMER_TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(120, log_interval=1)
    rows = _rows(tmp_path)
    assert rows, "no log rows were dumped"
    last = rows[-1]
    assert float(last["rollout/ep_len_mean"]) > 0 and int(last["time/total_timesteps"]) > 0
    if algo == "muzero":
        assert last["rollout/temperature"] != ""
