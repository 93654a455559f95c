"""Report tables against hand computations on hand-made result folders, and the results-page blocks."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from sb3_mistransfer.experiments.report import build_report, update_page
from sb3_mistransfer.experiments.results import format_run_csv, run_path, write_text
from sb3_mistransfer.experiments.scenarios import ScenarioError

#: final |theta - K*| per seed of three variants (lower is better); theta_0 is 0.5 away
FINAL = {"pdcv": [0.20, 0.25, 0.30, 0.22], "gpomdp-10": [0.30, 0.33, 0.41, 0.31], "pdcv-sr": [0.21, 0.35, 0.29, 1.5]}


def _meta(label: str, estimator: str, sources: bool, role: str = "paper", **params: float) -> dict:
    return {
        "label": label,
        "role": role,
        "kind": "learner",
        "group": "",
        "note": "",
        "env_id": "mistransfer/LQG1D-v0",
        "env_kwargs": {},
        "sources": {"kind": "fixed-tasks"} if sources else None,
        "params": {"estimator": estimator, **params},
    }


def _folder(tmp_path: Path, variants: dict, finals: dict, kind: str = "curves") -> Path:
    config = {
        "scenario": "test-scenario",
        "title": "t",
        "figure": "Fig. 0",
        "description": "d",
        "kind": kind,
        "budget": 10,
        "smoke": False,
        "headline": "distance",
        "higher_is_better": False,
        "checkpoints": [0.5, 1.0],
        "panels": [{"column": "distance", "ylabel": "|theta - K*|", "x": "episodes", "log": False}],
        "variants": variants,
        "variant_order": list(variants),
        "runs": {key: list(range(len(values))) for key, values in finals.items()},
        "unavailable": {},
    }
    write_text(tmp_path / "config.json", json.dumps(config))
    for key, values in finals.items():
        for seed, final in enumerate(values):
            rows = [
                {"iteration": 0.0, "target_episodes": 0.0, "distance": 0.5, "batch_episodes": 5.0},
                {"iteration": 1.0, "target_episodes": 5.0, "distance": 0.4, "batch_episodes": 5.0},
                {"iteration": 2.0, "target_episodes": 10.0, "distance": final, "batch_episodes": math.nan},
            ]
            header = {"scenario": "test-scenario", "variant": key, "seed": seed}
            status = "diverged" if final > 1.4 else "ok"
            text = format_run_csv(header, rows, {"status": status, "wall_time": 1.0, "cpu_time": 2.0})
            write_text(run_path(tmp_path, key, seed), text)
    return tmp_path


def _ci(values: list[float]) -> str:
    """``mean ± half-width`` of the Student-t 95% interval, the half-width at two significant digits."""
    array = np.array(values)
    mean, half = array.mean(), stats.t.ppf(0.975, array.size - 1) * array.std(ddof=1) / math.sqrt(array.size)
    decimals = 1 - math.floor(math.log10(half))
    return f"{mean:.{decimals}f} ± {half:.{decimals}f}"


def test_headline_and_paired_tables(tmp_path: Path) -> None:
    variants = {
        "pdcv": _meta("PDCV", "PDCV", sources=True),
        "gpomdp-10": _meta("GPOMDP (batch 10)", "GPOMDP", sources=False),
        "pdcv-sr": _meta("PDCV sample reuse", "PDCV", sources=False, role="control"),
    }
    report = build_report(_folder(tmp_path, variants, FINAL))
    (_, headline), (_, sampling), (caption, paired) = report.tables[-3:]
    lines = {line.split(" | ")[0].strip("| "): line for line in headline.splitlines()[2:]}
    assert f"| 0.400 ± 0 | {_ci(FINAL['pdcv'])} | 0/4 |" in lines["PDCV"]  # after 5 episodes: 0.4 for every seed
    assert "| 1/4 |" in lines["PDCV sample reuse"]  # one run ended 3 times farther than it started
    assert "| 2.00 ± 0 | 5.00 ± 0 |" in sampling  # iterations and episodes per iteration
    # Improvement of PDCV over each baseline, paired by seed, positive = closer to K*.
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:] for line in paired.splitlines()[2:]}
    for column, base in enumerate(("gpomdp-10", "pdcv-sr")):
        differences = [b - a for a, b in zip(FINAL["pdcv"], FINAL[base], strict=True)]
        assert rows["PDCV"][column].strip(" |").startswith(_ci(differences))
    assert "(better)" in rows["PDCV"][0] and "(no significant difference)" in rows["PDCV"][1]
    assert "positive = better" in caption and len(rows) == 1  # the baselines are not compared with themselves
    assert any("12 runs" in note and "24.0 s of CPU" in note for note in report.notes)


def test_step_size_tables(tmp_path: Path) -> None:
    variants, finals = {}, {}
    for group, values in (
        ("PDCV", {1e-5: [0.3, 0.32], 1e-4: [0.1, 0.12]}),
        ("GPOMDP (batch 5)", {1e-5: [0.2, 0.24], 1e-4: [0.15, 1.5]}),
    ):
        for rate, runs in values.items():
            key = f"{group[:4]}@sgd-{rate:.0e}"
            variants[key] = {**_meta(group, "PDCV", False, learning_rate=rate, optimizer="sgd"), "group": group}
            finals[key] = runs
    report = build_report(_folder(tmp_path, variants, finals, kind="step-sizes"))
    (_, sgd), (_, best) = report.tables[-2:]
    assert "[1/2]" in sgd and sgd.count("[0/2]") == 3  # the run ending at 1.5 diverged
    rows = {line.split(" | ")[0].strip("| "): line for line in best.splitlines()[2:]}
    assert "1e-04 (0.110)" in rows["PDCV"] and "1e-05 (0.220)" in rows["GPOMDP (batch 5)"]  # 0.825 mean at 1e-4


def test_transfer_metrics_at_the_step_chosen_by_area(tmp_path: Path) -> None:
    # every run: 0.5 for episodes 0-4, 0.4 for 5-9, its final value at 10 (grid 0 .. 10: 11 points)
    finals = {"pdcv": FINAL["pdcv"], "g@1e-05": [0.30, 0.33, 0.41, 0.31], "g@1e-04": [0.35, 0.36, 0.2, 0.34]}
    variants = {"pdcv": _meta("PDCV", "PDCV", sources=True)}
    for key in ("g@1e-05", "g@1e-04"):
        rate = float(key.split("@")[1])
        variants[key] = {**_meta(f"GPOMDP, sgd {key[2:]}", "GPOMDP", False, learning_rate=rate), "group": "GPOMDP (batch 10)"}
    folder = _folder(tmp_path, variants, finals)
    config = json.loads((folder / "config.json").read_text())
    write_text(folder / "config.json", json.dumps({**config, "thresholds": [0.35], "jumpstart_episodes": 5}))
    report = build_report(folder)
    (_, chosen), (_, paired), (_, best) = report.tables[:3]
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:] for line in chosen.splitlines()[2:]}
    areas = {key: [(5 * 0.5 + 5 * 0.4 + f) / 11 for f in values] for key, values in finals.items()}
    lowest = min(("g@1e-05", "g@1e-04"), key=lambda key: np.mean(areas[key]))  # the hand-written argmin
    assert lowest == "g@1e-04" and rows["GPOMDP"][0] == "GPOMDP, sgd 1e-04"
    assert rows["PDCV"][2] == _ci(areas["pdcv"]) and rows["GPOMDP"][2] == _ci(areas["g@1e-04"])
    assert rows["PDCV"][3] == "0.400 ± 0"  # after 5 episodes
    # within 0.35 for good: from 10 on when the final value is strictly below it, never otherwise
    assert rows["PDCV"][4] == "10 (4/4)" and rows["GPOMDP"][4] == "> 10 (2/4)"
    ratio = np.mean(areas["g@1e-04"]) / np.mean(areas["pdcv"])
    assert rows["PDCV"][6] == f"{ratio:.2f}" and rows["GPOMDP"][6] == "n/a"
    cells = paired.splitlines()[2].split(" | ")
    differences = [b - a for a, b in zip(areas["pdcv"], areas["g@1e-04"], strict=True)]
    assert cells[:2] == ["| PDCV", "GPOMDP"] and cells[2].startswith(_ci(differences))
    # the per-metric best table: GPOMDP's lowest mean final over its grid (0.3125 at 1e-04, 0.3375 at 1e-05)
    assert "0.312 (GPOMDP, sgd 1e-04)" in best


def test_page_blocks_are_replaced_in_place(tmp_path: Path) -> None:
    variants = {"pdcv": _meta("PDCV", "PDCV", sources=True), "gpomdp-10": _meta("GPOMDP (batch 10)", "GPOMDP", False)}
    report = build_report(_folder(tmp_path / "results", variants, {k: FINAL[k] for k in variants}))
    page = tmp_path / "results.md"
    before = "# Results\n\nprose A\n<!-- results:test-scenario:start -->\nplaceholder\n<!-- results:test-scenario:end -->\n"
    other = "<!-- results:other:start -->\nkeep\n<!-- results:other:end -->\nprose B\n"
    page.write_text(before + other)
    assert update_page(page, [(report, "figures/test-scenario.png")]) == ["test-scenario"]
    text = page.read_text()
    assert text.startswith("# Results\n\nprose A\n<!-- results:test-scenario:start -->\n") and text.endswith(other)
    assert "placeholder" not in text and "![test-scenario](figures/test-scenario.png)" in text and "| PDCV |" in text
    update_page(page, [(report, None)])  # idempotent: the block is replaced again, not duplicated
    assert page.read_text().count("<!-- results:test-scenario:start -->") == 1
    report.name = "absent"
    with pytest.raises(ScenarioError, match="no block <!-- results:absent:start -->"):
        update_page(page, [(report, None)])


def test_a_transient_far_outside_the_curves_is_clipped_from_the_axis() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sb3_mistransfer.experiments.plots import _clip_outliers

    grid = np.arange(100.0)
    steady = -100 + grid / 2
    spike = steady.copy()
    spike[20] = -1e25  # one run's transient in the mean
    for curves, clipped in (([steady], False), ([steady, spike], True)):
        figure, axis = plt.subplots()
        for curve in curves:
            axis.plot(grid, curve)
        before = axis.get_ylim()
        _clip_outliers(axis, curves)
        after = axis.get_ylim()
        plt.close(figure)
        if clipped:
            assert -110 < after[0] < -100 and -55 < after[1] < -45
        else:
            assert after == before
