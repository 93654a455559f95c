"""
The paper's experiments as data: every scenario names its target task, its source recipes, its learners (variants)
and the figure panels, with the paper's settings (Section 6, Appendix D, Table 1) and the fair controls.

Fair controls, present in every scenario where they differ from the paper's curves:

- the paper's no-transfer baseline, GPOMDP with a fixed batch of 10 episodes;
- GPOMDP with a batch of ``n_min`` episodes, i.e. as many gradient steps per target episode as the adaptive MIS
  learners take once their ESS is met (they then collect ``n_min`` episodes per iteration);
- sample reuse (SR): the same MIS learner without source data (only its own past batches are reused);
- for the LQR, the exact-gradient ascent curve at the same step size (closed-form gradient of the finite-horizon
  return), one step per ``n_min`` and per 10 target episodes, drawn as a reference line.

Scenarios and variants are frozen dataclasses; edit the lists below to add or remove curves. A model-estimation
variant whose estimator this version does not provide is reported as unavailable and skipped by the runner.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from sb3_mistransfer.estimators.table import is_on_policy_estimator
from sb3_mistransfer.experiments.sources import FixedTasks, GPOMDPIterates, SampledTasks, SourceRecipe


class ScenarioError(ValueError):
    """A scenario cannot be run or reported as asked (misconfigured variant, folder of another configuration)."""


@dataclass(frozen=True)
class Variant:
    """
    One curve of a figure.

    :param key: file-safe identifier (folder name of its runs)
    :param label: legend label
    :param role: ``"paper"`` (a curve of the paper's figure), ``"control"`` (a fair control) or ``"reference"``
    :param kind: ``"learner"`` (a MISGPOMDP run per seed) or ``"exact-gradient"`` (closed-form LQR ascent, one run)
    :param estimator: MISGPOMDP estimator
    :param params: MISGPOMDP keyword arguments, on top of the scenario's ``learner_defaults``
    :param sources: key of the scenario's source recipe, or None (no source data)
    :param env_kwargs: target ``gym.make`` kwargs on top of the scenario's
    :param group: grouping label (the estimator family in the step-size sweep)
    :param note: one line on what the curve is
    """

    key: str
    label: str
    role: str = "paper"
    kind: str = "learner"
    estimator: str = "PDCV"
    params: Mapping[str, Any] = field(default_factory=dict)
    sources: str | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    group: str = ""
    note: str = ""

    def __post_init__(self) -> None:
        if not self.key or any(c in self.key for c in "/\\ ") or self.key.startswith("."):
            raise ValueError(f"variant key {self.key!r} must be a non-empty file-safe name")
        if self.role not in ("paper", "control", "reference"):
            raise ValueError(f"variant {self.key}: unknown role {self.role!r}")
        if self.kind not in ("learner", "exact-gradient"):
            raise ValueError(f"variant {self.key}: unknown kind {self.kind!r}")

    @property
    def deterministic(self) -> bool:
        """Whether every seed gives the same curve (then it is run once, as seed 0)."""
        return self.kind == "exact-gradient"


@dataclass(frozen=True)
class Panel:
    """
    One subplot: a CSV column against target episodes (or iterations).

    :param column: CSV column
    :param ylabel: axis label
    :param x: ``"episodes"`` (target episodes) or ``"iteration"``
    :param log: logarithmic y-axis
    :param smooth: if > 0, a per-batch column is drawn as the episode-weighted mean of the batches started within
        the last ``smooth`` x budget target episodes (the label says so)
    """

    column: str
    ylabel: str
    x: str = "episodes"
    log: bool = False
    smooth: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """
    A named experiment: the target task, the source recipes, the variants and how to draw and summarise them.

    :param name: CLI name
    :param title: one-line title
    :param figure: the paper figure it reproduces
    :param description: what it shows and how it differs from the paper
    :param env_id: target gymnasium id
    :param env_kwargs: target task kwargs
    :param learner_defaults: MISGPOMDP kwargs shared by the learners (a variant's ``params`` override them)
    :param sources: source recipes by key
    :param variants: the curves
    :param budget: target episodes per run
    :param seeds: number of seeds by default
    :param panels: figure panels
    :param headline: CSV column of the headline table
    :param higher_is_better: direction of the headline metric
    :param checkpoints: fractions of the budget at which the tables report the headline metric
    :param kind: ``"curves"`` or ``"step-sizes"`` (final value against the step size)
    :param seconds_per_seed: measured CPU time of one seed (its sources and every runnable variant at the default
        budget, one worker); ``list`` extrapolates the scenario's time from it
    :param evaluation_episodes: if > 0, the final policy of every learner is evaluated on this many fresh episodes
        (column ``eval_return`` of the last row)
    :param evaluation_every: if > 0 (with ``evaluation_episodes``), the current policy is also evaluated on fresh
        episodes at every multiple of this many target episodes up to the budget (not counted in it): the learning
        curve of the transfer metrics
    :param curve: CSV column the transfer metrics are computed from (``""``: the headline)
    :param thresholds: bands of the time-to-threshold metric: ``curve`` below (lower is better) or above each
    :param jumpstart_episodes: target episodes after which the jumpstart metric is read
    """

    name: str
    title: str
    figure: str
    description: str
    env_id: str
    variants: tuple[Variant, ...]
    budget: int
    seeds: int
    panels: tuple[Panel, ...]
    headline: str
    higher_is_better: bool
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    learner_defaults: Mapping[str, Any] = field(default_factory=dict)
    sources: Mapping[str, SourceRecipe] = field(default_factory=dict)
    checkpoints: tuple[float, ...] = (0.2, 0.5, 1.0)
    kind: str = "curves"
    seconds_per_seed: float | None = None
    evaluation_episodes: int = 0
    evaluation_every: int = 0
    curve: str = ""
    thresholds: tuple[float, ...] = ()
    jumpstart_episodes: int = 10

    def __post_init__(self) -> None:
        keys = [v.key for v in self.variants]
        duplicates = sorted({k for k in keys if keys.count(k) > 1})
        if duplicates:
            raise ValueError(f"scenario {self.name}: duplicate variant keys {duplicates}")
        for variant in self.variants:
            if variant.sources is not None and variant.sources not in self.sources:
                raise ValueError(f"scenario {self.name}: variant {variant.key} uses unknown sources {variant.sources!r}")

    def variant(self, key: str) -> Variant:
        """:return: the variant called ``key``."""
        for variant in self.variants:
            if variant.key == key:
                return variant
        raise KeyError(f"scenario {self.name} has no variant {key!r}; variants: {[v.key for v in self.variants]}")

    def learner_params(self, variant: Variant) -> dict[str, Any]:
        """
        :return: the variant's resolved MISGPOMDP keyword arguments (estimator included; ``"policy"``, the policy
            class name, when the scenario's learners are not ``LinearPolicy``: see :meth:`learner`)
        """
        params = {**self.learner_defaults, **variant.params, "estimator": variant.estimator}
        if is_on_policy_estimator(variant.estimator):
            for name in ("n_min", "ess_min", "model_estimator", "model_estimator_kwargs", "source_models"):
                params.pop(name, None)
            params["adaptive_batch"] = False
        return params

    def learner(self, variant: Variant) -> tuple[str, dict[str, Any]]:
        """:return: the variant's policy class name and its other MISGPOMDP keyword arguments"""
        params = self.learner_params(variant)
        return str(params.pop("policy", "LinearPolicy")), params


# -- LQR (1-D LQG of Section 6.1 and Appendix D.1) -------------------------------------------------------------------

LQG_ENV = "mistransfer/LQG1D-v0"
LQR_THETA_0 = -0.1
#: behaviour gains of the sources (theta in {-0.1, ..., -0.8})
LQR_GAINS: tuple[tuple[float, ...], ...] = tuple((round(-0.1 * k, 10),) for k in range(1, 9))
LQR_POLICY = {"theta_init": [LQR_THETA_0]}
LQR_N_MIN = 5
#: the LQR's time-to-threshold bands: |theta - K*| below each (K* = -0.615, theta_0 = -0.1 starts 0.515 away)
LQR_THRESHOLDS = (0.15, 0.10)
LQR_TRANSFER = {
    "policy_kwargs": LQR_POLICY,
    "learning_rate": 1e-5,
    "optimizer": "sgd",
    "adaptive_batch": True,
    "n_min": LQR_N_MIN,
    "ess_min": 20,
}
LQR_PAPER_SOURCES = SampledTasks(LQG_ENV, {"A": (0.6, 1.4), "B": (0.8, 1.2)}, 5, LQR_GAINS, 20)
#: Fig. 4's fixed source sets (A, B)
LQR_SOURCE_SETS: dict[str, tuple[tuple[float, float], ...]] = {
    "close": ((0.92, 0.96), (0.95, 0.93), (0.98, 0.99), (1.02, 1.04), (1.05, 1.08)),
    "distant": ((0.78, 0.85), (0.85, 0.88), (0.9, 0.9), (1.1, 1.15), (1.12, 1.2)),
    "very-distant": ((0.52, 0.6), (0.5, 0.63), (0.55, 0.55), (1.45, 1.4), (1.48, 1.46)),
}


#: a discrete candidate set (A, B) for the LQG, the target first (the paper's LQG experiments use known models;
#: these serve the model-estimator tests and docs)
LQG_CANDIDATES = tuple(
    {"A": a, "B": b}
    for a, b in ((1.0, 1.0), (1.5, 1.0), (0.5, 1.0), (1.2, 0.8), (0.8, 1.2), (1.1, 0.9), (0.9, 1.1), (1.5, 0.5))
)


def _fixed_lqr_sources(pairs: Sequence[tuple[float, float]]) -> FixedTasks:
    return FixedTasks(LQG_ENV, tuple({"A": a, "B": b} for a, b in pairs), LQR_GAINS, 20)


def _gpomdp(batch: int, role: str, **params: Any) -> Variant:
    paper = role == "paper"
    return Variant(
        key=f"gpomdp-{batch}",
        label=f"GPOMDP (batch {batch})",
        role=role,
        estimator="GPOMDP",
        params={"batch_episodes": batch, **params},
        note="the paper's no-transfer baseline" if paper else "no transfer, as many gradient steps as the MIS learners",
    )


def _exact(episodes_per_step: int, learning_rate: float, key: str | None = None) -> Variant:
    return Variant(
        key=key or f"exact-{episodes_per_step}",
        label=f"exact gradient (1 step / {episodes_per_step} episodes)",
        role="reference",
        kind="exact-gradient",
        estimator="exact",
        params={"learning_rate": learning_rate, "episodes_per_step": episodes_per_step},
        note="closed-form gradient ascent at the same step size",
    )


def _lqr_transfer_variants() -> tuple[Variant, ...]:
    transfer = [
        Variant(key=name.lower(), label=name, estimator=name, sources="paper") for name in ("PD-IS", "MIS", "PD-MIS", "CV")
    ]
    return (
        *transfer,
        Variant(key="pdcv", label="PDCV", estimator="PDCV", sources="paper"),
        _gpomdp(10, "paper"),
        _gpomdp(LQR_N_MIN, "control"),
        Variant(key="pdcv-sr", label="PDCV sample reuse", role="control", estimator="PDCV", note="no source data"),
        _exact(LQR_N_MIN, 1e-5),
        _exact(10, 1e-5),
    )


LQR_TRANSFER_SCENARIO = Scenario(
    name="lqr-transfer",
    title="LQR transfer: |theta - K*| of every estimator",
    figure="Fig. 1 (left)",
    description=(
        "1-D LQR target A = B = 1 from theta_0 = -0.1; 5 source tasks A ~ U[0.6, 1.4], B ~ U[0.8, 1.2] drawn per seed, "
        "8 behaviour gains -0.1 ... -0.8, 20 episodes per pair; SGD 1e-5, adaptive batches n_min 5, ESS_min 20. "
        "Metric: exact |theta - K*| of the current gain."
    ),
    env_id=LQG_ENV,
    learner_defaults=LQR_TRANSFER,
    sources={"paper": LQR_PAPER_SOURCES},
    variants=_lqr_transfer_variants(),
    budget=500,
    seeds=40,
    panels=(Panel("distance", "|theta - K*|"),),
    headline="distance",
    higher_is_better=False,
    thresholds=LQR_THRESHOLDS,
    seconds_per_seed=17.6,
)

LQR_SAMPLE_REUSE_SCENARIO = Scenario(
    name="lqr-sample-reuse",
    title="LQR sample reuse without sources",
    figure="Fig. 1 (right)",
    description=(
        "Same target, no source data; every learner collects a fixed batch of 10 episodes with SGD 8e-6, so GPOMDP "
        "with batch 10 is also the equal-number-of-steps control (n_min = 10 here)."
    ),
    env_id=LQG_ENV,
    learner_defaults={**LQR_TRANSFER, "learning_rate": 8e-6, "adaptive_batch": False, "batch_episodes": 10},
    variants=(
        Variant(key="pd-is-sr", label="PD-IS sample reuse", estimator="PD-IS"),
        Variant(key="pdcv-sr", label="PDCV sample reuse", estimator="PDCV"),
        Variant(key="pd-mis-sr", label="PD-MIS sample reuse", role="control", estimator="PD-MIS"),
        _gpomdp(10, "paper"),
        _exact(10, 8e-6),
    ),
    budget=500,
    seeds=40,
    panels=(Panel("distance", "|theta - K*|"),),
    headline="distance",
    higher_is_better=False,
    thresholds=LQR_THRESHOLDS,
    seconds_per_seed=5.5,
)

LQR_DIAGNOSTICS_SCENARIO = Scenario(
    name="lqr-diagnostics",
    title="LQR transfer diagnostics: expected return, ESS, episodes per iteration",
    figure="Fig. 3",
    description=(
        "The runs of lqr-transfer (same settings) drawn as the exact expected return J(theta) against target "
        "episodes, and the ESS and the batch size against the iteration."
    ),
    env_id=LQG_ENV,
    learner_defaults=LQR_TRANSFER,
    sources={"paper": LQR_PAPER_SOURCES},
    variants=_lqr_transfer_variants(),
    budget=500,
    seeds=40,
    panels=(
        Panel("expected_return", "expected return J(theta)"),
        Panel("ess", "ESS", x="iteration", log=True),
        Panel("batch_episodes", "episodes per iteration", x="iteration"),
    ),
    headline="expected_return",
    higher_is_better=True,
    seconds_per_seed=17.6,
)

LQR_SOURCE_DISTANCE_SCENARIO = Scenario(
    name="lqr-source-distance",
    title="LQR transfer from close, distant and very distant sources (PDCV)",
    figure="Fig. 4",
    description=(
        "PDCV with three fixed source sets of increasing distance from the target (8 gains x 20 episodes per task, "
        "collected afresh per seed), against sample reuse and the GPOMDP controls."
    ),
    env_id=LQG_ENV,
    learner_defaults=LQR_TRANSFER,
    sources={name: _fixed_lqr_sources(pairs) for name, pairs in LQR_SOURCE_SETS.items()},
    variants=(
        *(
            Variant(key=f"pdcv-{name}", label=f"PDCV, {name.replace('-', ' ')} sources", estimator="PDCV", sources=name)
            for name in LQR_SOURCE_SETS
        ),
        Variant(key="pdcv-sr", label="PDCV sample reuse", estimator="PDCV", note="no source data"),
        _gpomdp(10, "control"),
        _gpomdp(LQR_N_MIN, "control"),
        _exact(LQR_N_MIN, 1e-5),
    ),
    budget=500,
    seeds=40,
    panels=(
        Panel("expected_return", "expected return J(theta)"),
        Panel("theta_0", "theta"),
        Panel("ess", "ESS", log=True),
        Panel("distance", "|theta - K*|"),
    ),
    headline="distance",
    higher_is_better=False,
    thresholds=LQR_THRESHOLDS,
    seconds_per_seed=14.9,
)

#: step sizes of the sweep: SGD around the paper's 1e-5, Adam on its own (parameter-space) scale
SGD_STEP_SIZES = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3)
ADAM_STEP_SIZES = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
#: a learner row of :func:`_sweep`: (key, label, estimator, sources or None, extra MISGPOMDP kwargs)
LearnerRow = tuple[str, str, str, str | None, dict[str, Any]]
#: the sweep's estimators
STEP_SIZE_LEARNERS: tuple[LearnerRow, ...] = (
    ("pd-is", "PD-IS", "PD-IS", "paper", {}),
    ("mis", "MIS", "MIS", "paper", {}),
    ("pd-mis", "PD-MIS", "PD-MIS", "paper", {}),
    ("cv", "CV", "CV", "paper", {}),
    ("pdcv", "PDCV", "PDCV", "paper", {}),
    ("pdcv-sr", "PDCV sample reuse", "PDCV", None, {}),
    ("gpomdp-10", "GPOMDP (batch 10)", "GPOMDP", None, {"batch_episodes": 10}),
    ("gpomdp-5", "GPOMDP (batch 5)", "GPOMDP", None, {"batch_episodes": LQR_N_MIN}),
)


def step_size_key(key: str, optimizer: str, learning_rate: float) -> str:
    """:return: the variant key of one point of the sweep, e.g. ``pdcv@sgd-1e-04``."""
    return f"{key}@{optimizer}-{learning_rate:.0e}"


def _step_size_variants() -> tuple[Variant, ...]:
    variants = []
    for key, label, estimator, sources, extra in STEP_SIZE_LEARNERS:
        for optimizer, grid in (("sgd", SGD_STEP_SIZES), ("adam", ADAM_STEP_SIZES)):
            for lr in grid:
                variants.append(
                    Variant(
                        key=step_size_key(key, optimizer, lr),
                        label=f"{label}, {optimizer} {lr:.0e}",
                        role="paper" if (optimizer, lr, key) == ("sgd", 1e-5, "pdcv") else "control",
                        estimator=estimator,
                        params={"optimizer": optimizer, "learning_rate": lr, **extra},
                        sources=sources,
                        group=label,
                    )
                )
    for lr in SGD_STEP_SIZES:
        for per_step in (LQR_N_MIN, 10):
            exact = _exact(per_step, lr, key=step_size_key(f"exact-{per_step}", "sgd", lr))
            variants.append(replace(exact, group=f"exact gradient (1 step / {per_step} episodes)"))
    return tuple(variants)


LQR_STEP_SIZES_SCENARIO = Scenario(
    name="lqr-step-sizes",
    title="LQR: every estimator at every step size (SGD and Adam)",
    figure="not in the paper (fair comparison)",
    description=(
        "Each LQR estimator of Fig. 1 (left), sample reuse and both GPOMDP controls at each step size of an SGD grid "
        "around the paper's 1e-5 and an Adam grid; final |theta - K*| after the budget, the best step size per "
        "estimator, and how often each diverges (final |theta - K*| above twice the initial one, or a non-finite "
        "gradient)."
    ),
    env_id=LQG_ENV,
    learner_defaults=LQR_TRANSFER,
    sources={"paper": LQR_PAPER_SOURCES},
    variants=_step_size_variants(),
    budget=500,
    seeds=40,
    panels=(Panel("distance", "final |theta - K*|", log=True),),
    headline="distance",
    higher_is_better=False,
    kind="step-sizes",
    thresholds=LQR_THRESHOLDS,
    seconds_per_seed=150.0,
)

#: learners of the offline-steps sweep: (key, label, estimator, sources, extra params)
OFFLINE_STEP_LEARNERS: tuple[LearnerRow, ...] = (
    ("pdcv-k1", "PDCV, 1 step", "PDCV", "paper", {}),
    ("pdcv-k5", "PDCV, <= 5 steps", "PDCV", "paper", {"offline_steps": 5}),
    ("pdcv-k20", "PDCV, <= 20 steps", "PDCV", "paper", {"offline_steps": 20}),
    ("pdcv-auto", "PDCV, auto", "PDCV", "paper", {"offline_steps": "auto"}),
    ("pdcv-sr-k1", "PDCV sample reuse, 1 step", "PDCV", None, {}),
    ("pdcv-sr-k5", "PDCV sample reuse, <= 5 steps", "PDCV", None, {"offline_steps": 5}),
    ("pdcv-sr-k20", "PDCV sample reuse, <= 20 steps", "PDCV", None, {"offline_steps": 20}),
    ("pdcv-sr-auto", "PDCV sample reuse, auto", "PDCV", None, {"offline_steps": "auto"}),
    # PPO-like: several steps on the last batch only (batches of 10, ESS floor at half the batch)
    (
        "pd-is-last-k20",
        "PD-IS last batch only, <= 20 steps",
        "PD-IS",
        None,
        {**{"max_components": 1, "adaptive_batch": False, "batch_episodes": 10, "ess_min": 5}, "offline_steps": 20},
    ),
    (
        "pd-is-last-auto",
        "PD-IS last batch only, auto",
        "PD-IS",
        None,
        {**{"max_components": 1, "adaptive_batch": False, "batch_episodes": 10, "ess_min": 5}, "offline_steps": "auto"},
    ),
    ("gpomdp-10", "GPOMDP (batch 10)", "GPOMDP", None, {"batch_episodes": 10}),
    ("gpomdp-5", "GPOMDP (batch 5)", "GPOMDP", None, {"batch_episodes": LQR_N_MIN}),
)


def _sweep(learners: Sequence[LearnerRow], grids: Mapping[str, Sequence[float]], paper: str) -> tuple[Variant, ...]:
    """Every learner at every step size of the optimizers' grids (``paper``: the key of the paper's point)."""
    return tuple(
        Variant(
            key=step_size_key(key, optimizer, lr),
            label=f"{label}, {optimizer} {lr:.0e}",
            role="paper" if step_size_key(key, optimizer, lr) == paper else "control",
            estimator=estimator,
            params={"optimizer": optimizer, "learning_rate": lr, **extra},
            sources=sources,
            group=label,
        )
        for key, label, estimator, sources, extra in learners
        for optimizer, grid in grids.items()
        for lr in grid
    )


LQR_OFFLINE_STEPS_SCENARIO = Scenario(
    name="lqr-offline-steps",
    title="LQR: several steps per batch on the stored data (offline steps), every learner at every step size",
    figure="not in the paper (offline steps)",
    description=(
        "The LQR transfer setting of Fig. 1 (left); PDCV with 1, at most 5, at most 20 or 'auto' optimizer steps per "
        "target batch, with the paper's sources and without (sample reuse), PD-IS on the last batch only (PPO-like) "
        "and both GPOMDP controls, at every step size of the SGD and Adam grids; final |theta - K*| after the budget, "
        "the best step size per learner, and how often each diverges."
    ),
    env_id=LQG_ENV,
    learner_defaults=LQR_TRANSFER,
    sources={"paper": LQR_PAPER_SOURCES},
    variants=_sweep(OFFLINE_STEP_LEARNERS, {"sgd": SGD_STEP_SIZES, "adam": ADAM_STEP_SIZES}, "pdcv-k1@sgd-1e-05"),
    budget=500,
    seeds=40,
    panels=(Panel("distance", "final |theta - K*|", log=True),),
    headline="distance",
    higher_is_better=False,
    kind="step-sizes",
    thresholds=LQR_THRESHOLDS,
    seconds_per_seed=502.0,  # measured: 8 seeds x 120 variants, 4 017 s of CPU time
)

#: learners of the learning-curve comparison, each with its own step grid (optimizer -> step sizes)
LQR_CURVE_GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "gpomdp": {"sgd": (3e-5, 1e-4, 3e-4), "adam": (3e-2, 1e-1, 3e-1)},
    "one-step": {"sgd": (3e-5, 1e-4, 3e-4), "adam": (3e-2, 1e-1, 3e-1)},
    "auto": {"sgd": (1e-4, 3e-4, 1e-3), "adam": (3e-3, 3e-2, 1e-1)},
}
LQR_CURVE_LEARNERS: tuple[tuple[str, LearnerRow], ...] = (
    *(("gpomdp", ((f"gpomdp-{b}", f"GPOMDP (batch {b})", "GPOMDP", None, {"batch_episodes": b}))) for b in (10, 5, 2)),
    ("one-step", ("pdcv", "PDCV, 1 step", "PDCV", "paper", {})),
    ("one-step", ("pdcv-sr", "PDCV sample reuse, 1 step", "PDCV", None, {})),
    ("auto", ("pdcv-auto", "PDCV, auto", "PDCV", "paper", {"offline_steps": "auto"})),
    ("auto", ("pdcv-sr-auto", "PDCV sample reuse, auto", "PDCV", None, {"offline_steps": "auto"})),
)

LQR_CURVES_SCENARIO = Scenario(
    name="lqr-curves",
    title="LQR: transfer judged on the learning curve (area, time to threshold, jumpstart, final)",
    figure="not in the paper (transfer metrics, Taylor & Stone 2009)",
    description=(
        "The LQR transfer setting of Fig. 1 (left) with the paper's sources; GPOMDP with batches of 10, 5 and 2, "
        "PDCV with one step per batch and with 'auto' offline steps, each with the sources and without them (sample "
        "reuse), over SGD and Adam step grids; every learner's step size is chosen once, by the area under its "
        "learning curve of |theta - K*| over the budget, and every metric is read at that step."
    ),
    env_id=LQG_ENV,
    learner_defaults=LQR_TRANSFER,
    sources={"paper": LQR_PAPER_SOURCES},
    variants=tuple(
        variant for grid, row in LQR_CURVE_LEARNERS for variant in _sweep((row,), LQR_CURVE_GRIDS[grid], "pdcv@sgd-1e-04")
    ),
    budget=500,
    seeds=40,
    panels=(Panel("distance", "final |theta - K*|", log=True),),
    headline="distance",
    higher_is_better=False,
    kind="step-sizes",
    thresholds=LQR_THRESHOLDS,
)

# -- Cart-pole (Section 6.2, Appendix D.2) ----------------------------------------------------------------------------

#: cart-pole and minigolf learning curves: the current policy's mean return on fresh episodes every this many
#: target episodes (not counted in the budget; the batch returns lag behind the policy)
CURVE_EVALUATION_EVERY = 50
#: cart-pole's time-to-threshold bands: return above half and three quarters of the horizon's 200
CARTPOLE_THRESHOLDS = (100.0, 150.0)
#: minigolf's bands: above -12 (half-way from the initial policy's -19 to the best linear policy's -5) and above -8
MINIGOLF_THRESHOLDS = (-12.0, -8.0)

CARTPOLE_ENV = "mistransfer/ContinuousCartPole-v0"
CARTPOLE_N_MIN = 3
CARTPOLE_RANGES = {"masscart": (0.8, 1.2), "length": (0.3, 0.7)}
#: the GPOMDP learner whose iterates are the behaviour policies of each source task (the paper's baseline settings)
CARTPOLE_SOURCE_LEARNER = {"estimator": "GPOMDP", "batch_episodes": 10, "learning_rate": 1e-3, "optimizer": "sgd"}
#: the discrete estimator's candidate set (m, l) of Appendix D.2 (the first one is the target)
CARTPOLE_CANDIDATES = tuple(
    {"masscart": m, "length": length}
    for m, length in ((1.0, 0.5), (0.8, 0.3), (1.2, 0.7), (1.1, 0.6), (0.9, 0.4), (0.9, 0.6), (1.1, 0.4), (1.5, 1.0))
)


def _cartpole_sources(task_kwargs: Mapping[str, Any] | None = None) -> GPOMDPIterates:
    # 10 iterates evenly spaced over 18 GPOMDP steps (every second one): returns rise from ~20 to ~190 of 200.
    return GPOMDPIterates(
        CARTPOLE_ENV,
        CARTPOLE_RANGES,
        n_tasks=5,
        n_policies=10,
        episodes_per_policy=10,
        iterations=18,
        learner=CARTPOLE_SOURCE_LEARNER,
        task_kwargs=dict(task_kwargs or {}),
    )


#: the model-estimation variants of Fig. 2 (key, label, model_estimator, model_estimator_kwargs, source_models), as
#: MISGPOMDP arguments, with the settings of Appendix D: squared-exponential GP kernel with rho = 1 and Lambda = I
#: (cart-pole) or hyper-parameters tuned on the source samples (minigolf), at most 250 / 1000 GP points, R = 20 / 50
#: simulated trajectories for the RKHS objective (with the paper's rebalanced coefficients on cart-pole), R = 40 for
#: the discrete bound, whose candidates are Appendix D.2's set (cart-pole) or the run's source tasks (minigolf)
CARTPOLE_GP = {"rho": 1.0, "lengthscales": 1.0, "max_gp_samples": 250}
CARTPOLE_RKHS = {**CARTPOLE_GP, "n_sim": 20, "coefficients": "rebalanced"}
CARTPOLE_MODEL_VARIANTS: tuple[tuple[str, str, str, dict[str, Any], str], ...] = (
    ("discrete", "discrete models", "discrete", {"candidates": list(CARTPOLE_CANDIDATES), "n_sim": 40}, "known"),
    ("gp", "GP plug-in", "gp", CARTPOLE_GP, "known"),
    ("rkhs", "RKHS (MSE-aware)", "rkhs", CARTPOLE_RKHS, "known"),
    ("estimated-sources", "RKHS, estimated source models", "rkhs", CARTPOLE_RKHS, "estimated"),
)
MINIGOLF_GP = {"fit_hyperparameters": "sources", "max_gp_samples": 1000}
MINIGOLF_RKHS = {**MINIGOLF_GP, "n_sim": 50}
MINIGOLF_MODEL_VARIANTS: tuple[tuple[str, str, str, dict[str, Any], str], ...] = (
    ("discrete", "discrete models", "discrete", {"candidates": "sources", "n_sim": 40}, "known"),
    ("gp", "GP plug-in", "gp", MINIGOLF_GP, "known"),
    ("rkhs", "RKHS (MSE-aware)", "rkhs", MINIGOLF_RKHS, "known"),
    ("estimated-sources", "RKHS, estimated source models", "rkhs", MINIGOLF_RKHS, "estimated"),
)


def _model_variants(
    estimator: str, spec: Sequence[tuple[str, str, str, dict[str, Any], str]], sources: str
) -> tuple[Variant, ...]:
    prefix = estimator.lower()
    return tuple(
        Variant(
            key=f"{prefix}-{key}",
            label=f"{estimator}, {label}",
            estimator=estimator,
            params={"model_estimator": name, "model_estimator_kwargs": kwargs, "source_models": source_models},
            sources=sources,
        )
        for key, label, name, kwargs, source_models in spec
    )


CARTPOLE_SCENARIO = Scenario(
    name="cartpole-models",
    title="Cart-pole: transfer with known and estimated models",
    figure="Fig. 2 (left) and Fig. 5",
    description=(
        "Target m = 1.0, l = 0.5 (Gaussian noise of std 0.05 on both velocities, so the density is exact); 5 source "
        "tasks m ~ U[0.8, 1.2], l ~ U[0.3, 0.7] per seed, behaviour policies = 10 iterates of a GPOMDP learner on "
        "each source task (batch 10, SGD 1e-3), 10 episodes each; PD-MIS with SGD 1e-3, adaptive batches n_min 3, "
        "ESS_min 20, theta_0 = 0. Metrics: mean return of the batch collected with the current policy, and of the current "
        "policy on 100 fresh episodes every 50 target episodes. The last "
        "variant uses the authors' setting instead: deterministic dynamics weighted with a N(0, 0.09 I) "
        "pseudo-likelihood (a different target task: no noise)."
    ),
    env_id=CARTPOLE_ENV,
    learner_defaults={
        "learning_rate": 1e-3,
        "optimizer": "sgd",
        "adaptive_batch": True,
        "n_min": CARTPOLE_N_MIN,
        "ess_min": 20,
    },
    sources={"gpomdp-iterates": _cartpole_sources(), "pseudo-likelihood": _cartpole_sources({"pseudo_likelihood_std": 0.3})},
    variants=(
        Variant(key="pd-mis-ideal", label="PD-MIS, ideal models", estimator="PD-MIS", sources="gpomdp-iterates"),
        *_model_variants("PD-MIS", CARTPOLE_MODEL_VARIANTS, "gpomdp-iterates"),
        Variant(key="pd-mis-sr", label="PD-MIS sample reuse", estimator="PD-MIS", note="no source data"),
        _gpomdp(10, "paper"),
        _gpomdp(CARTPOLE_N_MIN, "control"),
        Variant(
            key="pd-mis-pseudo-likelihood",
            label="PD-MIS, deterministic + pseudo-likelihood (authors' code)",
            role="control",
            estimator="PD-MIS",
            sources="pseudo-likelihood",
            env_kwargs={"pseudo_likelihood_std": 0.3},
            note="another target task: deterministic dynamics, N(0, 0.09 I) pseudo-density",
        ),
    ),
    budget=300,
    seeds=10,
    panels=(
        Panel("batch_return", "return", smooth=0.05),
        Panel("ess", "ESS", log=True),
        Panel("batch_episodes", "episodes per iteration", x="iteration"),
        Panel("weights_mean", "mean importance weight"),
        Panel("share_target", "share of the weight mass on target data"),
    ),
    headline="batch_return",
    higher_is_better=True,
    seconds_per_seed=171.0,
    evaluation_episodes=100,
    evaluation_every=CURVE_EVALUATION_EVERY,
    curve="eval_return",
    thresholds=CARTPOLE_THRESHOLDS,
    jumpstart_episodes=CURVE_EVALUATION_EVERY,
)

# -- Minigolf (Section 6.3, Appendix D.3) -----------------------------------------------------------------------------

MINIGOLF_ENV = "mistransfer/Minigolf-v0"
MINIGOLF_N_MIN = 5
MINIGOLF_POLICY = {"features": "polynomial", "degree": 3, "scale": 20.0, "bias": True}
#: the 10 fixed behaviour policies of zoo_configs/mis_gpomdp.yml: k/10 * theta_v, k = 1..10, theta_v the
#: least-squares cubic fit of the hole-in-one speed of the target (mean target returns -19 ... -4.6, then -18, -27)
MINIGOLF_POLICIES: tuple[tuple[float, ...], ...] = (
    (0.073, 1.180, -1.204, 0.567),
    (0.147, 2.360, -2.409, 1.134),
    (0.220, 3.540, -3.613, 1.701),
    (0.294, 4.720, -4.818, 2.268),
    (0.367, 5.900, -6.022, 2.835),
    (0.440, 7.081, -7.226, 3.402),
    (0.514, 8.261, -8.431, 3.969),
    (0.587, 9.441, -9.635, 4.536),
    (0.661, 10.621, -10.839, 5.103),
    (0.734, 11.801, -12.044, 5.670),
)
MINIGOLF_RANGES = {"putter_length": (0.7, 1.0), "friction": (0.065, 0.196), "hole_size": (0.10, 0.15)}

MINIGOLF_SCENARIO = Scenario(
    name="minigolf-models",
    title="Minigolf: transfer with known and estimated models",
    figure="Fig. 2 (right) and Fig. 6",
    description=(
        "Target putter 1.0 m, friction 0.131, hole 0.10 m; 5 source tasks drawn per seed from the paper's ranges, "
        "10 fixed behaviour policies of increasing quality, 40 episodes per pair; PDCV with Adam 1e-2, adaptive "
        "batches n_min 5, ESS_min 20, features [1, s/20, (s/20)^2, (s/20)^3], theta_0 = 0. Metrics: mean return of "
        "the batch collected with the current policy, and of the current policy on 100 fresh episodes every 50 target "
        "episodes."
    ),
    env_id=MINIGOLF_ENV,
    learner_defaults={
        "policy_kwargs": MINIGOLF_POLICY,
        "learning_rate": 1e-2,
        "optimizer": "adam",
        "adaptive_batch": True,
        "n_min": MINIGOLF_N_MIN,
        "ess_min": 20,
    },
    sources={
        "fixed-policies": SampledTasks(MINIGOLF_ENV, MINIGOLF_RANGES, 5, MINIGOLF_POLICIES, 40, policy_kwargs=MINIGOLF_POLICY)
    },
    variants=(
        Variant(key="pdcv-ideal", label="PDCV, ideal models", estimator="PDCV", sources="fixed-policies"),
        *_model_variants("PDCV", MINIGOLF_MODEL_VARIANTS, "fixed-policies"),
        Variant(key="pdcv-sr", label="PDCV sample reuse", estimator="PDCV", note="no source data"),
        _gpomdp(10, "paper"),
        _gpomdp(MINIGOLF_N_MIN, "control"),
    ),
    budget=600,  # 300 episodes show only the start of learning (the best linear policy scores about -5)
    seeds=10,
    panels=(
        Panel("batch_return", "return", smooth=0.05),
        Panel("ess", "ESS", log=True),
        Panel("batch_episodes", "episodes per iteration", x="iteration"),
        Panel("weights_mean", "mean importance weight"),
        Panel("share_target", "share of the weight mass on target data"),
    ),
    headline="batch_return",
    higher_is_better=True,
    seconds_per_seed=230.0,
    evaluation_episodes=100,
    evaluation_every=CURVE_EVALUATION_EVERY,
    curve="eval_return",
    thresholds=MINIGOLF_THRESHOLDS,
    jumpstart_episodes=CURVE_EVALUATION_EVERY,
)

#: step sizes of the cart-pole and minigolf sweeps (each env with the paper's optimizer)
CARTPOLE_STEP_SIZES = (3e-4, 1e-3, 3e-3, 1e-2)
MINIGOLF_STEP_SIZES = (3e-3, 1e-2, 3e-2, 1e-1)


def _transfer_row(estimator: str, sources: str | None, auto: bool = False) -> LearnerRow:
    """A MIS learner with ``sources`` (ideal models) or without them (sample reuse), one step or 'auto' steps."""
    key = f"{estimator.lower()}-{'ideal' if sources else 'sr'}" + ("-auto" if auto else "")
    label = f"{estimator}, ideal models" if sources else f"{estimator} sample reuse"
    return (key, label + (", auto steps" if auto else ""), estimator, sources, {"offline_steps": "auto"} if auto else {})


def _gpomdp_controls(n_min: int) -> tuple[LearnerRow, LearnerRow]:
    """GPOMDP as the paper runs it (batch 10) and with the MIS learners' number of steps (batch ``n_min``)."""
    return (
        ("gpomdp-10", "GPOMDP (batch 10)", "GPOMDP", None, {"batch_episodes": 10}),
        (f"gpomdp-{n_min}", f"GPOMDP (batch {n_min})", "GPOMDP", None, {"batch_episodes": n_min}),
    )


def _model_free_sweep(estimator: str, sources: str, n_min: int) -> tuple[LearnerRow, ...]:
    return (
        _transfer_row(estimator, sources),
        _transfer_row(estimator, sources, auto=True),
        _transfer_row(estimator, None),
        _transfer_row(estimator, None, auto=True),
        *_gpomdp_controls(n_min),
    )


CARTPOLE_STEP_SIZES_SCENARIO = replace(
    CARTPOLE_SCENARIO,
    name="cartpole-step-sizes",
    title="Cart-pole: transfer, sample reuse and GPOMDP at every step size, judged on fresh episodes",
    figure="not in the paper (fair comparison)",
    description=(
        "The cart-pole setting of Fig. 2 (left) with exact densities: PD-MIS with the GPOMDP-iterate sources and "
        "without (sample reuse), each with one step or 'auto' offline steps per batch, and both GPOMDP controls, at "
        "four SGD step sizes; metric: the current policy's mean return on 100 fresh episodes every 50 target episodes."
    ),
    sources={"gpomdp-iterates": _cartpole_sources()},
    variants=_sweep(
        _model_free_sweep("PD-MIS", "gpomdp-iterates", CARTPOLE_N_MIN), {"sgd": CARTPOLE_STEP_SIZES}, "pd-mis-ideal@sgd-1e-03"
    ),
    panels=(Panel("eval_return", "final return on fresh episodes"),),
    headline="eval_return",
    kind="step-sizes",
    evaluation_episodes=100,
    seconds_per_seed=211.0,  # measured: 150 runs (24 variants), 1 317 s of CPU time
)

MINIGOLF_STEP_SIZES_SCENARIO = replace(
    MINIGOLF_SCENARIO,
    name="minigolf-step-sizes",
    title="Minigolf: transfer, sample reuse and GPOMDP at every step size, judged on fresh episodes",
    figure="not in the paper (fair comparison)",
    description=(
        "The minigolf setting of Fig. 2 (right) with exact densities: PDCV with the fixed-policy sources and without "
        "(sample reuse), each with one step or 'auto' offline steps per batch, and both GPOMDP controls, at four Adam "
        "step sizes; metric: the current policy's mean return on 100 fresh episodes every 50 target episodes."
    ),
    variants=_sweep(
        _model_free_sweep("PDCV", "fixed-policies", MINIGOLF_N_MIN), {"adam": MINIGOLF_STEP_SIZES}, "pdcv-ideal@adam-1e-02"
    ),
    panels=(Panel("eval_return", "final return on fresh episodes"),),
    headline="eval_return",
    kind="step-sizes",
    evaluation_episodes=100,
    seconds_per_seed=230.0,  # measured: 96 runs (24 variants x 4 seeds), 921 s of CPU time
)

#: the network of the MLP cart-pole sweep: SB3's architecture, narrower than its 64 x 64 default to keep the sweep
#: affordable (1 249 coordinates: the estimators run in the surrogate form)
CARTPOLE_MLP = {"net_arch": [32, 32]}
CARTPOLE_MLP_STEP_SIZES = (1e-3, 3e-3, 1e-2)
#: the GPOMDP learner whose iterates are the MLP behaviour policies (Adam: SGD steps do not suit a network)
CARTPOLE_MLP_SOURCE_LEARNER = {"estimator": "GPOMDP", "batch_episodes": 10, "learning_rate": 3e-3, "optimizer": "adam"}


def _policy_sweep(estimator: str, sources: str, n_min: int) -> tuple[LearnerRow, ...]:
    return (
        _transfer_row(estimator, sources),
        _transfer_row("PDCV", sources),
        _transfer_row(estimator, None),
        *_gpomdp_controls(n_min),
    )


CARTPOLE_MLP_SCENARIO = replace(
    CARTPOLE_STEP_SIZES_SCENARIO,
    name="cartpole-mlp-step-sizes",
    title="Cart-pole with an MLP policy: transfer, sample reuse and GPOMDP at every step size",
    figure="not in the paper (MLP policy)",
    description=(
        "The cart-pole setting of Fig. 2 (left) with exact densities and a Gaussian MLP policy (32 x 32, tanh, "
        "sigma^2 = 0.1) instead of the linear one: 5 source tasks drawn per seed, behaviour policies = 10 iterates "
        "of a GPOMDP learner with the same network on each (batch 10, Adam 3e-3), 10 episodes each; PD-MIS and PDCV "
        "with these sources, PD-MIS without them (sample reuse) and both GPOMDP controls, at three Adam step sizes; "
        "metric: the current policy's mean return on 100 fresh episodes every 50 target episodes. With 1 249 "
        "coordinates the estimators run in the surrogate form (PDCV and GPOMDP with a scalar baseline per step, see "
        "docs/mis_gpomdp.md)."
    ),
    learner_defaults={
        **CARTPOLE_SCENARIO.learner_defaults,
        "policy": "MlpPolicy",
        "policy_kwargs": CARTPOLE_MLP,
        "optimizer": "adam",
    },
    sources={
        "gpomdp-iterates": GPOMDPIterates(
            CARTPOLE_ENV,
            CARTPOLE_RANGES,
            n_tasks=5,
            n_policies=10,
            episodes_per_policy=10,
            iterations=18,
            learner=CARTPOLE_MLP_SOURCE_LEARNER,
            policy_kwargs=CARTPOLE_MLP,
            policy="MlpPolicy",
        )
    },
    variants=_sweep(
        _policy_sweep("PD-MIS", "gpomdp-iterates", CARTPOLE_N_MIN),
        {"adam": CARTPOLE_MLP_STEP_SIZES},
        "pd-mis-ideal@adam-3e-03",
    ),
    seeds=10,
    seconds_per_seed=125.0,  # measured: 90 runs (15 variants x 6 seeds), 747 s of CPU time
)

DISCRETE_CARTPOLE_ENV = "mistransfer/DiscreteCartPole-v0"
DISCRETE_STEP_SIZES = (3e-3, 1e-2, 3e-2, 1e-1)
#: the GPOMDP learner whose iterates are the categorical behaviour policies
DISCRETE_SOURCE_LEARNER = {"estimator": "GPOMDP", "batch_episodes": 10, "learning_rate": 3e-2, "optimizer": "adam"}
DISCRETE_CARTPOLE_SCENARIO = replace(
    CARTPOLE_STEP_SIZES_SCENARIO,
    name="discrete-cartpole-step-sizes",
    title="Discrete cart-pole (categorical policy): transfer, sample reuse and GPOMDP at every step size",
    figure="not in the paper (discrete actions)",
    description=(
        "The cart-pole dynamics with a bang-bang force of +-10 N (Discrete(2), exact densities) and a linear "
        "categorical policy softmax(Theta s) (8 parameters, theta_0 = 0); 5 source tasks m ~ U[0.8, 1.2], "
        "l ~ U[0.3, 0.7] per seed, behaviour policies = 10 iterates of a GPOMDP learner on each (batch 10, Adam "
        "3e-2), 10 episodes each; PD-MIS and PDCV with these sources, PD-MIS sample reuse and both GPOMDP controls, "
        "at four Adam step sizes; metric: the current policy's mean return on 100 fresh episodes every 50 target episodes."
    ),
    env_id=DISCRETE_CARTPOLE_ENV,
    learner_defaults={**CARTPOLE_SCENARIO.learner_defaults, "optimizer": "adam"},
    sources={
        "gpomdp-iterates": GPOMDPIterates(
            DISCRETE_CARTPOLE_ENV,
            CARTPOLE_RANGES,
            n_tasks=5,
            n_policies=10,
            episodes_per_policy=10,
            iterations=18,
            learner=DISCRETE_SOURCE_LEARNER,
        )
    },
    variants=_sweep(
        _policy_sweep("PD-MIS", "gpomdp-iterates", CARTPOLE_N_MIN), {"adam": DISCRETE_STEP_SIZES}, "pd-mis-ideal@adam-3e-02"
    ),
    seeds=10,
    seconds_per_seed=222.0,  # measured: 120 runs (20 variants x 6 seeds), 1 334 s of CPU time
)

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        LQR_TRANSFER_SCENARIO,
        LQR_SAMPLE_REUSE_SCENARIO,
        LQR_DIAGNOSTICS_SCENARIO,
        LQR_SOURCE_DISTANCE_SCENARIO,
        LQR_STEP_SIZES_SCENARIO,
        LQR_OFFLINE_STEPS_SCENARIO,
        LQR_CURVES_SCENARIO,
        CARTPOLE_SCENARIO,
        CARTPOLE_STEP_SIZES_SCENARIO,
        MINIGOLF_SCENARIO,
        MINIGOLF_STEP_SIZES_SCENARIO,
        CARTPOLE_MLP_SCENARIO,
        DISCRETE_CARTPOLE_SCENARIO,
    )
}


def get_scenario(name: str) -> Scenario:
    """
    :param name: scenario name
    :return: the scenario
    """
    if name not in SCENARIOS:
        raise ScenarioError(f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}")
    return SCENARIOS[name]


__all__ = ["SCENARIOS", "Panel", "Scenario", "ScenarioError", "Variant", "get_scenario"]
