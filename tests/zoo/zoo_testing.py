"""
Helpers of the zoo tests: run ``python -m sb3_mistransfer.train|enjoy`` in child processes.

``rl_zoo3`` patches gymnasium's ``TimeLimit`` for the whole process when it is imported, so no test module imports
it (or ``sb3_mistransfer.zoo.manager``) in the pytest process: every zoo command runs in a child process. The
headline commands run exactly as a user types them (``python -m ...``); to keep the suite fast on two cores, the
remaining ones run one after the other in a single child process that calls the same ``main(argv)`` functions
(``sb3_mistransfer.train.main`` is what ``python -m sb3_mistransfer.train`` runs), saving one interpreter start and
``rl_zoo3`` import (~3.5 s) per command.
"""

import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from sb3_mistransfer.zoo.sources import CACHE_ENV_VAR

REPO = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO / "zoo_configs"
#: two cores on the CI machine: two child processes at a time, one torch thread each
WORKERS = 2
TIMEOUT = 300

_DRIVER = r"""
import contextlib, io, json, sys, time, traceback
from sb3_mistransfer import enjoy, train

jobs = json.loads(sys.argv[1])
results = {}
for name, (module, argv) in jobs.items():
    out, err, code, start = io.StringIO(), io.StringIO(), 0, time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            {"sb3_mistransfer.train": train, "sb3_mistransfer.enjoy": enjoy}[module].main(argv)
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 1
        except BaseException:
            traceback.print_exc()
            code = 1
    results[name] = {"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue(),
                     "seconds": time.perf_counter() - start}
with open(sys.argv[2], "w") as stream:
    json.dump(results, stream)
"""

Job = tuple[str, Sequence[str]]  # (module, argv)


@dataclass
class ZooRun:
    """A finished command."""

    args: list[str]
    returncode: int
    stdout: str
    stderr: str
    seconds: float

    def check(self) -> "ZooRun":
        assert self.returncode == 0, (
            f"{' '.join(self.args)} failed ({self.returncode}):\n{self.stdout[-3000:]}\n{self.stderr[-5000:]}"
        )
        return self


def child_environment(cache_dir: Path) -> dict[str, str]:
    # this checkout first: the children must run the code under test, not another install of the package
    pythonpath = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {
        **os.environ,
        CACHE_ENV_VAR: str(cache_dir),
        "PYTHONUNBUFFERED": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": pythonpath,
    }


def run_module(module: str, args: Sequence[str], cwd: Path, cache_dir: Path) -> ZooRun:
    """Run ``python -m module *args`` in ``cwd``."""
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd,
        env=child_environment(cache_dir),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
    )
    return ZooRun(list(args), done.returncode, done.stdout, done.stderr, time.perf_counter() - start)


def run_in_one_process(jobs: dict[str, Job], cwd: Path, cache_dir: Path) -> dict[str, ZooRun]:
    """Run the jobs one after the other in one child process (see the module docstring)."""
    report = cwd / f".zoo-driver-{os.getpid()}-{time.monotonic_ns()}.json"
    payload = json.dumps({name: [module, list(argv)] for name, (module, argv) in jobs.items()})
    done = subprocess.run(
        [sys.executable, "-c", _DRIVER, payload, str(report)],
        cwd=cwd,
        env=child_environment(cache_dir),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
    )
    if not report.exists():
        raise AssertionError(
            f"the zoo driver process failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
        )
    results = json.loads(report.read_text())
    report.unlink()
    return {
        name: ZooRun(list(jobs[name][1]), r["returncode"], r["stdout"], r["stderr"], r["seconds"])
        for name, r in results.items()
    }


def run_all(cli: dict[str, Job], batched: dict[str, Job], cwd: Path, cache_dir: Path) -> dict[str, ZooRun]:
    """Run ``cli`` jobs as separate ``python -m`` processes and ``batched`` in one process, :data:`WORKERS` at a time."""
    with ThreadPoolExecutor(max_workers=WORKERS) as pool:
        batch = pool.submit(run_in_one_process, batched, cwd, cache_dir) if batched else None
        futures = {name: pool.submit(run_module, module, args, cwd, cache_dir) for name, (module, args) in cli.items()}
        results = {name: future.result() for name, future in futures.items()}
        if batch is not None:
            results.update(batch.result())
    return results


def run_folder(log_folder: Path, algo: str, env_id: str, run_id: int = 1) -> Path:
    """:return: rl_zoo3's run folder ``<log_folder>/<algo>/<env>_<id>``."""
    return log_folder / algo / f"{env_id.replace('/', '-')}_{run_id}"
