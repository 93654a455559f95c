"""Helpers of the experiment-runner tests: run the CLI in this process and read result files back."""

import json
from pathlib import Path

import pytest

from sb3_mistransfer.experiments.cli import main
from sb3_mistransfer.experiments.results import FOOTER_PREFIX, TIMING_COLUMNS, TIMING_FIELDS


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """:return: exit status, stdout and stderr of ``python -m sb3_mistransfer.experiments *argv`` run in-process."""
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def without_timing(path: Path) -> list[str]:
    """:return: the lines of a run CSV without its timing column and the end line's wall time."""
    return timing_free(path.read_text())


def timing_free(text: str) -> list[str]:
    """:return: the lines of a run CSV's content without its timing column and the end line's wall time."""
    lines = text.splitlines()
    columns = lines[1].split(",")
    drop = {columns.index(name) for name in TIMING_COLUMNS if name in columns}
    body = [",".join(cell for k, cell in enumerate(line.split(",")) if k not in drop) for line in lines[1:-1]]
    footer = json.loads(lines[-1][len(FOOTER_PREFIX) :])
    assert all(name in footer for name in TIMING_FIELDS)
    return [lines[0], *body, json.dumps({k: v for k, v in footer.items() if k not in TIMING_FIELDS}, sort_keys=True)]


def csv_files(folder: Path) -> list[Path]:
    """:return: every run CSV of a results folder, relative to it, sorted."""
    return sorted(p.relative_to(folder) for p in (folder / "runs").rglob("*.csv"))
