"""
Unbiasedness of every estimator on the envs whose episodes terminate early (cart-pole, minigolf).

LQG never terminates, so only here can a baseline or a padding rule go wrong: survival to step t depends on the
earlier actions, and a quantity masked to zero after an episode's end no longer has mean zero. The reference is
independent of the package (:mod:`mis_gpomdp.raw_rollouts`): target episodes from the raw gymnasium env, the
linear-Gaussian score written by hand and the on-policy gradient with a leave-one-out mean-reward baseline. Each
estimator sees that target batch plus sources from two other tasks with two other behaviour policies; its estimate
is paired with the reference on the same target batch, and the mean of the differences (the estimator's bias) must
stay within 4 standard errors on every coordinate (:mod:`mis_gpomdp.monte_carlo`). Pairing matters on cart-pole,
whose per-episode gradients are heavy-tailed (long episodes dominate).

Detectable relative bias (4 s.e. of the paired difference over the norm of the true gradient, largest coordinate;
measured with the tests' seeds), default suite / slow suite:

==================  ===================  ====================  ==================
estimator           cart-pole (150 /     minigolf (400 /       cart-pole, distant
                    500 replications)    2500 replications)    sources (slow, 300)
==================  ===================  ====================  ==================
GPOMDP              0.065 / 0.031        0.094 / 0.033         0.040
REINFORCE           0.100 / 0.052        0.120 / 0.045         0.072
PD-MIS              0.107 / 0.063        0.204 / 0.081         0.090
CV                  0.096 / 0.053        0.163 / 0.062         0.069
PDCV                0.088 / 0.048        0.158 / 0.060         0.041
CV per component    0.111 / 0.063        0.172 / 0.067         0.069
PDCV per component  0.091 / 0.052        0.166 / 0.065         0.041
MIS                 0.233 / 0.119        0.313 / 0.118         0.235
PD-IS               0.149 / 0.085        0.333 / 0.136         --
IS                  0.367 / 0.201        0.754 / 0.368         --
==================  ===================  ====================  ==================

The required power is asserted (at most 0.25 in the default suite, 0.10 in the slow one, for GPOMDP, REINFORCE,
PD-MIS, CV and PDCV); the others' stated power too (:data:`DETECTABLE`, the table rounded up). Each estimator's
check is shown to reject a known-biased variant (largest |z|, default / slow): in-sample baselines (GPOMDP 18 / 32
on cart-pole, 10 / 29 on minigolf; REINFORCE 13 / 20, 10 / 25) and in-sample control variates (slow only, their
bias is 10-20% of the gradient: CV 10 / 9.5, PDCV 11 / 11); source components that claim a behaviour std 60% off
the one their actions were drawn with, i.e. wrong weights (MIS 8.6 / 9.8 and 12 / 36, PD-MIS 22 / 34 and 11 / 34,
CV 15 / 28 and 5.3 / 13, PDCV 18 / 35 and 7.7 / 19), 20% off on cart-pole and 60% on minigolf for the
own-component weights (IS 6.3 / 7.3 and 4.9 / 9.1, PD-IS 11 / 18 and 7.5 / 14); and GPOMDP with the score masked
to zero after an episode's end (31 / 54, 20 / 50) -- the bug this file was first written for.
"""

from typing import Any

import numpy as np
import pytest

from mis_gpomdp.monte_carlo import Verdict, check
from mis_gpomdp.raw_rollouts import SIGMA, Episodes
from mis_gpomdp.transfer_problems import CARTPOLE, CARTPOLE_DISTANT, MINIGOLF, Replications, Scenario, TransferProblem

UNBIASED: dict[str, dict[str, Any]] = {
    "GPOMDP": {"estimator": "GPOMDP"},
    "REINFORCE": {"estimator": "REINFORCE"},
    "IS": {"estimator": "IS"},
    "PD-IS": {"estimator": "PD-IS"},
    "MIS": {"estimator": "MIS"},
    "PD-MIS": {"estimator": "PD-MIS"},
    "CV": {"estimator": "CV"},
    "PDCV": {"estimator": "PDCV"},
    "CV-component": {"estimator": "CV", "cv_groups": "component"},
    "PDCV-component": {"estimator": "PDCV", "cv_groups": "component"},
}
#: the required power: detectable relative bias per estimator, default suite (slow suite: 0.10 for these)
REQUIRED = ("GPOMDP", "REINFORCE", "PD-MIS", "CV", "PDCV", "CV-component", "PDCV-component")
#: label -> (estimator whose check it tests, settings): variants with a known bias
BIASED: dict[str, tuple[str, dict[str, Any]]] = {
    "GPOMDP-insample": ("GPOMDP", {"estimator": "GPOMDP", "baseline": "insample"}),
    "REINFORCE-insample": ("REINFORCE", {"estimator": "REINFORCE", "baseline": "insample"}),
    "MIS-wrong-std": ("MIS", {"estimator": "MIS", "source_std": 1.6 * SIGMA}),
    "PD-MIS-wrong-std": ("PD-MIS", {"estimator": "PD-MIS", "source_std": 1.6 * SIGMA}),
    "CV-wrong-std": ("CV", {"estimator": "CV", "source_std": 1.6 * SIGMA}),
    "PDCV-wrong-std": ("PDCV", {"estimator": "PDCV", "source_std": 1.6 * SIGMA}),
}
#: own-component weights with a wrong source std: on cart-pole's long episodes 60% off makes them degenerate (their
#: sample mean is then dominated by events no test sees), so IS and PD-IS get 20% there
OWN_COMPONENT_STD = {"cartpole": 1.2, "minigolf": 1.6}
#: biases too small for the default suite's power (about 15-20% of the gradient), seen at the slow suite's
SLOW_BIASED: dict[str, tuple[str, dict[str, Any]]] = {
    **BIASED,
    "CV-insample": ("CV", {"estimator": "CV", "cv_fit": "insample"}),
    "PDCV-insample": ("PDCV", {"estimator": "PDCV", "cv_fit": "insample"}),
}


def biased_variants(name: str, slow: bool) -> dict[str, tuple[str, dict[str, Any]]]:
    """The known-biased variants checked on scenario ``name``."""
    variants = dict(SLOW_BIASED if slow else BIASED)
    if name in OWN_COMPONENT_STD:
        for estimator in ("IS", "PD-IS"):
            variants[f"{estimator}-wrong-std"] = (
                estimator,
                {"estimator": estimator, "source_std": OWN_COMPONENT_STD[name] * SIGMA},
            )
    return variants


#: scenario -> (replications, seed); the slow suite's sizes in SLOW_SIZES
SIZES = {"cartpole": (150, 0), "minigolf": (400, 1)}
SLOW_SIZES = {"cartpole": (500, 2), "minigolf": (2500, 3), "cartpole-distant": (300, 4)}
SCENARIOS: dict[str, Scenario] = {"cartpole": CARTPOLE, "minigolf": MINIGOLF, "cartpole-distant": CARTPOLE_DISTANT}
#: the stated power of the other checks (the table of the module docstring, rounded up): (scenario, slow) -> bound
DETECTABLE: dict[tuple[str, bool], dict[str, float]] = {
    ("cartpole", False): {"MIS": 0.25, "PD-IS": 0.16, "IS": 0.40},
    ("minigolf", False): {"MIS": 0.35, "PD-IS": 0.35, "IS": 0.80},
    ("cartpole", True): {"MIS": 0.15, "PD-IS": 0.10, "IS": 0.25},
    ("minigolf", True): {"MIS": 0.15, "PD-IS": 0.15, "IS": 0.40},
    ("cartpole-distant", True): {"MIS": 0.25},
}
# Own-component weights of the distant cart-pole sources are degenerate (see transfer_problems.CARTPOLE_DISTANT).
OWN_COMPONENT_IS = ("IS", "PD-IS")

_REPLICATIONS: dict[tuple[str, bool], Replications] = {}


def masked_gpomdp(episodes: Episodes, gamma: float) -> np.ndarray:
    """
    GPOMDP whose running score is masked to zero after an episode's end (and its leave-one-out optimal baseline
    fitted on the masked scores): the biased rule the package used to have, written out for the power check.
    """
    n, horizon = episodes.rewards.shape
    alive = np.arange(horizon)[None, :] < episodes.lengths[:, None]
    scores = episodes.running_scores * alive[..., None]
    discounted = episodes.rewards * gamma ** np.arange(horizon)
    squares = scores**2
    numerator = (squares * discounted[..., None]).sum(axis=0) - squares * discounted[..., None]
    denominator = squares.sum(axis=0) - squares
    baseline = np.divide(numerator, denominator, out=np.zeros_like(numerator), where=denominator > 0)
    return np.einsum("itd,itd->d", discounted[..., None] - baseline, scores) / n


def replications(name: str, slow: bool = False) -> Replications:
    """Every variant's estimates on one scenario, computed once per test session."""
    if (name, slow) not in _REPLICATIONS:
        n_reps, seed = (SLOW_SIZES if slow else SIZES)[name]
        variants = {label: v for label, v in UNBIASED.items() if name != "cartpole-distant" or label not in OWN_COMPONENT_IS}
        variants.update({label: v for label, (_, v) in biased_variants(name, slow).items()})
        _REPLICATIONS[name, slow] = TransferProblem(SCENARIOS[name]).replicate(variants, n_reps, seed)
    return _REPLICATIONS[name, slow]


def verdict(data: Replications, label: str) -> Verdict:
    return check(data.estimates[label], data.gradient, data.reference)


def required_power(name: str, label: str, slow: bool) -> float:
    if label in REQUIRED:
        return 0.10 if slow else 0.25
    return DETECTABLE[name, slow][label]


def _check_unbiased(name: str, label: str, slow: bool) -> None:
    result = verdict(replications(name, slow), label)
    assert result.unbiased, result.describe(f"{name} {label}")
    assert result.detectable <= required_power(name, label, slow), result.describe(f"{name} {label}: too little power")


def _check_rejected(name: str, label: str, slow: bool) -> None:
    data = replications(name, slow)
    assert not verdict(data, label).unbiased, verdict(data, label).describe(f"{name} {label} should be rejected")
    assert verdict(data, biased_variants(name, slow)[label][0]).unbiased  # its correct counterpart passes the check


@pytest.mark.parametrize("label", list(UNBIASED))
@pytest.mark.parametrize("name", list(SIZES))
def test_estimator_agrees_with_the_independent_reference(name: str, label: str) -> None:
    _check_unbiased(name, label, slow=False)


@pytest.mark.parametrize(("name", "label"), [(name, label) for name in SIZES for label in biased_variants(name, False)])
def test_the_check_rejects_a_known_biased_variant(name: str, label: str) -> None:
    _check_rejected(name, label, slow=False)


@pytest.mark.parametrize("name", list(SIZES))
def test_the_check_rejects_the_masked_score(name: str) -> None:
    data = replications(name)
    masked = np.array([masked_gpomdp(batch, data.gamma) for batch in data.target_batches])
    assert not check(masked, data.gradient, data.reference).unbiased


@pytest.mark.parametrize("name", list(SIZES))
def test_per_component_control_variates_are_really_per_component(name: str) -> None:
    # The buffer is built with cv_groups="component" (setting it after load_dataset would change nothing).
    data = replications(name)
    for estimator in ("CV", "PDCV"):
        assert not np.allclose(data.estimates[f"{estimator}-component"], data.estimates[estimator])


@pytest.mark.parametrize("name", list(SIZES))
def test_the_gradient_is_clearly_non_zero(name: str) -> None:
    # A rule that removes the signal (as the masked one did) is only detectable if there is signal.
    reference = replications(name).reference
    z_signal = reference.mean(axis=0) / (reference.std(axis=0, ddof=1) / np.sqrt(reference.shape[0]))
    assert np.max(np.abs(z_signal)) > 8.0, f"the reference gradient is too weak to test against (z {z_signal})"


SLOW_CASES = [
    (name, label)
    for name in SLOW_SIZES
    for label in UNBIASED
    if not (name == "cartpole-distant" and label in OWN_COMPONENT_IS)
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "label"), SLOW_CASES)
def test_estimator_agrees_with_the_independent_reference_at_10_percent(name: str, label: str) -> None:
    _check_unbiased(name, label, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "label"), [(name, label) for name in SIZES for label in biased_variants(name, True)])
def test_the_check_rejects_a_known_biased_variant_at_10_percent(name: str, label: str) -> None:
    _check_rejected(name, label, slow=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SIZES))
def test_the_check_rejects_the_masked_score_at_10_percent(name: str) -> None:
    data = replications(name, slow=True)
    masked = np.array([masked_gpomdp(batch, data.gamma) for batch in data.target_batches])
    assert not check(masked, data.gradient, data.reference).unbiased
