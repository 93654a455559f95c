"""
The Monte-Carlo check every statistical estimator test uses, and what it can detect.

``values`` are an estimator's estimates over independent replications (fixed seeds). The check compares their mean
with the truth, either directly (a closed form) or through paired differences with an unbiased reference computed
on the same replication (``values - reference`` has mean exactly the estimator's bias). It passes when every
coordinate's mean deviation is within :data:`Z_LIMIT` standard errors.

Its power is stated as the *detectable relative bias*: the largest coordinate's ``Z_LIMIT`` standard errors as a
fraction of the norm of the true gradient. A bias vector whose largest coordinate exceeds that fraction of ``|g|``
moves the mean by more than the limit, so the check rejects it (in about half the seeds at exactly that size,
almost always at twice it). Each test asserts its detectable bias and shows, on a known-biased variant, that the
same check rejects it.
"""

from dataclasses import dataclass

import numpy as np

#: standard errors a correct estimator may deviate by (two-sided false alarm 6e-5 per coordinate)
Z_LIMIT = 4.0


@dataclass(frozen=True)
class Verdict:
    """
    Outcome of :func:`check`.

    :param z: per-coordinate mean deviation in standard errors
    :param detectable: ``Z_LIMIT * max_d se_d / |g|``, the smallest relative bias the check is sure to see
    :param mean: mean of the estimates
    :param truth: the true gradient (or its estimate from the reference)
    """

    z: np.ndarray
    detectable: float
    mean: np.ndarray
    truth: np.ndarray

    @property
    def unbiased(self) -> bool:
        """Whether no coordinate deviates by ``Z_LIMIT`` standard errors or more."""
        return bool(np.all(np.abs(self.z) < Z_LIMIT))

    def describe(self, label: str) -> str:
        return (
            f"{label}: mean {np.round(self.mean, 4).tolist()} vs {np.round(self.truth, 4).tolist()}, "
            f"z {np.round(self.z, 2).tolist()}, detectable relative bias {self.detectable:.3f}"
        )


def check(values: np.ndarray, truth: np.ndarray | float, reference: np.ndarray | None = None) -> Verdict:
    """
    :param values: ``(n_reps, d)`` or ``(n_reps,)`` estimates
    :param truth: the true gradient (a closed form, or the mean of an unbiased reference)
    :param reference: ``values``' shape: an unbiased estimate on the same replications (paired design); ``None``
        compares with ``truth`` directly
    """
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    truth_vector = np.broadcast_to(np.asarray(truth, dtype=np.float64).reshape(-1), values.shape[1:]).copy()
    if reference is None:
        differences = values - truth_vector
    else:
        differences = values - np.asarray(reference, dtype=np.float64).reshape(values.shape)
    se = differences.std(axis=0, ddof=1) / np.sqrt(values.shape[0])
    z = np.where(se > 0, differences.mean(axis=0) / np.where(se > 0, se, 1.0), 0.0)
    return Verdict(z, float(Z_LIMIT * se.max() / np.linalg.norm(truth_vector)), values.mean(axis=0), truth_vector)
