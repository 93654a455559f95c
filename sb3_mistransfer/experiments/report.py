"""
Tables of a results folder, as markdown, and the generated blocks of the results page.

For a curves scenario: the headline metric of every variant at the scenario's checkpoints (mean and Student-t 95%
half-width over seeds), its sampling statistics, and the paired difference of every transfer variant to every
control at the budget (same seeds, so the same source data and the same learner seeds); for the step-size
sweep: the final value of every estimator at every step size, how many runs diverged, and the best step size.

``report DIR ... --page docs/results.md`` replaces, for each scenario found, the block between
``<!-- results:NAME:start -->`` and ``<!-- results:NAME:end -->`` and writes the figure next to the page.
"""

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_mistransfer.estimators.table import is_on_policy_estimator
from sb3_mistransfer.experiments.formatting import cell as _cell
from sb3_mistransfer.experiments.formatting import fmt as _fmt
from sb3_mistransfer.experiments.formatting import mean_pm as _mean_pm
from sb3_mistransfer.experiments.formatting import table as _table
from sb3_mistransfer.experiments.plots import plot_folder, plot_transfer_curves, step_size_points
from sb3_mistransfer.experiments.results import LOG_FILE, RunRecord, load_results, mean_ci, value_at, variant_order
from sb3_mistransfer.experiments.scenarios import ScenarioError
from sb3_mistransfer.experiments.transfer import transfer_tables

BLOCK = "<!-- results:{name}:{edge} -->"


def window_for(config: dict[str, Any]) -> float:
    """:return: the averaging window (episodes) of a noisy per-batch headline column, 0 for exact columns."""
    return 0.1 * float(config["budget"]) if config["headline"].startswith("batch_") else 0.0


#: an LQR run diverged if it ended more than this many times farther from K* than theta_0 was
DIVERGENCE_FACTOR = 2.0


def diverged(record: RunRecord) -> bool:
    """
    A run diverged if a non-finite gradient stopped it or (LQR) it ended more than :data:`DIVERGENCE_FACTOR` times
    farther from K* than it started.
    """
    if record.status == "diverged":
        return True
    distance = record.column("distance")
    finite = distance[np.isfinite(distance)]
    return bool(finite.size >= 2 and finite[-1] > DIVERGENCE_FACTOR * finite[0])


def _is_baseline(meta: dict[str, Any], any_sources: bool) -> bool:
    if meta["kind"] != "learner":
        return False
    if is_on_policy_estimator(meta["params"].get("estimator", "")):
        return True
    return any_sources and meta["sources"] is None


@dataclass
class ScenarioReport:
    """The generated content of one scenario."""

    name: str
    title: str
    figure: str
    description: str
    budget: int
    seeds: int
    smoke: bool
    tables: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)


def curves_tables(config: dict[str, Any], runs: dict[str, list[RunRecord]]) -> list[tuple[str, str]]:
    """:return: (caption, markdown table) pairs of a curves scenario."""
    column, budget = config["headline"], int(config["budget"])
    window = window_for(config)
    checkpoints = sorted({max(1, round(f * budget)) for f in config["checkpoints"]})
    variants = [k for k in variant_order(config) if runs.get(k)]
    what = f"`{column}`" + (f" (episode-weighted mean over the {window:g} episodes before each checkpoint)" if window else "")
    better = "higher" if config["higher_is_better"] else "lower"
    rows = []
    for key in variants:
        meta, records = config["variants"][key], runs[key]
        cells = [_cell([value_at(r, column, c, window) for r in records]) for c in checkpoints]
        divergences = sum(diverged(r) for r in records)
        errors = sum(r.status == "error" for r in records)
        seconds = float(np.mean([r.cpu_time for r in records]))
        rows.append(
            [
                meta["label"],
                meta["role"],
                str(len(records)),
                *cells,
                f"{divergences}/{len(records)}",
                f"{errors}/{len(records)}",
                _fmt(seconds, 2),
            ]
        )
    checkpoint_names = [f"after {c} episodes" for c in checkpoints]
    headline = _table(["variant", "role", "runs", *checkpoint_names, "diverged", "errors", "CPU s per run"], rows)
    tables = [(f"{what} ({better} is better), mean ± Student-t 95% half-width over seeds", headline)]

    sampling = []
    for key in variants:
        meta, records = config["variants"][key], runs[key]
        if meta["kind"] != "learner":
            continue
        iterations = [float(np.isfinite(r.column("batch_episodes")).sum()) for r in records]
        batches = [_finite_mean(r.column("batch_episodes")) for r in records]
        ess = [_last_finite(r.column("ess")) for r in records]
        share = [_last_finite(r.column("share_target")) for r in records]
        sampling.append([meta["label"], _cell(iterations), _cell(batches), _cell(ess), _cell(share)])
    tables.append(
        (
            "sampling: iterations within the budget, mean episodes per iteration, ESS and share of the importance-"
            "weight mass on target data at the last step",
            _table(["variant", "iterations", "episodes per iteration", "ESS", "target share"], sampling),
        )
    )
    paired = paired_table(config, runs, budget, window)
    if paired is not None:
        tables.append(paired)
    if any(np.isfinite(r.column(EVALUATION)).any() for records in runs.values() for r in records):
        tables.extend(evaluation_tables(config, runs))
    return tables


#: the column of the final policy's return on fresh evaluation episodes
EVALUATION = "eval_return"


def evaluation_tables(config: dict[str, Any], runs: dict[str, list[RunRecord]]) -> list[tuple[str, str]]:
    """:return: the final policies' returns on fresh episodes, and their paired differences to the baselines"""
    variants = [k for k in variant_order(config) if runs.get(k) and config["variants"][k]["kind"] == "learner"]
    rows = [
        [config["variants"][k]["label"], str(len(runs[k])), _cell([value_at(r, EVALUATION, 0) for r in runs[k]])]
        for k in variants
    ]
    tables = [
        (
            "the final policy's mean return on fresh evaluation episodes (higher is better), mean ± Student-t 95% "
            "half-width over seeds",
            _table(["variant", "runs", "final policy, fresh episodes"], rows),
        )
    ]
    paired = paired_table({**config, "headline": EVALUATION, "higher_is_better": True}, runs, 0, 0.0)
    if paired is not None:
        caption, table = paired
        tables.append((caption.replace("after 0 target episodes", "of the final policy on fresh episodes"), table))
    return tables


def _finite_mean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else math.nan


def _last_finite(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite[-1]) if finite.size else math.nan


def paired_table(
    config: dict[str, Any], runs: dict[str, list[RunRecord]], episodes: int, window: float
) -> tuple[str, str] | None:
    """
    :return: the improvement of every non-baseline learner over every baseline (GPOMDP controls, and sample reuse
        where sources exist) at ``episodes``, paired by seed; None without baselines
    """
    column, sign = config["headline"], 1.0 if config["higher_is_better"] else -1.0
    metas = config["variants"]
    any_sources = any(m["sources"] is not None for m in metas.values())
    keys = [k for k in variant_order(config) if runs.get(k) and metas[k]["kind"] == "learner"]
    baselines = [k for k in keys if _is_baseline(metas[k], any_sources)]
    others = [k for k in keys if k not in baselines]
    if not baselines or not others:
        return None
    by_seed = {k: {int(r.header["seed"]): value_at(r, column, episodes, window) for r in runs[k]} for k in keys}
    rows = []
    for key in others:
        cells = []
        for base in baselines:
            seeds = sorted(set(by_seed[key]) & set(by_seed[base]))
            differences = [sign * (by_seed[key][s] - by_seed[base][s]) for s in seeds]
            mean, half, n = mean_ci(differences)
            if n < 2 or not math.isfinite(half):
                cells.append(_cell(differences))
                continue
            verdict = "better" if mean - half > 0 else "worse" if mean + half < 0 else "no significant difference"
            cells.append(f"{_mean_pm(mean, half)} ({verdict})")
        rows.append([metas[key]["label"], *cells])
    caption = (
        f"improvement over each baseline after {episodes} target episodes (positive = better), paired by seed; "
        "mean ± Student-t 95% half-width"
    )
    return caption, _table(["variant", *[f"vs {metas[b]['label']}" for b in baselines]], rows)


def step_size_tables(config: dict[str, Any], runs: dict[str, list[RunRecord]]) -> list[tuple[str, str]]:
    """:return: (caption, markdown table) pairs of a step-size sweep."""
    points = step_size_points(config, runs)
    divergence: dict[tuple[str, str, float], tuple[int, int]] = {}
    for key, records in runs.items():
        meta = config["variants"][key]
        optimizer = "sgd" if meta["kind"] == "exact-gradient" else str(meta["params"].get("optimizer", "sgd"))
        rate = float(meta["params"]["learning_rate"])
        divergence[(optimizer, meta["group"] or meta["label"], rate)] = (sum(diverged(r) for r in records), len(records))
    tables = []
    best_rows: dict[str, dict[str, str]] = {}
    lower = not config["higher_is_better"]
    for optimizer in sorted(points, key=lambda name: (name != "sgd", name)):
        rates = sorted({rate for per in points[optimizer].values() for rate in per})
        rows = []
        for group in sorted(points[optimizer]):
            by_rate = points[optimizer][group]
            cells = []
            for rate in rates:
                if rate not in by_rate:
                    cells.append("")
                    continue
                bad, n = divergence[(optimizer, group, rate)]
                cells.append(f"{_cell(by_rate[rate])} [{bad}/{n}]")
            means = {rate: mean_ci(values)[0] for rate, values in by_rate.items()}
            finite = {rate: m for rate, m in means.items() if math.isfinite(m)}
            if finite:
                best = min(finite, key=finite.get) if lower else max(finite, key=finite.get)  # type: ignore[arg-type]
                best_rows.setdefault(group, {})[optimizer] = f"{best:.0e} ({_fmt(finite[best])})"
            rows.append([group, *cells])
        caption = (
            f"{optimizer}: `{config['headline']}` after {config['budget']} target episodes, mean ± Student-t 95% "
            "half-width [diverged runs / runs]"
        )
        tables.append((caption, _table(["estimator", *[f"{r:.0e}" for r in rates]], rows)))
    optimizers = sorted(points, key=lambda name: (name != "sgd", name))
    summary = [[group, *[best_rows[group].get(o, "") for o in optimizers]] for group in sorted(best_rows)]
    tables.append(("best step size per estimator (its mean)", _table(["estimator", *optimizers], summary)))
    return tables


def build_report(folder: Path, allow_incomplete: bool = False) -> ScenarioReport:
    """
    :param folder: a results folder
    :param allow_incomplete: tabulate the complete runs even if some are missing
    :return: the scenario's tables and notes
    """
    config, runs = load_results(Path(folder), allow_incomplete)
    seeds = max((len(v) for v in runs.values()), default=0)
    report = ScenarioReport(
        name=config["scenario"],
        title=config["title"],
        figure=config["figure"],
        description=config["description"],
        budget=int(config["budget"]),
        seeds=seeds,
        smoke=bool(config["smoke"]),
    )
    # the transfer metrics first: they are what a learner is judged by (the others are the final point and diagnostics)
    report.tables = transfer_tables(config, runs)
    report.tables += step_size_tables(config, runs) if config["kind"] == "step-sizes" else curves_tables(config, runs)
    for key, reason in config.get("unavailable", {}).items():
        report.notes.append(f"Not run (unavailable in this version): `{key}`: {reason}")
    for key, records in runs.items():
        messages = sorted({str(r.footer.get("message", "")) for r in records if r.status == "error"})
        for message in messages:
            count = sum(r.status == "error" and r.footer.get("message") == message for r in records)
            report.notes.append(f"`{key}`: {count} run(s) stopped by an error (curves end there): {message}")
    wall = sum(r.wall_time for records in runs.values() for r in records)
    cpu = sum(r.cpu_time for records in runs.values() for r in records)
    count = sum(len(v) for v in runs.values())
    report.notes.append(f"{count} runs: {_fmt(wall, 3)} s of run wall time, {_fmt(cpu, 3)} s of CPU time in total.")
    log = Path(folder) / LOG_FILE
    if log.exists():
        entries = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        elapsed = sum(float(e.get("elapsed", 0.0)) for e in entries)
        workers = sorted({f"{e.get('backend')} backend, workers = {e.get('workers')}" for e in entries})
        report.notes.append(
            f"Elapsed time of the `run` invocations (sources included): {_fmt(elapsed, 3)} s ({'; '.join(workers)})."
        )
    if report.smoke:
        report.notes.append("**Smoke-test sizes: these numbers mean nothing.**")
    return report


def render(report: ScenarioReport, figure_link: str | None) -> str:
    """:return: the markdown of one scenario's generated block."""
    parts = [
        f"*Generated by `python -m sb3_mistransfer.experiments report` from {report.seeds} seed"
        f"{'' if report.seeds == 1 else 's'}, "
        f"budget {report.budget} target episodes.*",
        "",
        report.description,
        "",
    ]
    if report.figures:
        parts += [f"![{report.name}: learning curves at the steps chosen by area]({report.figures[0]})", ""]
    if figure_link is not None:
        parts += [f"![{report.name}]({figure_link})", ""]
    for caption, table in report.tables:
        parts += [f"**{caption}**", "", table, ""]
    parts += [f"- {note}" for note in report.notes]
    return "\n".join(parts).rstrip() + "\n"


def update_page(page: Path, reports: Sequence[tuple[ScenarioReport, str | None]]) -> list[str]:
    """
    Replace the generated blocks of ``page`` for the given reports.

    :param page: the markdown page
    :param reports: (report, figure link relative to the page)
    :return: the scenarios whose block was replaced
    :raises ScenarioError: a scenario has no block in the page
    """
    text = page.read_text()
    done = []
    for report, link in reports:
        start, end = BLOCK.format(name=report.name, edge="start"), BLOCK.format(name=report.name, edge="end")
        pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), flags=re.S)
        if pattern.search(text) is None:
            raise ScenarioError(f"{page} has no block {start} ... {end} for scenario {report.name}")
        match = pattern.search(text)
        assert match is not None
        text = text[: match.start()] + f"{start}\n{render(report, link)}{end}" + text[match.end() :]
        done.append(report.name)
    page.write_text(text)
    return done


def report_folders(
    folders: Sequence[Path], page: Path | None = None, figures: Path | None = None, allow_incomplete: bool = False
) -> str:
    """
    Tabulate results folders; with ``page``, also draw each figure into ``figures`` (default: ``figures/`` next to
    the page) and fill the page's generated blocks.

    :return: the markdown of every scenario, one after the other
    """
    rendered = []
    pairs: list[tuple[ScenarioReport, str | None]] = []
    for folder in folders:
        report = build_report(Path(folder), allow_incomplete)
        link = None
        if page is not None:
            figure_dir = figures if figures is not None else page.parent / "figures"
            png = plot_folder(Path(folder), figure_dir / f"{report.name}.png", allow_incomplete)
            link = Path(png).resolve().relative_to(page.parent.resolve()).as_posix()
            config, runs = load_results(Path(folder), allow_incomplete)
            curves = plot_transfer_curves(config, runs, figure_dir / f"{report.name}-curves.png")
            if curves is not None:
                report.figures.append(Path(curves).resolve().relative_to(page.parent.resolve()).as_posix())
        pairs.append((report, link))
        rendered.append(f"## {report.name}: {report.title} ({report.figure})\n\n" + render(report, link))
    if page is not None:
        update_page(page, pairs)
    return "\n".join(rendered)


__all__ = ["BLOCK", "ScenarioReport", "build_report", "curves_tables", "diverged", "render", "report_folders", "update_page"]
