"""
Every command and code block of README.md and docs/ runs as written.

Each fenced ``bash``/``sh``/``shell`` and ``python`` block of ``README.md`` and of every ``docs/**/*.md`` page is
run. Other fences (``yaml``, output listings, no language) are text and are not run. A page's blocks run in
order, in one fresh folder per page (a later block may use what an earlier one wrote, as a reader following the
page would), where

- ``python``, ``python3`` and ``.venv/bin/python`` are the interpreter running the tests (``.venv/bin/pip``,
  ``ruff``, ``mypy`` and ``pytest`` are that environment's), and this checkout comes first on ``PYTHONPATH``;
- the checkout's ``zoo_configs/``, ``benchmarks/``, ``docs/`` and ``constraints.txt`` are linked in, so relative
  paths of the README work;
- shell blocks run with ``bash -e -o pipefail``; Python blocks as scripts.

An HTML comment on the line right above a block's opening fence (blank lines between are allowed) opts it out:

- ``<!-- docs-test: skip: REASON -->``: never run. Only for installs (they would change the environment the tests
  run in) and multi-minute runs; the reason is required.
- ``<!-- docs-test: slow -->``: run only with ``pytest -m slow`` (blocks that take more than about 15 s, and the
  blocks that use their output). The slow run runs every block of the page that is not skipped, in order.

A failure names the page, the block's number and line and shows the block and the end of its output.

A Python block that calls ``learn()`` either shows learning, and then :data:`LEARNING_CHECKS` reads what it prints
and asserts that it learned (a block that runs but does not learn fails), or shows a mechanism, and then
:data:`SHOWS_A_MECHANISM` says which; a new such block in neither fails :func:`test_every_learning_block_is_checked`.
"""

import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = sorted([REPO / "README.md", *(REPO / "docs").rglob("*.md")])
SHELL_LANGUAGES = {"bash", "sh", "shell"}
PYTHON_LANGUAGES = {"python", "py", "python3"}
LINKED = ("zoo_configs", "benchmarks", "docs", "constraints.txt")
TOOLS = ("pip", "ruff", "mypy", "pytest")
#: per block; the slow blocks include full-budget rl-zoo runs
TIMEOUT = 900
_FENCE = re.compile(r"^(?P<indent>\s*)(?P<fence>`{3,}|~{3,})\s*(?P<lang>[\w+-]*)")
_MARKER = re.compile(r"^\s*<!--\s*docs-test:\s*(?P<body>.*?)\s*-->\s*$")


@dataclass
class Block:
    """A fenced block of a page."""

    page: Path
    index: int  # 1-based, counting every fenced block of the page
    line: int  # line of the opening fence (1-based)
    language: str
    text: str
    marker: str | None  # "skip: ..." or "slow" or None

    @property
    def runnable(self) -> bool:
        return self.language in SHELL_LANGUAGES | PYTHON_LANGUAGES

    @property
    def skipped(self) -> bool:
        return self.marker is not None and self.marker.startswith("skip")

    @property
    def slow(self) -> bool:
        return self.marker == "slow"

    def describe(self) -> str:
        return f"{self.page.relative_to(REPO)}, block {self.index} ({self.language}, line {self.line})"


def blocks_of(page: Path) -> list[Block]:
    """The fenced blocks of a Markdown page, with the docs-test marker right above each."""
    lines = page.read_text().splitlines()
    blocks: list[Block] = []
    k = 0
    while k < len(lines):
        opening = _FENCE.match(lines[k])
        if opening is None:
            k += 1
            continue
        indent, fence = opening.group("indent"), opening.group("fence")
        body: list[str] = []
        end = k + 1
        while end < len(lines) and not lines[end].strip().startswith(fence):
            body.append(lines[end][len(indent) :] if lines[end].startswith(indent) else lines[end].lstrip())
            end += 1
        if end == len(lines):
            raise AssertionError(f"{page.relative_to(REPO)}: the block opened at line {k + 1} is never closed")
        above = k - 1
        while above >= 0 and not lines[above].strip():
            above -= 1
        marker = _MARKER.match(lines[above]) if above >= 0 else None
        blocks.append(
            Block(
                page, len(blocks) + 1, k + 1, opening.group("lang").lower(), "\n".join(body) + "\n", marker and marker["body"]
            )
        )
        k = end + 1
    return blocks


def _workspace(folder: Path) -> dict[str, str]:
    """Link the checkout's files into ``folder`` and return the environment the blocks run in."""
    for name in LINKED:
        if (REPO / name).exists():
            (folder / name).symlink_to(REPO / name)
    tools = folder / ".venv" / "bin"
    tools.mkdir(parents=True)
    environment_bin = Path(sys.executable).parent
    scripts = {"python": f'exec "{sys.executable}" "$@"', "python3": f'exec "{sys.executable}" "$@"'}
    scripts.update({tool: f'exec "{environment_bin / tool}" "$@"' for tool in TOOLS})
    for name, body in scripts.items():
        script = tools / name
        script.write_text(f"#!/bin/sh\n{body}\n")
        script.chmod(0o755)
    pythonpath = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {
        **os.environ,
        "PATH": f"{tools}{os.pathsep}{os.environ.get('PATH', '')}",
        "PYTHONPATH": pythonpath,
        "SB3_MISTRANSFER_CACHE": str(folder / "cache"),  # zoo source datasets stay in the folder
        "MPLBACKEND": "Agg",
        "PYTHONUNBUFFERED": "1",
    }


def _tail(text: str, lines: int = 40) -> str:
    return "\n".join(text.splitlines()[-lines:])


def run_block(block: Block, folder: Path, environment: dict[str, str]) -> str:
    if block.language in PYTHON_LANGUAGES:
        script = folder / f"block_{block.index}.py"
        script.write_text(block.text)
        command = [sys.executable, script.name]
    else:
        command = ["bash", "-e", "-o", "pipefail", "-c", block.text]
    try:
        done = subprocess.run(
            command, cwd=folder, env=environment, capture_output=True, text=True, timeout=TIMEOUT, check=False
        )
    except subprocess.TimeoutExpired as error:
        raise AssertionError(f"{block.describe()} did not finish within {TIMEOUT} s:\n{block.text}") from error
    if done.returncode != 0:
        raise AssertionError(
            f"{block.describe()} failed with exit code {done.returncode}:\n{block.text}\n"
            f"--- stdout (end) ---\n{_tail(done.stdout)}\n--- stderr (end) ---\n{_tail(done.stderr)}"
        )
    return done.stdout


# -- examples that show learning must learn -----------------------------------------------------------------------


def _number_after(label: str, output: str) -> float:
    match = re.search(re.escape(label) + r"\s*(-?\d+(?:\.\d+)?)", output)
    assert match is not None, f"the example's output has no {label!r} followed by a number:\n{_tail(output)}"
    return float(match.group(1))


def check_lqg_distance(output: str) -> None:
    """The LQG examples start 0.515 from K* (theta = -0.1): they must end at least halfway there."""
    distance = _number_after("|theta - K*| =", output)
    assert distance < 0.5 * 0.515, f"the example did not learn: |theta - K*| = {distance} (0.515 at the start)"


def check_return_gain(output: str) -> None:
    """Fresh-episode returns before and after learning: the learned policy must be clearly better (+50%)."""
    before, after = _number_after("fresh episodes:", output), _number_after("before learning,", output)
    assert after > 1.5 * before, f"the example did not learn: mean return {before} before, {after} after"


#: (page, text of the block) -> a check of what the block prints
LEARNING_CHECKS: dict[tuple[str, str], Callable[[str], None]] = {
    ("README.md", "model.learn(total_timesteps=10_000, progress_bar=True)"): check_lqg_distance,
    ("docs/mis_gpomdp.md", "model.learn(total_timesteps=20_000, progress_bar=True)"): check_lqg_distance,
    ("docs/mis_gpomdp.md", '    policy_kwargs={"net_arch": [16, 16]},'): check_return_gain,
    ("docs/envs.md", "model.learn(20_000)"): check_return_gain,
}

#: (page, text of the block) -> what the block shows instead of learning
SHOWS_A_MECHANISM: dict[tuple[str, str], str] = {
    ("docs/mis_gpomdp.md", "    model.learn(total_timesteps=2_000)"): "a SubprocVecEnv as the target env",
    ("docs/mis_gpomdp.md", "loaded.learn(total_timesteps=300, reset_num_timesteps=False)  # the resumed run"): (
        "bit-identical resume (asserted in the block)"
    ),
    (
        "docs/mis_gpomdp.md",
        "print(len(buffer), buffer.n_components, buffer.n_evicted_trajectories)  # at most 100 and 20; evicted so far",
    ): ("the eviction of stored components"),
    ("docs/mis_gpomdp.md", "callback=CheckpointCallback(200"): "checkpoints that keep the trajectories",
    ("docs/model_estimators.md", "model.learn(total_timesteps=400)"): "the discrete model estimator's posterior",
    ("docs/model_estimators.md", "model.learn(total_timesteps=20_000)  # 100 target episodes of 200 steps"): (
        "estimated target and source models on a gymnasium env (a linear policy does not learn the pendulum)"
    ),
    ("docs/model_estimators.md", "    model.learn(3 * 999, reset_num_timesteps=False)"): (
        "estimated models of identical dynamics share one model (asserted in the block)"
    ),
}


def _key_of(block: Block, table: dict[tuple[str, str], Any]) -> tuple[str, str] | None:
    keys = [key for key in table if key[0] == _page_id(block.page) and key[1] in block.text]
    assert len(keys) <= 1, f"{block.describe()} matches several entries: {keys}"
    return keys[0] if keys else None


def run_page(page: Path, folder: Path, include_slow: bool) -> list[Block]:
    environment = _workspace(folder)
    ran = []
    for block in blocks_of(page):
        if not block.runnable or block.skipped or (block.slow and not include_slow):
            continue
        output = run_block(block, folder, environment)
        key = _key_of(block, LEARNING_CHECKS)
        if key is not None:
            LEARNING_CHECKS[key](output)
        ran.append(block)
    return ran


def _page_id(page: Path) -> str:
    return str(page.relative_to(REPO))


def test_markers_are_known_and_skips_give_a_reason() -> None:
    problems = []
    for page in PAGES:
        lines = page.read_text().splitlines()
        for k, line in enumerate(lines):
            if "docs-test" not in line:
                continue
            marker = _MARKER.match(line)
            if marker is None:
                continue  # prose that mentions the convention
            body = marker["body"]
            if body != "slow" and not re.fullmatch(r"skip:\s*\S.*", body):
                problems.append(f"{_page_id(page)}:{k + 1}: unknown marker {body!r} (use 'skip: REASON' or 'slow')")
            following = next((text for text in lines[k + 1 :] if text.strip()), "")
            if _FENCE.match(following) is None:
                problems.append(f"{_page_id(page)}:{k + 1}: docs-test marker not right above a fenced block")
    assert not problems, "\n".join(problems)


def test_the_skipped_set_stays_small() -> None:
    """Every skipped block is an install or a multi-minute run; this list makes any new one a deliberate change."""
    skipped = [b for page in PAGES for b in blocks_of(page) if b.runnable and b.skipped]
    described = sorted(f"{_page_id(b.page)}: {b.text.splitlines()[0]}" for b in skipped)
    assert described == sorted(
        [
            'README.md: python3 -m venv .venv && .venv/bin/pip install -c constraints.txt -e ".[extra]" && '
            ".venv/bin/python -m sb3_mistransfer.experiments.lqg_transfer",
            'README.md: python3 -m venv .venv && .venv/bin/pip install -c constraints.txt -e ".[test]" && '
            ".venv/bin/python -m pytest",
            'README.md: .venv/bin/pip install -c constraints.txt -e ".[zoo]"',
            'README.md: .venv/bin/pip install -c constraints.txt -e ".[ray]"',
            "README.md: .venv/bin/python -m sb3_mistransfer.experiments.sample_efficiency --seeds 8 --jobs 2",
            "README.md: .venv/bin/python -m sb3_mistransfer.experiments run lqr-transfer         # Fig. 1 left: every "
            "estimator, 40 seeds, ~6 min",
            "docs/results.md: .venv/bin/python -m sb3_mistransfer.experiments list",
            'docs/zoo.md: .venv/bin/pip install -c constraints.txt -e ".[zoo]"',
            "docs/model_estimators.md: .venv/bin/python -m sb3_mistransfer.examples.deterministic_dynamics --env cartpole",
            "docs/model_estimators.md: python -m sb3_mistransfer.examples.transfer_curves --env mountain-car --seeds 4 "
            "--episodes 60",
        ]
    ), "skipped blocks changed:\n" + "\n".join(described)


@pytest.mark.parametrize("page", PAGES, ids=_page_id)
def test_quick_blocks_run_as_written(page: Path, tmp_path: Path) -> None:
    run_page(page, tmp_path, include_slow=False)


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=_page_id)
def test_every_block_runs_as_written(page: Path, tmp_path: Path) -> None:
    run_page(page, tmp_path, include_slow=True)


def _learning_blocks() -> list[Block]:
    return [
        b
        for page in PAGES
        for b in blocks_of(page)
        if b.language in PYTHON_LANGUAGES and not b.skipped and ".learn(" in b.text
    ]


def test_every_learning_block_is_checked() -> None:
    """A block calling ``learn()`` is either checked to learn or says which mechanism it shows: never neither."""
    unclassified, both = [], []
    for block in _learning_blocks():
        learning, mechanism = _key_of(block, LEARNING_CHECKS), _key_of(block, SHOWS_A_MECHANISM)
        if learning is None and mechanism is None:
            unclassified.append(block.describe())
        if learning is not None and mechanism is not None:
            both.append(block.describe())
    assert not unclassified, "blocks that call learn() with no learning check: " + ", ".join(unclassified)
    assert not both, "blocks both checked and called a mechanism: " + ", ".join(both)
    used = {
        key for block in _learning_blocks() for key in (_key_of(block, LEARNING_CHECKS), _key_of(block, SHOWS_A_MECHANISM))
    }
    stale = (set(LEARNING_CHECKS) | set(SHOWS_A_MECHANISM)) - used
    assert not stale, f"entries that match no block (edit them with the block): {sorted(stale)}"


@pytest.mark.parametrize(
    ("check", "statue"),
    [
        (check_lqg_distance, "gain -0.101, optimum K* -0.615: |theta - K*| = 0.514 (0.515 at the start)"),
        (check_return_gain, "mean return on 20 fresh episodes: 39.5 before learning, 41.0 after (200 at most)"),
    ],
)
def test_the_learning_checks_reject_a_learner_that_did_not_move(check: Callable[[str], None], statue: str) -> None:
    with pytest.raises(AssertionError, match="did not learn"):
        check(statue)
