"""
Issue 24's ratios, measured in one process (same machine, same data): on the paper's 1-D LQG transfer setting
(``mistransfer/LQG1D-v0``, 5 source tasks x 8 gains x 20 episodes, SGD 1e-5, n_min 5, ESS_min 20, 500 target
episodes of T = 20):

- a bare gymnasium loop over 500 episodes with the same linear-Gaussian policy (numpy, no SB3);
- GPOMDP ``learn()`` (batch 10) over the same 500 episodes, from the env id (one ``env.step`` per step, as the
  user's id is stepped today) and from the batched ``envs.vec_env.make_vec_env(id, n_envs=10)`` (the batch's 10
  episodes in one vectorised call per time step: other random streams, hence other episodes, same distribution);
- PDCV ``learn()`` with the sources, one step per batch, and with ``offline_steps="auto"``;
- the fixed cost of one iteration on a tiny buffer (one-step episodes, no env delay), for every estimator.

    python benchmarks/one_estimation.py                 # BLAS threads set to 1 (repeatable)
    python benchmarks/one_estimation.py --repeats 3     # best of 3 for every timing

Prints each time (best of ``--repeats``) and the ratios the issue asks for: PDCV / GPOMDP <= 2.5, GPOMDP / bare
loop <= 1.0, auto / one step <= 2, fixed cost <= 10 ms.
"""

import argparse
import os
import sys
from pathlib import Path

# the checkout this script is in (not an installed copy)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

import envs  # noqa: E402, F401  (registers the mistransfer/* ids)
from envs.vec_env import make_vec_env  # noqa: E402
from sb3_mistransfer import MISGPOMDP, TrajectoryDataset  # noqa: E402
from sb3_mistransfer.experiments.lqg import ENV_ID, PAPER_HYPERPARAMETERS, THETA_0, paper_sources  # noqa: E402

EPISODES = 500
HORIZON = 20
ESTIMATORS = ("IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE")


def best_of(repeats: int, run: Callable[[], object]) -> float:
    """:return: the smallest wall time of ``repeats`` calls"""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def bare_loop() -> None:
    """500 episodes of the target task with ``a = theta s + sigma eps``, through ``gym.make`` and ``env.step``."""
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(0)
    sigma = np.sqrt(0.1)
    obs, _ = env.reset(seed=0)
    for _ in range(EPISODES):
        obs, _ = env.reset()
        done = False
        while not done:
            action = THETA_0 * obs + sigma * rng.normal(size=1)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated


def learner(estimator: str, sources: TrajectoryDataset | None, vectorised: bool = False, **kwargs: Any) -> Callable[[], Any]:
    def run() -> MISGPOMDP:
        transfer = estimator not in ("GPOMDP", "REINFORCE")
        env = make_vec_env(ENV_ID, n_envs=PAPER_HYPERPARAMETERS["batch_episodes"]) if vectorised else ENV_ID
        model = MISGPOMDP(
            "LinearPolicy", env, sources=sources if transfer else None, estimator=estimator,
            policy_kwargs={"theta_init": [THETA_0]}, seed=0, **{**PAPER_HYPERPARAMETERS, **kwargs},
        )  # fmt: skip
        return model.learn(EPISODES * HORIZON)

    return run


class InstantEnv(gym.Env):
    """One-step episodes without any delay (SB3's ``test_fps_logger`` env with delay 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Box(low=-20.0, high=20.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, True, False, {}


def fixed_cost(estimator: str, horizon: int | None, iterations: int = 40) -> float:
    """:return: seconds per iteration of ``learn()`` on the instant env (5 one-step episodes per iteration)"""
    model = MISGPOMDP("LinearPolicy", InstantEnv(), estimator=estimator, horizon=horizon, n_min=5, batch_episodes=5, seed=0)
    model.learn(5 * 4)  # warm-up
    start = time.perf_counter()
    model.learn(5 * iterations)
    return (time.perf_counter() - start) / iterations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=2, help="timings are the best of this many runs")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    sources = paper_sources(seed=0)
    learner("GPOMDP", None)()  # warm-up: torch's optimizer import, numpy's first calls
    bare = best_of(args.repeats, bare_loop)
    gpomdp = best_of(args.repeats, learner("GPOMDP", None))
    batched = best_of(args.repeats, learner("GPOMDP", None, vectorised=True))
    pdcv = best_of(args.repeats, learner("PDCV", sources))
    auto = best_of(args.repeats, learner("PDCV", sources, offline_steps="auto"))
    print(f"LQG transfer, {EPISODES} target episodes, 1 BLAS thread, best of {args.repeats}")
    print(f"  bare gymnasium loop   {bare:7.3f} s")
    print(f"  GPOMDP learn()        {gpomdp:7.3f} s   GPOMDP / bare loop  = {gpomdp / bare:5.2f}  (target <= 1.0)")
    print(f"  GPOMDP, batched env   {batched:7.3f} s   batched / bare loop = {batched / bare:5.2f}  (make_vec_env(id, 10))")
    print(f"  PDCV learn()          {pdcv:7.3f} s   PDCV / GPOMDP       = {pdcv / gpomdp:5.2f}  (target <= 2.5)")
    print(f"  PDCV 'auto' learn()   {auto:7.3f} s   auto / one step     = {auto / pdcv:5.2f}  (target <= 2)")
    print("fixed cost per iteration, one-step episodes, 5 per batch (target <= 10 ms):")
    for horizon in (1, None):
        costs = "  ".join(f"{name} {1e3 * fixed_cost(name, horizon):5.1f}" for name in ESTIMATORS)
        print(f"  horizon={horizon}: {costs} ms")


if __name__ == "__main__":
    main()
