"""MISGPOMDP: GPOMDP-style policy gradient that reuses trajectories of other tasks and policies through MIS."""

import os
import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

from sb3_mistransfer.buffer import CV_GROUPINGS, TrajectoryBuffer
from sb3_mistransfer.dataset import Component, TrajectoryDataset, task_key
from sb3_mistransfer.estimators import (
    ESTIMATORS,
    PER_DECISION_ESTIMATORS,
    TRANSFER_ESTIMATORS,
    cv_gradient,
    defensive_batch_size,
    effective_sample_size,
    gpomdp_gradient,
    pdcv_gradient,
    per_decision_defensive_batch_size,
    per_decision_effective_sample_size,
    per_decision_gradient,
    reinforce_gradient,
    trajectory_gradient,
    weights_from_log,
)
from sb3_mistransfer.mis_gpomdp.policies import LinearPolicy
from sb3_mistransfer.models import CancellingModelEstimator, ModelEstimator, make_model_estimator, make_task_model
from sb3_mistransfer.models.base import TransitionModel

SelfMISGPOMDP = TypeVar("SelfMISGPOMDP", bound="MISGPOMDP")

OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {"sgd": th.optim.SGD, "adam": th.optim.Adam}
CV_FITS = ("crossfit", "insample")
BASELINES = ("loo", "insample", "none")
SOURCE_MODELS = ("known", "estimated")
#: iterations of the minimum batch that ``learn()`` runs when no budget is given
DEFAULT_ITERATIONS = 100
_ESTIMATOR_ALIASES = {name.replace("-", ""): name for name in ESTIMATORS}


def normalize_estimator(name: str) -> str:
    """
    Canonical estimator name (case-insensitive; ``"pdmis"``, ``"pd_mis"`` and ``"PD-MIS"`` are the same).

    :param name: estimator name
    :return: one of :data:`sb3_mistransfer.estimators.ESTIMATORS`
    """
    if not isinstance(name, str):
        raise TypeError(f"estimator must be a string, got {type(name).__name__}")
    key = name.upper().replace("_", "").replace("-", "").replace(" ", "")
    if key not in _ESTIMATOR_ALIASES:
        raise ValueError(f"unknown estimator {name!r}; expected one of {ESTIMATORS}")
    return _ESTIMATOR_ALIASES[key]


def _is_policy_spec(value: Any, aliases: dict[str, type[BasePolicy]]) -> bool:
    return (isinstance(value, str) and value in aliases) or (isinstance(value, type) and issubclass(value, BasePolicy))


class MISGPOMDP(OnPolicyAlgorithm):
    """
    Policy gradient with transfer of whole trajectories by multiple importance sampling (Tirinzoni et al., 2019).

    Every iteration collects whole episodes in the target task with the current policy (an adaptive number
    ``n_0`` from the effective sample size, or a fixed batch), adds them to a buffer holding the source datasets and
    all past target batches, and takes one gradient-ascent step with the chosen estimator. Importance weights use
    the exact transition densities of every task (``model_estimator="ideal"`` for the target).

    :param policy: the policy model (``"LinearPolicy"``); the env may also be given first: ``MISGPOMDP(env, ...)``
    :param env: the target environment (a gymnasium env, its id, or a VecEnv); it must expose ``transition_model``
        for ``model_estimator="ideal"`` and should expose ``reward_fn`` and ``task`` (the ``mistransfer/*`` envs do)
    :param sources: source trajectories: a :class:`TrajectoryDataset` or the path of one saved with ``save``
    :param estimator: "IS", "PD-IS", "MIS", "PD-MIS", "CV", "PDCV" (transfer), "GPOMDP" or "REINFORCE" (no transfer,
        last batch only); case-insensitive
    :param learning_rate: step size of gradient *ascent* (a float or an SB3 schedule of the remaining progress)
    :param optimizer: "sgd" or "adam"
    :param adaptive_batch: choose the batch size from the ESS (Prop. A.2 with ``n_min``, ``ess_min``); ``None``:
        True for transfer estimators, False for GPOMDP/REINFORCE
    :param n_min: minimum number of episodes per iteration (adaptive mode)
    :param ess_min: target effective sample size (adaptive mode)
    :param batch_episodes: episodes per iteration when not adaptive
    :param model_estimator: target-model estimator: "ideal" (the env's exact model) or a ``ModelEstimator``
    :param model_estimator_kwargs: keyword arguments of a named model estimator
    :param source_models: "known": every source task's exact model from its env id and task parameters
    :param cv_fit: "crossfit" (coefficients fitted on other folds, unbiased) or "insample" (the authors' choice)
    :param cv_folds: folds of the cross-fit (capped by the smallest component)
    :param cv_groups: mixture control variates per "task" (source tasks, past target batches, current batch),
        per "component" (the paper's literal choice, one per batch) or "none" (only the baseline column)
    :param baseline: optimal-baseline fit of GPOMDP/REINFORCE: "loo" (leave-one-out, unbiased), "insample", "none"
    :param gamma: discount factor; ``None`` takes the env's ``gamma`` attribute (0.99 if it has none)
    :param horizon: episode horizon T; ``None`` takes the env's ``max_episode_steps``
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: tensorboard log directory
    :param policy_kwargs: policy keyword arguments (see :class:`LinearPolicy`)
    :param verbose: 0 silent, 1 training statistics
    :param seed: seed of the policy sampler, the env and torch
    :param device: torch device (the policy is tiny; CPU is the right choice)
    :param _init_setup_model: whether to build the model at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"LinearPolicy": LinearPolicy}
    policy: LinearPolicy  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[LinearPolicy] | GymEnv = "LinearPolicy",
        env: GymEnv | str | None = None,
        sources: TrajectoryDataset | str | os.PathLike[str] | None = None,
        estimator: str = "PDCV",
        learning_rate: float | Schedule = 1e-5,
        optimizer: str = "sgd",
        adaptive_batch: bool | None = None,
        n_min: int = 5,
        ess_min: float = 20,
        batch_episodes: int = 10,
        model_estimator: str | ModelEstimator = "ideal",
        model_estimator_kwargs: dict[str, Any] | None = None,
        source_models: str = "known",
        cv_fit: str = "crossfit",
        cv_folds: int = 5,
        cv_groups: str = "task",
        baseline: str = "loo",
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
            supported_action_spaces=(spaces.Box,),
        )
        self.sources = sources
        self.estimator = normalize_estimator(estimator)
        self.optimizer = optimizer
        self.adaptive_batch = adaptive_batch
        self.n_min = n_min
        self.ess_min = ess_min
        self.batch_episodes = batch_episodes
        self.model_estimator = model_estimator
        self.model_estimator_kwargs = model_estimator_kwargs
        self.source_models = source_models
        self.cv_fit = cv_fit
        self.cv_folds = cv_folds
        self.cv_groups = cv_groups
        self.baseline = baseline
        self._gamma_from_env = gamma is None
        self.horizon = horizon
        if _init_setup_model:
            self._setup_model()

    # -- configuration ------------------------------------------------------------------------------------------

    def _validate_config(self) -> None:
        self.estimator = normalize_estimator(self.estimator)
        if not isinstance(self.optimizer, str) or self.optimizer.lower() not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; expected one of {sorted(OPTIMIZERS)}")
        self.optimizer = self.optimizer.lower()
        transfer = self.estimator in TRANSFER_ESTIMATORS
        if self.adaptive_batch is None:
            self.adaptive_batch = transfer
        if self.adaptive_batch and not transfer:
            raise ValueError(
                f"adaptive_batch=True needs importance weights; estimator {self.estimator} uses the last batch only "
                "(set batch_episodes instead)"
            )
        for name in ("n_min", "batch_episodes", "cv_folds"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float, np.integer, np.floating))
                or not np.isfinite(value)
                or value != int(value)
                or value < 1
            ):
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            setattr(self, name, int(value))
        ess_min = self.ess_min
        numeric = isinstance(ess_min, int | float | np.number) and not isinstance(ess_min, bool)
        if not numeric or not np.isfinite(ess_min) or ess_min <= 0:
            raise ValueError(f"ess_min must be a positive number, got {self.ess_min!r}")
        if self.cv_fit not in CV_FITS:
            raise ValueError(f"unknown cv_fit {self.cv_fit!r}; expected one of {CV_FITS}")
        if self.cv_groups not in CV_GROUPINGS:
            raise ValueError(f"unknown cv_groups {self.cv_groups!r}; expected one of {CV_GROUPINGS}")
        if self.baseline not in BASELINES:
            raise ValueError(f"unknown baseline {self.baseline!r}; expected one of {BASELINES}")
        # Rejects unknown or unavailable names even when the estimator does not use a target model (GPOMDP).
        make_model_estimator(self.model_estimator, self.model_estimator_kwargs)
        if self.source_models not in SOURCE_MODELS:
            raise ValueError(f"unknown source_models {self.source_models!r}; expected one of {SOURCE_MODELS}")
        if self.source_models == "estimated":
            raise ValueError("source_models='estimated' is not available in this version; use 'known'")
        if not 0.0 <= float(self.gamma) <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        policy_kwargs = self.policy_kwargs or {}
        if "optimizer_class" in policy_kwargs and policy_kwargs["optimizer_class"] is not OPTIMIZERS[self.optimizer]:
            raise ValueError(
                "give the optimizer either as optimizer='sgd'|'adam' or as policy_kwargs['optimizer_class'], not both"
            )

    def _env_attr(self, name: str, default: Any = None) -> Any:
        assert self.env is not None
        try:
            return self.env.get_attr(name, indices=[0])[0]
        except AttributeError:
            return default

    def _target_description(self) -> dict[str, Any]:
        """Everything the buffer needs to know about the target task, read from the (first) env."""
        spec = self._env_attr("spec")
        env_id = spec.id if spec is not None else type(self._env_attr("unwrapped")).__name__
        horizon = self.horizon
        limit = spec.max_episode_steps if spec is not None else None
        if horizon is None:
            horizon = limit if limit is not None else self._env_attr("horizon")
        if horizon is None or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"cannot tell the horizon of {env_id}: pass horizon=T or register it with max_episode_steps")
        horizon = int(horizon)
        if limit is not None and horizon > limit:
            raise ValueError(f"horizon {horizon} exceeds the env's time limit {limit}")
        task = dict(self._env_attr("task", {}) or {})
        return {
            "env_id": env_id,
            "task": task,
            "key": task_key(env_id, task),
            "horizon": horizon,
            "model": self._env_attr("transition_model"),
            "reward_fn": self._env_attr("reward_fn"),
            "gamma": self._env_attr("gamma"),
        }

    def _setup_model(self) -> None:
        self._validate_config()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        policy_kwargs = dict(self.policy_kwargs or {})
        policy_kwargs.setdefault("optimizer_class", OPTIMIZERS[str(self.optimizer)])
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, use_sde=False, **policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        self._action_rng = np.random.default_rng(self.seed)
        self._mid_episode: np.ndarray | None = None
        self._batch_history: list[TrajectoryDataset] = []
        self.batch_size_episodes = 0
        self.last_ess = float("nan")
        self.trajectory_buffer: TrajectoryBuffer | None = None
        self.target_model_estimator: ModelEstimator | None = None
        if self.env is not None:
            self._build_buffer(self._source_datasets())

    def _source_datasets(self) -> list[TrajectoryDataset]:
        """The ``sources`` argument as the list of datasets the buffer starts with (empty for GPOMDP/REINFORCE)."""
        sources = self.sources
        if isinstance(sources, (str, os.PathLike)):
            sources = TrajectoryDataset.load(sources)
        elif sources is not None and not isinstance(sources, TrajectoryDataset):
            raise TypeError(f"sources must be a TrajectoryDataset or a path to one, got {type(sources).__name__}")
        if sources is not None and self.estimator not in TRANSFER_ESTIMATORS:
            warnings.warn(f"estimator {self.estimator} uses only the last target batch: the sources are ignored", stacklevel=3)
        return [sources] if sources is not None and self.estimator in TRANSFER_ESTIMATORS else []

    def _build_buffer(self, datasets: list[TrajectoryDataset]) -> None:
        """(Re)build the buffer and the target-model estimator for the current env and add ``datasets``."""
        assert self.env is not None
        if unwrap_vec_normalize(self.env) is not None:
            raise ValueError("VecNormalize changes observations over time, which breaks trajectory reuse; use raw envs")
        target = self._target_description()
        gamma = float(target["gamma"]) if self._gamma_from_env and target["gamma"] is not None else float(self.gamma)
        transfer = self.estimator in TRANSFER_ESTIMATORS
        estimator: ModelEstimator
        if not transfer:
            estimator = CancellingModelEstimator()  # the last batch alone: its own model cancels
        elif (
            self.model_estimator == "ideal"
            and target["model"] is None
            and all(c.task_key == target["key"] for d in datasets for c in d.components)
        ):
            # Sample reuse only: every component shares the target dynamics, so the model cancels exactly.
            estimator = CancellingModelEstimator()
        else:
            estimator = make_model_estimator(self.model_estimator, self.model_estimator_kwargs)
        estimator.setup(target["model"], target["env_id"], target["task"], self.observation_space, self.action_space)  # type: ignore[arg-type]
        buffer = self._new_buffer(target, estimator, gamma)
        for dataset in datasets:
            other_envs = sorted({c.env_id for c in dataset.components} - {target["env_id"]})
            if other_envs:
                # Legitimate (e.g. LQR-v0 data for LQG1D-v0) when spaces and rewards agree, but worth a word.
                warnings.warn(
                    f"sources come from {other_envs}, not the target {target['env_id']}: their densities use their own "
                    "models and their rewards are re-scored with the target's reward_fn",
                    stacklevel=3,
                )
            buffer.add_dataset(dataset)
        if datasets and not estimator.fixed and estimator.update(buffer):
            buffer.set_target_model(estimator)
        # Commit only now: a refused dataset (load_dataset, set_env) leaves the model's data as it was.
        self.gamma = gamma
        self._target = target
        self.target_model_estimator = estimator
        self.trajectory_buffer = buffer

    def _new_buffer(self, target: dict[str, Any], estimator: ModelEstimator, gamma: float) -> TrajectoryBuffer:
        """An empty buffer for the target described by ``target`` (see :meth:`_target_description`)."""
        return TrajectoryBuffer(
            horizon=target["horizon"],
            obs_dim=int(np.prod(self.observation_space.shape)),  # type: ignore[arg-type]
            action_dim=int(np.prod(self.action_space.shape)),  # type: ignore[arg-type]
            gamma=gamma,
            target_key=target["key"],
            target_model=estimator,
            model_resolver=self._resolve_model,
            target_reward_fn=target["reward_fn"],
            cv_groups=self.cv_groups,  # type: ignore[arg-type]
        )

    def _resolve_model(self, component: Component) -> TransitionModel:
        return make_task_model(component.env_id, component.task)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """
        Set a new target env (same spaces). When its task differs, the buffer is rebuilt for the new target: every
        stored trajectory (including past target batches) becomes source data of the new task.

        :param env: the new environment
        :param force_reset: reset before the next training step
        """
        super().set_env(env, force_reset)
        self._mid_episode = None
        if self.trajectory_buffer is None:
            # Built without an env (e.g. ``load(path, sources=...)`` without env): the sources were not added yet.
            self._build_buffer(self._source_datasets())
            return
        if self.estimator not in TRANSFER_ESTIMATORS:
            self._build_buffer([])
            return
        target = self._target_description()
        if target["key"] != self.trajectory_buffer.target_key or self.trajectory_buffer.horizon != target["horizon"]:
            self._build_buffer([self.dataset()] if self.dataset_size() else [])

    # -- data ---------------------------------------------------------------------------------------------------

    def dataset_size(self) -> int:
        """:return: number of stored trajectories (sources and target batches)."""
        if self.estimator in TRANSFER_ESTIMATORS:
            return 0 if self.trajectory_buffer is None else len(self.trajectory_buffer)
        return sum(d.n_trajectories for d in self._batch_history)

    def dataset(self) -> TrajectoryDataset:
        """:return: every stored trajectory (sources and all target batches) with component metadata."""
        if self.estimator in TRANSFER_ESTIMATORS:
            if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
                raise ValueError("no trajectories stored yet")
            return self.trajectory_buffer.to_dataset()
        if not self._batch_history:
            raise ValueError("no trajectories stored yet")
        return self._batch_history[0].merge(*self._batch_history[1:])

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
        if self.estimator in TRANSFER_ESTIMATORS:
            self._build_buffer([dataset])
        else:
            self._batch_history = [dataset]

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

    def _weights(self) -> np.ndarray:
        """Per-decision weights ``(N, T)`` of the chosen estimator at the current policy."""
        buffer = self._require_data()
        family, theta = self.policy.density_family(), self.policy.get_params()
        if self.estimator in ("IS", "PD-IS"):
            return weights_from_log(buffer.log_is_weights(family, theta))
        if self.estimator in TRANSFER_ESTIMATORS:
            return weights_from_log(buffer.log_mis_weights(family, theta))
        return np.ones((len(buffer), buffer.horizon))

    def _ess(self, weights: np.ndarray) -> float:
        """ESS of per-decision weights ``(N, T)``: minimum over t for per-decision estimators, else trajectory ESS."""
        if self.estimator in PER_DECISION_ESTIMATORS:
            return per_decision_effective_sample_size(weights)
        return effective_sample_size(weights[:, -1])

    def estimate_gradient(self) -> np.ndarray:
        """:return: the chosen estimator's gradient of the expected return at the current policy, on the stored data."""
        return self._gradient(self._weights())

    def _gradient(self, weights: np.ndarray) -> np.ndarray:
        """The estimator's gradient given the weights of :meth:`_weights` at the current policy."""
        buffer = self._require_data()
        family, theta = self.policy.density_family(), self.policy.get_params()
        scores = buffer.cumulative_scores(family, theta)
        discounted = buffer.discounted_rewards()
        name = self.estimator
        if name == "GPOMDP":
            return gpomdp_gradient(scores * buffer.mask[:, :, None], discounted, self.baseline)  # type: ignore[arg-type]
        if name == "REINFORCE":
            return reinforce_gradient(scores[:, -1], discounted.sum(axis=1), self.baseline)  # type: ignore[arg-type]
        if name in ("IS", "MIS"):
            return trajectory_gradient(weights[:, -1], scores[:, -1], discounted.sum(axis=1))
        if name in ("PD-IS", "PD-MIS"):
            return per_decision_gradient(weights, scores, discounted)
        psi, alpha_groups = buffer.control_variates()
        alpha = buffer.component_sizes / len(buffer)
        if name == "CV":
            return cv_gradient(
                weights[:, -1],
                scores[:, -1],
                discounted.sum(axis=1),
                psi[:, -1],
                alpha_groups,
                buffer.component,
                alpha,
                self.cv_fit,  # type: ignore[arg-type]
                self.cv_folds,
            )
        return pdcv_gradient(
            weights,
            scores,
            discounted,
            psi,
            alpha_groups,
            buffer.component,
            alpha,
            self.cv_fit,  # type: ignore[arg-type]
            self.cv_folds,
        )

    def effective_sample_size(self) -> float:
        """:return: ESS of the estimator's weights on the stored data (minimum over t for per-decision estimators)."""
        if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
            return 0.0
        return self._ess(self._weights())

    def next_batch_size(self) -> int:
        """:return: the number of episodes the next iteration collects (Prop. A.2 on the current data, or fixed)."""
        if not self.adaptive_batch:
            return int(self.batch_episodes)
        if self.trajectory_buffer is None or len(self.trajectory_buffer) == 0:
            return defensive_batch_size(np.zeros(0), self.n_min, self.ess_min)
        weights = self._weights()
        if self.estimator in PER_DECISION_ESTIMATORS:
            return per_decision_defensive_batch_size(weights, self.n_min, self.ess_min)
        return defensive_batch_size(weights[:, -1], self.n_min, self.ess_min)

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
        horizon = self.trajectory_buffer.horizon
        n_episodes = self.next_batch_size()
        self.batch_size_episodes = n_episodes
        quotas = np.array([(n_episodes + i) // n_envs for i in range(n_envs)], dtype=np.int64)
        if self._mid_episode is None or self._mid_episode.any():
            self._last_obs = env.reset()  # type: ignore[assignment]
            self._last_episode_starts = np.ones((n_envs,), dtype=bool)
        family, theta = self.policy.density_family(), self.policy.get_params()
        low, high = self.action_space.low, self.action_space.high  # type: ignore[attr-defined]
        action_shape = self.action_space.shape
        counted = np.zeros(n_envs, dtype=np.int64)
        skipping = np.zeros(n_envs, dtype=bool)  # an episode cut at the horizon: wait for its end
        current: list[dict[str, list[Any]]] = [self._empty_episode() for _ in range(n_envs)]
        episodes: list[dict[str, Any]] = []
        callback.on_rollout_start()
        obs = np.asarray(self._last_obs, dtype=np.float64).reshape(n_envs, -1)
        while (counted < quotas).any():
            actions = family.sample(theta, obs, self._action_rng)
            clipped_actions = np.clip(actions, low, high)
            new_obs, rewards, dones, infos = env.step(clipped_actions.reshape((n_envs, *action_shape)))  # type: ignore[misc]
            self.num_timesteps += n_envs
            self._mid_episode = ~np.asarray(dones, dtype=bool)
            callback.update_locals(locals())
            if not callback.on_step():
                self._last_obs = new_obs  # type: ignore[assignment]
                return False
            flat_new = np.asarray(new_obs, dtype=np.float64).reshape(n_envs, -1)
            finished_infos, finished_dones = [], []
            for i in range(n_envs):
                if counted[i] < quotas[i] and not skipping[i]:
                    next_obs = infos[i]["terminal_observation"] if dones[i] else flat_new[i]
                    episode = current[i]
                    episode["observations"].append(obs[i].copy())
                    episode["actions"].append(actions[i].copy())
                    episode["rewards"].append(float(rewards[i]))
                    episode["next_observations"].append(np.asarray(next_obs, dtype=np.float64).reshape(-1))
                    cut = len(episode["rewards"]) >= horizon and not dones[i]
                    if dones[i] or cut:
                        truncated = bool(infos[i].get("TimeLimit.truncated", False)) or cut
                        terminated = bool(dones[i]) and not truncated
                        episodes.append(self._finish_episode(episode, terminated=terminated, truncated=truncated))
                        current[i] = self._empty_episode()
                        counted[i] += 1
                        skipping[i] = cut
                        if dones[i]:
                            finished_infos.append(infos[i])
                            finished_dones.append(True)
                elif skipping[i] and dones[i]:
                    skipping[i] = False
            if finished_infos:
                self._update_info_buffer(finished_infos, np.array(finished_dones))
            obs = flat_new
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        self._add_batch(episodes)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    @staticmethod
    def _empty_episode() -> dict[str, list[Any]]:
        return {"observations": [], "actions": [], "rewards": [], "next_observations": []}

    @staticmethod
    def _finish_episode(episode: dict[str, list[Any]], terminated: bool, truncated: bool) -> dict[str, Any]:
        return {
            "observations": np.array(episode["observations"]),
            "actions": np.array(episode["actions"]),
            "rewards": np.array(episode["rewards"]),
            "next_observations": np.array(episode["next_observations"]),
            "terminated": terminated,
            "truncated": truncated,
        }

    def _add_batch(self, episodes: list[dict[str, Any]]) -> None:
        """Store a finished batch as a new target component (and refit an estimated target model)."""
        assert self.trajectory_buffer is not None
        target = self._target
        meta = Component(
            env_id=target["env_id"],
            task=target["task"],
            policy=type(self.policy).__name__,
            policy_kwargs=self.policy.density_family().density_kwargs(),
            policy_params=self.policy.get_params(),
            origin="target",
            info={"iteration": int(self._n_updates), "max_episode_steps": self.trajectory_buffer.horizon},
        )
        batch = TrajectoryDataset.from_episodes(episodes, [0] * len(episodes), [meta])
        if self.estimator in TRANSFER_ESTIMATORS:
            self.trajectory_buffer.add_dataset(batch)
            estimator = self.target_model_estimator
            if estimator is not None and not estimator.fixed and estimator.update(self.trajectory_buffer):
                self.trajectory_buffer.set_target_model(estimator)
        else:
            # GPOMDP / REINFORCE use the last batch only: a fresh one-component buffer, the history kept for export.
            assert self.target_model_estimator is not None
            self._batch_history.append(batch)
            buffer = self._new_buffer(target, self.target_model_estimator, float(self.gamma))
            buffer.add_dataset(batch)
            self.trajectory_buffer = buffer

    # -- training -----------------------------------------------------------------------------------------------

    def train(self) -> None:
        """One gradient-ascent step with the chosen estimator on all stored data, then log the statistics."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        buffer = self._require_data()
        weights = self._weights()
        gradient = self._gradient(weights)
        if not np.all(np.isfinite(gradient)):
            raise ValueError(f"the {self.estimator} gradient is not finite ({gradient}); check the data and the step size")
        self.last_ess = self._ess(weights)
        self.policy.optimizer.zero_grad()
        self.policy.set_gradient(gradient)
        self.policy.optimizer.step()
        self._n_updates += 1

        trajectory_weights = weights[:, -1]
        theta = self.policy.get_params()
        self.logger.record("train/ess", self.last_ess)
        self.logger.record("train/batch_episodes", self.batch_size_episodes)
        self.logger.record("train/weights_mean", float(trajectory_weights.mean()))
        self.logger.record("train/weights_max", float(trajectory_weights.max()))
        self.logger.record("train/weights_min", float(trajectory_weights.min()))
        self.logger.record("train/weights_var", float(trajectory_weights.var()))
        self.logger.record("train/grad_norm", float(np.linalg.norm(gradient)))
        self.logger.record("train/n_trajectories", len(buffer))
        self.logger.record("train/n_components", buffer.n_components)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if theta.shape[0] <= 10:
            for k, value in enumerate(theta):
                self.logger.record(f"train/theta_{k}", float(value))
        if self.policy.learn_log_std:
            self.logger.record("train/std", float(np.exp(self.policy.get_log_std()).mean()))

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
        previous_obs = self._last_obs
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self._last_obs is not previous_obs:  # the env was reset: every sub-env starts a fresh episode
            self._mid_episode = np.zeros(self.n_envs, dtype=bool)
        return result

    def learn(
        self: SelfMISGPOMDP,
        total_timesteps: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "MISGPOMDP",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMISGPOMDP:
        """
        Train until ``total_timesteps`` env steps (a lower bound: the last batch is always completed).

        Unlike the inherited loop, ``train()`` runs before ``dump_logs()``, so each printed block holds that
        iteration's ESS, batch size and weight statistics.

        :param total_timesteps: env steps; ``None`` runs :meth:`default_total_timesteps`
        :param callback: SB3 callback(s), called at every env step
        :param log_interval: dump the logs every ``log_interval`` iterations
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
        callback.on_training_start(locals(), globals())
        assert self.env is not None
        while self.num_timesteps < total_timesteps:
            if not self.collect_rollouts(self.env, callback):
                break
            iteration += 1
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.train()
            if log_interval is not None and iteration % log_interval == 0:
                self.dump_logs(iteration)
        callback.on_training_end()
        return self

    def _excluded_save_params(self) -> list[str]:
        # Datasets and fitted objects stay out of the zip: save_dataset() / load(..., sources=...) handle data.
        return [
            *super()._excluded_save_params(),
            "sources",
            "trajectory_buffer",
            "target_model_estimator",
            "_batch_history",
            "_action_rng",
            "_target",
            "_mid_episode",
        ]


__all__ = ["MISGPOMDP", "normalize_estimator"]
