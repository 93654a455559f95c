"""
The transfer metrics (:mod:`sb3_mistransfer.experiments.metrics`) of a results folder: per run on the target-episode
axis, per learner at the step size chosen once by area, and as tables.

A *learner* is a family of variants that differ only in their step size (and, for GPOMDP, its batch size): the
variants of one ``group`` of a step-size sweep, every GPOMDP variant of a scenario together, or a single variant.
Its step is the one with the best mean area over the seeds; every metric is reported at that step, and the
per-metric best over its grid in a second table (picking the step per metric lets an oscillating learner win one
metric by luck). Transfer learners (with source data) are paired by seed with every no-transfer learner (GPOMDP,
sample reuse) at their chosen steps.
"""

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_mistransfer.estimators import NO_TRANSFER_ESTIMATORS
from sb3_mistransfer.experiments.formatting import fmt, mean_pm, table
from sb3_mistransfer.experiments.metrics import (
    RunMetrics,
    best_key,
    censored,
    choose_by_area,
    mean_or_worst,
    metric_grid,
    paired_difference,
    run_metrics,
    step_curve,
    transfer_ratio,
    worst,
)
from sb3_mistransfer.experiments.results import RunRecord, mean_ci, variant_order
from sb3_mistransfer.experiments.scenarios import SCENARIOS

#: the column of the current policy's return on fresh evaluation episodes, and of the points it was measured for
EVALUATION, EVALUATION_POINT = "eval_return", "eval_at"


@dataclass(frozen=True)
class CurveSpec:
    """
    How a folder's learning curves are read.

    :param column: CSV column of the metric
    :param higher_is_better: its direction
    :param grid: target-episode counts 0 .. budget
    :param thresholds: time-to-threshold bands
    :param jumpstart: target episodes after which the jumpstart is read
    :param budget: target episodes
    """

    column: str
    higher_is_better: bool
    grid: np.ndarray
    thresholds: tuple[float, ...]
    jumpstart: float
    budget: int

    @property
    def fresh(self) -> bool:
        """Whether the curve is a return on fresh evaluation episodes (read at its evaluation points)."""
        return self.column == EVALUATION


def curve_spec(config: Mapping[str, Any]) -> CurveSpec | None:
    """
    :param config: a results folder's configuration (keys a folder written by an older version lacks are taken
        from the scenario of the same name)
    :return: how to read its curves; None when it has none (a return on fresh episodes measured only at the end)
    """
    scenario = SCENARIOS.get(str(config.get("scenario")))

    def setting(key: str, default: Any) -> Any:
        if key in config:
            return config[key]
        return getattr(scenario, key, default) if scenario is not None else default

    column = setting("curve", "") or config["headline"]
    # not from the scenario: a folder without the key was evaluated on fresh episodes at its end only
    every = int(config.get("evaluation_every", 0))
    budget = int(config["budget"])
    if column == EVALUATION and every < 1:
        return None
    higher = bool(config["higher_is_better"]) if column == config["headline"] else column == EVALUATION
    return CurveSpec(
        column=column,
        higher_is_better=higher,
        grid=metric_grid(budget, every if column == EVALUATION else 1),
        thresholds=tuple(float(t) for t in setting("thresholds", ())),
        jumpstart=float(setting("jumpstart_episodes", 10)),
        budget=budget,
    )


def run_curve(record: RunRecord, spec: CurveSpec) -> np.ndarray:
    """
    :return: the run's curve on ``spec.grid``; after the last row of a run that a divergence or an error stopped,
        the worst value (it never reaches a band there)
    """
    episodes = record.column("target_episodes")
    values = record.column(spec.column)
    if spec.fresh:
        measured = np.isfinite(record.column(EVALUATION_POINT))
        episodes, values = episodes[measured], values[measured]
    curve = step_curve(episodes, values, spec.grid)
    if record.status != "ok" and episodes.size:
        curve = np.where(spec.grid > record.column("target_episodes")[-1], worst(spec.higher_is_better), curve)
    return curve


def family_of(meta: Mapping[str, Any]) -> str:
    """:return: the learner a variant belongs to (GPOMDP batch sizes and step sizes are one learner's grid)."""
    estimator = str(meta["params"].get("estimator", "")).upper()
    if estimator in NO_TRANSFER_ESTIMATORS:
        return estimator
    return str(meta.get("group") or meta["label"])


@dataclass
class Learner:
    """
    One learner's grid and its metrics.

    :param name: its name (:func:`family_of`)
    :param transfer: whether it uses source data
    :param steps: variant keys of its grid, in the scenario's order
    :param metrics: variant key -> seed -> the run's metrics
    :param chosen: the variant chosen by area
    """

    name: str
    transfer: bool
    steps: list[str] = field(default_factory=list)
    metrics: dict[str, dict[int, RunMetrics]] = field(default_factory=dict)
    stopped: dict[str, int] = field(default_factory=dict)
    chosen: str = ""


def learners(config: Mapping[str, Any], runs: Mapping[str, Sequence[RunRecord]], spec: CurveSpec) -> list[Learner]:
    """:return: the learners of a folder with the metrics of every run and the step each one chooses by area."""
    out: dict[str, Learner] = {}
    for key in variant_order(config):
        meta, records = config["variants"][key], runs.get(key, [])
        if meta["kind"] != "learner" or not records:
            continue
        name = family_of(meta)
        learner = out.setdefault(name, Learner(name=name, transfer=meta["sources"] is not None))
        learner.transfer = learner.transfer or meta["sources"] is not None
        learner.steps.append(key)
        learner.metrics[key] = {
            int(r.header["seed"]): run_metrics(
                spec.grid, run_curve(r, spec), spec.thresholds, spec.jumpstart, spec.higher_is_better
            )
            for r in records
        }
        learner.stopped[key] = sum(r.status != "ok" for r in records)
    for learner in out.values():
        areas = {key: [m.area for m in learner.metrics[key].values()] for key in learner.steps}
        learner.chosen = choose_by_area(areas, spec.higher_is_better)
    return list(out.values())


def _values(learner: Learner, key: str, metric: str, threshold: float | None = None) -> dict[int, float]:
    per_seed = learner.metrics[key]
    if metric == "time":
        assert threshold is not None
        return {seed: m.times[threshold] for seed, m in per_seed.items()}
    return {seed: float(getattr(m, metric)) for seed, m in per_seed.items()}


def _mean_cell(values: Sequence[float], higher_is_better: bool) -> str:
    """Mean ± Student-t half-width, or the number of seeds on which the run diverged."""
    array = np.asarray(values, dtype=np.float64)
    bad = int((~np.isfinite(array)).sum())
    if bad:
        finite = array[np.isfinite(array)]
        rest = f", {fmt(float(np.median(finite)))} median of the others" if finite.size else ""
        return f"diverged or stopped on {bad}/{array.size}{rest}"
    if array.size == 1:
        return fmt(float(array[0]))
    mean, half, _ = mean_ci(array)
    return mean_pm(mean, half)


def _time_cell(times: Sequence[float], budget: int) -> str:
    """Median time to threshold with the number of seeds that reached it."""
    array = np.asarray(times, dtype=np.float64)
    median = float(np.median(array))
    reached = int(np.isfinite(array).sum())
    shown = f"> {budget}" if not math.isfinite(median) else f"{median:.0f}"
    return f"{shown} ({reached}/{array.size})"


def _threshold_name(spec: CurveSpec, threshold: float) -> str:
    return f"{'>' if spec.higher_is_better else '<'} {threshold:g}"


def _label(config: Mapping[str, Any], key: str) -> str:
    return str(config["variants"][key]["label"])


def chosen_table(config: Mapping[str, Any], found: Sequence[Learner], spec: CurveSpec) -> tuple[str, str]:
    """:return: every learner at its step chosen by area, with all its metrics and its transfer ratio."""
    higher = spec.higher_is_better
    baselines = [learner for learner in found if not learner.transfer]
    best_baseline = None
    if baselines:
        scores = {b.name: mean_or_worst(list(_values(b, b.chosen, "area").values()), higher) for b in baselines}
        best_baseline = max(scores.items(), key=lambda item: item[1] if higher else -item[1])
    rows = []
    for learner in found:
        key = learner.chosen
        area_values = list(_values(learner, key, "area").values())
        times = [_time_cell(list(_values(learner, key, "time", t).values()), spec.budget) for t in spec.thresholds]
        ratio = "n/a"
        if learner.transfer and best_baseline is not None:
            ratio = fmt(transfer_ratio(best_baseline[1], mean_or_worst(area_values, higher), higher))
        rows.append(
            [
                learner.name,
                _label(config, key),
                str(len(area_values)),
                _mean_cell(area_values, higher),
                _mean_cell(list(_values(learner, key, "jumpstart").values()), higher),
                *times,
                _mean_cell(list(_values(learner, key, "final").values()), higher),
                ratio,
                f"{learner.stopped[key]}/{len(area_values)}",
            ]
        )
    what = f"`{spec.column}`" + (" (fresh episodes)" if spec.fresh else "")
    header = [
        "learner",
        "step chosen by area",
        "seeds",
        f"area: mean {what} over 0-{spec.budget} episodes",
        f"after {spec.jumpstart:g} episodes",
        *[f"episodes until {_threshold_name(spec, t)} for good (median; seeds reached)" for t in spec.thresholds],
        f"after {spec.budget} episodes",
        "transfer ratio",
        "diverged or stopped",
    ]
    better = "higher" if higher else "lower"
    reference = f" (best no-transfer learner: {best_baseline[0]})" if best_baseline is not None else ""
    caption = (
        f"transfer metrics of {what} ({better} is better), every learner at the step size chosen once by its area; "
        f"mean ± Student-t 95% half-width over seeds; transfer ratio = best no-transfer area / transfer area, "
        f"oriented so that > 1 means transfer helps{reference}"
    )
    return caption, table(header, rows)


def paired_rows(found: Sequence[Learner], spec: CurveSpec) -> list[list[str]]:
    """:return: per transfer learner and no-transfer learner, the paired improvements in area, time, final."""
    rows = []
    higher = spec.higher_is_better
    for learner in (x for x in found if x.transfer):
        for base in (x for x in found if not x.transfer):
            cells = [learner.name, base.name]
            for metric in ("area", "time", "final"):
                if metric == "time":
                    if not spec.thresholds:
                        continue
                    threshold = spec.thresholds[0]
                    a = dict(zip(_seeds(learner), censored(_ordered(learner, "time", threshold), spec.budget), strict=True))
                    b = dict(zip(_seeds(base), censored(_ordered(base, "time", threshold), spec.budget), strict=True))
                    difference = paired_difference(a, b, higher_is_better=False)
                else:
                    difference = paired_difference(
                        _values(learner, learner.chosen, metric), _values(base, base.chosen, metric), higher
                    )
                cells.append(_difference_cell(difference))
            rows.append(cells)
    return rows


def _seeds(learner: Learner) -> list[int]:
    return sorted(learner.metrics[learner.chosen])


def _ordered(learner: Learner, metric: str, threshold: float | None = None) -> list[float]:
    values = _values(learner, learner.chosen, metric, threshold)
    return [values[s] for s in sorted(values)]


def _difference_cell(difference: Any) -> str:
    if difference.n == 0:
        return "n/a"
    if difference.n == 1:
        return f"{fmt(difference.mean)} (1 seed)"
    return f"{mean_pm(difference.mean, difference.half_width)} ({difference.verdict}, {difference.n} seeds)"


def paired_table(found: Sequence[Learner], spec: CurveSpec) -> tuple[str, str] | None:
    """:return: the paired improvements of the transfer learners over the no-transfer ones; None without pairs."""
    rows = paired_rows(found, spec)
    if not rows:
        return None
    time_header = [f"episodes until {_threshold_name(spec, spec.thresholds[0])}"] if spec.thresholds else []
    caption = (
        "improvement of each transfer learner over each no-transfer learner, both at their steps chosen by area, "
        "paired by seed (same sources and learner seeds); positive = transfer better; mean ± Student-t 95% "
        "half-width; runs that diverged on a seed leave that seed out; a threshold not reached counts as the budget"
    )
    return caption, table(["transfer learner", "vs", "area", *time_header, "final"], rows)


def best_per_metric_table(config: Mapping[str, Any], found: Sequence[Learner], spec: CurveSpec) -> tuple[str, str]:
    """:return: each learner's best over its grid for each metric separately (for reference, not for ranking)."""
    higher = spec.higher_is_better
    rows = []
    for learner in found:
        cells = [learner.name]
        for metric in ("area", "jumpstart"):
            scores = {k: mean_or_worst(list(_values(learner, k, metric).values()), higher) for k in learner.steps}
            key = best_key(scores, higher)
            cells.append(f"{fmt(scores[key])} ({_label(config, key)})")
        for threshold in spec.thresholds:
            medians = {k: float(np.median(list(_values(learner, k, "time", threshold).values()))) for k in learner.steps}
            key = min(medians, key=lambda k: medians[k])
            shown = f"> {spec.budget}" if not math.isfinite(medians[key]) else f"{medians[key]:.0f}"
            cells.append(f"{shown} ({_label(config, key)})")
        scores = {k: mean_or_worst(list(_values(learner, k, "final").values()), higher) for k in learner.steps}
        key = best_key(scores, higher)
        cells.append(f"{fmt(scores[key])} ({_label(config, key)})")
        rows.append(cells)
    header = [
        "learner",
        "best area",
        f"best after {spec.jumpstart:g} episodes",
        *[f"best median episodes until {_threshold_name(spec, t)}" for t in spec.thresholds],
        f"best after {spec.budget} episodes",
    ]
    caption = (
        "each learner's best over its grid for each metric separately (mean over seeds; the step in brackets): an "
        "optimistic reference only — a step picked per metric can win one metric by luck"
    )
    return caption, table(header, rows)


def transfer_tables(config: Mapping[str, Any], runs: Mapping[str, Sequence[RunRecord]]) -> list[tuple[str, str]]:
    """:return: the transfer-metric tables of a results folder (none when its curves cannot be read)."""
    spec = curve_spec(config)
    if spec is None:
        return []
    found = learners(config, runs, spec)
    if not found:
        return []
    tables = [chosen_table(config, found, spec)]
    paired = paired_table(found, spec)
    if paired is not None:
        tables.append(paired)
    if any(len(learner.steps) > 1 for learner in found):
        tables.append(best_per_metric_table(config, found, spec))
    return tables


__all__ = [
    "CurveSpec",
    "Learner",
    "best_per_metric_table",
    "chosen_table",
    "curve_spec",
    "family_of",
    "learners",
    "paired_table",
    "run_curve",
    "transfer_tables",
]
