"""
``offline_steps="auto"`` judged on learning curves in target episodes (docs/mis_gpomdp.md, "The minigolf blind
spot"): PDCV with the sources of the ``minigolf-step-sizes`` scenario (minigolf; the curve is the mean return of
the current policy on ``--eval`` fresh episodes every ``--every`` target episodes) or of ``lqr-offline-steps`` (the
LQR; the curve is |theta - K*| every ``--every`` target episodes), with the scenarios' seeds (sources and learner
as ``run_seeds(seed)`` draws them). Area = the mean of the curve over the budget (a step function of the iterates).
Prints one JSON line per seed (area, final value, CPU time, the largest step scale the line search took, the
largest |theta_last| visited) and a summary line.

    python benchmarks/auto_safety.py minigolf --opt adam --lr 0.1 --seeds 0,1,2
    python benchmarks/auto_safety.py lqr --opt sgd --lr 1e-4 --seeds 0,1,2,3
"""

import argparse
import json
import math
import time
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP
from sb3_mistransfer.common.threads import single_threaded_blas
from sb3_mistransfer.experiments import scenarios
from sb3_mistransfer.experiments.runs import evaluation_return, run_seeds
from sb3_mistransfer.experiments.sources import load_or_build


class Curve(BaseCallback):
    """The metric every ``every`` target episodes, the accepted step scales of every batch; stops at ``budget``."""

    def __init__(self, budget: int, every: int, metric: Callable[[Any], float]) -> None:
        super().__init__()
        self.budget, self.every, self.metric = budget, every, metric
        self.collected, self.next_point, self.stopping = 0, 0, False
        self.points: list[float] = []
        self.scales: list[list[float]] = []
        self.thetas: list[list[float]] = []

    def _on_rollout_start(self) -> None:
        model: Any = self.model
        if model.offline_trace is not None:
            self.scales.append([step.step_scale for step in model.offline_trace.steps if step.accepted])
        self.thetas.append(model.get_policy_params().tolist())
        self.fill()
        self.stopping = self.collected >= self.budget

    def fill(self, until: int | None = None) -> None:
        while self.next_point <= min(self.collected if until is None else until, self.budget):
            self.points.append(self.metric(self.model))
            self.next_point += self.every

    def _on_step(self) -> bool:
        return not self.stopping

    def _on_rollout_end(self) -> None:
        buffer: Any = self.model.trajectory_buffer  # type: ignore[attr-defined]
        self.collected += int(buffer.raw_rewards[buffer.rows_of(buffer.last_target_component())].shape[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env", choices=["minigolf", "lqr"])
    parser.add_argument("--lr", type=float, default=0.1)
    parser.add_argument("--opt", default="adam")
    parser.add_argument("--steps", default="auto", help="offline_steps: 'auto' or an integer")
    parser.add_argument("--seeds", default="0,1,2,3")
    parser.add_argument("--budget", type=int, default=None, help="target episodes (minigolf 600, LQR 500)")
    parser.add_argument("--every", type=int, default=None, help="curve spacing (minigolf 100, LQR 10)")
    parser.add_argument("--eval", type=int, default=20, help="fresh episodes per minigolf curve point")
    parser.add_argument("--no-sources", action="store_true")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    steps: Any = args.steps if args.steps == "auto" else int(args.steps)
    if args.env == "minigolf":
        scenario, recipe = scenarios.MINIGOLF_STEP_SIZES_SCENARIO, "fixed-policies"
        budget, every = args.budget or 600, args.every or 100
    else:
        scenario, recipe = scenarios.LQR_OFFLINE_STEPS_SCENARIO, "paper"
        budget, every = args.budget or 500, args.every or 10
    results = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        source_seed, learner_seed = run_seeds(seed)
        sources = None if args.no_sources else load_or_build(scenario.sources[recipe], source_seed)[0]
        params = {**scenario.learner_defaults, "estimator": "PDCV", "learning_rate": args.lr, "optimizer": args.opt}
        params["offline_steps"] = steps
        policy = params.pop("policy", "LinearPolicy")
        env = gym.make(scenario.env_id)
        metric: Callable[[Any], float]
        if args.env == "minigolf":
            evaluation_env, calls = gym.make(scenario.env_id), [0]

            def metric(model: Any, seed: int = seed, env_: Any = evaluation_env, calls: list[int] = calls) -> float:
                calls[0] += 1
                return evaluation_return(env_, model, args.eval, np.random.SeedSequence([seed, 777, calls[0]]))
        else:
            k_star = float(env.unwrapped.optimal_gain())  # type: ignore[attr-defined]

            def metric(model: Any, k_star: float = k_star) -> float:
                theta = model.get_policy_params()
                return abs(float(theta[0]) - k_star) if np.all(np.isfinite(theta)) else math.inf

        model = MISGPOMDP(policy, env, sources=sources, seed=learner_seed, **params)
        curve = Curve(budget, every, metric)
        start, status = time.process_time(), "ok"
        try:
            with single_threaded_blas():
                model.learn(budget * 1000, callback=curve)  # the callback stops at the budget of target episodes
        except ValueError as error:
            status = f"diverged: {str(error)[:80]}"
        cpu = time.process_time() - start
        curve.fill(budget)  # a run stopped early keeps its last policy
        values = np.array(curve.points)
        result = {
            "seed": seed, "area": float(values.mean()), "final": float(values[-1]), "cpu": cpu, "status": status,
            "max_scale": max((max(s) for s in curve.scales if s), default=math.nan),
            "max_abs_theta_last": max(abs(t[-1]) for t in curve.thetas), "theta": model.get_policy_params().tolist(),
        }  # fmt: skip
        results.append(result)
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()}), flush=True)
    areas, finals = [r["area"] for r in results], [r["final"] for r in results]
    print(
        f"SUMMARY {args.env} {args.opt} {args.lr:g} offline_steps={args.steps} sources={not args.no_sources} "
        f"seeds={args.seeds}: area {np.mean(areas):.4f} ± {np.std(areas):.4f}, final {np.mean(finals):.4f} ± "
        f"{np.std(finals):.4f}, CPU {np.mean([r['cpu'] for r in results]):.1f} s per run; per seed "
        f"{[round(a, 3) for a in areas]}"
    )


if __name__ == "__main__":
    main()
