"""
Unbiasedness of every estimator on the envs whose episodes terminate early (cart-pole, minigolf).

LQG never terminates, so only here can a baseline or a padding rule go wrong: survival to step t depends on the
earlier actions, and a quantity masked to zero after an episode's end no longer has mean zero. The reference is
REINFORCE with a leave-one-out trajectory baseline on the target batch, unbiased by construction. Every estimator
is compared with it *paired*, on the same target episodes of the same replication (the transfer estimators also
see sources from two other tasks with two other behaviour policies): the z-score of the mean paired difference
must stay below 4 on every coordinate. Cart-pole's per-episode gradients are heavy-tailed (long episodes
dominate), so unpaired comparisons would show z ~ 3 without any bias at this size.

Measured before the fix (GPOMDP's score masked to zero after the end, 300 replications of 10 episodes): minigolf
z = -8.3 / -9.0 / -7.0 / -4.5, cart-pole z = 11 / 26 / -20 / -29 against REINFORCE; with the frozen score every
|z| < 1.7.
"""

import numpy as np
import pytest

from mis_gpomdp.terminating_setup import CARTPOLE, CARTPOLE_DISTANT, MINIGOLF, TerminatingProblem

N_REPS = 300
VARIANTS = {
    "REINFORCE": {"estimator": "REINFORCE"},
    "GPOMDP": {"estimator": "GPOMDP"},
    "GPOMDP-insample": {"estimator": "GPOMDP", "baseline": "insample"},
    "GPOMDP-none": {"estimator": "GPOMDP", "baseline": "none"},
    "REINFORCE-none": {"estimator": "REINFORCE", "baseline": "none"},
    "IS": {"estimator": "IS"},
    "PD-IS": {"estimator": "PD-IS"},
    "MIS": {"estimator": "MIS"},
    "PD-MIS": {"estimator": "PD-MIS"},
    "CV": {"estimator": "CV"},
    "PDCV": {"estimator": "PDCV"},
    "CV-component": {"estimator": "CV", "cv_groups": "component"},
    "PDCV-component": {"estimator": "PDCV", "cv_groups": "component"},
}
UNBIASED = [label for label in VARIANTS if label not in ("REINFORCE", "GPOMDP-insample")]


def paired_z(values: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-coordinate z-score of the mean of ``values - reference`` over paired replications."""
    difference = values - reference
    return difference.mean(axis=0) / (difference.std(axis=0, ddof=1) / np.sqrt(difference.shape[0]))


SCENARIOS = {"cartpole": CARTPOLE, "cartpole-distant": CARTPOLE_DISTANT, "minigolf": MINIGOLF}
# Own-component weights of the distant cart-pole sources are degenerate (see terminating_setup.CARTPOLE_DISTANT).
OWN_COMPONENT_IS = ("IS", "PD-IS")
CASES = [
    (name, label) for name in SCENARIOS for label in UNBIASED if not (name == "cartpole-distant" and label in OWN_COMPONENT_IS)
]
_ESTIMATES: dict[str, dict[str, np.ndarray]] = {}


def estimates_of(name: str) -> dict[str, np.ndarray]:
    """Every variant's estimates on one scenario, computed once per test session."""
    if name not in _ESTIMATES:
        labels = {label for case, label in CASES if case == name} | {"REINFORCE"}
        variants = {label: v for label, v in VARIANTS.items() if label in labels}
        _ESTIMATES[name] = TerminatingProblem(SCENARIOS[name]).replicate(variants, N_REPS, seed=0)
    return _ESTIMATES[name]


@pytest.mark.parametrize(("scenario", "label"), CASES)
def test_estimator_agrees_with_reinforce_on_paired_episodes(scenario: str, label: str) -> None:
    estimates = estimates_of(scenario)
    z = paired_z(estimates[label], estimates["REINFORCE"])
    assert np.all(np.abs(z) < 4.0), (
        f"{label}: mean {estimates[label].mean(axis=0)} vs REINFORCE {estimates['REINFORCE'].mean(axis=0)} (paired z {z})"
    )


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_the_gradient_is_clearly_non_zero(scenario: str) -> None:
    # A baseline that removes the signal (as the masked one did) is only detectable if there is signal.
    reference = estimates_of(scenario)["REINFORCE"]
    z_signal = reference.mean(axis=0) / (reference.std(axis=0, ddof=1) / np.sqrt(reference.shape[0]))
    assert np.max(np.abs(z_signal)) > 8.0, f"REINFORCE's mean gradient is too weak to test against (z {z_signal})"
