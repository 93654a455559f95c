"""
One run of a scenario: a (variant, seed) pair turned into the rows of its CSV. Pure function of its job, so any
worker (this process, a process pool, a Ray cluster) produces the same file for the same job.

Seeds: seed ``k`` of a scenario derives two independent integers from ``SeedSequence(k)``: one for the source
data (shared by every variant of seed ``k``, so variants are compared on the same sources) and one for the learner
(its env, policy sampler and model estimator streams are spawned from it by MISGPOMDP).
"""

import json
import math
import os
import time
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import __version__
from sb3_mistransfer.common.distributions import PAPER_LOG_STD
from sb3_mistransfer.common.transitions import env_actions
from sb3_mistransfer.dataset import TrajectoryDataset
from sb3_mistransfer.experiments.recording import Evaluator, IterationRecorder, PolicyMetrics
from sb3_mistransfer.experiments.results import format_run_csv
from sb3_mistransfer.experiments.scenarios import Scenario, Variant, get_scenario
from sb3_mistransfer.experiments.smoke import smoke_scenario
from sb3_mistransfer.experiments.sources import load_or_build
from sb3_mistransfer.mis_gpomdp import MISGPOMDP

#: environment variables that pin BLAS/OpenMP to one thread in worker processes (results must not depend on them)
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class RunJob:
    """
    Everything a worker needs (plain data, so it pickles for any backend).

    :param scenario: scenario name
    :param variant: variant key
    :param seed: seed index
    :param budget: target episodes
    :param smoke: use the scenario's shrunk smoke-test sources
    :param cache_dir: source cache folder (None: the default cache)
    :param definition: the scenario itself when it is not a registered one (e.g. built by ``compare``)
    """

    scenario: str
    variant: str
    seed: int
    budget: int
    smoke: bool = False
    cache_dir: str | None = None
    definition: Scenario | None = None


@dataclass(frozen=True)
class SourceJob:
    """Builds (and caches) one source dataset ahead of the runs that share it."""

    scenario: str
    sources: str
    seed: int
    smoke: bool = False
    cache_dir: str | None = None
    definition: Scenario | None = None


@dataclass
class Outcome:
    """What a worker sends back: the CSV text of a run (or None for a source job), or the error it raised."""

    job: RunJob | SourceJob
    csv: str | None = None
    status: str = "ok"
    message: str = ""
    error: str | None = None
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    package: str = ""


def package_root() -> str:
    """:return: the folder this process imports ``sb3_mistransfer`` (and ``envs``) from."""
    import sb3_mistransfer

    return str(Path(sb3_mistransfer.__file__).resolve().parents[1])


def resolve_scenario(name: str, smoke: bool) -> Scenario:
    """:return: the named scenario, with its smoke-test sources if ``smoke``."""
    scenario = get_scenario(name)
    return smoke_scenario(scenario) if smoke else scenario


def run_seeds(seed: int) -> tuple[int, int]:
    """:return: the (source seed, learner seed) of seed index ``seed``: two independent 31-bit integers."""
    sources, learner = np.random.SeedSequence(int(seed)).spawn(2)
    return int(sources.generate_state(1)[0] >> 1), int(learner.generate_state(1)[0] >> 1)


def evaluation_seed(seed: int) -> np.random.SeedSequence:
    """:return: the evaluation stream of seed index ``seed`` (a third child, independent of :func:`run_seeds`'s)."""
    return np.random.SeedSequence(int(seed)).spawn(3)[2]


def curve_seed(seed: int, point: float) -> np.random.SeedSequence:
    """
    :return: the stream of the evaluation at ``point`` target episodes of the learning curve of seed index ``seed``
        (a fourth child of ``SeedSequence(seed)``, one grandchild per point: independent of the other streams)
    """
    return np.random.SeedSequence(int(seed), spawn_key=(3, int(point)))


def evaluation_return(env: gym.Env, model: MISGPOMDP, episodes: int, seed: np.random.SeedSequence) -> float:
    """
    The mean undiscounted return of the model's current (stochastic) policy on fresh episodes of ``env``.

    :param env: a fresh target env
    :param model: the learner
    :param episodes: evaluation episodes
    :param seed: their stream: episode ``k`` is reset with its own child seed, the actions use another child
    :return: the mean return (NaN if the parameters are not finite)
    """
    theta = model.get_policy_params()
    if not np.all(np.isfinite(theta)):
        return math.nan
    sample = model.policy.density_family().sampler(theta)
    env_seed, action_seed = seed.spawn(2)
    rng = np.random.default_rng(action_seed)
    resets = env_seed.generate_state(episodes)
    env_action = env_actions(env.action_space)
    total = 0.0
    for k in range(episodes):
        obs, _ = env.reset(seed=int(resets[k]))
        done = False
        while not done:
            action = sample(np.asarray(obs, dtype=np.float64).reshape(1, -1), rng)[0]
            obs, reward, terminated, truncated, _ = env.step(env_action(action))
            total += float(reward)
            done = bool(terminated or truncated)
    return total / episodes


def target_kwargs(scenario: Scenario, variant: Variant) -> dict[str, Any]:
    """:return: ``gym.make`` kwargs of the variant's target task."""
    return {**scenario.env_kwargs, **variant.env_kwargs}


#: the fields of a variant's configuration that determine its results (the others are labels)
RESULT_FIELDS = ("kind", "env_id", "env_kwargs", "sources", "params", "evaluation_episodes", "evaluation_every")


def variant_config(scenario: Scenario, variant: Variant) -> dict[str, Any]:
    """:return: the resolved, JSON-able configuration of a variant: its labels and :data:`RESULT_FIELDS`."""
    config: dict[str, Any] = {
        "label": variant.label,
        "role": variant.role,
        "kind": variant.kind,
        "group": variant.group,
        "note": variant.note,
        "env_id": scenario.env_id,
        "env_kwargs": target_kwargs(scenario, variant),
        "sources": None if variant.sources is None else scenario.sources[variant.sources].config(),
        "evaluation_episodes": scenario.evaluation_episodes,
    }
    if scenario.evaluation_every:  # only then: folders written before the fresh-episode curves stay resumable
        config["evaluation_every"] = scenario.evaluation_every
    if variant.kind == "exact-gradient":
        config["params"] = {**exact_settings(scenario), **variant.params}
    else:
        config["params"] = scenario.learner_params(variant)
    return _plain(config)


def result_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """:return: the part of a variant's configuration that determines its results (the fields it has)."""
    return {key: config[key] for key in RESULT_FIELDS if key in config}


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value, allow_nan=False))


def run_header(job: RunJob, scenario: Scenario, variant: Variant) -> dict[str, Any]:
    """:return: the identity line of the run's CSV."""
    source_seed, learner_seed = run_seeds(job.seed)
    return {
        "scenario": scenario.name,
        "variant": variant.key,
        "seed": job.seed,
        "source_seed": source_seed if variant.sources is not None else None,
        "learner_seed": learner_seed if variant.kind == "learner" else None,
        "budget": job.budget,
        "smoke": job.smoke,
        "config": result_config(variant_config(scenario, variant)),
        "package_version": __version__,
    }


def lqr_metrics(env: gym.Env, policy_std: float) -> PolicyMetrics | None:
    """
    :return: exact ``distance`` |theta - K*| and ``expected_return`` J_T(theta) (closed forms, bounds inactive)
        of a scalar LQG gain, or None when the env has no closed forms
    """
    unwrapped = env.unwrapped
    if not all(hasattr(unwrapped, name) for name in ("optimal_gain", "expected_return", "return_gradient")):
        return None
    k_star = unwrapped.optimal_gain()  # type: ignore[attr-defined]
    if np.ndim(k_star) != 0:
        return None

    def metrics(theta: np.ndarray) -> dict[str, float]:
        gain = float(theta[0])
        with np.errstate(over="ignore", invalid="ignore"):
            value = float(unwrapped.expected_return(gain, policy_std))  # type: ignore[attr-defined]
        return {"distance": abs(gain - float(k_star)), "expected_return": value}

    return metrics


def _policy_std(params: Mapping[str, Any]) -> float:
    log_std = (params.get("policy_kwargs") or {}).get("log_std_init", PAPER_LOG_STD)
    return float(np.exp(np.mean(log_std)))


def exact_settings(scenario: Scenario) -> dict[str, Any]:
    """:return: the initial gain and policy std of the scenario's learners (used by the exact-gradient curves)."""
    policy_kwargs = scenario.learner_defaults.get("policy_kwargs") or {}
    theta = policy_kwargs.get("theta_init", [0.0])
    return {"theta_init": float(theta[0]), "policy_std": _policy_std(scenario.learner_defaults)}


def exact_gradient_rows(scenario: Scenario, variant: Variant, budget: int) -> tuple[list[dict[str, float]], str, str]:
    """
    Gradient ascent with the closed-form gradient of J_T, one step per ``episodes_per_step`` target episodes.

    :return: rows, status (``"ok"`` or ``"diverged"``), message
    """
    settings = {**exact_settings(scenario), **variant.params}
    env = gym.make(scenario.env_id, **target_kwargs(scenario, variant))
    metrics = lqr_metrics(env, settings["policy_std"])
    if metrics is None:
        raise ValueError(f"variant {variant.key}: {scenario.env_id} has no closed-form return for exact gradients")
    unwrapped: Any = env.unwrapped
    theta, rate, per_step = float(settings["theta_init"]), float(settings["learning_rate"]), int(settings["episodes_per_step"])
    rows: list[dict[str, float]] = []
    start = time.perf_counter()
    status, message = "ok", ""
    iteration = 0
    while True:
        row = {"iteration": float(iteration), "target_episodes": float(iteration * per_step)}
        row.update(metrics(np.array([theta])))
        row.update(theta_0=theta, wall_time=time.perf_counter() - start)
        rows.append(row)
        if iteration * per_step >= budget:
            break
        with np.errstate(over="ignore", invalid="ignore"):
            gradient = float(unwrapped.return_gradient(theta, settings["policy_std"]))
            new_theta = theta + rate * gradient
        if not math.isfinite(new_theta):
            status, message = "diverged", f"non-finite exact gradient at theta = {theta!r}"
            break
        theta = new_theta
        iteration += 1
    return rows, status, message


def _is_divergence(error: BaseException) -> bool:
    return isinstance(error, OverflowError | FloatingPointError) or (isinstance(error, ValueError) and "finite" in str(error))


def _stopped(error: BaseException) -> tuple[str, str]:
    """
    :return: the status of a run stopped by ``error``: ``"diverged"`` (a non-finite gradient: the step size is too
        large) or ``"error"`` (the library refused the data, e.g. a model estimator that cannot explain a target
        transition); anything else is a bug and is raised again
    """
    if _is_divergence(error):
        return "diverged", f"{type(error).__name__}: {error}"
    if isinstance(error, ValueError):
        return "error", f"{type(error).__name__}: {error}"
    raise error


def learner_rows(job: RunJob, scenario: Scenario, variant: Variant) -> tuple[list[dict[str, float]], str, str, dict[str, Any]]:
    """
    One MISGPOMDP run until ``job.budget`` target episodes.

    :return: rows, status (``"ok"``; ``"diverged"``: a non-finite gradient stopped it; ``"error"``: the library
        refused its data with a ``ValueError``, e.g. an estimated model that cannot explain a transition), message,
        extra header info
    """
    source_seed, learner_seed = run_seeds(job.seed)
    sources: TrajectoryDataset | None = None
    info: dict[str, Any] = {}
    if variant.sources is not None:
        cache_dir = None if job.cache_dir is None else Path(job.cache_dir)
        sources, cache = load_or_build(scenario.sources[variant.sources], source_seed, cache_dir)
        info["source_cache"] = Path(cache["path"]).name
    policy, params = scenario.learner(variant)
    env = gym.make(scenario.env_id, **target_kwargs(scenario, variant))
    recorder: IterationRecorder | None = None
    status, message = "ok", ""
    # the learning curve on fresh episodes (the batch returns lag behind the policy)
    curve = bool(scenario.evaluation_episodes and scenario.evaluation_every)
    try:
        model = MISGPOMDP(policy, env, sources=sources, seed=learner_seed, **params)
        buffer = model.trajectory_buffer
        assert buffer is not None
        n_source_tasks = len(buffer.task_keys) - 1 if model.is_transfer else 0
        info["source_tasks"] = [json.loads(key) for key in buffer.task_keys[1:]] if model.is_transfer else []
        evaluator: Evaluator | None = None
        if curve:
            evaluation_env = gym.make(scenario.env_id, **target_kwargs(scenario, variant))

            def evaluate(point: float) -> float:
                return evaluation_return(evaluation_env, model, scenario.evaluation_episodes, curve_seed(job.seed, point))

            evaluator = evaluate
        recorder = IterationRecorder(
            job.budget, lqr_metrics(env, _policy_std(params)), n_source_tasks, evaluator, scenario.evaluation_every or 50
        )
        largest_batch = max(
            int(params.get("batch_episodes", 10)), int(params.get("n_min", 1)), math.ceil(params.get("ess_min", 1))
        )
        # An upper bound only: the recorder stops learning once the budget of target episodes is spent.
        total_timesteps = (job.budget + 2 * largest_batch) * buffer.horizon + 1
        model.learn(total_timesteps=total_timesteps, callback=recorder)
    except Exception as error:
        status, message = _stopped(error)
        if recorder is not None:
            recorder.finish()
    rows = [] if recorder is None else recorder.rows
    if scenario.evaluation_episodes and rows and not (curve and math.isfinite(rows[-1]["eval_at"])):
        # the final policy on fresh episodes: the last row's eval_return
        final = evaluation_return(
            gym.make(scenario.env_id, **target_kwargs(scenario, variant)), model, scenario.evaluation_episodes,
            evaluation_seed(job.seed),
        )  # fmt: skip
        if not curve:
            for row in rows:
                row["eval_return"] = math.nan
        rows[-1]["eval_return"] = final
    return rows, status, message, info


def execute(job: RunJob | SourceJob) -> Outcome:
    """
    Run one job in this process (the function every backend calls).

    :param job: a run or a source-building job
    :return: the outcome (errors are returned, not raised, with their traceback)
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    outcome = _execute(job, start, cpu_start)
    outcome.package = package_root()
    return outcome


def _execute(job: RunJob | SourceJob, start: float, cpu_start: float) -> Outcome:
    try:
        _limit_threads()
        scenario = job.definition if job.definition is not None else resolve_scenario(job.scenario, job.smoke)
        if isinstance(job, SourceJob):
            source_seed, _ = run_seeds(job.seed)
            cache_dir = None if job.cache_dir is None else Path(job.cache_dir)
            load_or_build(scenario.sources[job.sources], source_seed, cache_dir)
            return Outcome(job=job, seconds=time.perf_counter() - start, cpu_seconds=time.process_time() - cpu_start)
        variant = scenario.variant(job.variant)
        header = run_header(job, scenario, variant)
        if variant.kind == "exact-gradient":
            rows, status, message = exact_gradient_rows(scenario, variant, job.budget)
        else:
            rows, status, message, info = learner_rows(job, scenario, variant)
            header.update(info)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        footer = {"status": status, "message": message, "wall_time": seconds, "cpu_time": cpu}
        csv = format_run_csv(header, rows, footer)
        return Outcome(job=job, csv=csv, status=status, message=message, seconds=seconds, cpu_seconds=cpu)
    except Exception as error:  # reported by the driver, which goes on with the other runs
        detail = "".join(traceback.format_exception(type(error), error, error.__traceback__))
        return Outcome(job=job, status="error", error=detail, seconds=time.perf_counter() - start)


def _limit_threads() -> None:
    """In a worker started with one BLAS/OpenMP thread, give torch one thread too (the policy is tiny)."""
    import torch

    if torch.get_num_threads() != 1 and os.environ.get("OMP_NUM_THREADS") == "1":
        torch.set_num_threads(1)


__all__ = [
    "RESULT_FIELDS",
    "SINGLE_THREAD_ENV",
    "Outcome",
    "RunJob",
    "SourceJob",
    "curve_seed",
    "evaluation_return",
    "exact_gradient_rows",
    "execute",
    "learner_rows",
    "lqr_metrics",
    "package_root",
    "resolve_scenario",
    "result_config",
    "run_header",
    "run_seeds",
    "variant_config",
]
