"""
The cap on the stored data keeps every estimator unbiased, and a data-dependent eviction rule would not.

Each replication draws sources, past target batches at other gains and a current batch, and stores them in a
capped buffer: the cap evicts past batches (oldest first) and, for the smaller caps, source components, through
the same incremental cache updates a learner uses. Tolerances are 4 standard errors of the replication mean (fixed
seeds), as in ``test_unbiased``.

The last two tests show what the Monte-Carlo check can detect. With six source components that share their
metadata (task and behaviour gain), keeping the three with the largest share of the weight mass -- a rule that
reads the components' own trajectories -- biases MIS and PD-MIS (measured: z = 5.7 and 7.5 over 400 replications)
and the mean weight, whose expectation is exactly 1 (z = 20, mean 1.105); keeping three by age is unbiased
(|z| <= 2.3 here, |z| < 1.7 over 3000 more replications). Control variates absorb this particular bias (CV / PDCV:
|z| < 2.5), which is why the mean weight is part of the check.
"""

import warnings
from typing import Any

import numpy as np
import pytest

from mis_gpomdp.terminating_setup import CARTPOLE, MINIGOLF, Scenario, TerminatingProblem, simulate
from mis_gpomdp.unbiased_setup import HORIZON, THETA, Problem
from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.dataset import TrajectoryDataset
from sb3_mistransfer.estimators import weights_from_log

N_REPS = 400
TRANSFER = ["IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV"]
PAST_THETAS = [-0.22, -0.26, -0.34, -0.38]


def z_score(values: np.ndarray, expected: float) -> float:
    return float((values.mean() - expected) / (values.std(ddof=1) / np.sqrt(values.shape[0])))


def concatenate(parts: list[dict[str, np.ndarray]], components: list) -> TrajectoryDataset:
    sizes = [p["rew"].shape[0] for p in parts]
    n = sum(sizes)
    return TrajectoryDataset(
        *(np.concatenate([p[key] for p in parts]) for key in ("obs", "act", "rew", "nxt")),
        np.full(n, HORIZON), np.zeros(n, dtype=bool), np.ones(n, dtype=bool),
        np.repeat(np.arange(len(parts)), sizes), components,
    )  # fmt: skip


class CappedProblem(Problem):
    """Sources (2 tasks x 2 gains), four past target batches at other gains, the current batch at THETA."""

    def dataset(self, rng: np.random.Generator) -> TrajectoryDataset:
        plan = [(env, theta, "source") for env in self.source_envs for theta in (-0.2, -0.4)]
        plan += [(self.target_env, theta, "target") for theta in [*PAST_THETAS, THETA]]
        parts = [self._episodes(env, theta, 5, rng) for env, theta, _ in plan]
        return concatenate(parts, [self._component(env, theta, origin) for env, theta, origin in plan])

    def capped_buffer(self, dataset: TrajectoryDataset, **cap: int) -> TrajectoryBuffer:
        u = self.target_env.unwrapped
        buffer = TrajectoryBuffer(
            HORIZON, 1, 1, 0.99, self.target_key, u.transition_model, lambda c: self.models[c.task_key], u.reward_fn,
            **cap,
        )  # fmt: skip
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "the cap")
            buffer.add_dataset(dataset)
        return buffer

    def capped_gradients(self, n_reps: int, seed: int, **cap: int) -> tuple[dict[str, np.ndarray], list[str]]:
        rng = np.random.default_rng(seed)
        out: dict[str, list[float]] = {name: [] for name in TRANSFER}
        for _ in range(n_reps):
            self.model.trajectory_buffer = buffer = self.capped_buffer(self.dataset(rng), **cap)
            for name in TRANSFER:
                self.model.estimator = name
                out[name].append(float(self.model.estimate_gradient()[0]))
        kept = [f"{c.meta.origin} {c.params[0]:+.2f}" for c in buffer.components]
        return {name: np.array(values) for name, values in out.items()}, kept


@pytest.fixture(scope="module")
def problem() -> CappedProblem:
    return CappedProblem()


@pytest.mark.parametrize(
    ("cap", "expected_kept"),
    [
        # past batches -0.22, -0.26, -0.34 go; the sources and the newest past batch stay
        ({"max_components": 6}, ["source"] * 4 + ["target -0.38", "target -0.30"]),
        # every past batch and the two oldest sources go
        ({"max_trajectories": 15}, ["source"] * 2 + ["target -0.30"]),
    ],
)
def test_capped_estimators_are_unbiased(problem: CappedProblem, cap: dict[str, int], expected_kept: list[str]) -> None:
    gradients, kept = problem.capped_gradients(N_REPS, seed=10, **cap)
    assert [k if k.startswith("target") else "source" for k in kept] == expected_kept
    for name, values in gradients.items():
        z = z_score(values, problem.exact_gradient)
        assert abs(z) < 4.0, f"{name} under {cap}: mean {values.mean():.3f} vs exact {problem.exact_gradient:.3f} (z={z:.2f})"


# -- what a data-dependent rule would do -------------------------------------------------------------------------


class TwinSources(CappedProblem):
    """Six source components with the same task and gain (metadata cannot tell them apart) and a current batch."""

    def dataset(self, rng: np.random.Generator) -> TrajectoryDataset:
        plan = [(self.source_envs[0], -0.2, "source")] * 6 + [(self.target_env, THETA, "target")]
        parts = [self._episodes(env, theta, 5, rng) for env, theta, _ in plan]
        return concatenate(parts, [self._component(env, theta, origin) for env, theta, origin in plan])

    def kept_three(self, rule: str, n_reps: int, seed: int) -> dict[str, np.ndarray]:
        """Estimates after keeping three of the six sources, by ``rule`` ("age" or "weight mass")."""
        rng = np.random.default_rng(seed)
        theta = np.array([THETA])
        out: dict[str, list[float]] = {name: [] for name in ("MIS", "PD-MIS", "CV", "PDCV", "mean weight")}
        for _ in range(n_reps):
            dataset = self.dataset(rng)
            if rule == "age":
                buffer = self.capped_buffer(dataset, max_components=4)
            else:
                buffer = self.capped_buffer(dataset)
                weights = weights_from_log(buffer.log_mis_weights(self.family, theta))[:, -1]
                mass = np.bincount(buffer.component, weights=weights)[:6]
                buffer.evict(np.argsort(mass)[:3].tolist())  # the three sources with the least weight mass
            self.model.trajectory_buffer = buffer
            for name in ("MIS", "PD-MIS", "CV", "PDCV"):
                self.model.estimator = name
                out[name].append(float(self.model.estimate_gradient()[0]))
            out["mean weight"].append(float(weights_from_log(buffer.log_mis_weights(self.family, theta))[:, -1].mean()))
        return {name: np.array(values) for name, values in out.items()}


@pytest.fixture(scope="module")
def twins() -> TwinSources:
    return TwinSources()


def test_evicting_by_age_is_unbiased(twins: TwinSources) -> None:
    estimates = twins.kept_three("age", N_REPS, seed=20)
    for name, values in estimates.items():
        expected = 1.0 if name == "mean weight" else twins.exact_gradient
        z = z_score(values, expected)
        assert abs(z) < 4.0, f"{name} after evicting by age: mean {values.mean():.4f} vs {expected:.4f} (z={z:.2f})"


def test_evicting_by_weight_mass_is_visibly_biased(twins: TwinSources) -> None:
    # The check above has the power to see a selection bias: the same test fails for the weight-mass rule.
    estimates = twins.kept_three("weight mass", N_REPS, seed=20)
    assert z_score(estimates["mean weight"], 1.0) > 8.0
    assert z_score(estimates["MIS"], twins.exact_gradient) > 4.0
    assert z_score(estimates["PD-MIS"], twins.exact_gradient) > 4.0


# -- episodes that end early --------------------------------------------------------------------------------------


class CappedTerminatingProblem(TerminatingProblem):
    """The terminating scenarios with three past target batches at nearby parameters between sources and target."""

    def __init__(self, scenario: Scenario, past_thetas: list[list[float]], **cap: int) -> None:
        super().__init__(scenario)
        self.past_thetas = past_thetas
        self.model.max_trajectories = cap.get("max_trajectories")
        self.model.max_components = cap.get("max_components")

    def dataset(self, rng: np.random.Generator, with_sources: bool = True) -> TrajectoryDataset:
        s = self.scenario
        base = super().dataset(rng, with_sources)
        parts, components = [], []
        for theta in self.past_thetas:
            parts.append(simulate(self.target_env, self.family, np.asarray(theta), s.target_episodes, s.horizon, rng))
            components.append(self._component(self.target_env, theta, "target"))
        sizes = [p["lengths"].shape[0] for p in parts]
        keys = ("observations", "actions", "rewards", "next_observations", "lengths", "terminated", "truncated")
        past = TrajectoryDataset(
            **{key: np.concatenate([p[key] for p in parts]) for key in keys},
            component=np.repeat(np.arange(len(parts)), sizes),
            components=components,
        )
        n_sources = base.n_components - 1
        return base.select_components(range(n_sources)).merge(past, base.select_components([n_sources]))

    def replicate(self, variants: dict[str, dict[str, Any]], n_reps: int, seed: int) -> dict[str, np.ndarray]:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "the cap")
            return super().replicate(variants, n_reps, seed)


def nearby(theta: list[float], scale: float) -> list[list[float]]:
    rng = np.random.default_rng(0)
    return [list(np.asarray(theta) + scale * rng.standard_normal(len(theta))) for _ in range(3)]


# 4 sources, 3 past batches, the current batch. Minigolf keeps the newest past batch (the two others were
# subtracted from its control-variate group); cart-pole (5 episodes per source, 10 per batch) loses every past
# batch and its oldest source. Cart-pole's simulation is slower: 17 s, so it runs with the slow tests.
TERMINATING = {
    "minigolf": (MINIGOLF, nearby(MINIGOLF.theta, 0.05), {"max_components": 6}, ["source"] * 4 + ["target"] * 2),
    "cartpole": (CARTPOLE, nearby(CARTPOLE.theta, 0.05), {"max_trajectories": 25}, ["source"] * 3 + ["target"]),
}
TERMINATING_VARIANTS = {name: {"estimator": name} for name in ["REINFORCE", *TRANSFER]}


@pytest.mark.parametrize("scenario", ["minigolf", pytest.param("cartpole", marks=pytest.mark.slow)])
def test_capped_estimators_agree_with_reinforce_on_terminating_envs(scenario: str) -> None:
    base, past, cap, expected_origins = TERMINATING[scenario]
    problem = CappedTerminatingProblem(base, past, **cap)
    estimates = problem.replicate(TERMINATING_VARIANTS, 300, seed=0)
    buffer = problem.model.trajectory_buffer
    assert [c.meta.origin for c in buffer.components] == expected_origins
    assert np.any(buffer.lengths < base.horizon)  # episodes ended early
    reference = estimates["REINFORCE"]
    for label in TRANSFER:
        difference = estimates[label] - reference
        z = difference.mean(axis=0) / (difference.std(axis=0, ddof=1) / np.sqrt(difference.shape[0]))
        assert np.all(np.abs(z) < 4.0), f"{scenario} {label} under {cap}: paired z {z}"
