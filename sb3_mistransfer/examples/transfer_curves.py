"""
Does transfer help on deterministic gymnasium envs with estimated models? Learning curves on fresh episodes.

For ``--env mountain-car`` (sources differing only in ``goal_velocity``: identical dynamics) and ``--env pendulum``
(target g = 10, sources g = 8 and g = 12), every learner of :mod:`sb3_mistransfer.examples.deterministic_dynamics`
(PD-MIS with sources and GP models, PD-MIS sample reuse, GPOMDP) runs at each Adam step of a grid; every
``--eval-every`` target episodes the current policy is scored on ``--eval-episodes`` fresh episodes. Per learner and
step: *area* (the mean of the curve, the budget's start included), *final* (the last point; the budget counts
full-length episodes of steps, so a learner whose episodes end early gets more of them) and the learner's ESS
over the run (transfer learners). Each learner is judged at its best step by area::

    python -m sb3_mistransfer.examples.transfer_curves --env mountain-car --seeds 2 --episodes 60
    python -m sb3_mistransfer.examples.transfer_curves --env pendulum --seeds 2 --episodes 60
"""

import argparse
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.examples.deterministic_dynamics import SETTINGS, learners
from sb3_mistransfer.models.pseudo_likelihood import DeterministicDynamicsWarning

#: ``(label, step, seed, curve of mean fresh returns, ESS per iteration, CPU seconds)``
Run = tuple[str, float, int, list[float], list[float], float]


def fresh_return(model: MISGPOMDP, env_id: str, target: dict[str, Any], episodes: int, seed: int) -> float:
    """:return: the mean return of the current (stochastic) policy on ``episodes`` fresh episodes"""
    env = Monitor(gym.make(env_id, **target))
    env.reset(seed=seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=False)
    return float(mean)  # type: ignore[arg-type]


def one_run(name: str, label: str, learning_rate: float, seed: int, episodes: int, every: int, evaluations: int) -> Run:
    """One learner at one step and seed: its curve on fresh episodes and its ESS per iteration."""
    warnings.simplefilter("ignore", DeterministicDynamicsWarning)
    warnings.simplefilter("ignore", UserWarning)
    setting = SETTINGS[name]
    spec = dict(learners(setting)[label])
    start = time.process_time()
    sources = None
    if spec.pop("sources"):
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
    horizon = model.trajectory_buffer.horizon  # type: ignore[union-attr]
    curve = [fresh_return(model, setting.env_id, setting.target, evaluations, 10_000 + seed)]
    ess: list[float] = []
    while model.num_timesteps < episodes * horizon:  # the budget in steps: episodes of full length
        model.learn(every * horizon, reset_num_timesteps=False)
        if model.is_transfer:  # as a fraction of the stored trajectories
            ess.append(float(model.last_ess) / len(model.trajectory_buffer))  # type: ignore[arg-type]
        curve.append(fresh_return(model, setting.env_id, setting.target, evaluations, 10_000 + 100 * len(curve) + seed))
    return label, learning_rate, seed, curve, ess, time.process_time() - start


def main(argv: Sequence[str] | None = None) -> None:
    """:param argv: command-line arguments"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=["mountain-car", "pendulum"], default="mountain-car")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per learner and step (default 2)")
    parser.add_argument("--episodes", type=int, default=60, help="target episodes per run (default 60)")
    parser.add_argument("--eval-every", type=int, default=15, help="target episodes between evaluations (default 15)")
    parser.add_argument("--eval-episodes", type=int, default=5, help="fresh episodes per evaluation (default 5)")
    parser.add_argument("--learning-rates", type=float, nargs="+", default=[3e-3, 1e-2, 3e-2], help="Adam steps")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--only", default="", help="run only the learners whose label contains this text")
    args = parser.parse_args(argv)
    setting = SETTINGS[args.env]
    labels = [label for label in learners(setting) if label != "GPOMDP, batch 10" and args.only in label]
    jobs = [
        (args.env, label, lr, seed, args.episodes, args.eval_every, args.eval_episodes)
        for label in labels
        for lr in args.learning_rates
        for seed in range(args.seeds)
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        results: list[Run] = list(pool.map(one_run, *zip(*jobs, strict=True)))
    print(f"{setting.env_id}, {args.episodes} target episodes, {args.seeds} seeds, curve every {args.eval_every} "
          f"episodes on {args.eval_episodes} fresh episodes; area = mean of the curve (mean ± s.e. over seeds)")  # fmt: skip
    print("| learner | Adam step | area | final | ESS / stored trajectories (first, middle, last evaluation) | CPU s |")
    print("|---|---|---|---|---|---|")
    for label in labels:
        rows: list[tuple[float, float, str]] = []
        for lr in args.learning_rates:
            runs = [r for r in results if r[0] == label and r[1] == lr]
            curves = [np.asarray(r[3]) for r in runs]
            areas, finals = np.array([c.mean() for c in curves]), np.array([c[-1] for c in curves])
            se = lambda v: float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0  # noqa: E731
            ess = ""
            if runs[0][4]:
                length = min(len(r[4]) for r in runs)
                mean_ess = np.mean([r[4][:length] for r in runs], axis=0)
                ess = ", ".join(f"{mean_ess[i]:.2f}" for i in (0, length // 2, length - 1))
            cells = (
                f"{areas.mean():.1f} ± {se(areas):.1f} | {finals.mean():.1f} ± {se(finals):.1f} | {ess} | "
                f"{np.mean([r[5] for r in runs]):.0f} |"
            )
            rows.append((float(areas.mean()), lr, cells))
        best = max(rows)[1]
        for _, lr, cells in rows:  # the learner's best step (by area) in bold
            print(f"| {label} | " + (f"**{lr:g}**" if lr == best else f"{lr:g}") + f" | {cells}")


if __name__ == "__main__":
    main()
