"""
Statistical properties of the algorithm's estimators on a small LQG transfer problem with an exact gradient.

Each replication draws fresh sources (two tasks that differ from the target in A and B, two behaviour gains that
differ from the current one, 5 episodes each) and a fresh target batch of 5 episodes at the current gain through the
raw gymnasium env (:mod:`mis_gpomdp.transfer_problems`), builds the learner's buffer and calls
``MISGPOMDP.estimate_gradient``. The reference is the closed-form gradient of the env (bounds inactive, so it is
exact): every estimator's mean over the replications must be within 4 standard errors of it
(:mod:`mis_gpomdp.monte_carlo`). GPOMDP and REINFORCE, which use the last batch only, get batches of 10 episodes
without sources, and are paired with the independent on-policy reference on the same batch (whose mean is the
closed form too), which halves their standard errors.

Detectable relative bias (4 s.e. over the exact gradient -5.84; measured with the tests' seeds), default suite
(500 transfer replications, 1000 on-policy ones) / slow suite (3200 / 4500): IS 2.12 / 0.79, PD-IS 1.30 / 0.35,
MIS 0.31 / 0.12, PD-MIS 0.23 / 0.09, CV 0.19 / 0.08, PDCV 0.15 / 0.06, GPOMDP 0.12 / 0.06, REINFORCE 0.18 / 0.09.
IS and PD-IS have heavy-tailed own-component weights here: their check only sees gross errors. Each bound is
asserted (:data:`DETECTABLE`: 0.25 / 0.10 for PD-MIS, CV, PDCV, GPOMDP and REINFORCE, the others rounded up).

The same check rejects known-biased variants, so it has the power it states: in-sample control variates (the
authors' choice: fitted on the data they are applied to, biased towards zero: z = 4.8 and 5.1 in the default suite,
12 and 16 in the slow one), in-sample baselines of GPOMDP and REINFORCE (z = 8-9 / 19), a score from a policy std
20% larger than the one that drew the actions (z = 8 / 18-20), and source components that claim a behaviour std 2.5
times the one their actions were drawn with (wrong weights; z = -5 to -15 / -14 to -37).
"""

import dataclasses
from typing import Any

import numpy as np
import pytest

from mis_gpomdp.monte_carlo import Verdict, check
from mis_gpomdp.raw_rollouts import SIGMA
from mis_gpomdp.transfer_problems import LQG, Replications, TransferProblem

TRANSFER = ["IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV"]
#: the learner's estimators on the transfer problem (per-component control variates need buffers of their own: they
#: are checked on the terminating envs, test_unbiased_terminating)
TRANSFER_VARIANTS: dict[str, dict[str, Any]] = {name: {"estimator": name} for name in TRANSFER}
WRONG_STD = 2.5 * SIGMA
#: label -> (the estimator whose check it tests, settings)
BIASED_TRANSFER: dict[str, tuple[str, dict[str, Any]]] = {
    "CV-insample": ("CV", {"estimator": "CV", "cv_fit": "insample"}),
    "PDCV-insample": ("PDCV", {"estimator": "PDCV", "cv_fit": "insample"}),
    **{f"{name}-wrong-std": (name, {"estimator": name, "source_std": WRONG_STD}) for name in TRANSFER},
}
ON_POLICY = dataclasses.replace(LQG, source_tasks=[], target_episodes=10)
ON_POLICY_VARIANTS: dict[str, dict[str, Any]] = {"GPOMDP": {"estimator": "GPOMDP"}, "REINFORCE": {"estimator": "REINFORCE"}}
BIASED_ON_POLICY: dict[str, tuple[str, dict[str, Any]]] = {
    "GPOMDP-insample": ("GPOMDP", {"estimator": "GPOMDP", "baseline": "insample"}),
    "REINFORCE-insample": ("REINFORCE", {"estimator": "REINFORCE", "baseline": "insample"}),
    "GPOMDP-wrong-std": ("GPOMDP", {"estimator": "GPOMDP", "policy_std": 1.2 * SIGMA}),
    "REINFORCE-wrong-std": ("REINFORCE", {"estimator": "REINFORCE", "policy_std": 1.2 * SIGMA}),
}
#: (replications, seed), default and slow suite
SIZES = {"transfer": (500, 0), "on-policy": (1000, 1)}
SLOW_SIZES = {"transfer": (3200, 10), "on-policy": (4500, 11)}
#: stated power: (problem, slow) -> label -> largest detectable relative bias (the table of the module docstring)
DETECTABLE: dict[tuple[str, bool], dict[str, float]] = {
    ("transfer", False): {"IS": 2.2, "PD-IS": 1.3, "MIS": 0.35, "PD-MIS": 0.25, "CV": 0.25, "PDCV": 0.25},
    ("transfer", True): {"IS": 0.8, "PD-IS": 0.35, "MIS": 0.15, "PD-MIS": 0.1, "CV": 0.1, "PDCV": 0.1},
    ("on-policy", False): {"GPOMDP": 0.25, "REINFORCE": 0.25},
    ("on-policy", True): {"GPOMDP": 0.1, "REINFORCE": 0.1},
}

_REPLICATIONS: dict[tuple[str, bool], Replications] = {}


def exact_gradient() -> float:
    env = TransferProblem(LQG).target_env.unwrapped
    return float(env.return_gradient(LQG.theta[0], SIGMA, horizon=LQG.horizon, gamma=0.99))  # type: ignore[attr-defined]


def replications(problem: str, slow: bool = False) -> Replications:
    """Every variant's estimates on one problem, computed once per test session."""
    if (problem, slow) not in _REPLICATIONS:
        n_reps, seed = (SLOW_SIZES if slow else SIZES)[problem]
        if problem == "transfer":
            variants = dict(TRANSFER_VARIANTS)
            variants.update({label: v for label, (_, v) in BIASED_TRANSFER.items()})
            _REPLICATIONS[problem, slow] = TransferProblem(LQG).replicate(variants, n_reps, seed)
        else:
            variants = {**ON_POLICY_VARIANTS, **{label: v for label, (_, v) in BIASED_ON_POLICY.items()}}
            _REPLICATIONS[problem, slow] = TransferProblem(ON_POLICY).replicate(variants, n_reps, seed)
    return _REPLICATIONS[problem, slow]


def verdict(problem: str, label: str, slow: bool = False) -> Verdict:
    data = replications(problem, slow)
    # transfer estimators against the closed form; on-policy ones paired with the reference on their batch
    return check(data.estimates[label], exact_gradient(), None if problem == "transfer" else data.reference)


def _check_unbiased(problem: str, label: str, slow: bool) -> None:
    result = verdict(problem, label, slow)
    assert result.unbiased, result.describe(label)
    assert result.detectable <= DETECTABLE[problem, slow][label], result.describe(f"{label}: less power than stated")


def _check_rejected(problem: str, label: str, slow: bool) -> None:
    result = verdict(problem, label, slow)
    assert not result.unbiased, result.describe(f"{label} should be rejected")
    biased = BIASED_TRANSFER if problem == "transfer" else BIASED_ON_POLICY
    assert verdict(problem, biased[label][0], slow).unbiased  # while its correct counterpart passes the same check


def test_the_reference_is_the_closed_form() -> None:
    # The on-policy reference (raw rollouts, hand-written score) agrees with the env's closed form.
    data = replications("on-policy")
    result = check(data.reference, exact_gradient())
    assert result.unbiased, result.describe("reference")


@pytest.mark.parametrize("label", list(TRANSFER_VARIANTS))
def test_transfer_estimators_are_unbiased(label: str) -> None:
    _check_unbiased("transfer", label, slow=False)


@pytest.mark.parametrize("label", list(ON_POLICY_VARIANTS))
def test_on_policy_estimators_are_unbiased(label: str) -> None:
    _check_unbiased("on-policy", label, slow=False)


@pytest.mark.parametrize("label", list(BIASED_TRANSFER))
def test_the_check_rejects_a_biased_transfer_estimator(label: str) -> None:
    _check_rejected("transfer", label, slow=False)


@pytest.mark.parametrize("label", list(BIASED_ON_POLICY))
def test_the_check_rejects_a_biased_on_policy_estimator(label: str) -> None:
    _check_rejected("on-policy", label, slow=False)


@pytest.mark.slow
@pytest.mark.parametrize("label", list(TRANSFER_VARIANTS))
def test_transfer_estimators_are_unbiased_at_10_percent(label: str) -> None:
    _check_unbiased("transfer", label, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize("label", list(ON_POLICY_VARIANTS))
def test_on_policy_estimators_are_unbiased_at_10_percent(label: str) -> None:
    _check_unbiased("on-policy", label, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize("label", list(BIASED_TRANSFER))
def test_the_check_rejects_a_biased_transfer_estimator_at_10_percent(label: str) -> None:
    _check_rejected("transfer", label, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize("label", list(BIASED_ON_POLICY))
def test_the_check_rejects_a_biased_on_policy_estimator_at_10_percent(label: str) -> None:
    _check_rejected("on-policy", label, slow=True)


def paired_variance_gap(better: np.ndarray, worse: np.ndarray) -> tuple[float, float]:
    """Mean and standard error of ``(x - mean x)^2 - (y - mean y)^2`` over paired replications."""
    gap = (better - better.mean()) ** 2 - (worse - worse.mean()) ** 2
    return float(gap.mean()), float(gap.std(ddof=1) / np.sqrt(gap.shape[0]))


def _check_ordering(better: str, worse: str, slow: bool) -> None:
    estimates = replications("transfer", slow).estimates
    mean, se = paired_variance_gap(estimates[better][:, 0], estimates[worse][:, 0])
    assert mean + 3.0 * se < 0.0, f"Var[{better}] - Var[{worse}] = {mean:.2f} +- {se:.2f} is not clearly negative"


@pytest.mark.parametrize(("better", "worse"), [("CV", "MIS"), ("PD-MIS", "MIS"), ("PDCV", "PD-MIS")])
def test_variance_ordering(better: str, worse: str) -> None:
    _check_ordering(better, worse, slow=False)


@pytest.mark.slow
@pytest.mark.parametrize(("better", "worse"), [("CV", "MIS"), ("PD-MIS", "MIS"), ("PDCV", "PD-MIS")])
def test_variance_ordering_slow(better: str, worse: str) -> None:
    _check_ordering(better, worse, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize(("better", "worse"), [("MIS", "IS"), ("PD-MIS", "PD-IS")])
def test_mis_is_closer_to_the_gradient_than_own_component_is(better: str, worse: str) -> None:
    # IS's own-component weights are so heavy-tailed here that its sample variance has no usable standard error (the
    # paired variance gap MIS - IS is -4100 +- 3100 over 3200 replications); its mean absolute error has one
    # (MIS - IS: -6.7 +- 1.1, PD-MIS - PD-IS: -3.8 +- 0.5).
    estimates, exact = replications("transfer", slow=True).estimates, exact_gradient()
    gap = np.abs(estimates[better][:, 0] - exact) - np.abs(estimates[worse][:, 0] - exact)
    mean, se = float(gap.mean()), float(gap.std(ddof=1) / np.sqrt(gap.shape[0]))
    assert mean + 3.0 * se < 0.0, f"E|{better} - g| - E|{worse} - g| = {mean:.2f} +- {se:.2f} is not clearly negative"
