"""rl-zoo ``-optimize`` end to end: a 2-trial study of each algorithm, run as README's zoo commands (in subprocesses)."""

import csv
from pathlib import Path
from typing import Any

import pytest
from zoo_testing import ZooRun, run_all

LQG = "mistransfer/LQG1D-v0"
#: seed 2 made the former search space (n_min in [1, 10]) sample n_min = 1 in its first trial, which the default
#: cross-fitted PDCV refuses
SEED = "2"
#: algo -> the hyperparameters its study searches on the shipped LQG config
SEARCHED = {
    "mis_gpomdp": {"learning_rate", "n_min", "ess_min", "offline_steps"},
    "gpomdp": {"learning_rate", "batch_episodes"},
}


def _optimize_args(algo: str) -> list[str]:
    # README's command (the default config) with a small study: 2 trials of 400 steps, one evaluation each
    return ["--algo", algo, "--env", LQG, "-f", "logs", "-optimize", "--n-trials", "2", "-n", "400", "--seed", SEED]


@pytest.fixture(scope="module")
def studies(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("optimize")
    jobs = {
        algo: ("sb3_mistransfer.train", [*_optimize_args(algo), "--no-optim-plots", "--num-threads", "1"]) for algo in SEARCHED
    }
    return {"work": work, "runs": run_all(jobs, {}, work, work / "cache")}


def _report(work: Path, algo: str) -> list[dict[str, str]]:
    reports = sorted((work / "logs" / algo).glob(f"report_{LQG.replace('/', '-')}_2-trials-400-*.csv"))
    assert len(reports) == 1, f"expected one report of the study in {work / 'logs' / algo}, found {reports}"
    assert reports[0].with_suffix(".pkl").is_file()
    with reports[0].open(newline="") as stream:
        return list(csv.DictReader(stream))


@pytest.mark.parametrize("algo", sorted(SEARCHED))
def test_a_two_trial_study_exits_0_and_writes_its_report(studies: dict[str, Any], algo: str) -> None:
    run: ZooRun = studies["runs"][algo].check()
    assert "Number of finished trials:  2" in run.stdout, run.stdout[-3000:]
    rows = _report(studies["work"], algo)
    assert [row["state"] for row in rows] == ["COMPLETE", "COMPLETE"], rows
    assert {key[len("params_") :] for key in rows[0] if key.startswith("params_")} == SEARCHED[algo]
    for row in rows:
        assert float(row["value"]) < 0.0  # an LQG return: the trial trained and was evaluated
        assert 1e-6 <= float(row["params_learning_rate"]) <= 1e-1


def test_the_study_samples_only_valid_n_min(studies: dict[str, Any]) -> None:
    run = studies["runs"]["mis_gpomdp"].check()
    expected = (
        "Search space: learning_rate in [1e-06, 0.1], n_min in [2, 10], ess_min in [5, 100], offline_steps in {1, 5, 20, auto}"
    )
    assert expected in run.stdout
    assert all(int(row["params_n_min"]) >= 2 for row in _report(studies["work"], "mis_gpomdp"))
