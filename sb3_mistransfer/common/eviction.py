"""
Evicting whole components under a cap on the stored data: the rule and the in-place compaction of row arrays.

The rule reads only the order in which components were added and their metadata (origin, task, size), never their
trajectories, rewards or weights, so the kept data are a data-independent selection and every importance-sampling
estimator on them stays unbiased.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_mistransfer.common.validation import positive_int

if TYPE_CHECKING:
    from sb3_mistransfer.common.trajectory_storage import StoredComponent


@dataclass
class Eviction:
    """What an eviction removed: the records of the removed components and the ``(N_old,)`` mask of kept rows."""

    removed: list["StoredComponent"]
    keep: np.ndarray


def compact_rows(array: np.ndarray, keep: np.ndarray, fill: float = 0.0) -> None:
    """
    Move the kept rows of ``array[:len(keep)]`` to its front, in order, in place; the freed rows get ``fill``.

    Rows before the first removed one do not move, and the others move as contiguous blocks, so evicting old
    components near the end of the stored data copies only what follows them.

    :param array: ``(capacity, ...)`` rows
    :param keep: ``(N_old,)`` mask of the rows to keep
    :param fill: value of the freed rows
    """
    edges = np.flatnonzero(np.diff(np.concatenate([[False], keep, [False]]).astype(np.int8)))
    destination = 0
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if start != destination:
            array[destination : destination + stop - start] = array[start:stop]
        destination += stop - start
    array[destination : keep.shape[0]] = fill


def validate_cap(max_trajectories: Any, max_components: Any) -> tuple[int | None, int | None]:
    """
    Check the optional caps on the stored data.

    :param max_trajectories: at most this many stored trajectories (``None``: no limit)
    :param max_components: at most this many stored components (``None``: no limit)
    :return: the caps as ints (or ``None``)
    :raises ValueError: for a cap that is not a positive integer
    """
    return positive_int("max_trajectories", max_trajectories, True), positive_int("max_components", max_components, True)


def components_to_evict(
    sizes: Sequence[int], is_target_batch: Sequence[bool], max_trajectories: int | None, max_components: int | None
) -> list[int]:
    """
    The eviction rule: which whole components to remove so that the caps hold again.

    Candidates, in order: the learner's past target batches (components of the target task collected by a
    learner, ``origin="target"``), oldest first; then every other component (sources), in the order they were
    added; last the newest target batch, so that it goes only if nothing else can make room (it is the "current
    batch" of GPOMDP/REINFORCE and of the control variates). The last component (the one just added) is never a
    candidate. The shortest prefix of the candidates whose removal satisfies both caps is evicted.

    The rule reads only the order of the components, their origin/task and their sizes -- metadata fixed before
    a component's trajectories are drawn -- so the kept components are a data-independent selection and every
    importance-sampling estimator on them stays unbiased (a rule based on the components' own trajectories,
    such as their share of the weight mass, selects samples and biases the estimates).

    :param sizes: trajectories per component, in storage order
    :param is_target_batch: whether each component is a learner's target batch
    :param max_trajectories: cap on the number of trajectories (``None``: none)
    :param max_components: cap on the number of components (``None``: none)
    :return: component indices to evict, in eviction order
    """
    n_components = len(sizes)
    n = int(sum(sizes))
    batches = [j for j in range(n_components - 1) if is_target_batch[j]]
    newest_batch = batches[-1:] if n_components and not is_target_batch[-1] else []
    candidates = [j for j in batches if j not in newest_batch]
    candidates += [j for j in range(n_components - 1) if not is_target_batch[j]] + newest_batch
    evicted: list[int] = []
    for j in candidates:
        too_many_rows = max_trajectories is not None and n > max_trajectories
        too_many_components = max_components is not None and n_components - len(evicted) > max_components
        if not (too_many_rows or too_many_components):
            break
        evicted.append(j)
        n -= int(sizes[j])
    return evicted


__all__ = ["Eviction", "compact_rows", "components_to_evict", "validate_cap"]
