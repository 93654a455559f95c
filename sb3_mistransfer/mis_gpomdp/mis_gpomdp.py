"""MISGPOMDP: GPOMDP-style policy gradient that reuses trajectories of other tasks and policies through MIS."""

import io
import math
import os
import pathlib
from collections.abc import Callable, Iterable
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecEnv

from sb3_mistransfer.buffer import TrajectoryBuffer
from sb3_mistransfer.common.distributions import declared_policy_features, with_declared_features
from sb3_mistransfer.common.lean_vec_env import wrap_env
from sb3_mistransfer.common.seeding import RunSeeds
from sb3_mistransfer.common.spaces import unsupported_spaces
from sb3_mistransfer.common.transitions import TransitionModel, env_actions
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.dataset import Component, TrajectoryDataset
from sb3_mistransfer.mis_gpomdp.buffer_setup import DataSettings, build_learner_data, source_datasets
from sb3_mistransfer.mis_gpomdp.config import (
    Hyperparameters,
    check_hyperparameters,
    check_learning_rate,
    check_sources,
    normalize_estimator,
    optimizer_class,
)
from sb3_mistransfer.mis_gpomdp.estimation import Estimation, EstimatorSettings, StoredData, adaptive_batch_size
from sb3_mistransfer.mis_gpomdp.iteration_log import IterationFacts, record_iteration
from sb3_mistransfer.mis_gpomdp.log_schedule import LogInterval, LogSchedule
from sb3_mistransfer.mis_gpomdp.offline import InnerLoop, OfflineSettings, OfflineSteps, OfflineTrace
from sb3_mistransfer.mis_gpomdp.policies import DensityPolicy, LinearPolicy, MlpPolicy
from sb3_mistransfer.mis_gpomdp.resume import restore_streams, stream_states
from sb3_mistransfer.mis_gpomdp.rollouts import EpisodeRecorder, episode_quotas
from sb3_mistransfer.mis_gpomdp.target import (
    describe_target,
    with_default_time_limit,
    with_default_time_limits,
)
from sb3_mistransfer.mis_gpomdp.task_models import ModelChoice
from sb3_mistransfer.models import ModelEstimator
from sb3_mistransfer.models.pseudo_likelihood import PseudoLikelihoodStd

SelfMISGPOMDP = TypeVar("SelfMISGPOMDP", bound="MISGPOMDP")

#: iterations of the minimum batch that ``learn()`` runs when no budget is given
DEFAULT_ITERATIONS = 100
#: default step size (with Adam, the default optimizer: a step of about this size per parameter, whatever the gradient's
#: scale); measured to learn on every shipped env (docs/mis_gpomdp.md, "Defaults"). The paper's SGD steps are in zoo_configs/
DEFAULT_LEARNING_RATE = 0.03
#: default cap on the episodes of one adaptive batch (the ESS rule asks for at most ``ceil(ess_min)``)
DEFAULT_MAX_BATCH_EPISODES = 1000


def _is_policy_spec(value: Any, aliases: dict[str, type[BasePolicy]]) -> bool:
    return (isinstance(value, str) and value in aliases) or (isinstance(value, type) and issubclass(value, BasePolicy))


class MISGPOMDP(OnPolicyAlgorithm):
    """
    Policy gradient with transfer of whole trajectories by multiple importance sampling (Tirinzoni et al., 2019).

    Every iteration collects whole episodes in the target task with the current policy (an adaptive number
    ``n_0`` from the effective sample size, or a fixed batch), adds them to a buffer holding the source datasets and
    all past target batches, and takes one gradient-ascent step with the chosen estimator. Importance weights use
    the transition densities of every task: exact ones (``model_estimator="ideal"``, ``source_models="known"``) or
    estimated from data (paper Section 4: ``model_estimator="discrete" | "gp" | "rkhs"``,
    ``source_models="estimated"``), so envs without a known density work too.

    :param policy: the policy model (``"LinearPolicy"``); the env may also be given first: ``MISGPOMDP(env, ...)``
    :param env: the target environment (a gymnasium env, its id, or a VecEnv); it must expose ``transition_model``
        for ``model_estimator="ideal"`` and should expose ``reward_fn`` (the ``mistransfer/*`` envs do). Its task is
        identified by its env id and ``gym.make`` kwargs (then its ``task`` attribute, where it has one)
    :param sources: source trajectories: a :class:`TrajectoryDataset` or the path of one saved with ``save``
    :param estimator: "IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV" (transfer), "GPOMDP" or "REINFORCE" (no transfer,
        last batch only); case-insensitive
    :param learning_rate: step size of gradient *ascent* (a finite float >= 0 or an SB3 schedule of the remaining
        progress, whose value is checked before every step); the default 0.03 suits Adam (the paper's SGD steps,
        1e-5 on the LQG, are in ``zoo_configs/``)
    :param optimizer: shortcut for the torch optimizer: "adam" or "sgd"; ``None`` (default) means "adam" unless
        ``policy_kwargs["optimizer_class"]`` names one (SB3's way, any ``torch.optim`` class, with
        ``policy_kwargs["optimizer_kwargs"]``). Adam's steps do not scale with the gradient, so one step size suits
        envs whose returns differ by orders of magnitude
    :param adaptive_batch: choose the batch size from the ESS (Prop. A.2 with ``n_min``, ``ess_min``); ``None``:
        True for transfer estimators, False for GPOMDP/REINFORCE
    :param n_min: minimum number of episodes per iteration (adaptive mode)
    :param ess_min: target effective sample size (adaptive mode)
    :param batch_episodes: episodes per iteration when not adaptive
    :param max_batch_episodes: cap on an adaptive batch (a warning says when the ESS rule asks for more); during
        ``learn()`` an adaptive batch is also capped by the remaining budget, so a run never exceeds
        ``total_timesteps`` by more than ``n_min`` episodes (plus up to ``n_envs - 1`` episodes of steps that
        sub-envs past their quota run while the others finish)
    :param model_estimator: target-model estimator: "ideal" (the env's exact model), "discrete" (posterior over
        candidate models, the one minimising the MSE bound of Theorem 4.1), "gp" (Gaussian-process plug-in), "rkhs"
        (MSE-aware, Proposition 4.2) or a ``ModelEstimator`` instance; the fitted one is ``target_model_estimator``
    :param model_estimator_kwargs: keyword arguments of a named model estimator (e.g. ``{"candidates": [...]}``)
    :param source_models: "known": every source task's exact model from its env id and task parameters;
        "estimated": one GP model per source task fitted from its own data before learning (Remark 4.1)
    :param source_model_kwargs: GP settings of the estimated source models (``GPSettings`` fields;
        ``max_gp_samples`` defaults to 1000), only with ``source_models="estimated"``
    :param pseudo_likelihood_std: deterministic dynamics (most gymnasium envs): a density ratio of deterministic
        transitions is 0/0, so where an estimated model fits a noise std under 1 % of the spread of a coordinate's
        change, or an exact model is deterministic, every model of the run weights that coordinate with a Gaussian
        pseudo-likelihood ``N(s'; f(s, a), sigma^2)`` (biased but finite weights; one warning says so). ``"auto"``:
        sigma is 10 % of the std of the coordinate's one-step change in the first data; a number (or one per
        observation coordinate) sets it; ``None`` turns it off
    :param cv_fit: "crossfit" (coefficients fitted on other folds, unbiased) or "insample" (the authors' choice)
    :param cv_folds: folds of the cross-fit (capped by the smallest component)
    :param cv_groups: mixture control variates per "task" (source tasks, past target batches, current batch),
        per "component" (the paper's literal choice, one per batch) or "none" (only the baseline column)
    :param baseline: optimal-baseline fit of GPOMDP/REINFORCE: "loo" (leave-one-out, unbiased), "insample", "none"
    :param dense_scores: hold the cumulative scores ``(n, T, d)`` and fit baselines and control variates per
        coordinate (True), or use the surrogate form (False: one vector-Jacobian product; IS/MIS/PD-IS/PD-MIS exact,
        CV/PDCV/GPOMDP/REINFORCE reduced to one scalar baseline per step without mixture control variates).
        ``None``: dense up to 128 gradient coordinates (every linear policy of the shipped envs), surrogate beyond
        (a 64x64 MLP has thousands)
    :param max_trajectories: keep at most this many trajectories (``None``: keep everything, as the paper). After
        each added batch, whole components are evicted: past target batches oldest first, then source components
        in the order they were given; the current batch is always kept. The rule never looks at returns or
        weights, so every estimator stays unbiased; it bounds memory and the cost per iteration
    :param max_components: keep at most this many components (batches and source components); ``None``: all
    :param offline_steps: optimizer steps per target batch on all stored data: ``1`` (the paper's algorithm), an
        integer ``K`` (further steps while the ESS at the candidate parameters stays at least ``ess_min``) or
        ``"auto"`` (each step a line search on a trust bound of the estimated return, see
        :mod:`sb3_mistransfer.mis_gpomdp.offline`); transfer estimators only
    :param offline_kwargs: settings of ``offline_steps="auto"``: ``max_steps`` (default 10), ``penalty`` (the
        bound's penalty coefficient, default 0.1) and ``max_evaluations`` (line-search candidates on each side of
        the current parameters, default 7)
    :param gamma: discount factor; ``None`` takes the env's ``gamma`` attribute (0.99 if it has none)
    :param horizon: episode horizon T; ``None`` takes the env's time limit (``env.spec.max_episode_steps`` or a
        ``TimeLimit`` wrapper); an env without any limit is wrapped in ``TimeLimit(env, DEFAULT_HORIZON)`` (1000 steps)
        with a warning
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: tensorboard log directory
    :param policy_kwargs: policy keyword arguments (see :class:`LinearPolicy`)
    :param verbose: 0 silent, 1 training statistics
    :param seed: seed of the run: the policy sampler, every sub-env and the model estimator get independent
        generators spawned from ``SeedSequence(seed)`` (python, numpy and torch are seeded with it as in SB3)
    :param device: torch device (the policy is tiny; CPU is the right choice)
    :param _init_setup_model: whether to build the model at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"LinearPolicy": LinearPolicy, "MlpPolicy": MlpPolicy}
    policy: DensityPolicy  # type: ignore[assignment]
    #: trajectories the model held when it was last saved (the zip records it; 0 before any save)
    _saved_dataset_size: int = 0
    #: random streams saved in the zip that ``load`` has not put back yet (the sub-envs' wait for the next ``learn``)
    _pending_streams: dict[str, Any] | None
    #: whether ``train()`` records its statistics (``learn()`` sets it from the log schedule)
    _log_due: bool = True

    def __init__(
        self,
        policy: str | type[DensityPolicy] | GymEnv = "LinearPolicy",
        env: GymEnv | str | None = None,
        sources: TrajectoryDataset | str | os.PathLike[str] | None = None,
        estimator: str = "PDCV",
        learning_rate: float | Schedule = DEFAULT_LEARNING_RATE,
        optimizer: str | None = None,
        adaptive_batch: bool | None = None,
        n_min: int = 5,
        ess_min: float = 20,
        batch_episodes: int = 10,
        max_batch_episodes: int = DEFAULT_MAX_BATCH_EPISODES,
        model_estimator: str | ModelEstimator = "ideal",
        model_estimator_kwargs: dict[str, Any] | None = None,
        source_models: str = "known",
        source_model_kwargs: dict[str, Any] | None = None,
        pseudo_likelihood_std: PseudoLikelihoodStd = "auto",
        cv_fit: str = "crossfit",
        cv_folds: int = 5,
        cv_groups: str = "task",
        baseline: str = "loo",
        dense_scores: bool | None = None,
        max_trajectories: int | None = None,
        max_components: int | None = None,
        offline_steps: OfflineSteps = 1,
        offline_kwargs: dict[str, Any] | None = None,
        gamma: float | None = None,
        horizon: int | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        if not _is_policy_spec(policy, self.policy_aliases):
            if env is not None:
                raise ValueError(f"unknown policy {policy!r}; expected one of {sorted(self.policy_aliases)} or a policy class")
            # The user's call form MISGPOMDP(env, sources=...): the first argument is the env.
            policy, env = "LinearPolicy", policy
        if env is None and _init_setup_model:
            raise ValueError("MISGPOMDP needs an environment: MISGPOMDP('LinearPolicy', env, ...) or MISGPOMDP(env, ...)")
        super().__init__(
            policy,  # type: ignore[arg-type]
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=1,  # unused: batches are counted in whole episodes
            gamma=0.99 if gamma is None else gamma,
            gae_lambda=1.0,
            ent_coef=0.0,
            vf_coef=0.0,
            max_grad_norm=0.0,
            use_sde=False,
            sde_sample_freq=-1,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
            supported_action_spaces=None,  # checked below, with a message that says what is supported
        )
        if self.env is not None:
            problem = unsupported_spaces(self.observation_space, self.action_space)
            if problem is not None:
                raise ValueError(problem)
        self.sources = sources
        self.estimator = normalize_estimator(estimator)
        self.optimizer = optimizer
        self.adaptive_batch = adaptive_batch
        self.n_min = n_min
        self.ess_min = ess_min
        self.batch_episodes = batch_episodes
        self.max_batch_episodes = max_batch_episodes
        self.model_estimator = model_estimator
        self.model_estimator_kwargs = model_estimator_kwargs
        self.source_models = source_models
        self.source_model_kwargs = source_model_kwargs
        self.pseudo_likelihood_std = pseudo_likelihood_std
        #: the run's pseudo-likelihood scale once its dynamics were found deterministic (saved, so a loaded model
        #: weights its data as the original run did)
        self.pseudo_likelihood_scale: list[float] | None = None
        self.cv_fit = cv_fit
        self.cv_folds = cv_folds
        self.cv_groups = cv_groups
        self.baseline = baseline
        self.dense_scores = dense_scores
        self.max_trajectories = max_trajectories
        self.max_components = max_components
        self.offline_steps = offline_steps
        self.offline_kwargs = offline_kwargs
        self._gamma_from_env = gamma is None
        self.horizon = horizon
        if _init_setup_model:
            self._setup_model()

    # -- setup --------------------------------------------------------------------------------------------------

    @property
    def estimator_settings(self) -> EstimatorSettings:
        """The estimator and its options, as the pure estimation functions take them."""
        return EstimatorSettings(
            self.estimator,
            self.cv_fit,  # type: ignore[arg-type]
            self.cv_folds,
            self.baseline,  # type: ignore[arg-type]
            self.dense_scores,
        )

    @property
    def is_transfer(self) -> bool:
        """Whether the estimator reuses every stored trajectory (IS ... PDCV) rather than the last batch only."""
        return self.estimator_settings.spec.transfer

    def check_hyperparameters(self) -> Hyperparameters:
        """
        :return: the hyper-parameters checked alone and in combination, normalised (``_setup_model`` stores them)
        :raises ValueError: naming the parameters of a bad configuration
        """
        return check_hyperparameters(
            estimator=self.estimator, optimizer=self.optimizer, policy_kwargs=self.policy_kwargs,
            learning_rate=self.learning_rate, adaptive_batch=self.adaptive_batch, n_min=self.n_min,
            ess_min=self.ess_min, batch_episodes=self.batch_episodes, max_batch_episodes=self.max_batch_episodes,
            cv_fit=self.cv_fit, cv_folds=self.cv_folds, cv_groups=self.cv_groups, baseline=self.baseline,
            dense_scores=self.dense_scores, max_trajectories=self.max_trajectories,
            max_components=self.max_components, model_estimator=self.model_estimator,
            model_estimator_kwargs=self.model_estimator_kwargs, source_models=self.source_models,
            source_model_kwargs=self.source_model_kwargs, pseudo_likelihood_std=self.pseudo_likelihood_std,
            offline_steps=self.offline_steps, offline_kwargs=self.offline_kwargs, gamma=self.gamma,
            horizon=self.horizon,
        )  # fmt: skip

    def _setup_model(self) -> None:
        checked = self.check_hyperparameters()
        # the normalised values replace the given ones (saved so, and read by the estimators)
        self.estimator, self.optimizer, self.adaptive_batch = checked.estimator, checked.optimizer, checked.adaptive_batch
        self.n_min, self.batch_episodes, self.cv_folds = checked.n_min, checked.batch_episodes, checked.cv_folds
        self.max_batch_episodes, self.horizon = checked.max_batch_episodes, checked.horizon
        self.max_trajectories, self.max_components = checked.max_trajectories, checked.max_components
        self._setup_lr_schedule()
        # ``load`` puts the saved random streams here (see ``save``): the run continues them instead of restarting.
        saved_streams: dict[str, Any] | None = self.__dict__.pop("_saved_streams", None)
        self._seed_run(self.seed, seed_envs=saved_streams is None or saved_streams.get("envs") is None)
        if self.env is not None:
            # Kept in policy_kwargs, so that save/load (even without an env) rebuilds the same policy.
            self.policy_kwargs = (
                with_declared_features(self.policy_class.__name__, self.policy_kwargs, declared_policy_features(self.env))
                or {}
            )
        policy_kwargs = dict(self.policy_kwargs or {})
        policy_kwargs["optimizer_class"] = optimizer_class(self.optimizer, self.policy_kwargs)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, use_sde=False, **policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        self._mid_episode: np.ndarray | None = None
        self.batch_size_episodes = 0
        self.last_ess = float("nan")
        self._budget_steps: int | None = None
        self.last_weights: np.ndarray | None = None
        self.offline_trace: OfflineTrace | None = None
        self._offline: OfflineSettings = checked.offline
        self.trajectory_buffer: TrajectoryBuffer | None = None
        self.target_model_estimator: ModelEstimator | None = None
        self._estimated_source_models: dict[str, TransitionModel] = {}
        if self.env is not None:
            self._warn_if_saved_data_is_left_out()
            self._build_buffer(self._source_datasets())
        if saved_streams is not None:
            self._pending_streams = saved_streams
            self._restore_streams()

    def set_random_seed(self, seed: int | None = None) -> None:
        """
        Seed the run: python, numpy and torch with ``seed`` (as SB3 does), and independent generators spawned from
        ``SeedSequence(seed)`` for the policy sampler, the sub-envs (``VecEnv.seed``, used at the next reset), the
        action space and the model estimator. Never two generators from the same integer: an action sampler with
        the env's stream would replay the env's noise as policy noise.

        :param seed: the run's seed (None: fresh entropy, nothing else is seeded)
        """
        self._seed_run(seed)

    def _seed_run(self, seed: int | None, seed_envs: bool = True) -> None:
        """:meth:`set_random_seed`; ``seed_envs=False`` leaves the env's streams alone (``load`` restores them)."""
        seeds = RunSeeds(seed)
        self._seeds = seeds
        self._action_rng = seeds.generator("policy")
        self._pending_streams = None
        if seed is None:
            return
        set_random_seed(seed, using_cuda=self.device.type == th.device("cuda").type)
        self.action_space.seed(seeds.integer("action_space"))
        if self.env is not None and seed_envs:
            self.env.seed(seeds.integer("envs"))

    # -- exact resume -------------------------------------------------------------------------------------------

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save`` (configuration, policy and optimizer; the trajectories go to ``save_dataset``), plus the state
        of every random stream of the run: the action sampler, the action space, the model estimator and each
        sub-env's ``np_random``. ``load`` continues them, so ``learn`` after ``load`` (with the dataset given back as
        ``sources``) gives exactly what ``learn`` would have given without the interruption. The zip also records
        how many trajectories the model held, so that ``load`` without ``sources`` can warn.

        :param path: file path or file-like object
        :param exclude: attributes not to save (SB3)
        :param include: attributes to save that would be excluded (SB3)
        """
        self._saved_dataset_size = self.dataset_size()
        self._saved_streams = stream_states(
            self._pending_streams, self._action_rng, self.action_space, self.target_model_estimator, self.env,
            self._mid_episode,
        )  # fmt: skip
        try:
            super().save(path, exclude, include)
        finally:
            del self._saved_streams

    def _restore_streams(self, reset_num_timesteps: bool | None = None) -> None:
        """Continue the streams saved in the zip (see :func:`~sb3_mistransfer.mis_gpomdp.resume.restore_streams`)."""
        if self._pending_streams is None:
            return
        self._action_rng, self._pending_streams = restore_streams(
            self._pending_streams, self._action_rng, self.action_space, self.target_model_estimator, self.env,
            self._seeds, self.seed, reset_num_timesteps,
        )  # fmt: skip

    @staticmethod
    def _wrap_env(env: GymEnv | str, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """
        SB3's wrapping (Monitor, a one-env VecEnv), after making an env id (so ``load`` and ``set_env`` take ids as
        the constructor does) and adding ``TimeLimit(env, DEFAULT_HORIZON)`` to a gymnasium env without any time
        limit; a single env gets :class:`LeanDummyVecEnv` (no per-step deep copies) in place of ``DummyVecEnv``.
        """
        if isinstance(env, str):
            env = maybe_make_env(env, verbose)
        if isinstance(env, gym.Env):
            env = with_default_time_limit(env)
        elif isinstance(env, VecEnv):
            with_default_time_limits(env)
        return OnPolicyAlgorithm._wrap_env(wrap_env(env, verbose, monitor_wrapper), verbose, monitor_wrapper)

    @property
    def model_choice(self) -> ModelChoice:
        """The configured densities: target-model estimator and source models."""
        return ModelChoice(
            self.is_transfer, self.model_estimator, self.model_estimator_kwargs, self.source_models,
            self.source_model_kwargs, self.pseudo_likelihood_std,
        )  # fmt: skip

    def _data_settings(self) -> DataSettings:
        """What the buffer and the models are built from (besides the env and the datasets)."""

        def current_policy() -> tuple[Any, np.ndarray]:  # the learner's policy when a model estimator asks
            return self.policy.density_family(), self.policy.get_params()

        return DataSettings(
            self.observation_space, self.action_space, self.policy.action_dim, self.horizon, float(self.gamma),
            self._gamma_from_env, self.estimator, self.cv_fit, self.cv_groups,  # type: ignore[arg-type]
            self.max_trajectories, self.max_components, self.model_choice, self.pseudo_likelihood_scale,
            current_policy, self._seeds,
        )  # fmt: skip

    def _build_buffer(self, datasets: list[TrajectoryDataset]) -> None:
        """(Re)build the buffer and the target-model estimator for the current env and add ``datasets``."""
        assert self.env is not None
        data = build_learner_data(self.env, self._data_settings(), datasets)
        # Commit only now: a refused dataset (load_dataset, set_env) leaves the model's data as it was.
        self.gamma = data.gamma
        self._target = data.target
        self._pseudo = data.pseudo
        self._estimated_source_models = data.estimated_sources
        self._refit_sources_on_detection = data.refit_sources_on_detection
        self.target_model_estimator = data.estimator
        self.trajectory_buffer = data.buffer
        self._after_model_update()

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """
        Set a new target env (same spaces). When its task differs, the buffer is rebuilt for the new target: every
        stored trajectory (including past target batches) becomes source data of the new task.

        :param env: the new environment (a gymnasium env, its id, or a VecEnv)
        :param force_reset: reset before the next training step
        """
        super().set_env(env, force_reset)
        self._mid_episode = None
        if self.trajectory_buffer is None:
            # Built without an env (e.g. ``load(path, sources=...)`` without env): the sources were not added yet.
            self._warn_if_saved_data_is_left_out()
            self._build_buffer(self._source_datasets())
            return
        target = describe_target(self.env, self.horizon)  # type: ignore[arg-type]
        if not self.is_transfer:
            self._build_buffer([])
        elif target.key != self.trajectory_buffer.target_key or self.trajectory_buffer.horizon != target.horizon:
            self._build_buffer([self.dataset()] if self.dataset_size() else [])

    def _source_datasets(self) -> list[TrajectoryDataset]:
        """The ``sources`` argument as the datasets the buffer starts with (:func:`source_datasets`)."""
        return source_datasets(self.sources, self.estimator, self.cv_fit, self.observation_space, self.action_space)

    def _warn_if_saved_data_is_left_out(self) -> None:
        """
        A loaded model builds its buffer from ``sources`` only: the zip holds no trajectories. Say so when the saved
        model held some that a transfer estimator would have reused and no ``sources`` were given.
        """
        if self.sources is None and self._saved_dataset_size > 0 and self.is_transfer:
            warn_user(
                f"the saved model held {self._saved_dataset_size} trajectories (sources and past target batches), which "
                "its zip does not contain, and no sources were given: this model starts from an empty buffer. To go "
                "on with them, save them with model.save_dataset(file) (or model.save_replay_buffer(file), which "
                "CheckpointCallback(save_replay_buffer=True) calls) and load with MISGPOMDP.load(path, env=..., "
                "sources=file), or call model.load_dataset(file) / model.load_replay_buffer(file)",
            )

    # -- data ---------------------------------------------------------------------------------------------------

    def dataset_size(self) -> int:
        """:return: number of stored trajectories (sources and target batches)."""
        return 0 if self.trajectory_buffer is None else len(self.trajectory_buffer)

    def dataset(self) -> TrajectoryDataset:
        """:return: every stored trajectory (sources and all target batches) with component metadata."""
        if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
            raise ValueError("no trajectories stored yet")
        return self.trajectory_buffer.to_dataset()

    def save_dataset(self, path: str | os.PathLike[str]) -> None:
        """
        Save every stored trajectory (compressed ``.npz`` + JSON metadata); reload with ``load_dataset`` or pass it
        as ``sources`` to ``load``.

        :param path: file path
        """
        self.dataset().save(path)

    def load_dataset(self, path: str | os.PathLike[str] | TrajectoryDataset) -> None:
        """
        Replace the stored trajectories by a saved dataset (e.g. the output of ``save_dataset``).

        :param path: file path or dataset
        """
        dataset = path if isinstance(path, TrajectoryDataset) else TrajectoryDataset.load(path)
        if self.is_transfer:
            check_sources(self.estimator, self.cv_fit, self.observation_space, self.action_space, dataset)
        self._build_buffer([dataset])

    # -- the stored trajectories as SB3's replay buffer (CheckpointCallback, rl-zoo) ---------------------------

    @property
    def replay_buffer(self) -> TrajectoryBuffer | None:
        """
        The stored trajectories, under the name SB3's off-policy algorithms give their data: ``CheckpointCallback(
        save_replay_buffer=True)`` and rl-zoo's ``--save-replay-buffer`` save it with :meth:`save_replay_buffer`.
        ``None`` while nothing is stored.
        """
        return self.trajectory_buffer if self.dataset_size() else None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        SB3's ``save_replay_buffer``: every stored trajectory (sources and target batches) written to exactly
        ``path`` (atomically; the file is the ``.npz`` archive of ``save_dataset``, whatever its suffix, never a
        pickle). Read it back with :meth:`load_replay_buffer` (or as ``sources``).

        :param path: file path (its folder is created) or a writable binary stream
        """
        self.dataset().write(path)  # type: ignore[arg-type]
        if self.verbose >= 2:
            print(f"Saved {self.dataset_size()} trajectories to {path}")

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        SB3's ``load_replay_buffer``: replace the stored trajectories by those :meth:`save_replay_buffer` wrote (as
        :meth:`load_dataset`; a refused file leaves the model's data unchanged).

        :param path: file path or a readable binary stream
        :param truncate_last_traj: unused (SB3 uses it for ``HerReplayBuffer``): only whole episodes are stored
        """
        self.load_dataset(TrajectoryDataset.load(path))  # type: ignore[arg-type]

    # -- policy parameters --------------------------------------------------------------------------------------

    def get_policy_params(self) -> np.ndarray:
        """:return: the flat mean parameters theta of the current policy."""
        return self.policy.get_params()

    def set_policy_params(self, theta: np.ndarray | list[float]) -> None:
        """
        :param theta: flat mean parameters
        """
        self.policy.set_params(theta)

    # -- estimators ---------------------------------------------------------------------------------------------

    def _require_data(self) -> TrajectoryBuffer:
        if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
            raise ValueError("no trajectories stored yet: call learn() or give sources before estimating")
        return self.trajectory_buffer

    def estimation(self) -> Estimation:
        """
        :return: the estimation at the current policy on the stored data: its weights, ESS, gradient and return
            estimate, each computed once on first use (the control-variate estimators' gradient and return share one
            projection of the mixture control variates per fold)
        """
        return StoredData(self.estimator_settings, self._require_data()).at(
            self.policy.density_family(), self.policy.get_params()
        )

    def _weights(self) -> np.ndarray:
        """Per-decision weights ``(n, T)`` of the estimator's data at the current policy."""
        return self.estimation().weights

    def estimate_gradient(self) -> np.ndarray:
        """:return: the chosen estimator's gradient of the expected return at the current policy, on the stored data."""
        return self.estimation().gradient

    def estimate_return(self) -> tuple[float, float]:
        """
        :return: the chosen estimator's estimate of the expected discounted return ``J`` at the current policy on the
            stored data, and its standard error (GPOMDP and REINFORCE: the mean return of the last batch)
        """
        return self.estimation().expected_return

    def effective_sample_size(self) -> float:
        """:return: ESS of the estimator's weights on the stored data (minimum over t for per-decision estimators)."""
        if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
            return 0.0
        return self.estimation().ess

    def next_batch_size(self) -> int:
        """
        :return: the number of episodes the next iteration collects: fixed (``batch_episodes``), or Prop. A.2 on the
            current data capped by ``max_batch_episodes`` and, during ``learn()``, by the remaining budget
            (``ceil(remaining steps / horizon)`` episodes, at least ``n_min``)
        """
        if not self.adaptive_batch:
            return int(self.batch_episodes)
        if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
            weights = np.zeros((0, 1))
        else:
            weights = self._weights()
        requested = adaptive_batch_size(self.estimator_settings, weights, self.n_min, self.ess_min)
        if requested > self.max_batch_episodes:
            warn_user(
                f"the ESS rule asks for more than max_batch_episodes={self.max_batch_episodes} episodes per batch "
                f"(ess_min={self.ess_min}); batches are capped at {self.max_batch_episodes}",
            )
            requested = self.max_batch_episodes
        if self._budget_steps is not None and self.trajectory_buffer is not None:
            budget_episodes = math.ceil(max(self._budget_steps, 1) / self.trajectory_buffer.horizon)
            requested = max(self.n_min, min(requested, budget_episodes))
        return int(requested)

    # -- rollouts -----------------------------------------------------------------------------------------------

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: Any = None, n_rollout_steps: int = 0
    ) -> bool:
        """
        Collect exactly ``n_0`` whole episodes under the current policy and store them as a new component.

        Every batch starts from freshly reset episodes; with ``n_envs > 1`` each sub-env contributes a fixed quota
        of its first episodes (steps beyond the quota are discarded), so short episodes are not over-sampled.
        The callback sees every ``env.step``. An interrupted batch is discarded.

        :return: False if a callback stopped training
        """
        assert self._last_obs is not None, "No previous observation was provided"
        assert self.trajectory_buffer is not None
        self.policy.set_training_mode(False)
        n_envs = env.num_envs
        n_episodes = self.next_batch_size()
        self.batch_size_episodes = n_episodes
        if self._mid_episode is None or self._mid_episode.any():
            self._last_obs = env.reset()  # type: ignore[assignment]
            self._last_episode_starts = np.ones((n_envs,), dtype=bool)
        # Everything fixed during the batch is resolved once: the per-step work is one policy draw, one clip, the
        # env step, the callback and a few array writes (all n_envs sub-envs at once).
        sample_actions = self.policy.density_family().sampler(self.policy.get_params())
        action_rng = self._action_rng
        env_actions = self._env_actions(n_envs)
        buffer = self.trajectory_buffer
        recorder = EpisodeRecorder(episode_quotas(n_episodes, n_envs), buffer.horizon, buffer.obs_dim, buffer.action_dim)
        callback.on_rollout_start()
        # learn() without a callback wraps None in a ConvertCallback that reads nothing: skip building its locals.
        calls_back = not (type(callback) is ConvertCallback and callback.callback is None)
        obs = np.asarray(self._last_obs, dtype=np.float64).reshape(n_envs, -1)
        # Until the batch ends the env state is only in the loop's variables: a batch cut by an exception leaves
        # ``_mid_episode`` at None, so the next batch starts from a reset.
        self._mid_episode = None
        new_obs: Any = self._last_obs
        dones: Any = self._last_episode_starts
        while not recorder.complete:
            actions = sample_actions(obs, action_rng)
            # The env sees the clipped action (a Discrete one its index); the buffer keeps the sampled one.
            new_obs, rewards, dones, infos = env.step(env_actions(actions))
            self.num_timesteps += n_envs
            if calls_back:
                callback.update_locals(locals())
                if not callback.on_step():
                    self._end_rollout_state(new_obs, dones)
                    return False
            flat_new = np.asarray(new_obs, dtype=np.float64).reshape(n_envs, -1)
            finished_infos = recorder.record(obs, actions, rewards, flat_new, dones, infos)
            if finished_infos:
                self._update_info_buffer(finished_infos, np.ones(len(finished_infos), dtype=bool))
            obs = flat_new
        self._end_rollout_state(new_obs, dones)
        self._add_batch(recorder)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _env_actions(self, n_envs: int) -> Callable[[np.ndarray], np.ndarray]:
        """:return: ``sampled actions (n_envs, action_dim) -> what the VecEnv steps with``, resolved once per batch"""
        return env_actions(self.action_space, n_envs)

    def _end_rollout_state(self, last_obs: Any, dones: Any) -> None:
        """Keep where the sub-envs stand after a batch (or a stopped one) for the next call."""
        self._last_obs = last_obs
        self._last_episode_starts = dones
        self._mid_episode = ~np.asarray(dones, dtype=bool)

    def _add_batch(self, recorder: EpisodeRecorder) -> None:
        """Store a finished batch as a new target component (and refit an estimated target model)."""
        buffer = self.trajectory_buffer
        assert buffer is not None
        meta = Component(
            env_id=self._target.env_id,
            task=self._target.task,
            policy=self.policy.density_family().policy_name,
            policy_kwargs=self.policy.density_family().kwargs(),
            policy_params=self.policy.get_params(),
            origin="target",
            info={"iteration": int(self._n_updates), "max_episode_steps": buffer.horizon},
        )
        buffer.add_component(meta, recorder.episodes)
        estimator = self.target_model_estimator
        if estimator is not None and not estimator.fixed and estimator.update(buffer):
            buffer.set_target_model(estimator)
        self._after_model_update()

    def _after_model_update(self) -> None:
        """
        Keep the pseudo-likelihood scale (saved with the model), and when the target model was the first to find the
        dynamics deterministic, refit the estimated source models with it: every model of a run must use it.
        """
        pseudo = self._pseudo
        if not pseudo.active:
            return
        assert pseudo.scale is not None
        self.pseudo_likelihood_scale = [float(v) for v in pseudo.scale]
        if self._refit_sources_on_detection:
            self._build_buffer([self.dataset()])

    # -- training -----------------------------------------------------------------------------------------------

    def train(self) -> None:
        """
        The gradient-ascent steps of one batch with the chosen estimator on the stored data (one, or several with
        ``offline_steps``), then log the statistics of the first (at the parameters the batch was collected with).
        Within ``learn()`` the statistics (the return estimate, the diagnostics) are computed only for the iterations
        whose log table is written.
        """
        self.policy.set_training_mode(True)
        # A NaN or infinite step would turn theta into NaN/inf: refuse it before anything changes.
        check_learning_rate(self.lr_schedule(self._current_progress_remaining), self._current_progress_remaining)
        self._update_learning_rate(self.policy.optimizer)
        buffer = self._require_data()
        logged = self._log_due
        inner = InnerLoop(buffer, self.estimator_settings, self.policy, self.ess_min, self._offline, record_returns=logged)
        trace = inner.run()
        self.offline_trace = trace
        self.last_ess = trace.steps[0].ess
        self.last_weights = trace.first_weights
        self._n_updates += 1
        if logged:
            diagnostics = None if self.target_model_estimator is None else self.target_model_estimator.diagnostics()
            facts = IterationFacts(self.batch_size_episodes, self._n_updates, self.is_transfer, self._offline, diagnostics)
            record_iteration(self.logger, trace, buffer, facts)

    def default_total_timesteps(self) -> int:
        """:return: the budget of ``learn()`` without arguments: 100 iterations of the minimum batch size."""
        assert self.trajectory_buffer is not None
        batch = self.n_min if self.adaptive_batch else self.batch_episodes
        return DEFAULT_ITERATIONS * int(batch) * self.trajectory_buffer.horizon

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        self._restore_streams(reset_num_timesteps)  # after a load: before the env's next reset
        previous_obs = self._last_obs
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self._last_obs is not previous_obs:  # the env was reset: every sub-env starts a fresh episode
            self._mid_episode = np.zeros(self.n_envs, dtype=bool)
        return result

    def learn(
        self: SelfMISGPOMDP,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: LogInterval = "auto",
        tb_log_name: str = "MISGPOMDP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMISGPOMDP:
        """
        Train until ``total_timesteps`` env steps. The last batch is always completed; adaptive batches are capped by
        the remaining budget, so the run stops within ``n_min`` episodes past ``total_timesteps`` (fixed batches:
        within one batch).

        Unlike the inherited loop, ``train()`` runs before ``dump_logs()``, so each printed block holds that
        iteration's ESS, batch size and weight statistics. Iterations are small (a few episodes), so by default the
        logs are written 25 times per call (:class:`~sb3_mistransfer.mis_gpomdp.log_schedule.LogSchedule`), evenly
        spaced in env steps, and after the last iteration; the statistics of the other iterations (return estimate,
        weight statistics, diagnostics) are not computed.

        :param total_timesteps: env steps; ``None`` runs :meth:`default_total_timesteps`
        :param callback: SB3 callback(s), called at every env step
        :param log_interval: ``"auto"`` (about 25 log tables per call), an int ``k`` (every ``k`` iterations, as in
            SB3; 1 writes every iteration to stdout, CSV and tensorboard) or ``None`` (never)
        :param tb_log_name: tensorboard run name
        :param reset_num_timesteps: restart the step counter
        :param progress_bar: show a tqdm/rich progress bar
        :return: the trained model
        """
        if self.env is None:
            raise ValueError("set an environment (set_env or load(..., env=...)) before learn()")
        if total_timesteps is None:
            total_timesteps = self.default_total_timesteps()
        iteration = 0
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        schedule = LogSchedule(log_interval, self.num_timesteps, total_timesteps)
        callback.on_training_start(locals(), globals())
        assert self.env is not None
        try:
            while self.num_timesteps < total_timesteps:
                self._budget_steps = total_timesteps - self.num_timesteps
                if not self.collect_rollouts(self.env, callback):
                    break
                iteration += 1
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                # the statistics of an iteration are computed only when its log table is written
                self._log_due = schedule.due(iteration, self.num_timesteps)
                self.train()
                if self._log_due:
                    self.dump_logs(iteration)
        finally:
            self._budget_steps = None
            self._log_due = True
        callback.on_training_end()
        return self

    def _excluded_save_params(self) -> list[str]:
        # Datasets and fitted objects stay out of the zip: save_dataset() / load(..., sources=...) handle data.
        return [
            *super()._excluded_save_params(),
            "sources",
            "trajectory_buffer",
            "target_model_estimator",
            "_action_rng",
            "_seeds",
            "_pending_streams",
            "_target",
            "_mid_episode",
            "_budget_steps",
            "_log_due",
            "last_weights",
            "offline_trace",
            "_offline",
            "_estimated_source_models",
            "_pseudo",
        ]


__all__ = ["MISGPOMDP", "normalize_estimator"]
