"""
The search space of rl-zoo's ``-optimize`` for ``mis_gpomdp`` and ``gpomdp``: the one place where it is defined.

:data:`SEARCH_SPACE` lists the searched hyperparameters, each with its range and the runs it applies to (e.g.
``n_min`` and ``ess_min`` only for adaptive batches, ``batch_episodes`` only for fixed ones). For one study,
:func:`sample_hyperparameters` narrows every range to the values the configured run accepts, with the bounds that
:func:`sb3_mistransfer.mis_gpomdp.config.validate_hyperparameters` enforces (taken from the same functions), so
every sampled configuration is valid whatever the study's seed: a cross-fitted PDCV or CV never gets ``n_min=1``,
``max_batch_episodes`` bounds ``n_min`` and a ``max_trajectories`` cap bounds ``n_min``, ``ess_min`` and
``batch_episodes``.

To search one more hyperparameter, add a :class:`Dimension` to :data:`SEARCH_SPACE` (with ``applies`` if only some
runs use it, and ``limits`` if the configuration restricts its values). The names are the ``MISGPOMDP``
constructor's, so a trial's parameters are its hyperparameters (rl_zoo3's converter is the identity).

This module imports neither ``rl_zoo3`` nor ``optuna`` (it only calls the trial's ``suggest_int`` and
``suggest_float``).
"""

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sb3_mistransfer.estimators.table import estimator_spec
from sb3_mistransfer.mis_gpomdp import MISGPOMDP
from sb3_mistransfer.mis_gpomdp.config import default_adaptive_batch, min_batch_episodes, normalize_estimator

if TYPE_CHECKING:
    import optuna

#: the estimator each rl-zoo algorithm name runs when its config names none
DEFAULT_ESTIMATORS = {"mis_gpomdp": "PDCV", "gpomdp": "GPOMDP"}


@dataclass(frozen=True)
class RunConfig:
    """
    The configured hyperparameters that decide which values of the searched ones are valid (the config's values,
    else the ``MISGPOMDP`` defaults).

    :param estimator: canonical estimator name
    :param cv_fit: fit of the control-variate coefficients
    :param adaptive_batch: whether batches are adaptive (resolved as ``MISGPOMDP`` resolves ``None``)
    :param max_batch_episodes: cap on an adaptive batch
    :param max_trajectories: cap on the stored trajectories (None: no cap)
    """

    estimator: str
    cv_fit: str
    adaptive_batch: bool
    max_batch_episodes: int
    max_trajectories: int | None

    @property
    def transfer(self) -> bool:
        """Whether the estimator reuses stored trajectories."""
        return estimator_spec(self.estimator).transfer

    @classmethod
    def from_hyperparameters(cls, algo: str, hyperparams: Mapping[str, Any]) -> "RunConfig":
        """
        :param algo: ``mis_gpomdp`` or ``gpomdp``
        :param hyperparams: the study's configured hyperparameters (rl_zoo3's, before a trial's samples)
        :return: the configuration the search space depends on
        """

        def value(name: str) -> Any:
            if hyperparams.get(name) is not None:
                return hyperparams[name]
            return inspect.signature(MISGPOMDP.__init__).parameters[name].default

        estimator = normalize_estimator(hyperparams.get("estimator") or DEFAULT_ESTIMATORS.get(algo, value("estimator")))
        adaptive = value("adaptive_batch")
        return cls(
            estimator=estimator,
            cv_fit=value("cv_fit"),
            adaptive_batch=default_adaptive_batch(estimator) if adaptive is None else bool(adaptive),
            max_batch_episodes=int(value("max_batch_episodes")),
            max_trajectories=None if value("max_trajectories") is None else int(value("max_trajectories")),
        )


Limits = tuple[float | None, float | None]


@dataclass(frozen=True)
class Dimension:
    """
    One searched hyperparameter.

    :param low: smallest value searched
    :param high: largest value searched
    :param integer: integer values (``suggest_int``) rather than floats
    :param log: search on a log scale
    :param applies: whether a run with this configuration uses the hyperparameter (searched only then)
    :param limits: the smallest and largest values the configuration accepts (None: no bound); the searched range
        is ``[low, high]`` intersected with them
    :param choices: a categorical dimension's values (``suggest_categorical``; ``low`` and ``high`` are unused)
    """

    low: float = 0.0
    high: float = 0.0
    integer: bool = False
    log: bool = False
    applies: Callable[[RunConfig], bool] = lambda config: True
    limits: Callable[[RunConfig], Limits] = lambda config: (None, None)
    choices: tuple[Any, ...] | None = None


def _adaptive(config: RunConfig) -> bool:
    return config.adaptive_batch


def _fixed_batch(config: RunConfig) -> bool:
    return not config.adaptive_batch


def _transfer(config: RunConfig) -> bool:
    return config.transfer


def _smallest_cap(*caps: int | None) -> int | None:
    present = [cap for cap in caps if cap is not None]
    return min(present) if present else None


def _n_min_limits(config: RunConfig) -> Limits:
    return min_batch_episodes(config.estimator, config.cv_fit), _smallest_cap(
        config.max_batch_episodes, config.max_trajectories
    )


def _ess_min_limits(config: RunConfig) -> Limits:
    # the cap must hold max(n_min, ceil(ess_min)) trajectories (largest_batch_episodes)
    return None, config.max_trajectories


def _batch_episodes_limits(config: RunConfig) -> Limits:
    return min_batch_episodes(config.estimator, config.cv_fit), config.max_trajectories


#: name -> what ``-optimize`` samples (for the runs the dimension applies to)
SEARCH_SPACE: dict[str, Dimension] = {
    "learning_rate": Dimension(1e-6, 1e-1, log=True),
    "n_min": Dimension(1, 10, integer=True, applies=_adaptive, limits=_n_min_limits),
    "ess_min": Dimension(5.0, 100.0, log=True, applies=_adaptive, limits=_ess_min_limits),
    "batch_episodes": Dimension(2, 50, integer=True, applies=_fixed_batch, limits=_batch_episodes_limits),
    # GPOMDP and REINFORCE use each batch once: several steps per batch need a transfer estimator
    "offline_steps": Dimension(choices=(1, 5, 20, "auto"), applies=_transfer),
}


def search_ranges(algo: str, hyperparams: Mapping[str, Any]) -> dict[str, tuple[float, float, Dimension]]:
    """
    The ranges one study searches.

    :param algo: ``mis_gpomdp`` or ``gpomdp``
    :param hyperparams: the configured hyperparameters
    :return: name -> (low, high, dimension) for every dimension the configured run uses
    :raises ValueError: when the configuration leaves no valid value of a searched hyperparameter
    """
    config = RunConfig.from_hyperparameters(algo, hyperparams)
    ranges = {}
    for name, dimension in SEARCH_SPACE.items():
        if not dimension.applies(config):
            continue
        if dimension.choices is not None:
            ranges[name] = (0.0, 0.0, dimension)
            continue
        smallest, largest = dimension.limits(config)
        low = dimension.low if smallest is None else max(dimension.low, smallest)
        high = dimension.high if largest is None else min(dimension.high, largest)
        if low > high:
            raise ValueError(
                f"-optimize: no valid {name} in the search range [{dimension.low:g}, {dimension.high:g}] for the "
                f"configured run (estimator={config.estimator!r}, cv_fit={config.cv_fit!r}, "
                f"max_batch_episodes={config.max_batch_episodes}, max_trajectories={config.max_trajectories}): "
                f"it accepts {name} in [{smallest}, {largest}]"
            )
        ranges[name] = (low, high, dimension)
    return ranges


def describe_dimension(name: str, low: float, high: float, dimension: Dimension) -> str:
    """:return: ``"name in [low, high]"``, or ``"name in {a, b}"`` for a categorical dimension"""
    if dimension.choices is not None:
        return f"{name} in {{{', '.join(str(c) for c in dimension.choices)}}}"
    return f"{name} in [{low:g}, {high:g}]"


def sample_hyperparameters(trial: "optuna.Trial", algo: str, hyperparams: Mapping[str, Any]) -> dict[str, Any]:
    """
    Sample one configuration, valid for the configured run.

    :param trial: the Optuna trial
    :param algo: ``mis_gpomdp`` or ``gpomdp``
    :param hyperparams: the configured hyperparameters (the sampled ones replace them)
    :return: the sampled hyperparameters
    """
    sampled: dict[str, Any] = {}
    for name, (low, high, dimension) in search_ranges(algo, hyperparams).items():
        if dimension.choices is not None:
            sampled[name] = trial.suggest_categorical(name, list(dimension.choices))
        elif dimension.integer:
            sampled[name] = trial.suggest_int(name, int(low), int(high), log=dimension.log)
        else:
            sampled[name] = trial.suggest_float(name, float(low), float(high), log=dimension.log)
    return sampled


Sampler = Callable[["optuna.Trial", int, int, dict], dict[str, Any]]


def make_sampler(algo: str, hyperparams: Mapping[str, Any] | None = None) -> Sampler:
    """
    An rl_zoo3 sampler (``HYPERPARAMS_SAMPLER`` entry) bound to a study's configured hyperparameters.

    :param algo: ``mis_gpomdp`` or ``gpomdp``
    :param hyperparams: the configured hyperparameters (None: the algorithm's defaults)
    :return: ``sampler(trial, n_actions, n_envs, additional_args) -> hyperparameters``
    """
    configured = dict(hyperparams or {})
    search_ranges(algo, configured)  # an impossible configuration fails before the first trial

    def sampler(trial: "optuna.Trial", n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        return sample_hyperparameters(trial, algo, configured)

    return sampler


__all__ = [
    "DEFAULT_ESTIMATORS",
    "SEARCH_SPACE",
    "Dimension",
    "RunConfig",
    "Sampler",
    "make_sampler",
    "sample_hyperparameters",
    "search_ranges",
]
