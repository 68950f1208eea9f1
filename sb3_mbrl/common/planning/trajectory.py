"""
Evaluation of action sequences by rolling them out through a (learned) dynamics model with particles.

This is the objective of the PETS planner: https://arxiv.org/abs/1805.12114 (section 5, trajectory sampling).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch as th

from sb3_mbrl.common.models.dynamics import PROPAGATIONS
from sb3_mbrl.common.tasks import RewardFn, TerminationFn, check_fn_output

PROPAGATION_METHODS = PROPAGATIONS  # the model's propagation methods, under the name this module exported first


@runtime_checkable
class ModelSampleLike(Protocol):
    """What :meth:`DynamicsModelProtocol.sample` returns (``sb3_mbrl.common.models.ModelSample`` is one).

    Read-only members (properties), so that a NamedTuple such as ``ModelSample`` matches.
    """

    @property
    def next_obs(self) -> th.Tensor: ...  # (B, obs_dim)

    @property
    def reward(self) -> th.Tensor: ...  # (B,)

    @property
    def terminated(self) -> th.Tensor: ...  # (B,) bool

    @property
    def disagreement(self) -> th.Tensor | None: ...  # (B,) or None


@runtime_checkable
class DynamicsModelProtocol(Protocol):
    """
    The dynamics-model interface the planners roll action sequences through.

    ``propagation`` (PETS's trajectory sampling): ``"fixed"``: row ``r`` always uses elite member
    ``r % n_elites``, which is TS-infinity when the row order is kept for the whole rollout; ``"random"``: each row
    gets a random elite at each call (TS1); ``"mean"``: the expectation over the elites.
    """

    n_elites: int

    def sample(
        self,
        obs: th.Tensor,
        action: th.Tensor,
        propagation: str = "random",
        deterministic: bool = False,
        generator: th.Generator | None = None,
    ) -> ModelSampleLike: ...


def _fn_name(fn: Callable[..., Any], default: str) -> str:
    return getattr(fn, "__qualname__", None) or getattr(fn, "__name__", None) or default


def evaluate_action_sequences(
    model: DynamicsModelProtocol,
    obs: th.Tensor | np.ndarray,
    action_sequences: th.Tensor,
    n_particles: int = 20,
    propagation: str = "fixed",
    reward_fn: RewardFn | None = None,
    termination_fn: TerminationFn | None = None,
    generator: th.Generator | None = None,
    deterministic: bool = False,
    autocast_dtype: th.dtype | None = None,
) -> th.Tensor:
    """
    Expected return of each action sequence under the model, estimated with particles (PETS).

    The ``N`` sequences are each rolled out by ``P = n_particles`` particles starting at ``obs``, in one batch of
    ``N * P`` rows laid out sequences-major, particles innermost: row ``r`` is particle ``r % P`` of sequence
    ``r // P``. The row order never changes during the rollout, so with ``propagation="fixed"`` each particle keeps
    its ensemble member (TS-infinity); choose ``n_particles`` as a multiple of ``model.n_elites`` so that every
    sequence sees the same members.

    At each of the ``H`` steps the reward is ``reward_fn(obs, action, next_obs)`` if given, else the model's
    predicted reward, and termination is ``termination_fn(obs, action, next_obs)`` if given, else the model's
    prediction. A particle collects the reward of the step on which it terminates and nothing afterwards; its
    state is frozen from then on (so a diverging model after termination cannot poison the sum).

    :param model: dynamics model implementing :class:`DynamicsModelProtocol`
    :param obs: current observation, shape ``(obs_dim,)`` (or ``(1, obs_dim)``)
    :param action_sequences: shape ``(N, H, A)``
    :param n_particles: particles per sequence ``P``
    :param propagation: ``"fixed"`` (TS-infinity), ``"random"`` (TS1) or ``"mean"``, passed to ``model.sample``
    :param reward_fn: known reward function ``(obs, action, next_obs) -> (B,)``; None uses the model's reward
    :param termination_fn: known termination function ``(obs, action, next_obs) -> (B,)`` bool; None uses the
        model's prediction
    :param generator: torch random generator passed to ``model.sample``
    :param deterministic: passed to ``model.sample`` (True: no aleatoric sampling, the members' means)
    :param autocast_dtype: if set (e.g. ``torch.bfloat16``), model calls run under ``torch.autocast`` with this
        dtype on the device of ``action_sequences``; rewards are still summed in float32. Off by default
    :return: mean over particles of the summed rewards, shape ``(N,)``
    :raises FloatingPointError: when the model predicts non-finite next observations or rewards for a live
        particle, or the returns are not finite
    """
    if propagation not in PROPAGATIONS:
        raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}.")
    if n_particles < 1:
        raise ValueError(f"n_particles must be >= 1, got {n_particles}.")
    if action_sequences.dim() != 3:
        raise ValueError(f"action_sequences must have shape (N, H, A), got {tuple(action_sequences.shape)}.")
    n_seq, horizon, _ = action_sequences.shape
    device, dtype = action_sequences.device, action_sequences.dtype
    state = th.as_tensor(obs, device=device).to(dtype)
    if state.dim() == 2 and state.shape[0] == 1:
        state = state[0]
    if state.dim() != 1:
        raise ValueError(f"obs must be one observation of shape (obs_dim,), got {tuple(state.shape)}.")
    n_elites = getattr(model, "n_elites", None)
    if propagation == "fixed" and isinstance(n_elites, int) and n_elites > 0 and n_particles % n_elites != 0:
        warnings.warn(
            f"n_particles={n_particles} is not a multiple of model.n_elites={n_elites}: with propagation='fixed' "
            "the sequences are evaluated with different ensemble members.",
            stacklevel=2,
        )

    batch = n_seq * n_particles
    state = state.expand(batch, -1).clone()
    # (N, H, A) -> (H, N * P, A), particles innermost
    actions = action_sequences.repeat_interleave(n_particles, dim=0).transpose(0, 1).contiguous()
    total = th.zeros(batch, device=device, dtype=th.float32)
    alive = th.ones(batch, device=device, dtype=th.bool)
    reward_name = _fn_name(reward_fn, "reward_fn") if reward_fn is not None else ""
    termination_name = _fn_name(termination_fn, "termination_fn") if termination_fn is not None else ""

    with th.no_grad():
        for t in range(horizon):
            action = actions[t]
            if autocast_dtype is not None:
                with th.autocast(device_type=device.type, dtype=autocast_dtype):
                    sample = model.sample(
                        state, action, propagation=propagation, deterministic=deterministic, generator=generator
                    )
            else:
                sample = model.sample(state, action, propagation=propagation, deterministic=deterministic, generator=generator)
            next_obs = sample.next_obs.to(dtype)
            if tuple(next_obs.shape) != tuple(state.shape):
                raise ValueError(
                    f"model.sample returned next_obs of shape {tuple(next_obs.shape)}, expected {tuple(state.shape)}."
                )
            # terminated particles stay where they were
            next_obs = th.where(alive[:, None], next_obs, state)
            if not th.isfinite(next_obs).all():
                bad = int((~th.isfinite(next_obs).all(dim=-1)).sum())
                raise FloatingPointError(
                    f"The dynamics model predicted NaN or inf next observations for {bad} of {batch} live particles "
                    f"at step {t}; refusing to plan on them."
                )
            if reward_fn is not None:
                reward = check_fn_output(reward_fn(state, action, next_obs), (batch,), reward_name, kind="reward")
            else:
                reward = sample.reward
                if tuple(reward.shape) == (batch, 1):
                    reward = reward.squeeze(-1)
                if tuple(reward.shape) != (batch,):
                    raise ValueError(f"model.sample returned reward of shape {tuple(reward.shape)}, expected ({batch},).")
                if not (th.isfinite(reward) | ~alive).all():  # (no boolean indexing: it syncs and allocates)
                    bad = int((~th.isfinite(reward) & alive).sum())
                    raise FloatingPointError(
                        f"The dynamics model predicted NaN or inf rewards for {bad} of {batch} live particles at step {t}; "
                        "refusing to plan on them."
                    )
            if termination_fn is not None:
                done = check_fn_output(termination_fn(state, action, next_obs), (batch,), termination_name, kind="termination")
            else:
                done = check_fn_output(sample.terminated, (batch,), "model.sample().terminated", kind="termination")
            total = total + th.where(alive, reward.float(), 0.0)
            alive = alive & ~done
            state = next_obs

    returns = total.view(n_seq, n_particles).mean(dim=1)
    if not th.isfinite(returns).all():
        raise FloatingPointError("Non-finite returns (overflow of the summed rewards); refusing to plan on them.")
    return returns.to(dtype)


def trajectory_objective(
    model: DynamicsModelProtocol,
    obs: th.Tensor | np.ndarray,
    n_particles: int = 20,
    propagation: str = "fixed",
    reward_fn: RewardFn | None = None,
    termination_fn: TerminationFn | None = None,
    generator: th.Generator | None = None,
    deterministic: bool = False,
    autocast_dtype: th.dtype | None = None,
) -> Callable[[th.Tensor], th.Tensor]:
    """
    The planner objective at ``obs``: ``action_sequences -> evaluate_action_sequences(model, obs, action_sequences, ...)``.

    Binds the arguments now (no late binding of loop variables), for ``optimizer.optimize(trajectory_objective(...))``.
    The parameters are those of :func:`evaluate_action_sequences`.
    """

    def objective(action_sequences: th.Tensor) -> th.Tensor:
        return evaluate_action_sequences(
            model,
            obs,
            action_sequences,
            n_particles=n_particles,
            propagation=propagation,
            reward_fn=reward_fn,
            termination_fn=termination_fn,
            generator=generator,
            deterministic=deterministic,
            autocast_dtype=autocast_dtype,
        )

    return objective
