"""The MSE-aware RKHS model (Proposition 4.2): its closed form, and where its solution lies."""

from typing import Any

import numpy as np
import pytest
import scipy.optimize

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset, collect_dataset
from sb3_mistransfer.models.gaussian_process import squared_exponential
from sb3_mistransfer.models.rkhs import KernelExpansionModel, RKHSModelEstimator, bound_coefficients, rkhs_coefficients

LQG = "mistransfer/LQG1D-v0"


def objective_11(
    a: np.ndarray,
    gram: np.ndarray,
    w: np.ndarray,
    sources: list[np.ndarray],
    alphas: list[float],
    fbar: np.ndarray,
    k1: float,
    k2: float,
    lam: float,
    n_sim: int,
) -> float:
    """Eq. (11) over f = K a, written term by term with every source j separately."""
    f = gram @ a
    variance = sum(alpha * np.sum(w * (f - fj) ** 2) for alpha, fj in zip(alphas, sources, strict=True))
    return float((k1 * variance + k2 * np.sum((f - fbar) ** 2)) / n_sim + lam * a @ gram @ a)


def small_instance(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(-2, 2, size=(12, 1)), axis=0)
    gram = squared_exponential(x, x, 1.0, np.array([0.3]))
    return {
        "x": x,
        "gram": gram,
        "w": rng.uniform(0.2, 3.0, size=12),
        "sources": [np.sin(x[:, 0]) + 0.3 * j for j in range(3)],
        "alphas": [0.3, 0.2, 0.1],  # alpha_src = 0.6, alpha_tgt = 0.4
        "fbar": np.cos(x[:, 0]),
        "k1": 2.0,
        "k2": 0.7,
        "lam": 0.05,
        "n_sim": 3,
    }


@pytest.mark.parametrize("seed", [0, 1])
def test_closed_form_minimises_objective_11(seed: int) -> None:
    p = small_instance(seed)
    source_mean = sum(alpha * fj for alpha, fj in zip(p["alphas"], p["sources"], strict=True))[:, None]
    closed = rkhs_coefficients(
        p["gram"], p["w"], source_mean, sum(p["alphas"]), p["fbar"][:, None], p["k1"], p["k2"], p["lam"], 1.0 / p["n_sim"]
    )[:, 0]
    args = (p["gram"], p["w"], p["sources"], p["alphas"], p["fbar"], p["k1"], p["k2"], p["lam"], p["n_sim"])
    brute = scipy.optimize.minimize(objective_11, np.zeros(12), args=args, method="BFGS", options={"gtol": 1e-10}).x
    queries = np.linspace(-2.5, 2.5, 9)[:, None]
    cross = squared_exponential(queries, p["x"], 1.0, np.array([0.3]))
    np.testing.assert_allclose(p["gram"] @ closed, p["gram"] @ brute, atol=1e-5)  # f at the representer points
    np.testing.assert_allclose(cross @ closed, cross @ brute, atol=1e-5)  # and between them
    assert objective_11(closed, *args) <= objective_11(brute, *args) + 1e-9

    # The formula as printed (alpha_tgt where the derivative gives sum_src alpha_j) is not the minimiser.
    printed = rkhs_coefficients(
        p["gram"], p["w"], source_mean, 1.0 - sum(p["alphas"]), p["fbar"][:, None], p["k1"], p["k2"], p["lam"], 1 / p["n_sim"]
    )[:, 0]
    assert objective_11(printed, *args) > objective_11(closed, *args) + 1e-3


def test_bound_coefficients() -> None:
    # Proposition 4.1 with u(alpha_0) = 8 / (27 alpha_0), divided by d B^2 / sigma^2.
    k1, k2 = bound_coefficients(n=100, alpha_tgt=0.3, alpha_0=0.1)
    assert k1 == pytest.approx(8 / (27 * 0.1) / (2 * 100 * 0.9))
    assert k2 == pytest.approx(4 * 0.3 / 0.1**2)
    assert bound_coefficients(100, 0.0, 0.0) == (1.0, 0.0)  # no target data: the variance term alone


def test_bad_rkhs_settings() -> None:
    for kwargs, match in [
        ({"regularization": 0.0}, "lambda > 0"),
        ({"n_sim": 0}, "n_sim must be a positive integer"),
        ({"coefficients": "equal"}, "unknown coefficients 'equal'"),
        ({"max_points": 0}, "max_points must be a positive integer"),
    ]:
        with pytest.raises(ValueError, match=match):
            RKHSModelEstimator(**kwargs)


# -- where the solution lies --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lqg_sources() -> TrajectoryDataset:
    return collect_dataset(LQG, [{"A": 0.8}, {"A": 0.9}], [[-0.2], [-0.4]], episodes_per_pair=10, seed=0)


def distances(model: MISGPOMDP) -> dict[str, float]:
    """RMS distances at the representer points between f*, the GP mean fbar and the source mixture."""
    estimator = model.target_model_estimator
    assert isinstance(estimator, RKHSModelEstimator) and isinstance(estimator.model, KernelExpansionModel)
    points = estimator.model.points
    obs, actions = points[:, :1], points[:, 1:]
    buffer = model.trajectory_buffer
    sizes, tasks = buffer.component_sizes, np.array([c.task_index for c in buffer.components])
    source = sum(
        sizes[tasks == k].sum() * estimator._mean_targets(t.model, obs, actions) for k, t in enumerate(buffer.tasks) if k
    )
    source = source / sizes[tasks > 0].sum()
    f_star, f_bar = estimator.model.predict_targets(obs, actions), estimator.plugin.predict_targets(obs, actions)

    def rms(v: np.ndarray) -> float:
        return float(np.sqrt(np.mean(v**2)))

    return {"star_src": rms(f_star - source), "star_bar": rms(f_star - f_bar), "bar_src": rms(f_bar - source)}


def rkhs_model(sources: TrajectoryDataset, coefficients: str) -> MISGPOMDP:
    return MISGPOMDP(
        LQG,
        sources=sources,
        estimator="PD-MIS",
        model_estimator="rkhs",
        model_estimator_kwargs={"coefficients": coefficients, "rho": 3.0, "lengthscales": [5.0, 5.0]},
        policy_kwargs={"theta_init": [-0.3]},
        learning_rate=0.0,  # the same policy throughout: only the amount of target data changes
        adaptive_batch=False,
        batch_episodes=5,
        seed=0,
    )


def test_without_target_data_the_solution_is_the_source_mixture(lqg_sources: TrajectoryDataset) -> None:
    d = distances(rkhs_model(lqg_sources, "bound"))  # fitted on the sources only (alpha_tgt = 0, k2 = 0)
    assert d["star_src"] < 0.01 * d["bar_src"]


def test_bound_coefficients_follow_the_gp_mean_once_target_data_exist(lqg_sources: TrajectoryDataset) -> None:
    model = rkhs_model(lqg_sources, "bound")
    model.learn(100)  # 5 target episodes: k2 / k1 ~ 27 n already
    d = distances(model)
    assert d["star_bar"] < 0.01 * d["bar_src"]


def test_rebalanced_solution_moves_from_the_sources_to_the_gp_mean(lqg_sources: TrajectoryDataset) -> None:
    model = rkhs_model(lqg_sources, "rebalanced")
    model.learn(100)  # first batch: k1 = k2, the solution lies between the source mixture and fbar
    first = distances(model)
    assert first["star_src"] < first["bar_src"] and first["star_bar"] < first["bar_src"]
    assert first["star_bar"] > 0.2 * first["bar_src"]
    model.learn(1400, reset_num_timesteps=False)  # 75 target episodes: k1 = 20 / 95
    last = distances(model)
    assert last["star_bar"] < 0.2 * last["bar_src"]
    assert last["star_bar"] / last["bar_src"] < 0.5 * first["star_bar"] / first["bar_src"]


def test_importance_weights_of_the_simulated_target_mixture(lqg_sources: TrajectoryDataset) -> None:
    from sb3_mistransfer.models.simulation import Behaviour, mixture_log_weights, simulate

    model = rkhs_model(lqg_sources, "bound")
    model.learn(100)
    model.set_policy_params(np.array([-0.5]))
    model.batch_episodes = 2
    model.learn(40, reset_num_timesteps=False)  # two target batches, of 5 episodes at -0.3 and 2 at -0.5
    buffer = model.trajectory_buffer
    target = [c for c in buffer.components if c.task_index == 0]
    family = model.policy.density_family()
    current = Behaviour(family, np.array([-0.4]))
    rollouts = simulate(
        buffer.tasks[1].model.sample,
        buffer.observations[:6, 0],
        [current],
        np.zeros(6, dtype=int),
        20,
        np.random.default_rng(0),
    )
    log_w = mixture_log_weights(rollouts, current, target)
    # Direct: prod_l pi(-0.4) / sum_j (n_j / n_tgt) prod_l pi_j, with the sizes of the two batches.
    obs, act = rollouts.observations, rollouts.actions
    prefix = [np.cumsum(family.log_prob(np.array([p]), obs, act), axis=1) for p in (-0.4, *[c.params[0] for c in target])]
    sizes = np.array([c.size for c in target], dtype=float)
    assert sizes.tolist() == [5.0, 2.0]
    mixture = np.log(sum(s / sizes.sum() * np.exp(p) for s, p in zip(sizes, prefix[1:], strict=True)))
    np.testing.assert_allclose(log_w, prefix[0] - mixture, rtol=1e-10, atol=1e-10)
