"""
Cost of offline steps, as a ratio to the one-step run (the paper's algorithm), on two settings in one process:

- the paper's LQR transfer setting: PDCV, 500 target episodes, SGD 1e-4, ``offline_steps`` = 1, 5, 20 and
  ``"auto"``, with the final |theta - K*| of each;
- minigolf as the ``minigolf-step-sizes`` scenario runs it (5 source tasks x 10 fixed policies x 40 episodes,
  PDCV, adaptive batches, Adam 1e-2): 600 target episodes, ``offline_steps`` = 1 and ``"auto"``, with the mean
  return of the final policy on 100 fresh episodes.

Budgets are in target episodes (a callback stops ``learn``), never in time steps: a diverging minigolf policy ends
its episodes after one stroke. One seed: a cost measurement, not a comparison of learners (the scenarios compare
them). Runs are interleaved and repeated, and the median CPU time is reported, so that a busy machine affects every
variant alike.

    python benchmarks/offline_steps.py [--env both|lqr|minigolf] [--repeats 3] [--seed 0]
"""

import argparse
import statistics
import time
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

import envs  # noqa: F401  (registers the mistransfer/* ids)
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset
from sb3_mistransfer.common.threads import single_threaded_blas
from sb3_mistransfer.experiments.lqg import ENV_ID, PAPER_HYPERPARAMETERS, THETA_0, optimal_gain, paper_sources
from sb3_mistransfer.experiments.recording import IterationRecorder
from sb3_mistransfer.experiments.runs import evaluation_return
from sb3_mistransfer.experiments.scenarios import MINIGOLF_STEP_SIZES_SCENARIO

LQR_VARIANTS: dict[str, Any] = {"1 step": 1, "<= 5 steps": 5, "<= 20 steps": 20, "auto": "auto"}
MINIGOLF_VARIANTS: dict[str, Any] = {"1 step": 1, "auto": "auto"}


class Setting:
    """One benchmark setting: how to build a learner and how to judge its final policy."""

    def __init__(
        self,
        title: str,
        env_id: str,
        budget: int,
        variants: dict[str, Any],
        sources: TrajectoryDataset,
        params: dict[str, Any],
        metric: tuple[str, Callable[[MISGPOMDP], float]],
    ) -> None:
        self.title, self.env_id, self.budget, self.variants = title, env_id, budget, variants
        self.sources, self.params, self.metric = sources, params, metric

    def run(self, steps: Any, seed: int) -> tuple[float, float]:
        """:return: the CPU time of ``learn`` and the metric of the final policy"""
        model = MISGPOMDP(env=gym.make(self.env_id), sources=self.sources, seed=seed, offline_steps=steps, **self.params)
        recorder = IterationRecorder(self.budget)
        start = time.process_time()
        model.learn(self.budget * 1000, callback=recorder)  # the recorder stops at the budget of target episodes
        return time.process_time() - start, self.metric[1](model)


def lqr_setting(seed: int, learning_rate: float) -> Setting:
    k_star = optimal_gain()
    params = {**PAPER_HYPERPARAMETERS, "learning_rate": learning_rate, "estimator": "PDCV", "policy": "LinearPolicy"}
    params["policy_kwargs"] = {"theta_init": [THETA_0]}
    return Setting(
        f"LQR transfer, PDCV, 500 target episodes, SGD {learning_rate:g}",
        ENV_ID, 500, LQR_VARIANTS, paper_sources(seed=seed), params,
        ("final abs(theta - K*)", lambda model: abs(float(model.get_policy_params()[0]) - k_star)),
    )  # fmt: skip


def minigolf_setting(seed: int) -> Setting:
    scenario = MINIGOLF_STEP_SIZES_SCENARIO
    params = {**scenario.learner_defaults, "estimator": "PDCV", "policy": "LinearPolicy"}
    evaluation = np.random.SeedSequence([seed, 1])

    def fresh_return(model: MISGPOMDP) -> float:
        return evaluation_return(gym.make(scenario.env_id), model, 100, evaluation)

    return Setting(
        f"minigolf, PDCV + sources, 600 target episodes, Adam {params['learning_rate']:g}",
        scenario.env_id, 600, MINIGOLF_VARIANTS, scenario.sources["fixed-policies"].build(seed), params,
        ("final return on 100 fresh episodes", fresh_return),
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=("both", "lqr", "minigolf"), default="both", help="settings (default both)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per variant (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sources and the learner (default 0)")
    parser.add_argument("--learning-rate", type=float, default=1e-4, help="SGD step size on the LQR (default 1e-4)")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    settings = []
    if args.env in ("both", "lqr"):
        settings.append(lqr_setting(args.seed, args.learning_rate))
    if args.env in ("both", "minigolf"):
        settings.append(minigolf_setting(args.seed))
    ratios = []
    with single_threaded_blas():
        for setting in settings:
            times: dict[str, list[float]] = {name: [] for name in setting.variants}
            metrics: dict[str, float] = {}
            for _ in range(args.repeats):
                for name, steps in setting.variants.items():
                    cpu, metrics[name] = setting.run(steps, args.seed)
                    times[name].append(cpu)
            base = statistics.median(times["1 step"])
            print(f"\n{setting.title}, seed {args.seed}; median of {args.repeats}")
            print(f"| offline_steps | CPU s | ratio to 1 step | {setting.metric[0]} |")
            print("|---|---|---|---|")
            for name in setting.variants:
                median = statistics.median(times[name])
                print(f"| {name} | {median:.2f} | {median / base:.2f} | {metrics[name]:.4f} |")
            ratios.append((setting.title.split(",")[0], statistics.median(times["auto"]) / base))
    print("\n" + "; ".join(f"{name}: auto / 1 step = {ratio:.2f}" for name, ratio in ratios))


if __name__ == "__main__":
    main()
