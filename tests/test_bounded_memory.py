"""Long-run resource checks (slow): resident memory stays flat once the real and imagined buffers are full."""

import gc
import os

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_mbrl import MBPO, DynaDQN


def rss_mib() -> float:
    """Resident set size of this process (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class RSSRecorder(BaseCallback):
    """RSS every ``every`` steps; after each rollout (so after the model callbacks), the largest imagined-pool size
    and capacity seen."""

    def __init__(self, every: int):
        super().__init__()
        self.every = every
        self.samples: list[tuple[int, float]] = []
        self.max_imagined_size = 0
        self.capacities: set[int] = set()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            gc.collect()
            self.samples.append((self.num_timesteps, rss_mib()))
        return True

    def _on_rollout_end(self) -> None:
        buffer = self.model.replay_buffer
        self.max_imagined_size = max(self.max_imagined_size, buffer.imagined_size)
        if self.model.model_based_state.n_fits > 0:  # before, the pool holds nothing at its initial capacity
            self.capacities.add(buffer.imagined.capacity)


CASES = {
    "MBPO": (MBPO, "Pendulum-v1", dict(
        buffer_size=1000, learning_starts=200, gradient_steps=1, batch_size=64, policy_kwargs=dict(net_arch=[32]),
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32,)), model_fit_kwargs=dict(max_epochs=3),
        model_train_freq=200, rollouts_per_step=10, epoch_length=200, rollout_schedule=(1, 1, 2, 2),
    )),
    "DynaDQN": (DynaDQN, "CartPole-v1", dict(
        buffer_size=1000, learning_starts=200, policy_kwargs=dict(net_arch=[32]),
        model_kwargs=dict(n_members=3, n_elites=2, hidden_sizes=(32,)), model_fit_kwargs=dict(max_epochs=3),
        model_train_freq=200, rollouts_per_step=10, epoch_length=200,
    )),
}


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="reads RSS from Linux /proc")
@pytest.mark.parametrize("name", sorted(CASES))
def test_memory_flat_once_buffers_full(name):
    algo, env_id, kwargs = CASES[name]
    model = algo("MlpPolicy", env_id, seed=0, **kwargs)
    recorder = RSSRecorder(every=500)
    model.learn(12_000, callback=recorder)
    buffer = model.replay_buffer
    assert buffer.full and buffer.real_size() == 1000
    # the model buffer: MBPO's pool size rollouts_per_step * epoch_length * k * model_retain_epochs (k = 2 for MBPO,
    # 1 for DynaDQN's default schedule), never exceeded at any rollout end, and filled
    k = int(model.rollout_schedule[3])
    configured = kwargs["rollouts_per_step"] * kwargs["epoch_length"] * k * model.model_retain_epochs
    assert recorder.capacities == {configured}
    assert recorder.max_imagined_size <= configured
    if name == "MBPO":  # Pendulum never terminates: every imagined rollout has k steps, and the pool fills up
        assert buffer.imagined_size == configured
    # after warm-up (buffers full, allocator settled) RSS must not trend upwards
    steady = np.array([rss for step, rss in recorder.samples if step >= 4000])
    growth = steady[-1] - steady[0]
    print(f"{name}: RSS {steady[0]:.1f} -> {steady[-1]:.1f} MiB between 4k and 12k steps ({growth:+.1f} MiB); "
          f"imagined pool max {recorder.max_imagined_size} of {configured}; samples {recorder.samples}")
    assert growth < 20.0, recorder.samples
