"""The runner: resuming, refusing mixed configurations, naming incomplete runs, identical results on every backend."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sb3_mistransfer.experiments.results import read_run_csv, run_path, step_values
from sb3_mistransfer.experiments.runner import run_scenario, unavailable_reason
from sb3_mistransfer.experiments.runs import package_root
from sb3_mistransfer.experiments.scenarios import SCENARIOS, Scenario, ScenarioError, get_scenario
from sb3_mistransfer.mis_gpomdp import MISGPOMDP
from tests.experiments.experiments_testing import csv_files, run_cli, timing_free, without_timing

#: a cheap configuration: no sources, three kinds of runs (MIS learner, GPOMDP, exact gradient)
SAMPLE_REUSE = ["lqr-sample-reuse", "--variants", "pdcv-sr", "gpomdp-10", "exact-10", "--workers", "0", "--budget", "20"]
#: with sources (smoke size) for the backend comparisons
TRANSFER = ["lqr-transfer", "--variants", "pdcv", "gpomdp-5", "--budget", "10", "--smoke", "--seeds", "2"]


def _run(capsys: pytest.CaptureFixture[str], out: Path, *argv: str) -> tuple[int, str, str]:
    return run_cli(capsys, "run", *argv, "--out", str(out), "--no-progress")


def test_resume_skips_finished_runs_and_redoes_half_written_ones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "reuse"
    status, stdout, stderr = _run(capsys, out, *SAMPLE_REUSE, "--seeds", "2")
    assert status == 0, stderr
    assert "5 runs done" in stdout  # 2 seeds x 2 learners + 1 exact-gradient run
    first = {p: (out / p).read_text() for p in csv_files(out)}
    stamps = {p: (out / p).stat().st_mtime_ns for p in first}

    half = run_path(out, "pdcv-sr", 1)
    half.write_text("".join(half.read_text().splitlines(keepends=True)[:-2]))  # lose the last row and the end line
    missing = run_path(out, "gpomdp-10", 0)
    missing.unlink()
    summary = run_scenario(
        "lqr-sample-reuse", out, seeds=3, workers=0, budget=20, variants=["pdcv-sr", "gpomdp-10", "exact-10"], progress=False
    )
    redone = {"pdcv-sr/seed-001", "gpomdp-10/seed-000"}
    new = {"pdcv-sr/seed-002", "gpomdp-10/seed-002"}
    assert set(summary.completed) == redone | new
    assert summary.redone == ["pdcv-sr/seed-001"]  # the half-written one (the missing one is simply run)
    assert set(summary.skipped) == {"pdcv-sr/seed-000", "gpomdp-10/seed-001", "exact-10/seed-000"}
    for path, text in first.items():
        name = f"{path.parent.name}/{path.stem}"
        if name in redone:
            # Rerun from scratch: the same file again, timing aside.
            assert without_timing(out / path) == timing_free(text)
        else:
            assert (out / path).stat().st_mtime_ns == stamps[path], f"{name} was rewritten"
    config = json.loads((out / "config.json").read_text())
    assert config["runs"] == {"pdcv-sr": [0, 1, 2], "gpomdp-10": [0, 1, 2], "exact-10": [0]}

    status, stdout, _ = _run(capsys, out, *SAMPLE_REUSE, "--seeds", "3")
    assert status == 0 and "0 runs done" in stdout and "7 already finished" in stdout


def test_a_folder_of_other_settings_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "reuse"
    assert _run(capsys, out, *SAMPLE_REUSE, "--seeds", "1")[0] == 0
    before = {p: (out / p).read_text() for p in csv_files(out)}
    status, _, stderr = _run(capsys, out, *SAMPLE_REUSE, "--budget", "30", "--seeds", "1")
    assert status == 2 and "budget = 20" in stderr and "another --out" in stderr
    status, _, stderr = _run(capsys, out, *SAMPLE_REUSE, "--seeds", "1", "--smoke")
    assert status == 2 and "smoke" in stderr
    scenario = SCENARIOS["lqr-sample-reuse"]
    variant = scenario.variant("pdcv-sr")

    def edited(**changes: object) -> Scenario:
        others = tuple(v for v in scenario.variants if v.key != "pdcv-sr")
        return replace(scenario, variants=(replace(variant, **changes), *others))  # type: ignore[arg-type]

    # A new label is not a new configuration: the finished runs are kept.
    monkeypatch.setitem(SCENARIOS, "lqr-sample-reuse", edited(label="renamed"))
    status, stdout, _ = _run(capsys, out, *SAMPLE_REUSE, "--seeds", "1")
    assert status == 0 and "3 already finished" in stdout
    assert json.loads((out / "config.json").read_text())["variants"]["pdcv-sr"]["label"] == "renamed"
    # Another step size is: refused, naming the variant and what differs.
    monkeypatch.setitem(SCENARIOS, "lqr-sample-reuse", edited(params={"learning_rate": 1e-6}))
    status, _, stderr = _run(capsys, out, *SAMPLE_REUSE, "--seeds", "1")
    assert status == 2 and "variant 'pdcv-sr' with another configuration (differs in ['params'])" in stderr
    assert {p: (out / p).read_text() for p in csv_files(out)} == before


def test_plot_and_report_name_the_incomplete_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "reuse"
    assert _run(capsys, out, *SAMPLE_REUSE, "--seeds", "2")[0] == 0
    run_path(out, "gpomdp-10", 1).unlink()
    half = run_path(out, "pdcv-sr", 0)
    text = half.read_text()
    half.write_text(text[: len(text) // 2])  # cut in the middle of a row
    for command in ("plot", "report"):
        status, _, stderr = run_cli(capsys, command, str(out))
        assert status == 2
        assert "run gpomdp-10/seed-001 is incomplete" in stderr and "missing" in stderr
        assert "run pdcv-sr/seed-000 is incomplete" in stderr and "half-written" in stderr
        assert "pdcv-sr/seed-001" not in stderr and "exact-10" not in stderr
    status, _, _ = run_cli(capsys, "plot", str(out), "--partial")
    assert status == 0 and (out / "lqr-sample-reuse.png").exists()


def test_diverging_and_stopped_runs_are_recorded_and_failing_ones_retried(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "reuse"
    train = MISGPOMDP.train

    def diverge_at_second_step(self: MISGPOMDP) -> None:
        if self._n_updates == 1:
            raise ValueError(f"the {self.estimator} gradient is not finite ([nan]); check the data and the step size")
        train(self)

    monkeypatch.setattr(MISGPOMDP, "train", diverge_at_second_step)
    status, stdout, _ = _run(capsys, out, *SAMPLE_REUSE, "--seeds", "1")
    assert status == 0 and "(2 diverged, 0 stopped by an error)" in stdout
    record = read_run_csv(run_path(out, "pdcv-sr", 0))
    assert record.status == "diverged" and "not finite" in record.footer["message"]
    # Rows: the step taken, the batch whose step failed (no step statistics) and the final parameters.
    assert record.columns["iteration"].tolist() == [0, 1, 2]
    assert record.columns["batch_episodes"].tolist()[:2] == [10, 10]
    assert np.isfinite(record.columns["ess"][0]) and np.isnan(record.columns["ess"][1])
    assert record.columns["theta_0"][2] == record.columns["theta_0"][1]  # the failed step did not move theta
    # A diverged run keeps its last parameters up to the budget (its distance counts in the means).
    assert step_values(record, "distance", np.array([20.0]))[0] == record.columns["distance"][2]

    def refuse_data(self: MISGPOMDP) -> None:
        if self._n_updates == 1:
            raise ValueError("every candidate gives zero density to some target transition")
        train(self)

    # The library refusing the data (a ValueError) stops the run; it is recorded and its curve ends there.
    monkeypatch.setattr(MISGPOMDP, "train", refuse_data)
    stopped = tmp_path / "stopped"
    status, stdout, _ = _run(capsys, stopped, *SAMPLE_REUSE, "--budget", "30", "--seeds", "1")
    assert status == 0 and "(0 diverged, 2 stopped by an error)" in stdout
    assert "pdcv-sr/seed-000: ValueError: every candidate gives zero density" in stdout
    record = read_run_csv(run_path(stopped, "pdcv-sr", 0))
    assert record.status == "error" and record.columns["target_episodes"].tolist() == [0, 10, 20]
    np.testing.assert_array_equal(np.isnan(step_values(record, "distance", np.array([10.0, 20.0, 30.0]))), [0, 0, 1])
    status, stdout, _ = run_cli(capsys, "report", str(stopped))
    assert status == 0 and "`pdcv-sr`: 1 run(s) stopped by an error" in stdout and "| 1/1 |" in stdout

    def refuse_at_construction(self: MISGPOMDP) -> None:
        raise ValueError("sources refused")

    # Refused before the first batch: an empty but complete run, which plots and reports still handle.
    monkeypatch.setattr(MISGPOMDP, "_setup_model", refuse_at_construction)
    empty = tmp_path / "empty"
    assert _run(capsys, empty, *SAMPLE_REUSE, "--seeds", "1")[0] == 0
    assert read_run_csv(run_path(empty, "pdcv-sr", 0)).columns["iteration"].size == 0
    for command in ("plot", "report"):
        assert run_cli(capsys, command, str(empty))[0] == 0
    monkeypatch.undo()
    monkeypatch.setattr(MISGPOMDP, "train", train)

    def fail(self: MISGPOMDP) -> None:
        raise RuntimeError("a bug")

    monkeypatch.setattr(MISGPOMDP, "train", fail)
    other = tmp_path / "failing"
    status, stdout, stderr = _run(capsys, other, *SAMPLE_REUSE, "--seeds", "1")
    assert status == 1 and "RuntimeError: a bug" in stderr and "failed: pdcv-sr/seed-000" in stdout
    assert not run_path(other, "pdcv-sr", 0).exists() and run_path(other, "exact-10", 0).exists()
    monkeypatch.setattr(MISGPOMDP, "train", train)
    status, stdout, _ = _run(capsys, other, *SAMPLE_REUSE, "--seeds", "1")
    assert status == 0 and "2 runs done" in stdout and "1 already finished" in stdout


@pytest.fixture(scope="module")
def in_process_results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The transfer configuration run in this process (the reference of the backend comparisons)."""
    out = tmp_path_factory.mktemp("in-process")
    cache = tmp_path_factory.mktemp("cache-in-process")
    from sb3_mistransfer.experiments.cli import main

    assert main(["run", *TRANSFER, "--workers", "0", "--out", str(out), "--cache-dir", str(cache), "--no-progress"]) == 0
    return out


def _assert_same_results(left: Path, right: Path) -> None:
    files = csv_files(left)
    assert files == csv_files(right) and len(files) == 4
    for path in files:
        assert without_timing(left / path) == without_timing(right / path), path


def test_process_pool_gives_the_results_of_a_single_process(
    in_process_results: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Separate caches: the workers build the source datasets themselves.
    out = tmp_path / "pool"
    status, _, stderr = _run(capsys, out, *TRANSFER, "--workers", "2", "--cache-dir", str(tmp_path / "cache"))
    assert status == 0, stderr
    _assert_same_results(in_process_results, out)


def test_ray_backend_gives_the_results_of_the_process_backend(
    in_process_results: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # a local Ray instance
    # From another folder: Ray workers must still import this copy of the package, not an installed one.
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "ray"
    # One Ray worker: a second one would only add a second interpreter start on a two-core machine.
    summary = run_scenario(
        TRANSFER[0],
        out,
        seeds=2,
        workers=1,
        budget=10,
        backend="ray",
        variants=TRANSFER[2:4],
        smoke=True,
        cache_dir=tmp_path / "cache",
        progress=False,
    )
    assert summary.ok, summary.failed
    assert summary.worker_packages == {package_root()}
    _assert_same_results(in_process_results, out)


def test_model_variants_are_unavailable_or_valid_and_misconfigurations_are_errors() -> None:
    scenario = get_scenario("cartpole-models")
    for variant in scenario.variants:
        reason = unavailable_reason(scenario, variant)
        assert reason is None or "not available in this version" in reason
    ideal = scenario.variant("pd-mis-ideal")
    assert unavailable_reason(scenario, ideal) is None
    with pytest.raises(ScenarioError, match="'pd-mis-ideal' of scenario 'cartpole-models' is misconfigured: n_min"):
        unavailable_reason(scenario, replace(ideal, params={"n_min": 0}))
    with pytest.raises(ScenarioError, match="unknown estimator"):
        unavailable_reason(scenario, replace(ideal, estimator="PDXV"))


def test_unknown_names_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, _, stderr = _run(capsys, tmp_path / "x", "lqr-transfer", "--variants", "pdcv", "nope")
    assert status == 2 and "no variant(s) ['nope']" in stderr
    status, _, stderr = run_cli(capsys, "plot", str(tmp_path / "nowhere"))
    assert status == 2 and "config.json is missing" in stderr
