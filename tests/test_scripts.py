"""The command-line scripts: help with defaults, small sizes, budgets shown honestly, progress over runs."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sb3_mistransfer.experiments import sample_efficiency
from sb3_mistransfer.experiments.lqg import RunResult

REPO = Path(__file__).resolve().parents[1]
BENCHMARK = REPO / "benchmarks" / "lqg_transfer.py"


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, *args],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def _options_with_defaults(help_text: str) -> list[str]:
    """Each option of an argparse help text with whether its help states a default."""
    lines = help_text.split("options:")[1].splitlines()
    options, current = [], ""
    for line in lines:
        if line.startswith("  -") and not line.startswith("  -h"):
            if current:
                options.append(current)
            current = line
        elif current:
            current += " " + line.strip()
    return [*options, current] if current else options


# -- benchmarks/lqg_transfer.py -------------------------------------------------------------------------------------


def test_benchmark_runs_few_iterations_and_names_the_env() -> None:
    done = _run(str(BENCHMARK), "--iterations", "2", "--no-scaling")
    assert done.returncode == 0, done.stderr
    assert "1-D LQG transfer benchmark (mistransfer/LQG1D-v0): 2 iterations" in done.stdout
    assert "LQR" not in done.stdout
    rows = done.stdout.split("PDCV estimator time along the run:")[1].splitlines()[2:]
    assert [int(row.split()[0]) for row in rows if row.strip()] == [1, 2]  # the rows that exist, no crash


def test_benchmark_help_gives_every_default_and_refuses_bad_sizes() -> None:
    done = _run(str(BENCHMARK), "--help")
    assert done.returncode == 0
    options = _options_with_defaults(done.stdout)
    assert len(options) == 5
    for option in options:
        assert "(default:" in option, option
    bad = _run(str(BENCHMARK), "--iterations", "0")
    assert bad.returncode == 2 and "must be a positive integer, got 0" in bad.stderr


# -- sample_efficiency ------------------------------------------------------------------------------------------------


def _result(seed: int, last_episode: int) -> RunResult:
    episodes = np.arange(0, last_episode + 1, 50)
    return RunResult("PDCV", seed, episodes, np.linspace(0.5, 0.1, episodes.shape[0]))


def test_table_shows_na_past_the_budget_and_for_one_run() -> None:
    results = {"PDCV": [_result(0, 250), _result(1, 250)], "GPOMDP": [_result(0, 250)]}
    lines = sample_efficiency.table(results, checkpoints=(250, 500, 1000), budget=250).splitlines()
    pdcv = [cell.strip() for cell in lines[2].split("|")[1:-1]]
    gpomdp = [cell.strip() for cell in lines[3].split("|")[1:-1]]
    assert pdcv[0] == "PDCV" and pdcv[1] == "0.100 ± 0.000" and pdcv[2:4] == ["n/a", "n/a"]
    assert gpomdp[1] == "0.100 ± n/a" and gpomdp[2:4] == ["n/a", "n/a"]  # a single run has no standard error


def test_sample_efficiency_cli(capsys: pytest.CaptureFixture[str]) -> None:
    sample_efficiency.main(["--seeds", "1", "--episodes", "10", "--estimators", "gpomdp"])
    out, err = capsys.readouterr()
    header, _, row = out.strip().splitlines()
    assert header.split("|")[2].strip() == "10 episodes"  # the budget has its own column
    cells = [cell.strip() for cell in row.split("|")[1:-1]]
    assert cells[0] == "GPOMDP" and cells[1].endswith("± n/a") and cells[2:5] == ["n/a", "n/a", "n/a"]
    assert "runs: 100%" in err and "1/1" in err  # the progress bar over runs


def test_sample_efficiency_help_gives_every_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        sample_efficiency.main(["--help"])
    assert stop.value.code == 0
    options = _options_with_defaults(capsys.readouterr().out)
    assert len(options) == 5
    for option in options:
        assert "(default:" in option, option
    with pytest.raises(SystemExit) as stop:
        sample_efficiency.main(["--estimators", "NES"])
    assert stop.value.code == 2 and "unknown estimator 'NES'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sample_efficiency.main(["--seeds", "0"])
    assert "must be a positive integer, got 0" in capsys.readouterr().err


# -- the main job ---------------------------------------------------------------------------------------------------


def test_main_job_runs_the_fair_control_and_names_every_run() -> None:
    done = _run("-m", "sb3_mistransfer.experiments.lqg_transfer", "--episodes", "20", "--no-progress")
    assert done.returncode == 0, done.stderr
    result = done.stdout.split("Result after 20 target episodes (one seed):")[1].split("\nTransfer metrics")[0]
    labels = [line.split(":")[0].strip() for line in result.splitlines() if "|theta - K*|" in line]
    assert labels == [
        "PDCV", "GPOMDP (batch 10)", "GPOMDP (batch 5)", "PDCV, <= 20 offline steps", "PDCV, offline steps auto"
    ]  # fmt: skip
    assert "GPOMDP (batch 5) takes one gradient step per 5 episodes" in done.stdout
    assert "several steps per batch on all stored data" in done.stdout
    metrics = done.stdout.split("Transfer metrics on the curve")[1].split("\n\n")[0].splitlines()[1:]
    assert [line.split(":")[0].strip() for line in metrics] == labels
    areas = {line.split(":")[0].strip(): float(line.split("area ")[1].split(",")[0]) for line in metrics}
    last = done.stdout.rstrip().splitlines()[-1]
    assert last.startswith("What transfer ")
    # the line is computed from the metrics: the best run with sources by area against the best without
    best = min(("PDCV", "PDCV, <= 20 offline steps", "PDCV, offline steps auto"), key=lambda k: areas[k])
    base = min(("GPOMDP (batch 10)", "GPOMDP (batch 5)"), key=lambda k: areas[k])
    assert f"{best} averages |theta - K*| = {areas[best]:.3f}" in last and f"for {base}, the best" in last
    assert ("bought (one seed)" in last) == (areas[best] < areas[base])


def test_main_job_without_the_control_and_with_bad_sizes() -> None:
    done = _run(
        "-m", "sb3_mistransfer.experiments.lqg_transfer", "--episodes", "10", "--no-progress", "--control-batch", "0",
        "--no-offline",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "GPOMDP (batch 5)" not in done.stdout and "GPOMDP (batch 10)" in done.stdout
    assert "offline" not in done.stdout
    refused = _run("-m", "sb3_mistransfer.experiments.lqg_transfer", "--episodes", "0")
    assert refused.returncode == 2 and "--episodes must be positive" in refused.stderr
