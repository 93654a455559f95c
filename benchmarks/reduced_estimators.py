"""
What the surrogate form's reduced baselines cost in variance: for policies with more than 128 gradient coordinates
the estimators run in the surrogate form, where PDCV, CV, GPOMDP and REINFORCE fit one scalar baseline per step
(per trajectory) instead of one per coordinate, and PDCV and CV drop the mixture control variates. Here both forms
run on the same data (``dense_scores`` forced) over independent replications, and the total variance (trace of the
covariance of the gradient estimates) is printed relative to PD-MIS (no baseline, no control variate: the same in
both forms).

Each replication collects, with its own seed, 10 target-task episodes at the evaluated policy and 10 episodes for
each of 2 behaviour policies (perturbations of it) in each of 2 other tasks; transfer estimators use all 50, GPOMDP
and REINFORCE the 10 target episodes.

    python benchmarks/reduced_estimators.py                   # 100 replications per problem
    python benchmarks/reduced_estimators.py --replications 30
"""

import argparse
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repository's packages first (tests/envs would shadow `envs`)

#: name -> (env id, source tasks, policy kwargs, scale of the evaluated parameters)
PROBLEMS: dict[str, tuple[str, list[dict[str, float]], dict[str, Any], float]] = {
    "LQG, MLP [8]": ("mistransfer/LQG1D-v0", [{"A": 0.95, "B": 1.05}, {"A": 1.05, "B": 0.95}], {"net_arch": [8]}, 0.3),
    "cart-pole, MLP [16, 16]": (
        "mistransfer/ContinuousCartPole-v0",
        [{"masscart": 0.8}, {"masscart": 1.3}],
        {"net_arch": [16, 16]},
        0.3,
    ),
    "discrete cart-pole, MLP [16, 16]": (
        "mistransfer/DiscreteCartPole-v0",
        [{"masscart": 0.8}, {"masscart": 1.3}],
        {"net_arch": [16, 16]},
        0.3,
    ),
}
#: label -> (estimator, dense_scores)
FORMS = {
    "PD-MIS": ("PD-MIS", True),
    "PDCV dense": ("PDCV", True),
    "PDCV reduced": ("PDCV", False),
    "CV dense": ("CV", True),
    "CV reduced": ("CV", False),
    "GPOMDP dense": ("GPOMDP", True),
    "GPOMDP reduced": ("GPOMDP", False),
    "REINFORCE dense": ("REINFORCE", True),
    "REINFORCE reduced": ("REINFORCE", False),
}


def replicate(name: str, n_reps: int, seed: int) -> dict[str, np.ndarray]:
    import envs  # noqa: F401  (registers the env ids)
    from sb3_mistransfer import MISGPOMDP, collect_dataset

    env_id, tasks, policy_kwargs, scale = PROBLEMS[name]
    probe = MISGPOMDP("MlpPolicy", env_id, policy_kwargs=policy_kwargs, seed=seed)
    rng = np.random.default_rng(seed)
    theta = scale * rng.standard_normal(probe.get_policy_params().shape)
    behaviours = [theta + 0.1 * scale * rng.standard_normal(theta.shape) for _ in range(2)]
    estimates: dict[str, list[np.ndarray]] = {label: [] for label in FORMS}
    for rep_seed in np.random.SeedSequence(seed).generate_state(n_reps):
        seeds = np.random.SeedSequence(int(rep_seed)).generate_state(2)
        kwargs = {"policy": "MlpPolicy", "policy_kwargs": policy_kwargs}
        target = collect_dataset(env_id, [{}], [theta], 10, seed=int(seeds[0]), **kwargs)
        sources = collect_dataset(env_id, tasks, behaviours, 10, seed=int(seeds[1]), **kwargs)
        model = MISGPOMDP("MlpPolicy", env_id, sources=target.merge(sources), policy_kwargs=policy_kwargs, seed=0)
        model.set_policy_params(theta)
        for label, (estimator, dense) in FORMS.items():
            model.estimator, model.dense_scores = estimator, dense
            estimates[label].append(model.estimate_gradient())
    return {label: np.array(values) for label, values in estimates.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--replications", type=int, default=100, help="replications per problem (default 100)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    rows = []
    for name in PROBLEMS:
        start = time.perf_counter()
        estimates = replicate(name, args.replications, args.seed)
        base = float(np.trace(np.cov(estimates["PD-MIS"].T)))
        ratios = {label: float(np.trace(np.cov(values.T))) / base for label, values in estimates.items()}
        rows.append((name, estimates["PD-MIS"].shape[1], ratios, time.perf_counter() - start))
    print(f"Total variance of the gradient estimates relative to PD-MIS, {args.replications} replications per problem")
    print("| problem | coordinates | " + " | ".join(FORMS) + " |")
    print("|---|---|" + "---|" * len(FORMS))
    for name, dim, ratios, _ in rows:
        print(f"| {name} | {dim} | " + " | ".join(f"{ratios[label]:.3g}" for label in FORMS) + " |")
    print("seconds per problem: " + ", ".join(f"{name} {seconds:.0f}" for name, _, _, seconds in rows))


if __name__ == "__main__":
    main()
