"""
Eviction from a capped TrajectoryBuffer: the caches shrink with the storage and stay equal to a recomputation.

Every check compares the capped buffer with the brute force of ``test_buffer`` (every prefix log-density under
every kept component, from scratch) or with a fresh buffer built from the kept components, so a cache entry that
kept an evicted component's term, a stale current-policy row or a mislabelled control-variate group shows up.
"""

import math
import warnings
from typing import Any

import numpy as np
import pytest
from test_buffer import (
    ENV_ID,
    HORIZON,
    TARGET_TASK,
    THETA,
    World,
    add,
    assert_unchanged,
    check_against_brute_force,
    current_family,
    make_buffer,
    make_meta,
    sequence,
    simulate,
    snapshot,
)

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common import log_space
from sb3_mistransfer.common.episodes import EpisodeBatch
from sb3_mistransfer.common.eviction import components_to_evict
from sb3_mistransfer.dataset import Component, task_key
from sb3_mistransfer.mis_gpomdp.estimation import (
    EstimatorSettings,
    estimate_gradient,
    importance_weights,
    weights_ess,
)

ESTIMATORS = ["IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV", "GPOMDP", "REINFORCE"]
CAPS = [{"max_components": 3}, {"max_trajectories": 8}, {"max_trajectories": 12, "max_components": 5}]


def long_sequence() -> list[tuple[Component, dict[str, np.ndarray]]]:
    """Two interleaved source/target sequences of ``test_buffer`` (16 components, four source tasks)."""
    return sequence(np.random.default_rng(0)) + sequence(np.random.default_rng(1))


def drop_evicted(world: World, buffer: TrajectoryBuffer) -> None:
    """Forget, in the brute force's copy, the components the buffer no longer holds."""
    kept = {id(c.meta) for c in buffer.components}
    world.added = [a for a in world.added if id(a.meta) in kept]


def reference_kept(history: list[tuple[Component, int]], cap: dict[str, int]) -> list[int]:
    """
    The documented rule replayed one eviction at a time: while over the cap, drop the oldest past target batch,
    else the oldest source, else the newest target batch; the component just added stays.

    :param history: (metadata, size) of every component added so far, in order
    :return: indices (into ``history``) of the components that should be kept
    """
    kept: list[int] = []
    for index in range(len(history)):
        kept.append(index)

        def over() -> bool:
            n = sum(history[k][1] for k in kept)
            return n > cap.get("max_trajectories", math.inf) or len(kept) > cap.get("max_components", math.inf)

        while over():
            candidates = kept[:-1]
            batches = [k for k in kept if history[k][0].origin == "target"]
            past = [k for k in candidates if k in batches[:-1]]
            sources = [k for k in candidates if k not in batches]
            kept.remove((past or sources or candidates)[0])
    return kept


@pytest.mark.parametrize("cap", CAPS)
@pytest.mark.parametrize("cv_groups", ["task", "component", "none"])
def test_capped_buffer_equals_brute_force_of_the_kept_components(cv_groups: str, cap: dict[str, int]) -> None:
    world = World()
    buffer = make_buffer(world, cv_groups, **cap)
    history: list[tuple[Component, int]] = []
    for meta, arrays in long_sequence():
        if buffer.n_components:
            check_against_brute_force(buffer, world, THETA)  # fills the current-policy cache before the eviction
        add(buffer, world, meta, arrays)
        history.append((meta, len(arrays["lengths"])))
        expected = [history[k][0] for k in reference_kept(history, cap)]
        assert [id(c.meta) for c in buffer.components] == [id(m) for m in expected]
        assert len(buffer) <= cap.get("max_trajectories", math.inf) and buffer.n_components <= cap.get("max_components", 99)
        drop_evicted(world, buffer)
        check_against_brute_force(buffer, world, THETA)
    assert buffer.n_evicted_components == len(history) - buffer.n_components > 0
    assert buffer.n_evicted_trajectories == sum(size for _, size in history) - len(buffer)
    groups = len(buffer.group_sizes)
    assert groups == {"task": groups, "component": buffer.n_components, "none": 1}[cv_groups]
    assert sum(buffer.group_sizes) == len(buffer)


def fresh_copy(buffer: TrajectoryBuffer, world: World) -> TrajectoryBuffer:
    fresh = make_buffer(World(target_model=world.target_model), buffer.cv_groups)
    fresh.add_dataset(buffer.to_dataset())
    return fresh


def assert_same_estimates(buffer: TrajectoryBuffer, fresh: TrajectoryBuffer, theta: np.ndarray, rtol: float = 1e-9) -> None:
    family = current_family()
    np.testing.assert_allclose(buffer.log_mixture(), fresh.log_mixture(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(buffer.log_mis_weights(family, theta), fresh.log_mis_weights(family, theta), rtol=0, atol=1e-9)
    psi, alpha = buffer.control_variates()
    fresh_psi, fresh_alpha = fresh.control_variates()
    # Column for column: the regressions see the same design as a fresh buffer's (order matters in near-ties).
    np.testing.assert_allclose(alpha, fresh_alpha, rtol=1e-15)
    np.testing.assert_allclose(psi, fresh_psi, rtol=1e-9, atol=1e-9)
    for name in ESTIMATORS:
        settings = EstimatorSettings(name, cv_folds=2)
        weights = importance_weights(settings, buffer, family, theta)
        fresh_weights = importance_weights(settings, fresh, family, theta)
        gradient = estimate_gradient(settings, buffer, weights, family, theta)
        expected = estimate_gradient(settings, fresh, fresh_weights, family, theta)
        np.testing.assert_allclose(gradient, expected, rtol=rtol, atol=1e-12, err_msg=name)
        assert weights_ess(settings, weights) == pytest.approx(weights_ess(settings, fresh_weights), rel=1e-9)


@pytest.mark.parametrize("cv_groups", ["task", "component"])
def test_every_estimator_equals_a_fresh_buffer_of_the_kept_components(cv_groups: str) -> None:
    world = World()
    buffer = make_buffer(world, cv_groups, max_trajectories=12, max_components=5)
    for meta, arrays in long_sequence():
        add(buffer, world, meta, arrays)
        if buffer.n_target_components and min(buffer.component_sizes) >= 2:
            assert_same_estimates(buffer, fresh_copy(buffer, world), THETA)
    assert buffer.n_evicted_components > 0


def test_any_subset_can_be_evicted_explicitly() -> None:
    # Not only the cap's order: the newest target batch, a whole source task, every component.
    world = World()
    buffer = make_buffer(world, "task")
    for meta, arrays in long_sequence():
        add(buffer, world, meta, arrays)
    choices = [lambda b: [b.last_target_component()], lambda b: [0, 3, 4], lambda b: [b.n_components - 1, 1]]
    for choose in choices:
        buffer.evict(choose(buffer))
        drop_evicted(world, buffer)
        check_against_brute_force(buffer, world, THETA)
        assert_same_estimates(buffer, fresh_copy(buffer, world), THETA)
    buffer.evict(list(range(buffer.n_components)))
    assert len(buffer) == 0 and buffer.group_sizes == [] and buffer.log_mixture().shape == (0, HORIZON)
    world.added = []
    for meta, arrays in sequence(np.random.default_rng(2))[:4]:  # the emptied buffer works again
        add(buffer, world, meta, arrays)
        check_against_brute_force(buffer, world, THETA)


NARROW = {"log_std_init": -2.0}  # policy std 0.135


def dominated_pair(
    rng: np.random.Generator, task: dict[str, Any], origin: str, gap: float = 0.24
) -> tuple[tuple[Component, dict], tuple[Component, dict]]:
    """
    A kept component K whose trajectories sit at the policy mean of another component E: with narrow policies
    and states of magnitude 2, E's density of K's steps is e^6.3 times K's own (e^31.6 over 5 steps), so E
    dominates K's denominators by up to 14 digits -- short of the 16 at which a subtraction visibly fails.
    """
    dominant = make_meta(-0.2, task, origin=origin, **NARROW)
    kept = make_meta(-0.2 - gap, task, origin=origin, **NARROW)
    arrays = simulate(dominant, 3, rng)
    arrays["lengths"][:] = HORIZON
    arrays["terminated"][:], arrays["truncated"][:] = False, True
    arrays["observations"] = 2.0 * rng.choice([-1.0, 1.0], size=arrays["observations"].shape)
    arrays["actions"] = -0.2 * arrays["observations"]  # exactly at E's mean, 4.4 std from K's
    return (dominant, simulate(dominant, 3, rng)), (kept, arrays)


def adversarial_buffer(world: World, cv_groups: str) -> TrajectoryBuffer:
    """A target batch and a source component, each followed by a kept component it dominates, and a current batch."""
    rng = np.random.default_rng(11)
    buffer = make_buffer(world, cv_groups)
    current = make_meta(-0.6, TARGET_TASK, origin="target", **NARROW)  # far from the dominated rows: no help there
    for meta, arrays in (
        *dominated_pair(rng, TARGET_TASK, "target"),
        *dominated_pair(rng, {"A": 0.9, "B": 1.1}, "source"),
        (current, simulate(current, 3, rng)),
    ):
        add(buffer, world, meta, arrays)
    return buffer


def log_gap(buffer: TrajectoryBuffer, kept: int, dominant: int) -> float:
    """Smallest log-ratio, over K's rows, of E's policy density to K's own (equal sizes, same task)."""
    rows = buffer.rows_of(kept)
    family, params = buffer.components[kept].family, np.stack([buffer.components[j].params for j in (kept, dominant)])
    own = family.log_prob_many(params, buffer.observations[rows], buffer.actions[rows])
    return float(np.min(np.sum(own[..., 1] - own[..., 0], axis=1)))


@pytest.mark.parametrize("cv_groups", ["task", "component", "none"])
def test_eviction_of_a_dominant_component_stays_exact(cv_groups: str) -> None:
    world = World()
    buffer = adversarial_buffer(world, cv_groups)
    assert 30 < log_gap(buffer, 1, 0) < 33 and 30 < log_gap(buffer, 3, 2) < 33
    family = current_family()
    buffer.log_mis_weights(family, THETA)
    buffer.evict([0, 2])  # both dominant components
    drop_evicted(world, buffer)
    assert buffer.mixture is not None and buffer.mixture.n_recomputed_rows >= 6  # K's rows (3 + 3) recomputed
    check_against_brute_force(buffer, world, THETA)
    fresh = fresh_copy(buffer, world)
    for key in ("source_mixture", "target_policy_mixture"):
        np.testing.assert_allclose(buffer.mixture.view(key), fresh.mixture.view(key), rtol=0, atol=1e-9, err_msg=key)  # type: ignore[union-attr]
    assert_same_estimates(buffer, fresh, THETA)


def test_without_recomputation_the_adversarial_case_loses_every_digit(monkeypatch: pytest.MonkeyPatch) -> None:
    # The case above is adversarial: plain log-space subtraction (no condition limit) is wrong by far more than 1e-9.
    monkeypatch.setattr(log_space, "CONDITION_LIMIT", math.inf)
    world = World()
    buffer = adversarial_buffer(world, "task")
    buffer.evict([0, 2])
    drop_evicted(world, buffer)
    fresh = fresh_copy(buffer, world)
    assert buffer.mixture is not None and fresh.mixture is not None
    errors = [
        np.nanmax(np.abs(buffer.mixture.view(key) - fresh.mixture.view(key)))
        for key in ("source_mixture", "target_policy_mixture")
    ]
    assert min(errors) > 1e-6, errors


def test_log_add_and_log_sum_exp_match_numpy() -> None:
    rng = np.random.default_rng(13)
    a, b = 50.0 * rng.standard_normal((200, 7)), 50.0 * rng.standard_normal((200, 7))
    a[::5], b[::7], b[::3, 2] = -np.inf, -np.inf, 1e300  # empty terms, both empty, huge
    with np.errstate(over="ignore"):
        np.testing.assert_allclose(log_space.log_add(a, b), np.logaddexp(a, b), rtol=1e-15, atol=0)
        np.testing.assert_allclose(log_space.log_sum_exp(a), np.logaddexp.reduce(a, axis=1), rtol=1e-14, atol=0)
    assert np.all(log_space.log_sum_exp(np.full((3, 4), -np.inf)) == -np.inf)
    np.testing.assert_array_equal(log_space.log_sum_exp(a[:, :1]), a[:, 0])


def test_log_subtract_flags_what_it_cannot_represent() -> None:
    total = np.array([np.log(3.0), 0.0, 0.0, np.log(2.0), -np.inf])
    part = np.array([0.0, 0.0, np.log(2.0), -np.inf, -np.inf])
    result = log_space.log_subtract(total, part)
    np.testing.assert_allclose(result[[0, 3]], np.log([2.0, 2.0]), rtol=1e-15)
    assert np.isnan(result[1]) and np.isnan(result[2])  # nothing (or less than nothing) left: recompute
    assert result[4] == -np.inf  # an empty sum minus nothing stays empty
    removed = np.log(np.array([1.0, 499.0, 501.0]))
    flags = log_space.ill_conditioned(np.zeros(3), removed)  # condition numbers 3, 999, 1003
    np.testing.assert_array_equal(flags, [False, False, True])
    assert log_space.ill_conditioned(np.array([np.nan, -np.inf]), np.array([-np.inf, -np.inf])).tolist() == [True, False]


def test_the_current_policy_cache_is_compacted_not_stale() -> None:
    # Query, then add a component and evict one of the same size: the number of rows is unchanged, so a cache that
    # only compared row ranges would serve the evicted rows.
    world = World()
    buffer = make_buffer(world, "task", max_components=3)
    rng = np.random.default_rng(3)
    family = current_family()
    plan = [(TARGET_TASK, "target"), ({"A": 0.9, "B": 1.1}, "source"), ({"A": 1.1, "B": 0.9}, "source")] * 3
    for k, (task, origin) in enumerate(plan):
        if buffer.n_components == 3:
            buffer.cumulative_scores(family, THETA)  # the transfer estimators' range
            buffer.cumulative_scores(family, THETA, buffer.rows_of(buffer.last_target_component()))  # GPOMDP's
        meta = make_meta(-0.3 - 0.05 * k, task, origin=origin)
        add(buffer, world, meta, simulate(meta, 3, rng))
        assert len(buffer) == min(3 * (k + 1), 9)
        drop_evicted(world, buffer)
        expected = check_against_brute_force(buffer, world, THETA)
        rows = buffer.rows_of(buffer.last_target_component())
        np.testing.assert_allclose(buffer.cumulative_scores(family, THETA, rows), expected["scores"][rows], rtol=1e-12)
    assert buffer.n_evicted_components == len(plan) - 3


def test_storage_and_caches_stop_growing_under_a_cap() -> None:
    world = World()
    buffer = make_buffer(world, "component", max_trajectories=10)
    rng = np.random.default_rng(4)
    family = current_family()
    footprint = []
    for k in range(60):
        meta = make_meta(-0.3 - 0.001 * k, TARGET_TASK, origin="target")
        buffer.add_component(meta, EpisodeBatch(**simulate(meta, 2 + k % 3, rng)))
        buffer.log_mis_weights(family, THETA)
        buffer.control_variates()
        footprint.append(buffer.nbytes)
    assert len(buffer) <= 10 and len(buffer.group_sizes) == buffer.n_components <= 5
    assert footprint[-1] == footprint[20], footprint  # arrays compact in place: no growth once the cap is reached


def test_on_policy_buffer_evicts_too() -> None:
    # GPOMDP/REINFORCE buffers keep no mixture cache; the cap bounds their storage the same way.
    buffer = TrajectoryBuffer(HORIZON, 1, 1, 0.95, task_key(ENV_ID, TARGET_TASK), None, max_components=1)
    family = current_family()
    for meta, arrays in sequence(np.random.default_rng(5)):
        buffer.add_component(meta, EpisodeBatch(**arrays))
        assert buffer.n_components == 1 and buffer.components[0].meta is meta
        np.testing.assert_array_equal(buffer.observations, np.where(buffer.mask[..., None], arrays["observations"], 0.0))
        scores = buffer.cumulative_scores(family, THETA, buffer.rows_of(0))
        per_step = np.zeros((len(buffer), HORIZON, 1))
        per_step[buffer.mask] = family.score(THETA, buffer.observations[buffer.mask], buffer.actions[buffer.mask])
        np.testing.assert_allclose(scores, np.cumsum(per_step, axis=1), rtol=1e-12)


@pytest.mark.parametrize(
    ("cap", "message"),
    [
        ({"max_trajectories": 0}, "max_trajectories must be a positive integer"),
        ({"max_trajectories": -3}, "max_trajectories must be a positive integer"),
        ({"max_trajectories": 2.5}, "max_trajectories must be a positive integer"),
        ({"max_trajectories": True}, "max_trajectories must be a positive integer"),
        ({"max_trajectories": "10"}, "max_trajectories must be a positive integer"),
        ({"max_components": float("nan")}, "max_components must be a positive integer"),
        ({"max_components": 0}, "max_components must be a positive integer"),
    ],
)
def test_bad_caps_are_refused(cap: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_buffer(World(), "task", **cap)


def test_bad_evictions_and_oversized_components_leave_the_buffer_unchanged() -> None:
    world = World()
    buffer = make_buffer(world, "task", max_trajectories=6)
    items = sequence(np.random.default_rng(6))
    for meta, arrays in items[:3]:
        add(buffer, world, meta, arrays)
    before = snapshot(buffer)
    for bad, message in (([5], "holds 2 components"), ([-1], "holds 2 components"), ([0, 0], "repeated"),
                         ([True], "integers"), ([0.5], "integers")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            buffer.evict(bad)  # type: ignore[list-item]
    big_meta = make_meta(-0.3, TARGET_TASK, origin="target")
    with pytest.raises(ValueError, match="cannot be stored under max_trajectories=6"):
        buffer.add_component(big_meta, EpisodeBatch(**simulate(big_meta, 7, np.random.default_rng(7))))
    assert_unchanged(before, snapshot(buffer))


def test_adding_a_dataset_larger_than_the_cap_warns_and_keeps_the_newest() -> None:
    world = World()
    full = make_buffer(world, "task")
    for meta, arrays in sequence(np.random.default_rng(8)):
        add(full, world, meta, arrays)
    capped = make_buffer(World(), "task", max_components=4)
    with pytest.warns(UserWarning, match="evicted 4 of 8 components"):
        capped.add_dataset(full.to_dataset())
    kept = reference_kept([(c.meta, c.size) for c in full.components], {"max_components": 4})
    assert kept == [1, 3, 6, 7]  # past target batches 2, 4, 5 first, then the oldest source 0
    assert [c.meta.to_json() for c in capped.components] == [full.components[j].meta.to_json() for j in kept]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_buffer(World(), "task", max_components=8).add_dataset(full.to_dataset())  # under the cap: silent


def test_rule_reads_only_order_origin_and_sizes() -> None:
    # The pure rule: past target batches oldest first, then the sources in order, then the newest target batch; the
    # last component is never a candidate.
    target = [False, True, False, True, True]
    assert components_to_evict([5, 5, 5, 5, 5], target, None, 3) == [1, 3]
    assert components_to_evict([5, 5, 5, 5, 5], target, 14, None) == [1, 3, 0]
    assert components_to_evict([5, 5, 5, 5, 5], target, None, 1) == [1, 3, 0, 2]
    assert components_to_evict([5, 5, 5, 5, 5], target, 25, 5) == []
    assert components_to_evict([9, 1, 1], [False, False, False], 3, None) == [0]
    # A source added after the target batches: the newest batch (3) goes after the sources.
    late_source = [True, False, True, True, False]
    assert components_to_evict([5, 5, 5, 5, 5], late_source, None, 3) == [0, 2]
    assert components_to_evict([5, 5, 5, 5, 5], late_source, None, 2) == [0, 2, 1]
    assert components_to_evict([5, 5, 5, 5, 5], late_source, None, 1) == [0, 2, 1, 3]
