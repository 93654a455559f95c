"""Run files (format, completeness) and the statistics drawn from them, against hand computations."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from sb3_mistransfer.experiments.results import (
    RunFileError,
    format_run_csv,
    mean_ci,
    read_run_csv,
    step_values,
    t_band,
    value_at,
    windowed_values,
)

HEADER = {"scenario": "s", "variant": "v", "seed": 3}


def _rows() -> list[dict[str, float]]:
    # Four iterations: batches of 5, 5, 20 and the final parameters.
    return [
        {"iteration": 0.0, "target_episodes": 0.0, "batch_episodes": 5.0, "metric": 0.1, "batch_return": -10.0},
        {"iteration": 1.0, "target_episodes": 5.0, "batch_episodes": 5.0, "metric": 1 / 3, "batch_return": -6.0},
        {"iteration": 2.0, "target_episodes": 10.0, "batch_episodes": 20.0, "metric": math.nan, "batch_return": -2.0},
        {"iteration": 3.0, "target_episodes": 30.0, "batch_episodes": math.nan, "metric": -2.5e-300, "batch_return": math.nan},
    ]


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.csv"
    path.write_text(text)
    return path


def test_run_files_round_trip_exactly(tmp_path: Path) -> None:
    text = format_run_csv(HEADER, _rows(), {"status": "ok", "wall_time": 1.5})
    record = read_run_csv(_write(tmp_path, text))
    assert record.header == HEADER and record.status == "ok" and record.footer["rows"] == 4
    for name in _rows()[0]:
        expected = np.array([row[name] for row in _rows()])
        np.testing.assert_array_equal(record.columns[name], expected)  # bit-exact, NaN included
    assert np.isnan(record.column("not-a-column")).all()
    with pytest.raises(ValueError, match="differ from the first row"):
        format_run_csv(HEADER, [_rows()[0], {"iteration": 1.0}], {"status": "ok"})


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda text: text[: text.rindex("# end")], "half-written"),  # no end line
        (lambda text: text[: len(text) // 2], "half-written"),  # cut in a row
        (lambda text: text.replace("\n1,5,", "\n"), "row 1 has 3 values for 5 columns"),  # a damaged row
        (lambda text: "".join(line for line in text.splitlines(keepends=True) if not line.startswith("2,")), "half-written"),
        (lambda text: text.rstrip("\n"), "half-written"),  # the end line itself is cut
        (lambda text: text.replace("# run ", ""), "not a run file"),
        (lambda text: text.replace('"rows": 4', '"rows": 4x'), "corrupt"),
    ],
)
def test_damaged_run_files_are_reported(tmp_path: Path, damage: object, message: str) -> None:
    text = format_run_csv(HEADER, _rows(), {"status": "ok", "wall_time": 1.5})
    with pytest.raises(RunFileError, match=message):
        read_run_csv(_write(tmp_path, damage(text)))  # type: ignore[operator]
    with pytest.raises(RunFileError, match="missing"):
        read_run_csv(tmp_path / "absent.csv")


def test_curves_are_step_functions_of_target_episodes(tmp_path: Path) -> None:
    record = read_run_csv(_write(tmp_path, format_run_csv(HEADER, _rows(), {"status": "ok"})))
    grid = np.array([0.0, 4.9, 5.0, 12.0, 29.0, 30.0, 45.0])
    # theta_k holds from the episodes collected before it until the next batch is used; NaN rows are skipped.
    np.testing.assert_array_equal(step_values(record, "metric", grid), [0.1, 0.1, 1 / 3, 1 / 3, 1 / 3, -2.5e-300, -2.5e-300])
    np.testing.assert_array_equal(step_values(record, "batch_return", grid), [-10, -10, -6, -2, -2, -2, -2])
    by_iteration = step_values(record, "batch_episodes", np.arange(5.0), x="iteration")
    np.testing.assert_array_equal(by_iteration[:3], [5, 5, 20])
    assert np.isnan(by_iteration[3:]).all()  # no batch after the last parameters, nothing past the last iteration
    assert value_at(record, "metric", 7) == 1 / 3
    # Episode-weighted mean of the batches started within [12 - 12, 12]: (5 * -10 + 5 * -6 + 20 * -2) / 30.
    assert value_at(record, "batch_return", 12, window=12) == pytest.approx((5 * -10 + 5 * -6 + 20 * -2) / 30)
    assert value_at(record, "batch_return", 12, window=7) == pytest.approx((5 * -6 + 20 * -2) / 25)  # from 5
    assert value_at(record, "batch_return", 12, window=1) == -2.0  # none started in [11, 12]: the step value
    smoothed = windowed_values(record, "batch_return", np.array([0.0, 5.0, 9.0, 30.0]), window=5)
    np.testing.assert_allclose(smoothed, [-10, (5 * -10 + 5 * -6) / 10, -6, -2])


def test_student_t_bands_match_scipy() -> None:
    rng = np.random.default_rng(0)
    values = rng.normal(size=(7, 4))
    values[2, 1] = np.nan  # a run without a value there
    band = t_band(values, np.arange(4.0))
    for k in range(4):
        column = values[:, k][np.isfinite(values[:, k])]
        low, high = stats.t.interval(0.95, column.size - 1, loc=column.mean(), scale=stats.sem(column))
        assert band.n[k] == column.size
        assert band.mean[k] == pytest.approx(column.mean()) and band.low[k] == pytest.approx(low)
        assert band.high[k] == pytest.approx(high)
    single = t_band(np.array([[1.0, np.nan]]), np.arange(2.0))
    assert single.low[0] == single.high[0] == 1.0 and np.isnan(single.mean[1])
    mean, half, n = mean_ci([1.0, 2.0, np.nan, 4.0])
    assert n == 3 and mean == pytest.approx(7 / 3)
    assert half == pytest.approx(stats.t.ppf(0.975, 2) * np.std([1, 2, 4], ddof=1) / math.sqrt(3))
    empty_mean, _, empty_n = mean_ci([])
    assert empty_n == 0 and math.isnan(empty_mean)
    assert mean_ci([5.0])[0] == 5.0 and math.isnan(mean_ci([5.0])[1])
