"""
Simulated trajectories for the MSE-aware model estimators (paper Section 4: the expectations of the bound of
Theorem 4.1 and of objective (11) are approximated with trajectories drawn from a hypothesised model, without
interacting with the real environment).

Initial states are drawn from the empirical distribution of the stored trajectories' first states (every task
shares the initial-state distribution: tasks differ only in their transition model). Episodes end when the env's
``is_terminal`` says so (when it declares one) or at the horizon.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sb3_mistransfer.common.distributions import PolicyDensity
from sb3_mistransfer.common.episodes import EpisodeBatch
from sb3_mistransfer.common.transitions import TerminalFn, TransitionModel

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer
    from sb3_mistransfer.common.trajectory_storage import StoredComponent

SampleFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


@dataclass
class Behaviour:
    """A behaviour policy of simulated rows: density family and flat parameters."""

    family: PolicyDensity
    params: np.ndarray


@dataclass
class Rollouts(EpisodeBatch):
    """
    Simulated trajectories, padded to the horizon: an :class:`~sb3_mistransfer.common.episodes.EpisodeBatch`
    (actions unclipped, rewards zero: the model estimators need none) with each row's behaviour policy.

    :param behaviour: ``(R,)`` index of each row's behaviour policy
    """

    behaviour: np.ndarray


def initial_states(buffer: "TrajectoryBuffer", n: int, rng: np.random.Generator) -> np.ndarray:
    """:return: ``(n, obs_dim)`` first states of uniformly drawn stored trajectories."""
    if len(buffer) == 0:
        raise ValueError("cannot simulate trajectories: no stored trajectory gives an initial state")
    return buffer.observations[rng.integers(0, len(buffer), size=n), 0].copy()


def simulate(
    sample_next: SampleFn,
    starts: np.ndarray,
    behaviours: Sequence[Behaviour],
    rows: np.ndarray,
    horizon: int,
    rng: np.random.Generator,
    is_terminal: TerminalFn | None = None,
) -> Rollouts:
    """
    Roll out ``len(rows)`` trajectories: row ``r`` acts with ``behaviours[rows[r]]`` in the model ``sample_next``.

    :param sample_next: ``(obs, unclipped actions, rng) -> next_obs``
    :param starts: ``(R, obs_dim)`` initial states
    :param behaviours: behaviour policies
    :param rows: ``(R,)`` behaviour index of each row
    :param horizon: steps T
    :param rng: random stream (actions and model noise)
    :param is_terminal: ``is_terminal(next_obs) -> (R,) bool`` (None: every episode lasts T steps)
    :return: the rollouts
    """
    n, obs_dim = starts.shape
    action_dim = behaviours[0].family.action_dim
    groups: dict[str, list[int]] = {}
    for index, behaviour in enumerate(behaviours):
        groups.setdefault(behaviour.family.key, []).append(index)
    plans = []
    for members in groups.values():
        family = behaviours[members[0]].family
        row_index = np.flatnonzero(np.isin(rows, members))
        if row_index.size == 0:
            continue
        member_params = np.stack([behaviours[b].params for b in members])
        plans.append((family, row_index, member_params, np.searchsorted(members, rows[row_index])))
    batch = EpisodeBatch.empty(n, horizon, obs_dim, action_dim)
    obs, actions, next_obs = batch.observations, batch.actions, batch.next_observations
    state = np.asarray(starts, dtype=np.float64).copy()
    alive = np.ones(n, dtype=bool)
    for t in range(horizon):
        step_actions = np.empty((n, action_dim))
        for family, row_index, member_params, member_index in plans:
            step_actions[row_index] = family.sample_per_row(member_params, member_index, state[row_index], rng)
        nxt = np.asarray(sample_next(state, step_actions, rng), dtype=np.float64)
        obs[:, t], actions[:, t], next_obs[:, t] = state, step_actions, nxt
        batch.lengths += alive
        if is_terminal is not None:
            ended = alive & np.asarray(is_terminal(nxt), dtype=bool)
            batch.terminated |= ended
            alive = alive & ~ended
        if not alive.any():
            break
        state = np.where(alive[:, None], nxt, state)
    batch.truncated[:] = alive
    return Rollouts(**batch.arrays(), behaviour=np.asarray(rows))


def mixture_rows(sizes: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """:return: ``(n,)`` component indices drawn with probabilities proportional to ``sizes``."""
    probabilities = np.asarray(sizes, dtype=np.float64) / float(np.sum(sizes))
    return rng.choice(len(sizes), size=n, p=probabilities)


def policy_prefix_log_densities(rollouts: Rollouts, components: Sequence["StoredComponent"]) -> np.ndarray:
    """
    Prefix log-densities of the simulated actions under each component's behaviour policy.

    :param rollouts: simulated trajectories
    :param components: stored components (their families and parameters)
    :return: ``(R, T, len(components))`` prefix sums over valid steps (frozen after each episode's end)
    """
    out = np.zeros((*rollouts.mask.shape, len(components)))
    groups: dict[str, list[int]] = {}
    for j, comp in enumerate(components):
        groups.setdefault(comp.family.key, []).append(j)
    for members in groups.values():
        family = components[members[0]].family
        per_step = family.log_prob_many(
            np.stack([components[j].params for j in members]), rollouts.observations, rollouts.actions
        )
        per_step[~rollouts.mask] = 0.0
        out[:, :, members] = np.cumsum(per_step, axis=1)
    return out


def behaviour_prefix_log_density(rollouts: Rollouts, behaviour: Behaviour) -> np.ndarray:
    """``(R, T)`` prefix log-density of the simulated actions under one behaviour policy."""
    per_step = behaviour.family.log_prob(behaviour.params, rollouts.observations, rollouts.actions)
    return np.cumsum(np.where(rollouts.mask, per_step, 0.0), axis=1)


def mixture_log_weights(rollouts: Rollouts, target: Behaviour, components: Sequence["StoredComponent"]) -> np.ndarray:
    """
    Prefix log-weights from the trajectory mixture ``sum_j (n_j / n) pi_j`` of the components to ``target``.

    :param rollouts: simulated trajectories (drawn from the mixture)
    :param target: the policy the expectation is taken under
    :param components: the mixture's components (their sizes are the mixture weights)
    :return: ``(R, T)`` ``log pi_target(prefix) - log sum_j (n_j / n) pi_j(prefix)``
    """
    sizes = np.array([c.size for c in components], dtype=np.float64)
    log_mixture = np.logaddexp.reduce(policy_prefix_log_densities(rollouts, components) + np.log(sizes / sizes.sum()), axis=2)
    return behaviour_prefix_log_density(rollouts, target) - log_mixture


def model_log_likelihood(rollouts: Rollouts, model: TransitionModel) -> np.ndarray:
    """``(R,)`` sum over valid steps of a transition model's log-density of the simulated next states."""
    per_step = np.zeros(rollouts.mask.shape)
    if rollouts.mask.any():
        values = np.asarray(model.log_prob(*rollouts.valid()), dtype=np.float64)
        if np.any(np.isnan(values)):
            raise ValueError(f"{type(model).__name__}.log_prob returned NaN on simulated transitions")
        per_step[rollouts.mask] = values
    return per_step.sum(axis=1)


__all__ = [
    "Behaviour",
    "Rollouts",
    "behaviour_prefix_log_density",
    "initial_states",
    "mixture_log_weights",
    "mixture_rows",
    "model_log_likelihood",
    "policy_prefix_log_densities",
    "simulate",
]
