"""
Does transfer help on *your* env? ``compare`` runs a transfer learner, the same learner without the sources (sample
reuse) and GPOMDP on a target task over a few seeds and a small step grid, chooses each learner's step once by the
area under its learning curve, and prints the transfer metrics (area, time to threshold, final return, all on fresh
evaluation episodes) with paired confidence intervals. Python API::

    from sb3_mistransfer.experiments.compare import compare

    result = compare("Pendulum-v1", target={"g": 10.0}, source_tasks=[{"g": 8.0}, {"g": 12.0}],
                     behaviour_params=[[0.0, 0.0, 0.0], [-1.0, 0.0, -0.5]],
                     model_estimator="gp", source_models="estimated", workers=2)
    print(result.text)

The runs go through the scenario runner (process pool or Ray, resumable results folder), so every run is a CSV of
the same format as the paper scenarios', and ``report`` reads the folder too.
"""

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_mistransfer.experiments.formatting import fmt
from sb3_mistransfer.experiments.results import load_results
from sb3_mistransfer.experiments.runner import RunSummary, run_scenario
from sb3_mistransfer.experiments.scenarios import Panel, Scenario, ScenarioError, Variant, step_size_key
from sb3_mistransfer.experiments.sources import FixedTasks, SavedDataset, SourceRecipe
from sb3_mistransfer.experiments.transfer import Learner, curve_spec, learners, run_curve, transfer_tables

#: defaults of :func:`compare` (sized so that Pendulum-v1 with GP models runs in minutes on 2 cores)
DEFAULTS: dict[str, Any] = {
    "estimator": "PD-MIS",
    "step_sizes": (1e-2, 3e-2),
    "optimizer": "adam",
    "seeds": 3,
    "budget": 150,
    "n_min": 5,
    "ess_min": 10,
    "gpomdp_batch": 5,
    "episodes_per_pair": 10,
    "evaluation_every": 25,
    "evaluation_episodes": 10,
}


def comparison_scenario(
    env_id: str,
    target: Mapping[str, Any] | None = None,
    source_tasks: Sequence[Mapping[str, Any]] | None = None,
    behaviour_params: Sequence[Sequence[float]] | None = None,
    dataset: str | Path | None = None,
    estimator: str = DEFAULTS["estimator"],
    model_estimator: str | None = None,
    model_estimator_kwargs: Mapping[str, Any] | None = None,
    source_models: str | None = None,
    step_sizes: Sequence[float] = DEFAULTS["step_sizes"],
    optimizer: str = DEFAULTS["optimizer"],
    budget: int = DEFAULTS["budget"],
    seeds: int = DEFAULTS["seeds"],
    n_min: int = DEFAULTS["n_min"],
    ess_min: float = DEFAULTS["ess_min"],
    gpomdp_batch: int = DEFAULTS["gpomdp_batch"],
    episodes_per_pair: int = DEFAULTS["episodes_per_pair"],
    evaluation_every: int = DEFAULTS["evaluation_every"],
    evaluation_episodes: int = DEFAULTS["evaluation_episodes"],
    thresholds: Sequence[float] = (),
    policy_kwargs: Mapping[str, Any] | None = None,
) -> Scenario:
    """
    The comparison as a scenario: transfer, sample reuse and GPOMDP at every step size.

    :param env_id: gymnasium id of the target and the source tasks
    :param target: the target task's ``gym.make`` kwargs
    :param source_tasks: ``gym.make`` kwargs of each source task (with ``behaviour_params``)
    :param behaviour_params: flat parameters of each behaviour policy (every task with every policy)
    :param dataset: a saved ``TrajectoryDataset`` instead of ``source_tasks`` and ``behaviour_params``
    :param estimator: the transfer estimator (its sample-reuse twin uses the same one without sources)
    :param model_estimator: target-model estimator of the transfer learner (``"gp"`` etc. for envs without exact
        transition densities)
    :param model_estimator_kwargs: its settings
    :param source_models: ``"known"`` or ``"estimated"`` (sources without exact densities)
    :param step_sizes: the step grid of every learner
    :param optimizer: ``"adam"`` or ``"sgd"``
    :param budget: target episodes per run
    :param seeds: seeds per learner and step (source data collected afresh per seed)
    :param n_min: minimum episodes per iteration of the MIS learners
    :param ess_min: their target ESS
    :param gpomdp_batch: GPOMDP's batch (episodes)
    :param episodes_per_pair: source episodes per (task, behaviour policy)
    :param evaluation_every: the current policy is evaluated every this many target episodes
    :param evaluation_episodes: on this many fresh episodes (not counted in the budget)
    :param thresholds: return thresholds of the time-to-threshold metric (empty: decided from the results, see
        :func:`default_threshold`)
    :param policy_kwargs: ``LinearPolicy`` kwargs of every learner (and of the behaviour policies)
    :return: the scenario
    """
    recipe: SourceRecipe
    if dataset is not None:
        if source_tasks or behaviour_params:
            raise ScenarioError("give either a dataset or source tasks with behaviour policies, not both")
        recipe = SavedDataset(env_id, str(dataset))
    else:
        if not source_tasks or not behaviour_params:
            raise ScenarioError("compare needs source tasks and behaviour policies (or a saved dataset)")
        recipe = FixedTasks(
            env_id,
            tuple(dict(task) for task in source_tasks),
            tuple(tuple(float(x) for x in params) for params in behaviour_params),
            int(episodes_per_pair),
            policy_kwargs=dict(policy_kwargs or {}),
        )
    if not step_sizes:
        raise ScenarioError("compare needs at least one step size")
    models: dict[str, Any] = {}
    if model_estimator is not None:
        models["model_estimator"] = model_estimator
    if model_estimator_kwargs:
        models["model_estimator_kwargs"] = dict(model_estimator_kwargs)
    if source_models is not None:
        models["source_models"] = source_models
    rows: tuple[tuple[str, str, str, str | None, dict[str, Any]], ...] = (
        ("transfer", f"{estimator} with sources", estimator, "sources", models),
        ("sample-reuse", f"{estimator} sample reuse", estimator, None, {}),
        ("gpomdp", f"GPOMDP (batch {gpomdp_batch})", "GPOMDP", None, {"batch_episodes": int(gpomdp_batch)}),
    )
    variants = tuple(
        Variant(
            key=step_size_key(key, optimizer, rate),
            label=f"{label}, {optimizer} {rate:.0e}",
            role="paper" if key == "transfer" else "control",
            estimator=name,
            params={"optimizer": optimizer, "learning_rate": float(rate), **extra},
            sources=sources,
            group=label,
        )
        for key, label, name, sources, extra in rows
        for rate in step_sizes
    )
    defaults: dict[str, Any] = {"adaptive_batch": True, "n_min": int(n_min), "ess_min": float(ess_min)}
    if policy_kwargs:
        defaults["policy_kwargs"] = dict(policy_kwargs)
    return Scenario(
        name="compare",
        title=f"Transfer on {env_id}: transfer, sample reuse and GPOMDP",
        figure="compare",
        description=(
            f"Target {env_id} {json.dumps(dict(target or {}), sort_keys=True)}; sources {json.dumps(recipe.config())}; "
            f"{estimator} with and without the sources and GPOMDP (batch {gpomdp_batch}), {optimizer} steps "
            f"{', '.join(f'{r:g}' for r in step_sizes)}; curve: the current policy's mean return on "
            f"{evaluation_episodes} fresh episodes every {evaluation_every} target episodes."
        ),
        env_id=env_id,
        env_kwargs=dict(target or {}),
        learner_defaults=defaults,
        sources={"sources": recipe},
        variants=variants,
        budget=int(budget),
        seeds=int(seeds),
        panels=(Panel("eval_return", "return on fresh episodes"),),
        headline="eval_return",
        higher_is_better=True,
        kind="step-sizes",
        evaluation_episodes=int(evaluation_episodes),
        evaluation_every=int(evaluation_every),
        curve="eval_return",
        thresholds=tuple(float(t) for t in thresholds),
        jumpstart_episodes=int(evaluation_every),
    )


def default_threshold(config: Mapping[str, Any], found: Sequence[Learner], runs: Mapping[str, Any]) -> float:
    """
    The default return threshold: half-way from the initial policy's return (the mean of every run's first
    evaluation) to the best learner's mean final return (each at its step chosen by area), at 3 significant digits.

    :return: the threshold (NaN when no run has a finite curve)
    """
    spec = curve_spec(config)
    assert spec is not None
    starts = [run_curve(r, spec)[0] for records in runs.values() for r in records]
    finals = [np.mean([m.final for m in learner.metrics[learner.chosen].values()]) for learner in found]
    starts = [s for s in starts if math.isfinite(s)]
    finals = [f for f in finals if math.isfinite(f)]
    if not starts or not finals:
        return math.nan
    return float(f"{(np.mean(starts) + max(finals)) / 2:.3g}")  # a round number: it is a band, not a measurement


@dataclass
class Comparison:
    """
    What :func:`compare` found.

    :param out: the results folder
    :param summary: what the runner did
    :param learners: the three learners with their metrics (each at its step chosen by area: ``chosen``)
    :param threshold: the return threshold of the time-to-threshold metric
    :param tables: (caption, markdown table) pairs
    :param verdict: one line: what transfer bought against the best no-transfer learner
    """

    out: Path
    summary: RunSummary
    learners: list[Learner]
    threshold: float
    tables: list[tuple[str, str]]
    verdict: str

    @property
    def text(self) -> str:
        """The tables and the verdict, as printed by the command."""
        parts = [f"{caption}\n\n{markdown}\n" for caption, markdown in self.tables]
        return "\n".join(parts) + "\n" + self.verdict + "\n"


def verdict(found: Sequence[Learner], higher_is_better: bool = True) -> str:
    """:return: one line on the transfer learner's area against the best no-transfer learner's, paired by seed."""
    from sb3_mistransfer.experiments.metrics import paired_difference

    transfer = [x for x in found if x.transfer]
    baselines = [x for x in found if not x.transfer]
    if not transfer or not baselines:
        return "Transfer: nothing to compare (a learner is missing)."

    def area(learner: Learner) -> dict[int, float]:
        return {seed: m.area for seed, m in learner.metrics[learner.chosen].items()}

    sign = 1.0 if higher_is_better else -1.0
    best = max(baselines, key=lambda b: sign * float(np.mean(list(area(b).values()))))
    learner = transfer[0]
    difference = paired_difference(area(learner), area(best), higher_is_better)
    if difference.n < 2:
        return f"Transfer: too few seeds to judge ({difference.n})."
    words = {
        "better": "helps",
        "worse": "hurts",
        "no significant difference": "makes no significant difference",
    }.get(difference.verdict, difference.verdict)
    return (
        f"Transfer {words} here: {learner.name} minus {best.name} (the best learner without sources) in area "
        f"(mean fresh-episode return over the budget): {fmt(difference.mean)} ± {fmt(difference.half_width, 2)} "
        f"(paired over {difference.n} seeds, 95%)."
    )


def compare(
    env_id: str,
    out: str | Path | None = None,
    workers: int = 1,
    backend: str = "process",
    progress: bool = False,
    cache_dir: str | Path | None = None,
    **settings: Any,
) -> Comparison:
    """
    Run (or resume) the comparison and tabulate it.

    :param env_id: gymnasium id of the target and the source tasks
    :param out: results folder (default ``results/compare-<env id>``)
    :param workers: parallel runs (0: in this process)
    :param backend: ``"process"`` or ``"ray"``
    :param progress: show the runner's progress
    :param cache_dir: source dataset cache
    :param settings: :func:`comparison_scenario`'s keyword arguments
    :return: the comparison
    """
    scenario = comparison_scenario(env_id, **settings)
    folder = Path(out) if out is not None else Path("results") / f"compare-{env_id.replace('/', '-')}"
    summary = run_scenario(
        scenario.name,
        folder,
        seeds=scenario.seeds,
        workers=workers,
        budget=scenario.budget,
        backend=backend,
        cache_dir=None if cache_dir is None else Path(cache_dir),
        progress=progress,
        definition=scenario,
    )
    if not summary.ok:
        raise ScenarioError(f"compare: {len(summary.failed)} run(s) failed: {next(iter(summary.failed.values()))}")
    config, runs = load_results(folder)
    spec = curve_spec(config)
    assert spec is not None
    found = learners(config, runs, spec)
    threshold = scenario.thresholds[0] if scenario.thresholds else default_threshold(config, found, runs)
    if math.isfinite(threshold):
        config = {**config, "thresholds": [threshold]}
    tables = transfer_tables(config, runs)
    return Comparison(folder, summary, found, threshold, tables, verdict(found))


__all__ = ["DEFAULTS", "Comparison", "compare", "comparison_scenario", "default_threshold", "verdict"]
