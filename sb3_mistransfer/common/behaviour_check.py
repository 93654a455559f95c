"""
Does a component's recorded behaviour policy explain its actions? A chi-square test of the standardised residuals.

Under the linear-Gaussian behaviour policy ``a_t ~ N(Theta phi(s_t), diag(sigma^2))`` that a component records,
the standardised residuals ``z_tk = (a_tk - mu_k(s_t)) / sigma_k`` of its (unclipped) actions are independent
standard normals, whatever the states. Their sum of squares over the ``K`` valid (step, action-dimension) pairs is
then chi-square with ``K`` degrees of freedom. A sum outside the central ``1 - FALSE_ALARM_RATE`` interval of that
law means the recorded parameters or std do not describe how the actions were drawn: importance weights computed
from them would be silently wrong. Too large: the mean is off or the std too small; too small: the std too large.

With :data:`FALSE_ALARM_RATE` = 1e-6, correct data is flagged once in a million components. A gross mismatch
(a std off by a factor of 2 on a few hundred steps, or a behaviour gain off by the policy's std) is flagged with
near certainty. Subtle mismatches on few steps go unnoticed: the check guards against wrong metadata, it does not
certify the data.
"""

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from sb3_mistransfer.common.linear_gaussian import LinearGaussianFamily

#: probability that the check flags one component of correctly recorded data (two-sided, half in each tail)
FALSE_ALARM_RATE = 1e-6


class BehaviourPolicyMismatchWarning(UserWarning):
    """A component's actions are not explained by its recorded behaviour policy (see :func:`residual_test`)."""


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


def residual_test(
    family: LinearGaussianFamily,
    params: np.ndarray,
    observations: np.ndarray,
    actions: np.ndarray,
    mask: np.ndarray,
    false_alarm_rate: float = FALSE_ALARM_RATE,
) -> ResidualTest | None:
    """
    Chi-square test of the standardised action residuals of one component under its behaviour policy.

    :param family: the recorded behaviour density (features and std)
    :param params: the recorded behaviour parameters ``theta_j``
    :param observations: ``(n, T, obs_dim)``
    :param actions: ``(n, T, action_dim)`` unclipped actions
    :param mask: ``(n, T)`` valid steps
    :param false_alarm_rate: probability of flagging correct data
    :return: the test outcome (None without any valid step)
    """
    valid_obs, valid_actions = observations[mask], actions[mask]
    if valid_obs.shape[0] == 0:
        return None
    residuals = valid_actions - family.mean(params, valid_obs)
    # sum_k exp(-2 log_std_k) sum_t r_tk^2 in log space: a std of exp(-50) must not overflow to inf
    sums = np.sum(residuals**2, axis=0)
    with np.errstate(divide="ignore"):  # an exactly zero residual sum is log 0 = -inf, a valid limit
        log_terms = np.log(sums) - 2.0 * family.log_std
    dof = int(residuals.size)
    log_mean_square = float(np.logaddexp.reduce(log_terms)) - math.log(dof)
    low, high = chi_square_mean_bounds(dof, false_alarm_rate)
    mean_square = math.exp(min(log_mean_square, 700.0))
    return ResidualTest(mean_square=mean_square, dof=dof, low=low, high=high)
