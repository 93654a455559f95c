"""
Transfer on deterministic dynamics, where every density ratio is weighted with the run's Gaussian pseudo-likelihood
(see docs/model_estimators.md): the noiseless cart-pole (exact deterministic models), gymnasium's Pendulum-v1 and
MountainCarContinuous-v0 (estimated models), each against sample reuse and GPOMDP, every learner at the best step
size of a grid, judged by the mean return of its final policy on fresh evaluation episodes::

    python -m sb3_mistransfer.examples.deterministic_dynamics --env cartpole            # a few minutes on 2 cores
    python -m sb3_mistransfer.examples.deterministic_dynamics --env pendulum --seeds 2 --episodes 100

Sources: two other tasks (cart-pole: cart mass and pole length; Pendulum: gravity; MountainCar: goal velocity, which
changes the termination, not the dynamics) with three behaviour gains each.
"""

import argparse
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.models.pseudo_likelihood import DeterministicDynamicsWarning


@dataclass(frozen=True)
class Setting:
    """A deterministic target task, its source tasks and behaviour gains."""

    env_id: str
    target: dict[str, Any]
    sources: list[dict[str, Any]]
    gains: list[list[float]]
    exact: bool  # the env has exact (deterministic) models
    n_min: int = 5
    episodes_per_pair: int = 10
    extra: dict[str, Any] = field(default_factory=dict)


SETTINGS = {
    "cartpole": Setting(
        "mistransfer/ContinuousCartPole-v0",
        {"noise_std": 0.0},
        [{"masscart": 0.9, "length": 0.4, "noise_std": 0.0}, {"masscart": 1.1, "length": 0.6, "noise_std": 0.0}],
        [[0.02, 0.1, 0.6, 0.2], [0.05, 0.25, 1.5, 0.5], [0.1, 0.5, 3.0, 1.0]],
        exact=True,
        n_min=3,
    ),
    "pendulum": Setting(
        "Pendulum-v1", {}, [{"g": 8.0}, {"g": 12.0}], [[0.0, -2.0, -0.5], [0.0, -5.0, -1.0], [0.0, -8.0, -1.5]], False
    ),
    "mountain-car": Setting(
        "MountainCarContinuous-v0",
        {},
        [{"goal_velocity": 0.02}, {"goal_velocity": 0.05}],
        [[0.0, 10.0], [0.5, 20.0], [1.0, 40.0]],
        False,
        episodes_per_pair=3,
    ),
}


def learners(setting: Setting) -> dict[str, dict[str, Any]]:
    """:return: label -> MISGPOMDP arguments (besides the step size and the seed) of every compared learner"""
    estimated = {"model_estimator": "gp", "source_models": "estimated"}
    runs: dict[str, dict[str, Any]] = {}
    if setting.exact:
        runs["PD-MIS, sources, exact models"] = {"estimator": "PD-MIS", "sources": True}
    runs["PD-MIS, sources, GP models"] = {"estimator": "PD-MIS", "sources": True, **estimated}
    runs["PD-MIS, sample reuse"] = {"estimator": "PD-MIS", "sources": False}
    runs[f"GPOMDP, batch {setting.n_min}"] = {"estimator": "GPOMDP", "sources": False, "batch_episodes": setting.n_min}
    runs["GPOMDP, batch 10"] = {"estimator": "GPOMDP", "sources": False, "batch_episodes": 10}
    return runs


def one_run(
    name: str, label: str, learning_rate: float, seed: int, episodes: int, evaluations: int
) -> tuple[str, float, int, float, float, str]:
    """:return: (label, step, seed, final mean return on fresh episodes, CPU seconds, error or "")"""
    warnings.simplefilter("ignore", DeterministicDynamicsWarning)
    setting = SETTINGS[name]
    spec = dict(learners(setting)[label])
    start = time.process_time()
    with_sources = spec.pop("sources")
    sources = None
    if with_sources:
        sources = collect_dataset(setting.env_id, setting.sources, setting.gains, setting.episodes_per_pair, seed=1000 + seed)
    extra: dict[str, Any] = {"n_min": setting.n_min} if spec["estimator"] != "GPOMDP" else {}
    model = MISGPOMDP(
        gym.make(setting.env_id, **setting.target),
        sources=sources,
        optimizer="adam",
        learning_rate=learning_rate,
        seed=seed,
        **extra,
        **spec,
    )
    error = ""
    try:
        model.learn(episodes * model.trajectory_buffer.horizon)  # type: ignore[union-attr]
    except ValueError as failure:  # reported, not hidden
        error = str(failure).splitlines()[0][:80]
    evaluation_env = Monitor(gym.make(setting.env_id, **setting.target))
    evaluation_env.reset(seed=10_000 + seed)
    mean, _ = evaluate_policy(model, evaluation_env, n_eval_episodes=evaluations, deterministic=False)
    return label, learning_rate, seed, float(mean), time.process_time() - start, error  # type: ignore[arg-type]


def main(argv: Sequence[str] | None = None) -> None:
    """:param argv: command-line arguments"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=sorted(SETTINGS), default="cartpole")
    parser.add_argument("--seeds", type=int, default=4, help="seeds per learner and step (default 4)")
    parser.add_argument("--episodes", type=int, default=300, help="target episodes per run (default 300)")
    parser.add_argument("--learning-rates", type=float, nargs="+", default=[0.01, 0.03, 0.1], help="Adam steps")
    parser.add_argument("--eval-episodes", type=int, default=100, help="fresh episodes per final policy (default 100)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    args = parser.parse_args(argv)
    setting = SETTINGS[args.env]
    jobs = [
        (args.env, label, lr, seed, args.episodes, args.eval_episodes)
        for label in learners(setting)
        for lr in args.learning_rates
        for seed in range(args.seeds)
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(one_run, *zip(*jobs, strict=True)))
    print(f"{setting.env_id} {setting.target}, {args.episodes} target episodes, {args.seeds} seeds, final policy on "
          f"{args.eval_episodes} fresh episodes (mean ± s.e. over seeds)")  # fmt: skip
    print("| learner | " + " | ".join(f"Adam {lr:g}" for lr in args.learning_rates) + " | best | CPU s / run |")
    print("|---|" + "---|" * (len(args.learning_rates) + 2))
    for label in learners(setting):
        cells, best = [], (-np.inf, "")
        cpu = np.mean([r[4] for r in results if r[0] == label])
        for lr in args.learning_rates:
            values = np.array([r[3] for r in results if r[0] == label and r[1] == lr])
            failures = sum(1 for r in results if r[0] == label and r[1] == lr and r[5])
            mean, se = float(values.mean()), float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0
            cells.append(f"{mean:.1f} ± {se:.1f}" + (f" ({failures} stopped)" if failures else ""))
            best = max(best, (mean, f"{mean:.1f} (Adam {lr:g})"))
        print(f"| {label} | " + " | ".join(cells) + f" | {best[1]} | {cpu:.0f} |")


if __name__ == "__main__":
    main()
