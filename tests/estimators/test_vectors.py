"""
Reproduce every value of the shared reference file ``vectors/lqg_estimators.json`` with the estimator functions.

The file (copied verbatim to ``data/``) fixes one small 1-D LQG dataset (bounds inactive) and the exact value of
every estimator on it (semantics in its "about" field). Only the estimator functions and
:class:`GaussianDensity` are used here; the transition density is written by hand,
``log N(s'; A s + B clip(a, +-8), env_std^2)``, so a mismatch points at the estimators.
"""

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.special import logsumexp

from sb3_mistransfer import estimators as est
from sb3_mistransfer.common.distributions import FeatureMap, GaussianDensity, LinearMap

# A verbatim copy of the project's shared reference file ``vectors/lqg_estimators.json``.
VECTORS = Path(__file__).parent / "data" / "lqg_estimators.json"

ABS_TOL = 1e-8
REL_TOL = 1e-8


def _model_log_prob(s: np.ndarray, a: np.ndarray, s_next: np.ndarray, A: float, B: float, std: float) -> np.ndarray:
    mean = A * s + B * np.clip(a, -8.0, 8.0)
    return -0.5 * ((s_next - mean) / std) ** 2 - math.log(std) - 0.5 * math.log(2.0 * math.pi)


@pytest.fixture(scope="module")
def data() -> dict[str, Any]:
    raw = json.loads(VECTORS.read_text())
    s, a, r, s_next = (np.asarray(raw[key], dtype=np.float64) for key in ("s", "a", "r", "s_next"))
    comp = np.asarray(raw["comp"], dtype=np.int64)
    n, horizon = s.shape
    family = GaussianDensity(LinearMap(FeatureMap("identity", obs_dim=1), 1), math.log(raw["policy_std"]))
    theta = np.array([raw["theta"]])

    def prefix(theta_j: float, A: float, B: float) -> np.ndarray:
        step = family.log_prob(np.array([theta_j]), s[..., None], a[..., None])
        step = step + _model_log_prob(s, a, s_next, A, B, raw["env_std"])
        return np.cumsum(step, axis=1)

    components = raw["components"]
    prefixes = np.stack([prefix(c["theta"], c["A"], c["B"]) for c in components], axis=-1)  # (n, T, M)
    target = prefix(raw["theta"], raw["target"]["A"], raw["target"]["B"])
    sizes = np.bincount(comp, minlength=len(components))
    scores = family.score(theta, s[..., None], a[..., None])  # (n, T, 1)
    discounted = r * raw["gamma"] ** np.arange(horizon)
    return {
        "raw": raw,
        "n": n,
        "comp": comp,
        "prefixes": prefixes,
        "target": target,
        "sizes": sizes,
        "alpha": sizes / n,
        "cumulative_scores": np.cumsum(scores, axis=1),
        "discounted": discounted,
        "returns": discounted.sum(axis=1),
    }


def _check(name: str, value: Any, data: dict[str, Any]) -> None:
    expected = data["raw"]["expected"][name]
    value = float(np.asarray(value).reshape(-1)[0])
    assert value == pytest.approx(expected, rel=REL_TOL, abs=ABS_TOL), f"{name}: got {value!r}, expected {expected!r}"


def _mis(data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    log_mixture = logsumexp(data["prefixes"] + np.log(data["sizes"]), axis=-1)
    weights = est.weights_from_log(est.log_balance_weights(data["target"], log_mixture, data["n"]))
    psi = est.mixture_control_variates(
        data["prefixes"] + np.log(data["sizes"]), data["sizes"].astype(np.float64), log_mixture, data["n"]
    )
    return weights, psi


def test_every_expected_value_is_covered(data: dict[str, Any]) -> None:
    covered = {
        "IS",
        "PD-IS",
        "MIS",
        "PD-MIS",
        "CV",
        "PDCV",
        "CV_crossfit2",
        "PDCV_crossfit2",
        "ESS_MIS",
        "ESS_PD",
        "GPOMDP_last_batch_loo",
        "REINFORCE_last_batch_loo",
        "n0_before_target_batch(n_min=5,ess_min=20)",
    }
    assert set(data["raw"]["expected"]) == covered


def test_importance_sampling(data: dict[str, Any]) -> None:
    own = np.take_along_axis(data["prefixes"], data["comp"][:, None, None], axis=2)[..., 0]
    weights = est.weights_from_log(data["target"] - own)
    g = data["cumulative_scores"][:, -1]
    _check("IS", est.trajectory_gradient(weights[:, -1], g, data["returns"]), data)
    _check("PD-IS", est.per_decision_gradient(weights, data["cumulative_scores"], data["discounted"]), data)


def test_multiple_importance_sampling(data: dict[str, Any]) -> None:
    weights, _ = _mis(data)
    g = data["cumulative_scores"][:, -1]
    _check("MIS", est.trajectory_gradient(weights[:, -1], g, data["returns"]), data)
    _check("PD-MIS", est.per_decision_gradient(weights, data["cumulative_scores"], data["discounted"]), data)


@pytest.mark.parametrize("fit, folds, suffix", [("insample", 5, ""), ("crossfit", 2, "_crossfit2")])
def test_control_variates(data: dict[str, Any], fit: str, folds: int, suffix: str) -> None:
    weights, psi = _mis(data)
    alpha, comp = data["alpha"], data["comp"]
    g = data["cumulative_scores"][:, -1]
    cv = est.cv_gradient(weights[:, -1], g, data["returns"], psi[:, -1], alpha, comp, alpha, fit=fit, n_folds=folds)
    _check("CV" + suffix, cv, data)
    pdcv = est.pdcv_gradient(
        weights, data["cumulative_scores"], data["discounted"], psi, alpha, comp, alpha, fit=fit, n_folds=folds
    )
    _check("PDCV" + suffix, pdcv, data)


def test_effective_sample_size(data: dict[str, Any]) -> None:
    weights, _ = _mis(data)
    _check("ESS_MIS", est.effective_sample_size(weights[:, -1]), data)
    _check("ESS_PD", est.per_decision_effective_sample_size(weights), data)


def test_defensive_batch_size_before_the_target_batch(data: dict[str, Any]) -> None:
    n_sources = data["sizes"].shape[0] - 1
    rows = data["comp"] < n_sources
    prefixes = data["prefixes"][rows][..., :n_sources]
    log_mixture = logsumexp(prefixes + np.log(data["sizes"][:n_sources]), axis=-1)
    log_w = est.log_balance_weights(data["target"][rows], log_mixture, int(rows.sum()))
    n0 = est.defensive_batch_size(est.weights_from_log(log_w[:, -1]), n_min=5, ess_min=20)
    assert isinstance(n0, int)
    assert n0 == data["raw"]["expected"]["n0_before_target_batch(n_min=5,ess_min=20)"]


def test_no_transfer_baselines(data: dict[str, Any]) -> None:
    last = data["comp"] == data["sizes"].shape[0] - 1
    cumulative, discounted = data["cumulative_scores"][last], data["discounted"][last]
    _check("GPOMDP_last_batch_loo", est.gpomdp_gradient(cumulative, discounted, baseline="loo"), data)
    _check("REINFORCE_last_batch_loo", est.reinforce_gradient(cumulative[:, -1], data["returns"][last]), data)
