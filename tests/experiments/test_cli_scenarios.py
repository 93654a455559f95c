"""Every scenario end to end through the command line at smoke-test size: run, plot and report."""

import json
from pathlib import Path

import numpy as np
import pytest

from sb3_mistransfer.experiments.results import read_run_csv, run_path
from sb3_mistransfer.experiments.runs import result_config
from sb3_mistransfer.experiments.scenarios import SCENARIOS, get_scenario
from tests.experiments.experiments_testing import run_cli

BUDGET = 6
#: the step-size sweep has 90 variants; a handful covers learners of both optimizers and the exact references.
#: lqr-diagnostics has the variants of lqr-transfer (run in full above); a subset checks its own panels.
EXTRA_ARGS = {
    "lqr-diagnostics": ["--variants", "pd-is", "pdcv", "gpomdp-10", "exact-5"],
    "lqr-step-sizes": [
        "--variants",
        "pdcv@sgd-1e-05",
        "pdcv@adam-1e-02",
        "gpomdp-5@sgd-3e-04",
        "exact-5@sgd-1e-05",
        "exact-5@sgd-3e-04",
    ],
}


def _check_run(out: Path, key: str, seed: int, config: dict, stdout: str) -> None:
    record = read_run_csv(run_path(out, key, seed))
    assert record.header["config"] == result_config(config["variants"][key])
    assert record.header["seed"] == seed
    if record.status == "error":
        # The library refused the data (e.g. a model estimator that cannot explain a target transition with the
        # tiny smoke sources): recorded with its message, and said so.
        assert record.footer["message"] and f"{key}/seed-{seed:03d}: {record.footer['message']}" in stdout
        return
    assert record.status == "ok"
    episodes = record.column("target_episodes")
    assert episodes[0] == 0 and np.all(np.diff(episodes) > 0)
    assert episodes[-1] >= BUDGET > episodes[-2]  # the last batch started before the budget was spent
    if config["variants"][key]["kind"] == "learner":
        batches = record.column("batch_episodes")
        # Row k's batch is collected with theta_k: the next row starts after it.
        np.testing.assert_array_equal(episodes[1:], np.cumsum(batches[:-1]))
        assert np.isnan(batches[-1]) and np.all(np.isfinite(record.column("ess")[:-1]))


#: the slowest smoke runs (35-40 s each): in the slow suite only, to keep the default run short. Their policy classes
#: are checked elsewhere (tests/mis_gpomdp/test_mlp_policy.py, test_unbiased_policies.py) and minigolf-step-sizes
#: runs the same fresh-episode curve path in the default suite
SLOW_SCENARIOS = {"cartpole-mlp-step-sizes", "discrete-cartpole-step-sizes", "cartpole-step-sizes"}


@pytest.mark.parametrize(
    "name", [pytest.param(name, marks=pytest.mark.slow) if name in SLOW_SCENARIOS else name for name in sorted(SCENARIOS)]
)
def test_scenario_runs_plots_and_reports(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], source_cache: Path
) -> None:
    out = tmp_path / name
    argv = ["run", name, "--seeds", "2", "--budget", str(BUDGET), "--workers", "0", "--smoke", "--no-progress"]
    status, stdout, stderr = run_cli(
        capsys, *argv, "--out", str(out), "--cache-dir", str(source_cache), *EXTRA_ARGS.get(name, [])
    )
    assert status == 0, stdout + stderr
    config = json.loads((out / "config.json").read_text())
    scenario = get_scenario(name)
    asked = set(EXTRA_ARGS[name][1:]) if name in EXTRA_ARGS else {v.key for v in scenario.variants}
    assert set(config["runs"]) | set(config["unavailable"]) == asked
    assert config["runs"], "no variant ran"
    for key, reason in config["unavailable"].items():
        # Only variants the library does not provide yet may be skipped, and the run says so.
        assert "not available" in reason and f"not run: {key}" in stdout
    for key, seeds in config["runs"].items():
        assert seeds == ([0] if scenario.variant(key).deterministic else [0, 1])
        for seed in seeds:
            _check_run(out, key, seed, config, stdout)

    status, stdout, stderr = run_cli(capsys, "plot", str(out))
    assert status == 0, stderr
    png = out / f"{name}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    status, stdout, stderr = run_cli(capsys, "report", str(out))
    assert status == 0, stderr
    for key in config["runs"]:
        meta = config["variants"][key]
        # Curves are tabulated per variant; the sweep per estimator (its group) and step size.
        assert (meta["group"] if scenario.kind == "step-sizes" else meta["label"]) in stdout
    assert "Smoke-test sizes" in stdout
