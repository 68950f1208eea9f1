"""
Does bf16 planning hurt PETS's returns? The same trained agents, evaluated with float32 and with bfloat16 planning.

Issue 4 keeps reduced-precision planning off by default unless it is shown not to hurt returns. This script loads
agents saved by ``benchmarks/pets_returns.py`` (run it with ``PETS_SAVE_DIR=<dir>``), and for each one runs the same
deterministic evaluation episodes (same env seeds, same planner seed) once with ``planning_dtype=None`` and once
with ``"bfloat16"``, recording the returns and the CPU time per planned action. Results:
``benchmarks/results/pets_bf16_returns.json``.

Usage::

    PETS_SAVE_DIR=/tmp/pets OMP_NUM_THREADS=1 python benchmarks/pets_returns.py --task swingup --seeds 0
    OMP_NUM_THREADS=1 python benchmarks/pets_bf16_returns.py /tmp/pets/swingup_seed0.zip --episodes 10
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"


def evaluate(agent, env_id: str, dtype: str | None, episodes: int, seed: int) -> dict:
    import gymnasium as gym

    from sb3_mbrl.pets.policies import planning_autocast_dtype

    agent.policy.planning_dtype = dtype
    agent.policy.autocast_dtype = planning_autocast_dtype(dtype)
    env = gym.make(env_id)
    returns, steps, cpu = [], 0, 0.0
    for ep in range(episodes):
        agent.policy.reset_planner(seed)  # same planner random numbers for both precisions
        obs, _ = env.reset(seed=10_000 + seed + ep)
        done, total, state = False, 0.0, None
        while not done:
            t = time.process_time()
            action, state = agent.predict(obs, state=state, deterministic=True)  # the state is the warm start
            cpu += time.process_time() - t
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
        print(f"{env_id} {dtype or 'float32'} episode {ep}: {total:.1f}", flush=True)
    return {"returns": returns, "mean": float(np.mean(returns)), "std": float(np.std(returns)),
            "cpu_ms_per_action": 1000 * cpu / steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agents", nargs="+", help="PETS .zip files saved by pets_returns.py")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    import gymnasium as gym
    import torch as th

    import sb3_mbrl.common.envs  # noqa: F401 (registers the cart-pole envs)
    from sb3_mbrl import PETS

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from pets_returns import TASKS

    th.set_num_threads(1)
    out = RESULTS / "pets_bf16_returns.json"
    record = json.loads(out.read_text()) if out.exists() else {"agents": {}}
    for path in args.agents:
        name = Path(path).stem
        task, seed = name.rsplit("_seed", 1)
        env_id = TASKS[task]["env_id"]
        agent = PETS.load(path, env=gym.make(env_id), device="cpu")
        record["agents"][name] = {
            "env": env_id,
            "float32": evaluate(agent, env_id, None, args.episodes, int(seed)),
            "bfloat16": evaluate(agent, env_id, "bfloat16", args.episodes, int(seed)),
        }
        r = record["agents"][name]
        print(f"{name}: float32 {r['float32']['mean']:.1f} ({r['float32']['cpu_ms_per_action']:.1f} ms/action), "
              f"bfloat16 {r['bfloat16']['mean']:.1f} ({r['bfloat16']['cpu_ms_per_action']:.1f} ms/action)", flush=True)
    record.update(
        command="OMP_NUM_THREADS=1 python benchmarks/pets_bf16_returns.py " + " ".join(sys.argv[1:]),
        date=datetime.datetime.now().isoformat(timespec="seconds"),
        machine={"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch": th.__version__, "threads": 1},
    )
    out.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
