"""
Command line of the paper's experiments::

    python -m sb3_mistransfer.experiments list
    python -m sb3_mistransfer.experiments run SCENARIO [--seeds N] [--workers W] [--out DIR] [--budget EPISODES]
                                              [--backend process|ray] [--variants KEY ...] [--smoke]
    python -m sb3_mistransfer.experiments plot DIR [--out FILE] [--partial]
    python -m sb3_mistransfer.experiments report DIR [DIR ...] [--page docs/results.md] [--partial]
    python -m sb3_mistransfer.experiments compare ENV_ID --target JSON --sources JSON --behaviour JSON [...]

``run`` writes one CSV per (variant, seed) into DIR (default ``results/SCENARIO``) plus ``config.json``; finished
runs are skipped, so an interrupted run is resumed by running the same command again.
"""

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_mistransfer.experiments.results import IncompleteResultsError
from sb3_mistransfer.experiments.runner import BACKENDS, describe_summary, run_scenario, unavailable_reason
from sb3_mistransfer.experiments.scenarios import SCENARIOS, Scenario, ScenarioError


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def scenario_rows(workers: int) -> list[list[str]]:
    """:return: one row per scenario: name, figure, variants, seeds, budget, runs, time per seed, estimated total."""
    rows = []
    for scenario in SCENARIOS.values():
        unavailable = [v.key for v in scenario.variants if unavailable_reason(scenario, v) is not None]
        runnable = [v for v in scenario.variants if v.key not in unavailable]
        runs = sum(1 if v.deterministic else scenario.seeds for v in runnable)
        variants = f"{len(runnable)}" + (f" (+{len(unavailable)} unavailable)" if unavailable else "")
        if scenario.seconds_per_seed is None:
            per_seed = total = "not measured"
        else:
            per_seed = _duration(scenario.seconds_per_seed)
            total = _duration(scenario.seconds_per_seed * scenario.seeds / max(1, min(workers, runs)))
        rows.append(
            [scenario.name, scenario.figure, variants, str(scenario.seeds), str(scenario.budget), str(runs), per_seed, total]
        )
    return rows


def _print_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
    widths = [max(len(str(x)) for x in column) for column in zip(header, *rows, strict=True)]
    for line in (header, *rows):
        print("  ".join(str(cell).ljust(width) for cell, width in zip(line, widths, strict=True)).rstrip())


def _list(args: argparse.Namespace) -> int:
    workers = os.cpu_count() or 1
    header = ["scenario", "paper", "variants", "seeds", "budget", "runs", "CPU per seed", f"total ({workers} workers)"]
    _print_table(header, scenario_rows(workers))
    print(
        "\nDefaults of `run SCENARIO`. CPU per seed: measured for one seed with one worker, its sources and every "
        "variant included (the model-estimation ones too); the total divides seeds x CPU per seed by the workers, "
        "i.e. assumes idle cores. Variants:"
    )
    for scenario in SCENARIOS.values():
        print(f"  {scenario.name}: " + ", ".join(_variant_names(scenario)))
    return 0


def _variant_names(scenario: Scenario) -> list[str]:
    if scenario.kind == "step-sizes":
        learners = [v for v in scenario.variants if v.kind == "learner"]
        groups = sorted({v.group for v in learners})
        grids = {
            name: sorted({float(v.params["learning_rate"]) for v in learners if v.params.get("optimizer") == name})
            for name in ("sgd", "adam")
        }
        sizes = " + ".join(f"{len(rates)} {name}" for name, rates in grids.items() if rates) + " step sizes"
        sizes = f"({sizes})" if "+" in sizes else sizes
        references = ", plus exact-gradient references" if len(learners) < len(scenario.variants) else ""
        return [f"{len(groups)} estimators x {sizes}{references} ({len(scenario.variants)} variants)"]
    return [v.key for v in scenario.variants]


def _run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path("results") / (args.scenario + ("-smoke" if args.smoke else ""))
    summary = run_scenario(
        args.scenario,
        out,
        seeds=args.seeds,
        workers=args.workers,
        budget=args.budget,
        backend=args.backend,
        variants=args.variants,
        smoke=args.smoke,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None,
        progress=not args.no_progress,
    )
    for line in describe_summary(summary, args.scenario):
        print(line)
    return 0 if summary.ok else 1


def _plot(args: argparse.Namespace) -> int:
    from sb3_mistransfer.experiments.plots import plot_folder

    path = plot_folder(Path(args.folder), Path(args.out) if args.out else None, allow_incomplete=args.partial)
    print(f"wrote {path}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from sb3_mistransfer.experiments.report import report_folders

    page = Path(args.page) if args.page else None
    text = report_folders([Path(f) for f in args.folders], page, Path(args.figures) if args.figures else None, args.partial)
    if page is None:
        print(text)
    else:
        print(f"updated {page}")
    return 0


def _json(text: str) -> object:
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise argparse.ArgumentTypeError(f"not valid JSON ({error}): {text!r}") from error


def _compare(args: argparse.Namespace) -> int:
    from sb3_mistransfer.experiments.compare import compare

    settings = {
        "target": args.target,
        "source_tasks": args.sources,
        "behaviour_params": args.behaviour,
        "dataset": args.dataset,
        "estimator": args.estimator,
        "model_estimator": args.model_estimator,
        "model_estimator_kwargs": args.model_estimator_kwargs,
        "source_models": args.source_models,
        "step_sizes": args.step_sizes,
        "optimizer": args.optimizer,
        "budget": args.budget,
        "seeds": args.seeds,
        "n_min": args.n_min,
        "ess_min": args.ess_min,
        "gpomdp_batch": args.gpomdp_batch,
        "episodes_per_pair": args.episodes_per_pair,
        "evaluation_every": args.evaluate_every,
        "evaluation_episodes": args.evaluation_episodes,
        "thresholds": args.threshold or (),
        "policy_kwargs": args.policy_kwargs,
    }
    workers = (os.cpu_count() or 1) if args.workers is None else args.workers
    result = compare(args.env_id, args.out, workers, args.backend, not args.no_progress, args.cache_dir, **settings)
    print(result.text, end="")
    print(f"results: {result.out} (python -m sb3_mistransfer.experiments report {result.out})")
    return 0


def _add_compare(commands: Any) -> None:
    from sb3_mistransfer.experiments.compare import DEFAULTS

    compare = commands.add_parser(
        "compare",
        help="does transfer help on your env? transfer, sample reuse and GPOMDP over seeds and a step grid",
        description=(
            "Runs a transfer learner, the same learner without sources (sample reuse) and GPOMDP on ENV_ID's target "
            "task over a few seeds and a small step grid, chooses each learner's step once by the area under its "
            "curve of fresh-episode returns, and prints the transfer metrics with paired 95%% confidence intervals."
        ),
    )
    compare.add_argument("env_id", help="gymnasium id of the target and source tasks (e.g. Pendulum-v1)")
    compare.add_argument("--target", type=_json, default={}, help="target task kwargs, JSON (e.g. '{\"g\": 10}')")
    compare.add_argument("--sources", type=_json, default=None, help="source tasks' kwargs, a JSON list")
    compare.add_argument("--behaviour", type=_json, default=None, help="behaviour policies' flat parameters, JSON")
    compare.add_argument("--dataset", default=None, help="a saved source dataset (.npz) instead of --sources/--behaviour")
    compare.add_argument("--estimator", default=DEFAULTS["estimator"], help="transfer estimator (default: %(default)s)")
    compare.add_argument("--model-estimator", default=None, help="target-model estimator, e.g. gp (no exact densities)")
    compare.add_argument("--model-estimator-kwargs", type=_json, default=None, help="its settings, JSON")
    compare.add_argument("--source-models", choices=("known", "estimated"), default=None, help="source transition models")
    compare.add_argument(
        "--step-sizes", type=float, nargs="+", default=list(DEFAULTS["step_sizes"]), help="step grid (%(default)s)"
    )
    compare.add_argument("--optimizer", choices=("adam", "sgd"), default=DEFAULTS["optimizer"])
    compare.add_argument("--seeds", type=int, default=DEFAULTS["seeds"], help="seeds (default: %(default)s)")
    compare.add_argument("--budget", type=int, default=DEFAULTS["budget"], help="target episodes (%(default)s)")
    compare.add_argument("--n-min", type=int, default=DEFAULTS["n_min"], help="MIS learners' minimum batch")
    compare.add_argument("--ess-min", type=float, default=DEFAULTS["ess_min"], help="MIS learners' target ESS")
    compare.add_argument("--gpomdp-batch", type=int, default=DEFAULTS["gpomdp_batch"], help="GPOMDP's batch")
    compare.add_argument("--episodes-per-pair", type=int, default=DEFAULTS["episodes_per_pair"])
    compare.add_argument("--evaluate-every", type=int, default=DEFAULTS["evaluation_every"], help="target episodes")
    compare.add_argument("--evaluation-episodes", type=int, default=DEFAULTS["evaluation_episodes"])
    compare.add_argument(
        "--threshold", type=float, nargs="+", default=None, help="return thresholds (default: half-way to the best final)"
    )
    compare.add_argument("--policy-kwargs", type=_json, default=None, help="LinearPolicy kwargs, JSON")
    compare.add_argument("--workers", type=int, default=None, help="parallel runs (default: the CPU count)")
    compare.add_argument("--backend", choices=BACKENDS, default="process")
    compare.add_argument("--out", default=None, help="results folder (default: results/compare-ENV_ID)")
    compare.add_argument("--cache-dir", default=None, help="source dataset cache")
    compare.add_argument("--no-progress", action="store_true", help="no progress output")
    compare.set_defaults(func=_compare)


def build_parser() -> argparse.ArgumentParser:
    """:return: the argument parser of ``python -m sb3_mistransfer.experiments``."""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_mistransfer.experiments",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("list", help="the scenarios with their default sizes and measured times").set_defaults(func=_list)

    run = commands.add_parser("run", help="run a scenario's seeds (resumable)")
    run.add_argument("scenario", choices=sorted(SCENARIOS), help="scenario name (see `list`)")
    run.add_argument("--seeds", type=int, default=None, help="seeds 0 .. N-1 (default: the scenario's)")
    run.add_argument(
        "--workers",
        type=int,
        default=None,
        help="parallel runs (default: this machine's CPU count; 0: in this process, or with Ray: no limit)",
    )
    run.add_argument("--out", default=None, help="results folder (default: results/SCENARIO)")
    run.add_argument("--budget", type=int, default=None, help="target episodes per run (default: the scenario's)")
    run.add_argument(
        "--backend", choices=BACKENDS, default="process", help="local process pool, or Ray (RAY_ADDRESS) with the ray extra"
    )
    run.add_argument("--variants", nargs="+", default=None, metavar="KEY", help="run only these variants")
    run.add_argument("--smoke", action="store_true", help="tiny source datasets: checks that everything runs")
    run.add_argument("--cache-dir", default=None, help="source dataset cache (default: $SB3_MISTRANSFER_CACHE)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.set_defaults(func=_run)

    plot = commands.add_parser("plot", help="draw a results folder's figure (PNG)")
    plot.add_argument("folder", help="results folder written by `run`")
    plot.add_argument("--out", default=None, help="PNG path (default: DIR/SCENARIO.png)")
    plot.add_argument("--partial", action="store_true", help="draw the complete runs even if some are missing")
    plot.set_defaults(func=_plot)

    report = commands.add_parser("report", help="tables of results folders (markdown); fill the results page")
    report.add_argument("folders", nargs="+", help="results folders")
    report.add_argument("--page", default=None, help="fill this page's generated blocks (e.g. docs/results.md)")
    report.add_argument("--figures", default=None, help="where the page's figures go (default: figures/ beside it)")
    report.add_argument("--partial", action="store_true", help="tabulate the complete runs even if some are missing")
    report.set_defaults(func=_report)
    _add_compare(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    :return: the exit status (0: success; 1: some runs failed; 2: the request could not be carried out)
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ScenarioError, IncompleteResultsError, FileNotFoundError, ImportError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the output was piped into a reader that stopped early (e.g. `| head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


__all__ = ["build_parser", "main"]
