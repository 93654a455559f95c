"""
Does a component's recorded behaviour policy explain its actions? Tests of the actions under the recorded density.

Gaussian policies (:func:`gaussian_residual_test`): under the behaviour policy ``a_t ~ N(mu(s_t), diag(sigma^2))``
that a component records,
the standardised residuals ``z_tk = (a_tk - mu_k(s_t)) / sigma_k`` of its (unclipped) actions are independent
standard normals, whatever the states. Their sum of squares over the ``K`` valid (step, action-dimension) pairs is
then chi-square with ``K`` degrees of freedom. A sum outside the central ``1 - FALSE_ALARM_RATE`` interval of that
law means the recorded parameters or std do not describe how the actions were drawn: importance weights computed
from them would be silently wrong. Too large: the mean is off or the std too small; too small: the std too large.

Categorical policies (:func:`categorical_likelihood_test`): the log-likelihood of the actions, centred by its
expectation under the recorded policy (minus the entropy at each state) and scaled by its standard deviation, is
approximately standard normal over many steps; too low means the actions are less likely than the recorded policy
would make them, too high more deterministic.

With :data:`FALSE_ALARM_RATE` = 1e-6, correct data is flagged once in a million components. A gross mismatch
(a std off by a factor of 2 on a few hundred steps, or a behaviour gain off by the policy's std) is flagged with
near certainty. Subtle mismatches on few steps go unnoticed: the check guards against wrong metadata, it does not
certify the data.
"""

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy import stats

#: probability that the check flags one component of correctly recorded data (two-sided, half in each tail)
FALSE_ALARM_RATE = 1e-6


class BehaviourPolicyMismatchWarning(UserWarning):
    """A component's actions are not explained by its recorded behaviour policy (see the module docstring)."""


class BehaviourTest(Protocol):
    """The outcome of a test of a component's actions under its recorded behaviour policy."""

    @property
    def rejected(self) -> bool: ...

    def describe(self) -> str: ...


@dataclass(frozen=True)
class ResidualTest:
    """
    Outcome of :func:`residual_test` for one component.

    :param mean_square: mean of the squared standardised residuals (1 on average for correct data)
    :param dof: number of residuals ``K`` (valid steps times action dimensions)
    :param low: smallest ``mean_square`` accepted at the false-alarm rate
    :param high: largest ``mean_square`` accepted
    """

    mean_square: float
    dof: int
    low: float
    high: float

    @property
    def rejected(self) -> bool:
        return not self.low <= self.mean_square <= self.high

    def describe(self) -> str:
        return (
            f"the mean square of its {self.dof} standardised action residuals is {self.mean_square:.4g}, outside "
            f"[{self.low:.4g}, {self.high:.4g}] (chi-square bounds at false-alarm rate {FALSE_ALARM_RATE:g}; "
            "1 is expected)"
        )


def chi_square_mean_bounds(dof: int, false_alarm_rate: float = FALSE_ALARM_RATE) -> tuple[float, float]:
    """
    :param dof: degrees of freedom ``K >= 1``
    :param false_alarm_rate: two-sided tail probability
    :return: the ``false_alarm_rate / 2`` and ``1 - false_alarm_rate / 2`` quantiles of ``chi2(K) / K``
    """
    half = false_alarm_rate / 2.0
    return float(stats.chi2.ppf(half, dof)) / dof, float(stats.chi2.isf(half, dof)) / dof


def gaussian_residual_test(
    residuals: np.ndarray, log_std: np.ndarray, false_alarm_rate: float = FALSE_ALARM_RATE
) -> ResidualTest | None:
    """
    Chi-square test of the standardised action residuals of one component under its Gaussian behaviour policy.

    :param residuals: ``(K, action_dim)`` actions minus the recorded policy's means, at the valid steps
    :param log_std: ``(action_dim,)`` the recorded log-std
    :param false_alarm_rate: probability of flagging correct data
    :return: the test outcome (None without any valid step)
    """
    if residuals.shape[0] == 0:
        return None
    # sum_k exp(-2 log_std_k) sum_t r_tk^2 in log space: a std of exp(-50) must not overflow to inf
    sums = np.sum(residuals**2, axis=0)
    with np.errstate(divide="ignore"):  # an exactly zero residual sum is log 0 = -inf, a valid limit
        log_terms = np.log(sums) - 2.0 * np.asarray(log_std, dtype=np.float64)
    dof = int(residuals.size)
    log_mean_square = float(np.logaddexp.reduce(log_terms)) - math.log(dof)
    low, high = chi_square_mean_bounds(dof, false_alarm_rate)
    mean_square = math.exp(min(log_mean_square, 700.0))
    return ResidualTest(mean_square=mean_square, dof=dof, low=low, high=high)


@dataclass(frozen=True)
class LikelihoodTest:
    """
    Outcome of :func:`categorical_likelihood_test` for one component.

    :param z: the standardised centred log-likelihood of the actions (standard normal for correct data)
    :param steps: number of valid steps
    :param bound: largest ``|z|`` accepted at the false-alarm rate
    """

    z: float
    steps: int
    bound: float

    @property
    def rejected(self) -> bool:
        return not abs(self.z) <= self.bound

    def describe(self) -> str:
        return (
            f"the log-likelihood of its {self.steps} actions is {self.z:.3g} standard deviations from its expectation "
            f"under the recorded policy, beyond +-{self.bound:.3g} (false-alarm rate {FALSE_ALARM_RATE:g})"
        )


def categorical_likelihood_test(
    log_probs: np.ndarray, actions: np.ndarray, false_alarm_rate: float = FALSE_ALARM_RATE
) -> LikelihoodTest | None:
    """
    Test of the actions of one component under its categorical behaviour policy.

    :param log_probs: ``(K, n_actions)`` the recorded policy's log-probabilities at the valid steps
    :param actions: ``(K,)`` the action indices taken
    :param false_alarm_rate: probability of flagging correct data
    :return: the test outcome (None without any valid step)
    """
    if log_probs.shape[0] == 0:
        return None
    probs = np.exp(log_probs)
    finite = np.where(probs > 0, log_probs, 0.0)
    chosen = np.take_along_axis(log_probs, np.asarray(actions, dtype=np.int64)[:, None], axis=1)[:, 0]
    expected = np.sum(probs * finite, axis=1)
    variance = np.sum(probs * finite**2, axis=1) - expected**2
    bound = float(stats.norm.isf(false_alarm_rate / 2.0))
    total = float(np.sum(variance))
    if not np.all(np.isfinite(chosen)):
        return LikelihoodTest(z=-math.inf, steps=int(chosen.size), bound=bound)  # an action of probability 0
    if total <= 0.0:  # a deterministic policy: the actions must be its own
        return LikelihoodTest(z=0.0 if np.allclose(chosen, expected) else -math.inf, steps=int(chosen.size), bound=bound)
    return LikelihoodTest(z=float(np.sum(chosen - expected)) / math.sqrt(total), steps=int(chosen.size), bound=bound)
