"""
Does World Models' V learn CartPole-v1's rendered frames? The VAE alone, on the same random-action frames, four arms:
the whole render or a crop around the cart (rows 150-330, columns 150-450 of the 400 x 600 render, where random-action
episodes stay), each resized to 64 x 64, times the decoder's output: the paper's sigmoid or a linear one
(``VAE(image_output="linear")``, ``WorldModelsPolicy(vae_output="linear")``).

Every ``--log-every`` updates, on held-out frames: the reconstruction error (from the posterior mean) against that of
the training frames' mean frame, Burda et al.'s active units, and the held-out R2 of a linear probe from the posterior
mean to CartPole's (x, theta). One torch thread; results in ``benchmarks/results/world_models_vae_frames.json`` / ``.png``
(rewritten after each arm; ``--arms`` runs a subset, ``--merge`` joins the files of several processes).

Run::

    OMP_NUM_THREADS=1 python benchmarks/world_models_vae_frames.py --arms full-sigmoid full-linear --out results/wm_vae_a
    OMP_NUM_THREADS=1 python benchmarks/world_models_vae_frames.py --arms crop-sigmoid crop-linear --out results/wm_vae_b
    python benchmarks/world_models_vae_frames.py --merge results/wm_vae_a.json results/wm_vae_b.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from sb3_mbrl.world_models.models import VAE  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dreamer_states import machine  # noqa: E402
from world_models_pixels import latent_report  # noqa: E402  # the same measurements of V

RESULTS = Path(__file__).resolve().parent / "results"
ARMS = ("full-sigmoid", "full-linear", "crop-sigmoid", "crop-linear")
CROP = (slice(150, 330), slice(150, 450))


def collect(view: str, n_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n_frames`` 64 x 64 frames of random-action CartPole-v1 episodes (the whole render or the crop) and the states."""
    from PIL import Image

    env = gym.make("CartPole-v1", render_mode="rgb_array")
    rng = np.random.default_rng(seed)
    frames, states, episode = [], [], 0
    while len(frames) < n_frames:
        env.reset(seed=seed + episode)
        episode += 1
        done = False
        while not done and len(frames) < n_frames:
            image = env.render()
            image = image[CROP] if view == "crop" else image
            frames.append(np.asarray(Image.fromarray(image).resize((64, 64), Image.BILINEAR)))
            states.append(np.asarray(env.unwrapped.state, dtype=np.float64))
            _, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
            done = terminated or truncated
    return np.stack(frames), np.stack(states)


def measure(vae: VAE, frames: np.ndarray, states: np.ndarray, mean_frame: th.Tensor) -> dict[str, float]:
    report = latent_report(vae, frames, states[:, [0, 2]], mean_frame)
    r2_x, r2_theta = report.pop("probe_r2_of_state_from_posterior_mean")
    keys = ("reconstruction_error", "mean_frame_error", "active_units", "decoded_above_0_99")
    return {**{k: report[k] for k in keys}, "probe_r2_x": r2_x, "probe_r2_theta": r2_theta}


def run_arm(arm: str, args: argparse.Namespace) -> dict[str, Any]:
    view, output = arm.split("-")
    frames, states = collect(view, args.train_frames + args.test_frames, args.seed)
    train, test, test_states = frames[: args.train_frames], frames[args.train_frames :], states[args.train_frames :]
    th.manual_seed(args.seed)
    channels = [args.width, 2 * args.width, 4 * args.width, 8 * args.width]
    vae = VAE(64 * 64 * 3, args.z_dim, image_shape=(64, 64, 3), cnn_channels=channels, image_output=output)
    optimizer = th.optim.Adam(vae.parameters(), lr=1e-3)
    mean_frame = vae.preprocess(th.as_tensor(train).reshape(len(train), -1)).mean(0)
    rng = np.random.default_rng(args.seed)
    rows, start = [], time.process_time()
    for update in range(1, args.updates + 1):
        batch = th.as_tensor(train[rng.integers(len(train), size=64)]).reshape(64, -1)
        loss, _, _ = vae.loss(batch, kl_tolerance=0.5)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if update % args.log_every == 0:
            row = dict(update=update, cpu_seconds=time.process_time() - start, **measure(vae, test, test_states, mean_frame))
            rows.append(row)
            print(arm, json.dumps({k: round(v, 3) for k, v in row.items()}), flush=True)
    first_active = next((r["update"] for r in rows if r["active_units"] > 0), None)
    return dict(arm=arm, view=view, output=output, rows=rows, first_update_with_active_units=first_active)


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4))
    for r in report["runs"]:
        updates = [row["update"] for row in r["rows"]]
        ratio = [row["reconstruction_error"] / row["mean_frame_error"] for row in r["rows"]]
        left.plot(updates, ratio, marker="o", label=r["arm"])
        right.plot(updates, [row["active_units"] for row in r["rows"]], marker="o", label=r["arm"])
    left.axhline(1.0, color="grey", ls=":", lw=1)
    left.set(title="reconstruction error / the mean frame's (held out)", xlabel="VAE updates", yscale="log")
    right.set(title="active units (Burda et al. 2016)", xlabel="VAE updates", ylabel="of z_dim")
    left.legend(fontsize=8)
    fig.suptitle(report["command"], fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--log-every", type=int, default=100)
    parser.add_argument("--train-frames", type=int, default=5000)
    parser.add_argument("--test-frames", type=int, default=1000)
    parser.add_argument("--width", type=int, default=16, help="the first convolution's width (the paper's: 32)")
    parser.add_argument("--z-dim", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS / "world_models_vae_frames")
    parser.add_argument("--merge", nargs="+", type=Path, default=None, metavar="JSON")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    command = "OMP_NUM_THREADS=" + os.environ.get("OMP_NUM_THREADS", "unset") + " python " + " ".join(sys.argv)
    if args.merge:
        parts = [json.loads(p.read_text()) for p in args.merge]
        sources = [{k: p[k] for k in ("command", "date", "machine", "args")} for p in parts]
        runs = [r for p in parts for r in p["runs"]]
        report = dict(command=" ; ".join(p["command"] for p in parts), sources=sources, runs=runs)
    else:
        date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        report = dict(command=command, date=date, machine=machine(), args=vars(args) | {"out": str(args.out)}, runs=[])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        for arm in args.arms:
            report["runs"].append(run_arm(arm, args))
            args.out.with_suffix(".json").write_text(json.dumps(report, indent=1))
            plot(report, args.out.with_suffix(".png"))
        return
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=1))
    plot(report, args.out.with_suffix(".png"))
    for r in report["runs"]:
        last = r["rows"][-1]
        summary = {k: round(v, 3) for k, v in last.items()}
        print(r["arm"], "first active at", r["first_update_with_active_units"], "last:", summary)


if __name__ == "__main__":
    main()
