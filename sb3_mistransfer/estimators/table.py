"""
The estimator table: one row per estimator name with the properties every caller asks about (which weights, per
decision or not, transfer or last batch only, control variates, the smallest batch). Callers ask the row
(:func:`estimator_spec`) instead of testing names.
"""

from dataclasses import dataclass
from typing import Literal

#: ``"own"``: each trajectory against its own component (IS); ``"balance"``: the balance-heuristic mixture (MIS);
#: ``"none"``: on-policy, weights one
WeightKind = Literal["own", "balance", "none"]


@dataclass(frozen=True)
class EstimatorSpec:
    """
    One estimator's properties.

    :param name: canonical name
    :param weights: which importance weights it uses (:data:`WeightKind`)
    :param per_decision: per-decision weights (its ESS is the minimum over t)
    :param control_variates: regression control variates (CV, PDCV)
    """

    name: str
    weights: WeightKind
    per_decision: bool
    control_variates: bool = False

    @property
    def transfer(self) -> bool:
        """Whether it reuses every stored trajectory (with importance weights) rather than the last batch only."""
        return self.weights != "none"

    @property
    def own_component(self) -> bool:
        """Whether its weights are against each trajectory's own component (IS, PD-IS)."""
        return self.weights == "own"

    def min_batch_episodes(self, cv_fit: str) -> int:
        """
        :param cv_fit: ``"crossfit"`` or ``"insample"``
        :return: the fewest episodes a batch (and a source component) may hold: cross-fitted control variates fit
            each episode's coefficients on the other episodes, so they need two; every other estimator works with one
        """
        return 2 if self.control_variates and cv_fit == "crossfit" else 1


ESTIMATOR_SPECS: dict[str, EstimatorSpec] = {
    spec.name: spec
    for spec in (
        EstimatorSpec("IS", "own", per_decision=False),
        EstimatorSpec("PD-IS", "own", per_decision=True),
        EstimatorSpec("MIS", "balance", per_decision=False),
        EstimatorSpec("PD-MIS", "balance", per_decision=True),
        EstimatorSpec("CV", "balance", per_decision=False, control_variates=True),
        EstimatorSpec("PDCV", "balance", per_decision=True, control_variates=True),
        # GPOMDP's baseline is per step: per decision, on the last batch with weights one
        EstimatorSpec("GPOMDP", "none", per_decision=True),
        EstimatorSpec("REINFORCE", "none", per_decision=False),
    )
}


_ALIASES = {name.replace("-", ""): name for name in ESTIMATOR_SPECS}


def _alias_key(name: str) -> str:
    return name.upper().replace("_", "").replace("-", "").replace(" ", "")


def canonical_name(name: str) -> str:
    """
    Canonical estimator name (case-insensitive; ``"pdmis"``, ``"pd_mis"`` and ``"PD-MIS"`` are the same).

    :param name: estimator name
    :return: a key of :data:`ESTIMATOR_SPECS`
    """
    if not isinstance(name, str):
        raise TypeError(f"estimator must be a string, got {type(name).__name__}")
    key = _alias_key(name)
    if key not in _ALIASES:
        raise ValueError(f"unknown estimator {name!r}; expected one of {tuple(ESTIMATOR_SPECS)}")
    return _ALIASES[key]


def estimator_spec(name: str) -> EstimatorSpec:
    """
    :param name: estimator name, any spelling :func:`canonical_name` accepts
    :return: its row of the table
    """
    spec = ESTIMATOR_SPECS.get(name)  # the canonical name, without normalising (the hot path)
    return spec if spec is not None else ESTIMATOR_SPECS[canonical_name(name)]


def is_on_policy_estimator(name: object) -> bool:
    """
    :param name: anything (a configuration value)
    :return: whether it names, in any spelling, an estimator without transfer (GPOMDP, REINFORCE: the last batch
        only); False for every other value
    """
    key = _alias_key(name) if isinstance(name, str) else ""
    return key in _ALIASES and not ESTIMATOR_SPECS[_ALIASES[key]].transfer


__all__ = ["ESTIMATOR_SPECS", "EstimatorSpec", "WeightKind", "canonical_name", "estimator_spec", "is_on_policy_estimator"]
