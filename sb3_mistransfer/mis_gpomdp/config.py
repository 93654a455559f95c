"""Names and checks of MISGPOMDP's hyper-parameters."""

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, unwrap_vec_normalize

from sb3_mistransfer.common.eviction import validate_cap
from sb3_mistransfer.common.mixture_cache import check_cv_groups
from sb3_mistransfer.common.spaces import check_source_spaces
from sb3_mistransfer.common.tasks import first_env_attr
from sb3_mistransfer.common.validation import positive_int
from sb3_mistransfer.estimators.table import canonical_name, estimator_spec
from sb3_mistransfer.mis_gpomdp.offline import OfflineSettings, offline_settings
from sb3_mistransfer.models import make_model_estimator
from sb3_mistransfer.models.pseudo_likelihood import check_pseudo_likelihood_std
from sb3_mistransfer.models.source_models import source_model_settings

if TYPE_CHECKING:
    from sb3_mistransfer.dataset import TrajectoryDataset
    from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP

OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {"sgd": th.optim.SGD, "adam": th.optim.Adam}
#: the optimizer when neither ``optimizer`` nor ``policy_kwargs["optimizer_class"]`` names one
DEFAULT_OPTIMIZER = "adam"
CV_FITS = ("crossfit", "insample")
BASELINES = ("loo", "insample", "none")
SOURCE_MODELS = ("known", "estimated")


def min_batch_episodes(estimator: str, cv_fit: str) -> int:
    """
    The fewest episodes a batch (and a source component) may hold for an estimator: cross-fitted control variates
    fit the coefficients of each episode on the other episodes, so they need two; every other estimator works with
    one. The one source of this bound, for the checks below and for the rl-zoo search space.

    :param estimator: canonical estimator name (see :func:`normalize_estimator`)
    :param cv_fit: ``"crossfit"`` or ``"insample"``
    :return: the smallest valid ``n_min`` (adaptive batches) or ``batch_episodes`` (fixed batches)
    """
    return estimator_spec(estimator).min_batch_episodes(cv_fit)


def default_adaptive_batch(estimator: str) -> bool:
    """
    :param estimator: canonical estimator name
    :return: what ``adaptive_batch=None`` means: adaptive batches for the transfer estimators (the ESS needs
        importance weights), fixed ones for GPOMDP and REINFORCE
    """
    return estimator_spec(estimator).transfer


def largest_batch_episodes(adaptive_batch: bool, n_min: int, ess_min: float, batch_episodes: int) -> int:
    """
    The largest batch an iteration can collect: the ESS rule asks for ``max{n_min, min{ess_min, n'_0}}`` episodes,
    at most ``max(n_min, ceil(ess_min))`` (Proposition A.2); a fixed batch has ``batch_episodes``.
    ``max_trajectories`` may not be smaller (the current batch is never evicted).

    :param adaptive_batch: whether batches are adaptive
    :param n_min: smallest adaptive batch
    :param ess_min: ESS an adaptive batch needs
    :param batch_episodes: size of a fixed batch
    :return: that number of episodes
    """
    return max(n_min, int(np.ceil(ess_min))) if adaptive_batch else batch_episodes


def normalize_estimator(name: str) -> str:
    """
    Canonical estimator name (case-insensitive; ``"pdmis"``, ``"pd_mis"`` and ``"PD-MIS"`` are the same).

    :param name: estimator name
    :return: one of :data:`sb3_mistransfer.estimators.ESTIMATORS`
    """
    return canonical_name(name)


def _positive_int(name: str, value: Any) -> int:
    checked = positive_int(name, value)
    assert checked is not None
    return checked


def _finite_number(value: Any) -> bool:
    return isinstance(value, int | float | np.number) and not isinstance(value, bool) and bool(np.isfinite(value))


def check_learning_rate(value: Any, progress_remaining: float | None = None) -> float:
    """
    A step size must be a finite number >= 0 (a NaN or infinite step would turn theta into NaN/inf).

    :param value: the step size (the value of the schedule at ``progress_remaining`` when given)
    :param progress_remaining: where a schedule was evaluated (for the message)
    :return: the step size as a float
    """
    where = "" if progress_remaining is None else f" (the schedule's value at progress_remaining={progress_remaining:g})"
    if not _finite_number(value) or value < 0:
        raise ValueError(f"learning_rate must be a finite number >= 0, got {value!r}{where}")
    return float(value)


def _check_learning_rate_argument(learning_rate: Any) -> None:
    if callable(learning_rate):
        # SB3 builds the optimizer with the schedule's value at the start of training (progress_remaining = 1).
        check_learning_rate(learning_rate(1.0), 1.0)
    else:
        check_learning_rate(learning_rate)


def optimizer_class(optimizer: str | None, policy_kwargs: dict[str, Any] | None) -> type[th.optim.Optimizer]:
    """
    The torch optimizer of a run: ``policy_kwargs["optimizer_class"]`` (SB3's way, any torch optimizer) or the
    ``optimizer`` shortcut (``"adam"`` when neither is given). Both may be given only if they name the same class.

    :param optimizer: ``None``, ``"sgd"`` or ``"adam"`` (case-insensitive)
    :param policy_kwargs: the policy keyword arguments
    :return: the optimizer class
    """
    if optimizer is not None and (not isinstance(optimizer, str) or optimizer.lower() not in OPTIMIZERS):
        raise ValueError(f"unknown optimizer {optimizer!r}; expected one of {sorted(OPTIMIZERS)} or None")
    chosen = policy_kwargs.get("optimizer_class") if policy_kwargs else None
    if chosen is None:
        return OPTIMIZERS[(optimizer or DEFAULT_OPTIMIZER).lower()]
    if not (isinstance(chosen, type) and issubclass(chosen, th.optim.Optimizer)):
        raise TypeError(f"policy_kwargs['optimizer_class'] must be a torch.optim.Optimizer subclass, got {chosen!r}")
    if optimizer is not None and chosen is not OPTIMIZERS[optimizer.lower()]:
        raise ValueError(
            f"optimizer={optimizer!r} conflicts with policy_kwargs['optimizer_class']={chosen.__name__}; give only one "
            "(optimizer='sgd'|'adam' is a shortcut for policy_kwargs=dict(optimizer_class=...))"
        )
    return chosen


@dataclass(frozen=True)
class Hyperparameters:
    """
    The learner's hyper-parameters after :func:`check_hyperparameters`: checked alone and in combination, names
    normalised, integers as ints, the offline-step settings parsed.
    """

    estimator: str
    optimizer: str | None
    adaptive_batch: bool
    n_min: int
    batch_episodes: int
    max_batch_episodes: int
    cv_folds: int
    max_trajectories: int | None
    max_components: int | None
    offline: OfflineSettings
    horizon: int | None


def _check_batch_settings(
    estimator: str, adaptive_batch: bool, n_min: int, ess_min: Any, max_batch_episodes: int, batch_episodes: int,
    cv_fit: str, cv_folds: int,
) -> None:  # fmt: skip
    if not _finite_number(ess_min) or ess_min <= 0:
        raise ValueError(f"ess_min must be a positive number, got {ess_min!r}")
    if adaptive_batch and n_min > max_batch_episodes:
        raise ValueError(
            f"n_min={n_min} exceeds max_batch_episodes={max_batch_episodes}: every adaptive batch holds at "
            "least n_min and at most max_batch_episodes episodes"
        )
    fewest = min_batch_episodes(estimator, cv_fit)
    if fewest > 1:  # cross-fitted control variates
        if cv_folds < 2:
            raise ValueError(f"cv_fit='crossfit' needs cv_folds >= 2, got cv_folds={cv_folds}")
        smallest, name = (n_min, "n_min") if adaptive_batch else (batch_episodes, "batch_episodes")
        if smallest < fewest:
            raise ValueError(
                f"{name}={smallest} with estimator={estimator!r} and cv_fit='crossfit': cross-fitted control "
                f"variates need at least {fewest} episodes in every batch; use {name} >= {fewest} or cv_fit='insample'"
            )


def _check_cap(max_trajectories: int | None, adaptive_batch: bool, n_min: int, ess_min: float, batch_episodes: int) -> None:
    """The cap on the stored data must hold at least the largest batch an iteration can collect (never evicted)."""
    if max_trajectories is None:
        return
    largest = largest_batch_episodes(adaptive_batch, n_min, ess_min, batch_episodes)
    source = f"max(n_min={n_min}, ess_min={ess_min})" if adaptive_batch else f"batch_episodes={batch_episodes}"
    if max_trajectories < largest:
        raise ValueError(
            f"max_trajectories={max_trajectories} is smaller than the largest batch an iteration can collect "
            f"({source} = {largest}); the current batch is never evicted"
        )


def _validate_source_models(source_models: Any, source_model_kwargs: Any) -> None:
    if source_models not in SOURCE_MODELS:
        raise ValueError(f"unknown source_models {source_models!r}; expected one of {SOURCE_MODELS}")
    if source_model_kwargs is not None:
        if source_models != "estimated":
            raise ValueError("source_model_kwargs is only used with source_models='estimated'")
        if not isinstance(source_model_kwargs, dict):
            raise TypeError(f"source_model_kwargs must be a dict, got {type(source_model_kwargs).__name__}")
    if source_models == "estimated":
        source_model_settings(source_model_kwargs)


def check_hyperparameters(
    *,
    estimator: Any,
    optimizer: Any,
    policy_kwargs: Any,
    learning_rate: Any,
    adaptive_batch: Any,
    n_min: Any,
    ess_min: Any,
    batch_episodes: Any,
    max_batch_episodes: Any,
    cv_fit: Any,
    cv_folds: Any,
    cv_groups: Any,
    baseline: Any,
    dense_scores: Any,
    max_trajectories: Any,
    max_components: Any,
    model_estimator: Any,
    model_estimator_kwargs: Any,
    source_models: Any,
    source_model_kwargs: Any,
    pseudo_likelihood_std: Any,
    offline_steps: Any,
    offline_kwargs: Any,
    gamma: Any,
    horizon: Any,
) -> Hyperparameters:
    """
    Check every hyper-parameter of a learner (the constructor's arguments of the same names), alone and in
    combination, so that a bad configuration fails at construction with a message naming the parameters.

    :return: the normalised values (estimator and optimizer names, integers, the parsed offline settings)
    """
    estimator = normalize_estimator(estimator)
    spec = estimator_spec(estimator)
    if policy_kwargs is not None and not isinstance(policy_kwargs, dict):
        raise TypeError(f"policy_kwargs must be a dict, got {type(policy_kwargs).__name__}")
    optimizer_class(optimizer, policy_kwargs)
    if optimizer is not None:
        optimizer = optimizer.lower()
    _check_learning_rate_argument(learning_rate)
    if adaptive_batch is None:
        adaptive_batch = spec.transfer
    if not isinstance(adaptive_batch, bool | np.bool_):
        raise ValueError(f"adaptive_batch must be True, False or None, got {adaptive_batch!r}")
    if adaptive_batch and not spec.transfer:
        raise ValueError(
            f"adaptive_batch=True needs importance weights; estimator {estimator} uses the last batch only "
            "(set batch_episodes instead)"
        )
    if cv_fit not in CV_FITS:
        raise ValueError(f"unknown cv_fit {cv_fit!r}; expected one of {CV_FITS}")
    check_cv_groups(cv_groups)
    if baseline not in BASELINES:
        raise ValueError(f"unknown baseline {baseline!r}; expected one of {BASELINES}")
    if dense_scores is not None and not isinstance(dense_scores, bool):
        raise ValueError(f"dense_scores must be True, False or None (automatic), got {dense_scores!r}")
    n_min, batch_episodes = _positive_int("n_min", n_min), _positive_int("batch_episodes", batch_episodes)
    max_batch_episodes, cv_folds = _positive_int("max_batch_episodes", max_batch_episodes), _positive_int("cv_folds", cv_folds)
    adaptive = bool(adaptive_batch)
    _check_batch_settings(estimator, adaptive, n_min, ess_min, max_batch_episodes, batch_episodes, cv_fit, cv_folds)
    max_trajectories, max_components = validate_cap(max_trajectories, max_components)
    _check_cap(max_trajectories, adaptive, n_min, ess_min, batch_episodes)
    # Rejects unknown or unavailable names even when the estimator does not use a target model (GPOMDP).
    make_model_estimator(model_estimator, model_estimator_kwargs)
    _validate_source_models(source_models, source_model_kwargs)
    check_pseudo_likelihood_std(pseudo_likelihood_std)
    offline = offline_settings(offline_steps, offline_kwargs)
    if offline.steps != 1 and not spec.transfer:
        raise ValueError(
            f"offline_steps={offline_steps!r} needs an estimator that reweights stored data; {estimator} "
            "uses each batch once (it has nothing to reuse). For several steps on the last batch only (as PPO does), "
            "use estimator='PD-IS' with max_components=1 and offline_steps"
        )
    if offline.automatic and (policy_kwargs or {}).get("learn_log_std"):
        raise ValueError(
            "offline_steps='auto' searches the policy's mean parameters at a fixed std; with learn_log_std=True use an "
            "integer offline_steps"
        )
    if not _finite_number(gamma) or not 0.0 <= float(gamma) <= 1.0:
        raise ValueError(f"gamma must be a number in [0, 1], got {gamma!r}")
    if horizon is not None:
        horizon = _positive_int("horizon", horizon)
    return Hyperparameters(
        estimator, optimizer, adaptive, n_min, batch_episodes, max_batch_episodes, cv_folds, max_trajectories,
        max_components, offline, horizon,
    )  # fmt: skip


def validate_hyperparameters(model: "MISGPOMDP") -> Hyperparameters:
    """
    Kept for callers of the former signature (``sb3_mistransfer.experiments.runner``): the learner's
    :meth:`~sb3_mistransfer.mis_gpomdp.mis_gpomdp.MISGPOMDP.check_hyperparameters` (:func:`check_hyperparameters`
    of its arguments; the learner is not changed).

    :param model: a learner, possibly built with ``_init_setup_model=False``
    :return: the normalised values
    """
    return model.check_hyperparameters()


def check_sources(
    estimator: str, cv_fit: str, observation_space: spaces.Space, action_space: spaces.Space, dataset: "TrajectoryDataset"
) -> None:
    """
    Refuse source data the configured estimator cannot use, before anything is built.

    :param estimator: the (canonical) estimator name
    :param cv_fit: its control-variate fit
    :param observation_space: the learner's observation space
    :param action_space: the learner's action space
    :param dataset: the source dataset
    """
    check_source_spaces(((c.env_id, c.task) for c in dataset.components), observation_space, action_space)
    fewest = min_batch_episodes(estimator, cv_fit)
    if fewest > 1 and dataset.n_components:
        sizes = dataset.component_sizes
        small = [int(j) for j in np.flatnonzero(sizes < fewest)]
        if small:
            meta = dataset.components[small[0]]
            raise ValueError(
                f"source components {small} have a single trajectory (first: {meta.env_id} {meta.task}); "
                f"cv_fit='crossfit' of estimator={estimator!r} needs at least 2 per component: collect more "
                "episodes per (task, policy) pair or use cv_fit='insample'"
            )


def check_observation_wrappers(env: VecEnv, transfer: bool) -> None:
    """
    Refuse, for the transfer estimators, a VecEnv wrapper that changes the observations (``VecFrameStack``,
    ``VecTransposeImage``): importance weights evaluate the transition densities of the env's own observations.

    :param env: the target VecEnv
    :param transfer: whether the estimator weights stored trajectories
    """
    own = first_env_attr(env, "observation_space")
    if transfer and own is not None and own != env.observation_space:
        wrappers = []
        wrapper: Any = env
        while isinstance(wrapper, VecEnvWrapper):
            wrappers.append(type(wrapper).__name__)
            wrapper = wrapper.venv
        raise ValueError(
            f"the VecEnv's observations {env.observation_space} are not its sub-envs' {own} (wrappers: "
            f"{', '.join(wrappers) or type(env).__name__}): transfer estimators weight trajectories by the transition "
            "densities of the env's own observations; use GPOMDP/REINFORCE with this wrapper, or the env without it"
        )


def check_vec_normalize(env: VecEnv) -> None:
    """
    Refuse a ``VecNormalize`` that changes what is stored: reused trajectories must keep the observations and rewards
    the dynamics produced, and running statistics change both over time.

    :param env: the target VecEnv
    """
    normalizer = unwrap_vec_normalize(env)
    if normalizer is None:
        return
    changed = [name for name, flag in (("observations", normalizer.norm_obs), ("rewards", normalizer.norm_reward)) if flag]
    if changed:
        flags = ", ".join(f"norm_{'obs' if name == 'observations' else 'reward'}=True" for name in changed)
        raise ValueError(
            f"VecNormalize({flags}) rescales the {' and '.join(changed)} by running statistics that change over "
            "time, so trajectories stored at one time would not match those collected later (and importance "
            "weights need the raw observations); use the env without VecNormalize (or with norm_obs=False, "
            "norm_reward=False)"
        )
