"""Ensemble dynamics models: layers, normalisation, the model and its trainer."""

from sb3_mbrl.common.models.dynamics import (
    PROPAGATIONS,
    EnsembleDynamicsModel,
    ModelPredictionError,
    ModelSample,
)
from sb3_mbrl.common.models.ensemble import EnsembleLinear, EnsembleMLP
from sb3_mbrl.common.models.normalizer import Normalizer
from sb3_mbrl.common.models.trainer import ModelFitError, fit_dynamics_model, successors_from_dones

__all__ = [
    "PROPAGATIONS",
    "EnsembleDynamicsModel",
    "EnsembleLinear",
    "EnsembleMLP",
    "ModelFitError",
    "ModelPredictionError",
    "ModelSample",
    "Normalizer",
    "fit_dynamics_model",
    "successors_from_dones",
]
