"""
One way to configure the dynamics model in every algorithm: ``model_kwargs`` (passed unchanged to
:class:`~sb3_mbrl.common.models.EnsembleDynamicsModel`, under its own names) and ``model_fit_kwargs`` (passed
unchanged to :func:`~sb3_mbrl.common.models.fit_dynamics_model`), as SB3 does with ``policy_kwargs``.

Each algorithm has its own defaults for both (``MBPO``: the MBPO paper's model; ``DynaDQN``: a small model for
classic-control tasks; ``PETS``: PETS's learning rate and fit length); a user's keys are merged over them, so
``model_kwargs=dict(n_members=5, n_elites=3)`` changes the ensemble size and keeps the rest. Unknown keys, keys the
algorithm sets itself (spaces, device, the reward and termination sources) and the former flat names are refused at
construction with one line that names the fix.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from sb3_mbrl.common.models.dynamics import EnsembleDynamicsModel
from sb3_mbrl.common.models.trainer import check_multi_step, check_recency_half_life, fit_dynamics_model

# the data (with its episode structure), the logger and the generator are the caller's: not settings
_FIT_DATA_ARGS = (
    "model", "obs", "actions", "next_obs", "rewards", "terminations", "logger", "generator", "successors",
)
_FIT_SIGNATURE_DEFAULTS: dict[str, Any] = {
    name: p.default for name, p in inspect.signature(fit_dynamics_model).parameters.items()
    if p.default is not inspect.Parameter.empty
}

MODEL_KWARGS_KEYS: tuple[str, ...] = tuple(
    name for name in inspect.signature(EnsembleDynamicsModel.__init__).parameters if name != "self"
)
MODEL_FIT_KWARGS_KEYS: tuple[str, ...] = tuple(
    name for name in inspect.signature(fit_dynamics_model).parameters if name not in _FIT_DATA_ARGS
)

MODEL_SIGNATURE_DEFAULTS: dict[str, Any] = {
    name: p.default for name, p in inspect.signature(EnsembleDynamicsModel.__init__).parameters.items()
    if p.default is not inspect.Parameter.empty
}

# names used before model_kwargs / model_fit_kwargs existed (and by PETS/MBPO papers' configs): where they go now
FORMER_NAMES: dict[str, str] = {
    "ensemble_size": "model_kwargs=dict(n_members=...)",
    "n_elites": "model_kwargs=dict(n_elites=...)",
    "model_hidden_sizes": "model_kwargs=dict(hidden_sizes=...)",
    "model_activation": "model_kwargs=dict(activation=...)",
    "model_learning_rate": "model_kwargs=dict(learning_rate=...)",
    "model_weight_decays": "model_kwargs=dict(weight_decays=...)",
    "termination_pos_weight": "model_kwargs=dict(termination_pos_weight=...)",
    "model_obs_preprocess": "model_kwargs=dict(obs_preprocess=...)",
    "model_batch_size": "model_fit_kwargs=dict(batch_size=...)",
    "model_holdout_ratio": "model_fit_kwargs=dict(holdout_ratio=...)",
    "model_patience": "model_fit_kwargs=dict(patience=...)",
    "model_max_epochs": "model_fit_kwargs=dict(max_epochs=...)",
    "model_max_steps": "model_fit_kwargs=dict(max_steps=...)",
    "model_max_time_s": "model_fit_kwargs=dict(max_time_s=...)",
}


def _check_keys(
    owner: str, argument: str, given: Mapping[str, Any], allowed: tuple[str, ...], reserved: Mapping[str, str]
) -> None:
    if not isinstance(given, Mapping):
        raise TypeError(f"{owner}: {argument} must be a dict, got {type(given).__name__}")
    for key in given:
        if key in reserved:
            raise ValueError(f"{owner}: {argument} must not set {key!r}: {reserved[key]}")
        if key not in allowed:
            hint = f" (did you mean {FORMER_NAMES[key]}?)" if key in FORMER_NAMES else ""
            valid = ", ".join(k for k in allowed if k not in reserved)
            raise ValueError(f"{owner}: unknown {argument} key {key!r}{hint}; valid keys: {valid}")


def resolve_model_kwargs(
    owner: str,
    model_kwargs: Mapping[str, Any] | None,
    defaults: Mapping[str, Any],
    reserved: Mapping[str, str],
) -> dict[str, Any]:
    """
    The user's ``model_kwargs`` merged over the algorithm's defaults, checked.

    :param owner: the algorithm's name (for error messages)
    :param model_kwargs: the user's keyword arguments of :class:`EnsembleDynamicsModel` (or None)
    :param defaults: the algorithm's defaults for them
    :param reserved: keys the algorithm sets itself, each with the fix to name when a user sets it
    :return: the merged keyword arguments
    """
    _check_keys(owner, "model_kwargs", model_kwargs or {}, MODEL_KWARGS_KEYS, reserved)
    merged = {**defaults, **(model_kwargs or {})}
    if "hidden_sizes" in merged:
        merged["hidden_sizes"] = tuple(merged["hidden_sizes"])
    n_members = merged.get("n_members", MODEL_SIGNATURE_DEFAULTS["n_members"])
    n_elites = merged.get("n_elites", MODEL_SIGNATURE_DEFAULTS["n_elites"])
    if not 1 <= n_elites <= n_members:
        raise ValueError(f"{owner}: model_kwargs n_elites must be in [1, n_members={n_members}], got {n_elites}")
    n_components = merged.get("n_components", MODEL_SIGNATURE_DEFAULTS["n_components"])
    probabilistic = merged.get("probabilistic", MODEL_SIGNATURE_DEFAULTS["probabilistic"])
    if isinstance(n_components, int) and n_components > 1 and not probabilistic:
        source = "" if "probabilistic" in (model_kwargs or {}) else f" ({owner}'s default model is deterministic)"
        raise ValueError(
            f"{owner}: model_kwargs n_components={n_components} (a Gaussian mixture head) needs probabilistic=True"
            f"{source}: pass model_kwargs=dict(probabilistic=True, n_components={n_components}, ...)"
        )
    return merged


def resolve_model_fit_kwargs(
    owner: str, model_fit_kwargs: Mapping[str, Any] | None, defaults: Mapping[str, Any]
) -> dict[str, Any]:
    """
    The user's ``model_fit_kwargs`` merged over the algorithm's defaults, checked.

    :param owner: the algorithm's name (for error messages)
    :param model_fit_kwargs: the user's keyword arguments of :func:`fit_dynamics_model` (or None)
    :param defaults: the algorithm's defaults for them
    :return: the merged keyword arguments
    """
    reserved = {key: "the algorithm passes it" for key in _FIT_DATA_ARGS}
    _check_keys(owner, "model_fit_kwargs", model_fit_kwargs or {}, MODEL_FIT_KWARGS_KEYS, reserved)
    merged = {**defaults, **(model_fit_kwargs or {})}
    try:  # refused here, at construction, rather than at the first fit
        check_multi_step(
            merged.get("multi_step", _FIT_SIGNATURE_DEFAULTS["multi_step"]),
            merged.get("multi_step_discount", _FIT_SIGNATURE_DEFAULTS["multi_step_discount"]),
        )
        check_recency_half_life(merged.get("recency_half_life", _FIT_SIGNATURE_DEFAULTS["recency_half_life"]))
    except ValueError as err:
        raise ValueError(f"{owner}: model_fit_kwargs {err}") from None
    return merged


# keys of model_kwargs that the off-policy algorithms (MBPO, DynaDQN) set themselves
OFF_POLICY_RESERVED: dict[str, str] = {
    "observation_space": "the algorithm takes it from the env",
    "action_space": "the algorithm takes it from the env",
    "device": "use the algorithm's device argument",
    "learn_termination": "use the algorithm's learn_termination argument",
    "termination_fn": "use the algorithm's termination_fn argument",
    "reward_fn": "use the algorithm's reward_fn argument",
    "actions_rescaled": "the algorithm sets it (SB3's off-policy agents store Box actions rescaled to [-1, 1])",
}


def with_history_layout(model_kwargs: dict[str, Any], user_kwargs: Mapping[str, Any] | None, env: Any) -> dict[str, Any]:
    """
    The model settings with the history window of the env, when its observations are a
    :class:`~sb3_mbrl.common.envs.HistoryObservation` window and the user did not set ``history_length``: the model
    then predicts the newest frame and shifts the window (``EnsembleDynamicsModel(history_length=k)``) instead of
    predicting every frame. ``model_kwargs=dict(history_length=1)`` keeps the one-step model of the whole window.
    """
    from sb3_mbrl.common.envs.wrappers import history_layout  # the envs package imports the models: not at import time

    if env is None or "history_length" in (user_kwargs or {}):
        return model_kwargs
    layout = history_layout(env)
    if layout is None:
        return model_kwargs
    return {**model_kwargs, "history_length": layout[0], "history_actions": layout[1]}

