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

from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.common.validation import positive_int
from sb3_mistransfer.estimators.divergence import mixture_log_renyi2
from sb3_mistransfer.mis_gpomdp.estimation import (
    Estimation,
    EstimatorSettings,
    StoredData,
    log_importance_weights_many,
    weights_ess,
)

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer
    from sb3_mistransfer.mis_gpomdp.policies import DensityPolicy

OfflineSteps = int | Literal["auto"]
#: steps per batch at most with ``offline_steps="auto"``
AUTO_MAX_STEPS = 10
#: penalty coefficient of the trust bound (``offline_kwargs["penalty"]``)
DEFAULT_PENALTY = 0.1
#: candidates per line search at most (``offline_kwargs["max_evaluations"]``)
DEFAULT_MAX_EVALUATIONS = 7
#: the trust bound's return scale is at least this fraction of the spread of every stored return (the spread of
#: the last batch's returns otherwise; see :class:`TrustBound`)
SPREAD_FLOOR = 0.1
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
    default_steps = AUTO_MAX_STEPS if automatic else int(steps)
    max_steps = positive_int("offline_kwargs['max_steps']", options.get("max_steps", default_steps))
    evaluations = positive_int("offline_kwargs['max_evaluations']", options.get("max_evaluations", DEFAULT_MAX_EVALUATIONS))
    penalty = options.get("penalty", DEFAULT_PENALTY)
    if isinstance(penalty, bool) or not isinstance(penalty, int | float) or not np.isfinite(penalty) or penalty < 0:
        raise ValueError(f"offline_kwargs['penalty'] must be a finite number >= 0, got {penalty!r}")
    assert max_steps is not None and evaluations is not None
    return OfflineSettings("auto" if automatic else int(steps), max_steps, float(penalty), evaluations)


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
    :param expected_return: the estimator's return estimate at ``theta`` and its standard error (None when the
        inner loop was asked not to compute it: nobody logs it)
    """

    theta: np.ndarray
    gradient: np.ndarray
    ess: float
    accepted: bool
    step_scale: float = 1.0
    bound: float = float("nan")
    candidate: np.ndarray | None = None
    expected_return: tuple[float, float] | None = None


@dataclass
class OfflineTrace:
    """
    What the inner loop of the last batch did.

    :param steps: every step tried, in order
    :param stop: why it ended: ``"cap"`` (``max_steps`` taken), ``"ess"`` (the ESS floor) or ``"bound"`` (no
        candidate improved the trust bound)
    :param first_weights: the weights at the parameters the batch was collected with (the usual statistics)
    :param final_theta: the parameters the policy ends at (the last accepted candidate)
    :param final_log_std: the policy's log-std after the steps (None unless it is learned)
    """

    steps: list[OfflineStep] = field(default_factory=list)
    stop: str = "cap"
    first_weights: np.ndarray | None = None
    final_theta: np.ndarray | None = None
    final_log_std: np.ndarray | None = None

    @property
    def n_accepted(self) -> int:
        return sum(step.accepted for step in self.steps)


class TrustBound:
    """
    ``B(theta) = J_hat(theta) - penalty * sd(R) * sqrt(d_2(theta) / N)`` on the stored data (fixed during a batch),
    evaluated for several parameter vectors at once.

    ``J_hat`` is the importance-weighted return estimate of the estimator's weights (per-decision or not); for CV
    and PDCV with its control variates, the mixture components and ``w - 1`` (whose mean is exactly 1 under the
    mixture), fitted in sample: the mixture columns are fixed during a batch, so every candidate's regression uses
    the in-sample projection on their span of :meth:`StoredData.projection` (the one the in-sample gradient and
    return estimate use), and the in-sample fit's small bias does not matter for comparing candidates on the same
    data. ``sd(R)`` is the standard deviation of the discounted returns of the last batch, but at least
    :data:`SPREAD_FLOOR` times that of every stored trajectory: the last batch's returns may all be equal (minigolf
    from ``theta = 0``), and without a floor the penalty would vanish with them, so that a candidate whose weights
    vanish on every stored trajectory -- estimate ~0, the best return of an env with negative rewards -- would win
    the line search however far it lies from the data.
    ``sd(R) * sqrt(d_2 / N)`` is the standard error an importance-sampling estimate from ``N`` trajectories with
    second moment ``d_2`` of its weights would have, so ``penalty = 1`` subtracts one predicted standard error.

    :param data: the estimator's shared data on the buffer (a transfer estimator: every stored trajectory)
    :param family: the current policy's density family (its parameters vary, its kind and std do not)
    :param theta: the current parameters (the first candidate)
    :param penalty: the penalty coefficient
    """

    def __init__(self, data: StoredData, family: PolicyDensity, theta: np.ndarray, penalty: float) -> None:
        buffer = data.buffer
        self.data, self.buffer, self.family = data, buffer, family
        self.settings = data.settings
        self.penalty = penalty
        self.n = len(buffer)
        self.discounted = data.discounted
        # the spread of the returns of the policy the data were just collected with: the scale of what the estimate
        # weights near it (the spread of every stored return counts the worst source policies) -- floored at a
        # fraction of the spread of every stored return: a batch whose returns are all equal (minigolf from theta =
        # 0: twenty short putts, -20, every episode) says nothing about the returns a candidate may have, and a zero
        # scale would remove the penalty, leaving the bare estimate, which is ~0 -- the best return of an env with
        # negative rewards -- wherever the candidate's weights vanish on all the stored data
        totals = self.discounted.sum(axis=1)
        latest = buffer.rows_of(buffer.last_target_component())
        self.latest_spread = float(np.std(totals[latest]))
        self.stored_spread = float(np.std(totals))
        self.return_spread = max(self.latest_spread, SPREAD_FLOOR * self.stored_spread)
        # Each stored step under its own behaviour policy (a Gaussian's mean and log-std, a categorical's
        # log-probabilities), computed once per batch.
        width = family.distributions(theta, buffer.observations[:1, :1]).shape[-1]
        self.behaviour_distributions = np.zeros((self.n, buffer.horizon, 1, width))
        for comp in buffer.components:
            rows = comp.rows
            self.behaviour_distributions[rows, :, 0] = comp.family.distributions(comp.params, buffer.observations[rows])
        self.mask = buffer.mask
        self.component = buffer.component
        self.alpha = buffer.component_sizes / self.n
        self.projection = data.projection("insample") if self.settings.spec.control_variates else None

    def _estimates(self, weights: np.ndarray) -> np.ndarray:
        """``(m,)`` return estimates of ``(N, T, m)`` candidate weights (with control variates for CV and PDCV)"""
        weights = weights[:, : self.data.steps]  # the steps that carry data (StoredData.steps)
        weights_t = weights if self.settings.per_decision else weights[:, -1:]
        if self.projection is None:
            if self.settings.per_decision:
                return (weights * self.discounted[:, :, None]).sum(axis=1).mean(axis=0)
            return (weights[:, -1] * self.discounted.sum(axis=1)[:, None]).mean(axis=0)
        # problems (t, candidate): y = w_t gamma^t r_t on [psi_t, w_t - 1]; (T', m, N)
        by_time = np.ascontiguousarray(weights_t.transpose(1, 2, 0))
        rewards = self.discounted.T if self.settings.per_decision else self.discounted.sum(axis=1)[None]
        return self.projection.residual_means(by_time * rewards[:, None, :], by_time - 1.0).sum(axis=0)

    def log_divergences(self, distributions: np.ndarray) -> np.ndarray:
        """
        :param distributions: ``(N, T, m, k)`` the candidates' action distributions on the stored states
        :return: ``(m,)`` ``log d_2`` bounds from each candidate to the behaviour mixture
        """
        per_step = self.family.log_renyi2(distributions, self.behaviour_distributions)
        per_trajectory = np.sum(np.where(self.mask[:, :, None], per_step, 0.0), axis=1)  # (N, m)
        return np.asarray(mixture_log_renyi2(per_trajectory, self.component, self.alpha))

    def evaluate(self, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        :param thetas: ``(m, d)`` parameter vectors of the current policy family
        :return: the bound at each (``-inf`` where the weights overflow) and the ``(n, T, m)`` weights
        """
        # (N, T, m, k), shared by the densities and the divergences
        distributions = self.family.distributions_many(thetas, self.buffer.observations)
        log_probs = self.family.log_prob_of(distributions, self.buffer.actions)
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
    The offline steps of one batch (see the module docstring): one :class:`Estimation` per step, on the data of
    the buffer shared by every step (:class:`StoredData`).

    :param buffer: the stored trajectories, after the batch was stored
    :param settings: the estimator
    :param policy: the policy (its parameters and optimizer are stepped)
    :param ess_min: the ESS floor of the steps after the first
    :param offline: the offline-step settings
    :param record_returns: also estimate the return at every step (for the logger)
    """

    def __init__(
        self,
        buffer: "TrajectoryBuffer",
        settings: EstimatorSettings,
        policy: "DensityPolicy",
        ess_min: float,
        offline: OfflineSettings,
        record_returns: bool = True,
    ) -> None:
        if len(buffer) == 0:
            raise ValueError("no trajectories stored yet: call learn() or give sources before estimating")
        self.buffer, self.settings, self.policy = buffer, settings, policy
        self.ess_min, self.offline, self.record_returns = ess_min, offline, record_returns
        self.optimizer = policy.optimizer
        self.data = StoredData(settings, buffer)

    # -- the policy's parameters as one vector ------------------------------------------------------------------

    def _vector(self) -> th.Tensor:
        return parameters_to_vector(self.policy.parameters()).detach().clone()

    def _set_vector(self, vector: th.Tensor) -> None:
        with th.no_grad():
            vector_to_parameters(vector, self.policy.parameters())

    def estimation(self, weights: np.ndarray | None = None, ess: float | None = None) -> Estimation:
        """:return: the estimation at the current parameters (with their weights and ESS when known already)"""
        return self.data.at(self.policy.density_family(), self.policy.get_params(), weights, ess)

    def _step(self, estimation: Estimation, bound: float) -> OfflineStep:
        gradient = estimation.gradient
        if not np.all(np.isfinite(gradient)):
            raise ValueError(f"the {self.settings.name} gradient is not finite ({gradient}); check the data and the step size")
        expected = estimation.expected_return if self.record_returns else None
        return OfflineStep(estimation.theta, gradient, estimation.ess, True, bound=bound, expected_return=expected)

    def _propose(self, gradient: np.ndarray) -> None:
        self.optimizer.zero_grad()
        self.policy.set_gradient(gradient)
        self.optimizer.step()

    def run(self) -> OfflineTrace:
        """Take the batch's steps; the policy ends at the last accepted parameters."""
        trace = OfflineTrace()
        trace.stop = self._steps(trace)
        trace.final_theta = self.policy.get_params()
        trace.final_log_std = self.policy.get_log_std() if self.policy.learn_log_std else None
        return trace

    def _steps(self, trace: OfflineTrace) -> str:
        """Take the steps into ``trace``; :return: why they ended"""
        offline = self.offline
        estimation = self.estimation()
        trace.first_weights = estimation.weights
        bound = TrustBound(self.data, estimation.family, estimation.theta, offline.penalty) if offline.automatic else None
        value = float(bound.evaluate(estimation.theta[None])[0][0]) if bound is not None else float("nan")
        for k in range(offline.max_steps):
            if bound is None and k > 0 and estimation.ess < self.ess_min:
                return "ess"  # only after the usual first step: every later candidate was checked
            step = self._step(estimation, value)
            trace.steps.append(step)
            start, state = self._vector(), copy.deepcopy(self.optimizer.state_dict())
            self._propose(step.gradient)
            step.candidate = self.policy.get_params()
            if bound is not None:
                # the first step of a batch is the usual one, searched on the bound only (as for an integer
                # offline_steps, the ESS floor applies from the second step on)
                floor = self.ess_min if k > 0 else 0.0
                searched = self._line_search(bound, start, self._vector() - start, value, floor)
                if searched is not None:
                    step.step_scale, value, weights, ess = searched
                    step.candidate = self.policy.get_params()
                    estimation = self.estimation(weights, ess)
                    continue
                stop = "bound"
            elif k == 0:  # the usual step
                if offline.max_steps > 1:
                    estimation = self.estimation()
                continue
            else:
                estimation = self.estimation()
                if estimation.ess >= self.ess_min:
                    continue
                stop = "ess"
            step.accepted = False
            self._set_vector(start)
            self.optimizer.load_state_dict(state)
            return stop
        return "cap"

    def _line_search(
        self, bound: TrustBound, start: th.Tensor, direction: th.Tensor, base: float, floor: float
    ) -> tuple[float, float, np.ndarray, float] | None:
        """
        The best of ``start + eta * direction`` on the trust bound, ``eta`` on the grid ``4^-m .. 4^m`` around the
        optimizer's proposal (``2 m + 1 = max_evaluations`` candidates, evaluated at once), then on ``-4^-m ..
        -4^m`` if none of them beats ``base``: the proposal's scale may be off by orders of magnitude either way (a
        tiny or a diverging step size), the grid is not, and near an optimum the estimated gradient's sign is noise.
        Candidates below the ESS ``floor`` (or whose weights overflow) do not count, nor improvements smaller than
        :attr:`TrustBound.tolerance`. Leaves the policy at the best candidate when it beats ``base``.

        :return: ``(eta, bound, weights, ess)`` of the best candidate, or None when none beats ``base``
        """
        half = (self.offline.max_evaluations - 1) // 2
        grid = 4.0 ** np.arange(-half, half + 1)
        for etas in (grid, -grid):
            candidates = start.numpy()[None, :] + etas[:, None] * direction.numpy()[None, :]
            values, weights = bound.evaluate(candidates)
            # the ESS floor, checked from the best candidate down (the ESS costs as much as the bound)
            for best in np.argsort(-values):
                if not values[best] > base + bound.tolerance:
                    break
                chosen = np.ascontiguousarray(weights[:, :, best])
                ess = weights_ess(self.settings, chosen)
                if ess >= floor:
                    self._set_vector(start + float(etas[best]) * direction)
                    return float(etas[best]), float(values[best]), chosen, ess
        self._set_vector(start)
        return None


__all__ = [
    "AUTO_MAX_STEPS",
    "DEFAULT_MAX_EVALUATIONS",
    "DEFAULT_PENALTY",
    "SPREAD_FLOOR",
    "InnerLoop",
    "OfflineSettings",
    "OfflineStep",
    "OfflineSteps",
    "OfflineTrace",
    "TrustBound",
    "offline_settings",
]
