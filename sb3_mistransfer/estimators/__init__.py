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
from sb3_mistransfer.estimators.table import ESTIMATOR_SPECS, EstimatorSpec, estimator_spec
from sb3_mistransfer.estimators.weights import log_balance_weights, mixture_control_variates, weights_from_log

# Views of the estimator table (kept for the public imports of these names).
ESTIMATORS = tuple(ESTIMATOR_SPECS)
PER_DECISION_ESTIMATORS = tuple(name for name, spec in ESTIMATOR_SPECS.items() if spec.per_decision)
TRANSFER_ESTIMATORS = tuple(name for name, spec in ESTIMATOR_SPECS.items() if spec.transfer)
#: estimators without transfer: they use the last target batch only
NO_TRANSFER_ESTIMATORS = tuple(name for name, spec in ESTIMATOR_SPECS.items() if not spec.transfer)
#: estimators with regression control variates (cross-fitting needs two trajectories per component)
CONTROL_VARIATE_ESTIMATORS = tuple(name for name, spec in ESTIMATOR_SPECS.items() if spec.control_variates)

__all__ = [
    "CONTROL_VARIATE_ESTIMATORS",
    "ESTIMATORS",
    "ESTIMATOR_SPECS",
    "NO_TRANSFER_ESTIMATORS",
    "PER_DECISION_ESTIMATORS",
    "TRANSFER_ESTIMATORS",
    "EstimatorSpec",
    "column_effective_sample_sizes",
    "component_folds",
    "cv_gradient",
    "defensive_batch_size",
    "effective_folds",
    "effective_sample_size",
    "estimator_spec",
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
