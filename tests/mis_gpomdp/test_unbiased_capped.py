"""
The cap on the stored data keeps every estimator unbiased, inside ``learn()`` too, and a data-dependent eviction
rule would not.

- Fixed data (:mod:`mis_gpomdp.transfer_problems`): each replication stores sources, past target batches at other
  parameters and a current batch in a capped buffer, through the same incremental cache updates a learner uses; the
  cap evicts past batches (oldest first) and, for the smaller caps, source components. LQG is checked against its
  closed-form gradient, minigolf and cart-pole (episodes that end early) against the independent on-policy
  reference on the same target batch.
- Inside ``learn()`` (cart-pole): a learner with ``max_trajectories`` and ESS-driven batch sizes (between ``n_min``
  and ``ess_min``, chosen from the weights of the data it holds) collects batches at a fixed policy (step size 0);
  each replication's value is its PDCV estimate averaged over the iterations after the cap started evicting, and
  the replications' mean is compared with the on-policy gradient of many raw gymnasium episodes.
- A rule that reads the components' own trajectories (keep the sources with the largest weight mass) biases the
  estimates and the mean weight, whose expectation is exactly 1; keeping them by age does not.

Detectable relative bias (4 s.e. over the norm of the true gradient, largest coordinate; measured with the tests'
seeds): fixed data, see :data:`DETECTABLE` (asserted); PDCV inside ``learn()`` 0.18 in the default suite and 0.08
in the slow one (asserted: at most 0.25 / 0.10). Each check rejects known-biased variants: source components that
claim a behaviour std 1.2 to 2.5 times the one that drew their actions (wrong weights), control variates fitted
in-sample, the weight-mass eviction rule, and inside ``learn()`` the PDCV estimate of a learner whose policy std is
20% larger than the one that drew its batches.
"""

import dataclasses
import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from mis_gpomdp.monte_carlo import Verdict, check
from mis_gpomdp.raw_rollouts import SIGMA, Episodes, component, identity_features, reference_gradient, rollouts, to_dataset
from mis_gpomdp.transfer_problems import CARTPOLE, LQG, MINIGOLF, Replications, Scenario, TransferProblem
from sb3_mistransfer import MISGPOMDP, collect_dataset
from sb3_mistransfer.common.distributions import linear_density
from sb3_mistransfer.estimators import weights_from_log

TRANSFER = ["IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV"]
UNBIASED: dict[str, dict[str, Any]] = {name: {"estimator": name} for name in TRANSFER}


def wrong_std(name: str, factor: float) -> dict[str, Any]:
    """Source components that claim a behaviour std ``factor`` times the one that drew their actions."""
    return {"estimator": name, "source_std": factor * SIGMA}


def insample(name: str) -> dict[str, Any]:
    """Control variates fitted on the data they are applied to."""
    return {"estimator": name, "cv_fit": "insample"}


# Per problem, a variant with a known bias for every estimator. Control variates absorb much of the wrong-weight
# bias on LQG and cart-pole (there the in-sample fit is the biased variant); a 2.5-fold std makes cart-pole's long
# own-component weights degenerate (IS and PD-IS get 20% there, 60% on minigolf).
_LQG_BIASED = {
    **{name: wrong_std(name, 2.5) for name in ("IS", "PD-IS", "MIS", "PD-MIS")},
    **{name: insample(name) for name in ("CV", "PDCV")},
}
BIASED: dict[str, dict[str, dict[str, Any]]] = {
    "lqg-components": _LQG_BIASED,
    "lqg-trajectories": _LQG_BIASED,
    "minigolf": {
        **{name: wrong_std(name, 1.6) for name in ("IS", "PD-IS")},
        **{name: wrong_std(name, 2.5) for name in ("MIS", "PD-MIS", "CV", "PDCV")},
    },
    "cartpole": {
        **{name: wrong_std(name, 1.2) for name in ("IS", "PD-IS")},
        **{name: wrong_std(name, 2.5) for name in ("MIS", "PD-MIS")},
        **{name: insample(name) for name in ("CV", "PDCV")},
    },
}


def _nearby(theta: list[float], scale: float) -> list[list[float]]:
    rng = np.random.default_rng(0)
    return [list(np.asarray(theta) + scale * rng.standard_normal(len(theta))) for _ in range(3)]


#: name -> (scenario with past target batches, cap, origins of the components kept, replications, seed)
PROBLEMS: dict[str, tuple[Scenario, dict[str, int], list[str], int, int]] = {
    # past batches -0.22, -0.26, -0.34 go; the sources and the newest past batch stay
    "lqg-components": (
        dataclasses.replace(LQG, past_thetas=[[-0.22], [-0.26], [-0.34], [-0.38]]),
        {"max_components": 6},
        ["source"] * 4 + ["target"] * 2,
        400,
        10,
    ),
    # every past batch and the two oldest sources go
    "lqg-trajectories": (
        dataclasses.replace(LQG, past_thetas=[[-0.22], [-0.26], [-0.34], [-0.38]]),
        {"max_trajectories": 15},
        ["source"] * 2 + ["target"],
        400,
        11,
    ),
    # 4 sources, 3 past batches, the current batch: the newest past batch stays
    "minigolf": (
        dataclasses.replace(MINIGOLF, past_thetas=_nearby(MINIGOLF.theta, 0.05)),
        {"max_components": 6},
        ["source"] * 4 + ["target"] * 2,
        200,
        12,
    ),
    # cart-pole (5 episodes per source, 10 per batch) loses every past batch and its oldest source
    "cartpole": (
        dataclasses.replace(CARTPOLE, past_thetas=_nearby(CARTPOLE.theta, 0.05)),
        {"max_trajectories": 25},
        ["source"] * 3 + ["target"],
        200,
        13,
    ),
}
SLOW_PROBLEMS = ("lqg-components", "cartpole")
#: stated power, asserted: problem -> estimator -> detectable relative bias (measured with the seeds above: LQG
#: with the component cap IS 0.81, PD-IS 0.45, MIS 0.32, PD-MIS 0.24, CV 0.23, PDCV 0.17; with the trajectory cap
#: 1.20, 0.55, 0.42, 0.33, 0.26, 0.20; minigolf 0.94, 0.40, 0.39, 0.30, 0.23, 0.22; cart-pole 0.30, 0.12, 0.22,
#: 0.10, 0.09, 0.07; here rounded up to the next 0.05)
DETECTABLE: dict[str, dict[str, float]] = {
    "lqg-components": {"IS": 0.85, "PD-IS": 0.5, "MIS": 0.35, "PD-MIS": 0.25, "CV": 0.25, "PDCV": 0.2},
    "lqg-trajectories": {"IS": 1.25, "PD-IS": 0.6, "MIS": 0.45, "PD-MIS": 0.35, "CV": 0.3, "PDCV": 0.25},
    "minigolf": {"IS": 0.95, "PD-IS": 0.45, "MIS": 0.4, "PD-MIS": 0.3, "CV": 0.25, "PDCV": 0.25},
    "cartpole": {"IS": 0.35, "PD-IS": 0.15, "MIS": 0.25, "PD-MIS": 0.1, "CV": 0.1, "PDCV": 0.1},
}

_CAPPED: dict[str, tuple[Replications, list[str], bool]] = {}


def exact_lqg_gradient() -> float:
    env = gym.make(LQG.env_id, **LQG.target_task).unwrapped
    return float(env.return_gradient(LQG.theta[0], SIGMA, horizon=LQG.horizon, gamma=0.99))  # type: ignore[attr-defined]


def capped(name: str) -> tuple[Replications, list[str], bool]:
    """Replications of one capped problem, the origins of the last buffer's components, whether episodes ended early."""
    if name not in _CAPPED:
        scenario, cap, _, n_reps, seed = PROBLEMS[name]
        problem = TransferProblem(scenario, **cap)
        variants = {**UNBIASED, **{f"{label}-biased": v for label, v in BIASED[name].items()}}
        data = problem.replicate(variants, n_reps, seed)
        buffer = problem.model().trajectory_buffer
        assert buffer is not None
        _CAPPED[name] = (data, [c.meta.origin for c in buffer.components], bool(np.any(buffer.lengths < scenario.horizon)))
    return _CAPPED[name]


def capped_verdict(name: str, label: str) -> Verdict:
    data = capped(name)[0]
    if name.startswith("lqg"):
        return check(data.estimates[label], exact_lqg_gradient())
    return check(data.estimates[label], data.gradient, data.reference)


def _check_capped(name: str) -> None:
    scenario, cap, expected_origins, _, _ = PROBLEMS[name]
    _, origins, ended_early = capped(name)
    assert origins == expected_origins, f"{name} under {cap} kept {origins}"
    assert ended_early == (scenario.env_id != LQG.env_id)
    for label in TRANSFER:
        result = capped_verdict(name, label)
        assert result.unbiased, result.describe(f"{name} {label} under {cap}")
        assert result.detectable <= DETECTABLE[name][label], result.describe(f"{name} {label}: less power than stated")
    for label, settings in BIASED[name].items():
        result = capped_verdict(name, f"{label}-biased")
        assert not result.unbiased, result.describe(f"{name} {label} {settings} should be rejected")


@pytest.mark.parametrize("name", [n for n in PROBLEMS if n not in SLOW_PROBLEMS])
def test_capped_estimators_are_unbiased(name: str) -> None:
    _check_capped(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", SLOW_PROBLEMS)
def test_capped_estimators_are_unbiased_slow(name: str) -> None:
    _check_capped(name)


# -- what a data-dependent rule would do -------------------------------------------------------------------------

TWINS = dataclasses.replace(LQG, source_tasks=LQG.source_tasks[:1], source_thetas=[[-0.2]] * 6)
TWIN_ESTIMATORS = ("MIS", "PD-MIS", "CV", "PDCV")


def kept_three(rule: str, n_reps: int, seed: int) -> dict[str, np.ndarray]:
    """
    Six source components with the same task and gain (their metadata cannot tell them apart) and a current batch;
    estimates after keeping three of the sources, by ``rule`` ("age": the cap's, or "weight mass").
    """
    problem = TransferProblem(TWINS)
    model = problem.model()
    family = linear_density({}, 1, 1)
    theta = np.asarray(TWINS.theta)
    rng = np.random.default_rng(seed)
    out: dict[str, list[float]] = {name: [] for name in (*TWIN_ESTIMATORS, "mean weight")}
    for _ in range(n_reps):
        parts, _ = problem.draw(rng)
        dataset = to_dataset([(e, component(env, th, origin, "identity", TWINS.horizon)) for e, env, th, origin in parts])
        if rule == "age":
            problem.buffer_kwargs = {"max_components": 4}
            buffer = problem.buffer(dataset)
        else:
            problem.buffer_kwargs = {}
            buffer = problem.buffer(dataset)
            weights = weights_from_log(buffer.log_mis_weights(family, theta))[:, -1]
            mass = np.bincount(buffer.component, weights=weights)[:6]
            buffer.evict(np.argsort(mass)[:3].tolist())  # the three sources with the least weight mass
        model.trajectory_buffer = buffer
        for name in TWIN_ESTIMATORS:
            model.estimator = name
            out[name].append(float(model.estimate_gradient()[0]))
        out["mean weight"].append(float(weights_from_log(buffer.log_mis_weights(family, theta))[:, -1].mean()))
    return {name: np.array(values) for name, values in out.items()}


@pytest.mark.slow  # a 20 s power check of a rule nothing uses; the default suite checks the cap's unbiasedness above
def test_evicting_by_age_is_unbiased_and_by_weight_mass_is_not() -> None:
    """
    Keeping three of six indistinguishable sources by age is unbiased; by weight mass (a rule that reads their
    trajectories) it biases MIS and PD-MIS and the mean weight. Control variates absorb this particular bias, which
    is why the mean weight is part of the check. Detectable relative bias (400 replications, seed 20): MIS 0.63,
    PD-MIS 0.40, CV 0.38, PDCV 0.28; mean weight 0.022 (its expectation is 1). By weight mass: MIS z = 6.3, PD-MIS
    8.5, mean weight 1.12 (z = 24); CV and PDCV |z| < 1.
    """
    by_age, by_mass = kept_three("age", 400, seed=20), kept_three("weight mass", 400, seed=20)
    exact = exact_lqg_gradient()
    for name, values in by_age.items():
        result = check(values, 1.0 if name == "mean weight" else exact)
        assert result.unbiased, result.describe(f"{name} after evicting by age")
    assert not check(by_mass["mean weight"], 1.0).unbiased
    assert not check(by_mass["MIS"], exact).unbiased
    assert not check(by_mass["PD-MIS"], exact).unbiased


# -- inside learn(): ESS-driven batches and the cap ----------------------------------------------------------------

LEARN_ENV = CARTPOLE
LEARN_SOURCE_TASKS = [{**task, "max_episode_steps": CARTPOLE.horizon} for task in CARTPOLE.source_tasks]
#: (replications, iterations, reference episodes, seed), default and slow suite
LEARN_SIZES = {False: (25, 7, 1500, 0), True: (120, 7, 6000, 1000)}
LEARN_SETTINGS: dict[str, Any] = {"estimator": "PDCV", "learning_rate": 0.0, "n_min": 2, "ess_min": 28, "max_trajectories": 30}
#: iterations before the cap evicts (20 source episodes, at least 2 per batch): not averaged
LEARN_WARMUP = 2
LEARN_DETECTABLE = {False: 0.25, True: 0.10}


class EstimatesAtRolloutEnd(BaseCallback):
    """
    After every batch (before its update): the learner's estimate, that of a learner whose policy std is 20% off
    (on the same buffer: a known-biased variant), the batch size and the buffer's composition; stops after
    ``iterations`` batches.
    """

    def __init__(self, iterations: int, shadow: MISGPOMDP) -> None:
        super().__init__()
        self.iterations, self.shadow = iterations, shadow
        self.estimates: list[np.ndarray] = []
        self.wrong_std: list[np.ndarray] = []
        self.batch_sizes: list[int] = []
        self.evicted: list[int] = []

    def _on_rollout_end(self) -> None:
        model: Any = self.model
        self.estimates.append(model.estimate_gradient())
        self.shadow.trajectory_buffer = model.trajectory_buffer
        self.wrong_std.append(self.shadow.estimate_gradient())
        self.batch_sizes.append(model.batch_size_episodes)
        self.evicted.append(model.trajectory_buffer.n_evicted_trajectories)

    def _on_step(self) -> bool:
        return len(self.estimates) < self.iterations


def learned_estimates(slow: bool) -> dict[str, Any]:
    """Per replication: the mean PDCV estimate (and the wrong-std variant's) over the iterations after the warm-up."""
    n_reps, iterations, _, seed = LEARN_SIZES[slow]
    theta = LEARN_ENV.theta
    values, wrong, sizes, evicted = [], [], [], []
    for r in range(n_reps):
        sources = collect_dataset(
            LEARN_ENV.env_id, LEARN_SOURCE_TASKS, CARTPOLE.source_thetas, episodes_per_pair=5, seed=10_000 + seed + r
        )
        env = gym.make(LEARN_ENV.env_id, max_episode_steps=LEARN_ENV.horizon)
        model = MISGPOMDP(env, sources=sources, policy_kwargs={"theta_init": theta}, seed=seed + r, **LEARN_SETTINGS)
        shadow = MISGPOMDP(
            gym.make(LEARN_ENV.env_id, max_episode_steps=LEARN_ENV.horizon),
            estimator="PDCV",
            policy_kwargs={"theta_init": theta, "log_std_init": math.log(1.2 * SIGMA)},
            seed=0,
        )
        recorder = EstimatesAtRolloutEnd(iterations, shadow)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "the cap")
            model.learn(10**7, callback=recorder)
        values.append(np.mean(recorder.estimates[LEARN_WARMUP:], axis=0))
        wrong.append(np.mean(recorder.wrong_std[LEARN_WARMUP:], axis=0))
        sizes += recorder.batch_sizes[LEARN_WARMUP:]
        evicted.append(recorder.evicted[LEARN_WARMUP])
    return {"values": np.array(values), "wrong_std": np.array(wrong), "batch_sizes": sizes, "evicted": evicted}


def raw_reference(n_episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The on-policy gradient of ``n_episodes`` raw cart-pole episodes: its estimates per batch of 10 episodes."""
    env = gym.make(LEARN_ENV.env_id, max_episode_steps=LEARN_ENV.horizon)
    episodes = rollouts(
        env, np.asarray(LEARN_ENV.theta), n_episodes, LEARN_ENV.horizon, np.random.default_rng(seed), identity_features
    )
    batches = [
        Episodes(*(getattr(episodes, f.name)[k : k + 10] for f in dataclasses.fields(Episodes)))
        for k in range(0, n_episodes, 10)
    ]
    per_batch = np.array([reference_gradient(batch, 0.99) for batch in batches])
    return per_batch.mean(axis=0), per_batch.std(axis=0, ddof=1) / np.sqrt(len(batches))


def learn_verdict(values: np.ndarray, reference: np.ndarray, reference_se: np.ndarray) -> Verdict:
    """Unpaired: the estimates' mean against the reference's, with both standard errors."""
    se = np.sqrt(values.std(axis=0, ddof=1) ** 2 / values.shape[0] + reference_se**2)
    z = (values.mean(axis=0) - reference) / se
    return Verdict(z, float(4.0 * se.max() / np.linalg.norm(reference)), values.mean(axis=0), reference)


def _check_learn(slow: bool) -> None:
    _, _, n_reference, seed = LEARN_SIZES[slow]
    learned = learned_estimates(slow)
    reference, reference_se = raw_reference(n_reference, seed + 1)
    # the cap was evicting, and the ESS rule chose the batch sizes (not always n_min)
    assert min(learned["evicted"]) > 0
    assert len(set(learned["batch_sizes"])) > 3, learned["batch_sizes"]
    result = learn_verdict(learned["values"], reference, reference_se)
    assert result.unbiased, result.describe("PDCV in learn() with the cap")
    assert result.detectable <= LEARN_DETECTABLE[slow], result.describe("PDCV in learn(): less power than stated")
    wrong = learn_verdict(learned["wrong_std"], reference, reference_se)
    assert not wrong.unbiased, wrong.describe("PDCV in learn() with a wrong policy std should be rejected")


def test_pdcv_inside_learn_with_the_cap_and_ess_batches_is_unbiased() -> None:
    """Detectable relative bias 0.18 (25 runs of 7 iterations, 1500 reference episodes)."""
    _check_learn(slow=False)


@pytest.mark.slow
def test_pdcv_inside_learn_with_the_cap_and_ess_batches_is_unbiased_at_10_percent() -> None:
    """Detectable relative bias 0.08 (120 runs of 7 iterations, 6000 reference episodes)."""
    _check_learn(slow=True)
