"""
The model-estimation experiments of the paper (Fig. 2, Section 6.2-6.3, Appendix D.2-D.3): every variant's
MISGPOMDP configuration with the paper's settings, importable by runners, and a small command-line smoke run.

    python -m sb3_mistransfer.experiments.unknown_dynamics --env cartpole --episodes 30 --seed 0
    python -m sb3_mistransfer.experiments.unknown_dynamics --env minigolf --variants ideal gp --episodes 60

Variants (:data:`FIG2_VARIANTS`): ``ideal`` (exact target model), ``discrete`` (posterior over the paper's candidate
tasks; minigolf: the run's source tasks), ``rkhs`` (MSE-aware, Prop. 4.2), ``gp`` (plug-in GP), ``estimated_sources``
(source models fitted from their data, Remark 4.1, with the MSE-aware target model), ``sample_reuse`` (no sources),
``gpomdp`` (batch 10, the paper's baseline) and ``gpomdp_nmin`` (batch ``n_min``: as many gradient steps per
episode as the MIS learners). Cart-pole uses PD-MIS, minigolf PDCV (the paper's choice for each).

Source data: 5 tasks drawn per run from the paper's ranges with the run's seed (:data:`SOURCES`, the inline specs
of ``zoo_configs/mis_gpomdp.yml``, built with :func:`sb3_mistransfer.zoo.sources.plan_inline`).
"""

import argparse
import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.dataset import TrajectoryDataset
from sb3_mistransfer.mis_gpomdp import MISGPOMDP
from sb3_mistransfer.zoo.sources import plan_inline

ENV_IDS = {"cartpole": "mistransfer/ContinuousCartPole-v0", "minigolf": "mistransfer/Minigolf-v0"}

#: discrete candidate tasks (cart mass, pole half-length) of Appendix D.2
CARTPOLE_CANDIDATES = [
    {"masscart": m, "length": length}
    for m, length in [(1.0, 0.5), (0.8, 0.3), (1.2, 0.7), (1.1, 0.6), (0.9, 0.4), (0.9, 0.6), (1.1, 0.4), (1.5, 1.0)]
]
#: discrete candidate tasks (A, B) of the LQG experiments
LQG_CANDIDATES = [
    {"A": a, "B": b} for a, b in [(1, 1), (1.5, 1), (0.5, 1), (1.2, 0.8), (0.8, 1.2), (1.1, 0.9), (0.9, 1.1), (1.5, 0.5)]
]

#: source data per run (seed null: drawn with the run's seed), as in zoo_configs/mis_gpomdp.yml
SOURCES: dict[str, dict[str, Any]] = {
    "cartpole": {
        "sampler": {"masscart": [0.8, 1.2], "length": [0.3, 0.7]},
        "n_tasks": 5,
        "seed": None,
        # stand-in for "10 GPOMDP iterates per task": gains k/10 * [0.1, 0.5, 3.0, 1.0], k = 1..10
        "policy_params": [[round(k * g / 10, 3) for g in (0.1, 0.5, 3.0, 1.0)] for k in range(1, 11)],
        "episodes_per_pair": 10,
    },
    "minigolf": {
        "sampler": {"putter_length": [0.7, 1.0], "friction": [0.065, 0.196], "hole_size": [0.10, 0.15]},
        "n_tasks": 5,
        "seed": None,
        # 10 fixed policies of increasing quality: k/10 * the least-squares fit of the target's hole-in-one speed
        "policy_params": [[round(k * v / 10, 3) for v in (0.734, 11.801, -12.044, 5.670)] for k in range(1, 11)],
        "episodes_per_pair": 40,
    },
}

MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}

#: settings shared by the transfer variants (Table 1)
COMMON: dict[str, dict[str, Any]] = {
    "cartpole": {"estimator": "PD-MIS", "optimizer": "sgd", "learning_rate": 1e-3, "n_min": 3, "ess_min": 20},
    "minigolf": {
        "estimator": "PDCV",
        "optimizer": "adam",
        "learning_rate": 1e-2,
        "n_min": 5,
        "ess_min": 20,
        "policy_kwargs": MINIGOLF_POLICY,
    },
}

# GP settings: cart-pole rho = 1, Lambda = I, 250 samples, R = 20; minigolf hyper-parameters fitted on the source
# samples, 1000 samples, R = 50 (Appendix D.2, D.3, Table 1). The RKHS coefficients of cart-pole are the paper's
# rebalanced ones (Appendix D.2).
_CARTPOLE_GP = {"rho": 1.0, "lengthscales": 1.0, "max_gp_samples": 250}
_MINIGOLF_GP = {"fit_hyperparameters": "sources", "max_gp_samples": 1000}
_CARTPOLE_RKHS = {**_CARTPOLE_GP, "n_sim": 20, "coefficients": "rebalanced"}
_MINIGOLF_RKHS = {**_MINIGOLF_GP, "n_sim": 50}

#: every variant's MISGPOMDP keyword arguments on top of :data:`COMMON` (``sources``: whether it uses the sources)
FIG2_VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "cartpole": {
        "ideal": {"model_estimator": "ideal"},
        "discrete": {
            "model_estimator": "discrete",
            "model_estimator_kwargs": {"candidates": CARTPOLE_CANDIDATES, "n_sim": 20},
        },
        "rkhs": {"model_estimator": "rkhs", "model_estimator_kwargs": _CARTPOLE_RKHS},
        "gp": {"model_estimator": "gp", "model_estimator_kwargs": _CARTPOLE_GP},
        "estimated_sources": {
            "model_estimator": "rkhs",
            "model_estimator_kwargs": _CARTPOLE_RKHS,
            "source_models": "estimated",
            "source_model_kwargs": {**_CARTPOLE_GP, "max_gp_samples": 1000},
        },
        "sample_reuse": {"sources": False},
        "gpomdp": {"sources": False, "estimator": "GPOMDP", "batch_episodes": 10},
        "gpomdp_nmin": {"sources": False, "estimator": "GPOMDP", "batch_episodes": 3},
    },
    "minigolf": {
        "ideal": {"model_estimator": "ideal"},
        "discrete": {"model_estimator": "discrete", "model_estimator_kwargs": {"candidates": "sources", "n_sim": 50}},
        "rkhs": {"model_estimator": "rkhs", "model_estimator_kwargs": _MINIGOLF_RKHS},
        "gp": {"model_estimator": "gp", "model_estimator_kwargs": _MINIGOLF_GP},
        "estimated_sources": {
            "model_estimator": "rkhs",
            "model_estimator_kwargs": _MINIGOLF_RKHS,
            "source_models": "estimated",
            "source_model_kwargs": _MINIGOLF_GP,
        },
        "sample_reuse": {"sources": False},
        "gpomdp": {"sources": False, "estimator": "GPOMDP", "batch_episodes": 10},
        "gpomdp_nmin": {"sources": False, "estimator": "GPOMDP", "batch_episodes": 5},
    },
}


def variant_kwargs(env: str, variant: str) -> tuple[dict[str, Any], bool]:
    """
    :param env: ``"cartpole"`` or ``"minigolf"``
    :param variant: a key of ``FIG2_VARIANTS[env]``
    :return: MISGPOMDP keyword arguments (a fresh copy) and whether the variant uses the source data
    """
    if env not in FIG2_VARIANTS:
        raise ValueError(f"unknown env {env!r}; expected one of {sorted(FIG2_VARIANTS)}")
    if variant not in FIG2_VARIANTS[env]:
        raise ValueError(f"unknown variant {variant!r}; expected one of {list(FIG2_VARIANTS[env])}")
    kwargs = copy.deepcopy({**COMMON[env], **FIG2_VARIANTS[env][variant]})
    uses_sources = bool(kwargs.pop("sources", True))
    if kwargs["estimator"] == "GPOMDP":
        kwargs.pop("n_min"), kwargs.pop("ess_min")
    return kwargs, uses_sources


def make_sources(env: str, seed: int) -> TrajectoryDataset:
    """:return: the source dataset of one run (tasks drawn with ``seed``)."""
    return plan_inline(SOURCES[env], ENV_IDS[env], run_seed=seed, policy_kwargs=COMMON[env].get("policy_kwargs")).build()


def make_model(env: str, variant: str, seed: int, sources: TrajectoryDataset | None = None, **overrides: Any) -> MISGPOMDP:
    """
    The learner of one variant.

    :param env: ``"cartpole"`` or ``"minigolf"``
    :param variant: a key of ``FIG2_VARIANTS[env]``
    :param seed: run seed
    :param sources: the run's source data (built with :func:`make_sources` when needed and not given)
    :param overrides: extra MISGPOMDP keyword arguments
    :return: the model
    """
    kwargs, uses_sources = variant_kwargs(env, variant)
    if uses_sources and sources is None:
        sources = make_sources(env, seed)
    return MISGPOMDP("LinearPolicy", ENV_IDS[env], sources=sources if uses_sources else None, seed=seed, **kwargs, **overrides)


class EpisodeBudget(BaseCallback):
    """Stops training once ``episodes`` target episodes were collected (the batch that crosses it is kept)."""

    def __init__(self, episodes: int) -> None:
        super().__init__()
        self.episodes = int(episodes)
        self.collected = 0

    def _on_rollout_end(self) -> None:
        self.collected += int(self.model.batch_size_episodes)  # type: ignore[attr-defined]

    def _on_step(self) -> bool:
        return self.collected < self.episodes


@dataclass
class SmokeResult:
    """One run: wall time, target episodes, final return (mean over evaluation episodes of the stochastic policy)."""

    env: str
    variant: str
    seed: int
    seconds: float
    episodes: int
    iterations: int
    final_return: float
    diagnostics: dict[str, float]


def run(
    env: str, variant: str, seed: int, episodes: int, eval_episodes: int = 20, sources: TrajectoryDataset | None = None
) -> SmokeResult:
    """
    Learn for about ``episodes`` target episodes, then evaluate the stochastic policy.

    :param env: ``"cartpole"`` or ``"minigolf"``
    :param variant: a key of ``FIG2_VARIANTS[env]``
    :param seed: run seed
    :param episodes: target-episode budget
    :param eval_episodes: evaluation episodes
    :param sources: the run's source data (default: built from the seed)
    :return: the result
    """
    model = make_model(env, variant, seed, sources)
    budget = EpisodeBudget(episodes)
    start = time.perf_counter()
    model.learn(total_timesteps=10**9, callback=budget)
    seconds = time.perf_counter() - start
    vec_env = model.get_env()
    assert vec_env is not None
    returns, _ = evaluate_policy(
        model, vec_env, n_eval_episodes=eval_episodes, deterministic=False, return_episode_rewards=True
    )
    estimator = model.target_model_estimator
    return SmokeResult(
        env,
        variant,
        seed,
        seconds,
        budget.collected,
        int(model._n_updates),
        float(np.mean(returns)),
        {} if estimator is None else estimator.diagnostics(),
    )


def main(argv: Sequence[str] | None = None) -> None:
    """:param argv: command-line arguments"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(FIG2_VARIANTS), default="cartpole", help="task family (default cartpole)")
    parser.add_argument("--variants", nargs="+", default=None, help="variants to run (default: all of the env)")
    parser.add_argument("--episodes", type=int, default=30, help="target-episode budget per run (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="run seed, also of the source tasks (default 0)")
    parser.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes (default 20)")
    args = parser.parse_args(argv)
    variants = args.variants or list(FIG2_VARIANTS[args.env])
    sources = make_sources(args.env, args.seed)
    print(f"| {args.env} variant | wall time (s) | episodes | iterations | final return |")
    print("|---|---|---|---|---|")
    for variant in variants:
        result = run(args.env, variant, args.seed, args.episodes, args.eval_episodes, sources)
        print(
            f"| {variant} | {result.seconds:.1f} | {result.episodes} | {result.iterations} | {result.final_return:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
