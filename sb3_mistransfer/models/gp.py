"""
The ``"gp"`` model estimator: plug-in Gaussian-process posterior mean of the target dynamics (paper Section 6.2,
the "GP" curves), and the estimated transition model it produces (also used for estimated source models).
"""

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_mistransfer.common.tasks import describe_task
from sb3_mistransfer.common.transitions import ActionInputs
from sb3_mistransfer.common.user_warnings import warn_user
from sb3_mistransfer.models.base import ModelContext, ModelEstimator
from sb3_mistransfer.models.gaussian_process import GaussianProcess, KernelParameters
from sb3_mistransfer.models.likelihoods import LIKELIHOODS, Likelihood, make_likelihood
from sb3_mistransfer.models.pooling import DISAGREEMENT_WARNING, best_shared_model, disagreement_per_trajectory

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer

HYPERPARAMETER_FITS = (False, True, "sources")
#: ``(obs, actions, next_obs)``, each ``(n, dim)``
Transitions = tuple[np.ndarray, np.ndarray, np.ndarray]


def _positive_numbers(name: str, value: Any, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    try:
        array = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number or a list of them, got {value!r}") from None
    if array.ndim != 1 or array.size == 0 or not np.all(np.isfinite(array)) or np.any(array <= 0):
        raise ValueError(f"{name} must be a positive number or a list of them, got {value!r}")


@dataclass(frozen=True)
class GPSettings:
    """
    Validated settings of a Gaussian-process transition model (the ``gp`` / ``rkhs`` estimators and estimated
    source models share them).

    :param rho: signal std of the squared-exponential kernel (paper: 1)
    :param lengthscales: length-scales, one per input ``(s, clipped a)`` or a scalar (paper: ``Lambda = I``)
    :param noise_std: noise std of the modelled variables; ``None`` fits it from data (marginal likelihood)
    :param fit_hyperparameters: ``False`` keeps ``rho`` and ``lengthscales``; ``True`` fits them by marginal
        likelihood on the training set (refitted whenever the data seen has doubled since the last fit);
        ``"sources"`` fits them once on source transitions (the paper's minigolf choice) and keeps them
    :param max_gp_samples: at most this many training transitions (the most recent target ones; a random subset
        for a source task)
    :param likelihood: noise family (``"gaussian"``, ``"minigolf"`` or a :class:`Likelihood`); ``None``: the env's
        declared ``transition_noise``, else Gaussian
    :param predict_change: Gaussian family: regress ``s' - s`` (prior "the state persists") rather than ``s'``
    :param stochastic_coordinates: observation indices carrying the noise; ``None``: the env's declaration, else all
    :param pool_indistinguishable: tasks whose estimated dynamics the data cannot tell apart share one model (source
        tasks: fitted on their pooled data; the target: a source model that explains its held-out transitions as
        well as its own model does), see :mod:`sb3_mistransfer.models.pooling`
    """

    rho: float = 1.0
    lengthscales: float | list[float] = 1.0
    noise_std: float | list[float] | None = None
    fit_hyperparameters: bool | str = False
    max_gp_samples: int = 250
    likelihood: str | Likelihood | None = None
    predict_change: bool = True
    stochastic_coordinates: list[int] | None = field(default=None)
    pool_indistinguishable: bool = True

    def __post_init__(self) -> None:
        _positive_numbers("rho", self.rho)
        if np.atleast_1d(np.asarray(self.rho)).size != 1:
            raise ValueError(f"rho must be one positive number, got {self.rho!r}")
        _positive_numbers("lengthscales", self.lengthscales)
        _positive_numbers("noise_std", self.noise_std, allow_none=True)
        if not any(self.fit_hyperparameters is option for option in (False, True)) and self.fit_hyperparameters != "sources":
            raise ValueError(f"fit_hyperparameters must be False, True or 'sources', got {self.fit_hyperparameters!r}")
        samples = self.max_gp_samples
        if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples < 1:
            raise ValueError(f"max_gp_samples must be a positive integer, got {samples!r}")
        if not (self.likelihood is None or isinstance(self.likelihood, Likelihood) or self.likelihood in LIKELIHOODS):
            raise ValueError(
                f"unknown likelihood {self.likelihood!r}; expected one of {sorted(LIKELIHOODS)} or a Likelihood instance"
            )
        if not isinstance(self.predict_change, bool):
            raise ValueError(f"predict_change must be True or False, got {self.predict_change!r}")
        coordinates = self.stochastic_coordinates
        if coordinates is not None and (
            isinstance(coordinates, str | bytes)
            or not all(isinstance(i, int | np.integer) and not isinstance(i, bool) for i in coordinates)
        ):
            raise ValueError(f"stochastic_coordinates must be a list of observation indices, got {coordinates!r}")
        if not isinstance(self.pool_indistinguishable, bool):
            raise ValueError(f"pool_indistinguishable must be True or False, got {self.pool_indistinguishable!r}")

    def make_likelihood(self, context: ModelContext) -> Likelihood:
        """
        :param context: the target context (spaces and the env's declarations)
        :return: the noise family bound to the context's spaces and stochastic coordinates
        """
        scales = np.atleast_1d(np.asarray(self.lengthscales, dtype=np.float64))
        n_inputs = context.obs_dim + context.action_inputs.width
        if scales.size not in (1, n_inputs):
            raise ValueError(
                f"lengthscales has {scales.size} values but the GP inputs (observation, action) have {n_inputs} dimensions"
            )
        likelihood = make_likelihood(self.likelihood, context.transition_noise, self.noise_std, self.predict_change)
        coordinates = self.stochastic_coordinates
        likelihood.bind(
            context.observation_space,
            context.action_space,
            context.stochastic_coordinates if coordinates is None else tuple(coordinates),
            context.pseudo_likelihood,
        )
        return likelihood

    def config(self) -> dict[str, Any]:
        likelihood = self.likelihood.config() if isinstance(self.likelihood, Likelihood) else self.likelihood
        return {
            "rho": self.rho,
            "lengthscales": self.lengthscales,
            "noise_std": self.noise_std,
            "fit_hyperparameters": self.fit_hyperparameters,
            "max_gp_samples": int(self.max_gp_samples),
            "likelihood": likelihood,
            "predict_change": self.predict_change,
            "stochastic_coordinates": self.stochastic_coordinates,
            "pool_indistinguishable": self.pool_indistinguishable,
        }


class GPTransitionModel:
    """
    An estimated transition model: GP posterior means of the modelled variables under a noise family.

    Inputs are ``(s, clip(a))`` with the action space's bounds (what the dynamics saw), or ``(s, one-hot(a))`` for
    a ``Discrete`` space. Outputs ``0..k-1`` are the modelled variables, the others the deterministic coordinates'
    change (used by :meth:`sample` only).

    :param gp: fitted GP, or ``None`` for the prior (mean zero: the state persists under the Gaussian family)
    :param likelihood: the noise family with fitted (or fixed) noise parameters (owned by this model)
    :param action_inputs: how the model sees a stored action
    """

    def __init__(self, gp: GaussianProcess | None, likelihood: Likelihood, action_inputs: ActionInputs) -> None:
        self.gp = gp
        self.likelihood = likelihood
        self.action_inputs = action_inputs
        #: the transitions the GP was fitted on (held-out comparisons between models), ``None`` before any fit
        self.training: Transitions | None = None

    def inputs(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(N, obs_dim + action inputs)`` regression inputs."""
        obs = np.asarray(obs, dtype=np.float64).reshape(len(obs), -1)
        return np.concatenate([obs, self.action_inputs(actions)], axis=1)

    def predict_targets(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(N, k)`` predicted means of the modelled variables."""
        k = self.likelihood.n_modelled
        if self.gp is None:
            return np.zeros((len(obs), k))
        return self.gp.predict(self.inputs(obs, actions), list(range(k)))

    def predict_auxiliary(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(N, n_auxiliary)`` predicted change of the deterministic coordinates."""
        k, n_aux = self.likelihood.n_modelled, self.likelihood.n_auxiliary
        if self.gp is None or n_aux == 0:
            return np.zeros((len(obs), n_aux))
        return self.gp.predict(self.inputs(obs, actions), list(range(k, k + n_aux)))

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        next_obs = np.asarray(next_obs, dtype=np.float64)
        return self.likelihood.log_prob(obs, actions, next_obs, self.predict_targets(obs, actions))

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        mean, auxiliary = self.predict_targets(obs, actions), self.predict_auxiliary(obs, actions)
        return self.likelihood.sample(obs, actions, mean, auxiliary, rng)

    @property
    def noise_std(self) -> np.ndarray:
        """The noise std of the modelled variables (fitted or fixed)."""
        return self.likelihood.noise_std.copy()

    @property
    def n_samples(self) -> int:
        return 0 if self.gp is None else int(self.gp.inputs.shape[0])


def prior_model(settings: GPSettings, likelihood: Likelihood, context: ModelContext) -> GPTransitionModel:
    """The model before any data: zero-mean prior, noise std ``rho`` (the prior's spread) unless fixed."""
    prior = likelihood.copy()
    if not prior.noise_is_fixed:
        prior.noise_std = np.full(prior.n_modelled, float(settings.rho))
    return GPTransitionModel(None, prior, context.action_inputs)


def fit_gp_model(
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    likelihood: Likelihood,
    settings: GPSettings,
    context: ModelContext,
    kernel: list[KernelParameters] | None = None,
    what: str = "an estimated model",
) -> GPTransitionModel:
    """
    Fit a GP transition model (kernel hyper-parameters kept; noise fitted unless fixed, and replaced by the run's
    pseudo-likelihood scale where the transitions are (near-)deterministic).

    :param obs: ``(n, obs_dim)`` states
    :param actions: ``(n, action_dim)`` unclipped actions
    :param next_obs: ``(n, obs_dim)`` next states
    :param likelihood: bound noise family (copied)
    :param settings: GP settings
    :param context: the target context (action bounds)
    :param kernel: kernel hyper-parameters per output (default: the settings' ``rho`` and ``lengthscales``)
    :param what: how a warning names this model
    :return: the fitted model
    """
    likelihood = likelihood.copy()
    model = GPTransitionModel(None, likelihood, context.action_inputs)
    obs, actions, next_obs = (np.asarray(a, dtype=np.float64) for a in (obs, actions, next_obs))
    clipped = likelihood.censored(next_obs)
    if clipped.any() and not clipped.all():
        # A clipped outcome is a censored target (and may reset other coordinates): the GP learns the smooth dynamics
        # from the others; the likelihood gives clipped outcomes their tail mass.
        obs, actions, next_obs = obs[~clipped], actions[~clipped], next_obs[~clipped]
    x = model.inputs(obs, actions)
    y = likelihood.targets(obs, actions, next_obs)
    outputs = np.concatenate([y, likelihood.auxiliary_targets(obs, next_obs)], axis=1)
    fixed: list[float | None] = [None] * outputs.shape[1]
    if likelihood.noise_is_fixed and likelihood.name == "gaussian":
        fixed[: likelihood.n_modelled] = [float(s) ** 2 for s in likelihood.noise_std]
    gp = GaussianProcess(settings.rho, np.asarray(settings.lengthscales, dtype=np.float64), fixed, False)
    gp.fit(x, outputs, kernel)
    k = likelihood.n_modelled
    likelihood.fit_noise(y, gp.loo_mean[:, :k], gp.noise_variances[:k])
    likelihood.use_pseudo_likelihood(obs, next_obs, what)
    floor = likelihood.regression_noise_floor()
    if floor is not None and np.any(gp.noise_variances[:k] < floor):
        # Deterministic data: a GP that interpolates them exactly extrapolates wildly just outside them, and two
        # models of the same dynamics then disagree by hundreds of nats per trajectory (refit with a noise floor).
        fixed = [float(v) for v in np.maximum(gp.noise_variances[:k], floor)] + [None] * (outputs.shape[1] - k)
        gp = GaussianProcess(settings.rho, np.asarray(settings.lengthscales, dtype=np.float64), fixed, False)
        gp.fit(x, outputs, kernel)
    model.gp = gp
    model.training = (obs, actions, next_obs)
    return model


def fit_kernel(
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    likelihood: Likelihood,
    settings: GPSettings,
    context: ModelContext,
) -> list[KernelParameters]:
    """:return: kernel hyper-parameters per output maximising the marginal likelihood of these transitions."""
    model = GPTransitionModel(None, likelihood, context.action_inputs)
    outputs = np.concatenate([likelihood.targets(obs, actions, next_obs), likelihood.auxiliary_targets(obs, next_obs)], axis=1)
    fixed: list[float | None] = [None] * outputs.shape[1]
    if likelihood.noise_is_fixed and likelihood.name == "gaussian":
        fixed[: likelihood.n_modelled] = [float(s) ** 2 for s in likelihood.noise_std]
    gp = GaussianProcess(settings.rho, np.asarray(settings.lengthscales, dtype=np.float64), fixed, True)
    return gp.fit(model.inputs(obs, actions), outputs).parameters


def task_transitions(buffer: "TrajectoryBuffer", task_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Every valid transition of one task, in storage order (components in order of arrival, then time).

    :param buffer: the data
    :param task_index: 0 for the target task
    :return: ``obs``, ``actions``, ``next_obs``, each ``(n, dim)``
    """
    return buffer.episodes.select(buffer.task_of_rows() == task_index).valid()


def source_transitions(buffer: "TrajectoryBuffer") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every valid transition of every non-target task."""
    return buffer.episodes.select(buffer.task_of_rows() != 0).valid()


def mean_episode_length(buffer: "TrajectoryBuffer", task_index: int) -> float:
    """:return: the mean number of transitions per stored trajectory of a task (0 without any)."""
    lengths = buffer.lengths[buffer.task_of_rows() == task_index]
    return float(lengths.mean()) if lengths.size else 0.0


def disagreement_message(task: str, nats: float, env_id: str) -> str:
    """The warning of a large disagreement between the target model and a source task's model."""
    return (
        f"{env_id}: the estimated target model and the model of source task {task} disagree by {nats:.3g} nats per "
        "trajectory on that task's own transitions (mean |log q_target - log q_source| per step times its episode "
        "length; logged as train/model_disagreement): the importance weights of its trajectories are decided by the "
        "models, not by the policies, and the ESS collapses. If the tasks share their dynamics, this is model error: "
        "give the target model more data (model_estimator_kwargs max_gp_samples), fit the kernel "
        "(fit_hyperparameters=True or 'sources'), declare the noiseless coordinates (stochastic_coordinates) or widen "
        "pseudo_likelihood_std. If they do not, the source is far from the target: leave it out, or expect sample "
        "reuse from it to add little."
    )


def random_subset(n: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """:return: sorted indices of ``min(n, size)`` distinct items drawn uniformly."""
    return np.arange(n) if n <= size else np.sort(rng.choice(n, size=size, replace=False))


class GPModelEstimator(ModelEstimator):
    """
    Plug-in GP estimate of the target dynamics: the posterior mean of the modelled variables, fitted on at most
    ``max_gp_samples`` most recent target transitions, in the noise family's likelihood with noise fitted from the
    data (or fixed). Refitted after every target batch; only the target column of the cache is recomputed.

    Parameters: see :class:`GPSettings`.
    """

    def __init__(
        self,
        rho: float = 1.0,
        lengthscales: float | list[float] = 1.0,
        noise_std: float | list[float] | None = None,
        fit_hyperparameters: bool | str = False,
        max_gp_samples: int = 250,
        likelihood: str | Likelihood | None = None,
        predict_change: bool = True,
        stochastic_coordinates: list[int] | None = None,
        pool_indistinguishable: bool = True,
    ) -> None:
        self.settings = GPSettings(
            rho,
            lengthscales,
            noise_std,
            fit_hyperparameters,
            max_gp_samples,
            likelihood,
            predict_change,
            stochastic_coordinates,
            pool_indistinguishable,
        )
        #: source task keys whose (estimated) model is the target model, empty when it is the target's own GP
        self.shared_with: list[str] = []
        #: per source task key, :func:`~sb3_mistransfer.models.pooling.disagreement_per_trajectory` of the target model
        self.disagreement: dict[str, float] = {}
        self._warned_disagreement = False
        self._seen = 0
        self._kernel: list[KernelParameters] | None = None
        self._kernel_fitted_at = 0
        self.fit_seconds = 0.0

    def setup(self, context: ModelContext) -> None:
        super().setup(context)
        self.likelihood = self.settings.make_likelihood(context)
        self.plugin = prior_model(self.settings, self.likelihood, context)
        self.model: GPTransitionModel = self.plugin

    @property
    def gp_model(self) -> GPTransitionModel:
        """The current plug-in model (the GP posterior mean in the fitted likelihood)."""
        return self.plugin

    def _fit_target_gp(self, buffer: "TrajectoryBuffer") -> bool:
        """Refit the GP on the most recent target transitions; False when there is nothing new."""
        obs, actions, next_obs = task_transitions(buffer, 0)
        seen = obs.shape[0]
        if seen == 0 or seen == self._seen:
            return False
        start = time.perf_counter()
        recent = slice(max(0, seen - int(self.settings.max_gp_samples)), seen)
        train: Transitions = (obs[recent], actions[recent], next_obs[recent])
        self._update_kernel(buffer, train, seen)
        self.plugin = fit_gp_model(
            *train, self.likelihood, self.settings, self.context, self._kernel, what="the estimated target model"
        )
        self._seen = seen
        self.fit_seconds = time.perf_counter() - start
        return True

    def _update_kernel(self, buffer: "TrajectoryBuffer", train: Transitions, seen: int) -> None:
        option = self.settings.fit_hyperparameters
        if option is False:
            return
        if option == "sources":
            if self._kernel is None:
                source = source_transitions(buffer)
                data: Transitions = train
                if source[0].shape[0]:
                    pick = random_subset(source[0].shape[0], int(self.settings.max_gp_samples), self.context.rng)
                    data = (source[0][pick], source[1][pick], source[2][pick])
                self._kernel = fit_kernel(*data, self.likelihood, self.settings, self.context)
            return
        if self._kernel is None or seen >= 2 * self._kernel_fitted_at:
            self._kernel = fit_kernel(*train, self.likelihood, self.settings, self.context)
            self._kernel_fitted_at = seen

    def update(self, buffer: "TrajectoryBuffer") -> bool:
        changed = self._fit_target_gp(buffer)
        if changed:
            self.model = self._shared_or_own(buffer)
            self._check_disagreement(buffer)
        elif self.plugin.gp is None:
            self.model = self.plugin
        return changed

    def _estimated_sources(self) -> dict[str, tuple[str, "GPTransitionModel"]]:
        """``{task key: (description, model)}`` of the source tasks with estimated GP models."""
        if self.context.source_tasks is None:
            return {}
        return {
            key: (describe_task(env_id, task), model)
            for key, (env_id, task, model) in self.context.source_tasks().items()
            if isinstance(model, GPTransitionModel)
        }

    def _shared_or_own(self, buffer: "TrajectoryBuffer") -> "GPTransitionModel":
        """The target model: a source model that explains the target's held-out transitions (pooling), else its GP."""
        self.shared_with = []
        sources = self._estimated_sources()
        if not self.settings.pool_indistinguishable or not sources or self.plugin.training is None:
            return self.plugin
        distinct: dict[int, GPTransitionModel] = {id(m): m for _, m in sources.values()}
        candidates = list(distinct.values())
        chosen, _ = best_shared_model(self.plugin, candidates, mean_episode_length(buffer, 0))
        if chosen is None:
            return self.plugin
        shared = candidates[chosen]
        self.shared_with = [key for key, (_, m) in sources.items() if m is shared]
        return shared

    def _check_disagreement(self, buffer: "TrajectoryBuffer") -> None:
        """Measure the disagreement of the target model with every source model, and warn once when it is large."""
        sources = self._estimated_sources()
        self.disagreement = {}
        for index, task in enumerate(buffer.tasks[1:], start=1):
            if task.key not in sources:
                continue
            model = sources[task.key][1]
            transitions = task_transitions(buffer, index)
            length = mean_episode_length(buffer, index)
            self.disagreement[task.key] = disagreement_per_trajectory(self.model, model, transitions, length)
        if not self.disagreement or self._warned_disagreement:
            return
        worst = max(self.disagreement, key=lambda key: self.disagreement[key])
        if self.disagreement[worst] > DISAGREEMENT_WARNING:
            self._warned_disagreement = True
            warn_user(disagreement_message(sources[worst][0], self.disagreement[worst], self.context.env_id))

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return self.model.log_prob(obs, actions, next_obs)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Draw next states from the current model."""
        return self.model.sample(obs, actions, rng)

    def diagnostics(self) -> dict[str, float]:
        model = self.gp_model
        values = {
            "gp_samples": float(model.n_samples),
            "noise_std": float(np.mean(model.noise_std)),
            "fit_seconds": float(self.fit_seconds),
            "shared_sources": float(len(self.shared_with)),
        }
        if self.disagreement:
            values["disagreement"] = float(max(self.disagreement.values()))
        return values

    def config(self) -> dict[str, Any]:
        return self.settings.config()


__all__ = [
    "HYPERPARAMETER_FITS",
    "GPModelEstimator",
    "GPSettings",
    "GPTransitionModel",
    "fit_gp_model",
    "fit_kernel",
    "prior_model",
    "random_subset",
    "source_transitions",
    "task_transitions",
]
