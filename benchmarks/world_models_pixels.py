"""
World Models from pixels: a controller trained only inside the dream against the same controller trained in the real
env (issue target: the dream-trained controller reaches >= 70 % of the real-trained one's return).

Per seed, on a rendered classic-control task (default CartPole-v1 as 64 x 64 RGB frames,
:class:`sb3_mbrl.common.envs.PixelObservation`):

1. ``--random-steps`` real steps with uniformly random actions; the convolutional VAE and the MDN-RNN are fitted on
   them; then ``--generations`` CMA-ES generations of the linear controller on ``[z, h]`` **inside the dream**
   (``controller_env="dream"``, temperature ``--temperature``). Saved.
2. The saved agent is loaded, its controller reset to zero and its CMA-ES restarted: the **same** V and M (frozen),
   the same CMA-ES settings and the same number of generations, with every candidate scored on **real** episodes
   (``controller_env="real"``, at most ``--real-steps`` env steps).
3. Both controllers, and uniformly random actions, are evaluated on ``--eval-episodes`` real episodes
   (deterministic: the VAE's posterior mean), seeded ``seed + 100``.

Results go to ``benchmarks/results/world_models_pixels.json`` and ``.png`` (the command, the machine, the settings,
the per-generation fitness of both searches, the returns, the CPU seconds and the real steps each used); the JSON is
rewritten after every seed.

Run::

    OMP_NUM_THREADS=1 python benchmarks/world_models_pixels.py                        # 3 seeds, the defaults
    OMP_NUM_THREADS=1 python benchmarks/world_models_pixels.py --seeds 1 --out results/world_models_pixels_s1  # one seed
    python benchmarks/world_models_pixels.py --merge results/world_models_pixels_s*.json --out results/world_models_pixels
    OMP_NUM_THREADS=1 python benchmarks/world_models_pixels.py --seeds 0 --random-steps 300 --vae-steps 5 \\
        --rnn-steps 5 --generations 2 --population 4 --rollouts 1 --eval-episodes 2 --z-dim 8 --hidden-dim 16 \\
        --cnn-channels 4 8 8 16 --out /tmp/world_models_smoke                         # smoke run, under a minute
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from sb3_mbrl import WorldModels  # noqa: E402
from sb3_mbrl.common.envs.pixels import make_pixel_env  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dreamer_states import machine  # noqa: E402  # the same machine record as the other latent-model benchmark

RESULTS = Path(__file__).resolve().parent / "results"
TARGET_RATIO = 0.7


class StopAfterGenerations(BaseCallback):
    """Stops the run once the agent's CMA-ES has completed ``n`` generations."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def _on_step(self) -> bool:
        return len(self.model.fitness_history) < self.n


def make_env(env_id: str, size: int, seed: int, crop: tuple[int, int, int, int] | None = None):
    return make_vec_env(make_pixel_env, n_envs=1, seed=seed, env_kwargs=dict(env_id=env_id, size=size, crop=crop))


def settings_of(args: argparse.Namespace) -> dict[str, Any]:
    return dict(
        learning_starts=args.random_steps,
        batch_size=args.batch_size,
        gradient_steps=args.vae_steps,
        rnn_batch_size=args.rnn_batch_size,
        sequence_length=args.sequence_length,
        rnn_gradient_steps=args.rnn_steps,
        n_generations=args.generations,
        population_size=args.population,
        n_rollouts=args.rollouts,
        temperature=args.temperature,
        dream_horizon=args.dream_horizon,
        policy_kwargs=dict(
            z_dim=args.z_dim, hidden_dim=args.hidden_dim, cnn_channels=list(args.cnn_channels), vae_output=args.vae_output
        ),
    )


def evaluate(
    model: Any, env_id: str, size: int, seed: int, n_episodes: int, crop: tuple[int, int, int, int] | None = None
) -> list[float]:
    env = make_env(env_id, size, seed + 100, crop)
    returns, _ = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True)
    return [float(r) for r in returns]


class _Random:
    def __init__(self, action_space: Any) -> None:
        self.action_space = action_space

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False) -> Any:
        return np.array([self.action_space.sample() for _ in range(len(obs))]), None


def latent_report(
    vae: Any, frames: np.ndarray, states: np.ndarray | None = None, mean_frame: th.Tensor | None = None
) -> dict[str, Any]:
    """
    What a VAE's latent carries on ``frames`` (as stored): the active units, the spread of the posterior mean across
    frames against the posterior's std, the reconstruction error (from the posterior mean) against that of
    ``mean_frame`` (default: these frames' own mean), the share of decoded values saturated near white (a sigmoid
    output pushed past its range), and, given the true ``states`` ``(N, k)``, the held-out R2 of a linear probe from
    the posterior mean to each state column (fitted on the first half, scored on the second).
    """
    obs_t = th.as_tensor(frames).reshape(len(frames), -1)
    with th.no_grad():
        mu, log_std = vae.encode(obs_t)
        target = vae.preprocess(obs_t)
        decoded = vae.decode(mu)
    mean_frame = target.mean(0) if mean_frame is None else mean_frame
    out: dict[str, Any] = dict(
        active_units=vae.active_units(obs_t),
        posterior_mean_spread=float(mu.std(0).mean()),
        posterior_std=float(log_std.exp().mean()),
        reconstruction_error=float(((decoded - target) ** 2).flatten(1).sum(-1).mean()),
        mean_frame_error=float(((target - mean_frame) ** 2).flatten(1).sum(-1).mean()),
        decoded_above_0_99=float((decoded > 0.99).float().mean()),
    )
    if states is not None:
        x, y = np.c_[mu.numpy(), np.ones(len(mu))], states
        half = len(x) // 2
        weights, *_ = np.linalg.lstsq(x[:half], y[:half], rcond=None)
        resid = ((x[half:] @ weights - y[half:]) ** 2).sum(0)
        out["probe_r2_of_state_from_posterior_mean"] = (1 - resid / ((y[half:] - y[half:].mean(0)) ** 2).sum(0)).tolist()
    return out


def diagnose(
    model: Any, env_id: str, size: int, seed: int, n_episodes: int = 30, crop: tuple[int, int, int, int] | None = None
) -> dict[str, Any]:
    """
    What V's latent carries, on ``n_episodes`` fresh random-action episodes: the active units, the spread of the
    posterior mean across frames against the posterior's std, the held-out R2 of a linear probe from the posterior
    mean to the env's true state (where ``env.unwrapped.state`` exists, e.g. CartPole's ``(x, x_dot, theta,
    theta_dot)``), and, for Discrete actions, the dream's return of each constant action against the real one.
    """
    env = make_pixel_env(env_id, size=size, crop=crop)
    env.action_space.seed(seed + 200)
    frames, states, const_real = [], [], {}
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + 200 + episode)
        done = False
        while not done:
            frames.append(obs.copy())
            state = getattr(env.unwrapped, "state", None)
            if state is not None:
                states.append(np.asarray(state, dtype=np.float64).copy())
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    policy = model.policy
    stacked = np.stack(frames)
    if policy.vae.channels_first:  # the agent stores SB3's channels-first frames (VecTransposeImage); the env gives HWC
        stacked = stacked.transpose(0, 3, 1, 2)
    out: dict[str, Any] = dict(frames=len(frames))
    out.update(latent_report(policy.vae, stacked, np.stack(states) if len(states) == len(frames) else None))
    if hasattr(model.action_space, "n"):
        n_params = policy.controller.n_params
        for action in range(int(model.action_space.n)):
            params = np.zeros(n_params)
            params[n_params - model.action_space.n + action] = 1.0  # the bias of this action's output
            const_real[action] = []
            for episode in range(10):
                env.reset(seed=seed + 300 + episode)
                total, done = 0.0, False
                while not done:
                    _, reward, terminated, truncated, _ = env.step(action)
                    total, done = total + float(reward), terminated or truncated
                const_real[action].append(total)
            out[f"constant_action_{action}"] = dict(
                dream_return=float(model.dream_fitness(params[None])[0]), real_return=float(np.mean(const_real[action]))
            )
    return out


def run(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    th.manual_seed(seed)
    settings = settings_of(args)
    # 1. random data, V and M, the controller evolved in the dream
    start = time.process_time()
    crop = args.crop  # a tuple or None (main)
    env = make_env(args.env_id, args.size, seed, crop)
    dream = WorldModels("CnnPolicy", env, seed=seed, controller_env="dream", **settings)
    if args.dream_generations is not None:  # more generations in the dream (no real steps) than in the real search
        dream.n_generations = args.dream_generations
    dream.learn(args.random_steps)
    dream_cpu = time.process_time() - start
    path = Path(tempfile.mkdtemp()) / "world_models_dream"
    dream.save(path)
    # 2. the same V and M, the controller evolved from scratch on real episodes
    start = time.process_time()
    real = WorldModels.load(path, env=make_env(args.env_id, args.size, seed + 1, crop))
    real.policy.controller.params.zero_()
    real._es, real.fitness_history = None, []
    real.controller_env, real.learning_starts, real.n_collect_episodes = "real", 0, 0
    real.gradient_steps, real.rnn_gradient_steps = 0, 0  # V and M frozen: only the training ground of C differs
    real.learn(args.real_steps, callback=StopAfterGenerations(args.generations))
    real_cpu = time.process_time() - start
    # 3. evaluation on real episodes
    dream_returns = evaluate(dream, args.env_id, args.size, seed, args.eval_episodes, crop)
    real_returns = evaluate(real, args.env_id, args.size, seed, args.eval_episodes, crop)
    random_returns = evaluate(_Random(dream.action_space), args.env_id, args.size, seed, args.eval_episodes, crop)
    diagnostics = diagnose(dream, args.env_id, args.size, seed, crop=crop)
    dream_mean, real_mean = float(np.mean(dream_returns)), float(np.mean(real_returns))
    ratio = dream_mean / real_mean if real_mean > 0 else None
    return dict(
        env_id=args.env_id,
        seed=seed,
        crop=crop,
        settings={k: repr(v) for k, v in settings.items()},
        dream=dict(
            fitness=dream.fitness_history,
            eval_returns=dream_returns,
            eval_mean=dream_mean,
            real_steps=int(dream.num_timesteps),
            cpu_seconds=dream_cpu,
        ),
        real=dict(
            fitness=real.fitness_history,
            eval_returns=real_returns,
            eval_mean=real_mean,
            real_steps=int(real.num_timesteps),
            cpu_seconds=real_cpu,
            generations=len(real.fitness_history),
        ),
        random=dict(eval_returns=random_returns, eval_mean=float(np.mean(random_returns))),
        dream_over_real=ratio,
        diagnostics=diagnostics,
        target_ratio=TARGET_RATIO,
        target_met=ratio is not None and ratio >= TARGET_RATIO,
    )


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = report["runs"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4))
    for r in runs:
        for kind, style in (("dream", "-"), ("real", "--")):
            fitness = [row["mean"] for row in r[kind]["fitness"]]
            left.plot(range(len(fitness)), fitness, style, marker="o", label=f"{kind} fitness, seed {r['seed']}")
    left.set(title="CMA-ES mean fitness per generation", xlabel="generation", ylabel="mean return (dream or real)")
    left.legend(fontsize=7)
    labels = ["random", "dream-trained", "real-trained"]
    for i, r in enumerate(runs):
        means = [r["random"]["eval_mean"], r["dream"]["eval_mean"], r["real"]["eval_mean"]]
        right.bar(np.arange(3) + 0.8 * i / max(len(runs), 1), means, width=0.8 / max(len(runs), 1), label=f"seed {r['seed']}")
    right.set_xticks(np.arange(3) + 0.4 - 0.4 / max(len(runs), 1), labels)
    right.set(title=f"{runs[0]['env_id'] if runs else ''} from pixels: real-env return", ylabel="mean return")
    right.legend(fontsize=7)
    fig.suptitle(report["command"], fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def merge(paths: list[Path], out: Path, diagnoses: list[Path] | None = None, extensions: list[Path] | None = None) -> None:
    """Merge the runs of several result files (one process per seed) into ``out``'s JSON + PNG, keeping each
    file's command, date and machine; the summary gives the dream / real ratio per seed. ``diagnoses`` (``--diagnose``
    records of the runs' saved agents) replace the runs' own diagnostics of the same seed (those of runs before the
    channel-order fix of 2026-12-25 read the frames in the wrong layout); ``extensions`` (``--extend-dream`` records)
    are added to their seed's run."""
    parts = [json.loads(Path(p).read_text()) for p in paths]
    runs = sorted((r for part in parts for r in part["runs"]), key=lambda r: r["seed"])
    for path in diagnoses or []:
        record = json.loads(Path(path).read_text())
        for r in runs:
            if r["seed"] == record["seed"]:
                r["diagnostics"] = record["diagnostics"] | {"source": record["command"]}
    for path in extensions or []:
        record = json.loads(Path(path).read_text())
        for r in runs:
            if r["seed"] == record["seed"]:
                r["dream_extended"] = record
    ratios = [r["dream_over_real"] for r in runs]
    report: dict[str, Any] = dict(
        command=" ; ".join(part["command"] for part in parts),
        sources=[dict(file=str(p), command=part["command"], date=part["date"], machine=part["machine"], args=part["args"])
                 for p, part in zip(paths, parts, strict=True)],
        runs=runs,
        summary=dict(
            seeds=[r["seed"] for r in runs],
            dream_mean=[r["dream"]["eval_mean"] for r in runs],
            real_mean=[r["real"]["eval_mean"] for r in runs],
            random_mean=[r["random"]["eval_mean"] for r in runs],
            dream_over_real=ratios,
            target_ratio=TARGET_RATIO,
            seeds_meeting_target=sum(bool(r["target_met"]) for r in runs),
        ),
    )
    if any("dream_extended" in r for r in runs):
        report["summary"]["dream_extended"] = {
            f"seed{r['seed']}": {
                str(e["generations"]): dict(eval_mean=e["eval_mean"], over_the_real_trained=e["eval_mean"]
                                            / r["real"]["eval_mean"] if r["real"]["eval_mean"] > 0 else None)
                for e in r["dream_extended"]["evaluations"]
            }
            for r in runs
            if "dream_extended" in r
        }
        report["summary"]["dream_extended_note"] = (
            "the dream-trained controller's real return after N dream generations (continued from the saved agent), "
            "over the real-trained controller's of the same seed (its --generations real generations)"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=1))
    plot(report, out.with_suffix(".png"))
    print(json.dumps(report["summary"], indent=1))


def extend_dream(
    path: Path, total: int, checkpoints: list[int], env_id: str, size: int, crop: tuple[int, int, int, int] | None,
    n_episodes: int,
    restart_temperature: float | None = None,
) -> dict[str, Any]:
    """
    Continue a saved dream-trained agent's CMA-ES search inside its dream (V and M unchanged, no real step) up to
    ``total`` generations, evaluating its controller on the script's real evaluation episodes at each checkpoint.
    With ``restart_temperature`` the search restarts from a zero controller (as the run's) in a dream of that
    temperature instead.
    """
    model = WorldModels.load(path)
    seed = int(model.seed) if model.seed is not None else 0
    if restart_temperature is not None:
        model.set_random_seed(seed)  # the CMA-ES draws from numpy's global generator
        model.policy.controller.params.zero_()
        model._es, model.fitness_history, model.temperature = None, [], float(restart_temperature)
    start, evaluations = time.process_time(), []
    for checkpoint in sorted(set(checkpoints) | {total}):
        if checkpoint > len(model.fitness_history):
            model.evolve(checkpoint - len(model.fitness_history))
        if checkpoint >= len(model.fitness_history) or checkpoint == total:
            returns = evaluate(model, env_id, size, seed, n_episodes, crop)
            evaluations.append(dict(generations=len(model.fitness_history), eval_returns=returns,
                                    eval_mean=float(np.mean(returns)), cpu_seconds=time.process_time() - start))
            print(f"seed {seed}: {len(model.fitness_history)} dream generations, real return {np.mean(returns):.1f}",
                  flush=True)
    return dict(
        seed=seed, source=str(path), temperature=model.temperature, restarted=restart_temperature is not None,
        fitness=model.fitness_history, evaluations=evaluations,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="CartPole-v1", help="a task that renders rgb_array frames")
    parser.add_argument("--size", type=int, default=64, help="side of the square frames (the CNN VAE reads 64)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--random-steps", type=int, default=5000, help="random-policy real steps fitting V and M")
    parser.add_argument("--real-steps", type=int, default=200_000, help="cap of the real-env search's env steps")
    parser.add_argument("--vae-steps", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--rnn-steps", type=int, default=2000)
    parser.add_argument("--rnn-batch-size", type=int, default=16)
    parser.add_argument("--sequence-length", type=int, default=32)
    parser.add_argument("--generations", type=int, default=30)
    parser.add_argument("--population", type=int, default=16)
    parser.add_argument("--rollouts", type=int, default=4)
    parser.add_argument("--temperature", type=float, default=1.0)
    parser.add_argument("--dream-horizon", type=int, default=500)
    parser.add_argument("--z-dim", type=int, default=32)
    parser.add_argument("--hidden-dim", type=int, default=64)
    parser.add_argument("--cnn-channels", nargs=4, type=int, default=[32, 64, 128, 256])
    parser.add_argument("--vae-output", default="sigmoid", choices=("sigmoid", "linear"),
                        help="V's image output (WorldModelsPolicy(vae_output=...)); the paper's is sigmoid")
    parser.add_argument("--crop", nargs=4, type=int, default=None, metavar=("TOP", "BOTTOM", "LEFT", "RIGHT"),
                        help="keep this box of the render before resizing (PixelObservation(crop=...)), e.g. "
                             "150 330 150 450 for the middle of CartPole-v1's 400 x 600 render")
    parser.add_argument("--dream-generations", type=int, default=None,
                        help="CMA-ES generations of the dream search (default: --generations, as the real search)")
    parser.add_argument("--extend-dream", type=Path, default=None, metavar="ZIP",
                        help="continue a saved dream agent's search in the dream to --dream-generations, evaluating at "
                             "--checkpoints (with --crop as it was trained); stop")
    parser.add_argument("--checkpoints", nargs="+", type=int, default=[])
    parser.add_argument("--restart-temperature", type=float, default=None,
                        help="with --extend-dream: restart the dream search from zero in a dream of this temperature")
    parser.add_argument("--diagnoses", nargs="+", type=Path, default=None, metavar="JSON",
                        help="with --merge: --diagnose records replacing the runs' diagnostics of their seed")
    parser.add_argument("--extensions", nargs="+", type=Path, default=None, metavar="JSON",
                        help="with --merge: --extend-dream records added to their seed's run")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", type=Path, default=RESULTS / "world_models_pixels")
    parser.add_argument("--diagnose", type=Path, default=None, metavar="ZIP",
                        help="V / M diagnostics of a saved agent (with --env-id, --size, --seeds[0]) to --out's JSON; stop")
    parser.add_argument("--merge", nargs="+", type=Path, default=None, metavar="JSON",
                        help="merge the runs of these result files (e.g. one process per seed) into --out, then stop")
    args = parser.parse_args(argv)
    args.crop = tuple(args.crop) if args.crop else None
    crop = args.crop
    th.set_num_threads(1)
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python " + " ".join(sys.argv)
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    if args.diagnose:
        found = diagnose(WorldModels.load(args.diagnose), args.env_id, args.size, args.seeds[0], crop=crop)
        record = dict(command=command, date=date, machine=machine(), seed=args.seeds[0], diagnostics=found)
        args.out.with_suffix(".json").write_text(json.dumps(record, indent=1))
        print(json.dumps(found, indent=1))
        return
    if args.merge:
        merge(args.merge, args.out, args.diagnoses, args.extensions)
        return
    if args.extend_dream:
        total = args.dream_generations or args.generations
        found = extend_dream(
            args.extend_dream, total, args.checkpoints, args.env_id, args.size, crop, args.eval_episodes,
            args.restart_temperature,
        )
        record = dict(command=command, date=date, machine=machine(), **found)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix(".json").write_text(json.dumps(record, indent=1))
        return
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = dict(command=command, date=date, machine=machine(), args=vars(args) | {"out": str(args.out)})
    report["runs"] = []
    for seed in args.seeds:
        result = run(args, seed)
        report["runs"].append(result)
        print(
            f"{args.env_id} seed {seed}: dream-trained {result['dream']['eval_mean']:.1f}, real-trained "
            f"{result['real']['eval_mean']:.1f} ({result['real']['real_steps']} real steps), random "
            f"{result['random']['eval_mean']:.1f}; dream / real {result['dream_over_real']}",
            flush=True,
        )
        args.out.with_suffix(".json").write_text(json.dumps(report, indent=1))
        plot(report, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
