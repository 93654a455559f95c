"""
Tasks whose estimated dynamics cannot be told apart share one model.

Two estimated models are fitted on different data, so even when their tasks share the transition law (e.g.
MountainCarContinuous sources that differ only in ``goal_velocity``, which changes the termination) their densities
differ by their fitting errors. The importance weights sum these differences over whole trajectories: a few
hundredths of a nat per step are tens of nats per trajectory at ``T = 999``, and the weights then follow the
models' errors rather than the policies.

The test is a held-out log-likelihood ratio in the units of the weights. For transitions ``D_a`` of task ``a``
(the training set of its model ``q_a``), the *excess* of another model ``q_b`` is the mean, per trajectory, of
``log q_a^{loo}(s' | s, a) - log q_b(s' | s, a)`` over ``D_a``, with ``q_a^{loo}`` the leave-one-out prediction of
``q_a`` (a held-out prediction, like ``q_b``'s, which never saw ``D_a``), times the mean episode length of task
``a``. When it is at most :data:`POOL_TOLERANCE` nats, replacing ``q_a`` by ``q_b`` changes the log-density of
a typical trajectory of ``a`` by less than a nat: the data cannot tell the two tasks apart at the resolution of the
weights. Source tasks indistinguishable in both directions are fitted as one model on their pooled data; the target
model uses a source model that explains the target's own held-out transitions as well as the target's model does.
Every task of such a group then has the same density, which cancels exactly from every weight between them (the
weights are the policies' ratios, as with known identical dynamics).
"""

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sb3_mistransfer.common.transitions import TransitionModel
    from sb3_mistransfer.models.gp import GPTransitionModel, Transitions

#: at most this many nats of held-out log-likelihood per trajectory separate tasks that share one model
POOL_TOLERANCE = 1.0
#: a source task's transitions whose log-densities under the target model and its own differ by more than this many
#: nats per trajectory get weights decided by the models rather than the policies (a warning says so)
DISAGREEMENT_WARNING = 20.0
#: at most this many transitions per source task enter the disagreement (an evenly spaced subset)
DISAGREEMENT_SAMPLES = 500


def heldout_log_prob(model: "GPTransitionModel") -> np.ndarray:
    """
    :param model: a fitted GP transition model (with its training transitions)
    :return: ``(n,)`` leave-one-out log-density of each of its training transitions
    """
    if model.gp is None or model.training is None:
        raise ValueError("a held-out log-density needs a fitted model and its training transitions")
    obs, actions, next_obs = model.training
    loo_mean = model.gp.loo_mean[:, : model.likelihood.n_modelled]
    return model.likelihood.log_prob(obs, actions, next_obs, loo_mean)


def excess_per_trajectory(own: "GPTransitionModel", other: "GPTransitionModel", episode_length: float) -> float:
    """
    The held-out log-likelihood that ``other`` loses on the training transitions of ``own``, per trajectory.

    :param own: the model of task ``a`` (fitted, with its training transitions)
    :param other: a model of another task (it never saw them)
    :param episode_length: mean number of transitions per trajectory of task ``a``
    :return: nats per trajectory (negative: ``other`` predicts them better than ``own``'s leave-one-out prediction;
        ``inf`` when ``other`` gives one of them zero density)
    """
    assert own.training is not None
    gap = heldout_log_prob(own) - other.log_prob(*own.training)
    if np.any(np.isnan(gap)):
        raise ValueError("held-out log-densities are NaN: a model is broken")
    return float(np.mean(gap)) * float(episode_length)


def comparable(a: "GPTransitionModel", b: "GPTransitionModel") -> bool:
    """:return: whether two estimated models can share one (same noise family and modelled coordinates, fitted)."""
    return (
        a.gp is not None
        and b.gp is not None
        and a.training is not None
        and b.training is not None
        and a.likelihood.name == b.likelihood.name == "gaussian"
        and np.array_equal(a.likelihood.coordinates, b.likelihood.coordinates)
    )


def indistinguishable(
    a: "GPTransitionModel", b: "GPTransitionModel", length_a: float, length_b: float, tolerance: float = POOL_TOLERANCE
) -> bool:
    """
    :param a: model of task ``a``
    :param b: model of task ``b``
    :param length_a: mean episode length of task ``a``
    :param length_b: mean episode length of task ``b``
    :param tolerance: nats per trajectory
    :return: whether each model explains the other task's held-out transitions within ``tolerance``
    """
    if not comparable(a, b):
        return False
    return excess_per_trajectory(a, b, length_a) <= tolerance and excess_per_trajectory(b, a, length_b) <= tolerance


def indistinguishable_groups(
    models: Mapping[str, "GPTransitionModel"], lengths: Mapping[str, float], tolerance: float = POOL_TOLERANCE
) -> list[list[str]]:
    """
    Group tasks whose models are pairwise linked by :func:`indistinguishable` (connected components, in order).

    :param models: ``{task key: model}`` fitted on each task's own transitions
    :param lengths: ``{task key: mean episode length}``
    :param tolerance: nats per trajectory
    :return: the groups of task keys (singletons included), each in the order of ``models``
    """
    keys = list(models)
    parent = list(range(len(keys)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            if root(i) != root(j) and indistinguishable(
                models[keys[i]], models[keys[j]], lengths[keys[i]], lengths[keys[j]], tolerance
            ):
                parent[root(j)] = root(i)
    groups: dict[int, list[str]] = {}
    for i, key in enumerate(keys):
        groups.setdefault(root(i), []).append(key)
    return list(groups.values())


def best_shared_model(
    own: "GPTransitionModel",
    candidates: Sequence["GPTransitionModel"],
    episode_length: float,
    tolerance: float = POOL_TOLERANCE,
) -> tuple[int | None, float]:
    """
    The candidate (a source model) that explains the held-out transitions of ``own``'s task best, if within
    ``tolerance`` of ``own``'s own leave-one-out prediction.

    :param own: the task's own fitted model
    :param candidates: models of other tasks
    :param episode_length: mean episode length of ``own``'s task
    :param tolerance: nats per trajectory
    :return: index of the chosen candidate (``None``: keep ``own``) and its excess (``inf`` when none is comparable)
    """
    best, best_excess = None, np.inf
    for index, candidate in enumerate(candidates):
        if not comparable(own, candidate):
            continue
        excess = excess_per_trajectory(own, candidate, episode_length)
        if excess < best_excess:
            best, best_excess = index, excess
    return (best, best_excess) if best_excess <= tolerance else (None, best_excess)


def disagreement_per_trajectory(
    target: "TransitionModel", source: "TransitionModel", transitions: "Transitions", episode_length: float
) -> float:
    """
    How much the target model and a source task's model disagree on that task's own transitions, in the units of
    the weights: the mean ``|log q_target - log q_source|`` per step times the task's mean episode length (an
    evenly spaced subset of at most :data:`DISAGREEMENT_SAMPLES` transitions).

    With identical dynamics and good models it is near 0; a large value means that the weights of the task's
    trajectories follow the models' differences -- real ones if the dynamics differ, fitting errors if not.

    :param target: the target model
    :param source: the source task's model
    :param transitions: ``(obs, actions, next_obs)`` of the source task
    :param episode_length: its mean episode length
    :return: nats per trajectory (``inf`` when one model gives a transition zero density)
    """
    obs, actions, next_obs = transitions
    if obs.shape[0] == 0:
        return 0.0
    pick = np.linspace(0, obs.shape[0] - 1, min(obs.shape[0], DISAGREEMENT_SAMPLES)).round().astype(np.int64)
    args = (obs[pick], actions[pick], next_obs[pick])
    with np.errstate(invalid="ignore"):
        gap = np.abs(np.asarray(target.log_prob(*args)) - np.asarray(source.log_prob(*args)))
    if np.any(np.isnan(gap)):
        # -inf under both models: no disagreement on that step; NaN from a model itself is an error
        both = np.isneginf(target.log_prob(*args)) & np.isneginf(source.log_prob(*args))
        if not np.all(both[np.isnan(gap)]):
            raise ValueError("a model gives NaN log-densities on source transitions")
        gap = np.where(np.isnan(gap), 0.0, gap)
    return float(np.mean(gap)) * float(episode_length)


__all__ = [
    "DISAGREEMENT_SAMPLES",
    "DISAGREEMENT_WARNING",
    "POOL_TOLERANCE",
    "best_shared_model",
    "comparable",
    "disagreement_per_trajectory",
    "excess_per_trajectory",
    "heldout_log_prob",
    "indistinguishable",
    "indistinguishable_groups",
]
