"""
``estimate_return()`` -- the chosen estimator's estimate of the expected discounted return at the current policy,
which the trust bound of the offline steps is built on -- is unbiased: on the LQG against the closed form ``J(theta)``
(bounds inactive), on cart-pole and minigolf (terminating episodes) against the independent on-policy return of
each replication's target batch, drawn through the raw gymnasium env (:mod:`mis_gpomdp.transfer_problems`), paired
with the estimates of the same replication.

Every replication collects sources in two other tasks with two behaviour policies and a target batch at the
evaluated policy; the estimates use all of them. The mean deviation must stay within ``Z_LIMIT`` standard errors,
and the check's power -- ``Z_LIMIT`` standard errors relative to ``|J|`` -- is stated and asserted. Measured with the
seeds below (default suite), the detectable relative bias:

==========  =========  =========  =========
estimator   LQG        cart-pole  minigolf
==========  =========  =========  =========
MIS         0.033      0.039      0.033
PD-MIS      0.029      0.034      0.031
CV          0.041      0.045      0.037
PDCV        0.036      0.039      0.035
==========  =========  =========  =========

(400, 150 and 300 replications; the LQG's J(theta) = -4.94, cart-pole's about 27.3, minigolf's about -11.5.)

A known-biased variant is rejected by the same check: the return estimate with the weights of a wrong behaviour
std (the sources claim a std 60 % off the one that drew their actions), at z = -34, 75 and -68.
"""

import math

import numpy as np
import pytest

from mis_gpomdp.monte_carlo import Z_LIMIT
from mis_gpomdp.raw_rollouts import SIGMA, component, to_dataset
from mis_gpomdp.transfer_problems import CARTPOLE, LQG, MINIGOLF, Scenario, TransferProblem

ESTIMATORS = ("MIS", "PD-MIS", "CV", "PDCV")
#: problem -> (scenario, replications, seed, stated detectable relative bias per estimator)
PROBLEMS: dict[str, tuple[Scenario, int, int, dict[str, float]]] = {
    "lqg": (LQG, 400, 21, {"MIS": 0.04, "PD-MIS": 0.04, "CV": 0.05, "PDCV": 0.04}),
    "cartpole": (CARTPOLE, 150, 22, {"MIS": 0.05, "PD-MIS": 0.04, "CV": 0.05, "PDCV": 0.05}),
    "minigolf": (MINIGOLF, 300, 23, {"MIS": 0.04, "PD-MIS": 0.04, "CV": 0.05, "PDCV": 0.04}),
}
_CACHE: dict[str, tuple[dict[str, np.ndarray], np.ndarray, float | None]] = {}


def replicate(name: str) -> tuple[dict[str, np.ndarray], np.ndarray, float | None]:
    """:return: label -> estimates, the paired on-policy returns, and the closed form (LQG) or None"""
    if name in _CACHE:
        return _CACHE[name]
    scenario, n_reps, seed, _ = PROBLEMS[name]
    problem = TransferProblem(scenario)
    rng = np.random.default_rng(seed)
    labels = [*ESTIMATORS, "PD-MIS-wrong-std"]
    estimates: dict[str, list[float]] = {label: [] for label in labels}
    on_policy = []
    discounts = problem.gamma ** np.arange(scenario.horizon)
    for _ in range(n_reps):
        parts, target = problem.draw(rng)
        on_policy.append(float(np.mean(np.sum(target.rewards * discounts, axis=1))))
        for source_std, names in ((SIGMA, ESTIMATORS), (1.6 * SIGMA, ("PD-MIS",))):
            claimed = [source_std if origin == "source" else SIGMA for *_, origin in parts]
            dataset = to_dataset(
                [
                    (e, component(env, theta, origin, scenario.features, scenario.horizon, std))
                    for (e, env, theta, origin), std in zip(parts, claimed, strict=True)
                ]
            )
            model = problem.model()
            model.trajectory_buffer = problem.buffer(dataset)
            for estimator in names:
                model.estimator = estimator
                label = estimator if source_std == SIGMA else "PD-MIS-wrong-std"
                estimates[label].append(model.estimate_return()[0])
    truth = None
    if name == "lqg":
        env = problem.target_env.unwrapped
        truth = float(env.expected_return(np.asarray(scenario.theta), SIGMA, scenario.horizon, problem.gamma))  # type: ignore[attr-defined]
    _CACHE[name] = ({k: np.array(v) for k, v in estimates.items()}, np.array(on_policy), truth)
    return _CACHE[name]


def deviation(name: str, label: str) -> tuple[float, float, float]:
    """:return: (mean deviation, its standard error, the true return's estimate) of ``label`` on ``name``"""
    estimates, on_policy, truth = replicate(name)
    values = estimates[label]
    if truth is not None:  # the closed form: no reference noise
        return float(values.mean() - truth), float(values.std(ddof=1) / math.sqrt(values.size)), truth
    paired = values - on_policy
    return float(paired.mean()), float(paired.std(ddof=1) / math.sqrt(paired.size)), float(on_policy.mean())


@pytest.mark.parametrize("label", ESTIMATORS)
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_the_return_estimate_is_unbiased(name: str, label: str) -> None:
    bias, error, truth = deviation(name, label)
    assert abs(bias) < Z_LIMIT * error, f"{name} {label}: bias {bias:.4g} = {bias / error:.2f} s.e. (J {truth:.4g})"
    detectable = Z_LIMIT * error / abs(truth)
    assert detectable <= PROBLEMS[name][3][label], f"{name} {label}: detectable relative bias {detectable:.3f}"


def test_the_lqg_reference_is_the_closed_form() -> None:
    """The on-policy returns of the target batches agree with the closed form (the reference of the LQG check)."""
    _, on_policy, truth = replicate("lqg")
    assert truth is not None
    error = on_policy.std(ddof=1) / math.sqrt(on_policy.size)
    assert abs(on_policy.mean() - truth) < Z_LIMIT * error


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_the_check_rejects_weights_of_a_wrong_behaviour_std(name: str) -> None:
    bias, error, _ = deviation(name, "PD-MIS-wrong-std")
    assert abs(bias) >= Z_LIMIT * error, f"{name}: the wrong std is not detected (z {bias / error:.2f})"
