"""
CPU cost of a model-based env step (issue 16), every variant side by side in one process, interleaved.

One torch thread; CPU seconds (``time.process_time``) of this process. The variants of each section are built first,
then timed in alternating chunks, so that the load of the (shared) machine affects them alike; ratios are what to
compare. Sections:

- ``sac``: one SAC update (SB3's ``SAC.train()``, batch 256, fused Adam) on Pendulum-v1 at 256x256 (MBPO's class
  defaults) and 64x64 (the ``sb3-mbrl train`` default): SAC's ``MlpPolicy`` (``sb3``); ``FastSACPolicy``
  (``fast``, MBPO's ``"MlpPolicy"``, the same updates bit for bit); ``torch.compile`` (inductor, CPU) of the modules
  ``SAC.train()`` calls: ``critic``, ``critic_target`` and ``actor.action_log_prob`` (``compile``, its warm-up CPU
  seconds recorded); ``fast`` with the networks under bfloat16 autocast (``fast_bf16``);
- ``ensemble``: one training step (Gaussian NLL, Adam) of the 7 x 4x200 SiLU ensemble, batch 256 per member,
  HalfCheetah sizes, float32 (``eager``), with ``torch.compile`` of its loss (``compile``), under bfloat16 autocast
  (``bf16``, the existing ``autocast_dtype`` option);
- ``mbpo``: MBPO at its class defaults on Pendulum-v1 (1,000 random steps, then 10 SAC updates per env step, a fit
  of the 7 x 4x200 ensemble every 250 steps with at least 500 gradient steps, 400 rollouts per step), CPU seconds per
  env step over ``--mbpo-steps`` steps after the first fit, split into SAC updates, model fits, rollouts and the rest;
  against plain SB3 SAC doing the same 10 updates per step;
- ``invpend``: the same at mbrl-lib's InvertedPendulum settings (``benchmarks/mbpo_wall_time.py``'s ``OURS_KWARGS``:
  5,000 random steps first);
- ``cli``: the embedded default ``sb3-mbrl train`` (MBPO on Pendulum-v1, 4,000 steps) as a subprocess: its CPU
  seconds and final evaluation.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/speed.py                      # all sections, ~10 min of CPU
    OMP_NUM_THREADS=1 python benchmarks/speed.py --sections sac ensemble --quick
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from gymnasium import spaces  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.logger import configure  # noqa: E402
from stable_baselines3.sac.policies import MlpPolicy as SB3MlpPolicy  # noqa: E402

from sb3_mbrl import MBPO  # noqa: E402
from sb3_mbrl.common.callbacks import ImaginationCallback  # noqa: E402
from sb3_mbrl.common.models import EnsembleDynamicsModel  # noqa: E402
from sb3_mbrl.common.sac_speed import FastSACPolicy  # noqa: E402


def interleave(fns: dict[str, Callable[[], None]], rounds: int) -> dict[str, float]:
    """CPU seconds per variant, summed over ``rounds`` alternating calls of each ``fns[name]``."""
    total = dict.fromkeys(fns, 0.0)
    for _ in range(rounds):
        for name, fn in fns.items():
            c0 = time.process_time()
            fn()
            total[name] += time.process_time() - c0
    return total


def _autocast_outputs(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` run under bfloat16 autocast, its tensor outputs cast back to float32."""

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        with th.autocast("cpu", dtype=th.bfloat16):
            out = fn(*args, **kwargs)
        return tuple(o.float() if isinstance(o, th.Tensor) else o for o in out)

    return wrapped


def section_sac(rounds: int, updates: int) -> dict:
    results: dict = {}
    for arch in (256, 64):
        agents: dict[str, SAC] = {}
        warmup: dict[str, float] = {}
        for name in ("sb3", "fast", "compile", "fast_bf16"):
            policy = SB3MlpPolicy if name in ("sb3", "compile") else FastSACPolicy
            agent = SAC(
                policy,
                "Pendulum-v1",
                learning_starts=0,
                seed=0,
                device="cpu",
                policy_kwargs=dict(net_arch=[arch, arch], optimizer_kwargs=dict(fused=True)),
            )
            agent.set_logger(configure(None, [""]))
            agent.learn(300)  # a buffer to sample from
            c0 = time.process_time()
            if name == "compile":
                agent.critic.compile()
                agent.critic_target.compile()
                agent.actor.action_log_prob = th.compile(agent.actor.action_log_prob)  # type: ignore[method-assign]
            elif name == "fast_bf16":
                for module in (agent.critic, agent.critic_target):
                    module.forward = _autocast_outputs(module.forward)  # type: ignore[method-assign]
                agent.actor.get_action_dist_params = _autocast_outputs(  # type: ignore[method-assign]
                    agent.actor.get_action_dist_params
                )
            agent.train(5, 256)  # compiles where asked
            warmup[name] = time.process_time() - c0
            agents[name] = agent
        total = interleave({n: (lambda a=a: a.train(updates, 256)) for n, a in agents.items()}, rounds)
        n = rounds * updates
        results[f"{arch}x{arch}"] = {
            name: {
                "ms_per_update": 1e3 * total[name] / n,
                "ratio_to_sb3": total[name] / total["sb3"],
                "warmup_cpu_s": warmup[name],
            }
            for name in agents
        }
        print(
            f"sac {arch}x{arch}:", {k: round(v["ms_per_update"], 2) for k, v in results[f"{arch}x{arch}"].items()}, flush=True
        )
    return results


def section_ensemble(rounds: int, steps: int) -> dict:
    obs_dim, act_dim = 17, 6
    box_o = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    box_a = spaces.Box(-1, 1, (act_dim,), np.float32)
    x = th.randn(7, 256, obs_dim + act_dim)
    y = th.randn(7, 256, obs_dim + 1)
    fns, warmup = {}, {}
    for name in ("eager", "compile", "bf16"):
        th.manual_seed(0)
        model = EnsembleDynamicsModel(
            box_o, box_a, n_members=7, n_elites=5, device="cpu", autocast_dtype=th.bfloat16 if name == "bf16" else None
        )
        loss = th.compile(model.loss) if name == "compile" else model.loss

        def step(model: EnsembleDynamicsModel = model, loss: Callable = loss) -> None:
            for _ in range(steps):
                total, _ = loss(x, y)
                model.optimizer.zero_grad(set_to_none=True)
                total.backward()
                model.optimizer.step()

        c0 = time.process_time()
        step()
        warmup[name] = time.process_time() - c0
        fns[name] = step
    total = interleave(fns, rounds)
    res = {
        name: {
            "train_steps_per_s": rounds * steps / total[name],
            "speedup_vs_eager": total["eager"] / total[name],
            "warmup_cpu_s": warmup[name],
        }
        for name in fns
    }
    print("ensemble:", {k: round(v["train_steps_per_s"], 1) for k, v in res.items()}, flush=True)
    return res


class Buckets:
    """CPU seconds of an agent's SAC updates, model fits and imagined rollouts (instance-level wrappers)."""

    active: dict[int, Buckets] = {}  # ImaginationCallback.imagine is wrapped once, routed by the agent's id

    def __init__(self, agent: Any) -> None:
        self.cpu = {"sac_update": 0.0, "model_fit": 0.0, "model_rollout": 0.0}
        self.on = False
        agent.train = self._wrap(agent.train, "sac_update")
        if hasattr(agent, "dynamics_model"):
            agent.dynamics_model.fit = self._wrap(agent.dynamics_model.fit, "model_fit")
        Buckets.active[id(agent)] = self

    def _wrap(self, fn: Callable, key: str) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self.on:
                return fn(*args, **kwargs)
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.cpu[key] += time.process_time() - c0

        return timed


_original_imagine = ImaginationCallback.imagine


def _timed_imagine(self: ImaginationCallback, *args: Any, **kwargs: Any) -> Any:
    buckets = Buckets.active.get(id(self.model))
    if buckets is None or not buckets.on:
        return _original_imagine(self, *args, **kwargs)
    c0 = time.process_time()
    try:
        return _original_imagine(self, *args, **kwargs)
    finally:
        buckets.cpu["model_rollout"] += time.process_time() - c0


def section_mbpo(env_id: str, kwargs: dict, learning_starts: int, steps: int, chunk: int, variants: list[str]) -> dict:
    """CPU seconds per env step of MBPO variants and SAC (same updates), interleaved in ``chunk``-step pieces."""
    ImaginationCallback.imagine = _timed_imagine  # type: ignore[method-assign]
    agents: dict[str, Any] = {}
    buckets: dict[str, Buckets] = {}
    for name in variants:
        if name == "sac":  # SB3 SAC: the same SAC settings and updates per step, no model
            # MBPO's class defaults where the section does not set them (SB3 SAC's own: 100 starts, 1 update)
            sac_kwargs = {"learning_starts": learning_starts, "gradient_steps": 10}
            sac_kwargs.update(
                {
                    k: v
                    for k, v in kwargs.items()
                    if k in ("learning_starts", "gradient_steps", "batch_size", "learning_rate", "gamma", "tau")
                }
            )
            agent = SAC(
                "MlpPolicy", env_id, seed=0, device="cpu", policy_kwargs=dict(optimizer_kwargs=dict(fused=True)), **sac_kwargs
            )
        else:
            extra: dict = {}
            if name.endswith("bf16"):
                extra["model_kwargs"] = {**kwargs.get("model_kwargs", {}), "autocast_dtype": th.bfloat16}
            policy = SB3MlpPolicy if name.startswith("mbpo_sb3") else "MlpPolicy"
            agent = MBPO(policy, env_id, seed=0, device="cpu", **{**kwargs, **extra})
        buckets[name] = Buckets(agent)
        c0 = time.process_time()
        agent.learn(learning_starts + chunk)  # random steps, the first fit and its rollouts
        print(f"{env_id} {name}: set-up {time.process_time() - c0:.0f} CPU-s", flush=True)
        agents[name] = agent
    for b in buckets.values():
        b.on = True
    fns = {n: (lambda a=a: a.learn(chunk, reset_num_timesteps=False)) for n, a in agents.items()}
    total = interleave(fns, max(1, steps // chunk))
    n_steps = max(1, steps // chunk) * chunk
    ImaginationCallback.imagine = _original_imagine  # type: ignore[method-assign]
    res: dict = {}
    for name in agents:
        parts = {k: v / total[name] for k, v in buckets[name].cpu.items()}
        parts["other"] = 1.0 - sum(parts.values())
        res[name] = {"cpu_s_per_env_step": total[name] / n_steps, "env_steps": n_steps, "cpu_fraction": parts}
    base = res[variants[0]]["cpu_s_per_env_step"]
    for name in res:
        res[name]["ratio_to_" + variants[0]] = res[name]["cpu_s_per_env_step"] / base
    print(env_id, {k: round(v["cpu_s_per_env_step"] * 1e3, 1) for k, v in res.items()}, "ms per env step", flush=True)
    return res


def section_cli(timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(
            [sys.executable, "-m", "sb3_mbrl.zoo", "train"], cwd=tmp, env=env, capture_output=True, text=True, timeout=timeout
        )
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        evals = list(Path(tmp).glob("logs/mbpo/*/evaluations.npz"))
        final = None
        if evals:
            data = np.load(evals[0])
            final = {"timesteps": data["timesteps"].tolist(), "mean_return": data["results"].mean(axis=1).tolist()}
    res = {
        "cpu_s": cpu,
        "wall_s": wall,
        "returncode": proc.returncode,
        "evaluations": final,
        "stderr_tail": proc.stderr[-2000:] if proc.returncode else "",
    }
    last = final["mean_return"][-1] if final else None
    print(f"cli: {cpu:.0f} CPU-s, final evaluation {last}", flush=True)
    return res


def _invpend_starts() -> int:
    from mbpo_wall_time import INITIAL

    return INITIAL


def _invpend_kwargs(quick: bool) -> dict:
    from mbpo_wall_time import OURS_KWARGS

    # mbrl-lib trains SAC on imagined rows only (real_ratio=0); MBPO needs real_ratio > 0: one real row per batch
    kwargs = {**OURS_KWARGS, "real_ratio": 1 / 256}
    return {**kwargs, "learning_starts": 300} if quick else kwargs


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("sac", "ensemble", "mbpo", "invpend") if k in report["results"]]
    fig, axes = plt.subplots(1, max(1, len(panels)), figsize=(4.2 * max(1, len(panels)), 4))
    axes = np.atleast_1d(axes)
    for ax, key in zip(axes, panels, strict=False):
        res = report["results"][key]
        if "error" in res:
            continue
        if key == "sac":
            names = list(next(iter(res.values())))
            width = 0.8 / len(res)
            for i, (arch, by) in enumerate(res.items()):
                ax.bar(np.arange(len(names)) + i * width, [by[n]["ms_per_update"] for n in names], width, label=arch)
            ax.set_xticks(np.arange(len(names)) + width / 2, names, rotation=20)
            ax.set_ylabel("CPU ms per SAC update")
            ax.legend()
        elif key == "ensemble":
            names = list(res)
            ax.bar(names, [res[n]["train_steps_per_s"] for n in names])
            ax.set_ylabel("train steps/s (7 x 4x200, batch 256)")
        else:
            names = list(res)
            bottom = np.zeros(len(names))
            for part, color in (
                ("sac_update", "tab:blue"),
                ("model_fit", "tab:orange"),
                ("model_rollout", "tab:green"),
                ("other", "tab:gray"),
            ):
                h = np.array([res[n]["cpu_s_per_env_step"] * res[n]["cpu_fraction"].get(part, 0.0) for n in names])
                ax.bar(names, h, bottom=bottom, color=color, label=part)
                bottom += h
            ax.set_ylabel("CPU s per env step")
            ax.tick_params(axis="x", rotation=20)
            ax.legend(fontsize=7)
        ax.set_title(key)
    fig.suptitle(report["command"], fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--sections",
        nargs="+",
        default=["sac", "ensemble", "mbpo", "invpend", "cli"],
        choices=["sac", "ensemble", "mbpo", "invpend", "cli"],
    )
    parser.add_argument("--quick", action="store_true", help="a smoke run: few rounds and steps")
    parser.add_argument("--mbpo-steps", type=int, default=500, help="timed env steps per agent (mbpo section)")
    parser.add_argument("--invpend-steps", type=int, default=250, help="timed env steps per agent (invpend section)")
    parser.add_argument("--rounds", type=int, default=10, help="interleaved rounds (sac, ensemble sections)")
    parser.add_argument("--mbpo-variants", nargs="+", default=["mbpo_sb3", "mbpo", "mbpo_bf16", "sac"])
    parser.add_argument("--invpend-variants", nargs="+", default=["mbpo_sb3", "mbpo", "sac"])
    parser.add_argument("--out", type=Path, default=HERE / "results" / "speed.json")
    args = parser.parse_args()
    th.set_num_threads(1)
    results: dict = {}
    report = {
        "benchmark": "speed",
        "command": "OMP_NUM_THREADS=1 python benchmarks/speed.py " + " ".join(sys.argv[1:]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "torch": th.__version__,
            "threads": 1,
            "loadavg_start": os.getloadavg(),
        },
        "results": results,
    }
    chunk = 50
    sections: dict[str, Callable[[], dict]] = {
        "sac": lambda: section_sac(rounds=2 if args.quick else args.rounds, updates=20),
        "ensemble": lambda: section_ensemble(rounds=2 if args.quick else args.rounds, steps=10),
        "mbpo": lambda: section_mbpo(
            "Pendulum-v1",
            dict(learning_starts=200, model_fit_kwargs=dict(min_steps=20), rollouts_per_step=20) if args.quick else {},
            200 if args.quick else 1000,
            100 if args.quick else args.mbpo_steps,
            chunk,
            args.mbpo_variants,
        ),
        "invpend": lambda: section_mbpo(
            "InvertedPendulum-v5",
            _invpend_kwargs(args.quick),
            300 if args.quick else _invpend_starts(),
            50 if args.quick else args.invpend_steps,
            chunk,
            args.invpend_variants,
        ),
        "cli": lambda: section_cli(timeout=3000),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.sections:  # the JSON is rewritten after each section, so a late failure keeps the rest
        c0 = time.process_time()
        try:
            results[name] = sections[name]()
        except Exception as err:  # noqa: BLE001  (recorded in the results; the other sections still run)
            results[name] = {"error": repr(err)}
            print(f"{name} failed: {err!r}", flush=True)
        report.setdefault("section_cpu_s", {})[name] = time.process_time() - c0
        report["machine"]["loadavg_end"] = os.getloadavg()
        args.out.write_text(json.dumps(report, indent=1))
    plot(report, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
