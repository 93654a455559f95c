"""Names and checks of MISGPOMDP's hyper-parameters."""

from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th

from sb3_mistransfer.common.mixture_cache import CV_GROUPINGS
from sb3_mistransfer.estimators import ESTIMATORS, TRANSFER_ESTIMATORS
from sb3_mistransfer.models import make_model_estimator
from sb3_mistransfer.models.source_models import source_model_settings

if TYPE_CHECKING:
    from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP

OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {"sgd": th.optim.SGD, "adam": th.optim.Adam}
CV_FITS = ("crossfit", "insample")
BASELINES = ("loo", "insample", "none")
SOURCE_MODELS = ("known", "estimated")
_ESTIMATOR_ALIASES = {name.replace("-", ""): name for name in ESTIMATORS}


def normalize_estimator(name: str) -> str:
    """
    Canonical estimator name (case-insensitive; ``"pdmis"``, ``"pd_mis"`` and ``"PD-MIS"`` are the same).

    :param name: estimator name
    :return: one of :data:`sb3_mistransfer.estimators.ESTIMATORS`
    """
    if not isinstance(name, str):
        raise TypeError(f"estimator must be a string, got {type(name).__name__}")
    key = name.upper().replace("_", "").replace("-", "").replace(" ", "")
    if key not in _ESTIMATOR_ALIASES:
        raise ValueError(f"unknown estimator {name!r}; expected one of {ESTIMATORS}")
    return _ESTIMATOR_ALIASES[key]


def _positive_int(name: str, value: Any) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not np.isfinite(value)
        or value != int(value)
        or value < 1
    ):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _validate_source_models(model: "MISGPOMDP") -> None:
    if model.source_models not in SOURCE_MODELS:
        raise ValueError(f"unknown source_models {model.source_models!r}; expected one of {SOURCE_MODELS}")
    if model.source_model_kwargs is not None:
        if model.source_models != "estimated":
            raise ValueError("source_model_kwargs is only used with source_models='estimated'")
        if not isinstance(model.source_model_kwargs, dict):
            raise TypeError(f"source_model_kwargs must be a dict, got {type(model.source_model_kwargs).__name__}")
    if model.source_models == "estimated":
        source_model_settings(model.source_model_kwargs)


def validate_hyperparameters(model: "MISGPOMDP") -> None:
    """
    Check every hyper-parameter of ``model`` and normalise names in place (estimator, optimizer).

    :param model: the algorithm, before its model is set up
    """
    model.estimator = normalize_estimator(model.estimator)
    if not isinstance(model.optimizer, str) or model.optimizer.lower() not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {model.optimizer!r}; expected one of {sorted(OPTIMIZERS)}")
    model.optimizer = model.optimizer.lower()
    transfer = model.estimator in TRANSFER_ESTIMATORS
    if model.adaptive_batch is None:
        model.adaptive_batch = transfer
    if model.adaptive_batch and not transfer:
        raise ValueError(
            f"adaptive_batch=True needs importance weights; estimator {model.estimator} uses the last batch only "
            "(set batch_episodes instead)"
        )
    for name in ("n_min", "batch_episodes", "cv_folds"):
        setattr(model, name, _positive_int(name, getattr(model, name)))
    ess_min = model.ess_min
    numeric = isinstance(ess_min, int | float | np.number) and not isinstance(ess_min, bool)
    if not numeric or not np.isfinite(ess_min) or ess_min <= 0:
        raise ValueError(f"ess_min must be a positive number, got {model.ess_min!r}")
    if model.cv_fit not in CV_FITS:
        raise ValueError(f"unknown cv_fit {model.cv_fit!r}; expected one of {CV_FITS}")
    if model.cv_groups not in CV_GROUPINGS:
        raise ValueError(f"unknown cv_groups {model.cv_groups!r}; expected one of {CV_GROUPINGS}")
    if model.baseline not in BASELINES:
        raise ValueError(f"unknown baseline {model.baseline!r}; expected one of {BASELINES}")
    # Rejects unknown or unavailable names even when the estimator does not use a target model (GPOMDP).
    make_model_estimator(model.model_estimator, model.model_estimator_kwargs)
    _validate_source_models(model)
    if not 0.0 <= float(model.gamma) <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {model.gamma}")
    policy_kwargs = model.policy_kwargs or {}
    if "optimizer_class" in policy_kwargs and policy_kwargs["optimizer_class"] is not OPTIMIZERS[model.optimizer]:
        raise ValueError(
            "give the optimizer either as optimizer='sgd'|'adam' or as policy_kwargs['optimizer_class'], not both"
        )
