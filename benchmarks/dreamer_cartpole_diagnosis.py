"""
Why Dreamer's CartPole-v1 curve falls after reaching 500 (issue 18): Dreamer with ``dreamer_states.py``'s CartPole
settings, a checkpoint every ``--every`` env steps, then for each checkpoint on 10 real episodes (seeded 100-109):

- the return with the four combinations of the posterior's mode or a sample and the actor's mode or a sample
  (``predict(deterministic=True)`` is mode / mode): is a fall only the deterministic evaluation's?
- how the terminated episodes end: the cart off the track (``|x| > 2.4``) or the pole down (``|theta| > 0.21``);
- the continuation head's probability at the terminal states themselves (the posterior of the terminal
  observation): does the world model see the terminations?
- the critic's value along the episodes (against ~100, the discounted return of an endless episode at gamma 0.99);
- the reconstruction error of each observation dimension (symlog units) against its spread on these episodes.

Run::

    OMP_NUM_THREADS=1 python benchmarks/dreamer_cartpole_diagnosis.py --train --seed 0 --steps 20000 --dir CKPT
    python benchmarks/dreamer_cartpole_diagnosis.py --evaluate --seed 0 --dir CKPT \\
        --out benchmarks/results/dreamer_cartpole_diagnosis.json
    # an option under test, e.g.: --policy-kwargs '{"normalize_observations": true}' --dreamer-kwargs '{"cont_pos_weight": 10}'
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dreamer_states import TASKS, machine  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from sb3_mbrl import Dreamer  # noqa: E402
from sb3_mbrl.common.latent import RSSMState  # noqa: E402

MODES = {"post_mode/actor_mode": (True, True), "post_sample/actor_mode": (False, True),
         "post_mode/actor_sample": (True, False), "post_sample/actor_sample": (False, False)}  # fmt: skip


def episode(model: Dreamer, env: gym.Env, seed: int, post_mode: bool, actor_mode: bool, gen: th.Generator) -> dict:
    policy = model.policy
    obs, _ = env.reset(seed=seed)
    state = RSSMState(th.zeros(1, policy.deter_dim), th.zeros(1, policy.rssm.stoch_dim))
    prev = th.zeros(1, policy.action_dim)
    total, values, targets, recons = 0.0, [], [], []
    terminated = truncated = False
    while True:
        with th.no_grad():
            obs_t = th.as_tensor(obs[None], dtype=th.float32)
            state, _, _ = policy.rssm.obs_step(state, prev, policy.embed(obs_t), post_mode)
            features = policy.rssm.features(state)
            cont = float(th.sigmoid(policy.cont_head(features))[0, 0])
            targets.append(policy.observation_target(obs_t)[0].numpy())
            recons.append(policy.decode(features)[0].numpy())
            if terminated or truncated:
                break
            values.append(float(policy.two_hot.mean(policy.critic(features))[0]))
            probs = policy.actor_dist(features).probs[0]
            action = int(probs.argmax()) if actor_mode else int(th.multinomial(probs, 1, generator=gen))
        prev = th.nn.functional.one_hot(th.tensor([action]), policy.action_dim).float()
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
    cause = None
    if terminated:
        cause = "cart" if abs(obs[0]) > 2.4 else "pole"
    return dict(return_=total, terminated=terminated, cause=cause, cont_at_terminal=cont if terminated else None,
                value_mean=float(np.mean(values)), targets=np.array(targets), recons=np.array(recons))  # fmt: skip


def evaluate(directory: Path, seed: int) -> list[dict[str, Any]]:
    env = gym.make("CartPole-v1")
    files = sorted(directory.glob(f"cp_s{seed}_*_steps.zip"), key=lambda f: int(re.findall(r"_(\d+)_steps", f.name)[0]))
    out = []
    for path in files:
        model = Dreamer.load(path, device="cpu")
        gen = th.Generator().manual_seed(0)
        row: dict[str, Any] = dict(step=int(re.findall(r"_(\d+)_steps", path.name)[0]))
        for name, (post_mode, actor_mode) in MODES.items():
            episodes = [episode(model, env, 100 + i, post_mode, actor_mode, gen) for i in range(10)]
            row[name] = float(np.mean([e["return_"] for e in episodes]))
            if name == "post_mode/actor_mode":
                terminal = [e for e in episodes if e["terminated"]]
                targets = np.concatenate([e["targets"] for e in episodes])
                recons = np.concatenate([e["recons"] for e in episodes])
                row.update(
                    terminated=len(terminal),
                    cart_off_track=sum(e["cause"] == "cart" for e in terminal),
                    pole_down=sum(e["cause"] == "pole" for e in terminal),
                    cont_at_terminal=float(np.mean([e["cont_at_terminal"] for e in terminal])) if terminal else None,
                    critic_value=float(np.mean([e["value_mean"] for e in episodes])),
                    recon_rmse=np.sqrt(((targets - recons) ** 2).mean(0)).round(4).tolist(),
                    target_std=targets.std(0).round(4).tolist(),
                )
        print(json.dumps(row), flush=True)
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train", action="store_true")
    parser.add_argument("--evaluate", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--every", type=int, default=2000)
    parser.add_argument("--dir", type=Path, required=True, help="the checkpoints' folder")
    parser.add_argument("--dreamer-kwargs", type=json.loads, default={}, help="JSON: Dreamer arguments to add")
    parser.add_argument("--policy-kwargs", type=json.loads, default={}, help="JSON: DreamerPolicy arguments")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    if args.train:
        th.manual_seed(args.seed)
        settings = {**TASKS["CartPole-v1"]["dreamer"], **args.dreamer_kwargs}
        model = Dreamer("MlpPolicy", "CartPole-v1", seed=args.seed, policy_kwargs=args.policy_kwargs, **settings)
        model.learn(args.steps, callback=CheckpointCallback(args.every, str(args.dir), name_prefix=f"cp_s{args.seed}"))
    if args.evaluate:
        rows = evaluate(args.dir, args.seed)
        if args.out is not None:
            command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python " + " ".join(sys.argv)
            report = json.loads(args.out.read_text()) if args.out.is_file() else dict(runs=[])
            report["runs"].append(
                dict(
                    seed=args.seed,
                    settings={**TASKS["CartPole-v1"]["dreamer"], **args.dreamer_kwargs},
                    policy_kwargs=args.policy_kwargs,
                    command=command,
                    date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    machine=machine(),
                    checkpoints=rows,
                )
            )
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
