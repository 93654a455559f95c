"""Pure estimator functions on arrays: weights, gradients, control variates, ESS and batch sizes."""

from sb3_mistransfer.estimators.control_variates import (
    component_folds,
    cv_gradient,
    effective_folds,
    fit_residual_means,
    fit_shared_design_residual_means,
    pdcv_gradient,
)
from sb3_mistransfer.estimators.ess import (
    column_effective_sample_sizes,
    defensive_batch_size,
    effective_sample_size,
    per_decision_defensive_batch_size,
    per_decision_effective_sample_size,
    task_weight_statistics,
)
from sb3_mistransfer.estimators.gradients import (
    gpomdp_gradient,
    optimal_baseline,
    per_decision_gradient,
    reinforce_gradient,
    trajectory_gradient,
)
from sb3_mistransfer.estimators.weights import log_balance_weights, mixture_control_variates, weights_from_log

ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")
PER_DECISION_ESTIMATORS = ("PD-IS", "PD-MIS", "PDCV", "GPOMDP")
TRANSFER_ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV")
#: estimators without transfer: they use the last target batch only
NO_TRANSFER_ESTIMATORS = ("GPOMDP", "REINFORCE")
#: estimators with regression control variates (cross-fitting needs two trajectories per component)
CONTROL_VARIATE_ESTIMATORS = ("CV", "PDCV")

__all__ = [
    "CONTROL_VARIATE_ESTIMATORS",
    "ESTIMATORS",
    "NO_TRANSFER_ESTIMATORS",
    "PER_DECISION_ESTIMATORS",
    "TRANSFER_ESTIMATORS",
    "column_effective_sample_sizes",
    "component_folds",
    "cv_gradient",
    "defensive_batch_size",
    "effective_folds",
    "effective_sample_size",
    "fit_residual_means",
    "fit_shared_design_residual_means",
    "gpomdp_gradient",
    "log_balance_weights",
    "mixture_control_variates",
    "optimal_baseline",
    "pdcv_gradient",
    "per_decision_defensive_batch_size",
    "per_decision_effective_sample_size",
    "per_decision_gradient",
    "reinforce_gradient",
    "task_weight_statistics",
    "trajectory_gradient",
    "weights_from_log",
]
