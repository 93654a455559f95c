"""The ``compare`` command and API with tiny settings (the numbers mean nothing; the plumbing is what is tested)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from sb3_mistransfer.experiments.compare import compare, comparison_scenario
from sb3_mistransfer.experiments.results import load_results
from sb3_mistransfer.experiments.scenarios import ScenarioError
from sb3_mistransfer.experiments.transfer import curve_spec, run_curve
from tests.experiments.experiments_testing import csv_files, run_cli

LQG = "mistransfer/LQG1D-v0"
TINY = {
    "target": {"A": 1.0, "B": 1.0},
    "source_tasks": [{"A": 0.9, "B": 1.1}, {"A": 1.1, "B": 0.9}],
    "behaviour_params": [[-0.2], [-0.5]],
    "episodes_per_pair": 2,
    "estimator": "PDCV",
    "step_sizes": (1e-2, 3e-2),
    "seeds": 2,
    "budget": 10,
    "n_min": 2,
    "ess_min": 2,
    "gpomdp_batch": 2,
    "evaluation_every": 5,
    "evaluation_episodes": 2,
}


def test_compare_runs_three_learners_and_chooses_each_step_by_area(tmp_path: Path, source_cache: Path) -> None:
    result = compare(LQG, out=tmp_path / "cmp", workers=0, cache_dir=source_cache, **TINY)
    assert len(csv_files(result.out)) == 3 * 2 * 2  # learners x steps x seeds
    assert [learner.name for learner in result.learners] == ["PDCV with sources", "PDCV sample reuse", "GPOMDP"]
    config, runs = load_results(result.out)
    spec = curve_spec(config)
    assert spec is not None and list(spec.grid) == [0.0, 5.0, 10.0]
    for learner in result.learners:
        # the chosen step is the one with the highest mean area (mean fresh return over 0, 5, 10 episodes)
        means = {key: np.mean([run_curve(r, spec).mean() for r in runs[key]]) for key in learner.steps}
        assert learner.chosen == max(means, key=lambda key: means[key])
    # every curve starts at the common initial policy, measured on the same fresh episodes for every learner
    starts = {run_curve(r, spec)[0] for records in runs.values() for r in records if r.header["seed"] == 0}
    assert len(starts) == 1
    assert math.isfinite(result.threshold)
    assert result.verdict.startswith("Transfer ") and "paired over 2 seeds" in result.verdict
    captions = [caption for caption, _ in result.tables]
    assert captions[0].startswith("transfer metrics") and captions[1].startswith("improvement of each transfer")
    # resumed: nothing is run again
    again = compare(LQG, out=tmp_path / "cmp", workers=0, cache_dir=source_cache, thresholds=(-50.0,), **TINY)
    assert not again.summary.completed and len(again.summary.skipped) == 12
    assert again.threshold == -50.0 and "> -50" in again.tables[0][1]


def test_compare_command_line(tmp_path: Path, source_cache: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "compare", LQG, "--target", json.dumps(TINY["target"]), "--sources", json.dumps(TINY["source_tasks"]),
        "--behaviour", json.dumps(TINY["behaviour_params"]), "--episodes-per-pair", "2", "--estimator", "PDCV",
        "--step-sizes", "1e-2", "--seeds", "2", "--budget", "10", "--n-min", "2", "--ess-min", "2", "--gpomdp-batch", "2",
        "--evaluate-every", "5", "--evaluation-episodes", "2", "--workers", "0", "--out", str(tmp_path / "cli"),
        "--cache-dir", str(source_cache), "--no-progress", "--threshold", "-60",
    ]  # fmt: skip
    status, out, err = run_cli(capsys, *argv)
    assert status == 0, err
    assert "| PDCV with sources | PDCV with sources, adam 1e-02 | 2 |" in out
    assert "episodes until > -60 for good" in out and out.rstrip().splitlines()[-2].startswith("Transfer ")
    with pytest.raises(SystemExit) as stop:
        run_cli(capsys, "compare", LQG, "--target", "{not json")
    assert stop.value.code == 2 and "not valid JSON" in capsys.readouterr().err


def test_compare_needs_sources_or_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="needs source tasks"):
        comparison_scenario(LQG, target={})
    with pytest.raises(ScenarioError, match="not both"):
        comparison_scenario(LQG, source_tasks=[{}], behaviour_params=[[0.0]], dataset=tmp_path / "x.npz")
