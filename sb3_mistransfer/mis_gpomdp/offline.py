"""
Several optimizer steps per target batch on all stored data ("offline steps"), with a stopping rule computed from
the stored data only.

Every stored trajectory keeps its behaviour mixture density, so the MIS estimates of the gradient and of the return
can be evaluated at any parameters without new episodes; within a batch only the current policy's densities and
the control-variate fits change. After each target batch the learner takes up to ``K`` steps, each re-estimating
the gradient with the chosen estimator at the current parameters:

- ``offline_steps=K`` (an integer): the first step is the usual one; every further step is undone, and the batch
  ends, when the effective sample size at the candidate parameters (per-decision: the minimum over t) falls below
  ``ess_min``.
- ``offline_steps="auto"``: every step, the first included, is a line search along the optimizer's proposed step
  ``d`` on a trust bound in the spirit of POIS (Metelli et al., NeurIPS 2018),
  ``B(theta) = J_hat(theta) - penalty * sd(R) * sqrt(d_2(theta) / N)``: the importance-weighted return estimate
  minus the standard error that the exponentiated 2-Rényi divergence ``d_2`` from the behaviour mixture predicts
  for it with ``N`` trajectories (:class:`TrustBound`). ``d_2`` is
  computed from the policies themselves (closed form per stored state, multiplied along each trajectory and
  bounded over the mixture's components: :func:`~sb3_mistransfer.estimators.divergence.mixture_log_renyi2`), not
  from the weights, whose sample statistics look fine exactly where they are least reliable. The search tries
  ``theta + eta d`` for ``eta`` on the grid ``4^-3 .. 4^3`` (``max_evaluations`` = 7 candidates), then on the
  same grid of negative ``eta`` if none improves the bound (near an optimum the sign of an estimated gradient is
  noise), and keeps the best; from the second step on, candidates below the ESS floor do not count. If none
  improves, the step is undone and the batch ends; at most ``max_steps`` steps per batch.

Each step costs about the estimator part of one iteration (the policy's prefix densities on the stored states, the
estimates) plus, for ``"auto"``, the candidates of the line search; the mixture caches are never rebuilt.
"""

import copy
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch as th
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from sb3_mistransfer.estimators import CONTROL_VARIATE_ESTIMATORS
from sb3_mistransfer.estimators.control_variates import drop_dependent_column
from sb3_mistransfer.estimators.divergence import mixture_log_renyi2
from sb3_mistransfer.mis_gpomdp.estimation import (
    estimate_gradient,
    importance_weights,
    log_importance_weights_many,
)

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer
    from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP

OfflineSteps = int | Literal["auto"]
#: steps per batch at most with ``offline_steps="auto"``
AUTO_MAX_STEPS = 10
#: penalty coefficient of the trust bound (``offline_kwargs["penalty"]``)
DEFAULT_PENALTY = 0.1
#: candidates per line search at most (``offline_kwargs["max_evaluations"]``)
DEFAULT_MAX_EVALUATIONS = 7
_OFFLINE_KEYS = ("max_steps", "penalty", "max_evaluations")


@dataclass(frozen=True)
class OfflineSettings:
    """
    Validated offline-step settings.

    :param steps: an integer ``K >= 1`` (1: one step per batch, the paper's algorithm) or ``"auto"``
    :param max_steps: steps per batch at most (``K``, or :data:`AUTO_MAX_STEPS` for ``"auto"``)
    :param penalty: coefficient of the trust bound's penalty (``"auto"``)
    :param max_evaluations: candidates per line search at most (``"auto"``)
    """

    steps: OfflineSteps = 1
    max_steps: int = 1
    penalty: float = DEFAULT_PENALTY
    max_evaluations: int = DEFAULT_MAX_EVALUATIONS

    @property
    def automatic(self) -> bool:
        return self.steps == "auto"


def offline_settings(steps: Any, kwargs: dict[str, Any] | None) -> OfflineSettings:
    """
    :param steps: ``offline_steps``: an integer >= 1 or ``"auto"``
    :param kwargs: ``offline_kwargs``: ``max_steps``, ``penalty``, ``max_evaluations`` (``"auto"`` only)
    :return: the settings
    """
    automatic = isinstance(steps, str) and steps == "auto"
    if not automatic and (isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1):
        raise ValueError(f"offline_steps must be a positive integer or 'auto', got {steps!r}")
    options = dict(kwargs or {})
    unknown = set(options) - set(_OFFLINE_KEYS)
    if unknown:
        raise ValueError(f"unknown offline_kwargs {sorted(unknown)}; expected a subset of {list(_OFFLINE_KEYS)}")
    if options and not automatic:
        raise ValueError("offline_kwargs configure offline_steps='auto' (an integer offline_steps takes none)")
    max_steps = options.get("max_steps", AUTO_MAX_STEPS if automatic else int(steps))
    evaluations = options.get("max_evaluations", DEFAULT_MAX_EVALUATIONS)
    for name, value in (("max_steps", max_steps), ("max_evaluations", evaluations)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"offline_kwargs['{name}'] must be a positive integer, got {value!r}")
    penalty = options.get("penalty", DEFAULT_PENALTY)
    if isinstance(penalty, bool) or not isinstance(penalty, int | float) or not np.isfinite(penalty) or penalty < 0:
        raise ValueError(f"offline_kwargs['penalty'] must be a finite number >= 0, got {penalty!r}")
    return OfflineSettings("auto" if automatic else int(steps), int(max_steps), float(penalty), int(evaluations))


@dataclass
class OfflineStep:
    """
    One step of the inner loop, as decided from the stored data.

    :param theta: the parameters the gradient was estimated at
    :param gradient: that gradient (the chosen estimator at ``theta``)
    :param ess: the ESS at ``theta``
    :param accepted: whether the step was kept (else it was undone and the batch ended)
    :param step_scale: ``eta``, the multiple of the optimizer's proposed step that was kept (``"auto"``)
    :param bound: the trust bound at ``theta`` (``"auto"``)
    :param candidate: the parameters the step led to (kept when ``accepted``); for a rejected ``"auto"`` step, the
        optimizer's proposal
    """

    theta: np.ndarray
    gradient: np.ndarray
    ess: float
    accepted: bool
    step_scale: float = 1.0
    bound: float = float("nan")
    candidate: np.ndarray | None = None


@dataclass
class OfflineTrace:
    """
    What the inner loop of the last batch did.

    :param steps: every step tried, in order
    :param stop: why it ended: ``"cap"`` (``max_steps`` taken), ``"ess"`` (the ESS floor) or ``"bound"`` (no
        candidate improved the trust bound)
    :param first_weights: the weights at the parameters the batch was collected with (the usual statistics)
    """

    steps: list[OfflineStep] = field(default_factory=list)
    stop: str = "cap"
    first_weights: np.ndarray | None = None

    @property
    def n_accepted(self) -> int:
        return sum(step.accepted for step in self.steps)


class TrustBound:
    """
    ``B(theta) = J_hat(theta) - penalty * sd(R) * sqrt(d_2(theta) / N)`` on the stored data (fixed during a batch),
    evaluated for several parameter vectors at once.

    ``J_hat`` is the importance-weighted return estimate of the estimator's weights (per-decision or not); for CV
    and PDCV with its control variates, the mixture components and ``w - 1`` (whose mean is exactly 1 under the
    mixture), fitted in sample: the mixture columns are fixed during a batch, so every candidate's regression is a
    projection on their span computed once (Frisch-Waugh-Lovell), and the in-sample fit's small bias does not
    matter for comparing candidates on the same data. ``sd(R)`` is the standard deviation of the stored discounted
    returns.
    ``sd(R) * sqrt(d_2 / N)`` is the standard error an importance-sampling estimate from ``N`` trajectories with
    second moment ``d_2`` of its weights would have, so ``penalty = 1`` subtracts one predicted standard error.

    :param model: the learner (its buffer, estimator and policy)
    :param penalty: the penalty coefficient
    """

    def __init__(self, model: "MISGPOMDP", penalty: float) -> None:
        buffer = model._require_data()
        self.model = model
        self.buffer = buffer
        self.penalty = penalty
        self.n = len(buffer)
        self.discounted = buffer.discounted_rewards()
        # the spread of the returns of the policy the data were just collected with: the scale of what the estimate
        # weights near it (the spread of every stored return counts the worst source policies)
        latest = buffer.rows_of(buffer.last_target_component())
        self.return_spread = float(np.std(self.discounted[latest].sum(axis=1)))
        # Each stored step under its own behaviour policy (a Gaussian's mean and log-std, a categorical's
        # log-probabilities), computed once per batch.
        family = model.policy.density_family()
        width = family.distributions(model.policy.get_params(), buffer.observations[:1, :1]).shape[-1]
        self.behaviour_distributions = np.zeros((self.n, buffer.horizon, 1, width))
        for comp in buffer.components:
            rows = comp.rows
            self.behaviour_distributions[rows, :, 0] = comp.family.distributions(comp.params, buffer.observations[rows])
        self.mask = buffer.mask
        self.component = buffer.component
        self.alpha = buffer.component_sizes / self.n
        self.settings = model.estimator_settings
        self.basis = self._control_variate_basis() if self.settings.name in CONTROL_VARIATE_ESTIMATORS else None

    def _control_variate_basis(self) -> np.ndarray:
        """``(T', N, K)`` orthonormal bases of the mixture control variates' span at each regressed time step."""
        psi, alpha_groups = self.buffer.control_variates()
        psi = drop_dependent_column(psi if self.settings.per_decision else psi[:, -1:], alpha_groups)
        columns = psi.transpose(1, 0, 2)  # (T', N, K)
        if columns.shape[2] == 0:
            return columns
        left, singular, _ = np.linalg.svd(columns, full_matrices=False)
        # directions carrying no usable regressor (rank deficiency) are dropped, as the estimators' solver does
        keep = singular > 1e-10 * np.maximum(singular[:, :1], np.finfo(float).tiny)
        return np.ascontiguousarray(left * keep[:, None, :])

    def _estimates(self, weights: np.ndarray) -> np.ndarray:
        """``(m,)`` return estimates of ``(N, T, m)`` candidate weights (with control variates for CV and PDCV)"""
        if self.settings.per_decision:
            targets, weights_t = weights * self.discounted[:, :, None], weights
        else:
            targets = (weights[:, -1] * self.discounted.sum(axis=1)[:, None])[:, None, :]
            weights_t = weights[:, -1:]
        if self.basis is None:
            return targets.sum(axis=1).mean(axis=0)
        excess = weights_t - 1.0
        basis, basis_t = self.basis, self.basis.transpose(0, 2, 1)

        def residualize(values: np.ndarray) -> np.ndarray:  # (N, T', m) minus the projection on the mixture span
            by_time = np.ascontiguousarray(values.transpose(1, 0, 2))  # (T', N, m)
            return (by_time - basis @ (basis_t @ by_time)).transpose(1, 0, 2)

        y, z = residualize(targets), residualize(excess)
        scale = np.sum(z * z, axis=0)
        # w - 1 inside the mixture span (a candidate equal to a behaviour of the target task) adds no regressor
        usable = scale > 1e-20 * np.sum(excess * excess, axis=0)
        beta = np.divide(np.sum(z * y, axis=0), scale, out=np.zeros_like(scale), where=usable)
        return (y - beta[None] * z).sum(axis=1).mean(axis=0)

    def log_divergences(self, distributions: np.ndarray) -> np.ndarray:
        """
        :param distributions: ``(N, T, m, k)`` the candidates' action distributions on the stored states
        :return: ``(m,)`` ``log d_2`` bounds from each candidate to the behaviour mixture
        """
        per_step = self.model.policy.density_family().log_renyi2(distributions, self.behaviour_distributions)
        per_trajectory = np.sum(np.where(self.mask[:, :, None], per_step, 0.0), axis=1)  # (N, m)
        return np.asarray(mixture_log_renyi2(per_trajectory, self.component, self.alpha))

    def evaluate(self, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param thetas: ``(m, d)`` parameter vectors of the current policy family
        :return: the bound at each (``-inf`` where the weights overflow) and the ``(n, T, m)`` weights
        """
        family = self.model.policy.density_family()
        # (N, T, m, k), shared by the densities and the divergences
        distributions = family.distributions_many(thetas, self.buffer.observations)
        log_probs = family.log_prob_of(distributions, self.buffer.actions)
        log_weights = log_importance_weights_many(self.settings, self.buffer, log_probs)
        valid = np.all(log_weights <= 700.0, axis=(0, 1)) & ~np.any(np.isnan(log_weights), axis=(0, 1))
        weights = np.exp(np.where(valid, log_weights, -np.inf))
        estimate = self._estimates(weights)
        log_error = 0.5 * (self.log_divergences(distributions) - np.log(self.n))
        bound = estimate - self.penalty * self.return_spread * np.exp(np.minimum(log_error, 700.0))
        return np.where(valid, bound, -np.inf), weights

    @property
    def tolerance(self) -> float:
        """The smallest improvement of the bound worth a step (a thousandth of the return's standard-error scale)."""
        return 1e-3 * self.return_spread / np.sqrt(self.n)


class InnerLoop:
    """
    The offline steps of one batch (see the module docstring).

    :param model: the learner, after the batch was stored
    :param settings: the offline-step settings
    """

    def __init__(self, model: "MISGPOMDP", settings: OfflineSettings) -> None:
        self.model = model
        self.settings = settings
        self.policy = model.policy
        self.optimizer = model.policy.optimizer
        self.buffer: TrajectoryBuffer = model._require_data()

    # -- the policy's parameters as one vector ------------------------------------------------------------------

    def _vector(self) -> th.Tensor:
        return parameters_to_vector(self.policy.parameters()).detach().clone()

    def _set_vector(self, vector: th.Tensor) -> None:
        with th.no_grad():
            vector_to_parameters(vector, self.policy.parameters())

    def weights(self) -> np.ndarray:
        """:return: the estimator's weights at the current parameters"""
        model = self.model
        return importance_weights(
            model.estimator_settings, self.buffer, self.policy.density_family(), self.policy.get_params()
        )

    def gradient(self, weights: np.ndarray) -> np.ndarray:
        """:return: the estimator's gradient at the current parameters (checked finite)"""
        model = self.model
        gradient = estimate_gradient(
            model.estimator_settings, self.buffer, weights, self.policy.density_family(), self.policy.get_params()
        )
        if not np.all(np.isfinite(gradient)):
            raise ValueError(f"the {model.estimator} gradient is not finite ({gradient}); check the data and the step size")
        return gradient

    def _propose(self, gradient: np.ndarray) -> None:
        self.optimizer.zero_grad()
        self.policy.set_gradient(gradient)
        self.optimizer.step()

    def run(self) -> OfflineTrace:
        """Take the batch's steps; the policy ends at the last accepted parameters."""
        settings, model = self.settings, self.model
        trace = OfflineTrace()
        weights = self.weights()
        trace.first_weights = weights
        bound = TrustBound(model, settings.penalty) if settings.automatic else None
        value = float(bound.evaluate(self.policy.get_params()[None])[0][0]) if bound is not None else float("nan")
        for k in range(settings.max_steps):
            ess = model._ess(weights)
            if bound is None and k > 0 and ess < model.ess_min:
                trace.stop = "ess"  # only after the usual first step: every later candidate was checked
                return trace
            step = OfflineStep(self.policy.get_params(), self.gradient(weights), ess, accepted=True, bound=value)
            trace.steps.append(step)
            start, state = self._vector(), copy.deepcopy(self.optimizer.state_dict())
            self._propose(step.gradient)
            step.candidate = self.policy.get_params()
            if bound is not None:
                # the first step of a batch is the usual one, searched on the bound only (as for an integer
                # offline_steps, the ESS floor applies from the second step on)
                floor = model.ess_min if k > 0 else 0.0
                searched = self._line_search(bound, start, self._vector() - start, value, floor)
                if searched is not None:
                    step.step_scale, value, weights = searched
                    step.candidate = self.policy.get_params()
                    continue
                trace.stop = "bound"
            elif k == 0:  # the usual step
                if settings.max_steps > 1:
                    weights = self.weights()
                continue
            else:
                weights = self.weights()
                if model._ess(weights) >= model.ess_min:
                    continue
                trace.stop = "ess"
            step.accepted = False
            self._set_vector(start)
            self.optimizer.load_state_dict(state)
            return trace
        trace.stop = "cap"
        return trace

    def _line_search(
        self, bound: TrustBound, start: th.Tensor, direction: th.Tensor, base: float, floor: float
    ) -> tuple[float, float, np.ndarray] | None:
        """
        The best of ``start + eta * direction`` on the trust bound, ``eta`` on the grid ``4^-m .. 4^m`` around the
        optimizer's proposal (``2 m + 1 = max_evaluations`` candidates, evaluated at once), then on ``-4^-m ..
        -4^m`` if none of them beats ``base``: the proposal's scale may be off by orders of magnitude either way (a
        tiny or a diverging step size), the grid is not, and near an optimum the estimated gradient's sign is noise.
        Candidates below the ESS ``floor`` (or whose weights overflow) do not count, nor improvements smaller than
        :attr:`TrustBound.tolerance`. Leaves the policy at the best candidate when it beats ``base``.

        :return: ``(eta, bound, weights)`` of the best candidate, or None when none beats ``base``
        """
        half = (self.settings.max_evaluations - 1) // 2
        grid = 4.0 ** np.arange(-half, half + 1)
        for etas in (grid, -grid):
            candidates = start.numpy()[None, :] + etas[:, None] * direction.numpy()[None, :]
            values, weights = bound.evaluate(candidates)
            # the ESS floor, checked from the best candidate down (the ESS costs as much as the bound)
            for best in np.argsort(-values):
                if not values[best] > base + bound.tolerance:
                    break
                if self.model._ess(weights[:, :, best]) >= floor:
                    self._set_vector(start + float(etas[best]) * direction)
                    return float(etas[best]), float(values[best]), np.ascontiguousarray(weights[:, :, best])
        self._set_vector(start)
        return None


__all__ = [
    "AUTO_MAX_STEPS",
    "DEFAULT_MAX_EVALUATIONS",
    "DEFAULT_PENALTY",
    "InnerLoop",
    "OfflineSettings",
    "OfflineStep",
    "OfflineSteps",
    "OfflineTrace",
    "TrustBound",
    "offline_settings",
]
