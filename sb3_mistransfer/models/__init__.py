"""Transition models and target-model estimators."""

from typing import Any

from sb3_mistransfer.models.base import ModelEstimator, TransitionModel
from sb3_mistransfer.models.ideal import CancellingModelEstimator, IdealModelEstimator
from sb3_mistransfer.models.known import make_task_model

MODEL_ESTIMATORS: dict[str, type[ModelEstimator]] = {"ideal": IdealModelEstimator}
PLANNED_MODEL_ESTIMATORS = ("discrete", "gp", "rkhs")


def make_model_estimator(spec: str | ModelEstimator, kwargs: dict[str, Any] | None = None) -> ModelEstimator:
    """
    Resolve ``model_estimator`` (a name or a :class:`ModelEstimator` instance).

    :param spec: ``"ideal"`` or an instance
    :param kwargs: constructor kwargs for a named estimator
    :return: the estimator
    """
    if isinstance(spec, ModelEstimator):
        if kwargs:
            raise ValueError("model_estimator_kwargs cannot be combined with a model_estimator instance")
        return spec
    if not isinstance(spec, str):
        raise TypeError(f"model_estimator must be a name or a ModelEstimator instance, got {type(spec).__name__}")
    name = spec.lower()
    if name in MODEL_ESTIMATORS:
        return MODEL_ESTIMATORS[name](**(kwargs or {}))
    if name in PLANNED_MODEL_ESTIMATORS:
        raise ValueError(
            f"model_estimator={spec!r} is not available in this version; use 'ideal' or pass a ModelEstimator instance"
        )
    raise ValueError(f"unknown model_estimator {spec!r}; expected one of {sorted(MODEL_ESTIMATORS)} or a ModelEstimator")


__all__ = [
    "MODEL_ESTIMATORS",
    "CancellingModelEstimator",
    "IdealModelEstimator",
    "ModelEstimator",
    "TransitionModel",
    "make_model_estimator",
    "make_task_model",
]
