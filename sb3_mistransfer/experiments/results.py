"""
Result files of the experiment runner and the statistics drawn from them.

A results folder holds ``config.json`` (the resolved scenario: variants with their full configuration, the seeds
run for each) and one CSV per run, ``runs/<variant>/seed-<k>.csv``. A run's CSV is::

    # run {"scenario": ..., "variant": ..., "seed": ..., "config": {...}}
    iteration,target_episodes,...
    0,0,...
    # end {"status": "ok", "rows": 101, "wall_time": 3.2}

The first line identifies the run (a resumed run is skipped only when it matches), the last one marks the file as
complete: a file without it, or with another row count, is a half-written run. Files are written atomically, so
the runner itself never leaves one behind; the check guards against copies, crashes of other tools and edits.
Floats are written with 17 significant digits, so identical runs give identical files (except ``wall_time``).
"""

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from sb3_mistransfer.common.files import atomic_write

CONFIG_FILE = "config.json"
#: one JSON line per ``run`` invocation (elapsed time, backend, workers): timing only
LOG_FILE = "log.jsonl"
RUNS_FOLDER = "runs"
HEADER_PREFIX = "# run "
FOOTER_PREFIX = "# end "
#: columns and end-line fields that differ between identical runs (excluded when runs are compared)
TIMING_COLUMNS = ("wall_time",)
TIMING_FIELDS = ("wall_time", "cpu_time")


class IncompleteResultsError(RuntimeError):
    """A results folder misses runs or holds half-written ones; the message names each."""


class RunFileError(ValueError):
    """A run's CSV is missing, half-written or unreadable."""


def run_path(folder: Path, variant: str, seed: int) -> Path:
    """:return: the CSV of ``variant`` with ``seed`` in the results ``folder``."""
    return Path(folder) / RUNS_FOLDER / variant / f"seed-{seed:03d}.csv"


def run_name(variant: str, seed: int) -> str:
    """:return: the name a run is reported under (``variant/seed-003``)."""
    return f"{variant}/seed-{seed:03d}"


def _format_value(value: float) -> str:
    if isinstance(value, float | np.floating) and math.isnan(value):
        return "nan"
    number = float(value)
    if number.is_integer() and abs(number) < 2**53:
        return str(int(number))
    return repr(number)


def format_run_csv(header: Mapping[str, Any], rows: Sequence[Mapping[str, float]], footer: Mapping[str, Any]) -> str:
    """
    :param header: the run's identity (JSON)
    :param rows: one mapping per iteration (every row has the columns of the first one)
    :param footer: status, wall time, message (JSON; ``rows`` is added)
    :return: the file content
    """
    columns = list(rows[0]) if rows else ["iteration", "target_episodes"]
    lines = [HEADER_PREFIX + json.dumps(header, sort_keys=True), ",".join(columns)]
    for row in rows:
        if list(row) != columns:
            raise ValueError(f"row columns {list(row)} differ from the first row's {columns}")
        lines.append(",".join(_format_value(row[c]) for c in columns))
    lines.append(FOOTER_PREFIX + json.dumps({**footer, "rows": len(rows)}, sort_keys=True))
    return "\n".join(lines) + "\n"


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temporary file + rename)."""
    atomic_write(Path(path), lambda stream: stream.write(text.encode()))


@dataclass
class RunRecord:
    """
    A complete run read back from its CSV.

    :param header: the run's identity
    :param footer: status, row count, wall time, message
    :param columns: column name -> ``(rows,)`` float array
    """

    header: dict[str, Any]
    footer: dict[str, Any]
    columns: dict[str, np.ndarray]

    @property
    def status(self) -> str:
        return str(self.footer.get("status", ""))

    @property
    def wall_time(self) -> float:
        return float(self.footer.get("wall_time", math.nan))

    @property
    def cpu_time(self) -> float:
        return float(self.footer.get("cpu_time", math.nan))

    def column(self, name: str) -> np.ndarray:
        """:return: the column (all NaN when the run does not have it, e.g. a share column of a run without sources)."""
        if name in self.columns:
            return self.columns[name]
        return np.full(self.columns["iteration"].shape, np.nan)


def read_run_csv(path: Path) -> RunRecord:
    """
    :param path: a run's CSV
    :return: the run
    :raises RunFileError: missing, half-written (no end line, wrong row count) or unreadable file
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as error:
        raise RunFileError(f"{path} is missing") from error
    except OSError as error:
        raise RunFileError(f"{path} cannot be read ({error})") from error
    lines = text.splitlines()
    if not lines or not lines[0].startswith(HEADER_PREFIX):
        raise RunFileError(f"{path} is not a run file (no '{HEADER_PREFIX.strip()}' line)")
    if not text.endswith("\n") or not lines[-1].startswith(FOOTER_PREFIX):
        raise RunFileError(f"{path} is half-written (no '{FOOTER_PREFIX.strip()}' line)")
    try:
        header = json.loads(lines[0][len(HEADER_PREFIX) :])
        footer = json.loads(lines[-1][len(FOOTER_PREFIX) :])
    except json.JSONDecodeError as error:
        raise RunFileError(f"{path} has a corrupt header or end line ({error})") from error
    body = lines[1:-1]
    if not body:
        raise RunFileError(f"{path} has no column line")
    names = body[0].split(",")
    data = body[1:]
    if footer.get("rows") != len(data):
        raise RunFileError(f"{path} is half-written ({len(data)} rows, its end line says {footer.get('rows')})")
    values = np.empty((len(data), len(names)))
    for i, line in enumerate(data):
        cells = line.split(",")
        if len(cells) != len(names):
            raise RunFileError(f"{path}: row {i} has {len(cells)} values for {len(names)} columns")
        try:
            values[i] = [float(c) for c in cells]
        except ValueError as error:
            raise RunFileError(f"{path}: row {i} is not numeric ({error})") from error
    return RunRecord(header=header, footer=footer, columns={n: values[:, k] for k, n in enumerate(names)})


def read_config(folder: Path) -> dict[str, Any]:
    """:return: the resolved scenario configuration of a results folder."""
    path = Path(folder) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{folder} is not a results folder: {CONFIG_FILE} is missing (run the scenario first)")
    return json.loads(path.read_text())


def variant_order(config: Mapping[str, Any]) -> list[str]:
    """:return: the variant keys of a folder's configuration in the scenario's order."""
    order = [key for key in config.get("variant_order", []) if key in config["variants"]]
    return order + [key for key in config["variants"] if key not in order]


def load_results(folder: Path, allow_incomplete: bool = False) -> tuple[dict[str, Any], dict[str, list[RunRecord]]]:
    """
    Read every run a results folder's configuration lists.

    :param folder: the results folder
    :param allow_incomplete: skip missing and half-written runs instead of raising
    :return: the configuration and the complete runs per variant (in seed order)
    :raises IncompleteResultsError: naming every missing or half-written run (unless ``allow_incomplete``)
    """
    config = read_config(folder)
    runs: dict[str, list[RunRecord]] = {}
    problems = []
    for variant, seeds in config["runs"].items():
        runs[variant] = []
        for seed in seeds:
            try:
                runs[variant].append(read_run_csv(run_path(folder, variant, seed)))
            except RunFileError as error:
                problems.append(f"run {run_name(variant, seed)} is incomplete: {error}")
    if problems and not allow_incomplete:
        command = f"python -m sb3_mistransfer.experiments run {config['scenario']} --out {folder}"
        raise IncompleteResultsError("\n".join([*problems, f"finish them with: {command} (same options)"]))
    return config, runs


# -- statistics ---------------------------------------------------------------------------------------------------------


def step_values(record: RunRecord, column: str, grid: np.ndarray, x: str = "target_episodes") -> np.ndarray:
    """
    The value of ``column`` at every grid point: that of the last row with ``x <= grid`` whose value is defined
    (the curves are step functions of the target episodes: theta_k holds until the next batch is used).

    :param record: one run
    :param column: CSV column
    :param grid: ``(G,)`` increasing x values
    :param x: ``"target_episodes"`` or ``"iteration"``
    :return: ``(G,)`` values (NaN before the first defined row, and beyond the last row when ``x`` is iterations or
        an error stopped the run; a diverged run keeps its last parameters)
    """
    xs, ys = record.column(x), record.column(column)
    last = xs[-1] if xs.size else -np.inf
    keep = np.isfinite(ys)
    xs, ys = xs[keep], ys[keep]
    index = np.searchsorted(xs, grid, side="right") - 1
    out = np.where(index >= 0, ys[np.clip(index, 0, None)] if ys.size else np.nan, np.nan)
    if x == "iteration" and xs.size:
        out = np.where(grid > xs[-1], np.nan, out)  # nothing past the last iteration that has a value
    if record.status == "error":
        out = np.where(grid > last, np.nan, out)  # nothing past the point where an error stopped the run
    return out


@dataclass
class Band:
    """Mean and Student-t confidence band over runs at every grid point (n: runs with a value there)."""

    grid: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n: np.ndarray


def t_band(values: np.ndarray, grid: np.ndarray, confidence: float = 0.95) -> Band:
    """
    :param values: ``(runs, G)`` values (NaN: no value)
    :param grid: ``(G,)``
    :param confidence: level of the two-sided Student-t interval of the mean
    :return: the band (half-width 0 with one run, NaN with none)
    """
    values = np.atleast_2d(values)
    finite = np.isfinite(values)
    n = finite.sum(axis=0)
    total = np.where(finite, values, 0.0).sum(axis=0)
    mean = np.divide(total, n, out=np.full(n.shape, np.nan), where=n > 0)
    deviations = np.where(finite, values - mean[None, :], 0.0)
    variance = np.divide((deviations**2).sum(axis=0), n - 1, out=np.zeros(n.shape), where=n > 1)
    quantile = stats.t.ppf(0.5 + confidence / 2, np.maximum(n - 1, 1))
    half = np.where(n > 1, quantile * np.sqrt(variance / np.maximum(n, 1)), 0.0)
    return Band(grid=grid, mean=mean, low=mean - half, high=mean + half, n=n)


def mean_ci(values: Iterable[float], confidence: float = 0.95) -> tuple[float, float, int]:
    """:return: mean, Student-t half-width and count of the finite ``values`` (NaN, NaN, 0 when none)."""
    array = np.array([v for v in values if np.isfinite(v)], dtype=np.float64)
    if array.size == 0:
        return math.nan, math.nan, 0
    if array.size == 1:
        return float(array[0]), math.nan, 1
    half = stats.t.ppf(0.5 + confidence / 2, array.size - 1) * array.std(ddof=1) / math.sqrt(array.size)
    return float(array.mean()), float(half), int(array.size)


def windowed_values(record: RunRecord, column: str, grid: np.ndarray, window: float) -> np.ndarray:
    """
    The episode-weighted mean of a per-batch column (e.g. ``batch_return``) over the batches started in
    ``[e - window, e]``, at every grid point ``e``; where no batch started in the window, the step value.

    :param record: one run
    :param column: CSV column of a per-batch quantity
    :param grid: ``(G,)`` target episodes
    :param window: window width in target episodes (> 0)
    :return: ``(G,)`` values
    """
    start, size, value = record.column("target_episodes"), record.column("batch_episodes"), record.column(column)
    keep = np.isfinite(value) & np.isfinite(size)
    start, size, value = start[keep], size[keep], value[keep]
    episodes = np.concatenate([[0.0], np.cumsum(size)])
    mass = np.concatenate([[0.0], np.cumsum(size * value)])
    high = np.searchsorted(start, grid, side="right")
    low = np.searchsorted(start, grid - window, side="left")
    count = episodes[high] - episodes[low]
    windowed = np.divide(mass[high] - mass[low], count, out=np.zeros_like(count), where=count > 0)
    return np.where(count > 0, windowed, step_values(record, column, grid))


#: columns measured once, on the final policy of a run (its last row): their value "at" any budget is that one
FINAL_COLUMNS = ("eval_return",)


def value_at(record: RunRecord, column: str, episodes: float, window: float = 0.0) -> float:
    """
    The run's value of ``column`` after ``episodes`` target episodes (for :data:`FINAL_COLUMNS`, the final
    policy's value).

    :param record: one run
    :param column: CSV column
    :param episodes: target episodes
    :param window: if > 0, :func:`windowed_values` over ``[episodes - window, episodes]`` (for noisy per-batch
        columns such as ``batch_return``); 0: the step value at ``episodes``
    :return: the value (NaN if undefined)
    """
    if column in FINAL_COLUMNS:
        values = record.column(column)
        finite = values[np.isfinite(values)]
        return float(finite[-1]) if finite.size else math.nan
    grid = np.array([float(episodes)])
    if window <= 0:
        return float(step_values(record, column, grid)[0])
    return float(windowed_values(record, column, grid, window)[0])


__all__ = [
    "CONFIG_FILE",
    "TIMING_COLUMNS",
    "TIMING_FIELDS",
    "Band",
    "IncompleteResultsError",
    "RunFileError",
    "RunRecord",
    "format_run_csv",
    "load_results",
    "mean_ci",
    "read_config",
    "read_run_csv",
    "run_name",
    "run_path",
    "step_values",
    "t_band",
    "value_at",
    "variant_order",
    "windowed_values",
    "write_text",
]
