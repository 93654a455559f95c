"""
The multi-seed runner: plans the runs of a scenario in a results folder, skips the finished ones, builds the
shared source datasets first, then runs the rest on a local process pool or a Ray cluster and writes each CSV
atomically as it arrives.

Identical jobs give identical CSVs on every backend (wall-time columns aside): a run is a pure function of its
job (scenario, variant, seed, budget), every random stream is derived from the seed, and workers run with one
BLAS/OpenMP/torch thread.
"""

import json
import os
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from types import TracebackType
from typing import Any

from sb3_mistransfer import __version__
from sb3_mistransfer.experiments.results import (
    CONFIG_FILE,
    LOG_FILE,
    RunFileError,
    read_run_csv,
    run_name,
    run_path,
    write_text,
)
from sb3_mistransfer.experiments.runs import (
    RESULT_FIELDS,
    SINGLE_THREAD_ENV,
    Outcome,
    RunJob,
    SourceJob,
    execute,
    package_root,
    resolve_scenario,
    result_config,
    run_header,
    run_seeds,
    variant_config,
)
from sb3_mistransfer.experiments.scenarios import Scenario, ScenarioError, Variant
from sb3_mistransfer.experiments.sources import cache_path

BACKENDS = ("process", "ray")
#: header fields that a resumed run must match (the others are informative)
IDENTITY_FIELDS = ("scenario", "variant", "seed", "budget", "smoke", "config")


def unavailable_reason(scenario: Scenario, variant: Variant) -> str | None:
    """
    Whether this version can run ``variant``: its hyper-parameters are validated as MISGPOMDP does, without data.

    :return: None if it can run, else why not (the library's "not available in this version" message)
    :raises ScenarioError: for any other invalid setting (a misconfigured variant must be fixed, not skipped)
    """
    if variant.kind != "learner":
        return None
    from sb3_mistransfer.mis_gpomdp import MISGPOMDP
    from sb3_mistransfer.mis_gpomdp.config import validate_hyperparameters

    policy, kwargs = scenario.learner(variant)
    try:
        model = MISGPOMDP(policy, None, _init_setup_model=False, **kwargs)
        validate_hyperparameters(model)
    except (TypeError, ValueError) as error:
        if "not available" in str(error):
            return str(error)
        raise ScenarioError(
            f"variant {variant.key!r} of scenario {scenario.name!r} is misconfigured: {error} "
            "(edit its entry in sb3_mistransfer/experiments/scenarios.py, or leave it out with --variants)"
        ) from error
    return None


@dataclass
class RunPlan:
    """
    What ``run`` will do in a results folder.

    :param scenario: the resolved scenario
    :param out: results folder
    :param config: the folder's configuration after this invocation (written before any run)
    :param jobs: runs to execute
    :param source_jobs: source datasets to build first (shared by several runs)
    :param finished: runs already complete (skipped)
    :param redo: half-written runs that are run again
    :param unavailable: variants this version cannot run, with the reason
    """

    scenario: Scenario
    out: Path
    config: dict[str, Any]
    jobs: list[RunJob] = field(default_factory=list)
    source_jobs: list[SourceJob] = field(default_factory=list)
    finished: list[str] = field(default_factory=list)
    redo: list[str] = field(default_factory=list)
    unavailable: dict[str, str] = field(default_factory=dict)


def _folder_config(scenario: Scenario, budget: int, smoke: bool, variants: Sequence[Variant]) -> dict[str, Any]:
    return {
        "scenario": scenario.name,
        "title": scenario.title,
        "figure": scenario.figure,
        "description": scenario.description,
        "kind": scenario.kind,
        "env_id": scenario.env_id,
        "budget": budget,
        "smoke": smoke,
        "headline": scenario.headline,
        "higher_is_better": scenario.higher_is_better,
        "checkpoints": list(scenario.checkpoints),
        "curve": scenario.curve,
        "thresholds": list(scenario.thresholds),
        "jumpstart_episodes": scenario.jumpstart_episodes,
        "evaluation_every": scenario.evaluation_every,
        "panels": [
            {"column": p.column, "ylabel": p.ylabel, "x": p.x, "log": p.log, "smooth": p.smooth} for p in scenario.panels
        ],
        "package_version": __version__,
        "variants": {v.key: variant_config(scenario, v) for v in variants},
        "variant_order": [v.key for v in scenario.variants],
        "runs": {},
        "unavailable": {},
    }


def _merge_config(existing: dict[str, Any], new: dict[str, Any], out: Path) -> dict[str, Any]:
    for key in ("scenario", "budget", "smoke"):
        if existing.get(key) != new[key]:
            raise ScenarioError(
                f"{out} holds results with {key} = {existing.get(key)!r}, this run asks for {new[key]!r}: "
                "use another --out folder (results of different settings are never mixed)"
            )
    for key, config in new["variants"].items():
        before = existing["variants"].get(key)
        if before is not None and result_config(before) != result_config(config):
            changed = sorted(k for k in RESULT_FIELDS if before.get(k) != config.get(k))
            raise ScenarioError(
                f"{out} holds runs of variant {key!r} with another configuration (differs in {changed}): "
                "use another --out folder"
            )
    merged = dict(new)
    merged["variants"] = {**existing["variants"], **new["variants"]}
    merged["runs"] = {key: list(seeds) for key, seeds in existing.get("runs", {}).items()}
    merged["unavailable"] = dict(new["unavailable"])
    return merged


def _identity(header: dict[str, Any]) -> dict[str, Any]:
    return {key: header.get(key) for key in IDENTITY_FIELDS}


def plan_runs(
    name: str,
    out: Path,
    seeds: int | None = None,
    budget: int | None = None,
    variants: Sequence[str] | None = None,
    smoke: bool = False,
    cache_dir: Path | None = None,
    definition: Scenario | None = None,
) -> RunPlan:
    """
    Plan a scenario's runs in ``out`` (nothing is run or written).

    :param name: scenario name
    :param out: results folder
    :param seeds: seeds 0 .. seeds-1 (default: the scenario's)
    :param budget: target episodes per run (default: the scenario's)
    :param variants: variant keys to run (default: all)
    :param smoke: smoke-test sources (tiny, meaningless numbers)
    :param cache_dir: source cache folder
    :param definition: the scenario itself when ``name`` is not a registered one (sent to the workers with each job)
    :return: the plan
    """
    scenario = definition if definition is not None else resolve_scenario(name, smoke)
    n_seeds = scenario.seeds if seeds is None else int(seeds)
    budget = scenario.budget if budget is None else int(budget)
    if n_seeds < 1:
        raise ScenarioError(f"--seeds must be at least 1, got {n_seeds}")
    if budget < 1:
        raise ScenarioError(f"--budget must be at least 1 target episode, got {budget}")
    chosen = list(scenario.variants)
    if variants:
        unknown = sorted(set(variants) - {v.key for v in scenario.variants})
        if unknown:
            raise ScenarioError(
                f"scenario {name} has no variant(s) {unknown}; variants: {', '.join(v.key for v in scenario.variants)}"
            )
        chosen = [v for v in scenario.variants if v.key in set(variants)]
    unavailable = {v.key: reason for v in chosen if (reason := unavailable_reason(scenario, v)) is not None}
    runnable = [v for v in chosen if v.key not in unavailable]
    config = _folder_config(scenario, budget, smoke, runnable)
    config["unavailable"] = unavailable
    out = Path(out)
    config_path = out / CONFIG_FILE
    if config_path.exists():
        config = _merge_config(json.loads(config_path.read_text()), config, out)
    plan = RunPlan(scenario=scenario, out=out, config=config, unavailable=unavailable)
    cache = None if cache_dir is None else str(cache_dir)
    needed_sources: set[tuple[str, int]] = set()
    for variant in runnable:
        run_list = [0] if variant.deterministic else list(range(n_seeds))
        config["runs"][variant.key] = sorted(set(config["runs"].get(variant.key, [])) | set(run_list))
        for seed in run_list:
            job = RunJob(scenario.name, variant.key, seed, budget, smoke, cache, definition)
            path = run_path(out, variant.key, seed)
            if path.exists():
                try:
                    record = read_run_csv(path)
                except RunFileError:
                    plan.redo.append(run_name(variant.key, seed))
                else:
                    expected = _identity(run_header(job, scenario, variant))
                    if _identity(record.header) != expected:
                        raise ScenarioError(
                            f"{path} holds a run of another configuration than the one asked for; use another --out folder"
                        )
                    plan.finished.append(run_name(variant.key, seed))
                    continue
            plan.jobs.append(job)
            if variant.sources is not None:
                needed_sources.add((variant.sources, seed))
    for key, seed in sorted(needed_sources):
        recipe = scenario.sources[key]
        if not cache_path(recipe, run_seeds(seed)[0], cache_dir).exists():
            plan.source_jobs.append(SourceJob(scenario.name, key, seed, smoke, cache, definition))
    return plan


# -- backends -------------------------------------------------------------------------------------------------------


@contextmanager
def _single_thread_environment() -> Iterator[None]:
    """Worker processes inherit one-thread BLAS/OpenMP settings (restored in this process afterwards)."""
    previous = {key: os.environ.get(key) for key in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        yield
    finally:
        for key, value in previous.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


class ProcessBackend:
    """
    A local pool of ``workers`` spawned processes (``workers=0``: every job in this process, one after the other).

    :param workers: worker processes
    """

    def __init__(self, workers: int) -> None:
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None
        self._environment = _single_thread_environment()

    def __enter__(self) -> "ProcessBackend":
        if self.workers > 0:
            self._environment.__enter__()
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context("spawn"))
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._environment.__exit__(kind, error, trace)

    def map_unordered(self, jobs: Sequence[RunJob | SourceJob]) -> Iterator[Outcome]:
        if self._pool is None:
            for job in jobs:
                yield execute(job)
            return
        futures = [self._pool.submit(execute, job) for job in jobs]
        for future in as_completed(futures):
            yield future.result()


class RayBackend:
    """
    Ray tasks of one CPU each, at most ``workers`` in flight (0: no limit beyond the cluster's CPUs). Connects to
    the cluster at ``$RAY_ADDRESS`` when it is set, otherwise starts a local Ray instance with ``workers`` CPUs (0:
    all of them). The package must be importable on every node; the source cache is each node's own.

    :param workers: concurrent tasks
    """

    def __init__(self, workers: int) -> None:
        try:
            import ray
        except ImportError as error:
            raise ScenarioError(
                "--backend ray needs the optional ray extra: pip install -c constraints.txt -e '.[ray]'"
            ) from error
        self.ray = ray
        self.workers = int(workers)
        self._owns = False

    def __enter__(self) -> "RayBackend":
        ray = self.ray
        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "warning"}
            address = os.environ.get("RAY_ADDRESS")
            if address:
                ray.init(address=address, **options)
            else:
                ray.init(num_cpus=self.workers or None, **options)
            self._owns = True
        # Workers import this process's copy of the package first (a local instance would otherwise import the
        # installed one, which may be another version) and run with one BLAS/OpenMP thread.
        path = os.pathsep.join(p for p in (package_root(), os.environ.get("PYTHONPATH", "")) if p)
        runtime_env = {"env_vars": {**SINGLE_THREAD_ENV, "PYTHONPATH": path}}
        self._task = ray.remote(num_cpus=1, max_retries=0, runtime_env=runtime_env)(execute)
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        if self._owns:
            self.ray.shutdown()

    def map_unordered(self, jobs: Sequence[RunJob | SourceJob]) -> Iterator[Outcome]:
        ray = self.ray
        queue = list(jobs)[::-1]
        limit = self.workers if self.workers > 0 else len(queue)
        pending: list[Any] = []
        while queue or pending:
            while queue and len(pending) < max(limit, 1):
                pending.append(self._task.remote(queue.pop()))
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])


def make_backend(backend: str, workers: int) -> ProcessBackend | RayBackend:
    """:return: the backend called ``backend`` with ``workers`` workers."""
    if backend == "process":
        return ProcessBackend(workers)
    if backend == "ray":
        return RayBackend(workers)
    raise ScenarioError(f"unknown backend {backend!r}; expected one of {BACKENDS}")


# -- progress and the run loop ----------------------------------------------------------------------------------------


class Progress:
    """A tqdm bar over runs when tqdm is installed and wanted, else one line per finished run."""

    def __init__(self, total: int, description: str, enabled: bool = True) -> None:
        self.total, self.done, self.enabled = total, 0, enabled
        self._bar: Any = None
        if enabled and total:
            try:
                from tqdm import tqdm
            except ImportError:
                pass
            else:
                self._bar = tqdm(total=total, desc=description, unit="run", file=sys.stderr, dynamic_ncols=True)

    def update(self, label: str) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.set_postfix_str(label, refresh=False)
            self._bar.update(1)
        elif self.enabled:
            print(f"[{self.done}/{self.total}] {label}", file=sys.stderr, flush=True)

    def write(self, message: str) -> None:
        if self._bar is not None:
            self._bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


@dataclass
class RunSummary:
    """What a ``run`` did."""

    out: Path
    completed: list[str] = field(default_factory=list)
    diverged: list[str] = field(default_factory=list)
    stopped: dict[str, str] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    redone: list[str] = field(default_factory=list)
    unavailable: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    worker_packages: set[str] = field(default_factory=set)

    @property
    def ok(self) -> bool:
        return not self.failed


def _job_label(job: RunJob | SourceJob) -> str:
    if isinstance(job, SourceJob):
        return f"sources {job.sources}/seed-{job.seed:03d}"
    return run_name(job.variant, job.seed)


def execute_plan(plan: RunPlan, workers: int | None = None, backend: str = "process", progress: bool = True) -> RunSummary:
    """
    Run a plan: write the folder's configuration, build the missing source datasets, run the pending jobs and
    write every CSV as it arrives (atomically).

    :param plan: from :func:`plan_runs`
    :param workers: worker processes / concurrent Ray tasks (default: the CPU count; 0: in this process)
    :param backend: ``"process"`` or ``"ray"``
    :param progress: show a progress bar
    :return: the summary
    """
    start = time.perf_counter()
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 0:
        raise ScenarioError(f"--workers must be >= 0, got {workers}")
    summary = RunSummary(out=plan.out, skipped=list(plan.finished), redone=list(plan.redo), unavailable=dict(plan.unavailable))
    plan.out.mkdir(parents=True, exist_ok=True)
    write_text(plan.out / CONFIG_FILE, json.dumps(plan.config, indent=2, sort_keys=True) + "\n")
    total = len(plan.source_jobs) + len(plan.jobs)
    if not total:
        summary.seconds = time.perf_counter() - start
        return summary
    if workers > 0:
        workers = min(workers, max(len(plan.jobs), len(plan.source_jobs)))
    bar = Progress(total, plan.scenario.name, progress)
    try:
        with make_backend(backend, workers) as pool:
            for stage in (plan.source_jobs, plan.jobs):
                for outcome in pool.map_unordered(stage):
                    _record(outcome, plan, summary, bar)
    finally:
        bar.close()
    summary.seconds = time.perf_counter() - start
    _log_invocation(plan.out, summary, backend, workers)
    return summary


def _log_invocation(out: Path, summary: RunSummary, backend: str, workers: int) -> None:
    """Append this invocation's elapsed time to ``log.jsonl`` (timing only: never read to decide anything)."""
    entry = {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(time.time() - summary.seconds)),
        "elapsed": summary.seconds,
        "cpu_seconds": summary.cpu_seconds,
        "backend": backend,
        "workers": workers,
        "cpu_count": os.cpu_count(),
        "runs": len(summary.completed) + len(summary.diverged) + len(summary.stopped),
        "failed": len(summary.failed),
    }
    path = out / LOG_FILE
    previous = path.read_text() if path.exists() else ""
    write_text(path, previous + json.dumps(entry, sort_keys=True) + "\n")


def _record(outcome: Outcome, plan: RunPlan, summary: RunSummary, bar: Progress) -> None:
    label = _job_label(outcome.job)
    summary.cpu_seconds += outcome.cpu_seconds
    if outcome.package:
        summary.worker_packages.add(outcome.package)
    if outcome.error is not None:
        summary.failed[label] = outcome.error
        bar.write(f"{label} failed:\n{outcome.error}")
    elif isinstance(outcome.job, RunJob):
        assert outcome.csv is not None
        write_text(run_path(plan.out, outcome.job.variant, outcome.job.seed), outcome.csv)
        if outcome.status == "error":
            summary.stopped[label] = outcome.message
            bar.write(f"{label} stopped by an error (recorded in its CSV): {outcome.message}")
        else:
            (summary.diverged if outcome.status == "diverged" else summary.completed).append(label)
    bar.update(f"{label} {outcome.status} {outcome.seconds:.1f} s")


def run_scenario(
    name: str,
    out: Path,
    seeds: int | None = None,
    workers: int | None = None,
    budget: int | None = None,
    backend: str = "process",
    variants: Sequence[str] | None = None,
    smoke: bool = False,
    cache_dir: Path | None = None,
    progress: bool = True,
    definition: Scenario | None = None,
) -> RunSummary:
    """
    Plan and run a scenario (see :func:`plan_runs` and :func:`execute_plan`).

    :return: the summary
    """
    plan = plan_runs(name, out, seeds, budget, variants, smoke, cache_dir, definition)
    return execute_plan(plan, workers, backend, progress)


def describe_summary(summary: RunSummary, scenario: str) -> Iterable[str]:
    """:return: the lines printed after a run."""
    done = len(summary.completed) + len(summary.diverged) + len(summary.stopped)
    yield (
        f"{scenario}: {done} runs done ({len(summary.diverged)} diverged, {len(summary.stopped)} stopped by an error), "
        f"{len(summary.skipped)} already finished, {len(summary.failed)} failed in {summary.seconds:.1f} s -> {summary.out}"
    )
    for label, message in summary.stopped.items():
        yield f"  stopped by an error (recorded; its curve ends there): {label}: {message}"
    if summary.redone:
        yield f"  half-written runs found and run again: {', '.join(summary.redone)}"
    for key, reason in summary.unavailable.items():
        yield f"  unavailable in this version, not run: {key} ({reason})"
    for label in summary.failed:
        yield f"  failed: {label} (not written; the next run retries it)"
    others = sorted(summary.worker_packages - {package_root()})
    if others:
        yield f"  warning: workers imported sb3_mistransfer from {others}, this process from {package_root()}"
    if summary.ok:
        yield f"figures: python -m sb3_mistransfer.experiments plot {summary.out}"


__all__ = [
    "BACKENDS",
    "ProcessBackend",
    "RayBackend",
    "RunPlan",
    "RunSummary",
    "ScenarioError",
    "describe_summary",
    "execute_plan",
    "make_backend",
    "plan_runs",
    "run_scenario",
    "unavailable_reason",
]
