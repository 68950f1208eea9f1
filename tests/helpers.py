"""Small pieces shared by several test files (imported as ``helpers``: pytest puts this folder on ``sys.path``)."""

import torch as th
from stable_baselines3.common.logger import KVWriter


class Collect(KVWriter):
    """An SB3 logger output that keeps every dumped row."""

    def __init__(self):
        self.records: list[dict] = []

    def write(self, key_values, key_excluded, step=0):
        self.records.append(dict(key_values))


def assert_chunked_sampling_matches(model, obs, act, chunk_rows: int) -> None:
    """``model.sample`` in chunks of ``chunk_rows`` rows gives the single-batch result (``fixed`` and ``mean``)."""
    full = {p: model.sample(obs, act, propagation=p, deterministic=True, return_disagreement=True)
            for p in ("fixed", "mean")}
    saved = model.sample_chunk_rows
    model.sample_chunk_rows = chunk_rows
    try:
        for p, ref in full.items():
            chunked = model.sample(obs, act, propagation=p, deterministic=True, return_disagreement=True)
            assert th.allclose(chunked.next_obs, ref.next_obs, atol=1e-5), p
            assert th.allclose(chunked.disagreement, ref.disagreement, atol=1e-5), p
    finally:
        model.sample_chunk_rows = saved
