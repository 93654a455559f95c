"""
Benchmark: time per PDCV iteration and peak memory with a 64x64 Gaussian MLP policy and with the linear policy, on
the shipped continuous cart-pole with 2 000 stored trajectories (horizon 200).

The stored data are long episodes: 20 behaviour policies (one component of 100 episodes each) that balance the
pole. For the linear policy they are a balancing gain plus small perturbations; for the MLP, the same gain
distilled into the network (least squares on states of the gain's own episodes) plus small perturbations, so both
policies face about the same number of stored steps. The learner then runs ``--iterations`` PDCV iterations of 10
episodes each, SGD steps of 1e-6 (the policy keeps balancing, so the batches stay long; no offline steps). Each
configuration runs in its own process, so that its peak resident memory (``ru_maxrss``, the whole process: Python,
numpy, torch) is its own.

    python benchmarks/policy_cost.py                    # both policies
    python benchmarks/policy_cost.py --policy linear     # one of them
    python benchmarks/policy_cost.py --trajectories 500 --iterations 3

Prints, per policy: stored trajectories and steps, gradient coordinates, the estimator form (dense or surrogate),
the median wall time of an iteration, split into its rollout (10 episodes in the env) and its update (storing the
batch, the densities of the new batch under every stored behaviour and of every stored step under the current
policy, the gradient), and the peak memory; then the ratio MLP / linear.
"""

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the repository's packages first (tests/envs would shadow `envs`)

ENV_ID = "mistransfer/ContinuousCartPole-v0"
#: a gain that balances the continuous cart-pole (GPOMDP, Adam 0.03, seed 0, 60 000 steps: mean length 192 / 200)
BALANCING_GAIN = [-0.1766, 0.2452, 0.9484, 0.7834]


def distilled_mlp(net_arch: list[int], seed: int) -> Any:
    """:return: flat parameters of an MLP whose mean action fits the balancing gain on the gain's own states"""
    import numpy as np
    import torch as th

    from sb3_mistransfer import collect_dataset
    from sb3_mistransfer.common.networks import MlpMap

    states = collect_dataset(ENV_ID, [{}], [BALANCING_GAIN], 20, seed=seed)
    obs = states.observations[states.mask]
    target = obs @ np.asarray(BALANCING_GAIN)
    network = MlpMap(4, 1, net_arch)
    module = network.module
    for parameter in module.parameters():
        parameter.requires_grad_(True)
    th.manual_seed(seed)
    optimizer = th.optim.Adam(module.parameters(), lr=3e-3)
    inputs, outputs = th.as_tensor(obs), th.as_tensor(target)[:, None]
    for _ in range(1500):
        optimizer.zero_grad()
        loss = ((module(inputs) - outputs) ** 2).mean()
        loss.backward()
        optimizer.step()
    return th.nn.utils.parameters_to_vector(module.parameters()).detach().numpy().copy(), float(loss)


def _form(model: Any) -> str:
    settings = model.estimator_settings
    if not hasattr(settings, "dense"):  # a version before the surrogate form
        return "dense"
    return "dense" if settings.dense(model.policy.density_family()) else "surrogate"


def measure(policy: str, trajectories: int, iterations: int, net_arch: list[int], seed: int) -> dict[str, Any]:
    """One configuration, in this process: build the stored data, run the iterations, return the measurements."""
    import numpy as np
    from stable_baselines3.common.callbacks import BaseCallback

    import envs  # noqa: F401  (registers the env ids)
    from sb3_mistransfer import MISGPOMDP, collect_dataset

    warnings.simplefilter("ignore")
    rng = np.random.default_rng(seed)
    components = 20
    if policy == "mlp":
        center, fit_loss = distilled_mlp(net_arch, seed)
        policy_name, policy_kwargs = "MlpPolicy", {"net_arch": net_arch}
    else:
        center, fit_loss = np.asarray(BALANCING_GAIN), 0.0
        policy_name, policy_kwargs = "LinearPolicy", {}
    scale = 0.02 * np.maximum(np.abs(center), 0.05)
    behaviours = [center + scale * rng.standard_normal(center.shape) for _ in range(components)]
    start = time.perf_counter()
    sources = collect_dataset(
        ENV_ID, [{}], behaviours, trajectories // components, seed=seed, policy=policy_name, policy_kwargs=policy_kwargs
    )
    collect_seconds = time.perf_counter() - start
    model = MISGPOMDP(
        policy_name, ENV_ID, sources=sources, estimator="PDCV", adaptive_batch=False, batch_episodes=10,
        optimizer="sgd", learning_rate=1e-6,
        policy_kwargs={**policy_kwargs, "theta_init": list(center)} if policy == "linear" else policy_kwargs, seed=seed,
    )  # fmt: skip
    if policy == "mlp":
        model.set_policy_params(center)

    class Stamps(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.marks: list[tuple[str, float]] = []

        def _on_rollout_start(self) -> None:
            self.marks.append(("start", time.perf_counter()))

        def _on_rollout_end(self) -> None:
            self.marks.append(("end", time.perf_counter()))

        def _on_step(self) -> bool:
            return True

    stamps = Stamps()
    model.learn(10 * 200 * iterations, callback=stamps)
    finished = time.perf_counter()
    starts = [t for kind, t in stamps.marks if kind == "start"] + [finished]
    ends = [t for kind, t in stamps.marks if kind == "end"]
    rollouts = [end - begin for begin, end in zip(starts, ends, strict=False)]
    updates = [nxt - end for end, nxt in zip(ends, starts[1:], strict=False)]
    buffer = model.trajectory_buffer
    assert buffer is not None
    return {
        "policy": policy,
        "gradient coordinates": int(model.get_policy_params().size),
        "form": _form(model),
        "stored trajectories": len(buffer),
        "stored steps": int(buffer.mask.sum()),
        "source mean length": float(sources.mask.sum(axis=1).mean()),
        "distillation mse": fit_loss,
        "collect seconds": collect_seconds,
        "iterations": len(updates),
        "iteration seconds": statistics.median(r + u for r, u in zip(rollouts, updates, strict=False)),
        "rollout seconds": statistics.median(rollouts),
        "update seconds": statistics.median(updates),
        "peak MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=["mlp", "linear", "both"], default="both")
    parser.add_argument("--trajectories", type=int, default=2000, help="stored source trajectories (default 2000)")
    parser.add_argument("--iterations", type=int, default=5, help="PDCV iterations timed (default 5)")
    parser.add_argument("--net-arch", type=int, nargs="+", default=[64, 64], help="MLP hidden layers (default 64 64)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.policy, args.trajectories, args.iterations, args.net_arch, args.seed)))
        return
    results = []
    for policy in ["mlp", "linear"] if args.policy == "both" else [args.policy]:
        command = [sys.executable, __file__, "--child", "--policy", policy, "--trajectories", str(args.trajectories)]
        command += ["--iterations", str(args.iterations), "--seed", str(args.seed), "--net-arch", *map(str, args.net_arch)]
        output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        results.append(json.loads(output.strip().splitlines()[-1]))
    keys = [k for k in results[0] if k != "policy"]
    print(f"PDCV on {ENV_ID}, MLP {args.net_arch} (tanh) vs linear; medians over the timed iterations")
    print("| | " + " | ".join(r["policy"] for r in results) + " |")
    print("|---" * (len(results) + 1) + "|")
    for key in keys:
        cells = [f"{r[key]:.3g}" if isinstance(r[key], float) else str(r[key]) for r in results]
        print(f"| {key} | " + " | ".join(cells) + " |")
    if len(results) == 2:
        for key in ("iteration seconds", "update seconds", "peak MB"):
            print(f"ratio MLP / linear, {key}: {results[0][key] / results[1][key]:.2f}")


if __name__ == "__main__":
    main()
