"""
The model-estimation experiments of the paper (Fig. 2, Sections 6.2-6.3, Appendix D.2-D.3), one learner at a time.

The variants, their settings (the paper's) and their source data are those of the ``cartpole-models`` and
``minigolf-models`` scenarios of :mod:`sb3_mistransfer.experiments.scenarios`, their one definition
(``python -m sb3_mistransfer.experiments run cartpole-models`` runs them over seeds). This module builds the learner
of one variant and seed exactly as the runner does (e.g. to time it, see ``benchmarks/model_estimators.py``) and
makes a short smoke run of every variant:

    python -m sb3_mistransfer.experiments.unknown_dynamics --env minigolf --episodes 20 --eval-episodes 5

Variant keys (``variants(env)``): cart-pole (PD-MIS, the paper's choice) ``pd-mis-ideal``, ``pd-mis-discrete``,
``pd-mis-gp``, ``pd-mis-rkhs``, ``pd-mis-estimated-sources``, ``pd-mis-sr`` (sample reuse), ``gpomdp-10`` (the
paper's baseline), ``gpomdp-3`` (batch ``n_min``: as many gradient steps per episode as the MIS learners) and
``pd-mis-pseudo-likelihood`` (the authors' deterministic cart-pole); minigolf (PDCV) the same with ``pdcv-`` and
``gpomdp-5``.
"""

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer.dataset import TrajectoryDataset
from sb3_mistransfer.experiments.runs import run_seeds, target_kwargs
from sb3_mistransfer.experiments.scenarios import CARTPOLE_CANDIDATES, LQG_CANDIDATES, Scenario, get_scenario
from sb3_mistransfer.mis_gpomdp import MISGPOMDP

#: task family -> scenario
SCENARIOS = {"cartpole": "cartpole-models", "minigolf": "minigolf-models"}

__all__ = ["CARTPOLE_CANDIDATES", "LQG_CANDIDATES", "SCENARIOS", "make_model", "make_sources", "run", "variants"]


def scenario_of(env: str) -> Scenario:
    """:return: the scenario of ``"cartpole"`` or ``"minigolf"``."""
    if env not in SCENARIOS:
        raise ValueError(f"unknown env {env!r}; expected one of {sorted(SCENARIOS)}")
    return get_scenario(SCENARIOS[env])


def variants(env: str) -> list[str]:
    """:return: the keys of the scenario's learner variants."""
    return [v.key for v in scenario_of(env).variants if v.kind == "learner"]


def make_sources(env: str, variant: str, seed: int) -> TrajectoryDataset | None:
    """:return: the source data of ``variant`` for run ``seed`` (None for a variant without sources)."""
    scenario = scenario_of(env)
    recipe = scenario.variant(variant).sources
    return None if recipe is None else scenario.sources[recipe].build(run_seeds(seed)[0])


def make_model(env: str, variant: str, seed: int, sources: TrajectoryDataset | None = None) -> MISGPOMDP:
    """
    The learner of one variant and run seed, as the scenario runner builds it.

    :param env: ``"cartpole"`` or ``"minigolf"``
    :param variant: a key of :func:`variants`
    :param seed: run seed (the runner derives the sources' and the learner's seeds from it)
    :param sources: the run's source data (built with :func:`make_sources` when the variant has sources and none are
        given; variants without sources ignore it)
    :return: the model
    """
    scenario = scenario_of(env)
    spec = scenario.variant(variant)
    if spec.sources is None:
        sources = None
    elif sources is None:
        sources = make_sources(env, variant, seed)
    target = gym.make(scenario.env_id, **target_kwargs(scenario, spec))
    policy, params = scenario.learner(spec)
    return MISGPOMDP(policy, target, sources=sources, seed=run_seeds(seed)[1], **params)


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
    :param variant: a key of :func:`variants`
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
    parser.add_argument("--env", choices=sorted(SCENARIOS), default="cartpole", help="task family (default cartpole)")
    parser.add_argument("--variants", nargs="+", default=None, help="variant keys to run (default: all of the env)")
    parser.add_argument("--episodes", type=int, default=30, help="target-episode budget per run (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="run seed, also of the source tasks (default 0)")
    parser.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes (default 20)")
    args = parser.parse_args(argv)
    keys = args.variants or variants(args.env)
    unknown = sorted(set(keys) - set(variants(args.env)))
    if unknown:
        parser.error(f"unknown variants {unknown}; {args.env} has {variants(args.env)}")
    built: dict[str | None, TrajectoryDataset | None] = {}  # sources per recipe, shared by the variants
    print(f"| {args.env} variant | wall time (s) | episodes | iterations | final return |")
    print("|---|---|---|---|---|")
    for key in keys:
        recipe = scenario_of(args.env).variant(key).sources
        if recipe not in built:
            built[recipe] = make_sources(args.env, key, args.seed)
        result = run(args.env, key, args.seed, args.episodes, args.eval_episodes, built[recipe])
        print(
            f"| {key} | {result.seconds:.1f} | {result.episodes} | {result.iterations} | {result.final_return:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
