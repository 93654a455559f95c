"""Transition models and target-model estimators (paper Section 4)."""

from typing import Any

from sb3_mistransfer.models.base import ModelContext, ModelEstimator, SamplingModel, TransitionModel
from sb3_mistransfer.models.discrete import DiscreteModelEstimator
from sb3_mistransfer.models.gp import GPModelEstimator, GPSettings, GPTransitionModel
from sb3_mistransfer.models.ideal import CancellingModelEstimator, IdealModelEstimator
from sb3_mistransfer.models.known import make_task_model
from sb3_mistransfer.models.likelihoods import GaussianLikelihood, Likelihood, MinigolfLikelihood
from sb3_mistransfer.models.rkhs import RKHSModelEstimator

#: ``model_estimator`` names and their classes (``model_estimator_kwargs`` are the constructor arguments)
MODEL_ESTIMATORS: dict[str, type[ModelEstimator]] = {
    "ideal": IdealModelEstimator,
    "discrete": DiscreteModelEstimator,
    "gp": GPModelEstimator,
    "rkhs": RKHSModelEstimator,
}


def make_model_estimator(spec: str | ModelEstimator, kwargs: dict[str, Any] | None = None) -> ModelEstimator:
    """
    Resolve ``model_estimator`` (a name or a :class:`ModelEstimator` instance).

    :param spec: one of :data:`MODEL_ESTIMATORS` (case-insensitive) or an instance
    :param kwargs: constructor kwargs for a named estimator
    :return: a new estimator (an instance is returned as is)
    """
    if isinstance(spec, ModelEstimator):
        if kwargs:
            raise ValueError("model_estimator_kwargs cannot be combined with a model_estimator instance")
        return spec
    if not isinstance(spec, str):
        raise TypeError(f"model_estimator must be a name or a ModelEstimator instance, got {type(spec).__name__}")
    name = spec.lower()
    if name not in MODEL_ESTIMATORS:
        raise ValueError(f"unknown model_estimator {spec!r}; expected one of {sorted(MODEL_ESTIMATORS)} or a ModelEstimator")
    if kwargs is not None and not isinstance(kwargs, dict):
        raise TypeError(f"model_estimator_kwargs must be a dict, got {type(kwargs).__name__}")
    try:
        return MODEL_ESTIMATORS[name](**(kwargs or {}))
    except TypeError as error:
        raise ValueError(f"model_estimator_kwargs of {name!r}: {error}") from error


__all__ = [
    "MODEL_ESTIMATORS",
    "CancellingModelEstimator",
    "DiscreteModelEstimator",
    "GPModelEstimator",
    "GPSettings",
    "GPTransitionModel",
    "GaussianLikelihood",
    "IdealModelEstimator",
    "Likelihood",
    "MinigolfLikelihood",
    "ModelContext",
    "ModelEstimator",
    "RKHSModelEstimator",
    "SamplingModel",
    "TransitionModel",
    "make_model_estimator",
    "make_task_model",
]
