"""
Figures of a results folder (PNG, matplotlib from the ``extra`` extra): the mean over seeds of every variant with a
Student-t 95% band, against target episodes (or iterations), one panel per quantity of the scenario; for the
step-size sweep, the final value against the step size per estimator, one panel per optimizer.
"""

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_mistransfer.experiments.results import (
    RunRecord,
    load_results,
    step_values,
    t_band,
    value_at,
    variant_order,
    windowed_values,
)

#: resolution of the PNGs (small files for the results page)
DPI = 80
#: line style per role: the paper's curves solid, fair controls dashed, references dotted
ROLE_STYLES = {"paper": "-", "control": "--", "reference": ":"}


def _figure(n_panels: int, width: float = 4.6, height: float = 3.4) -> tuple[Any, list[Any]]:
    try:
        from matplotlib.figure import Figure
    except ImportError as error:
        raise ImportError("plot needs matplotlib: pip install -c constraints.txt -e '.[extra]'") from error
    columns = min(n_panels, 3)
    rows = int(np.ceil(n_panels / columns))
    figure = Figure(figsize=(max(width * columns, 9.0), height * rows + 1.2), layout="constrained")
    axes = figure.subplots(rows, columns, squeeze=False).ravel().tolist()
    for extra in axes[n_panels:]:
        extra.set_visible(False)
    return figure, axes[:n_panels]


def _colors(n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(k % cmap.N) for k in range(n)]


def _grid(runs: Sequence[RunRecord], budget: int, x: str) -> np.ndarray:
    if x == "iteration":
        last = max((int(r.column("iteration")[-1]) for r in runs if r.column("iteration").size), default=0)
        return np.arange(last + 1, dtype=np.float64)
    return np.linspace(0.0, float(budget), min(budget, 250) + 1)


def plot_curves(config: dict[str, Any], runs: dict[str, list[RunRecord]], path: Path) -> Path:
    """
    :param config: the folder's configuration
    :param runs: complete runs per variant
    :param path: PNG to write
    :return: ``path``
    """
    panels = config["panels"]
    figure, axes = _figure(len(panels))
    variants = [key for key in variant_order(config) if runs.get(key)]
    colors = dict(zip(variants, _colors(len(variants)), strict=True))
    for axis, panel in zip(axes, panels, strict=True):
        plotted: list[np.ndarray] = []
        for key in variants:
            meta = config["variants"][key]
            records = runs[key]
            grid = _grid(records, int(config["budget"]), panel["x"])
            window = float(panel.get("smooth", 0.0)) * float(config["budget"])
            if window > 0 and panel["x"] == "episodes":
                values = np.array([windowed_values(r, panel["column"], grid, window) for r in records])
            else:
                values = np.array([_values(r, panel["column"], grid, panel["x"]) for r in records])
            if not np.isfinite(values).any():
                continue
            band = t_band(values, grid)
            style = ROLE_STYLES.get(meta["role"], "-")
            axis.plot(grid, band.mean, style, color=colors[key], label=f"{meta['label']} (n={len(records)})", lw=1.4)
            plotted.append(band.mean)
            if len(records) > 1:
                axis.fill_between(grid, band.low, band.high, color=colors[key], alpha=0.15, lw=0)
        axis.set_xlabel("target episodes" if panel["x"] == "episodes" else "iteration")
        smooth = float(panel.get("smooth", 0.0)) * float(config["budget"])
        axis.set_ylabel(panel["ylabel"] + (f"\n(mean of the batches of the last {smooth:g} episodes)" if smooth else ""))
        if panel["log"]:
            axis.set_yscale("log")
        else:
            _clip_outliers(axis, plotted)
        axis.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncols=min(3, max(len(labels), 1)), fontsize="small")
    figure.suptitle(f"{config['title']} ({config['figure']}); mean and Student-t 95% band", fontsize="medium")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def _clip_outliers(axis: Any, curves: list[np.ndarray], quantile: float = 0.01, reach: float = 5.0) -> None:
    """
    Keep a linear panel readable when a few points of the mean curves (a transient of one run) lie far outside the
    rest: limit the y-axis to the ``quantile`` .. ``1 - quantile`` range of the plotted means (padded) when some
    plotted value lies more than ``reach`` of those ranges beyond it, and say so on the panel.
    """
    values = np.concatenate([c[np.isfinite(c)] for c in curves]) if curves else np.empty(0)
    if values.size < 10:
        return
    low, high = np.quantile(values, [quantile, 1.0 - quantile])
    span = max(float(high - low), 1e-12)
    bottom, top = axis.get_ylim()
    if bottom >= low - reach * span and top <= high + reach * span:
        return
    axis.set_ylim(low - 0.1 * span, high + 0.1 * span)
    axis.text(
        0.01,
        0.01,
        f"y clipped to the {100 * quantile:g}-{100 * (1 - quantile):g}% range of the mean curves",
        transform=axis.transAxes,
        fontsize="x-small",
        alpha=0.7,
    )


def _values(record: RunRecord, column: str, grid: np.ndarray, x: str) -> np.ndarray:
    return step_values(record, column, grid, "iteration" if x == "iteration" else "target_episodes")


def step_size_points(
    config: dict[str, Any], runs: dict[str, list[RunRecord]]
) -> dict[str, dict[str, dict[float, list[float]]]]:
    """
    :return: ``{optimizer: {group: {step size: [final headline value per run]}}}`` of a step-size sweep
    """
    out: dict[str, dict[str, dict[float, list[float]]]] = {}
    column, budget = config["headline"], float(config["budget"])
    for key, records in runs.items():
        meta = config["variants"][key]
        params = meta["params"]
        optimizer = "sgd" if meta["kind"] == "exact-gradient" else str(params.get("optimizer", "sgd"))
        rate = float(params["learning_rate"])
        values = [value_at(r, column, budget) for r in records]
        out.setdefault(optimizer, {}).setdefault(meta["group"] or meta["label"], {})[rate] = values
    return out


def plot_step_sizes(config: dict[str, Any], runs: dict[str, list[RunRecord]], path: Path) -> Path:
    """Final headline value against the step size, per estimator group and optimizer (log-log)."""
    points = step_size_points(config, runs)
    optimizers = sorted(points, key=lambda name: (name != "sgd", name))
    figure, axes = _figure(len(optimizers))
    groups = sorted({g for per in points.values() for g in per})
    colors = dict(zip(groups, _colors(len(groups)), strict=True))
    for axis, optimizer in zip(axes, optimizers, strict=True):
        for group, by_rate in sorted(points[optimizer].items()):
            rates = np.array(sorted(by_rate))
            values = np.full((max(len(v) for v in by_rate.values()), rates.size), np.nan)
            for k, rate in enumerate(rates):
                values[: len(by_rate[rate]), k] = by_rate[rate]
            band = t_band(values, rates)
            style = ":" if group.startswith("exact") else "-"
            axis.plot(rates, band.mean, style, marker="o", ms=3, color=colors[group], label=group, lw=1.4)
            axis.fill_between(rates, np.maximum(band.low, 1e-6), band.high, color=colors[group], alpha=0.12, lw=0)
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel(f"step size ({optimizer})")
        axis.set_ylabel(f"{config['panels'][0]['ylabel']} after {config['budget']} target episodes")
        axis.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncols=min(3, max(len(labels), 1)), fontsize="small")
    figure.suptitle(f"{config['title']}; mean and Student-t 95% band", fontsize="medium")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def plot_transfer_curves(config: dict[str, Any], runs: dict[str, list[RunRecord]], path: Path) -> Path | None:
    """
    The learning curves behind the transfer metrics: one panel per transfer learner at its step chosen by area,
    with every no-transfer learner (best GPOMDP, sample reuse) at theirs; mean and Student-t 95% band over seeds.

    :return: ``path``, or None when the folder has no transfer learner or no curve to read
    """
    from sb3_mistransfer.experiments.transfer import curve_spec, learners, run_curve

    spec = curve_spec(config)
    if spec is None:
        return None
    found = learners(config, runs, spec)
    transfer = [learner for learner in found if learner.transfer]
    baselines = [learner for learner in found if not learner.transfer]
    if not transfer:
        return None
    figure, axes = _figure(len(transfer))
    names = [learner.name for learner in found]
    colors = dict(zip(names, _colors(len(names)), strict=True))
    for axis, learner in zip(axes, transfer, strict=True):
        for shown in (learner, *baselines):
            records = runs[shown.chosen]
            values = np.array([run_curve(r, spec) for r in records])
            values = np.where(np.isfinite(values), values, np.nan)  # a diverged seed leaves the band
            band = t_band(values, spec.grid)
            label = f"{config['variants'][shown.chosen]['label']} (n={len(records)})"
            style = "-" if shown is learner else "--"
            axis.plot(spec.grid, band.mean, style, color=colors[shown.name], label=label, lw=1.4)
            if len(records) > 1:
                axis.fill_between(spec.grid, band.low, band.high, color=colors[shown.name], alpha=0.15, lw=0)
        for threshold in spec.thresholds:
            axis.axhline(threshold, color="grey", lw=0.8, ls=":")
        axis.set_title(learner.name, fontsize="small")
        axis.set_xlabel("target episodes")
        axis.set_ylabel(spec.column + (" (fresh episodes)" if spec.fresh else ""))
        axis.legend(fontsize="x-small")
        axis.grid(alpha=0.3)
    figure.suptitle(
        f"{config['scenario']}: each learner at its step size chosen by area; mean and Student-t 95% band", fontsize="medium"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def plot_folder(folder: Path, out: Path | None = None, allow_incomplete: bool = False) -> Path:
    """
    Draw the figure of a results folder.

    :param folder: results folder
    :param out: PNG path (default ``<folder>/<scenario>.png``)
    :param allow_incomplete: draw the complete runs even if some are missing or half-written
    :return: the PNG written
    :raises IncompleteResultsError: naming the incomplete runs (unless ``allow_incomplete``)
    """
    config, runs = load_results(Path(folder), allow_incomplete)
    path = Path(out) if out is not None else Path(folder) / f"{config['scenario']}.png"
    if config["kind"] == "step-sizes":
        return plot_step_sizes(config, runs, path)
    return plot_curves(config, runs, path)


__all__ = ["plot_curves", "plot_folder", "plot_step_sizes", "plot_transfer_curves", "step_size_points"]
